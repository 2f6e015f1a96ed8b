"""tools/experiments.py: the driver behind `make demo` and `make paper`. It runs the numbered scripts as a
user would (one subprocess per training or evaluation), keeps every result as a JSON file, skips what
is already done (so an interrupted run resumes), and writes a RESULTS.md table from the JSON files.

    python tools/experiments.py demo            # full + no_prompt, 3 splits, 50 episodes: runs/demo/RESULTS.md
    python tools/experiments.py paper           # every ablation, 3 training seeds: results/paper/RESULTS.md
    python tools/experiments.py paper --dry-run # list the commands without running them
    python tools/experiments.py paper --report  # run nothing; RESULTS.md from the runs finished so far
"""
import ast
import importlib
import json
import math
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the chapters
world_lib = importlib.import_module("00_world")  # the command line every script shares (parse_flags, run)
rollout_lib = importlib.import_module("05_rollout")  # code_version: the commit a record names
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the other tools
import provenance as provenance_lib  # noqa: E402  (which commits a report's records come from)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PY = sys.executable
SPLITS = ("id", "ood_color", "ood_position")
# Every evaluation cell as 05_rollout.py flags. egg_*: the egg-carton test in small (the grid task,
# tasks/grid.py): "put the red cube in the cell at row 2, column 3"; VP-VLA sees the cell's box, the baseline only
# the words. egg_id asks for cells demos placed into, egg_ood for the held-out checkerboard half.
CELL_FLAGS = {"id": ["--split", "id"], "ood_color": ["--split", "ood_color"], "ood_position": ["--split", "ood_position"],
              "two_step": ["--task", "two_step", "--split", "id"], "egg_id": ["--task", "grid", "--split", "id"],
              "egg_ood": ["--task", "grid", "--split", "ood_cell"],
              # pick_*: the paper's coloured-egg protocol ("pick up the red cube"; tasks/pick.py)
              "pick_id": ["--task", "pick", "--split", "id"], "pick_ood_color": ["--task", "pick", "--split", "ood_color"],
              "pick_ood_position": ["--task", "pick", "--split", "ood_position"]}
PICK_CELLS = ("pick_id", "pick_ood_color", "pick_ood_position")
DEMO_CELLS = SPLITS + PICK_CELLS
PAPER_CELLS = SPLITS + PICK_CELLS + ("two_step", "egg_id", "egg_ood")
# make fair: every training recipe for both arms of the headline comparison, the same data and
# steps for all. A recipe is a set of 04_train.py flags; the arms share every recipe that applies to them
# (no_prompt has no grounding loss and no prompt view, so the lambda and prompt-view recipes are full's).
RECIPES = {"plain": ["--word-dropout", "0"], "wd30": ["--word-dropout", "0.3"],
           "lambda0": ["--word-dropout", "0", "--lambda-ground", "0"],
           "lambda1": ["--word-dropout", "0", "--lambda-ground", "1"],
           "film_no_prompt_view": ["--word-dropout", "0", "--film-skip-prompt"]}
# (arm, recipe) in the order they run: the likely headline rows first, so a partial run already compares
FAIR_RUNS = (("no_prompt", "plain"), ("full", "wd30"), ("full", "plain"), ("no_prompt", "wd30"),
             ("full", "lambda0"), ("full", "lambda1"), ("full", "film_no_prompt_view"))
FAIR_RECIPES = {v: tuple(r for arm, r in FAIR_RUNS if arm == v) for v in ("full", "no_prompt")}
# make paper trains every variant on one mix of demos: the 200 one-step demos of make demo, plus 100
# two-step and 100 grid-cell demos (python -m tasks record --task ...), so the two-step and egg cells test
# tasks the policies have seen. Frames are sampled uniformly, so the mix is by frames: 6700 one-step
# (38%), 7744 two-step (44%: their episodes are twice as long) and 2985 grid (17%) of 17429.
PAPER_DEMO_MIX = ["--demos", "one_step=200,pick=200,two_step=100,grid=100"]
# The rule that decides make paper's claims, fixed in code before its run (the report prints it and checks
# every record against it): the budget every variant gets, the scenes, and when a difference counts.
PAPER_RULE = dict(
    budget=dict(steps=4000, batch=32, key_batch=8, lr_omega=5e-4, lr_psi=1e-3, word_dropout=0.0, miss_fraction=0.1,
                demos=200, pick_demos=-1, two_step_demos=100, grid_demos=100),
    training_seeds=(0, 1, 2), eval_seed=0, episodes=50, alpha=0.05,
    claim="a difference between two variants is called only when every training seed shows it in the same "
          "direction and the exact McNemar test stratified by seed (pooled discordant episodes) gives p < 0.05")
PAPER_VARIANTS = ("full", "no_prompt", "no_grounding", "all_frame_grounding", "point", "direct_overlay",
                  "no_decomposition")
# The paper's numbers, for reference beside ours: real-robot egg task (ID / novel colour / novel
# position, Fig. 5) and the RoboCasa ablation averages (Table 3).
PAPER_EGG = {"full": (77.1, 75.0, 75.0), "no_prompt": (58.3, 29.2, 54.2)}
PAPER_ABLATION = {"no_grounding": 49.4, "all_frame_grounding": 49.5, "point": 47.3, "direct_overlay": 50.8,
                  "full": 53.8}
ABLATION_ORDER = ("no_grounding", "all_frame_grounding", "point", "direct_overlay", "full", "no_decomposition")
LABELS = {"full": "VP-VLA (full)", "no_prompt": "no prompt (QwenOFT-style baseline)",
          "no_grounding": "w/o grounding", "all_frame_grounding": "w/ all-frame grounding",
          "point": "w/ point", "direct_overlay": "w/ direct overlay", "no_decomposition": "w/o decomposition"}


