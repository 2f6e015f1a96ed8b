"""tools/stats.py, the rule every study's verdict follows: the two-level bootstrap interval against cases
whose answer is known in closed form, and the rule's false-positive rate on simulated studies with no true gap
(a small budget)."""

import os
import sys

import numpy as np
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import stats  # noqa: E402

T_975_2DF = 4.302652729911275  # Student's t, 97.5% quantile, 2 degrees of freedom (a table value)


def records_of(per_seed_outcomes):
    """{seed: [(outcomes of a, outcomes of b) of cell 0, of cell 1, ...]} -> records as the studies keep
    them."""
    records = {}
    for seed, cells in per_seed_outcomes.items():
        for c, arms in enumerate(cells):
            for arm, outcomes in zip(("a", "b"), arms):
                records[(arm, seed, f"c{c}")] = dict(
                    outcomes=list(outcomes), successes=sum(outcomes), episodes=len(outcomes)
                )
    return records


def test_arms_that_differ_by_exactly_k_scenes_in_every_seed():
    """a solves k more of the 50 scenes than b in every seed (the same k scenes): no spread between seeds, so
    the interval is the scenes' alone. A cell's bootstrap mean of k-out-of-n is binomial:
    sd sqrt(p (1 - p) / n) per seed, divided by sqrt(3) over three seeds; the interval is the difference
    +- t(2) sqrt(3/2) sd."""
    n, k = 50, 10
    b = [1] * 20 + [0] * 30
    a = [1] * (20 + k) + [0] * (30 - k)
    result = stats.compare(records_of({s: [(a, b)] for s in range(3)}), "a", "b", ["c0"], [0, 1, 2])
    p = k / n
    half = T_975_2DF * np.sqrt(3 / 2) * 100 * np.sqrt(p * (1 - p) / n / 3)
    assert np.allclose(result["per_seed"], [20, 20, 20]) and abs(result["difference"] - 20) < 1e-9
    assert abs(result["lo"] - (20 - half)) < 0.03 * half and abs(result["hi"] - (20 + half)) < 0.03 * half
    assert result["verdict"] == "a better"  # 20 +- 17.3 points excludes 0


def test_seeds_that_disagree_give_students_t_interval_and_no_verdict():
    """Within a cell every scene gives the same difference (a solves all, b all or none), so resampling scenes
    changes nothing, but the seeds differ: a is ahead on 1, 0 and 2 of 4 cells, +25, 0 and +50 points. The
    interval is then Student's t on the three seed means, 25 +- 4.30 * 25 / sqrt(3), which includes 0."""
    ahead, level = ([1] * 10, [0] * 10), ([1] * 10, [1] * 10)
    seeds = {0: [ahead, level, level, level], 1: [level] * 4, 2: [ahead, ahead, level, level]}
    result = stats.compare(records_of(seeds), "a", "b", ["c0", "c1", "c2", "c3"], [0, 1, 2])
    half = T_975_2DF * 25 / np.sqrt(3)  # the sample sd of (25, 0, 50) is 25
    assert np.allclose(result["per_seed"], [25, 0, 50]) and abs(result["difference"] - 25) < 1e-9
    assert abs(result["lo"] - (25 - half)) < 0.03 * half and abs(result["hi"] - (25 + half)) < 0.03 * half
    assert result["verdict"] == "not resolved"


def test_one_seed_gives_no_interval_and_probability_of_improvement_counts_seed_pairs():
    one = stats.compare(records_of({0: [([1] * 10, [0] * 10)]}), "a", "b", ["c0"], [0])
    assert one["lo"] is None and one["verdict"] == "not resolved: one training seed"
    # a's seeds 0.9 and 0.5 against b's 0.7 and 0.5: of the 4 pairs a wins 2, ties 1 (half) and loses 1
    # -> 2.5 / 4
    assert stats.probability_of_improvement([0.9, 0.5], [0.7, 0.5]) == 0.625
    assert stats.wilson(0, 50) == [0.0, 0.0713]  # the Wilson interval 05_rollout.py prints for 0 of 50


def test_the_rule_keeps_its_false_positive_rate_without_a_gap_and_finds_a_large_one():
    """A small simulation (make paper's shape: 9 cells of 50 scenes near the ceiling, a 2.3-point seed
    spread): with no true gap at most 5% of studies are resolved (allowing for the simulation's own noise),
    and a 15-point gap is found in most of them."""
    rng = np.random.default_rng(1)
    scene_p = {f"cell{i}": np.clip(rng.beta(8, 0.4, size=50), 0.02, 0.98) for i in range(9)}
    resolved, _ = stats.simulate(scene_p, 2.3, [3, 5], [0, 15], studies=150, resamples=300, rng=rng)
    assert resolved["3/0"] <= 0.08 and resolved["5/0"] <= 0.08, resolved
    assert resolved["5/15"] >= 0.6, resolved
