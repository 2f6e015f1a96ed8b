"""tools/dump.py: a fingerprint of the episodes one commit's code gives, so that a study's records from an
older commit can be shown to hold at a later one, or shown not to.

    python tools/dump.py --commits b3038b1,HEAD
        # ~10 min: results/dump/<commit>.json each, then the comparison
    python tools/dump.py --commits 543d67d,HEAD --studies paper,sort,hook --out results/dump/all
        # + their cells

For each commit, in a temporary `git worktree` of it (this checkout is not touched), one process with one
thread:
  - the scene and the expert's actions of 3 episodes of every make paper cell (evaluation seed 0, as the
    study);
  - a few demo files of each family of make paper's demo mix (04_train.py records them), array by array;
  - a short training on them (20 steps): the weights, tensor by tensor, and the loss curve; and the same
    training with --precision bf16 (the precision `auto` picks on a CPU with AMX), its weights;
  - 2 closed-loop episodes of that checkpoint per cell: the actions, the outcome and its reason;
  - the same 2 episodes guided: the checkpoint's agent (planner, grounding, prompt image, policy) runs at
    every step, but the expert's action is executed, so every planner event of a successful episode happens;
    its actions, phases and prompt images are recorded.
Each item is a sha256, so a difference names the cell, episode, file or tensor where the code parted.

The probe below runs inside each worktree and uses only what 04_train.py and 05_rollout.py have had
throughout (the training flags, parse_config, make_agent, evaluate and run_episode); a commit that renames
one of them needs the probe to follow. Run it again at each new HEAD a study's report relies on
(tests/test_stale_tables.py).
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments  # noqa: E402  (make paper's cells)
import provenance  # noqa: E402  (the machine)

from support import cli  # noqa: E402  (the command line every script shares)

# The studies a dump can vouch for: their cells (05_rollout.py flags) and the demo families they train on, a
# few demos of each. make paper's are the default; sort and hook add their tasks' cells and demos.
STUDY_CELLS = {
    "paper": {c: experiments.CELL_FLAGS[c] for c in experiments.PAPER_CELLS},
    "sort": {f"sort_{s}": ["--task", "sort", "--split", s] for s in ("id", "ood_object", "ood_position")},
    "hook": {f"hook_{s}": ["--task", "hook", "--split", s] for s in ("id", "ood_color", "ood_position")},
}
STUDY_DEMOS = {
    "paper": dict(one_step=3, pick=3, two_step=3, grid=3),
    "sort": dict(sort=3),
    "hook": dict(hook=3),
}
TRAIN_FLAGS = ["--variant", "full", "--steps", "20", "--log-every", "10", "--seed", "0"]
EXPERT_EPISODES, POLICY_EPISODES = 3, 2

PROBE = r'''
import glob, hashlib, importlib, json, os, subprocess, sys
import numpy as np
import torch
args = json.loads(sys.argv[1])
sha = lambda data: hashlib.sha256(data).hexdigest()[:16]
def array_sha(value):
    value = np.asarray(value)
    return sha(str((value.dtype.str, value.shape)).encode() + np.ascontiguousarray(value).tobytes())
rollout = importlib.import_module("05_rollout")
def canonical(scene):
    """A scene as the dump compares it. Since the task contract, a sort object names its colour (None) and
    its shape (its own name), keys no chapter reads for a sort episode: compared without them, so that a dump
    of an older commit can match (its actions, prompts, outcomes and weights are hashed as they are)."""
    if scene.get("task") != "sort":
        return scene
    objects = [{k: v for k, v in o.items() if k not in ("color", "shape")} for o in scene["objects"]]
    return dict(scene, objects=objects)
def demo_array_sha(npz, key):
    if key != "info":
        return array_sha(npz[key])
    info = json.loads(str(npz[key]))
    return sha(json.dumps(dict(info, scene=canonical(info["scene"])), sort_keys=True).encode())
# the demo mix in this commit's spelling: one --demos TASK=COUNT flag, or (before it) a flag per family
if "pick_demos" in importlib.import_module("04_train").Config.__dataclass_fields__:
    mix = dict(args["mix"])
    args["train"] += ["--demos", str(mix.pop("one_step", 0)), "--pick-demos", str(mix.pop("pick", 0))]
    args["train"] += [w for task, n in mix.items() for w in (f"--{task.replace('_', '-')}-demos", str(n))]
else:
    args["train"] += ["--demos", ",".join(f"{task}={n}" for task, n in args["mix"].items())]
torch.set_num_threads(1)
run_episode, episodes = rollout.run_episode, []
guide = []  # [ExpertAgent] while guided: the expert's action is executed, the agent's only recorded
def recording_episode(world, scene, agent, max_steps, keep_frames=False):
    actions, prompts, act, reset = [], [], agent.act, agent.reset
    def recording_reset(world):
        reset(world)
        for expert in guide:
            expert.reset(world)
    def recording_act(obs):
        action, info = act(obs)
        actions.append(np.asarray(action, np.float64))
        image = info.get("prompt_image")
        prompts.append(info.get("phase", "") + (array_sha(image) if image is not None else ""))
        return (guide[0].act(obs)[0] if guide else action), info
    agent.act, agent.reset = recording_act, recording_reset
    try:
        result = run_episode(world, scene, agent, max_steps, keep_frames)
    finally:
        del agent.act, agent.reset
    scene_text = json.dumps(canonical(scene), sort_keys=True,
                            default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    episodes.append(dict(scene=sha(scene_text.encode()), actions=array_sha(np.array(actions)),
                         steps=len(actions), prompts=sha("\n".join(prompts).encode()),
                         success=bool(result["success"]), reason=result["reason"]))
    return result
rollout.run_episode = recording_episode
def cells(policy, n):
    out = {}
    for cell, flags in args["cells"].items():
        episodes.clear()
        cfg = rollout.parse_config(["--policy", policy, *flags, "--episodes", str(n), "--seed", "0"])
        result = rollout.evaluate(cfg, rollout.make_agent(cfg))
        out[cell] = dict(episodes=list(episodes), outcomes=result["outcomes"], failures=result["failures"])
        print(f"{policy} {cell}: {result['outcomes']}", file=sys.stderr, flush=True)
    return out
dump = dict(expert=cells("expert", args["expert_episodes"]))
demos, run = os.path.abspath("probe_demos/demos"), os.path.abspath("probe_run")
subprocess.run([sys.executable, "04_train.py", *args["train"], "--demos-dir", demos, "--out", run],
               check=True, stdout=sys.stderr)
dump["demos"] = {}
for path in sorted(glob.glob(demos + "*/episode_*.npz")):
    with np.load(path) as npz:
        dump["demos"][os.path.relpath(path, os.path.dirname(demos))] = {
            k: demo_array_sha(npz, k) for k in sorted(npz.files)}
state = torch.load(os.path.join(run, "policy.pt"), map_location="cpu", weights_only=True)["state_dict"]
dump["weights"] = {
    name: array_sha(t.detach().view(torch.int16).numpy() if t.dtype == torch.bfloat16 else t.numpy())
    for name, t in sorted(state.items())}
with open(os.path.join(run, "loss.csv")) as f:  # step, action_l1, ground_ce (not samples/s: a timing)
    dump["loss"] = [line.split(",")[:3] for line in f.read().split()[1:]]
subprocess.run([sys.executable, "04_train.py", *args["train"], "--demos-dir", demos, "--out", run + "_bf16",
                "--precision", "bf16"], check=True, stdout=sys.stderr)
state = torch.load(os.path.join(run + "_bf16", "policy.pt"), map_location="cpu",
                   weights_only=True)["state_dict"]
dump["weights_bf16"] = {name: array_sha(t.numpy()) for name, t in sorted(state.items())}
dump["policy"] = cells(os.path.join(run, "policy.pt"), args["policy_episodes"])
guide.append(rollout.ExpertAgent())  # the planner's events and prompts along episodes that succeed
dump["guided"] = cells(os.path.join(run, "policy.pt"), args["policy_episodes"])
print(json.dumps(dump))
'''


def dump_commit(commit, studies=("paper",)):
    """The probe's JSON for one commit, run in a temporary worktree of it that is removed afterwards."""
    full = provenance.commit_id(commit)
    if full is None:
        raise cli.UserError(
            f"--commits: {commit!r} is not a commit of this clone (a shallow clone lacks old "
            "commits: git fetch --unshallow)"
        )
    folder = tempfile.mkdtemp(prefix=f"dump_{full[:10]}_")
    provenance.git("worktree", "add", "--detach", folder, full, check=True)
    start = time.time()
    try:
        args = dict(
            cells={c: f for s in studies for c, f in STUDY_CELLS[s].items()},
            train=TRAIN_FLAGS,
            mix={t: n for s in studies for t, n in STUDY_DEMOS[s].items()},
            expert_episodes=EXPERT_EPISODES,
            policy_episodes=POLICY_EPISODES,
        )
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1", PYTHONHASHSEED="0")
        done = subprocess.run(
            [sys.executable, "-c", PROBE, json.dumps(args)],
            cwd=folder,
            env=env,
            stdout=subprocess.PIPE,
            text=True,
            check=True,
        )
    finally:
        provenance.git("worktree", "remove", "--force", folder)
    dump = json.loads(done.stdout.strip().splitlines()[-1])
    return dict(
        commit=full,
        studies=list(studies),
        wall_s=round(time.time() - start, 1),
        machine=provenance.machine(),
        **dump,
    )


