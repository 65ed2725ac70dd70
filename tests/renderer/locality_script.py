"""Run in a subprocess by test_registration.py: renders single-control poses of a registration.

Usage: python locality_script.py REG_DIR OUT.json
For each facial control: pose it at SCALE (default 0.35) of the top corner of its search space, render,
and record how many changed pixels fall inside the dilated impact maps of that control and its
descendant controls, and inside its dilated influence map.
Also renders two fresh random poses twice each and records whether the images are identical.
"""

import json
import sys
from pathlib import Path

import bpy  # noqa: F401  (makes mathutils importable)
import cv2
import mathutils
import numpy as np

from rigfit_proto.pose import BoneChannels, Pose
from rigfit_renderer.engine import BlenderEngine

DILATE_PX = 5
SCALE = float(sys.argv[3]) if len(sys.argv) > 3 else 0.35


def control_pose(engine, control, scale=1.0):
    pb = engine._arm.pose.bones[control.name]
    ss = control.search_space
    loc = [pb.location[i] + scale * ss.location[i][1] for i in range(3)]
    e = mathutils.Euler([np.radians(scale * r[1]) for r in ss.rotation_euler_deg], "XYZ")
    q = pb.rotation_quaternion @ e.to_quaternion()
    return BoneChannels(location=tuple(loc), rotation_quaternion=tuple(q))


def descendants(tree, name):
    def find(node):
        if node["name"] == name:
            return node
        for c in node["children"]:
            f = find(c)
            if f:
                return f
        return None

    out, stack = [], [find(tree)]
    while stack:
        n = stack.pop()
        out.append(n["name"])
        stack.extend(n["children"])
    return out


def main(reg_dir, out_path):
    reg_dir = Path(reg_dir)
    engine = BlenderEngine()
    reg = engine.load(reg_dir)
    tree = json.loads((reg_dir / "registration.json").read_text())["impact_tree"]
    neutral = engine.render_pose(Pose()).astype(np.int16)
    maps = {c.name: cv2.imread(str(reg_dir / c.impact_map), cv2.IMREAD_UNCHANGED) for c in reg.facial_controls}
    infl = {c.name: cv2.imread(str(reg_dir / c.influence_map), cv2.IMREAD_UNCHANGED) for c in reg.facial_controls}
    kernel = np.ones((2 * DILATE_PX + 1, 2 * DILATE_PX + 1), np.uint8)
    result = {"controls": {}}
    for c in reg.facial_controls:
        img = engine.render_pose(Pose(bones={c.name: control_pose(engine, c, scale=SCALE)})).astype(np.int16)
        changed = np.abs(img - neutral).max(axis=2) > 8
        region = np.zeros(changed.shape, bool)
        for d in descendants(tree, c.name):
            region |= maps[d] > 0
        region = cv2.dilate(region.astype(np.uint8), kernel) > 0
        influence = cv2.dilate((infl[c.name] > 0).astype(np.uint8), kernel) > 0
        n = int(changed.sum())
        result["controls"][c.name] = {"changed": n, "inside": int((changed & region).sum()),
                                      "inside_influence": int((changed & influence).sum()),
                                      "map_pixels": int((maps[c.name] > 0).sum())}
    rng = np.random.default_rng(7)
    same = []
    for _ in range(2):
        bones = {}
        for c in reg.facial_controls:
            bones[c.name] = control_pose(engine, c, scale=float(rng.uniform(-1, 1)))
        pose = Pose(bones=bones)
        a = engine.render_pose(pose)
        engine.render_pose(Pose())
        b = engine.render_pose(pose)
        same.append(bool(np.array_equal(a, b)) and bool(np.abs(a.astype(int) - neutral).max() > 0))
    result["repeat_identical"] = same
    Path(out_path).write_text(json.dumps(result))


if __name__ == "__main__":
    main(*sys.argv[1:3])
