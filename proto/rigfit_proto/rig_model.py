"""The rig model: what linear blend skinning + shape keys need to reproduce a rig's deformation outside
Blender (numpy only; no bpy, no torch). Saved as `rig_model.npz` in the registration folder.

Written by the renderer at registration (`rigfit_renderer.rig_model_export`), which also checks it against
Blender's evaluated mesh and records the result in registration.json `rig_model` ({"exact", "max_error",
"reason"}). Read by the trainer (`rigfit_trainer.rig_model.TorchRigModel`).

Bones come parents first. Matrices are 4x4 float64:

* `bone_rest[b]`: Blender `bone.matrix_local` (armature space, rest pose);
* `bone_basis[b]`: the neutral `pose_bone.matrix_basis` (loc/rot/scale channels as imported);
* `bone_pose[b]`: Blender's neutral `pose_bone.matrix` (armature space, constraints included);
* `bone_fixed[b]`: the bone's pose is taken from `bone_pose` instead of forward kinematics (it has
  constraints or drivers; the export says in `reason` when such a bone depends on facial controls).

Forward kinematics, bones in order: `pose[b] = pose[p] @ inv(rest[p]) @ rest[b] @ basis[b]` (p = parent;
a root: `rest[b] @ basis[b]`); fixed bones: `pose[b] = bone_pose[b]`.

Skinning (Blender's Armature modifier, linear blend): a vertex's rest coordinate `co` (mesh local; the
pre-armature coordinates: basis shape + shape-key mix) goes to armature space, is blended there and comes out
in world space:
    v_world = M_arm @ sum_k w_k (pose[i_k] @ inv(rest[i_k])) @ inv(M_arm) @ M_mesh @ co
with the normalised weights `weight_value` (rows sum to 1; a vertex whose deform weights total <= 1e-4 has
all zeros and stays at rest, as in Blender).

Shape keys (relative keys): `co = rest_co + sum_s (value_s - key_neutral_s) * delta_s`, `delta_s` stored
sparse (`key_vertex`, `key_delta`, rows `key_offsets[s]:key_offsets[s+1]`), vertex rows global across meshes
(mesh m holds rows `mesh_offsets[m]:mesh_offsets[m+1]`); a key's vertex-group weight is baked into its delta.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

FORMAT = "rigfit.rig_model/1"
FILENAME = "rig_model.npz"
ZERO_WEIGHT = 1e-4  # Blender's Armature modifier leaves a vertex at rest when its deform weights sum to <= this


class RigModelError(ValueError):
    """A rig_model.npz that cannot be used (missing, unreadable, wrong format, missing arrays)."""


@dataclass
class RigModel:
    bone_names: np.ndarray  # (B,) str, parents before children
    bone_parent: np.ndarray  # (B,) int64, -1 for a root
    bone_rest: np.ndarray  # (B, 4, 4) bone.matrix_local
    bone_basis: np.ndarray  # (B, 4, 4) neutral pose_bone.matrix_basis
    bone_pose: np.ndarray  # (B, 4, 4) neutral pose_bone.matrix (Blender's, constraints included)
    bone_fixed: np.ndarray  # (B,) bool: pose taken from bone_pose, not from forward kinematics
    armature_world: np.ndarray  # (4, 4)
    mesh_names: np.ndarray  # (M,) str
    mesh_world: np.ndarray  # (M, 4, 4)
    mesh_offsets: np.ndarray  # (M + 1,) int64 vertex rows of each mesh
    rest_co: np.ndarray  # (V, 3) mesh-local coordinates the Armature modifier receives at neutral
    weight_index: np.ndarray  # (V, K) int64 bone rows (0 where the weight is 0)
    weight_value: np.ndarray  # (V, K) float64 normalised weights
    key_names: np.ndarray  # (S,) str "MESH/KEY"
    key_mesh: np.ndarray  # (S,) int64 mesh row
    key_neutral: np.ndarray  # (S,) float64 values at neutral
    key_range: np.ndarray  # (S, 2) slider min, max
    key_offsets: np.ndarray  # (S + 1,) int64 rows into key_vertex / key_delta
    key_vertex: np.ndarray  # (N,) int64 global vertex rows
    key_delta: np.ndarray  # (N, 3) float64 mesh-local deltas (key - relative key) x vertex-group weight

    # -- helpers ---------------------------------------------------------------------------------------
    @property
    def bones(self) -> list[str]:
        return [str(b) for b in self.bone_names]

    @property
    def meshes(self) -> list[str]:
        return [str(m) for m in self.mesh_names]

    @property
    def shape_keys(self) -> list[str]:
        return [str(k) for k in self.key_names]

    @property
    def n_vertices(self) -> int:
        return int(self.mesh_offsets[-1])

    def bone_index(self, name: str) -> int:
        names = self.bones
        if name not in names:
            raise KeyError(f"bone {name!r} is not in the rig model")
        return names.index(name)

    def vertex_mesh(self) -> np.ndarray:
        """(V,) mesh row of every vertex."""
        return np.repeat(np.arange(len(self.mesh_names)), np.diff(self.mesh_offsets))

    def rest_armature(self) -> np.ndarray:
        """(V, 3) rest coordinates in armature space: inv(M_arm) @ M_mesh @ co."""
        out = np.empty_like(self.rest_co)
        inv_arm = np.linalg.inv(self.armature_world)
        for m in range(len(self.mesh_names)):
            a, b = self.mesh_offsets[m], self.mesh_offsets[m + 1]
            t = inv_arm @ self.mesh_world[m]
            out[a:b] = self.rest_co[a:b] @ t[:3, :3].T + t[:3, 3]
        return out

    def key_dense(self, s: int) -> np.ndarray:
        """(V, 3) the delta of shape key s on all vertex rows."""
        d = np.zeros_like(self.rest_co)
        a, b = self.key_offsets[s], self.key_offsets[s + 1]
        d[self.key_vertex[a:b]] = self.key_delta[a:b]
        return d

    # -- files -----------------------------------------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / FILENAME
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        for name in ("bone_names", "mesh_names", "key_names"):
            arrays[name] = np.asarray([str(s) for s in arrays[name]], dtype=np.str_).reshape(-1)
        np.savez(path, format=np.array(FORMAT), **arrays)
        return path

    @classmethod
    def load(cls, folder_or_file: str | Path) -> "RigModel":
        """Read `folder/rig_model.npz` (or the npz itself). Raises RigModelError with a one-line reason."""
        p = Path(folder_or_file)
        path = p / FILENAME if p.is_dir() else p
        if not path.is_file():
            raise RigModelError(f"{path} does not exist: register the rig again (rigfit register) to export it")
        with open(path, "rb") as f:
            if f.read(4) != b"PK\x03\x04":
                raise RigModelError(f"{path} is not a readable npz (not a zip archive)")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays need pickle: refused
            raise RigModelError(f"{path} holds pickled (object) arrays, refused: {e}") from None
        except Exception as e:  # noqa: BLE001 - not an npz at all
            raise RigModelError(f"{path} is not a readable npz: {e}") from None
        fmt = str(data.pop("format", ""))
        if fmt != FORMAT:
            raise RigModelError(f"{path} has format {fmt or '(none)'!r}, expected {FORMAT!r}")
        missing = [f.name for f in fields(cls) if f.name not in data]
        if missing:
            raise RigModelError(f"{path} lacks arrays: {', '.join(missing)}")
        model = cls(**{f.name: data[f.name] for f in fields(cls)})
        model.validate()
        return model

    def validate(self) -> None:
        b, v = len(self.bone_names), int(self.mesh_offsets[-1]) if len(self.mesh_offsets) else 0
        checks = [
            (self.bone_parent.shape == (b,), "bone_parent"),
            (all(0 <= self.bone_parent[i] < i or self.bone_parent[i] == -1 for i in range(b)),
             "bone_parent (parents must come before children)"),
            (self.bone_rest.shape == (b, 4, 4) and self.bone_basis.shape == (b, 4, 4)
             and self.bone_pose.shape == (b, 4, 4) and self.bone_fixed.shape == (b,), "bone matrices"),
            (self.mesh_world.shape == (len(self.mesh_names), 4, 4)
             and self.mesh_offsets.shape == (len(self.mesh_names) + 1,), "mesh arrays"),
            (self.rest_co.shape == (v, 3), "rest_co"),
            (self.weight_index.shape == self.weight_value.shape and self.weight_index.shape[:1] == (v,), "weights"),
            (self.key_offsets.shape == (len(self.key_names) + 1,) and self.key_delta.shape == (len(self.key_vertex), 3),
             "shape keys"),
        ]
        bad = [name for ok, name in checks if not ok]
        if bad:
            raise RigModelError(f"rig model arrays are inconsistent: {', '.join(bad)}")


# -- the reference evaluator (numpy) -------------------------------------------------------------------------
def _basis_array(model: RigModel, bone_basis) -> np.ndarray:
    basis = model.bone_basis.copy()
    if bone_basis is None:
        return basis
    if isinstance(bone_basis, dict):
        names = {n: i for i, n in enumerate(model.bones)}
        for name, m in bone_basis.items():
            if name not in names:
                raise KeyError(f"bone {name!r} is not in the rig model")
            basis[names[name]] = np.asarray(m, np.float64)
        return basis
    arr = np.asarray(bone_basis, np.float64)
    if arr.shape != basis.shape:
        raise ValueError(f"bone_basis has shape {arr.shape}, expected {basis.shape}")
    return arr


def pose_matrices(model: RigModel, bone_basis=None) -> np.ndarray:
    """(B, 4, 4) armature-space pose matrices of all bones (forward kinematics; fixed bones as exported)."""
    basis = _basis_array(model, bone_basis)
    rest, parent = model.bone_rest, model.bone_parent
    pose = np.empty_like(rest)
    for b in range(len(rest)):
        if model.bone_fixed[b]:
            pose[b] = model.bone_pose[b]
        elif parent[b] < 0:
            pose[b] = rest[b] @ basis[b]
        else:
            p = parent[b]
            pose[b] = pose[p] @ np.linalg.solve(rest[p], rest[b]) @ basis[b]
    return pose


def evaluate(model: RigModel, bone_basis=None, shape_key_values: dict | None = None) -> list[np.ndarray]:
    """World vertex positions (V_m, 3) per mesh for a pose.

    bone_basis: {bone: 4x4 matrix_basis} (missing bones neutral) or a (B, 4, 4) array; shape_key_values:
    {"MESH/KEY": value} (missing keys neutral).
    """
    co = model.rest_co.copy()
    if shape_key_values:
        names = {n: i for i, n in enumerate(model.shape_keys)}
        for key, value in shape_key_values.items():
            if key not in names:
                raise KeyError(f"shape key {key!r} is not in the rig model")
            s = names[key]
            a, b = model.key_offsets[s], model.key_offsets[s + 1]
            co[model.key_vertex[a:b]] += (float(value) - model.key_neutral[s]) * model.key_delta[a:b]
    pose = pose_matrices(model, bone_basis)
    skin = pose @ np.linalg.inv(model.bone_rest)  # (B, 4, 4)
    inv_arm = np.linalg.inv(model.armature_world)
    out = []
    for m in range(len(model.mesh_names)):
        a, b = model.mesh_offsets[m], model.mesh_offsets[m + 1]
        t = inv_arm @ model.mesh_world[m]
        p = co[a:b] @ t[:3, :3].T + t[:3, 3]  # armature space
        w, idx = model.weight_value[a:b], model.weight_index[a:b]
        blend = np.einsum("vk,vkij->vij", w, skin[idx][:, :, :3, :])  # (V, 3, 4)
        rest_w = 1.0 - w.sum(axis=1)  # 0 for normalised rows, 1 for unweighted vertices
        q = np.einsum("vij,vj->vi", blend[:, :, :3], p) + blend[:, :, 3] + rest_w[:, None] * p
        arm = model.armature_world
        out.append(q @ arm[:3, :3].T + arm[:3, 3])
    return out
