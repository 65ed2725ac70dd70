"""The render broker: one ROUTER between clients and render workers (ZeroMQ guide's load-balancing
broker with Paranoid Pirate heartbeats). Pure Python + pyzmq: no bpy.

Contract (rigfit.render/1, see rigfit_proto.protocol):
- Workers announce READY (with the rigs they hold); the broker never trusts them to stay alive: a worker
  silent for heartbeat_s * liveness is dead, and the batch it had in flight goes back to the FRONT of its
  client's queue. A batch that was in flight on POISON_DEATHS workers that died fails with ERROR poison.
- Clients send REQUESTs; each is answered exactly once with the worker's REPLY/ERROR (forwarded
  unchanged), or by the broker: BUSY (queue full, retry_after_s), RIG_NOT_FOUND, POISON, BAD_REQUEST. A
  request id the broker already holds for that client is not queued twice (a client's retry).
- Routing: per-client queues served round robin; a batch goes to an idle worker whose loaded rig is the
  batch's, else one that has it cached, else the least recently used idle worker (which fetches it).
- Rigs: clients upload bundles with RIG_PUT (or name a registration folder this machine can read);
  workers fetch them with RIG_FETCH. The broker only routes those messages: the bundles (verified
  against their id, kept in memory, LRU) are rigfit_renderer.rig_store's.
- Peers speaking another protocol version are refused with ERROR version_mismatch and a log line.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass

import zmq

from rigfit_proto import framing
from rigfit_proto import protocol as P
from rigfit_proto.messages import Disconnect, ErrorReply, Heartbeat, Ready, RigAck, RigChunk, Status

from .rig_store import MAX_BUNDLE, RigPutError, RigStore  # noqa: F401  (MAX_BUNDLE: importable from here too)

log = logging.getLogger("rigfit.broker")
POISON_DEATHS = 2


@dataclass(eq=False)  # identity: a queue lookup must not compare fields
class Task:
    client: bytes
    request_id: str
    rig: str
    path: str | None
    frames: list[bytes]  # the client's REQUEST as received, forwarded unchanged (to every attempt)
    deaths: int = 0


@dataclass
class WorkerInfo:
    rid: bytes
    worker_id: str
    pid: int
    rigs: set[str]
    current: str | None
    expires_at: float
    task: Task | None = None
    used_at: float = 0.0


class Broker:
    def __init__(self, bind: str, *, heartbeat_s: float = 1.0, liveness: int = 3, max_queue: int = 1024,
                 security=None, context: zmq.Context | None = None, rig_store_bytes: int = 4 << 30):
        self.bind, self.heartbeat_s, self.liveness, self.max_queue = bind, heartbeat_s, liveness, max_queue
        self._ctx = context or zmq.Context.instance()
        self._auth = security.start_authenticator(self._ctx) if security is not None else None
        self.sock = self._ctx.socket(zmq.ROUTER)
        self.sock.linger = 0
        self.sock.router_handover = False
        if security is not None:
            security.apply(self.sock)
        self.sock.bind(bind)
        self.address = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.workers: dict[bytes, WorkerInfo] = {}
        self.queues: collections.OrderedDict[bytes, collections.deque[Task]] = collections.OrderedDict()
        self.pending: dict[tuple[bytes, str], Task] = {}  # queued or in flight, by (client, request_id)
        self.orphans: dict[bytes, Task] = {}  # worker declared dead -> the task it had (a late reply still counts)
        self.store = RigStore(rig_store_bytes)
        self._heartbeat_at = 0.0
        self.stats = collections.Counter()

    # -- loop -----------------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None) -> None:
        stop = stop_event or threading.Event()
        log.info("broker listening on %s", self.address)
        while not stop.is_set():
            wait = max(0.0, min(self._heartbeat_at - time.monotonic(), 0.1))
            if self.sock.poll(int(1000 * wait) + 1):
                for _ in range(1000):  # drain what is there, then look after heartbeats
                    try:
                        rid, *frames = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    self._handle(rid.bytes, frames)
                    self._dispatch()
            now = time.monotonic()
            if now >= self._heartbeat_at:
                hb = framing.encode(Heartbeat(worker_id="broker"))
                for w in self.workers.values():
                    self.sock.send_multipart([w.rid, *hb])
                self._heartbeat_at = now + self.heartbeat_s
                self._purge(now)
                self._dispatch()
        for w in list(self.workers.values()):
            self.sock.send_multipart([w.rid, *framing.encode(Disconnect(reason="broker stopping"))])

    def close(self) -> None:
        self.sock.close(linger=0)
        if self._auth is not None:
            self._auth.stop()

    def status(self) -> Status:
        return Status(workers=len(self.workers), idle=sum(w.task is None for w in self.workers.values()),
                      queued=sum(map(len, self.queues.values())),
                      inflight=sum(w.task is not None for w in self.workers.values()), rigs=self.store.rigs(),
                      busy_pids=[w.pid for w in self.workers.values() if w.task is not None])

    # -- messages -------------------------------------------------------------------------------
    def _send(self, rid: bytes, header, buffers=()) -> None:
        self.sock.send_multipart([rid, *framing.encode(header, buffers)], copy=False)

    def _error(self, rid: bytes, request_id: str | None, code: str, message: str, **extra) -> None:
        self._send(rid, ErrorReply(request_id=request_id, code=code, message=message, **extra))

    def _handle(self, rid: bytes, frames: list) -> None:
        try:
            raw = framing.peek(frames)
        except framing.ProtocolVersionError as e:
            log.warning("refused peer %s: it speaks %s, this broker %s", rid.hex(), e.peer_version, P.PROTOCOL)
            return self._error(rid, e.request_id, e.code, e.message)
        except framing.ProtocolError as e:
            log.warning("refused a malformed message from %s: %s", rid.hex(), e.message)
            return self._error(rid, e.request_id, e.code, e.message)
        kind = raw["type"]
        worker = self.workers.get(rid)
        if worker is not None:
            worker.expires_at = time.monotonic() + self.heartbeat_s * self.liveness
        handler = getattr(self, f"_on_{kind}", None)
        if handler is None:
            return self._error(rid, raw.get("request_id"), P.BAD_REQUEST, f"the broker does not accept {kind}")
        try:
            handler(rid, worker, raw, frames)
        except framing.ProtocolError as e:
            log.warning("refused %s from %s: %s", kind, rid.hex(), e.message)
            self._error(rid, e.request_id, e.code, e.message)

    def _on_ready(self, rid, worker, raw, frames) -> None:
        msg, _ = framing.decode(frames)
        assert isinstance(msg, Ready)
        if worker is not None:
            self._lost(worker, "sent READY again")
        self.workers[rid] = WorkerInfo(rid, msg.worker_id, msg.pid, set(msg.rigs), msg.current,
                                       time.monotonic() + self.heartbeat_s * self.liveness)
        log.info("worker %s (pid %d) ready, holding %d rig(s)", msg.worker_id, msg.pid, len(msg.rigs))

    def _on_heartbeat(self, rid, worker, raw, frames) -> None:
        if worker is None:  # from before a broker restart, or declared dead: make it announce itself
            self._send(rid, Disconnect(reason="unknown worker: send READY"))
            return
        grace = raw.get("grace_s")
        if isinstance(grace, (int, float)) and 0 < grace <= 600:  # it is about to block (loading a rig)
            worker.expires_at = max(worker.expires_at, time.monotonic() + grace)

    def _on_disconnect(self, rid, worker, raw, frames) -> None:
        if worker is not None:
            self._lost(worker, "disconnected", died=False)

    def _on_reply(self, rid, worker, raw, frames) -> None:
        request_id = raw.get("request_id")
        if worker is None:  # declared dead, yet it answered: the answer still counts if nobody else's came first
            task = self.orphans.pop(rid, None)
            self._send(rid, Disconnect(reason="unknown worker: send READY"))
        else:
            task = worker.task
            if task is not None and task.request_id == request_id:
                worker.task, worker.current, worker.used_at = None, task.rig, time.monotonic()
                worker.rigs.add(task.rig)
        if task is None or request_id != task.request_id:
            log.warning("dropped a %s (request %s) from %s: not the batch it has in flight", raw["type"],
                        request_id, rid.hex())
            return
        if self.pending.pop((task.client, task.request_id), None) is None:
            return  # already answered (a late reply from a worker declared dead)
        queue = self.queues.get(task.client) if worker is None else None  # only an orphan's task may be queued
        if queue and task in queue:
            queue.remove(task)
        self.stats[raw["type"]] += 1
        self.sock.send_multipart([task.client, *frames], copy=False)

    _on_error = _on_reply

    def _on_request(self, rid, worker, raw, frames) -> None:
        rig, request_id, poses = raw.get("rig"), raw.get("request_id"), raw.get("poses")
        if not isinstance(request_id, str) or not request_id or not isinstance(rig, dict) or \
                not isinstance(rig.get("sha256"), str) or len(rig["sha256"]) != 64 or \
                not isinstance(poses, list) or not 1 <= len(poses) <= P.MAX_POSES:
            return self._error(rid, request_id if isinstance(request_id, str) else None, P.BAD_REQUEST,
                               f"a request needs request_id, rig.sha256 and 1..{P.MAX_POSES} poses")
        if (rid, request_id) in self.pending:
            return  # the client's retry of a batch still queued or in flight
        sha, path = rig["sha256"], rig.get("path")
        if self.store.get(sha) is None and not any(sha in w.rigs for w in self.workers.values()) \
                and not self.store.from_path(sha, path):
            return self._error(rid, request_id, P.RIG_NOT_FOUND,
                               f"the broker does not hold rig {sha[:12]}: upload it (RIG_PUT) and retry")
        queued = sum(map(len, self.queues.values()))
        if queued >= self.max_queue:
            self.stats["busy"] += 1
            return self._error(rid, request_id, P.BUSY, f"queue full ({queued} batches): back off and retry",
                               retry_after_s=round(max(0.05, self.heartbeat_s / 4), 3))
        task = Task(rid, request_id, sha, path, [f.bytes for f in frames])
        self.pending[(rid, request_id)] = task
        self.queues.setdefault(rid, collections.deque()).append(task)

    def _on_rig_fetch(self, rid, worker, raw, frames) -> None:
        msg, _ = framing.decode(frames)
        self.stats["rig_fetch"] += 1
        got = self.store.chunk(msg.rig, msg.offset, msg.size)
        if got is None:
            return self._error(rid, None, P.RIG_NOT_FOUND, f"the broker does not hold rig {msg.rig[:12]}")
        chunk, total = got
        self._send(rid, RigChunk(rig=msg.rig, offset=msg.offset, size=len(chunk), total=total), [chunk])

    def _on_rig_put(self, rid, worker, raw, frames) -> None:
        msg, buffers = framing.decode(frames)
        try:
            received, complete = self.store.put(rid, msg.rig, msg.offset, msg.size, msg.total,
                                                buffers[0] if msg.size else b"")
        except RigPutError as e:
            return self._error(rid, None, e.code, e.message)
        self._send(rid, RigAck(rig=msg.rig, received=received, complete=complete))

    def _on_status(self, rid, worker, raw, frames) -> None:
        self._send(rid, self.status())

    # -- workers and routing ----------------------------------------------------------------------
    def _lost(self, worker: WorkerInfo, why: str, died: bool = True) -> None:
        self.workers.pop(worker.rid, None)
        task, worker.task = worker.task, None
        if task is None or (task.client, task.request_id) not in self.pending:
            log.warning("worker %s (pid %d) %s", worker.worker_id, worker.pid, why)
            return
        self.orphans[worker.rid] = task
        task.deaths += died
        if task.deaths >= POISON_DEATHS:
            del self.pending[(task.client, task.request_id)]
            log.error("batch %s was in flight on %d workers that died: failing it", task.request_id, task.deaths)
            return self._error(task.client, task.request_id, P.POISON,
                               f"batch {task.request_id} was in flight on {task.deaths} render workers that died "
                               f"(the last: {worker.worker_id}): not retried; check its poses")
        log.warning("worker %s (pid %d) %s with batch %s in flight: re-sending it", worker.worker_id,
                    worker.pid, why, task.request_id)
        self.stats["resent"] += 1
        self.queues.setdefault(task.client, collections.deque()).appendleft(task)

    def _purge(self, now: float) -> None:
        for w in [w for w in self.workers.values() if w.expires_at < now]:
            self._lost(w, f"silent for {self.heartbeat_s * self.liveness:.2f} s: presumed dead")
        if len(self.orphans) > 1024:
            for rid in list(self.orphans)[:512]:
                del self.orphans[rid]

    def _pick(self, rig: str) -> WorkerInfo | None:
        idle = [w for w in self.workers.values() if w.task is None]
        if not idle:
            return None
        return min(idle, key=lambda w: (w.current != rig, rig not in w.rigs, w.used_at))

    def _dispatch(self) -> None:
        while self.queues:
            client, queue = next(iter(self.queues.items()))
            if not queue:
                del self.queues[client]
                continue
            worker = self._pick(queue[0].rig)
            if worker is None:
                return
            task = queue.popleft()
            self.queues.move_to_end(client)  # round robin between clients
            worker.task, worker.used_at = task, time.monotonic()
            self.sock.send_multipart([worker.rid, *task.frames])


def serve(bind: str, *, curve_dir: str | None = None, heartbeat_s: float = 1.0, max_queue: int = 1024,
          stop_event: threading.Event | None = None) -> None:
    """Run a broker until stop_event (or Ctrl-C / SIGTERM when run from the CLI)."""
    from rigfit_proto.curve import require_curve

    broker = Broker(bind, heartbeat_s=heartbeat_s, max_queue=max_queue, security=require_curve(bind, curve_dir))
    try:
        broker.run(stop_event)
    finally:
        broker.close()


__all__ = ["Broker", "serve", "POISON_DEATHS"]
