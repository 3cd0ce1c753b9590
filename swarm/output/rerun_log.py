"""Rerun logging shared by saved recordings and the live monitor.

One place owns the entity paths, the colours, the static scene (obstacles,
series styles, the map's y-up display transform), the blueprint and the
geometry of what is drawn (nominal slots, virtual leaders, leader-follower
links), so that a recording written after a run (:mod:`swarm.output.recording`) and a
monitor logging zenoh state messages live (:class:`LiveLogger`) show the same
entities in the same way. docs/RERUN.md describes every entity.

All data is logged on the ``sim_time`` timeline (simulated seconds, a
duration); static data has no time. Positions are the world frame (x, y in
metres, y to the left of x). Rerun's 2-D view draws y downwards, so each
``/world`` group carries a static 180 degree rotation about x that shows the
map y-up without touching the logged values.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from swarm.core.enums import Mode
from swarm.core.formation import Formation
from swarm.core.geometry import Array
from swarm.core.messages import StateMsg
from swarm.core.obstacles import ObstacleMotion, ObstacleSet
from world.recorder import nominal_slots, root_frame

APP_ID = "bearing-swarm"
TIMELINE = "sim_time"

# ---------------------------------------------------------------- entity paths
WORLD = "/world"
OBSTACLES = "/world/obstacles"
UAV = "/world/uav"
TRAIL = "/world/trail"
SLOTS = "/world/slots"
TARGETS = "/world/targets"
VIRTUAL_LEADERS = "/world/virtual_leaders"
LINKS = "/world/links"
METRICS = "/metrics"
EVENTS = "/events"
MODE_EVENTS = "/events/mode"
FAULT_EVENTS = "/events/fault"
METRIC_TITLES = {
    "deviation": "formation deviation |p - s| (m)",
    "tracking_error": "tracking error |p - p*| (m)",
    "a_m": "lateral displacement A (m)",
    "message_age": "leader message age (s)",
}
METRIC_NAMES = tuple(METRIC_TITLES)
# the groups under /world that carry the y-up display transform
WORLD_GROUPS = (OBSTACLES, UAV, TRAIL, SLOTS, TARGETS, VIRTUAL_LEADERS, LINKS)


def uav_path(uav_id: int) -> str:
    return f"{UAV}/{uav_id}"


def heading_path(uav_id: int) -> str:
    return f"{UAV}/{uav_id}/heading"


def trail_path(uav_id: int) -> str:
    return f"{TRAIL}/{uav_id}"


def obstacle_path(m: int) -> str:
    return f"{OBSTACLES}/{m}"


def obstacle_track_path(m: int) -> str:
    """A moving obstacle's centre track (static)."""
    return f"{OBSTACLES}/{m}/track"


OBSTACLE_HZ = 10.0  # a moving obstacle's outline is logged at most this often (sim time)


def metric_path(name: str, uav_id: int) -> str:
    return f"{METRICS}/{name}/uav{uav_id}"


# ---------------------------------------------------------------- colours
def rgba(r: int, g: int, b: int, a: int = 255) -> int:
    """Packed 0xRRGGBBAA, Rerun's Rgba32."""
    return (r << 24) | (g << 16) | (b << 8) | a


def with_alpha(colour: int, a: int) -> int:
    return (colour & 0xFFFFFF00) | a


# the modes of plots.MODE_COLOURS; the leader is gold, not black, on Rerun's dark background
MODE_RGBA = {
    int(Mode.LEADER): rgba(255, 200, 40),
    int(Mode.TRACKING): rgba(31, 119, 180),
    int(Mode.AVOIDANCE): rgba(214, 39, 40),
    int(Mode.MAINTENANCE): rgba(44, 160, 44),
    int(Mode.WAITING): rgba(127, 127, 127),
}
LOST_RGBA = rgba(70, 70, 70)
OBSTACLE_RGBA = rgba(255, 140, 0)
SLOT_RGBA = rgba(200, 200, 200, 110)
TARGET_RGBA = rgba(255, 255, 255, 220)
VIRTUAL_LEADER_RGBA = rgba(180, 120, 255, 200)
# link health: healthy, delayed, stale
LINK_RGBA = (rgba(120, 200, 120, 160), rgba(240, 180, 40, 220), rgba(230, 50, 50, 255))
# one colour per UAV in the time series (matplotlib tab10)
UAV_PALETTE = (
    rgba(31, 119, 180), rgba(255, 127, 14), rgba(44, 160, 44), rgba(214, 39, 40),
    rgba(148, 103, 189), rgba(140, 86, 75), rgba(227, 119, 194), rgba(127, 127, 127),
    rgba(188, 189, 34), rgba(23, 190, 207),
)


