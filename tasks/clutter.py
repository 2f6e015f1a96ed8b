"""tasks/clutter.py: how cluttered a pnp scene is (tasks/pnp.py), and the draws that make it so. Not a task.

DIFFICULTY holds the knobs (distractor count, look-alike share, goal distractors, container gap, other
sources, object size); tools/pnp_calibration.py sets them through the environment variable PNP_DIFFICULTY (a
JSON object of knob values) for the chapters it runs as subprocesses. The draws pick the look-alikes: objects
that share the target's colour or its shape, containers that share the goal's kind or its colour.
"""

import importlib
import json
import os

world_lib = importlib.import_module("00_world")
kitchen = importlib.import_module("tasks.kitchen")  # the objects and containers the draws choose from
INNER_HALF_M, WALL_T_M = kitchen.INNER_HALF_M, kitchen.WALL_T_M


# --- Difficulty: the knobs a rule in code sets (tools/pnp_calibration.py) -----------------------------
# Every knob but object_scale changes what must be found, never how hard a grasp is (the objects' sizes and
# spacing stay). Frozen at the point the calibration's rule chose, K8 (results/pnp_calibration/RESULTS.md):
# every object beside the target shares its colour or its shape, and the goal stands among three look-alike
# containers 1 cm apart. Before the freeze the default was K2: 5-8 objects, half of them look-alikes, two
# goal distractors 3 cm apart.
DIFFICULTY = dict(
    objects=(7, 8),  # objects per scene, drawn uniformly in [low, high] (the lattice holds at most 8)
    lookalike_share=1.0,  # share of distractors that share the target's colour or its shape (at least one
    #   each)
    goal_distractors=3,  # containers beside the goal: its kind in another colour, its colour in another kind,
    #   then any other
    container_gap_m=0.01,  # free space between neighbouring containers of the goal row
    other_sources=2,  # sources besides the target's (with objects of their own)
    object_scale=1.0,  # every object's size, all three axes (the same shape, smaller). Measured, not used by
    #   the calibration: a smaller object forgives no larger error across the fingers (they push an object
    #   into their gap either way) and a smaller one along them and above its centre (results/pnp/
    #   GRASP_TOLERANCE.md)
)
KNOB_RANGES = dict(
    objects=(2, 8),
    lookalike_share=(0.0, 1.0),
    goal_distractors=(0, 3),
    container_gap_m=(0.01, 0.06),
    other_sources=(0, 2),  # more would not fit the camera's view
    object_scale=(0.5, 1.0),
)  # larger would not fit the fingers; 0.5: the smallest measured
DIFFICULTY_ENV = "PNP_DIFFICULTY"
GOAL_ROW_HALF_MAX_M = 0.28  # the goal row's outer walls this far from the centre line: inside the camera's
#   view


def goal_row_half_m(knobs):
    """Half the goal row's width (outer walls) for these knobs, before its random shift sideways."""
    pitch = 2 * (INNER_HALF_M + WALL_T_M) + knobs["container_gap_m"]
    return knobs["goal_distractors"] * pitch / 2 + INNER_HALF_M + WALL_T_M


