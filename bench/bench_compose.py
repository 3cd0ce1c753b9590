"""Composed agents (issue 12, parts 2 and 3): realtime deep V runs of N UAVs (``v:K``) with
one agent process per UAV and with K UAVs per process (``swarm run --agents-per-process K``),
on the per-UAV wire or the batched one (a case ``N:K:b``: ``--wire batched``), secured,
world and router on the same 2 cores. Per run: the deadlines met over every
UAV, the agents' CPU per UAV (each process's CPU over its stepping window, divided by its
UAVs), RSS per process and per UAV, the world's CPU, the verdict.

    PYTHONPATH=. python bench/bench_compose.py [--cases 21:1,21:7,21:21,51:17,51:51,101:25,101:25:b]

A case ``N:K:w`` (or ``N:K:b:w``) runs its processes with ``SWARM_RX_WAKE=1``: every sample
waking the event loop on arrival, the receive path before realtime inputs were read once
a period (docs/PROTOCOL.md, "When a sample is read"); ``:e`` with ``SWARM_GROUP_TIMER=0``:
each composed agent on its own timer, stepping its own batch of one (before), instead of
the process's agents as one batch on one timer. The router's CPU is over its life.

Prints a markdown table (with ``--repeat R``, then each case's median over its R runs) and
writes bench/results/compose.json, with the commit measured.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_runtime import commit, env  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "compose.json"


def router_cpu(p: subprocess.Popen[str], timeout_s: float) -> tuple[float | None, str]:
    """Wait for the launcher ``p``; its router's CPU over the router's life, % of a core
    (sampled every 0.25 s: the last sample before it exits), and the launcher's stderr."""
    seen: tuple[float, float] | None = None
    deadline = time.monotonic() + timeout_s
    while p.poll() is None and time.monotonic() < deadline:
        try:
            for c in psutil.Process(p.pid).children():
                if "router" in c.cmdline():
                    t = c.cpu_times()
                    seen = (t.user + t.system, time.time() - c.create_time())
        except psutil.Error:
            pass
        time.sleep(0.25)
    if p.poll() is None:
        p.kill()
    _, err = p.communicate()
    return (round(100 * seen[0] / max(seen[1], 1e-9), 1) if seen else None), err


