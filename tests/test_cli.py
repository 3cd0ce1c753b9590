"""The CLI: a run directory, determinism, and one clear line for every kind of bad input."""

import json
import subprocess
import sys

import pytest

from swarm.cli import main

FORMATION = """
name = "diamond"
[[uav]]
id = 1
slot = [0.0, 0.0]
[[uav]]
id = 2
slot = [-8.0, 6.0]
leaders = [1]
[[uav]]
id = 3
slot = [-8.0, -6.0]
leaders = [1]
[[uav]]
id = 4
slot = [-16.0, 0.0]
leaders = [2, 3]
"""

SCENARIO = """
name = "diamond-straight"
formation = "diamond.toml"
duration_s = 6.0
seed = 1
dt_s = 0.02
[leader]
trajectory = "straight"
speed_mps = 2.0
start = [0.0, 0.0]
heading_rad = 0.0
[control]
kp = 3.0
[avoidance]
d_safe_m = 3.0
[[obstacle]]
shape = "circle"
center = [30.0, 20.0]
radius_m = 2.0
"""


def write_case(tmp_path, scenario=SCENARIO, formation=FORMATION):
    (tmp_path / "diamond.toml").write_text(formation)
    p = tmp_path / "scen.toml"
    p.write_text(scenario)
    return p


