"""Every committed results file is what its tool writes from the committed records: regenerated here and compared
whole, so a number edited by hand (or a report whose code changed without a rerun of --report) fails."""
import json
import os
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import experiments  # noqa: E402
import efficiency  # noqa: E402
import provenance  # noqa: E402
import scoop_study  # noqa: E402
import sort_study  # noqa: E402


def committed(path):
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


def in_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the tools read their records by paths relative to the checkout


def test_make_fair_results_file_is_written_from_its_records(monkeypatch):
    in_root(monkeypatch)
    expected = experiments.fair_markdown(experiments.load_fair("results/fair"), experiments.load_extra())
    assert committed("results/fair/RESULTS.md") == expected


def test_make_efficiency_results_file_is_written_from_its_records(monkeypatch):
    in_root(monkeypatch)
    with open("results/efficiency/run.json") as f:
        wall = json.load(f)["wall_minutes"]
    expected = efficiency.report_markdown(efficiency.load(), wall, experiments.load_fair("results/fair"))
    assert committed("results/efficiency/RESULTS.md") == expected


def test_make_paper_results_file_is_written_from_its_records(monkeypatch):
    in_root(monkeypatch)
    if not os.path.isdir("results/paper/records"):
        pytest.skip("make paper has no committed records yet")
    with open("results/paper/run.json") as f:
        wall = json.load(f)["wall_minutes"]
    expected = experiments.paper_markdown(experiments.load_records("results/paper/records"), wall_minutes=wall)
    assert committed("results/paper/RESULTS.md") == expected


def test_make_sort_results_file_is_written_from_its_records(monkeypatch):
    in_root(monkeypatch)
    if not os.path.isdir("results/sort/records"):
        pytest.skip("make sort has no committed records yet")
    wall = json.load(open("results/sort/run.json"))["wall_minutes"] if os.path.exists("results/sort/run.json") else None
    expected = sort_study.report_markdown(experiments.load_records(sort_study.RECORDS), sort_study.load_train_stats(),
                                          wall)
    assert committed("results/sort/RESULTS.md") == expected


def test_make_scoop_results_file_is_written_from_its_records(monkeypatch):
    in_root(monkeypatch)
    if not os.path.isdir("results/scoop/records"):
        pytest.skip("make scoop has no committed records yet")
    wall = json.load(open("results/scoop/run.json"))["wall_minutes"] if os.path.exists("results/scoop/run.json") else None
    key_frames = json.load(open("results/scoop/key_frames.json")) if os.path.exists("results/scoop/key_frames.json") else None
    records = experiments.load_records(scoop_study.RECORDS, key=("arm", "train_seed", "cell"))
    expected = scoop_study.report_markdown(records, provenance.kept_train_stats("results/scoop/train_stats.json"), wall,
                                           key_frames=key_frames)
    assert committed("results/scoop/RESULTS.md") == expected
