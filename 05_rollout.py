"""05_rollout.py: the closed loop of VP-VLA (Sec. 3, Fig. 2 of the paper) and its evaluation.

One control step, in the order this file is written:

    observation (00_world: third-person + wrist images, end effector, gripper and finger opening)
      -> System 2 planner on events only (01_planner, Eq. 2-3): subtask, object, location
      -> grounding, names -> masks (02_prompts, Eq. 4) -> crosshair / box -> prompt image I_vp
      -> System 1 policy (03_policy, Eq. 5): a chunk of K actions, executed one per step
      -> the world steps; 00_world scores the episode (success, or the reason it failed)

Evaluation runs seeded episodes of one split and prints one JSON line (success rate with its 95%
Wilson interval, the failure breakdown, planner calls and fallbacks, the grounder, chunk latency),
and writes a GIF of the first episodes. The world, the splits and the expert are chapter zero
(00_world.py). A checkpoint is never scored on the scenes it was trained on (its demo seeds).

Run it (inside the venv):
    python 05_rollout.py --policy runs/full/policy.pt --split ood_color --episodes 50 --seed 0 \
        --gif runs/full.gif
    # ground from pixels, no simulator oracle:
    python 05_rollout.py --policy runs/full/policy.pt --grounder color
    python 05_rollout.py --policy expert --task grid --split ood_cell --episodes 10 --seed 0
"""

import importlib
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
from tqdm import tqdm

from support import cli  # the command line every script shares (support/ is not part of the reading)
from support.provenance import provenance  # the code, command, seeds and checkpoint a record names

world_lib = importlib.import_module("00_world")  # the robot, the scenes, scoring, the expert (tasks/)
common_lib = importlib.import_module("tasks.common")  # the failures every task shares, the expert episode
tasks = importlib.import_module("tasks")  # the registry: each task's scenes, bodies and declaration
planner_lib = importlib.import_module("01_planner")  # System 2 (Sec. 3.2)
prompts_lib = importlib.import_module("02_prompts")  # grounding and drawing (Sec. 3.2, Eq. 4)
policy_lib = importlib.import_module("03_policy")  # System 1 (Sec. 3.3)
UserError, IMAGE_SIZE = world_lib.UserError, world_lib.IMAGE_SIZE


