"""README.md and docs/ cannot rot: every `python ...` line of their bash blocks runs (in order, outputs
redirected to a temporary folder, tiny budgets appended: later flags override earlier ones), every link
and image path exists, the README keeps its outline and its length, the parameter count it quotes is the
one `python 03_policy.py` prints, and its results tables say what the results files say. `make` lines are what
CI itself runs; `torchrun` is covered by the DDP test in test_train.py."""

import glob
import os
import re
import shlex
import subprocess
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import hook_study  # noqa: E402
import sort_study  # noqa: E402

README = os.path.join(ROOT, "README.md")
DOCS = sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
MAX_README_LINES = 300  # one page to read: the details live in docs/ and results/<study>/RESULTS.md
OUTLINE = (
    "What VP-VLA is",
    "Quickstart",
    "Reading guide",
    "The world and its tasks",
    "How this small version differs from the paper",
    "Results at a glance",
    "The studies and their cost",
    "Scaling up",
)
# Wording about the project's past: a reader of the repository has none of that context.
HISTORY = re.compile(r"(this|last|previous) round|issue\s[0-9]|the speed\sissue|the old\scheck", re.I)

TINY = {  # what each command gets appended: seconds instead of minutes, same code paths
    "00_world.py": ["--steps", "2"],
    "-m": ["--episodes", "1"],  # python -m tasks: one expert episode
    "03_policy.py": ["--latency-calls", "5"],
    "04_train.py": ["--demos", "one_step=1,pick=1", "--steps", "2", "--log-every", "1"],
    "05_rollout.py": ["--episodes", "1"],
    "tools/train_ab.py": ["--rounds", "1", "--steps", "1", "--batch", "4"],
}


def read(path):
    with open(path) as f:
        return f.read()


def commands(path):
    blocks = re.findall(r"```bash\n(.*?)```", read(path), flags=re.S)
    return [
        line.strip() for block in blocks for line in block.splitlines() if line.strip().startswith("python ")
    ]


def link_targets(text):
    """Paths of markdown links and images, without web addresses and #anchors."""
    targets = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text)
    return [t.split("#")[0] for t in targets if not re.match(r"[a-z]+://|mailto:|#", t)]


def run_commands(lines, tmp_path):
    """Run each line as the README's reader would, small; returns {script: stdout}."""
    env = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", MPLBACKEND="Agg")
    outputs = {}
    for line in lines:
        args = shlex.split(line.split(" #")[0])[1:]
        args = [
            a.replace("runs/", f"{tmp_path}/runs/").replace("data/demos", f"{tmp_path}/demos") for a in args
        ]
        args = [ROOT if a == "../vp-vla-before" else a for a in args]  # the A/B's other checkout: this one
        extra = list(TINY.get(args[0], []))
        if args[0] == "04_train.py":
            extra += ["--demos-dir", f"{tmp_path}/demos"]
        proc = subprocess.run(
            [sys.executable, *args, *extra], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
        )
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-2000:]}"
        outputs[args[0]] = proc.stdout
    return outputs


def test_readme_is_one_page_in_the_outline_order():
    text = read(README)
    assert len(text.splitlines()) <= MAX_README_LINES
    headings = [h.strip() for h in re.findall(r"^## (.+)$", text, flags=re.M)]
    assert [h for h in headings if h in OUTLINE] == list(OUTLINE), headings
    assert "make demo" in text and "make test" in text and "results/demo/RESULTS.md" in text


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: os.path.relpath(p, ROOT))
def test_every_link_and_image_exists(path):
    targets = link_targets(read(path))
    assert targets or path != README
    missing = [t for t in targets if not os.path.exists(os.path.join(os.path.dirname(path), t))]
    assert not missing, f"{os.path.relpath(path, ROOT)} links to missing paths: {missing}"


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: os.path.relpath(p, ROOT))
def test_no_wording_about_the_projects_past(path):
    hits = [line for line in read(path).splitlines() if HISTORY.search(line)]
    assert not hits, hits


