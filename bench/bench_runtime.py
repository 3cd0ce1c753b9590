"""Benchmark of the multi-process runtime on this host.

1. Leader-state delivery latency, publish -> the follower's event loop (one host
   clock), in a realtime run, beside a bare zenoh-python pair through the same
   router at the same time: one-way latency publish -> subscriber callback, and a
   ping-pong round trip.
2. The largest N of agent processes (deep V ``v:K``, N = 2K + 1) holding >= 99 %
   of their 50 Hz control deadlines in realtime mode, with CPU and RSS per agent.
   The sweep stops at the first N that fails (bounded in time).
3. Lockstep wall time of hex-straight (40 s simulated) against real time.

Lockstep is measured secured (the default) and ``--insecure`` alternately, so that
the cost of the access control list is in the same run. The latency and lockstep
measurements repeat ``--reps`` times (median and range in
the table); the sweep runs once. Prints a markdown table and writes
bench/results/runtime.json.

    PYTHONPATH=. python bench/bench_runtime.py [--quick] [--max-n 101] [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "bench" / "results" / "runtime.json"


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [e.get("PYTHONPATH")])])
    e["PYTHONUNBUFFERED"] = "1"
    return e


def commit() -> str:
    """The commit measured, short (``+`` if the tracked files differ from it)."""
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return git("rev-parse", "--short", "HEAD") + ("+" if git("status", "--porcelain", "--untracked-files=no") else "")


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    if not s:
        return float("nan")
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


class Sampler:
    """Samples CPU time and RSS of every process under ``pid`` every 0.25 s."""

    def __init__(self, pid: int) -> None:
        self.root = psutil.Process(pid)
        self.last: dict[int, tuple[str, float, float]] = {}
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        while not self.stop.wait(0.25):
            try:
                kids = self.root.children(recursive=True)
            except psutil.NoSuchProcess:
                return
            for p in kids:
                try:
                    with p.oneshot():
                        cl = p.cmdline()
                        ct = p.cpu_times()
                        rss = p.memory_info().rss / 2**20
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    continue
                role = cl[3] if len(cl) > 3 and cl[1:3] == ["-m", "swarm"] else "?"
                if role == "agent" and "--id" in cl:
                    role = f"agent-{cl[cl.index('--id') + 1]}"
                self.last[p.pid] = (role, ct.user + ct.system, rss)

    def close(self) -> dict[str, tuple[float, float]]:
        self.stop.set()
        self.th.join()
        return {role: (cpu, rss) for role, cpu, rss in self.last.values()}


def swarm_run(out: Path, scenario: str, engine: str, *sets: str, timeout_s: float = 600.0,
              extra: list[str] | None = None) -> tuple[dict[str, Any], float, dict[str, Any]]:
    cmd = [sys.executable, "-m", "swarm", "run", scenario, "--engine", engine, "--out", str(out),
           "--no-figures", "--no-record", "--quiet", "--timeout-s", "180"]
    for s in sets:
        cmd += ["--set", s]
    cmd += extra or []
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = Sampler(p.pid)
    try:
        _, err = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            p.kill()
    wall = time.perf_counter() - t0
    procs = sampler.close()
    if p.returncode != 0 and not (p.returncode == 1 and (out / "metrics.json").exists()):
        raise RuntimeError(f"swarm run failed ({p.returncode}):\n{err[-3000:]}")
    return json.loads((out / "metrics.json").read_text()), wall, procs  # verdict failed: still measured


# ------------------------------------------------------------------ bare zenoh
BARE = r"""
import sys, time, json, threading
sys.path.insert(0, sys.argv[3])
from swarm.wire.transport import open_session
role, ep, _, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
s = open_session(connect=[ep])
done = threading.Event()
if role == "sub":  # one-way: latency measured in zenoh's callback
    lat = []
    def cb(smp):
        lat.append((time.time_ns() - int(smp.payload.to_bytes()[:20])) * 1e-3)
        if len(lat) >= n:
            done.set()
    sub = s.declare_subscriber("bare/oneway", cb)
    tok = s.liveliness().declare_token("bare/alive/sub")
    done.wait(120)
    print(json.dumps(lat))
    tok.undeclare(); sub.undeclare()
elif role == "echo":  # ping-pong: answers in the callback (the bare minimum)
    pong = s.declare_publisher("bare/pong")
    cnt = [0]
    def cb(smp):
        pong.put(smp.payload.to_bytes())
        cnt[0] += 1
        if cnt[0] >= n:
            done.set()
    sub = s.declare_subscriber("bare/ping", cb)
    tok = s.liveliness().declare_token("bare/alive/echo")
    done.wait(120)
    tok.undeclare(); sub.undeclare(); pong.undeclare()
