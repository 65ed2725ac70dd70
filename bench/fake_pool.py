#!/usr/bin/env python3
"""FAKE render workers for bench/pool.py (not a test helper): N DEALER sockets in ONE process served by one
poll loop, speaking the real rigfit.render/1 messages (rigfit_proto.framing / messages), no Blender. Also
`RawClient`, the benchmark's client that pre-encodes its REQUEST so that its cost does not hide the broker's.

    python bench/fake_pool.py ADDR [--n 16] [--delay S] [--heartbeat S] [--rig SHA256] [--events]

Each socket is one worker: it connects to ADDR, sends READY {worker_id, rigs: [--rig], pid} and answers
every REQUEST with a REPLY of one 8x8x3 uint8 image per pose, in order: at once, or --delay s per pose
later (without blocking: the loop keeps serving the other sockets and heartbeating, as a real worker
heartbeats between poses). Every socket sends HEARTBEAT each --heartbeat s; a DISCONNECT (the broker
forgot it) makes it send READY again. --events prints one line per event to stdout, flushed:
`<time.monotonic()> <ready|start|reply> <pid> <socket> <request_id|->` (CLOCK_MONOTONIC is shared by all
processes of the machine, so the benchmark compares these stamps with its own). SIGTERM / SIGINT:
DISCONNECT on every socket, exit 0. A broken message is logged to stderr and ignored.
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import os
import signal
import sys
import time

import numpy as np
import zmq
from rigfit_proto import framing
from rigfit_proto.messages import Disconnect, Heartbeat, ImageMeta, Ready, RenderReply, RenderRequest, RigRef, Status
from rigfit_proto.pose import Pose

FAKE_RIG = hashlib.sha256(b"rigfit fake rig").hexdigest()  # what the fakes say they hold
IMAGE = np.zeros((8, 8, 3), np.uint8)
META = ImageMeta(shape=IMAGE.shape)
SMALL_POSE = Pose.model_validate({"bones": {"jaw": {"location": [0.0, 0.0, 0.001]}}})


class FakePool:
    def __init__(self, address: str, n: int, *, delay_s: float = 0.0, heartbeat_s: float = 1.0,
                 rig: str = FAKE_RIG, events: bool = False):
        self.address, self.delay_s, self.heartbeat_s, self.rig, self.events = address, delay_s, heartbeat_s, rig, events
        self.ctx = zmq.Context()
        self.pid = os.getpid()
        self.socks = []
        for i in range(n):
            s = self.ctx.socket(zmq.DEALER)
            s.linger = 0
            s.rcvhwm = s.sndhwm = 100_000
            s.connect(address)
            self.socks.append(s)
        self.index = {s: i for i, s in enumerate(self.socks)}
        self.beats = [framing.encode(Heartbeat(worker_id=self._wid(i))) for i in range(n)]
        self.due: dict[int, tuple[float, str, int]] = {}  # socket -> (reply at, request id, poses)
        self.stopped = False

    def _wid(self, i: int) -> str:
        return f"fake-{self.pid}-{i}"

    def _event(self, kind: str, i: int, request_id: str | None = None) -> None:
        if self.events:
            print(f"{time.monotonic():.6f} {kind} {self.pid} {i} {request_id or '-'}", flush=True)

    def _ready(self, i: int) -> None:
        self.socks[i].send_multipart(framing.encode(Ready(worker_id=self._wid(i), rigs=[self.rig], current=self.rig,
                                                          pid=self.pid)))
        self._event("ready", i)

    def _reply(self, i: int, request_id: str, poses: int) -> None:
        header = RenderReply(request_id=request_id, images=[META] * poses)
        self.socks[i].send_multipart(framing.encode(header, [IMAGE] * poses), copy=False)
        self._event("reply", i, request_id)

    def _handle(self, i: int, frames) -> None:
        try:
            raw = framing.peek(frames)
        except framing.ProtocolError as e:
            print(f"fake_pool: ignored a broken message on socket {i}: {e.message}", file=sys.stderr)
            return
        kind = raw["type"]
        if kind == "request":
            request_id, poses = raw.get("request_id"), raw.get("poses")
            if not isinstance(request_id, str) or not isinstance(poses, list) or not poses:
                print(f"fake_pool: ignored a request without request_id / poses on socket {i}", file=sys.stderr)
                return
            self._event("start", i, request_id)
            if self.delay_s <= 0:
                self._reply(i, request_id, len(poses))
            else:
                self.due[i] = (time.monotonic() + self.delay_s * len(poses), request_id, len(poses))
        elif kind == "disconnect":
            self.due.pop(i, None)
            self._ready(i)

    def run(self) -> None:
        for i in range(len(self.socks)):
            self._ready(i)
        poller = zmq.Poller()
        for s in self.socks:
            poller.register(s, zmq.POLLIN)
        beat_at = time.monotonic() + self.heartbeat_s
        while not self.stopped:
            wake = min([beat_at, *(d[0] for d in self.due.values())])
            for sock, _ in poller.poll(max(0, min(100, int(1000 * (wake - time.monotonic())) + 1))):
                i = self.index[sock]
                for _ in range(1000):  # drain this socket, then the next
                    try:
                        frames = sock.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self._handle(i, frames)
            now = time.monotonic()
            for i in [i for i, d in self.due.items() if d[0] <= now]:
                _, request_id, poses = self.due.pop(i)
                self._reply(i, request_id, poses)
            if now >= beat_at:
                for s, hb in zip(self.socks, self.beats):
                    s.send_multipart(hb)
                beat_at = now + self.heartbeat_s
        bye = framing.encode(Disconnect(reason=f"fake pool {self.pid} stopping"))
        for s in self.socks:
            s.send_multipart(bye)
            s.close(linger=200)
        self.ctx.term()


class RawClient:
    """A DEALER client without RenderPool: its 1-pose REQUEST is framing.encode'd once and only the
    request_id (16 digits) changes in the JSON bytes; replies are read with framing.peek (no pydantic).
    With no address it binds a loopback port instead, for a fake to connect to (the direct path)."""

    def __init__(self, ctx: zmq.Context, address: str | None = None):
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.linger, self.sock.sndhwm, self.sock.rcvhwm = 0, 100_000, 100_000
        if address:
            self.sock.connect(address)
        else:
            self.sock.bind("tcp://127.0.0.1:*")
        self.address = address or self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        mark = "R" * 16
        hdr = framing.encode(RenderRequest(request_id=mark, rig=RigRef(sha256=FAKE_RIG), poses=[SMALL_POSE]))[0]
        self.pre, self.post = hdr.split(mark.encode())
        self.ids = itertools.count()

    def send(self, header: RenderRequest | None = None) -> str:
        """Send the pre-encoded request (or `header` with a fresh request_id); returns the request_id."""
        rid = f"{next(self.ids):016d}"
        if header is None:
            self.sock.send(self.pre + rid.encode() + self.post)
        else:
            self.sock.send_multipart(framing.encode(header.model_copy(update={"request_id": rid})))
        return rid

    def recv(self, timeout_s: float) -> dict:
        if not self.sock.poll(int(1000 * timeout_s)):
            raise TimeoutError(f"no message in {timeout_s:.1f} s")
        return framing.peek(self.sock.recv_multipart())

    def answer(self, rid: str, timeout_s: float = 10.0) -> dict:
        """The REPLY to request `rid` (skipping READY / HEARTBEAT / other answers); raises on an ERROR."""
        deadline = time.monotonic() + timeout_s
        while (h := self.recv(max(0.001, deadline - time.monotonic()))).get("request_id") != rid:
            pass
        if h["type"] != "reply":
            raise RuntimeError(f"{h['type']} {h.get('code')}: {h.get('message')}")
        return h

    def status(self, timeout_s: float = 5.0) -> dict:
        self.sock.send_multipart(framing.encode(Status()))
        deadline = time.monotonic() + timeout_s
        while (h := self.recv(max(0.001, deadline - time.monotonic())))["type"] != "status":
            pass
        return h

    def round_trips(self, n: int) -> list[float]:
        """n round trips, one request in flight: seconds each."""
        lat = []
        for _ in range(n):
            t = time.perf_counter()
            self.answer(self.send())
            lat.append(time.perf_counter() - t)
        return lat

    def blast(self, total: int, window: int) -> int:
        """`total` requests, up to `window` in flight; returns the replies counted (== total)."""
        sent = done = 0
        while done < total:
            while sent < total and sent - done < window:
                self.send()
                sent += 1
            if not self.sock.poll(10_000):
                raise TimeoutError(f"{sent - done} batches unanswered for 10 s")
            while True:
                try:
                    h = framing.peek(self.sock.recv_multipart(zmq.NOBLOCK))
                except zmq.Again:
                    break
                if h["type"] == "reply":
                    done += 1
                elif h["type"] == "error":
                    raise RuntimeError(f"error {h.get('code')}: {h.get('message')}")
        return done


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("address")
    ap.add_argument("--n", type=int, default=16, help="sockets (fake workers) in this process")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds per pose before the REPLY")
    ap.add_argument("--heartbeat", type=float, default=1.0, metavar="S")
    ap.add_argument("--rig", default=FAKE_RIG, help="the rig sha256 the fakes announce in READY")
    ap.add_argument("--events", action="store_true", help="print ready/start/reply events to stdout")
    a = ap.parse_args(argv)
    if a.n < 1 or a.heartbeat <= 0 or a.delay < 0:
        ap.error("need --n >= 1, --heartbeat > 0, --delay >= 0")
    pool = FakePool(a.address, a.n, delay_s=a.delay, heartbeat_s=a.heartbeat, rig=a.rig, events=a.events)

    def _stop(*_):
        pool.stopped = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    pool.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
