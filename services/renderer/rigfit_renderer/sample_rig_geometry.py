"""The sample character's geometry and bone table (pure numpy, no bpy): see sample_rig.py for the contract.

Everything is a pure function of the constants below: building twice gives the same vertices and bones.
"""

from __future__ import annotations

import math

import numpy as np

CENTRE = np.array([0.0, 0.0, 1.6])  # head centre, world metres
MOUTH_Z = -0.068  # mouth line, relative to CENTRE
EYE_C = np.array([0.032, -0.069, 0.022])  # left eyeball centre relative to CENTRE (mirror for right)
EYE_R = 0.0125
SOCKET_R = 0.0150
SEGMENTS, RINGS = 64, 48  # skin grid around / top-to-bottom; ring RINGS // 2 is the mouth line
MOUTH_HALF = 6  # slit spans segments -MOUTH_HALF..MOUTH_HALF (corners shared)

MATERIALS = {  # name -> flat RGBA for Workbench
    "skin": (0.80, 0.60, 0.48, 1.0),
    "lips": (0.72, 0.30, 0.30, 1.0),
    "brows": (0.22, 0.13, 0.07, 1.0),
    "eye_white": (0.95, 0.95, 0.92, 1.0),
    "iris": (0.16, 0.10, 0.05, 1.0),
    "pupil": (0.01, 0.01, 0.01, 1.0),
    "mouth": (0.03, 0.01, 0.01, 1.0),
}

# name, parent, head, tail (relative to CENTRE, left side; ".L" names are mirrored to ".R"),
# heat-weighted?, falloff (full weight within r0 of the bone, none beyond r1) or None
_M = MOUTH_Z
BONES = [
    ("root", None, (0, 0.018, -1.6), (0, 0.018, -1.45), False, None),
    ("neck", "root", (0, 0.018, -0.20), (0, 0.018, -0.09), True, None),
    ("head", "neck", (0, 0.018, -0.09), (0, 0.018, 0.11), True, None),
    ("jaw", "head", (0, -0.005, -0.035), (0, -0.062, -0.100), True, (0.045, 0.075)),
    ("lip.T", "head", (0, -0.079, _M + 0.008), (0, -0.090, _M + 0.008), True, (0.010, 0.026)),
    ("lip.B", "jaw", (0, -0.077, _M - 0.009), (0, -0.088, _M - 0.009), True, (0.010, 0.026)),
    ("lip_corner.L", "head", (0.020, -0.072, _M), (0.024, -0.081, _M), True, (0.008, 0.022)),
    ("cheek.L", "head", (0.040, -0.058, -0.020), (0.044, -0.070, -0.020), True, (0.012, 0.032)),
    ("brow_inner.L", "head", (0.015, -0.072, 0.043), (0.015, -0.082, 0.043), True, (0.008, 0.022)),
    ("brow_outer.L", "head", (0.042, -0.062, 0.046), (0.045, -0.072, 0.046), True, (0.008, 0.022)),
    ("eye.L", "head", tuple(EYE_C), tuple(EYE_C + (0, -0.02, 0)), False, None),
    ("lid.T.L", "head", tuple(EYE_C), tuple(EYE_C + (0, -0.018, 0.006)), False, None),
    ("lid.B.L", "head", tuple(EYE_C), tuple(EYE_C + (0, -0.018, -0.006)), False, None),
]


def bone_table() -> list[tuple]:
    """All bones (left entries mirrored to .R), parents before children: (name, parent, head, tail,
    heat, falloff) with world-space head/tail."""
    out = []
    for name, parent, head, tail, heat, fall in BONES:
        sides = [(name, parent, 1.0)]
        if name.endswith(".L"):
            sides.append((name[:-2] + ".R", parent, -1.0))
        for nm, par, sx in sides:
            h = CENTRE + np.array(head) * (sx, 1, 1)
            t = CENTRE + np.array(tail) * (sx, 1, 1)
            out.append((nm, par, h, t, heat, fall))
    return out


