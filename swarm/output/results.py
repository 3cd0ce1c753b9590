"""The table of a sweep, ``results.csv``: one row per run, the grid keys, the metrics that
compare runs, and per-layer peaks (docs/ALGORITHM.md §10)."""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

RESULT_METRICS = [
    "max_deviation_m", "mean_deviation_m", "max_deviation_clear_m", "mean_deviation_clear_m",
    "convergence_time_s", "collisions", "inter_uav_collisions", "obstacle_collisions", "min_interagent_distance_m",
    "min_interagent_distance_convergence_m", "final_max_deviation_m", "lost_messages",
    "stale_fraction",
]
# per-UAV metrics whose peak over each layer is a results.csv column (layer_column)
LAYER_METRICS = ("max_deviation_m", "max_deviation_clear_m")


def summarize(spec: dict[str, Any], doc: dict[str, Any]) -> dict[str, Any]:
    """One results.csv row from a run's metrics document."""
    row: dict[str, Any] = {"run_id": spec["run_id"], "scenario": Path(spec["scenario"]).stem
                           if spec["scenario"].endswith(".toml") else spec["scenario"],
                           "seed": spec["seed"], "engine": spec["engine"]}
    v = doc.get("verdict") or {"status": "ok", "reasons": []}
    row["verdict"], row["verdict_reasons"] = v["status"], "; ".join(v["reasons"])
    row.update(spec["params"])
    for k in RESULT_METRICS:
        row[k] = doc.get(k)
    for metric in LAYER_METRICS:  # the peak over each layer's UAVs
        layers: dict[int, list[float]] = {}
        for u in doc["uav"].values():
            if u["layer"] > 0 and u.get(metric) is not None:
                layers.setdefault(u["layer"], []).append(u[metric])
        for layer, vals in sorted(layers.items()):
            row[layer_column(metric, layer)] = max(vals)
    return row


def layer_column(metric: str, layer: int) -> str:
    """The results.csv column of a per-UAV metric's peak over one layer:
    ``max_deviation_m`` -> ``max_deviation_layer3_m``."""
    return f"{metric[:-2]}_layer{layer}_m"


def layer_columns(row: dict[str, Any], metric: str) -> dict[int, str]:
    """Layer -> column of ``metric`` present in a results row."""
    stem = metric[:-2] + "_layer"
    out = {}
    for c in row:
        if c.startswith(stem) and c.endswith("_m") and c[len(stem):-2].isdecimal():
            out[int(c[len(stem):-2])] = c
    return dict(sorted(out.items()))


@contextmanager
def replacing(path: Path, tmp: Path) -> Iterator[Path]:
    """Write ``path`` whole or not at all: the caller writes ``tmp``, which then replaces
    ``path``; if writing raises (a Ctrl-C among others), ``tmp`` is removed, not left
    half-written beside the results."""
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_results(path: Path, rows: list[dict[str, Any]], grid_keys: list[str]) -> Path:
    layer_cols: list[str] = []
    for m in LAYER_METRICS:
        found: dict[int, str] = {}
        for r in rows:
            found.update(layer_columns(r, m))
        layer_cols += [found[L] for L in sorted(found)]
    cols = ["run_id", "scenario", "seed", "engine", "verdict", *grid_keys, *RESULT_METRICS, *layer_cols,
            "verdict_reasons"]
    with replacing(path, path.with_suffix(".csv.tmp")) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    return path
