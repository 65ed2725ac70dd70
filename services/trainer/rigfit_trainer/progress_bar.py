"""The terminal progress of `rigfit fit`: a live bar on a terminal, one line per frame elsewhere.

    bar = ProgressBar(total_frames, renders_per_frame, stream=sys.stderr)
    fit_frames(..., on_frame=bar.frame, on_progress=bar.progress)
    bar.close()

On a TTY the bar line is redrawn in place (at most every `interval` seconds) with the frame count, the
renders of the current frame against its budget, the best loss so far and an ETA from the mean seconds per
finished frame; each finished frame also leaves a permanent line above it. Off a TTY (logs, CI, pipes) only
the permanent per-frame lines are written, so logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from .pipeline import FrameReport
from .methods.base import Progress

WIDTH = 24  # characters of the bar itself


def _bar(fraction: float) -> str:
    filled = int(round(max(0.0, min(1.0, fraction)) * WIDTH))
    return "#" * filled + "-" * (WIDTH - filled)


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressBar:
    """Progress of a sequence fit. total: frames (None if unknown); renders: per-frame render budget (or None)."""

    def __init__(self, total: int | None, renders: int | None, stream: TextIO | None = None,
                 tty: bool | None = None, interval: float = 0.1):
        self.total, self.renders = total, renders
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.interval = interval
        self.done, self.seconds = 0, 0.0
        self._last_draw = 0.0
        self._drawn = False

    def line(self, p: Progress | None = None) -> str:
        """The bar line (without control characters): frames done, the current frame's renders, ETA."""
        frac = self.done / self.total if self.total else 0.0
        if p is not None and self.renders and self.total:
            frac += min(1.0, p.renders / self.renders) / self.total
        of = f"/{self.total}" if self.total else ""
        text = f"[{_bar(frac)}] {self.done}{of} frames"
        if p is not None:
            text += f"  frame {self.done + 1}: {p.renders}" + (f"/{self.renders}" if self.renders else "")
            text += f" renders, loss {p.loss:.5f}"
        if self.done and self.total:
            text += f"  ETA {_duration(self.seconds / self.done * (self.total - self.done))}"
        return text

    def _draw(self, text: str) -> None:
        self.stream.write("\r\x1b[2K" + text)
        self.stream.flush()
        self._drawn = True

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\x1b[2K")
            self._drawn = False

    def progress(self, p: Progress) -> None:
        """Called by a method now and then (iteration, renders, best loss)."""
        if not self.tty:
            return
        now = time.monotonic()
        if now - self._last_draw >= self.interval:
            self._last_draw = now
            self._draw(self.line(p))

    def frame(self, r: FrameReport) -> None:
        """Called once per fitted frame: a permanent line, then the bar again."""
        self.done += 1
        self.seconds += r.seconds
        of = f"/{self.total}" if self.total else ""
        gain = 1 - r.loss / r.neutral_loss if r.neutral_loss > 0 else 0.0
        if self.tty:
            self._clear()
        self.stream.write(f"frame {r.n + 1}{of}  {r.source}  loss {r.loss:.5f} (neutral {r.neutral_loss:.5f}, "
                          f"{100 * gain:.0f}% lower)  {r.renders} renders  {r.seconds:.1f} s\n")
        if self.tty:
            self._draw(self.line())
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self._clear()
            self.stream.flush()
