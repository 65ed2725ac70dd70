"""The hostile corpus (tests/fixtures/make_hostile_inputs.py) through BOTH the real `rigfit` CLI and the gateway
(FastAPI's TestClient, real `rigfit register` subprocesses). Refusals are one line (CLI) / a 4xx JSON error
(HTTP) without a traceback or a server path; nothing is written outside --out / the data directory's own
folders; the gateway stays healthy after every case. The sample rig is registered once (through HTTP) and its
registration folder is the CLI's REG for the frame and field cases. The cases: hostile_cases.py."""

from __future__ import annotations

import json
import shutil
import signal
import sys

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import FIXTURES, run_python
from hostile_cases import (ALL, FIELD_CASES, FRAME_CASES, RIG_REFUSALS, CliRun, animation, assert_cli_refusal,
                           assert_http_refusal, assert_no_leak, server_roots)
from rigfit_api import registrar
from rigfit_api.main import create_app
from rigfit_api.settings import Settings

sys.path.insert(0, str(FIXTURES))
import make_hostile_inputs  # noqa: E402

API = "/api/v1"
FIT_FAST = ("--workers", "1", "--options", '{"budget": {"renders": 4}}')


@pytest.fixture(scope="module")
def env(tmp_path_factory, sample_rig_blend):
    root = tmp_path_factory.mktemp("hostile")
    data = root / "data"
    app = create_app(Settings(data=data, database=None, broker=None, max_frames=20, max_upload_mb=32,
                              retention_days=30, register_timeout_s=300))
    client = TestClient(app, raise_server_exceptions=False)
    key = app.state.store.create_key("mallory")
    with open(sample_rig_blend, "rb") as f:
        resp = client.post(f"{API}/rigs", headers={"X-API-Key": key}, files={"file": ("sample.blend", f)})
    assert resp.status_code == 201, resp.text
    rig = resp.json()
    reg = root / "reg"  # the CLI's copy of the registration (read-only for the cases)
    shutil.copytree(data / "rigs" / rig["id"] / "reg", reg)
    files = make_hostile_inputs.rig_cases(root / "corpus" / "rigs")
    files |= make_hostile_inputs.frame_cases(root / "corpus" / "frames", reg / "neutral.png")
    run_python([FIXTURES / "make_hostile_inputs.py", "--out", root / "corpus", "--blender"], timeout=240)
    files |= {p.name: p for p in (root / "corpus" / "rigs").iterdir()}
    return {"client": client, "key": key, "rig": rig, "reg": reg, "data": data, "files": files,
            "outside": root / "corpus" / "outside", "roots": server_roots(root, data)}


def H(env) -> dict:
    return {"X-API-Key": env["key"]}


def post_job(env, path, **fields):
    with open(path, "rb") as f:
        return env["client"].post(f"{API}/jobs", headers=H(env), data={"rig_id": env["rig"]["id"], **fields},
                                  files=[("frames", (path.name, f.read()))])


def dirs(env, what: str) -> set[str]:
    return {p.name for p in (env["data"] / what).iterdir()}


@pytest.fixture
def healthy(env):
    """Every case leaves the gateway answering and DATA/tmp empty."""
    yield
    assert env["client"].get("/health").json()["status"] == "ok"
    assert list((env["data"] / "tmp").iterdir()) == []


def test_the_corpus_covers_every_case(env):
    assert {c.name for c in RIG_REFUSALS + FRAME_CASES} <= set(env["files"])
    assert len({c.name for c in ALL}) == len(ALL)


# -- rigs ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", RIG_REFUSALS, ids=lambda c: c.name)
def test_rig_refused_over_http(case, env, healthy):
    before = dirs(env, "rigs")
    with open(env["files"][case.name], "rb") as f:
        resp = env["client"].post(f"{API}/rigs", headers=H(env), files={"file": (case.name, f)})
    assert_http_refusal(resp, case, env["roots"])
    assert dirs(env, "rigs") == before  # nothing half-created


