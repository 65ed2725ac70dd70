"""Head by structure (pure Python): the bone that carries the bones named like face parts, else the bone that
carries a compact group of weighted bones."""
import pytest

from rigfit_renderer.naming import BoneTree
from rigfit_renderer.structure import NoHeadStructure, duplicated_by_parent, head_by_face_parts, head_by_structure


def _body(face: int, fingers: int):
    parent = {"root": None, "spine": "root", "chest": "spine", "neckA": "chest", "neckB": "neckA",
              "arm.L": "chest", "hand.L": "arm.L", "arm.R": "chest", "hand.R": "arm.R", "leg": "root"}
    parent.update({f"face{i}": "neckB" for i in range(face)})
    parent.update({f"finger{s}{i}": f"hand.{s}" for s in "LR" for i in range(fingers)})
    extent = {"root": 1.8, "spine": 1.6, "chest": 1.6, "neckA": 0.3, "neckB": 0.25, "arm.L": 0.7, "arm.R": 0.7,
              "hand.L": 0.2, "hand.R": 0.2, "leg": 0.9}
    return BoneTree(parent), (lambda b: extent.get(b, 0.05)), set(parent) - {"root"}


def test_the_face_wins_over_hands_and_the_chest():
    tree, extent, weighted = _body(face=30, fingers=15)
    assert head_by_structure(tree, weighted, extent, 1.8) == "neckB"  # deeper than neckA, which holds the same


def test_a_hand_with_nearly_as_many_bones_is_not_taken_for_the_head():
    tree, extent, weighted = _body(face=20, fingers=19)  # 21 in neckB's subtree, 20 in each hand's: same depth
    assert head_by_structure(tree, weighted, extent, 1.8) == "neckB"
    tree, extent, weighted = _body(face=22, fingers=19)
    tree.parent["hand.L"], tree.parent["arm.L"] = "arm.L", "spine"  # the hand one level shallower than neckB
    assert head_by_structure(tree, weighted, extent, 1.8) == "neckB"


def test_a_bust_without_compact_subtrees_falls_back_to_every_bone():
    tree = BoneTree({"root": None, "neck": "root", "head": "neck", **{f"f{i}": "head" for i in range(12)}})
    weighted = {"neck", "head", *(f"f{i}" for i in range(12))}
    assert head_by_structure(tree, weighted, lambda b: 0.3, 0.3) == "head"


def test_no_weighted_group_is_no_head():
    tree = BoneTree({"root": None, "a": "root"})
    with pytest.raises(NoHeadStructure):
        head_by_structure(tree, {"a"}, lambda b: 0.1, 1.0)


def _creature():
    """kaiju's shape with its head renamed: a long spine, hands of 7 bones, a head of 3 face bones; `extent`:
    what a bone's subtree deforms (the body is 1.0 across, the head 0.15)."""
    parent = {"root": None, "Hips": "root", "Tail": "Hips", "Spine_1": "Hips", "Spine_2": "Spine_1",
              "Spine_3": "Spine_2", "Spine_4": "Spine_3", "bone_000": "Spine_4", "Nose": "bone_000",
              "Chin": "bone_000", "Chin_Tip": "Chin"}
    for s in "LR":
        parent.update({f"Shoulder_{s}": "Spine_2", f"Hand_{s}": f"Shoulder_{s}",
                       **{f"Finger{i}_{s}": f"Hand_{s}" for i in range(6)}})
    sizes = {"root": 1.0, "Hips": 1.0, "Tail": 0.6, "Spine_1": 0.45, "Spine_2": 0.45, "Spine_3": 0.2, "Spine_4": 0.18}
    return BoneTree(parent), set(parent) - {"root"}, (lambda b: sizes.get(b, 0.15))


def test_a_creature_with_few_face_bones_has_its_head_found_by_their_names():
    tree, weighted, extent = _creature()
    assert head_by_face_parts(tree, weighted) == "bone_000"  # Chin carries Chin_Tip: a part itself
    assert head_by_structure(tree, weighted, extent, 1.0) != "bone_000"  # what the count rule took


