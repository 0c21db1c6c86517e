"""Shared fixtures: tiny worlds built once per test session."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

import torch

import tiny_adapt_runs
from vertiadaptor import checkpoints
from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import generate_world
from vertiadaptor.worlds.verti_bench import PACKAGED

if os.environ.get("PYTEST_XDIST_WORKER"):  # `make test` runs one worker per core: one torch thread each
    torch.set_num_threads(1)

VERTI_BENCH = Path(__file__).resolve().parents[2] / "shared" / "verti_bench"


@pytest.fixture(scope="session")
def verti_bench_dir() -> Path:
    """The shared Verti-Bench folder beside this checkout, else the worlds packaged with the project."""
    return VERTI_BENCH if (VERTI_BENCH / "Configs" / "Final").is_dir() else PACKAGED


@pytest.fixture(scope="session")
def _recorded_dataset_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("recorded")
    worlds = []
    for k, level in enumerate(("low", "medium", "high", "low", "medium", "high")):
        w = generate_world(level, "mixed", k, size_m=20.0)
        worlds.append((w.save(root / "worlds" / w.name), w))
    store = DatasetStore(root / "data.zarr", create=True)
    list(collect(store, worlds, CollectConfig(2, 4.0, seed=0, start_margin_m=4.0), LocalExecutor(1)))
    return root / "data.zarr"


@pytest.fixture
def recorded_dataset(_recorded_dataset_dir, tmp_path) -> DatasetStore:
    """A fresh copy of a small recorded dataset: 6 worlds of 20 m (2 per level), 2 episodes of 4 s each."""
    return DatasetStore(shutil.copytree(_recorded_dataset_dir, tmp_path / "data.zarr"))


@pytest.fixture
def kill_checkpoint(monkeypatch):
    """``kill_checkpoint(step, writes)``: the checkpoint of ``step`` is killed (``KeyboardInterrupt``) after
    ``writes`` of its three file writes (trainer state, weights, model.json); ``monkeypatch.undo()`` disarms."""
    def arm(step: int, writes: int) -> None:
        done = {"n": 0}

        def dying(real, step_of):
            def write(path, obj, *rest):
                if step_of(obj, *rest) == step:
                    done["n"] += 1
                    if done["n"] == writes + 1:  # the kill happens once
                        raise KeyboardInterrupt("killed")
                real(path, obj, *rest)
            return write

        monkeypatch.setattr(checkpoints, "write_tensors", dying(checkpoints.write_tensors, lambda t, m: int(m["step"])))
        monkeypatch.setattr(checkpoints, "write_json", dying(checkpoints.write_json, lambda obj: obj["step"]))
    return arm


@pytest.fixture
def cpu_bf16(monkeypatch):
    """``cpu_bf16(fast)``: this CPU reports bf16 matrix units (AMX tiles) when ``fast``, else neither AMX nor
    AVX512-BF16, whatever the machine has (the probes ``devices.has_fast_bf16`` reads)."""
    def report(fast: bool) -> None:
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: fast, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    return report


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for the module's tests (the same computation as the evaluation's worker processes)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory) -> Path:
    """The folder of ``tiny_adapt_runs.build``: a small store with codes and 2-step runs of several methods."""
    return tiny_adapt_runs.build(tmp_path_factory.mktemp("adapt-runs"))


@pytest.fixture
def parse_robot_calls(monkeypatch) -> list[str]:
    """The texts ``sim.robots.parse_robot`` is called with from now on, by any module (each module's own binding
    of the function is replaced by a counting one)."""
    import sys

    from vertiadaptor.sim import robots

    calls, original = [], robots.parse_robot

    def counting(text: str):
        calls.append(text)
        return original(text)

    for name, module in list(sys.modules.items()):
        if name.startswith("vertiadaptor") and getattr(module, "parse_robot", None) is original:
            monkeypatch.setattr(module, "parse_robot", counting)
    return calls
