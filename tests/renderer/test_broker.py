"""The render broker with fake worker processes (real sockets, real protocol, short heartbeats)."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

import pytest
import zmq

from pool_helpers import fake_registration, fake_workers, free_port, running_broker, spawn_fake, wait_for
from rigfit_proto import framing
from rigfit_proto import protocol as P
from rigfit_proto.client import RenderPool, RenderPoolError
from rigfit_proto.messages import ErrorReply, Ready, RenderReply, RenderRequest, RigRef
from rigfit_proto.pose import Pose


def poses(n: int, a: float = 0.0, die: bool = False) -> list[Pose]:
    keys = {"Face/A": a, **({"die": 1.0} if die else {})}
    return [Pose(shape_keys=keys) for _ in range(n)]


def pids_of(images) -> set[int]:
    return {int(img[0, 0, 0]) for img in images}


def test_batches_come_back_in_order_from_two_workers(tmp_path):
    with running_broker() as broker, fake_workers(broker.address, 2, delay=0.01, tmp=tmp_path) as procs, \
            RenderPool(broker.address, timeout_s=10) as pool:
        wait_for(pool, workers=2)
        rig = pool.add_rig(fake_registration(tmp_path / "reg"))
        batches = [poses(3, a=i / 10) for i in range(10)]
        out = pool.render_batches(rig, batches)
        assert [len(b) for b in out] == [3] * 10
        assert [int(b[0][0, 0, 2]) for b in out] == [round(255 * i / 10) for i in range(10)]
        assert [int(img[0, 0, 1]) for img in out[4]] == [0, 1, 2]
        assert pids_of(i for b in out for i in b) == {p.pid % 251 for p in procs}  # both workers served


def test_sigkill_mid_batch_is_resent_and_answered_once(tmp_path):
    with running_broker() as broker, RenderPool(broker.address, timeout_s=20) as watcher:
        first = spawn_fake(broker.address, delay=0.05, cache=tmp_path / "c1")
        second = None
        try:
            wait_for(watcher, workers=1)
            result = {}

            def client():
                with RenderPool(broker.address, timeout_s=20) as pool:
                    rig = pool.add_rig(fake_registration(tmp_path / "reg"))
                    result["out"] = pool.render_batches(rig, [poses(40)])

            t = threading.Thread(target=client)
            t.start()
            wait_for(watcher, inflight=1)
            second = spawn_fake(broker.address, delay=0.0, cache=tmp_path / "c2")
            wait_for(watcher, workers=2)
            os.kill(first.pid, signal.SIGKILL)
            t.join(30)
            assert not t.is_alive()
            (images,) = result["out"]
            assert len(images) == 40 and pids_of(images) == {second.pid % 251}
            assert [int(i[0, 0, 1]) for i in images] == list(range(40))
            assert broker.stats["resent"] == 1 and broker.stats[P.REPLY] == 1
        finally:
            for p in (first, second):
                if p is not None and p.poll() is None:
                    p.kill()


def test_batch_that_kills_two_workers_fails_cleanly(tmp_path):
    # two deaths, each noticed after the heartbeat liveness, plus the resend: a loaded 2-core machine (CI
    # measured) can take over 20 s; the client's timeout must not win the race with the broker's verdict
    with running_broker() as broker, fake_workers(broker.address, 2, tmp=tmp_path) as procs, \
            RenderPool(broker.address, timeout_s=90) as pool:
        wait_for(pool, workers=2)
        rig = pool.add_rig(fake_registration(tmp_path / "reg"))
        with pytest.raises(RenderPoolError) as err:
            pool.render_batches(rig, [poses(1, die=True)])
        assert err.value.code == P.POISON and "2 render workers that died" in err.value.message
        assert all(p.wait(10) == 3 for p in procs)
        with fake_workers(broker.address, 1, tmp=tmp_path / "more"):
            wait_for(pool, workers=1)
            assert len(pool.render(rig, poses(2))) == 2  # the pool lives on


def test_queue_full_tells_the_client_to_back_off(tmp_path):
    with running_broker(max_queue=2) as broker, fake_workers(broker.address, 1, delay=0.05, tmp=tmp_path):
        with RenderPool(broker.address, timeout_s=10) as pool:
            wait_for(pool, workers=1)
            rig = pool.add_rig(fake_registration(tmp_path / "reg"))
        raw = zmq.Context.instance().socket(zmq.DEALER)
        raw.linger = 0
        raw.connect(broker.address)
        try:
            for i in range(8):
                raw.send_multipart(framing.encode(RenderRequest(request_id=f"q{i}", rig=rig, poses=poses(1))))
            answers = {}
            deadline = time.monotonic() + 10
            while len(answers) < 8 and time.monotonic() < deadline:
                if raw.poll(200):
                    header, _ = framing.decode(raw.recv_multipart())
                    assert header.request_id not in answers, "answered twice"
                    answers[header.request_id] = header
            assert len(answers) == 8  # every request answered: nothing dropped silently
            busy = [h for h in answers.values() if isinstance(h, ErrorReply)]
            done = [h for h in answers.values() if isinstance(h, RenderReply)]
            assert busy and done and len(busy) + len(done) == 8
            assert all(h.code == P.BUSY and h.retry_after_s > 0 for h in busy)
        finally:
            raw.close()
        with RenderPool(broker.address, timeout_s=10) as pool:  # the client API backs off and gets everything
            out = pool.render_batches(rig, [poses(1, a=i / 20) for i in range(20)])
            assert [int(b[0][0, 0, 2]) for b in out] == [round(255 * i / 20) for i in range(20)]
        assert broker.stats["busy"] > len(busy)


def test_broker_restart_workers_and_clients_reconnect(tmp_path):
    bind = f"tcp://127.0.0.1:{free_port()}"
    reg = fake_registration(tmp_path / "reg")
    with fake_workers(bind, 1, tmp=tmp_path) as _, RenderPool(bind, timeout_s=2, retries=5) as pool:
        with running_broker(bind):
            wait_for(pool, workers=1)
            rig = pool.add_rig(reg)
            assert len(pool.render(rig, poses(2))) == 2
        time.sleep(0.5)  # the broker is gone: the worker notices the silence
        with running_broker(bind) as again:
            wait_for(pool, workers=1, timeout_s=30)  # the worker came back on its own
            assert not again.store.bundles  # the new broker lost the rig: the client re-uploads it
            assert len(pool.render(rig, poses(3))) == 3


def test_unknown_rig_is_refused_and_other_versions_are_logged(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="rigfit.broker")
    with running_broker() as broker, RenderPool(broker.address, timeout_s=5) as pool:
        with pytest.raises(RenderPoolError) as err:
            pool.render(RigRef(sha256="e" * 64), poses(1))
        assert err.value.code == P.RIG_NOT_FOUND
        old = zmq.Context.instance().socket(zmq.DEALER)
        old.linger = 0
        old.connect(broker.address)
        try:
            header = Ready(worker_id="old", pid=1).model_dump()
            header["v"] = "rigfit.render/0"
            old.send_json(header)
            assert old.poll(3000)
            reply, _ = framing.decode(old.recv_multipart())
            assert isinstance(reply, ErrorReply) and reply.code == P.VERSION_MISMATCH
            assert "rigfit.render/0" in reply.message and P.PROTOCOL in reply.message
        finally:
            old.close()
        assert pool.status().workers == 0
        assert any("speaks rigfit.render/0" in r.getMessage() for r in caplog.records)


def test_clients_share_the_pool_fairly(tmp_path):
    """A client with 2 batches is not stuck behind another's 30: queues are served round robin."""
    with running_broker() as broker, fake_workers(broker.address, 1, delay=0.02, tmp=tmp_path):
        reg = fake_registration(tmp_path / "reg")
        done = {}

        def run(name, n):
            with RenderPool(broker.address, timeout_s=20) as pool:
                rig = pool.add_rig(reg)
                pool.render_batches(rig, [poses(1) for _ in range(n)])
                done[name] = time.monotonic()

        with RenderPool(broker.address) as pool:
            wait_for(pool, workers=1)
        big = threading.Thread(target=run, args=("big", 30))
        big.start()
        time.sleep(0.1)
        small = threading.Thread(target=run, args=("small", 2))
        small.start()
        big.join(30)
        small.join(30)
        assert done["small"] < done["big"]
