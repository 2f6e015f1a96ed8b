"""tools/sort_study.py: the waste-sorting study behind `make sort` (the paper's categorisation task, Sec. 4.4 and
its appendix table "Categorization results").

Both arms, `full` (VP-VLA) and `no_prompt` (the QwenOFT-style baseline), are trained on the same sorting demos
(tasks/sort.py: 12 training objects, 4 per bin) with one budget, fixed below in SORT_RULE before any run: the same
demos, steps, learning rates and training seed. Each is then evaluated on the same seeded scenes of id (a training
object is the target), ood_object (a novel one: the red shoe, the scrambled cube, ...) and ood_position, and the two
are compared episode by episode (McNemar's exact test, experiments.paired_test). The report keeps the paper's
per-object table beside ours.

    python tools/sort_study.py --workers 2      # run (or resume) the study, then write the report
    python tools/sort_study.py --dry-run        # the plan: both trainings and every evaluation, in order
    python tools/sort_study.py --report         # run nothing; the report from the records so far

Records (one JSON per cell, per-episode outcomes and per-object counts) go to results/sort/records/, the report to
results/sort/RESULTS.md, the figure to results/sort/sort.png, a GIF of each arm on a novel object to
results/sort/gifs/; checkpoints stay in runs/sort/ and the demos in data/demos_sort/ (neither committed).
"""
import importlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments  # noqa: E402  (the job runner, the record loader, the paired test, the failure table, the chart)
import provenance as provenance_lib  # noqa: E402  (the records' commits, the study's wall time)

world_lib = experiments.world_lib  # the command line every script shares (parse_flags, run)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tasks/ (no simulator is started)
sort_task = importlib.import_module("tasks.sort")

PY = sys.executable
ARMS, CELLS = ("full", "no_prompt"), ("id", "ood_object", "ood_position")
# The rule of this study, fixed in code before its run; the report prints it and checks each record's checkpoint
# against it. 300 demos are ~25 per training object (the paper recorded 50 per object); 6000 steps of 32 samples,
# 1.5x make fair's 4000, for a task with four times as many objects. Episodes per cell are the paper's trials:
# ~10 per object (120 over 12 training objects, 60 over 6 novel ones; the scenes draw the target at random).
SORT_RULE = dict(budget=dict(demos=0, sort_demos=300, steps=6000, batch=32, key_batch=8, lr_omega=5e-4, lr_psi=1e-3,
                             word_dropout=0.0, miss_fraction=0.1, seed=0),
                 eval_seed=0, episodes=dict(id=120, ood_object=60, ood_position=60))
ROOT, RECORDS, RUNS = "results/sort", "results/sort/records", "runs/sort"
# The paper's appendix table (10k steps, successes out of 10 trials): (VP-VLA, QwenOFT) per object, by our names
# (its Rubik's cube is our puzzle cube), and its totals in % (ID, OOD).
PAPER_OBJECTS = {"bottle": (7, 7), "beige cup": (9, 8), "black shoe": (10, 9), "toy chicken": (8, 7), "blue cup": (8, 8),
                 "red shoe": (9, 7), "banana": (8, 6), "orange": (9, 9), "corn": (10, 9), "potato": (10, 10),
                 "pear": (9, 8), "carrot": (8, 7), "towel": (10, 10), "light bulb": (6, 4), "puzzle cube": (10, 9),
                 "toilet paper": (8, 8), "scrambled cube": (9, 3), "sponge": (8, 5)}
PAPER_TOTALS = {"full": (87.5, 85.0), "no_prompt": (80.0, 63.3)}
LABELS = {"full": "VP-VLA (full)", "no_prompt": "no prompt (baseline)"}


def flags(budget):
    """The budget as 04_train.py flags, every value spelled out so each command shows the whole rule."""
    return [word for key, value in budget.items() for word in (f"--{key.replace('_', '-')}", str(value))]


