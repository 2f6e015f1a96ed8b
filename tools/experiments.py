"""tools/experiments.py: make demo and make paper, declared (DEMO, PAPER: their arms, cells and rule), and
their reports. tools/runner.py runs the numbered scripts as a user would, keeps every result as a JSON file
and skips what is already done (so an interrupted run resumes); the report is written from the JSON files.

    python tools/experiments.py demo            # full + no_prompt, 6 cells, 50 episodes: results/demo/
    python tools/experiments.py paper           # every ablation, 3 training seeds: results/paper/RESULTS.md
    python tools/experiments.py paper --dry-run # list the commands without running them
    python tools/experiments.py paper --report  # run nothing; RESULTS.md from the runs finished so far
"""

import ast
import os
import re
import sys
from dataclasses import dataclass

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import provenance as provenance_lib  # noqa: E402  (which commits a report's records come from)
import report as report_lib  # noqa: E402  (the tables, the chart)
import runner  # noqa: E402  (the plan, the job runner, the record loader)
import stats  # noqa: E402  (the seed-level verdict)

from support import cli  # noqa: E402  (the command line every script shares)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPLITS = ("id", "ood_color", "ood_position")
# Every evaluation cell as 05_rollout.py flags. egg_*: the egg-carton test in small (the grid task,
# tasks/grid.py): "put the red cube in the cell at row 2, column 3"; VP-VLA sees the cell's box, the baseline
# only the words. egg_id asks for cells demos placed into, egg_ood for the held-out checkerboard half.
CELL_FLAGS = {
    "id": ["--split", "id"],
    "ood_color": ["--split", "ood_color"],
    "ood_position": ["--split", "ood_position"],
    "two_step": ["--task", "two_step", "--split", "id"],
    "egg_id": ["--task", "grid", "--split", "id"],
    "egg_ood": ["--task", "grid", "--split", "ood_cell"],
    # pick_*: the paper's coloured-egg protocol ("pick up the red cube"; tasks/pick.py)
    "pick_id": ["--task", "pick", "--split", "id"],
    "pick_ood_color": ["--task", "pick", "--split", "ood_color"],
    "pick_ood_position": ["--task", "pick", "--split", "ood_position"],
}
PICK_CELLS = ("pick_id", "pick_ood_color", "pick_ood_position")
DEMO_CELLS = SPLITS + PICK_CELLS
PAPER_CELLS = SPLITS + PICK_CELLS + ("two_step", "egg_id", "egg_ood")
# make paper trains every variant on one mix of demos: the 200 one-step demos of make demo, plus 100
# two-step and 100 grid-cell demos (python -m tasks record --task ...), so the two-step and egg cells test
# tasks the policies have seen. Frames are sampled uniformly, so the mix is by frames: 6700 one-step
# (38%), 7744 two-step (44%: their episodes are twice as long) and 2985 grid (17%) of 17429.
PAPER_DEMO_MIX = ["--demos", "one_step=200,pick=200,two_step=100,grid=100"]
# The rule that decides make paper's claims, fixed in code before its run (the report prints it and checks
# every record against it): the budget every variant gets, the scenes, and when a difference counts.
PAPER_RULE = dict(
    budget=dict(
        steps=4000,
        batch=32,
        key_batch=8,
        lr_omega=5e-4,
        lr_psi=1e-3,
        word_dropout=0.0,
        miss_fraction=0.1,
        demos=200,
        pick_demos=-1,
        two_step_demos=100,
        grid_demos=100,
    ),
    training_seeds=(0, 1, 2),
    eval_seed=0,
    episodes=50,
    alpha=0.05,
    claim="a difference between two variants is called only when every training seed shows it in the same "
    "direction and the exact McNemar test stratified by seed (pooled discordant episodes) gives "
    "p < 0.05",
)
PAPER_VARIANTS = (
    "full",
    "no_prompt",
    "no_grounding",
    "all_frame_grounding",
    "point",
    "direct_overlay",
    "no_decomposition",
)
# The paper's numbers, for reference beside ours: real-robot egg task (ID / novel colour / novel
# position, Fig. 5) and the RoboCasa ablation averages (Table 3).
PAPER_EGG = {"full": (77.1, 75.0, 75.0), "no_prompt": (58.3, 29.2, 54.2)}
PAPER_ABLATION = {
    "no_grounding": 49.4,
    "all_frame_grounding": 49.5,
    "point": 47.3,
    "direct_overlay": 50.8,
    "full": 53.8,
}
ABLATION_ORDER = (
    "no_grounding",
    "all_frame_grounding",
    "point",
    "direct_overlay",
    "full",
    "no_decomposition",
)
LABELS = {
    "full": "VP-VLA (full)",
    "no_prompt": "no prompt (QwenOFT-style baseline)",
    "no_grounding": "w/o grounding",
    "all_frame_grounding": "w/ all-frame grounding",
    "point": "w/ point",
    "direct_overlay": "w/ direct overlay",
    "no_decomposition": "w/o decomposition",
}
# How a verdict names a variant that beats full: "w/o grounding better", not its arm's "no_grounding better".
SHORT_LABELS = {v: label.split(" (")[0] for v, label in LABELS.items()}

