"""The ``vertiadaptor`` dispatcher: ``vertiadaptor GROUP COMMAND [options]``.

Stages register their commands below by module path (``GROUPS``), so this
module imports no stage and nothing imports it (the command pattern itself
lives in ``vertiadaptor.commandline``). Every error a user can cause (a bad
flag value, an impossible config, a missing or malformed file, a training
loss that stops being finite, a path the file system refuses to write) becomes
one ``error: ...`` line on stderr and exit code 2, and so does a result that
reports a failure (``Command.failure``), after the result is printed.
"""

from __future__ import annotations

import difflib
import importlib
import sys

from . import __version__
from .commandline import Command, OutputOptions, emit, parse
from .errors import InputError, VertiAdaptorError
from .files import filesystem_error


# group -> (module, help). Each module defines COMMANDS: dict[str, Command]; a
# group whose only command has the group's name runs it directly.
GROUPS: dict[str, tuple[str, str]] = {
    "worlds": ("vertiadaptor.worlds.commands", "generate, import and show terrain worlds"),
    "sim": ("vertiadaptor.sim.commands", "drive the MuJoCo vehicle on a world"),
    "collect": ("vertiadaptor.collect.commands", "collect exploration data into a dataset store"),
    "dataset": ("vertiadaptor.dataset.commands", "import robot logs into dataset stores; inspect, split, verify, show"),
    "embed": ("vertiadaptor.embed.commands", "train SWAE terrain embeddings, encode datasets, show and probe codes"),
    "train": ("vertiadaptor.models.commands",
              "train a kinodynamic model (va, mlp, node, maml; va-vel, mlp-vel, node-vel, maml-vel; va-hist, "
              "mlp-hist, node-hist, maml-hist)"),
    "pretrained": ("vertiadaptor.models.pretrained_command",
                   "pack a trained run for inference (the shipped prior: --run pretrained), verify a packed one"),
    "adapt": ("vertiadaptor.evaluate.adapt_command", "adapt a trained run on a window of a dataset episode"),
    "evaluate": ("vertiadaptor.evaluate.commands", "accuracy of a trained run on held-out worlds"),
    "ceiling": ("vertiadaptor.evaluate.ceiling_command", "VA's accuracy per adaptation source, up to its ceiling"),
    "navigate": ("vertiadaptor.navigate.commands", "drive unseen worlds with MPPI and the adapted models"),
    "routes": ("vertiadaptor.navigate.routes_command", "certify drivable navigation routes for a robot and grade them"),
    "report": ("vertiadaptor.report.commands", "report.md and a self-contained report.html from results.json"),
    "export": ("vertiadaptor.report.export_command",
               "drives, evaluation rollouts and navigation trials as MCAP files for Foxglove Studio"),
    "demo": ("vertiadaptor.demo.commands",
             "every stage end to end at one scale (tiny, demo, study, paper, transfer, navigation), resumable"),
}


def _group_commands(group: str) -> dict[str, Command]:
    return importlib.import_module(GROUPS[group][0]).COMMANDS


def _usage() -> str:
    lines = ["usage: vertiadaptor GROUP COMMAND [options]   (add --help anywhere; --version)", "", "groups:"]
    lines += [f"  {g:<10} {h}" for g, (_, h) in GROUPS.items()]
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    lines = [f"usage: vertiadaptor {group} COMMAND [options]", "", "commands:"]
    lines += [f"  {n:<20} {c.help}" for n, c in _group_commands(group).items()]
    return "\n".join(lines)


def _did_you_mean(word: str, choices) -> str:
    """`` (did you mean 'X'?)`` with the closest of ``choices`` to a mistyped ``word``; empty when none is close."""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _flag(field: str) -> str:
    """The flag of a config field: ``steer_scale`` -> ``--steer-scale`` (config fields are flattened into flags)."""
    return "--" + field.replace("_", "-")


def _print_error(problem: object) -> None:
    """``error: PROBLEM`` on stderr, one line (a message quoted from another library may span several); the
    config field an ``InputError`` names is called by its flag."""
    if isinstance(problem, InputError) and problem.fields:
        problem = problem.naming(_flag)
    print("error: " + " ".join(str(problem).split()), file=sys.stderr)


def _resolve(argv: list[str]) -> tuple[Command, list[str], str] | str:
    """(command, its arguments, prog) of ``GROUP [COMMAND] args...``, or the usage text to show."""
    group, rest = argv[0], argv[1:]
    if group not in GROUPS:
        return f"error: unknown group {group!r}{_did_you_mean(group, GROUPS)}\n{_usage()}"
    commands = _group_commands(group)
    if list(commands) == [group]:  # a single-command group: ``vertiadaptor train ...``
        name = group
    elif not rest or rest[0] in ("-h", "--help"):
        return _group_usage(group)
    else:
        name, rest = rest[0], rest[1:]
    if name not in commands:
        return f"error: unknown command {group} {name!r}{_did_you_mean(name, commands)}\n{_group_usage(group)}"
    return commands[name], rest, f"vertiadaptor {group}" if name == group else f"vertiadaptor {group} {name}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"vertiadaptor {__version__}")
        return 0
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
        _print_error(e)
        return 2
    try:
        result = cmd.run(config)
        emit(result, config if isinstance(config, OutputOptions) else OutputOptions())
    except VertiAdaptorError as e:
        _print_error(e)
        return 2
    except OSError as e:
        error = filesystem_error(e)
        if error is None:
            raise
        _print_error(error)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    problem = cmd.failure(result) if cmd.failure else None
    if problem is not None:
        _print_error(problem)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
