"""An agent process beside the transport's floor (issue 12, part 1).

In the same session and on the same router: a realtime v-straight run of a deep V of N
UAVs (``v:K``, N = 2K + 1, ``--insecure`` so that plain clients can join its router) and,
while it flies, N bare zenoh-python processes, one per UAV, with exactly its agent's
message pattern: the same subscriptions on the run's own keys (its pose, obstacles,
the tick, the states of every UAV it listens to, the world's liveliness tokens), and a
50 Hz asyncio timer publishing a state and a command of the agent's sizes (on ``bare/``
keys, which one sink process subscribes to, as the world does to the agents' keys). The
bare process decodes nothing and computes nothing. Two bare receive paths run side by
side: ``callback``, every sample handed to the event loop (a wake-up each), and
``polled``, the realtime agent's own (the world's keys left in zenoh rings, the leaders'
states queued by their callbacks without a wake-up, both read at each period).

CPU per process over the same window (from 3 s after the bare processes are up to 2 s
before they stop), medians over the processes; the ratio agent / bare is the agent's
cost above the floor (goal: <= 1.5x).

    PYTHONPATH=. python bench/bench_agent_floor.py [--ns 5,11,21] [--seconds 20] [--agent-rx polled,wake]

Prints a markdown table and writes bench/results/agent_floor.json.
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

from bench.bench_runtime import env, find_endpoint, wait_first_tick  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "agent_floor.json"

BARE = r"""
import asyncio, sys, threading, time
import zenoh
sys.path.insert(0, sys.argv[1])
from swarm.core.config import load_scenario
from swarm.core.formation import potential_leaders
from swarm.wire.transport import Keys, open_session
root, ep, run, k, uid, seconds, n_state, n_cmd, mode = sys.argv[1:10]
uid, seconds = int(uid), float(seconds)
f = load_scenario("v-straight", [f'formation="v:{k}"']).flight_formation
keys = Keys(run)


async def main():
    loop = asyncio.get_running_loop()
    s = open_session(connect=[ep])
    got = [0]

    def handle(payload):
        got[0] += 1

    def cb(smp):
        loop.call_soon_threadsafe(handle, smp.payload.to_bytes())

    world = [keys.pose(uid), keys.obstacles(uid), keys.tick]
    states = [keys.state(lid) for lid in potential_leaders(f, f.index(uid))]
    queued, lock, rings = [], threading.Lock(), []
    if mode == "callback":  # every sample wakes the loop
        subs = [s.declare_subscriber(key, cb) for key in world + states]
    else:  # the realtime agent's receive path: the world's keys in rings, the states
        # queued by their callbacks without a wake-up, both read at each period
        def qcb(smp):
            raw = smp.payload.to_bytes()
            with lock:
                queued.append(raw)
        rings = [s.declare_subscriber(key, zenoh.handlers.RingChannel(8)) for key in world]
        subs = rings + [s.declare_subscriber(key, qcb) for key in states]
    subs += [s.liveliness().declare_subscriber(keys.alive_world, cb, history=True),
             s.liveliness().declare_subscriber(keys.alive_world_ids, cb, history=True)]
    pub_s = s.declare_publisher(f"bare/{uid}/state")
    pub_c = s.declare_publisher(f"bare/{uid}/cmd")
    state, cmd = b"s" * int(n_state), b"c" * int(n_cmd)
    tok = s.liveliness().declare_token(f"bare/alive/{uid}")
    period, t0, j = 0.02, loop.time(), 0
    while loop.time() - t0 < seconds:
        j += 1
        delay = t0 + j * period - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        for r in rings:
            while (smp := r.try_recv()) is not None:
                handle(smp.payload.to_bytes())
        if queued:
            with lock:
                q, queued[:] = list(queued), []
            for raw in q:
                handle(raw)
        pub_s.put(state)
        pub_c.put(cmd)
    print(got[0], flush=True)
    tok.undeclare()
    for x in subs:
        x.undeclare()
    s.close()


