"""Rig registration: rig file -> registration folder (registration.json, neutral.png, impact maps).

Steps: import (scripts off) -> head bone -> candidate bones below it -> probe the evaluated mesh for
controls -> facing -> face camera -> render settings (a baked skin pattern for untextured rigs,
skin_pattern.py) -> save `scene.blend` -> reopen it through the
render engine (the one image path) -> neutral.png and impact maps -> registration.json.
Contract: the folder is self-contained: a render worker needs nothing else.
"""

from __future__ import annotations

import logging
import math
import re
import tempfile
import time
from difflib import get_close_matches
from pathlib import Path

import bpy
import numpy as np

from rigfit_proto.errors import scrub_paths, untraced
from rigfit_proto.pose import Pose
from rigfit_proto.registration import (
    Camera, Channels, ExcludedBone, FacialControl, ImpactNode, Registration, RenderSettings, RigInfo, RigModelCheck, SearchSpace, ShapeKey,
    SkinPattern,
)

from . import geometry, naming, search_space, skin_pattern, structure, textures
from .engine import SCENE_FILE, BlenderEngine
from .errors import RegistrationError
from .impact import impact_filename, render_vertex_maps
from .images import write_png
from .importer import import_rig
from .probe import probe_bones
from .rigdata import bone_tree, evaluated_positions, mesh_weights, own_weight, subtree_weight

log = logging.getLogger("rigfit.renderer.registration")
MOVE_TOL = 1e-4  # of the face height: smaller displacements are numerical noise


def _compile(pattern: str | None, flag: str) -> re.Pattern[str] | None:
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as e:
        raise RegistrationError(f"{flag} {pattern!r} is not a valid regular expression: {e}") from None


def _to_quaternion(arm: bpy.types.Object) -> None:
    """Pose bones to rotation mode QUATERNION, keeping their orientation (the pose format's mode)."""
    for pb in arm.pose.bones:
        if pb.rotation_mode != "QUATERNION":
            pb.rotation_mode = "QUATERNION"  # Blender converts the stored rotation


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
                rot[i] = (math.degrees(getattr(c, f"min_{ax}") - euler[i]), math.degrees(getattr(c, f"max_{ax}") - euler[i]))
    return loc, rot


_FOLLOW_TYPES = {"COPY_TRANSFORMS", "COPY_LOCATION", "COPY_ROTATION", "COPY_SCALE", "STRETCH_TO", "DAMPED_TRACK",
                 "TRACK_TO", "LOCKED_TRACK", "CHILD_OF", "IK", "ARMATURE", "SPLINE_IK", "TRANSFORM"}


def _follows_bones(pb: bpy.types.PoseBone, arm: bpy.types.Object) -> bool:
    """True when an active constraint makes the bone follow another bone of the same rig."""
    for c in pb.constraints:
        if c.mute or c.influence == 0 or c.type not in _FOLLOW_TYPES:
            continue
        targets = [t.target for t in c.targets] if c.type == "ARMATURE" else [getattr(c, "target", None)]
        if any(t == arm for t in targets):
            return True
    return False


def _location_scale(arm: bpy.types.Object, pb: bpy.types.PoseBone) -> float:
    """World metres per unit of the bone's own location channel at the current pose: the armature object's
    scale, its parents' (an empty above it) and the bone chain's scales, as Blender applies them."""
    m = (arm.matrix_world @ pb.matrix @ pb.matrix_basis.inverted()).to_3x3()
    s = float(np.cbrt(abs(m.determinant())))
    return s if s > 1e-12 else 1.0


def _hide_helpers(arm: bpy.types.Object, meshes: list[str]) -> None:
    """Unskinned meshes not attached to the armature (the glTF importer's Icosphere) stay out of renders."""
    for o in bpy.data.objects:
        if o.type == "MESH" and o.name not in meshes and o.parent != arm:
            o.hide_render = True


def _find_head(tree: naming.BoneTree, weighted: set[str], weights: list, base: np.ndarray, warnings: list[str]) -> str:
    """The head bone: by name across naming schemes; when no name qualifies (or the named one deforms nothing
    below it), by structure (structure.py), with a warning naming the bone chosen."""
    try:
        head = naming.detect_head_bone(tree, weighted)
        if any(d in weighted for d in tree.descendants(head)) or head in weighted:
            return head
    except naming.HeadBoneNotFound:
        pass

    def extent(bone: str) -> float:
        w = subtree_weight(weights, {bone, *tree.descendants(bone)})
        return float(np.ptp(base[w > 0], axis=0).max()) if (w > 0).any() else 0.0

    try:
        head = structure.head_by_structure(tree, weighted, extent, float(np.ptp(base, axis=0).max()) if len(base) else 0.0)
    except structure.NoHeadStructure:
        raise RegistrationError(
            "no head bone found by name (tried head, Head, mHead, DEF-head, DEF-spine.006, mixamorig:Head, "
            "J_Bip_C_Head, ...) nor by structure (no bone carries a group of weighted bones): "
            "pass --head-bone NAME") from None
    warnings.append(f"no bone is named like a head: took {head!r}, the bone that carries the face's bones "
                    "(pass --head-bone NAME if wrong)")
    return head


