"""Tests of each arm's recipe rule (tools/recipes.py, `make sort-recipes` and `make hook-recipes`): the
choice reads training seed 0's id cell alone, a near tie goes to the smaller budget, one grid for both arms
and both tasks, the final phase at fresh seeds, the estimate's arithmetic, the dry run, and the report on fake
records (nothing is trained)."""

import json
import os
import re
import sys

import pytest
from conftest import ROOT, flags_of, load, run_script

sys.path.insert(0, os.path.join(ROOT, "tools"))
recipes, runner = load("recipes"), load("runner")
sort_study, hook_study = load("sort_study"), load("hook_study")
STUDIES = {"sort": sort_study.SORT, "hook": hook_study.HOOK}


def fake_record(successes, episodes=60, budget=None, seed=0, failures=None):
    outcomes = [1] * successes + [0] * (episodes - successes)
    return dict(
        successes=successes,
        episodes=episodes,
        success_rate=successes / episodes,
        ci95=[0.0, 1.0],
        outcomes=outcomes,
        failures=failures or {"timeout": episodes - successes},
        provenance=dict(
            commit=None, eval_seed=0, checkpoint=dict(train_config=dict(budget or {}, seed=seed))
        ),
    )


def grid_records(successes, cells=("id", "ood_object"), seeds=(0, 1)):
    """{(arm, recipe, seed, cell): record}: successes = {recipe name: count}, the same for both arms, every
    cell and seed."""
    names = [c["name"] for c in recipes.recipes(sort_study.SORT_RULE)]
    return {
        (arm, name, seed, cell): fake_record(successes[name])
        for arm in sort_study.ARMS
        for name in names
        for seed in seeds
        for cell in cells
    }


def chosen(records, arm="no_prompt"):
    return recipes.choose(records, arm, recipes.recipes(sort_study.SORT_RULE))[0]["name"]


NAMES = [c["name"] for c in recipes.recipes(sort_study.SORT_RULE)]  # smallest budget first


def test_the_choice_reads_training_seed_0s_id_cell_alone():
    records = grid_records(dict(zip(NAMES, (10, 12, 20, 14, 30))))
    assert chosen(records) == "1200demos_24000steps"
    for key in [("no_prompt", NAMES[0], 0, "ood_object"), ("no_prompt", NAMES[0], 1, "id")]:
        moved = {**records, key: fake_record(60)}  # another cell, another seed: the choice stays
        assert chosen(moved) == "1200demos_24000steps", key
    moved = {**records, ("no_prompt", NAMES[2], 0, "id"): fake_record(40)}  # seed 0's id cell: it moves
    assert chosen(moved) == NAMES[2] and chosen(moved, "full") == "1200demos_24000steps"
    del records[("no_prompt", NAMES[1], 0, "id")]
    candidates = recipes.recipes(sort_study.SORT_RULE)
    assert recipes.choose(records, "no_prompt", candidates) is None  # a point without its record: no choice


def test_a_tie_within_three_successes_goes_to_the_smaller_budget():
    # smallest first: fewer steps, then fewer demos, then no dropout
    assert NAMES == [
        "300demos_6000steps",
        "1200demos_6000steps",
        "600demos_12000steps",
        "600demos_12000steps_dropout0.3",
        "1200demos_24000steps",
    ]
    near = grid_records(dict(zip(NAMES, (10, 12, 27, 27, 30))))
    assert recipes.RECIPE_RULE["tie_successes"] == 3
    assert chosen(near) == "600demos_12000steps"  # 27 is within 3 of 30; without dropout comes first
    _, why = recipes.choose(near, "no_prompt", recipes.recipes(sort_study.SORT_RULE))
    assert "best 30 successes" in why and why.endswith("the smallest budget of these: 600demos_12000steps")
    assert chosen(grid_records(dict(zip(NAMES, (10, 12, 26, 27, 30))))) == "600demos_12000steps_dropout0.3"
    assert chosen(grid_records(dict(zip(NAMES, (10, 12, 26, 26, 30))))) == "1200demos_24000steps"


