"""Layer 0: a dependency-free progress bar for long runs (stderr; one line, rate and ETA).

    with Progress(total=100, desc="train") as bar:
        for _ in range(100):
            ...
            bar.update()

On a terminal the line is redrawn in place; otherwise (CI logs, files) a line is printed at most every
``min_interval_s`` seconds and at the end. ``ARJ_PROGRESS=0`` silences it.
"""
from __future__ import annotations

import os
import sys
import time

__all__ = ["Progress", "status"]


class Progress:
    def __init__(self, total: int | None, desc: str = "", *, enabled: bool = True, min_interval_s: float | None = None,
                 stream=None):
        self.total = total
        self.desc = desc
        self.n = 0
        self.stream = stream or sys.stderr
        self.enabled = enabled and os.environ.get("ARJ_PROGRESS", "1") != "0"
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.min_interval_s = min_interval_s if min_interval_s is not None else (0.1 if self.tty else 10.0)
        self.t0 = time.perf_counter()
        self._last = -1e9
        self.postfix = ""
        self._drawn = None
        self._closed = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        """Advance by ``n`` steps; ``postfix`` (e.g. ``"loss=0.12"``) is shown after the bar."""
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        now = time.perf_counter()
        if now - self._last >= self.min_interval_s or (self.total is not None and self.n >= self.total):
            self._last = now
            self._draw(now)

    def _line(self, now: float) -> str:
        el = now - self.t0
        rate = self.n / el if el > 0 else 0.0
        if self.total is not None:
            frac = min(self.n / self.total, 1.0) if self.total > 0 else 1.0
            bar = "#" * int(frac * 24) + "-" * (24 - int(frac * 24))
            left = self.total - self.n
            eta = f"{left / rate:5.1f}s" if rate > 0 else ("  0.0s" if left <= 0 else "    ?")
            s = f"{self.desc} [{bar}] {self.n}/{self.total} {el:6.1f}s eta {eta}"
        else:
            s = f"{self.desc} {self.n} {el:6.1f}s ({rate:.2f}/s)"
        return s + (f" {self.postfix}" if self.postfix else "")

    def _draw(self, now: float) -> None:
        if not self.enabled:
            return
        line = self._line(now)
        self._drawn = (self.n, self.postfix)
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state (unless just drawn) and end the line."""
        if not self.enabled or self._closed:
            return
        self._closed = True
        if getattr(self, "_drawn", None) != (self.n, self.postfix):
            self._draw(time.perf_counter())
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def status(desc: str, msg: str, enabled: bool = True, stream=None) -> None:
    """One status message ``"desc: msg"`` on stderr: redrawn in place on a terminal, one line each otherwise (so
    logs hold no carriage returns); silenced by ``enabled=False`` or ``ARJ_PROGRESS=0``."""
    if not enabled or os.environ.get("ARJ_PROGRESS", "1") == "0":
        return
    stream = stream or sys.stderr
    if hasattr(stream, "isatty") and stream.isatty():
        stream.write(f"\r{desc}: {msg}\x1b[K")
    else:
        stream.write(f"{desc}: {msg}\n")
    stream.flush()
