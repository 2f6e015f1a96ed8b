"""Tests of make paper on the pnp suite (tools/pnp_study.py): it refuses an uncalibrated suite, its plan
(one budget, five seeds, the same scenes, two GIFs), and its Table 3 report on fake records (nothing is
trained)."""

import os
import sys

import pytest
from conftest import ROOT, flags_of, load, study_record

sys.path.insert(0, os.path.join(ROOT, "tools"))
study = load("pnp_study")
runner = load("runner")
W = load("00_world")


def test_every_variant_shares_one_budget_five_seeds_and_the_same_scenes():
    jobs = runner.plan(study.PNP)
    trainings = [flags_of(j["command"]) for j in jobs if j["kind"] == "train"]
    assert sorted((f["--variant"], f["--seed"]) for f in trainings) == sorted(
        (v, str(s)) for v in study.VARIANTS for s in range(5)
    )
    shared = [{k: v for k, v in f.items() if k not in ("--variant", "--out", "--seed")} for f in trainings]
    assert all(s == shared[0] for s in shared)
    assert shared[0]["--demos"] == study.PNP_RULE["budget"]["demos"]
    evals = [(j, flags_of(j["command"])) for j in jobs if j["kind"] == "eval"]
    assert len(evals) == 7 * 5 * 8
    assert {(e["--task"], e["--seed"], e["--episodes"]) for _, e in evals} == {("pnp", "0", "50")}
    assert {e["--split"] for _, e in evals} == set(study.pnp.EVAL_SPLITS)
    gifs = sorted(e["--gif"] for _, e in evals if "--gif" in e)  # full and one variant, on one scene
    assert gifs == [
        "results/pnp_paper/gifs/full_ood_position.gif",
        "results/pnp_paper/gifs/no_grounding_ood_position.gif",
    ]


def test_it_refuses_to_run_before_the_suite_is_frozen(monkeypatch):
    calibration = study.pnp_calibration
    monkeypatch.setattr(calibration, "choice", lambda rule=None: ("train", 10))
    with pytest.raises(W.UserError, match="not calibrated yet"):
        study.check_frozen()
    # chosen, but tasks/clutter.py still holds another point, or the budget other demos
    point = next(
        i
        for i, p in enumerate(calibration.LADDER)
        if {**study.clutter.DIFFICULTY, **p} != study.clutter.DIFFICULTY
    )
    monkeypatch.setattr(calibration, "choice", lambda rule=None: ("chosen", point))
    with pytest.raises(W.UserError, match=f"chose K{point}"):
        study.check_frozen()
    same = next(
        i
        for i, p in enumerate(calibration.LADDER)
        if {**study.clutter.DIFFICULTY, **p} == study.clutter.DIFFICULTY
    )
    monkeypatch.setattr(calibration, "choice", lambda rule=None: ("chosen", same))
    demos = calibration.DEMOS[same]
    rule = dict(study.PNP_RULE, budget=dict(study.PNP_RULE["budget"], demos=f"pnp={demos}"))
    assert study.check_frozen(rule) == same
    with pytest.raises(W.UserError, match="freeze that point first"):
        study.check_frozen(dict(rule, budget=dict(rule["budget"], demos=f"pnp={demos + 1}")))


def fake_record(variant, seed, cell, outcomes, failures):
    """A record as 05_rollout.py writes it, made under PNP_RULE."""
    return study_record(study.PNP_RULE, variant, seed, cell, outcomes, failures, control_steps_per_s=50.0)


def fake_records(seeds=(0, 1, 2, 3, 4)):
    """full solves the first 30 of 50 episodes of every cell (60%), w/ point the first 20 (40%) and fails
    with missed_target; w/o grounding solves the first 30 of every cell but ood_position, where it solves
    the first 10."""
    records = {}
    for seed in seeds:
        for cell in study.CELLS:
            made = {"full": 30, "point": 20, "no_grounding": 10 if cell == "ood_position" else 30}
            for variant, solved in made.items():
                outcomes = [1] * solved + [0] * (50 - solved)
                records[(variant, seed, cell)] = fake_record(
                    variant, seed, cell, outcomes, {"missed_target": 50 - solved}
                )
    for seed in seeds:  # where w/ point's hand first closed: 30 failures a cell, four kinds of close
        for cell in study.CELLS:
            closes = [(0.005, 0.1)] * 20 + [(0.01, 0.03)] * 20 + [(0.05, 0.01)] * 5 + [(0.05, 0.04)] * 3
            facts = [dict(close_to_target_m=t, close_to_nearest_other_m=o) for t, o in closes]
            facts += [dict(close_to_target_m=None, close_to_nearest_other_m=None)] * 2
            records[("point", seed, cell)]["episode_facts"] = facts
    return records


