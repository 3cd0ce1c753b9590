"""A Rerun recording (``recording.rrd``) of a finished run.

Every engine ends with a :class:`~world.result.RunResult`; :func:`rrd_writer`
returns the writer :func:`swarm.output.rundir.write_run_dir` calls with the run
directory being written. The whole run is bulk-logged with ``rr.send_columns``
(one call per entity and component group, no per-tick Python loop) into a
recording stream of its own, never Rerun's global one. The entities are those
of :mod:`swarm.output.rerun_log` (the live monitor logs the same ones) and are listed
in docs/RERUN.md.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from rerun.chunk import RrdReader

from swarm.output.rerun_log import (
    APP_ID,
    DEFAULT_STYLE,
    FAULT_EVENTS,
    LINK_RGBA,
    LINKS,
    MODE_EVENTS,
    OBSTACLE_HZ,
    SLOTS,
    TARGETS,
    TIMELINE,
    VIRTUAL_LEADERS,
    Style,
    blueprint,
    heading_path,
    link_class,
    link_labels,
    links_as_flown,
    log_moving_obstacles,
    log_static,
    map_bounds,
    metric_path,
    mode_switch_text,
    obstacle_motion,
    obstacle_set,
    trail_path,
    uav_path,
    uav_style,
    virtual_leader_layout,
    virtual_leaders,
)
from world.result import RunResult

RECORDING_NAME = "recording.rrd"
_STAGING = re.compile(r"\.(.+)\.partial-\d+-[0-9a-f]+")


def recording_id_of(run_dir: Path) -> str:
    """The recording id of a run: its run directory's name (also while it is being written
    under its staging name)."""
    name = Path(run_dir).name
    m = _STAGING.fullmatch(name)
    return m.group(1) if m else name


def rrd_writer(*, style: Style = DEFAULT_STYLE, filename: str = RECORDING_NAME
               ) -> Callable[[Path, RunResult], None]:
    """A run-directory writer ``f(run_dir, result)`` that adds ``recording.rrd``."""

    def write(run_dir: Path, r: RunResult) -> None:
        run_dir = Path(run_dir)
        write_recording(run_dir / filename, r, recording_id=recording_id_of(run_dir), style=style)

    write.filename = filename  # type: ignore[attr-defined]
    return write


def write_recording(path: Path, r: RunResult, *, recording_id: str | None = None,
                    style: Style = DEFAULT_STYLE) -> Path:
    """Write the recording of ``r`` to ``path`` with its blueprint; return ``path``.

    Encoded in memory and written by Python, so that a write failure (a full disk) is an
    ``OSError`` naming ``path``, not a failure inside Rerun's file writer."""
    path = Path(path)
    rid = recording_id or recording_id_of(path.parent)
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    try:
        stream = rec.binary_stream()
        bounds = map_bounds(r.recorder.x, r.recorder.y, obstacle_set(r.obstacles))
        rec.send_blueprint(blueprint(bounds), make_active=False, make_default=True)
        rec.send_recording_name(rid)
        s = r.scenario
        rec.send_property("run", rr.AnyValues(
            scenario=s.name, engine=r.engine, seed=int(s.seed), dt_s=float(s.dt_s),
            duration_s=float(s.duration_s), n_uav=int(r.formation.n)))
        log_run(rec, r, style=style)
        data = stream.read(flush=True) or b""
    finally:
        rec.disconnect()
    with open(path, "wb") as fh:
        fh.write(data)
    return path


