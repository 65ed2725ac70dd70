"""bench/targets.py `warp`, the warped target kind: no motion gives the neutral render (a pixel centre outside
its triangle is mapped by the triangle's own affine map, not clamped onto it; geometry no skinned triangle
covers stays), and a moved patch uncovers the background where it was."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import targets  # noqa: E402

# a perspective camera at z = 2 looking down -z: lens 50 mm, sensor 36 mm, 64 x 64 px
CAMERA = {"type": "PERSP", "resolution": [64, 64], "lens_mm": 50.0, "sensor_width_mm": 36.0,
          "matrix_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0], [0, 0, 0, 1]]}


def _scene():
    xs = np.linspace(-0.3, 0.3, 7)
    grid = np.array([(x, y, 0.0) for y in xs for x in xs])  # a 7 x 7 vertex patch in front of the camera
    tris = []
    for i in range(6):
        for j in range(6):
            a = i * 7 + j
            tris += [(a, a + 1, a + 8), (a, a + 8, a + 7)]
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (64, 64, 3)).astype(np.uint8)  # every pixel different, edges too
    img[:6, :] = img[-6:, :] = img[:, :6] = img[:, -6:] = 40  # the border: the background colour
    return grid, np.array(tris), img


def test_no_motion_gives_the_neutral_render():
    grid, tris, img = _scene()
    assert np.array_equal(targets.warp(img, grid, grid, tris, CAMERA), img)


def test_a_moved_patch_uncovers_the_background_and_keeps_its_pixels():
    grid, tris, img = _scene()
    f = 50.0 / 36.0 * 64 / 2.0  # px per unit at the patch's depth
    out = targets.warp(img, grid, grid + np.array([5.0 / f, 0.0, 0.0]), tris, CAMERA)  # 5 px right
    px = targets.project(grid, CAMERA)
    x0, x1 = int(np.ceil(px[:, 0].min())), int(np.floor(px[:, 0].max()))
    y0, y1 = int(np.ceil(px[:, 1].min())), int(np.floor(px[:, 1].max()))
    rows = slice(y0 + 1, y1 - 1)
    assert np.all(out[rows, x0 + 1:x0 + 4] == 40)  # where the patch's left edge was: the background now
    assert np.abs(out[rows, x0 + 7:x1 + 3].astype(int) - img[rows, x0 + 2:x1 - 2]).max() <= 1  # its pixels went along
    assert np.array_equal(out[:, x1 + 8:], img[:, x1 + 8:])  # beyond the moved patch: as it was
