"""The render-pool client (after the ZeroMQ guide's mdcliapi): rigs in, poses in, images out, in order.

    pool = RenderPool("tcp://127.0.0.1:5555")
    rig = pool.add_rig("reg/")                       # uploads the bundle unless the broker holds it
    images = pool.render(rig, poses)                 # [(H, W, 3) uint8] in pose order
    batches = pool.render_batches(rig, [p1, p2, ...])  # several batches in flight: every worker busy

Hidden here: request ids, the broker's BUSY back-off, re-sending after a timeout (a broker restart loses
what it held), re-uploading a rig the broker lost, and dropping duplicate replies, so each batch's images
come back exactly once. One RenderPool per thread (ZeroMQ sockets are not thread-safe).
"""

from __future__ import annotations

import itertools
import os
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import zmq

from . import framing
from . import protocol as P
from .bundle import pack
from .errors import RigfitError
from .messages import ErrorReply, RenderReply, RenderRequest, RigAck, RigPut, RigRef, Status
from .pose import Pose


class RenderPoolError(RigfitError):
    """A batch the pool refused (`code` from protocol.ERROR_CODES) or could not serve in time."""

    def __init__(self, code: str, message: str, batch: int | None = None):
        super().__init__(f"{code}: {message}")
        self.code, self.message, self.batch = code, message, batch


class RenderPool:
    def __init__(self, address: str, *, timeout_s: float = 60.0, retries: int = 3, window: int = 64,
                 security=None, context: zmq.Context | None = None):
        """timeout_s: how long one attempt of a batch may take before it is re-sent (retries times)."""
        self.address, self.timeout_s, self.retries, self.window = address, timeout_s, retries, window
        self._ctx = context or zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.linger = 0
        if security is not None:
            security.apply(self._sock)
        self._sock.connect(address)
        prefix = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._ids = (f"{prefix}-{i}" for i in itertools.count())
        self._bundles: dict[str, tuple[bytes, str]] = {}  # rig id -> (archive, folder)

    def close(self) -> None:
        self._sock.close(linger=0)

    def __enter__(self) -> "RenderPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- low level --------------------------------------------------------------------------------
    def _recv(self, timeout_s: float):
        """(header, buffers) of the next message within timeout_s, or None."""
        if not self._sock.poll(max(1, int(1000 * timeout_s))):
            return None
        return framing.decode(self._sock.recv_multipart(copy=False))

    def _ask(self, header, buffers=(), expect=(), timeout_s: float | None = None):
        """Send one control message and wait for its answer (skipping stale replies)."""
        self._sock.send_multipart(framing.encode(header, buffers), copy=False)
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while time.monotonic() < deadline:
            got = self._recv(deadline - time.monotonic())
            if got is None:
                break
            if isinstance(got[0], (*expect, ErrorReply)) and getattr(got[0], "request_id", None) is None:
                return got[0]
        raise RenderPoolError("timeout", f"no answer from the broker at {self.address} in "
                                         f"{timeout_s or self.timeout_s:.1f} s: is it running?")

    # -- rigs and status --------------------------------------------------------------------------
    def status(self, timeout_s: float = 5.0) -> Status:
        return self._ask(Status(), expect=(Status,), timeout_s=timeout_s)

    def add_rig(self, folder: str | Path) -> RigRef:
        """Name a registration folder's bundle and make sure the broker holds it (upload in chunks)."""
        rig_id, data = pack(folder)
        self._bundles[rig_id] = (data, str(Path(folder).resolve()))
        self._upload(rig_id)
        return RigRef(sha256=rig_id, path=str(Path(folder).resolve()))

    def _upload(self, rig_id: str) -> None:
        data, _ = self._bundles[rig_id]
        ack = self._ask(RigPut(rig=rig_id, offset=0, size=0, total=len(data)), [b""], expect=(RigAck,))
        offset = 0
        while not (isinstance(ack, RigAck) and ack.complete):
            if isinstance(ack, ErrorReply):
                raise RenderPoolError(ack.code, ack.message)
            chunk = data[offset:offset + P.CHUNK_SIZE]
            ack = self._ask(RigPut(rig=rig_id, offset=offset, size=len(chunk), total=len(data)), [chunk],
                            expect=(RigAck,))
            offset += len(chunk)

    # -- rendering --------------------------------------------------------------------------------
    def render(self, rig: RigRef, poses: Sequence[Pose]) -> list[np.ndarray]:
        return self.render_batches(rig, [poses])[0]

    def render_batches(self, rig: RigRef, batches: Sequence[Sequence[Pose]]) -> list[list[np.ndarray]]:
        """Render each batch (1..MAX_POSES poses); returns one list of images per batch, in order.

        Up to `window` batches are in flight at once. Raises RenderPoolError for a batch the pool refused
        (its `batch` is the index) or that timed out `retries` times.
        """
        results: list[list[np.ndarray] | None] = [None] * len(batches)
        todo = list(range(len(batches)))[::-1]  # stack: pop() gives the lowest index first
        live: dict[str, list] = {}  # request id -> [batch index, frames, attempts, deadline]
        waiting: list[tuple[float, str]] = []  # (send at, request id) after BUSY
        reuploaded = False
        while todo or live or waiting:
            now = time.monotonic()
            for at, rid in [w for w in waiting if w[0] <= now]:
                waiting.remove((at, rid))
                self._send_batch(live[rid])
            while todo and len(live) < self.window:
                i = todo.pop()
                msg = RenderRequest(request_id=next(self._ids), rig=rig, poses=list(batches[i]))
                live[msg.request_id] = [i, framing.encode(msg), 0, 0.0]
                self._send_batch(live[msg.request_id])
            held = {w[1] for w in waiting}
            next_deadline = min(min((e[3] for rid, e in live.items() if rid not in held), default=now + self.timeout_s),
                                min((w[0] for w in waiting), default=now + self.timeout_s))
            got = self._recv(max(0.001, next_deadline - time.monotonic()))
            if got is None:
                held = {w[1] for w in waiting}
                for rid, entry in live.items():
                    if entry[3] <= time.monotonic() and rid not in held:
                        if entry[2] > self.retries:
                            raise RenderPoolError("timeout", f"batch {entry[0]} got no answer in {entry[2]} "
                                                             f"tries of {self.timeout_s:.1f} s", entry[0])
                        self._send_batch(entry)  # lost (broker restart?): send again, same id
                continue
            header, buffers = got
            entry = live.get(getattr(header, "request_id", None) or "")
            if entry is None:
                continue  # a duplicate or stale answer
            if isinstance(header, RenderReply):
                results[entry[0]] = [img.copy() for img in framing.frames_to_images(header.images, buffers)]
                del live[header.request_id]
            elif isinstance(header, ErrorReply) and header.code == P.BUSY:
                waiting.append((time.monotonic() + (header.retry_after_s or 0.1), header.request_id))
            elif isinstance(header, ErrorReply) and header.code == P.RIG_NOT_FOUND and not reuploaded \
                    and rig.sha256 in self._bundles:
                reuploaded = True  # the broker restarted and lost the rig: upload once more
                self._upload(rig.sha256)
                self._send_batch(entry)
            elif isinstance(header, ErrorReply):
                raise RenderPoolError(header.code, header.message, entry[0])
        return results  # type: ignore[return-value]

    def _send_batch(self, entry: list) -> None:
        entry[2] += 1
        entry[3] = time.monotonic() + self.timeout_s
        self._sock.send_multipart(entry[1], copy=False)
