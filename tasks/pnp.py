"""tasks/pnp.py: "pick up the red mug from the plate and place it in the teal bowl": cluttered pick-and-place.

The paper's Table 3 runs on RoboCasa's GR1 tabletop suite: "PnP Novel From {Cuttingboard, Placemat, Tray, Plate}
To {Bowl, Basket, Pan, ...}", with novel objects, distracting objects and containers, and random positions. This
file is that suite in small. An object stands on a source (a plate, a tray, a placemat or a cutting board) among
5-8 objects, and goes into a destination container (a bowl, a basket, a pan or a tray) in a row of containers.
The scene is built so that only the right target can be followed:
  * look-alike objects: distractors share the target's colour ("red can") or its shape ("blue mug"), so the
    instruction needs both words, and so does the policy;
  * look-alike containers: beside the goal stand one of its kind in another colour and one of its colour of
    another kind, a few centimetres apart (DIFFICULTY's container_gap_m);
  * other sources with objects of their own.
The grasp stays easy on purpose: every object's collision shape is its bounding box (tasks/sort.py's builder),
at most 7 cm across the fingers, standing where the open fingers touch nothing else. What is hard is choosing
the object and the container, which is what the paper's prompts are for.

    layout (camera's view: the robot at the top, the camera below the table's far edge)

        row x 0.33:   [ . ] [plate: mug] [ . ] [ placemat: can  ball ]       objects on a lattice of slots,
        row x 0.45:   [ . ] [ bottle ] [ . ] [ . ] [ tray: carton ]         sources under some of them
        row x 0.64:        ( teal pan ) ( teal bowl ) ( navy bowl )          the goal row, containers 3 cm apart

Task variants (RoboCasa's task names) and splits:
    plate_to_bowl, placemat_to_basket, cutting_board_to_pan, tray_to_bowl, plate_to_basket, cutting_board_to_tray
    id:           the training distribution: every variant, training shapes, the lattice of id slots
    <variant>:    id restricted to one variant (an evaluation cell per variant)
    ood_object:   the target is a shape no demo showed (a shoe, a duck, a dumbbell, a light bulb)
    ood_position: the objects and sources stand on a lattice shifted by half a slot, where no demo put one

Difficulty is data: DIFFICULTY holds the knobs (distractor count, look-alike share, goal distractors, container
gap, other sources); every split reads them, and tools/pnp_calibration.py sets them through the environment
variable PNP_DIFFICULTY (a JSON object of knob values) for the chapters it runs as subprocesses.

Evaluation cost, and the cells proposed for make paper (`python tools/pnp_calibration.py cost`, measured on the
2-core machine while other jobs loaded it, load average ~5; one_step's same loop ran at 68-75 steps/s beside it):
    the world with both views rendered once per 8-step chunk (what a policy reads): 34-75 control steps/s, about
    half of one_step's; the expert alone (05_rollout --policy expert, no rendering): 65-163 steps/s
    cells: the 6 variants in id + ood_object + ood_position = 8 cells x 50 episodes = 400 episodes a checkpoint,
    evaluated with --max-steps 80 (the expert needs ~35 steps; 120 would make every failure cost half as much again)
    a policy episode = its steps at the world's cost + 6 ms per chunk of 8: at 75 steps/s ~0.49 s for a success
    (35 steps), ~1.13 s for a timeout (80); at 50% success 400 x 0.81 s = ~5.4 min of one core a checkpoint
    (~11 min at the loaded 34 steps/s), under the 15 minutes asked for; 7 variants x 5 training seeds = 35
    checkpoints: ~3.2 h of one core (~1.6 h on two), up to twice that on a loaded machine.
The expert: 720 of 720 episodes (40 per variant x split) and 180 of 180 with a missed first grasp and a retry
(results/pnp/EXPERT.md, `python tools/pnp_calibration.py expert`).
"""

import dataclasses
import importlib
import json
import os

import numpy as np
import pybullet

world_lib = importlib.import_module("00_world")  # the shared pieces; 00_world loads this file only when asked
common = importlib.import_module("tasks.common")  # the shared failures and success checks
one_step = importlib.import_module("tasks.one_step")  # the waypoint follower the expert extends
sort = importlib.import_module(
    "tasks.sort"
)  # the shape library: parts, their bounding boxes, pybullet shapes
COLORS = world_lib.COLORS


