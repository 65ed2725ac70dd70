"""`rigfit.import_animation`: a job's JSON animation keyed onto the active armature as a new action.

`job_id` empty: the newest completed job of the armature's rig (GET /jobs?state=completed). The document
(GET /jobs/{id}/animation?format=json) is keyed by keying.key_animation from the scene's current frame at
the scene's frame rate, as the action "rigfit <job id>"; the armature's earlier actions are kept.
"""

from __future__ import annotations

import bpy

from . import runtime
from .http_client import ApiError
from .keying import key_animation
from .ops_rig import RIG_ID


class RIGFIT_OT_import_animation(bpy.types.Operator):
    """Key a fitted animation onto the active armature as a new action, from the current frame"""

    bl_idname = "rigfit.import_animation"
    bl_label = "Import Animation"
    bl_options = {"REGISTER", "UNDO"}

    job_id: bpy.props.StringProperty(name="Job", description="empty: the latest completed job of this rig")
    wait: bpy.props.BoolProperty(name="Wait", default=False)

    def execute(self, context):
        if (started := runtime.begin(self, context, RIG_ID)) is None:
            return {"CANCELLED"}
        arm, rig_id, client = started
        job_id, arm_name = self.job_id.strip(), arm.name

        def work(post):
            jid = job_id
            if not jid:
                done_jobs = client.jobs(rig_id=rig_id, state="completed")
                if not done_jobs:
                    raise ApiError(f"rig {rig_id} has no completed job yet", "no_completed_job")
                jid = done_jobs[0]["id"]
            doc = client.animation(jid)
            if doc.get("partial"):
                raise ApiError(f"job {jid} has not ended yet: import it once it has", "job_not_finished")
            return jid, doc

        def done(result):
            jid, doc = result
            obj = bpy.data.objects.get(arm_name)
            if obj is None:
                raise ApiError(f"armature {arm_name!r} is gone", "armature_gone")
            if doc.get("armature") and doc["armature"] != obj.name:
                runtime.say(f"note: the animation was fitted on armature {doc['armature']!r}")
            scene = bpy.context.scene
            action = key_animation(obj, doc, scene, f"rigfit {jid}")
            text = (f"action '{action.name}': {len(doc['frames'])} frames from frame {scene.frame_current} "
                    f"at {scene.render.fps / scene.render.fps_base:g} fps")
            runtime.say(text)
            return text

        try:
            text = runtime.run("importing", work, done, self.wait or bpy.app.background)
        except (ApiError, ValueError) as e:
            self.report({"ERROR"}, str(e).splitlines()[0])
            return {"CANCELLED"}
        self.report({"INFO"}, text or "importing (see the rigfit panel)")
        return {"FINISHED"}
