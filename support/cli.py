"""support/cli.py: the command line every script shares, built on tyro (as CleanRL does: `tyro.cli(Config)`).

A script's flags are its Config's fields (max_steps -> --max-steps 40), and a flag's --help line is the
docstring under its field. The same spelling means the same thing in every script:
  * a flag with a fixed set of values is typed `choices(registry)` (a Literal built from the registry that
    defines the values: tasks.TASKS, 03_policy.VARIANTS, ...), so --help lists them and they cannot go stale;
    a value that depends on another flag (--split on --task) is text, checked with check(), and its help
    lists each case from the registry;
  * a boolean is a pair of switches: --gui turns it on, --no-gui off, whatever its default;
  * a list is one comma-separated value (--colors red,blue; --demos one_step=200,pick=200), split by
    split_list; the Config keeps the text as typed, so it stays a flat record of the command (04's
    checkpoints store theirs);
  * --out is a folder: a script writes its files into it (a single file has a flag named after it, --gif);
  * --seed is where the script's own random draws start: the scenes (episode_rng) in the scripts that build
    scenes, the model's initialisation and batches in 04_train.py, which builds no scene (its demos' scenes
    come from each task's TASK.demo_seed). The studies and their committed records spell 04's seed so;
  * None means "not set" (the script picks, as the help says).
A bad value is a UserError naming its flag; run() prints it as one line `error: ...` on stderr and returns
exit code 2, never a traceback. tyro's own rejections (a word for a number, an unknown flag, a choice not
listed) are condensed to the same one line.
"""

import contextlib
import dataclasses
import inspect
import io
import os
import sys
import typing
from typing import Annotated, Literal

import tyro
from tyro import _docstrings as tyro_docstrings  # tyro's reader of field docstrings (tyro is pinned)

try:  # tyro's hook for its parse errors: the failing flag as data. Private in tyro, hence the fallback
    from tyro import _errors as tyro_errors
except ImportError:  # (parse's catch of tyro's exit condenses its printed message instead)
    tyro_errors = None

Positional = tyro.conf.Positional  # `python -m tasks record`: a field given without its --flag


class UserError(ValueError):
    """A mistake in what the user asked for (a bad value, a missing or damaged file): one line, exit 2."""


def choices(names):
    """The type of a flag whose values are the keys of a registry (or a tuple): Literal[...] of them."""
    return Literal[tuple(names)]


def helped(kind, text):
    """`kind` with a help text computed from a registry (a docstring is fixed; this cannot go stale)."""
    return Annotated[kind, tyro.conf.arg(help=text)]


def split_list(text):
    """'red, blue,' -> ['red', 'blue']: every list flag is one comma-separated value."""
    return [item.strip() for item in text.split(",") if item.strip()]


def type_hints(cls, extras=False):
    """typing.get_type_hints of a Config, also when its module was loaded from a path, not into sys.modules
    (tools/train_ab.py loads another checkout's 03_policy so): its methods' globals resolve a string
    annotation."""
    namespace = getattr(getattr(cls, "__post_init__", None), "__globals__", None)
    return typing.get_type_hints(cls, globalns=namespace, include_extras=extras)


# --- Rules between values: each a (test, what it expects) pair ------------------------------------------
def flag_name(cfg, name):
    positional = Positional in typing.get_args(type_hints(type(cfg), extras=True).get(name, object))[1:]
    return name if positional else "--" + name.replace("_", "-")


def check(cfg, **rules):
    """Each named field of cfg against its rule (at_least, between, one_of), and every field typed choices()
    against its choices (a Config built in a notebook skips the command line); None ("not set") passes.
    A value that breaks its rule: UserError("--lambda-ground must be >= 0, got -1")."""
    hints = type_hints(type(cfg))
    for field in dataclasses.fields(cfg):
        listed = [a for a in typing.get_args(hints[field.name]) if typing.get_origin(a) is Literal]
        listed += [hints[field.name]] if typing.get_origin(hints[field.name]) is Literal else []
        if listed and field.name not in rules:
            rules[field.name] = one_of([v for kind in listed for v in typing.get_args(kind)])
    for name, (ok, expected) in rules.items():
        if (value := getattr(cfg, name)) is not None and not ok(value):
            shown = f"{value:g}" if isinstance(value, float) else repr(value)  # -1.0 reads -1, as typed
            raise UserError(f"{flag_name(cfg, name)} must be {expected}, got {shown}")


def at_least(low):
    return (lambda value: value >= low), f">= {low}"


def between(low, high):
    return (lambda value: low <= value <= high), f"in [{low}, {high}]"


def one_of(names):
    return (lambda value: value in names), "one of " + ", ".join(map(str, names))


# --- Parsing: argv -> Config(s), tyro's errors as one line -----------------------------------------------
class Rejected(Exception):
    """tyro refused the command line; the message is its one line."""


def value_after(argv, flag):
    """The word given to `flag` in argv (--x 3 or --x=3), or None."""
    for i, word in enumerate(argv):
        if word == flag and i + 1 < len(argv):
            return argv[i + 1]
        if word.startswith(flag + "="):
            return word[len(flag) + 1 :]
    return None


