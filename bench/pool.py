#!/usr/bin/env python3
"""Render-pool benchmark (not a test): the broker as its own process (`rigfit broker`), real and fake workers.

    .venv/bin/python bench/pool.py [--quick] [--out results.jsonl] [--fake-procs 1|2] [--parts 1,2,3]

1. Real workers: 1, then 2 `rigfit renderer`s, the sample rig (registered into a temp dir), batches of 8 fresh
   random poses (bench/render.py's random_pose) through RenderPool: throughput with render_batches (window
   64), batch latency with one batch in flight (pool.render).
2. Broker overhead: 8, 16, 32 FAKE workers (bench/fake_pool.py, answering at once), 1 pose per batch:
   throughput from the raw client (pre-encoded requests: measures the broker) and from RenderPool; latency
   one batch in flight via the broker minus the same fake answering a DEALER directly; CPU % (psutil, 100 =
   one core) of the broker, this client, the fakes and the whole machine (other users included).
3. Re-send after a worker's death: 2 fakes taking DELAY3 s per pose, broker heartbeat 0.2 s x liveness 3; one
   long batch, SIGKILL the worker holding it; kill -> the batch starting on the other worker (the fake's
   `start` event, CLOCK_MONOTONIC) and kill -> its REPLY at the client.
One markdown table per part, with targets. Every wait has a timeout; every child process is stopped on exit,
error, SIGTERM or Ctrl-C. Exit status 1 if a part failed.
"""
from __future__ import annotations

import argparse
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
from rigfit_proto.client import RenderPool
from rigfit_proto.messages import RenderRequest, RigRef

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fake_pool import FAKE_RIG, SMALL_POSE, RawClient  # noqa: E402
from render import pct, random_pose, stop  # noqa: E402  (bench/render.py)

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "var/sample/sample_rig.blend"
RIGFIT = next((p for p in (Path(sys.executable).with_name("rigfit"), REPO / ".venv/bin/rigfit") if p.exists()),
              Path("rigfit"))
FAKE_POOL = Path(__file__).resolve().with_name("fake_pool.py")
BATCH, PER_WORKER_TARGET, THROUGHPUT_TARGET, ADDED_TARGET_MS = 8, 50.0, 5000.0, 1.0
HB3, LIVENESS, DELAY3, POSES3 = 0.2, 3, 0.15, 8
CHILDREN: list[subprocess.Popen] = []
now = time.perf_counter


# -- child processes and CPU ------------------------------------------------------------------------------
def spawn(cmd, log_path: Path, stdout=None) -> subprocess.Popen:
    with open(log_path, "ab") as log:  # start_new_session: our Ctrl-C does not hit it; we stop it ourselves
        p = subprocess.Popen([str(c) for c in cmd], stdin=subprocess.DEVNULL, stdout=stdout or log, stderr=log,
                             start_new_session=True, text=stdout is not None)
    CHILDREN.append(p)
    return p


def start_broker(tmp: Path, name: str, heartbeat_s: float = 1.0) -> tuple[subprocess.Popen, str]:
    log = tmp / f"broker-{name}.log"
    p = spawn([RIGFIT, "broker", "--bind", "tcp://127.0.0.1:*", "--heartbeat", heartbeat_s], log)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and p.poll() is None:
        if m := re.search(r"broker listening on (tcp://\S+)", log.read_text(errors="replace")):
            return p, m.group(1)
        time.sleep(0.05)
    raise RuntimeError(f"broker did not start (exit {p.poll()}): {log.read_text(errors='replace')[-800:]}")


