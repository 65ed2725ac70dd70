"""The fitting parameters: one row of 6 values in the unit range per facial control, then one row per
registered shape key (no bpy, no torch).

Rows (`ControlSpace.names`, in this order): the facial controls (`bone_names`, registration order), then the
registered shape keys (`key_names`, "Mesh/Key", registration order; hybrid rigs such as godette move most of
the face with keys). u is always a (C, 6) array, so every method treats both kinds of rows alike.

Bone row c: axes 0-2 are location deltas (metres, bone-local) and 3-5 rotation deltas (Euler XYZ, degrees),
each mapped linearly from u in [0, 1] to its search-space range [lo, hi] (CONTRACT.md):
delta = lo + u * (hi - lo). The neutral pose is u = u_neutral (delta 0; 0.5 for symmetric ranges). A channel
with lo == hi (locked, or ineffective) is not free: its u is ignored. Results convert to ABSOLUTE
channels: location = neutral + delta, rotation = q_neutral * q(Euler XYZ deltas).

Shape-key row: only axis 0 is free, delta = lo + u * (hi - lo) with lo = range_min - neutral_value and
hi = range_max - neutral_value (`range` of the registration's `shape_keys` entry), so u = 0 / 1 is the slider's
min / max and value = neutral_value + delta (clipped to the range). Axes 1-5 have lo = hi = 0 (not free). The
neutral value is the key's value on the imported rig, which registration.json does not record; it is, per key:
the `key_neutral` argument ({"Mesh/Key": value}, e.g. `key_neutrals(reg_dir)`, read from the registration's
rig_model.npz `key_neutral`), else a `neutral` field of the registration's shape-key entry (an optional
extension field), else 0.0 (the usual case: glTF / VRM / FBX imports leave keys at 0). A wrong neutral value
is still rendered consistently (values are absolute), but u_neutral then is not the neutral face.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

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


def key_neutrals(reg_dir: str | Path) -> dict[str, float]:
    """{"Mesh/Key": value on the imported rig} from the registration folder's rig_model.npz (`key_neutral`);
    {} when there is no (readable) rig model. Reads only those two arrays."""
    from rigfit_proto.rig_model import FILENAME

    path = Path(reg_dir) / FILENAME
    try:
        with np.load(path, allow_pickle=False) as z:
            return {str(n): float(v) for n, v in zip(z["key_names"], z["key_neutral"])}
    except Exception:  # noqa: BLE001 - missing or unreadable: the caller falls back to 0.0
        return {}


class ControlSpace:
    """The parameter space of a registration: facial-control rows, then shape-key rows (module docstring).

    ControlSpace(reg, bones=None, shape_keys=True, key_neutral=None):
      bones: None (every facial control, and every registered shape key if `shape_keys`), or the names to fit:
        facial controls and/or "Mesh/Key" shape keys (ValueError for an unknown name, or for a key when
        `shape_keys` is False);
      shape_keys: False gives a bones-only space (the layout before shape keys);
      key_neutral: {"Mesh/Key": neutral value} (see the module docstring; missing keys: 0.0).

    Attributes: names (row names: bone_names + key_names), bone_names, key_names, n_bones (rows 0..n_bones-1
    are bones), lo / hi / free / u_neutral (C, 6), neutral_loc (n_bones, 3), neutral_rot (n_bones, 4),
    key_neutral (K,) and key_range (K, 2) of the key rows.
    """

    key_names: list[str] | tuple = ()  # class defaults: a space made without __init__ (tests) is bones-only
    key_neutral = np.zeros(0)
    key_range = np.zeros((0, 2))

    def __init__(self, reg: Registration, bones: list[str] | None = None, shape_keys: bool = True,
                 key_neutral: Mapping[str, float] | None = None):
        controls = reg.facial_controls
        keys = list(reg.shape_keys)
        if bones is not None:
            wanted = set(bones)
            known = {c.name for c in controls}
            key_known = {f"{k.mesh}/{k.name}" for k in keys}
            unknown = [b for b in bones if b not in known and b not in key_known]
            if unknown:
                raise ValueError(f"not facial controls or registered shape keys (\"Mesh/Key\") of this registration: "
                                 f"{', '.join(unknown)}")
            if not shape_keys and wanted & key_known - known:
                raise ValueError(f"shape keys are not fitted here (shape_keys=False): "
                                 f"{', '.join(b for b in bones if b in key_known and b not in known)}")
            controls = [c for c in controls if c.name in wanted]
            keys = [k for k in keys if f"{k.mesh}/{k.name}" in wanted]
        if not shape_keys:
            keys = []
        missing = [c.name for c in controls if c.neutral is None]
        if missing:
            raise ValueError(f"registration.json has no neutral channels for {', '.join(missing[:3])}: register again")
        self.key_names = [f"{k.mesh}/{k.name}" for k in keys]
        self.names = [c.name for c in controls] + self.key_names
        ss = [c.search_space for c in controls]
        lo = np.array([[r[0] for r in s.location] + [r[0] for r in s.rotation_euler_deg] for s in ss]).reshape(-1, 6)
        hi = np.array([[r[1] for r in s.location] + [r[1] for r in s.rotation_euler_deg] for s in ss]).reshape(-1, 6)
        self.key_range = np.array([k.range for k in keys], np.float64).reshape(-1, 2)
        given = dict(key_neutral or {})
        self.key_neutral = np.clip(np.array([float(given.get(n, (k.model_extra or {}).get("neutral") or 0.0))
                                             for n, k in zip(self.key_names, keys)], np.float64),
                                   self.key_range[:, 0], self.key_range[:, 1])
        if keys:
            klo, khi = np.zeros((len(keys), 6)), np.zeros((len(keys), 6))
            klo[:, 0] = self.key_range[:, 0] - self.key_neutral
            khi[:, 0] = self.key_range[:, 1] - self.key_neutral
            lo, hi = np.concatenate([lo, klo]), np.concatenate([hi, khi])
        self.lo, self.hi = lo, hi
        self.free = self.hi > self.lo  # (C, 6)
        span = np.where(self.free, self.hi - self.lo, 1.0)
        self.u_neutral = np.where(self.free, -self.lo / span, 0.5)  # (C, 6)
        self.neutral_loc = np.array([c.neutral.location for c in controls], np.float64).reshape(-1, 3)
        self.neutral_rot = np.array([c.neutral.rotation_quaternion for c in controls], np.float64).reshape(-1, 4)

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.names), 6)

    @property
    def n_bones(self) -> int:
        """Number of bone rows (they come first; the key rows follow)."""
        return len(self.names) - len(self.key_names)

    @property
    def bone_names(self) -> list[str]:
        return self.names[:self.n_bones]

    @property
    def dim(self) -> int:
        """Number of free parameters."""
        return int(self.free.sum())

    def neutral(self) -> np.ndarray:
        return self.u_neutral.copy()

    def deltas(self, u: np.ndarray, expressiveness: float = 1.0) -> np.ndarray:
        """(C, 6) deltas (metres, degrees; key rows: value - neutral value on axis 0) of u (C, 6), clipped to
        [0, 1] and scaled by expressiveness."""
        u = np.clip(np.asarray(u, np.float64).reshape(self.shape), 0.0, 1.0)
        d = np.where(self.free, self.lo + u * (self.hi - self.lo), 0.0)
        return d * expressiveness

    def key_values(self, u: np.ndarray, expressiveness: float = 1.0) -> np.ndarray:
        """(K,) absolute values of the key rows of u: neutral + delta * expressiveness, clipped to the range."""
        d = self.deltas(u, expressiveness)[self.n_bones:, 0]
        return np.clip(self.key_neutral + d, self.key_range[:, 0], self.key_range[:, 1])

    def to_pose(self, u: np.ndarray, expressiveness: float = 1.0) -> Pose:
        """The absolute pose of u: every control and shape key of this space (Pose.shape_keys holds every key
        row, neutral ones too), other bones and keys neutral."""
        d = self.deltas(u, expressiveness)
        nb = self.n_bones
        db = d[:nb] if self.key_names else d
        loc = self.neutral_loc + db[:, :3]
        rot = quat_mul(self.neutral_rot, euler_xyz_to_quat(db[:, 3:]))
        rot /= np.linalg.norm(rot, axis=1, keepdims=True)
        bones = {n: BoneChannels(location=tuple(map(float, loc[i])), rotation_quaternion=tuple(map(float, rot[i])))
                 for i, n in enumerate(self.names[:nb])}
        if not self.key_names:
            return Pose(bones=bones)
        values = np.clip(self.key_neutral + d[nb:, 0], self.key_range[:, 0], self.key_range[:, 1])
        return Pose(bones=bones, shape_keys={n: float(v) for n, v in zip(self.key_names, values)})

    def from_pose(self, bones: dict, expressiveness: float = 1.0, shape_keys: dict | None = None) -> np.ndarray:
        """u (C, 6) of absolute channels {bone: {"location", "rotation_quaternion"}} and shape-key values
        {"Mesh/Key": value} (an animation frame's `bones` and `shape_keys`, made with `expressiveness`): the
        inverse of to_pose, clipped to [0, 1]; bones and keys missing from them and locked axes stay neutral."""
        u = self.neutral()
        scale = expressiveness if expressiveness > 0 else 1.0
        for i, name in enumerate(self.names[:self.n_bones]):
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
        for k, name in enumerate(self.key_names):
            value = (shape_keys or {}).get(name)
            i = self.n_bones + k
            if value is None or not self.free[i, 0]:
                continue
            d = (float(value) - self.key_neutral[k]) / scale
            u[i, 0] = (d - self.lo[i, 0]) / (self.hi[i, 0] - self.lo[i, 0])
        return np.clip(u, 0.0, 1.0)

    def to_poses(self, us) -> list[Pose]:
        return [self.to_pose(u) for u in us]
