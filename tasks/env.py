"""tasks/env.py: every registered task as a Gymnasium environment: a policy written for the field runs here.

Gymnasium's Env is the environment contract of the field (panda-gym, ManiSkill and LeRobot's simulated
environments speak it): reset(seed) -> (obs, info), step(action) -> (obs, reward, terminated, truncated,
info), declared observation and action spaces, render(). Importing this file registers each task of the
registry (tasks/__init__.py: TASKS) under its id, vp_vla/<CamelCaseName>-v0:

    import gymnasium, tasks.env
    env = gymnasium.make("vp_vla/Sort-v0", split="ood_object", render_mode="rgb_array")
    obs, info = env.reset(seed=0)       # the scene of `05_rollout.py --task sort --split ood_object --seed 0`
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Gymnasium's "module:id" form needs no import first: gymnasium.make("tasks.env:vp_vla/Sort-v0").

One episode, as 05_rollout.py's evaluation runs it (run_episode):

    reset(seed=s)  episode 0 of seed s: 00_world.episode_rng(s, 0) -> the task's scene -> World.reset
    reset()        the next episode of the same seed (1, 2, ...), as 05_rollout's loop over --episodes
    step(action)   World.step -> the task's evaluate facts (info) -> reward = credit, terminated = done;
                   truncated after max_steps control steps per (object, place) pair, 05_rollout's --max-steps

The observation holds what 05_rollout's closed loop hands its agent (00_world.Observation), under the same
names, so our policy reads an Env observation as it reads the world's. Two keys stay out: "seg", the
simulator's segmentation buffer (privileged: only the "sim" grounder reads it), and the instruction, which is
text and goes in info. Warning: each observation renders both cameras (~13 ms a frame), where 00_world renders
a view only when it is read; an Env observation must carry its images.
"""

import importlib

import gymnasium
import numpy as np
from gymnasium import spaces

world_lib = importlib.import_module("00_world")
tasks = importlib.import_module("tasks")  # the registry and each task's contract (tasks/base.py)
common = importlib.import_module("tasks.common")  # the shared failures, the timeout's reason


# --- The task layer: every call into tasks/ goes through these functions ---------------------------------
def task_names():
    """The registered tasks (tasks/__init__.py: TASKS), in the registry's order."""
    return list(tasks.TASKS)


def gym_id(task):
    """The Gymnasium id a task declares (TASK.gym_id), e.g. "vp_vla/Sort-v0"."""
    return tasks.get(task).TASK.gym_id


def task_splits(task):
    """The splits a task samples scenes for."""
    return list(tasks.get(task).TASK.splits)


def sample_scene(task, split, seed, episode):
    """Episode `episode` of seed `seed`: the scene 05_rollout.py --seed builds for that episode index."""
    return tasks.get(task).sample(split, world_lib.episode_rng(seed, episode))


def build_scene(world, scene):
    """The task loads the scene's bodies, the arm goes home: -> the first 00_world.Observation."""
    return world.reset(scene, tasks.load)


def evaluate(world):
    """The facts after a control step, as the closed loop scores it (tasks/common.episode_status: a shared
    failure first, then the task's evaluate): done, success, reason, credit and the task's own facts."""
    return common.episode_status(world)


def timeout_reason(world):
    """Why the step budget ran out (missed_grasp, dropped, timeout), as 05_rollout reports it."""
    return common.timeout_reason(world)


def expert(world):
    """The task's scripted expert for the world's current scene (.act(obs) -> action)."""
    return tasks.get(world.scene["task"]).Expert(world)


# --- The spaces -------------------------------------------------------------------------------------------
# The measured hand stays within the Panda's reach (0.855 m) of its base, above the table: a finite box, so
# that a sample of the space is a place the hand can be (check_env warns of an infinite bound).
EE_LOW_M, EE_HIGH_M = np.array([-1.0, -1.0, -0.1], np.float32), np.array([1.0, 1.0, 1.2], np.float32)
# Two fingers of 0-4 cm each (panda.urdf's joint limits); the simulated fingers press a hair past them (expert
# and random episodes of every task measured -2e-8 m and 0.0801 m), so the bounds leave a centimetre's room.
FINGER_WIDTH_LOW_M, FINGER_WIDTH_HIGH_M = -0.01, 0.09


def observation_space():
    """A Dict of the two cameras' RGB frames, the measured end effector and the gripper, named as in
    00_world.Observation. The gripper's two values are 0-d, so float(obs["gripper_closed"]) works as it does
    on the world's observation (03_policy reads it so)."""
    size = world_lib.IMAGE_SIZE
    return spaces.Dict(
        {
            "third": spaces.Box(0, 255, (size, size, 3), np.uint8),  # the fixed third-person camera
            "wrist": spaces.Box(0, 255, (size, size, 3), np.uint8),  # the camera on the hand
            "ee_pos": spaces.Box(EE_LOW_M, EE_HIGH_M, (3,), np.float32),  # metres, robot base frame
            "gripper_closed": spaces.Box(0.0, 1.0, (), np.float32),  # 1: fingers under GRIPPER_CLOSED_BELOW_M
            # float64: 00_world reports the finger opening as a Python float,
            # and the planner compares it as one
            "finger_width_m": spaces.Box(FINGER_WIDTH_LOW_M, FINGER_WIDTH_HIGH_M, (), np.float64),
        }
    )


