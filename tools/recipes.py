"""tools/recipes.py: each arm's own recipe for the sorting and tool-use studies, chosen in distribution by a
rule fixed here before the run (`make sort-recipes`, `make hook-recipes`).

One budget fixed for both arms compares them at that budget, which may suit one arm and starve the other. So:

    grid phase   every point of RECIPE_RULE's grid (demos, steps and word dropout, as multiples of the
                 study's budget) trained at the selection seed, evaluated on `id` alone: a learning curve;
    the choice   per arm, the point with the most `id` successes, a near tie going to the smaller budget;
                 the out-of-distribution cells never enter it;
    final phase  each arm's chosen recipe trained at fresh training seeds, evaluated on every cell of the
                 study; the arms compared by stats.compare (the seed-level verdict).

    python tools/sort_study.py --recipes --workers 2 # both phases (resumable), then the report
    python tools/sort_study.py --recipes --dry-run   # the grid's jobs, and the final phase's once chosen
    python tools/hook_study.py --recipes --report    # run nothing; the report from the records so far

Records go to results/<task>_recipes/ (grid/records/ and records/), the report and curve.png beside them;
checkpoints to runs/<task>_recipes/. The study's own results (results/sort, results/hook) stay as they are.
"""

import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import provenance as provenance_lib  # noqa: E402  (train flags and demo mixes, rule checks, wall time)
import report as report_lib  # noqa: E402  (the tables, the chart)
import runner  # noqa: E402  (the study's plan, the job runner)
import stats  # noqa: E402  (the seed-level verdict)

# --- The rule, fixed in code before the run -------------------------------------------------------------
# What a job costs on the 2-core AMD EPYC (AVX2) the studies run on: a default `full` training step of 32
# samples with two one-thread jobs side by side, 284-293 ms (no_prompt ~60% of it); recording one demo, 0.8 s
# (sort) and 2.8 s (hook); an `id` episode, 0.55 s (sort) and 4.4 s (hook), the wall_s of the committed id
# records in results/sort and results/hook. The estimate leaves out annotating the demos (cached, once a set).
COSTS = dict(
    step_s=dict(full=0.29, no_prompt=0.174),
    demo_s=dict(sort=0.8, hook=2.8),
    episode_s=dict(sort=0.55, hook=4.4),
    workers=2,
)
# The grid, as (demos x, steps x, word dropout) of each study's budget (make sort: 300 demos, 6000 steps; make
# hook: 120 demos, 4000 steps), the same for both arms and both tasks. The full factorial (demos and steps
# x1, x2, x4, dropout off and on: 42 base trainings per arm) would take ~29 h for both tasks, so it is a
# staircase: demos and steps doubled together (x1, x2, x4), x4 demos at x1 steps (so that the trend can tell
# demos from steps), and word dropout (0.3) only at x2, beside its twin without: at x4 it would cost as much
# as the x4 point again, and when both arms last chose between dropout 0 and 0.3 on id, neither took it
# (04_train.py's note on the recipe).
# The choice: per arm, training seed 0's `id` successes; every point within `tie_successes` of the best
# (about one binomial sd at 50-60 episodes) ties, and a tie goes to the smaller budget: fewer steps, then
# fewer demos, then no dropout. The final phase trains the chosen recipe at seeds 1, 2, 3: seed 0 took part
# in the choice, so its checkpoint is the one most likely to have been lucky. Three, not five: with both arms
# at the largest point five seeds would take ~14 h after the grid. estimate_hours: estimate_hours() of each
# phase's jobs (final_at_most: both arms at the largest point); ~16 h for everything at most.
RECIPE_RULE = dict(
    grid=((1, 1, 0.0), (4, 1, 0.0), (2, 2, 0.0), (2, 2, 0.3), (4, 4, 0.0)),
    selection=dict(training_seed=0, cell="id"),
    tie_successes=3,
    final_seeds=(1, 2, 3),
    estimate_hours=dict(sort=dict(grid=4.2, final_at_most=4.7), hook=dict(grid=3.3, final_at_most=3.9)),
    targets=dict(sort={("no_prompt", "id"): 80, ("full", "ood_object"): 85}, hook={("full", "id"): 50}),
    costs=COSTS,
)


