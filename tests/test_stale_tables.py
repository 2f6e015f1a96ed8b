"""No results table describes code that has changed since its records were made.

A study's episodes depend on the chapters and tasks/ (compared with `git diff` between the records' commit and
HEAD) and on the commands its tool gives them (compared with the commands the records name: the tool's plan at
HEAD must ask for the same evaluations, flag for flag; output paths aside). A study whose records predate a
change may state, in results/<study>/same_episodes.json (its report prints it), a later commit whose code
gives byte-identical episodes (tools/dump.py); the diff then starts there. A commit this clone lacks fails
with its name: CI clones with the full history, and a table whose code cannot be compared is not a table to
trust."""

import collections
import glob
import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import experiments  # noqa: E402
import hook_study  # noqa: E402
import pnp_study  # noqa: E402
import provenance  # noqa: E402
import recipes  # noqa: E402
import runner  # noqa: E402
import sort_study  # noqa: E402

STUDIES = {
    "demo": lambda: experiments.plan("demo", 50, [0]),
    "paper": lambda: experiments.plan("paper", 50, [0, 1, 2]),
    "sort": lambda: runner.plan(sort_study.SORT),
    "hook": lambda: runner.plan(hook_study.HOOK),
    "pnp_paper": lambda: runner.plan(pnp_study.PNP),
    "sort_recipes": lambda: sum(recipes.plans(sort_study.SORT), []),  # the grid, then the final phase
    "hook_recipes": lambda: sum(recipes.plans(hook_study.HOOK), []),
}
OUTPUTS = ("--policy", "--gif", "--gif-episodes")  # where a job reads or writes, not what its episodes are


def episode_flags(command):
    """A 05_rollout.py command without its file paths: the flags that decide the episodes."""
    words = list(command[command.index("05_rollout.py") + 1 :])
    for flag in OUTPUTS:
        while flag in words:
            at = words.index(flag)
            del words[at : at + 2]
    return tuple(words)


@pytest.mark.parametrize("study", sorted(STUDIES))
def test_no_study_table_is_stale(study, monkeypatch):
    monkeypatch.chdir(ROOT)  # a plan names its records by paths from the repository's root
    folders = [os.path.join("results", study, "records"), os.path.join("results", study, "grid", "records")]
    records = [json.load(open(p)) for f in folders for p in sorted(glob.glob(os.path.join(f, "*.json")))]
    if not records:
        pytest.skip(f"results/{study}/ has no records yet")
    commits = [provenance.commit_of(r) for r in records]
    assert None not in commits, "every record names its commit"
    statement = provenance.same_episodes(os.path.join(ROOT, "results", study))
    if statement and "superseded" in statement:  # older code, and the report says so where a reader starts
        at = statement["superseded"]["at"]
        current = not provenance.stale(commits, None)
        assert not current, f"results/{study} is marked superseded, but its code is current"
        ancestor = subprocess.run(["git", "-C", ROOT, "merge-base", "--is-ancestor", at, "HEAD"])
        assert ancestor.returncode == 0, f"results/{study}: the superseding commit {at[:10]} is not in HEAD"
        with open(os.path.join(ROOT, "results", study, "RESULTS.md")) as f:
            opening = "".join(f.readlines()[:12])
        assert provenance.statement_line(statement) in opening, f"results/{study}/RESULTS.md hides the notice"
        return
    if statement:  # a statement holds only where a committed dump, or unchanged code, vouches for each link
        assert not provenance.unvouched_links(statement), provenance.unvouched_links(statement)
    changed = provenance.stale(commits, statement)
    assert not changed, (
        f"results/{study}: the chapters or tasks/ changed since the records' commit: {changed}; "
        "rerun the study, or show with tools/dump.py that the episodes are the same and name that "
        f"commit in results/{study}/same_episodes.json"
    )
    planned = sorted(episode_flags(job["command"]) for job in STUDIES[study]() if job["kind"] == "eval")
    recorded = sorted(episode_flags(r["provenance"]["command"]) for r in records)
    if len(recorded) < len(planned):  # a study still running in parts: what it has ran as the tool plans
        extra = collections.Counter(recorded) - collections.Counter(planned)
        assert not extra, f"results/{study}: records of evaluations the tool no longer plans: {extra}"
    else:
        assert recorded == planned, (
            f"results/{study}: the tool now plans other evaluations than its records ran"
        )