def start_fakes(tmp: Path, address: str, n: int, procs: int = 1, *extra, stdout=None) -> list[subprocess.Popen]:
    sizes = [n // procs + (i < n % procs) for i in range(procs)]
    return [spawn([sys.executable, FAKE_POOL, address, "--n", k, *extra], tmp / "fakes.log", stdout) for k in sizes]


def wait_workers(ask, n: int, procs, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while (got := ask()) != n:
        if dead := [p.args[:3] for p in procs if p.poll() is not None]:
            raise RuntimeError(f"exited while we waited for {n} workers: {dead}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{got} of {n} workers after {timeout_s:.0f} s")
        time.sleep(0.1)


def cpu_s(pids) -> float:
    if pids is None:  # the whole machine: busy = all - idle - iowait (guest time is already in user)
        t = psutil.cpu_times()
        return sum(t) - sum(getattr(t, k, 0.0) for k in ("idle", "iowait", "guest", "guest_nice"))
    return sum(sum(psutil.Process(p).cpu_times()[:2]) for p in pids)


def timed(fn, groups: dict[str, list[int]]):
    """(fn(), wall s, {group_cpu: CPU % during the call, 100 = one core}); group "machine" is everything."""
    groups = {**groups, "machine": None}
    before = {k: cpu_s(v) for k, v in groups.items()}
    t = now()
    out = fn()
    wall = now() - t
    return out, wall, {f"{k}_cpu": 100 * (cpu_s(v) - before[k]) / wall for k, v in groups.items()}


# -- 1. real Blender workers ------------------------------------------------------------------------------
def part1(args, tmp: Path) -> list[dict]:
    if not SAMPLE.is_file():
        raise RuntimeError(f"{SAMPLE} is missing: run `bash scripts/install.sh`")
    reg = tmp / "sample-reg"
    if spawn([RIGFIT, "register", SAMPLE, "--out", reg], tmp / "register.log").wait(300) != 0:
        raise RuntimeError(f"register failed: {(tmp / 'register.log').read_text(errors='replace')[-1500:]}")
    regj = json.loads((reg / "registration.json").read_text())
    w, h = regj["camera"]["resolution"]
    neutral = {c["name"]: (n["location"], n["rotation_quaternion"]) if (n := c.get("neutral")) else  # recorded,
               ([0.0] * 3, [1.0, 0.0, 0.0, 0.0]) for c in regj["facial_controls"]}  # else the sample's identity
    rng = np.random.default_rng(args.seed)
    fresh = lambda m: [[random_pose(rng, regj, neutral) for _ in range(BATCH)] for _ in range(m)]  # noqa: E731
    n_lat, n_thr = (3, 6) if args.quick else (20, 40)
    broker, address = start_broker(tmp, "real")
    workers, rows = [], []
    with RenderPool(address, timeout_s=120, window=64) as pool:
        rig = pool.add_rig(reg)
        for k in (1, 2):
            workers.append(spawn([RIGFIT, "renderer", "--connect", address, "--cache", tmp / f"cache{k}"],
                                 tmp / f"renderer-{k}.log"))
            wait_workers(lambda: pool.status().workers, k, [broker, *workers], 180)
            pool.render_batches(rig, fresh(2 * k))  # warm-up: every worker loads the rig
            lat = []
            for poses in fresh(n_lat):
                t = now()
                images = pool.render(rig, poses)
                lat.append(now() - t)
                assert len(images) == BATCH and all(im.shape == (h, w, 3) for im in images), images[0].shape
            groups = {"broker": [broker.pid], "workers": [p.pid for p in workers]}
            out, wall, cpu = timed(lambda: pool.render_batches(rig, fresh(n_thr)), groups)
            assert len(out) == n_thr and all(len(b) == BATCH for b in out)
            rows.append({"part": 1, "workers": k, "batch": BATCH, "batches_throughput": n_thr, "batches_latency": n_lat,
                         "renders_per_s": n_thr * BATCH / wall, "batches_per_s": n_thr / wall, **cpu,
                         "batch_p50_ms": pct(lat, 50), "batch_p95_ms": pct(lat, 95),
                         "target_renders_per_s": PER_WORKER_TARGET * k})
    return rows


# -- 2. broker overhead with fake workers -----------------------------------------------------------------
def part2(args, tmp: Path, ctx: zmq.Context) -> list[dict]:
    n_lat, n_raw, n_pool, window = (200, 2000, 1000, 256) if args.quick else (2000, 20000, 10000, 256)
    direct = RawClient(ctx)  # the fake connects to this DEALER: no broker in between
    [fake] = start_fakes(tmp, direct.address, 1)
    while direct.recv(30)["type"] != "ready":
        pass
    direct.round_trips(100)
    lat = direct.round_trips(n_lat)
    direct_p50 = pct(lat, 50)
    rows = [{"part": 2, "fakes": 1, "client": "raw, direct (no broker)", "in_flight": 1, "batches": n_lat,
             "rtt_p50_ms": direct_p50, "rtt_p95_ms": pct(lat, 95)}]
    stop(fake)
    direct.sock.close()
    for n in (8, 16, 32):
        broker, address = start_broker(tmp, f"fake{n}")
        fakes = start_fakes(tmp, address, n, args.fake_procs)
        raw = RawClient(ctx, address)
        wait_workers(lambda: raw.status()["workers"], n, [broker, *fakes], 30)
        groups = {"broker": [broker.pid], "client": [os.getpid()], "fakes": [f.pid for f in fakes]}
        base = {"part": 2, "fakes": n, "fake_procs": len(fakes)}
        raw.blast(500, 64)  # warm-up
        raw.round_trips(100)
        lat = raw.round_trips(n_lat)
        rows.append({**base, "client": "raw", "in_flight": 1, "batches": n_lat, "rtt_p50_ms": pct(lat, 50),
                     "rtt_p95_ms": pct(lat, 95), "added_p50_ms": pct(lat, 50) - direct_p50})
        done, wall, cpu = timed(lambda: raw.blast(n_raw, window), groups)
        rows.append({**base, "client": "raw (pre-encoded)", "in_flight": window, "batches": done,
                     "batches_per_s": done / wall, **cpu})
        with RenderPool(address, timeout_s=30, window=64, context=ctx) as pool:
            out, wall, cpu = timed(lambda: pool.render_batches(RigRef(sha256=FAKE_RIG), [[SMALL_POSE]] * n_pool),
                                   groups)
        assert len(out) == n_pool and all(b[0].shape == (8, 8, 3) for b in out)
        rows.append({**base, "client": "RenderPool", "in_flight": 64, "batches": n_pool,
                     "batches_per_s": n_pool / wall, **cpu})
        raw.sock.close()
        for p in (*fakes, broker):
            stop(p)
    for r in (r for r in rows if "batches_per_s" in r):
        r["broker_us_per_batch"] = 1e4 * r["broker_cpu"] / r["batches_per_s"]  # the broker's CPU time per batch
    return rows


# -- 3. re-send after a worker's death --------------------------------------------------------------------
def part3(args, tmp: Path, ctx: zmq.Context) -> list[dict]:
    events: queue.Queue = queue.Queue()  # (monotonic, kind, pid, request id) from every fake's stdout

    def fake() -> None:
        [p] = start_fakes(tmp, address, 1, 1, "--delay", DELAY3, "--heartbeat", HB3, "--events", stdout=subprocess.PIPE)
        fakes[p.pid] = p
        threading.Thread(target=lambda: [events.put((float(t), k, int(pid), rid))
                                         for t, k, pid, _, rid in map(str.split, p.stdout)], daemon=True).start()

    def wait_event(kind, rid, other_than=None, timeout_s=10.0):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                t, k, pid, r = events.get(timeout=max(0.001, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"no {kind} event for request {rid} in {timeout_s:.0f} s") from None
            if k == kind and r == rid and pid != other_than:
                return t, pid

    broker, address = start_broker(tmp, "resend", HB3)
    raw, fakes = RawClient(ctx, address), {}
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
        runs.append({"killed_pid": victim, "resent_to_pid": heir, "kill_to_resent_s": t_start - t_kill,
                     "kill_to_reply_s": time.monotonic() - t_kill})
        fake()  # a replacement: the next run has 2 workers again
        wait_workers(lambda: raw.status()["workers"], 2, [broker, *fakes.values()], 30)
    raw.sock.close()
    row = {"part": 3, "heartbeat_s": HB3, "liveness": LIVENESS, "delay_s_per_pose": DELAY3, "runs": runs}
    for key in ("kill_to_resent_s", "kill_to_reply_s"):
        for name, f in (("min", min), ("median", statistics.median), ("max", max)):
            row[f"{key}_{name}"] = f([r[key] for r in runs])
    return [row]


# -- tables -----------------------------------------------------------------------------------------------
def num(row, key, spec=".1f") -> str:
    return format(row[key], spec) if isinstance(row.get(key), (int, float)) else "-"


def table1(rows) -> None:
    print(f"### 1. Real Blender workers: sample rig, batches of {BATCH} fresh random poses, RenderPool\n")
    print("| workers | renders/s | batches/s | p50 ms/batch | p95 ms/batch | batches (throughput / latency) | "
          "broker CPU % | workers CPU % | machine CPU % | target renders/s | met |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for r in rows:
        print(f"| {r['workers']} | {num(r, 'renders_per_s')} | {num(r, 'batches_per_s', '.2f')} | "
              f"{num(r, 'batch_p50_ms')} | {num(r, 'batch_p95_ms')} | {r['batches_throughput']} / {r['batches_latency']} "
              f"| {num(r, 'broker_cpu', '.0f')} | {num(r, 'workers_cpu', '.0f')} | {num(r, 'machine_cpu', '.0f')} | "
              f">= {r['target_renders_per_s']:.0f} ({PER_WORKER_TARGET:.0f}/worker, bench/render.py's) | "
              f"{'MET' if r['renders_per_s'] >= r['target_renders_per_s'] else 'NOT MET'} |")
    print(f"\nThroughput: render_batches (window 64); latency: one batch in flight. {os.cpu_count()} CPUs shared by "
          "the workers, the broker, this client and anything else running (machine CPU %, 100 = one core).\n")


def bottleneck(r) -> str:
    if r["machine_cpu"] >= 85 * (os.cpu_count() or 1):
        others = r["machine_cpu"] - r["broker_cpu"] - r["client_cpu"] - r["fakes_cpu"]
        return f"all CPUs busy (machine {r['machine_cpu']:.0f} %, other processes {max(0, others):.0f} %)"
    busiest = max(("broker", "client", "fakes"), key=lambda k: r[f"{k}_cpu"])
    return f"{busiest} ({r[busiest + '_cpu']:.0f} %)" if r[f"{busiest}_cpu"] >= 85 else "latency (1 batch per worker)"


def table2(rows) -> None:
    print("### 2. Broker overhead: FAKE workers answering at once, 1 pose per batch\n")
    print("| fake workers | client | in flight | batches | batches/s | p50 RTT ms | p95 RTT ms | broker added p50 ms | "
          "broker CPU % | broker CPU us/batch | client CPU % | fakes CPU % | machine CPU % | bound by | target | met |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---|")
    for r in rows:
        if "batches_per_s" in r:
            target, ok, bound = f">= {THROUGHPUT_TARGET:.0f} batches/s", r["batches_per_s"] >= THROUGHPUT_TARGET, \
                bottleneck(r)
        elif "added_p50_ms" in r:
            target, ok, bound = f"added < {ADDED_TARGET_MS:.0f} ms", r["added_p50_ms"] < ADDED_TARGET_MS, "-"
        else:
            target, ok, bound = "(baseline)", None, "-"
        print(f"| {r['fakes']} | {r['client']} | {r['in_flight']} | {r['batches']} | {num(r, 'batches_per_s', '.0f')} "
              f"| {num(r, 'rtt_p50_ms', '.3f')} | {num(r, 'rtt_p95_ms', '.3f')} | {num(r, 'added_p50_ms', '.3f')} | "
              f"{num(r, 'broker_cpu', '.0f')} | {num(r, 'broker_us_per_batch', '.0f')} | {num(r, 'client_cpu', '.0f')} | "
              f"{num(r, 'fakes_cpu', '.0f')} | {num(r, 'machine_cpu', '.0f')} | {bound} | {target} | "
              f"{'-' if ok is None else 'MET' if ok else 'NOT MET'} |")
    print("\nraw rows: the request is encoded once (framing.encode; only request_id changes) and replies are read with "
          "framing.peek: they measure the broker. RenderPool rows add its pydantic encode/decode and bookkeeping. broker "
          "CPU us/batch: the broker's CPU time per batch (1e6 / it = the rate one free core would carry). Added latency "
          "= p50 via the broker - p50 of the same fake answering a DEALER directly. CPU %: 100 = one core.\n")


def table3(row) -> None:
    lo, hi = HB3 * (LIVENESS - 1), HB3 * (LIVENESS + 1) + 0.05
    print(f"### 3. Re-send after a worker's death: 2 fake workers, {POSES3} poses x {DELAY3} s per batch, SIGKILL "
          f"0.1 s into it; broker heartbeat {HB3} s x liveness {LIVENESS}\n")
    print("| statistic | runs | kill -> re-sent start s | kill -> reply s | expected re-send s | met |")
    print("|---|---:|---:|---:|---|---|")
    for name in ("min", "median", "max"):
        resent = row[f"kill_to_resent_s_{name}"]
        print(f"| {name} | {len(row['runs'])} | {resent:.3f} | {row[f'kill_to_reply_s_{name}']:.3f} | "
              f"~{HB3 * LIVENESS:.2f} (heartbeat x liveness; {lo:.2f}-{hi:.2f}) | "
              f"{'MET' if lo <= resent <= hi else 'NOT MET'} |")
    print(f"\nThe window: the last heartbeat came up to {HB3} s before the kill and the broker purges every {HB3} s. "
          f"kill -> reply = re-send delay + the whole batch again on the other worker ({POSES3 * DELAY3:.2f} s).\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (smoke test)")
    ap.add_argument("--out", type=Path, help="append one JSON row per table row")
    ap.add_argument("--fake-procs", type=int, default=1, choices=(1, 2), help="processes holding the fake workers")
    ap.add_argument("--parts", default="1,2,3", help="which parts to run, e.g. 2,3")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks below
    parts = {1: lambda: part1(args, tmp), 2: lambda: part2(args, tmp, ctx), 3: lambda: part3(args, tmp, ctx)}
    results, failed, ctx = {}, [], zmq.Context()
    with tempfile.TemporaryDirectory(prefix="rigfit-pool-bench-") as tmp_dir:
        tmp = Path(tmp_dir)
        try:
            for part in [int(p) for p in args.parts.split(",") if p.strip()]:
                print(f"[pool] part {part} ...", file=sys.stderr, flush=True)
                try:
                    results[part] = parts[part]()
                except Exception as e:  # noqa: BLE001 - report the part and go on with the others
                    failed.append(part)
                    print(f"[pool] part {part} FAILED: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                finally:  # also on Ctrl-C / SIGTERM, and before the temp dir goes (children write logs there)
                    for p in CHILDREN:
                        stop(p)
        finally:
            ctx.destroy(linger=0)
    meta = {"bench": "pool", "quick": args.quick, "cpus": os.cpu_count(), "host": platform.node(),
            "loadavg_1m": round(os.getloadavg()[0], 2), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if args.out:
        with open(args.out, "a", encoding="utf-8") as f:
            f.writelines(json.dumps({**meta, **r}) + "\n" for rows in results.values() for r in rows)
    print(f"\nrender-pool benchmark{' (--quick)' if args.quick else ''}: broker = a `rigfit broker` process, "
          f"{os.cpu_count()} CPUs, {platform.node()}, load average now {os.getloadavg()[0]:.2f}\n")
    for part, show in ((1, table1), (2, table2), (3, lambda rows: table3(rows[0]))):
        if part in results:
            show(results[part])
    if failed:
        print(f"FAILED parts: {', '.join(map(str, failed))}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
