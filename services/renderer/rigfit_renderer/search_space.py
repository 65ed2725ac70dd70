"""Per-control search spaces (pure Python): defaults scaled to the face, locks, limit constraints.

Ranges are deltas from the bone's neutral channels in pose-bone local space (docs/contract.md):
location = neutral + delta (the bone's own location units and axes); rotation = q_neutral * q(Euler XYZ
deltas, deg). Location ranges are sized in the world (a fraction of the face height) and converted to the
bone's own units with `location_scale` (world metres per unit of its location channel: armature object
scale, parent empties and bone scales included), so a rig in cm under a 0.01 object scale gets the same
motion in the world as the same rig in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

Range = tuple[float, float]

LOCATION_FRACTION = 0.04  # of the face height, each way
ROTATION_DEG = 20.0  # each way, each axis
EYE_ROTATION_DEG = (25.0, 0.0, 30.0)  # gaze: pitch (X) and yaw (Z) about the bone; no roll (Y is along it)


@dataclass(frozen=True)
class ChannelInfo:
    """What the bone allows. `*_effective` comes from probing (False: moving it changes nothing)."""

    lock_location: tuple[bool, bool, bool] = (False, False, False)
    lock_rotation: tuple[bool, bool, bool] = (False, False, False)
    location_effective: bool = True
    rotation_effective: bool = True
    is_eye: bool = False
    # limit constraints as absolute channel bounds (None = unbounded), converted to deltas by the caller
    location_limits: tuple[Range | None, Range | None, Range | None] = (None, None, None)
    rotation_limits_deg: tuple[Range | None, Range | None, Range | None] = (None, None, None)
    location_scale: float = 1.0  # world metres per unit of the bone's location channel (> 0)


def _intersect(a: Range, b: Range | None) -> Range:
    if b is None:
        return a
    lo, hi = max(a[0], b[0]), min(a[1], b[1])
    if lo > hi:  # the limit excludes the neutral neighbourhood entirely: keep what the limit allows nearest 0
        lo = hi = min(max(0.0, b[0]), b[1])
    return (lo, hi)


def search_space(face_height: float, info: ChannelInfo) -> dict[str, list[list[float]]]:
    """The default search space of one control, honouring locks and limits.

    Precondition: face_height > 0 (world metres), info.location_scale > 0. Returns {"location": 3 ranges in
    the bone's own location units, "rotation_euler_deg": 3 ranges}.
    """
    if face_height <= 0:
        raise ValueError("face_height must be positive")
    if not info.location_scale > 0:
        raise ValueError("location_scale must be positive")
    d = LOCATION_FRACTION * face_height / info.location_scale
    loc = [(-d, d)] * 3
    rot = [(-ROTATION_DEG, ROTATION_DEG)] * 3
    if info.is_eye:
        loc = [(0.0, 0.0)] * 3
        rot = [(-a, a) for a in EYE_ROTATION_DEG]
    if not info.location_effective:
        loc = [(0.0, 0.0)] * 3
    if not info.rotation_effective:
        rot = [(0.0, 0.0)] * 3
    loc = [(0.0, 0.0) if lk else _intersect(r, lim) for r, lk, lim in zip(loc, info.lock_location, info.location_limits)]
    rot = [(0.0, 0.0) if lk else _intersect(r, lim) for r, lk, lim in zip(rot, info.lock_rotation, info.rotation_limits_deg)]
    rnd = lambda r: [float(f"{r[0]:.6g}"), float(f"{r[1]:.6g}")]  # noqa: E731 - 6 significant digits, any unit
    return {"location": [rnd(r) for r in loc], "rotation_euler_deg": [rnd(r) for r in rot]}
