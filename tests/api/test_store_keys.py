"""Store: API keys (create / list / revoke / authenticate), on SQLite and PostgreSQL (`store_url`)."""

from __future__ import annotations

import hashlib
import threading

import pytest
from sqlalchemy import select

from rigfit_api.store import KeyExists, NotFound, Store
from rigfit_api.store.schema import api_keys


@pytest.fixture
def store(store_url, tmp_path):
    s = Store.open(store_url, tmp_path)
    s.create_schema()
    yield s
    s.close()


def test_create_authenticate_and_list(store):
    assert store.has_keys() is False
    assert store.list_keys() == []
    token = store.create_key("studio-1")
    assert token.startswith("rk_") and len(token) >= 40
    assert store.has_keys() is True
    [info] = store.list_keys()
    assert info.name == "studio-1" and info.prefix == token[:8] and not info.revoked
    assert store.authenticate(token) == info.id


def test_only_the_hash_is_stored(store):
    token = store.create_key("ci")
    with store._db.engine.connect() as conn:
        rows = [dict(r) for r in conn.execute(select(api_keys)).mappings()]
    assert len(rows) == 1
    assert rows[0]["hash"] == hashlib.sha256(token.encode()).hexdigest()
    assert all(token not in str(v) for v in rows[0].values()), "the token itself must never be stored"


def test_wrong_and_malformed_tokens_fail(store):
    token = store.create_key("a")
    assert store.authenticate(token + "x") is None
    assert store.authenticate(token[:-1]) is None
    assert store.authenticate("rk_" + "A" * 43) is None
    assert store.authenticate("") is None
    assert store.authenticate(hashlib.sha256(token.encode()).hexdigest()) is None  # the hash is no token
    assert store.authenticate(None) is None  # type: ignore[arg-type]


def test_revoked_key_fails_and_others_still_work(store):
    t1, t2 = store.create_key("one"), store.create_key("two")
    store.revoke_key("one")
    assert store.authenticate(t1) is None
    assert store.authenticate(t2) is not None
    info = {k.name: k for k in store.list_keys()}
    assert info["one"].revoked and info["one"].revoked_at is not None and not info["two"].revoked
    first = info["one"].revoked_at
    store.revoke_key("one")  # idempotent: the first revocation time stays
    assert {k.name: k for k in store.list_keys()}["one"].revoked_at == first
    assert store.has_keys() is True  # a store that had keys is not new, even if all are revoked
    with pytest.raises(NotFound):
        store.revoke_key("nobody")


def test_names_unique_and_checked(store):
    store.create_key("dup")
    with pytest.raises(KeyExists):
        store.create_key("dup")
    store.revoke_key("dup")
    with pytest.raises(KeyExists):  # revoked names stay taken
        store.create_key("dup")
    for bad in ["", "a" * 65, "has space", "slash/no", "é", "new\nline", "dup\n"]:
        with pytest.raises(ValueError):
            store.create_key(bad)
    store.create_key("a" * 64)
    store.create_key("Ci.bot-1_x")
    assert len(store.list_keys()) == 3


def test_concurrent_create_same_name_one_wins(store):
    results: list = []

    def go():
        try:
            results.append(store.create_key("race"))
        except KeyExists as e:
            results.append(e)

    threads = [threading.Thread(target=go) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    tokens = [r for r in results if isinstance(r, str)]
    assert len(results) == 6 and len(tokens) == 1
    assert store.authenticate(tokens[0]) is not None
