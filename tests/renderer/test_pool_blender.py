"""The render pool with REAL Blender workers (`rigfit renderer`): rig distribution and a SIGKILL mid-batch."""

from __future__ import annotations

import os
import signal
import subprocess
import threading

import cv2
import numpy as np

from conftest import rigfit_cli, subprocess_env
from pool_helpers import running_broker, wait_for
from rigfit_proto.client import RenderPool
from rigfit_proto.messages import RigRef
from rigfit_proto.pose import BoneChannels, Pose


HEARTBEAT_S = 0.5  # a real Blender worker on a loaded 2-core machine can miss 0.1 s beats between poses


def real_worker(address: str, cache) -> subprocess.Popen:
    return subprocess.Popen([str(rigfit_cli()), "renderer", "--connect", address, "--heartbeat", str(HEARTBEAT_S),
                             "--cache", str(cache)], env=subprocess_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def stop(*procs) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()


def test_worker_without_shared_disk_fetches_the_rig_once(registered, tmp_path):
    folder = registered("kaiju")
    neutral = cv2.imread(str(folder / "neutral.png"))[:, :, ::-1]
    with running_broker(heartbeat_s=HEARTBEAT_S) as broker, RenderPool(broker.address, timeout_s=30) as pool:
        worker = real_worker(broker.address, tmp_path / "cache")
        try:
            wait_for(pool, workers=1)
            shared = pool.add_rig(folder)
            remote = RigRef(sha256=shared.sha256)  # no path: the worker must get it from the broker
            (img,) = pool.render(remote, [Pose()])
            assert np.array_equal(img, neutral)
            assert broker.stats["rig_fetch"] >= 1
            assert (tmp_path / "cache" / shared.sha256 / "scene.blend").is_file()
            fetched = broker.stats["rig_fetch"]
            assert len(pool.render(remote, [Pose(), Pose()])) == 2
            assert broker.stats["rig_fetch"] == fetched  # cached: not fetched twice
        finally:
            stop(worker)
        again = real_worker(broker.address, tmp_path / "cache")  # a restart keeps its cache
        try:
            st = wait_for(pool, workers=1)
            (img,) = pool.render(remote, [Pose()])
            assert np.array_equal(img, neutral) and broker.stats["rig_fetch"] == fetched
            assert st.workers == 1
        finally:
            stop(again)


def test_real_worker_sigkill_mid_batch(registered, tmp_path):
    folder = registered("kaiju")
    jaw = [Pose(bones={"Chin": BoneChannels(rotation_quaternion=(1.0, 0.002 * i, 0.0, 0.0))}) for i in range(256)]
    with running_broker(heartbeat_s=HEARTBEAT_S) as broker, RenderPool(broker.address, timeout_s=60) as watcher:
        workers = {}
        try:
            for name in ("a", "b"):
                p = real_worker(broker.address, tmp_path / name)
                workers[p.pid] = p
            wait_for(watcher, workers=2)
            result = {}

            def client():
                with RenderPool(broker.address, timeout_s=60) as pool:
                    rig = pool.add_rig(folder)
                    result["out"] = pool.render_batches(rig, [jaw])

            t = threading.Thread(target=client)
            t.start()
            (victim,) = wait_for(watcher, inflight=1).busy_pids
            os.kill(victim, signal.SIGKILL)
            t.join(120)
            assert not t.is_alive()
            (big,) = result["out"]
            assert len(big) == 256 and broker.stats["resent"] == 1
            # every image is the render of its own pose (compare a few with a fresh render)
            with RenderPool(broker.address, timeout_s=60) as pool:
                rig = pool.add_rig(folder)
                check = pool.render(rig, [jaw[0], jaw[128], jaw[255]])
            assert all(np.array_equal(a, b) for a, b in zip(check, [big[0], big[128], big[255]]))
            assert not np.array_equal(big[0], big[255])
        finally:
            stop(*workers.values())
