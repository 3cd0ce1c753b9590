"""Figures of a run, like the paper's Figs 13a/13e: paths past the obstacles with the
formation at a few instants, and formation deviation per UAV over time with the
avoidance and maintenance intervals shaded; and each UAV's clearance to the nearest
obstacle over time. A moving obstacle is drawn where it is at each snapshot instant,
with its centre's track.

Colours: the mode colours (:data:`MODE_COLOURS`) are used for the UAV markers and
the shading only; paths take :data:`PATH_COLOURS`, none of which is near a mode
colour. The error panels are scaled to the part of the run after convergence, and
a curve clipped by that scale gets a triangle at the top edge with its peak value.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.backend_bases import RendererBase  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.legend import Legend  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Polygon  # noqa: E402
from matplotlib.text import Annotation, Text  # noqa: E402
from matplotlib.transforms import Bbox, offset_copy  # noqa: E402

from swarm.core.enums import Mode  # noqa: E402
from swarm.core.obstacles import ObstacleMotion, ObstacleSet  # noqa: E402
from world.result import RunResult  # noqa: E402

MODE_COLOURS = {
    int(Mode.LEADER): "#000000",
    int(Mode.TRACKING): "#1f77b4",
    int(Mode.AVOIDANCE): "#d62728",
    int(Mode.MAINTENANCE): "#2ca02c",
    int(Mode.WAITING): "#7f7f7f",
}
MODE_NAMES = {
    int(Mode.LEADER): "leader",
    int(Mode.TRACKING): "tracking",
    int(Mode.AVOIDANCE): "avoidance",
    int(Mode.MAINTENANCE): "maintenance",
    int(Mode.WAITING): "waiting",
}
# UAV path colours: orange, purple, pink, cyan, gold, brown, navy; none near red
# (avoidance), green (maintenance), grey (waiting), blue (tracking) or black (leader)
PATH_COLOURS = ("#ff7f0e", "#9467bd", "#e377c2", "#17becf", "#c9a000", "#8c564b", "#000080")
PATH_STYLES = ("-", "--", "-.", ":")  # cycled once the colours are used up
OBSTACLE_FC = "#cfcfcf"
LINK_COLOUR = "0.6"
ARROW_M = 5.0  # drawn length of a heading arrow, m
LABEL_FONTSIZE = 8
CLIP_GID = "clipped-peak"  # gid of the markers and notes of clipped curves
MARGIN_GID = "d-safe-margin"  # gid of the d_safe outlines round the obstacles
MOVING_GID = "moving-obstacle"  # gid of the outlines of a moving obstacle at the snapshots
TRACK_GID = "obstacle-track"  # gid of a moving obstacle's centre track
MOVING_ALPHA = 0.55



def run_label(r: RunResult) -> str:
    """``formation, engine, seed`` of a run for a figure's title, and what is on beyond the
    paper (the safety filter) or off (maintenance)."""
    s = r.scenario
    extra = (", safety filter on" if s.safety.enabled else "") + ("" if s.avoidance.maintenance
                                                                 else ", no maintenance")
    return f"{r.formation.name}, {r.engine}, seed {s.seed}{extra}"

def path_style(i: int) -> tuple[str, str]:
    """Colour and line style of the path of the ``i``-th UAV."""
    n = len(PATH_COLOURS)
    return PATH_COLOURS[i % n], PATH_STYLES[(i // n) % len(PATH_STYLES)]


def colour_distance(a: str, b: str) -> float:
    """Euclidean distance of two colours in RGB [0, 1]^3."""
    return float(np.linalg.norm(np.subtract(to_rgb(a), to_rgb(b))))


def saturation(c: str) -> float:
    """HSV saturation of a colour (0 for greys)."""
    return colorsys.rgb_to_hsv(*to_rgb(c))[1]


# ---------------------------------------------------------------------------------------
# trajectories


def arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative distance (K,) along a path (K, 2)."""
    if len(xy) == 0:
        return np.zeros(0)
    step = np.hypot(*np.diff(xy, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(step)])


