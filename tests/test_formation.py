"""Formations: derived offsets, virtual leaders and the localizability of what is flown."""

import dataclasses

import numpy as np
import pytest

from swarm.core.errors import ConfigError
from swarm.core.formation import check_formation, formation_from_dict, load_formation


def test_v_offsets_from_slots():
    f = load_formation("v")
    assert f.ids == (1, 2, 3, 4, 5)
    assert list(f.layer) == [0, 1, 1, 2, 2]
    i4 = f.index(4)
    assert (f.dx_a[i4], f.dy[i4]) == (-10.0, 10.0)  # 4 follows 2 at (-s, +s)
    assert f.leaders[i4] == (2,)


def test_hexagon_two_leader_offsets():
    f = load_formation("hexagon")
    i6, i7 = f.index(6), f.index(7)
    assert f.lam[i6] == pytest.approx(0.5) and f.lam[i7] == pytest.approx(0.5)
    assert f.dx_a[i6] == pytest.approx(5.0) and f.dx_b[i6] == pytest.approx(5.0)  # s/2 ahead
    assert f.dx_a[i7] == pytest.approx(-5.0)  # s/2 behind
    assert f.dy[i6] == pytest.approx(0.0)


def test_deep_v_generated():
    f = load_formation("v:6")
    assert f.n == 13 and int(f.layer.max()) == 6
    assert np.allclose(f.slots[f.index(13)], [-60.0, -60.0])


@pytest.mark.parametrize("name", ["v", "hexagon", "v:4"])
def test_builtins_localizable_with_virtual_leaders_not_ibr(name):
    res = check_formation(load_formation(name))
    assert res.localizable  # L_ff invertible: virtual leaders fix every follower
    assert not res.ibr  # ... although the graph is not infinitesimally bearing rigid


def test_bearing_only_single_leader_follower_not_localizable():
    f = formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 2, "slot": [-5.0, 5.0], "leaders": [1], "constraint": "bearing"},
    ]})
    assert not check_formation(f).localizable


def test_bearing_two_leader_follower_localizable():
    f = formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 2, "slot": [-5.0, 5.0], "leaders": [1]},
        {"id": 3, "slot": [-10.0, 0.0], "leaders": [1, 2], "constraint": "bearing"},
    ]})
    assert check_formation(f).localizable


@pytest.mark.parametrize("uavs,key", [
    ([{"id": 1, "slot": [0, 0]}, {"id": 1, "slot": [1, 0], "leaders": [1]}], "uav[1].id"),
    ([{"slot": [0, 0]}], "uav[0].id"),
    ([{"id": 1, "slot": [0, 0]}, {"id": 2, "slot": [1, 0], "leaders": [9]}], "uav[id=2].leaders"),
    ([{"id": 1, "slot": [0, 0]}, {"id": 2, "slot": [1, 0], "leaders": [1, 3, 4]}], "uav[id=2].leaders"),
    ([{"id": 1, "slot": [0, 0]}, {"id": 2, "slot": [1, 0]}], "uav[id=2].leaders"),
    ([{"id": 1, "slot": [0, 0]}, {"id": 2, "slot": [1, 0], "leaders": [3]},
      {"id": 3, "slot": [2, 0], "leaders": [2]}], "leaders"),
    ([{"id": 1, "slot": [0, float("nan")]}], "uav[id=1].slot"),
])
def test_invalid_formations_name_the_key(uavs, key):
    with pytest.raises(ConfigError) as e:
        formation_from_dict({"uav": uavs}, source="f.toml")
    assert key in str(e.value) and "f.toml" in str(e.value)


@pytest.mark.parametrize("name", ["v", "hexagon", "v:3"])
def test_fast_localizability_agrees_with_the_dense_check(name):
    from swarm.core.formation import require_localizable

    f = load_formation(name)
    assert check_formation(f).localizable
    require_localizable(f)  # the O(n) block check accepts what the dense check accepts


def test_non_localizable_virtual_block_is_named():
    from swarm.core.formation import require_localizable

    f = load_formation("v:2000")  # 4001 UAVs: the dense check would need a 24000^2 SVD
    require_localizable(f)
    bad = dataclasses.replace(f, n_leaders=f.n_leaders * 0 + np.where(np.arange(f.n) == 7, -1, 1))
    with pytest.raises(ConfigError, match=r"uav\[id=8\]"):
        require_localizable(bad)
