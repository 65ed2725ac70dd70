"""Rig registration: rig file -> registration folder (registration.json, neutral.png, impact maps, scene.blend).

`register_rig` reads as its steps, each a function below with its contract, passing small dataclasses:
import -> armature & meshes (`Loaded`) -> head (`Head`) -> controls (`controls.Probed`, candidates by name,
then probing) -> camera/framing (`Framing`) -> textures/skin pattern (`RenderSettings`) -> the document
(`Registration`) -> `scene.blend` -> reopen it through the render engine (the one image path) -> rig model
export -> neutral.png, impact and influence maps -> registration.json.
Contract: the folder is self-contained: a render worker needs nothing else.
"""

from __future__ import annotations

import logging
import re
import tempfile
import time
from dataclasses import dataclass
from difflib import get_close_matches
from pathlib import Path

import bpy
import numpy as np

from rigfit_proto.errors import scrub_paths, untraced
from rigfit_proto.pose import Pose
from rigfit_proto.registration import (
    Camera, FacialControl, ImpactNode, Registration, RenderSettings, RigInfo, RigModelCheck, ShapeKey, SkinPattern,
)

from . import controls as ctl
from . import control_rig, geometry, image_path, naming, skin_pattern, structure, textures
from .engine import SCENE_FILE, BlenderEngine
from .errors import RegistrationError
from .images import write_png
from .impact import render_vertex_maps
from .importer import ImportedRig, import_rig
from .rig_facts import bone_facts
from .rigdata import bone_tree, evaluated_positions, mesh_weights, own_weight, subtree_weight

log = logging.getLogger("rigfit.renderer.registration")
LBS_ENOUGH = 0.01  # face heights of mean held-out error within which a plain rig's inexact LBS model is kept
SUPPORT_TOL = 0.01  # of the probe tolerance: a vertex a control's probe moves more is in its support


@dataclass
class Loaded:
    """The imported rig in the scene: armature object, skinned meshes, bone tree, weights (and the bones that
    carry any), the evaluated vertex positions at the neutral pose, and the warnings so far (in order)."""
    rig: ImportedRig
    arm: bpy.types.Object
    meshes: list[str]
    tree: naming.BoneTree
    weights: list
    weighted: set[str]
    base: np.ndarray
    warnings: list[str]


@dataclass
class Head:
    """The head bone and the face region: the vertices it and the bones below it move (hair left out)."""
    bone: str
    points: np.ndarray
    height: float


@dataclass
class Framing:
    """Which world axis the face points to and the orthographic camera framed on the head region."""
    forward: str
    camera: Camera


def register_rig(rig_path: str | Path, out_dir: str | Path, *, armature: str | None = None,
                 head_bone: str | None = None, include: str | None = None, exclude: str | None = None,
                 resolution: int = 256, tweakers: bool = False, renderer: str = "auto") -> Registration:
    """Register a rig into `out_dir` (created). `tweakers`: a control rig's tweakers are controls too
    (control_rig.py); `renderer`: image_path.RENDERERS. Raises RigImportError / RegistrationError on bad
    input."""
    out = Path(out_dir)
    inc, exc = _compile(include, "--include"), _compile(exclude, "--exclude")
    with tempfile.TemporaryDirectory(prefix="rigfit-import-") as tmp:
        rig = load(rig_path, tmp, armature, head_bone)
        head = find_head(rig, head_bone)
        facts = bone_facts(rig.arm)
        probed = ctl.probe_controls(rig.arm, rig.meshes, rig.tree, rig.weighted, rig.base, head.height,
                                    *ctl.candidates(rig.tree, head.bone, inc, exc, facts, tweakers))
        framing = frame(rig, head, probed, resolution)
        facial = ctl.facial_controls(rig.arm, rig.tree, rig.weights, head.height, probed)
        if not facial:
            rig.warnings.append(f"no facial controls found below {head.bone!r}: only head motion can be fitted "
                                "(pass --include REGEX or --head-bone NAME if the face has bones elsewhere)")
        shape_keys = find_shape_keys(rig.meshes, rig.warnings)
        settings = prepare_surfaces(rig, head)
        reg = document(rig_path, rig, head, probed, framing, facial, shape_keys, settings)
        is_control_rig = control_rig.looks_like_control_rig(facts)
        if is_control_rig:  # plain rigs: the document exactly as before
            reg.control_rig = {"tweakers": tweakers}
            turn = control_rig.head_control(head.bone, facts)  # the channel model's head row (head_follow.py)
            if turn is not None and turn not in {c.name for c in facial}:
                reg.control_rig["head_control"] = {"name": turn}
        save_scene(out, reg)
    engine = BlenderEngine()
    engine.load(out)
    support = {c: np.maximum(p.location, p.rotation) > SUPPORT_TOL * probed.tol for c, p in probed.probes.items()}
    export_rig_model(out, reg, support)
    image_path.choose(engine, reg, renderer)
    reg.save(out)
    render_maps(out, engine, rig, probed, facial, bake=is_control_rig)
    for w in reg.warnings:
        log.warning("%s", w)
    return reg


