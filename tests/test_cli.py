"""The command line every chapter and tool shares (00_world.parse_flags and run): `--help` shows each
Config field as a flag, one line with the comment 00_world.field_help reads and its default (the valid
choices of enumerated flags are not listed yet: an expected failure); a bad flag or value of any kind exits
with code 2 and one line that names the flag, never a traceback."""
import dataclasses
import glob
import importlib
import inspect
import os
import re
import subprocess
import sys

import pytest
import torch

from conftest import ROOT, load

W = load("00_world")
sys.path.insert(0, os.path.join(ROOT, "tools"))

# Every script with a command line, and the dataclasses its flags come from.
SCRIPTS = {"00_world.py": ("Config",), "tasks/__main__.py": ("Config",), "01_planner.py": ("Config",),
           "02_prompts.py": ("Config",),
           "03_policy.py": ("Config", "DemoFlags"), "04_train.py": ("Config",), "05_rollout.py": ("Config",),
           "tools/bench.py": ("Config",), "tools/dump.py": ("Config",), "tools/experiments.py": ("Config",),
           "tools/hook_study.py": ("Config",), "tools/sort_study.py": ("Config",), "tools/stats.py": ("Config",),
           "tools/train_ab.py": ("Config",), "tools/pnp_calibration.py": ("Config",)}
# One value per rule that each script checks, and the flag (or positional argument) the error must name.
BAD_VALUES = {
    "00_world.py": [(["--steps", "0"], "--steps")],
    "tasks/__main__.py": [(["--episodes", "0"], "--episodes"),
                          (["--miss-fraction", "1.5"], "--miss-fraction"), (["--split", "mars"], "--split"),
                          (["--task", "juggle"], "--task"), (["recrd"], "command")],
    "01_planner.py": [(["--event", "force"], "--event"), (["--debounce", "0"], "--debounce"),
                      (["--vlm", "gpt"], "--vlm"), (["--timeout-s", "0"], "--timeout-s")],
    "02_prompts.py": [(["--style", "star"], "--style"), (["--overlay", "top"], "--overlay"),
                      (["--grounder", "sam"], "--grounder"), (["--bench", "-1"], "--bench")],
    "03_policy.py": [(["--variant", "nope"], "--variant"), (["--precision", "fp16"], "--precision"),
                     (["--latency-calls", "0"], "--latency-calls"), (["--conv-channels", "12"], "--conv-channels"),
                     (["--resolution", "8"], "--resolution")],
    "04_train.py": [(["--lambda-ground", "-1"], "--lambda-ground"), (["--word-dropout", "2"], "--word-dropout"),
                    (["--demos", "one_step=0"], "--demos"),  # and no other family: nothing to train on
                    (["--demos", "one_step"], "--demos"), (["--demos", "juggle=3"], "--demos"),
                    (["--shift-px", "40"], "--shift-px"), (["--variant", "nope"], "--variant"),
                    (["--steps", "0"], "--steps"), (["--precision", "fp16"], "--precision")],
    "05_rollout.py": [(["--episodes", "0"], "--episodes"), (["--split", "mars"], "--split"),
                      (["--colors", "red,chartreuse"], "--colors"), (["--shapes", "sphere"], "--shapes"),
                      (["--user-box", "1,2"], "--user-box"), (["--completion", "magic"], "--completion"),
                      (["--task", "sort", "--split", "ood_color"], "--split"),
                      (["--policy", "x.pt", "--task", "sort", "--grounder", "color"], "--grounder")],
    "tools/bench.py": [(["--episodes", "3"], "--episodes")],  # no flags at all
    "tools/dump.py": [(["--commits", "HEAD"], "--commits")],
    "tools/experiments.py": [(["demo", "--workers", "0"], "--workers"), (["nope"], "plan"), ([], "plan"),
                             (["demo", "--seeds", "0,x"], "--seeds"), (["demo", "--episodes", "0"], "--episodes")],
    "tools/hook_study.py": [(["--workers", "0"], "--workers")],
    "tools/sort_study.py": [(["--workers", "0"], "--workers")],
    "tools/stats.py": [(["--studies", "0"], "--studies"), (["--seeds", "3,x"], "--seeds"), (["--seeds", "1,3"], "--seeds")],
    "tools/train_ab.py": [(["--before", "/nonexistent"], "--before"), (["--before", ROOT, "--batch", "2"], "--batch")],
    "tools/pnp_calibration.py": [(["--episodes", "0"], "--episodes"), (["walk"], "command")],
}