# --- The task's contract ----------------------------------------------------------------------------
# A stand-in for tasks/base.py's TaskSpec until that contract lands: the same fields, nothing else.
@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str  # the task's name in tasks.TASKS
    gym_id: str  # its Gymnasium id
    splits: dict  # split name -> what the sampler draws from
    templates: tuple  # the instruction's phrasings
    demo_seed: int  # the scene seed of its demos (evaluation uses seeds below 00_world.DEMO_SEED)
    planner_event: str = "gripper"  # the planner's event (01_planner.EventDetector)
    knowledge: dict = dataclasses.field(default_factory=dict)  # what the planner must know (none here)


# --- Difficulty: the knobs a rule in code sets (tools/pnp_calibration.py) -----------------------------
# Every knob changes what must be found, never how hard a grasp is (sizes and spacing of the objects stay).
DIFFICULTY = dict(
    objects=(5, 8),  # objects per scene, drawn uniformly in [low, high] (the lattice holds at most 8)
    lookalike_share=0.5,  # share of distractors that share the target's colour or its shape (at least one each)
    goal_distractors=2,  # containers beside the goal: its kind in another colour, its colour in another kind, ...
    container_gap_m=0.03,  # free space between neighbouring containers of the goal row
    other_sources=1,  # sources besides the target's (with objects of their own)
)
KNOB_RANGES = dict(
    objects=(2, 8),
    lookalike_share=(0.0, 1.0),
    goal_distractors=(0, 3),
    container_gap_m=(0.01, 0.06),
    other_sources=(0, 2),
)  # what the layout can hold: more would not fit the camera's view
DIFFICULTY_ENV = "PNP_DIFFICULTY"
GOAL_ROW_HALF_MAX_M = (
    0.28  # the goal row's outer walls this far from the centre line: inside the camera's view
)


def goal_row_half_m(knobs):
    """Half the goal row's width (outer walls) for these knobs, before its random shift sideways."""
    pitch = 2 * (INNER_HALF_M + WALL_T_M) + knobs["container_gap_m"]
    return knobs["goal_distractors"] * pitch / 2 + INNER_HALF_M + WALL_T_M


def difficulty():
    """DIFFICULTY with the knob values of the environment variable PNP_DIFFICULTY (JSON) on top. A value out of
    KNOB_RANGES, or an unknown knob, is a UserError: a typo must not silently run the default suite."""
    knobs = dict(DIFFICULTY)
    text = os.environ.get(DIFFICULTY_ENV, "")
    if not text:
        return knobs
    try:
        given = json.loads(text)
    except json.JSONDecodeError:
        raise world_lib.UserError(f"{DIFFICULTY_ENV} must be a JSON object of knobs, got {text!r}") from None
    for name, value in given.items():
        if name not in KNOB_RANGES:
            raise world_lib.UserError(
                f"{DIFFICULTY_ENV}: unknown knob {name!r}; knobs: {', '.join(KNOB_RANGES)}"
            )
        low, high = KNOB_RANGES[name]
        values = value if isinstance(value, (list, tuple)) else [value]
        if not all(low <= v <= high for v in values):
            raise world_lib.UserError(f"{DIFFICULTY_ENV}: {name} must be in [{low}, {high}], got {value!r}")
        knobs[name] = tuple(value) if isinstance(value, list) else value
    if goal_row_half_m(knobs) > GOAL_ROW_HALF_MAX_M:
        raise world_lib.UserError(
            f"{DIFFICULTY_ENV}: {knobs['goal_distractors']} goal distractors "
            f"{knobs['container_gap_m']} m apart make a goal row wider than the camera sees"
        )
    return knobs


# --- The objects: colour x shape, from tasks/sort.py's parts ------------------------------------------
# A part: (shape, size_m, offset_m, rgb[, yaw]) as in tasks/sort.py. Every object is at most 9.5 cm long (x) and
# 5.5 cm wide (y) at yaw 0; YAW_RAD keeps it under 7 cm across the fingers, which open to 8 cm.
def darker(rgb, f=0.6):
    return tuple(int(c * f) for c in rgb)


