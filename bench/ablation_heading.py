"""Heading during avoidance, ablation (issue 11, section 5): the paper holds a UAV's
heading while it avoids (``w = 0``, ``avoidance.heading_in_avoidance = false``, the
default); the alternative keeps the heading law on. The four paper scenarios, seeds
1-3, in-process; median over the seeds of: the followers' peak deviation after
convergence, the peak deviation of the followers that do not avoid during others'
avoidance, the formation-holding peak, the smallest obstacle clearance, the time any
UAV spends closer than ``d_safe_m``, and the convergence time.

    PYTHONPATH=. python bench/ablation_heading.py

Prints a markdown table (off / on in each cell). Not a speed benchmark: a measurement
of the control law, kept here with the other measurements.
"""

from __future__ import annotations

import statistics
import sys
from collections.abc import Callable
from typing import Any

from swarm.core.config import load_scenario
from swarm.engines.inproc import run_inprocess

SCENARIOS = ("v-straight", "v-circle", "hex-straight", "hex-circle")
SEEDS = (1, 2, 3)


def metrics(scenario: str, on: bool, seed: int) -> dict[str, Any]:
    flag = "true" if on else "false"
    return run_inprocess(load_scenario(scenario, [f"avoidance.heading_in_avoidance={flag}", f"seed={seed}"])).metrics


def nonavoider_peak(m: dict[str, Any]) -> float:
    return max((u["peak_deviation_in_avoidance_m"] or 0.0) for k, u in m["uav"].items()
               if int(k) not in m["avoiders"] and u["layer"] > 0)


COLUMNS: tuple[tuple[str, str, Callable[[dict[str, Any]], float]], ...] = (
    ("peak follower deviation m", ".2f", lambda m: m["max_deviation_m"]),
    ("non-avoiders' peak in others' avoidance m", ".2f", nonavoider_peak),
    ("formation-holding peak m", ".3f", lambda m: m["max_deviation_clear_m"] or 0.0),
    ("min obstacle clearance m", ".2f",
     lambda m: min(u["min_clearance_m"] for u in m["uav"].values() if u["min_clearance_m"] is not None)),
    ("time below d_safe s (all UAVs)", ".2f", lambda m: sum(u["below_d_safe_s"] for u in m["uav"].values())),
    ("convergence s", ".2f", lambda m: m["convergence_time_s"]),
)


def main() -> int:
    print("| scenario | " + " | ".join(name for name, _, _ in COLUMNS) + " |")
    print("| --- |" + " --- |" * len(COLUMNS))
    for sc in SCENARIOS:
        runs = {on: [metrics(sc, on, s) for s in SEEDS] for on in (False, True)}
        cells = []
        for _, fmt, f in COLUMNS:
            off, on = (statistics.median(f(m) for m in runs[k]) for k in (False, True))
            cells.append(f"{off:{fmt}} / {on:{fmt}}")
        print(f"| {sc} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
