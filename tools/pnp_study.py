"""tools/pnp_study.py: make paper on the cluttered pick-and-place suite (tasks/pnp.py), the testbed for the
paper's Table 3 (its RoboCasa ablations) and its per-task appendix table.

make paper's nine cells (tools/experiments.py) stay as they are: the easy table, where every prompt variant
scores above 90% and the ablations cannot differ. This study runs the same seven variants on the suite whose
difficulty tools/pnp_calibration.py set with `full` alone, on scene seeds no evaluation uses, before any other
variant ran on it. It refuses to run until tasks/clutter.py holds the point that calibration chose.

    python tools/pnp_study.py --workers 2      # run (or resume) the study, then write the report
    python tools/pnp_study.py --dry-run        # the plan: every training and evaluation, in order
    python tools/pnp_study.py --report         # run nothing; the report from the records so far

Records (one JSON per cell, per-episode outcomes) go to results/pnp_paper/records/, the report to
results/pnp_paper/RESULTS.md, the figure to results/pnp_paper/pnp.png, two GIFs of the same scene to
results/pnp_paper/gifs/; checkpoints stay in runs/pnp_paper/ and the demos in data/demos_pnp/ (neither
committed).
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments  # noqa: E402  (make paper's variants, labels and the paper's Table 3 averages)
import pnp_calibration  # noqa: E402  (the point the calibration chose)
import provenance as provenance_lib  # noqa: E402  (the records' commits, the rule check)
import report as report_lib  # noqa: E402  (the tables, the chart)
import runner  # noqa: E402  (the plan, the job runner, the record loader)
import stats  # noqa: E402  (the seed-level verdict)

from support import cli  # noqa: E402  (the command line every script shares)

Config = runner.StudyConfig  # the flags every declared study shares: tools/runner.py's StudyConfig


def parse_config(argv):
    return runner.parse_study_config(argv, about=__doc__)  # --help opens with this file's docstring


clutter, pnp = pnp_calibration.clutter, pnp_calibration.pnp
VARIANTS, LABELS = experiments.PAPER_VARIANTS, experiments.LABELS
CELLS = pnp.EVAL_SPLITS  # six "from A to B" task variants (id), then ood_object and ood_position

# The rule of this study, fixed in code before its run; the report prints it and checks each record against
# it. The budget is the calibration's (make paper's 4000 steps, the chosen point's demos); five training
# seeds, because at 45-75% one seed moves a variant by ten points or more. 50 episodes per cell, as the
# paper's 50 trials per task. Estimated wall time, two one-thread jobs at a time on a 2-core AMD EPYC (AVX2),
# from the calibration's K8 (full 34 min, no_prompt 16 min of training beside other jobs; ~1.8 s an episode):
# 30 prompted trainings of ~25 min and 5 of no_prompt of ~13 min (~6.8 h), 35 x 8 x 50 episodes (~3.5 h);
# about 10 h in all, run in parts (each part keeps its finished seeds).
PNP_RULE = dict(
    budget=dict(
        demos="pnp=75",
        steps=4000,
        batch=32,
        key_batch=8,
        lr_omega=5e-4,
        lr_psi=1e-3,
        word_dropout=0.0,
        miss_fraction=0.1,
    ),
    training_seeds=(0, 1, 2, 3, 4),
    eval_seed=0,
    episodes=50,
    claim="each variant against full over all eight cells (tools/stats.py's compare): a difference counts "
    "when its 95% interval excludes 0, the interval over training seeds and scenes (a two-level bootstrap: "
    "the seeds, then the paired scenes within each seed)",
    estimate_hours=10.0,
)
# The two GIFs: full and w/o grounding on the first ood_position episode (novel positions: the suite's
# hardest cell for full in calibration), both at the first training seed.
GIF_ARMS, GIF_CELL = ("full", "no_grounding"), "ood_position"
PNP = runner.Study(
    "pnp_paper",
    arms={v: (v, "") for v in VARIANTS},
    cells={cell: ["--task", "pnp", "--split", cell] for cell in CELLS},
    rule=PNP_RULE,
    train=("--resume", "{budget}", "--seed", "{seed}"),
    gif_cells=(GIF_CELL,),
    gif_arms=GIF_ARMS,
)
ROOT = "results/pnp_paper"

# The paper's ablation (Table 3 and its per-task appendix table), in the order of TABLE3_VARIANTS. Our task
# variants by the source they pick from, as Table 3 groups RoboCasa's; three of ours have a task of the same
# name in the appendix table, the other three stand beside their group's average.
TABLE3_VARIANTS = ("no_grounding", "all_frame_grounding", "point", "direct_overlay", "full")
PAPER_GROUPS = {
    "cutting board": (54.4, 53.6, 48.8, 54.0, 60.8),
    "placemat": (46.0, 45.0, 46.0, 46.5, 54.5),
    "tray": (43.2, 46.0, 49.6, 50.0, 46.0),
    "plate": (54.0, 58.0, 56.5, 56.5, 53.5),
    "place and close": (49.7, 46.3, 38.7, 47.7, 54.3),
}
PAPER_AVERAGE = tuple(experiments.PAPER_ABLATION[v] for v in TABLE3_VARIANTS)
PAPER_TASKS = {  # our task variant -> (the appendix row it stands beside, its numbers)
    "plate_to_bowl": ("PnP Novel From Plate To Bowl", (58.0, 70.0, 60.0, 54.0, 52.0)),
    "placemat_to_basket": ("PnP Novel From Placemat To Basket", (56.0, 36.0, 44.0, 48.0, 48.0)),
    "cutting_board_to_pan": ("PnP Novel From Cuttingboard To Pan", (64.0, 62.0, 52.0, 60.0, 74.0)),
    "tray_to_bowl": ("From Tray To * (Avg)", PAPER_GROUPS["tray"]),
    "plate_to_basket": ("From Plate To * (Avg)", PAPER_GROUPS["plate"]),
    "cutting_board_to_tray": ("From Cuttingboard To * (Avg)", PAPER_GROUPS["cutting board"]),
}
GROUPS = {  # Table 3's groups by source, with our task variants in each
    "cutting board": ("cutting_board_to_pan", "cutting_board_to_tray"),
    "placemat": ("placemat_to_basket",),
    "tray": ("tray_to_bowl",),
    "plate": ("plate_to_bowl", "plate_to_basket"),
}


def check_frozen(rule=PNP_RULE, calibration=pnp_calibration.CALIBRATION):
    """The suite must be the one calibration chose: tasks/clutter.py's DIFFICULTY holds the chosen knob
    point, and the budget its demos and steps. A UserError says what is missing, before anything runs."""
    verdict, index = pnp_calibration.choice(calibration)
    if verdict != "chosen":
        raise cli.UserError(
            f"the pnp suite is not calibrated yet (the calibration's next step: {verdict} K{index}); run "
            "python tools/pnp_calibration.py run first"
        )
    point = {**clutter.DIFFICULTY, **calibration["ladder"][index]}
    wanted = (point, calibration["demos"][index], calibration["steps"])
    found = (clutter.DIFFICULTY, provenance_lib.demo_mix(rule["budget"]).get("pnp"), rule["budget"]["steps"])
    if found != wanted:
        raise cli.UserError(
            f"the calibration chose K{index} ({calibration['ladder'][index]}, {wanted[1]} demos, {wanted[2]} "
            f"steps), but tasks/clutter.py's DIFFICULTY and PNP_RULE hold {found}: freeze that point first"
        )
    return index


# --- The report ----------------------------------------------------------------------------------------
def seed_means(records, variant, cells, seeds):
    """One success rate (%) per training seed that has every cell, over the episodes of `cells`."""
    kept = [s for s in seeds if all((variant, s, c) in records for c in cells)]
    return [report_lib.success(records, variant, cells, [s]) for s in kept]


def mean_text(records, variant, cells, seeds):
    values = seed_means(records, variant, cells, seeds)
    return f"{stats.mean_sd(values)[0]:.1f}" if values else "-"


CLOSES = ("on the target", "on another object", "between objects", "never closed")


def failed_closes(records, variant):
    """(metres from the target's centre, metres from the nearest other object's) where the hand first
    closed, for each of a variant's failed episodes (05_rollout's facts; None, None: it never closed)."""
    for (v, _, _), record in records.items():
        for outcome, facts in zip(record["outcomes"], record.get("episode_facts", ())):
            if v == variant and not outcome:
                yield facts.get("close_to_target_m"), facts.get("close_to_nearest_other_m")


def first_closes(records, variant):
    """{CLOSES: count} over a variant's failed episodes: where its hand first closed."""
    counts, tolerance = dict.fromkeys(CLOSES, 0), pnp.GRASP_TOLERANCE_M
    for target, other in failed_closes(records, variant):
        where = (
            "never closed"
            if target is None
            else "on the target"
            if target <= tolerance
            else "on another object"
            if other is not None and other <= tolerance
            else "between objects"
        )
        counts[where] += 1
    return counts