SHAPE_PARTS = {  # shape name -> rgb -> parts
    "mug": lambda rgb: sort.cup(rgb),
    "can": lambda rgb: [
        ("up", (0.024, 0.068), (0, 0, 0), rgb),
        ("up", (0.02, 0.004), (0, 0, 0.035), darker(rgb)),
    ],
    "bottle": lambda rgb: [
        ("rod", (0.022, 0.062), (-0.012, 0, 0), rgb),
        ("rod", (0.01, 0.028), (0.033, 0, 0), darker(rgb)),
    ],
    "carton": lambda rgb: [
        ("box", (0.022, 0.022, 0.03), (0, 0, -0.006), rgb),
        ("box", (0.022, 0.006, 0.006), (0, 0, 0.03), darker(rgb)),
    ],
    "ball": lambda rgb: [("ball", 0.026, (0, 0, 0), rgb)],
    "block": lambda rgb: [("box", (0.04, 0.02, 0.016), (0, 0, 0), rgb)],
    # novel shapes: only ood_object's targets take them (no demo shows one)
    "shoe": lambda rgb: sort.shoe(rgb),
    "duck": lambda rgb: [
        ("ball", 0.021, (-0.006, 0, -0.004), rgb),
        ("ball", 0.013, (0.017, 0, 0.016), rgb),
        ("box", (0.007, 0.004, 0.003), (0.033, 0, 0.016), sort.ORANGE),
    ],
    "dumbbell": lambda rgb: [
        ("ball", 0.019, (-0.025, 0, 0), rgb),
        ("ball", 0.019, (0.025, 0, 0), rgb),
        ("rod", (0.008, 0.032), (0, 0, 0), darker(rgb)),
    ],
    "light bulb": lambda rgb: [
        ("ball", 0.025, (0.014, 0, 0), rgb),
        ("rod", (0.012, 0.028), (-0.022, 0, 0), (170, 170, 170)),
    ],
}
TRAIN_SHAPES = ("mug", "can", "bottle", "carton", "ball", "block")
NOVEL_SHAPES = ("shoe", "duck", "dumbbell", "light bulb")
OBJECT_COLORS = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "cyan")
YAW_RAD = 0.2


# --- The containers: sources the object stands on, destinations it goes into -----------------------------
# Sources are named by their kind alone (one of each at most); destinations by colour and kind ("teal bowl"), in
# colours no object takes, so that a colour word names an object or a container, never both.
SOURCES = dict(  # kind -> slots it spans (along y), its rgb, its height (what an object on it stands on)
    plate=dict(slots=1, rgb=(170, 175, 190), top_m=0.008),
    tray=dict(slots=1, rgb=(80, 80, 95), top_m=0.004),
    placemat=dict(slots=2, rgb=(150, 60, 90), top_m=0.003),
    cutting_board=dict(slots=2, rgb=(190, 150, 100), top_m=0.014),
)
DESTINATIONS = dict(  # kind -> wall height; every destination's inside is 12 cm across (as 00_world's trays)
    bowl=dict(wall_m=0.035),
    basket=dict(wall_m=0.045),
    pan=dict(wall_m=0.02),
    tray=dict(wall_m=0.02),
    pot=dict(wall_m=0.05),  # pots stand only as distractors
)
CONTAINER_COLORS = ("teal", "navy", "brown", "olive", "magenta", "lime")
INNER_HALF_M, WALL_T_M = 0.06, 0.005  # half the inside of a destination, its wall thickness
VARIANTS = {  # RoboCasa's names: "PnP from plate to bowl", ...  -> (source kind, destination kind)
    "plate_to_bowl": ("plate", "bowl"),
    "placemat_to_basket": ("placemat", "basket"),
    "cutting_board_to_pan": ("cutting_board", "pan"),
    "tray_to_bowl": ("tray", "bowl"),
    "plate_to_basket": ("plate", "basket"),
    "cutting_board_to_tray": ("cutting_board", "tray"),
}


def spoken(kind):
    return kind.replace("_", " ")  # cutting_board -> "cutting board"


