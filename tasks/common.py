"""tasks/common.py: what every task file is scored with, one expert episode, and recording demos.

A task's own rule (its `evaluate`) says when its goal is reached; the failures below can end any task first:
an object off the table, another object lifted than the instruction named, the arm pinned against something.
episode_status asks both, in that order. At a timeout, timeout_reason names what went wrong (a missed grasp, a
drop). run_expert plays the scene's task's scripted expert for one episode: `record` saves demos with it
(04_train, python -m tasks record), 05_rollout scores it as a baseline.
"""

import glob
import importlib
import os
import sys

import numpy as np
from tqdm import tqdm

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
tasks = importlib.import_module("tasks")  # the registry

RESTING_BELOW_M = 0.06  # an object's centre this low rests on the table or a tray's floor (a cube's: 2.25 cm)
ARM_STUCK_M = 0.08  # commanded and measured hand this far apart: the hand is pinned against something

# episode_status asks the failures every task shares (dropped_off_table, wrong_object: another object lifted,
# arm_stuck), then the task's rule (wrong_container, ...; --user-box: wrong_region): base.facts's dict.


def touching(world, name):
    return bool(
        world.pb.getContactPoints(world.robot, world.registry[name])
    )  # a finger or the hand on the body


def placed(world, obj_name, tray_name):
    """Resting in the tray (or, with tray None, anywhere low) and let go: open gripper, no finger on it."""
    obj = world.body_pos(obj_name)
    released = world.finger_width_m() > world_lib.GRIPPER_CLOSED_BELOW_M and not touching(world, obj_name)
    inside = tray_name is None or np.all(
        np.abs(obj[:2] - world.body_pos(tray_name)[:2]) < world_lib.TRAY_HALF_M - 0.01
    )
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
    """--user-box: once lifted, the target rests released in the user's table region (metres), else
    wrong_region."""
    (x1, y1, x2, y2), target = world.scene["user_region"], world.scene["target_object"]
    if target not in world.lifted or not placed(world, target, None):
        return base.facts()
    x, y, _ = world.body_pos(target)
    inside = bool(x1 <= x <= x2 and y1 <= y <= y2)
    return base.facts(success=inside, done=True, reason="success" if inside else "wrong_region")


def episode_status(world):
    """The facts after a control step (base.facts: success, done, reason, credit and the task's own): a shared
    failure first, then --user-box's region, else the task's evaluate."""
    if failure := shared_failure(world):
        return base.facts(done=True, reason=failure)
    if world.scene.get("user_region"):
        return region_status(world)
    return tasks.get(world.scene["task"]).evaluate(world)


def placed_in_trays(world):
    """The rule of the tray tasks (one_step, two_step, sort): every pair's object resting released in its own
    tray: success; released in another tray: wrong_container. Facts: placed, how many pairs are done."""
    trays = [c["name"] for c in world.scene["containers"]]
    done = [placed(world, *pair) for pair in world.scene["pairs"]]
    for obj_name, tray_name in world.scene["pairs"]:
        if any(placed(world, obj_name, t) for t in trays if t != tray_name):
            return base.facts(done=True, reason="wrong_container", placed=sum(done))
    return base.facts(success=all(done), placed=sum(done))


def timeout_reason(world):
    """Why time ran out: the first unfinished pair's object was dropped after a lift, or never lifted
    (missed)."""
    trays = {
        c["name"] for c in world.scene["containers"]
    }  # a grid cell or a pick has no tray to be placed in
    pending = [
        obj for obj, place in world.scene["pairs"] if place not in trays or not placed(world, obj, place)
    ]
    obj = pending[0] if pending else world.scene["target_object"]
    if obj in world.lifted and not touching(world, obj):
        return "dropped"
    if obj not in world.lifted and world.closings > 0:
        # a task may tell a close on the object from one elsewhere (pnp: missed_target); else missed_grasp
        return getattr(tasks.get(world.scene["task"]), "missed_reason", lambda world: "missed_grasp")(world)
    return "timeout"


