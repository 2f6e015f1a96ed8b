"""tasks/: one file per task family, and the registry that names them.

Every task file meets the contract of tasks/base.py (its docstring is the template to copy): TASK, a
base.TaskSpec declaring its name, splits, instruction templates, demo seed, planner event and planner
knowledge; sample(split, rng, colors=None, shapes=None) -> a scene; load(world, scene) -> its bodies;
Expert, a base.WaypointExpert; evaluate(world) -> named facts (success, done, reason, credit, its own).
Adding a task is adding its file here and one line to TASKS.

Not tasks: base.py (the contract), tabletop.py (the cube tabletop four tasks share), kitchen.py and clutter.py
(the pnp suite's objects and containers, and how cluttered its scenes are), common.py (the shared failures,
one expert episode, recording demos) and __main__.py (python -m tasks: the expert's GIF, record).

Imports point one way: a task file imports 00_world (the robot, cameras and World); 00_world imports no task,
and is handed a task's `load` when it builds a scene (World.reset(scene, load)).
"""

import importlib

TASKS = {  # task name -> its module
    "one_step": "tasks.one_step",  # "put the red cube in the blue tray"
    "two_step": "tasks.two_step",  # "put the red cube in the blue tray, then put the ... in the ..."
    "grid": "tasks.grid",  # "put the red cube in the cell at row 2, column 3" (egg-carton partial credit)
    "pick": "tasks.pick",  # "pick up the red cube" (the coloured-egg protocol)
    "hook": "tasks.hook",  # "pick up the hook, then put the yellow basket in the red bin"
    #                        (tool use, z-rise events)
    "sort": "tasks.sort",  # "sort the banana": into the bin of its waste category
    #                        (the paper's categorisation)
    "pnp": "tasks.pnp",  # "pick up the red mug from the plate and place it in the teal bowl"
    #                      (cluttered, RoboCasa-style)
}


def get(name):
    """The module of a registered task (sample, load, Expert, evaluate, TASK)."""
    return importlib.import_module(TASKS[name])


def load(world, scene):
    """World.reset's `load` for a scene of any registered task: its task's load."""
    get(scene["task"]).load(world, scene)


def splits_help():
    """Each task's splits in one line, for the help of --split (read from the tasks: it cannot go stale)."""
    by_splits = {}
    for name in TASKS:
        by_splits.setdefault(tuple(get(name).TASK.splits), []).append(name)
    return "; ".join(f"{', '.join(names)}: {' | '.join(splits)}" for splits, names in by_splits.items())
