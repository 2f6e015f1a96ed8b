"""tasks/tabletop.py: the cube tabletop that one_step, two_step, grid and pick share. Not a task.

Three coloured cubes (or cylinders) on a 4x4 grid of cells in front of the robot, two trays beside it, and the
pick-and-place expert that carries an object over its place and lets go. A task file takes these pieces and
changes what it asks for and how it scores; sort takes the grid, the trays and the expert for its own objects.
"""

import importlib

import pybullet

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
COLORS = world_lib.COLORS


# --- The table's grid, the colour pools and the splits -----------------------------------------
TRAIN_COLORS = ("red", "blue", "yellow", "orange", "pink", "cyan")  # the only colours demos ever show
# The objects stand on a 4x4 grid of 8 cm cells in front of the robot. Training uses the "white"
# squares of a checkerboard, ood_position the "black" ones: no object ever stands in a held-out cell
# during training, and two objects of one split are never side by side (no finger collisions).
GRID_X_M = (0.38, 0.46, 0.54, 0.62)  # cell centres, metres from the robot base (rows)
GRID_Y_M = (-0.12, -0.04, 0.04, 0.12)  # cell centres (columns)
CELL_HALF_M = 0.04  # half an 8 cm cell
ID_CELLS, OOD_CELLS = (tuple((r, c) for r in range(4) for c in range(4) if (r + c) % 2 == k) for k in (0, 1))
# The splits (docs/world.md: "Splits"): each OOD split is `id` with some pools swapped. one_step, two_step and
# grid sample these; pick has its own pools.
SPLITS = {
    "id": dict(object_colors=TRAIN_COLORS, target_colors=TRAIN_COLORS, cells=ID_CELLS, place_cells=ID_CELLS)
}  # place_cells: the grid task's targets
SPLITS["ood_color"] = {**SPLITS["id"], "target_colors": ("purple", "green")}
SPLITS["ood_position"] = {**SPLITS["id"], "cells": OOD_CELLS}
SPLITS["ood_cell"] = {
    **SPLITS["id"],
    "place_cells": OOD_CELLS,
}  # grid targets no demo placed into (the egg test)
CONTAINER_COLORS = TRAIN_COLORS  # trays take training colours in every split
TRAY_SLOTS_Y_M = (-0.27, 0.27)  # the two trays stand left and right of the grid
TRAY_WALL_M = 0.02  # 2 cm walls (low: the hand passes over); 00_world.TRAY_HALF_M: 12 cm trays
TEMPLATES = (
    "pick up the {obj} and place it in the {loc}",
    "put the {obj} in the {loc}",
    "move the {obj} to the {loc}",
)


# --- The scene: objects on grid cells and two trays, as plain data ------------------------------
def sample_cells(cells, n, rng):
    """n distinct cells, no two sharing an edge (the fingers would hit the neighbour); the checkerboard splits
    never share an edge, so their first draw is always kept."""
    while True:
        picked = [tuple(int(v) for v in cells[i]) for i in rng.choice(len(cells), size=n, replace=False)]
        if all(
            abs(a[0] - b[0]) + abs(a[1] - b[1]) > 1 for i, a in enumerate(picked) for b in picked[i + 1 :]
        ):
            return picked


