"""tools/stats.py: how every study decides whether one arm beats another, and the check that the rule works.

A claim about a method is a claim over training seeds: two trainings of the same recipe differ, and a study
that trained each arm once compares two checkpoints, not two methods (STYLE.md rule 14; rliable: Agarwal et
al., "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021). So the quantity is the difference in
mean success between two arms, and its 95% interval comes from a two-level bootstrap:

    1. draw as many training seeds as the study has, with replacement;
    2. within each drawn seed, draw its scenes again, with replacement, cell by cell. Every arm meets the same
       seeded scenes, so a scene is drawn for both arms at once (a paired draw of full's outcome minus the
       other's: +1, 0 or -1);
    3. the statistic: the mean over the drawn seeds of the difference over the drawn scenes.

scipy.stats.bootstrap resamples one level only, so the two levels are drawn here (binomial draws of the +1 and
-1 counts, which is what resampling a cell's paired scenes amounts to). With few seeds a percentile interval
is too narrow: three seeds have only ten distinct resamples, and their spread underestimates the spread of
seeds. The interval is therefore the difference +- t(S-1) * sqrt(S / (S-1)) * the bootstrap's standard
deviation: with many seeds, the usual bootstrap interval; with three, as wide as Student's t says three values
allow. A difference is resolved when the interval excludes 0. `python tools/stats.py` checks this rule on
simulated studies whose gap is known (the false-positive rate at a gap of 0, the power at 2-10 points, for 3
to 20 seeds): results/stats/.

    python tools/stats.py                    # ~5 min: results/stats/RESULTS.md and simulation.json
    python tools/stats.py --simulations 100  # a quick, rougher check
"""

import json
import os
import re
import sys
import time
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from support import cli  # noqa: E402  (the command line every script shares)

SIMULATION = os.path.join(ROOT, "results", "stats", "simulation.json")
BOOTSTRAP = 10_000  # resamples per interval in a report; fixed generator seed: a report is reproducible


# --- Small pieces every report uses ---------------------------------------------------------------------
def mean_sd(values):
    """(mean, sample standard deviation; 0 for a single value)."""
    values = np.asarray(values, float)
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0


def wilson(successes, n):
    """The 95% Wilson interval of a success rate, [lo, hi] in 0-1 (scipy's binomtest)."""
    ci = scipy_stats.binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return [round(ci.low, 4), round(ci.high, 4)]


# --- The seed-level difference: two-level bootstrap -----------------------------------------------------
def paired_counts(pairs):
    """pairs: {seed: [(outcomes of arm a, outcomes of arm b) of one cell, ...]} -> (plus, minus, n) arrays of
    shape (seeds, cells): scenes only a solved, scenes only b solved, scenes, per seed and cell."""
    plus, minus, n = [], [], []
    for cells in pairs.values():
        a = [np.asarray(x, int) for x, _ in cells]
        b = [np.asarray(y, int) for _, y in cells]
        if any(len(x) != len(y) for x, y in zip(a, b)):
            raise ValueError("paired outcomes need the same scenes in both arms")
        plus.append([int(((x == 1) & (y == 0)).sum()) for x, y in zip(a, b)])
        minus.append([int(((x == 0) & (y == 1)).sum()) for x, y in zip(a, b)])
        n.append([len(x) for x in a])
    return np.array(plus), np.array(minus), np.array(n)


