"""00_world.py: chapter zero, the testbed. A pybullet Franka Panda, coloured objects, a scripted expert.

VP-VLA's real-robot experiments (Sec. 4.4 of the paper) use a table-mounted Franka arm with two 224x224 RGB
cameras, a fixed third-person view and a wrist view. This file builds that world in pybullet, small enough for a
laptop CPU; every later chapter that needs a robot imports it (02's demo, 04's recording, 05's closed loop).
  * an episode: 3 coloured objects on a 4x4 grid, (for placing) 2 coloured trays, and one instruction;
  * splits: `id` (training colours and cells), `ood_color` (a target colour never seen in training),
    `ood_position` (grid cells training never uses), as the paper's egg experiment does on its 4x4 grid;
  * tasks: one_step ("put the red cube in the blue tray"), two_step (", then put ..."), grid (into a named
    cell, egg-carton partial credit; split ood_cell: cells no demo placed into), pick (the coloured-egg protocol);
  * success and failure scoring with a reason, a scripted waypoint expert, and the recorded episode format.

Run it (inside the venv):
    python 00_world.py --task one_step --gif runs/expert.gif     # the expert's GIF (~10 s)
    python 00_world.py record --episodes 200 --out data/demos    # demonstrations (seed 1000)
"""
import argparse
import dataclasses
import functools
import glob
import json
import os
import re
import sys

import cv2
import numpy as np
import pybullet
import pybullet_data
from tqdm import tqdm

DEMO_SEED = 1000  # recordings use scene seeds from here on; evaluation uses seeds below it (05_rollout)


@dataclasses.dataclass
class Config:
    task: str = "one_step"  # one_step | two_step | grid | pick (see TASKS)
    split: str = "id"  # a key of SPLITS
    episodes: int = 2  # `record`: demos to record; otherwise episodes in the GIF
    seed: int = DEMO_SEED  # scene seed; the default keeps demos apart from evaluation scenes
    out: str = "data/demos"  # `record`: where the episode files go
    gif: str = "runs/expert.gif"  # the demo's GIF of the expert
    max_steps: int = 120  # control steps per (object, place) pair before a timeout (the expert needs ~35)
    miss_fraction: float = 0.0  # `record`: share of episodes where the expert misses its first grasp on purpose
    gui: bool = False  # open a pybullet window instead of rendering off-screen


class UserError(Exception):
    """A mistake in what the user asked for: printed as one line, exit code 2."""


# --- The colour table and the splits ------------------------------------------------------------
# One table of named colours, so a user can ask for any of them with --colors. White and black are
# missing on purpose: the visual prompts of 02_prompts.py are drawn in white with a black outline.
COLORS = {"red": (220, 40, 40), "green": (40, 170, 60), "blue": (40, 80, 220), "yellow": (235, 210, 40),
          "orange": (245, 130, 30), "purple": (130, 50, 180), "pink": (245, 130, 190), "cyan": (40, 200, 220),
          "brown": (130, 80, 40), "magenta": (220, 40, 200), "lime": (150, 230, 40), "navy": (20, 30, 110),
          "teal": (20, 130, 130), "olive": (120, 120, 30)}
SHAPES = ("cube", "cylinder")
TRAIN_COLORS = ("red", "blue", "yellow", "orange", "pink", "cyan")  # the only colours demos ever show
# The objects stand on a 4x4 grid of 8 cm cells in front of the robot. Training uses the "white"
# squares of a checkerboard, ood_position the "black" ones: no object ever stands in a held-out cell
# during training, and two objects of one split are never side by side (no finger collisions).
GRID_X_M = (0.38, 0.46, 0.54, 0.62)  # cell centres, metres from the robot base (rows)
GRID_Y_M = (-0.12, -0.04, 0.04, 0.12)  # cell centres (columns)
CELL_HALF_M = 0.04  # half an 8 cm cell
ID_CELLS, OOD_CELLS = (tuple((r, c) for r in range(4) for c in range(4) if (r + c) % 2 == k) for k in (0, 1))
# The pick task follows the paper's egg protocol: 4 training colours (blue, pink, red, yellow; purple
# and green held out) and 4 of the 16 cells in training, 12 held out. These 4 share no edge or corner.
PICK_COLORS, PICK_CELLS = ("blue", "pink", "red", "yellow"), ((0, 1), (1, 3), (2, 0), (3, 2))
PICK_OOD_CELLS = tuple((r, c) for r in range(4) for c in range(4) if (r, c) not in PICK_CELLS)
# The splits, all in one place (README: "Splits"): each OOD split is `id` with some pools swapped.
SPLITS = {"id": dict(object_colors=TRAIN_COLORS, target_colors=TRAIN_COLORS, cells=ID_CELLS,
                     place_cells=ID_CELLS, pick_colors=PICK_COLORS, pick_cells=PICK_CELLS)}  # place_cells: grid targets
SPLITS["ood_color"] = {**SPLITS["id"], "target_colors": ("purple", "green"), "pick_colors": ("purple", "green")}
SPLITS["ood_position"] = {**SPLITS["id"], "cells": OOD_CELLS, "pick_cells": PICK_OOD_CELLS}
SPLITS["ood_cell"] = {**SPLITS["id"], "place_cells": OOD_CELLS}  # grid targets no demo placed into (the egg test)
CONTAINER_COLORS = TRAIN_COLORS  # trays take training colours in every split
TRAY_SLOTS_Y_M = (-0.27, 0.27)  # the two trays stand left and right of the grid
TASKS = ("one_step", "two_step", "grid", "pick")
INSTRUCTION_TEMPLATES = ("pick up the {obj} and place it in the {loc}", "put the {obj} in the {loc}",
                         "move the {obj} to the {loc}")
