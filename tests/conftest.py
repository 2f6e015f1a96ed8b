"""Shared test set-up: the numbered scripts are imported by file name from the project root."""
import importlib
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("TQDM_DISABLE", "1")  # progress bars off in tests (tqdm reads this)


def load(name):
    """Import a numbered script, e.g. load("01_planner")."""
    return importlib.import_module(name)


@pytest.fixture(scope="session")
def root():
    return ROOT