def close_distances(records, variant):
    """The median distance, in cm, from where the hand first closed to the target's centre and to the
    nearest other object's, over a variant's failed episodes that closed: a near miss of the right target
    is close to the one and far from the other, a wrong aim the reverse -> (target, other) or None."""
    closed = [(t, o) for t, o in failed_closes(records, variant) if t is not None]
    if not closed:
        return None
    others = [100 * o for _, o in closed if o is not None]
    return float(np.median([100 * t for t, _ in closed])), (float(np.median(others)) if others else None)


def calibration_sentence(index, calibration=pnp_calibration.CALIBRATION):
    """What the calibration measured at the frozen point: full's mean and the words-only baseline's check."""
    records = pnp_calibration.records_of(index, calibration)
    full = [records.get((calibration["variant"], calibration["train_seed"], c)) for c in calibration["cells"]]
    if None in full:
        return ""
    mean = pnp_calibration.point_summary(full, calibration)["mean"]
    base = calibration["baseline"]
    text = f"There, full scored {100 * mean:.1f}% on the calibration scenes"
    check = records.get((base["variant"], calibration["train_seed"], base["cell"]))
    if check is None:
        return text + "."
    rate = f"{100 * check['success_rate']:.0f}% in {base['cell']}"
    if check["success_rate"] > base["above"]:
        return text + f", and the words-only baseline ({base['variant']}) {rate}."
    return text + (
        f", and the words-only baseline ({base['variant']}) {rate}, not above the "
        f"{100 * base['above']:.0f}% the rule asks for: no other point of the ladder put full in the band."
    )


