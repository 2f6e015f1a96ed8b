"""tools/pnp_calibration.py: set the pnp suite's difficulty (tasks/clutter.py's knobs) by a rule fixed before
any variant is run.

The paper's Table 3 variants sit near 50% on RoboCasa. A suite where every variant scores 95% cannot tell them
apart, and one where they all score 10% cannot either. So the suite's difficulty knobs are set by CALIBRATION
below, and only `full` at training seed 0 is ever trained to set them, on calibration scene seeds that no
evaluation uses:

    ladder of knob points, easy -> hard:   K0   K1   K2   K3   K4 (clutter), K5   K6   K7 (fewer demos)
                                           K8 (K4's clutter, between K6's and K7's demos)
                                           K9   K10  K11  K12 (K0's clutter, fewer demos)
    walks, in turn: K0-K7 from K2, then K8 (the first walk ended with no point: see LADDER), then K9-K12
    from K10 (K8's baseline check failed);
    a walk starts at its start, trains full (seed 0), evaluates every cell on the calibration seed;
    full's mean above the band -> one step harder; below it -> one step easier;
    the first point in the band whose failures are at most a third grasp failures (missed_grasp, dropped) is
    chosen; a step back to a point already tried (the band lies between two points) ends the walk: none fits,
    and the next walk begins.
    Then the baseline check, once, at the chosen point: no_prompt (seed 0) above 20% in id, so that the
    baseline is not a straw man. It never moves a walk: a failed check ends it, and the next walk begins;
    when no walk is left, the last chosen point is frozen and the failed check is reported.

    python tools/pnp_calibration.py run      # walk the ladder (resumable: finished jobs are kept)
    python tools/pnp_calibration.py plan     # the next point's commands, run nothing
    python tools/pnp_calibration.py report   # results/pnp_calibration/RESULTS.md from the records so far
    python tools/pnp_calibration.py cost     # time the world's closed loop; one checkpoint's evaluation cost
    python tools/pnp_calibration.py expert   # the expert on every variant x split: results/pnp/EXPERT.md
    python tools/pnp_calibration.py grasp-tolerance --scales 1,0.7   # what position error a grasp survives
    python tools/pnp_calibration.py picture --scales 1,0.7   # one scene at each scale, as the camera sees it

The chapters run as subprocesses (tools/runner.py's run_jobs); a knob point reaches them through
tasks/clutter.py's PNP_DIFFICULTY variable. Records (05_rollout's JSON line, with the knob point and the wall
time) go to results/pnp_calibration/records/; demos and checkpoints to data/pnp_calibration/ and
runs/pnp_calibration/ (neither committed).
"""

import dataclasses
import importlib
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import provenance as provenance_lib  # noqa: E402  (the machine)
import report as report_lib  # noqa: E402  (the failure table)
import runner  # noqa: E402  (the job runner, the record loader)
import stats  # noqa: E402  (the Wilson interval)

world_lib = runner.world_lib
from support import cli  # noqa: E402  (the command line every script shares)

tasks = importlib.import_module("tasks")
clutter = importlib.import_module("tasks.clutter")
pnp = tasks.get("pnp")
PY = sys.executable

