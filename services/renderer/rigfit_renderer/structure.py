"""Finding the head bone by structure when no bone is named like one (pure Python, no bpy).

The head is where a rig keeps its face bones: the bone with the most weighted bones in its subtree (itself
included) whose subtree deforms a compact part of the body (a hand has many bones too, but fewer than a face
with a few lids, lips and brows; an ancestor such as the chest also carries the arms, so what it deforms is
not compact). Of that bone and the bones below it that hold nearly all of those (the neck above the head holds
them too), the deepest one wins. A bust (the mesh is the head) has no compact subtree: there the same rule
runs over every bone.
"""

from __future__ import annotations

from collections.abc import Callable

from .naming import BoneTree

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
