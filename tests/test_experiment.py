"""Experiments: grid expansion, results.csv, resumability, and the trends faults must show."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from swarm.core.errors import ConfigError
from swarm.experiment import load_experiment, run_experiment
from swarm.output.results import replacing

MINI = """
name = "mini"
scenarios = ["v-straight"]
seeds = [1, 2]
engine = "inproc"
[set]
duration_s = 12.0
[grid]
"faults.delay_ms" = [0, 100, 300]
"faults.loss" = [0.0, 0.1]
"""


def write(tmp_path, text, name="exp.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def read_rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_grid_expansion_and_results_columns(tmp_path):
    exp = load_experiment(str(write(tmp_path, MINI)))
    assert len(exp.runs()) == 1 * 3 * 2 * 2
    assert len({r["run_id"] for r in exp.runs()}) == 12
    path = run_experiment(exp, tmp_path / "out", jobs=2, progress=False)
    rows = read_rows(path)
    assert len(rows) == 12
    for col in ("faults.delay_ms", "faults.loss", "scenario", "seed", "max_deviation_m",
                "mean_deviation_m", "convergence_time_s", "collisions", "min_interagent_distance_m"):
        assert col in rows[0], col
    assert {r["faults.delay_ms"] for r in rows} == {"0", "100", "300"}
    for fig in ("deviation_vs_delay.png", "deviation_vs_loss.png", "heatmap_delay_loss.png"):
        assert (tmp_path / "out" / fig).stat().st_size > 0


def test_bad_experiment_files_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="grid.faults.loss"):
        load_experiment(str(write(tmp_path, MINI.replace("[0.0, 0.1]", "0.1"))))
    with pytest.raises(ConfigError, match="faults.loss"):
        load_experiment(str(write(tmp_path, MINI.replace("[0.0, 0.1]", "[0.0, 1.5]"))))
    with pytest.raises(ConfigError, match="seeds"):
        load_experiment(str(write(tmp_path, MINI.replace("seeds = [1, 2]", "seeds = []"))))
    with pytest.raises(ConfigError, match="colour"):
        load_experiment(str(write(tmp_path, MINI + "\ncolour = 1\n")))


def test_interrupted_sweep_resumes_and_skips_finished(tmp_path):
    exp_file = write(tmp_path, MINI.replace("duration_s = 12.0", "duration_s = 20.0"))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "experiment", str(exp_file), "--jobs", "1",
                             "--out", str(out), "--no-progress", "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    runs = out / "runs"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if runs.exists() and len(list(runs.glob("*.json"))) >= 2:
            break
        time.sleep(0.05)  # polling a condition, not waiting for a fixed time
    assert proc.poll() is None, "finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    done = {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    assert 2 <= len(done) < 12
    assert not list(runs.glob("*.tmp*"))
    p2 = subprocess.run([sys.executable, "-m", "swarm", "experiment", str(exp_file), "--jobs", "2",
                         "--out", str(out), "--no-progress", "--no-figures"],
                        capture_output=True, text=True, timeout=300, env=env)
    assert p2.returncode == 0, p2.stderr
    assert f"{len(done)} of 12 runs already finished" in p2.stderr
    for name, mt in done.items():
        assert (runs / name).stat().st_mtime_ns == mt  # finished runs were not redone
    rows = read_rows(out / "results.csv")
    assert len(rows) == 12
    assert {r["verdict"] for r in rows} == {"ok"} and {r["verdict_reasons"] for r in rows} == {""}
    assert "(verdicts: 12 ok)" in p2.stdout


def _median_by(rows, key, metric):
    vals = {}
    for r in rows:
        vals.setdefault(float(r[key]), []).append(float(r[metric]))
    return [np.median(vals[k]) for k in sorted(vals)]


def test_deviation_grows_with_delay(tmp_path):
    text = """
name = "delay"
scenarios = ["straight-clear", "hex-straight"]
seeds = [1, 2, 3]
[set]
duration_s = 45.0
[grid]
"faults.delay_ms" = [0, 150, 400]
"""
    rows = read_rows(run_experiment(load_experiment(str(write(tmp_path, text))), tmp_path / "o",
                                    jobs=2, progress=False, figures=False))
    for scen in ("straight-clear", "hex-straight"):
        sel = [r for r in rows if r["scenario"] == scen]
        for metric in ("mean_deviation_clear_m", "max_deviation_clear_m"):
            m = _median_by(sel, "faults.delay_ms", metric)
            assert m[0] < m[1] < m[2], (scen, metric, m)


def test_deviation_grows_with_depth_under_noise(tmp_path):
    text = """
name = "depth"
scenarios = ["straight-clear"]
seeds = [1, 2, 3]
[set]
duration_s = 20.0
"faults.noise_pos_m" = 0.3
[grid]
formation = ["v:5"]
"""
    rows = read_rows(run_experiment(load_experiment(str(write(tmp_path, text))), tmp_path / "o",
                                    jobs=2, progress=False, figures=False))
    per_layer = [np.median([float(r[f"max_deviation_layer{L}_m"]) for r in rows]) for L in range(1, 6)]
    assert all(a < b for a, b in zip(per_layer, per_layer[1:], strict=False)), per_layer


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    """A stored run and results.csv are written whole or not at all: a Ctrl-C while the
    temporary is written leaves the file as it was and removes the temporary (one was seen
    left beside the runs when the Ctrl-C of a sweep came between the write and the rename)."""
    path, tmp = tmp_path / "run.json", tmp_path / "run.tmp-1"
    with replacing(path, tmp) as t:
        t.write_text("old")
    assert path.read_text() == "old" and not tmp.exists()
    with pytest.raises(KeyboardInterrupt), replacing(path, tmp) as t:
        t.write_text("half")
        raise KeyboardInterrupt
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]
