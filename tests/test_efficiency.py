"""Tests of the data-efficiency study (tools/efficiency.py): its plan in a dry run, the paired test on
hand-computed cases, the nested demo subsets, and the report and figure on fake records (no training)."""
import os
import subprocess
import sys

import pytest

from conftest import flags_of, ROOT, load

sys.path.insert(0, os.path.join(ROOT, "tools"))
efficiency = load("efficiency")
experiments = load("experiments")
train = load("04_train")


def test_dry_run_lists_every_training_and_cell_and_runs_nothing(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "efficiency.py"), "--dry-run"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [l for l in out.stdout.splitlines() if l.startswith("[")]
    assert len(lines) == len(efficiency.plan()) and not os.listdir(tmp_path)  # nothing ran, nothing written
    assert sum("04_train.py" in l for l in lines) == len(efficiency.runs_in_order())


def test_plan_has_every_variant_size_seed_and_cell_with_the_same_steps():
    jobs = efficiency.plan()
    trainings = [flags_of(j["command"]) for j in jobs if j["kind"] == "train"]
    assert {t["--steps"] for t in trainings} == {str(efficiency.STEPS)}  # the same budget for every size
    counts = [t["--demos"].split(",")[0].removeprefix("one_step=") for t in trainings]
    assert all(t["--demos"] == f"one_step={n},pick={n}" for t, n in zip(trainings, counts))  # as many pick demos
    runs = {(t["--variant"], int(n), int(t["--seed"])) for t, n in zip(trainings, counts)}
    expected = {(v, n, 0) for v in efficiency.VARIANTS for n in efficiency.SIZES}
    expected |= {(v, n, 1) for v in efficiency.VARIANTS for n in efficiency.SECOND_SEED_SIZES}
    assert runs == expected and len(trainings) == len(expected)
    assert set(efficiency.SIZES) == {25, 50, 100, 200} and set(efficiency.VARIANTS) == {
        "full", "no_grounding", "point", "direct_overlay", "no_prompt"}
    evals = [j for j in jobs if j["kind"] == "eval"]
    assert {(j["key"]["variant"], j["key"]["demos"], j["key"]["train_seed"], j["key"]["cell"]) for j in evals} == {
        (*run, cell) for run in expected for cell in ("ood_color", "ood_position")}
    for j in evals:
        flags = flags_of(j["command"])
        assert flags["--episodes"] == "100" and flags["--seed"] == "0"  # every method meets the same scenes
        assert any(o["result"] == j["needs"] for o in jobs[:jobs.index(j)])  # its training comes first
    # the main question is answered first: full and no_grounding on both seeds at the two smallest sizes
    first = efficiency.runs_in_order()[:len(efficiency.VARIANTS) * 2 + 4]
    assert {(v, n, s) for v, n, s in first if v in ("full", "no_grounding")} == {
        (v, n, s) for v in ("full", "no_grounding") for n in (25, 50) for s in (0, 1)}


@pytest.mark.parametrize("a, b, expected", [
    ([1] * 6 + [0] * 4, [0] * 10, (6, 0, 0.03125)),  # 0 vs 6 discordant: 2 / 64
    ([0] * 10, [1] * 6 + [0] * 4, (0, 6, 0.03125)),  # symmetric
    ([1, 0, 1, 0], [0, 1, 0, 1], (2, 2, 1.0)),  # balanced: no evidence
    ([1] * 50, [1] * 50, (0, 0, 1.0)),  # no discordant episode at all
    ([1] * 5 + [0] * 5, [0] * 5 + [1] + [0] * 4, (5, 1, 0.21875)),  # 2 * (1 + 6) / 64
    ([1] * 10, [0] * 10, (10, 0, 2 / 1024)),
])
def test_paired_test_matches_hand_computed_cases(a, b, expected):
    only_a, only_b, p = experiments.paired_test(a, b)
    assert (only_a, only_b) == expected[:2] and p == pytest.approx(expected[2])


def test_paired_test_refuses_outcomes_of_different_episodes():
    with pytest.raises(ValueError, match="same episodes"):
        experiments.paired_test([1, 0], [1, 0, 1])


def test_demo_subsets_are_nested(tmp_path):
    for folder in ("demos", "demos_pick"):  # names only: ensure_demos lists, it records nothing when enough exist
        (tmp_path / folder).mkdir()
        for i in [7, 3, 150, 0, 42, *range(200, 400)]:  # out of order and with gaps, as failed attempts leave them
            (tmp_path / folder / f"episode_{i:05d}.npz").write_bytes(b"")
    subsets = {n: train.ensure_demos(train.Config(demos_dir=str(tmp_path / "demos"),
                                                     demos=f"one_step={n},pick={n}"))
               for n in efficiency.SIZES}
    for small, large in zip(efficiency.SIZES, efficiency.SIZES[1:]):
        assert set(subsets[small]) < set(subsets[large])
    for n, files in subsets.items():
        assert len(files) == 2 * n and sum("demos_pick" in f for f in files) == n  # + as many pick demos


