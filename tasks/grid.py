"""tasks/grid.py: "put the red cube in the cell at row 2, column 3": the egg-carton test (Sec. 4.4, Fig. 5).

The place to put an object is a free cell of the same 4x4 grid the objects stand on (row 1 nearest the robot,
column 1 on the camera image's left). Scoring gives the paper's partial credit: 1 in the target cell, 0.5 in a
side neighbour, 0.25 in a diagonal one. Split ood_cell names only cells no demo ever placed into. The trays of
the cube tabletop (tasks/tabletop.py) stay on the table as distractors.
"""

import importlib
import re

import numpy as np

world_lib = importlib.import_module("00_world")
base = importlib.import_module("tasks.base")
common = importlib.import_module("tasks.common")  # the shared failures and success checks
tabletop = importlib.import_module("tasks.tabletop")
GRID_X_M, GRID_Y_M, CELL_HALF_M = tabletop.GRID_X_M, tabletop.GRID_Y_M, tabletop.CELL_HALF_M

TASK = base.TaskSpec(
    name="grid",
    gym_id="vp_vla/Grid-v0",
    splits=tabletop.SPLITS,  # with place_cells
    templates=tabletop.TEMPLATES,
    demo_seed=world_lib.DEMO_SEED + 2,
)


# --- The cells: names, table positions, partial credit -----------------------------------------
def cell_name(cell):
    return f"cell at row {cell[0] + 1}, column {cell[1] + 1}"


def parse_cell(name):
    """'cell at row 2, column 3' -> (1, 2); any other name -> None."""
    m = re.fullmatch(r"cell at row (\d), column (\d)", name or "")
    return (int(m[1]) - 1, int(m[2]) - 1) if m else None


def cell_of(xy):
    """The grid cell (row, col) a table point lies in, or None off the grid."""
    row, col = (
        int(np.argmin(np.abs(np.asarray(centres) - v))) for centres, v in zip((GRID_X_M, GRID_Y_M), xy)
    )
    inside = abs(GRID_X_M[row] - xy[0]) <= CELL_HALF_M and abs(GRID_Y_M[col] - xy[1]) <= CELL_HALF_M
    return (row, col) if inside else None


def partial_credit(cell, target):
    """The paper's egg-carton score: 1 in the target cell, 0.5 in a side neighbour,
    0.25 in a diagonal one, else 0."""
    steps = None if cell is None else (abs(cell[0] - target[0]), abs(cell[1] - target[1]))
    return {(0, 0): 1.0, (0, 1): 0.5, (1, 0): 0.5, (1, 1): 0.25}.get(steps, 0.0)


# --- The scene ----------------------------------------------------------------------------------
def sample(split, rng, colors=None, shapes=None):
    """The tabletop's layout; the place is a cell of the split's place_cells that no object stands in."""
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
    free = [c for c in spec["place_cells"] if c not in {o["cell"] for o in layout["objects"]}]
    place_cell = tuple(int(v) for v in free[int(rng.integers(len(free)))])
    pairs = [[layout["objects"][0]["name"], cell_name(place_cell)]]
    instruction = TASK.templates[layout["phrasing"]].format(obj=pairs[0][0], loc=pairs[0][1])
    return tabletop.finish_scene(split, "grid", rng, layout, pairs, instruction, place_cell=place_cell)


def load(world, scene):
    """The tabletop's bodies and the target cell as a named region: the camera never moves, so the cell's
    box on the third-person image goes in the registry, and the grounder (02_prompts) finds it as it finds
    a body."""
    tabletop.load(world, scene)
    row, col = scene["place_cell"]
    corners = [
        world_lib.project((GRID_X_M[row] + dx, GRID_Y_M[col] + dy, 0.0), world.third_view, world.third_proj)
        for dx in (-CELL_HALF_M, CELL_HALF_M)
        for dy in (-CELL_HALF_M, CELL_HALF_M)
    ]
    world.registry[cell_name(scene["place_cell"])] = [
        int(v) for v in (*np.min(corners, 0), *np.max(corners, 0))
    ]


# --- The expert: the tabletop's pick and place, lowering over the cell's centre ------------------------
class Expert(tabletop.PickAndPlaceExpert):
    def place_xy(self, place_name):
        row, col = parse_cell(place_name)
        return np.array([GRID_X_M[row], GRID_Y_M[col]])


# --- Success and failure ------------------------------------------------------------------------
def evaluate(world):
    """Once lifted, the target rests released on the table: success in the named cell, else wrong_cell with
    the partial credit of where it lies. Facts: cell, the (row, column) it rests in (None off the grid)."""
    target = world.scene["target_object"]
    if target not in world.lifted or not common.placed(world, target, None):
        return base.facts(cell=None)
    cell = cell_of(world.body_pos(target)[:2])
    credit = partial_credit(cell, tuple(world.scene["place_cell"]))
    return base.facts(
        success=credit == 1.0,
        done=True,
        reason="success" if credit == 1.0 else "wrong_cell",
        credit=credit,
        cell=cell,
    )
