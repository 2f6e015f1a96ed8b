"""tools/pnp_calibration.py: set the pnp suite's difficulty (tasks/pnp.py) by a rule fixed before any variant is run.

The paper's Table 3 variants sit near 50% on RoboCasa. A suite where every variant scores 95% cannot tell them
apart, and one where they all score 10% cannot either. So the suite's difficulty knobs (tasks/pnp.py's DIFFICULTY)
are set by CALIBRATION below, and only `full` at training seed 0 is ever trained to set them, on calibration scene
seeds that no evaluation uses:

    ladder of knob points, easy -> hard:   K0   K1   K2   K3   K4
    start at START, train full (seed 0), evaluate every cell on the calibration seed;
    full's mean above the band -> one step harder; below it -> one step easier;
    the first point in the band whose failures are at most a third grasp failures (missed_grasp, dropped) is chosen;
    a step back to a point already tried (the band lies between two points) ends the walk: no point fits.
    Then the baseline check, once, at the chosen point: no_prompt (seed 0) above 20% in id, so that the
    baseline is not a straw man. It is a check, not a target: a failed check is reported, never tuned on.

    python tools/pnp_calibration.py run        # walk the ladder (resumable: finished trainings and records are kept)
    python tools/pnp_calibration.py plan       # the commands of the next point, run nothing
    python tools/pnp_calibration.py report     # results/pnp_calibration/RESULTS.md from the records so far
    python tools/pnp_calibration.py cost       # time the world's closed loop; the evaluation cost of one checkpoint
    python tools/pnp_calibration.py expert     # the expert on every variant x split: results/pnp/EXPERT.md

The chapters run as subprocesses; a knob point reaches them through tasks/pnp.py's PNP_DIFFICULTY variable. Records
(05_rollout's JSON line, with the knob point and the wall time) go to results/pnp_calibration/records/; demos and
checkpoints to data/pnp_calibration/ and runs/pnp_calibration/ (neither committed).
"""

import dataclasses
import importlib
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT_DIR)
world_lib = importlib.import_module("00_world")
pnp = importlib.import_module("tasks.pnp")
PY = sys.executable

# --- The rule, fixed in code before the first variant record ---------------------------------------------
# Seeds: evaluation draws episode i of --seed s with 00_world.episode_rng(s, i) for s below 00_world.DEMO_SEED
# (make paper: seed 0); demos use one seed per task family from DEMO_SEED on (DEMO_SEED + 6 for pnp). The
# calibration seed lies above every family's and below no evaluation's: its scenes are seen by neither.
DEMO_FAMILY_SEEDS = range(world_lib.DEMO_SEED, world_lib.DEMO_SEED + 100)  # room for 100 task families' demos
CALIBRATION_SEED = 9000
LADDER = (  # knob points, easy -> hard: more objects, more look-alikes, more and closer goal distractors
    dict(objects=(5, 6), lookalike_share=0.25, goal_distractors=1, container_gap_m=0.05, other_sources=1),
    dict(objects=(5, 7), lookalike_share=0.4, goal_distractors=2, container_gap_m=0.04, other_sources=1),
    dict(
        objects=(5, 8), lookalike_share=0.5, goal_distractors=2, container_gap_m=0.03, other_sources=1
    ),  # default
    dict(objects=(6, 8), lookalike_share=0.75, goal_distractors=2, container_gap_m=0.02, other_sources=2),
    dict(objects=(7, 8), lookalike_share=1.0, goal_distractors=3, container_gap_m=0.01, other_sources=2),
)
CALIBRATION = dict(
    ladder=LADDER,
    start=2,  # tasks/pnp.py's DIFFICULTY is the ladder's middle point
    variant="full",
    train_seed=0,  # the only arm and seed whose results set the knobs
    demos=400,
    steps=4000,
    miss_fraction=0.1,  # ~67 demos per task variant; make paper's training budget
    seed=CALIBRATION_SEED,
    episodes=20,
    cells=pnp.EVAL_SPLITS,  # 8 cells x 20 episodes = 160 per point
    band=(0.45, 0.75),  # full's mean success over the cells
    max_grasp_failure_share=1 / 3,
    grasp_failures=("missed_grasp", "dropped"),  # difficulty is not grasp physics
    baseline=dict(variant="no_prompt", cell="id", above=0.20),  # checked once, at the chosen point
)
OUT, RUNS, DATA = "results/pnp_calibration", "runs/pnp_calibration", "data/pnp_calibration"