def fair_plan(episodes):
    """make fair: each arm under each of its recipes, trained once (seed 0), on the demo cells."""
    jobs = []
    for variant, recipe in FAIR_RUNS:
        if True:
            run = f"runs/fair/{variant}_{recipe}"
            jobs.append(dict(kind="train", result=f"{run}/train_done.json",
                             command=[PY, "04_train.py", "--variant", variant, "--out", run, "--resume", *RECIPES[recipe]]))
            for split in DEMO_CELLS:
                jobs.append(dict(kind="eval", result=f"runs/fair/eval/{variant}_{recipe}_{split}.json",
                                 needs=f"{run}/train_done.json",
                                 key=dict(variant=variant, train_seed=0, recipe=recipe, cell=split),
                                 command=[PY, "05_rollout.py", "--policy", f"{run}/policy.pt", *CELL_FLAGS[split],
                                          "--episodes", str(episodes), "--seed", "0"]))
    return "results", jobs


def plan(name, episodes, seeds):
    """The jobs of a plan: dicts of kind, result path, command (and for an evaluation: the training
    result it needs). Training comes before the evaluations that need it."""
    if name == "fair":
        return fair_plan(episodes)
    root = "runs/demo" if name == "demo" else "results/paper"
    variants = ("full", "no_prompt") if name == "demo" else PAPER_VARIANTS
    jobs = []
    # seed by seed: a run cut short has every variant at the first seeds rather than some variants at all three
    for seed in seeds:
        for variant in variants:
            run = f"runs/{name}/{variant}_s{seed}"
            # policy.pt appears every few minutes and on Ctrl-C: only train_done.json says training finished
            jobs.append(dict(kind="train", result=f"{run}/train_done.json",
                             command=[PY, "04_train.py", "--variant", variant, "--out", run, "--seed", str(seed),
                                      "--resume", *(PAPER_DEMO_MIX if name == "paper" else [])]))
            cells = PAPER_CELLS if name == "paper" else DEMO_CELLS  # every variant, every seed, every cell
            for split in cells:
                gif = [] if seed != seeds[0] else ["--gif", f"{root}/gifs/{variant}_{split}.gif", "--gif-episodes", "1"]
                # make paper's records are committed as they finish (results/paper/records): they are its resume state
                records = f"{root}/records" if name == "paper" else f"runs/{name}/eval"
                jobs.append(dict(kind="eval", result=f"{records}/{variant}_s{seed}_{split}.json",
                                 needs=f"{run}/train_done.json", key=dict(variant=variant, train_seed=seed, cell=split),
                                 command=[PY, "05_rollout.py", "--policy", f"{run}/policy.pt", *CELL_FLAGS[split],
                                          "--episodes", str(episodes), "--seed", "0", *gif]))
    return root, jobs