def fake_records(rates):
    """{(variant, demos, seed, cell): rate} -> records with outcomes: the first rate * 100 episodes succeed."""
    records = {}
    for (variant, demos, seed, cell), rate in rates.items():
        k = round(100 * rate)
        records[(variant, demos, seed, cell)] = dict(
            variant=variant, demos=demos, train_seed=seed, cell=cell, steps=efficiency.STEPS, success_rate=rate,
            ci95=list(load("05_rollout").wilson_interval(k, 100)), outcomes=[1] * k + [0] * (100 - k),
            failures={"missed_grasp": 100 - k} if k < 100 else {})
    return records


def test_report_puts_rates_paired_tests_and_spread_in_their_cells():
    rates = {("full", 25, 0, "ood_color"): 0.90, ("no_grounding", 25, 0, "ood_color"): 0.80,
             ("full", 25, 1, "ood_color"): 0.70, ("no_grounding", 25, 1, "ood_color"): 0.68,
             ("full", 200, 0, "ood_position"): 0.95}
    text = efficiency.report_markdown(fake_records(rates))
    color_table = text.split("## ood_color")[1].split("##")[0]
    assert "| VP-VLA (full) | 0 | 90 [" in color_table and "| w/o grounding | 1 | 68 [" in color_table
    # full solved episodes 80..89 that no_grounding did not: 10 vs 0 discordant, p = 2 / 2**10
    assert "10 / 0, p = 0.002 **" in text and "2 / 0, p = 0.500 |" in text
    assert "| VP-VLA (full) | 25 | ood_color | 90 / 70 | 20 |" in text
    assert "missed_grasp 10" in text and "Partial run" in text


def test_the_largest_size_is_checked_against_make_fairs_cells():
    records = fake_records({("full", 200, 0, "ood_color"): 0.95, ("no_prompt", 200, 0, "ood_color"): 0.10})
    fair = {("full", "plain", "ood_color"): dict(success_rate=0.96, ci95=[0.87, 0.99]),
            ("no_prompt", "plain", "ood_color"): dict(success_rate=0.28, ci95=[0.18, 0.42])}
    text = efficiency.report_markdown(records, fair=fair)
    assert "| VP-VLA (full) | ood_color | 95 [89, 98] | 96 [87, 99] | yes |" in text
    assert "| no prompt (baseline) | ood_color | 10 [6, 17] | 28 [18, 42] | **no** |" in text


def test_figure_is_written_from_fake_records(tmp_path):
    rates = {(v, n, 0, c): 0.2 + 0.001 * n for v in efficiency.VARIANTS for n in efficiency.SIZES
             for c in efficiency.CELLS}
    rates[("full", 25, 1, "ood_color")] = 0.5
    path = tmp_path / "efficiency.png"
    efficiency.write_figure(fake_records(rates), str(path))
    assert path.stat().st_size > 10_000 and path.read_bytes()[:4] == b"\x89PNG"


def test_p_values_are_written_with_their_significance_mark():
    assert experiments.p_text(0.03125) == "p = 0.031 **" and experiments.p_text(0.5) == "p = 0.500"
    assert experiments.p_text(2e-6) == "p < 0.001 **" and experiments.p_text(0.05) == "p = 0.050"


def test_findings_say_a_difference_whose_direction_follows_the_seed_is_not_consistent():
    # seed 0: no_grounding ahead on 20 episodes; seed 1: full ahead on 15; the baseline behind everywhere
    rates = {("full", 25, 0, "ood_color"): 0.50, ("no_grounding", 25, 0, "ood_color"): 0.70,
             ("full", 25, 1, "ood_color"): 0.70, ("no_grounding", 25, 1, "ood_color"): 0.55,
             ("no_prompt", 25, 0, "ood_color"): 0.05, ("no_prompt", 25, 1, "ood_color"): 0.10}
    text = "\n".join(efficiency.findings(fake_records(rates), [0, 1]))
    grounding = next(line for line in text.splitlines() if line.startswith("- **w/o grounding"))
    assert "in 2 paired cells" in grounding and "no consistent difference" in grounding
    assert "N = 25 ood_color seed 0: 0 / 20" in grounding and "N = 25 ood_color seed 1: 15 / 0" in grounding
    baseline = next(line for line in text.splitlines() if line.startswith("- **no prompt"))
    assert "full is ahead in every one, each with p < 0.001" in baseline
    assert "by up to 20 points (VP-VLA (full), N = 25, ood_color)" in text
