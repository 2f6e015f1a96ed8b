"""The world of 00_world.py: scenes, cameras, the expert, recording, and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import dsr, load

W = load("00_world")
tasks_lib = load("tasks")
C = load("tasks.common")  # the failures every task shares, the expert episode
one_step = load("tasks.tabletop")  # the cube tabletop one_step plays on: its grid, colour pools and splits
grid_task, pick_task = load("tasks.grid"), load("tasks.pick")
rollout = load("05_rollout")


@pytest.mark.parametrize("split", list(one_step.SPLITS))
def test_expert_succeeds_on_each_split(world, split):
    wins = [
        C.run_expert(world, tasks_lib.get("one_step").sample(split, W.episode_rng(7, i)), 120)["success"]
        for i in range(3)
    ]
    assert all(wins)


def test_splits_keep_colours_and_cells_apart():
    for i in range(30):
        scene = tasks_lib.get("one_step").sample("ood_color", W.episode_rng(0, i))
        target = next(o for o in scene["objects"] if o["name"] == scene["target_object"])
        assert target["color"] in ("purple", "green")
        assert all(o["color"] in one_step.TRAIN_COLORS for o in scene["objects"] if o is not target)
        scene = tasks_lib.get("one_step").sample("ood_position", W.episode_rng(0, i))
        assert all(tuple(o["cell"]) in one_step.OOD_CELLS for o in scene["objects"])
        scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, i))
        assert all(tuple(o["cell"]) in one_step.ID_CELLS for o in scene["objects"])
        names = [o["color"] for o in scene["objects"]] + [c["color"] for c in scene["containers"]]
        assert len(set(names)) == 5


def test_projection_lands_on_the_object_in_the_segmentation(world):
    """Independent check of intrinsics and extrinsics: the pybullet projection of each body's centre
    is a pixel the segmentation buffer assigns to that body."""
    for i in range(3):
        obs = world.reset(tasks_lib.get("one_step").sample("id", W.episode_rng(3, i)), tasks_lib.load)
        for name, body in world.registry.items():
            centre = world.body_pos(name)
            if "tray" in name:
                centre = centre + [0, 0, 0.006]  # the tray's floor, not the air above it
            u, v = W.project(centre, world.third_view, world.third_proj)
            assert 0 <= u < 224 and 0 <= v < 224
            assert obs["seg"][int(v), int(u)] == body, name


def test_same_seed_same_episode(world):
    scene_a = tasks_lib.get("one_step").sample("id", W.episode_rng(5, 2))
    scene_b = tasks_lib.get("one_step").sample("id", W.episode_rng(5, 2))
    assert scene_a == scene_b
    assert scene_a != tasks_lib.get("one_step").sample("id", W.episode_rng(5, 3))
    a = C.run_expert(world, scene_a, 120)
    b = C.run_expert(world, scene_b, 120)
    assert a["success"] == b["success"] and a["steps"] == b["steps"]
    np.testing.assert_allclose(a["data"]["actions"], b["data"]["actions"], atol=1e-6)


def test_observation_and_actions_follow_the_contract(world):
    obs = world.reset(tasks_lib.get("one_step").sample("id", W.episode_rng(0, 0)), tasks_lib.load)
    assert obs["third"].shape == (224, 224, 3) and obs["third"].dtype == np.uint8
    assert obs["wrist"].shape == (224, 224, 3) and obs["seg"].shape == (224, 224)
    assert obs["gripper_closed"] == 0.0
    start = obs["ee_pos"].copy()
    for _ in range(5):
        obs = world.step([0.0, 0.0, -0.02, 0.0])
    assert obs["ee_pos"][2] == pytest.approx(start[2] - 0.10, abs=0.01)  # IK follows the command
    for _ in range(3):
        obs = world.step([0.0, 0.0, 0.0, 1.0])
    assert obs["gripper_closed"] == 1.0


def test_record_and_load_round_trip(tmp_path):
    out = str(tmp_path / "demos")
    assert C.record(out, 2)["recorded"] == 2
    files = sorted((tmp_path / "demos").glob("episode_*.npz"))
    on_disk = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files}

    class NoWorld:  # resuming with every episode on disk must not simulate one more
        def reset(self, scene, load):
            raise AssertionError("record() ran an episode although all were on disk")

    assert C.record(out, 2, world=NoWorld()) == dict(
        recorded=2, failed=0, failures={}, out=out, split="id", task="one_step"
    )
    assert {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files} == on_disk  # nor rewrite one
    assert sorted((tmp_path / "demos").glob("episode_*.npz")) == files and len(files) == 2
    episode = W.load_episode(str(files[0]))
    T = len(episode["actions"])
    assert episode["third"].shape == (T, 224, 224, 3) and episode["seg"].shape == (T, 224, 224)
    assert (
        episode["target_object"] in episode["registry"] and episode["target_location"] in episode["registry"]
    )
    assert episode["gripper_closed"].max() == 1.0 and episode["gripper_closed"][0] == 0.0


@pytest.mark.parametrize("damage", ["truncated", "not a zip"])
def test_a_damaged_episode_file_is_an_error_that_names_it_and_is_left_alone(tmp_path, damage):
    out = str(tmp_path / "demos")
    C.record(out, 1)
    path = tmp_path / "demos" / "episode_00000.npz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"not an episode")
    damaged = path.read_bytes()
    with pytest.raises(W.UserError, match=f"^{path} is not a readable episode .*delete it"):
        W.load_episode(str(path))
    assert path.read_bytes() == damaged


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "05_rollout.py", *args],
        capture_output=True,
        text=True,
        cwd=rollout.__file__.rsplit("/", 1)[0],
        timeout=300,
    )


def test_cli_prints_one_json_line_and_writes_a_gif(tmp_path):
    gif = tmp_path / "expert.gif"
    proc = run_cli("--episodes", "2", "--split", "ood_color", "--gif", str(gif))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 2 and result["successes"] == 2 and result["split"] == "ood_color"
    assert result["ci95"][0] < 1.0 <= result["ci95"][1] + 1e-9
    assert gif.stat().st_size > 10_000


@pytest.mark.parametrize(
    "args", [("--colors", "red,chartreuse"), ("--shapes", "sphere"), ("--split", "mars")]
)
def test_cli_rejects_unknown_names_with_exit_code_2(args):
    proc = run_cli("--episodes", "1", *args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.startswith(f"error: {args[0]}")  # names the flag


def test_wilson_interval_against_the_formula():
    lo, hi = rollout.wilson_interval(40, 50)
    assert lo == pytest.approx(0.6696, abs=1e-3) and hi == pytest.approx(0.8876, abs=1e-3)
    assert rollout.wilson_interval(0, 10)[0] == 0.0


def test_two_step_task_expert_places_both_objects(world):
    for i in range(2):
        scene = tasks_lib.get("two_step").sample("id", W.episode_rng(11, i))
        assert len(scene["pairs"]) == 2 and scene["pairs"][0][1] != scene["pairs"][1][1]
        assert ", then put the" in scene["instruction"]
        result = C.run_expert(world, scene, 120)
        assert result["success"] and C.placed(world, *scene["pairs"][0])  # the first half stays done


def test_table_region_inverts_the_projection(world):
    """A pixel box around the projection of a table point covers that point (unproject vs project)."""
    for xy in [(0.5, -0.27), (0.62, 0.12), (0.38, 0.0)]:
        u, v = W.project([*xy, 0.0], world.third_view, world.third_proj)
        x1, y1, x2, y2 = rollout.table_region(
            (u - 2, v - 2, u + 2, v + 2), world.third_view, world.third_proj
        )
        assert x1 < xy[0] < x2 and y1 < xy[1] < y2
        assert x2 - x1 < 0.03 and y2 - y1 < 0.03  # 4 px is about a centimetre at this distance


# --- The egg-carton grid task (tasks/grid.py) -----------------------------------------------------
@pytest.mark.parametrize(
    "cell, target, credit",
    [
        ((1, 2), (1, 2), 1.0),  # the target cell
        ((1, 3), (1, 2), 0.5),
        ((0, 2), (1, 2), 0.5),  # side neighbours
        ((2, 1), (1, 2), 0.25),
        ((0, 3), (1, 2), 0.25),  # diagonal neighbours
        ((3, 2), (1, 2), 0.0),
        ((1, 0), (1, 2), 0.0),
        ((3, 0), (1, 2), 0.0),  # two cells away
        (None, (1, 2), 0.0),  # off the grid
    ],
)
def test_partial_credit_by_hand(cell, target, credit):
    assert grid_task.partial_credit(cell, target) == credit


def test_cells_have_names_and_table_positions():
    assert grid_task.cell_name((1, 2)) == "cell at row 2, column 3"
    assert (
        grid_task.parse_cell("cell at row 2, column 3") == (1, 2)
        and grid_task.parse_cell("blue tray") is None
    )
    assert grid_task.cell_of((0.46, 0.04)) == (1, 2)
    assert grid_task.cell_of((0.46 + 0.035, 0.04 - 0.035)) == (1, 2)  # a cube resting off-centre still counts
    assert grid_task.cell_of((0.50, -0.27)) is None  # the left tray is off the grid


@pytest.mark.parametrize("split, cells", [("id", one_step.ID_CELLS), ("ood_cell", one_step.OOD_CELLS)])
def test_grid_task_expert_places_in_the_named_free_cell(world, split, cells):
    prompts = load("02_prompts")
    for i in range(2):
        scene = tasks_lib.get("grid").sample(split, W.episode_rng(5, i))
        cell = tuple(scene["place_cell"])
        assert cell in cells and cell not in {tuple(o["cell"]) for o in scene["objects"]}
        assert scene["instruction"].endswith(grid_task.cell_name(cell))
        obs = world.reset(scene, tasks_lib.load)
        mask, _ = prompts.ground_sim(grid_task.cell_name(cell), obs["seg"], world.registry)  # the cell's box
        u, v = W.project(
            [one_step.GRID_X_M[cell[0]], one_step.GRID_Y_M[cell[1]], 0.0], world.third_view, world.third_proj
        )
        assert mask[int(v), int(u)] and 200 < mask.sum() < 1200  # around the cell centre, about one cell big
        result = C.run_expert(world, scene, 120)
        assert result["success"] and result["credit"] == 1.0
        assert grid_task.cell_of(world.body_pos(scene["target_object"])[:2]) == cell


def test_grid_task_scores_a_neighbouring_cell_with_half_credit(world, monkeypatch):
    """An expert sent one cell off (to a side neighbour) ends the episode with credit 0.5, not success."""
    scene = tasks_lib.get("grid").sample("id", W.episode_rng(5, 0))
    row, col = scene["place_cell"]
    world.reset(scene, tasks_lib.load)
    wrong = (row, col + 1) if col < 3 else (row, col - 1)  # a side neighbour: an empty OOD cell
    expert = C.expert(world)
    wrong_xy = np.array([one_step.GRID_X_M[wrong[0]], one_step.GRID_Y_M[wrong[1]]])
    monkeypatch.setattr(expert, "place_xy", lambda name: wrong_xy)
    obs = world.observe()
    for _ in range(120):
        obs = world.step(expert.act(obs))
        facts = C.episode_status(world)
        done, success, reason, credit = (facts[k] for k in ("done", "success", "reason", "credit"))
        if done:
            break
    assert done and not success and reason == "wrong_cell" and credit == 0.5


def test_a_new_world_prints_nothing_on_stdout(capfd):
    """The CLIs print one JSON line; pybullet_utils' BulletClient would add "argv[0]=" on connecting."""
    capfd.readouterr()
    W.World()
    assert capfd.readouterr().out == ""


