"""tasks/one_step.py: "put the red cube in the blue tray". Three coloured objects on the 4x4 grid, two trays.

The file reads as every task file does (tasks/base.py): TASK, sample, load, Expert, evaluate. Its table, trays
and pick-and-place expert are the cube tabletop's (tasks/tabletop.py), which two_step, grid and pick share.
"""

import importlib

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")  # the shared failures and success checks
tabletop = importlib.import_module("tasks.tabletop")  # the grid, the colour pools, the trays, the expert

TASK = base.TaskSpec(
    name="one_step",
    gym_id="vp_vla/OneStep-v0",
    splits=tabletop.SPLITS,
    templates=tabletop.TEMPLATES,
    demo_seed=world_lib.DEMO_SEED,
)


# --- The scene: three objects on grid cells and two trays, as plain data -----------------------------
def sample(split, rng, colors=None, shapes=None):
    """One pair: the target object into one of the two trays."""
    spec = TASK.splits[split]
    layout = tabletop.sample_layout(
        rng,
        spec["target_colors"],
        spec["object_colors"],
        spec["cells"],
        2,
        colors,
        shapes,
        phrasings=len(TASK.templates),
    )
    pairs = [[layout["objects"][0]["name"], layout["containers"][layout["first_tray"]]["name"]]]
    instruction = TASK.templates[layout["phrasing"]].format(obj=pairs[0][0], loc=pairs[0][1])
    return tabletop.finish_scene(split, "one_step", rng, layout, pairs, instruction)


load = tabletop.load  # the objects (50 g, as grippy as the fingertips), then the trays


# --- The scripted expert: above object, descend, close, lift, above tray, descend, open, retreat -------
Expert = tabletop.PickAndPlaceExpert


# --- Success and failure -----------------------------------------------------------------------
def evaluate(world):
    """The object resting in its tray, released: success. Released in the other tray: wrong_container.
    Facts: placed (pairs done). tasks/common.py's episode_status asks the failures every task shares first."""
    return common.placed_in_trays(world)
