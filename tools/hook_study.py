"""tools/hook_study.py: the tool-use study behind `make hook` (the paper's appendix "Additional Demonstration
to Tool-Use Manipulation Tasks": pick up a spoon, scoop beans from one bowl, pour them into another).

Here the task is tasks/hook.py (its docstring says why a hook and not a spoon): the hand grasps a hook once
and keeps it closed while the hook lifts a basket of beans into one of two bins. The gripper's event of Eq. 2
fires once, at the grasp; the paper marks the later subtask boundaries by the hand rising (01_planner's
z_rise). The arms, evaluated on the same seeded scenes of id, ood_color and ood_position:

    full                 VP-VLA, its planner on the task's z_rise events: the prompts move hook, basket, bin
    full_gripper_events  the same checkpoints with --event gripper: one event, at the grasp, so the prompts
                         never move past the basket (the crosshair stays on it while it is carried to a bin)
    no_prompt            the QwenOFT-style baseline, trained on the same demos with the same budget

Each trained arm gets the budget fixed below in HOOK_RULE before any run, at training seeds 0, 1 and 2; a
difference is decided over training seeds (stats.compare: its 95% interval over seeds and scenes excludes 0).

    python tools/hook_study.py --workers 2      # run (or resume) the study, then write the report
    python tools/hook_study.py --dry-run        # the plan: every training and evaluation, in order
    python tools/hook_study.py --report         # run nothing; the report from the records so far

Records (one JSON per cell, per-episode outcomes) go to results/hook/records/, the report to
results/hook/RESULTS.md, the figure to results/hook/hook.png, the key frames of one demo to
results/hook/key_frames.png, a GIF of each arm to results/hook/gifs/; checkpoints stay in runs/hook/ and the
demos in data/demos_hook/ (neither committed).
"""

import importlib
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import provenance as provenance_lib  # noqa: E402  (the records' commits, the rule check)
import report as report_lib  # noqa: E402  (the tables, the chart)
import runner  # noqa: E402  (the plan, the job runner, the record loader)
import stats  # noqa: E402  (the seed-level verdict)

world_lib = runner.world_lib
from support import cli  # noqa: E402  (the command line every script shares)

Config = runner.StudyConfig  # the flags every declared study shares: tools/runner.py's StudyConfig


def parse_config(argv):
    return runner.parse_study_config(argv, about=__doc__)  # --help opens with this file's docstring


CELLS = ("id", "ood_color", "ood_position")  # tasks/hook.py's SPLITS
# arm -> (its checkpoint's variant, 05_rollout's --event: "" = the task's own, z_rise): the gripper arm runs
# full's checkpoints
ARMS = {"full": ("full", ""), "full_gripper_events": ("full", "gripper"), "no_prompt": ("no_prompt", "")}
SHORT = {"full_gripper_events": "gripper events", "no_prompt": "baseline"}  # a verdict's name for the arm
# The rule of this study, fixed in code before its run; the report prints it and checks each record against
# it. 120 demos: a little over the paper's 106 episodes; recording one costs ~2.8 s (~80 control steps), so
# all of them ~6 min. 4000 steps of 32 samples: make paper's budget (~13 passes over ~9,600 frames), ~10 min
# for full and ~5 for no_prompt with one thread; the paper trained 50k steps of 32 on its 106 episodes.
# Training seeds as make paper's. `claim` is the decision rule the run was fixed with; the report re-analyses
# by stats.compare and says so.
HOOK_RULE = dict(
    budget=dict(
        demos=0,
        hook_demos=120,
        steps=4000,
        batch=32,
        key_batch=8,
        lr_omega=5e-4,
        lr_psi=1e-3,
        word_dropout=0.0,
        miss_fraction=0.1,
    ),
    training_seeds=(0, 1, 2),
    eval_seed=0,
    episodes=50,
    alpha=0.05,
    claim="full is called better or worse than another arm (on a cell, or over all three) only "
    "when every training seed shows it in the same direction and the exact McNemar test "
    "stratified by seed (pooled discordant episodes) gives p < 0.05: make paper's rule",
)
PAPER = {"full": 50, "no_prompt": 30}  # the paper's scoop-beans table: VP-VLA 50%, QwenOFT 30% (real robot)
# Seed by seed, both trainings, then each cell of every arm (the gripper-events arm evaluates full's
# checkpoints); a GIF of each arm on id at the first seed.
HOOK = runner.Study(
    "hook",
    arms=ARMS,
    cells={cell: ["--task", "hook", "--split", cell] for cell in CELLS},
    rule=HOOK_RULE,
    train=("--seed", "{seed}", "--resume", "{budget}"),
    gif_cells=("id",),
    key="arm",
    paper=("paper (real robot)", PAPER),
)
ROOT, RECORDS, DEMO = "results/hook", "results/hook/records", "data/demos_hook/episode_00000.npz"
LABELS = {
    "full": "VP-VLA (full), z_rise events",
    "full_gripper_events": "VP-VLA (full), gripper events only",
    "no_prompt": "no prompt (baseline)",
}


