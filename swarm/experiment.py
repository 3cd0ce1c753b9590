"""Experiments: a grid of scenarios x fault (or any scenario) parameters x seeds.

``swarm experiment FILE|NAME [--jobs N] [--engine ...] [--out DIR]`` runs every
combination in parallel with a progress bar. Each finished run is written
atomically to ``<out>/runs/<run id>.json``, so an interrupted sweep loses no
finished run and a rerun skips them. At the end it writes ``results.csv`` (one
row per run) and the figures.

Experiment file::

    name = "mini"
    scenarios = ["v-straight"]   # built-in names or paths
    seeds = [1, 2]
    engine = "inproc"
    [set]                        # optional fixed overrides (dotted keys)
    duration_s = 30.0
    [grid]                       # every combination; keys are dotted scenario keys
    "faults.delay_ms" = [0, 100, 300]
    "faults.loss" = [0.0, 0.1]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import threading
import tomllib
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from tqdm import tqdm

from swarm.cluster import CONNECT_TIMEOUT_S, ClusterSpec
from swarm.core.config import Scenario, apply_overrides, load_scenario_data, scenario_from_dict
from swarm.core.enums import ENGINES, Engine
from swarm.core.errors import ConfigError, SwarmError
from swarm.core.formation import read_toml
from swarm.engines.multirun import DEFAULT_BATCH
from swarm.output.results import replacing, summarize, write_results
from swarm.output.rundir import probe_dir
from swarm.run import run
from swarm.runtime.lifecycle import PARENT_ENV, die_with_parent


@dataclass
class Experiment:
    name: str
    scenarios: list[str]
    seeds: list[int]
    engine: str = "inproc"
    grid: dict[str, list[Any]] = field(default_factory=dict)
    fixed: dict[str, Any] = field(default_factory=dict)
    source: str = "<built-in>"
    base_dir: str = "."

    def runs(self) -> list[dict[str, Any]]:
        keys = list(self.grid)
        out = []
        for scen in self.scenarios:
            for combo in itertools.product(*(self.grid[k] for k in keys)):
                params = dict(zip(keys, combo, strict=True))
                for seed in self.seeds:
                    spec = {"scenario": scen, "params": params, "seed": seed, "engine": self.engine,
                            "fixed": self.fixed}
                    spec["run_id"] = run_id(spec)
                    out.append(spec)
        return out


def run_id(spec: dict[str, Any]) -> str:
    """The id of one run of a sweep (a grid point and a seed): stable across reruns, the
    name of its stored result and ``results.csv``'s ``run_id``."""
    key = json.dumps({k: spec[k] for k in ("scenario", "params", "seed", "engine", "fixed")},
                     sort_keys=True)
    stem = Path(spec["scenario"]).stem
    return f"{stem}-s{spec['seed']}-{hashlib.sha1(key.encode()).hexdigest()[:12]}"


