"""Tests of the tool-use study (tools/hook_study.py, `make hook`): its plan in a dry run, one budget for both
trained arms at seeds 0, 1, 2, the gripper-events arm on full's checkpoints, the report and figure on fake
records (nothing is trained), and the key-frame strip of one recorded demo."""

import json
import os
import sys

import cv2
from conftest import ROOT, flags_of, load, study_record

sys.path.insert(0, os.path.join(ROOT, "tools"))
study = load("hook_study")
runner = load("runner")
experiments = load("experiments")
SEEDS = (0, 1, 2)


def test_both_trained_arms_share_one_budget_at_three_seeds():
    trainings = [flags_of(j["command"]) for j in runner.plan(study.HOOK) if j["kind"] == "train"]
    assert sorted((f["--variant"], f["--seed"]) for f in trainings) == sorted(
        (v, str(s)) for v in ("full", "no_prompt") for s in SEEDS
    )
    shared = [{k: v for k, v in f.items() if k not in ("--variant", "--out", "--seed")} for f in trainings]
    assert all(s == shared[0] for s in shared)
    assert (shared[0]["--demos"], shared[0]["--steps"], shared[0]["--batch"]) == ("hook=120", "4000", "32")
    assert all(f["--out"] == f"runs/hook/{f['--variant']}_s{f['--seed']}" for f in trainings)


def test_every_arm_meets_the_same_scenes_and_the_gripper_arm_runs_fulls_checkpoints_with_gripper_events():
    jobs = runner.plan(study.HOOK)
    evals = {
        (j["key"]["arm"], j["key"]["train_seed"], j["key"]["cell"]): (j, flags_of(j["command"]))
        for j in jobs
        if j["kind"] == "eval"
    }
    assert set(evals) == {(a, s, c) for a in study.ARMS for s in SEEDS for c in study.CELLS}
    for (arm, seed, cell), (job, f) in evals.items():
        assert (f["--task"], f["--split"], f["--seed"], f["--episodes"]) == ("hook", cell, "0", "50")
        variant = "no_prompt" if arm == "no_prompt" else "full"
        assert f["--policy"] == f"runs/hook/{variant}_s{seed}/policy.pt"
        assert job["needs"] == f"runs/hook/{variant}_s{seed}/train_done.json"
        assert jobs.index(job) > next(
            i for i, j in enumerate(jobs) if j["result"] == job["needs"]
        )  # trained first
        assert f.get("--event") == ("gripper" if arm == "full_gripper_events" else None)
    gifs = sorted(f["--gif"] for _, f in evals.values() if "--gif" in f)
    assert gifs == sorted(f"results/hook/gifs/{a}_id.gif" for a in study.ARMS)
    assert all(evals[(a, 0, "id")][1]["--gif-episodes"] == "1" for a in study.ARMS)


def test_the_verdicts_are_over_training_seeds():
    """The report decides by stats.compare over HOOK_RULE's three seeds and names the rule the run was fixed
    with; the same gap at one seed only is no verdict."""
    assert study.HOOK_RULE["training_seeds"] == SEEDS
    text = study.report_markdown(fake_records())
    assert "| full better |" in text and "Re-analysed with the seed-level procedure" in text
    assert study.HOOK_RULE["claim"] in text
    one_seed = {k: r for k, r in fake_records().items() if k[1] == 0}
    assert "| full better |" not in study.report_markdown(one_seed)


# --- The report from fake records --------------------------------------------------------------------------
def fake_record(arm, seed, cell, outcomes, failures):
    """A record as 05_rollout.py writes it (with the job's key), made under HOOK_RULE."""
    variant = "no_prompt" if arm == "no_prompt" else "full"
    command = [
        "05_rollout.py",
        "--policy",
        f"runs/hook/{variant}_s{seed}/policy.pt",
        "--task",
        "hook",
        "--split",
        cell,
    ]
    command += ["--event", "gripper"] if arm == "full_gripper_events" else []
    return study_record(
        study.HOOK_RULE,
        variant,
        seed,
        cell,
        outcomes,
        failures,
        provenance=dict(task="hook", split=cell, command=command),
        arm=arm,
        control_steps_per_s=120.0,
        planner_calls_per_episode=4.0,
    )


def fake_records():
    """Every cell: full solves the first 30 of 50 episodes; with gripper events the first 10; the baseline the
    first 32 at seed 0 (2 more than full) and the first 25 at seeds 1 and 2 (5 fewer)."""
    records = {}
    for seed in SEEDS:
        for cell in study.CELLS:
            baseline = 32 if seed == 0 else 25
            for arm, solved, failures in (
                ("full", 30, {"timeout": 12, "spilled": 8}),
                ("full_gripper_events", 10, {"wrong_container": 25, "timeout": 15}),
                ("no_prompt", baseline, {"wrong_container": 50 - baseline}),
            ):
                records[(arm, seed, cell)] = fake_record(
                    arm, seed, cell, [1] * solved + [0] * (50 - solved), failures
                )
    return records


