"""Child processes that a rigfit process starts and watches (`rigfit up`'s stack, the embedded render pool).

`ChildSpec` says how to start one: argv, environment, where its output goes (appended to a log file, echoed
to stderr line by line behind a prefix, or dropped), nice level, own session, and whether it dies with its
parent (Linux PR_SET_PDEATHSIG, SIGTERM; it fires when the *thread* that started the child exits, so start
children from a thread that lives as long as they should). `Child` is one running instance with its
restart policy (`Backoff`); `watch` is one supervision pass over a list of them; `stop` stops a group:
SIGTERM to all, wait up to a timeout, then SIGKILL (at once when `hurry` is set). Every restart and every
forced kill is one log line on the caller's logger: `NAME (pid N) exited with signal SIGKILL: restarting it
in 1 s (restart 1)`. No bpy, no torch: the gateway's side imports this too.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

_PR_SET_PDEATHSIG = 1
_echo_lock = threading.Lock()


def exit_text(rc: int) -> str:
    """A return code as words: `code 3`, `signal SIGKILL`."""
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"signal {signal.Signals(-rc).name}"
        return f"signal {-rc}"
    return f"code {rc}"


def _prctl():
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: children may outlive a killed parent
        return None


def die_with_parent(sig: int = signal.SIGTERM, *, prctl=None) -> bool:
    """Ask the kernel to send `sig` to this process when its parent exits (Linux); False where unsupported.
    Between fork and exec pass `prctl` looked up in the parent (no dlopen in the child)."""
    prctl = prctl or _prctl()
    return prctl is not None and prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0


def echo(line: str) -> None:
    """One whole line to stderr; lines of concurrent children never interleave. Never raises."""
    with _echo_lock:
        try:
            sys.stderr.write(line)
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


@dataclass(frozen=True)
class Backoff:
    """Restart delays: `first_s`, doubling up to `max_s`; back to `first_s` once a run lasted `stable_s`."""
    first_s: float = 1.0
    max_s: float = 30.0
    stable_s: float = 30.0


@dataclass(frozen=True)
class ChildSpec:
    """How to start a child. Output: `log_file` (appended) wins over `echo_prefix` (each line to stderr behind
    the prefix); with neither it is dropped. `restart` None: the child is not restarted (`watch` reports it)."""
    name: str
    argv: Sequence[str]
    env: Mapping[str, str] | None = None
    log_file: Path | None = None
    echo_prefix: str | None = None
    nice: int = 0
    new_session: bool = False
    die_with_parent: bool = True
    restart: Backoff | None = None


def _preexec(spec: ChildSpec):
    if not sys.platform.startswith("linux") or not (spec.die_with_parent or spec.nice):
        return None
    prctl = _prctl()

    def run() -> None:  # between fork and exec: no locks, no logging
        if spec.die_with_parent and prctl is not None:
            die_with_parent(signal.SIGTERM, prctl=prctl)
        if spec.nice:
            with contextlib.suppress(OSError):
                os.nice(spec.nice)
    return run


@dataclass
class Child:
    """One supervised child: `start()` runs its spec; `proc` is the current process (None while it waits for
    a restart); `restarts` counts restarts."""
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restart_at: float | None = None
    restarts: int = 0
    _delay: float = field(default=0.0, repr=False)
    _pump: threading.Thread | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def poll(self) -> int | None:
        """The current process's return code, None while it runs (or before the first start)."""
        return None if self.proc is None else self.proc.poll()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> "Child":
        s = self.spec
        out, pipe = subprocess.DEVNULL, False
        if s.log_file is not None:
            Path(s.log_file).parent.mkdir(parents=True, exist_ok=True)
            out = open(s.log_file, "ab")  # noqa: SIM115 - the child holds it; ours is closed below
        elif s.echo_prefix is not None:
            out, pipe = subprocess.PIPE, True
        try:
            self.proc = subprocess.Popen(list(s.argv), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                         env=None if s.env is None else dict(s.env), start_new_session=s.new_session,
                                         preexec_fn=_preexec(s))
        finally:
            if s.log_file is not None:
                out.close()
        self.started_at, self.restart_at = time.monotonic(), None
        if self._delay == 0.0 and s.restart is not None:
            self._delay = s.restart.first_s
        if pipe:
            self._pump = threading.Thread(target=self._echo, args=(self.proc,), name=f"out-{s.name}", daemon=True)
            self._pump.start()
        return self

    def _echo(self, proc: subprocess.Popen) -> None:
        with contextlib.suppress(OSError, ValueError):
            for raw in proc.stdout:
                echo(self.spec.echo_prefix + raw.decode(errors="replace").rstrip("\r\n") + "\n")
        with contextlib.suppress(OSError):
            proc.stdout.close()

    def drain(self, timeout_s: float = 2.0) -> None:
        """Wait (bounded) until the output of the current process has been echoed: its last words first."""
        if self._pump is not None:
            self._pump.join(timeout_s)

    def schedule_restart(self, log: logging.Logger) -> float:
        """The process exited: log one line, plan the restart after the backoff delay; returns the delay."""
        policy = self.spec.restart or Backoff()
        rc, pid, now = self.proc.returncode, self.proc.pid, time.monotonic()
        self.drain()
        if now - self.started_at >= policy.stable_s:
            self._delay = policy.first_s
        delay, self._delay = self._delay, min(2 * self._delay, policy.max_s) or policy.first_s
        self.restarts += 1
        log.warning("%s (pid %d) exited with %s: restarting it in %.0f s (restart %d)", self.name, pid,
                    exit_text(rc), delay, self.restarts)
        self.proc, self.restart_at = None, now + delay
        return delay


def watch(children: Sequence[Child], log: logging.Logger, *, restarting: bool = True) -> tuple[Child, int] | None:
    """One supervision pass: start children whose restart is due (only while `restarting`), schedule a restart
    for restartable children that exited; returns (child, return code) of the first exited child that has no
    restart policy (its output drained), else None."""
    for child in children:
        if child.proc is None:
            if restarting and child.restart_at is not None and time.monotonic() >= child.restart_at:
                child.start()
            continue
        rc = child.proc.poll()
        if rc is None:
            continue
        if child.spec.restart is None:
            child.drain()
            return child, rc
        child.schedule_restart(log)
    return None


def stop(children: Sequence[Child], timeout_s: float, log: logging.Logger, *,
         hurry: threading.Event | None = None) -> None:
    """Stop a group together: SIGTERM to every live one (SIGKILL when `hurry` is set), wait until each exits
    or `timeout_s` passed (cut short when `hurry` gets set), then SIGKILL what is left (one log line each,
    unless hurried). Reaps every process; an exit other than 0 / SIGTERM is logged at INFO."""
    hurried = (lambda: hurry is not None and hurry.is_set())
    group = [c for c in children if c.alive()]
    for c in group:
        with contextlib.suppress(ProcessLookupError):
            c.proc.send_signal(signal.SIGKILL if hurried() else signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for c in group:
        while c.proc.poll() is None and time.monotonic() < deadline and not hurried():
            time.sleep(0.05)
        if c.proc.poll() is None:
            if not hurried():
                log.warning("%s (pid %d) did not stop in %.0f s: killing it", c.name, c.proc.pid, timeout_s)
            with contextlib.suppress(ProcessLookupError):
                c.proc.kill()
            c.proc.wait()
        elif c.proc.returncode not in (0, -signal.SIGTERM):
            log.info("%s exited with %s", c.name, exit_text(c.proc.returncode))
    for c in children:
        c.drain()
