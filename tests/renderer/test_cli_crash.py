"""`rigfit register` when Blender itself crashes: the CLI runs Blender in a forked child (rigfit_api.supervise),
so a child killed by a signal is one error line naming the crash, and a killed CLI takes its child with it.
The crash is made real by sending SIGSEGV to the Blender child while it registers the sample rig."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

RIGFIT = Path(sys.executable).parent / "rigfit"


def _child_of(proc: subprocess.Popen, timeout: float = 30) -> psutil.Process:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = psutil.Process(proc.pid).children()
        if kids:
            return kids[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    pytest.fail("rigfit register started no child")


def _start(sample_rig_blend, tmp_path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIGFIT_")}
    return subprocess.Popen([str(RIGFIT), "register", str(sample_rig_blend), "--out", str(tmp_path / "reg")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_blender_crash_is_one_line(sample_rig_blend, tmp_path):
    proc = _start(sample_rig_blend, tmp_path)
    child = _child_of(proc)
    time.sleep(0.5)  # inside the registration (bpy imported)
    child.send_signal(signal.SIGSEGV)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rigfit: error: registration failed: the process crashed "
                                                   "(SIGSEGV)"), err
    assert str(tmp_path) not in err and "Traceback" not in err


def test_killing_the_cli_kills_blender(sample_rig_blend, tmp_path):
    """What the gateway's registrar does on register_timeout_s: kill the CLI; no Blender may stay behind."""
    proc = _start(sample_rig_blend, tmp_path)
    child = _child_of(proc)
    proc.kill()
    proc.communicate(timeout=30)
    child.wait(timeout=10)
    assert not child.is_running() or child.status() == psutil.STATUS_ZOMBIE
