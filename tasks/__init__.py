"""tasks/: one file per task family, and the registry that names them.

Every task file has the same few pieces, in reading order (ManiSkill's pick_cube.py has the same shape:
_load_scene, _initialize_episode, evaluate):
    SPLITS               -> the splits it samples for: split name -> its pools (colours, cells, ...)
    sample(split, rng, colors=None, shapes=None) -> a scene as plain data: objects, places, pairs, the instruction
    load(world, scene)   -> builds the scene's bodies in the world and names them in world.registry
    Expert(world, miss)  -> the scripted expert (.act(obs) -> action, .phase_name), with privileged positions
    status(world)        -> (done, success, reason, credit): the task's own rule; reason names the failure
    EVENT (optional)     -> the planner's event it needs (tool use: "z_rise"); without one, "gripper"
A scene keeps the keys every chapter reads: task, split, objects, containers, pairs, target_object,
target_location, instruction. Adding a task is adding its file here and one line to TASKS.

What 00_world asks of a task's bodies: each is named in world.registry and each movable one is listed in
scene["objects"] (World.step records which were lifted; the shared failures watch the pairs' objects). Beyond
that a task builds what it likes with world.pb, the world's pybullet client: bins listed as scene["containers"],
a mesh from pybullet_data (world.pb.loadURDF), a tool held from the first step. Its Expert may follow waypoints
of its own (phase_name names each stage), and its status may name failures of its own.

tasks/common.py is not a task: it holds what every task is scored with (touching, placed, the shared
failures, SUCCESS / NOT_DONE, timeout_reason), run_expert, one episode of the scene's task's expert,
and planner_event, the EVENT of a task (or "gripper").

Imports, and why they cannot go in a circle: a task file imports 00_world at its top (for the World's shared
pieces), while 00_world reads only this registry at import time and loads a task file when a scene of that task
is first sampled, built or scored, by which time 00_world is completely defined."""

TASKS = {  # task name -> its module
    "one_step": "tasks.one_step",  # "put the red cube in the blue tray"
    "two_step": "tasks.two_step",  # "put the red cube in the blue tray, then put the ... in the ..."
    "grid": "tasks.grid",  # "put the red cube in the cell at row 2, column 3" (egg-carton partial credit)
    "pick": "tasks.pick",  # "pick up the red cube" (the coloured-egg protocol)
    "hook": "tasks.hook",  # "pick up the hook, then put the yellow basket in the red bin" (tool use, z-rise events)
    "sort": "tasks.sort",  # "sort the banana": into the bin of its waste category (the paper's categorisation)
    "pnp": "tasks.pnp",  # "pick up the red mug from the plate and place it in the teal bowl" (cluttered, RoboCasa-style)
}