def bootstrap_differences(plus, minus, n, resamples, rng):
    """The two-level bootstrap distribution of the mean over seeds of (a's success - b's), in points.
    plus, minus, n: (seeds, cells) arrays (paired_counts)."""
    seeds = len(n)
    drawn = rng.integers(0, seeds, size=(resamples, seeds))  # step 1: seeds with replacement
    p_plus, p_minus, cells_n = plus[drawn] / n[drawn], minus[drawn] / n[drawn], n[drawn]  # (R, S, C)
    # step 2: a cell's scenes drawn again = multinomial counts of (+1, -1, 0):
    # k+ ~ Bin(n, p+), k- | k+ ~ Bin(n - k+, .)
    k_plus = rng.binomial(cells_n, p_plus)
    rest = np.where(p_plus < 1, p_minus / np.maximum(1 - p_plus, 1e-12), 0.0)
    k_minus = rng.binomial(cells_n - k_plus, np.clip(rest, 0, 1))
    per_seed = (k_plus - k_minus).sum(axis=2) / cells_n.sum(
        axis=2
    )  # (R, S): every episode of the cells counts once
    return 100 * per_seed.mean(axis=1)  # step 3, (R,)


def seed_interval(plus, minus, n, resamples=BOOTSTRAP, rng=None):
    """-> (difference in points, lo, hi) of a's success minus b's, the 95% interval over seeds and scenes
    (clipped to the -100..100 a difference can take); lo = hi = None with one seed (there is no spread of
    seeds to measure)."""
    difference = float(100 * np.mean((plus - minus).sum(axis=1) / n.sum(axis=1)))
    seeds = len(n)
    if seeds < 2:
        return difference, None, None
    draws = bootstrap_differences(plus, minus, n, resamples, rng or np.random.default_rng(0))
    half = scipy_stats.t.ppf(0.975, seeds - 1) * np.sqrt(seeds / (seeds - 1)) * draws.std(ddof=1)
    return difference, max(-100.0, difference - half), min(100.0, difference + half)  # a gap cannot pass 100


def probability_of_improvement(rates_a, rates_b):
    """rliable's P(a > b): the chance that a random training seed of a scores above a random seed of b (ties
    count half), from the per-seed success rates: the Mann-Whitney U statistic over the number of pairs."""
    u = scipy_stats.mannwhitneyu(rates_a, rates_b).statistic
    return float(u / (len(rates_a) * len(rates_b)))


def compare(records, arm_a, arm_b, cells, seeds):
    """a against b over `cells`, at the seeds both arms have every cell of -> a dict: per-seed differences in
    points, the difference and its interval, P(a > b), and the verdict ("a better", "b better", "not
    resolved"). records: {(arm, seed, cell): record with per-episode `outcomes`}; every arm met the same
    scenes."""
    pairs = {
        s: [(records[(arm_a, s, c)]["outcomes"], records[(arm_b, s, c)]["outcomes"]) for c in cells]
        for s in seeds
        if all((arm, s, c) in records for arm in (arm_a, arm_b) for c in cells)
    }
    if not pairs:
        return dict(seeds=0, per_seed=[], verdict="not measured")
    plus, minus, n = paired_counts(pairs)
    per_seed = list(100 * (plus - minus).sum(axis=1) / n.sum(axis=1))
    difference, lo, hi = seed_interval(plus, minus, n)
    rate = lambda arm, s: (
        sum(records[(arm, s, c)]["successes"] for c in cells)
        / sum(records[(arm, s, c)]["episodes"] for c in cells)
    )
    poi = probability_of_improvement([rate(arm_a, s) for s in pairs], [rate(arm_b, s) for s in pairs])
    if lo is None:
        verdict = "not resolved: one training seed"
    else:
        verdict = f"{arm_a} better" if lo > 0 else f"{arm_b} better" if hi < 0 else "not resolved"
    return dict(
        seeds=len(pairs), per_seed=per_seed, difference=difference, lo=lo, hi=hi, poi=poi, verdict=verdict
    )


def interval_text(result):
    """'+5.2 [+1.0, +9.4]': the difference and its 95% interval over seeds, in points."""
    if not result["seeds"]:
        return "-"
    if result["lo"] is None:
        return f"{result['difference']:+.1f} (one seed)"
    return f"{result['difference']:+.1f} [{result['lo']:+.1f}, {result['hi']:+.1f}]"