# --- The rule, fixed in code before the first variant record ---------------------------------------------
# Seeds: evaluation draws episode i of --seed s with 00_world.episode_rng(s, i) for s below 00_world.DEMO_SEED
# (make paper: seed 0); demos use one seed per task family from DEMO_SEED on (DEMO_SEED + 6 for pnp). The
# calibration seed lies above every family's and below no evaluation's: its scenes are seen by neither.
DEMO_FAMILY_SEEDS = range(world_lib.DEMO_SEED, world_lib.DEMO_SEED + 100)  # room for 100 families' demos
CALIBRATION_SEED = 9000
LADDER = (  # knob points, easy -> hard: more objects, more look-alikes, more and closer goal distractors
    dict(objects=(5, 6), lookalike_share=0.25, goal_distractors=1, container_gap_m=0.05, other_sources=1),
    dict(objects=(5, 7), lookalike_share=0.4, goal_distractors=2, container_gap_m=0.04, other_sources=1),
    dict(objects=(5, 8), lookalike_share=0.5, goal_distractors=2, container_gap_m=0.03, other_sources=1),
    # ^ tasks/clutter.py's DIFFICULTY until the freeze (it then became K8, the point the rule chose)
    dict(objects=(6, 8), lookalike_share=0.75, goal_distractors=2, container_gap_m=0.02, other_sources=2),
    dict(objects=(7, 8), lookalike_share=1.0, goal_distractors=3, container_gap_m=0.01, other_sources=2),
    # K5-K7: K4's scene with fewer demos to learn from. Added after K2 and K3 both put full at 95.6%, before
    # any record of another variant: with the target marked by the prompt, clutter alone does not make it
    # hard to find; with less data, learning to find and follow the prompt among look-alikes is what gets
    # harder.
    *[dict(objects=(7, 8), lookalike_share=1.0, goal_distractors=3, container_gap_m=0.01, other_sources=2)]
    * 3,
    # K8: K4's scene with 75 demos. Added after the first walk (K0-K7) ended with no point, the band between
    # K6 (100 demos, 76.9%) and K7 (50 demos, 28.7%), before any record of another variant. 81% and 53% of
    # their failures were missed grasps or drops; smaller objects were measured first and do not help: the
    # expert's grasp survives a 2 cm error in every direction at today's size, and object_scale 0.7 forgives
    # less, not more (results/pnp/GRASP_TOLERANCE.md). So the objects stay, and K8 halves the data step.
    dict(objects=(7, 8), lookalike_share=1.0, goal_distractors=3, container_gap_m=0.01, other_sources=2),
    # K9-K12: K0's scene (the easiest clutter the suite allows: 5-6 objects, at least one colour and one shape
    # look-alike) with 150, 100, 75 and 60 demos. Added after K8's baseline check failed (no_prompt 0 of 20 in
    # id) and before any record of another variant. K8's full was in the band, but among 7-8 look-alikes at 75
    # demos the words alone never single out the target. This walk gives the words the easiest scene the suite
    # allows; full alone still sets its point, and the baseline is checked again there.
    *[dict(objects=(5, 6), lookalike_share=0.25, goal_distractors=1, container_gap_m=0.05, other_sources=1)]
    * 4,
)
DEMOS = (
    400,
    400,
    400,
    400,
    400,
    200,
    100,
    50,  # per knob point: ~67 demos per task variant, then fewer
    75,
    150,
    100,
    75,
    60,
)
WALKS = (  # (points easy -> hard, start); a walk that ends with no point hands over to the next
    (range(0, 8), 2),  # the first walk starts at the middle point, the default of the time
    (range(8, 9), 8),
    (range(9, 13), 10),
)
CALIBRATION = dict(
    ladder=LADDER,
    walks=WALKS,
    variant="full",
    train_seed=0,  # the only arm and seed whose results set the knobs
    demos=DEMOS,
    steps=4000,  # make paper's training budget
    miss_fraction=0.1,
    seed=CALIBRATION_SEED,
    episodes=20,
    cells=pnp.EVAL_SPLITS,  # 8 cells x 20 episodes = 160 per point
    band=(0.45, 0.75),  # full's mean success over the cells
    max_grasp_failure_share=1 / 3,
    grasp_failures=("missed_grasp", "dropped"),  # difficulty is not grasp physics
    # but finding and following (reported). missed_target: the hand closed more than tasks/pnp.py's
    # GRASP_TOLERANCE_M (2 cm) from the target's centre and never lifted it; the expert's grasp survives 2 cm
    # (results/pnp/GRASP_TOLERANCE.md), so that close aimed elsewhere. Split from missed_grasp after K0-K7's
    # records, before K8's evaluation records and before any variant record; K0-K7's missed_grasp count both.
    finding_failures=("wrong_object", "wrong_container", "misplaced", "missed_target"),
    # checked once at each walk's chosen point. A failed check ends that walk, and the next one begins (from
    # K8's on: the rule first made the check a report only). If every walk ends so, the suite is frozen at
    # the last walk's chosen point, and the report says that the baseline is below the check.
    baseline=dict(variant="no_prompt", cell="id", above=0.20),
)
OUT, RUNS, DATA = "results/pnp_calibration", "runs/pnp_calibration", "data/pnp_calibration"


def check_calibration_seed(seed):
    """A calibration seed must build scenes that neither evaluation nor any demo family ever builds."""
    if seed < world_lib.DEMO_SEED:
        raise cli.UserError(
            f"seed {seed} is an evaluation seed (evaluation uses seeds below "
            f"{world_lib.DEMO_SEED}); calibrate on seed {CALIBRATION_SEED}"
        )
    if seed in DEMO_FAMILY_SEEDS:
        raise cli.UserError(
            f"seed {seed} is reserved for demos (seeds {DEMO_FAMILY_SEEDS.start}-"
            f"{DEMO_FAMILY_SEEDS.stop - 1}); calibrate on seed {CALIBRATION_SEED}"
        )
    return seed


