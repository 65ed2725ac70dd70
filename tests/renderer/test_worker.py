"""The render worker over real ZeroMQ sockets: the test is the broker (a ROUTER on a random loopback port)
and speaks rigfit.render/1 through rigfit_proto.framing; the engine is a fake."""
import contextlib
import tempfile
from pathlib import Path
import json
import threading
import time

import numpy as np
import pytest
import zmq
from rigfit_proto import protocol as P
from rigfit_proto.framing import decode, encode, frames_to_images
from rigfit_proto.messages import (Disconnect, ErrorReply, Heartbeat, Ready, RenderReply, RenderRequest,
                                   RigRef)
from rigfit_proto.pose import BoneChannels, Pose
from rigfit_renderer.errors import RenderError, RigImportError
from rigfit_renderer.rig_cache import RigCache
from rigfit_renderer.worker import Worker

SHA = "cd" * 32
H, W = 6, 8
TIMEOUT_S = 2.0  # no single wait in these tests may take longer


class FakeEngine:
    """A FAKE Engine (no Blender) for tests. Knows the bones "Chin" and "Jaw"; image i is (H, W, 3) uint8
    filled with round(255 * shape_keys["Face/A"]) in channel 0 and the pose's index in its request in
    channel 1, so a test can tell which pose an image came from. Special shape keys make it fail:
    "explode" raises RuntimeError, "import" raises RigImportError."""

    bones = {"Chin", "Jaw"}

    def __init__(self):
        self.calls = []

    def current(self) -> str | None:
        return SHA

    def render(self, folder, rig_id: str, poses: list[Pose], tick=None) -> list[np.ndarray]:
        self.calls.append((rig_id, poses))
        images = []
        for i, pose in enumerate(poses):
            for name in pose.bones:
                if name not in self.bones:
                    raise RenderError(P.UNKNOWN_BONE, f"pose {i} names bone {name!r}, which the rig does not have")
            if "explode" in pose.shape_keys:
                raise RuntimeError("the fake engine exploded")
            if "import" in pose.shape_keys:
                raise RigImportError("not a rig file")
            img = np.zeros((H, W, 3), np.uint8)
            img[..., 0] = round(255 * pose.shape_keys.get("Face/A", 0.0))
            img[..., 1] = i
            images.append(img)
        return images


class Broker:
    """The test's side: a ROUTER bound on a random loopback port."""

    def __init__(self, ctx: zmq.Context, address: str | None = None):
        self.router = ctx.socket(zmq.ROUTER)
        self.router.linger = 0
        if address is None:
            port = self.router.bind_to_random_port("tcp://127.0.0.1")
            address = f"tcp://127.0.0.1:{port}"
        else:  # rebinding an address just closed: ZeroMQ releases it asynchronously
            deadline = time.monotonic() + 5
            while True:
                try:
                    self.router.bind(address)
                    break
                except zmq.ZMQError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
        self.address = address

    def recv(self, timeout_s: float = TIMEOUT_S):
        """(routing_id, header, buffers) of the next message; fails the test after timeout_s."""
        assert self.router.poll(int(1000 * timeout_s)), f"nothing from the worker within {timeout_s} s"
        routing_id, *frames = self.router.recv_multipart()
        header, buffers = decode(frames)
        return routing_id, header, buffers

    def recv_type(self, kind: type, timeout_s: float = TIMEOUT_S):
        """The next message of type `kind`, skipping heartbeats."""
        deadline = time.monotonic() + timeout_s
        while True:
            routing_id, header, buffers = self.recv(max(0.0, deadline - time.monotonic()))
            if isinstance(header, kind):
                return routing_id, header, buffers
            assert isinstance(header, Heartbeat), f"expected {kind.__name__}, got {header!r}"

    def send(self, routing_id: bytes, header, buffers=()):
        self.router.send_multipart([routing_id, *encode(header, buffers)])

    def send_raw(self, routing_id: bytes, *frames: bytes):
        self.router.send_multipart([routing_id, *frames])

    def close(self):
        self.router.close(linger=0)


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)  # never hangs, even when a failed test left a socket open


@pytest.fixture
def broker(ctx):
    b = Broker(ctx)
    yield b
    b.close()


@contextlib.contextmanager
def running_worker(address: str, ctx: zmq.Context, engine=None, **kwargs):
    """A Worker serving in a thread; stopped (and checked to stop) on exit."""
    if "cache" not in kwargs:  # a cache that already holds rig SHA (as if fetched before)
        root = Path(tempfile.mkdtemp(prefix="rigfit-test-cache-"))
        (root / SHA).mkdir()
        (root / SHA / "scene.blend").write_bytes(b"")
        kwargs["cache"] = RigCache(root)
    worker = Worker(address, engine or FakeEngine(), worker_id="w-test", context=ctx, **kwargs)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield worker
    finally:
        stop.set()
        thread.join(TIMEOUT_S)
        assert not thread.is_alive(), "worker did not stop"


def _request(request_id: str, *poses: Pose) -> RenderRequest:
    return RenderRequest(request_id=request_id, rig=RigRef(sha256=SHA), poses=list(poses))


def test_ready_then_three_poses_in_order(ctx, broker):
    engine = FakeEngine()
    with running_worker(broker.address, ctx, engine):
        rid, ready, _ = broker.recv_type(Ready)
        assert ready.v == P.PROTOCOL and ready.worker_id == "w-test" and ready.rigs == [SHA] and ready.pid > 0
        poses = [Pose(shape_keys={"Face/A": a}) for a in (0.0, 0.5, 1.0)]
        broker.send(rid, _request("r1", *poses))
        _, reply, buffers = broker.recv_type(RenderReply)
        assert reply.request_id == "r1" and [m.shape for m in reply.images] == [(H, W, 3)] * 3
        images = frames_to_images(reply.images, buffers)
        assert [int(img[0, 0, 0]) for img in images] == [0, 128, 255]
        assert [int(img[0, 0, 1]) for img in images] == [0, 1, 2]
        assert engine.calls[0][0] == SHA and engine.calls[0][1] == poses


