"""Each ``faults.preset`` against the kernel measurement it was fitted to (issue 13).

The measurements are bench/results/kernel_faults.json (``sudo .venv/bin/python
bench/kernel_faults.py``: nftables loss on the wire between network namespaces, bare
zenoh-python clients, 600 messages at 50 Hz). Each preset is run here through the fault
layer itself (``faults.layer.FaultLayer.transmit``, 50,000 messages at 50 Hz, one
link), and its message ages (p50, p99), delivered share and age of information at the
receiver (p99, mean: what a follower flying by its leader's newest state sees) are
printed beside the measured ones, with the deviation of the AoI p99 and mean. Needs no
root: one command reproduces the README's table.

    .venv/bin/python bench/preset_check.py [--messages 50000]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from kernel_faults import aoi  # noqa: E402

from faults.layer import FaultLayer  # noqa: E402
from swarm.core.faults_config import PRESETS, parse_faults  # noqa: E402
from swarm.core.messages import StateMsg  # noqa: E402

MEASURED = ROOT / "bench" / "results" / "kernel_faults.json"
RESULTS = ROOT / "bench" / "results" / "preset_check.json"
RATE_HZ = 50.0
# preset -> the measurement (bench/results/kernel_faults.json "presets") it reproduces
ROWS = {"tcp-loss-1": "tcp-1", "tcp-loss-5": "tcp-5", "tcp-loss-20": "tcp-20",
        "tcp-loss-5-2links": "tcp-5-both-links", "tcp-loss-20-2links": "tcp-20-both-links",
        "udp-loss-1": "udp-1", "udp-loss-5": "udp-5", "udp-loss-20": "udp-20",
        "udp-loss-5-2links": "udp-5-both-links", "udp-loss-20-2links": "udp-20-both-links"}


def through_layer(preset: str, n: int, seed: int = 13) -> tuple[np.ndarray, np.ndarray]:
    """(send times s, first-copy receive times s, NaN if lost) of ``n`` messages at 50 Hz
    over one link with ``faults.preset = preset``."""
    fl = FaultLayer(parse_faults({"preset": preset}, "preset_check"), [1, 2], [0, 1], seed)
    sends = np.arange(n) / RATE_HZ
    recv = np.full(n, np.nan)
    for k in range(n):
        ds = fl.transmit(1, 2, StateMsg(1, k, float(sends[k]), 0.0, 0.0, 0.0, 0.0, 0), now=float(sends[k]))
        if ds:
            recv[k] = min(d.deliver_at for d in ds)
    return sends, recv


def row(preset: str, measured: dict[str, Any], n: int) -> dict[str, Any]:
    s, r = through_layer(preset, n)
    ok = np.isfinite(r)
    ages = (r[ok] - s[ok]) * 1e3
    a = aoi(s, r)
    m = measured["check"]["measured"]
    model = {"p50": round(float(np.percentile(ages, 50)), 2), "p99": round(float(np.percentile(ages, 99)), 2),
             "delivered": round(float(ok.mean()), 4), "aoi_p99": a["p99"], "aoi_mean": a["mean"]}
    meas = {"p50": m["p50"], "p99": m["p99"], "delivered": round(1.0 - m["loss_frac"], 4),
            "aoi_p99": m["aoi_ms"]["p99"], "aoi_mean": m["aoi_ms"]["mean"]}
    dev = {k: round(100.0 * (model[k] - meas[k]) / meas[k], 1) for k in ("aoi_p99", "aoi_mean") if meas[k]}
    return {"preset": preset, "measurement": ROWS[preset], "model": model, "measured": meas, "deviation_pct": dev}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=50_000)
    a = ap.parse_args(argv)
    unchecked = sorted(set(PRESETS) - set(ROWS))
    if unchecked:
        print(f"presets with no measurement to check against: {', '.join(unchecked)}", file=sys.stderr)
    presets = json.loads(MEASURED.read_text())["presets"]
    rows = [row(p, presets[m], a.messages) for p, m in ROWS.items() if m in presets]
    RESULTS.write_text(json.dumps(rows, indent=1) + "\n")
    print("| preset (measured: kernel loss) | delivered, model / measured | age p50 / p99, ms, model | measured "
          "| AoI p99 / mean, ms, model | measured | AoI deviation p99 / mean |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for x in rows:
        mo, me, d = x["model"], x["measured"], x["deviation_pct"]
        print(f"| `{x['preset']}` ({x['measurement']}) | {mo['delivered']:.3f} / {me['delivered']:.3f} | "
              f"{mo['p50']:.1f} / {mo['p99']:.0f} | {me['p50']:.1f} / {me['p99']:.0f} | "
              f"{mo['aoi_p99']:.0f} / {mo['aoi_mean']:.1f} | {me['aoi_p99']:.0f} / {me['aoi_mean']:.1f} | "
              f"{d.get('aoi_p99', 0):+.0f} % / {d.get('aoi_mean', 0):+.0f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