def mode_name(mode: int) -> str:
    try:
        return Mode(int(mode)).name.lower()
    except ValueError:
        return f"mode {int(mode)}"


def uav_style(uav_id: int, mode: int, *, lost: bool = False) -> tuple[int, str]:
    """Colour and label of a UAV's point and heading arrow."""
    if lost:
        return LOST_RGBA, f"{uav_id} lost"
    return MODE_RGBA.get(int(mode), MODE_RGBA[int(Mode.WAITING)]), f"{uav_id} {mode_name(mode)}"


def mode_switch_text(uav_id: int, old: int | None, new: int) -> str:
    if old is None:
        return f"uav {uav_id}: {mode_name(new)}"
    return f"uav {uav_id}: {mode_name(old)} -> {mode_name(new)}"


@dataclass(frozen=True)
class Style:
    """Sizes (m) and thresholds of what is drawn."""

    uav_radius_m: float = 0.8
    heading_m: float = 3.0  # heading arrow length
    trail_s: float = 20.0  # trail window
    trail_hz: float = 5.0  # trail sampling rate
    link_healthy_s: float = 0.1  # message age up to which a link is healthy
    link_stale_s: float = 0.5  # message age above which a link is stale
    y_up: bool = True  # rotate the /world groups so the 2-D view shows y upwards


DEFAULT_STYLE = Style()


def link_class(age_s: Array, style: Style) -> np.ndarray:
    """0 healthy, 1 delayed, 2 stale (or never received) for message ages (s).

    An age of exactly 0 means "not measured" (the in-process engine) and is healthy.
    """
    a = np.asarray(age_s, dtype=float)
    out = np.zeros(a.shape, dtype=np.int8)
    out[a > style.link_healthy_s] = 1
    out[(a > style.link_stale_s) | np.isnan(a)] = 2
    return out


# ---------------------------------------------------------------- geometry
@dataclass(frozen=True)
class VirtualLeaderLayout:
    """Which virtual leaders each follower has: one longitudinal per distinct
    leader, then one lateral. Arrays over the M virtual leaders."""

    follower: np.ndarray  # (M,) formation index
    leader: np.ndarray  # (M,) formation index of the real leader (lon); -1 for lat
    names: tuple[str, ...]  # "<id>.lon<leader id>" / "<id>.lat"


def virtual_leader_layout(f: Formation) -> VirtualLeaderLayout:
    fol: list[int] = []
    lead: list[int] = []
    names: list[str] = []
    for i in range(f.n):
        if i == f.root:
            continue
        for ld in dict.fromkeys(int(x) for x in f.leader_idx[i]):
            fol.append(i)
            lead.append(ld)
            names.append(f"{f.ids[i]}.lon{f.ids[ld]}")
        fol.append(i)
        lead.append(-1)
        names.append(f"{f.ids[i]}.lat")
    return VirtualLeaderLayout(np.array(fol, dtype=int), np.array(lead, dtype=int), tuple(names))


