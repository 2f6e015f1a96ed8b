"""tasks/pnp.py: "pick up the red mug from the plate and place it in the teal bowl": cluttered pick-and-place.

The paper's Table 3 runs on RoboCasa's GR1 tabletop suite: "PnP Novel From {Cuttingboard, Placemat, Tray,
Plate} To {Bowl, Basket, Pan, ...}", with novel objects, distracting objects and containers, and random
positions. This file is that suite in small. An object stands on a source (a plate, a tray, a placemat or a
cutting board) among 5-8 objects, and goes into a destination container (a bowl, a basket, a pan or a tray) in
a row of containers. The scene is built so that only the right target can be followed:
  * look-alike objects: distractors share the target's colour ("red can") or its shape ("blue mug"), so the
    instruction needs both words, and so does the policy;
  * look-alike containers: beside the goal stand one of its kind in another colour and one of its colour of
    another kind, a few centimetres apart (clutter.DIFFICULTY's container_gap_m);
  * other sources with objects of their own.
The grasp stays easy on purpose: every object's collision shape is its bounding box (tasks/kitchen.py, built
with tasks/sort.py's builder), at most 7 cm across the fingers, standing where the open fingers touch nothing
else: the expert's grasp survives a 2 cm error in any direction (94-100%, results/pnp/GRASP_TOLERANCE.md).
What is hard is choosing the object and the container, which is what the paper's prompts are for.

    layout (camera's view: the robot at the top, the camera below the table's far edge)

        row x 0.33:   [ . ] [plate: mug] [ . ] [ placemat: can  ball ]       objects on a lattice of slots,
        row x 0.45:   [ . ] [ bottle ] [ . ] [ . ] [ tray: carton ]         sources under some of them
        row x 0.64:        ( teal pan ) ( teal bowl ) ( navy bowl )          the goal row, 3 cm apart

Task variants (RoboCasa's task names) and splits:
    plate_to_bowl, placemat_to_basket, cutting_board_to_pan, tray_to_bowl, plate_to_basket,
    cutting_board_to_tray
    id:           the training distribution: every variant, training shapes, the lattice of id slots
    <variant>:    id restricted to one variant (an evaluation cell per variant)
    ood_object:   the target is a shape no demo showed (a shoe, a duck, a dumbbell, a light bulb)
    ood_position: the objects and sources stand on a lattice shifted by half a slot, where no demo put one

Difficulty is data: tasks/clutter.py's DIFFICULTY holds the knobs (distractor count, look-alike share, goal
distractors, container gap, other sources, object size); every split reads them, and tools/pnp_calibration.py
sets them through the environment variable PNP_DIFFICULTY for the chapters it runs as subprocesses. The expert
scores 720 of 720 episodes (40 per variant x split) and 180 of 180 with a missed first grasp and a retry
(results/pnp/EXPERT.md); docs/world.md gives the closed loop's speed and one checkpoint's evaluation cost.
"""

import importlib

import numpy as np

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")  # the shared failures and checks
tabletop = importlib.import_module("tasks.tabletop")  # the pick-and-place expert this one extends
kitchen = importlib.import_module("tasks.kitchen")  # the objects, sources and destinations, and their bodies
clutter = importlib.import_module("tasks.clutter")  # the difficulty knobs, the look-alike draws
INNER_HALF_M, WALL_T_M = kitchen.INNER_HALF_M, kitchen.WALL_T_M


# --- The declaration: variants, splits, instructions ------------------------------------------------------
VARIANTS = {  # RoboCasa's names: "PnP from plate to bowl", ...  -> (source kind, destination kind)
    "plate_to_bowl": ("plate", "bowl"),
    "placemat_to_basket": ("placemat", "basket"),
    "cutting_board_to_pan": ("cutting_board", "pan"),
    "tray_to_bowl": ("tray", "bowl"),
    "plate_to_basket": ("plate", "basket"),
    "cutting_board_to_tray": ("cutting_board", "tray"),
}
# The slots: a lattice of 12 cm pitch (the open fingers reach 5 cm to each side of an object; no neighbour is
# nearer than 8 cm). ood_position's lattice sits half a pitch away from id's in x and y: no demo put anything
# there.
ID_ROWS_M, ID_COLS_M = (0.33, 0.45), (-0.24, -0.12, 0.0, 0.12, 0.24)
OOD_ROWS_M, OOD_COLS_M = (0.39, 0.51), (-0.18, -0.06, 0.06, 0.18)
GOAL_ROW_X_M = 0.64  # the destinations' row, beyond the objects
SPLITS = {
    "id": dict(
        variants=tuple(VARIANTS),
        shapes=kitchen.TRAIN_SHAPES,
        target_shapes=kitchen.TRAIN_SHAPES,
        rows=ID_ROWS_M,
        cols=ID_COLS_M,
    )
}
SPLITS.update({name: {**SPLITS["id"], "variants": (name,)} for name in VARIANTS})
SPLITS["ood_object"] = {
    **SPLITS["id"],
    "target_shapes": kitchen.NOVEL_SHAPES,
    "shapes": kitchen.TRAIN_SHAPES + kitchen.NOVEL_SHAPES,
}
SPLITS["ood_position"] = {**SPLITS["id"], "rows": OOD_ROWS_M, "cols": OOD_COLS_M}
EVAL_SPLITS = (*VARIANTS, "ood_object", "ood_position")  # the cells proposed for make paper (docs/world.md)
TASK = base.TaskSpec(
    name="pnp",
    gym_id="vp_vla/PnP-v0",
    splits=SPLITS,
    templates=(
        "pick up the {obj} from the {src} and place it in the {loc}",
        "take the {obj} from the {src} and put it in the {loc}",
        "move the {obj} from the {src} to the {loc}",
    ),
    demo_seed=world_lib.DEMO_SEED + 6,  # one_step 1000, ..., hook 1004, sort 1005
    no_color_grounder="pnp's distractors share the target's colour (a red mug, a red can)",
)