def snapshot_ticks(xy: np.ndarray, mode: np.ndarray, count: int = 5,
                   min_sep_m: float | None = None) -> list[int]:
    """Ticks of the formation snapshots for a leader path ``xy`` (K, 2) and the modes (K, N).

    The first and last tick and the first avoidance tick are always kept, then the middle
    of the avoidance; the others, up to ``count``, are added one by one where the leader is
    farthest from the leader at every kept snapshot, both along the path and in the plane
    (a curved path can come back), while that is at least ``min_sep_m`` (default: path
    length / (count + 1))."""
    K = len(xy)
    if K == 0:
        return []
    s = arc_length(xy)
    sep = s[-1] / (count + 1) if min_sep_m is None else min_sep_m
    picks = [0, K - 1]

    def gap(ks: np.ndarray | int) -> np.ndarray:
        ks = np.atleast_1d(ks)
        along = np.min([np.abs(s[ks] - s[j]) for j in picks], axis=0)
        plane = np.min([np.hypot(*(xy[ks] - xy[j]).T) for j in picks], axis=0)
        return np.minimum(along, plane)

    idx = np.flatnonzero((mode == int(Mode.AVOIDANCE)).any(axis=1))
    if idx.size:
        picks.append(int(idx[0]))
        mid = int(idx[len(idx) // 2])
        if len(set(picks)) < count and gap(mid)[0] >= sep:
            picks.append(mid)
    grid = np.unique(np.linspace(0, K - 1, min(K, 1000)).astype(int))
    while len(set(picks)) < count:
        g = gap(grid)
        best = int(np.argmax(g))
        if g[best] < sep:
            break
        picks.append(int(grid[best]))
    return sorted(set(picks))


def offset_polygon(verts: np.ndarray, d: float, n_arc: int = 8) -> np.ndarray:
    """Outline (P, 2) of the points at distance ``d`` from a convex polygon (V, 2):
    the edges moved out by ``d`` joined by arcs of radius ``d`` round the corners."""
    v = np.asarray(verts, dtype=float)
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    if area < 0:
        v = v[::-1]
    out = []
    n = len(v)
    for i in range(n):
        e_in, e_out = v[i] - v[i - 1], v[(i + 1) % n] - v[i]
        a0 = math.atan2(-e_in[0], e_in[1])  # outward normals of a counter-clockwise polygon
        a1 = math.atan2(-e_out[0], e_out[1])
        if a1 < a0:
            a1 += 2 * math.pi
        for a in np.linspace(a0, a1, n_arc):
            out.append(v[i] + d * np.array([math.cos(a), math.sin(a)]))
    return np.array(out)


def _obstacle_outlines(obs: ObstacleSet, d_safe: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(outline, d_safe margin outline) of every obstacle, as closed point lists."""
    out = []
    for m in range(obs.m):
        if obs.kind[m] == 0:
            a = np.linspace(0.0, 2 * math.pi, 73)
            ring = np.stack([np.cos(a), np.sin(a)], -1)
            out.append((obs.center[m] + obs.radius[m] * ring, obs.center[m] + (obs.radius[m] + d_safe) * ring))
        else:
            v = obs.outline(m)
            out.append((v, offset_polygon(v, d_safe)))
    return out


def _moving_mask(motion: ObstacleMotion) -> np.ndarray:
    """(M,) which obstacles move."""
    return np.array([p is not None or bool(np.any(motion.velocity[m] != 0.0))
                     for m, p in enumerate(motion.paths)], dtype=bool)


def obstacle_tracks(motion: ObstacleMotion, t: np.ndarray) -> dict[int, np.ndarray]:
    """The centre (K, 2) of every moving obstacle at the times ``t``, by obstacle index."""
    moving = np.flatnonzero(_moving_mask(motion)).tolist()
    if not moving or not len(t):
        return {}
    centres = np.stack([motion.at(float(tk)).center for tk in t])  # (K, M, 2)
    return {m: centres[:, m] for m in moving}


def _label_offsets() -> list[tuple[float, float, float]]:
    """Candidate label offsets (dx, dy) from the anchor in points, with the cost of each:
    above right is preferred, then the other diagonals, then farther out."""
    out = []
    for ring, r in enumerate((9.0, 18.0, 30.0)):
        for n, ang in enumerate((45, -45, 135, -135, 90, -90, 0, 180)):
            out.append((r * math.cos(math.radians(ang)), r * math.sin(math.radians(ang)), 8.0 * ring + 0.5 * n))
    return out


def text_extent(ann: Annotation, renderer: RendererBase) -> Bbox:
    """Display extent of an annotation's text (not of its connector line)."""
    ann.update_positions(renderer)
    return Text.get_window_extent(ann, renderer)


def place_labels(ax: Axes, anchors: Sequence[tuple[float, float]], texts: Sequence[str],
                 avoid_xy: np.ndarray, weights: np.ndarray | None = None) -> list[Annotation]:
    """Annotate each anchor (data coordinates) with its text at the candidate offset that
    overlaps no label already placed (nor leaves the axes) and covers the least weight of
    the points ``avoid_xy`` (P, 2) plus the offset's own cost (nearer is better). Needs the
    axes' final limits and size."""
    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    pts = ax.transData.transform(np.asarray(avoid_xy, dtype=float).reshape(-1, 2))
    w = np.ones(len(pts)) if weights is None else np.asarray(weights, dtype=float)
    frame = ax.get_window_extent(renderer)
    placed: list[Bbox] = []
    out: list[Annotation] = []
    pad = 2.0 * fig.dpi / 72.0
    for anchor, text in zip(anchors, texts, strict=True):
        best: tuple[float, Annotation, Bbox] | None = None
        for dx, dy, pref in _label_offsets():
            ha = "left" if dx > 1e-6 else "right" if dx < -1e-6 else "center"
            va = "bottom" if dy > 1e-6 else "top" if dy < -1e-6 else "center"
            arrow = {"arrowstyle": "-", "lw": 0.6, "color": "0.2"} if math.hypot(dx, dy) > 10 else None
            ann = ax.annotate(text, anchor, xytext=(dx, dy), textcoords="offset points", ha=ha, va=va,
                              fontsize=LABEL_FONTSIZE, zorder=9, arrowprops=arrow,
                              bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "0.3",
                                    "lw": 0.5, "alpha": 0.85})
            bb = text_extent(ann, renderer).padded(pad)
            inside = ((pts[:, 0] >= bb.x0) & (pts[:, 0] <= bb.x1) & (pts[:, 1] >= bb.y0) & (pts[:, 1] <= bb.y1))
            cost = pref + float(w[inside].sum())
            cost += 1e6 * sum(1 for p in placed if bb.overlaps(p))
            if not (frame.x0 <= bb.x0 and bb.x1 <= frame.x1 and frame.y0 <= bb.y0 and bb.y1 <= frame.y1):
                cost += 1e4
            if best is None or cost < best[0]:
                if best is not None:
                    best[1].remove()
                best = (cost, ann, bb)
            else:
                ann.remove()
        assert best is not None
        placed.append(best[2])
        out.append(best[1])
    return out


def _figure_for(xlim: tuple[float, float], ylim: tuple[float, float], max_w: float = 10.0,
                max_h: float = 8.0) -> tuple[Figure, Axes]:
    """A figure whose axes box has the data's aspect ratio (equal scales), at most
    ``max_w`` x ``max_h`` inches; margins are cropped when saving (bbox_inches="tight")."""
    aspect = (ylim[1] - ylim[0]) / max(xlim[1] - xlim[0], 1e-9)
    ax_w = max_w
    ax_h = ax_w * aspect
    if ax_h > max_h:
        ax_h, ax_w = max_h, max_h / aspect
    m = 1.2  # inch of margin on every side, for the ticks, labels and title
    fig = plt.figure(figsize=(ax_w + 2 * m, ax_h + 2 * m), dpi=110)
    ax = fig.add_axes((m / (ax_w + 2 * m), m / (ax_h + 2 * m), ax_w / (ax_w + 2 * m), ax_h / (ax_h + 2 * m)))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    return fig, ax


def _outside_legend(ax: Axes, handles: list[Artist], wide: bool) -> Legend:
    """The legend outside the axes: below the x label of a wide plot, else on the right."""
    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    if wide:
        below = min(ax.xaxis.label.get_window_extent(renderer).y0,
                    ax.xaxis.get_tightbbox(renderer).y0) - 4.0
        y = ax.transAxes.inverted().transform((0.0, below))[1]
        return ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, y),
                         ncol=min(5, max(1, math.ceil(len(handles) / 3))), fontsize=8, frameon=False)
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8,
                     frameon=False)


