"""Pure numpy geometry for registration: facing direction and the face camera (no bpy).

Conventions (docs/contract.md): the camera looks along its local -Z with local +Y up; its world matrix is
written as 4 rows. Characters stand with +Z up and face one of -Y, +Y, +X, -X.
"""

from __future__ import annotations

import numpy as np

AXES = {"+X": (1.0, 0.0, 0.0), "-X": (-1.0, 0.0, 0.0), "+Y": (0.0, 1.0, 0.0), "-Y": (0.0, -1.0, 0.0)}


def facing_axis(head_points: np.ndarray, face_points: np.ndarray, face_weights: np.ndarray,
                head_origin: np.ndarray) -> tuple[str, float]:
    """Detect where the face points: the horizontal axis from the head joint toward the face.

    head_points (N, 3): vertices of the head region (for the size); face_points (M, 3): vertices the
    facial controls move, with face_weights (M,) how far they move; head_origin (3,): the head bone's
    head (the neck joint, behind the face on every rig seen). Returns (axis, confidence 0..1); a
    confidence near 0 means "could not tell" (the caller warns and takes -Y).
    """
    size = float(np.ptp(head_points, axis=0).max()) if len(head_points) else 1.0
    if len(face_points) and float(face_weights.sum()) > 0:
        centre = (face_points * face_weights[:, None]).sum(axis=0) / face_weights.sum()
    elif len(head_points):
        centre = head_points.mean(axis=0)
    else:
        return "-Y", 0.0
    d = np.array(centre - head_origin, np.float64)
    d[2] = 0.0
    conf = float(np.linalg.norm(d) / max(size, 1e-9))
    if conf < 0.02:
        return "-Y", conf
    i = int(np.argmax(np.abs(d[:2])))
    sign = "+" if d[i] > 0 else "-"
    return sign + "XY"[i], min(1.0, conf * 5)


def camera_basis(forward: str) -> np.ndarray:
    """(3, 3) rotation whose columns are the camera's local X, Y, Z in world space, looking at the face."""
    f = np.array(AXES[forward])
    z = f  # the camera looks along -Z, i.e. back toward the face's front
    y = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def frame_ortho(points: np.ndarray, forward: str, margin: float = 1.25) -> tuple[list[list[float]], float, tuple[float, float]]:
    """An orthographic camera framing `points` (N, 3) from the front.

    Returns (matrix_world as 4 rows, ortho_scale, clip (start, end)). The frame is square with the
    points' larger projected extent times `margin`, centred on their projected bounding box; the
    camera sits one scene-size in front of the nearest point.
    """
    rot = camera_basis(forward)
    local = points @ rot  # (N, 3) coordinates along camera X, Y, Z
    lo, hi = local.min(axis=0), local.max(axis=0)
    extent = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    scale = extent * margin
    depth = float(hi[2] - lo[2])
    cx, cy = (lo[:2] + hi[:2]) / 2
    dist = max(extent, depth) + 0.1 * max(extent, 1e-3)
    cz = hi[2] + dist  # in front of the foremost point
    origin = rot @ np.array([cx, cy, cz])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = origin
    clip = (max(1e-3, 0.01 * dist), float(dist + depth + dist))
    return [[float(v) for v in row] for row in m], scale, clip


def project_ortho(points: np.ndarray, matrix_world: list[list[float]], ortho_scale: float,
                  resolution: tuple[int, int]) -> np.ndarray:
    """(N, 2) pixel coordinates (x right, y down, (0, 0) top-left corner) of world points."""
    m = np.asarray(matrix_world, np.float64)
    local = (points - m[:3, 3]) @ m[:3, :3]
    w, h = resolution
    s = ortho_scale / max(w, h)  # metres per pixel (sensor_fit AUTO: the larger side spans ortho_scale)
    px = local[:, 0] / s + w / 2
    py = h / 2 - local[:, 1] / s
    return np.stack([px, py], axis=1)
