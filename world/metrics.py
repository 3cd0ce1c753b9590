"""What to measure (docs/ALGORITHM.md §10; paper Figures 13-16), recorded per tick.

- formation deviation ``|p_i - s_i|`` against the nominal slot composed from
  the root leader's true state through the nominal offsets;
- tracking error ``|p_i - p_i*|`` against the target i actually steers to;
- convergence time: first time after which every deviation stays below the
  threshold until the first avoidance event (or the end);
- per UAV: mode intervals, peak deviation during avoidance, min clearance;
- minimum inter-UAV distance (not avoided by the paper's method; reported).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarm.core.config import MetricsConfig
from swarm.core.enums import Mode
from swarm.core.formation import Formation
from swarm.core.geometry import Array
from world.recorder import Recorder


def intervals(mask: np.ndarray, t: Array, dt: float) -> list[list[float]]:
    """Contiguous True runs of a per-tick mask as ``[t0, t1]`` (t1 = end of last tick)."""
    if not mask.any():
        return []
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [[round(float(t[a]), 9), round(float(t[b]) + dt, 9)] for a, b in zip(starts, ends, strict=True)]


def convergence_time(dev: Array, t: Array, mode: np.ndarray,
                     threshold: float = MetricsConfig.converged_m) -> float | None:
    """First time after which every deviation stays below ``threshold`` until the
    first avoidance event (or the end of the run)."""
    avoid_any = (mode == int(Mode.AVOIDANCE)).any(axis=1)
    end = int(np.argmax(avoid_any)) if avoid_any.any() else len(t)
    if end == 0:
        return None
    ok = dev[:end].max(axis=1) < threshold
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    k = 0 if bad.size == 0 else int(bad[-1]) + 1
    return round(float(t[k]), 9)


def min_pair_distance(x: Array, y: Array) -> tuple[float, int]:
    """Exact minimum inter-UAV distance over all ticks (K, N) and the tick where it occurs.

    Sort-and-sweep along x per tick: the j-th neighbour in x order is compared
    until no pair at offset j can be closer than the best found.
    """
    if x.shape[1] < 2:
        return math.inf, 0
    return _sweep(*_sorted_by_x(x, y))


def _sorted_by_x(x: Array, y: Array) -> tuple[Array, Array]:
    xs, ys, _ = _sorted_with_order(x, y)
    return xs, ys


def _sorted_with_order(x: Array, y: Array) -> tuple[Array, Array, np.ndarray]:
    order = np.argsort(x, axis=1)
    return np.take_along_axis(x, order, 1), np.take_along_axis(y, order, 1), order


def contact_episodes(xs: Array, ys: Array, order: np.ndarray, limit: float) -> int:
    """Distinct contact episodes of UAV pairs closer than ``limit`` (an episode: the
    consecutive ticks a pair stays closer), from positions sorted by x per tick
    (``order``: the UAV index of each sorted column). Sort and sweep: pairs at offset j
    in x order are measured only while some tick has an x gap below ``limit``."""
    K, N = xs.shape
    ks, pairs = [], []
    for j in range(1, N):
        dx = xs[:, j:] - xs[:, :-j]
        if not (dx < limit).any():
            break
        kk, cc = np.nonzero(dx < limit)
        d = np.hypot(dx[kk, cc], ys[kk, cc + j] - ys[kk, cc])
        hit = d < limit
        kk, cc = kk[hit], cc[hit]
        a, b = order[kk, cc], order[kk, cc + j]
        ks.append(kk)
        pairs.append(np.minimum(a, b) * N + np.maximum(a, b))
    if not ks:
        return 0
    k, p = np.concatenate(ks), np.concatenate(pairs)
    if k.size == 0:
        return 0
    o = np.lexsort((k, p))
    k, p = k[o], p[o]
    new = np.ones(k.size, dtype=bool)
    new[1:] = (p[1:] != p[:-1]) | (k[1:] != k[:-1] + 1)
    return int(np.count_nonzero(new))


def closest_pair(x: Array, y: Array) -> tuple[int, int]:
    """Indices ``(i, j)``, i < j, of the closest two UAVs at one tick (positions ``x``,
    ``y`` of shape (N,), N >= 2), by sort and sweep."""
    o = np.argsort(x)
    xs, ys = x[o], y[o]
    best, pair = math.inf, (0, 1)
    for j in range(1, len(xs)):
        dx = xs[j:] - xs[:-j]
        if dx.min() >= best:
            break
        d = np.hypot(dx, ys[j:] - ys[:-j])
        c = int(np.argmin(d))
        if d[c] < best:
            best, pair = float(d[c]), (int(o[c]), int(o[c + j]))
    return min(pair), max(pair)


def _sweep(xs: Array, ys: Array) -> tuple[float, int]:
    """:func:`min_pair_distance` on rows already sorted by x. At offset j only the ticks
    whose smallest x gap is below the best so far are measured (the others cannot
    improve it), and np.hypot only on the ticks whose smallest squared distance is
    within 1e-9 of the smallest of all (no other can hold the minimum: squares and
    hypot agree far closer), which gives the same minimum and the same first tick."""
    K, N = xs.shape
    best = math.inf
    best_k = 0
    for j in range(1, N):
        dx = xs[:, j:] - xs[:, :-j]
        gap = dx.min(axis=1)
        rows = np.flatnonzero(gap < best)
        if rows.size == 0:
            break
        dx = dx[rows]
        dy = ys[rows, j:] - ys[rows, :-j]
        d2 = (dx * dx + dy * dy).min(axis=1)
        near = np.flatnonzero(d2 <= d2.min() * (1.0 + 1e-9))
        d = np.hypot(dx[near], dy[near])
        r = int(np.argmin(d.min(axis=1)))
        val = float(d[r].min())
        if val < best:
            best, best_k = val, int(rows[near[r]])
    return best, best_k


def compute_metrics(rec: Recorder, f: Formation, *, d_safe_m: float = math.inf,
                    cfg: MetricsConfig | None = None, radius_m: float = 0.5,
                    safety: bool = False) -> dict[str, Any]:
    """The metrics of ``metrics.json`` (everything but run identity) from a recording of
    formation ``f``; ``d_safe_m`` is the avoidance safety distance (``below_d_safe_s``),
    ``cfg`` the thresholds (the scenario's ``[metrics]``, docs/ALGORITHM.md §10),
    ``radius_m`` the UAVs' body radius (contacts); ``safety``: the safety filter was on
    (what it did: ``safety_*``)."""
    cfg = cfg if cfg is not None else MetricsConfig()
    ids, leaders, layer, root = f.ids, f.leaders, f.layer, f.root
    dev = rec.deviation
    t = rec.t
    conv = convergence_time(dev, t, rec.mode, cfg.converged_m)
    settle = conv if conv is not None else cfg.settle_fallback_s
    after = t >= settle - 1e-9
    avoid = rec.mode == int(Mode.AVOIDANCE)
    maint = rec.mode == int(Mode.MAINTENANCE)
    any_avoid = avoid.any(axis=1)
    clear = rec.clearance.min(axis=0) if rec.n_ticks else np.full(rec.n, np.inf)
    if rec.n >= 2:
        xs, ys, order = _sorted_with_order(rec.x, rec.y)  # sorted once for every sweep
        dmin, kmin = _sweep(xs, ys)
        pmin = closest_pair(rec.x[kmin], rec.y[kmin])
        uav_contacts = contact_episodes(xs, ys, order, 2.0 * radius_m)
    else:
        dmin, kmin, pmin, uav_contacts = math.inf, 0, None, 0
    # obstacle contacts: episodes of a UAV's clearance below its radius
    touch = rec.clearance < radius_m
    obstacle_contacts = int(np.count_nonzero(touch[0])) + int(np.count_nonzero(touch[1:] & ~touch[:-1])) \
        if rec.n_ticks else 0
    conv_end = int(np.argmax(t >= settle - 1e-9)) if after.any() else len(t)
    if rec.n >= 2:
        dmin_conv, _ = _sweep(xs[: max(conv_end, 1)], ys[: max(conv_end, 1)])
    else:
        dmin_conv = math.inf
    fol = _run_or_mask(np.array([i != root for i in range(rec.n)]))
    after_rows = _run_or_mask(after)  # a suffix of the run: a view, not a copy
    # per-UAV columns, all UAVs at once (a column's mean summed pairwise as alone)
    n_after = int(np.count_nonzero(after))
    nan = np.full(rec.n, math.nan)
    dev_after = np.ascontiguousarray(dev[after_rows].T) if n_after else None
    max_dev = dev_after.max(axis=1) if dev_after is not None else nan
    mean_dev = dev_after.sum(axis=1) / n_after if dev_after is not None else nan
    if n_after:  # the tracking error is only needed once settled
        x, y, tgt = rec.x[after_rows], rec.y[after_rows], rec.target[after_rows]
        max_trk = np.hypot(x - tgt[..., 0], y - tgt[..., 1]).max(axis=0)  # tracking_error
    else:
        max_trk = nan
    peak = dev[any_avoid].max(axis=0) if any_avoid.any() else None
    final = dev[-1] if len(t) else None
    avoided, maintained = avoid.any(axis=0), maint.any(axis=0)
    # formation-holding phases: after settling, while no UAV avoids or maintains; what
    # delay, loss and noise do to the formation, without the deliberate avoidance offsets
    busy = any_avoid | maint.any(axis=1) | (np.abs(rec.a_m) > cfg.hold_a_eps_m).any(axis=1)
    if busy.any():  # and for hold_margin_s after, while the formation settles back
        margin = int(round(cfg.hold_margin_s / rec.dt_s))
        c = np.concatenate([[0], np.cumsum(busy)])
        k = np.arange(len(t))
        busy = (c[k + 1] - c[np.maximum(k + 1 - margin - 1, 0)]) > 0
    holding = (t >= settle + cfg.hold_margin_s - 1e-9) & ~busy
    hold_max = dev[holding].max(axis=0) if holding.any() else nan
    # time spent closer to an obstacle than the avoidance safety distance (Eq 18's d_safe)
    below = np.count_nonzero(rec.clearance < d_safe_m, axis=0) * rec.dt_s
    none = [None] * rec.n
    cols = zip(ids, _nums(max_dev), _nums(mean_dev), _nums(final) if final is not None else none,
               _nums(peak) if peak is not None else none, _nums(max_trk), _nums(clear),
               _nums(hold_max), _nums(below), avoided.tolist(), maintained.tolist(), strict=True)
    uav: dict[str, Any] = {}
    for i, (uid, mx, mean, fin, pk, trk_mx, cl, hold, bl, av, mt) in enumerate(cols):
        uav[str(uid)] = {
            "leaders": list(leaders[i]),
            "layer": int(layer[i]),
            "max_deviation_m": mx,
            "mean_deviation_m": mean,
            "final_deviation_m": fin,
            "peak_deviation_in_avoidance_m": pk,
            "max_tracking_error_m": trk_mx,
            "min_clearance_m": cl,
            "below_d_safe_s": bl,
            "max_deviation_clear_m": hold,
            "avoidance_intervals": intervals(avoid[:, i], t, rec.dt_s) if av else [],
            "maintenance_intervals": intervals(maint[:, i], t, rec.dt_s) if mt else [],
        }
    extra: dict[str, Any] = {}
    if safety:  # what the safety filter did: ticks it changed a command, and infeasible ones
        filt = np.count_nonzero(rec.safety > 0, axis=0)
        fb = np.count_nonzero(rec.safety == 2, axis=0)
        for i, uid in enumerate(ids):
            uav[str(uid)]["safety_filtered_s"] = round(float(filt[i]) * rec.dt_s, 9)
            uav[str(uid)]["safety_fallback_ticks"] = int(fb[i])
        extra = {"safety_filtered_s": round(float(filt.sum()) * rec.dt_s, 9),
                 "safety_fallback_ticks": int(fb.sum())}
    fdev = dev[:, fol] if rec.n > 1 else np.zeros((len(t), 0))
    hdev = fdev[holding] if fdev.size else fdev
    age_f = rec.age[:, fol] if rec.n > 1 else np.zeros((len(t), 0))
    return {
        "convergence_time_s": conv,
        "collisions": uav_contacts + obstacle_contacts,
        "inter_uav_collisions": uav_contacts,
        "obstacle_collisions": obstacle_contacts,
        "obstacle_penetrations": int(np.sum(clear < 0.0)),
        "uav_radius_m": radius_m,
        "min_interagent_distance_m": _num(dmin),
        "min_interagent_distance_t_s": _num(t[kmin]) if len(t) else None,
        "min_interagent_pair": [int(ids[pmin[0]]), int(ids[pmin[1]])] if pmin is not None else None,
        "min_interagent_distance_convergence_m": _num(dmin_conv),
        "max_deviation_m": _num(fdev[after_rows].max()) if n_after and fdev.size else None,
        "mean_deviation_m": _num(fdev[after].mean()) if n_after and fdev.size else None,
        "final_max_deviation_m": _num(fdev[-1].max()) if fdev.size else None,
        "max_deviation_clear_m": _num(hdev.max()) if hdev.size else None,
        "mean_deviation_clear_m": _num(hdev.mean()) if hdev.size else None,
        "max_message_age_s": _num(age_f.max()) if age_f.size else None,
        "avoiders": [int(u) for u, a in zip(ids, avoided.tolist(), strict=True) if a],
        "maintainers": [int(u) for u, m in zip(ids, maintained.tolist(), strict=True) if m],
        **extra,
        "uav": uav,
    }


def _run_or_mask(mask: np.ndarray) -> slice | np.ndarray:
    """A boolean mask as a slice if its True entries are one contiguous run (indexing
    with it is then a view), else the mask itself."""
    idx = np.flatnonzero(mask)
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return mask


def _nums(a: Array) -> list[float | None]:
    """:func:`_num` of every element of ``a`` (1-D)."""
    return [round(v, 12) if math.isfinite(v) else None for v in a.tolist()]


def _num(v: float) -> float | None:
    v = float(v)
    return round(v, 12) if math.isfinite(v) else None
