"""The trainer service: claims frames from the job store, fits them against the render pool, writes results.

    run_trainer(store, pool, data, worker_id="host:pid", lease_s=30.0, stop=event)

`store` is a `FrameQueue` (below: the work-queue half of the job store, which rigfit_api.store.Store is).
This package never imports rigfit_api: the CLI wires them.
`pool` is a rigfit_proto.client.RenderPool (or LocalPool's client) reaching the render workers; `data` the
data directory that the claim's relative paths (frame_path, reg_path) point into.

Per claimed frame: the job's RigPipeline (rigfit_trainer.pipeline: the chain `rigfit fit` runs too; made once
per rig and options) fits the frame PNG, starting from frame n-1's parameters when the store has its result
(else neutral; neutral also when it is closer), within the job's budget, writes the preview sheet (target | fit | difference) to
DATA/jobs/<job>/previews/<n>.png and then the result, once. Meanwhile a keeper thread renews the lease every
lease_s / 3; if renewal fails (the job was cancelled, or the lease was lost to another trainer) the fit is
stopped and its result discarded. On `stop` (SIGTERM, Ctrl-C) the in-flight frame is released, i.e. requeued.

Errors: a frame that can never be fitted (unreadable image, bad options, a registration that no longer loads,
a pool refusing the rig) is failed with the reason; anything else (the pool timing out, a broker restart) is
released after a back-off, so another try (maybe on another trainer) picks it up; a trainer fails a frame
after MAX_RETRIES such errors on it. A trainer that dies outright
leaves its lease to expire; the store hands the frame out again and fails it after its third death.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from rigfit_proto.errors import RigfitError
from rigfit_proto.job import OptionError, parse_options
from rigfit_proto.registration import Registration

from .pipeline import RigPipeline

log = logging.getLogger("rigfit.trainer")

RETRY_BACKOFF_S = 2.0
MAX_RETRIES = 3  # unexpected errors on one frame before this trainer fails it (not an endless requeue loop)
MAX_PIPELINES = 8  # (rig, job options) pipelines kept ready, least recently used out


class FrameClaim(Protocol):
    """What a trainer reads of one leased frame (paths relative to the data directory)."""

    job_id: str
    n: int
    options: dict  # the job's options, as stored at upload
    source: str  # the frame's name in the upload ("clip.mp4#12")
    frame_path: str  # jobs/<job>/frames/<n>.png
    reg_path: str  # rigs/<rig>/reg
    prev_result: dict | None  # frame n-1's result when it is done (the warm start), else None


@runtime_checkable
class FrameQueue(Protocol):
    """The work queue the trainer consumes. A lease is held by one worker at a time; every call but claim counts
    only while the frame is still leased to that claim (False: the lease was lost, or the job cancelled).
    Frame states and moves are the job contract's (rigfit_proto.job.TRANSITIONS): claim queued -> active,
    complete active -> done, fail active -> failed, release active -> queued."""

    def claim(self, worker: str, lease_s: float) -> FrameClaim | None:
        """The next queued frame, leased to `worker` for lease_s seconds; None when there is none."""

    def renew(self, claim: FrameClaim, lease_s: float) -> bool:
        """Extend the lease (False: lost or cancelled: stop fitting)."""

    def complete(self, claim: FrameClaim, result: dict, loss: float, seconds: float) -> bool:
        """Write the frame's result, once, by the lease holder only."""

    def fail(self, claim: FrameClaim, error: str) -> bool:
        """End the frame as failed with a one-line reason."""

    def release(self, claim: FrameClaim) -> bool:
        """Give the frame back to the queue (another try, maybe elsewhere)."""


class FrameFailed(RigfitError):
    """This frame cannot be fitted, whoever tries (the message says why)."""


def _read_frame(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameFailed(f"frame file {path.name} is missing or unreadable")
    return np.ascontiguousarray(img[:, :, ::-1])


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"could not write {tmp}")
    tmp.replace(path)


class _LeaseKeeper(threading.Thread):
    """Renews a claim every lease_s / 3 until closed; sets `halt` when the lease is lost or `stop` is set."""

    def __init__(self, store, claim, lease_s: float, stop: threading.Event):
        super().__init__(daemon=True, name="lease-keeper")
        self.store, self.claim, self.lease_s, self.stop = store, claim, lease_s, stop
        self.halt, self.lost, self._done = threading.Event(), False, threading.Event()

    def run(self) -> None:
        period = max(0.05, self.lease_s / 3)
        while not self._done.wait(min(period, 0.25) if self.stop.is_set() else period):
            if self.stop.is_set():
                self.halt.set()
                continue
            try:
                ok = self.store.renew(self.claim, self.lease_s)
            except Exception:  # noqa: BLE001 - a store hiccup: try again next period, the lease has slack
                log.warning("lease renewal failed for %s#%d; retrying", self.claim.job_id, self.claim.n, exc_info=True)
                continue
            if not ok:
                self.lost = True
                self.halt.set()

    def close(self) -> None:
        self._done.set()
        self.join(timeout=5)


