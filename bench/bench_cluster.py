"""A sweep on the local pool beside the same sweep on a Dask LocalCluster (issue 14,
part 1): wall time and runs per second of ``swarm experiment``, both with two workers,
alternating in one session, median (min-max) of the repetitions. The two tables must be
the same (checked here too).

    .venv/bin/python bench/bench_cluster.py [--reps 3] [--runs 48]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "cluster.json"


def sweep_file(d: Path, runs: int) -> Path:
    seeds = list(range(1, max(1, runs // 8) + 1))
    p = d / "sweep.toml"
    p.write_text(f"""name = "bench-cluster"
scenarios = ["v-straight"]
seeds = {seeds}
[grid]
"faults.delay_ms" = [0, 100, 200, 300]
"faults.loss" = [0.0, 0.2]
""")
    return p


def timed(exp: Path, out: Path, *opts: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "swarm", "experiment", str(exp), "--out", str(out),
                    "--no-figures", "--no-progress", *opts], check=True, capture_output=True, cwd=ROOT)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--runs", type=int, default=48)
    a = ap.parse_args()
    walls: dict[str, list[float]] = {"pool": [], "cluster": []}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        exp = sweep_file(d, a.runs)
        n = 8 * max(1, a.runs // 8)
        for r in range(a.reps):
            walls["pool"].append(timed(exp, d / f"pool{r}", "--jobs", "2"))
            walls["cluster"].append(timed(exp, d / f"cluster{r}", "--cluster", "local:2"))
            same = (d / f"pool{r}" / "results.csv").read_bytes() == (d / f"cluster{r}" / "results.csv").read_bytes()
            assert same, "the cluster's results.csv differs from the pool's"
    rows = []
    print("| where | runs | wall | runs / s |\n| --- | ---: | ---: | ---: |")
    for k, label in (("pool", "local pool, --jobs 2"), ("cluster", "Dask LocalCluster, local:2")):
        med = statistics.median(walls[k])
        rows.append({"where": k, "runs": n, "wall_s": walls[k]})
        print(f"| {label} | {n} | {med:.1f} s ({min(walls[k]):.1f}-{max(walls[k]):.1f}) | {n / med:.1f} |")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