def trajectory_figure(r: RunResult, count: int = 5) -> Figure:
    """The trajectories figure of a run (not saved)."""
    rec, f = r.recorder, r.formation
    root = f.root
    d_safe = float(r.scenario.avoidance.d_safe_m)
    motion = ObstacleMotion.from_dicts(r.obstacles)
    obs = motion.at(0.0)
    moving = _moving_mask(motion)
    outlines = _obstacle_outlines(obs, d_safe)
    leader_xy = np.stack([rec.x[:, root], rec.y[:, root]], -1)
    ticks = snapshot_ticks(leader_xy, rec.mode, count=count)
    if moving.any() and np.isfinite(rec.clearance).any():  # and the closest approach to it
        ticks = sorted(set(ticks) | {int(np.nanargmin(np.where(np.isfinite(rec.clearance), rec.clearance,
                                                                np.nan).min(axis=1)))})
    # a moving obstacle: where it is at each snapshot, and its centre's track over the run
    stride = max(1, rec.n_ticks // 400)
    tracks = obstacle_tracks(motion, rec.t[::stride]) if moving.any() else {}
    at_snap = [(k, motion.at(float(rec.t[k]))) for k in ticks] if moving.any() else []
    snap_outlines = [(k, m, _obstacle_outlines(o, d_safe)[m][0]) for k, o in at_snap
                     for m in np.flatnonzero(moving).tolist()]
    tips = [np.stack([rec.x[k] + ARROW_M * np.cos(rec.psi[k]), rec.y[k] + ARROW_M * np.sin(rec.psi[k])], -1)
            for k in ticks]
    static = [o for m, o in enumerate(outlines) if not moving[m]]
    allx = np.concatenate([rec.x.ravel(), *(t[:, 0] for t in tips), *(o[1][:, 0] for o in static),
                           *(o[:, 0] for _, _, o in snap_outlines), *(c[:, 0] for c in tracks.values())])
    ally = np.concatenate([rec.y.ravel(), *(t[:, 1] for t in tips), *(o[1][:, 1] for o in static),
                           *(o[:, 1] for _, _, o in snap_outlines), *(c[:, 1] for c in tracks.values())])
    span = max(float(np.ptp(allx)), float(np.ptp(ally)), 1.0)
    pad = 0.03 * span + 1.0
    xlim = (float(allx.min()) - pad, float(allx.max()) + pad)
    ylim = (float(ally.min()) - pad, float(ally.max()) + pad)
    fig, ax = _figure_for(xlim, ylim)
    wide = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) < 0.8

    handles: list[Artist] = []
    for m, (outline, margin) in enumerate(outlines):
        if moving[m]:
            continue
        if obs.kind[m] == 0:
            ax.add_patch(Circle(obs.center[m], obs.radius[m], fc=OBSTACLE_FC, ec="k", lw=0.8, zorder=1))
        else:
            ax.add_patch(Polygon(outline, closed=True, fc=OBSTACLE_FC, ec="k", lw=0.8, zorder=1))
        ax.add_patch(Polygon(margin, closed=True, fill=False, ec="k", ls=":", lw=0.8, zorder=1, gid=MARGIN_GID))
    if (~moving).any():
        handles.append(Patch(fc=OBSTACLE_FC, ec="k", lw=0.8, label="obstacle"))
        handles.append(Line2D([], [], color="k", ls=":", lw=0.8, label=f"d_safe margin ({d_safe:g} m)"))
    for c in tracks.values():
        ax.plot(c[:, 0], c[:, 1], color="0.35", lw=0.9, ls=(0, (6, 3)), zorder=1, gid=TRACK_GID)
        j = len(c) // 2
        if len(c) > 1 and np.any(c[-1] != c[0]):
            ax.annotate("", c[min(j + 1, len(c) - 1)], xytext=c[j], zorder=1, gid=TRACK_GID,
                        arrowprops={"arrowstyle": "-|>", "color": "0.35", "lw": 0.9})
    for _, _, o in snap_outlines:
        ax.add_patch(Polygon(o, closed=True, fc=OBSTACLE_FC, ec="0.25", lw=0.8, alpha=MOVING_ALPHA,
                             zorder=1.5, gid=MOVING_GID))
    if tracks:
        handles.append(Patch(fc=OBSTACLE_FC, ec="0.25", lw=0.8, alpha=MOVING_ALPHA,
                             label="moving obstacle at the snapshot instants"))
        handles.append(Line2D([], [], color="0.35", lw=0.9, ls=(0, (6, 3)), label="its centre's track"))
    for i, uid in enumerate(f.ids):
        c, ls = path_style(i)
        lead = i == root  # wider, under the others: followers behind it on its line stay visible
        (line,) = ax.plot(rec.x[:, i], rec.y[:, i], lw=2.6 if lead else 1.2, color=c, ls=ls,
                          zorder=1.9 if lead else 2,
                          label=f"UAV {uid} path" + (" (leader)" if i == root else ""))
        handles.append(line)
    links = [(i, j) for i in range(f.n) for j in sorted({int(v) for v in f.leader_idx[i]}) if j != i]
    shown: set[int] = set()
    for k in ticks:
        for i, j in links:
            ax.plot([rec.x[k, i], rec.x[k, j]], [rec.y[k, i], rec.y[k, j]], color=LINK_COLOUR, lw=0.6, zorder=3)
        ax.scatter(rec.slot[k, :, 0], rec.slot[k, :, 1], marker="x", s=30, color="k", lw=0.8, zorder=4)
        cols = [MODE_COLOURS[int(m)] for m in rec.mode[k]]
        shown.update(int(m) for m in rec.mode[k])
        ax.scatter(rec.x[k], rec.y[k], s=40, c=cols, edgecolor="k", lw=0.5, zorder=5)
        ax.quiver(rec.x[k], rec.y[k], np.cos(rec.psi[k]), np.sin(rec.psi[k]), color=cols,
                  angles="xy", scale_units="xy", scale=1 / ARROW_M, width=0.0035, zorder=6)
    handles.append(Line2D([], [], ls="none", marker="x", color="k", ms=6, label="nominal slot"))
    if links:
        handles.append(Line2D([], [], color=LINK_COLOUR, lw=0.8, label="leader-follower link"))
    handles.append(Line2D([], [], ls="none", marker=r"$\rightarrow$", ms=12, color="k",
                          label=f"heading ({ARROW_M:g} m arrow)"))
    waiting_later = any(int(Mode.WAITING) in rec.mode[k] for k in ticks if k != 0)
    for mode in (Mode.LEADER, Mode.TRACKING, Mode.AVOIDANCE, Mode.MAINTENANCE, Mode.WAITING):
        if int(mode) not in shown:
            continue
        name = f"mode: {MODE_NAMES[int(mode)]}"
        if mode == Mode.WAITING and ticks and ticks[0] == 0:
            name = ("mode: waiting (incl. start poses, t = 0 s)" if waiting_later
                    else "start pose, t = 0 s (mode: waiting)")
        handles.append(Line2D([], [], ls="none", marker="o", ms=6, mfc=MODE_COLOURS[int(mode)], mec="k",
                              mew=0.5, label=name))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    m = r.metrics
    conv = m.get("convergence_time_s")
    ax.set_title(f"{r.scenario.name} ({run_label(r)}): formation at "
                 f"{len(ticks)} instants\nconverged {f'{conv:.2f} s' if conv is not None else 'never'}, "
                 f"collisions {m.get('collisions')}, avoiders {m.get('avoiders')}", fontsize=10)
    ax.grid(True, lw=0.3)
    # labels: off the UAVs, slots and arrows (weight 20 each), and if that is free, the paths
    # (weight 0.1 per sample, ~5 per metre of path)
    avoid = [np.stack([rec.x[::stride].ravel(), rec.y[::stride].ravel()], -1)]
    weights = [np.full(len(avoid[0]), 0.1)]
    for k, tip in zip(ticks, tips, strict=True):
        p = np.stack([rec.x[k], rec.y[k]], -1)
        for q in (p, tip, 0.5 * (p + tip), rec.slot[k]):
            avoid.append(q)
            weights.append(np.full(len(q), 20.0))
    for _, _, o in snap_outlines:  # and off the moving obstacle's outlines
        avoid.append(o)
        weights.append(np.full(len(o), 20.0))
    anchors = [(float(rec.x[k, root]), float(rec.y[k, root])) for k in ticks]
    texts = [f"t={rec.t[k]:.1f} s" for k in ticks]
    for k, _, o in snap_outlines:  # each outline says its instant
        anchors.append((float(o[:, 0].mean()), float(o[:, 1].max())))
        texts.append(f"obstacle, t={rec.t[k]:.1f} s")
    place_labels(ax, anchors, texts, np.concatenate(avoid), np.concatenate(weights))
    _outside_legend(ax, handles, wide)
    return fig


