"""Tests of the waste-sorting study (tools/sort_study.py, `make sort`): its plan in a dry run, one budget and
three training seeds for both arms, and the report and figure on fake records (nothing is trained)."""

import json
import os
import sys

from conftest import ROOT, flags_of, load, study_record

sys.path.insert(0, os.path.join(ROOT, "tools"))
study = load("sort_study")
runner = load("runner")


def test_both_arms_share_one_budget_and_three_seeds_and_meet_the_same_scenes():
    jobs = runner.plan(study.SORT)
    trainings = [flags_of(j["command"]) for j in jobs if j["kind"] == "train"]
    assert sorted((f["--variant"], f["--seed"]) for f in trainings) == [
        (arm, seed) for arm in ("full", "no_prompt") for seed in ("0", "1", "2")
    ]
    shared = [{k: v for k, v in f.items() if k not in ("--variant", "--out", "--seed")} for f in trainings]
    assert all(s == shared[0] for s in shared) and shared[0]["--demos"] == "sort=300"
    assert {f["--out"] for f in trainings} == {
        f"runs/sort/{f['--variant']}_s{f['--seed']}" for f in trainings
    }
    evals = [(j, flags_of(j["command"])) for j in jobs if j["kind"] == "eval"]
    assert sorted((j["key"]["variant"], j["key"]["train_seed"], e["--split"]) for j, e in evals) == sorted(
        (arm, seed, cell) for arm in study.ARMS for seed in (0, 1, 2) for cell in study.CELLS
    )
    for (
        job,
        e,
    ) in evals:  # each checkpoint on its own seed's scenes... which are the same scenes for every one
        assert e["--policy"] == f"runs/sort/{job['key']['variant']}_s{job['key']['train_seed']}/policy.pt"
        assert job["needs"] == os.path.join(os.path.dirname(e["--policy"]), "train_done.json")
    assert {(e["--task"], e["--seed"]) for _, e in evals} == {("sort", "0")}
    assert {(e["--split"], e["--episodes"]) for _, e in evals} == {
        ("id", "60"),
        ("ood_object", "60"),
        ("ood_position", "60"),
    }
    gifs = [e["--gif"] for _, e in evals if "--gif" in e]
    assert sorted(gifs) == [
        "results/sort/gifs/full_ood_object.gif",
        "results/sort/gifs/no_prompt_ood_object.gif",
    ]
    # seed by seed: every job of seed 0 comes before any of seed 1, so a run stopped early has whole seeds
    order = [
        int(flags_of(j["command"])["--seed"]) if j["kind"] == "train" else j["key"]["train_seed"]
        for j in jobs
    ]
    assert order == sorted(order)


def fake_record(arm, seed, cell, outcomes, targets, failures):
    """A record as 05_rollout.py writes it, made under SORT_RULE, with per-episode outcomes and targets."""
    per_object = {}
    for target, outcome in zip(targets, outcomes):
        tally = per_object.setdefault(target, {"successes": 0, "trials": 0})
        tally["successes"], tally["trials"] = tally["successes"] + outcome, tally["trials"] + 1
    return study_record(
        study.SORT_RULE, arm, seed, cell, outcomes, failures, per_object=per_object, control_steps_per_s=70.0
    )


