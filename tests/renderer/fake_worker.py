"""A FAKE render worker process for broker tests: the real Worker loop and protocol, no Blender.

Usage: python fake_worker.py ADDR [--delay S] [--heartbeat S] [--cache DIR] [--curve-dir DIR]
Each image (H, W, 3) uint8 = 8 x 8 with channel 0 = this process's pid % 251, channel 1 = the pose's index
in its batch, channel 2 = round(255 * shape key "Face/A"). A pose with shape key "die" makes the process
exit at once (os._exit), as a crashing Blender would. Every pose takes --delay seconds.
"""

import argparse
import os
import signal
import sys
import threading
import time

import numpy as np

from rigfit_renderer.rig_cache import RigCache
from rigfit_renderer.worker import Worker


class FakeEngine:
    def __init__(self, delay: float):
        self.delay, self._current = delay, None

    def current(self):
        return self._current

    def render(self, folder, rig_id, poses, tick=None):
        self._current = rig_id
        out = []
        for i, pose in enumerate(poses):
            if "die" in pose.shape_keys:
                os._exit(3)
            time.sleep(self.delay)
            img = np.zeros((8, 8, 3), np.uint8)
            img[..., 0] = os.getpid() % 251
            img[..., 1] = i
            img[..., 2] = round(255 * pose.shape_keys.get("Face/A", 0.0))
            out.append(img)
            if tick:
                tick()
        return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("address")
    ap.add_argument("--delay", type=float, default=0.0)
    ap.add_argument("--heartbeat", type=float, default=0.1)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--curve-dir", default=None)
    a = ap.parse_args()
    security = None
    if a.curve_dir:
        from rigfit_proto.curve import client_security

        security = client_security(a.curve_dir, "worker")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    worker = Worker(a.address, FakeEngine(a.delay), heartbeat_s=a.heartbeat, cache=RigCache(a.cache),
                    security=security)
    worker.run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
