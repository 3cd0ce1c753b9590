"""Figures of an experiment's results.csv rows: formation-holding deviation and the
minimum inter-UAV distance before convergence vs delay and vs loss (median and spread
over seeds), a delay x loss heatmap, and deviation by layer depth.

Every figure says which grid keys it holds at their baseline (the smallest value,
``compensation = false``). A grid point without a value in any seed (the run never
converged, or had no formation-holding phase) is marked "n/a" near the bottom edge
(a hatched cell in the heatmap), never silently left out; a point with a value in only
some seeds gets a hollow marker.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.colors import Normalize, to_rgb  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from swarm.output.results import layer_column, layer_columns  # noqa: E402

DELAY, LOSS, MODEL, COMP, NOISE, FORM = ("faults.delay_ms", "faults.loss", "faults.loss_model",
                                         "faults.compensation", "faults.noise_pos_m", "formation")
HOLD_METRIC = "max_deviation_clear_m"  # per-UAV formation-holding peak, per layer in results rows
SPREAD, SAFETY = "init.spread_m", "safety.enabled"
SCENARIO_COLOURS = ("#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#17becf", "#e377c2", "#bcbd22", "#7f7f7f")
LINESTYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "D", "v", "P")
MISSING_GID = "missing-value"  # gid of the "n/a" marks of grid points without a value
PARTIAL_GID = "partial-value"  # gid of the hollow markers of points with a value in only some seeds
SERIES_METRICS = (("max_deviation_clear_m", "peak formation-holding deviation [m]"),
                  ("mean_deviation_clear_m", "mean formation-holding deviation [m]"),
                  ("min_interagent_distance_convergence_m", "min inter-UAV distance before convergence [m]"))
HOLDING = "formation holding: from 3 s after convergence, outside avoidance and maintenance and the 3 s after them"
NO_VALUE = "no value in any seed (never converged, or no formation-holding phase)"


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _short(key: str) -> str:
    return key.split(".")[-1]


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _baseline(rows: list[dict[str, Any]], grid: list[str], free: set[str],
              base: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows where every grid key not in ``free`` is at its baseline value."""
    return [r for r in rows if all(r.get(k) == base[k] for k in grid if k not in free)]


def _bases(rows: list[dict[str, Any]], grid: list[str]) -> dict[str, Any]:
    out = {}
    for k in grid:
        vals = [r[k] for r in rows if k in r]
        nums = [v for v in vals if isinstance(v, int | float) and not isinstance(v, bool)]
        out[k] = min(nums) if nums and len(nums) == len(vals) else (vals[0] if vals else None)
        if k == COMP and False in vals:
            out[k] = False
    return out


@dataclass
class Point:
    """One grid point of a curve: median, min and max over the seeds with a value."""

    x: float
    med: float
    lo: float
    hi: float
    n: int  # seeds with a value
    of: int  # seeds run


def _points(rows: list[dict[str, Any]], x: str | None, ycol: str | None, xval: float | None = None
            ) -> list[Point]:
    """Points of ``ycol`` per value of ``x`` (or all rows at ``xval``), sorted by x."""
    by: dict[float, list[float]] = defaultdict(list)
    for r in rows:
        xv = _num(r[x]) if x is not None else float(xval if xval is not None else 0.0)
        by[xv].append(_num(r.get(ycol)) if ycol is not None else float("nan"))
    out = []
    for xv in sorted(by):
        v = [y for y in by[xv] if np.isfinite(y)]
        if v:
            out.append(Point(xv, float(np.median(v)), float(np.min(v)), float(np.max(v)), len(v), len(by[xv])))
        else:
            out.append(Point(xv, float("nan"), float("nan"), float("nan"), 0, len(by[xv])))
    return out


NA_MARKER = r"$\mathrm{n/a}$"


