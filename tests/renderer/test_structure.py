"""Head by structure (pure Python): the bone that carries a compact group of weighted bones."""
import pytest

from rigfit_renderer.naming import BoneTree
from rigfit_renderer.structure import NoHeadStructure, head_by_structure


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
