"""tools/report.py: the pieces every study's RESULTS.md is made of. A study's own file writes its title, its
rule and its prose around them:

    opening       the records' commits and machine (provenance.header), the rule check, the cells measured
    tables        markdown tables; success over seeds; failure reasons summed over seeds; what each cost
    write_chart   grouped bars of success per cell, one bar per arm, a dot per training seed
    gif_lines     each arm's GIF of one cell, for the arms that have one
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import provenance as provenance_lib  # noqa: E402  (the records' commits and machine)
import stats  # noqa: E402  (the mean over seeds)


def head(*columns):
    """The first two lines of a markdown table."""
    return [row(*columns), "|" + "---|" * len(columns)]


def row(*cells):
    """'| a | b |'; an empty cell as '| |'."""
    return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"


def budget_text(budget):
    return ", ".join(f"{k} {v}" for k, v in budget.items())


def wall_text(minutes):
    return f"; wall time {minutes:.0f} min." if minutes else "."


def opening(records, tool, allow_mixed, planned, wall_minutes, statement=None, problems=(), checked=None):
    """The lines after a report's rule: provenance.header, the rule check (when `checked` says what each
    record was checked from) and how many of the planned cells are measured."""
    lines = provenance_lib.header(list(records.values()), tool, allow_mixed, statement=statement)
    if checked:
        lines += [
            "",
            f"Every record was made under this rule (checked from each record's {checked})."
            if not problems
            else "**Records that break the rule:** " + "; ".join(problems),
        ]
    measured = f"{len(records)} of {planned} cells measured"
    busy = None if wall_minutes else provenance_lib.busy_minutes(records.values())
    if busy:  # no run.json kept the time: the parts were killed before it had a clock
        return lines + [
            "",
            f"{measured}; wall time {busy:.0f} min, the time in which at least one of the "
            "records' jobs ran (from their finish times and durations).",
        ]
    return lines + ["", measured + wall_text(wall_minutes)]


def rates_text(records, arm, cell, seeds):
    """'93.3 (95 / 92 / 93)': the mean over seeds of one arm's success on one cell, in %, and each seed's."""
    values = [100 * records[(arm, s, cell)]["success_rate"] for s in seeds if (arm, s, cell) in records]
    return f"{stats.mean_sd(values)[0]:.1f} ({' / '.join(f'{v:.0f}' for v in values)})" if values else "-"


def rates_row(records, arm, label, cells, seeds, *more):
    """One arm's row of a success table: its label, rates_text on each cell, then the `more` columns."""
    return row(label, *(rates_text(records, arm, c, seeds) for c in cells), *more)


def success(records, arm, cells, seeds):
    """Success over every episode of these cells and seeds, in % (None while one of them is not measured)."""
    found = [records.get((arm, s, c)) for s in seeds for c in cells]
    if not all(found):
        return None
    return 100 * sum(r["successes"] for r in found) / sum(r["episodes"] for r in found)


