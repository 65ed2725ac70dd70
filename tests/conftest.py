"""Shared pytest fixtures for rigfit tests.

Fixture .blend files are built by the generator scripts in tests/fixtures/ (run by path, in a
subprocess with the same interpreter, so bpy state never leaks into the test process).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
EXTRA_PYTHONPATH = [REPO / "services" / "renderer", REPO / "proto"]


def subprocess_env() -> dict:
    """os.environ with services/renderer and proto ADDED to PYTHONPATH (not replacing it)."""
    env = dict(os.environ)
    parts = [str(p) for p in EXTRA_PYTHONPATH]
    if env.get("PYTHONPATH"):
        parts.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(parts)
    return env


def run_python(args, timeout: float, cwd=REPO) -> subprocess.CompletedProcess:
    """Run ``sys.executable *args``; fail the test with the output tail if it fails or times out."""
    cmd = [sys.executable, *map(str, args)]
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=subprocess_env(), capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"")[-4000:] if isinstance(e.stdout, bytes) else (e.stdout or "")[-4000:]
        pytest.fail(f"timed out after {timeout} s: {cmd}\n{out}")
    if proc.returncode != 0:
        pytest.fail(f"exit {proc.returncode}: {cmd}\n--- stdout ---\n{proc.stdout[-4000:]}"
                    f"\n--- stderr ---\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="session")
def rigify_blend(tmp_path_factory) -> Path:
    """A generated Rigify human rig ("rig", 706 bones) with a bone-heat skinned "Head" mesh.

    Built once per session (about 8-10 s on 2 cores). Treat it as read-only.
    """
    out = tmp_path_factory.mktemp("rigify") / "rigify_rig.blend"
    run_python([FIXTURES / "make_rigify_rig.py", "--out", out], timeout=300)
    assert out.is_file()
    return out


@pytest.fixture
def canary_blend(tmp_path) -> tuple[Path, Path]:
    """(blend_path, marker_path): a small valid rig whose embedded Python (registered text block
    "canary.py" and a scripted driver) appends to marker_path if it ever runs.

    Function-scoped on purpose (a build takes under a second): every test gets a fresh marker path
    that is guaranteed not to exist yet, so one test running the canary cannot fool another.
    """
    out = tmp_path / "canary.blend"
    marker = tmp_path / "canary_marker.txt"
    run_python([FIXTURES / "make_canary_blend.py", "--out", out, "--marker", marker], timeout=120)
    assert out.is_file()
    assert not marker.exists(), "the canary ran while it was being built"
    return out, marker


SHARED_RIGS = REPO.parent / "shared" / "rigs"
RIG_FILES = {
    "kaiju": SHARED_RIGS / "kaiju" / "kaiju-base.glb",
    "godette": SHARED_RIGS / "godette" / "Godette_vrm_v4.vrm",
}


def rigfit_cli() -> Path:
    """The installed `rigfit` command of this interpreter's environment."""
    return Path(sys.executable).parent / "rigfit"


@pytest.fixture(scope="session")
def sample_rig_blend(tmp_path_factory) -> Path:
    """The generated sample rig: the one setup made (var/sample), else built now."""
    made = REPO / "var" / "sample" / "sample_rig.blend"
    if made.is_file():
        return made
    out = tmp_path_factory.mktemp("sample") / "sample_rig.blend"
    run_python(["-m", "rigfit_renderer.sample_rig", "--out", out], timeout=300)
    return out


@pytest.fixture(scope="session")
def registered(request, tmp_path_factory):
    """`registered(name)` -> registration folder of "sample", "kaiju", "godette" or "rigify", made once."""
    files = dict(RIG_FILES)
    done: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in done:
            if name in ("sample", "rigify"):
                files[name] = request.getfixturevalue(f"{name}_blend" if name == "rigify" else "sample_rig_blend")
            out = tmp_path_factory.mktemp(f"reg-{name}")
            proc = subprocess.run([str(rigfit_cli()), "register", str(files[name]), "--out", str(out)],
                                  capture_output=True, text=True, timeout=300, env=subprocess_env())
            if proc.returncode != 0:
                pytest.fail(f"register {name} failed: {proc.stderr[-3000:]}")
            done[name] = out
        return done[name]

    return get
