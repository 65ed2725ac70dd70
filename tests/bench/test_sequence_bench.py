"""Smoke test of bench/sequence.py (behaviour, not accuracy): a short clean performance on the sample rig goes
through fit_frames and the metric; one table row, one JSONL row per frame, the first frame (neutral) counts by
absolute error only, and the fits beat leaving the face neutral."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "sequence.py"


def test_short_sequence_on_the_sample_rig(tmp_path):
    out = tmp_path / "seq.jsonl"
    cmd = [sys.executable, str(BENCH), "--rigs", "sample", "--kinds", "clean", "--frames", "6", "--segment", "3",
           "--random", "2", "--work", str(tmp_path / "work"), "--out", str(out)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/sequence.py ran past 600 s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = [dict(zip(head, (c.strip() for c in line.strip("|").split("|")))) for line in lines[2:]]
    assert len(rows) == 1 and rows[0]["rig"] == "sample" and rows[0]["kind"] == "clean", proc.stdout
    assert rows[0]["frames"] == "6" and rows[0]["n_ratio"] == "5", rows  # frame 0 is the neutral keyframe
    assert float(rows[0]["renders/frame"]) >= 1 and float(rows[0]["s/frame"]) > 0
    written = [json.loads(line) for line in out.read_text().splitlines()]
    assert [w["frame"] for w in written] == list(range(6))
    assert written[0]["ratio2d"] is None and written[0]["abs3d_pct"] < 0.05  # neutral in, neutral out
    r2d = [w["ratio2d"] for w in written[1:]]
    assert all(r is not None and r >= 0 for r in r2d) and sum(r2d) / len(r2d) < 0.7, r2d