def difficulty():
    """DIFFICULTY with the knob values of the environment variable PNP_DIFFICULTY (JSON) on top. A value out
    of KNOB_RANGES, or an unknown knob, is a UserError: a typo must not silently run the default suite."""
    knobs, text = dict(DIFFICULTY), os.environ.get(DIFFICULTY_ENV, "")
    try:
        given = json.loads(text) if text else {}
    except json.JSONDecodeError:
        raise world_lib.UserError(f"{DIFFICULTY_ENV} must be a JSON object of knobs, got {text!r}") from None
    for name, value in given.items():
        if name not in KNOB_RANGES:
            raise world_lib.UserError(
                f"{DIFFICULTY_ENV}: unknown knob {name!r}; knobs: {', '.join(KNOB_RANGES)}"
            )
        low, high = KNOB_RANGES[name]
        if isinstance(DIFFICULTY[name], tuple) != isinstance(value, list):  # (low, high) knobs take a pair
            raise world_lib.UserError(
                f"{DIFFICULTY_ENV}: {name} must be "
                f"{'a pair' if isinstance(DIFFICULTY[name], tuple) else 'a number'} in "
                f"[{low}, {high}], got {value!r}"
            )
        if not all(low <= v <= high for v in (value if isinstance(value, (list, tuple)) else [value])):
            raise world_lib.UserError(f"{DIFFICULTY_ENV}: {name} must be in [{low}, {high}], got {value!r}")
        knobs[name] = tuple(value) if isinstance(value, list) else value
    if goal_row_half_m(knobs) > GOAL_ROW_HALF_MAX_M:
        raise world_lib.UserError(
            f"{DIFFICULTY_ENV}: {knobs['goal_distractors']} goal distractors "
            f"{knobs['container_gap_m']} m apart make a goal row wider than the camera "
            "sees"
        )
    return knobs


def recorded(knobs):
    """The knobs a scene records: object_scale only when it changes the objects, so that a scene at the
    default knobs (and a demo that stores it) is the same bytes whichever knobs this file offers besides."""
    return {k: v for k, v in knobs.items() if k != "object_scale" or v != DIFFICULTY["object_scale"]}


# --- The draws: look-alike objects and containers, sources on the lattice -------------------------
def draw_objects(rng, count, shapes, target_shapes, share):
    """The target first, then distractors: the first look-alike shares its colour, the second its shape, and
    so on in turn; the rest share neither. Every (colour, shape) once, so a name means one object."""
    colors = kitchen.OBJECT_COLORS
    target = (str(rng.choice(colors)), str(rng.choice(target_shapes)))
    lookalikes = min(count - 1, max(int(round(share * (count - 1))), 2 if share > 0 else 0))
    drawn = [target]
    for i in range(count - 1):
        if i < lookalikes and i % 2 == 0:  # the target's colour, another shape
            pool = [(target[0], s) for s in shapes if s != target[1]]
        elif i < lookalikes:  # the target's shape, another colour
            pool = [(c, target[1]) for c in colors if c != target[0]]
        else:
            pool = [(c, s) for c in colors for s in shapes if c != target[0] and s != target[1]]
        pool = [p for p in pool if p not in drawn]
        drawn.append(pool[int(rng.integers(len(pool)))])
    return drawn


def draw_goal_row(rng, goal_kind, distractors):
    """The goal container, then its look-alikes: its kind in another colour, its colour in another kind, then
    any other (colour, kind); unique names."""
    colors, kinds = kitchen.CONTAINER_COLORS, list(kitchen.DESTINATIONS)
    goal = (str(rng.choice(colors)), goal_kind)
    row = [goal]
    for i in range(distractors):
        if i == 0:
            pool = [(c, goal_kind) for c in colors if c != goal[0]]
        elif i == 1:
            pool = [(goal[0], k) for k in kinds if k != goal_kind]
        else:
            pool = [(c, k) for c in colors for k in kinds if c != goal[0] and k != goal_kind]
        pool = [p for p in pool if p not in row]
        row.append(pool[int(rng.integers(len(pool)))])
    return row


def place_sources(rng, kinds, rows, cols):
    """Each source on free slots of one row (two y-neighbours for a two-slot source) -> {kind: [slots]}."""
    free, placed = {(r, c) for r in range(len(rows)) for c in range(len(cols))}, {}
    for kind in kinds:
        span = kitchen.SOURCES[kind]["slots"]
        options = [
            [(r, c + k) for k in range(span)] for r in range(len(rows)) for c in range(len(cols) - span + 1)
        ]
        options = [o for o in options if all(s in free for s in o)]
        placed[kind] = options[int(rng.integers(len(options)))]
        free -= set(placed[kind])
    return placed
