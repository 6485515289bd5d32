"""Progress of a long loop: a bar on a terminal, a sparse log line anywhere else (a CI log, a pipe, a
job's log file), so a log never fills with carriage-return updates.

A bar is sized to the work that will be done (an episode's metres to the goal, not its step timeout)
and is closed with the outcome, so a loop that ends early reads as finished, not stalled.
"""

import logging
import sys
import time
from collections.abc import Iterator, Sequence
from types import TracebackType
from typing import TypeVar

from tqdm import tqdm

log = logging.getLogger("pipeline.progress")

T = TypeVar("T")
LOG_EVERY_S = 30.0  # a log line at most this often when stderr is not a terminal


class Progress:
    """``with Progress(total, "train", "epoch") as p: p.update(); …; p.close("early stop at 41")``."""

    def __init__(self, total: float, desc: str, unit: str, every_s: float = LOG_EVERY_S, decimals: int = 0):
        self.total, self.desc, self.unit, self.every_s = float(total), desc, unit, every_s
        self.n, self._fmt = 0.0, f"{{:.{decimals}f}}"
        self._t0 = self._last = time.monotonic()
        self._outcome: str | None = None
        d = decimals
        fmt = (f"{{l_bar}}{{bar}}| {{n:.{d}f}}/{{total:.{d}f}} {{unit}} [{{elapsed}}{{postfix}}]" if d else None)
        self._bar = tqdm(total=round(total, decimals), desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                         bar_format=fmt) if sys.stderr.isatty() else None

    def update(self, n: float = 1.0) -> None:
        self.set(self.n + n)

    def set(self, value: float, **postfix: object) -> None:
        """The work done so far (clipped to the total), with optional figures shown beside it."""
        value = min(max(float(value), 0.0), self.total)
        if self._bar is not None:
            self._bar.update(value - self._bar.n)
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
        elif value < self.total and time.monotonic() - self._last >= self.every_s:
            self._last = time.monotonic()
            extra = "".join(f", {k}={v}" for k, v in postfix.items())
            log.info("%s: %s/%s %s (%.0f %%), %.0f s%s", self.desc, self._fmt.format(value),
                     self._fmt.format(self.total), self.unit, 100 * value / max(self.total, 1e-12),
                     time.monotonic() - self._t0, extra)
        self.n = value

    def close(self, outcome: str = "done") -> None:
        if self._outcome is not None:
            return
        self._outcome = outcome
        elapsed = time.monotonic() - self._t0
        if self._bar is not None:
            self._bar.set_postfix_str(outcome, refresh=False)
            self._bar.close()
        else:
            log.info("%s: %s (%s/%s %s, %.0f s)", self.desc, outcome, self._fmt.format(self.n),
                     self._fmt.format(self.total), self.unit, elapsed)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close("done" if kind is None else f"stopped ({kind.__name__})")


def progress_iter(items: Sequence[T], desc: str, unit: str) -> Iterator[T]:
    """Each item of ``items`` in turn, with a ``Progress`` over their count."""
    with Progress(len(items), desc, unit) as p:
        for item in items:
            yield item
            p.update()
