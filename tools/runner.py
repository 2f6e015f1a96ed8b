"""tools/runner.py: every study's jobs, run as a user would run them (one subprocess per training or
evaluation).

A study is declared as data (a Study: its arms, cells, rule and how its trainings are spelled) in its own
file: tools/experiments.py (make demo, make paper), tools/sort_study.py, tools/hook_study.py. `plan` turns
it into jobs; `run_jobs` runs those not done yet, a few at a time, with a live progress bar per job; `finish`
keeps each result as a JSON file with its provenance, so an interrupted study resumes; `run_and_report` is a
study's main: run, then write RESULTS.md from the records (tools/report.py holds the pieces of a report).
"""

import importlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

from tqdm import tqdm

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the chapters
world_lib = importlib.import_module("00_world")
from support import cli  # noqa: E402  (the command line every script shares)

TRAIN_STEPS = importlib.import_module("04_train").Config.steps  # a training's length when no --steps says
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the other tools
import provenance as provenance_lib  # noqa: E402  (train flags, a finished job's provenance, wall time)

from support.provenance import code_version  # noqa: E402  (the commit a training record names)

PY = sys.executable


# --- A study, declared ---------------------------------------------------------------------------------
@dataclass
class Study:
    name: str  # results/<name>/ holds its records and report, runs/<name>/ its checkpoints
    arms: dict  # arm -> (the variant whose checkpoints it evaluates, 05_rollout.py's --event; "": the task's)
    cells: dict  # cell -> the 05_rollout.py flags of its scenes
    rule: dict  # budget, training_seeds, eval_seed, episodes (a count, or one per cell), claim
    train: tuple  # 04_train.py's flags after --variant and --out; "{seed}", "{budget}": the seed, the rule's
    gif_cells: tuple = ()  # cells whose first episode each arm keeps as a GIF, at the first training seed
    gif_arms: tuple = ()  # the arms that keep those GIFs (empty: every arm)
    key: str = "variant"  # the record field that names the arm
    by_cell: bool = True  # a seed's trainings, then its evaluations cell by cell; else each training's next
    paper: tuple = ()  # (a column's heading, {arm: the paper's success in %}): printed beside a final table

    @property
    def trained(self):
        """The variants the study trains, in the order of its arms."""
        return tuple(dict.fromkeys(variant for variant, _ in self.arms.values()))


def train_words(template, seed, budget):
    """Study.train with the seed and the budget (provenance.train_flags: every value spelled out)."""
    words = []
    for word in template:
        words += provenance_lib.train_flags(budget) if word == "{budget}" else [word.format(seed=seed)]
    return words


def plan(study, rule=None, root=None, runs=None, tag="", gifs=True):
    """The jobs of a study, in run_jobs' format: dicts of kind, result path and command; an evaluation also
    names the training result it needs and the key its record gets. Seed by seed: a run cut short has every
    arm at the first seeds. rule, root, runs, tag: another budget or other seeds, where the records and
    checkpoints go, and a name added to each of theirs (tools/recipes.py's grid); gifs=False keeps none."""
    rule, root, runs = rule or study.rule, root or f"results/{study.name}", runs or f"runs/{study.name}"
    jobs = []
    for seed in rule["training_seeds"]:
        run = {v: f"{runs}/{v}{tag}_s{seed}" for v in study.trained}
        # policy.pt appears every few minutes and on Ctrl-C: only train_done.json says training finished
        trainings = [
            dict(
                kind="train",
                result=f"{run[v]}/train_done.json",
                command=[
                    PY,
                    "04_train.py",
                    "--variant",
                    v,
                    "--out",
                    run[v],
                    *train_words(study.train, seed, rule.get("budget")),
                ],
            )
            for v in study.trained
        ]
        evaluations = []
        for cell, flags in study.cells.items():
            episodes = rule["episodes"] if isinstance(rule["episodes"], int) else rule["episodes"][cell]
            for arm, (variant, event) in study.arms.items():
                gif = (
                    ["--gif", f"{root}/gifs/{arm}_{cell}.gif", "--gif-episodes", "1"]
                    if gifs
                    and cell in study.gif_cells
                    and arm in (study.gif_arms or study.arms)
                    and seed == rule["training_seeds"][0]
                    else []
                )
                command = [
                    PY,
                    "05_rollout.py",
                    "--policy",
                    f"{run[variant]}/policy.pt",
                    *flags,
                    "--episodes",
                    str(episodes),
                    "--seed",
                    str(rule["eval_seed"]),
                    *(["--event", event] if event else []),
                    *gif,
                ]
                evaluations.append(
                    dict(
                        kind="eval",
                        result=f"{root}/records/{arm}{tag}_s{seed}_{cell}.json",
                        needs=f"{run[variant]}/train_done.json",
                        key={study.key: arm, "train_seed": seed, "cell": cell},
                        command=command,
                    )
                )
        if study.by_cell:
            jobs += trainings + evaluations
        else:
            for training in trainings:
                jobs += [training] + [e for e in evaluations if e["needs"] == training["result"]]
    return jobs