def task_of(study_rule):
    """A study's (task, demos) from its budget: ("sort", 300), ("hook", 120)."""
    ((task, demos),) = provenance_lib.demo_mix(study_rule["budget"]).items()
    return task, demos


def recipes(study_rule, rule=RECIPE_RULE):
    """[{name, point, budget}] of the grid for one study, smallest budget first (the tie-break's order)."""
    base, (task, demos) = study_rule["budget"], task_of(study_rule)
    plain = {k: v for k, v in base.items() if k != "demos" and k not in provenance_lib.FAMILY_FIELDS}
    found = []
    for d, s, dropout in sorted(rule["grid"], key=lambda p: (p[1], p[0], p[2])):
        name = f"{d * demos}demos_{s * base['steps']}steps" + (f"_dropout{dropout:g}" if dropout else "")
        budget = dict(plain, demos=f"{task}={d * demos}", steps=s * base["steps"], word_dropout=dropout)
        found.append(dict(name=name, point=(d, s, dropout), budget=budget))
    return found


def with_recipe(job, name):
    return dict(job, key=dict(job["key"], recipe=name)) if "key" in job else job


def arm_of(job):
    return next(iter(job["key"].values()))  # the key's first field: `variant` (sort) or `arm` (hook)


def grid_plan(study, rule=RECIPE_RULE):
    """Every grid point trained at the selection seed and evaluated on the selection cell by the study's
    own plan (its commands, another budget, no GIFs); trained arms only (make hook's gripper-events arm
    chooses nothing)."""
    seed, cell, task = rule["selection"]["training_seed"], rule["selection"]["cell"], task_of(study.rule)[0]
    jobs = []
    for recipe in recipes(study.rule, rule):
        point = dict(study.rule, budget=recipe["budget"], training_seeds=(seed,))
        for job in runner.plan(
            study,
            point,
            f"results/{task}_recipes/grid",
            f"runs/{task}_recipes",
            f"_{recipe['name']}",
            gifs=False,
        ):
            if job["kind"] == "train" or (job["key"]["cell"] == cell and arm_of(job) in study.trained):
                jobs.append(with_recipe(job, recipe["name"]))
    return jobs


def final_plan(study, chosen, rule=RECIPE_RULE):
    """Each arm's chosen recipe ({arm: recipe}) at the final seeds on every cell, seed by seed; an arm that
    evaluates another's checkpoints (make hook's gripper events) comes with that arm's trainings."""
    task, jobs = task_of(study.rule)[0], []
    for arm, recipe in chosen.items():
        mine = dict(study.rule, budget=recipe["budget"], training_seeds=rule["final_seeds"])
        planned = runner.plan(
            study, mine, f"results/{task}_recipes", f"runs/{task}_recipes", f"_{recipe['name']}"
        )
        runs = {j["result"] for j in planned if runner.flag_value(j["command"], "--variant") == arm}
        jobs += [with_recipe(j, recipe["name"]) for j in planned if runs & {j["result"], j.get("needs")}]
    seed = lambda job: (
        job["key"]["train_seed"] if "key" in job else int(runner.flag_value(job["command"], "--seed"))
    )
    return sorted(jobs, key=seed)  # stable: within a seed, each arm's training before its evaluations


def estimate_hours(jobs, record_demos=True, costs=COSTS):
    """The wall time of jobs by COSTS, `workers` at a time: trainings by their steps and variant, evaluations
    by their episodes, and (record_demos) the largest demo set recorded once (a smaller set is its first
    files)."""
    job_s, demos, task = 0.0, 0, None
    for job in jobs:
        flag = lambda name, job=job: runner.flag_value(job["command"], name)
        if job["kind"] == "train":
            task, count = flag("--demos").split("=")
            job_s += int(flag("--steps")) * costs["step_s"][flag("--variant")]
            demos = max(demos, int(count))
        else:
            job_s += int(flag("--episodes")) * costs["episode_s"][flag("--task")]
    recording_s = demos * costs["demo_s"][task] if record_demos and task else 0
    return (job_s / costs["workers"] + recording_s) / 3600


