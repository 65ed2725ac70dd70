"""The one image path: Workbench settings, camera, and render -> numpy.

`neutral.png`, `rigfit render` and the render worker all go through `render_rgb`, on a scene
configured once by `apply_settings` from the registration's recorded `render` and `camera`.
Readback: Render Result -> BMP in /dev/shm -> numpy (the cheapest path in background mode,
see docs/blender_notes.md).
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path

import bpy
import mathutils
import numpy as np

from rigfit_proto.registration import Camera, RenderSettings

_SHM = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())


def _scratch(ext: str) -> str:
    return str(_SHM / f"rigfit-{os.getpid()}.{ext}")


def apply_settings(scene: bpy.types.Scene, render: RenderSettings, camera: Camera) -> None:
    """Configure Workbench and the registered camera. Deterministic: same inputs, same pixels."""
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x, r.resolution_y = camera.resolution
    r.resolution_percentage = 100
    r.film_transparent = False
    r.use_compositing = False
    r.use_sequencer = False
    r.image_settings.file_format = "BMP"
    r.image_settings.color_mode = "RGB"
    sh = scene.display.shading
    sh.light = render.light
    sh.color_type = render.color_type
    sh.show_cavity = render.cavity
    sh.show_specular_highlight = render.specular
    sh.show_object_outline = False
    sh.show_shadows = False
    scene.display.render_aa = render.aa
    scene.view_settings.view_transform = render.view_transform
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    if scene.world is None:
        scene.world = bpy.data.worlds.new("rigfit_world")
    scene.world.color = tuple(render.background)
    sh.background_type = "WORLD"

    cam_obj = bpy.data.objects.get("rigfit_camera")
    if cam_obj is None:
        cam_obj = bpy.data.objects.new("rigfit_camera", bpy.data.cameras.new("rigfit_camera"))
        scene.collection.objects.link(cam_obj)
    cam = cam_obj.data
    cam.type = camera.type
    cam.sensor_fit = "AUTO"
    cam.shift_x = cam.shift_y = 0.0
    cam.clip_start, cam.clip_end = camera.clip
    if camera.type == "ORTHO":
        cam.ortho_scale = camera.ortho_scale
    else:
        cam.lens = camera.lens_mm
        cam.sensor_width = camera.sensor_width_mm
    cam_obj.matrix_world = mathutils.Matrix(camera.matrix_world)
    scene.camera = cam_obj


def read_bmp(data: bytes) -> np.ndarray:
    """Parse an uncompressed 24/32-bit BMP into (H, W, 3) uint8 RGB, row 0 at the top."""
    if data[:2] != b"BM":
        raise ValueError("not a BMP")
    offset = struct.unpack_from("<I", data, 10)[0]
    width, height = struct.unpack_from("<ii", data, 18)
    bpp = struct.unpack_from("<H", data, 28)[0]
    ch = bpp // 8
    stride = (width * ch + 3) & ~3
    rows = np.frombuffer(data, np.uint8, count=stride * abs(height), offset=offset).reshape(abs(height), stride)
    img = rows[:, : width * ch].reshape(abs(height), width, ch)[:, :, 2::-1]  # BGR(A) -> RGB
    if height > 0:  # bottom-up
        img = img[::-1]
    return np.ascontiguousarray(img)


def render_rgb(scene: bpy.types.Scene | None = None) -> np.ndarray:
    """Render the scene as it stands now: (H, W, 3) uint8 RGB, pixel (0, 0) top-left."""
    scene = scene or bpy.context.scene
    bpy.ops.render.render(write_still=False)
    path = _scratch("bmp")
    bpy.data.images["Render Result"].save_render(path, scene=scene)
    with open(path, "rb") as f:
        data = f.read()
    return read_bmp(data)


def render_raw16(scene: bpy.types.Scene) -> np.ndarray:
    """Render with the current settings to a 16-bit PNG and return (H, W, 3) uint16 RGB (for data passes)."""
    import cv2

    s = scene.render.image_settings
    saved = (s.file_format, s.color_mode, s.color_depth)
    s.file_format, s.color_mode, s.color_depth = "PNG", "RGB", "16"
    try:
        bpy.ops.render.render(write_still=False)
        path = _scratch("png")
        bpy.data.images["Render Result"].save_render(path, scene=scene)
    finally:
        s.file_format, s.color_mode = saved[0], saved[1]
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(img[:, :, ::-1])
