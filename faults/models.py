"""Fault models as pure functions of their parameters and of random draws.

Nothing here owns a random stream or reads a clock: the delay, loss and
measurement models take uniform draws ``u`` in [0, 1) (or standard normal
draws ``z``) and map them through an inverse CDF, so a model is a plain
function a test can evaluate by hand; only :func:`corrupt_payload`, whose
number of draws varies, takes a ``numpy.random.Generator``. Times are in ms
where the config gives ms (delays), otherwise s.
"""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist
from typing import Any

import numpy as np

from swarm.core.messages import StateMsg

SQRT3 = math.sqrt(3.0)
_N01 = NormalDist()
_P_LO = 1e-300  # inverse CDFs are evaluated on [_P_LO, _P_HI]
_P_HI = 1.0 - 2.0**-53


# ------------------------------------------------------------------ delay
def uniform_jitter_ms(u: float, jitter_ms: float) -> float:
    """Mean-zero uniform jitter of std ``jitter_ms``: on [-sqrt(3) J, +sqrt(3) J), ms."""
    return (2.0 * u - 1.0) * SQRT3 * jitter_ms


def normal_jitter_ms(u: float, jitter_ms: float, delay_ms: float) -> float:
    """Normal jitter of std ``jitter_ms`` truncated to >= -``delay_ms`` (so the total delay
    is >= 0), by inverse CDF of ``u``, ms. The truncation raises the mean by
    J phi(a) / (1 - Phi(a)), a = -delay/J: negligible once delay >= 4 J."""
    if jitter_ms == 0.0:
        return 0.0
    a = _N01.cdf(-delay_ms / jitter_ms)
    p = min(max(a + u * (1.0 - a), _P_LO), _P_HI)
    return max(jitter_ms * _N01.inv_cdf(p), -delay_ms)


def pareto_jitter_ms(u: float, jitter_ms: float, shape: float = 3.0) -> float:
    """Extra delay >= 0 from a Pareto type II (Lomax) of ``shape`` a > 1 and scale
    J (a - 1), so its mean is ``jitter_ms`` J, ms: P(X > x) = (1 + x / (J (a - 1)))^-a.
    Its std is J sqrt(a / (a - 2)) for a > 2 (sqrt(3) J at the default a = 3)."""
    if jitter_ms == 0.0:
        return 0.0
    scale = jitter_ms * (shape - 1.0)
    return scale * ((1.0 - min(u, _P_HI)) ** (-1.0 / shape) - 1.0)


def delay_ms(u: float, *, delay_ms: float, jitter_ms: float, jitter: str,
             pareto_shape: float = 3.0) -> float:
    """Total transport delay (>= 0) of one copy, ms: the constant plus the jitter of kind
    ``jitter`` drawn from ``u``. Uniform jitter wider than the delay is clipped at 0."""
    if jitter_ms == 0.0:
        return delay_ms
    if jitter == "uniform":
        return max(delay_ms + uniform_jitter_ms(u, jitter_ms), 0.0)
    if jitter == "normal":
        return delay_ms + normal_jitter_ms(u, jitter_ms, delay_ms)
    if jitter == "pareto":
        return delay_ms + pareto_jitter_ms(u, jitter_ms, pareto_shape)
    raise ValueError(f"unknown jitter kind {jitter!r}")


# ------------------------------------------------------------------ loss
def bernoulli_lost(u: float, loss: float) -> bool:
    """Independent loss with probability ``loss``."""
    return u < loss


def gilbert_elliott_probs(loss: float, mean_burst: float) -> tuple[float, float]:
    """(P(good -> bad), P(bad -> good)) per message of the two-state Gilbert-Elliott
    channel that loses every message in the bad state and none in the good one, with
    stationary loss rate ``loss`` and mean burst length ``mean_burst`` (messages):
    P(bad -> good) = 1 / L, P(good -> bad) = p / (L (1 - p))."""
    if not 0.0 <= loss < 1.0 or mean_burst < 1.0:
        raise ValueError(f"need 0 <= loss < 1 and mean_burst >= 1, got {loss}, {mean_burst}")
    p_bg = 1.0 / mean_burst
    p_gb = loss / (mean_burst * (1.0 - loss))
    if p_gb > 1.0:
        raise ValueError(f"loss {loss} is unreachable with mean_burst {mean_burst}: "
                         f"needs loss <= {mean_burst / (mean_burst + 1.0)}")
    return p_gb, p_bg


