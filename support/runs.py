"""support/runs.py: the bookkeeping of a training run that is not its method: processes under torchrun that
wait for each other, Ctrl-C that stops after a step, the loss curve, peak memory.
"""

import contextlib
import csv
import os
import resource
import signal

import numpy as np
import torch.distributed as dist


def rank_zero_first(make, rank, world_size):
    """make() in process 0 while the other processes of a torchrun wait; then they call make() too, which
    finds its work done (e.g. demo files recorded: it only lists them). One process: just make()."""
    made = make() if rank == 0 else None
    if world_size > 1:
        dist.barrier()
        made = made or make()
    return made


@contextlib.contextmanager
def ctrl_c_stops_after_the_step():
    """Inside: Ctrl-C (SIGINT) appends to the yielded list instead of raising; the loop finishes its step,
    saves the checkpoint and stops, and the run exits with 130."""
    interrupted = []
    previous_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous_handler)


def peak_memory_mb():
    """This process's peak resident memory so far, in MB."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # ru_maxrss is in KiB


def write_loss_curve(folder, history, title):
    """folder/loss.csv of the rows [step, action_l1, ground_ce, samples_per_s] that 04_train.py logs, and
    folder/loss.png of both losses (the grounding CE only when it was trained) once there are two rows."""
    with open(os.path.join(folder, "loss.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "action_l1", "ground_ce", "samples_per_s"])
        writer.writerows(history)
    if len(history) < 2:
        return
    import matplotlib  # here, not at the top: a run of one logged row never pays for it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.array(history, dtype=float)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(h[:, 0], h[:, 1], label="action L1 (normalised)")
    if np.any(h[:, 2] > 0):
        ax.plot(h[:, 0], h[:, 2], label="grounding CE (key frames)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "loss.png"), dpi=100)
    plt.close(fig)
