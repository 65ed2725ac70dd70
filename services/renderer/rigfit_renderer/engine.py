"""The Blender render engine behind the worker and `rigfit render`: registered rig + pose -> pixels.

A registration folder holds `scene.blend` (the rig as imported, animation detached, camera and render
settings applied) and `registration.json`. `BlenderEngine.load` opens the scene with scripts off;
`render` sets absolute pose channels (docs/contract.md pose format), renders, and returns (H, W, 3) uint8
RGB arrays. Bones and shape keys a pose leaves out keep their neutral values. No result cache: every
pose is rendered. The image path is the registration's `render.engine`: Workbench, or the offscreen draw
(offscreen.py), which falls back to Workbench with a logged warning where the GPU module cannot draw.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import bpy
import mathutils
import numpy as np

from rigfit_proto.errors import untraced
from rigfit_proto.pose import Pose
from rigfit_proto.registration import OFFSCREEN, ImageCheck, Registration

from . import render as render_path
from .errors import RenderError
from .importer import disable_scripts
from .offscreen import OffscreenView
from .rig_model_export import channels_at

log = logging.getLogger("rigfit.renderer")

SCENE_FILE = "scene.blend"


class BlenderEngine:
    """Holds one registered rig at a time in this process's bpy session (bpy is process-global)."""

    def __init__(self, *, lean: bool = False) -> None:
        """`lean`: the engine only renders (a render worker): the offscreen draw may keep Blender from
        evaluating what is out of frame (offscreen.OffscreenView)."""
        self.lean = lean
        self.registration: Registration | None = None
        self.folder: Path | None = None
        self._neutral: dict[str, tuple] = {}
        self._keys: dict[str, tuple[bpy.types.ShapeKey, float]] = {}
        self._touched: set[str] = set()
        self._touched_keys: set[str] = set()
        self._rig_id: str | None = None
        self._view: OffscreenView | None = None
        self._pending = False  # a RIGFIT_OFFSCREEN registration whose view is not made yet

    # -- rigs -------------------------------------------------------------------------------
    def current(self) -> str | None:
        """Bundle id of the loaded rig (as the worker named it), if any."""
        return self._rig_id if self.registration else None

    def load(self, folder: str | Path) -> Registration:
        """Open a registration folder. Raises RenderError(rig_not_found | rig_load_failed)."""
        folder = Path(folder)
        scene_file = folder / SCENE_FILE
        if not scene_file.is_file():
            raise RenderError("rig_not_found", f"{folder} is not a registration folder (no {SCENE_FILE}): "
                                               "run `rigfit register RIG --out DIR` first")
        try:
            reg = Registration.load(folder)
        except Exception as e:  # noqa: BLE001 - any unreadable JSON is the same user problem
            raise RenderError("rig_load_failed", f"{folder}/registration.json is unreadable: {e}".splitlines()[0]) from None
        self.registration, self._rig_id, self._view, self._pending = None, None, None, False
        disable_scripts()
        try:
            bpy.ops.wm.open_mainfile(filepath=str(scene_file), load_ui=False, use_scripts=False)
        except RuntimeError as e:
            raise RenderError("rig_load_failed", f"cannot open {scene_file}: {str(e).strip()[:200]}") from None
        disable_scripts()
        arm = bpy.data.objects.get(reg.rig.armature)
        if arm is None or arm.type != "ARMATURE":
            raise RenderError("rig_load_failed", f"{scene_file} has no armature {reg.rig.armature!r}")
        render_path.apply_settings(bpy.context.scene, reg.render, reg.camera)
        self._arm = arm
        self._neutral = {pb.name: (pb.location.copy(), pb.rotation_quaternion.copy(), pb.scale.copy())
                         for pb in arm.pose.bones}
        self._keys = {}
        for sk in reg.shape_keys:
            obj = bpy.data.objects.get(sk.mesh)
            kb = obj.data.shape_keys.key_blocks.get(sk.name) if obj and obj.data.shape_keys else None
            if kb is not None:
                self._keys[f"{sk.mesh}/{sk.name}"] = (kb, kb.value)
        self._touched, self._touched_keys = set(), set()
        self.registration, self.folder, self._rig_id = reg, folder, None
        self._pending = reg.render.engine == OFFSCREEN  # the view is made at the first render
        return reg

    def _offscreen(self) -> OffscreenView | None:
        """An offscreen view of the loaded scene (the GPU module works after one Workbench render), its back
        faces culled where neither neutral nor the two extreme poses show them; None where it cannot draw
        (a warning; the scene is left neutral either way)."""
        try:
            self.apply(Pose())
            render_path.render_rgb(bpy.context.scene)
            view = OffscreenView(bpy.context.scene, self.registration.render, lean=self.lean)
            view.choose_culling([lambda p=p: self.apply(p) for p in (*self._extreme_poses(), Pose())])
            return view
        except Exception as e:  # noqa: BLE001 - any GPU or scene failure means: render with Workbench
            log.warning("offscreen drawing unavailable (%s): rendering with Workbench",
                        untraced(str(e)) or type(e).__name__)
            return None
        finally:
            self.apply(Pose())

    def _extreme_poses(self) -> list[Pose]:
        """Two poses: every control at the upper ends of its search space at once; all at the lower ends."""
        out = []
        for end in (1, 0):
            bones = {}
            for c in self.registration.facial_controls:
                loc, q = channels_at(c, np.array([r[end] for r in (*c.search_space.location,
                                                                   *c.search_space.rotation_euler_deg)]))
                bones[c.name] = {"location": tuple(loc), "rotation_quaternion": tuple(q)}
            out.append(Pose.model_validate({"bones": bones}))
        return out

    def compare_offscreen(self) -> ImageCheck | None:
        """How far the two paths' neutral frames are apart, leaving the offscreen path on; None (and
        Workbench on) where it cannot draw. For registration, which decides the path."""
        self._pending, self._view = False, self._offscreen()
        if self._view is None:
            return None
        reference = render_path.render_rgb(bpy.context.scene)
        drawn = self._draw()
        if drawn is None:
            return None
        diff = np.abs(drawn.astype(np.int16) - reference.astype(np.int16))
        return ImageCheck(mad=round(float(diff.mean()), 4), max=int(diff.max()),
                          share_over_16=round(float((diff.max(axis=2) > 16).mean()), 6))

    def use_workbench(self) -> None:
        """Render with Workbench from now on (until the next load)."""
        self._pending = False
        self._view = None

    # -- poses ------------------------------------------------------------------------------
    def _check(self, pose: Pose) -> None:
        bones = self._arm.pose.bones
        for name, ch in pose.bones.items():
            if name not in bones:
                raise RenderError("unknown_bone", f"bone {name!r} is not in armature {self._arm.name!r}")
            if ch.rotation_quaternion is not None and math.fsum(v * v for v in ch.rotation_quaternion) < 1e-12:
                raise RenderError("bad_value", f"bone {name!r}: rotation_quaternion has zero length")
        for key in pose.shape_keys:
            if key not in self._keys:
                raise RenderError("unknown_shape_key", f"shape key {key!r} is not registered (write MESH/KEY, "
                                                       f"one of: {', '.join(sorted(self._keys)[:8]) or 'none'})")

    def apply(self, pose: Pose) -> None:
        """Set the pose on the armature: listed channels absolute, everything else neutral."""
        self._check(pose)
        bones = self._arm.pose.bones
        for name in self._touched - set(pose.bones):
            loc, rot, scl = self._neutral[name]
            pb = bones[name]
            pb.location, pb.rotation_quaternion, pb.scale = loc, rot, scl
        for name, ch in pose.bones.items():
            pb = bones[name]
            loc, rot, scl = self._neutral[name]
            pb.location = ch.location if ch.location is not None else loc
            pb.rotation_quaternion = (mathutils.Quaternion(ch.rotation_quaternion).normalized()
                                      if ch.rotation_quaternion is not None else rot)
            pb.scale = ch.scale if ch.scale is not None else scl
        self._touched = set(pose.bones)
        for key in self._touched_keys - set(pose.shape_keys):
            kb, neutral = self._keys[key]
            kb.value = neutral
        for key, value in pose.shape_keys.items():
            kb, _ = self._keys[key]
            kb.value = min(max(value, kb.slider_min), kb.slider_max)
        self._touched_keys = set(pose.shape_keys)

    def render_pose(self, pose: Pose) -> np.ndarray:
        """(H, W, 3) uint8 RGB of one pose."""
        if self.registration is None:
            raise RenderError("rig_not_found", "no rig loaded")
        if self._pending:
            self._pending, self._view = False, self._offscreen()
        self.apply(pose)
        drawn = self._draw() if self._view is not None else None
        return drawn if drawn is not None else render_path.render_rgb(bpy.context.scene)

    def _draw(self) -> np.ndarray | None:
        """The offscreen frame of the scene as posed; None after a failed draw (a warning; Workbench from
        then on)."""
        try:
            return self._view.draw()
        except Exception as e:  # noqa: BLE001 - a draw that fails once is not trusted again
            log.warning("offscreen draw failed (%s): rendering with Workbench", untraced(str(e)) or type(e).__name__)
            self._view = None
            return None

    def render(self, folder: Path, rig_id: str, poses: list[Pose], tick=None) -> list[np.ndarray]:
        """Worker entry point: load `folder` unless `rig_id` is current, then render every pose in order.

        The whole batch is checked before any pose renders; tick() (if given) runs between renders.
        """
        if self._rig_id != rig_id or self.registration is None:
            self.load(folder)
            self._rig_id = rig_id
        for p in poses:
            self._check(p)
        out = []
        for p in poses:
            out.append(self.render_pose(p))
            if tick is not None:
                tick()
        return out