def choose(records, arm, candidates, rule=RECIPE_RULE):
    """records: {(arm, recipe, training seed, cell): record}; candidates: recipes() -> (the chosen recipe,
    the tie-break as text), or None while a grid point lacks its record. Reads the selection seed's
    selection cell and nothing else."""
    seed, cell, near = rule["selection"]["training_seed"], rule["selection"]["cell"], rule["tie_successes"]
    found = {c["name"]: records.get((arm, c["name"], seed, cell)) for c in candidates}
    if None in found.values():
        return None
    best = max(r["successes"] for r in found.values())
    tied = [c for c in candidates if found[c["name"]]["successes"] >= best - near]
    why = (
        f"best {best} successes; within {near} of it: "
        + ", ".join(f"{c['name']} ({found[c['name']]['successes']})" for c in tied)
        + f"; the smallest budget of these: {tied[0]['name']}"
    )
    return tied[0], why


# --- The report ------------------------------------------------------------------------------------------
def trend_line(records, arm, candidates, target, rule=RECIPE_RULE):
    """What reaching `target`% on the selection cell would take, from a least-squares fit of success (%) on
    log2 of the demo and step multiples over the points without dropout: an extrapolation, and said so."""
    key = lambda c: (arm, c["name"], rule["selection"]["training_seed"], rule["selection"]["cell"])
    rows = [(c["point"], 100 * records[key(c)]["success_rate"]) for c in candidates if key(c) in records]
    where = f"{target}% on {rule['selection']['cell']}"
    if rows and max(y for _, y in rows) >= target:
        return f"{arm} reaches {where} in the grid."
    plain = [(d, s, y) for (d, s, dropout), y in rows if not dropout]
    if len(plain) < 3:
        return f"{arm}: {where} not reached; too few grid points for a trend yet."
    design = np.array([[1, math.log2(d), math.log2(s)] for d, s, _ in plain])
    (a, per_demos, per_steps), *_ = np.linalg.lstsq(design, np.array([y for *_, y in plain]), rcond=None)
    fitted = (
        f"success = {a:.1f} {per_demos:+.1f} per doubling of demos {per_steps:+.1f} per doubling of steps"
    )
    if round(per_demos, 1) + round(per_steps, 1) <= 0:  # flat as the fit is printed
        return f"{arm}: {where} not reached, and the log-linear trend ({fitted}) does not rise."
    top = max(c["point"][1] for c in candidates)  # the largest multiple, of demos and steps alike
    doublings = (target - (a + (per_demos + per_steps) * math.log2(top))) / (per_demos + per_steps)
    # in log space, where a shallow slope cannot overflow; past a million, a power of ten reads better than a
    # row of digits
    log10_multiple = math.log10(top) + doublings * math.log10(2)
    exponent = math.floor(log10_multiple)
    mantissa = round(10 ** (log10_multiple - exponent), 1)
    if mantissa == 10:  # 9.96 rounds up: 1.0 of the next power
        mantissa, exponent = 1.0, exponent + 1
    shown = f"x{10**log10_multiple:,.0f}" if log10_multiple < 6 else f"x{mantissa:.1f}e{exponent}"
    return (
        f"{arm}: {where} not reached. A log-linear trend over the points without dropout ({fitted}) "
        f"puts it {doublings:.1f} doublings of both past the grid's largest point, at about {shown} the "
        "study's demos and steps together. This is an extrapolation beyond the grid, not a measurement."
    )


def rule_problems(records, study_rule, candidates, seeds):
    """Records whose checkpoint or scenes differ from their recipe's (the record's `recipe`) at seeds."""
    return [
        p
        for c in candidates
        for p in provenance_lib.rule_problems(
            {k: r for k, r in records.items() if r.get("recipe") == c["name"]},
            dict(study_rule, budget=c["budget"], training_seeds=tuple(seeds)),
        )
    ]


