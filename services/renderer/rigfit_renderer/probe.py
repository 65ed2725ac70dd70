"""Finding facial controls by probing: which bones' OWN channels move vertices of the evaluated mesh.

A bone is a control when perturbing its location or rotation moves skinned vertices. This catches an
unweighted jaw that carries weighted children, and skips deform bones that follow constraints
(Rigify's DEF-) because their own channels change nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import mathutils
import numpy as np

from .rigdata import evaluated_positions

PROBE_ROT_DEG = 10.0
PROBE_AXIS = mathutils.Vector((1.0, 0.6, 0.8)).normalized()


@dataclass
class Probe:
    """Per-vertex displacement (N,) in metres when the bone's location / rotation alone is perturbed."""

    location: np.ndarray
    rotation: np.ndarray


def probe_bones(arm: bpy.types.Object, meshes: list[str], bones: list[str], base: np.ndarray,
                steps: dict[str, float]) -> dict[str, Probe]:
    """Perturb each bone's own channels in turn (restoring them after) and measure what moves.

    Preconditions: pose bones use rotation mode QUATERNION; `base` (N, 3) are the evaluated positions
    at the neutral pose; `steps[bone]` is its location perturbation in the bone's own location units (all 3
    axes), so that every bone moves the same distance in the world whatever the rig's units.
    """
    out: dict[str, Probe] = {}
    for name in bones:
        pb, step = arm.pose.bones[name], steps[name]
        loc0 = pb.location.copy()
        rot0 = pb.rotation_quaternion.copy()
        pb.location = loc0 + mathutils.Vector((step, 0.7 * step, 0.5 * step))
        d_loc = np.linalg.norm(evaluated_positions(meshes) - base, axis=1)
        pb.location = loc0
        pb.rotation_quaternion = rot0 @ mathutils.Quaternion(PROBE_AXIS, np.radians(PROBE_ROT_DEG))
        d_rot = np.linalg.norm(evaluated_positions(meshes) - base, axis=1)
        pb.rotation_quaternion = rot0
        out[name] = Probe(d_loc, d_rot)
    evaluated_positions(meshes)  # leave the depsgraph at neutral
    return out