def virtual_leaders(f: Formation, layout: VirtualLeaderLayout, x: Array, y: Array,
                    psi: Array) -> Array:
    """Virtual-leader positions (..., M, 2) from UAV states x, y, psi (..., N).

    Section 3, Eq 10 with Section 4's two-leader construction (as in
    ``AgentBatch._step_followers``): follower i of leaders a, b has
    q_lon,a = p_a + R(psi_a) [dx_a, 0] (and q_lon,b likewise) and
    q_lat = B + R(psi_bar) [0, dy] with B = p_a + lam (p_b - p_a),
    psi_bar = psi_a + lam wrap(psi_b - psi_a); for one leader l these are
    p_l + R(psi_l) [dx, 0] and p_l + R(psi_l) [0, dy]. Drawn from the true
    leader states (the agents use the newest received ones).
    """
    x, y, psi = np.asarray(x, float), np.asarray(y, float), np.asarray(psi, float)
    fi = layout.follower
    a, b = f.leader_idx[fi, 0], f.leader_idx[fi, 1]
    is_lat = layout.leader < 0
    # longitudinal: own leader's axis (column a or b); lateral: B and psi_bar
    lon_l = np.where(is_lat, a, layout.leader)
    dx = np.where(lon_l == a, f.dx_a[fi], f.dx_b[fi])
    lam = f.lam[fi]
    psa, psb = psi[..., a], psi[..., b]
    psi_bar = psa + lam * ((psb - psa + np.pi) % (2.0 * np.pi) - np.pi)
    bx = x[..., a] + lam * (x[..., b] - x[..., a])
    by = y[..., a] + lam * (y[..., b] - y[..., a])
    pl = psi[..., lon_l]
    dy = f.dy[fi]
    qx = np.where(is_lat, bx - dy * np.sin(psi_bar), x[..., lon_l] + dx * np.cos(pl))
    qy = np.where(is_lat, by + dy * np.cos(psi_bar), y[..., lon_l] + dx * np.sin(pl))
    return np.stack([qx, qy], axis=-1)


def obstacle_set(obstacles: ObstacleSet | Sequence[dict[str, Any]]) -> ObstacleSet:
    """The obstacles at t = 0 (as given, if already a set)."""
    if isinstance(obstacles, ObstacleSet):
        return obstacles
    return ObstacleSet.from_dicts(list(obstacles))


def obstacle_motion(obstacles: ObstacleSet | Sequence[dict[str, Any]]) -> ObstacleMotion:
    """How the obstacles move (a set given as such is static)."""
    if isinstance(obstacles, ObstacleSet):
        return ObstacleMotion.from_dicts(obstacles.to_dicts(), obstacles.ids.tolist())
    return ObstacleMotion.from_dicts(list(obstacles))


def moving_obstacles(motion: ObstacleMotion) -> list[int]:
    """Indices of the obstacles that move."""
    return [m for m, p in enumerate(motion.paths) if p is not None or bool(np.any(motion.velocity[m] != 0.0))]


def obstacle_ring(obs: ObstacleSet, m: int) -> Array:
    """Closed outline (P, 2) of obstacle ``m``: a circle as 72 segments, else its corners."""
    if obs.kind[m] == 0:
        return circle_strip(float(obs.center[m, 0]), float(obs.center[m, 1]), float(obs.radius[m]))
    v = obs.outline(m)
    return np.vstack([v, v[:1]])


def log_moving_obstacles(rec: rr.RecordingStream, motion: ObstacleMotion, t: Array) -> None:
    """Each moving obstacle's outline at the times ``t`` (s), as columns."""
    moving = moving_obstacles(motion)
    if not moving or not len(t):
        return
    sets = [motion.at(float(tk)) for tk in t]
    at = [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=float))]
    for m in moving:
        rec.send_columns(obstacle_path(m), at, rr.LineStrips2D.columns(
            strips=[obstacle_ring(o, m) for o in sets]))


def circle_strip(cx: float, cy: float, r: float, segments: int = 72) -> Array:
    a = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=-1)


def _axis_aligned(angle: float) -> int | None:
    """0 or 1 quarter turns if ``angle`` is a multiple of pi/2, else None."""
    q = angle / (0.5 * np.pi)
    k = round(q)
    return k % 2 if abs(q - k) < 1e-9 else None


