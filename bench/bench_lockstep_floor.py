"""The lockstep round trip's floor (issue 12, part 4): how fast a tick can go on zenoh-python
with the lockstep message pattern and nothing else, beside the real runs.

A lockstep tick is a round trip: the world puts tick k and the poses, every agent steps
once it holds them (and its leaders' states of tick k-1) and puts its state and command,
the world moves on once it holds every command. Here bare processes do exactly that on
one router of their own (the run's ``swarm router``, no credentials), with payloads of
the agent's sizes, and decode nothing and compute nothing: each sample is handed to an
asyncio loop as the runtime's inbox does (a zenoh callback in zenoh's thread, a lock, one
``call_soon_threadsafe`` per wake-up), each message put on a declared publisher. Two
placements, as ``swarm run``'s:

- ``per-uav``: one process per UAV, each on its own keys (tick, its pose, the states of
  the UAVs it listens to in the formation; its state and command);
- ``batched``: K UAVs a process, one poses batch in and one states batch and one
  commands batch out a tick (``--wire batched``; all of a process's leaders are its own).

Beside each, the real lockstep run of the same formation and placement, in the same
session. The real time factor is simulated time (50 Hz ticks) over wall time from the
first tick to the last (the real run's ``metrics.json`` ``runtime.wall_s``), medians over
the repetitions. The bare floor puts no per-UAV state for a leader in another process
(the runtime does, for the few followers across a process boundary): it is a bound from
above on the speed the transport allows this pattern.

    PYTHONPATH=. python bench/bench_lockstep_floor.py [--cases 7:1,7:7,301:75] [--ticks 3000] [--repeat 3]

A case ``N:K`` is hex-straight for N = 7, else the deep V ``v:(N-1)/2``. Prints a markdown
table and writes bench/results/lockstep_floor.json.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_runtime import commit, env  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "lockstep_floor.json"
DT_S = 0.02
# payload sizes of the runtime's messages (bytes on the wire, hex-straight, sniffed from a
# lockstep run: a tick 55, a pose 95, a state 124, a command 152; on the batched wire a
# batch of seven: poses 394, states 525, commands 606, i.e. about 57, 75 and 87 an entry)
SIZE = {"tick": 55, "pose": 95, "state": 124, "cmd": 152, "poses": 57, "states": 75, "cmds": 87}

# what both bare processes share: the session, the padding, the runtime's receive path
PRELUDE = r"""
import asyncio, collections, json, os, struct, sys, threading, time
import zenoh
ep, spec = sys.argv[1], json.loads(sys.argv[2])
SIZE = spec["size"]; batched = spec["batched"]

def pad(seq, n):
    return struct.pack("<I", seq) + bytes(max(0, n - 4))

def session():
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"'); conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false"); conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)

def inbox(loop, handle):
    # a zenoh callback handing each sample to handle(key, raw) on the loop, as
    # swarm.wire.transport.Inbox does: copy, queue, one wake-up for what waits
    q, lock, armed = collections.deque(), threading.Lock(), [False]
    def drain():
        with lock:
            items = list(q); q.clear(); armed[0] = False
        for key, raw in items:
            handle(key, raw)
    def cb(smp):
        item = (str(smp.key_expr), smp.payload.to_bytes())
        with lock:
            q.append(item)
            if not armed[0]:
                armed[0] = True
                loop.call_soon_threadsafe(drain)
    return cb
"""

# one process: its UAVs and, per UAV, whom it listens to (per-uav), or its group (batched)
BARE_AGENT = PRELUDE + r"""
uavs = spec["uavs"]; listens = {int(k): v for k, v in spec["listens"].items()}; g = spec["group"]

