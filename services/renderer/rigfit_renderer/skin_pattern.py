"""A faint skin pattern for untextured rigs: motion that optical flow can see.

An untextured rig renders as flat material colours under studio light: its skin has no detail for dense
flow to follow (measured gains: docs/fitting.md, "skin pattern"). Registration therefore bakes a colour
attribute into `scene.blend` for rigs without image textures, and records it in registration.json `render`:

    "color_type": "VERTEX",
    "skin_pattern": {"attribute": "rigfit_skin", "amplitude": 0.25, "wavelength": 0.1, "seed": 0}

so neutral.png (what the user animates with the deepfake tool), `rigfit render` and every render worker
show it, and it moves with the skin like a texture. Textured rigs keep their textures (no pattern).

The pattern (reproducible from those numbers alone): per face corner, the polygon's material
`diffuse_color` (RGB; (0.8, 0.8, 0.8) without a material) times clip(1 + amplitude * n(p), 0, 3), p the
corner's vertex rest position in world space (the mesh's basis coordinates through its object's matrix), and

    n(p) = clip(sum_k sin(<k_k, p> + phase_k) / sqrt(12), -2, 2),   k = 1..24

a sum of 24 plane waves whose directions, phases and wavelengths (wavelength * registration.json
`face_height` * U(0.7, 1.4)) are drawn by numpy.random.default_rng(seed) in this order: directions
normal(size=(24, 3)) normalised, the wavelength factors uniform(0.7, 1.4, size=24), phases
uniform(0, 2 pi, size=24) (`pattern_values`).
The pattern is smooth at the scale of a few pixels: it survives the blur of a deepfake's damage.
"""

from __future__ import annotations

import numpy as np

ATTRIBUTE = "rigfit_skin"
AMPLITUDE = 0.25  # relative brightness swing of the material colour (n has std ~1)
WAVELENGTH = 0.1  # face heights (about 15 px on a face 150 px tall)
SEED = 0
WAVES = 24
DEFAULT_COLOUR = (0.8, 0.8, 0.8)


def pattern_values(points: np.ndarray, face_height: float, *, wavelength: float = WAVELENGTH,
                   seed: int = SEED) -> np.ndarray:
    """(N, 3) world positions -> (N,) band-limited noise in [-2, 2], std about 1 (module docstring).

    Deterministic in (points, face_height, wavelength, seed); scaling the points and the face height together
    leaves it unchanged. Precondition: face_height > 0 and wavelength > 0.
    """
    if not face_height > 0 or not wavelength > 0:
        raise ValueError(f"face_height and wavelength must be > 0, got {face_height!r} and {wavelength!r}")
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(WAVES, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lengths = wavelength * face_height * rng.uniform(0.7, 1.4, size=WAVES)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=WAVES)
    k = dirs * (2.0 * np.pi / lengths)[:, None]
    n = np.sin(np.asarray(points, np.float64) @ k.T + phases).sum(axis=1) / np.sqrt(WAVES / 2)
    return np.clip(n, -2.0, 2.0)


def corner_colours(base: np.ndarray, noise: np.ndarray, amplitude: float = AMPLITUDE) -> np.ndarray:
    """(L, 3) material colours per face corner, (L,) noise at their vertices -> (L, 4) RGBA (alpha 1)."""
    rgb = np.asarray(base, np.float64)[:, :3] * np.clip(1.0 + amplitude * np.asarray(noise), 0.0, 3.0)[:, None]
    return np.hstack([rgb, np.ones((len(rgb), 1))]).astype(np.float32)


def apply(objects: list[str], face_height: float) -> dict:
    """Bake the pattern into every named mesh object (a CORNER float colour attribute, made the active and
    rendered one) and return the registration's `skin_pattern` record. Precondition: untextured meshes
    rendered with color_type "VERTEX" (the caller sets it in RenderSettings)."""
    import bpy

    for name in objects:
        ob = bpy.data.objects[name]
        me = ob.data
        nv, npoly, nloop = len(me.vertices), len(me.polygons), len(me.loops)
        co = np.zeros(nv * 3)
        me.vertices.foreach_get("co", co)
        mw = np.array(ob.matrix_world, np.float64)
        world = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
        slots = [s.material for s in ob.material_slots]
        palette = np.array([tuple(m.diffuse_color)[:3] if m is not None else DEFAULT_COLOUR for m in slots]
                           or [DEFAULT_COLOUR], np.float64)
        mat_index = np.zeros(npoly, np.int64)
        me.polygons.foreach_get("material_index", mat_index)
        loop_total = np.zeros(npoly, np.int64)
        me.polygons.foreach_get("loop_total", loop_total)
        loop_vertex = np.zeros(nloop, np.int64)
        me.loops.foreach_get("vertex_index", loop_vertex)
        base = palette[np.clip(np.repeat(mat_index, loop_total), 0, len(palette) - 1)]
        rgba = corner_colours(base, pattern_values(world, face_height)[loop_vertex])
        attrs = me.color_attributes
        if attrs.get(ATTRIBUTE) is not None:
            attrs.remove(attrs[ATTRIBUTE])
        attr = attrs.new(ATTRIBUTE, "FLOAT_COLOR", "CORNER")
        attr.data.foreach_set("color", rgba.ravel())
        attrs.active_color = attr
        attrs.render_color_index = attrs.active_color_index
        me.update()
    return {"attribute": ATTRIBUTE, "amplitude": AMPLITUDE, "wavelength": WAVELENGTH, "seed": SEED}