# Each variant trained seed by seed, each training's evaluations right after it, a GIF of every cell at the
# first seed. make demo: full and the baseline on the one-step and pick cells; make paper: every variant on
# every cell, on PAPER_DEMO_MIX. The command line sets the training seeds and the episodes of both.
DEMO = runner.Study(
    "demo",
    arms={v: (v, "") for v in ("full", "no_prompt")},
    cells={c: CELL_FLAGS[c] for c in DEMO_CELLS},
    rule=dict(training_seeds=(0,), eval_seed=0, episodes=50),
    train=("--seed", "{seed}", "--resume"),
    gif_cells=DEMO_CELLS,
    by_cell=False,
)
PAPER = runner.Study(
    "paper",
    arms={v: (v, "") for v in PAPER_VARIANTS},
    cells={c: CELL_FLAGS[c] for c in PAPER_CELLS},
    rule=PAPER_RULE,
    train=("--seed", "{seed}", "--resume", *PAPER_DEMO_MIX),
    gif_cells=PAPER_CELLS,
    by_cell=False,
)


def cell(record):
    """'80% [67, 89]', with the egg-carton score (partial credit) or the first half's rate where measured."""
    lo, hi = record["ci95"]
    text = f"{100 * record['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if "mean_credit" in record:
        text += f", score {record['mean_credit']:.2f}"
    if "first_half_rate" in record:
        text += f", first half {100 * record['first_half_rate']:.0f}%"
    return text


def fallbacks_line(records):
    fallbacks = sum(r.get("planner_fallbacks", 0) for r in records.values())
    return f"Planner fallbacks (VLM answers replaced by the rule-based ones) over all cells: {fallbacks}."


def demo_markdown(records, train_stats=None, wall_minutes=None, planned=None):
    """make demo's RESULTS.md: each arm's success per cell with its Wilson interval, why episodes failed, and
    what the trainings and rollouts cost. records: {(variant, training seed, cell): record}."""
    variants = [v for v in PAPER_VARIANTS if any(k[0] == v for k in records)]
    planned = planned or len(records)
    lines = [
        "# make demo: VP-VLA and the no-prompt baseline",
        "",
        *report_lib.opening(
            records,
            "tools/experiments.py",
            True,
            planned,
            wall_minutes,
            provenance_lib.same_episodes("results/demo"),
        ),
        "",
        "Success rate over 50 seeded episodes per cell (evaluation seed 0), with its 95% Wilson "
        "interval. One training seed per arm: these are two checkpoints, not yet a claim about the "
        "methods (`make paper` trains every variant with three seeds and decides over them).",
        "",
        *report_lib.head("method", "train seed", *DEMO_CELLS),
    ]
    for variant in variants:
        for seed in sorted({k[1] for k in records if k[0] == variant}):
            found = [
                cell(records[(variant, seed, c)]) if (variant, seed, c) in records else "-"
                for c in DEMO_CELLS
            ]
            lines.append(report_lib.row(LABELS[variant], seed, *found))
    egg = "; ".join(f"{LABELS[v]} {a} / {b} / {c}" for v, (a, b, c) in PAPER_EGG.items())
    lines += [
        "",
        "For reference, the paper's real-robot egg task (in-domain / novel colour / novel "
        f"position; our pick cells): {egg}.",
    ]
    first = min(k[1] for k in records) if records else 0
    lines += ["", f"Why they fail (training seed {first}; every failed episode has a reason):", ""]
    rows = [
        (LABELS[v], {c: records[(v, first, c)] for c in DEMO_CELLS if (v, first, c) in records})
        for v in variants
    ]
    lines += report_lib.failure_table(rows, list(DEMO_CELLS)) + ["", fallbacks_line(records)]
    timing = sorted(
        [(v, r) for (v, seed, c), r in records.items() if c == "id" and seed == first],
        key=lambda x: PAPER_VARIANTS.index(x[0]),
    )
    if timing:
        rows = [(LABELS[v], (train_stats or {}).get(f"{v}_s{first}", {}), r) for v, r in timing]
        lines += ["", *report_lib.cost_table("method", rows)]
    lines += report_lib.gif_lines(
        "results/demo",
        variants,
        LABELS,
        "ood_color",
        "The first ood_color episode (a colour no demo showed), each arm:",
        "{arm} on ood_color",
    )
    return "\n".join(lines) + "\n"