def sample_layout(rng, target_pool, pool, cells, trays=2, colors=None, shapes=None, phrasings=3):
    """The draws every tabletop task makes, in this order: 3 objects (the target first, its colour from
    target_pool, the others' from pool, all distinct so a colour name means one thing) on `cells`, `trays`
    trays in training colours, which tray comes first, and which of `phrasings` the instruction uses.
    `colors` / `shapes` (--colors / --shapes) override the split: the first colour is the target's; too few
    colours are filled up from the pool, never with one already in the scene."""
    target_color = colors[0] if colors else str(rng.choice(target_pool))
    given = list(colors[1:3]) if colors else []
    fill = [c for c in pool if c != target_color and c not in given] or [c for c in COLORS if c not in colors]
    object_colors = (
        [target_color] + given + [str(c) for c in rng.choice(fill, size=2 - len(given), replace=False)]
    )
    tray_pool = [c for c in CONTAINER_COLORS if c not in object_colors]
    if len(tray_pool) < 2:  # the user's --colors took the training colours: borrow from the table
        tray_pool = [c for c in COLORS if c not in object_colors]
    tray_colors = [str(c) for c in rng.choice(tray_pool, size=trays, replace=False)] if trays else []
    shapes, objects = shapes or ["cube"], []
    for i, (color, cell) in enumerate(zip(object_colors, sample_cells(cells, 3, rng))):
        jitter, shape = (
            rng.uniform(-0.012, 0.012, size=2),
            shapes[i % len(shapes)],
        )  # +-1.2 cm inside an 8 cm cell
        objects.append(
            dict(
                name=f"{color} {shape}",
                color=color,
                shape=shape,
                cell=cell,
                xy=(GRID_X_M[cell[0]] + jitter[0], GRID_Y_M[cell[1]] + jitter[1]),
                yaw=float(rng.uniform(-0.3, 0.3)),
            )
        )
    containers = [
        dict(name=f"{c} tray", color=c, xy=(0.50 + rng.uniform(-0.06, 0.06), y + rng.uniform(-0.02, 0.02)))
        for c, y in zip(tray_colors, TRAY_SLOTS_Y_M)
    ]
    return dict(
        objects=objects,
        containers=containers,
        first_tray=int(rng.integers(2)),
        phrasing=int(rng.integers(phrasings)),
    )


def finish_scene(split, task, rng, layout, pairs, instruction, place_cell=None):
    """The scene dict every chapter reads; the objects in a random order, so the target is not always the
    first body created."""
    order = rng.permutation(3)
    return dict(
        split=split,
        task=task,
        objects=[layout["objects"][i] for i in order],
        containers=layout["containers"],
        pairs=pairs,
        target_object=pairs[0][0],
        target_location=pairs[0][1],
        instruction=instruction,
        place_cell=place_cell,
    )


# --- Building the scene in the world ------------------------------------------------------------
def create_body(world, pos, rgb, mass=0.0, yaw=0.0, half=None, radius=None):
    """A box of half extents `half`, or an upright cylinder of `radius` as tall as it is wide."""
    rgba = [c / 255 for c in rgb] + [1]
    if half is not None:
        col = world.pb.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
        vis = world.pb.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
    else:  # the two calls name a cylinder's length differently
        col = world.pb.createCollisionShape(pybullet.GEOM_CYLINDER, radius=radius, height=2 * radius)
        vis = world.pb.createVisualShape(
            pybullet.GEOM_CYLINDER, radius=radius, length=2 * radius, rgbaColor=rgba
        )
    orientation = world.pb.getQuaternionFromEuler([0, 0, yaw])
    return world.pb.createMultiBody(mass, col, vis, basePosition=pos, baseOrientation=orientation)


def build_tray(world, xy, rgb):
    """A flat tray with four low walls, one rigid body (so one id in the segmentation buffer)."""
    h, w, wall_x = world_lib.TRAY_HALF_M, TRAY_WALL_M, world_lib.TRAY_HALF_M - 0.004  # 8 mm walls
    centres = [
        [0, 0, 0.003],
        [-wall_x, 0, w / 2],
        [wall_x, 0, w / 2],
        [0, -wall_x, w / 2],
        [0, wall_x, w / 2],
    ]
    halves = [[h, h, 0.003], [0.004, h, w / 2], [0.004, h, w / 2], [h, 0.004, w / 2], [h, 0.004, w / 2]]
    col = world.pb.createCollisionShapeArray(
        [pybullet.GEOM_BOX] * 5, halfExtents=halves, collisionFramePositions=centres
    )
    vis = world.pb.createVisualShapeArray(
        [pybullet.GEOM_BOX] * 5,
        halfExtents=halves,
        visualFramePositions=centres,
        rgbaColors=[[c / 255 for c in rgb] + [1]] * 5,
    )
    return world.pb.createMultiBody(0, col, vis, basePosition=[xy[0], xy[1], 0.0])


