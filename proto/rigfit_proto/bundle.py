"""Rig bundles: the files a render worker needs from a registration folder, named by their sha256.

A bundle holds `registration.json` and `scene.blend`. Its id is the sha256 over the files' names, sizes and
bytes (not over the archive's bytes), so any peer can verify what it received. On the wire a bundle is an
uncompressed ustar archive of those two regular files; `unpack` accepts nothing else.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

BUNDLE_FILES = ("registration.json", "scene.blend")


class BundleError(ValueError):
    """A bundle that is incomplete, malformed or does not match its id."""


def _files(folder: Path) -> list[Path]:
    paths = [folder / name for name in BUNDLE_FILES]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise BundleError(f"{folder} is not a registration folder (missing {', '.join(missing)})")
    return paths


def _digest(items: list[tuple[str, bytes]]) -> str:
    h = hashlib.sha256()
    for name, data in items:
        h.update(name.encode() + b"\0" + len(data).to_bytes(8, "big"))
        h.update(data)
    return h.hexdigest()


def bundle_id(folder: str | Path) -> str:
    """The id of the bundle a registration folder makes (reads the two files)."""
    return _digest([(p.name, p.read_bytes()) for p in _files(Path(folder))])


def pack(folder: str | Path) -> tuple[str, bytes]:
    """(id, archive bytes) of a registration folder's bundle. Deterministic: same files, same bytes."""
    items = [(p.name, p.read_bytes()) for p in _files(Path(folder))]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in items:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            tar.addfile(info, io.BytesIO(data))
    return _digest(items), buf.getvalue()


def verify(data: bytes, expect_id: str) -> dict[str, bytes]:
    """The files of an archive ({name: bytes}) after checking it is a bundle whose id is expect_id.

    Raises BundleError when the archive is malformed, holds anything but the bundle's regular files, or
    its content does not hash to expect_id.
    """
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            members = tar.getmembers()
            names = sorted(m.name for m in members)
            if names != sorted(BUNDLE_FILES) or not all(m.isreg() for m in members):
                raise BundleError(f"a bundle holds exactly {', '.join(BUNDLE_FILES)} as regular files, got {names}")
            items = {m.name: tar.extractfile(m).read() for m in members}
    except (tarfile.TarError, EOFError, OSError) as e:
        raise BundleError(f"malformed bundle archive: {e}") from None
    got = _digest([(name, items[name]) for name in BUNDLE_FILES])
    if got != expect_id:
        raise BundleError(f"bundle content hashes to {got[:12]}, expected {expect_id[:12]}: transfer corrupted")
    return items


def unpack(data: bytes, dest: str | Path, expect_id: str) -> Path:
    """Verify (see `verify`) and unpack an archive into the folder `dest` (replaced atomically); returns it."""
    items = verify(data, expect_id)
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".incoming-", dir=dest.parent))
    for name, blob in items.items():
        (tmp / name).write_bytes(blob)
    if dest.exists():
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    return dest
