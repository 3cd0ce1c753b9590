"""Polygons and moving obstacles (beyond the paper, its future work): clearance against
hand-computed values and a brute-force point-to-segment distance, the avoidance extent
against brute-force sampling, the motion at hand-computed times, and the scenario keys
refused with one line naming the key."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from swarm.cli import main
from swarm.core.agent.avoidance import SCALAR_PAIRS, Avoidance, ObstacleGeometry, _rect_extent
from swarm.core.config import load_scenario
from swarm.core.obstacles import (
    ObstacleMotion,
    ObstacleSet,
    path_at,
    polygon_problem,
)
from swarm.engines.inproc import run_inprocess

SQUARE = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]


def poly(vertices: list[list[float]], center: tuple[float, float] = (0.0, 0.0), angle: float = 0.0,
         **motion: object) -> dict[str, object]:
    return {"shape": "polygon", "center": list(center), "vertices": vertices, "angle_rad": angle,
            **motion}


# ------------------------------------------------------------------ clearance, by hand
def test_polygon_clearance_by_hand() -> None:
    obs = ObstacleSet.from_dicts([poly(SQUARE), poly([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]],
                                                     center=(10.0, 0.0))])
    p = np.array([[1.0, 1.0],    # centre of the square: 1 m inside
                  [3.0, 1.0],    # 1 m right of its right edge
                  [3.0, 3.0],    # sqrt 2 from its corner (2, 2)
                  [0.5, 1.0],    # 0.5 m inside, nearest the left edge
                  [12.0, 1.5],   # on the hypotenuse of the 3-4-5 triangle
                  [14.0, 3.0]])  # beyond it: distance 12/5 from the line 3x + 4y = 12
    c = obs.clearance(p)
    np.testing.assert_allclose(c[:, 0], [-1.0, 1.0, math.sqrt(2.0), -0.5, 10.0, math.hypot(12.0, 1.0)],
                               atol=1e-12)
    np.testing.assert_allclose(c[4:, 1], [0.0, 12.0 / 5.0], atol=1e-12)
    assert c[0, 1] == pytest.approx(9.0)


def test_polygon_is_rotated_about_its_centre_and_kept_counter_clockwise() -> None:
    # the square clockwise, relative to its centre (5, 5), turned a quarter: the same square
    obs = ObstacleSet.from_dicts([poly([[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]],
                                       center=(5.0, 5.0), angle=math.pi / 2)])
    v = obs.outline(0)
    area2 = sum(v[i - 1, 0] * v[i, 1] - v[i, 0] * v[i - 1, 1] for i in range(len(v)))
    assert area2 == pytest.approx(8.0)  # counter-clockwise, 2 x 2
    np.testing.assert_allclose(obs.clearance(np.array([[5.0, 5.0], [8.0, 5.0]]))[:, 0], [-1.0, 2.0],
                               atol=1e-12)
    assert obs.bound_radius()[0] == pytest.approx(math.sqrt(2.0))


def test_rect_and_the_polygon_of_its_corners_agree() -> None:
    """A rect is a 4-vertex polygon: the same clearance, and the same avoidance extent bit for
    bit (the corners of an unrotated rect are the same floats both ways)."""
    rect = {"shape": "rect", "center": [40.0, -22.0], "size": [16.0, 20.0], "angle_rad": 0.0}
    as_poly = poly([[8.0, 10.0], [-8.0, 10.0], [-8.0, -10.0], [8.0, -10.0]], center=(40.0, -22.0))
    a, b = ObstacleSet.from_dicts([rect]), ObstacleSet.from_dicts([as_poly])
    np.testing.assert_array_equal(a.vertices(), b.vertices())
    p = np.random.default_rng(0).uniform(-10.0, 80.0, (500, 2))
    np.testing.assert_allclose(a.clearance(p), b.clearance(p), atol=1e-12)
    ga, gb = ObstacleGeometry(a), ObstacleGeometry(b)
    assert ga.items[0][1:3] == gb.items[0][1:3] and ga.items[0][4] == gb.items[0][4]
    for attr in ("r_x", "r_y"):
        np.testing.assert_array_equal(getattr(ga, attr), getattr(gb, attr))


# ------------------------------------------------------------------ clearance, property
def hull(points: np.ndarray) -> list[list[float]]:
    """Convex hull, counter-clockwise, no three vertices on a line (monotone chain)."""
    pts = sorted(set(map(tuple, points.tolist())))

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return [list(p) for p in lower[:-1] + upper[:-1]]


def brute_clearance(q: np.ndarray, v: np.ndarray) -> float:
    """Point-to-segment distance to every edge, negative inside (ray casting)."""
    n = len(v)
    best = math.inf
    inside = False
    for i in range(n):
        a, b = v[i], v[(i + 1) % n]
        ab = b - a
        t = min(1.0, max(0.0, float(np.dot(q - a, ab) / np.dot(ab, ab))))
        best = min(best, float(np.linalg.norm(q - (a + t * ab))))
        if (a[1] > q[1]) != (b[1] > q[1]):
            x = a[0] + (q[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            inside ^= bool(q[0] < x)
    return -best if inside else best


coords = st.floats(-20.0, 20.0, allow_nan=False)
polygons = st.lists(st.tuples(coords, coords), min_size=3, max_size=24).map(
    lambda pts: hull(np.round(np.array(pts), 3))).filter(
    lambda v: len(v) >= 3 and polygon_problem(v) is None)


@settings(max_examples=150, deadline=None)
@given(v=polygons, qs=st.lists(st.tuples(coords, coords), min_size=1, max_size=8),
       clockwise=st.booleans())
def test_polygon_clearance_is_the_signed_segment_distance(v: list[list[float]],
                                                          qs: list[tuple[float, float]],
                                                          clockwise: bool) -> None:
    obs = ObstacleSet.from_dicts([poly(v[::-1] if clockwise else v),
                                  {"shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0}])
    q = np.array(qs)
    got = obs.clearance(q)[:, 0]
    vv = np.array(v)
    want = [brute_clearance(p, vv) for p in q]
    np.testing.assert_allclose(got, want, atol=1e-9)


# ------------------------------------------------------------------ avoidance extent
def sampled_extent(v: np.ndarray, origin: np.ndarray, psi: float, xl: float, xh: float,
                   n: int = 4000) -> tuple[float, float]:
    """Lateral range, in the frame (origin, psi), of the polygon's points inside x in
    [xl, xh], by sampling its boundary (extremes of a convex set lie on it)."""
    c, s = math.cos(psi), math.sin(psi)
    lo, hi = math.inf, -math.inf
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        t = np.linspace(0.0, 1.0, n)[:, None]
        p = a + t * (b - a) - origin
        x = c * p[:, 0] + s * p[:, 1]
        y = -s * p[:, 0] + c * p[:, 1]
        ok = (x >= xl) & (x <= xh)
        if ok.any():
            lo, hi = min(lo, float(y[ok].min())), max(hi, float(y[ok].max()))
    return lo, hi


@settings(max_examples=80, deadline=None)
@given(v=polygons, ox=coords, oy=coords, psi=st.floats(-math.pi, math.pi),
       xl=st.floats(-15.0, 5.0), width=st.floats(1.0, 20.0))
# an edge on the strip's boundary to within 1e-81 m (found by hypothesis in CI): it may count
# as in or out, both are right to well under a nanometre
@example(v=[[-1.0, 0.0], [0.0, -1.0], [0.0, 0.0]], ox=0.0, oy=0.0, psi=7.909930091745531e-82, xl=0.0,
         width=1.0)
def test_polygon_extent_matches_sampling(v: list[list[float]], ox: float, oy: float, psi: float,
                                         xl: float, width: float) -> None:
    """The lateral extent of a polygon's part inside the strip x in [xl, xh] lies between
    the sampled extents of the strip narrowed and widened by 1 nm (a boundary point may go
    either way), up to the sampling step."""
    xh = xl + width
    obs = ObstacleSet.from_dicts([poly(v)])
    g = ObstacleGeometry(obs)
    origin = np.array([[ox, oy]])
    c, s = np.array([math.cos(psi)]), np.array([math.sin(psi)])
    lo, hi = _rect_extent(g.r_x, g.r_y, origin, c, s, -s, c, np.array([[[xl]], [[xh]]]), g.nv)
    outline = np.array(obs.outline(0))
    in_lo, in_hi = sampled_extent(outline, origin[0], psi, xl + 1e-9, xh - 1e-9)  # surely inside
    out_lo, out_hi = sampled_extent(outline, origin[0], psi, xl - 1e-9, xh + 1e-9)  # at most this
    tol = 2 * 60.0 / 4000  # twice the sampling step along the longest possible edge
    if not math.isfinite(out_lo):  # no sample inside: the strip misses it, or all but a sliver
        q = outline - origin[0]
        x = math.cos(psi) * q[:, 0] + math.sin(psi) * q[:, 1]
        assert not math.isfinite(lo[0, 0]) or min(xh, x.max()) - max(xl, x.min()) < tol
        return
    assert lo[0, 0] >= out_lo - tol and hi[0, 0] <= out_hi + tol
    if math.isfinite(in_lo):
        assert lo[0, 0] <= in_lo + 1e-9 and hi[0, 0] >= in_hi - 1e-9


def test_polygon_y_obs_same_in_arrays_and_floats() -> None:
    """The scalar path (a few members, the agent) and the arrays (the in-process batch)
    give the same y_obs bit for bit for polygons of several vertex counts and rects."""
    rng = np.random.default_rng(4)
    items: list[dict[str, object]] = [
        {"shape": "rect", "center": [20.0, -8.0], "size": [6.0, 4.0], "angle_rad": 0.3}]
    for k, nv in enumerate((3, 5, 9)):
        a = np.sort(rng.uniform(0.0, 2 * math.pi, nv))
        v = np.stack([3.0 * np.cos(a), 3.0 * np.sin(a)], -1)
        items.append(poly(v.tolist(), center=(10.0 + 8 * k, 6.0 * (-1) ** k), angle=0.2 * k))
    obs = ObstacleSet.from_dicts(items)
    n = 40
    assert n * obs.m > SCALAR_PAIRS
    side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    xl, xh = np.full(n, -10.0), np.full(n, 12.0)
    origin = np.stack([rng.uniform(0.0, 40.0, n), rng.uniform(-10.0, 10.0, n)], -1)
    psi = rng.uniform(-0.5, 0.5, n)
    c, s = np.cos(psi), np.sin(psi)
    dy = np.full(n, 30.0)  # far enough that the scalar path prunes nothing that matters
    avoiding = np.zeros(n, dtype=bool)
    big = Avoidance(side, xl, xh, 3.0, 1.0)
    big.on_obstacles(obs)
    arrays = big.y_obs(origin, c, s, dy, avoiding)
    assert arrays is not None and np.isfinite(arrays).any()
    for i in range(n):
        one = Avoidance(side[i:i + 1], xl[i:i + 1], xh[i:i + 1], 3.0, 1.0)
        one.on_obstacles(obs)
        got = one.y_obs(origin[i:i + 1], c[i:i + 1], s[i:i + 1], dy[i:i + 1], avoiding[i:i + 1])
        assert got is not None and got[0] == arrays[i], i


# ------------------------------------------------------------------ motion
def test_constant_velocity_by_hand() -> None:
    m = ObstacleMotion.from_dicts([
        {"shape": "circle", "center": [60.0, -10.0], "radius_m": 2.0, "velocity_mps": [0.0, 1.5]},
        {"shape": "rect", "center": [0.0, 0.0], "size": [2.0, 2.0], "angle_rad": 0.0}])
    assert m.moving
    at = m.at(4.0)
    np.testing.assert_array_equal(at.center, [[60.0, -4.0], [0.0, 0.0]])
    np.testing.assert_array_equal(at.velocity, [[0.0, 1.5], [0.0, 0.0]])
    assert at.clearance(np.array([[60.0, 0.0]]))[0, 0] == pytest.approx(2.0)


def test_path_by_hand() -> None:
    path = [[2.0, 0.0, 0.0], [6.0, 8.0, 0.0], [8.0, 8.0, 4.0]]
    assert path_at(path, 0.0) == (0.0, 0.0, 0.0, 0.0)  # held at its first point before it starts
    assert path_at(path, 4.0) == (4.0, 0.0, 2.0, 0.0)
    assert path_at(path, 6.0) == (8.0, 0.0, 0.0, 2.0)  # a knot starts the next segment
    assert path_at(path, 7.0) == (8.0, 2.0, 0.0, 2.0)
    assert path_at(path, 9.0) == (8.0, 4.0, 0.0, 0.0)  # held at the last
    m = ObstacleMotion.from_dicts([poly(SQUARE, center=(99.0, 99.0), path=path)])
    at = m.at(7.0)
    np.testing.assert_array_equal(at.center, [[8.0, 2.0]])
    np.testing.assert_array_equal(at.outline(0), np.array(SQUARE) + [8.0, 2.0])
    np.testing.assert_array_equal(at.velocity, [[0.0, 2.0]])


def test_static_set_is_one_object_at_every_time() -> None:
    """No moving obstacle: the agent's geometry is built once (the paper scenarios)."""
    m = ObstacleMotion.from_dicts([poly(SQUARE), {"shape": "circle", "center": [5.0, 5.0],
                                                  "radius_m": 1.0}])
    assert not m.moving and m.at(0.0) is m.at(12.3) is m.rest
    assert all("velocity_mps" not in d and "path" not in d for d in m.to_dicts())