def test_render_errors_are_replied_and_the_worker_serves_on(ctx, broker):
    with running_worker(broker.address, ctx):
        rid, _, _ = broker.recv_type(Ready)
        broker.send(rid, _request("bad-bone", Pose(), Pose(bones={"Chinn": BoneChannels(location=[0, 0, 0])})))
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == ("bad-bone", P.UNKNOWN_BONE) and "'Chinn'" in err.message
        broker.send(rid, _request("boom", Pose(shape_keys={"explode": 1})))
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == ("boom", P.INTERNAL) and "exploded" in err.message
        broker.send(rid, _request("import", Pose(shape_keys={"import": 1})))
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == ("import", P.RIG_LOAD_FAILED)
        broker.send(rid, _request("ok", Pose(bones={"Jaw": BoneChannels(scale=[1, 1, 1])})))
        _, reply, buffers = broker.recv_type(RenderReply)
        assert reply.request_id == "ok" and len(buffers) == 1


def test_malformed_messages_are_refused_and_the_worker_lives_on(ctx, broker, caplog):
    caplog.set_level("WARNING", logger="rigfit.renderer.worker")
    with running_worker(broker.address, ctx):
        rid, _, _ = broker.recv_type(Ready)
        broker.send_raw(rid, b"\x00garbage")
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == (None, P.BAD_REQUEST) and "JSON" in err.message

        old = _request("old", Pose()).model_dump(mode="json") | {"v": "rigfit.render/0"}
        broker.send_raw(rid, json.dumps(old).encode())
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == ("old", P.VERSION_MISMATCH)
        assert "rigfit.render/0" in err.message and P.PROTOCOL in err.message

        nan = _request("nan", Pose()).model_dump(mode="json")
        nan["poses"] = [{"bones": {"Chin": {"location": [0, float("nan"), 0]}}}]
        broker.send_raw(rid, json.dumps(nan).encode())
        _, err, _ = broker.recv_type(ErrorReply)
        assert (err.request_id, err.code) == ("nan", P.BAD_REQUEST)
        assert "poses.0.bones.Chin.location" in err.message

        broker.send(rid, Ready(worker_id="not-a-broker", pid=1))
        _, err, _ = broker.recv_type(ErrorReply)
        assert err.code == P.BAD_REQUEST and "ready" in err.message

        broker.send(rid, _request("ok", Pose()))
        _, reply, _ = broker.recv_type(RenderReply)
        assert reply.request_id == "ok"
    refused = [r for r in caplog.records if r.getMessage().startswith("refused")]
    assert len(refused) == 4


def test_heartbeats_when_idle(ctx, broker):
    with running_worker(broker.address, ctx, heartbeat_s=0.05, liveness=1000):
        rid, _, _ = broker.recv_type(Ready)
        start = time.monotonic()
        beats = [broker.recv() for _ in range(4)]
        assert all(isinstance(h, Heartbeat) and h.worker_id == "w-test" and r == rid for r, h, _ in beats)
        assert time.monotonic() - start < 1.0


def test_broker_heartbeats_keep_the_worker_connected(ctx, broker):
    with running_worker(broker.address, ctx, heartbeat_s=0.05, liveness=3):
        rid, _, _ = broker.recv_type(Ready)
        end = time.monotonic() + 0.5  # > 3 liveness periods
        while time.monotonic() < end:
            broker.send(rid, Heartbeat(worker_id="broker"))
            while broker.router.poll(20):
                _, header, _ = broker.recv()
                assert isinstance(header, Heartbeat), f"worker reconnected: {header!r}"


def test_silent_broker_is_reconnected_with_ready(ctx, broker):
    with running_worker(broker.address, ctx, heartbeat_s=0.05, liveness=3):
        first, _, _ = broker.recv_type(Ready)
        # Same ROUTER, just silent: a new socket (a new routing id) says READY again.
        second, _, _ = broker.recv_type(Ready, timeout_s=5.0)
        assert second != first
        # Broker restarted: a new ROUTER on the same address gets READY too.
        broker.close()
        restarted = Broker(ctx, broker.address)
        try:
            rid, ready, _ = restarted.recv_type(Ready, timeout_s=8.0)  # after up to 32x backoff under load
            assert ready.worker_id == "w-test"
            restarted.send(rid, _request("after-restart", Pose()))
            _, reply, _ = restarted.recv_type(RenderReply)
            assert reply.request_id == "after-restart"
        finally:
            restarted.close()


def test_disconnect_from_broker_makes_the_worker_reconnect(ctx, broker):
    with running_worker(broker.address, ctx):  # heartbeat_s=1: only DISCONNECT can cause a new READY soon
        first, _, _ = broker.recv_type(Ready)
        broker.send(first, Disconnect(reason="broker forgets you"))
        second, _, _ = broker.recv_type(Ready, timeout_s=0.5)
        assert second != first


def test_stopping_sends_disconnect(ctx, broker):
    with running_worker(broker.address, ctx):
        broker.recv_type(Ready)
    _, bye, _ = broker.recv_type(Disconnect)
    assert "w-test" in bye.reason


def test_bad_settings_are_refused(ctx):
    with pytest.raises(ValueError):
        Worker("tcp://127.0.0.1:1", FakeEngine(), heartbeat_s=0, context=ctx)
