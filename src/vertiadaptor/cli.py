"""The ``vertiadaptor`` command line: ``vertiadaptor GROUP COMMAND [options]``.

Every command follows one pattern: a command dataclass that subclasses
:class:`OutputOptions`, holds the command's own inputs and outputs (paths,
progress) and nests its stage's config dataclass (flags flattened, so
``--steps`` rather than ``--train.steps``). A command with presets gives
:class:`Command` a ``defaults`` hook that builds the preset's complete config
*before* parsing; tyro then applies the flags on top of it, so a config's
``__post_init__`` validation always sees the final values. The ``run``
function takes the parsed command and returns a JSON-able dict.

The CLI prints a human summary (unless ``--json``) and always the result as
one JSON object on the last stdout line; ``--json-out FILE`` also writes it
(atomically) to a file. Every error a user can cause (a bad flag value, an
impossible config, a missing or malformed file, a training loss that stops
being finite) becomes one ``error: ...`` line on stderr and exit code 2.

Stages register their commands below by module path (``GROUPS``), so this
module imports no stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import json
import sys
from pathlib import Path
from typing import Any, Callable

import tyro

from .errors import VertiAdaptorError
from .files import write_text


@dataclasses.dataclass(kw_only=True)
class OutputOptions:
    """Options every command that computes results shares: command configs subclass it."""

    json: bool = False
    """print only the JSON result line on stdout"""
    json_out: Path | None = None
    """also write the JSON result to this file"""


@dataclasses.dataclass(frozen=True)
class Command:
    """A CLI command: its dataclass, the function that runs it, a one-line help.

    ``defaults(argv) -> (dataclass type, default instance)``, when given, picks
    the type and the preset defaults from the raw arguments before tyro parses
    them (e.g. ``--method`` and ``--preset`` of ``train``); it raises
    ``InputError`` for an unknown choice.
    """

    config: type
    run: Callable[[Any], dict]
    help: str
    defaults: Callable[[list[str]], tuple[type, Any]] | None = None


def option_value(argv: list[str], flag: str, default: str) -> str:
    """The value of ``--flag VALUE`` / ``--flag=VALUE`` in ``argv`` (the last one wins), else ``default``."""
    value = default
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(flag + "="):
            value = a.split("=", 1)[1]
    return value


# group -> (module, help). Each module defines COMMANDS: dict[str, Command]; a
# group whose only command has the group's name runs it directly.
GROUPS: dict[str, tuple[str, str]] = {
    "worlds": ("vertiadaptor.worlds.commands", "generate, import and show terrain worlds"),
    "sim": ("vertiadaptor.sim.commands", "drive the MuJoCo vehicle on a world"),
    "collect": ("vertiadaptor.collect.commands", "collect exploration data into a dataset store"),
    "dataset": ("vertiadaptor.dataset.commands", "inspect and split dataset stores"),
    "embed": ("vertiadaptor.embed.commands", "train SWAE terrain embeddings and encode datasets"),
    "train": ("vertiadaptor.models.commands", "train a kinodynamic model (VA)"),
    "evaluate": ("vertiadaptor.evaluate.commands", "accuracy of a trained run on held-out worlds"),
    "navigate": ("vertiadaptor.navigate.commands", "drive unseen worlds with MPPI and the adapted models"),
    "report": ("vertiadaptor.report.commands", "report.md and a self-contained report.html from results.json"),
    "demo": ("vertiadaptor.report.demo", "every stage end to end at one scale (tiny, demo, study, paper), resumable"),
}


def _group_commands(group: str) -> dict[str, Command]:
    return importlib.import_module(GROUPS[group][0]).COMMANDS


def _usage() -> str:
    lines = ["usage: vertiadaptor GROUP COMMAND [options]   (add --help anywhere)", "", "groups:"]
    lines += [f"  {g:<10} {h}" for g, (_, h) in GROUPS.items()]
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    lines = [f"usage: vertiadaptor {group} COMMAND [options]", "", "commands:"]
    lines += [f"  {n:<20} {c.help}" for n, c in _group_commands(group).items()]
    return "\n".join(lines)


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        return obj.item()
    return obj


def emit(result: dict, options: OutputOptions) -> None:
    """Print ``result`` (human lines unless --json, then one JSON line) and write --json-out."""
    result = _to_jsonable(result)
    line = json.dumps(result, sort_keys=False)
    if not options.json:
        for k, v in result.items():
            if not isinstance(v, (dict, list)):
                print(f"{k}: {v}")
    print(line, flush=True)
    if options.json_out is not None:
        write_text(options.json_out, line + "\n")


_BOX = str.maketrans("", "", "╭╮╰╯│─")


def _parse_error_line(text: str) -> str:
    """tyro's boxed parse error as one line: the message above the box's first rule."""
    lines = []
    for raw in text.splitlines()[1:]:
        if raw.strip().startswith("│ ─") or raw.strip().startswith("╰"):
            break
        lines.append(raw.translate(_BOX).strip())
    return " ".join(x for x in lines if x) or text.strip()


def parse(cmd: Command, args: list[str], prog: str) -> Any:
    """The parsed command dataclass; a rejected flag or config raises ``SystemExit(2)`` after one
    ``error: ...`` line on stderr (tyro's own box is captured)."""
    config_type, default = cmd.defaults(args) if cmd.defaults else (cmd.config, tyro.MISSING_NONPROP)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(config_type, args=args, prog=prog, description=cmd.help, default=default)
    except SystemExit as e:
        if e.code not in (0, None):
            print(f"error: {prog}: {_parse_error_line(captured.getvalue())} (see {prog} --help)", file=sys.stderr)
        else:
            sys.stderr.write(captured.getvalue())
        raise


def _resolve(argv: list[str]) -> tuple[Command, list[str], str] | str:
    """(command, its arguments, prog) of ``GROUP [COMMAND] args...``, or the usage text to show."""
    group, rest = argv[0], argv[1:]
    if group not in GROUPS:
        return f"error: unknown group {group!r}\n{_usage()}"
    commands = _group_commands(group)
    if list(commands) == [group]:  # a single-command group: ``vertiadaptor train ...``
        name = group
    elif not rest or rest[0] in ("-h", "--help"):
        return _group_usage(group)
    else:
        name, rest = rest[0], rest[1:]
    if name not in commands:
        return f"error: unknown command {group} {name!r}\n{_group_usage(group)}"
    return commands[name], rest, f"vertiadaptor {group}" if name == group else f"vertiadaptor {group} {name}"


def invoke(argv: list[str]) -> dict:
    """Run ``vertiadaptor ARGV...`` in this process and return its result (nothing printed but the
    command's own progress); every failure raises :class:`VertiAdaptorError`."""
    resolved = _resolve(argv)
    if isinstance(resolved, str):
        raise VertiAdaptorError(resolved.splitlines()[0].removeprefix("error: "))
    cmd, rest, prog = resolved
    try:
        config = parse(cmd, rest, prog)
    except SystemExit:
        raise VertiAdaptorError(f"{prog}: arguments rejected: {' '.join(rest)}") from None
    return _to_jsonable(cmd.run(config))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    resolved = _resolve(argv)
    if isinstance(resolved, str):
        failed = resolved.startswith("error: ")
        print(resolved, file=sys.stderr if failed else sys.stdout)
        return 2 if failed or len(argv) == 1 else 0
    cmd, rest, prog = resolved
    try:
        config = parse(cmd, rest, prog)
    except SystemExit as e:
        return 0 if e.code in (0, None) else 2
    except VertiAdaptorError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        result = cmd.run(config)
    except VertiAdaptorError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    emit(result, config if isinstance(config, OutputOptions) else OutputOptions())
    return 0


if __name__ == "__main__":
    sys.exit(main())
