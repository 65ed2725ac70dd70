"""The sidebar panel (3D view, tab "rigfit") and the add-on preferences.

Preferences: the server URL and API key, stored in Blender's user preferences (never in a .blend); an empty
field falls back to RIGFIT_URL / RIGFIT_API_KEY. The panel only draws runtime.STATE and the armature's
custom properties: it never waits on the network (Refresh asks in the background).
"""

from __future__ import annotations

import bpy

from . import runtime
from .ops_fit import LAST_JOB, PREVIEW_IMAGE
from .ops_rig import RIG_ID, neutral_name


class RigfitPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    server_url: bpy.props.StringProperty(name="Server URL", description="e.g. http://127.0.0.1:8000/api/v1 "
                                         "(empty: RIGFIT_URL)", default="")
    api_key: bpy.props.StringProperty(name="API Key", description="rk_... (empty: RIGFIT_API_KEY)",
                                      default="", subtype="PASSWORD")

    def draw(self, context):
        self.layout.prop(self, "server_url")
        self.layout.prop(self, "api_key")
        self.layout.label(text="Empty fields use the environment variables RIGFIT_URL and RIGFIT_API_KEY.")


class RIGFIT_PT_panel(bpy.types.Panel):
    bl_label = "rigfit"
    bl_idname = "RIGFIT_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "rigfit"

    def draw(self, context):
        st, layout = runtime.STATE, self.layout
        url = runtime.settings()[0] or "(no server URL set)"
        box = layout.box()
        box.label(text=url, icon="URL")
        box.label(text=st["connection"], icon="CHECKMARK" if st["connection"].startswith("ok") else "INFO")
        box.operator("rigfit.refresh", icon="FILE_REFRESH")
        if st["busy"]:
            layout.label(text=st["busy"] + "...", icon="SORTTIME")
        if st["message"]:
            layout.label(text=st["message"], icon="ERROR" if st["message_error"] else "INFO")
        arm = runtime.armature(context)
        if arm is None:
            layout.label(text="select an armature", icon="ARMATURE_DATA")
            return
        rig_id = arm.get(RIG_ID)
        box = layout.box()
        box.label(text=arm.name, icon="ARMATURE_DATA")
        box.operator("rigfit.send_rig", icon="EXPORT")
        if not rig_id:
            box.label(text="not sent to rigfit yet")
            return
        box.label(text=f"rig {rig_id}")
        info = st["rigs"].get(rig_id)
        if info:
            box.label(text=f"head bone: {info['head_bone']}")
            box.label(text=f"{len(info['controls'])} controls, {info['shape_keys']} shape keys")
            for w in info["warnings"][:5]:
                box.label(text=w, icon="ERROR")
        if bpy.data.images.get(neutral_name(arm.name)):
            box.label(text=f"neutral frame: image '{neutral_name(arm.name)}'", icon="IMAGE_DATA")
        box = layout.box()
        box.operator("rigfit.fit_frames", icon="PLAY")
        box.operator("rigfit.import_animation", icon="IMPORT")
        last = arm.get(LAST_JOB)
        for job in st["jobs"].get(rig_id, [])[:8]:
            p = st["progress"].get(job["id"], {})
            state = p.get("state") or job.get("state")
            done, total = p.get("frames_done", job.get("frames_done")), p.get("frames_total", job.get("frames_total"))
            row = box.row()
            row.label(text=f"{job['id'][:8]} {state} {done}/{total}", icon="KEYFRAME_HLT" if job["id"] == last else "KEYFRAME")
            if state == "completed":
                row.operator("rigfit.import_animation", text="", icon="IMPORT").job_id = job["id"]
        preview = bpy.data.images.get(PREVIEW_IMAGE)
        if preview is not None:
            layout.label(text="latest preview (target | fit | difference)")
            preview.preview_ensure()
            layout.template_icon(icon_value=preview.preview.icon_id, scale=8.0)
