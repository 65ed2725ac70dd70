"""The rig model of a rig whose LBS model is not exact: that model as an approximation, or the channel model
(rigfit_proto.channel_model) fitted from Blender's evaluated mesh.

`fit_and_check(folder, reg, support, lbs)` runs at registration on the loaded scene, after the LBS rig model
was found not exact. Every candidate is checked on HELDOUT_POSES seeded random poses of all channels at once
(rig_model_export.random_poses, another seed) against Blender, on the face vertices. A plain rig (`lbs_enough`
given: dual quaternions, B-bones, correctives) keeps its LBS model (kind "lbs") when that is within
`lbs_enough` face heights on average: it models the head row too, and renders correct the rest. Otherwise, per
free channel of each facial control (its search space) and per registered shape key, the mesh
is evaluated at the channel's two sample deltas (channel_model.sample_points: the ends of its range), the
others neutral. Per vertex that gives a quadratic along the channel (kind "quadratic") and its least-squares
line through neutral and the samples (kind "linear"). Both are checked on HELDOUT_POSES seeded random poses
of all channels at once (rig_model_export.random_poses, another seed); the kind with the lower mean error
on the face vertices is kept, written to `folder/channel_model.npz`, and its error returned
(registration.json rig_model.kind and heldout_error). Cost: two mesh evaluations per batch of channels
(`batches`: controls that move disjoint vertices are sampled together) plus the held-out poses. Restores
the neutral pose. The LBS model, when given, competes with both kinds on the same vertices.
"""

from __future__ import annotations

import logging

import bpy
import mathutils
import numpy as np

from rigfit_proto.channel_model import ChannelModel, fit_axis, sample_points
from rigfit_proto.registration import HeldOutError, Registration
from rigfit_proto.rig_model import RigModel

from .rig_model_export import model_at, random_poses
from .rigdata import evaluated_positions

log = logging.getLogger("rigfit.renderer.channel_model")
HELDOUT_POSES = 8
HELDOUT_SEED = 20251221
MOVE_TOL = 1e-6  # face heights: a vertex some channel moves by less than this is not a row of the model


class _Poser:
    """Sets the facial controls and registered shape keys to neutral + deltas; restores the neutral."""

    def __init__(self, reg: Registration):
        self.arm = bpy.data.objects[reg.rig.armature]
        self.pb = self.arm.pose.bones
        self.controls = {c.name: c for c in reg.facial_controls}
        self.keys = {}
        for sk in reg.shape_keys:
            obj = bpy.data.objects.get(sk.mesh)
            kb = obj.data.shape_keys.key_blocks.get(sk.name) if obj and obj.data.shape_keys else None
            if kb is not None:
                self.keys[f"{sk.mesh}/{sk.name}"] = (kb, float(kb.value), tuple(sk.range))
        self.saved = {n: (self.pb[n].location.copy(), self.pb[n].rotation_quaternion.copy()) for n in self.controls}

    def set(self, deltas: dict[tuple[str, int], float]) -> None:
        per: dict[str, np.ndarray] = {}
        for (row, axis), d in deltas.items():
            per.setdefault(row, np.zeros(6))[axis] = d
        for name, c in self.controls.items():
            d = per.get(name, np.zeros(6))
            self.pb[name].location = mathutils.Vector(c.neutral.location) + mathutils.Vector(d[:3])
            q = mathutils.Quaternion(c.neutral.rotation_quaternion) @ \
                mathutils.Euler(np.radians(d[3:]), "XYZ").to_quaternion()
            q.normalize()
            self.pb[name].rotation_quaternion = q
        for key, (kb, value, _) in self.keys.items():
            kb.value = value + float(per.get(key, np.zeros(6))[0])

    def restore(self) -> None:
        for name, (loc, q) in self.saved.items():
            self.pb[name].location, self.pb[name].rotation_quaternion = loc, q
        for kb, value, _ in self.keys.values():
            kb.value = value


def channels(reg: Registration, poser: _Poser) -> list[tuple[str, int, float, float]]:
    """(row, axis, lo, hi) of every free channel: the controls' search spaces, the shape keys' ranges."""
    out = []
    for c in reg.facial_controls:
        ss = c.search_space
        for axis, (lo, hi) in enumerate(list(ss.location) + list(ss.rotation_euler_deg)):
            if hi > lo:
                out.append((c.name, axis, float(lo), float(hi)))
    for key, (_, value, (lo, hi)) in poser.keys.items():
        if hi - value > lo - value:
            out.append((key, 0, float(lo - value), float(hi - value)))
    return out


