"""`rigfit fit` end to end: real registration, real embedded pool, real renders, JSON and FBX out."""

from __future__ import annotations

import json
import subprocess

import cv2
import numpy as np
import pytest

from conftest import rigfit_cli, subprocess_env

JAW_OPEN = {"bones": {"jaw": {"rotation_quaternion": [0.9877, 0.1564, 0.0, 0.0]}}}  # +18 deg about X


def rigfit(*args, timeout=600):
    return subprocess.run([str(rigfit_cli()), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=subprocess_env())


@pytest.fixture(scope="module")
def targets(registered, tmp_path_factory):
    folder = registered("sample")
    d = tmp_path_factory.mktemp("frames")
    pose = d / "jaw.json"
    pose.write_text(json.dumps(JAW_OPEN))
    proc = rigfit("render", folder, "--pose", pose, "--out", d / "f1.png")
    assert proc.returncode == 0, proc.stderr
    cv2.imwrite(str(d / "f2.png"), cv2.resize(cv2.imread(str(d / "f1.png")), (512, 512)))  # resampled on input
    cv2.imwrite(str(d / "f3.png"), np.zeros((100, 300, 3), np.uint8))  # wrong aspect ratio: not fitted
    return folder, d


def test_fit_writes_what_it_fitted_and_names_the_rest(targets, tmp_path):
    folder, frames = targets
    out = tmp_path / "anim.json"
    sheet = tmp_path / "sheet.png"
    proc = rigfit("fit", folder, frames, "--out", out, "--preview", sheet, "--fps", 30, "--start-frame", 10,
                  "--options", json.dumps({"method": "approximator", "budget": {"renders": 250},
                                           "method_options": {"passes": 1, "min_step": 0.125}}))
    assert proc.returncode == 2, proc.stderr
    assert "f3.png" in proc.stderr and "aspect ratio" in proc.stderr
    anim = json.loads(out.read_text())
    assert anim["format"] == "rigfit.animation/1" and anim["fps"] == 30
    assert [f["frame"] for f in anim["frames"]] == [10, 11] and [f["source"] for f in anim["frames"]] == ["f1.png", "f2.png"]
    for f in anim["frames"]:
        q = f["bones"]["jaw"]["rotation_quaternion"]
        assert q[1] > 0.04, q  # the jaw opened (GT x = 0.156)
    img = cv2.imread(str(sheet))
    assert img.shape[1] == 3 * 256 and img.shape[0] == 2 * (256 + 20)


def test_fit_single_frame_to_fbx_with_expressiveness(targets, tmp_path):
    folder, frames = targets
    out = tmp_path / "anim.fbx"
    proc = rigfit("fit", folder, frames / "f1.png", "--out", out, "--workers", 1,
                  "--options", json.dumps({"budget": {"renders": 120}, "expressiveness": 0.0,
                                           "method_options": {"passes": 1, "min_step": 0.25}}))
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and out.stat().st_size > 1000


@pytest.mark.parametrize("args, words", [
    (["--method", "magic"], "magic"),
    (["--options", '{"smoothing": 2}'], "smoothing"),
    (["--options", '{"head_motion": "maybe"}'], "head_motion"),
])
def test_fit_refuses_bad_options(targets, tmp_path, args, words):
    folder, frames = targets
    proc = rigfit("fit", folder, frames / "f1.png", "--out", tmp_path / "a.json", *args, timeout=120)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rigfit: error:") and words in lines[0]
    assert not (tmp_path / "a.json").exists()


def test_fit_refuses_a_method_option_of_the_wrong_type(targets, tmp_path):
    """Checked when the method is built (after the pool starts: its log line may come first)."""
    folder, frames = targets
    proc = rigfit("fit", folder, frames / "f1.png", "--out", tmp_path / "a.json", "--method", "approximator",
                  "--options", '{"method_options": {"passes": "2"}}', timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("rigfit: error:")]
    assert errors == ["rigfit: error: method approximator: passes: input should be a valid integer, got '2'"]
    assert not (tmp_path / "a.json").exists()


def test_fit_refuses_unusable_frame_lists(targets, tmp_path):
    folder, _ = targets
    (tmp_path / "empty").mkdir()
    proc = rigfit("fit", folder, tmp_path / "empty", "--out", tmp_path / "a.json", timeout=120)
    assert proc.returncode == 1 and "holds no images" in proc.stderr
    proc = rigfit("fit", folder, tmp_path / "empty", "--out", tmp_path / "a.xyz", timeout=120)
    assert proc.returncode == 1 and ".json" in proc.stderr
