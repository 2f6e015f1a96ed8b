"""support/provenance.py: what code made a record. Every record 05_rollout.py writes names the commit (and
whether a .py file differed from it), the full command, the evaluation seeds, the machine's torch and threads,
and the checkpoint's training seed, steps, recipe and demo families.

Not to be confused with tools/provenance.py, the study side: it adds the machine, sha256s of checkpoints and
demo sets, and checks which commits a table's records come from.
"""

import os
import platform
import subprocess
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the checkout: the chapters' folder


def code_version(root=ROOT):
    """-> (commit, dirty): the git commit of this checkout, and whether any .py file differs from it.
    Outside a git checkout both are None: a record says it does not know rather than guess."""
    try:
        git = lambda *args: subprocess.run(
            ["git", "-C", root, *args], capture_output=True, text=True, check=True
        ).stdout.strip()
        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--", "*.py"))
    except (OSError, subprocess.CalledProcessError):
        return None, None


def provenance(cfg, checkpoint_extra=None):
    """What a reader needs to reproduce a record: the commit (and a dirty flag), the full command, the
    evaluation seed and episode count (cfg: 05_rollout's Config), the machine's torch and threads, and the
    checkpoint's training seed, steps, recipe and demo families (04_train stores them in the checkpoint)."""
    commit, dirty = code_version()
    record = dict(
        commit=commit,
        dirty=dirty,
        command=[os.path.basename(sys.argv[0]), *sys.argv[1:]],
        eval_seed=cfg.seed,
        episodes=cfg.episodes,
        task=cfg.task,
        split=cfg.split,
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        cpu_capability=torch.backends.cpu.get_cpu_capability(),
        python=platform.python_version(),
    )
    if checkpoint_extra is not None:
        train = checkpoint_extra.get("train_config", {})
        record["checkpoint"] = dict(
            train_seed=train.get("seed"),
            steps=checkpoint_extra.get("step"),
            variant=train.get("variant"),
            precision=train.get("precision"),
            train_config=train,
            demo_families=checkpoint_extra.get("demo_families"),
            demo_seeds=checkpoint_extra.get("demo_seeds"),
        )
    return record
