"""Tests of 03_policy.py: shapes, FiLM and the keypoints against an oracle, word dropout, the precision
rule, the prefix-LM mask, Eq. (6)'s gradient isolation (also in the one-forward training step),
overfitting a tiny batch, checkpoints, and the script itself run as a subprocess."""

import itertools
import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import load, run_script

policy_mod = load("03_policy")
prompts = load("02_prompts")

INSTRUCTION = "pick up the red cube and place it in the blue tray"


def make_policy(variant="full", **overrides):
    torch.manual_seed(0)
    cfg = policy_mod.Config(variant=variant, **overrides)
    vocab = policy_mod.Vocab.build([INSTRUCTION, "put the green cube in the yellow tray"])
    return policy_mod.VPPolicy(cfg, vocab)


def make_obs(seed):
    rng = np.random.default_rng(seed)
    third = np.full((224, 224, 3), 120, np.uint8)
    x, y = rng.integers(20, 180, 2)
    third[y : y + 24, x : x + 24] = rng.integers(0, 256, 3)  # one coloured object per scene
    return {
        "third": third,
        "wrist": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "ee_pos": rng.uniform(-0.3, 0.6, 3).astype(np.float32),
        "gripper_closed": float(seed % 2),
    }


def sample(policy, seed):
    """One synthetic training sample: an observation, its prompt geometry drawn at the policy's R,
    and the grounding target the paper's VLM would be asked for."""
    rng = np.random.default_rng(100 + seed)
    obs = make_obs(seed)
    crosshair = tuple(float(v) for v in rng.uniform(30, 190, 2))
    (x1, x2), (y1, y2) = np.sort(rng.integers(10, 214, (2, 2)), axis=1)
    box = (int(x1), int(y1), int(x2) + 8, int(y2) + 8)
    small = policy_mod.images_to_tensor([obs["third"]], policy.resolution)[0].permute(1, 2, 0).numpy()
    prompt = prompts.draw_prompts(small, crosshair, box)
    return obs, prompt, prompts.grounding_json(crosshair, box)


def batch_of(policy, seeds):
    items = [sample(policy, s) for s in seeds]
    inputs = [
        policy_mod.prepare_inputs(
            obs,
            INSTRUCTION,
            prompt,
            policy.image_names,
            policy.vocab,
            policy.resolution,
            policy.cfg.max_text_len,
        )
        for obs, prompt, _ in items
    ]
    images, text_ids, proprio = (torch.stack(t) for t in zip(*inputs))
    answer_ids = torch.tensor([policy.tokenizer.encode(j) for _, _, j in items])  # same length here
    return items, (images, text_ids, proprio), answer_ids


def test_vocab_maps_unseen_words_to_unk_and_pads():
    vocab = policy_mod.Vocab.build(["put the red cube in the blue tray, then put it"])
    ids = vocab.encode("put the MAGENTA cube, then", 8)
    assert ids[:5] == [
        vocab.index["put"],
        vocab.index["the"],
        vocab.unk_id,
        vocab.index["cube"],
        vocab.index[","],
    ]
    assert ids[5:] == [vocab.index["then"], vocab.pad_id, vocab.pad_id]


def test_images_to_tensor_is_a_block_mean():
    img = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    out = policy_mod.images_to_tensor([img], 56)  # 224 / 56 = 4: INTER_AREA is a 4x4 box mean
    oracle = img.reshape(56, 4, 56, 4, 3).astype(np.float64).mean((1, 3)).transpose(2, 0, 1)
    assert out.shape == (1, 3, 56, 56) and out.dtype == torch.uint8
    assert np.abs(out[0].numpy() - oracle).max() <= 1.0  # rounding to uint8


@pytest.mark.parametrize("variant", sorted(policy_mod.VARIANTS))
def test_every_variant_builds_and_has_the_output_shapes(variant):
    policy = make_policy(variant)
    n_img = {"full": 3, "no_prompt": 2, "direct_overlay": 2}.get(variant, 3)
    assert len(policy.image_names) == n_img
    _, (images, text_ids, proprio), answer_ids = batch_of(policy, [0, 1])
    assert images.shape == (2, n_img, 3, 64, 64)
    actions, logits = policy(images, text_ids, proprio)
    assert actions.shape == (2, 8, 4) and logits is None
    actions, logits = policy(images, text_ids, proprio, answer_ids=answer_ids)
    assert actions.shape == (2, 8, 4)
    assert logits.shape == (2, answer_ids.shape[1], policy.tokenizer.vocab_size)


