"""`rigfit fit RIG_OR_REG FRAME... --out ANIM.(json|fbx|bvh|glb|blend)` (docs/contract.md command line).

A rig file is registered first (`rigfit register`, in a subprocess: the trainer never imports bpy); the
frames are fitted through the embedded pool (`--workers N`) or an existing one (`--broker ADDR`); the
animation is written as JSON, or exported through the renderer (`python -m rigfit_renderer.export`).
Exit 0 when every frame was fitted, 2 when some were not (the others are still written), 1 on bad input.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from rigfit_proto.animation import timing_problem
from rigfit_proto.errors import RigfitError, child_error
from rigfit_proto.frames import FrameError, read_frames
from rigfit_proto.job import parse_options
from rigfit_proto.registration import FILENAME, Registration

from .pipeline import FitOutcome, fit_frames
from .progress_bar import ProgressBar

OUT_EXT = (".json", ".fbx", ".bvh", ".glb", ".gltf", ".blend")
MAX_FRAMES = 10_000  # the gateway's default max_frames too


def _rigfit() -> str:
    return str(Path(sys.executable).parent / "rigfit")


def _registration(src: Path, stack: contextlib.ExitStack) -> Path:
    if (src / FILENAME).is_file():
        return src
    folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rigfit-fit-reg-")))
    proc = subprocess.run([_rigfit(), "register", str(src), "--out", str(folder)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RigfitError(child_error(proc.stderr, "registration failed", proc.returncode))
    return folder


def open_pool(stack: contextlib.ExitStack, *, workers: int, broker: str | None = None, curve_dir: str | None = None):
    """A RenderPool client for the command's lifetime (`stack`): an existing pool at `broker` (CURVE keys from
    `curve_dir`), else an embedded one with `workers` render workers."""
    if broker:
        from rigfit_proto.client import RenderPool
        from rigfit_proto.curve import client_security

        security = client_security(curve_dir, "client") if curve_dir else None
        return stack.enter_context(RenderPool(broker, security=security))
    from .local_pool import LocalPool

    local = stack.enter_context(LocalPool(workers=workers))
    return stack.enter_context(local.client())


def _write(outcome: FitOutcome, reg_dir: Path, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".json":
        out.write_text(json.dumps(outcome.animation, indent=1) + "\n")
        return
    with tempfile.TemporaryDirectory(prefix="rigfit-anim-") as tmp:
        anim = Path(tmp) / "anim.json"
        anim.write_text(json.dumps(outcome.animation))
        proc = subprocess.run([sys.executable, "-m", "rigfit_renderer.export", str(reg_dir), str(anim), str(out)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            msg = child_error(proc.stderr, "export failed", proc.returncode)
            raise RigfitError(f"export to {out.name} failed: {msg}")


def max_frames() -> int:
    """The most frames one `rigfit fit` takes (RIGFIT_MAX_FRAMES, as the gateway's max_frames; default 10,000)."""
    try:
        return max(1, int(os.environ.get("RIGFIT_MAX_FRAMES", MAX_FRAMES)))
    except ValueError:
        raise RigfitError("RIGFIT_MAX_FRAMES must be a whole number") from None


def _check_timing(fps, start_frame: int, frames: int, fps_what: str, start_what: str) -> None:
    """RigfitError naming the flag when fps or the start frame cannot be exported (animation.timing_problem)."""
    if fps is not None and (why := timing_problem(fps, None)):
        raise RigfitError(f"{fps_what}: {why}")
    if why := timing_problem(None, start_frame, frames):
        raise RigfitError(f"{start_what}: {why}")


def run_fit(rig: str, frames: list[str], out: str, *, method: str | None = None, options: str | None = None,
            workers: int = 2, broker: str | None = None, curve_dir: str | None = None, fps: float | None = None,
            start_frame: int = 0, preview: str | None = None) -> int:
    out_path = Path(out)
    if out_path.suffix.lower() not in OUT_EXT:
        raise RigfitError(f"--out {out_path.name}: the animation is written as one of {', '.join(OUT_EXT)}")
    opts = parse_options(options, method)
    if workers < 1:
        raise RigfitError("--workers must be at least 1")
    _check_timing(fps, start_frame, 1, "--fps", "--start-frame")
    with contextlib.ExitStack() as stack:
        reg_dir = _registration(Path(rig), stack)
        reg = Registration.load(reg_dir)
        items, video_fps = read_frames(frames, reg.camera.resolution, reg.render.background)
        limit = max_frames()
        items = list(itertools.islice(items, limit + 1))  # held in memory: bounded like the gateway's uploads
        if len(items) > limit:
            raise RigfitError(f"more than {limit} frames: fit the clip in parts (--start-frame keys each part "
                              "where it belongs) or raise RIGFIT_MAX_FRAMES")
        if items and all(isinstance(i, FrameError) for i in items):  # nothing to fit: refuse before the pool
            more = f" (and {len(items) - 1} more bad frame(s))" if len(items) > 1 else ""
            raise RigfitError(f"{items[0].message}{more}")
        if video_fps and fps and timing_problem(video_fps, None):
            video_fps = None  # the video's own rate cannot be exported: the --fps given instead
        _check_timing(video_fps or fps or 24.0, start_frame, len(items),
                      "the frames' own rate (pass --fps)" if video_fps else "--fps", "--start-frame")
        pool = open_pool(stack, workers=workers, broker=broker, curve_dir=curve_dir)
        bar = ProgressBar(len(items), opts.to_budget().renders)
        try:
            outcome = fit_frames(reg_dir, items, opts, pool, fps=video_fps or fps or 24.0, start_frame=start_frame,
                                 on_frame=bar.frame, on_progress=bar.progress, keep_previews=bool(preview))
        finally:
            bar.close()
        _write(outcome, reg_dir, out_path)
        if preview:
            from .preview import write_sheet

            write_sheet(preview, [(r.source, *r.preview) for r in outcome.reports])
    print(str(out_path))
    for source, why in outcome.failed:
        print(f"rigfit: frame not fitted: {source}: {why}", file=sys.stderr)
    return 2 if outcome.failed else 0
