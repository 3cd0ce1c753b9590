"""What the safety filter (issue 11, part 2) costs the in-process engine.

Cases, each run with the filter off and on in the same session, alternating, and the
bare PI + integrate step of bench_engine.py as the floor:

- hex-straight (7 UAVs, 40 s, the paper's start): the filter acts near the obstacles;
- v:500 deep V (1001 UAVs, 10 s) in formation-holding flight (spread 0): the filter
  senses every neighbour within 10 m each tick but never needs to solve;
- a dense take-off cluster: hex-straight and v:500 with ``init.spread_m = 15``, where many
  UAVs are constrained at once (QPs solved per tick reported).

Also the solver time per QP (members x ticks that were solved): wall time of the
filter's solves over their count, from one profiled run.

One short filtered run comes first, untimed: the first filter of a process imports Clarabel
and scipy.sparse (about 80 ms), which made the first timed run of hex-straight (0.3 s) a
quarter slower and decided the median of three.

    .venv/bin/python bench/bench_safety.py [--reps 3] [--quick] [--cases hex-straight]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_engine import bare_run, deep_v  # noqa: E402

from swarm.core.agent import safety as safety_mod  # noqa: E402
from swarm.core.config import Scenario, load_scenario  # noqa: E402
from swarm.core.formation import Formation  # noqa: E402
from swarm.engines.inproc import run_inprocess  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "safety.json"


def with_safety(s: Scenario, on: bool, spread: float | None = None) -> Scenario:
    s2 = dataclasses.replace(s, safety=dataclasses.replace(s.safety, enabled=on))
    if spread == 0.0:  # in formation from the start: slots and the leader's heading
        s2 = dataclasses.replace(s2, init=dataclasses.replace(s.init, spread_m=0.0, heading_spread_rad=0.0))
    elif spread is not None:
        s2 = dataclasses.replace(s2, init=dataclasses.replace(s.init, spread_m=spread))
    s2.use_formation(s.flight_formation)
    return s2


def cases(quick: bool) -> list[tuple[str, Scenario, float | None]]:
    hx = load_scenario("hex-straight", ["duration_s=10"] if quick else [])
    dv, _ = deep_v(500, 2.0 if quick else 10.0)
    return [("hex-straight", hx, None), ("v:500, holding", dv, 0.0),
            ("hex-straight, spread 15 m", hx, 15.0), ("v:500, spread 15 m", dv, 15.0)]


def x_real(s: Scenario, wall: float) -> float:
    return s.duration_s / wall


class SolveTimer:
    """Wall time and count of SafetyFilter._solve calls."""

    def __init__(self) -> None:
        self.n, self.s = 0, 0.0
        self._orig = safety_mod.SafetyFilter._solve

    def __enter__(self) -> SolveTimer:
        orig, me = self._orig, self

        def timed(self_: Any, *a: Any, **kw: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return orig(self_, *a, **kw)
            finally:
                me.s += time.perf_counter() - t0
                me.n += 1

        safety_mod.SafetyFilter._solve = timed  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: Any) -> None:
        safety_mod.SafetyFilter._solve = self._orig  # type: ignore[method-assign]


def run_case(name: str, base: Scenario, spread: float | None, reps: int) -> dict[str, Any]:
    off, on = with_safety(base, False, spread), with_safety(base, True, spread)
    f: Formation = base.flight_formation
    xs: dict[str, list[float]] = {"off": [], "on": [], "bare": []}
    for _ in range(reps):  # alternating, so that the VM's drift hits both alike
        for key, s in (("off", off), ("on", on)):
            t0 = time.perf_counter()
            run_inprocess(s)
            xs[key].append(x_real(s, time.perf_counter() - t0))
        xs["bare"].append(x_real(off, bare_run(off, f)))
    with SolveTimer() as st:
        r = run_inprocess(on)
    ticks = r.recorder.n_ticks
    return {"case": name, "uavs": f.n, "simulated_s": base.duration_s, **{k: v for k, v in xs.items()},
            "solves": st.n, "solves_per_tick": st.n / ticks, "solve_us": 1e6 * st.s / st.n if st.n else None,
            "min_pair_m": r.metrics["min_interagent_distance_m"]}


def med(xs: list[float]) -> str:
    return f"{statistics.median(xs):.1f}x ({min(xs):.1f}-{max(xs):.1f})"


def table(rows: list[dict[str, Any]]) -> str:
    out = ["| case | UAVs | filter off | filter on | on / off | bare step | QPs per tick | per QP |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        ratio = [a / b for a, b in zip(r["on"], r["off"], strict=True)]
        solve = f"{r['solve_us']:.0f} us" if r["solve_us"] is not None else "-"
        out.append(f"| {r['case']} | {r['uavs']} | {med(r['off'])} | {med(r['on'])} | "
                   f"{statistics.median(ratio):.2f} | {med(r['bare'])} | {r['solves_per_tick']:.2f} | {solve} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all); "
                    "results are then not written")
    a = ap.parse_args(argv)
    run_inprocess(with_safety(load_scenario("hex-straight", ["duration_s=1"]), True))  # the imports, untimed
    rows = []
    only = set(a.cases.split(",")) if a.cases else None
    for name, s, spread in cases(a.quick):
        if only is not None and name not in only:
            continue
        rows.append(run_case(name, s, spread, a.reps))
        print(f"  {name}: done", file=sys.stderr)
    if only is None:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