def differences(a, b, path=""):
    """Paths (cell/episode/field, demo file/array, tensor) where two dumps differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), f"{path}/{k}")]
    if (
        isinstance(a, list)
        and isinstance(b, list)
        and len(a) == len(b)
        and any(isinstance(x, dict) for x in a)
    ):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}/{i}")]
    return [] if a == b else [path]


COMPARED = (
    "expert",
    "demos",
    "weights",
    "weights_bf16",
    "loss",
    "policy",
    "guided",
)  # not commit or wall time


@dataclass
class Config:
    commits: str = "b3038b1,HEAD"
    """two or more commits, comma-separated: each is dumped, then each compared to the first"""
    out: str = "results/dump"
    """a folder: <commit>.json per commit and RESULTS.md, the comparison"""
    studies: cli.helped(
        str, "whose cells and demos the dump covers, comma-separated: " + ", ".join(STUDY_CELLS)
    ) = "paper"

    def __post_init__(self):  # each value against what it means (a UserError naming the flag)
        if not set(self.studies.split(",")) <= set(STUDY_CELLS):
            raise cli.UserError(f"--studies must name some of {', '.join(STUDY_CELLS)}, got {self.studies!r}")
        if len(self.commits.split(",")) < 2:
            raise cli.UserError(
                f"--commits needs two commits to compare, such as b3038b1,HEAD; got {self.commits!r}"
            )


def parse_config(argv):
    return cli.parse(argv, Config)


def reusable(kept, studies, here):
    """A kept dump stands in for a new one only for the same studies and the same kernels: another CPU's
    capability (AVX2 against AVX-512, AMX or not) gives other weights from the same code."""
    same_kernels = all(kept.get("machine", {}).get(k) == here[k] for k in ("capability", "amx"))
    return kept.get("studies", ["paper"]) == studies and same_kernels


def main(args):
    os.makedirs(args.out, exist_ok=True)
    dumps = []
    for commit in args.commits.split(","):
        full = provenance.commit_id(commit) or commit  # not a commit: dump_commit says so
        path = os.path.join(args.out, f"{full[:10]}.json")
        if os.path.exists(path):  # a commit's dump does not change: an interrupted comparison resumes
            with open(path) as f:
                kept = json.load(f)
            if reusable(kept, args.studies.split(","), provenance.machine()):
                print(f"{commit}: kept {path}", flush=True)
                dumps.append(kept)
                continue
        print(f"dumping {commit} ...", flush=True)
        dumps.append(dump_commit(commit, args.studies.split(",")))
        with open(path, "w") as f:
            json.dump(dumps[-1], f, indent=1, sort_keys=True)
        print(f"  {dumps[-1]['commit'][:10]}: {dumps[-1]['wall_s'] / 60:.1f} min", flush=True)
    text = dump_markdown(dumps, args.commits, args.studies)
    print(text.splitlines()[-1])
    with open(os.path.join(args.out, "RESULTS.md"), "w") as f:
        f.write(text)
    return 0 if text.rstrip().endswith("identical.") else 1


def dump_markdown(dumps, commits, studies="paper"):
    """RESULTS.md: the command, each dump's wall time, the machine, and each dump against the first."""
    first, lines = dumps[0], []
    for other in dumps[1:]:
        found = differences({k: first[k] for k in COMPARED}, {k: other[k] for k in COMPARED})
        items = sum(len(differences({}, {k: first[k]})) for k in COMPARED)
        verdict = (
            "identical."
            if not found
            else f"{len(found)} of {items} items differ: " + ", ".join(f"`{p}`" for p in found[:20]) + "."
        )
        lines.append(f"`{first['commit'][:10]}` against `{other['commit'][:10]}`: {verdict}")
    machine = provenance.machine_text(first["machine"]) if "machine" in first else "not recorded"
    flag = "" if studies == "paper" else f" --studies {studies}"
    which = " and ".join(f"make {s}" for s in studies.split(","))
    covered = (
        "every make paper cell, make paper's demo mix"
        if studies == "paper"
        else f"every cell of {which}, their demo mix"
    )
    return (
        "# The same episodes at two commits\n\n"
        + f"`python tools/dump.py --commits {commits}{flag}` ("
        + ", ".join(f"`{d['commit'][:10]}` {d['wall_s'] / 60:.1f} min" for d in dumps)
        + f"; one thread, {machine}): "
        f"the scenes and expert actions of {covered}, a 20-step training "
        "(fp32, and bf16), its closed-loop episodes, and the same episodes guided by the expert, "
        "as sha256 hashes "
        "(`<commit>.json`).\n\n" + "\n".join(lines) + "\n"
    )


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
