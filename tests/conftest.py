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


def dsr(facts):
    """(done, success, reason) of the named facts an evaluation returns (tasks/base.py's facts)."""
    return facts["done"], facts["success"], facts["reason"]


def flags_of(command):
    """[python, script, --flag, value, --switch, ...] -> {"--flag": value, "--switch": True}: a planned job's flags."""
    words, flags = command[2:], {}
    for i, word in enumerate(words):
        if word.startswith("--"):
            flags[word] = words[i + 1] if i + 1 < len(words) and not words[i + 1].startswith("--") else True
    return flags


@pytest.fixture(scope="session")
def root():
    return ROOT