def check_calibration_seed(seed):
    """A calibration seed must build scenes that neither evaluation nor any demo family ever builds."""
    if seed < world_lib.DEMO_SEED:
        raise world_lib.UserError(
            f"seed {seed} is an evaluation seed (evaluation uses seeds below "
            f"{world_lib.DEMO_SEED}); calibrate on seed {CALIBRATION_SEED}"
        )
    if seed in DEMO_FAMILY_SEEDS:
        raise world_lib.UserError(
            f"seed {seed} is reserved for demos (seeds {DEMO_FAMILY_SEEDS.start}-"
            f"{DEMO_FAMILY_SEEDS.stop - 1}); calibrate on seed {CALIBRATION_SEED}"
        )
    return seed


# --- The commands of one knob point ----------------------------------------------------------------------
def point_name(index):
    return f"K{index}"


def knob_env(point):
    """The environment the chapters run in at this knob point (tasks/pnp.py reads PNP_DIFFICULTY)."""
    return {
        **os.environ,
        pnp.DIFFICULTY_ENV: json.dumps(point),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }


def demo_flags(rule):
    """04_train's demo flags for pnp demos only: one entry per task family, `--demos task=N`."""
    return ["--demos", f"pnp={rule['demos']}"]


def train_argv(rule, index, variant, seed):
    """04_train's command for one arm at one knob point: its own demo folder, so points never share demos."""
    run = f"{RUNS}/{point_name(index)}/{variant}_s{seed}"
    return [
        PY,
        "04_train.py",
        "--variant",
        variant,
        "--seed",
        str(seed),
        "--out",
        run,
        "--steps",
        str(rule["steps"]),
        "--miss-fraction",
        str(rule["miss_fraction"]),
        "--demos-dir",
        f"{DATA}/{point_name(index)}/demos",
        "--resume",
        *demo_flags(rule),
    ]


def eval_argv(rule, index, variant, seed, cell):
    run = f"{RUNS}/{point_name(index)}/{variant}_s{seed}"
    return [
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
    ]


def record_path(index, variant, seed, cell):
    return f"{OUT}/records/{point_name(index)}_{variant}_s{seed}_{cell}.json"


def jobs(rule, index, variant, cells):
    """(output file, command) pairs: the training, then one evaluation per cell."""
    seed = rule["train_seed"]
    train = (
        f"{RUNS}/{point_name(index)}/{variant}_s{seed}/train_done.json",
        train_argv(rule, index, variant, seed),
    )
    return [train] + [
        (record_path(index, variant, seed, c), eval_argv(rule, index, variant, seed, c)) for c in cells
    ]


# --- Running: each job once, its output the proof it ran -------------------------------------------------
def run_job(output, command, point, index):
    """Run one command unless its output exists; an evaluation's last JSON line becomes its record."""
    if os.path.exists(output):
        return
    print(f"{point_name(index)}: {' '.join(command[1:])}", flush=True)
    start = time.time()
    done = subprocess.run(command, cwd=ROOT_DIR, env=knob_env(point), capture_output=True, text=True)
    if done.returncode != 0:
        raise world_lib.UserError(
            f"{' '.join(command[1:3])} failed (exit {done.returncode}): "
            f"{(done.stderr.strip().splitlines() or [''])[-1][:200]}"
        )
    if command[1] == "05_rollout.py":
        record = json.loads(done.stdout.strip().splitlines()[-1])
        record.update(
            knobs=point,
            point=point_name(index),
            wall_s=round(time.time() - start, 1),
            command=command[1:],
            calibration=True,
        )
        os.makedirs(os.path.dirname(output), exist_ok=True)
        with open(output + ".tmp", "w") as f:
            json.dump(record, f, indent=1)
        os.replace(output + ".tmp", output)  # a record is whole or absent


def load_record(index, variant, seed, cell):
    path = record_path(index, variant, seed, cell)
    return json.load(open(path)) if os.path.exists(path) else None


# --- The rule's verdict on one knob point ----------------------------------------------------------------
def point_summary(records, rule):
    """records of full's cells at one point -> mean success, grasp-failure share, and where it lies."""
    episodes = sum(r["episodes"] for r in records)
    mean = sum(r["successes"] for r in records) / episodes
    failures = {}
    for r in records:
        for reason, n in r["failures"].items():
            failures[reason] = failures.get(reason, 0) + n
    grasp = sum(failures.get(k, 0) for k in rule["grasp_failures"]) / max(sum(failures.values()), 1)
    low, high = rule["band"]
    where = "below" if mean < low else "above" if mean > high else "in"
    return dict(
        mean=mean,
        grasp_share=grasp,
        where=where,
        failures=failures,
        grasp_ok=grasp <= rule["max_grasp_failure_share"],
    )


