"""The skin pattern baked into untextured rigs (rigfit_renderer.skin_pattern): its numbers, its
reproducibility from registration.json, and that textured rigs keep their textures."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_python
from rigfit_proto.registration import Registration
from rigfit_renderer import skin_pattern as sp

HERE = Path(__file__).resolve().parent


def _points(n=4000, seed=1, size=0.3):
    return np.random.default_rng(seed).uniform(-size / 2, size / 2, size=(n, 3))


def test_pattern_is_deterministic_bounded_and_unit_scaled():
    p = _points()
    a, b = sp.pattern_values(p, 0.25), sp.pattern_values(p.copy(), 0.25)
    assert np.array_equal(a, b)
    assert np.abs(a).max() <= 2.0 and 0.7 < a.std() < 1.3 and abs(a.mean()) < 0.15
    # metres or centimetres: the same pattern on the same face
    assert np.allclose(sp.pattern_values(p * 100.0, 25.0), a, atol=1e-9)
    assert not np.allclose(sp.pattern_values(p, 0.25, seed=1), a)


def test_pattern_is_smooth_at_pixel_scale_and_varies_at_its_wavelength():
    face = 0.25
    p = _points()
    step = np.random.default_rng(2).normal(size=p.shape)
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    n0 = sp.pattern_values(p, face)
    near = np.abs(sp.pattern_values(p + step * 0.002 * face, face) - n0).mean()  # ~0.3 px on a 150 px face
    far = np.abs(sp.pattern_values(p + step * 0.05 * face, face) - n0).mean()  # half a wavelength
    assert near < 0.15 and far > 0.6, (near, far)


def test_bad_scale_is_refused():
    with pytest.raises(ValueError, match="face_height"):
        sp.pattern_values(_points(10), 0.0)


def test_zero_amplitude_is_the_material_colour():
    base = np.random.default_rng(3).uniform(size=(50, 3))
    out = sp.corner_colours(base, np.random.default_rng(4).normal(size=50), amplitude=0.0)
    assert out.shape == (50, 4) and np.allclose(out[:, :3], base, atol=1e-7) and np.all(out[:, 3] == 1)


def test_sample_rig_bakes_a_reproducible_pattern(registered):
    folder = registered("sample")
    reg = Registration.load(folder)
    assert reg.render.color_type == "VERTEX" and reg.render.skin_pattern is not None
    assert reg.render.skin_pattern.amplitude == sp.AMPLITUDE and reg.render.skin_pattern.attribute == sp.ATTRIBUTE
    proc = run_python([str(HERE / "skin_pattern_script.py"), str(folder)], timeout=300)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["objects"] and all(o["has"] and o["rendered"] for o in res["objects"]), res["objects"]
    assert res["corners"] > 1000 and res["worst"] < 1e-5, res
    assert 0.5 < res["noise_std"] < 1.5
    # and the neutral frame shows it: the skin is no longer flat between its features
    img = cv2.imread(str(folder / "neutral.png")).astype(np.float32)
    gray = img.mean(axis=2)
    detail = np.abs(gray - cv2.GaussianBlur(gray, (0, 0), 6.0))
    face = gray > 30
    assert float(np.median(detail[face])) > 2.0


@pytest.mark.parametrize("rig", ["kaiju", "godette"])
def test_textured_rigs_get_no_pattern(registered, rig):
    reg = Registration.load(registered(rig))
    assert reg.render.color_type == "TEXTURE" and reg.render.skin_pattern is None
