"""The job store is the FrameQueue the trainer daemon consumes (rigfit_trainer.daemon): same methods, same
parameters, and a claim carrying every field the daemon reads; checked on a real store."""

from __future__ import annotations

import inspect
import typing
import uuid

from rigfit_api.store import Store
from rigfit_trainer.daemon import FrameClaim, FrameQueue
from api_helpers import clock, store  # noqa: F401  (fixtures)

METHODS = ("claim", "renew", "complete", "fail", "release")


def test_the_store_has_every_method_with_the_protocols_parameters():
    assert issubclass(Store, FrameQueue)
    for name in METHODS:
        want = list(inspect.signature(getattr(FrameQueue, name)).parameters)
        got = list(inspect.signature(getattr(Store, name)).parameters)
        assert got == want, (name, got, want)


def test_a_claim_carries_what_the_daemon_reads(store):  # noqa: F811
    rig = store.add_rig("alice", uuid.uuid4().hex, "f" * 64, "rig.glb", {}, {})
    store.create_job("alice", uuid.uuid4().hex, rig.id, {"method": "cmaes"}, ["a.png", "b.png"])
    assert isinstance(store, FrameQueue)
    claim = store.claim("w1", 30.0)
    hints = typing.get_type_hints(FrameClaim)
    assert all(hasattr(claim, f) for f in hints), sorted(f for f in hints if not hasattr(claim, f))
    for field, kind in hints.items():
        if kind in (str, int, dict):
            assert isinstance(getattr(claim, field), kind), field
    assert claim.n == 0 and claim.prev_result is None and claim.options == {"method": "cmaes"}
    assert store.renew(claim, 30.0) and store.release(claim)