@pytest.mark.parametrize("task", ["one_step", "grid", "pick", "hook"])
def test_an_idle_arm_times_out_with_a_reason_on_every_task(world, task):
    """A timeout is classified (here: the gripper never closed) on every task,
    the grid's named cell included."""
    world.reset(tasks_lib.get(task).sample("id", W.episode_rng(0, 0)), tasks_lib.load)
    for _ in range(3):
        world.step([0.0, 0.0, 0.0, 0.0])
    assert C.episode_status(world)["done"] is False and C.timeout_reason(world) == "timeout"
    for _ in range(4):  # closing on air above the objects: a missed grasp
        world.step([0.0, 0.0, 0.0, 1.0])
    assert C.timeout_reason(world) == "missed_grasp"


# --- The pick task: the paper's coloured-egg protocol (tasks/pick.py) --------------------------------
@pytest.mark.parametrize("split", ["id", "ood_color", "ood_position"])
def test_pick_expert_solves_every_split(world, split):
    """>= 95% on every split (50/50 each with --episodes 50; here 5 episodes to stay fast)."""
    scenes = [tasks_lib.get("pick").sample(split, W.episode_rng(3, i)) for i in range(5)]
    wins = [C.run_expert(world, scene, 60)["success"] for scene in scenes]
    assert sum(wins) >= 5 * 0.95


