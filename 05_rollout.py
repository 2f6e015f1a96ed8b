"""05_rollout.py: the robot world, a scripted expert, demonstrations, and closed-loop evaluation.

VP-VLA's real-robot experiments (Sec. 4.4 of the paper) use a table-mounted Franka arm with two RGB
cameras, a fixed third-person view and a wrist view, both 224x224. This file builds that world in
pybullet, small enough to run on a laptop CPU:

  * a Franka Panda at the edge of a table, 3 coloured objects and 2 coloured trays;
  * a language instruction per episode ("pick up the red cube and place it in the blue tray");
  * three splits: `id` (training colours and cells), `ood_color` (the target has a colour never seen
    in training) and `ood_position` (the objects stand in grid cells training never uses), as the
    paper's egg experiment does on its 4x4 grid;
  * three task families: one_step (the default), two_step (", then put ...": four subtasks, three
    gripper events) and grid (place into a named cell of the grid, scored with the paper's egg-carton
    partial credit; the split ood_cell names cells no demo placed into);
  * a scripted expert that moves through waypoints, used to record demonstrations;
  * the evaluation loop with a progress bar, a GIF and one JSON line of results.

Run it (inside the venv):
    python 05_rollout.py --policy expert --split id --episodes 50 --seed 0 --gif runs/expert.gif
    python 05_rollout.py record --episodes 200 --out data/demos
    python 05_rollout.py --policy expert --task grid --split ood_cell --episodes 10 --seed 0
"""
import dataclasses
import glob
import importlib
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
import pybullet_data
from tqdm import tqdm

planner_lib = importlib.import_module("01_planner")  # System 2 (Sec. 3.2)
prompts_lib = importlib.import_module("02_prompts")  # grounding and drawing (Sec. 3.2, Eq. 4)
policy_lib = importlib.import_module("03_policy")  # System 1 (Sec. 3.3)


@dataclass
class Config:
    policy: str = "expert"  # "expert" or the path of a checkpoint written by 04_train.py
    split: str = "id"  # id | ood_color | ood_position (see SPLITS below)
    task: str = "one_step"  # one_step ("put the red cube in the blue tray") | two_step (", then put ...")
    #   | grid ("put the red cube in the cell at row 2, column 3": the egg-carton test, partial credit)
    episodes: int = 50  # episodes to evaluate (or to record with the `record` command)
    seed: int = 0  # episode i of seed s always builds the same scene
    gif: str = ""  # write the first episodes as an animated GIF here ("" = no GIF)
    gif_episodes: int = 2  # how many episodes go into the GIF (each frame costs memory)
    colors: str = ""  # comma-separated colour names for the objects, overriding the split's
    shapes: str = ""  # comma-separated shapes for the objects (cube, cylinder), default all cubes
    max_steps: int = 120  # control steps per (object, tray) pair before a timeout (the expert needs ~35)
    gui: bool = False  # open a pybullet window instead of rendering off-screen
    out: str = "data/demos"  # `record`: where the episode files go
    vlm: str = "stub"  # System 2's VLM: "stub" (offline, default) or "openai" (any /v1/chat/completions server)
    base_url: str = "http://127.0.0.1:8000/v1"  # --vlm openai: the server
    model: str = "Qwen/Qwen3-VL-4B-Instruct"  # --vlm openai: the model it serves
    user_box: str = ""  # "x1,y1,x2,y2" third-person pixels: a user-drawn placement box replaces the planner's


# --- The colour table and the splits ------------------------------------------------------------
# One table of named colours, so a user can ask for any of them with --colors. White and black are
# missing on purpose: the visual prompts of 02_prompts.py are drawn in white with a black outline.
COLORS = {
    "red": (220, 40, 40), "green": (40, 170, 60), "blue": (40, 80, 220), "yellow": (235, 210, 40),
    "orange": (245, 130, 30), "purple": (130, 50, 180), "pink": (245, 130, 190), "cyan": (40, 200, 220),
    "brown": (130, 80, 40), "magenta": (220, 40, 200), "lime": (150, 230, 40), "navy": (20, 30, 110),
    "teal": (20, 130, 130), "olive": (120, 120, 30),
}
SHAPES = ("cube", "cylinder")
TRAIN_COLORS = ("red", "blue", "yellow", "orange", "pink", "cyan")  # the only colours demos ever show

# The objects stand on a 4x4 grid of 8 cm cells in front of the robot. Training uses the "white"
# squares of a checkerboard, ood_position the "black" ones: no object ever stands in a held-out cell
# during training, and two objects of one split are never side by side (no finger collisions).
GRID_X_M = (0.38, 0.46, 0.54, 0.62)  # cell centres, metres from the robot base (rows)
GRID_Y_M = (-0.12, -0.04, 0.04, 0.12)  # cell centres (columns)
CELL_HALF_M = 0.04  # half an 8 cm cell
ID_CELLS = tuple((r, c) for r in range(4) for c in range(4) if (r + c) % 2 == 0)
OOD_CELLS = tuple((r, c) for r in range(4) for c in range(4) if (r + c) % 2 == 1)