# --- The splits ---------------------------------------------------------------------------------------
# The slots: a lattice of 12 cm pitch (the open fingers reach 5 cm to each side of an object; no neighbour is
# nearer than 8 cm). ood_position's lattice sits half a pitch away from id's in x and y: no demo put anything there.
ID_ROWS_M, ID_COLS_M = (0.33, 0.45), (-0.24, -0.12, 0.0, 0.12, 0.24)
OOD_ROWS_M, OOD_COLS_M = (0.39, 0.51), (-0.18, -0.06, 0.06, 0.18)
GOAL_ROW_X_M = 0.64  # the destinations' row, beyond the objects
SPLITS = {
    "id": dict(
        variants=tuple(VARIANTS),
        shapes=TRAIN_SHAPES,
        target_shapes=TRAIN_SHAPES,
        rows=ID_ROWS_M,
        cols=ID_COLS_M,
    )
}
SPLITS.update({name: {**SPLITS["id"], "variants": (name,)} for name in VARIANTS})
SPLITS["ood_object"] = {**SPLITS["id"], "target_shapes": NOVEL_SHAPES, "shapes": TRAIN_SHAPES + NOVEL_SHAPES}
SPLITS["ood_position"] = {**SPLITS["id"], "rows": OOD_ROWS_M, "cols": OOD_COLS_M}
EVAL_SPLITS = (*VARIANTS, "ood_object", "ood_position")  # the cells proposed for make paper (docstring)
TEMPLATES = (
    "pick up the {obj} from the {src} and place it in the {loc}",
    "take the {obj} from the {src} and put it in the {loc}",
    "move the {obj} from the {src} to the {loc}",
)
TASK = TaskSpec(
    name="pnp", gym_id="VPVLA/PnP-v0", splits=SPLITS, templates=TEMPLATES, demo_seed=world_lib.DEMO_SEED + 6
)  # one_step 1000, ..., hook 1004, sort 1005
DEMO_SEED = TASK.demo_seed


# --- The scene: sources and objects on the lattice, the goal row --------------------------------------
def draw_objects(rng, count, shapes, target_shapes, share):
    """The target first, then distractors: the first look-alike shares its colour, the second its shape, and so
    on in turn; the rest share neither. Every (colour, shape) once, so a name means one object."""
    target = (str(rng.choice(OBJECT_COLORS)), str(rng.choice(target_shapes)))
    lookalikes = min(count - 1, max(int(round(share * (count - 1))), 2 if share > 0 else 0))
    drawn = [target]
    for i in range(count - 1):
        if i < lookalikes and i % 2 == 0:  # the target's colour, another shape
            pool = [(target[0], s) for s in shapes if s != target[1]]
        elif i < lookalikes:  # the target's shape, another colour
            pool = [(c, target[1]) for c in OBJECT_COLORS if c != target[0]]
        else:
            pool = [(c, s) for c in OBJECT_COLORS for s in shapes if c != target[0] and s != target[1]]
        pool = [p for p in pool if p not in drawn]
        drawn.append(pool[int(rng.integers(len(pool)))])
    return drawn


def draw_goal_row(rng, goal_kind, distractors):
    """The goal container, then its look-alikes: its kind in another colour, its colour in another kind, then
    any other (colour, kind); unique names."""
    goal = (str(rng.choice(CONTAINER_COLORS)), goal_kind)
    row, kinds = [goal], list(DESTINATIONS)
    for i in range(distractors):
        if i == 0:
            pool = [(c, goal_kind) for c in CONTAINER_COLORS if c != goal[0]]
        elif i == 1:
            pool = [(goal[0], k) for k in kinds if k != goal_kind]
        else:
            pool = [(c, k) for c in CONTAINER_COLORS for k in kinds if c != goal[0] and k != goal_kind]
        pool = [p for p in pool if p not in row]
        row.append(pool[int(rng.integers(len(pool)))])
    return row


def place_sources(rng, kinds, rows, cols):
    """Each source on free slots of one row (two y-neighbours for a two-slot source) -> {kind: [slots]}."""
    free, placed = {(r, c) for r in range(len(rows)) for c in range(len(cols))}, {}
    for kind in kinds:
        span = SOURCES[kind]["slots"]
        options = [
            [(r, c + k) for k in range(span)] for r in range(len(rows)) for c in range(len(cols) - span + 1)
        ]
        options = [o for o in options if all(s in free for s in o)]
        placed[kind] = options[int(rng.integers(len(options)))]
        free -= set(placed[kind])
    return placed


