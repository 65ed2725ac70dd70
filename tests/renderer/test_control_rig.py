"""Control-rig rules (pure Python, no Blender): when a rig counts as a control rig, which of its bones an
animator keys, the reasons for the others, tweakers only with the option, and plain rigs left as they were."""

from __future__ import annotations

import re

from rigfit_renderer import control_rig as cr
from rigfit_renderer.candidates import candidates
from rigfit_renderer.naming import BoneTree

FOLLOW = cr.ConstraintFacts("COPY_TRANSFORMS")
OFFSET_COPY = cr.ConstraintFacts("COPY_LOCATION", influence=0.5, offset=True)


def ctrl(name: str, coll: str = "Face (Primary)", **kw) -> cr.BoneFacts:
    return cr.BoneFacts(name=name, custom_shape=True, collections=(coll,), visible_collections=(coll,), **kw)


def test_control_rig_needs_custom_shapes_and_constraint_driven_deform_bones():
    shaped = ctrl("jaw_master")
    driven_def = cr.BoneFacts("DEF-jaw", deform=True, constraints=(cr.ConstraintFacts("STRETCH_TO"),))
    free_def = cr.BoneFacts("jaw", deform=True)
    assert cr.looks_like_control_rig({b.name: b for b in (shaped, driven_def)})
    assert not cr.looks_like_control_rig({b.name: b for b in (shaped, free_def)})  # shapes on a deform skeleton
    assert not cr.looks_like_control_rig({b.name: b for b in (driven_def, free_def)})  # no custom shapes
    muted = cr.BoneFacts("DEF-jaw", deform=True, constraints=(cr.ConstraintFacts("STRETCH_TO", muted=True),))
    limit = cr.BoneFacts("DEF-jaw", deform=True, constraints=(cr.ConstraintFacts("LIMIT_ROTATION"),))
    assert not cr.looks_like_control_rig({"a": shaped, "b": muted})
    assert not cr.looks_like_control_rig({"a": shaped, "b": limit})


def test_exclusion_reasons():
    assert cr.exclusion(ctrl("lips.L")) is None
    assert cr.exclusion(cr.BoneFacts("jaw", deform=True, custom_shape=True)).startswith("deform bone")
    assert cr.exclusion(cr.BoneFacts("helper")) == "helper bone of a control rig (no custom shape)"
    assert cr.exclusion(ctrl("x", hidden=True)) == "hidden bone"
    hidden_coll = cr.BoneFacts("x", custom_shape=True, collections=("Face",))
    assert cr.exclusion(hidden_coll) == "only in hidden bone collections (Face)"
    assert cr.exclusion(cr.BoneFacts("loose", custom_shape=True)) is None  # in no collection: always shown
    locked = ctrl("x", lock_location=(True,) * 3, lock_rotation=(True,) * 3)
    assert cr.exclusion(locked) == "every location and rotation channel locked"
    assert cr.exclusion(ctrl("x", constraints=(FOLLOW,))) == "driven by its own COPY_TRANSFORMS: nothing left to key"
    by_driver = ctrl("x", driven=frozenset({"location", "rotation"}))
    assert cr.exclusion(by_driver) == "driven by its own driver: nothing left to key"
    # location replaced, rotation locked: nothing left either
    half = ctrl("x", constraints=(cr.ConstraintFacts("COPY_LOCATION"),), lock_rotation=(True,) * 3)
    assert cr.exclusion(half).startswith("driven by its own COPY_LOCATION")


def test_channels_left_to_key_keep_a_control():
    assert cr.exclusion(ctrl("lid.T.L.002", constraints=(OFFSET_COPY,))) is None  # Rigify's in-between controls
    assert cr.exclusion(ctrl("x", constraints=(cr.ConstraintFacts("COPY_TRANSFORMS", influence=0.35),))) is None
    assert cr.exclusion(ctrl("x", constraints=(cr.ConstraintFacts("DAMPED_TRACK"),))) is None  # location is free
    assert cr.exclusion(ctrl("x", constraints=(cr.ConstraintFacts("LIMIT_LOCATION"),))) is None
    assert cr.exclusion(ctrl("x", driven=frozenset({"scale"}))) is None


def test_tweakers_only_with_the_option_and_beside_primaries():
    prim, tweak = ctrl("lips.L"), ctrl("lip.T.L.002", "Face (Secondary)")
    both = cr.BoneFacts("b", custom_shape=True, collections=("Face (Secondary)", "Face"),
                        visible_collections=("Face (Secondary)", "Face"))
    assert cr.is_tweaker(tweak) and not cr.is_tweaker(prim) and not cr.is_tweaker(both)
    assert cr.is_tweaker(ctrl("t", "Torso (Tweak)")) and cr.is_tweaker(ctrl("f", "Fingers (Detail)"))
    out = cr.tweaker_exclusions([prim, tweak, both], tweakers=False)
    assert out == {"lip.T.L.002": "tweaker (bone collection 'Face (Secondary)'): registered with --tweakers"}
    assert cr.tweaker_exclusions([prim, tweak], tweakers=True) == {}
    assert cr.tweaker_exclusions([tweak], tweakers=False) == {}  # no primaries: the tweakers are the controls