# --- The scene: sources and objects on the lattice, the goal row (tasks/clutter.py's draws) -------
def sample(split, rng, colors=None, shapes=None):
    """One scene of the split: a variant, its sources, the objects on the slots, the goal row."""
    if colors or shapes:
        raise world_lib.UserError(
            "--colors and --shapes choose the cubes of the tabletop tasks; the pnp "
            "task's objects are drawn by its split and tasks/clutter.py's DIFFICULTY"
        )
    knobs = clutter.difficulty()
    return sample_variant(str(rng.choice(SPLITS[split]["variants"])), split, rng, knobs)


def sample_variant(variant, split, rng, knobs=None):
    """One scene of `variant` under the split's pools (the tests call this for every variant x split)."""
    spec, knobs = SPLITS[split], knobs or clutter.difficulty()
    rows, cols = spec["rows"], spec["cols"]
    source_kind, goal_kind = VARIANTS[variant]
    others = [str(k) for k in rng.permutation([k for k in kitchen.SOURCES if k != source_kind])]
    sources = clutter.place_sources(rng, [source_kind] + others[: knobs["other_sources"]], rows, cols)
    low, high = knobs["objects"]
    count = min(int(rng.integers(low, high + 1)), len(rows) * len(cols))
    drawn = clutter.draw_objects(rng, count, spec["shapes"], spec["target_shapes"], knobs["lookalike_share"])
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
                yaw=float(rng.uniform(-kitchen.YAW_RAD, kitchen.YAW_RAD)),
            )
        )
    containers = [
        dict(
            name=kitchen.spoken(kind),
            kind=kind,
            role="source",
            color=None,  # amid its slots
            xy=tuple(map(float, np.mean([(rows[r], cols[c]) for r, c in taken], axis=0))),
        )
        for kind, taken in sources.items()
    ]
    row = clutter.draw_goal_row(rng, goal_kind, knobs["goal_distractors"])
    pitch = 2 * (INNER_HALF_M + WALL_T_M) + knobs["container_gap_m"]
    # up to 3 cm sideways, never out of view
    shift = min(0.03, clutter.GOAL_ROW_HALF_MAX_M - clutter.goal_row_half_m(knobs))
    centre_y = float(rng.uniform(-shift, shift))
    order = rng.permutation(len(row))  # where the goal stands in the row
    for i, ((color, kind), k) in enumerate(zip(row, order)):
        containers.append(
            dict(
                name=f"{color} {kind}",
                kind=kind,
                role="goal" if i == 0 else "distractor",
                color=color,
                xy=(
                    GOAL_ROW_X_M + float(rng.uniform(-0.01, 0.01)),
                    centre_y + (k - (len(row) - 1) / 2) * pitch,
                ),
            )
        )
    target, goal = objects[0]["name"], f"{row[0][0]} {row[0][1]}"
    template = TASK.templates[int(rng.integers(len(TASK.templates)))]
    return dict(
        split=split,
        task="pnp",
        variant=variant,
        objects=[objects[i] for i in rng.permutation(count)],
        containers=containers,
        pairs=[[target, goal]],
        target_object=target,
        target_location=goal,
        source=kitchen.spoken(source_kind),
        place_cell=None,
        knobs=clutter.recorded(knobs),
        instruction=template.format(obj=target, src=kitchen.spoken(source_kind), loc=goal),
    )


def load(world, scene):
    """kitchen.load's bodies (the containers, static, then the objects, 50 g, on them or on the table), and
    this episode's closes of the gripper cleared: evaluate notes them on the world, which World.reset loads
    anew."""
    kitchen.load(world, scene)
    world.pnp_closes = []  # one dict per close: where the hand was (note_closes)