def map_bounds(xs: Array, ys: Array, obstacles: ObstacleSet,
               pad_m: float = 10.0) -> rrb.VisualBounds2D:
    """2-D view bounds that hold every point and obstacle.

    The y range is symmetric about 0 so that it is right with and without the
    display rotation (Rerun's 2-D view works in the view's coordinates).
    """
    xs = np.asarray(xs, float).ravel()
    ys = np.asarray(ys, float).ravel()
    pts_x = [xs[np.isfinite(xs)]]
    pts_y = [ys[np.isfinite(ys)]]
    if obstacles.m:
        ext = obstacles.bound_radius()
        pts_x += [obstacles.center[:, 0] - ext, obstacles.center[:, 0] + ext]
        pts_y += [obstacles.center[:, 1] - ext, obstacles.center[:, 1] + ext]
    allx, ally = np.concatenate(pts_x), np.concatenate(pts_y)
    if allx.size == 0:
        allx, ally = np.zeros(1), np.zeros(1)
    x0, x1 = float(allx.min()) - pad_m, float(allx.max()) + pad_m
    ymax = float(np.abs(ally).max()) + pad_m
    return rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-ymax, ymax])


def _track_times(motion: ObstacleMotion, m: int, until_s: float) -> list[float]:
    """Times at which to sample obstacle ``m``'s centre for its track up to ``until_s``: a
    path's points, or the two ends of a constant velocity."""
    p = motion.paths[m]
    if p is not None:
        return [0.0] + [q[0] for q in p if q[0] < until_s] + [until_s]
    return [0.0, until_s]


# ---------------------------------------------------------------- static scene
def log_static(rec: rr.RecordingStream, f: Formation,
               obstacles: ObstacleSet | Sequence[dict[str, Any]],
               style: Style = DEFAULT_STYLE, until_s: float = 60.0) -> None:
    """The time-less part of the scene: display transform, obstacles (a moving one: its
    centre's track up to ``until_s``, s, its styles; its outline is logged over time),
    styles, series names."""
    if style.y_up:
        # a proper rotation (not a mirror), so nothing is seen from behind
        flip = rr.Transform3D(rotation=rr.RotationAxisAngle(axis=[1.0, 0.0, 0.0], degrees=180.0))
        for g in WORLD_GROUPS:
            rec.log(g, flip, static=True)
    motion = obstacle_motion(obstacles)
    obs = motion.at(0.0)
    moving = set(moving_obstacles(motion))
    for m in range(obs.m):
        label = f"obstacle {int(obs.ids[m])}"
        cx, cy = float(obs.center[m, 0]), float(obs.center[m, 1])
        if m in moving:  # its outline over time is logged by the run's logger
            arch: Any = rr.LineStrips2D.from_fields(colors=OBSTACLE_RGBA, radii=0.15, labels=label,
                                                   draw_order=5.0)
            track = np.array([motion.at(tk).center[m] for tk in _track_times(motion, m, until_s)])
            rec.log(obstacle_track_path(m), rr.LineStrips2D(
                [track], colors=with_alpha(OBSTACLE_RGBA, 110), radii=0.06, draw_order=4.0), static=True)
        elif obs.kind[m] == 0:
            arch = rr.LineStrips2D([circle_strip(cx, cy, float(obs.radius[m]))],
                                   colors=OBSTACLE_RGBA, radii=0.15, labels=label, draw_order=5.0)
        else:
            quarter = _axis_aligned(float(obs.angle[m])) if obs.kind[m] == 1 else None
            if quarter is not None:
                hx, hy = (obs.half[m] if quarter == 0 else obs.half[m, ::-1])
                arch = rr.Boxes2D(centers=[[cx, cy]], half_sizes=[[float(hx), float(hy)]],
                                  colors=OBSTACLE_RGBA, radii=0.15, labels=label, draw_order=5.0)
            else:
                arch = rr.LineStrips2D([obstacle_ring(obs, m)], colors=OBSTACLE_RGBA, radii=0.15,
                                       labels=label, draw_order=5.0)
        rec.log(obstacle_path(m), arch, static=True)
    for i, uid in enumerate(f.ids):
        rec.log(uav_path(uid), rr.Points2D.from_fields(radii=style.uav_radius_m, draw_order=50.0),
                static=True)
        rec.log(heading_path(uid), rr.Arrows2D.from_fields(radii=0.12, draw_order=40.0),
                static=True)
        rec.log(trail_path(uid), rr.LineStrips2D.from_fields(
            radii=0.1, colors=with_alpha(UAV_PALETTE[i % len(UAV_PALETTE)], 150), draw_order=10.0),
            static=True)
        series = rr.SeriesLines(names=f"uav {uid}", colors=UAV_PALETTE[i % len(UAV_PALETTE)],
                                widths=1.5)
        for name in METRIC_NAMES:
            rec.log(metric_path(name, uid), series, static=True)
    rec.log(SLOTS, rr.Points2D.from_fields(
        radii=0.5, colors=SLOT_RGBA, labels=[f"slot {u}" for u in f.ids], show_labels=False,
        draw_order=20.0), static=True)
    rec.log(TARGETS, rr.Points2D.from_fields(
        radii=0.3, colors=TARGET_RGBA, labels=[f"target {u}" for u in f.ids], show_labels=False,
        draw_order=30.0), static=True)
    layout = virtual_leader_layout(f)
    rec.log(VIRTUAL_LEADERS, rr.Points2D.from_fields(
        radii=0.35, colors=VIRTUAL_LEADER_RGBA, labels=list(layout.names), show_labels=False,
        draw_order=25.0), static=True)
    # the links' labels are logged over time with their strips: re-parenting changes them
    rec.log(LINKS, rr.LineStrips2D.from_fields(radii=0.08, show_labels=False, draw_order=15.0),
            static=True)