def builtin_experiments() -> list[str]:
    files = resources.files("swarm") / "data" / "experiments"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_experiment(ref: str, engine: str | None = None) -> Experiment:
    if ref in builtin_experiments():
        text = (resources.files("swarm") / "data" / "experiments" / f"{ref}.toml").read_text()
        data, src, base = tomllib.loads(text), f"<built-in {ref}>", "."
    else:
        path = Path(ref)
        if not path.suffix and not path.exists():
            raise ConfigError(ref, "", f"no such experiment (built-ins: {', '.join(builtin_experiments())})")
        data, src, base = read_toml(path), str(path), str(path.parent)
    allowed = {"name", "scenarios", "seeds", "engine", "grid", "set"}
    for k in data:
        if k not in allowed:
            raise ConfigError(src, k, f"unknown key (expected one of: {', '.join(sorted(allowed))})")
    scen = data.get("scenarios")
    if not isinstance(scen, list) or not scen or not all(isinstance(s, str) for s in scen):
        raise ConfigError(src, "scenarios", "must be a non-empty list of scenario names or paths")
    seeds = data.get("seeds", [1])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise ConfigError(src, "seeds", "must be a non-empty list of non-negative integers")
    eng = str(Engine.parse(engine or data.get("engine", "inproc"), src))
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError(src, "grid", "must be a table of dotted keys to lists")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(src, f"grid.{k}", "must be a non-empty list of values")
    fixed = data.get("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError(src, "set", "must be a table")
    name = data.get("name", Path(src).stem)
    scen = [s if s.startswith("<") or not s.endswith(".toml") or Path(s).is_absolute()
            else str(Path(base) / s) for s in scen]
    exp = Experiment(str(name), scen, seeds, eng, grid, _flatten(fixed), src, base)
    runs = exp.runs()
    for spec in (runs[0], runs[-1]):  # validate up front: the grid's corners...
        scenario_for(spec, source=src)
    for k, vals in grid.items():  # ... and every value of every key once
        for v in vals:
            scenario_for({**runs[0], "params": {**runs[0]["params"], k: v}}, source=src)
    return exp


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def scenario_for(spec: dict[str, Any], source: str = "experiment") -> Scenario:
    """The scenario of one run of a sweep, validated with its formation; an invalid value is
    blamed on the experiment file ``source`` and the key."""
    data, src, base = load_scenario_data(spec["scenario"])
    ov = list(spec.get("fixed", {}).items()) + list(spec["params"].items()) + [("seed", spec["seed"])]
    try:
        s = scenario_from_dict(apply_overrides(data, ov), src, base)
        s.flight_formation  # noqa: B018 - loads and validates the formation (held)
    except ConfigError as e:
        raise ConfigError(source, e.key, f"{e.message} (in {e.source})") from None
    return s


def execute(spec: dict[str, Any], scenario: Scenario | None = None) -> dict[str, Any]:
    """Run one grid point (in a worker process) and return its summary row; ``scenario``:
    the run's scenario already resolved (a cluster's workers get it from the submitting
    host, which reads the files), else read here. On a Dask worker the stored result
    also says which worker ran it (``worker``, its address, and ``worker_pid``; not
    columns of results.csv)."""
    s = scenario if scenario is not None else scenario_for(spec)
    if threading.current_thread() is not threading.main_thread() and spec["engine"] != str(Engine.INPROC):
        row = _run_in_child(spec, s)  # a Dask worker's thread: the runtime needs a main thread
    else:
        row = _row(spec, s)
    out = {"spec": spec, "row": row}
    if scenario is not None:
        _stamp_worker(out)
    return out


def _stamp_worker(out: dict[str, Any]) -> None:
    """A stored result run on a Dask worker says which one (not columns of results.csv)."""
    from swarm.cluster import worker_address

    out["worker"], out["worker_pid"] = worker_address(), os.getpid()


def execute_batch(specs: list[dict[str, Any]], scenarios: list[Scenario], remote: bool = False
                  ) -> list[dict[str, Any]]:
    """Run several grid points of one batch key as one batch of runs
    (:func:`swarm.engines.multirun.run_batch`; each row is the one :func:`execute` gives
    it) and return their stored results. ``remote``: on a Dask worker (the results say
    which one)."""
    from swarm.engines.multirun import run_batch
    from swarm.output.rundir import metrics_document

    results = run_batch(scenarios)
    outs = []
    for spec, r in zip(specs, results, strict=True):
        out = {"spec": spec, "row": summarize(spec, metrics_document(r)), "batch": len(specs)}
        if remote:
            _stamp_worker(out)
        outs.append(out)
    return outs


def plan_units(todo: list[dict[str, Any]], batch: int, slots: int,
               scenario: Callable[[dict[str, Any]], Scenario] = scenario_for) -> list[list[dict[str, Any]]]:
    """The units of work of a sweep: runs that can share a batch
    (:func:`swarm.engines.multirun.batch_key`, in-process engine only) in batches of at
    most ``batch`` (fewer, of equal size, so that ``slots`` units can be in flight: every
    worker has work; and fewer for big runs, whose batch's recording would pass
    :data:`swarm.engines.multirun.MAX_RECORDING_BYTES`), every other run alone; in the
    order of ``todo`` (by first run). ``scenario``: how a run's scenario is resolved."""
    if batch <= 1:
        return [[spec] for spec in todo]
    from swarm.engines.multirun import batch_key, max_runs

    groups: dict[str, list[dict[str, Any]]] = {}
    bound: dict[int, int] = {}  # a group's most runs a batch (by id of its list): its recording's size
    units: list[list[dict[str, Any]]] = []
    for spec in todo:
        s = scenario(spec) if spec["engine"] == str(Engine.INPROC) else None
        key = batch_key(s) if s is not None else None
        if key is None or s is None:
            units.append([spec])
        else:
            if key not in groups:
                groups[key] = []
                units.append(groups[key])  # placed where its first run is
                bound[id(groups[key])] = max_runs(s)
            groups[key].append(spec)
    size = max(1, min(batch, math.ceil(len(todo) / max(1, slots))))
    out: list[list[dict[str, Any]]] = []
    for u in units:
        n = math.ceil(len(u) / min(size, bound.get(id(u), size)))
        step = math.ceil(len(u) / n)
        out.extend(u[i:i + step] for i in range(0, len(u), step))
    return out


def _row(spec: dict[str, Any], s: Scenario) -> dict[str, Any]:
    """Fly one run of a sweep (nothing written) and summarize it as its results.csv row."""
    return summarize(spec, run(s, Engine(spec["engine"]), None, argv=["experiment"]).doc)


def _run_in_child(spec: dict[str, Any], s: Scenario) -> dict[str, Any]:
    """One run of a multi-process engine in a child process of its own (whose launcher
    starts and stops the run's router, world and agents, on this host): the summary row."""
    # the child gets SIGTERM when this worker goes (die_with_parent), and stops the run
    r = subprocess.run([sys.executable, "-c", "from swarm.experiment import _child_main; _child_main()"],
                       input=pickle.dumps((spec, s)), capture_output=True, check=False,
                       env={**os.environ, PARENT_ENV: str(os.getpid())})
    if r.returncode != 0:
        tail = r.stderr.decode(errors="replace").strip().splitlines()
        raise SwarmError(f"the run's process exited with {r.returncode}: {tail[-1] if tail else ''}")
    return json.loads(r.stdout)  # type: ignore[no-any-return]


def _child_main() -> None:
    """:func:`_run_in_child`'s child: (spec, scenario) pickled on stdin, the row on stdout."""
    die_with_parent()
    spec, s = pickle.loads(sys.stdin.buffer.read())
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries the row only
        row = _row(spec, s)
    sys.stdout.write(json.dumps(row))


def _store(path: Path, result: dict[str, Any]) -> None:
    with replacing(path, path.with_suffix(f".tmp-{os.getpid()}")) as tmp:
        tmp.write_text(json.dumps(result, sort_keys=True))


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C


def run_experiment(exp: Experiment, out: Path, jobs: int = 2, progress: bool = True,
                   figures: bool = True, cluster: ClusterSpec | None = None,
                   batch: int = DEFAULT_BATCH) -> Path:
    """Run (or resume) an experiment into ``out`` on a local pool of ``jobs`` processes, or
    on a Dask ``cluster`` (:mod:`swarm.cluster`); returns the path of results.csv.
    ``batch``: at most this many compatible in-process runs are stepped as one batch
    (:mod:`swarm.engines.multirun`; 1: one run at a time). The results are the same."""
    out = Path(out)
    rundir = out / "runs"
    specs = exp.runs()
    todo = [s for s in specs if not (rundir / f"{s['run_id']}.json").exists()]
    failures: list[str] = []
    with contextlib.ExitStack() as stack:
        # the cluster first: one that cannot be reached leaves no output directory behind
        pool, slots, remote = stack.enter_context(_pool(cluster, jobs)) if todo else (None, None, False)
        rundir.mkdir(parents=True, exist_ok=True)
        (out / "experiment.json").write_text(json.dumps(
            {"name": exp.name, "source": exp.source, "engine": exp.engine, "scenarios": exp.scenarios,
             "seeds": exp.seeds, "grid": exp.grid, "set": exp.fixed}, indent=2))
        if progress or len(todo) < len(specs):
            print(f"{exp.name}: {len(specs) - len(todo)} of {len(specs)} runs already finished, "
                  f"{len(todo)} to run", file=sys.stderr)
        if pool is not None and slots is not None:
            resolved: dict[str, Scenario] = {}  # each run's scenario, read once for the plan and the workers

            def scenario(spec: dict[str, Any]) -> Scenario:
                s = resolved.get(spec["run_id"])
                if s is None:
                    s = resolved[spec["run_id"]] = scenario_for(spec)
                return s

            units = plan_units(todo, batch, slots(), scenario)
            if progress and batch > 1:
                many = [u for u in units if len(u) > 1]
                print(f"{exp.name}: {sum(len(u) for u in many)} runs in {len(many)} batches of up to "
                      f"{max((len(u) for u in many), default=0)}, {len(units) - len(many)} alone",
                      file=sys.stderr)
            bar = stack.enter_context(tqdm(total=len(specs), initial=len(specs) - len(todo), desc=exp.name,
                                           unit="run", disable=not progress, file=sys.stderr,
                                           dynamic_ncols=True))
            _sweep(pool, slots, remote, units, rundir, bar, failures, scenario)
    rows = []
    for spec in specs:
        p = rundir / f"{spec['run_id']}.json"
        if p.exists():
            rows.append(json.loads(p.read_text())["row"])
    csv_path = write_results(out / "results.csv", rows, list(exp.grid))
    if figures and rows:
        from swarm.output.experiment_plots import plot_experiment  # matplotlib: only for figures

        plot_experiment(rows, list(exp.grid), out)
    if failures:
        raise SwarmError(f"{len(failures)} run(s) failed, first: {failures[0]}")
    return csv_path


@contextmanager
def _pool(cluster: ClusterSpec | None, jobs: int) -> Iterator[tuple[Executor, Callable[[], int], bool]]:
    """The executor of a sweep, how many runs to keep in flight, and whether it is a
    cluster's (whose workers get each run's scenario resolved)."""
    if cluster is not None:
        from swarm.cluster import executor

        with executor(cluster) as (pool, threads):
            yield pool, lambda: 2 * threads(), True
            pool.shutdown(wait=True)
        return
    pool = ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_init_worker)
    try:
        yield pool, lambda: 2 * max(1, jobs), False
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _sweep(pool: Executor, slots: Callable[[], int], remote: bool, units: list[list[dict[str, Any]]],
           rundir: Path, bar: tqdm, failures: list[str],  # type: ignore[type-arg]
           scenario: Callable[[dict[str, Any]], Scenario] = scenario_for) -> None:
    """Keep ``slots()`` units (a run, or a batch of runs) in flight; store each finished run
    atomically as its unit completes (on Ctrl-C the outstanding ones are cancelled: every
    finished run is kept)."""
    pending: dict[Future[Any], list[dict[str, Any]]] = {}
    it = iter(units)

    def submit(unit: list[dict[str, Any]]) -> None:
        if len(unit) > 1:
            fut = pool.submit(execute_batch, unit, [scenario(spec) for spec in unit], remote)
        elif remote:
            fut = pool.submit(execute, unit[0], scenario(unit[0]))
        else:
            fut = pool.submit(execute, unit[0])
        pending[fut] = unit

    try:
        for unit in itertools.islice(it, slots()):
            submit(unit)
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                unit = pending.pop(fut)
                try:
                    res = fut.result()
                except Exception as e:  # a failed run (or batch) is reported, the sweep goes on
                    failures.extend(f"{spec['run_id']}: {type(e).__name__}: {e}" for spec in unit)
                else:
                    for r in res if len(unit) > 1 else [res]:
                        _store(rundir / f"{r['spec']['run_id']}.json", r)
                bar.update(len(unit))
            for unit in itertools.islice(it, max(0, slots() - len(pending))):
                submit(unit)
    except BaseException:
        for fut in pending:
            fut.cancel()
        raise


