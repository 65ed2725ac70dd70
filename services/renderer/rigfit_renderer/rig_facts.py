"""Reading what a rig says of its bones out of Blender (custom shapes, bone collections and their
visibility, locks, constraints, drivers) into control_rig.BoneFacts, for the pure-Python rules there.

Contract: reads only, never changes the scene; one BoneFacts per bone of the armature.
"""

from __future__ import annotations

import re

import bpy

from .control_rig import BoneFacts, ConstraintFacts

_CHANNEL = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(location|rotation_\w+|scale)$')
_GROUP = {"location": "location", "scale": "scale"}


def _constraint(c: bpy.types.Constraint, arm: bpy.types.Object) -> ConstraintFacts:
    mix = getattr(c, "mix_mode", "REPLACE")
    targets = [t.target for t in c.targets] if c.type == "ARMATURE" else [getattr(c, "target", None)]
    return ConstraintFacts(type=c.type, influence=float(c.influence), muted=bool(c.mute),
                           offset=bool(getattr(c, "use_offset", False)) or mix not in ("REPLACE", None),
                           same_rig=any(t == arm for t in targets),
                           subtarget=str(getattr(c, "subtarget", "") or "") if getattr(c, "target", None) == arm else "")


def _driven(arm: bpy.types.Object) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    ad = arm.animation_data
    for d in (ad.drivers if ad else ()):
        if d.mute:
            continue
        m = _CHANNEL.match(d.data_path)
        if m:
            name = m.group(1).replace('\\"', '"').replace("\\\\", "\\")
            out.setdefault(name, set()).add(_GROUP.get(m.group(2), "rotation"))
    return out


def bone_facts(arm: bpy.types.Object) -> dict[str, BoneFacts]:
    """BoneFacts of every bone of `arm`, by name. A bone collection is visible when it and its parents are."""
    driven = _driven(arm)
    out = {}
    for b in arm.data.bones:
        pb = arm.pose.bones[b.name]
        colls = tuple(c.name for c in b.collections)
        shown = tuple(c.name for c in b.collections if c.is_visible and c.is_visible_ancestors)
        out[b.name] = BoneFacts(
            name=b.name, deform=bool(b.use_deform), custom_shape=pb.custom_shape is not None,
            hidden=bool(b.hide or getattr(pb, "hide", False)), collections=colls, visible_collections=shown,
            lock_location=tuple(bool(x) for x in pb.lock_location),
            lock_rotation=tuple(bool(x) for x in pb.lock_rotation),
            constraints=tuple(_constraint(c, arm) for c in pb.constraints),
            driven=frozenset(driven.get(b.name, ())))
    return out
