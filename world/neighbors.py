"""What each UAV senses of the other UAVs (docs/PROTOCOL.md, "neighbors"): every UAV whose
centre lies within ``safety.sensor_range_m``, with its position and velocity, as the world
knows them at a tick. The in-process engine hands the result to the batch, the world
node sends each UAV its own part; both come from :meth:`NeighborSensor.sense`, so every
engine senses the same neighbours.

Pairs are found with a Verlet list: candidate pairs within ``range + skin`` from a k-d
tree (scipy's ``cKDTree``), rebuilt only once some UAV has moved more than half the skin
since the last build; each tick then tests the candidates' exact distance. The set sensed
is the same whatever the rebuild times (the candidates always hold every pair in range).
"""

from __future__ import annotations

import numpy as np

from swarm.core.geometry import Array

SMALL_N = 48  # below this many UAVs, every pair is tested each tick (no tree)


class NeighborSensor:
    """Neighbour sensing of N UAVs within ``range_m``; ``skin_m``: the Verlet list's margin."""

    def __init__(self, n: int, range_m: float, skin_m: float | None = None, *,
                 group_size: int | None = None) -> None:
        """``group_size``: the UAVs are consecutive groups of this many that never sense
        each other (a batch of runs, :mod:`swarm.engines.multirun`); default one group."""
        self.n = n
        self.group_size = group_size if group_size is not None else max(1, n)
        g = self.group_size
        self.range_m = float(range_m)
        self.skin_m = float(skin_m) if skin_m is not None else max(2.0, 0.5 * self.range_m)
        self._r2 = self.range_m * self.range_m
        self._built_at: Array | None = None
        self._cand = np.zeros((0, 2), dtype=np.int64)
        self.rebuilds = 0
        # the last tick's candidates, which of them were within range (bytes) and the pairs
        self._last: tuple[np.ndarray, bytes, np.ndarray, np.ndarray] | None = None
        if g < SMALL_N:  # every pair of each group
            iu = np.stack(np.triu_indices(g, 1), -1).astype(np.int64)
            self._cand = np.concatenate([iu + r * g for r in range(max(1, n // g))]) if n else iu[:0]
        self._set_columns()

    def _set_columns(self) -> None:
        """The candidates' two columns, contiguous: ``take`` with them costs a third of
        indexing with a column of ``_cand`` (at 7 UAVs, 21 pairs)."""
        self._c0, self._c1 = self._cand[:, 0].copy(), self._cand[:, 1].copy()

    def _candidates(self, p: Array) -> np.ndarray:
        if self.group_size < SMALL_N:
            return self._cand
        b = self._built_at
        if b is not None:
            d = p - b
            moved2 = float((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).max()) if self.n else 0.0
            if moved2 * 4.0 <= self.skin_m * self.skin_m:
                return self._cand
        from scipy.spatial import cKDTree  # imported here: only with the filter on, above SMALL_N

        cand = cKDTree(p).query_pairs(self.range_m + self.skin_m, output_type="ndarray")
        if self.group_size < self.n:  # pairs within a group only
            cand = cand[cand[:, 0] // self.group_size == cand[:, 1] // self.group_size]
        self._cand = cand
        self._set_columns()
        self._built_at = p.copy()
        self.rebuilds += 1
        return self._cand

    def sense(self, p: Array) -> tuple[np.ndarray, np.ndarray]:
        """(i, j): every ordered pair of UAVs (formation indices) within range of each
        other at positions ``p`` (N, 2), sorted by i then j."""
        c = self._candidates(p)
        if c.shape[0] == 0:
            e = np.zeros(0, dtype=np.int64)
            return e, e
        d = p.take(self._c0, 0) - p.take(self._c1, 0)
        dd = d * d
        within = dd[:, 0] + dd[:, 1] <= self._r2
        key = within.tobytes()
        last = self._last
        if last is not None and last[0] is c and last[1] == key:
            return last[2], last[3]  # the same pairs as last tick (a formation in flight)
        near = c[within]
        i = np.concatenate([near[:, 0], near[:, 1]])
        j = np.concatenate([near[:, 1], near[:, 0]])
        order = np.lexsort((j, i))
        i, j = i[order], j[order]
        self._last = (c, key, i, j)
        return i, j
