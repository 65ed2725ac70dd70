"""The processes of a `rigfit up` tree during a soak (bench/soak.py): RSS and open file descriptors per process.

`ProcessWatch(pid)` samples `up` and every descendant every `every_s` seconds (psutil) in a thread and keeps,
per pid, its role, the first and the last sample and the peak RSS. `mark(name)` takes a sample of every
process now and stores it under `name` ("boot", "start", "end"); `table(a, b)` compares two marks.
Transient children (a `rigfit register` or export subprocess) appear in the samples but not in a mark unless
they happen to run at that moment; `table` lists the long-lived roles only.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import psutil

LONG_LIVED = ("up", "api", "broker", "renderer", "trainer")


def role(p: psutil.Process) -> str:
    """The verb after `rigfit` in the command line ("api", "trainer", ...), else `-m MODULE`, else the name."""
    try:
        cmd = p.cmdline()
    except psutil.Error:
        return "?"
    for i, arg in enumerate(cmd[:3]):
        if arg.endswith("/rigfit") or arg == "rigfit":
            return cmd[i + 1] if i + 1 < len(cmd) else "rigfit"
    if "-m" in cmd[:-1]:
        return cmd[cmd.index("-m") + 1]
    return p.name()


@dataclass
class Sample:
    rss: int
    fds: int
    t: float


@dataclass
class Proc:
    pid: int
    role: str
    first: Sample
    last: Sample
    peak_rss: int
    series: list = field(default_factory=list)  # [seconds since the watch began, RSS MiB, fds]


@dataclass
class ProcessWatch:
    root_pid: int
    every_s: float = 2.0
    procs: dict[int, Proc] = field(default_factory=dict)
    marks: dict[str, dict[int, Sample]] = field(default_factory=dict)

    def __post_init__(self):
        self._root = psutil.Process(self.root_pid)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="soak-procs", daemon=True)
        self._t0 = time.monotonic()

    def tree(self) -> list[psutil.Process]:
        try:
            return [self._root, *self._root.children(recursive=True)]
        except psutil.Error:
            return []

    def sample(self) -> dict[int, Sample]:
        now, got = time.monotonic() - self._t0, {}
        for p in self.tree():
            try:
                with p.oneshot():
                    s = Sample(p.memory_info().rss, p.num_fds(), now)
                    r = self.procs[p.pid].role if p.pid in self.procs else role(p)
            except psutil.Error:
                continue
            got[p.pid] = s
            with self._lock:
                known = self.procs.setdefault(p.pid, Proc(p.pid, r, s, s, s.rss))
                known.last, known.peak_rss = s, max(known.peak_rss, s.rss)
                known.series.append((round(now, 1), round(s.rss / 2**20, 1), s.fds))
        return got

    def mark(self, name: str) -> dict[int, Sample]:
        self.marks[name] = self.sample()
        return self.marks[name]

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.sample()

    def start(self) -> "ProcessWatch":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def children(self) -> list[psutil.Process]:
        try:
            return self._root.children(recursive=True)
        except psutil.Error:
            return []

    def table(self, a: str = "start", b: str = "end") -> list[dict]:
        """One row per long-lived process seen in mark `a` or `b`: pid, role, RSS (MiB) and fds at both,
        growth in %, RSS at the "mid" mark, peak RSS over the whole run, the samples; a process missing from
        one mark has None there."""
        rows = []
        first, second = self.marks.get(a, {}), self.marks.get(b, {})
        boot, mid = self.marks.get("boot", {}), self.marks.get("mid", {})
        for pid in sorted(set(first) | set(second)):
            proc = self.procs[pid]
            if proc.role not in LONG_LIVED:
                continue
            s0, s1 = first.get(pid), second.get(pid)
            mib = (lambda s: None if s is None else round(s.rss / 2**20, 1))
            growth = None if s0 is None or s1 is None else round(100.0 * (s1.rss - s0.rss) / s0.rss, 1)
            rows.append({"pid": pid, "role": proc.role, "rss_boot_mib": mib(boot.get(pid)),
                         "rss_start_mib": mib(s0), "rss_mid_mib": mib(mid.get(pid)), "rss_end_mib": mib(s1),
                         "growth_pct": growth,
                         "peak_mib": round(proc.peak_rss / 2**20, 1),
                         "fds_start": None if s0 is None else s0.fds, "fds_end": None if s1 is None else s1.fds,
                         "series": proc.series})
        return rows