@pytest.mark.parametrize("case", RIG_REFUSALS, ids=lambda c: c.name)
def test_rig_refused_by_the_cli(case, env, tmp_path):
    run = CliRun(tmp_path)
    proc = run.run("register", run.add(env["files"][case.name]), "--out", run.out / "reg")
    assert_cli_refusal(proc, case.needles, env["roots"] + [str(tmp_path)])
    assert not (run.out / "reg" / "registration.json").exists()


def _register_both(env, src, tmp_path):
    """POST /rigs and `rigfit register` of `src`: (registration warnings over HTTP, CLI warning lines, CLI reg)."""
    with open(src, "rb") as f:
        resp = env["client"].post(f"{API}/rigs", headers=H(env), files={"file": (src.name, f)})
    assert resp.status_code == 201, resp.text
    run = CliRun(tmp_path)
    proc = run.run("register", run.add(src), "--out", run.out / "reg")
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert all(ln.startswith("rigfit: warning: ") for ln in lines), proc.stderr[-2000:]
    assert_no_leak(resp.text + proc.stderr, env["roots"] + [str(tmp_path)])
    return resp.json()["registration"]["warnings"], lines, run.out / "reg"


@pytest.mark.parametrize("name", ["abs_texture.fbx", "abs_texture.blend"])
def test_textures_outside_the_folder_are_not_read(name, env, tmp_path, healthy):
    """The rig names outside/secret_texture.png by absolute path: it registers, the texture's bytes are in
    neither scene.blend, and the warnings name the file, never a folder (both ways)."""
    warnings, lines, reg = _register_both(env, env["files"][name], tmp_path)
    for said in (warnings, lines):
        assert any("secret_texture.png" in w for w in said), said
    secret = (env["outside"] / "secret_texture.png").read_bytes()
    rig_id = next(r["id"] for r in env["client"].get(f"{API}/rigs?limit=100", headers=H(env)).json()["items"]
                  if r["filename"] == name)
    for scene in (reg / "scene.blend", env["data"] / "rigs" / rig_id / "reg" / "scene.blend"):
        assert secret not in scene.read_bytes(), f"{name}: the outside texture was packed into {scene.name}"


def test_a_data_uri_buffer_is_fine(env, tmp_path, healthy):
    warnings, _lines, reg = _register_both(env, env["files"]["uri_data.gltf"], tmp_path)
    assert (reg / "registration.json").is_file()
    assert not any("uri" in w.lower() for w in warnings), warnings


def test_a_crashing_registration_child_is_one_line(env, tmp_path, monkeypatch, healthy):
    """A child killed by a signal (Blender crashing) is named as a crash: no exit code riddle, no path."""
    crash = tmp_path / "crash.py"
    crash.write_text(f"#!{sys.executable}\nimport os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n")
    crash.chmod(0o755)
    monkeypatch.setattr(registrar, "rigfit_executable", lambda: str(crash))
    resp = env["client"].post(f"{API}/rigs", headers=H(env), files={"file": ("crashy.glb", b"glTF-crash-test")})
    assert resp.status_code == 422, resp.text
    msg = resp.json()["error"]["message"]
    assert "crashed (SIGSEGV)" in msg and "exit -11" not in msg and str(tmp_path) not in msg, msg
    assert_no_leak(resp.text, env["roots"])
    assert signal.SIGSEGV == 11


def test_a_registration_program_that_cannot_start_names_no_path(env, tmp_path, monkeypatch, healthy):
    missing = tmp_path / "nowhere" / "rigfit"
    monkeypatch.setattr(registrar, "rigfit_executable", lambda: str(missing))
    resp = env["client"].post(f"{API}/rigs", headers=H(env), files={"file": ("any.glb", b"glTF-no-child")})
    assert resp.status_code == 503 and resp.json()["error"]["code"] == "registrar_unavailable", resp.text
    assert str(tmp_path) not in resp.text and "nowhere" not in resp.text, resp.text
    assert_no_leak(resp.text, env["roots"])


