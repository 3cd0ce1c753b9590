"""Benchmark of the in-process engine (:func:`swarm.engines.inproc.run_inprocess`) on this host.

Speed is simulated seconds per wall second ("x real time") of a whole run: setup,
the tick loop and the metrics at the end. Cases:

1. ``hex-straight`` as built in: 7 UAVs, everything on (modes, obstacle sensing,
   recording, metrics).
2. A generated deep V of ~1000 UAVs (``v:500``, 1001 UAVs) and one of ~10,000
   (``v:5000``, 10,001 UAVs), the v-straight scenario without its obstacle; the
   10,000 case flies a shorter time.

Each case also runs with recording (and so metrics) off, and beside it a *bare*
baseline written here: the same N flying the same time with only a saturated PI
on the body-frame error and the integration, all vectorized numpy, which is about
the least a numpy step of N UAVs costs. A profiled run gives the share of time in
each part (sensing, agent, dynamics, recording, metrics).

Prints a markdown table (medians over the repetitions, with their range) and writes
bench/results/engine.json.

    PYTHONPATH=. python bench/bench_engine.py [--quick] [--reps 5]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.core.agent import AgentBatch  # noqa: E402
from swarm.core.agent.avoidance import Avoidance  # noqa: E402
from swarm.core.config import Scenario, load_scenario, load_scenario_data, scenario_from_dict  # noqa: E402
from swarm.core.formation import Formation, load_formation  # noqa: E402
from swarm.engines import inproc  # noqa: E402
from world.sim import WorldSim  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "engine.json"
RESULTS_QUICK = ROOT / "bench" / "results" / "engine-quick.json"


# ------------------------------------------------------------------ cases
def deep_v(k: int, duration_s: float) -> tuple[Scenario, Formation]:
    """v-straight with a generated V of 2k + 1 UAVs and no obstacle, and its formation
    (loaded once: the runs get it, instead of loading and checking it each time)."""
    data, source, base = load_scenario_data("v-straight")
    data = dict(data, formation=f"v:{k}", duration_s=duration_s)
    data.pop("obstacle", None)
    s = scenario_from_dict(data, source, base)
    s.use_formation(load_formation(f"v:{k}"))
    return s, s.flight_formation


def cases(quick: bool) -> list[tuple[str, Scenario, Formation]]:
    hex_s = load_scenario("hex-straight")
    if quick:
        hex_s = scenario_from_dict(dict(load_scenario_data("hex-straight")[0], duration_s=10.0))
    return [
        ("hex-straight (all on)", hex_s, hex_s.flight_formation),
        ("v:500, no obstacle", *deep_v(500, 4.0 if quick else 40.0)),
        ("v:5000, no obstacle", *deep_v(5000, 1.0 if quick else 4.0)),
    ]


# ------------------------------------------------------------------ bare baseline
def bare_run(s: Scenario, f: Formation) -> float:
    """Only the controller and the dynamics, vectorized, for f.n UAVs and s's ticks:
    each UAV tracks its slot behind a leader reference flying straight, with a
    saturated PI on the body-frame error (Eq 13-14), a heading P law (Eq 17) and an
    Euler step of Eq 11. Returns the wall time of the loop, s."""
    c = s.control
    n, dt = f.n, s.dt_s
    ticks = int(round(s.duration_s / dt))
    rng = np.random.default_rng(s.seed)
    slots = f.rel_slots.copy()
    p = slots + rng.uniform(-3.0, 3.0, (n, 2))
    psi = rng.uniform(-1.0, 1.0, n)
    xi = np.zeros((n, 2))
    v_ref = np.array([s.leader.speed_mps, 0.0])
    lo = np.tile([c.vx_min_mps, -c.vy_max_mps], (n, 1))
    hi = np.tile([c.vx_max_mps, c.vy_max_mps], (n, 1))
    t0 = time.perf_counter()
    for k in range(ticks):
        target = slots + v_ref * (k * dt)
        cs, sn = np.cos(psi), np.sin(psi)
        e = p - target
        eb = np.stack([cs * e[:, 0] + sn * e[:, 1], -sn * e[:, 0] + cs * e[:, 1]], -1)
        u_raw = -c.kp * eb - c.ki * xi
        u = np.minimum(np.maximum(u_raw, lo), hi)
        xi += np.where(u == u_raw, eb, 0.0) * dt  # anti-windup
        w = np.clip(-c.kpsi * ((psi + np.pi) % (2 * np.pi) - np.pi), -c.w_max_radps, c.w_max_radps)
        p = p + dt * np.stack([cs * u[:, 0] - sn * u[:, 1], sn * u[:, 0] + cs * u[:, 1]], -1)
        psi = psi + w * dt
    return time.perf_counter() - t0


# ------------------------------------------------------------------ profile
PARTS: dict[str, list[tuple[type | Any, str]]] = {
    "sensing": [(WorldSim, "sense")],
    "agent": [(AgentBatch, "on_pose"), (AgentBatch, "on_obstacles"),
              (AgentBatch, "on_leader_arrays"), (AgentBatch, "step")],
    "dynamics": [(WorldSim, "heading_trig"), (WorldSim, "advance")],
    "recording": [(WorldSim, "record")],
    "metrics": [(inproc, "compute_metrics")],
    "setup": [(WorldSim, "__init__"), (AgentBatch, "__init__")],
}
SUB_PARTS = {"agent: obstacle geometry": [(Avoidance, "y_obs")]}


@contextmanager
def timed(parts: dict[str, list[tuple[Any, str]]]) -> Iterator[dict[str, float]]:
    """Wrap the named functions with timers; yields the seconds spent per part."""
    spent = dict.fromkeys(parts, 0.0)
    saved: list[tuple[Any, str, Any]] = []

    def wrap(fn: Callable[..., Any], part: str) -> Callable[..., Any]:
        @functools.wraps(fn)
        def inner(*a: Any, **kw: Any) -> Any:
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[part] += time.perf_counter() - t
        return inner

    for part, fns in parts.items():
        for owner, name in fns:
            saved.append((owner, name, getattr(owner, name)))
            setattr(owner, name, wrap(getattr(owner, name), part))
    try:
        yield spent
    finally:
        for owner, name, fn in reversed(saved):
            setattr(owner, name, fn)


def profile(s: Scenario, f: Formation) -> dict[str, float]:
    """Share of a run's wall time per part (the timers cost a few us per tick)."""
    with timed({**PARTS, **SUB_PARTS}) as spent:
        t0 = time.perf_counter()
        inproc.run_inprocess(s)
        total = time.perf_counter() - t0
    shares = {k: v / total for k, v in spent.items()}
    shares["engine loop, other"] = 1.0 - sum(shares[k] for k in PARTS)
    return shares


