"""What each process of a multi-process run costs while it ticks, with nothing added to it:
its CPU (every thread: Python's and zenoh's) read from the OS, alternating checkouts.

A profiler or a timer around each call adds its own cost to every call it wraps, and a
change that removes calls then looks faster than it is (bench/README.md, issue 12). This
reads ``psutil``'s CPU times of the world, the router and every agent process of a run
four times a second, and takes the middle half of the span in which the world ticks
(from its log's first tick to its last: start-up, the reports and the writing of the run
directory left out). Per tick: CPU over that window divided by the ticks in it (the
run's real time factor, ``metrics.json``, times its rate).

    PYTHONPATH=. python bench/bench_process_cpu.py --roots /path/to/base,. --repeat 4

Each root is a checkout (its own ``swarm`` on ``PYTHONPATH``), run in turn, the order
flipped every round; medians at the end. Default case: the 1001-UAV deep V (``v:500``) in
lockstep in 4 agent processes on the batched wire, 16 s simulated.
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
RESULTS = ROOT / "bench" / "results" / "process_cpu.json"
CASE = ["v-straight", "--set", 'formation="v:500"', "--agents-per-process", "251", "--set",
        "duration_s=16", "--engine", "lockstep", "--wire", "batched"]
SAMPLE_S = 0.25


def _role(p: psutil.Process) -> str:
    cmd = p.cmdline()
    i = cmd.index("swarm") + 1 if "swarm" in cmd else len(cmd)  # python -m swarm <role> ...
    return cmd[i] if i < len(cmd) else "?"


def _clock(line: str) -> float:
    """Seconds since midnight of a log line's ``HH:MM:SS.mmm`` (its first word)."""
    h, m, s = line.split()[0].split(":")
    return 3600 * int(h) + 60 * int(m) + float(s)


def one(root: Path, case: list[str], duration_s: float) -> dict[str, Any]:
    """One run of ``case`` from checkout ``root``: real time factor and CPU per tick by role."""
    out = Path(tempfile.mkdtemp(prefix="bench-cpu-")) / "run"
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "run", *case, "--no-figures", "--no-record",
                             "--quiet", "--out", str(out)], cwd=root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    launcher = psutil.Process(proc.pid)
    samples: list[tuple[float, dict[int, tuple[str, float]]]] = []
    while proc.poll() is None:
        snap = {}
        for c in launcher.children(recursive=True):
            try:
                t = c.cpu_times()
                snap[c.pid] = (_role(c), t.user + t.system)
            except psutil.Error:
                continue
        now = time.time()
        lt = time.localtime(now)  # the logs' clock
        samples.append((3600 * lt.tm_hour + 60 * lt.tm_min + lt.tm_sec + now % 1.0, snap))
        time.sleep(SAMPLE_S)
    if proc.returncode != 0:
        raise SystemExit(f"the run failed ({proc.returncode}): {proc.stderr.read().decode()[-400:]}")
    # the ticking phase, from the world's log: its "tick 0" line to its "ticks done" line
    marks = [_clock(line) for line in (out / "logs" / "world.log").read_text().splitlines()
             if " tick 0 / " in line or " ticks done" in line]
    lo, hi = marks[0] + 0.25 * (marks[-1] - marks[0]), marks[0] + 0.75 * (marks[-1] - marks[0])
    inside = [s for s in samples if lo <= s[0] <= hi]
    (t0, a), (t1, b) = inside[0], inside[-1]
    agents = sum(1 for r, _ in b.values() if r == "agent")
    rate: dict[str, list[float]] = {}
    for pid, (role, cpu) in b.items():
        if pid in a:
            rate.setdefault(role, []).append((cpu - a[pid][1]) / (t1 - t0))  # cores
    m = json.loads((out / "metrics.json").read_text())
    rtf = duration_s / m["runtime"]["wall_s"]
    ticks_per_s = rtf / m["dt_s"]
    per = {role: 1e3 * sum(v) / len(v) / ticks_per_s for role, v in rate.items()}  # ms a tick, one process
    return {"rtf": rtf, "agent_ms": per.get("agent"), "world_ms": per.get("world"),
            "router_ms": per.get("router"), "cores_busy": sum(sum(v) for v in rate.values()),
            "agent_processes": agents}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--roots", default=".", help="checkouts, comma separated (default: this one)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration-s", type=float, default=16.0)
    args = ap.parse_args()
    roots = [Path(r).resolve() for r in args.roots.split(",")]
    case = [a if a != "duration_s=16" else f"duration_s={args.duration_s:g}" for a in CASE]
    rows: dict[str, list[dict[str, Any]]] = {str(r): [] for r in roots}
    for k in range(args.repeat):
        for r in roots if k % 2 == 0 else roots[::-1]:
            x = one(r, case, args.duration_s)
            rows[str(r)].append(x)
            print(f"{r}: {x['rtf']:.3f}x, agent process {x['agent_ms']:.2f} ms a tick, world "
                  f"{x['world_ms']:.2f} ms, router {x['router_ms']:.2f} ms, {x['cores_busy']:.2f} cores busy",
                  flush=True)
    summary = {}
    for r, xs in rows.items():
        med = {key: statistics.median(x[key] for x in xs) for key in ("rtf", "agent_ms", "world_ms",
                                                                     "router_ms", "cores_busy")}
        summary[r] = med
        print(f"median {r}: {med['rtf']:.3f}x, agent process {med['agent_ms']:.2f} ms a tick, "
              f"world {med['world_ms']:.2f} ms, router {med['router_ms']:.2f} ms, "
              f"{med['cores_busy']:.2f} cores busy")
    RESULTS.write_text(json.dumps({"case": case, "repeat": args.repeat, "runs": rows, "median": summary},
                                  indent=1) + "\n")


if __name__ == "__main__":
    main()
