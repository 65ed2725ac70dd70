"""Helpers for the render-pool tests: a broker in a thread, fake worker processes, waiting for the pool.

Fake workers (tests/renderer/fake_worker.py) run the real Worker loop and protocol in their own process
without Blender, so they can be SIGKILLed like a crashing Blender.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import subprocess_env
from rigfit_proto.client import RenderPool
from rigfit_renderer.broker import Broker

HERE = Path(__file__).parent
HEARTBEAT = 0.1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_broker(bind: str | None = None, **kwargs):
    """A Broker serving in a thread (heartbeat 0.1 s unless given); yields it, stops it on exit."""
    kwargs.setdefault("heartbeat_s", HEARTBEAT)
    broker = Broker(bind or f"tcp://127.0.0.1:{free_port()}", **kwargs)
    stop = threading.Event()
    thread = threading.Thread(target=broker.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield broker
    finally:
        stop.set()
        thread.join(5)
        broker.close()
        assert not thread.is_alive()


@contextlib.contextmanager
def fake_workers(address: str, n: int = 1, *, delay: float = 0.0, tmp: Path, extra=()):
    """n fake worker processes connected to `address`; yields the Popen list; killed on exit."""
    procs = []
    try:
        for i in range(n):
            procs.append(spawn_fake(address, delay=delay, cache=tmp / f"cache{len(procs)}-{i}", extra=extra))
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)


def spawn_fake(address: str, *, delay: float = 0.0, cache: Path, extra=()) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(HERE / "fake_worker.py"), address, "--delay", str(delay),
                             "--heartbeat", str(HEARTBEAT), "--cache", str(cache), *extra],
                            env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_for(pool: RenderPool, *, workers: int | None = None, idle: int | None = None, inflight: int | None = None,
             timeout_s: float = 30.0):
    """Poll STATUS until the pool matches; returns the last Status."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = pool.status()
        if (workers is None or st.workers == workers) and (idle is None or st.idle == idle) and \
                (inflight is None or st.inflight == inflight):
            return st
        assert time.monotonic() < deadline, f"pool never reached workers={workers} idle={idle}: {st}"
        time.sleep(0.05)


def fake_registration(folder: Path, tag: str = "a") -> Path:
    """A folder with the two bundle files (fake content): enough for fake workers and the broker."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "registration.json").write_text('{"fake": "%s"}' % tag)
    (folder / "scene.blend").write_bytes(b"FAKE SCENE " + tag.encode() * 1000)
    return folder