def link_labels(f: Formation, pairs: Sequence[tuple[int, int]]) -> list[str]:
    """``"<leader> -> <follower>"`` ids of ``(leader, follower)`` index pairs."""
    return [f"{f.ids[a]} -> {f.ids[b]}" for a, b in pairs]


def links_as_flown(f: Formation, log: Sequence[dict[str, Any]]
                   ) -> list[tuple[float, list[tuple[int, int]]]]:
    """The links over a run: ``(t_s, pairs)`` from t = 0 (the formation's) and at every
    time of the run's re-parenting log (``reparenting`` in metrics.json, docs/ALGORITHM.md
    §15: each entry a UAV's new leaders, ids); pairs as :attr:`Formation.links`."""
    index = {uid: i for i, uid in enumerate(f.ids)}
    leaders: list[list[int]] = [[] for _ in range(f.n)]
    for a, b in f.links:
        leaders[b].append(a)

    def pairs() -> list[tuple[int, int]]:
        return [(a, i) for i in range(f.n) for a in leaders[i]]

    out = [(0.0, pairs())]
    for e in sorted(log, key=lambda e: float(e["t_s"])):
        leaders[index[int(e["uav"])]] = [index[int(u)] for u in e["new"]]
        t = float(e["t_s"])
        if out[-1][0] == t:
            out[-1] = (t, pairs())
        else:
            out.append((t, pairs()))
    return out


