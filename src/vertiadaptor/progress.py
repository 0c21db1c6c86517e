"""The one progress reporter of every long command: a tqdm bar on stderr, or nothing (``--no-progress``).

Progress never goes to stdout, so ``--json`` (one JSON line on stdout) leaves it on.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing as mp
import sys
import threading
from typing import Callable, Iterator

from tqdm import tqdm


class Progress:
    """A bar of ``desc`` counting ``unit``s; ``enabled=False`` reports nothing (and still counts).

    ``start(total, initial)`` opens the bar (work already done counts as
    ``initial``), ``advance(n, **postfix)`` counts finished work, ``note(line)``
    prints a line above the bar, ``close()`` ends it (also as a context manager).
    ``total`` and ``done`` are the counts the bar shows; ``ticks`` hands worker
    processes a way to advance it.
    """

    def __init__(self, desc: str, unit: str = "it", enabled: bool = True):
        self.desc, self.unit, self.enabled = desc, unit, enabled
        self._bar: tqdm | None = None
        self.total: int | None = None
        self.done = 0

    def start(self, total: int | None, initial: int = 0) -> "Progress":
        self.close()
        self.total, self.done = total, initial
        self._bar = tqdm(total=total, initial=initial, desc=self.desc, unit=self.unit, disable=not self.enabled,
                         file=sys.stderr, dynamic_ncols=True)
        return self

    def advance(self, n: int = 1, **postfix: object) -> None:
        if self._bar is None:
            self.start(None)
        if postfix:
            self._bar.set_postfix({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in postfix.items()},
                                  refresh=False)
        self.done += n
        self._bar.update(n)

    @contextlib.contextmanager
    def ticks(self, processes: bool) -> Iterator[Callable[[], None]]:
        """A callable that advances the bar by one, for work done in this process or (``processes``) in worker
        processes it is pickled to: there a manager queue's ``put``, drained into the bar by a thread of this
        process until the block ends."""
        if not processes:
            yield functools.partial(self.advance, 1)
            return
        with mp.get_context("spawn").Manager() as manager:
            queue = manager.Queue()

            def drain() -> None:
                while queue.get():
                    self.advance(1)

            thread = threading.Thread(target=drain, daemon=True)
            thread.start()
            try:
                yield functools.partial(queue.put, True)
            finally:
                queue.put(False)
                thread.join()

    def note(self, line: str) -> None:
        if self.enabled:
            tqdm.write(f"{self.desc}: {line}", file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
