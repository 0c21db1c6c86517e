"""Runs a list of stages resumably, each in a new process.

Every stage runs in a new spawned process, which imports the code as it is
when the stage starts (an edit during a long preset reaches the stages after
it, never half a stage) and gives its memory back at its end; consecutive
concurrent stages (the SWAEs, the runs, the embedding checks) run
``workers`` at once, one torch thread each. A finished stage writes
``RECORDS/NAME.json`` (its results, wall and CPU seconds); a rerun skips
finished stages and resumes the unfinished one (collect, encode and train
resume internally), so a preset finishes across interruptions. Aggregate
stages are redone whenever an earlier stage ran; a finished stage whose
settings changed is not redone (delete its file).
"""

from __future__ import annotations

import dataclasses
import json
import resource
import time
from pathlib import Path
from typing import Callable, Iterator

from ..commandline import to_jsonable
from ..errors import VertiAdaptorError
from ..files import write_json
from ..parallel import LocalExecutor, WorkerDied, single_torch_thread


@dataclasses.dataclass(frozen=True)
class Stage:
    """A stage: its name (its record is ``RECORDS/NAME.json``) and its work (picklable: it runs in a new
    process). ``concurrent``: runs beside its concurrent neighbours, ``workers`` at once (the demo's training
    and what only the report reads); ``aggregate``: reads every earlier stage's output, so it is redone whenever
    an earlier stage ran (a run added to a preset is trained, then evaluated)."""

    name: str
    work: Callable[[], dict]
    concurrent: bool = False
    aggregate: bool = False


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the collection workers)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def timed(stage: Stage) -> tuple[str, dict]:
    """(name, record) of a stage run here: its results, wall and CPU seconds."""
    start, cpu = time.monotonic(), _cpu_s()
    results = to_jsonable(stage.work())
    return stage.name, {"stage": stage.name, "results": results, "wall_s": round(time.monotonic() - start, 1),
                        "cpu_s": round(_cpu_s() - cpu, 1)}


def run_batch(batch: list[Stage], workers: int) -> Iterator[tuple[str, dict]]:
    """(name, record) of each stage of ``batch`` as it finishes, each in a new process, ``workers`` at once (a
    failure stops the batch after the stages already started); a process that dies is one error naming its
    stage."""
    executor = LocalExecutor(workers, single_torch_thread if workers > 1 else None, process_per_task=True)
    try:
        yield from executor.imap_unordered(timed, batch)
    except WorkerDied as e:
        raise VertiAdaptorError(f"the process running stage {e.task.name} died (killed, out of memory, or its code "
                                "failed to import: see above); run again to resume") from None


def run_stages(stages: list[Stage], records: Path, workers: int, progress: Callable[[str], None]) -> dict[str, dict]:
    """Run the unfinished stages (records in ``records/NAME.json``); every stage's record by name."""
    done: dict[str, dict] = {}
    ran = False
    for i, stage in enumerate(stages, 1):
        if stage.name in done:  # run in a batch with an earlier stage
            continue
        path = records / f"{stage.name}.json"
        if path.exists() and not (ran and stage.aggregate):
            done[stage.name] = json.loads(path.read_text())
            progress(f"[{i}/{len(stages)}] {stage.name}: done before")
            continue
        batch, at_once = [stage], 1
        if stage.concurrent and workers > 1:
            batch, at_once = [], workers
            for later in stages[i - 1:]:
                if not later.concurrent:
                    break
                if not (records / f"{later.name}.json").exists():
                    batch.append(later)
        progress(f"[{i}/{len(stages)}] {', '.join(s.name for s in batch)}"
                 f"{f' ({at_once} at once)' if at_once > 1 else ''} ...")
        for name, record in run_batch(batch, at_once):
            write_json(records / f"{name}.json", record)
            done[name] = record
            progress(f"{name}: {record['wall_s']} s")
        ran = True
    return done
