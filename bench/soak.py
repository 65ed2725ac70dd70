#!/usr/bin/env python3
"""A bounded soak of `rigfit up` (not a test): mixed good and hostile HTTP requests from concurrent clients.

    .venv/bin/python bench/soak.py [--requests 2000] [--minutes 30] [--clients 8] [--workers 2] [--seed 1]
        [--good-jobs N] [--warmup 200] [--drain-minutes 15] [--rig RIG] [--out FILE.json] [--keep]

1. Builds the hostile corpus (tests/fixtures/make_hostile_inputs.py: rigs, Blender-written rigs, frames) and
   starts `rigfit up --workers W` on a free loopback port with a fresh data directory (RIGFIT_MAX_UPLOAD_MB=16,
   so an oversized body costs 17 MiB; HOME inside the soak's folder); reads the first key it prints and makes
   a second one (`rigfit keys create`) for cross-key requests.
2. Warm-up (not counted in --requests): registers var/sample/sample_rig.blend once, runs one good job to its
   end, sends one request of every kind, then --warmup requests of the mix from C clients (the gateway's RSS
   first rises with concurrency, docs/soak.md); then the "start" sample of every process (RSS, fds).
3. The soak: C clients (threads, one httpx.Client each, 127.0.0.1 only) send the seeded plan of
   bench/soak_mix.py (N requests or M minutes, whichever comes first): cheap reads, hostile requests and
   `--good-jobs` small jobs (2-3 frames of the rig's neutral.png, options {"budget": {"renders": 20}};
   default N / 100). Every answer is checked (soak_mix.check). Processes are sampled every 2 s.
4. Every good job is polled until it ends: `completed`, frames_done == frames_total == frames sent, and its
   JSON animation holds each frame exactly once. Then the "end" sample, SIGINT, and no child may be left.
5. Prints the request table, the process table and `soak: PASS` or `soak: FAIL (reasons)`; exit 0 / 1.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import psutil

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(BENCH.parent / "tests" / "fixtures"))
import api  # noqa: E402  (bench/api.py: start_up)
import make_hostile_inputs  # noqa: E402
import soak_mix  # noqa: E402
import soak_report  # noqa: E402
from hostile_cases import server_roots  # noqa: E402  (tests/api, on the path through soak_mix)
from soak_procs import ProcessWatch  # noqa: E402

REPO = BENCH.parent
SAMPLE = REPO / "var" / "sample" / "sample_rig.blend"
ENDED = ("completed", "failed", "cancelled")


def build_corpus(folder: Path) -> dict[str, Path]:
    files = make_hostile_inputs.rig_cases(folder / "rigs")
    proc = subprocess.run([sys.executable, str(REPO / "tests/fixtures/make_hostile_inputs.py"), "--out", str(folder),
                           "--blender"], capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise SystemExit(f"the Blender-written corpus cases failed:\n{proc.stderr[-3000:]}")
    return files | {p.name: p for p in (folder / "rigs").iterdir()}


def send(client: httpx.Client, ctx: soak_mix.Context, req: soak_mix.Req, index: int) -> dict:
    headers = dict(req.headers)
    key = {"own": ctx.key, "other": ctx.other_key}.get(req.key, req.key)
    if key is not None:
        headers["X-API-Key"] = key
    t0 = time.perf_counter()
    try:
        r = client.request(req.method, req.url, params=req.params, data=req.data, files=req.files, headers=headers)
        ms = 1e3 * (time.perf_counter() - t0)
    except httpx.HTTPError as e:
        ms = 1e3 * (time.perf_counter() - t0)
        return {"i": index, "kind": req.kind, "status": 0, "code": None, "ms": ms,
                "problems": [f"transport {type(e).__name__}: {str(e)[:200]}"]}
    ctype = r.headers.get("content-type", "")
    text = r.text if ("json" in ctype or ctype.startswith("text/")) else None
    code, problems = soak_mix.check(req, r.status_code, ctype, text, ctx.roots)
    if req.frames and r.status_code == 202:
        body = r.json()
        ctx.add_job(body["id"], req.frames)
        if body.get("frames_total") != req.frames or body.get("state") != "queued":
            problems.append(f"job accepted as {body.get('state')} with {body.get('frames_total')} frames, sent {req.frames}")
    return {"i": index, "kind": req.kind, "status": r.status_code, "code": code, "ms": ms, "problems": problems}


def run_clients(base: str, ctx: soak_mix.Context, kinds: list[str], seed: int, clients: int,
                deadline: float, at_half=None) -> list[dict]:
    """The plan, shared by `clients` threads, until it is done or `deadline` (monotonic) has passed;
    `at_half()` is called once half the plan has been answered."""
    todo, lock, results = iter(enumerate(kinds)), threading.Lock(), []

    def client() -> None:
        with httpx.Client(base_url=base, timeout=httpx.Timeout(600, connect=30)) as c:
            while True:
                with lock:
                    item = next(todo, None) if time.monotonic() < deadline else None
                if item is None:
                    return
                index, name = item
                result = send(c, ctx, soak_mix.build(name, ctx, seed, index), index)
                with lock:
                    results.append(result)
                    half = at_half is not None and len(results) == len(kinds) // 2
                if half:
                    at_half()

    threads = [threading.Thread(target=client, name=f"soak-client-{i}") for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sorted(results, key=lambda r: r["i"])


def drain(c: httpx.Client, jobs: list[tuple[str, int]], minutes: float) -> list[dict]:
    """Poll every good job until it ends (or the drain time is up); check it completed each frame once."""
    deadline, out = time.monotonic() + 60 * minutes, []
    for job_id, sent in jobs:
        job = c.get(f"/jobs/{job_id}").json()
        while job.get("state") not in ENDED and time.monotonic() < deadline:
            time.sleep(2)
            job = c.get(f"/jobs/{job_id}").json()
        problems = []
        if job.get("state") != "completed":
            problems.append(f"state {job.get('state')}")
        if not (job.get("frames_done") == job.get("frames_total") == sent) or job.get("frames_failed"):
            problems.append(f"frames done {job.get('frames_done')} / total {job.get('frames_total')} / "
                            f"failed {job.get('frames_failed')}, sent {sent}")
        if job.get("state") in ENDED:
            anim = c.get(f"/jobs/{job_id}/animation", params={"format": "json"})
            doc = anim.json() if anim.status_code == 200 else {}
            frames = [f.get("frame") for f in doc.get("frames", [])]
            if frames != list(range(sent)) or len({f.get("source") for f in doc.get("frames", [])}) != sent:
                problems.append(f"animation frames {frames} (sources {[f.get('source') for f in doc.get('frames', [])]}), "
                                f"expected 0..{sent - 1} once each")
            if doc.get("partial"):
                problems.append("the animation of an ended job says partial")
        out.append({"id": job_id, "frames": sent, "state": job.get("state"), "problems": problems,
                    "seconds": (job.get("finished_at") or 0) - (job.get("created_at") or 0)})
    return out


def warm_up(base: str, ctx: soak_mix.Context, seed: int, requests: int, clients: int) -> list[dict]:
    """One good job to its end, one request of every kind (hostile Blender rigs included), then `requests`
    of the mix (no good job) from `clients` clients: the gateway's working set under concurrent load (more of
    its thread pool busy at once) is reached before the start sample instead of being counted as growth."""
    results = run_clients(base, ctx, ["good_job"], seed, 1, float("inf"))
    with httpx.Client(base_url=base, headers={"X-API-Key": ctx.key}, timeout=600) as c:
        drain(c, list(ctx.jobs), 10)  # checked with the others at the end
    kinds = [k for k, (group, weight, _) in soak_mix.KINDS.items() if weight > 0]
    results += run_clients(base, ctx, kinds, seed + 1, 1, float("inf"))
    return results + run_clients(base, ctx, soak_mix.plan(requests, 0, seed + 2), seed + 2, clients, float("inf"))


def stop_stack(proc: subprocess.Popen, watch: ProcessWatch) -> dict:
    """SIGINT, its exit code within 60 s, and the children that outlived it (killed then)."""
    kids = watch.children()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait(timeout=10)
    _gone, alive = psutil.wait_procs(kids, timeout=10)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    return {"rc": rc, "stop_s": round(time.monotonic() - t0, 1), "children": len(kids),
            "left": [f"{p.pid}" for p in alive]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=2000)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2, help="render workers of rigfit up (trainers: as many)")
    ap.add_argument("--good-jobs", type=int, default=None, help="good jobs in the plan (default requests / 100, >= 1)")
    ap.add_argument("--warmup", type=int, default=200, help="mixed requests at full concurrency before the start sample")
    ap.add_argument("--drain-minutes", type=float, default=15.0, help="how long to wait for the good jobs to end")
    ap.add_argument("--rig", type=Path, default=SAMPLE, help="the good jobs' rig (default the sample rig)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="write the raw numbers as JSON")
    ap.add_argument("--keep", action="store_true", help="keep the soak's folder (data directory, corpus, log)")
    args = ap.parse_args(argv)
    good = args.good_jobs if args.good_jobs is not None else max(1, round(args.requests / 100))
    kinds = soak_mix.plan(args.requests, good, args.seed)

    tmp = Path(tempfile.mkdtemp(prefix="rigfit-soak-"))
    t_begin = time.monotonic()
    corpus = build_corpus(tmp / "corpus")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIGFIT_")}
    env |= {"HOME": str(tmp / "home"), "RIGFIT_MAX_UPLOAD_MB": str(soak_mix.UPLOAD_LIMIT_MB)}
    (tmp / "home").mkdir()
    data = tmp / "data"
    proc, base, key, log = api.start_up(data, args.workers, env=env)
    watch = ProcessWatch(proc.pid).start()
    watch.mark("boot")
    report: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "good_jobs_planned": good,
                    "cpus": os.cpu_count()}
    try:
        other = subprocess.run([str(api.RIGFIT), "keys", "create", "mallory", "--data", str(data)],
                               capture_output=True, text=True, env=env, timeout=60, check=True).stdout.strip()
        with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=900) as c:
            t0 = time.monotonic()
            r = c.post("/rigs", files={"file": (args.rig.name, args.rig.read_bytes())})
            if r.status_code != 201:
                raise SystemExit(f"POST /rigs of the sample rig: {r.status_code} {r.text[:500]}")
            rig = r.json()
            report["register_s"] = round(time.monotonic() - t0, 1)
            neutral = c.get(f"/rigs/{rig['id']}/neutral.png").content
        (tmp / "neutral.png").write_bytes(neutral)
        corpus |= make_hostile_inputs.frame_cases(tmp / "corpus" / "frames", tmp / "neutral.png")
        bone = next(b["name"] for b in rig["registration"]["facial_controls"] if b.get("impact_map"))
        ctx = soak_mix.Context(key=key, other_key=other, rig_id=rig["id"], bone=bone, neutral=neutral,
                               rig_file=args.rig, corpus=corpus, roots=server_roots(tmp, data))
        t0 = time.monotonic()
        report["warmup"] = warm_up(base, ctx, args.seed + 1000, args.warmup, args.clients)
        report["warmup_s"] = round(time.monotonic() - t0, 1)
        watch.mark("start")
        t0 = time.monotonic()
        report["requests"] = run_clients(base, ctx, kinds, args.seed, args.clients, t0 + 60 * args.minutes,
                                         at_half=lambda: watch.mark("mid"))
        report["soak_s"] = round(time.monotonic() - t0, 1)
        t0 = time.monotonic()
        with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=120) as c:
            report["jobs"] = drain(c, list(ctx.jobs), args.drain_minutes)
        report["drain_s"] = round(time.monotonic() - t0, 1)
        time.sleep(3)  # let the last frame's leases and connections settle before the end sample
        watch.mark("end")
    finally:
        watch.stop()
        report["stop"] = stop_stack(proc, watch)
        report["processes"] = watch.table("start", "end")
        report["log_tracebacks"] = sum("Traceback" in line for line in log)
        report["log_internal_errors"] = sum("internal error" in line for line in log)
        report["total_s"] = round(time.monotonic() - t_begin, 1)
        (tmp / "up.log").write_text("".join(log))
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    verdict = soak_report.verdict(report)
    soak_report.print_tables(report)
    print(verdict)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report | {"verdict": verdict}, indent=1))
    return 0 if verdict == "soak: PASS" else 1


if __name__ == "__main__":
    raise SystemExit(main())
