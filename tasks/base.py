"""tasks/base.py: the task contract, written once. Copy the template below to add a task.

A task is one file in tasks/ and one line in tasks/__init__.py's TASKS. Its file reads top to bottom as
ManiSkill's pick_cube.py does (_load_scene, _initialize_episode, evaluate): a declaration, then the scene,
the bodies, the expert and the success rule. With nothing else edited, the task is then recorded
(python -m tasks record --task NAME), trained on (04_train.py --demos NAME=200) and evaluated in the
closed loop (05_rollout.py --task NAME).

    \"\"\"tasks/lift.py: "lift the red cube": one cube to lift.\"\"\"
    import importlib
    world_lib = importlib.import_module("00_world")  # a task imports chapter zero, never the reverse
    base = importlib.import_module("tasks.base")
    common = importlib.import_module("tasks.common")

    TASK = base.TaskSpec(name="lift", gym_id="vp_vla/Lift-v0", splits={"id": dict(colors=("red", "blue"))},
                         templates=("lift the {obj}",), demo_seed=world_lib.DEMO_SEED + 6)

    def sample(split, rng, colors=None, shapes=None):     # -> a scene: plain data, the keys below
        ...
    def load(world, scene):                                # builds the bodies, names each in world.registry
        ...
    class Expert(base.WaypointExpert):                     # privileged positions -> waypoints
        def plan(self):
            ...
    def evaluate(world):                                   # -> named facts; see `facts` below
        return base.facts(success=..., reason=...)

A scene dict keeps the keys every chapter reads: task, split, objects, containers, pairs (object, place),
target_object, target_location, instruction. An object dict has the same keys in every task: name, color,
shape, xy, yaw (a task may add its own, such as cell). What chapter zero asks of the bodies: each is named
in world.registry and each movable one is listed in scene["objects"] (World.step records which were
lifted; tasks/common.py's shared failures watch the pairs' objects).
"""

import dataclasses
import importlib

import numpy as np

world_lib = importlib.import_module("00_world")


# --- The declaration at the top of every task file ----------------------------------------------
@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str  # the registry key (tasks/__init__.py), --task NAME everywhere
    gym_id: str  # the Gymnasium id it is registered under, e.g. "vp_vla/Sort-v0"
    splits: dict  # split name -> its pools (colours, cells, objects ...): what sample() draws from
    templates: tuple  # the instruction's phrasings
    demo_seed: int  # the scene seed of its first demo (>= 00_world.DEMO_SEED): each family its own scenes
    planner_event: str = "gripper"  # 01_planner's event (Eq. 2); "z_rise" for tool use (the hand stays shut)
    knowledge: dict = dataclasses.field(default_factory=dict)  # world knowledge its planner needs (sort: the
    #   category of every object and the bin of each category); empty for a task whose instruction says it all
    no_color_grounder: str = ""  # why 05_rollout's --grounder color (a colour word -> pixels) cannot find
    #   this task's bodies, and so refuses it; "" where a colour word singles out every named body


def facts(success=False, done=None, reason=None, credit=None, **own):
    """The dict evaluate() returns: success, done (the episode is over), reason ("" while running, "success"
    or the failure's name), credit (the grid's partial credit; else 1 on success), and the task's own."""
    done = success if done is None else done
    reason = ("success" if success else "") if reason is None else reason
    credit = float(success) if credit is None else credit
    return dict(success=bool(success), done=bool(done), reason=reason, credit=float(credit), **own)


# --- The one waypoint-following expert ------------------------------------------------------------
class WaypointExpert:
    """A scripted expert with privileged positions. plan() gives waypoints (phase name, xyz, gripper command,
    settle steps[, speed in m per step]); act() moves the commanded hand toward the current one in a straight
    line at constant speed (at most 00_world.MAX_STEP_M a step), so the actions a policy imitates are smooth,
    bounded and alike across episodes; at a waypoint it waits `settle` steps (fingers closing, a basket
    settling), then takes the next. After the last waypoint of a plan comes the next of world.scene["pairs"],
    planned afresh, until plans() plans are done.

    Until a phase named in FREEZE_AT, plan() is asked again every step (it follows the object if it moves);
    from there on the waypoints stay fixed, since the object then moves with the hand.
    miss=True: a subclass's first grasp closes on air on purpose and tries again (recorded recoveries)."""

    SETTLE_STEPS = 3  # control steps to wait while the fingers close or open
    FREEZE_AT = ("descend",)

    def __init__(self, world, miss=False):
        self.world, self.miss = world, miss
        self.pair, self.phase, self.wait, self.frozen = 0, 0, 0, None
        self.phase_name = None

    def plan(self):
        raise NotImplementedError("a task's Expert lists its waypoints in plan()")

    def plans(self):
        """How many plans an episode takes: one per (object, place) pair, unless a subclass plans it whole."""
        return len(self.world.scene["pairs"])

    def hand_goal(self, goal):
        """The hand's goal for a waypoint's xyz (hook: the waypoints place the tool's notch, not the hand)."""
        return goal

    def act(self, obs):
        waypoints = self.frozen or self.plan()
        self.phase_name, goal, grip, settle, *speed = waypoints[min(self.phase, len(waypoints) - 1)]
        speed = speed[0] if speed else world_lib.MAX_STEP_M
        if self.phase_name in self.FREEZE_AT:
            self.frozen = waypoints
        delta = np.asarray(self.hand_goal(goal)) - self.world.ee_target
        dist = np.linalg.norm(delta)
        if dist > speed:
            delta *= speed / dist
        reached = dist <= speed and self.wait >= settle
        if dist <= speed and not reached:  # at the waypoint: wait for the fingers to settle
            self.wait += 1
        if reached and self.phase < len(waypoints) - 1:
            self.phase, self.wait = self.phase + 1, 0
        elif reached and self.pair + 1 < self.plans():
            self.pair, self.phase, self.wait, self.frozen = (
                self.pair + 1,
                0,
                0,
                None,
            )  # two_step: the next pair
        return np.array([*delta, grip], dtype=np.float32)
