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
with the child's name. Supervision (rigfit_proto.children, shared with the embedded pool): a renderer or the
trainer that exits is restarted with a backoff (1 s, doubling to 30 s; back to 1 s after it ran 30 s); the
broker or the api exiting stops everything with a one-line error (exit 1). Ctrl-C / SIGTERM stops the api, then the trainer (it requeues its frame in flight),
then the renderers, then the broker, each SIGTERM with a timeout, then SIGKILL; exit 0. A second Ctrl-C
kills what is left at once. Children are in their own session (the terminal's Ctrl-C reaches only `up`, which
stops them in order) and get SIGTERM if `up` itself dies (Linux PR_SET_PDEATHSIG). Renderers and trainers
run at nice +5 (BATCH_NICE), so on a busy machine the gateway and the broker still answer at once.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from rigfit_proto.children import Backoff, Child, ChildSpec, echo, exit_text, stop, watch
from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.up")

BROKER_START_S = 30.0
HEALTH_START_S = 240.0
RESTART = Backoff(first_s=1.0, max_s=30.0, stable_s=30.0)  # renderers and trainers
STOP_TIMEOUT_S = {"api": 15.0, "trainer": 30.0, "renderer": 10.0, "broker": 5.0}
STOP_ORDER = ("api", "trainer", "renderer", "broker")
CHILD_ENV_DROP = ("RIGFIT_DATABASE", "RIGFIT_CURVE_DIR", "RIGFIT_BROKER", "RIGFIT_CONNECT", "RIGFIT_BIND",
                  "RIGFIT_DATA", "RIGFIT_HOST", "RIGFIT_PORT")
BATCH_NICE = 5  # renderers and trainers yield the CPU to the gateway and broker (answers stay quick under load)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _say(text: str) -> None:
    """A line for the user on stdout (the key, the URL)."""
    try:
        print(text, flush=True)
    except (OSError, ValueError):
        pass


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
    kinds: dict[str, str] = field(default_factory=dict)  # child name -> broker | renderer | trainer | api
    stop: threading.Event = field(default_factory=threading.Event)
    hurry: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self):
        self.cli = Path(sys.executable).parent / "rigfit"
        self.broker = f"tcp://127.0.0.1:{_free_port()}"
        self.env = {k: v for k, v in os.environ.items() if k not in CHILD_ENV_DROP}
        self.env["PYTHONUNBUFFERED"] = "1"
        flags = (["--debug"] if self.debug else [])
        data = str(self.data)
        kids = [("broker", "broker", ["broker", "--bind", self.broker, *flags])]
        for i in range(1, self.workers + 1):
            kids.append((f"renderer-{i}", "renderer", ["renderer", "--connect", self.broker, *flags,
                                                       *(["--verbose"] if self.verbose else [])]))
        for i in range(1, self.trainers + 1):  # one frame per trainer at a time: more trainers keep more workers busy
            kids.append(("trainer" if self.trainers == 1 else f"trainer-{i}", "trainer",
                         ["trainer", "--broker", self.broker, "--data", data, "--lease-s", str(self.lease_s), *flags]))
        kids.append(("api", "api", ["api", "--host", self.host, "--port", str(self.port), "--broker", self.broker,
                                    "--data", data, *flags]))
        width = max(len(name) for name, _, _ in kids)
        for name, kind, args in kids:
            batch = kind in ("renderer", "trainer")
            self.children.append(Child(ChildSpec(
                name=name, argv=self._command(args), env=self.env, echo_prefix=f"{name:<{width}} | ",
                nice=BATCH_NICE if batch else 0, new_session=True, restart=RESTART if batch else None)))
            self.kinds[name] = kind

    # -- children ---------------------------------------------------------------------------------
    def _command(self, args: list[str]) -> list[str]:
        if self.cli.is_file():
            return [str(self.cli), *args]
        return [sys.executable, "-m", "rigfit_api.cli", *args]

    def spawn(self, child: Child) -> None:
        child.start()
        log.debug("started %s (pid %d): %s", child.name, child.pid, " ".join(child.spec.argv))

    def by_kind(self, kind: str) -> list[Child]:
        return [c for c in self.children if self.kinds[c.name] == kind]

    def check(self) -> str | None:
        """One supervision pass; returns why the stack must stop (the broker or the api exited), else None."""
        got = watch(self.children, log, restarting=not self.stop.is_set())
        if got is None:
            return None
        child, rc = got
        what = "the gateway (api)" if self.kinds[child.name] == "api" else "the render broker"
        return f"{what} exited with {exit_text(rc)}: stopping everything (its output above says why)"

    def _signal(self, sig, _frame) -> None:
        if self.stop.is_set():
            self.hurry.set()
            echo(f"rigfit up: {signal.Signals(sig).name} again: killing what is left\n")
        else:
            echo(f"rigfit up: {signal.Signals(sig).name}: stopping (Ctrl-C again to kill at once)\n")
        self.stop.set()

    def shutdown(self) -> None:
        """api, then trainer, then renderers, then broker: SIGTERM, wait, SIGKILL."""
        for kind in STOP_ORDER:
            stop(self.by_kind(kind), STOP_TIMEOUT_S[kind], log, hurry=self.hurry)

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
                root = f"http://{self.local_host}:{self.port}"
                _say(f"rigfit is up: {root}/api/v1  (the studio page: {root}/; "
                     f"{workers}, data {self.data}; Ctrl-C stops it)")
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
