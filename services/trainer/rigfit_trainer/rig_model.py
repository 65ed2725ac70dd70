"""The rig model in PyTorch: control parameters u -> deformed world vertices -> pixels, batched and
differentiable (linear blend skinning + shape keys, rigfit_proto.rig_model's reference semantics).

    model = RigModel.load(reg_folder)            # rig_model.npz written at registration
    trm = TorchRigModel(model, ControlSpace(reg), camera=reg.camera.model_dump())
    world = trm(u)                               # u (B, C, 6) in [0, 1] (bone rows, key rows) -> (B, V, 3)
    px = trm.project(world)                      # (B, V, 2), pixel (0, 0) top-left

Use it where registration.json `rig_model.exact` is true, or `rig_model.kind` is "lbs" (an approximation that
registration measured; renders correct it). Otherwise channel_model.py's model, or render-only methods.
u maps to channels as ControlSpace does: d = lo + clip(u, 0, 1) * (hi - lo) on free axes (0 elsewhere);
bone rows: location = neutral_loc + d[:3], rotation = q_neutral * q(Euler XYZ d[3:] degrees); matrix_basis =
T(location) R(rotation) S(neutral scale). Bones that are not controls keep their neutral basis; only the
controls' subtrees are recomputed (the rest of the pose is constant). Shape-key rows (a space with
`key_names`): value = space.key_neutral + d[0], clipped to the rig model's slider range (as the renderer
clips it), mapped to the model's keys by name; keys the space lacks stay at the model's neutral. An explicit
`shape_keys` (B, S) argument (the model's key order) replaces the key rows' values for all keys.
"""

from __future__ import annotations

import numpy as np
import torch

from rigfit_proto.rig_model import RigModel, pose_matrices

from .params import ControlSpace


def euler_xyz_to_quat(deg: torch.Tensor) -> torch.Tensor:
    """(..., 3) Euler XYZ degrees -> (..., 4) w-first quaternions (as params.euler_xyz_to_quat)."""
    h = torch.deg2rad(deg) / 2
    c, s = torch.cos(h), torch.sin(h)
    cx, cy, cz = c.unbind(-1)
    sx, sy, sz = s.unbind(-1)
    return torch.stack([cx * cy * cz + sx * sy * sz, sx * cy * cz - cx * sy * sz,
                        cx * sy * cz + sx * cy * sz, cx * cy * sz - sx * sy * cz], dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) w-first quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


DENSE_MAX = 1 << 24  # vertices x bones up to which the weights are also kept as a dense matrix (128 MiB float64)


