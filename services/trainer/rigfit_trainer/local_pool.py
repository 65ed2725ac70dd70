"""The embedded render pool: a broker and N render workers on this machine, as child processes.

`rigfit fit` without --broker and `rigfit up` use this; they talk to it with exactly the same
RenderPool client as to a remote pool (one code path). The children are the real services
(`rigfit broker`, `rigfit renderer`) bound to loopback; a supervisor thread restarts a worker that dies.

    with LocalPool(workers=2) as local:
        with local.client() as pool:
            rig = pool.add_rig("reg/")
            images = pool.render(rig, poses)
"""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from rigfit_proto.client import RenderPool, RenderPoolError
from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.local_pool")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalPoolError(RigfitError):
    """The embedded pool could not start (a child exited, or workers never became ready)."""


class LocalPool:
    def __init__(self, workers: int = 2, *, heartbeat_s: float = 1.0, cache_dir: str | Path | None = None,
                 log_dir: str | Path | None = None, start_timeout_s: float = 120.0, restart: bool = True):
        if workers < 1:
            raise ValueError("an embedded pool needs at least one render worker")
        self.n, self.heartbeat_s, self.restart = workers, heartbeat_s, restart
        self.cache_dir, self.log_dir, self.start_timeout_s = cache_dir, log_dir, start_timeout_s
        self.address = f"tcp://127.0.0.1:{_free_port()}"
        self.broker: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        self.restarts = 0
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._cli = str(Path(sys.executable).parent / "rigfit")

    def _spawn(self, *args: str, name: str) -> subprocess.Popen:
        out = subprocess.DEVNULL
        if self.log_dir:
            Path(self.log_dir).mkdir(parents=True, exist_ok=True)
            out = open(Path(self.log_dir) / f"{name}.log", "ab")  # noqa: SIM115 - owned by the child
        return subprocess.Popen([self._cli, *args], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def _spawn_worker(self, i: int) -> subprocess.Popen:
        args = ["renderer", "--connect", self.address, "--heartbeat", str(self.heartbeat_s)]
        if self.cache_dir:
            args += ["--cache", str(self.cache_dir)]
        return self._spawn(*args, name=f"renderer-{i}")

    def start(self) -> "LocalPool":
        self.broker = self._spawn("broker", "--bind", self.address, "--heartbeat", str(self.heartbeat_s), name="broker")
        self.workers = [self._spawn_worker(i) for i in range(self.n)]
        deadline = time.monotonic() + self.start_timeout_s
        with self.client(timeout_s=2.0) as pool:
            while True:
                dead = [p for p in (self.broker, *self.workers) if p.poll() is not None]
                if dead:
                    self.stop()
                    raise LocalPoolError(f"a render-pool process exited at start (code {dead[0].returncode}); "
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
            self._supervisor = threading.Thread(target=self._supervise, daemon=True)
            self._supervisor.start()
        log.info("embedded render pool on %s with %d workers", self.address, self.n)
        return self

    def _supervise(self) -> None:
        """Never trust a worker to stay alive: restart the ones that exit (the broker re-sends their work)."""
        while not self._stop.wait(0.2):
            for i, p in enumerate(self.workers):
                if p.poll() is not None and not self._stop.is_set():
                    log.warning("render worker %d (pid %d) exited with %s: restarting it", i, p.pid, p.returncode)
                    self.workers[i] = self._spawn_worker(i)
                    self.restarts += 1

    def client(self, **kwargs) -> RenderPool:
        """A RenderPool on this pool (the caller closes it)."""
        return RenderPool(self.address, **kwargs)

    def stop(self) -> None:
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(5)
        for p in [*self.workers, self.broker]:
            if p is not None and p.poll() is None:
                p.terminate()
        for p in [*self.workers, self.broker]:
            if p is None:
                continue
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def __enter__(self) -> "LocalPool":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
