"""The tool-use task of tasks/hook.py: its expert, its rise-marked subtasks, its success rule, the destination
bin in the camera's view, and the re-plan after a dropped hook."""

import contextlib
import json

import numpy as np
import pytest
from conftest import dsr, load

W = load("00_world")
tasks_lib = load("tasks")
C = load("tasks.common")
planner = load("01_planner")
hook = load("tasks.hook")
prompts = load("02_prompts")


@pytest.mark.parametrize("split", list(hook.SPLITS))
def test_expert_solves_every_split(world, split):
    """>= 95% on every split (50/50 each with 05_rollout --episodes 50); here 4 episodes, one of them with the
    first grasp missed on purpose, which must close twice and still succeed."""
    for i in range(4):
        scene = tasks_lib.get("hook").sample(split, W.episode_rng(5, i))
        result = C.run_expert(world, scene, 120, miss=i == 0, keep_data=False)
        assert result["reason"] == "success", (split, i, result)
        assert world.closings == (
            2 if i == 0 else 1
        )  # the gripper closes once on the hook, and never opens again


def test_the_instruction_splits_into_one_subtask_per_rise():
    for i in range(6):
        scene = tasks_lib.get("hook").sample("id", W.episode_rng(0, i))
        basket, bin_name = scene["pairs"][1]
        assert planner.decompose(scene["instruction"]) == [
            "pick up the hook",
            f"pick up the {basket}",
            f"place the {basket} in the {bin_name}",
        ]
    assert len(hook.RISES) == 3


@contextlib.contextmanager
def expert_phases():
    """Within the context, every hook Expert.act appends its phase name to the list it yields."""
    phases, act = [], hook.Expert.act
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(
            hook.Expert, "act", lambda self, obs: (act(self, obs), phases.append(self.phase_name))[0]
        )
        yield phases


@pytest.fixture(scope="module")
def demo(world, tmp_path_factory):
    """One recorded demo of the task's own seed family (00_world.record, as 04_train records them), and the
    expert's phase at each of its frames."""
    folder = tmp_path_factory.mktemp("hook_demo")
    with expert_phases() as phases:
        assert C.record(str(folder), 1, seed=hook.TASK.demo_seed, task="hook", world=world)["recorded"] == 1
    return W.load_episode(str(folder / "episode_00000.npz")), phases


@pytest.fixture(scope="module")
def miss_demo(world):
    """An expert episode whose first grasp closes on air behind the handle, rises, reopens and tries again, as
    an episode dict with its scene (what a recorded one holds), and the expert's phases."""
    scene = tasks_lib.get("hook").sample("id", W.episode_rng(5, 0))
    with expert_phases() as phases:
        result = C.run_expert(world, scene, 120, miss=True)
    assert result["success"], result["reason"]
    return dict(
        result["data"], instruction=scene["instruction"], registry=dict(world.registry), scene=scene
    ), phases


def test_z_rise_events_fire_at_the_plans_rises_and_the_gripper_only_at_the_grasp(demo):
    """A recorded demo (the task's own seed family): the z_rise detector fires once in each of the expert's
    RISES phases, in order, and nowhere else; the gripper detector fires once, while grasping the hook, before
    them."""
    episode, phases = demo
    assert len(phases) == len(episode["ee_pos"]) and episode["meta"]["seed"] == hook.TASK.demo_seed
    rise, grip = planner.EventDetector("z_rise"), planner.EventDetector("gripper")
    rises = [t for t, z in enumerate(episode["ee_pos"][:, 2]) if rise.update(0.0, z)]
    grips = [
        t
        for t, (closed, width) in enumerate(zip(episode["gripper_closed"], episode["finger_width_m"]))
        if grip.update(planner.gripper_phi(closed, width), 0.0)
    ]
    assert [phases[t] for t in rises] == list(hook.RISES)
    assert len(grips) == 1 and phases[grips[0]] in ("grasp", "lift") and grips[0] < rises[0]
    assert (
        planner.gripper_phi(1.0, episode["finger_width_m"][-1]) == planner.HOLDING
    )  # the hook is still held


