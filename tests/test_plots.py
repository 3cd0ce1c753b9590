"""Figures: snapshot instants apart along the path, labels that do not overlap, path
colours apart from the mode colours, a complete legend outside the data, clipped error
curves marked with their peak, and experiment figures that read the formation-holding
columns, tick integer layers and mark grid points without a value."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.text import Annotation

from swarm.core.config import load_scenario
from swarm.core.enums import Mode
from swarm.engines.inproc import run_inprocess
from swarm.output import experiment_plots as ep
from swarm.output import plots
from swarm.output.results import layer_column
from world.result import RunResult


@pytest.fixture(scope="module")
def v_run() -> RunResult:
    return run_inprocess(load_scenario("v-straight", ["duration_s=20.0"]))


@pytest.fixture(scope="module")
def hex_run() -> RunResult:
    return run_inprocess(load_scenario("hex-straight", ["duration_s=20.0"]))


def leader_xy(r: RunResult) -> np.ndarray:
    rec, root = r.recorder, r.formation.root
    return np.stack([rec.x[:, root], rec.y[:, root]], -1)


def time_labels(ax: Axes) -> list[Annotation]:
    return [c for c in ax.get_children() if isinstance(c, Annotation) and c.get_text().startswith("t=")]


# --- snapshot instants -------------------------------------------------------------------


def assert_apart(xy: np.ndarray, ticks: list[int], keep: set[int], sep: float) -> None:
    s = plots.arc_length(xy)
    for a, b in itertools.combinations(ticks, 2):
        if a in keep and b in keep:
            continue  # both always kept, whatever their distance
        assert abs(s[a] - s[b]) >= sep - 1e-9, (a, b)
        assert math.dist(xy[a], xy[b]) >= sep - 1e-9, (a, b)


def test_snapshots_apart_on_a_straight_path_keep_the_first_avoidance() -> None:
    K = 1001
    xy = np.stack([np.linspace(0.0, 100.0, K), np.zeros(K)], -1)
    mode = np.full((K, 3), int(Mode.TRACKING))
    mode[240:261, 1] = int(Mode.AVOIDANCE)  # avoidance from 24 m; its middle (25 m) is too close
    ticks = plots.snapshot_ticks(xy, mode, count=5)
    sep = 100.0 / 6
    assert {0, K - 1, 240} <= set(ticks)
    assert 250 not in ticks
    assert len(ticks) == 5
    assert_apart(xy, ticks, {0, K - 1, 240}, sep)


def test_snapshots_apart_in_the_plane_on_a_closed_circle() -> None:
    K = 2000
    a = np.linspace(0.0, 2 * math.pi, K)
    xy = np.stack([30 * np.cos(a), 30 * np.sin(a)], -1)  # ends where it starts
    mode = np.full((K, 2), int(Mode.TRACKING))
    ticks = plots.snapshot_ticks(xy, mode, count=5)
    sep = plots.arc_length(xy)[-1] / 6
    assert len(ticks) >= 3
    assert_apart(xy, ticks, {0, K - 1}, sep)


def test_run_snapshots_apart(v_run: RunResult) -> None:
    xy = leader_xy(v_run)
    avoid = np.flatnonzero((v_run.recorder.mode == int(Mode.AVOIDANCE)).any(axis=1))
    assert avoid.size, "v-straight must avoid within 20 s for this test"
    ticks = plots.snapshot_ticks(xy, v_run.recorder.mode)
    assert int(avoid[0]) in ticks
    keep = {0, len(xy) - 1, int(avoid[0])}
    assert_apart(xy, ticks, keep, plots.arc_length(xy)[-1] / 6)


# --- trajectories figure -------------------------------------------------------------------


@pytest.fixture(scope="module")
def v_traj(v_run: RunResult) -> Figure:
    return plots.trajectory_figure(v_run)


@pytest.fixture(scope="module")
def hex_traj(hex_run: RunResult) -> Figure:
    return plots.trajectory_figure(hex_run)


@pytest.mark.parametrize("name", ["v_traj", "hex_traj"])
def test_time_labels_do_not_overlap(name: str, request: pytest.FixtureRequest) -> None:
    fig: Figure = request.getfixturevalue(name)
    ax = fig.axes[0]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    labels = time_labels(ax)
    assert len(labels) >= 3
    boxes = [plots.text_extent(a, renderer) for a in labels]
    for (i, a), (j, b) in itertools.combinations(enumerate(boxes), 2):
        assert not a.overlaps(b), (labels[i].get_text(), labels[j].get_text())
    frame = ax.get_window_extent(renderer)
    for b in boxes:
        assert frame.x0 <= b.x0 and b.x1 <= frame.x1 and frame.y0 <= b.y0 and b.y1 <= frame.y1


def test_path_colours_are_not_mode_colours(v_traj: Figure) -> None:
    paths = [ln for ln in v_traj.axes[0].lines if ln.get_label().startswith("UAV ")]
    assert len(paths) == 5
    colours = [str(ln.get_color()) for ln in paths] + list(plots.PATH_COLOURS)
    for c in colours:
        assert plots.saturation(c) >= 0.35, c  # no grey
        for m in plots.MODE_COLOURS.values():
            assert plots.colour_distance(c, m) >= 0.25, (c, m)


def test_legend_is_complete_and_outside_the_data(v_traj: Figure) -> None:
    ax = v_traj.axes[0]
    leg = ax.get_legend()
    assert leg is not None
    texts = [t.get_text() for t in leg.get_texts()]
    for want in ("start pose", "leader-follower link", "d_safe margin", "heading", "nominal slot", "obstacle",
                 "mode: avoidance"):
        assert any(want in t for t in texts), (want, texts)
    v_traj.canvas.draw()
    renderer = v_traj.canvas.get_renderer()  # type: ignore[attr-defined]
    assert not leg.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))


def test_rect_obstacle_gets_a_d_safe_outline(v_run: RunResult, v_traj: Figure) -> None:
    d = v_run.scenario.avoidance.d_safe_m
    ring = plots.offset_polygon(np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]), d)
    dist = np.hypot(np.maximum(np.abs(ring[:, 0]) - 1.0, 0.0), np.maximum(np.abs(ring[:, 1]) - 1.0, 0.0))
    assert np.allclose(dist, d)
    dotted = [p for p in v_traj.axes[0].patches if p.get_gid() == plots.MARGIN_GID]
    assert len(dotted) == len(v_run.obstacles) == 1
    assert dotted[0].get_linestyle() == ":" and not dotted[0].get_fill()
    outline = dotted[0].get_xy()
    cx, cy = v_run.obstacles[0]["center"]
    hx, hy = (0.5 * s for s in v_run.obstacles[0]["size"])
    gap = np.hypot(np.maximum(np.abs(outline[:, 0] - cx) - hx, 0.0), np.maximum(np.abs(outline[:, 1] - cy) - hy, 0.0))
    assert np.allclose(gap, d)


def test_axes_have_the_data_aspect_and_the_png_no_wide_margins(v_run: RunResult, tmp_path: Path) -> None:
    fig = plots.plot_trajectories(v_run, tmp_path / "t.png")
    ax = fig.axes[0]
    bb = ax.get_position()
    w_in, h_in = fig.get_size_inches()
    box = (bb.height * h_in) / (bb.width * w_in)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert box == pytest.approx((y1 - y0) / (x1 - x0), rel=0.02)
    img = mpimg.imread(tmp_path / "t.png")[..., :3]
    blank = (img > 0.99).all(axis=(1, 2))
    top = int(np.argmax(~blank))
    bottom = int(np.argmax(~blank[::-1]))
    assert top + bottom < 0.05 * len(blank)


# --- errors figure -------------------------------------------------------------------------


def test_panel_top_ignores_the_start_transient() -> None:
    t = np.linspace(0.0, 20.0, 1001)
    c = np.where(t < 1.0, 8.0, 0.2)
    assert plots.panel_top(t, [c], t_from=2.0) == pytest.approx(1.0)  # floor, not 8 m
    small = np.where(t < 1.0, 1.6, 0.2)  # not worth clipping: at most 2x the scale
    assert plots.panel_top(t, [small], t_from=2.0) >= 1.6


@pytest.fixture(scope="module")
def hex_err(hex_run: RunResult) -> Figure:
    return plots.errors_figure(hex_run)


def test_clipped_curves_are_marked_with_their_peak(hex_run: RunResult, hex_err: Figure) -> None:
    rec, f = hex_run.recorder, hex_run.formation
    fol = [i for i in range(f.n) if i != f.root]
    panels = hex_err.axes[: len(fol)]
    n_clipped = 0
    for ax, i in zip(panels, fol, strict=True):
        top = ax.get_ylim()[1]
        marks = [ln for ln in ax.lines if ln.get_gid() == plots.CLIP_GID]
        notes = [c.get_text() for c in ax.get_children() if isinstance(c, Annotation)
                 and c.get_gid() == plots.CLIP_GID]
        trk = np.where(rec.mode[:, i] == int(Mode.WAITING), np.nan, rec.tracking_error[:, i])
        clipped = [c for c in (rec.deviation[:, i], trk) if np.nanmax(c) > top]
        assert len(marks) == len(notes) == len(clipped)
        for c in clipped:
            k = int(np.nanargmax(c))
            assert f"peak {c[k]:.1f} m at {rec.t[k]:.1f} s" in notes
        for m in marks:
            assert m.get_ydata()[0] == pytest.approx(top)  # on the top edge
        n_clipped += bool(clipped)
    assert n_clipped >= 1  # the start transient is clipped somewhere
    legend = hex_err.legends[0]
    assert any("off-scale peak" in t.get_text() for t in legend.get_texts())


def test_error_panels_scaled_after_convergence(hex_run: RunResult, hex_err: Figure) -> None:
    rec, f = hex_run.recorder, hex_run.formation
    conv = hex_run.metrics["convergence_time_s"]
    assert conv is not None
    after = rec.t >= conv
    fol = [i for i in range(f.n) if i != f.root]
    for ax, i in zip(hex_err.axes[: len(fol)], fol, strict=True):
        assert ax.get_ylim()[1] >= rec.deviation[after, i].max()  # nothing after convergence is cut


def test_public_plot_functions_write_pngs(v_run: RunResult, tmp_path: Path) -> None:
    plots.plot_trajectories(v_run, tmp_path / "trajectories.png")
    plots.plot_errors(v_run, tmp_path / "errors.png")
    for name in ("trajectories.png", "errors.png"):
        assert (tmp_path / name).stat().st_size > 10_000


# --- experiment figures --------------------------------------------------------------------


def layer_rows() -> list[dict[str, Any]]:
    """Two-layer rows in which the all-after-convergence peak (with avoidance offsets)
    would put layer 1 above layer 2, and the formation-holding peak does not."""
    rows = []
    for delay in (0.0, 200.0):
        for seed in (1, 2, 3):
            rows.append({"scenario": "s", "seed": seed, ep.DELAY: delay,
                         layer_column("max_deviation_m", 1): 5.0, layer_column("max_deviation_m", 2): 2.0,
                         layer_column("max_deviation_clear_m", 1): 0.01 * seed + delay / 1e3,
                         layer_column("max_deviation_clear_m", 2): 0.1 * seed + delay / 1e3})
    return rows


def test_layer_plot_reads_the_formation_holding_columns_with_integer_ticks() -> None:
    rows = layer_rows()
    fig = ep.layer_figure(rows, [ep.DELAY])
    ax = fig.axes[0]
    ticks = ax.get_xticks()
    lo, hi = ax.get_xlim()
    shown = [x for x in ticks if lo <= x <= hi]
    assert shown and all(float(x).is_integer() for x in shown)
    assert "formation-holding" in ax.get_ylabel()
    medians = set()
    for ln in ax.lines:
        if ln.get_linestyle() != "None" and len(ln.get_xdata()) == 2:
            medians.update(round(float(y), 6) for y in ln.get_ydata())
    want = {round(float(np.median([r[layer_column("max_deviation_clear_m", L)] for r in rows
                                   if r[ep.DELAY] == d])), 6) for d in (0.0, 200.0) for L in (1, 2)}
    assert medians == want  # the clear columns, not the 5.0 / 2.0 of max_deviation_layer*
    assert 5.0 not in medians and 2.0 not in medians


def grid_rows() -> list[dict[str, Any]]:
    rows = []
    for scen, delay, loss, comp, seed in itertools.product(("a", "b"), (0.0, 100.0, 300.0), (0.0, 0.3),
                                                           (False, True), (1, 2)):
        dead = scen == "a" and delay == 300.0 and not comp  # never converged: no holding values
        v = None if dead else 0.05 + delay / 300 * (0.0 if comp else 1.0) + loss * 0.1 + 0.01 * seed
        rows.append({"scenario": scen, "seed": seed, ep.DELAY: delay, ep.LOSS: loss, ep.COMP: comp,
                     "convergence_time_s": None if dead else 3.0, "max_deviation_clear_m": v,
                     "mean_deviation_clear_m": None if v is None else v / 2,
                     "min_interagent_distance_convergence_m": 5.0 - delay / 300,
                     "max_deviation_m": 1.0, layer_column("max_deviation_m", 1): 1.0,
                     layer_column("max_deviation_m", 2): 1.0})
        if v is not None:
            rows[-1][layer_column("max_deviation_clear_m", 1)] = v / 2
            rows[-1][layer_column("max_deviation_clear_m", 2)] = v
    return rows


GRID = [ep.DELAY, ep.LOSS, ep.COMP]


def test_series_marks_points_without_a_value_and_starts_at_zero() -> None:
    fig, _ = ep.series_figure(grid_rows(), GRID, ep.DELAY, [ep.COMP], "delay [ms]")
    ax = fig.axes[0]
    na = [ln for ln in ax.lines if ln.get_gid() == ep.MISSING_GID]
    assert len(na) == 1 and list(na[0].get_xdata()) == [300.0]
    for a in fig.axes[:3]:
        assert a.get_ylim()[0] == 0.0
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("compensation = True" in t for t in texts) and any("no value" in t for t in texts)


def test_heatmap_shares_one_scale_and_hatches_missing_cells() -> None:
    fig, _ = ep.heatmap_figure(grid_rows(), GRID)
    images = [im for ax in fig.axes for im in ax.get_images()]
    assert len(images) == 4  # 2 scenarios x compensation off/on
    assert len({(im.norm.vmin, im.norm.vmax) for im in images}) == 1
    assert images[0].norm.vmin == 0.0
    hatched = [p for ax in fig.axes for p in ax.patches if isinstance(p, Rectangle) and p.get_gid() == ep.MISSING_GID]
    assert len(hatched) == 2  # scenario a, delay 300, no compensation, both losses
    labels = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert labels.count("never\nconverged") == 2


def test_plot_experiment_writes_every_figure(tmp_path: Path) -> None:
    made = ep.plot_experiment(grid_rows(), GRID, tmp_path)
    names = sorted(p.name for p in made)
    assert names == ["deviation_by_layer.png", "deviation_vs_delay.png", "deviation_vs_loss.png",
                     "heatmap_delay_loss.png"]
    for p in made:
        assert p.stat().st_size > 10_000


def safety_rows() -> list[dict[str, Any]]:
    """Two scenarios x spreads 5, 10 x filter off/on x seeds 1, 2: off at 10 m, seed 2 of
    scenario a comes to 0.2 m (a contact); on, every pair keeps 1.2 m or more."""
    rows = []
    for scen, sp, on, seed in itertools.product(("a", "b"), (5.0, 10.0), (False, True), (1, 2)):
        d = 1.2 + seed * 0.1 + (0.5 if scen == "b" else 0.0)
        contact = not on and sp == 10.0 and seed == 2 and scen == "a"
        rows.append({"scenario": scen, "seed": seed, ep.SPREAD: sp, ep.SAFETY: on,
                     "min_interagent_distance_m": 0.2 if contact else d,
                     "inter_uav_collisions": 1 if contact else 0,
                     "convergence_time_s": 3.0 + sp / 10 + (0.1 if on else 0.0)})
    return rows


def test_safety_figure_worst_seed_contacts_and_cost() -> None:
    fig, _ = ep.safety_figure(safety_rows(), [ep.SPREAD, ep.SAFETY])
    closest, contacts, cost = fig.axes[:3]
    # the closest pair of the worst seed: scenario a off (solid, first line) reaches 0.2 m at 10 m
    lines = [ln for ln in closest.lines if ln.get_marker() in ("o", "s")]
    assert len(lines) == 4
    assert list(lines[0].get_ydata()) == pytest.approx([1.3, 0.2])
    assert list(lines[1].get_ydata()) == pytest.approx([1.3, 1.3])
    assert any(ln.get_linestyle() == ":" and ln.get_ydata()[0] == 1.0 for ln in closest.lines)
    heights = [round(p.get_height()) for p in contacts.patches if isinstance(p, Rectangle)]
    assert heights == [0, 1, 0, 0]  # off at 5 and 10 m, then on
    assert sorted(t.get_text() for t in contacts.texts) == ["0/4", "0/4", "0/4", "1/4"]
    assert cost.get_ylim()[0] == 0.0
    plt.close(fig)


def test_layer_plot_marks_layers_without_a_value() -> None:
    fig = ep.layer_figure(grid_rows(), GRID)
    na = [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == ep.MISSING_GID]
    # scenario a, delay 300, no compensation, 2 losses: 2 curves without any value, 2 layers each
    assert sum(len(ln.get_xdata()) for ln in na) == 4
    assert isinstance(na[0], Line2D)


def test_layer_plot_of_a_sweep_with_four_varied_keys_holds_the_rest_at_baseline() -> None:
    """The delay-loss sweep varies delay, loss, loss model and compensation over scenarios
    with two layers: the layer figure draws three apart and holds the fourth."""
    grid = ["faults.delay_ms", "faults.loss", "faults.loss_model", "faults.compensation"]
    rows = []
    for d, loss, model, comp, seed in itertools.product([0.0, 100.0], [0.0, 0.1], ["bernoulli", "gilbert-elliott"],
                                                        [False, True], [1, 2]):
        rows.append({"scenario": "v-straight", "seed": seed, "faults.delay_ms": d, "faults.loss": loss,
                     "faults.loss_model": model, "faults.compensation": comp,
                     "max_deviation_clear_layer1_m": 0.1 + d / 1000, "max_deviation_clear_layer2_m": 0.2 + d / 500,
                     "max_deviation_layer1_m": 1.0, "max_deviation_layer2_m": 2.0})
    fig = ep.layer_figure(rows, grid)
    assert "held at baseline: faults.loss_model=bernoulli" in fig._suptitle.get_text()
    plt.close(fig)


def test_moving_obstacle_is_drawn_where_it_is_at_each_snapshot(tmp_path: Path) -> None:
    from swarm.core.obstacles import ObstacleMotion

    r = run_inprocess(load_scenario("crossing", ["duration_s=40.0"]))
    fig = plots.trajectory_figure(r)
    ax = fig.axes[0]
    outlines = [p for p in ax.patches if p.get_gid() == plots.MOVING_GID]
    labels = [a.get_text() for a in ax.texts if a.get_text().startswith("obstacle, t=")]
    assert len(outlines) == len(labels) >= 5
    motion = ObstacleMotion.from_dicts(r.obstacles)
    for patch, label in zip(outlines, labels, strict=True):
        t = float(label.split("t=")[1].split()[0])
        want = motion.at(t).outline(0)
        got = patch.get_xy()[: len(want)]
        np.testing.assert_allclose(got, want, atol=1.5 * 0.05 + 1e-9)  # the label rounds t to 0.1 s
    assert any(ln.get_gid() == plots.TRACK_GID for ln in ax.lines)
    assert [ln.get_gid() for ln in ax.patches if ln.get_gid() == plots.MARGIN_GID] == []  # static only
    plt.close(fig)
    png = tmp_path / "c.png"
    plots.plot_clearance(r, png)
    assert mpimg.imread(png).shape[0] > 300
    cf = plots.clearance_figure(r)
    cax = cf.axes[0]
    assert cax.get_ylabel() == "clearance to the nearest obstacle [m]" and cax.get_xlabel() == "t [s]"
    assert cax.get_ylim()[0] < 0.0 < 3.0 < cax.get_ylim()[1]
    plt.close(cf)
