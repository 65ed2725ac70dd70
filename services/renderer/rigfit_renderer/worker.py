"""A render worker's loop (after the ZeroMQ guide's mdwrkapi.py, with Paranoid Pirate heartbeating).

Contract (rigfit.render/1, see rigfit_proto.protocol):
- A DEALER connects to the broker and sends READY {worker_id, rigs: engine.held_rigs(), pid}. Frames are
  [header, *buffers] with no delimiter frame.
- It then serves REQUESTs one at a time: engine.render(rig, poses) -> REPLY (image i renders pose i), or
  ERROR {code, message}. Every answer echoes the request_id (None if the request could not be read). A bad
  message never stops the worker: ProtocolError -> bad_request / version_mismatch, RenderError -> its code,
  RigImportError -> rig_load_failed, any other exception -> internal. One log line per refusal.
- It sends HEARTBEAT when it has sent nothing for heartbeat_s. Any message from the broker (HEARTBEAT
  included) proves it alive; after heartbeat_s * liveness of silence the worker closes the socket
  (linger 0), waits heartbeat_s * 1, 2, 4 ... 32 (reset when the broker is heard), opens a new socket and
  sends READY again. A DISCONNECT from the broker makes it reconnect at once.
- Requests are served synchronously (Blender is single-threaded); the engine calls `tick()` between
  poses, which sends a HEARTBEAT when one is due, so a busy worker stays visibly alive. Time spent
  rendering does not count as broker silence.
- Rigs: `RigCache.locate` finds a loadable folder (a shared path or the cache); otherwise the worker
  fetches the bundle from the broker chunk by chunk (RIG_FETCH -> RIG_CHUNK), verifies and caches it.
- run(stop_event) returns within ~0.1 s of stop_event being set (or between requests), after sending
  DISCONNECT. The sockets belong to the thread that calls run(); call close() from it or after run().
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import typing
import uuid
from pathlib import Path

import numpy as np
import zmq
from rigfit_proto import framing
from rigfit_proto.bundle import BundleError
from rigfit_proto.messages import (Disconnect, ErrorReply, Heartbeat, Ready, RenderReply, RenderRequest, RigChunk,
                                   RigFetch)
from rigfit_proto.pose import Pose
from rigfit_proto.protocol import BAD_REQUEST, INTERNAL, RIG_CORRUPT, RIG_LOAD_FAILED, RIG_NOT_FOUND

from .errors import RenderError, RigImportError
from .rig_cache import RigCache

log = logging.getLogger("rigfit.renderer.worker")

BACKOFF_MAX = 32    # reconnect delay is at most BACKOFF_MAX * heartbeat_s
LOAD_GRACE_S = 60.0  # announced before loading a rig (Blender blocks: no heartbeats meanwhile)
POLL_MAX_S = 0.1    # how often an idle worker looks at stop_event


class Engine(typing.Protocol):
    """What the worker renders with (the real one drives Blender)."""

    def current(self) -> str | None:
        """Bundle id of the rig loaded now, if any."""
        ...

    def render(self, folder: Path, rig_id: str, poses: list[Pose],
               tick: typing.Callable[[], None] | None = None) -> list[np.ndarray]:
        """One (H, W, 3) uint8 image per pose, in order; loads `folder` first unless rig_id is current. Calls
        tick() between poses. Raises RenderError for a request it cannot serve. The arrays are sent without
        copying: do not modify them afterwards."""
        ...


class Worker:
    """One render worker: connects to the broker at `connect` and serves requests until stopped."""

    def __init__(self, connect: str, engine: Engine, *, heartbeat_s: float = 1.0, liveness: int = 3,
                 worker_id: str | None = None, context: zmq.Context | None = None, cache: RigCache | None = None,
                 security=None):
        if heartbeat_s <= 0 or liveness < 1:
            raise ValueError(f"need heartbeat_s > 0 and liveness >= 1, got {heartbeat_s}, {liveness}")
        self.connect, self.engine = connect, engine
        self.heartbeat_s, self.liveness = heartbeat_s, liveness
        self.worker_id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self._ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._heartbeat_at = self._expires_at = 0.0  # time.monotonic() deadlines
        self._backoff = 1
        self.cache = cache or RigCache()
        self.security = security  # rigfit_proto.curve.ClientSecurity or None (plain TCP)

    def run(self, stop_event: threading.Event | None = None) -> None:
        """Serve until stop_event is set; then send DISCONNECT and close the socket."""
        stop = stop_event or threading.Event()
        self._reconnect()
        try:
            while not stop.is_set():
                wait_s = min(self._heartbeat_at, self._expires_at) - time.monotonic()
                if self._sock.poll(1000 * min(POLL_MAX_S, max(0.0, wait_s)), zmq.POLLIN):
                    self._handle(self._sock.recv_multipart(copy=False))
                    self._expires_at = time.monotonic() + self.heartbeat_s * self.liveness
                    self._backoff = 1
                elif time.monotonic() >= self._expires_at:
                    delay = self.heartbeat_s * self._backoff
                    log.warning("broker %s silent for %.2f s: reconnecting in %.2f s", self.connect,
                                self.heartbeat_s * self.liveness, delay)
                    if stop.wait(delay):
                        break
                    self._backoff = min(2 * self._backoff, BACKOFF_MAX)
                    self._reconnect()
                if time.monotonic() >= self._heartbeat_at:
                    self._send(Heartbeat(worker_id=self.worker_id))
            self._send(Disconnect(reason=f"worker {self.worker_id} stopping"))
            self._sock.close(linger=int(1000 * min(self.heartbeat_s, 0.5)))  # let DISCONNECT go out
            self._sock = None
        finally:
            self.close()

    def close(self) -> None:
        """Close the socket (linger 0). Idempotent; the context is left to its owner."""
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def _reconnect(self) -> None:
        self.close()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.linger = 0
        if self.security is not None:
            self.security.apply(self._sock)
        self._sock.connect(self.connect)
        self._send(Ready(worker_id=self.worker_id, rigs=self.cache.held(), current=self.engine.current(),
                         pid=os.getpid()))
        self._expires_at = time.monotonic() + self.heartbeat_s * self.liveness
        log.info("worker %s connected to %s", self.worker_id, self.connect)

    def _send(self, header, buffers=()) -> None:
        try:
            self._sock.send_multipart(framing.encode(header, buffers), flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            log.warning("send queue to %s full: dropped %s", self.connect, header.type)
        self._heartbeat_at = time.monotonic() + self.heartbeat_s

    def _refuse(self, request_id: str | None, code: str, message: str) -> None:
        log.warning("refused request %s: %s: %s", request_id, code, message)
        self._send(ErrorReply(request_id=request_id, code=code, message=message))

    def _handle(self, frames: list[zmq.Frame]) -> None:
        try:
            header, _ = framing.decode(frames)
        except framing.ProtocolError as exc:
            return self._refuse(exc.request_id, exc.code, exc.message)
        if isinstance(header, Heartbeat):
            return
        if isinstance(header, Disconnect):
            log.info("broker %s disconnected us (%s): reconnecting", self.connect, header.reason)
            return self._reconnect()
        if isinstance(header, ErrorReply):  # never answer an ERROR: no ping-pong
            log.warning("broker reported %s for request %s: %s", header.code, header.request_id, header.message)
            return
        if not isinstance(header, RenderRequest):
            return self._refuse(getattr(header, "request_id", None), BAD_REQUEST,
                                f"a worker does not accept {header.type} messages")
        try:
            folder = self.cache.locate(header.rig.sha256, header.rig.path) or self._fetch(header.rig.sha256)
            if self.engine.current() != header.rig.sha256:
                self._send(Heartbeat(worker_id=self.worker_id, grace_s=LOAD_GRACE_S))
            images = list(self.engine.render(folder, header.rig.sha256, list(header.poses), tick=self.tick))
            if len(images) != len(header.poses):
                raise RuntimeError(f"engine returned {len(images)} images for {len(header.poses)} poses")
            metas, buffers = framing.images_to_frames(images)
        except RenderError as exc:
            return self._refuse(header.request_id, exc.code, exc.message)
        except BundleError as exc:
            return self._refuse(header.request_id, RIG_CORRUPT, str(exc))
        except RigImportError as exc:
            return self._refuse(header.request_id, RIG_LOAD_FAILED, str(exc))
        except Exception as exc:  # a bug in the engine: report it and keep serving
            log.debug("engine failed on request %s", header.request_id, exc_info=True)
            return self._refuse(header.request_id, INTERNAL, f"{type(exc).__name__}: {exc}")
        self._send(RenderReply(request_id=header.request_id, images=metas), buffers)

    def tick(self) -> None:
        """Send a HEARTBEAT if one is due (called by the engine between poses, and while fetching)."""
        if time.monotonic() >= self._heartbeat_at:
            self._send(Heartbeat(worker_id=self.worker_id))

    def _fetch(self, rig_id: str) -> Path:
        """Get bundle `rig_id` from the broker in chunks, verify it and cache it. Raises RenderError."""
        parts: list[bytes] = []
        offset, total = 0, None
        deadline_s = self.heartbeat_s * self.liveness * 2
        while total is None or offset < total:
            self._send(RigFetch(rig=rig_id, offset=offset))
            waited = time.monotonic()
            while True:
                self.tick()
                if not self._sock.poll(int(1000 * min(self.heartbeat_s, 0.1))):
                    if time.monotonic() - waited > deadline_s:
                        raise RenderError(RIG_NOT_FOUND, f"broker sent no part of rig {rig_id[:12]} in {deadline_s:.1f} s")
                    continue
                try:
                    header, buffers = framing.decode(self._sock.recv_multipart(copy=False))
                except framing.ProtocolError as exc:
                    log.warning("ignored a malformed message while fetching a rig: %s", exc.message)
                    continue
                self._expires_at = time.monotonic() + self.heartbeat_s * self.liveness
                if isinstance(header, RigChunk) and header.rig == rig_id and header.offset == offset:
                    parts.append(bytes(buffers[0]))
                    offset, total = offset + header.size, header.total
                    if header.size == 0 and offset < total:
                        raise RenderError(RIG_NOT_FOUND, f"broker sent an empty chunk of rig {rig_id[:12]}")
                    break
                if isinstance(header, ErrorReply):
                    raise RenderError(header.code, f"cannot fetch rig {rig_id[:12]} from the broker: {header.message}")
        log.info("fetched rig %s (%d bytes) from %s", rig_id[:12], total, self.connect)
        return self.cache.store(rig_id, b"".join(parts))
