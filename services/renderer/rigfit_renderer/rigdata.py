"""Reading a rig's data out of Blender into numpy: hierarchy, normalised weights, evaluated vertices."""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from .naming import BoneTree


def bone_tree(arm: bpy.types.Object) -> BoneTree:
    return BoneTree({b.name: (b.parent.name if b.parent else None) for b in arm.data.bones})


@dataclass
class MeshWeights:
    """One skinned mesh's weights, normalised as the Armature modifier does (deform bones only)."""

    mesh: str
    bones: list[str]  # column names
    weights: np.ndarray  # (V, B) float32, rows sum to 1 where any deform weight exists, else 0

    def column(self, bone: str) -> np.ndarray:
        """(V,) weights of one bone (zeros if the mesh has no group for it)."""
        if bone in self.bones:
            return self.weights[:, self.bones.index(bone)]
        return np.zeros(self.weights.shape[0], np.float32)


def mesh_weights(arm: bpy.types.Object, mesh_names: list[str]) -> list[MeshWeights]:
    deform = {b.name for b in arm.data.bones if b.use_deform}
    out = []
    for name in mesh_names:
        obj = bpy.data.objects[name]
        groups = {g.index: g.name for g in obj.vertex_groups if g.name in deform}
        cols = sorted(set(groups.values()))
        col_of = {gi: cols.index(gn) for gi, gn in groups.items()}
        w = np.zeros((len(obj.data.vertices), len(cols)), np.float32)
        for v in obj.data.vertices:
            for g in v.groups:
                c = col_of.get(g.group)
                if c is not None and g.weight > 0:
                    w[v.index, c] += g.weight
        total = w.sum(axis=1, keepdims=True)
        np.divide(w, total, out=w, where=total > 0)
        out.append(MeshWeights(name, cols, w))
    return out


def evaluated_positions(mesh_names: list[str]) -> np.ndarray:
    """(N, 3) float64 world positions of the evaluated (deformed) meshes, concatenated in order."""
    bpy.context.view_layer.update()
    dg = bpy.context.evaluated_depsgraph_get()
    parts = []
    for name in mesh_names:
        obj = bpy.data.objects[name].evaluated_get(dg)
        me = obj.to_mesh()
        co = np.empty(len(me.vertices) * 3, np.float64)
        me.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        mw = np.array(obj.matrix_world, np.float64)
        parts.append(co @ mw[:3, :3].T + mw[:3, 3])
        obj.to_mesh_clear()
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def subtree_weight(weights: list[MeshWeights], bones: set[str]) -> np.ndarray:
    """(N,) summed normalised weight of a set of bones per vertex, all meshes concatenated."""
    return np.concatenate([
        sum((mw.column(b) for b in bones if b in mw.bones), np.zeros(mw.weights.shape[0], np.float32))
        for mw in weights
    ]) if weights else np.zeros(0)


def own_weight(weights: list[MeshWeights], bone: str) -> np.ndarray:
    """(N,) the bone's own normalised weight, all meshes concatenated."""
    return np.concatenate([mw.column(bone) for mw in weights]) if weights else np.zeros(0)