def _mark_missing(ax: Axes, xs: Sequence[float], colour: Any) -> None:
    """"n/a" near the bottom edge at ``xs`` (data) in the curve's colour, for a curve
    without a value there (a text, not to be read as a data point), stacked above the
    "n/a" of other curves at the same x."""
    tr = ax.get_xaxis_transform()
    for x in xs:
        below = sum(1 for ln in ax.lines if ln.get_gid() == MISSING_GID
                    and any(abs(float(v) - x) < 1e-9 for v in ln.get_xdata()))
        ax.plot([x], [0.05 + 0.08 * below], ls="none", marker=NA_MARKER, ms=16, color=colour,
                transform=tr, clip_on=False, zorder=6, gid=MISSING_GID)


def _draw_points(ax: Axes, pts: list[Point], colour: Any, ls: str, marker: str, band: bool = True,
                 dx: float = 0.0, bars: bool = False) -> None:
    """A median curve with its min..max spread (band or error bars), hollow markers where
    only some seeds have a value, "n/a" where none has."""
    have = [p for p in pts if p.n]
    xs = np.array([p.x + dx for p in have])
    med = np.array([p.med for p in have])
    if have:
        ax.plot(xs, med, ls=ls, color=colour, lw=1.3, zorder=3)
        full = [i for i, p in enumerate(have) if p.n == p.of]
        part = [i for i, p in enumerate(have) if p.n < p.of]
        ax.plot(xs[full], med[full], ls="none", marker=marker, ms=5, color=colour, zorder=4)
        if part:
            ax.plot(xs[part], med[part], ls="none", marker=marker, ms=5, mfc="white", mec=colour, zorder=4,
                    gid=PARTIAL_GID)
        lo, hi = np.array([p.lo for p in have]), np.array([p.hi for p in have])
        if bars:
            ax.errorbar(xs, med, yerr=[med - lo, hi - med], fmt="none", ecolor=colour, elinewidth=0.9,
                        capsize=2, zorder=3)
        elif band:
            ax.fill_between(xs, lo, hi, color=colour, alpha=0.15, lw=0, zorder=2)
    _mark_missing(ax, [p.x + dx for p in pts if not p.n], colour)


def _finish(fig: Figure, path: Path, title: str, grid: list[str], base: dict[str, Any],
            free: set[str]) -> None:
    """Title the figure with the grid keys held at their baseline, save and close it."""
    fixed = ", ".join(f"{k}={_fmt(base[k])}" for k in grid if k not in free)
    fig.suptitle(title + (f"\nheld at baseline: {fixed}" if fixed else ""), fontsize=9)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


@dataclass
class Encoding:
    """How the split keys of a figure are drawn: the first key with several values by
    colour (if ``colour``), the next ones by line style and marker."""

    keys: list[str]
    values: dict[str, list[Any]]
    colour_key: str | None
    style_key: str | None
    marker_key: str | None

    @staticmethod
    def of(rows: list[dict[str, Any]], split: list[str], colour: bool) -> Encoding:
        values = {k: sorted({r.get(k) for r in rows}, key=lambda v: (str(type(v)), v)) for k in split}
        varied = [k for k in split if len(values[k]) > 1]
        if COMP in varied:  # compensation on/off reads best as solid/dashed
            varied.remove(COMP)
            varied.insert(1 if colour and varied else 0, COMP)
        ck = varied.pop(0) if colour and varied else None
        sk = varied.pop(0) if varied else None
        mk = varied.pop(0) if varied else None
        if varied:
            raise ValueError(f"too many varied keys to draw apart: {varied}")
        return Encoding(split, values, ck, sk, mk)

    def colour(self, key: dict[str, Any], cmap: str = "plasma") -> Any:
        if self.colour_key is None:
            return "k"
        vals = self.values[self.colour_key]
        i = vals.index(key[self.colour_key])
        return plt.get_cmap(cmap)(0.85 * i / max(1, len(vals) - 1))

    def linestyle(self, key: dict[str, Any]) -> str:
        if self.style_key is None:
            return "-"
        return LINESTYLES[self.values[self.style_key].index(key[self.style_key]) % len(LINESTYLES)]

    def marker(self, key: dict[str, Any]) -> str:
        if self.marker_key is None:
            return "o"
        return MARKERS[self.values[self.marker_key].index(key[self.marker_key]) % len(MARKERS)]

    def handles(self, colour_of: Any = None) -> list[Artist]:
        """Legend entries: one per value of each encoded key."""
        out: list[Artist] = []
        if self.colour_key is not None:
            for v in self.values[self.colour_key]:
                c = colour_of(v) if colour_of else self.colour({self.colour_key: v})
                out.append(Line2D([], [], color=c, lw=2.0, label=f"{_short(self.colour_key)} = {_fmt(v)}"))
        if self.style_key is not None:
            for v in self.values[self.style_key]:
                out.append(Line2D([], [], color="0.3", lw=1.3, ls=self.linestyle({self.style_key: v}),
                                  label=f"{_short(self.style_key)} = {_fmt(v)}"))
        if self.marker_key is not None:
            for v in self.values[self.marker_key]:
                out.append(Line2D([], [], color="0.3", ls="none", marker=self.marker({self.marker_key: v}),
                                  label=f"{_short(self.marker_key)} = {_fmt(v)}"))
        return out