def module_of(script):
    if script == "tasks/__main__.py":  # python -m tasks
        return importlib.import_module("tasks.__main__")
    return load(script[:-3]) if "/" not in script else importlib.import_module(os.path.basename(script)[:-3])


def command_of(script):
    return [sys.executable, "-m", "tasks"] if script == "tasks/__main__.py" else [sys.executable, script]


def configs_of(script):
    return [getattr(module_of(script), name) for name in SCRIPTS[script]]


def flag_of(cls, name):
    return name if name in getattr(cls, "POSITIONAL", ()) else "--" + name.replace("_", "-")


def exit_and_stderr(script, argv, capsys):
    """00_world.run on a script's parse_config, in this process, with a main that must never be reached."""
    reached = lambda *configs: pytest.fail(f"{script} {argv}: the bad value was accepted")
    code = W.run(reached, module_of(script).parse_config, argv)
    return code, capsys.readouterr().err


def test_every_script_with_a_command_line_is_listed():
    paths = glob.glob(os.path.join(ROOT, "[0-9][0-9]_*.py")) + glob.glob(os.path.join(ROOT, "tools", "*.py"))
    paths += glob.glob(os.path.join(ROOT, "tasks", "*.py"))
    with_main = [os.path.relpath(p, ROOT) for p in paths if 'if __name__ == "__main__":' in open(p).read()]
    assert sorted(with_main) == sorted(SCRIPTS)


def help_lines(script, capsys):
    """The lines `python SCRIPT --help` prints, from the script's own parse_config, in this process."""
    with pytest.raises(SystemExit) as exited:
        module_of(script).parse_config(["--help"])
    out = capsys.readouterr()
    assert exited.value.code == 0 and out.err == "", out.err
    return out.out.splitlines()


def help_line(lines, flag):
    """The help line of `flag`, whitespace collapsed, or None."""
    words = [line.split() for line in lines]
    return next((" ".join(w) for w in words if w and w[0].rstrip(",") == flag), None)


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_is_one_line_per_field_its_comment_then_its_default(script, capsys):
    """Each field's --help line is the rule's product: the flag, then exactly the comment 00_world.field_help
    reads for the field (never empty), then "(default: ...)"."""
    lines = help_lines(script, capsys)
    for cls in configs_of(script):
        helps = W.field_help(cls)
        for field in dataclasses.fields(cls):
            flag, comment = flag_of(cls, field.name), helps.get(field.name, "")
            line = help_line(lines, flag)
            assert line is not None, f"{script}: no --help line for {flag}"
            assert comment, f"{script}: {cls.__name__}.{field.name} has no comment to be its help"
            assert line.endswith(" " + " ".join(f"{comment} (default: {field.default!r})".split())), line


def enumerated_flags():
    """(script, flag, valid choices from the registry that defines them) of every enumerated flag."""
    tasks, policy = load("tasks"), load("03_policy")
    splits = sorted({split for name in tasks.TASKS for split in tasks.get(name).TASK.splits})
    registries = {"task": list(tasks.TASKS), "split": splits, "variant": list(policy.VARIANTS),
                  "grounder": ["sim", "color"], "event": ["gripper", "z_rise"]}  # these two: tuples in Config
    return [(script, flag_of(cls, name), registries[name]) for script in SCRIPTS for cls in configs_of(script)
            for name in registries if name in {f.name for f in dataclasses.fields(cls)}]


@pytest.mark.xfail(strict=True, reason="the hand-built command line of 00_world.parse_flags shows a field's "
                   "comment and default, not the choices its rule accepts (a library built from the Config, "
                   "such as tyro, lists them)")
def test_help_lists_the_valid_choices_of_each_enumerated_flag(capsys):
    """--task, --split, --variant, --grounder and --event: each help line names every valid choice, taken
    from the registry that defines them (tasks.TASKS, the tasks' splits, 03_policy.VARIANTS), so it cannot
    go stale when a task, split or variant is added."""
    flags = enumerated_flags()
    assert {flag for _, flag, _ in flags} == {"--task", "--split", "--variant", "--grounder", "--event"}
    missing = []
    for script, flag, choices in flags:
        line = help_line(help_lines(script, capsys), flag)
        missing += [(script, flag, choice) for choice in choices if not re.search(rf"\b{choice}\b", line)]
    assert not missing, missing


