"""Shared test set-up: the numbered scripts are imported by file name from the project root; the two tiers
of the suite; the expert demos every training test shares, recorded once per session."""

import importlib
import os
import resource
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("TQDM_DISABLE", "1")  # progress bars off in tests (tqdm reads this)
# One torch thread per test process, and for the scripts and notebook kernels it starts, unless the caller
# says otherwise: the tests' tensors are tiny, and `make test` runs two workers on the two cores. Two threads
# per process on a busy 2-core machine spin against each other: a 9 s training test took 188 s, a 0.1 s
# checkpoint round trip 14 s. Set here, before any test module imports torch.
for threads in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(threads, "1")


def load(name):
    """Import a numbered script, e.g. load("01_planner")."""
    return importlib.import_module(name)


def dsr(facts):
    """(done, success, reason) of the named facts an evaluation returns (tasks/base.py's facts)."""
    return facts["done"], facts["success"], facts["reason"]


def flags_of(command):
    """[python, script, --flag, value, --switch, ...] -> {"--flag": value, "--switch": True}: a planned job's
    flags."""
    words, flags = command[2:], {}
    for i, word in enumerate(words):
        if word.startswith("--"):
            flags[word] = words[i + 1] if i + 1 < len(words) and not words[i + 1].startswith("--") else True
    return flags


def one_thread_env():
    """The environment of a script a test starts: one torch thread and no progress bars, whatever the caller
    set (the machine has 2 cores, `make test` runs two workers, and DDP starts two processes)."""
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")


