"""`rigfit.fit_frames`: post a video or an image folder for the active armature's rig, follow the job.

POST /jobs with the options `smoothing`, `head_motion`, `expressiveness` (and `budget.renders` when
`renders` > 0), then the job's event stream: progress goes to the panel, each fitted frame's preview to the
image "rigfit preview" (the latest one). The job id is stored on the armature (`rigfit_last_job`).
Without `wait` this runs in a worker thread and the UI stays responsive; with `wait` (scripts) it blocks
until the job ends and a job that did not complete is an error.
"""

from __future__ import annotations

import bpy

from . import runtime
from .http_client import ApiError, frame_files
from .ops_rig import RIG_ID

PREVIEW_IMAGE = "rigfit preview"
LAST_JOB = "rigfit_last_job"


def options(op) -> dict:
    out = {"smoothing": op.smoothing, "head_motion": op.head_motion, "expressiveness": op.expressiveness}
    if op.renders > 0:
        out["budget"] = {"renders": op.renders}
    return out


class RIGFIT_OT_fit_frames(bpy.types.Operator):
    """Fit a video or a folder of frames to the active armature's rig on the rigfit server"""

    bl_idname = "rigfit.fit_frames"
    bl_label = "Fit Frames"
    bl_options = {"REGISTER"}

    filepath: bpy.props.StringProperty(name="Frames", description="a video file or a folder of images",
                                       subtype="FILE_PATH")
    smoothing: bpy.props.FloatProperty(name="Smoothing", min=0.0, max=1.0, default=0.0)
    head_motion: bpy.props.BoolProperty(name="Head Motion", default=True)
    expressiveness: bpy.props.FloatProperty(name="Expressiveness", min=0.0, max=2.0, default=1.0)
    renders: bpy.props.IntProperty(name="Renders per Frame", description="0: the server's default budget",
                                   min=0, default=0)
    wait: bpy.props.BoolProperty(name="Wait", description="block until the job ends (scripts)", default=False)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if (started := runtime.begin(self, context, RIG_ID)) is None:
            return {"CANCELLED"}
        arm, rig_id, client = started
        if not self.filepath:
            self.report({"ERROR"}, "choose a video file or a folder of images")
            return {"CANCELLED"}
        path, opts, arm_name = bpy.path.abspath(self.filepath), options(self), arm.name

        def work(post):
            job = client.create_job(rig_id, frame_files(path), opts)
            post(lambda: _started(arm_name, rig_id, job))
            for event, data in client.events(job["id"]):
                if event == "progress":
                    post(lambda d=data: runtime.STATE["progress"].setdefault(job["id"], {}).update(d))
                elif event == "frame" and data.get("preview_url"):
                    try:
                        png = client.preview_png(job["id"], data["n"])
                    except ApiError:
                        continue  # a preview is a nicety: the job goes on
                    post(lambda p=png: runtime.load_png(PREVIEW_IMAGE, p))
            return client.job(job["id"])

        def done(job):
            runtime.STATE["progress"].setdefault(job["id"], {}).update(
                {k: job.get(k) for k in ("frames_done", "frames_failed", "frames_total", "state", "eta_s")})
            _upsert(rig_id, job)
            text = f"job {job['id']}: {job['state']}, {job['frames_done']}/{job['frames_total']} frames fitted"
            if job.get("error"):
                text += f" ({job['error']})"
            if job["state"] != "completed":
                raise ApiError(text, "job_" + job["state"])
            runtime.say(text)
            return text

        try:
            text = runtime.run("fitting", work, done, self.wait)
        except ApiError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, text or "fitting: progress in the rigfit panel")
        return {"FINISHED"}


def _started(arm_name: str, rig_id: str, job: dict) -> None:
    obj = bpy.data.objects.get(arm_name)
    if obj is not None:
        obj[LAST_JOB] = job["id"]
    runtime.STATE["progress"][job["id"]] = {"frames_done": 0, "frames_total": job.get("frames_total"),
                                            "state": job.get("state")}
    _upsert(rig_id, job)
    runtime.say(f"job {job['id']} queued ({job.get('frames_total')} frames)")


def _upsert(rig_id: str, job: dict) -> None:
    jobs = [j for j in runtime.STATE["jobs"].get(rig_id, []) if j.get("id") != job["id"]]
    runtime.STATE["jobs"][rig_id] = [job, *jobs]
