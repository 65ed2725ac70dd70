"""The embedded render pool: a broker and N render workers on this machine, as child processes.

`rigfit fit` and `rigfit prepare` without --broker use this; they talk to it with exactly the same
RenderPool client as to a remote pool (one code path). The children are the real services
(`rigfit broker`, `rigfit renderer`) bound to loopback, started and stopped through rigfit_proto.children
(they die with this process); a supervisor thread restarts a worker that dies.

    with LocalPool(workers=2) as local:
        with local.client() as pool:
            rig = pool.add_rig("reg/")
            images = pool.render(rig, poses)
"""

from __future__ import annotations

import logging
import socket
import sys
import threading
import time
from pathlib import Path

from rigfit_proto.children import Backoff, Child, ChildSpec, exit_text, stop, watch
from rigfit_proto.client import RenderPool, RenderPoolError
from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.local_pool")
RESTART = Backoff(first_s=0.0, max_s=0.0)  # a dead worker is replaced at the next pass (0.2 s)
STOP_TIMEOUT_S = 15.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalPoolError(RigfitError):
    """The embedded pool could not start (a child exited, or workers never became ready)."""


class LocalPool:
    """`broker` and `workers` are rigfit_proto.children.Child (pid, poll()); `restarts` counts replaced workers.
    With `log_dir`, each child's output is appended to DIR/<name>.log, else dropped."""

    def __init__(self, workers: int = 2, *, heartbeat_s: float = 1.0, cache_dir: str | Path | None = None,
                 log_dir: str | Path | None = None, start_timeout_s: float = 120.0, restart: bool = True):
        if workers < 1:
            raise ValueError("an embedded pool needs at least one render worker")
        self.n, self.heartbeat_s, self.restart = workers, heartbeat_s, restart
        self.cache_dir, self.log_dir, self.start_timeout_s = cache_dir, log_dir, start_timeout_s
        self.address = f"tcp://127.0.0.1:{_free_port()}"
        cli = str(Path(sys.executable).parent / "rigfit")
        beat = ["--heartbeat", str(heartbeat_s)]
        self.broker = Child(self._spec("broker", [cli, "broker", "--bind", self.address, *beat], None))
        cache = ["--cache", str(cache_dir)] if cache_dir else []
        self.workers = [Child(self._spec(f"renderer-{i}", [cli, "renderer", "--connect", self.address, *beat, *cache],
                                         RESTART if restart else None)) for i in range(workers)]
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None

    def _spec(self, name: str, argv: list[str], restart: Backoff | None) -> ChildSpec:
        logs = Path(self.log_dir) / f"{name}.log" if self.log_dir else None
        return ChildSpec(name=name, argv=argv, log_file=logs, restart=restart)

    @property
    def restarts(self) -> int:
        return sum(w.restarts for w in self.workers)

    def start(self) -> "LocalPool":
        self.broker.start()
        for w in self.workers:
            w.start()
        deadline = time.monotonic() + self.start_timeout_s
        with self.client(timeout_s=2.0) as pool:
            while True:
                dead = [c for c in (self.broker, *self.workers) if c.poll() is not None]
                if dead:
                    self.stop()
                    raise LocalPoolError(f"a render-pool process exited at start ({exit_text(dead[0].poll())}); "
                                         "run it with --verbose or set log_dir to see why")
                try:
                    if pool.status(timeout_s=1.0).workers >= self.n:
                        break
                except RenderPoolError:
                    pass
                if time.monotonic() > deadline:
                    self.stop()
                    raise LocalPoolError(f"{self.n} render workers were not ready in {self.start_timeout_s:.0f} s")
                time.sleep(0.1)
        if self.restart:
            self._supervisor = threading.Thread(target=self._supervise, name="local-pool", daemon=True)
            self._supervisor.start()
        log.info("embedded render pool on %s with %d workers", self.address, self.n)
        return self

    def _supervise(self) -> None:
        """Never trust a worker to stay alive: restart the ones that exit (the broker re-sends their work)."""
        while not self._stop.wait(0.2):
            watch(self.workers, log, restarting=not self._stop.is_set())

    def client(self, **kwargs) -> RenderPool:
        """A RenderPool on this pool (the caller closes it)."""
        return RenderPool(self.address, **kwargs)

    def stop(self) -> None:
        """Workers and broker together: SIGTERM, up to 15 s, then SIGKILL."""
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(5)
        stop([*self.workers, self.broker], STOP_TIMEOUT_S, log)

    def __enter__(self) -> "LocalPool":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
