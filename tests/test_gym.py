"""Tests of tasks/env.py, every registered task as a gymnasium.Env: Gymnasium's own check_env for every
id; reset's seeding (reset(seed=s) is episode 0 of seed s, reset() the next, replayed exactly); the scenes
05_rollout.py builds for the same seed and episodes; the observations 05_rollout's closed loop hands its
agent, step by step; a split the task does not have; reward, termination, truncation, render and close.

Every step of an Env renders both cameras (~13 ms a frame): the episodes here are a few dozen steps."""

import copy
import warnings

import gymnasium
import numpy as np
import pybullet
import pytest
from conftest import load
from gymnasium.utils.env_checker import check_env

env_lib = load("tasks.env")
rollout = load("05_rollout")
W = load("00_world")

TASKS = env_lib.task_names()
STATE_KEYS = ("ee_pos", "gripper_closed", "finger_width_m")


def make(task, **kwargs):
    return gymnasium.make(env_lib.gym_id(task), **kwargs)


# --- Gymnasium's own checker, for every registered id ----------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_check_env_passes_without_a_warning(task):
    env = make(task, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # the raw Env, as check_env asks; its spec still comes from gymnasium.make
    env.close()
    # ResourceWarning: 00_world's low_poly_panda_urdf reads files with open().read(), once per World
    complaints = [str(w.message) for w in caught if not issubclass(w.category, ResourceWarning)]
    assert complaints == []


def test_every_task_is_registered_under_its_id():
    ids = [env_lib.gym_id(task) for task in TASKS]
    assert ids[:2] == ["vp_vla/OneStep-v0", "vp_vla/TwoStep-v0"] and "vp_vla/Sort-v0" in ids
    for task, env_id in zip(TASKS, ids):
        assert gymnasium.spec(env_id).kwargs == {"task": task}
    env = gymnasium.make("tasks.env:vp_vla/Sort-v0")  # Gymnasium's "module:id" form imports the module itself
    assert env.unwrapped.task == "sort"
    env.close()


def test_a_split_the_task_does_not_have_is_a_clear_error():
    with pytest.raises(
        W.UserError,
        match=r"^split must be one of id, ood_object, ood_position "
        r"\(the splits of task sort\), got 'ood_cell'$",
    ):
        make("sort", split="ood_cell")


# --- Seeding: reset(seed=s) is episode 0 of seed s, reset() the next one ----------------------------------
def test_reset_seed_replays_an_episode_exactly_after_another():
    """The same seed and actions give the same observations, also right after an episode in which the hand
    pushed a cube over the table (pybullet keeps some contact state across World.reset: why a seeded reset
    builds a new world; in a reused world this replay differs from step 14 on). reset(): the next episode."""
    env, forward_and_down = make("one_step"), np.array([0.01, 0.0, -0.02, 0.0], np.float32)
    runs = []
    for _ in range(2):
        observations = [env.reset(seed=5)[0]]
        for _ in range(18):  # the hand reaches the table at step 12 and pushes the pink cube from step 14
            observations.append(env.step(forward_and_down)[0])
        runs.append((observations, copy.deepcopy(env.unwrapped.scene)))
    (first, first_scene), (again, again_scene) = runs
    assert first_scene == again_scene
    for a, b in zip(first, again):
        assert all(np.array_equal(a[key], b[key]) for key in a)
    assert first[-1]["ee_pos"][2] < 0.03  # the replay did reach the table
    env.reset()
    assert env.unwrapped.episode == 1 and env.unwrapped.scene != first_scene
    env.reset(seed=8)
    assert env.unwrapped.episode == 0 and env.unwrapped.scene != first_scene
    env.close()


# --- The same scenes as 05_rollout.py --seed s, episode by episode ----------------------------------------
class SceneRecorder(W.World):
    """A World that keeps each scene 05_rollout's evaluation builds in it."""

    def __init__(self):
        super().__init__()
        self.scenes = []

    def reset(self, scene, load):
        self.scenes.append(copy.deepcopy(scene))
        return super().reset(scene, load)


@pytest.mark.parametrize(
    "task, split, seed",
    [(task, "id", 3) for task in TASKS]
    + [("sort", "ood_object", 5), ("grid", "ood_cell", 2), ("pick", "ood_color", 0)],
)
def test_reset_builds_the_scenes_of_05_rollout(task, split, seed):
    world = SceneRecorder()
    cfg = rollout.Config(task=task, split=split, episodes=3, seed=seed, max_steps=1)  # 1 step: scenes only
    rollout.evaluate(cfg, rollout.ExpertAgent(), world=world)
    env = make(task, split=split)
    env_scenes = []
    for episode in range(3):
        env.reset(seed=seed if episode == 0 else None)
        env_scenes.append(env.unwrapped.scene)
    env.close()
    assert env_scenes == world.scenes
    assert len({s["instruction"] + str(s["objects"]) for s in env_scenes}) == 3  # three different episodes


# --- The same observations as 05_rollout's closed loop feeds its agent -----------------------------------
class ObservationSpy:
    """05_rollout's expert agent, keeping what run_episode hands it (the agent's view of each step) and the
    actions it answers, episode by episode."""

    name = "expert"

    def __init__(self):
        self.expert, self.episodes = rollout.ExpertAgent(), []

    def reset(self, world):
        self.expert.reset(world)
        self.episodes.append(([], []))

    def act(self, obs):
        seen, actions = self.episodes[-1]
        seen.append({key: copy.deepcopy(obs[key]) for key in ("third", "wrist", *STATE_KEYS)})
        action, info = self.expert.act(obs)
        actions.append(action)
        return action, info


@pytest.mark.parametrize("task, max_steps", [("one_step", 16), ("hook", 8)])
def test_env_observations_are_what_the_closed_loop_feeds_its_agent(task, max_steps):
    """Two episodes of 05_rollout (run_episode in one World), then the same actions through the Env: at every
    step the agent was handed, the Env's observation has the same images, hand position and gripper."""
    spy = ObservationSpy()
    cfg = rollout.Config(task=task, episodes=2, seed=4, max_steps=max_steps)
    rollout.evaluate(cfg, spy, world=W.World())
    env = make(task, max_steps=max_steps)
    assert set(env.observation_space.spaces) == {"third", "wrist", *STATE_KEYS}
    for episode, (seen, actions) in enumerate(spy.episodes):
        obs, _ = env.reset(seed=cfg.seed if episode == 0 else None)
        for step, (agent_obs, action) in enumerate(zip(seen, actions)):
            assert set(obs) == set(agent_obs)
            for key in obs:
                assert np.array_equal(obs[key], agent_obs[key]), (episode, step, key)
            assert obs in env.observation_space
            obs, _, terminated, truncated, _ = env.step(action)
        assert truncated or terminated  # the Env's episode ends where 05_rollout's did
    assert any(o["gripper_closed"] == 1.0 for seen, _ in spy.episodes for o in seen)  # a grasp was compared
    env.close()


# --- Reward, termination, truncation, render, close -------------------------------------------------------
def test_an_expert_episode_terminates_with_reward_one_and_the_facts_in_info():
    env = make("pick", render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    # the facts of the task's evaluate (tasks/base.py), its own included (pick: the cube's height, touching)
    assert info == {
        "done": False,
        "success": False,
        "reason": "",
        "credit": 0.0,
        "height_m": info["height_m"],
        "touching": False,
        "instruction": env.unwrapped.scene["instruction"],
    }
    expert, rewards = env_lib.expert(env.unwrapped.world), []
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        rewards.append(reward)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["success"] and info["reason"] == "success"
    assert rewards[-1] == 1.0 and sum(rewards) == 1.0  # a sparse reward: the task's credit, once, at the end
    assert np.array_equal(env.render(), obs["third"])
    client = env.unwrapped.world.client
    env.close()
    assert pybullet.getConnectionInfo(client)["isConnected"] == 0
    env.close()  # a second close is allowed


def test_the_step_budget_truncates_with_the_timeout_reason():
    env = make("two_step", max_steps=2)  # two pairs: a budget of 4 control steps, as 05_rollout's run_episode
    env.reset(seed=0)
    steps = [env.step(np.zeros(4, np.float32)) for _ in range(4)]
    ends = [(terminated, truncated) for _, _, terminated, truncated, _ in steps]
    assert ends == [(False, False)] * 3 + [(False, True)]
    assert [info["reason"] for *_, info in steps] == ["", "", "", "timeout"]  # never grasped: "timeout"
    assert env.unwrapped.world.t == 4
    env.close()
