"""A Blender session driving the installed rigfit add-on, for test_blender_addon_e2e.py (run with the pip bpy).

    python blender_addon_session.py send ZIP RIG OUT.blend REPORT.json
        empty scene; install ZIP as a user extension (enabled); import RIG (glTF); key an action of its own on
        the armature ("existing"); unpack its texture to a file (so send_rig sends a zip with it); send_rig() (server from RIGFIT_URL / RIGFIT_API_KEY); store the URL and
        key in the add-on preferences and save them (the user's config); save OUT.blend. Also records the
        one-line errors of import_animation before send_rig, fit_frames of a missing path, refresh with a bad key.
    python blender_addon_session.py fit IN.blend FRAMES_DIR FRAME OUT.blend REPORT.json
        read the saved preferences, open IN.blend (no RIGFIT_* in the environment: the preferences are used); fit_frames(wait=True)
        with a small budget; set the current frame to FRAME; import_animation(); the same fit without wait
        (fit_in_background); draw the sidebar panel on a recording layout; save OUT.blend, open it again and dump every action's keys.
REPORT.json: what the test checks. Exit 1 with the operator's error on stderr when an operator fails.
"""

from __future__ import annotations

import json
import os
import sys
import time

import bpy

ADDON = "bl_ext.user_default.rigfit"


def armature():
    return next(o for o in bpy.data.objects if o.type == "ARMATURE")


def call(op, **kw) -> None:
    try:
        result = op(**kw)
    except RuntimeError as e:  # the operator's self.report ERROR
        print(f"OPERATOR FAILED: {str(e).strip()}", file=sys.stderr)
        sys.exit(1)
    if "FINISHED" not in result:
        print(f"OPERATOR FAILED: {result}", file=sys.stderr)
        sys.exit(1)


def error_of(op, **kw) -> str:
    """The one line an operator reports as its error (RuntimeError in a script); '' if it succeeded."""
    try:
        op(**kw)
    except RuntimeError as e:
        return str(e).strip()
    return ""


def dump_actions() -> dict:
    out = {}
    for action in bpy.data.actions:
        curves = {}
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    for fc in bag.fcurves:
                        curves[f"{bag.slot.identifier}|{fc.data_path}|{fc.array_index}"] = [
                            list(k.co) for k in fc.keyframe_points]
        out[action.name] = {"fake_user": action.use_fake_user, "curves": curves}
    return out


def send(zip_path: str, rig: str, out_blend: str, report: str) -> None:
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    bpy.ops.import_scene.gltf(filepath=rig)
    arm = armature()
    bpy.context.view_layer.objects.active = arm
    arm.pose.bones[0].keyframe_insert("location", frame=1)  # keyed at its current value: the pose is unchanged
    arm.animation_data.action.name = "existing"
    texture = os.path.join(os.path.dirname(out_blend), "user textures", "color-palette.png")
    os.makedirs(os.path.dirname(texture))
    img = bpy.data.images["color-palette"]  # packed by the glTF importer: unpack it, as a file on this machine
    img.save(filepath=texture)
    img.unpack(method="REMOVE")
    img.filepath = texture
    errors = {"no_rig_id": error_of(bpy.ops.rigfit.import_animation)}
    call(bpy.ops.rigfit.send_rig)
    errors["no_frames"] = error_of(bpy.ops.rigfit.fit_frames, filepath=os.path.join(texture, "nowhere"), wait=True)
    texture_path_kept = img.filepath == texture  # before saving (which makes paths relative)
    prefs = bpy.context.preferences.addons[ADDON].preferences
    prefs.server_url, prefs.api_key = os.environ["RIGFIT_URL"], "rk_wrong"
    errors["bad_key"] = error_of(bpy.ops.rigfit.refresh, wait=True)
    prefs.api_key = os.environ["RIGFIT_API_KEY"]
    bpy.ops.wm.save_userpref()
    bpy.ops.wm.save_as_mainfile(filepath=out_blend, compress=False)  # so the test can search its bytes
    neutral = next(i for i in bpy.data.images if i.name.startswith("rigfit neutral"))
    json.dump({"rig_id": arm.get("rigfit_rig_id"), "armature": arm.name, "neutral": neutral.name,
               "neutral_size": list(neutral.size), "neutral_packed": neutral.packed_file is not None,
               "texture_path_kept": texture_path_kept, "errors": errors,
               "rigfit_modules": sorted(m for m in sys.modules if m.startswith("rigfit_"))}, open(report, "w"))


