"""Which bones below the head are worth probing as facial controls, and why the others are left out (pure
Python, no bpy): the name rules of every rig, a control rig's DEF-/MCH-/ORG- machinery, and for a rig that
looks like a control rig the rules of control_rig.py. --exclude wins over everything, --include over every
other rule.
Contract: candidates and excluded bones come in the bone tree's order (`BoneTree.descendants`); the reasons
are the ones docs/contract.md lists; without `facts` (or for a rig that is not a control rig) the result is
the one registration always gave.
"""

from __future__ import annotations

import re

from rigfit_proto.registration import ExcludedBone

from . import control_rig, naming


def candidates(tree: naming.BoneTree, head: str, inc: re.Pattern | None, exc: re.Pattern | None,
               facts: dict[str, control_rig.BoneFacts] | None = None,
               tweakers: bool = False) -> tuple[list[str], list[ExcludedBone]]:
    """The bones below `head` worth probing, and those left out by name (--exclude, hair/tongue/teeth, a
    control rig's DEF-/MCH-/ORG- machinery) with the reason; --include forces a bone back in. Given the rig's
    `facts` and a rig that looks like a control rig (control_rig.py), only what an animator keys stays
    (tweakers only with `tweakers`); for any other rig `facts` changes nothing."""
    if facts is not None and control_rig.looks_like_control_rig(facts):
        return _control_rig_candidates(tree.descendants(head), inc, exc, facts, tweakers)
    below = tree.descendants(head)
    excluded: list[ExcludedBone] = []
    rigify_like = any(b.startswith("DEF-") for b in tree.parent) and any(not naming.is_mechanism(b) and
                                                                         not b.startswith("DEF-") for b in below)
    kept = []
    for b in below:
        if exc and exc.search(b):
            excluded.append(ExcludedBone(name=b, reason="excluded by --exclude"))
            continue
        forced = bool(inc and inc.search(b))
        reason = naming.name_exclusion(b)
        if reason is None and rigify_like and naming.is_mechanism(b):
            reason = _MECHANISM
        if reason is None and rigify_like and b.startswith("DEF-"):
            reason = _DEF
        if reason and not forced:
            excluded.append(ExcludedBone(name=b, reason=reason))
        else:
            kept.append(b)
    return kept, excluded


_MECHANISM = "control-rig mechanism bone (MCH-/ORG-)"
_DEF = "deform bone of a control rig (DEF-): its controls move it"


def _control_rig_candidates(below: list[str], inc: re.Pattern | None, exc: re.Pattern | None,
                            facts: dict[str, control_rig.BoneFacts],
                            tweakers: bool) -> tuple[list[str], list[ExcludedBone]]:
    """A control rig's candidates: the name rules, then control_rig's rules, then the tweakers; the reasons in
    the bone tree's order; --exclude wins over everything, --include over every other rule."""
    reasons: dict[str, str] = {}
    for b in below:
        if exc and exc.search(b):
            reasons[b] = "excluded by --exclude"
            continue
        if inc and inc.search(b):
            continue
        reason = naming.name_exclusion(b)
        if reason is None and naming.is_mechanism(b):
            reason = _MECHANISM
        if reason is None and b.startswith("DEF-"):
            reason = _DEF
        reason = reason or control_rig.exclusion(facts[b])
        if reason:
            reasons[b] = reason
    free = [facts[b] for b in below if b not in reasons and not (inc and inc.search(b))]
    reasons.update(control_rig.tweaker_exclusions(free, tweakers))
    kept = [b for b in below if b not in reasons]
    return kept, [ExcludedBone(name=b, reason=reasons[b]) for b in below if b in reasons]
