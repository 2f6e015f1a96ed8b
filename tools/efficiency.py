"""tools/efficiency.py: the data-efficiency study behind `make efficiency`.

make paper trains every variant on one large demo set, where most cells sit at the ceiling and cannot tell
the paper's design choices apart. This study measures where they should differ: with little data. Each
variant is trained on 25, 50, 100 and 200 one-step demos (plus as many pick demos), always for the same
number of steps, and evaluated on ood_color and ood_position, 100 seeded episodes per cell. Every method
meets the same scenes (evaluation seed 0), so two methods are compared episode by episode: McNemar's exact
test on the discordant episodes (experiments.paired_test).

    python tools/efficiency.py --workers 2            # run (or resume) the study, then write the report
    python tools/efficiency.py --dry-run              # the plan: every training and evaluation, in order
    python tools/efficiency.py --report               # run nothing; the report from the records so far

Records (one JSON per cell, with per-episode outcomes) go to results/efficiency/records/, the table to
results/efficiency/RESULTS.md and the figure to results/efficiency/efficiency.png; checkpoints stay in
runs/efficiency/ (not committed).
"""
import json
import os
import sys
import time
from dataclasses import dataclass

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments  # noqa: E402  (the job runner, the record loader and the paired test of make paper)
import provenance as provenance_lib  # noqa: E402  (the study's wall time over resumed runs)

world_lib = experiments.world_lib  # the command line every script shares (parse_flags, run)

PY = sys.executable
VARIANTS = ("full", "no_grounding", "point", "direct_overlay", "no_prompt")
SIZES = (25, 50, 100, 200)  # one-step demos, and as many pick demos (04_train.py --demos one_step=N,pick=N)
CELLS = ("ood_color", "ood_position")
SECOND_SEED_SIZES = (25, 50)  # where the spread between training seeds is largest
# The same steps for every size, so every variant at every size sees the same number of samples. 1500
# steps (48,000 action samples) was chosen to fit 30 trainings and 60 cells of 100 episodes in about 90
# minutes on two cores (the run's wall time is in RESULTS.md). make fair and make paper train 4000.
STEPS = 1500
EPISODES = 100
ROOT, RECORDS = "results/efficiency", "results/efficiency/records"
# Reference numbers from the paper where they apply: the real-robot egg task (Fig. 5), novel colour and
# novel position, VP-VLA and the QwenOFT baseline trained on its demos.
PAPER_REFERENCE = {"ood_color": {"full": 75.0, "no_prompt": 29.2}, "ood_position": {"full": 75.0, "no_prompt": 54.2}}
LABELS = {v: experiments.LABELS[v] for v in VARIANTS}
LABELS["no_prompt"] = "no prompt (baseline)"


def runs_in_order():
    """(variant, demos, seed) of every training, most telling first, so a cut-short run already answers the
    main question: seed 0 at the two smallest sizes, then full and no_grounding's second seed there (the
    grounding-loss test needs both seeds), then the larger sizes, then the other variants' second seed."""
    order = [(v, n, 0) for n in SECOND_SEED_SIZES for v in VARIANTS]
    order += [(v, n, 1) for n in SECOND_SEED_SIZES for v in ("full", "no_grounding")]
    order += [(v, n, 0) for n in SIZES if n not in SECOND_SEED_SIZES for v in VARIANTS]
    order += [(v, n, 1) for n in SECOND_SEED_SIZES for v in VARIANTS if v not in ("full", "no_grounding")]
    return order


def plan(steps=STEPS, episodes=EPISODES):
    """The jobs, in experiments.run_jobs' format: each training, then its two evaluations."""
    jobs = []
    for variant, demos, seed in runs_in_order():
        run = f"runs/efficiency/{variant}_n{demos}_s{seed}"
        jobs.append(dict(kind="train", result=f"{run}/train_done.json",
                         command=[PY, "04_train.py", "--variant", variant, "--demos",
                                  f"one_step={demos},pick={demos}", "--steps", str(steps),
                                  "--seed", str(seed), "--out", run, "--resume"]))
        for cell in CELLS:
            jobs.append(dict(kind="eval", result=f"{RECORDS}/{variant}_n{demos}_s{seed}_{cell}.json",
                             needs=f"{run}/train_done.json",
                             key=dict(variant=variant, demos=demos, train_seed=seed, cell=cell, steps=steps),
                             command=[PY, "05_rollout.py", "--policy", f"{run}/policy.pt",
                                      *experiments.CELL_FLAGS[cell], "--episodes", str(episodes), "--seed", "0"]))
    return jobs