def test_report_sets_table_3_beside_ours_and_decides_over_seeds(monkeypatch):
    monkeypatch.setattr(study.pnp_calibration, "choice", lambda rule=None: ("chosen", 2))
    text = study.report_markdown(fake_records())
    # Table 3's groups: ours / the paper's, per variant, in the paper's column order
    assert "| from tray | 60.0 / 43.2 | 40.0 / 49.6 | 60.0 / 46.0 |" in text
    assert "| ood_position | 20.0 / - | 40.0 / - | 60.0 / - |" in text
    # the suite mean over eight cells: w/o grounding (7 x 30 + 10) / 400
    assert "| suite mean / Table 3 average | 55.0 / 49.4 | 40.0 / 47.3 | 60.0 / 53.8 |" in text
    assert (
        "| plate_to_bowl | PnP Novel From Plate To Bowl | 60.0 / 58.0 | 40.0 / 60.0 | 60.0 / 52.0 |" in text
    )
    # each seed: full +20 points over w/ point on the same scenes, at every seed: a verdict
    point_row = next(
        line for line in text.splitlines() if line.startswith("| w/ point | 40.0 (0.0, 5 seeds)")
    )
    assert "+20.0 / +20.0 / +20.0 / +20.0 / +20.0" in point_row and "full better" in point_row
    failures = next(line for line in text.splitlines() if line.startswith("| w/ point | missed_target"))
    assert failures.count("missed_target 150") == 8  # 30 failures a cell, summed over five seeds
    # the failures are episodes 20-49: 20 closes on the target, 5 on another object, 3 between, 2 never
    assert "| w/ point | 800 | 200 | 120 | 80 |" in text
    assert "Every record was made under this rule" in text
    # the row of a resolved gap has no power reading; the opening says what the calibration measured
    assert point_row.endswith("| full better | - |")
    low, high = study.clutter.DIFFICULTY["objects"]
    assert f"Each scene holds {low}-{high} objects" in text
    assert study.calibration_sentence(2) in text


def test_the_report_says_what_the_calibration_measured_at_the_frozen_point():
    """From the committed calibration records: full's mean there and the words-only baseline's check."""
    chosen = study.pnp_calibration.choice()[1]
    sentence = study.calibration_sentence(chosen)
    summary = open(os.path.join(ROOT, "results", "pnp_calibration", "RESULTS.md")).read()
    row = next(line for line in summary.splitlines() if line.startswith(f"| K{chosen} |"))
    assert f"full scored {row.split('|')[-5].strip().split(' ')[0]}% on the calibration scenes" in sentence
    assert "baseline (no_prompt) 0% in id, not above the 20%" in sentence


def test_where_the_hand_first_closed_tells_a_near_miss_from_a_wrong_aim():
    """Failed episodes only, by the first close's distance to the target and to the nearest other object
    (tasks/pnp.py's grasp tolerance), with the medians of both distances."""
    near_miss = dict(close_to_target_m=0.04, close_to_nearest_other_m=0.10)
    on_other = dict(close_to_target_m=0.12, close_to_nearest_other_m=0.01)
    on_target = dict(close_to_target_m=0.01, close_to_nearest_other_m=0.09)
    never = dict(close_to_target_m=None, close_to_nearest_other_m=None)
    record = dict(
        outcomes=[0, 0, 0, 0, 0, 1],
        episode_facts=[near_miss, near_miss, on_other, on_target, never, on_target],  # the success: left out
    )
    records = {("point", 0, "ood_object"): record, ("full", 0, "ood_object"): dict(record, outcomes=[1] * 6)}
    counts = study.first_closes(records, "point")
    assert counts == {"on the target": 1, "on another object": 1, "between objects": 2, "never closed": 1}
    # the medians of 4, 4, 12, 1 cm (to the target) and of 10, 10, 1, 9 cm (to the nearest other)
    assert study.close_distances(records, "point") == pytest.approx((4.0, 9.5))
    assert study.close_distances(records, "full") is None  # no failure closed
    assert study.first_closes(records, "full") == dict.fromkeys(study.CLOSES, 0)
