"""Where a fit's time goes: named counters of wall time, process CPU time and calls, read by benchmarks.

    t = timing.enable()            # a fresh Timings becomes the process's active one
    with timing.timed("flow"):     # adds wall / CPU seconds and one call to t under "flow" (thread-safe)
        ...
    render = timing.timed_fn("render", render)
    t.snapshot()                   # {"flow": {"wall": s, "cpu": s, "calls": n}, ...}
    timing.disable()

Off by default: `timed` then returns one shared no-op context (no clock is read), so library code can leave
its spans in place. Spans do not nest by design: a name measures one kind of work, and a caller that needs a
total measures it itself; "other" is the caller's total less the named spans.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

_NULL = contextlib.nullcontext()


@dataclass
class Timings:
    """name -> [wall s, process CPU s (all threads: torch and OpenCV use several), calls]; `add` is the one
    writer (under a lock)."""

    counters: dict[str, list[float]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, name: str, wall: float, cpu: float, calls: int = 1) -> None:
        with self.lock:
            c = self.counters.setdefault(name, [0.0, 0.0, 0])
            c[0] += wall
            c[1] += cpu
            c[2] += calls

    def snapshot(self) -> dict[str, dict[str, float]]:
        with self.lock:
            return {k: {"wall": v[0], "cpu": v[1], "calls": v[2]} for k, v in self.counters.items()}

    def wall(self, name: str) -> float:
        with self.lock:
            return self.counters.get(name, [0.0])[0]


class _Span:
    __slots__ = ("t", "name", "w0", "c0")

    def __init__(self, t: Timings, name: str):
        self.t, self.name = t, name

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.t.add(self.name, time.perf_counter() - self.w0, time.process_time() - self.c0)
        return False


_ACTIVE: Timings | None = None


def enable() -> Timings:
    """A fresh Timings, active from now on (replacing any other)."""
    global _ACTIVE
    _ACTIVE = Timings()
    return _ACTIVE


def disable() -> None:
    global _ACTIVE
    _ACTIVE = None


def active() -> Timings | None:
    return _ACTIVE


def timed(name: str):
    """A context manager adding its body's time to the active Timings under `name` (a no-op when off)."""
    t = _ACTIVE
    return _NULL if t is None else _Span(t, name)


def count(name: str, calls: int) -> None:
    """Add `calls` to the counter `name` (no time): e.g. iterations of a loop."""
    t = _ACTIVE
    if t is not None:
        t.add(name, 0.0, 0.0, calls)


def timed_fn(name: str, fn: Callable) -> Callable:
    """`fn` whose every call is timed under `name` (when timing is on at the call)."""
    def wrapper(*args, **kwargs):
        with timed(name):
            return fn(*args, **kwargs)

    wrapper.__wrapped__ = fn
    return wrapper
