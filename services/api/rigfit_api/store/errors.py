"""Typed store errors. The api's routes translate them into HTTP errors (docs/gateway.md, "Errors").

- `StoreError`: base of everything the store raises on purpose (a bad schema version, for instance).
- `NotFound`: the named thing does not exist (or belongs to another owner: the store never tells them apart).
- `Conflict`: the request contradicts the stored state (a duplicate id or rig, deleting a rig in use).
- `KeyExists`: an API key of that name exists already (a `Conflict`).

Invalid arguments (a bad key name, a negative page offset, an empty job) raise the builtin `ValueError`.
"""

from __future__ import annotations


class StoreError(Exception):
    """Base class of the store's own errors."""


class NotFound(StoreError):
    """The named row does not exist (or is not the caller's)."""


class Conflict(StoreError):
    """The operation contradicts what is stored."""


class KeyExists(Conflict):
    """An API key with that name exists already (revoked names stay taken)."""