def load(folder=RECORDS):
    """{(variant, demos, train seed, cell): record}"""
    return experiments.load_records(folder, key=("variant", "demos", "train_seed", "cell"))


# --- The report ----------------------------------------------------------------------------------
def pct(record):
    lo, hi = record["ci95"]
    return f"{100 * record['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def paired_cells(records, variant, seeds):
    """Every (N, cell, seed) where full and `variant` met the same scenes:
    [(n, cell, seed, only full solved, only variant solved, p)]."""
    found = []
    for n in SIZES:
        for cell in CELLS:
            for s in seeds:
                full, other = records.get(("full", n, s, cell)), records.get((variant, n, s, cell))
                if full and other and "outcomes" in full and "outcomes" in other:
                    found.append((n, cell, s, *experiments.paired_test(full["outcomes"], other["outcomes"])))
    return found


def findings(records, seeds):
    """'What the records show': each variant against full, said from the paired tests, and the seed spread."""
    lines = ["## What the records show", ""]
    for v in VARIANTS[1:]:
        paired = paired_cells(records, v, seeds)
        found = [case for case in paired if case[-1] < 0.05]
        head = f"- **{LABELS[v]} against full,** in {len(paired)} paired cells: "
        if not found:
            lines.append(head + "no difference with p < 0.05 in any of them.")
            continue
        ahead = {"full" if a > b else LABELS[v] for _, _, _, a, b, _ in found}
        if len(found) == len(paired) and len(ahead) == 1:
            worst = max(p for *_, p in found)
            lines.append(head + f"{ahead.pop()} is ahead in every one, each with "
                         + ("p < 0.001." if worst < 0.001 else f"p <= {worst:.3f}."))
            continue
        verdict = (f"{ahead.pop()} is ahead wherever the test finds a difference" if len(ahead) == 1 else
                   "the direction changes between sizes, cells or seeds, so no consistent difference")
        cases = "; ".join(f"N = {n} {cell} seed {s}: {a} / {b}, {experiments.p_text(p).replace(' **', '')}"
                          for n, cell, s, a, b, p in found)
        lines.append(head + f"{verdict}. p < 0.05 in {len(found)} of them (episodes only full solved / only "
                     f"{LABELS[v]} solved): {cases}.")
    spreads = [(abs(100 * records[(v, n, 0, c)]["success_rate"] - 100 * records[(v, n, s, c)]["success_rate"]), v, n, c)
               for v in VARIANTS for n in SIZES for c in CELLS for s in seeds[1:]
               if (v, n, 0, c) in records and (v, n, s, c) in records]
    if spreads:
        spread, v, n, c = max(spreads)
        lines.append(f"- **Training seeds:** a second seed moves a variant by up to {spread:.0f} points ({LABELS[v]}, "
                     f"N = {n}, {c}). McNemar's test removes the evaluation noise (which scenes were drawn), not the "
                     "training noise (which seed trained the policy): read a paired test as a statement about two "
                     "checkpoints, and a claim about a method as needing the seeds to agree.")
    lines.append("- **The baseline learns to tie words to objects more slowly than full learns to follow the "
                 "crosshair**, so the same steps for every arm leave it the more undertrained: read its curve as a "
                 "lower bound (the check against make fair's 4000 steps is at the end).")
    return lines


