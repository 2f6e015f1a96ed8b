"""tools/provenance.py: where a record came from, which code a set of records came from, and whether a table
of them still describes the current code.

Every record that 05_rollout.py writes names its commit (`provenance.commit`, with a `dirty` flag when a .py
file differed from it), its command, seeds and checkpoint. The job runner (runner.finish) adds what only
the study knows: the machine (CPU model, torch's capability, AMX), a timestamp, and the training run's commit,
wall time, threads, precision actually used and the sha256 of its checkpoint and demo set (complete_training,
complete_evaluation).

A report prints the commits its records come from and the machine, and refuses to put records of different
commits in one table unless the code they ran is the same at those commits: the chapters, tasks/ and the tool
that ran them (checked with `git diff`). `allow_mixed=True` (the reports' `--mix-commits`) puts them in one
table anyway, and the header says so. `stale` says whether the chapters or tasks/ changed between the records'
commit and HEAD (tests/test_stale_tables.py), unless the study's same_episodes.json names a later commit whose
code gives byte-identical episodes (tools/dump.py).
"""

import datetime
import glob
import hashlib
import importlib
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What a record's numbers depend on, with the tool that ran it (not tests, docs): the chapters, tasks/ and
# support/, whose plumbing the chapters run (the bf16 choice, the demo locks, the annotation cache).
CODE = ("[0-9][0-9]_*.py", "tasks", "support")


class MixedCommits(Exception):
    """Records of different code in one table: the message says which commits and how to proceed."""


# --- What a record keeps beyond 05_rollout.py's own provenance -----------------------------------------
def machine():
    """The CPU model, torch's CPU capability and whether the CPU has AMX tiles (bf16 training is fast only
    there)."""
    import torch

    model = platform.processor() or platform.machine()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        model = names[0] if names else model
    return dict(
        cpu=model,
        capability=torch.backends.cpu.get_cpu_capability(),
        amx=bool(torch.cpu._is_amx_tile_supported()),
        cores=os.cpu_count(),
    )


def machine_text(found):
    """'AMD EPYC (AVX512, no AMX)' from machine(), or from a record that kept only torch's capability."""
    if not found.get("cpu"):
        return (
            f"a CPU with torch capability {found.get('capability', 'unknown')} (model and AMX not recorded)"
        )
    return f"{found['cpu']} ({found['capability']}, {'AMX' if found['amx'] else 'no AMX'})"


def now():
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def git(*args, root=ROOT, check=False):
    """`git -C root ...` -> its CompletedProcess (output as text); a non-zero exit raises only with check."""
    return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, check=check)


def commit_id(name, root=ROOT):
    """The full hash of commit `name` (HEAD, a short hash), or None when this clone lacks it (a shallow clone
    lacks old commits)."""
    return git("rev-parse", "--verify", "--quiet", f"{name}^{{commit}}", root=root).stdout.strip() or None


def sha256_file(path):
    """The file's sha256, as `sha256sum` prints it."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def sha256_files(paths):
    """One sha256 for a set of files: of the lines "<sha256>  <name>" in the order given (`sha256sum` of
    each)."""
    lines = "".join(f"{sha256_file(p)}  {os.path.basename(p)}\n" for p in paths)
    return hashlib.sha256(lines.encode()).hexdigest()


def complete_training(record, checkpoint, threads):
    """A finished training's train_done.json record, completed: the precision its policy actually trains in on
    this machine (03_policy resolves `auto` when the policy is built), the checkpoint's and the demo set's
    sha256, the threads, the machine and a timestamp."""
    sys.path.insert(0, ROOT)
    policy_lib, train_lib = importlib.import_module("03_policy"), importlib.import_module("04_train")
    try:
        policy, extra = policy_lib.load_checkpoint(checkpoint)
    except policy_lib.CheckpointError as error:  # its evaluations will fail on it too; the record says why
        return dict(record, threads=threads, machine=machine(), finished=now(), checkpoint_error=str(error))
    config = train_lib.Config(
        **{k: v for k, v in extra["train_config"].items() if k in train_lib.Config.__dataclass_fields__}
    )
    demos = [
        p
        for _, count, folder, _ in train_lib.demo_families(config)
        for p in sorted(glob.glob(os.path.join(folder, "episode_*.npz")))[:count]
    ]
    return dict(
        record,
        precision="bf16" if policy.bf16 else "fp32",
        threads=threads,
        machine=machine(),
        finished=now(),
        checkpoint_sha256=sha256_file(checkpoint),
        demo_files=len(demos),
        demo_set_sha256=sha256_files(demos),
    )


def complete_evaluation(record, training_path):
    """An evaluation record, completed: the machine, a timestamp, the sha256 of the checkpoint it ran (which
    must be the one its training wrote) and that training's record (train_done.json)."""
    source = record.setdefault("provenance", {})
    source.update(machine=machine(), finished=now())
    if training_path and os.path.exists(training_path):
        with open(training_path) as f:
            source["training"] = json.load(f)
        command = source.get("command") or []
        if "--policy" in command[:-1]:
            source["checkpoint_sha256"] = sha256_file(command[command.index("--policy") + 1])
    return record