def load(world, scene):
    """The objects (50 g, as grippy as the fingertips), then the trays, each named in the registry."""
    half = world_lib.CUBE_HALF_M
    for obj in scene["objects"]:
        size = dict(half=[half] * 3) if obj["shape"] == "cube" else dict(radius=half)
        body = create_body(world, [*obj["xy"], half + 0.001], COLORS[obj["color"]], 0.05, obj["yaw"], **size)
        world.pb.changeDynamics(body, -1, lateralFriction=1.5, spinningFriction=0.01)
        world.registry[obj["name"]] = body
    for tray in scene["containers"]:
        world.registry[tray["name"]] = build_tray(world, tray["xy"], COLORS[tray["color"]])


# --- The scripted expert: pick and place -------------------------------------------------------------
class PickAndPlaceExpert(base.WaypointExpert):
    """Above object, descend, close, lift, above its place, descend, open, retreat; each of
    world.scene["pairs"] in turn (base.WaypointExpert steps through the waypoints).

    miss=True: the first grasp closes on air MISS_OFFSET_M beside the object, lifts, opens and tries again.
    Recorded demos contain a few such recoveries (04_train's miss_fraction), so the policy has seen what a
    retry looks like after the planner answers "continue" (01_planner)."""

    GRASP_Z_M, HOVER_Z_M, CARRY_Z_M, RELEASE_Z_M = 0.022, 0.13, 0.16, 0.08
    MISS_OFFSET_M = 0.055  # beside the cube: the fingers close on air, not on its edge

    def grasp(self, obj_name):
        """Reach, descend, close, lift: waypoints (name, xyz, gripper command, settle steps)."""
        (x, y, _), settle = self.world.body_pos(obj_name), self.SETTLE_STEPS
        steps = [
            ("reach", [x, y, self.HOVER_Z_M], 0.0, 0),
            ("descend", [x, y, self.GRASP_Z_M], 0.0, 0),
            ("grasp", [x, y, self.GRASP_Z_M], 1.0, settle),
            ("lift", [x, y, self.CARRY_Z_M], 1.0, 0),
        ]
        if self.miss and self.pair == 0:  # toward the robot, unless that leaves the grid
            miss_x = x + (self.MISS_OFFSET_M if x < GRID_X_M[1] else -self.MISS_OFFSET_M)
            steps = (
                [(f"miss {name}", [miss_x, xyz[1], xyz[2]], grip, s) for name, xyz, grip, s in steps]
                + [("miss reopen", [miss_x, y, self.CARRY_Z_M], 0.0, settle)]
                + steps
            )
        return steps

    def place_xy(self, place_name):
        """Where the held object goes down: the tray's centre."""
        return self.world.body_pos(place_name)[:2]

    def release_z(self, obj_name, place_name):
        """How high the hand opens (tasks/pnp.py: over a container's walls)."""
        return self.RELEASE_Z_M

    def plan(self):
        """The waypoints of the current pair: grasp its object, carry it over its place,
        lower, open, retreat."""
        obj_name, place_name = self.world.scene["pairs"][self.pair]
        steps, (px, py) = self.grasp(obj_name), self.place_xy(place_name)
        release_z = self.release_z(obj_name, place_name)
        return steps + [
            ("carry", [px, py, self.CARRY_Z_M], 1.0, 0),
            ("lower", [px, py, release_z], 1.0, 0),
            ("release", [px, py, release_z], 0.0, self.SETTLE_STEPS),
            ("retreat", [px, py, self.CARRY_Z_M], 0.0, 0),
        ]
