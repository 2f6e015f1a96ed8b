"""tools/sort_study.py: the waste-sorting study behind `make sort` (the paper's categorisation task, Sec. 4.4
and its appendix table "Categorization results").

Both arms, `full` (VP-VLA) and `no_prompt` (the QwenOFT-style baseline), are trained on the same sorting
demos (tasks/sort.py: 12 training objects, 4 per bin) with one budget, fixed below in SORT_RULE before any
run: the same demos, steps and learning rates, and the same three training seeds. Each checkpoint is then
evaluated on the same seeded scenes of id (a training object is the target), ood_object (a novel one: the red
shoe, the scrambled cube, ...) and ood_position, and the arms are compared on the same scenes over training
seeds (stats.compare: a difference counts when its 95% interval over seeds and scenes excludes 0). The report
keeps the paper's per-object table beside ours, counted over the three seeds.

    python tools/sort_study.py --workers 2      # run (or resume) the study, then write the report
    python tools/sort_study.py --dry-run        # the plan: both trainings and every evaluation, in order
    python tools/sort_study.py --report         # run nothing; the report from the records so far

Records (one JSON per cell, per-episode outcomes and per-object counts) go to results/sort/records/, the
report to results/sort/RESULTS.md, the figure to results/sort/sort.png, a GIF of each arm on a novel object to
results/sort/gifs/; checkpoints stay in runs/sort/ and the demos in data/demos_sort/ (neither committed).
"""

import importlib
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments  # noqa: E402  (the chart names the variants as make paper's does)
import provenance as provenance_lib  # noqa: E402  (the records' commits, the rule check)
import report as report_lib  # noqa: E402  (the tables, the chart)
import runner  # noqa: E402  (the plan, the job runner, the record loader)
import stats  # noqa: E402  (the seed-level verdict)

from support import cli  # noqa: E402  (the command line every script shares)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tasks/ (no simulator)
sort_task = importlib.import_module("tasks.sort")

Config = runner.StudyConfig  # the flags every declared study shares: tools/runner.py's StudyConfig


def parse_config(argv):
    return runner.parse_study_config(argv, about=__doc__)  # --help opens with this file's docstring


ARMS, CELLS = ("full", "no_prompt"), ("id", "ood_object", "ood_position")
# The rule of this study, fixed in code before its run; the report prints it and checks each record's
# checkpoint against it. 300 demos are ~25 per training object (the paper recorded 50 per object); 6000 steps
# of 32 samples, 1.5x make paper's 4000, for a task with four times as many objects. Three training seeds per
# arm, because one seed can move a variant by tens of points at small demo counts. 60 episodes per cell and
# seed: over the three seeds ~15 trials per training object and ~30 per novel one (the paper's table has 10;
# the scenes draw the target at random).
SORT_RULE = dict(
    budget=dict(
        demos=0,
        sort_demos=300,
        steps=6000,
        batch=32,
        key_batch=8,
        lr_omega=5e-4,
        lr_psi=1e-3,
        word_dropout=0.0,
        miss_fraction=0.1,
    ),
    training_seeds=(0, 1, 2),
    eval_seed=0,
    episodes=dict(id=60, ood_object=60, ood_position=60),
    alpha=0.05,
    claim="an arm is called better on a cell only when every training seed shows it in the same "
    "direction and the exact McNemar test stratified by seed (pooled discordant episodes) "
    "gives p < 0.05",
)
PAPER_TOTALS = {"full": (87.5, 85.0), "no_prompt": (80.0, 63.3)}  # the paper's real-robot totals, ID / OOD
# Seed by seed, both trainings (they share the demos), then each cell of both arms; a GIF of each arm on a
# novel object at the first seed.
SORT = runner.Study(
    "sort",
    arms={arm: (arm, "") for arm in ARMS},
    cells={cell: ["--task", "sort", "--split", cell] for cell in CELLS},
    rule=SORT_RULE,
    train=("--resume", "{budget}", "--seed", "{seed}"),
    gif_cells=("ood_object",),
    paper=("paper (real robot): ID / OOD", {arm: "{} / {}".format(*v) for arm, v in PAPER_TOTALS.items()}),
)
ROOT, RECORDS = "results/sort", "results/sort/records"
# The paper's appendix table (10k steps, successes out of 10 trials): (VP-VLA, QwenOFT) per object, by our
# names (its Rubik's cube is our puzzle cube).
PAPER_OBJECTS = {
    "bottle": (7, 7),
    "beige cup": (9, 8),
    "black shoe": (10, 9),
    "toy chicken": (8, 7),
    "blue cup": (8, 8),
    "red shoe": (9, 7),
    "banana": (8, 6),
    "orange": (9, 9),
    "corn": (10, 9),
    "potato": (10, 10),
    "pear": (9, 8),
    "carrot": (8, 7),
    "towel": (10, 10),
    "light bulb": (6, 4),
    "puzzle cube": (10, 9),
    "toilet paper": (8, 8),
    "scrambled cube": (9, 3),
    "sponge": (8, 5),
}
LABELS = {"full": "VP-VLA (full)", "no_prompt": "no prompt (baseline)"}