def test_interface_predict_chunk_and_ground():
    policy = make_policy()
    obs, prompt, _ = sample(policy, 0)
    chunk = policy.predict_chunk(obs, INSTRUCTION, prompt)
    assert chunk.shape == (8, 4) and chunk.dtype == np.float32
    assert np.abs(chunk[:, :3]).max() <= 0.03 and ((0 <= chunk[:, 3]) & (chunk[:, 3] <= 1)).all()
    # ground() is greedy decoding + parsing: script the logits so the oracle answer is known
    target = prompts.grounding_json((100.0, 120.0), (30, 40, 90, 100))
    for script, want in (
        (policy.tokenizer.encode(target), json.loads(target)),  # spells the JSON
        ([policy.tokenizer.bos_id, policy.tokenizer.eos_id], None),
    ):  # <eos> at once

        def scripted(images, text_ids, proprio, answer_ids=None, script=script):
            logits = torch.zeros(1, answer_ids.shape[1], policy.tokenizer.vocab_size)
            logits[0, -1, script[answer_ids.shape[1]]] = 1.0  # the next id of the script
            return torch.zeros(1, 8, 4), logits

        policy.forward = scripted  # the instance attribute wins over VPPolicy.forward
        assert policy.ground(obs, INSTRUCTION, prompt) == want
    del policy.forward
    with pytest.raises(ValueError, match="prompt image"):
        policy.predict_chunk(obs, INSTRUCTION, None)
    make_policy("no_prompt").predict_chunk(obs, INSTRUCTION, None)  # the baseline needs none


def encoder_tokens(policy, images, instructions, proprio):
    """The image tokens (len(instructions), n_img * 17, d) the encoder makes for one sample (a batch of one)
    under each instruction. Each instruction gets a forward of its own, so every comparison is between the
    same shapes at the same batch position: the same kernels on the same numbers, bit-identical on any CPU.
    Copies at different positions of one batch need not be: a vectorised kernel may treat a remainder of
    the batch with another code path (on an AVX2 CPU the third of three copies differed in the last bits)."""
    seen = []
    hook = policy.encoder.register_forward_hook(lambda module, inputs, output: seen.append(output))
    with torch.no_grad():
        for text in instructions:
            policy(images, torch.tensor([policy.vocab.encode(text, policy.cfg.max_text_len)]), proprio)
    hook.remove()
    return torch.stack([tokens.flatten(0, 1) for tokens in seen])  # (len(instructions), n_img * 17, d)


SWAPPED = "pick up the blue cube and place it in the red tray"  # the same words, in another order


def test_film_conditions_the_encoder_on_the_instruction():
    policy = make_policy()
    _, (images, _, proprio), _ = batch_of(policy, [0])
    words = [INSTRUCTION, INSTRUCTION.replace("red", "green"), SWAPPED]
    same = encoder_tokens(policy, images, words, proprio)
    assert torch.equal(same[0], same[1]) and torch.equal(same[0], same[2])  # zero-init: (dg, db) exactly 0
    torch.manual_seed(1)
    torch.nn.init.normal_(policy.film_out.weight, std=0.1)  # as if trained a little
    tokens = encoder_tokens(policy, images, words, proprio)
    assert (tokens[0] - tokens[1]).abs().max() > 1e-3  # only the colour word differs
    # as if trained to read by position: query 0 the object colour (word 3), query 1 the tray's (word 10);
    # a pooling that ignores positions could not tell "red cube ... blue tray" from the swap
    policy.text_pos.data *= 100
    policy.film_queries.data = policy.text_pos.data[0, [3, 10]].clone()
    tokens = encoder_tokens(policy, images, words, proprio)
    assert (tokens[0] - tokens[2]).abs().max() > 1e-2
    # film_prompt False: the prompt view ignores the words, the raw views still follow them
    policy.film_on[policy.image_names.index("prompt")] = 0.0
    tokens = encoder_tokens(policy, images, words[:2], proprio).view(2, 3, 17, -1)
    prompt_view = policy.image_names.index("prompt")
    for view in range(3):  # the prompt view's (dg, db) are exactly 0 under both instructions: bit-equal
        gap = (tokens[0, view] - tokens[1, view]).abs().max()
        assert gap == 0 if view == prompt_view else gap > 1e-3, (view, gap)
    assert make_policy(film_prompt=False).film_on == [1.0, 0.0, 1.0]
    # film False: the encoder before FiLM, blind to the words
    old = make_policy(film=False)
    assert not hasattr(old, "film_out") and old.encoder.keypoint_proj[0].in_features == 3
    tokens = encoder_tokens(old, images, words, proprio)
    assert torch.equal(tokens[0], tokens[1])