# What a report prints as its decision rule, beside the rule its run was fixed with.
RULE = (
    "a difference counts when its 95% interval excludes 0; the interval is over training seeds and scenes (a "
    "two-level bootstrap: the seeds, then the paired scenes within each seed; `tools/stats.py`, checked on "
    "simulated studies in results/stats/)"
)
VERDICT_COLUMNS = (
    "full minus the other, per seed",
    "difference [95% interval], points",
    "P(full > other)",
    "verdict",
)


def reanalysis(rule):
    """The sentence a study's report opens its verdicts with: the procedure, and the rule its run was fixed
    with."""
    return f"Re-analysed with the seed-level procedure: {RULE}. The run's own rule was: {rule['claim']}."


def verdict_cells(result, labels):
    """The cells of VERDICT_COLUMNS for one compare() result; labels: {arm: how the verdict names it}."""
    if not result["seeds"]:
        return ["-", "-", "-", "not measured"]
    verdict = result["verdict"]
    for arm, label in sorted(labels.items(), key=lambda kv: -len(kv[0])):  # no_prompt before a shorter name
        verdict = verdict.replace(f"{arm} better", f"{label} better")
    return [
        " / ".join(f"{d:+.1f}" for d in result["per_seed"]),
        interval_text(result),
        "-" if result.get("lo") is None else f"{result['poi']:.2f}",
        verdict,
    ]


def seeds_needed(gap, simulation=None, power=0.8):
    """How many training seeds a study of make paper's shape needs for `power` at a gap of |gap| points, read
    from the simulation (results/stats/simulation.json) at the largest simulated gap not above it, or at the
    smallest when |gap| is below every one (then a lower bound: a smaller gap needs at least as many) -> text,
    or None without a simulation."""
    if simulation is None:
        if not os.path.exists(SIMULATION):
            return None
        with open(SIMULATION) as f:
            simulation = json.load(f)
    positive = sorted(g for g in simulation["gaps"] if g > 0)
    at = max([g for g in positive if g <= abs(gap) + 1e-9], default=positive[0])
    found = [s for s in simulation["seeds"] if simulation["resolved"][f"{s}/{at}"] >= power]
    if not found:
        return f"more than {max(simulation['seeds'])} (read at {at} points)"
    return f"{'more than ' if at > abs(gap) else ''}{min(found)} (read at {at} points)"


# --- The check: simulated studies with make paper's structure and a known gap ---------------------------
def observed_structure(records, arms, cells):
    """What the simulation copies from make paper's records of the near-ceiling arms: each scene's success
    probability per cell (pooled over every checkpoint, shrunk away from 0 and 1) and the spread of training
    seeds, the sd of a checkpoint's mean success over the cells (pooled within arms, in points)."""
    outcomes = {
        c: np.array([records[k]["outcomes"] for k in sorted(records) if k[0] in arms and k[2] == c])
        for c in cells
    }
    scene_p = {c: (o.sum(axis=0) + 0.5) / (len(o) + 1) for c, o in outcomes.items()}  # (scenes,) per cell
    seed_sds = []
    for arm in arms:
        means = [
            100 * np.mean([np.mean(records[(arm, s, c)]["outcomes"]) for c in cells])
            for s in sorted({k[1] for k in records if k[0] == arm})
        ]
        seed_sds.append(np.var(means, ddof=1))
    return scene_p, float(np.sqrt(np.mean(seed_sds)))


def simulate_checkpoints(logit_p, shift, sigma, count, rng):
    """Outcomes of `count` checkpoints: each its own training-seed effect ~ N(0, sigma) on the logit scale,
    added to every scene's logit (and the arm's shift) -> (count, episodes) of 0/1."""
    effect = rng.normal(0, sigma, size=(count, 1))
    return (rng.random((count, logit_p.size)) < 1 / (1 + np.exp(-(logit_p + shift + effect)))).astype(np.int8)


