"""Tests of 04_train.py: the script as a subprocess with tiny flags (full, no_prompt, --resume, a bad
flag, torchrun), one step of two DDP processes against one process with both their batches, chunk targets
against a hand-computed example, Eq. (6)'s gradient isolation on real annotated demos, the images each
variant trains on, and the learning-rate schedule against its formula.

The demos are the session's (tests/conftest.py: 2 one-step and 2 pick demos, recorded once for every test
file); one module fixture runs the `full` training on a copy that misses one demo, which it records again."""

import csv
import importlib.util
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT, load, one_thread_env, run_script

train = load("04_train")
policy_lib = load("03_policy")

TINY = ["--steps", "6", "--log-every", "2"]


def run_train(*args):
    return run_script("04_train.py", *args, env=one_thread_env())


def train_on(demos, out, *args):
    """04_train.py ARGS on the session's demo mix (2 one-step, 2 pick) in the folder `demos`, into `out`."""
    return run_train(*args, "--demos", "one_step=2,pick=2", "--demos-dir", str(demos), "--out", str(out))


def read_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], [[float(v) for v in row] for row in rows[1:]]


@pytest.fixture(scope="module")
def full_run(session_demos, tmp_path_factory):
    """`04_train.py --variant full` on a copy of the session's demos (tests/conftest.py) from which the last
    one-step demo is gone: it records that one again, then trains 6 steps."""
    base = tmp_path_factory.mktemp("train")
    for folder in session_demos["dir"].parent.iterdir():
        shutil.copytree(folder, base / folder.name)
    demos, out = base / session_demos["dir"].name, base / "full"
    sorted(demos.glob("episode_*.npz"))[-1].unlink()
    done = train_on(demos, out, "--variant", "full", *TINY)
    assert done.returncode == 0, done.stderr[-3000:]
    return dict(demos=demos, out=out, stdout=done.stdout)


@pytest.fixture(scope="module")
def dataset(full_run):
    """build_dataset on the 2 recorded demos, as 04_train.main builds it for the `full` variant."""
    cfg = train.Config(demos_dir=str(full_run["demos"]), demos="one_step=2,pick=2")
    files = sorted(str(p) for p in full_run["demos"].glob("episode_*.npz"))
    return train.build_dataset(cfg, files, policy_lib.VARIANTS["full"]), cfg


# --- the script as a user runs it -----------------------------------------------------------------
def test_full_records_demos_trains_and_writes_the_run_folder(full_run):
    assert len(list(full_run["demos"].glob("episode_*.npz"))) == 2  # recorded what was missing ...
    assert "recording 1 expert demos (one_step)" in full_run["stdout"]
    assert "(pick)" not in full_run["stdout"]  # ... and only that
    out = full_run["out"]
    header, rows = read_csv(out / "loss.csv")
    assert header == ["step", "action_l1", "ground_ce", "samples_per_s"]
    assert [row[0] for row in rows] == [2, 4, 6]  # one row every --log-every steps
    assert all(row[1] > 0 and row[2] > 0 for row in rows)  # full: both terms of Eq. (6) are trained
    assert (out / "loss.png").stat().st_size > 0  # >= 2 log rows: the curve is drawn
    policy, extra = policy_lib.load_checkpoint(str(out / "policy.pt"))
    assert isinstance(policy, policy_lib.VPPolicy)
    assert policy.cfg.variant == "full" and policy.image_names == ("third", "prompt", "wrist")
    assert extra["step"] == 6 and extra["demos"] == 4  # 2 one-step + 2 pick demos
    assert extra["demo_seeds"] == [1000, 1003]  # evaluation refuses these scene seeds (05_rollout)
    assert [row[0] for row in extra["history"]] == [2, 4, 6]
    assert extra["train_config"]["variant"] == "full"
    # the normalisation came from the data, not the defaults (mean 0, std 1)
    assert not torch.allclose(policy.action_std, torch.ones(4))


def test_no_prompt_trains_without_grounding_and_skips_the_curve_for_one_row(full_run, tmp_path):
    out = tmp_path / "no_prompt"
    done = train_on(full_run["demos"], out, "--variant", "no_prompt", "--steps", "2", "--log-every", "5")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "recording" not in done.stdout  # the demos on disk are enough
    policy, extra = policy_lib.load_checkpoint(str(out / "policy.pt"))
    assert policy.cfg.variant == "no_prompt" and policy.image_names == ("third", "wrist")
    _, rows = read_csv(out / "loss.csv")
    assert [row[0] for row in rows] == [2]  # the last step is always logged
    assert rows[0][2] == 0.0  # lambda = 0: no grounding loss is computed
    assert not (out / "loss.png").exists()  # a single point is no curve