def log_run(rec: rr.RecordingStream, r: RunResult, *, style: Style = DEFAULT_STYLE) -> None:
    """Log a whole run into ``rec`` (any sink: a file, a viewer, a gRPC server)."""
    f = r.formation
    data = r.recorder
    K = data.n_ticks
    log_static(rec, f, r.obstacles, style, float(data.t[-1]) if K else 0.0)
    if K == 0:
        return
    t = data.t
    # a moving obstacle's outline at OBSTACLE_HZ (where it is at those ticks)
    log_moving_obstacles(rec, obstacle_motion(r.obstacles),
                         t[::max(1, round(1.0 / (OBSTACLE_HZ * data.dt_s)))])
    every = rr.TimeColumn(TIMELINE, duration=t)
    lost = {int(d["uav"]): float(d["t_s"]) for d in r.extra.get("lost", [])}
    dev, trk = data.deviation, data.tracking_error
    age = np.where(np.isfinite(data.age), data.age, np.nan)
    stride = max(1, round(1.0 / (style.trail_hz * data.dt_s)))
    window = max(2, round(style.trail_s * style.trail_hz) + 1)
    for i, uid in enumerate(f.ids):
        x, y, psi, mode = data.x[:, i], data.y[:, i], data.psi[:, i], data.mode[:, i]
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(psi)
        if ok.any():
            p = np.stack([x[ok], y[ok]], axis=-1)
            at = [rr.TimeColumn(TIMELINE, duration=t[ok])]
            rec.send_columns(uav_path(uid), at, rr.Points2D.columns(positions=p))
            h = style.heading_m * np.stack([np.cos(psi[ok]), np.sin(psi[ok])], axis=-1)
            rec.send_columns(heading_path(uid), at, rr.Arrows2D.columns(origins=p, vectors=h))
            # trail: the last trail_s seconds, sampled at trail_hz
            js = np.arange(0, p.shape[0], stride)
            strips = [p[js[max(0, j - window + 1): j + 1]] for j in range(js.size)]
            rec.send_columns(trail_path(uid), [rr.TimeColumn(TIMELINE, duration=t[ok][js])],
                             rr.LineStrips2D.columns(strips=strips))
        # colour and label at every mode switch (latest-at holds them in between)
        ks = _changes(mode)
        t_lost = lost.get(int(uid))
        if t_lost is not None:
            ks = ks[t[ks] < t_lost]
        styles = [uav_style(uid, int(mode[k])) for k in ks]
        ts = list(t[ks])
        if t_lost is not None:
            styles.append(uav_style(uid, 0, lost=True))
            ts.append(t_lost)
        if styles:
            at = [rr.TimeColumn(TIMELINE, duration=np.array(ts))]
            colours = np.array([c for c, _ in styles], dtype=np.uint32)
            rec.send_columns(uav_path(uid), at, rr.Points2D.columns(
                colors=colours, labels=[lb for _, lb in styles]))
            rec.send_columns(heading_path(uid), at, rr.Arrows2D.columns(colors=colours))
        for name, values in (("deviation", dev[:, i]), ("tracking_error", trk[:, i]),
                             ("a_m", data.a_m[:, i]), ("message_age", age[:, i])):
            rec.send_columns(metric_path(name, uid), [every], rr.Scalars.columns(scalars=values))
    n = f.n
    lengths = np.full(K, n)
    rec.send_columns(SLOTS, [every], rr.Points2D.columns(positions=data.slot.reshape(K * n, 2))
                     .partition(lengths))
    rec.send_columns(TARGETS, [every], rr.Points2D.columns(positions=data.target.reshape(K * n, 2))
                     .partition(lengths))
    layout = virtual_leader_layout(f)
    m = layout.follower.size
    if m:
        q = virtual_leaders(f, layout, data.x, data.y, data.psi)
        cols = rr.Points2D.columns(positions=q.reshape(K * m, 2)).partition(np.full(K, m))
        rec.send_columns(VIRTUAL_LEADERS, [every], cols)
    _log_links(rec, r, style, t, age)
    _log_events(rec, r, t)


def _changes(series: np.ndarray) -> np.ndarray:
    """Indices where a per-tick series takes a new value (0 included)."""
    if series.size == 0:
        return np.zeros(0, dtype=int)
    return np.concatenate([[0], np.flatnonzero(series[1:] != series[:-1]) + 1])