def report_markdown(records, wall_minutes=None, fair=None):
    """fair: make fair's records {(variant, recipe, cell): record}, for the check at the largest size."""
    seeds = sorted({k[2] for k in records}) or [0]
    steps = sorted({r.get("steps", STEPS) for r in records.values()}) or [STEPS]
    lines = ["# make efficiency: where the design choices should differ", "",
             "`make paper`'s cells sit near the ceiling, so they cannot tell the paper's design choices apart. The "
             "paper argues that the grounding loss makes the model treat the overlays as anchors rather than noise, "
             "which should matter most when data is scarce. This study measures it there.", "",
             *provenance_lib.header(list(records.values()), "tools/efficiency.py", True), "",
             "    make efficiency                      # = python tools/efficiency.py --workers 2: run or resume, then this report",
             "    python tools/efficiency.py --report  # this report and the figure from the records, running nothing", "",
             f"- **Variants:** {', '.join(f'`{v}`' for v in VARIANTS)}.",
             f"- **Data:** N = {', '.join(map(str, SIZES))} one-step demos, plus as many pick demos. The subsets are "
             "nested (the first N files by name, `04_train.ensure_demos`: the 25 are among the 50), so the curve "
             "changes only the amount of data, not which demos.",
             f"- **Training:** {', '.join(map(str, steps))} steps of 32 action samples for every N, so every point has "
             "seen the same number of samples (`make fair` and `make paper` train 4000).",
             f"- **Seeds:** training seeds {' and '.join(map(str, seeds))}; the second seed only at N = "
             f"{' and '.join(map(str, SECOND_SEED_SIZES))}, where the spread is largest.",
             f"- **Evaluation:** {' and '.join(CELLS)}, {EPISODES} seeded episodes per cell (evaluation seed 0). Every "
             "method meets the same scenes, so two methods are compared episode by episode: McNemar's exact test on "
             "the episodes where exactly one of them succeeds (`experiments.paired_test`).",
             "- **Records:** one JSON per cell with its per-episode outcomes, in `records/`.", "",
             "![data efficiency](efficiency.png)", "",
             *findings(records, seeds), "",
             "Success rate in %, with its 95% Wilson interval.", ""]
    for cell in CELLS:
        lines += [f"## {cell}", "", "| method | train seed | " + " | ".join(f"N = {n}" for n in SIZES) + " |",
                  "|---|---|" + "---|" * len(SIZES)]
        for v in VARIANTS:
            for s in seeds:
                row = [pct(records[(v, n, s, cell)]) if (v, n, s, cell) in records else "-" for n in SIZES]
                if any(c != "-" for c in row):
                    lines.append(f"| {LABELS[v]} | {s} | " + " | ".join(row) + " |")
        lines.append("")
    lines += ["## Paired against full (McNemar's exact test)", "",
              "Each cell: episodes only full solved / episodes only the other method solved, on the same 100 scenes, "
              "and the two-sided exact p (a binomial test on those discordant episodes); ** marks p < 0.05.", ""]
    for cell in CELLS:
        lines += [f"{cell}:", "", "| method | train seed | " + " | ".join(f"N = {n}" for n in SIZES) + " |",
                  "|---|---|" + "---|" * len(SIZES)]
        for v in VARIANTS[1:]:
            for s in seeds:
                row = [experiments.paired_text(records.get(("full", n, s, cell)), records.get((v, n, s, cell)))
                       for n in SIZES]
                if any(c != "-" for c in row):
                    lines.append(f"| {LABELS[v]} | {s} | " + " | ".join(row) + " |")
        lines.append("")
    spread = []
    for v in VARIANTS:
        for n in SIZES:
            for cell in CELLS:
                rates = [100 * records[(v, n, s, cell)]["success_rate"] for s in seeds if (v, n, s, cell) in records]
                if len(rates) > 1:
                    spread.append(f"| {LABELS[v]} | {n} | {cell} | " + " / ".join(f"{r:.0f}" for r in rates)
                                  + f" | {max(rates) - min(rates):.0f} |")
    if spread:
        lines += ["## Spread over training seeds", "", "The difference two training seeds make, beside the "
                  "intervals above (a 100-episode interval near 50% is about 19 points wide).", "",
                  "| method | N | cell | seed 0 / seed 1 (%) | spread (points) |", "|---|---|---|---|---|"] + spread + [""]
    check = [(v, cell, records[(v, SIZES[-1], 0, cell)], fair[(v, "plain", cell)]) for v in ("full", "no_prompt")
             for cell in CELLS if (v, SIZES[-1], 0, cell) in records and (v, "plain", cell) in (fair or {})]
    if check:
        lines += [f"## The check at N = {SIZES[-1]}: against make fair's cells (same demos and model, 4000 steps)", "",
                  f"make fair trained the same two arms on the same 200 + 200 demos for 4000 steps (50 episodes per "
                  f"cell, results/fair/); this study gives every size {steps[0]} steps. Do the intervals overlap?", "",
                  "| method | cell | this study | make fair | intervals overlap |", "|---|---|---|---|---|"]
        for v, cell, ours, theirs in check:
            overlap = ours["ci95"][0] <= theirs["ci95"][1] and theirs["ci95"][0] <= ours["ci95"][1]
            lines.append(f"| {LABELS[v]} | {cell} | {pct(ours)} | {pct(theirs)} | {'yes' if overlap else '**no**'} |")
        lines.append("")
    lines += ["## Why they fail (training seed 0)", ""]
    for cell in CELLS:
        lines += [f"{cell}:", "", "| method | " + " | ".join(f"N = {n}" for n in SIZES) + " |",
                  "|---|" + "---|" * len(SIZES)]
        for v in VARIANTS:
            row = [experiments.failures_text(records[(v, n, 0, cell)]) if (v, n, 0, cell) in records else "-"
                   for n in SIZES]
            lines.append(f"| {LABELS[v]} | " + " | ".join(row) + " |")
        lines.append("")
    lines.append("For reference, the paper's real-robot egg task (novel colour / novel position): VP-VLA 75.0 / 75.0, "
                 "QwenOFT 29.2 / 54.2.")
    cells = len(runs_in_order()) * len(CELLS)
    if len(records) < cells:
        lines += ["", f"Partial run: {len(records)} of {cells} cells finished; `make efficiency` resumes the rest."]
    if wall_minutes is not None:
        lines += ["", f"Wall time of this run: {wall_minutes:.0f} min (two jobs at a time, one thread each)."]
    return "\n".join(lines) + "\n"