def rule_source(commit=None, root=ROOT):
    """The PAPER_RULE assignment in tools/experiments.py, now or at a commit, as its syntax tree (so that
    its layout and comments do not count): "" where the file has none, None for a commit this clone does not
    have (nothing to compare with)."""
    if commit is None:
        with open(os.path.abspath(__file__)) as f:
            source = f.read()
    else:
        done = provenance_lib.git("show", f"{commit}:tools/experiments.py", root=root)
        # no such file at a known commit: no rule there; an unknown commit: nothing to compare
        if done.returncode:
            return "" if provenance_lib.commit_id(commit, root) else None
        source = done.stdout
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "PAPER_RULE":
            return ast.dump(node.value)
    return ""


def rule_problems(records):
    """Records that break PAPER_RULE: another budget in the checkpoint, other scenes, or a commit at which the
    rule read differently. [] when every record was made under the rule this report prints."""
    now = rule_source()

    def rule_text(key, record):
        commit = (record.get("provenance") or {}).get("commit")
        then = rule_source(commit) if commit else None  # None: a commit this clone lacks
        return [f"PAPER_RULE read differently at {commit[:10]}"] if then is not None and then != now else []

    return provenance_lib.rule_problems(records, PAPER_RULE, rule_text)


def paper_markdown(records, allow_mixed=False, wall_minutes=None):
    """make paper's RESULTS.md: the rule, the records' commits, per-seed values beside the mean, the verdict
    of each variant against full, Table 3 beside ours, and why episodes failed."""
    seeds = sorted({k[1] for k in records})
    variants = [v for v in PAPER_VARIANTS if any(k[0] == v for k in records)]
    lines = [
        "# make paper: every ablation with three training seeds",
        "",
        f"The rule, fixed in `tools/experiments.py` (`PAPER_RULE`) before the run: every variant gets "
        f"the same budget ({report_lib.budget_text(PAPER_RULE['budget'])}), training seeds "
        f"{', '.join(map(str, PAPER_RULE['training_seeds']))}, and the same {PAPER_RULE['episodes']} "
        f"seeded scenes per cell (evaluation seed {PAPER_RULE['eval_seed']}).",
        "",
    ]
    total = len(PAPER_VARIANTS) * len(PAPER_RULE["training_seeds"]) * len(PAPER_CELLS)
    lines += report_lib.opening(
        records,
        "tools/experiments.py",
        allow_mixed,
        total,
        wall_minutes,
        provenance_lib.same_episodes("results/paper"),
        rule_problems(records),
        "checkpoint, scenes and commit",
    )
    lines += [
        "",
        "## Success rate per cell, in %: mean over seeds (seed 0 / 1 / 2)",
        "",
        *report_lib.head("variant", *PAPER_CELLS),
    ]
    for v in variants:
        lines.append(report_lib.rates_row(records, v, LABELS[v], PAPER_CELLS, seeds))
    if records:
        lines += ["", "![make paper: every cell, bars the mean over seeds, dots each seed](results.png)"]
    # the cells every variant has at every seed it has so far (a run in progress has more seeds of some)
    seeds_of = {v: [s for s in seeds if any(k[:2] == (v, s) for k in records)] for v in variants}
    common = [c for c in PAPER_CELLS if all((v, s, c) in records for v in variants for s in seeds_of[v])]
    average = lambda v: [report_lib.success(records, v, common, [s]) for s in seeds_of[v]]  # one per seed
    if "full" in variants and common:
        lines += [
            "",
            f"## Each variant against full, over the cells every variant has ({', '.join(common)})",
            "",
            stats.reanalysis(PAPER_RULE),
            "",
            "Per seed: full's success minus the variant's, in points, over all episodes of these "
            "cells. P(full > other): the chance that a random training seed of full scores above one "
            "of the variant (rliable's probability of improvement). Seeds for 80% power: how many "
            "training seeds a study of this structure needs to resolve a gap of the observed size, "
            "from the simulation in [results/stats/RESULTS.md](../stats/RESULTS.md) (a 5-point gap: "
            f"{stats.seeds_needed(5)}).",
            "",
            *report_lib.head(
                "variant", "mean % (sd)", *stats.VERDICT_COLUMNS, "seeds for 80% power at this gap"
            ),
        ]
        for v in variants:
            per_seed = average(v)
            mean, sd = stats.mean_sd(per_seed)
            spread = f"{mean:.1f} ({sd:.1f}, {len(per_seed)} seeds)"
            if len(per_seed) == 1:
                spread = f"{mean:.1f} (one seed)"
            if v == "full":
                lines.append(report_lib.row(LABELS[v], spread, *["-"] * 5))
                continue
            result = stats.compare(records, "full", v, common, seeds)
            unresolved = result["verdict"].startswith("not resolved") and result["seeds"]
            needed = (stats.seeds_needed(result["difference"]) or "-") if unresolved else "-"
            lines.append(
                report_lib.row(LABELS[v], spread, *stats.verdict_cells(result, {v: SHORT_LABELS[v]}), needed)
            )
        ablations = [v for v in ABLATION_ORDER if v in variants]
        lines += [
            "",
            "## Beside the paper's Table 3 (RoboCasa averages; ours: the mean over seeds of the "
            "average above)",
            "",
            *report_lib.head("", *(LABELS[v] for v in ablations)),
        ]
        ours = {v: stats.mean_sd(average(v))[0] for v in ablations}
        lines.append(report_lib.row("ours", *(f"{ours[v]:.1f}" for v in ablations)))
        lines.append(report_lib.row("paper, Table 3", *(PAPER_ABLATION.get(v, "-") for v in ablations)))
    lines += ["", "## Why they fail (failed episodes summed over seeds, by reason)", ""]
    lines += report_lib.failures_over_seeds(records, variants, PAPER_CELLS, LABELS)
    return "\n".join(lines + ["", fallbacks_line(records)]) + "\n"


