"""Tests of tools/experiments.py, the driver of `make demo` and `make paper`: the dry runs
list the right commands in the right order and run nothing, the reports put values in the right cells and
decide over training seeds, and an interrupted run resumes without redoing finished jobs (fake commands, no
training)."""

import json
import os
import re
import shutil
import subprocess
import sys
import time

import pytest
from conftest import ROOT, load, run_script

sys.path.insert(0, os.path.join(ROOT, "tools"))  # the experiment driver is plumbing, not a chapter
experiments = load("experiments")
runner = load("runner")
provenance = load("provenance")

LINE = re.compile(r"^\[(\d+)/(\d+)\] (done )?(\S+)(.*)$")


def parse_listing(stdout):
    """run_jobs' lines "[i/N] script --flag value ..." -> [(script, {flag: value}, done)]."""
    jobs = []
    for line in stdout.splitlines():
        match = LINE.match(line)
        if not match:
            continue
        words, flags = match.group(5).split(), {}
        for i, word in enumerate(words):
            if word.startswith("--"):  # "--flag value", or a switch such as "--resume"
                has_value = i + 1 < len(words) and not words[i + 1].startswith("--")
                flags[word] = words[i + 1] if has_value else True
        jobs.append((match.group(4), flags, bool(match.group(3))))
    assert jobs and all(
        int(LINE.match(line).group(2)) == len(jobs) for line in stdout.splitlines() if LINE.match(line)
    )
    return jobs


def check_plan(jobs, name, variants, seeds_of, cells, extra=()):
    """Training before every evaluation that needs it; every (variant, seed, cell) evaluated once."""
    trained, evaluated = set(), []
    for script, flags, done in jobs:
        assert not done  # a fresh folder: nothing is finished
        if script == "04_train.py":
            assert flags["--out"] == f"runs/{name}/{flags['--variant']}_s{flags['--seed']}"
            trained.add(flags["--out"] + "/policy.pt")
        else:
            assert script == "05_rollout.py"
            assert flags["--policy"] in trained, f"{flags['--policy']} is evaluated before it is trained"
            assert flags["--episodes"] == "50" and flags["--seed"] == "0"  # fixed evaluation seeds
            variant, seed = re.match(rf"runs/{name}/(\w+)_s(\d+)/policy.pt", flags["--policy"]).groups()
            cell = {
                ("two_step", "id"): "two_step",
                ("grid", "id"): "egg_id",
                ("grid", "ood_cell"): "egg_ood",
            }.get((flags.get("--task"), flags["--split"]), flags["--split"])
            cell = f"pick_{cell}" if flags.get("--task") == "pick" else cell
            evaluated.append((variant, int(seed), cell))
    assert len(evaluated) == len(set(evaluated))
    expected = {(v, s, c) for v in variants for s in seeds_of(v) for c in cells} | set(extra)
    assert set(evaluated) == expected
    assert len(trained) == sum(len(seeds_of(v)) for v in variants)


def test_demo_dry_run_lists_train_then_eval_and_runs_nothing(tmp_path):
    done = run_script(
        os.path.join(ROOT, "tools", "experiments.py"), "demo", "--dry-run", cwd=tmp_path, timeout=60
    )
    assert done.returncode == 0, done.stderr
    jobs = parse_listing(done.stdout)
    assert len(jobs) == 2 * (1 + 6)
    check_plan(
        jobs,
        "demo",
        ("full", "no_prompt"),
        lambda v: [0],
        ("id", "ood_color", "ood_position", "pick_id", "pick_ood_color", "pick_ood_position"),
    )
    assert "two_step" not in done.stdout  # the two-step task belongs to `make paper`
    # both arms at 04_train's 4000 steps: at 1500 (tried, from a fresh clone) the baseline fell to 76%
    # in distribution
    assert not any("--steps" in flags for script, flags, _ in jobs if script == "04_train.py")
    assert os.listdir(tmp_path) == []  # no run folder, no RESULTS.md: nothing ran