def _compile(pattern: str | None, flag: str) -> re.Pattern[str] | None:
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as e:
        raise RegistrationError(f"{flag} {pattern!r} is not a valid regular expression: {e}") from None


def load(rig_path: str | Path, tmp: str, armature: str | None, head_bone: str | None) -> Loaded:
    """Import the rig into an empty scene (importer.py: scripts off, animation detached), pose bones to
    QUATERNION keeping their orientation, read the tree and weights. A --head-bone that names no bone is a
    RegistrationError with the closest names."""
    rig = import_rig(rig_path, tmp, armature)
    arm = rig.armature_object
    for pb in arm.pose.bones:
        if pb.rotation_mode != "QUATERNION":
            pb.rotation_mode = "QUATERNION"  # Blender converts the stored rotation
    tree = bone_tree(arm)
    meshes = rig.skinned_meshes
    weights = mesh_weights(arm, meshes)
    weighted = {b for mw in weights for i, b in enumerate(mw.bones) if mw.weights[:, i].max() > 0}
    if head_bone is not None and head_bone not in tree.parent:
        close = get_close_matches(head_bone, list(tree.parent), n=3)
        raise RegistrationError(f"no bone named {head_bone!r} in armature {arm.name!r}"
                                + (f"; did you mean {', '.join(close)}?" if close else ""))
    return Loaded(rig, arm, meshes, tree, weights, weighted, evaluated_positions(meshes), list(rig.warnings))


def find_head(rig: Loaded, head_bone: str | None) -> Head:
    """The head bone (`head_bone`, else by name, else by structure with a warning) and the face region: the
    vertices at least half weighted to it and the non-hair bones below it (any weight when none is)."""
    head = head_bone or _head_by_name_or_structure(rig)
    below = rig.tree.descendants(head)
    face_bones = {head, *(b for b in below if naming.name_exclusion(b) != "hair/spring bone")}
    region_w = subtree_weight(rig.weights, face_bones)
    region = region_w >= 0.5 if (region_w >= 0.5).any() else region_w > 0
    if not region.any():
        raise RegistrationError(f"head bone {head!r} and the bones below it deform no vertices: "
                                "pass the right --head-bone")
    points = rig.base[region]
    return Head(head, points, float(np.ptp(points, axis=0).max()))


def _head_by_name_or_structure(rig: Loaded) -> str:
    """By name across naming schemes; when no name qualifies (or the named one deforms nothing below it), by
    structure (structure.py), with a warning naming the bone chosen."""
    tree, weighted, weights, base = rig.tree, rig.weighted, rig.weights, rig.base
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
        size = float(np.ptp(base, axis=0).max()) if len(base) else 0.0
        head = (structure.head_by_face_parts(tree, weighted)
                or structure.head_by_structure(tree, weighted, extent, size))
    except structure.NoHeadStructure:
        raise RegistrationError(
            "no head bone found by name (tried head, Head, mHead, DEF-head, DEF-spine.006, mixamorig:Head, "
            "J_Bip_C_Head, ...) nor by structure (no bone carries a group of weighted bones): "
            "pass --head-bone NAME") from None
    rig.warnings.append(f"no bone is named like a head: took {head!r}, the bone that carries the face's bones "
                        "(pass --head-bone NAME if wrong)")
    return head


def frame(rig: Loaded, head: Head, probed: ctl.Probed, resolution: int) -> Framing:
    """Facing from the head joint toward what the controls move (-Y with a warning when unclear) and an
    orthographic square camera of `resolution` pixels framed on the head region."""
    origin = np.array(rig.arm.matrix_world @ rig.arm.pose.bones[head.bone].head)
    mask = probed.face_mask
    forward, conf = geometry.facing_axis(head.points, rig.base[mask], probed.face_move[mask], origin)
    if conf < 0.05:
        rig.warnings.append("could not tell which way the face points; assumed -Y (edit forward_axis and camera "
                            "in registration.json if wrong)")
    matrix, ortho, clip = geometry.frame_ortho(head.points, forward)
    return Framing(forward, Camera(type="ORTHO", matrix_world=matrix, ortho_scale=ortho, clip=clip,
                                   resolution=(resolution, resolution)))