# --------------------------------------------------------------------------- signed distance field
def _ellipsoid(p, c, r):
    q = (p - c) / r
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / r, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _capsule(p, a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    pa, ba = p - a, b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - r


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _mirror(p):
    """Fold +X/-X so left-side features serve both sides."""
    q = p.copy()
    q[..., 0] = np.abs(q[..., 0])
    return q


def head_sdf(p: np.ndarray) -> np.ndarray:
    """Signed distance (approximate, metres) of the head surface; p relative to CENTRE, shape (..., 3)."""
    m = _mirror(p)
    d = _ellipsoid(p, (0, 0.012, 0.02), (0.077, 0.097, 0.100))  # skull
    d = _smin(d, _ellipsoid(p, (0, -0.028, 0.0), (0.068, 0.058, 0.080)), 0.015)  # face plate
    d = _smin(d, _ellipsoid(p, (0, -0.030, -0.068), (0.058, 0.060, 0.055)), 0.02)  # jaw
    d = _smin(d, _ellipsoid(p, (0, -0.056, -0.066), (0.033, 0.038, 0.028)), 0.01)  # muzzle
    d = _smin(d, _ellipsoid(p, (0, -0.068, -0.106), (0.022, 0.016, 0.014)), 0.016)  # chin
    d = _smin(d, _capsule(p, (0, 0.018, -0.20), (0, 0.018, -0.03), 0.047), 0.02)  # neck
    d = _smin(d, _capsule(m, (0.004, -0.078, 0.041), (0.050, -0.062, 0.043), 0.009), 0.012)  # brow
    d = _smin(d, _ellipsoid(m, (0.045, -0.056, -0.016), (0.025, 0.026, 0.022)), 0.018)  # cheek
    d = _smin(d, _ellipsoid(m, (0.073, 0.012, -0.002), (0.012, 0.017, 0.028)), 0.008)  # ear
    d = _smin(d, _capsule(p, (0, -0.083, 0.016), (0, -0.103, -0.026), 0.0075), 0.008)  # nose ridge
    d = _smin(d, _ellipsoid(p, (0, -0.093, -0.031), (0.014, 0.013, 0.010)), 0.006)  # nose tip
    d = _smin(d, _ellipsoid(m, (0.012, -0.087, -0.033), (0.008, 0.009, 0.007)), 0.005)  # nostril wing
    upper = _capsule(m, (0.0, -0.087, _M + 0.0045), (0.019, -0.083, _M + 0.002), 0.0055)
    lower = _capsule(m, (0.0, -0.085, _M - 0.0065), (0.017, -0.081, _M - 0.004), 0.0065)
    d = _smin(d, np.minimum(upper, lower), 0.004)  # lips (crease between them at the mouth line)
    socket = np.linalg.norm(m - EYE_C, axis=-1) - SOCKET_R
    return -_smin(-d, socket, 0.004)  # carve the eye sockets


def _surface_along(origin, dirs, r_max=0.26, step=0.003):
    """Outermost point where each ray origin + t*dir (t in [0, r_max]) crosses the head surface."""
    ts = np.arange(r_max, 0.0, -step)
    origin = np.broadcast_to(np.asarray(origin, float), dirs.shape)
    pts = origin[:, None, :] + ts[None, :, None] * dirs[:, None, :]
    inside = head_sdf(pts) < 0.0
    first = np.argmax(inside, axis=1)  # first inside sample marching inward
    hi, lo = ts[first] + step, ts[first]  # hi outside, lo inside
    for _ in range(30):
        mid = 0.5 * (hi + lo)
        ins = head_sdf(origin + mid[:, None] * dirs) < 0.0
        lo, hi = np.where(ins, mid, lo), np.where(ins, hi, mid)
    return origin + lo[:, None] * dirs


def _warped_angles(n, span, centre, width, gain):
    """n+1 angles over [0, span] with sample density 1 + gain*gauss((a-centre)/width)."""
    a = np.linspace(0.0, span, 4001)
    cdf = np.concatenate([[0.0], np.cumsum(1.0 + gain * np.exp(-(((a[1:] - centre) / width) ** 2)))])
    cdf /= cdf[-1]
    return np.interp(np.linspace(0.0, 1.0, n + 1), cdf, a)


# --------------------------------------------------------------------------- geometry builders
def skin_geometry():
    """Skin mesh: (verts (N,3) world, faces, face material names, mask of vertices below the slit)."""
    half = math.pi / 2
    top = _warped_angles(RINGS // 2, half, math.radians(70), math.radians(40), 1.5)  # crown -> mouth
    bot = half + _warped_angles(RINGS // 2, half, 0.0, math.radians(25), 1.0)  # mouth -> neck base
    phi = np.concatenate([top, bot[1:]])[1:-1]  # ring polar angles, ring index 1..RINGS-1
    th_half = _warped_angles(SEGMENTS // 2, math.pi, 0.0, math.radians(45), 1.8)
    theta = np.concatenate([th_half, -th_half[-2:0:-1]])  # j = 0 front, then toward +X, back, -X
    sp, cp = np.sin(phi)[:, None], np.cos(phi)[:, None]
    dirs = np.stack(np.broadcast_arrays(sp * np.sin(theta), -sp * np.cos(theta), cp), -1).reshape(-1, 3)
    dirs = np.concatenate([dirs, [[0, 0, 1], [0, 0, -1]]])
    origin = np.array([0.0, 0.0, MOUTH_Z])
    pos = _surface_along(origin, dirs)

    S, n_ring = SEGMENTS, RINGS - 1
    vid = lambda i, j: (i - 1) * S + (j % S)  # noqa: E731  ring i in 1..RINGS-1
    top_pole, bot_pole = n_ring * S, n_ring * S + 1
    verts = list(pos)
    im = RINGS // 2
    signed = lambda j: j if j <= S // 2 else j - S  # noqa: E731
    slit = [j % S for j in range(-MOUTH_HALF + 1, MOUTH_HALF)]
    lower_copy = {}
    for j in slit:
        t = signed(j) / MOUTH_HALF
        gap = 0.0011 * (1.0 - t * t)
        p = pos[vid(im, j)]
        verts[vid(im, j)] = p + (0, 0, gap)
        lower_copy[j] = len(verts)
        verts.append(p - (0, 0, gap))
    faces = []
    for i in range(1, n_ring):
        for j in range(S):
            a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j)
            if i == im:  # faces just below the mouth line use the lower copies
                a, b = lower_copy.get(j % S, a), lower_copy.get((j + 1) % S, b)
            faces.append((a, d, c, b))
    for j in range(S):
        faces.append((top_pole, vid(1, j), vid(1, j + 1)))
        faces.append((bot_pole, vid(n_ring, j + 1), vid(n_ring, j)))
    mats = ["skin"] * len(faces)
    # inner lip rows: roll each lip edge back into the mouth (corners shared)
    corner_l, corner_r = vid(im, MOUTH_HALF), vid(im, -MOUTH_HALF)
    lower_inner = []
    for sign, edge in ((1.0, {j: vid(im, j) for j in slit}), (-1.0, lower_copy)):
        prev = [corner_r] + [edge[j] for j in slit] + [corner_l]
        for depth, lift, mat in ((0.004, 0.0015, "lips"), (0.009, 0.0025, "mouth")):
            row = [corner_r]
            for j in slit:
                t = signed(j) / MOUTH_HALF
                row.append(len(verts))
                verts.append(verts[edge[j]] + np.array((0, depth, sign * lift)) * (1 - t * t))
            row.append(corner_l)
            if sign < 0:
                lower_inner += row[1:-1]
            for k in range(len(row) - 1):
                quad = [prev[k], prev[k + 1], row[k + 1], row[k]]
                faces.append(tuple(v for idx, v in enumerate(quad) if v not in quad[:idx]))
                mats.append(mat)
            prev = row
    verts = np.array(verts) + CENTRE
    lower = np.zeros(len(verts), bool)
    lower[vid(im + 1, 0) : vid(n_ring, S - 1) + 1] = True
    lower[bot_pole] = True
    lower[list(lower_copy.values()) + lower_inner] = True
    for f, face in enumerate(faces):  # lip colour around the mouth line
        c = verts[list(face)].mean(0) - CENTRE
        if mats[f] == "skin" and c[1] < -0.072 and (c[0] / 0.026) ** 2 + ((c[2] - MOUTH_Z) / 0.0125) ** 2 < 1:
            mats[f] = "lips"
    return verts, faces, mats, lower


def brow_geometry(sx):
    """Brow strip (verts world, faces) laid 0.8 mm in front of the skin on side sx (+1 left, -1 right)."""
    u = np.linspace(0.0, 1.0, 21)[:, None]
    x = 0.009 + 0.043 * u
    z = 0.047 + 0.018 * u * (0.9 - u)  # arch peaking a little inside the middle
    h = 0.0042 - 0.0022 * u
    pts = np.stack(np.broadcast_arrays(sx * x, 0.0, z + h * np.array([[-1.0, 0.0, 1.0]])), -1).reshape(-1, 3)
    dirs = np.broadcast_to((0.0, -1.0, 0.0), pts.shape)
    verts = _surface_along(pts, dirs, r_max=0.15) + (0, -0.0008, 0) + CENTRE
    faces = [(i * 3 + k, i * 3 + k + 1, i * 3 + k + 4, i * 3 + k + 3) for i in range(20) for k in range(2)]
    return verts, faces


def sphere_geometry(centre, radius, polar_deg, segments):
    """Sphere with its pole toward -Y; polar_deg: ring angles from the front pole (exclusive of poles)."""
    pol = np.radians(np.asarray(polar_deg, float))[:, None]
    az = np.linspace(0, 2 * math.pi, segments, endpoint=False)[None, :]
    d = np.stack(np.broadcast_arrays(np.sin(pol) * np.cos(az), -np.cos(pol), np.sin(pol) * np.sin(az)), -1)
    verts = np.concatenate([d.reshape(-1, 3), [[0, -1, 0], [0, 1, 0]]]) * radius + centre
    n_r, S = len(polar_deg), segments
    front, back = n_r * S, n_r * S + 1
    faces = []
    for j in range(S):
        j1 = (j + 1) % S
        faces.append((front, j1, j))
        faces.append((back, (n_r - 1) * S + j, (n_r - 1) * S + j1))
        for i in range(n_r - 1):
            faces.append((i * S + j, i * S + j1, (i + 1) * S + j1, (i + 1) * S + j))
    return verts, faces


def shell_geometry(centre, radius, pitch0, pitch1, yaw, n_pitch=10, n_yaw=16):
    """Lune-shaped spherical patch around `centre`: the forward (-Y) half circle through +-X, within
    +-yaw deg of it, turned about the X axis by pitch0..pitch1 deg (+ = up). Its rim (pitch0 row) is a
    circle about X, so turning the patch about X moves the whole rim evenly, corners included."""
    al = np.radians(np.linspace(pitch0, pitch1, n_pitch + 1))[:, None]
    be = np.radians(np.linspace(-yaw, yaw, n_yaw + 1))[None, :]
    d = np.stack(np.broadcast_arrays(np.sin(be), -np.cos(be) * np.cos(al), np.cos(be) * np.sin(al)), -1)
    verts = d.reshape(-1, 3) * radius + centre
    W = n_yaw + 1
    faces = [(i * W + j, i * W + j + 1, (i + 1) * W + j + 1, (i + 1) * W + j)
             for i in range(n_pitch) for j in range(n_yaw)]
    return verts, faces