# --- The jobs of one knob point, in runner.run_jobs' format ----------------------------------------------
def jobs(rule, index, variant, cells):
    """The training (its own demo folder: points never share demos), then one evaluation per cell."""
    point, seed = f"K{index}", rule["train_seed"]
    run = f"{RUNS}/{point}/{variant}_s{seed}"
    train = dict(
        kind="train",
        result=f"{run}/train_done.json",
        command=[
            PY,
            "04_train.py",
            "--variant",
            variant,
            "--seed",
            str(seed),
            "--out",
            run,
            "--resume",
            "--steps",
            str(rule["steps"]),
            "--miss-fraction",
            str(rule["miss_fraction"]),
            "--demos-dir",
            f"{DATA}/{point}/demos",
            "--demos",
            f"pnp={rule['demos'][index]}",
        ],
    )
    evals = [
        dict(
            kind="eval",
            result=f"{OUT}/records/{point}_{variant}_s{seed}_{cell}.json",
            needs=train["result"],
            command=[
                PY,
                "05_rollout.py",
                "--policy",
                f"{run}/policy.pt",
                "--task",
                "pnp",
                "--split",
                cell,
                "--episodes",
                str(rule["episodes"]),
                "--seed",
                str(check_calibration_seed(rule["seed"])),
            ],
            key=dict(
                variant=variant,
                train_seed=seed,
                cell=cell,
                point=point,
                knobs=rule["ladder"][index],
                demos=rule["demos"][index],
                calibration=True,
            ),
        )
        for cell in cells
    ]
    return [train] + evals


def records_of(index, rule=CALIBRATION):
    """{(variant, training seed, cell): record} of one knob point; a record made with other knobs or demos
    than the rule's point is refused (a ladder edited after a run never borrows the old point's records)."""
    found = runner.load_records(f"{OUT}/records", key=("point", "variant", "train_seed", "cell"))
    kept = {key[1:]: r for key, r in found.items() if key[0] == f"K{index}"}
    for r in kept.values():
        config = ((r.get("provenance") or {}).get("checkpoint") or {}).get("train_config") or {}
        made = (json.loads(json.dumps(r["knobs"])), config.get("demos"))
        wanted = (json.loads(json.dumps(rule["ladder"][index])), f"pnp={rule['demos'][index]}")
        if made != wanted:
            raise cli.UserError(
                f"K{index}'s record {r['cell']} was made with {made}, the rule says {wanted}:"
                f" move {OUT}/records/K{index}_* aside and run again"
            )
    return kept


# --- The rule's verdict on one knob point, and the walk ----------------------------------------------------
def point_summary(records, rule):
    """records of full's cells at one point -> mean success, the shares of grasp failures and of finding
    failures (the wrong object or container, the target let go elsewhere), and where it lies."""
    episodes, successes = sum(r["episodes"] for r in records), sum(r["successes"] for r in records)
    failures = {}
    for r in records:
        for reason, n in r["failures"].items():
            failures[reason] = failures.get(reason, 0) + n
    share = lambda kinds: sum(failures.get(k, 0) for k in kinds) / max(sum(failures.values()), 1)
    grasp, mean, (low, high) = share(rule["grasp_failures"]), successes / episodes, rule["band"]
    return dict(
        mean=mean,
        ci95=stats.wilson(successes, episodes),
        grasp_share=grasp,
        finding_share=share(rule["finding_failures"]),
        failures=failures,
        where="below" if mean < low else "above" if mean > high else "in",
        grasp_ok=grasp <= rule["max_grasp_failure_share"],
    )


def next_step(summaries, rule, checks=None):
    """The walks in turn: {point index: summary}, {point index: the baseline's success in its cell} ->
    ("train", index) | ("check", index) | ("chosen", index) | ("none", reason). A walk that ends with no
    point, or whose chosen point fails the baseline check, hands over to the next; when every walk has ended
    and some point was chosen, the last chosen point stands (its failed check is reported)."""
    checks, ended, failed = checks or {}, [], []
    for points, start in rule["walks"]:
        verdict, value = walk(summaries, rule, points, start)
        if verdict == "chosen" and value not in checks:
            return "check", value
        if verdict == "chosen" and checks[value] > rule["baseline"]["above"]:
            return "chosen", value
        if verdict == "chosen":
            failed.append(value)
            value = f"K{value}'s baseline check failed ({checks[value]:.0%})"
        elif verdict != "none":
            return verdict, value
        ended.append(f"K{points[0]}-K{points[-1]}: {value}")
    return ("chosen", failed[-1]) if failed else ("none", "; ".join(ended))


