"""A job's animation (GET /jobs/{id}/animation?format=json|fbx|bvh|glb|blend).

Contract:
- `write_job_info(job_dir, ...)` records, at job creation, what the animation document needs besides the
  frames (DATA/jobs/<id>/job.json: fps, start_frame, rig_sha256, armature, registration_bundle, method), so
  the document stays the same even after its rig is deleted.
- `animation_document(settings, store, job)` -> (document, partial): the rigfit.animation/1 document
  (docs/contract.md; the fields rigfit_trainer.pipeline writes, its internal `params` left out) of the job's
  done frames in n order, frame n keyed at start_frame + n (failed frames are absent). `partial` is True
  while the job may still add frames (queued/running); the document then carries `"partial": true`.
- `export_file(settings, store, job, fmt)` -> the path of DATA/jobs/<id>/animation.<ext>, exported on first
  request by `python -m rigfit_renderer.export REG ANIM.json OUT` (the gateway never imports bpy) and kept.
  409 `job_not_finished` while the job is queued/running, 409 `animation_empty` when no frame was fitted,
  409 `rig_deleted` when the registration is gone, 422 `export_failed` with the exporter's one-line error.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import uuid
from pathlib import Path

from rigfit_proto.errors import child_error
from rigfit_proto.bundle import BundleError, bundle_id
from rigfit_proto.job import resolve_method
from rigfit_proto.smoothing import smooth_frames

from .errors import ApiError, ConflictError, Unprocessable
from .registrar import child_env
from .settings import Settings
from .store import Store
from .store.models import Job, Rig

log = logging.getLogger("rigfit_api")
FORMATS = {"json": ".json", "fbx": ".fbx", "bvh": ".bvh", "glb": ".glb", "blend": ".blend"}
MEDIA_TYPES = {"json": "application/json", "fbx": "application/octet-stream", "bvh": "application/octet-stream",
               "glb": "model/gltf-binary", "blend": "application/octet-stream"}
INFO_FILE = "job.json"
DEFAULT_FPS = 24.0
_locks: dict[tuple[str, str], threading.Lock] = {}
_locks_guard = threading.Lock()


def job_dir(settings: Settings, job_id: str) -> Path:
    return settings.jobs_dir / job_id


def reg_dir(settings: Settings, rig_id: str) -> Path:
    return settings.rigs_dir / rig_id / "reg"


def write_job_info(folder: Path, rig: Rig, reg_folder: Path, *, fps: float, start_frame: int, method: str) -> dict:
    """Write DATA/jobs/<id>/job.json (see the module docstring); returns what it wrote."""
    reg = rig.registration
    try:
        bundle = bundle_id(reg_folder)
    except (BundleError, OSError):
        bundle = None
    info = {"fps": fps, "start_frame": start_frame, "rig_sha256": reg.get("rig", {}).get("sha256", rig.sha256),
            "armature": reg.get("rig", {}).get("armature"), "registration_bundle": bundle, "method": method}
    (folder / INFO_FILE).write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")
    return info


def _job_info(settings: Settings, store: Store, job: Job) -> dict:
    try:
        return json.loads((job_dir(settings, job.id) / INFO_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass  # written by another version, or lost: rebuild what can be
    rig = store.get_rig(job.owner, job.rig_id)
    info = {"fps": DEFAULT_FPS, "start_frame": 0,
            "method": resolve_method(job.options.get("method"), rig.registration if rig is not None else {})}
    if rig is not None:
        info.update(rig_sha256=rig.registration.get("rig", {}).get("sha256", rig.sha256),
                    armature=rig.registration.get("rig", {}).get("armature"))
        try:
            info["registration_bundle"] = bundle_id(reg_dir(settings, rig.id))
        except (BundleError, OSError):
            info["registration_bundle"] = None
    return info


def _smoothing(options: dict) -> float:
    """The job's `smoothing` option (0 when absent or not a number; the options were checked at creation)."""
    try:
        value = float(options.get("smoothing") or 0.0)
    except (TypeError, ValueError):
        return 0.0
    return value if value > 0 else 0.0


def animation_document(settings: Settings, store: Store, job: Job) -> tuple[dict, bool]:
    """(document, partial): see the module docstring."""
    info = _job_info(settings, store, job)
    start = int(info.get("start_frame") or 0)
    frames = []
    for f in store.frames(job.id):
        if f.state != "done" or f.result is None:
            continue
        item = {"frame": start + f.n, "source": f.source, "loss": f.loss, "confidence": None, "flags": [],
                "bones": {}, "shape_keys": {}}
        item.update({k: v for k, v in f.result.items() if k not in ("frame", "params")})  # params: the trainer's own
        if item.get("loss") is None:
            item["loss"] = f.loss
        frames.append(item)
    fps = info.get("fps") or DEFAULT_FPS
    smoothing = _smoothing(job.options)
    if smoothing > 0:
        frames = smooth_frames(frames, smoothing, fps)
    doc = {"format": "rigfit.animation/1", "rig_sha256": info.get("rig_sha256"), "armature": info.get("armature"),
           "fps": fps, "start_frame": start, "frames": frames,
           "registration_bundle": info.get("registration_bundle"), "method": info.get("method")}
    partial = not job.ended
    if partial:
        doc["partial"] = True
    return doc, partial


def _lock(job_id: str, fmt: str) -> threading.Lock:
    with _locks_guard:
        return _locks.setdefault((job_id, fmt), threading.Lock())


def export_file(settings: Settings, store: Store, job: Job, fmt: str) -> Path:
    """DATA/jobs/<id>/animation.<ext> of a finished job, exported once (see the module docstring)."""
    if fmt not in FORMATS or fmt == "json":
        raise ApiError(400, "format_unknown", f"format={fmt}: choose one of {', '.join(FORMATS)}")
    if not job.ended:
        raise ConflictError(f"job {job.id} is {job.state}: {fmt} is exported once it has finished "
                            "(format=json gives the frames fitted so far)", "job_not_finished")
    out = job_dir(settings, job.id) / f"animation{FORMATS[fmt]}"
    with _lock(job.id, fmt):
        if out.is_file():
            return out
        doc, _ = animation_document(settings, store, job)
        if not doc["frames"]:
            raise ConflictError(f"job {job.id} ({job.state}) has no fitted frame to export", "animation_empty")
        reg = reg_dir(settings, job.rig_id)
        if store.get_rig(job.owner, job.rig_id) is None or not (reg / "registration.json").is_file():
            raise ConflictError(f"the rig of job {job.id} was deleted: {fmt} export needs it (format=json works)",
                                "rig_deleted")
        work = settings.tmp_dir / f"export-{uuid.uuid4().hex}"
        work.mkdir(parents=True)
        try:
            anim = work / "animation.json"
            anim.write_text(json.dumps(doc), encoding="utf-8")
            tmp_out = work / out.name
            cmd = [sys.executable, "-m", "rigfit_renderer.export", str(reg), str(anim), str(tmp_out)]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=settings.register_timeout_s,
                                      env=child_env(), stdin=subprocess.DEVNULL)
            except subprocess.TimeoutExpired:
                raise Unprocessable(f"export to {fmt} took longer than {settings.register_timeout_s:g} s",
                                    "export_timeout") from None
            if proc.returncode != 0 or not tmp_out.is_file():
                log.info("export of job %s to %s failed: %s", job.id, fmt, proc.stderr[-2000:])
                raise Unprocessable(f"export to {fmt} failed: "
                                    f"{child_error(proc.stderr, f'exit {proc.returncode}', proc.returncode)}", "export_failed")
            os.replace(tmp_out, out)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return out
