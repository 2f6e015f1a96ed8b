"""tasks/sort.py: "sort the banana": the paper's waste-sorting categorisation (Sec. 4.4, appendix table
"Categorization results"), in small.

Three bins, one per waste category: green for recyclables, red for kitchen waste, navy for other waste (the
paper's box is black, but the prompts are drawn in black and white, so no scene entity is). Four to six
objects of several categories stand on the table; the instruction names one and never its bin: which bin is
right is world knowledge.
System 2 has it (TASK.knowledge gives 01_planner's stub VLM the category table; a real VLM has its own);
System 1 sees the object's words, the images and, for VP-VLA, the crosshair on the object and the box
on its bin.

Twelve training objects (4 per category, the paper's) and six novel ones (2 per category) for ood_object, with
the paper's traps: the red shoe has the black shoe's shape and the red (kitchen waste) bin's colour; the blue
cup is the beige cup in another colour; the scrambled cube is the puzzle cube with its stickers mixed up (the
paper's scrambled Rubik's cube); the sponge (other waste) is the yellow of the banana and the corn (kitchen
waste), and the pear (kitchen waste) is green, the recyclables bin's colour. The carrot is new in shape only.
Splits: id (a training object is the target), ood_object (a novel one is; the others are training objects),
ood_position (training objects on the grid cells id never uses).
"""

import importlib

import numpy as np
import pybullet

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")
tabletop = importlib.import_module("tasks.tabletop")  # the grid, the trays, the pick-and-place expert

# --- The categories, their bins and their objects ------------------------------------------------
BIN_COLORS = {"recyclables": "green", "kitchen waste": "red", "other waste": "navy"}
TRAIN_OBJECTS = {
    "recyclables": ("bottle", "beige cup", "black shoe", "toy chicken"),
    "kitchen waste": ("banana", "orange", "corn", "potato"),
    "other waste": ("towel", "light bulb", "puzzle cube", "toilet paper"),
}
NOVEL_OBJECTS = {
    "recyclables": ("blue cup", "red shoe"),
    "kitchen waste": ("pear", "carrot"),
    "other waste": ("scrambled cube", "sponge"),
}
CATEGORY = {
    name: category
    for table in (TRAIN_OBJECTS, NOVEL_OBJECTS)
    for category, names in table.items()
    for name in names
}  # the task's ground truth: which bin is right (its name: the category's colour + " bin")
TRAIN, NOVEL = (
    tuple(n for names in table.values() for n in names) for table in (TRAIN_OBJECTS, NOVEL_OBJECTS)
)

# The objects stand on rows 1-3 of the 4x4 grid (its fourth row would touch the front bin): id on the
# checkerboard's "white" cells, ood_position on its "black" ones, 6 cells each, never two side by side.
ROWS = 3
SPLITS = {"id": dict(targets=TRAIN, cells=tuple(c for c in tabletop.ID_CELLS if c[0] < ROWS))}
SPLITS["ood_object"] = {**SPLITS["id"], "targets": NOVEL}
SPLITS["ood_position"] = {**SPLITS["id"], "cells": tuple(c for c in tabletop.OOD_CELLS if c[0] < ROWS)}
BIN_SLOTS_M = (
    (0.46, -0.27),
    (0.46, 0.27),
    (0.69, 0.0),
)  # left, right, in front of the grid: reachable and in view

# The planner's world knowledge (01_planner): "sort the pear" names no bin, so System 2 needs each object's
# category (novel ones too: a real VLM knows them) and each category's bin.
TASK = base.TaskSpec(
    name="sort",
    gym_id="vp_vla/Sort-v0",
    splits=SPLITS,
    templates=("sort the {obj}", "throw the {obj} in its bin", "put the {obj} in its bin"),
    demo_seed=world_lib.DEMO_SEED + 5,
    no_color_grounder="sort names objects by kind",
    knowledge=dict(
        category_of=CATEGORY,
        bins={c: f"{color} bin" for c, color in BIN_COLORS.items()},
        prompt_rules=(
            "To sort an object, put it in its category's bin: "
            + ", ".join(f"{color} for {c}" for c, color in BIN_COLORS.items())
            + ".",
        ),
    ),
)


# --- The objects' shapes: pybullet primitives, a few parts each -------------------------------------
# A part: (shape, size_m, offset_m, rgb[, yaw]). box: half extents; up: an upright cylinder (radius, height);
# rod / pill: a cylinder / capsule lying along x (radius, length); ball: radius. Every object is at most 10 cm
# long and 6 cm wide (the fingers open to 8 cm); primitives keep TinyRenderer's face count low.
BEIGE, YELLOW, LEAF, ORANGE, CHICK = (
    (225, 195, 140),
    (235, 200, 40),
    (60, 150, 50),
    (245, 125, 25),
    (245, 225, 70),
)
STICKERS = (
    (235, 210, 40),
    (220, 40, 40),
    (245, 130, 30),
    (40, 170, 60),
    (40, 80, 220),
)  # top, front, back, sides