def run_jobs(jobs, dry_run, workers=1, log_dir="runs/logs"):
    """Run the jobs not done yet, `workers` at a time; an evaluation waits for the training it needs.

    With one worker the progress bars come to the terminal. With two, each job gets one thread (two
    torch processes that each take both cores slow each other down many times over) and writes its output to
    log_dir/<job>.log; each start and finish is printed. Evaluation is mostly rendering, one core, so
    an evaluation beside a training costs the training little."""
    todo = []
    for i, job in enumerate(jobs, 1):
        done = os.path.exists(job["result"])
        print(f"[{i}/{len(jobs)}] {'done ' if done else ''}{' '.join(job['command'][1:])}", flush=True)
        if not done:
            todo.append(i)
    if dry_run or not todo:
        return
    env = dict(os.environ, **({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"} if workers > 1 else {}))
    os.makedirs(log_dir, exist_ok=True)
    running, finished, t0 = {}, 0, time.time()  # running: job number -> (process, stdout file, start time)
    while todo or running:
        ready = [i for i in todo if not jobs[i - 1].get("needs") or os.path.exists(jobs[i - 1]["needs"])]
        for i in ready[:workers - len(running)]:
            todo.remove(i)
            job = jobs[i - 1]
            # runs/paper/eval/full_s0_id.json -> full_s0_id.eval; runs/paper/full_s0/train_done.json -> full_s0.train
            name = (os.path.splitext(os.path.basename(job["result"]))[0] if job["kind"] == "eval"
                    else os.path.basename(os.path.dirname(job["result"]))) + "." + job["kind"]
            out_path = os.path.join(log_dir, name + ".out")  # an evaluation's JSON line is its last line
            to_file = job["kind"] == "eval" or workers > 1  # one worker: the training log on the terminal
            stdout = open(out_path, "w") if to_file else None
            stderr = open(os.path.join(log_dir, name + ".log"), "w") if workers > 1 else None  # progress bars
            if workers > 1:
                print(f"[{i}/{len(jobs)}] started (log: {stderr.name})", flush=True)
            running[i] = (subprocess.Popen(job["command"], stdout=stdout, stderr=stderr, env=env), out_path, time.time())
        if not running:  # what is left waits for a training that is not in this list of jobs
            missing = sorted({jobs[i - 1]["needs"] for i in todo})
            raise RuntimeError(f"jobs wait for {', '.join(missing)}, which no job produces")
        time.sleep(0.5)
        for i, (process, out_path, start) in list(running.items()):
            if process.poll() is None:
                continue
            del running[i]
            if process.returncode != 0:  # 04_train.py exits 130 when interrupted: no marker then
                for other, *_ in running.values():
                    other.terminate()
                raise subprocess.CalledProcessError(process.returncode, jobs[i - 1]["command"])
            finish(jobs[i - 1], out_path, start)
            finished += 1
            left = len(todo) + len(running)
            print(f"[{i}/{len(jobs)}] finished in {time.time() - start:.0f} s ({finished} done, {left} to go, "
                  f"{(time.time() - t0) / 60:.1f} min)", flush=True)


def run_study(jobs, dry_run, workers, log_dir, again):
    """run_jobs for a study's main -> None when every job ran, else its exit code: 130 on Ctrl-C (the jobs save what
    they have: 04_train.py checkpoints), 1 when a job failed. `again`: the command that resumes."""
    try:
        run_jobs(jobs, dry_run, workers, log_dir)
    except KeyboardInterrupt:
        print(f"\ninterrupted: `{again}` again resumes, skipping finished jobs", file=sys.stderr)
        return 130
    except subprocess.CalledProcessError as error:
        print(f"error: a job failed (exit {error.returncode}): {' '.join(error.cmd[1:])}; its log is in {log_dir}/",
              file=sys.stderr)
        return 1
    return None


def finish(job, out_path, start):
    """A finished job's result file: written last and atomically, so it exists only for a finished run."""
    result = job["result"]
    os.makedirs(os.path.dirname(result) or ".", exist_ok=True)
    if job["kind"] == "train":
        commit, dirty = rollout_lib.code_version()
        record = dict(command=job["command"], wall_s=round(time.time() - start, 1), commit=commit, dirty=dirty)
    else:
        with open(out_path) as f:
            record = json.loads(f.read().strip().splitlines()[-1])
        record.update(job["key"], wall_s=round(time.time() - start, 1))
    with open(result + ".tmp", "w") as f:
        json.dump(record, f)
    os.replace(result + ".tmp", result)


# --- Results ---------------------------------------------------------------------------------------
def load_records(folder, key=("variant", "train_seed", "cell")):
    """eval/*.json -> {(variant, train seed, cell): record}, or keyed by other fields of the record."""
    records = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                record = json.load(f)
            records[tuple(record[k] for k in key)] = record
    return records


def cell(record):
    """'80% [67, 89]', with the egg-carton score (partial credit) or the first half's rate where measured."""
    lo, hi = record["ci95"]
    text = f"{100 * record['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if "mean_credit" in record:
        text += f", score {record['mean_credit']:.2f}"
    if "first_half_rate" in record:
        text += f", first half {100 * record['first_half_rate']:.0f}%"
    return text


def results_markdown(records, title, splits, train_stats=None):
    variants = [v for v in PAPER_VARIANTS if any(k[0] == v for k in records)]
    lines = [f"# {title}", "", *provenance_lib.header(list(records.values()), "tools/experiments.py", True), "",
             "Success rate over 50 seeded episodes per cell (seed 0), with its 95% Wilson "
             "interval. Seed = training seed of the policy.", "",
             "| method | train seed | " + " | ".join(splits) + " |", "|---|---|" + "---|" * len(splits)]
    legend = {"two_step": "two_step: both objects in their trays (first half: the first one)",
              "egg_id": "egg_id / egg_ood: the object in the named grid cell (a cell demos placed into / a "
                        "held-out one); score: the mean partial credit (1 / 0.5 / 0.25 for the cell / a side / "
                        "a diagonal neighbour)"}
    if any(s in splits for s in legend):
        at = next(i for i, line in enumerate(lines) if line.startswith("| method"))  # the legend goes above the table
        lines[at:at] = ["; ".join(text for s, text in legend.items() if s in splits) + ".", ""]
    for variant in variants:
        for seed in sorted({k[1] for k in records if k[0] == variant}):
            row = [cell(records[(variant, seed, s)]) if (variant, seed, s) in records else "-" for s in splits]
            lines.append(f"| {LABELS[variant]} | {seed} | " + " | ".join(row) + " |")
    spread = []
    for variant in variants:
        seeds = sorted({k[1] for k in records if k[0] == variant})
        if len(seeds) > 1:
            for split in splits:
                rates = [100 * records[(variant, s, split)]["success_rate"] for s in seeds if (variant, s, split) in records]
                if len(rates) > 1:
                    mean = sum(rates) / len(rates)
                    sd = math.sqrt(sum((r - mean) ** 2 for r in rates) / (len(rates) - 1))
                    spread.append(f"| {LABELS[variant]} | {split} | {len(rates)} | {mean:.1f} | {sd:.1f} |")
    if spread:
        lines += ["", "Spread over training seeds:", "", "| method | split | seeds | mean % | sd (points) |",
                  "|---|---|---|---|---|"] + spread
    if any(v in PAPER_EGG for v in variants):
        lines += ["", "For reference, the paper's real-robot egg task (in-domain / novel colour / novel position): "
                  + "; ".join(f"{LABELS[v]} {a} / {b} / {c}" for v, (a, b, c) in PAPER_EGG.items()) + "."]
    ablations = [v for v in ABLATION_ORDER if v in variants]
    if len(ablations) >= 2:  # laid out like the paper's Table 3: one column per variant, cells as rows
        seed = min(k[1] for k in records)
        rates = {(v, s): 100 * records[(v, seed, s)]["success_rate"] for v in ablations for s in splits
                 if (v, seed, s) in records}
        lines += ["", f"Ablations (training seed {seed}), success rate in %:", "",
                  "| cell | " + " | ".join(LABELS[v] for v in ablations) + " |", "|---|" + "---|" * len(ablations)]
        lines += [f"| {s} | " + " | ".join(f"{rates[(v, s)]:.0f}" if (v, s) in rates else "-" for v in ablations)
                  + " |" for s in splits]
        common = [s for s in splits if all((v, s) in rates for v in ablations)]  # a fair average: shared cells
        means = [[rates[(v, s)] for s in common] for v in ablations]
        lines.append(f"| **average** ({', '.join(common)}) | " + " | ".join(
            f"**{sum(m) / len(m):.1f}**" if m else "-" for m in means) + " |")
        lines.append("| paper, RoboCasa average (Table 3) | " + " | ".join(
            str(PAPER_ABLATION.get(v, "-")) for v in ablations) + " |")
        lines += paired_table(records, ablations, splits, seed)
    first = min(k[1] for k in records) if records else 0
    lines += ["", f"Why they fail (training seed {first}; every failed episode has a reason):", ""]
    lines += failure_table([(LABELS[v], {s: records[(v, first, s)] for s in splits if (v, first, s) in records})
                            for v in variants], list(splits))
    fallbacks = sum(r.get("planner_fallbacks", 0) for r in records.values())
    lines += ["", f"Planner fallbacks (VLM answers replaced by the rule-based ones) over all cells: {fallbacks}."]
    timing = [(v, r) for (v, seed, s), r in records.items() if s == "id" and seed == min(k[1] for k in records)]
    if timing:
        train_stats = train_stats or {}
        lines += ["", "| method | training minutes | training samples per s | policy ms per chunk | "
                  "control steps per s | planner calls per episode |", "|---|---|---|---|---|---|"]
        for v, r in sorted(timing, key=lambda x: PAPER_VARIANTS.index(x[0])):
            stats = train_stats.get(v, {})
            lines.append(f"| {LABELS[v]} | {stats.get('train_minutes', '-')} | {stats.get('samples_per_s', '-')} | "
                         f"{r.get('policy_ms_per_chunk', '-')} | {r.get('control_steps_per_s', '-')} | "
                         f"{r.get('planner_calls_per_episode', '-')} |")
    return "\n".join(lines) + "\n"


def paired_test(outcomes_a, outcomes_b):
    """McNemar's exact test on two methods' per-episode outcomes (1 success, 0 failure) on the same scenes ->
    (episodes only a solved, episodes only b solved, two-sided p). Episodes both solved or both failed say
    nothing about which method is better; under "no difference" each discordant episode is a fair coin, so p
    is a two-sided binomial tail: 0 vs 6 discordant gives 2 / 2**6 = 0.031."""
    if len(outcomes_a) != len(outcomes_b):
        raise ValueError(f"paired outcomes need the same episodes: {len(outcomes_a)} vs {len(outcomes_b)}")
    only_a = sum(1 for a, b in zip(outcomes_a, outcomes_b) if a and not b)
    only_b = sum(1 for a, b in zip(outcomes_a, outcomes_b) if b and not a)
    n, k = only_a + only_b, min(only_a, only_b)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n) if n else 1.0
    return only_a, only_b, p


def stratified_paired_test(pairs):
    """McNemar's exact test stratified by training seed: pairs = [(outcomes_a, outcomes_b) of one seed, ...] on
    the same scenes -> (episodes only a solved, episodes only b solved, two-sided p), summed over seeds.
    Within a seed, under "no difference" each discordant episode is a fair coin whatever the seed's own
    success rates, so the discordant episodes of all seeds are one binomial(n, 1/2): for matched pairs the
    Mantel-Haenszel test reduces to McNemar's on the pooled discordant counts (Agresti, Categorical Data
    Analysis, 2nd ed., Sec. 10.2), computed here exactly rather than by its chi-square."""
    counts = [paired_test(a, b)[:2] for a, b in pairs]
    only_a, only_b = sum(c[0] for c in counts), sum(c[1] for c in counts)
    n, k = only_a + only_b, min(only_a, only_b)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n) if n else 1.0
    return only_a, only_b, p


def seeds_needed(per_seed_differences, difference=10.0, z_alpha=1.96, z_power=0.84):
    """Training seeds a `difference`-point gap would need to be told from zero at the observed seed-to-seed
    spread (sd of the per-seed differences): n = ((z_0.975 + z_0.8) sd / difference)^2, the normal
    approximation for a two-sided 5% test with 80% power. None when fewer than two seeds give a spread."""
    if len(per_seed_differences) < 2:
        return None
    mean = sum(per_seed_differences) / len(per_seed_differences)
    sd = math.sqrt(sum((d - mean) ** 2 for d in per_seed_differences) / (len(per_seed_differences) - 1))
    return max(2, math.ceil(((z_alpha + z_power) * sd / difference) ** 2))


# --- make paper's report: three seeds per variant, claims only where every seed agrees -------------------
def mean_sd(values):
    mean = sum(values) / len(values)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1)) if len(values) > 1 else 0.0
    return mean, sd