def training_text(records):
    """'training precision fp32, 1 thread' from the records' training provenance, or what is missing."""
    trainings = [(r.get("provenance") or {}).get("training") for r in records]
    kinds = sorted({(t.get("precision"), t.get("threads")) for t in trainings if t})
    if not kinds:
        said = sorted(
            {str(((r.get("provenance") or {}).get("checkpoint") or {}).get("precision")) for r in records}
        )
        return (
            f"training precision `{'/'.join(said)}` as configured "
            "(the precision it resolved to was not recorded)"
        )
    return "training precision " + "; ".join(f"{p}, {t} thread{'s' * (str(t) != '1')}" for p, t in kinds)


# A study's rule names its demos one field per family (demos = one-step, pick_demos -1 = as many as demos), as
# do the train_config of older checkpoints; 04_train.py takes one --demos TASK=COUNT,... flag. Both spellings
# mean one mix of demos, so a rule and a record are compared, and a command is built, by the mix.
FAMILY_FIELDS = {
    "pick_demos": "pick",
    "two_step_demos": "two_step",
    "grid_demos": "grid",
    "sort_demos": "sort",
    "hook_demos": "hook",
}


def demo_mix(budget):
    """{task: count} of the demos a budget (a rule's, or a checkpoint's train_config) trains on."""
    if isinstance(budget.get("demos"), str):
        pairs = (item.split("=") for item in budget["demos"].split(",") if item.strip())
        mix = {name.strip(): int(count) for name, count in pairs}
    else:
        mix = {"one_step": budget.get("demos", 200)}
        for field, task in FAMILY_FIELDS.items():
            count = budget.get(field, -1 if field == "pick_demos" else 0)
            mix[task] = mix["one_step"] if count == -1 else count
    return {task: count for task, count in mix.items() if count > 0}


def train_flags(budget):
    """A rule's budget as 04_train.py flags, every value spelled out so each command shows the whole rule."""
    rest = {k: v for k, v in budget.items() if k != "demos" and k not in FAMILY_FIELDS}
    mix = ",".join(f"{task}={count}" for task, count in demo_mix(budget).items())
    return ["--demos", mix, *[w for k, v in rest.items() for w in (f"--{k.replace('_', '-')}", str(v))]]


def rule_problems(records, rule, extra=None):
    """Records whose checkpoint was trained (budget, training seed) or whose scenes were drawn (evaluation
    seed, episodes) otherwise than `rule` says; `extra(key, record)` -> what else a study checks. Keys end in
    (..., training seed, cell); rule["episodes"] is a count, or a count per cell."""
    problems = []
    for key, record in sorted(records.items()):
        seed, cell = key[-2], key[-1]
        source = record.get("provenance") or {}
        config = (source.get("checkpoint") or {}).get("train_config") or {}
        plain = {k: v for k, v in rule["budget"].items() if k != "demos" and k not in FAMILY_FIELDS}
        changed = [f"{k} {config.get(k)}" for k, v in {**plain, "seed": seed}.items() if config.get(k) != v]
        if demo_mix(config) != demo_mix(rule["budget"]):
            changed.append(f"demos {demo_mix(config)}")
        if seed not in rule["training_seeds"]:
            changed.append(f"training seed {seed} is not one of the rule's")
        episodes = rule["episodes"] if isinstance(rule["episodes"], int) else rule["episodes"].get(cell)
        if source.get("eval_seed") != rule["eval_seed"] or record.get("episodes") != episodes:
            changed.append(f"eval seed {source.get('eval_seed')} / {record.get('episodes')} episodes")
        changed += extra(key, record) if extra else []
        if changed:
            problems.append(f"{'/'.join(map(str, key))}: {', '.join(changed)}")
    return problems