# --- The annotation of a demo (02_prompts.annotate, what 04_train trains on) --------------------------------
def key_frames(frames):
    return [t for t, f in enumerate(frames) if f["key_frame"]]


def test_a_demos_key_frames_are_at_its_rises_and_its_targets_go_hook_basket_bin(demo):
    """annotate picks the z_rise event from the demo's stored scene: key frames at t = 0 and at the three
    rises, and the grounding targets (the JSON the policy learns) go: a point on the hook, a point on the
    basket once the hook is held, the destination bin's box once the basket is lifted, and never the other
    bin."""
    episode, phases = demo
    frames = prompts.annotate(episode)
    keys = key_frames(frames)
    assert keys[0] == 0 and [phases[t] for t in keys[1:]] == list(hook.RISES)
    basket, bin_name = episode["scene"]["pairs"][1]
    other_bin = next(c["name"] for c in episode["scene"]["containers"] if c["name"] != bin_name)
    mask = lambda name, t: episode["seg"][t] == episode["registry"][name]
    for t, f in enumerate(frames):
        stage = sum(t >= k for k in keys[1:3])  # 0 before the first rise, 1 after it, 2 after the second
        assert f["subtask_index"] == stage and f["target_location"] == (bin_name if stage == 2 else None), t
        assert f["target_object"] == ("hook" if stage == 0 else basket)
        if (
            stage < 2
        ):  # the crosshair on the object of the pick, inside its box where it is now (while in view)
            assert f["phase"] == "pick" and f["json"] == prompts.grounding_json(f["crosshair"], None)
            if mask(f["target_object"], t).any():
                x1, y1, x2, y2 = prompts.mask_box(mask(f["target_object"], t))
                assert x1 <= f["crosshair"][0] <= x2 and y1 <= f["crosshair"][1] <= y2, t
        else:
            assert f["phase"] == "place" and f["json"] == prompts.grounding_json(None, f["box"])
    assert frames[keys[2]]["box"] == prompts.mask_box(mask(bin_name, keys[2]))
    assert all(f["box"] != prompts.mask_box(mask(other_bin, 0)) for f in frames)


def test_a_missed_grasp_rises_too_and_the_hooks_pick_waits_for_the_real_one(miss_demo):
    """The miss demos (04_train records 10% of them): the hand closes on air, rises, reopens and grasps again.
    That first rise is a key frame that keeps "pick up the hook" (closed on nothing); the rise after the real
    grasp ends it, though the gripper read "closed" at both rises; then the basket's two subtasks as in any
    demo."""
    episode, phases = miss_demo
    frames = prompts.annotate(episode)
    keys = key_frames(frames)
    assert [phases[t] for t in keys[1:]] == ["miss lift", *hook.RISES]
    assert [frames[t]["subtask_index"] for t in keys] == [0, 0, 1, 2, 2]
    assert all(f["target_object"] == "hook" and f["phase"] == "pick" for f in frames[: keys[2]])


