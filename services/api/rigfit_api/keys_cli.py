"""`rigfit keys create NAME | list | revoke NAME [--data DIR | --database URL]` (docs/contract.md command line).

`create` prints the new key alone on stdout (so `KEY=$(rigfit keys create ci)` works): only its sha256 is
stored, so it is shown this once. `list` prints a table (name, prefix, created, revoked; times in UTC).
Also `open_store()`: how every CLI verb (keys, api, trainer, up) opens the store, with one-line errors.
"""

from __future__ import annotations

import logging
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from rigfit_proto.errors import RigfitError

log = logging.getLogger("rigfit.cli")
DB_FILE = "rigfit.db"


def describe(database: str | None, data: str | Path) -> str:
    """The store's location for messages, without a password."""
    if not database:
        return str(Path(data) / DB_FILE)
    try:
        from sqlalchemy.engine import make_url

        return make_url(database).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - an unparsable URL: say so without echoing it whole
        return database.split("@")[-1]


def _first_line(e: BaseException) -> str:
    text = str(getattr(e, "orig", None) or e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def open_store(database: str | None, data: str | Path, *, must_exist: bool = False, tries: int = 1,
               retry_s: float = 2.0):
    """Store.open + create_schema; RigfitError (one line) when the store cannot be used.

    must_exist: for SQLite, refuse a DATA without rigfit.db (a typo in --data must not make a new empty store).
    tries: attempts at connecting (a PostgreSQL server that is still starting; two processes creating the
    schema at once).
    """
    from sqlalchemy.exc import ArgumentError, SQLAlchemyError

    from .store import Store

    data = Path(data)
    if not database:
        if must_exist and not (data / DB_FILE).is_file():
            raise RigfitError(f"no rigfit store in {data} ({DB_FILE} is missing): pass the --data DIR that "
                              "`rigfit up` or the gateway uses, or --database URL")
        data.mkdir(parents=True, exist_ok=True)
    for attempt in range(1, tries + 1):
        store = None
        try:
            store = Store.open(database, data)
            store.create_schema()
            return store
        except (ArgumentError, ModuleNotFoundError, ValueError) as e:  # a malformed URL or unknown dialect
            why = type(e).__name__ if "@" in (database or "") else _first_line(e)  # never echo a password
            raise RigfitError(f"--database {describe(database, data)}: not a usable store ({why}); use "
                              "sqlite:///PATH or postgresql://USER:PASSWORD@HOST/DB") from None
        except (SQLAlchemyError, OSError) as e:
            if store is not None:
                try:
                    store.close()
                except Exception:  # noqa: BLE001 - already failing
                    pass
            if attempt >= tries:
                raise RigfitError(f"cannot use the store at {describe(database, data)}: {_first_line(e)}") from None
            log.warning("store at %s not ready (%s): trying again in %.0f s", describe(database, data),
                        _first_line(e), retry_s)
            time.sleep(retry_s)
    raise AssertionError("unreachable")


def _when(t: float | None) -> str:
    if t is None:
        return "-"
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%d %H:%M:%SZ")


def _check_name(action: str, name: str | None) -> str:
    """Present; its characters are the store's to check (ValueError, printed as one line)."""
    if not name:
        raise RigfitError(f"`rigfit keys {action}` needs the key's NAME")
    return name


def run_keys(action: str, name: str | None, *, data: str | Path, database: str | None) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from .store.errors import KeyExists, NotFound

    if action == "list" and name:
        raise RigfitError(f"`rigfit keys list` takes no NAME (got {name!r})")
    if action != "list":
        _check_name(action, name)
    store = open_store(database, data, must_exist=action != "create")
    try:
        if action == "create":
            try:
                token = store.create_key(name)
            except KeyExists:
                raise RigfitError(f"a key named {name!r} exists already: choose another name "
                                  f"(`rigfit keys list` shows them)") from None
            print(token, flush=True)
            print(f"rigfit: created key {name!r}; it is shown only this once: keep it", file=sys.stderr)
        elif action == "list":
            rows = [("NAME", "PREFIX", "CREATED", "REVOKED")]
            rows += [(k.name, k.prefix, _when(k.created_at), _when(k.revoked_at)) for k in store.list_keys()]
            widths = [max(len(r[i]) for r in rows) for i in range(4)]
            for r in rows:
                print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
        else:
            try:
                store.revoke_key(name)
            except NotFound:
                raise RigfitError(f"no key named {name!r} (`rigfit keys list` shows them)") from None
            print(f"revoked {name}")
        return 0
    except SQLAlchemyError as e:
        raise RigfitError(f"the store at {describe(database, data)} failed: {_first_line(e)}") from None
    finally:
        store.close()