def rule_source(commit=None, root=ROOT):
    """The text of the PAPER_RULE assignment in tools/experiments.py, now or at a commit: "" where the file has
    none, None for a commit this clone does not have (nothing to compare with)."""
    if commit is None:
        with open(os.path.abspath(__file__)) as f:
            source = f.read()
    else:
        done = subprocess.run(["git", "-C", root, "show", f"{commit}:tools/experiments.py"], capture_output=True, text=True)
        if done.returncode:  # no such file at a known commit: no rule there; an unknown commit: nothing to compare
            known = subprocess.run(["git", "-C", root, "cat-file", "-e", f"{commit}^{{commit}}"], capture_output=True)
            return "" if known.returncode == 0 else None
        source = done.stdout
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "PAPER_RULE":
            return ast.get_source_segment(source, node)
    return ""


def rule_problems(records):
    """Records that break PAPER_RULE: another budget in the checkpoint, other scenes, or a commit at which the
    rule read differently. [] when every record was made under the rule this report prints."""
    problems, now = [], rule_source()
    for key, record in sorted(records.items()):
        source = record.get("provenance") or {}
        config = (source.get("checkpoint") or {}).get("train_config") or {}
        changed = [f"{k} {config.get(k)}" for k, v in PAPER_RULE["budget"].items() if config.get(k) != v]
        if source.get("eval_seed") != PAPER_RULE["eval_seed"] or record.get("episodes") != PAPER_RULE["episodes"]:
            changed.append(f"eval seed {source.get('eval_seed')} / {record.get('episodes')} episodes")
        then = rule_source(source["commit"]) if source.get("commit") else None  # None: a commit this clone lacks
        if then is not None and then != now:
            changed.append(f"PAPER_RULE read differently at {source['commit'][:10]}")
        if changed:
            problems.append(f"{'/'.join(map(str, key))}: {', '.join(changed)}")
    return problems


