"""The quality metric (rigfit_renderer.metric): the CLI in a subprocess on the sample rig, and the pure ratios.

Poses: neutral, GT = jaw opened 20 degrees about its local X (the sample rig's "down" rotation), and a
half-way pose (10 degrees). Expected: ratio(gt, gt) = 0, ratio(neutral, gt) = 1, 0 < ratio(half, gt) < 1 in
3D and in 2D, and both ratios agree on which fit is better.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rigfit_renderer import metric
from conftest import run_python


def _jaw(deg: float) -> dict:
    h = math.radians(deg) / 2
    return {"bones": {"jaw": {"rotation_quaternion": [math.cos(h), math.sin(h), 0.0, 0.0]}}}


@pytest.fixture(scope="module")
def sample_npz(registered, tmp_path_factory):
    folder = registered("sample")
    tmp = tmp_path_factory.mktemp("metric")
    poses = tmp / "poses.json"
    poses.write_text(json.dumps([{}, _jaw(20.0), _jaw(10.0), _jaw(-5.0)]))
    out = tmp / "faces.npz"
    proc = run_python(["-m", "rigfit_renderer.metric", folder, poses, out, "--all"], timeout=120)
    assert json.loads(proc.stdout.strip().splitlines()[-1])["poses"] == 4
    return out


def test_cli_writes_face_vertices(sample_npz):
    fs = metric.load_face_set(sample_npz)
    p, n, _ = fs.vertices.shape
    assert p == 4 and n > 100
    assert fs.all_vertices is not None and fs.all_vertices.shape[:2] == (4, fs.all_vertices.shape[1])
    assert np.array_equal(fs.all_vertices[:, fs.index], fs.vertices)
    assert fs.triangles.ndim == 2 and fs.triangles.shape[1] == 3 and len(fs.triangles) > 100
    assert 0 <= fs.triangles.min() and fs.triangles.max() < fs.all_vertices.shape[1]
    assert 0.1 < fs.face_height < 1.0 and fs.camera["type"] == "ORTHO"
    moved = np.linalg.norm(fs.vertices[1] - fs.vertices[0], axis=1)
    assert moved.max() > 0.01 * fs.face_height  # the jaw really opened
    still = np.ones(fs.all_vertices.shape[1], bool)
    still[fs.index] = False
    if still.any():  # vertices outside the face set do not move with the jaw
        assert np.abs(fs.all_vertices[1, still] - fs.all_vertices[0, still]).max() < 1e-9


def test_ratios_zero_one_and_between(sample_npz):
    gt_gt = metric.ratios_from_npz(sample_npz, fit=1, gt=1, neutral=0)
    assert gt_gt["ratio3d"] == 0.0 and gt_gt["ratio2d"] == 0.0 and gt_gt["abs3d_pct"] == 0.0
    neutral = metric.ratios_from_npz(sample_npz, fit=0, gt=1, neutral=0)
    assert neutral["ratio3d"] == pytest.approx(1.0) and neutral["ratio2d"] == pytest.approx(1.0)
    assert neutral["abs3d_pct"] == pytest.approx(neutral["gt_motion_pct"]) and not neutral["nearly_neutral"]
    half = metric.ratios_from_npz(sample_npz, fit=2, gt=1, neutral=0)
    assert 0.2 < half["ratio3d"] < 0.8 and 0.2 < half["ratio2d"] < 0.8
    assert 0 < half["abs3d_pct"] < neutral["abs3d_pct"]
    # the wrong direction is worse than neutral, in 2D as in 3D
    wrong = metric.ratios_from_npz(sample_npz, fit=3, gt=1, neutral=0)
    assert wrong["ratio3d"] > 1.0 and wrong["ratio2d"] > 1.0
    for a, b in ((half, neutral), (half, wrong), (neutral, wrong)):
        assert np.sign(a["ratio3d"] - b["ratio3d"]) == np.sign(a["ratio2d"] - b["ratio2d"])


def test_nearly_neutral_gt_counts_by_absolute_error_only(sample_npz):
    fs = metric.load_face_set(sample_npz)
    neutral = fs.vertices[0]
    gt = neutral + 1e-5 * fs.face_height  # far below 1e-3 face heights per vertex
    m = metric.frame_metrics(fs.vertices[1], gt, neutral, fs.face_height, fs.camera)
    assert m["nearly_neutral"] and m["ratio3d"] is None and m["ratio2d"] is None and m["abs3d_pct"] > 0
    m = metric.frame_metrics(neutral, neutral, neutral, fs.face_height, fs.camera)
    assert m["nearly_neutral"] and m["abs3d_pct"] == 0.0


def test_pure_functions_on_synthetic_points():
    cam = {"type": "ORTHO", "matrix_world": [[1, 0, 0, 0], [0, 0, -1, -2], [0, 1, 0, 0], [0, 0, 0, 1]],
           "ortho_scale": 1.0, "resolution": [100, 100]}
    neutral = np.zeros((4, 3))
    gt = neutral + [0.1, 0.0, 0.0]
    fit = neutral + [0.05, 0.0, 0.0]
    assert metric.ratio3d(fit, gt, neutral) == pytest.approx(0.5)
    assert metric.ratio2d(fit, gt, neutral, cam) == pytest.approx(0.5)
    depth_only = neutral + [0.1, 0.3, 0.0]  # +Y world is the camera's depth axis here: unobservable in 2D
    assert metric.ratio2d(depth_only, gt, neutral, cam) == pytest.approx(0.0)
    assert metric.ratio3d(depth_only, gt, neutral) == pytest.approx(3.0)
    assert math.isnan(metric.ratio3d(fit, neutral, neutral))
    assert metric.project(np.zeros((1, 3)), cam)[0] == pytest.approx([50.0, 50.0])


TINY_KEY = """
import sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
skin = bpy.data.objects["Skin"]
skin.shape_key_add(name="Basis")
kb = skin.shape_key_add(name="Tiny", from_mix=False)
for v in kb.data:  # 1e-7 m on the body, 1 cm on the chin: only the chin is moved by the key
    v.co.y -= 0.01 if v.co.z < 1.53 and v.co.y < -0.03 else 1e-7
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
"""


def test_face_vertices_of_a_shape_key_do_not_depend_on_the_meshs_units(sample_rig_blend, tmp_path):
    """A key's offsets are in the mesh's own units: compared with face heights as they were, a rig in cm
    (rocketbox_f01) counted 3,804 face vertices where the same rig in metres counted 985."""
    from conftest import rigfit_cli, subprocess_env
    import subprocess

    rig, poses = tmp_path / "tiny.blend", tmp_path / "poses.json"
    run_python(["-c", TINY_KEY, sample_rig_blend, rig], timeout=300)
    run_python(["-m", "rigfit_renderer.variants", rig, "units:0.01", tmp_path / "tiny-cm.blend"], timeout=300)
    poses.write_text(json.dumps([{}]))
    counts = []
    for name in ("tiny", "tiny-cm"):
        reg = tmp_path / f"reg-{name}"
        proc = subprocess.run([str(rigfit_cli()), "register", str(tmp_path / f"{name}.blend"), "--out", str(reg)],
                              capture_output=True, text=True, timeout=300, env=subprocess_env())
        assert proc.returncode == 0, proc.stderr[-2000:]
        run_python(["-m", "rigfit_renderer.metric", reg, poses, tmp_path / f"{name}.npz"], timeout=120)
        counts.append(metric.load_face_set(tmp_path / f"{name}.npz").vertices.shape[1])
    assert counts[0] == counts[1], counts
