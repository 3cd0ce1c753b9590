"""Sweeps on Dask (``swarm experiment --cluster``): real clusters on loopback (a
``LocalCluster`` of worker processes, and a ``dask scheduler`` with ``dask worker``
processes as their docs start them), no mock: the same results.csv as the local pool, a
worker killed mid-sweep, Ctrl-C, resume, and a scheduler that is not there."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
from conftest import child_env, free_port, stop, swarm_cmd, wait_for

pytest.importorskip("distributed")

pytestmark = pytest.mark.slow

MINI = """
name = "mini"
scenarios = ["v-straight"]
seeds = [1, 2, 3]
engine = "{engine}"
[set]
duration_s = {duration}
[grid]
"faults.delay_ms" = [0, 150]
"faults.loss" = [0.0, 0.2]
"""


def experiment(tmp_path: Path, engine: str = "inproc", duration: float = 8.0) -> Path:
    p = tmp_path / f"mini-{engine}.toml"
    p.write_text(MINI.format(engine=engine, duration=duration))
    return p


def sweep_cmd(exp: Path, out: Path, *opts: str) -> list[str]:
    return swarm_cmd("experiment", str(exp), "--out", str(out), "--no-figures", "--no-progress", *opts)


def sweep(exp: Path, out: Path, *opts: str, timeout_s: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(sweep_cmd(exp, out, *opts), env=child_env(), capture_output=True, text=True,
                          timeout=timeout_s)


def start_sweep(exp: Path, out: Path, *opts: str, **popen: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(sweep_cmd(exp, out, *opts), env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **popen)


def stored(out: Path) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]


def n_stored(out: Path) -> int:
    return len(list((out / "runs").glob("*.json")))


@pytest.fixture(scope="module")
def pool_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """results.csv of the in-process sweep on the local pool (the reference)."""
    d = tmp_path_factory.mktemp("pool")
    r = sweep(experiment(d), d / "out", "--jobs", "2")
    assert r.returncode == 0, r.stderr
    return d / "out" / "results.csv"


def test_local_cluster_writes_the_local_pools_results(tmp_path: Path, pool_results: Path,
                                                      no_orphans: None) -> None:
    r = sweep(experiment(tmp_path), tmp_path / "out", "--cluster", "local:2")
    assert r.returncode == 0, r.stderr
    assert "a local Dask cluster of 2 workers" in r.stderr
    assert (tmp_path / "out" / "results.csv").read_bytes() == pool_results.read_bytes()
    runs = stored(tmp_path / "out")
    assert len(runs) == 12 and all(str(x["worker"]).startswith("tcp://127.0.0.1:") for x in runs)


def test_lockstep_runs_on_a_cluster_equal_the_local_pool(tmp_path: Path, no_orphans: None) -> None:
    """A multi-process engine on a worker: each run's router, world and agents are started
    by the worker that runs it, and the table is the local pool's."""
    exp = tmp_path / "ls.toml"
    exp.write_text(MINI.format(engine="lockstep", duration=2.0).replace("seeds = [1, 2, 3]", "seeds = [1]")
                   .replace('"faults.loss" = [0.0, 0.2]', ""))
    a = sweep(exp, tmp_path / "pool", "--jobs", "2")
    b = sweep(exp, tmp_path / "cluster", "--cluster", "local:2")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert (tmp_path / "cluster" / "results.csv").read_bytes() == (tmp_path / "pool" / "results.csv").read_bytes()


def _workers_of(proc: subprocess.Popen[str]) -> list[psutil.Process]:
    """The LocalCluster's worker processes: the sweep's children that its nannies spawned."""
    try:
        kids = psutil.Process(proc.pid).children()
    except psutil.NoSuchProcess:
        return []
    out = []
    for k in kids:
        try:
            if "spawn_main" in " ".join(k.cmdline()):
                out.append(k)
        except psutil.Error:  # gone (a zombie) meanwhile
            pass
    return out