def fake_records(episodes=60, seeds=(0, 1, 2)):
    """ood_object: full solves every episode but the first, the baseline every third one (0, 3, 6, ...), at
    every seed; the novel objects take turns as the target. id: both solve everything but the baseline's seed
    1, which fails its first 6 episodes and solves the rest."""
    records = {}
    novel = ["red shoe", "scrambled cube", "pear", "carrot", "blue cup", "sponge"] * (episodes // 6)
    full = [0] + [1] * (episodes - 1)
    baseline = [1 if i % 3 == 0 else 0 for i in range(episodes)]
    trained = ["banana", "towel"] * (episodes // 2)
    for seed in seeds:
        records[("full", seed, "ood_object")] = fake_record(
            "full", seed, "ood_object", full, novel, {"missed_grasp": 1}
        )
        records[("no_prompt", seed, "ood_object")] = fake_record(
            "no_prompt", seed, "ood_object", baseline, novel, {"wrong_object": 30, "wrong_container": 10}
        )
        records[("full", seed, "id")] = fake_record("full", seed, "id", [1] * episodes, trained, {})
        worse = [0] * 6 + [1] * (episodes - 6) if seed == 1 else [1] * episodes
        records[("no_prompt", seed, "id")] = fake_record(
            "no_prompt", seed, "id", worse, trained, {"timeout": 6} if seed == 1 else {}
        )
    return records


def test_report_pairs_the_arms_over_seeds_and_counts_each_object():
    text = study.report_markdown(fake_records())
    # ood_object: per seed, episode 0 only the baseline solved
    # and the 40 of 1..59 not divisible by 3 only full did
    assert "| ood_object | +65.0 / +65.0 / +65.0 | +65.0 [+45.1, +84.9] | 1.00 | full better |" in text
    # id: only seed 1 differs (6 episodes): over three seeds +3.3 points, an interval that holds 0
    assert "| id | +0.0 / +10.0 / +0.0 | +3.3 [-12.4, +19.1] | 0.67 | not resolved |" in text
    assert "| VP-VLA (full) | 100.0 (100 / 100 / 100) | 98.3 (98 / 98 / 98) | - | 87.5 / 85.0 |" in text
    assert "| no prompt (baseline) | 96.7 (100 / 90 / 100) | 33.3 (33 / 33 / 33) | - | 80.0 / 63.3 |" in text
    # the red shoe is the target of episodes 0, 6, 12, ...: full misses episode 0,
    # the baseline solves exactly those
    assert "| green (recyclables) | red shoe | novel | 27/30 | 30/30 | 9 | 7 |" in text
    assert "| red (kitchen waste) | banana | ID | 90/90 | 87/90 | 8 | 6 |" in text
    assert "| navy (other waste) | scrambled cube | novel | 30/30 | 0/30 | 9 | 3 |" in text
    assert "| red (kitchen waste) | corn | ID | - | - | 10 | 9 |" in text  # never a target here
    assert "| ood_position | - | - | - | not measured |" in text
    assert "wrong_object 90, wrong_container 30" in text and "12 of 18 cells measured" in text
    assert "Every record was made under this rule" in text


def test_one_seed_alone_is_never_a_verdict():
    text = study.report_markdown(fake_records(seeds=(0,)))
    assert "| ood_object | +65.0 | +65.0 (one seed) | - | not resolved: one training seed |" in text


def test_report_names_a_record_trained_under_another_budget():
    records = fake_records()
    records[("full", 0, "id")]["provenance"]["checkpoint"]["train_config"]["steps"] = 4000
    records[("full", 2, "id")]["provenance"]["checkpoint"]["train_config"]["seed"] = 5
    records[("no_prompt", 0, "ood_object")]["episodes"] = 50
    text = study.report_markdown(records)
    assert (
        "**Records that break the rule:** full/0/id: steps 4000; full/2/id: seed 5; "
        "no_prompt/0/ood_object: eval seed 0 / 50 episodes"
    ) in text


def test_figure_and_report_are_written_from_fake_records(tmp_path, monkeypatch):
    records = fake_records()
    folder = tmp_path / "results" / "sort" / "records"
    folder.mkdir(parents=True)
    for (arm, seed, cell), record in records.items():
        (folder / f"{arm}_s{seed}_{cell}.json").write_text(json.dumps(record))
    monkeypatch.chdir(tmp_path)
    assert study.main(study.parse_config(["--report"])) == 0
    assert (tmp_path / "results" / "sort" / "sort.png").read_bytes()[:4] == b"\x89PNG"
    assert (
        "| ood_object | +65.0 / +65.0 / +65.0 | +65.0 [+45.1, +84.9] |"
        in (tmp_path / "results" / "sort" / "RESULTS.md").read_text()
    )


def test_training_stats_are_kept_in_results_once_runs_is_gone(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results" / "sort").mkdir(parents=True)
    (tmp_path / "runs" / "sort" / "full_s1").mkdir(parents=True)
    (tmp_path / "runs" / "sort" / "full_s1" / "train_stats.json").write_text(
        json.dumps(dict(train_minutes=21.5, samples_per_s=190.0, peak_memory_mb=900))
    )
    assert runner.train_stats(study.SORT) == {"full_s1": dict(train_minutes=21.5, samples_per_s=190.0)}
    (
        tmp_path / "runs" / "sort" / "full_s1" / "train_stats.json"
    ).unlink()  # runs/ cleaned; another training ends
    (tmp_path / "runs" / "sort" / "no_prompt_s0").mkdir()
    (tmp_path / "runs" / "sort" / "no_prompt_s0" / "train_stats.json").write_text(
        json.dumps(dict(train_minutes=9.0, samples_per_s=400.0))
    )
    both = {
        "full_s1": dict(train_minutes=21.5, samples_per_s=190.0),
        "no_prompt_s0": dict(train_minutes=9.0, samples_per_s=400.0),
    }
    assert runner.train_stats(study.SORT) == both
    kept = runner.provenance_lib.kept_train_stats("results/sort/train_stats.json")
    assert kept == both
    assert "| VP-VLA (full), seed 1 | 21.5 | 190.0 |" in study.report_markdown({}, kept)