def test_a_nearly_flat_trend_gives_its_doublings_and_a_power_of_ten_not_a_row_of_digits():
    """6, 8, 8 and 8 of 60 at x1, x4 demos, x2 and x4 both (the dropout point stays out of the fit): the fit
    rises ~1.7 points per doubling of both, so 80% lies ~37 doublings past the grid, a multiple of ~10^12.
    A fit that prints as +0.0 per doubling does not rise, and its thousand doublings are not computed."""
    candidates = recipes.recipes(sort_study.SORT_RULE)
    records = grid_records(dict(zip(NAMES, (6, 8, 8, 10, 8))), cells=("id",), seeds=(0,))
    line = recipes.trend_line(records, "no_prompt", candidates, 80)
    assert "not reached" in line and "an extrapolation" in line, line
    doublings, exponent = re.search(r"puts it (\d+\.\d) doublings .* about x\d\.\de(\d+) ", line).groups()
    assert 30 < float(doublings) < 45 and int(exponent) >= 9, line
    shallow = grid_records(dict(zip(NAMES, (8, 8, 8, 8, 9))), cells=("id",), seeds=(0,))
    assert "doublings of both past" in recipes.trend_line(shallow, "no_prompt", candidates, 80)
    nearly_flat = {
        ("no_prompt", name, 0, "id"): fake_record(successes, episodes=1000)
        for name, successes in zip(NAMES, (100, 100, 100, 100, 101))
    }
    for flat in [grid_records(dict(zip(NAMES, (8, 8, 8, 8, 8))), cells=("id",), seeds=(0,)), nearly_flat]:
        assert "does not rise" in recipes.trend_line(flat, "no_prompt", candidates, 80)


def multiples(flags, study_rule):
    """A grid training's (demos x, steps x, word dropout) of its study's budget."""
    ((_, demos),) = recipes.provenance_lib.demo_mix(study_rule["budget"]).items()
    return (
        int(flags["--demos"].split("=")[1]) // demos,
        int(flags["--steps"]) // study_rule["budget"]["steps"],
        float(flags["--word-dropout"]),
    )


def test_one_grid_for_both_arms_and_both_tasks_evaluated_on_id_at_seed_0():
    points = {}
    for task, study in STUDIES.items():
        rule, arms, jobs = study.rule, study.trained, recipes.grid_plan(study)
        own = {
            k: v
            for k, v in flags_of(runner.plan(study)[0]["command"]).items()
            if k not in ("--out", "--variant")
        }
        for job in jobs:
            flags = flags_of(job["command"])
            if job["kind"] == "train":
                points.setdefault((task, flags["--variant"]), set()).add(multiples(flags, rule))
                assert flags["--seed"] == "0" and flags["--out"].startswith(f"runs/{task}_recipes/")
                # everything but the demos, steps and dropout is the study's own recipe
                assert {k: v for k, v in flags.items() if k not in ("--out", "--variant")} == dict(
                    own, **{k: flags[k] for k in ("--demos", "--steps", "--word-dropout")}
                )
            else:
                assert (flags["--split"], job["key"]["train_seed"], flags.get("--event")) == ("id", 0, None)
                assert job["result"].startswith(f"results/{task}_recipes/grid/records/")
                assert "--gif" not in flags
        assert len(jobs) == 2 * len(arms) * len(recipes.RECIPE_RULE["grid"])
    assert set(points) == {(t, a) for t in STUDIES for a in ("full", "no_prompt")}
    assert all(p == set(recipes.RECIPE_RULE["grid"]) for p in points.values())
    # the studies' own plans are untouched by the new parameters
    assert runner.plan(sort_study.SORT)[0]["result"] == "runs/sort/full_s0/train_done.json"
    assert runner.plan(hook_study.HOOK)[2]["result"] == "results/hook/records/full_s0_id.json"


