"""Bone-name logic, pure Python (no bpy): head-bone detection, default exclusions, eye bones.

Rigs come from many tools, each with its own naming scheme (`Head`, `mHead`, `DEF-head`,
`DEF-spine.006`, `mixamorig:Head`, `J_Bip_C_Head`, `head_Armature`, ...). Everything here works on
plain names and a parent map, so it is unit-tested without Blender.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# Prefixes and suffixes that naming schemes wrap around a plain body-part name.
_PREFIXES = (
    r"mixamorig\d*[:_]", r"def[-_.]", r"org[-_.]", r"j_bip_c_", r"j_bip_", r"bip0*1[ _]", r"cc_base_",
    r"valvebiped\.bip01_", r"c_", r"b_", r"bn_", r"jnt_", r"rig_", r"ctrl_", r"armature[_.:]",
)
_SUFFIXES = (r"_armature", r"_jnt", r"_joint", r"_bone", r"_bn", r"_ctrl", r"\.\d{3}", r"_m", r"\.x")
_PREFIX_RE = re.compile(r"^(?:" + "|".join(_PREFIXES) + r")")
_SUFFIX_RE = re.compile(r"(?:" + "|".join(_SUFFIXES) + r")$")
_END_RE = re.compile(r"(^|[^a-z])(end|tip|nub|headtop)([^a-z]|$)|_end$|\.tip$|_tip$|end$|nub$")


def normalise(name: str) -> str:
    """Strip scheme prefixes/suffixes and lower-case: `mixamorig:Head` -> `head`."""
    n = name.strip().lower()
    for _ in range(3):
        m = _PREFIX_RE.match(n)
        if not m:
            break
        n = n[m.end():]
    for _ in range(3):
        m = _SUFFIX_RE.search(n)
        if not m or m.start() == 0:
            break
        n = n[: m.start()]
    return n


def head_score(name: str) -> int:
    """How strongly a name says "head bone": 3 exact, 2 a known alias, 1 contains "head", 0 no."""
    raw = name.lower()
    n = normalise(name)
    if _END_RE.search(n) or "headtop" in n.replace("_", "").replace(" ", ""):
        return 0
    if n in ("head", "mhead", "head1"):
        return 3
    if re.fullmatch(r"(def|org)[-_.]spine\.006", raw):  # Rigify's head deform/original bone
        return 2
    if "head" in n and not any(w in n for w in ("forehead", "hair", "headband", "headphone")):
        return 1
    return 0


@dataclass(frozen=True)
class BoneTree:
    """The armature's hierarchy: `parent[name]` is the parent's name or None."""

    parent: dict[str, str | None]

    def children(self, name: str) -> list[str]:
        return [b for b, p in self.parent.items() if p == name]

    def descendants(self, name: str) -> list[str]:
        """All bones below `name`, parents before children (breadth first, stable order)."""
        out: list[str] = []
        frontier = [name]
        while frontier:
            nxt: list[str] = []
            for f in frontier:
                kids = self.children(f)
                out.extend(kids)
                nxt.extend(kids)
            frontier = nxt
        return out

    def ancestors(self, name: str) -> list[str]:
        out = []
        p = self.parent.get(name)
        while p is not None:
            out.append(p)
            p = self.parent.get(p)
        return out


class HeadBoneNotFound(LookupError):
    """No bone looks like a head; the message tells the user to pass --head-bone."""


def detect_head_bone(tree: BoneTree, weighted: set[str] | None = None) -> str:
    """Pick the head bone by name across naming schemes.

    Among bones whose name says "head" (see `head_score`), prefer the one with the most weighted
    descendants (a control rig's `head` widget may carry nothing while `ORG-spine.006` carries the
    face), then the stronger name, then the one highest in the hierarchy.
    Raises HeadBoneNotFound when no name qualifies.
    """
    weighted = weighted or set()
    scored = [(head_score(b), b) for b in tree.parent]
    cands = [(s, b) for s, b in scored if s > 0]
    if not cands:
        raise HeadBoneNotFound(
            "no head bone found by name (tried head, Head, mHead, DEF-head, DEF-spine.006, mixamorig:Head, "
            "J_Bip_C_Head, ...): pass --head-bone NAME"
        )

    def key(c: tuple[int, str]) -> tuple[int, int, int, int]:
        s, b = c
        below = tree.descendants(b)
        return (sum(1 for d in below if d in weighted), s, len(below), -len(tree.ancestors(b)))

    return max(cands, key=key)[1]


# Default exclusions: (reason, pattern on the lower-cased raw name).
_EXCLUDE_RULES: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("hair/spring bone", re.compile(r"hair|spring|ponytail|pony|braid|bang|ahoge|j_sec_|_sec_|secondary|physics|jiggle")),
    ("tongue bone", re.compile(r"tongue")),
    ("teeth bone", re.compile(r"teeth|tooth")),
)
# parts of a face in bone names (lower case): what the head bone carries when no bone is named like a head
FACE_PART_RE = re.compile(r"jaw|chin|nose|nostril|lip|mouth|brow|lid|eye|cheek|(?<![a-z])ear|tongue|teeth|tooth|"
                          r"lash|pupil|mandible")
_MECHANISM_RE = re.compile(r"^(mch|org)[-_.]", re.IGNORECASE)


def name_exclusion(name: str) -> str | None:
    """The default reason to leave this bone out of the facial controls, judged by name alone."""
    low = name.lower()
    for reason, pat in _EXCLUDE_RULES:
        if pat.search(low):
            return reason
    return None


def is_mechanism(name: str) -> bool:
    """Control-rig helper bones (Rigify's MCH-/ORG-): internal machinery, never what an animator keys."""
    return bool(_MECHANISM_RE.match(name))


def is_end_leaf(name: str) -> bool:
    """Names of end/tip leaves (`Head.tip`, `Chin_Tip`, `HairBall_L_End`, `HeadTop_End`)."""
    return bool(_END_RE.search(name.lower()))


def is_eye(name: str) -> bool:
    """Eye (gaze) bones: rotation-only controls. Lids and brows are not eyes."""
    low = name.lower()
    if any(w in low for w in ("lid", "brow", "lash", "socket")):
        return False
    return "eye" in low or low.startswith("ojo")