def git(folder, *args):
    return subprocess.run(
        ["git", "-C", str(folder), *args], capture_output=True, text=True, check=True
    ).stdout.strip()


def test_a_chapter_changed_after_the_records_makes_the_table_stale(tmp_path):
    """In a scratch repository: records at one commit, then a chapter edited. The check names the chapter; a
    statement naming the later commit (as a dump would justify) clears it; a tool or a test edited clears
    nothing it should not, and an unknown commit fails by name."""
    git(tmp_path, "init", "-q")
    git(tmp_path, "config", "user.email", "t@t")
    git(tmp_path, "config", "user.name", "t")
    (tmp_path / "05_rollout.py").write_text("STEPS = 120\n")
    (tmp_path / "tasks").mkdir()
    (tmp_path / "tasks" / "pick.py").write_text("SPLITS = ('id',)\n")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "records made here")
    recorded = git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_x.py").write_text("def test(): pass\n")  # not on a study's path
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "a test")
    assert provenance.stale([recorded], root=str(tmp_path)) == {}
    (tmp_path / "05_rollout.py").write_text("STEPS = 150\n")
    git(tmp_path, "commit", "-qam", "the chapter changes")
    changed = git(tmp_path, "rev-parse", "HEAD")
    assert provenance.stale([recorded], root=str(tmp_path)) == {recorded: ["05_rollout.py"]}
    statement = dict(
        records=recorded[:7], same_as=changed, why="a dump at the later commit is byte-identical"
    )
    assert provenance.stale([recorded], statement, root=str(tmp_path)) == {}
    (tmp_path / "tasks" / "pick.py").write_text("SPLITS = ('id', 'ood')\n")
    git(tmp_path, "commit", "-qam", "a task changes after the dump")
    assert provenance.stale([recorded], statement, root=str(tmp_path)) == {recorded: ["tasks/pick.py"]}
    with pytest.raises(provenance.MixedCommits, match="f" * 10):
        provenance.stale(["f" * 40], root=str(tmp_path))


def test_a_statement_holds_only_where_a_dump_or_unchanged_code_vouches_for_each_link(tmp_path):
    """A same_episodes.json statement is not taken on its word: each link of its chain needs a committed dump
    saying "identical", or chapters and tasks/ unchanged between the link's two commits."""
    git(tmp_path, "init", "-q")
    git(tmp_path, "config", "user.email", "t@t")
    git(tmp_path, "config", "user.name", "t")
    (tmp_path / "05_rollout.py").write_text("STEPS = 120\n")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "records made here")
    recorded = git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "README.md").write_text("words\n")  # not on a study's path: this link needs no dump
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "a readme")
    middle = git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "05_rollout.py").write_text("STEPS = 120  # the same episodes, a comment more\n")
    git(tmp_path, "commit", "-qam", "a chapter edited")
    later = git(tmp_path, "rev-parse", "HEAD")
    statement = dict(records=recorded, same_as=later, chain=[recorded, middle, later], why="a dump shows it")
    problems = provenance.unvouched_links(statement, root=str(tmp_path))
    assert len(problems) == 1 and problems[0].startswith(f"{middle[:10]} -> {later[:10]}")
    dump = tmp_path / "results" / "dump" / "x"
    dump.mkdir(parents=True)
    (dump / "RESULTS.md").write_text(f"`{middle[:10]}` against `{later[:10]}`: identical.\n")
    assert provenance.unvouched_links(statement, root=str(tmp_path)) == []
    (dump / "RESULTS.md").write_text(f"`{middle[:10]}` against `{later[:10]}`: 3 of 90 items differ: `/x`.\n")
    assert provenance.unvouched_links(statement, root=str(tmp_path)) != []
    assert provenance.unvouched_links(dict(statement, chain=[middle, later]), root=str(tmp_path))
