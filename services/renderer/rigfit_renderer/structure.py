"""Bone structure (pure Python, no bpy): the head bone when no bone is named like one, and the controls that
only duplicate their parent (`duplicated_by_parent`).

First by the face's parts (`head_by_face_parts`): where deforming, non-mechanism bones are named like parts
of a face (jaw, chin, nose, lips, lids, brows, eyes, ...), the head is the deepest bone whose subtree holds
nearly all of them, or above it the first weighted bone not named like a part (a jaw carrying its chin, or
an unweighted group of face bones, is not the head), unless that bone carries nearly every weighted bone of
the rig (stray parts, such as an eye target under the root, must not make the root the head; a bust is left
to the count rule). A creature with three face bones and two five-fingered hands, or a long body whose spine
is "compact", defeats the count rule below; face-part names do not.

Else by count (`head_by_structure`): the head is where a rig keeps its face bones: the bone with the most weighted
bones in its subtree (itself included) whose subtree deforms a compact part of the body (a hand has many bones too,
but fewer than a face with a few lids, lips and brows; an ancestor such as the chest also carries the arms, so what
it deforms is not compact). Of that bone and the bones below it that hold nearly all of those (the neck above the
head holds them too), the deepest one wins. A bust (the mesh is the head) has no compact subtree: there the same
rule runs over every bone.
"""

from __future__ import annotations

from collections.abc import Callable

from .naming import FACE_PART_RE, BoneTree, is_mechanism

MIN_PARTS = 2  # fewer bones named like face parts: no evidence, the count rule decides
PARTS_HELD = 0.8  # the head's subtree holds at least this share of them
COMPACT = 0.5  # a subtree's deformed vertices span at most this share of the whole body's extent
NEARLY_ALL = 0.9  # a deeper bone holding this share of the best count wins over its ancestor
MIN_WEIGHTED = 3  # fewer weighted bones below: no face to find


class NoHeadStructure(LookupError):
    """No bone has a compact subtree of weighted bones: nothing looks like a head."""


def head_by_structure(tree: BoneTree, weighted: set[str], extent: Callable[[str], float], body_extent: float) -> str:
    """The head bone of module docstring's rule. `extent(bone)`: the largest extent of the vertices the bone and
    its subtree deform (0 when none); `body_extent`: the same for the whole rig. Raises NoHeadStructure."""
    counts = {b: sum(1 for d in [b, *tree.descendants(b)] if d in weighted) for b in tree.parent}  # self included
    cands = [b for b, n in counts.items() if n >= MIN_WEIGHTED]
    compact = [b for b in cands if 0 < extent(b) <= COMPACT * body_extent] or [b for b in cands if extent(b) > 0]
    if not compact:
        raise NoHeadStructure("no bone carries a group of weighted bones")
    top = max(compact, key=lambda b: (counts[b], -len(tree.ancestors(b))))
    near = [b for b in compact if (b == top or top in tree.ancestors(b)) and counts[b] >= NEARLY_ALL * counts[top]]
    return max(near, key=lambda b: len(tree.ancestors(b)))


def head_by_face_parts(tree: BoneTree, weighted: set[str]) -> str | None:
    """The head by the face's parts (module docstring), or None: fewer than MIN_PARTS such bones, no bone
    holding PARTS_HELD of them, or one carrying NEARLY_ALL of the weighted bones."""
    deforming = {a for w in weighted for a in [w, *tree.ancestors(w)]}  # bones with a weighted bone at or below
    parts = [b for b in deforming if FACE_PART_RE.search(b.lower()) and not is_mechanism(b)]
    if len(parts) < MIN_PARTS:
        return None
    held: dict[str, int] = {}
    for b in parts:
        for a in [b, *tree.ancestors(b)]:
            held[a] = held.get(a, 0) + 1
    enough = [b for b, n in held.items() if n >= PARTS_HELD * len(parts)]
    if not enough:  # the parts are spread over several trees
        return None
    head = max(enough, key=lambda b: len(tree.ancestors(b)))
    while (FACE_PART_RE.search(head.lower()) or head not in weighted) and tree.parent.get(head) is not None:
        head = tree.parent[head]
    carried = sum(1 for w in weighted if w == head or head in tree.ancestors(w))
    return head if carried < NEARLY_ALL * len(weighted) else None


def duplicated_by_parent(tree: BoneTree, controls: list[str], weighted: set[str],
                         distance: Callable[[str, str], float], tol: float,
                         moves_within: Callable[[str, str], bool]) -> dict[str, str]:
    """{control: the control it duplicates} for each weighted control at its parent control's pivot (`distance`
    between their heads <= tol), moving nothing its parent does not (`moves_within(control, parent)`), where
    that parent deforms nothing itself and has no other control child there: the parent's own skin on a
    helper bone (a jaw whose weights sit on a child at its pivot), whose motion the parent's rotation and
    location make; on its own it would tear that skin from what else the parent carries. Two controls for
    one motion fitted worse (docs/zoo.md). Children of a parent that several share a pivot with (lips
    fanning out from one point), and a control rig's unweighted tweakers, stay."""
    kept = set(controls)
    out: dict[str, str] = {}
    for c in controls:
        p = tree.parent.get(c)
        if c not in weighted or p not in kept or p in weighted or distance(c, p) > tol:
            continue
        if any(k != c and k in kept and distance(k, p) <= tol for k in tree.children(p)):
            continue
        if moves_within(c, p):
            out[c] = p
    return out