def test_an_unknown_colour_word_is_unk_and_runs():
    policy = make_policy()
    torch.nn.init.normal_(policy.film_out.weight, std=0.1)
    _, (images, _, proprio), _ = batch_of(policy, [0])
    magenta, teal = INSTRUCTION.replace("red", "magenta"), INSTRUCTION.replace("red", "teal")
    assert policy.vocab.unk_id in policy.vocab.encode(magenta, 32)
    tokens = encoder_tokens(policy, images, [magenta, teal, INSTRUCTION], proprio)
    assert torch.isfinite(tokens).all()
    assert torch.equal(tokens[0], tokens[1]) and not torch.equal(tokens[0], tokens[2])  # both are <unk>
    obs, prompt, _ = sample(policy, 0)
    assert np.isfinite(policy.predict_chunk(obs, magenta, prompt)).all()


def test_keypoints_carry_position_and_feature_under_their_softmax():
    """(x, y, strength, feature) of every keypoint against an explicit sum over the map's cells."""
    policy = make_policy()
    encoder, seen = policy.encoder, {}
    encoder.log_temperature.data.fill_(1.5)  # a sharper softmax than at init, so positions differ
    encoder.keypoint_maps.register_forward_hook(lambda m, i, o: seen.update(feat=i[0], maps=o))
    encoder.keypoint_proj.register_forward_hook(lambda m, i, o: seen.update(keypoints=i[0]))
    _, (images, _, _), _ = batch_of(policy, [0])
    with torch.no_grad():
        encoder((images[0].float() / 255 - 0.5) / 0.25)
    feat, maps, got = (
        seen[k].double() for k in ("feat", "maps", "keypoints")
    )  # (3,C,h,w) (3,n,h,w) (3,n,3+C)
    n_img, C, h, w = feat.shape
    assert got.shape == (n_img, 16, 3 + C)
    weights = torch.softmax(maps.flatten(2) * np.exp(1.5), -1).view(n_img, 16, h, w)
    xs, ys = np.linspace(-1, 1, w), np.linspace(-1, 1, h)
    for i in range(n_img):
        for k in range(16):
            p = weights[i, k].numpy()
            assert np.isclose(got[i, k, 0].item(), (p * xs[None, :]).sum(), atol=1e-5)  # x is the column
            assert np.isclose(got[i, k, 1].item(), (p * ys[:, None]).sum(), atol=1e-5)
            assert np.isclose(got[i, k, 2].item(), maps[i, k].max().item(), atol=1e-5)
            want = (p[None] * feat[i].numpy()).sum((1, 2))  # (C,)
            assert np.allclose(got[i, k, 3:].numpy(), want, atol=1e-5)


def test_word_dropout_replaces_exactly_the_listed_words_in_about_p_of_samples():
    vocab = policy_mod.Vocab.build([INSTRUCTION, "put the green cube in the yellow tray"])
    colours = vocab.ids_of(["red", "blue", "green", "magenta"])  # magenta: not in the vocabulary
    assert colours == sorted(vocab.index[c] for c in ("red", "blue", "green"))
    text = torch.tensor([vocab.encode(INSTRUCTION, 16)] * 4000)  # (4000, 16)
    before = text.clone()
    dropped = vocab.drop_words(text, colours, 0.3, torch.Generator().manual_seed(0))
    assert torch.equal(text, before)  # a copy: the data set is not changed in place
    changed = dropped != text  # (4000, 16)
    is_colour = torch.isin(text, torch.tensor(colours))
    assert not (changed & ~is_colour).any()  # no other word, no <pad> is touched
    assert (dropped[changed] == vocab.unk_id).all()
    rows = changed.any(1)
    assert torch.equal(changed[rows], is_colour[rows])  # a chosen sample loses all its colour words
    assert 0.27 < rows.float().mean() < 0.33  # ~p of the samples (binomial sd 0.007)
    assert torch.equal(vocab.drop_words(text, colours, 0.0), text)
    assert (vocab.drop_words(text, colours, 1.0)[is_colour] == vocab.unk_id).all()