class Trainer:
    """One trainer's state: caches of registrations, pool rig handles and methods (per job options)."""

    def __init__(self, store: FrameQueue, pool, data: Path, worker_id: str, lease_s: float = 30.0):
        self.store, self.pool, self.data, self.worker_id, self.lease_s = store, pool, Path(data), worker_id, lease_s
        self._regs: dict[str, tuple[Registration, object]] = {}  # reg_path -> (registration, pool rig handle)
        self._pipes: OrderedDict[tuple[str, str], RigPipeline] = OrderedDict()  # (reg_path, options) -> pipeline
        self._retries: dict[tuple[str, int], int] = {}
        self.frames_done = 0

    def _pipeline(self, reg_path: str, options: dict) -> RigPipeline:
        """The job's pipeline (fit.py's chain for a rig and its options), made once per rig and options."""
        key = (reg_path, json.dumps(options, sort_keys=True))
        if key in self._pipes:
            self._pipes.move_to_end(key)
            return self._pipes[key]
        try:
            opts = parse_options(options)
        except OptionError as e:
            raise FrameFailed(f"job options: {e.message}") from None
        reg_dir = self.data / reg_path
        if reg_path not in self._regs:
            try:
                reg = Registration.load(reg_dir)
            except Exception as e:  # noqa: BLE001 - any unloadable registration is this frame's (and job's) end
                raise FrameFailed(f"the rig's registration does not load: {e}") from None
            self._regs[reg_path] = (reg, self.pool.add_rig(reg_dir))
        reg, handle = self._regs[reg_path]
        try:
            pipe = RigPipeline(reg_dir, opts, self.pool, reg=reg, rig=handle)
        except (ValueError, RigfitError) as e:
            raise FrameFailed(str(e)) from None
        self._pipes[key] = pipe
        while len(self._pipes) > MAX_PIPELINES:
            self._pipes.popitem(last=False)
        return pipe

    def fit(self, claim, halt: threading.Event) -> tuple[dict, float, np.ndarray, np.ndarray]:
        """Fit one claimed frame -> (result frame dict, loss, target, fit render). Raises FrameFailed."""
        pipe = self._pipeline(claim.reg_path, claim.options)
        target = _read_frame(self.data / claim.frame_path)
        if target.shape[:2] != tuple(pipe.reg.camera.resolution)[::-1]:
            raise FrameFailed(f"frame is {target.shape[1]}x{target.shape[0]}, the rig renders "
                              f"{pipe.reg.camera.resolution[0]}x{pipe.reg.camera.resolution[1]}")
        res = pipe.fit(target, pipe.prev_from(claim.prev_result), halt)
        result = {"source": claim.source, **pipe.fields(res), "renders": res.renders, "stopped": res.stopped}
        return result, res.loss, target, res.image

    def step(self, stop: threading.Event) -> bool:
        """Claim and process one frame; False when there was nothing to claim."""
        claim = self.store.claim(self.worker_id, self.lease_s)
        if claim is None:
            return False
        keeper = _LeaseKeeper(self.store, claim, self.lease_s, stop)
        keeper.start()
        t0 = time.monotonic()
        try:
            result, loss, target, fit_img = self.fit(claim, keeper.halt)
        except FrameFailed as e:
            keeper.close()
            log.info("frame %s#%d failed: %s", claim.job_id, claim.n, e)
            self.store.fail(claim, str(e))
            return True
        except Exception as e:  # noqa: BLE001 - transient (pool, broker): requeue for another try
            keeper.close()
            key = (claim.job_id, claim.n)
            self._retries[key] = tries = self._retries.get(key, 0) + 1
            why = f"{type(e).__name__}: {e}"
            if tries >= MAX_RETRIES:
                log.warning("frame %s#%d failed after %d tries: %s", claim.job_id, claim.n, tries, why)
                self.store.fail(claim, f"failed {tries} times: {why}")
                del self._retries[key]
                return True
            log.warning("frame %s#%d: %s; requeued (try %d of %d)", claim.job_id, claim.n, why, tries, MAX_RETRIES)
            self.store.release(claim)
            stop.wait(RETRY_BACKOFF_S)
            return True
        keeper.close()
        if keeper.lost:
            log.info("frame %s#%d: lease lost or job cancelled; result discarded", claim.job_id, claim.n)
            return True
        if stop.is_set():
            self.store.release(claim)
            log.info("frame %s#%d requeued (trainer stopping)", claim.job_id, claim.n)
            return True
        from .preview import sheet

        _write_png(self.data / "jobs" / claim.job_id / "previews" / f"{claim.n}.png",
                   sheet([(claim.source, target, fit_img)])[20:])  # without the label bar
        seconds = time.monotonic() - t0
        if self.store.complete(claim, result, loss, seconds):
            self.frames_done += 1
            log.info("frame %s#%d done: loss %.5f in %.1f s", claim.job_id, claim.n, loss, seconds)
        else:
            log.info("frame %s#%d: written by another trainer first; result discarded", claim.job_id, claim.n)
        return True


def run_trainer(store: FrameQueue, pool, data: Path, worker_id: str, lease_s: float, stop: threading.Event,
                idle_s: float = 0.5) -> Trainer:
    """Claim and fit frames until `stop` is set (module docstring); returns the Trainer (for its counters)."""
    trainer = Trainer(store, pool, data, worker_id, lease_s)
    while not stop.is_set():
        try:
            worked = trainer.step(stop)
        except Exception:  # noqa: BLE001 - the store unreachable: keep trying, a trainer outlives outages
            log.exception("trainer step failed; retrying in %.0f s", RETRY_BACKOFF_S)
            stop.wait(RETRY_BACKOFF_S)
            continue
        if not worked:
            stop.wait(idle_s)
    return trainer
