#!/usr/bin/env python3
"""Render-pool benchmark (not a test): the broker as its own process (`rigfit broker`), real and fake workers.

    .venv/bin/python bench/pool.py [--quick] [--out results.jsonl] [--fake-procs 1]

1. Real workers: 1, then 2 `rigfit renderer` processes, the sample rig (registered into a temp dir), batches
   of 8 fresh random poses (bench/render.py's random_pose) through rigfit_proto.client.RenderPool:
   throughput with render_batches (window 64), batch latency with one batch in flight at a time.
2. Broker overhead: 8, 16, 32 FAKE workers (bench/fake_pool.py: many DEALERs in one poll loop, instant
   REPLY of one 8x8x3 image per pose), 1 pose per batch. Throughput with many batches in flight, from a raw
   DEALER client (requests pre-encoded once by framing.encode, only request_id changes) and from RenderPool;
   latency one batch at a time through the broker minus the same fake answering a DEALER directly.
   CPU % of broker, client (this process) and fakes during each run (psutil; 100 % = one core).
3. Re-send after a worker's death: 2 fake workers taking DELAY s per pose, broker heartbeat 0.2 s
   (liveness 3): one long batch, SIGKILL the worker holding it, time kill -> the batch starting on the
   other worker (its `start` event) and kill -> its REPLY at the client.
One markdown table per part, with targets. Every wait has a timeout; every child process is stopped on exit,
error, SIGTERM or Ctrl-C. Exit status 1 if a part failed.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import queue
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import zmq
from rigfit_proto import framing
from rigfit_proto.client import RenderPool
from rigfit_proto.messages import RenderRequest, RigRef, Status
from rigfit_proto.pose import Pose

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fake_pool import FAKE_RIG  # noqa: E402
from render import pct, random_pose  # noqa: E402  (bench/render.py)

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "var/sample/sample_rig.blend"
RIGFIT = next((p for p in (Path(sys.executable).with_name("rigfit"), REPO / ".venv/bin/rigfit") if p.exists()),
              Path("rigfit"))
FAKE_POOL = Path(__file__).resolve().with_name("fake_pool.py")
BATCH, THROUGHPUT_TARGET, ADDED_TARGET_MS, PER_WORKER_TARGET = 8, 5000.0, 1.0, 50.0
HB3, LIVENESS, DELAY3, POSES3 = 0.2, 3, 0.15, 8
SMALL_POSE = Pose.model_validate({"bones": {"jaw": {"location": [0.0, 0.0, 0.001]}}})
CHILDREN: list[subprocess.Popen] = []
now = time.perf_counter


# -- child processes ----------------------------------------------------------------------------------------
def spawn(cmd, log, stdout=None) -> subprocess.Popen:
    p = subprocess.Popen([str(c) for c in cmd], stdin=subprocess.DEVNULL, stdout=stdout or log,
                         stderr=log, start_new_session=True, text=stdout is not None)  # Ctrl-C is ours
    CHILDREN.append(p)
    return p


def stop(p: subprocess.Popen, grace_s: float = 5.0) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def start_broker(tmp: Path, name: str, heartbeat_s: float = 1.0) -> tuple[subprocess.Popen, str]:
    log_path = tmp / f"broker-{name}.log"
    with open(log_path, "ab") as log:
        p = spawn([RIGFIT, "broker", "--bind", "tcp://127.0.0.1:*", "--heartbeat", heartbeat_s], log)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and p.poll() is None:
        if m := re.search(r"broker listening on (tcp://\S+)", log_path.read_text(errors="replace")):
            return p, m.group(1)
        time.sleep(0.05)
    raise RuntimeError(f"broker did not start (exit {p.poll()}): {log_path.read_text(errors='replace')[-800:]}")


def start_fakes(tmp: Path, address: str, n: int, procs: int = 1, *args) -> list[subprocess.Popen]:
    sizes = [n // procs + (i < n % procs) for i in range(procs)]
    with open(tmp / "fakes.log", "ab") as log:
        return [spawn([sys.executable, FAKE_POOL, address, "--n", k, *args], log) for k in sizes if k]


def cpu_s(pids) -> float:
    return sum(sum(psutil.Process(p).cpu_times()[:2]) for p in pids)


def timed(fn, groups: dict[str, list[int]]):
    """(fn(), wall s, {group: CPU % over the call, 100 = one core})."""
    before = {k: cpu_s(v) for k, v in groups.items()}
    t = now()
    out = fn()
    wall = now() - t
    return out, wall, {k: 100 * (cpu_s(v) - before[k]) / wall for k, v in groups.items()}


# -- a raw DEALER client: requests pre-encoded once, only request_id changes -------------------------------
class Raw:
    def __init__(self, ctx: zmq.Context, address: str | None = None):
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.linger, self.sock.sndhwm, self.sock.rcvhwm = 0, 100_000, 100_000
        if address:
            self.sock.connect(address)
        else:  # a fake connects to us: the direct path, no broker
            self.sock.bind("tcp://127.0.0.1:*")
        self.address = address or self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        mark = "R" * 16
        hdr = framing.encode(RenderRequest(request_id=mark, rig=RigRef(sha256=FAKE_RIG), poses=[SMALL_POSE]))[0]
        self.pre, self.post = hdr.split(mark.encode())
        self.ids = itertools.count()

    def send(self, header=None) -> str:
        rid = f"{next(self.ids):016d}"
        if header is None:
            self.sock.send(self.pre + rid.encode() + self.post)
        else:
            self.sock.send_multipart(framing.encode(header.model_copy(update={"request_id": rid})))
        return rid

    def recv(self, timeout_s: float) -> dict:
        if not self.sock.poll(int(1000 * timeout_s)):
            raise TimeoutError(f"no message in {timeout_s:.0f} s")
        return framing.peek(self.sock.recv_multipart())

    def answer(self, rid: str, timeout_s: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            h = self.recv(max(0.001, deadline - time.monotonic()))
            if h.get("request_id") == rid:
                if h["type"] != "reply":
                    raise RuntimeError(f"{h['type']} {h.get('code')}: {h.get('message')}")
                return h

    def status(self, timeout_s: float = 5.0) -> dict:
        self.sock.send_multipart(framing.encode(Status()))
        deadline = time.monotonic() + timeout_s
        while (h := self.recv(max(0.001, deadline - time.monotonic())))["type"] != "status":
            pass
        return h

    def round_trips(self, n: int) -> list[float]:
        lat = []
        for _ in range(n):
            t = now()
            self.answer(self.send())
            lat.append(now() - t)
        return lat

    def blast(self, total: int, window: int) -> int:
        sent = done = 0
        while done < total:
            while sent < total and sent - done < window:
                self.send()
                sent += 1
            if not self.sock.poll(10_000):
                raise TimeoutError(f"{sent - done} batches unanswered for 10 s")
            while True:
                try:
                    h = framing.peek(self.sock.recv_multipart(zmq.NOBLOCK))
                except zmq.Again:
                    break
                if h["type"] == "reply":
                    done += 1
                elif h["type"] == "error":
                    raise RuntimeError(f"error {h.get('code')}: {h.get('message')}")
        return done


def wait_workers(ask, n: int, procs, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while (got := ask()) != n:
        if dead := [p.args[:3] for p in procs if p.poll() is not None]:
            raise RuntimeError(f"exited while we waited for {n} workers: {dead}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{got} of {n} workers after {timeout_s:.0f} s")
        time.sleep(0.1)


# -- 1. real Blender workers --------------------------------------------------------------------------------
def part1(args, tmp: Path) -> list[dict]:
    if not SAMPLE.is_file():
        raise RuntimeError(f"{SAMPLE} is missing: run `bash scripts/install.sh`")
    reg, log_path = tmp / "sample-reg", tmp / "register.log"
    with open(log_path, "ab") as log:
        p = spawn([RIGFIT, "register", SAMPLE, "--out", reg], log)
    if p.wait(300) != 0:
        raise RuntimeError(f"register failed: {log_path.read_text(errors='replace')[-1500:]}")
    regj = json.loads((reg / "registration.json").read_text())
    w, h = regj["camera"]["resolution"]
    neutral = {c["name"]: ([0.0] * 3, [1.0, 0.0, 0.0, 0.0]) for c in regj["facial_controls"]}  # identity channels
    rng = np.random.default_rng(args.seed)
    n_lat, n_thr = (3, 6) if args.quick else (20, 40)
    broker, address = start_broker(tmp, "real")
    workers, rows = [], []
    with RenderPool(address, timeout_s=120, window=64) as pool:
        rig = pool.add_rig(reg)
        for k in (1, 2):
            with open(tmp / f"renderer-{k}.log", "ab") as log:
                workers.append(spawn([RIGFIT, "renderer", "--connect", address, "--cache", tmp / f"cache{k}"], log))
            wait_workers(lambda: pool.status().workers, k, [broker, *workers], 180)
            fresh = lambda m: [[random_pose(rng, regj, neutral) for _ in range(BATCH)] for _ in range(m)]  # noqa
            pool.render_batches(rig, fresh(2 * k))  # warm-up: every worker loads the rig
            lat = []
            for poses in fresh(n_lat):
                t = now()
                images = pool.render(rig, poses)
                lat.append(now() - t)
                assert len(images) == BATCH and all(im.shape == (h, w, 3) for im in images), images[0].shape
            groups = {"broker": [broker.pid], "workers": [w.pid for w in workers]}
            out, wall, cpu = timed(lambda: pool.render_batches(rig, fresh(n_thr)), groups)
            assert len(out) == n_thr and all(len(b) == BATCH for b in out)
            rows.append({"part": 1, "workers": k, "batch": BATCH, "batches_throughput": n_thr, "batches_latency": n_lat,
                         "renders_per_s": n_thr * BATCH / wall, "batches_per_s": n_thr / wall,
                         "batch_p50_ms": pct(lat, 50), "batch_p95_ms": pct(lat, 95), "broker_cpu": cpu["broker"],
                         "workers_cpu": cpu["workers"], "target_renders_per_s": PER_WORKER_TARGET * k})
    for p in (*workers, broker):
        stop(p)
    return rows


# -- 2. broker overhead with fake workers -------------------------------------------------------------------
def part2(args, tmp: Path, ctx: zmq.Context) -> list[dict]:
    n_lat, n_raw, n_pool, window = (200, 2000, 1000, 256) if args.quick else (2000, 20000, 10000, 256)
    me = [os.getpid()]
    direct = Raw(ctx)  # the fake connects to this DEALER: no broker in between
    fakes = start_fakes(tmp, direct.address, 1, 1)
    while direct.recv(30)["type"] != "ready":
        pass
    direct.round_trips(100)
    lat, _, cpu = timed(lambda: direct.round_trips(n_lat), {"client": me, "fakes": [f.pid for f in fakes]})
    direct_p50 = pct(lat, 50)
    rows = [{"part": 2, "fakes": 1, "client": "raw, direct (no broker)", "in_flight": 1, "batches": n_lat,
             "rtt_p50_ms": direct_p50, "rtt_p95_ms": pct(lat, 95), "client_cpu": cpu["client"],
             "fakes_cpu": cpu["fakes"]}]
    for f in fakes:
        stop(f)
    direct.sock.close()
    for n in (8, 16, 32):
        broker, address = start_broker(tmp, f"fake{n}")
        fakes = start_fakes(tmp, address, n, args.fake_procs)
        raw = Raw(ctx, address)
        wait_workers(lambda: raw.status()["workers"], n, [broker, *fakes], 30)
        groups = {"broker": [broker.pid], "client": me, "fakes": [f.pid for f in fakes]}
        raw.blast(500, 64)  # warm-up
        raw.round_trips(100)
        lat, _, cpu = timed(lambda: raw.round_trips(n_lat), groups)
        base = {"part": 2, "fakes": n, "fake_procs": len(fakes)}
        rows.append({**base, "client": "raw", "in_flight": 1, "batches": n_lat, "rtt_p50_ms": pct(lat, 50),
                     "rtt_p95_ms": pct(lat, 95), "added_p50_ms": pct(lat, 50) - direct_p50,
                     **{f"{k}_cpu": v for k, v in cpu.items()}})
        done, wall, cpu = timed(lambda: raw.blast(n_raw, window), groups)
        rows.append({**base, "client": "raw (pre-encoded)", "in_flight": window, "batches": done,
                     "batches_per_s": done / wall, **{f"{k}_cpu": v for k, v in cpu.items()}})
        with RenderPool(address, timeout_s=30, window=64, context=ctx) as pool:
            batches = [[SMALL_POSE]] * n_pool
            out, wall, cpu = timed(lambda: pool.render_batches(RigRef(sha256=FAKE_RIG), batches), groups)
        assert len(out) == n_pool and all(b[0].shape == (8, 8, 3) for b in out)
        rows.append({**base, "client": "RenderPool", "in_flight": 64, "batches": n_pool,
                     "batches_per_s": n_pool / wall, **{f"{k}_cpu": v for k, v in cpu.items()}})
        raw.sock.close()
        for p in (*fakes, broker):
            stop(p)
    return rows


# -- 3. re-send after a worker's death ----------------------------------------------------------------------
def part3(args, tmp: Path, ctx: zmq.Context) -> list[dict]:
    events: queue.Queue = queue.Queue()

    def fake() -> None:  # a fake worker whose events (stdout) go to `events`
        p = spawn([sys.executable, FAKE_POOL, address, "--n", 1, "--delay", DELAY3, "--heartbeat", HB3, "--events"],
                  log, stdout=subprocess.PIPE)
        fakes[p.pid] = p
        threading.Thread(target=reader, args=(p,), daemon=True).start()

    def reader(p):
        for line in p.stdout:
            t, kind, pid, _, rid = line.split()
            events.put((float(t), kind, int(pid), rid))

    def wait_event(kind, rid, timeout_s=10.0, other_than=None):
        deadline = time.monotonic() + timeout_s
        while True:
            t, k, pid, r = events.get(timeout=max(0.001, deadline - time.monotonic()))
            if k == kind and r == rid and pid != other_than:
                return t, pid

    broker, address = start_broker(tmp, "resend", HB3)
    raw = Raw(ctx, address)
    fakes: dict[int, subprocess.Popen] = {}
    log = open(tmp / "fakes-resend.log", "ab")
    fake(), fake()
    wait_workers(lambda: raw.status()["workers"], 2, [broker, *fakes.values()], 30)
    request = RenderRequest(request_id="x", rig=RigRef(sha256=FAKE_RIG), poses=[SMALL_POSE] * POSES3)
    runs = []
    for _ in range(2 if args.quick else 5):
        rid = raw.send(request)
        _, victim = wait_event("start", rid)
        time.sleep(0.1)
        fakes[victim].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        fakes.pop(victim).wait(5)
        t_start, heir = wait_event("start", rid, other_than=victim)
        raw.answer(rid, 10 + DELAY3 * POSES3)
        t_reply = time.monotonic()
        runs.append({"killed_pid": victim, "resent_to_pid": heir, "kill_to_resent_s": t_start - t_kill,
                     "kill_to_reply_s": t_reply - t_kill})
        fake()  # a replacement, so the next run has 2 workers again
        wait_workers(lambda: raw.status()["workers"], 2, [broker, *fakes.values()], 30)
    raw.sock.close()
    for p in (*fakes.values(), broker):
        stop(p)
    log.close()
    return [{"part": 3, "heartbeat_s": HB3, "liveness": LIVENESS, "delay_s_per_pose": DELAY3, "poses": POSES3,
             "runs": runs}]


# -- tables -------------------------------------------------------------------------------------------------
def num(row, key, spec=".1f") -> str:
    return format(row[key], spec) if isinstance(row.get(key), (int, float)) else "-"


def table1(rows) -> None:
    print(f"### 1. Real Blender workers: sample rig, batches of {BATCH} fresh random poses, RenderPool\n")
    print("| workers | renders/s | batches/s | p50 ms/batch | p95 ms/batch | batches (throughput / latency) | "
          "broker CPU % | workers CPU % | target renders/s | met |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for r in rows:
        met = "MET" if r["renders_per_s"] >= r["target_renders_per_s"] else "NOT MET"
        print(f"| {r['workers']} | {num(r, 'renders_per_s')} | {num(r, 'batches_per_s', '.2f')} | "
              f"{num(r, 'batch_p50_ms')} | {num(r, 'batch_p95_ms')} | {r['batches_throughput']} / {r['batches_latency']} "
              f"| {num(r, 'broker_cpu', '.0f')} | {num(r, 'workers_cpu', '.0f')} | >= {r['target_renders_per_s']:.0f} "
              f"({PER_WORKER_TARGET:.0f} per worker, bench/render.py) | {met} |")
    print("\nThroughput: render_batches, window 64; latency: one batch in flight (pool.render). "
          f"{os.cpu_count()} CPUs shared by the workers, the broker and this client.\n")


def table2(rows) -> None:
    print("### 2. Broker overhead: FAKE workers answering at once, 1 pose per batch\n")
    print("| fake workers | client | in flight | batches | batches/s | p50 RTT ms | p95 RTT ms | broker added p50 ms "
          "| broker CPU % | client CPU % | fakes CPU % | target | met |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for r in rows:
        if "batches_per_s" in r:
            target, ok = f">= {THROUGHPUT_TARGET:.0f} batches/s", r["batches_per_s"] >= THROUGHPUT_TARGET
        elif "added_p50_ms" in r:
            target, ok = f"added < {ADDED_TARGET_MS:.0f} ms", r["added_p50_ms"] < ADDED_TARGET_MS
        else:
            target, ok = "(baseline)", None
        print(f"| {r['fakes']} | {r['client']} | {r['in_flight']} | {r['batches']} | {num(r, 'batches_per_s', '.0f')} "
              f"| {num(r, 'rtt_p50_ms', '.3f')} | {num(r, 'rtt_p95_ms', '.3f')} | {num(r, 'added_p50_ms', '.3f')} | "
              f"{num(r, 'broker_cpu', '.0f')} | {num(r, 'client_cpu', '.0f')} | {num(r, 'fakes_cpu', '.0f')} | {target} "
              f"| {'-' if ok is None else 'MET' if ok else 'NOT MET'} |")
    for r in rows:
        if "batches_per_s" in r:
            busiest = max(("broker", "client", "fakes"), key=lambda k: r.get(f"{k}_cpu", 0))
            print(f"\n{r['fakes']} fakes, {r['client']}: busiest process: {busiest} "
                  f"({r[busiest + '_cpu']:.0f} % of one core)", end="")
    print("\n\nThe raw client pre-encodes its REQUEST (framing.encode once, only request_id changes): its rows "
          "measure the broker; RenderPool rows include pydantic encode/decode and its bookkeeping. Added latency = "
          "p50 round trip via the broker - p50 round trip of the same fake answering a DEALER directly.\n")


def table3(row) -> None:
    expected, lo, hi = HB3 * LIVENESS, HB3 * (LIVENESS - 1), HB3 * (LIVENESS + 1) + 0.05
    runs = row["runs"]
    print(f"### 3. Re-send after a worker's death: 2 fake workers, {POSES3} poses x {DELAY3} s per batch, SIGKILL "
          f"~0.1 s into it; broker heartbeat {HB3} s x liveness {LIVENESS}\n")
    print("| statistic | runs | kill -> re-sent start s | kill -> reply s | expected re-send s | met |")
    print("|---|---:|---:|---:|---|---|")
    for name, f in (("min", min), ("median", statistics.median), ("max", max)):
        resent = f([r["kill_to_resent_s"] for r in runs])
        reply = f([r["kill_to_reply_s"] for r in runs])
        ok = lo <= resent <= hi
        print(f"| {name} | {len(runs)} | {resent:.3f} | {reply:.3f} | ~{expected:.2f} (window {lo:.2f}-{hi:.2f}: "
              f"last heartbeat up to {HB3} s before the kill, purge every {HB3} s) | {'MET' if ok else 'NOT MET'} |")
    print(f"\nkill -> reply = re-send delay + the batch again on the other worker ({POSES3 * DELAY3:.2f} s).\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (smoke test)")
    ap.add_argument("--out", type=Path, help="append one JSON row per table row")
    ap.add_argument("--fake-procs", type=int, default=1, choices=(1, 2), help="processes for the fake workers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="1,2,3", help="which parts to run, e.g. 2,3")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks below
    results, failed = {}, []
    ctx = zmq.Context()
    with tempfile.TemporaryDirectory(prefix="rigfit-pool-bench-") as tmp:
        try:
            for part, fn in ((1, lambda: part1(args, Path(tmp))), (2, lambda: part2(args, Path(tmp), ctx)),
                             (3, lambda: part3(args, Path(tmp), ctx))):
                if str(part) not in args.parts.split(","):
                    continue
                print(f"[pool] part {part} ...", file=sys.stderr, flush=True)
                try:
                    results[part] = fn()
                except Exception as e:  # noqa: BLE001 - report the part and go on with the others
                    failed.append(part)
                    print(f"[pool] part {part} FAILED: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                finally:
                    for p in CHILDREN:
                        stop(p, 5)
        finally:  # before the temp dir goes: children may still write logs there
            for p in CHILDREN:
                stop(p, 5)
            ctx.destroy(linger=0)
    meta = {"bench": "pool", "quick": args.quick, "cpus": os.cpu_count(), "host": platform.node(),
            "loadavg_1m": round(os.getloadavg()[0], 2), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if args.out:
        with open(args.out, "a", encoding="utf-8") as f:
            f.writelines(json.dumps({**meta, **r}) + "\n" for rows in results.values() for r in rows)
    print(f"\nrender-pool benchmark{' (--quick)' if args.quick else ''}: broker = `rigfit broker` process, "
          f"{os.cpu_count()} CPUs, {platform.node()}, load average now {os.getloadavg()[0]:.2f}\n")
    for part, show in ((1, table1), (2, table2), (3, lambda rows: table3(rows[0]))):
        if part in results:
            show(results[part])
    if failed:
        print(f"FAILED parts: {', '.join(map(str, failed))}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
