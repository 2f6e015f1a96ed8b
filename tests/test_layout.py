"""The house rules a reader relies on, checked from the source: every import points to a lower chapter
number, support/ (the plumbing a reader of the method can skip) imports no chapter and no tool, the top level
holds only the chapters, and a new task family is its file plus one line in the registry. A chapter's length
is what its method needs: no test caps it."""

import ast
import glob
import json
import os
import re
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, dsr, load

CHAPTERS = sorted(os.path.basename(p) for p in glob.glob(os.path.join(ROOT, "[0-9][0-9]_*.py")))
TASK_FILES = sorted(
    p for p in glob.glob(os.path.join(ROOT, "tasks", "*.py")) if not p.endswith("__init__.py")
)
SUPPORT_FILES = sorted(glob.glob(os.path.join(ROOT, "support", "*.py")))
TOOLS = sorted(os.path.basename(p)[:-3] for p in glob.glob(os.path.join(ROOT, "tools", "*.py")))


def imported_chapters(path):
    """The chapter numbers a file loads with importlib.import_module("NN_name") or `import NN_name`."""
    found = []
    for node in ast.walk(ast.parse(open(path).read())):
        if (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
        ):
            if (
                node.args
                and isinstance(node.args[0], ast.Constant)
                and re.match(r"\d\d_", str(node.args[0].value))
            ):
                found.append(int(node.args[0].value[:2]))
    return found


def imported_modules(path):
    """Every module a file names in `import x`, `from x import y` or importlib.import_module("x"), dotted."""
    found = []
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.append(node.module)
        elif isinstance(node, ast.ImportFrom):
            found.append("." * node.level + (node.module or ""))  # relative: inside its own package
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            if getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module":
                found.append(str(node.args[0].value))
    return found


def outside_support(path):
    """The modules a support/ file imports that support/ must not: a chapter, a task (each uses chapter zero),
    or a tool (tools/ puts its folder on sys.path: a tool is imported by its bare name)."""
    return [
        name
        for name in imported_modules(path)
        if re.match(r"\d\d_", name) or name.split(".")[0] in ("tasks", "tools", *TOOLS)
    ]


def test_the_six_chapters_are_there():
    assert [c[:2] for c in CHAPTERS] == ["00", "01", "02", "03", "04", "05"]


def test_every_import_points_to_a_lower_chapter():
    for chapter in CHAPTERS:
        number = int(chapter[:2])
        for imported in imported_chapters(os.path.join(ROOT, chapter)):
            assert imported < number, f"{chapter} imports chapter {imported:02d}"


def test_chapters_import_support_but_no_tool():
    """A chapter may take its plumbing from support/ (and does); it never imports tools/, the studies'."""
    used = set()
    for chapter in CHAPTERS:
        modules = imported_modules(os.path.join(ROOT, chapter))
        assert not [m for m in modules if m.split(".")[0] in ("tools", *TOOLS)], chapter
        used |= {m for m in modules if m.split(".")[0] == "support"}
    assert used, "no chapter imports support/"


def test_support_imports_no_chapter_task_or_tool():
    assert len(SUPPORT_FILES) > 1, "support/ holds no module"
    for path in SUPPORT_FILES:
        assert not outside_support(path), f"{os.path.relpath(path, ROOT)} imports {outside_support(path)}"


def test_the_support_checker_sees_a_chapter_task_or_tool(tmp_path):
    path = tmp_path / "files.py"
    path.write_text(
        "import importlib\nimport stats\nfrom tasks import common\nimport torch\n"
        'policy = importlib.import_module("03_policy")\nfrom . import runs\n'
    )
    assert outside_support(str(path)) == ["stats", "tasks", "03_policy"]


