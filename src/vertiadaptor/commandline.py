"""The command-line foundation every stage's ``commands.py`` builds on.

Every command follows one pattern: a command dataclass that subclasses
:class:`OutputOptions` (a long command :class:`LongOptions`: ``--no-resume``,
``--no-progress``), holds the command's own inputs and outputs (paths,
progress) and nests its stage's config dataclass (flags flattened, so
``--steps`` rather than ``--train.steps``). A command with presets gives
:class:`Command` a ``choice`` (the flags that pick the preset, parsed first)
and a ``defaults`` hook that builds the preset's complete config from it
*before* the full parse; tyro then applies the flags on top of it, so a config's
``__post_init__`` validation always sees the final values. The ``run``
function takes the parsed command and returns a JSON-able dict.

Flags are parsed into typed values here, once, and the library takes only
those: a list given as one comma-separated value (:func:`comma_separated`:
``--levels low,high`` is a tuple of levels), ``NAME=VALUE`` pairs
(:func:`name_equals`: ``--compare NAME=DIR`` is a ``dict[str, Path]``), and a
type with a ``from_flag`` classmethod (``sim.robots.RobotChoice``).

:func:`emit` prints a human summary (unless ``--json``) and always the result
as one JSON object on the last stdout line; ``--json-out FILE`` also writes it
(atomically) to a file. The dispatcher (``vertiadaptor.cli``) is the only
module that knows the stages.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import sys
import typing
from pathlib import Path
from typing import Annotated, Any, Callable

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


@dataclasses.dataclass(kw_only=True)
class LongOptions(OutputOptions):
    """Options every long command shares (train, embed train, embed encode, collect, evaluate, navigate): the
    one resume rule (``vertiadaptor.resume``) and the one progress reporter (``vertiadaptor.progress``). Each is
    one flag, ``--no-resume`` / ``--no-progress``, and its help line describes that flag."""

    resume: Annotated[bool, tyro.conf.FlagCreatePairsOff, tyro.conf.arg(help_behavior_hint="(default: resume)")] = True
    """recompute from scratch; without it, what --out already holds is resumed when it was made with the same
    configuration (output of another one is refused, naming the differing fields)"""
    progress: Annotated[bool, tyro.conf.FlagCreatePairsOff,
                        tyro.conf.arg(help_behavior_hint="(default: a progress bar)")] = True
    """no progress bar on stderr; without it one is drawn, also under --json"""


@dataclasses.dataclass(frozen=True)
class Command:
    """A CLI command: its dataclass, the function that runs it, a one-line help.

    ``choice``, when given, is a dataclass of the flags that pick the command's
    type and preset defaults (``--method`` and ``--preset`` of ``train``): tyro
    parses those flags first, leaving the rest, and ``defaults(choice) ->
    (dataclass type, default instance)`` gives what the full parse then applies
    every flag on top of (:meth:`chosen`).

    ``failure(result) -> problem | None``, when given, says whether a result
    reports a failure (``dataset verify`` finding damage): the dispatcher then
    prints ``error: PROBLEM`` after the result and exits 2.
    """

    config: type
    run: Callable[[Any], dict]
    help: str
    choice: type | None = None
    defaults: Callable[[Any], tuple[type, Any]] | None = None
    failure: Callable[[dict], str | None] | None = None

    def chosen(self, args: list[str], prog: str | None = None) -> tuple[type, Any]:
        """(command type, defaults) for ``args``: ``defaults`` of the ``choice`` tyro parses from them, else the
        config without defaults."""
        if self.choice is None:
            return self.config, tyro.MISSING_NONPROP
        choice, _ = tyro.cli(self.choice, args=args, prog=prog, add_help=False, return_unknown_args=True,
                             registry=_HELP_TEXT)
        return self.defaults(choice)


def to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        return obj.item()
    return obj


def emit(result: dict, options: OutputOptions) -> None:
    """Print ``result`` (human lines unless --json, then one JSON line) and write --json-out."""
    result = to_jsonable(result)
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


_AS_TYRO_MAKES_IT = object()
"""a marker on a type: its spec as tyro's own rules make it (:data:`_HELP_TEXT` passes it on)"""
_HELP_TEXT = tyro.constructors.ConstructorRegistry()


def _from_flag_spec(kind: type) -> tyro.constructors.PrimitiveConstructorSpec:
    """The spec of a typed flag value: a type with a ``from_flag(text)`` classmethod, which parses the flag's one
    value (its errors reach the dispatcher as they are), and a ``spec`` attribute, the text it was parsed from
    (``sim.robots.RobotChoice``). A config field of such a type is parsed once, when its flag is read."""
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1, metavar="STR", instance_from_str=lambda args: kind.from_flag(args[0]),
        is_instance=lambda instance: isinstance(instance, kind), str_from_instance=lambda instance: [instance.spec])


def _element_spec(element: Any) -> tyro.constructors.PrimitiveConstructorSpec:
    """tyro's spec of one item of a sequence or mapping flag (a ``Literal``'s choices, an ``int``, a ``Path``)."""
    return tyro.constructors.ConstructorRegistry.get_primitive_spec(
        tyro.constructors.PrimitiveTypeInfo.make(element, set()))


