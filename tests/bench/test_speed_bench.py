"""Smoke test of bench/speed.py (behaviour, not timing): three frames on the sample rig give one table row
with every column, one JSONL row whose breakdown parts and `other` add up to the frames' seconds."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "speed.py"


def test_three_frames_on_the_sample_rig(tmp_path):
    out = tmp_path / "speed.jsonl"
    cmd = [sys.executable, str(BENCH), "--rigs", "sample", "--frames", "3", "--segment", "2", "--random", "1",
           "--work", str(tmp_path / "work"), "--out", str(out)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/speed.py ran past 900 s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = [dict(zip(head, (c.strip() for c in line.strip("|").split("|")))) for line in lines[2:]]
    assert len(rows) == 1 and rows[0]["rig"] == "sample", proc.stdout
    for col in ("s/frame", "first_s", "render", "flow", "points", "jacobian", "solve", "loss", "other",
                "renders/frame"):
        assert float(rows[0][col]) >= (0 if col != "other" else -1e9), (col, rows)
    (row,) = [json.loads(line) for line in out.read_text().splitlines()]
    parts = sum(row["breakdown"].values()) + row["align"] + row["other"]
    assert abs(parts - row["s_frame_rest"]) < 1e-6
    assert row["breakdown"]["render"] > 0 and row["breakdown"]["flow"] > 0 and row["renders_frame"] >= 2
    assert row["renders_s_worker"] > 0 and row["ratio2d_mean"] is not None