def cmd_experiment(args: argparse.Namespace) -> int:
    exp = load_experiment(args.experiment, engine=args.engine)
    out = Path(args.out or Path("runs") / f"experiment-{exp.name}")
    if out.exists() and not out.is_dir():
        raise ConfigError(str(out), "--out", "exists and is not a directory")
    if args.jobs < 1:
        raise ConfigError("--jobs", "", f"must be >= 1, got {args.jobs}")
    if args.batch < 1:
        raise ConfigError("--batch", "", f"must be >= 1, got {args.batch}")
    if args.cluster_timeout_s <= 0:
        raise ConfigError("--cluster-timeout-s", "", f"must be > 0, got {args.cluster_timeout_s:g}")
    if args.cluster_min_workers < 1:
        raise ConfigError("--cluster-min-workers", "", f"must be >= 1, got {args.cluster_min_workers}")
    cluster = (ClusterSpec.parse(args.cluster, args.cluster_timeout_s, args.cluster_min_workers)
               if args.cluster is not None else None)
    # an existing directory is resumed; a new one is made when the sweep starts (not for a
    # cluster that cannot be reached)
    probe_dir(out if out.is_dir() else out.parent, out, "--out")
    n = len(exp.runs())
    where = f"{args.jobs} jobs" if cluster is None else cluster.describe()
    print(f"{exp.name}: {n} runs ({len(exp.scenarios)} scenarios x "
          f"{math.prod(len(v) for v in exp.grid.values())} grid points x {len(exp.seeds)} seeds), "
          f"engine {exp.engine}, {where} -> {out}", file=sys.stderr)
    try:
        path = run_experiment(exp, Path(out), jobs=args.jobs, progress=not args.no_progress,
                              figures=not args.no_figures, cluster=cluster, batch=args.batch)
    except KeyboardInterrupt:
        done = len(list((out / "runs").glob("*.json"))) if (out / "runs").is_dir() else 0
        print(f"swarm: interrupted (Ctrl-C): every run in flight cancelled; {done} finished "
              f"run(s) kept in {out / 'runs'} (rerun the same command to resume)", file=sys.stderr)
        return 128 + int(signal.SIGINT)
    with open(path, newline="") as fh:
        verdicts = Counter(r["verdict"] for r in csv.DictReader(fh))
    print(f"results: {path} (verdicts: " + ", ".join(f"{verdicts[v]} {v}" for v in ("ok", "degraded", "failed")
                                                    if verdicts[v]) + ")")
    if verdicts["failed"]:  # the table is written, but some of its rows are not to be trusted
        print(f"swarm: error: {verdicts['failed']} run(s) ended with the verdict failed (column verdict_reasons "
              f"of {path})", file=sys.stderr)
        return 1
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("experiment", help="run a grid of scenarios x parameters x seeds")
    p.add_argument("experiment", help="built-in experiment name or experiment TOML path")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (local pool)")
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="run on Dask: a scheduler's address (tcp://HOST:8786) or local[:N] "
                        "(a LocalCluster of N workers); needs the [cluster] extra")
    p.add_argument("--cluster-timeout-s", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
                   help="give up on a scheduler that does not answer, or lacks its workers, within S s")
    p.add_argument("--cluster-min-workers", type=int, default=1, metavar="N",
                   help="wait for N workers on the scheduler before submitting runs (default 1)")
    p.add_argument("--engine", choices=ENGINES, default=None)
    p.add_argument("--batch", type=int, default=DEFAULT_BATCH, metavar="R",
                   help=f"step at most R compatible in-process runs as one vectorized batch (default "
                        f"{DEFAULT_BATCH}; 1: one run at a time); the results are the same")
    p.add_argument("--out", type=Path, default=None, help="output directory (resumable)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=cmd_experiment)
