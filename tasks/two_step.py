"""tasks/two_step.py: "put the red cube in the blue tray, then put the yellow cube in the pink tray".

The cube tabletop (tasks/tabletop.py) with a second pair: the second object goes to the other tray. The expert
works through the pairs in turn; success is every object in its own tray.
"""

import importlib

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")
tabletop = importlib.import_module("tasks.tabletop")

TASK = base.TaskSpec(
    name="two_step",
    gym_id="vp_vla/TwoStep-v0",
    splits=tabletop.SPLITS,
    templates=("put the {} in the {}, then put the {} in the {}",),
    demo_seed=world_lib.DEMO_SEED + 1,
)


def sample(split, rng, colors=None, shapes=None):
    """Two pairs, one per tray, in the order the instruction names them (the layout's phrasing draw, one of
    three as for one_step, goes unused: a two-step instruction has one form)."""
    spec = TASK.splits[split]
    layout = tabletop.sample_layout(
        rng, spec["target_colors"], spec["object_colors"], spec["cells"], 2, colors, shapes, phrasings=3
    )
    objects, trays, first = layout["objects"], layout["containers"], layout["first_tray"]
    pairs = [[objects[0]["name"], trays[first]["name"]], [objects[1]["name"], trays[1 - first]["name"]]]
    instruction = TASK.templates[0].format(*pairs[0], *pairs[1])
    return tabletop.finish_scene(split, "two_step", rng, layout, pairs, instruction)


load = tabletop.load  # the same objects and trays as one_step
Expert = tabletop.PickAndPlaceExpert  # pair after pair: after the first release it starts over at the second


def evaluate(world):
    """Success once both objects rest in their own trays; wrong_container as in one_step. Facts: placed."""
    return common.placed_in_trays(world)
