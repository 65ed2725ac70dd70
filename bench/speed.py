#!/usr/bin/env python3
"""Speed benchmark (not a test): per zoo base rig, s/frame of the video path with defaults, and where it goes.

    .venv/bin/python bench/speed.py [--rigs sample,kaiju,...] [--frames 100] [--kind clean] [--options JSON]
        [--segment 9] [--seed S] [--workers 2] [--prepare] [--work var/zoo] [--out var/bench/speed.jsonl]

Per rig (bench/zoo.py's base rigs; registrations cached under --work, shared with bench/zoo.py): the
performance of bench/sequence.py (the rig's GT expressions in a seeded order, eased `--segment` frames apart,
the head turning too where the rig has a head row), one target kind, fitted through
`rigfit_trainer.pipeline.fit_frames` (the `rigfit fit` path) with the job defaults plus --options, with the
trainer's timing counters on (rigfit_trainer.timing). Printed, one row per rig: vertices, free parameters
(controls x channels, head and shape keys included), s/frame (the mean of every frame's fit) and the first
frame alone, then per frame over frames 2..N: render (waiting for the pool, transfer included), flow
(OpenCV DIS both ways, gray conversion), points (the rest of the correspondences: rig model at u, visibility,
structure tensor, sampling), jacobian (finite differences through the rig model), solve (LM), loss (warp +
pixel loss of each render), other (the rest: start candidates, face checks, ECC prealign); renders per frame;
trainer CPU s/frame (this process) and worker CPU s/frame (the pool's processes); renders/s per worker
(random poses through the same pool: batches of 16 with both workers busy, and one pose per request, the
way a fit asks); ratio2d mean (frames whose GT is not neutral; 0 perfect, 1 = neutral) to check the quality
stayed. Rows (with every counter) are appended to --out (JSONL).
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
import fit as bench_fit  # noqa: E402
import sequence  # noqa: E402
import targets  # noqa: E402
import zoo  # noqa: E402
from rigfit_proto.pose import Pose  # noqa: E402
from rigfit_renderer.metric import frame_metrics  # noqa: E402
from rigfit_trainer import timing  # noqa: E402
from rigfit_trainer.options import parse_options  # noqa: E402
from rigfit_trainer.pipeline import fit_frames  # noqa: E402

REPO = targets.REPO
PARTS = ("render", "flow", "points", "jacobian", "solve", "loss")


def _cpu(procs) -> float:
    """User + system CPU seconds of the given psutil processes (0 for any that is gone)."""
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except Exception:  # noqa: BLE001 - a process that exited
            pass
    return total


def _pool_procs():
    try:
        import psutil
    except ImportError:
        return []
    return psutil.Process().children(recursive=True)


def renders_per_s(run: bench_fit.RigRun, workers: int, seed: int, n: int = 64) -> tuple[float, float]:
    """(renders/s per worker with batches of 16 poses, both workers busy; renders/s at one pose per request,
    one request at a time) of random poses through the run's pool, after a warm-up."""
    space, pool = run.space, run.pool()
    rng = np.random.default_rng([seed, 11])
    free = space.free

    def poses(k):
        out = []
        for _ in range(k):
            u = space.neutral()
            u[free] = np.clip(u[free] + rng.uniform(-0.3, 0.3, int(free.sum())), 0, 1)
            out.append(space.to_pose(u))
        return out

    pool.render_batches(run.rig(), [poses(4) for _ in range(workers)])
    batches = [poses(16) for _ in range(max(1, n // 16))]
    t0 = time.perf_counter()
    pool.render_batches(run.rig(), batches)
    batched = 16 * len(batches) / (time.perf_counter() - t0) / workers
    singles = poses(max(8, n // 4))
    t0 = time.perf_counter()
    for p in singles:
        pool.render_batches(run.rig(), [[p]])
    return batched, len(singles) / (time.perf_counter() - t0)


def run_rig(rig: str, args, pool) -> dict:
    name = f"{rig}/base"
    targets.RIGS[name] = zoo.variant_file(rig, "base", args.work)
    try:
        run = bench_fit.RigRun(name, args, pool)
        head = args.head_motion
    except SystemExit as e:  # no head row: the video is fitted without head motion (as bench/zoo.py does)
        print(f"{name}: {e}; without head motion", file=sys.stderr)
        args.head_motion = False
        run, head = bench_fit.RigRun(name, args, pool), False
        args.head_motion = True
    space = run.space
    if args.prepare and not (run.reg_dir / "start_encoder.pt").is_file():
        from rigfit_trainer.start_encoder import prepare

        prepare(run.reg_dir, space, lambda us: run.render_poses(space.to_poses(us)))
    us = sequence.performance(run, args.frames, args.segment, args.seed)
    poses = [space.to_pose(u) for u in us]
    gt = targets.face_set(run.reg_dir, [Pose()] + poses, run.cache, all_vertices=True)
    imgs = run.render_poses([Pose()] + poses)
    frames = []
    for i in range(args.frames):
        rng = np.random.default_rng([args.seed, zlib.crc32(f"seq{i}".encode()), bench_fit.KINDS.index(args.kind)])
        frames.append((f"{i:04d}.png", targets.make_target(args.kind, imgs[i + 1], imgs[0], gt.all_vertices[0],
                                                           gt.all_vertices[i + 1], gt.triangles, gt.camera, rng)))
    options = parse_options(json.dumps({**args.job_options, "head_motion": head}))
    batched, single = renders_per_s(run, args.workers, args.seed)
    procs = _pool_procs()
    marks = []  # (timings snapshot, trainer CPU, worker CPU) after each frame

    def on_frame(_report) -> None:
        marks.append((t.snapshot(), time.process_time(), _cpu(procs)))

    t = timing.enable()
    try:
        t0, c0, w0 = time.perf_counter(), time.process_time(), _cpu(procs)
        outcome = fit_frames(run.reg_dir, frames, options, pool(), on_frame=on_frame)
        wall = time.perf_counter() - t0
    finally:
        timing.disable()
    if outcome.failed:
        raise RuntimeError(f"{name}: frames failed: {outcome.failed[:3]}")
    reports = outcome.reports
    fitted = [Pose(bones=f["bones"], shape_keys=f["shape_keys"]) for f in outcome.animation["frames"]]
    fs = targets.face_set(run.reg_dir, fitted, run.cache)
    r2 = [m["ratio2d"] for i in range(len(fitted))
          if (m := frame_metrics(fs.vertices[i], gt.vertices[i + 1], gt.vertices[0], gt.face_height,
                                 gt.camera))["ratio2d"] is not None]
    rest = len(reports) - 1
    first, last = marks[0], marks[-1]
    per = {}
    for k in set(last[0]) | set(first[0]):  # per frame over frames 2..N
        a, b = first[0].get(k, {"wall": 0, "cpu": 0, "calls": 0}), last[0].get(k, {"wall": 0, "cpu": 0, "calls": 0})
        per[k] = {q: (b[q] - a[q]) / max(rest, 1) for q in ("wall", "cpu", "calls")}
    if "correspond" in per:  # "correspond" includes "flow": the rest of it is "points"
        per["points"] = {q: per["correspond"][q] - per.get("flow", {q: 0.0})[q] for q in ("wall", "cpu", "calls")}
        per["points"]["calls"] = per["correspond"]["calls"]
    s_rest = float(np.mean([r.seconds for r in reports[1:]])) if rest else reports[0].seconds
    named = sum(per.get(k, {"wall": 0.0})["wall"] for k in PARTS) + per.get("align", {"wall": 0.0})["wall"]
    row = {"rig": rig, "kind": args.kind, "frames": args.frames, "segment": args.segment, "seed": args.seed,
           "options": args.options, "head_motion": head, "vertices": int(space_vertices(run)),
           "free": int(space.free.sum()), "controls": len(space.names),
           "s_frame": float(np.mean([r.seconds for r in reports])), "first_s": reports[0].seconds,
           "s_frame_rest": s_rest, "setup_s": wall - sum(r.seconds for r in reports),
           "breakdown": {k: per.get(k, {"wall": 0.0})["wall"] for k in PARTS},
           "other": s_rest - named, "align": per.get("align", {"wall": 0.0})["wall"], "counters": per,
           "renders_frame": float(np.mean([r.renders for r in reports])),
           "trainer_cpu_frame": (last[1] - first[1]) / max(rest, 1),
           "worker_cpu_frame": (last[2] - first[2]) / max(rest, 1),
           "renders_s_worker": batched, "renders_s_single": single,
           "ratio2d_mean": float(np.mean(r2)) if r2 else None, "ratio2d_worst": float(np.max(r2)) if r2 else None,
           "trainer_cpu_total": time.process_time() - c0, "worker_cpu_total": _cpu(procs) - w0}
    with args.out.open("a") as fh:
        fh.write(json.dumps(row) + "\n")
    print(f"{rig}: s/frame {row['s_frame']:.3f} (first {row['first_s']:.2f}); renders/frame "
          f"{row['renders_frame']:.1f}; ratio2d {row['ratio2d_mean']}", file=sys.stderr, flush=True)
    return row


def space_vertices(run: bench_fit.RigRun) -> int:
    from rigfit_proto.rig_model import RigModel

    return RigModel.load(run.reg_dir).n_vertices


def table(rows: list[dict]) -> str:
    head = ["rig", "verts", "free", "s/frame", "first_s", *PARTS, "other", "renders/frame", "cpu_trainer",
            "cpu_workers", "renders/s/worker (16, 1)", "r2d_mean"]
    lines = []
    for r in rows:
        b = r["breakdown"]
        lines.append([r["rig"], r["vertices"], r["free"], f"{r['s_frame']:.3f}", f"{r['first_s']:.2f}",
                      *(f"{b[k]:.3f}" for k in PARTS), f"{r['other']:.3f}", f"{r['renders_frame']:.1f}",
                      f"{r['trainer_cpu_frame']:.3f}", f"{r['worker_cpu_frame']:.3f}",
                      f"{r['renders_s_worker']:.0f}, {r['renders_s_single']:.0f}",
                      "-" if r["ratio2d_mean"] is None else f"{r['ratio2d_mean']:.3f}"])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", default=",".join(zoo.BASE_RIGS))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--kind", default="clean", choices=bench_fit.KINDS)
    ap.add_argument("--segment", type=int, default=9)
    ap.add_argument("--options", default="{}", help="job options (JSON) on top of the defaults")
    ap.add_argument("--prepare", action="store_true", help="train the start encoder first where there is none")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random", type=int, default=6, help="random GT poses per rig among the keyframes")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=REPO / "var/zoo")
    ap.add_argument("--out", type=Path, default=REPO / "var/bench/speed.jsonl")
    args = ap.parse_args(argv)
    args.rigs = args.rigs.split(",")
    if bad := [r for r in args.rigs if r not in zoo.BASE_RIGS]:
        ap.error(f"unknown rig {bad[0]!r} (one of {','.join(zoo.BASE_RIGS)})")
    if args.frames < 2 or args.segment < 1:
        ap.error("--frames must be >= 2 and --segment >= 1")
    args.job_options = json.loads(args.options)
    # what bench_fit.RigRun reads from its arguments
    args.head_motion, args.quick, args.start, args.save_targets, args.expressions = True, False, "neutral", None, None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows, pool = [], bench_fit.LazyPool(args.workers)
    try:
        for rig in args.rigs:
            rows.append(run_rig(rig, args, pool))
    finally:
        pool.close()
    print(f"fit_frames, job options {json.dumps(args.job_options)} on the defaults; {args.frames} frames, {args.kind}, "
          f"keyframes {args.segment} frames apart, seed {args.seed}; seconds per frame (breakdown: frames 2..N)")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
