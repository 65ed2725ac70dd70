"""The embedded pool: the real broker and workers as child processes, used through the same client."""

from __future__ import annotations

import os
import signal
import time

import cv2
import psutil
import numpy as np

from rigfit_proto.pose import Pose
from rigfit_trainer.local_pool import LocalPool


def test_local_pool_renders_and_restarts_a_dead_worker(registered, tmp_path):
    folder = registered("kaiju")
    neutral = cv2.imread(str(folder / "neutral.png"))[:, :, ::-1]
    with LocalPool(workers=2, heartbeat_s=0.2, cache_dir=tmp_path / "cache", log_dir=tmp_path / "logs") as local:
        with local.client(timeout_s=30) as pool:
            assert pool.status().workers == 2
            rig = pool.add_rig(folder)
            out = pool.render_batches(rig, [[Pose()] * 3] * 4)
            assert all(np.array_equal(img, neutral) for batch in out for img in batch)
            victim = local.workers[0].pid
            os.kill(victim, signal.SIGKILL)
            deadline = time.monotonic() + 60
            while local.restarts == 0 or pool.status().workers < 2:
                assert time.monotonic() < deadline, "the dead worker was not replaced"
                time.sleep(0.2)
            assert local.workers[0].pid != victim
            assert len(pool.render(rig, [Pose()])) == 1
        procs = [local.broker, *local.workers]
        pids = {c.pid for c in procs} | {victim}
    # everything stopped with the pool (a child waiting for its restart has no process: it is not alive either)
    assert not [c.name for c in procs if c.alive()], [(c.name, c.pid, c.poll(), c.restart_at) for c in procs]
    left = [p.pid for p in psutil.Process().children(recursive=True) if p.pid in pids and p.is_running()
            and p.status() != psutil.STATUS_ZOMBIE]
    assert not left, f"pool processes still running after stop: {left}"