def write_figure(records, path):
    """Success against demos (log axis), one panel per cell, one line per variant (training seed 0) with its
    shaded 95% interval; a second seed's result is an open marker; the paper's numbers as dotted lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    colors = dict(zip(VARIANTS, ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:gray")))
    fig, axes = plt.subplots(1, len(CELLS), figsize=(10, 4), sharey=True)
    for ax, cell in zip(axes, CELLS):
        for v in VARIANTS:
            points = [(n, records[(v, n, 0, cell)]) for n in SIZES if (v, n, 0, cell) in records]
            if points:
                x = [n for n, _ in points]
                ax.plot(x, [100 * r["success_rate"] for _, r in points], "o-", color=colors[v], label=LABELS[v])
                ax.fill_between(x, [100 * r["ci95"][0] for _, r in points], [100 * r["ci95"][1] for _, r in points],
                                color=colors[v], alpha=0.15, linewidth=0)
            others = [(n, r) for (vv, n, s, c), r in records.items() if vv == v and c == cell and s != 0]
            if others:
                ax.plot([n for n, _ in others], [100 * r["success_rate"] for _, r in others], "o", color=colors[v],
                        markerfacecolor="none", markersize=8)
        for v, value in PAPER_REFERENCE[cell].items():
            ax.axhline(value, color=colors[v], linestyle=":", linewidth=1)
            ax.text(SIZES[-1] * 1.05, value + 1, f"paper {'VP-VLA' if v == 'full' else 'QwenOFT'}", fontsize=7,
                    color=colors[v], va="bottom")
        ax.set_xscale("log")
        ax.set_xticks(SIZES, [str(n) for n in SIZES])
        ax.minorticks_off()
        ax.set_xlim(SIZES[0] / 1.2, SIZES[-1] * 1.9)
        ax.set_ylim(0, 102)
        ax.set_title(cell.replace("ood_color", "novel target colour").replace("ood_position", "novel positions"))
        ax.set_xlabel("one-step demos (+ as many pick demos), log scale")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"success rate (%), {EPISODES} episodes")
    axes[-1].plot([], [], "o", color="black", markerfacecolor="none", label="training seed 1")
    axes[-1].plot([], [], ":", color="black", label="paper, real-robot egg task")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.suptitle("Data efficiency: success against the number of demos (shaded: 95% interval, training seed 0)",
                 fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass
class Config:
    dry_run: bool = False  # list the commands, run nothing
    report: bool = False  # run nothing; the report from the records so far
    workers: int = 2  # jobs at a time, one thread each if > 1

    def __post_init__(self):
        world_lib.check(self, workers=world_lib.at_least(1))


def parse_config(argv):
    return world_lib.parse_flags(argv, Config)


def main(args):
    start = time.time()
    failed = None if args.report else experiments.run_study(plan(), args.dry_run, args.workers, "runs/efficiency/logs", "make efficiency")
    if failed is not None:  # a dry run lists the plan; a report only reads the records
        return failed
    if args.dry_run:
        return 0
    records = load()
    os.makedirs(ROOT, exist_ok=True)
    wall = provenance_lib.run_minutes(0.0 if args.report else (time.time() - start) / 60, os.path.join(ROOT, "run.json"))
    with open(os.path.join(ROOT, "RESULTS.md"), "w") as f:
        f.write(report_markdown(records, wall, experiments.load_fair("results/fair")))
    if records:
        write_figure(records, os.path.join(ROOT, "efficiency.png"))
    print(f"wrote {ROOT}/RESULTS.md and efficiency.png ({len(records)} cells)")
    return 0


if __name__ == "__main__":
    sys.exit(world_lib.run(main, parse_config))
