"""Packed runs: what inference needs of a trained run in one self-contained folder, and its check.

``pack(run_dir, out, weights)`` writes into ``out``

    model.json, model.safetensors    the run's model: its tensors in float32 or, with ``weights="bf16"``, its parameters in
                                     bfloat16 (read back as float32, ``checkpoint.run_from``; the normaliser's
                                     buffers and the prior coefficients stay float32); ``swae`` names the two SWAE
                                     folders below relative to it, with the precision the codes were encoded in,
                                     and the training store is kept as ``data.trained_on``, as the run recorded
                                     it (provenance only: nothing reads it)
    swae-elevation/, swae-semantic/  the SWAE checkpoints of the run's codes (model.json + model.safetensors,
                                     byte copies: the codes' cache key hashes their bytes); absent for a run
                                     trained without terrain input
    recipe.sh                        the commands that made the run (``recipe``; absent without one)
    README.md                        what recipe.json says, for a person
    recipe.json                      (last) the run's training record, the commit of the checkout that packed
                                     it, the machine, the weights dtype, the size and each other file's bytes and
                                     sha256

and nothing of the training (trainer states, metrics, TensorBoard). Everything but README.md and recipe.json
(which name the commit and the machine) depends only on the run, so a rebuild on the same CPU kind gives the
same bytes. The folder is written beside ``out`` first and then put in its place. ``verify(folder)`` checks
every file against recipe.json. The prior shipped with the package (``checkpoint.PRETRAINED_DIR``) is such a
folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from ..checkpoints import MODEL_META, MODEL_WEIGHTS, tensors_digest
from ..dataset.store import DatasetStore
from ..devices import describe_machine
from ..embed.encoding import TerrainEncoder
from ..errors import InputError
from ..files import read_json, read_text, write_json, write_tensors, write_text
from .checkpoint import FORMAT as MODEL_FORMAT
from .checkpoint import load_run, run_folder, training_store

FORMAT = "vertiadaptor.packed/1"
RECIPE, README, RECIPE_SCRIPT = "recipe.json", "README.md", "recipe.sh"
SWAE_FOLDERS = {"elevation": "swae-elevation", "semantic": "swae-semantic"}
WEIGHTS = ("fp32", "bf16")
"""the dtypes a pack stores its weights in"""
_PACKED_NAMES = {MODEL_META, MODEL_WEIGHTS, RECIPE, README, RECIPE_SCRIPT, *SWAE_FOLDERS.values()}


def file_sha256(path: Path) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkout_commit(folder: Path = Path(__file__).resolve().parent) -> dict:
    """``{"commit": git rev-parse HEAD of the checkout holding folder, or "unknown", "dirty": whether tracked
    files differ from it (None when unknown)}``."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = None if commit is None else git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit or "unknown", "dirty": None if status is None else bool(status)}


def _swae_sources(run, run_dir: Path) -> tuple[dict[str, Path], str] | None:
    """The run's (elevation, semantic) SWAE checkpoint folders as its training store's cache records them and
    whether its codes were encoded under bfloat16; None for a run trained without terrain input. InputError
    naming the model.json when they cannot be found or give other codes."""
    key = (run.meta.get("data") or {}).get("embeddings")
    if key is None:
        return None
    store = training_store(run.meta, run_dir)
    paths = None if store is None or not store.exists() else DatasetStore(store).embedding_checkpoints(key)
    if paths is None:
        raise InputError(f"the run's training store ({store}) does not say where the SWAE checkpoints of its codes "
                         f"{key} are; pack it where that store is", run_dir / MODEL_META)
    for precision in ("fp32", "bf16"):
        if TerrainEncoder(*paths, precision=precision).key == key:
            return dict(zip(SWAE_FOLDERS, paths)), precision
    raise InputError(f"the SWAE checkpoints {paths[0]} and {paths[1]} give other codes than the run's {key}",
                     run_dir / MODEL_META)