def one_line(event, argv):
    """A tyro parse-error event -> the one line that says what was wrong, or None (then tyro's text is
    condensed)."""
    argument = getattr(event, "argument", None)
    flag = argument.display_name().split("/")[0] if argument is not None else None
    metavar = getattr(getattr(argument, "lowered", None), "metavar", None) or "a value"
    if isinstance(event, tyro_errors.InvalidChoice):
        return f"{flag} must be one of {', '.join(event.choices)}, got {event.value!r}"
    if isinstance(event, tyro_errors.BadValue):
        return f"argument {flag}: expected {metavar}" + (
            f", got {event.offending_value!r}" if event.offending_value is not None else ""
        )
    if isinstance(event, tyro_errors.UnrecognizedArgs):
        return "unrecognized arguments: " + " ".join(event.tokens)
    if isinstance(event, tyro_errors.InstantiationFailure):
        if flag is None:  # a rule of the Config (__post_init__) refused the values: its own message
            return " ".join(event.message.split())
        given = value_after(argv, flag)
        return f"argument {flag}: expected {metavar}" + (f", got {given!r}" if given is not None else "")
    if isinstance(event, tyro_errors.MissingArgs):
        return "missing " + ", ".join(a.arg.display_name() for a in event.missing_arguments)
    return None


def condensed(text):
    """tyro's boxed error message -> its first paragraph on one line (the lines above the box's rule)."""
    lines = []
    for line in text.splitlines()[1:]:  # the first is the box's title bar
        if "───" in line or line.startswith("╰"):
            break
        lines.append(line.strip("│ "))
    return " ".join(" ".join(lines).split()) or "bad command line"


def raise_one_line(event, argv):
    message = one_line(event, argv)
    if message is not None:
        raise Rejected(message)


def parse(argv, *configs, about=None):
    """argv -> an instance of each Config class (just the one if one is given; several share one flag space,
    as 03_policy's Config and DemoFlags). Help: the first paragraph of `about` (by default the docstring of
    the first Config's module), then a line per flag from the fields' docstrings. --help prints it and raises
    SystemExit(0); a bad command line raises UserError with one line."""
    about = sys.modules[configs[0].__module__].__doc__ if about is None else about
    doc = " ".join((about or "").strip().split("\n\n")[0].split())

    def build(**values):  # tyro fills the flags in; the Configs' own rules (__post_init__) run here
        return tuple(cls(**{f.name: values[f.name] for f in dataclasses.fields(cls)}) for cls in configs)

    fields = [(cls, f) for cls in configs for f in dataclasses.fields(cls)]
    build.__annotations__ = {f.name: flag_type(cls, f.name) for cls, f in fields}
    build.__signature__ = inspect.Signature(
        [
            inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default_of(f), annotation=kind)
            for (cls, f), kind in zip(fields, build.__annotations__.values())
        ]
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    printed = io.StringIO()
    hook = (
        tyro_errors.on_parse_error(lambda event: raise_one_line(event, argv))
        if tyro_errors
        else contextlib.nullcontext()
    )
    try:
        with hook, contextlib.redirect_stderr(printed):
            made = tyro.cli(
                build,
                args=argv,
                prog=program(),
                description=doc,
                config=[tyro.conf.PositionalMetavarFromFieldName],
            )
    except Rejected as error:
        raise UserError(str(error)) from None
    except SystemExit as exit:
        if exit.code in (0, None):
            raise
        raise UserError(condensed(printed.getvalue())) from None
    sys.stderr.write(printed.getvalue())  # tyro's warnings, if any, as they came
    return made[0] if len(made) == 1 else made


def program():
    """The script's name as typed: 05_rollout.py, or `python -m tasks` for a package's __main__.py."""
    path = os.path.abspath(sys.argv[0]) if sys.argv and sys.argv[0] else "script"
    name = os.path.basename(path)
    return f"python -m {os.path.basename(os.path.dirname(path))}" if name == "__main__.py" else name


def default_of(field):
    return field.default_factory() if field.default is dataclasses.MISSING else field.default


def flag_type(cls, name):
    """A field's type as tyro reads it, with its help: the docstring under the field, whitespace collapsed (a
    trailing comment is no help), unless the type carries one (helped)."""
    kind = type_hints(cls, extras=True)[name]
    if not any(getattr(extra, "help", None) for extra in getattr(kind, "__metadata__", ())):
        text = tyro_docstrings.get_field_docstring(cls, name, (tyro.conf.HelptextFromCommentsOff,)) or ""
        kind = Annotated[kind, tyro.conf.arg(help=" ".join(text.split()))]
    return kind


def run(main, parse_config, argv=None):
    """`python NN_x.py ...`: argv -> parse_config (a Config class, or a function argv -> config(s)) -> main ->
    exit code. A UserError from either (a bad value, a missing or damaged file) is one line `error: ...` on
    stderr and exit code 2; --help prints the help and gives 0."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        configs = parse(argv, parse_config) if isinstance(parse_config, type) else parse_config(argv)
        return main(*configs if isinstance(configs, tuple) else (configs,)) or 0
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except SystemExit as exit:  # --help
        return exit.code or 0