def planner_event(task):
    """The planner's event (01_planner.EventDetector) a task declares (tool use: "z_rise", the gripper stays
    closed on the tool). Annotation (02_prompts) and the closed loop (05_rollout) both ask here."""
    return tasks.get(task).TASK.planner_event


def planner_knowledge(task):
    """The world knowledge a task gives its planner (sort: the categories and their bins), else {}."""
    return tasks.get(task).TASK.knowledge


# --- One expert episode, and recording demonstrations ----------------------------------------------
def expert(
    world, miss=False
):  # the scripted expert of the scene's task (miss: its first grasp closes on air)
    return tasks.get(world.scene["task"]).Expert(world, miss=miss)


def run_expert(world, scene, max_steps, miss=False, keep_data=True):
    """One expert episode -> dict(success, reason, steps, credit, data: the per-frame arrays a demo
    stores)."""
    obs = world.reset(scene, tasks.load)
    scripted = expert(world, miss=miss)
    data = {k: [] for k in ("third", "wrist", "seg", "actions", "ee_pos", "gripper_closed", "finger_width_m")}
    verdict = base.facts(reason="timeout")
    for _ in range(max_steps * len(scene["pairs"])):
        action = scripted.act(obs)
        if keep_data:
            for key in data:
                data[key].append(action if key == "actions" else obs[key])
        obs = world.step(action)
        verdict = episode_status(world)
        if verdict["done"]:
            break
    if keep_data:
        data = {k: np.asarray(np.stack(v), np.int16 if k == "seg" else None) for k, v in data.items()}
    reason = verdict["reason"] if verdict["done"] else timeout_reason(world)
    return dict(
        success=verdict["success"],
        reason=reason,
        steps=world.t,
        credit=verdict["credit"],
        data=data if keep_data else None,
    )


def record(
    out,
    episodes,
    seed=world_lib.DEMO_SEED,
    split="id",
    task="one_step",
    max_steps=120,
    miss_fraction=0.0,
    max_failures=None,
    world=None,
):
    """Record successful expert episodes into `out`; episodes already on disk are kept (resume). Episode i
    misses its first grasp on purpose when its own draw falls under miss_fraction. Gives up (UserError) after
    max_failures."""
    if seed < world_lib.DEMO_SEED:
        raise world_lib.UserError(
            f"demo seeds start at {world_lib.DEMO_SEED} (evaluation uses the seeds below); got --seed {seed}"
        )
    os.makedirs(out, exist_ok=True)
    world, attempt, failures = world or world_lib.World(), 0, {}
    saved = len(glob.glob(os.path.join(out, "episode_*.npz")))
    max_failures = max(10, episodes) if max_failures is None else max_failures
    with tqdm(
        total=episodes, initial=min(saved, episodes), desc="recording", file=sys.stderr, disable=None
    ) as bar:
        while saved < episodes:
            path = os.path.join(out, f"episode_{attempt:05d}.npz")
            rng, attempt = world_lib.episode_rng(seed, attempt), attempt + 1
            if os.path.exists(path):
                continue
            scene = tasks.get(task).sample(split, rng)
            miss = bool(np.random.default_rng([seed, attempt - 1, 7]).random() < miss_fraction)
            result = run_expert(world, scene, max_steps, miss=miss)
            if not result["success"]:  # train on successes only
                failures[result["reason"]] = failures.get(result["reason"], 0) + 1
                if sum(failures.values()) >= max_failures:
                    raise world_lib.UserError(
                        f"the expert failed {sum(failures.values())} times ({failures}) "
                        f"after {saved} saved episodes; giving up (task {task}, "
                        f"split {split})"
                    )
                continue
            meta = dict(
                split=split, seed=seed, episode=attempt - 1, steps=result["steps"], missed_on_purpose=miss
            )
            world_lib.save_episode(path, result["data"], scene, dict(world.registry), meta)
            saved += 1
            bar.update(1)
    return dict(
        recorded=saved, failed=sum(failures.values()), failures=failures, out=out, split=split, task=task
    )