def variant_verdict(records, variant, cells, seeds, rule=None):
    """`variant` against full over `cells`, stratified by seed -> (per-seed differences in points, only full,
    only variant, p, verdict). Called only when every seed of the rule (PAPER_RULE unless another study's rule
    is given) points the same way and p < its alpha."""
    rule = rule or PAPER_RULE
    diffs, pairs = [], []
    for seed in seeds:
        both = [(records[("full", seed, c)], records[(variant, seed, c)]) for c in cells
                if ("full", seed, c) in records and (variant, seed, c) in records]
        if len(both) < len(cells):
            continue
        full_out = [o for f, _ in both for o in f["outcomes"]]
        other_out = [o for _, v in both for o in v["outcomes"]]
        diffs.append(100 * (sum(full_out) - sum(other_out)) / len(full_out))
        pairs.append((full_out, other_out))
    if not pairs:
        return diffs, 0, 0, 1.0, "not measured"
    only_full, only_other, p = stratified_paired_test(pairs)
    agree = all(d > 0 for d in diffs) or all(d < 0 for d in diffs)
    if len(diffs) == len(rule["training_seeds"]) and agree and p < rule["alpha"]:
        verdict = "full better" if diffs[0] > 0 else f"{variant} better"
    else:
        needed = seeds_needed(diffs)
        verdict = (f"not resolved with {len(diffs)} seed{'s' * (len(diffs) != 1)}"
                   + (f" (a 10-point gap would need ~{needed} seeds at this spread)" if needed else ""))
    return diffs, only_full, only_other, p, verdict


def paper_markdown(records, allow_mixed=False, wall_minutes=None):
    """make paper's RESULTS.md: the rule, the records' commits, per-seed values beside the mean, the verdict of
    each variant against full, Table 3 beside ours, and why episodes failed."""
    seeds = sorted({k[1] for k in records})
    variants = [v for v in PAPER_VARIANTS if any(k[0] == v for k in records)]
    budget = ", ".join(f"{k} {v}" for k, v in PAPER_RULE["budget"].items())
    lines = ["# make paper: every ablation with three training seeds", "",
             f"The rule, fixed in `tools/experiments.py` (`PAPER_RULE`) before the run: every variant gets the same "
             f"budget ({budget}), training seeds {', '.join(map(str, PAPER_RULE['training_seeds']))}, and the same "
             f"{PAPER_RULE['episodes']} seeded scenes per cell (evaluation seed {PAPER_RULE['eval_seed']}). "
             f"A claim: {PAPER_RULE['claim']}.", ""]
    lines += provenance_lib.header(list(records.values()), "tools/experiments.py", allow_mixed)
    problems = rule_problems(records)
    lines += ["", "Every record was made under this rule (checked from each record's checkpoint, scenes and commit)."
              if not problems else "**Records that break the rule:** " + "; ".join(problems)]
    total = len(PAPER_VARIANTS) * len(PAPER_RULE["training_seeds"]) * len(PAPER_CELLS)
    lines += ["", f"{len(records)} of {total} cells measured" + (f"; wall time {wall_minutes:.0f} min." if wall_minutes
                                                                  else ".")]
    lines += ["", "## Success rate per cell, in %: mean over seeds (seed 0 / 1 / 2)", "",
              "| variant | " + " | ".join(PAPER_CELLS) + " |", "|---|" + "---|" * len(PAPER_CELLS)]
    for v in variants:
        row = []
        for c in PAPER_CELLS:
            rates = [100 * records[(v, s, c)]["success_rate"] for s in seeds if (v, s, c) in records]
            row.append(f"{mean_sd(rates)[0]:.1f} ({' / '.join(f'{r:.0f}' for r in rates)})" if rates else "-")
        lines.append(f"| {LABELS[v]} | " + " | ".join(row) + " |")
    if records:
        lines += ["", "![make paper: every cell, bars the mean over seeds, dots each seed](results.png)"]
    # the cells every variant has at every seed it has so far (a run in progress has more seeds of some)
    seeds_of = {v: [s for s in seeds if any(k[:2] == (v, s) for k in records)] for v in variants}
    common = [c for c in PAPER_CELLS if all((v, s, c) in records for v in variants for s in seeds_of[v])]
    average = lambda v: [100 * sum(records[(v, s, c)]["successes"] for c in common) / sum(
        records[(v, s, c)]["episodes"] for c in common) for s in seeds_of[v]]  # one value per seed
    if "full" in variants and common:
        lines += ["", f"## Each variant against full, over the cells every variant has ({', '.join(common)})", "",
                  "Per seed: full's success minus the variant's, in points, over all episodes of these cells. "
                  "Pooled: episodes only full solved / only the variant solved, summed over seeds, and the exact "
                  "McNemar test stratified by seed.", "",
                  "| variant | mean % (sd) | full minus variant, per seed | pooled only full / only variant, p | verdict |",
                  "|---|---|---|---|---|"]
        for v in variants:
            per_seed = average(v)
            mean, sd = mean_sd(per_seed)
            spread = f"{mean:.1f} ({sd:.1f}, {len(per_seed)} seeds)" if len(per_seed) > 1 else f"{mean:.1f} (one seed)"
            if v == "full":
                lines.append(f"| {LABELS[v]} | {spread} | - | - | - |")
                continue
            diffs, only_full, only_other, p, verdict = variant_verdict(records, v, common, seeds)
            lines.append(f"| {LABELS[v]} | {spread} | {' / '.join(f'{d:+.1f}' for d in diffs)} | "
                         f"{only_full} / {only_other}, {p_text(p)} | {verdict} |")
        ablations = [v for v in ABLATION_ORDER if v in variants]
        lines += ["", "## Beside the paper's Table 3 (RoboCasa averages; ours: the mean over seeds of the average "
                  "above)", "", "| | " + " | ".join(LABELS[v] for v in ablations) + " |", "|---|" + "---|" * len(ablations)]
        ours = {v: mean_sd(average(v))[0] for v in ablations}
        lines.append("| ours | " + " | ".join(f"{ours[v]:.1f}" for v in ablations) + " |")
        lines.append("| paper, Table 3 | " + " | ".join(str(PAPER_ABLATION.get(v, "-")) for v in ablations) + " |")
    summed = {}
    for (v, s, c), r in records.items():
        for reason, count in r.get("failures", {}).items():
            summed.setdefault(v, {}).setdefault(c, {}).setdefault("failures", {})
            summed[v][c]["failures"][reason] = summed[v][c]["failures"].get(reason, 0) + count
    lines += ["", "## Why they fail (failed episodes summed over seeds, by reason)", ""]
    lines += failure_table([(LABELS[v], {c: summed.get(v, {}).get(c, {"failures": {}}) for c in PAPER_CELLS
                                         if any((v, s, c) in records for s in seeds)}) for v in variants], list(PAPER_CELLS))
    fallbacks = sum(r.get("planner_fallbacks", 0) for r in records.values())
    lines += ["", f"Planner fallbacks (VLM answers replaced by the rule-based ones) over all cells: {fallbacks}."]
    return "\n".join(lines) + "\n"