@pytest.mark.slow  # a subprocess that imports torch: seconds
def test_support_loads_with_no_chapter_task_or_tool_imported():
    """Every support/ module imported leaves the chapters, tasks/ and tools/ unimported (nothing indirect)."""
    names = [f"support.{os.path.basename(p)[:-3]}" for p in SUPPORT_FILES]
    code = (
        f"import importlib, re, sys; [importlib.import_module(n) for n in {names!r}]; "
        f"print(sorted(m for m in sys.modules if re.match(r'\\d\\d_', m) or m.split('.')[0] in "
        f"('tasks', 'tools', *{TOOLS!r})))"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout


def test_task_files_belong_to_chapter_zero():
    """A task file may use 00_world's shared pieces, never a later chapter's."""
    assert TASK_FILES, "no task files found in tasks/"
    for path in TASK_FILES:
        assert set(imported_chapters(path)) <= {0}, f"{path} imports {imported_chapters(path)}"


def test_the_import_checker_sees_a_backward_import(tmp_path):
    path = tmp_path / "04_x.py"
    path.write_text('import importlib\nrollout = importlib.import_module("05_rollout")\n')
    assert imported_chapters(str(path)) == [5]


def test_no_python_file_at_the_top_level_but_the_chapters():
    assert sorted(os.path.basename(p) for p in glob.glob(os.path.join(ROOT, "*.py"))) == CHAPTERS


# --- A new task family: its file and one registry line --------------------------------------------------
# Written only against the contract of tasks/base.py and 00_world's World: one cube, lift it. It builds its
# own body, gives its own waypoints and scores with its own rule; nothing else in the project changes.
LIFT_TASK = """
import importlib
import numpy as np
world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")
TASK = base.TaskSpec(name="lift_lone_cube", gym_id="vp_vla/LiftLoneCube-v0",
                     splits={"id": (0.46, 0.04), "ood_position": (0.54, -0.12)},  # where the cube stands
                     templates=("lift the {obj}",), demo_seed=world_lib.DEMO_SEED + 40)

def sample(split, rng, colors=None, shapes=None):
    x, y = np.array(TASK.splits[split]) + rng.uniform(-0.01, 0.01, size=2)
    cube = dict(name="red cube", color="red", shape="cube", xy=(float(x), float(y)), yaw=0.0)
    return dict(split=split, task="lift_lone_cube", objects=[cube], containers=[], pairs=[["red cube", None]],
                target_object="red cube", target_location=None,
                instruction=TASK.templates[0].format(obj="red cube"))

def load(world, scene):
    half = [world_lib.CUBE_HALF_M] * 3
    col = world.pb.createCollisionShape(world_lib.pybullet.GEOM_BOX, halfExtents=half)
    vis = world.pb.createVisualShape(world_lib.pybullet.GEOM_BOX, halfExtents=half,
                                     rgbaColor=[0.9, 0.1, 0.1, 1])
    x, y = scene["objects"][0]["xy"]
    body = world.pb.createMultiBody(0.05, col, vis, basePosition=[x, y, world_lib.CUBE_HALF_M + 0.001])
    world.pb.changeDynamics(body, -1, lateralFriction=1.5)
    world.registry["red cube"] = body

class Expert(base.WaypointExpert):
    def plan(self):
        x, y, _ = self.world.body_pos("red cube")
        return [("reach", [x, y, 0.13], 0.0, 0), ("descend", [x, y, 0.022], 0.0, 0),
                ("grasp", [x, y, 0.022], 1.0, 3), ("lift", [x, y, 0.16], 1.0, 0)]

def evaluate(world):
    height_m = float(world.body_pos("red cube")[2])
    return base.facts(success=height_m > 0.10 and common.touching(world, "red cube"), height_m=height_m)
"""


@pytest.fixture()
def lift_task(tmp_path, monkeypatch):
    """The task file in a folder of its own, and its one registry line."""
    (tmp_path / "lift_lone_cube.py").write_text(LIFT_TASK)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(load("tasks").TASKS, "lift_lone_cube", "lift_lone_cube")
    return "lift_lone_cube"


@pytest.mark.slow
def test_a_new_task_is_its_file_and_one_registry_line(lift_task):
    world_lib, tasks_lib = load("00_world"), load("tasks")
    world = world_lib.World()
    for split in ("id", "ood_position"):
        scene = tasks_lib.get(lift_task).sample(split, world_lib.episode_rng(0, 0))
        assert scene == tasks_lib.get(lift_task).sample(split, world_lib.episode_rng(0, 0))  # seeded
        result = load("tasks.common").run_expert(world, scene, 60, keep_data=False)
        assert result["success"] and result["reason"] == "success", (split, result["reason"])
        assert world.registry == {"red cube": world.bodies[0]}  # only the task's own body was built
    untouched = tasks_lib.get(lift_task).sample("id", world_lib.episode_rng(0, 0))
    world.reset(untouched, tasks_lib.load)
    facts = load("tasks.common").episode_status(world)
    assert dsr(facts) == (False, False, "") and facts["height_m"] < 0.05  # its own rule, its own facts


def test_every_registered_task_meets_the_contract():
    """TASK declared with its own name, the four pieces there, objects with the same keys in every task."""
    tasks_lib, world_lib, base = load("tasks"), load("00_world"), load("tasks.base")
    seeds = set()
    for name in tasks_lib.TASKS:
        task = tasks_lib.get(name)
        assert isinstance(task.TASK, base.TaskSpec) and task.TASK.name == name, name
        assert callable(task.sample) and callable(task.load) and callable(task.evaluate), name
        assert issubclass(task.Expert, base.WaypointExpert), name
        assert task.TASK.demo_seed >= world_lib.DEMO_SEED and task.TASK.planner_event in ("gripper", "z_rise")
        seeds.add(task.TASK.demo_seed)
        for split in task.TASK.splits:
            scene = task.sample(split, world_lib.episode_rng(0, 0))
            assert {
                "task",
                "split",
                "objects",
                "containers",
                "pairs",
                "target_object",
                "target_location",
                "instruction",
            } <= set(scene), (name, split)
            for obj in scene["objects"]:
                assert {"name", "color", "shape", "xy", "yaw"} <= set(obj), (name, obj)
    assert len(seeds) == len(tasks_lib.TASKS)  # every family its own demo scenes


# --- Imports point one way: chapter zero knows no task ---------------------------------------------------
def test_chapter_zero_loads_with_no_task_module_imported():
    """00_world imported alone leaves `tasks` and every task file unimported; it needs no sys.modules
    trick."""
    code = (
        "import importlib, sys; importlib.import_module('00_world'); "
        "print(sorted(m for m in sys.modules if m == 'tasks' or m.startswith('tasks.')))"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout
    assert "sys.modules.setdefault" not in open(os.path.join(ROOT, "00_world.py")).read()


def test_no_task_is_imported_by_chapter_zero_in_its_source():
    imported = [
        node
        for node in ast.walk(ast.parse(open(os.path.join(ROOT, "00_world.py")).read()))
        if isinstance(node, ast.Call)
        and getattr(node.func, "attr", "") == "import_module"
        and "tasks" in str(getattr(node.args[0], "value", ""))
    ]
    assert not imported


# --- The contract end to end: a task written into a copy of the repository ------------------------------
@pytest.mark.slow
def test_a_new_task_records_trains_and_runs_in_the_closed_loop(tmp_path):
    """A copy of the repository with one new file, tasks/lift_lone_cube.py, and one registry line: recorded (3
    demos), trained on (5 steps) and evaluated in the closed loop (2 episodes) with no other edit."""
    copy = tmp_path / "repo"
    skipped = shutil.ignore_patterns(
        ".git", ".venv", "data", "runs", "results", "*.ipynb", "__pycache__", ".pytest_cache"
    )
    shutil.copytree(ROOT, copy, ignore=skipped)
    (copy / "tasks" / "lift_lone_cube.py").write_text(LIFT_TASK)
    registry = (copy / "tasks" / "__init__.py").read_text()
    line = '    "sort": "tasks.sort",'
    assert line in registry
    one_line = '\n    "lift_lone_cube": "tasks.lift_lone_cube",'
    (copy / "tasks" / "__init__.py").write_text(registry.replace(line, line + one_line))
    env = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", MPLBACKEND="Agg")
    run = lambda *args: subprocess.run(
        [sys.executable, *args], cwd=copy, env=env, capture_output=True, text=True, timeout=900
    )
    demos = str(tmp_path / "demos")
    done = run(
        "-m",
        "tasks",
        "record",
        "--task",
        "lift_lone_cube",
        "--episodes",
        "3",
        "--out",
        demos + "_lift_lone_cube",
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["recorded"] == 3
    done = run(
        "04_train.py",
        "--demos",
        "lift_lone_cube=3",
        "--steps",
        "5",
        "--log-every",
        "5",
        "--demos-dir",
        demos,
        "--out",
        str(tmp_path / "run"),
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "recording" not in done.stdout  # the 3 demos recorded above, found by the task's own folder
    done = run(
        "05_rollout.py",
        "--policy",
        str(tmp_path / "run" / "policy.pt"),
        "--task",
        "lift_lone_cube",
        "--episodes",
        "2",
        "--max-steps",
        "30",
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0  # by the task's own evaluate
    # ... and it is a Gymnasium environment under the id it declares, which Gymnasium's checker accepts
    probe = (
        "import gymnasium, tasks.env; from gymnasium.utils.env_checker import check_env; "
        "env = gymnasium.make('vp_vla/LiftLoneCube-v0'); check_env(env.unwrapped, skip_render_check=True); "
        "obs, info = env.reset(seed=0); print(info['instruction'])"
    )
    done = run("-c", probe)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1].startswith("lift the")
