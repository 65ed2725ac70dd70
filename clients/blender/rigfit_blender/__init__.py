"""rigfit for Blender: send a rig, fit frames, import the animation, over rigfit's HTTP API.

Stands alone inside Blender (urllib only; no rigfit package is imported). Operators: rigfit.send_rig,
rigfit.fit_frames, rigfit.import_animation, rigfit.refresh; the panel is in the 3D view's sidebar, tab "rigfit".
"""

from __future__ import annotations

import bpy

from . import runtime
from .ops_fit import RIGFIT_OT_fit_frames
from .ops_import import RIGFIT_OT_import_animation
from .ops_rig import RIGFIT_OT_refresh, RIGFIT_OT_send_rig
from .panel import RIGFIT_PT_panel, RigfitPreferences

CLASSES = (RigfitPreferences, RIGFIT_OT_send_rig, RIGFIT_OT_refresh, RIGFIT_OT_fit_frames,
           RIGFIT_OT_import_animation, RIGFIT_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    if not bpy.app.timers.is_registered(runtime.drain):
        bpy.app.timers.register(runtime.drain, first_interval=runtime.DRAIN_S, persistent=True)


def unregister():
    if bpy.app.timers.is_registered(runtime.drain):
        bpy.app.timers.unregister(runtime.drain)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
