"""The command line every chapter and tool shares (support/cli.py, on tyro): `--help` shows each Config field
as a flag with the docstring under the field and its default, and the choices of every flag with a fixed set,
read from the registries that define them (a task added to tasks.TASKS shows up); a bad flag or value of any
kind exits with code 2 and one line that names the flag, never a traceback; a flag name means one thing in
every script."""

import ast
import dataclasses
import glob
import importlib
import importlib.util
import inspect
import os
import re
import subprocess
import sys
import textwrap
import typing

import pytest
import torch
from conftest import ROOT, load

W = load("00_world")
cli = importlib.import_module("support.cli")
sys.path.insert(0, os.path.join(ROOT, "tools"))

CHAPTERS = {
    "00_world.py": ("Config",),
    "tasks/__main__.py": ("Config",),
    "01_planner.py": ("Config",),
    "02_prompts.py": ("Config",),
    "03_policy.py": ("Config", "DemoFlags"),
    "04_train.py": ("Config",),
    "05_rollout.py": ("Config",),
}
TOOLS = {
    f"tools/{name}.py": ("Config",)
    for name in (
        "bench",
        "dump",
        "experiments",
        "hook_study",
        "sort_study",
        "stats",
        "train_ab",
        "pnp_calibration",
        "pnp_study",
    )
}
SCRIPTS = {**CHAPTERS, **TOOLS}  # every script with a command line, and the dataclasses its flags come from
# One value per rule that each script checks, and the flag (or positional argument) the error must name.
BAD_VALUES = {
    "00_world.py": [(["--steps", "0"], "--steps")],
    "tasks/__main__.py": [
        (["--episodes", "0"], "--episodes"),
        (["--miss-fraction", "1.5"], "--miss-fraction"),
        (["--split", "mars"], "--split"),
        (["--task", "juggle"], "--task"),
        (["recrd"], "command"),
    ],
    "01_planner.py": [
        (["--event", "force"], "--event"),
        (["--debounce", "0"], "--debounce"),
        (["--vlm", "gpt"], "--vlm"),
        (["--timeout-s", "0"], "--timeout-s"),
    ],
    "02_prompts.py": [
        (["--style", "star"], "--style"),
        (["--overlay", "top"], "--overlay"),
        (["--grounder", "sam"], "--grounder"),
        (["--bench", "-1"], "--bench"),
    ],
    "03_policy.py": [
        (["--variant", "nope"], "--variant"),
        (["--precision", "fp16"], "--precision"),
        (["--latency-calls", "0"], "--latency-calls"),
        (["--conv-channels", "12"], "--conv-channels"),
        (["--resolution", "8"], "--resolution"),
    ],
    "04_train.py": [
        (["--lambda-ground", "-1"], "--lambda-ground"),
        (["--word-dropout", "2"], "--word-dropout"),
        (["--demos", "one_step=0"], "--demos"),  # and no other family: nothing to train on
        (["--demos", "one_step"], "--demos"),
        (["--demos", "juggle=3"], "--demos"),
        (["--shift-px", "40"], "--shift-px"),
        (["--variant", "nope"], "--variant"),
        (["--steps", "0"], "--steps"),
        (["--precision", "fp16"], "--precision"),
    ],
    "05_rollout.py": [
        (["--episodes", "0"], "--episodes"),
        (["--split", "mars"], "--split"),
        (["--colors", "red,chartreuse"], "--colors"),
        (["--shapes", "sphere"], "--shapes"),
        (["--user-box", "1,2"], "--user-box"),
        (["--completion", "magic"], "--completion"),
        (["--task", "sort", "--split", "ood_color"], "--split"),
        (["--policy", "x.pt", "--task", "sort", "--grounder", "color"], "--grounder"),
        (["--vlm", "openai", "--retries", "-1"], "--retries"),
        (["--vlm", "openai", "--timeout-s", "0"], "--timeout-s"),
        (["--timeout-s", "5"], "--timeout-s"),  # a flag of --vlm openai's server, without it
        (["--policy", "x.pt", "--event", "lift"], "--event"),
    ],
    "tools/bench.py": [(["--episodes", "3"], "--episodes")],  # no flags at all
    "tools/dump.py": [(["--commits", "HEAD"], "--commits")],
    "tools/experiments.py": [
        (["demo", "--workers", "0"], "--workers"),
        (["nope"], "plan"),
        ([], "plan"),
        (["demo", "--seeds", "0,x"], "--seeds"),
        (["demo", "--episodes", "0"], "--episodes"),
    ],
    "tools/hook_study.py": [(["--workers", "0"], "--workers")],
    "tools/sort_study.py": [(["--workers", "0"], "--workers")],
    "tools/pnp_study.py": [(["--workers", "0"], "--workers")],
    "tools/stats.py": [
        (["--simulations", "0"], "--simulations"),
        (["--seed-counts", "3,x"], "--seed-counts"),
        (["--seed-counts", "1,3"], "--seed-counts"),
    ],
    "tools/train_ab.py": [
        (["--before", "/nonexistent"], "--before"),
        (["--before", ROOT, "--batch", "2"], "--batch"),
    ],
    "tools/pnp_calibration.py": [
        (["--episodes", "0"], "--episodes"),
        (["walk"], "subcommand"),
        (["grasp-tolerance", "--axes", "left"], "--axes"),
        (["picture", "--scales", "9"], "--scales"),
    ],
}