def _log_links(rec: rr.RecordingStream, r: RunResult, style: Style, t: np.ndarray,
               age: np.ndarray) -> None:
    """The links as flown: the formation's, then each re-parenting's (links_as_flown),
    one strip per link and tick, coloured by the follower's newest leader-message age."""
    data = r.recorder
    K = data.n_ticks
    p = np.stack([data.x, data.y], axis=-1)  # (K, N, 2)
    segments = links_as_flown(r.formation, r.extra.get("reparenting", []))
    starts = [int(np.searchsorted(t, ts - 1e-9)) for ts, _ in segments] + [K]
    for (_, pairs), k0, k1 in zip(segments, starts, starts[1:], strict=False):
        if k1 <= k0 or not pairs:
            continue
        L = len(pairs)
        lead = np.array([a for a, _ in pairs])
        fol = np.array([b for _, b in pairs])
        strips = np.stack([p[k0:k1, lead], p[k0:k1, fol]], axis=2).reshape((k1 - k0) * L, 2, 2)
        seg_t = t[k0:k1]
        rec.send_columns(LINKS, [rr.TimeColumn(TIMELINE, duration=seg_t)],
                         rr.LineStrips2D.columns(strips=strips).partition(np.full(k1 - k0, L)))
        rec.send_columns(LINKS, [rr.TimeColumn(TIMELINE, duration=seg_t[:1])],
                         rr.LineStrips2D.columns(labels=link_labels(r.formation, pairs))
                         .partition([L]))
        # colour: logged at the segment's start and when any link changes class
        cls = link_class(age[k0:k1, fol], style)
        rows = np.concatenate([[0], np.flatnonzero((cls[1:] != cls[:-1]).any(axis=1)) + 1])
        colours = np.array(LINK_RGBA, dtype=np.uint32)[cls[rows]].ravel()
        rec.send_columns(LINKS, [rr.TimeColumn(TIMELINE, duration=seg_t[rows])],
                         rr.LineStrips2D.columns(colors=colours).partition(np.full(rows.size, L)))


def _log_events(rec: rr.RecordingStream, r: RunResult, t: np.ndarray) -> None:
    data = r.recorder
    entries: list[tuple[float, int, str, str]] = []
    for i, uid in enumerate(r.formation.ids):
        mode = data.mode[:, i]
        prev: int | None = None
        for k in _changes(mode):
            entries.append((float(t[k]), i, mode_switch_text(uid, prev, int(mode[k])), "INFO"))
            prev = int(mode[k])
    _send_text(rec, MODE_EVENTS, entries)
    faults: list[tuple[float, int, str, str]] = []
    for n, d in enumerate(r.extra.get("lost", [])):
        faults.append((float(d["t_s"]), n, f"uav {int(d['uav'])} lost", "WARN"))
    for n, e in enumerate(r.extra.get("events", [])):
        faults.append((float(e["t_s"]), n, str(e["text"]), str(e.get("level", "INFO"))))
    _send_text(rec, FAULT_EVENTS, faults)


def _send_text(rec: rr.RecordingStream, path: str,
               entries: list[tuple[float, int, str, str]]) -> None:
    if not entries:
        return
    entries.sort(key=lambda e: (e[0], e[1]))
    ts = np.array([e[0] for e in entries])
    cols = rr.TextLog.columns(text=[e[2] for e in entries], level=[e[3] for e in entries])
    rec.send_columns(path, [rr.TimeColumn(TIMELINE, duration=ts)], cols)


def recording_entities(path: Path) -> dict[str, Any]:
    """Entity path -> ``{"static": bool, "rows": int}`` of an .rrd file."""
    out: dict[str, Any] = {}
    for c in RrdReader(path).stream():
        e = out.setdefault(c.entity_path, {"static": True, "rows": 0})
        e["static"] = e["static"] and c.is_static
        e["rows"] += c.num_rows
    return out
