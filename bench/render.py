#!/usr/bin/env python3
"""Render throughput benchmark (not a test): registered rig + fresh random poses -> 256x256 pixels.

    .venv/bin/python bench/render.py [--rigs sample,kaiju,godette] [--n 200] [--batch 8] [--out results.jsonl]
                                     [--renderers auto,workbench]

Each rig is registered once per `--renderers` value (`rigfit register --renderer`: auto takes the offscreen
draw where it agrees with Workbench; workbench forces Workbench), so both image paths are timed in one run;
offscreen rows also give the posed frames' mean absolute difference from Workbench's.

Per rig: `rigfit register` into a temp dir (subprocess), then two paths, each after a warm-up:
  in-process  a subprocess of this script (`--_engine`) loads BlenderEngine and times engine.render_pose
              (pose -> numpy) per render, plus a breakdown pass of the same steps timed one by one
              (apply pose / bpy render / save_render BMP to /dev/shm / read + BMP parse). It also dumps the
              neutral channels of the controls, which the ZeroMQ path needs to build absolute poses.
  zmq         this process is the broker (ROUTER on a random loopback port); a real `rigfit renderer`
              worker connects, and REQUESTs of --batch poses go out one at a time; latency is send ->
              images decoded to numpy; its per-render latency is batch latency / poses in the batch.
Random poses: every facial control's location = neutral + U(search_space.location) and rotation =
q_neutral * quat(Euler XYZ of U(search_space.rotation_euler_deg) degrees); every registered shape key
U(range). RSS is the largest psutil RSS sampled during the timed loop. Every wait has a timeout and every
child process is stopped on exit, error or Ctrl-C. Exit status 1 if a rig failed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
from rigfit_proto import framing
from rigfit_proto.bundle import bundle_id
from rigfit_proto.messages import Heartbeat, RenderRequest, RigRef
from rigfit_proto.pose import Pose

REPO = Path(__file__).resolve().parents[1]
RIGS = {"sample": REPO / "var/sample/sample_rig.blend",
        "kaiju": REPO / "rigs/kaiju/kaiju-base.glb",
        "godette": REPO / "rigs/godette/Godette_vrm_v4.vrm",
        "rocketbox_f01": REPO / "rigs/rocketbox_f01/Female_Adult_01_facial.fbx",
        "sumerian_alien": REPO / "rigs/sumerian_alien/alien.gltf",
        "sumerian_cristine": REPO / "rigs/sumerian_cristine/cristine.gltf"}
RIGFIT = next((p for p in (Path(sys.executable).with_name("rigfit"), REPO / ".venv/bin/rigfit") if p.exists()),
              Path("rigfit"))
RESOLUTION, WARMUP, BREAKDOWN_N, TARGET = 256, 3, 50, 150.0
CHILDREN: list[subprocess.Popen] = []
now = time.perf_counter


# -- random poses (numpy only: used by the broker side and the engine subprocess) --------------------------
def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _euler_xyz_quat(deg):  # Blender 'XYZ': X applied first, so q = qz * qy * qx
    h = np.radians(deg) / 2
    qx, qy, qz = ([math.cos(a)] + [math.sin(a) if i == j else 0.0 for j in range(3)] for i, a in enumerate(h))
    return _qmul(qz, _qmul(qy, qx))


def random_pose(rng, reg: dict, neutral: dict) -> Pose:
    bones = {}
    for c in reg["facial_controls"]:
        loc0, q0 = neutral[c["name"]]
        (llo, lhi), (rlo, rhi) = (np.array(c["search_space"][k], float).T for k in ("location", "rotation_euler_deg"))
        q = _qmul(np.array(q0, float), _euler_xyz_quat(rng.uniform(rlo, rhi)))
        bones[c["name"]] = {"location": (np.array(loc0) + rng.uniform(llo, lhi)).tolist(),
                            "rotation_quaternion": (q / np.linalg.norm(q)).tolist()}
    keys = {f"{k['mesh']}/{k['name']}": float(rng.uniform(*k["range"])) for k in reg["shape_keys"]}
    return Pose.model_validate({"bones": bones, "shape_keys": keys})


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q))


# -- in-process path (runs in a subprocess: bpy is process-global) ------------------------------------------
def engine_main(reg_dir: str, n: int, seed: int, out: str) -> None:
    import bpy
    import psutil
    from rigfit_renderer import render as rp
    from rigfit_renderer.engine import BlenderEngine

    eng, t = BlenderEngine(lean=True), now()  # as a render worker runs it
    reg = eng.load(reg_dir)
    load_s = now() - t
    arm = bpy.data.objects[reg.rig.armature]
    neutral = {c.name: (list(arm.pose.bones[c.name].location), list(arm.pose.bones[c.name].rotation_quaternion))
               for c in reg.facial_controls}
    regj = json.loads((Path(reg_dir) / "registration.json").read_text())
    rng = np.random.default_rng(seed)
    poses = [random_pose(rng, regj, neutral) for _ in range(WARMUP + n + min(n, BREAKDOWN_N))]
    for p in poses[:WARMUP]:
        eng.render_pose(p)
    proc, times = psutil.Process(), []
    rss = proc.memory_info().rss
    t0, cpu0 = now(), time.process_time()
    for i, p in enumerate(poses[WARMUP:WARMUP + n]):
        t = now()
        img = eng.render_pose(p)
        times.append(now() - t)
        assert img.shape == (RESOLUTION, RESOLUTION, 3) and img.dtype == np.uint8, img.shape
        if i % 10 == 0:
            rss = max(rss, proc.memory_info().rss)
    wall, cpu = now() - t0, time.process_time() - cpu0
    rss = max(rss, proc.memory_info().rss)
    scene, bmp = bpy.context.scene, f"/dev/shm/rigfit-bench-{os.getpid()}.bmp"
    view = eng._view  # the offscreen path, or None: Workbench
    steps = {"apply": eng.apply, "render": lambda p: bpy.ops.render.render(write_still=False),
             "save_render": lambda p: bpy.data.images["Render Result"].save_render(bmp, scene=scene),
             "bmp_parse": lambda p: rp.read_bmp(Path(bmp).read_bytes())}
    if view is not None:
        steps = {"apply": eng.apply, "evaluate": lambda p: bpy.context.evaluated_depsgraph_get(),
                 "buffers": lambda p: view._batches(bpy.context.evaluated_depsgraph_get()),
                 "draw_read_encode": lambda p: view.draw()}  # draw() buffers again: subtract "buffers"
    mads = []
    if view is not None:  # the offscreen frames against Workbench's, posed
        for p in poses[WARMUP + n:][:20]:
            eng.apply(p)
            a, b = view.draw().astype(np.int16), rp.render_rgb(scene).astype(np.int16)
            mads.append(float(np.abs(a - b).mean()))
    parts: dict[str, list[float]] = {k: [] for k in steps}
    for p in poses[WARMUP + n:]:  # the steps of render_pose (apply + render_rgb), timed one by one
        for k, step in steps.items():
            t = now()
            step(p)
            parts[k].append(now() - t)
    for f in (bmp, rp._scratch("bmp")):
        Path(f).unlink(missing_ok=True)
    Path(out).write_text(json.dumps({
        "renders_per_s": n / wall, "cpu_ms_per_render": 1000 * cpu / n, "p50_ms": pct(times, 50),
        "p95_ms": pct(times, 95), "rss_mib": rss / 2**20,
        "load_s": load_s, "vertices": sum(len(o.data.vertices) for o in scene.objects if o.type == "MESH"),
        "bones": len(arm.pose.bones), "neutral": neutral, "engine": reg.render.engine,
        "posed_mad_vs_workbench": round(float(np.mean(mads)), 3) if mads else None,
        "breakdown_p50_ms": {k: round(pct(v, 50), 2) for k, v in parts.items()}}))


# -- child processes ----------------------------------------------------------------------------------------
def spawn(cmd, log) -> subprocess.Popen:
    p = subprocess.Popen([str(c) for c in cmd], stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)  # our Ctrl-C does not hit it; we stop it ourselves
    CHILDREN.append(p)
    return p


def stop(p: subprocess.Popen, grace_s: float = 10.0) -> int:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    return p.returncode


def run_child(cmd, timeout_s: float, log_path: Path) -> None:
    with open(log_path, "ab") as log:
        p = spawn(cmd, log)
        try:
            rc = p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            stop(p)
            raise RuntimeError(f"timed out after {timeout_s:.0f} s: {cmd[:3]} (log {log_path})") from None
    if rc != 0:
        tail = log_path.read_text(errors="replace")[-1500:]
        raise RuntimeError(f"exit {rc}: {' '.join(map(str, cmd[:4]))}\n{tail}")


# -- ZeroMQ path: this process is the broker ----------------------------------------------------------------
class Broker:
    def __init__(self):
        import zmq
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.linger = 0
        self.router.bind("tcp://127.0.0.1:*")
        self.address = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.worker, self.ident, self.pid = None, None, None

    def send(self, header) -> None:
        self.router.send_multipart([self.ident, *framing.encode(header)], copy=False)

    def recv(self, want: str, timeout_s: float, request_id: str | None = None):
        """Next message of type `want` (and request_id); heartbeats the worker while waiting."""
        deadline, beat = time.monotonic() + timeout_s, time.monotonic() + 1.0
        while (left := deadline - time.monotonic()) > 0:
            if self.worker is not None and self.worker.poll() is not None and want != "disconnect":
                raise RuntimeError(f"worker exited with {self.worker.returncode} while we waited for {want}")
            if self.router.poll(int(1000 * min(left, 0.5))):
                ident, *frames = self.router.recv_multipart(copy=False)
                header, bufs = framing.decode(frames)
                if header.type == "ready":
                    if want != "ready":
                        raise RuntimeError("worker reconnected (READY) while a request was in flight")
                    self.ident, self.pid = ident.bytes, header.pid
                if header.type == "error" and header.request_id in (request_id, None):
                    raise RuntimeError(f"worker answered ERROR {header.code}: {header.message}")
                if header.type == want and getattr(header, "request_id", None) == request_id:
                    return header, bufs
            if self.ident is not None and time.monotonic() >= beat:
                self.send(Heartbeat(worker_id="bench-broker"))
                beat = time.monotonic() + 1.0
        raise TimeoutError(f"no {want} from the worker within {timeout_s:.0f} s")

    def close(self) -> None:
        self.router.close(linger=0)
        self.ctx.term()


def zmq_bench(reg_dir: Path, regj: dict, neutral: dict, n: int, batch: int, seed: int, log_path: Path) -> dict:
    import psutil

    rng = np.random.default_rng(seed)
    rig = RigRef(sha256=bundle_id(reg_dir), path=str(reg_dir))  # rigs are named by their bundle
    sizes = [min(batch, n - i) for i in range(0, n, batch)]
    batches = [[random_pose(rng, regj, neutral) for _ in range(k)] for k in [batch, batch] + sizes]
    broker, worker = Broker(), None
    try:
        with open(log_path, "ab") as log:
            broker.worker = worker = spawn([RIGFIT, "renderer", "--connect", broker.address], log)
        broker.recv("ready", 90)
        wproc, rss, lat = psutil.Process(broker.pid), 0, []
        t0 = 0.0
        for i, poses in enumerate(batches):
            if i == 2:  # two warm-up batches (the first loads the rig), then time
                t0 = now()
            t = now()
            rid = uuid.uuid4().hex
            broker.send(RenderRequest(request_id=rid, rig=rig, poses=poses))
            reply, bufs = broker.recv("reply", 120 + 5 * len(poses), rid)
            images = framing.frames_to_images(reply.images, bufs)
            if i >= 2:
                lat.append(now() - t)
                rss = max(rss, wproc.memory_info().rss)
            assert len(images) == len(poses) and all(im.shape == (RESOLUTION, RESOLUTION, 3) for im in images)
        wall = now() - t0
        worker.terminate()  # the worker's SIGTERM handler stops run(), which sends DISCONNECT and exits
        try:
            clean = broker.recv("disconnect", 15) is not None and worker.wait(15) == 0
        except (TimeoutError, subprocess.TimeoutExpired):
            clean = False
    finally:
        broker.close()
        if worker is not None:
            stop(worker)
            Path(f"/dev/shm/rigfit-{worker.pid}.bmp").unlink(missing_ok=True)
    per_render = [t / k for t, k in zip(lat, sizes)]
    return {"renders_per_s": n / wall, "p50_ms": pct(per_render, 50), "p95_ms": pct(per_render, 95),
            "batch_p50_ms": pct(lat, 50), "batch_p95_ms": pct(lat, 95), "rss_mib": rss / 2**20,
            "clean_stop": clean}


# -- driver -------------------------------------------------------------------------------------------------
def bench_rig(name: str, args, tmp: Path, renderer: str) -> list[dict]:
    reg_dir, log = tmp / f"{name}-{renderer}", tmp / f"{name}-{renderer}.log"
    t = now()
    run_child([RIGFIT, "register", RIGS[name], "--out", reg_dir, "--resolution", RESOLUTION,
               "--renderer", renderer], 300, log)
    register_s = now() - t
    regj = json.loads((reg_dir / "registration.json").read_text())
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    res = tmp / f"{name}-{renderer}-engine.json"
    run_child([sys.executable, __file__, "--_engine", reg_dir, "--n", args.n, "--seed", seed, "--_result", res],
              120 + 2 * args.n, log)
    ip = json.loads(res.read_text())
    zq = zmq_bench(reg_dir, regj, ip.pop("neutral"), args.n, args.batch, seed + 1, log)
    common = {"rig": name, "renderer": renderer, "engine": ip.pop("engine"), "n": args.n,
              "controls": len(regj["facial_controls"]), "vertices": ip["vertices"],
              "bones": ip["bones"], "shape_keys": len(regj["shape_keys"]), "resolution": RESOLUTION,
              "register_s": round(register_s, 2), "seed": seed, "cpus": os.cpu_count(), "host": platform.node(),
              "loadavg_1m": round(os.getloadavg()[0], 2), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    zq["overhead_ms_per_render"] = zq["p50_ms"] - ip["p50_ms"]
    return [{**common, "path": "in-process", **ip}, {**common, "path": "zmq", "batch": args.batch, **zq}]


def fmt(row: dict) -> str:
    f = lambda k, spec=".1f": format(row[k], spec) if isinstance(row.get(k), (int, float)) else "-"  # noqa: E731
    if row["path"] == "in-process" and "draw_read_encode" in row["breakdown_p50_ms"]:
        b = row["breakdown_p50_ms"]
        notes = (f"apply {b['apply']:.1f} + evaluate {b['evaluate']:.1f} + buffers {b['buffers']:.1f} + draw, read, "
                 f"encode {b['draw_read_encode'] - b['buffers']:.1f} ms; CPU {row['cpu_ms_per_render']:.1f} ms/render "
                 f"(all threads); load {row['load_s']:.2f} s; "
                 f"posed MAD vs Workbench {row['posed_mad_vs_workbench']}")
    elif row["path"] == "in-process":
        b = row["breakdown_p50_ms"]
        notes = (f"apply {b['apply']:.1f} + render {b['render']:.1f} + save_render {b['save_render']:.1f}"
                 f" + BMP {b['bmp_parse']:.1f} ms; CPU {row['cpu_ms_per_render']:.1f} ms/render (all threads); "
                 f"load {row['load_s']:.2f} s")
    else:
        notes = (f"batch {row['batch']}; {row['overhead_ms_per_render']:+.1f} ms/render vs in-process p50; "
                 f"{'clean stop' if row['clean_stop'] else 'UNCLEAN STOP'}")
    return (f"| {row['rig']} | {row.get('engine', '-')} | {row['path']} | {f('renders_per_s')} | {f('p50_ms')} | "
            f"{f('p95_ms')} | "
            f"{f('batch_p50_ms')} | {f('batch_p95_ms')} | {f('rss_mib', '.0f')} | {row['controls']} | "
            f"{row['vertices']} | {notes} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", default="sample,kaiju,godette")
    ap.add_argument("--n", type=int, default=200, help="timed renders per rig and path")
    ap.add_argument("--batch", type=int, default=8, help="poses per REQUEST on the zmq path")
    ap.add_argument("--out", type=Path, help="append one JSON row per rig x path")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--renderers", default="auto,workbench",
                    help="rigfit register --renderer values to run, comma-separated (auto: offscreen where it agrees)")
    ap.add_argument("--_engine", help=argparse.SUPPRESS)
    ap.add_argument("--_result", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._engine:
        engine_main(args._engine, args.n, args.seed or 0, args._result)
        return 0
    rigs = [r.strip() for r in args.rigs.split(",") if r.strip()]
    if bad := [r for r in rigs if r not in RIGS]:
        ap.error(f"unknown rig(s) {bad}: choose from {', '.join(RIGS)}")
    if args.n < 1 or not 1 <= args.batch <= 256:
        ap.error("need --n >= 1 and 1 <= --batch <= 256")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks below
    rows, failed = [], []
    with tempfile.TemporaryDirectory(prefix="rigfit-bench-") as tmp:
        try:
            for name in rigs:
                print(f"[bench] {name}: register, in-process, zmq (n={args.n}, batch={args.batch}) ...",
                      file=sys.stderr, flush=True)
                new = []
                for renderer in [r.strip() for r in args.renderers.split(",") if r.strip()]:
                    try:
                        new += bench_rig(name, args, Path(tmp), renderer)
                    except Exception as e:  # noqa: BLE001 - report the rig and go on with the others
                        failed.append(f"{name} ({renderer})")
                        print(f"[bench] {name} ({renderer}) FAILED: {type(e).__name__}: {e}", file=sys.stderr,
                              flush=True)
                rows += new
                if args.out:
                    with open(args.out, "a", encoding="utf-8") as f:
                        f.writelines(json.dumps(r) + "\n" for r in new)
        finally:  # before the temp dir goes: children may still write logs there
            for p in CHILDREN:
                stop(p, 5)
    print(f"\nrender benchmark: {RESOLUTION}x{RESOLUTION}, n={args.n} fresh random poses per rig and path, "
          f"{os.cpu_count()} CPUs, {platform.node()}, load average now {os.getloadavg()[0]:.2f} "
          f"(other processes inflate the times)\n")
    print("| rig | engine | path | renders/s | p50 ms/render | p95 ms/render | p50 ms/batch | p95 ms/batch | RSS MiB | "
          "controls | vertices | notes |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(fmt(r))
    print()
    for r in rows:
        if r["rig"] == "sample":
            print(f"target >= {TARGET:.0f} renders/s per worker on the sample rig, {r['engine']} {r['path']}: "
                  f"{r['renders_per_s']:.1f}/s -> {'MET' if r['renders_per_s'] >= TARGET else 'NOT MET'}")
    if failed:
        print(f"FAILED rigs: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
