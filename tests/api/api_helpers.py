"""Helpers shared by the gateway tests (tests/api is on sys.path when its test modules run)."""

from __future__ import annotations

import pytest

from rigfit_api.store import Store


class Clock:
    """A settable clock for Store(clock=...): leases expire when a test moves `t`."""

    def __init__(self, t: float = 1_000_000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def store(store_url, tmp_path, clock):
    s = Store.open(store_url, tmp_path, clock=clock)
    s.create_schema()
    yield s
    s.close()


def assert_error(resp, status: int, code: str | None, *needles: str) -> str:
    """The contract's error body {"error": {"code", "message"}} with this status (and code), no traceback,
    each needle in the message (case-insensitive); returns the message."""
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    if code is not None:
        assert body["error"]["code"] == code, body
    assert "Traceback" not in resp.text
    for needle in needles:
        assert needle.lower() in body["error"]["message"].lower(), body
    return body["error"]["message"]
