"""tasks/common.py: what every task file is scored with, and one expert episode.

A task's own rule (its `status`) says when its goal is reached; the failures below can end any task first: an
object off the table, another object lifted than the instruction named, the arm pinned against something.
At a timeout, timeout_reason names what went wrong (a missed grasp, a drop). run_expert plays the scene's
task's scripted expert for one episode: 00_world records demos with it, 05_rollout scores it as a baseline.
planner_event names the event the scene's task needs (02_prompts annotates with it, 05_rollout runs with it).
"""
import importlib

import numpy as np

world_lib = importlib.import_module("00_world")

RESTING_BELOW_M = 0.06  # an object's centre this low rests on the table or a tray's floor (a cube's: 2.25 cm)
ARM_STUCK_M = 0.08  # commanded and measured hand this far apart: the hand is pinned against something

# episode_status asks the failures every task shares (dropped_off_table, wrong_object: another object lifted,
# arm_stuck), then the task's rule (wrong_container, ...; --user-box: wrong_region): done, success, reason, credit.
SUCCESS, NOT_DONE = (True, True, "success", 1.0), (False, False, "", 0.0)

def touching(world, name):
    return bool(world.pb.getContactPoints(world.robot, world.registry[name]))  # a finger or the hand on the body

def placed(world, obj_name, tray_name):
    """Resting in the tray (or, with tray None, anywhere low) and let go: open gripper, no finger on it."""
    obj = world.body_pos(obj_name)
    released = world.finger_width_m() > world_lib.GRIPPER_CLOSED_BELOW_M and not touching(world, obj_name)
    inside = tray_name is None or np.all(np.abs(obj[:2] - world.body_pos(tray_name)[:2]) < world_lib.TRAY_HALF_M - 0.01)
    return bool(released and inside and obj[2] < RESTING_BELOW_M)

def shared_failure(world):
    """The failures of every task, or None."""
    for obj_name, _ in world.scene["pairs"]:
        obj = world.body_pos(obj_name)
        if obj[2] < -0.05 or np.any(np.abs(obj[:2] - world_lib.TABLE_CENTRE_M) > world_lib.TABLE_HALF_M):
            return "dropped_off_table"
    if world.lifted - {obj for obj, _ in world.scene["pairs"]}:
        return "wrong_object"
    if np.linalg.norm(world.ee_pos() - world.ee_target) > ARM_STUCK_M:
        return "arm_stuck"
    return None

def region_status(world):
    """--user-box: once lifted, the target rests released in the user's table region (metres), else wrong_region."""
    (x1, y1, x2, y2), target = world.scene["user_region"], world.scene["target_object"]
    if target not in world.lifted or not placed(world, target, None):
        return NOT_DONE
    x, y, _ = world.body_pos(target)
    return SUCCESS if x1 <= x <= x2 and y1 <= y <= y2 else (True, False, "wrong_region", 0.0)

def episode_status(world):
    """(done, success, reason, credit) after a control step; credit: the egg-carton score (grid), else 1 on success."""
    if failure := shared_failure(world):
        return True, False, failure, 0.0
    if world.scene.get("user_region"):
        return region_status(world)
    return world_lib.task_module(world.scene["task"]).status(world)

def timeout_reason(world):
    """Why time ran out: the first unfinished pair's object was dropped after a lift, or never lifted (missed)."""
    trays = {c["name"] for c in world.scene["containers"]}  # a grid cell or a pick has no tray to be placed in
    pending = [obj for obj, place in world.scene["pairs"] if place not in trays or not placed(world, obj, place)]
    obj = pending[0] if pending else world.scene["target_object"]
    if obj in world.lifted and not touching(world, obj):
        return "dropped"
    if obj not in world.lifted and world.closings > 0:
        return "missed_grasp"
    return "timeout"


def planner_event(task):
    """The planner's event (01_planner.EventDetector) a task needs: its EVENT (tool use: "z_rise", the gripper stays
    closed on the tool), else "gripper". Annotation (02_prompts) and the closed loop (05_rollout) both ask here."""
    return getattr(world_lib.task_module(task), "EVENT", "gripper")


def expert(world, miss=False):  # the scripted expert of the scene's task (miss: its first grasp closes on air)
    return world_lib.task_module(world.scene["task"]).Expert(world, miss=miss)

def run_expert(world, scene, max_steps, miss=False, keep_data=True):
    """One expert episode -> dict(success, reason, steps, credit, data: the per-frame arrays a demo stores)."""
    obs, scripted = world.reset(scene), expert(world, miss=miss)
    data = {k: [] for k in ("third", "wrist", "seg", "actions", "ee_pos", "gripper_closed", "finger_width_m")}
    done, success, reason, credit = False, False, "timeout", 0.0
    for _ in range(max_steps * len(scene["pairs"])):
        action = scripted.act(obs)
        if keep_data:
            for key in data:
                data[key].append(action if key == "actions" else obs[key])
        obs = world.step(action)
        done, success, reason, credit = episode_status(world)
        if done:
            break
    if keep_data:
        data = {k: np.asarray(np.stack(v), np.int16 if k == "seg" else None) for k, v in data.items()}
    return dict(success=success, reason=reason if done else timeout_reason(world), steps=world.t, credit=credit,
                data=data if keep_data else None)
