"""Concurrent readers and writers on one dataset store."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from vertiadaptor.collect.collector import collect
from vertiadaptor.dataset.store import LOCK_FILE, DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.parallel import LocalExecutor

HOLD_LOCK = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
sys.stdin.read()
"""
"""a writer of another process, as the store's lock protocol has it (flock, then the pid), without the
seconds of importing vertiadaptor"""


def _damage(path, ids: list[str]) -> None:
    """Three ways a killed writer left episode folders: no zarr.json, empty attributes, an array missing."""
    (path / "episodes" / ids[0] / "zarr.json").unlink()
    (path / "episodes" / ids[1] / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {}}')
    shutil.rmtree(path / "episodes" / ids[2] / "pose")


def test_readers_change_nothing_and_report_incomplete_episodes(recorded_dataset, store_files, capsys):
    path = recorded_dataset.path
    ids = recorded_dataset.episode_ids()
    _damage(path, ids)
    (path / ".staging" / "4242" / "half-written").mkdir(parents=True)
    before = store_files(path)
    store = DatasetStore(path)
    assert "3 incomplete episode folder(s)" in capsys.readouterr().err
    assert store.episode_ids() == ids[3:]
    assert set(store.incomplete_episodes()) == set(ids[:3])
    info = store.info()
    assert info["episodes"] == len(ids) - 3 and info["incomplete_episodes"] == 3
    store.episodes()
    with pytest.raises(InputError, match=f"episode {ids[1]} is incomplete"):
        store.episode(ids[1])
    assert store_files(path) == before and (path / ".staging" / "4242").is_dir()


def test_incomplete_episodes_are_collected_again(recorded_dataset, recorded_worlds, recorded_config, store_files):
    path = recorded_dataset.path
    reference = store_files(path, "episodes", "worlds")
    _damage(path, recorded_dataset.episode_ids())
    progress = list(collect(DatasetStore(path), recorded_worlds, recorded_config, LocalExecutor(1)))
    assert progress[-1]["new"] == 3 and progress[-1]["replaced"] == 3
    assert store_files(path, "episodes", "worlds") == reference
    assert not DatasetStore(path).incomplete_episodes() and not any((path / ".staging").iterdir())


def test_a_second_writer_is_refused_naming_the_holder(recorded_dataset, recorded_worlds, recorded_config):
    recorded_dataset.remove_episode(recorded_dataset.episode_ids()[0])
    running = collect(recorded_dataset, recorded_worlds, recorded_config, LocalExecutor(1))
    assert next(running)["new"] == 1  # the collection holds the lock until it ends
    with pytest.raises(InputError, match=f"another process \\(pid {os.getpid()}\\) is writing this store"):
        list(collect(DatasetStore(recorded_dataset.path), recorded_worlds, recorded_config, LocalExecutor(1)))
    with pytest.raises(InputError, match="is writing this store"):
        DatasetStore(recorded_dataset.path).update_attrs(note="x")
    running.close()  # lock released
    DatasetStore(recorded_dataset.path).update_attrs(note="x")
    assert DatasetStore(recorded_dataset.path).attrs["note"] == "x"


def test_the_lock_of_another_live_process_then_its_stale_lock(recorded_dataset):
    path = recorded_dataset.path
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(path / LOCK_FILE)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(InputError, match=f"pid {holder.pid}"):
            recorded_dataset.update_attrs(note="x")
    finally:
        holder.kill()  # dies holding the lock: its pid stays in the lock file
        holder.wait()
    assert (path / LOCK_FILE).read_text().strip() == str(holder.pid)
    recorded_dataset.update_attrs(note="x")  # the stale lock is taken over
    assert (path / LOCK_FILE).read_text().strip() == str(os.getpid())


def test_a_reader_loop_against_a_live_collection(recorded_dataset, recorded_worlds, recorded_config, store_files,
                                                 tmp_path):
    """Readers open and read the store over and over while a collection writes it (a thread here,
    the writer's process in the slow test below): every read sees whole episodes only."""
    path = tmp_path / "live.zarr"
    store = DatasetStore(path, create=True)
    errors: list[BaseException] = []

    def write():
        try:
            list(collect(store, recorded_worlds[:1], recorded_config, LocalExecutor(1)))
        except BaseException as e:  # reported by the assertion below
            errors.append(e)

    writer = threading.Thread(target=write)
    writer.start()
    reads, deadline = 0, time.monotonic() + 120
    while writer.is_alive() and time.monotonic() < deadline:
        reader = DatasetStore(path)
        for episode in reader.episodes():
            assert len(episode.pose) == len(episode.control) + 1 and np.isfinite(episode.time_s).all()
            reads += 1
    writer.join()
    assert not errors and reads > 0 and len(DatasetStore(path).episode_ids()) == 2
    live, reference = store_files(path, "episodes", "worlds"), store_files(recorded_dataset.path)
    assert all(reference[name] == data for name, data in live.items())


def _collect_cli(worlds_dir, out):
    cmd = [sys.executable, "-c", "import sys; from vertiadaptor.cli import main; sys.exit(main())", "collect",
           "--worlds", str(worlds_dir), "--out", str(out),
           "--episodes-per-world", "2", "--seconds", "4", "--seed", "0", "--start-margin-m", "4", "--no-progress",
           "--json"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_readers_and_two_collections_in_other_processes(recorded_dataset, _recorded_dataset_dir, store_files, tmp_path):
    """Two `collect` processes on one store while this process reads it: each either writes or stops at
    once with the lock error; the store ends whole and as one uninterrupted collection."""
    path = tmp_path / "two.zarr"
    worlds_dir = _recorded_dataset_dir.parent / "worlds"
    procs = [_collect_cli(worlds_dir, path)]
    deadline = time.monotonic() + 120
    while not (path / LOCK_FILE).exists() and procs[0].poll() is None and time.monotonic() < deadline:
        pass  # until the first writer has created the store and taken the lock
    assert (path / LOCK_FILE).exists(), procs[0].communicate()
    procs.append(_collect_cli(worlds_dir, path))
    reads = 0
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        reads += len(DatasetStore(path).episodes())
    results = [(p.wait(), p.stderr.read()) for p in procs]
    assert results[0][0] == 0, results[0][1]
    assert results[1][0] == 0 or (results[1][0] == 2 and "is writing this store" in results[1][1]), results[1]
    assert reads > 0
    assert store_files(path, "episodes", "worlds") == store_files(recorded_dataset.path, "episodes", "worlds")
