"""timeseries.csv's numbers: the column formatter (float_texts) writes exactly the text of
rounding each value to 12 decimals and taking its shortest repr (_fmt), on every kind of
float, at the edges of the range it formats in C, and on random magnitudes."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.output.rundir import _fmt, float_texts


def _same(vals: list[float]) -> None:
    got = float_texts(np.array(vals, dtype=float))
    want = [_fmt(v) for v in vals]
    bad = [(v, g, w) for v, g, w in zip(vals, got, want, strict=True) if g != w]
    assert not bad, bad[:5]


def test_edges_specials_and_ties() -> None:
    edges = []
    for e in (1e-4, 8192.0, 1.0, 1e3, 4096.0, 5e-13, 1e-12):
        for x in (e, -e):
            edges += [x, math.nextafter(x, 0.0), math.nextafter(x, math.inf), math.nextafter(x, -math.inf)]
    ties = [k + 0.5e-12 for k in (0.0, 1.0, 2.5, 123.0, 1000.0, 8191.0)] + [k * 1e-12 + 5e-13 for k in range(50)]
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e-300, -1e300, 5e-324, 1e16, 123456789.123456789]
    _same(edges + ties + specials + [x * 0.1 for x in range(-1000, 1000)])


def test_random_magnitudes_in_one_column() -> None:
    rng = np.random.default_rng(7)
    v = rng.choice([-1.0, 1.0], 200_000) * 10.0 ** rng.uniform(-15.0, 6.0, 200_000)
    v[::97] = np.round(v[::97], 3)  # short decimals, whose trailing zeros go
    _same(v.tolist())


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=40))
def test_any_floats(vals: list[float]) -> None:
    _same(vals)


def test_an_empty_column() -> None:
    assert float_texts(np.array([], dtype=float)) == []