# --- The report ----------------------------------------------------------------------------------------
def tally(records, arm, cell, name):
    """'7/15': one object's successes and trials as the target in one arm's cell, summed over seeds."""
    found = [
        r["per_object"][name]
        for (a, _, c), r in records.items()
        if (a, c) == (arm, cell) and name in r.get("per_object", {})
    ]
    return f"{sum(t['successes'] for t in found)}/{sum(t['trials'] for t in found)}" if found else "-"


def report_markdown(records, train_stats=None, wall_minutes=None, allow_mixed=False, rule=SORT_RULE):
    """records: {(arm, training seed, cell): record} -> RESULTS.md."""
    seeds = sorted({k[1] for k in records})
    scenes = ", ".join(f"{n} episodes on {cell}" for cell, n in rule["episodes"].items())
    lines = [
        "# make sort: the paper's waste-sorting task, VP-VLA against the baseline",
        "",
        'The instruction names an object ("sort the pear"), never its bin. System 2 knows the '
        "object's category (the stub VLM's table in `01_planner.py`) and names the bin; System 1 sees "
        "the words, the images and, for VP-VLA, the crosshair on the object and the box on its bin. A "
        "novel object's distinguishing word is unknown to System 1 (`<unk>`).",
        "",
        f"The rule, fixed in `tools/sort_study.py` (`SORT_RULE`) before the run: both arms get the same "
        f"budget ({report_lib.budget_text(rule['budget'])}), training seeds "
        f"{', '.join(map(str, rule['training_seeds']))}, and meet the same seeded scenes (evaluation "
        f"seed {rule['eval_seed']}): {scenes} per checkpoint.",
        "",
    ]
    planned = len(ARMS) * len(CELLS) * len(rule["training_seeds"])
    problems = provenance_lib.rule_problems(records, rule)
    lines += report_lib.opening(
        records,
        "tools/sort_study.py",
        allow_mixed,
        planned,
        wall_minutes,
        provenance_lib.same_episodes(ROOT),
        problems,
        "checkpoint and scenes",
    )
    lines += [
        "",
        "## Success rate in %: the mean over training seeds (each seed's), beside the paper's "
        "real-robot numbers",
        "",
        *report_lib.head("method", *CELLS, "paper: ID / OOD"),
    ]
    for arm in ARMS:
        paper = "{} / {}".format(*PAPER_TOTALS[arm])
        lines.append(report_lib.rates_row(records, arm, LABELS[arm], CELLS, seeds, paper))
    lines += [
        "",
        "## Paired on the same scenes, over training seeds",
        "",
        stats.reanalysis(rule),
        "",
        "Per seed: full's success minus the baseline's, in points. P(full > other): the chance that a "
        "random training seed of full scores above one of the baseline (rliable's probability of "
        "improvement).",
        "",
        *report_lib.head("cell", *stats.VERDICT_COLUMNS),
    ]
    for c in CELLS:
        result = stats.compare(records, "full", "no_prompt", [c], seeds)
        lines.append(report_lib.row(c, *stats.verdict_cells(result, {"no_prompt": "baseline"})))
    lines += [
        "",
        "## Per object: successes / trials over all seeds (the paper's: out of 10)",
        "",
        "Training objects from the id cell, novel ones from ood_object; the scenes draw each target at "
        "random, so trials differ between objects.",
        "",
        *report_lib.head("bin", "object", "", "VP-VLA (full)", "baseline", "paper VP-VLA", "paper QwenOFT"),
    ]
    for category, color in sort_task.BIN_COLORS.items():
        for kind, cell, names in (
            ("ID", "id", sort_task.TRAIN_OBJECTS[category]),
            ("novel", "ood_object", sort_task.NOVEL_OBJECTS[category]),
        ):
            for name in names:
                ours = [tally(records, arm, cell, name) for arm in ARMS]
                lines.append(report_lib.row(f"{color} ({category})", name, kind, *ours, *PAPER_OBJECTS[name]))
    lines += [
        "",
        "## Why they fail (failed episodes summed over seeds, by reason)",
        "",
        "wrong_container: the right object in another bin; wrong_object: another object lifted; "
        "missed_grasp: the gripper closed on nothing; dropped: lifted, then lost; timeout: none of "
        "these.",
        "",
        *report_lib.failures_over_seeds(records, ARMS, CELLS, LABELS),
    ]
    if records:
        lines += ["", "![make sort: bars the mean over training seeds, dots each seed](sort.png)"]
    intro = (
        f"The first ood_object episode (a novel object), each arm's seed-{rule['training_seeds'][0]} "
        "checkpoint:"
    )
    lines += report_lib.gif_lines(ROOT, ARMS, LABELS, "ood_object", intro, "{arm} on a novel object")
    lines += report_lib.checkpoint_costs(records, train_stats, ARMS, LABELS, rule["training_seeds"], "id")
    return "\n".join(lines) + "\n"


def write_figure(records, path=f"{ROOT}/sort.png"):
    """Grouped bars: one group per cell, one bar per arm (the mean over seeds), each seed a dot."""
    report_lib.write_chart(records, list(CELLS), path, ARMS, experiments.LABELS)


def main(args):
    return runner.study_main(SORT, args, report_markdown, write_figure, "make sort")


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
