"""tools/train_ab.py: training samples/s of this checkout against another one, measured in one process.

    git worktree add ../vp-vla-before HEAD~1              # the commit to compare with
    python tools/train_ab.py --before ../vp-vla-before     # ~2 min: the ratio, with the noise cancelled

This machine's speed drifts between runs by more than most changes win (docs/speed.md). So
both checkouts' 03_policy.train_step_time (each one's own training step: model, precision, optimiser)
run in the same process, in alternating rounds whose order flips every round, and the medians are
compared. The default `full` configuration of each checkout is timed; --batch sets the action batch
(a quarter of it are key frames, as 04_train.py's 32 + 8).
"""

import importlib.util
import os
import sys
from dataclasses import dataclass

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from support import cli  # noqa: E402  (the command line every script shares)


@dataclass
class Config:
    before: str = ""
    """a checkout of the commit to compare with (git worktree add ../vp-vla-before <commit>)"""
    rounds: int = 4
    """alternating rounds (the order of the arms flips every round)"""
    steps: int = 8
    """timed training steps per round and arm"""
    batch: int = 32
    """action samples per step (+ a quarter of it key frames)"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, rounds=cli.at_least(1), steps=cli.at_least(1), batch=cli.at_least(4))
        if not os.path.isfile(os.path.join(self.before, "03_policy.py")):
            raise cli.UserError(
                f"--before must be a checkout of this repository (git worktree add "
                f"../vp-vla-before <commit>); {self.before!r} has no 03_policy.py"
            )


def load_policy_module(checkout, name):
    """Import `checkout`/03_policy.py as module `name`, with the lower chapters (and support/) of the same
    checkout."""
    path = os.path.join(checkout, "03_policy.py")
    sys.path.insert(0, checkout)
    packages = [m for m in sys.modules if m.split(".")[0] in ("tasks", "support")]  # task files, plumbing
    for chapter in (
        "00_world",
        "01_planner",
        "02_prompts",
        *packages,
    ):  # not the other checkout's, cached by name
        sys.modules.pop(chapter, None)
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.pop(0)
    return module


def parse_config(argv):
    return cli.parse(argv, Config)


def main(args):
    before = load_policy_module(os.path.abspath(args.before), "policy_before")
    after = load_policy_module(ROOT, "policy_after")
    torch.manual_seed(0)
    arms = {f"before ({args.before})": before, "after (this checkout)": after}
    policies = {name: module.VPPolicy(module.Config(), module.demo_vocab()) for name, module in arms.items()}
    times = {name: [] for name in arms}
    print(
        f"{torch.get_num_threads()} threads, batch {args.batch} + {args.batch // 4} key frames, "
        f"{args.rounds} rounds x {args.steps} steps per arm",
        flush=True,
    )
    for round_ in range(args.rounds):
        for name in list(arms) if round_ % 2 == 0 else list(arms)[::-1]:
            step_s, _ = arms[name].train_step_time(
                policies[name], steps=args.steps, batch=args.batch, key_batch=args.batch // 4
            )
            times[name].append(step_s)
            print(f"  round {round_ + 1}: {name}: {1e3 * step_s:.1f} ms per step", flush=True)
    base = float(np.median(times[next(iter(arms))]))
    for name, values in times.items():
        step_s = float(np.median(values))
        print(
            f"{name:40s} {1e3 * step_s:6.1f} ms per step {args.batch / step_s:6.0f} samples/s  "
            f"x{base / step_s:.2f}"
        )


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