def failures_text(record):
    """'wrong_object 12, missed_grasp 3': the failure reasons of one cell, most frequent first."""
    failures = sorted(record.get("failures", {}).items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{reason} {count}" for reason, count in failures) or "none"


def summed_failures(records, arms, cells):
    """[(arm, {cell: {"failures": {reason: count summed over seeds}}})] for failure_table, every measured
    cell."""
    summed = {arm: {} for arm in arms}
    for (arm, _, cell), record in sorted(records.items()):
        into = summed[arm].setdefault(cell, {"failures": {}})["failures"] if arm in summed else {}
        for reason, count in record.get("failures", {}).items():
            into[reason] = into.get(reason, 0) + count
    return [(arm, {c: summed[arm][c] for c in cells if c in summed[arm]}) for arm in arms]


def failure_table(rows, cells):
    """rows: [(label, {cell: record})] -> a markdown table of failure reasons per cell."""
    lines = head("method", *cells)
    for label, by_cell in rows:
        lines.append(row(label, *(failures_text(by_cell[c]) if c in by_cell else "-" for c in cells)))
    return lines


def failures_over_seeds(records, arms, cells, labels=None):
    """failure_table of each arm's failed episodes, summed over training seeds."""
    rows = summed_failures(records, arms, cells)
    return failure_table([(labels[arm] if labels else arm, by_cell) for arm, by_cell in rows], list(cells))


COSTS = ("training minutes", "training samples per s", "policy ms per chunk", "control steps per s")


def cost_table(first, rows, planner_calls=True):
    """rows: [(label, the checkpoint's kept training stats, a record of its evaluation)] -> what each cost."""
    lines = head(first, *COSTS, *(["planner calls per episode"] if planner_calls else []))
    for label, kept, record in rows:
        values = [
            kept.get("train_minutes", "-"),
            kept.get("samples_per_s", "-"),
            record.get("policy_ms_per_chunk", "-"),
            record.get("control_steps_per_s", "-"),
        ]
        if planner_calls:
            values.append(record.get("planner_calls_per_episode", "-"))
        lines.append(row(label, *values))
    return lines


def checkpoint_costs(records, kept, arms, labels, seeds, cell):
    """cost_table of every checkpoint (each arm at each training seed) with kept training stats or a record of
    `cell`, after a blank line; nothing while there are neither. kept: {"<arm>_s<seed>": stats} or None."""
    kept = kept or {}
    if not (kept or records):
        return []
    rows = [
        (f"{labels[arm]}, seed {seed}", kept.get(f"{arm}_s{seed}", {}), records.get((arm, seed, cell)) or {})
        for arm in arms
        for seed in seeds
    ]
    rows = [r for r in rows if r[1] or r[2]]
    return ["", *cost_table("checkpoint", rows, planner_calls=False)]


def gif_lines(root, arms, labels, cell, intro, alt="{arm}"):
    """The intro and each arm's GIF of `cell` (root/gifs/<arm>_<cell>.gif), for the arms that have one."""
    found = [a for a in arms if os.path.exists(f"{root}/gifs/{a}_{cell}.gif")]
    if not found:
        return []
    return ["", intro, ""] + [f"{labels[a]}: ![{alt.format(arm=a)}](gifs/{a}_{cell}.gif)" for a in found]


def write_chart(records, splits, path, arms, labels, reference=None, title=None):
    """Grouped bars: one group per cell, one bar per arm. One training seed: its rate with the 95% interval;
    several: the mean over seeds, with a dot for each seed (the spread a claim has to beat). reference: {arm:
    (label, %)}, drawn as a dashed line across the plot in the arm's colour (the paper's number)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = sorted({k[1] for k in records})
    arms = [a for a in arms if any(k[0] == a for k in records) or a in (reference or {})]
    width = 0.8 / max(1, len(arms))
    fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(splits), 3.4))
    labelled = set()  # each arm named once in the legend
    for i, v in enumerate(arms):
        for j, s in enumerate(splits):
            found = [records[(v, seed, s)] for seed in seeds if (v, seed, s) in records]  # no bar: not run
            if not found:
                continue
            rates, x = [100 * r["success_rate"] for r in found], j + i * width
            err = None
            if len(found) == 1:
                err = [[rates[0] - 100 * found[0]["ci95"][0]], [100 * found[0]["ci95"][1] - rates[0]]]
            ax.bar(
                x,
                sum(rates) / len(rates),
                width,
                yerr=err,
                capsize=2,
                color=f"C{i}",
                label=None if v in labelled else labels[v],
            )
            labelled.add(v)
            if len(found) > 1:
                ax.plot([x] * len(rates), rates, "k.", markersize=3)
    for arm, (label, value) in (reference or {}).items():
        ax.axhline(value, color=f"C{arms.index(arm)}", linestyle="--", linewidth=0.8, label=label)
    names = [s.replace("_to_", "_to\n") for s in splits]  # "cutting_board_to_tray": two lines, not a clash
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(splits))], names)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    if title or len(seeds) > 1:
        seeds_text = ", ".join(map(str, seeds))
        ax.set_title(title or f"bars: the mean over training seeds {seeds_text}; dots: each seed", fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
