"""00_world.py: chapter zero, the testbed. A pybullet Franka Panda, coloured objects, a scripted expert.

VP-VLA's real-robot experiments (Sec. 4.4 of the paper) use a table-mounted Franka arm with two 224x224 RGB
cameras, a fixed third-person view and a wrist view. This file builds that world in pybullet, small enough for
a laptop CPU; every later chapter that needs a robot imports it (02's demo, 04's recording, 05's closed loop).
  * here: what every task shares (robot, cameras, World, Observation), and the recorded episode format.
    It imports no task: World.reset is handed the task's `load`;
  * tasks/: one file per task family (one_step "put the red cube in the blue tray", two_step, grid, pick,
    sort, hook), each with its scenes per split (id, ood_color, ...), instruction, scripted expert and success
    rule. Each imports this file; `python -m tasks` plays their experts and records their demos.

Run it (inside the venv):
    python 00_world.py --out runs                                  # the empty world: runs/world.png
    python -m tasks --task one_step --gif runs/expert.gif          # a task's expert, as a GIF (~10 s)
    python -m tasks record --episodes 200 --out data/demos         # demonstrations (seed 1000)
"""

import dataclasses
import functools
import json
import os
import sys
import zipfile

import cv2
import numpy as np

from support import cli  # the command line every script shares (support/ is not part of the reading)

stderr_fd, devnull_fd = os.dup(2), os.open(os.devnull, os.O_WRONLY)  # pybullet prints a build-time banner on
os.dup2(devnull_fd, 2)  # stderr when it loads: muted, so that a script's one-line error is all a user sees
try:
    import pybullet
    import pybullet_data
finally:  # a failed import must still be seen
    os.dup2(stderr_fd, 2), os.close(stderr_fd), os.close(devnull_fd)

DEMO_SEED = 1000  # recordings use scene seeds from here on; evaluation uses seeds below it (05_rollout)


@dataclasses.dataclass
class Config:
    out: str = "runs"
    """folder of the demo's picture, world.png: both cameras, side by side, after the hand's tour"""
    steps: int = 20
    """control steps of the hand's tour (down toward the table's centre, then right)"""
    gui: bool = False
    """open a pybullet window instead of rendering off-screen"""

    def __post_init__(self):  # each value against what it means (check: a UserError naming the flag)
        check(self, steps=at_least(1))


# The rules every Config checks its values by (support/cli.py); tasks/ raise UserError through here too.
UserError, check, at_least, between, one_of = cli.UserError, cli.check, cli.at_least, cli.between, cli.one_of


# --- The colour table -----------------------------------------------------------------------------
# A user can ask for any of them with --colors. No white or black: 02_prompts.py draws its prompts in them.
COLORS = {
    "red": (220, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 220),
    "yellow": (235, 210, 40),
    "orange": (245, 130, 30),
    "purple": (130, 50, 180),
    "pink": (245, 130, 190),
    "cyan": (40, 200, 220),
    "brown": (130, 80, 40),
    "magenta": (220, 40, 200),
    "lime": (150, 230, 40),
    "navy": (20, 30, 110),
    "teal": (20, 130, 130),
    "olive": (120, 120, 30),
}
SHAPES = ("cube", "cylinder")


# --- Scenes: a task samples one from a seeded generator (tasks/base.py) --------------------------
def episode_rng(seed, episode):  # episode i of seed s: its own generator, so episodes reproduce one by one
    return np.random.default_rng([seed, episode])


# --- Scene geometry and the cameras ------------------------------------------------------------
CUBE_HALF_M = 0.0225  # 4.5 cm cubes: the Panda's fingers open to 8 cm
TRAY_HALF_M = 0.06  # 12 cm trays
TABLE_CENTRE_M, TABLE_HALF_M = (0.35, 0.0), (0.55, 0.6)  # the table top (x, y) and its half extents
CONTROL_HZ, SIM_HZ = 10, 240  # 24 physics steps per control step
MAX_STEP_M = 0.03  # the largest end-effector move per control step (0.3 m/s)
WORKSPACE_LO, WORKSPACE_HI = (
    np.array([0.25, -0.42, 0.015]),
    np.array([0.75, 0.42, 0.35]),
)  # the commanded hand's box
HOME_M = np.array([0.45, 0.0, 0.25])
IMAGE_SIZE, JPEG_QUALITY = (
    224,
    90,
)  # demos store JPEG frames; 02's grounding benchmark measures the same encoding
PANDA_EE_LINK, PANDA_HAND_LINK, PANDA_FINGERS = 11, 8, (9, 10)
GRIPPER_CLOSED_BELOW_M = 0.07  # finger opening under which the gripper reads as "closed"
THIRD_EYE, THIRD_TARGET, THIRD_FOV_DEG = (
    (0.86, 0.0, 0.66),
    (0.49, 0.0, 0.0),
    52.0,
)  # before the table, facing the robot
LIFTED_ABOVE_M = (
    0.07  # an object's centre this high is off the table, in the hand (a resting cube's: 2.25 cm)
)