def _status_handles(fig: Figure, spread: str) -> list[Artist]:
    """Legend entries for the spread, and for hollow markers and "n/a" marks if drawn."""
    gids = {ln.get_gid() for ax in fig.axes for ln in ax.lines}
    out: list[Artist] = [Patch(fc="0.5", alpha=0.3, label=spread) if spread.startswith("band") else
                         Line2D([], [], color="0.3", marker="|", ms=10, ls="none", label=spread)]
    if PARTIAL_GID in gids:
        out.append(Line2D([], [], color="0.3", ls="none", marker="o", mfc="white",
                          label="value in only some seeds (median of those)"))
    if MISSING_GID in gids:
        out.append(Line2D([], [], color="0.3", ls="none", marker=NA_MARKER, ms=16, label=NO_VALUE))
    return out


def series_figure(rows: list[dict[str, Any]], grid: list[str], x: str, split: list[str], xlabel: str,
                  scale: float = 1.0, metrics: Sequence[tuple[str, str]] = SERIES_METRICS
                  ) -> tuple[Figure, dict[str, Any]]:
    """Formation-holding deviation (peak, mean) and the minimum inter-UAV distance before
    convergence against grid key ``x``: colour by scenario, line style and marker by the
    ``split`` keys, the other grid keys at their baseline. Returns the figure and baselines."""
    base = _bases(rows, grid)
    sel = _baseline(rows, grid, {x, *split}, base)
    scenarios = sorted({r["scenario"] for r in sel})
    enc = Encoding.of(sel, split, colour=False)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4.5), dpi=110, layout="constrained")
    xs_all = sorted({_num(r[x]) for r in sel})
    for ax, (y, label) in zip(axes, metrics, strict=True):
        for si, scen in enumerate(scenarios):
            groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
            for r in sel:
                if r["scenario"] == scen:
                    groups[tuple(r.get(s) for s in split)].append(r)
            for key, rs in sorted(groups.items(), key=lambda kv: str(kv[0])):
                kd = dict(zip(split, key, strict=True))
                _draw_points(ax, _points(rs, x, y), SCENARIO_COLOURS[si % len(SCENARIO_COLOURS)],
                             enc.linestyle(kd), enc.marker(kd))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.set_xticks([v * scale for v in xs_all])
        ax.set_ylim(bottom=0.0)
        ax.grid(True, lw=0.3)
    handles: list[Artist] = [Line2D([], [], color=SCENARIO_COLOURS[i % len(SCENARIO_COLOURS)], lw=2.0, label=s)
                             for i, s in enumerate(scenarios)]
    handles += enc.handles()
    handles += _status_handles(fig, "band: min..max over seeds")
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5), fontsize=8, frameon=False)
    return fig, base