def plan(rule=SORT_RULE):
    """The jobs, in experiments.run_jobs' format: both trainings first (they share the demos), then each cell."""
    jobs = []
    for arm in ARMS:
        jobs.append(dict(kind="train", result=f"{RUNS}/{arm}/train_done.json",
                         command=[PY, "04_train.py", "--variant", arm, "--out", f"{RUNS}/{arm}", "--resume",
                                  *flags(rule["budget"])]))
    for cell in CELLS:
        for arm in ARMS:
            gif = ["--gif", f"{ROOT}/gifs/{arm}_{cell}.gif", "--gif-episodes", "1"] if cell == "ood_object" else []
            jobs.append(dict(kind="eval", result=f"{RECORDS}/{arm}_{cell}.json", needs=f"{RUNS}/{arm}/train_done.json",
                             key=dict(variant=arm, train_seed=rule["budget"]["seed"], cell=cell),
                             command=[PY, "05_rollout.py", "--policy", f"{RUNS}/{arm}/policy.pt", "--task", "sort",
                                      "--split", cell, "--episodes", str(rule["episodes"][cell]),
                                      "--seed", str(rule["eval_seed"]), *gif]))
    return jobs


# --- The report ----------------------------------------------------------------------------------------
def rule_problems(records, rule=SORT_RULE):
    """Records whose checkpoint was trained, or whose scenes were drawn, otherwise than the rule says."""
    problems = []
    for key, record in sorted(records.items()):
        source = record.get("provenance") or {}
        config = (source.get("checkpoint") or {}).get("train_config") or {}
        changed = [f"{k} {config.get(k)}" for k, v in rule["budget"].items() if config.get(k) != v]
        if source.get("eval_seed") != rule["eval_seed"] or record.get("episodes") != rule["episodes"].get(key[-1]):
            changed.append(f"eval seed {source.get('eval_seed')} / {record.get('episodes')} episodes")
        if changed:
            problems.append(f"{'/'.join(map(str, key))}: {', '.join(changed)}")
    return problems


def rate(record):
    lo, hi = record["ci95"]
    return f"{100 * record['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def tally(record, name):
    counts = (record or {}).get("per_object", {}).get(name)
    return f"{counts['successes']}/{counts['trials']}" if counts else "-"


def report_markdown(records, train_stats=None, wall_minutes=None, allow_mixed=False, rule=SORT_RULE):
    """records: {(arm, training seed, cell): record} -> RESULTS.md."""
    seed = rule["budget"]["seed"]
    get = lambda arm, cell: records.get((arm, seed, cell))
    budget = ", ".join(f"{k} {v}" for k, v in rule["budget"].items())
    lines = ["# make sort: the paper's waste-sorting task, VP-VLA against the baseline", "",
             "The instruction names an object (\"sort the pear\"), never its bin. System 2 knows the object's category "
             "(the stub VLM's table in `01_planner.py`) and names the bin; System 1 sees the words, the images and, for "
             "VP-VLA, the crosshair on the object and the box on its bin. A novel object's distinguishing word is "
             "unknown to System 1 (`<unk>`).", "",
             f"The rule, fixed in `tools/sort_study.py` (`SORT_RULE`) before the run: both arms get the same budget "
             f"({budget}) and meet the same seeded scenes (evaluation seed {rule['eval_seed']}): "
             + ", ".join(f"{n} episodes on {cell}" for cell, n in rule["episodes"].items()) + ".", ""]
    lines += provenance_lib.header(list(records.values()), "tools/sort_study.py", allow_mixed)
    problems = rule_problems(records, rule)
    lines += ["", "Every record was made under this rule (checked from each record's checkpoint and scenes)."
              if not problems else "**Records that break the rule:** " + "; ".join(problems)]
    lines += ["", f"{len(records)} of {len(ARMS) * len(CELLS)} cells measured"
              + (f"; wall time {wall_minutes:.0f} min." if wall_minutes else "."), "",
              "## Success rate (95% Wilson interval), beside the paper's real-robot numbers", "",
              "| method | " + " | ".join(CELLS) + " | paper: ID / OOD |", "|---|" + "---|" * (len(CELLS) + 1)]
    for arm in ARMS:
        cells = [rate(get(arm, c)) if get(arm, c) else "-" for c in CELLS]
        lines.append(f"| {LABELS[arm]} | " + " | ".join(cells) + " | {} / {} |".format(*PAPER_TOTALS[arm]))
    lines += ["", "## Paired on the same scenes (McNemar's exact test)", "",
              "Episodes only VP-VLA solved / episodes only the baseline solved, and the two-sided exact p; "
              "** marks p < 0.05.", "", "| cell | only full / only no_prompt, p |", "|---|---|"]
    lines += [f"| {c} | {experiments.paired_text(get('full', c), get('no_prompt', c))} |" for c in CELLS]
    lines += ["", "## Per object: successes / trials (the paper's: out of 10)", "",
              "Training objects from the id cell, novel ones from ood_object; the scenes draw each target at random, "
              "so trials differ between objects.", "",
              "| bin | object | | VP-VLA (full) | baseline | paper VP-VLA | paper QwenOFT |",
              "|---|---|---|---|---|---|---|"]
    for category, color in sort_task.BIN_COLORS.items():
        for kind, names in (("ID", sort_task.TRAIN_OBJECTS[category]), ("novel", sort_task.NOVEL_OBJECTS[category])):
            cell = "id" if kind == "ID" else "ood_object"
            for name in names:
                ours, paper = [tally(get(arm, cell), name) for arm in ARMS], PAPER_OBJECTS[name]
                lines.append(f"| {color} ({category}) | {name} | {kind} | " + " | ".join([*ours, *map(str, paper)]) + " |")
    lines += ["", "## Why they fail (every failed episode has a reason)", "",
              "wrong_container: the right object in another bin; wrong_object: another object lifted; missed_grasp: "
              "the gripper closed on nothing; dropped: lifted, then lost; timeout: none of these.", ""]
    lines += experiments.failure_table([(LABELS[a], {c: get(a, c) for c in CELLS if get(a, c)}) for a in ARMS],
                                       list(CELLS))
    if records:
        lines += ["", "![make sort](sort.png)"]
    gifs = [(a, f"gifs/{a}_ood_object.gif") for a in ARMS if os.path.exists(f"{ROOT}/gifs/{a}_ood_object.gif")]
    if gifs:
        lines += ["", "The first ood_object episode (a novel object), each arm:", ""]
        lines += [f"{LABELS[a]}: ![{a} on a novel object]({path})" for a, path in gifs]
    stats = train_stats or {}
    if stats or records:
        lines += ["", "| method | training minutes | training samples per s | policy ms per chunk | "
                  "control steps per s |", "|---|---|---|---|---|"]
        for arm in ARMS:
            r, s = get(arm, "id") or {}, stats.get(arm, {})
            lines.append(f"| {LABELS[arm]} | {s.get('train_minutes', '-')} | {s.get('samples_per_s', '-')} | "
                         f"{r.get('policy_ms_per_chunk', '-')} | {r.get('control_steps_per_s', '-')} |")
    return "\n".join(lines) + "\n"