def test_recorded_clearance_is_at_the_obstacles_place_of_that_tick() -> None:
    """crossing: the pentagon moves at 1.5 m/s along +y; the metrics' min clearance per
    tick is taken to it where it is then."""
    s = load_scenario("crossing", ["duration_s=36.0"])
    r = run_inprocess(s)
    (d,) = r.obstacles
    assert d["shape"] == "polygon" and d["velocity_mps"] == [0.0, 1.5]
    rec = r.recorder
    m = ObstacleMotion.from_dicts(r.obstacles)
    for k in (0, 900, 1700, rec.n_ticks - 1):
        p = np.stack([rec.x[k], rec.y[k]], -1)
        np.testing.assert_array_equal(rec.clearance[k], m.at(k * s.dt_s).clearance(p)[:, 0])
    assert m.at(rec.t[-1]).center[0, 1] == pytest.approx(-56.25 + 1.5 * rec.t[-1])
    static = ObstacleSet.from_dicts(r.obstacles)  # where it was at t = 0: another clearance
    p = np.stack([rec.x[-1], rec.y[-1]], -1)
    assert not np.allclose(rec.clearance[-1], static.clearance(p)[:, 0])


# ------------------------------------------------------------------ refused keys
BASE = 'name = "x"\nformation = "v"\nduration_s = 1.0\n[[obstacle]]\n'