def report_markdown(records, train_stats=None, wall_minutes=None, allow_mixed=False, rule=PNP_RULE):
    """records: {(variant, training seed, cell): record} -> RESULTS.md."""
    seeds = sorted({k[1] for k in records})
    variants = [v for v in VARIANTS if any(k[0] == v for k in records)]
    index = pnp_calibration.choice()[1]
    knobs = ", ".join(f"{k} {v}" for k, v in clutter.DIFFICULTY.items())
    low, high = clutter.DIFFICULTY["objects"]
    lines = [
        "# make paper on the pnp suite: the paper's Table 3 ablations, five training seeds",
        "",
        f"Each scene holds {low}-{high} objects among look-alikes (the target's colour or its shape) on "
        "several containers; the instruction names the object by colour and shape, its source and its "
        'destination (tasks/pnp.py). The six task variants are RoboCasa-style "from A to B" pick-and-'
        "place tasks on training objects; ood_object asks for shapes no demo showed, ood_position puts "
        "the containers where no demo had them.",
        "",
        f"The suite's difficulty: calibration point K{index} ({knobs}), chosen by the rule in "
        "`tools/pnp_calibration.py` with `full` alone at training seed 0 on calibration scenes "
        "(results/pnp_calibration/RESULTS.md), before any other variant ran on it. "
        + calibration_sentence(index),
        "",
        f"The rule, fixed in `tools/pnp_study.py` (`PNP_RULE`) before the run: every variant gets the "
        f"same budget ({report_lib.budget_text(rule['budget'])}), training seeds "
        f"{', '.join(map(str, rule['training_seeds']))}, and the same {rule['episodes']} seeded scenes per "
        f"cell (evaluation seed {rule['eval_seed']}); estimated wall time {rule['estimate_hours']} h.",
        "",
    ]
    planned = len(VARIANTS) * len(CELLS) * len(rule["training_seeds"])
    lines += report_lib.opening(
        records,
        "tools/pnp_study.py",
        allow_mixed,
        planned,
        wall_minutes,
        provenance_lib.same_episodes(ROOT),
        provenance_lib.rule_problems(records, rule),
        "checkpoint and scenes",
    )
    lines += [
        "",
        "## Success rate per cell, in %: the mean over training seeds (each seed's)",
        "",
        *report_lib.head("variant", *CELLS, "suite mean"),
    ]
    for v in variants:
        suite_mean = mean_text(records, v, list(CELLS), seeds)
        lines.append(report_lib.rates_row(records, v, LABELS[v], CELLS, seeds, suite_mean))
    if records:
        lines += ["", "![pnp suite: every cell, bars the mean over seeds, dots each seed](pnp.png)"]
    ablations = [v for v in TABLE3_VARIANTS if v in variants]
    if ablations:
        lines += [
            "",
            "## Beside the paper's Table 3 (RoboCasa, GR1 tabletop; ours: the mean over seeds)",
            "",
            "Our task variants are grouped by the source they pick from, as Table 3 groups RoboCasa's; "
            "RoboCasa's tasks all use novel objects, which our ood_object cell asks for. The suite has no "
            "place-and-close task.",
            "",
            *report_lib.head("", *(f"{LABELS[v]}: ours / paper" for v in ablations)),
        ]
        at = {v: TABLE3_VARIANTS.index(v) for v in ablations}
        for group, cells in GROUPS.items():
            ours = [mean_text(records, v, list(cells), seeds) for v in ablations]
            theirs = PAPER_GROUPS[group]
            lines.append(
                report_lib.row(f"from {group}", *(f"{o} / {theirs[at[v]]}" for o, v in zip(ours, ablations)))
            )
        for cell in ("ood_object", "ood_position"):
            lines.append(
                report_lib.row(cell, *(f"{mean_text(records, v, [cell], seeds)} / -" for v in ablations))
            )
        lines.append(
            report_lib.row(
                "suite mean / Table 3 average",
                *(f"{mean_text(records, v, list(CELLS), seeds)} / {PAPER_AVERAGE[at[v]]}" for v in ablations),
            )
        )
        lines += [
            "",
            "## Per task, beside the paper's per-task appendix table",
            "",
            "Three of our task variants share a name with one of RoboCasa's; the other three stand beside "
            "their group's average.",
            "",
            *report_lib.head("task", "paper's row", *(f"{LABELS[v]}: ours / paper" for v in ablations)),
        ]
        for cell, (name, theirs) in PAPER_TASKS.items():
            ours = [mean_text(records, v, [cell], seeds) for v in ablations]
            lines.append(
                report_lib.row(cell, name, *(f"{o} / {theirs[at[v]]}" for o, v in zip(ours, ablations)))
            )
    if "full" in variants:
        lines += [
            "",
            "## Each variant against full, over all eight cells",
            "",
            f"The rule, fixed before the run: {rule['claim']}.",
            "",
            "Per seed: full's success minus the variant's, in points, over all episodes of the suite. "
            "P(full > other): the chance that a random training seed of full scores above one of the "
            "variant (rliable's probability of improvement). Seeds for 80% power: how many training seeds "
            "a study of make paper's structure (50 episodes a cell) needs to resolve a gap of the observed "
            "size, from the simulation in [results/stats/RESULTS.md](../stats/RESULTS.md); this suite has "
            "eight cells, not nine, so read it as a guide.",
            "",
            *report_lib.head(
                "variant", "mean % (sd)", *stats.VERDICT_COLUMNS, "seeds for 80% power at this gap"
            ),
        ]
        for v in variants:
            per_seed = seed_means(records, v, list(CELLS), seeds)
            mean, sd = stats.mean_sd(per_seed) if per_seed else (0.0, 0.0)
            spread = f"{mean:.1f} ({sd:.1f}, {len(per_seed)} seeds)" if per_seed else "-"
            if v == "full":
                lines.append(report_lib.row(LABELS[v], spread, *["-"] * (len(stats.VERDICT_COLUMNS) + 1)))
                continue
            result = stats.compare(records, "full", v, list(CELLS), seeds)
            unresolved = result["verdict"].startswith("not resolved") and result["seeds"]
            needed = (stats.seeds_needed(result["difference"]) or "-") if unresolved else "-"
            names = {v: experiments.SHORT_LABELS[v]}
            lines.append(report_lib.row(LABELS[v], spread, *stats.verdict_cells(result, names), needed))
    lines += [
        "",
        "## Why they fail (failed episodes summed over seeds, by reason)",
        "",
        "missed_target: the hand closed more than 2 cm from the target's centre (tasks/pnp.py: it aimed "
        "elsewhere); missed_grasp: it closed within 2 cm and did not hold; wrong_object: another object "
        "lifted; wrong_container, misplaced: the target let go in another container or beside one; "
        "dropped: lifted, then lost; timeout: none of these.",
        "",
        *report_lib.failures_over_seeds(records, variants, CELLS, LABELS),
    ]
    if any("episode_facts" in r for r in records.values()):
        lines += [
            "",
            "## Where the hand first closed, in failed episodes (summed over seeds and cells)",
            "",
            f"On the target: within {100 * pnp.GRASP_TOLERANCE_M:.0f} cm of its centre (tasks/pnp.py's "
            "grasp tolerance); on another object: within that distance of another object's centre; "
            "between objects: neither. The medians, over the failed episodes whose hand closed, tell a near "
            "miss of the right target (close to it, far from the others) from an aim at the wrong place.",
            "",
            *report_lib.head(
                "variant", *CLOSES, "median cm to the target", "median cm to the nearest other object"
            ),
        ]
        for v in variants:
            counts, medians = first_closes(records, v), close_distances(records, v)
            cm = [("-" if m is None else f"{m:.1f}") for m in (medians or (None, None))]
            lines.append(report_lib.row(LABELS[v], *(counts[k] for k in CLOSES), *cm))
    intro = f"The first {GIF_CELL} episode (the same scene), at training seed {rule['training_seeds'][0]}:"
    lines += report_lib.gif_lines(ROOT, GIF_ARMS, LABELS, GIF_CELL, intro, "{arm} on " + GIF_CELL)
    lines += report_lib.checkpoint_costs(
        records, train_stats, VARIANTS, LABELS, rule["training_seeds"], CELLS[0]
    )
    return "\n".join(lines) + "\n"


def write_figure(records, path=f"{ROOT}/pnp.png"):
    """Grouped bars: one group per cell, one bar per variant (the mean over seeds), each seed a dot."""
    report_lib.write_chart(records, list(CELLS), path, VARIANTS, LABELS)


def main(args):
    if args.recipes:
        raise cli.UserError("--recipes: the pnp study has no recipe grid, its budget is the calibration's")
    if not (args.report or args.dry_run):
        check_frozen()
    return runner.study_main(PNP, args, report_markdown, write_figure, "python tools/pnp_study.py")


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