def test_a_stray_part_elsewhere_is_outvoted_or_decides_nothing():
    tree, weighted, extent = _creature()
    tree.parent.update({"Mouth_L": "bone_000", "Brow_L": "bone_000", "Eye_target": "root"})
    weighted |= {"Mouth_L", "Brow_L", "Eye_target"}
    assert head_by_face_parts(tree, weighted) == "bone_000"  # 5 of 6 parts below it
    tree.parent.update({"EarRing_L": "Hips", "Cheek_Butt": "Hips"})  # now only the root holds 80% of them
    weighted |= {"EarRing_L", "Cheek_Butt"}
    assert head_by_face_parts(tree, weighted) is None  # Hips, the deepest holding them, carries the whole rig
    tree.parent.update({"EarRing_L": None, "Cheek_Butt": None, "Eye_target": None})  # parts in four trees
    assert head_by_face_parts(tree, weighted) is None


def test_an_unweighted_group_of_face_bones_is_not_the_head_and_too_few_parts_decide_nothing():
    tree, weighted, extent = _creature()
    for b in ("Nose", "Chin"):
        tree.parent[b] = "FaceGroup"
    tree.parent["FaceGroup"] = "bone_000"
    assert head_by_face_parts(tree, weighted) == "bone_000"  # FaceGroup deforms nothing itself
    lone = BoneTree({"root": None, "spine": "root", "head_x": "spine", "jaw": "head_x", "arm": "spine"})
    assert head_by_face_parts(lone, {"jaw", "arm"}) is None  # one part: no evidence
    words = BoneTree({"root": None, "forearm": "root", "spear": "root"})
    assert head_by_face_parts(words, {"forearm", "spear"}) is None


def test_a_weighted_child_at_its_unweighted_parents_pivot_is_the_parents_skin():
    # jaw (no weights) -> jaw_skin (its weights, at its pivot), chin (elsewhere); mouth -> two lips at one point;
    # brow (no weights) -> brow_def (elsewhere); nose_ctl (not a control) -> nose (at its pivot)
    tree = BoneTree({"head": None, "jaw": "head", "jaw_skin": "jaw", "chin": "jaw", "mouth": "head",
                     "lip_t": "mouth", "lip_b": "mouth", "eye": "head", "eye_def": "eye", "brow": "head",
                     "brow_def": "brow", "nose_ctl": "head", "nose": "nose_ctl"})
    at = {"head": 0, "jaw": 1, "jaw_skin": 1, "chin": 2, "mouth": 3, "lip_t": 3, "lip_b": 3, "eye": 4, "eye_def": 4,
          "brow": 5, "brow_def": 6, "nose": 7}  # no pivot for nose_ctl: only controls are measured

    def distance(a, b):
        return abs(at[a] - at[b])

    weighted = {"jaw_skin", "chin", "lip_t", "lip_b", "eye", "eye_def", "brow_def", "nose"}
    controls = ["jaw", "jaw_skin", "chin", "mouth", "lip_t", "lip_b", "eye", "eye_def", "brow", "brow_def", "nose"]
    always = lambda c, p: True  # noqa: E731
    assert duplicated_by_parent(tree, controls, weighted, distance, 0.01, always) == {"jaw_skin": "jaw"}
    # an unweighted child (a tweaker) stays; so does one that moves what its parent does not
    assert duplicated_by_parent(tree, controls, weighted - {"jaw_skin"}, distance, 0.01, always) == {}
    assert duplicated_by_parent(tree, controls, weighted, distance, 0.01, lambda c, p: False) == {}
    # the distance decides: with a tolerance that reaches the chin, the jaw's two children share its pivot
    assert duplicated_by_parent(tree, controls, weighted, distance, 1.5, always) == {"brow_def": "brow"}
