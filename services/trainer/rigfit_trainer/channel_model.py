"""The channel model in PyTorch: control parameters u -> world vertices -> pixels, batched and differentiable,
with the interface of rig_model.TorchRigModel (forward(u, rows=...), project, dtype), for control rigs.

    model = ChannelModel.load(reg_folder)        # channel_model.npz written at registration
    tcm = TorchChannelModel(model, ControlSpace(reg), camera=reg.camera.model_dump())

u maps to deltas as ControlSpace.deltas (d = lo + clip(u, 0, 1) * (hi - lo) on free axes); a space channel
(row name, axis) the model holds moves the vertices by linear * d + quadratic * d^2 (rigfit_proto.
channel_model); a channel it lacks (a channel registration found locked) moves nothing. Shape-key rows count
as channels "MESH/KEY" axis 0 (delta = value - the rig's neutral value). The space's head row, when it is the
model's head control (params.head_row), turns the result about the control's head by its rotation deltas
(Euler XYZ in the control's own axes), each vertex by its `head_follow` share (rigfit_proto.channel_model).
"""

from __future__ import annotations

import numpy as np
import torch

from rigfit_proto.channel_model import ChannelModel, rotation_part

from .params import ControlSpace
from .rig_model import TorchRigModel, euler_xyz_to_quat, quat_to_matrix


class TorchChannelModel(torch.nn.Module):
    """forward(u (B, C, 6), shape_keys=None, rows=None) -> world vertices (B, V, 3); project(world) -> pixels."""

    project = TorchRigModel.project

    def __init__(self, model: ChannelModel, space: ControlSpace, device="cpu", dtype=torch.float64,
                 camera: dict | None = None):
        super().__init__()
        self.model, self.space, self.camera = model, space, camera
        self.device, self.dtype = torch.device(device), dtype
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=dtype, device=self.device)  # noqa: E731
        index = {c: i for i, c in enumerate(model.channels)}
        flat, cols = [], []  # flat index into u's (C * 6) and the model's channel column
        for r, name in enumerate(space.names):
            for axis in range(6):
                p = index.get((name, axis))
                if space.free[r, axis] and p is not None:
                    flat.append(r * 6 + axis)
                    cols.append(p)
        self.n_used = len(cols)
        self.register_buffer("flat", torch.as_tensor(np.asarray(flat, np.int64), device=self.device), persistent=False)
        self.register_buffer("lo", t(space.lo.reshape(-1)), persistent=False)
        self.register_buffer("hi", t(space.hi.reshape(-1)), persistent=False)
        cols = np.asarray(cols, np.int64)
        self.register_buffer("neutral", t(model.neutral), persistent=False)
        self.register_buffer("rows_t", torch.as_tensor(np.asarray(model.rows, np.int64), device=self.device),
                             persistent=False)
        self.register_buffer("lin", t(model.linear[:, :, cols]), persistent=False)  # (R, 3, P')
        self.register_buffer("quad", t(model.quadratic[:, :, cols]), persistent=False)
        # u row-delta -> model-row position: where each vertex row lies among the model's rows (-1: never moves)
        where = np.full(model.n_vertices, -1, np.int64)
        where[np.asarray(model.rows, np.int64)] = np.arange(len(model.rows))
        self._where = where
        head = getattr(space, "head_row", None)
        self.head = head if head is not None and model.has_head and space.names[head] == model.head_bone else None
        if self.head is not None:
            m = np.asarray(model.head_matrix, np.float64)
            self.register_buffer("pivot", t(m[:3, 3]), persistent=False)
            self.register_buffer("frame", t(rotation_part(m)), persistent=False)
            self.register_buffer("follow", t(model.head_follow), persistent=False)

    def _turn(self, u: torch.Tensor, pos: torch.Tensor, sel) -> torch.Tensor:
        """pos (B, N, 3) of the vertex rows `sel` (None: all) turned by the head row of u (B, C, 6)."""
        r = self.head
        lo, hi = self.lo.reshape(-1, 6)[r, 3:], self.hi.reshape(-1, 6)[r, 3:]
        deg = lo + torch.clamp(u[:, r, 3:], 0.0, 1.0) * (hi - lo)  # (B, 3)
        turn = self.frame @ quat_to_matrix(euler_xyz_to_quat(deg)) @ self.frame.T  # (B, 3, 3) world
        turn = turn - torch.eye(3, dtype=self.dtype, device=self.device)
        follow = self.follow if sel is None else self.follow[torch.as_tensor(sel, device=self.device)]
        return pos + follow[None, :, None] * torch.einsum("bij,bnj->bni", turn, pos - self.pivot)

    def deltas(self, u: torch.Tensor) -> torch.Tensor:
        """(B, P') the deltas of the channels this model moves."""
        flat = torch.clamp(u.reshape(u.shape[0], -1), 0.0, 1.0)[:, self.flat]
        return self.lo[self.flat] + flat * (self.hi[self.flat] - self.lo[self.flat])

    def forward(self, u: torch.Tensor, shape_keys: torch.Tensor | None = None,
                rows: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """World positions (B, V, 3) of the model's vertices, or of `rows` (indices into them) only.
        `shape_keys` is refused: key rows of u are channels here."""
        if shape_keys is not None:
            raise ValueError("the channel model takes shape-key values as rows of u, not as shape_keys")
        u = torch.as_tensor(u, dtype=self.dtype, device=self.device)
        if u.dim() == 2:
            u = u[None]
        batch = u.shape[0]
        d = self.deltas(u)  # (B, P')
        moved = torch.einsum("rip,bp->bri", self.lin, d) + torch.einsum("rip,bp->bri", self.quad, d * d)
        if rows is None:
            out = self.neutral.expand(batch, -1, -1).clone()
            out = out.index_copy(1, self.rows_t, self.neutral[self.rows_t] + moved) if len(self.rows_t) else out
            return out if self.head is None else self._turn(u, out, None)
        sel = np.asarray(rows.cpu().numpy() if isinstance(rows, torch.Tensor) else rows, np.int64)
        pos = self._where[sel]
        out = self.neutral[torch.as_tensor(sel, device=self.device)].expand(batch, -1, -1).clone()
        hit = np.flatnonzero(pos >= 0)
        if len(hit):
            add = torch.zeros(batch, len(sel), 3, dtype=self.dtype, device=self.device)
            out = out + add.index_copy(1, torch.as_tensor(hit, device=self.device),
                                       moved[:, torch.as_tensor(pos[hit], device=self.device)])
        return out if self.head is None else self._turn(u, out, sel)