def run_script(script, *args, cwd=ROOT, env=None, timeout=300):
    """`python SCRIPT ARGS` in `cwd`, as a user runs it -> the finished process, its output as text. env None:
    this process's (one thread and no progress bars, unless the caller of pytest said otherwise: above)."""
    return subprocess.run(
        [sys.executable, script, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def study_record(rule, variant, seed, cell, outcomes, failures, provenance=None, **fields):
    """A fake evaluation record of a study, as 05_rollout.py writes it and tools/runner.py keys it: of a
    checkpoint trained under `rule` (its budget, at training seed `seed`), on the rule's scenes, with
    per-episode `outcomes` (1: a success) and failure counts; `provenance` and `fields` add what a study's
    records hold besides."""
    successes, episodes = sum(outcomes), len(outcomes)
    train_config = dict(rule["budget"], variant=variant, seed=seed)
    return dict(
        variant=variant,
        train_seed=seed,
        cell=cell,
        episodes=episodes,
        successes=successes,
        success_rate=successes / episodes,
        ci95=list(load("05_rollout").wilson_interval(successes, episodes)),
        outcomes=outcomes,
        failures=failures,
        **fields,
        provenance=dict(
            commit=None,
            eval_seed=rule["eval_seed"],
            **(provenance or {}),
            checkpoint=dict(train_config=train_config),
        ),
    )


@pytest.fixture(scope="session")
def root():
    return ROOT


@pytest.fixture(scope="module")
def world():
    """One simulated world (00_world.World) for the tests of a module that run episodes in it."""
    return load("00_world").World()


# --- Two tiers: `make test-fast` (pytest -m "not slow") and `make test` (everything) ----------------------
# A test is in the fast tier unless it is marked slow: the modules below as a whole, or one test with
# @pytest.mark.slow. Fast is the default so that a new test of the maths lands in the tier a student runs
# after each edit; the guard below makes a wrong default loud instead of slow. In every run, a test that is
# not marked slow fails if it connects pybullet (a simulator episode). In `make test-fast`, one also fails if
# it takes more than FAST_TEST_LIMIT_S to set up and run (a training, a notebook, a script started as a
# subprocess), and the tier as a whole fails past FAST_TIER_BUDGET_S. Both count CPU seconds (this process
# and the processes it started), not wall time: a training beside the tests must not fail them, and a heavy
# test cannot hide behind an idle machine either. (`make test` runs the fast tests beside slow ones, two
# files at a time: their times there say little about a test.)
SLOW_MODULES = {  # every test of these runs episodes, trains, or executes notebooks
    "test_closed_loop",
    "test_experiments",
    "test_gym",
    "test_hook",
    "test_hook_study",
    "test_notebooks",
    "test_pnp",
    "test_provenance",
    "test_results_files",
    "test_sort",
    "test_sort_study",
    "test_train",
    "test_world",
}
FAST_TEST_LIMIT_S = 5.0  # CPU seconds; the slowest fast tests (a script's --help) take ~3
FAST_TIER_BUDGET_S = 60.0  # CPU seconds for the whole fast tier, collection included


def cpu_seconds():
    """User and system CPU time of this process and of the finished processes it started."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "slow: runs a simulator episode, a training, a notebook or a script; "
        "left out by make test-fast (-m 'not slow')",
    )
    config._fast_tier_start = time.time()
    config._fast_tier_cpu = cpu_seconds()


def pytest_collection_modifyitems(items):
    for item in items:
        if item.module.__name__ in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


def is_fast(item):
    return item.get_closest_marker("slow") is None


def in_fast_tier(config):
    """Whether this run is `make test-fast`."""
    return config.getoption("markexpr") == "not slow"


class SimulatorRefused(RuntimeError):
    pass


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    with fast_tier_guard(item):
        yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    with fast_tier_guard(item):
        yield


class fast_tier_guard:
    """While a fast test sets up and runs, pybullet.connect raises and is noted on the item (a test that
    catches the error still fails in its report)."""

    def __init__(self, item):
        self.item = item

    def __enter__(self):
        if not is_fast(self.item):
            return
        self.cpu = cpu_seconds()
        import pybullet

        self.pybullet, self.connect = pybullet, pybullet.connect

        def refuse(*args, **kwargs):
            self.item._connected_pybullet = True
            raise SimulatorRefused("a fast-tier test connected pybullet: mark it @pytest.mark.slow")

        pybullet.connect = refuse

    def __exit__(self, *exc):
        if is_fast(self.item):
            self.pybullet.connect = self.connect
            self.item._fast_cpu = getattr(self.item, "_fast_cpu", 0.0) + cpu_seconds() - self.cpu


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not is_fast(item) or call.when == "teardown":
        return
    problem = None
    if getattr(item, "_connected_pybullet", False):
        problem = "connected pybullet (a simulator episode)"
    elif (
        call.when == "call"
        and getattr(item, "_fast_cpu", 0.0) > FAST_TEST_LIMIT_S
        and in_fast_tier(item.config)
    ):
        problem = (
            f"took {item._fast_cpu:.1f} CPU s to set up and run (a fast test's limit: {FAST_TEST_LIMIT_S} s)"
        )
    if problem and report.outcome != "skipped":
        report.outcome = "failed"
        report.longrepr = f"fast tier: {item.nodeid} {problem}; mark it @pytest.mark.slow"


def pytest_sessionfinish(session, exitstatus):
    """The fast tier's budget: `make test-fast` fails, saying so, when the whole run took longer."""
    seconds = cpu_seconds() - session.config._fast_tier_cpu
    if in_fast_tier(session.config) and seconds > FAST_TIER_BUDGET_S and exitstatus == 0:
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter, config):
    if in_fast_tier(config):
        seconds = cpu_seconds() - config._fast_tier_cpu
        wall = time.time() - config._fast_tier_start
        over = seconds > FAST_TIER_BUDGET_S
        verdict = "OVER BUDGET: a slow test is in the fast tier" if over else "within budget"
        terminalreporter.write_line(
            f"fast tier: {seconds:.0f} CPU s of a {FAST_TIER_BUDGET_S:.0f} s budget ({verdict}); "
            f"{wall:.0f} s wall"
        )


# --- The expert demos of the training tests, recorded once per session ----------------------------------
# 2 one-step demos (scene seeds from 1000) and 2 pick demos (from 1003), exactly as `04_train.py --demos
# one_step=2,pick=2` records them (04_train.ensure_demos, with its 10% deliberate misses), into the folders
# it reads: <base>/demos and <base>/demos_pick. Every test that trains on them passes `--demos-dir` = `dir`.
# `make test` runs two pytest workers (pytest-xdist): they share one folder in the run's temporary folder,
# and ensure_demos's per-family lock lets one record while the other waits, as two trainings do.
SESSION_DEMOS = "one_step=2,pick=2"


@pytest.fixture(scope="session")
def session_demos(tmp_path_factory):
    """{"dir": the one-step folder (the pick folder is beside it, as 04_train names it), "files": the 4 demo
    files, "demos": the --demos value}. Read-only: a test that adds or damages files copies the folders first
    (test_train.py's full_run)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):  # basetemp is <run>/popen-gwN: <run> is this run's, shared
        base = tmp_path_factory.getbasetemp().parent / "session_demos"
    else:
        base = tmp_path_factory.mktemp("session_demos")
    train = load("04_train")
    files = train.ensure_demos(train.Config(demos_dir=str(base / "demos"), demos=SESSION_DEMOS))
    return dict(dir=base / "demos", files=files, demos=SESSION_DEMOS)