def one(tmp: Path, n: int, k: int, seconds: float, wire: str = "per-uav", rx: str = "polled",
        each: bool = False, unmatched: bool = False) -> dict[str, Any]:
    out = tmp / f"run-{n}-{k}-{wire}-{rx}-{'each' if each else 'group'}{'-u' if unmatched else ''}"
    tmp.mkdir(parents=True, exist_ok=True)
    if out.exists():  # the same case twice in one repeat: its first run's metrics are not this one's
        raise SystemExit(f"bench_compose: case {n}:{k} given twice in --cases")
    cmd = [sys.executable, "-m", "swarm", "run", "v-straight", "--engine", "realtime", "--out", str(out),
           "--no-figures", "--no-record", "--quiet", "--timeout-s", "180", "--agents-per-process", str(k),
           "--set", f'formation="v:{(n - 1) // 2}"', "--set", f"duration_s={seconds:g}", "--wire", wire]
    e = env()
    e["SWARM_RX_WAKE"] = "1" if rx == "wake" else "0"
    e["SWARM_GROUP_TIMER"] = "0" if each else "1"
    e["SWARM_PUT_UNMATCHED"] = "1" if unmatched else "0"
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=e, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    router, err = router_cpu(p, seconds + 300)
    wall = time.perf_counter() - t0
    if not (out / "metrics.json").exists():
        return {"n": n, "k": k, "wire": wire, "rx": rx, "timer": "each" if each or k == 1 else "group",
                "ok": False, "error": err[-500:]}
    m = json.loads((out / "metrics.json").read_text())
    rt, ag = m["runtime"], m["runtime"]["agents"]
    steps = sum(a["steps"] for a in ag.values())
    miss = sum(a["deadline_misses"] for a in ag.values())
    # a composed process's agents each report its CPU and RSS: one value per process
    per_proc = [a["loop_cpu_pct"] for a in ag.values() if a.get("loop_cpu_pct") is not None]
    rss = [a["rss_mb"] for a in ag.values()]
    uavs_per_proc = [min(k, n - j) for j in range(0, n, k)]
    met = 1.0 - miss / max(1, steps + miss)
    lat = rt.get("leader_state_latency_us") or {}  # to the follower's loop taking it (realtime: its period)
    rx_lat = rt.get("leader_state_rx_latency_us") or {}  # to the follower's process
    return {"n": n, "k": k, "wire": wire, "rx": rx, "timer": "each" if each or k == 1 else "group",
            "processes": len(uavs_per_proc), "reported": len(ag),
            "router_cpu_pct": router,
            "late_ticks": rt.get("late_ticks"), "latency_us": lat, "rx_latency_us": rx_lat,
            "deadlines_met": round(met, 5), "ok": met >= 0.99 and len(ag) == n,
            "cpu_per_uav_pct": round(statistics.mean(per_proc) / k, 2) if per_proc else None,
            "rss_per_process_mb": round(statistics.mean(rss), 1),
            "rss_per_uav_mb": round(statistics.mean(rss) * len(uavs_per_proc) / n, 1),
            "world_cpu_pct": round(100 * rt["world_cpu_s"] / max(rt["wall_s"], 1e-9), 1),
            "verdict": m["verdict"]["status"], "wall_s": round(wall, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cases", default="21:1,21:7,21:21,51:17,51:51,101:25,101:25:b",
                    help="comma-separated N:K[:b][:w][:e][:u] (N UAVs, K per agent process, b: batched wire, "
                         "w: every sample waking the loop, e: each agent its own timer, u: every state "
                         "put; the last three as before)")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--repeat", type=int, default=1,
                    help="run the list of cases this many times over (interleaved: a noisy machine "
                         "weighs on every case alike); the medians per case are printed after the table")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-compose-") as d:
        for rep in range(args.repeat):
            for case in args.cases.split(","):
                parts = case.split(":")
                n, k = int(parts[0]), int(parts[1])
                wire = "batched" if "b" in parts[2:] else "per-uav"
                rx = "wake" if "w" in parts[2:] else "polled"
                each = "e" in parts[2:]
                unmatched = "u" in parts[2:]
                print(f"[{rep + 1}/{args.repeat}] N={n} K={k} {wire} {rx} {'each' if each else 'group'} ...",
                      flush=True)
                row = one(Path(d) / f"r{rep}", n, k, args.seconds, wire, rx, each, unmatched)
                rows.append({"case": case, "repeat": rep, **row})
                print(rows[-1], flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "cpus": os.cpu_count(),
                                   "commit": commit(), "rows": rows}, indent=2) + "\n")
    print()
    print("| UAVs | UAVs per process | wire | receive | timer | processes | deadlines met | agent CPU per UAV | "
          "RSS per process / per UAV | world CPU | router CPU | world late ticks | "
          "leader state to the process p50 / p99 | to the loop taking it p50 / p99 | verdict |")
    print("| ---: | ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        if "deadlines_met" not in r:
            print(f"| {r['n']} | {r['k']} | {r['wire']} | {r['rx']} | {r['timer']} | - | run failed | | | | | | | | |")
            continue
        rc = "-" if r["router_cpu_pct"] is None else f"{r['router_cpu_pct']:.0f} %"
        print(f"| {r['n']} | {r['k']} | {r['wire']} | {r['rx']} | {r['timer']} | {r['processes']} | "
              f"{100 * r['deadlines_met']:.2f} % | "
              f"{r['cpu_per_uav_pct']:.2f} % of a core | "
              f"{r['rss_per_process_mb']:.0f} / {r['rss_per_uav_mb']:.1f} MiB | "
              f"{r['world_cpu_pct']:.0f} % | {rc} | {r['late_ticks']} | "
              f"{r['rx_latency_us'].get('p50', 0) / 1e3:.1f} / {r['rx_latency_us'].get('p99', 0) / 1e3:.1f} ms | "
              f"{r['latency_us'].get('p50', 0) / 1e3:.1f} / {r['latency_us'].get('p99', 0) / 1e3:.1f} ms | "
              f"{r['verdict']} |")
    if args.repeat > 1:
        print("\n| case | runs | deadlines met, median (min - max) | runs >= 99 % | agent CPU per UAV, median | "
              "world CPU, median |")
        print("| --- | ---: | ---: | ---: | ---: | ---: |")
        for case in args.cases.split(","):
            got = [r for r in rows if r["case"] == case and "deadlines_met" in r]
            if not got:
                print(f"| {case} | 0 | every run failed | | | |")
                continue
            met = [r["deadlines_met"] for r in got]
            print(f"| {case} | {len(got)} | {100 * statistics.median(met):.2f} % ({100 * min(met):.2f} - "
                  f"{100 * max(met):.2f} %) | {sum(r['ok'] for r in got)} | "
                  f"{statistics.median(r['cpu_per_uav_pct'] for r in got):.2f} % | "
                  f"{statistics.median(r['world_cpu_pct'] for r in got):.0f} % |")
    print(f"\nwritten: {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
