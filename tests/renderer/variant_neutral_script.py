"""Run in a subprocess by test_rig_variants.py: the neutral mesh of size variants of a rig whose neutral pose
moves bones away from rest by a location (what an FBX import leaves in the pose).

Usage: python variant_neutral_script.py RIG WORK_DIR OUT.json VARIANT [VARIANT ...]
Writes {variant: max distance, in face heights, of the variant's evaluated neutral vertices from the base's
(the base's scaled by S for `applied:S`)}, plus "offset": how far the posed location moves the base's mesh.
"""

import json
import sys
import tempfile
from pathlib import Path

import bpy
import numpy as np

from rigfit_renderer.importer import import_rig
from rigfit_renderer.variants import _face_bones, make_variant


def neutral_vertices(path: Path) -> np.ndarray:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with tempfile.TemporaryDirectory() as tmp:
        r = import_rig(path, tmp)
        dg = bpy.context.evaluated_depsgraph_get()
        out = []
        for name in sorted(r.skinned_meshes):
            o = bpy.data.objects[name].evaluated_get(dg)
            me = o.to_mesh()
            co = np.empty(len(me.vertices) * 3)
            me.vertices.foreach_get("co", co)
            mw = np.array(o.matrix_world)
            out.append(co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3])
            o.to_mesh_clear()
        return np.concatenate(out)


def main() -> None:
    rig, work, out, variants = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4:]
    rest = neutral_vertices(rig)
    face_height = float(np.ptp(rest[:, 2]))  # the whole character's height is enough to scale a tolerance
    with tempfile.TemporaryDirectory() as tmp:
        r = import_rig(rig, tmp)
        arm = r.armature_object
        _, face = _face_bones(arm, r.skinned_meshes)
        for b in face[:4]:  # a location of 0.5% of the character's height in the bones' own units
            arm.pose.bones[b].location = (0.0, 0.005 * face_height / arm.matrix_world.to_scale()[0], 0.0)
        posed = work / "posed_location.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(posed), check_existing=False, compress=False)
    base = neutral_vertices(posed)
    result = {"offset": float(np.linalg.norm(base - rest, axis=1).max() / face_height)}
    for v in variants:
        f = work / f"{v.replace(':', '_')}.blend"
        make_variant(posed, v, f)
        got = neutral_vertices(f)
        want = base * float(v.split(":")[1]) if v.startswith("applied:") else base
        result[v] = float(np.linalg.norm(got - want, axis=1).max() / face_height)
    out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
