"""Fault models against hand-computed values and, over many draws, their distributions.

Statistical checks use Z-sigma bounds computed from the configured numbers
(the estimator's standard error), never hand-tuned tolerances; every sample is
seeded, so a pass is reproducible.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from faults.models import (
    SQRT3,
    GilbertElliott,
    bernoulli_lost,
    corrupt_payload,
    delay_ms,
    gilbert_elliott_probs,
    in_window,
    normal_jitter_ms,
    pareto_jitter_ms,
    perturb_state,
    uniform_jitter_ms,
)
from swarm.core.messages import StateMsg

Z = 5.0  # sigma of every statistical bound
N = 20_000
PHI = NormalDist()


def uniforms(seed: int, n: int = N) -> np.ndarray:
    return np.random.default_rng(seed).random(n)


def within(value: float, expected: float, stderr: float) -> bool:
    return abs(value - expected) <= Z * stderr


def check_cdf(samples: np.ndarray, cdf, points) -> None:  # type: ignore[no-untyped-def]
    """The fraction of samples <= x matches cdf(x) within Z binomial standard errors."""
    n = samples.size
    for x in points:
        f = cdf(x)
        got = float(np.mean(samples <= x))
        assert within(got, f, math.sqrt(f * (1 - f) / n)), (x, got, f)


# ------------------------------------------------------------------ hand-computed
def test_uniform_jitter_values() -> None:
    assert uniform_jitter_ms(0.0, 20.0) == pytest.approx(-SQRT3 * 20.0)
    assert uniform_jitter_ms(0.5, 20.0) == 0.0
    assert uniform_jitter_ms(0.75, 2.0) == pytest.approx(SQRT3)


def test_normal_jitter_values() -> None:
    # far from the truncation it is the plain inverse CDF
    assert normal_jitter_ms(0.5, 20.0, 1e6) == pytest.approx(0.0, abs=1e-9)
    assert normal_jitter_ms(PHI.cdf(1.0), 20.0, 1e6) == pytest.approx(20.0)
    # delay 0: a half-normal; u = 0 sits on the truncation point
    assert normal_jitter_ms(0.0, 20.0, 0.0) == pytest.approx(0.0, abs=1e-9)
    assert normal_jitter_ms(0.5, 20.0, 0.0) == pytest.approx(20.0 * PHI.inv_cdf(0.75))
    assert normal_jitter_ms(0.3, 0.0, 5.0) == 0.0


def test_pareto_jitter_values() -> None:
    # shape 3, J = 1: scale 2, x = 2 ((1 - u)^(-1/3) - 1); u = 7/8 gives 2 (2 - 1) = 2
    assert pareto_jitter_ms(7 / 8, 1.0, 3.0) == pytest.approx(2.0)
    assert pareto_jitter_ms(0.0, 5.0, 3.0) == 0.0
    # shape 2, J = 3: scale 3, u = 3/4 gives 3 (2 - 1) = 3
    assert pareto_jitter_ms(0.75, 3.0, 2.0) == pytest.approx(3.0)


def test_delay_is_constant_without_jitter() -> None:
    for kind in ("uniform", "normal", "pareto"):
        assert delay_ms(0.123, delay_ms=100.0, jitter_ms=0.0, jitter=kind) == 100.0


def test_uniform_delay_is_clipped_at_zero() -> None:
    assert delay_ms(0.0, delay_ms=1.0, jitter_ms=10.0, jitter="uniform") == 0.0


def test_unknown_jitter_kind() -> None:
    with pytest.raises(ValueError):
        delay_ms(0.5, delay_ms=1.0, jitter_ms=1.0, jitter="cauchy")


@settings(max_examples=200, deadline=None)
@given(u=st.floats(0.0, 1.0, exclude_max=True), d=st.floats(0.0, 1e3),
       j=st.floats(0.0, 1e3), kind=st.sampled_from(["uniform", "normal", "pareto"]))
def test_delay_is_never_negative(u: float, d: float, j: float, kind: str) -> None:
    v = delay_ms(u, delay_ms=d, jitter_ms=j, jitter=kind)
    assert math.isfinite(v) and v >= 0.0
    if kind == "pareto":
        assert v >= d


def test_gilbert_elliott_probabilities() -> None:
    p_gb, p_bg = gilbert_elliott_probs(0.1, 4.0)
    assert p_bg == 0.25
    assert p_gb == pytest.approx(0.1 / (4.0 * 0.9))
    assert p_gb / (p_gb + p_bg) == pytest.approx(0.1)  # stationary P(bad) is the loss rate
    with pytest.raises(ValueError):
        gilbert_elliott_probs(0.9, 4.0)
    with pytest.raises(ValueError):
        gilbert_elliott_probs(1.0, 4.0)


def test_gilbert_elliott_steps() -> None:
    ge = GilbertElliott(0.1, 4.0, u0=0.05)  # starts bad
    assert ge.bad
    assert ge.lost(0.9)  # bad, stays bad (0.9 >= 1/4)
    assert ge.lost(0.1)  # bad, leaves (0.1 < 1/4)
    assert not ge.lost(0.5)  # good, stays
    assert not ge.lost(0.01)  # good, goes bad (0.01 < 0.0278)
    assert ge.lost(0.5)


def test_bernoulli_edges() -> None:
    assert not bernoulli_lost(0.0, 0.0)
    assert bernoulli_lost(0.999999, 1.0)


def test_in_window_is_half_open() -> None:
    assert in_window(10.0, 10.0, 12.0)
    assert not in_window(12.0, 10.0, 12.0)
    assert not in_window(9.999, 10.0, 12.0)


def test_perturb_state_by_hand() -> None:
    m = StateMsg(uav=2, seq=7, t_s=0.14, x_m=1.0, y_m=-2.0, psi_rad=0.5, a_m=0.3, mode=1,
                 stale=(1,), wall_ns=9)
    out = perturb_state(m, (1.0, -2.0, 0.5), noise_pos_m=0.2, bias_pos_m=(0.1, -0.3),
                        noise_psi_rad=0.01)
    assert out.x_m == pytest.approx(1.0 + 0.1 + 0.2)
    assert out.y_m == pytest.approx(-2.0 - 0.3 - 0.4)
    assert out.psi_rad == pytest.approx(0.5 + 0.005)
    assert (out.uav, out.seq, out.t_s, out.a_m, out.mode, out.stale, out.wall_ns) == \
        (2, 7, 0.14, 0.3, 1, (1,), 9)
    assert m.x_m == 1.0  # the original is untouched
    assert perturb_state(m, (1.0, 1.0, 1.0), noise_pos_m=0.0, bias_pos_m=(0.0, 0.0),
                         noise_psi_rad=0.0) is m


@settings(max_examples=100, deadline=None)
@given(payload=st.binary(min_size=1, max_size=200), seed=st.integers(0, 2**32))
def test_corruption_flips_one_to_three_bytes(payload: bytes, seed: int) -> None:
    out = corrupt_payload(payload, np.random.default_rng(seed))
    assert len(out) == len(payload)
    changed = sum(a != b for a, b in zip(out, payload, strict=True))
    assert 1 <= changed <= min(3, len(payload))
    assert out == corrupt_payload(payload, np.random.default_rng(seed))


def test_corruption_of_empty_payload() -> None:
    assert corrupt_payload(b"", np.random.default_rng(0)) == b""


# ------------------------------------------------------------------ distributions
D_MS, J_MS = 100.0, 20.0


def test_uniform_delay_distribution() -> None:
    x = np.array([delay_ms(u, delay_ms=D_MS, jitter_ms=J_MS, jitter="uniform")
                  for u in uniforms(1)])
    h = SQRT3 * J_MS
    assert x.min() >= D_MS - h and x.max() <= D_MS + h
    assert within(x.mean(), D_MS, J_MS / math.sqrt(N))
    # Var(s^2) = (mu4 - sigma^4) / n, mu4 = 9/5 sigma^4 for a uniform
    assert within(x.var(ddof=1), J_MS**2, J_MS**2 * math.sqrt(0.8 / N))
    check_cdf(x, lambda v: (v - (D_MS - h)) / (2 * h), [85.0, 100.0, 120.0])


def test_normal_delay_distribution() -> None:
    x = np.array([delay_ms(u, delay_ms=D_MS, jitter_ms=J_MS, jitter="normal")
                  for u in uniforms(2)])
    assert x.min() >= 0.0
    assert within(x.mean(), D_MS, J_MS / math.sqrt(N))
    # mu4 = 3 sigma^4 for a normal (the truncation at -5 sigma is far below the bound)
    assert within(x.var(ddof=1), J_MS**2, J_MS**2 * math.sqrt(2.0 / N))
    check_cdf(x, lambda v: PHI.cdf((v - D_MS) / J_MS), [70.0, 90.0, 100.0, 125.0])


def test_truncated_normal_delay_distribution() -> None:
    """Delay 10 ms, jitter 20 ms: half a sigma from 0, the truncation shows."""
    d, j = 10.0, 20.0
    x = np.array([delay_ms(u, delay_ms=d, jitter_ms=j, jitter="normal") for u in uniforms(3)])
    assert x.min() >= 0.0
    a = -d / j
    tail = 1.0 - PHI.cdf(a)
    lam = PHI.pdf(a) / tail
    mean = d + j * lam  # mean of a normal truncated below at 0
    var = j**2 * (1.0 + a * lam - lam**2)
    assert within(x.mean(), mean, math.sqrt(var / N))
    check_cdf(x, lambda v: (PHI.cdf((v - d) / j) - PHI.cdf(a)) / tail, [2.0, 10.0, 30.0])


@pytest.mark.parametrize("shape", [3.0, 2.5])
def test_pareto_delay_distribution(shape: float) -> None:
    x = np.array([delay_ms(u, delay_ms=D_MS, jitter_ms=J_MS, jitter="pareto",
                           pareto_shape=shape) for u in uniforms(4)])
    assert x.min() >= D_MS
    std = J_MS * math.sqrt(shape / (shape - 2.0))  # Lomax std, finite for shape > 2
    assert within(x.mean(), D_MS + J_MS, std / math.sqrt(N))
    scale = J_MS * (shape - 1.0)
    cdf = lambda v: 1.0 - (1.0 + (v - D_MS) / scale) ** -shape  # noqa: E731
    check_cdf(x, cdf, [D_MS + 5.0, D_MS + 20.0, D_MS + 60.0, D_MS + 150.0])


def test_bernoulli_loss_rate() -> None:
    p = 0.1
    lost = np.array([bernoulli_lost(u, p) for u in uniforms(5)])
    assert within(lost.mean(), p, math.sqrt(p * (1 - p) / N))


def bursts(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of losses, without a run cut by either end of the sample."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    starts, ends = edges[0::2], edges[1::2]
    keep = (starts > 0) & (ends < lost.size)
    return (ends - starts)[keep]


@pytest.mark.parametrize(("p", "burst"), [(0.1, 4.0), (0.3, 2.0), (0.05, 10.0)])
def test_gilbert_elliott_rate_and_burst(p: float, burst: float) -> None:
    n = 50_000
    u = uniforms(6, n + 1)
    ge = GilbertElliott(p, burst, u0=float(u[0]))
    lost = np.array([ge.lost(float(v)) for v in u[1:]])
    # the chain's mean has variance p (1 - p) (1 + r) / ((1 - r) n), r = 1 - p_gb - p_bg
    p_gb, p_bg = gilbert_elliott_probs(p, burst)
    r = 1.0 - p_gb - p_bg
    assert within(lost.mean(), p, math.sqrt(p * (1 - p) * (1 + r) / ((1 - r) * n)))
    # bursts are geometric: mean L, variance L (L - 1)
    b = bursts(lost)
    assert b.size > 200
    assert within(b.mean(), burst, math.sqrt(burst * (burst - 1.0) / b.size))


def test_bernoulli_bursts_are_short() -> None:
    """Bernoulli runs of losses are geometric with mean 1 / (1 - p): the contrast
    with Gilbert-Elliott at the same rate."""
    p = 0.1
    b = bursts(np.array([bernoulli_lost(u, p) for u in uniforms(7, 50_000)]))
    mean = 1.0 / (1.0 - p)
    assert within(b.mean(), mean, math.sqrt(p / (1.0 - p) ** 2 / b.size))
