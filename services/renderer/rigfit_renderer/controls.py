"""Facial controls of a registration: which bones below the head are candidates (candidates.py), which of
them move the evaluated mesh when probed (the controls), and each control's registration entry.

Contract: `probe_controls` never changes the pose it found (probe.py restores it); `ExcludedBone` reasons
are the ones docs/contract.md lists; `facial_controls` keeps the order of `Probed.controls` (the bone tree's
descendants order) and writes location ranges in each bone's own units (`location_scale`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np

from rigfit_proto.registration import Channels, ExcludedBone, FacialControl, SearchSpace

from . import naming, search_space, structure
from .candidates import candidates  # noqa: F401 - registration's steps read it here
from .impact import impact_filename
from .probe import probe_bones
from .rigdata import own_weight

MOVE_TOL = 1e-4  # of the face height: smaller displacements are numerical noise

_FOLLOW_TYPES = {"COPY_TRANSFORMS", "COPY_LOCATION", "COPY_ROTATION", "COPY_SCALE", "STRETCH_TO", "DAMPED_TRACK",
                 "TRACK_TO", "LOCKED_TRACK", "CHILD_OF", "IK", "ARMATURE", "SPLINE_IK", "TRANSFORM"}


@dataclass
class Probed:
    """What probing found: `controls` (bones whose own channels move vertices), the bones left out with
    why, per candidate its probe result and world metres per location unit, and the vertices the controls
    move (`face_mask`) with how far (`face_move`); displacements under `tol` count as none."""
    controls: list[str]
    excluded: list[ExcludedBone]
    probes: dict
    units: dict[str, float]
    face_mask: np.ndarray
    face_move: np.ndarray
    tol: float


def _limits(pb: bpy.types.PoseBone) -> tuple[list, list]:
    """LIMIT_LOCATION / LIMIT_ROTATION constraints in LOCAL space, as deltas from the neutral channels."""
    loc: list = [None, None, None]
    rot: list = [None, None, None]
    euler = pb.rotation_quaternion.to_euler("XYZ")
    for c in pb.constraints:
        if c.mute or c.influence < 1.0 or getattr(c, "owner_space", "LOCAL") != "LOCAL":
            continue
        for i, ax in enumerate("xyz"):
            if c.type == "LIMIT_LOCATION":
                lo = getattr(c, f"min_{ax}") - pb.location[i] if getattr(c, f"use_min_{ax}") else -math.inf
                hi = getattr(c, f"max_{ax}") - pb.location[i] if getattr(c, f"use_max_{ax}") else math.inf
                loc[i] = (lo, hi)
            elif c.type == "LIMIT_ROTATION" and getattr(c, f"use_limit_{ax}"):
                rot[i] = (math.degrees(getattr(c, f"min_{ax}") - euler[i]),
                          math.degrees(getattr(c, f"max_{ax}") - euler[i]))
    return loc, rot


def _follows_bones(pb: bpy.types.PoseBone, arm: bpy.types.Object) -> bool:
    """True when an active constraint makes the bone follow another bone of the same rig."""
    for c in pb.constraints:
        if c.mute or c.influence == 0 or c.type not in _FOLLOW_TYPES:
            continue
        targets = [t.target for t in c.targets] if c.type == "ARMATURE" else [getattr(c, "target", None)]
        if any(t == arm for t in targets):
            return True
    return False


def location_scale(arm: bpy.types.Object, pb: bpy.types.PoseBone) -> float:
    """World metres per unit of the bone's own location channel at the current pose: the armature object's
    scale, its parents' (an empty above it) and the bone chain's scales, as Blender applies them."""
    m = (arm.matrix_world @ pb.matrix @ pb.matrix_basis.inverted()).to_3x3()
    s = float(np.cbrt(abs(m.determinant())))
    return s if s > 1e-12 else 1.0


def probe_controls(arm: bpy.types.Object, meshes: list[str], tree: naming.BoneTree, weighted: set[str],
                   base: np.ndarray, face_height: float, bones: list[str], excluded: list[ExcludedBone]) -> Probed:
    """Probe each candidate (a location step of 5% of the face height in the world, and a rotation): a
    control moves some vertex more than MOVE_TOL of the face height; the others join `excluded` with why."""
    units = {b: location_scale(arm, arm.pose.bones[b]) for b in bones}
    probes = probe_bones(arm, meshes, bones, base, steps={b: 0.05 * face_height / units[b] for b in bones})
    tol = MOVE_TOL * face_height
    excluded = list(excluded)
    controls, face_mask, face_move = [], np.zeros(len(base), bool), np.zeros(len(base))
    for b in bones:
        p = probes[b]
        moved_loc, moved_rot = p.location > tol, p.rotation > tol
        if not (moved_loc.any() or moved_rot.any()):
            pb = arm.pose.bones[b]
            if b not in weighted and not tree.children(b):
                reason = "unweighted end/tip leaf"
            elif _follows_bones(pb, arm):
                reason = "follows constraints: its own channels move nothing"
            else:
                reason = "moves no face vertices"
            excluded.append(ExcludedBone(name=b, reason=reason))
            continue
        controls.append(b)
        face_mask |= moved_loc | moved_rot
        face_move = np.maximum(face_move, np.maximum(p.location, p.rotation))
    world = {b: arm.matrix_world @ arm.pose.bones[b].head for b in controls}  # the pivots as probed
    moved = {b: (probes[b].location > tol) | (probes[b].rotation > tol) for b in controls}
    same = structure.duplicated_by_parent(tree, controls, weighted, lambda a, b: (world[a] - world[b]).length,
                                          1e-3 * face_height, lambda c, p: not (moved[c] & ~moved[p]).any())
    for b, parent in same.items():
        excluded.append(ExcludedBone(name=b, reason=f"the skin of its parent {parent}, at its pivot: "
                                                     f"{parent} moves it"))
    return Probed([b for b in controls if b not in same], excluded, probes, units, face_mask, face_move, tol)


def facial_controls(arm: bpy.types.Object, tree: naming.BoneTree, weights: list, face_height: float,
                    probed: Probed) -> list[FacialControl]:
    """One FacialControl per control: its neutral channels, search space (locks, limits, eye = rotation
    only), impact and influence map names (unique file names), weighted vertex count."""
    taken: set[str] = set()
    facial = []
    tol = probed.tol
    for b in probed.controls:
        pb, p = arm.pose.bones[b], probed.probes[b]
        loc_lim, rot_lim = _limits(pb)
        info = search_space.ChannelInfo(
            lock_location=tuple(pb.lock_location), lock_rotation=tuple(pb.lock_rotation),
            location_effective=bool((p.location > tol).any()), rotation_effective=bool((p.rotation > tol).any()),
            is_eye=naming.is_eye(b), location_limits=tuple(loc_lim), rotation_limits_deg=tuple(rot_lim),
            location_scale=probed.units[b])
        own = own_weight(weights, b)
        facial.append(FacialControl(
            name=b, parent=tree.parent[b], weighted=bool(own.max(initial=0) > 0), vertices=int((own > 0).sum()),
            impact_map=(imp := impact_filename(b, taken)), influence_map="influence/" + imp[len("impact/"):],
            search_space=SearchSpace(**search_space.search_space(face_height, info)),
            kind="eye" if info.is_eye else "bone",
            neutral=Channels(location=tuple(pb.location), rotation_quaternion=tuple(pb.rotation_quaternion),
                             scale=tuple(pb.scale)),
            moves_vertices=int(((p.location > tol) | (p.rotation > tol)).sum())))
    return facial