def next_step(summaries, rule):
    """The walk: {point index: summary} -> ("train", index) | ("chosen", index) | ("none", reason)."""
    index, direction = rule["start"], 0
    while index in summaries:
        summary = summaries[index]
        if summary["where"] == "in":
            if summary["grasp_ok"]:
                return "chosen", index
            return (
                "none",
                f"{point_name(index)} is in the band, but {summary['grasp_share']:.0%} of its failures "
                f"are grasp failures (at most {rule['max_grasp_failure_share']:.0%})",
            )
        step = 1 if summary["where"] == "above" else -1
        if direction and step != direction:
            return (
                "none",
                f"no knob point puts full in {rule['band']}: the band lies between "
                f"{point_name(index - step)} and {point_name(index)}",
            )
        direction, index = step, index + step
        if not 0 <= index < len(rule["ladder"]):
            return "none", f"no knob point puts full in {rule['band']}: the band lies beyond the ladder"
    return "train", index


# --- The report ----------------------------------------------------------------------------------------
def report(rule=CALIBRATION, write=True):
    """RESULTS.md from the records (printed; written unless write=False) -> the walk's next step."""
    lines = [
        "# The pnp suite's calibration",
        "",
        f"Rule (`tools/pnp_calibration.py`, `CALIBRATION`): `{rule['variant']}` at training seed "
        f"{rule['train_seed']} only, {rule['demos']} demos, {rule['steps']} steps; {rule['episodes']} episodes "
        f"per cell on calibration seed {rule['seed']} (evaluation never uses it); target band "
        f"{rule['band'][0]:.0%}-{rule['band'][1]:.0%} for the mean over {len(rule['cells'])} cells; at most "
        f"{rule['max_grasp_failure_share']:.0%} of the failures missed_grasp or dropped.",
        "",
        "| point | knobs | " + " | ".join(rule["cells"]) + " | mean | grasp failures | verdict |",
        "|---|---|" + "---|" * (len(rule["cells"]) + 3),
    ]
    summaries = {}
    for index, point in enumerate(rule["ladder"]):
        records = [load_record(index, rule["variant"], rule["train_seed"], c) for c in rule["cells"]]
        if not all(records):
            continue
        summaries[index] = s = point_summary(records, rule)
        knobs = ", ".join(f"{k} {v}" for k, v in point.items())
        rates = " | ".join(f"{100 * r['success_rate']:.0f}" for r in records)
        lines.append(
            f"| {point_name(index)} | {knobs} | {rates} | {100 * s['mean']:.1f} | "
            f"{100 * s['grasp_share']:.0f}% | {s['where']} the band |"
        )
    verdict, value = next_step(summaries, rule)
    lines += [
        "",
        {
            "chosen": f"Chosen: {point_name(value)} ({rule['ladder'][value] if verdict == 'chosen' else ''}).",
            "train": f"Not finished: {point_name(value)} is the next point to train.",
            "none": f"No point fits: {value}.",
        }[verdict],
    ]
    if verdict == "chosen":
        base = rule["baseline"]
        record = load_record(value, base["variant"], rule["train_seed"], base["cell"])
        lines.append(
            "Baseline check: "
            + (
                "not run yet."
                if record is None
                else f"{base['variant']} {100 * record['success_rate']:.0f}% in {base['cell']} "
                f"({'above' if record['success_rate'] > base['above'] else 'NOT above'} {base['above']:.0%})."
            )
        )
    if write:
        os.makedirs(OUT, exist_ok=True)
        with open(f"{OUT}/RESULTS.md", "w") as f:
            f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return verdict, value


def run(rule=CALIBRATION, dry_run=False):
    """Walk the ladder until the rule chooses a point or finds none, then run the baseline check."""
    while True:
        verdict, index = report(rule, write=not dry_run)
        if verdict == "none":
            return 1
        if verdict == "chosen":
            base = rule["baseline"]
            todo = jobs(rule, index, base["variant"], [base["cell"]])
        else:
            todo = jobs(rule, index, rule["variant"], rule["cells"])
        if dry_run:
            print("\n".join(" ".join(command[1:]) for _, command in todo))
            return 0
        for output, command in todo:
            run_job(output, command, rule["ladder"][index], index)
        if verdict == "chosen":
            report(rule)
            return 0