def _impact_tree(head: str, controls: list[str], tree: naming.BoneTree) -> ImpactNode:
    nodes = {c: ImpactNode(name=c) for c in controls}
    root = ImpactNode(name=head)
    for c in controls:  # parents before children: descendants() order
        parent = next((a for a in tree.ancestors(c) if a in nodes), None)
        (nodes[parent] if parent else root).children.append(nodes[c])
    return root


def _pack_warning(error: str) -> str:
    """The warning for textures that `file.pack_all` could not find: their file names, never their paths."""
    missing = re.findall(r"source path '([^']*)' not found", error)
    names = sorted({re.split(r"[\\/]", m)[-1] for m in missing if m})
    if names:
        more = f" and {len(names) - 10} more" if len(names) > 10 else ""
        return f"textures not found, rendered without them: {', '.join(names[:10])}{more}"
    return f"some textures could not be packed: {untraced(error)[:200]}"


def _rig_model(out: Path, reg: Registration) -> None:
    """Export rig_model.npz from the loaded scene, check it against Blender, record it in registration.json."""
    from .rig_model_export import export_and_check

    t0 = time.perf_counter()
    try:
        reg.rig_model = export_and_check(out, reg)
    except Exception as e:  # noqa: BLE001 - the model is an optional accelerator: never fail a registration
        log.exception("rig model export failed")
        reg.rig_model = RigModelCheck(exact=False, max_error=1e9, reason=scrub_paths(f"export failed: {e}")[:300])
    if not reg.rig_model.exact:
        reg.warnings.append(f"rig model not exact (render-only fitting methods): {reg.rig_model.reason}")
    reg.warnings = [scrub_paths(w) for w in reg.warnings]  # file names only: never where they lie here
    log.info("rig model: exact=%s max_error=%.3g m (%.2f s)", reg.rig_model.exact, reg.rig_model.max_error,
             time.perf_counter() - t0)
    reg.save(out)