def module_of(script):
    if script == "tasks/__main__.py":  # python -m tasks
        return importlib.import_module("tasks.__main__")
    return load(script[:-3]) if "/" not in script else importlib.import_module(os.path.basename(script)[:-3])


def command_of(script):
    return [sys.executable, "-m", "tasks"] if script == "tasks/__main__.py" else [sys.executable, script]


def configs_of(script, module=None):
    return [getattr(module or module_of(script), name) for name in SCRIPTS[script]]


def is_positional(cls, name):
    return cli.Positional in typing.get_args(typing.get_type_hints(cls, include_extras=True)[name])[1:]


def flag_of(cls, name):
    return name if is_positional(cls, name) else "--" + name.replace("_", "-")


def exit_and_stderr(script, argv, capsys):
    """cli.run on a script's parse_config, in this process, with a main that must never be reached."""
    reached = lambda *configs: pytest.fail(f"{script} {argv}: the bad value was accepted")
    code = cli.run(reached, module_of(script).parse_config, argv)
    return code, capsys.readouterr().err


def test_every_script_with_a_command_line_is_listed():
    paths = glob.glob(os.path.join(ROOT, "[0-9][0-9]_*.py")) + glob.glob(os.path.join(ROOT, "tools", "*.py"))
    paths += glob.glob(os.path.join(ROOT, "tasks", "*.py"))
    with_main = [os.path.relpath(p, ROOT) for p in paths if 'if __name__ == "__main__":' in open(p).read()]
    assert sorted(with_main) == sorted(SCRIPTS)


def help_text(parse_config, capsys):
    """What `--help` prints, from a script's own parse_config, in this process (exit 0, no error)."""
    with pytest.raises(SystemExit) as exited:
        parse_config(["--help"])
    out = capsys.readouterr()
    assert exited.value.code in (0, None) and out.err == "", out.err
    return out.out


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s.startswith("tools/")])
def test_each_tools_help_opens_with_its_own_docstring(script, capsys):
    """Three studies share one Config (tools/runner.py's); each one's help still says what that study is."""
    module = module_of(script)
    opening = " ".join(module.__doc__.strip().split("\n\n")[0].split())[:60]
    assert opening in " ".join(help_text(module.parse_config, capsys).split())


def help_entries(text):
    """{flag or positional name: its help entry, whitespace collapsed}, from tyro's help (boxed on a terminal,
    plain otherwise): an entry starts on a line that starts with a flag (or a [POSITIONAL]); the lines under
    it, up to the next entry, a blank line or a group's title, continue it."""
    entries, current = {}, None
    for line in text.splitlines():
        inner = line.strip().strip("│").rstrip() if line.lstrip().startswith("│") else line.rstrip()
        starts = re.match(r" {1,2}(-[-\w]+|\[\w+\])", inner)
        if not inner.strip() or set(inner.strip()) <= set("-─") or re.match(r" ?[\w╭╰]", inner):
            current = None  # a blank line, a group's title or rule: the entry has ended
        elif starts:
            current = starts[1].strip("[]")
            entries[current] = ""
        if current is not None:
            entries[current] += " " + inner
    return {flag: " ".join(entry.split()) for flag, entry in entries.items()}


