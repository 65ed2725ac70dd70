#!/usr/bin/env python3
"""The rig zoo (not a test): every bundled rig and generated variants of it, fitted with the default method.

    .venv/bin/python bench/zoo.py [--quick] [--rigs sample,kaiju,...] [--variants base,units:0.01,...]
        [--kinds clean,degraded,warped] [--random N] [--seeds 0,1,2] [--work var/zoo] [--out var/zoo/fit.jsonl]

Rigs: the sample rig, every rig of rigs/ (README there) and `rigify`, a Rigify control rig with its face generated
from Blender's human metarig (tests/fixtures/make_rigify_rig.py --face, made once under WORK/rigs). Variants (rigfit_renderer.variants, made once under
WORK/rigs): `base` (the file as it is) and each variant of VARIANTS that applies to the rig (`no_textures` only
where it has image textures, `jaw_children` only where a bone is named like a jaw). Per rig x variant: the
registration, ground truths and targets of bench/targets.py (base: every set but uniform random poses, which
--random adds: hand-made expressions, one region at a time at three sizes, VRM presets, the neutral frame; kinds
clean, degraded, warped; a variant: the medium-size region GTs and the neutral frame, clean and degraded), and
the fits of bench/fit.py (one embedded pool) with the rig's default method (`flow` when the registration's rig
model is exact or approximate, else `approximator`) and the `neutral` pseudo-method, from the neutral pose, with the default
budget of bench/fit.py; head motion on, as `rigfit fit`'s defaults (`--no-head-motion`: the face alone, as a rig
without a head row is fitted; `--head-amount 0`: GTs of the face alone, fitted with the head row; use a separate
--out). Rows go to --out (JSONL, resumable,
bench/fit.py's format; rig names are `rig/variant`). The table: rig x variant x kind: frames, ratio2d mean and
worst, the share of frames worse than neutral (ratio2d > 1), the mean ratio2d of the medium region GTs (what
base and variants share), the drift of the neutral frame (mean px at face vertices: what a fit adds to a frame
with no expression, the mean over the seeds), s/frame; a variant whose registration fails is a row with its
one-line error. --seeds S,...: every fit at each damage and head-motion seed (bench/fit.py --seed). A second
table sets each variant against its base on the frames both fitted (kind, GT, seed), with a bootstrap
interval over those frames: one GT at one seed is not a comparison (docs/zoo.md).
--quick (CI smoke): the sample rig, variants base and units:0.1, clean targets, 2 expressions + 1 random.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit as bench_fit  # noqa: E402  (bench/fit.py)
import targets  # noqa: E402  (bench/targets.py)

REPO = targets.REPO
BASE_RIGS = {"sample": targets.RIGS["sample"], "kaiju": REPO / "rigs/kaiju/kaiju-base.glb",
             "godette": REPO / "rigs/godette/Godette_vrm_v4.vrm",
             "rocketbox_f01": REPO / "rigs/rocketbox_f01/Female_Adult_01_facial.fbx",
             "sumerian_alien": REPO / "rigs/sumerian_alien/alien.gltf",
             "sumerian_cristine": REPO / "rigs/sumerian_cristine/cristine.gltf",
             "rigify": None}  # generated (base_file): tests/fixtures/make_rigify_rig.py under WORK/rigs
VARIANTS = ("base", "units:0.01", "units:0.1", "units:100", "applied:0.1", "rotated", "parent_empty", "posed",
            "jaw_children", "no_head_name", "no_textures", "preserve_volume", "subdivision",
            "bone_parented", "eye_shell", "fbx", "gltf")
BUNDLED = {k: v for k, v in BASE_RIGS.items() if v is not None}  # the base rigs that are files in the repo
TEXTURED = {"godette", "sumerian_alien", "sumerian_cristine"}
GENERATED = {"rigify": [REPO / "tests/fixtures/make_rigify_rig.py", "--face"]}  # rigs made from Blender's metarigs
NO_JAW = {"kaiju", "godette"}  # rigs left out of jaw_children: kaiju's jaw (`Chin`) hangs below `Nose`, not the
# head; godette has no jaw bone (its mouth is shape keys)


def base_file(rig: str, work: Path) -> Path:
    """The base rig file: BASE_RIGS, or for a generated rig its file made once under WORK/rigs."""
    if rig not in GENERATED:
        return BASE_RIGS[rig]
    out = work / "rigs" / f"{rig}.blend"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run([sys.executable, *map(str, GENERATED[rig]), "--out", str(out)], capture_output=True,
                              text=True, timeout=600)
        if proc.returncode != 0 or not out.is_file():
            lines = [ln for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
            raise RuntimeError(f"{rig} could not be generated: {lines[-1] if lines else proc.returncode}")
    return out


def variant_file(rig: str, variant: str, work: Path) -> Path:
    """The rig file of `variant` (made once, under WORK/rigs)."""
    if variant == "base":
        return base_file(rig, work)
    suffix = {"fbx": ".fbx", "gltf": ".glb"}.get(variant, ".blend")
    out = work / "rigs" / f"{rig}-{variant.replace(':', '_')}{suffix}"
    if not out.is_file():
        proc = subprocess.run([sys.executable, "-m", "rigfit_renderer.variants", str(base_file(rig, work)), variant,
                               str(out)],
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0 or not out.is_file():
            lines = [ln for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
            raise RuntimeError(f"variant {variant} of {rig} could not be made: {lines[-1] if lines else proc.returncode}")
    return out


RIGID_PARTS = {"sample"}  # rigs with a mesh weighted wholly to one bone (its eyeballs): bone_parented, eye_shell


def applies(rig: str, variant: str) -> bool:
    return not ((variant == "no_textures" and rig not in TEXTURED) or (variant == "jaw_children" and rig in NO_JAW)
                or (variant in ("bone_parented", "eye_shell") and rig not in RIGID_PARTS))


def default_method(reg_dir: Path) -> str:
    reg = json.loads((reg_dir / "registration.json").read_text())
    from rigfit_proto.job import resolve_method

    return resolve_method(None, reg)


def summary(rows: list[dict], errors: dict[str, str]) -> str:
    head = ["rig", "variant", "method", "kind", "n", "r2d_mean", "r2d_worst", "worse_than_neutral", "r2d_medium",
            "neutral_drift_px", "s/frame"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["method"] != "neutral" and "error" not in r:
            rig, _, variant = r["rig"].partition("/")
            groups.setdefault((rig, variant, r["method"], r["kind"]), []).append(r)
    lines = []
    for (rig, variant, method, kind), rs in sorted(groups.items()):
        r2 = np.array([r["ratio2d"] for r in rs if r.get("ratio2d") is not None])
        drift = [r["abs2d_px"] for r in rs if r["expression"] == "neutral" and r.get("abs2d_px") is not None]
        medium = [r["ratio2d"] for r in rs if r["expression"].endswith("-medium") and r.get("ratio2d") is not None]
        lines.append([rig, variant, method, kind, str(len(r2)), f"{r2.mean():.3f}" if len(r2) else "-",
                      f"{r2.max():.3f}" if len(r2) else "-", f"{(r2 > 1).mean():.0%}" if len(r2) else "-",
                      f"{np.mean(medium):.3f}" if medium else "-", f"{np.mean(drift):.2f}" if drift else "-",
                      f"{np.mean([r['seconds'] for r in rs]):.2f}"])
    for name, err in sorted(errors.items()):
        rig, _, variant = name.partition("/")
        lines.append([rig, variant, "-", "-", "0", "-", "-", "-", "-", "-", f"FAILED: {err[:120]}"])
    return _table(head, lines)


def _table(head: list[str], lines: list[list[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


def against_base(rows: list[dict], n_boot: int = 4000) -> str:
    """Each variant against its base rig on the frames both fitted with a ratio (same kind, GT and seed): the two
    means, the variant's relative to the base's, a 90% bootstrap interval of it (frames resampled in pairs),
    the mean absolute difference per frame, and the worst frame of each."""
    fits: dict[tuple[str, str, str], dict[tuple, float]] = {}
    for r in rows:
        if r["method"] != "neutral" and "error" not in r and r.get("ratio2d") is not None:
            rig, _, variant = r["rig"].partition("/")
            fits.setdefault((rig, variant, r["method"]), {})[r["kind"], r["expression"], int(r["seed"])] = r["ratio2d"]
    head = ["rig", "variant", "method", "frames", "base_mean", "variant_mean", "relative", "90% interval",
            "mean_abs_diff",
            "worst base / variant"]
    lines = []
    for (rig, variant, method), fit in sorted(fits.items()):
        base = fits.get((rig, "base", method))
        keys = sorted(fit.keys() & base.keys()) if base and variant != "base" else []
        if not keys:
            continue
        v, b = np.array([fit[k] for k in keys]), np.array([base[k] for k in keys])
        pick = np.random.default_rng(0).integers(0, len(keys), size=(n_boot, len(keys)))
        rel = v[pick].mean(1) / np.maximum(b[pick].mean(1), 1e-9) - 1
        lo, hi = np.percentile(rel, [5, 95])
        lines.append([rig, variant, method, str(len(keys)), f"{b.mean():.3f}", f"{v.mean():.3f}",
                      f"{v.mean() / max(b.mean(), 1e-9) - 1:+.0%}", f"{lo:+.0%} .. {hi:+.0%}",
                      f"{np.abs(v - b).mean():.3f}", f"{b.max():.3f} / {v.max():.3f}"])
    return _table(head, lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rigs", default=None, help=f"comma list of {','.join(BASE_RIGS)}")
    ap.add_argument("--variants", default=None, help=f"comma list of {','.join(VARIANTS)}")
    ap.add_argument("--kinds", default=None)
    ap.add_argument("--random", type=int, default=None)
    ap.add_argument("--seeds", default="0", help="comma list of damage and head-motion seeds (bench/fit.py --seed)")
    ap.add_argument("--method-options", default=None, help="JSON options for the method (bench/fit.py)")
    ap.add_argument("--expressions", default=None, help="comma list: fit only these GTs (e.g. neutral)")
    ap.add_argument("--work", type=Path, default=REPO / "var/zoo")
    ap.add_argument("--renderer", choices=("auto", "workbench"), default=None,
                    help="rigfit register --renderer for every rig (give each its own --work: registrations are cached)")
    ap.add_argument("--view", default=None, help="bench/fit.py --view for every fit (use a separate --out)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-head-motion", action="store_true", help="GTs and fits without head motion (the face alone)")
    ap.add_argument("--head-amount", type=float, default=None,
                    help="the share of the head row's range a GT turns the head by (bench/fit.py; 0: GTs of the face "
                         "alone, fitted with the head row as rigfit fit's defaults do)")
    a = ap.parse_args(argv)
    if a.renderer:
        targets.REGISTER_ARGS[:] = ["--renderer", a.renderer]
    rigs = (a.rigs or ("sample" if a.quick else ",".join(BASE_RIGS))).split(",")
    variants = (a.variants or ("base,units:0.1" if a.quick else ",".join(VARIANTS))).split(",")
    kinds = a.kinds or ("clean" if a.quick else "clean,degraded,warped")
    n_random = a.random if a.random is not None else (1 if a.quick else 0)
    out = a.out or a.work / "fit.jsonl"
    for bad in [r for r in rigs if r not in BASE_RIGS] + [v for v in variants if v.partition(":")[0] not in
                                                          {x.partition(":")[0] for x in VARIANTS}]:
        ap.error(f"unknown rig or variant {bad!r}")
    errors: dict[str, str] = {}
    names = []
    for rig in rigs:
        targets.RIGS[f"{rig}/base"] = variant_file(rig, "base", a.work)  # a variant's GTs are its base's
        for variant in variants:
            if not applies(rig, variant):
                continue
            name = f"{rig}/{variant}"
            try:
                targets.RIGS[name] = variant_file(rig, variant, a.work)
                method = default_method(targets.register(name, a.work))
            except (RuntimeError, subprocess.TimeoutExpired) as e:
                errors[name] = str(e).splitlines()[-1] if str(e) else type(e).__name__
                continue
            argv_fit = ["--rigs", name, "--methods", f"neutral,{method}", "--random", str(n_random),
                        *([] if a.no_head_motion else ["--head-motion"]), "--out", str(out), "--work", str(a.work)]
            expressions = a.expressions
            if variant == "base" or a.quick:
                argv_fit += ["--kinds", kinds]
            else:  # a variant: the medium region GTs and the neutral frame, clean and degraded (compared with base)
                argv_fit += ["--kinds", ",".join(k for k in kinds.split(",") if k != "warped") or kinds]
                expressions = expressions or ",".join(f"{r}-medium" for r, _ in targets.REGIONS)
            if expressions:
                argv_fit += ["--expressions", expressions]
            if a.method_options:
                argv_fit += ["--method-options", a.method_options]
            if a.head_amount is not None:
                argv_fit += ["--head-amount", str(a.head_amount)]
            if a.view:
                argv_fit += ["--view", a.view]
            if a.quick:
                argv_fit.append("--quick")
            for seed in a.seeds.split(","):
                try:
                    bench_fit.main([*argv_fit, "--seed", seed])
                except SystemExit as e:  # a rig without a head row: fit it without head motion
                    print(f"{name}: {e}; fitted without head motion", file=sys.stderr)
                    bench_fit.main([x for x in argv_fit if x != "--head-motion"] + ["--seed", seed])
            names.append(name)
    rows = [r for r in bench_fit.load_rows(out).values() if r["rig"] in names]
    motion = "no head motion" if a.no_head_motion else "head motion"
    print(f"\n## rig zoo: default method, {motion}, from neutral; ratio2d: 0 perfect, 1 = neutral\n")
    print(summary(rows, errors))
    if len({r["rig"].partition("/")[2] for r in rows}) > 1:
        print("\n## each variant against its base, on the frames both fitted (kind, GT, seed)\n")
        print(against_base(rows))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
