"""The fitting parameters: 6 values per facial control in the unit range (no bpy, no torch).

For control c, axes 0-2 are location deltas (metres, bone-local) and 3-5 rotation deltas (Euler XYZ,
degrees), each mapped linearly from u in [0, 1] to its search-space range [lo, hi] (CONTRACT.md):
delta = lo + u * (hi - lo). The neutral pose is u = u_neutral (delta 0; 0.5 for symmetric ranges). A channel
with lo == hi (locked, or ineffective) is not free: its u is ignored. Results convert to ABSOLUTE
channels: location = neutral + delta, rotation = q_neutral * q(Euler XYZ deltas).
"""

from __future__ import annotations

import numpy as np

from rigfit_proto.pose import BoneChannels, Pose
from rigfit_proto.registration import Registration


def euler_xyz_to_quat(deg: np.ndarray) -> np.ndarray:
    """(..., 3) Euler XYZ angles in degrees -> (..., 4) quaternions w, x, y, z (Blender's XYZ order:
    rotate about X, then Y, then Z; R = Rz Ry Rx)."""
    h = np.radians(np.asarray(deg, np.float64)) / 2
    cx, cy, cz = np.cos(h[..., 0]), np.cos(h[..., 1]), np.cos(h[..., 2])
    sx, sy, sz = np.sin(h[..., 0]), np.sin(h[..., 1]), np.sin(h[..., 2])
    return np.stack([cx * cy * cz + sx * sy * sz, sx * cy * cz - cx * sy * sz,
                     cx * sy * cz + sx * cy * sz, cx * cy * sz - sx * sy * cz], axis=-1)


def quat_to_euler_xyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) w-first quaternions -> (..., 3) Euler XYZ degrees (inverse of euler_xyz_to_quat for |y| < 90)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r20 = 2 * (x * z - w * y)
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    r10, r00 = 2 * (x * y + w * z), 1 - 2 * (y * y + z * z)
    return np.degrees(np.stack([np.arctan2(r21, r22), np.arcsin(np.clip(-r20, -1, 1)), np.arctan2(r10, r00)], axis=-1))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) w-first quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


class ControlSpace:
    """The parameter space of a registration's facial controls (optionally a subset, in registration order)."""

    def __init__(self, reg: Registration, bones: list[str] | None = None):
        controls = reg.facial_controls
        if bones is not None:
            known = {c.name for c in controls}
            unknown = [b for b in bones if b not in known]
            if unknown:
                raise ValueError(f"not facial controls of this registration: {', '.join(unknown)}")
            controls = [c for c in controls if c.name in set(bones)]
        missing = [c.name for c in controls if c.neutral is None]
        if missing:
            raise ValueError(f"registration.json has no neutral channels for {', '.join(missing[:3])}: register again")
        self.names = [c.name for c in controls]
        ss = [c.search_space for c in controls]
        self.lo = np.array([[r[0] for r in s.location] + [r[0] for r in s.rotation_euler_deg] for s in ss]).reshape(-1, 6)
        self.hi = np.array([[r[1] for r in s.location] + [r[1] for r in s.rotation_euler_deg] for s in ss]).reshape(-1, 6)
        self.free = self.hi > self.lo  # (C, 6)
        span = np.where(self.free, self.hi - self.lo, 1.0)
        self.u_neutral = np.where(self.free, -self.lo / span, 0.5)  # (C, 6)
        self.neutral_loc = np.array([c.neutral.location for c in controls], np.float64).reshape(-1, 3)
        self.neutral_rot = np.array([c.neutral.rotation_quaternion for c in controls], np.float64).reshape(-1, 4)

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.names), 6)

    @property
    def dim(self) -> int:
        """Number of free parameters."""
        return int(self.free.sum())

    def neutral(self) -> np.ndarray:
        return self.u_neutral.copy()

    def deltas(self, u: np.ndarray, expressiveness: float = 1.0) -> np.ndarray:
        """(C, 6) deltas (metres, degrees) of u (C, 6), clipped to [0, 1] and scaled by expressiveness."""
        u = np.clip(np.asarray(u, np.float64).reshape(self.shape), 0.0, 1.0)
        d = np.where(self.free, self.lo + u * (self.hi - self.lo), 0.0)
        return d * expressiveness

    def to_pose(self, u: np.ndarray, expressiveness: float = 1.0) -> Pose:
        """The absolute pose of u: every control of this space, other bones neutral."""
        d = self.deltas(u, expressiveness)
        loc = self.neutral_loc + d[:, :3]
        rot = quat_mul(self.neutral_rot, euler_xyz_to_quat(d[:, 3:]))
        rot /= np.linalg.norm(rot, axis=1, keepdims=True)
        return Pose(bones={n: BoneChannels(location=tuple(map(float, loc[i])), rotation_quaternion=tuple(map(float, rot[i])))
                           for i, n in enumerate(self.names)})

    def from_pose(self, bones: dict, expressiveness: float = 1.0) -> np.ndarray:
        """u (C, 6) of absolute channels {bone: {"location", "rotation_quaternion"}} (an animation frame's
        `bones`, made with `expressiveness`): the inverse of to_pose, clipped to [0, 1]; bones missing from
        `bones` and locked axes stay neutral."""
        u = self.neutral()
        scale = expressiveness if expressiveness > 0 else 1.0
        for i, name in enumerate(self.names):
            ch = bones.get(name)
            if not ch:
                continue
            d = np.zeros(6)
            if ch.get("location") is not None:
                d[:3] = np.asarray(ch["location"], np.float64) - self.neutral_loc[i]
            if ch.get("rotation_quaternion") is not None:
                q0 = self.neutral_rot[i] * np.array([1.0, -1.0, -1.0, -1.0])  # inverse of a unit quaternion
                d[3:] = quat_to_euler_xyz(quat_mul(q0, np.asarray(ch["rotation_quaternion"], np.float64)))
            span = np.where(self.free[i], self.hi[i] - self.lo[i], 1.0)
            u[i] = np.where(self.free[i], (d / scale - self.lo[i]) / span, u[i])
        return np.clip(u, 0.0, 1.0)

    def to_poses(self, us) -> list[Pose]:
        return [self.to_pose(u) for u in us]
