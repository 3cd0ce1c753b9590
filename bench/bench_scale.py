"""Real time factor against the number of UAVs (issue 12, part 4), and starting and
stopping hundreds of UAVs.

Lockstep deep V runs (``v-straight`` with ``formation = "v:K"``, N = 2K + 1 UAVs; N = 7 is
hex-straight) in both placements of the agents: one process per UAV, and composed
(``--agents-per-process``), secured, world and router on the same 2 cores. The real time
factor is simulated time over the world's wall time from its first tick to its last
(``metrics.json`` ``runtime.wall_s``). Start-up is from launching ``swarm run`` to the
world's "all N agents up" (its log), shut-down from the world's last tick to the
launcher's exit; every run's reports must all be in (``runtime.agents``) and no process
may outlive the launcher.

Also draws ``docs/img/rtf_vs_n.png`` with the peers' published numbers beside ours. A case
``N:K:S:b`` (``--cases``) runs on the batched wire (``--wire batched``): one message per
tick each way between the world and each agent process.

    PYTHONPATH=. python bench/bench_scale.py [--quick]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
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

RESULTS = ROOT / "bench" / "results" / "scale.json"
FIGURE = ROOT / "docs" / "img" / "rtf_vs_n.png"
# published real time factors of peers (simulators of several drones on one machine):
# Crazyswarm2's simulator (its issue #890: 0.70x / 0.15x / 0.05x at 1 / 5 / 16 drones) and
# PX4 SITL on Gazebo Classic (4 vehicles at 0.2x), as quoted in issue 12
PEERS = {"Crazyswarm2 sim (issue #890)": [(1, 0.70), (5, 0.15), (16, 0.05)],
         "PX4 SITL + Gazebo Classic": [(4, 0.2)]}


def _stamp(line: str, day: dt.date) -> float:
    """The wall clock of a log line ``HH:MM:SS.mmm ...`` on ``day``, s since the epoch."""
    t = dt.datetime.strptime(line[:12], "%H:%M:%S.%f").time()
    return dt.datetime.combine(day, t).timestamp()


def one(tmp: Path, n: int, k: int, duration: float, wire: str = "per-uav") -> dict[str, Any]:
    out = tmp / f"run-{n}-{k}-{wire}"
    scen = ["hex-straight"] if n == 7 else ["v-straight", "--set", f'formation="v:{(n - 1) // 2}"']
    cmd = [sys.executable, "-m", "swarm", "run", *scen, "--engine", "lockstep", "--out", str(out),
           "--no-figures", "--no-record", "--quiet", "--timeout-s", "300", "--agents-per-process", str(k),
           "--set", f"duration_s={duration:g}", "--wire", wire]
    t0 = time.time()
    p = subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    kids: set[int] = set()
    while p.poll() is None:  # the launcher's children, to check none outlives it
        try:
            kids |= {c.pid for c in psutil.Process(p.pid).children(recursive=True)}
        except psutil.NoSuchProcess:
            break
        time.sleep(0.2)
    _, err = p.communicate()
    t_exit = time.time()
    left = [pid for pid in kids if psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE]
    if p.returncode != 0 or not (out / "metrics.json").exists():
        return {"n": n, "k": k, "wire": wire, "ok": False, "error": err[-400:]}
    m = json.loads((out / "metrics.json").read_text())
    rt = m["runtime"]
    day = dt.date.today()
    up = last = None
    for line in (out / "logs" / "world.log").read_text().splitlines():
        if "agents up" in line and up is None:
            up = _stamp(line, day)
        if "ticks in" in line:
            last = _stamp(line, day)
    return {"n": n, "k": k, "wire": wire, "processes": -(-n // k), "duration_s": duration, "ok": True,
            "rtf": round(duration / max(rt["wall_s"], 1e-9), 3), "wall_s": rt["wall_s"],
            "startup_s": round(up - t0, 2) if up else None, "shutdown_s": round(t_exit - last, 2) if last else None,
            "reports": len(rt["agents"]), "left_behind": len(left), "verdict": m["verdict"]["status"],
            "measured": time.strftime("%Y-%m-%d"), "commit": commit()}


def inproc_rtf(n: int, duration: float) -> float:
    """The in-process engine's real time factor at N UAVs (the same scenario), best of 3."""
    from swarm.core.config import load_scenario
    from swarm.engines.inproc import run_inprocess

    sets = [f"duration_s={duration:g}"] if n == 7 else [f"duration_s={duration:g}", f'formation="v:{(n - 1) // 2}"']
    s = load_scenario("hex-straight" if n == 7 else "v-straight", sets)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        run_inprocess(s)
        best = min(best, time.perf_counter() - t0)
    return round(duration / best, 2)