def _series_plot(rows: list[dict[str, Any]], grid: list[str], x: str, split: list[str],
                 path: Path, xlabel: str, scale: float = 1.0) -> None:
    fig, base = series_figure(rows, grid, x, split, xlabel, scale)
    _finish(fig, path, f"median over seeds; {HOLDING}", grid, base, {x, *split})


def _on(v: Any) -> bool:
    return v is True or str(v).lower() in ("true", "1")


def _safety_plot(rows: list[dict[str, Any]], grid: list[str], path: Path) -> None:
    fig, base = safety_figure(rows, grid)
    seeds = len({r.get("seed") for r in rows})
    _finish(fig, path, f"the safety filter from take-off clusters ({seeds} seeds per point)", grid, base,
            {SPREAD, SAFETY})


def safety_figure(rows: list[dict[str, Any]], grid: list[str],
                  d_min_m: float = 1.0) -> tuple[Figure, dict[str, Any]]:
    """The safety filter against the take-off spread (``swarm experiment safety``): the
    closest pair of the worst seed per scenario, the runs with a contact (bars, each
    labelled with its count of the runs), and the convergence time, filter off (solid)
    and on (dashed)."""
    base = _bases(rows, grid)
    sel = [r for r in _baseline(rows, grid, {SPREAD, SAFETY}, base) if _num(r.get(SPREAD)) == _num(r.get(SPREAD))]
    spreads = sorted({_num(r[SPREAD]) for r in sel})
    scenarios = sorted({r["scenario"] for r in sel})
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 4.2), dpi=110, layout="constrained")
    ax = axes[0]
    for c, scen in enumerate(scenarios):
        for on in (False, True):
            y = []
            for sp in spreads:
                v = [_num(r.get("min_interagent_distance_m")) for r in sel
                     if r["scenario"] == scen and _num(r[SPREAD]) == sp and _on(r[SAFETY]) == on]
                v = [x for x in v if np.isfinite(x)]
                y.append(min(v) if v else np.nan)
            # each scenario a little apart along x: the circles start as the straight
            # runs do, so their closest pairs (during convergence) often coincide
            xs = np.array(spreads) + (c - (len(scenarios) - 1) / 2) * 0.012 * (spreads[-1] - spreads[0] or 1.0)
            ax.plot(xs, y, color=SCENARIO_COLOURS[c % len(SCENARIO_COLOURS)],
                    ls="--" if on else "-", marker="s" if on else "o", ms=5, lw=1.6)
    ax.axhline(d_min_m, color="#d62728", lw=0.9, ls=":")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("initial spread around the slot [m]")
    ax.set_ylabel("closest pair over the run, worst seed [m]")
    ax.set_title("closest two UAVs come", fontsize=10)
    ax = axes[1]
    width = 0.38 * (spreads[1] - spreads[0] if len(spreads) > 1 else 1.0)
    for k, on in enumerate((False, True)):
        counts, totals = [], []
        for sp in spreads:
            rs = [r for r in sel if _num(r[SPREAD]) == sp and _on(r[SAFETY]) == on]
            counts.append(sum(1 for r in rs if _num(r.get("inter_uav_collisions")) > 0))
            totals.append(len(rs))
        x = np.array(spreads) + (k - 0.5) * width
        bars = ax.bar(x, counts, width=width * 0.95, color="#7f7f7f" if not on else "#2ca02c",
                      label="filter on" if on else "filter off")
        for b_, n_, t_ in zip(bars, counts, totals, strict=True):
            ax.text(b_.get_x() + b_.get_width() / 2, b_.get_height(), f"{n_}/{t_}", ha="center",
                    va="bottom", fontsize=8)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(0, max(1, ax.get_ylim()[1] * 1.15))
    ax.set_xticks(spreads)
    ax.set_xlabel("initial spread around the slot [m]")
    ax.set_ylabel("runs with a contact (a pair closer than d_min)")
    ax.set_title("contacts, all scenarios and seeds", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", frameon=False)
    ax = axes[2]
    for on in (False, True):
        med, lo, hi = [], [], []
        for sp in spreads:
            v = [_num(r.get("convergence_time_s")) for r in sel
                 if _num(r[SPREAD]) == sp and _on(r[SAFETY]) == on]
            v = [x for x in v if np.isfinite(x)]
            med.append(float(np.median(v)) if v else np.nan)
            lo.append(float(np.quantile(v, 0.25)) if v else np.nan)
            hi.append(float(np.quantile(v, 0.75)) if v else np.nan)
        col = "#2ca02c" if on else "#7f7f7f"
        ax.plot(spreads, med, color=col, ls="--" if on else "-", marker="s" if on else "o",
                label="filter on" if on else "filter off")
        ax.fill_between(spreads, lo, hi, color=col, alpha=0.25 if not on else 0.15, lw=0)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("initial spread around the slot [m]")
    ax.set_ylabel("convergence time [s]")
    ax.set_title("what it costs: median, band 25-75 %", fontsize=10)
    ax.legend(fontsize=8, loc="lower right", frameon=False)
    for a in axes:
        a.grid(alpha=0.3)
    handles: list[Artist] = [Line2D([], [], color=SCENARIO_COLOURS[c % len(SCENARIO_COLOURS)], lw=2, label=scen)
                             for c, scen in enumerate(scenarios)]
    handles += [Line2D([], [], color="k", ls="-", marker="o", label="filter off"),
                Line2D([], [], color="k", ls="--", marker="s", label="filter on"),
                Line2D([], [], color="#d62728", ls=":", label=f"d_min = {d_min_m:g} m (twice the body radius)")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    return fig, base


def _text_colour(rgba: Sequence[float]) -> str:
    r, g, b = to_rgb(tuple(rgba[:3]))
    return "k" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "w"


def heatmap_figure(rows: list[dict[str, Any]], grid: list[str]) -> tuple[Figure, dict[str, Any]]:
    """Median over seeds of the peak formation-holding deviation over delay x loss, one
    panel per scenario (and per compensation setting, if the grid has it), on one shared
    colour scale from 0; cells without a value are hatched and say why."""
    base = _bases(rows, grid)
    free = {DELAY, LOSS} | ({COMP} if COMP in grid else set())
    sel = _baseline(rows, grid, free, base)
    scenarios = sorted({r["scenario"] for r in sel})
    comps: list[Any] = sorted({r.get(COMP) for r in sel}, key=str) if COMP in grid else [None]
    delays = sorted({_num(r[DELAY]) for r in sel})
    losses = sorted({_num(r[LOSS]) for r in sel})
    Z: dict[tuple[Any, str], np.ndarray] = {}
    why: dict[tuple[Any, str], list[list[str]]] = {}
    for comp in comps:
        for scen in scenarios:
            z = np.full((len(losses), len(delays)), np.nan)
            w = [["" for _ in delays] for _ in losses]
            for i, lo in enumerate(losses):
                for j, de in enumerate(delays):
                    rs = [r for r in sel if r["scenario"] == scen and _num(r[DELAY]) == de
                          and _num(r[LOSS]) == lo and (comp is None or r.get(COMP) == comp)]
                    v = [x for x in (_num(r.get(HOLD_METRIC)) for r in rs) if np.isfinite(x)]
                    if v:
                        z[i, j] = float(np.median(v))
                    elif rs:
                        never = all(r.get("convergence_time_s") in (None, "") for r in rs)
                        w[i][j] = "never\nconverged" if never else "no holding\nphase"
                    else:
                        w[i][j] = "not run"
            Z[(comp, scen)], why[(comp, scen)] = z, w
    finite = [z[np.isfinite(z)] for z in Z.values()]
    vmax = max((float(f.max()) for f in finite if f.size), default=1.0)
    norm = Normalize(0.0, vmax if vmax > 0 else 1.0)
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(len(comps), len(scenarios), figsize=(3.6 * len(scenarios) + 1.2, 3.2 * len(comps)),
                             dpi=110, squeeze=False, layout="constrained")
    im = None
    for a, comp in enumerate(comps):
        for b, scen in enumerate(scenarios):
            ax = axes[a, b]
            z, w = Z[(comp, scen)], why[(comp, scen)]
            im = ax.imshow(z, origin="lower", aspect="auto", cmap=cmap, norm=norm)
            for i in range(len(losses)):
                for j in range(len(delays)):
                    if np.isfinite(z[i, j]):
                        ax.text(j, i, f"{z[i, j]:.2f}", ha="center", va="center", fontsize=7,
                                color=_text_colour(cmap(norm(z[i, j]))))
                    else:
                        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fc="0.92", ec="0.5", hatch="///",
                                               lw=0.0, gid=MISSING_GID))
                        ax.text(j, i, w[i][j], ha="center", va="center", fontsize=6.5, color="k",
                                bbox={"fc": "0.92", "ec": "none", "pad": 1.0})
            ax.set_xticks(range(len(delays)), [f"{d:g}" for d in delays])
            ax.set_yticks(range(len(losses)), [f"{x:g}" for x in losses])
            ax.set_xlabel("delay [ms]")
            ax.set_ylabel("loss probability per message")
            ax.set_title(scen + (f", compensation = {comp}" if comp is not None else ""), fontsize=9)
    if im is not None:
        fig.colorbar(im, ax=axes, label="peak formation-holding deviation [m]\n(median over seeds)", shrink=0.9)
    return fig, base