SPLITS = {  # the split definitions, all in one place (README: "Splits"); place_cells: the grid task's targets
    "id": dict(object_colors=TRAIN_COLORS, target_colors=TRAIN_COLORS, cells=ID_CELLS, place_cells=ID_CELLS),
    "ood_color": dict(object_colors=TRAIN_COLORS, target_colors=("purple", "green"), cells=ID_CELLS,
                      place_cells=ID_CELLS),
    "ood_position": dict(object_colors=TRAIN_COLORS, target_colors=TRAIN_COLORS, cells=OOD_CELLS,
                         place_cells=ID_CELLS),
    # as id, but the grid task's target cell is one no demo ever placed into (the egg test's held-out cells)
    "ood_cell": dict(object_colors=TRAIN_COLORS, target_colors=TRAIN_COLORS, cells=ID_CELLS, place_cells=OOD_CELLS),
}
CONTAINER_COLORS = TRAIN_COLORS  # trays take training colours in every split
TRAY_SLOTS_Y_M = (-0.27, 0.27)  # the two trays stand left and right of the grid
TASKS = ("one_step", "two_step", "grid")
INSTRUCTION_TEMPLATES = (
    "pick up the {obj} and place it in the {loc}",
    "put the {obj} in the {loc}",
    "move the {obj} to the {loc}",
)


# --- The egg-carton grid (Sec. 4.4, Fig. 5 of the paper, in small) --------------------------------
# In the grid task the place to put an object is a cell of the same 4x4 grid: "the cell at row 2,
# column 3" (row 1 is nearest the robot, column 1 on the left of the camera image). The camera never
# moves, so a cell's box on the third-person image is a fixed rectangle: World.reset enters it in the
# registry beside the bodies, and the simulator grounder finds it like one (02_prompts.ground_sim).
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
    """The paper's egg-carton score: 1 for the target cell, 0.5 for a side neighbour, 0.25 for a
    diagonal one, 0 anywhere else (or off the grid)."""
    if cell is None:
        return 0.0
    dr, dc = abs(cell[0] - target[0]), abs(cell[1] - target[1])
    return {(0, 0): 1.0, (0, 1): 0.5, (1, 0): 0.5, (1, 1): 0.25}.get((dr, dc), 0.0)


# --- Scene geometry ----------------------------------------------------------------------------
CUBE_HALF_M = 0.0225  # 4.5 cm cubes: the Panda's fingers open to 8 cm
TRAY_HALF_M, TRAY_WALL_M = 0.06, 0.02  # 12 cm trays with 2 cm walls (low: the hand passes over)
CONTROL_HZ, SIM_HZ = 10, 240  # 24 physics steps per control step
MAX_STEP_M = 0.03  # the largest end-effector move per control step (0.3 m/s)
WORKSPACE_LO = np.array([0.25, -0.42, 0.015])  # the commanded end effector is kept inside this box
WORKSPACE_HI = np.array([0.75, 0.42, 0.35])
HOME_M = np.array([0.45, 0.0, 0.25])
IMAGE_SIZE = 224
PANDA_EE_LINK, PANDA_HAND_LINK, PANDA_FINGERS = 11, 8, (9, 10)
GRIPPER_CLOSED_BELOW_M = 0.07  # finger opening under which the gripper reads as "closed"
# Third-person camera: in front of the table, looking back at the robot and down on the grid.
THIRD_EYE, THIRD_TARGET, THIRD_FOV_DEG = (0.86, 0.0, 0.66), (0.49, 0.0, 0.0), 52.0


def low_poly_panda_urdf():
    """The stock panda.urdf with its collision meshes as visuals: ~3.4k instead of ~100k faces.

    Software rendering cost grows with the face count (and with the pixels each face fills: see the
    cached table background in World): this takes one 224x224 frame from 25 ms to 7 ms on a 2-core CPU
    (README: "Fast rendering"). The arm looks blockier; the policy
    does not care, and the grasping geometry is unchanged because collisions used these meshes anyway.
    """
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
    return np.array(pb.computeViewMatrix(eye, target, up)).reshape(4, 4).T  # column-major -> (4,4)


def projection_matrix(fov_deg):
    return np.array(pb.computeProjectionMatrixFOV(fov_deg, 1.0, 0.02, 3.0)).reshape(4, 4).T


def project(point_xyz, view, proj, size=IMAGE_SIZE):
    """A 3D point in metres -> (u, v) pixel of a camera with these matrices (OpenGL conventions)."""
    clip = proj @ view @ np.append(np.asarray(point_xyz, float), 1.0)  # (4,)
    ndc = clip[:3] / clip[3]
    return np.array([(ndc[0] + 1) / 2 * size, (1 - ndc[1]) / 2 * size])


def table_region(box, view, proj, size=IMAGE_SIZE):
    """A pixel box (x1, y1, x2, y2) of a camera -> the table area (x1, y1, x2, y2 metres) it covers:
    each corner's viewing ray is cut with the table plane z = 0 (the inverse of `project`)."""
    unproject = np.linalg.inv(proj @ view)
    corners = []
    for u, v in [(box[0], box[1]), (box[2], box[1]), (box[0], box[3]), (box[2], box[3])]:
        ndc_x, ndc_y = 2 * u / size - 1, 1 - 2 * v / size
        near, far = (unproject @ [ndc_x, ndc_y, d, 1.0] for d in (-1.0, 1.0))
        near, far = near[:3] / near[3], far[:3] / far[3]
        corners.append(near + (0.0 - near[2]) / (far[2] - near[2]) * (far - near))  # on z = 0
    corners = np.array(corners)
    return [*corners[:, :2].min(0).round(4).tolist(), *corners[:, :2].max(0).round(4).tolist()]