@dataclass
class Config:
    dry_run: bool = False  # list the commands, run nothing
    report: bool = False  # run nothing; write RESULTS.md from the records so far
    workers: int = 2  # jobs at a time, one thread each if > 1
    mix_commits: bool = False  # put records of commits whose code differs in one table (marked) instead of refusing

    def __post_init__(self):
        world_lib.check(self, workers=world_lib.at_least(1))


def parse_config(argv):
    return world_lib.parse_flags(argv, Config)


def main(args):
    start = time.time()
    try:
        if not args.report:  # a dry run lists the plan; a report only reads the records
            experiments.run_jobs(plan(), args.dry_run, args.workers, f"{RUNS}/logs")
    except KeyboardInterrupt:  # trainings checkpoint on Ctrl-C; finished cells are kept
        print("\ninterrupted: `make sort` again resumes, skipping finished jobs", file=sys.stderr)
        return 130
    except subprocess.CalledProcessError as error:
        print(f"error: a job failed (exit {error.returncode}): {' '.join(error.cmd[1:])}; its log is in {RUNS}/logs/",
              file=sys.stderr)
        return 1
    if args.dry_run:
        return 0
    records = experiments.load_records(RECORDS)
    train_stats = {}
    for arm in ARMS:
        if os.path.exists(f"{RUNS}/{arm}/train_stats.json"):
            with open(f"{RUNS}/{arm}/train_stats.json") as f:
                train_stats[arm] = json.load(f)
    os.makedirs(ROOT, exist_ok=True)
    wall = provenance_lib.run_minutes(0.0 if args.report else (time.time() - start) / 60, f"{ROOT}/run.json")
    try:
        text = report_markdown(records, train_stats, wall, args.mix_commits)
    except provenance_lib.MixedCommits as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    with open(os.path.join(ROOT, "RESULTS.md"), "w") as f:
        f.write(text)
    if records:
        experiments.write_chart(records, list(CELLS), os.path.join(ROOT, "sort.png"))
    print(f"wrote {ROOT}/RESULTS.md ({(time.time() - start) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(world_lib.run(main, parse_config))