PICK_TEMPLATES = ("pick up the {obj}", "lift the {obj}", "grab the {obj}")


# --- The egg-carton grid (Sec. 4.4, Fig. 5 of the paper, in small) --------------------------------
# In the grid task the place to put an object is a cell of the same grid: "the cell at row 2, column 3"
# (row 1 nearest the robot, column 1 on the camera image's left). The camera never moves, so World.reset
# enters a cell's box on the third-person image in the registry, and the grounder finds it like a body.
def cell_name(cell):
    return f"cell at row {cell[0] + 1}, column {cell[1] + 1}"

def parse_cell(name):
    """'cell at row 2, column 3' -> (1, 2); any other name -> None."""
    m = re.fullmatch(r"cell at row (\d), column (\d)", name or "")
    return (int(m[1]) - 1, int(m[2]) - 1) if m else None

def cell_of(xy):
    """The grid cell (row, col) a table point lies in, or None off the grid."""
    row, col = (int(np.argmin(np.abs(np.asarray(centres) - v))) for centres, v in zip((GRID_X_M, GRID_Y_M), xy))
    inside = abs(GRID_X_M[row] - xy[0]) <= CELL_HALF_M and abs(GRID_Y_M[col] - xy[1]) <= CELL_HALF_M
    return (row, col) if inside else None

def partial_credit(cell, target):
    """The paper's egg-carton score: 1 in the target cell, 0.5 in a side neighbour, 0.25 in a diagonal one, else 0."""
    steps = None if cell is None else (abs(cell[0] - target[0]), abs(cell[1] - target[1]))
    return {(0, 0): 1.0, (0, 1): 0.5, (1, 0): 0.5, (1, 1): 0.25}.get(steps, 0.0)


# --- Scene geometry and the cameras ------------------------------------------------------------
CUBE_HALF_M = 0.0225  # 4.5 cm cubes: the Panda's fingers open to 8 cm
TRAY_HALF_M, TRAY_WALL_M = 0.06, 0.02  # 12 cm trays with 2 cm walls (low: the hand passes over)
TABLE_CENTRE_M, TABLE_HALF_M = (0.35, 0.0), (0.55, 0.6)  # the table top (x, y) and its half extents
CONTROL_HZ, SIM_HZ = 10, 240  # 24 physics steps per control step
MAX_STEP_M = 0.03  # the largest end-effector move per control step (0.3 m/s)
WORKSPACE_LO, WORKSPACE_HI = np.array([0.25, -0.42, 0.015]), np.array([0.75, 0.42, 0.35])  # the commanded hand's box
HOME_M = np.array([0.45, 0.0, 0.25])
IMAGE_SIZE, JPEG_QUALITY = 224, 90  # demos store JPEG frames; 02's grounding benchmark measures the same encoding
PANDA_EE_LINK, PANDA_HAND_LINK, PANDA_FINGERS = 11, 8, (9, 10)
GRIPPER_CLOSED_BELOW_M = 0.07  # finger opening under which the gripper reads as "closed"
# Third-person camera: in front of the table, looking back at the robot and down on the grid.
THIRD_EYE, THIRD_TARGET, THIRD_FOV_DEG = (0.86, 0.0, 0.66), (0.49, 0.0, 0.0), 52.0
# Heights (of an object's centre) that scoring reads; a resting cube's centre is at 2.25 cm.
RESTING_BELOW_M = 0.06  # resting on the table or on a tray's floor
LIFTED_ABOVE_M = 0.07  # off the table: in the hand (5 cm above rest)
HELD_ABOVE_M = 0.10  # the pick task's success height: clearly lifted and held
ARM_STUCK_M = 0.08  # commanded and measured hand this far apart: the hand is pinned against something

def low_poly_panda_urdf():
    """The stock panda.urdf with its collision meshes as visuals: ~3.4k instead of ~100k faces. Software rendering
    cost grows with the face count (and with the pixels each face fills: see World's cached table background); this
    takes a 224x224 frame from 25 ms to 7 ms on 2 CPU cores (README: "Fast rendering"). The arm looks blockier; the
    policy does not care, and grasping is unchanged because collisions used these meshes anyway."""
    folder = os.path.join(pybullet_data.getDataPath(), "franka_panda")
    path = os.path.join(os.path.expanduser("~"), ".cache", "vp-vla-mini", "panda_low_poly.urdf")
    text = open(os.path.join(folder, "panda.urdf")).read()
    text = text.replace("meshes/visual/", "meshes/collision/").replace("package://", folder + "/")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if not os.path.exists(path) or open(path).read() != text:
        with open(path, "w") as f:
            f.write(text)
    return path

def view_matrix(eye, target, up):
    return np.array(pybullet.computeViewMatrix(eye, target, up)).reshape(4, 4).T  # column-major -> (4,4)

def projection_matrix(fov_deg):
    return np.array(pybullet.computeProjectionMatrixFOV(fov_deg, 1.0, 0.02, 3.0)).reshape(4, 4).T

