"""Progress display: a tqdm bar on a terminal, plain periodic lines in a log (no carriage returns)."""
from __future__ import annotations

import sys
import time


class PlainProgress:
    """`desc: done/total unit (p %), elapsed s` on its own line at most every `every_s` seconds and at the end;
    the subset of tqdm's interface the project uses (update, set_postfix_str, close, context manager)."""

    def __init__(self, total: int, desc: str = "", unit: str = "it", stream=None, every_s: float = 10.0):
        self.total, self.desc, self.unit, self.n = int(total or 0), desc, unit, 0
        self.stream = stream if stream is not None else sys.stderr
        self.every_s, self.postfix = float(every_s), ""
        self._t0 = self._last = time.monotonic()
        self._closed = False

    def _line(self):
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        tail = f", {self.postfix}" if self.postfix else ""
        self.stream.write(f"{self.desc}: {self.n}/{self.total or '?'} {self.unit}{pct}, "
                          f"{time.monotonic() - self._t0:.0f} s{tail}\n")
        self.stream.flush()
        self._last = time.monotonic()

    def update(self, n: int = 1):
        self.n += n
        if time.monotonic() - self._last >= self.every_s:
            self._line()

    def set_postfix_str(self, s: str = "", refresh: bool = True):
        self.postfix = str(s)

    def close(self):
        if not self._closed:
            self._closed = True
            self._line()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class NoProgress(PlainProgress):
    """Counts and prints nothing (progress switched off)."""

    def _line(self):
        pass


def progress_bar(total: int, desc: str = "", unit: str = "it", *, stream=None, leave: bool = True,
                 every_s: float = 10.0, disable: bool = False):
    """tqdm when `stream` (default stderr) is a terminal, else `PlainProgress` (periodic plain lines);
    `NoProgress` when `disable`."""
    stream = stream if stream is not None else sys.stderr
    if disable:
        return NoProgress(total, desc, unit, stream=stream)
    if getattr(stream, "isatty", lambda: False)():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, leave=leave, file=stream)
    return PlainProgress(total, desc, unit, stream=stream, every_s=every_s)