def walk(summaries, rule, points, start):
    """One walk over `points` (easy -> hard) from `start` -> ("train" | "chosen", index) | ("none", why)."""
    index, direction = start, 0
    while index in summaries:
        summary = summaries[index]
        if summary["where"] == "in" and summary["grasp_ok"]:
            return "chosen", index
        if summary["where"] == "in":
            return "none", (
                f"K{index} is in the band, but {summary['grasp_share']:.0%} of its failures are "
                f"grasp failures (at most {rule['max_grasp_failure_share']:.0%})"
            )
        step = 1 if summary["where"] == "above" else -1
        if direction and step != direction:
            return "none", (
                f"no knob point puts full in {rule['band']}: the band lies between "
                f"K{index - direction} and K{index}"
            )
        direction, index = step, index + step
        if index not in points:
            return "none", f"no knob point puts full in {rule['band']}: the band lies beyond the walk"
    return "train", index


def choice(rule=CALIBRATION):
    """The rule's verdict on the committed records, without a report: ("chosen", index) once the suite is
    set; tools/pnp_study.py checks that tasks/clutter.py holds that point before it runs anything."""
    variant, seed, base, summaries, checks = rule["variant"], rule["train_seed"], rule["baseline"], {}, {}
    for index in range(len(rule["ladder"])):
        records = records_of(index, rule)
        if all((variant, seed, c) in records for c in rule["cells"]):
            summaries[index] = point_summary([records[(variant, seed, c)] for c in rule["cells"]], rule)
        if (check := records.get((base["variant"], seed, base["cell"]))) is not None:
            checks[index] = check["success_rate"]
    return next_step(summaries, rule, checks)


# --- The report ----------------------------------------------------------------------------------------
def report(rule=CALIBRATION, write=True):
    """RESULTS.md from the records (printed; written unless write=False) -> the walk's next step."""
    variant, seed, cells = rule["variant"], rule["train_seed"], list(rule["cells"])
    lines = [
        "# The pnp suite's calibration",
        "",
        f"Rule (`tools/pnp_calibration.py`, `CALIBRATION`): `{variant}` at training seed {seed} only, "
        f"the demos of each point, {rule['steps']} steps; {rule['episodes']} episodes per cell on "
        f"calibration seed {rule['seed']} (evaluation never uses it); target band {rule['band'][0]:.0%}-"
        f"{rule['band'][1]:.0%} for the mean over {len(cells)} cells; at most "
        f"{rule['max_grasp_failure_share']:.0%} of the failures missed_grasp or dropped. Finding "
        f"failures: {', '.join(rule['finding_failures'])} (the rest of the failures are timeouts).",
        "",
        "K0-K7's records predate missed_target (a close more than 2 cm from the target's centre): "
        "their missed_grasp counts both a close on the target and one elsewhere.",
        "",
        "| point | knobs | " + " | ".join(cells) + " | mean [95% CI] | grasp failures | "
        "finding failures | verdict |",
        "|---|---|" + "---|" * (len(cells) + 4),
    ]
    summaries, failure_rows = {}, []
    for index, point in enumerate(rule["ladder"]):
        records = records_of(index)
        if not all((variant, seed, c) in records for c in cells):
            continue
        found = [records[(variant, seed, c)] for c in cells]
        summaries[index] = s = point_summary(found, rule)
        knobs = ", ".join(f"{k} {v}" for k, v in point.items()) + f"; {rule['demos'][index]} demos"
        rates = " | ".join(f"{100 * r['success_rate']:.0f}" for r in found)
        lines.append(
            f"| K{index} | {knobs} | {rates} | {100 * s['mean']:.1f} [{100 * s['ci95'][0]:.0f}, "
            f"{100 * s['ci95'][1]:.0f}] | {100 * s['grasp_share']:.0f}% | "
            f"{100 * s['finding_share']:.0f}% | {s['where']} the band |"
        )
        failure_rows.append((f"K{index}", {c: records[(variant, seed, c)] for c in cells}))
    base = rule["baseline"]
    checked = {i: records_of(i).get((base["variant"], seed, base["cell"])) for i in summaries}
    checked = {i: r for i, r in checked.items() if r is not None}
    verdict, value = next_step(summaries, rule, {i: r["success_rate"] for i, r in checked.items()})
    if failure_rows:
        lines += ["", f"Why `{variant}` fails, per point and cell:", ""]
        lines += report_lib.failure_table(failure_rows, cells)
    lines.append("")
    for points, start in rule["walks"]:  # each walk: where it ended, and its baseline check
        ended, name = walk(summaries, rule, points, start), f"Walk K{points[0]}-K{points[-1]} (from K{start})"
        if ended[0] == "none":
            lines.append(f"{name} ended with no point: {ended[1]}.")
        elif ended[0] == "chosen" and (record := checked.get(ended[1])) is not None:
            passed = record["success_rate"] > base["above"]
            lines.append(
                f"{name} chose K{ended[1]}. Baseline check there: {base['variant']} "
                f"{100 * record['success_rate']:.0f}% in {base['cell']} "
                f"({'above' if passed else 'NOT above'} {base['above']:.0%}); {record['episodes']} "
                "episodes, failures: "
                + (", ".join(f"{k} {v}" for k, v in sorted(record["failures"].items())) or "none")
                + ("." if passed else "; the walk ends there.")
            )
    lines += [
        {
            "chosen": f"Chosen: K{value} ({rule['ladder'][value] if verdict == 'chosen' else ''}).",
            "check": f"Not finished: K{value} is chosen; its baseline check is next.",
            "train": f"Not finished: K{value} is the next point to train.",
            "none": f"No point fits: {value}.",
        }[verdict]
    ]
    if verdict == "chosen" and checked[value]["success_rate"] <= base["above"]:
        lines.append(
            f"Every walk has ended, so the suite is frozen at the last chosen point, K{value}, and its "
            f"words-only baseline stays below the check: {100 * checked[value]['success_rate']:.0f}% in "
            f"{base['cell']}."
        )
    if write:
        os.makedirs(OUT, exist_ok=True)
        with open(f"{OUT}/RESULTS.md", "w") as f:
            f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return verdict, value


