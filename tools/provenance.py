"""tools/provenance.py: which code a set of records came from, and whether they may share one table.

Every record that 05_rollout.py writes names its commit (`provenance.commit`, with a `dirty` flag when a .py
file differed from it). A report prints the commits its records come from, and refuses to put records of
different commits in one table unless the code they ran is the same at those commits: the chapters, tasks/
and the tool that ran them (checked with `git diff`). So other work can land while a long study runs, and a table never
silently mixes two versions of the method. `allow_mixed=True` (the reports' `--mix-commits`) puts them in
one table anyway, and the header says so.
"""
import json
import os
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CODE = ("[0-9][0-9]_*.py", "tasks")  # what a record's numbers depend on, with the tool that ran it (not tests, docs)


class MixedCommits(Exception):
    """Records of different code in one table: the message says which commits and how to proceed."""


def commit_of(record):
    """A record's commit, or None for a record written before records named their commit."""
    return (record.get("provenance") or {}).get("commit")


def same_code(commit_a, commit_b, tool, root=ROOT):
    """True when the chapters, tasks/ and the tool are identical at the two commits (`git diff --quiet`)."""
    if commit_a == commit_b:
        return True
    done = subprocess.run(["git", "-C", root, "diff", "--quiet", commit_a, commit_b, "--", *CODE, tool],
                          capture_output=True, text=True)
    if done.returncode > 1:  # 1 = they differ; more = git could not compare (an unknown commit, say)
        raise MixedCommits(f"cannot compare commits {commit_a[:10]} and {commit_b[:10]}: {done.stderr.strip()}")
    return done.returncode == 0


def header(records, tool, allow_mixed=False, root=ROOT):
    """The lines a report opens with: the commits of its records (short hashes, with counts), records that name
    none, dirty trees. Raises MixedCommits when two commits ran different code, unless allow_mixed."""
    counts = {}
    for record in records:
        counts[commit_of(record)] = counts.get(commit_of(record), 0) + 1
    named = sorted(c for c in counts if c)
    lines = []
    if named:
        lines.append("Records from commit" + ("s " if len(named) > 1 else " ") + ", ".join(
            f"`{c[:10]}` ({counts[c]} records)" for c in named) + ".")
    if None in counts:
        lines.append(f"{counts[None]} records name no commit: they were written before records kept their provenance.")
    dirty = sum(1 for r in records if (r.get("provenance") or {}).get("dirty"))
    if dirty:
        lines.append(f"{dirty} records ran with uncommitted changes to .py files (`dirty`).")
    differing = [(a, b) for i, a in enumerate(named) for b in named[i + 1:] if not same_code(a, b, tool, root)]
    if differing and not allow_mixed:
        a, b = differing[0]
        raise MixedCommits(f"records of commits {a[:10]} and {b[:10]} ran different code (the chapters, tasks/ "
                           f"or {tool} differ); rerun the older cells, or pass --mix-commits to put them in one table marked")
    if differing:
        lines.append("**Mixed code**: " + "; ".join(f"`{a[:10]}` and `{b[:10]}` differ" for a, b in differing)
                     + " (put in one table on request, `--mix-commits`).")
    elif len(named) > 1:
        lines.append(f"The chapters, tasks/ and {tool} are the same at these commits (`git diff`), so their "
                     "records share one table.")
    return lines


def run_minutes(minutes, path):
    """A study's wall time, summed over the invocations that ran jobs (an interrupted run resumes) in `path`."""
    total = 0.0
    if os.path.exists(path):
        with open(path) as f:
            total = json.load(f)["wall_minutes"]
    if minutes > 0.1:  # a --report, or a run that found every job done, adds nothing
        total += minutes
        with open(path, "w") as f:
            json.dump({"wall_minutes": round(total, 1)}, f)
    return total or None


def kept_train_stats(path):
    """{checkpoint name: {"train_minutes", "samples_per_s"}} as a study keeps them in results/ (see keep_train_stats)."""
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def keep_train_stats(runs, names, path):
    """Each named checkpoint's training time and speed, from runs/<name>/train_stats.json where the training has
    finished, added to what `path` (in results/) already keeps: runs/ is not committed, and a report must be
    regenerated from what is. -> kept_train_stats(path)."""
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
