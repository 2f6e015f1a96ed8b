"""The world of 05_rollout.py: scenes, cameras, the expert, recording, and the CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import load

rollout = load("05_rollout")


@pytest.fixture(scope="module")
def world():
    return rollout.World()


@pytest.mark.parametrize("split", list(rollout.SPLITS))
def test_expert_succeeds_on_each_split(world, split):
    agent = rollout.ExpertAgent()
    wins = [rollout.run_episode(world, rollout.sample_scene(split, rollout.episode_rng(7, i)), agent, 120)["success"]
            for i in range(3)]
    assert all(wins)


def test_splits_keep_colours_and_cells_apart():
    for i in range(30):
        scene = rollout.sample_scene("ood_color", rollout.episode_rng(0, i))
        target = next(o for o in scene["objects"] if o["name"] == scene["target_object"])
        assert target["color"] in ("purple", "green")
        assert all(o["color"] in rollout.TRAIN_COLORS for o in scene["objects"] if o is not target)
        scene = rollout.sample_scene("ood_position", rollout.episode_rng(0, i))
        assert all(tuple(o["cell"]) in rollout.OOD_CELLS for o in scene["objects"])
        scene = rollout.sample_scene("id", rollout.episode_rng(0, i))
        assert all(tuple(o["cell"]) in rollout.ID_CELLS for o in scene["objects"])
        names = [o["color"] for o in scene["objects"]] + [c["color"] for c in scene["containers"]]
        assert len(set(names)) == 5


def test_projection_lands_on_the_object_in_the_segmentation(world):
    """Independent check of intrinsics and extrinsics: the pybullet projection of each body's centre
    is a pixel the segmentation buffer assigns to that body."""
    for i in range(3):
        obs = world.reset(rollout.sample_scene("id", rollout.episode_rng(3, i)))
        for name, body in world.registry.items():
            centre = world.body_pos(name)
            if "tray" in name:
                centre = centre + [0, 0, 0.006]  # the tray's floor, not the air above it
            u, v = rollout.project(centre, world.third_view, world.third_proj)
            assert 0 <= u < 224 and 0 <= v < 224
            assert obs["seg"][int(v), int(u)] == body, name


def test_same_seed_same_episode(world):
    agent = rollout.ExpertAgent()
    scene_a = rollout.sample_scene("id", rollout.episode_rng(5, 2))
    scene_b = rollout.sample_scene("id", rollout.episode_rng(5, 2))
    assert scene_a == scene_b
    assert scene_a != rollout.sample_scene("id", rollout.episode_rng(5, 3))
    a = rollout.run_episode(world, scene_a, agent, 120, keep_data=True)
    b = rollout.run_episode(world, scene_b, agent, 120, keep_data=True)
    assert a["success"] == b["success"] and a["steps"] == b["steps"]
    np.testing.assert_allclose(a["data"]["actions"], b["data"]["actions"], atol=1e-6)


def test_observation_and_actions_follow_the_contract(world):
    obs = world.reset(rollout.sample_scene("id", rollout.episode_rng(0, 0)))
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
    cfg = rollout.Config(episodes=2, out=str(tmp_path / "demos"))
    assert rollout.record(cfg) == 2
    assert rollout.record(cfg) == 2  # resuming with everything on disk records nothing new
    files = sorted((tmp_path / "demos").glob("episode_*.npz"))
    assert len(files) == 2
    episode = rollout.load_episode(str(files[0]))
    T = len(episode["actions"])
    assert episode["third"].shape == (T, 224, 224, 3) and episode["seg"].shape == (T, 224, 224)
    assert episode["target_object"] in episode["registry"] and episode["target_location"] in episode["registry"]
    assert episode["gripper_closed"].max() == 1.0 and episode["gripper_closed"][0] == 0.0


def run_cli(*args):
    return subprocess.run([sys.executable, "05_rollout.py", *args], capture_output=True, text=True,
                          cwd=rollout.__file__.rsplit("/", 1)[0], timeout=300)


def test_cli_prints_one_json_line_and_writes_a_gif(tmp_path):
    gif = tmp_path / "expert.gif"
    proc = run_cli("--episodes", "2", "--split", "ood_color", "--gif", str(gif))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 2 and result["successes"] == 2 and result["split"] == "ood_color"
    assert result["ci95"][0] < 1.0 <= result["ci95"][1] + 1e-9
    assert gif.stat().st_size > 10_000


@pytest.mark.parametrize("args", [("--colors", "red,chartreuse"), ("--shapes", "sphere"), ("--split", "mars")])
def test_cli_rejects_unknown_names_with_exit_code_2(args):
    proc = run_cli("--episodes", "1", *args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "known" in proc.stderr


def test_wilson_interval_against_the_formula():
    lo, hi = rollout.wilson_interval(40, 50)
    assert lo == pytest.approx(0.6696, abs=1e-3) and hi == pytest.approx(0.8876, abs=1e-3)
    assert rollout.wilson_interval(0, 10)[0] == 0.0


def test_two_step_task_expert_places_both_objects(world):
    agent = rollout.ExpertAgent()
    for i in range(2):
        scene = rollout.sample_scene("id", rollout.episode_rng(11, i), task="two_step")
        assert len(scene["pairs"]) == 2 and scene["pairs"][0][1] != scene["pairs"][1][1]
        assert ", then put the" in scene["instruction"]
        result = rollout.run_episode(world, scene, agent, 120)
        assert result["success"] and result["first_half"]


def test_table_region_inverts_the_projection(world):
    """A pixel box around the projection of a table point covers that point (unproject vs project)."""
    for xy in [(0.5, -0.27), (0.62, 0.12), (0.38, 0.0)]:
        u, v = rollout.project([*xy, 0.0], world.third_view, world.third_proj)
        x1, y1, x2, y2 = rollout.table_region((u - 2, v - 2, u + 2, v + 2), world.third_view, world.third_proj)
        assert x1 < xy[0] < x2 and y1 < xy[1] < y2
        assert x2 - x1 < 0.03 and y2 - y1 < 0.03  # 4 px is about a centimetre at this distance


# --- The egg-carton grid task (issue 7) -----------------------------------------------------------
@pytest.mark.parametrize("cell, target, credit", [
    ((1, 2), (1, 2), 1.0),  # the target cell
    ((1, 3), (1, 2), 0.5), ((0, 2), (1, 2), 0.5),  # side neighbours
    ((2, 1), (1, 2), 0.25), ((0, 3), (1, 2), 0.25),  # diagonal neighbours
    ((3, 2), (1, 2), 0.0), ((1, 0), (1, 2), 0.0), ((3, 0), (1, 2), 0.0),  # two cells away
    (None, (1, 2), 0.0),  # off the grid
])
def test_partial_credit_by_hand(cell, target, credit):
    assert rollout.partial_credit(cell, target) == credit


def test_cells_have_names_and_table_positions():
    assert rollout.cell_name((1, 2)) == "cell at row 2, column 3"
    assert rollout.parse_cell("cell at row 2, column 3") == (1, 2) and rollout.parse_cell("blue tray") is None
    assert rollout.cell_of((0.46, 0.04)) == (1, 2)
    assert rollout.cell_of((0.46 + 0.035, 0.04 - 0.035)) == (1, 2)  # a cube resting off-centre still counts
    assert rollout.cell_of((0.50, -0.27)) is None  # the left tray is off the grid


@pytest.mark.parametrize("split, cells", [("id", rollout.ID_CELLS), ("ood_cell", rollout.OOD_CELLS)])
def test_grid_task_expert_places_in_the_named_free_cell(world, split, cells):
    prompts = load("02_prompts")
    agent = rollout.ExpertAgent()
    for i in range(2):
        scene = rollout.sample_scene(split, rollout.episode_rng(5, i), task="grid")
        cell = tuple(scene["place_cell"])
        assert cell in cells and cell not in {tuple(o["cell"]) for o in scene["objects"]}
        assert scene["instruction"].endswith(rollout.cell_name(cell))
        obs = world.reset(scene)
        mask, _ = prompts.ground_sim(rollout.cell_name(cell), obs["seg"], world.registry)  # the cell's box
        u, v = rollout.project([rollout.GRID_X_M[cell[0]], rollout.GRID_Y_M[cell[1]], 0.0],
                               world.third_view, world.third_proj)
        assert mask[int(v), int(u)] and 200 < mask.sum() < 1200  # around the cell centre, about one cell big
        result = rollout.run_episode(world, scene, agent, 120)
        assert result["success"] and result["credit"] == 1.0
        assert rollout.cell_of(world.body_pos(scene["target_object"])[:2]) == cell


def test_grid_task_scores_a_neighbouring_cell_with_half_credit(world, monkeypatch):
    """An expert sent one cell off (to a side neighbour) ends the episode with credit 0.5, not success."""
    scene = rollout.sample_scene("id", rollout.episode_rng(5, 0), task="grid")
    row, col = scene["place_cell"]
    world.reset(scene)
    wrong = (row, col + 1) if col < 3 else (row, col - 1)  # a side neighbour: an empty OOD cell
    expert = rollout.Expert(world)
    monkeypatch.setattr(world, "place_pos", lambda name: np.array([rollout.GRID_X_M[wrong[0]], rollout.GRID_Y_M[wrong[1]], 0.0]))
    obs = world.observe()
    for _ in range(120):
        obs = world.step(expert.act(obs))
        done, success, reason = rollout.episode_status(world)
        if done:
            break
    assert done and not success and reason == "wrong_cell" and world.credit == 0.5