def find_shape_keys(meshes: list[str], warnings: list[str] | None = None) -> list[ShapeKey]:
    """Every shape key of the skinned meshes with its slider range, but each mesh's basis, muted keys and keys
    whose value a driver sets (a corrective the bones drive: setting it does nothing; the rig model check sees
    it instead). Driven keys are named in `warnings`."""
    out, driven = [], []
    for m in meshes:
        key = bpy.data.objects[m].data.shape_keys
        if key is None:
            continue
        ad = key.animation_data
        paths = {fc.data_path for fc in ad.drivers} if ad else set()
        for kb in key.key_blocks[1:]:
            if f'key_blocks["{kb.name}"].value' in paths:
                driven.append(f"{m}/{kb.name}")
            elif not kb.mute:
                out.append(ShapeKey(mesh=m, name=kb.name, range=(kb.slider_min, kb.slider_max)))
    if driven and warnings is not None:
        warnings.append(f"shape keys driven by the rig are not fitted (its bones set them): {', '.join(driven[:6])}"
                        f"{f' and {len(driven) - 6} more' if len(driven) > 6 else ''}")
    return out


def prepare_surfaces(rig: Loaded, head: Head) -> RenderSettings:
    """Textures and skin: missing images leave their materials (one warning naming them), Workbench settings
    from the materials, helper meshes hidden; a rig without image textures gets the baked skin pattern (its
    mostly transparent meshes hidden: textures.transparent_meshes)."""
    if missing := textures.drop_missing_images(rig.meshes):
        rig.warnings.append(textures.missing_warning(missing))
    settings = textures.render_settings(rig.meshes)
    for o in bpy.data.objects:  # unskinned meshes not attached to the armature (the glTF importer's Icosphere)
        if o.type == "MESH" and o.name not in rig.meshes and o.parent != rig.arm:
            o.hide_render = True
    if settings.color_type == "MATERIAL":  # no image texture: a baked skin pattern flow can follow
        shown = [o.name for o in bpy.data.objects if o.type == "MESH" and not o.hide_render]
        for name in textures.transparent_meshes(shown):  # drawn opaque under vertex colours: not drawn
            bpy.data.objects[name].hide_render = True
            shown.remove(name)
        settings.skin_pattern = SkinPattern(**skin_pattern.apply(shown, head.height))
        settings.color_type = "VERTEX"
    return settings


def document(rig_path: str | Path, rig: Loaded, head: Head, probed: ctl.Probed, framing: Framing,
             facial: list[FacialControl], shape_keys: list[ShapeKey], settings: RenderSettings) -> Registration:
    """The registration document (rig_model still None): everything the steps found, the warnings so far."""
    arm = rig.arm
    return Registration(
        rig=RigInfo(file=Path(rig_path).name, sha256=rig.rig.sha256, armature=arm.name),
        head_bone=head.bone, forward_axis=framing.forward, facial_controls=facial, excluded_bones=probed.excluded,
        shape_keys=shape_keys, camera=framing.camera, render=settings, rig_model=None, warnings=rig.warnings,
        impact_tree=_impact_tree(head.bone, probed.controls, rig.tree),
        skinned_meshes=rig.meshes, face_height=head.height, scene_file=SCENE_FILE, neutral_image="neutral.png",
        # what the trainer's head row (job option head_motion) needs to know of the head's location channel
        head_channels={"use_connect": bool(arm.data.bones[head.bone].use_connect),
                       "use_local_location": bool(arm.data.bones[head.bone].use_local_location)})


def _impact_tree(head: str, controls: list[str], tree: naming.BoneTree) -> ImpactNode:
    nodes = {c: ImpactNode(name=c) for c in controls}
    root = ImpactNode(name=head)
    for c in controls:  # parents before children: descendants() order
        parent = next((a for a in tree.ancestors(c) if a in nodes), None)
        (nodes[parent] if parent else root).children.append(nodes[c])
    return root


def save_scene(out: Path, reg: Registration) -> None:
    """Pack the textures (missing ones: a warning by file name) and save `out/scene.blend` uncompressed; a
    first registration.json beside it."""
    out.mkdir(parents=True, exist_ok=True)
    try:
        bpy.ops.file.pack_all()
    except RuntimeError as e:  # a missing texture: render without it rather than fail
        reg.warnings.append(_pack_warning(str(e)))
    bpy.ops.wm.save_as_mainfile(filepath=str(out / SCENE_FILE), check_existing=False, compress=False)
    reg.save(out)


