"""tasks/two_step.py: "put the red cube in the blue tray, then put the yellow cube in the pink tray".

one_step's tabletop with a second pair: the second object goes to the other tray. The scene, the expert (it works
through the pairs in turn) and the success rule (every object in its own tray) are one_step's.
"""
import importlib

world_lib = importlib.import_module("00_world")
one_step = importlib.import_module("tasks.one_step")
SPLITS = one_step.SPLITS  # its pools of colours and cells per split


def sample(split, rng, colors=None, shapes=None):
    """Two pairs, one per tray, in the order the instruction names them (the phrasing draw goes unused:
    a two-step instruction has one form)."""
    spec = SPLITS[split]
    layout = one_step.sample_layout(rng, spec["target_colors"], spec["object_colors"], spec["cells"], 2, colors, shapes)
    objects, trays, first = layout["objects"], layout["containers"], layout["first_tray"]
    pairs = [[objects[0]["name"], trays[first]["name"]], [objects[1]["name"], trays[1 - first]["name"]]]
    instruction = "put the {} in the {}, then put the {} in the {}".format(*pairs[0], *pairs[1])
    return one_step.finish_scene(split, "two_step", rng, layout, pairs, instruction)


load = one_step.load  # the same objects and trays
Expert = one_step.Expert  # pair after pair: after the first release it starts over at the second object
status = one_step.status  # success once both objects rest in their own trays; wrong_container as in one_step
