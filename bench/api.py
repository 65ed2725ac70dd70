#!/usr/bin/env python3
"""End-to-end benchmark of the gateway (not a test): a job of N frames through HTTP on `rigfit up`.

    .venv/bin/python bench/api.py [--frames 100] [--workers 2] [--renders 100] [--clients 50]
        [--requests 20] [--rig var/sample/sample_rig.blend] [--data DIR] [--keep]

1. Starts `rigfit up --workers W` on a free port with a fresh data directory (SQLite) and reads the URL and
   the first API key it prints.
2. Makes N frames of the rig: a "performance" in which the jaw opens and closes and the brows and lip
   corners move on slower cycles, rendered through an embedded render pool and damaged like a deepfake
   (bench/targets.damage), zipped as PNGs (the fitter never sees the poses).
3. Uploads the rig (POST /rigs: registration included) and the job (POST /jobs, options
   {"budget": {"renders": R}}), follows GET /jobs/{id}/events to `done`, downloads the JSON animation.
4. While the job runs: C concurrent clients (threads of this process, on the same CPUs) each issue Q
   GET /jobs/{id}; p50/p95/max latency; then the same once the job is done (the gateway alone).
5. Memory: peak RSS of every process under `rigfit up` (sampled every 0.5 s), by role.
Prints one table. Frames/s is end to end: from POST /jobs to the `done` event.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
import targets  # noqa: E402  (bench/targets.py: damage)

REPO = Path(__file__).resolve().parents[1]
RIGFIT = Path(sys.executable).parent / "rigfit"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_up(data: Path, workers: int, env: dict | None = None) -> tuple[subprocess.Popen, str, str, list[str]]:
    """`rigfit up` -> (process, base URL, API key, its output lines so far; the list keeps growing)."""
    port = free_port()
    proc = subprocess.Popen([str(RIGFIT), "up", "--port", str(port), "--workers", str(workers), "--data", str(data)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                            bufsize=1, env=env)
    lines: list[str] = []
    url = key = None
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and (url is None or key is None):
        line = proc.stdout.readline()
        if not line:
            raise SystemExit("rigfit up exited early:\n" + "".join(lines[-30:]))
        lines.append(line)
        if key is None and (m := re.search(r"\b(rk_[A-Za-z0-9_\-]{20,})", line)):
            key = m.group(1)
        if url is None and (m := re.search(r"(http://[0-9.:]+)(/api/v1)?", line)):
            url = m.group(1)
    if url is None or key is None:
        raise SystemExit("rigfit up printed no URL and key in 300 s:\n" + "".join(lines[-30:]))
    threading.Thread(target=lambda: [lines.append(ln) for ln in proc.stdout], daemon=True).start()
    return proc, url + "/api/v1", key, lines


def make_frames(reg_dir: Path, n: int, seed: int = 5) -> bytes:
    """A zip of n damaged PNG frames of a smooth performance (module docstring)."""
    import cv2

    from rigfit_proto.registration import Registration
    from rigfit_trainer.local_pool import LocalPool
    from rigfit_trainer.params import ControlSpace

    reg = Registration.load(reg_dir)
    space = ControlSpace(reg, shape_keys=False)  # bones only, as in the load runs before shape-key rows
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 24.0
    us = []
    for ti in t:
        u = space.neutral()
        for i, name in enumerate(space.names):
            phase = (0.5 + 0.5 * np.sin(2 * np.pi * ti * (0.7 if "jaw" in name else 0.3) + i))
            amp = 0.35 if "jaw" in name else 0.15
            u[i] = np.where(space.free[i], space.u_neutral[i] + amp * (phase - 0.5) * 2 * (1 - space.u_neutral[i]), u[i])
        us.append(np.clip(u, 0, 1))
    with LocalPool(workers=2) as local, local.client() as pool:
        rig = pool.add_rig(reg_dir)
        imgs = [img for i in range(0, n, 64) for img in pool.render(rig, space.to_poses(us[i:i + 64]))]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for i, img in enumerate(imgs):
            ok, png = cv2.imencode(".png", targets.damage(img, rng)[:, :, ::-1])
            z.writestr(f"frames/f{i:04d}.png", png.tobytes())
    return buf.getvalue()


class MemoryWatch(threading.Thread):
    """Peak RSS per role of the processes under `rigfit up` (role: the verb after `rigfit`, else the name)."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.root, self.peak, self._stop = psutil.Process(pid), {}, threading.Event()

    @staticmethod
    def role(p: psutil.Process) -> str:
        try:
            cmd = p.cmdline()
        except psutil.Error:
            return "?"
        for verb in ("api", "trainer", "renderer", "broker", "up", "register"):
            if verb in cmd[1:4]:
                return verb
        if "-m" in cmd[:-1]:  # e.g. the export subprocess, python -m rigfit_renderer.export
            return cmd[cmd.index("-m") + 1]
        return " ".join(Path(c).name for c in cmd[:3]) if cmd else "?"

    def run(self) -> None:
        while not self._stop.wait(0.5):
            try:
                procs = [self.root, *self.root.children(recursive=True)]
            except psutil.Error:
                return
            for p in procs:
                try:
                    key = f"{self.role(p)}[{p.pid}]"
                    self.peak[key] = max(self.peak.get(key, 0), p.memory_info().rss)
                except psutil.Error:
                    pass

    def stop(self) -> None:
        self._stop.set()


