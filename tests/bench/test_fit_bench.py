"""Smoke test of bench/fit.py (behaviour, not accuracy): `--quick --methods neutral,oracle` on the sample rig,
every target kind, prints one table in which the neutral pseudo-method scores ratio 1 and the oracle 0 (both
computed through the metric, not written in), writes the targets it made, and a rerun resumes (adds no rows)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "fit.py"


def _run(args, timeout=300):
    cmd = [sys.executable, str(BENCH), *map(str, args)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/fit.py ran past {timeout} s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    return proc.stdout


def _table(stdout):
    lines = [line for line in stdout.splitlines() if line.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in line.strip("|").split("|")))) for line in lines[2:]]


def test_quick_bench_neutral_is_one_and_oracle_zero(tmp_path):
    out, shots = tmp_path / "fit.jsonl", tmp_path / "targets"
    args = ["--quick", "--methods", "neutral,oracle", "--kinds", "clean,degraded,warped", "--out", out,
            "--work", tmp_path / "work", "--save-targets", shots]
    stdout = _run(args)
    assert '{"renders": 40, "seconds": 20}' in stdout  # the budget is stated
    rows = _table(stdout)
    seen = {(r["method"], r["kind"], r["set"]) for r in rows}
    assert seen == {(m, k, s) for m in ("neutral", "oracle") for k in ("clean", "degraded", "warped")
                    for s in ("hand", "random", "neutral")}, stdout
    for r in rows:
        if r["set"] == "neutral":  # the neutral GT: no ratios (undefined), no error for either pseudo-method
            assert r["n"] == "1" and r["n_ratio"] == "0" and r["r2d_mean"] == "-" and float(r["abs%_mean"]) == 0, r
            continue
        assert r["rig"] == "sample" and r["n"] == "2" and r["n_ratio"] == "2", r
        want = 1.0 if r["method"] == "neutral" else 0.0
        for col in ("r2d_mean", "r2d_worst", "r3d_mean", "r3d_worst"):
            assert float(r[col]) == pytest.approx(want, abs=1e-6), (col, r)
        assert (float(r["abs%_mean"]) > 0) == (r["method"] == "neutral"), r

    written = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(written) == 30
    assert {w["expression"] for w in written} == {"random0", "random1", "jaw_open", "smile", "neutral"}
    clean = cv2.imread(str(shots / "sample" / "jaw_open-clean.png"))
    for kind in ("degraded", "warped"):
        img = cv2.imread(str(shots / "sample" / f"jaw_open-{kind}.png"))
        assert img.shape == clean.shape and np.abs(img.astype(int) - clean).mean() > 1.0, kind

    again = _run(args[:-2])  # a rerun finds every key done: same table, no new rows
    assert _table(again) == rows
    assert len(out.read_text().splitlines()) == 30