async def main():
    loop = asyncio.get_running_loop()
    s = session()
    done = asyncio.Event()
    tick = [-1]; pose = {}; got = collections.defaultdict(lambda: -1); stepped = {u: -1 for u in uavs}
    cb = inbox(loop, lambda key, raw: on(key, raw))
    pub = {}
    def P(key):
        if key not in pub:
            pub[key] = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                           priority=zenoh.Priority.REAL_TIME)
        return pub[key]
    def on(key, raw):
        seq = struct.unpack_from("<I", raw)[0]
        parts = key.split("/")
        if parts[1] == "tick":
            if seq == 0xFFFFFFFF:
                done.set(); return
            tick[0] = seq
        elif parts[1] == "group":
            for u in uavs: pose[u] = seq
        elif parts[3] == "pose":
            pose[int(parts[2])] = seq
        else:
            got[int(parts[2])] = seq
        try_step()
    def try_step():
        k = tick[0]
        if batched:
            if stepped[uavs[0]] < k and pose.get(uavs[0]) == k:
                for u in uavs: stepped[u] = k
                P(f"floor/group/{g}/states").put(pad(k, SIZE["states"] * len(uavs)))
                P(f"floor/group/{g}/cmds").put(pad(k, SIZE["cmds"] * len(uavs)))
            return
        for u in uavs:
            if stepped[u] < k and pose.get(u) == k and all(got[l] >= k - 1 for l in listens[u]):
                stepped[u] = k
                P(f"floor/uav/{u}/state").put(pad(k, SIZE["state"]))
                P(f"floor/uav/{u}/cmd").put(pad(k, SIZE["cmd"]))
    subs = [s.declare_subscriber("floor/tick", cb)]
    if batched:
        subs.append(s.declare_subscriber(f"floor/group/{g}/poses", cb))
    else:
        for u in uavs:
            subs.append(s.declare_subscriber(f"floor/uav/{u}/pose", cb))
        for l in sorted({l for u in uavs for l in listens[u]}):
            subs.append(s.declare_subscriber(f"floor/uav/{l}/state", cb))
    tok = s.liveliness().declare_token(f"floor/alive/{g}")
    await done.wait()
    tok.undeclare()
    for x in subs: x.undeclare()
    s.close()

asyncio.run(main())
"""

BARE_WORLD = PRELUDE + r"""
groups = spec["groups"]; ticks = spec["ticks"]; uavs = [u for g in groups for u in g]

async def main():
    loop = asyncio.get_running_loop()
    s = session()
    up = set(); ready = asyncio.Event(); finished = asyncio.Event()
    k = [0]; cmds = [0]; want = len(groups) if batched else len(uavs)
    cb = inbox(loop, lambda key, raw: on(key, raw))
    def alive(smp):
        up.add(str(smp.key_expr))
        if len(up) == len(groups):
            loop.call_soon_threadsafe(ready.set)
    opt = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME)
    ptick = s.declare_publisher("floor/tick", **opt)
    if batched:
        pposes = [s.declare_publisher(f"floor/group/{i}/poses", **opt) for i in range(len(groups))]
    else:
        pposes = [s.declare_publisher(f"floor/uav/{u}/pose", **opt) for u in uavs]
    def send():
        ptick.put(pad(k[0], SIZE["tick"]))
        if batched:
            for i, p in enumerate(pposes): p.put(pad(k[0], SIZE["poses"] * len(groups[i])))
        else:
            for p in pposes: p.put(pad(k[0], SIZE["pose"]))
    def on(key, raw):
        if struct.unpack_from("<I", raw)[0] != k[0]:
            return
        cmds[0] += 1
        if cmds[0] == want:
            cmds[0] = 0
            k[0] += 1
            if k[0] == ticks:
                finished.set()
            else:
                send()
    # what the world takes in without a [faults] table: the commands, from the agents only
    remote = zenoh.Locality.REMOTE
    subs = [s.declare_subscriber("floor/group/*/cmds" if batched else "floor/uav/*/cmd", cb, allowed_origin=remote),
            s.liveliness().declare_subscriber("floor/alive/*", alive, history=True)]
    await ready.wait()
    t0, c0 = time.perf_counter(), os.times()
    send()
    await finished.wait()
    wall = time.perf_counter() - t0
    c1 = os.times()
    ptick.put(struct.pack("<I", 0xFFFFFFFF))
    print(json.dumps({"wall_s": wall, "world_cpu_s": (c1.user - c0.user) + (c1.system - c0.system)}), flush=True)
    for x in subs: x.undeclare()
    s.close()