def hammer(base: str, headers: dict, job_id: str, clients: int, requests: int) -> list[float]:
    """C clients x Q sequential GET /jobs/{id}; latencies in seconds (errors raise). The last item of the list
    returned is the wall time of the whole run (so requests / wall = throughput)."""
    lat: list[float] = []
    lock = threading.Lock()
    errors: list[str] = []

    def one() -> None:
        with httpx.Client(base_url=base, headers=headers, timeout=30) as c:
            for _ in range(requests):
                t0 = time.perf_counter()
                r = c.get(f"/jobs/{job_id}")
                dt = time.perf_counter() - t0
                if r.status_code != 200:
                    errors.append(f"{r.status_code} {r.text[:200]}")
                with lock:
                    lat.append(dt)

    threads = [threading.Thread(target=one) for _ in range(clients)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    if errors:
        raise SystemExit(f"GET /jobs/{{id}} failed {len(errors)} times, e.g. {errors[0]}")
    return [*lat, wall]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--renders", type=int, default=100, help="render budget per frame")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--requests", type=int, default=20, help="GET /jobs/{id} per client")
    ap.add_argument("--rig", type=Path, default=REPO / "var/sample/sample_rig.blend")
    ap.add_argument("--data", type=Path, default=None, help="data directory (default: a fresh temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the data directory")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="rigfit-bench-api-"))
    data = args.data or tmp / "data"
    proc, base, key, lines = start_up(data, args.workers)
    watch = MemoryWatch(proc.pid)
    watch.start()
    headers = {"X-API-Key": key}
    try:
        with httpx.Client(base_url=base, headers=headers, timeout=900) as c:
            t0 = time.monotonic()
            with args.rig.open("rb") as f:
                r = c.post("/rigs", files={"file": (args.rig.name, f)})
            r.raise_for_status()
            rig = r.json()
            t_register = time.monotonic() - t0
            print(f"registered {args.rig.name} in {t_register:.1f} s; making {args.frames} frames", file=sys.stderr)
            reg_dir = tmp / "local-reg"  # the frames are made from a registration of our own, as a user would
            subprocess.run([str(RIGFIT), "register", str(args.rig), "--out", str(reg_dir)], check=True,
                           capture_output=True)
            frames_zip = make_frames(reg_dir, args.frames)
            t1 = time.monotonic()
            r = c.post("/jobs", data={"rig_id": rig["id"], "options": json.dumps({"budget": {"renders": args.renders}})},
                       files={"frames": ("frames.zip", frames_zip, "application/zip")})
            r.raise_for_status()
            job_id = r.json()["id"]
            t_post = time.monotonic() - t1
            result: dict = {}
            hammer_thread = threading.Thread(
                target=lambda: result.update(lat=hammer(base, headers, job_id, args.clients, args.requests)))
            time.sleep(2.0)  # let the first frames start
            hammer_thread.start()
            done = None
            with c.stream("GET", f"/jobs/{job_id}/events", timeout=None) as ev:
                event = None
                for line in ev.iter_lines():
                    if line.startswith("event:"):
                        event = line.split(":", 1)[1].strip()
                    elif line.startswith("data:") and event == "done":
                        done = json.loads(line.split(":", 1)[1])
                        break
            t_done = time.monotonic() - t1
            hammer_thread.join()
            idle_lat = hammer(base, headers, job_id, args.clients, args.requests)  # again, with the fitting over
            anim = c.get(f"/jobs/{job_id}/animation", params={"format": "json"}).json()
    finally:
        watch.stop()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        if not args.keep and args.data is None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)

    lat_wall = result.get("lat", [])
    lat, wall = sorted(lat_wall[:-1]), (lat_wall[-1] if lat_wall else float("nan"))
    idle_lat, idle_wall = idle_lat[:-1], idle_lat[-1]
    q = statistics.quantiles(lat, n=100) if len(lat) >= 2 else [float("nan")] * 99
    n_done = len(anim.get("frames", []))
    print()
    print(f"| rigfit up --workers {args.workers}, {args.frames} frames, budget {args.renders} renders/frame, "
          f"{os.cpu_count()} CPUs | value |")
    print("|---|---|")
    print(f"| POST /rigs (upload + registration) | {t_register:.1f} s |")
    print(f"| POST /jobs (upload + decode {args.frames} frames) | {t_post:.2f} s |")
    print(f"| job end to end (POST /jobs to `done`: {done}) | {t_done:.1f} s |")
    print(f"| frames fitted / s, end to end | {n_done / t_done:.3f} ({n_done} frames in the animation) |")
    print(f"| GET /jobs/{{id}} during the job: {len(lat)} requests from {args.clients} clients, p50 / p95 / max "
          f"(throughput) | {1e3 * q[49]:.1f} / {1e3 * q[94]:.1f} / {1e3 * lat[-1]:.1f} ms ({len(lat) / wall:.0f} req/s) |"
          if lat else "| GET latency | n/a |")
    iq = statistics.quantiles(sorted(idle_lat), n=100)
    print(f"| the same after the job (no fitting running), p50 / p95 / max (throughput) | "
          f"{1e3 * iq[49]:.1f} / {1e3 * iq[94]:.1f} / {1e3 * max(idle_lat):.1f} ms ({len(idle_lat) / idle_wall:.0f} req/s) |")
    for role, rss in sorted(watch.peak.items()):
        print(f"| peak RSS {role} | {rss / 2**20:.0f} MiB |")
    return 0 if done and done.get("state") == "completed" and n_done == args.frames else 1


if __name__ == "__main__":
    raise SystemExit(main())