def low_poly_panda_urdf():
    """The stock panda.urdf with its collision meshes as visuals: ~3.4k instead of ~100k faces, and software
    rendering's cost grows with the face count (docs/world.md: "Fast rendering"; `make bench` times a frame).
    The arm looks blockier; grasping is unchanged because collisions used these meshes anyway."""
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
    """pybullet with one client's id filled in (pybullet_utils' BulletClient prints "argv[0]=" on stdout)."""

    def __init__(self, client):
        self.client = client

    def __getattr__(self, name):
        return functools.partial(getattr(pybullet, name), physicsClientId=self.client)


class World:
    """One pybullet world: the robot and table persist, the task's bodies are rebuilt per episode (reset)."""

    def __init__(self, gui=False):
        self.client = pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT)
        self.pb = BoundClient(self.client)  # every pybullet call below goes to this world
        self.pb.setGravity(0, 0, -9.81)
        self.pb.setTimeStep(1.0 / SIM_HZ)
        table = dict(
            shapeType=pybullet.GEOM_BOX, halfExtents=[*TABLE_HALF_M, 0.02]
        )  # a task adds its own bodies
        self.table = self.pb.createMultiBody(
            0.0,
            self.pb.createCollisionShape(**table),
            self.pb.createVisualShape(**table, rgbaColor=[175 / 255, 160 / 255, 140 / 255, 1]),
            basePosition=[*TABLE_CENTRE_M, -0.02],
        )
        self.third_view = view_matrix(THIRD_EYE, THIRD_TARGET, (0, 0, 1))
        self.third_proj, self.wrist_proj = projection_matrix(THIRD_FOV_DEG), projection_matrix(80.0)
        # The table fills most pixels (~2/3 of a frame's cost) and never moves: rendered once, pasted behind
        # what the cameras see (docs/world.md: "Fast rendering"); the wrist camera, looking down at the table,
        # gets its colour.
        self.third_background, _ = self.render(self.third_view, self.third_proj, segmentation=False)
        self.table_rgb = np.median(self.third_background[IMAGE_SIZE // 2 :], axis=(0, 1)).astype(np.uint8)
        self.pb.changeVisualShape(self.table, -1, rgbaColor=(0, 0, 0, 0))
        self.robot = self.pb.loadURDF(
            low_poly_panda_urdf(),
            [0, 0, 0],
            useFixedBase=True,
            flags=pybullet.URDF_ENABLE_CACHED_GRAPHICS_SHAPES,
        )
        for link in range(-1, 12):  # one dark grey: far from every scene colour and from the white prompts
            self.pb.changeVisualShape(self.robot, link, rgbaColor=(0.35, 0.35, 0.38, 1))
        for finger in PANDA_FINGERS:  # grippy fingertips: the cube must not slip while carried
            self.pb.changeDynamics(self.robot, finger, lateralFriction=1.5)
        self.arm_joints, self.rest_pose, self.bodies = (
            list(range(7)),
            [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
            [],
        )

    def reset(self, scene, load):
        """Build a scene that a task sampled, with that task's load(world, scene) (tasks/__init__.py's `load`
        serves every registered task), and put the arm at home."""
        for body in self.bodies:
            self.pb.removeBody(body)
        self.scene, self.registry = scene, {}
        load(self, scene)  # a registry entry is a body id, or a named region's pixel box
        self.bodies = [body for body in self.registry.values() if isinstance(body, int)]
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
        q = self.pb.calculateInverseKinematics(
            self.robot,
            PANDA_EE_LINK,
            self.ee_target.tolist(),
            down,
            restPoses=self.rest_pose + [0.04, 0.04],
            maxNumIterations=30,
        )
        finger = 0.0 if self.grip_command > 0.5 else 0.04
        self.pb.setJointMotorControlArray(
            self.robot,
            self.arm_joints + list(PANDA_FINGERS),
            pybullet.POSITION_CONTROL,
            targetPositions=[*q[:7], finger, finger],
            forces=[200.0] * 7 + [40.0] * 2,
        )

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
        self.lifted |= {
            o["name"] for o in self.scene["objects"] if self.body_pos(o["name"])[2] > LIFTED_ABOVE_M
        }
        return self.observe()

    def ee_pos(self):
        return np.array(self.pb.getLinkState(self.robot, PANDA_EE_LINK)[4])

    def finger_width_m(self):
        return sum(self.pb.getJointState(self.robot, f)[0] for f in PANDA_FINGERS)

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
        image = self.pb.getCameraImage(
            IMAGE_SIZE,
            IMAGE_SIZE,
            view.T.reshape(-1).tolist(),
            proj.T.reshape(-1).tolist(),
            renderer=pybullet.ER_TINY_RENDERER,
            shadow=0,
            flags=flags,
        )  # w, h, rgba, z, seg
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
        self.latest = Observation(
            self,
            {
                "ee_pos": self.ee_pos().astype(np.float32),
                "finger_width_m": float(width),
                "gripper_closed": float(width < GRIPPER_CLOSED_BELOW_M),
                "instruction": self.scene["instruction"],
            },
        )
        return self.latest

    def views(self):
        third, seg = self.render(self.third_view, self.third_proj, True, background=self.third_background)
        wrist, _ = self.render(self.wrist_view(), self.wrist_proj, False, background=self.table_rgb)
        return {"third": third, "wrist": wrist, "seg": seg}


class Observation(dict):
    """One step's robot state, and its camera views ("third", "wrist", "seg") rendered when first read:
    rendering is most of a step's cost, and a policy acting in chunks of K reads the views once per chunk (8x
    fewer frames)."""

    def __init__(self, world, state):
        super().__init__(state)
        self.world = world

    def __missing__(self, key):
        if key not in ("third", "wrist", "seg"):
            raise KeyError(key)
        if self.world.latest is not self:  # rendering now would show a later step
            raise KeyError(
                f"{key!r}: read a step's views before the next step (they are rendered on first read)"
            )
        self.update(self.world.views())
        return self[key]


# --- Recording demonstrations: the episode format ----------------------------------------------
def jpeg_bytes(rgb):
    """RGB -> JPEG bytes at JPEG_QUALITY; a failed encoding is an error, never an empty frame."""
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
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
        streams[key], streams[key + "_offsets"] = (
            np.concatenate(blobs),
            np.cumsum([0] + [len(b) for b in blobs]),
        )
    info = dict(
        instruction=scene["instruction"],
        target_object=scene["target_object"],
        target_location=scene["target_location"],
        registry=registry,
        scene=scene,
        meta=meta,
    )
    tmp = path + ".tmp.npz"  # write then rename: an interrupted recording never leaves half a file
    np.savez_compressed(
        tmp,
        **streams,
        seg=data["seg"],
        actions=data["actions"],
        ee_pos=data["ee_pos"],
        gripper_closed=np.asarray(data["gripper_closed"], np.float32),
        finger_width_m=np.asarray(data["finger_width_m"], np.float32),
        info=json.dumps(info),
    )
    os.replace(tmp, path)


def load_episode(path):
    """The inverse of save_episode: the episode dict of the contracts (images decoded to RGB). A file that is
    not a whole episode is a UserError naming it; it is left as it is (record() never overwrites a file)."""
    try:
        with np.load(path) as z:
            info = json.loads(str(z["info"]))
            episode = {k: z[k] for k in ("seg", "actions", "ee_pos", "gripper_closed")}
            # a demo file without finger widths: a closed gripper reads as holding something (4.5 cm)
            episode["finger_width_m"] = (
                z["finger_width_m"] if "finger_width_m" in z else 0.045 * episode["gripper_closed"]
            )
            for key in ("third", "wrist"):
                blob, offsets = z[key], z[key + "_offsets"]
                episode[key] = np.stack([decode_jpeg(blob[a:b]) for a, b in zip(offsets[:-1], offsets[1:])])
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, cv2.error) as error:
        reason = " ".join(f"{type(error).__name__}: {error}".split())[:160]  # numpy's messages span lines
        raise UserError(
            f"{path} is not a readable episode ({reason}); delete it to have it recorded again"
        ) from None
    episode.update(
        (k, info[k]) for k in ("instruction", "registry", "target_object", "target_location", "meta", "scene")
    )
    return episode


# --- Demo: the empty world; GIFs (of a task's expert: python -m tasks; of a rollout: 05) ---------
def write_gif(path, frames, fps=CONTROL_HZ):
    """Frames (H, W, 3) uint8 -> an animated GIF at the cameras' resolution."""
    from PIL import Image  # pillow writes animated GIFs; OpenCV does not

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True
    )


def empty_scene(world, scene):  # the demo's `load`: a scene with no bodies (chapter zero knows no task)
    pass


def main(cfg):
    """The empty world: the hand tours from home toward the table, both cameras watch; one PNG."""
    world = World(gui=cfg.gui)
    scene = dict(
        task="none",
        split="none",
        objects=[],
        containers=[],
        pairs=[],
        target_object=None,
        target_location=None,
        instruction="",
    )
    obs = world.reset(scene, empty_scene)
    for t in range(cfg.steps):
        obs = world.step([0.0, MAX_STEP_M * (t >= cfg.steps // 2), -MAX_STEP_M * (t < cfg.steps // 2), 0.0])
    from PIL import Image  # pillow writes the PNG (RGB in, as the cameras give it)

    os.makedirs(cfg.out, exist_ok=True)
    png = os.path.join(cfg.out, "world.png")
    Image.fromarray(np.concatenate([obs["third"], obs["wrist"]], axis=1)).save(png)  # (224, 448, 3)
    print(json.dumps(dict(png=png, steps=cfg.steps, ee_pos=[round(float(v), 3) for v in obs["ee_pos"]])))
    return 0


def parse_config(argv):
    return cli.parse(argv, Config)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