def seed_sigma(logit_p, target_sd, rng, checkpoints=4000):
    """The logit-scale seed effect whose simulated checkpoints spread as make paper's did (bisection on the sd
    of a checkpoint's mean success, Bernoulli noise included, in points)."""
    lo, hi = 0.0, 3.0
    for _ in range(25):
        mid = (lo + hi) / 2
        sd = 100 * simulate_checkpoints(logit_p, 0.0, mid, checkpoints, rng).mean(axis=1).std(ddof=1)
        lo, hi = (mid, hi) if sd < target_sd else (lo, mid)
    return (lo + hi) / 2


def shift_for_gap(logit_p, sigma, gap):
    """The logit shift that lowers an arm's expected mean success by `gap` points (Gauss-Hermite over the seed
    effect, bisection on the shift)."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(40)
    weights = weights / weights.sum()
    mean = lambda shift: (
        100
        * float(weights @ (1 / (1 + np.exp(-(logit_p[None] + shift + sigma * nodes[:, None])))).mean(axis=1))
    )
    target, lo, hi = mean(0.0) - gap, -10.0, 0.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if mean(mid) > target else (mid, hi)  # the mean rises with the shift
    return (lo + hi) / 2


def simulate(scene_p, seed_sd, seeds_list, gaps, studies, resamples, rng, progress=None):
    """-> {"S/gap": share of simulated studies the procedure resolved in favour of the better arm} (at a gap
    of 0: resolved either way, the false-positive rate)."""
    cells = list(scene_p)
    sizes = [len(scene_p[c]) for c in cells]
    logit_p = np.log(
        np.concatenate([scene_p[c] for c in cells]) / (1 - np.concatenate([scene_p[c] for c in cells]))
    )
    sigma = seed_sigma(logit_p, seed_sd, rng)
    resolved, bounds = {}, np.cumsum([0] + sizes)
    for gap in gaps:
        shift = shift_for_gap(logit_p, sigma, gap)
        for seeds in seeds_list:
            hits = 0
            for _ in range(studies):
                a = simulate_checkpoints(logit_p, 0.0, sigma, seeds, rng)
                b = simulate_checkpoints(logit_p, shift, sigma, seeds, rng)
                split = lambda x: np.stack(
                    [x[:, bounds[i] : bounds[i + 1]].sum(axis=1) for i in range(len(cells))], 1
                )
                plus, minus = split(a & (1 - b)), split(b & (1 - a))
                _, lo, hi = seed_interval(plus, minus, np.tile(sizes, (seeds, 1)), resamples, rng)
                hits += lo > 0 if gap > 0 else (lo > 0 or hi < 0)
            resolved[f"{seeds}/{gap}"] = hits / studies
            if progress:
                progress(f"{seeds} seeds, gap {gap} points: {100 * hits / studies:.1f}% resolved")
    return resolved, sigma


def simulation_markdown(result):
    """results/stats/RESULTS.md from the simulation's JSON."""
    table = lambda gap: " | ".join(f"{100 * result['resolved'][f'{s}/{gap}']:.1f}" for s in result["seeds"])
    lines = [
        "# The verdict rule, checked on simulated studies with a known gap",
        "",
        f"`{result['command']}`: {result['wall_minutes']} min on {result['machine']}, commit "
        f"`{result['commit'][:10]}`; {result['studies']} simulated studies per row and seed count, "
        f"{result['resamples']} bootstrap resamples each.",
        "",
        "Each simulated study has make paper's structure: two arms, S training seeds each, the "
        f"{len(result['cells'])} cells of make paper with their {result['episodes']} scenes each, shared by "
        "both arms. A scene's success probability is the one observed in make paper's records of the "
        f"near-ceiling arms ({', '.join(result['arms'])}: pooled over their checkpoints, mean "
        f"{result['mean_success']:.1f}%, sd between scenes {result['scene_sd']:.1f} points); each checkpoint "
        f"adds its own training-seed effect, sized so that checkpoints spread as those did (sd of a "
        f"checkpoint's mean success over the cells: {result['seed_sd']:.1f} points observed; logit-scale "
        f"effect sd {result['sigma']:.2f}). The second arm is shifted to be `gap` points worse on average. "
        "Each study is decided by `stats.compare`'s rule: resolved when the 95% interval of the two-level "
        "bootstrap excludes 0.",
        "",
        "Share of studies resolved, in % (at a gap of 0 the false-positive rate, which must be at most 5%; "
        "above 0 the power, resolved in favour of the better arm):",
        "",
        "| true gap (points) | " + " | ".join(f"{s} seeds" for s in result["seeds"]) + " |",
        "|---|" + "---|" * len(result["seeds"]),
    ]
    lines += [f"| {gap} | {table(gap)} |" for gap in result["gaps"]]
    lines += [
        "",
        f"Seeds needed for 80% power at a 5-point gap: {seeds_needed(5, result)}. "
        "A study's report reads the seeds needed for its own observed gap from this table (at the largest "
        "simulated gap not above it).",
    ]
    return "\n".join(lines) + "\n"


