"""Progress for long runs: a tqdm bar on a terminal, plain lines in a log.

When the stream is not a terminal (a cluster job's log file, a pipe, CI), a bar's carriage
returns and cursor-up escapes turn a thousand-scene log into one unreadable line per stage. There
:func:`progress` writes plain lines instead: ``<desc>: <done>/<total> (<pct>%) <rate>/s ETA
<h:mm:ss> [<last item>]``, at most one every ``INSTRACK_PROGRESS_INTERVAL`` seconds (default
30) and one when the bar closes, with no control characters.
"""

from __future__ import annotations

import os
import sys
import time


def _interval() -> float:
    try:
        return max(0.0, float(os.environ.get("INSTRACK_PROGRESS_INTERVAL", "30")))
    except ValueError:
        return 30.0


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class PlainProgress:
    """tqdm's ``update`` / ``set_postfix_str`` / ``close`` / iteration, as plain log lines."""

    def __init__(self, iterable=None, total=None, desc: str = "", unit: str = "it",
                 stream=None, interval: float | None = None, clock=time.monotonic):
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)
            except TypeError:  # e.g. a DataLoader over an IterableDataset
                total = None
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.interval = _interval() if interval is None else interval
        self.clock = clock
        self.n, self.postfix, self.closed = 0, "", False
        self.start = self.last = clock()

    def line(self) -> str:
        elapsed = max(self.clock() - self.start, 1e-9)
        rate = self.n / elapsed
        head = f"{self.desc}: {self.n}" + (f"/{self.total}" if self.total else "")
        if self.total:
            head += f" ({100.0 * self.n / self.total:.0f}%)"
        head += f" {rate:.2f} {self.unit}/s, elapsed {_hms(elapsed)}"
        if self.total and rate > 0 and self.n < self.total:
            head += f", ETA {_hms((self.total - self.n) / rate)}"
        if self.postfix:
            head += f" [{self.postfix}]"
        return "".join(ch for ch in head if ch.isprintable())

    def _emit(self) -> None:
        self.stream.write(self.line() + "\n")
        self.stream.flush()
        self.last = self.clock()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.clock() - self.last >= self.interval:
            self._emit()

    def set_postfix_str(self, s: str, refresh: bool = True) -> None:
        self.postfix = str(s)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._emit()

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Silent:
    def __init__(self, iterable=None):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def update(self, n=1):
        pass

    def set_postfix_str(self, s, refresh=True):
        pass

    def close(self):
        pass


def progress(iterable=None, total=None, desc: str = "", unit: str = "it",
             disable: bool = False, stream=None):
    """A progress reporter: tqdm on a terminal, :class:`PlainProgress` otherwise; with
    ``disable`` nothing is shown (an iterable is still iterated)."""
    stream = stream if stream is not None else sys.stderr
    if disable:
        return _Silent(iterable)
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, leave=False)
    return PlainProgress(iterable, total, desc, unit, stream)
