"""`rigfit up [--host 127.0.0.1] [--port 8000] [--workers 2] [--trainers N] [--data ./rigfit-data]`: the stack.

Child processes, all of them the real services (the same commands docker-compose runs), on loopback with the
SQLite store in DATA:

    broker       rigfit broker --bind tcp://127.0.0.1:<free port>
    renderer-i   rigfit renderer --connect <broker>               (N of them)
    trainer      rigfit trainer --broker <broker> --data DATA      (--trainers of them, default --workers:
                 a trainer fits one frame at a time and keeps about one worker busy; named trainer-i if > 1)
    api          rigfit api --host H --port P --broker <broker> --data DATA

On a data directory whose store has no key yet, a key named "default" is created and printed (stdout, once).
When GET /health answers, the URL is printed (stdout). Children's output goes to stderr, each line prefixed
with the child's name. Supervision: a renderer or the trainer that exits is restarted with a backoff (1 s,
doubling to 30 s; back to 1 s after it ran 30 s); the broker or the api exiting stops everything with a
one-line error (exit 1). Ctrl-C / SIGTERM stops the api, then the trainer (it requeues its frame in flight),
then the renderers, then the broker, each SIGTERM with a timeout, then SIGKILL; exit 0. A second Ctrl-C
kills what is left at once. Children are in their own session (the terminal's Ctrl-C reaches only `up`, which
stops them in order) and get SIGTERM if `up` itself dies (Linux PR_SET_PDEATHSIG). Renderers and trainers
run at nice +5 (BATCH_NICE), so on a busy machine the gateway and the broker still answer at once.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.up")

BROKER_START_S = 30.0
HEALTH_START_S = 240.0
BACKOFF_MAX_S = 30.0
STABLE_S = 30.0
STOP_TIMEOUT_S = {"api": 15.0, "trainer": 30.0, "renderer": 10.0, "broker": 5.0}
CHILD_ENV_DROP = ("RIGFIT_DATABASE", "RIGFIT_CURVE_DIR", "RIGFIT_BROKER", "RIGFIT_CONNECT", "RIGFIT_BIND",
                  "RIGFIT_DATA", "RIGFIT_HOST", "RIGFIT_PORT")
_out_lock = threading.Lock()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rc(rc: int) -> str:
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"signal {signal.Signals(-rc).name}"
        return f"signal {-rc}"
    return f"code {rc}"


def _emit(line: str) -> None:
    with _out_lock:
        try:
            sys.stderr.write(line)
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


def _say(text: str) -> None:
    """A line for the user on stdout (the key, the URL)."""
    try:
        print(text, flush=True)
    except (OSError, ValueError):
        pass


BATCH_NICE = 5  # renderers and trainers yield the CPU to the gateway and broker (answers stay quick under load)


def _batch_child() -> None:  # runs in a renderer / trainer between fork and exec
    _pdeathsig()
    with contextlib.suppress(OSError):
        os.nice(BATCH_NICE)


def _pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: children just outlive a killed `up`
        pass


@dataclass
class Child:
    name: str
    args: list[str]
    critical: bool  # its exit stops the whole stack
    kind: str
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restart_at: float | None = None
    backoff: float = 1.0
    restarts: int = 0
    pump: threading.Thread | None = None
    width: int = 10

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class Stack:
    host: str
    port: int
    workers: int
    data: Path
    lease_s: float = 30.0
    trainers: int = 1
    debug: bool = False
    verbose: bool = False
    children: list[Child] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    hurry: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self):
        self.cli = Path(sys.executable).parent / "rigfit"
        self.broker = f"tcp://127.0.0.1:{_free_port()}"
        self.env = {k: v for k, v in os.environ.items() if k not in CHILD_ENV_DROP}
        self.env["PYTHONUNBUFFERED"] = "1"
        flags = (["--debug"] if self.debug else [])
        data = str(self.data)
        kids = [Child("broker", ["broker", "--bind", self.broker, *flags], True, "broker")]
        for i in range(1, self.workers + 1):
            kids.append(Child(f"renderer-{i}", ["renderer", "--connect", self.broker, *flags,
                                                *(["--verbose"] if self.verbose else [])], False, "renderer"))
        for i in range(1, self.trainers + 1):  # one frame per trainer at a time: more trainers keep more workers busy
            kids.append(Child("trainer" if self.trainers == 1 else f"trainer-{i}",
                              ["trainer", "--broker", self.broker, "--data", data, "--lease-s", str(self.lease_s),
                               *flags], False, "trainer"))
        kids.append(Child("api", ["api", "--host", self.host, "--port", str(self.port), "--broker", self.broker,
                                  "--data", data, *flags], True, "api"))
        width = max(len(c.name) for c in kids)
        for c in kids:
            c.width = width
        self.children = kids

    # -- children ---------------------------------------------------------------------------------
    def _command(self, child: Child) -> list[str]:
        if self.cli.is_file():
            return [str(self.cli), *child.args]
        return [sys.executable, "-m", "rigfit_api.cli", *child.args]

    def spawn(self, child: Child) -> None:
        child.proc = subprocess.Popen(self._command(child), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
                                      preexec_fn=(_batch_child if child.kind in ("renderer", "trainer") else _pdeathsig)
                                      if sys.platform.startswith("linux") else None)
        child.started_at, child.restart_at = time.monotonic(), None
        child.pump = threading.Thread(target=self._pump, args=(child, child.proc), name=f"out-{child.name}",
                                      daemon=True)
        child.pump.start()
        log.debug("started %s (pid %d): %s", child.name, child.proc.pid, " ".join(child.args))

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        prefix = f"{child.name:<{child.width}} | "
        with contextlib.suppress(OSError, ValueError):
            for raw in proc.stdout:
                _emit(prefix + raw.decode(errors="replace").rstrip("\r\n") + "\n")
        with contextlib.suppress(OSError):
            proc.stdout.close()

    def by_kind(self, kind: str) -> list[Child]:
        return [c for c in self.children if c.kind == kind]

    def _died(self, child: Child) -> None:
        """A child exited: for a restartable one, schedule the restart (with backoff)."""
        rc = child.proc.returncode
        if child.pump is not None:
            child.pump.join(2)  # its last words first
        now = time.monotonic()
        if now - child.started_at >= STABLE_S:
            child.backoff = 1.0
        delay = child.backoff
        child.backoff = min(2 * child.backoff, BACKOFF_MAX_S)
        child.restarts += 1
        log.warning("%s (pid %d) exited with %s: restarting it in %.0f s (restart %d)", child.name,
                    child.proc.pid, _rc(rc), delay, child.restarts)
        child.proc, child.restart_at = None, now + delay

    def check(self) -> str | None:
        """One supervision pass; returns why the stack must stop (a critical child exited), else None."""
        for child in self.children:
            if child.proc is None:
                if child.restart_at is not None and time.monotonic() >= child.restart_at and not self.stop.is_set():
                    self.spawn(child)
                continue
            rc = child.proc.poll()
            if rc is None:
                continue
            if child.critical:
                if child.pump is not None:
                    child.pump.join(2)
                what = "the gateway (api)" if child.kind == "api" else "the render broker"
                return f"{what} exited with {_rc(rc)}: stopping everything (its output above says why)"
            self._died(child)
        return None

    def _signal(self, sig, _frame) -> None:
        if self.stop.is_set():
            self.hurry.set()
            _emit(f"rigfit up: {signal.Signals(sig).name} again: killing what is left\n")
        else:
            _emit(f"rigfit up: {signal.Signals(sig).name}: stopping (Ctrl-C again to kill at once)\n")
        self.stop.set()

    def shutdown(self) -> None:
        """api, then trainer, then renderers, then broker: SIGTERM, wait, SIGKILL."""
        for kind in ("api", "trainer", "renderer", "broker"):
            group = [c for c in self.by_kind(kind) if c.alive()]
            for c in group:
                with contextlib.suppress(ProcessLookupError):
                    c.proc.send_signal(signal.SIGKILL if self.hurry.is_set() else signal.SIGTERM)
            deadline = time.monotonic() + STOP_TIMEOUT_S[kind]
            for c in group:
                while c.proc.poll() is None and time.monotonic() < deadline and not self.hurry.is_set():
                    time.sleep(0.05)
                if c.proc.poll() is None:
                    if not self.hurry.is_set():
                        log.warning("%s (pid %d) did not stop in %.0f s: killing it", c.name, c.proc.pid,
                                    STOP_TIMEOUT_S[kind])
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.kill()
                    c.proc.wait()
                elif c.proc.returncode not in (0, -signal.SIGTERM):
                    log.info("%s exited with %s", c.name, _rc(c.proc.returncode))
        for c in self.children:
            if c.pump is not None:
                c.pump.join(2)

    # -- startup ----------------------------------------------------------------------------------
    def _wait(self, ready, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            if self.stop.is_set():
                return
            why = self.check()
            if why:
                raise RigfitError(why)
            if ready():
                return
            if time.monotonic() > deadline:
                raise RigfitError(f"{what} did not come up in {timeout_s:.0f} s (see the output above)")
            time.sleep(0.25)

    def _broker_ready(self) -> bool:
        from rigfit_proto.client import RenderPool, RenderPoolError

        with RenderPool(self.broker, timeout_s=1.0) as pool:
            try:
                pool.status(timeout_s=1.0)
                return True
            except RenderPoolError:
                return False

    @property
    def local_host(self) -> str:
        host = self.host
        if host in ("", "0.0.0.0"):
            host = "127.0.0.1"
        elif host == "::":
            host = "::1"
        return f"[{host}]" if ":" in host else host

    def _health(self) -> bool:
        try:
            with urllib.request.urlopen(f"http://{self.local_host}:{self.port}/health", timeout=2) as r:
                return r.status == 200
        except (urllib.error.URLError, OSError, ValueError):
            return False

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._signal)
        try:
            self.spawn(self.children[0])
            self._wait(self._broker_ready, BROKER_START_S, "the render broker")
            for child in self.children[1:]:
                if not self.stop.is_set():
                    self.spawn(child)
            self._wait(self._health, HEALTH_START_S, "the gateway")
            if not self.stop.is_set():
                workers = f"{self.workers} render worker{'s' if self.workers != 1 else ''}"
                _say(f"rigfit is up: http://{self.local_host}:{self.port}/api/v1  "
                     f"({workers}, data {self.data}; Ctrl-C stops it)")
            while not self.stop.wait(0.25):
                why = self.check()
                if why:
                    raise RigfitError(why)
            return 0
        finally:
            self.stop.set()
            self.shutdown()
            if any(c.restarts for c in self.children):
                log.info("restarts: %s", ", ".join(f"{c.name} {c.restarts}" for c in self.children if c.restarts))


def _lock(data: Path):
    import fcntl

    f = open(data / "up.lock", "a+")  # noqa: SIM115 - held for the life of the process
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise RigfitError(f"another `rigfit up` is running on {data}: stop it, or pass another --data") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def run_up(*, host: str = "127.0.0.1", port: int = 8000, workers: int = 2, data: str = "rigfit-data",
           lease_s: float = 30.0, trainers: int | None = None, debug: bool = False, verbose: bool = False) -> int:
    from .keys_cli import open_store
    from .serve import listen

    if workers < 1 or workers > 256:
        raise RigfitError(f"--workers must be between 1 and 256, got {workers}")
    trainers = workers if trainers is None else trainers
    if trainers < 1 or trainers > 64:
        raise RigfitError(f"--trainers must be between 1 and 64, got {trainers}")
    if not lease_s > 0:
        raise RigfitError(f"--lease-s must be positive, got {lease_s}")
    data_dir = Path(data).expanduser().resolve()
    if data_dir.exists() and not data_dir.is_dir():
        raise RigfitError(f"--data {data}: exists and is not a directory")
    listen(host, port).close()  # port in use / bad host: say so before making or starting anything
    data_dir.mkdir(parents=True, exist_ok=True)
    lock = _lock(data_dir)
    try:
        store = open_store(None, data_dir)
        try:
            if not store.has_keys():
                token = store.create_key("default")
                _say(f'API key "default" (shown only this once; `rigfit keys create NAME --data {data_dir}` '
                     f"makes more): {token}")
        finally:
            store.close()
        return Stack(host=host, port=port, workers=workers, data=data_dir, lease_s=lease_s, trainers=trainers, debug=debug,
                     verbose=verbose).run()
    finally:
        lock.close()
