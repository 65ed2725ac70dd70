"""The real render worker (`rigfit renderer`, Blender inside) over real ZeroMQ sockets; the test is the broker.

Also checks that `rigfit render` and the worker produce the same pixels as neutral.png (one image path).
"""

from __future__ import annotations

import json
import subprocess
import time

import cv2
import numpy as np
import pytest
import zmq

from conftest import rigfit_cli, subprocess_env
from rigfit_proto import framing
from rigfit_proto.bundle import bundle_id
from rigfit_proto.messages import (Disconnect, ErrorReply, Heartbeat, Ready, RenderReply, RenderRequest, RigFetch,
                                   RigRef)
from rigfit_proto.pose import BoneChannels, Pose

JAW_OPEN = Pose(bones={"Chin": BoneChannels(rotation_quaternion=(0.966, 0.259, 0.0, 0.0))})


@pytest.fixture
def broker():
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.ROUTER)
    sock.linger = 0
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    yield sock, f"tcp://127.0.0.1:{port}"
    sock.close()


def recv(sock, timeout_s: float = 60.0, rid: bytes | None = None):
    """Next non-heartbeat message: (routing id, header, buffers). Heartbeats `rid` while waiting, as a broker does."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if rid is not None:
            sock.send_multipart([rid, *framing.encode(Heartbeat(worker_id="test-broker"))])
        if sock.poll(100):
            rid_in, *frames = sock.recv_multipart()
            header, buffers = framing.decode(frames)
            if not isinstance(header, Heartbeat):
                return rid_in, header, buffers
    raise AssertionError("no message from the worker in time")


@pytest.fixture
def worker(broker, registered):
    for name in ("kaiju", "godette"):  # register before the worker starts (no broker heartbeats meanwhile)
        registered(name)
    sock, addr = broker
    proc = subprocess.Popen([str(rigfit_cli()), "renderer", "--connect", addr, "--heartbeat", "0.2"],
                            env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        rid, ready, _ = recv(sock)
        assert isinstance(ready, Ready) and ready.v == "rigfit.render/1" and ready.pid == proc.pid
        yield sock, rid, proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def request(sock, rid, reg_dir, poses, request_id="r1"):
    msg = RenderRequest(request_id=request_id, rig=RigRef(sha256=bundle_id(reg_dir), path=str(reg_dir)), poses=poses)
    sock.send_multipart([rid, *framing.encode(msg)])
    _, header, buffers = recv(sock, rid=rid)
    return header, buffers


def test_worker_renders_batches_and_survives_bad_requests(worker, registered, tmp_path):
    sock, rid, proc = worker
    folder = registered("kaiju")
    header, buffers = request(sock, rid, folder, [Pose(), JAW_OPEN, Pose()])
    assert isinstance(header, RenderReply) and header.request_id == "r1"
    imgs = framing.frames_to_images(header.images, buffers)
    assert [i.shape for i in imgs] == [(256, 256, 3)] * 3
    neutral = cv2.imread(str(folder / "neutral.png"))[:, :, ::-1]
    assert np.array_equal(imgs[0], neutral) and np.array_equal(imgs[2], neutral)  # one image path, no drift
    assert np.abs(imgs[1].astype(int) - neutral).max() > 50  # the jaw moved

    # unknown bone: an error reply, and the worker serves the next request
    bad = Pose(bones={"Chinn": BoneChannels(location=(0, 0, 0))})
    header, _ = request(sock, rid, folder, [Pose(), bad], request_id="r2")
    assert isinstance(header, ErrorReply) and header.code == "unknown_bone" and "Chinn" in header.message
    # NaN smuggled past the client-side model: the worker's decode refuses it
    raw = json.loads(RenderRequest(request_id="r3", rig=RigRef(sha256="0" * 64, path=str(folder)),
                                   poses=[Pose()]).model_dump_json())
    raw["poses"][0] = {"bones": {"Chin": {"location": [float("nan"), 0, 0]}}}
    sock.send_multipart([rid, json.dumps(raw).encode()])
    _, header, _ = recv(sock, rid=rid)
    assert isinstance(header, ErrorReply) and header.code == "bad_request"
    # wrong shapes: a 3-value quaternion
    raw["poses"][0] = {"bones": {"Chin": {"rotation_quaternion": [1, 0, 0]}}}
    sock.send_multipart([rid, json.dumps(raw).encode()])
    _, header, _ = recv(sock, rid=rid)
    assert isinstance(header, ErrorReply) and header.code == "bad_request"
    # a registration folder that does not exist here: the worker asks the broker, which does not have it
    msg = RenderRequest(request_id="r4", rig=RigRef(sha256="1" * 64, path=str(tmp_path / "nope")), poses=[Pose()])
    sock.send_multipart([rid, *framing.encode(msg)])
    _, header, _ = recv(sock, rid=rid)
    assert isinstance(header, RigFetch) and header.rig == "1" * 64
    sock.send_multipart([rid, *framing.encode(ErrorReply(code="rig_not_found", message="no such rig"))])
    _, header, _ = recv(sock, rid=rid)
    assert isinstance(header, ErrorReply) and header.code == "rig_not_found" and header.request_id == "r4"

    header, buffers = request(sock, rid, folder, [JAW_OPEN], request_id="r5")
    assert isinstance(header, RenderReply)
    again = framing.frames_to_images(header.images, buffers)[0]
    assert np.array_equal(again, imgs[1])  # rendered again (no cache), identical
    assert proc.poll() is None


def test_worker_switches_rigs(worker, registered):
    sock, rid, _ = worker
    for name in ("kaiju", "godette", "kaiju"):
        folder = registered(name)
        header, buffers = request(sock, rid, folder, [Pose()])
        assert isinstance(header, RenderReply), header
        img = framing.frames_to_images(header.images, buffers)[0]
        assert np.array_equal(img, cv2.imread(str(folder / "neutral.png"))[:, :, ::-1]), name


def test_worker_disconnect_on_sigterm(worker):
    sock, rid, proc = worker
    proc.terminate()
    _, header, _ = recv(sock, timeout_s=20)
    assert isinstance(header, Disconnect)
    assert proc.wait(timeout=20) == 0


def test_render_cli_matches_neutral(registered, tmp_path):
    folder = registered("godette")
    pose = tmp_path / "neutral.json"
    pose.write_text('{"bones": {}, "shape_keys": {}}')
    out = tmp_path / "out.png"
    subprocess.run([str(rigfit_cli()), "render", str(folder), "--pose", str(pose), "--out", str(out)], check=True,
                   capture_output=True, timeout=120, env=subprocess_env())
    assert np.array_equal(cv2.imread(str(out)), cv2.imread(str(folder / "neutral.png")))
    # a shape key changes the face
    pose.write_text('{"shape_keys": {"Face/target_0": 1.0}}')
    subprocess.run([str(rigfit_cli()), "render", str(folder), "--pose", str(pose), "--out", str(out)], check=True,
                   capture_output=True, timeout=120, env=subprocess_env())
    assert not np.array_equal(cv2.imread(str(out)), cv2.imread(str(folder / "neutral.png")))
