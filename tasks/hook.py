"""tasks/hook.py: "pick up the hook, then put the yellow basket in the red bin": tool use, events by rising.

The paper's tool-use appendix grasps a spoon, scoops beans from one bowl and pours them into another: the
gripper closes once and stays closed, so its event (Eq. 2) fires once, and the paper marks subtask boundaries
by the hand rising (01_planner's z_rise). Here the closed hand carries a hook, lifts a basket of beans by its
arch, lowers it into one of two bins and draws the hook out. 01_planner's rule-based split gives three
subtasks, each ended by a rise:

    hand z:   ^ lift          ^ hook lift                 ^ retreat        (the expert's RISES)
    subtask:  pick up the hook | pick up the yellow basket | place the yellow basket in the red bin
    gripper:  closes once, on the hook, before the first rise, and never opens again

Why not the spoon: pybullet holds a tool in a parallel gripper by a few contact points, so a spoon swept
through beans 12 cm ahead of the fingers turned in the hand (0.2-0.4 rad) or slid out, and one layer of
spheres (a deeper pile costs 0.6-1.1 ms per physics step: too slow) was pushed ahead of the spoon, not onto it
(0-5 of 9 arrived).
A hook under an arch carries its load by gravity alone, and the beans still spill if the basket tips.
"""

import importlib

import numpy as np
import pybullet

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")  # the shared success helpers
tabletop = importlib.import_module("tasks.tabletop")  # the training colours
COLORS, TRAIN_COLORS = world_lib.COLORS, tabletop.TRAIN_COLORS

# --- Splits. id: the baskets stand 5.5-8.5 cm either side of the centre line; ood_position: 11.5-13.5 cm,
# where no demo put one; ood_color: the named basket and the destination bin take colours no demo showed
# (purple, green).
SPLITS = {"id": dict(named_colors=TRAIN_COLORS, basket_y_m=(0.055, 0.085))}
SPLITS["ood_color"] = {**SPLITS["id"], "named_colors": ("purple", "green")}
SPLITS["ood_position"] = {**SPLITS["id"], "basket_y_m": (0.115, 0.135)}
TASK = base.TaskSpec(
    name="hook",
    gym_id="vp_vla/Hook-v0",
    splits=SPLITS,
    templates=(
        "pick up the hook, then put the {obj} in the {loc}",
        "grab the hook, then move the {obj} to the {loc}",
        "pick up the hook, then place the {obj} in the {loc}",
    ),
    demo_seed=world_lib.DEMO_SEED + 4,
    planner_event="z_rise",
)  # the hand shuts once

# --- Geometry (metres). The hook's frame is its grip point on the handle, where its mass sits. -------------
HANDLE_M, HANDLE_HALF_M = (
    0.10,
    (0.011, 0.02),
)  # grip -> stem; half width (y) and half height (z) of the handle
STEM_M, TINE_M, TIP_M = 0.05, 0.06, 0.008  # the stem drops 5 cm to a 6 cm tine that ends in an 8 mm upturn
BAR_FROM_TIP_M, TINE_HALF_W_M = (
    0.018,
    0.01,
)  # the bar rests 18 mm from the tip, on a 2 cm wide tine (no rocking)
GRIP_DZ_M = -0.003  # the hand closes 3 mm under the grip point: the pads' flat part on the handle
BASKET_HALF_M, BASKET_WALL_M, ARCH_M, BAR_HALF_M, BIN_HALF_M, BIN_WALL_M = 0.03, 0.02, 0.06, 0.004, 0.07, 0.03
BEAN_RADIUS_M = 0.008  # four beans per basket, 8 spheres in all: the scene costs ~0.2 ms per physics step
DELIVERED_FRACTION = (
    0.75  # success: 3 of the 4 beans in the bin (the expert delivers all 4; a tipped basket spills 2+)
)
RAISED_Z_M = (
    0.19  # the task ends with the hook carried back up (its grip this high), as the other experts retreat
)
RISES = ("lift", "hook lift", "retreat")  # the expert phases whose rise ends a subtask (the z_rise events)
# Where the bins' centres stand: x metres from the robot, |y| either side of the centre line. Three limits
# leave this small box. The third-person camera (00_world.THIRD_EYE) sees less table sideways the nearer the
# table is to it: at x 0.49, |y| 0.26 the bin's outer corner projects 3 px inside the image's edge
# (tests/test_hook.py projects every corner). The hand withdraws 20 cm behind the bin's centre (the notch
# 5.5 cm, the grip 14.6 cm behind the notch), and 00_world's WORKSPACE_LO stops the commanded hand at x 0.25:
# hence x from 0.46. The bin's inner wall stays 1.5 cm clear of an ood_position basket (|y| up to
# 0.135 + 0.03). The basket's carry to its bin averages 27 cm; the expert's episodes take ~82 control steps.
BIN_X_M, BIN_Y_M = (0.46, 0.49), (0.25, 0.26)