def cost(episodes=20, max_steps=80, policy_ms=6.0, chunk=8):
    """The world's cost of a policy's closed loop, measured: the expert acting, both views rendered once per
    8-step chunk (a policy reads them once per chunk). Then one checkpoint's evaluation over the proposed cells
    (tasks/pnp.py's docstring): 50 episodes a cell, half of them successes (~36 steps), half timeouts (max_steps),
    each chunk costing policy_ms more."""
    common, world, steps = importlib.import_module("tasks.common"), world_lib.World(), 0
    start = time.perf_counter()
    for i in range(episodes):
        obs = world.reset(world_lib.sample_scene("id", world_lib.episode_rng(0, i), task="pnp"))
        scripted = common.expert(world)
        for t in range(max_steps):
            if t % chunk == 0:
                obs["third"], obs["wrist"]  # rendered on first read
            obs = world.step(scripted.act(obs))
            steps += 1
            if common.episode_status(world)[0]:
                break
    seconds = time.perf_counter() - start
    step_s, success_steps = seconds / steps, steps / episodes
    episode_s = lambda n: n * step_s + np.ceil(n / chunk) * policy_ms / 1e3
    mean_s = (episode_s(success_steps) + episode_s(max_steps)) / 2
    cells = len(pnp.EVAL_SPLITS)
    print(
        f"world with chunked rendering: {1 / step_s:.1f} control steps/s, {success_steps:.0f} steps an expert "
        f"episode, {seconds / episodes:.2f} s an episode (with its reset)"
    )
    print(
        f"a policy episode: ~{episode_s(success_steps):.2f} s (success), ~{episode_s(max_steps):.2f} s (timeout at "
        f"{max_steps} steps); {cells} cells x 50 episodes at 50% success: ~{cells * 50 * mean_s / 60:.1f} min of "
        f"one core a checkpoint; 35 checkpoints: ~{35 * cells * 50 * mean_s / 3600:.1f} h"
    )
    return 0


def expert(episodes):
    """The expert (tasks/common.run_expert, no rendering) on every task variant x split, `episodes` each, at the
    default DIFFICULTY, evaluation seed 0 -> results/pnp/EXPERT.md and expert.json (per-episode reasons)."""
    common, world = importlib.import_module("tasks.common"), world_lib.World()
    splits, rows, cells = ("id", "ood_object", "ood_position"), [], {}
    for split in splits:
        for variant in pnp.VARIANTS:
            reasons, steps, misses = [], 0, []
            for i in range(episodes):
                scene = dict(
                    pnp.sample_variant(variant, split, world_lib.episode_rng(0, i), dict(pnp.DIFFICULTY)),
                    split=split,
                )
                result = common.run_expert(world, scene, 120, keep_data=False)
                reasons.append(result["reason"])
                steps += result["steps"]
                if (
                    i < episodes // 4
                ):  # a quarter of the scenes again with a missed first grasp (the demos' retries)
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
        f"`python tools/pnp_calibration.py expert --episodes {episodes}`: the "
        f"scripted expert (tasks/pnp.py) at the default DIFFICULTY, episodes 0-{episodes - 1} of seed 0 per cell; "
        "the miss column replays the first quarter with a missed first grasp and its retry.",
        "",
        "| variant | split | success | with a miss | steps / episode |",
        "|---|---|---|---|---|",
        *rows,
        "",
        f"All cells: {total}/{episodes * len(cells)}.",
    ]
    os.makedirs("results/pnp", exist_ok=True)
    with open("results/pnp/EXPERT.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with open("results/pnp/expert.json", "w") as f:
        json.dump(dict(episodes=episodes, seed=0, knobs=pnp.DIFFICULTY, cells=cells), f, indent=1)
    return 0


@dataclasses.dataclass
class Config:
    command: str = (
        "run"  # run: walk the ladder (resumable) | plan: print the next commands | report | cost | expert
    )
    episodes: int = 40  # `expert`: episodes per variant x split
    POSITIONAL = ("command",)

    def __post_init__(self):
        world_lib.check(
            self,
            command=world_lib.one_of(("run", "plan", "report", "cost", "expert")),
            episodes=world_lib.at_least(1),
        )


def main(cfg):
    if cfg.command == "cost":
        return cost()
    if cfg.command == "expert":
        return expert(cfg.episodes)
    if cfg.command == "report":
        report()
        return 0
    return run(dry_run=cfg.command == "plan")


if __name__ == "__main__":
    sys.exit(world_lib.run(main, lambda argv: world_lib.parse_flags(argv, Config)))
