"""Progress of long work: a tqdm bar on a terminal; elsewhere (log files, CI, nohup) plain lines at a fixed
interval, since a carriage-return bar written to a file is one ever-growing line."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Optional

LINE_INTERVAL_S = 30.0  # seconds between plain progress lines


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class LineProgress:
    """tqdm's interface (update, set_postfix, iteration, close) as one line per `interval` seconds, and one
    at the end: 'desc: n/total unit (p%), r unit/s, elapsed, ETA, postfix'."""

    def __init__(self, iterable: Optional[Iterable] = None, total: Optional[int] = None, desc: str = "",
                 unit: str = "it", initial: int = 0, disable: bool = False, interval: float = LINE_INTERVAL_S,
                 file=None, **_tqdm_only):
        self.iterable, self.desc, self.unit, self.disable, self.interval = iterable, desc, unit, disable, interval
        self.total = total if total is not None or iterable is None else _len(iterable)
        self.n = self.start_n = initial
        self.postfix, self.file = "", file or sys.stderr
        self.started = self.last_line = time.monotonic()
        self.closed = False

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last_line >= self.interval:
            self._line(now)

    def set_postfix(self, refresh: bool = True, **values) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.n > self.start_n:
                self._line(time.monotonic())

    def _line(self, now: float) -> None:
        self.last_line = now
        if self.disable:
            return
        elapsed = now - self.started
        rate = (self.n - self.start_n) / elapsed if elapsed > 0 else 0.0
        parts = [f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f}%)"
        parts.append(f"{rate:.3g} {self.unit}/s, {_clock(elapsed)} elapsed")
        if self.total and rate > 0:
            parts.append(f"ETA {_clock((self.total - self.n) / rate)}")
        if self.postfix:
            parts.append(self.postfix)
        print(f"{self.desc + ': ' if self.desc else ''}{', '.join(parts)}", file=self.file, flush=True)


def _len(iterable) -> Optional[int]:
    try:
        return len(iterable)
    except TypeError:
        return None


def progress(iterable: Optional[Iterable] = None, **kwargs):
    """A tqdm bar when stderr is a terminal, else a LineProgress; the same keyword arguments as tqdm."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(iterable, **kwargs)
    return LineProgress(iterable, **kwargs)