@dataclass
class Config:
    policy: str = "expert"
    """expert, or the path of a checkpoint written by 04_train.py"""
    split: cli.helped(str, "the scenes: a split of --task (" + tasks.splits_help() + ")") = "id"
    task: cli.choices(tasks.TASKS) = "one_step"
    """a task of tasks/__init__.py: one_step "put the red cube in the blue tray", grid (the egg-carton test,
    partial credit), sort (into the bin of its category), hook (tool use), ..."""
    episodes: int = 50
    """episodes to evaluate"""
    seed: int = 0
    """scene seed: episode i of seed s always builds the same scene; demos use seeds >= 00_world.DEMO_SEED"""
    gif: str = ""
    """write the first episodes as an animated GIF here ("" = no GIF)"""
    gif_episodes: int = 2
    """how many episodes go into the GIF (each frame costs memory)"""
    colors: cli.helped(
        str,
        "comma-separated colours of the objects, target first, overriding the split's "
        "(of " + ", ".join(world_lib.COLORS) + ")",
    ) = ""
    shapes: cli.helped(
        str,
        "comma-separated shapes of the objects (of " + ", ".join(world_lib.SHAPES) + "); unset: all cubes",
    ) = ""
    max_steps: int = 120
    """control steps per (object, tray) pair before a timeout (the expert needs ~35)"""
    gui: bool = False
    """open a pybullet window instead of rendering off-screen"""
    vlm: cli.choices(planner_lib.VLMS) = "stub"
    """System 2's VLM: stub (offline, default) | openai (any /v1/chat/completions server)"""
    base_url: str = "http://127.0.0.1:8000/v1"
    """--vlm openai: the server"""
    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """--vlm openai: the model it serves"""
    retries: int = 2
    """--vlm openai: extra attempts after a failed request, then the rule-based answer"""
    timeout_s: float = 30.0
    """--vlm openai: seconds per HTTP request; the paper measured 0.78 s per VLM call"""
    grounder: cli.choices(prompts_lib.GROUNDERS) = "sim"
    """names -> masks: sim (the segmentation buffer, exact) | color (camera pixels only)"""
    user_box: str = ""
    """x1,y1,x2,y2 third-person pixels: a user-drawn placement box replaces the planner's"""
    completion: Literal["finger", "gripper"] = "finger"
    """the stub judges a grasp by finger opening | gripper state only (blind to a grasp on air: it measures
    what the finger opening buys)"""
    event: cli.choices(planner_lib.EVENTS) | None = None
    """System 2's event (Eq. 2): gripper | z_rise (the hand rising); unset: the task's own (its EVENT)"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        at_least = cli.at_least
        cli.check(
            self,
            episodes=at_least(1),
            seed=at_least(0),
            gif_episodes=at_least(0),
            max_steps=at_least(1),
            retries=at_least(0),
            timeout_s=at_least(0.1),
        )
        cli.check(self, split=cli.one_of(list(tasks.get(self.task).TASK.splits)))  # this --task's splits


# --- The closed loop of VP-VLA (Sec. 3.2-3.3) -----------------------------------------------
class VPVLAAgent:
    """The closed loop of VP-VLA (Sec. 3): System 2 on events, grounding, prompts, System 1 chunks.

        every step:   obs -> event detector (Eq. 2) -> planner (only at t=0 and on events, Eq. 3)
        every chunk:  names -> masks (Eq. 4) -> crosshair / box -> I_vp -> policy -> K actions (Eq. 5)

    An event also drops the rest of the current chunk: the prompt has just changed (object -> tray),
    and the old chunk was planned for the old one. The planner judges a grasp by the finger opening:
    a grasp that closed on air is "continue", so the pick prompt (the crosshair) stays; reopening
    the gripper and trying again is System 1's job, learned from the expert's miss-and-retry demos.
    An object dropped while carried sends the planner back to its pick.
    """

    checkpoint_extra = (
        None  # what 04_train stored beside the weights (make_agent sets it): the record's provenance
    )

    def __init__(
        self, policy, vlm=None, user_box=None, name="policy", grounder="sim", completion="finger", event=""
    ):
        if grounder not in ("sim", "color"):
            raise ValueError(f'grounder must be "sim" or "color", got {grounder!r}')
        self.policy, self.vlm, self.user_box, self.name, self.grounder = policy, vlm, user_box, name, grounder
        self.completion = (
            completion  # "gripper": the planner is not told the finger opening (blind to a grasp on air)
        )
        self.event = (
            event  # "" = each scene's task says (tool use: z_rise, the gripper stays closed on the tool)
        )
        self.variant = policy.variant
        self.planner_calls = 0
        self.chunk_seconds = []

    def reset(self, world):
        self.world, self.chunk, self.last_seen, self.last_prompt = world, [], {}, None
        event = self.event or common_lib.planner_event(world.scene["task"])
        knowledge = common_lib.planner_knowledge(world.scene["task"])  # sort: its categories; else none
        self.planner = planner_lib.Planner(
            world.scene["instruction"], vlm=self.vlm, event=event, knowledge=knowledge
        )
        self.policy.reset()

    def ground_name(self, name, obs):
        """One name -> (mask | None, score) on this frame, with the grounder of --grounder."""
        registry = self.world.registry
        # A grid cell is a fixed box of the fixed camera (calibration, not perception): both grounders
        # take it from the registry; "color" finds every body from the camera image alone.
        if self.grounder == "sim" or isinstance(registry.get(name), (list, tuple)):
            return prompts_lib.ground_sim(name, obs["seg"], registry)
        return prompts_lib.ground_color(name, obs["third"], world_lib.COLORS)

    def ground(self, plan, obs):
        """The current plan's names -> {"crosshair", "box", "phase"} on this frame (Eq. 4)."""
        ground = lambda name: self.ground_name(name, obs)
        frame = prompts_lib.ground_plan(plan, self.planner.subtasks, ground, self.last_seen)
        if self.user_box is not None:
            frame["box"] = self.user_box  # the user's box replaces the planner's (the egg-carton test)
        return frame

    def act(self, obs):
        width = obs["finger_width_m"] if self.completion == "finger" else None  # None: the gripper state only
        out = self.planner.step(lambda: obs["third"], obs["gripper_closed"], float(obs["ee_pos"][2]), width)
        plan, event = self.planner.current, out is not None
        self.planner_calls += event
        info = {
            "phase": f"{plan.subtask_index + 1}/{len(self.planner.subtasks)} {plan.subtask}"
            + (" (done)" if plan.done else ""),
            "event": event,
            "prompt_image": None,
        }
        if event:
            self.chunk = []
        if not self.chunk:
            prompt_image = None
            if "prompt" in self.variant["images"]:
                frame = self.ground(plan, obs)
                needed = "box" if frame["phase"] == "place" else "crosshair"
                if frame[needed] is None:
                    info["failure"] = "grounding_failed"
                    return np.zeros(4, np.float32), info
                prompt_image = prompts_lib.prompt_image(
                    obs["third"],
                    frame,
                    variant_style=self.variant["style"],
                    decomposition=self.variant["decomposition"],
                    size=self.policy.resolution,
                )
            start = time.perf_counter()
            self.chunk = list(self.policy.predict_chunk(obs, obs["instruction"], prompt_image))
            self.chunk_seconds.append(time.perf_counter() - start)
            self.last_prompt = prompt_image
        info["prompt_image"] = self.last_prompt
        return self.chunk.pop(0), info


