"""``vertiadaptor pretrained pack`` and ``verify``: a trained run packed for inference into a self-contained folder
(``models.packing``), such as the prior shipped with the package, and the check of such a folder's files."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ..commandline import Command, OutputOptions
from ..files import check_output_path
from .packing import pack, verify


@dataclasses.dataclass(kw_only=True)
class PackCommand(OutputOptions):
    """Copy what inference needs of a run (model.json, the weights, both SWAE checkpoints of its codes; no trainer
    state, metrics or TensorBoard) into OUT, with recipe.json and README.md (the training record, the commit, the
    machine, the size and each file's sha256)."""

    run: Path
    """run directory of `vertiadaptor train`"""
    out: Path
    """the packed folder to write (absent, empty or an earlier pack: it is replaced)"""
    weights: Literal["fp32", "bf16"] = "fp32"
    """the dtype the weights are stored in (bf16: the parameters rounded to bfloat16, half the bytes; read back
    as float32)"""
    recipe: Path | None = None
    """a file of the commands that made the run, copied into OUT as recipe.sh"""


def run_pack(cmd: PackCommand) -> dict:
    check_output_path(cmd.out)
    record = pack(cmd.run, cmd.out, cmd.weights, cmd.recipe)
    return {"out": str(cmd.out), "method": record["run"]["method"], "step": record["run"]["step"],
            "weights": record["weights"], "commit": record["commit"], "size_bytes": record["size_bytes"],
            "files": len(record["files"])}


@dataclasses.dataclass
class VerifyCommand(OutputOptions):
    """Check every file of a packed folder against the bytes and sha256 its recipe.json lists (exit 2 if one is
    missing or differs, or a file is not listed)."""

    folder: Annotated[Path, tyro.conf.Positional]
    """packed folder (pretrained: the prior shipped with the package)"""


def run_verify(cmd: VerifyCommand) -> dict:
    found = verify(cmd.folder)
    return {"path": str(found.path), "ok": found.ok, "checked": found.checked, "missing": found.missing,
            "differ": found.differ, "unlisted": found.unlisted}


def verify_failure(result: dict) -> str | None:
    """What a verify result found wrong (the command then exits 2), None if nothing."""
    if result["ok"]:
        return None
    found = [f"{kind}: {', '.join(result[kind])}" for kind in ("missing", "differ", "unlisted") if result[kind]]
    return f"{result['path']}: {'; '.join(found)}"


COMMANDS = {
    "pack": Command(PackCommand, run_pack, "pack a trained run for inference into a self-contained folder"),
    "verify": Command(VerifyCommand, run_verify, "check a packed folder's files against its recipe.json",
                      failure=verify_failure),
}
