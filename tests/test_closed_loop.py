"""Tests of the closed loop in 05_rollout.py (issue 6): the CLI with a tiny checkpoint trained here,
a random policy that cannot succeed, the planner called only at t = 0 and on gripper events, grounding
failures that end an episode with a reason, checkpoint errors, --user-box (parsing, the box that
replaces the planner's, scoring inside the user's region), and the GIF layout.

The checkpoint comes from `04_train.py --demos 2 --steps 6` run once per module; it does not pick
anything up, which is fine: these tests check the loop, not the learning (issue 6's success table does)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from conftest import ROOT, load

rollout = load("05_rollout")
W = load("00_world")
policy_lib = load("03_policy")
planner_lib = load("01_planner")
prompts_lib = load("02_prompts")

RESULT_KEYS = {"policy", "variant", "split", "episodes", "successes", "success_rate", "ci95",
               "planner_calls_per_episode", "policy_ms_per_chunk", "control_steps_per_s", "failures"}


def env():
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")


def run_rollout(*args, timeout=300):
    return subprocess.run([sys.executable, "05_rollout.py", *args], cwd=ROOT, env=env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny `full` checkpoint and the 2 demos it was trained on."""
    base = tmp_path_factory.mktemp("closed_loop")
    done = subprocess.run([sys.executable, "04_train.py", "--variant", "full", "--demos", "2", "--steps", "6",
                           "--log-every", "3", "--demos-dir", str(base / "demos"), "--out", str(base / "run")],
                          cwd=ROOT, env=env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return dict(base=base, ckpt=str(base / "run" / "policy.pt"), demos=sorted((base / "demos").glob("*.npz")))


@pytest.fixture(scope="module")
def world():
    return W.World()


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Chunks of one observation are tiny: a second thread only fights pybullet for the 2 cores
    (3x slower episodes on a busy machine). Restored for the other test files."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_agent(trained, **overrides):
    cfg = rollout.parse_config(["--policy", trained["ckpt"], *overrides.get("argv", [])])
    return rollout.make_agent(cfg)


class ExpertSystem1:
    """Stands in for a trained System 1: each "chunk" is the scripted expert's next action. With it the
    agent's loop (planner events, grounding, prompt images, chunks) must solve the task, and the
    gripper really opens and closes, so the planner has events to answer."""

    def __init__(self, world):
        self.world, self.variant, self.resolution = world, policy_lib.VARIANTS["full"], 64
        self.prompt_images = []

    def reset(self):
        self.expert = W.Expert(self.world)

    def predict_chunk(self, obs, instruction, prompt_image=None):
        self.prompt_images.append(prompt_image)
        return self.expert.act(obs)[None]  # (1, 4): one action per chunk


def debounced_gripper_changes(closed, debounce=2):
    """Independent of 01_planner: the steps where a new measured gripper state has been seen for
    `debounce` consecutive observations (a run-length view of the sequence; shorter runs are flicker)."""
    runs, start = [], 0  # (value, first step, length)
    for t in range(1, len(closed) + 1):
        if t == len(closed) or closed[t] != closed[start]:
            runs.append((closed[start], start, t - start))
            start = t
    accepted, fires = runs[0][0], []
    for value, first, length in runs[1:]:
        if value != accepted and length >= debounce:
            fires.append(first + debounce - 1)
            accepted = value
    return fires


def run_counting_planner_calls(world, scene, agent, max_steps=120):
    """One episode; returns the result, the measured gripper state of each step the agent saw, and the
    steps at which the agent invoked the planner."""
    act, closed, call_steps = agent.act, [], []

    def counting_act(obs):
        before = agent.planner_calls
        action, info = act(obs)
        closed.append(obs["gripper_closed"])
        if agent.planner_calls > before:
            call_steps.append(len(closed) - 1)
        return action, info

    agent.act = counting_act
    result = rollout.run_episode(world, scene, agent, max_steps)
    return result, closed, call_steps


# --- the CLI end to end -----------------------------------------------------------------------------
def test_cli_with_a_tiny_checkpoint_prints_the_json_line_and_writes_the_gif(trained, tmp_path):
    gif = tmp_path / "rollout.gif"
    done = run_rollout("--policy", trained["ckpt"], "--episodes", "2", "--split", "id", "--max-steps", "30",
                       "--gif", str(gif), "--gif-episodes", "1")
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])  # the last stdout line is the JSON
    assert RESULT_KEYS <= set(result)
    assert result["policy"] == trained["ckpt"] and result["variant"] == "full"  # variant from the checkpoint
    assert result["split"] == "id" and result["episodes"] == 2
    assert result["success_rate"] == result["successes"] / 2
    lo, hi = result["ci95"]
    assert 0 <= lo <= result["success_rate"] <= hi <= 1
    assert sum(result["failures"].values()) == 2 - result["successes"]
    assert result["planner_calls_per_episode"] >= 1  # t = 0 at least
    assert result["policy_ms_per_chunk"] > 0 and result["control_steps_per_s"] > 0
    # GIF: third-person | prompt image | wrist, 224 px each (the cameras' resolution) plus a 36 px caption
    with Image.open(gif) as image:
        assert image.size == (3 * 224, 224 + 36)
        assert getattr(image, "n_frames", 1) >= 1


