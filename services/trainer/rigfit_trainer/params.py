"""The fitting parameters: one row of 6 values in the unit range per facial control, the head row (job option
`head_motion`), then one row per registered shape key (no bpy, no torch).

Rows (`ControlSpace.names`, in this order): the facial controls (registration order), the head bone if the
space has a head row (`bone_names` are these bone rows), then the registered shape keys (`key_names`,
"Mesh/Key", registration order; hybrid rigs such as godette move most of the face with keys). u is always a
(C, 6) array, so every method treats both kinds of rows alike.

Bone row c: axes 0-2 are location deltas (metres, bone-local) and 3-5 rotation deltas (Euler XYZ, degrees),
each mapped linearly from u in [0, 1] to its search-space range [lo, hi] (docs/contract.md):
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

Head row (`head=HeadRow`, job option `head_motion`): the head bone (registration `head_bone`) as one more bone
row, the LAST bone row (after the facial controls, before the key rows; `space.head_row` is its index, None
without one). It maps like any bone row (location = neutral + delta, rotation = q_neutral * q(Euler XYZ
deltas), absolute channels in the pose's `bones`); its neutral channels and ranges come from `head_row(reg,
reg_dir)`, which reads them from the registration's rig_model.npz (the head bone's neutral matrix_basis:
location = its translation, rotation = the quaternion of its rotation part with the scale removed).
Its search space (bone-local axes; rigs orient their head bones differently, so no axis is privileged):
rotation HEAD_ROTATION_DEG (35 degrees) each way on X, Y and Z; location HEAD_LOCATION_FRACTION (0.15) of the
head's size each way on each axis. The npz holds no bone lengths, so the size is the largest extent (armature
units, taken to pose-location units through the head's parents: 1:1 unless one is scaled) of the neutral mesh's vertices that the head bone and the bones below
it deform (subtree weight >= 0.5, else > 0, else all vertices): the registration's `face_height`, measured in
armature space. With an orthographic camera (every registration's), a location axis within about 25 degrees of
the view direction (|cos| > HEAD_DEPTH_COS) is locked: moving the head along it does not change the image, so no
method could fit it (it would only drift). Location is locked (range [0, 0]) as well where Blender ignores it:
a head bone connected to its parent or not using local location (registration `head_channels`, written at
registration; older registrations lack it and the head is taken as unconnected, as glTF / VRM imports make
their bones). No head row (head_row returns None, with the reason) without a readable rig model, when the head
bone is not in it, or when the rig model takes the head's pose as exported (`bone_fixed`: constraints or
drivers). Bones below the head that the rig model fixes do not follow the head there (HeadRow.note says so;
the renders, and so render-only methods, are right). A rig fitted on a channel model (a control rig:
registration.json rig_model.kind "linear" / "quadratic") has the head control of that model as its head row
instead (the bone its head bone copies: rotation only), or none when the model has no head control.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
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


HEAD_ROTATION_DEG = 35.0  # each way, each bone-local axis
HEAD_LOCATION_FRACTION = 0.15  # of the head's size (largest extent of what it deforms), each way, each axis
HEAD_DEPTH_COS = 0.9  # a location axis this aligned with an orthographic camera's view direction is locked


@dataclass(frozen=True)
class HeadRow:
    """The head bone's row of a ControlSpace: neutral channels and search space (module docstring)."""

    name: str
    location: tuple[float, float, float]  # neutral pose-bone location
    rotation_quaternion: tuple[float, float, float, float]  # neutral, w first
    lo: tuple[float, ...]  # (6,) delta ranges: location (armature units), Euler XYZ (degrees)
    hi: tuple[float, ...]
    note: str | None = field(default=None, compare=False)  # a caveat for the log (bones that do not follow it)