def _heldout_deltas(reg: Registration, poser: _Poser) -> list[dict[tuple[str, int], float]]:
    """The held-out random poses as channel deltas (rig_model_export.random_poses, neutral pose left out)."""
    out = []
    for bones, keys in random_poses(reg, HELDOUT_POSES, HELDOUT_SEED)[1:]:
        d: dict[tuple[str, int], float] = {}
        for name, (loc, q) in bones.items():
            c = reg.control(name)
            dl = np.asarray(loc) - np.asarray(c.neutral.location)
            rel = mathutils.Quaternion(c.neutral.rotation_quaternion).inverted() @ q
            de = np.degrees(np.asarray(rel.to_euler("XYZ")))
            for axis, v in enumerate([*dl, *de]):
                d[(name, axis)] = float(v)
        for key, value in keys.items():
            if key in poser.keys:
                d[(key, 0)] = float(value) - poser.keys[key][1]
        out.append(d)
    return out


def batches(chans: list[tuple[str, int, float, float]], support: dict[str, np.ndarray] | None) -> list[list[int]]:
    """Channels sampled together: greedily, a channel joins the first batch holding no channel of its row and
    no row whose support (the vertices it moves) meets its own; rows without a support are sampled alone."""
    out: list[list[int]] = []
    used: list[np.ndarray | None] = []
    rows_of: list[set[str]] = []
    for i, (row, _, _, _) in enumerate(chans):
        sup = None if support is None else support.get(row)
        for b, members in enumerate(out):
            if sup is not None and used[b] is not None and row not in rows_of[b] and not (used[b] & sup).any():
                members.append(i)
                used[b] = used[b] | sup
                rows_of[b].add(row)
                break
        else:
            out.append([i])
            used.append(None if sup is None else sup.copy())
            rows_of.append({row})
    return out


def _held_out(errs: np.ndarray, face: float) -> HeldOutError:
    mx, mean = float(errs.max(initial=0.0)), float(errs.mean()) if errs.size else 0.0
    return HeldOutError(poses=len(errs), max_m=mx, mean_m=mean, max_face=mx / face, mean_face=mean / face)


