"""tasks/kitchen.py: the bodies of the cluttered pick-and-place suite (tasks/pnp.py). Not a task.

Objects are a colour and a shape ("red mug"), built from tasks/sort.py's parts with its builder: the parts as
one visual shape, their bounding box as the one collision shape, so every object grasps as a box does. Sources
(a plate, a tray, a placemat, a cutting board) are flat bodies an object stands on; destinations (a bowl, a
basket, a pan, a tray, a pot) are containers it goes into. Every body is a few boxes: TinyRenderer's cost
grows with faces.
"""

import importlib

import numpy as np
import pybullet

world_lib = importlib.import_module("00_world")
sort = importlib.import_module("tasks.sort")  # the shape library: parts, their bounding boxes, the builder
COLORS = world_lib.COLORS


# --- The objects: colour x shape, from tasks/sort.py's parts ------------------------------------------
# A part: (shape, size_m, offset_m, rgb[, yaw]) as in tasks/sort.py. Every object is at most 9.5 cm long (x)
# and 5.5 cm wide (y) at yaw 0; YAW_RAD keeps it under 7 cm across the fingers, which open to 8 cm.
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
# Sources are named by their kind alone (one of each at most); destinations by colour and kind ("teal bowl"),
# in colours no object takes, so that a colour word names an object or a container, never both.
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


def spoken(kind):
    return kind.replace("_", " ")  # cutting_board -> "cutting board"


# --- Building the bodies: every body a few boxes ----------------------------------------------------------
def boxes(world, parts, mass=0.0, pos=(0, 0, 0)):
    """One rigid body of boxes, parts = [(centre, half extents, rgb, yaw)]: one id in the segmentation
    buffer."""
    kinds = [pybullet.GEOM_BOX] * len(parts)
    turns = [pybullet.getQuaternionFromEuler([0, 0, p[3]]) for p in parts]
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
        handle = ((INNER_HALF_M + 0.035, 0, 0.012), (0.03, 0.009, 0.005), darker(rgb, 0.4), 0.0)
        return octagon(rgb, wall) + [handle]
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


def object_parts(name, scale=1.0):
    """The parts of "red mug", every size and offset times `scale` (tasks/clutter.py's object_scale)."""
    color, shape = name.split(" ", 1)
    parts = SHAPE_PARTS[shape](COLORS[color])
    if scale == 1.0:
        return parts
    times = lambda v: tuple(scale * np.asarray(v, float)) if isinstance(v, (tuple, list)) else scale * v
    return [(shape, times(size), times(offset), *rest) for shape, size, offset, *rest in parts]


def load(world, scene):
    """The containers (static), then the objects (50 g) on them or on the table, each named in the
    registry; the objects at the scene's object_scale (a scene records it only when it is not 1)."""
    scale = scene.get("knobs", {}).get("object_scale", 1.0)
    for box in scene["containers"]:
        if box["role"] == "source":
            parts = source_parts(box["kind"], SOURCES[box["kind"]]["slots"])
        else:
            parts = destination_parts(box["kind"], COLORS[box["color"]])
        world.registry[box["name"]] = boxes(world, parts, pos=[*box["xy"], 0.0])
    for obj in scene["objects"]:
        base_z = SOURCES[obj["on"]]["top_m"] if obj["on"] else 0.0
        world.registry[obj["name"]] = sort.build_object(
            world, obj["name"], obj["xy"], obj["yaw"], object_parts(obj["name"], scale), base_z
        )
