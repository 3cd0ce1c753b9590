"""Reading and comparing run directories' timeseries.csv (shared by the runtime tests)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from swarm.output.rundir import TIMESERIES_COLUMNS


def read_timeseries(path: Path) -> np.ndarray:
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == TIMESERIES_COLUMNS
    return np.array([[float(v) for v in r] for r in rows[1:]])


def assert_same_timeseries(a: Path, b: Path, tol_m: float = 1e-9) -> None:
    """Equal to ``tol_m`` in every column (infinities of one sign are equal)."""
    x, y = read_timeseries(a), read_timeseries(b)
    assert x.shape == y.shape and x.shape[0] > 0
    both_inf = np.isinf(x) & np.isinf(y) & (np.sign(x) == np.sign(y))
    d = np.where(both_inf, 0.0, np.abs(x - y))
    worst = np.unravel_index(np.argmax(d), d.shape)
    assert d.max() <= tol_m, (f"max |diff| {d.max()} in column {TIMESERIES_COLUMNS[worst[1]]} "
                              f"row {worst[0]}")