@pytest.mark.parametrize("task", STUDIES)
def test_the_final_phase_trains_each_arms_choice_at_fresh_seeds_on_every_cell(task):
    study = STUDIES[task]
    rule, arms, cells = study.rule, study.trained, tuple(study.cells)
    candidates = recipes.recipes(rule)
    pick = {"full": candidates[0], "no_prompt": candidates[3]}
    jobs = recipes.final_plan(study, pick)
    trainings = [flags_of(j["command"]) for j in jobs if j["kind"] == "train"]
    assert sorted((f["--variant"], f["--seed"]) for f in trainings) == [(a, s) for a in arms for s in "123"]
    for f in trainings:
        assert multiples(f, rule) == pick[f["--variant"]]["point"]
    evaluated = {a: v for a, (v, _) in hook_study.ARMS.items()} if task == "hook" else {a: a for a in arms}
    evals = [j for j in jobs if j["kind"] == "eval"]
    assert sorted((recipes.arm_of(j), j["key"]["train_seed"], j["key"]["cell"]) for j in evals) == sorted(
        (a, s, c) for a in evaluated for s in (1, 2, 3) for c in cells
    )
    assert all(pick[evaluated[recipes.arm_of(j)]]["name"] in j["needs"] for j in evals)
    seeds = [j["key"]["train_seed"] if "key" in j else int(flags_of(j["command"])["--seed"]) for j in jobs]
    assert seeds == sorted(seeds)  # seed by seed: a run cut short has both arms at the first seeds


def test_the_estimate_is_the_arithmetic_of_the_measured_costs_and_the_rule_states_it():
    costs = recipes.COSTS
    step = costs["step_s"]["full"] + costs["step_s"]["no_prompt"]  # both arms at each point
    multiples_of_steps = sum(s for _, s, _ in recipes.RECIPE_RULE["grid"])  # 1 + 1 + 2 + 2 + 4
    assert multiples_of_steps == 10
    by_hand = {
        "sort": ((10 * 6000 * step + 10 * 60 * 0.55) / 2 + 1200 * 0.8) / 3600,
        "hook": ((10 * 4000 * step + 10 * 50 * 4.4) / 2 + 480 * 2.8) / 3600,
    }
    final_by_hand = {
        "sort": (3 * 24000 * step + 3 * 2 * 3 * 60 * 0.55) / 2 / 3600,  # both arms at x4 / x4
        "hook": (3 * 16000 * step + 3 * 3 * 3 * 50 * 4.4) / 2 / 3600,
    }
    for task, study in STUDIES.items():
        rule, arms = study.rule, study.trained
        grid = recipes.estimate_hours(recipes.grid_plan(study))
        largest = recipes.recipes(rule)[-1]
        final_jobs = recipes.final_plan(study, {a: largest for a in arms})
        final = recipes.estimate_hours(final_jobs, record_demos=False)  # the grid recorded the demos
        assert grid == pytest.approx(by_hand[task]) and final == pytest.approx(final_by_hand[task])
        written = recipes.RECIPE_RULE["estimate_hours"][task]
        assert written == dict(grid=round(grid, 1), final_at_most=round(final, 1))
    assert by_hand["sort"] + by_hand["hook"] < 8  # the grid is small enough to run