# --- The job runner --------------------------------------------------------------------------------
# An evaluation runs 05_rollout.py as itself (its __main__ block, its argv: the record names the same
# command), with one line on stderr per finished episode, so that the runner can show the success so far: the
# chapter stays as a student reads it, and nothing it computes changes.
EVAL_PROGRESS = r"""
import ast, importlib, os, sys
sys.argv = sys.argv[1:]
sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
rollout = importlib.import_module("05_rollout")
run_episode, outcomes = rollout.run_episode, []
def counted_episode(*args, **kwargs):
    result = run_episode(*args, **kwargs)
    outcomes.append(int(result["success"]))
    print(f"episode {len(outcomes)}: {sum(outcomes)} successes", file=sys.stderr, flush=True)
    return result
rollout.run_episode = counted_episode
with open(rollout.__file__) as f:
    # the last if block: if __name__ == "__main__"
    block = [node for node in ast.parse(f.read()).body if isinstance(node, ast.If)][-1]
exec(compile(ast.Module(block.body, []), rollout.__file__, "exec"), vars(rollout))
"""
TRAIN_LINE = re.compile(r"^step (\d+) \|.*\| (\d+) samples/s", re.M)  # 04_train.py's log line
EPISODE_LINE = re.compile(r"^episode (\d+): (\d+) successes", re.M)  # EVAL_PROGRESS's line


def flag_value(command, name, default=None):
    return command[command.index(name) + 1] if name in command[:-1] else default


def job_progress(job, text):
    """(done, total, what to show beside the bar) of a running job, from what its output holds so far: a
    training's step and samples/s (04_train.py's log line every log_every steps), an evaluation's episodes and
    successes."""
    command, last = job["command"], (text.strip().splitlines() or [""])[-1][:40]
    if job["kind"] == "train":
        found = TRAIN_LINE.findall(text)
        total = int(flag_value(command, "--steps", TRAIN_STEPS))
        return (int(found[-1][0]), total, f"{found[-1][1]} samples/s") if found else (0, total, last)
    found = EPISODE_LINE.findall(text)
    total = int(flag_value(command, "--episodes", 0)) or None
    return (int(found[-1][0]), total, f"success {found[-1][1]}/{found[-1][0]}") if found else (0, total, last)


def read_text(*paths):
    text = ""
    for path in paths:
        if path and os.path.exists(path):
            with open(path, errors="replace") as f:
                text += f.read()
    return text