def _heatmap(rows: list[dict[str, Any]], grid: list[str], path: Path) -> None:
    fig, base = heatmap_figure(rows, grid)
    free = {DELAY, LOSS} | ({COMP} if COMP in grid else set())
    _finish(fig, path, f"median over seeds of the peak formation-holding deviation, one colour scale for all "
            f"panels\n{HOLDING}", grid, base, free)


def _depth(r: dict[str, Any]) -> int:
    """Deepest layer of a row's formation (from either per-layer metric: a layer without a
    formation-holding phase has no max_deviation_clear column)."""
    return max([0, *layer_columns(r, "max_deviation_m"), *layer_columns(r, HOLD_METRIC)])


LAYER_SPLIT = (NOISE, DELAY, COMP)  # drawn apart first in the layer figure (link quality)


def _layer_split(rows: list[dict[str, Any]], grid: list[str]) -> list[str]:
    """The grid keys the layer figure draws apart: the varied ones, link quality first, at
    most three (colour, line style, marker); the others are held at their baseline."""
    keys = sorted((k for k in grid if k != FORM),
                  key=lambda k: LAYER_SPLIT.index(k) if k in LAYER_SPLIT else len(LAYER_SPLIT))
    return [k for k in keys if len({r.get(k) for r in rows}) > 1][:3]


