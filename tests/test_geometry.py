"""Bearing Laplacian and the rigidity / localizability checks against hand-worked cases."""

import numpy as np
import pytest

from swarm.core.geometry import (
    bearing_laplacian,
    check_bearing_graph,
    circular_mean,
    localize,
    projection,
    rot,
    wrap,
)


def test_rot_and_wrap_hand_values():
    assert np.allclose(rot(np.pi / 2) @ [1.0, 0.0], [0.0, 1.0])
    assert np.allclose(wrap([3 * np.pi, -3 * np.pi / 2, 0.1]), [-np.pi, np.pi / 2, 0.1])
    # the mean of two headings either side of +-pi is +-pi, not 0
    assert abs(wrap(circular_mean(np.pi - 0.1, -np.pi + 0.1) - np.pi)) < 1e-12
    assert circular_mean(0.2, 0.6) == pytest.approx(0.4)


def test_projection_hand_value():
    g = np.array([0.6, 0.8])
    P = projection(g)
    assert np.allclose(P, [[1 - 0.36, -0.48], [-0.48, 1 - 0.64]])
    assert np.allclose(P @ g, 0.0)


def triangle():
    p = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    edges = [(0, 1), (1, 2), (0, 2)]
    g = [(p[j] - p[i]) / np.linalg.norm(p[j] - p[i]) for i, j in edges]
    return p, edges, np.array(g)


def test_laplacian_symmetric_psd_with_expected_null_space():
    p, edges, g = triangle()
    L = bearing_laplacian(3, edges, g)
    assert np.allclose(L, L.T)
    assert np.linalg.eigvalsh(L).min() > -1e-12
    # translations and scaling are in the null space (Eq 6: L p = 0 for the target)
    for v in (np.tile([1.0, 0.0], 3), np.tile([0.0, 1.0], 3), p.ravel()):
        assert np.allclose(L @ v, 0.0)
    assert np.linalg.matrix_rank(L) == 3  # null space is exactly those three


def test_triangle_is_ibr():
    p, edges, _ = triangle()
    res = check_bearing_graph(p, edges, leaders=[0, 1])
    assert res.rank == 3 == res.ibr_rank
    assert res.ibr and res.localizable


def test_square_without_diagonal_is_not_ibr():
    p = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
    res = check_bearing_graph(p, edges, leaders=[0])
    assert res.rank == 4 and res.ibr_rank == 5
    assert not res.ibr
    assert not res.localizable  # one leader cannot fix scale
    with_diag = check_bearing_graph(p, edges + [(0, 2)], leaders=[0])
    assert with_diag.ibr


def test_localizable_but_not_ibr():
    # two leaders, one follower seen from both, no edge between the leaders
    p = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 5.0]])
    res = check_bearing_graph(p, [(0, 2), (1, 2)], leaders=[0, 1])
    assert not res.ibr and res.rank == 2
    assert res.localizable
    # Lemma 1 / Eq 8 puts the follower back from the leaders
    g = [(p[2] - p[0]) / np.linalg.norm(p[2] - p[0]), (p[2] - p[1]) / np.linalg.norm(p[2] - p[1])]
    pf = localize(p[:2], 3, [(0, 2), (1, 2)], np.array(g), [0, 1])
    assert np.allclose(pf, [[5.0, 5.0]])


def test_collinear_follower_not_localizable():
    p = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]])
    res = check_bearing_graph(p, [(0, 2), (1, 2)], leaders=[0, 1])
    assert not res.localizable