def test_pick_splits_follow_the_egg_protocol():
    for i in range(20):
        for split, colors, cells in (
            ("id", pick_task.PICK_COLORS, pick_task.PICK_CELLS),
            ("ood_color", ("purple", "green"), pick_task.PICK_CELLS),
            ("ood_position", pick_task.PICK_COLORS, pick_task.PICK_OOD_CELLS),
        ):
            scene = tasks_lib.get("pick").sample(split, W.episode_rng(0, i))
            target = next(o for o in scene["objects"] if o["name"] == scene["target_object"])
            assert target["color"] in colors and all(tuple(o["cell"]) in cells for o in scene["objects"])
            assert scene["containers"] == [] and scene["pairs"] == [[scene["target_object"], None]]
    assert len(pick_task.PICK_CELLS) == 4 and len(pick_task.PICK_OOD_CELLS) == 12


def lift(world, name, z_m, grasped=True):
    """Put one body at height z_m above its place (a hand-made state for the success rule)."""
    x, y, _ = world.body_pos(name)
    import pybullet

    pybullet.resetBasePositionAndOrientation(
        world.registry[name], [x, y, z_m], [0, 0, 0, 1], physicsClientId=world.client
    )
    if z_m > W.LIFTED_ABOVE_M:
        world.lifted.add(name)


