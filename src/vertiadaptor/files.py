"""Atomic file writing and safe (never pickled) tensor / JSON / YAML files, shared by every stage."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
import stat
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import yaml
from safetensors import safe_open
from safetensors.torch import load_file, save

from .errors import InputError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
"""names that become file or folder names (worlds, episodes, runs, embedding keys): letters, digits,
``.``, ``_``, ``-``, starting with a letter or digit (so never ``..``, a path separator or a hidden file)"""


def check_name(name: object, what: str, path: str | Path | None = None) -> str:
    """``name`` if it matches :data:`NAME_PATTERN`, else an InputError naming ``path`` and ``what`` it is."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise InputError(f"{what} {name!r} is not a safe name (1-128 letters, digits, '.', '_', '-', "
                         "starting with a letter or digit)", path)
    return name


def recorded_path(path: str | Path, folder: str | Path) -> str:
    """``path`` as a file in ``folder`` records it: a relative ``path`` (to the working directory) relative to
    ``folder``, so the record stays right wherever ``folder`` and what it names are moved together; an absolute
    one as given."""
    if Path(path).is_absolute():
        return str(path)
    return os.path.relpath(os.path.realpath(path), os.path.realpath(folder))


def resolve_recorded(recorded: str | Path, folder: str | Path) -> Path:
    """The path a file in ``folder`` records (:func:`recorded_path`): an absolute one as it is; a relative one
    against ``folder``, or as given (against the working directory: files written before paths were recorded
    relative to their folder) where only that exists."""
    recorded = Path(recorded)
    if recorded.is_absolute():
        return recorded
    beside = os.path.join(folder, recorded)
    if not os.path.exists(beside) and recorded.exists():
        return recorded
    tidy = os.path.normpath(beside)  # without "folder/..", where no symlink on the way makes it another path
    return Path(tidy if os.path.realpath(tidy) == os.path.realpath(beside) else beside)


def _temporary_name(name: str) -> str:
    """The hidden name :func:`atomic_write` writes ``name`` under first: ``.NAME.XXXXXXXX.tmp``, random X."""
    return f".{name}.{secrets.token_hex(4)}.tmp"


TEMPORARY_NAME_BYTES = len(_temporary_name(""))
"""the bytes the temporary name written beside an output adds to the output's name"""

_FILESYSTEM_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT, errno.ENAMETOOLONG,
                                errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ELOOP})


def filesystem_error(e: OSError, path: str | Path | None = None, *, of_path: bool = False) -> InputError | None:
    """``e`` as an InputError naming its file (``path`` where it names none, or always with ``of_path``) when the
    user's paths or file system caused it (read-only, no permission, no space, a name too long, a file where a folder
    belongs or the reverse, a folder to make where a file is); None for any other."""
    if e.errno not in _FILESYSTEM_ERRNOS:
        return None
    return InputError(e.strerror or str(e), path if of_path or e.filename is None else e.filename)


@contextlib.contextmanager
def filesystem_errors(path: str | Path, *, of_path: bool = False) -> Iterator[None]:
    """Raise the OSErrors of :func:`filesystem_error` inside the block as InputErrors naming their file (``path``
    where they name none, or always with ``of_path``)."""
    try:
        yield
    except OSError as e:
        error = filesystem_error(e, path, of_path=of_path)
        if error is None:
            raise
        raise error from None


def _name_max(path: Path) -> int:
    """The longest file name (bytes) the file system of the nearest existing folder above ``path`` allows."""
    for folder in path.parents:
        try:
            return os.pathconf(folder, "PC_NAME_MAX")
        except OSError:  # missing, or a name too long itself
            continue
    return 255