def test_precision_auto_is_bf16_only_where_the_kernels_use_amx(monkeypatch):
    """ "auto" asks the chip (AMX tiles), ATen (its vector capability) and oneDNN (bf16 allowed): all
    three."""
    for amx, capability, onednn in itertools.product((False, True), ("AVX2", "AVX512"), (False, True)):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        monkeypatch.setattr(
            torch.backends.cpu, "get_cpu_capability", lambda capability=capability: capability
        )
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda onednn=onednn: onednn)
        assert make_policy(precision="auto").bf16 is (amx and capability == "AVX512" and onednn)
        assert make_policy(precision="fp32").bf16 is False and make_policy(precision="bf16").bf16 is True
    with pytest.raises(ValueError, match="precision"):
        make_policy(precision="fp16")
    # what the flag does: bf16 convs and transformer matmuls while training, fp32 when predicting,
    # and the same function either way (bf16 keeps ~3 significant digits)
    policy, dtypes = make_policy(precision="bf16"), []
    torch.nn.init.normal_(policy.film_out.weight, std=0.1)
    for module in (policy.encoder.keypoint_maps, policy.blocks[0].mlp[0]):
        module.register_forward_hook(lambda m, i, o: dtypes.append((i[0].dtype, o.dtype)))
    _, inputs, _ = batch_of(policy, [0, 1])
    actions, _ = policy(*inputs)
    with torch.no_grad():
        want, _ = policy(*inputs)
    # the convs' output is turned to fp32 for the spatial softmax; the MLP computes in bf16 only when training
    assert dtypes[:2] == [(torch.float32, torch.float32), (torch.float32, torch.bfloat16)]
    assert dtypes[2:] == [(torch.float32, torch.float32)] * 2
    assert actions.dtype == torch.float32 and (actions - want).abs().max() < 0.05 * want.abs().max()


@pytest.mark.slow
def test_forced_avx2_kernels_train_in_fp32(root):
    """ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 give any x86 CPU a laptop's kernels (.ci/run runs the
    model tests a second time so): ATen reports AVX2, oneDNN refuses bf16, and "auto" trains in fp32, also
    on a CPU whose chip flag still says it has AMX tiles."""
    code = (
        "import importlib, torch; policy_lib = importlib.import_module('03_policy'); "
        "print(torch.backends.cpu.get_cpu_capability(), torch.ops.mkldnn._is_mkldnn_bf16_supported(), "
        "policy_lib.VPPolicy(policy_lib.Config(), policy_lib.demo_vocab()).bf16)"
    )
    env = dict(os.environ, ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2", OMP_NUM_THREADS="1")
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    capability, onednn_bf16, bf16 = done.stdout.strip().splitlines()[-1].split()
    assert bf16 == "False"
    if platform.machine().lower() in ("x86_64", "amd64"):  # elsewhere the two variables name no ISA there is
        assert capability == "AVX2" and onednn_bf16 == "False"


def test_mask_matches_the_hand_drawn_one():
    # P = 2 image tokens + 2 words (the second is <pad>) + 1 proprio, K = 2 queries, A = 3 answers
    text_valid = torch.tensor([[True, False]])
    got = policy_mod.VPPolicy.attention_mask(5, 2, 3, text_valid, n_img_tokens=2)[0, 0].int()
    want = torch.tensor(
        [  # columns: img img word pad prop | q q | a a a
            [1, 1, 1, 0, 1, 0, 0, 0, 0, 0]
        ]
        * 5
        + [  # prefix rows (and pad's own row) see the prefix only
            [1, 1, 1, 0, 1, 0, 0, 0, 0, 0]
        ]
        * 2
        + [  # queries: the prefix only
            [1, 1, 1, 0, 1, 0, 0, 1, 0, 0],  # answers: prefix + causal answers
            [1, 1, 1, 0, 1, 0, 0, 1, 1, 0],
            [1, 1, 1, 0, 1, 0, 0, 1, 1, 1],
        ]
    )
    assert torch.equal(got, want)


def test_actions_do_not_depend_on_answer_tokens():
    policy = make_policy().eval()
    _, inputs, answer_ids = batch_of(policy, [0, 1, 2])
    with torch.no_grad():
        without, _ = policy(*inputs)
        with_answers, _ = policy(*inputs, answer_ids=answer_ids)
        other_answers, _ = policy(*inputs, answer_ids=answer_ids.flip(0))
    # Equal in exact arithmetic. The answers change the sequence length, so the kernels may block and sum
    # in another order: a tolerance of ~80 fp32 ulps of these actions (|a| < 1), far below any leak
    assert torch.allclose(without, with_answers, atol=1e-5)
    assert torch.allclose(with_answers, other_answers, atol=1e-5)


def test_grounding_ce_matches_a_hand_computation():
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 5)
    answer_ids = torch.tensor([[1, 3, 4, 2], [1, 4, 2, 0]])  # the second row is padded with 0
    terms = [
        -torch.log_softmax(logits[b, i], -1)[answer_ids[b, i + 1]]
        for b in range(2)
        for i in range(3)
        if answer_ids[b, i + 1] != 0
    ]
    assert len(terms) == 5  # the <bos> is never predicted, the pad never scored
    want = torch.stack(terms).mean()
    assert torch.allclose(policy_mod.grounding_ce(logits, answer_ids, pad_id=0), want)