def test_gif_frame_has_one_panel_per_view(world):
    obs = world.reset(W.sample_scene("id", W.episode_rng(0, 0)))
    prompt = np.zeros((64, 64, 3), np.uint8)  # the policy's own low-resolution copy: scaled up to 224
    with_prompt = rollout.gif_frame(obs, {"prompt_image": prompt, "phase": "1/2 pick"}, "instr")
    without = rollout.gif_frame(obs, {"prompt_image": None}, "instr")  # no_prompt and the expert
    assert with_prompt.shape == (224 + 36, 3 * 224, 3) and without.shape == (224 + 36, 2 * 224, 3)
    np.testing.assert_array_equal(with_prompt[:224, :224], obs["third"])
    np.testing.assert_array_equal(with_prompt[:224, 224:448], 0)  # the prompt panel
    np.testing.assert_array_equal(with_prompt[:224, 448:], obs["wrist"])


def test_missing_checkpoint_exits_2_saying_how_to_make_one(tmp_path):
    done = run_rollout("--policy", str(tmp_path / "none.pt"), "--episodes", "1")
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert "04_train.py" in done.stderr.strip().splitlines()[-1]


def test_incompatible_checkpoint_exits_2_saying_how_to_make_one(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert rollout.main(["--policy", str(junk), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "04_train.py" in err.strip().splitlines()[-1]


def test_incompatible_checkpoint_error_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert rollout.main(["--policy", str(junk), "--episodes", "1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# --- success must come from the learned policy --------------------------------------------------------
def test_random_weights_succeed_on_at_most_one_of_five_episodes(trained, world, tmp_path):
    episodes = [W.load_episode(str(path)) for path in trained["demos"]]
    vocab = policy_lib.Vocab.build([e["instruction"] for e in episodes])
    torch.manual_seed(123)
    policy = policy_lib.VPPolicy(policy_lib.Config(variant="full"), vocab)  # never trained
    actions = np.concatenate([e["actions"] for e in episodes])  # (T, 4)
    proprio = np.concatenate([np.column_stack([e["ee_pos"], e["gripper_closed"]]) for e in episodes])
    policy.set_normalization(actions.mean(0), actions.std(0), proprio.mean(0), proprio.std(0))
    path = str(tmp_path / "random.pt")
    policy_lib.save_checkpoint(path, policy)
    # 60 steps: the expert needs ~35, so a policy that could succeed has the time to
    cfg = rollout.parse_config(["--policy", path, "--episodes", "5", "--split", "id", "--seed", "0",
                                   "--max-steps", "60"])
    result = rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    assert result["episodes"] == 5 and result["variant"] == "full"
    assert result["successes"] <= 1, result
    assert sum(result["failures"].values()) == 5 - result["successes"]


# --- Eq. (2)-(3): the planner runs at t = 0 and on gripper events only ---------------------------------
@pytest.mark.parametrize("task", ["one_step", "two_step"])
def test_planner_is_called_at_t0_and_on_each_gripper_event_only(world, task):
    """With the expert as System 1 the gripper closes and opens for real (two-step: three events
    inside the episode); the planner calls must sit exactly at t = 0 and at the debounced changes."""
    system1 = ExpertSystem1(world)
    agent = rollout.VPVLAAgent(system1)
    scene = W.sample_scene("id", W.episode_rng(0, 1), task=task)
    result, closed, call_steps = run_counting_planner_calls(world, scene, agent)
    events = debounced_gripper_changes(closed)
    assert result["success"], result["reason"]  # the loop itself loses nothing the expert does right
    assert len(events) == (1 if task == "one_step" else 3)  # the final release ends the episode first
    assert call_steps == [0] + events
    assert agent.planner.calls == agent.planner_calls == len(call_steps)
    # every chunk got a prompt image drawn at the policy's resolution
    assert all(p is not None and p.shape == (64, 64, 3) for p in system1.prompt_images)


def test_planner_calls_follow_gripper_events_with_the_tiny_policy(trained, world):
    agent = tiny_agent(trained)
    scene = W.sample_scene("id", W.episode_rng(0, 0))
    _, closed, call_steps = run_counting_planner_calls(world, scene, agent, max_steps=60)
    events = debounced_gripper_changes(closed)
    assert call_steps[0] == 0
    if agent.planner.current.done:  # after the last subtask the planner stays silent
        assert call_steps[1:] == events[:len(call_steps) - 1]
    else:
        assert call_steps[1:] == events


def test_debounced_gripper_changes_oracle():
    assert debounced_gripper_changes([0, 0, 1, 1, 1, 0, 0]) == [3, 6]
    assert debounced_gripper_changes([0, 1, 0, 0, 1, 1]) == [5]  # a one-step flicker is not an event
    assert debounced_gripper_changes([0, 0, 0]) == []


# --- a grounder that finds nothing ends the episode with that reason --------------------------------
def test_grounding_nothing_ends_the_episode_as_grounding_failed(trained, world, monkeypatch):
    monkeypatch.setattr(rollout.prompts_lib, "ground_sim", lambda name, seg, registry: (None, 0.0))
    cfg = rollout.parse_config(["--policy", trained["ckpt"], "--episodes", "2", "--split", "id"])
    result = rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    assert result["successes"] == 0
    assert result["failures"] == {"grounding_failed": 2}


def test_instruction_naming_an_absent_object_fails_grounding_not_crashes(trained, world):
    scene = W.sample_scene("id", W.episode_rng(0, 2))
    present = {o["name"] for o in scene["objects"]}
    absent = next(f"{c} cylinder" for c in W.COLORS if f"{c} cylinder" not in present)
    scene["instruction"] = f"put the {absent} in the {scene['target_location']}"
    result = rollout.run_episode(world, scene, tiny_agent(trained), 120)
    assert not result["success"]
    assert result["reason"] == "grounding_failed" and result["steps"] == 0


# --- --user-box ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["1,2,3", "a,b,c,d", "80,80,20,20", "0,0,300,300"])
def test_bad_user_box_exits_2_with_one_line(trained, bad, capsys):
    assert rollout.main(["--policy", trained["ckpt"], "--episodes", "1", "--user-box", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--user-box" in err[0]


def test_user_box_replaces_the_planners_box(trained, world):
    scene = W.sample_scene("id", W.episode_rng(0, 3))
    obs = world.reset(scene)
    with_box, without = tiny_agent(trained, argv=["--user-box", "20,30,80,90"]), tiny_agent(trained)
    assert with_box.user_box == (20, 30, 80, 90)
    frames = {}
    for name, agent in (("user", with_box), ("planner", without)):
        agent.reset(world)
        agent.planner.step(obs["third"], obs["gripper_closed"], float(obs["ee_pos"][2]))
        pick = agent.ground(agent.planner.current, obs)
        place_subtask = agent.planner.subtasks[1]
        _, obj, loc = planner_lib.subtask_targets(place_subtask)
        place = agent.ground(planner_lib.PlannerOutput(1, place_subtask, obj, loc, True, False), obs)
        frames[name] = (pick, place)
    for frame in frames["user"]:
        assert frame["box"] == (20, 30, 80, 90)
    tray_box = prompts_lib.mask_box(obs["seg"] == world.registry[scene["target_location"]])
    assert tuple(frames["planner"][1]["box"]) == tuple(tray_box)  # without it: the grounded tray
    assert frames["user"][0]["crosshair"] == frames["planner"][0]["crosshair"]  # the object is untouched


def user_region_of(world, obs, name):
    """The table region under the pixel box of a tray, as a user drawing around it would give."""
    box = prompts_lib.mask_box(obs["seg"] == world.registry[name])
    return W.table_region(box, world.third_view, world.third_proj)


def test_user_box_scores_placement_inside_the_users_region(world):
    scene = W.sample_scene("id", W.episode_rng(0, 4))
    obs = world.reset(scene)
    scene["user_region"] = user_region_of(world, obs, scene["target_location"])
    result = rollout.run_episode(world, scene, rollout.ExpertAgent(), 60)  # the expert needs ~37 steps
    assert result["success"], result["reason"]


def test_user_box_placement_outside_the_users_region_is_no_success(world):
    scene = W.sample_scene("id", W.episode_rng(0, 4))
    obs = world.reset(scene)
    other = next(c["name"] for c in scene["containers"] if c["name"] != scene["target_location"])
    scene["user_region"] = user_region_of(world, obs, other)  # the user wants it in the other tray
    result = rollout.run_episode(world, scene, rollout.ExpertAgent(), 45)  # the expert still uses its tray
    assert not result["success"], "placed in the named tray, outside the user's box"
