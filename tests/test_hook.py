"""The tool-use task of tasks/hook.py: its expert, its rise-marked subtasks, and its success rule."""
import numpy as np
import pytest

from conftest import load

W = load("00_world")
C = load("tasks.common")
planner = load("01_planner")
hook = load("tasks.hook")


@pytest.fixture(scope="module")
def world():
    return W.World()


@pytest.mark.parametrize("split", list(hook.SPLITS))
def test_expert_solves_every_split(world, split):
    """>= 95% on every split (50/50 each with 05_rollout --episodes 50); here 4 episodes, one of them with the
    first grasp missed on purpose, which must close twice and still succeed."""
    for i in range(4):
        result = C.run_expert(world, W.sample_scene(split, W.episode_rng(5, i), task="hook"), 120, miss=i == 0,
                              keep_data=False)
        assert result["reason"] == "success", (split, i, result)
        assert world.closings == (2 if i == 0 else 1)  # the gripper closes once on the hook, and never opens again


def test_the_instruction_splits_into_one_subtask_per_rise():
    for i in range(6):
        scene = W.sample_scene("id", W.episode_rng(0, i), task="hook")
        basket, bin_name = scene["pairs"][1]
        assert planner.decompose(scene["instruction"]) == [
            "pick up the hook", f"pick up the {basket}", f"place the {basket} in the {bin_name}"]
    assert len(hook.RISES) == 3


def test_z_rise_events_fire_at_the_plans_rises_and_the_gripper_only_at_the_grasp(world, tmp_path, monkeypatch):
    """A recorded demo (the task's own seed family): the z_rise detector fires once in each of the expert's RISES
    phases, in order, and nowhere else; the gripper detector fires once, while grasping the hook, before them."""
    phases, act = [], hook.Expert.act
    monkeypatch.setattr(hook.Expert, "act", lambda self, obs: (act(self, obs), phases.append(self.phase_name))[0])
    assert W.record(str(tmp_path), 1, seed=hook.DEMO_SEED, task="hook", world=world)["recorded"] == 1
    episode = W.load_episode(str(tmp_path / "episode_00000.npz"))
    assert len(phases) == len(episode["ee_pos"]) and episode["meta"]["seed"] == hook.DEMO_SEED
    rise, grip = planner.EventDetector("z_rise"), planner.EventDetector("gripper")
    rises = [t for t, z in enumerate(episode["ee_pos"][:, 2]) if rise.update(0.0, z)]
    grips = [t for t, (closed, width) in enumerate(zip(episode["gripper_closed"], episode["finger_width_m"]))
             if grip.update(planner.gripper_phi(closed, width), 0.0)]
    assert [phases[t] for t in rises] == list(hook.RISES)
    assert len(grips) == 1 and phases[grips[0]] in ("grasp", "lift") and grips[0] < rises[0]
    assert planner.gripper_phi(1.0, episode["finger_width_m"][-1]) == planner.HOLDING  # the hook is still held


# --- The success rule on hand-made states -------------------------------------------------------------------
def put(world, name, xyz):
    world.pb.resetBasePositionAndOrientation(world.registry[name], list(xyz), [0, 0, 0, 1])

def arrange(world, case):
    """Basket and beans set down by hand (no physics step); the hook up in the air unless dropped."""
    scene = world.scene
    basket, bin_name = scene["pairs"][1]
    other = next(c["name"] for c in scene["containers"] if c["name"] != bin_name)
    x, y, _ = world.body_pos(other if case == "wrong_bin" else bin_name)
    put(world, basket, [x, y, 0.004])
    beans = [n for n in world.registry if n.startswith(basket + " bean")]
    for i, bean in enumerate(beans):
        put(world, bean, [x - 0.012 + 0.024 * (i // 2), y - 0.012 + 0.024 * (i % 2), 0.012 + hook.BEAN_RADIUS_M])
    spilled = {"one_bean_out": 1, "spilled": 2}.get(case, 0)
    for i, bean in enumerate(beans[:spilled]):  # on the table in front of the bin
        put(world, bean, [x - hook.BIN_HALF_M - 0.03, y + 0.02 * i, hook.BEAN_RADIUS_M])
    if case == "tool_dropped":  # lifted once, now lying on the table, out of the hand
        world.lifted.add("hook")
        put(world, "hook", [0.33, -0.05, hook.STEM_M])
    else:
        put(world, "hook", [0.33, y, hook.RAISED_Z_M + (0.03 if case != "hook_still_low" else -0.05)])
    world.pb.performCollisionDetection()  # contacts for the new positions

@pytest.mark.parametrize("case, expected", [
    ("delivered", (True, True, "success")),
    ("one_bean_out", (True, True, "success")),  # 3 of 4 beans: DELIVERED_FRACTION
    ("spilled", (True, False, "spilled")),
    ("wrong_bin", (True, False, "wrong_container")),
    ("tool_dropped", (True, False, "tool_dropped")),
    ("hook_still_low", (False, False, "")),  # set down, but the hook is not carried back up yet
])
def test_success_rule_on_hand_made_cases(world, case, expected):
    world.reset(W.sample_scene("id", W.episode_rng(2, 0), task="hook"))
    assert C.episode_status(world)[:3] == (False, False, "")  # the start: nothing done, nothing failed
    arrange(world, case)
    assert C.episode_status(world)[:3] == expected


def test_the_closed_loop_takes_the_tasks_event_unless_told_otherwise():
    """Tool use: the agent's planner watches the hand rising (the task's EVENT); --event gripper overrides it,
    and a task without an EVENT keeps the gripper."""
    rollout, world_lib, policy_lib = load("05_rollout"), load("00_world"), load("03_policy")
    policy = policy_lib.VPPolicy(policy_lib.Config(), policy_lib.demo_vocab())
    world = world_lib.World()
    for task, event, expected in (("hook", "", "z_rise"), ("hook", "gripper", "gripper"), ("one_step", "", "gripper")):
        agent = rollout.VPVLAAgent(policy, event=event)
        world.reset(world_lib.sample_scene("id", world_lib.episode_rng(0, 0), task=task))
        agent.reset(world)
        assert agent.planner.detector.mode == expected, (task, event)