@pytest.mark.slow
def test_every_readme_and_docs_command_runs(tmp_path):
    lines = commands(README)
    assert len(lines) >= 6
    outputs = run_commands(lines + [line for doc in DOCS for line in commands(doc)], tmp_path)
    # the parameter count is quoted once, from what the chapter itself prints
    printed = re.search(r"parameters: ([\d,]+)", outputs["03_policy.py"]).group(1)
    assert f"{printed} parameters" in read(README)


def names(text):
    """'no prompt and w/o decomposition' or 'a, b and c' -> the set of names."""
    return {n.strip() for n in re.split(r",| and ", text) if n.strip()}


def percentages(cells):
    """'100 [93, 100]' or '48 / 91' cells -> [100] / [48, 91]: the rates, without their intervals."""
    return [int(v) for cell in cells for v in re.findall(r"\d+", re.sub(r"\[[^\]]*\]", "", cell))]


def table_rows(text, heading):
    """{label: [cells]} of the first table after `heading`, without its header row; a label's first row."""
    lines = text.split(heading, 1)[1].splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = {}
    for line in lines[first + 2 :]:  # past the header and its |---| line
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows.setdefault(cells[0], cells[1:])  # the first row of a label: training seed 0
    return rows


def check_verdict_section(readme, heading, results):
    """A README section whose table is the verdict table of a results file: the same rows, the sentence that
    reads the verdicts out loud, and the cells measured if the study is still running."""
    report = read(os.path.join(ROOT, "results", results, "RESULTS.md"))
    verdicts = table_rows(report, "## Each variant against full")
    ours = table_rows(readme, heading)
    assert {label for label in ours if not label.startswith("*")} == set(verdicts), heading
    for label, cells in verdicts.items():
        assert ours[label] == cells, (heading, label)
    section = " ".join(readme.split(heading, 1)[1].split("\n#", 1)[0].split())
    said = re.search(
        r'the verdict is "full better" against: (.*?)\.(?: "Full worse" against: (.*?)\.)? Not resolved: '
        r"(.*?) \(",
        section,
    )
    assert said, (
        f"{heading}: the sentence that reads the verdicts out loud was reworded: say here what it says"
    )
    short = {label: label.split(" (")[0] for label in verdicts}  # "no prompt (QwenOFT-style baseline)"
    assert names(said[1]) == {short[label] for label, c in verdicts.items() if c[-2] == "full better"}
    # a variant that beats full is named in a clause of its own, and only then is the clause there
    assert names(said[2] or "") == {
        short[label] for label, c in verdicts.items() if c[-2] == f"{short[label]} better"
    }
    assert names(said[3]) == {
        short[label] for label, c in verdicts.items() if c[-2].startswith("not resolved")
    }
    measured = re.search(r"(\d+) of (\d+) cells measured", report).groups()
    in_progress = re.search(r"in progress \((\d+) of (\d+) cells\)", section)
    assert (in_progress is None and measured[0] == measured[1]) or in_progress.groups() == measured, heading
    commit = re.search(r"Records from commit `([0-9a-f]{7})", report).group(1)
    assert re.search(rf"[Rr]ecords from commit `{commit}`", section), f"{heading}: not the records' commit"