def layer_figure(rows: list[dict[str, Any]], grid: list[str]) -> Figure:
    """Per layer depth, the peak over the layer's UAVs of each UAV's formation-holding
    deviation (columns ``max_deviation_clear_layer{L}_m``) in the deepest formation of the
    grid: one panel per scenario, median over seeds with min..max bars. At most three
    varied grid keys are drawn apart (link quality first); the others are held at their
    baseline (said in the title)."""
    split = _layer_split(rows, grid)
    base = _bases(rows, grid)
    rows = _baseline(rows, grid, {FORM, *split}, base)
    held = ", ".join(f"{k}={_fmt(base[k])}" for k in grid if k != FORM and k not in split
                     and len({r.get(k) for r in rows}) <= 1 and base[k] is not None)
    scenarios = sorted({r["scenario"] for r in rows})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(7.5 * len(scenarios) if len(scenarios) > 1 else 8, 5),
                             dpi=110, squeeze=False, layout="constrained", sharey=True)
    enc = Encoding.of(rows, split, colour=True)
    positive = True
    forms: set[str] = set()
    for ax, scen in zip(axes[0], scenarios, strict=True):
        groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
        for r in rows:
            if r["scenario"] == scen:
                groups[tuple(r.get(k) for k in split)].append(r)
        ordered = sorted(groups.items(), key=lambda kv: str(kv[0]))
        width = min(0.6 / max(1, len(ordered)), 0.12)
        depth = max((_depth(r) for r in rows if r["scenario"] == scen), default=0)
        for g, (key, rs) in enumerate(ordered):
            if FORM in grid:
                deepest = max(rs, key=_depth).get(FORM)
                rs = [r for r in rs if r.get(FORM) == deepest]
                forms.add(str(deepest))
            layers = range(1, (max((_depth(r) for r in rs), default=0) or depth) + 1)
            pts = [_points(rs, None, layer_column(HOLD_METRIC, L), xval=float(L))[0] for L in layers]
            kd = dict(zip(split, key, strict=True))
            dx = (g - (len(ordered) - 1) / 2) * width
            _draw_points(ax, pts, enc.colour(kd), enc.linestyle(kd), enc.marker(kd), dx=dx, bars=True)
            positive &= all(p.lo > 0 for p in pts if p.n)
        ax.set_xticks(range(1, depth + 1))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # integer layer depths only
        ax.set_xlabel("layer depth (hops from the root)")
        ax.set_title(scen, fontsize=9)
        ax.grid(True, lw=0.3)
    if positive:
        axes[0, 0].set_yscale("log")
    axes[0, 0].set_ylabel("peak formation-holding deviation\nover the layer's UAVs [m]"
                          + (" (log scale)" if positive else ""))
    handles = enc.handles() + _status_handles(fig, "bar: min..max over seeds")
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4), fontsize=8, frameon=False)
    form = (f"formation {', '.join(sorted(forms))}, the deepest of the grid" if forms
            else "the scenario's formation")
    fig.suptitle(f"error accumulation over layers ({form}): median over seeds\n{HOLDING}"
                 + (f"\nheld at baseline: {held}" if held else ""), fontsize=9)
    return fig