def blueprint(bounds: rrb.VisualBounds2D | None = None) -> rrb.Blueprint:
    """The map beside the time series, with the event log under the map."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=WORLD, name="map", visual_bounds=bounds),
                rrb.TextLogView(origin=EVENTS, name="events"),
                row_shares=[3.0, 1.0],
            ),
            rrb.Vertical(
                *(rrb.TimeSeriesView(origin=f"{METRICS}/{name}", name=title)
                  for name, title in METRIC_TITLES.items()),
            ),
            column_shares=[3.0, 2.0],
        ),
        auto_views=False,
    )


# ---------------------------------------------------------------- live logging
class FormationState(NamedTuple):
    """The states of every UAV at one instant (arrays over formation indices; NaN unknown)."""

    x: Array
    y: Array
    psi: Array
    age: Array  # newest leader message age, s
    target: Array  # (N, 2) p*


class LiveLogger:
    """Log a running swarm one state at a time, on the entities of a saved recording.

    Feed it every state message (:meth:`log_state` / :meth:`log_state_msg`)
    and call :meth:`log_formation` once per tick (or at the display rate): it
    draws the nominal slots, virtual leaders and links and logs each UAV's
    formation deviation from the newest state of every UAV. Not thread-safe:
    call it from one thread (e.g. the monitor's asyncio loop).
    """

    def __init__(self, rec: rr.RecordingStream, formation: Formation,
                 obstacles: ObstacleSet | Sequence[dict[str, Any]] = (), *,
                 style: Style = DEFAULT_STYLE, static: bool = True, until_s: float = 60.0) -> None:
        self.rec = rec
        self.formation = formation
        self.style = style
        self._index = {uid: i for i, uid in enumerate(formation.ids)}
        n = formation.n
        self._x = np.full(n, np.nan)
        self._y = np.full(n, np.nan)
        self._psi = np.full(n, np.nan)
        self._age = np.zeros(n)
        self._target = np.full((n, 2), np.nan)
        self._mode: list[int | None] = [None] * n
        self._lost = np.zeros(n, dtype=bool)
        self._trail: list[deque[tuple[float, float, float]]] = [deque() for _ in range(n)]
        self._layout = virtual_leader_layout(formation)
        self._pairs = list(formation.links)
        self._root = formation.root  # the acting root (re-parenting: set_links)
        self._link_class: np.ndarray | None = None
        self._labels_due = True  # the links' labels go with the next strips logged
        self._motion = obstacle_motion(obstacles)
        self._moving = moving_obstacles(self._motion)
        self._obstacles_t = -math.inf  # sim time of the moving obstacles last logged
        if static:
            log_static(rec, formation, obstacles, style, until_s)

    def _time(self, t_s: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(t_s))

    def log_state(self, uav_id: int, t_s: float, x: float, y: float, psi: float, mode: int,
                  a_m: float = 0.0, age_s: float = 0.0,
                  target: tuple[float, float] | None = None) -> None:
        """One UAV's state at simulated time ``t_s``: point, heading, trail, A and
        message age (s, newest leader state's age; 0 = not measured), the
        tracking error if its target p* is known, and a mode-switch event."""
        i = self._index[uav_id]
        rec, st = self.rec, self.style
        self._time(t_s)
        self._x[i], self._y[i], self._psi[i], self._age[i] = x, y, psi, age_s
        mode = int(mode)
        old = self._mode[i]
        if old != mode:
            self._mode[i] = mode
            rec.log(MODE_EVENTS, rr.TextLog(mode_switch_text(uav_id, old, mode), level="INFO"))
        colour, label = uav_style(uav_id, mode, lost=bool(self._lost[i]))
        rec.log(uav_path(uav_id), rr.Points2D([[x, y]], colors=colour, labels=label))
        h = st.heading_m
        rec.log(heading_path(uav_id), rr.Arrows2D(
            origins=[[x, y]], vectors=[[h * math.cos(psi), h * math.sin(psi)]], colors=colour))
        tr = self._trail[i]
        if not tr or t_s - tr[-1][0] >= 1.0 / st.trail_hz - 1e-9:
            tr.append((t_s, x, y))
            while tr and tr[0][0] < t_s - st.trail_s - 1e-9:
                tr.popleft()
            if len(tr) >= 2:
                rec.log(trail_path(uav_id), rr.LineStrips2D([[(p[1], p[2]) for p in tr]]))
        rec.log(metric_path("a_m", uav_id), rr.Scalars(float(a_m)))
        rec.log(metric_path("message_age", uav_id),
                rr.Scalars(float(age_s) if math.isfinite(age_s) else math.nan))
        if target is not None:
            self._target[i] = target
            rec.log(metric_path("tracking_error", uav_id),
                    rr.Scalars(math.hypot(x - target[0], y - target[1])))

    def log_state_msg(self, msg: StateMsg, *, age_s: float = 0.0) -> None:
        """:meth:`log_state` from a decoded state message."""
        self.log_state(msg.uav, msg.t_s, msg.x_m, msg.y_m, msg.psi_rad, msg.mode, msg.a_m, age_s)

    def set_links(self, pairs: Sequence[tuple[int, int]], root: int) -> None:
        """The links flown from now on and the acting root (index) whose state places the
        slots (re-parenting, docs/ALGORITHM.md §15); drawn from the next formation logged."""
        pairs = [(int(a), int(b)) for a, b in pairs]
        if pairs != self._pairs or root != self._root:
            self._pairs, self._root = pairs, int(root)
            self._link_class = None
            self._labels_due = True

    def log_formation(self, t_s: float, at: FormationState | None = None) -> None:
        """Slots, targets, virtual leaders, links and deviations from the states ``at`` one
        instant (default: the newest state logged of each UAV)."""
        f, rec = self.formation, self.rec
        if self._moving and t_s - self._obstacles_t >= 1.0 / OBSTACLE_HZ - 1e-9:
            self._obstacles_t = t_s
            self._time(t_s)
            log_moving_obstacles(rec, self._motion, np.array([t_s]))
        if at is None:
            at = FormationState(self._x, self._y, self._psi, self._age, self._target)
        x, y, psi, age, target = at
        known = np.isfinite(x)
        r = self._root
        if not known[r]:
            return
        self._time(t_s)
        p = np.stack([x, y], axis=-1)
        slots = nominal_slots(*root_frame(f, r, p, psi), f.rel_slots)
        rec.log(SLOTS, rr.Points2D(slots))
        for i in np.flatnonzero(known):
            dev = math.hypot(x[i] - slots[i, 0], y[i] - slots[i, 1])
            rec.log(metric_path("deviation", f.ids[i]), rr.Scalars(dev))
        if np.isfinite(target).all():
            rec.log(TARGETS, rr.Points2D(target))
        if not known.all():
            return
        q = virtual_leaders(f, self._layout, x, y, psi)
        rec.log(VIRTUAL_LEADERS, rr.Points2D(q))
        if self._pairs:
            strips = [[(x[a], y[a]), (x[b], y[b])] for a, b in self._pairs]
            cls = link_class(np.array([age[b] for _, b in self._pairs]), self.style)
            if self._labels_due:
                self._labels_due = False
                self._link_class = cls
                colours = np.array(LINK_RGBA, dtype=np.uint32)[cls]
                rec.log(LINKS, rr.LineStrips2D(strips, colors=colours,
                                               labels=link_labels(f, self._pairs)))
            elif self._link_class is None or not np.array_equal(cls, self._link_class):
                self._link_class = cls
                colours = np.array(LINK_RGBA, dtype=np.uint32)[cls]
                rec.log(LINKS, rr.LineStrips2D(strips, colors=colours))
            else:
                rec.log(LINKS, rr.LineStrips2D(strips))

    def log_event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """A fault or run event (``/events/fault``)."""
        self._time(t_s)
        self.rec.log(FAULT_EVENTS, rr.TextLog(text, level=level))

    def log_lost(self, uav_id: int, t_s: float) -> None:
        """A UAV declared lost: an event, and its point greys out."""
        i = self._index[uav_id]
        self._lost[i] = True
        self.log_event(t_s, f"uav {uav_id} lost", level="WARN")
        colour, label = uav_style(uav_id, self._mode[i] or 0, lost=True)
        self.rec.log(uav_path(uav_id), rr.Points2D.from_fields(colors=colour, labels=label))
        self.rec.log(heading_path(uav_id), rr.Arrows2D.from_fields(colors=colour))


def entity_paths(f: Formation, n_obstacles: int) -> list[str]:
    """Every entity path a recording of formation ``f`` holds (docs/RERUN.md)."""
    out = [obstacle_path(m) for m in range(n_obstacles)]
    for uid in f.ids:
        out += [uav_path(uid), heading_path(uid), trail_path(uid)]
        out += [metric_path(name, uid) for name in METRIC_NAMES]
    out += [SLOTS, TARGETS, VIRTUAL_LEADERS, LINKS, MODE_EVENTS]
    return out