def report_markdown(grid, final, study, wall_minutes=None, allow_mixed=False, rule=RECIPE_RULE):
    """grid: {(arm, recipe, seed, cell): record}; final: {(arm, seed, cell): record} of the chosen recipes."""
    study_rule, arms, cells = study.rule, study.trained, tuple(study.cells)
    task, candidates = task_of(study_rule)[0], recipes(study_rule, rule)
    seed, cell = rule["selection"]["training_seed"], rule["selection"]["cell"]
    seeds = list(rule["final_seeds"])
    estimate, targets = rule["estimate_hours"][task], rule["targets"][task]
    problems = rule_problems(grid, study_rule, candidates, [seed]) + rule_problems(
        final, study_rule, candidates, seeds
    )
    lines = [
        f"# make {task}-recipes: each arm's recipe chosen on {cell}, then trained at fresh seeds",
        "",
        f"The rule, fixed in `tools/recipes.py` (`RECIPE_RULE`) before the run: one grid of demos, "
        f"steps and word dropout around `make {task}`'s budget, the same for both arms, trained at "
        f"training seed {seed} and evaluated on `{cell}` alone; per arm the most `{cell}` successes, "
        f"where a point within {rule['tie_successes']} successes of the best ties and a tie goes to the "
        f"smaller budget (fewer steps, then fewer demos, then no dropout); then the chosen recipe at "
        f"training seeds {', '.join(map(str, seeds))} on every cell. Estimated before the run: "
        f"{estimate['grid']} h for the grid, at most {estimate['final_at_most']} h for the final phase.",
        "",
        *provenance_lib.header([*grid.values(), *final.values()], "tools/recipes.py", allow_mixed),
        "",
        f"{len(grid)} of {len(candidates) * len(arms)} grid cells and {len(final)} of "
        f"{len(study.arms) * len(seeds) * len(cells)} final cells measured"
        + report_lib.wall_text(wall_minutes),
        *([f"**Records that break the rule:** {'; '.join(problems)}"] if problems else []),
        "",
        f"## The grid: `{cell}` successes at training seed {seed} (a learning curve)",
        "",
        *report_lib.head(
            "recipe",
            "demos x",
            "steps x",
            "word dropout",
            *[f"{a}: {what}" for a in arms for what in (cell, "why it failed")],
        ),
    ]
    for c in candidates:
        found = [grid.get((a, c["name"], seed, cell)) for a in arms]
        measured = [
            (
                f"{r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f}%)",
                report_lib.failures_text(r),
            )
            if r
            else ("-", "-")
            for r in found
        ]
        lines.append(report_lib.row(c["name"], *c["point"], *[text for pair in measured for text in pair]))
    chosen = {a: choose(grid, a, candidates, rule) for a in arms}
    lines += ["", f"![{cell} success over the grid, each arm](curve.png)"] if grid else []
    lines += ["", "## The choice", ""]
    lines += [
        f"- {a}: " + (f"**{got[0]['name']}** ({got[1]})" if got else "waits for the grid")
        for a, got in chosen.items()
    ]
    lines += ["", *[trend_line(grid, a, candidates, t, rule) for (a, c), t in targets.items() if c == cell]]
    if not final:
        return "\n".join(lines) + "\n"
    shown = list(dict.fromkeys(k[0] for k in sorted(final)))
    lines += [
        "",
        "## The chosen recipes on every cell: success in %, the mean over seeds (each seed's)",
        "",
        *report_lib.head("arm", *cells, *study.paper[:1]),
    ]
    paper = [[study.paper[1].get(a, "-")] if study.paper else [] for a in shown]
    lines += [
        report_lib.row(a, *(report_lib.rates_text(final, a, c, seeds) for c in cells), *beside)
        for a, beside in zip(shown, paper)
    ]
    lines.append("")
    for (a, c), t in targets.items():
        values = [100 * final[(a, s, c)]["success_rate"] for s in seeds if (a, s, c) in final]
        if values:
            mean = stats.mean_sd(values)[0]
            lines.append(f"- Target {a} >= {t}% on {c}: {mean:.1f}%, {'met' if mean >= t else 'not met'}.")
    lines += [
        "",
        f"Full against each other arm on the same scenes, by the seed-level procedure: {stats.RULE}.",
        "",
        *report_lib.head("full against", "cells", *stats.VERDICT_COLUMNS),
    ]
    for a in [a for a in shown if a != "full"]:
        for some in [[c] for c in cells] + [list(cells)]:  # each cell, then all of them (the README's)
            result = stats.compare(final, "full", a, some, seeds)
            name = some[0] if len(some) == 1 else "all cells"
            lines.append(report_lib.row(a, name, *stats.verdict_cells(result, {})))
    lines += ["", "Why they fail (failed episodes summed over seeds):", ""]
    lines += report_lib.failures_over_seeds(final, shown, cells)
    for cell in study.gif_cells:
        intro = f"The first `{cell}` episode of training seed {seeds[0]}, each arm on its chosen recipe:"
        lines += report_lib.gif_lines(f"results/{task}_recipes", shown, {a: a for a in shown}, cell, intro)
    return "\n".join(lines) + "\n"