def paired_text(full, other):
    """Two records of the same cell -> 'only full / only the other solved, p', or '-' where either has no
    per-episode outcomes (a missing record, or one written before outcomes were kept)."""
    if "outcomes" not in (full or {}) or "outcomes" not in (other or {}):
        return "-"
    only_full, only_other, p = paired_test(full["outcomes"], other["outcomes"])
    return f"{only_full} / {only_other}, {p_text(p)}"


def paired_table(records, variants, splits, seed):
    """Each variant against full on the same seeded scenes, per cell (paired_text)."""
    paired = lambda v, s: paired_text(records.get(("full", seed, s)), records.get((v, seed, s)))
    others = [v for v in variants if v != "full"]
    if "full" not in variants or not others:
        return []
    return ["", "Paired against full, episode by episode (McNemar's exact test): episodes only full solved / "
            "episodes only the ablation solved, and the two-sided exact p; ** marks p < 0.05.", "",
            "| cell | " + " | ".join(LABELS[v] for v in others) + " |", "|---|" + "---|" * len(others)] + [
            f"| {s} | " + " | ".join(paired(v, s) for v in others) + " |" for s in splits]


def p_text(p):
    """'p = 0.031', 'p < 0.001'; ** marks p < 0.05."""
    return ("p < 0.001" if p < 0.001 else f"p = {p:.3f}") + (" **" if p < 0.05 else "")


REASONS = ("wrong_object", "wrong_container", "wrong_cell", "missed_grasp", "dropped", "dropped_off_table",
           "timeout", "arm_stuck", "grounding_failed")


