"""Run by test_offscreen.py in a subprocess: REG_DIR [SEED] -> one JSON line comparing the engine's frames
(the registration's image path) with Workbench's, at neutral and at random poses of the controls."""

import json
import sys
from pathlib import Path

import bpy
import cv2
import mathutils
import numpy as np

from rigfit_proto.pose import BoneChannels, Pose
from rigfit_renderer import render as workbench
from rigfit_renderer.engine import BlenderEngine

folder, seed = Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 0
mode = sys.argv[3] if len(sys.argv) > 3 else "plain"  # plain | lean (as a render worker) | broken_draw
engine = BlenderEngine(lean=mode == "lean")
reg = engine.load(folder)
rng = np.random.default_rng(seed)


def random_pose() -> Pose:
    """Every control rotated by 70% of a random draw from its search space (contract convention)."""
    bones = {}
    for c in reg.facial_controls:
        lo, hi = np.array(c.search_space.rotation_euler_deg, float).T
        euler = mathutils.Euler(np.radians(rng.uniform(lo, hi) * 0.7).tolist(), "XYZ")
        q0 = mathutils.Quaternion(c.neutral.rotation_quaternion)
        bones[c.name] = BoneChannels(rotation_quaternion=tuple(q0 @ euler.to_quaternion()))
    return Pose(bones=bones)


def both(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    drawn = engine.render_pose(pose).astype(np.int16)
    return drawn, workbench.render_rgb(bpy.context.scene).astype(np.int16)


if mode == "broken_draw":  # the first draw works, every later one raises: Workbench from then on
    engine.render_pose(Pose())

    def broken():
        raise RuntimeError("simulated GPU failure")

    engine._view.draw = broken
neutral_png = cv2.imread(str(folder / "neutral.png"))[:, :, ::-1].astype(np.int16)
d0, w0 = both(Pose())
rows = []
for _ in range(4):
    d, w = both(random_pose())
    moved_d, moved_w = np.abs(d - d0).max(axis=2) > 24, np.abs(w - w0).max(axis=2) > 24
    union = (moved_d | moved_w).sum()
    rows.append({"mad": float(np.abs(d - w).mean()), "moved_px": int(moved_w.sum()),
                 "moved_iou": float((moved_d & moved_w).sum() / union) if union else 1.0})
print(json.dumps({"engine": reg.render.engine, "offscreen_on": engine._view is not None,
                  "neutral_png_is_engine_frame": bool((neutral_png == d0).all()),
                  "neutral_png_is_workbench_frame": bool((neutral_png == w0).all()),
                  "neutral_mad": float(np.abs(d0 - w0).mean()), "posed": rows}))
