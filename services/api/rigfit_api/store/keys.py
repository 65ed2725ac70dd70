"""API keys.

Contract:
- A token is `rk_` + `secrets.token_urlsafe(32)`; it is returned once by `create_key` and never stored:
  the row holds sha256(token) as hex and `prefix`, the token's first 8 characters, for listings.
- Names are 1..64 characters of `[A-Za-z0-9_.-]` (else ValueError) and unique forever: a revoked key's
  name stays taken (KeyExists), so a listing never shows two keys of one name.
- `authenticate(token)` looks the hash up (indexed) and confirms it with `hmac.compare_digest`; revoked
  keys, unknown and malformed tokens give None. The owner id it returns is `api_keys.id`.
- `revoke_key` is idempotent on a revoked key (the first revocation time stays); an unknown name: NotFound.
- `has_keys` counts revoked keys too: a store that ever had a key is not "new" (no automatic first key).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import uuid

from sqlalchemy import Connection, func, insert, select, update

from .errors import KeyExists, NotFound
from .models import KeyInfo
from .schema import api_keys

TOKEN_PREFIX = "rk_"
NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_name(name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ValueError(f"invalid key name {name!r}: 1 to 64 characters of letters, digits, '_', '.', '-'")
    return name


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def create_key(conn: Connection, name: str, now: float, token: str) -> None:
    check_name(name)
    if conn.execute(select(api_keys.c.id).where(api_keys.c.name == name)).first() is not None:
        raise KeyExists(f"an API key named {name!r} exists already")
    conn.execute(insert(api_keys).values(id=uuid.uuid4().hex, name=name, prefix=token[:8],
                                         hash=token_hash(token), created_at=now, revoked_at=None))


def list_keys(conn: Connection) -> list[KeyInfo]:
    rows = conn.execute(select(api_keys).order_by(api_keys.c.created_at, api_keys.c.name)).mappings()
    return [KeyInfo.from_row(r) for r in rows]


def revoke_key(conn: Connection, name: str, now: float) -> None:
    row = conn.execute(select(api_keys.c.id, api_keys.c.revoked_at).where(api_keys.c.name == name)).first()
    if row is None:
        raise NotFound(f"no API key named {name!r}")
    if row.revoked_at is None:
        conn.execute(update(api_keys).where(api_keys.c.id == row.id).values(revoked_at=now))


def has_keys(conn: Connection) -> bool:
    return conn.execute(select(func.count()).select_from(api_keys)).scalar_one() > 0


def authenticate(conn: Connection, token: str) -> str | None:
    if not isinstance(token, str) or not token.startswith(TOKEN_PREFIX) or len(token) > 256:
        return None
    h = token_hash(token)
    row = conn.execute(select(api_keys.c.id, api_keys.c.hash, api_keys.c.revoked_at)
                       .where(api_keys.c.hash == h)).first()
    if row is None or row.revoked_at is not None or not hmac.compare_digest(row.hash, h):
        return None
    return row.id