def _item(spec: tyro.constructors.PrimitiveConstructorSpec, text: str) -> Any:
    """One item parsed by ``spec``; ``ValueError`` (tyro's ``Error parsing --flag: ...``) for a bad one."""
    if spec.choices is not None and text not in spec.choices:
        raise ValueError(f"unknown value {text!r}; choose from {', '.join(spec.choices)}")
    return spec.instance_from_str([text])


def comma_separated(element: Any) -> tyro.constructors.PrimitiveConstructorSpec:
    """The spec of a ``tuple[element, ...]`` field given as one comma-separated flag value (``--levels
    low,high``; an empty value is no items), each item parsed by tyro's rule for ``element``:
    ``Annotated[tuple[Level, ...], comma_separated(Level)]``. The library sees the tuple."""

    def parse_items(args: list[str]) -> tuple:
        spec = _element_spec(element)
        return tuple(_item(spec, text) for text in (t.strip() for t in args[0].split(",")) if text)

    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1, metavar=f"{_element_spec(element).metavar},...", instance_from_str=parse_items,
        is_instance=lambda instance: isinstance(instance, tuple),
        str_from_instance=lambda instance: [",".join(map(str, instance)) or "none"])


def name_equals(value: Any) -> tyro.constructors.PrimitiveConstructorSpec:
    """The spec of a ``dict[str, value]`` field given as ``NAME=VALUE ...`` (each NAME once, each VALUE parsed
    by tyro's rule for ``value``): ``Annotated[dict[str, Path], name_equals(Path)]``. The library sees the
    mapping."""

    def parse_pairs(args: list[str]) -> dict:
        spec, pairs = _element_spec(value), {}
        for text in args:
            name, sep, item = text.partition("=")
            if not sep or not name or not item:
                raise ValueError(f"{text!r}: expected NAME=VALUE")
            if name in pairs:
                raise ValueError(f"the name {name!r} is given twice")
            pairs[name] = _item(spec, item)
        return pairs

    return tyro.constructors.PrimitiveConstructorSpec(
        nargs="*", metavar=f"NAME={_element_spec(value).metavar}", instance_from_str=parse_pairs,
        is_instance=lambda instance: isinstance(instance, dict),
        str_from_instance=lambda instance: [f"{k}={v}" for k, v in instance.items()] or ["none"])


def _from_flags_spec(kind: type) -> tyro.constructors.PrimitiveConstructorSpec:
    """:func:`_from_flag_spec` of a tuple of typed flag values (``tuple[AdaptMode, ...]``): each value parsed
    by ``kind.from_flag``, its errors reaching the dispatcher as they are."""
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs="*", metavar="[STR [STR ...]]", instance_from_str=lambda args: tuple(kind.from_flag(a) for a in args),
        is_instance=lambda instance: isinstance(instance, tuple) and all(isinstance(i, kind) for i in instance),
        str_from_instance=lambda instance: [i.spec for i in instance])


@_HELP_TEXT.primitive_rule
def _readable_help(type_info: tyro.constructors.PrimitiveTypeInfo):
    """tyro's spec of a type with help that reads right: an optional value's metavar without ``{None}|`` (``None``
    is still accepted where a field's help gives it a meaning) and an empty sequence's default shown as none;
    a typed flag value's by :func:`_from_flag_spec`."""
    if isinstance(type_info.type, type) and hasattr(type_info.type, "from_flag"):
        return _from_flag_spec(type_info.type)
    items = typing.get_args(type_info.type)
    if typing.get_origin(type_info.type) is tuple and len(items) == 2 and items[1] is Ellipsis \
            and hasattr(items[0], "from_flag"):
        return _from_flags_spec(items[0])
    if _AS_TYRO_MAKES_IT in type_info.markers:
        return None
    spec = tyro.constructors.ConstructorRegistry.get_primitive_spec(tyro.constructors.PrimitiveTypeInfo.make(
        type_info.type, {*type_info.markers, _AS_TYRO_MAKES_IT}))
    if not isinstance(spec, tyro.constructors.PrimitiveConstructorSpec):
        return spec
    shown = spec.str_from_instance
    return dataclasses.replace(spec, metavar=spec.metavar.removeprefix("{None}|"),
                               str_from_instance=lambda instance: shown(instance) or ["none"])


def parse(cmd: Command, args: list[str], prog: str) -> Any:
    """The parsed command dataclass; a rejected flag raises ``SystemExit(2)`` after one ``error: ...`` line on
    stderr (tyro's own box is captured), a rejected config its ``VertiAdaptorError`` (which tyro boxes when the
    command's own dataclass raises it: the dispatcher prints it as one line, its field named by the flag)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            config_type, default = cmd.chosen(args, prog)
            return tyro.cli(config_type, args=args, prog=prog, description=cmd.help, default=default,
                            registry=_HELP_TEXT)
    except SystemExit as e:
        cause = e.__context__
        while cause is not None and not isinstance(cause, VertiAdaptorError):
            cause = cause.__context__
        if cause is not None:
            raise cause from None
        if e.code not in (0, None):
            print(f"error: {prog}: {_parse_error_line(captured.getvalue())} (see {prog} --help)", file=sys.stderr)
        else:
            sys.stderr.write(captured.getvalue())
        raise
