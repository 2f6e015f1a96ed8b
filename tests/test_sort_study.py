"""Tests of the waste-sorting study (tools/sort_study.py, `make sort`): its plan in a dry run, one budget for both
arms, and the report and figure on fake records (nothing is trained)."""
import json
import os
import subprocess
import sys

from conftest import flags_of, ROOT, load

sys.path.insert(0, os.path.join(ROOT, "tools"))
study = load("sort_study")
rollout = load("05_rollout")


def test_dry_run_lists_both_trainings_and_every_cell_and_runs_nothing(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "sort_study.py"), "--dry-run"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [l for l in out.stdout.splitlines() if l.startswith("[")]
    assert len(lines) == len(study.plan()) == 2 + 2 * len(study.CELLS) and not os.listdir(tmp_path)


def test_both_arms_share_one_budget_and_meet_the_same_scenes():
    jobs = study.plan()
    trainings = {flags_of(j["command"])["--variant"]: flags_of(j["command"]) for j in jobs if j["kind"] == "train"}
    assert set(trainings) == {"full", "no_prompt"}
    shared = [{k: v for k, v in f.items() if k not in ("--variant", "--out")} for f in trainings.values()]
    assert shared[0] == shared[1] and shared[0]["--sort-demos"] == "300" and shared[0]["--demos"] == "0"
    evals = [flags_of(j["command"]) for j in jobs if j["kind"] == "eval"]
    assert {(e["--policy"].split("/")[-2], e["--split"]) for e in evals} == {
        (arm, cell) for arm in study.ARMS for cell in study.CELLS}
    assert {(e["--task"], e["--seed"]) for e in evals} == {("sort", "0")}
    assert {(e["--split"], e["--episodes"]) for e in evals} == {("id", "120"), ("ood_object", "60"), ("ood_position", "60")}
    assert all(j["needs"] == f"runs/sort/{j['key']['variant']}/train_done.json" for j in jobs if j["kind"] == "eval")
    gifs = [e["--gif"] for e in evals if "--gif" in e]
    assert sorted(gifs) == ["results/sort/gifs/full_ood_object.gif", "results/sort/gifs/no_prompt_ood_object.gif"]


def fake_record(arm, cell, outcomes, targets, failures):
    """A record as 05_rollout.py writes it, made under SORT_RULE, with per-episode outcomes and targets."""
    per_object = {}
    for target, outcome in zip(targets, outcomes):
        tally = per_object.setdefault(target, {"successes": 0, "trials": 0})
        tally["successes"], tally["trials"] = tally["successes"] + outcome, tally["trials"] + 1
    train_config = dict(study.SORT_RULE["budget"], variant=arm)
    return dict(variant=arm, train_seed=0, cell=cell, episodes=len(outcomes), successes=sum(outcomes),
                success_rate=sum(outcomes) / len(outcomes),
                ci95=list(rollout.wilson_interval(sum(outcomes), len(outcomes))),
                outcomes=outcomes, per_object=per_object, failures=failures, control_steps_per_s=70.0,
                provenance=dict(commit=None, eval_seed=0, checkpoint=dict(train_config=train_config)))


def fake_records(episodes=60, id_episodes=120):
    """ood_object: full solves every episode but the first, the baseline every third one (0, 3, 6, ...); the novel
    objects take turns as the target. id: both solve everything."""
    records = {}
    novel = ["red shoe", "scrambled cube", "pear", "carrot", "blue cup", "sponge"] * (episodes // 6)
    full = [0] + [1] * (episodes - 1)
    baseline = [1 if i % 3 == 0 else 0 for i in range(episodes)]
    records[("full", 0, "ood_object")] = fake_record("full", "ood_object", full, novel, {"missed_grasp": 1})
    records[("no_prompt", 0, "ood_object")] = fake_record("no_prompt", "ood_object", baseline, novel,
                                                          {"wrong_object": 30, "wrong_container": 10})
    trained = ["banana", "towel"] * (id_episodes // 2)
    records[("full", 0, "id")] = fake_record("full", "id", [1] * id_episodes, trained, {})
    records[("no_prompt", 0, "id")] = fake_record("no_prompt", "id", [1] * id_episodes, trained, {})
    return records


def test_report_pairs_the_arms_and_counts_each_object():
    text = study.report_markdown(fake_records())
    # ood_object: episode 0 only the baseline solved; episodes 1..59 not divisible by 3 (40 of them) only full did
    assert "| ood_object | 40 / 1, p < 0.001 ** |" in text and "| id | 0 / 0, p = 1.000 |" in text
    assert "| VP-VLA (full) | 100.0% [97, 100] | 98.3% [91, 100] | - | 87.5 / 85.0 |" in text
    # the red shoe is the target of episodes 0, 6, 12, ...: full misses episode 0, the baseline solves exactly those
    assert "| green (recyclables) | red shoe | novel | 9/10 | 10/10 | 9 | 7 |" in text
    assert "| red (kitchen waste) | banana | ID | 60/60 | 60/60 | 8 | 6 |" in text
    assert "| navy (other waste) | scrambled cube | novel | 10/10 | 0/10 | 9 | 3 |" in text
    assert "| red (kitchen waste) | corn | ID | - | - | 10 | 9 |" in text  # never a target here
    assert "wrong_object 30, wrong_container 10" in text and "4 of 6 cells measured" in text
    assert "Every record was made under this rule" in text


def test_report_names_a_record_trained_under_another_budget():
    records = fake_records()
    records[("full", 0, "id")]["provenance"]["checkpoint"]["train_config"]["steps"] = 4000
    records[("no_prompt", 0, "ood_object")]["episodes"] = 50
    text = study.report_markdown(records)
    assert "**Records that break the rule:** full/0/id: steps 4000; no_prompt/0/ood_object: eval seed 0 / 50 episodes" in text


def test_figure_and_report_are_written_from_fake_records(tmp_path, monkeypatch):
    records = fake_records()
    folder = tmp_path / "results" / "sort" / "records"
    folder.mkdir(parents=True)
    for (arm, _, cell), record in records.items():
        (folder / f"{arm}_{cell}.json").write_text(json.dumps(record))
    monkeypatch.chdir(tmp_path)
    assert study.main(study.parse_config(["--report"])) == 0
    assert (tmp_path / "results" / "sort" / "sort.png").read_bytes()[:4] == b"\x89PNG"
    assert "| ood_object | 40 / 1" in (tmp_path / "results" / "sort" / "RESULTS.md").read_text()