@pytest.mark.parametrize(
    "script, name, trained_arms, evaluated_arms", [("sort_study", "SORT", 2, 2), ("hook_study", "HOOK", 2, 3)]
)
def test_a_studys_dry_run_lists_every_training_and_cell_and_runs_nothing(
    tmp_path, script, name, trained_arms, evaluated_arms
):
    """make sort and make hook: three training seeds, each with its trainings and every arm on every cell."""
    study = load(script)
    out = run_script(os.path.join(ROOT, "tools", f"{script}.py"), "--dry-run", cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stderr
    listed = [line for line in out.stdout.splitlines() if line.startswith("[")]
    planned = runner.plan(getattr(study, name))
    assert len(listed) == len(planned) == 3 * (trained_arms + evaluated_arms * len(study.CELLS))
    assert not os.listdir(tmp_path)


def test_paper_dry_run_lists_every_variant_split_and_seed_and_runs_nothing(tmp_path, monkeypatch, capsys):
    def no_subprocess(*args, **kwargs):
        raise AssertionError(f"a dry run started {args[0]}")

    monkeypatch.setattr(runner.subprocess, "run", no_subprocess)
    monkeypatch.chdir(tmp_path)
    assert experiments.main(experiments.parse_config(["paper", "--dry-run", "--seeds", "0,1,2"])) == 0
    jobs = parse_listing(capsys.readouterr().out)
    # every variant with every training seed on every cell: a claim about a method needs all three seeds
    check_plan(
        jobs,
        "paper",
        experiments.PAPER_VARIANTS,
        lambda v: [0, 1, 2],
        (
            "id",
            "ood_color",
            "ood_position",
            "pick_id",
            "pick_ood_color",
            "pick_ood_position",
            "two_step",
            "egg_id",
            "egg_ood",
        ),
    )
    assert set(experiments.PAPER_VARIANTS) == {
        "full",
        "no_prompt",
        "no_grounding",
        "all_frame_grounding",
        "point",
        "direct_overlay",
        "no_decomposition",
    }
    # seed by seed: every variant's first seed is trained before any variant's second
    seeds = [int(flags["--seed"]) for script, flags, _ in jobs if script == "04_train.py"]
    assert seeds == sorted(seeds)
    assert os.listdir(tmp_path) == []


def test_paper_plan_trains_every_variant_on_one_demo_mix_and_evaluates_after_training():
    jobs = experiments.plan("paper", 50, [0, 1])
    trains = [job["command"] for job in jobs if job["kind"] == "train"]
    mixes = {tuple(command[command.index("--demos") :]) for command in trains}
    assert mixes == {("--demos", "one_step=200,pick=200,two_step=100,grid=100")}  # the same demos for all
    trained = {job["result"] for job in jobs if job["kind"] == "train"}
    assert all(
        job["needs"] in trained and job["needs"].startswith(job["command"][3].rsplit("/", 1)[0])
        for job in jobs
        if job["kind"] == "eval"
    )
    demo = experiments.plan("demo", 50, [0])
    assert not any("--demos" in job["command"] for job in demo)  # make demo: the default demos


# --- RESULTS.md from a tiny fake set of run records ------------------------------------------------
def record(rate, lo, hi, ms=None, steps_per_s=None, calls=None):
    r = dict(success_rate=rate, ci95=[lo, hi])
    if ms is not None:
        r.update(policy_ms_per_chunk=ms, control_steps_per_s=steps_per_s, planner_calls_per_episode=calls)
    return r


FAKE = {
    ("full", 0, "id"): record(0.84, 0.7138, 0.9166, ms=4.48, steps_per_s=78.9, calls=3.02),
    ("full", 0, "ood_color"): record(0.72, 0.5833, 0.8253),
    ("full", 0, "ood_position"): record(0.60, 0.4618, 0.7239),
    ("full", 1, "id"): record(0.80, 0.6696, 0.8876),
    ("full", 2, "id"): record(0.76, 0.6245, 0.8567),
    ("no_prompt", 0, "id"): record(0.50, 0.3664, 0.6336, ms=3.1, steps_per_s=90.2, calls=3.0),
    ("no_prompt", 0, "ood_color"): record(0.0, 0.0, 0.0713),
    ("point", 0, "id"): record(0.66, 0.5215, 0.7756, ms=4.5, steps_per_s=77.0, calls=3.1),
}
SPLITS = ("id", "ood_color", "ood_position", "two_step")


def table(markdown, header_start):
    """The markdown table whose header row starts with header_start -> (header cells, body rows)."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2 :]:  # skip the |---| line
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return [c.strip() for c in lines[start].strip().strip("|").split("|")], rows


# --- resume: finished jobs are skipped ------------------------------------------------------------
def fake_command(text):
    return [sys.executable, "-c", text]


def fake_eval(result, variant, rate, marker=None):
    printed = json.dumps(
        dict(
            policy="fake.pt",
            variant=variant,
            split="id",
            episodes=4,
            successes=int(4 * rate),
            success_rate=rate,
            ci95=[0.1, 0.9],
        )
    )
    touch = f"open({str(marker)!r}, 'w');" if marker else ""
    return dict(
        kind="eval",
        result=str(result),
        key=dict(variant=variant, train_seed=0, cell="id"),
        command=fake_command(f"{touch}print('progress noise'); print({printed!r})"),
    )


def test_run_jobs_skips_finished_jobs_and_writes_results_atomically(tmp_path, capsys):
    ran_train, ran_eval = tmp_path / "ran_train", tmp_path / "ran_eval"
    finished = tmp_path / "eval" / "done.json"
    finished.parent.mkdir()
    finished.write_text('{"kept": true}')
    (tmp_path / "trained.pt").write_text("weights")
    jobs = [
        dict(
            kind="train",
            result=str(tmp_path / "trained.pt"),
            command=fake_command(f"open({str(ran_train)!r}, 'w')"),
        ),
        fake_eval(finished, "full", 0.5, marker=ran_eval),
        fake_eval(tmp_path / "eval" / "new.json", "no_prompt", 0.25),
    ]
    runner.run_jobs(jobs, dry_run=True)  # a dry run writes nothing
    assert not (tmp_path / "eval" / "new.json").exists()
    runner.run_jobs(jobs, dry_run=False)
    out = capsys.readouterr().out
    assert not ran_train.exists() and not ran_eval.exists()  # the two finished jobs did not run again
    assert finished.read_text() == '{"kept": true}'
    assert re.search(r"^\[1/3\] done ", out, re.M) and re.search(r"^\[2/3\] done ", out, re.M)
    new = json.loads((tmp_path / "eval" / "new.json").read_text())
    assert new["success_rate"] == 0.25 and new["variant"] == "no_prompt"  # the last stdout line
    assert new["train_seed"] == 0 and new["cell"] == "id" and "wall_s" in new  # + the job's key
    # a second pass finds everything done; a failing job leaves no result file behind
    jobs[2]["command"] = fake_command("raise SystemExit(3)")
    runner.run_jobs(jobs, dry_run=False)
    broken = dict(
        fake_eval(tmp_path / "eval" / "broken.json", "point", 0.5),
        command=fake_command("raise SystemExit(3)"),
    )
    with pytest.raises(subprocess.CalledProcessError):
        runner.run_jobs([broken], dry_run=False)
    assert sorted(os.listdir(tmp_path / "eval")) == ["done.json", "new.json"]


def test_main_writes_results_md_from_the_records_of_its_jobs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    jobs = [
        fake_eval("results/demo/records/full_s0_id.json", "full", 0.75),
        fake_eval("results/demo/records/no_prompt_s0_id.json", "no_prompt", 0.25),
    ]
    monkeypatch.setattr(experiments, "plan", lambda name, episodes, seeds: jobs)
    assert experiments.main(experiments.parse_config(["demo"])) == 0
    md = (tmp_path / "results" / "demo" / "RESULTS.md").read_text()
    _, rows = table(md, "| method | train seed |")
    assert rows[0][:3] == [experiments.LABELS["full"], "0", "75% [10, 90]"]
    assert rows[1][:3] == [experiments.LABELS["no_prompt"], "0", "25% [10, 90]"]


def test_an_interrupted_training_is_not_skipped_on_resume(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    jobs = experiments.plan("demo", 50, [0])
    train = jobs[0]
    assert train["kind"] == "train"
    os.makedirs("runs/demo/full_s0")
    with open("runs/demo/full_s0/policy.pt", "wb") as f:  # what an interrupted 04_train.py leaves
        f.write(b"checkpoint of step 1200 of 4000")
    marker = tmp_path / "trained"
    runner.run_jobs([dict(train, command=fake_command(f"open({str(marker)!r}, 'w')"))], dry_run=False)
    assert marker.exists()


def test_a_training_whose_evaluations_are_all_recorded_is_not_run_again(tmp_path, monkeypatch):
    """runs/ is not kept: a resumed study must not retrain a checkpoint whose every cell is recorded."""
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "trained"
    train = dict(
        kind="train",
        result="runs/study/full_s0/train_done.json",
        command=fake_command(f"open({str(marker)!r}, 'w')"),
    )
    cells = [
        dict(fake_eval(f"results/study/records/full_s0_{cell}.json", "full", 0.5), needs=train["result"])
        for cell in ("id", "ood")
    ]
    runner.run_jobs([train, cells[0]], dry_run=False)  # one of the two cells recorded
    marker.unlink()
    shutil.rmtree("runs")  # the checkpoint is gone with runs/
    runner.run_jobs([train, *cells], dry_run=False)
    assert marker.exists()  # the other cell still needs the checkpoint: retrained
    marker.unlink()
    shutil.rmtree("runs")
    runner.run_jobs([train, *cells], dry_run=False)
    assert not marker.exists()  # every cell recorded: nothing to train


def test_chart_is_written_from_the_records(tmp_path):
    path = tmp_path / "results.png"
    load("report").write_chart(FAKE, SPLITS, str(path), experiments.PAPER_VARIANTS, experiments.LABELS)
    assert path.stat().st_size > 5_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_runs_nothing_and_marks_a_partial_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "ran"
    jobs = [
        fake_eval("results/demo/records/full_s0_id.json", "full", 0.75, marker=marker),
        fake_eval("results/demo/records/no_prompt_s0_id.json", "no_prompt", 0.25),
    ]
    monkeypatch.setattr(experiments, "plan", lambda name, episodes, seeds: jobs)
    runner.run_jobs(jobs[:1], dry_run=False)  # one of two cells finished
    marker.unlink()
    assert experiments.main(experiments.parse_config(["demo", "--report"])) == 0
    assert not marker.exists() and not os.path.exists("results/demo/records/no_prompt_s0_id.json")
    md = (tmp_path / "results" / "demo" / "RESULTS.md").read_text()
    assert "75% [10, 90]" in md and "1 of 2 cells measured" in md


def test_a_finished_trainings_evaluations_run_before_the_next_training(tmp_path):
    """A plan lists every training first; a checkpoint is still evaluated as soon as it exists, so that a
    session that ends mid-study leaves records, not checkpoints that the next machine does not have."""
    log = tmp_path / "order.txt"
    note = lambda word: fake_command(f"open({str(log)!r}, 'a').write({word!r} + ' ')")
    trainings = [
        dict(kind="train", result=str(tmp_path / name / "train_done.json"), command=note(name))
        for name in ("a", "b")
    ]
    evaluation = dict(fake_eval(tmp_path / "eval" / "a.json", "full", 0.5), needs=trainings[0]["result"])
    evaluation["command"] = fake_command(
        f"open({str(log)!r}, 'a').write('eval-a '); print('{{\"success_rate\": 0.5}}')"
    )
    runner.run_jobs([*trainings, evaluation], dry_run=False, log_dir=str(tmp_path / "logs"))
    assert log.read_text().split() == ["a", "eval-a", "b"]


def test_two_workers_run_side_by_side_and_an_evaluation_waits_for_its_training(tmp_path, capsys):
    trained = tmp_path / "run" / "train_done.json"
    log = tmp_path / "order.txt"
    note = lambda word: f"open({str(log)!r}, 'a').write({word!r} + ' ');"
    train = dict(
        kind="train",
        result=str(trained),
        command=fake_command(f"import time; {note('train-start')} time.sleep(1.0); {note('train-end')}"),
    )
    other = dict(
        kind="train",
        result=str(tmp_path / "other" / "train_done.json"),
        command=fake_command(f"import os; {note('other')} print(os.environ['OMP_NUM_THREADS'])"),
    )
    evaluation = fake_eval(tmp_path / "eval" / "full.json", "full", 0.5)
    evaluation["command"] = fake_command(
        f"{note('eval')} print({evaluation['command'][-1].split('print(')[-1]}"
    )
    evaluation["needs"] = str(trained)
    runner.run_jobs([train, evaluation, other], dry_run=False, workers=2, log_dir=str(tmp_path / "logs"))
    order = log.read_text().split()
    assert order.index("other") < order.index("train-end")  # the second worker did not wait for the first
    assert order.index("eval") > order.index("train-end")  # the evaluation waited for its training
    assert json.loads((tmp_path / "eval" / "full.json").read_text())["success_rate"] == 0.5
    assert (tmp_path / "logs" / "other.train.out").read_text().strip() == "1"  # one thread per job
    assert "finished in" in capsys.readouterr().out


def test_main_reports_a_failed_job_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    broken = dict(
        fake_eval("results/demo/records/full_s0_id.json", "full", 0.5),
        command=fake_command("raise SystemExit(3)"),
    )
    monkeypatch.setattr(experiments, "plan", lambda name, episodes, seeds: [broken])
    assert experiments.main(experiments.parse_config(["demo"])) == 1
    err = capsys.readouterr().err
    assert "error: a job failed (exit 3)" in err and "Traceback" not in err


# --- make paper's report on fake records: the rule, the commits, the verdicts --------------------------
def paper_records(commit, rate_of, episodes=50, budget=None, eval_seed=0):
    """Fake make paper records: rate_of(variant, seed, cell) -> successes out of `episodes`, made at
    `commit`."""
    train_config = dict(experiments.PAPER_RULE["budget"], **(budget or {}))
    records = {}
    for variant in ("full", "no_prompt", "point"):
        for seed in (0, 1, 2):
            for c in experiments.PAPER_CELLS:
                wins = rate_of(variant, seed, c)
                records[(variant, seed, c)] = dict(
                    successes=wins,
                    episodes=episodes,
                    success_rate=wins / episodes,
                    ci95=[0, 1],
                    outcomes=[1] * wins + [0] * (episodes - wins),
                    failures={"timeout": episodes - wins} if wins < episodes else {},
                    provenance=dict(
                        commit=commit,
                        dirty=False,
                        eval_seed=eval_seed,
                        checkpoint=dict(train_config=dict(train_config, seed=seed)),
                    ),
                )
    return records


def head():
    return subprocess.run(
        ["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()


def first_rollout_commit(missing):
    """The first commit that touched 05_rollout.py: its chapters differ from HEAD's, and it is older than
    PAPER_RULE. A shallow clone with fewer than two such commits skips the test, saying what it lacks."""
    history = subprocess.run(
        ["git", "-C", ROOT, "log", "--format=%H", "--reverse", "--", "05_rollout.py"],
        capture_output=True,
        text=True,
    ).stdout.split()
    if len(history) < 2:
        pytest.skip(f"a shallow clone: {missing}")
    return history[0]


def test_paper_report_decides_over_training_seeds_and_keeps_the_runs_own_rule_in_view():
    rates = {"full": 48, "no_prompt": 10}
    # point beats full on seed 0 and loses clearly on seeds 1 and 2: pooled over seeds, 144 against 18
    # discordant episodes; over seeds, +9.3 points with a spread of 11.5, which three seeds cannot tell
    # from zero
    point = {0: 50, 1: 40, 2: 40}
    records = paper_records(head(), lambda v, s, c: point[s] if v == "point" else rates[v])
    md = experiments.paper_markdown(records)
    assert "PAPER_RULE" in md and "steps 4000" in md and f"`{head()[:10]}` (81 records)" in md
    assert "Every record was made under this rule" in md
    assert "Re-analysed with the seed-level procedure" in md and PAPER_RULE_CLAIM in md
    baseline = next(
        line
        for line in md.splitlines()
        if line.startswith(f"| {experiments.LABELS['no_prompt']} | 20.0 (0.0, 3 seeds) |")
    )
    assert "+76.0 / +76.0 / +76.0 | +76.0 [+" in baseline and "| full better |" in baseline
    ours = next(
        line
        for line in md.splitlines()
        if line.startswith(f"| {experiments.LABELS['point']} | 86.7 (11.5, 3 seeds) |")
    )
    low, high = map(float, re.search(r"\+9\.3 \[([-+][\d.]+), ([-+][\d.]+)\]", ours).groups())
    assert low < 0 < high and "-4.0 / +16.0 / +16.0" in ours and "| not resolved |" in ours
    # full's per-cell row: the mean over seeds beside each seed's value
    assert f"| {experiments.LABELS['full']} | 96.0 (96 / 96 / 96) |" in md


PAPER_RULE_CLAIM = experiments.PAPER_RULE["claim"]


def test_paper_report_flags_records_made_under_another_budget_or_scenes():
    records = paper_records(head(), lambda v, s, c: 40, budget=dict(steps=1500))
    records[("full", 0, "id")]["provenance"]["eval_seed"] = 3
    md = experiments.paper_markdown(records)
    assert "Records that break the rule" in md and "steps 1500" in md and "eval seed 3" in md


def test_reports_refuse_records_of_different_code_unless_asked(tmp_path):
    # two commits of this repository whose chapters differ:
    # the first commit that touched 05_rollout.py, and HEAD
    first = first_rollout_commit("no second commit of 05_rollout.py to compare with")
    records = paper_records(head(), lambda v, s, c: 40)
    records[("full", 0, "id")]["provenance"]["commit"] = first
    with pytest.raises(provenance.MixedCommits):
        experiments.paper_markdown(records)
    assert "**Mixed code**" in experiments.paper_markdown(records, allow_mixed=True)
    # the same code at two commits (this test file is not code a record depends on): one table, said so
    assert provenance.same_code(head(), head(), "tools/experiments.py")


def test_a_record_from_a_commit_without_the_rule_breaks_it():
    first = first_rollout_commit("no commit from before PAPER_RULE")
    records = paper_records(head(), lambda v, s, c: 40)
    records[("point", 1, "id")]["provenance"]["commit"] = first  # long before the rule was written
    assert experiments.rule_problems(records) == [f"point/1/id: PAPER_RULE read differently at {first[:10]}"]
    records[("point", 1, "id")]["provenance"]["commit"] = "f" * 40  # a commit this clone does not know
    assert experiments.rule_problems(records) == []


def test_paper_report_compares_a_run_in_progress_over_the_seeds_each_variant_has():
    records = paper_records(head(), lambda v, s, c: {"full": 48, "no_prompt": 10, "point": 45}[v])
    for key in [k for k in records if k[1] > 0 and k[0] != "full"]:  # only full has reached seeds 1 and 2
        del records[key]
    md = experiments.paper_markdown(records)
    assert f"| {experiments.LABELS['full']} | 96.0 (0.0, 3 seeds) |" in md
    assert (
        f"| {experiments.LABELS['point']} | 90.0 (one seed) | +6.0 | +6.0 (one seed) | - | "
        "not resolved: one training seed" in md
    )


# --- Live progress: a bar per running job, read from what the job writes ---------------------------------
FAKE_JOB = """import json, sys, time
kind, n = sys.argv[1], int(sys.argv[2])
for k in range(1, n + 1):
    time.sleep(0.3)
    if kind == "train":  # 04_train.py's log line every log_every steps
        print(f"step {10 * k} | action_l1 0.1 | ground_ce 0.2 | {300 + k} samples/s", flush=True)
    else:  # the line the runner's wrapper of 05_rollout.py writes after each episode
        print(f"episode {k}: {(k + 1) // 2} successes", file=sys.stderr, flush=True)
print(json.dumps(dict(success_rate=0.5, successes=n // 2, episodes=n, ci95=[0.1, 0.9])))
"""


def test_two_workers_show_each_jobs_progress_in_place(tmp_path, capsys):
    """A fake training (its step lines) and a fake evaluation (its episode lines) run side by side; the screen
    shows the training's step of its 100 and samples/s, the evaluation's episodes of its 6 and the success so
    far, and the bar of the jobs done. Off when the screen is not a terminal (tqdm's own rule)."""
    import io

    script = tmp_path / "fake_job.py"
    script.write_text(FAKE_JOB)
    jobs = [
        dict(
            kind="train",
            result=str(tmp_path / "run" / "train_done.json"),
            command=[sys.executable, str(script), "train", "8", "--steps", "100"],
        ),
        dict(
            kind="eval",
            result=str(tmp_path / "records" / "full_s0_id.json"),
            key=dict(variant="full", train_seed=0, cell="id"),
            command=[sys.executable, str(script), "eval", "6", "--episodes", "6"],
        ),
    ]
    screen = io.StringIO()
    runner.run_jobs(jobs, dry_run=False, workers=2, log_dir=str(tmp_path / "logs"), screen=screen)
    drawn = screen.getvalue()
    assert re.search(r"run\.train: +\d+%.*\| ?[1-7]0/100 \[.*<.*steps/s, 30\d samples/s\]", drawn), drawn[
        -2000:
    ]
    assert re.search(r"full_s0_id\.eval: +\d+%.*\| ?[1-5]/6 \[.*<.*episodes/s, success \d/[1-5]\]", drawn)
    assert re.search(r"jobs: +50%.*1/2", drawn) and "success 2/4" in drawn
    assert json.loads((tmp_path / "records" / "full_s0_id.json").read_text())["success_rate"] == 0.5
    capsys.readouterr()
    runner.run_jobs(
        [dict(jobs[1], result=str(tmp_path / "again.json"))],
        dry_run=False,
        workers=2,
        log_dir=str(tmp_path / "logs"),
        screen=io.StringIO(),
    )
    off = io.StringIO()  # not a terminal, and no screen asked for: no bars, only the start and finish lines
    off.isatty = lambda: False
    sys_err, sys.stderr = sys.stderr, off
    try:
        runner.run_jobs(
            [dict(jobs[1], result=str(tmp_path / "third.json"))],
            dry_run=False,
            workers=2,
            log_dir=str(tmp_path / "logs"),
        )
    finally:
        sys.stderr = sys_err
    assert off.getvalue() == "" and "finished in" in capsys.readouterr().out


def test_job_progress_reads_the_chapters_lines():
    train = dict(kind="train", command=[sys.executable, "04_train.py", "--variant", "full"])
    text = (
        "variant full: 400 demos\nstep 100 | action_l1 0.2 | ground_ce 1.3 | 412 samples/s\n"
        "step 200 | a | 398 samples/s\n"
    )
    assert runner.job_progress(train, text) == (200, runner.TRAIN_STEPS, "398 samples/s")
    assert runner.job_progress(train, "recording 200 expert demos (one_step)\n") == (
        0,
        runner.TRAIN_STEPS,
        "recording 200 expert demos (one_step)",
    )
    evaluation = dict(kind="eval", command=[sys.executable, "05_rollout.py", "--episodes", "50"])
    assert runner.job_progress(evaluation, "episode 1: 1 successes\nepisode 2: 1 successes\n") == (
        2,
        50,
        "success 1/2",
    )


def test_a_killed_part_of_a_study_keeps_its_wall_time(tmp_path, monkeypatch):
    """The clock writes run.json while the jobs run, not only at the end: a session that ends mid-run
    (the process killed, no `finally`) keeps the minutes it ran, and the next part adds its own."""
    clock_now = [1000.0]
    monkeypatch.setattr(runner.time, "time", lambda: clock_now[0])
    path = tmp_path / "results" / "study" / "run.json"
    killed = runner.WallClock(str(path), every_s=3600).__enter__()
    clock_now[0] += 5 * 60
    killed.tick()  # what its thread does each every_s
    clock_now[0] += 30  # then the process is killed: no __exit__
    killed.stopped.set()
    assert json.loads(path.read_text())["wall_minutes"] == 5.0
    with runner.WallClock(str(path), every_s=3600):  # the next session's part
        clock_now[0] += 2 * 60
    assert json.loads(path.read_text())["wall_minutes"] == 7.0
    ticking = runner.WallClock(str(tmp_path / "other.json"), every_s=0.01).__enter__()  # its own thread
    clock_now[0] += 60
    deadline = time.monotonic() + 5
    while not (tmp_path / "other.json").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    ticking.stopped.set()
    assert json.loads((tmp_path / "other.json").read_text())["wall_minutes"] == 1.0


def test_busy_minutes_is_the_union_of_the_records_job_intervals():
    """Two jobs side by side count once; a gap between sessions does not count."""
    provenance = load("provenance")
    training = dict(finished="2026-01-01 10:20:00 UTC", wall_s=20 * 60)  # 10:00-10:20
    records = [
        # 10:20-10:21, after its training
        dict(wall_s=60, provenance=dict(finished="2026-01-01 10:21:00 UTC", training=training)),
        dict(wall_s=10 * 60, provenance=dict(finished="2026-01-01 10:15:00 UTC")),  # 10:05-10:15, inside
        dict(wall_s=5 * 60, provenance=dict(finished="2026-01-02 09:05:00 UTC")),  # the next day: 5 min
    ]
    assert provenance.busy_minutes(records) == pytest.approx(26.0)