def test_worker_killed_mid_sweep_loses_no_run(tmp_path: Path, no_orphans: None) -> None:
    """kill -9 of a worker while runs are in flight: its nanny starts a new one, the
    scheduler gives the lost run to a worker, and the table is complete and the pool's."""
    out = tmp_path / "out"
    slow = experiment(tmp_path, duration=150.0)  # about 1 s a run: one is in flight at the kill
    ref = sweep(slow, tmp_path / "pool", "--jobs", "2")
    assert ref.returncode == 0, ref.stderr
    proc = start_sweep(slow, out, "--cluster", "local:2")
    try:
        wait_for(lambda: len(_workers_of(proc)) == 2 and n_stored(out) >= 1,
                 60, "two workers and a first finished run")
        victim = _workers_of(proc)[0]
        at_kill = n_stored(out)
        victim.kill()
        _, err = proc.communicate(timeout=240)
    finally:
        stop(proc)
    assert proc.returncode == 0, err
    assert not victim.is_running() or victim.status() == psutil.STATUS_ZOMBIE
    assert (out / "results.csv").read_bytes() == (tmp_path / "pool" / "results.csv").read_bytes()
    runs = stored(out)
    assert len(runs) == 12
    # the victim had a run in flight: more were left than the survivor alone was running
    assert at_kill <= 12 - 2
    pids = {x["worker_pid"] for x in runs}
    assert 2 <= len(pids) <= 3  # the two, and the victim's replacement if it came up in time


def test_ctrl_c_keeps_every_finished_run_and_a_rerun_completes(tmp_path: Path, pool_results: Path,
                                                               no_orphans: None) -> None:
    out = tmp_path / "out"
    exp = experiment(tmp_path)
    proc = start_sweep(exp, out, "--cluster", "local:2", start_new_session=True)
    try:
        wait_for(lambda: n_stored(out) >= 2, 60, "two finished runs")
        group = [proc.pid] + [k.pid for k in psutil.Process(proc.pid).children(recursive=True)]
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends: the whole group
        _, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "finished run(s) kept" in err, err
    assert len(err.strip().splitlines()) <= 3, err  # the sweep's header and one line
    wait_for(lambda: not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
                             for p in group), 20, "the sweep's processes to go")
    done = stored(out)  # every stored run is whole (atomic writes)
    assert 2 <= len(done) <= 12 and all("row" in x for x in done)
    assert not list((out / "runs").glob("*.tmp*"))
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    r = sweep(exp, out, "--cluster", "local:2")
    assert r.returncode == 0, r.stderr
    assert f"{len(done)} of 12 runs already finished" in r.stderr
    assert all((out / "runs" / n).stat().st_mtime_ns == t for n, t in mtimes.items())  # not redone
    assert (out / "results.csv").read_bytes() == pool_results.read_bytes()


@pytest.fixture
def scheduler(tmp_path: Path) -> Iterator[str]:
    """``dask scheduler`` and two ``dask worker`` processes on loopback; yields the address."""
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=child_env(), stdout=subprocess.DEVNULL,
                              stderr=open(tmp_path / "scheduler.log", "w"))]  # noqa: SIM115
    try:
        for i in range(2):
            procs.append(subprocess.Popen(
                [str(bindir / "dask"), "worker", addr, "--nworkers", "1", "--nthreads", "1",
                 "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                env=child_env(), stdout=subprocess.DEVNULL,
                stderr=open(tmp_path / f"worker{i}.log", "w")))  # noqa: SIM115
        yield addr
    finally:
        for p in reversed(procs):
            stop(p, 20.0)


def test_a_running_scheduler_and_its_workers(tmp_path: Path, scheduler: str, pool_results: Path) -> None:
    """The multi-host set-up of deploy/README.md on loopback: a scheduler and workers
    started by hand; the client waits for both workers, and the table is the pool's."""
    r = sweep(experiment(tmp_path), tmp_path / "out", "--cluster", scheduler, "--cluster-min-workers", "2")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "results.csv").read_bytes() == pool_results.read_bytes()
    assert len({x["worker"] for x in stored(tmp_path / "out")}) == 2  # both workers ran runs


def test_unreachable_scheduler_is_one_line_and_exit_2(tmp_path: Path) -> None:
    t0 = time.monotonic()
    r = sweep(experiment(tmp_path), tmp_path / "out", "--cluster", f"tcp://127.0.0.1:{free_port()}",
              "--cluster-timeout-s", "2")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("swarm: error:")]
    assert len(lines) == 1 and "--cluster" in lines[0] and "unreachable" in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "out").exists()  # nothing written for a sweep that never started


@pytest.mark.parametrize("bad", [["foo"], ["local:0"], ["local:x"], ["tcp://host"], ["tcp://h:99999"],
                                 ["http://h:1"], ["local", "--cluster-timeout-s", "0"],
                                 ["local", "--cluster-min-workers", "0"]])
def test_bad_cluster_option_is_exit_2(tmp_path: Path, bad: list[str]) -> None:
    r = sweep(experiment(tmp_path), tmp_path / "out", "--cluster", *bad)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("swarm: error: --cluster"), r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()