def _pack_warning(error: str) -> str:
    """The warning for textures that `file.pack_all` could not find: their file names, never their paths."""
    missing = re.findall(r"source path '([^']*)' not found", error)
    names = sorted({re.split(r"[\\/]", m)[-1] for m in missing if m})
    if names:
        more = f" and {len(names) - 10} more" if len(names) > 10 else ""
        return f"textures not found, rendered without them: {', '.join(names[:10])}{more}"
    return f"some textures could not be packed: {untraced(error)[:200]}"


def export_rig_model(out: Path, reg: Registration, support: dict | None = None) -> None:
    """Export rig_model.npz from the loaded scene, check it against Blender, record it (never fails the
    registration: a failed export is `exact: false` with the reason); scrub paths from every warning; save
    registration.json."""
    from .rig_model_export import export_and_check

    t0 = time.perf_counter()
    try:
        reg.rig_model = export_and_check(out, reg)
    except Exception as e:  # noqa: BLE001 - the model is an optional accelerator: never fail a registration
        log.exception("rig model export failed")
        reg.rig_model = RigModelCheck(exact=False, max_error=1e9, reason=scrub_paths(f"export failed: {e}")[:300])
    if not reg.rig_model.exact:
        fit_approximate_model(out, reg, support)
    if not reg.rig_model.exact and reg.rig_model.kind is None:
        reg.warnings.append(f"rig model not exact (render-only fitting methods): {reg.rig_model.reason}")
    reg.warnings = [scrub_paths(w) for w in reg.warnings]  # file names only: never where they lie here
    log.info("rig model: exact=%s max_error=%.3g m (%.2f s)", reg.rig_model.exact, reg.rig_model.max_error,
             time.perf_counter() - t0)
    reg.save(out)


def fit_approximate_model(out: Path, reg: Registration, support: dict | None) -> None:
    """A rig whose LBS model is not exact: choose the model fitting uses instead (channel_model_fit.py: the LBS
    model itself where it is close enough on a plain rig, else the channel model fitted from Blender's mesh)
    and record its kind and held-out error in reg.rig_model; a failure leaves the rig render-only. `support`:
    per control the vertices its probe moved (controls with disjoint ones are sampled together)."""
    from rigfit_proto.rig_model import RigModel

    from .channel_model_fit import fit_and_check

    control_rig = (reg.model_extra or {}).get("control_rig") is not None
    try:
        lbs = RigModel.load(out) if reg.rig_model.max_error < 1e9 else None
        kind, err, seconds = fit_and_check(out, reg, support, lbs, None if control_rig else LBS_ENOUGH)
    except Exception as e:  # noqa: BLE001 - an optional accelerator: never fail a registration
        log.exception("approximate rig model failed: %s", e)  # the rig stays render-only (its warning follows)
        return
    reg.rig_model.kind, reg.rig_model.heldout_error = kind, err
    log.info("rig model: %s, held-out max %.3g m mean %.3g m (%.2f s)", kind, err.max_m, err.mean_m, seconds)
    what = "its linear blend skinning model as an approximation" if kind == "lbs" else f"a {kind} channel model"
    reg.warnings.append(f"rig model not exact ({reg.rig_model.reason}): fitting uses {what} (held-out error: "
                        f"mean {err.mean_face:.2%}, max {err.max_face:.2%} of the face height)")


def render_maps(out: Path, engine: BlenderEngine, rig: Loaded, probed: ctl.Probed,
                facial: list[FacialControl], bake: bool = False) -> None:
    """neutral.png through the engine, then per control its impact map (own normalised weights) and its
    influence map (what probing it moved, scaled to 1); `bake`: from the meshes baked at neutral
    (impact.freeze, for control rigs: the rig is not evaluated per render)."""
    write_png(out / "neutral.png", engine.render_pose(Pose()))
    layers = []
    for c in facial:
        layers.append((c.impact_map, own_weight(rig.weights, c.name)))
        move = np.maximum(probed.probes[c.name].location, probed.probes[c.name].rotation)
        layers.append((c.influence_map, move / max(float(move.max()), 1e-12)))
    render_vertex_maps(bpy.context.scene, [(mw.mesh, mw.weights.shape[0]) for mw in rig.weights], layers, out,
                       bake=bake)