@pytest.mark.slow
def test_the_help_of_a_script_run_as_a_program_is_what_its_parse_config_prints(capsys):
    """The in-process help above is what `python 05_rollout.py --help` prints (one subprocess, not one a
    script)."""
    done = subprocess.run([sys.executable, "05_rollout.py", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.splitlines()[1:] == help_lines("05_rollout.py", capsys)[1:]  # after "usage: PROG ..."


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_bad_value_of_each_rule_is_one_line_naming_its_flag(script, capsys):
    for argv, flag in BAD_VALUES[script]:
        code, err = exit_and_stderr(script, argv, capsys)
        assert code == 2 and err.count("\n") == 1 and err.startswith("error: ") and flag in err, (argv, err)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_number_flag_given_text_an_unknown_flag_and_a_missing_value_are_one_line(script, capsys):
    for cls in configs_of(script):
        for field in dataclasses.fields(cls):
            flag = flag_of(cls, field.name)
            kinds = [[flag, "x"]] if type(field.default) in (int, float) and flag.startswith("--") else []
            kinds += [[flag]] if type(field.default) in (int, float, str) and flag.startswith("--") else []
            for argv in kinds:
                code, err = exit_and_stderr(script, argv, capsys)
                assert code == 2 and err.count("\n") == 1 and f"argument {flag}" in err, (argv, err)
    code, err = exit_and_stderr(script, ["--no-such-flag", "1"], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("error: unrecognized arguments: --no-such-flag")


@pytest.mark.slow
def test_every_script_itself_exits_2_with_one_line_and_no_traceback():
    """Each script as a program, on its first bad value; all started at once, as each mostly imports torch."""
    procs = {script: subprocess.Popen([*command_of(script), *BAD_VALUES[script][0][0]], cwd=ROOT, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE) for script in SCRIPTS}
    for script, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        flag = BAD_VALUES[script][0][1]
        assert proc.returncode == 2 and stdout == "" and "Traceback" not in stderr, (script, stderr)
        assert stderr.count("\n") == 1 and stderr.startswith("error: ") and flag in stderr, (script, stderr)


@dataclasses.dataclass
class Tiny:
    url: str = "http://host/#anchor"  # a '#' inside a string is no comment
    steps: int = 3  # how many steps; the comment goes on
    #   on the next line, and the next
    scale: float | None = None  # unset: the default scale
    loud: bool = False  # say more
    quiet: bool = True  # say less
    POSITIONAL = ()

    def __post_init__(self):
        W.check(self, steps=W.at_least(1), scale=W.between(0, 1))


def test_flags_of_a_small_config_parse_types_switches_and_help():
    assert W.field_help(Tiny) == {"url": "a '#' inside a string is no comment",
                                  "steps": "how many steps; the comment goes on on the next line, and the next",
                                  "scale": "unset: the default scale", "loud": "say more", "quiet": "say less"}
    assert W.parse_flags([], Tiny) == Tiny()
    parsed = W.parse_flags(["--steps", "7", "--scale", "0.5", "--loud", "--no-quiet", "--url", "x"], Tiny)
    assert parsed == Tiny(url="x", steps=7, scale=0.5, loud=True, quiet=False)
    with pytest.raises(W.UserError, match=r"^--scale must be in \[0, 1\], got 2$"):
        W.parse_flags(["--scale", "2"], Tiny)
    with pytest.raises(W.UserError, match=r"^--steps must be >= 1, got 0$"):
        Tiny(steps=0)  # the same rules when a notebook builds the Config itself


def test_the_checkpointed_config_holds_no_demo_switch_and_older_checkpoints_still_load(tmp_path):
    policy_lib = load("03_policy")
    switches = {f.name for f in dataclasses.fields(policy_lib.DemoFlags)}
    assert switches and not switches & {f.name for f in dataclasses.fields(policy_lib.Config)}
    policy = policy_lib.VPPolicy(policy_lib.Config(), policy_lib.demo_vocab())
    path = str(tmp_path / "policy.pt")
    policy_lib.save_checkpoint(path, policy)
    ckpt = torch.load(path, weights_only=True)
    assert not switches & set(ckpt["config"])
    ckpt["config"].update(train_bench=False, latency_calls=200)  # what checkpoints with the switches hold
    torch.save(ckpt, path)
    loaded, _ = policy_lib.load_checkpoint(path)
    assert loaded.cfg == policy.cfg
