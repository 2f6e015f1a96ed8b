"""Tests of 03_policy.py: shapes, the prefix-LM mask, Eq. (6)'s gradient isolation, overfitting a
tiny batch, checkpoints, and the script itself run as a subprocess."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import load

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
    third[y:y + 24, x:x + 24] = rng.integers(0, 256, 3)  # one coloured object per scene
    return {"third": third, "wrist": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "ee_pos": rng.uniform(-0.3, 0.6, 3).astype(np.float32), "gripper_closed": float(seed % 2)}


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
    inputs = [policy_mod.prepare_inputs(obs, INSTRUCTION, prompt, policy.image_names, policy.vocab,
                                        policy.resolution, policy.cfg.max_text_len)
              for obs, prompt, _ in items]
    images, text_ids, proprio = (torch.stack(t) for t in zip(*inputs))
    answer_ids = torch.tensor([policy.tokenizer.encode(j) for _, _, j in items])  # same length here
    return items, (images, text_ids, proprio), answer_ids


def test_vocab_maps_unseen_words_to_unk_and_pads():
    vocab = policy_mod.Vocab.build(["put the red cube in the blue tray, then put it"])
    ids = vocab.encode("put the MAGENTA cube, then", 8)
    assert ids[:5] == [vocab.index["put"], vocab.index["the"], vocab.unk_id, vocab.index["cube"],
                       vocab.index[","]]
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
    answer = policy.ground(obs, INSTRUCTION, prompt)
    assert answer is None or isinstance(answer, list)  # untrained: usually None
    with pytest.raises(ValueError, match="prompt image"):
        policy.predict_chunk(obs, INSTRUCTION, None)
    make_policy("no_prompt").predict_chunk(obs, INSTRUCTION, None)  # the baseline needs none


def test_mask_matches_the_hand_drawn_one():
    # P = 2 image tokens + 2 words (the second is <pad>) + 1 proprio, K = 2 queries, A = 3 answers
    text_valid = torch.tensor([[True, False]])
    got = policy_mod.VPPolicy.attention_mask(5, 2, 3, text_valid, n_img_tokens=2)[0, 0].int()
    want = torch.tensor([  # columns: img img word pad prop | q q | a a a
        [1, 1, 1, 0, 1, 0, 0, 0, 0, 0]] * 5 + [  # prefix rows (and pad's own row) see the prefix only
        [1, 1, 1, 0, 1, 0, 0, 0, 0, 0]] * 2 + [  # queries: the prefix only
        [1, 1, 1, 0, 1, 0, 0, 1, 0, 0],          # answers: prefix + causal answers
        [1, 1, 1, 0, 1, 0, 0, 1, 1, 0],
        [1, 1, 1, 0, 1, 0, 0, 1, 1, 1]])
    assert torch.equal(got, want)


def test_actions_do_not_depend_on_answer_tokens():
    policy = make_policy().eval()
    _, inputs, answer_ids = batch_of(policy, [0, 1, 2])
    with torch.no_grad():
        without, _ = policy(*inputs)
        with_answers, _ = policy(*inputs, answer_ids=answer_ids)
        other_answers, _ = policy(*inputs, answer_ids=answer_ids.flip(0))
    assert torch.allclose(without, with_answers, atol=1e-5)
    assert torch.allclose(with_answers, other_answers, atol=1e-5)


def test_grounding_ce_matches_a_hand_computation():
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 5)
    answer_ids = torch.tensor([[1, 3, 4, 2], [1, 4, 2, 0]])  # the second row is padded with 0
    terms = [-torch.log_softmax(logits[b, i], -1)[answer_ids[b, i + 1]]
             for b in range(2) for i in range(3) if answer_ids[b, i + 1] != 0]
    assert len(terms) == 5  # the <bos> is never predicted, the pad never scored
    want = torch.stack(terms).mean()
    assert torch.allclose(policy_mod.grounding_ce(logits, answer_ids, pad_id=0), want)


def test_parameters_split_into_omega_and_psi():
    policy = make_policy()
    omega = {id(p) for p in policy.omega_parameters()}
    psi = {id(p) for p in policy.psi_parameters()}
    assert not omega & psi and omega | psi == {id(p) for p in policy.parameters()}
    assert id(policy.action_queries) in psi and id(policy.lm_head.weight) in omega


def test_grounding_loss_reaches_omega_only():
    """Eq. (6): the grounding term is backpropagated only through the VLM parameters omega."""
    policy = make_policy()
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


def test_overfits_a_tiny_batch():
    """Actions depend on where the crosshair is: L1 must fall 10x and every answer decode exactly."""
    policy = make_policy()
    items, inputs, answer_ids = batch_of(policy, range(6))
    crosshairs = torch.tensor([json.loads(j)[0]["point_2d"] for _, _, j in items], dtype=torch.float32)
    steps = torch.linspace(0, 1, policy.cfg.chunk)[None, :, None]  # (1, K, 1)
    targets = torch.cat([(crosshairs[:, None] / 500 - 1) * steps,  # dx, dy  (6, K, 2)
                         torch.full((6, policy.cfg.chunk, 1), 0.5),  # dz
                         (steps > 0.5).float().expand(6, -1, 1)], -1)  # grip closes half way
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
    policy.set_normalization([0.001, -0.002, 0.0, 0.4], [0.01, 0.01, 0.005, 0.5],
                             [0.5, 0.0, 0.2, 0.3], [0.1, 0.1, 0.1, 0.5])
    obs, prompt, _ = sample(policy, 3)
    path = tmp_path / "run" / "policy.pt"
    policy_mod.save_checkpoint(str(path), policy, extra={"step": 7})
    loaded, extra = policy_mod.load_checkpoint(str(path))
    assert extra == {"step": 7} and loaded.cfg == policy.cfg and loaded.vocab.words == policy.vocab.words
    np.testing.assert_array_equal(loaded.predict_chunk(obs, INSTRUCTION, prompt),
                                  policy.predict_chunk(obs, INSTRUCTION, prompt))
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


def test_script_runs_and_rejects_a_bad_variant(root):
    script = os.path.join(root, "03_policy.py")
    done = subprocess.run([sys.executable, script, "--latency-calls", "3"], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "omega (VLM)" in done.stdout and "ms per chunk" in done.stdout
    bad = subprocess.run([sys.executable, script, "--variant", "nope"], cwd=root,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
