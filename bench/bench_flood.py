"""Flooding a follower's leader key (issue 10): a realtime v-straight run, clean, then under
each attack of ``tests/attacks.py`` on ``uav/1/state`` (the leader of followers 2 and 3):

- ``replay``: 20,000 replayed real states a second for 20 s;
- ``big``: 20 payloads of 1 MiB a second for 20 s.

The run is ``--insecure`` (the attacker is a plain zenoh client; a secured run refuses it
outright). Per run: the followers' deadline misses, the formation's deviation, the peak
RSS of every process (sampled every 0.2 s from 4 s after start-up to the flood's end:
the start-up and the end of a run have peaks of their own, which vary by 20 MiB from
run to run), the world's lag, the verdict. Repeats
``--reps`` times, alternating clean and attacked runs; medians and ranges.

    PYTHONPATH=. python bench/bench_flood.py [--reps 3] [--seconds 20]

Prints a markdown table and writes bench/results/flood.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
FOLLOWERS = ("2", "3")


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [e.get("PYTHONPATH")])])
    e["PYTHONUNBUFFERED"] = "1"
    return e


def role(p: psutil.Process) -> str:
    cl = p.cmdline()
    if "router" in cl:
        return "router"
    if "world" in cl:
        return "world"
    if "agent" in cl and "--id" in cl:
        return f"agent-{cl[cl.index('--id') + 1]}"
    return "launcher" if "run" in cl else "other"


WARM_S = 4.0  # RSS peaks over [WARM_S, seconds] after the router is up: the flood, not the
# start-up or the end of the run (writing its results), which have peaks of their own


def sample_rss(pid: int, peaks: dict[str, float], stop: threading.Event, warm: threading.Event) -> None:
    root = psutil.Process(pid)
    while not stop.is_set():
        if not warm.is_set():
            stop.wait(0.1)
            continue
        try:
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return
        for p in procs:
            try:
                r = role(p)
                peaks[r] = max(peaks.get(r, 0.0), p.memory_info().rss / 2**20)
            except psutil.Error:
                continue
        stop.wait(0.2)


def one_run(tmp: Path, attack: str | None, seconds: float, rep: int) -> dict[str, Any]:
    out = tmp / f"{attack or 'clean'}-{rep}"
    duration = seconds + 6.0
    cmd = [sys.executable, "-m", "swarm", "run", "v-straight", "--engine", "realtime", "--insecure",
           "--out", str(out), "--no-figures", "--no-record", "--set", f"duration_s={duration:g}"]
    p = subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peaks: dict[str, float] = {}
    stop, warm = threading.Event(), threading.Event()
    sampler = threading.Thread(target=sample_rss, args=(p.pid, peaks, stop, warm), daemon=True)
    sampler.start()
    sent: dict[str, Any] = {}
    try:
        assert p.stderr is not None
        line = p.stderr.readline()
        m = re.search(r"run (\S+): router at (\S+),", line)
        if m is None:
            raise RuntimeError(f"no router line: {line!r}")
        run, ep = m.group(1), m.group(2)
        threading.Timer(WARM_S, warm.set).start()
        threading.Timer(seconds, stop.set).start()
        if attack is not None:
            a = subprocess.run([sys.executable, str(ROOT / "tests" / "attacks.py"), attack, "--connect", ep,
                                "--run", run, "--seconds", f"{seconds:g}"], env=env(), capture_output=True,
                               text=True, timeout=seconds + 60)
            sent = json.loads(a.stdout.strip().splitlines()[-1])
        _, err = p.communicate(timeout=duration + 90)
    finally:
        stop.set()
        if p.poll() is None:
            p.kill()
    if p.returncode != 0:
        raise RuntimeError(f"run failed ({p.returncode}): {err[-2000:]}")
    doc = json.loads((out / "metrics.json").read_text())
    rt = doc["runtime"]
    ag = rt["agents"]

    def met(uid: str) -> float:
        a = ag[uid]
        return 100.0 * a["steps"] / (a["steps"] + a["deadline_misses"])

    return {
        "attack": attack or "clean", "sent": sent.get("sent", 0), "rate": sent.get("rate", 0.0),
        "deadlines_met_pct": min(met(u) for u in FOLLOWERS),
        "max_deviation_m": doc["final_max_deviation_m"],
        "holding_deviation_m": max(u.get("max_deviation_clear_m") or 0.0 for u in doc["uav"].values()),
        "world_behind_s": rt["max_behind_s"],
        "rss_mb": dict(sorted(peaks.items())),
        "refused": sum(ag[u]["rejected"] for u in FOLLOWERS),
        "superseded": sum(ag[u]["superseded"] for u in FOLLOWERS),
        "verdict": doc["verdict"]["status"],
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-flood-") as d:
        for rep in range(args.reps):
            for attack in (None, "replay", "big"):
                r = one_run(Path(d), attack, args.seconds, rep)
                print(json.dumps(r), flush=True)
                rows.append(r)
    res = {"host": {"cpus": os.cpu_count(), "load_avg_end": os.getloadavg()}, "seconds": args.seconds,
           "runs": rows}
    (ROOT / "bench" / "results").mkdir(exist_ok=True)
    (ROOT / "bench" / "results" / "flood.json").write_text(json.dumps(res, indent=1))
    print_table(rows)
    return 0


def rng(xs: list[float], fmt: str) -> str:
    med = statistics.median(xs)
    return f"{med:{fmt}} ({min(xs):{fmt}}-{max(xs):{fmt}})" if len(xs) > 1 else f"{med:{fmt}}"


def print_table(rows: list[dict[str, Any]]) -> None:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["attack"], []).append(r)
    clean = by["clean"]

    def peak(rs: list[dict[str, Any]], who: str) -> list[float]:
        return [max((v for k, v in r["rss_mb"].items() if k.startswith(who)), default=0.0) for r in rs]

    print("| run | sent (median) | followers' deadlines met % | final max deviation m | holding deviation m "
          "| world behind s | peak RSS MiB: agent / world / router | RSS vs clean | verdict |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    base = {w: statistics.median(peak(clean, w)) for w in ("agent", "world", "router")}
    for name in ("clean", "replay", "big"):
        rs = by.get(name, [])
        if not rs:
            continue
        pk = {w: peak(rs, w) for w in ("agent", "world", "router")}
        ratio = max(statistics.median(pk[w]) / base[w] for w in pk if base[w] > 0)

        def col(k: str, fmt: str, rs: list[dict[str, Any]] = rs) -> str:
            return rng([r[k] for r in rs], fmt)

        sent = "-" if name == "clean" else (f"{statistics.median(r['sent'] for r in rs):,.0f} at "
                                            f"{statistics.median(r['rate'] for r in rs):,.0f}/s")
        print(f"| {name} | {sent} | {col('deadlines_met_pct', '.2f')} | "
              f"{col('max_deviation_m', '.3f')} | {col('holding_deviation_m', '.3f')} | "
              f"{col('world_behind_s', '.3f')} | "
              f"{rng(pk['agent'], '.0f')} / {rng(pk['world'], '.0f')} / {rng(pk['router'], '.0f')} | "
              f"{100 * (ratio - 1):+.0f} % | {', '.join(sorted({r['verdict'] for r in rs}))} |")


if __name__ == "__main__":
    sys.exit(main())