def failures_text(record):
    """'wrong_object 12, missed_grasp 3': the failure reasons of one cell, most frequent first."""
    failures = sorted(record.get("failures", {}).items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{reason} {count}" for reason, count in failures) or "none"


def failure_table(rows, cells):
    """rows: [(label, {cell: record})] -> a markdown table of failure reasons per cell."""
    lines = ["| method | " + " | ".join(cells) + " |", "|---|" + "---|" * len(cells)]
    for label, by_cell in rows:
        lines.append(f"| {label} | " + " | ".join(failures_text(by_cell[c]) if c in by_cell else "-" for c in cells) + " |")
    return lines


def load_fair(folder="runs/fair/eval"):
    """{(variant, recipe, cell): record} of make fair's evaluations."""
    return load_records(folder, key=("variant", "recipe", "cell"))


def headline_recipes(records):
    """Each arm's recipe with the best in-distribution score (mean of id and pick_id), chosen on id
    cells only; the out-of-distribution cells never enter the choice. A tie goes to the recipe that
    comes first in RECIPES (the fewest changes: plain first), the same rule for both arms."""
    best = {}
    for variant, recipes in FAIR_RECIPES.items():
        scored = [(sum(records[(variant, r, c)]["success_rate"] for c in ("id", "pick_id")) / 2, -list(RECIPES).index(r), r)
                  for r in recipes if all((variant, r, c) in records for c in ("id", "pick_id"))]
        if scored:
            best[variant] = max(scored)[2]
    return best


# What make fair's committed records cannot say themselves: they were written before records named their commit.
FAIR_RUN = dict(commit="1c45702", started="2026-12-13 11:13 UTC",
                rule_change=dict(commit="e700512", at="2026-12-13 11:37 UTC"))
# The extra measurements beside make fair, on its `full` plain checkpoint: file in results/fair_extra -> what ran
FAIR_EXTRA = (("full_plain_id_color", "id", "color", "finger"),
              ("full_plain_ood_color_color", "ood_color", "color", "finger"),
              ("full_plain_ood_position_color", "ood_position", "color", "finger"),
              ("full_plain_ood_position_finger", "ood_position", "sim", "finger"),
              ("full_plain_ood_position_gripper", "ood_position", "sim", "gripper"))


def fair_markdown(records, extra=None):
    """make fair's RESULTS.md: every arm under every recipe, the headline by the rule in headline_recipes (and
    how that rule came to be), why episodes failed, and the measurements beside it (results/fair_extra)."""
    rate = lambda r: f"{100 * r['success_rate']:.0f}"
    lines = ["# make fair: both arms under every training recipe", "",
             "Both arms have the same architecture (an encoder conditioned on the instruction), the same demos (200 "
             "one-step + 200 pick), the same 4000 steps and learning rates; they differ only in what the method gives "
             "them (the baseline sees no prompt image and has no grounding loss). 50 seeded episodes per cell (seed "
             "0), training seed 0 only: see `make paper` for three seeds.", ""]
    lines += provenance_lib.header(list(records.values()), "tools/experiments.py", True)
    if records and all(provenance_lib.commit_of(r) is None for r in records.values()):
        lines.append(f"The run's log names commit `{FAIR_RUN['commit']}` (started {FAIR_RUN['started']}).")
    if any("outcomes" not in r for r in records.values()):
        lines.append("These records keep success counts and failure reasons but **no per-episode outcomes** (they "
                     "were written before records kept them), so this study's arms cannot be paired episode by "
                     "episode; `make efficiency` and `make paper` can.")
    lines += ["", "## Every arm under every recipe (success rate in %)", "",
              "| arm | recipe | " + " | ".join(DEMO_CELLS) + " |", "|---|---|" + "---|" * len(DEMO_CELLS)]
    for variant, recipes in FAIR_RECIPES.items():
        for recipe in recipes:
            cells = [rate(records[(variant, recipe, c)]) if (variant, recipe, c) in records else "-" for c in DEMO_CELLS]
            lines.append(f"| {variant} | {recipe} (`{' '.join(RECIPES[recipe])}`) | " + " | ".join(cells) + " |")
    best = headline_recipes(records)
    if best:
        lines += ["", "## Headline: each arm at its best recipe in distribution", "",
                  "The recipe of each arm is the one with the highest mean of `id` and `pick_id`; the "
                  "out-of-distribution cells were never used to choose it. A tie goes to the recipe with the fewest "
                  "changes (the order of the grid above: plain first), for both arms alike.", "",
                  "| arm (recipe) | " + " | ".join(DEMO_CELLS) + " |", "|---|" + "---|" * len(DEMO_CELLS)]
        for variant, recipe in best.items():
            cells = []
            for c in DEMO_CELLS:
                r = records.get((variant, recipe, c))
                cells.append("-" if r is None else f"{rate(r)} [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]")
            lines.append(f"| {LABELS[variant]} ({recipe}) | " + " | ".join(cells) + " |")
        lines += [f"| *paper, real-robot egg task: {LABELS[v]}* | - | - | - | " + " | ".join(f"*{x}*" for x in PAPER_EGG[v]) + " |"
                  for v in ("full", "no_prompt")]
        first = {v: recipes[0] for v, recipes in FAIR_RECIPES.items()}  # the tie-break the run started with
        at_start = {v: max((sum(records[(v, r, c)]["success_rate"] for c in ("id", "pick_id")) / 2, -i, r)
                           for i, r in enumerate(FAIR_RECIPES[v]) if all((v, r, c) in records for c in ("id", "pick_id")))[2]
                    for v in best}
        if at_start != best:
            changed = [v for v in best if at_start[v] != best[v]]
            lines += ["", "**How this rule came to be.** The tie-break above was set at commit "
                      f"`{FAIR_RUN['rule_change']['commit']}` ({FAIR_RUN['rule_change']['at']}), after this run had "
                      f"started at `{FAIR_RUN['commit']}` ({FAIR_RUN['started']}). The rule in force at the start gave a "
                      "tie to each arm's first recipe in run order (" + ", ".join(f"{v}: {first[v]}" for v in best)
                      + ") and would have picked " + "; ".join(
                          f"{at_start[v]} for {v} (" + " / ".join(rate(records[(v, at_start[v], c)]) for c in DEMO_CELLS)
                          + f") instead of {best[v]}" for v in changed)
                      + ". The change lowered the method's headline, so it did not favour VP-VLA, but a rule that picks "
                      "a headline must be fixed before the run: `make paper` fixes its rule in code (`PAPER_RULE`) and "
                      "checks every record against it."]
        lines += ["", "Without instruction conditioning (an encoder that never sees the words), the baseline "
                  "trained on one-step demos alone could not read the instruction: it scored 2 / 4 / 2% on id / "
                  "ood_color / ood_position, where VP-VLA scored 80 / 82 / 82% (`make demo` at commit 0502e44). Conditioning the encoder on the words "
                  "(FiLM) is what makes the baseline a fair opponent."]
        lines += ["", "## Why they fail (headline recipes)", ""]
        lines += failure_table([(f"{LABELS[v]} ({r})", {c: records[(v, r, c)] for c in DEMO_CELLS if (v, r, c) in records})
                                for v, r in best.items()], DEMO_CELLS)
    extra = extra or {}
    rows = [(name, cell_name, grounder, completion) for name, cell_name, grounder, completion in FAIR_EXTRA if name in extra]
    if rows:
        lines += ["", "## Grounding from pixels, and the missed-grasp check (`full` plain, 50 episodes, seed 0)", "",
                  "`--grounder color` finds objects from camera pixels alone (HSV against the colour table) instead of "
                  "the simulator's segmentation; `--completion gripper` judges a grasp by the gripper state only, blind "
                  "to a grasp that closed on air, where the default (`finger`) reads the finger opening.", "",
                  "| record | cell | grounder | completion check | success | failures | episodes with a second grasp "
                  "(successes) |", "|---|---|---|---|---|---|---|"]
        grid, same = records.get(("full", "plain", "ood_position")), extra.get("full_plain_ood_position_finger")
        if grid and same:  # the same flags, other code: say so rather than let two numbers disagree silently
            lines[-2:-2] = ["These records come from later code than the grid above (after the planner learned to "
                            "keep the pick prompt after a grasp on air), and name no commit either: compare them with "
                            f"each other. `full` plain on ood_position, same flags: {rate(grid)}% in the grid, "
                            f"{rate(same)}% here.", ""]
        for name, cell_name, grounder, completion in rows:
            r = extra[name]
            lines.append(f"| `{name}` | {cell_name} | {grounder} | {completion} | {rate(r)}% | {failures_text(r)} | "
                         f"{r.get('retried', '-')} ({r.get('retried_successes', '-')}) |")
    shifted = {k: r for k, r in extra.items() if k.startswith("shift4_")}
    if shifted:
        lines += ["", "## Random-shift augmentation (`04_train.py --shift-px 4`, not a recipe of the grid above)", "",
                  "| arm | " + " | ".join(DEMO_CELLS) + " |", "|---|" + "---|" * len(DEMO_CELLS)]
        for v in ("full", "no_prompt"):
            lines.append(f"| {LABELS[v]} | " + " | ".join(rate(shifted[f"shift4_{v}_{c}"]) if f"shift4_{v}_{c}" in shifted
                                                            else "-" for c in DEMO_CELLS) + " |")
    return "\n".join(lines) + "\n"


def load_extra(folder="results/fair_extra"):
    """{file name without .json: record} of the measurements beside make fair."""
    extra = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                extra[name[:-5]] = json.load(f)
    return extra


def write_chart(records, splits, path):
    """Grouped bars: one group per cell, one bar per method. One training seed: its rate with the 95% interval;
    several: the mean over seeds, with a dot for each seed (the spread a claim has to beat)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    seeds = sorted({k[1] for k in records})
    variants = [v for v in PAPER_VARIANTS if any(k[0] == v for k in records)]
    width = 0.8 / max(1, len(variants))
    fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(splits), 3.4))
    labelled = set()  # each method named once in the legend
    for i, v in enumerate(variants):
        for j, s in enumerate(splits):
            found = [records[(v, seed, s)] for seed in seeds if (v, seed, s) in records]  # no bar: not run
            if not found:
                continue
            rates, x = [100 * r["success_rate"] for r in found], j + i * width
            err = None if len(found) > 1 else [[rates[0] - 100 * found[0]["ci95"][0]], [100 * found[0]["ci95"][1] - rates[0]]]
            ax.bar(x, sum(rates) / len(rates), width, yerr=err, capsize=2, color=f"C{i}",
                   label=None if v in labelled else LABELS[v])
            labelled.add(v)
            if len(found) > 1:
                ax.plot([x] * len(rates), rates, "k.", markersize=3)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(splits))], splits)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    if len(seeds) > 1:
        ax.set_title(f"bars: the mean over training seeds {', '.join(map(str, seeds))}; dots: each seed", fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass
class Config:
    plan: str = ""  # demo (full + no_prompt, the headline cells) | paper (every ablation) | fair (every recipe)
    dry_run: bool = False  # list the commands, run nothing
    report: bool = False  # run nothing; write RESULTS.md from finished runs
    episodes: int = 50  # evaluation episodes per cell
    seeds: str = "0"  # training seeds, comma-separated (paper: 0,1,2)
    workers: int = 1  # jobs at a time, one thread each if > 1 (paper: 2)
    fair_records: str = "runs/fair/eval"  # make fair: the folder of its records (the committed ones: results/fair)
    mix_commits: bool = False  # put records of commits whose code differs in one table (marked) instead of refusing
    POSITIONAL = ("plan",)  # `python tools/experiments.py demo`

    def __post_init__(self):  # each value against what it means (00_world.check: a UserError naming the flag)
        world_lib.check(self, plan=world_lib.one_of(("demo", "paper", "fair")), episodes=world_lib.at_least(1),
                        workers=world_lib.at_least(1))
        if not re.fullmatch(r"\d+(,\d+)*", self.seeds):
            raise world_lib.UserError(f"--seeds must be comma-separated integers such as 0,1,2, got {self.seeds!r}")


def parse_config(argv):
    return world_lib.parse_flags(argv, Config)


def main(args):
    seeds = [int(s) for s in args.seeds.split(",")]
    root, jobs = plan(args.plan, args.episodes, seeds)
    start = time.time()
    failed = run_study(jobs, args.dry_run or args.report, args.workers, f"runs/{args.plan}/logs",
                       f"python tools/experiments.py {args.plan}")
    if failed is not None:
        return failed
    if args.dry_run:
        return 0
    if args.plan == "fair":
        os.makedirs(root, exist_ok=True)
        records = load_fair(args.fair_records)
        os.makedirs("results/fair", exist_ok=True)
        with open("results/fair/RESULTS.md", "w") as f:
            f.write(fair_markdown(records, load_extra()))
        best = headline_recipes(records)
        if best:  # the headline rows as a chart, in the layout of make paper's
            write_chart({(v, 0, c): r for (v, rec, c), r in records.items() if best.get(v) == rec}, DEMO_CELLS,
                        "results/fair/fair.png")
        print(f"wrote results/fair/RESULTS.md ({(time.time() - start) / 60:.1f} min)")
        return 0
    if args.plan == "paper":
        records = load_records(f"{root}/records")
        os.makedirs(root, exist_ok=True)
        wall = provenance_lib.run_minutes(0.0 if args.report else (time.time() - start) / 60, f"{root}/run.json")
        try:
            text = paper_markdown(records, args.mix_commits, wall)
        except provenance_lib.MixedCommits as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        os.makedirs(root, exist_ok=True)
        with open(os.path.join(root, "RESULTS.md"), "w") as f:
            f.write(text)
        if records:
            write_chart(records, PAPER_CELLS, os.path.join(root, "results.png"))
        print(f"wrote {root}/RESULTS.md ({(time.time() - start) / 60:.1f} min)")
        return 0
    records = load_records(f"runs/{args.plan}/eval")
    splits = DEMO_CELLS
    train_stats = {}
    for variant in PAPER_VARIANTS:
        path = f"runs/{args.plan}/{variant}_s{seeds[0]}/train_stats.json"
        if os.path.exists(path):
            with open(path) as f:
                train_stats[variant] = json.load(f)
    os.makedirs(root, exist_ok=True)
    finished = sum(os.path.exists(job["result"]) for job in jobs if job["kind"] == "eval")
    total = sum(job["kind"] == "eval" for job in jobs)
    with open(os.path.join(root, "RESULTS.md"), "w") as f:
        f.write(results_markdown(records, f"vp-vla-mini: {args.plan} results", splits, train_stats))
        if finished < total:  # a partial run says so, in the file itself
            f.write(f"\nPartial run: {finished} of {total} evaluation cells finished; `make {args.plan}` "
                    "resumes the rest.\n")
    if records:
        write_chart(records, splits, os.path.join(root, "results.png"))
    print(f"wrote {root}/RESULTS.md ({(time.time() - start) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(world_lib.run(main, parse_config))