def _packed_tensors(run, weights: str) -> dict[str, torch.Tensor]:
    """The run's model tensors, its float32 parameters in bfloat16 with ``weights == "bf16"``."""
    state = {k: v.detach().cpu().contiguous() for k, v in run.model.state_dict().items()}
    if weights == "bf16":
        for name, _ in run.model.named_parameters():
            if state[name].dtype == torch.float32:
                state[name] = state[name].to(torch.bfloat16)
    return state


def _check_out(out: Path) -> None:
    """InputError unless ``out`` may be replaced: absent, empty, an earlier pack or holding only a README.md (the
    shipped folder's placeholder)."""
    if out.exists() and not out.is_dir():
        raise InputError("out must be a folder", out, field="out")
    names = {p.name for p in out.iterdir()} if out.is_dir() else set()
    if names and RECIPE not in names and names != {README}:
        raise InputError(f"not an earlier pack (no {RECIPE}) and not empty: choose another out folder", out,
                         field="out")
    if names - _PACKED_NAMES:
        raise InputError(f"holds files a pack does not write ({', '.join(sorted(names - _PACKED_NAMES))}): choose "
                         "another out folder", out, field="out")


def pack(run_dir: str | Path, out: str | Path, weights: str = "fp32", recipe: str | Path | None = None) -> dict:
    """Pack the run ``run_dir`` into ``out`` (module docstring) with its weights stored in ``weights`` (``fp32`` or
    ``bf16``) and the commands of the file ``recipe``; returns recipe.json's content."""
    if weights not in WEIGHTS:
        raise InputError(f"unknown weights dtype {weights!r} (fp32, bf16)")
    run_dir, out = run_folder(run_dir), Path(out)
    run = load_run(run_dir)
    if "swae" in run.meta:
        raise InputError("already a packed run: pack the run it was packed from", run_dir / MODEL_META)
    _check_out(out)
    sources = _swae_sources(run, run_dir)
    commands = None if recipe is None else read_text(recipe)
    tensors = _packed_tensors(run, weights)
    digest = tensors_digest(tensors)
    data = dict(run.meta.get("data") or {})
    trained_on = data.pop("path", None)
    meta = {**{k: v for k, v in run.meta.items() if k not in ("run_dir", "data")},
            "data": {**data, "trained_on": trained_on}, "sha256": digest,
            "swae": None if sources is None else {**SWAE_FOLDERS, "precision": sources[1]}}
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        write_tensors(staging / MODEL_WEIGHTS, tensors, {"step": str(run.step), "sha256": digest,
                                                         "format": MODEL_FORMAT, "weights": weights})
        write_json(staging / MODEL_META, meta)
        for modality, folder in ({} if sources is None else SWAE_FOLDERS).items():
            (staging / folder).mkdir()
            for name in (MODEL_META, MODEL_WEIGHTS):
                shutil.copyfile(sources[0][modality] / name, staging / folder / name)
        if commands is not None:
            write_text(staging / RECIPE_SCRIPT, commands)
        record = _record(run, run_dir, weights, sources, trained_on, commands)
        record["files"] = _files(staging, exclude=(README, RECIPE))
        write_text(staging / README, readme(record))
        record["files"] = _files(staging, exclude=(RECIPE,))
        record["size_bytes"] = sum(f["bytes"] for f in record["files"].values())
        write_json(staging / RECIPE, record)
        os.chmod(staging, 0o755)
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return record


def _record(run, run_dir: Path, weights: str, sources, trained_on, commands: str | None) -> dict:
    """recipe.json's content but the files: the run's training record, the commit, the machine."""
    training = run.meta.get("training") or {}
    return {"format": FORMAT, "run": {
        "method": run.method, "step": run.step, "steps": training.get("steps"), "seed": training.get("seed"),
        "precision": training.get("precision"), "training": run.meta.get("training"), "model": run.meta["model"],
        "data": {**(run.meta.get("data") or {}), "path": trained_on}, "sha256": run.meta.get("sha256"),
        "folder": str(run_dir.resolve())},
        "swae": None if sources is None else {m: str(p.resolve()) for m, p in sources[0].items()},
        "weights": weights, **checkout_commit(), "machine": describe_machine(torch.device("cpu")),
        "recipe": None if commands is None else RECIPE_SCRIPT, "rebuild": "make pretrained"}