def test_parameters_split_into_omega_and_psi():
    policy = make_policy()
    omega = {id(p) for p in policy.omega_parameters()}
    psi = {id(p) for p in policy.psi_parameters()}
    assert not omega & psi and omega | psi == {id(p) for p in policy.parameters()}
    assert id(policy.action_queries) in psi and id(policy.lm_head.weight) in omega


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_grounding_loss_reaches_omega_only(precision):
    """Eq. (6): the grounding term is backpropagated only through the VLM parameters omega."""
    policy = make_policy(precision=precision)
    _, inputs, answer_ids = batch_of(policy, [0, 1])
    _, logits = policy(*inputs, answer_ids=answer_ids)
    policy_mod.grounding_ce(logits, answer_ids, policy.tokenizer.pad_id).backward()
    for p in policy.psi_parameters():
        assert p.grad is None or torch.count_nonzero(p.grad) == 0
    for module in (policy.encoder, policy.blocks, policy.answer_embed, policy.lm_head):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    # ... while the action term does reach psi
    policy.zero_grad()
    actions, _ = policy(*inputs)
    actions.abs().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.psi_parameters())


@pytest.mark.slow
def test_overfits_a_tiny_batch():
    """Actions depend on where the crosshair is: L1 must fall 10x and every answer decode exactly."""
    policy = make_policy()
    items, inputs, answer_ids = batch_of(policy, range(6))
    crosshairs = torch.tensor([json.loads(j)[0]["point_2d"] for _, _, j in items], dtype=torch.float32)
    steps = torch.linspace(0, 1, policy.cfg.chunk)[None, :, None]  # (1, K, 1)
    targets = torch.cat(
        [
            (crosshairs[:, None] / 500 - 1) * steps,  # dx, dy  (6, K, 2)
            torch.full((6, policy.cfg.chunk, 1), 0.5),  # dz
            (steps > 0.5).float().expand(6, -1, 1),
        ],
        -1,
    )  # grip closes half way
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    n_steps = 200  # ~8 s on an idle 2-core CPU; the answers decode after ~100
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / n_steps)  # settles the L1
    first = None
    for _ in range(n_steps):
        actions, logits = policy(*inputs, answer_ids=answer_ids)
        action_loss = policy_mod.action_l1(actions, targets)
        loss = action_loss + policy_mod.grounding_ce(logits, answer_ids, policy.tokenizer.pad_id)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        first = first or action_loss.item()
    with torch.no_grad():
        final = policy_mod.action_l1(policy.eval()(*inputs)[0], targets).item()
    assert final < first / 10, (first, final)
    for obs, prompt, target in items:
        assert policy.ground(obs, INSTRUCTION, prompt) == json.loads(target)


def test_checkpoint_round_trip_predicts_identically(tmp_path):
    policy = make_policy("point").eval()
    policy.set_normalization(
        [0.001, -0.002, 0.0, 0.4], [0.01, 0.01, 0.005, 0.5], [0.5, 0.0, 0.2, 0.3], [0.1, 0.1, 0.1, 0.5]
    )
    obs, prompt, _ = sample(policy, 3)
    path = tmp_path / "run" / "policy.pt"
    policy_mod.save_checkpoint(str(path), policy, extra={"step": 7})
    loaded, extra = policy_mod.load_checkpoint(str(path))
    assert extra == {"step": 7} and loaded.cfg == policy.cfg and loaded.vocab.words == policy.vocab.words
    # exact on any CPU: the same weights bit for bit, the same batch of one, shapes and thread count
    np.testing.assert_array_equal(
        loaded.predict_chunk(obs, INSTRUCTION, prompt), policy.predict_chunk(obs, INSTRUCTION, prompt)
    )
    assert loaded.ground(obs, INSTRUCTION, prompt) == policy.ground(obs, INSTRUCTION, prompt)