else:  # "pub": 50 Hz one-way samples; "ping": 50 Hz round trips
    peer = "sub" if role == "pub" else "echo"
    up = threading.Event()
    live = s.liveliness().declare_subscriber(f"bare/alive/{peer}", lambda smp: up.set(),
                                             history=True)
    up.wait(60)
    pub = s.declare_publisher("bare/oneway" if role == "pub" else "bare/ping")
    rtt, got = [], threading.Event()
    psub = s.declare_subscriber("bare/pong", lambda smp: got.set())
    t_next = time.perf_counter()
    for i in range(n):
        if role == "pub":
            pub.put(str(time.time_ns()).rjust(20).encode() + b"x" * 80)
        else:
            got.clear(); t = time.perf_counter(); pub.put(b"p" * 100)
            if got.wait(1.0):
                rtt.append((time.perf_counter() - t) * 1e6)
        t_next += 0.02  # 50 Hz, like a leader's state
        time.sleep(max(0.0, t_next - time.perf_counter()))
    print(json.dumps(rtt))
    psub.undeclare(); live.undeclare(); pub.undeclare()
s.close()
"""


def find_endpoint(launcher_pid: int, timeout_s: float = 60.0) -> str:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        for p in psutil.Process(launcher_pid).children(recursive=True):
            try:
                cl = p.cmdline()
            except psutil.NoSuchProcess:
                continue
            if "--connect" in cl:
                return cl[cl.index("--connect") + 1]
        time.sleep(0.05)
    raise TimeoutError("no endpoint")


def wait_first_tick(endpoint: str, timeout_s: float = 120.0) -> None:
    from swarm.wire.transport import open_session

    s = open_session(connect=[endpoint])
    ev = threading.Event()
    try:
        sub = s.declare_subscriber("swarm/*/world/tick", lambda smp: ev.set())
        if not ev.wait(timeout_s):
            raise TimeoutError("the run never ticked")
        sub.undeclare()
    finally:
        s.close()


def bench_latency(tmp: Path, duration_s: float, rep: int = 0) -> dict[str, Any]:
    """A realtime v-straight run and, through its router during the run, a bare pair
    (the run is ``--insecure`` so that the bare pair can join its router; the secured
    runs of the sweep and of lockstep pay the access control list's checks)."""
    out = tmp / f"latency-{rep}"
    cmd = [sys.executable, "-m", "swarm", "run", "v-straight", "--engine", "realtime", "--insecure", "--out",
           str(out), "--no-figures", "--no-record", "--quiet", "--set", f"duration_s={duration_s}"]
    p = subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ep = find_endpoint(p.pid)
        wait_first_tick(ep)  # measure the bare pair while the run flies, not while it starts
        n = int((duration_s - 6.0) * 50)
        script = tmp / "bare.py"
        script.write_text(BARE)
        procs = {r: subprocess.Popen([sys.executable, str(script), r, ep, str(ROOT), str(n)],
                                     env=env(), stdout=subprocess.PIPE, text=True)
                 for r in ("sub", "pub", "echo", "ping")}
        outs = {r: json.loads(q.communicate(timeout=duration_s + 60)[0] or "[]")
                for r, q in procs.items()}
        rtt, oneway = outs["ping"], outs["sub"]
        _, err = p.communicate(timeout=duration_s + 120)
    finally:
        for q in (p,):
            if q.poll() is None:
                q.kill()
    if p.returncode != 0:
        raise RuntimeError(err[-2000:])
    m = json.loads((out / "metrics.json").read_text())
    lat = m["runtime"]["leader_state_latency_us"]
    rx = m["runtime"]["leader_state_rx_latency_us"]
    return {
        "ours_p50_us": lat["p50"], "ours_p99_us": lat["p99"], "ours_n": lat["n"],
        "ours_rx_p50_us": rx["p50"], "ours_rx_p99_us": rx["p99"],
        "bare_oneway_p50_us": round(pct(oneway, 50), 1),
        "bare_oneway_p99_us": round(pct(oneway, 99), 1),
        "bare_oneway_n": len(oneway),
        "bare_pingpong_rtt_p50_us": round(pct(rtt, 50), 1),
        "bare_pingpong_rtt_p99_us": round(pct(rtt, 99), 1),
    }


def bench_scale(tmp: Path, ns: list[int], duration_s: float) -> list[dict[str, Any]]:
    rows = []
    for n in ns:
        k = (n - 1) // 2
        out = tmp / f"scale-{n}"
        t0 = time.perf_counter()
        try:
            m, wall, procs = swarm_run(out, "v-straight", "realtime", f"formation=\"v:{k}\"",
                                       f"duration_s={duration_s}", timeout_s=duration_s + 400)
        except RuntimeError as e:
            rows.append({"n": n, "ok": False, "error": str(e)[-400:]})
            print(f"N={n}: run failed", flush=True)
            break
        rt = m["runtime"]
        ag = rt["agents"]
        steps = sum(a["steps"] for a in ag.values())
        miss = sum(a["deadline_misses"] for a in ag.values())
        met = 1.0 - miss / max(1, steps + miss)
        worst = min((1.0 - a["deadline_misses"] / max(1, a["steps"] + a["deadline_misses"])
                     for a in ag.values()), default=0.0)
        cpu = [a["loop_cpu_pct"] for a in ag.values() if a.get("loop_cpu_pct") is not None]
        rss = [a["rss_mb"] for a in ag.values()]
        host_cpu = sum(c for c, _ in procs.values())
        row = {
            "n": n, "reported": len(ag), "deadlines_met": round(met, 5), "verdict": m["verdict"],
            "worst_agent_met": round(worst, 5), "ok": met >= 0.99 and len(ag) == n,
            "agent_cpu_pct_mean": round(statistics.mean(cpu), 2) if cpu else None,
            "agent_rss_mb_mean": round(statistics.mean(rss), 1) if rss else None,
            "world_cpu_pct": round(rt["world_cpu_s"] / (rt["wall_s"] + 1e-9) * 100, 1),
            "router_cpu_pct": round(procs.get("router", (0.0, 0.0))[0] / (wall + 1e-9) * 100, 1),
            "world_late_ticks": rt["late_ticks"],
            "latency_p99_us": (rt["leader_state_latency_us"] or {}).get("p99"),
            "wall_s": round(wall, 1), "host_cpu_s": round(host_cpu, 1),
            "bench_s": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(f"N={n}: {row}", flush=True)
        if not row["ok"]:
            break
    return rows


def bench_lockstep(tmp: Path, scenario: str = "hex-straight", rep: int = 0,
                   insecure: bool = False) -> dict[str, Any]:
    name = f"lockstep-{'insecure-' if insecure else ''}{rep}"
    m, wall, procs = swarm_run(tmp / name, scenario, "lockstep", extra=["--insecure"] if insecure else None)
    rt = m["runtime"]
    sim = m["duration_s"]
    agents = [v for k, v in procs.items() if k.startswith("agent")]
    return {
        "scenario": scenario, "sim_s": sim, "tick_loop_wall_s": rt["wall_s"],
        "x_real_time": round(sim / rt["wall_s"], 2), "total_wall_s": round(wall, 2),
        "ticks": rt["ticks"], "tick_ms": round(rt["wall_s"] / rt["ticks"] * 1e3, 3),
        "world_cpu_s": rt.get("world_cpu_s"),
        "router_cpu_s": round(procs.get("router", (0.0, 0.0))[0], 2),
        "agents_cpu_s": round(sum(c for c, _ in agents), 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter runs, smaller sweep")
    ap.add_argument("--max-n", type=int, default=101, help="largest N of the sweep")
    ap.add_argument("--ns", type=str, default=None, help="comma-separated N to sweep")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of latency and lockstep")
    args = ap.parse_args()
    ns = ([int(x) for x in args.ns.split(",")] if args.ns else
          [n for n in (5, 11, 21, 31, 41, 61, 81, 101) if n <= args.max_n])
    dur = 8.0 if args.quick else 12.0
    res: dict[str, Any] = {
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "machine": platform.machine(), "load_avg_start": os.getloadavg()},
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as d:
        tmp = Path(d)
        res["latency_reps"], res["lockstep_reps"], res["lockstep_insecure_reps"] = [], [], []
        for r in range(args.reps):
            print(f"latency {r + 1}/{args.reps} ...", flush=True)
            res["latency_reps"].append(bench_latency(tmp, 12.0 if args.quick else 20.0, r))
            print(res["latency_reps"][-1], flush=True)
            print(f"lockstep {r + 1}/{args.reps} ...", flush=True)
            res["lockstep_reps"].append(bench_lockstep(tmp, rep=r))
            print(res["lockstep_reps"][-1], flush=True)
            # the same run without credentials and access control: what security costs
            res["lockstep_insecure_reps"].append(bench_lockstep(tmp, rep=r, insecure=True))
            print(res["lockstep_insecure_reps"][-1], flush=True)
        res["latency"] = medians(res["latency_reps"])
        res["lockstep"] = medians(res["lockstep_reps"])
        res["lockstep_insecure"] = medians(res["lockstep_insecure_reps"])
        print("scale sweep ...", flush=True)
        res["scale"] = bench_scale(tmp, ns, dur)
    res["host"]["load_avg_end"] = os.getloadavg()
    ok = [r["n"] for r in res["scale"] if r.get("ok")]
    res["max_n_99pct"] = max(ok) if ok else 0
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    print_table(res)
    return 0


def medians(reps: list[dict[str, Any]]) -> dict[str, Any]:
    """Per key, the median over the repetitions of a number (others from the first)."""
    out = dict(reps[0])
    for k, v in reps[0].items():
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = statistics.median(r[k] for r in reps)
    return out


def rng(res: dict[str, Any], group: str, key: str, scale: float = 1.0, fmt: str = ".2f") -> str:
    """``median (min-max)`` of ``key`` over the repetitions of ``group``."""
    xs = [r[key] * scale for r in res[f"{group}_reps"]]
    med = statistics.median(xs)
    return f"{med:{fmt}} ({min(xs):{fmt}}-{max(xs):{fmt}})" if len(xs) > 1 else f"{med:{fmt}}"


def print_table(res: dict[str, Any]) -> None:
    lat, ls = res["latency"], res["lockstep"]
    ratio50 = lat["ours_p50_us"] / lat["bare_oneway_p50_us"]
    ratio99 = lat["ours_p99_us"] / lat["bare_oneway_p99_us"]
    print()
    print("| measurement | result | goal |")
    print("| --- | --- | --- |")
    print(f"| leader-state latency p50 / p99 (realtime, publish -> follower's event loop) | "
          f"{rng(res, 'latency', 'ours_p50_us', 1e-3, '.3f')} / "
          f"{rng(res, 'latency', 'ours_p99_us', 1e-3, '.3f')} ms | p99 < 2 ms |")
    print(f"| the same, publish -> follower's process (zenoh callback, before the loop hop) | "
          f"{lat['ours_rx_p50_us'] / 1e3:.3f} / {lat['ours_rx_p99_us'] / 1e3:.3f} ms | |")
    print(f"| bare zenoh-python one-way p50 / p99 (same router, same time) | "
          f"{lat['bare_oneway_p50_us'] / 1e3:.3f} / {lat['bare_oneway_p99_us'] / 1e3:.3f} ms | |")
    print(f"| ours (event loop) / bare | {ratio50:.2f}x / {ratio99:.2f}x | <= 1.5x |")
    print(f"| ours (process) / bare | {lat['ours_rx_p50_us'] / lat['bare_oneway_p50_us']:.2f}x / "
          f"{lat['ours_rx_p99_us'] / lat['bare_oneway_p99_us']:.2f}x | <= 1.5x |")
    print(f"| bare ping-pong round trip p50 / p99 | {lat['bare_pingpong_rtt_p50_us'] / 1e3:.3f} / "
          f"{lat['bare_pingpong_rtt_p99_us'] / 1e3:.3f} ms | |")
    print(f"| largest N agents with >= 99 % of 50 Hz deadlines | {res['max_n_99pct']} | >= 100 |")
    for r in res["scale"]:
        if "deadlines_met" in r:
            print(f"| N = {r['n']}: deadlines met (worst agent), agent CPU, RSS, "
                  f"world / router CPU | "
                  f"{100 * r['deadlines_met']:.2f} % ({100 * r['worst_agent_met']:.1f} %), "
                  f"{r['agent_cpu_pct_mean']:.1f} % of a core, {r['agent_rss_mb_mean']:.0f} MiB, "
                  f"{r['world_cpu_pct']:.0f} % / {r['router_cpu_pct']:.0f} % | |")
        else:
            print(f"| N = {r['n']} | failed | |")
    print(f"| lockstep {ls['scenario']} ({ls['sim_s']:g} s simulated) | "
          f"{ls['tick_loop_wall_s']:.2f} s = {rng(res, 'lockstep', 'x_real_time', fmt='.1f')}x real time "
          f"({ls['tick_ms']:.2f} ms per tick; CPU: agents "
          f"{ls['agents_cpu_s']:.1f} s, world {ls['world_cpu_s']:.1f} s, router "
          f"{ls['router_cpu_s']:.1f} s) | >= 20x |")
    li = res["lockstep_insecure"]
    print(f"| the same, `--insecure` (no credentials, no access control list) | "
          f"{li['tick_loop_wall_s']:.2f} s = {rng(res, 'lockstep_insecure', 'x_real_time', fmt='.1f')}x real time "
          f"(router CPU {li['router_cpu_s']:.1f} s) | |")
    print(f"\nwritten: {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    sys.exit(main())