# --- Running episodes --------------------------------------------------------------------------
class ExpertAgent:
    """The expert behind the same two calls a learned agent answers: reset(world) and act(obs)."""

    name = "expert"

    def reset(self, world):
        self.expert = common_lib.expert(world)

    def act(self, obs):
        action = self.expert.act(obs)
        return action, {"phase": self.expert.phase_name, "prompt_image": None}


def run_episode(world, scene, agent, max_steps, keep_frames=False):
    """One closed-loop episode -> dict(success, reason, steps, first_half, credit, frames, facts: the task's
    own facts at the last step)."""
    obs = world.reset(scene, tasks.load)
    agent.reset(world)
    frames, done, success, reason, credit, verdict = [], False, False, "timeout", 0.0, {}
    for _ in range(max_steps * len(scene["pairs"])):
        action, info = agent.act(obs)
        if info.get("failure"):  # a piece of the agent gave up (grounding, planner): a failure, not a crash
            done, reason = True, info["failure"]
            break
        if keep_frames:
            frames.append(gif_frame(obs, info, scene["instruction"]))
        obs = world.step(action)
        verdict = common_lib.episode_status(world)  # named facts: success, done, reason, credit, its own
        done, success, reason, credit = (verdict[k] for k in ("done", "success", "reason", "credit"))
        if done:
            break
    reason = reason if done else common_lib.timeout_reason(world)
    two_step = len(scene["pairs"]) > 1
    return dict(
        success=success,
        reason=reason,
        steps=world.t,
        credit=credit,
        frames=frames,
        retried=bool(
            world.closings > len(scene["pairs"])
        ),  # closed more often than there are objects to pick
        first_half=success or (two_step and common_lib.placed(world, *scene["pairs"][0])),
        facts=plain({k: v for k, v in verdict.items() if k not in ("success", "done", "reason", "credit")}),
    )