def test_bad_checkpoints_raise_checkpoint_error(tmp_path):
    with pytest.raises(policy_mod.CheckpointError, match="04_train.py --variant full"):
        policy_mod.load_checkpoint(str(tmp_path / "missing.pt"))
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(policy_mod.CheckpointError, match="04_train.py"):
        policy_mod.load_checkpoint(str(garbage))
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(policy_mod.CheckpointError, match="not a"):
        policy_mod.load_checkpoint(str(other))
    # a checkpoint whose weights do not fit its config (e.g. written by an older 03_policy.py)
    path = tmp_path / "old.pt"
    policy_mod.save_checkpoint(str(path), make_policy())
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["d_model"] = 64
    torch.save(ckpt, path)
    with pytest.raises(policy_mod.CheckpointError, match="does not match"):
        policy_mod.load_checkpoint(str(path))


def test_a_checkpoint_from_before_film_loads_as_the_old_encoder(tmp_path):
    policy = make_policy(film=False).eval()
    path = tmp_path / "old.pt"
    policy_mod.save_checkpoint(str(path), policy)
    ckpt = torch.load(path, weights_only=True)
    for name in ("film", "film_prompt", "precision"):  # what a checkpoint written without FiLM lacks
        del ckpt["config"][name]
    torch.save(ckpt, path)
    loaded, _ = policy_mod.load_checkpoint(str(path))
    assert loaded.cfg.film is False
    obs, prompt, _ = sample(policy, 1)
    np.testing.assert_array_equal(
        loaded.predict_chunk(obs, INSTRUCTION, prompt), policy.predict_chunk(obs, INSTRUCTION, prompt)
    )


@pytest.mark.slow
def test_script_runs_and_rejects_a_bad_variant(root):
    script = os.path.join(root, "03_policy.py")
    done = run_script(script, "--latency-calls", "3", cwd=root, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "omega (VLM)" in done.stdout and "ms per chunk" in done.stdout
    for flags in (["--variant", "nope"], ["--precision", "fp16"]):
        bad = run_script(script, *flags, cwd=root, timeout=120)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, flags


def test_the_optimizer_is_fused_and_gives_psi_its_rate():
    policy = make_policy()
    optimizer = policy_mod.make_optimizer(policy, 5e-4, 1e-3)
    omega, psi = optimizer.param_groups
    assert (omega["lr"], psi["lr"]) == (5e-4, 1e-3) and optimizer.defaults["fused"]
    assert {id(p) for p in psi["params"]} == {id(p) for p in policy.psi_parameters()}
    assert len(omega["params"]) + len(psi["params"]) == len(list(policy.parameters()))


@pytest.mark.slow
def test_train_ab_finds_the_slower_checkout_and_refuses_a_folder_that_is_not_one(root, tmp_path):
    """The "before" arm is this checkout whose timed step reports exactly 2 s: train_ab must load each arm's
    own chapters and report the ratio before / after. No timing is asserted: the machine's load moves the
    real arm, never the fixed one."""
    before = tmp_path / "before"
    before.mkdir()
    for chapter in ("00_world.py", "01_planner.py", "02_prompts.py", "03_policy.py"):
        text = open(os.path.join(root, chapter)).read()
        if chapter == "03_policy.py":
            timed = (
                "        times.append(time.perf_counter() - start)\n    return float(np.median(times[2:]))"
            )
            assert text.count(timed) == 1  # the step train_step_time times, and its return
            text = text.replace(timed, "        times.append(2.0)\n    return float(np.median(times[2:]))")
        (before / chapter).write_text(text)
    script = os.path.join(root, "tools", "train_ab.py")
    done = run_script(
        script, "--before", str(before), "--rounds", "1", "--steps", "1", "--batch", "4", cwd=root
    )
    assert done.returncode == 0, done.stderr
    before_line, after_line = done.stdout.strip().splitlines()[-2:]
    assert before_line.startswith("before (") and before_line.endswith("x1.00")  # the reference arm
    assert after_line.startswith("after (this checkout)") and "samples/s" in after_line
    before_ms, after_ms = (
        float(line.split(" ms per step")[0].split()[-1]) for line in (before_line, after_line)
    )
    assert before_ms == 2000.0 and after_ms != 2000.0  # each arm timed its own training step
    ratio = float(after_line.rsplit("x", 1)[1])  # how many times faster than the before arm
    assert ratio == pytest.approx(before_ms / after_ms, rel=0.02)
    bad = run_script(script, "--before", str(tmp_path), cwd=root, timeout=60)
    assert bad.returncode == 2 and "no 03_policy.py" in bad.stderr and "Traceback" not in bad.stderr