@dataclass
class Config:
    plan: cli.Positional[cli.choices(("demo", "paper")) | None] = None
    """demo: full + no_prompt on the headline cells (make demo); paper: every ablation, three seeds (make
    paper)"""
    dry_run: bool = False
    """list the commands, run nothing"""
    report: bool = False
    """run nothing; write RESULTS.md from finished runs"""
    episodes: int = 50
    """evaluation episodes per cell"""
    seeds: str = "0"
    """training seeds, comma-separated (paper: 0,1,2)"""
    workers: int = 1
    """jobs at a time, one thread each if > 1 (paper: 2)"""
    mix_commits: bool = False
    """put records of commits whose code differs in one table (marked) instead of refusing"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, episodes=cli.at_least(1), workers=cli.at_least(1))
        if self.plan is None:
            raise cli.UserError("plan must be one of demo, paper: `python tools/experiments.py demo`")
        if not re.fullmatch(r"\d+(,\d+)*", self.seeds):
            raise cli.UserError(f"--seeds must be comma-separated integers such as 0,1,2, got {self.seeds!r}")


def parse_config(argv):
    return cli.parse(argv, Config)


def plan(name, episodes, seeds):
    """make demo's or make paper's jobs (runner.plan) at these training seeds, with `episodes` per cell."""
    study = DEMO if name == "demo" else PAPER
    return runner.plan(study, dict(study.rule, training_seeds=tuple(seeds), episodes=episodes))


def main(args):
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs, root = plan(args.plan, args.episodes, seeds), f"results/{args.plan}"

    def report(wall, allow_mixed):
        records = runner.load_records(f"{root}/records")
        if args.plan == "paper":
            text = paper_markdown(records, allow_mixed, wall)
        else:
            planned = sum(job["kind"] == "eval" for job in jobs)
            text = demo_markdown(records, runner.train_stats(DEMO, seeds), wall, planned=planned)
        if records:
            report_lib.write_chart(
                records,
                PAPER_CELLS if args.plan == "paper" else DEMO_CELLS,
                os.path.join(root, "results.png"),
                PAPER_VARIANTS,
                LABELS,
            )
        return text

    return runner.run_and_report(args, jobs, root, f"python tools/experiments.py {args.plan}", report)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
