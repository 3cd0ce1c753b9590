"""The [faults] table: the documented format parses, and every bad value names its key."""

from __future__ import annotations

import math
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.core.errors import ConfigError
from swarm.core.faults_config import LINK_KEYS, FaultsConfig, LinkParams, parse_faults

EXAMPLE = """
[faults]
delay_ms = 100.0
jitter_ms = 20.0
jitter = "normal"
loss = 0.1
loss_model = "bernoulli"
mean_burst = 4.0
duplicate = 0.0
reorder = 0.0
reorder_ms = 50.0
corrupt = 0.0
noise_pos_m = 0.2
bias_pos_m = [0.0, 0.0]
noise_psi_rad = 0.01
compensation = false
stale_after_s = 0.5
[[faults.link]]
from = [3]
to = [5]
delay_ms = 300.0
[[faults.partition]]
t0_s = 10.0
t1_s = 12.0
from = [1]
to = [2, 3]
[[faults.process]]
uav = 4
kill_at_s = 15.0
restart_at_s = 20.0
"""

PROBABILITIES = ("loss", "duplicate", "reorder", "corrupt")
NON_NEGATIVE = ("delay_ms", "jitter_ms", "reorder_ms", "noise_pos_m", "noise_psi_rad")


def example() -> dict:
    return tomllib.loads(EXAMPLE)["faults"]


def rejects(table: dict, key: str) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        parse_faults(table, "s.toml")
    assert e.value.key == key, str(e.value)
    assert e.value.source == "s.toml"
    return e.value


def test_documented_example_parses() -> None:
    c = parse_faults(example(), "s.toml")
    assert c.source == "s.toml"
    assert c.link == LinkParams(delay_ms=100.0, jitter_ms=20.0, jitter="normal", loss=0.1,
                                loss_model="bernoulli", mean_burst=4.0, reorder_ms=50.0,
                                noise_pos_m=0.2, bias_pos_m=(0.0, 0.0), noise_psi_rad=0.01)
    assert c.compensation is False and c.stale_after_s == 0.5
    assert c.enabled
    (o,) = c.links
    assert o.select.senders == {3} and o.select.receivers == {5} and o.values == {"delay_ms": 300.0}
    (p,) = c.partitions
    assert (p.t0_s, p.t1_s) == (10.0, 12.0)
    assert p.select.senders == {1} and p.select.receivers == {2, 3}
    (pf,) = c.processes
    assert (pf.uav, pf.kill_at_s, pf.restart_at_s) == (4, 15.0, 20.0)


def test_empty_table_is_no_fault() -> None:
    c = parse_faults({}, "s.toml")
    assert c == FaultsConfig(source="s.toml")
    assert not c.enabled
    assert c.link.clean
    assert c.link_params(1, 2, 0, 1) is c.link


def test_integers_are_accepted_for_numbers() -> None:
    c = parse_faults({"delay_ms": 100, "bias_pos_m": [1, -2]}, "s.toml")
    assert c.link.delay_ms == 100.0 and isinstance(c.link.delay_ms, float)
    assert c.link.bias_pos_m == (1.0, -2.0)


def test_enabled_per_kind() -> None:
    assert parse_faults({"noise_pos_m": 0.1}, "s").enabled
    assert parse_faults({"bias_pos_m": [0.0, 1.0]}, "s").enabled
    assert parse_faults({"partition": [{"t0_s": 1.0, "t1_s": 2.0}]}, "s").enabled
    assert parse_faults({"link": [{"to": [2], "loss": 0.5}]}, "s").enabled
    # settings that alter nothing on their own
    assert not parse_faults({"link": [{"to": [2], "delay_ms": 0.0}]}, "s").enabled
    assert not parse_faults({"reorder": 1.0, "reorder_ms": 0.0}, "s").enabled
    assert not parse_faults({"jitter": "pareto", "loss_model": "gilbert-elliott",
                             "compensation": True, "stale_after_s": 2.0}, "s").enabled
    assert not parse_faults({"process": [{"uav": 2, "kill_at_s": 1.0}]}, "s").enabled


def test_link_overrides_apply_in_file_order() -> None:
    c = parse_faults({"delay_ms": 10.0, "loss": 0.1, "link": [
        {"from_layers": [1], "delay_ms": 50.0},
        {"from": [3], "to": [5], "delay_ms": 300.0, "jitter": "pareto"},
        {"to_layers": [2], "loss": 0.5},
    ]}, "s.toml")
    # (sender, receiver, sender layer, receiver layer)
    assert c.link_params(1, 2, 0, 1) == LinkParams(delay_ms=10.0, loss=0.1)
    assert c.link_params(2, 4, 1, 2) == LinkParams(delay_ms=50.0, loss=0.5)
    assert c.link_params(3, 5, 1, 2) == LinkParams(delay_ms=300.0, jitter="pareto", loss=0.5)
    assert c.link_params(3, 1, 1, 0) == LinkParams(delay_ms=50.0, loss=0.1)


