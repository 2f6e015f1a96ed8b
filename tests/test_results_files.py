"""Every committed results file is what its tool writes from the committed records: regenerated here and
compared whole, so a number edited by hand (or a report whose code changed without a rerun of --report)
fails."""

import json
import os
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import dump  # noqa: E402
import experiments  # noqa: E402
import hook_study  # noqa: E402
import pnp_study  # noqa: E402
import provenance  # noqa: E402
import recipes  # noqa: E402
import runner  # noqa: E402
import sort_study  # noqa: E402
import stats  # noqa: E402


def committed(path):
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


def wall(path):
    return json.load(open(path))["wall_minutes"] if os.path.exists(path) else None


def kept(study):
    """What results/<study>/ keeps beside its records, as --report reads it: (training stats, wall time)."""
    return provenance.kept_train_stats(f"results/{study}/train_stats.json"), wall(f"results/{study}/run.json")


@pytest.fixture(autouse=True)
def in_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the tools read their records by paths relative to the checkout


def test_make_demo_results_file_is_written_from_its_records():
    records = runner.load_records("results/demo/records")
    if not records:
        pytest.skip(
            "results/demo/ has no records yet: `make demo` writes them (the README's demo table is then "
            "checked against them by test_readme.py)"
        )
    planned = sum(job["kind"] == "eval" for job in experiments.plan("demo", 50, [0]))
    expected = experiments.demo_markdown(records, *kept("demo"), planned=planned)
    assert committed("results/demo/RESULTS.md") == expected


def test_make_paper_results_file_is_written_from_its_records():
    expected = experiments.paper_markdown(
        runner.load_records("results/paper/records"), wall_minutes=wall("results/paper/run.json")
    )
    assert committed("results/paper/RESULTS.md") == expected


def test_make_sort_results_file_is_written_from_its_records():
    expected = sort_study.report_markdown(runner.load_records(sort_study.RECORDS), *kept("sort"))
    assert committed("results/sort/RESULTS.md") == expected


def test_make_hook_results_file_is_written_from_its_records():
    key_frames = json.load(open("results/hook/key_frames.json"))
    records = runner.load_records(hook_study.RECORDS, key=("arm", "train_seed", "cell"))
    expected = hook_study.report_markdown(records, *kept("hook"), key_frames=key_frames)
    assert committed("results/hook/RESULTS.md") == expected


def test_make_paper_pnp_results_file_is_written_from_its_records():
    records = runner.load_records("results/pnp_paper/records")
    if not records:
        pytest.skip("results/pnp_paper/ has no records yet: `make paper-pnp` writes them")
    expected = pnp_study.report_markdown(records, *kept("pnp_paper"))
    assert committed("results/pnp_paper/RESULTS.md") == expected


@pytest.mark.parametrize("study", [sort_study.SORT, hook_study.HOOK], ids=lambda s: f"{s.name}_recipes")
def test_the_recipe_results_files_are_written_from_their_records(study):
    root = f"results/{study.name}_recipes"
    if not os.path.exists(f"{root}/RESULTS.md"):
        pytest.skip(f"{root}/ has no report yet: `make {study.name}-recipes` writes it")
    expected = recipes.report_text(study, wall(f"{root}/run.json"))
    assert committed(f"{root}/RESULTS.md") == expected


def test_the_simulation_and_the_dump_reports_are_written_from_their_json():
    with open("results/stats/simulation.json") as f:
        assert committed("results/stats/RESULTS.md") == stats.simulation_markdown(json.load(f))
    dumps = [json.load(open(f"results/dump/{c}.json")) for c in ("b3038b1b44", "543d67d4ed")]
    assert committed("results/dump/RESULTS.md") == dump.dump_markdown(dumps, "b3038b1,543d67d")
    dumps = [json.load(open(f"results/dump/all/{c}.json")) for c in ("543d67d4ed", "825bba5f62")]
    expected = dump.dump_markdown(dumps, "543d67d,825bba5f62", "paper,sort,hook")
    assert committed("results/dump/all/RESULTS.md") == expected


@pytest.mark.parametrize("study", ["demo", "paper", "sort", "hook"])
def test_every_results_file_names_its_records_commit_and_machine(study):
    text = committed(f"results/{study}/RESULTS.md") if os.path.exists(f"results/{study}/RESULTS.md") else None
    records = runner.load_records(f"results/{study}/records", key=("policy", "cell", "wall_s"))
    if not records:
        pytest.skip(f"results/{study}/ has no records yet")
    for commit in {provenance.commit_of(r) for r in records.values()}:
        assert f"`{commit[:10]}`" in text
    assert "Machine: " in text


def test_a_kept_dump_is_reused_only_for_the_same_studies_on_the_same_kernels():
    here = dict(cpu="AMD EPYC", capability="AVX512", amx=False, cores=2)
    kept = dict(studies=["paper", "sort"], machine=dict(here, cpu="another model", cores=8))
    assert dump.reusable(kept, ["paper", "sort"], here)  # the model's name and the cores do not matter
    assert not dump.reusable(kept, ["paper"], here)
    assert not dump.reusable(dict(kept, machine=dict(here, capability="AVX2")), ["paper", "sort"], here)
    assert not dump.reusable(dict(kept, machine=dict(here, amx=True)), ["paper", "sort"], here)
    assert not dump.reusable(dict(studies=["paper", "sort"]), ["paper", "sort"], here)  # machine unknown
