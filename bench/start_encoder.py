#!/usr/bin/env python3
"""What the amortised start (rigfit_trainer.start_encoder) costs and buys (not a test).

    .venv/bin/python bench/start_encoder.py [--rigs sample,kaiju] [--renders 2000] [--seconds 60] [--random 12]
        [--seed 0] [--kinds clean,degraded,warped] [--workers 2] [--threads 1] [--work var/bench/start_encoder]
        [--reuse] [--fit flow,approximator --budget-renders 30 --budget-seconds 30]

Per rig: `rigfit register` (bench/targets.py, cached under WORK/reg), then `start_encoder.prepare` through ONE
LocalPool(workers) (a render function that spreads each list over the workers, as bench/fit.py does), saved
to the registration folder and read back with `start_encoder.load` (--reuse: a fresh file there is used as is).
Evaluation: `--random` seeded random GT poses (bench/targets.py random_gts: uniform in the search space, seeds
[seed, i]; the trainer samples its own poses from a 3-word seed and never sees these), their targets of each kind
made exactly as bench/fit.py makes them (targets.make_target, same rng keys: same frames as bench/fit.py for the
same seed), and two fits per target: `neutral` and `encoder` (the prediction alone, no render); with --fit, each
method also fits every target from neutral and from the encoder's prediction (`init`), with the per-fit budget,
as `rigfit fit` builds it (rigfit_trainer.pipeline.build_method; flow needs an exact rig model). Poses are scored
through `python -m rigfit_renderer.metric` (targets.face_set) with rigfit_renderer.metric.frame_metrics:
ratio2d (the contract's metric: 0 perfect, 1 = neutral), ratio3d, abs3d_pct. predict ms is the mean wall time
of StartEncoder.predict per frame (after one warm-up), torch on --threads threads.
"""
from __future__ import annotations

import argparse
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import targets  # noqa: E402  (bench/targets.py: registration and evaluation targets only)
from rigfit_proto.pose import Pose  # noqa: E402
from rigfit_proto.registration import Registration  # noqa: E402
from rigfit_renderer.metric import frame_metrics  # noqa: E402
from rigfit_trainer import start_encoder  # noqa: E402
from rigfit_trainer.methods.base import Budget, RegContext  # noqa: E402
from rigfit_trainer.local_pool import LocalPool  # noqa: E402
from rigfit_trainer.params import ControlSpace  # noqa: E402
from rigfit_trainer.pipeline import build_method  # noqa: E402  (the context `rigfit fit` gives each method)