def sample(split, rng, colors=None, shapes=None):
    """Two baskets (the named one first), two bins (the destination first), the hook in front of them."""
    if shapes:
        raise world_lib.UserError("--shapes: the hook task has no shapes to choose")
    spec = TASK.splits[split]
    named = (
        list(colors[:2]) if colors else [str(c) for c in rng.choice(spec["named_colors"], 2, replace=False)]
    )
    rest = [str(c) for c in rng.choice([c for c in TRAIN_COLORS if c not in named], 2, replace=False)]
    side = rng.choice([-1.0, 1.0])  # which side the named basket stands on
    baskets = [
        dict(
            name=f"{c} basket",
            color=c,
            shape="basket",
            cell=None,
            yaw=0.0,
            xy=(float(rng.uniform(0.53, 0.59)), float(s * rng.uniform(*spec["basket_y_m"]))),
        )
        for c, s in zip((named[0], rest[0]), (side, -side))
    ]
    bin_side = rng.choice([-1.0, 1.0])  # which side the destination bin stands on
    bins = [
        dict(name=f"{c} bin", color=c, xy=(float(rng.uniform(*BIN_X_M)), float(s * rng.uniform(*BIN_Y_M))))
        for c, s in zip((named[1], rest[1]), (bin_side, -bin_side))
    ]
    hook = dict(
        name="hook",
        color="olive",
        shape="hook",
        cell=None,
        yaw=0.0,
        xy=(float(rng.uniform(0.29, 0.31)), float(rng.uniform(-0.12, 0.12))),
    )
    pairs = [["hook", None], [baskets[0]["name"], bins[0]["name"]]]
    template = TASK.templates[int(rng.integers(len(TASK.templates)))]
    instruction = template.format(obj=pairs[1][0], loc=pairs[1][1])
    return dict(
        split=split,
        task="hook",
        objects=[hook, *baskets],
        containers=bins,
        pairs=pairs,
        target_object="hook",
        target_location=None,
        instruction=instruction,
        place_cell=None,
    )


# --- Building the scene: every body is a few boxes, one rigid body each ---------------------------
def boxes(world, parts, rgb, mass, pos):
    """One rigid body of boxes, parts = [(centre, half extents)]: one id in the segmentation buffer."""
    kinds, halves, centres = [pybullet.GEOM_BOX] * len(parts), [h for _, h in parts], [c for c, _ in parts]
    col = world.pb.createCollisionShapeArray(kinds, halfExtents=halves, collisionFramePositions=centres)
    vis = world.pb.createVisualShapeArray(
        kinds,
        halfExtents=halves,
        visualFramePositions=centres,
        rgbaColors=[[c / 255 for c in rgb] + [1]] * len(parts),
    )
    return world.pb.createMultiBody(mass, col, vis, basePosition=pos)


def open_box(half, wall, arch=0.0, t=0.004):
    """A floor and four walls standing on it (only the floor touches the table: fewer contacts to solve), and
    for a basket two posts on its side walls holding a bar along y at height `arch`."""
    z, h = (wall + t) / 2, (wall - t) / 2
    parts = [
        ([0, 0, t / 2], [half, half, t / 2]),
        ([-half + t / 2, 0, z], [t / 2, half, h]),
        ([half - t / 2, 0, z], [t / 2, half, h]),
        ([0, -half + t / 2, z], [half - t, t / 2, h]),
        ([0, half - t / 2, z], [half - t, t / 2, h]),
    ]
    if arch:
        post = [BAR_HALF_M, t / 2, (arch - wall) / 2]
        parts += [
            ([0, -half + t / 2, (arch + wall) / 2], post),
            ([0, half - t / 2, (arch + wall) / 2], post),
            ([0, 0, arch - BAR_HALF_M], [BAR_HALF_M, half, BAR_HALF_M]),
        ]
    return parts


