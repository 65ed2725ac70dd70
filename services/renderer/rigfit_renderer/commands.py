"""The renderer's command-line verbs (`rigfit register`, `rigfit render`, `rigfit renderer`).

Parsing lives in rigfit_api.cli; these functions receive plain values and raise RigfitError subclasses
on bad input (the CLI prints them as one line). Blender's own console chatter goes to a log file
unless `verbose`, so a user sees rigfit's output only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from pathlib import Path

from rigfit_proto.pose import Pose, validation_summary
from rigfit_proto.registration import FILENAME

from .errors import RenderError, RigfitRendererError

log = logging.getLogger("rigfit.renderer")


@contextlib.contextmanager
def blender_output(verbose: bool, log_path: Path | None = None):
    """Send bpy's C-level stdout/stderr to `log_path` (or /dev/null) for the duration."""
    if verbose:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    target = os.open(str(log_path) if log_path else os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = os.dup(1), os.dup(2)
    try:
        os.dup2(target, 1)
        os.dup2(target, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, target):
            os.close(fd)


def is_registration(path: Path) -> bool:
    return path.is_dir() and (path / FILENAME).is_file()


def register(rig: str, out: str, *, armature=None, head_bone=None, include=None, exclude=None,
             resolution: int = 256, tweakers: bool = False, renderer: str = "auto", verbose: bool = False) -> dict:
    """Register `rig` into `out`; returns a summary dict (also printed by the CLI)."""
    out_dir = Path(out)
    # a folder holding only the blender.log of an earlier failed run counts as empty (so a retry works)
    if out_dir.exists() and any(p.name != "blender.log" for p in out_dir.iterdir()) and not is_registration(out_dir):
        raise RigfitRendererError(f"{out_dir} exists and is not a registration folder: choose an empty or new --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    with blender_output(verbose, out_dir / "blender.log"):
        from .registration import register_rig  # imports bpy

        reg = register_rig(rig, out_dir, armature=armature, head_bone=head_bone, include=include,
                           exclude=exclude, resolution=resolution, tweakers=tweakers, renderer=renderer)
    return {
        "registration": str(out_dir / FILENAME),
        "armature": reg.rig.armature,
        "head_bone": reg.head_bone,
        "forward_axis": reg.forward_axis,
        "facial_controls": [c.name for c in reg.facial_controls],
        "excluded_bones": {e.name: e.reason for e in reg.excluded_bones},
        "shape_keys": len(reg.shape_keys),
        "render_engine": reg.render.engine,
        "warnings": reg.warnings,
    }


def load_pose(path: str) -> Pose:
    try:
        return Pose.from_json_file(path)
    except OSError as e:
        raise RigfitRendererError(f"cannot read pose file {path}: {e.strerror or e}") from None
    except Exception as e:  # pydantic.ValidationError
        summary = validation_summary(e) if hasattr(e, "errors") else str(e)
        raise RigfitRendererError(f"{path} is not a valid pose: {summary}") from None


def render(rig_or_reg: str, pose_path: str, out: str, *, verbose: bool = False) -> str:
    """Render one pose through the registration's image path to a PNG; returns the output path."""
    pose = load_pose(pose_path)
    src = Path(rig_or_reg)
    with contextlib.ExitStack() as stack:
        if is_registration(src):
            folder = src
        else:  # a rig file: register it on the fly (same defaults as `rigfit register`)
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rigfit-reg-")))
            register(str(src), str(folder), verbose=verbose)
        with blender_output(verbose):
            from .engine import BlenderEngine
            from .images import write_png

            engine = BlenderEngine()
            engine.load(folder)
            img = engine.render_pose(pose)
        write_png(out, img)
    return out


def serve(connect: str, *, heartbeat_s: float = 1.0, cache_dir: str | None = None, curve_dir: str | None = None,
          verbose: bool = False) -> None:
    """Run one render worker until interrupted (Ctrl-C / SIGTERM)."""
    import signal
    import threading

    from rigfit_proto.curve import client_security

    from .engine import BlenderEngine
    from .rig_cache import RigCache
    from .worker import Worker

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    security = client_security(curve_dir, "worker") if curve_dir else None
    worker = Worker(connect, BlenderEngine(lean=True), heartbeat_s=heartbeat_s, cache=RigCache(cache_dir),
                    security=security)
    log.info("render worker pid %d connecting to %s", os.getpid(), connect)
    try:
        worker.run(stop_event=stop)
    finally:
        worker.close()


__all__ = ["register", "render", "serve", "RenderError", "blender_output"]
