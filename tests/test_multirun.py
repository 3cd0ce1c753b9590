"""Many runs in one batch (swarm.engines.multirun): each run of a batch is bit for bit its
own in-process run, with and without the fault layer, and a sweep writes the same
results.csv batched or not."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from swarm.core.agent import AgentBatch
from swarm.core.agent.batch import AgentParams
from swarm.core.enums import Mode
from swarm.core.trajectory import from_config
from swarm.engines.inproc import run_inprocess
from swarm.engines.multirun import _Union, batch_key, max_runs, run_batch, unbatchable
from swarm.experiment import load_experiment, plan_units, run_experiment, scenario_for
from swarm.output.rundir import metrics_document
from world.neighbors import NeighborSensor

RECORDED = ("t", "x", "y", "psi", "mode", "slot", "target", "a_m", "clearance", "cmd", "age", "safety")


def scen(name, seed=1, duration=8.0, **params):
    return scenario_for({"scenario": name, "params": params, "seed": seed, "fixed": {"duration_s": duration}})


def assert_same_as_alone(scenarios):
    """run_batch gives every run the recording and metrics.json of its own in-process run."""
    batched = run_batch(scenarios)
    assert len(batched) == len(scenarios)
    for s, b in zip(scenarios, batched, strict=True):
        a = run_inprocess(s)
        for name in RECORDED:
            np.testing.assert_array_equal(getattr(b.recorder, name), getattr(a.recorder, name), err_msg=name)
        assert json.dumps(metrics_document(b), sort_keys=True) == json.dumps(metrics_document(a), sort_keys=True)
    return batched


def random_faults(rng):
    """A [faults] table with a random mix of every vectorized link fault."""
    t = {"faults.delay_ms": float(rng.choice([0.0, 20.0, 65.0, 300.0])),
         "faults.loss": float(rng.choice([0.0, 0.1, 0.4])),
         "faults.loss_model": str(rng.choice(["bernoulli", "gilbert-elliott"]))}
    if rng.random() < 0.5:
        t["faults.jitter_ms"] = float(rng.uniform(5.0, 60.0))
        t["faults.jitter"] = str(rng.choice(["uniform", "normal", "pareto"]))
    if rng.random() < 0.4:
        t["faults.duplicate"] = 0.2
    if rng.random() < 0.4:
        t["faults.reorder"] = 0.3
        t["faults.reorder_ms"] = float(rng.choice([20.0, 90.0]))
    if rng.random() < 0.3:
        t["faults.noise_pos_m"] = 0.3
        t["faults.noise_psi_rad"] = 0.02
    if rng.random() < 0.3:
        t["faults.bias_pos_m"] = [0.2, -0.1]
    if rng.random() < 0.3:
        t["faults.partition"] = [{"t0_s": 2.0, "t1_s": 3.5, "from": [1]}]
    if rng.random() < 0.3:
        t["faults.link"] = [{"to_layers": [2], "delay_ms": 150.0, "loss": 0.2}]
    if rng.random() < 0.4:  # an in-order link: head-of-line stalls (the TCP presets' model)
        t["faults.hol"] = float(rng.choice([0.05, 0.3]))
        t["faults.hol_rto"] = 0.3
    elif rng.random() < 0.2:
        t["faults.preset"] = "tcp-loss-5-2links"
        t.pop("faults.loss_model")
    return t


@pytest.mark.parametrize("name", ["v-straight", "hex-circle"])
@pytest.mark.parametrize("comp", [False, True])
def test_a_mixed_batch_with_link_faults_is_each_run_alone(name, comp):
    rng = np.random.default_rng(7 + comp)
    runs = []
    for seed in range(1, 7):
        params = {**random_faults(rng), "faults.compensation": comp, "init.spread_m": float(rng.choice([2.0, 12.0]))}
        runs.append(scen(name, seed, **params))
    runs.append(scen(name, 8, **{"faults.delay_ms": 40.0, "faults.hol": 0.3, "faults.hol_rto": 0.3,
                                 "faults.duplicate": 0.3, "faults.reorder": 0.3, "faults.jitter_ms": 30.0,
                                 "faults.compensation": comp}))  # every kind of copy at once
    runs.append(scen(name, 9, **{"faults.delay_ms": 0.0, "faults.compensation": comp}))  # clean links
    assert len({batch_key(s) for s in runs}) == 1
    batched = assert_same_as_alone(runs)
    totals = [metrics_document(b)["faults"]["totals"] for b in batched]
    assert len({json.dumps(t) for t in totals[:-1]}) > 1
    assert totals[-2]["stalled"] > 0 and totals[-2]["duplicated"] > 0 and totals[-1]["lost"] == 0


def test_runs_with_their_own_obstacles_and_leader_paths_share_a_batch():
    """v-straight (a straight leader, one rect) beside v-circle (a circling leader, a circle
    and a rect) and a v-straight without obstacles: each senses its own obstacles only."""
    rng = np.random.default_rng(11)
    runs = [scen("v-straight", 1, 25.0, **random_faults(rng)), scen("v-circle", 2, 25.0, **random_faults(rng)),
            scen("v-straight", 3, 25.0, obstacle=[], **random_faults(rng)),
            scen("v-circle", 4, 25.0, **{**random_faults(rng), "init.spread_m": 10.0})]
    assert len({batch_key(s) for s in runs}) == 1
    assert runs[2].obstacle == [] and runs[0].obstacle != runs[1].obstacle
    batched = assert_same_as_alone(runs)
    modes = [set(np.unique(b.recorder.mode).tolist()) for b in batched]
    assert Mode.AVOIDANCE in modes[0] and Mode.AVOIDANCE not in modes[2]  # only where there is an obstacle


@pytest.mark.parametrize("comp", [False, True])
def test_runs_with_their_own_gains_limits_and_windows_share_a_batch(comp):
    """Every numeric agent and world parameter of its own per run: gains, limits, the
    avoidance distances and window, the sensing range, the leader's speed, the stale and
    extrapolation limits."""
    rng = np.random.default_rng(5 + comp)
    runs = [scen("hex-straight", 1, 20.0, **{"faults.delay_ms": 100.0, "faults.compensation": comp})]
    for seed in range(2, 6):
        ranges = {"control.kp": (1.5, 4.0), "control.ki": (1.0, 3.0), "control.kpsi": (1.0, 3.0),
                  "control.vx_max_mps": (5.0, 9.0), "control.vy_max_mps": (2.0, 5.0),
                  "control.w_max_radps": (0.8, 2.0), "avoidance.d_safe_m": (2.0, 5.0),
                  "avoidance.hysteresis_m": (0.2, 2.0), "avoidance.v_shift_mps": (1.5, 3.5),
                  "avoidance.look_ahead_s": (3.0, 8.0), "avoidance.sensor_range_m": (8.0, 40.0),
                  "avoidance.maintenance_eps_m": (0.005, 0.05), "leader.speed_mps": (1.5, 3.0),
                  "faults.stale_after_s": (0.1, 0.6), "faults.compensation_max_s": (0.2, 1.0)}
        params = {**random_faults(rng), "faults.compensation": comp, "init.spread_m": 6.0,
                  **{k: float(rng.uniform(*r)) for k, r in ranges.items()}}
        runs.append(scen("hex-straight", seed, 20.0, **params))
    assert len({batch_key(s) for s in runs}) == 1
    assert_same_as_alone(runs)


@pytest.mark.parametrize("name", ["hex-straight", "v-circle"])
def test_a_batch_with_the_safety_filter_on(name):
    """Each UAV senses (and keeps its distance from) the UAVs of its own run only: the runs
    overlap in space, and a run alone is the same."""
    rng = np.random.default_rng(13)
    runs = [scen(name, seed, 15.0, **{"safety.enabled": True, "init.spread_m": sp, **random_faults(rng)})
            for seed, sp in ((1, 15.0), (2, 15.0), (3, 6.0), (4, 20.0))]
    assert len({batch_key(s) for s in runs}) == 1
    batched = assert_same_as_alone(runs)
    assert any((b.recorder.safety > 0).any() for b in batched)  # the filter acted
    assert batch_key(runs[0]) != batch_key(scen(name, 1, 15.0, **{"safety.enabled": True, "safety.gamma": 2.0,
                                                                    **random_faults(rng)}))


@pytest.mark.parametrize("n", [5, 60])  # every pair of a group; a k-d tree (SMALL_N = 48)
def test_neighbour_sensing_of_groups_is_each_group_alone(n):
    rng = np.random.default_rng(n)
    R = 3
    p = rng.uniform(0.0, 40.0, (R * n, 2))  # the groups share the same square: they overlap
    union = NeighborSensor(R * n, 10.0, group_size=n)
    for _ in range(3):
        i, j = union.sense(p)
        assert i.size and np.array_equal(i // n, j // n)
        for r in range(R):
            alone = NeighborSensor(n, 10.0)
            ia, ja = alone.sense(p[r * n:(r + 1) * n])
            sel = i // n == r
            assert np.array_equal(i[sel] - r * n, ia) and np.array_equal(j[sel] - r * n, ja)
        p = p + rng.normal(0.0, 0.5, p.shape)


def test_a_batch_without_a_fault_layer_and_a_moving_obstacle():
    runs = [scen("crossing", seed, duration=10.0, **{"init.spread_m": sp}) for seed, sp in
            ((1, 0.0), (2, 8.0), (3, 15.0))]
    assert runs[0].faults is None
    assert_same_as_alone(runs)


def test_a_batch_of_one_is_the_run():
    assert_same_as_alone([scen("hex-straight", 4, **{"faults.delay_ms": 100.0, "faults.loss": 0.3})])


def test_the_roots_of_a_batch_step_as_the_scalar_root_law():
    s = scen("v-circle")
    f = s.flight_formation
    u = _Union(f, 5)
    rng = np.random.default_rng(3)
    b = AgentBatch(u.formation, np.arange(u.formation.n), AgentParams.for_scenario(s), from_config(s.leader),
                   roots=u.roots)
    b.on_pose(rng.normal(0.0, 30.0, (u.formation.n, 2)), rng.uniform(-7.0, 7.0, u.formation.n))
    ref = b.trajectory.reference(3.7)
    t1, u1 = np.zeros((u.formation.n, 2)), np.zeros((u.formation.n, 3))
    t2, u2 = t1.copy(), u1.copy()
    b._step_roots(u.roots, t1, u1, ref)
    for i in u.roots.tolist():
        b._step_root(i, t2, u2, ref)
    np.testing.assert_array_equal(u1, u2)
    np.testing.assert_array_equal(t1, t2)
    assert np.count_nonzero(u1[u.roots])  # not a trivially zero command


def test_what_cannot_share_a_batch():
    base = scen("v-straight", **{"faults.loss": 0.1})
    assert batch_key(base) == batch_key(scen("v-straight", 5, **{"faults.delay_ms": 300.0, "init.spread_m": 9.0}))
    assert batch_key(base) == batch_key(scen("v-straight", **{"control.kp": 0.9, "faults.loss": 0.1}))
    for switch in ("control.anti_windup", "avoidance.maintenance"):
        assert batch_key(base) != batch_key(scen("v-straight", **{switch: False, "faults.loss": 0.1}))
    assert batch_key(base) != batch_key(scen("v-straight", **{"avoidance.heading_in_avoidance": True,
                                                               "faults.loss": 0.1}))
    assert batch_key(base) != batch_key(scen("v-straight"))  # a fault layer or none
    assert batch_key(base) != batch_key(scen("v-straight", **{"faults.compensation": True}))
    assert batch_key(base) == batch_key(scen("v-circle", **{"faults.loss": 0.1}))  # own path and obstacles
    assert batch_key(base) == batch_key(scen("v-straight", **{"faults.preset": "tcp-loss-5"}))  # stalls
    assert batch_key(base) != batch_key(scen("hex-straight", **{"faults.loss": 0.1}))  # another formation
    assert batch_key(base) == batch_key(scen("v-straight", **{"leader.speed_mps": 3.0, "faults.loss": 0.1}))
    assert batch_key(base) != batch_key(scen("v-straight", duration=9.0, **{"faults.loss": 0.1}))
    for params, why in (({"faults.corrupt": 0.1}, "corruption"),
                        ({"faults.process": [{"uav": 2, "kill_at_s": 3.0}]}, "process")):
        s = scen("v-straight", **params)
        assert batch_key(s) is None
        assert why in unbatchable(s)
    with pytest.raises(ValueError, match="cannot share a batch"):
        run_batch([base, scen("v-straight", **{"avoidance.maintenance": False, "faults.loss": 0.1})])


def test_plan_units_batches_compatible_runs_and_keeps_the_rest_alone(tmp_path):
    exp_file = tmp_path / "e.toml"
    exp_file.write_text('name = "mix"\nscenarios = ["v-straight", "hex-straight"]\nseeds = [1, 2, 3]\n'
                        '[set]\nduration_s = 6.0\n[grid]\n"faults.corrupt" = [0.0, 0.2]\n'
                        '"faults.delay_ms" = [0.0, 100.0]\n')
    runs = load_experiment(str(exp_file)).runs()
    units = plan_units(runs, 4, 2)
    assert sorted(s["run_id"] for u in units for s in u) == sorted(r["run_id"] for r in runs)
    corrupt = [u for u in units if u[0]["params"]["faults.corrupt"] > 0]
    assert corrupt and all(len(u) == 1 for u in corrupt)
    clean = [u for u in units if u[0]["params"]["faults.corrupt"] == 0]
    assert [len(u) for u in clean] == [3, 3, 3, 3]  # 6 runs a scenario: two batches of 3, not 4 + 2
    for u in clean:
        assert len({(s["scenario"]) for s in u}) == 1
    assert all(len(u) == 1 for u in plan_units(runs, 1, 2))


def test_plan_units_keeps_a_batch_of_big_runs_within_the_recording_bound(tmp_path):
    exp_file = tmp_path / "big.toml"
    exp_file.write_text('name = "big"\nscenarios = ["v-straight"]\nseeds = ' + str(list(range(30))) +
                        '\n[set]\nformation = "v:50"\nduration_s = 50.0\n')
    runs = load_experiment(str(exp_file)).runs()
    bound = max_runs(scenario_for(runs[0]))
    assert 1 < bound < 30  # 101 UAVs x 2500 ticks: a batch of 48 would record over the bound
    units = plan_units(runs, 48, 1)
    assert all(len(u) <= bound for u in units) and sum(len(u) for u in units) == 30
    assert len(units) == -(-30 // bound)


def test_a_batched_sweep_writes_the_results_csv_of_one_run_at_a_time(tmp_path):
    exp_file = tmp_path / "e.toml"
    exp_file.write_text('name = "mix"\nscenarios = ["v-straight", "hex-circle"]\nseeds = [1, 2]\n'
                        '[set]\nduration_s = 10.0\n[grid]\n"faults.delay_ms" = [0.0, 200.0]\n'
                        '"faults.loss" = [0.0, 0.3]\n"faults.corrupt" = [0.0, 0.1]\n')
    exp = load_experiment(str(exp_file))
    one = run_experiment(exp, tmp_path / "one", jobs=2, progress=False, figures=False, batch=1)
    many = run_experiment(exp, tmp_path / "many", jobs=2, progress=False, figures=False, batch=8)
    assert one.read_bytes() == many.read_bytes()
    with open(many) as fh:
        assert len(list(csv.DictReader(fh))) == 32
    stored = [json.loads(p.read_text()) for p in (tmp_path / "many" / "runs").glob("*.json")]
    assert max(r.get("batch", 1) for r in stored) > 1  # some were batched


def test_bad_batch_option_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "swarm", "experiment", "delay-loss", "--batch", "0",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--batch" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