def run_cli(args, capsys):
    code = main(args)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_run_writes_complete_directory(tmp_path, capsys):
    scen = write_case(tmp_path)
    out = tmp_path / "run"
    code, stdout, _ = run_cli(["run", str(scen), "--out", str(out), "--no-record"], capsys)
    assert code == 0
    for name in ("metrics.json", "timeseries.csv", "trajectories.png", "errors.png", "config.toml", "run.json"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    for key in ("scenario", "engine", "seed", "duration_s", "convergence_time_s", "collisions",
                "min_interagent_distance_m", "uav"):
        assert key in m
    assert m["engine"] == "inproc" and set(m["uav"]) == {"1", "2", "3", "4"}
    for u in m["uav"].values():
        for key in ("leaders", "layer", "max_deviation_m", "final_deviation_m", "min_clearance_m",
                    "avoidance_intervals", "maintenance_intervals"):
            assert key in u
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    for col in ("t_s", "uav", "x_m", "y_m", "psi_rad", "mode", "slot_x_m", "slot_y_m", "deviation_m"):
        assert col in header
    rows = (out / "timeseries.csv").read_text().splitlines()[1:]
    assert len(rows) == 4 * 300  # one row per UAV per step, leader included
    assert str(out) in stdout
    assert not list(tmp_path.glob(".*partial*"))


def test_same_seed_identical_outputs_different_seed_differs(tmp_path, capsys):
    scen = write_case(tmp_path)
    outs = []
    for k, seed in enumerate((5, 5, 6)):
        out = tmp_path / f"r{k}"
        assert run_cli(["run", str(scen), "--seed", str(seed), "--out", str(out), "--no-figures",
                        "--no-record"], capsys)[0] == 0
        outs.append(out)
    a, b, c = ((o / "timeseries.csv").read_bytes() for o in outs)
    assert a == b
    assert (outs[0] / "metrics.json").read_bytes() == (outs[1] / "metrics.json").read_bytes()
    first = lambda data: data.splitlines()[1:5]  # noqa: E731 - the initial states, tick 0
    assert first(a) != first(c)


def test_set_override_and_no_maintenance(tmp_path, capsys):
    scen = write_case(tmp_path)
    out = tmp_path / "r"
    code, _, _ = run_cli(["run", str(scen), "--out", str(out), "--set", "duration_s=2.0",
                          "--set", "control.kp=2.5", "--no-maintenance", "--no-figures", "--no-record"], capsys)
    assert code == 0
    cfg = (out / "config.toml").read_text()
    assert "kp = 2.5" in cfg and "maintenance = false" in cfg and "duration_s = 2.0" in cfg


def _bad(tmp_path, scenario=SCENARIO, formation=FORMATION):
    return write_case(tmp_path, scenario, formation)


BAD_SCENARIOS = [
    ("toml-syntax", SCENARIO.replace('name = "diamond-straight"', 'name = "diamond'), "scen.toml", ""),
    ("unknown-key", SCENARIO.replace("kp = 3.0", "kp = 3.0\nkq = 1.0"), "scen.toml", "control.kq"),
    ("negative-gain", SCENARIO.replace("kp = 3.0", "kp = -1.0"), "scen.toml", "control.kp"),
    ("negative-limit", SCENARIO.replace("d_safe_m = 3.0", "d_safe_m = -3.0"), "scen.toml", "avoidance.d_safe_m"),
    ("nan", SCENARIO.replace("kp = 3.0", "kp = nan"), "scen.toml", "control.kp"),
    ("inf", SCENARIO.replace("speed_mps = 2.0", "speed_mps = inf"), "scen.toml", "leader.speed_mps"),
    ("nan-list", SCENARIO.replace("center = [30.0, 20.0]", "center = [30.0, nan]"), "scen.toml", "obstacle[0].center"),
    ("missing-formation-file", SCENARIO.replace('"diamond.toml"', '"nope.toml"'), "nope.toml", ""),
    ("bad-shape", SCENARIO.replace('shape = "circle"', 'shape = "blob"'), "scen.toml", "obstacle[0].shape"),
]

BAD_FORMATIONS = [
    ("missing-id", FORMATION.replace("id = 3\n", "", 1), "uav[2].id"),
    ("duplicate-id", FORMATION.replace("id = 3", "id = 2"), "uav[2].id"),
    ("leader-cycle", FORMATION.replace("id = 2\nslot = [-8.0, 6.0]\nleaders = [1]",
                                       "id = 2\nslot = [-8.0, 6.0]\nleaders = [4]"), "leaders"),
    ("zero-leaders", FORMATION.replace("slot = [-8.0, -6.0]\nleaders = [1]", "slot = [-8.0, -6.0]"),
     "uav[id=3].leaders"),
    ("empty-leaders", FORMATION.replace("slot = [-8.0, -6.0]\nleaders = [1]",
                                        "slot = [-8.0, -6.0]\nleaders = []"), "uav[id=3].leaders"),
    ("three-leaders", FORMATION.replace("leaders = [2, 3]", "leaders = [1, 2, 3]"), "uav[id=4].leaders"),
    ("undefined-leader", FORMATION.replace("leaders = [2, 3]", "leaders = [2, 9]"), "uav[id=4].leaders"),
    ("not-localizable", FORMATION.replace("leaders = [2, 3]", 'leaders = [2]\nconstraint = "bearing"'),
     "uav[id=4]"),
    ("nan-slot", FORMATION.replace("slot = [-16.0, 0.0]", "slot = [-16.0, nan]"), "uav[id=4].slot"),
    ("unknown-uav-key", FORMATION.replace("id = 4", "id = 4\nmass = 2.0"), "uav[3].mass"),
]


@pytest.mark.parametrize("case,scenario,fname,key", BAD_SCENARIOS, ids=[c[0] for c in BAD_SCENARIOS])
def test_bad_scenario_exit_2_one_line(tmp_path, capsys, case, scenario, fname, key):
    scen = _bad(tmp_path, scenario=scenario)
    out = tmp_path / "never"
    code, stdout, err = run_cli(["run", str(scen), "--out", str(out)], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fname in lines[0] and key in lines[0], err
    assert "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


@pytest.mark.parametrize("case,formation,key", BAD_FORMATIONS, ids=[c[0] for c in BAD_FORMATIONS])
def test_bad_formation_exit_2_names_file_and_key(tmp_path, capsys, case, formation, key):
    scen = _bad(tmp_path, formation=formation)
    out = tmp_path / "never"
    code, _, err = run_cli(["run", str(scen), "--out", str(out)], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "diamond.toml" in lines[0] and key in lines[0], err
    assert not out.exists()


def test_missing_scenario_file_and_bad_override(tmp_path, capsys):
    code, _, err = run_cli(["run", str(tmp_path / "none.toml")], capsys)
    assert code == 2 and "none.toml" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(["run", "v-straight", "--set", "control.kp=-2", "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "control.kp" in err
    assert not (tmp_path / "x").exists()


def test_real_process_bad_input_no_traceback(tmp_path):
    scen = _bad(tmp_path, scenario=SCENARIO.replace("kp = 3.0", "kp = -1.0"))
    p = subprocess.run([sys.executable, "-m", "swarm", "run", str(scen), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and "control.kp" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_check_reports_and_exit_status(tmp_path, capsys):
    code, out, _ = run_cli(["check", "hexagon", "--json"], capsys)
    assert code == 0
    rep = json.loads(out)
    assert rep["with_virtual_leaders"]["localizable"] is True
    assert rep["classical_single_leader"]["localizable"] is False
    bad = tmp_path / "bad.toml"
    bad.write_text(FORMATION.replace("leaders = [2, 3]", 'leaders = [2]\nconstraint = "bearing"'))
    code, out, err = run_cli(["check", str(bad)], capsys)
    assert code == 1 and "not bearing-localizable" in err
    code, _, err = run_cli(["check", str(tmp_path / "missing.toml")], capsys)
    assert code == 2 and "missing.toml" in err


def test_builtin_list(capsys):
    code, out, _ = run_cli(["list"], capsys)
    assert code == 0 and "hex-circle" in out and "hexagon" in out


def test_out_exists_refused(tmp_path, capsys):
    out = tmp_path / "exists"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, _, err = run_cli(["run", "v-straight", "--out", str(out)], capsys)
    assert code == 2 and "already exists" in err
    assert (out / "keep.txt").read_text() == "mine"


def test_summary_of_a_large_formation_lists_its_worst_uavs(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    """Beyond SUMMARY_ROWS UAVs the summary lists those longest within d_safe, then those
    deviating most, in formation order (every UAV stays in metrics.json); the d_safe line
    counts every UAV within it."""
    from swarm.cli import SUMMARY_ROWS, print_summary

    n = SUMMARY_ROWS + 30

    def uav(i: int) -> dict[str, object]:
        return {"leaders": [i - 1] if i > 1 else [], "layer": i - 1, "max_deviation_m": float(i % 7),
                "final_deviation_m": 0.1, "min_clearance_m": 9.0, "below_d_safe_s": 0.5 if i in (3, 44) else 0.0,
                "avoidance_intervals": [], "maintenance_intervals": []}

    doc = {"scenario": "v-straight", "engine": "inproc", "seed": 1, "convergence_time_s": None,
           "collisions": 0, "min_interagent_distance_m": 5.0, "d_safe_m": 3.0,
           "uav": {str(i): uav(i) for i in range(1, n + 1)}}
    print_summary(doc, tmp_path)
    lines = capsys.readouterr().out.splitlines()
    rows = [ln.split() for ln in lines if ln[:4].strip().isdigit()]
    ids = [int(r[0]) for r in rows]
    assert len(ids) == SUMMARY_ROWS and ids == sorted(ids)
    assert {3, 44} <= set(ids)  # within d_safe first
    # then the largest deviations: 7 UAVs at 6 m, 7 at 5 m, 4 of the 7 at 4 m
    assert sorted(float(r[3]) for r in rows if int(r[0]) not in (3, 44)) == [4.0] * 4 + [5.0] * 7 + [6.0] * 7
    assert f"the {SUMMARY_ROWS} of {n} UAVs" in lines[1]
    assert any(ln.startswith("< closer") and "UAV 3 " in ln and "UAV 44 " in ln for ln in lines)
