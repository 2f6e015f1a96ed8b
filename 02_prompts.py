"""Stage 2: visual prompts. Names -> masks -> crosshair and box -> binned JSON grounding targets.

The paper's spatial grounding and visual prompt generation (VP-VLA Sec. 3.2, Eq. 4) and the
grounding targets and data preparation of Sec. 3.3:

    names from the planner ("red cube", "blue tray")
      -> grounder G (Eq. 4): a mask per name          (the paper: SAM3; here: pybullet's
                                                        segmentation buffer, or colour from pixels)
      -> interaction anchor C = centroid of the object mask   (drawn as a crosshair)
         spatial constraint B = box of the container mask     (drawn as a box)
      -> the prompt image I_vp, and the JSON target the policy's VLM learns to emit:
         [{"point_2d": [x, y], "label": "target_object"},
          {"bbox_2d": [x1, y1, x2, y2], "label": "target_location"}]

Pixel convention everywhere: x is the column, y the row, pixel centres at integers (OpenCV's);
geometry is stored in 224-pixel third-person coordinates.

Run:  python 02_prompts.py --seed 0 --out runs                 (figure of both phases: runs/prompts.png)
      python 02_prompts.py --bench 100                            (grounding error and time)
"""

import importlib
import json
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from support import cli  # the command line every script shares (support/ is not part of the reading)

world_lib = importlib.import_module("00_world")  # the demo's scenes
common_lib = importlib.import_module(
    "tasks.common"
)  # the event a task needs (annotate), the demo's expert episode
tasks = importlib.import_module("tasks")  # the registry: the demo's one_step scenes
planner_lib = importlib.import_module("01_planner")  # annotate() runs the System 2 planner

GROUNDERS = ("sim", "color")  # G of Eq. 4, below: ground_sim (segmentation buffer) | ground_color (pixels)