def test_annotate_with_gripper_events_never_moves_past_the_basket(demo):
    """event="gripper" overrides the task's: one event, at the grasp, so the prompts stay on the basket (what
    the closed loop's --event gripper does)."""
    episode, _ = demo
    frames = prompts.annotate(episode, event="gripper")
    assert len(key_frames(frames)) == 2 and frames[-1]["subtask_index"] == 1 and frames[-1]["phase"] == "pick"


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
        put(
            world,
            bean,
            [x - 0.012 + 0.024 * (i // 2), y - 0.012 + 0.024 * (i % 2), 0.012 + hook.BEAN_RADIUS_M],
        )
    spilled = {"one_bean_out": 1, "spilled": 2}.get(case, 0)
    for i, bean in enumerate(beans[:spilled]):  # on the table in front of the bin
        put(world, bean, [x - hook.BIN_HALF_M - 0.03, y + 0.02 * i, hook.BEAN_RADIUS_M])
    if case == "tool_dropped":  # lifted once, now lying on the table, out of the hand
        world.lifted.add("hook")
        put(world, "hook", [0.33, -0.05, hook.STEM_M])
    else:
        put(world, "hook", [0.33, y, hook.RAISED_Z_M + (0.03 if case != "hook_still_low" else -0.05)])
    world.pb.performCollisionDetection()  # contacts for the new positions


@pytest.mark.parametrize(
    "case, expected",
    [
        ("delivered", (True, True, "success")),
        ("one_bean_out", (True, True, "success")),  # 3 of 4 beans: DELIVERED_FRACTION
        ("spilled", (True, False, "spilled")),
        ("wrong_bin", (True, False, "wrong_container")),
        ("tool_dropped", (True, False, "tool_dropped")),
        ("hook_still_low", (False, False, "")),  # set down, but the hook is not carried back up yet
    ],
)
def test_success_rule_on_hand_made_cases(world, case, expected):
    world.reset(tasks_lib.get("hook").sample("id", W.episode_rng(2, 0)), tasks_lib.load)
    assert dsr(C.episode_status(world)) == (False, False, "")  # the start: nothing done, nothing failed
    arrange(world, case)
    assert dsr(C.episode_status(world)) == expected


def test_the_closed_loop_takes_the_tasks_event_unless_told_otherwise():
    """Tool use: the agent's planner watches the hand rising (the task's EVENT); --event gripper overrides it,
    and a task without an EVENT keeps the gripper."""
    rollout, world_lib, policy_lib = load("05_rollout"), load("00_world"), load("03_policy")
    policy = policy_lib.VPPolicy(policy_lib.Config(), policy_lib.demo_vocab())
    world = world_lib.World()
    for task, event, expected in (
        ("hook", "", "z_rise"),
        ("hook", "gripper", "gripper"),
        ("one_step", "", "gripper"),
    ):
        agent = rollout.VPVLAAgent(policy, event=event)
        world.reset(tasks_lib.get(task).sample("id", world_lib.episode_rng(0, 0)), tasks_lib.load)
        agent.reset(world)
        assert agent.planner.detector.mode == expected, (task, event)


# --- The closed loop: which event the planner watches decides where the prompts go --------------------------
class ExpertChunks:
    """Stands in for a trained `full` System 1: each chunk is the scripted expert's next action, so the arm
    really grasps the hook, lifts the basket and sets it in the bin while 05_rollout's agent runs its planner,
    grounding and prompt images around it (no training needed). .phases: the expert's phase at each chunk."""

    def __init__(self, world):
        self.world, self.variant, self.resolution = world, load("03_policy").VARIANTS["full"], 64
        self.phases = []

    def reset(self):
        self.expert = C.expert(self.world)

    def predict_chunk(self, obs, instruction, prompt_image=None):
        action = self.expert.act(obs)
        self.phases.append(self.expert.phase_name)
        return action[None]  # (1, 4): one action per chunk, so the prompt is drawn at every step


def run_loop(world, event):
    """One hook episode in the agent's loop -> (result, and at each step: the expert's phase, the planner's
    subtask index, the grounded prompts with "boxes", where the basket and the destination bin are in that
    step's image)."""
    rollout = load("05_rollout")
    scene = tasks_lib.get("hook").sample("id", W.episode_rng(0, 3))
    system1 = ExpertChunks(world)
    agent = rollout.VPVLAAgent(system1, event=event)
    ground, frames, indices = agent.ground, [], []

    def grounding_seen(
        plan, obs
    ):  # the agent's own grounding, and the boxes of the two bodies in the same image
        boxes = {name: prompts.mask_box(obs["seg"] == world.registry[name]) for name in scene["pairs"][1]}
        frames.append(dict(ground(plan, obs), boxes=boxes))
        return frames[-1]

    agent.ground, act = grounding_seen, agent.act
    agent.act = lambda obs: (act(obs), indices.append(agent.planner.index))[0]
    result = rollout.run_episode(world, scene, agent, 120)
    assert result["success"], result[
        "reason"
    ]  # the expert ignores the prompts; what it was shown is the point
    assert len(system1.phases) == len(frames) == len(indices) == result["steps"]
    return system1.phases, indices, frames, scene["pairs"][1]


def inside(xy, box):
    return box[0] <= xy[0] <= box[2] and box[1] <= xy[1] <= box[3]


def test_the_loop_with_z_rise_events_moves_the_prompt_to_the_bin_once_the_basket_is_lifted(world):
    """The task's own event (z_rise): the planner proceeds at the hook's lift and at the basket's (the
    expert's "hook lift"); before that the prompt is a crosshair, from then on the destination bin's box."""
    phases, indices, frames, (basket, bin_name) = run_loop(world, "")
    to_place = indices.index(2)
    assert phases[to_place] == "hook lift" and 0 < indices.index(1) < to_place
    assert all(f["phase"] == "pick" and f["crosshair"] is not None for f in frames[:to_place])
    for f in frames[to_place:]:
        centre = ((f["box"][0] + f["box"][2]) / 2, (f["box"][1] + f["box"][3]) / 2)
        assert f["phase"] == "place" and inside(centre, f["boxes"][bin_name])


def test_the_loop_with_gripper_events_keeps_the_prompt_on_the_basket(world):
    """--event gripper on the same scene: the only event is the grasp of the hook, so the planner moves on to
    the basket once and never again; the crosshair stays on the basket while the expert carries it to the
    bin."""
    phases, indices, frames, (basket, _) = run_loop(world, "gripper")
    assert max(indices) == 1 and phases[indices.index(1)] in ("grasp", "lift")
    assert all(f["phase"] == "pick" for f in frames)
    carried = [f for f, p in zip(frames, phases) if p in ("carry", "above bin", "lower in")]
    assert carried and all(inside(f["crosshair"], f["boxes"][basket]) for f in carried)


# --- The destination bin in the third-person camera's view --------------------------------------------------
EDGE_PX = 2  # the bin's projected corners this far inside the image: its box prompt is not cut by the edge


def bin_corners_px(world, box):
    """The eight corners of a bin (its floor and its rim) -> their (u, v) pixels in the third-person image."""
    (x, y), half, rim = box["xy"], hook.BIN_HALF_M, hook.BIN_WALL_M
    corners = [(x + sx * half, y + sy * half, z) for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, rim)]
    return np.array([W.project(c, world.third_view, world.third_proj) for c in corners])  # (8, 2)


def destination_bin(scene):
    return next(c for c in scene["containers"] if c["name"] == scene["pairs"][1][1])


@pytest.mark.parametrize("split", list(hook.SPLITS))
def test_the_destination_bin_lies_inside_the_image_in_every_scene(world, split):
    """The scene sampler alone (no physics): 1,000 scenes per split, 500 of the evaluation seeds and 500 of
    the demos' seed, and every corner of the destination bin projects at least EDGE_PX inside the image.
    Then the scene whose bin comes nearest the edge is built: the box around the bin's pixels (what the box
    prompt is drawn from) lies inside the image and inside the box of its projected corners."""
    size, nearest = W.IMAGE_SIZE, (np.inf, None)
    for seed, episode in [(s, 0) for s in range(500)] + [(hook.TASK.demo_seed, e) for e in range(500)]:
        scene = hook.sample(split, W.episode_rng(seed, episode))
        uv = bin_corners_px(world, destination_bin(scene))
        margin = min(uv.min(), size - uv.max())  # px from the nearest edge
        assert margin >= EDGE_PX, (split, seed, episode, destination_bin(scene)["xy"], uv.round(1).tolist())
        nearest = min(nearest, (margin, scene), key=lambda pair: pair[0])
    scene = nearest[1]
    obs = world.reset(scene, tasks_lib.load)
    x1, y1, x2, y2 = prompts.mask_box(obs["seg"] == world.registry[destination_bin(scene)["name"]])
    uv = bin_corners_px(world, destination_bin(scene))
    assert 0 < x1 and 0 < y1 and x2 < size - 1 and y2 < size - 1, (split, (x1, y1, x2, y2))
    assert np.all(uv.min(0) - 1 <= [x1, y1]) and np.all([x2, y2] <= uv.max(0) + 1), ((x1, y1, x2, y2), uv)


# --- A dropped hook sends the planner back to the hook ------------------------------------------------------
class DroppingChunks(ExpertChunks):
    """The expert until it lowers the basket into the bin; then the hand opens where it is and the hook falls
    (reclose: the fingers then close again on nothing, as a hook slipping out of the closed hand reads), and
    the hand rises 18 cm."""

    def __init__(self, world, reclose):
        super().__init__(world)
        self.script, self.reclose = None, reclose

    def predict_chunk(self, obs, instruction, prompt_image=None):
        if self.script is None and self.expert.phase_name == "lower in":
            shut = 1.0 if self.reclose else 0.0
            self.script = [[0, 0, 0, 0.0]] * 8 + [[0, 0, 0, shut]] * 4 + [[0, 0, 0.03, shut]] * 6
        if self.script is None:
            return super().predict_chunk(obs, instruction, prompt_image)
        self.phases.append("drop")
        return np.array([self.script.pop(0)], np.float32)


@pytest.mark.parametrize("event, reclose", [("", False), ("", True), ("gripper", False)])
def test_a_hook_dropped_while_placing_sends_the_planner_back_to_the_hook(world, event, reclose):
    """A scripted episode in 05_rollout's agent: the planner is on the basket's place (the task's z_rise
    events; with gripper events it never left the basket's pick) when the hand lets the hook fall. Its next
    call (at the rise; with gripper events at the opening) puts it back on "pick up the hook", with the
    crosshair on the hook, whether the hand stayed open or closed again on nothing."""
    rollout = load("05_rollout")
    scene = tasks_lib.get("hook").sample("id", W.episode_rng(0, 3))
    system1 = DroppingChunks(world, reclose)
    agent = rollout.VPVLAAgent(system1, event=event)
    obs = world.reset(scene, tasks_lib.load)
    agent.reset(world)
    indices, calls = [], []  # the planner's subtask at each step; the steps of the drop it was called at
    while system1.script != [] and world.t < 200:
        action, info = agent.act(obs)
        indices.append(agent.planner.index)
        if system1.phases[-1] == "drop" and info["event"]:
            calls.append(world.t)
        obs = world.step(action)
    dropped_at = system1.phases.index("drop")
    assert indices[dropped_at - 1] == (1 if event == "gripper" else 2)  # the subtask the basket goes in under
    assert C.episode_status(world)["reason"] == "tool_dropped"  # the hook really left the hand
    assert len(calls) == 1, calls  # one event: the rise (z_rise) or the opening (gripper)
    plan = agent.planner.current
    assert (plan.subtask_index, plan.subtask, plan.target_object) == (0, "pick up the hook", "hook")
    assert not plan.done, agent.planner.log
    prompt, hook_box = agent.ground(plan, obs), prompts.mask_box(obs["seg"] == world.registry["hook"])
    assert prompt["phase"] == "pick" and inside(prompt["crosshair"], hook_box)


@pytest.mark.parametrize("width_m", [0.0, -2e-8])
def test_a_hand_shut_on_nothing_at_a_rise_reads_empty_even_a_hair_under_zero(width_m):
    """Shut on nothing, the fingers measure 0 or a hair under it (the prompt writes -0.000): either way the
    stub VLM sees an empty hand at the rise and keeps the hook's pick, as after the drop above."""
    prompt = planner.completion_prompt(
        "pick up the hook, then put the red basket in the blue bin",
        "pick up the hook",
        "pick up the red basket",
        True,
        ("closed", "closed"),
        rise_m=0.06,
        finger_width_m=width_m,
    )
    answer = json.loads(planner.StubVLM()(prompt, []))
    assert (answer["decision"], answer["target_object"]) == ("continue", "hook"), prompt