# ------------------------------------------------------------------ main
def x_real(s: Scenario, wall_s: float) -> float:
    return s.duration_s / wall_s


def run_case(name: str, s: Scenario, f: Formation, reps: int) -> dict[str, Any]:
    full, bare, norec = [], [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        inproc.run_inprocess(s)
        full.append(x_real(s, time.perf_counter() - t0))
        t0 = time.perf_counter()
        inproc.run_inprocess(s, record=False)
        norec.append(x_real(s, time.perf_counter() - t0))
        bare.append(x_real(s, bare_run(s, f)))
    shares = profile(s, f)
    med = statistics.median
    out = {
        "case": name, "uavs": f.n, "sim_s": s.duration_s,
        "ticks": int(round(s.duration_s / s.dt_s)), "reps": reps,
        "engine_x": full, "engine_norecord_x": norec, "bare_x": bare,
        "engine_x_median": med(full), "engine_norecord_x_median": med(norec),
        "bare_x_median": med(bare), "shares": {k: round(v, 4) for k, v in shares.items()},
    }
    print(f"  {name}: engine {med(full):.1f}x, recording off {med(norec):.1f}x, "
          f"bare {med(bare):.1f}x", file=sys.stderr, flush=True)
    return out


def limits(shares: dict[str, float]) -> str:
    top = sorted(((v, k) for k, v in shares.items() if k in PARTS or k.startswith("engine")),
                 reverse=True)
    text = ", ".join(f"{k} {100 * v:.0f}%" for v, k in top if v >= 0.005)
    sub = shares.get("agent: obstacle geometry", 0.0)
    return text + (f" (obstacle geometry {100 * sub:.0f}% of the run)" if sub >= 0.005 else "")


def spread(xs: list[float]) -> str:
    """Median with the range over the repetitions: ``59.6x (57.1-61.0)``."""
    return f"{statistics.median(xs):.1f}x ({min(xs):.1f}-{max(xs):.1f})" if len(xs) > 1 else f"{xs[0]:.1f}x"


def table(results: list[dict[str, Any]]) -> str:
    rows = ["| case | UAVs | simulated | engine, all on | recording off | bare PI + integrate "
            "| engine / bare | where the time goes |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in results:
        rows.append(
            f"| {r['case']} | {r['uavs']} | {r['sim_s']:g} s | {spread(r['engine_x'])} "
            f"| {spread(r['engine_norecord_x'])} | {spread(r['bare_x'])} "
            f"| {r['engine_x_median'] / r['bare_x_median']:.2f} | {limits(r['shares'])} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs, one repetition (smoke test)")
    ap.add_argument("--reps", type=int, default=None,
                    help="repetitions per case (default 5, quick 1)")
    ap.add_argument("--out", type=Path, default=None,
                    help=f"JSON results file (default {RESULTS.relative_to(ROOT)}, "
                         f"with --quick {RESULTS_QUICK.relative_to(ROOT)})")
    a = ap.parse_args(argv)
    reps = a.reps if a.reps is not None else (1 if a.quick else 5)
    out = a.out if a.out is not None else (RESULTS_QUICK if a.quick else RESULTS)
    load0 = os.getloadavg()
    print(f"engine benchmark, {reps} repetition(s){' (quick)' if a.quick else ''}; "
          f"load average {load0[0]:.2f}", file=sys.stderr, flush=True)
    results = [run_case(name, s, f, reps) for name, s, f in cases(a.quick)]
    print(table(results))
    doc = {
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "numpy": np.__version__, "machine": platform.machine(),
                 "load_avg_start": list(load0), "load_avg_end": list(os.getloadavg())},
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "quick": a.quick,
        "unit": "simulated seconds per wall second (x real time), median over repetitions",
        "cases": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
