"""Smoke test of bench/soak.py (behaviour, not endurance): 60 mixed requests from 4 clients against a real
`rigfit up`; the request and process tables are printed, every answer passes its check, the good jobs complete
each frame once, `rigfit up` stops cleanly, and --out holds the raw numbers (memory growth over so short a run
is not judged here)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "soak.py"

pytestmark = pytest.mark.timeout(600)


def test_a_short_soak_checks_every_answer_and_job(tmp_path, sample_rig_blend):
    out = tmp_path / "soak.json"
    try:
        proc = subprocess.run([sys.executable, str(BENCH), "--requests", "60", "--clients", "4", "--warmup", "20", "--out", str(out),
                               "--rig", str(sample_rig_blend)],
                              cwd=REPO, capture_output=True, text=True, timeout=540, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/soak.py ran past 540 s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode in (0, 1), f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    assert "### Requests: 60 of 60 planned" in proc.stdout, proc.stdout
    assert "### Processes of `rigfit up`" in proc.stdout, proc.stdout
    last = proc.stdout.rstrip().splitlines()[-1]
    # 60 requests are too few to judge memory growth (a process still warming up grows): that verdict is the
    # full soak's (docs/soak.md); here every other reason to fail counts
    reasons = [] if last == "soak: PASS" else last.removeprefix("soak: FAIL (").removesuffix(")").split("; ")
    assert all(r.startswith(("RSS of ", "fds of ")) for r in reasons), last
    assert (proc.returncode == 0) == (last == "soak: PASS"), (proc.returncode, last)
    report = json.loads(out.read_text())
    assert len(report["requests"]) == 60 and not any(r["problems"] for r in report["requests"])
    assert {p["role"] for p in report["processes"]} >= {"up", "api", "broker", "renderer", "trainer"}
    assert report["jobs"] and all(j["state"] == "completed" and not j["problems"] for j in report["jobs"])
