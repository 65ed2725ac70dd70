"""Smoke test of bench/drift.py (behaviour, not accuracy): the sample rig's damaged neutral frame is fitted for
two seeds, one JSONL row and one table row come out, with a drift per seed."""
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_drift_bench_prints_one_row_per_rig(tmp_path):
    out = tmp_path / "drift.jsonl"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "drift.py"), "--rigs", "sample", "--seeds", "2",
                           "--work", str(tmp_path), "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=900, env=dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert row["rig"] == "sample" and len(row["drift_px"]) == 2 and all(d >= 0 for d in row["drift_px"])
    table = proc.stdout.split("## damaged neutral drift")[1]
    (line,) = [ln for ln in table.splitlines() if ln.startswith("| sample")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == "degraded" and cells[2] == "2" and float(cells[3]) <= float(cells[4]) and int(cells[5]) in (0, 1, 2)