# --- The scripted expert: the tabletop's pick and place, grasping at the object's centre ----------------
class Expert(tabletop.PickAndPlaceExpert):
    """Reach, descend to the object's centre height, close, lift, carry over the goal's centre, lower until
    the object clears the walls, open, retreat. miss=True: the first grasp closes on air MISS_OFFSET_M in
    front of or behind the object (whichever side is farther from every other body), lifts, opens and tries
    again. offset_m=(dx, dy, dz): the grasp's descent and close that far off the object's centre, as a
    policy's position error would put them (tools/pnp_calibration.py's grasp-tolerance measures what error a
    grasp survives)."""

    MISS_OFFSET_M = 0.07

    def __init__(self, world, miss=False, offset_m=(0.0, 0.0, 0.0)):
        super().__init__(world, miss=miss)
        self.offset_m = offset_m

    def grasp(self, obj_name):
        (x, y, z), settle = self.world.body_pos(obj_name), self.SETTLE_STEPS
        grasp_z = max(z, 0.02)  # the fingertips' centre at the object's: never on the table
        dx, dy, dz = self.offset_m  # exact: adding 0.0 leaves every waypoint as it was
        x, y, grasp_z = x + dx, y + dy, grasp_z + dz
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

    def release_z(self, obj_name, place_name):
        """High enough that the held object's bottom clears the container's walls by 2 cm."""
        kind = next(c["kind"] for c in self.world.scene["containers"] if c["name"] == place_name)
        (_, _, z1), (_, _, z2) = self.world.pb.getAABB(self.world.registry[obj_name])
        return max(self.RELEASE_Z_M, kitchen.DESTINATIONS[kind]["wall_m"] + (z2 - z1) / 2 + 0.02)


# --- Success and failure ----------------------------------------------------------------------------
RESTING_BELOW_M = 0.065  # an object's centre this low rests on the table, a source or a container's floor
INSIDE_MARGIN_M = 0.012  # the centre this far inside a container's walls counts as in it


def resting_in(world, obj_name):
    """The destination whose inside holds the object's centre, resting (low), or None."""
    obj = world.body_pos(obj_name)
    if obj[2] >= RESTING_BELOW_M:
        return None
    return next(
        (
            box["name"]
            for box in world.scene["containers"]
            if box["role"] != "source"
            and np.all(np.abs(obj[:2] - world.body_pos(box["name"])[:2]) < INNER_HALF_M - INSIDE_MARGIN_M)
        ),
        None,
    )


# The expert still grasps (every episode) when it closes 2 cm off the target's centre along x or along y
# (results/pnp/GRASP_TOLERANCE.md). A hand that closed farther from it and never lifted it aimed elsewhere: a
# failure to find or follow the target, not of the grasp's physics.
GRASP_TOLERANCE_M = 0.02


def note_closes(world):
    """Each close of the gripper since the last call (00_world counts them in world.closings): the hand's
    horizontal position then, its distance to the target's centre and to the nearest other object's."""
    target = world.scene["target_object"]
    while len(world.pnp_closes) < world.closings:
        hand = world.ee_pos()[:2]
        away = lambda name, hand=hand: float(np.linalg.norm(hand - world.body_pos(name)[:2]))
        nearest = min(away(o["name"]) for o in world.scene["objects"] if o["name"] != target)
        world.pnp_closes.append(
            dict(xy=[float(v) for v in hand], to_target_m=away(target), to_nearest_other_m=nearest)
        )


def missed_reason(world):
    """common.timeout_reason's name for a close that never lifted the target: missed_grasp if some close came
    within GRASP_TOLERANCE_M of its centre (the grasp's physics failed), else missed_target."""
    note_closes(world)
    near = min((c["to_target_m"] for c in world.pnp_closes), default=0.0)
    return "missed_grasp" if near <= GRASP_TOLERANCE_M else "missed_target"


def evaluate(world):
    """Once the target has been lifted and let go (the gripper open, no finger on it), resting: in the goal,
    success; in another destination, wrong_container; anywhere else (the table, a source), misplaced. Lifting
    another object is wrong_object (tasks/common.py's shared failures, asked first); at a timeout,
    common.timeout_reason tells dropped (lifted, not held) from a close that never lifted it: missed_grasp
    (on the target) or missed_target (elsewhere; missed_reason). Facts: target_lifted, target_released,
    target_in (the destination it rests in, or None); where the hand first closed (close_xy,
    close_to_target_m, close_to_nearest_other_m) and its nearest close to the target
    (nearest_close_to_target_m), each None before a close."""
    target, goal = world.scene["target_object"], world.scene["target_location"]
    let_go = world.finger_width_m() > world_lib.GRIPPER_CLOSED_BELOW_M and not common.touching(world, target)
    lifted, rests_in = target in world.lifted, resting_in(world, target)
    note_closes(world)
    none = dict(xy=None, to_target_m=None, to_nearest_other_m=None)
    first = world.pnp_closes[0] if world.pnp_closes else none
    facts = dict(
        target_lifted=lifted,
        target_released=let_go,
        target_in=rests_in,
        close_xy=first["xy"],
        close_to_target_m=first["to_target_m"],
        close_to_nearest_other_m=first["to_nearest_other_m"],
        nearest_close_to_target_m=min((c["to_target_m"] for c in world.pnp_closes), default=None),
    )
    if not (lifted and let_go and world.body_pos(target)[2] < RESTING_BELOW_M):
        return base.facts(**facts)
    reason = "success" if rests_in == goal else "wrong_container" if rests_in else "misplaced"
    return base.facts(success=reason == "success", done=True, reason=reason, **facts)