def entries_of(script, capsys, module=None):
    entries = help_entries(help_text((module or module_of(script)).parse_config, capsys))
    for cls in configs_of(script, module):  # positional entries are named by their metavar (the field's name)
        for field in dataclasses.fields(cls):
            if is_positional(cls, field.name):
                entries[field.name] = entries.pop(field.name.upper())
    return entries


def field_docstrings(cls):
    """{field: the docstring under it}, read from the class's source with ast (not with tyro's reader)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {
        node.target.id: " ".join(after.value.value.split())
        for node, after in zip(body, body[1:])
        if isinstance(node, ast.AnnAssign)
        and isinstance(after, ast.Expr)
        and isinstance(after.value, ast.Constant)
        and isinstance(after.value.value, str)
    }


def computed_help(cls, name):
    """The help a field's type carries (cli.helped: text built from a registry), or None."""
    kind = typing.get_type_hints(cls, include_extras=True)[name]
    return next(
        (
            " ".join(extra.help.split())
            for extra in getattr(kind, "__metadata__", ())
            if getattr(extra, "help", None)
        ),
        None,
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_exits_0_and_shows_every_field_with_its_default(script, capsys):
    entries = entries_of(script, capsys)
    for cls in configs_of(script):
        for field in dataclasses.fields(cls):
            entry = entries.get(flag_of(cls, field.name))
            assert entry is not None, f"{script}: no --help entry for {flag_of(cls, field.name)}"
            default = (
                repr(field.default)
                if isinstance(field.default, str) and (not field.default or " " in field.default)
                else str(field.default)
            )
            assert entry.replace(" ", "").endswith(f"(default:{default})".replace(" ", "")), entry  # wraps


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_help_of_each_flag_is_the_docstring_under_its_field(script, capsys):
    """Every field of a chapter or tool has its help: the docstring under it (read here with ast), or a help
    its type builds from a registry (cli.helped); a trailing comment is no help."""
    entries = entries_of(script, capsys)
    for cls in configs_of(script):
        docs = field_docstrings(cls)
        for field in dataclasses.fields(cls):
            text = docs.get(field.name) or computed_help(cls, field.name)
            assert text, f"{script}: {cls.__name__}.{field.name} has no docstring to be its help"
            assert text in entries[flag_of(cls, field.name)], (text, entries[flag_of(cls, field.name)])


def choices_of(cls, name):
    """The values a field's type allows, if it is a Literal (or a Literal or None), else None."""
    kind = typing.get_type_hints(cls)[name]
    kinds = [k for k in (kind, *typing.get_args(kind)) if typing.get_origin(k) is typing.Literal]
    return [v for k in kinds for v in typing.get_args(k)] if kinds else None


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_lists_the_choices_of_every_flag_with_a_fixed_set(script, capsys):
    entries = entries_of(script, capsys)
    for cls in configs_of(script):
        for field in dataclasses.fields(cls):
            for choice in choices_of(cls, field.name) or []:
                entry = entries[flag_of(cls, field.name)]
                assert re.search(rf"\b{choice}\b", entry), (script, field.name, choice)


def registries():
    """{flag: its valid choices, from the registry that defines them}."""
    tasks = load("tasks")
    splits = sorted({split for name in tasks.TASKS for split in tasks.get(name).TASK.splits})
    return {
        "--task": list(tasks.TASKS),
        "--split": splits,
        "--variant": list(load("03_policy").VARIANTS),
        "--grounder": list(load("02_prompts").GROUNDERS),
        "--event": list(load("01_planner").EVENTS),
        "--vlm": list(load("01_planner").VLMS),
        "--precision": list(load("03_policy").PRECISIONS),
        "--colors": list(W.COLORS),
        "--shapes": list(W.SHAPES),
    }


def missing_choices(scripts, capsys, modules=None):
    """(script, flag, choice) of every registry choice missing from a flag's help entry."""
    modules, missing, seen = modules or {}, [], set()
    for script in scripts:
        entries = entries_of(script, capsys, modules.get(script))
        for flag, names in registries().items():
            if flag in entries:
                seen.add(flag)
                missing += [
                    (script, flag, n)
                    for n in names
                    if not re.search(rf"(?<![\w-]){n}(?![\w-])", entries[flag])
                ]
    assert seen == set(registries()), f"no script has {set(registries()) - seen}"
    return missing


def test_help_lists_the_choices_of_each_registry(capsys):
    """--task, --split, --variant, --grounder, --event, ...: each help entry names every valid choice, taken
    from the registry that defines them (tasks.TASKS, the tasks' splits, 03_policy.VARIANTS, ...)."""
    assert not missing_choices(CHAPTERS, capsys)


def fresh_module(script, name, monkeypatch):
    """The script imported anew (its Config types are built at import), under a name of its own."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, script))
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)
    spec.loader.exec_module(module)
    return module


def test_a_task_or_variant_added_to_its_registry_shows_in_the_help(capsys, monkeypatch):
    """Register a new task (with pick's module) and a new variant: the scripts, imported anew, list them, and
    the new task's splits; nothing to edit in a Config. (A help written by hand would not list them.)"""
    tasks, policy = load("tasks"), load("03_policy")
    monkeypatch.setitem(tasks.TASKS, "juggle", "tasks.pick")
    monkeypatch.setitem(policy.VARIANTS, "no_film_at_all", policy.VARIANTS["full"])
    scripts = ("tasks/__main__.py", "03_policy.py", "04_train.py", "05_rollout.py")
    modules = {
        s: fresh_module(s, f"fresh_{i}", monkeypatch) for i, s in enumerate(scripts) if s != "03_policy.py"
    }
    # 03_policy's own Config reads VARIANTS when the flags are parsed, so the loaded module is the one to ask
    assert not missing_choices(scripts, capsys, modules)
    entries = entries_of("05_rollout.py", capsys, modules["05_rollout.py"])
    assert "juggle" in entries["--task"] and "juggle" in entries["--split"]
    assert "no_film_at_all" in entries_of("04_train.py", capsys, modules["04_train.py"])["--variant"]
    assert modules["05_rollout.py"].parse_config(["--task", "juggle", "--split", "ood_cell"]).task == "juggle"


@pytest.mark.slow
def test_the_help_of_a_script_run_as_a_program_is_what_its_parse_config_prints(capsys):
    """The in-process help above is what `python 05_rollout.py --help` prints (one subprocess, not one a
    script)."""
    done = subprocess.run(
        [sys.executable, "05_rollout.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and done.stderr == ""
    in_process = help_text(module_of("05_rollout.py").parse_config, capsys)
    assert help_entries(done.stdout) == help_entries(in_process)


def one_line_error(code, err, flag):
    return code == 2 and err.count("\n") == 1 and err.startswith("error: ") and flag in err


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_bad_value_of_each_rule_is_one_line_naming_its_flag(script, capsys):
    for argv, flag in BAD_VALUES[script]:
        code, err = exit_and_stderr(script, argv, capsys)
        assert one_line_error(code, err, flag), (argv, err)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_word_for_a_number_or_a_choice_a_missing_value_and_an_unknown_flag_are_one_line(script, capsys):
    for cls in configs_of(script):
        hints = typing.get_type_hints(cls)
        for field in dataclasses.fields(cls):
            flag = flag_of(cls, field.name)
            if flag.startswith("--") and hints[field.name] is not bool:
                wants_word = choices_of(cls, field.name) or type(field.default) in (int, float)
                for argv in [[flag, "x"]] * bool(wants_word) + [[flag]]:
                    code, err = exit_and_stderr(script, argv, capsys)
                    assert one_line_error(code, err, flag), (argv, err)
    code, err = exit_and_stderr(script, ["--no-such-flag", "1"], capsys)
    assert one_line_error(code, err, "--no-such-flag") and "unrecognized" in err, err


@pytest.mark.parametrize("script", ["05_rollout.py", "tasks/__main__.py", "tools/experiments.py"])
def test_errors_stay_one_line_without_tyros_error_hook(script, capsys, monkeypatch):
    """tyro's parse-error hook is private: without it, tyro's boxed message is condensed to one line."""
    monkeypatch.setattr(cli, "tyro_errors", None)
    for argv, flag in BAD_VALUES[script] + [(["--no-such-flag"], "--no-such-flag")]:
        code, err = exit_and_stderr(script, argv, capsys)
        assert one_line_error(code, err, flag), (argv, err)


@pytest.mark.slow
def test_every_script_itself_exits_2_with_one_line_and_no_traceback():
    """Each script as a program, on its first bad value; all started at once, as each mostly imports torch."""
    procs = {
        script: subprocess.Popen(
            [*command_of(script), *BAD_VALUES[script][0][0]],
            cwd=ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for script in SCRIPTS
    }
    for script, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        flag = BAD_VALUES[script][0][1]
        assert stdout == "" and "Traceback" not in stderr, (script, stderr)
        assert one_line_error(proc.returncode, stderr, flag), (script, stderr)


# --- One meaning per flag name ----------------------------------------------------------------------------
def without_none(kind):
    args = typing.get_args(kind)
    rest = [k for k in args if k is not type(None)] if type(None) in args else []
    return typing.Union[tuple(rest)] if rest else kind


def test_a_flag_name_has_one_type_and_one_set_of_choices_in_every_script():
    """--seed, --event, --split, --vlm, ...: the same name takes the same kind of value everywhere (None, "not
    set", aside)."""
    kinds = {}
    for script in SCRIPTS:
        for cls in configs_of(script):
            for name, kind in typing.get_type_hints(cls).items():
                if name in {f.name for f in dataclasses.fields(cls)}:
                    kinds.setdefault(name, {}).setdefault(str(without_none(kind)), []).append(script)
    assert not {name: k for name, k in kinds.items() if len(k) > 1}


def test_out_is_a_folder_booleans_are_pairs_and_lists_are_one_comma_separated_value(capsys):
    for script in SCRIPTS:
        entries = entries_of(script, capsys)
        for cls in configs_of(script):
            hints = typing.get_type_hints(cls)
            for field in dataclasses.fields(cls):
                flag, kind = flag_of(cls, field.name), hints[field.name]
                if field.name == "out":  # a folder: no file name in its default, and its help says so
                    folder = not os.path.splitext(field.default)[1] and "folder" in entries[flag]
                    assert folder, (script, flag)
                if kind is bool:
                    assert entries[flag].startswith(f"{flag}, --no-{flag[2:]} "), (script, entries[flag])
                assert typing.get_origin(without_none(kind)) not in (list, tuple, dict, set), (script, flag)


def test_every_list_flag_splits_the_same_way():
    assert cli.split_list(" red, blue,,") == ["red", "blue"]
    rollout, train = load("05_rollout"), load("04_train")
    assert rollout.parse_config(["--colors", "red, blue", "--policy", "expert"]).colors == "red, blue"
    assert rollout.scene_names(rollout.parse_config(["--colors", "red, blue,"]))[0] == ["red", "blue"]
    assert train.demo_counts("one_step=2, pick=3,") == {"one_step": 2, "pick": 3}


# --- support/cli.py on small Configs ----------------------------------------------------------------------
@dataclasses.dataclass
class Tiny:
    """Not the help: the module's docstring opens it."""

    command: cli.Positional[typing.Literal["go", "stop"]] = "go"
    """what to do"""
    url: str = "http://host/#anchor"
    """a '#' inside a string is no comment"""
    steps: int = 3  # a trailing comment is no help
    """how many steps; the docstring goes on
    on the next line, and the next"""
    scale: float | None = None
    """unset: the default scale"""
    loud: bool = False
    """say more"""
    quiet: bool = True
    """say less"""
    kind: cli.choices({"a": 1, "b": 2}) = "a"
    """a key of a registry"""

    def __post_init__(self):
        cli.check(self, steps=cli.at_least(1), scale=cli.between(0, 1))


def test_flags_of_a_small_config_parse_types_switches_positionals_and_choices(capsys):
    assert cli.parse([], Tiny) == Tiny()
    parsed = cli.parse(
        ["stop", "--steps", "7", "--scale", "0.5", "--loud", "--no-quiet", "--url", "x", "--kind", "b"], Tiny
    )
    assert parsed == Tiny(command="stop", url="x", steps=7, scale=0.5, loud=True, quiet=False, kind="b")
    assert cli.parse(["--no-loud", "--quiet"], Tiny) == Tiny()  # each switch has both forms
    for argv, message in (
        (["--scale", "2"], r"^--scale must be in \[0, 1\], got 2$"),
        (["--kind", "c"], r"^--kind must be one of a, b, got 'c'$"),
        (["halt"], r"^command must be one of go, stop, got 'halt'$"),
        (["--steps", "x"], r"^argument --steps: expected INT, got 'x'$"),
        (["--steps"], r"^argument --steps: expected INT$"),
        (["--nope", "1"], r"^unrecognized arguments: --nope 1$"),
    ):
        with pytest.raises(cli.UserError, match=message):
            cli.parse(argv, Tiny)
    with pytest.raises(cli.UserError, match=r"^--steps must be >= 1, got 0$"):
        Tiny(steps=0)  # the same rules when a notebook builds the Config itself
    with pytest.raises(cli.UserError, match=r"^--kind must be one of a, b, got 'z'$"):
        Tiny(kind="z")  # choices too
    entries = help_entries(help_text(lambda argv: cli.parse(argv, Tiny), capsys))
    assert entries["--steps"] == (
        "--steps INT how many steps; the docstring goes on on the next line, and the next (default: 3)"
    )
    assert entries["--kind"] == "--kind {a,b} a key of a registry (default: a)"
    assert entries["COMMAND"] == "[COMMAND] what to do (default: go)"


def test_run_prints_one_line_for_a_users_mistake_in_main_and_returns_0_for_help(capsys):
    def main(cfg):
        raise cli.UserError("no such file: x.pt")

    assert cli.run(main, Tiny, []) == 2 and capsys.readouterr().err == "error: no such file: x.pt\n"
    assert cli.run(main, Tiny, ["--help"]) == 0 and "what to do" in capsys.readouterr().out
    assert W.UserError is cli.UserError  # tasks/ raise it through 00_world
    assert not hasattr(W, "run") and not hasattr(W, "parse_flags")  # the command line lives in support/ only
    assert not hasattr(cli, "parse_flags")  # one parser: help from docstrings, positionals typed Positional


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


# --- Every tools command written down in the repository still means what it says ----------------------------
QUOTED = re.compile(r"(?:\$\(PY\)|python) (tools/\w+\.py)([^\n`'\"|;(){}#\\]*)")
# The Makefile's targets, as the Configs their tools command must build (make paper: three seeds, two jobs).
MAKE_TARGETS = {
    "demo": ("tools/experiments.py", dict(plan="demo", workers=2)),
    "paper": ("tools/experiments.py", dict(plan="paper", seeds="0,1,2", workers=2)),
    "sort": ("tools/sort_study.py", dict(workers=2)),
    "hook": ("tools/hook_study.py", dict(workers=2)),
    "pnp-calibration": ("tools/pnp_calibration.py", dict(subcommand="run")),
    "paper-pnp": ("tools/pnp_study.py", dict(workers=2)),
    "sort-recipes": ("tools/sort_study.py", dict(recipes=True, workers=2)),
    "hook-recipes": ("tools/hook_study.py", dict(recipes=True, workers=2)),
    "stats": ("tools/stats.py", {}),
    "bench": ("tools/bench.py", {}),
}


def make_targets():
    """{target: (tools script, argv)} of every Makefile recipe line that runs a tool."""
    found, target = {}, None
    with open(os.path.join(ROOT, "Makefile")) as f:
        for line in f:
            if re.match(r"^[\w-]+:", line):
                target = line.split(":")[0]
            elif line.startswith("\t") and (match := QUOTED.search(line)):
                found[target] = (match[1], match[2].split())
    return found


def quoted_tool_commands():
    """(file, script, argv) of each tools command that the Makefile, README, docs, notebooks, results/ and the
    tools' own docstrings write down (python tools/x.py ..., up to a quote, a bracket or a comment)."""
    paths = ["Makefile", "README.md", *glob.glob("docs/*.md", root_dir=ROOT)]
    paths += glob.glob("notebooks/*.ipynb", root_dir=ROOT)
    paths += glob.glob("results/**/*.md", root_dir=ROOT, recursive=True)
    paths += glob.glob("results/**/*.json", root_dir=ROOT, recursive=True)
    found = []
    for path in paths:
        with open(os.path.join(ROOT, path)) as f:
            found += [(path, m[1], m[2].split()) for m in QUOTED.finditer(f.read())]
    for path in glob.glob("tools/*.py", root_dir=ROOT):
        with open(os.path.join(ROOT, path)) as f:
            doc = ast.get_docstring(ast.parse(f.read())) or ""
        found += [(path, m[1], m[2].split()) for m in QUOTED.finditer(doc)]
    return found


def meant(cls, argv, spellings):
    """{field: value} that argv says, read word by word here (not by tyro): --x-y v sets x_y to v (as its
    field's type), --x and --no-x a switch, a word after none of them the positional field."""
    hints, said, i = typing.get_type_hints(cls), {}, 0
    positional = [f.name for f in dataclasses.fields(cls) if is_positional(cls, f.name)]
    while i < len(argv):
        word = spellings.get(argv[i], argv[i])
        name = word[2:].replace("-", "_")
        if not word.startswith("--"):
            said[positional[0]], i = word, i + 1
        elif name.startswith("no_") and hints.get(name[3:]) is bool:
            said[name[3:]], i = False, i + 1
        elif hints[name] is bool:
            said[name], i = True, i + 1
        else:
            kind = hints[name] if hints[name] in (int, float) else str
            said[name], i = kind(argv[i + 1]), i + 2
    return said


def test_the_makefile_targets_run_the_tools_commands_they_say():
    assert {target: script for target, (script, _) in make_targets().items()} == {
        target: script for target, (script, _) in MAKE_TARGETS.items()
    }
    for target, (script, argv) in make_targets().items():
        cls = configs_of(script)[0]
        assert module_of(script).parse_config(argv) == cls(**MAKE_TARGETS[target][1]), (target, argv)


def test_every_tools_command_written_down_parses_to_what_its_words_say(tmp_path, monkeypatch):
    """The commands the records, reports, README and docstrings quote (`python tools/sort_study.py --grid
    --workers 2`, `tools/dump.py --commits A,B --studies paper,sort --out DIR`, ...) parse, and each word sets
    the field it names. Run from a folder beside a checkout called vp-vla-before, as train_ab's are."""
    runner = importlib.import_module("runner")
    (tmp_path / "vp-vla-before").mkdir()
    (tmp_path / "vp-vla-before" / "03_policy.py").write_text("")
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    commands = quoted_tool_commands() + [
        ("brief", script, argv.split())  # spellings used outside the repository's files
        for script, argv in (
            ("tools/sort_study.py", "--grid --workers 2"),
            ("tools/hook_study.py", "--grid --report"),
            ("tools/experiments.py", "paper --seeds 0,1,2 --report"),
            ("tools/dump.py", "--commits A,B --studies paper,sort --out DIR"),
        )
    ]
    quoted = {script for _, script, _ in commands}
    named = ("experiments", "dump", "pnp_calibration", "pnp_study", "stats")
    assert {f"tools/{name}.py" for name in named} <= quoted
    for path, script, argv in commands:
        cls = configs_of(script)[0]
        spellings = runner.SPELLINGS if cls is runner.StudyConfig else {}
        parsed = module_of(script).parse_config(argv)
        expected = cls(**meant(cls, argv, spellings))
        assert parsed == expected, (path, script, argv)
