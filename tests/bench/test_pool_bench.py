"""Smoke test of bench/pool.py (behaviour, not speed): `--quick` prints the three tables (real workers, broker
overhead with fake workers, re-send after a worker's death) with positive numbers and appends JSON rows."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench" / "pool.py"
SAMPLE = REPO / "var" / "sample" / "sample_rig.blend"


def tables(stdout: str) -> dict[str, list[dict[str, str]]]:
    """{"1": rows, ...}: each markdown table after a '### N.' heading, rows as {column: cell}."""
    found, part, lines = {}, None, stdout.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("### "):
            part = line[4:].split(".")[0]
        elif part and line.startswith("| ") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            header = [c.strip() for c in line.strip().strip("|").split("|")]
            rows = []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                rows.append(dict(zip(header, (c.strip() for c in row.strip().strip("|").split("|")))))
            found[part], part = rows, None
    return found


def positive(row: dict, column: str) -> float:
    value = float(row[column])
    assert value > 0, (column, row)
    return value


@pytest.mark.skipif(not SAMPLE.is_file(), reason=f"{SAMPLE} is missing: run `bash scripts/install.sh`")
def test_pool_bench_quick_prints_three_tables(tmp_path):
    out = tmp_path / "results.jsonl"
    cmd = [sys.executable, str(BENCH), "--quick", "--out", str(out)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"bench/pool.py --quick ran past 300 s\n{e.stdout}\n{e.stderr}")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    got = tables(proc.stdout)
    assert set(got) == {"1", "2", "3"}, proc.stdout

    real = {r["workers"]: r for r in got["1"]}
    assert set(real) == {"1", "2"}, got["1"]
    for r in real.values():
        for column in ("renders/s", "batches/s", "p50 ms/batch", "p95 ms/batch"):
            positive(r, column)
        assert r["met"] in ("MET", "NOT MET")

    fake = got["2"]
    baseline = [r for r in fake if "direct" in r["client"]]
    assert len(baseline) == 1 and positive(baseline[0], "p50 RTT ms")
    for n in ("8", "16", "32"):
        rows = {r["client"]: r for r in fake if r["fake workers"] == n}
        assert set(rows) == {"raw", "raw (pre-encoded)", "RenderPool"}, fake
        positive(rows["raw"], "p50 RTT ms")
        float(rows["raw"]["broker added p50 ms"])  # a number (may be near 0)
        for client in ("raw (pre-encoded)", "RenderPool"):
            positive(rows[client], "batches/s")
            positive(rows[client], "broker CPU %")
        assert all(r["met"] in ("MET", "NOT MET") for r in rows.values())

    resend = {r["statistic"]: r for r in got["3"]}
    assert set(resend) == {"min", "median", "max"}, got["3"]
    for r in resend.values():
        assert positive(r, "kill -> reply s") > positive(r, "kill -> re-sent start s")
    assert float(resend["min"]["kill -> re-sent start s"]) <= float(resend["max"]["kill -> re-sent start s"])

    written = [json.loads(line) for line in out.read_text().splitlines()]
    assert {r["part"] for r in written} == {1, 2, 3}
    assert all(r["renders_per_s"] > 0 for r in written if r["part"] == 1)
    assert [len(r["runs"]) for r in written if r["part"] == 3] == [2]
