"""The offscreen image path: registration takes it where it agrees with Workbench, every frame of the
registration comes from it (neutral.png included), posed frames agree with Workbench's, and a registration
the offscreen draw cannot show renders with Workbench."""

import json
import shutil
import subprocess

from pathlib import Path

import pytest

from conftest import rigfit_cli, run_python, subprocess_env

HERE = Path(__file__).parent


def _compare(folder: Path, seed: int = 0, mode: str = "plain") -> dict:
    proc = run_python([str(HERE / "offscreen_script.py"), str(folder), str(seed), mode], timeout=300)
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("rig,mode", [("sample", "plain"), ("kaiju", "plain"), ("sample", "lean")])
def test_registration_takes_the_offscreen_path_and_its_frames_agree_with_workbench(registered, rig, mode):
    """Colour from the skin pattern (sample) and from an image texture (kaiju); lean: as a render worker
    draws (out-of-frame meshes hidden from the viewport depsgraph)."""
    folder = registered(rig)
    render = json.loads((folder / "registration.json").read_text())["render"]
    assert render["engine"] == "RIGFIT_OFFSCREEN", render
    assert render["offscreen_check"]["mad"] <= 1.5 and render["offscreen_check"]["share_over_16"] <= 0.01
    res = _compare(folder, mode=mode)
    assert res["offscreen_on"] and res["neutral_png_is_engine_frame"], res
    assert res["neutral_mad"] <= 1.5
    for row in res["posed"]:
        assert row["moved_px"] > 50, row  # the poses move the face ...
        assert row["mad"] <= 1.5 and row["moved_iou"] > 0.8, row  # ... and both paths show the same motion


def test_renderer_workbench_keeps_workbench(sample_rig_blend, tmp_path):
    out = tmp_path / "reg"
    proc = subprocess.run([str(rigfit_cli()), "register", str(sample_rig_blend), "--out", str(out),
                           "--renderer", "workbench"], capture_output=True, text=True, timeout=300,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout)["render_engine"] == "BLENDER_WORKBENCH"
    render = json.loads((out / "registration.json").read_text())["render"]
    assert render["engine"] == "BLENDER_WORKBENCH" and render.get("offscreen_check") is None
    res = _compare(out)
    assert not res["offscreen_on"] and res["neutral_png_is_workbench_frame"], res


def test_a_registration_the_offscreen_draw_cannot_show_renders_with_workbench(registered, tmp_path):
    folder = tmp_path / "reg"
    shutil.copytree(registered("sample"), folder)
    reg = json.loads((folder / "registration.json").read_text())
    reg["render"]["cavity"] = True  # Workbench's cavity shading: not drawn offscreen
    (folder / "registration.json").write_text(json.dumps(reg))
    res = _compare(folder)
    assert res["engine"] == "RIGFIT_OFFSCREEN" and not res["offscreen_on"], res
    assert res["neutral_mad"] == 0.0 and all(r["mad"] == 0.0 for r in res["posed"]), res


def test_bad_renderer_is_one_line(sample_rig_blend, tmp_path):
    proc = subprocess.run([str(rigfit_cli()), "register", str(sample_rig_blend), "--out", str(tmp_path / "r"),
                           "--renderer", "vulkan"], capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert proc.returncode != 0 and "--renderer" in proc.stderr and "Traceback" not in proc.stderr



def test_a_failed_draw_falls_back_to_workbench(registered):
    res = _compare(registered("sample"), mode="broken_draw")
    assert res["engine"] == "RIGFIT_OFFSCREEN" and not res["offscreen_on"], res
    assert res["neutral_mad"] == 0.0 and all(r["mad"] == 0.0 for r in res["posed"]), res