def project(point_xyz, view, proj, size=IMAGE_SIZE):
    """A 3D point in metres -> (u, v) pixel of a camera with these matrices (OpenGL conventions)."""
    clip = proj @ view @ np.append(np.asarray(point_xyz, float), 1.0)  # (4,)
    ndc = clip[:3] / clip[3]
    return np.array([(ndc[0] + 1) / 2 * size, (1 - ndc[1]) / 2 * size])


# --- The world: robot, table, objects, cameras --------------------------------------------------
class BoundClient:
    """pybullet with one physics client's id filled in: pb.stepSimulation() means pybullet.stepSimulation(
    physicsClientId=client). pybullet_utils' BulletClient does the same, but prints "argv[0]=" on stdout."""

    def __init__(self, client):
        self.client = client

    def __getattr__(self, name):
        return functools.partial(getattr(pybullet, name), physicsClientId=self.client)

class World:
    """One pybullet world: the robot and table persist, objects and trays are rebuilt per episode."""

    def __init__(self, gui=False):
        self.client = pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT)
        self.pb = BoundClient(self.client)  # every pybullet call below goes to this world
        self.pb.setGravity(0, 0, -9.81)
        self.pb.setTimeStep(1.0 / SIM_HZ)
        self.table = self._body([*TABLE_CENTRE_M, -0.02], (175, 160, 140), half=[*TABLE_HALF_M, 0.02])
        self.third_view = view_matrix(THIRD_EYE, THIRD_TARGET, (0, 0, 1))
        self.third_proj, self.wrist_proj = projection_matrix(THIRD_FOV_DEG), projection_matrix(80.0)
        # The table fills most pixels and filling them is ~2/3 of a frame's cost. It never moves, so it
        # is rendered once as a background and pasted behind whatever the cameras see (README: "Fast
        # rendering"); the wrist camera, which looks down at the table, gets the table's colour.
        self.third_background, _ = self.render(self.third_view, self.third_proj, segmentation=False)
        self.table_rgb = np.median(self.third_background[IMAGE_SIZE // 2:], axis=(0, 1)).astype(np.uint8)
        self.pb.changeVisualShape(self.table, -1, rgbaColor=(0, 0, 0, 0))
        self.robot = self.pb.loadURDF(low_poly_panda_urdf(), [0, 0, 0], useFixedBase=True,
                                      flags=pybullet.URDF_ENABLE_CACHED_GRAPHICS_SHAPES)
        for link in range(-1, 12):  # one dark grey: far from every scene colour and from the white prompts
            self.pb.changeVisualShape(self.robot, link, rgbaColor=(0.35, 0.35, 0.38, 1))
        for finger in PANDA_FINGERS:  # grippy fingertips: the cube must not slip while carried
            self.pb.changeDynamics(self.robot, finger, lateralFriction=1.5)
        self.arm_joints, self.rest_pose, self.bodies = list(range(7)), [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], []

    def _body(self, pos, rgb, mass=0.0, yaw=0.0, half=None, radius=None):
        """A box of half extents `half`, or an upright cylinder of `radius` as tall as it is wide."""
        rgba = [c / 255 for c in rgb] + [1]
        if half is not None:
            col = self.pb.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
            vis = self.pb.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        else:  # the two calls name a cylinder's length differently
            col = self.pb.createCollisionShape(pybullet.GEOM_CYLINDER, radius=radius, height=2 * radius)
            vis = self.pb.createVisualShape(pybullet.GEOM_CYLINDER, radius=radius, length=2 * radius, rgbaColor=rgba)
        orientation = self.pb.getQuaternionFromEuler([0, 0, yaw])
        return self.pb.createMultiBody(mass, col, vis, basePosition=pos, baseOrientation=orientation)

    def _tray(self, xy, rgb):
        """A flat tray with four low walls, one rigid body (so one id in the segmentation buffer)."""
        h, w, wall_x = TRAY_HALF_M, TRAY_WALL_M, TRAY_HALF_M - 0.004  # walls are 8 mm thick
        centres = [[0, 0, 0.003], [-wall_x, 0, w / 2], [wall_x, 0, w / 2], [0, -wall_x, w / 2], [0, wall_x, w / 2]]
        halves = [[h, h, 0.003], [0.004, h, w / 2], [0.004, h, w / 2], [h, 0.004, w / 2], [h, 0.004, w / 2]]
        col = self.pb.createCollisionShapeArray([pybullet.GEOM_BOX] * 5, halfExtents=halves,
                                                collisionFramePositions=centres)
        vis = self.pb.createVisualShapeArray([pybullet.GEOM_BOX] * 5, halfExtents=halves, visualFramePositions=centres,
                                             rgbaColors=[[c / 255 for c in rgb] + [1]] * 5)
        return self.pb.createMultiBody(0, col, vis, basePosition=[xy[0], xy[1], 0.0])

    def reset(self, scene):
        """Build the scene described by `sample_scene` and put the arm at home, gripper open."""
        for body in self.bodies:
            self.pb.removeBody(body)
        self.scene, self.registry = scene, {}
        for obj in scene["objects"]:  # 50 g, as grippy as the fingertips
            size = dict(half=[CUBE_HALF_M] * 3) if obj["shape"] == "cube" else dict(radius=CUBE_HALF_M)
            body = self._body([*obj["xy"], CUBE_HALF_M + 0.001], COLORS[obj["color"]], 0.05, obj["yaw"], **size)
            self.pb.changeDynamics(body, -1, lateralFriction=1.5, spinningFriction=0.01)
            self.registry[obj["name"]] = body
        for tray in scene["containers"]:
            self.registry[tray["name"]] = self._tray(tray["xy"], COLORS[tray["color"]])
        self.bodies = list(self.registry.values())
        if scene.get("place_cell"):  # the grid task: the target cell is a named region, found as its box
            row, col = scene["place_cell"]
            corners = [project((GRID_X_M[row] + dx, GRID_Y_M[col] + dy, 0.0), self.third_view, self.third_proj)
                       for dx in (-CELL_HALF_M, CELL_HALF_M) for dy in (-CELL_HALF_M, CELL_HALF_M)]
            self.registry[cell_name(scene["place_cell"])] = [int(v) for v in (*np.min(corners, 0), *np.max(corners, 0))]
        self.lifted = set()  # names of the objects that have left the table this episode (scoring reads it)
        self.closings = 0  # how often the gripper has closed this episode (a missed grasp closes on air)
        for joint, q in zip(self.arm_joints + list(PANDA_FINGERS), self.rest_pose + [0.04, 0.04]):
            self.pb.resetJointState(self.robot, joint, q)
        self.ee_target, self.grip_command, self.t = HOME_M.copy(), 0.0, 0
        self._drive_arm()
        for _ in range(SIM_HZ // 2):  # let the arm reach home and the objects settle
            self.pb.stepSimulation()
        return self.observe()

    def _drive_arm(self):
        down = self.pb.getQuaternionFromEuler([np.pi, 0, 0])  # fingers point at the table
        q = self.pb.calculateInverseKinematics(self.robot, PANDA_EE_LINK, self.ee_target.tolist(), down,
                                               restPoses=self.rest_pose + [0.04, 0.04], maxNumIterations=30)
        finger = 0.0 if self.grip_command > 0.5 else 0.04
        self.pb.setJointMotorControlArray(self.robot, self.arm_joints + list(PANDA_FINGERS), pybullet.POSITION_CONTROL,
                                          targetPositions=[*q[:7], finger, finger], forces=[200.0] * 7 + [40.0] * 2)

    def step(self, action):
        """Apply one action [dx, dy, dz (metres), grip (1 close, 0 open)] for one control period."""
        action = np.asarray(action, dtype=np.float64)
        delta = np.clip(action[:3], -MAX_STEP_M, MAX_STEP_M)
        self.ee_target = np.clip(self.ee_target + delta, WORKSPACE_LO, WORKSPACE_HI)
        self.closings += int(self.grip_command < 0.5 <= action[3])
        self.grip_command = float(action[3] > 0.5)
        self._drive_arm()
        for _ in range(SIM_HZ // CONTROL_HZ):
            self.pb.stepSimulation()
        self.t += 1
        self.lifted |= {o["name"] for o in self.scene["objects"] if self.body_pos(o["name"])[2] > LIFTED_ABOVE_M}
        return self.observe()

    def ee_pos(self):
        return np.array(self.pb.getLinkState(self.robot, PANDA_EE_LINK)[4])

    def finger_width_m(self):
        return sum(self.pb.getJointState(self.robot, f)[0] for f in PANDA_FINGERS)

    def place_pos(self, name):
        """Where a place subtask's location is: a tray's position, or a grid cell's centre."""
        cell = parse_cell(name)
        return np.array([GRID_X_M[cell[0]], GRID_Y_M[cell[1]], 0.0]) if cell else self.body_pos(name)

    def body_pos(self, name):
        return np.array(self.pb.getBasePositionAndOrientation(self.registry[name])[0])

    def wrist_view(self):
        """The wrist camera rides on the hand, a little behind the fingers, looking along them."""
        pos, orn = self.pb.getLinkState(self.robot, PANDA_HAND_LINK)[4:6]
        rot = np.array(self.pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        eye = np.array(pos) + rot @ [0.07, 0.0, 0.02]
        return view_matrix(eye, np.array(pos) + rot @ [0.0, 0.0, 0.25], rot @ [-1.0, 0.0, 0.0])

    def render(self, view, proj, segmentation, background=None):
        """One 224x224 frame; pixels where nothing was drawn (seg -1) show `background` instead."""
        flags = 0 if segmentation or background is not None else pybullet.ER_NO_SEGMENTATION_MASK
        image = self.pb.getCameraImage(IMAGE_SIZE, IMAGE_SIZE, view.T.reshape(-1).tolist(), proj.T.reshape(-1).tolist(),
                                       renderer=pybullet.ER_TINY_RENDERER, shadow=0, flags=flags)  # w, h, rgba, z, seg
        rgb = np.asarray(image[2], dtype=np.uint8).reshape(IMAGE_SIZE, IMAGE_SIZE, 4)[..., :3]
        if flags:
            return rgb, None
        seg = np.asarray(image[4], dtype=np.int32).reshape(IMAGE_SIZE, IMAGE_SIZE)
        if background is not None:
            rgb = np.where((seg < 0)[..., None], background, rgb)  # (224,224,3)
            seg = np.where(seg < 0, self.table, seg)  # the pasted table keeps its body id
        return rgb, seg

    def observe(self):
        width = self.finger_width_m()
        self.latest = Observation(self, {"ee_pos": self.ee_pos().astype(np.float32), "finger_width_m": float(width),
                                         "gripper_closed": float(width < GRIPPER_CLOSED_BELOW_M),
                                         "instruction": self.scene["instruction"]})
        return self.latest

    def views(self):
        third, seg = self.render(self.third_view, self.third_proj, True, background=self.third_background)
        wrist, _ = self.render(self.wrist_view(), self.wrist_proj, False, background=self.table_rgb)
        return {"third": third, "wrist": wrist, "seg": seg}


class Observation(dict):
    """One step's robot state, and its camera views ("third", "wrist", "seg") rendered when first read: rendering
    is most of a step's cost, and a policy acting in chunks of K reads the views once per chunk (8x fewer frames)."""

    def __init__(self, world, state):
        super().__init__(state)
        self.world = world

    def __missing__(self, key):
        if key not in ("third", "wrist", "seg"):
            raise KeyError(key)
        if self.world.latest is not self:  # rendering now would show a later step
            raise KeyError(f"{key!r}: read a step's views before the next step (they are rendered on first read)")
        self.update(self.world.views())
        return self[key]


# --- Scenes and instructions -------------------------------------------------------------------
def parse_names(text, known, what):
    """'red,blue' -> ['red', 'blue']; an unknown or repeated name is a user error (exit 2)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UserError(f"unknown {what} {', '.join(unknown)}; known {what}s: {', '.join(known)}")
    if what == "colour" and len(set(names)) < len(names):
        raise UserError(f"--colors names a colour twice ({text}); each object needs its own colour")
    return names

def sample_cells(cells, n, rng):
    """n distinct cells, no two sharing an edge (the fingers would hit the neighbour); the checkerboard splits
    never share an edge, so their first draw is always kept."""
    while True:
        picked = [tuple(int(v) for v in cells[i]) for i in rng.choice(len(cells), size=n, replace=False)]
        if all(abs(a[0] - b[0]) + abs(a[1] - b[1]) > 1 for i, a in enumerate(picked) for b in picked[i + 1:]):
            return picked

def sample_scene(split, rng, colors=None, shapes=None, task="one_step"):
    """A scene as plain data: 3 objects on grid cells, 2 trays (none for pick), the (object, place) pairs and an
    instruction. two_step chains two pairs ("put A in X, then put B in Y"); grid names a free cell of the split's
    place_cells instead of a tray; pick only asks to pick the target up, with the egg protocol's colours and cells.
    The target's colour comes from the split's target colours, the others' from the training colours, all distinct
    so a colour name means one thing. `colors` / `shapes` (--colors / --shapes) override the split: the first colour
    is the target's; too few colours are filled up from the split's pool, never with one already in the scene."""
    spec, pick = SPLITS[split], task == "pick"
    target_pool, pool = (spec["pick_colors"], PICK_COLORS) if pick else (spec["target_colors"], spec["object_colors"])
    target_color = colors[0] if colors else str(rng.choice(target_pool))
    given = list(colors[1:3]) if colors else []
    fill = [c for c in pool if c != target_color and c not in given] or [c for c in COLORS if c not in colors]
    object_colors = [target_color] + given + [str(c) for c in rng.choice(fill, size=2 - len(given), replace=False)]
    tray_pool = [c for c in CONTAINER_COLORS if c not in object_colors]
    if len(tray_pool) < 2:  # the user's --colors took the training colours: borrow from the table
        tray_pool = [c for c in COLORS if c not in object_colors]
    tray_colors = [] if pick else [str(c) for c in rng.choice(tray_pool, size=2, replace=False)]
    shapes, objects = shapes or ["cube"], []
    cells = sample_cells(spec["pick_cells" if pick else "cells"], 3, rng)
    for i, (color, cell) in enumerate(zip(object_colors, cells)):
        jitter, shape = rng.uniform(-0.012, 0.012, size=2), shapes[i % len(shapes)]  # +-1.2 cm inside an 8 cm cell
        objects.append(dict(name=f"{color} {shape}", color=color, shape=shape, cell=cell,
                            xy=(GRID_X_M[cell[0]] + jitter[0], GRID_Y_M[cell[1]] + jitter[1]),
                            yaw=float(rng.uniform(-0.3, 0.3))))
    containers = [dict(name=f"{c} tray", color=c, xy=(0.50 + rng.uniform(-0.06, 0.06), y + rng.uniform(-0.02, 0.02)))
                  for c, y in zip(tray_colors, TRAY_SLOTS_Y_M)]
    first_tray, templates = int(rng.integers(2)), PICK_TEMPLATES if pick else INSTRUCTION_TEMPLATES
    template, place_cell = templates[int(rng.integers(len(templates)))], None
    if task == "grid":  # a free cell: no object stands in it
        free = [c for c in spec["place_cells"] if c not in {o["cell"] for o in objects}]
        place_cell = tuple(int(v) for v in free[int(rng.integers(len(free)))])
    place = None if pick else cell_name(place_cell) if task == "grid" else containers[first_tray]["name"]
    pairs = [[objects[0]["name"], place]]
    instruction = template.format(obj=pairs[0][0], loc=pairs[0][1])
    if task == "two_step":  # the second object goes to the other tray
        pairs.append([objects[1]["name"], containers[1 - first_tray]["name"]])
        instruction = "put the {} in the {}, then put the {} in the {}".format(*pairs[0], *pairs[1])
    order = rng.permutation(3)  # the target is not always the first body created
    return dict(split=split, task=task, objects=[objects[i] for i in order], containers=containers, pairs=pairs,
                target_object=pairs[0][0], target_location=pairs[0][1], instruction=instruction, place_cell=place_cell)

def episode_rng(seed, episode):
    """Episode i of seed s: its own generator, so episodes reproduce individually."""
    return np.random.default_rng([seed, episode])


# --- Success and failure -----------------------------------------------------------------------
# episode_status asks the failures every task shares first, then the task's own rule; each answers (done, success,
# reason, credit). Failure reasons, as RESULTS.md's breakdown names them: wrong_object (another object was lifted),
# wrong_container (put in the other tray), wrong_cell, wrong_region, dropped_off_table, arm_stuck; at a timeout, timeout_reason
# says whether the grasp missed, the object was dropped, or the arm never got there.
SUCCESS, NOT_DONE = (True, True, "success", 1.0), (False, False, "", 0.0)

def touching(world, name):
    return bool(world.pb.getContactPoints(world.robot, world.registry[name]))

def placed(world, obj_name, tray_name):
    """Resting in the tray (or, with tray None, anywhere low) and let go: open gripper, no finger on it."""
    obj = world.body_pos(obj_name)
    released = world.finger_width_m() > GRIPPER_CLOSED_BELOW_M and not touching(world, obj_name)
    inside = tray_name is None or np.all(np.abs(obj[:2] - world.body_pos(tray_name)[:2]) < TRAY_HALF_M - 0.01)
    return bool(released and inside and obj[2] < RESTING_BELOW_M)

def shared_failure(world):
    """The failures of every task, or None."""
    for obj_name, _ in world.scene["pairs"]:
        obj = world.body_pos(obj_name)
        if obj[2] < -0.05 or np.any(np.abs(obj[:2] - TABLE_CENTRE_M) > TABLE_HALF_M):
            return "dropped_off_table"
    if world.lifted - {obj for obj, _ in world.scene["pairs"]}:
        return "wrong_object"
    if np.linalg.norm(world.ee_pos() - world.ee_target) > ARM_STUCK_M:
        return "arm_stuck"
    return None

def tray_status(world):
    """one_step / two_step: every object resting in its own tray, released."""
    trays = [c["name"] for c in world.scene["containers"]]
    for obj_name, tray_name in world.scene["pairs"]:
        if any(placed(world, obj_name, t) for t in trays if t != tray_name):
            return True, False, "wrong_container", 0.0
    return SUCCESS if all(placed(world, *pair) for pair in world.scene["pairs"]) else NOT_DONE

def region_status(world):
    """--user-box: once lifted, the target rests released inside the user's region of the table
    (metres); resting anywhere else is wrong_region."""
    (x1, y1, x2, y2), target = world.scene["user_region"], world.scene["target_object"]
    if target not in world.lifted or not placed(world, target, None):
        return NOT_DONE
    x, y, _ = world.body_pos(target)
    return SUCCESS if x1 <= x <= x2 and y1 <= y <= y2 else (True, False, "wrong_region", 0.0)

def cell_status(world):
    """grid: once lifted, the target rests released on the table; scored with partial credit."""
    target = world.scene["target_object"]
    if target not in world.lifted or not placed(world, target, None):
        return NOT_DONE
    credit = partial_credit(cell_of(world.body_pos(target)[:2]), tuple(world.scene["place_cell"]))
    return True, credit == 1.0, "success" if credit == 1.0 else "wrong_cell", credit

def pick_status(world):
    """pick: the named object held in the fingers, its centre above HELD_ABOVE_M."""
    target = world.scene["target_object"]
    return SUCCESS if world.body_pos(target)[2] > HELD_ABOVE_M and touching(world, target) else NOT_DONE

def episode_status(world):
    """(done, success, reason, credit) after a control step; credit: the egg-carton score (grid), else 1 on success."""
    if failure := shared_failure(world):
        return True, False, failure, 0.0
    if world.scene.get("user_region"):
        return region_status(world)
    return {"grid": cell_status, "pick": pick_status}.get(world.scene["task"], tray_status)(world)

def timeout_reason(world):
    """Why an episode ran out of time: the object of the first unfinished pair was dropped after it was lifted,
    or the gripper closed without ever lifting it (a missed grasp), or neither."""
    trays = {c["name"] for c in world.scene["containers"]}  # a grid cell or a pick has no tray to be placed in
    pending = [obj for obj, place in world.scene["pairs"] if place not in trays or not placed(world, obj, place)]
    obj = pending[0] if pending else world.scene["target_object"]
    if obj in world.lifted and not touching(world, obj):
        return "dropped"
    if obj not in world.lifted and world.closings > 0:
        return "missed_grasp"
    return "timeout"


# --- The scripted expert -----------------------------------------------------------------------
class Expert:
    """Waypoints with privileged object positions: above object, descend, close, lift, above tray, descend, open,
    retreat (the pick task stops after the lift and holds). Each move goes at constant speed in a straight line
    (MAX_STEP_M per step), so the actions a policy must imitate are smooth, bounded and alike across episodes.

    miss=True: the first grasp closes on air MISS_OFFSET_M beside the object, lifts, opens and tries again.
    Recorded demos contain a few such recoveries (Config.miss_fraction), so the policy has seen what a retry
    looks like after the planner answers "continue" (01_planner, issue 14)."""

    GRASP_Z_M, HOVER_Z_M, CARRY_Z_M, RELEASE_Z_M = 0.022, 0.13, 0.16, 0.08
    SETTLE_STEPS = 3  # control steps to wait while the fingers close or open
    MISS_OFFSET_M = 0.055  # beside the cube: the fingers close on air, not on its edge

    def __init__(self, world, miss=False):
        self.world, self.miss = world, miss
        self.pair, self.phase, self.wait, self.frozen = 0, 0, 0, None

    def plan(self):
        """The waypoints of the current pair: (name, xyz, gripper command, settle steps)."""
        obj_name, place_name = self.world.scene["pairs"][self.pair]
        (x, y, _), settle = self.world.body_pos(obj_name), self.SETTLE_STEPS
        steps = [("reach", [x, y, self.HOVER_Z_M], 0.0, 0), ("descend", [x, y, self.GRASP_Z_M], 0.0, 0),
                 ("grasp", [x, y, self.GRASP_Z_M], 1.0, settle), ("lift", [x, y, self.CARRY_Z_M], 1.0, 0)]
        if self.miss and self.pair == 0:  # toward the robot, unless that leaves the grid
            miss_x = x + (self.MISS_OFFSET_M if x < GRID_X_M[1] else -self.MISS_OFFSET_M)
            steps = [(f"miss {name}", [miss_x, xyz[1], xyz[2]], grip, s) for name, xyz, grip, s in steps] + [
                ("miss reopen", [miss_x, y, self.CARRY_Z_M], 0.0, settle)] + steps
        if place_name is None:  # the pick task: hold the object up
            return steps + [("hold", steps[-1][1], 1.0, 0)]
        px, py, _ = self.world.place_pos(place_name)
        return steps + [
            ("carry", [px, py, self.CARRY_Z_M], 1.0, 0), ("lower", [px, py, self.RELEASE_Z_M], 1.0, 0),
            ("release", [px, py, self.RELEASE_Z_M], 0.0, settle), ("retreat", [px, py, self.CARRY_Z_M], 0.0, 0)]

    def act(self, obs):
        # once descending to the real grasp, the waypoints stay fixed (the object moves with the hand)
        waypoints = self.frozen or self.plan()
        self.phase_name, goal, grip, settle = waypoints[min(self.phase, len(waypoints) - 1)]
        if self.phase_name == "descend":
            self.frozen = waypoints
        delta = np.asarray(goal) - self.world.ee_target
        dist = np.linalg.norm(delta)
        if dist > MAX_STEP_M:
            delta *= MAX_STEP_M / dist
        reached = dist <= MAX_STEP_M and self.wait >= settle
        if dist <= MAX_STEP_M and not reached:  # at the waypoint: wait for the fingers to settle
            self.wait += 1
        if reached and self.phase < len(waypoints) - 1:
            self.phase, self.wait = self.phase + 1, 0
        elif reached and self.pair + 1 < len(self.world.scene["pairs"]):
            self.pair, self.phase, self.wait, self.frozen = self.pair + 1, 0, 0, None  # two-step: next pair
        return np.array([*delta, grip], dtype=np.float32)

def run_expert(world, scene, max_steps, miss=False, keep_data=True):
    """One expert episode -> dict(success, reason, steps, credit, data: the per-frame arrays a demo stores)."""
    obs, expert = world.reset(scene), Expert(world, miss=miss)
    data = {k: [] for k in ("third", "wrist", "seg", "actions", "ee_pos", "gripper_closed", "finger_width_m")}
    done, success, reason, credit = False, False, "timeout", 0.0
    for _ in range(max_steps * len(scene["pairs"])):
        action = expert.act(obs)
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


# --- Recording demonstrations: the episode format ----------------------------------------------
def jpeg_bytes(rgb):
    """RGB -> JPEG bytes at JPEG_QUALITY; a failed encoding is an error, never an empty frame."""
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"cv2.imencode failed on a {rgb.shape} {rgb.dtype} image")
    return np.frombuffer(buffer, np.uint8)

def decode_jpeg(blob):
    return cv2.cvtColor(cv2.imdecode(blob, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

def save_episode(path, data, scene, registry, meta):
    """One episode -> one compressed .npz: JPEG frames, int16 segmentation, arrays, a JSON string."""
    streams = {}
    for key in ("third", "wrist"):
        blobs = [jpeg_bytes(f) for f in data[key]]
        streams[key], streams[key + "_offsets"] = np.concatenate(blobs), np.cumsum([0] + [len(b) for b in blobs])
    info = dict(instruction=scene["instruction"], target_object=scene["target_object"],
                target_location=scene["target_location"], registry=registry, scene=scene, meta=meta)
    tmp = path + ".tmp.npz"  # write then rename: an interrupted recording never leaves half a file
    np.savez_compressed(tmp, **streams, seg=data["seg"], actions=data["actions"], ee_pos=data["ee_pos"],
                        gripper_closed=np.asarray(data["gripper_closed"], np.float32),
                        finger_width_m=np.asarray(data["finger_width_m"], np.float32), info=json.dumps(info))
    os.replace(tmp, path)

def load_episode(path):
    """The inverse of save_episode: the episode dict of the contracts (images decoded to RGB)."""
    with np.load(path) as z:
        info = json.loads(str(z["info"]))
        episode = {k: z[k] for k in ("seg", "actions", "ee_pos", "gripper_closed")}
        # demos recorded before the finger width was stored: a closed gripper read as holding something
        episode["finger_width_m"] = z["finger_width_m"] if "finger_width_m" in z else 0.045 * episode["gripper_closed"]
        for key in ("third", "wrist"):
            blob, offsets = z[key], z[key + "_offsets"]
            episode[key] = np.stack([decode_jpeg(blob[a:b]) for a, b in zip(offsets[:-1], offsets[1:])])
    episode.update((k, info[k]) for k in ("instruction", "registry", "target_object", "target_location", "meta", "scene"))
    return episode

def record(out, episodes, seed=DEMO_SEED, split="id", task="one_step", max_steps=120, miss_fraction=0.0,
           max_failures=None, world=None):
    """Record successful expert episodes into `out`; episodes already on disk are kept (resume). Episode i misses
    its first grasp on purpose when its own draw falls under miss_fraction. Gives up (UserError) after
    max_failures failed attempts (default: as many as episodes asked for, at least 10)."""
    if seed < DEMO_SEED:
        raise UserError(f"demo seeds start at {DEMO_SEED} (evaluation uses the seeds below); got --seed {seed}")
    os.makedirs(out, exist_ok=True)
    world, attempt, failures = world or World(), 0, {}
    saved = len(glob.glob(os.path.join(out, "episode_*.npz")))
    max_failures = max(10, episodes) if max_failures is None else max_failures
    with tqdm(total=episodes, initial=min(saved, episodes), desc="recording", file=sys.stderr, disable=None) as bar:
        while saved < episodes:
            path = os.path.join(out, f"episode_{attempt:05d}.npz")
            rng, attempt = episode_rng(seed, attempt), attempt + 1
            if os.path.exists(path):
                continue
            scene = sample_scene(split, rng, task=task)
            miss = bool(np.random.default_rng([seed, attempt - 1, 7]).random() < miss_fraction)
            result = run_expert(world, scene, max_steps, miss=miss)
            if not result["success"]:  # train on successes only
                failures[result["reason"]] = failures.get(result["reason"], 0) + 1
                if sum(failures.values()) >= max_failures:
                    raise UserError(f"the expert failed {sum(failures.values())} times ({failures}) after "
                                    f"{saved} saved episodes; giving up (task {task}, split {split})")
                continue
            meta = dict(split=split, seed=seed, episode=attempt - 1, steps=result["steps"], missed_on_purpose=miss)
            save_episode(path, result["data"], scene, dict(world.registry), meta)
            saved += 1
            bar.update(1)
    return dict(recorded=saved, failed=sum(failures.values()), failures=failures, out=out, split=split, task=task)


# --- Demo: the expert's GIF, or `record` --------------------------------------------------------
def write_gif(path, frames, fps=CONTROL_HZ):
    """Frames (H, W, 3) uint8 -> an animated GIF at the cameras' resolution."""
    from PIL import Image  # pillow writes animated GIFs; OpenCV does not
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True)

def parse_config(argv):
    """Flags come from the Config fields; a leading `record` picks the command. Bad values exit 2."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("command", nargs="?", default="demo", choices=["demo", "record"])
    for field in dataclasses.fields(Config):  # a bool field is a switch; the others take a value of their type
        kind = dict(action="store_true") if isinstance(field.default, bool) else dict(type=type(field.default))
        parser.add_argument("--" + field.name.replace("_", "-"), default=field.default, **kind)
    args = vars(parser.parse_args(argv))  # argparse exits with code 2 on a bad flag or type
    command, cfg = args.pop("command"), Config(**args)
    if cfg.task not in TASKS or cfg.split not in SPLITS:
        raise UserError(f"expected --task {'|'.join(TASKS)} and --split {'|'.join(SPLITS)}")
    if cfg.episodes < 1 or cfg.max_steps < 1 or not 0 <= cfg.miss_fraction <= 1:
        raise UserError("--episodes and --max-steps must be positive, --miss-fraction in [0, 1]")
    return command, cfg

def main(argv=None):
    try:
        command, cfg = parse_config(sys.argv[1:] if argv is None else argv)
        world, frames, results = World(gui=cfg.gui), [], []
        if command == "record":
            print(json.dumps(record(cfg.out, cfg.episodes, cfg.seed, cfg.split, cfg.task, cfg.max_steps,
                                    cfg.miss_fraction, world=world)))
            return 0
        for episode in range(cfg.episodes):
            scene = sample_scene(cfg.split, episode_rng(cfg.seed, episode), task=cfg.task)
            result = run_expert(world, scene, cfg.max_steps, miss=cfg.miss_fraction > 0)
            frames += list(np.concatenate([result["data"]["third"], result["data"]["wrist"]], axis=2))  # side by side
            results.append(dict(instruction=scene["instruction"], success=result["success"], reason=result["reason"]))
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    write_gif(cfg.gif, frames)
    print(json.dumps(dict(gif=cfg.gif, episodes=results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
