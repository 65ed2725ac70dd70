"""The soak's tables and verdict (bench/soak.py): requests by kind, the processes, PASS or FAIL with reasons.

Limits: no bad answer (a 5xx, an unexpected status or code, a malformed body, a traceback or server path, a
transport error), every good job completed with each frame once, the RSS of every long-lived process within
+10% of its start sample, its fds within max(+8, +10%), no long-lived process gone or new (a crash and
restart), `rigfit up` exiting 0 on SIGINT with no child left.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

import soak_mix

RSS_GROWTH_PCT = 10.0
FD_SLACK = 8


def _bad(report: dict) -> list[dict]:
    return [r for r in report.get("warmup", []) + report.get("requests", []) if r["problems"]]


def verdict(report: dict) -> str:
    reasons = []
    bad = _bad(report)
    if bad:
        reasons.append(f"{len(bad)} bad answers ({', '.join(sorted({r['kind'] for r in bad}))})")
    if not report.get("requests"):
        reasons.append("no soak request was sent")
    jobs = report.get("jobs", [])
    failed = [j for j in jobs if j["problems"]]
    if not jobs:
        reasons.append("no good job was checked")
    if failed:
        reasons.append(f"{len(failed)} of {len(jobs)} good jobs not completed exactly once")
    for p in report.get("processes", []):
        name = f"{p['role']}[{p['pid']}]"
        if p["rss_start_mib"] is None:
            reasons.append(f"{name} started during the soak (a restart?)")
        elif p["rss_end_mib"] is None:
            reasons.append(f"{name} gone before the end")
        else:
            if p["growth_pct"] > RSS_GROWTH_PCT:
                reasons.append(f"RSS of {name} grew {p['growth_pct']:.1f}%")
            if p["fds_end"] > p["fds_start"] + max(FD_SLACK, 0.1 * p["fds_start"]):
                reasons.append(f"fds of {name} grew {p['fds_start']} -> {p['fds_end']}")
    stop = report.get("stop", {})
    if stop.get("rc") != 0:
        reasons.append(f"rigfit up exited {stop.get('rc')} on SIGINT")
    if stop.get("left"):
        reasons.append(f"children left after SIGINT: {', '.join(stop['left'])}")
    return "soak: PASS" if not reasons else f"soak: FAIL ({'; '.join(reasons)})"


def _counts(counter: Counter) -> str:
    return ", ".join(f"{k} x{n}" for k, n in sorted(counter.items(), key=lambda kv: (-kv[1], str(kv[0])))) or "-"


def _ms(values: list[float], q: float) -> str:
    return f"{np.percentile(values, q):.0f}" if values else "-"


def request_rows(results: list[dict]) -> list[dict]:
    rows = []
    by_kind: dict[str, list[dict]] = {}
    for r in results:
        by_kind.setdefault(r["kind"], []).append(r)
    order = {k: i for i, k in enumerate(soak_mix.KINDS)}
    for name in sorted(by_kind, key=lambda k: order.get(k, 99)):
        rs = by_kind[name]
        ms = [r["ms"] for r in rs]
        rows.append({"kind": name, "group": soak_mix.KINDS[name][0], "requests": len(rs),
                     "statuses": _counts(Counter(r["status"] for r in rs)),
                     "codes": _counts(Counter(r["code"] for r in rs if r["code"])),
                     "p50": _ms(ms, 50), "p99": _ms(ms, 99), "bad": sum(bool(r["problems"]) for r in rs)})
    ms = [r["ms"] for r in results]
    rows.append({"kind": "**all**", "group": "", "requests": len(results),
                 "statuses": _counts(Counter(r["status"] for r in results)), "codes": "",
                 "p50": _ms(ms, 50), "p99": _ms(ms, 99), "bad": sum(bool(r["problems"]) for r in results)})
    return rows


def print_tables(report: dict) -> None:
    results = report.get("requests", [])
    a = report.get("args", {})
    print(f"\n### Requests: {len(results)} of {a.get('requests')} planned, {a.get('clients')} clients, "
          f"{report.get('soak_s', 0):.0f} s (limit {a.get('minutes')} min), {report.get('cpus')} CPUs, "
          f"rigfit up --workers {a.get('workers')}")
    print("| kind | group | requests | statuses | error codes | p50 ms | p99 ms | bad |")
    print("|---|---|---|---|---|---|---|---|")
    for row in request_rows(results):
        print(f"| {row['kind']} | {row['group']} | {row['requests']} | {row['statuses']} | {row['codes']} | "
              f"{row['p50']} | {row['p99']} | {row['bad']} |")
    errors = Counter(r["code"] for r in results if r["code"])
    print(f"\nerrors by code: {_counts(errors)}")
    print(f"warm-up (not counted above): {len(report.get('warmup', []))} requests in {report.get('warmup_s', 0):.0f} s "
          f"(sample rig registered in {report.get('register_s', 0):.0f} s)")
    jobs = report.get("jobs", [])
    ok = [j for j in jobs if not j["problems"]]
    secs = [j["seconds"] for j in jobs if j["state"] == "completed"]
    print(f"good jobs (the warm-up's included): {len(ok)} of {len(jobs)} completed with every frame exactly once "
          f"({sum(j['frames'] for j in jobs)} frames; POST to end p50 {_ms(secs, 50)} s, max "
          f"{max(secs, default=0):.0f} s; drain after the soak {report.get('drain_s', 0):.0f} s)")
    print("\n### Processes of `rigfit up` (start: after the warm-up; end: after every good job ended)")
    print("| pid | role | RSS boot MiB | RSS start MiB | RSS mid MiB | RSS end MiB | growth % | peak MiB | fds start "
          "| fds end |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for p in report.get("processes", []):
        cells = [p["pid"], p["role"], p["rss_boot_mib"], p["rss_start_mib"], p.get("rss_mid_mib"), p["rss_end_mib"],
                 p["growth_pct"],
                 p["peak_mib"], p["fds_start"], p["fds_end"]]
        print("| " + " | ".join("-" if c is None else str(c) for c in cells) + " |")
    stop = report.get("stop", {})
    print(f"\nSIGINT: exit {stop.get('rc')} in {stop.get('stop_s')} s, {stop.get('children')} children, "
          f"left: {', '.join(stop.get('left', [])) or 'none'}; server log: {report.get('log_tracebacks')} "
          f"traceback lines, {report.get('log_internal_errors')} internal errors; total {report.get('total_s', 0):.0f} s")
    bad = _bad(report)
    for r in bad[:30]:
        print(f"BAD #{r['i']} {r['kind']}: {r['status']} {r['code']}: {'; '.join(r['problems'])}")
    if len(bad) > 30:
        print(f"... and {len(bad) - 30} more bad answers (--out has them all)")
    for j in jobs:
        if j["problems"]:
            print(f"BAD JOB {j['id']} ({j['frames']} frames): {'; '.join(j['problems'])}")