def run_jobs(jobs, dry_run, workers=1, log_dir="runs/logs", screen=None):
    """Run the jobs not done yet, `workers` at a time; an evaluation waits for the training it needs.

    With one worker the jobs' own progress bars come to the terminal. With two, each job gets one thread (two
    torch processes that each take both cores slow each other down many times over) and writes its output to
    log_dir/<job>.out and .log; the runner then draws a bar per running job in place (tqdm, on stderr or
    `screen`, off when it is not a terminal): a training's step and samples/s, an evaluation's episodes and
    success so far, each with its ETA, under one bar of the jobs done. Each start and finish is printed.
    Evaluation is mostly rendering, one core, so an evaluation beside a training costs the training little."""
    # A training is done when its result is there, or when every evaluation that needs it is recorded:
    # runs/ (checkpoints, train_done.json) is not committed and may be gone, the records are kept.
    evaluations = {}
    for job in jobs:
        if job.get("needs"):
            evaluations.setdefault(job["needs"], []).append(job["result"])
    todo = []
    for i, job in enumerate(jobs, 1):
        needed_by = evaluations.get(job["result"], [])
        done = os.path.exists(job["result"]) or (
            job["kind"] == "train" and bool(needed_by) and all(os.path.exists(r) for r in needed_by)
        )
        print(f"[{i}/{len(jobs)}] {'done ' if done else ''}{' '.join(job['command'][1:])}", flush=True)
        if not done:
            todo.append(i)
    if dry_run or not todo:
        return
    env = dict(os.environ, **({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"} if workers > 1 else {}))
    os.makedirs(log_dir, exist_ok=True)
    bars = dict(
        file=screen or sys.stderr,
        disable=None if screen is None or workers == 1 else False,
        dynamic_ncols=True,
    )
    overall = tqdm(total=len(todo), desc="jobs", unit=" jobs", position=0, **bars)
    say = lambda line: tqdm.write(line, file=sys.stdout)  # above the bars
    running, finished, t0 = {}, 0, time.time()  # running: job number -> (process, output files, start, bar)
    try:
        while todo or running:
            ready = [i for i in todo if not jobs[i - 1].get("needs") or os.path.exists(jobs[i - 1]["needs"])]
            # an evaluation whose checkpoint is ready goes before the next training: runs/ may be gone by
            # the next session, and a checkpoint evaluated is a result kept, one not yet evaluated is lost
            ready.sort(key=lambda i: jobs[i - 1]["kind"] != "eval")
            for i in ready[: workers - len(running)]:
                todo.remove(i)
                job = jobs[i - 1]
                # results/paper/records/full_s0_id.json -> full_s0_id.eval;
                # runs/paper/full_s0/train_done.json -> full_s0.train
                name = (
                    (
                        os.path.splitext(os.path.basename(job["result"]))[0]
                        if job["kind"] == "eval"
                        else os.path.basename(os.path.dirname(job["result"]))
                    )
                    + "."
                    + job["kind"]
                )
                out_path = os.path.join(log_dir, name + ".out")  # an evaluation's JSON line is its last line
                # progress and warnings in a log; with one worker, on the terminal
                log_path = os.path.join(log_dir, name + ".log") if workers > 1 else None
                stdout = open(out_path, "w") if job["kind"] == "eval" or workers > 1 else None
                stderr = open(log_path, "w") if log_path else None
                command = job["command"]
                if log_path and job["kind"] == "eval" and os.path.basename(command[1]) == "05_rollout.py":
                    command = [command[0], "-c", EVAL_PROGRESS, *command[1:]]
                if workers > 1:
                    say(f"[{i}/{len(jobs)}] started (log: {log_path})")
                slot = min(set(range(1, workers + 1)) - {r[4] for r in running.values()})  # a free line
                unit = " steps" if job["kind"] == "train" else " episodes"
                bar = tqdm(desc=name, unit=unit, position=slot, leave=False, **bars) if workers > 1 else None
                process = subprocess.Popen(command, stdout=stdout, stderr=stderr, env=env)
                running[i] = (process, (out_path, log_path), time.time(), bar, slot)
            if not running:  # what is left waits for a training that is not in this list of jobs
                missing = sorted({jobs[i - 1]["needs"] for i in todo})
                raise RuntimeError(f"jobs wait for {', '.join(missing)}, which no job produces")
            time.sleep(0.5)
            for i, (process, paths, start, bar, _) in list(running.items()):
                if bar is not None and not bar.disable:
                    done, total, note = job_progress(jobs[i - 1], read_text(*paths))
                    bar.total = total
                    bar.set_postfix_str(note, refresh=False)
                    bar.update(done - bar.n)
                    bar.refresh()  # the elapsed time runs on between a job's log lines
                if process.poll() is None:
                    continue
                del running[i]
                if bar is not None:
                    bar.close()
                if process.returncode != 0:  # 04_train.py exits 130 when interrupted: no marker then
                    for other, *_ in running.values():
                        other.terminate()
                    raise subprocess.CalledProcessError(process.returncode, jobs[i - 1]["command"])
                finish(jobs[i - 1], paths[0], start, int(env.get("OMP_NUM_THREADS") or os.cpu_count()))
                finished += 1
                overall.update(1)
                left = len(todo) + len(running)
                minutes = (time.time() - t0) / 60
                say(
                    f"[{i}/{len(jobs)}] finished in {time.time() - start:.0f} s ({finished} done, {left} to "
                    f"go, {minutes:.1f} min)"
                )
    finally:
        for _, _, _, bar, _ in running.values():
            if bar is not None:
                bar.close()
        overall.close()


class WallClock:
    """Adds the minutes a study spends running jobs to `path` (provenance.run_minutes) every `every_s`
    seconds and at the end, so a study run in parts keeps its wall time even when a part is killed: it
    loses at most `every_s` seconds of it."""

    def __init__(self, path, every_s=60.0):
        self.path, self.every_s, self.stopped = path, every_s, threading.Event()

    def tick(self):
        elapsed = (time.time() - self.last) / 60
        if elapsed > 0.1:  # run_minutes keeps nothing shorter
            provenance_lib.run_minutes(elapsed, self.path)
            self.last += elapsed * 60

    def __enter__(self):
        os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
        self.last = time.time()
        self.thread = threading.Thread(target=self.keep, daemon=True)
        self.thread.start()
        return self

    def keep(self):
        while not self.stopped.wait(self.every_s):
            self.tick()

    def __exit__(self, *exc):
        self.stopped.set()
        self.thread.join()
        self.tick()


def run_study(jobs, dry_run, workers, log_dir, again, wall_path=None):
    """run_jobs for a study's main -> None when every job ran, else its exit code: 130 on Ctrl-C (the jobs
    save what they have: 04_train.py checkpoints), 1 when a job failed. `again`: the command that resumes.
    `wall_path`: the run.json that keeps the study's wall time (WallClock)."""
    try:
        if dry_run or not wall_path:
            run_jobs(jobs, dry_run, workers, log_dir)
        else:
            with WallClock(wall_path):
                run_jobs(jobs, dry_run, workers, log_dir)
    except KeyboardInterrupt:
        print(f"\ninterrupted: `{again}` again resumes, skipping finished jobs", file=sys.stderr)
        return 130
    except subprocess.CalledProcessError as error:
        print(
            f"error: a job failed (exit {error.returncode}): {' '.join(error.cmd[1:])}; its log is in "
            f"{log_dir}/",
            file=sys.stderr,
        )
        return 1
    return None


def finish(job, out_path, start, threads):
    """A finished job's result file, with its provenance completed (provenance.complete_training /
    complete_evaluation): written last and atomically, so it exists only for a finished run."""
    result = job["result"]
    os.makedirs(os.path.dirname(result) or ".", exist_ok=True)
    if job["kind"] == "train":
        commit, dirty = code_version()
        record = dict(
            command=job["command"][1:], wall_s=round(time.time() - start, 1), commit=commit, dirty=dirty
        )
        checkpoint = os.path.join(os.path.dirname(result), "policy.pt")
        if os.path.exists(checkpoint):
            record = provenance_lib.complete_training(record, checkpoint, threads)
    else:
        with open(out_path) as f:
            record = json.loads(f.read().strip().splitlines()[-1])
        record.update(job["key"], wall_s=round(time.time() - start, 1))
        record = provenance_lib.complete_evaluation(record, job.get("needs"))
    with open(result + ".tmp", "w") as f:
        json.dump(record, f)
    os.replace(result + ".tmp", result)


def train_stats(study, seeds=None):
    """Each checkpoint's training time and speed, from runs/<name>/ where its training has finished, kept in
    results/<name>/train_stats.json (provenance.keep_train_stats: runs/ is not committed) ->
    {"<variant>_s<seed>": {"train_minutes", "samples_per_s"}}."""
    names = [f"{v}_s{s}" for v in study.trained for s in seeds or study.rule["training_seeds"]]
    kept = f"results/{study.name}/train_stats.json"
    return provenance_lib.keep_train_stats(f"runs/{study.name}", names, kept)


def load_records(folder, key=("variant", "train_seed", "cell")):
    """eval/*.json -> {(variant, train seed, cell): record}, or keyed by other fields of the record."""
    records = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                record = json.load(f)
            records[tuple(record[k] for k in key)] = record
    return records


@dataclass
class StudyConfig:
    """The flags of a study that is declared in one file (make sort, make hook)."""

    dry_run: bool = False
    """list the commands, run nothing"""
    report: bool = False
    """run nothing; write RESULTS.md from the records so far"""
    workers: int = 2
    """jobs at a time, one thread each if > 1"""
    mix_commits: bool = False
    """put records of commits whose code differs in one table (marked) instead of refusing"""
    recipes: bool = False
    """each arm's recipe chosen on id from a grid (tools/recipes.py), then trained at fresh seeds (make
    sort-recipes, make hook-recipes; --grid is the same switch)"""

    def __post_init__(self):
        cli.check(self, workers=cli.at_least(1))


def run_and_report(args, jobs, root, again, report):
    """A study's main: run (or resume) its jobs unless --report, then write root/RESULTS.md from
    report(wall_minutes, allow_mixed) -> the report's text (it draws its figure too) -> exit code."""
    start = time.time()
    log_dir = f"runs/{os.path.basename(root)}/logs"
    wall_path = f"{root}/run.json"
    failed = None if args.report else run_study(jobs, args.dry_run, args.workers, log_dir, again, wall_path)
    if failed is not None:  # a dry run lists the plan; a report only reads the records
        return failed
    if args.dry_run:
        return 0
    os.makedirs(root, exist_ok=True)
    wall = provenance_lib.run_minutes(0.0, wall_path)  # what run_study's WallClock kept, over every part
    try:
        text = report(wall, args.mix_commits)
    except provenance_lib.MixedCommits as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    with open(os.path.join(root, "RESULTS.md"), "w") as f:
        f.write(text)
    print(f"wrote {root}/RESULTS.md ({(time.time() - start) / 60:.1f} min)")
    return 0


# --grid: another spelling of --recipes, which commands written down in the repository use. The field is not
# named grid, because 03_policy's --grid (the size of its pooled colour map) means something else.
SPELLINGS = {"--grid": "--recipes", "--no-grid": "--no-recipes"}


def parse_study_config(argv, about=None):
    """A study's command line; `about` is the study file's docstring, the opening of its --help."""
    argv = sys.argv[1:] if argv is None else argv
    return cli.parse([SPELLINGS.get(word, word) for word in argv], StudyConfig, about=about)


def study_main(study, args, markdown, figure, again):
    """A declared study's main (make sort, make hook, the pnp study): --recipes hands it to tools/recipes.py,
    else run_and_report. Its report reads the records in results/<name>/records/ (keyed by study.key), draws
    figure(records) where there are any, and is markdown(records, train_stats(study), wall minutes,
    allow_mixed)."""
    if args.recipes:
        import recipes  # tools/recipes.py plans with this module

        return recipes.main(args, study)
    root = f"results/{study.name}"

    def report(wall, allow_mixed):
        records = load_records(f"{root}/records", key=(study.key, "train_seed", "cell"))
        if records:
            figure(records)
        return markdown(records, train_stats(study), wall, allow_mixed)

    return run_and_report(args, plan(study), root, again, report)