def hook_parts():
    """Handle (grip at the origin), stem, tine along +x with a notch at its tip,
    a wide foot so it lies level."""
    (hw, hh), tip = HANDLE_HALF_M, -STEM_M + TIP_M / 2
    return [
        ([(HANDLE_M - 0.015) / 2, 0, 0], [(HANDLE_M + 0.015) / 2, hw, hh]),
        ([HANDLE_M - 0.004, 0, -STEM_M / 2], [0.004, 0.005, STEM_M / 2]),
        ([HANDLE_M + TINE_M / 2, 0, -STEM_M + 0.003], [TINE_M / 2, TINE_HALF_W_M, 0.003]),
        ([HANDLE_M + TINE_M - 0.003, 0, tip], [0.003, TINE_HALF_W_M, TIP_M / 2 + 0.003]),
        ([HANDLE_M + TINE_M - 0.03, 0, tip], [0.003, TINE_HALF_W_M, TIP_M / 2 + 0.003]),  # the notch's back
        ([-0.01, 0, -(STEM_M + hh) / 2], [0.005, 0.02, (STEM_M - hh) / 2]),
    ]


def load(world, scene):
    """Bins (static), baskets (20 g) with four beans each (1 g), the hook (50 g),
    each named in the registry."""
    (hook, *baskets), bin_parts = scene["objects"], open_box(BIN_HALF_M, BIN_WALL_M)
    for box in scene["containers"]:
        world.registry[box["name"]] = boxes(world, bin_parts, COLORS[box["color"]], 0, [*box["xy"], 0.0])
    col = world.pb.createCollisionShape(pybullet.GEOM_SPHERE, radius=BEAN_RADIUS_M)
    vis = world.pb.createVisualShape(
        pybullet.GEOM_SPHERE, radius=BEAN_RADIUS_M, rgbaColor=[0.45, 0.25, 0.1, 1]
    )
    for basket in baskets:
        (x, y), parts = basket["xy"], open_box(BASKET_HALF_M, BASKET_WALL_M, ARCH_M)
        world.registry[basket["name"]] = body = boxes(
            world, parts, COLORS[basket["color"]], 0.02, [x, y, 0.0005]
        )
        world.pb.changeDynamics(body, -1, lateralFriction=0.8)
        for i, (dx, dy) in enumerate([(-0.012, -0.012), (-0.012, 0.012), (0.012, -0.012), (0.012, 0.012)]):
            bean = world.pb.createMultiBody(
                0.001, col, vis, basePosition=[x + dx, y + dy, 0.006 + BEAN_RADIUS_M]
            )
            world.pb.changeDynamics(bean, -1, lateralFriction=0.5, rollingFriction=0.005)
            world.registry[f"{basket['name']} bean {i + 1}"] = bean  # named, so World.reset removes it
    world.registry["hook"] = body = boxes(
        world, hook_parts(), COLORS["olive"], 0.05, [*hook["xy"], STEM_M + 0.0005]
    )
    world.pb.changeDynamics(
        body, -1, lateralFriction=1.0, spinningFriction=0.3
    )  # resists turning in the fingers