def sample(split, rng, colors=None, shapes=None):
    """One scene of the split: a variant, its sources, the objects on the slots, the goal row."""
    if colors or shapes:
        raise world_lib.UserError(
            "--colors and --shapes choose the cubes of the tabletop tasks; the pnp task's "
            "objects are drawn by its split and its DIFFICULTY (tasks/pnp.py)"
        )
    spec, knobs = SPLITS[split], difficulty()
    return sample_variant(str(rng.choice(spec["variants"])), split, rng, knobs)


def sample_variant(variant, split, rng, knobs=None):
    """One scene of `variant` under the split's pools (the tests call this for every variant x split)."""
    spec, knobs = SPLITS[split], knobs or difficulty()
    rows, cols = spec["rows"], spec["cols"]
    source_kind, goal_kind = VARIANTS[variant]
    others = [str(k) for k in rng.permutation([k for k in SOURCES if k != source_kind])][
        : knobs["other_sources"]
    ]
    sources = place_sources(rng, [source_kind] + others, rows, cols)
    low, high = knobs["objects"]
    count = min(int(rng.integers(low, high + 1)), len(rows) * len(cols))
    drawn = draw_objects(rng, count, spec["shapes"], spec["target_shapes"], knobs["lookalike_share"])
    target_slot = sources[source_kind][int(rng.integers(len(sources[source_kind])))]
    free = [(r, c) for r in range(len(rows)) for c in range(len(cols)) if (r, c) != target_slot]
    slots = [target_slot] + [free[i] for i in rng.permutation(len(free))[: count - 1]]
    on_source = {slot: kind for kind, taken in sources.items() for slot in taken}
    objects = []
    for (color, shape), (r, c) in zip(drawn, slots):
        jitter = rng.uniform(-0.012, 0.012, size=2)  # +-1.2 cm in a 12 cm slot
        objects.append(
            dict(
                name=f"{color} {shape}",
                color=color,
                shape=shape,
                on=on_source.get((r, c)),
                xy=(rows[r] + float(jitter[0]), cols[c] + float(jitter[1])),
                yaw=float(rng.uniform(-YAW_RAD, YAW_RAD)),
            )
        )
    containers = []
    for kind, taken in sources.items():  # a source's centre: the middle of its slots
        xy = np.mean([(rows[r], cols[c]) for r, c in taken], axis=0)
        containers.append(
            dict(name=spoken(kind), kind=kind, role="source", color=None, xy=tuple(map(float, xy)))
        )
    row = draw_goal_row(rng, goal_kind, knobs["goal_distractors"])
    pitch = 2 * (INNER_HALF_M + WALL_T_M) + knobs["container_gap_m"]
    shift = min(0.03, GOAL_ROW_HALF_MAX_M - goal_row_half_m(knobs))  # up to 3 cm sideways, never out of view
    centre_y = float(rng.uniform(-shift, shift))
    order = rng.permutation(len(row))  # where the goal stands in the row
    for i, ((color, kind), k) in enumerate(zip(row, order)):
        y = centre_y + (k - (len(row) - 1) / 2) * pitch
        containers.append(
            dict(
                name=f"{color} {kind}",
                kind=kind,
                role="goal" if i == 0 else "distractor",
                color=color,
                xy=(GOAL_ROW_X_M + float(rng.uniform(-0.01, 0.01)), y),
            )
        )
    target, goal = objects[0]["name"], f"{row[0][0]} {row[0][1]}"
    instruction = TEMPLATES[int(rng.integers(len(TEMPLATES)))].format(
        obj=target, src=spoken(source_kind), loc=goal
    )
    return dict(
        split=split,
        task="pnp",
        variant=variant,
        objects=[objects[i] for i in rng.permutation(count)],
        containers=containers,
        pairs=[[target, goal]],
        target_object=target,
        target_location=goal,
        source=spoken(source_kind),
        instruction=instruction,
        place_cell=None,
        knobs=knobs,
    )


