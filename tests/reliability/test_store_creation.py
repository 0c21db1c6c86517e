"""Creators racing for one new dataset store (two `collect --out` at once): exactly one creates it, the others
open the store it created, and nothing is left beside it."""

from __future__ import annotations

import multiprocessing as mp
import threading
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vertiadaptor.dataset.store import SCHEMA, DatasetStore
from vertiadaptor.errors import InputError

ROUNDS = 12
CREATORS = 4


def _create(job: tuple[Path, int, object]) -> object:
    """Creator ``who``: once all creators wait at ``barrier``, create (or open) the store at ``path``; its
    collect attributes, or the text of an InputError."""
    path, who, barrier = job
    barrier.wait(timeout=60)
    try:
        store = DatasetStore(path, create=True, attrs={"collect": {"creator": who}})
    except InputError as e:
        return str(e)
    assert store.attrs["schema"] == SCHEMA
    return store.attrs["collect"]


def _race_threads(path: Path) -> list[object]:
    barrier = threading.Barrier(CREATORS)
    results: list[object] = [None] * CREATORS

    def run(who: int) -> None:
        try:
            results[who] = _create((path, who, barrier))
        except BaseException as e:  # reported by the caller's assertions
            results[who] = e

    threads = [threading.Thread(target=run, args=(who,)) for who in range(CREATORS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=90)
    assert not any(t.is_alive() for t in threads)
    return results


def _check_one_winner(results: list[object], path: Path) -> None:
    assert not [r for r in results if isinstance(r, BaseException)], results
    assert all(isinstance(r, dict) for r in results), results  # a created store is whole, so all open it
    assert len({r["creator"] for r in results}) == 1, results
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary folder left behind


def test_concurrent_creators_of_one_new_store_threads(tmp_path):
    for round_ in range(ROUNDS):
        path = tmp_path / f"round-{round_}" / "data.zarr"
        if round_ % 2:
            path.mkdir(parents=True)  # an empty folder the user made: replaced, like a missing one
        _check_one_winner(_race_threads(path), path)


def test_concurrent_creators_of_one_new_store_processes(tmp_path):
    """One process a creator (as two `collect` runs), each waiting at a barrier, so all of them race."""
    context = mp.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(CREATORS, mp_context=context) as pool:
        for round_ in range(ROUNDS):
            path = tmp_path / f"round-{round_}" / "data.zarr"
            if round_ % 2:
                path.mkdir(parents=True)
            barrier = manager.Barrier(CREATORS)
            futures = [pool.submit(_create, (path, who, barrier)) for who in range(CREATORS)]
            _check_one_winner([f.result(timeout=120) for f in futures], path)


def test_concurrent_creators_on_a_folder_that_is_not_a_store(tmp_path):
    path = tmp_path / "data.zarr"
    (path / "notes").mkdir(parents=True)
    for _ in range(ROUNDS):
        results = _race_threads(path)
        assert all(isinstance(r, str) and "exists and is not a dataset store" in r for r in results), results
        assert sorted(p.name for p in tmp_path.iterdir()) == ["data.zarr"]
        assert [p.name for p in path.iterdir()] == ["notes"]
