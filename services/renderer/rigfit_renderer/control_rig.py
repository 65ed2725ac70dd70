"""Which bones of a control rig (Rigify-style) an animator keys: pure Python, no bpy.

A control rig is told apart from a plain deform skeleton by two marks together: bones drawn with custom
shapes, and deform bones that follow constraints (their controls move them). Only for such a rig do the rules
here apply (a plain rig registers exactly as before). A control is a bone an animator keys: not a deform or
helper bone (helpers carry no custom shape), not hidden, in at least one visible bone collection when it is
in any, with some location or rotation channel neither locked nor overridden by a constraint or driver of its
own (constraints that add to the channels, such as Rigify's offset COPY_LOCATION, leave them keyable; limit
constraints only bound the search space). Tweakers, bones whose visible collections are all named like
secondary / tweak / detail collections (Rigify's "Face (Secondary)"), come only with the `tweakers` option,
and only where primary controls exist beside them.
Contract: `exclusion` returns None (a candidate) or the one reason docs/contract.md lists.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

TWEAKER_RE = re.compile(r"secondary|tweak|detail", re.IGNORECASE)
FULL = 0.999  # influence at or above this replaces a channel entirely

# channel groups a constraint type replaces when it is active at full influence and does not add an offset
_REPLACES = {
    "COPY_TRANSFORMS": ("location", "rotation"),
    "COPY_LOCATION": ("location",),
    "COPY_ROTATION": ("rotation",),
    "DAMPED_TRACK": ("rotation",),
    "TRACK_TO": ("rotation",),
    "LOCKED_TRACK": ("rotation",),
    "STRETCH_TO": ("rotation",),
    "IK": ("rotation",),
    "SPLINE_IK": ("location", "rotation"),
    "TRANSFORM": ("location", "rotation"),
}


_FOLLOWS = set(_REPLACES) | {"CHILD_OF", "ARMATURE"}


@dataclass(frozen=True)
class ConstraintFacts:
    """One constraint as it acts: type, influence, whether muted, whether it adds to the owner's channels
    (use_offset, or a mix mode other than REPLACE), whether it targets a bone of the same armature."""
    type: str
    influence: float = 1.0
    muted: bool = False
    offset: bool = False
    same_rig: bool = True
    subtarget: str = ""  # the target bone, when it targets one of the same armature


@dataclass(frozen=True)
class BoneFacts:
    """What the rig says of one bone: deform flag, custom shape, hidden, its bone collections and which of
    them are visible, locked channels (3 location, 3 rotation), constraints, driven channel groups."""
    name: str
    deform: bool = False
    custom_shape: bool = False
    hidden: bool = False
    collections: tuple[str, ...] = ()
    visible_collections: tuple[str, ...] = ()
    lock_location: tuple[bool, bool, bool] = (False, False, False)
    lock_rotation: tuple[bool, bool, bool] = (False, False, False)
    constraints: tuple[ConstraintFacts, ...] = ()
    driven: frozenset[str] = field(default_factory=frozenset)  # of "location", "rotation", "scale"


def follows_bones(f: BoneFacts) -> bool:
    """True when an active constraint of a following kind (not a limit) makes the bone follow its rig."""
    return any(not c.muted and c.influence > 0 and c.same_rig and c.type in _FOLLOWS
               for c in f.constraints)


def looks_like_control_rig(facts: dict[str, BoneFacts]) -> bool:
    """Custom shapes on some bones and deform bones that follow constraints: a control rig."""
    bones = facts.values()
    return any(f.custom_shape for f in bones) and any(f.deform and follows_bones(f) for f in bones)


def overridden(f: BoneFacts) -> dict[str, list[str]]:
    """Per channel group ("location", "rotation"), what replaces the bone's own channels: constraint types at
    full influence without an offset, or "driver"."""
    out: dict[str, list[str]] = {}
    for c in f.constraints:
        if c.muted or c.influence < FULL or c.offset:
            continue
        for group in _REPLACES.get(c.type, ()):
            out.setdefault(group, []).append(c.type)
    for group in ("location", "rotation"):
        if group in f.driven:
            out.setdefault(group, []).append("driver")
    return out


def is_tweaker(f: BoneFacts) -> bool:
    """Every visible bone collection of the bone is named like a tweaker collection."""
    shown = f.visible_collections
    return bool(shown) and all(TWEAKER_RE.search(c) for c in shown)


def exclusion(f: BoneFacts) -> str | None:
    """Why this bone of a control rig is no animator control (tweakers aside), or None."""
    if f.deform:
        return "deform bone of a control rig: its controls move it"
    if not f.custom_shape:
        return "helper bone of a control rig (no custom shape)"
    if f.hidden:
        return "hidden bone"
    if f.collections and not f.visible_collections:
        return f"only in hidden bone collections ({', '.join(f.collections)})"
    over = overridden(f)
    free = {g for g, locks in (("location", f.lock_location), ("rotation", f.lock_rotation))
            if not all(locks) and g not in over}
    if not free:
        if over:
            kinds = sorted({k for ks in over.values() for k in ks})
            return f"driven by its own {', '.join(kinds)}: nothing left to key"
        return "every location and rotation channel locked"
    return None


_COPIES = ("COPY_TRANSFORMS", "COPY_ROTATION")  # what makes a head bone follow a control's rotation as it is


def head_control(head: str, facts: dict[str, BoneFacts]) -> str | None:
    """The bone an animator turns the head of a control rig with: the end of the chain of full-influence
    COPY_TRANSFORMS / COPY_ROTATION constraints (no offset, a bone of the same rig, the last such constraint of
    each bone wins) from the head bone `head` (the head bone itself when it copies nothing), when that bone's
    rotation is its own to key: not every axis locked, not replaced by a constraint or driver. None otherwise
    (a chain that ends at a helper the rig turns itself)."""
    name, seen = head, {head}
    while True:
        f = facts.get(name)
        src = [c.subtarget for c in (f.constraints if f else ()) if c.type in _COPIES and not c.muted
               and c.influence >= FULL and not c.offset and c.same_rig and c.subtarget in facts]
        if not src or src[-1] in seen:
            break
        name = src[-1]
        seen.add(name)
    f = facts.get(name)
    if f is None or f.hidden or all(f.lock_rotation) or "rotation" in overridden(f):
        return None
    return name


TWEAKER_REASON = "tweaker (bone collection {}): registered with --tweakers"


def tweaker_exclusions(kept: list[BoneFacts], tweakers: bool) -> dict[str, str]:
    """The tweakers among the kept candidates, with their reason, unless `tweakers` is on or no primary
    control is left beside them."""
    if tweakers or all(is_tweaker(f) for f in kept):
        return {}
    return {f.name: TWEAKER_REASON.format(", ".join(repr(c) for c in f.visible_collections))
            for f in kept if is_tweaker(f)}
