"""Smoke test of bench/render.py (behaviour, not speed): one small run on the kaiju rig prints a table row
per path with a positive renders/s and appends the same rows to --out."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "render.py"
KAIJU = REPO / "rigs" / "kaiju" / "kaiju-base.glb"


def test_render_bench_prints_a_row_per_path(tmp_path):
    out = tmp_path / "results.jsonl"
    cmd = [sys.executable, str(BENCH), "--rigs", "kaiju", "--n", "5", "--batch", "2", "--out", str(out)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=480, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/render.py ran past 480 s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"

    rows = {}
    for line in proc.stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 3 and cells[0] == "kaiju":
            rows[(cells[1], cells[2])] = cells
    paths = {(e, p) for e in ("RIGFIT_OFFSCREEN", "BLENDER_WORKBENCH") for p in ("in-process", "zmq")}
    assert set(rows) == paths, proc.stdout  # both image paths (--renderers auto,workbench), both ways
    header = next(line for line in proc.stdout.splitlines() if line.startswith("| rig |"))
    col = [c.strip() for c in header.strip().strip("|").split("|")].index("renders/s")
    for path, cells in rows.items():
        assert float(cells[col]) > 0, (path, cells)
    assert all("clean stop" in rows[(e, "zmq")][-1] for e, _ in paths), rows
    assert "posed MAD vs Workbench" in rows[("RIGFIT_OFFSCREEN", "in-process")][-1]
    assert "target >= 150" not in proc.stdout  # the target line is for the sample rig only

    written = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["rig"], r["engine"], r["path"]) for r in written] == [
        ("kaiju", e, p) for e in ("RIGFIT_OFFSCREEN", "BLENDER_WORKBENCH") for p in ("in-process", "zmq")]
    assert all(r["renders_per_s"] > 0 and r["controls"] > 0 and r["vertices"] > 0 for r in written)