asyncio.run(main())
"""


def formation_of(n: int) -> tuple[str, str, list[int], dict[int, list[int]]]:
    """The scenario and formation of case ``n``, its UAV ids in formation order, and whom
    each listens to from the start (as the runtime's agent does)."""
    from swarm.core.config import load_scenario
    from swarm.runtime.agent_node import first_listen

    if n == 7:
        scen, form = "hex-straight", ""
    else:
        scen, form = "v-straight", f"v:{(n - 1) // 2}"
    s = load_scenario(scen, [f'formation="{form}"'] if form else None)
    f = s.flight_formation
    ids = list(f.ids)
    return scen, form, ids, {ids[i]: list(first_listen(s, f, i)) for i in range(len(ids))}


def run_floor(n: int, k: int, ticks: int) -> dict[str, Any]:
    """One bare lockstep run of ``n`` UAVs, ``k`` a process."""
    _, _, ids, listens = formation_of(n)
    groups = [ids[i:i + k] for i in range(0, len(ids), k)]
    batched = k > 1
    e = env()
    router = subprocess.Popen([sys.executable, "-m", "swarm", "router", "--listen", "tcp/127.0.0.1:0",
                               "--insecure"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=e)
    procs: list[subprocess.Popen[str]] = []
    try:
        assert router.stdout is not None
        line = router.stdout.readline().split()
        if not line or line[0] != "ready":
            raise RuntimeError("the router did not start")
        ep = line[1]
        for gi, g in enumerate(groups):
            spec = {"size": SIZE, "uavs": g, "listens": {u: listens[u] for u in g}, "group": gi,
                    "batched": batched}
            procs.append(subprocess.Popen([sys.executable, "-c", BARE_AGENT, ep, json.dumps(spec)], env=e, text=True))
        world = subprocess.Popen([sys.executable, "-c", BARE_WORLD, ep, json.dumps(
            {"size": SIZE, "groups": groups, "batched": batched, "ticks": ticks})],
            stdout=subprocess.PIPE, env=e, text=True)
        procs.append(world)
        out, _ = world.communicate(timeout=600)
        res = json.loads(out.strip().splitlines()[-1])
        for p in procs:
            p.wait(timeout=30)
        return {"placement": "per-uav" if not batched else "batched", "processes": len(groups),
                "rtf": ticks * DT_S / res["wall_s"], "ms_per_tick": res["wall_s"] / ticks * 1e3,
                "world_cpu_ms_per_tick": res["world_cpu_s"] / ticks * 1e3}
    finally:
        for p in [*procs, router]:
            if p.poll() is None:
                p.kill()
                p.wait()


def run_real(n: int, k: int, ticks: int) -> dict[str, Any]:
    """The real lockstep run of the same case (secured, as ``swarm run`` flies by default)."""
    scen, form, _, _ = formation_of(n)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "swarm", "run", scen, "--engine", "lockstep", "--agents-per-process", str(k),
               "--set", f"duration_s={ticks * DT_S}", "--no-figures", "--no-record", "--quiet", "--out", str(out)]
        if k > 1:
            cmd += ["--wire", "batched"]
        if form:
            cmd += ["--set", f'formation="{form}"']
        r = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=1800)
        if r.returncode != 0:
            raise RuntimeError(f"swarm run {scen} failed ({r.returncode}): {r.stderr.strip()[-300:]}")
        rt = json.loads((out / "metrics.json").read_text())["runtime"]
    return {"placement": "per-uav" if k == 1 else "batched", "rtf": ticks * DT_S / rt["wall_s"],
            "ms_per_tick": rt["wall_s"] / rt["ticks"] * 1e3}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="7:1,7:7,301:75")
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    cases = [tuple(int(x) for x in c.split(":")) for c in a.cases.split(",")]
    rows: list[dict[str, Any]] = []
    for rep in range(a.repeat):
        for n, k in cases:
            t = a.ticks if n < 100 else max(200, a.ticks // 3)
            for what, fn in (("floor", run_floor), ("swarm", run_real)):
                r = fn(n, k, t)
                r.update(n=n, k=k, what=what, rep=rep, ticks=t)
                rows.append(r)
                print(f"{n}:{k} {what}: {r['rtf']:.2f}x ({r['ms_per_tick']:.3f} ms a tick)", file=sys.stderr)
    print("| UAVs | per process | wire | processes | bare floor, x real time | swarm, x real time | swarm / floor | "
          "floor, ms a tick | swarm, ms a tick | bare world's CPU a tick |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    summary = []
    for n, k in cases:
        f = [r for r in rows if (r["n"], r["k"], r["what"]) == (n, k, "floor")]
        s = [r for r in rows if (r["n"], r["k"], r["what"]) == (n, k, "swarm")]
        med = {w: {m: statistics.median(r[m] for r in rs) for m in ("rtf", "ms_per_tick")}
               for w, rs in (("floor", f), ("swarm", s))}
        med["floor"]["world_cpu_ms_per_tick"] = statistics.median(r["world_cpu_ms_per_tick"] for r in f)
        summary.append({"n": n, "k": k, **med})
        print(f"| {n} | {k} | {'batched' if k > 1 else 'per-uav'} | {f[0]['processes']} | {med['floor']['rtf']:.1f}x "
              f"({min(r['rtf'] for r in f):.1f}-{max(r['rtf'] for r in f):.1f}) | {med['swarm']['rtf']:.1f}x "
              f"({min(r['rtf'] for r in s):.1f}-{max(r['rtf'] for r in s):.1f}) | "
              f"{med['swarm']['rtf'] / med['floor']['rtf']:.2f} | {med['floor']['ms_per_tick']:.2f} | "
              f"{med['swarm']['ms_per_tick']:.2f} | {med['floor']['world_cpu_ms_per_tick']:.2f} ms |")
    RESULTS.write_text(json.dumps({"commit": commit(), "date": time.strftime("%Y-%m-%d"), "rows": rows,
                                   "summary": summary}, indent=1) + "\n")
    return 0 if all(math.isfinite(r["rtf"]) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
