"""Spawned workers, and with them the multiprocessing resource tracker, end with the process that started
them, also when it is killed with SIGKILL."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vertiadaptor.parallel import LocalExecutor

MARK = "VERTIADAPTOR_WORKER_MARK"

PARENT = r"""
import os, sys, time
from multiprocessing import resource_tracker


def hold(seconds):
    os.write(1, f"worker {os.getpid()}\n".encode())  # one write: the two workers' lines never mix
    time.sleep(seconds)


if __name__ == "__main__":
    resource_tracker.ensure_running()  # the one the pool's queues register with
    print("tracker", resource_tracker._resource_tracker._pid, flush=True)
    if sys.argv[1] == "executor":
        from vertiadaptor.parallel import LocalExecutor
        list(LocalExecutor(2).imap_unordered(hold, [600, 600]))
    else:  # the portable fallback alone, without the Linux parent-death signal
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        from vertiadaptor.parallel import watch_parent
        with ProcessPoolExecutor(2, mp.get_context("spawn"), initializer=watch_parent,
                                 initargs=(os.getpid(),)) as pool:
            list(pool.map(hold, [600, 600]))
"""
"""a parent that runs two workers on a ten-minute task each and prints their pids and the tracker's"""


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process; a zombie is not (the init of a container may never reap orphans)."""
    if Path("/proc/self/stat").exists():
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except (FileNotFoundError, ProcessLookupError):
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _started(parent: subprocess.Popen, deadline: float, stderr: Path) -> tuple[int, list[int]]:
    """(tracker pid, the two worker pids) once the parent printed them, the workers inside their task."""
    text, fd = "", parent.stdout.fileno()
    while True:
        lines = [line.split() for line in text[:text.rfind("\n") + 1].splitlines() if line.strip()]
        workers = [int(pid) for what, pid in lines if what == "worker"]
        trackers = [int(pid) for what, pid in lines if what == "tracker"]
        if len(workers) == 2 and trackers:
            return trackers[0], workers
        left = deadline - time.monotonic()
        assert left > 0 and parent.poll() is None, (text, parent.poll(), stderr.read_text())
        if select.select([fd], [], [], left)[0]:
            text += os.read(fd, 4096).decode()


@pytest.mark.skipif(os.name != "posix", reason="SIGKILL, and select on a pipe")
@pytest.mark.parametrize("how", ["executor", "watcher"])
def test_workers_and_the_resource_tracker_die_with_a_killed_parent(tmp_path, how):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    stderr = tmp_path / "stderr.txt"
    with stderr.open("w") as err:
        parent = subprocess.Popen([sys.executable, str(script), how], stdout=subprocess.PIPE, stderr=err)
    pids: list[int] = []
    try:
        tracker, workers = _started(parent, time.monotonic() + 60, stderr)
        pids = [*workers, tracker]
        assert all(_running(pid) for pid in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_running(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [pid for pid in pids if _running(pid)] == [], (f"left running; the tracker is {tracker}",
                                                               stderr.read_text())
    finally:
        for pid in pids:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
        parent.wait()
        parent.stdout.close()


def _mark(value: str) -> None:
    os.environ[MARK] = value


def _marked(_: int) -> tuple[str | None, int]:
    return os.environ.get(MARK), os.getpid()


def test_the_callers_initializer_still_runs_in_every_worker():
    results = list(LocalExecutor(2, initializer=_mark, initargs=("set",)).imap_unordered(_marked, range(4)))
    assert [mark for mark, _ in results] == ["set"] * 4 and os.getpid() not in {pid for _, pid in results}