def action_space():
    """World.step's action: an end-effector move of at most MAX_STEP_M per axis (the world clips to it), and
    the grip command (above 0.5 closes). In metres, as the expert, the demos and our policy's chunks are,
    not rescaled to [-1, 1] (gymnasium.wrappers.RescaleAction does that for a learner that wants it)."""
    step_m = world_lib.MAX_STEP_M
    return spaces.Box(
        np.array([-step_m] * 3 + [0.0], np.float32),
        np.array([step_m] * 3 + [1.0], np.float32),
        dtype=np.float32,
    )


# --- The environment --------------------------------------------------------------------------------------
class TaskEnv(gymnasium.Env):
    """One task of the registry as a gymnasium.Env. A seeded reset builds a new pybullet world and later
    resets keep it, as 05_rollout keeps one World across the episodes of a run: so, given the same actions,
    episode i of the Env is episode i of `05_rollout.py --seed s`, physics included. `world` and `scene` are
    public (the scripted expert reads the world)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # 00_world.CONTROL_HZ control steps a second

    def __init__(self, task, split="id", max_steps=120, render_mode=None):
        if task not in task_names():
            raise world_lib.UserError(f"task must be one of {', '.join(task_names())}, got {task!r}")
        if split not in task_splits(task):
            raise world_lib.UserError(
                f"split must be one of {', '.join(task_splits(task))} "
                f"(the splits of task {task}), got {split!r}"
            )
        if max_steps < 1:
            raise world_lib.UserError(f"max_steps must be >= 1, got {max_steps}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise world_lib.UserError(f"render_mode must be None or rgb_array, got {render_mode!r}")
        self.task, self.split, self.render_mode = task, split, render_mode
        self.max_steps = max_steps  # control steps per (object, place) pair: 05_rollout's --max-steps
        self.observation_space, self.action_space = observation_space(), action_space()
        self.world, self.scene, self.episode = None, None, -1  # the world is built by the first reset

    def _observation(self, world_obs):
        """00_world.Observation -> the Dict space's arrays: new arrays on every call (a caller keeps them)."""
        return {
            "third": world_obs["third"].copy(),
            "wrist": world_obs["wrist"].copy(),
            "ee_pos": np.array(world_obs["ee_pos"], np.float32),
            "gripper_closed": np.array(world_obs["gripper_closed"], np.float32),
            "finger_width_m": np.array(world_obs["finger_width_m"], np.float64),
        }

    def _info(self, facts):
        return {**facts, "instruction": self.scene["instruction"]}

    def reset(self, seed=None, options=None):
        """reset(seed=s): episode 0 of seed s. reset(): the next episode of the same seed. Never seeded:
        a seed from entropy (Gymnasium's contract), then its episodes in turn."""
        super().reset(seed=seed)  # seeds self.np_random; self.np_random_seed is s, or the entropy's seed
        if seed is not None or self.world is None:
            # A new pybullet world, as 05_rollout starts its run with one. Why not World.reset alone: pybullet
            # keeps some contact state across it, so after an episode in which the hand pushed a cube the same
            # scene steps a little differently than in a new world (tests/test_gym.py replays one).
            self.close()
            self.world, self.episode = world_lib.World(), -1
        self.episode += 1
        self.scene = sample_scene(self.task, self.split, int(self.np_random_seed), self.episode)
        world_obs = build_scene(self.world, self.scene)
        return self._observation(world_obs), self._info(evaluate(self.world))

    def step(self, action):
        world_obs = self.world.step(np.asarray(action, np.float64))
        facts = evaluate(self.world)
        budget = self.max_steps * len(self.scene["pairs"])  # 05_rollout's run_episode: per pair of the scene
        truncated = not facts["done"] and self.world.t >= budget
        if truncated:
            facts["reason"] = timeout_reason(self.world)
        reward = facts["credit"] if facts["done"] else 0.0  # 1 on success; grid: partial credit near the cell
        return self._observation(world_obs), reward, facts["done"], truncated, self._info(facts)

    def render(self):
        """rgb_array: the third-person frame of the latest step (rendered once a step, shared with the
        observation), or None without a render mode."""
        if self.render_mode is None or self.scene is None:
            return None
        return self.world.latest["third"].copy()

    def close(self):
        """Disconnect this Env's pybullet world; a second close does nothing."""
        if self.world is not None:
            self.world.pb.disconnect()
            self.world = None


# --- Registration: each task of the registry under its id ---------------------------------------------------
def register_envs():
    """Register every task of TASKS not yet registered (a task added to TASKS later: call this again)."""
    for task in task_names():
        if gym_id(task) not in gymnasium.registry:
            gymnasium.register(gym_id(task), entry_point="tasks.env:TaskEnv", kwargs={"task": task})


register_envs()