def run(rule=CALIBRATION, dry_run=False, workers=1):
    """Walk the ladder until the rule chooses a point or finds none, then run the baseline check."""
    while True:
        verdict, index = report(rule, write=not dry_run)
        if verdict == "none":
            return 1
        if verdict == "chosen":
            return 0
        base = rule["baseline"]
        variant, cells = (
            (base["variant"], [base["cell"]]) if verdict == "check" else (rule["variant"], rule["cells"])
        )
        os.environ[clutter.DIFFICULTY_ENV] = json.dumps(rule["ladder"][index])  # the subprocesses' knob point
        print(f"K{index}: {clutter.DIFFICULTY_ENV}={os.environ[clutter.DIFFICULTY_ENV]}", flush=True)
        failed = runner.run_study(
            jobs(rule, index, variant, cells),
            dry_run,
            workers,
            f"{RUNS}/logs",
            "python tools/pnp_calibration.py run",
        )
        if failed is not None or dry_run:
            return failed or 0


# --- The cost of the closed loop, and the expert on every cell ---------------------------------------------
def cost(episodes=20, max_steps=80, policy_ms=6.0, chunk=8):
    """The world's cost of a policy's closed loop, measured: the expert acting, both views rendered once per
    8-step chunk (a policy reads them once per chunk). Then one checkpoint's evaluation over the proposed
    cells: 50 episodes a cell, half of them successes, half timeouts (max_steps), each chunk costing policy_ms
    more."""
    common, world, steps = importlib.import_module("tasks.common"), world_lib.World(), 0
    start = time.perf_counter()
    for i in range(episodes):
        obs = world.reset(pnp.sample("id", world_lib.episode_rng(0, i)), tasks.load)
        scripted = common.expert(world)
        for t in range(max_steps):
            if t % chunk == 0:
                obs["third"], obs["wrist"]  # rendered on first read
            obs, steps = world.step(scripted.act(obs)), steps + 1
            if common.episode_status(world)["done"]:
                break
    seconds = time.perf_counter() - start
    step_s, success_steps, cells = seconds / steps, steps / episodes, len(pnp.EVAL_SPLITS)
    episode_s = lambda n: n * step_s + np.ceil(n / chunk) * policy_ms / 1e3
    mean_s = (episode_s(success_steps) + episode_s(max_steps)) / 2
    print(
        f"world with chunked rendering: {1 / step_s:.1f} control steps/s, {success_steps:.0f} steps an "
        f"expert episode, {seconds / episodes:.2f} s an episode (with its reset)"
    )
    print(
        f"a policy episode: ~{episode_s(success_steps):.2f} s (success), ~{episode_s(max_steps):.2f} s "
        f"(timeout at {max_steps} steps); {cells} cells x 50 episodes at 50% success: "
        f"~{cells * 50 * mean_s / 60:.1f} min of one core a checkpoint; 35 checkpoints: "
        f"~{35 * cells * 50 * mean_s / 3600:.1f} h"
    )
    return 0