def commit_of(record):
    """A record's commit, or None for a record written before records named their commit."""
    return (record.get("provenance") or {}).get("commit")


def same_code(commit_a, commit_b, tool, root=ROOT):
    """True when the chapters, tasks/ and the tool are identical at the two commits (`git diff --quiet`)."""
    if commit_a == commit_b:
        return True
    done = git("diff", "--quiet", commit_a, commit_b, "--", *CODE, tool, root=root)
    if done.returncode > 1:  # 1 = they differ; more = git could not compare (an unknown commit, say)
        raise MixedCommits(
            f"cannot compare commits {commit_a[:10]} and {commit_b[:10]}: {done.stderr.strip()}"
        )
    return done.returncode == 0


def header(records, tool, allow_mixed=False, root=ROOT, statement=None):
    """The lines a report opens with: the commits of its records (short hashes, with counts), records that
    name none, dirty trees, the machine, and the study's same-episodes statement. Raises MixedCommits when two
    commits ran different code, unless allow_mixed."""
    counts = {}
    for record in records:
        counts[commit_of(record)] = counts.get(commit_of(record), 0) + 1
    named = sorted(c for c in counts if c)
    lines = []
    if named:
        lines.append(
            "Records from commit"
            + ("s " if len(named) > 1 else " ")
            + ", ".join(f"`{c[:10]}` ({counts[c]} records)" for c in named)
            + "."
        )
    if None in counts:
        lines.append(
            f"{counts[None]} records name no commit: they were written before records kept their provenance."
        )
    dirty = sum(1 for r in records if (r.get("provenance") or {}).get("dirty"))
    if dirty:
        lines.append(f"{dirty} records ran with uncommitted changes to .py files (`dirty`).")
    machines = sorted(
        {
            machine_text(
                (r.get("provenance") or {}).get("machine")
                or dict(capability=(r.get("provenance") or {}).get("cpu_capability"))
            )
            for r in records
        }
    )
    if machines:
        lines.append(f"Machine: {'; '.join(machines)}; {training_text(records)}.")
    if statement:
        lines.append(statement_line(statement))
    differing = [
        (a, b) for i, a in enumerate(named) for b in named[i + 1 :] if not same_code(a, b, tool, root)
    ]
    if differing and not allow_mixed:
        a, b = differing[0]
        raise MixedCommits(
            f"records of commits {a[:10]} and {b[:10]} ran different code (the chapters, tasks/ "
            f"or {tool} differ); rerun the older cells, or pass --mix-commits to put them in one table marked"
        )
    if differing:
        lines.append(
            "**Mixed code**: "
            + "; ".join(f"`{a[:10]}` and `{b[:10]}` differ" for a, b in differing)
            + " (put in one table on request, `--mix-commits`)."
        )
    elif len(named) > 1:
        lines.append(
            f"The chapters, tasks/ and {tool} are the same at these commits (`git diff`), so their "
            "records share one table."
        )
    return lines