def _files(folder: Path, exclude: tuple[str, ...]) -> dict[str, dict]:
    """``{relative path: {"bytes", "sha256"}}`` of every file under ``folder`` but ``exclude``, in name order."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.relative_to(folder).as_posix() not in exclude)
    return {p.relative_to(folder).as_posix(): {"bytes": p.stat().st_size, "sha256": file_sha256(p)} for p in files}


def readme(record: dict) -> str:
    """README.md of a packed folder: recipe.json's content for a person."""
    run = record["run"]
    data = run["data"]
    dirty = " (with uncommitted changes)" if record.get("dirty") else ""
    lines = [f"# Packed {run['method']} run", "",
             f"A `{run['method']}` model trained {run['step']} steps (seed {run['seed']}, {run['precision']}) on "
             f"{data.get('train_worlds')} training worlds of `{Path(str(data.get('path'))).name}` (codes {data.get('embeddings')}), "
             f"packed with its weights in {record['weights']} together with the two SWAEs its terrain codes come "
             "from. Load it with `vertiadaptor.models.api.load(FOLDER)`; the shipped prior is "
             "`api.load(\"pretrained\")` and `vertiadaptor adapt --run pretrained`.", "",
             f"- commit: `{record['commit']}`{dirty}",
             f"- machine: {record['machine']['cpu']}, {record['machine']['cpu_count']} CPUs, torch "
             f"{record['machine']['torch']}",
             f"- recipe: {'`' + record['recipe'] + '`' if record['recipe'] else 'not recorded'}; rebuild with "
             f"`{record['rebuild']}` at that commit on the same CPU kind (meant to give every file but this one and "
             "recipe.json byte for byte; `git diff --stat` shows whether it did); `vertiadaptor pretrained verify "
             "FOLDER` checks every file "
             "against recipe.json", "", "| file | bytes | sha256 |", "|---|---|---|"]
    lines += [f"| `{name}` | {f['bytes']} | `{f['sha256']}` |" for name, f in record["files"].items()]
    return "\n".join(lines) + "\n"


@dataclasses.dataclass
class Verified:
    """What :func:`verify` found: files recipe.json lists that are missing or whose bytes differ, and files it
    does not list."""

    path: Path
    checked: int
    missing: list[str]
    differ: list[str]
    unlisted: list[str]

    @property
    def ok(self) -> bool:
        return not (self.missing or self.differ or self.unlisted)


def verify(folder: str | Path) -> Verified:
    """Every file recipe.json of the packed ``folder`` (``checkpoint.run_folder``: ``pretrained`` is the shipped
    prior) lists, checked for its size and sha256, and the files it does not list; InputError naming recipe.json
    when it is not one."""
    folder = run_folder(folder)
    path = folder / RECIPE
    record = read_json(path)
    if not isinstance(record, dict) or record.get("format") != FORMAT or not isinstance(record.get("files"), dict):
        raise InputError(f"not a {FORMAT} recipe (make one with `vertiadaptor pretrained pack`)", path)
    missing, differ = [], []
    for name, expected in sorted(record["files"].items()):
        file = folder / name
        if not file.is_file():
            missing.append(name)
        elif not isinstance(expected, dict) or file.stat().st_size != expected.get("bytes") \
                or file_sha256(file) != expected.get("sha256"):
            differ.append(name)
    present = set(_files(folder, exclude=(RECIPE,))) if folder.is_dir() else set()
    return Verified(folder, len(record["files"]), missing, differ, sorted(present - set(record["files"])))