def records_of(jobs, by_recipe):
    """What the evaluation jobs have written: {(arm, recipe, seed, cell) or (arm, seed, cell): record}."""
    found = {}
    for job in jobs:
        if job["kind"] == "eval" and os.path.exists(job["result"]):
            key = job["key"]
            with open(job["result"]) as f:
                recipe = [key["recipe"]] if by_recipe else []
                found[(arm_of(job), *recipe, key["train_seed"], key["cell"])] = json.load(f)
    return found


def write_curve(grid, candidates, arms, task, path, rule=RECIPE_RULE):
    """The grid's id success per arm as grouped bars (report.write_chart), targets as dashed lines."""
    labels = {
        c["name"]: "demos x{}\nsteps x{}".format(*c["point"]) + ("\ndropout" if c["point"][2] else "")
        for c in candidates
    }
    targets = {a: (f"target: {t}%", t) for (a, c), t in rule["targets"][task].items() if c == "id"}
    report_lib.write_chart(
        {(a, 0, labels[name]): r for (a, name, _, _), r in grid.items()},
        list(labels.values()),
        path,
        arms,
        {a: a for a in arms},
        targets,
        f"make {task}-recipes: id success at training seed 0, per grid point",
    )


def plans(study, rule=RECIPE_RULE):
    """(the grid's jobs, the final phase's jobs): the final phase is empty until every arm has chosen."""
    grid_jobs, candidates = grid_plan(study, rule), recipes(study.rule, rule)
    chosen = {a: choose(records_of(grid_jobs, True), a, candidates, rule) for a in study.trained}
    if not all(chosen.values()):
        return grid_jobs, []
    return grid_jobs, final_plan(study, {a: got[0] for a, got in chosen.items()}, rule)


def report_text(study, wall_minutes=None, allow_mixed=False, rule=RECIPE_RULE):
    """RESULTS.md of make <task>-recipes from the records written so far (the curve is write_curve's)."""
    grid_jobs, final_jobs = plans(study, rule)
    grid, final = records_of(grid_jobs, True), records_of(final_jobs, False)
    return report_markdown(grid, final, study, wall_minutes, allow_mixed, rule)


def main(args, study, rule=RECIPE_RULE):
    """A study's --recipes: run (or resume) the grid, choose, run the final phase, write the report -> exit
    code."""
    task, candidates = task_of(study.rule)[0], recipes(study.rule, rule)
    root, again, arms = f"results/{task}_recipes", f"make {task}-recipes", study.trained
    grid_jobs, final_jobs = plans(study, rule)
    if not args.report:
        log_dir, wall_path = f"runs/{task}_recipes/logs", f"{root}/run.json"  # one wall time, both phases
        failed = runner.run_study(grid_jobs, args.dry_run, args.workers, log_dir, again, wall_path)
        if failed is not None:
            return failed
        grid_jobs, final_jobs = plans(study, rule)  # the grid has run: the choice can be made
    if not final_jobs and args.dry_run:  # as many jobs whatever the choice
        waiting = final_plan(study, {a: candidates[-1] for a in arms}, rule)
        print(
            f"final phase: {len(waiting)} jobs (each arm's chosen recipe at training seeds "
            f"{', '.join(map(str, rule['final_seeds']))} on every cell), listed once the grid has run"
        )

    def report(wall, allow_mixed):
        grid = records_of(grid_jobs, True)
        if grid:
            write_curve(grid, candidates, arms, task, f"{root}/curve.png", rule)
        return report_text(study, wall, allow_mixed, rule)

    return runner.run_and_report(args, final_jobs, root, again, report)