class TorchRigModel(torch.nn.Module):
    """forward(u (B, C, 6), shape_keys (B, S) or None) -> world vertices (B, V, 3); project(world) -> pixels.

    Raises ValueError when the space has a shape-key row the rig model lacks."""

    def __init__(self, model: RigModel, space: ControlSpace, device="cpu", dtype=torch.float64,
                 camera: dict | None = None, vertices: np.ndarray | None = None):
        super().__init__()
        self.model, self.space, self.camera = model, space, camera
        self.device, self.dtype = torch.device(device), dtype
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=dtype, device=self.device)  # noqa: E731
        nb = len(model.bone_names)
        rest, parent, fixed = model.bone_rest, model.bone_parent, model.bone_fixed
        self.n_bones = space.n_bones  # rows 0..n_bones-1 of u are bones, the rest shape keys
        self.ctrl = [model.bone_index(n) for n in space.names[:self.n_bones]]
        key_names = list(space.key_names)
        lacking = [k for k in key_names if k not in model.shape_keys]
        if lacking:
            raise ValueError(f"the rig model has no shape key {', '.join(lacking[:4])} (known: "
                             f"{', '.join(model.shape_keys[:8]) or 'none'}): register the rig again")
        self.key_cols = [model.shape_keys.index(k) for k in key_names]  # model key of each key row
        ctrl_of = {b: c for c, b in enumerate(self.ctrl)}
        # bones to recompute: the controls and their descendants (bones whose pose is exported as fixed stay)
        moving = np.zeros(nb, bool)
        for b in range(nb):
            moving[b] = not fixed[b] and (b in ctrl_of or (parent[b] >= 0 and moving[parent[b]]))
        self.moving = np.flatnonzero(moving)
        local = np.stack([np.linalg.solve(rest[p], rest[b]) if p >= 0 else rest[b] for b, p in enumerate(parent)])
        neutral_pose = pose_matrices(model)
        self._plan = [(int(b), int(parent[b]), bool(parent[b] >= 0 and moving[parent[b]]), ctrl_of.get(int(b)))
                      for b in self.moving]
        self.register_buffer("local", t(local), persistent=False)
        self.register_buffer("basis0", t(model.bone_basis), persistent=False)
        self.register_buffer("pose0", t(neutral_pose), persistent=False)
        rest_inv = np.linalg.inv(rest)
        self.register_buffer("rest_inv", t(rest_inv), persistent=False)
        self.register_buffer("skin0", t(neutral_pose @ rest_inv), persistent=False)
        self.register_buffer("lo", t(space.lo), persistent=False)
        self.register_buffer("hi", t(space.hi), persistent=False)
        self.register_buffer("free", torch.as_tensor(space.free, device=self.device), persistent=False)
        self.register_buffer("loc0", t(space.neutral_loc), persistent=False)
        self.register_buffer("rot0", t(space.neutral_rot), persistent=False)
        cb = model.bone_basis[self.ctrl] if self.ctrl else np.zeros((0, 4, 4))
        self.register_buffer("scale0", t(np.linalg.norm(cb[:, :3, :3], axis=1)), persistent=False)  # (C, 3)
        # vertices (optionally a subset), in armature space, with shape-key deltas in armature space
        rows = np.arange(model.n_vertices) if vertices is None else np.asarray(vertices, np.int64)
        self.rows = rows
        inv_arm = np.linalg.inv(model.armature_world)
        vm = model.vertex_mesh()[rows]
        A = np.stack([inv_arm @ model.mesh_world[m] for m in range(len(model.mesh_names))]) if len(model.mesh_names) \
            else np.zeros((0, 4, 4))
        p_arm = model.rest_armature()[rows]
        keys = np.zeros((len(model.key_names), len(rows), 3))
        where = {r: i for i, r in enumerate(rows)}
        for s in range(len(model.key_names)):
            a, b = model.key_offsets[s], model.key_offsets[s + 1]
            for r, dlt in zip(model.key_vertex[a:b], model.key_delta[a:b]):
                i = where.get(int(r))
                if i is not None:
                    keys[s, i] = A[vm[i], :3, :3] @ dlt
        self.register_buffer("p_arm", t(p_arm), persistent=False)
        self.register_buffer("key_delta", t(keys), persistent=False)  # (S, V, 3)
        self.register_buffer("key_neutral", t(model.key_neutral), persistent=False)
        # key rows: value = the space's neutral value + delta, clipped to the model's slider range, written into
        # the model's key order at key_cols (the other keys stay at the model's neutral)
        kc = np.asarray(self.key_cols, np.int64)
        key_range = np.asarray(model.key_range, np.float64).reshape(-1, 2)
        self.register_buffer("key_cols_t", torch.as_tensor(kc, device=self.device), persistent=False)
        self.register_buffer("row_key_neutral", t(space.key_neutral), persistent=False)
        self.register_buffer("row_key_min", t(key_range[kc, 0]), persistent=False)
        self.register_buffer("row_key_max", t(key_range[kc, 1]), persistent=False)
        self.register_buffer("w", t(model.weight_value[rows]), persistent=False)
        self.register_buffer("w_rest", t(1.0 - model.weight_value[rows].sum(axis=1)), persistent=False)
        self.register_buffer("w_idx", torch.as_tensor(model.weight_index[rows], device=self.device), persistent=False)
        # the same weights as a dense (V, bones) matrix when it is small: the blend is then one matmul (much
        # faster than the gather for the large batches of a Jacobian)
        dense = None
        if len(rows) * nb <= DENSE_MAX:
            dense = torch.zeros(len(rows), nb, dtype=dtype, device=self.device)
            dense.scatter_add_(1, self.w_idx, self.w)
        self.register_buffer("w_dense", dense, persistent=False)
        self.register_buffer("arm", t(model.armature_world), persistent=False)

    # -- parameters -> bone matrices ----------------------------------------------------------------
    def deltas(self, u: torch.Tensor) -> torch.Tensor:
        """(B, C, 6) deltas (metres, degrees), as ControlSpace.deltas."""
        u = torch.clamp(u, 0.0, 1.0)
        return torch.where(self.free, self.lo + u * (self.hi - self.lo), torch.zeros_like(u))

    def control_basis(self, u: torch.Tensor) -> torch.Tensor:
        """(B, C, 4, 4) matrix_basis of the controls (the bone rows of u)."""
        d = self.deltas(u)
        if self.key_cols:
            d = d[..., :self.n_bones, :]
        loc = self.loc0 + d[..., :3]
        q = quat_mul(self.rot0.expand(d.shape[:-1] + (4,)), euler_xyz_to_quat(d[..., 3:]))
        rs = quat_to_matrix(q) * self.scale0[:, None, :]
        top = torch.cat([rs, loc[..., None]], dim=-1)  # (B, C, 3, 4)
        bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], dim=-2)

    def skin_matrices(self, u: torch.Tensor) -> torch.Tensor:
        """(B, nb, 4, 4) pose[b] @ inv(rest[b]) for every bone."""
        batch = u.shape[0]
        basis = self.control_basis(u)
        poses: dict[int, torch.Tensor] = {}
        for b, p, p_moving, c in self._plan:
            parent_pose = poses[p] if p_moving else (self.pose0[p] if p >= 0 else None)
            m = self.local[b] if parent_pose is None else parent_pose @ self.local[b]
            poses[b] = m @ (basis[:, c] if c is not None else self.basis0[b])
        skin = self.skin0.expand(batch, -1, -1, -1).clone()
        if poses:
            idx = torch.as_tensor(self.moving, device=skin.device)
            moved = torch.stack([poses[int(b)].expand(batch, 4, 4) for b in self.moving], dim=1)
            skin[:, idx] = moved @ self.rest_inv[idx]
        return skin

    # -- the mesh ---------------------------------------------------------------------------------------
    def forward(self, u: torch.Tensor, shape_keys: torch.Tensor | None = None,
                rows: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """World positions (B, V, 3) of this model's vertices, or of `rows` (indices into them) only."""
        u = torch.as_tensor(u, dtype=self.dtype, device=self.device)
        if u.dim() == 2:
            u = u[None]
        sel = slice(None) if rows is None else torch.as_tensor(np.asarray(rows, np.int64), device=self.device)
        skin = self.skin_matrices(u)  # (B, nb, 4, 4)
        p = self.p_arm[sel].expand(u.shape[0], -1, -1)
        if shape_keys is None and self.key_cols:  # the values of u's key rows
            value = self.row_key_neutral + self.deltas(u)[:, self.n_bones:, 0]  # (B, K)
            value = torch.clamp(value, self.row_key_min, self.row_key_max)  # full gradient on the bounds
            shape_keys = self.key_neutral.expand(u.shape[0], -1).index_copy(1, self.key_cols_t, value)  # (B, S)
        if shape_keys is not None and self.key_delta.shape[0]:
            sk = torch.as_tensor(shape_keys, dtype=self.dtype, device=self.device).reshape(u.shape[0], -1)
            p = p + torch.einsum("bs,svi->bvi", sk - self.key_neutral, self.key_delta[:, sel])
        if self.w_dense is not None:  # (V, nb) x (B, nb, 12) -> (B, V, 3, 4)
            nb = skin.shape[1]
            blend = torch.einsum("vn,bnk->bvk", self.w_dense[sel], skin[:, :, :3, :].reshape(u.shape[0], nb, 12))
            blend = blend.reshape(u.shape[0], -1, 3, 4)
        else:
            m = skin[:, self.w_idx[sel], :3, :]  # (B, V, K, 3, 4)
            blend = torch.einsum("vk,bvkij->bvij", self.w[sel], m)
        q = torch.einsum("bvij,bvj->bvi", blend[..., :3], p) + blend[..., 3] + self.w_rest[sel][:, None] * p
        return q @ self.arm[:3, :3].T + self.arm[:3, 3]

    def project(self, world: torch.Tensor, camera: dict | None = None) -> torch.Tensor:
        """(..., 3) world points -> (..., 2) pixels (x right, y down, (0, 0) top-left), as metric.project."""
        cam = camera or self.camera
        if cam is None:
            raise ValueError("no camera: pass camera= (registration.camera.model_dump()) to TorchRigModel or project")
        m = torch.as_tensor(np.asarray(cam["matrix_world"], np.float64), dtype=world.dtype, device=world.device)
        w, h = cam["resolution"]
        local = (world - m[:3, 3]) @ m[:3, :3]
        if cam["type"] == "ORTHO":
            s = cam["ortho_scale"] / max(w, h)
            return torch.stack([local[..., 0] / s + w / 2, h / 2 - local[..., 1] / s], dim=-1)
        depth = torch.clamp(-local[..., 2], min=1e-12)
        f = cam["lens_mm"] / cam["sensor_width_mm"] * max(w, h)
        return torch.stack([w / 2 + f * local[..., 0] / depth, h / 2 - f * local[..., 1] / depth], dim=-1)