def cup(rgb):
    return [("up", (0.027, 0.055), (0, 0, 0), rgb), ("box", (0.007, 0.004, 0.014), (0.031, 0, 0.004), rgb)]


def shoe(rgb):  # a sole, and the heel's upper
    return [
        ("box", (0.045, 0.022, 0.009), (0, 0, -0.013), rgb),
        ("box", (0.022, 0.021, 0.017), (-0.023, 0, 0.005), rgb),
    ]


def puzzle_cube(scrambled):
    """A 5 cm cube: a dark core, 2x2 stickers on top and two strips on each side (a compound shape takes at
    most 16 parts). Solved: one colour per face. Scrambled: the same parts, each sticker's colour drawn
    (seed 3)."""
    h, t, gap, rng = 0.025, 0.002, 0.0015, np.random.default_rng(3)
    parts = [("box", (h - t,) * 3, (0, 0, 0), (30, 30, 30))]
    for face, (axis, sign) in enumerate(((2, 1), (0, 1), (0, -1), (1, 1), (1, -1))):
        free = [i for i in range(3) if i != axis]
        for a, b in [(a, b) for a in (-1, 1) for b in ((-1, 1) if axis == 2 else (0,))]:
            half, offset = [h / 2 - gap, h / 2 - gap, h - gap], [0.0, 0.0, 0.0]
            half[axis], offset[axis], offset[free[0]], offset[free[1]] = (
                t / 2,
                sign * (h - t / 2),
                a * h / 2,
                b * h / 2,
            )
            rgb = STICKERS[int(rng.integers(len(STICKERS)))] if scrambled else STICKERS[face]
            parts.append(("box", tuple(half), tuple(offset), rgb))
    return parts


PARTS = {
    "bottle": [
        ("rod", (0.023, 0.065), (-0.01, 0, 0), (90, 190, 150)),
        ("rod", (0.01, 0.025), (0.033, 0, 0), (60, 140, 110)),
    ],
    "beige cup": cup(BEIGE),
    "blue cup": cup((40, 80, 220)),
    "black shoe": shoe((40, 40, 44)),
    "red shoe": shoe((220, 40, 40)),
    "toy chicken": [
        ("ball", 0.021, (-0.006, 0, -0.004), CHICK),
        ("ball", 0.013, (0.017, 0, 0.016), CHICK),
        ("box", (0.007, 0.004, 0.003), (0.033, 0, 0.016), ORANGE),
        ("box", (0.008, 0.012, 0.008), (-0.026, 0, 0.006), CHICK),
    ],
    "banana": [
        ("pill", (0.016, 0.025), (0, 0, 0), YELLOW),
        ("pill", (0.013, 0.016), (0.026, 0.007, 0), YELLOW, 0.45),
        ("pill", (0.013, 0.016), (-0.026, 0.007, 0), YELLOW, -0.45),
    ],
    "orange": [("ball", 0.029, (0, 0, 0), ORANGE)],
    "corn": [
        ("rod", (0.02, 0.085), (0, 0, 0), (240, 215, 70)),
        ("box", (0.024, 0.014, 0.004), (-0.025, 0, 0.016), LEAF),
    ],
    "potato": [("pill", (0.023, 0.035), (0, 0, 0), (150, 105, 60))],
    "pear": [
        ("ball", 0.027, (-0.012, 0, 0), (170, 200, 60)),
        ("ball", 0.018, (0.028, 0, -0.005), (170, 200, 60)),
    ],
    "carrot": [
        ("rod", (0.018, 0.035), (-0.015, 0, 0), ORANGE),
        ("rod", (0.012, 0.025), (0.015, 0, -0.005), ORANGE),
        ("rod", (0.006, 0.02), (0.035, 0, -0.01), ORANGE),
        ("box", (0.01, 0.007, 0.007), (-0.04, 0, 0), LEAF),
    ],
    "towel": [("box", (0.035, 0.028, 0.02), (0, 0, 0), (40, 190, 200))],
    "light bulb": [
        ("ball", 0.025, (0.014, 0, 0), (245, 240, 170)),
        ("rod", (0.012, 0.028), (-0.022, 0, 0), (170, 170, 170)),
    ],
    "puzzle cube": puzzle_cube(False),
    "scrambled cube": puzzle_cube(True),
    "toilet paper": [
        ("up", (0.028, 0.05), (0, 0, 0), (215, 210, 225)),
        ("up", (0.009, 0.051), (0, 0, 0), (140, 120, 100)),
    ],  # its cardboard tube shows on top
    "sponge": [
        ("box", (0.036, 0.025, 0.013), (0, 0, -0.007), (240, 210, 50)),
        ("box", (0.036, 0.025, 0.007), (0, 0, 0.013), LEAF),
    ],  # a green scouring layer on top
}
SHAPES = {
    "box": pybullet.GEOM_BOX,
    "up": pybullet.GEOM_CYLINDER,
    "rod": pybullet.GEOM_CYLINDER,
    "pill": pybullet.GEOM_CAPSULE,
    "ball": pybullet.GEOM_SPHERE,
}


