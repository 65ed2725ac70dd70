"""Registering an uploaded rig (POST /rigs): `rigfit register` in a subprocess (the gateway never imports bpy).

`register_upload(settings, store, owner, upload, options) -> (Rig, created)`:
1. the upload is streamed to DATA/tmp under max_upload_mb, hashed (sha256 of the uploaded bytes);
2. the same bytes under the same owner: the existing rig comes back, `created` False (nothing registered);
3. else the file moves to DATA/rigs/<id>/upload/<filename> and `rigfit register FILE --out DATA/rigs/<id>/reg
   [--armature ..] [--head-bone ..] [--include ..] [--exclude ..] [--tweakers]` runs (at most
   REGISTER_CONCURRENCY at once, `register_timeout_s` each); its one-line error becomes 422 `rig_invalid` with that message, a timeout
   422 `rig_timeout`;
4. the rig row is added with registration.json as written. On any failure DATA/rigs/<id> is removed, so
   nothing is half-created; a concurrent upload of the same bytes that won the race is returned instead.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
import threading
import uuid
from pathlib import Path

from pydantic import ValidationError
from starlette.datastructures import UploadFile

from rigfit_proto.errors import child_error
from rigfit_proto.registration import Registration

from .errors import ApiError, ConflictError, Unprocessable
from .settings import Settings
from .store import Store
from .store.errors import Conflict
from .store.models import Rig
from .uploads import ByteBudget, safe_filename, save_upload

log = logging.getLogger("rigfit_api")
RIG_SUFFIXES = (".blend", ".fbx", ".glb", ".gltf", ".vrm", ".zip")
REGISTER_CONCURRENCY = 2
_SWITCH = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False, "off": False}
_slots = threading.BoundedSemaphore(REGISTER_CONCURRENCY)


def rigfit_executable() -> str:
    """The `rigfit` command installed beside this interpreter."""
    return str(Path(sys.executable).parent / "rigfit")


def child_env() -> dict[str, str]:
    """The environment for rigfit subprocesses: ours without RIGFIT_* (only explicit flags may count)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("RIGFIT_")}


def check_options(options: dict[str, str]) -> None:
    """422 invalid_request for regexes that do not compile or names that cannot be flags."""
    for key in ("include", "exclude"):
        if options.get(key) is not None:
            try:
                re.compile(options[key])
            except re.error as e:
                raise Unprocessable(f"form field {key}: not a valid regular expression: {e}") from None
    if options.get("tweakers") is not None and options["tweakers"].lower() not in _SWITCH:
        raise Unprocessable("form field tweakers: must be true or false")
    for key, value in options.items():
        if "\x00" in value or "\n" in value:
            raise Unprocessable(f"form field {key}: must be one line of text")


def _command(upload: Path, reg: Path, options: dict[str, str]) -> list[str]:
    cmd = [rigfit_executable(), "register", str(upload), "--out", str(reg)]
    for key in ("armature", "head_bone", "include", "exclude"):
        if options.get(key) is not None:
            cmd.append(f"--{key.replace('_', '-')}={options[key]}")  # `=`: a value may start with "-"
    if _SWITCH.get((options.get("tweakers") or "").lower()):
        cmd.append("--tweakers")
    return cmd


def _run_register(upload: Path, reg: Path, options: dict[str, str], timeout_s: float) -> dict:
    with _slots:
        try:
            proc = subprocess.run(_command(upload, reg, options), capture_output=True, text=True, timeout=timeout_s,
                                  env=child_env(), stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise Unprocessable(f"registering the rig took longer than {timeout_s:g} s (register_timeout_s)",
                                "rig_timeout") from None
        except OSError as e:
            log.error("cannot run %s: %s", rigfit_executable(), e)  # the path goes to the log, not to the client
            raise ApiError(503, "registrar_unavailable",
                           f"the registration program cannot be started ({e.strerror or type(e).__name__}): "
                           "the server's installation is broken, tell its operator") from None
    if proc.returncode != 0:
        log.info("rigfit register failed (exit %s): %s", proc.returncode, proc.stderr[-2000:])
        fallback = "registration failed" if proc.returncode < 0 else f"registration failed (exit {proc.returncode})"
        raise Unprocessable(child_error(proc.stderr, fallback, proc.returncode), "rig_invalid")
    try:
        Registration.load(reg)
        return json.loads((reg / "registration.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, ValidationError) as e:
        log.error("rigfit register wrote no usable registration.json in %s: %s", reg, e)
        raise ApiError(500, "registration_broken", "the registration wrote no usable registration.json "
                                                   "(the server log has details)") from None


def register_upload(settings: Settings, store: Store, owner: str, upload: UploadFile,
                    options: dict[str, str]) -> tuple[Rig, bool]:
    """See the module docstring. Blocking (run it in a worker thread)."""
    filename = safe_filename(upload.filename, "rig")
    suffix = Path(filename).suffix.lower()
    if suffix not in RIG_SUFFIXES:
        raise ApiError(415, "rig_unsupported", f"{filename}: unsupported rig file type {suffix or '(none)'}: "
                                               f"send one of {', '.join(RIG_SUFFIXES)}")
    check_options(options)
    settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    part = settings.tmp_dir / f"rig-{uuid.uuid4().hex}.part"
    rig_id = uuid.uuid4().hex
    folder = settings.rigs_dir / rig_id
    try:
        saved = save_upload(upload, part, ByteBudget(settings.max_upload_bytes))
        if saved.size == 0:
            raise Unprocessable(f"{filename} is empty", "rig_invalid")
        existing = store.find_rig(owner, saved.sha256)
        if existing is not None:
            return existing, False
        (folder / "upload").mkdir(parents=True)
        dest = folder / "upload" / filename
        os.replace(part, dest)
        registration = _run_register(dest, folder / "reg", options, settings.register_timeout_s)
        try:
            rig = store.add_rig(owner, rig_id, saved.sha256, filename, options, registration)
        except Conflict:  # the same bytes were registered meanwhile by a concurrent request
            existing = store.find_rig(owner, saved.sha256)
            if existing is None:
                raise ConflictError("the same rig file was just uploaded and deleted again: retry") from None
            shutil.rmtree(folder, ignore_errors=True)
            return existing, False
        return rig, True
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        part.unlink(missing_ok=True)
