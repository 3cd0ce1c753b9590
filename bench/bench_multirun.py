"""Runs per second of the in-process engine, one run at a time against batches of runs
(swarm.engines.multirun), on one core, in the same session (issue 14).

    PYTHONPATH=. python bench/bench_multirun.py [--reps 3] [--runs 48]

Cases: ``hex-straight`` (7 UAVs, 40 s) and ``v-straight`` flying a deep V ``v:50``
(101 UAVs, 50 s), both with a fault layer (100 ms delay, 10 % Gilbert-Elliott loss) and
one seed per run. For each batch size the same ``--runs`` runs are flown (``run_inprocess``
each for batch 1, ``run_batch`` over chunks otherwise); the median of ``--reps`` is
reported, with the speed-up over batch 1 of the same repetition. Every batched run's
metrics are checked against the run alone (the first repetition). Writes
bench/results/multirun.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

from swarm.engines.inproc import run_inprocess
from swarm.engines.multirun import run_batch
from swarm.experiment import scenario_for
from swarm.output.rundir import metrics_document

FAULTS = {"faults.delay_ms": 100.0, "faults.loss": 0.1, "faults.loss_model": "gilbert-elliott"}
CASES = {
    "hex-straight": ("hex-straight", {}, (1, 8, 24, 48)),
    "v:50 (101 UAVs)": ("v-straight", {"formation": "v:50"}, (1, 4, 8, 16)),
}


def fly(scenarios: list, batch: int) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    if batch == 1:
        res = [run_inprocess(s) for s in scenarios]
    else:
        res = []
        for i in range(0, len(scenarios), batch):
            res.extend(run_batch(scenarios[i:i + batch]))
    wall = time.perf_counter() - t0
    return wall, [metrics_document(r) for r in res]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--runs", type=int, default=48, help="runs per case at 7 UAVs (a quarter at 101)")
    ap.add_argument("--cases", default=",".join(CASES))
    args = ap.parse_args()
    out = []
    for case in args.cases.split(","):
        scen, fixed, sizes = CASES[case]
        n_runs = args.runs if "101" not in case else max(4, args.runs // 4)
        scenarios = [scenario_for({"scenario": scen, "params": FAULTS, "seed": seed, "fixed": fixed})
                     for seed in range(1, n_runs + 1)]
        n_uav = scenarios[0].flight_formation.n
        sim_s = scenarios[0].duration_s
        walls: dict[int, list[float]] = {b: [] for b in sizes}
        ref = None
        for rep in range(args.reps):
            for b in sizes:
                wall, docs = fly(scenarios, b)
                walls[b].append(wall)
                docs_s = [json.dumps(d, sort_keys=True) for d in docs]
                if ref is None:
                    ref = docs_s
                elif rep == 0 and docs_s != ref:
                    raise SystemExit(f"bench_multirun: {case} batch {b}: a run differs from the run alone")
        base = statistics.median(walls[1])
        for b in sizes:
            w = statistics.median(walls[b])
            ups = [walls[1][i] / walls[b][i] for i in range(args.reps)]
            out.append({"case": case, "uavs": n_uav, "simulated_s": sim_s, "runs": n_runs, "batch": b,
                        "wall_s_median": round(w, 3), "runs_per_s": round(n_runs / w, 2),
                        "rtf_per_run": round(sim_s * n_runs / w, 1),
                        "speedup_vs_1": round(statistics.median(ups), 2), "base_wall_s": round(base, 3)})
            print(f"{case}: batch {b}: {n_runs / w:.2f} runs/s ({statistics.median(ups):.2f}x batch 1)", flush=True)
    print()
    print("| case | UAVs | batch | runs/s (one core) | simulated s per wall s | vs one run at a time |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in out:
        print(f"| {r['case']} | {r['uavs']} | {r['batch']} | {r['runs_per_s']:.2f} | {r['rtf_per_run']:.0f} | "
              f"{r['speedup_vs_1']:.2f}x |")
    dest = Path(__file__).parent / "results" / "multirun.json"
    dest.write_text(json.dumps({"rows": out, "reps": args.reps, "cpus": os.cpu_count(),
                                "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")},
                               indent=2) + "\n")


if __name__ == "__main__":
    main()