# --- The scripted expert -----------------------------------------------------------------------
class Expert(base.WaypointExpert):
    """Waypoints (name, xyz, gripper, settle steps, speed m/step), one plan from the first step's positions:
    grasp the hook, lower the tine beside the basket, slide it under the arch's bar, lift, carry, set the
    basket down in the bin, draw the tine out, rise. Up to the lift the xyz is the hand's, then the notch's
    (the fingers hold the handle up to 1 cm off centre). miss=True: the first grasp closes on air first."""

    CARRY_Z_M, HOOK_Z_M, SET_Z_M = (
        0.17,
        0.033,
        0.032,
    )  # notch heights: carrying, 1 cm under the bar, basket set down
    SLOW_M = 0.015  # m per step while the tine is in contact

    def __init__(self, world, miss=False):
        super().__init__(world, miss)
        self.waypoints = self.frozen = self.plan()  # planned once: the basket moves only on the hook

    def plans(self):
        return 1  # the hook's pair and the basket's, in one grasp of the tool

    def notch(self):
        """Where the arch's bar sits on the tine (its underside), in the world."""
        pos, orn = self.world.pb.getBasePositionAndOrientation(self.world.registry["hook"])
        rotation = np.array(self.world.pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return np.asarray(pos) + rotation @ [HANDLE_M + TINE_M - BAR_FROM_TIP_M, 0.0, -STEM_M]

    def plan(self):
        (hx, hy, _), (bx, by, _), (dx, dy, _) = map(
            self.world.body_pos, ["hook", *self.world.scene["pairs"][1]]
        )
        fast, slow, up, low, z = (
            world_lib.MAX_STEP_M,
            self.SLOW_M,
            self.CARRY_Z_M,
            self.SET_Z_M,
            STEM_M + GRIP_DZ_M,
        )
        steps = [
            ("reach", [hx, hy, 0.14], 0.0, 0, fast),
            ("descend", [hx, hy, z], 0.0, 0, fast),
            ("grasp", [hx, hy, z], 1.0, self.SETTLE_STEPS, fast),
            ("lift", [hx, hy, up + STEM_M], 1.0, 0, fast),
        ]
        if self.miss:  # behind the handle's end, on air
            miss = [(f"miss {n}", [x - 0.04, y, z], g, s, v) for n, (x, y, z), g, s, v in steps]
            steps = (
                miss + [("miss reopen", [hx - 0.04, hy, up + STEM_M], 0.0, self.SETTLE_STEPS, fast)] + steps
            )
        self.held_from = len(steps)  # the waypoints from here on place the notch
        return steps + [
            ("approach", [bx - 0.05, by, up], 1.0, 0, fast),
            ("lower", [bx - 0.05, by, self.HOOK_Z_M], 1.0, 0, fast),
            ("insert", [bx, by, self.HOOK_Z_M], 1.0, 0, slow),
            ("hook lift", [bx, by, up], 1.0, 2, 0.02),
            ("carry", [dx, dy, up], 1.0, 0, 0.02),
            ("above bin", [dx, dy, low + 0.06], 1.0, 5, fast),
            ("lower in", [dx, dy, low], 1.0, 2, slow),
            ("withdraw", [dx - 0.055, dy, low], 1.0, 0, slow),
            ("retreat", [dx - 0.055, dy, up], 1.0, 0, fast),
        ]

    def hand_goal(self, goal):
        if self.phase < self.held_from:
            return goal
        return np.asarray(goal) - (self.notch() - self.world.ee_pos())  # the notch's goal -> the hand's


# --- Success and failure -----------------------------------------------------------------------
def inside(world, xyz, box_name, half, below_m):
    """Which points lie within the box's footprint (shrunk by 1 cm) and under height below_m."""
    xyz, centre = np.asarray(xyz), world.body_pos(box_name)[:2]
    return np.all(np.abs(xyz[..., :2] - centre) < half - 0.01, axis=-1) & (xyz[..., 2] < below_m)


def evaluate(world):
    """Success: the basket rests in the named bin, DELIVERED_FRACTION of its beans in that bin, and the hook
    is carried back up (RAISED_Z_M). Failures: tool_dropped (the hook left the hand after the lift), spilled
    (too many beans outside the basket and the bin for success), wrong_container (the basket released in the
    other bin).
    Facts: beans_delivered (in the named bin), beans_lost (on the table), basket_in_bin, hook_raised."""
    (_, _), (basket, bin_name) = world.scene["pairs"]
    other_bin = next(c["name"] for c in world.scene["containers"] if c["name"] != bin_name)
    if "hook" in world.lifted and not common.touching(world, "hook"):
        return base.facts(done=True, reason="tool_dropped")
    beans = np.array([world.body_pos(n) for n in world.registry if n.startswith(basket + " bean")])
    in_basket = inside(
        world, beans, basket, BASKET_HALF_M + 0.01, world.body_pos(basket)[2] + BASKET_WALL_M + 0.01
    )
    delivered = inside(world, beans, bin_name, BIN_HALF_M, BIN_WALL_M)
    lost = int(np.sum(~in_basket & ~delivered & (beans[:, 2] < common.RESTING_BELOW_M)))
    beans_facts = dict(beans_delivered=int(np.sum(delivered)), beans_lost=lost)
    if lost > len(beans) * (1 - DELIVERED_FRACTION):
        return base.facts(done=True, reason="spilled", **beans_facts)
    pos, held = (
        world.body_pos(basket),
        bool(world.pb.getContactPoints(world.registry["hook"], world.registry[basket])),
    )
    if held or pos[2] > 0.02:  # still on the hook, or on a wall
        return base.facts(**beans_facts)
    if inside(world, pos, other_bin, BIN_HALF_M, 0.02):
        return base.facts(done=True, reason="wrong_container", **beans_facts)
    raised = bool(world.body_pos("hook")[2] >= RAISED_Z_M)
    there = bool(inside(world, pos, bin_name, BIN_HALF_M, 0.02))
    success = raised and there and np.mean(delivered) >= DELIVERED_FRACTION
    return base.facts(success=success, basket_in_bin=there, hook_raised=raised, **beans_facts)
