"""The one progress reporter of every long command: a tqdm bar on stderr, or nothing (``--no-progress``).

Progress never goes to stdout, so ``--json`` (one JSON line on stdout) leaves it on.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class Progress:
    """A bar of ``desc`` counting ``unit``s; ``enabled=False`` reports nothing.

    ``start(total, initial)`` opens the bar (work already done counts as
    ``initial``), ``advance(n, **postfix)`` counts finished work, ``note(line)``
    prints a line above the bar, ``close()`` ends it (also as a context manager).
    """

    def __init__(self, desc: str, unit: str = "it", enabled: bool = True):
        self.desc, self.unit, self.enabled = desc, unit, enabled
        self._bar: tqdm | None = None

    def start(self, total: int | None, initial: int = 0) -> "Progress":
        self.close()
        self._bar = tqdm(total=total, initial=initial, desc=self.desc, unit=self.unit, disable=not self.enabled,
                         file=sys.stderr, dynamic_ncols=True)
        return self

    def advance(self, n: int = 1, **postfix: object) -> None:
        if self._bar is None:
            self.start(None)
        if postfix:
            self._bar.set_postfix({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in postfix.items()},
                                  refresh=False)
        self._bar.update(n)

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
