"""The fault layer end to end: rates and delays over many messages, partitions,
determinism per link, corruption, duplication, reordering, noise, the delay
queue and process events. Bounds are Z sigma of the estimator, from the numbers."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from faults.layer import COUNTERS, DelayQueue, Delivery, FaultLayer
from faults.models import HOL_MAX_BACKOFFS, geometric, gilbert_elliott_probs, hol_stall_ms
from swarm.core.errors import ConfigError
from swarm.core.faults_config import parse_faults
from swarm.core.messages import PoseMsg, StateMsg

Z = 5.0
N = 20_000
DT = 0.02  # s between two messages of a link
IDS = [1, 2, 3, 4, 5]  # the V: 1 leads 2, 3; 2 leads 4; 3 leads 5
LAYERS = [0, 1, 1, 2, 2]
PHI = NormalDist()


def layer(table: dict, seed: int = 7) -> FaultLayer:
    return FaultLayer(parse_faults(table, "s.toml"), IDS, LAYERS, seed)


def state(uav: int = 1, k: int = 0) -> StateMsg:
    return StateMsg(uav=uav, seq=k, t_s=k * DT, x_m=10.0, y_m=-5.0, psi_rad=0.25, a_m=0.0,
                    mode=0)


def send(fl: FaultLayer, s: int, r: int, n: int, t0: float = 0.0,
         payload: bytes | None = None) -> list[list[Delivery]]:
    return [fl.transmit(s, r, state(s, k), now=t0 + k * DT, payload=payload) for k in range(n)]


def within(value: float, expected: float, stderr: float) -> bool:
    return abs(value - expected) <= Z * stderr


def delays_ms(out: list[list[Delivery]], t0: float = 0.0) -> np.ndarray:
    return np.array([(d.deliver_at - (t0 + k * DT)) * 1e3
                     for k, ds in enumerate(out) for d in ds])


def lost_mask(out: list[list[Delivery]]) -> np.ndarray:
    return np.array([not ds for ds in out])


# ------------------------------------------------------------------ no fault
def test_no_fault_is_a_wire() -> None:
    fl = layer({})
    assert not fl.config.enabled
    m = state()
    (d,) = fl.transmit(1, 2, m, now=3.5, payload=b"xyz")
    assert d == Delivery(3.5, m, b"xyz", False, 1, 2)
    assert d.msg is m
    assert fl.link_counters(1, 2) == {"sent": 1, "lost": 0, "partitioned": 0, "duplicated": 0,
                                      "corrupted": 0, "delivered": 1, "stalled": 0}


def test_unknown_endpoint() -> None:
    with pytest.raises(ValueError):
        layer({}).transmit(1, 9, state(), now=0.0)


def test_config_ids_checked_against_the_formation() -> None:
    with pytest.raises(ConfigError) as e:
        layer({"partition": [{"t0_s": 0.0, "t1_s": 1.0, "from": [6]}]})
    assert e.value.key == "faults.partition[0].from"


# ------------------------------------------------------------------ loss
def test_bernoulli_loss_rate() -> None:
    p = 0.1
    fl = layer({"loss": p})
    lost = lost_mask(send(fl, 1, 2, N))
    assert within(lost.mean(), p, math.sqrt(p * (1 - p) / N))
    c = fl.link_counters(1, 2)
    assert c["lost"] == lost.sum() and c["sent"] == N and c["delivered"] == N - lost.sum()


def run_lengths(lost: np.ndarray) -> np.ndarray:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    starts, ends = edges[0::2], edges[1::2]
    keep = (starts > 0) & (ends < lost.size)  # drop runs cut by either end
    return (ends - starts)[keep]


def test_gilbert_elliott_loss_rate_and_mean_burst() -> None:
    p, burst, n = 0.1, 4.0, 40_000
    fl = layer({"loss": p, "loss_model": "gilbert-elliott", "mean_burst": burst})
    lost = lost_mask(send(fl, 3, 5, n))
    p_gb, p_bg = gilbert_elliott_probs(p, burst)
    r = 1.0 - p_gb - p_bg  # second eigenvalue of the chain: inflates the variance of the mean
    assert within(lost.mean(), p, math.sqrt(p * (1 - p) * (1 + r) / ((1 - r) * n)))
    b = run_lengths(lost)
    assert b.size > 300
    assert within(b.mean(), burst, math.sqrt(burst * (burst - 1.0) / b.size))


# ------------------------------------------------------------------ delay
D_MS, J_MS = 100.0, 20.0


@pytest.mark.parametrize("kind", ["uniform", "normal", "pareto"])
def test_delay_mean_and_spread(kind: str) -> None:
    fl = layer({"delay_ms": D_MS, "jitter_ms": J_MS, "jitter": kind})
    d = delays_ms(send(fl, 1, 2, N))
    assert d.size == N and d.min() >= 0.0
    if kind == "pareto":  # shape 3: mean D + J, std sqrt(3) J; spread by its quantiles
        assert d.min() >= D_MS
        assert within(d.mean(), D_MS + J_MS, math.sqrt(3.0) * J_MS / math.sqrt(N))
        scale = 2.0 * J_MS
        cdf = lambda v: 1.0 - (1.0 + (v - D_MS) / scale) ** -3.0  # noqa: E731
        points = [D_MS + 5.0, D_MS + 20.0, D_MS + 80.0]
    else:
        assert within(d.mean(), D_MS, J_MS / math.sqrt(N))
        mu4 = 1.8 if kind == "uniform" else 3.0  # fourth moment / sigma^4
        assert within(d.var(ddof=1), J_MS**2, J_MS**2 * math.sqrt((mu4 - 1.0) / N))
        if kind == "uniform":
            h = math.sqrt(3.0) * J_MS
            assert d.min() >= D_MS - h and d.max() <= D_MS + h
            cdf = lambda v: (v - (D_MS - h)) / (2 * h)  # noqa: E731
        else:
            cdf = lambda v: PHI.cdf((v - D_MS) / J_MS)  # noqa: E731
        points = [80.0, 100.0, 115.0]
    for x in points:
        f = cdf(x)
        assert within(float(np.mean(d <= x)), f, math.sqrt(f * (1 - f) / N)), x


def test_link_override_delay() -> None:
    fl = layer({"delay_ms": 10.0, "link": [{"from": [3], "to": [5], "delay_ms": 300.0},
                                           {"to_layers": [1], "delay_ms": 1.0}]})
    assert fl.transmit(3, 5, state(3), now=1.0)[0].deliver_at == pytest.approx(1.3)
    assert fl.transmit(2, 4, state(2), now=1.0)[0].deliver_at == pytest.approx(1.01)
    assert fl.transmit(1, 3, state(1), now=1.0)[0].deliver_at == pytest.approx(1.001)
    assert fl.params(3, 5).delay_ms == 300.0


# ------------------------------------------------------------------ partitions
@pytest.mark.parametrize("table", [{}, {"delay_ms": 5.0, "jitter_ms": 1.0}])
def test_partition_drops_exactly_its_links_in_its_window(table: dict) -> None:
    fl = layer({**table, "partition": [{"t0_s": 10.0, "t1_s": 12.0, "from": [1], "to": [2, 3]}]})
    cut = {(1, 2), (1, 3)}
    times = [9.98, 10.0, 10.02, 11.0, 11.98, 12.0, 12.02, 0.0, 20.0]
    for s in IDS:
        for r in IDS:
            if s == r:
                continue
            for t in times:
                out = fl.transmit(s, r, state(s), now=t)
                assert (out == []) == ((s, r) in cut and 10.0 <= t < 12.0), (s, r, t)
    for s, r in cut:
        c = fl.link_counters(s, r)
        assert c["partitioned"] == 4 and c["delivered"] == len(times) - 4
    assert fl.totals()["partitioned"] == 8


def test_partition_leaves_other_messages_alone() -> None:
    """Same seed, with and without a partition: every message outside the window has
    the same fate and delay (a fixed block of draws per message)."""
    base = {"loss": 0.2, "delay_ms": 50.0, "jitter_ms": 10.0, "loss_model": "gilbert-elliott"}
    a = send(layer(base), 1, 2, 1000)
    b = send(layer({**base, "partition": [{"t0_s": 5.0, "t1_s": 8.0}]}), 1, 2, 1000)
    for k, (da, db) in enumerate(zip(a, b, strict=True)):
        if 5.0 <= k * DT < 8.0:
            assert db == []
        else:
            assert da == db


# ------------------------------------------------------------------ determinism
NOISY = {"loss": 0.2, "delay_ms": 30.0, "jitter_ms": 10.0, "jitter": "pareto", "duplicate": 0.2,
         "reorder": 0.2, "corrupt": 0.2, "noise_pos_m": 0.5, "noise_psi_rad": 0.05}
LINKS = [(1, 2), (1, 3), (2, 4), (3, 5), (2, 1)]
M = 25


def per_link(order: list[int], seed: int = 7) -> dict[tuple[int, int], list[list[Delivery]]]:
    """Send M messages on every link, the link of each next message given by ``order``."""
    fl = layer(NOISY, seed)
    count = dict.fromkeys(LINKS, 0)
    out: dict[tuple[int, int], list[list[Delivery]]] = {lk: [] for lk in LINKS}
    for i in order:
        s, r = LINKS[i]
        k = count[(s, r)]
        count[(s, r)] += 1
        out[(s, r)].append(fl.transmit(s, r, state(s, k), now=k * DT, payload=bytes(range(40))))
    return out


def test_same_seed_same_outcomes() -> None:
    order = [i for _ in range(M) for i in range(len(LINKS))]
    assert per_link(order) == per_link(order)
    assert per_link(order, seed=8) != per_link(order)


@settings(max_examples=25, deadline=None)
@given(st.permutations([i for i in range(len(LINKS)) for _ in range(M)]))
def test_links_do_not_depend_on_interleaving(order: list[int]) -> None:
    reference = per_link(sorted(order))  # link by link
    assert per_link(order) == reference


# ------------------------------------------------------------------ duplicate, reorder, corrupt
def test_duplication_rate_and_counters() -> None:
    p = 0.3
    fl = layer({"duplicate": p, "delay_ms": 10.0, "jitter_ms": 2.0, "loss": 0.1})
    out = send(fl, 1, 2, N)
    dup = np.array([len(ds) == 2 for ds in out if ds])
    assert all(len(ds) <= 2 for ds in out)
    assert within(dup.mean(), p, math.sqrt(p * (1 - p) / dup.size))
    c = fl.link_counters(1, 2)
    assert c["duplicated"] == dup.sum()
    assert c["delivered"] == c["sent"] - c["lost"] - c["partitioned"] + c["duplicated"]
    assert c["delivered"] == sum(len(ds) for ds in out)
    two = next(ds for ds in out if len(ds) == 2)
    assert two[0].msg is two[1].msg  # one message, two copies


def test_reorder_adds_its_delay_and_reorders() -> None:
    p = 0.25
    fl = layer({"delay_ms": 10.0, "reorder": p, "reorder_ms": 50.0})
    d = delays_ms(send(fl, 1, 2, N))
    late = np.isclose(d, 60.0)
    assert np.all(late | np.isclose(d, 10.0))
    assert within(late.mean(), p, math.sqrt(p * (1 - p) / N))
    # the queue hands them out of send order
    q = DelayQueue()
    for k in range(200):
        q.extend(fl.transmit(1, 3, state(1, k), now=k * DT))
    seqs = [x.msg.seq for x in q.pop_due(1e9)]
    assert sorted(seqs) == list(range(200)) and seqs != sorted(seqs)


# ------------------------------------------------------------------ head-of-line stalls
def test_geometric_and_the_stall_lengths_by_hand() -> None:
    assert geometric(0.0, 0.5) == 0 and geometric(0.49, 0.5) == 0 and geometric(0.5, 0.5) == 1
    assert geometric(0.75, 0.5) == 2 and geometric(0.3, 1.0) == 0
    kw = {"fast_ms": 20.0, "fast_mean": 2.0, "rto": 0.1, "rto_ms": 200.0, "backoff": 0.5}
    assert hol_stall_ms(0.5, 0.2, **kw) == 20.0  # fast: k = 1 + geometric(0.2, 1/2) = 1
    assert hol_stall_ms(0.5, 0.8, **kw) == 60.0  # k = 1 + 2
    assert hol_stall_ms(0.05, 0.2, **kw) == 200.0  # a timeout, not doubled (P = 1 - backoff)
    assert hol_stall_ms(0.05, 0.6, **kw) == 400.0  # doubled once
    assert hol_stall_ms(0.05, 1.0 - 1e-12, **kw) == 200.0 * 2 ** HOL_MAX_BACKOFFS == 800.0  # capped


def test_head_of_line_stalls_rate_length_and_order() -> None:
    """An in-order link: the share of messages that start a stall is ``hol``; the extra
    delay of a stall's first message has the model's mean; every copy is due no earlier
    than the one before it (TCP delivers in order); nothing is lost."""
    q, fast, mean, rto, rto_ms, b = 0.05, 20.0, 1.6, 0.1, 200.0, 0.25
    fl = layer({"delay_ms": 0.5, "hol": q, "hol_fast_ms": fast, "hol_fast_mean": mean, "hol_rto": rto,
                "hol_rto_ms": rto_ms, "hol_backoff": b})
    out = send(fl, 1, 2, N)
    at = [d.deliver_at for ds in out for d in ds]
    assert len(at) == N and all(a <= b_ for a, b_ in zip(at, at[1:], strict=False))  # in order, all there
    c = fl.link_counters(1, 2)
    assert within(c["stalled"] / N, q, math.sqrt(q * (1 - q) / N))
    # a stall's first message: own delay 0.5 ms plus the stall, unless the previous stall
    # still holds it; the ones that start a stall after a clear gap show the model's mean
    d = delays_ms(out)
    starts = [k for k in range(1, N) if d[k] > 0.5 + 1e-6 and d[k] - d[k - 1] > DT * 1e3 - 1e-6]
    mean_j = sum(2.0 ** min(j, HOL_MAX_BACKOFFS) * b ** j * (1 - b) for j in range(60))
    expected = (1 - rto) * fast * mean + rto * rto_ms * mean_j
    lengths = np.array([d[k] - 0.5 for k in starts])
    assert lengths.size > 0.8 * c["stalled"]
    assert within(lengths.mean(), expected, lengths.std() / math.sqrt(lengths.size))


def test_head_of_line_stalls_leave_every_other_draw_alone() -> None:
    """hol draws from its own stream: the same messages are lost with it on and off, and
    a message that no stall touches has the same delay."""
    base = {"delay_ms": 5.0, "jitter_ms": 2.0, "loss": 0.1}
    off = send(layer(base), 1, 2, 2000)
    on = send(layer({**base, "hol": 0.02}), 1, 2, 2000)
    assert (lost_mask(off) == lost_mask(on)).all()
    same = [a[0].deliver_at == b_[0].deliver_at for a, b_ in zip(off, on, strict=True) if a]
    assert sum(same) > 0.5 * len(same) and not all(same)


def test_corruption_changes_the_payload() -> None:
    payload = bytes(range(64))
    fl = layer({"corrupt": 1.0})
    for ds in send(fl, 1, 2, 100, payload=payload):
        (d,) = ds
        assert d.corrupted and d.payload != payload and len(d.payload or b"") == 64
    (d,) = fl.transmit(1, 2, state(), now=0.0)  # no payload: only flagged
    assert d.corrupted and d.payload is None
    assert fl.link_counters(1, 2)["corrupted"] == 101


def test_corruption_rate() -> None:
    p = 0.05
    fl = layer({"corrupt": p})
    payload = b"\x00" * 16
    out = [d for ds in send(fl, 1, 2, N, payload=payload) for d in ds]
    bad = np.array([d.corrupted for d in out])
    assert all((d.payload != payload) == d.corrupted for d in out)
    assert within(bad.mean(), p, math.sqrt(p * (1 - p) / N))


# ------------------------------------------------------------------ measurement noise
def test_measurement_noise_and_bias() -> None:
    sd, bias, sd_psi = 0.2, (0.5, -0.25), 0.01
    fl = layer({"noise_pos_m": sd, "bias_pos_m": list(bias), "noise_psi_rad": sd_psi})
    got = np.array([[d.msg.x_m, d.msg.y_m, d.msg.psi_rad] for ds in send(fl, 1, 2, N)
                    for d in ds])
    err = got - np.array([10.0 + bias[0], -5.0 + bias[1], 0.25])
    for j, s in enumerate((sd, sd, sd_psi)):
        assert within(err[:, j].mean(), 0.0, s / math.sqrt(N))
        assert within(err[:, j].var(ddof=1), s**2, s**2 * math.sqrt(2.0 / N))
    # other fields pass unchanged, and a non-state message is not perturbed
    d = fl.transmit(1, 2, state(1, 3), now=0.0)[0].msg
    assert (d.uav, d.seq, d.t_s, d.a_m, d.mode) == (1, 3, 3 * DT, 0.0, 0)
    pose = PoseMsg(uav=2, seq=0, t_s=0.0, x_m=1.0, y_m=2.0, psi_rad=0.0)
    assert fl.transmit(1, 2, pose, now=0.0)[0].msg is pose


def test_noise_is_independent_per_receiver() -> None:
    fl = layer({"noise_pos_m": 0.2})
    a = fl.transmit(1, 2, state(), now=0.0)[0].msg
    b = fl.transmit(1, 3, state(), now=0.0)[0].msg
    assert a.x_m != b.x_m


# ------------------------------------------------------------------ delay queue
def test_delay_queue_orders_by_time_then_push_order() -> None:
    q = DelayQueue()
    assert q.next_due() is None and q.pop_due(1e9) == []
    ds = [Delivery(t, i, None, False) for i, t in enumerate([0.3, 0.1, 0.2, 0.1, 0.3])]
    q.extend(ds)
    assert len(q) == 5 and q.next_due() == 0.1
    assert [d.msg for d in q.pop_due(0.09)] == []
    assert [d.msg for d in q.pop_due(0.1)] == [1, 3]  # due exactly at now: out
    assert [d.msg for d in q.pop_due(0.3)] == [2, 0, 4]
    assert len(q) == 0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.02, 0.04, 0.05, 0.1]), max_size=40),
       st.lists(st.floats(0.0, 0.12), max_size=5))
def test_delay_queue_is_a_stable_sort(times: list[float], cuts: list[float]) -> None:
    q = DelayQueue()
    q.extend(Delivery(t, i, None, False) for i, t in enumerate(times))
    got = []
    for now in sorted(cuts) + [1.0]:
        popped = q.pop_due(now)
        assert all(d.deliver_at <= now for d in popped)
        assert q.next_due() is None or q.next_due() > now
        got += popped
    assert [d.msg for d in got] == sorted(range(len(times)), key=lambda i: (times[i], i))


# ------------------------------------------------------------------ process faults
def test_process_events_fire_once_in_order() -> None:
    fl = layer({"process": [{"uav": 4, "kill_at_s": 15.0, "restart_at_s": 20.0},
                            {"uav": 2, "kill_at_s": 15.0},
                            {"uav": 5, "kill_at_s": 1.0, "restart_at_s": 30.0}]})
    # at the first tick (dt = 0.5 s) at or after its time, ties in file order, each once
    sched = fl.config.process_schedule(0.5, 200)
    assert sched == {2: [("kill", 5)], 30: [("kill", 4), ("kill", 2)], 40: [("restart", 4)],
                     60: [("restart", 5)]}
    # events after the last tick never fire
    assert fl.config.process_schedule(0.5, 50) == {2: [("kill", 5)], 30: [("kill", 4), ("kill", 2)],
                                                   40: [("restart", 4)]}


def test_counters_are_plain_and_keyed_by_link() -> None:
    fl = layer({"loss": 0.5})
    send(fl, 2, 4, 10)
    send(fl, 1, 2, 10)
    c = fl.counters()
    assert list(c) == ["1->2", "2->4"]
    assert set(c["1->2"]) == set(COUNTERS) and c["1->2"]["sent"] == 10
    assert fl.totals()["sent"] == 20
    c["1->2"]["sent"] = 0  # a copy
    assert fl.link_counters(1, 2)["sent"] == 10
