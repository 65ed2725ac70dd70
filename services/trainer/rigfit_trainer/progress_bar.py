"""The terminal progress of `rigfit fit`: a live tqdm bar on a terminal, one line per frame elsewhere.

    bar = ProgressBar(total_frames, renders_per_frame, stream=sys.stderr)
    fit_frames(..., on_frame=bar.frame, on_progress=bar.progress)
    bar.close()

On a TTY a tqdm bar is redrawn in place (at most every `interval` seconds) with the frames done (the current
frame counting by its renders against the budget), the renders and best loss of the current frame, and
tqdm's elapsed time and ETA; each finished frame also leaves a permanent line above it (tqdm.write). Off a
TTY (logs, CI, pipes) no bar is drawn: only the permanent per-frame lines are written, so logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

from .methods.base import Progress
from .pipeline import FrameReport

FORMAT = "{bar:24}| {desc} [{elapsed}<{remaining}]"  # the bar line (tqdm bar_format)
FORMAT_OPEN = "{desc} [{elapsed}]"  # the same without a total: no bar, no ETA


class ProgressBar:
    """Progress of a sequence fit. total: frames (None if unknown); renders: per-frame render budget (or None)."""

    def __init__(self, total: int | None, renders: int | None, stream: TextIO | None = None,
                 tty: bool | None = None, interval: float = 0.1):
        self.total, self.renders = total, renders
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.interval = interval
        self.done = 0
        self._last_draw = 0.0
        self._bar = None
        if self.tty:
            self._bar = tqdm(total=total, file=self.stream, bar_format=FORMAT if total else FORMAT_OPEN, leave=False, mininterval=interval,
                             dynamic_ncols=True)
            self._bar.set_description_str(self._status(None))

    def _status(self, p: Progress | None) -> str:
        of = f"/{self.total}" if self.total else ""
        text = f"{self.done}{of} frames"
        if p is not None:
            text += f"  frame {self.done + 1}: {p.renders}" + (f"/{self.renders}" if self.renders else "")
            text += f" renders, loss {p.loss:.5f}"
        return text

    def progress(self, p: Progress) -> None:
        """Called by a method now and then (iteration, renders, best loss): redraws the bar on a TTY."""
        if self._bar is None:
            return
        now = time.monotonic()
        if now - self._last_draw < self.interval:
            return
        self._last_draw = now
        part = min(1.0, p.renders / self.renders) if self.renders else 0.0
        self._bar.set_description_str(self._status(p), refresh=False)
        self._advance(self.done + part)

    def _advance(self, n: float) -> None:
        """The bar to `n` frames (through tqdm.update, so its rate and ETA follow) and drawn."""
        if n > self._bar.n:
            self._bar.update(n - self._bar.n)
        self._bar.refresh()

    def frame(self, r: FrameReport) -> None:
        """Called once per fitted frame: a permanent line, then the bar again."""
        self.done += 1
        of = f"/{self.total}" if self.total else ""
        gain = 1 - r.loss / r.neutral_loss if r.neutral_loss > 0 else 0.0
        line = (f"frame {r.n + 1}{of}  {r.source}  loss {r.loss:.5f} (neutral {r.neutral_loss:.5f}, "
                f"{100 * gain:.0f}% lower)  {r.renders} renders  {r.seconds:.1f} s")
        if self._bar is None:
            self.stream.write(line + "\n")
            self.stream.flush()
            return
        self._bar.write(line, file=self.stream)
        self._bar.set_description_str(self._status(None), refresh=False)
        self._advance(self.done)

    def close(self) -> None:
        """Takes the bar off the terminal (the per-frame lines stay)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        self.stream.flush()