def check_recipe_section(readme, heading, study, labels):
    """A README section of make <task>-recipes: each arm's chosen recipe (and its id rate on the grid), then
    the final table, one row per arm (its rates, the paper's, and the all-cells verdict against full), as
    results/<task>_recipes/RESULTS.md has them; "in progress" while the final phase runs."""
    report = read(os.path.join(ROOT, "results", f"{study}_recipes", "RESULTS.md"))
    body = readme.split(heading, 1)[1].split("\n#", 1)[0]
    section = " ".join(body.split())
    grid = table_rows(report, "## The grid")
    header = next(line for line in report.split("## The grid", 1)[1].splitlines() if line.startswith("|"))
    columns = [c.strip() for c in header.strip().strip("|").split("|")][1:]  # past the recipe's name
    for arm, recipe in re.findall(r"^- (\w+): \*\*([\w.]+)\*\*", report, flags=re.M):
        rate = re.search(r"\((\d+%)\)", grid[recipe][columns.index(f"{arm}: id")]).group(1)
        assert f"`{recipe}` ({rate} on `id`" in section, (heading, arm, recipe, rate)
    final = table_rows(report, "## The chosen recipes on every cell")
    verdicts = {}
    for line in report.split("## The chosen recipes on every cell", 1)[1].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[1] == "all cells":
            verdicts[cells[0]] = [cells[3], cells[5]]  # the difference [95% interval], the verdict
    ours = table_rows(readme, heading)
    assert set(ours) == {labels[arm] for arm in final}, heading
    for arm, cells in final.items():
        assert ours[labels[arm]] == [*cells, *verdicts.get(arm, ["-", "-"])], (heading, arm)
    measured = re.search(r"(\d+) of (\d+) final cells measured", report).groups()
    in_progress = re.search(r"in progress \((\d+) of (\d+) final cells\)", section)
    assert (in_progress is None and measured[0] == measured[1]) or in_progress.groups() == measured, heading
    commit = re.search(r"Records from commit `([0-9a-f]{7})", report).group(1)
    assert re.search(rf"[Rr]ecords from commit `{commit}`", section), f"{heading}: not the records' commit"
    # an interval the prose quotes is one of the report's verdicts
    prose = " ".join(line for line in body.splitlines() if "|" not in line)
    for quoted in re.findall(r"[+-]\d+\.\d \[[+-]\d+\.\d, [+-]\d+\.\d\]", prose):
        assert f"| {quoted} |" in report, (heading, quoted)


def test_results_at_a_glance_are_copied_from_the_results_files():
    """The README's tables of make paper-pnp, make hook-recipes and make sort-recipes, and docs/results.md's
    of make paper, say what their results files say (which test_results_files.py regenerates from them)."""
    readme = read(README)
    check_verdict_section(readme, "### `make paper-pnp`", "pnp_paper")
    easy = read(os.path.join(ROOT, "docs", "results.md"))
    check_verdict_section(easy, "## `make paper`", "paper")
    # the README's pointer to it gives the prompt variants' range of means, as that table has them
    prompt_forms = sorted(
        float(cells[0].split()[0])
        for label, cells in table_rows(easy, "## `make paper`").items()
        if not label.startswith(("no prompt", "w/o decomposition"))
    )
    pointer = " ".join(readme.split("### `make paper`:", 1)[1].split("\n#", 1)[0].split())
    assert f"sits at {prompt_forms[0]:.0f}-{prompt_forms[-1]:.0f}%" in pointer, pointer
    check_recipe_section(readme, "### `make hook-recipes`", "hook", hook_study.LABELS)
    check_recipe_section(readme, "### `make sort-recipes`", "sort", sort_study.LABELS)


def test_the_demo_table_is_copied_from_results_demo_and_names_its_commit_and_cpu():
    """Once `make demo` has committed its records to results/demo/, the README's demo table is that report's
    rates, and the sentence above it names the records' commit and the machine the report names."""
    source = os.path.join(ROOT, "results", "demo", "RESULTS.md")
    records = glob.glob(os.path.join(ROOT, "results", "demo", "records", "*.json"))
    if not records:
        pytest.skip(
            "results/demo/ has no records yet: the README's demo table is checked once `make demo` has "
            "written them"
        )
    report, readme = read(source), read(README)
    section = readme.split("## Quickstart", 1)[1].split("## Reading guide", 1)[0]
    ours = table_rows(section, "run's results")
    theirs = table_rows(report, "Success rate over 50 seeded episodes per cell")
    for label, source_label in (
        ("VP-VLA (full)", "VP-VLA (full)"),
        ("no prompt (baseline)", "no prompt (QwenOFT-style baseline)"),
    ):
        assert percentages(ours[label]) == percentages(theirs[source_label][1:]), label
    commit = re.search(r"Records from commits? `([0-9a-f]{7})", report).group(1)
    machine = re.search(r"^Machine: (.*?) \(", report, re.M).group(1)
    assert f"`{commit}" in section and machine in section, (commit, machine)
