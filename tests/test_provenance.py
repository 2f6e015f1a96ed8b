"""Every record 05_rollout.py writes says where it came from (commit, command, seeds, checkpoint, torch and
threads), the study's job runner completes it (machine, timestamp, the training's commit, wall time, threads,
precision used and hashes), and one checkpoint on one scene gives one outcome whatever the thread count."""

import hashlib
import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import runner  # noqa: E402


def run(args, threads, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), TQDM_DISABLE="1")
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    base = tmp_path_factory.mktemp("provenance")
    done = run(
        [
            "04_train.py",
            "--variant",
            "full",
            "--demos",
            "one_step=2,pick=1",
            "--steps",
            "6",
            "--log-every",
            "3",
            "--seed",
            "3",
            "--demos-dir",
            str(base / "demos"),
            "--out",
            str(base / "run"),
        ],
        1,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return str(base / "run" / "policy.pt")


def evaluate(checkpoint, threads):
    done = run(
        ["05_rollout.py", "--policy", checkpoint, "--episodes", "3", "--seed", "7", "--max-steps", "25"],
        threads,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_record_names_its_commit_command_seeds_and_checkpoint(checkpoint):
    record = evaluate(checkpoint, 1)
    source = record["provenance"]
    head = subprocess.run(
        ["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    assert source["commit"] == (head or None) and isinstance(source["dirty"], (bool, type(None)))
    assert (
        source["command"][0] == "05_rollout.py"
        and "--seed" in source["command"]
        and checkpoint in source["command"]
    )
    assert (source["eval_seed"], source["episodes"], source["task"], source["split"]) == (
        7,
        3,
        "one_step",
        "id",
    )
    assert source["torch"] and source["cpu_capability"]
    trained = source["checkpoint"]
    assert (trained["train_seed"], trained["steps"], trained["variant"]) == (3, 6, "full")
    assert trained["demo_families"] == [
        dict(task="one_step", count=2, seed=1000),
        dict(task="pick", count=1, seed=1003),
    ]
    assert len(record["outcomes"]) == 3  # per-episode outcomes, always


def test_the_same_cell_gives_the_same_outcomes_on_one_and_two_threads(checkpoint):
    one, two = evaluate(checkpoint, 1), evaluate(checkpoint, 2)
    assert one["outcomes"] == two["outcomes"] and one["failures"] == two["failures"]
    # the policy runs on one thread whatever OMP_NUM_THREADS says: that is what makes the outcomes agree
    assert one["provenance"]["threads"] == two["provenance"]["threads"] == 1


def test_the_expert_record_has_provenance_without_a_checkpoint():
    done = run(["05_rollout.py", "--policy", "expert", "--episodes", "1", "--seed", "0"], 1)
    assert done.returncode == 0, done.stderr[-3000:]
    source = json.loads(done.stdout.strip().splitlines()[-1])["provenance"]
    assert source["eval_seed"] == 0 and "checkpoint" not in source


def test_a_study_record_is_complete(tmp_path, monkeypatch):
    """A tiny training and a 2-episode rollout through the job runner every study uses: the record names the
    machine, a timestamp, and its training's commit, wall time, threads, the precision it actually trained in
    and the sha256 of the checkpoint (the one the rollout ran) and of the demo set."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TQDM_DISABLE", "1")
    run = tmp_path / "run"
    train = dict(
        kind="train",
        result=str(run / "train_done.json"),
        command=[
            sys.executable,
            os.path.join(ROOT, "04_train.py"),
            "--variant",
            "full",
            "--demos",
            "one_step=2,pick=1",
            "--steps",
            "4",
            "--log-every",
            "2",
            "--seed",
            "5",
            "--demos-dir",
            str(tmp_path / "demos"),
            "--out",
            str(run),
        ],
    )
    evaluation = dict(
        kind="eval",
        result=str(tmp_path / "records" / "full_s5_id.json"),
        needs=train["result"],
        key=dict(variant="full", train_seed=5, cell="id"),
        command=[
            sys.executable,
            os.path.join(ROOT, "05_rollout.py"),
            "--policy",
            str(run / "policy.pt"),
            "--episodes",
            "2",
            "--seed",
            "7",
            "--max-steps",
            "20",
        ],
    )
    runner.run_jobs([train, evaluation], dry_run=False, workers=2, log_dir=str(tmp_path / "logs"))
    record = json.load(open(evaluation["result"]))
    source = record["provenance"]
    head = subprocess.run(
        ["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    assert (
        source["machine"]["cpu"]
        and source["machine"]["capability"]
        and isinstance(source["machine"]["amx"], bool)
    )
    assert source["finished"].endswith("UTC") and len(record["outcomes"]) == 2
    # the runner's progress wrapper runs the chapter as itself:
    # the same command, one line per episode in its log
    assert source["command"][0] == "05_rollout.py" and source["command"][1:3] == [
        "--policy",
        str(run / "policy.pt"),
    ]
    assert "episode 2: " in (tmp_path / "logs" / "full_s5_id.eval.log").read_text()
    training = source["training"]
    assert training["commit"] == head and training["wall_s"] > 0 and training["threads"] == 1  # two workers
    assert training["precision"] in ("fp32", "bf16")  # what `auto` resolved to, never "auto"
    assert training["precision"] == ("bf16" if source["machine"]["amx"] else "fp32")
    checkpoint = hashlib.sha256(open(run / "policy.pt", "rb").read()).hexdigest()
    assert training["checkpoint_sha256"] == source["checkpoint_sha256"] == checkpoint
    assert training["demo_files"] == 3 and len(training["demo_set_sha256"]) == 64
