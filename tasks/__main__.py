"""python -m tasks: a task's scripted expert as a GIF, or its demonstrations recorded.

This sits above the task files and chapter zero (it imports both; 00_world imports no task):
    python -m tasks --task pick --gif runs/expert_pick.gif        # the expert's GIF (~10 s)
    python -m tasks record --episodes 200 --out data/demos        # one_step demos (seed 1000)
    python -m tasks record --task sort --episodes 5 --out data/demos_sort
Recording asks tasks/common.py's record; 04_train.py records the families it trains on the same way.
"""

import dataclasses
import importlib
import json
import sys
from typing import Literal

import numpy as np

from support import cli  # the command line every script shares (support/ is not part of the reading)

world_lib = importlib.import_module("00_world")
tasks = importlib.import_module("tasks")
common = importlib.import_module("tasks.common")
at_least, between, one_of = cli.at_least, cli.between, cli.one_of


@dataclasses.dataclass
class Config:
    command: cli.Positional[Literal["demo", "record"]] = "demo"
    """demo: a GIF of the expert | record: demonstrations into --out"""
    task: cli.choices(tasks.TASKS) = "one_step"
    """a task of tasks/__init__.py's TASKS"""
    split: cli.helped(str, "the scenes: a split of --task (" + tasks.splits_help() + ")") = "id"
    episodes: int = 2
    """record: demos to record; demo: episodes in the GIF"""
    seed: int | None = None
    """scene seed; unset: the task's TASK.demo_seed (demos apart from evaluation)"""
    out: str = "data/demos"
    """record: the folder the episode files go into"""
    gif: str = "runs/expert.gif"
    """demo: the GIF of the expert"""
    max_steps: int = 120
    """control steps per (object, place) pair before a timeout (the expert needs ~35)"""
    miss_fraction: float = 0.0
    """share of episodes where the expert misses its first grasp on purpose"""
    gui: bool = False
    """open a pybullet window instead of rendering off-screen"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(
            self, seed=at_least(0), episodes=at_least(1), max_steps=at_least(1), miss_fraction=between(0, 1)
        )
        cli.check(self, split=one_of(list(tasks.get(self.task).TASK.splits)))  # this --task's splits


def main(cfg):
    world, frames, results = world_lib.World(gui=cfg.gui), [], []
    seed = tasks.get(cfg.task).TASK.demo_seed if cfg.seed is None else cfg.seed
    if cfg.command == "record":
        print(
            json.dumps(
                common.record(
                    cfg.out,
                    cfg.episodes,
                    seed,
                    cfg.split,
                    cfg.task,
                    cfg.max_steps,
                    cfg.miss_fraction,
                    world=world,
                )
            )
        )
        return 0
    for episode in range(cfg.episodes):
        scene = tasks.get(cfg.task).sample(cfg.split, world_lib.episode_rng(seed, episode))
        result = common.run_expert(world, scene, cfg.max_steps, miss=cfg.miss_fraction > 0)
        frames += list(
            np.concatenate([result["data"]["third"], result["data"]["wrist"]], axis=2)
        )  # side by side
        results.append(
            dict(instruction=scene["instruction"], success=result["success"], reason=result["reason"])
        )
    world_lib.write_gif(cfg.gif, frames)
    print(json.dumps(dict(gif=cfg.gif, episodes=results)))
    return 0


def parse_config(argv):
    return cli.parse(argv, Config)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