def check_output_path(path: str | Path, suffixes: tuple[str, ...] = (), what: str = "the output") -> Path:
    """``path`` if an output can be written there through a temporary name beside it; else an InputError naming it:
    a name not ending in one of ``suffixes`` (when given: the formats the output can be written in, ``what`` names
    it), a folder on the way that is a file or a symlink to nothing, ``path`` itself a symlink to nothing, or a name
    (``path``'s with :data:`TEMPORARY_NAME_BYTES` more) longer than the file system allows."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise InputError(f"{what} must end in {', '.join(suffixes)} (the formats it is written in)"
                         + (f", not {path.suffix!r}" if path.suffix else ""), path)
    limit = _name_max(path)
    for part in path.parts[:-1]:
        if len(os.fsencode(part)) > limit:
            raise InputError(f"a folder name on the way is {len(os.fsencode(part))} bytes, more than the {limit} a "
                             "file name may have here", path)
    size = len(os.fsencode(path.name))
    if size + TEMPORARY_NAME_BYTES > limit:
        raise InputError(f"the name is {size} bytes: with the temporary name written beside it first "
                         f"({TEMPORARY_NAME_BYTES} bytes more) it exceeds the {limit} bytes a file name may have here; "
                         "choose a shorter name", path)
    for p in (path, *path.parents):
        if p.is_symlink() and not p.exists():
            raise InputError(f"is a symlink to {os.readlink(p)}, which does not exist", p)
        if p is not path and p.exists():
            if not p.is_dir():
                raise InputError("is a file, not a folder", p)
            break
    return path


def _temporary_file(path: Path) -> tuple[Path, int]:
    """A new empty file beside ``path`` under a temporary name, created as ``open(..., "w")`` creates a file, and
    the mode that gave it (``0o666`` less the umask)."""
    while True:
        tmp = path.with_name(_temporary_name(path.name))
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        mode = stat.S_IMODE(os.fstat(fd).st_mode)
        os.close(fd)
        return tmp, mode


def atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then move it into place
    (``os.replace``: readers see the old file or the new one, never a partial one). The file gets the mode a
    plain ``open()`` gives it, also where ``write`` makes a file of its own (safetensors does, mode 600). A path that
    cannot be written (:func:`check_output_path`, a read-only or forbidden folder, a full disk) is an InputError
    naming it."""
    path = Path(path)
    with filesystem_errors(path):
        check_output_path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
    with filesystem_errors(path, of_path=True):  # an error on the temporary file is one of writing ``path``
        tmp, mode = _temporary_file(path)
        try:
            write(str(tmp))
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, atomically."""
    atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text))


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    write_text(path, json.dumps(obj, indent=2) + "\n")


def write_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write tensors (moved to the CPU) as safetensors with string ``metadata``, atomically. The header's keys
    are written sorted (safetensors orders the metadata at random, per process and per call), so identical tensors
    and metadata give identical bytes."""
    raw = save({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, metadata=metadata)
    length = int.from_bytes(raw[:8], "little")
    header = json.dumps(json.loads(raw[8:8 + length]), sort_keys=True, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)  # the tensor data starts 8-byte aligned, as safetensors writes it

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(len(header).to_bytes(8, "little") + header)
            f.write(memoryview(raw)[8 + length:])
    atomic_write(path, write)


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
"""the formats a figure (matplotlib) is written in, by the output's suffix"""

MAX_YAML_DEPTH = 64
"""the deepest nesting of mappings and lists a YAML file may have (Verti-Bench configs and ROS 2 bag metadata
nest a few levels deep); deeper is refused before it is built, where Python's recursion would fail"""
MAX_YAML_NODES = 1_000_000
"""the most values (scalars, lists, mappings) a YAML file may expand to with its aliases counted as often as they
are used (a Verti-Bench config of 256 patches and 10 start / goal pairs has about 4,000); more is refused before
anything is built, so a few lines of nested aliases cannot expand to billions"""


def read_text(path: str | Path) -> str:
    """The text of a UTF-8 file; InputError naming the file if missing, unreadable or not UTF-8."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError("missing file", path) from None
    except OSError as e:
        raise InputError(f"cannot read it ({e.strerror or e})", path) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})", path) from None


def read_json(path: str | Path) -> Any:
    """Parse a JSON file (:func:`read_text`); InputError naming the file if missing, not UTF-8 or malformed."""
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e})", path) from None
    except RecursionError:
        raise InputError("not readable JSON: nested too deep", path) from None


def _check_yaml_size(text: str, path: Path) -> None:
    """InputError naming ``path`` if the YAML ``text`` nests deeper than :data:`MAX_YAML_DEPTH` or expands to more
    than :data:`MAX_YAML_NODES` values; one pass over the parser's events, nothing built."""
    expanded: dict[str, int] = {}  # anchor -> the values its node expands to
    open_nodes: list[list] = []  # [values so far, anchor] of each mapping / list being read
    total = 0
    for event in yaml.parse(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
        if isinstance(event, yaml.CollectionStartEvent):
            open_nodes.append([1, event.anchor])
            if len(open_nodes) > MAX_YAML_DEPTH:
                raise InputError(f"YAML nested deeper than {MAX_YAML_DEPTH} levels (at line "
                                 f"{event.start_mark.line + 1})", path)
            continue
        if isinstance(event, yaml.CollectionEndEvent):
            count, anchor = open_nodes.pop()
        elif isinstance(event, yaml.ScalarEvent):
            count, anchor = 1, event.anchor
        elif isinstance(event, yaml.AliasEvent):
            count, anchor = expanded.get(event.anchor, 1), None
        else:  # stream and document starts and ends
            continue
        if anchor is not None:
            expanded[anchor] = count
        if open_nodes:
            open_nodes[-1][0] += count
            reached = open_nodes[-1][0]
        else:  # a document's root
            total += count
            reached = total
        if reached > MAX_YAML_NODES:
            raise InputError(f"YAML expands to more than {MAX_YAML_NODES:,} values with its aliases (at line "
                             f"{event.start_mark.line + 1}); refusing to build it", path)


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file (:func:`read_text`, safe types only), its size bounded first (:data:`MAX_YAML_DEPTH`,
    :data:`MAX_YAML_NODES`); InputError naming the file if missing, not UTF-8, malformed or too large."""
    path = Path(path)
    text = read_text(path)
    try:
        _check_yaml_size(text, path)
        return yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise InputError(f"YAML syntax error{where}: {' '.join(str(e.problem or e.context).split())}",
                         path) from None
    except yaml.YAMLError as e:
        raise InputError(f"YAML syntax error: {' '.join(str(e).split())}", path) from None


def read_tensors(path: Path, step: int | None = None) -> dict[str, torch.Tensor]:
    """Load a safetensors file; with ``step``, check that its metadata carries that step."""
    if not Path(path).exists():
        raise InputError("missing file", path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types
        raise InputError(f"not a readable safetensors file ({e})", path) from e
    if step is not None and meta.get("step") != str(step):
        raise InputError(f"step {meta.get('step')} does not match the JSON's step {step} "
                         "(checkpoint interrupted while writing?)", path)
    return tensors


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimizer state dict into tensors (safetensors) and JSON-able rest."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{pid}.{name}"] = v
            else:
                scalars[f"{pid}.{name}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], rest: dict) -> None:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("optimizer."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for key, v in rest["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": rest["param_groups"]})
