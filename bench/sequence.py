#!/usr/bin/env python3
"""Video benchmark (not a test): a GT performance of N frames -> targets -> `rigfit fit`'s own sequence path.

    .venv/bin/python bench/sequence.py [--rigs sample,kaiju,godette] [--kinds clean,degraded,warped]
        [--frames 36] [--segment 9] [--head-motion] [--options JSON] [--seed S] [--work var/bench]
        [--out var/bench/sequence.jsonl] [--prepare]

--rigs: any of bench/targets.py's rigs or bench/zoo.py's bundled base rigs (rocketbox_f01, sumerian_*).

The issue-6 goal counts seconds per frame as "the mean over a sequence of at least 30 frames, after per-rig
preparation". bench/fit.py fits independent frames, each from neutral; this script measures the path a video
takes: `rigfit_trainer.pipeline.fit_frames` (`rigfit fit`: the pipeline the trainer daemon uses too) with the
job options given (default: the defaults), so each frame starts from the best of neutral, the previous
frame's fit and the prepared start encoder's prediction, and is checked for confidence and flags.

The performance: keyframes are the rig's bench GTs (bench/targets.py: random poses, hand expressions, VRM
presets; with --head-motion each also turns the head, as bench/fit.py --head-motion does) in a seeded order,
starting from neutral; consecutive keyframes are `--segment` frames apart, eased (smoothstep) in the
control space between them: a face going from one expression to the next, as actors do. Each frame's
target is made like bench/fit.py's (clean / degraded / warped: bench/targets.make_target, damage seeded per
frame). `--prepare` trains the start encoder first when the registration has none (`rigfit prepare`'s
default budget; the time is printed); without it and without start_encoder.pt the fits start from neutral
and the previous frame only.

Per frame: ratio2d, ratio3d, abs3d_pct (rigfit_renderer.metric.frame_metrics, as bench/fit.py), renders,
seconds, flags; appended to --out keyed by (rig, kind, frames, segment, seed, head_motion, options).
Printed: per rig and kind, the mean and worst ratios over the frames whose GT is not (nearly) neutral,
abs error, s/frame (fit_frames' wall time over the sequence / frames: everything included) and
renders/frame.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit as bench_fit  # noqa: E402  (bench/fit.py: RigRun, the GT generators, the metric helpers)
import targets  # noqa: E402
import zoo  # noqa: E402  (bench/zoo.py: its bundled base rigs)
from rigfit_proto.pose import Pose  # noqa: E402
from rigfit_renderer.metric import frame_metrics  # noqa: E402
from rigfit_trainer.pipeline import fit_frames  # noqa: E402
from rigfit_trainer.options import parse_options  # noqa: E402

REPO = targets.REPO


def performance(run: bench_fit.RigRun, frames: int, segment: int, seed: int) -> list[np.ndarray]:
    """The GT u of every frame: neutral, then the rig's GTs in a seeded order, eased between keyframes."""
    space = run.space
    keys = [space.from_pose({b: c.model_dump() for b, c in g.pose.bones.items()}, shape_keys=dict(g.pose.shape_keys))
            for g in run.gts if g.set not in ("neutral", "region")]  # keys: expressions, not single regions
    order = np.random.default_rng([seed, 7]).permutation(len(keys))
    chain = [space.neutral()] + [keys[i] for i in order]
    while (len(chain) - 1) * segment < frames:
        chain += [keys[i] for i in np.random.default_rng([seed, len(chain)]).permutation(len(keys))]
    out = []
    for f in range(frames):
        k, t = divmod(f, segment)
        s = (t / segment) ** 2 * (3 - 2 * t / segment)  # smoothstep
        out.append(chain[k] + s * (chain[k + 1] - chain[k]))
    return out