def fit_in_background(frames: str) -> dict:
    """fit_frames without wait: the operator returns at once; pumping the add-on's timer function (timers do
    not fire in a script) applies what the worker thread posted, until the job's progress says it ended."""
    runtime = sys.modules[ADDON + ".runtime"]
    t0 = time.monotonic()
    call(bpy.ops.rigfit.fit_frames, filepath=frames, renders=40, wait=False)
    returned_s = time.monotonic() - t0
    job_id, deadline = None, time.monotonic() + 300
    while time.monotonic() < deadline:
        runtime.drain()
        job_id = armature().get("rigfit_last_job")
        state = runtime.STATE["progress"].get(job_id, {}).get("state")
        if state in ("completed", "failed", "cancelled") and not runtime.STATE["busy"]:
            break
        time.sleep(0.1)
    return {"returned_s": returned_s, "job_id": job_id, "progress": runtime.STATE["progress"].get(job_id),
            "message": runtime.STATE["message"], "total_s": time.monotonic() - t0}


class Layout:
    """A recording stand-in for the UILayout a panel draws into (a background Blender draws no UI): every call
    is logged, and an icon Blender does not know or an operator that is not registered is a problem."""

    ICONS = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())

    def __init__(self, log: list, problems: list):
        self.log, self.problems = log, problems

    def _icon(self, icon: str) -> None:
        if icon not in self.ICONS:
            self.problems.append(f"unknown icon {icon!r}")

    def label(self, text: str = "", icon: str = "NONE", **_kw) -> None:
        self._icon(icon)
        self.log.append(["label", text, icon])

    def operator(self, idname: str, text: str | None = None, icon: str = "NONE", **_kw):
        self._icon(icon)
        module, _, name = idname.partition(".")
        try:
            getattr(getattr(bpy.ops, module), name).get_rna_type()
        except (AttributeError, KeyError):
            self.problems.append(f"unknown operator {idname!r}")
        self.log.append(["operator", idname, icon])
        return type("OperatorProperties", (), {})()

    def prop(self, data, name: str, **_kw) -> None:
        if not hasattr(data, name):
            self.problems.append(f"no property {name!r}")
        self.log.append(["prop", name])

    def template_icon(self, icon_value: int = 0, scale: float = 1.0) -> None:
        self.log.append(["template_icon", scale])

    def box(self):
        return Layout(self.log, self.problems)

    row = column = box


def draw_panel() -> dict:
    """What the sidebar panel draws for the active armature now (its draw() on a recording layout)."""
    log, problems = [], []
    panel = getattr(bpy.types, "RIGFIT_PT_panel")
    panel.draw(type("Panel", (), {"layout": Layout(log, problems)})(), bpy.context)
    return {"log": log, "problems": problems}


def failed_in_background(frames: str) -> str:
    """fit_frames without wait and a wrong key: what the worker thread's failure leaves in the panel's message."""
    runtime = sys.modules[ADDON + ".runtime"]
    prefs = bpy.context.preferences.addons[ADDON].preferences
    key, prefs.api_key = prefs.api_key, "rk_wrong"
    try:
        call(bpy.ops.rigfit.fit_frames, filepath=frames, wait=False)
        deadline = time.monotonic() + 60
        while runtime.STATE["busy"] and time.monotonic() < deadline:
            runtime.drain()
            time.sleep(0.05)
        runtime.drain()
        return f"{runtime.STATE['message_error']}: {runtime.STATE['message']}"
    finally:
        prefs.api_key = key


def fit(in_blend: str, frames: str, frame: str, out_blend: str, report: str) -> None:
    bpy.ops.wm.read_userpref()  # what a stock Blender does at start (the pip bpy starts with factory prefs)
    bpy.ops.wm.open_mainfile(filepath=in_blend)
    arm = armature()
    bpy.context.view_layer.objects.active = arm
    enabled = ADDON in bpy.context.preferences.addons
    call(bpy.ops.rigfit.fit_frames, filepath=frames, smoothing=0.0, head_motion=True, expressiveness=1.0,
         renders=40, wait=True)
    job_id = arm.get("rigfit_last_job")
    preview = bpy.data.images.get("rigfit preview")
    preview_size = list(preview.size) if preview else None
    bpy.context.scene.frame_current = int(frame)
    call(bpy.ops.rigfit.import_animation)
    assigned = arm.animation_data.action.name
    background = fit_in_background(frames)
    panel = draw_panel()
    background_error = failed_in_background(frames)
    runtime = sys.modules[ADDON + ".runtime"]
    try:
        runtime.load_png("rigfit broken", b"not a png")
        broken_png = ""
    except runtime.ApiError as e:
        broken_png = str(e)
    bpy.ops.wm.save_as_mainfile(filepath=out_blend)
    bpy.ops.wm.open_mainfile(filepath=out_blend)
    json.dump({"enabled_from_saved_prefs": enabled, "job_id": job_id, "assigned": assigned, "background": background,
               "preview_size": preview_size, "panel": panel, "background_error": background_error, "broken_png": broken_png,
               "fps": bpy.context.scene.render.fps / bpy.context.scene.render.fps_base,
               "actions": dump_actions(),
               "rigfit_modules": sorted(m for m in sys.modules if m.startswith("rigfit_"))}, open(report, "w"))


if __name__ == "__main__":
    verb, *args = sys.argv[1:]
    {"send": send, "fit": fit}[verb](*args)