def test_report_pairs_full_with_each_arm_by_make_papers_rule_and_names_the_failures():
    text = study.report_markdown(fake_records())
    assert f"| VP-VLA (full), z_rise events | {' | '.join(['60.0 (60 / 60 / 60)'] * 3)} | 60.0 | 50 |" in text
    assert "| VP-VLA (full), gripper events only | 20.0 (20 / 20 / 20) |" in text and "| 20.0 | - |" in text
    assert "| no prompt (baseline) | 54.7 (64 / 50 / 50) |" in text and "| 54.7 | 30 |" in text
    # failures summed over the three seeds, beside the rates
    assert "| VP-VLA (full), gripper events only | wrong_container 75, timeout 45 |" in text
    assert "| VP-VLA (full), z_rise events | timeout 36, spilled 24 |" in text
    # gripper events: 20 scenes only full solved per seed and cell, every seed alike:
    # the interval is the scenes'
    assert (
        "| VP-VLA (full), gripper events only | id | +40.0 / +40.0 / +40.0 | +40.0 [+19.1, +60.9] | 1.00 | "
        "full better |" in text
    )
    assert (
        "| VP-VLA (full), gripper events only | all cells | +40.0 / +40.0 / +40.0 | +40.0 [+27.8, +52.2] |"
        in text
    )
    # the baseline: seed 0 goes the other way (-4 points over the three cells):
    # three seeds cannot resolve +5.3
    row = next(line for line in text.splitlines() if line.startswith("| no prompt (baseline) | all cells |"))
    assert "| -4.0 / +10.0 / +10.0 | +5.3 [-15.8, +26.5] | 0.67 | not resolved |" in row
    assert "27 of 27 cells measured" in text and "Every record was made under this rule" in text
    assert "## The key frames" not in text  # none given


def test_report_names_records_made_otherwise_than_the_rule_says():
    records = fake_records()
    records[("full_gripper_events", 0, "id")]["provenance"]["command"] = ["05_rollout.py", "--task", "hook"]
    records[("full", 1, "ood_color")]["provenance"]["command"] += ["--event", "gripper"]
    records[("no_prompt", 2, "id")]["provenance"]["checkpoint"]["train_config"]["steps"] = 2000
    records[("full", 0, "ood_position")]["provenance"]["checkpoint"]["train_config"]["seed"] = 1
    text = study.report_markdown(records)
    assert (
        "**Records that break the rule:** full/0/ood_position: seed 1; full/1/ood_color: --event "
        "gripper; full_gripper_events/0/id: --event not given; no_prompt/2/id: steps 2000"
    ) in text


def test_figure_and_report_are_written_from_fake_records(tmp_path, monkeypatch):
    folder = tmp_path / "results" / "hook" / "records"
    folder.mkdir(parents=True)
    for (arm, seed, cell), record in fake_records().items():
        (folder / f"{arm}_s{seed}_{cell}.json").write_text(json.dumps(record))
    monkeypatch.chdir(tmp_path)
    assert study.main(study.parse_config(["--report"])) == 0
    assert (tmp_path / "results" / "hook" / "hook.png").read_bytes()[:4] == b"\x89PNG"
    assert "| +40.0 [+27.8, +52.2] |" in (tmp_path / "results" / "hook" / "RESULTS.md").read_text()


def test_the_key_frame_strip_of_a_recorded_demo_shows_the_prompt_at_each_rise(tmp_path):
    """One demo of the task's seed family: a panel at t = 0 and at each of the three rises, with the crosshair
    on the hook, then on the basket, then the bin's box; the report shows the strip and a row per key
    frame."""
    world_lib, hook = load("00_world"), load("tasks.hook")
    load("tasks.common").record(str(tmp_path / "demos_hook"), 1, seed=hook.TASK.demo_seed, task="hook")
    png = str(tmp_path / "key_frames.png")
    rows = study.write_key_frames(str(tmp_path / "demos_hook" / "episode_00000.npz"), png)
    assert rows[0]["t"] == 0 and len(rows) == 1 + len(hook.RISES)
    assert ['"point_2d"' in r["json"] for r in rows] == [True, True, False, False]
    scene = world_lib.load_episode(str(tmp_path / "demos_hook" / "episode_00000.npz"))["scene"]
    basket, bin_name = scene["pairs"][1]
    assert [r["subtask"] for r in rows] == ["pick up the hook", f"pick up the {basket}"] + [
        f"place the {basket} in the {bin_name}"
    ] * 2
    assert cv2.imread(png).shape == (224 + 36, len(rows) * (224 + 4), 3)
    text = study.report_markdown({}, key_frames=rows)
    assert "![key frames of a hook demo](key_frames.png)" in text
    assert f"| {rows[1]['t']} | {rows[1]['z_m']:.3f} | pick up the {basket} | `{rows[1]['json']}` |" in text


def test_key_frames_are_kept_in_results_for_a_checkout_without_demos(tmp_path, monkeypatch):
    """data/ is not committed: the report of a fresh checkout reads the key-frame rows the run kept in
    results/."""
    kept = tmp_path / "key_frames.json"
    monkeypatch.setattr(study, "DEMO", str(tmp_path / "no_demos" / "episode_00000.npz"))
    assert study.kept_key_frames(str(kept)) is None
    rows = [dict(t=0, z_m=0.2, subtask="pick up the hook", json='{"point": [1, 2]}')]
    kept.write_text(json.dumps(rows))
    assert study.kept_key_frames(str(kept)) == rows