class GilbertElliott:
    """The state of one link's Gilbert-Elliott channel.

    The first state is drawn from the stationary law (bad with probability
    ``loss``) by ``u0``; :meth:`lost` answers for the current message and then
    moves the chain one step with its own draw.
    """

    def __init__(self, loss: float, mean_burst: float, u0: float) -> None:
        self.p_gb, self.p_bg = gilbert_elliott_probs(loss, mean_burst)
        self.bad = u0 < loss

    def lost(self, u: float) -> bool:
        """Whether the current message is lost; ``u`` drives the transition after it."""
        was_bad = self.bad
        self.bad = (u >= self.p_bg) if was_bad else (u < self.p_gb)
        return was_bad


# ------------------------------------------------------------------ head-of-line stalls
HOL_MAX_BACKOFFS = 2  # a timeout doubles at most this many times (4 x: longer, the 1 s lease ends the session)


def geometric(u: float, p: float) -> int:
    """The number of failures before the first success of probability ``p`` (0, 1], from
    one uniform ``u`` in [0, 1): P(k) = (1 - p)^k p (inverse transform)."""
    if p >= 1.0:
        return 0
    return int(math.log1p(-u) / math.log1p(-p))


def hol_stall_ms(u_kind: float, u_len: float, *, fast_ms: float, fast_mean: float, rto: float,
                 rto_ms: float, backoff: float) -> float:
    """How long a message held by a lost segment of an in-order link (TCP) waits, ms.

    With probability ``rto`` the resend waits for a retransmission timeout: ``rto_ms``
    doubled once more with probability ``backoff`` each time (the resend lost again), at
    most :data:`HOL_MAX_BACKOFFS` times. Otherwise the next segment triggers the resend
    (fast retransmit): ``k`` times ``fast_ms`` (a message period on a link that carries
    one flow), ``k >= 1`` geometric with mean ``fast_mean``. ``u_kind`` picks the kind,
    ``u_len`` the length."""
    if u_kind < rto:
        j = geometric(u_len, 1.0 - backoff) if backoff > 0.0 else 0
        return rto_ms * float(2 ** min(j, HOL_MAX_BACKOFFS))
    return fast_ms * (1 + geometric(u_len, 1.0 / fast_mean))


# ------------------------------------------------------------------ windows
def in_window(now: float, t0_s: float, t1_s: float) -> bool:
    """True for ``now`` (s) in the half-open window [t0_s, t1_s)."""
    return t0_s <= now < t1_s


# ------------------------------------------------------------------ corruption
def corrupt_payload(payload: bytes, rng: np.random.Generator) -> bytes:
    """``payload`` with 1 to 3 distinct bytes (fewer if it is shorter) XORed with a
    non-zero value, so every chosen byte differs. An empty payload is returned as is."""
    n = len(payload)
    if n == 0:
        return payload
    k = min(int(rng.integers(1, 4)), n)
    pos = rng.choice(n, size=k, replace=False)
    flip = rng.integers(1, 256, size=k)
    out = bytearray(payload)
    for i, f in zip(pos.tolist(), flip.tolist(), strict=True):
        out[i] ^= f
    return bytes(out)


# ------------------------------------------------------------------ measurement
def perturb_state(msg: StateMsg, z: np.ndarray | tuple[float, float, float], *,
                  noise_pos_m: float, bias_pos_m: tuple[float, float],
                  noise_psi_rad: float) -> StateMsg:
    """A copy of a received leader state with measurement error:
    x += bias_x + noise_pos_m z0, y += bias_y + noise_pos_m z1 (m),
    psi += noise_psi_rad z2 (rad, not wrapped); ``z`` are standard normal draws.
    Applied on every link, a follower steers on its leader's perturbed state, so
    the error compounds with the layer depth."""
    bx, by = bias_pos_m
    if noise_pos_m == 0.0 and noise_psi_rad == 0.0 and bx == 0.0 and by == 0.0:
        return msg
    x, y, psi = perturbed(msg.x_m, msg.y_m, msg.psi_rad, float(z[0]), float(z[1]), float(z[2]),
                          noise_pos_m=noise_pos_m, bias_x_m=bx, bias_y_m=by, noise_psi_rad=noise_psi_rad)
    return dataclasses.replace(msg, x_m=x, y_m=y, psi_rad=psi)


def perturbed(x: Any, y: Any, psi: Any, z0: Any, z1: Any, z2: Any, *, noise_pos_m: Any, bias_x_m: Any,
              bias_y_m: Any, noise_psi_rad: Any) -> tuple[Any, Any, Any]:
    """:func:`perturb_state`'s arithmetic on numbers or, elementwise, on arrays (the same
    operations in the same order: faults.vector applies it to many links at once)."""
    return (x + bias_x_m + noise_pos_m * z0, y + bias_y_m + noise_pos_m * z1, psi + noise_psi_rad * z2)