# --- The report ----------------------------------------------------------------------------------------
def rule_problems(records, rule=HOOK_RULE):
    """Records whose checkpoint was trained, whose scenes were drawn, or whose planner event was chosen
    otherwise than the rule and the arm say."""

    def arm_and_task(key, record):
        arm, seed, cell = key
        source = record.get("provenance") or {}
        config = (source.get("checkpoint") or {}).get("train_config") or {}
        changed = [] if config.get("variant") == ARMS[arm][0] else [f"checkpoint {config.get('variant')}"]
        if (source.get("task"), source.get("split")) != ("hook", cell):
            changed.append(f"task {source.get('task')} {source.get('split')}")
        event = runner.flag_value(source.get("command") or [], "--event", "")
        return changed + ([f"--event {event or 'not given'}"] if event != ARMS[arm][1] else [])

    return provenance_lib.rule_problems(records, rule, arm_and_task)


def report_markdown(
    records, train_stats=None, wall_minutes=None, allow_mixed=False, key_frames=None, rule=HOOK_RULE
):
    """records: {(arm, training seed, cell): record} -> RESULTS.md. key_frames: write_key_frames' rows."""
    seeds = list(rule["training_seeds"])
    lines = [
        "# make hook: tool use, with the planner's events at the hand's rises",
        "",
        '"Pick up the hook, then put the yellow basket in the red bin" (`tasks/hook.py`): the '
        "gripper closes once, on the hook, and stays closed while the hook lifts a basket of beans into "
        "one of two bins. The planner's gripper event fires once, at that grasp; the paper's tool-use "
        "appendix marks the later subtask boundaries by the end effector rising (`01_planner.py`'s "
        "`z_rise`). `full_gripper_events` runs full's checkpoints with `--event gripper`: its prompts "
        "never move past the basket.",
        "",
        f"The rule, fixed in `tools/hook_study.py` (`HOOK_RULE`) before the run: both trained arms get "
        f"the same budget ({report_lib.budget_text(rule['budget'])}) at training seeds "
        f"{', '.join(map(str, seeds))}, and every arm meets the same {rule['episodes']} seeded scenes "
        f"per cell (evaluation seed {rule['eval_seed']}).",
        "",
    ]
    planned = len(ARMS) * len(seeds) * len(CELLS)
    lines += report_lib.opening(
        records,
        "tools/hook_study.py",
        allow_mixed,
        planned,
        wall_minutes,
        provenance_lib.same_episodes(ROOT),
        rule_problems(records, rule),
        "checkpoint, scenes and command",
    )
    if key_frames:
        lines += [
            "",
            "## The key frames of one demo (the annotation the policies train on)",
            "",
            "At t = 0 and at each rise the stub VLM names the next subtask; the crosshair marks the "
            "object to act on, the box the place to put it (`02_prompts.annotate`; the JSON is the "
            "grounding loss's target):",
            "",
            "![key frames of a hook demo](key_frames.png)",
            "",
            *report_lib.head("t", "hand z (m)", "subtask", "target JSON"),
        ]
        lines += [
            report_lib.row(r["t"], f"{r['z_m']:.3f}", r["subtask"], f"`{r['json']}`") for r in key_frames
        ]
    lines += [
        "",
        "## Success rate, in %: the mean over seeds (seed 0 / 1 / 2), beside the paper's",
        "",
        *report_lib.head("arm", *CELLS, "all cells", "paper (real robot)"),
    ]
    for arm in ARMS:
        every = report_lib.success(records, arm, CELLS, seeds)
        all_cells = "-" if every is None else f"{every:.1f}"
        lines.append(
            report_lib.rates_row(records, arm, LABELS[arm], CELLS, seeds, all_cells, PAPER.get(arm, "-"))
        )
    lines += [
        "",
        "Why they fail (failed episodes summed over seeds): tool_dropped, the hook left the hand; "
        "spilled, beans outside the basket and the bin; wrong_container, the basket in the other bin; "
        "missed_grasp, the hand closed on nothing; timeout, none of these.",
        "",
    ]
    lines += report_lib.failures_over_seeds(records, ARMS, CELLS, LABELS)
    lines += [
        "",
        "## Paired on the same scenes: full against each other arm",
        "",
        stats.reanalysis(rule),
        "",
        "Per seed: full's success minus the other arm's, in points. P(full > other): the chance that a "
        "random training seed of full scores above one of the other arm (rliable's probability of "
        "improvement).",
        "",
        *report_lib.head("full against", "cells", *stats.VERDICT_COLUMNS),
    ]
    for arm in ("full_gripper_events", "no_prompt"):
        for cells in [[c] for c in CELLS] + [list(CELLS)]:
            result = stats.compare(records, "full", arm, cells, seeds)
            lines.append(
                report_lib.row(
                    LABELS[arm],
                    ", ".join(cells) if len(cells) == 1 else "all cells",
                    *stats.verdict_cells(result, {arm: SHORT[arm]}),
                )
            )
    if records:
        lines += ["", "![make hook](hook.png)"]
    gif_cell = HOOK.gif_cells[0]
    lines += report_lib.gif_lines(
        ROOT,
        ARMS,
        LABELS,
        gif_cell,
        f"The first {gif_cell} episode of training seed {seeds[0]}, each arm. "
        "The phase line under the images turns red at a planner event: with z_rise events at each rise, the "
        "prompt moving from the hook to the basket to the bin; with gripper events once, at the grasp, and "
        "the crosshair stays on the basket while it is carried. The baseline has no prompt panel.",
    )
    kept = train_stats or {}
    if kept or records:
        rows = [
            (LABELS[arm], kept.get(f"{variant}_s{seeds[0]}", {}), records.get((arm, seeds[0], "id")) or {})
            for arm, (variant, _) in ARMS.items()
        ]
        lines += [
            "",
            f"Costs (training seed {seeds[0]}, the id cell):",
            "",
            *report_lib.cost_table("arm", rows),
        ]
    return "\n".join(lines) + "\n"


