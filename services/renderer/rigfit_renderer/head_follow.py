"""The head control of a control rig in its channel model (rigfit_proto.channel_model): how far each vertex
follows the control's rotation, measured from Blender's evaluated mesh at registration.

    head = measure(arm, name, meshes, v0, heldout)   # -> HeadFollow (arrays for the model, its held-out error)

The control is turned by SAMPLE_DEG about each of its local axes (and back the other way about X), the others
neutral; per vertex, `follow` is the least-squares share of the rigid turn about the control's head that its
motion is (clipped to [0, 1]). Then HELDOUT poses (the channel model's held-out face poses, each with a seeded
turn of the head within half the trainer's head range) compare the composed model with Blender. Restores the
control's rotation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import bpy
import mathutils
import numpy as np

from rigfit_proto.channel_model import rotation_part, turn_about

from .rigdata import evaluated_positions

SAMPLE_DEG = 20.0
SAMPLES = ((SAMPLE_DEG, 0, 0), (-SAMPLE_DEG, 0, 0), (0, SAMPLE_DEG, 0), (0, 0, SAMPLE_DEG))
HELDOUT_TURN_DEG = 17.5  # half of the trainer's head range (params.HEAD_ROTATION_DEG) each way
HELDOUT_SEED = 20261222


@dataclass
class HeadFollow:
    name: str
    matrix: np.ndarray  # (4, 4) the control's world matrix at neutral
    basis: np.ndarray  # (4, 4) its matrix_basis at neutral
    follow: np.ndarray  # (V,) float32
    heldout_max_m: float
    heldout_mean_m: float


def world_turn(matrix: np.ndarray, euler_deg) -> np.ndarray:
    """(3, 3) the world rotation of turning a bone whose world matrix is `matrix` by Euler XYZ degrees in its own
    axes (what q_neutral * q(euler) does to its matrix_basis): Rot Rd Rot^T, Rot the matrix's rotation part."""
    rot = rotation_part(matrix)
    rd = np.array(mathutils.Euler(np.radians(np.asarray(euler_deg, np.float64)), "XYZ").to_matrix())
    return rot @ rd @ rot.T


def measure(arm: bpy.types.Object, name: str, meshes: list[str], v0: np.ndarray,
            heldout: list[tuple[Callable[[], None], np.ndarray]]) -> HeadFollow:
    """The head control `name`'s follow weights and held-out error (module docstring) on the face as posed at
    call time (neutral). `heldout`: per held-out pose, (a function that poses the face in Blender, the channel
    model's (V, 3) positions for that face); the error is measured on the vertices the pose moves."""
    pb = arm.pose.bones[name]
    q0 = pb.rotation_quaternion.copy()
    bpy.context.view_layer.update()
    matrix = np.array(arm.matrix_world @ pb.matrix, np.float64)
    basis = np.array(pb.matrix_basis, np.float64)
    pivot = matrix[:3, 3]

    def turn(euler) -> None:
        q = q0 @ mathutils.Euler(np.radians(np.asarray(euler, np.float64)), "XYZ").to_quaternion()
        q.normalize()
        pb.rotation_quaternion = q

    try:
        num, den = np.zeros(len(v0)), np.zeros(len(v0))
        for euler in SAMPLES:
            turn(euler)
            moved = evaluated_positions(meshes) - v0
            rigid = turn_about(v0, world_turn(matrix, euler), pivot, 1.0) - v0
            num += np.einsum("vi,vi->v", moved, rigid)
            den += np.einsum("vi,vi->v", rigid, rigid)
        follow = np.clip(np.where(den > 1e-18, num / np.maximum(den, 1e-18), 0.0), 0.0, 1.0).astype(np.float32)
        rng = np.random.default_rng(HELDOUT_SEED)
        errs = []
        for pose, face in heldout:
            euler = rng.uniform(-HELDOUT_TURN_DEG, HELDOUT_TURN_DEG, 3)
            pose()
            turn(euler)
            truth = evaluated_positions(meshes)
            pred = turn_about(face, world_turn(matrix, euler), pivot, follow)
            moving = np.linalg.norm(truth - v0, axis=1) > 1e-9
            errs.append(np.linalg.norm(pred - truth, axis=1)[moving])
    finally:
        pb.rotation_quaternion = q0
        bpy.context.view_layer.update()
    e = np.concatenate(errs) if errs else np.zeros(0)
    return HeadFollow(name, matrix, basis, follow, float(e.max(initial=0.0)), float(e.mean()) if e.size else 0.0)