@dataclass
class Config:
    seed: int = 0
    """scene seed of the demo figure (00_world.episode_rng)"""
    out: str = "runs"
    """folder of the figure, prompts.png"""
    style: Literal["crosshair", "point"] = "crosshair"
    """crosshair (the method) | point: the paper's "w/ point" ablation draws a dot"""
    overlay: Literal["separate", "direct"] = "separate"
    """separate: prompts on a copy | direct: on the observation itself"""
    grounder: cli.choices(GROUNDERS) = "sim"
    """sim: segmentation buffer (exact) | color: OpenCV from RGB pixels only"""
    bench: int = 0
    """> 0: measure grounding error over this many seeded scenes instead of the figure"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, seed=cli.at_least(0), bench=cli.at_least(0))


N_BINS = 1000  # Qwen3-VL's grid: coordinates are predicted as integers 0..999
IMAGE_SIZE = 224  # the third-person camera; all stored geometry is in these pixels


# --- Eq. (4): spatial grounding G, names -> masks --------------------------------------------
def ground_sim(name, seg, registry):
    """Simulator grounder, the stand-in for SAM3: the exact mask of a body in the segmentation
    buffer. -> (mask bool (H, W) | None, score); None if the name is not in the scene or not visible.
    A registry entry can also be a fixed box [x1, y1, x2, y2] (a marked region of the table, such as
    00_world's grid cells): its mask is that rectangle."""
    if name not in registry:
        return None, 0.0
    if isinstance(registry[name], (list, tuple)):
        mask = np.zeros(np.shape(seg), bool)
        x1, y1, x2, y2 = registry[name]
        mask[max(y1, 0) : y2 + 1, max(x1, 0) : x2 + 1] = True
        return mask, 1.0
    mask = np.asarray(seg) == registry[name]  # (H, W)
    return (mask, 1.0) if mask.any() else (None, 0.0)


def _hsv(rgb):
    """uint8 RGB (..., 3) -> float H in [0, 1) (a circle), S and V in [0, 1]."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV)
    hsv = hsv.reshape(np.shape(rgb)).astype(np.float32)
    return hsv[..., 0] / 180.0, hsv[..., 1] / 255.0, hsv[..., 2] / 255.0


def _hsv_distance(h, s, v, ref_h, ref_s, ref_v):
    """Shading-tolerant distance from pixels to one reference colour. The renderer's shading
    scales RGB (00_world's faces show 0.60 and 0.94 of the colour), which leaves H and S exactly
    alone, so those two decide; V costs nothing inside a shading range of 0.45..1.1 of the
    reference. Hue counts only as far as both colours are saturated (a grey pixel's hue is noise)."""
    dh = np.abs(h - ref_h)
    dh = np.minimum(dh, 1.0 - dh) * np.minimum(s, ref_s)  # fraction of the hue circle, 0 .. 0.5
    log_ratio = np.log((v + 1e-3) / (ref_v + 1e-3))
    dv = np.maximum(0.0, np.maximum(log_ratio - np.log(1.1), np.log(0.45) - log_ratio))
    return np.sqrt((8.0 * dh) ** 2 + (s - ref_s) ** 2 + dv**2)  # 8: 8 degrees of hue ~ 0.15


def ground_color(name, rgb, colors, max_dist=0.3, min_area_px=4):
    """Colour grounder from RGB pixels alone (OpenCV): what grounding without a simulator involves.

    The colour word of the name picks a reference from the colour table. A pixel belongs to it
    when that reference is the nearest table colour (so the thresholds are the midpoints between
    table colours in HSV, which is what separates e.g. blue from navy) and it is within max_dist
    (the table, the robot and shadows are near no entry). Connected components of those pixels
    are scored by area x mean closeness and the best one is kept, as the paper keeps the
    highest-scoring SAM3 mask. It needs no training, so it grounds colours the policy never saw.
    Where it fails: keeping one component means that when the arm cuts a tray in two, only the
    bigger half is boxed (seen mid-episode: ~5 px off); a colour the scene's lighting pushes across
    a midpoint, or two same-coloured entities, would fool it.
    -> (mask bool (H, W) | None, score in [0, 1])."""
    word = next((c for c in sorted(colors, key=len, reverse=True) if name.startswith(c + " ")), None)
    if word is None:
        return None, 0.0
    h, s, v = _hsv(rgb)  # (H, W) each
    names = list(colors)
    refs = _hsv(np.array([colors[c] for c in names], dtype=np.uint8))  # 3 x (n_colors,)
    dist = np.stack([_hsv_distance(h, s, v, *(r[i] for r in refs)) for i in range(len(names))])  # (n, H, W)
    own = dist[names.index(word)]  # (H, W)
    pixels = (dist.argmin(0) == names.index(word)) & (own < max_dist) & (v > 0.1)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(pixels.astype(np.uint8), connectivity=8)
    best, best_score, closeness = None, 0.0, 0.0
    for k in range(1, n):  # label 0 is everything else
        if stats[k, cv2.CC_STAT_AREA] < min_area_px:
            continue  # speckle on edges between two colours
        component = labels == k
        mean_close = float(1.0 - own[component].mean() / max_dist)
        if stats[k, cv2.CC_STAT_AREA] * mean_close > best_score:
            best, best_score, closeness = component, stats[k, cv2.CC_STAT_AREA] * mean_close, mean_close
    return best, closeness


def mask_centroid(mask):
    """-> (x, y) float pixels: the interaction anchor C of Sec. 3.2."""
    ys, xs = np.nonzero(mask)
    return float(xs.mean()), float(ys.mean())


def mask_box(mask):
    """-> (x1, y1, x2, y2) int pixels, inclusive: the spatial constraint B of Sec. 3.2."""
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def user_box(x1, y1, x2, y2, size=IMAGE_SIZE):
    """A box the user draws (the paper's egg-carton experiment) instead of a grounded container."""
    if not (x1 < x2 and y1 < y2):
        raise ValueError(f"user box needs x1 < x2 and y1 < y2, got ({x1}, {y1}, {x2}, {y2})")
    if min(x1, y1) < 0 or max(x2, y2) > size - 1:
        raise ValueError(f"user box ({x1}, {y1}, {x2}, {y2}) must lie inside 0..{size - 1} pixels")
    return int(x1), int(y1), int(x2), int(y2)


# --- Sec. 3.2: the visual interface image I_vp ------------------------------------------------
# White with a black outline: no scene entity is white or black, and one of the two contrasts with
# any colour. Sizes follow the image, because the policy draws on its own 64 or 96 px copy:
# u = W // 64 px is both the line width and the outline width; arms are ~3W/64 long and start
# ~3W/64 from the centre, so a 3x3 window at 64 px (about one cube) keeps the object's colour.
# At 64 px:                                   (# black outline, o white, . image unchanged,
#       . . . . . # # # . . . . .              x the centroid, unchanged)
#       . . . . . # o # . . . . .
#       . . . . . # o # . . . . .
#       . . . . . # o # . . . . .
#       . . . . . # # # . . . . .
#       # # # # # . . . # # # # #
#       # o o o # . x . # o o o #
#       # # # # # . . . # # # # #      ...and mirrored below. At 224 px: 3 px lines, span 45 px.
# The released code's red dot, green arms and 2 px lines, drawn at full size and then resized,
# would blur to a few tinted pixels at 64 px and could pass for a red or green object.
WHITE, BLACK = 255, 0


def _rect(mask, x1, y1, x2, y2):
    """Set the inclusive pixel rectangle, clipped to the mask."""
    mask[max(y1, 0) : max(y2 + 1, 0), max(x1, 0) : max(x2 + 1, 0)] = True


def draw_prompts(rgb, crosshair_xy=None, box=None, style="crosshair", scale=None):
    """Draw the prompts on a copy of rgb (any size; geometry in 224-px coordinates, scaled by
    W/224 unless scale is given). style "point" draws a filled dot (the paper's "w/ point")."""
    if style not in ("crosshair", "point"):
        raise ValueError(f'style must be "crosshair" or "point", got {style!r}')
    out = np.array(rgb, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    scale = w / IMAGE_SIZE if scale is None else scale
    u = max(1, w // 64)  # line width = outline width
    lo, hi = -(u // 2), -(u // 2) + u - 1  # a line's cross-section around its centre pixel
    # The white pixels go on a canvas padded by u, so prompts just off the image still get an outline.
    to_px = lambda v: int(round((v + 0.5) * scale - 0.5)) + u  # pixel centres map to pixel centres
    white = np.zeros((h + 2 * u, w + 2 * u), bool)
    if box is not None:
        x1, y1, x2, y2 = (to_px(v) for v in box)
        for rect in (
            (x1 + lo, y1 + lo, x2 + hi, y1 + hi),
            (x1 + lo, y2 + lo, x2 + hi, y2 + hi),
            (x1 + lo, y1 + lo, x1 + hi, y2 + hi),
            (x2 + lo, y1 + lo, x2 + hi, y2 + hi),
        ):
            _rect(white, *rect)  # the four edges, centred on the box's extent
    if crosshair_xy is not None:
        cx, cy = to_px(crosshair_xy[0]), to_px(crosshair_xy[1])
        if style == "crosshair":
            gap, arm = round(3 * w / 64), round(3 * w / 64)
            for sign in (-1, 1):
                a, b = sorted((sign * gap, sign * (gap + arm - 1)))
                _rect(white, cx + a, cy + lo, cx + b, cy + hi)  # horizontal arm
                _rect(white, cx + lo, cy + a, cx + hi, cy + b)  # vertical arm
        else:
            yy, xx = np.mgrid[: h + 2 * u, : w + 2 * u]
            white |= (xx - cx) ** 2 + (yy - cy) ** 2 <= round(2 * w / 64) ** 2  # a disc of radius ~W/32
    # The outline is the white grown by u in every direction: all outlines go down before any white
    # line, so where prompts cross, white stays on top.
    black = cv2.dilate(white.astype(np.uint8), np.ones((2 * u + 1, 2 * u + 1), np.uint8)).astype(bool)
    out[black[u:-u, u:-u]] = BLACK
    out[white[u:-u, u:-u]] = WHITE
    return out


def shown_prompts(frame_prompts, decomposition=True):
    """Which of a frame's prompts are shown -> (crosshair_xy | None, box | None). With decomposition
    only the current phase's (crosshair while picking, box while placing); without it both (the
    ablation). The drawing and the JSON target both ask here, so they always agree."""
    phase = frame_prompts.get("phase")
    return (
        frame_prompts.get("crosshair") if not decomposition or phase == "pick" else None,
        frame_prompts.get("box") if not decomposition or phase == "place" else None,
    )


def prompt_image(rgb, frame_prompts, variant_style="crosshair", decomposition=True, size=None):
    """The one drawing function for training and rollout: stored geometry -> I_vp, the prompts
    shown_prompts picks. size: resize first, then draw, so lines stay crisp."""
    if size is not None and rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return draw_prompts(rgb, *shown_prompts(frame_prompts, decomposition), style=variant_style)


def prompt_views(rgb, frame_prompts, overlay="separate", **kwargs):
    """The overlay ablation as one argument: "separate" -> [observation, prompt image] (the paper's
    choice), "direct" -> [observation with the prompts drawn on it]."""
    if overlay not in ("separate", "direct"):
        raise ValueError(f'overlay must be "separate" or "direct", got {overlay!r}')
    drawn = prompt_image(rgb, frame_prompts, **kwargs)
    if overlay == "direct":
        return [drawn]
    size = kwargs.get("size")
    plain = rgb if size is None else cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return [plain, drawn]


# --- Sec. 3.3: the JSON grounding targets, coordinates binned the Qwen3-VL way ------------------
def to_bin(v, size=IMAGE_SIZE):
    """Pixel coordinate(s) in [0, size) -> bin index 0..999 (values outside are clipped)."""
    b = np.clip(np.floor(np.asarray(v, dtype=np.float64) / size * N_BINS), 0, N_BINS - 1).astype(int)
    return int(b) if b.ndim == 0 else b


def from_bin(b, size=IMAGE_SIZE):
    """Bin index -> the pixel coordinate of the bin's centre (so the round trip errs <= size/2000)."""
    v = (np.asarray(b, dtype=np.float64) + 0.5) * size / N_BINS
    return float(v) if v.ndim == 0 else v


def _json_from_bins(point_bins=None, box_bins=None):
    """The exact string the released code emits; json.dumps gives its ", " and ": " spacing."""
    entries = []
    if point_bins is not None:
        entries.append({"point_2d": [int(b) for b in point_bins], "label": "target_object"})
    if box_bins is not None:
        entries.append({"bbox_2d": [int(b) for b in box_bins], "label": "target_location"})
    return json.dumps(entries)


def grounding_json(crosshair_xy=None, box=None, size=IMAGE_SIZE):
    """Prompt geometry in pixels -> the paper's JSON grounding target with binned integers."""
    return _json_from_bins(
        None if crosshair_xy is None else to_bin(crosshair_xy, size),
        None if box is None else to_bin(box, size),
    )


def parse_grounding_json(json_str, size=IMAGE_SIZE):
    """The inverse, for reading a policy's answer: -> (crosshair_xy | None, box | None) in pixels."""
    crosshair_xy = box = None
    for entry in json.loads(json_str):
        if "point_2d" in entry:
            crosshair_xy = tuple(from_bin(entry["point_2d"], size).tolist())
        if "bbox_2d" in entry:
            box = tuple(from_bin(entry["bbox_2d"], size).tolist())
    return crosshair_xy, box


def frame_json(frame_prompts, decomposition=True):
    """The grounding target of one annotated frame: the prompts that prompt_image draws."""
    return grounding_json(*shown_prompts(frame_prompts, decomposition))


class GroundingTokenizer:
    """Grounding JSON <-> token ids, for the tiny decoder in 03_policy.py.

    Whole pieces of JSON syntax are single tokens, so the longest target is 19 ids:
      <bos> [ {"point_2d": [ x , y ], "label": "target_object"} ,
              {"bbox_2d": [ x1 , y1 , x2 , y2 ], "label": "target_location"} ] <eos>
    ids: 0 <pad>, 1 <bos>, 2 <eos>, then the structural tokens, then one token per bin 0..999.
    """

    SPECIAL = ["<pad>", "<bos>", "<eos>"]
    STRUCTURE = {
        "[": "[",
        "]": "]",
        ", ": ",",
        '{"point_2d": [': "P",
        '{"bbox_2d": [': "B",
        '], "label": "target_object"}': "O",
        '], "label": "target_location"}': "L",
    }  # -> grammar letter
    # Every string grounding_json can write, with n for a bin token: nothing, a point, a box, or both.
    GRAMMAR = re.compile(r"\[(Pn,nO(,Bn,n,n,nL)?|Bn,n,n,nL)?\]")

    def __init__(self):
        self.tokens = self.SPECIAL + list(self.STRUCTURE) + [str(b) for b in range(N_BINS)]
        self.ids = {t: i for i, t in enumerate(self.tokens)}
        self.pad_id, self.bos_id, self.eos_id = 0, 1, 2
        self.vocab_size = len(self.tokens)  # 1010
        self.first_bin_id = len(self.SPECIAL) + len(self.STRUCTURE)
        self.max_len = 19  # the longest target above, bos and eos included
        pieces = sorted(self.STRUCTURE, key=len, reverse=True)  # '], "label": ...' before ']'
        self._split = re.compile("|".join([r"[1-9][0-9]*|0"] + [re.escape(p) for p in pieces]))

    def encode(self, json_str):
        pieces = self._split.findall(json_str)
        if "".join(pieces) != json_str or not all(p in self.ids for p in pieces):
            raise ValueError(f"not a grounding JSON string: {json_str!r}")  # e.g. "07" or 1234
        ids = [self.bos_id] + [self.ids[p] for p in pieces] + [self.eos_id]
        if self.decode(ids) is None:
            raise ValueError(f"not a grounding JSON string: {json_str!r}")
        return ids

    def decode(self, ids):
        """ids (a leading <bos> optional, everything from <eos> on ignored) -> JSON string, or None
        when the ids do not spell a grounding target (a half-trained decoder produces such ids)."""
        ids = [int(i) for i in ids]
        if ids and ids[0] == self.bos_id:
            ids = ids[1:]
        if self.eos_id in ids:
            ids = ids[: ids.index(self.eos_id)]
        if any(not len(self.SPECIAL) <= i < self.vocab_size for i in ids):
            return None
        letters = "".join("n" if i >= self.first_bin_id else self.STRUCTURE[self.tokens[i]] for i in ids)
        return "".join(self.tokens[i] for i in ids) if self.GRAMMAR.fullmatch(letters) else None


# --- Sec. 3.3, data preparation: annotate a recorded episode ---------------------------------
def ground_plan(plan, subtasks, ground, last_seen=None):
    """One planner output (01_planner.PlannerOutput) -> {"crosshair", "box", "phase"} on one frame.
    ground(name) -> (mask | None, score) is either grounder bound to the frame. A pick subtask
    names no location; its box (drawn only by no_decomposition) is the next place subtask's.
    last_seen (a dict kept across frames): a name the grounder cannot find on this frame, e.g. a
    tray the arm hides for a moment, keeps the geometry of the last frame where it was found."""
    last_seen = {} if last_seen is None else last_seen
    location = plan.target_location
    if location is None and plan.subtask_index + 1 < len(subtasks):
        next_kind, _, next_location = planner_lib.subtask_targets(subtasks[plan.subtask_index + 1])
        location = next_location if next_kind == "place" else None
    geometry = {}
    for kind, name, measure in (
        ("crosshair", plan.target_object, mask_centroid),
        ("box", location, mask_box),
    ):
        mask = ground(name)[0] if name else None
        if mask is not None:
            last_seen[name] = measure(mask)
        geometry[kind] = last_seen.get(name) if name else None
    return dict(geometry, phase="place" if plan.target_location is not None else "pick")


def annotate(episode, planner_factory=None, grounder="sim", colors=None, event=None):
    """Per-frame prompts for a recorded episode (the paper's data preparation).

    Key frames are the first frame and every frame where the planner's event detector fires; there
    the planner (stub VLM) names the subtask and its targets, judging each grasp by the recorded
    finger opening. Every frame is then grounded with the current names, because the object moves
    while it is carried:

        gripper:  open . . . . . . closed . . . . . . . open . . .
        key:      K                 K                    K        (K one step after each change:
        subtask:  0 pick ---------- 1 place ------------ done      01_planner's debounce)
        drawn:    crosshair         box ------------------------- (the last targets stay)

    The event is the one the episode's task needs (tasks/common.planner_event of its stored scene, as the
    closed loop asks; `event` overrides it; an episode without a scene: "gripper"). Tool use (tasks/hook.py)
    keeps the gripper closed on the hook, so its key frames are where the hand rises:

        hand z:   . . . . . . ^ lift . . . . ^ hook lift  . . . ^ retreat   (tasks/hook.py's RISES)
        key:      K           K              K                  K
        subtask:  0 hook ---- 1 basket ----- 2 basket in bin -- done         (pick, pick, place)
        drawn:    crosshair   crosshair      box on the bin ---------

    A demo whose first grasp closes on air (00_world's Expert(miss=True)) stays in "0 pick" through
    the miss and the reopening, so the crosshair stays on the object while the expert retries.

    The box of the pick phase and the crosshair of the place phase are stored too (no_decomposition
    draws both); "phase" says which one the decomposed prompt image shows.
    """
    if event is None:
        event = common_lib.planner_event(episode["scene"]["task"]) if "scene" in episode else "gripper"
    knowledge = common_lib.planner_knowledge(episode["scene"]["task"]) if "scene" in episode else {}
    make_planner = planner_factory or planner_lib.Planner
    planner = make_planner(episode["instruction"], event=event, knowledge=knowledge)
    if grounder not in GROUNDERS or (grounder == "color" and colors is None):
        raise ValueError('grounder must be "sim", or "color" with the colour table passed as colors=')
    frames, warned, plan, last_seen = [], set(), None, {}
    widths = episode.get("finger_width_m")  # None (a hand-made episode): a closed gripper counts as holding
    for t in range(len(episode["third"])):

        def ground(name, t=t):  # t=t: the frame of this iteration, bound when ground is defined
            mask, score = (
                ground_sim(name, episode["seg"][t], episode["registry"])
                if grounder == "sim"
                else ground_color(name, episode["third"][t], colors)
            )
            if mask is None and name not in warned:  # once per name: a carried object may hide for long
                warned.add(name)
                warnings.warn(
                    f"annotate: could not ground {name!r} (frame {t}); keeping where it was last seen",
                    stacklevel=2,
                )
            return mask, score

        # once per control step, as in a rollout; None means "not invoked, keep the last output"
        out = planner.step(
            episode["third"][t],
            float(episode["gripper_closed"][t]),
            float(episode["ee_pos"][t][2]),
            None if widths is None else float(widths[t]),
        )
        plan = out or plan
        frame = dict(
            ground_plan(plan, planner.subtasks, ground, last_seen),
            key_frame=out is not None,
            subtask_index=plan.subtask_index,
            subtask=plan.subtask,
            target_object=plan.target_object,
            target_location=plan.target_location,
        )
        frame["json"] = frame_json(frame)
        frames.append(frame)
    return frames


# --- Demo and benchmark (they borrow 00_world's simulator; the functions above don't) -----------
def parse_config(argv):
    return cli.parse(argv, Config)


def bench(cfg, world_lib):
    """Centroid error of both grounders against pybullet's projection of each object's 3D centre,
    on the rendered frames and on their JPEG copies (what recorded demos store), and the time per
    grounding call (the paper's SAM3 server: 0.36 s per call)."""
    world = world_lib.World()
    jpeg = lambda rgb: world_lib.decode_jpeg(world_lib.jpeg_bytes(rgb))  # what a recorded demo stores
    errors, seconds, box_px = {"sim": [], "color": [], "color, jpeg q90": []}, {"sim": [], "color": []}, []
    for seed in range(cfg.bench):
        obs = world.reset(tasks.get("one_step").sample("id", world_lib.episode_rng(seed, 0)), tasks.load)
        images = {"color": obs["third"], "color, jpeg q90": jpeg(obs["third"])}
        for name in world.registry:
            masks = {}
            for kind in errors:
                start = time.perf_counter()
                masks[kind] = (
                    ground_sim(name, obs["seg"], world.registry)
                    if kind == "sim"
                    else ground_color(name, images[kind], world_lib.COLORS)
                )[0]
                seconds.get(kind, []).append(time.perf_counter() - start)
            if name.endswith("tray"):  # a tray's 3D centre is its floor; compare boxes instead
                found = masks["color"] is not None
                box_px.append(
                    np.abs(np.subtract(mask_box(masks["color"]), mask_box(masks["sim"]))).max()
                    if found
                    else np.inf
                )
                continue
            # project() gives continuous coordinates (pixel j spans [j, j+1)); ours put centres on j
            uv = world_lib.project(world.body_pos(name), world.third_view, world.third_proj) - 0.5
            for kind, mask in masks.items():
                errors[kind].append(
                    np.inf if mask is None else np.linalg.norm(np.subtract(mask_centroid(mask), uv))
                )
    for kind, e in errors.items():
        timing = f"; {1000 * np.mean(seconds[kind]):.2f} ms per call" if kind in seconds else ""
        print(
            f"{kind:16s} centroid error mean {np.mean(e):.2f} px, max {np.max(e):.2f} px over "
            f"{len(e)} objects in {cfg.bench} scenes{timing}"
        )
    print(f"color tray boxes: corners within {np.max(box_px)} px of the exact box ({len(box_px)} trays)")


def main(cfg):
    if cfg.bench:  # the demo borrows the world of chapter zero to have a scene; nothing above needs it
        return bench(cfg, world_lib)
    world = world_lib.World()
    scene = tasks.get("one_step").sample("id", world_lib.episode_rng(cfg.seed, 0))
    result = common_lib.run_expert(world, scene, max_steps=120)
    episode = dict(
        result["data"], instruction=scene["instruction"], registry=dict(world.registry), scene=scene
    )
    frames = annotate(episode, grounder=cfg.grounder, colors=world_lib.COLORS)
    place_ts = [t for t, f in enumerate(frames) if f["phase"] == "place"]
    if not place_ts:
        raise world_lib.UserError(f"the expert never grasped in scene {cfg.seed}; try another --seed")
    pick_t, place_t = 0, place_ts[len(place_ts) // 2]  # the start, and mid-carry
    draw = lambda t, size=None: prompt_views(
        episode["third"][t], frames[t], cfg.overlay, variant_style=cfg.style, size=size
    )[-1]
    small = cv2.resize(draw(pick_t, size=64), (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_NEAREST)
    panels = [
        (episode["third"][pick_t], f"third-person, t={pick_t}"),
        (draw(pick_t), f"pick prompt, t={pick_t}"),
        (draw(place_t), f"place prompt, t={place_t}"),
        (small, "pick prompt at 64 px"),
        (episode["wrist"][place_t], f"wrist, t={place_t}"),
    ]
    if cfg.overlay == "direct":  # the policy never sees the clean observation
        panels = panels[1:]
    text = [
        f"{scene['instruction']}   (grounder {cfg.grounder}, style {cfg.style}, overlay {cfg.overlay})"
    ] + [f"t={t} {frames[t]['subtask']}: {frames[t]['json']}" for t in (pick_t, place_t)]
    canvas = np.full((IMAGE_SIZE + 26 + 18 * len(text), IMAGE_SIZE * len(panels), 3), 255, np.uint8)
    canvas[20 : 20 + IMAGE_SIZE] = np.concatenate([p for p, _ in panels], axis=1)  # (224, 224 * n, 3)
    lines = [(title, 4 + IMAGE_SIZE * i, 14) for i, (_, title) in enumerate(panels)]
    for line, x, y in lines + [(line, 4, IMAGE_SIZE + 36 + 18 * i) for i, line in enumerate(text)]:
        cv2.putText(canvas, line, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    os.makedirs(cfg.out, exist_ok=True)
    cv2.imwrite(figure := os.path.join(cfg.out, "prompts.png"), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    print("\n".join(text[1:]))
    keys = [t for t, f in enumerate(frames) if f["key_frame"]]
    print(f"key frames {keys} of {len(frames)}; figure: {figure}")


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
