"""The broker's rig bundles: uploads (RIG_PUT chunks), chunked reads for workers (RIG_FETCH) and lookups.

Pure Python: no bpy, no sockets (the broker routes the messages). A bundle is verified against its id
(rigfit_proto.bundle) before it is kept; bundles live in memory, least recently used out beyond max_bytes.
A registration folder this machine can read (a shared disk) may stand in for an upload.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field
from pathlib import Path

from rigfit_proto import protocol as P
from rigfit_proto.bundle import BundleError, bundle_id, pack, verify

log = logging.getLogger("rigfit.broker")
MAX_BUNDLE = 4 << 30


class RigPutError(Exception):
    """An upload chunk refused: `code` is the ERROR code the uploader gets (rigfit_proto.protocol)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


@dataclass
class RigStore:
    """Verified bundles in memory, least recently used out beyond max_bytes; uploads in progress."""

    max_bytes: int = 4 << 30
    bundles: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    uploads: dict = field(default_factory=dict)  # (uploader, rig) -> bytearray

    def get(self, rig: str) -> bytes | None:
        if rig in self.bundles:
            self.bundles.move_to_end(rig)
        return self.bundles.get(rig)

    def rigs(self) -> list[str]:
        return list(self.bundles)

    def add(self, rig: str, data: bytes) -> None:
        verify(data, rig)  # raises BundleError
        self.bundles[rig] = data
        while sum(map(len, self.bundles.values())) > self.max_bytes and len(self.bundles) > 1:
            self.bundles.popitem(last=False)

    def from_path(self, rig: str, path: str | None) -> bool:
        """Pack a registration folder readable here if it is that bundle (a shared disk)."""
        try:
            if path and Path(path, "scene.blend").is_file() and bundle_id(path) == rig:
                self.add(rig, pack(path)[1])
                return True
        except (BundleError, OSError) as e:
            log.info("cannot use %s for rig %s: %s", path, rig[:12], e)
        return False

    def chunk(self, rig: str, offset: int, size: int) -> tuple[bytes, int] | None:
        """(bytes offset..offset+size of the bundle, its total size); None when it is not held."""
        data = self.get(rig)
        if data is None:
            return None
        return data[offset:offset + size], len(data)

    def put(self, uploader: bytes, rig: str, offset: int, size: int, total: int, data: bytes) -> tuple[int, bool]:
        """Add one RIG_PUT chunk; (bytes received, complete). Raises RigPutError (BAD_REQUEST, RIG_CORRUPT)."""
        if self.get(rig) is not None:
            self.uploads.pop((uploader, rig), None)
            return total, True
        if total > MAX_BUNDLE:
            raise RigPutError(P.BAD_REQUEST, f"a rig bundle may hold at most {MAX_BUNDLE >> 20} MiB")
        buf = self.uploads.setdefault((uploader, rig), bytearray())
        if size and offset != len(buf):
            raise RigPutError(P.BAD_REQUEST, f"rig {rig[:12]}: expected offset {len(buf)}, got {offset}")
        buf += data if size else b""
        complete = total > 0 and len(buf) >= total
        if complete:
            del self.uploads[(uploader, rig)]
            try:
                self.add(rig, bytes(buf))
            except BundleError as e:
                raise RigPutError(P.RIG_CORRUPT, str(e)) from None
            log.info("rig %s uploaded (%d bytes)", rig[:12], total)
        return len(buf), complete


__all__ = ["RigStore", "RigPutError", "MAX_BUNDLE"]
