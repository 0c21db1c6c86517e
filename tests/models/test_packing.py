"""Packed runs (``vertiadaptor pretrained pack``): only what inference needs, self-contained wherever it is copied,
the same predictions as the run (fp32 exactly; bf16 exactly those of the run with its parameters rounded to
bfloat16), the name ``pretrained`` for the shipped prior, and ``verify`` against recipe.json."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.models import api, checkpoint
from vertiadaptor.models.packing import pack, verify

pytestmark = pytest.mark.usefixtures("one_thread")
SWAE_FILES = [f"swae-{m}/model.{ext}" for m in ("elevation", "semantic") for ext in ("json", "safetensors")]


@pytest.fixture(scope="module")
def hist_run(tiny_runs) -> Path:
    """A 2-step history-aware VA (the shipped prior's method) on the tiny store's codes."""
    out = tiny_runs / "va-hist"
    if not (out / "model.json").exists():
        assert cli.main(["train", "--method", "va-hist", "--data", str(tiny_runs / "data.zarr"), "--out", str(out),
                         "--preset", "tiny", "--steps", "2", "--num-trajectories", "5", "--num-examples", "2",
                         "--no-progress", "--json"]) == 0
    return out


@pytest.fixture(scope="module")
def packed(hist_run, tmp_path_factory) -> dict[str, Path]:
    """The run packed in fp32 and in bf16, each then copied to another folder (the packs themselves removed)."""
    root = tmp_path_factory.mktemp("packed")
    out = {}
    for weights in ("fp32", "bf16"):
        pack(hist_run, root / f"pack-{weights}", weights)
        out[weights] = Path(shutil.copytree(root / f"pack-{weights}", root / "moved" / weights))
        shutil.rmtree(root / f"pack-{weights}")
    return out


def _episode(tiny_runs: Path) -> str:
    return sorted(DatasetStore(tiny_runs / "data.zarr").episode_attrs())[0]


def _rollout(run, tiny_runs: Path) -> torch.Tensor:
    """The run adapted on 2.5 s of an episode, rolled out over the next 8 steps of the same drive's commands."""
    examples, _ = api.episode_examples(run, tiny_runs / "data.zarr", _episode(tiny_runs), 0.0, 2.5)
    predictor = api.adapt(run, examples)
    controls = examples.control[None, :8]
    return api.rollout(predictor, examples.pose[0], controls, examples.embedding[None, :8],
                       previous_controls=torch.zeros(2, 2))


def test_a_packed_folder_holds_what_inference_needs_and_its_record(packed, hist_run):
    folder = packed["fp32"]
    files = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    assert files == sorted(["README.md", "model.json", "model.safetensors", "recipe.json", *SWAE_FILES])
    meta, run_meta = (json.loads((f / "model.json").read_text()) for f in (folder, hist_run))
    assert "path" not in meta["data"] and meta["data"]["trained_on"] == run_meta["data"]["path"]
    assert meta["swae"] == {"elevation": "swae-elevation", "semantic": "swae-semantic", "precision": "fp32"}
    assert {k: v for k, v in meta.items() if k not in ("data", "swae")} == \
        {k: v for k, v in run_meta.items() if k != "data"}  # fp32: the same tensors, the same sha256
    store = DatasetStore(run_meta["data"]["path"])
    sources = store.embedding_checkpoints(run_meta["data"]["embeddings"])
    for name in SWAE_FILES:
        folder_name, file = name.split("/")
        assert (folder / name).read_bytes() == (sources[folder_name == "swae-semantic"] / file).read_bytes()
    recipe = json.loads((folder / "recipe.json").read_text())
    assert recipe["run"]["method"] == "va-hist" and recipe["run"]["step"] == run_meta["step"] == 2
    assert recipe["run"]["seed"] == run_meta["training"]["seed"] and recipe["run"]["steps"] == 2
    assert recipe["run"]["data"]["path"] == run_meta["data"]["path"] and recipe["weights"] == "fp32"
    listed = {name: {"bytes": (folder / name).stat().st_size,
                     "sha256": hashlib.sha256((folder / name).read_bytes()).hexdigest()} for name in files
              if name != "recipe.json"}
    assert recipe["files"] == listed and recipe["size_bytes"] == sum(f["bytes"] for f in listed.values())
    head = subprocess.run(["git", "-C", str(Path(checkpoint.__file__).parent), "rev-parse", "HEAD"],
                          capture_output=True, text=True)
    assert recipe["commit"] == (head.stdout.strip() if head.returncode == 0 else "unknown")
    assert recipe["machine"]["cpu_count"] >= 1 and recipe["machine"]["torch"] == torch.__version__
    assert recipe["files"]["model.safetensors"]["sha256"] in (folder / "README.md").read_text()


def test_a_packed_fp32_run_predicts_exactly_as_the_run(packed, hist_run, tiny_runs):
    assert torch.equal(_rollout(api.load(packed["fp32"]), tiny_runs), _rollout(api.load(hist_run), tiny_runs))


def test_a_packed_bf16_run_is_the_run_with_its_parameters_rounded_to_bfloat16(packed, hist_run, tiny_runs):
    """bf16 rounding of the parameters is the only change, so the packed run must predict bit for bit what the
    run with its parameters rounded in memory does; its buffers (normaliser, prior) are kept in float32. Each
    parameter moves by at most 2^-9 of itself, so a rollout of a few steps moves by a small fraction of the
    motion: bounded here at 5 % of the rollout's displacement."""
    rounded = api.load(hist_run)
    with torch.no_grad():
        for p in rounded.model.parameters():
            p.copy_(p.bfloat16().float())
    assert all(torch.equal(a, b) for a, b in zip(rounded.model.buffers(), api.load(hist_run).model.buffers()))
    weights = (packed["bf16"] / "model.safetensors").stat().st_size
    assert weights < 0.6 * (packed["fp32"] / "model.safetensors").stat().st_size
    poses = _rollout(api.load(packed["bf16"]), tiny_runs)
    assert torch.equal(poses, _rollout(rounded, tiny_runs))
    exact = _rollout(api.load(hist_run), tiny_runs)
    moved = (exact[..., :3] - exact[:, :1, :3]).norm(dim=-1).max()
    assert 0 < (poses - exact)[..., :3].norm(dim=-1).max() <= 0.05 * moved


def test_adapt_runs_a_moved_pack_from_another_folder(packed, hist_run, tiny_runs, tmp_path, monkeypatch, capsys):
    (tmp_path / "cwd").mkdir()
    shutil.copytree(packed["fp32"], tmp_path / "elsewhere" / "prior")
    monkeypatch.chdir(tmp_path / "cwd")
    episode = _episode(tiny_runs)
    assert cli.main(["adapt", "--run", "../elsewhere/prior", "--data", str(tiny_runs / "data.zarr"), "--episode",
                     episode, "--seconds", "2.5", "--out", "adapted", "--json"]) == 0
    capsys.readouterr()
    run, predictor, record = api.load_adapted("adapted")
    assert record["run"]["path"] == "../../elsewhere/prior" and run.method == "va-hist"
    original = api.load(hist_run)
    examples, _ = api.episode_examples(original, tiny_runs / "data.zarr", episode, 0.0, 2.5)
    assert torch.equal(predictor.adapted_state()["alpha"], api.adapt(original, examples).adapted_state()["alpha"])


def test_the_name_pretrained_is_the_shipped_prior(packed, tiny_runs, tmp_path, monkeypatch, capsys):
    shipped = Path(shutil.copytree(packed["bf16"], tmp_path / "site" / "pretrained"))
    monkeypatch.setattr(checkpoint, "PRETRAINED_DIR", shipped)
    monkeypatch.chdir(tmp_path)
    run = api.load("pretrained")
    assert run.meta["run_dir"] == str(shipped) and run.meta["sha256"] == \
        json.loads((shipped / "model.json").read_text())["sha256"]
    assert cli.main(["adapt", "--run", "pretrained", "--data", str(tiny_runs / "data.zarr"), "--episode",
                     _episode(tiny_runs), "--seconds", "2.5", "--out", "adapted", "--json"]) == 0
    assert api.load_adapted("adapted")[0].meta["run_dir"] == str(shipped)
    assert cli.main(["pretrained", "verify", "pretrained", "--json"]) == 0
    capsys.readouterr()
    (tmp_path / "pretrained").mkdir()  # a folder of that name here is the user's, not the shipped one
    with pytest.raises(InputError, match="no model.json"):
        api.load("pretrained")


def test_without_a_shipped_prior_the_error_names_the_folder(tmp_path, monkeypatch, capsys):
    empty = tmp_path / "site" / "pretrained"
    empty.mkdir(parents=True)
    (empty / "README.md").write_text("nothing shipped\n")
    monkeypatch.setattr(checkpoint, "PRETRAINED_DIR", empty)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError) as error:
        api.load("pretrained")
    assert error.value.path == empty and "make pretrained" in error.value.problem
    assert cli.main(["adapt", "--run", "pretrained", "--data", "d.zarr", "--episode", "e", "--out", "a"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(empty) in err and "make pretrained" in err, err


def test_verify_finds_a_flipped_byte_a_missing_and_an_unlisted_file(packed, tmp_path, capsys):
    folder = Path(shutil.copytree(packed["fp32"], tmp_path / "pack"))
    assert verify(folder).ok
    weights = folder / "swae-semantic" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01
    weights.write_bytes(bytes(data))
    (folder / "README.md").unlink()
    (folder / "notes.txt").write_text("mine\n")
    found = verify(folder)
    assert (found.differ, found.missing, found.unlisted) == (["swae-semantic/model.safetensors"], ["README.md"],
                                                              ["notes.txt"])
    assert cli.main(["pretrained", "verify", str(folder)]) == 2
    assert "differ: swae-semantic/model.safetensors" in capsys.readouterr().err


def test_pack_replaces_an_earlier_pack_with_the_same_bytes_and_refuses_other_folders(packed, hist_run, tmp_path):
    again = tmp_path / "again"
    shutil.copytree(packed["bf16"], again)
    pack(hist_run, again, "bf16")
    for name in ("model.json", "model.safetensors", *SWAE_FILES):
        assert (again / name).read_bytes() == (packed["bf16"] / name).read_bytes(), name
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError, match="not an earlier pack"):
        pack(hist_run, tmp_path / "mine")
    with pytest.raises(InputError, match="already a packed run"):
        pack(again, tmp_path / "twice")


def test_the_shipped_prior_verifies_and_fits_its_budget():
    if not (checkpoint.PRETRAINED_DIR / "model.json").exists():
        pytest.skip("no prior shipped in this checkout (make pretrained)")
    found = verify(checkpoint.PRETRAINED_DIR)
    assert found.ok, found
    recipe = json.loads((checkpoint.PRETRAINED_DIR / "recipe.json").read_text())
    assert recipe["size_bytes"] <= 15 * 2**20 and api.load("pretrained").method == recipe["run"]["method"]


@pytest.mark.slow
def test_evaluate_takes_the_shipped_prior_by_name(packed, hist_run, tiny_runs, tmp_path, monkeypatch, capsys):
    """``evaluate --runs pretrained`` scores the shipped folder, recorded by its absolute path, exactly as the run
    it was packed from (fp32: the same predictions)."""
    monkeypatch.setattr(checkpoint, "PRETRAINED_DIR", packed["fp32"])
    monkeypatch.chdir(tmp_path)
    protocol = ["--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3", "--no-progress"]
    for name, run in (("shipped", "pretrained"), ("original", str(hist_run))):
        assert cli.main(["evaluate", "--runs", run, "--data", str(tiny_runs / "data.zarr"), "--out", name,
                         *protocol, "--json"]) == 0
    capsys.readouterr()
    shipped, original = (json.loads((tmp_path / name / "results.json").read_text())["methods"]
                         for name in ("shipped", "original"))
    assert shipped["va-hist"]["runs"] == [str(packed["fp32"])]  # the shipped folder, absolute
    for label in original:
        assert {k: v for k, v in shipped[label].items() if k != "runs"} == \
            {k: v for k, v in original[label].items() if k != "runs"}, label