def _matrix_quat(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> w-first unit quaternion with w >= 0 (from its largest component: accurate at
    any angle)."""
    t = 1.0 + np.array([r[0, 0] + r[1, 1] + r[2, 2], r[0, 0] - r[1, 1] - r[2, 2],
                        -r[0, 0] + r[1, 1] - r[2, 2], -r[0, 0] - r[1, 1] + r[2, 2]])
    i = int(np.argmax(t))
    m = 2 * np.sqrt(t[i])
    q = np.array([[t[0], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]],
                  [r[2, 1] - r[1, 2], t[1], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]],
                  [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], t[2], r[1, 2] + r[2, 1]],
                  [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], t[3]]][i]) / m
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def head_row(reg: Registration, reg_dir: str | Path, why: list[str] | None = None) -> HeadRow | None:
    """The head row of the registration in `reg_dir` (module docstring), or None when there is none to fit:
    no (readable) rig model, the head bone is not in it, or the rig model takes the head's pose as exported
    (`bone_fixed`: constraints or drivers). The reason for None is appended to `why` (a list) when given."""
    from rigfit_proto.rig_model import RigModel, RigModelError, evaluate, pose_matrices

    def none(reason: str) -> None:
        if why is not None:
            why.append(reason)
        return None

    if reg.rig_model is not None and reg.rig_model.kind in ("linear", "quadratic"):  # fitted on the channel model
        return _channel_head_row(reg_dir, none)
    name = reg.head_bone
    try:
        model = RigModel.load(reg_dir)
    except RigModelError as e:
        return none(f"no rig model to read the head bone's neutral channels from ({e})")
    if name not in model.bones:
        return none(f"head bone {name!r} is not in the rig model")
    b = model.bone_index(name)
    if model.bone_fixed[b]:
        return none(f"head bone {name!r} follows constraints or drivers: its own channels are not its pose")
    basis = model.bone_basis[b]
    scale = np.linalg.norm(basis[:3, :3], axis=0)
    if not np.all(scale > 1e-12):
        return none(f"head bone {name!r} has a zero scale")
    rot = _matrix_quat(basis[:3, :3] / scale)
    below = {b}
    for i in range(b + 1, len(model.bone_names)):
        if int(model.bone_parent[i]) in below:
            below.add(i)
    fixed = [model.bones[i] for i in sorted(below) if model.bone_fixed[i]]
    # the head's size: the extent of what it and the bones below it deform, in armature space
    sub = np.where(np.isin(model.weight_index, sorted(below)), model.weight_value, 0.0).sum(axis=1)
    pick = sub >= 0.5 if (sub >= 0.5).any() else sub > 0
    pts = np.concatenate(evaluate(model)) if model.n_vertices else np.zeros((0, 3))
    inv_arm = np.linalg.inv(model.armature_world)
    pts = pts @ inv_arm[:3, :3].T + inv_arm[:3, 3]
    pts = pts[pick] if pick.any() else pts
    size = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    to_arm = (pose_matrices(model)[b] @ np.linalg.inv(basis))[:3, :3]  # location units -> armature space
    unit = np.linalg.norm(to_arm, axis=0)  # armature units per location unit: 1 unless a parent is scaled
    unit[np.abs(unit - 1.0) < 1e-5] = 1.0  # float noise of the pose matrices: the range exactly as unscaled
    d = HEAD_LOCATION_FRACTION * size / np.maximum(unit, 1e-12)
    channels = (reg.model_extra or {}).get("head_channels") or {}
    if channels.get("use_connect") or channels.get("use_local_location") is False:
        d[:] = 0.0  # Blender ignores (connected) or applies in armature space (non-local) the head's location
    if reg.camera.type == "ORTHO":  # the axes the location moves along, in world space, against the view
        frame = model.armature_world[:3, :3] @ to_arm
        frame = frame / np.maximum(np.linalg.norm(frame, axis=0), 1e-12)
        view = -np.asarray(reg.camera.matrix_world, np.float64)[:3, 2]
        d[np.abs(view @ frame) / max(np.linalg.norm(view), 1e-12) > HEAD_DEPTH_COS] = 0.0
    r = HEAD_ROTATION_DEG
    note = None
    if fixed:
        note = (f"{len(fixed)} bone(s) below the head bone follow constraints or drivers "
                f"({', '.join(fixed[:4])}): the rig model holds them at their neutral pose when the head moves")
    return HeadRow(name=name, location=tuple(map(float, basis[:3, 3])), rotation_quaternion=tuple(map(float, rot)),
                   lo=(*map(float, 0.0 - d), -r, -r, -r), hi=(*map(float, d), r, r, r), note=note)


def _channel_head_row(reg_dir: str | Path, none) -> HeadRow | None:
    """A control rig's head row: the head control of its channel model (rigfit_proto.channel_model), rotation
    only (HEAD_ROTATION_DEG each way; moving a control rig's head control stretches its neck), or none()."""
    from rigfit_proto.channel_model import ChannelModel, ChannelModelError

    try:
        model = ChannelModel.load(reg_dir)
    except ChannelModelError as e:
        return none(f"no channel model to read the head control from ({e})")
    if not model.has_head:
        return none("the channel model has no head control (registration found none the head bone follows)")
    basis = np.asarray(model.head_basis, np.float64)
    scale = np.linalg.norm(basis[:3, :3], axis=0)
    if not np.all(scale > 1e-12):
        return none(f"head control {model.head_bone!r} has a zero scale")
    r = HEAD_ROTATION_DEG
    return HeadRow(name=model.head_bone, location=tuple(map(float, basis[:3, 3])),
                   rotation_quaternion=tuple(map(float, _matrix_quat(basis[:3, :3] / scale))),
                   lo=(0.0, 0.0, 0.0, -r, -r, -r), hi=(0.0, 0.0, 0.0, r, r, r))


class ControlSpace:
    """The parameter space of a registration: facial-control rows, then shape-key rows (module docstring).

    ControlSpace(reg, bones=None, shape_keys=True, key_neutral=None, head=None):
      bones: None (every facial control, the head row if `head`, and every registered shape key if
        `shape_keys`), or the names to fit: facial controls, the head bone (only with `head`; left out: no head
        row) and/or "Mesh/Key" shape keys (ValueError for an unknown name, or for a key when `shape_keys` is
        False);
      shape_keys: False gives a bones-only space (the layout before shape keys);
      key_neutral: {"Mesh/Key": neutral value} (see the module docstring; missing keys: 0.0);
      head: None (no head row: the layout before head motion) or a HeadRow (`head_row(reg, reg_dir)`).

    Attributes: names (row names: bone_names + key_names), bone_names (the controls, then the head if any),
    key_names, n_bones (rows 0..n_bones-1 are bones, the head row included), head_row (its index, or None),
    lo / hi / free / u_neutral (C, 6), neutral_loc (n_bones, 3), neutral_rot (n_bones, 4), key_neutral (K,)
    and key_range (K, 2) of the key rows.
    """

    key_names: list[str] | tuple = ()  # class defaults: a space made without __init__ (tests) is bones-only
    key_neutral = np.zeros(0)
    key_range = np.zeros((0, 2))
    head_row: int | None = None

    def __init__(self, reg: Registration, bones: list[str] | None = None, shape_keys: bool = True,
                 key_neutral: Mapping[str, float] | None = None, head: HeadRow | None = None):
        controls = reg.facial_controls
        keys = list(reg.shape_keys)
        if head is not None and head.name in {c.name for c in controls}:
            raise ValueError(f"head bone {head.name!r} is also a facial control")
        if bones is not None:
            wanted = set(bones)
            known = {c.name for c in controls} | ({head.name} if head is not None else set())
            key_known = {f"{k.mesh}/{k.name}" for k in keys}
            unknown = [b for b in bones if b not in known and b not in key_known]
            if unknown:
                hint = (f" (the head bone {reg.head_bone!r} is fitted with head_motion)"
                        if head is None and reg.head_bone in unknown else "")
                raise ValueError(f"not facial controls or registered shape keys (\"Mesh/Key\") of this registration: "
                                 f"{', '.join(unknown)}{hint}")
            if not shape_keys and wanted & key_known - known:
                raise ValueError(f"shape keys are not fitted here (shape_keys=False): "
                                 f"{', '.join(b for b in bones if b in key_known and b not in known)}")
            controls = [c for c in controls if c.name in wanted]
            keys = [k for k in keys if f"{k.mesh}/{k.name}" in wanted]
            if head is not None and head.name not in wanted:
                head = None
        if not shape_keys:
            keys = []
        missing = [c.name for c in controls if c.neutral is None]
        if missing:
            raise ValueError(f"registration.json has no neutral channels for {', '.join(missing[:3])}: register again")
        self.key_names = [f"{k.mesh}/{k.name}" for k in keys]
        heads = [head] if head is not None else []
        self.names = [c.name for c in controls] + [h.name for h in heads] + self.key_names
        self.head_row = len(controls) if head is not None else None
        ss = [c.search_space for c in controls]
        lo = np.array([[r[0] for r in s.location] + [r[0] for r in s.rotation_euler_deg] for s in ss]
                      + [list(h.lo) for h in heads]).reshape(-1, 6)
        hi = np.array([[r[1] for r in s.location] + [r[1] for r in s.rotation_euler_deg] for s in ss]
                      + [list(h.hi) for h in heads]).reshape(-1, 6)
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
        self.neutral_loc = np.array([c.neutral.location for c in controls] + [h.location for h in heads],
                                    np.float64).reshape(-1, 3)
        self.neutral_rot = np.array([c.neutral.rotation_quaternion for c in controls]
                                    + [h.rotation_quaternion for h in heads], np.float64).reshape(-1, 4)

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