def _layers(rows: list[dict[str, Any]], grid: list[str], path: Path) -> None:
    fig = layer_figure(rows, grid)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


def has_layers(rows: list[dict[str, Any]]) -> bool:
    """True if some row's formation has two or more layers."""
    return any(_depth(r) >= 2 for r in rows)


def plot_experiment(rows: list[dict[str, Any]], grid: list[str], out: Path) -> list[Path]:
    made = []
    if DELAY in grid:
        split = [k for k in (COMP,) if k in grid]
        p = out / "deviation_vs_delay.png"
        _series_plot(rows, grid, DELAY, split, p, "delay [ms]")
        made.append(p)
    if LOSS in grid:
        split = [k for k in (MODEL, COMP) if k in grid]
        p = out / "deviation_vs_loss.png"
        _series_plot(rows, grid, LOSS, split, p, "loss probability per message")
        made.append(p)
    if DELAY in grid and LOSS in grid:
        p = out / "heatmap_delay_loss.png"
        _heatmap(rows, grid, p)
        made.append(p)
    if SPREAD in grid and SAFETY in grid:
        p = out / "safety_vs_spread.png"
        _safety_plot(rows, grid, p)
        made.append(p)
    if has_layers(rows):
        p = out / "deviation_by_layer.png"
        _layers(rows, grid, p)
        made.append(p)
    return made