def run_rig(name: str, args, pool, rows: list[dict]) -> None:
    run = bench_fit.RigRun(name, args, pool)
    space = run.space
    if args.prepare and not (run.reg_dir / "start_encoder.pt").is_file():
        from rigfit_trainer.start_encoder import prepare

        t0 = time.monotonic()
        enc = prepare(run.reg_dir, space, lambda us: run.render_poses(space.to_poses(us)))
        print(f"{name}: start encoder prepared in {time.monotonic() - t0:.1f} s ({enc.meta['renders']} renders)",
              file=sys.stderr)
    us = performance(run, args.frames, args.segment, args.seed)
    poses = [space.to_pose(u) for u in us]
    gt = targets.face_set(run.reg_dir, [Pose()] + poses, run.cache, all_vertices=True)
    imgs = run.render_poses([Pose()] + poses)
    neutral_img, clean = imgs[0], imgs[1:]
    options = parse_options(json.dumps(args.job_options))
    for kind in args.kinds:
        frames = []
        for i in range(args.frames):
            rng = np.random.default_rng([args.seed, zlib.crc32(f"seq{i}".encode()), bench_fit.KINDS.index(kind)])
            frames.append((f"{i:04d}.png", targets.make_target(kind, clean[i], neutral_img, gt.all_vertices[0],
                                                               gt.all_vertices[i + 1], gt.triangles, gt.camera, rng)))
        t0 = time.monotonic()
        outcome = fit_frames(run.reg_dir, frames, options, pool())
        wall = time.monotonic() - t0
        if outcome.failed:
            raise RuntimeError(f"{name} {kind}: frames failed: {outcome.failed[:3]}")
        fitted = [Pose(bones=f["bones"], shape_keys=f["shape_keys"]) for f in outcome.animation["frames"]]
        fs = targets.face_set(run.reg_dir, fitted, run.cache)
        for i, (f, rep) in enumerate(zip(outcome.animation["frames"], outcome.reports)):
            m = frame_metrics(fs.vertices[i], gt.vertices[i + 1], gt.vertices[0], gt.face_height, gt.camera)
            rows.append({"rig": name, "kind": kind, "frame": i, "frames": args.frames, "segment": args.segment,
                         "seed": args.seed, "head_motion": bool(args.head_motion), "options": args.options,
                         "renders": rep.renders, "seconds": rep.seconds, "wall_per_frame": wall / args.frames,
                         "flags": f.get("flags", []), "confidence": f.get("confidence"), **m})
        with args.out.open("a") as fh:
            for r in rows[-args.frames:]:
                fh.write(json.dumps(r) + "\n")
        sel = rows[-args.frames:]
        r2 = [r["ratio2d"] for r in sel if r.get("ratio2d") is not None]
        print(f"{name} {kind}: ratio2d mean {np.mean(r2):.3f} worst {np.max(r2):.3f}; "
              f"s/frame {wall / args.frames:.3f}; renders/frame {np.mean([r['renders'] for r in sel]):.1f}",
              file=sys.stderr, flush=True)


def table(rows: list[dict]) -> str:
    head = ["rig", "kind", "frames", "n_ratio", "r2d_mean", "r2d_worst", "r3d_mean", "abs%_mean", "s/frame",
            "renders/frame", "flagged"]
    lines = []
    for rig in dict.fromkeys(r["rig"] for r in rows):
        for kind in dict.fromkeys(r["kind"] for r in rows if r["rig"] == rig):
            sel = [r for r in rows if r["rig"] == rig and r["kind"] == kind]
            rat = [r for r in sel if r.get("ratio2d") is not None]
            lines.append([rig, kind, len(sel), len(rat), *bench_fit._stats([r["ratio2d"] for r in rat]),
                          bench_fit._stats([r["ratio3d"] for r in rat])[0],
                          bench_fit._stats([r.get("abs3d_pct") for r in sel])[0],
                          f"{sel[0]['wall_per_frame']:.3f}", f"{np.mean([r['renders'] for r in sel]):.1f}",
                          sum(bool(r["flags"]) for r in sel)])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", default="sample,kaiju,godette")
    ap.add_argument("--kinds", default="clean,degraded,warped")
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--segment", type=int, default=9, help="frames from one keyframe expression to the next")
    ap.add_argument("--head-motion", action="store_true", help="keyframes turn the head too; fits fit the head row")
    ap.add_argument("--options", default="{}", help="job options (JSON) on top of the defaults")
    ap.add_argument("--prepare", action="store_true", help="train the start encoder first where there is none")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random", type=int, default=6, help="random GT poses per rig among the keyframes")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=REPO / "var/bench")
    ap.add_argument("--out", type=Path, default=REPO / "var/bench/sequence.jsonl")
    args = ap.parse_args(argv)
    args.rigs, args.kinds = args.rigs.split(","), args.kinds.split(",")
    targets.RIGS.update(zoo.BUNDLED)  # the zoo's bundled rigs too
    for bad in [r for r in args.rigs if r not in targets.RIGS] + [k for k in args.kinds if k not in bench_fit.KINDS]:
        ap.error(f"unknown rig or kind {bad!r}")
    if args.frames < 1 or args.segment < 1:
        ap.error("--frames and --segment must be >= 1")
    args.job_options = {"head_motion": bool(args.head_motion), **json.loads(args.options)}  # what fit_frames gets
    # what bench_fit.RigRun reads from its arguments
    args.quick, args.start, args.save_targets = False, "neutral", None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows, pool = [], bench_fit.LazyPool(args.workers)
    try:
        for rig in args.rigs:
            run_rig(rig, args, pool, rows)
    finally:
        pool.close()
    print(f"fit_frames, job options {json.dumps(args.job_options)}; "
          f"{args.frames} frames, keyframes {args.segment} frames apart, seed {args.seed}; "
          "ratios: 0 perfect, 1 = neutral")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