def plot_trajectories(r: RunResult, path: Path) -> Figure:
    """Write the trajectories figure to ``path``; returns the (closed) figure."""
    fig = trajectory_figure(r)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return fig


# ---------------------------------------------------------------------------------------
# errors


def panel_top(t: np.ndarray, curves: Sequence[np.ndarray], t_from: float, floor: float = 1.0,
              headroom: float = 1.25, slack: float = 2.0) -> float:
    """Upper y-limit of an error panel: ``headroom`` x the peak of the curves from ``t_from``
    on (the part of the run after convergence), at least ``floor``; the whole run's peak
    (x 1.08) if that is at most ``slack`` times more, so that clipping is worth it."""
    after = t >= t_from
    if not after.any():
        after = np.ones_like(t, dtype=bool)

    def peak(mask: np.ndarray) -> float:
        vals = [float(np.nanmax(c[mask])) for c in curves if np.isfinite(c[mask]).any()]
        return max(vals) if vals else 0.0

    top = max(floor, headroom * peak(after))
    full = peak(np.ones_like(t, dtype=bool))
    if full <= slack * top:
        top = max(top, 1.08 * full)
    return top


def mark_clipped(ax: Axes, t: np.ndarray, curves: Sequence[tuple[np.ndarray, str]], top: float
                 ) -> list[Artist]:
    """For each (curve, colour) that exceeds ``top``: a triangle at the top edge at the time of
    its peak and a note "peak 8.1 m at 0.3 s" in the curve's colour (next to each other, in the
    band above the rest of the data, right of where the clipped curves come back in)."""
    clipped = [(c, col) for c, col in curves if np.isfinite(c).any() and float(np.nanmax(c)) > top]
    if not clipped:
        return []
    clipped.sort(key=lambda cc: float(t[int(np.nanargmax(cc[0]))]))
    out: list[Artist] = []
    back = 0.0
    px_per_pt = ax.figure.dpi / 72.0
    last = -math.inf  # display x of the last triangle: the next one at least 8 points to its right
    for c, col in clipped:
        k = int(np.nanargmax(c))
        x = float(ax.transData.transform((t[k], top))[0])
        shift = max(0.0, last + 8.0 * px_per_pt - x)
        tr = offset_copy(ax.transData, fig=ax.figure, x=shift / px_per_pt, units="points")
        (tri,) = ax.plot([t[k]], [top], ls="none", marker="^", ms=7, mfc=col, mec="k", mew=0.5,
                         clip_on=False, zorder=10, gid=CLIP_GID, transform=tr)
        last = x + shift
        out.append(tri)
        later = np.flatnonzero((t > t[k]) & (c < 0.75 * top))
        back = max(back, float(t[later[0]]) if later.size else float(t[k]))
    anchor: Text | None = None
    for c, col in clipped:
        k = int(np.nanargmax(c))
        note = f"peak {float(c[k]):.1f} m at {float(t[k]):.1f} s"
        if anchor is None:
            txt = ax.annotate(note, (back, top), xytext=(4, -2), textcoords="offset points", ha="left", va="top",
                              fontsize=7, color=col, zorder=10, gid=CLIP_GID)
        else:
            txt = ax.annotate(note, (1.0, 1.0), xycoords=anchor, xytext=(8, 0), textcoords="offset points",
                              ha="left", va="top", fontsize=7, color=col, zorder=10, gid=CLIP_GID)
        anchor = txt
        out.append(txt)
    return out


