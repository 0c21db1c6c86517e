"""Atomic file writing and safe (never pickled) tensor / JSON files, shared by every stage."""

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
from safetensors import safe_open
from safetensors.torch import load_file, save_file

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


def check_output_path(path: str | Path) -> Path:
    """``path`` if an output can be written there through a temporary name beside it; else an InputError naming it:
    a folder on the way that is a file or a symlink to nothing, ``path`` itself a symlink to nothing, or a name
    (``path``'s with :data:`TEMPORARY_NAME_BYTES` more) longer than the file system allows."""
    path = Path(path)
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
    """Write tensors (moved to the CPU) as safetensors with string ``metadata``, atomically."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))


def read_json(path: Path) -> dict:
    """Parse a JSON file; InputError naming the file if missing or malformed."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise InputError("missing file", path) from e
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e})", path) from e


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
