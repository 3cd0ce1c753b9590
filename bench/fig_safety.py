"""docs/img/safety_min_distance.png: the closest two UAVs over time, with and without the
safety filter, from a take-off cluster (hex-straight, init.spread_m = 15, seed 21: three
contacts without the filter), and the closest obstacle clearance in v-straight (seed 1,
the paper's start: UAV 5 passes at 1.72 m without the filter).

    .venv/bin/python bench/fig_safety.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarm.core.config import load_scenario  # noqa: E402
from swarm.engines.inproc import run_inprocess  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "img" / "safety_min_distance.png"


def closest_pair(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    d = np.hypot(x[:, :, None] - x[:, None, :], y[:, :, None] - y[:, None, :])
    n = x.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return d.min(axis=(1, 2))


def main() -> int:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.2), dpi=120, layout="constrained")
    for on, style in ((False, dict(color="#7f7f7f", lw=1.2, label="filter off (the paper)")),
                      (True, dict(color="#1f77b4", lw=1.6, label="filter on"))):
        s = load_scenario("hex-straight", ["init.spread_m=15", "duration_s=6",
                                           f"safety.enabled={str(on).lower()}"], seed=21)
        r = run_inprocess(s)
        a1.plot(r.recorder.t, closest_pair(r.recorder.x, r.recorder.y), **style)
        s = load_scenario("v-straight", [f"safety.enabled={str(on).lower()}"], seed=1)
        r = run_inprocess(s)
        a2.plot(r.recorder.t, r.recorder.clearance.min(axis=1), **style)
    a1.axhline(1.0, color="#d62728", ls="--", lw=0.9, label="d_min = twice the body radius (1 m)")
    a1.set(xlabel="time [s]", ylabel="closest two UAVs [m]", ylim=(0, 11), xlim=(0, 5),
           title="hex-straight, take-off cluster (spread 15 m, seed 21)")
    a2.axhline(3.0, color="#d62728", ls="--", lw=0.9, label="d_safe (3 m)")
    a2.set(xlabel="time [s]", ylabel="closest obstacle clearance [m]", ylim=(0, 12), xlim=(10, 45),
           title="v-straight, the paper's start (seed 1)")
    for a in (a1, a2):
        a.grid(True, lw=0.3)
        a.legend(fontsize=8, loc="upper right")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT)
    print(OUT)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