def test_resume_continues_from_the_saved_step_and_keeps_the_history(full_run, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(full_run["out"], out)
    _, before = policy_lib.load_checkpoint(str(out / "policy.pt"))
    done = train_on(
        full_run["demos"], out, "--variant", "full", "--steps", "10", "--log-every", "2", "--resume"
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resumed from step 6" in done.stdout
    _, after = policy_lib.load_checkpoint(str(out / "policy.pt"))
    assert after["step"] == 10  # 4 more steps, not 10 new ones
    assert after["history"][:3] == before["history"]  # the old rows are kept ...
    assert [row[0] for row in after["history"]] == [2, 4, 6, 8, 10]  # ... and the new ones appended
    _, rows = read_csv(out / "loss.csv")
    assert [row[0] for row in rows] == [2, 4, 6, 8, 10]
    import json

    stats = json.load(open(out / "train_stats.json"))  # the totals of both segments, not the last one's
    assert stats["steps"] == 10 and stats["samples"] == 10 * 32


def test_resume_with_another_variant_is_one_line_not_a_traceback(full_run, tmp_path):
    out = tmp_path / "other"
    shutil.copytree(full_run["out"], out)
    done = train_on(full_run["demos"], out, "--variant", "no_prompt", *TINY, "--resume")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "'full'" in lines[0] and "--resume" in lines[0]


def test_a_bad_variant_exits_2_with_one_line():
    done = run_train("--variant", "nope", "--steps", "1")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr
    assert "full" in lines[0] and "no_prompt" in lines[0] and "'nope'" in lines[0]  # says what is expected


def test_a_negative_grounding_weight_exits_2_before_recording_anything(tmp_path):
    demos = tmp_path / "demos"
    done = run_train(
        "--lambda-ground",
        "-1",
        "--demos",
        "one_step=1",
        "--steps",
        "1",
        "--demos-dir",
        str(demos),
        "--out",
        str(tmp_path / "out"),
    )
    assert done.returncode == 2 and done.stderr == "error: --lambda-ground must be >= 0, got -1\n"
    assert not demos.exists() and not (tmp_path / "out").exists()


def test_a_damaged_demo_file_ends_training_in_one_line_naming_it_and_stays_as_it_is(full_run, tmp_path):
    demos = tmp_path / "demos"
    shutil.copytree(full_run["demos"], demos)
    damaged = demos / "episode_00001.npz"
    damaged.write_bytes(damaged.read_bytes()[:5000])  # an interrupted copy, say
    before = {p.name: p.read_bytes() for p in demos.glob("episode_*.npz")}
    done = run_train(
        "--demos", "one_step=2", "--steps", "1", "--demos-dir", str(demos), "--out", str(tmp_path / "out")
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {damaged} is not a readable episode")
    assert {
        p.name: p.read_bytes() for p in demos.glob("episode_*.npz")
    } == before  # not rewritten, none added


# --- the pieces, against oracles ------------------------------------------------------------------
def test_chunk_targets_hand_computed_example():
    actions = np.array(
        [[0.01, 0.00, 0.00, 0.0], [0.00, 0.02, 0.00, 1.0], [0.00, 0.00, -0.03, 1.0]], np.float32
    )
    hold = [0.0, 0.0, 0.0, 1.0]  # past the end: no motion, the last grip command
    expected = np.array(
        [
            [actions[0], actions[1], actions[2], hold],
            [actions[1], actions[2], hold, hold],
            [actions[2], hold, hold, hold],
        ],
        np.float32,
    )
    got = train.chunk_targets(actions, 4)
    assert got.shape == (3, 4, 4)
    np.testing.assert_array_equal(got, expected)
    # an open gripper at the end holds open
    opened = actions.copy()
    opened[-1, 3] = 0.0
    np.testing.assert_array_equal(train.chunk_targets(opened, 2)[-1], [opened[-1], [0, 0, 0, 0]])


def test_dataset_from_recorded_demos_has_the_contract_shapes(dataset):
    data, cfg = dataset
    n = len(data["key"])
    assert data["images"].shape == (n, 3, 3, cfg.resolution, cfg.resolution)  # third, prompt, wrist
    assert data["images"].dtype == torch.uint8
    assert data["chunks"].shape == (n, cfg.chunk, 4) and data["proprio"].shape == (n, 4)
    assert data["text"].shape[0] == n and data["answers"].shape[0] == n
    assert data["key"][0]  # the first frame of the first episode is a key frame
    assert 2 <= int(data["key"].sum()) < n // 4  # the first frames and the events: few


def test_grounding_term_reaches_omega_only(dataset):
    """Eq. (6): lambda * CE(grounding) is back-propagated only through omega. On real annotated
    frames the CE term gives psi exactly zero gradient and omega (LM head and the image encoder,
    which must learn to read the prompt) a non-zero one, while the L1 term does reach psi."""
    data, cfg = dataset
    torch.manual_seed(0)
    policy = policy_lib.VPPolicy(
        policy_lib.Config(variant="full", resolution=cfg.resolution, chunk=cfg.chunk), data["vocab"]
    )
    action_idx = torch.arange(8)
    key_idx = torch.nonzero(data["key"])[:, 0]
    action_loss, ground_loss = train.training_step(policy, policy, data, action_idx, key_idx, 0.1)
    assert ground_loss.item() > 0
    psi, omega = policy.psi_parameters(), policy.omega_parameters()
    assert psi and omega and len(psi) + len(omega) == len(list(policy.parameters()))
    psi_grads = torch.autograd.grad(ground_loss, psi, retain_graph=True, allow_unused=True)
    assert all(g is None or torch.count_nonzero(g) == 0 for g in psi_grads)
    named = dict(
        zip(
            [id(p) for p in omega],
            torch.autograd.grad(ground_loss, omega, retain_graph=True, allow_unused=True),
        )
    )
    assert id(policy.lm_head.weight) in named and named[id(policy.lm_head.weight)] is not None
    assert torch.count_nonzero(named[id(policy.lm_head.weight)]) > 0
    encoder_grads = [named[id(p)] for p in policy.encoder.parameters()]
    assert any(g is not None and torch.count_nonzero(g) > 0 for g in encoder_grads)
    # the check above could pass for a psi cut off from everything; the action term must reach it
    action_psi = torch.autograd.grad(action_loss, psi, allow_unused=True)
    assert all(g is not None and torch.count_nonzero(g) > 0 for g in action_psi)


def test_random_shifts_move_all_views_of_a_sample_together_and_never_the_key_frames(dataset):
    data, cfg = dataset
    images = data["images"][:6]  # (6, 3 views, 3, R, R)
    shifted = train.shift_images(images, 3, torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape and shifted.dtype == torch.uint8
    R, moved = cfg.resolution, 0
    for original, new in zip(images, shifted):  # one (dy, dx) per sample explains every view at once
        padded = torch.nn.functional.pad(original.flatten(0, 1).float(), (3,) * 4, mode="replicate")
        fits = [
            (dy, dx)
            for dy in range(7)
            for dx in range(7)
            if torch.equal(padded[:, dy : dy + R, dx : dx + R].to(torch.uint8).view_as(new), new)
        ]
        assert fits, "a sample's views were not shifted by one common offset"
        moved += fits[0] != (3, 3)
    assert moved >= 4  # 6 samples, 49 offsets: (almost) all of them move
    seen = []
    policy = policy_lib.VPPolicy(
        policy_lib.Config(variant="full", resolution=cfg.resolution, chunk=cfg.chunk), data["vocab"]
    )
    original_forward = policy.forward

    def spy(images, *args, **kwargs):
        seen.append((images.clone(), len(args) + len(kwargs) > 2))  # (images, has answer ids)
        return original_forward(images, *args, **kwargs)

    policy.forward = spy
    key_idx = torch.nonzero(data["key"])[:, 0]
    train.training_step(
        policy,
        policy,
        data,
        torch.arange(4),
        key_idx,
        0.1,
        pixels=lambda batch: train.shift_images(batch, 3, torch.Generator().manual_seed(1)),
    )
    (action_images, _), (key_images, has_answers) = seen
    assert has_answers and torch.equal(
        key_images, data["images"][key_idx]
    )  # JSON answers are unshifted pixels
    assert not torch.equal(action_images, data["images"][:4])
    assert run_train("--shift-px", "32").returncode == 2


def test_learning_rate_factor_warmup_then_cosine_to_ten_percent():
    cfg = train.Config(warmup=10, steps=110)

    def formula(step):  # linear warm-up over 10 steps, then 0.1 + 0.9 * (1 + cos(pi * p)) / 2
        if step < 10:
            return (step + 1) / 10
        p = min((step - 10) / 100, 1.0)
        return 0.1 + 0.45 * (1 + math.cos(math.pi * p))

    for step in (0, 1, 4, 9, 10, 11, 35, 60, 85, 109, 110, 500):
        assert train.learning_rate_factor(step, cfg) == pytest.approx(formula(step), abs=1e-12), step
    assert train.learning_rate_factor(0, cfg) == pytest.approx(0.1)  # hand values
    assert train.learning_rate_factor(9, cfg) == pytest.approx(1.0)
    assert train.learning_rate_factor(60, cfg) == pytest.approx(0.55)  # half way: half of the 0.9 left
    assert train.learning_rate_factor(110, cfg) == pytest.approx(0.1)
    assert train.learning_rate_factor(10_000, cfg) == pytest.approx(0.1)  # never below the floor


# --- torchrun: two processes, gloo -----------------------------------------------------------------
# How a start-up race of two gloo processes on a busy machine shows: the rendezvous port (torchrun
# --standalone asks the OS for a free one) or a peer's socket was not ready in time. Such a start is
# tried again, at most three times; any other failure, or a third race, fails the test.
STARTUP_RACE = (
    "Address already in use",
    "Connection refused",
    "Connection reset by peer",
    "RendezvousTimeoutError",
    "Gloo connectFullMesh failed",
)


def torchrun(args, tmp_path):
    """`python -m torch.distributed.run --standalone --nproc_per_node=2 ARGS` -> the finished process; a
    start-up race is tried again (STARTUP_RACE). Skips where this torch has no gloo or no torchrun."""
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("this torch build has no gloo backend")
    if importlib.util.find_spec("torch.distributed.run") is None:
        pytest.skip("torch.distributed.run (torchrun) is not available")
    for _attempt in range(3):
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args]
        done = subprocess.run(
            command, cwd=ROOT, env=one_thread_env(), capture_output=True, text=True, timeout=300
        )
        if done.returncode == 0 or not any(race in done.stdout + done.stderr for race in STARTUP_RACE):
            break
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    return done


# One step of 04_train.train_loop, in one process or as one rank of two, on fixed frames: the loop's two draws
# (the action batch, then the key frames' places in the key pool) are replaced by the rows below. Rank r of 2
# takes the rows r::2 of the 16 action frames; one process takes all 16 ("all") or rank 0's 8 ("half").
# Every process takes the same 4 key frames (one process: those 4 twice), so the grounding term's mean is
# the same in each: the two-process step must then be the one-process step with twice the batch, grounding
# gradients (through the bare policy, beside DDP) included.
ONE_STEP = """
import importlib, sys
import torch
sys.path.insert(0, {root!r})
train, policy_lib = importlib.import_module("04_train"), importlib.import_module("03_policy")
rows, out, world_size, share = {rows!r}, sys.argv[1], int(sys.argv[2]), sys.argv[3]
rank, _ = train.setup_distributed()
actions = rows["action"] if share == "all" else rows["action"][rank::2]
keys = rows["key"] * (2 if world_size == 1 else 1)
cfg = train.Config(demos_dir={demos!r}, demos={mix!r}, steps=1, warmup=1, log_every=1, precision="fp32",
                   batch=len(actions), key_batch=len(keys), out=out)
data = train.build_dataset(cfg, train.ensure_demos(cfg), policy_lib.VARIANTS["full"])
torch.manual_seed(0)
policy, optimizer = train.make_policy(cfg, data)
ddp_policy = train.ddp_wrapper(policy, 0.1, world_size)
draws = iter([torch.tensor(actions), torch.tensor(keys)])
torch.randint = lambda high, size, generator=None: next(draws)
run = dict(rank=rank, world_size=world_size, start_step=0, history=[], segments={{}}, lambda_ground=0.1,
           generator=None, words=lambda ids: ids, pixels=lambda images: images, data_stats={{}})
assert train.train_loop(cfg, ddp_policy, policy, optimizer, data, run, []) == 1
if rank == 0:
    torch.save(policy.state_dict(), out + "/params.pt")
"""


def test_two_ddp_processes_take_the_step_of_one_process_with_twice_the_batch(session_demos, tmp_path):
    """torchrun with 2 processes, one step: the parameters equal those of one process with the two batches
    together, within float tolerance (DDP averages the gradients of both terms of Eq. 6). One process with
    half the batch moves them differently: the comparison can tell the two apart."""
    rows = dict(action=list(range(0, 96, 6)), key=[0, 1, 2, 3])  # frames of the 4 demos; key-pool places
    script = tmp_path / "one_step.py"
    script.write_text(
        ONE_STEP.format(root=ROOT, rows=rows, demos=str(session_demos["dir"]), mix=session_demos["demos"])
    )
    outs = {name: tmp_path / name for name in ("two", "all", "half")}
    for out in outs.values():
        out.mkdir()
    torchrun([str(script), str(outs["two"]), "2", "split"], tmp_path)
    for share in ("all", "half"):
        done = run_script(str(script), str(outs[share]), "1", share, env=one_thread_env())
        assert done.returncode == 0, done.stderr[-3000:]
    two, one, half = (torch.load(outs[name] / "params.pt") for name in ("two", "all", "half"))
    assert two.keys() == one.keys()
    tolerance = 0.01 * train.Config.lr_omega  # 1% of one step's size (Adam's first step is ~lr per parameter)
    for name in one:  # measured: at most 8e-7 apart, float rounding of the averaged gradients
        torch.testing.assert_close(two[name], one[name], rtol=0, atol=tolerance, msg=name)
    moved = max((half[name] - one[name]).abs().max().item() for name in one if one[name].is_floating_point())
    assert moved > 10 * tolerance  # half the batch is another step (measured: 2e-3 apart): the check can tell


def test_torchrun_trains_the_baseline_and_only_rank_0_saves(full_run, tmp_path):
    """The script under torchrun, no_prompt: lambda = 0 never uses the LM head, so DDP must be told
    (find_unused_parameters) or the second step waits for its gradients forever."""
    out = tmp_path / "ddp"
    done = torchrun(
        [
            "04_train.py",
            "--variant",
            "no_prompt",
            "--demos",
            "one_step=2,pick=2",
            "--steps",
            "4",
            "--log-every",
            "2",
            "--demos-dir",
            str(full_run["demos"]),
            "--out",
            str(out),
        ],
        tmp_path,
    )
    assert done.stdout.count("saved ") == 1  # only rank 0 logs and saves
    _, extra = policy_lib.load_checkpoint(str(out / "policy.pt"))
    assert extra["step"] == 4 and [row[0] for row in extra["history"]] == [2, 4]


def test_demo_mix_records_each_task_family_in_its_own_folder(full_run):
    """--demos two_step=1,grid=1 add families beside the one-step demos (make paper's mix), in the registry's
    order however the flag lists them; the grid demos' place frames carry the named cell's box as prompt."""
    rollout, prompts = load("00_world"), load("02_prompts")
    one_step = sorted(full_run["demos"].glob("episode_*.npz"))
    cfg = train.Config(demos_dir=str(full_run["demos"]), demos="pick=1,grid=1,one_step=2,two_step=1")
    files = train.ensure_demos(cfg)
    assert len(files) == 5 and sorted(full_run["demos"].glob("episode_*.npz")) == one_step  # untouched
    tasks = [rollout.load_episode(f)["scene"]["task"] for f in files]
    assert tasks == ["one_step", "one_step", "two_step", "grid", "pick"]
    grid = rollout.load_episode(files[-2])
    cell = load("tasks.grid").cell_name(grid["scene"]["place_cell"])
    frames = prompts.annotate(grid)
    place = [f for f in frames if f["phase"] == "place"]
    assert place and all(f["target_location"] == cell for f in place)
    x1, y1, x2, y2 = grid["registry"][cell]
    assert all(abs(a - b) <= 1 for f in place for a, b in zip(f["box"], (x1, y1, x2, y2)))
    assert train.ensure_demos(cfg) == files  # enough on disk: nothing recorded again


def ensure_demos_side_by_side(tmp_path, config, printed):
    """Two processes call 04_train.ensure_demos(Config(demos_dir=tmp/demos, **config)) at once, as make demo's
    two trainings do; each prints `printed` (an expression of `files`) last. -> [(stdout, stderr)] of both."""
    code = (
        "import importlib, sys; sys.path.insert(0, {root!r}); train = importlib.import_module('04_train');"
        "files = train.ensure_demos(train.Config(demos_dir={demos!r}, **{config!r})); print({printed})"
    ).format(root=ROOT, demos=str(tmp_path / "demos"), config=config, printed=printed)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            cwd=ROOT,
            env=one_thread_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    return outs


def test_two_trainings_started_together_record_each_family_once_and_list_the_same_files(tmp_path):
    """make paper --workers 2 starts two trainings at once on empty demo folders: a lock lets one record a
    family while the other records another or waits (without it, both wrote episode 0). Each family is
    recorded once, and both processes list the same files."""
    outs = ensure_demos_side_by_side(tmp_path, dict(demos="one_step=2,pick=2"), "files")
    assert outs[0][0].strip().splitlines()[-1] == outs[1][0].strip().splitlines()[-1]
    printed = "".join(out for out, _ in outs)
    assert printed.count("demos (one_step)") == 1 and printed.count("demos (pick)") == 1
    for folder in ("demos", "demos_pick"):
        assert sorted(p.name for p in (tmp_path / folder).glob("episode_*")) == [
            "episode_00000.npz",
            "episode_00001.npz",
        ], folder


# The views each variant trains on (03_policy.VARIANTS), written out by hand: "raw" is the camera frame as it
# is; "crosshair" and "point" the third-person frame with that prompt while picking and the box while placing;
# "both" the crosshair and the box on every frame (no decomposition).
VIEWS = {
    "full": ("raw third", "crosshair", "raw wrist"),
    "no_prompt": ("raw third", "raw wrist"),
    "no_grounding": ("raw third", "crosshair", "raw wrist"),
    "all_frame_grounding": ("raw third", "crosshair", "raw wrist"),
    "point": ("raw third", "point", "raw wrist"),
    "direct_overlay": ("crosshair", "raw wrist"),
    "no_decomposition": ("raw third", "both", "raw wrist"),
}


def painted(view, raw):
    """(R, R) bool: the pixels a prompt changed, each of which must be white or black."""
    changed = (view != raw).any(0)
    colour = view.permute(1, 2, 0)[changed]  # (n, 3)
    assert bool(((colour == 0) | (colour == 255)).all()), "a prompt pixel that is neither white nor black"
    return changed


def near(changed, xy, radius):
    """Whether every changed pixel lies within `radius` px (Chebyshev) of xy, and some does."""
    ys, xs = torch.nonzero(changed, as_tuple=True)
    return len(xs) > 0 and bool(((xs - xy[0]).abs().maximum((ys - xy[1]).abs()) <= radius).all())


@pytest.mark.parametrize("variant", sorted(VIEWS))
def test_each_variant_trains_on_its_own_views_with_its_own_prompts(session_demos, variant):
    """On a recorded demo, a raw view is exactly the camera frame; a drawn view differs from the third-person
    frame only by white and black pixels, and where: while picking, only around the crosshair (the crosshair
    leaves its centre free, the point fills it); while placing, only on the box's outline; without
    decomposition both on every frame. Oracle: the geometry the annotation stores, scaled to R px."""
    assert set(VIEWS) == set(policy_lib.VARIANTS)
    cfg = train.Config(demos_dir=str(session_demos["dir"]), demos=session_demos["demos"])
    path = session_demos["files"][0]
    data = train.build_dataset(cfg, [path], policy_lib.VARIANTS[variant])
    episode, frames = train.annotations(path)
    R = cfg.resolution

    def to_px(v):  # a 224-px coordinate on the R-px image (pixel centres onto pixel centres)
        return round((v + 0.5) * R / 224 - 0.5)

    assert data["images"].shape[1] == len(VIEWS[variant])
    phases = set()
    for t, frame in enumerate(frames):
        third, wrist = (policy_lib.images_to_tensor([episode[name][t]], R)[0] for name in ("third", "wrist"))
        for view, kind in zip(data["images"][t], VIEWS[variant]):
            if kind.startswith("raw"):
                assert torch.equal(view, third if kind == "raw third" else wrist), (t, kind)
                continue
            changed, phase = painted(view, third), frame["phase"]
            x, y = (to_px(v) for v in frame["crosshair"])
            x1, y1, x2, y2 = (to_px(v) for v in frame["box"])
            on_box = torch.zeros_like(changed)
            on_box[max(y1 - 2, 0) : y2 + 3, max(x1 - 2, 0) : x2 + 3] = True
            on_box[y1 + 3 : y2 - 2, x1 + 3 : x2 - 2] = False  # the outline's band, 2 px either side
            if kind == "both":
                assert near(changed & ~on_box, (x, y), 7) and (changed & on_box).any(), t
            elif phase == "pick":
                assert near(changed, (x, y), 7), (t, kind)  # arms end 6 px out, outline included
                centre = view[:, y, x] if 0 <= x < R and 0 <= y < R else None
                assert centre is None or bool((centre == 255).all()) == (kind == "point"), (t, kind)
            else:
                assert changed.any() and not (changed & ~on_box).any(), (t, kind)  # the box alone
            phases.add(phase)
    assert "prompt" not in policy_lib.VARIANTS[variant]["images"] or phases == {"pick", "place"}


def test_hook_demos_are_a_family_of_their_own_annotated_with_the_tasks_event(tmp_path, monkeypatch):
    """--demos hook=1 records tool-use demos (tasks/hook.py) with that task's seed into demos_dir_hook; their
    annotation runs the planner on the task's z_rise event (key frames at t = 0 and the three rises), and the
    cache is keyed by that event too: a task whose EVENT changed is annotated again, not read from the
    cache."""
    hook = load("tasks.hook")
    cfg = train.Config(demos_dir=str(tmp_path / "demos"), demos="hook=1")
    assert train.demo_families(cfg) == [("hook", 1, str(tmp_path / "demos_hook"), hook.TASK.demo_seed)]
    files = train.ensure_demos(cfg)
    assert files == [str(tmp_path / "demos_hook" / "episode_00000.npz")]
    episode, frames = train.annotations(files[0])
    assert episode["scene"]["task"] == "hook" and episode["meta"]["seed"] == hook.TASK.demo_seed
    assert sum(f["key_frame"] for f in frames) == 1 + len(hook.RISES) and frames[-1]["phase"] == "place"
    monkeypatch.setattr(
        train.common_lib, "planner_event", lambda task: "gripper"
    )  # as if the task's EVENT changed
    _, by_grip = train.annotations(files[0])
    assert sum(f["key_frame"] for f in by_grip) == 2 and by_grip[-1]["phase"] == "pick"
    assert len(list((tmp_path / "demos_hook" / ".annotations").iterdir())) == 2  # one cache per event
    monkeypatch.undo()
    assert train.annotations(files[0])[1] == frames


@pytest.mark.parametrize(
    "demos, message",
    [
        ("one_step=0", "at least one family"),
        ("200", "TASK=COUNT"),
        ("one_step=2,pick=x", "TASK=COUNT"),
        ("juggle=3", "unknown task 'juggle'"),
    ],
)
def test_the_demos_flag_names_registered_tasks_with_counts(demos, message):
    """--demos TASK=COUNT,...: a bad syntax or a task the registry lacks is one line saying what was expected,
    exit code 2, from the command line as from Config."""
    with pytest.raises(load("00_world").UserError, match=message):
        train.Config(demos=demos)
    done = run_train("--demos", demos, "--steps", "1")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_the_demos_flag_takes_each_familys_seed_and_folder_from_its_task():
    """The seeds are each task's TASK.demo_seed (one_step 1000 ... pnp 1006, fixed: a demo folder on disk
    stays valid), the folders demos_dir and demos_dir_<task>, in the registry's order whatever the flag's."""
    cfg = train.Config(demos_dir="d", demos=",".join(f"{name}=1" for name in reversed(load("tasks").TASKS)))
    assert train.demo_families(cfg) == [
        ("one_step", 1, "d", 1000),
        ("two_step", 1, "d_two_step", 1001),
        ("grid", 1, "d_grid", 1002),
        ("pick", 1, "d_pick", 1003),
        ("hook", 1, "d_hook", 1004),
        ("sort", 1, "d_sort", 1005),
        ("pnp", 1, "d_pnp", 1006),
    ]
