#!/usr/bin/env python3
"""A damaged neutral frame's drift over damage seeds (not a test): what a fit adds to a frame with no expression.

    .venv/bin/python bench/drift.py [--rigs sample,kaiju,...] [--seeds 10] [--method-options JSON]
        [--work var/zoo] [--out var/zoo/drift.jsonl]

Per rig (a base rig of bench/zoo.py): its registration under WORK/reg (bench/targets.py), its neutral frame as
the zoo makes its target of --kind (degraded or warped: bench/targets.py) with seeds 0..N-1 (seed 0: the zoo's
own), each fitted with flow (defaults, head motion on, from neutral, 300 renders /
120 s), and the drift: the contract metric's mean px at face vertices against the neutral pose, head included.
One JSONL row per rig to --out; a table: mean, max and the number of seeds above 0.3 px (rig-zoo goal).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit as bench_fit  # noqa: E402  (bench/fit.py)
import targets  # noqa: E402  (bench/targets.py)
import zoo  # noqa: E402  (bench/zoo.py)

from rigfit_renderer.metric import frame_metrics  # noqa: E402
from rigfit_trainer.methods.base import Budget  # noqa: E402
from rigfit_trainer.pipeline import build_method  # noqa: E402

GOAL_PX = 0.3


def drift_of(run: bench_fit.RigRun, seeds: int, kind: str, options: dict) -> dict:
    """Fit the rig's neutral target of `kind` for zoo seeds 0..seeds-1; their drift (px) and start gains."""
    (i,) = [k for k, g in enumerate(run.gts) if g.set == "neutral"]
    poses, gains, t0 = [], [], time.monotonic()
    render = lambda us: run.render_poses(run.space.to_poses(us))  # noqa: E731
    for seed in range(seeds):
        run.args.seed = seed  # the zoo's target of this seed (bench/fit.py RigRun.target)
        frame = run.target(i, kind)
        method = build_method("flow", dict(options), run.ctx)
        res = method.fit(frame, run.space, render, Budget(renders=300, seconds=120))
        poses.append(run.space.to_pose(res.u))
        gains.append(getattr(method, "start_gain", None))
    fs, gt = targets.face_set(run.reg_dir, poses, run.cache), run.gt_faces
    px = [frame_metrics(fs.vertices[k], gt.vertices[0], gt.vertices[0], gt.face_height, gt.camera)["abs2d_px"]
          for k in range(len(poses))]
    return {"drift_px": [round(float(d), 4) for d in px], "start_gain": gains,
            "seconds_per_frame": (time.monotonic() - t0) / max(seeds, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", default="sample,kaiju,godette,rocketbox_f01,sumerian_alien,sumerian_cristine")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--kind", choices=("degraded", "warped"), default="degraded")
    ap.add_argument("--method-options", type=json.loads, default={})
    ap.add_argument("--work", type=Path, default=targets.REPO / "var/zoo")
    ap.add_argument("--out", type=Path, default=None, help="JSONL rows (default WORK/drift.jsonl)")
    a = ap.parse_args(argv)
    out = a.out or a.work / "drift.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    targets.RIGS.update(zoo.BUNDLED)
    args = bench_fit.parse_args(["--work", str(a.work), "--head-motion", "--expressions", "neutral", "--random", "0"])
    pool = bench_fit.LazyPool(args.workers)
    lines = ["| rig | kind | seeds | drift mean px | max | seeds > 0.3 px | s/frame |", "|---|---|---|---|---|---|---|"]
    try:
        for rig in a.rigs.split(","):
            if rig not in targets.RIGS:
                ap.error(f"unknown rig {rig!r}: one of {', '.join(sorted(targets.RIGS))}")
            row = {"rig": rig, "kind": a.kind, "seeds": a.seeds, "method_options": a.method_options,
                   **drift_of(bench_fit.RigRun(rig, args, pool), a.seeds, a.kind, a.method_options)}
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            d = np.array(row["drift_px"])
            lines.append(f"| {rig} | {a.kind} | {a.seeds} | {d.mean():.3f} | {d.max():.3f} | {int((d > GOAL_PX).sum())} | "
                         f"{row['seconds_per_frame']:.2f} |")
            print(lines[-1], file=sys.stderr, flush=True)
    finally:
        pool.close()
    print("\n## damaged neutral drift\n\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
