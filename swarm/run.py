"""One entry for a run in any engine: ``swarm run`` and ``swarm experiment`` call :func:`run`.

The in-process engine (:func:`swarm.engines.inproc.run_inprocess`) and the multi-process
ones (:func:`swarm.runtime.launch.run_multiprocess`) end in the same run directory
(:mod:`swarm.output.rundir`); :func:`run` checks the output before any work, picks the
engine, and says where the directory went.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.core.config import Scenario
from swarm.core.enums import Engine
from swarm.core.errors import ConfigError
from swarm.engines.inproc import run_inprocess
from swarm.output.rundir import check_out_dir, metrics_document, write_run_dir
from swarm.runtime.launch import run_multiprocess


@dataclass
class Outcome:
    """A finished run: its metrics document (``metrics.json``) and its run directory
    (None when none was asked for)."""

    doc: dict[str, Any]
    out: Path | None


def run(s: Scenario, engine: Engine, out: Path | None, *, argv: list[str] | None = None,
        figures: bool = True, record: bool = True, rerun: str | None = None,
        timeout_s: float = 60.0, on_start: Callable[[], None] | None = None,
        secure: bool = True, agents_per_process: int = 1, wire: str = "per-uav",
        routers: int = 1) -> Outcome:
    """Fly ``s`` in ``engine`` and write its run directory at ``out`` (new or empty; it is
    checked before any work). ``out=None`` writes nothing (a sweep keeps the metrics only).
    ``rerun`` (spawn, serve, save) starts a live monitor beside a multi-process run;
    ``on_start`` is called once the options are checked, as the run starts; ``secure``
    (multi-process) protects the run's router with keys made for the run;
    ``agents_per_process`` (multi-process) composes that many UAV agents in each agent
    process; ``wire`` (multi-process) ``batched`` sends each agent process one message per
    tick each way (docs/PROTOCOL.md, "Batched wire"); ``routers`` (multi-process) starts
    that many routers connected to each other, every process failing over between them
    (docs/PROTOCOL.md, "Several routers")."""
    argv = list(argv or [])
    if wire != "per-uav" and not engine.multiprocess:
        raise ConfigError("--wire", wire, "needs --engine lockstep or realtime (the in-process engine has no wire)")
    if agents_per_process != 1:
        if not engine.multiprocess:
            raise ConfigError("--agents-per-process", str(agents_per_process),
                              "needs --engine lockstep or realtime (the in-process engine flies every UAV "
                              "in one process already)")
        if agents_per_process < 1:
            raise ConfigError("--agents-per-process", str(agents_per_process), "must be at least 1")
        if s.faults is not None and s.faults.processes:
            raise ConfigError("--agents-per-process", str(agents_per_process),
                              "[[faults.process]] kills and restarts one UAV's process: not with "
                              "composed agents (use 1)")
    if routers != 1 and not engine.multiprocess:
        raise ConfigError("--routers", str(routers), "needs --engine lockstep or realtime (the in-process "
                          "engine has no router)")
    if rerun is not None and not engine.multiprocess:
        raise ConfigError("--rerun", "", "needs --engine lockstep or realtime (the in-process engine "
                          "finishes before a viewer is up; it saves recording.rrd: open it with "
                          "`rerun <run dir>/recording.rrd`)")
    if out is not None:
        check_out_dir(Path(out))
    if on_start is not None:
        on_start()
    if engine is Engine.INPROC:
        r = run_inprocess(s)
        if out is None:
            return Outcome(metrics_document(r), None)
        writers = []
        if record:
            from swarm.output.recording import rrd_writer  # rerun: loaded only to record

            writers.append(rrd_writer())
        return Outcome(metrics_document(r), write_run_dir(r, Path(out), argv, figures=figures,
                                                          writers=writers))
    if out is None:
        with tempfile.TemporaryDirectory() as td:
            doc = run_multiprocess(s, engine=engine, out=Path(td) / "run", argv=argv, figures=False,
                                   record=False, rerun=rerun, timeout_s=timeout_s, secure=secure,
                                   agents_per_process=agents_per_process, wire=wire, routers=routers)
        doc.pop("run_dir")
        return Outcome(doc, None)
    doc = run_multiprocess(s, engine=engine, out=Path(out), argv=argv, figures=figures, record=record,
                           rerun=rerun, timeout_s=timeout_s, secure=secure,
                           agents_per_process=agents_per_process, wire=wire, routers=routers)
    return Outcome(doc, Path(doc.pop("run_dir")))
