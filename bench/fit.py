#!/usr/bin/env python3
"""Fitting accuracy benchmark (not a test): known poses -> targets -> fits -> the docs/contract.md quality metric.

    .venv/bin/python bench/fit.py [--quick] [--rigs sample,kaiju,godette] [--methods neutral,oracle,approximator,...]
        [--kinds clean,degraded,warped] [--random N] [--expressions A,B] [--seed S] [--budget-renders N]
        [--budget-seconds S]
        [--out var/bench/fit.jsonl] [--work var/bench] [--save-targets DIR] [--start neutral|encoder]
        [--method-options JSON]

Per rig: `rigfit register` (cached under WORK/reg), ground truths from bench/targets.py (N seeded random poses
in the search space, hand-made expressions, VRM shape-key presets), their targets of each kind rendered through
ONE LocalPool(workers=2), then every method fits every target from the neutral pose with the per-frame budget
(default {"renders": 300, "seconds": 120}, whichever comes first; --quick: 40 renders / 20 s). A method's render
function is the pool (space.to_poses, batches of <= 256 split over the workers).

Methods: `neutral` (fit = the neutral pose) and `oracle` (fit = the GT pose) are pseudo-methods, measured like
any other (their 1 and 0 are computed, not written in); any other NAME is `rigfit_trainer.methods.NAME.Method`,
built as `rigfit fit` builds it (`rigfit_trainer.pipeline.build_method` with the rig's registration context:
the approximator takes the impact tree from it, flow the rig model), skipped with a note if the module is missing. Fitted poses are evaluated through
`python -m rigfit_renderer.metric` (face vertices) in batches; per frame: ratio2d, ratio3d, abs3d_pct
(rigfit_renderer.metric.frame_metrics), seconds, renders. Results are appended to --out (JSONL) keyed by
(rig, method, kind, expression, seed): a rerun skips keys already there. The table covers exactly this run's
keys (old rows included): per rig x method x kind x GT set (random / hand / shapekeys): n frames, n_ratio of them
with ratios (nearly-neutral GTs count by abs error only), mean and worst ratio2d / ratio3d / abs error in % of the
face height, s/frame, renders/frame.
--head-motion adds a seeded head pose (within 30% of the head row's range, params.head_row) to every GT but the
neutral one and
fits the space with the head row (as `rigfit fit`'s default head_motion does); the metric then includes the
head's motion (face vertices in world space). --head-amount F: that share of the range instead (0: GTs of the
face alone, fitted with the head row as `rigfit fit`'s defaults do). Use a separate --out.
--start encoder starts each fit where `rigfit fit` starts a first frame with a prepared rig: the better of
neutral and the start encoder's prediction (rigfit_trainer.fit.start_point; 1 render, counted and timed with
the fit); a rig without start_encoder.pt gets one trained first (rigfit_trainer.start_encoder.prepare, its
default budget; the time is printed). Use a separate --out: rows are keyed without the start.
Exit status 1 if some frame failed.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
import traceback
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import targets  # noqa: E402  (bench/targets.py)
import views  # noqa: E402  (bench/views.py)
from rigfit_proto.pose import Pose  # noqa: E402
from rigfit_proto.registration import Registration  # noqa: E402
from rigfit_renderer.metric import frame_metrics  # noqa: E402
from rigfit_trainer.fit import start_point  # noqa: E402  (as `rigfit fit` starts methods)
from rigfit_trainer.methods.base import Budget, RegContext  # noqa: E402
from rigfit_trainer.params import ControlSpace, head_row, key_neutrals  # noqa: E402
from rigfit_trainer.pipeline import build_method  # noqa: E402  (as `rigfit fit` builds methods)

REPO = targets.REPO
PSEUDO = ("neutral", "oracle")
KINDS = ("clean", "degraded", "warped")
QUICK_EXPRESSIONS = ["jaw_open", "smile"]
FLUSH_S = 60.0  # evaluate pending fits at least this often (a crash loses at most this much work)


def key_of(row: dict) -> tuple:
    return (row["rig"], row["method"], row["kind"], row["expression"], int(row["seed"]))


def load_rows(path: Path) -> dict[tuple, dict]:
    rows = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    r = json.loads(line)
                    if "error" not in r:  # a failed frame is tried again
                        rows[key_of(r)] = r
                except (json.JSONDecodeError, KeyError):
                    pass  # a line cut by a crash
    return rows


def load_method(name: str):
    """The Method class of rigfit_trainer.methods.<name>, or None (and a note) if there is none."""
    try:
        mod = importlib.import_module(f"rigfit_trainer.methods.{name}")
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("rigfit_trainer.methods"):
            print(f"note: method {name!r} skipped: no module rigfit_trainer.methods.{name}", file=sys.stderr)
            return None
        raise
    cls = getattr(mod, "Method", None)
    if cls is None:
        print(f"note: method {name!r} skipped: its module has no class Method", file=sys.stderr)
    return cls


class LazyPool:
    """`pool()` -> the client of ONE embedded LocalPool(workers), started at the first call; close() stops it."""

    def __init__(self, workers: int):
        self.workers, self.local, self.client = workers, None, None

    def __call__(self):
        if self.client is None:
            from rigfit_trainer.local_pool import LocalPool
            self.local = LocalPool(workers=self.workers).start()
            self.client = self.local.client(timeout_s=120)
        return self.client

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.local is not None:
            self.local.stop()
        self.local = self.client = None


class RigRun:
    """One rig's registration, control space, ground truths, neutral frame and lazily rendered clean targets."""

    def __init__(self, name: str, args, pool):
        self.name, self.args, self.pool = name, args, pool
        self.reg_dir = targets.register(name, args.work)
        self.reg = Registration.load(self.reg_dir)
        self.ctx = RegContext.load(self.reg_dir, self.reg)
        head = head_row(self.reg, self.reg_dir) if args.head_motion else None
        if args.head_motion and head is None:
            raise SystemExit(f"{name}: --head-motion: the rig has no fittable head row (params.head_row)")
        # what methods fit: bones + keys (+ the head row with --head-motion)
        self.space = ControlSpace(self.reg, key_neutral=key_neutrals(self.reg_dir), head=head)
        self.cache = args.work / "work" / name
        # ground truths from the bones-only space (random / hand GTs as in runs before shape-key rows)
        keep = getattr(args, "expressions", None) or (QUICK_EXPRESSIONS if args.quick else None)
        self.gts = self._ground_truths(name, args, keep)
        if head is not None:  # every GT also moves the head: seeded, within 30% of the head row's range
            hr = self.space.head_row
            moved = []
            for g in self.gts:
                if g.set == "neutral":  # the neutral frame stays neutral: what a fit adds to it is drift
                    moved.append(g)
                    continue
                u = self.space.neutral()
                rng = np.random.default_rng([args.seed, zlib.crc32(g.name.encode()), 99])
                amount = float(getattr(args, "head_amount", 0.3))
                u[hr] = np.clip(u[hr] + np.where(self.space.free[hr], rng.uniform(-amount, amount, 6), 0.0), 0, 1)
                ch = self.space.to_pose(u).bones[head.name]
                moved.append(targets.GT(g.name, g.set, Pose(bones={**g.pose.bones, head.name: ch},
                                                            shape_keys=g.pose.shape_keys), None))
            self.gts = moved
        self.gt_faces = targets.face_set(self.reg_dir, [Pose()] + [g.pose for g in self.gts], self.cache,
                                         all_vertices=True)  # pose 0 = neutral, pose i + 1 = GT i
        self._rig, self._clean, self._neutral_img = None, None, None
        self.fit_ctx, self.view, self._view_rig = self.ctx, None, None  # what methods fit through: the
        # registration, or --view's camera (views.View, its rig in the pool added at the first render)
        if getattr(args, "view", None):  # bench/sequence.py and speed.py build RigRun from their own arguments
            self.view = views.make_view(self.reg_dir, args.view, args.work / "view" / name
                                        / args.view.replace(":", "-"))
            camera = type(self.reg.camera).model_validate(self.view.camera)
            self.fit_ctx = RegContext(self.reg.model_copy(update={"camera": camera}), self.reg_dir)
        self.encoder = None
        if args.start == "encoder":  # the rig's prepared start encoder (rigfit prepare), trained here if absent
            from rigfit_trainer.fit import load_encoder
            from rigfit_trainer.start_encoder import prepare

            self.encoder = load_encoder(self.reg_dir, self.space)
            if self.encoder is None:
                t0 = time.monotonic()
                self.encoder = prepare(self.reg_dir, self.space, lambda us: self.render_poses(self.space.to_poses(us)))
                print(f"{name}: start encoder prepared in {time.monotonic() - t0:.1f} s "
                      f"({self.encoder.meta['renders']} renders, {self.encoder.meta['seconds_train']:.0f} s training)",
                      file=sys.stderr)


    def _ground_truths(self, name: str, args, keep) -> list:
        """The rig's GTs in the bones-only space (random / hand GTs as in runs before shape-key rows); a variant
        (`rig/variant` with `rig/base` in targets.RIGS) gets its base's, transferred (targets.transferred_gts)."""
        space = ControlSpace(self.reg, shape_keys=False)
        rig, _, variant = name.partition("/")
        if variant in ("", "base") or f"{rig}/base" not in targets.RIGS:
            return targets.ground_truths(name, self.reg_dir, self.reg, space, args.random, args.seed, self.cache, keep)
        base = f"{rig}/base"
        base_dir = targets.register(base, args.work)
        base_space = ControlSpace(Registration.load(base_dir), shape_keys=False)
        gts = targets.ground_truths(base, base_dir, Registration.load(base_dir), base_space, args.random, args.seed,
                                    args.work / "work" / base, keep)
        return targets.transferred_gts(gts, base_space, space)
    def neutral_img(self) -> np.ndarray:
        if self._neutral_img is None:
            self.target(0, "clean")
        return self._neutral_img

    def rig(self):
        if self._rig is None:
            self._rig = self.pool().add_rig(self.reg_dir)
        return self._rig

    def fit_target(self, i: int, kind: str) -> np.ndarray:
        """Target i as the fit sees it: in the registration's camera, or resampled into --view's."""
        img = self.target(i, kind)
        return img if self.view is None else views.to_view(img, self.view.affine, self.view.camera)

    def render_fit(self, poses: list[Pose]) -> list[np.ndarray]:
        """What methods render: the registration's camera, or --view's."""
        if self.view is None:
            return self.render_poses(poses)
        if self._view_rig is None:
            self._view_rig = self.pool().add_rig(self.view.folder)
        return self.render_poses(poses, self._view_rig)

    def render_poses(self, poses: list[Pose], rig=None) -> list[np.ndarray]:
        """Renders through the pool: <= 256 poses per batch, split over the workers."""
        if not poses:
            return []
        n = max(-(-len(poses) // 256), min(self.args.workers, len(poses)))
        step = -(-len(poses) // n)
        batches = [poses[i:i + step] for i in range(0, len(poses), step)]
        return [img for b in self.pool().render_batches(rig or self.rig(), batches) for img in b]

    def target(self, i: int, kind: str) -> np.ndarray:
        if self._clean is None:
            imgs = self.render_poses([Pose()] + [g.pose for g in self.gts])
            self._neutral_img, self._clean = imgs[0], imgs[1:]
        g, fs = self.gts[i], self.gt_faces
        rng = np.random.default_rng([self.args.seed, zlib.crc32(g.name.encode()), KINDS.index(kind)])
        img = targets.make_target(kind, self._clean[i], self._neutral_img, fs.all_vertices[0], fs.all_vertices[i + 1],
                                  fs.triangles, fs.camera, rng)
        if self.args.save_targets:
            import cv2
            d = self.args.save_targets / self.name
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"{g.name}-{kind}.png"), img[:, :, ::-1])
        return img


def fit_one(run: RigRun, method: str, i: int, kind: str, budget: Budget) -> dict:
    """Fit GT i's target of `kind`; returns the row without its metric (fit pose in "pose")."""
    g = run.gts[i]
    if method == "neutral":
        return {"pose": Pose(), "seconds": 0.0, "renders": 0, "stopped": "pseudo", "loss": None}
    if method == "oracle":
        return {"pose": g.pose, "seconds": 0.0, "renders": 0, "stopped": "pseudo", "loss": None}
    target = run.fit_target(i, kind)
    render = lambda us: run.render_fit(run.space.to_poses(us))  # noqa: E731
    t0 = time.monotonic()
    init, extra = run.space.neutral(), 0
    if run.encoder is not None:  # --start encoder: as rigfit fit starts a first frame (timed with the fit)
        init = start_point(run.space, render, target, None, run.neutral_img(), run.encoder)
        extra = 1
    options = dict(run.args.method_options)
    if run.view is not None:  # flow's pixel options as in the registration's frame (bench/views.py)
        options = views.method_options(method, options, run.view.affine, run.view.camera,
                                       max(run.reg.camera.resolution))
    m = build_method(method, options, run.fit_ctx)
    res = m.fit(target, run.space, render, budget, init=init)
    return {"start_gain": getattr(m, "start_gain", None),
            "pose": run.space.to_pose(res.u), "seconds": time.monotonic() - t0, "renders": int(res.renders) + extra,
            "stopped": res.stopped, "loss": float(res.loss), "iterations": int(res.iterations),
            "start": "encoder" if run.encoder is not None else "neutral"}


def flush(run: RigRun, pending: list[tuple[dict, int]], out: Path, rows: dict) -> None:
    """Evaluate pending fits (one metric subprocess), append their rows to `out`."""
    if not pending:
        return
    fs = targets.face_set(run.reg_dir, [row["pose"] for row, _ in pending], run.cache)
    if not np.array_equal(fs.index, run.gt_faces.index):
        raise RuntimeError("face vertex sets differ between metric runs")
    with out.open("a") as f:
        for k, (row, i) in enumerate(pending):
            gt = run.gt_faces
            row.update(frame_metrics(fs.vertices[k], gt.vertices[i + 1], gt.vertices[0], gt.face_height, gt.camera))
            row["pose"] = targets.pose_json(row["pose"])
            f.write(json.dumps(row) + "\n")
            rows[key_of(row)] = row
    pending.clear()


def _stats(vals: list) -> tuple[str, str]:
    v = [x for x in vals if x is not None]
    return (f"{np.mean(v):.3f}", f"{np.max(v):.3f}") if v else ("-", "-")


def table(rows: list[dict], budget_note: str) -> str:
    head = ["rig", "method", "kind", "set", "n", "n_ratio", "r2d_mean", "r2d_worst", "r3d_mean", "r3d_worst", "abs%_mean",
            "abs%_worst", "s/frame", "renders/frame"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["rig"], r["method"], r["kind"], r["set"]), []).append(r)
    lines = []
    for (rig, method, kind, gset), rs in sorted(groups.items()):
        ok = [r for r in rs if "error" not in r]
        n = f"{len(ok)}" + (f"+{len(rs) - len(ok)}err" if len(ok) < len(rs) else "")
        lines.append([rig, method, kind, gset, n, str(sum(r["ratio3d"] is not None for r in ok)),
                      *_stats([r["ratio2d"] for r in ok]), *_stats([r["ratio3d"] for r in ok]),
                      *_stats([r["abs3d_pct"] for r in ok]),
                      f"{np.mean([r['seconds'] for r in ok]):.2f}" if ok else "-",
                      f"{np.mean([r['renders'] for r in ok]):.0f}" if ok else "-"])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([budget_note, fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="sample rig, 2 expressions + 2 random, clean, small budget")
    ap.add_argument("--rigs", default=None, help="comma list of sample,kaiju,godette")
    ap.add_argument("--methods", default="neutral,oracle,approximator,cmaes,autoencoder")
    ap.add_argument("--kinds", default=None, help="comma list of clean,degraded,warped")
    ap.add_argument("--random", type=int, default=None, help="random GT poses per rig (default 6; quick 2)")
    ap.add_argument("--expressions", default=None, help="comma list: keep only these named GTs (+ random, neutral)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget-renders", type=int, default=None)
    ap.add_argument("--budget-seconds", type=float, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--head-motion", action="store_true",
                    help="every GT also moves the head (seeded, 30%% of the head row's range); methods fit the head row")
    ap.add_argument("--head-amount", type=float, default=0.3,
                    help="with --head-motion: the share of the head row's range a GT turns the head by (0: none)")
    ap.add_argument("--start", choices=("neutral", "encoder"), default="neutral",
                    help="where fits start: neutral, or the rig's start encoder (rigfit prepare; trained if absent)")
    ap.add_argument("--method-options", type=json.loads, default={},
                    help="JSON options for the methods (e.g. {\"passes\": 3}); use a separate --out")
    ap.add_argument("--out", type=Path, default=REPO / "var/bench/fit.jsonl")
    ap.add_argument("--work", type=Path, default=REPO / "var/bench", help="registrations and vertex caches")
    ap.add_argument("--view", default=None,
                    help="fit through another camera: full:R (the same framing at R px) or face:R (a crop on the "
                         "face at R px); bench/views.py; use a separate --out")
    ap.add_argument("--save-targets", type=Path, default=None, help="write every target frame as PNG here")
    a = ap.parse_args(argv)
    a.rigs = (a.rigs or ("sample" if a.quick else "sample,kaiju,godette")).split(",")
    a.kinds = (a.kinds or ("clean" if a.quick else ",".join(KINDS))).split(",")
    a.methods = a.methods.split(",")
    a.expressions = a.expressions.split(",") if a.expressions else None
    a.random = a.random if a.random is not None else (2 if a.quick else 6)
    a.budget = Budget(renders=a.budget_renders or (40 if a.quick else 300),
                      seconds=a.budget_seconds or (20.0 if a.quick else 120.0))
    if a.view:
        try:
            views.parse(a.view)
        except ValueError as e:
            ap.error(str(e))
        if a.start == "encoder":
            ap.error("--view fits start from neutral (the start encoder sees the registration's camera)")
    for bad in [r for r in a.rigs if r not in targets.RIGS] + [k for k in a.kinds if k not in KINDS]:
        ap.error(f"unknown rig or kind {bad!r}")
    return a


def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = load_rows(args.out)
    classes = {m: (m if m in PSEUDO else load_method(m)) for m in args.methods}
    methods = [m for m in args.methods if classes[m] is not None]
    budget_note = (f"budget per frame: {{\"renders\": {args.budget.renders}, \"seconds\": {args.budget.seconds:g}}} "
                   f"whichever comes first; seed {args.seed}; {args.workers} render workers; "
                   "ratios: 0 perfect, 1 = neutral"
                   + (f"; method options {json.dumps(args.method_options)}" if args.method_options else ""))
    planned, failed = [], 0
    pool = LazyPool(args.workers)
    try:
        for rig in args.rigs:
            run = RigRun(rig, args, pool)
            for method in methods:
                pending, last = [], time.monotonic()
                for kind in args.kinds:
                    for i, g in enumerate(run.gts):
                        key = (rig, method, kind, g.name, args.seed)
                        planned.append(key)
                        if key in rows:
                            continue
                        base = {"rig": rig, "method": method, "kind": kind, "expression": g.name, "seed": args.seed,
                                "set": g.set,
                                "budget": {"renders": args.budget.renders, "seconds": args.budget.seconds}}
                        try:
                            if args.save_targets:
                                run.target(i, kind)
                            pending.append(({**base, **fit_one(run, method, i, kind, args.budget)}, i))
                        except Exception as e:  # noqa: BLE001 - record it, go on with the next frame
                            failed += 1
                            traceback.print_exc()
                            rows[key] = {**base, "error": f"{type(e).__name__}: {e}"[:300]}
                            with args.out.open("a") as f:
                                f.write(json.dumps(rows[key]) + "\n")
                        if time.monotonic() - last > FLUSH_S:
                            flush(run, pending, args.out, rows)
                            last = time.monotonic()
                flush(run, pending, args.out, rows)
    finally:
        pool.close()
    print(table([rows[k] for k in planned if k in rows], budget_note))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
