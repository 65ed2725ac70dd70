"""`rigfit trainer --broker ADDR --database URL --data DIR [--curve-dir DIR] [--lease-s 30]`.

Wires the job store (rigfit_api.store) and a RenderPool on the broker into rigfit_trainer.daemon.run_trainer
(which never imports rigfit_api). The worker id is hostname:pid. The first SIGTERM / SIGINT asks the daemon to
stop (it releases its in-flight frame, which goes back to the queue) and the process exits 0; a second one
interrupts at once (the frame's lease then expires and another trainer takes it).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
from pathlib import Path

from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.trainer")


def run_trainer_cli(*, broker: str, database: str | None, data: str, curve_dir: str | None = None,
                    lease_s: float = 30.0) -> int:
    from rigfit_proto.client import RenderPool
    from rigfit_proto.curve import client_security

    from .keys_cli import describe, open_store

    if not lease_s > 0:
        raise RigfitError(f"--lease-s must be positive, got {lease_s}")
    data_dir = Path(data)
    if not data_dir.is_dir():
        raise RigfitError(f"--data {data}: no such directory (the gateway's data directory)")
    security = client_security(curve_dir, "client") if curve_dir else None

    stop = threading.Event()

    def on_signal(sig, _frame):
        if stop.is_set():
            raise KeyboardInterrupt
        log.info("%s: stopping (the frame in flight goes back to the queue)", signal.Signals(sig).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    from rigfit_trainer.daemon import run_trainer

    store = open_store(database, data_dir, tries=10)
    pool = RenderPool(broker, security=security)
    worker_id = f"{socket.gethostname()}:{os.getpid()}"
    log.info("trainer %s: store %s, broker %s, lease %.0f s", worker_id,
             describe(database, data_dir), broker, lease_s)
    try:
        run_trainer(store, pool, data_dir, worker_id, lease_s, stop)
    finally:
        pool.close()
        store.close()
    log.info("trainer %s stopped", worker_id)
    return 0
