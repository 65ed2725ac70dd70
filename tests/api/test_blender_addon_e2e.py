"""The Blender add-on end to end, against a real `rigfit up` (test_up_e2e's stack and client fixtures).

`rigfit client blender --out` builds the zip; a pip-bpy SUBPROCESS with throwaway user dirs
(BLENDER_USER_RESOURCES / _CONFIG / _SCRIPTS / _EXTENSIONS, all honoured by bpy 5.0) installs it as a stock
Blender would (the zip also passes Blender's own `extension validate`), imports kaiju, keys an action of its own, unpacks its texture to a file and runs send_rig (a zip then) (blender_addon_session.py `send`).
Frames are made from the neutral the server rendered for that rig (test_up_e2e.frames). A second session
on the saved .blend and the saved preferences runs fit_frames(wait=True) and import_animation from frame 7;
its keys must equal the server's JSON animation (values and frame numbers), and the earlier action stays.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, RIG_FILES, subprocess_env
from posed_frames import posed_frames
from test_up_e2e import RIGFIT, client, frames, stack  # noqa: F401 - fixtures reused, not copied

SESSION = Path(__file__).with_name("blender_addon_session.py")
START_AT = 7

pytestmark = pytest.mark.timeout(600)


def blender_env(tmp: Path, **extra: str) -> dict:
    env = {k: v for k, v in subprocess_env().items() if not k.startswith(("RIGFIT_", "BLENDER_USER_"))}
    env.pop("PYTHONPATH", None)  # the add-on must stand alone: no rigfit package on the path it needs
    for name in ("RESOURCES", "CONFIG", "SCRIPTS", "EXTENSIONS"):
        env[f"BLENDER_USER_{name}"] = str(tmp / "blender-user" / name.lower())
    env["HOME"] = str(tmp / "home")
    return {**env, **extra}


def session(env: dict, *args, timeout: float = 420) -> dict:
    report = Path(args[-1])
    proc = subprocess.run([sys.executable, str(SESSION), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=report.parent)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("zip")
    proc = subprocess.run([str(RIGFIT), "client", "blender", "--out", str(out)], capture_output=True, text=True,
                          timeout=60, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    path = Path(proc.stdout.strip())
    assert path.parent == out and path.is_file(), proc.stdout
    return path


def test_the_real_gateways_errors_are_one_line(stack, addon_zip):  # noqa: F811
    spec = importlib.util.spec_from_file_location("addon_http", REPO / "clients/blender/rigfit_blender/http_client.py")
    hc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hc)
    for key, route, code in (("rk_wrong", "/rigs/x", "unauthorized"), (stack.key, "/rigs/nope", "rig_not_found"),
                             (stack.key, "/jobs/nope/animation?format=xyz", "format_unknown")):
        with pytest.raises(hc.ApiError) as e:
            hc.Client(stack.url, key).json("GET", route)
        assert e.value.code == code and "\n" not in str(e.value) and "Traceback" not in str(e.value), str(e.value)
    assert hc.Client(stack.url.removesuffix("/api/v1"), stack.key).health()["status"] == "ok"


def test_the_zip_holds_the_manifest_and_the_package(addon_zip):
    names = zipfile.ZipFile(addon_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "http_client.py" in names, names
    sources = sorted(p.name for p in (REPO / "clients" / "blender" / "rigfit_blender").glob("*.py"))
    assert sorted(n for n in names if n.endswith(".py")) == sources
    bpy_dir = Path(importlib.util.find_spec("bpy").submodule_search_locations[0])  # found, not imported
    validator = next(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    proc = subprocess.run([sys.executable, str(validator), "validate", str(addon_zip)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0 and "FATAL" not in proc.stdout + proc.stderr, proc.stdout + proc.stderr


def test_client_blender_refuses_a_file_as_out(tmp_path):
    target = tmp_path / "file.txt"
    target.write_text("x")
    proc = subprocess.run([str(RIGFIT), "client", "blender", "--out", str(target)], capture_output=True,
                          text=True, timeout=60, env=subprocess_env())
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "not a folder" in proc.stderr, proc.stderr
    assert str(tmp_path) not in proc.stderr


@pytest.fixture(scope="module")
def sent(stack, client, addon_zip, tmp_path_factory):  # noqa: F811
    tmp = tmp_path_factory.mktemp("addon")
    env = blender_env(tmp, RIGFIT_URL=stack.url, RIGFIT_API_KEY=stack.key)
    report = session(env, "send", addon_zip, RIG_FILES["kaiju"], tmp / "sent.blend", tmp / "send.json")
    return tmp, report


def test_send_rig_registers_and_offers_the_neutral(stack, client, sent):  # noqa: F811
    tmp, report = sent
    assert report["rigfit_modules"] == [], "the add-on imported rigfit packages"
    rig = client.get(f"/rigs/{report['rig_id']}")
    assert rig.status_code == 200, rig.text
    reg = rig.json()["registration"]
    assert reg["rig"]["armature"] == report["armature"] and reg["head_bone"] == "Head", reg["head_bone"]
    assert report["neutral_size"] == reg["camera"]["resolution"] and report["neutral_packed"], report
    assert reg["render"]["color_type"] == "TEXTURE", reg["render"]  # the unpacked texture travelled in the zip
    assert not [w for w in reg["warnings"] if "color-palette" in w or "texture" in w.lower()], reg["warnings"]
    assert rig.json()["filename"] == "Armature.zip" and report["texture_path_kept"], (rig.json()["filename"], report)
    errors = report["errors"]
    for name, needle in (("no_rig_id", "send the armature first"), ("no_frames", "nowhere: no such file"),
                         ("bad_key", "check the API key")):
        assert needle in errors[name] and "\n" not in errors[name] and "Traceback" not in errors[name], errors
        assert str(tmp) not in errors[name], errors[name]  # no local path either
    blend = (tmp / "sent.blend").read_bytes()
    assert report["rig_id"].encode() in blend  # the rig id travels with the armature
    assert stack.key.encode() not in blend, "the API key was saved into the .blend"


def test_fit_and_import_key_the_servers_animation(stack, client, sent):  # noqa: F811
    tmp, report = sent
    folder = tmp / "frames"
    folder.mkdir()
    posed_frames(stack, client.get(f"/rigs/{report['rig_id']}").json(), folder)  # the jaw opens in frame 1
    env = blender_env(tmp)  # no RIGFIT_*: the preferences saved by the first session are used
    got = session(env, "fit", tmp / "sent.blend", folder, START_AT, tmp / "fitted.blend", tmp / "fit.json")
    assert got["enabled_from_saved_prefs"] and got["rigfit_modules"] == [], got
    assert got["preview_size"] and got["preview_size"][0] > got["preview_size"][1] > 0, got  # a side-by-side sheet
    job = client.get(f"/jobs/{got['job_id']}").json()
    assert job["state"] == "completed" and job["frames_done"] == 3, job
    anim = client.get(f"/jobs/{got['job_id']}/animation", params={"format": "json"}).json()
    assert got["assigned"] == f"rigfit {got['job_id']}" and got["fps"] == anim["fps"] == 24, got
    actions = got["actions"]
    assert "existing" in actions and actions["existing"]["fake_user"], list(actions)
    assert len(actions["existing"]["curves"]) == 3, actions["existing"]  # untouched: root location x, y, z
    curves = actions[got["assigned"]]["curves"]
    expected, frames_at = {}, [START_AT + f["frame"] - anim["start_frame"] for f in anim["frames"]]
    for bone in {b for f in anim["frames"] for b in f["bones"]}:
        for channel, width in (("location", 3), ("rotation_quaternion", 4)):
            for i in range(width):
                expected[f'OBArmature|pose.bones["{bone}"].{channel}|{i}'] = [
                    f["bones"][bone][channel][i] for f in anim["frames"]]
    assert set(curves) == set(expected), sorted(set(curves) ^ set(expected))[:6]
    for path, values in expected.items():
        keys = np.array(curves[path])
        assert keys[:, 0].tolist() == frames_at, (path, keys[:, 0])
        if "rotation_quaternion" in path:  # the add-on may flip a key's sign (the same rotation)
            continue
        assert np.allclose(keys[:, 1], values, atol=1e-6), (path, keys[:, 1], values)
    for bone in {b for f in anim["frames"] for b in f["bones"]}:
        for n, f in enumerate(anim["frames"]):
            q = np.array([curves[f'OBArmature|pose.bones["{bone}"].rotation_quaternion|{i}'][n][1] for i in range(4)])
            want = np.array(f["bones"][bone]["rotation_quaternion"], float)
            want /= np.linalg.norm(want)
            assert np.allclose(q, want, atol=1e-6) or np.allclose(q, -want, atol=1e-6), (bone, n, q, want)
    bg = got["background"]
    assert bg["job_id"] != got["job_id"] and bg["progress"]["state"] == "completed", bg
    assert bg["progress"]["frames_done"] == 3 and "completed" in bg["message"], bg
    assert bg["returned_s"] < bg["total_s"] / 4, bg  # the operator returned long before the job ended (no wait)
    print(f"fit_frames(wait=False) returned in {bg['returned_s']:.2f} s; the job ended {bg['total_s']:.1f} s after")
    failed = got["background_error"]  # a worker thread's failure: the server's one line, shown as an error
    assert failed.startswith("True: ") and "check the API key" in failed and "\n" not in failed, failed
    assert "could not be loaded" in got["broken_png"] and "/" not in got["broken_png"], got["broken_png"]
    panel = got["panel"]
    assert not panel["problems"], panel["problems"]
    texts = [entry[1] for entry in panel["log"] if entry[0] == "label"]
    assert any(t.startswith("rig ") and report["rig_id"] in t for t in texts), texts
    assert any(t.startswith(bg["job_id"][:8]) and "completed 3/3" in t for t in texts), texts
    assert any(t.startswith("latest preview") for t in texts) and any(  # the latest preview is shown
        e[0] == "template_icon" for e in panel["log"]), panel["log"]
    assert {"rigfit.send_rig", "rigfit.fit_frames", "rigfit.import_animation"} <= {
        e[1] for e in panel["log"] if e[0] == "operator"}, panel["log"]
    moved = [p for p, v in expected.items() if np.ptp(v) > 1e-5]
    assert moved, "every channel is constant over the three frames: the comparison would prove little"
