"""Atomic file writing and safe (never pickled) tensor / JSON files, shared by every stage."""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Callable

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


def atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then move it into place
    (``os.replace``: readers see the old file or the new one, never a partial one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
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
