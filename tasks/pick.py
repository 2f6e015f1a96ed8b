"""tasks/pick.py: "pick up the red cube": the paper's coloured-egg protocol, in small.

Four training colours (blue, pink, red, yellow; purple and green held out) on four of the 16 cells
(the other 12 held out). No trays: the task ends with the object held up.
"""

import importlib

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")  # the shared failures and success checks
tabletop = importlib.import_module("tasks.tabletop")

# The egg protocol's pools: 4 training colours (purple and green held out) and 4 of the 16 cells in
# training, 12 held out. These 4 share no edge or corner. Split ood_cell holds out grid targets only:
# for pick it is `id`.
PICK_COLORS, PICK_CELLS = ("blue", "pink", "red", "yellow"), ((0, 1), (1, 3), (2, 0), (3, 2))
PICK_OOD_CELLS = tuple((r, c) for r in range(4) for c in range(4) if (r, c) not in PICK_CELLS)
SPLITS = {"id": dict(target_colors=PICK_COLORS, cells=PICK_CELLS)}
SPLITS["ood_color"] = {**SPLITS["id"], "target_colors": ("purple", "green")}
SPLITS["ood_position"] = {**SPLITS["id"], "cells": PICK_OOD_CELLS}
SPLITS["ood_cell"] = SPLITS["id"]

TASK = base.TaskSpec(
    name="pick",
    gym_id="vp_vla/Pick-v0",
    splits=SPLITS,
    templates=("pick up the {obj}", "lift the {obj}", "grab the {obj}"),
    demo_seed=world_lib.DEMO_SEED + 3,
)
HELD_ABOVE_M = (
    0.10  # the success height of the object's centre: clearly lifted (a resting cube's is at 2.25 cm)
)


def sample(split, rng, colors=None, shapes=None):
    """The tabletop's layout without trays (the coin for the first tray is tossed and unused), on the egg
    protocol's colours and cells; the only pair is (target, None): nowhere to put it."""
    spec = TASK.splits[split]
    layout = tabletop.sample_layout(
        rng,
        spec["target_colors"],
        PICK_COLORS,
        spec["cells"],
        0,
        colors,
        shapes,
        phrasings=len(TASK.templates),
    )
    pairs = [[layout["objects"][0]["name"], None]]
    instruction = TASK.templates[layout["phrasing"]].format(obj=pairs[0][0])
    return tabletop.finish_scene(split, "pick", rng, layout, pairs, instruction)


load = tabletop.load  # the three objects (the scene has no containers)


class Expert(tabletop.PickAndPlaceExpert):
    """The tabletop's grasp and lift, then hold the object up where it was lifted."""

    def plan(self):
        steps = self.grasp(self.world.scene["pairs"][self.pair][0])
        return steps + [("hold", steps[-1][1], 1.0, 0)]


def evaluate(world):
    """The named object held in the fingers, its centre above HELD_ABOVE_M: success. Lifting another object
    fails as wrong_object (tasks/common.py's shared failures). Facts: height_m, touching."""
    target = world.scene["target_object"]
    height_m, touching = float(world.body_pos(target)[2]), common.touching(world, target)
    return base.facts(success=height_m > HELD_ABOVE_M and touching, height_m=height_m, touching=touching)
