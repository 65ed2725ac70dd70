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
    table = proc.stdout.split("## rig zoo")[1].split("## each variant against its base")[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines() if line.startswith("| sample")]
    assert {r[1] for r in rows} == {"base", "units:0.1"}, table
    for rig, variant, method, kind, n, mean, worst, worse, medium, drift, s_frame in rows:
        assert method == "flow" and kind == "clean" and int(n) == 3
        assert 0 <= float(mean) <= float(worst) and worse.endswith("%") and float(s_frame) > 0
        assert float(drift) >= 0  # the neutral GT was fitted too
    assert (tmp_path / "rigs" / "sample-units_0.1.blend").is_file()
    paired = proc.stdout.split("## each variant against its base")[1]
    (row,) = [[c.strip() for c in line.strip("|").split("|")] for line in paired.splitlines()
              if line.startswith("| sample")]
    assert row[1] == "units:0.1" and row[2] == "flow" and int(row[3]) == 3, paired  # the three fits with a ratio, paired


def test_variants_are_set_against_their_base_frame_by_frame():
    sys.path.insert(0, str(REPO / "bench"))
    import zoo

    def row(variant, expression, seed, r2d, kind="clean"):
        return {"rig": f"kaiju/{variant}", "method": "flow", "kind": kind, "expression": expression, "seed": seed,
                "ratio2d": r2d}
    base = [row("base", e, s, 0.02 + 0.01 * i) for i, (e, s) in enumerate([("a", 0), ("b", 0), ("a", 1)])]
    rows = base + [row("same", r["expression"], r["seed"], r["ratio2d"]) for r in base]
    rows += [row("double", r["expression"], r["seed"], 2 * r["ratio2d"]) for r in base]
    rows += [row("double", "c", 0, 0.5), row("same", "neutral", 0, None),  # unpaired / without a ratio: left out
             {"rig": "kaiju/same", "method": "neutral", "kind": "clean", "expression": "a", "seed": 0, "ratio2d": 1}]
    table = {r[1]: r for r in ([c.strip() for c in line.strip("|").split("|")]
                               for line in zoo.against_base(rows).splitlines()[2:])}
    assert table.keys() == {"same", "double"}
    assert table["same"][2:9] == ["flow", "3", "0.030", "0.030", "+0%", "+0% .. +0%", "0.000"]
    assert table["double"][2:9] == ["flow", "3", "0.030", "0.060", "+100%", "+100% .. +100%", "0.030"]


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


def test_a_variant_is_given_its_base_rigs_ground_truths_row_by_row():
    import numpy as np

    sys.path.insert(0, str(REPO / "bench"))
    import targets

    class Space:  # what transferred_gts uses of a ControlSpace
        def __init__(self, names):
            self.names = names

        def neutral(self):
            return np.full((len(self.names), 6), 0.5)

        def to_pose(self, u):
            return {n: tuple(row) for n, row in zip(self.names, u)}

    base, variant = Space(["jaw", "lip", "brow"]), Space(["lip", "jaw", "bone_000"])
    u = base.neutral()
    u[0, 3], u[1, 1], u[2, 5] = 0.9, 0.1, 0.7
    keys = targets.GT("vrm_a", "shapekeys", "pose", None)
    (jaw, vrm) = targets.transferred_gts([targets.GT("jaw-medium", "region", "pose", u), keys], base, variant)
    assert vrm is keys and jaw.name == "jaw-medium" and jaw.set == "region"
    np.testing.assert_array_equal(jaw.u, [u[1], u[0], np.full(6, 0.5)])  # by name; a row only one has: neutral
    assert jaw.pose == variant.to_pose(jaw.u)