# --- Building the scene: every body a few boxes (TinyRenderer's cost grows with faces) -------------------
def boxes(world, parts, mass=0.0, pos=(0, 0, 0)):
    """One rigid body of boxes, parts = [(centre, half extents, rgb, yaw)]: one id in the segmentation buffer."""
    kinds, turns = (
        [pybullet.GEOM_BOX] * len(parts),
        [pybullet.getQuaternionFromEuler([0, 0, p[3]]) for p in parts],
    )
    halves, centres = [list(p[1]) for p in parts], [list(p[0]) for p in parts]
    col = world.pb.createCollisionShapeArray(
        kinds, halfExtents=halves, collisionFramePositions=centres, collisionFrameOrientations=turns
    )
    vis = world.pb.createVisualShapeArray(
        kinds,
        halfExtents=halves,
        visualFramePositions=centres,
        visualFrameOrientations=turns,
        rgbaColors=[[c / 255 for c in p[2]] + [1] for p in parts],
    )
    return world.pb.createMultiBody(mass, col, vis, basePosition=list(pos))


def disc(rgb, radius, thick_m):
    """A regular octagon of apothem `radius`: the union of four bars turned by 45 degrees."""
    return [
        ((0, 0, thick_m / 2), (radius, radius * np.tan(np.pi / 8), thick_m / 2), rgb, a)
        for a in np.arange(4) * np.pi / 4
    ]


def octagon(rgb, wall_m, radius=INNER_HALF_M, t=WALL_T_M):
    """A round container: 8 wall boxes (its inside `radius` from the centre) on an octagonal floor."""
    apothem, side = radius + t / 2, 2 * (radius + t) * np.tan(np.pi / 8)
    walls = [
        ((apothem * np.cos(a), apothem * np.sin(a), wall_m / 2), (t / 2, side / 2, wall_m / 2), rgb, a)
        for a in np.arange(8) * np.pi / 4
    ]
    return disc(darker(rgb, 0.8), radius, 0.004) + walls


def square(rgb, wall_m, half=INNER_HALF_M, t=WALL_T_M):
    """A square container: a floor and four walls."""
    h, z = half + t, wall_m / 2
    return [
        ((0, 0, 0.002), (h, h, 0.002), darker(rgb, 0.8), 0.0),
        ((-h + t / 2, 0, z), (t / 2, h, z), rgb, 0.0),
        ((h - t / 2, 0, z), (t / 2, h, z), rgb, 0.0),
        ((0, -h + t / 2, z), (h - t, t / 2, z), rgb, 0.0),
        ((0, h - t / 2, z), (h - t, t / 2, z), rgb, 0.0),
    ]


def destination_parts(kind, rgb):
    """A destination's parts, its inside centred on the body's origin (the expert lowers over it)."""
    wall = DESTINATIONS[kind]["wall_m"]
    if kind == "bowl":
        return octagon(rgb, wall)
    if kind == "pot":  # a tall round pot with two handles along x
        return octagon(rgb, wall) + [
            ((s * (INNER_HALF_M + 0.012), 0, wall - 0.01), (0.008, 0.02, 0.004), darker(rgb), 0.0)
            for s in (-1, 1)
        ]
    if kind == "pan":  # a low round pan, its handle toward the camera
        return octagon(rgb, wall) + [
            ((INNER_HALF_M + 0.035, 0, 0.012), (0.03, 0.009, 0.005), darker(rgb, 0.4), 0.0)
        ]
    if kind == "basket":  # tall square walls under a dark rim
        rim = [
            ((x, y, wall + 0.003), (hx, hy, 0.003), darker(rgb, 0.5), 0.0)
            for x, y, hx, hy in (
                (-INNER_HALF_M, 0, WALL_T_M, INNER_HALF_M),
                (INNER_HALF_M, 0, WALL_T_M, INNER_HALF_M),
                (0, -INNER_HALF_M, INNER_HALF_M, WALL_T_M),
                (0, INNER_HALF_M, INNER_HALF_M, WALL_T_M),
            )
        ]
        return square(rgb, wall) + rim
    return square(rgb, wall)  # tray


