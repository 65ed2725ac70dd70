"""Smoke test of bench/zoo.py --quick (behaviour, not accuracy): the sample rig and its units variant are made,
registered and fitted, and one table names both with the default method and its numbers."""
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_quick_zoo_prints_one_row_per_variant(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "zoo.py"), "--quick", "--work", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=900, env=dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = proc.stdout.split("## rig zoo")[1]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines() if line.startswith("| sample")]
    assert {r[1] for r in rows} == {"base", "units:0.1"}, table
    for rig, variant, method, kind, n, mean, worst, worse, medium, drift, s_frame in rows:
        assert method == "flow" and kind == "clean" and int(n) == 3
        assert 0 <= float(mean) <= float(worst) and worse.endswith("%") and float(s_frame) > 0
        assert float(drift) >= 0  # the neutral GT was fitted too
    assert (tmp_path / "rigs" / "sample-units_0.1.blend").is_file()


def test_generated_rigify_base_rig_is_made_once_and_fitted_with_flow(tmp_path):
    sys.path.insert(0, str(REPO / "bench"))
    import zoo

    first = zoo.base_file("rigify", tmp_path)
    assert first == tmp_path / "rigs" / "rigify.blend" and first.stat().st_size > 1_000_000
    stamp = first.stat().st_mtime_ns
    assert zoo.base_file("rigify", tmp_path).stat().st_mtime_ns == stamp  # cached, not made again
    reg = tmp_path / "reg"
    reg.mkdir()
    for rig_model, method in (({"exact": False, "max_error": 0.1, "kind": "quadratic"}, "flow"),
                              ({"exact": False, "max_error": 0.1}, "approximator")):
        (reg / "registration.json").write_text(__import__("json").dumps({"rig_model": rig_model}))
        assert zoo.default_method(reg) == method
