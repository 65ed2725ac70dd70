"""`rigfit api --host H --port P --broker ADDR --database URL --data DIR [--curve-dir DIR]`: the gateway.

uvicorn in this process serving `create_app(Settings(...))`. SIGTERM / SIGINT shut it down gracefully (open
event streams get a few seconds, then are closed) and the process exits 0. GET /health's worker count comes
from the broker's STATUS, polled in a background thread (so /health never waits on the broker): 0 while the
broker does not answer.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import threading
import time
from pathlib import Path

from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.api")
GRACEFUL_S = 5


class WorkerCount:
    """A zero-argument callable: the number of live render workers the broker reports, refreshed every
    `every_s` by a daemon thread; 0 when the broker is unreachable or its answer is older than `stale_s`."""

    def __init__(self, broker: str | None, curve_dir: str | None = None, *, every_s: float = 2.0,
                 timeout_s: float = 1.0, stale_s: float = 10.0):
        self.broker, self.curve_dir = broker, curve_dir
        self.every_s, self.timeout_s, self.stale_s = every_s, timeout_s, stale_s
        self._value, self._at = 0, 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if broker:
            self._thread = threading.Thread(target=self._loop, name="worker-count", daemon=True)
            self._thread.start()

    def __call__(self) -> int:
        if time.monotonic() - self._at > self.stale_s:
            return 0
        return self._value

    def _loop(self) -> None:
        from rigfit_proto.client import RenderPool, RenderPoolError
        from rigfit_proto.curve import client_security

        security = None
        pool = None
        try:
            security = client_security(self.curve_dir, "client") if self.curve_dir else None
        except RigfitError as e:
            log.error("worker count: %s", e)
            return
        while not self._stop.is_set():
            try:
                if pool is None:
                    pool = RenderPool(self.broker, security=security)
                self._value, self._at = int(pool.status(timeout_s=self.timeout_s).workers), time.monotonic()
            except (RenderPoolError, OSError) as e:
                log.debug("broker status: %s", e)
                if pool is not None:  # a fresh socket next time (a stale reply must not be read as this one)
                    pool.close()
                    pool = None
            except Exception:  # noqa: BLE001 - never let the health thread die
                log.exception("broker status failed")
            self._stop.wait(self.every_s)
        if pool is not None:
            pool.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.timeout_s + 1)


def listen(host: str, port: int) -> socket.socket:
    """A bound, listening socket for host:port, or a one-line RigfitError (port in use, no such address)."""
    if not 0 <= port <= 65535:
        raise RigfitError(f"--port {port}: not a TCP port")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise RigfitError(f"--host {host}: {e.strerror or e}") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as e:
        sock.close()
        raise RigfitError(f"cannot listen on {host}:{port}: {e.strerror or e} (is another gateway running? "
                          "pass another --port)") from None
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def run_api(*, host: str, port: int, broker: str | None, database: str | None, data: str | None,
            curve_dir: str | None) -> int:
    import uvicorn

    from .keys_cli import open_store
    from .main import create_app
    from .settings import Settings

    given = dict(data=data, database=database, broker=broker, curve_dir=curve_dir, host=host, port=port)
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
    except ValueError as e:  # pydantic.ValidationError
        raise RigfitError(f"bad gateway settings: {str(e).splitlines()[0]}") from None
    if curve_dir and broker:
        from rigfit_proto.curve import client_security

        client_security(curve_dir, "client")  # missing keys: a one-line error now, not a silent 0 workers
    sock = listen(host, port)
    store = open_store(settings.database, Path(settings.data), tries=10)
    app = create_app(settings, store=store)
    workers = WorkerCount(settings.broker, settings.curve_dir)
    app.state.worker_count = workers
    config = uvicorn.Config(app, log_config=None, timeout_graceful_shutdown=GRACEFUL_S, lifespan="on",
                            proxy_headers=True, server_header=False)
    server = _server(config)
    log.info("gateway on http://%s:%d/api/v1 (data %s)", host, port, settings.data)
    try:
        server.run(sockets=[sock])
    finally:
        workers.close()
        sock.close()
        with contextlib.suppress(Exception):
            store.close()
    if not server.started:
        raise RigfitError("the gateway did not start (see the log above)")
    return 0


def _server(config):
    """A uvicorn.Server whose SIGINT/SIGTERM handling ends in a normal return (exit 0): stock uvicorn re-raises
    the signal after its graceful shutdown, so the process would die of it."""
    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            originals = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in originals.items():
                    signal.signal(sig, handler)

    return Server(config)