# -- frames -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", FRAME_CASES, ids=lambda c: c.name)
def test_frames_over_http(case, env, healthy):
    before = dirs(env, "jobs")
    resp = post_job(env, env["files"][case.name])
    if case.refuse:
        assert_http_refusal(resp, case, env["roots"])
        assert dirs(env, "jobs") == before
        return
    assert resp.status_code == 202, resp.text
    job = resp.json()
    folder = env["data"] / "jobs" / job["id"]
    frames = sorted(folder.glob("frames/*.png"))
    assert len(frames) == job["frames_total"] > 0
    assert all(cv2.imread(str(p)).shape == (256, 256, 3) for p in frames)
    info = json.loads((folder / "job.json").read_text())
    neutral = cv2.imread(str(env["reg"] / "neutral.png")).astype(int)
    if case.name == "animated.gif":  # every frame, fps from the frames' own durations (40, 40, 70 ms)
        assert job["frames_total"] == 3 and info["fps"] == pytest.approx(20.0)
    elif case.name == "exif_rotated.jpg":  # turned as its EXIF orientation says: the neutral frame again
        assert np.abs(cv2.imread(str(frames[0])).astype(int) - neutral).mean() < 3
    elif case.name == "growing.mkv":
        assert job["frames_total"] == 4
    elif case.name == "casefold.zip":  # colliding names stay distinct frames (each unpacked in its own folder)
        assert job["frames_total"] == 4


@pytest.mark.parametrize("case", [c for c in FRAME_CASES if c.cli], ids=lambda c: c.name)
def test_frames_through_the_cli(case, env, tmp_path):
    run = CliRun(tmp_path)
    out = run.out / "anim.json"
    proc = run.run("fit", env["reg"], run.add(env["files"][case.name]), "--out", out, *FIT_FAST)
    if case.refuse:
        assert_cli_refusal(proc, case.needles, env["roots"] + [str(tmp_path)])
        assert not out.exists()
        return
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_no_leak(proc.stderr, env["roots"] + [str(tmp_path)])
    doc = animation(out)
    if case.name == "animated.gif":
        assert [f["source"] for f in doc["frames"]] == [f"animated.gif#{n}" for n in range(3)]
        assert doc["fps"] == pytest.approx(20.0)
    elif case.name == "growing.mkv":
        assert len(doc["frames"]) == 4
    elif case.name == "exif_rotated.jpg":  # the neutral frame, turned upright: fitted as (nearly) neutral
        assert len(doc["frames"]) == 1 and doc["frames"][0]["loss"] < 0.01


# -- form fields and flags ----------------------------------------------------------------------------------

@pytest.mark.parametrize("case", FIELD_CASES, ids=lambda c: c.name)
def test_field_refused_over_http(case, env, healthy):
    before = dirs(env, "jobs")
    resp = post_job(env, env["reg"] / "neutral.png", **case.http_fields)
    assert_http_refusal(resp, case, env["roots"])
    assert dirs(env, "jobs") == before


@pytest.mark.parametrize("case", FIELD_CASES, ids=lambda c: c.name)
def test_flag_refused_by_the_cli(case, env, tmp_path):
    run = CliRun(tmp_path)
    proc = run.run("fit", env["reg"], run.add(env["reg"] / "neutral.png"), "--out", run.out / "a.json",
                   *case.cli_args)
    assert_cli_refusal(proc, case.needles, env["roots"] + [str(tmp_path)])


def test_a_video_rate_out_of_range_is_overridden_by_fps(env, tmp_path, healthy):
    """fast_rate.mp4 runs at 2000 fps: refused alone (above), fitted at the fps given beside it."""
    resp = post_job(env, env["files"]["fast_rate.mp4"], fps="25")
    assert resp.status_code == 202, resp.text
    assert json.loads((env["data"] / "jobs" / resp.json()["id"] / "job.json").read_text())["fps"] == 25.0
    run = CliRun(tmp_path)
    out = run.out / "anim.json"
    proc = run.run("fit", env["reg"], run.add(env["files"]["fast_rate.mp4"]), "--out", out, "--fps", "25", *FIT_FAST)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert animation(out)["fps"] == 25.0 and len(animation(out)["frames"]) == 3
