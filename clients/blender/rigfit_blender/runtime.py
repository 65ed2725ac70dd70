"""The add-on's runtime: connection settings, shared UI state, and work off the main thread.

- `settings()` -> (url, key): the add-on preferences, or RIGFIT_URL / RIGFIT_API_KEY when a field is empty.
- `STATE`: what the panel shows (connection, registrations, jobs, progress, the last message); only the main
  thread writes it.
- `run(work, done, wait)`: `work(post)` does the HTTP; `post(fn)` hands `fn` to the main thread, where a
  bpy.app.timers timer (`drain`, every 0.2 s) runs it. `done(result)` / errors follow the same way. With
  `wait`, everything runs now on the calling thread (for `blender --background` scripts) and errors raise.
"""

from __future__ import annotations

import os
import queue
import tempfile
import threading

import bpy

from .http_client import ApiError, Client

_MAIN: "queue.Queue" = queue.Queue()
DRAIN_S = 0.2

STATE: dict = {
    "connection": "not checked",  # or "ok: N render workers", or the error
    "busy": "",                   # what runs in the background now
    "message": "", "message_error": False,
    "rigs": {},                   # rig id -> {head_bone, controls, shape_keys, warnings}
    "jobs": {},                   # rig id -> [job dicts], newest first
    "progress": {},               # job id -> {frames_done, frames_failed, frames_total, state, eta_s}
}


def prefs():
    addon = bpy.context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


def settings() -> tuple[str, str]:
    p = prefs()
    url = (p.server_url if p else "") or os.environ.get("RIGFIT_URL", "")
    key = (p.api_key if p else "") or os.environ.get("RIGFIT_API_KEY", "")
    return url, key


def client() -> Client:
    return Client(*settings())


def begin(op, context, rig_id_key: str | None = None):
    """What an operator starts from: (the armature, its rig id, a client), or None once `op` has reported the
    one-line reason (no armature; `rig_id_key` given and the armature has no rig id under it; no server)."""
    arm = armature(context)
    if arm is None:
        op.report({"ERROR"}, "select an armature (or a mesh it deforms) first")
        return None
    rig_id = arm.get(rig_id_key) if rig_id_key else None
    if rig_id_key and not rig_id:
        op.report({"ERROR"}, "send the armature first (rigfit: Send Rig): it has no rig id")
        return None
    try:
        return arm, rig_id, client()
    except ApiError as e:
        op.report({"ERROR"}, str(e))
        return None


def say(text: str, error: bool = False) -> None:
    STATE["message"], STATE["message_error"] = text, error
    print(f"rigfit: {'error: ' if error else ''}{text}")
    redraw()


def redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in (wm.windows if wm else []):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def run(label: str, work, done, wait: bool):
    """Run `work(post)` in a worker thread (or now, with `wait`); then `done(result)` on the main thread."""
    if wait:
        result = work(lambda fn: fn())
        return done(result)
    STATE["busy"] = label
    redraw()

    def body():
        try:
            result = work(_MAIN.put)
        except ApiError as e:
            _MAIN.put(lambda text=str(e): _failed(text))  # bound now: `e` is unset after the except block
        except Exception as e:  # noqa: BLE001 - a bug still ends as one line in the UI, never a traceback
            _MAIN.put(lambda text=f"{label} failed: {e.__class__.__name__}": _failed(text))
        else:
            _MAIN.put(lambda: _finish(done, result))

    threading.Thread(target=body, name=f"rigfit {label}", daemon=True).start()
    return None


def _failed(text: str) -> None:
    STATE["busy"] = ""
    say(text, error=True)


def _finish(done, result) -> None:
    STATE["busy"] = ""
    try:
        done(result)
    except ApiError as e:
        say(str(e), error=True)
    except Exception as e:  # noqa: BLE001 - keying errors and the like: one line
        say(str(e).splitlines()[0] if str(e).strip() else e.__class__.__name__, error=True)


def drain() -> float:
    """The timer: run what worker threads posted; stays registered."""
    ran = False
    while True:
        try:
            fn = _MAIN.get_nowait()
        except queue.Empty:
            break
        ran = True
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - one bad callback must not stop the timer
            say(f"{e.__class__.__name__}: {str(e).splitlines()[0] if str(e).strip() else ''}", error=True)
    if ran:
        redraw()
    return DRAIN_S


def load_png(name: str, data: bytes):
    """A PNG's bytes as a packed bpy image named `name` (an older image of that name is replaced); ApiError
    (naming no local path) when Blender cannot read them."""
    old = bpy.data.images.get(name)
    if old is not None:
        bpy.data.images.remove(old)
    fd, path = tempfile.mkstemp(suffix=".png", prefix="rigfit-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            img = bpy.data.images.load(path)
            img.pack()
        except RuntimeError:  # Blender's message names the temporary file: say what failed instead
            img = None
        if img is None or not img.size[0] * img.size[1]:  # a file Blender cannot decode loads as 0 x 0
            if img is not None:
                bpy.data.images.remove(img)
            raise ApiError(f"the image {name!r} from the server could not be loaded", "bad_image")
        img.name = name
    finally:
        os.unlink(path)
    return img


def armature(context):
    """The active armature, or the armature deforming the active mesh; None otherwise."""
    obj = context.active_object
    if obj is not None and obj.type == "ARMATURE":
        return obj
    if obj is not None and obj.type == "MESH":
        for m in obj.modifiers:
            if m.type == "ARMATURE" and m.object is not None:
                return m.object
    return None
