"""Errors name config fields, never flags: the library's messages are the same for a Python caller and the
command line, which calls each field by its flag."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import vertiadaptor
from vertiadaptor.errors import ConfigError, InputError

SRC = Path(vertiadaptor.__file__).parent
FLAG = re.compile(r"(?<![\w-])--[a-z]")
COMMAND_LINE = re.compile(r"`vertiadaptor [^`]*`")
"""a quoted command line to run (``vertiadaptor dataset verify --repair``): the same advice to every caller"""


def _command_module(path: Path) -> bool:
    return path.name in ("commands.py", "commandline.py", "cli.py") or path.name.endswith("_command.py")


def _text(node: ast.AST) -> str:
    """A string literal's text, an f-string's with ``{}`` for each value."""
    if isinstance(node, ast.Constant):
        return node.value if isinstance(node.value, str) else ""
    return "".join(_text(v) if isinstance(v, ast.Constant) else "{}" for v in node.values)


def _messages(tree: ast.AST):
    """(line, text) of every string literal inside a ``raise``, an ``...Error(...)`` call or a ``warn(...)``."""
    seen = set()
    for node in ast.walk(tree):
        name = ""
        if isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        if not (isinstance(node, ast.Raise) or name.endswith("Error") or name == "warn"):
            continue
        for sub in ast.walk(node):
            if isinstance(sub, ast.JoinedStr):
                seen |= {id(v) for v in sub.values}
            if isinstance(sub, (ast.Constant, ast.JoinedStr)) and id(sub) not in seen:
                seen.add(id(sub))
                yield sub.lineno, _text(sub)


def test_no_library_message_names_a_flag():
    found = []
    for path in sorted(SRC.rglob("*.py")):
        if _command_module(path):
            continue
        for line, text in _messages(ast.parse(path.read_text())):
            if FLAG.search(COMMAND_LINE.sub("", text)):
                found.append(f"{path.relative_to(SRC)}:{line}: {text!r}")
    assert not found, "messages naming flags (name the field: InputError(..., field=...)):\n" + "\n".join(found)


def test_the_scan_finds_a_flag_in_a_message():
    tree = ast.parse('def f(x):\n    raise InputError(f"bad {x}; pass --no-resume")\n'
                     'e = ConfigError("run `vertiadaptor dataset verify --repair`")\n')
    texts = [text for _, text in _messages(tree)]
    assert texts == ["bad {}; pass --no-resume", "run `vertiadaptor dataset verify --repair`"]
    assert [bool(FLAG.search(COMMAND_LINE.sub("", t))) for t in texts] == [True, False]


def test_a_field_s_first_mention_is_named_and_a_switch_by_its_off_or_on_flag():
    def flag(field: str) -> str:
        return "--" + field.replace("_", "-")

    error = InputError("holds other output; resume=False recomputes it, or choose another out folder (out: x)",
                       "run", field=("resume", "out"))
    assert error.naming(flag) == "run: holds other output; --no-resume recomputes it, or choose another --out " \
                                 "folder (out: x)"
    assert str(error) == "run: holds other output; resume=False recomputes it, or choose another out folder (out: x)"
    assert ConfigError("pass tuned=True", field="tuned").naming(flag) == "pass --tuned"
    assert InputError("or embeddings=none", field="embeddings").naming(flag) == "or --embeddings=none"
    assert InputError("odom_origin or odom_origin_from_tf", field=("odom_origin_from_tf", "odom_origin")).naming(
        flag) == "--odom-origin or --odom-origin-from-tf"