# --- Stale tables: the records' code against HEAD --------------------------------------------------------
def same_episodes(folder):
    """A study's statement that a later commit gives the same episodes as its records' commit, or None:
    <folder>/same_episodes.json = {"records": commit, "same_as": later commit, "why": "..."}."""
    path = os.path.join(folder, "same_episodes.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def unvouched_links(statement, root=ROOT):
    """The links of a statement's chain (records' commit -> ... -> same_as) that nothing vouches for ->
    [text]. A link is vouched for by a committed dump comparison (tools/dump.py's RESULTS.md under
    results/dump/ saying the two commits give identical episodes) or by chapters and tasks/ that do not differ
    between its commits."""
    chain = statement.get("chain") or [statement["records"], statement["same_as"]]
    if not (
        statement["records"].startswith(chain[0][:10]) and statement["same_as"].startswith(chain[-1][:10])
    ):
        return [f"the chain {chain} does not run from the records' commit to same_as"]
    said = ""
    for path in glob.glob(os.path.join(root, "results", "dump", "**", "RESULTS.md"), recursive=True):
        with open(path) as f:
            said += f.read()
    problems = []
    for a, b in zip(chain, chain[1:]):
        if f"`{a[:10]}` against `{b[:10]}`: identical." in said:
            continue
        if git("diff", "--quiet", a, b, "--", *CODE, root=root).returncode:
            problems.append(
                f"{a[:10]} -> {b[:10]}: no dump says their episodes are identical, and the code differs"
            )
    return problems


def statement_line(statement):
    """The report's line for a same_episodes.json statement; a superseded study's line says so first."""
    if "superseded" in statement:
        gone = statement["superseded"]
        return f"**Superseded: these records describe the code before `{gone['at'][:10]}`.** {gone['why']}"
    return (
        f"The code at `{statement['same_as'][:10]}` gives the same episodes "
        f"as at `{statement['records'][:10]}`: "
        f"{statement['why']}"
    )


def stale(commits, statement=None, root=ROOT):
    """The files of the chapters and tasks/ that differ between each records' commit and the checkout (HEAD
    and any uncommitted edit) -> {commit: [paths]}, empty when every table is current. A statement
    (same_episodes) moves the comparison of its records' commit to its later commit. Raises MixedCommits,
    naming the commit, when this clone lacks one (a shallow clone)."""
    found = {}
    for commit in sorted(set(commits)):
        start = statement["same_as"] if statement and commit.startswith(statement["records"]) else commit
        for name in (commit, start):
            if commit_id(name, root) is None:
                raise MixedCommits(
                    f"commit {name[:10]} is not in this clone (git fetch --unshallow): cannot tell "
                    "whether the code changed since"
                )
        done = git("diff", "--name-only", start, "--", *CODE, root=root, check=True)  # to the working tree
        if done.stdout.split():
            found[commit] = done.stdout.split()
    return found


def run_minutes(minutes, path):
    """A study's wall time, summed over the invocations that ran jobs (an interrupted run resumes) in
    `path`."""
    total = 0.0
    if os.path.exists(path):
        with open(path) as f:
            total = json.load(f)["wall_minutes"]
    if minutes > 0.1:  # a --report, or a run that found every job done, adds nothing
        total += minutes
        with open(path, "w") as f:
            json.dump({"wall_minutes": round(total, 1)}, f)
    return total or None


def busy_minutes(records):
    """The wall time in which at least one of the records' jobs ran: the union of each evaluation's
    interval and its training's (`finished` minus `wall_s`), in minutes. The time of a study whose parts
    were killed before run.json kept it; a training resumed from a checkpoint counts from its last start."""
    parse = lambda text: datetime.datetime.strptime(text, "%Y-%m-%d %H:%M:%S UTC").timestamp()
    intervals = set()
    for record in records:
        for job in (record, record["provenance"].get("training") or {}):
            finished = job.get("finished") or job.get("provenance", {}).get("finished")
            if finished and job.get("wall_s"):
                intervals.add((parse(finished) - job["wall_s"], parse(finished)))
    total, reached = 0.0, float("-inf")
    for start, end in sorted(intervals):
        total += max(0.0, end - max(start, reached))
        reached = max(reached, end)
    return total / 60


def kept_train_stats(path):
    """{checkpoint name: {"train_minutes", "samples_per_s"}} as a study keeps them in results/ (see
    keep_train_stats)."""
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def keep_train_stats(runs, names, path):
    """Each named checkpoint's training time and speed, from runs/<name>/train_stats.json where the training
    has finished, added to what `path` (in results/) already keeps: runs/ is not committed, and a report must
    be regenerated from what is. -> kept_train_stats(path)."""
    kept = kept_train_stats(path)
    for name in names:
        if os.path.exists(f"{runs}/{name}/train_stats.json"):
            with open(f"{runs}/{name}/train_stats.json") as f:
                stats = json.load(f)
            kept[name] = {k: stats[k] for k in ("train_minutes", "samples_per_s")}
    if kept:
        with open(path, "w") as f:
            json.dump(kept, f, indent=1, sort_keys=True)
    return kept
