"""Wall time of a built-in experiment sweep with the in-process engine, batched against one
run at a time in the same session (issues 4 and 14).

    PYTHONPATH=. python bench/bench_experiment.py [--experiment delay-loss] [--jobs 2]
        [--batches 48,1]

Runs the whole grid from scratch into a temporary directory once per ``--batches`` value
(``--batch R`` of ``swarm experiment``; 1 is the one-run-at-a-time pool), checks that
every ``results.csv`` is byte for byte the first one, prints a markdown table and writes
bench/results/experiment.json. Goal (issue 14): ``delay-loss`` (640 runs) in under a
minute on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from swarm.experiment import load_experiment, run_experiment


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--experiment", default="delay-loss")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--batches", default="48,1", help="comma-separated --batch values, in order")
    ap.add_argument("--keep", type=Path, default=None, help="keep the outputs under this directory")
    args = ap.parse_args()
    exp = load_experiment(args.experiment)
    n = len(exp.runs())
    rows = []
    first: bytes | None = None
    with tempfile.TemporaryDirectory() as td:
        base = args.keep or Path(td)
        for b in (int(x) for x in args.batches.split(",")):
            out = base / f"batch-{b}"
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            csv_path = run_experiment(exp, out, jobs=args.jobs, progress=True, figures=True, batch=b)
            wall = time.perf_counter() - t0
            data = csv_path.read_bytes()
            same = first is None or data == first
            first = first if first is not None else data
            rows.append({"batch": b, "wall_s": round(wall, 1), "s_per_run": round(wall / n, 4),
                         "runs_per_s": round(n / wall, 2), "same_results_csv": same,
                         "load_at_start": round(load0, 2)})
    res = {"experiment": exp.name, "runs": n, "jobs": args.jobs, "rows": rows, "cpus": os.cpu_count(),
           "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}
    print(f"| {exp.name}, {n} runs, --jobs {args.jobs} | wall time | per run | runs/s | results.csv |")
    print("| --- | ---: | ---: | ---: | --- |")
    for r in rows:
        what = "one run at a time (`--batch 1`)" if r["batch"] == 1 else f"batched (`--batch {r['batch']}`)"
        print(f"| {what} | {r['wall_s'] / 60:.2f} min | {r['s_per_run']:.3f} s | {r['runs_per_s']:.1f} | "
              f"{'identical' if r['same_results_csv'] else 'DIFFERENT'} |")
    dest = Path(__file__).parent / "results" / "experiment.json"
    dest.parent.mkdir(exist_ok=True)
    dest.write_text(json.dumps(res, indent=2) + "\n")
    if not all(r["same_results_csv"] for r in rows):
        raise SystemExit("bench_experiment: the results.csv differ between batch sizes")


if __name__ == "__main__":
    main()