def errors_figure(r: RunResult) -> Figure:
    """The errors figure of a run (not saved): one panel per follower."""
    rec, f = r.recorder, r.formation
    fol = [i for i in range(f.n) if i != f.root]
    n = max(len(fol), 1)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.2 + 1.35 * n), dpi=110, sharex=True, squeeze=False,
                             layout="constrained")
    dev = rec.deviation
    trk = np.where(rec.mode == int(Mode.WAITING), np.nan, rec.tracking_error)  # no target while waiting
    t = rec.t
    mc = r.scenario.metrics
    conv = r.metrics.get("convergence_time_s")
    t_from = conv if conv is not None else mc.settle_fallback_s
    dev_c, trk_c = "k", "#ff7f0e"
    any_clipped = False
    if t.size:
        axes[-1, 0].set_xlim(float(t[0]), float(t[-1]))
    for ax, i in zip(axes[:, 0], fol, strict=False):
        uid = str(f.ids[i])
        um = r.metrics["uav"][uid]
        for t0, t1 in um["avoidance_intervals"]:
            ax.axvspan(t0, t1, color=MODE_COLOURS[int(Mode.AVOIDANCE)], alpha=0.18, lw=0)
        for t0, t1 in um["maintenance_intervals"]:
            ax.axvspan(t0, t1, color=MODE_COLOURS[int(Mode.MAINTENANCE)], alpha=0.18, lw=0)
        ax.plot(t, dev[:, i], color=dev_c, lw=1.0)
        ax.plot(t, trk[:, i], color=trk_c, lw=0.8, ls="--")
        ax.axhline(mc.converged_m, color="0.4", lw=0.7, ls=":")
        if conv is not None:
            ax.axvline(conv, color="#9467bd", lw=0.8, ls="-.")
        top = panel_top(t, [dev[:, i], trk[:, i]], t_from, floor=2 * mc.converged_m)
        ax.set_ylim(0, top)
        any_clipped |= bool(mark_clipped(ax, t, [(dev[:, i], dev_c), (trk[:, i], trk_c)], top))
        ax.set_ylabel(f"UAV {uid} [m]", fontsize=8)
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=7)
    handles: list[Artist] = [
        Line2D([], [], color=dev_c, lw=1.0, label="formation deviation (from the nominal slot)"),
        Line2D([], [], color=trk_c, lw=0.8, ls="--", label="tracking error (from the target)"),
        Patch(color=MODE_COLOURS[int(Mode.AVOIDANCE)], alpha=0.3, label="avoidance mode"),
        Patch(color=MODE_COLOURS[int(Mode.MAINTENANCE)], alpha=0.3, label="maintenance mode"),
        Line2D([], [], color="0.4", lw=0.7, ls=":", label=f"convergence threshold {mc.converged_m:g} m"),
    ]
    if conv is not None:
        handles.append(Line2D([], [], color="#9467bd", lw=0.8, ls="-.", label=f"converged, t = {conv:.2f} s"))
    if any_clipped:
        handles.append(Line2D([], [], ls="none", marker="^", ms=7, mfc="w", mec="k", mew=0.5,
                              label="off-scale peak (value noted)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=7, frameon=False)
    axes[-1, 0].set_xlabel("t [s]")
    scale = (f"panels scaled to the run after convergence ({conv:.2f} s)" if conv is not None
             else f"never converged; panels scaled to the run after {mc.settle_fallback_s:g} s")
    fig.suptitle(f"{r.scenario.name} ({run_label(r)}): deviation per follower; {scale}",
                 fontsize=9)
    return fig


def _written(fig: Figure, path: Path) -> Figure:
    """Save ``fig`` to ``path`` and close it; returns it."""
    fig.savefig(path)
    plt.close(fig)
    return fig


def plot_errors(r: RunResult, path: Path) -> Figure:
    """Write the errors figure to ``path``; returns the (closed) figure."""
    return _written(errors_figure(r), path)


# ---------------------------------------------------------------------------------------
# clearance


def clearance_figure(r: RunResult) -> Figure:
    """Each UAV's signed clearance to the nearest obstacle over time (recorded at each
    tick, to the obstacles where they are then), with ``d_safe`` and the contact distance
    (the UAV radius); the axis is cut at a few times ``d_safe`` (not saved)."""
    rec, f = r.recorder, r.formation
    d_safe = float(r.scenario.avoidance.d_safe_m)
    radius = float(r.scenario.uav_radius_m)
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=110, layout="constrained")
    t = rec.t
    cl = np.where(np.isfinite(rec.clearance), rec.clearance, np.nan)
    handles: list[Artist] = []
    for i, uid in enumerate(f.ids):
        c, ls = path_style(i)
        k = int(np.nanargmin(cl[:, i])) if np.isfinite(cl[:, i]).any() else None
        label = f"UAV {uid}" + (" (leader)" if i == f.root else "")
        if k is not None:
            label += f": min {cl[k, i]:.2f} m at {t[k]:.1f} s"
        (line,) = ax.plot(t, cl[:, i], color=c, ls=ls, lw=1.6 if i == f.root else 1.1, label=label)
        handles.append(line)
        if k is not None:
            ax.plot([t[k]], [cl[k, i]], ls="none", marker="o", ms=4, mfc=c, mec="k", mew=0.5)
    ax.axhline(d_safe, color="k", ls=":", lw=0.9)
    ax.axhline(radius, color=MODE_COLOURS[int(Mode.AVOIDANCE)], ls="--", lw=0.9)
    ax.axhline(0.0, color="k", lw=0.6)
    handles.append(Line2D([], [], color="k", ls=":", lw=0.9, label=f"d_safe = {d_safe:g} m (Eq 18)"))
    handles.append(Line2D([], [], color=MODE_COLOURS[int(Mode.AVOIDANCE)], ls="--", lw=0.9,
                          label=f"contact: clearance < UAV radius {radius:g} m"))
    lo = float(np.nanmin(cl)) if np.isfinite(cl).any() else 0.0
    top = max(4.0 * d_safe, 2.0)
    ax.set_ylim(min(-0.5, lo - 0.5), top)
    near = np.flatnonzero((cl < top).any(axis=1))  # the part of the run near an obstacle
    if near.size:
        ax.set_xlim(max(float(t[0]), float(t[near[0]]) - 5.0), min(float(t[-1]), float(t[near[-1]]) + 5.0))
    elif t.size:
        ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("clearance to the nearest obstacle [m]")
    ax.grid(True, lw=0.3)
    m = r.metrics
    ax.set_title(f"{r.scenario.name} ({run_label(r)}): clearance per UAV "
                 f"(axes cut at {top:g} m, and round the time spent below it); obstacle contacts "
                 f"{m.get('obstacle_collisions')}",
                 fontsize=9)
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=7, frameon=False)
    return fig


def plot_clearance(r: RunResult, path: Path) -> Figure:
    """Write the clearance figure to ``path``; returns the (closed) figure."""
    return _written(clearance_figure(r), path)