def source_parts(kind, slots):
    """A flat source under its slots (a tray's low walls stand 1 cm high, clear of the open fingers)."""
    rgb, top, half_y = SOURCES[kind]["rgb"], SOURCES[kind]["top_m"], 0.055 + 0.06 * (slots - 1)
    if kind == "plate":
        return disc(rgb, 0.058, top)
    if kind == "tray":
        return [((0, 0, top / 2), (0.065, 0.065, top / 2), rgb, 0.0)] + [
            ((x, y, 0.006), (hx, hy, 0.006), darker(rgb, 0.7), 0.0)
            for x, y, hx, hy in (
                (-0.063, 0, 0.002, 0.065),
                (0.063, 0, 0.002, 0.065),
                (0, -0.063, 0.065, 0.002),
                (0, 0.063, 0.065, 0.002),
            )
        ]
    return [((0, 0, top / 2), (0.055, half_y, top / 2), rgb, 0.0)]  # placemat, cutting board


def object_parts(name):
    color, shape = name.split(" ", 1)
    return SHAPE_PARTS[shape](COLORS[color])


def build_object(world, parts, xy, yaw, base_z):
    """tasks/sort.py's object: the parts as one visual shape, their bounding box as its one collision shape
    (it rests without rolling and grasps as a box does), standing at base_z."""
    parts = [
        (shape, size, np.array(offset, float), rgb, turn[0] if turn else 0.0)
        for shape, size, offset, rgb, *turn in parts
    ]
    lo = np.min([p[2] - sort.part_half_extents(p[0], p[1], p[4]) for p in parts], axis=0)
    hi = np.max([p[2] + sort.part_half_extents(p[0], p[1], p[4]) for p in parts], axis=0)
    lying = pybullet.getQuaternionFromEuler(
        [0, np.pi / 2, 0]
    )  # a cylinder's axis is its z: rods and pills lie on x
    turns = [pybullet.getQuaternionFromEuler([0, 0, p[4]]) for p in parts]
    vis = world.pb.createVisualShapeArray(
        shapeTypes=[sort.SHAPES[p[0]] for p in parts],
        halfExtents=[p[1] if p[0] == "box" else [0] * 3 for p in parts],
        radii=[p[1] if p[0] == "ball" else 0 if p[0] == "box" else p[1][0] for p in parts],
        lengths=[p[1][1] if p[0] in ("up", "rod", "pill") else 0 for p in parts],
        rgbaColors=[[c / 255 for c in p[3]] + [1] for p in parts],
        visualFramePositions=[list(p[2] - (lo + hi) / 2) for p in parts],
        visualFrameOrientations=[
            pybullet.multiplyTransforms([0] * 3, q, [0] * 3, lying)[1] if p[0] in ("rod", "pill") else q
            for p, q in zip(parts, turns)
        ],
    )
    col = world.pb.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list((hi - lo) / 2))
    body = world.pb.createMultiBody(
        0.05,
        col,
        vis,
        basePosition=[*xy, base_z + (hi - lo)[2] / 2 + 0.001],
        baseOrientation=world.pb.getQuaternionFromEuler([0, 0, yaw]),
    )
    world.pb.changeDynamics(
        body, -1, lateralFriction=1.5, spinningFriction=0.01
    )  # 50 g, as grippy as the fingers
    return body


def load(world, scene):
    """The containers (static), then the objects (50 g) on them or on the table, each named in the registry."""
    for box in scene["containers"]:
        if box["role"] == "source":
            slots = SOURCES[box["kind"]]["slots"]
            world.registry[box["name"]] = boxes(
                world, source_parts(box["kind"], slots), pos=[*box["xy"], 0.0]
            )
        else:
            world.registry[box["name"]] = boxes(
                world, destination_parts(box["kind"], COLORS[box["color"]]), pos=[*box["xy"], 0.0]
            )
    for obj in scene["objects"]:
        base_z = SOURCES[obj["on"]]["top_m"] if obj["on"] else 0.0
        world.registry[obj["name"]] = build_object(
            world, object_parts(obj["name"]), obj["xy"], obj["yaw"], base_z
        )