@dataclass
class Config:
    simulations: int = 500
    """simulated studies per gap and seed count (500: the false-positive rate to about +-1%)"""
    resamples: int = 500
    """bootstrap resamples per simulated study (an interval in a report uses 10000)"""
    seed_counts: str = "3,5,10,20"
    """how many training seeds a simulated study has, comma-separated: each count is simulated"""
    gaps: str = "0,2,5,10"
    """true gaps in points, comma-separated; 0 measures the false-positive rate"""
    out: str = "results/stats"
    """a folder: RESULTS.md and simulation.json"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, simulations=cli.at_least(10), resamples=cli.at_least(100))
        for name in ("seed_counts", "gaps"):
            if not re.fullmatch(r"\d+(\.\d+)?(,\d+(\.\d+)?)*", getattr(self, name)):
                raise cli.UserError(
                    f"{cli.flag_name(self, name)} must be comma-separated numbers such as 3,5,10, got "
                    f"{getattr(self, name)!r}"
                )
        if any(int(s) < 2 for s in self.seed_counts.split(",") if s.isdigit()):
            raise cli.UserError(
                "--seed-counts: every count must be at least 2 (one seed has no spread), got "
                f"{self.seed_counts!r}"
            )


def parse_config(argv):
    return cli.parse(argv, Config)


def main(args):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import experiments
    import provenance
    import runner

    start = time.time()
    records = runner.load_records(os.path.join(ROOT, "results", "paper", "records"))
    arms = ("full", "no_grounding", "all_frame_grounding", "point", "direct_overlay")
    scene_p, seed_sd = observed_structure(records, arms, experiments.PAPER_CELLS)
    seeds, gaps = [int(s) for s in args.seed_counts.split(",")], [float(g) for g in args.gaps.split(",")]
    gaps = [int(g) if g.is_integer() else g for g in gaps]
    resolved, sigma = simulate(
        scene_p,
        seed_sd,
        seeds,
        gaps,
        args.simulations,
        args.resamples,
        np.random.default_rng(0),
        progress=lambda line: print(line, flush=True),
    )
    every = np.concatenate(list(scene_p.values()))
    result = dict(
        command=" ".join(["python tools/stats.py", *sys.argv[1:]]),
        commit=provenance.commit_id("HEAD"),
        machine=provenance.machine_text(provenance.machine()),
        studies=args.simulations,
        resamples=args.resamples,
        seeds=seeds,
        gaps=gaps,
        arms=list(arms),
        cells=list(scene_p),
        episodes=len(every) // len(scene_p),
        mean_success=round(100 * float(every.mean()), 1),
        scene_sd=round(100 * float(every.std(ddof=1)), 1),
        seed_sd=round(seed_sd, 2),
        sigma=round(sigma, 3),
        resolved=resolved,
        wall_minutes=round((time.time() - start) / 60, 1),
    )
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "simulation.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(args.out, "RESULTS.md"), "w") as f:
        f.write(simulation_markdown(result))
    print(f"wrote {args.out}/RESULTS.md ({result['wall_minutes']} min)")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