@pytest.mark.slow  # runs the study tool as a subprocess: ~3 s alone, more beside a training
@pytest.mark.parametrize("task, final_jobs", [("sort", 24), ("hook", 33)])
def test_the_dry_run_lists_the_grid_and_counts_the_final_phase_and_runs_nothing(tmp_path, task, final_jobs):
    script = os.path.join(ROOT, "tools", f"{task}_study.py")
    out = run_script(script, "--recipes", "--dry-run", cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stderr
    listed = [line for line in out.stdout.splitlines() if line.startswith("[")]
    assert len(listed) == 20 and all(f"{task}_recipes" in line for line in listed)
    assert f"final phase: {final_jobs} jobs" in out.stdout and not os.listdir(tmp_path)


def write(path, record):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(record, f)


def test_the_report_shows_the_curve_the_choice_the_trend_and_the_final_verdicts(tmp_path, monkeypatch):
    """no_prompt's id success = 20 + 10 per doubling of demos + 5 per doubling of steps (%, of 60 episodes),
    so the trend puts 80% at two more doublings of both: x16. full solves 50 everywhere: its smallest budget
    wins."""
    monkeypatch.chdir(tmp_path)
    study = STUDIES["sort"]
    rule = study.rule
    candidates = {c["name"]: c for c in recipes.recipes(rule)}
    for job in recipes.grid_plan(study):
        if job["kind"] == "eval":
            arm, recipe = job["key"]["variant"], candidates[job["key"]["recipe"]]
            d, s, dropout = recipe["point"]
            doublings_of_demos, doublings_of_steps = d.bit_length() - 1, s.bit_length() - 1
            rate = 50 / 60 if arm == "full" else (20 + 10 * doublings_of_demos + 5 * doublings_of_steps) / 100
            write(job["result"], dict(fake_record(round(60 * rate), budget=recipe["budget"]), **job["key"]))
    pick = {"full": candidates["300demos_6000steps"], "no_prompt": candidates["1200demos_24000steps"]}
    for job in recipes.final_plan(study, pick):
        if job["kind"] == "eval":
            successes = 58 if job["key"]["variant"] == "full" else 20 + job["key"]["train_seed"]
            write(
                job["result"],
                dict(
                    fake_record(
                        successes, budget=pick[job["key"]["variant"]]["budget"], seed=job["key"]["train_seed"]
                    ),
                    **job["key"],
                ),
            )
    os.makedirs("results/sort_recipes/gifs")
    open("results/sort_recipes/gifs/full_ood_object.gif", "wb").close()  # the final phase's GIF job writes it
    assert sort_study.main(sort_study.parse_config(["--recipes", "--report"])) == 0
    text = open("results/sort_recipes/RESULTS.md").read()
    assert os.path.getsize("results/sort_recipes/curve.png") > 0
    assert "full: ![full](gifs/full_ood_object.gif)" in text and "no_prompt: ![" not in text
    row = "| 1200demos_24000steps | 4 | 4 | 0.0 | 50/60 (83%) | timeout 10 | 30/60 (50%) | timeout 30 |"
    assert row in text
    assert "- full: **300demos_6000steps** (best 50 successes;" in text
    assert "- no_prompt: **1200demos_24000steps**" in text
    assert "at about x16 the study's demos and steps together" in text and "an extrapolation" in text
    assert "+10.0 per doubling of demos +5.0 per doubling of steps" in text
    assert "- Target no_prompt >= 80% on id: 36.7%, not met." in text  # 22 of 60 on average at seeds 1-3
    assert "- Target full >= 85% on ood_object: 96.7%, met." in text
    final_table = text.split("## The chosen recipes on every cell", 1)[1].split("\n\n")[1].splitlines()
    assert final_table[0].endswith("| paper (real robot): ID / OOD |"), final_table[0]
    assert [row.rsplit("|", 2)[1].strip() for row in final_table[2:]] == ["87.5 / 85.0", "80.0 / 63.3"]
    assert "| no_prompt | ood_object | " in text and "full better |" in text
    assert "| no_prompt | all cells | " in text
    assert "Records that break the rule" not in text
    assert "10 of 10 grid cells and 18 of 18 final cells measured" in text
    # a grid checkpoint trained otherwise than its recipe says is named
    path = next(j["result"] for j in recipes.grid_plan(study) if j["kind"] == "eval")
    record = json.load(open(path))
    record["provenance"]["checkpoint"]["train_config"]["steps"] = 100
    write(path, record)
    assert sort_study.main(sort_study.parse_config(["--recipes", "--report"])) == 0
    assert (
        "**Records that break the rule:** full/300demos_6000steps/0/id: steps 100"
        in open("results/sort_recipes/RESULTS.md").read()
    )
