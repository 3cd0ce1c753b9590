"""Holonomic UAV model (Eq 11) with input saturation (Eq 12), integrated exactly.

``p_dot = R(psi) [vx, vy]``, ``psi_dot = w``. Body inputs are held constant
over a step (zero-order hold) and the step is integrated in closed form, so
a constant-speed circle stays on its circle whatever ``dt``.

Small arrays cost numpy call overhead, not arithmetic: constants are 0-d arrays
(numpy mixes those with arrays faster than Python floats) and the two cosines
and sines of a step share one call.
"""

from __future__ import annotations

import numpy as np

from swarm.core.geometry import Array

_SMALL_TH = np.array(1e-9)
_ONE = np.array(1.0)
_HALF = np.array(0.5)


def saturate(u: Array, vx_min: float, vx_max: float, vy_max: float, w_max: float,
             bounds: tuple[Array, Array] | None = None) -> Array:
    """Clip body inputs (N, 3) = (vx, vy, w) to the limits of Eq 12 (returns a new array).

    ``bounds``: these limits as :func:`saturation_bounds` of u's shape (faster)."""
    lo, hi = bounds if bounds is not None else saturation_bounds(u.shape[0], vx_min, vx_max,
                                                                 vy_max, w_max)
    return np.minimum(np.maximum(u, lo), hi)


def saturation_bounds(n: int, vx_min: float, vx_max: float, vy_max: float,
                      w_max: float) -> tuple[Array, Array]:
    """Lower and upper limits (n, 3) of Eq 12 (whole arrays: numpy broadcasts a (3,)
    row over (n, 3) several times slower)."""
    return (np.tile([vx_min, -vy_max, -w_max], (n, 1)), np.tile([vx_max, vy_max, w_max], (n, 1)))


def integrate(p: Array, psi: Array, u: Array, dt: float,
              heading_trig: Array | None = None) -> tuple[Array, Array]:
    """One exact ZOH step of Eq 11 for N UAVs: returns new (p (N, 2), psi (N,)).

    With ``th = w dt``: ``dp = R(psi) [[S, -C], [C, S]] [vx, vy] dt`` where
    ``S = sin(th)/th`` and ``C = (1 - cos th)/th`` (S = 1, C = th/2 for |th| < 1e-9,
    where 1 - th^2/6 rounds to 1). ``heading_trig`` (N, 2): cos and sin of ``psi``
    if the caller has them (see :func:`heading_trig`).
    """
    dt = np.array(dt)
    n = psi.shape[0]
    vx, vy = u[:, 0], u[:, 1]
    th = u[:, 2] * dt
    ang = np.empty((2, n))  # psi and th (1 where th is small)
    ang[0] = psi
    ang[1] = th
    small = np.abs(th) < _SMALL_TH
    any_small = np.count_nonzero(small)
    if any_small:
        np.copyto(ang[1], _ONE, where=small)
    if heading_trig is None:
        cos, sin = np.cos(ang), np.sin(ang)
        c, s = cos[0], sin[0]
        cos_th, sin_th = cos[1], sin[1]
    else:
        c, s = heading_trig[:, 0], heading_trig[:, 1]
        cos_th, sin_th = np.cos(ang[1]), np.sin(ang[1])
    ths = ang[1]
    S = sin_th / ths
    C = (_ONE - cos_th) / ths
    if any_small:
        np.copyto(S, _ONE, where=small)
        np.copyto(C, th * _HALF, where=small)
    bx = (S * vx - C * vy) * dt
    by = (C * vx + S * vy) * dt
    p_new = np.empty_like(p)
    np.subtract(p[:, 0] + c * bx, s * by, out=p_new[:, 0])
    np.add(p[:, 1] + s * bx, c * by, out=p_new[:, 1])
    return p_new, psi + th


def heading_trig(psi: Array) -> Array:
    """(N, 2) cos and sin of the headings ``psi`` (N,), as :func:`integrate` takes them."""
    h = np.empty((psi.shape[0], 2))
    np.cos(psi, out=h[:, 0])
    np.sin(psi, out=h[:, 1])
    return h