def _rigify_like() -> tuple[BoneTree, dict[str, cr.BoneFacts]]:
    parent = {"root": None, "head": "root", "DEF-jaw": "head", "MCH-jaw": "head", "jaw_master": "head",
              "lips.L": "jaw_master", "lip.T.L.002": "jaw_master", "teeth.B": "jaw_master", "WGT-helper": "head"}
    facts = {b: cr.BoneFacts(b) for b in parent}
    facts["DEF-jaw"] = cr.BoneFacts("DEF-jaw", deform=True, constraints=(cr.ConstraintFacts("STRETCH_TO"),))
    facts["jaw_master"] = ctrl("jaw_master", "Face")
    facts["lips.L"] = ctrl("lips.L")
    facts["lip.T.L.002"] = ctrl("lip.T.L.002", "Face (Secondary)")
    facts["teeth.B"] = ctrl("teeth.B", "Face")
    return BoneTree(parent), facts


def test_candidates_of_a_control_rig():
    tree, facts = _rigify_like()
    kept, excluded = candidates(tree, "head", None, None, facts)
    assert kept == ["jaw_master", "lips.L"]
    reasons = {e.name: e.reason for e in excluded}
    assert reasons["DEF-jaw"].startswith("deform bone of a control rig (DEF-)")
    assert reasons["MCH-jaw"] == "control-rig mechanism bone (MCH-/ORG-)"
    assert reasons["WGT-helper"] == "helper bone of a control rig (no custom shape)"
    assert reasons["teeth.B"] == "teeth bone"
    assert reasons["lip.T.L.002"].startswith("tweaker")
    assert [e.name for e in excluded] == [b for b in tree.descendants("head") if b in reasons]  # tree order
    kept, _ = candidates(tree, "head", None, None, facts, tweakers=True)
    assert kept == ["jaw_master", "lips.L", "lip.T.L.002"]  # breadth first, as the bone tree orders them
    kept, excluded = candidates(tree, "head", re.compile("^(WGT|teeth)"), re.compile("^lips"), facts)
    assert kept == ["jaw_master", "WGT-helper", "teeth.B"]  # --include overrides every rule
    assert {e.name: e.reason for e in excluded}["lips.L"] == "excluded by --exclude"


def test_plain_rigs_are_unchanged_by_the_rules():
    """A deform skeleton (no custom shapes), even named like Rigify: the same candidates with facts or without."""
    parent = {"root": None, "DEF-spine.006": "root", "DEF-jaw": "DEF-spine.006", "jaw": "DEF-spine.006",
              "lid.T.L": "DEF-spine.006", "tongue": "jaw", "MCH-x": "jaw", "Head.tip": "DEF-spine.006"}
    tree = BoneTree(parent)
    facts = {b: cr.BoneFacts(b, deform=True, constraints=(FOLLOW,) if b.startswith("DEF") else ()) for b in parent}
    for inc, exc in ((None, None), (re.compile("tongue"), re.compile("lid"))):
        assert candidates(tree, "DEF-spine.006", inc, exc, facts, True) == candidates(tree, "DEF-spine.006", inc, exc)
    assert not cr.looks_like_control_rig(facts)


def test_head_control_follows_the_copy_chain_to_a_bone_an_animator_turns():
    copy = lambda t, **kw: cr.ConstraintFacts("COPY_TRANSFORMS", subtarget=t, **kw)  # noqa: E731
    facts = {
        "ORG-head": cr.BoneFacts("ORG-head", constraints=(copy("MCH-head"),)),
        "MCH-head": cr.BoneFacts("MCH-head", constraints=(cr.ConstraintFacts("COPY_ROTATION", subtarget="head"),)),
        "head": ctrl("head", "Torso"),
        "DEF-head": cr.BoneFacts("DEF-head", deform=True, constraints=(copy("ORG-head"),)),
    }
    assert cr.head_control("DEF-head", facts) == "head"
    assert cr.head_control("head", facts) == "head"  # a head bone that copies nothing is its own control
    half = dict(facts, **{"ORG-head": cr.BoneFacts("ORG-head", constraints=(copy("head", influence=0.5),))})
    assert cr.head_control("ORG-head", half) == "ORG-head"  # a partial copy: the head bone keeps its rotation
    locked = dict(facts, head=ctrl("head", "Torso", lock_rotation=(True, True, True)))
    assert cr.head_control("DEF-head", locked) is None
    tracked = dict(facts, head=ctrl("head", "Torso", constraints=(cr.ConstraintFacts("DAMPED_TRACK"),)))
    assert cr.head_control("DEF-head", tracked) is None  # its rotation is the rig's, not the animator's
    loop = {"a": cr.BoneFacts("a", constraints=(copy("b"),)), "b": cr.BoneFacts("b", constraints=(copy("a"),))}
    assert cr.head_control("a", loop) is None
