"""The house rules a reader relies on, checked from the source: every import points to a lower chapter number,
the top level holds only the chapters, each chapter and each task file stays readable in one sitting, and a new
task family is its file plus one line in the registry."""
import ast
import glob
import os
import re

import pytest

from conftest import ROOT, load

CHAPTERS = sorted(os.path.basename(p) for p in glob.glob(os.path.join(ROOT, "[0-9][0-9]_*.py")))
TASK_FILES = sorted(p for p in glob.glob(os.path.join(ROOT, "tasks", "*.py")) if not p.endswith("__init__.py"))


def imported_chapters(path):
    """The chapter numbers a file loads with importlib.import_module("NN_name") or `import NN_name`."""
    found = []
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module":
            if node.args and isinstance(node.args[0], ast.Constant) and re.match(r"\d\d_", str(node.args[0].value)):
                found.append(int(node.args[0].value[:2]))
    return found


def line_count(path):
    return len(open(path).read().splitlines())


def test_the_six_chapters_are_there():
    assert [c[:2] for c in CHAPTERS] == ["00", "01", "02", "03", "04", "05"]


def test_every_import_points_to_a_lower_chapter():
    for chapter in CHAPTERS:
        number = int(chapter[:2])
        for imported in imported_chapters(os.path.join(ROOT, chapter)):
            assert imported < number, f"{chapter} imports chapter {imported:02d}"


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


# --- One sitting: a chapter at most 500 lines (STYLE.md rule 1), chapter zero 450, a task file 200 ---------------
LINE_LIMITS = {"00": 450}


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_chapters_read_in_one_sitting(chapter):
    lines = line_count(os.path.join(ROOT, chapter))
    assert lines <= LINE_LIMITS.get(chapter[:2], 500), f"{chapter}: {lines} lines"


@pytest.mark.parametrize("path", TASK_FILES, ids=os.path.basename)
def test_task_files_read_in_one_sitting(path):
    assert line_count(path) <= 200, f"{path}: {line_count(path)} lines"


def test_the_line_rule_sees_a_long_file(tmp_path):
    path = tmp_path / "00_x.py"
    path.write_text("x = 1\n" * 451)
    assert line_count(str(path)) > LINE_LIMITS["00"]


# --- A new task family: its file and one registry line ---------------------------------------------------------
# Written only against the task interface of tasks/__init__.py and 00_world's World: one cube, lift it. It builds
# its own body, gives its own waypoints and scores with its own rule; nothing else in the project changes.
LIFT_TASK = '''
import importlib
import numpy as np
world_lib = importlib.import_module("00_world")
common = importlib.import_module("tasks.common")
SPLITS = {"id": (0.46, 0.04), "ood_position": (0.54, -0.12)}  # where the cube stands

def sample(split, rng, colors=None, shapes=None):
    x, y = np.array(SPLITS[split]) + rng.uniform(-0.01, 0.01, size=2)
    cube = dict(name="red cube", color="red", shape="cube", cell=None, xy=(float(x), float(y)), yaw=0.0)
    return dict(split=split, task="lift_lone_cube", objects=[cube], containers=[], pairs=[["red cube", None]],
                target_object="red cube", target_location=None, instruction="lift the red cube", place_cell=None)

def load(world, scene):
    half = [world_lib.CUBE_HALF_M] * 3
    col = world.pb.createCollisionShape(world_lib.pybullet.GEOM_BOX, halfExtents=half)
    vis = world.pb.createVisualShape(world_lib.pybullet.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.1, 0.1, 1])
    x, y = scene["objects"][0]["xy"]
    body = world.pb.createMultiBody(0.05, col, vis, basePosition=[x, y, world_lib.CUBE_HALF_M + 0.001])
    world.pb.changeDynamics(body, -1, lateralFriction=1.5)
    world.registry["red cube"] = body

class Expert:
    def __init__(self, world, miss=False):
        self.world, self.step, self.phase_name = world, 0, "reach"
        x, y, _ = world.body_pos("red cube")
        self.waypoints = [("reach", [x, y, 0.13], 0.0), ("descend", [x, y, 0.022], 0.0),
                          ("grasp", [x, y, 0.022], 1.0), ("lift", [x, y, 0.16], 1.0)]

    def act(self, obs):
        self.phase_name, goal, grip = self.waypoints[min(self.step // 12, 3)]  # 12 steps per waypoint
        self.step += 1
        delta = np.clip(np.asarray(goal) - self.world.ee_target, -world_lib.MAX_STEP_M, world_lib.MAX_STEP_M)
        return np.array([*delta, grip], dtype=np.float32)

def status(world):
    held = world.body_pos("red cube")[2] > 0.10 and common.touching(world, "red cube")
    return common.SUCCESS if held else common.NOT_DONE
'''


@pytest.fixture()
def lift_task(tmp_path, monkeypatch):
    """The task file in a folder of its own, and its one registry line."""
    (tmp_path / "lift_lone_cube.py").write_text(LIFT_TASK)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(load("tasks").TASKS, "lift_lone_cube", "lift_lone_cube")
    return "lift_lone_cube"


def test_a_new_task_is_its_file_and_one_registry_line(lift_task):
    world_lib = load("00_world")
    assert world_lib.TASKS is load("tasks").TASKS  # the one registry: 00_world reads the same dict
    world = world_lib.World()
    for split in ("id", "ood_position"):
        scene = world_lib.sample_scene(split, world_lib.episode_rng(0, 0), task=lift_task)
        assert scene == world_lib.sample_scene(split, world_lib.episode_rng(0, 0), task=lift_task)  # seeded
        result = load("tasks.common").run_expert(world, scene, 60, keep_data=False)
        assert result["success"] and result["reason"] == "success", (split, result["reason"])
        assert world.registry == {"red cube": world.bodies[0]}  # only the task's own body was built
    untouched = world_lib.sample_scene("id", world_lib.episode_rng(0, 0), task=lift_task)
    world.reset(untouched)
    assert load("tasks.common").episode_status(world)[:3] == (False, False, "")  # scored by its own rule: not lifted yet
