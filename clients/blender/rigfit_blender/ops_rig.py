"""`rigfit.send_rig` and `rigfit.refresh`.

send_rig: writes the active armature and the meshes it deforms (rig_file.write_rig), uploads it to
POST /rigs, stores the rig id on the armature object (custom property `rigfit_rig_id`), keeps the
registration's summary for the panel and loads the neutral frame (GET /rigs/{id}/neutral.png) as the packed
image "rigfit neutral <armature>". refresh: /health, the rig and its jobs, for the panel.
Both run the HTTP in a worker thread, or block with `wait` (always in `blender --background`).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import bpy

from . import runtime
from .http_client import ApiError
from .rig_file import write_rig

RIG_ID = "rigfit_rig_id"


def summary(reg: dict) -> dict:
    return {"head_bone": reg.get("head_bone"), "controls": [c.get("name") for c in reg.get("facial_controls", [])],
            "shape_keys": len(reg.get("shape_keys", [])), "warnings": list(reg.get("warnings", []))}


def neutral_name(arm_name: str) -> str:
    return f"rigfit neutral {arm_name}"


class RIGFIT_OT_send_rig(bpy.types.Operator):
    """Upload the active armature and the meshes it deforms to rigfit (registers it)"""

    bl_idname = "rigfit.send_rig"
    bl_label = "Send Rig"
    bl_options = {"REGISTER"}

    wait: bpy.props.BoolProperty(name="Wait", description="block until registered (scripts)", default=False)

    def execute(self, context):
        if (started := runtime.begin(self, context)) is None:
            return {"CANCELLED"}
        arm, _, client = started
        folder = tempfile.mkdtemp(prefix="rigfit-send-")
        try:
            path, warnings = write_rig(arm, folder)
            with open(path, "rb") as f:
                data = f.read()
        except (OSError, RuntimeError) as e:
            shutil.rmtree(folder, ignore_errors=True)
            self.report({"ERROR"}, f"could not write the rig to a temporary file ({e.__class__.__name__})")
            return {"CANCELLED"}
        shutil.rmtree(folder, ignore_errors=True)
        for w in warnings:
            self.report({"WARNING"}, w)
        arm_name, filename = arm.name, os.path.basename(path)

        def work(post):
            rig = client.upload_rig(filename, data)
            return rig, client.neutral_png(rig["id"])

        def done(result):
            rig, png = result
            obj = bpy.data.objects.get(arm_name)
            if obj is not None:
                obj[RIG_ID] = rig["id"]
            info = summary(rig.get("registration") or {})
            runtime.STATE["rigs"][rig["id"]] = info
            runtime.load_png(neutral_name(arm_name), png)
            text = (f"rig {rig['id']}: head bone {info['head_bone']}, {len(info['controls'])} controls, "
                    f"{info['shape_keys']} shape keys; neutral frame in image '{neutral_name(arm_name)}'")
            runtime.say(text)
            for w in info["warnings"]:
                runtime.say(f"registration warning: {w}")
            return text

        wait = self.wait or bpy.app.background
        try:
            text = runtime.run("sending the rig", work, done, wait)
        except ApiError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, text or "sending the rig (see the rigfit panel)")
        return {"FINISHED"}


class RIGFIT_OT_refresh(bpy.types.Operator):
    """Ask rigfit for its health, this rig's registration and its jobs"""

    bl_idname = "rigfit.refresh"
    bl_label = "Refresh"

    wait: bpy.props.BoolProperty(name="Wait", default=False)

    def execute(self, context):
        arm = runtime.armature(context)
        rig_id = arm.get(RIG_ID) if arm is not None else None
        try:
            client = runtime.client()
        except ApiError as e:
            runtime.STATE["connection"] = str(e)
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}

        def work(post):
            try:
                h = client.health()
            except ApiError as e:
                post(lambda text=str(e): runtime.STATE.update(connection=text))
                raise
            post(lambda: runtime.STATE.update(connection=f"ok: {h.get('workers', 0)} render workers"))
            client.jobs(state=None, pages=1)  # checks the key (health needs none)
            if not rig_id:
                return None
            return rig_id, client.rig(rig_id), client.jobs(rig_id=rig_id)

        def done(result):
            if result:
                rid, rig, jobs = result
                runtime.STATE["rigs"][rid] = summary(rig.get("registration") or {})
                runtime.STATE["jobs"][rid] = jobs
            runtime.say("refreshed")

        try:
            runtime.run("refreshing", work, done, self.wait or bpy.app.background)
        except ApiError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}