def expert(episodes, out="results/pnp/EXPERT"):
    """The expert (tasks/common.run_expert, no rendering) on every task variant x split, `episodes` each, at
    the knobs of PNP_DIFFICULTY (unset: the default DIFFICULTY), evaluation seed 0 -> `out`.md and .json
    (per-episode reasons); a quarter of the scenes again with a missed first grasp (the demos' retries)."""
    common, world, rows, cells = importlib.import_module("tasks.common"), world_lib.World(), [], {}
    knobs, env = clutter.difficulty(), os.environ.get(clutter.DIFFICULTY_ENV)
    for split in ("id", "ood_object", "ood_position"):
        for variant in pnp.VARIANTS:
            reasons, steps, misses = [], 0, []
            for i in range(episodes):
                scene = dict(
                    pnp.sample_variant(variant, split, world_lib.episode_rng(0, i), dict(knobs)), split=split
                )
                result = common.run_expert(world, scene, 120, keep_data=False)
                reasons.append(result["reason"])
                steps += result["steps"]
                if i < episodes // 4:
                    misses.append(common.run_expert(world, scene, 120, miss=True, keep_data=False)["reason"])
            cells[f"{variant}/{split}"] = dict(reasons=reasons, miss_reasons=misses)
            rows.append(
                f"| {variant} | {split} | {reasons.count('success')}/{episodes} | "
                f"{misses.count('success')}/{len(misses)} | {steps / episodes:.0f} |"
            )
            print(rows[-1], flush=True)
    total = sum(c["reasons"].count("success") for c in cells.values())
    lines = [
        "# The pnp suite's expert",
        "",
        f"`{f'{clutter.DIFFICULTY_ENV}={env!r} ' if env else ''}python tools/pnp_calibration.py expert "
        f"--episodes {episodes}{'' if out == 'results/pnp/EXPERT' else f' --expert-report {out}'}`: "
        "the scripted "
        "expert (tasks/pnp.py) at "
        + (
            "the default DIFFICULTY"
            if knobs == clutter.DIFFICULTY
            else "knobs " + ", ".join(f"{k} {v}" for k, v in knobs.items())
        )
        + f", episodes 0-{episodes - 1} of seed 0 per cell; the miss column replays the first quarter "
        "with a missed first grasp and its retry.",
        "",
        "| variant | split | success | with a miss | steps / episode |",
        "|---|---|---|---|---|",
        *rows,
        "",
        f"All cells: {total}/{episodes * len(cells)}.",
    ]
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(f"{out}.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    json_path = os.path.join(os.path.dirname(out), os.path.basename(out).lower() + ".json")  # expert.json
    with open(json_path, "w") as f:
        json.dump(dict(episodes=episodes, seed=0, knobs=knobs, cells=cells), f, indent=1)
    return 0


# --- Grasp tolerance: what position error a grasp survives, by object size ----------------------------------
# y: across the fingers (they close along y); up, down: closing above or below the object's centre (the hand
# stops at 00_world's WORKSPACE_LO, 1.5 cm above the table)
DIRECTIONS = dict(x=((1, 0, 0), (-1, 0, 0)), y=((0, 1, 0), (0, -1, 0)), up=((0, 0, 1),), down=((0, 0, -1),))


def tolerance_scenes(count, knobs):
    """`count` fixed scenes: episode i of seed 0, variant i mod 6, split i // 6 mod 3 (every target shape)."""
    splits, variants = ("id", "ood_object", "ood_position"), list(pnp.VARIANTS)
    return [
        dict(
            pnp.sample_variant(variants[i % 6], splits[i // 6 % 3], world_lib.episode_rng(0, i), knobs),
            split=splits[i // 6 % 3],
        )
        for i in range(count)
    ]


def offset_episode(world, scene, offset_m, max_steps=120):
    """The expert's episode with its grasp `offset_m` off the object's centre -> its reason."""
    common = importlib.import_module("tasks.common")
    obs, scripted = world.reset(scene, tasks.load), pnp.Expert(world, offset_m=offset_m)
    for _ in range(max_steps):
        obs = world.step(scripted.act(obs))
        if (verdict := common.episode_status(world))["done"]:
            return verdict["reason"]
    return common.timeout_reason(world)


def grasp_tolerance(scales, offsets_cm, axes, count, out="results/pnp"):
    """The expert on `count` fixed scenes per object scale, its grasp offset by d cm along each of `axes`
    (DIRECTIONS; d = 0: once) -> results/pnp/grasp_tolerance.json and GRASP_TOLERANCE.md. Physics only:
    nothing is trained. A run adds its cells (scale, d, axis) to those of earlier runs on the same scenes and
    clutter, so that scales and axes can run apart (one per core)."""
    world, cells, start, episodes = world_lib.World(), [], time.perf_counter(), 0
    for scale in scales:
        scenes = tolerance_scenes(count, {**clutter.difficulty(), "object_scale": scale})
        for d in offsets_cm:
            found = {}
            for axis in axes[:1] if d == 0 else axes:
                found[axis] = [
                    offset_episode(world, s, tuple(v * d / 100 for v in sign))
                    for sign in DIRECTIONS[axis]
                    for s in scenes
                ]
                episodes += len(found[axis])
            if d == 0:
                found = dict.fromkeys(DIRECTIONS, found[axes[0]])  # no offset: one run stands for every axis
            cells.append(dict(scale=scale, offset_cm=d, **found))
            print(tolerance_row(cells[-1]), flush=True)
    listed = lambda values: ",".join(f"{v:g}" for v in values)
    env = os.environ.get(clutter.DIFFICULTY_ENV)
    command = (
        f"{f'{clutter.DIFFICULTY_ENV}={env!r} ' if env else ''}python tools/pnp_calibration.py "
        f"grasp-tolerance --scales {listed(scales)} --offsets-cm {listed(offsets_cm)} "
        f"--axes {','.join(axes)} --scenes {count}"
    )
    run = dict(
        command=command,
        seconds=time.perf_counter() - start,
        episodes=episodes,
        machine=provenance_lib.machine(),
    )
    knobs = {k: v for k, v in clutter.difficulty().items() if k != "object_scale"}
    path, earlier = f"{out}/grasp_tolerance.json", dict(cells=[], runs=[])
    if os.path.exists(path):
        with open(path) as f:
            earlier = json.load(f)
        if (earlier["scenes"], earlier["knobs"]) != (count, json.loads(json.dumps(knobs))):
            earlier = dict(cells=[], runs=[])  # other scenes: their cells would not compare with these
    merged = {(c["scale"], c["offset_cm"]): c for c in earlier["cells"]}
    for c in cells:
        merged[(c["scale"], c["offset_cm"])] = {**merged.get((c["scale"], c["offset_cm"]), {}), **c}
    order = sorted(merged, key=lambda k: (-k[0], k[1]))  # scales large to small, offsets small to large
    found = dict(scenes=count, knobs=knobs, cells=[merged[k] for k in order], runs=earlier["runs"] + [run])
    os.makedirs(out, exist_ok=True)
    with open(path, "w") as f:
        json.dump(found, f, indent=1)
    with open(f"{out}/GRASP_TOLERANCE.md", "w") as f:
        f.write("\n".join(tolerance_report(found)) + "\n")
    return 0


def tolerance_row(cell):
    """One table row: success per axis (blank where no run measured it), the failures over all axes."""
    rate = lambda rs: f"{rs.count('success')}/{len(rs)} ({100 * rs.count('success') / len(rs):.0f}%)"
    measured = [a for a in DIRECTIONS if a in cell]
    reasons = [r for a in (measured[:1] if cell["offset_cm"] == 0 else measured) for r in cell[a]]
    counts = ", ".join(f"{r} {reasons.count(r)}" for r in sorted(set(reasons)) if r != "success")
    rates = " | ".join(rate(cell[a]) if a in cell else "" for a in DIRECTIONS)
    return f"| {cell['scale']:g} | {cell['offset_cm']:g} | {rates} | {counts or 'none'} |"


def tolerance_report(found):
    """GRASP_TOLERANCE.md's lines from grasp_tolerance.json."""
    count, knobs = found["scenes"], found["knobs"]
    return [
        "# Grasp tolerance of the pnp suite's objects",
        "",
        f"The scripted expert (tasks/pnp.py, offset_m) on {count} fixed scenes (episode i of seed 0, "
        "every variant in every split, so every target shape), its grasp waypoints d cm off the target's "
        "centre: along +x and -x (along the fingers' width, toward and away from the robot), along +y "
        f"and -y (across the fingers, which close along y), each 2 x {count} episodes; up and down "
        f"(closing above or below the centre; the hand stops 1.5 cm above the table), {count} each; "
        f"{count} in all at d = 0. Success is the whole episode's (grasped, carried and placed); the "
        "failures name what went wrong. Clutter knobs: "
        f"{', '.join(f'{k} {v}' for k, v in knobs.items())}.",
        "",
        "| object_scale | d (cm) | success, offset along x | along y | up | down | failures |",
        "|---|---|---|---|---|---|---|",
        *map(tolerance_row, found["cells"]),
        "",
        "Runs:",
        "",
        *[
            f"- `{r['command']}`: {r['seconds'] / 60:.1f} min for {r['episodes']} episodes on "
            f"{provenance_lib.machine_text(r['machine'])}, {r['machine']['cores']} cores "
            "(shared with training runs; nice -n 10)"
            for r in found["runs"]
        ],
    ]


def picture(scales, episode=0):
    """One scene (episode `episode` of seed 0, id) at each object scale, third-person view, as the camera
    gives it (224 px) above what the policy reads (64 px, shown 3.5x) -> results/pnp/objects_at_scales.png."""
    import cv2

    world, policy_px, panels = world_lib.World(), 64, []
    for scale in scales:
        knobs = {**clutter.difficulty(), "object_scale": scale}
        scene = dict(
            pnp.sample_variant("plate_to_bowl", "id", world_lib.episode_rng(0, episode), knobs), split="id"
        )
        third = world.reset(scene, tasks.load)["third"]
        small = cv2.resize(
            cv2.resize(third, (policy_px, policy_px), interpolation=cv2.INTER_AREA),
            third.shape[:2][::-1],
            interpolation=cv2.INTER_NEAREST,
        )
        panel = np.concatenate([third, small], axis=0)
        cv2.putText(panel, f"object_scale {scale:g}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255))
        panels.append(panel)
        print(f"object_scale {scale:g}: {scene['instruction']}")
    os.makedirs("results/pnp", exist_ok=True)
    cv2.imwrite(
        "results/pnp/objects_at_scales.png", cv2.cvtColor(np.concatenate(panels, axis=1), cv2.COLOR_RGB2BGR)
    )
    return 0


def numbers(text, flag):
    """ "1,0.8" -> (1.0, 0.8); anything else is a UserError naming the flag."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise cli.UserError(f"{flag} must be comma-separated numbers, got {text!r}") from None


SUBCOMMANDS = ("run", "plan", "report", "cost", "expert", "grasp-tolerance", "picture")


@dataclasses.dataclass
class Config:
    subcommand: cli.Positional[cli.choices(SUBCOMMANDS)] = "run"
    """run: walk the ladder (resumable); plan: its next jobs, run nothing; report: RESULTS.md from the
    records; cost: the closed loop's cost; expert: the expert on every cell; grasp-tolerance; picture (the
    module's docstring says what each does)"""
    episodes: int = 40
    """`expert`: episodes per variant x split"""
    expert_report: str = "results/pnp/EXPERT"
    """`expert`: its report, <this>.md (its reasons: .json)"""
    workers: int = 1
    """`run`: jobs at a time, one thread each if > 1 (tools/runner.py's run_jobs)"""
    scales: str = "1"
    """`grasp-tolerance`, `picture`: object scales, comma-separated (clutter's object_scale)"""
    offsets_cm: str = "0,1,2,3"
    """`grasp-tolerance`: grasp offsets d, comma-separated"""
    axes: str = "x,y,up,down"
    """`grasp-tolerance`: the directions of the offsets, comma-separated"""
    scenes: int = 18
    """`grasp-tolerance`: fixed scenes per scale (18: every variant in every split once)"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, episodes=cli.at_least(1), workers=cli.at_least(1), scenes=cli.at_least(1))
        low, high = clutter.KNOB_RANGES["object_scale"]
        if not all(low <= v <= high for v in numbers(self.scales, "--scales")):
            raise cli.UserError(f"--scales must lie in [{low}, {high}], got {self.scales}")
        if not set(self.axes.split(",")) <= set(DIRECTIONS):
            raise cli.UserError(f"--axes must be some of {','.join(DIRECTIONS)}, got {self.axes}")
        if not all(0 <= v <= 10 for v in numbers(self.offsets_cm, "--offsets-cm")):
            raise cli.UserError(f"--offsets-cm must lie in [0, 10], got {self.offsets_cm}")


def parse_config(argv):
    return cli.parse(argv, Config)


def main(cfg):
    if cfg.subcommand == "cost":
        return cost()
    if cfg.subcommand == "expert":
        return expert(cfg.episodes, cfg.expert_report)
    if cfg.subcommand == "picture":
        return picture(numbers(cfg.scales, "--scales"))
    if cfg.subcommand == "grasp-tolerance":
        offsets, axes = numbers(cfg.offsets_cm, "--offsets-cm"), tuple(cfg.axes.split(","))
        return grasp_tolerance(numbers(cfg.scales, "--scales"), offsets, axes, cfg.scenes)
    if cfg.subcommand == "report":
        report()
        return 0
    return run(dry_run=cfg.subcommand == "plan", workers=cfg.workers)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