@pytest.mark.parametrize(
    "case, expected",
    [
        ("right_held_high", (True, True, "success")),
        ("wrong_lifted", (True, False, "wrong_object")),
        ("right_held_too_low", (False, False, "")),
        ("right_dropped", "dropped"),
    ],
)
def test_pick_success_rule_on_hand_made_cases(world, monkeypatch, case, expected):
    scene = tasks_lib.get("pick").sample("id", W.episode_rng(1, 0))
    world.reset(scene, tasks_lib.load)
    target = scene["target_object"]
    other = next(o["name"] for o in scene["objects"] if o["name"] != target)
    held = {"right_held_high": True, "right_held_too_low": True}.get(case, False)
    monkeypatch.setattr(C, "touching", lambda w, name: held and name == target)  # the fingers on the target
    if case == "right_held_high":
        lift(world, target, 0.14)
    elif case == "wrong_lifted":
        lift(world, other, 0.14)
    elif case == "right_held_too_low":
        lift(world, target, 0.08)  # off the table, but under HELD_ABOVE_M
    else:  # lifted once, then let go: resting on the table, untouched
        world.lifted.add(target)
        world.closings = 1
    if expected == "dropped":
        assert C.episode_status(world)["done"] is False and C.timeout_reason(world) == "dropped"
    else:
        assert dsr(C.episode_status(world)) == expected


def test_views_are_rendered_on_first_read_and_only_for_the_current_step(world):
    obs = world.reset(tasks_lib.get("one_step").sample("id", W.episode_rng(0, 0)), tasks_lib.load)
    assert "third" not in obs and obs["gripper_closed"] == 0.0  # the state is there, the views not yet
    assert obs["third"].shape == (224, 224, 3) and obs["wrist"].shape == (224, 224, 3) and "seg" in obs
    stale = world.step([0.0, 0.0, 0.0, 0.0])
    world.step([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(KeyError, match="before the next step"):
        stale["third"]  # rendering it now would show a later step
    with pytest.raises(KeyError):
        obs["no such key"]
