"""Router failover time (issue 13, part 2): the last message through the old router to the
first through the new one, over several trials.

Cases, each with two routers (router-2 connected to router-1):

- ``kill``: bare zenoh-python clients, a publisher listing [router-1, router-2] and a
  subscriber listing [router-2, router-1], 250 Hz, ``kill -9`` of router-1: the gap the
  subscriber sees and the messages lost (sequence numbers);
- ``cut`` (root and ``ip netns``): the same across namespaces as deploy/netns.sh builds
  them (router-1, router-2 and the clients on three hosts), router-1's link cut
  (``ip link set eth0 down``), with the settings ``swarm run --routers 2`` uses (router
  and client lease 1 s, a client's open timeout 1 s), and beside it the clients on
  zenoh's default lease (10 s), the baseline;
- ``swarm``: ``swarm run v-straight --engine realtime --routers 2`` (secured), ``kill -9``
  of router-1 mid-run: ``metrics.json`` ``runtime.outage`` (the longest token gap the
  world saw, commands missed, the oldest command flown) and the verdict.

    .venv/bin/python bench/bench_failover.py [--trials 10] [--swarm-trials 3] [--cases kill,cut,swarm]

Writes bench/results/failover.json; prints a markdown table (medians and ranges).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.wire.transport import DEFAULT_LEASE_MS, FAILOVER_OPEN_TIMEOUT_MS  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "failover.json"
ZENOH_LEASE_MS = 10_000  # zenoh's default lease, what a client without one has
RATE_HZ = 250.0
N_MSG = 3000  # 12 s at 250 Hz; the router goes at message 250 (1 s)

ROUTER = """
import json, signal, sys, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("connect/endpoints", json.dumps(sys.argv[3:]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("transport/link/tx/lease", sys.argv[2])
s = zenoh.open(c)
print("ready", flush=True)
signal.sigwait({signal.SIGTERM, signal.SIGINT})
"""

CLIENT = """
import json, os, sys, time, zenoh
role, n, rate, open_ms = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps(sys.argv[5:]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("transport/unicast/open_timeout", open_ms)
c.insert_json5("transport/link/tx/lease", os.environ.get("CLIENT_LEASE_MS", "1000"))
s = zenoh.open(c)
if role == "pub":
    pub = s.declare_publisher("bench/failover", congestion_control=zenoh.CongestionControl.BLOCK)
    t0 = time.monotonic()
    for i in range(n):
        time.sleep(max(0.0, t0 + i / rate - time.monotonic()))
        pub.put(str(i).encode())
        if i == 250:
            print("go", flush=True)
    time.sleep(1.0)
    s.close()
else:
    got = []
    def on(smp):
        got.append((time.monotonic(), int(smp.payload.to_bytes())))
    sub = s.declare_subscriber("bench/failover", on)
    print("ready", flush=True)
    sys.stdin.readline()
    sub.undeclare()
    print(json.dumps(got), flush=True)
    s.close()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def gap_of(got: list[tuple[float, int]], event_t: float) -> dict[str, float]:
    """The subscriber's view of the outage: the longest silence between two messages
    that starts within 0.5 s of ``event_t`` (messages in flight may still arrive just
    after a link is cut), when it ended (NaN: nothing came back before the publisher
    stopped), and the sequence numbers never received."""
    ts = sorted(t for t, _ in got)
    gaps = [(b - a, b) for a, b in zip(ts, [*ts[1:], math.inf], strict=True) if event_t - 0.05 <= a <= event_t + 0.5]
    gap, back = max(gaps) if gaps else (math.nan, math.nan)
    if not math.isfinite(back):
        gap = back = math.nan
    return {"gap_ms": 1e3 * gap, "back_after_ms": 1e3 * (back - event_t), "lost": N_MSG - len({q for _, q in got})}


def _one(prefix: list[list[str]], eps: tuple[str, str], listen: tuple[str, str], lease_ms: int,
         open_ms: int, fail: Any, client_lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, float]:
    """One trial: routers in ``prefix[0]``, ``prefix[1]`` (command prefixes), clients in
    ``prefix[2]`` with their own lease ``client_lease_ms``; ``fail(r1)`` makes router-1
    go; returns :func:`gap_of`."""
    py = sys.executable
    env = {**os.environ, "CLIENT_LEASE_MS": str(int(client_lease_ms))}
    procs: list[subprocess.Popen[str]] = []
    try:
        r1 = subprocess.Popen([*prefix[0], py, "-c", ROUTER, listen[0], str(lease_ms)], stdout=subprocess.PIPE,
                              text=True)
        procs.append(r1)
        assert r1.stdout is not None and r1.stdout.readline().startswith("ready")
        r2 = subprocess.Popen([*prefix[1], py, "-c", ROUTER, listen[1], str(lease_ms), eps[0]],
                              stdout=subprocess.PIPE, text=True)
        procs.append(r2)
        assert r2.stdout is not None and r2.stdout.readline().startswith("ready")
        sub = subprocess.Popen([*prefix[2], py, "-c", CLIENT, "sub", "0", "0", str(open_ms), eps[1], eps[0]],
                               stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True, env=env)
        procs.append(sub)
        assert sub.stdout is not None and sub.stdout.readline().startswith("ready")
        pub = subprocess.Popen([*prefix[2], py, "-c", CLIENT, "pub", str(N_MSG), str(RATE_HZ), str(open_ms),
                                eps[0], eps[1]], stdout=subprocess.PIPE, text=True, env=env)
        procs.append(pub)
        assert pub.stdout is not None and pub.stdout.readline().startswith("go")
        t_fail = time.monotonic()
        fail(r1)
        pub.wait(60)
        assert sub.stdin is not None
        sub.stdin.write("\n")
        sub.stdin.flush()
        got = [tuple(x) for x in json.loads(sub.stdout.readline())]
        return gap_of(got, t_fail)  # type: ignore[arg-type]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()


def case_kill(trials: int) -> list[dict[str, float]]:
    out = []
    for _ in range(trials):
        p1, p2 = free_port(), free_port()
        eps = (f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}")
        out.append(_one([[], [], []], eps, eps, DEFAULT_LEASE_MS, FAILOVER_OPEN_TIMEOUT_MS,
                        lambda r: os.kill(r.pid, signal.SIGKILL)))
    return out


def case_cut(trials: int, client_lease_ms: int = DEFAULT_LEASE_MS) -> list[dict[str, float]] | str:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return "needs root and iproute2 (ip netns)"
    from bench.kernel_faults import Net

    net = Net("swfo", "10.82.0", 3)
    out = []
    try:
        for _ in range(trials):
            net.build()
            ns = [["ip", "netns", "exec", net.host(i)] for i in range(3)]
            eps = (f"tcp/{net.ip(0)}:7447", f"tcp/{net.ip(1)}:7447")
            out.append(_one(ns, eps, ("tcp/0.0.0.0:7447", "tcp/0.0.0.0:7447"), DEFAULT_LEASE_MS,
                            FAILOVER_OPEN_TIMEOUT_MS,
                            lambda r: subprocess.run(["ip", "-n", net.host(0), "link", "set", "eth0", "down"],
                                                     check=True), client_lease_ms))
            net.teardown()
    finally:
        net.teardown()
    return out


def case_swarm(trials: int) -> list[dict[str, Any]]:
    import psutil

    out = []
    for _ in range(trials):
        with tempfile.TemporaryDirectory() as td:
            run = Path(td) / "run"
            p = subprocess.Popen([sys.executable, "-m", "swarm", "run", "v-straight", "--engine", "realtime",
                                  "--routers", "2", "--set", "duration_s=10", "--out", str(run), "--no-figures",
                                  "--no-record", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
            try:
                victim = None
                deadline = time.monotonic() + 60
                while victim is None and time.monotonic() < deadline:
                    for c in psutil.Process(p.pid).children(recursive=True):
                        try:
                            cl = c.cmdline()
                        except psutil.NoSuchProcess:
                            continue
                        if "router" in cl and "--connect" not in cl and "--listen" in cl:
                            logs = list(Path(td).glob(".run.partial-*/logs/world.log"))
                            if any(b"all 5 agents up" in f.read_bytes() for f in logs):
                                victim = c
                    time.sleep(0.02)
                assert victim is not None, "the run did not start"
                os.kill(victim.pid, signal.SIGKILL)
                p.communicate(timeout=120)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            m = json.loads((run / "metrics.json").read_text())
            o = m["runtime"]["outage"]
            out.append({"rc": p.returncode, "verdict": m["verdict"]["status"], "lost": len(m["lost"]),
                        "reconnect_ms_max": o["reconnect_ms_max"], "commands_missed": o["commands_missed_total"],
                        "max_command_age_ms": max(o["max_command_age_ms"].values())})
    return out


def summary(rows: list[dict[str, Any]], key: str) -> str:
    """Median (min-max) over the trials that have a value; how many have none."""
    v = [float(r[key]) for r in rows if r[key] is not None and math.isfinite(float(r[key]))]
    none = len(rows) - len(v)
    text = f"{statistics.median(v):.1f} ({min(v):.1f}-{max(v):.1f})" if v else "-"
    return text + (f"; {none} of {len(rows)} not back within {N_MSG / RATE_HZ - 1:g} s" if none else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--swarm-trials", type=int, default=3)
    ap.add_argument("--cases", default="kill,cut,swarm")
    a = ap.parse_args()
    cases = a.cases.split(",")
    res: dict[str, Any] = {"rate_hz": RATE_HZ, "messages": N_MSG, "router_lease_ms": DEFAULT_LEASE_MS,
                           "open_timeout_ms": FAILOVER_OPEN_TIMEOUT_MS}
    if "kill" in cases:
        res["kill"] = case_kill(a.trials)
    if "cut" in cases:
        res["cut"] = case_cut(a.trials)
        res["cut_zenoh_lease"] = case_cut(a.trials, ZENOH_LEASE_MS)  # the baseline: clients on zenoh's lease
    if "swarm" in cases:
        res["swarm"] = case_swarm(a.swarm_trials)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1) + "\n")
    print(f"| case | trials | longest silence at the subscriber, ms | back after the event, ms | "
          f"messages lost of {N_MSG} |")
    print("| --- | --- | --- | --- | --- |")
    for name, what in (("kill", "kill -9 of router-1"), ("cut", "router-1's link cut (netns)"),
                       ("cut_zenoh_lease", "the same, clients on zenoh's 10 s lease (baseline)")):
        rows = res.get(name)
        if isinstance(rows, str):
            print(f"| {what} | - | {rows} | | |")
        elif rows:
            print(f"| {what} | {len(rows)} | {summary(rows, 'gap_ms')} | {summary(rows, 'back_after_ms')} | "
                  f"{summary(rows, 'lost')} |")
    if res.get("swarm"):
        rows = res["swarm"]
        print()
        print("| swarm run --routers 2, realtime, kill -9 of router-1 | trials | reconnect (longest token gap), ms "
              "| commands missed | oldest command flown, ms | verdicts | UAVs lost |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        print(f"| v-straight, 5 UAVs | {len(rows)} | {summary(rows, 'reconnect_ms_max')} | "
              f"{summary(rows, 'commands_missed')} | {summary(rows, 'max_command_age_ms')} | "
              f"{', '.join(sorted({r['verdict'] for r in rows}))} | {sum(r['lost'] for r in rows)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