def register_rig(rig_path: str | Path, out_dir: str | Path, *, armature: str | None = None,
                 head_bone: str | None = None, include: str | None = None, exclude: str | None = None,
                 resolution: int = 256) -> Registration:
    """Register a rig into `out_dir` (created). Raises RigImportError / RegistrationError on bad input."""
    out = Path(out_dir)
    inc, exc = _compile(include, "--include"), _compile(exclude, "--exclude")
    with tempfile.TemporaryDirectory(prefix="rigfit-import-") as tmp:
        rig = import_rig(rig_path, tmp, armature)
        arm = rig.armature_object
        warnings = list(rig.warnings)
        _to_quaternion(arm)
        tree = bone_tree(arm)
        meshes = rig.skinned_meshes
        weights = mesh_weights(arm, meshes)
        weighted = {b for mw in weights for i, b in enumerate(mw.bones) if mw.weights[:, i].max() > 0}

        if head_bone is not None and head_bone not in tree.parent:
            close = get_close_matches(head_bone, list(tree.parent), n=3)
            raise RegistrationError(f"no bone named {head_bone!r} in armature {arm.name!r}"
                                    + (f"; did you mean {', '.join(close)}?" if close else ""))
        base = evaluated_positions(meshes)
        head = head_bone or _find_head(tree, weighted, weights, base, warnings)
        below = tree.descendants(head)
        # the face region: the head and what hangs below it, hair and other spring bones left out
        region_w = subtree_weight(weights, {head, *(b for b in below if naming.name_exclusion(b) != "hair/spring bone")})
        region = region_w >= 0.5 if (region_w >= 0.5).any() else region_w > 0
        if not region.any():
            raise RegistrationError(f"head bone {head!r} and the bones below it deform no vertices: "
                                    "pass the right --head-bone")
        head_pts = base[region]
        face_height = float(np.ptp(head_pts, axis=0).max())

        # -- candidates and default exclusions (names), then probing -------------------------
        excluded: list[ExcludedBone] = []
        rigify_like = any(b.startswith("DEF-") for b in tree.parent) and any(not naming.is_mechanism(b) and
                                                                             not b.startswith("DEF-") for b in below)
        candidates = []
        for b in below:
            if exc and exc.search(b):
                excluded.append(ExcludedBone(name=b, reason="excluded by --exclude"))
                continue
            forced = bool(inc and inc.search(b))
            reason = naming.name_exclusion(b)
            if reason is None and rigify_like and naming.is_mechanism(b):
                reason = "control-rig mechanism bone (MCH-/ORG-)"
            if reason is None and rigify_like and b.startswith("DEF-"):
                reason = "deform bone of a control rig (DEF-): its controls move it"
            if reason and not forced:
                excluded.append(ExcludedBone(name=b, reason=reason))
            else:
                candidates.append(b)
        units = {b: _location_scale(arm, arm.pose.bones[b]) for b in candidates}
        probes = probe_bones(arm, meshes, candidates, base, steps={b: 0.05 * face_height / units[b] for b in candidates})
        tol = MOVE_TOL * face_height
        controls, face_mask, face_move = [], np.zeros(len(base), bool), np.zeros(len(base))
        for b in candidates:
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

        # -- facing and camera ---------------------------------------------------------------
        origin = np.array(arm.matrix_world @ arm.pose.bones[head].head)
        forward, conf = geometry.facing_axis(head_pts, base[face_mask], face_move[face_mask], origin)
        if conf < 0.05:
            warnings.append("could not tell which way the face points; assumed -Y (edit forward_axis and camera "
                            "in registration.json if wrong)")
        matrix, ortho, clip = geometry.frame_ortho(head_pts, forward)
        camera = Camera(type="ORTHO", matrix_world=matrix, ortho_scale=ortho, clip=clip,
                        resolution=(resolution, resolution))

        # -- controls ------------------------------------------------------------------------
        taken: set[str] = set()
        facial = []
        for b in controls:
            pb, p = arm.pose.bones[b], probes[b]
            loc_lim, rot_lim = _limits(pb)
            info = search_space.ChannelInfo(
                lock_location=tuple(pb.lock_location), lock_rotation=tuple(pb.lock_rotation),
                location_effective=bool((p.location > tol).any()), rotation_effective=bool((p.rotation > tol).any()),
                is_eye=naming.is_eye(b), location_limits=tuple(loc_lim), rotation_limits_deg=tuple(rot_lim),
                location_scale=units[b])
            own = own_weight(weights, b)
            facial.append(FacialControl(
                name=b, parent=tree.parent[b], weighted=bool(own.max(initial=0) > 0), vertices=int((own > 0).sum()),
                impact_map=(imp := impact_filename(b, taken)), influence_map="influence/" + imp[len("impact/"):],
                search_space=SearchSpace(**search_space.search_space(face_height, info)),
                kind="eye" if info.is_eye else "bone",
                neutral=Channels(location=tuple(pb.location), rotation_quaternion=tuple(pb.rotation_quaternion),
                                 scale=tuple(pb.scale)),
                moves_vertices=int(((p.location > tol) | (p.rotation > tol)).sum())))
        if not facial:
            warnings.append(f"no facial controls found below {head!r}: only head motion can be fitted "
                            "(pass --include REGEX or --head-bone NAME if the face has bones elsewhere)")
        shape_keys = [ShapeKey(mesh=m, name=kb.name, range=(kb.slider_min, kb.slider_max))
                      for m in meshes if bpy.data.objects[m].data.shape_keys
                      for kb in bpy.data.objects[m].data.shape_keys.key_blocks[1:]]

        if missing := textures.drop_missing_images(meshes):
            warnings.append(textures.missing_warning(missing))
        settings = textures.render_settings(meshes)
        _hide_helpers(arm, meshes)
        if settings.color_type == "MATERIAL":  # no image texture: a baked skin pattern flow can follow
            shown = [o.name for o in bpy.data.objects if o.type == "MESH" and not o.hide_render]
            settings.skin_pattern = SkinPattern(**skin_pattern.apply(shown, face_height))
            settings.color_type = "VERTEX"
        reg = Registration(
            rig=RigInfo(file=Path(rig_path).name, sha256=rig.sha256, armature=arm.name),
            head_bone=head, forward_axis=forward, facial_controls=facial, excluded_bones=excluded,
            shape_keys=shape_keys, camera=camera, render=settings, rig_model=None, warnings=warnings,
            impact_tree=_impact_tree(head, controls, tree),
            skinned_meshes=meshes, face_height=face_height, scene_file=SCENE_FILE, neutral_image="neutral.png",
            # what the trainer's head row (job option head_motion) needs to know of the head's location channel
            head_channels={"use_connect": bool(arm.data.bones[head].use_connect),
                           "use_local_location": bool(arm.data.bones[head].use_local_location)})
        out.mkdir(parents=True, exist_ok=True)
        try:
            bpy.ops.file.pack_all()
        except RuntimeError as e:  # a missing texture: render without it rather than fail
            reg.warnings.append(_pack_warning(str(e)))
        bpy.ops.wm.save_as_mainfile(filepath=str(out / SCENE_FILE), check_existing=False, compress=False)
        reg.save(out)

    engine = BlenderEngine()
    engine.load(out)
    _rig_model(out, reg)
    write_png(out / "neutral.png", engine.render_pose(Pose()))
    layers = []
    for c in facial:
        layers.append((c.impact_map, own_weight(weights, c.name)))
        move = np.maximum(probes[c.name].location, probes[c.name].rotation)
        layers.append((c.influence_map, move / max(float(move.max()), 1e-12)))
    render_vertex_maps(bpy.context.scene, [(mw.mesh, mw.weights.shape[0]) for mw in weights], layers, out)
    for w in reg.warnings:
        log.warning("%s", w)
    return reg