# --- The scene: the target, 3-5 other training objects, three bins --------------------------------
def sample(split, rng, colors=None, shapes=None):
    """4-6 objects of at least two categories on the split's cells,
    the bins in a random order of the three slots."""
    if colors or shapes:
        raise world_lib.UserError(
            "--colors and --shapes choose the cubes of the tabletop tasks; the sort task's "
            "objects are named by what they are (tasks/sort.py)"
        )
    spec = TASK.splits[split]
    target, count = str(rng.choice(spec["targets"])), int(rng.integers(4, 7))
    other = str(
        rng.choice([o for o in TRAIN if CATEGORY[o] != CATEGORY[target]])
    )  # a second category at least
    others = [other] + [
        str(o)
        for o in rng.choice([o for o in TRAIN if o not in (target, other)], size=count - 2, replace=False)
    ]
    objects = []
    for name, cell in zip([target] + others, tabletop.sample_cells(spec["cells"], count, rng)):
        jitter = rng.uniform(-0.012, 0.012, size=2)  # +-1.2 cm inside an 8 cm cell
        # many colours, no one colour name: a sort object is named by what it is, and its shape is its own
        objects.append(
            dict(
                name=name,
                color=None,
                shape=name,
                cell=cell,
                xy=(tabletop.GRID_X_M[cell[0]] + jitter[0], tabletop.GRID_Y_M[cell[1]] + jitter[1]),
                yaw=float(rng.uniform(-0.3, 0.3)),
            )
        )
    slots = rng.permutation(3)  # the bins in shuffled slots, each +-1 cm
    containers = [
        dict(name=f"{c} bin", color=c, xy=tuple((BIN_SLOTS_M[slot] + rng.uniform(-0.01, 0.01, 2)).tolist()))
        for c, slot in zip(BIN_COLORS.values(), slots)
    ]
    bin_name = f"{BIN_COLORS[CATEGORY[target]]} bin"
    instruction = TASK.templates[int(rng.integers(len(TASK.templates)))].format(obj=target)
    return dict(
        split=split,
        task="sort",
        objects=[objects[i] for i in rng.permutation(count)],
        containers=containers,
        pairs=[[target, bin_name]],
        target_object=target,
        target_location=bin_name,
        instruction=instruction,
        place_cell=None,
    )


# --- Building the scene: each object one body, the bins the tabletop's trays ---------------------------
def part_half_extents(shape, size, yaw):
    """Half extents (x, y, z) of a part's bounding box, turned by yaw about z."""
    if shape in ("box", "ball"):
        hx, hy, hz = size if shape == "box" else (size,) * 3
    else:  # (radius, length)
        r, half = size[0], size[1] / 2
        hx, hy, hz = (r, r, half) if shape == "up" else (half + r * (shape == "pill"), r, r)
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return np.array([hx * c + hy * s, hx * s + hy * c, hz])


def build_object(world, name, xy, yaw, parts=None, base_z=0.0):
    """The parts as one visual shape, their bounding box as the one collision shape: a box rests without
    rolling and costs the physics what a cube does (rolling friction on round parts made a control step ~3x
    slower). The body's origin is the box's centre, so scoring's heights (lifted, resting) mean what they mean
    for a cube.
    parts: PARTS[name] unless given (tasks/kitchen.py's objects);
    base_z: the height it stands on (a plate's top)."""
    parts = [
        (shape, size, np.array(offset, float), rgb, turn[0] if turn else 0.0)
        for shape, size, offset, rgb, *turn in (PARTS[name] if parts is None else parts)
    ]
    lo = np.min([p[2] - part_half_extents(p[0], p[1], p[4]) for p in parts], axis=0)
    hi = np.max([p[2] + part_half_extents(p[0], p[1], p[4]) for p in parts], axis=0)
    lying = pybullet.getQuaternionFromEuler(
        [0, np.pi / 2, 0]
    )  # a cylinder's axis is its z: rods and pills lie on x
    turns = [pybullet.getQuaternionFromEuler([0, 0, p[4]]) for p in parts]
    vis = world.pb.createVisualShapeArray(
        shapeTypes=[SHAPES[p[0]] for p in parts],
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
    for obj in scene["objects"]:
        world.registry[obj["name"]] = build_object(world, obj["name"], obj["xy"], obj["yaw"])
    for tray in scene["containers"]:
        world.registry[tray["name"]] = tabletop.build_tray(world, tray["xy"], world_lib.COLORS[tray["color"]])


# --- The expert and the success rule: the tabletop's ---------------------------------------------------
class Expert(tabletop.PickAndPlaceExpert):
    """The tabletop's pick and place. A missed grasp closes 8 cm beside the object, past the end of a 10 cm
    one (at the cubes' 5.5 cm, 5 of 72 misses caught a banana or a corn by its end)."""

    MISS_OFFSET_M = 0.08


def evaluate(world):
    """The target resting released in its category's bin: success; in another bin: wrong_container (the wrong
    bin); lifting another object: wrong_object (tasks/common.py's shared failures); at a timeout, its
    timeout_reason tells missed_grasp, dropped and timeout apart. Facts: placed."""
    return common.placed_in_trays(world)
