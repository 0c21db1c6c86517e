"""The one CLI pattern: user errors are one ``error:`` line and exit 2, every option has a help line,
usage lines name the command once."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import textwrap
import types
import typing
from pathlib import Path

import pytest

import vertiadaptor
from vertiadaptor import cli, devices
from vertiadaptor.commandline import parse
from vertiadaptor.dataset import SyntheticWorlds
from vertiadaptor.errors import InputError
from vertiadaptor.evaluate.inputs import tuned_settings
from vertiadaptor.models.commands import COMMANDS as TRAIN_COMMANDS
from vertiadaptor.models.config import TrainConfig
from vertiadaptor.models.registry import get_method
from vertiadaptor.resume import check_same


# a sample of commands, each given one value a user could get wrong ({missing}: a path that does not exist)
USER_ERRORS = {
    "sim drive --policy": ["sim", "drive", "--world", "{missing}", "--policy", "random"],
    "worlds generate --levels": ["worlds", "generate", "--out", "{missing}", "--levels", "low,steep"],
    "collect --seconds": ["collect", "--worlds", "{missing}", "--out", "{missing}", "--seconds", "0"],
    "dataset split --test-worlds": ["dataset", "split", "{dataset}", "--test-worlds", "atlantis"],
    "embed train --modality": ["embed", "train", "--data", "{dataset}", "--out", "{missing}", "--modality", "lidar"],
    "worlds info (missing file)": ["worlds", "info", "{missing}.world.npz"],
    "train --k": ["train", "--data", "synthetic", "--out", "{missing}", "--k", "0"],
    "train --method": ["train", "--method", "vae", "--out", "{missing}"],
    "evaluate --run": ["evaluate", "--run", "{missing}", "--data", "{dataset}"],
    "export mcap --episode": ["export", "mcap", "--data", "{dataset}", "--episode", "nope", "--out", "{missing}.mcap"],
}


@pytest.mark.parametrize("case", list(USER_ERRORS))
def test_user_error_is_one_line_and_exit_2(case, tmp_path, recorded_dataset, capsys):
    argv = [a.format(missing=tmp_path / "nope", dataset=recorded_dataset.path) for a in USER_ERRORS[case]]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and err.endswith("\n"), err


def _resolve(hint: typing.Any, subst: dict) -> typing.Any:
    """``hint`` with type variables replaced from ``subst`` (unbound ones by their bound)."""
    if isinstance(hint, typing.TypeVar):
        return subst.get(hint, hint.__bound__ or typing.Any)
    params = getattr(hint, "__parameters__", ())
    return hint[tuple(_resolve(p, subst) for p in params)] if params else hint


def _type_vars(tp: typing.Any) -> dict:
    """Type variable -> argument for a (possibly parametrised) generic dataclass and its generic bases."""
    origin = typing.get_origin(tp) or tp
    subst = dict(zip(getattr(origin, "__parameters__", ()), typing.get_args(tp)))
    for base in getattr(origin, "__orig_bases__", ()):
        if typing.get_origin(base) not in (None, typing.Generic):
            subst.update({k: _resolve(v, subst) for k, v in _type_vars(base).items()})
    return subst


def _dataclasses_in(hint: typing.Any) -> list[typing.Any]:
    """The dataclass types a field type nests: ``X``, ``X | None``, ``Annotated[X, ...]``, unions (a typed flag
    value, with ``from_flag``, is one option: ``commandline``)."""
    origin = typing.get_origin(hint)
    if origin is typing.Annotated:
        return _dataclasses_in(typing.get_args(hint)[0])
    if origin in (typing.Union, types.UnionType):
        return [c for a in typing.get_args(hint) for c in _dataclasses_in(a)]
    return [hint] if dataclasses.is_dataclass(origin or hint) and not hasattr(origin or hint, "from_flag") else []


def _has_docstring(cls: type) -> dict[str, bool]:
    """Field name -> whether a string literal follows its annotation (in the most derived class defining it)."""
    found: dict[str, bool] = {}
    for base in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(base):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(base))).body[0].body
        for node, nxt in zip(body, [*body[1:], None]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                found[node.target.id] = (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                                         and isinstance(nxt.value.value, str))
    return found


def _undocumented(tp: typing.Any, prefix: str = "") -> list[str]:
    """Fields of dataclass ``tp`` and the dataclasses it nests that have no help line."""
    origin = typing.get_origin(tp) or tp
    subst = _type_vars(tp)
    hints = typing.get_type_hints(origin, include_extras=True)
    documented = _has_docstring(origin)
    missing = []
    for f in dataclasses.fields(origin):
        if not f.init:
            continue
        nested = _dataclasses_in(_resolve(hints[f.name], subst))
        for inner in nested:  # a group of options, each with its own help line
            missing += _undocumented(inner, f"{prefix}{f.name}.")
        if not nested and not documented.get(f.name, False):
            missing.append(f"{prefix}{f.name} ({origin.__qualname__})")
    return missing


@pytest.mark.parametrize("group", list(cli.GROUPS))
def test_every_option_has_a_help_line(group):
    commands = importlib.import_module(cli.GROUPS[group][0]).COMMANDS
    missing = []
    for name, cmd in commands.items():
        config_type = cmd.chosen([])[0]
        missing += [f"{group} {name}: {field}" for field in _undocumented(config_type)]
    assert not missing, "options without a docstring help line:\n" + "\n".join(missing)


def _options_of(tp: typing.Any, prefix: str = "") -> list[tuple[str, typing.Any]]:
    """(dotted name, type) of every field of dataclass ``tp`` and of the dataclasses it nests."""
    origin = typing.get_origin(tp) or tp
    subst = _type_vars(tp)
    hints = typing.get_type_hints(origin, include_extras=True)
    found = []
    for f in dataclasses.fields(origin):
        if f.init:
            hint = _resolve(hints[f.name], subst)
            found.append((f"{prefix}{f.name}", hint))
            for inner in _dataclasses_in(hint):
                found += _options_of(inner, f"{prefix}{f.name}.")
    return found


def test_every_precision_option_is_the_one_precision_type_and_no_command_has_a_bf16_flag():
    precision, bf16 = {}, []
    for group, (module, _) in cli.GROUPS.items():
        for name, cmd in importlib.import_module(module).COMMANDS.items():
            config_type = cmd.chosen([])[0]
            for option, hint in _options_of(config_type):
                if option.rsplit(".", 1)[-1] == "precision":
                    precision[f"{group} {name} {option}"] = hint
                bf16 += [f"{group} {name} {option}"] if "bf16" in option else []
    assert not bf16, bf16
    assert {"embed train train.precision", "embed encode precision", "train train train.precision",
            "navigate navigate mppi.precision"} <= set(precision), sorted(precision)
    assert all(hint == devices.Precision for hint in precision.values()), precision


@pytest.mark.parametrize("argv,flag", [(["train"], "--precision"), (["embed", "train"], "--precision"),
                                       (["embed", "encode"], "--precision"), (["navigate"], "--mppi.precision")])
def test_a_precision_flag_takes_auto_fp32_or_bf16(argv, flag, capsys):
    assert cli.main([*argv, "--help"]) == 0
    options = _options(capsys.readouterr().out.replace("│", " "))
    assert any(o.startswith(f"{flag} {{auto,fp32,bf16}}") for o in options), [o for o in options if "precision" in o]


@pytest.mark.parametrize("argv,usage", [
    (["train"], "usage: vertiadaptor train [-h]"),
    (["evaluate"], "usage: vertiadaptor evaluate [-h]"),
    (["sim", "drive"], "usage: vertiadaptor sim drive [-h]"),
])
def test_usage_line_names_the_command_once(argv, usage, capsys):
    assert cli.main([*argv, "--help"]) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith(usage)


@pytest.mark.parametrize("argv", [["evaluate"], ["dataset", "import-rosbag"], ["report"]])
def test_help_says_what_the_flags_do(argv, capsys):
    assert cli.main([*argv, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "{None}" not in text and "(default: )" not in text, text
    assert "(default: True)" not in text.split("--no-progress")[-1].split("--", 1)[0]
    if argv == ["evaluate"]:
        assert "--no-resume recompute from scratch; without it, what --out already holds is resumed" in text, text
        assert "--no-progress no progress bar on stderr; without it one is drawn, also under --json (default: a " \
               "progress bar)" in text, text
        assert "--json-out PATH also write" in text and "(default: none)" in text, text


def _options(text: str) -> list[str]:
    """The help of each option of a ``--help`` text, on one line each."""
    return [" ".join(o.split()) for o in re.split(r"\n\s*(?=--[a-z])", text)[1:]]


@pytest.mark.parametrize("argv", [["demo"], ["report"], ["sim", "drive"], ["collect"], ["dataset", "show"],
                                  ["dataset", "split"], ["dataset", "import-rosbag"], ["navigate"], ["adapt"],
                                  ["export", "mcap"]])
def test_an_option_whose_help_gives_its_default_shows_only_that_one(argv, capsys):
    """An optional value (None or '' meaning "derived") names its default once, not again as "(default: None)"."""
    assert cli.main([*argv, "--help"]) == 0
    options = _options(capsys.readouterr().out.replace("│", " "))
    assert options
    twice = [o for o in options if len(re.findall(r"\(default", o)) > 1 or
             (re.search(r"\(default: (None|none|'')\)", o) and len(re.findall(r"\bdefault\b", o)) > 1)]
    assert not twice, twice
    if argv == ["demo"]:
        (out,) = [o for o in options if o.startswith("--out ")]
        assert out.startswith("--out PATH output folder (default: out/PRESET)"), out


def test_version_and_mistyped_commands(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"vertiadaptor {vertiadaptor.__version__}\n"
    assert cli.main(["evalute"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == "error: unknown group 'evalute' (did you mean 'evaluate'?)"
    assert cli.main(["dataset", "improt-rosbag"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == \
        "error: unknown command dataset 'improt-rosbag' (did you mean 'import-rosbag'?)"
    assert cli.main(["zzz"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == "error: unknown group 'zzz'"


def test_group_blurbs_name_every_method_and_preset():
    from vertiadaptor.demo.presets import PRESETS
    from vertiadaptor.models.registry import METHODS
    for group, names in (("train", METHODS), ("demo", PRESETS)):
        blurb = cli.GROUPS[group][1]
        assert all(re.search(rf"\b{re.escape(n)}\b(?!-)", blurb) for n in names), (group, blurb)


def test_train_s_method_and_preset_pick_the_model_flags_and_the_defaults_under_the_other_flags():
    cmd = parse(TRAIN_COMMANDS["train"], ["--hidden", "7", "--method=node", "--out", "run", "--preset", "tiny",
                                    "--steps", "3"], "vertiadaptor train")
    assert (cmd.method, cmd.preset, cmd.data) == ("node", "tiny", SyntheticWorlds())
    assert cmd.model == dataclasses.replace(get_method("node").preset("tiny"), hidden=7)
    assert cmd.train == dataclasses.replace(TrainConfig.preset("tiny"), steps=3)


def test_a_library_error_s_fields_and_remedies_are_printed_as_flags(tmp_path, capsys):
    (tmp_path / "results.json").write_text('{"tuning": {}}')
    for refuse, line in ((lambda: check_same({"steps": 3}, {"steps": 5}, tmp_path),
                          f"error: {tmp_path}: holds output of another configuration (steps: 3 there, 5 here); give "
                          "the same values, --no-resume to recompute from scratch, or another --out folder\n"),
                         (lambda: tuned_settings(tmp_path / "results.json"),
                          f"error: {tmp_path / 'results.json'}: holds no tuned settings (evaluated with "
                          "--no-tuned?)\n")):
        with pytest.raises(InputError) as refused:
            refuse()
        assert "--" not in str(refused.value)  # a Python caller is told the fields
        cli._print_error(refused.value)
        assert capsys.readouterr().err == line


def test_list_and_pair_flags_are_parsed_into_tuples_and_mappings(tmp_path):
    def parsed(group: str, name: str, *argv: str):
        module = importlib.import_module(cli.GROUPS[group][0])
        return parse(module.COMMANDS[name], list(argv), f"vertiadaptor {group} {name}")

    split = parsed("dataset", "split", str(tmp_path), "--test-worlds", "a, b,", "--val-worlds", "").split
    assert (split.test_worlds, split.val_worlds) == (("a", "b"), ())
    assert parsed("worlds", "import-verti-bench", str(tmp_path), "--out", "o", "--ids", "11,62").import_.ids == (11, 62)
    assert parsed("worlds", "generate", "--out", "o", "--levels", "high,low").generate.levels == ("high", "low")
    assert parsed("report", "report", str(tmp_path), "--compare", "a=x", "b=y/z").compare == {"a": Path("x"),
                                                                                                "b": Path("y/z")}
