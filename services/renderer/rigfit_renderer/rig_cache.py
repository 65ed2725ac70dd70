"""A render worker's rigs on disk: registration folders it can load, by bundle id (no bpy).

A request names a rig by its bundle id and maybe a path. `locate` answers with a folder this machine can
load: the path itself when it is readable here and still hashes to the id (a shared disk), else this
cache's copy. Rigs fetched from the broker are verified and stored with `store`; the least recently used
are evicted beyond `max_rigs`.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from rigfit_proto.bundle import BundleError, bundle_id, unpack


def default_cache_dir() -> Path:
    base = os.environ.get("RIGFIT_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "rigfit")
    return Path(base).expanduser() / "rigs"


class RigCache:
    def __init__(self, root: str | Path | None = None, max_rigs: int = 8):
        self.root = Path(root) if root else default_cache_dir()
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_rigs = max_rigs
        self._ids: dict[tuple[str, float, float], str] = {}  # (path, mtimes) -> id: hash a shared folder once

    def held(self) -> list[str]:
        """Cached bundle ids, most recently used first."""
        dirs = [d for d in self.root.iterdir() if d.is_dir() and not d.name.startswith(".")]
        return [d.name for d in sorted(dirs, key=lambda d: d.stat().st_mtime, reverse=True)]

    def _shared_id(self, folder: Path) -> str | None:
        try:
            key = (str(folder), (folder / "registration.json").stat().st_mtime, (folder / "scene.blend").stat().st_mtime)
        except OSError:
            return None
        if key not in self._ids:
            try:
                self._ids[key] = bundle_id(folder)
            except (BundleError, OSError):
                return None
        return self._ids[key]

    def locate(self, rig_id: str, path: str | None = None) -> Path | None:
        """A loadable folder holding bundle `rig_id`, or None (then fetch it and `store` it)."""
        if path and self._shared_id(Path(path)) == rig_id:
            return Path(path)
        cached = self.root / rig_id
        if (cached / "scene.blend").is_file():
            now = time.time()
            os.utime(cached, (now, now))
            return cached
        return None

    def store(self, rig_id: str, archive: bytes) -> Path:
        """Verify and keep a fetched bundle; raises BundleError when it does not match its id."""
        folder = unpack(archive, self.root / rig_id, rig_id)
        for old in self.held()[self.max_rigs:]:
            shutil.rmtree(self.root / old, ignore_errors=True)
        return folder