KINDS = ("clean", "degraded", "warped")  # bench/fit.py's order: part of the target rng key


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", default="sample,kaiju")
    ap.add_argument("--renders", type=int, default=2000, help="training renders per rig")
    ap.add_argument("--seconds", type=float, default=60.0, help="training seconds per rig")
    ap.add_argument("--random", type=int, default=12, help="random GT poses per rig for evaluation")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (and the trainer's seed)")
    ap.add_argument("--kinds", default="clean,degraded,warped")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (training and predict)")
    ap.add_argument("--fit", default="", help="comma list of methods to run from neutral and from the encoder's start")
    ap.add_argument("--budget-renders", type=int, default=30, help="per fit (with --fit)")
    ap.add_argument("--budget-seconds", type=float, default=30.0, help="per fit (with --fit)")
    ap.add_argument("--work", type=Path, default=targets.REPO / "var/bench/start_encoder",
                    help="registrations (WORK/reg/RIG, where start_encoder.pt goes) and vertex caches")
    ap.add_argument("--reuse", action="store_true", help="use a start_encoder.pt that loads instead of training")
    a = ap.parse_args(argv)
    a.rigs, a.kinds, a.fit = a.rigs.split(","), a.kinds.split(","), [m for m in a.fit.split(",") if m]
    for bad in [r for r in a.rigs if r not in targets.RIGS] + [k for k in a.kinds if k not in KINDS]:
        ap.error(f"unknown rig or kind {bad!r}")
    return a


def run_rig(name: str, args, pool) -> tuple[dict, list[dict]]:
    reg_dir = targets.register(name, args.work)
    reg = Registration.load(reg_dir)
    ctx = RegContext.load(reg_dir, reg)
    space = ControlSpace(reg)
    rig = pool.add_rig(reg_dir)

    def render(us: list[np.ndarray]) -> list[np.ndarray]:  # one list -> batches over the workers
        poses = space.to_poses(us)
        n = max(-(-len(poses) // 256), min(args.workers, len(poses)))
        step = -(-len(poses) // n)
        return [img for b in pool.render_batches(rig, [poses[i:i + step] for i in range(0, len(poses), step)])
                for img in b]

    enc = start_encoder.load(reg_dir, space) if args.reuse else None
    t0, prep_s = time.monotonic(), None  # None: reused (the file's meta still says what it cost)
    if enc is None:
        start_encoder.prepare(reg_dir, space, render, renders=args.renders, seconds=args.seconds, seed=args.seed,
                              log=lambda s: print(f"[{name}] {s}", file=sys.stderr))
        enc = start_encoder.load(reg_dir, space)  # what a fit would use: the file, read back
        if enc is None:
            raise RuntimeError(f"{name}: the start encoder just written does not load")
        prep_s = time.monotonic() - t0
    meta = enc.meta

    # evaluation: bench/fit.py's random GTs and targets
    cache = args.work / "work" / name
    gts = targets.random_gts(space, args.random, args.seed)
    gt_faces = targets.face_set(reg_dir, [Pose()] + [g.pose for g in gts], cache, all_vertices=True)
    imgs = render([space.neutral()] + [g.u for g in gts])
    neutral_img, clean = imgs[0], imgs[1:]
    fs = gt_faces
    rows, poses = [], []  # one row per (kind, method, GT), its fitted pose
    budget = Budget(renders=args.budget_renders, seconds=args.budget_seconds)
    for kind in args.kinds:
        frames = []
        for i, g in enumerate(gts):
            rng = np.random.default_rng([args.seed, zlib.crc32(g.name.encode()), KINDS.index(kind)])
            frames.append(targets.make_target(kind, clean[i], neutral_img, fs.all_vertices[0], fs.all_vertices[i + 1],
                                              fs.triangles, fs.camera, rng))
        enc.predict(frames[0])  # warm-up

        def add(method: str, i: int, pose: Pose, seconds: float, renders: int) -> None:
            rows.append({"rig": name, "kind": kind, "method": method, "i": i, "seconds": seconds, "renders": renders})
            poses.append(pose)

        us = []
        for i, f in enumerate(frames):
            add("neutral", i, Pose(), 0.0, 0)
            t1 = time.perf_counter()
            us.append(enc.predict(f))
            add("encoder", i, space.to_pose(us[-1]), time.perf_counter() - t1, 0)
        for m in args.fit:
            for start in ("neutral", "encoder"):
                for i, f in enumerate(frames):
                    t1 = time.monotonic()
                    res = build_method(m, {}, ctx).fit(f, space, render, budget,
                                                       init=space.neutral() if start == "neutral" else us[i])
                    add(f"{m} from {start}", i, space.to_pose(res.u), time.monotonic() - t1, int(res.renders))
    fit = targets.face_set(reg_dir, poses, cache)
    for k, row in enumerate(rows):
        row.update(frame_metrics(fit.vertices[k], gt_faces.vertices[row["i"] + 1], gt_faces.vertices[0],
                                 gt_faces.face_height, gt_faces.camera))
    prep = {"rig": name, "free": space.dim, "renders": meta.get("renders"), "render_s": meta.get("seconds_render"),
            "train_s": meta.get("seconds_train"), "steps": meta.get("steps"), "train_loss": meta.get("train_loss"),
            "val_loss": meta.get("val_loss"), "prep_s": prep_s,
            "predict_ms": 1000 * np.mean([r["seconds"] for r in rows if r["method"] == "encoder"])}
    return prep, rows


def _fmt_table(head: list[str], lines: list[list]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


def _f(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def tables(preps: list[dict], rows: list[dict]) -> str:
    t1 = _fmt_table(["rig", "free axes", "renders", "render_s", "train_s", "steps", "train_loss", "held_out_loss",
                     "prepare_s (all)", "predict_ms/frame"],
                    [[p["rig"], p["free"], p["renders"], _f(p["render_s"], ".1f"), _f(p["train_s"], ".1f"), p["steps"],
                      _f(p["train_loss"], ".4f"), _f(p["val_loss"], ".4f"),
                      "reused" if p["prep_s"] is None else f"{p['prep_s']:.1f}", _f(p["predict_ms"], ".2f")]
                     for p in preps])
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["rig"], r["kind"], r["method"]), []).append(r)
    lines = []
    for (rig, kind, method), rs in groups.items():
        v = lambda key: [r[key] for r in rs if r[key] is not None]  # noqa: E731
        lines.append([rig, kind, method, len(rs), _f(np.mean(v("ratio2d"))), _f(np.max(v("ratio2d"))),
                      _f(np.mean(v("ratio3d"))), _f(np.mean(v("abs3d_pct")), ".2f"),
                      _f(np.mean(v("seconds")), ".3f"), _f(np.mean(v("renders")), ".0f")])
    t2 = _fmt_table(["rig", "kind", "method", "n", "r2d_mean", "r2d_worst", "r3d_mean", "abs%_mean", "s/frame",
                     "renders/frame"], lines)
    return t1 + "\n\n" + t2


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    preps, rows = [], []
    with LocalPool(workers=args.workers) as local, local.client(timeout_s=120) as pool:
        for name in args.rigs:
            prep, rs = run_rig(name, args, pool)
            preps.append(prep)
            rows += rs
    print(f"start encoder: {args.renders} training renders, {args.seconds:g} s training, torch threads "
          f"{args.threads}, {args.workers} render workers; eval: {args.random} random GTs (seed {args.seed}) per "
          "kind; ratios: 0 perfect, 1 = neutral"
          + (f"; per fit: {args.budget_renders} renders / {args.budget_seconds:g} s" if args.fit else ""))
    print(tables(preps, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