def fit_and_check(folder, reg: Registration, support: dict[str, np.ndarray] | None = None,
                  lbs: RigModel | None = None, lbs_enough: float | None = None) -> tuple[str, HeldOutError, float]:
    """Choose the rig model (module docstring): (kind, its held-out error, seconds); a channel model chosen is
    saved to folder. `support`: {control: (V,) bool, the vertices it moves (registration's probes)}: channels of
    controls with disjoint supports are sampled in one evaluation, each read on its own support (batches).
    `lbs`: the exported LBS model (None: it failed); `lbs_enough`: face heights of mean error that keep it
    without sampling the channels (None: always sample, as for a control rig)."""
    import time

    t0 = time.perf_counter()
    meshes = list(getattr(reg, "skinned_meshes", None) or [])
    face = float(getattr(reg, "face_height", 0.0) or 0.0) or 1.0
    poser = _Poser(reg)
    chans = channels(reg, poser)
    try:
        poser.set({})
        v0 = evaluated_positions(meshes)
        held = _heldout_deltas(reg, poser)
        truth, lbs_pred = [], []
        for d in held:
            poser.set(d)
            truth.append(evaluated_positions(meshes))
            if lbs is not None:
                lbs_pred.append(model_at(lbs, poser.pb, {k: kb.value for k, (kb, _, _) in poser.keys.items()}))
        if lbs is not None and lbs_enough is not None:
            face_rows = np.flatnonzero(np.stack([np.linalg.norm(t - v0, axis=1) for t in truth]).max(0)
                                       > MOVE_TOL * face)
            errs = np.stack([np.linalg.norm(p - t, axis=1)[face_rows] for p, t in zip(lbs_pred, truth)])
            log.info("LBS model: held-out max %.4g m, mean %.4g m", errs.max(initial=0.0),
                     errs.mean() if errs.size else 0.0)
            if face_rows.size and errs.mean() <= lbs_enough * face:  # no face vertex moved: nothing measured
                return "lbs", _held_out(errs, face), time.perf_counter() - t0
        sampled: dict[int, list[tuple[float, np.ndarray]]] = {i: [] for i in range(len(chans))}
        for members in batches(chans, support):
            for k in range(2):
                pts = {i: sample_points(chans[i][2], chans[i][3])[k] for i in members}
                poser.set({(chans[i][0], chans[i][1]): d for i, d in pts.items()})
                got = evaluated_positions(meshes)
                for i, d in pts.items():
                    sup = support.get(chans[i][0]) if support is not None and len(members) > 1 else None
                    sampled[i].append((d, got if sup is None else np.where(sup[:, None], got, v0)))
        lin, quad = [], []
        for i in range(len(chans)):
            samples = sampled[i]
            a, b = fit_axis(v0, samples)
            quad.append((a, b))
            ds = np.array([d for d, _ in samples])
            moved = np.stack([v - v0 for _, v in samples])  # (S, V, 3)
            lin.append(np.tensordot(ds, moved, axes=1) / float(ds @ ds))  # least-squares slope through 0
        log.info("channel model: %d channels sampled in %d evaluations", len(chans), 2 * len(batches(chans, support)))
    finally:
        poser.restore()
        evaluated_positions(meshes)
    n_v = len(v0)
    a_q = np.stack([a for a, _ in quad], -1) if chans else np.zeros((n_v, 3, 0))
    b_q = np.stack([b for _, b in quad], -1) if chans else np.zeros((n_v, 3, 0))
    a_l = np.stack(lin, -1) if chans else np.zeros((n_v, 3, 0))
    span = np.array([max(abs(lo), abs(hi)) for _, _, lo, hi in chans])
    reach = (np.abs(a_q) * span + np.abs(b_q) * span ** 2).max(axis=(1, 2), initial=0.0)
    rows = np.flatnonzero(reach > MOVE_TOL * face)
    offsets = np.cumsum([0] + [len(bpy.data.objects[m].data.vertices) for m in meshes])

    def model(kind: str) -> ChannelModel:
        a, b = (a_l, np.zeros_like(a_l)) if kind == "linear" else (a_q, b_q)
        return ChannelModel(
            kind=kind, channel_row=np.array([c[0] for c in chans], np.str_),
            channel_axis=np.array([c[1] for c in chans], np.int64),
            channel_range=np.array([[c[2], c[3]] for c in chans], np.float64).reshape(-1, 2),
            mesh_names=np.array(meshes, np.str_), mesh_offsets=np.asarray(offsets, np.int64), neutral=v0,
            rows=rows.astype(np.int64), linear=a[rows].astype(np.float32), quadratic=b[rows].astype(np.float32))

    results = {}
    for kind in ("linear", "quadratic"):
        m = model(kind)
        results[kind] = (m, np.stack([np.linalg.norm(m.evaluate(d) - t, axis=1)[rows] for d, t in zip(held, truth)]))
    if lbs is not None:
        results["lbs"] = (None, np.stack([np.linalg.norm(p - t, axis=1)[rows] for p, t in zip(lbs_pred, truth)]))
    for kind, (_, errs) in results.items():
        log.info("%s model: held-out max %.4g m, mean %.4g m", kind, errs.max(initial=0.0),
                 errs.mean() if errs.size else 0.0)
    order = ("lbs", "linear", "quadratic")  # ties: the model with the head row, then the simpler one
    kind = min(results, key=lambda k: (float(results[k][1].mean()) if results[k][1].size else 0.0, order.index(k)))
    m, errs = results[kind]
    if m is not None:
        rig = (getattr(reg, "model_extra", None) or {}).get("control_rig") or {}
        if rig.get("head_control"):
            try:
                _add_head(m, rig["head_control"], poser, held, meshes, face)
            except Exception as e:  # noqa: BLE001 - the face's model stands without the head: never lose it
                log.warning("head control %s left out of the channel model: %s", rig["head_control"]["name"], e)
                rig.pop("head_control")
        m.save(folder)
    return kind, _held_out(errs, face), time.perf_counter() - t0


def _add_head(m: ChannelModel, control: dict, poser: "_Poser", held: list, meshes: list[str], face: float) -> None:
    """The head control's follow weights in the channel model (head_follow.py); its held-out error in the
    registration's `control_rig.head_control` (max_face / mean_face: of the face height)."""
    from .head_follow import measure

    try:
        poser.set({})
        hf = measure(poser.arm, control["name"], meshes, m.neutral,
                     [((lambda d=d: poser.set(d)), m.evaluate(d)) for d in held])
    finally:
        poser.restore()
        evaluated_positions(meshes)
    m.head_bone, m.head_matrix, m.head_basis, m.head_follow = hf.name, hf.matrix, hf.basis, hf.follow
    control.update(heldout_max_face=hf.heldout_max_m / face, heldout_mean_face=hf.heldout_mean_m / face)
    log.info("head control %s: held-out max %.4g m, mean %.4g m", hf.name, hf.heldout_max_m, hf.heldout_mean_m)
