"""Planar geometry and the bearing Laplacian (paper Section 2, Eq 1-9).

Pure numpy; every function takes arrays and returns arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def rot(psi: ArrayLike) -> Array:
    """Rotation matrices R(psi), shape (..., 2, 2); R = [[cos, -sin], [sin, cos]]."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def wrap(angle: ArrayLike) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def circular_mean(a: ArrayLike, b: ArrayLike, w: ArrayLike = 0.5) -> Array:
    """Weighted circular mean of two headings: ``a + w * wrap(b - a)``.

    For w = 0.5 this is the mean heading of Section 4 (psi_bar); it equals
    atan2 of the mean unit vectors for equal weights and is exact at w = 0.
    """
    a = np.asarray(a, dtype=float)
    return a + np.asarray(w, dtype=float) * wrap(np.asarray(b, dtype=float) - a)


def projection(g: ArrayLike) -> Array:
    """Orthogonal projection ``P_g = I - g g^T`` onto the complement of unit vector g (Eq 2)."""
    g = np.asarray(g, dtype=float)
    return np.eye(g.shape[-1]) - g[..., :, None] * g[..., None, :]


def bearing(p_i: ArrayLike, p_j: ArrayLike) -> Array:
    """Unit bearing ``g_ij = (p_j - p_i) / |p_j - p_i|`` (Eq 1)."""
    d = np.asarray(p_j, dtype=float) - np.asarray(p_i, dtype=float)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("bearing between coincident points is undefined")
    return d / n


def bearing_laplacian(
    n: int, edges: list[tuple[int, int]], bearings: ArrayLike, dim: int = 2
) -> Array:
    """Bearing Laplacian (Eq 5-6) of an undirected graph with the given edge bearings.

    ``bearings[e]`` is the unit bearing of edge e = (i, j) (from i to j); block (i, j)
    is ``-P_g`` and block (i, i) sums ``P_g`` over i's edges.
    """
    g = np.asarray(bearings, dtype=float).reshape(len(edges), dim)
    L = np.zeros((dim * n, dim * n))
    for (i, j), ge in zip(edges, g, strict=True):
        P = projection(ge)
        si, sj = slice(dim * i, dim * i + dim), slice(dim * j, dim * j + dim)
        L[si, si] += P
        L[sj, sj] += P
        L[si, sj] -= P
        L[sj, si] -= P
    return L


@dataclass(frozen=True)
class BearingCheck:
    """Result of :func:`check_bearing_graph`."""

    n: int
    rank: int
    ibr_rank: int
    ibr: bool
    localizable: bool
    lff_min_singular: float


def check_bearing_graph(
    positions: ArrayLike,
    edges: list[tuple[int, int]],
    leaders: ArrayLike,
    bearings: ArrayLike | None = None,
    tol: float = 1e-9,
) -> BearingCheck:
    """Infinitesimal bearing rigidity (Eq 9) and bearing-localizability (Lemma 1).

    IBR: ``rank(L) = d n - d - 1``. Localizable: ``L_ff`` (follower rows and
    columns) invertible, so ``p_f* = -L_ff^-1 L_fl p_l`` (Eq 7-8). ``bearings``
    defaults to the bearings of ``positions``; pass them explicitly for
    axis-defined constraints (virtual leaders) that stay defined at zero offset.
    """
    p = np.asarray(positions, dtype=float)
    n, dim = p.shape
    if bearings is None:
        bearings = np.array([bearing(p[i], p[j]) for i, j in edges]).reshape(len(edges), dim)
    L = bearing_laplacian(n, edges, bearings, dim)
    s = np.linalg.svd(L, compute_uv=False)
    scale = max(1.0, float(s[0]) if s.size else 1.0)
    rank = int(np.sum(s > tol * scale))
    lead = np.zeros(n, dtype=bool)
    lead[np.asarray(leaders, dtype=int)] = True
    fidx = np.concatenate([[dim * k + c for c in range(dim)] for k in np.flatnonzero(~lead)] or [[]])
    fidx = fidx.astype(int)
    if fidx.size:
        sf = np.linalg.svd(L[np.ix_(fidx, fidx)], compute_uv=False)
        smin = float(sf[-1])
    else:
        smin = float("inf")
    ibr_rank = dim * n - dim - 1
    return BearingCheck(n, rank, ibr_rank, rank == ibr_rank, smin > tol * scale, smin)


def localize(
    positions_leaders: ArrayLike,
    n: int,
    edges: list[tuple[int, int]],
    bearings: ArrayLike,
    leaders: ArrayLike,
) -> Array:
    """Follower positions fixed by the leaders: ``p_f* = -L_ff^-1 L_fl p_l`` (Eq 8)."""
    L = bearing_laplacian(n, edges, bearings)
    lead = np.zeros(n, dtype=bool)
    lead[np.asarray(leaders, dtype=int)] = True
    li = np.concatenate([[2 * k, 2 * k + 1] for k in np.flatnonzero(lead)])
    fi = np.concatenate([[2 * k, 2 * k + 1] for k in np.flatnonzero(~lead)])
    pl = np.asarray(positions_leaders, dtype=float).reshape(-1)
    pf = -np.linalg.solve(L[np.ix_(fi, fi)], L[np.ix_(fi, li)] @ pl)
    return pf.reshape(-1, 2)


def as_selector(idx: np.ndarray, n: int) -> slice | np.ndarray:
    """Sorted indices ``idx`` (into an axis of length ``n``) as a slice when they are one
    contiguous range, so that indexing with them gives views instead of copies."""
    if idx.size == 0:
        return slice(0, 0)
    if idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx
