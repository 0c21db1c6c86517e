"""The ``vertiadaptor`` command line: ``vertiadaptor GROUP COMMAND [options]``.

Each command is a dataclass config (parsed by tyro) and a function that takes
it and returns a JSON-able dict. The CLI prints a human summary (unless
``--json``) and always the result as one JSON object on the last stdout line;
``--json-out FILE`` also writes it to a file. Errors caused by input become one
``error: ...`` line on stderr and exit code 2.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Any, Callable

import tyro

from .errors import VertiAdaptorError


@dataclasses.dataclass(kw_only=True)
class OutputOptions:
    """Options every command that computes results shares: command configs subclass it."""

    json: bool = False
    """print only the JSON result line on stdout"""
    json_out: Path | None = None
    """also write the JSON result to this file"""


@dataclasses.dataclass(frozen=True)
class Command:
    config: type
    run: Callable[[Any], dict]
    help: str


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
        options.json_out.parent.mkdir(parents=True, exist_ok=True)
        options.json_out.write_text(line + "\n")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    group, rest = argv[0], argv[1:]
    if group not in GROUPS:
        print(f"error: unknown group {group!r}\n{_usage()}", file=sys.stderr)
        return 2
    commands = _group_commands(group)
    if list(commands) == [group]:  # a single-command group: ``vertiadaptor train ...``
        name = group
    elif not rest or rest[0] in ("-h", "--help"):
        print(_group_usage(group))
        return 0 if rest else 2
    else:
        name, rest = rest[0], rest[1:]
    if name not in commands:
        print(f"error: unknown command {group} {name!r}\n{_group_usage(group)}", file=sys.stderr)
        return 2
    cmd = commands[name]
    config = tyro.cli(cmd.config, args=rest, prog=f"vertiadaptor {group} {name}", description=cmd.help)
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