def plain(value):
    """A task's facts as JSON keeps them: tuples and arrays as lists, floats to 0.1 mm or 1e-4."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return round(float(value), 4)
    return value.item() if isinstance(value, np.generic) else value


def gif_frame(obs, info, instruction):
    """Third-person | prompt image (if any) | wrist, with the instruction and phase written below."""
    panels = (
        [obs["third"]]
        + ([info["prompt_image"]] if info.get("prompt_image") is not None else [])
        + [obs["wrist"]]
    )
    panels = [cv2.resize(p, (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_NEAREST) for p in panels]
    strip = np.concatenate(panels, axis=1)
    caption = np.full((36, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(caption, instruction, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    phase = info.get("phase", "")
    color = (200, 0, 0) if info.get("event") else (0, 0, 160)  # planner events show in red
    cv2.putText(caption, phase, (4, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
    return np.concatenate([strip, caption], axis=0)


def wilson_interval(successes, n, z=1.96):
    """95% Wilson score interval of a success rate (better than p +- 1.96 sd near 0 and 1)."""
    if n == 0:
        return [0.0, 0.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4)]


def parse_names(text, known, what):
    """'red,blue' -> ['red', 'blue']; an unknown or repeated name is a user error (exit 2)."""
    names = cli.split_list(text)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UserError(f"unknown {what} {', '.join(unknown)}; known {what}s: {', '.join(known)}")
    if what == "colour" and len(set(names)) < len(names):
        raise UserError(f"--colors names a colour twice ({text}); each object needs its own colour")
    return names


def scene_names(cfg):
    """--colors / --shapes -> lists (None when not given); an unknown name is a UserError naming its flag."""
    names = {}
    for flag, known, what in (("colors", world_lib.COLORS, "colour"), ("shapes", world_lib.SHAPES, "shape")):
        try:
            names[flag] = parse_names(getattr(cfg, flag), known, what) if getattr(cfg, flag) else None
        except UserError as error:
            raise UserError(f"--{flag}: {error}") from None
    colors, shapes = names["colors"], names["shapes"]
    if colors and len(colors) > 3:  # a task's sample fills up fewer; more would be dropped without a word
        raise UserError(f"--colors names {len(colors)} colours; a scene has 3 objects")
    return colors, shapes


def evaluate(cfg, agent, world=None):
    """cfg.episodes seeded episodes of one split -> the result dict printed as the last JSON line."""
    world = world or world_lib.World(gui=cfg.gui)
    colors, shapes = scene_names(cfg)
    learned = isinstance(agent, VPVLAAgent)
    successes, first_halves, credit, steps, frames, failures, fallbacks = 0, 0, 0.0, 0, [], {}, 0
    # per episode: 1 = success (paired comparisons need them), retries, the reason and the task's own facts
    outcomes, retried, reasons, episode_facts = [], [], [], []
    per_object = {}  # target name -> {"successes", "trials"}: the paper's per-object table (its sorting task)
    start = time.perf_counter()
    for episode in tqdm(range(cfg.episodes), desc=f"{agent.name} {cfg.split}", file=sys.stderr, disable=None):
        rng = world_lib.episode_rng(cfg.seed, episode)
        scene = tasks.get(cfg.task).sample(cfg.split, rng, colors, shapes)
        if learned and agent.user_box is not None:
            scene["user_region"] = table_region(agent.user_box, world.third_view, world.third_proj)
        keep = bool(cfg.gif) and episode < cfg.gif_episodes
        result = run_episode(world, scene, agent, cfg.max_steps, keep_frames=keep)
        successes += result["success"]
        outcomes.append(int(result["success"]))
        reasons.append(result["reason"])
        episode_facts.append(result["facts"])
        tally = per_object.setdefault(scene["target_object"], {"successes": 0, "trials": 0})
        tally["successes"], tally["trials"] = tally["successes"] + result["success"], tally["trials"] + 1
        retried.append(result["retried"])
        first_halves += result["first_half"]
        credit += result["credit"]
        steps += result["steps"]
        frames += result["frames"]
        fallbacks += agent.planner.fallbacks if learned else 0  # VLM answers replaced by the rule-based ones
        if not result["success"]:
            failures[result["reason"]] = failures.get(result["reason"], 0) + 1
    seconds = time.perf_counter() - start
    if cfg.gif and frames:
        world_lib.write_gif(cfg.gif, frames)
    result = dict(
        policy=cfg.policy,
        variant=agent.policy.cfg.variant if learned else None,
        split=cfg.split,
        episodes=cfg.episodes,
        successes=successes,
        success_rate=round(successes / max(cfg.episodes, 1), 4),
        ci95=wilson_interval(successes, cfg.episodes),
        control_steps_per_s=round(steps / seconds, 1),
        failures=failures,
        grounder=agent.grounder if learned else None,
        outcomes=outcomes,
        retried=sum(retried),
        retried_successes=sum(r and o for r, o in zip(retried, outcomes)),
        per_object=dict(sorted(per_object.items())),
        reasons=reasons,
    )
    if any(episode_facts):  # the task's own facts, e.g. where the hand closed (tasks/pnp.py)
        result["episode_facts"] = episode_facts
    if cfg.task == "two_step":
        result["first_half_rate"] = round(first_halves / max(cfg.episodes, 1), 4)
    if cfg.task == "grid":  # the paper's egg-carton score: 1 / 0.5 / 0.25 for target / side / diagonal cell
        result["mean_credit"] = round(credit / max(cfg.episodes, 1), 4)
    if learned:
        result.update(
            planner_calls_per_episode=round(agent.planner_calls / max(cfg.episodes, 1), 2),
            planner_fallbacks=fallbacks,
            policy_ms_per_chunk=round(1e3 * float(np.median(agent.chunk_seconds or [0])), 2),
        )
    result["provenance"] = provenance(cfg, agent.checkpoint_extra if learned else None)
    return result


# --- Command line ------------------------------------------------------------------------------
def parse_config(argv):
    """Flags from the Config fields (support/cli.py), then the rules between flags."""
    cfg = cli.parse(argv, Config)
    scene_names(cfg)
    user_box(cfg)
    defaults = Config()
    for_learned = [
        flag
        for flag, given in (
            ("--user-box", cfg.user_box),
            ("--vlm openai", cfg.vlm != "stub"),
            ("--grounder color", cfg.grounder != "sim"),
            ("--completion gripper", cfg.completion != "finger"),
            ("--event", cfg.event),
        )
        if given
    ]
    if cfg.policy == "expert" and for_learned:  # the expert has no planner, grounder or prompts
        raise UserError(
            f"{' and '.join(for_learned)} only {'apply' if len(for_learned) > 1 else 'applies'} to a "
            "checkpoint's VP-VLA agent; --policy expert has no planner, grounder or prompt"
        )
    refused = tasks.get(cfg.task).TASK.no_color_grounder  # sort: "banana" has no colour word; pnp: twins
    if cfg.grounder == "color" and refused:
        raise UserError(f"--grounder color finds an object by the colour word in its name; {refused}")
    server = [
        f"--{name.replace('_', '-')}"
        for name in ("base_url", "model", "retries", "timeout_s")
        if getattr(cfg, name) != getattr(defaults, name)
    ]
    if cfg.vlm != "openai" and server:
        raise UserError(f"{', '.join(server)}: flags of --vlm openai's server; add --vlm openai or drop them")
    if not cfg.gif and cfg.gif_episodes != defaults.gif_episodes:
        print("note: --gif-episodes is ignored without --gif", file=sys.stderr)
    return cfg


def user_box(cfg):
    """--user-box "x1,y1,x2,y2" -> four ints inside the 224x224 image, or None."""
    if not cfg.user_box:
        return None
    try:
        return prompts_lib.user_box(*[int(v) for v in cli.split_list(cfg.user_box)])
    except (TypeError, ValueError) as error:
        raise UserError(
            f"--user-box wants four integers x1,y1,x2,y2 in pixels of the 224x224 image ({error})"
        ) from None


def table_region(box, view, proj, size=IMAGE_SIZE):
    """A user's pixel box (x1, y1, x2, y2) -> the table area (x1, y1, x2, y2 metres) it covers, where the
    episode scores the placement: each corner's viewing ray is cut with the table (00_world.project
    inverted)."""
    unproject, corners = np.linalg.inv(proj @ view), []
    for u, v in [(box[0], box[1]), (box[2], box[1]), (box[0], box[3]), (box[2], box[3])]:
        near, far = (unproject @ [2 * u / size - 1, 1 - 2 * v / size, d, 1.0] for d in (-1.0, 1.0))  # the ray
        near, far = near[:3] / near[3], far[:3] / far[3]
        corners.append(
            near + (0.0 - near[2]) / (far[2] - near[2]) * (far - near)
        )  # cut with the table, z = 0
    corners = np.array(corners)[:, :2]  # (4, 2)
    return [*corners.min(0).round(4).tolist(), *corners.max(0).round(4).tolist()]


def refuse_training_scenes(seed, extra):
    """Seed s builds the scenes of seed s (episode_rng), so a demo seed would score training scenes.
    A checkpoint lists its demo seeds (04_train.py); older ones don't: then every seed from
    00_world.DEMO_SEED on counts as a demo seed."""
    demo_seeds = extra.get("demo_seeds")
    if demo_seeds is None and seed >= world_lib.DEMO_SEED:
        raise UserError(
            f"--seed {seed} may build training scenes: demos use seeds from {world_lib.DEMO_SEED} on "
            f"(this checkpoint does not list its own); evaluate with a seed below {world_lib.DEMO_SEED}"
        )
    if demo_seeds is not None and seed in demo_seeds:
        raise UserError(
            f"--seed {seed} builds the scenes this checkpoint was trained on (demo seeds "
            f"{sorted(demo_seeds)}); evaluate with another seed, e.g. --seed 0"
        )


def make_agent(cfg):
    """--policy expert, or a checkpoint (its variant decides which images and prompts it gets)."""
    if cfg.policy == "expert":
        return ExpertAgent()
    try:
        policy, extra = policy_lib.load_checkpoint(cfg.policy)
    except policy_lib.CheckpointError as error:
        raise UserError(str(error)) from None
    refuse_training_scenes(cfg.seed, extra)
    vlm = (
        planner_lib.OpenAIVLM(
            base_url=cfg.base_url, model=cfg.model, timeout_s=cfg.timeout_s, retries=cfg.retries
        )
        if cfg.vlm == "openai"
        else None
    )
    agent = VPVLAAgent(
        policy,
        vlm=vlm,
        user_box=user_box(cfg),
        name=cfg.policy,
        grounder=cfg.grounder,
        completion=cfg.completion,
        event=cfg.event,
    )
    agent.checkpoint_extra = {
        k: v for k, v in extra.items() if k not in ("optimizer", "history")
    }  # provenance
    return agent


def main(cfg):
    # One thread for the policy: a batch of one gains nothing from a second, and the closed loop is chaotic,
    # so a reduction split over another thread count can change an episode. Pinned, the same checkpoint
    # and scene give the same outcome whatever OMP_NUM_THREADS says.
    torch.set_num_threads(1)
    print(json.dumps(evaluate(cfg, make_agent(cfg))))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