@pytest.mark.parametrize(("body", "key", "why"), [
    ('shape = "polygon"\nvertices = [[0.0, 0.0], [4.0, 0.0], [2.0, 1.0], [4.0, 4.0], [0.0, 4.0]]\n',
     "obstacle[0].vertices", "not convex"),
    ('shape = "polygon"\nvertices = [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [4.0, 4.0]]\n',
     "obstacle[0].vertices", "self-intersecting"),
    ('shape = "polygon"\nvertices = [[0.0, 0.0], [4.0, 0.0]]\n', "obstacle[0].vertices", "at least 3"),
    ('shape = "polygon"\nvertices = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]\n', "obstacle[0].vertices",
     "on one line"),
    ('shape = "polygon"\nvertices = [[0.0, 0.0], [1.0, "a"], [2.0, 2.0]]\n', "obstacle[0].vertices[1]",
     "must be"),
    ('shape = "circle"\nvertices = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]\n', "obstacle[0].vertices",
     "only for shape"),
    ('path = [[0.0, 1.0, 1.0], [0.0, 2.0, 2.0]]\n', "obstacle[0].path", "times must increase"),
    ('path = [[0.0, 1.0], [1.0, 2.0]]\n', "obstacle[0].path[0]", "must be"),
    ('path = [[0.0, 1.0, 1.0], [1.0, 2.0, 2.0]]\nvelocity_mps = [1.0, 0.0]\n', "obstacle[0].path",
     "not both"),
    ('velocity_mps = [1.0, nan]\n', "obstacle[0].velocity_mps", "finite"),
    ('velocity_mps = [1000.0, 1.0]\n', "obstacle[0].velocity_mps", "at most 1000 m/s"),
    ('path = [[0.0, 0.0, 0.0], [1e-3, 2.0, 0.0]]\n', "obstacle[0].path", "faster than 1000 m/s"),
    ('spin_radps = 1.0\n', "obstacle[0].spin_radps", "unknown key"),
])
def test_bad_obstacle_keys_one_line_exit_2(body: str, key: str, why: str, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(BASE + body)
    code = main(["run", str(f), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert f"{f}: {key}:" in err[0] and why in err[0], err[0]
    assert not (tmp_path / "out").exists()


def test_polygon_and_path_scenario_round_trips_through_config(tmp_path: Path) -> None:
    """What the world sends its agents (the resolved table) parses to the same obstacles."""
    from swarm.core.config import scenario_from_dict
    f = tmp_path / "ok.toml"
    f.write_text(BASE + 'shape = "polygon"\nvertices = [[0.0, 0.0], [0.0, 2.0], [2.0, 0.0]]\n'
                 'path = [[1.0, 5.0, 5.0], [3.0, 9.0, 5.0]]\n')
    s = load_scenario(str(f))
    o = s.obstacle[0]
    assert o.center == [5.0, 5.0]  # the path's place at t = 0
    assert o.vertices == [[2.0, 0.0], [0.0, 2.0], [0.0, 0.0]]  # reversed: counter-clockwise
    again = scenario_from_dict(s.to_toml_dict())
    assert again.obstacle == s.obstacle