def test_partition_selection_and_window() -> None:
    c = parse_faults({"partition": [{"t0_s": 10.0, "t1_s": 12.0, "from": [1], "to": [2, 3]},
                                    {"t0_s": 0.0, "t1_s": 1.0, "to_layers": [2]}]}, "s")
    assert c.partitioned(1, 2, 0, 1, now=10.0)
    assert c.partitioned(1, 3, 0, 1, now=11.999)
    assert not c.partitioned(1, 3, 0, 1, now=12.0)
    assert not c.partitioned(1, 3, 0, 1, now=9.999)
    assert not c.partitioned(2, 3, 1, 1, now=11.0)
    assert not c.partitioned(3, 1, 1, 0, now=11.0)
    assert c.partitioned(2, 4, 1, 2, now=0.5) and not c.partitioned(1, 2, 0, 1, now=0.5)


@pytest.mark.parametrize(("table", "key"), [
    ({"loss": 1.5}, "faults.loss"),
    ({"loss": -0.1}, "faults.loss"),
    ({"loss": math.nan}, "faults.loss"),
    ({"delay_ms": math.inf}, "faults.delay_ms"),
    ({"delay_ms": -1.0}, "faults.delay_ms"),
    ({"delay_ms": "100"}, "faults.delay_ms"),
    ({"delay_ms": True}, "faults.delay_ms"),
    ({"bogus": 1}, "faults.bogus"),
    ({"jitter": "cauchy"}, "faults.jitter"),
    ({"jitter": 1}, "faults.jitter"),
    ({"loss_model": "gilbert_elliott"}, "faults.loss_model"),
    ({"mean_burst": 0.5}, "faults.mean_burst"),
    ({"pareto_shape": 1.0}, "faults.pareto_shape"),
    ({"bias_pos_m": [1.0]}, "faults.bias_pos_m"),
    ({"bias_pos_m": [1.0, math.nan]}, "faults.bias_pos_m"),
    ({"bias_pos_m": 1.0}, "faults.bias_pos_m"),
    ({"compensation": 1}, "faults.compensation"),
    ({"stale_after_s": 0.0}, "faults.stale_after_s"),
    # P(good -> bad) = 0.9 / (4 * 0.1) > 1
    ({"loss_model": "gilbert-elliott", "loss": 0.9, "mean_burst": 4.0}, "faults.loss"),
    ({"link": {"to": [2]}}, "faults.link"),
    ({"link": [[1]]}, "faults.link[0]"),
    ({"link": [{"from": "3"}]}, "faults.link[0].from"),
    ({"link": [{"from": 3}]}, "faults.link[0].from"),
    ({"link": [{"from": [3.0]}]}, "faults.link[0].from"),
    ({"link": [{"from": [True]}]}, "faults.link[0].from"),
    ({"link": [{"from": []}]}, "faults.link[0].from"),
    ({"link": [{"from": [-1]}]}, "faults.link[0].from"),
    ({"link": [{"to": [2]}, {"to_layers": ["1"]}]}, "faults.link[1].to_layers"),
    ({"link": [{"from": [1], "from_layers": [0]}]}, "faults.link[0].from_layers"),
    ({"link": [{"to": [2], "loss": 2.0}]}, "faults.link[0].loss"),
    ({"link": [{"to": [2], "stale_after_s": 2.0}]}, "faults.link[0].stale_after_s"),
    ({"link": [{"to": [2], "loss_model": "gilbert-elliott", "loss": 0.9}]},
     "faults.link[0].loss"),
    ({"partition": [{"t0_s": 1.0}]}, "faults.partition[0].t1_s"),
    ({"partition": [{"t0_s": 2.0, "t1_s": 2.0}]}, "faults.partition[0].t1_s"),
    ({"partition": [{"t0_s": -1.0, "t1_s": 2.0}]}, "faults.partition[0].t0_s"),
    ({"partition": [{"t0_s": 0.0, "t1_s": 2.0, "delay_ms": 5.0}]}, "faults.partition[0].delay_ms"),
    ({"partition": [{"t0_s": 0.0, "t1_s": 2.0, "to": [2.5]}]}, "faults.partition[0].to"),
    ({"process": [{"kill_at_s": 1.0}]}, "faults.process[0].uav"),
    ({"process": [{"uav": 2}]}, "faults.process[0].kill_at_s"),
    ({"process": [{"uav": "2", "kill_at_s": 1.0}]}, "faults.process[0].uav"),
    ({"process": [{"uav": 2, "kill_at_s": 5.0, "restart_at_s": 5.0}]},
     "faults.process[0].restart_at_s"),
    ({"process": [{"uav": 2, "kill_at_s": 5.0, "signal": "TERM"}]}, "faults.process[0].signal"),
])
def test_bad_values_name_their_key(table: dict, key: str) -> None:
    rejects(table, key)


def test_not_a_table() -> None:
    rejects([], "faults")  # type: ignore[arg-type]


def test_error_message_lists_known_keys() -> None:
    e = rejects({"delay": 100.0}, "faults.delay")
    assert "delay_ms" in e.message
    assert str(e).startswith("s.toml: faults.delay: ")