class World:
    """One pybullet world: the robot and table persist, objects and trays are rebuilt per episode."""

    def __init__(self, gui=False):
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        pb.setTimeStep(1.0 / SIM_HZ, physicsClientId=self.client)
        self.table = self._box([0.35, 0.0, -0.02], [0.55, 0.6, 0.02], (175, 160, 140), mass=0)
        self.third_view = view_matrix(THIRD_EYE, THIRD_TARGET, (0, 0, 1))
        self.third_proj = projection_matrix(THIRD_FOV_DEG)
        self.wrist_proj = projection_matrix(80.0)
        # The table fills most pixels and filling them is ~2/3 of a frame's cost. It never moves, so it
        # is rendered once as a background and pasted behind whatever the cameras see (README: "Fast
        # rendering"); the wrist camera, which looks down at the table, gets the table's colour.
        self.third_background, _ = self.render(self.third_view, self.third_proj, segmentation=False)
        self.table_rgb = np.median(self.third_background[IMAGE_SIZE // 2:], axis=(0, 1)).astype(np.uint8)
        pb.changeVisualShape(self.table, -1, rgbaColor=(0, 0, 0, 0), physicsClientId=self.client)
        self.robot = pb.loadURDF(low_poly_panda_urdf(), [0, 0, 0], useFixedBase=True,
                                 flags=pb.URDF_ENABLE_CACHED_GRAPHICS_SHAPES, physicsClientId=self.client)
        for link in range(-1, 12):  # one dark grey: far from every scene colour and from the white prompts
            pb.changeVisualShape(self.robot, link, rgbaColor=(0.35, 0.35, 0.38, 1), physicsClientId=self.client)
        for finger in PANDA_FINGERS:  # grippy fingertips: the cube must not slip while carried
            pb.changeDynamics(self.robot, finger, lateralFriction=1.5, physicsClientId=self.client)
        self.arm_joints = list(range(7))
        self.rest_pose = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
        self.bodies = []

    def _box(self, pos, half, rgb, mass=0.0):
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[c / 255 for c in rgb] + [1],
                                   physicsClientId=self.client)
        return pb.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=self.client)

    def _object(self, shape, pos, rgb, yaw):
        c = self.client
        if shape == "cube":
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[CUBE_HALF_M] * 3, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[CUBE_HALF_M] * 3,
                                       rgbaColor=[v / 255 for v in rgb] + [1], physicsClientId=c)
        else:
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=CUBE_HALF_M, height=2 * CUBE_HALF_M, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=CUBE_HALF_M, length=2 * CUBE_HALF_M,
                                       rgbaColor=[v / 255 for v in rgb] + [1], physicsClientId=c)
        body = pb.createMultiBody(0.05, col, vis, basePosition=[pos[0], pos[1], CUBE_HALF_M + 0.001],
                                  baseOrientation=pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=1.5, spinningFriction=0.01, physicsClientId=c)
        return body

    def _tray(self, pos, rgb):
        """A flat tray with four low walls, one rigid body (so one id in the segmentation buffer)."""
        h, w, c = TRAY_HALF_M, TRAY_WALL_M, self.client
        parts = [([0, 0, 0.003], [h, h, 0.003])] + [
            ([sx * (h - 0.004), 0, w / 2], [0.004, h, w / 2]) for sx in (-1, 1)] + [
            ([0, sy * (h - 0.004), w / 2], [h, 0.004, w / 2]) for sy in (-1, 1)]
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * 5, halfExtents=[p[1] for p in parts],
                                           collisionFramePositions=[p[0] for p in parts], physicsClientId=c)
        vis = pb.createVisualShapeArray([pb.GEOM_BOX] * 5, halfExtents=[p[1] for p in parts],
                                        visualFramePositions=[p[0] for p in parts],
                                        rgbaColors=[[v / 255 for v in rgb] + [1]] * 5, physicsClientId=c)
        return pb.createMultiBody(0, col, vis, basePosition=[pos[0], pos[1], 0.0], physicsClientId=c)

    # --- episodes ----------------------------------------------------------------------------
    def reset(self, scene):
        """Build the scene described by `sample_scene` and put the arm at home, gripper open."""
        c = self.client
        for body in self.bodies:
            pb.removeBody(body, physicsClientId=c)
        self.scene = scene
        self.registry = {}
        for obj in scene["objects"]:
            self.registry[obj["name"]] = self._object(obj["shape"], obj["xy"], COLORS[obj["color"]], obj["yaw"])
        for tray in scene["containers"]:
            self.registry[tray["name"]] = self._tray(tray["xy"], COLORS[tray["color"]])
        self.bodies = list(self.registry.values())
        if scene.get("place_cell"):  # the grid task: the target cell is a named region, found as its box
            row, col = scene["place_cell"]
            corners = [project((GRID_X_M[row] + dx, GRID_Y_M[col] + dy, 0.0), self.third_view, self.third_proj)
                       for dx in (-CELL_HALF_M, CELL_HALF_M) for dy in (-CELL_HALF_M, CELL_HALF_M)]
            lo, hi = np.min(corners, 0), np.max(corners, 0)
            self.registry[cell_name(scene["place_cell"])] = [int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])]
        self.lifted, self.credit = False, None  # grid task: has the target left the table; its score
        for j, q in zip(self.arm_joints, self.rest_pose):
            pb.resetJointState(self.robot, j, q, physicsClientId=c)
        for finger in PANDA_FINGERS:
            pb.resetJointState(self.robot, finger, 0.04, physicsClientId=c)
        self.ee_target = HOME_M.copy()
        self.grip_command = 0.0
        self._drive_arm()
        for _ in range(SIM_HZ // 2):  # let the arm reach home and the objects settle
            pb.stepSimulation(physicsClientId=c)
        self.t = 0
        return self.observe()

    def _drive_arm(self):
        down = pb.getQuaternionFromEuler([math.pi, 0, 0])  # fingers point at the table
        q = pb.calculateInverseKinematics(self.robot, PANDA_EE_LINK, self.ee_target.tolist(), down,
                                          restPoses=self.rest_pose + [0.04, 0.04], maxNumIterations=30,
                                          physicsClientId=self.client)
        pb.setJointMotorControlArray(self.robot, self.arm_joints, pb.POSITION_CONTROL, targetPositions=q[:7],
                                     forces=[200.0] * 7, physicsClientId=self.client)
        finger_target = 0.0 if self.grip_command > 0.5 else 0.04
        pb.setJointMotorControlArray(self.robot, list(PANDA_FINGERS), pb.POSITION_CONTROL,
                                     targetPositions=[finger_target] * 2, forces=[40.0] * 2,
                                     physicsClientId=self.client)

    def step(self, action):
        """Apply one action [dx, dy, dz (metres), grip (1 close, 0 open)] for one control period."""
        action = np.asarray(action, dtype=np.float64)
        delta = np.clip(action[:3], -MAX_STEP_M, MAX_STEP_M)
        self.ee_target = np.clip(self.ee_target + delta, WORKSPACE_LO, WORKSPACE_HI)
        self.grip_command = float(action[3] > 0.5)
        self._drive_arm()
        for _ in range(SIM_HZ // CONTROL_HZ):
            pb.stepSimulation(physicsClientId=self.client)
        self.t += 1
        return self.observe()

    def ee_pos(self):
        return np.array(pb.getLinkState(self.robot, PANDA_EE_LINK, physicsClientId=self.client)[4])

    def finger_width_m(self):
        return sum(pb.getJointState(self.robot, f, physicsClientId=self.client)[0] for f in PANDA_FINGERS)

    def place_pos(self, name):
        """Where a place subtask's location is: a tray's position, or a grid cell's centre."""
        cell = parse_cell(name)
        return np.array([GRID_X_M[cell[0]], GRID_Y_M[cell[1]], 0.0]) if cell else self.body_pos(name)

    def body_pos(self, name):
        return np.array(pb.getBasePositionAndOrientation(self.registry[name], physicsClientId=self.client)[0])

    def wrist_view(self):
        """The wrist camera rides on the hand, a little behind the fingers, looking along them."""
        pos, orn = pb.getLinkState(self.robot, PANDA_HAND_LINK, physicsClientId=self.client)[4:6]
        rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        eye = np.array(pos) + rot @ [0.07, 0.0, 0.02]
        return view_matrix(eye, np.array(pos) + rot @ [0.0, 0.0, 0.25], rot @ [-1.0, 0.0, 0.0])

    def render(self, view, proj, segmentation, background=None):
        """One 224x224 frame; pixels where nothing was drawn (seg -1) show `background` instead."""
        flags = 0 if segmentation or background is not None else pb.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = pb.getCameraImage(
            IMAGE_SIZE, IMAGE_SIZE, view.T.reshape(-1).tolist(), proj.T.reshape(-1).tolist(),
            renderer=pb.ER_TINY_RENDERER, shadow=0, flags=flags, physicsClientId=self.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(IMAGE_SIZE, IMAGE_SIZE, 4)[..., :3]
        if flags:
            return rgb, None
        seg = np.asarray(seg, dtype=np.int32).reshape(IMAGE_SIZE, IMAGE_SIZE)
        if background is not None:
            rgb = np.where((seg < 0)[..., None], background, rgb)  # (224,224,3)
            seg = np.where(seg < 0, self.table, seg)  # the pasted table keeps its body id
        return rgb, seg

    def observe(self):
        third, seg = self.render(self.third_view, self.third_proj, True, background=self.third_background)
        wrist, _ = self.render(self.wrist_view(), self.wrist_proj, False, background=self.table_rgb)
        return {"third": third, "wrist": wrist, "seg": seg, "ee_pos": self.ee_pos().astype(np.float32),
                "gripper_closed": float(self.finger_width_m() < GRIPPER_CLOSED_BELOW_M),
                "instruction": self.scene["instruction"]}


# --- Scenes and instructions -------------------------------------------------------------------
def parse_names(text, known, what):
    """'red,blue' -> ['red', 'blue']; an unknown name is a user error (exit 2 with the known names)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UserError(f"unknown {what} {', '.join(unknown)}; known {what}s: {', '.join(known)}")
    return names


class UserError(Exception):
    """A mistake in what the user asked for: printed as one line, exit code 2."""


def sample_scene(split, rng, colors=None, shapes=None, task="one_step"):
    """A scene as plain data: 3 objects on grid cells, 2 trays, the (object, tray) pairs to place and
    an instruction. task "two_step" chains two pairs ("put A in X, then put B in Y"); task "grid"
    names a free cell of the split's place_cells instead of a tray (the egg-carton test).

    The target object takes a colour from the split's target colours, the distractors and trays from
    the training colours; all five colours differ so a colour name always means one thing.
    `colors` / `shapes` (from --colors / --shapes) override the split: the first colour is the target's.
    """
    spec = SPLITS[split]
    if colors:
        target_color = colors[0]
        distractor_pool = list(colors[1:]) or [c for c in spec["object_colors"] if c != target_color]
    else:
        target_color = str(rng.choice(spec["target_colors"]))
        distractor_pool = [c for c in spec["object_colors"] if c != target_color]
    distractor_colors = [str(c) for c in rng.choice(distractor_pool, size=2, replace=len(distractor_pool) < 2)]
    object_colors = [target_color] + distractor_colors
    tray_pool = [c for c in CONTAINER_COLORS if c not in object_colors]
    if len(tray_pool) < 2:  # the user's --colors took the training colours: borrow from the table
        tray_pool = [c for c in COLORS if c not in object_colors]
    tray_colors = [str(c) for c in rng.choice(tray_pool, size=2, replace=False)]
    shapes = shapes or ["cube"]
    cell_ids = rng.choice(len(spec["cells"]), size=3, replace=False)
    objects = []
    for i, (color, cell) in enumerate(zip(object_colors, cell_ids)):
        row, col = spec["cells"][cell]
        jitter = rng.uniform(-0.012, 0.012, size=2)  # +-1.2 cm inside an 8 cm cell
        shape = shapes[i % len(shapes)] if len(shapes) > 1 else shapes[0]
        objects.append(dict(name=f"{color} {shape}", color=color, shape=shape, cell=(int(row), int(col)),
                            xy=(GRID_X_M[row] + jitter[0], GRID_Y_M[col] + jitter[1]),
                            yaw=float(rng.uniform(-0.3, 0.3))))
    containers = [dict(name=f"{color} tray", color=color,
                       xy=(0.50 + rng.uniform(-0.06, 0.06), y + rng.uniform(-0.02, 0.02)))
                  for color, y in zip(tray_colors, TRAY_SLOTS_Y_M)]
    first_tray = int(rng.integers(2))
    template = INSTRUCTION_TEMPLATES[int(rng.integers(len(INSTRUCTION_TEMPLATES)))]
    pairs = [[objects[0]["name"], containers[first_tray]["name"]]]
    instruction = template.format(obj=pairs[0][0], loc=pairs[0][1])
    if task == "two_step":  # the second object goes to the other tray
        pairs.append([objects[1]["name"], containers[1 - first_tray]["name"]])
        instruction = "put the {} in the {}, then put the {} in the {}".format(*pairs[0], *pairs[1])
    place_cell = None
    if task == "grid":  # a free cell: no object stands in it
        free = [c for c in spec["place_cells"] if c not in {o["cell"] for o in objects}]
        place_cell = tuple(int(v) for v in free[int(rng.integers(len(free)))])
        pairs = [[objects[0]["name"], cell_name(place_cell)]]
        instruction = template.format(obj=pairs[0][0], loc=pairs[0][1])
    order = rng.permutation(3)  # the target is not always the first body created
    return dict(split=split, task=task, objects=[objects[i] for i in order], containers=containers,
                pairs=pairs, target_object=pairs[0][0], target_location=pairs[0][1], instruction=instruction,
                place_cell=place_cell)


def episode_rng(seed, episode):
    """Episode i of seed s: its own generator, so episodes reproduce individually."""
    return np.random.default_rng([seed, episode])


# --- Success and failure -----------------------------------------------------------------------
def in_tray(world, obj_name, tray_name):
    obj, tray = world.body_pos(obj_name), world.body_pos(tray_name)
    inside = np.all(np.abs(obj[:2] - tray[:2]) < TRAY_HALF_M - 0.01)
    return bool(inside and obj[2] < 0.06)


def placed(world, obj_name, tray_name):
    """Resting in the tray and let go: no finger touches it and the gripper is open."""
    touching = pb.getContactPoints(world.robot, world.registry[obj_name], physicsClientId=world.client)
    released = world.finger_width_m() > GRIPPER_CLOSED_BELOW_M and not touching
    if tray_name is None:  # a user-drawn region: resting low, anywhere
        return released and world.body_pos(obj_name)[2] < 0.06
    return released and in_tray(world, obj_name, tray_name)


def episode_status(world):
    """(done, success, reason): success = every target resting in its tray, released. With a user-drawn
    box (scene["user_region"], metres on the table) the target must rest inside that region instead.
    In the grid task the episode ends when the target, once lifted, rests released on the table:
    world.credit is then its partial credit, and success means the exact cell."""
    scene, trays = world.scene, [c["name"] for c in world.scene["containers"]]
    if scene.get("place_cell"):
        obj = world.body_pos(scene["target_object"])
        world.lifted |= bool(obj[2] > 0.07)
        if world.lifted and placed(world, scene["target_object"], None):
            world.credit = partial_credit(cell_of(obj[:2]), tuple(scene["place_cell"]))
            return True, world.credit == 1.0, "success" if world.credit == 1.0 else "wrong_cell"
    if scene.get("user_region"):
        x1, y1, x2, y2 = scene["user_region"]
        obj = world.body_pos(scene["target_object"])
        if placed(world, scene["target_object"], None) and x1 <= obj[0] <= x2 and y1 <= obj[1] <= y2:
            return True, True, "success"
        trays = []  # a tray is just a place on the table now: no "wrong container"
    for obj_name, tray_name in scene["pairs"]:
        obj = world.body_pos(obj_name)
        if obj[2] < -0.05 or np.any(np.abs(obj[:2] - [0.35, 0.0]) > [0.55, 0.6]):
            return True, False, "dropped_off_table"
        if any(placed(world, obj_name, t) for t in trays if t != tray_name):
            return True, False, "wrong_container"
    if not scene.get("user_region") and not scene.get("place_cell") and all(placed(world, *p) for p in scene["pairs"]):
        return True, True, "success"
    if np.linalg.norm(world.ee_pos() - world.ee_target) > 0.08:
        return True, False, "arm_stuck"  # the hand is pinned against something it cannot pass
    return False, False, ""


# --- The scripted expert -----------------------------------------------------------------------
class Expert:
    """Waypoints with privileged object positions: above object, descend, close, lift, above tray,
    descend, open, retreat. Each move goes at constant speed in a straight line (MAX_STEP_M per step),
    so the actions a policy must imitate are smooth, bounded and the same from episode to episode.
    """

    GRASP_Z_M, HOVER_Z_M, CARRY_Z_M, RELEASE_Z_M = 0.022, 0.13, 0.16, 0.08
    SETTLE_STEPS = 3  # control steps to wait while the fingers close or open

    def __init__(self, world):
        self.world = world
        self.reset()

    def reset(self):
        self.pair, self.phase, self.wait = 0, 0, 0

    def plan(self):
        """The waypoints of the current (object, tray) pair: (name, xyz, gripper command, settle steps)."""
        obj_name, place_name = self.world.scene["pairs"][self.pair]
        obj, tray = self.world.body_pos(obj_name), self.world.place_pos(place_name)
        return [("reach", [obj[0], obj[1], self.HOVER_Z_M], 0.0, 0),
                ("descend", [obj[0], obj[1], self.GRASP_Z_M], 0.0, 0),
                ("grasp", [obj[0], obj[1], self.GRASP_Z_M], 1.0, self.SETTLE_STEPS),
                ("lift", [obj[0], obj[1], self.CARRY_Z_M], 1.0, 0),
                ("carry", [tray[0], tray[1], self.CARRY_Z_M], 1.0, 0),
                ("lower", [tray[0], tray[1], self.RELEASE_Z_M], 1.0, 0),
                ("release", [tray[0], tray[1], self.RELEASE_Z_M], 0.0, self.SETTLE_STEPS),
                ("retreat", [tray[0], tray[1], self.CARRY_Z_M], 0.0, 0)]

    def act(self, obs):
        waypoints = self.plan() if self.phase < 2 else self._frozen
        if self.phase == 1:
            self._frozen = waypoints  # once descending, the grasp point stays fixed
        name, goal, grip, settle = waypoints[min(self.phase, len(waypoints) - 1)]
        delta = np.asarray(goal) - self.world.ee_target
        dist = np.linalg.norm(delta)
        if dist > MAX_STEP_M:
            delta *= MAX_STEP_M / dist
        reached = dist <= MAX_STEP_M
        if reached and self.wait < settle:
            self.wait += 1
            reached = False
        if reached and self.phase < len(waypoints) - 1:
            self.phase, self.wait = self.phase + 1, 0
        elif reached and self.pair + 1 < len(self.world.scene["pairs"]):
            self.pair, self.phase, self.wait = self.pair + 1, 0, 0  # two-step task: on to the next pair
        self.phase_name = name
        return np.array([*delta, grip], dtype=np.float32)


# --- The closed loop of VP-VLA (Sec. 3.2-3.3) -----------------------------------------------
class VPVLAAgent:
    """The closed loop of VP-VLA (Sec. 3): System 2 on events, grounding, prompts, System 1 chunks.

        every step:   obs -> event detector (Eq. 2) -> planner (only at t=0 and on events, Eq. 3)
        every chunk:  names -> masks (Eq. 4) -> crosshair / box -> I_vp -> policy -> K actions (Eq. 5)

    An event also drops the rest of the current chunk: the prompt has just changed (object -> tray),
    and the old chunk was planned for the old one.
    """

    def __init__(self, policy, vlm=None, user_box=None, name="policy"):
        self.policy, self.vlm, self.user_box, self.name = policy, vlm, user_box, name
        self.variant = policy.variant
        self.planner_calls = 0
        self.chunk_seconds = []

    def reset(self, world):
        self.world, self.chunk, self.last_seen, self.last_prompt = world, [], {}, None
        self.planner = planner_lib.Planner(world.scene["instruction"], vlm=self.vlm)
        self.policy.reset()

    def ground(self, plan, obs):
        """The current plan's names -> {"crosshair", "box", "phase"} on this frame (Eq. 4)."""
        ground = lambda name: prompts_lib.ground_sim(name, obs["seg"], self.world.registry)
        frame = prompts_lib.ground_plan(plan, self.planner.subtasks, ground, self.last_seen)
        if self.user_box is not None:
            frame["box"] = self.user_box  # the user's box replaces the planner's (the egg-carton test)
        return frame

    def act(self, obs):
        out = self.planner.step(obs["third"], obs["gripper_closed"], float(obs["ee_pos"][2]))
        plan, event = self.planner.current, out is not None
        self.planner_calls += event
        info = {"phase": f"{plan.subtask_index + 1}/{len(self.planner.subtasks)} {plan.subtask}"
                         + (" (done)" if plan.done else ""), "event": event, "prompt_image": None}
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
                    obs["third"], frame, variant_style=self.variant["style"],
                    decomposition=self.variant["decomposition"], size=self.policy.resolution)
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
        self.expert = Expert(world)

    def act(self, obs):
        action = self.expert.act(obs)
        return action, {"phase": self.expert.phase_name, "prompt_image": None}


def run_episode(world, scene, agent, max_steps, keep_frames=False, keep_data=False):
    """One episode. Returns a result dict; with keep_data, also the per-frame arrays for training."""
    obs = world.reset(scene)
    agent.reset(world)
    frames, data = [], {k: [] for k in ("third", "wrist", "seg", "actions", "ee_pos", "gripper_closed")}
    success, reason = False, "timeout"
    for _ in range(max_steps * len(scene["pairs"])):
        action, info = agent.act(obs)
        if info.get("failure"):  # a piece of the agent gave up (grounding, planner): a failure, not a crash
            reason = info["failure"]
            break
        if keep_data:
            for key in ("third", "wrist", "ee_pos", "gripper_closed"):
                data[key].append(obs[key])
            data["seg"].append(obs["seg"].astype(np.int16))
            data["actions"].append(np.asarray(action, np.float32))
        if keep_frames:
            frames.append(gif_frame(obs, info, scene["instruction"]))
        obs = world.step(action)
        done, success, why = episode_status(world)
        if done:
            reason = why
            break
    two_step = len(scene["pairs"]) > 1
    result = dict(success=success, reason=reason, steps=world.t,
                  first_half=success or (two_step and placed(world, *scene["pairs"][0])),
                  credit=world.credit if world.credit is not None else float(success))
    if keep_data:
        result["data"] = {k: np.stack(v) for k, v in data.items()} if data["actions"] else None
    result["frames"] = frames
    return result


def gif_frame(obs, info, instruction):
    """Third-person | prompt image (if any) | wrist, with the instruction and phase written below."""
    panels = [obs["third"]] + ([info["prompt_image"]] if info.get("prompt_image") is not None else []) + [obs["wrist"]]
    panels = [cv2.resize(p, (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_NEAREST) for p in panels]
    strip = np.concatenate(panels, axis=1)
    caption = np.full((36, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(caption, instruction, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    phase = info.get("phase", "")
    color = (200, 0, 0) if info.get("event") else (0, 0, 160)  # planner events show in red
    cv2.putText(caption, phase, (4, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
    return np.concatenate([strip, caption], axis=0)


def write_gif(path, frames, fps=CONTROL_HZ):
    from PIL import Image  # pillow writes animated GIFs; OpenCV does not
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(f[::2, ::2]) for f in frames]  # half size keeps the GIF small
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def wilson_interval(successes, n, z=1.96):
    """95% Wilson score interval of a success rate (better than p +- 1.96 sd near 0 and 1)."""
    if n == 0:
        return [0.0, 0.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4)]


def evaluate(cfg, agent, world=None):
    """cfg.episodes seeded episodes of one split -> the result dict printed as the last JSON line."""
    world = world or World(gui=cfg.gui)
    colors = parse_names(cfg.colors, COLORS, "colour") if cfg.colors else None
    shapes = parse_names(cfg.shapes, SHAPES, "shape") if cfg.shapes else None
    successes, first_halves, credit, steps, frames, failures = 0, 0, 0.0, 0, [], {}
    start = time.perf_counter()
    for episode in tqdm(range(cfg.episodes), desc=f"{agent.name} {cfg.split}", file=sys.stderr, disable=None):
        scene = sample_scene(cfg.split, episode_rng(cfg.seed, episode), colors, shapes, cfg.task)
        if isinstance(agent, VPVLAAgent) and agent.user_box is not None:
            scene["user_region"] = table_region(agent.user_box, world.third_view, world.third_proj)
        keep = bool(cfg.gif) and episode < cfg.gif_episodes
        result = run_episode(world, scene, agent, cfg.max_steps, keep_frames=keep)
        successes += result["success"]
        first_halves += result["first_half"]
        credit += result["credit"]
        steps += result["steps"]
        frames += result["frames"]
        if not result["success"]:
            failures[result["reason"]] = failures.get(result["reason"], 0) + 1
    seconds = time.perf_counter() - start
    if cfg.gif and frames:
        write_gif(cfg.gif, frames)
    result = dict(policy=cfg.policy, variant=agent.policy.cfg.variant if isinstance(agent, VPVLAAgent) else None,
                  split=cfg.split, episodes=cfg.episodes, successes=successes,
                  success_rate=round(successes / max(cfg.episodes, 1), 4),
                  ci95=wilson_interval(successes, cfg.episodes), control_steps_per_s=round(steps / seconds, 1),
                  failures=failures)
    if cfg.task == "two_step":
        result["first_half_rate"] = round(first_halves / max(cfg.episodes, 1), 4)
    if cfg.task == "grid":  # the paper's egg-carton score: 1 / 0.5 / 0.25 for target / side / diagonal cell
        result["mean_credit"] = round(credit / max(cfg.episodes, 1), 4)
    if isinstance(agent, VPVLAAgent):
        result.update(planner_calls_per_episode=round(agent.planner_calls / max(cfg.episodes, 1), 2),
                      policy_ms_per_chunk=round(1e3 * float(np.median(agent.chunk_seconds or [0])), 2))
    return result


# --- Recording demonstrations ------------------------------------------------------------------
def save_episode(path, data, scene, registry, meta):
    """One episode -> one compressed .npz: JPEG frames (quality 90), int16 segmentation, arrays, JSON."""
    def jpegs(frames):
        blobs = [np.frombuffer(cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR),
                                            [cv2.IMWRITE_JPEG_QUALITY, 90])[1], np.uint8) for f in frames]
        return np.concatenate(blobs), np.cumsum([0] + [len(b) for b in blobs])
    third, third_offsets = jpegs(data["third"])
    wrist, wrist_offsets = jpegs(data["wrist"])
    info = dict(instruction=scene["instruction"], target_object=scene["target_object"],
                target_location=scene["target_location"], registry=registry, scene=scene, meta=meta)
    tmp = path + ".tmp.npz"  # write then rename: an interrupted recording never leaves half a file
    np.savez_compressed(tmp, third=third, third_offsets=third_offsets, wrist=wrist, wrist_offsets=wrist_offsets,
                        seg=data["seg"], actions=data["actions"], ee_pos=data["ee_pos"],
                        gripper_closed=np.asarray(data["gripper_closed"], np.float32), info=json.dumps(info))
    os.replace(tmp, path)


def load_episode(path):
    """The inverse of save_episode: the episode dict of the contracts (images decoded to RGB)."""
    with np.load(path) as z:
        def frames(key):
            blob, offsets = z[key], z[key + "_offsets"]
            return np.stack([cv2.cvtColor(cv2.imdecode(blob[a:b], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                             for a, b in zip(offsets[:-1], offsets[1:])])
        info = json.loads(str(z["info"]))
        episode = {k: z[k] for k in ("seg", "actions", "ee_pos", "gripper_closed")}
        episode.update(third=frames("third"), wrist=frames("wrist"), instruction=info["instruction"],
                       registry=info["registry"], target_object=info["target_object"],
                       target_location=info["target_location"], meta=info["meta"], scene=info["scene"])
    return episode


def record(cfg):
    """Record successful expert episodes into cfg.out; episodes already on disk are kept (resume)."""
    os.makedirs(cfg.out, exist_ok=True)
    world, agent = World(gui=cfg.gui), ExpertAgent()
    saved = len(glob.glob(os.path.join(cfg.out, "episode_*.npz")))
    attempt = 0
    with tqdm(total=cfg.episodes, initial=min(saved, cfg.episodes), desc="recording", file=sys.stderr,
              disable=None) as bar:
        while saved < cfg.episodes:
            path = os.path.join(cfg.out, f"episode_{attempt:05d}.npz")
            attempt += 1
            if os.path.exists(path):
                continue
            scene = sample_scene(cfg.split, episode_rng(cfg.seed, attempt - 1), task=cfg.task)
            result = run_episode(world, scene, agent, cfg.max_steps, keep_data=True)
            if not result["success"]:
                continue  # train on successes only (the expert fails rarely; README lists how often)
            meta = dict(split=cfg.split, seed=cfg.seed, episode=attempt - 1, steps=result["steps"])
            save_episode(path, result["data"], scene, dict(world.registry), meta)
            saved += 1
            bar.update(1)
    return saved


# --- Command line ------------------------------------------------------------------------------
def parse_config(argv):
    """Flags come from the Config fields (--episodes 5, --gui); a leading `record` picks the command."""
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("command", nargs="?", default="evaluate", choices=["evaluate", "record"])
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        if isinstance(field.default, bool):
            parser.add_argument(flag, action="store_true")
        else:
            parser.add_argument(flag, type=type(field.default), default=field.default)
    args = vars(parser.parse_args(argv))  # argparse exits with code 2 on a bad flag
    command = args.pop("command")
    cfg = Config(**args)
    if cfg.task not in TASKS:
        raise UserError(f"unknown task {cfg.task!r}; known tasks: {', '.join(TASKS)}")
    if cfg.split not in SPLITS:
        raise UserError(f"unknown split {cfg.split!r}; known splits: {', '.join(SPLITS)}")
    return command, cfg


def make_agent(cfg):
    """--policy expert, or a checkpoint (its variant decides which images and prompts it gets)."""
    if cfg.policy == "expert":
        return ExpertAgent()
    try:
        policy, _ = policy_lib.load_checkpoint(cfg.policy)
    except policy_lib.CheckpointError as error:
        raise UserError(str(error)) from None
    vlm = None
    if cfg.vlm == "openai":
        vlm = planner_lib.OpenAIVLM(base_url=cfg.base_url, model=cfg.model)
    elif cfg.vlm != "stub":
        raise UserError(f"--vlm must be stub or openai, got {cfg.vlm!r}")
    box = None
    if cfg.user_box:
        try:
            box = prompts_lib.user_box(*[float(v) for v in cfg.user_box.split(",")])
        except (TypeError, ValueError) as error:
            raise UserError(f"--user-box wants x1,y1,x2,y2 in pixels of the 224x224 image ({error})") from None
    return VPVLAAgent(policy, vlm=vlm, user_box=box, name=cfg.policy)


def main(argv=None):
    try:
        command, cfg = parse_config(sys.argv[1:] if argv is None else argv)
        if command == "record":
            saved = record(cfg)
            print(json.dumps(dict(recorded=saved, out=cfg.out, split=cfg.split)))
            return 0
        result = evaluate(cfg, make_agent(cfg))
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
