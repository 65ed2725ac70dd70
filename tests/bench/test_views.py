"""bench/views.py (no Blender): a view's camera and the affine that resamples a frame into it agree, so a
point projects where the resampled frame shows it; a crop is centred on the face box with MARGIN; a frame
resampled into a view shows its pixels where the affine puts them; flow's pixel options follow a crop's
magnification beyond its resolution."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import views  # noqa: E402

from rigfit_renderer.metric import project  # noqa: E402

CAMERA = {"type": "ORTHO", "matrix_world": [[1, 0, 0, 0.1], [0, 0, 1, -2.0], [0, -1, 0, 1.5], [0, 0, 0, 1]],
          "ortho_scale": 0.5, "clip": [0.01, 10.0], "resolution": [256, 256]}
BOX = np.array([[100.0, 60.0], [160.0, 140.0]])  # registration pixels


@pytest.mark.parametrize("spec", ["full:512", "face:256", "face:384", "full:128"])
def test_the_view_camera_and_its_affine_agree(spec):
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, (50, 3)) + [0.1, 0.0, 1.5]
    camera, affine = views.view_camera(CAMERA, spec, BOX)
    here, there = project(pts, CAMERA), project(pts, camera)
    assert np.abs(here @ affine[:, :2].T + affine[:, 2] - there).max() < 1e-9
    assert camera["resolution"] == [int(spec.split(":")[1])] * 2
    if spec.startswith("face"):  # the face box sits in the middle, MARGIN times smaller than the view
        box = BOX @ affine[:, :2].T + affine[:, 2]
        size = camera["resolution"][0]
        assert np.allclose(box.mean(axis=0), [size / 2, size / 2])
        assert (box[1] - box[0]).max() == pytest.approx(size / views.MARGIN)


def test_a_frame_resampled_into_the_view_shows_its_pixels_where_the_affine_puts_them():
    frame = np.zeros((256, 256, 3), np.uint8)
    frame[120:124, 140:144] = 255  # a 4 px square centred on (142, 122) (corner-origin pixels)
    camera, affine = views.view_camera(CAMERA, "face:256", BOX)
    out = views.to_view(frame, affine, camera).astype(float)[..., 0]
    ys, xs = np.mgrid[:256, :256]
    centre = np.array([(out * (xs + 0.5)).sum(), (out * (ys + 0.5)).sum()]) / out.sum()
    assert np.abs(centre - (affine[:, :2] @ [142.0, 122.0] + affine[:, 2])).max() < 0.05


def test_flow_pixel_options_follow_a_crop_magnification():
    camera, affine = views.view_camera(CAMERA, "face:256", BOX)  # 256 / (80 * MARGIN) view px per frame px
    k = affine[0, 0]
    got = views.method_options("flow", {"passes": 3}, affine, camera, 256)
    assert got["passes"] == 3 and got["huber"] == pytest.approx(k) and got["prior"] == pytest.approx(0.03 * k * k)
    full, full_affine = views.view_camera(CAMERA, "full:512", BOX)  # the fit scales a resolution itself
    assert views.method_options("flow", {}, full_affine, full, 256) == {}
    assert views.method_options("approximator", {}, affine, camera, 256) == {}
    with pytest.raises(ValueError, match="full:R or face:R"):
        views.parse("tight:256")


def test_a_face_crop_stays_inside_the_frame():
    near_edge = np.array([[200.0, 10.0], [250.0, 70.0]])  # 1.6 x 60 = 96 px: it would run past x = 256
    camera, affine = views.view_camera(CAMERA, "face:256", near_edge)
    corners = (np.array([[0.0, 0.0], [256.0, 256.0]]) - affine[:, 2]) / affine[0, 0]  # view corners, frame px
    assert corners.min() >= -1e-9 and corners.max() <= 256 + 1e-9
    assert corners[1, 0] - corners[0, 0] == pytest.approx(96.0)