# --- The expert: one_step's waypoint follower, grasping at the object's centre ----------------------------
class Expert(one_step.Expert):
    """Reach, descend to the object's centre height, close, lift, carry over the goal's centre, lower until the
    object clears the walls, open, retreat. miss=True: the first grasp closes on air MISS_OFFSET_M in front of
    or behind the object (whichever side is farther from every other body), lifts, opens and tries again."""

    MISS_OFFSET_M = 0.07

    def half_height(self, name):
        (_, _, z1), (_, _, z2) = self.world.pb.getAABB(self.world.registry[name])
        return (z2 - z1) / 2

    def grasp(self, obj_name):
        (x, y, z), settle = self.world.body_pos(obj_name), self.SETTLE_STEPS
        grasp_z = max(z, 0.02)  # the fingertips' centre at the object's: never on the table
        steps = [
            ("reach", [x, y, self.HOVER_Z_M], 0.0, 0),
            ("descend", [x, y, grasp_z], 0.0, 0),
            ("grasp", [x, y, grasp_z], 1.0, settle),
            ("lift", [x, y, self.CARRY_Z_M], 1.0, 0),
        ]
        if self.miss and self.pair == 0:
            others = [self.world.body_pos(n)[:2] for n in self.world.registry if n != obj_name]
            clearance = lambda mx: min(np.linalg.norm(np.subtract(o, (mx, y))) for o in others)
            miss_x = max((x - self.MISS_OFFSET_M, x + self.MISS_OFFSET_M), key=clearance)
            steps = (
                [(f"miss {name}", [miss_x, xyz[1], xyz[2]], grip, s) for name, xyz, grip, s in steps]
                + [("miss reopen", [miss_x, y, self.CARRY_Z_M], 0.0, settle)]
                + steps
            )
        return steps

    def plan(self):
        obj_name, place_name = self.world.scene["pairs"][self.pair]
        steps, (px, py) = self.grasp(obj_name), self.world.body_pos(place_name)[:2]
        kind = next(c["kind"] for c in self.world.scene["containers"] if c["name"] == place_name)
        release_z = max(self.RELEASE_Z_M, DESTINATIONS[kind]["wall_m"] + self.half_height(obj_name) + 0.02)
        return steps + [
            ("carry", [px, py, self.CARRY_Z_M], 1.0, 0),
            ("lower", [px, py, release_z], 1.0, 0),
            ("release", [px, py, release_z], 0.0, self.SETTLE_STEPS),
            ("retreat", [px, py, self.CARRY_Z_M], 0.0, 0),
        ]


# --- Success and failure ----------------------------------------------------------------------------
RESTING_BELOW_M = 0.065  # an object's centre this low rests on the table, a source or a container's floor
INSIDE_MARGIN_M = 0.012  # the centre this far inside a container's walls counts as in it


def resting_in(world, obj_name):
    """The destination whose inside holds the object's centre, resting (low), or None."""
    obj = world.body_pos(obj_name)
    if obj[2] >= RESTING_BELOW_M:
        return None
    for box in world.scene["containers"]:
        if box["role"] != "source" and np.all(
            np.abs(obj[:2] - world.body_pos(box["name"])[:2]) < INNER_HALF_M - INSIDE_MARGIN_M
        ):
            return box["name"]
    return None


def released(world, obj_name):
    """Let go: the gripper open and no finger on the object."""
    return world.finger_width_m() > world_lib.GRIPPER_CLOSED_BELOW_M and not common.touching(world, obj_name)


def evaluate(world):
    """-> dict(success, done, reason, credit, and the facts that explain it). Once the target has been lifted and
    let go, resting: in the goal, success; in another destination, wrong_container; anywhere else (the table, a
    source), misplaced. Lifting another object is wrong_object (tasks/common.py's shared failures, asked first);
    at a timeout, common.timeout_reason tells missed_grasp (closed, never lifted) and dropped (lifted, not held)."""
    target, goal = world.scene["target_object"], world.scene["target_location"]
    lifted, let_go = target in world.lifted, released(world, target)
    rests_in, low = resting_in(world, target), bool(world.body_pos(target)[2] < RESTING_BELOW_M)
    facts = dict(target_lifted=lifted, target_released=let_go, target_in=rests_in)
    if not (lifted and let_go and low):
        return dict(success=False, done=False, reason="", credit=0.0, **facts)
    reason = "success" if rests_in == goal else "wrong_container" if rests_in else "misplaced"
    return dict(
        success=reason == "success", done=True, reason=reason, credit=float(reason == "success"), **facts
    )


def status(world):
    """(done, success, reason, credit), the form tasks/common.episode_status reads: evaluate's first four facts."""
    facts = evaluate(world)
    return facts["done"], facts["success"], facts["reason"], facts["credit"]