asyncio.run(main())
"""


def message_sizes() -> tuple[int, int]:
    """Bytes of an encoded state and command (the agent's two messages per step)."""
    from swarm.core.messages import CommandReport, StateMsg
    from swarm.wire import codec

    st = StateMsg(3, 1234, 24.68, 41.234567, -12.3456789, 0.0123456, 1.2345678, 1, (), 1734300000000000000)
    cmd = CommandReport(3, 1234, 24.68, 2.1234567, -0.1234567, 0.0123456, 1, 1.2345678, 41.2345678, -12.345678)
    return len(codec.encode(st)), len(codec.encode(cmd))


def cpu_s(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


SINK = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[1])
from swarm.wire.transport import open_session
s = open_session(connect=[sys.argv[2]])
sub = s.declare_subscriber("bare/**", zenoh.handlers.RingChannel(64))  # the bare puts reach somebody
t0 = time.time()
while time.time() - t0 < float(sys.argv[3]):
    while sub.try_recv() is not None:
        pass
    time.sleep(0.02)
s.close()
"""


def one(tmp: Path, n: int, seconds: float, modes: list[str], rx: str) -> dict[str, Any]:
    """One run of N agents (receive path ``rx``: ``polled``, the default, or ``wake``: every
    sample waking the loop, as before) beside N bare processes of each of ``modes``."""
    k = (n - 1) // 2
    out = tmp / f"run-{n}-{rx}"
    dur = seconds + 12.0
    cmd = [sys.executable, "-m", "swarm", "run", "v-straight", "--engine", "realtime", "--insecure",
           "--out", str(out), "--no-figures", "--no-record", "--quiet", "--timeout-s", "180",
           "--set", f'formation="v:{k}"', "--set", f"duration_s={dur:g}"]
    e = env()
    e["SWARM_RX_WAKE"] = "1" if rx == "wake" else "0"
    launcher = subprocess.Popen(cmd, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bare: dict[str, list[subprocess.Popen[str]]] = {m: [] for m in modes}
    sink: subprocess.Popen[str] | None = None
    try:
        ep = find_endpoint(launcher.pid)
        wait_first_tick(ep)
        run = next(c for p in psutil.Process(launcher.pid).children(recursive=True)
                   for c in [p.cmdline()] if "--run" in c)
        run_id = run[run.index("--run") + 1]
        script = tmp / "bare_agent.py"
        script.write_text(BARE)
        n_state, n_cmd = message_sizes()
        sink = subprocess.Popen([sys.executable, "-c", SINK, str(ROOT), ep, f"{seconds + 5:g}"], env=env(), text=True)
        for mode in modes:
            for uid in range(1, n + 1):
                bare[mode].append(subprocess.Popen(
                    [sys.executable, str(script), str(ROOT), ep, run_id, str(k), str(uid), f"{seconds:g}",
                     str(n_state), str(n_cmd), mode], env=env(), stdout=subprocess.PIPE, text=True))
        time.sleep(3.0)  # the bare processes' start-up is not in the window
        kids = psutil.Process(launcher.pid).children(recursive=True)
        agents = [p for p in kids if "agent" in p.cmdline()]
        bares = {m: [psutil.Process(b.pid) for b in bs] for m, bs in bare.items()}
        every = agents + [p for bs in bares.values() for p in bs]
        t1 = time.perf_counter()
        c1 = {p.pid: cpu_s(p) for p in every}
        time.sleep(max(1.0, seconds - 5.0))
        t2 = time.perf_counter()
        c2 = {p.pid: cpu_s(p) for p in every}
        window = t2 - t1
        received = {m: [int((b.communicate(timeout=60)[0] or "0").strip() or 0) for b in bs]
                    for m, bs in bare.items()}
        _, err = launcher.communicate(timeout=dur + 120)
    finally:
        for q in [*(b for bs in bare.values() for b in bs), *([sink] if sink else []), launcher]:
            if q.poll() is None:
                q.kill()
                q.wait()
    if not (out / "metrics.json").exists():  # a failed run keeps its directory: only a crash lands here
        raise RuntimeError(f"swarm run failed ({launcher.returncode}):\n{err[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())  # a failed run too: 2 cores saturated
    ag = m["runtime"]["agents"]
    steps = sum(a["steps"] for a in ag.values())
    miss = sum(a["deadline_misses"] for a in ag.values())

    def pct(ps: list[psutil.Process]) -> list[float]:
        return [100.0 * (c2[p.pid] - c1[p.pid]) / window for p in ps]

    a_pct = pct(agents)
    row: dict[str, Any] = {
        "n": n, "agent_rx": rx, "window_s": round(window, 2),
        "agent_cpu_pct": round(statistics.median(a_pct), 2),
        "agent_cpu_pct_range": [round(min(a_pct), 2), round(max(a_pct), 2)],
        "deadlines_met": round(1.0 - miss / max(1, steps + miss), 5), "verdict": m["verdict"]["status"],
        "bare": {}}
    for mode, ps in bares.items():
        b_pct = pct(ps)
        med = statistics.median(b_pct)
        row["bare"][mode] = {"cpu_pct": round(med, 2), "cpu_pct_range": [round(min(b_pct), 2), round(max(b_pct), 2)],
                             "received_per_s": round(statistics.median(received[mode]) / seconds, 1),
                             "ratio": round(row["agent_cpu_pct"] / med, 2) if med else None}
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ns", default="5,11,21", help="comma-separated N (odd: a deep V v:K)")
    ap.add_argument("--seconds", type=float, default=20.0, help="how long the bare processes fly")
    ap.add_argument("--bare", default="callback,polled",
                    help="bare receive paths, beside each other in every run: callback (every sample "
                         "wakes the loop), polled (the realtime agent's: rings and queued callbacks)")
    ap.add_argument("--agent-rx", default="polled",
                    help="the agents' receive paths, one run each: polled (today's), wake (every "
                         "sample waking the loop, SWARM_RX_WAKE=1: the path before)")
    args = ap.parse_args()
    modes = args.bare.split(",")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-floor-") as d:
        for n in (int(x) for x in args.ns.split(",")):
            for rx in args.agent_rx.split(","):
                print(f"N={n}, agents {rx} ...", flush=True)
                rows.append(one(Path(d), n, args.seconds, modes, rx))
                print(rows[-1], flush=True)
    res = {"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "cpus": os.cpu_count(), "rows": rows}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    print()
    head = "| N | agents' receive | agent CPU % of a core, median (min-max) |"
    rule = "| ---: | --- | ---: |"
    for mode in modes:
        head += f" bare ({mode}) CPU % | agent / bare ({mode}) |"
        rule += " ---: | ---: |"
    print(head + " agents' deadlines met |")
    print(rule + " ---: |")
    for r in rows:
        line = (f"| {r['n']} | {r['agent_rx']} | {r['agent_cpu_pct']:.2f} ({r['agent_cpu_pct_range'][0]:.2f}-"
                f"{r['agent_cpu_pct_range'][1]:.2f}) |")
        for mode in modes:
            b = r["bare"][mode]
            line += f" {b['cpu_pct']:.2f} ({b['cpu_pct_range'][0]:.2f}-{b['cpu_pct_range'][1]:.2f}) | {b['ratio']}x |"
        print(line + f" {100 * r['deadlines_met']:.2f} % |")
    print(f"\nwritten: {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