def plot(rows: list[dict[str, Any]], inproc: dict[int, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 6.2))
    def batched(r: dict[str, Any]) -> bool:
        return r.get("wire", "per-uav") == "batched"

    for label, pick, style, colour in (
            ("bearing-swarm lockstep, one process per UAV", lambda r: r["k"] == 1, "o-", "tab:blue"),
            ("bearing-swarm lockstep, composed agents", lambda r: r["k"] > 1 and not batched(r), "s-", "tab:orange"),
            ("bearing-swarm lockstep, composed agents, batched wire", lambda r: r["k"] > 1 and batched(r), "s--",
             "tab:purple")):
        pts = sorted((r["n"], r["rtf"]) for r in rows if r.get("ok") and pick(r))
        if pts:
            ax.plot(*zip(*pts, strict=True), style, color=colour, label=label)
    if inproc:
        ax.plot(*zip(*sorted(inproc.items()), strict=True), "d-", color="tab:green",
                label="bearing-swarm in-process engine (one process, no wire)")
    floor = ROOT / "bench" / "results" / "lockstep_floor.json"  # bench_lockstep_floor.py
    if floor.is_file():
        summary = json.loads(floor.read_text())["summary"]
        for label, pick, colour in (("one process per UAV", lambda r: r["k"] == 1, "tab:blue"),
                                    ("composed, batched wire", lambda r: r["k"] > 1, "tab:purple")):
            pts = sorted((r["n"], r["floor"]["rtf"]) for r in summary if pick(r))
            if pts:
                ax.plot(*zip(*pts, strict=True), "x:", color=colour, mfc="none",
                        label=f"floor: bare zenoh-python, {label}")
    for (label, pts), style in zip(PEERS.items(), ("^--", "v:"), strict=True):
        ax.plot(*zip(*pts, strict=True), style, color="grey", label=f"{label} (published)")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.text(1.05, 1.08, "real time", fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("UAVs")
    ax.set_ylabel("real time factor (simulated s per wall s)")
    ax.set_title("Real time factor against formation size (2-core VM, world and router included)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=120)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer and shorter runs")
    ap.add_argument("--plot-only", action="store_true", help="redraw the figure from bench/results/scale.json")
    ap.add_argument("--cases", default=None, metavar="N:K:S[:b],...",
                    help="only these runs (N UAVs, K per process, S simulated s; b: the batched wire), "
                         "replacing those rows of bench/results/scale.json")
    a = ap.parse_args()
    if a.plot_only:
        saved = json.loads(RESULTS.read_text())
        plot(saved["rows"], {int(k): v for k, v in saved.get("inproc", {}).items()})
        return 0
    # (N, K, simulated s): one process per UAV up to 51, composed up to 1001
    cases = [(7, 1, 20, "per-uav"), (21, 1, 10, "per-uav"), (51, 1, 5, "per-uav"), (7, 7, 20, "per-uav"),
             (21, 21, 10, "per-uav"), (51, 17, 5, "per-uav"), (101, 25, 4, "per-uav"), (301, 75, 2, "per-uav"),
             (1001, 250, 1, "per-uav")]
    if a.quick:
        cases = [(7, 1, 5, "per-uav"), (7, 7, 5, "per-uav"), (51, 17, 2, "per-uav")]
    keep: list[dict[str, Any]] = []
    if a.cases:
        cases = []
        for c in a.cases.split(","):
            parts = c.split(":")
            cases.append((int(parts[0]), int(parts[1]), int(float(parts[2])),
                          "batched" if "b" in parts[3:] else "per-uav"))
        if RESULTS.exists():
            redo = {(n, k, w) for n, k, _, w in cases}
            keep = [r for r in json.loads(RESULTS.read_text())["rows"]
                    if (r["n"], r["k"], r.get("wire", "per-uav")) not in redo]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as d:
        for n, k, dur, wire in cases:
            print(f"N={n} K={k} {wire} ...", flush=True)
            rows.append(one(Path(d), n, k, dur, wire))
            print(rows[-1], flush=True)
    rows = sorted(keep + rows, key=lambda r: (r["k"] > 1, r.get("wire", "per-uav"), r["n"]))
    inproc = {n: inproc_rtf(n, dur) for n, dur in sorted({(r["n"], r.get("duration_s", 1)) for r in rows})}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "rows": rows,
                                   "inproc": inproc}, indent=1) + "\n")
    plot(rows, inproc)
    print("\n| UAVs | per process | wire | processes | real time factor | start-up | shut-down | reports | "
          "left behind | measured |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        w = r.get("wire", "per-uav")
        if not r.get("ok"):
            print(f"| {r['n']} | {r['k']} | {w} | - | failed | | | | | |")
            continue
        print(f"| {r['n']} | {r['k']} | {w} | {r['processes']} | {r['rtf']:.2f}x | {r['startup_s']} s | "
              f"{r['shutdown_s']} s | {r['reports']} | {r['left_behind']} | "
              f"{r.get('measured', 'before')} {r.get('commit', '')} |")
    print(f"\nwritten: {RESULTS.relative_to(ROOT)}, {FIGURE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
