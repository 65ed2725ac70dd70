"""The trainer daemon against the real job store (SQLite) and real render workers (LocalPool, Blender).

Jobs are created through the store as the gateway creates them (frames as PNG under DATA/jobs/<id>/frames);
the daemon must fit them, write previews and results once, stop quickly on cancel, requeue on shutdown,
and fail (not retry forever) frames that can never be fitted.
"""

from __future__ import annotations

import shutil
import threading
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigfit_api.store import Store
from rigfit_proto.registration import Registration
from rigfit_trainer.daemon import run_trainer
from rigfit_trainer.local_pool import LocalPool
from rigfit_trainer.params import ControlSpace


@pytest.fixture(scope="module")
def pool():
    with LocalPool(workers=2) as local, local.client() as client:
        yield client


@pytest.fixture
def world(tmp_path, registered, pool):
    """A data dir with the sample rig registered under rigs/<id>/reg, a store and an owner."""
    data = tmp_path / "data"
    rig_id = uuid.uuid4().hex
    reg_dir = data / "rigs" / rig_id / "reg"
    shutil.copytree(registered("sample"), reg_dir)
    store = Store.open(None, data)
    store.create_schema()
    owner = store.authenticate(store.create_key("test"))
    reg = Registration.load(reg_dir)
    store.add_rig(owner, rig_id, "0" * 64, "sample_rig.blend", {}, reg.model_dump(mode="json"))
    space = ControlSpace(reg)
    rig = pool.add_rig(reg_dir)
    yield {"data": data, "store": store, "owner": owner, "rig_id": rig_id, "space": space, "rig": rig}
    store.close()


def jaw_open(space: ControlSpace) -> np.ndarray:
    u = space.neutral()
    u[space.names.index("jaw"), 3] = 0.9  # rotation about X, towards the top of its range
    return u


def make_job(w, pool, us, options, corrupt=()):
    job_id = uuid.uuid4().hex
    frames = w["data"] / "jobs" / job_id / "frames"
    frames.mkdir(parents=True)
    for n, img in enumerate(pool.render(w["rig"], w["space"].to_poses(us))):
        cv2.imwrite(str(frames / f"{n}.png"), img[:, :, ::-1])
    for n in corrupt:
        (frames / f"{n}.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    w["store"].create_job(w["owner"], job_id, w["rig_id"], options, [f"f{n}.png" for n in range(len(us))])
    return job_id


def start(w, pool, lease_s=3.0):
    stop = threading.Event()
    th = threading.Thread(target=run_trainer, args=(w["store"], pool, w["data"], "t1", lease_s, stop),
                          kwargs={"idle_s": 0.1}, daemon=True)
    th.start()
    return stop, th


def run_to_the_end(w, pool, job, timeout):
    """Run a trainer until `job` has ended (completed or failed), then stop it."""
    stop, th = start(w, pool)
    try:
        wait(lambda: w["store"].get_job(w["owner"], job).state in ("completed", "failed"), timeout, "the job to end")
    finally:
        stop.set()
        th.join(30)


def wait(pred, timeout, what):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def test_fits_a_sequence_once_with_previews(world, pool):
    w, space = world, world["space"]
    job = make_job(w, pool, [jaw_open(space), jaw_open(space), space.neutral()], {"budget": {"renders": 120}})
    run_to_the_end(w, pool, job, 240)
    j = w["store"].get_job(w["owner"], job)
    assert (j.state, j.frames_done, j.frames_failed, j.error) == ("completed", 3, 0, None)
    frames = w["store"].frames(job)
    assert [f.state for f in frames] == ["done"] * 3
    for f in frames:
        assert f.result["bones"] and f.result["source"] == f"f{f.n}.png"
        preview = cv2.imread(str(w["data"] / "jobs" / job / "previews" / f"{f.n}.png"))
        assert preview is not None and preview.shape[1] == 3 * preview.shape[0]  # target | fit | difference
    # the jaw-open frames moved the jaw; frame 1 warm-started from frame 0, so it is at least as good
    jaw0 = frames[0].result["bones"]["jaw"]["rotation_quaternion"]
    assert abs(jaw0[1]) > 0.02, f"the jaw was not opened: {jaw0}"
    assert frames[1].loss <= frames[0].loss * 1.05


def test_cancel_stops_the_fit_within_seconds(world, pool):
    w = world
    # a fit that runs until stopped: the approximator with an unreachable budget (flow converges in < 1 s)
    job = make_job(w, pool, [jaw_open(w["space"])], {"method": "approximator",
                                                      "budget": {"renders": 100000, "seconds": 600}})
    nxt = make_job(w, pool, [w["space"].neutral()], {"budget": {"renders": 10}})  # claimed after `job` (older)
    stop, th = start(w, pool, lease_s=1.5)  # from here on only the trainer uses the pool (it is one socket)
    try:
        wait(lambda: w["store"].frames(job)[0].state == "active", 60, "the frame to be claimed")
        time.sleep(1.0)
        assert w["store"].frames(nxt)[0].state == "queued"
        w["store"].cancel_job(w["owner"], job)
        # the keeper renews every lease_s / 3 = 0.5 s and sees the cancel; the method stops at its next check
        # and the trainer takes the next job's frame
        took = wait(lambda: w["store"].frames(nxt)[0].state != "queued", 20, "the trainer to move on")
        assert took < 10
    finally:
        stop.set()
        th.join(30)
    assert not th.is_alive()
    assert w["store"].get_job(w["owner"], job).state == "cancelled"
    assert w["store"].frames(job)[0].state != "done"


def test_shutdown_requeues_the_frame_in_flight(world, pool):
    w = world
    # a fit that runs until stopped: the approximator with an unreachable budget (flow converges in < 1 s)
    job = make_job(w, pool, [jaw_open(w["space"])], {"method": "approximator",
                                                      "budget": {"renders": 100000, "seconds": 600}})
    stop, th = start(w, pool)
    wait(lambda: w["store"].frames(job)[0].state == "active", 60, "the frame to be claimed")
    time.sleep(1.0)
    stop.set()
    th.join(30)
    assert not th.is_alive()
    f = w["store"].frames(job)[0]
    assert f.state == "queued" and f.result is None
    claim = w["store"].claim("t2", 5.0)  # and another trainer can take it at once
    assert claim is not None and (claim.job_id, claim.n) == (job, 0)


def test_unfittable_frames_fail_with_a_reason_and_the_rest_complete(world, pool):
    w, space = world, world["space"]
    job = make_job(w, pool, [space.neutral(), jaw_open(space)], {"budget": {"renders": 40}}, corrupt=(0,))
    run_to_the_end(w, pool, job, 120)
    f0, f1 = w["store"].frames(job)
    assert f0.state == "failed" and "unreadable" in f0.error
    assert f1.state == "done"
    j = w["store"].get_job(w["owner"], job)
    assert j.state == "completed" and j.frames_failed == 1 and j.error