def test_gilbert_elliott_limit_is_inclusive() -> None:
    # loss = L / (L + 1) makes P(good -> bad) exactly 1
    c = parse_faults({"loss_model": "gilbert-elliott", "loss": 0.8, "mean_burst": 4.0}, "s")
    assert c.link.loss == 0.8


def test_gilbert_elliott_limit_over_combined_overrides() -> None:
    # each entry is fine over the defaults; together they are not
    c = parse_faults({"loss_model": "gilbert-elliott", "link": [
        {"to": [2], "loss": 0.7}, {"from": [1], "mean_burst": 1.0}]}, "s.toml")
    assert c.link_params(3, 2, 1, 1).loss == 0.7
    with pytest.raises(ConfigError) as e:
        c.link_params(1, 2, 0, 1)
    assert e.value.key == "faults.link[1].loss"


def test_check_ids_names_the_entry() -> None:
    c = parse_faults(example(), "s.toml")
    c.check_ids([1, 2, 3, 4, 5], [0, 1, 1, 2, 2])
    with pytest.raises(ConfigError) as e:
        c.check_ids([1, 2, 3, 4], [0, 1, 1, 2])
    assert e.value.key == "faults.link[0].to"
    c = parse_faults({"link": [{"to_layers": [3]}]}, "s.toml")
    with pytest.raises(ConfigError) as e:
        c.check_ids([1, 2, 3], [0, 1, 1])
    assert e.value.key == "faults.link[0].to_layers"
    c = parse_faults({"process": [{"uav": 9, "kill_at_s": 1.0}]}, "s.toml")
    with pytest.raises(ConfigError) as e:
        c.check_ids([1, 2, 3], [0, 1, 1])
    assert e.value.key == "faults.process[0].uav"


def test_scenario_hook_reports_faults_keys() -> None:
    from swarm.core.config import scenario_from_dict

    with pytest.raises(ConfigError) as e:
        scenario_from_dict({"faults": {"loss": 1.5}}, "s.toml")
    assert e.value.key == "faults.loss" and e.value.source == "s.toml"
    scenario_from_dict({"faults": example()}, "s.toml")


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(key=st.sampled_from(PROBABILITIES), v=finite)
def test_probabilities_accept_exactly_the_unit_interval(key: str, v: float) -> None:
    if 0.0 <= v <= 1.0:
        assert getattr(parse_faults({key: v}, "s").link, key) == v
        assert parse_faults({"link": [{"to": [2], key: v}]}, "s").links[0].values[key] == v
    else:
        rejects({key: v}, f"faults.{key}")
        rejects({"link": [{"to": [2], key: v}]}, f"faults.link[0].{key}")


@settings(max_examples=60, deadline=None)
@given(key=st.sampled_from(NON_NEGATIVE), v=finite)
def test_non_negative_keys(key: str, v: float) -> None:
    if v >= 0.0:
        assert getattr(parse_faults({key: v}, "s").link, key) == v
    else:
        rejects({key: v}, f"faults.{key}")


@settings(max_examples=30, deadline=None)
@given(key=st.sampled_from(LINK_KEYS), v=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_rejected_everywhere(key: str, v: float) -> None:
    rejects({key: v}, f"faults.{key}")


# ------------------------------------------------------------------ presets (bench/KERNEL_FAULTS.md)
def test_every_preset_parses_and_is_a_fault() -> None:
    from swarm.core.faults_config import PRESETS

    assert {"tcp-loss-5", "udp-loss-5", "tcp-loss-5-2links"} <= set(PRESETS)
    for name, values in PRESETS.items():
        fc = parse_faults({"preset": name}, "t.toml")
        assert fc.enabled, name
        for k, v in values.items():
            assert getattr(fc.link, k) == v, (name, k)


def test_a_preset_under_its_own_keys_and_on_a_link() -> None:
    """Keys given beside a preset win over it; a link override may name one too."""
    fc = parse_faults({"preset": "tcp-loss-5", "loss": 0.06, "link": [{"to": [3], "preset": "udp-loss-20"}]},
                      "t.toml")
    assert fc.link.loss == 0.06 and fc.link.hol == 0.0533 and fc.link.hol_rto_ms == 210.0
    three = fc.link_params(1, 3, 0, 1)
    assert three.loss == 0.207 and three.delay_ms == 0.44 and three.loss_model == "bernoulli"
    # a preset names every key it fits (and zeroes the other kind's), so it does not mix
    assert three.reorder == 0.0 and three.hol == 0.0


@pytest.mark.parametrize(("table", "key"), [({"preset": "tcp-loss-7"}, "faults.preset"),
                                            ({"preset": 5}, "faults.preset"),
                                            ({"link": [{"preset": "x"}]}, "faults.link[0].preset")])
def test_unknown_preset_names_its_key_and_the_choices(table: dict, key: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_faults(table, "t.toml")
    assert e.value.key == key and "tcp-loss-5" in e.value.message