def write_figure(records, path=f"{ROOT}/hook.png"):
    """Grouped bars: one group per cell, one bar per arm (the mean over seeds), each seed a dot; the paper's
    real-robot numbers as dashed lines."""
    reference = {
        arm: (f"paper, {'VP-VLA' if arm == 'full' else 'QwenOFT'}: {value}%", value)
        for arm, value in PAPER.items()
    }
    report_lib.write_chart(
        records,
        list(CELLS),
        path,
        list(ARMS),
        LABELS,
        reference,
        "make hook (tasks/hook.py): bars the mean over training seeds, dots each seed",
    )


def write_key_frames(demo_path, png_path):
    """The key frames of one recorded hook demo, each with the prompt the policy sees drawn on it, as one PNG
    strip -> [{"t", "z_m", "subtask", "json"}] of each key frame (02_prompts.annotate picks the task's z_rise
    events)."""
    import cv2

    prompts = importlib.import_module("02_prompts")
    episode = world_lib.load_episode(demo_path)
    frames = prompts.annotate(episode)
    rows, panels = [], []
    for t, frame in enumerate(frames):
        if frame["key_frame"]:
            rows.append(
                dict(t=t, z_m=float(episode["ee_pos"][t][2]), subtask=frame["subtask"], json=frame["json"])
            )
            panel = prompts.prompt_image(episode["third"][t], frame)  # (224, 224, 3), the prompt at full size
            caption = [f"t={t}, hand z {rows[-1]['z_m']:.2f} m", frame["subtask"]]
            panels.append(cv2.copyMakeBorder(panel, 36, 0, 0, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255)))
            for k, text in enumerate(caption):
                cv2.putText(
                    panels[-1],
                    text,
                    (4, 14 + 16 * k),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.4,
                    (0, 0, 0),
                    1,
                    cv2.LINE_AA,
                )
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    cv2.imwrite(png_path, cv2.cvtColor(cv2.hconcat(panels), cv2.COLOR_RGB2BGR))
    return rows


def kept_key_frames(path=f"{ROOT}/key_frames.json"):
    """write_key_frames of the first hook demo where data/ has it (the rows kept in results/ beside the PNG),
    else the rows kept by an earlier run: data/ is not committed, and the report must be regenerated from what
    is."""
    if os.path.exists(DEMO):
        rows = write_key_frames(DEMO, f"{ROOT}/key_frames.png")
        with open(path, "w") as f:
            json.dump(rows, f, indent=1)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def report_with_key_frames(records, train_stats, wall_minutes, allow_mixed):
    """report_markdown with the key frames of the first hook demo (kept_key_frames)."""
    return report_markdown(records, train_stats, wall_minutes, allow_mixed, kept_key_frames())


def main(args):
    return runner.study_main(HOOK, args, report_with_key_frames, write_figure, "make hook")


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
