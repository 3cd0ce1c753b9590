"""Where a monitor's recording goes: a spawned Rerun viewer, a gRPC server a viewer
connects to, an .rrd file (any of them at once)."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
import rerun as rr
import rerun.blueprint as rrb

from swarm.core.errors import ConfigError, RuntimeFailure
from swarm.monitor import DEFAULT_GRPC_PORT
from swarm.monitor.core import RunSetup
from swarm.output.rerun_log import APP_ID

BIND_WAIT_S = 3.0  # the gRPC server must be listening within this


@dataclass
class Sinks:
    """Where the monitor's recording goes: a spawned viewer, a gRPC server, a file."""

    spawn: bool = False
    serve: bool = False
    save: Path | None = None
    grpc_port: int = DEFAULT_GRPC_PORT  # --serve: 0 lets the OS choose
    bind: str = "0.0.0.0"  # --serve: address the gRPC server listens on
    web_port: int | None = None  # --serve: also serve the web viewer here (0: any)
    viewer_port: int = DEFAULT_GRPC_PORT  # --spawn: the spawned viewer's port

    def check(self) -> None:
        if self.spawn and self.serve:
            raise ConfigError("swarm monitor", "--spawn/--serve", "choose one of them")
        if not (self.spawn or self.serve or self.save):
            raise ConfigError("swarm monitor", "mode", "nothing to do: --spawn, --serve or --save")
        if self.web_port is not None and not self.serve:
            raise ConfigError("swarm monitor", "--web-port", "needs --serve")

    def describe(self) -> str:
        return ", ".join(n for n, on in (("viewer", self.spawn), ("gRPC", self.serve),
                                          (str(self.save), self.save is not None)) if on)


def has_display() -> bool:
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _listening_ports() -> set[int]:
    return {c.laddr.port for c in psutil.Process().net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN}


def _rerun_executable() -> str | None:
    cand = Path(sys.executable).parent / "rerun"
    return str(cand) if cand.exists() else None


@dataclass
class Opened:
    rec: rr.RecordingStream
    where: str  # the ready line's <where>: gRPC URL, .rrd path or "viewer"
    url: str | None = None  # --serve: what a viewer connects to
    web_url: str | None = None


def open_recording(run: str, sinks: Sinks, bp: rrb.Blueprint | None = None) -> Opened:
    """A recording stream of its own (application ``bearing-swarm``, recording id = the run
    id) on the sinks asked for, with the blueprint as default."""
    sinks.check()
    rec = rr.RecordingStream(APP_ID, recording_id=run)
    targets: list[Any] = []
    where = ""
    url = web_url = None
    before = _listening_ports() if sinks.serve else set()
    if sinks.spawn:
        if not has_display():
            raise RuntimeFailure("--spawn: no display (DISPLAY/WAYLAND_DISPLAY unset); use "
                                 "--serve and connect a viewer, or --save FILE")
        rr.spawn(port=sinks.viewer_port, connect=False, executable_path=_rerun_executable(),
                 recording=rec)
        targets.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{sinks.viewer_port}/proxy"))
        where = "viewer"
    if sinks.serve:
        targets.append(rr.GrpcServerSink(sinks.bind, sinks.grpc_port))
    if sinks.save is not None:
        Path(sinks.save).parent.mkdir(parents=True, exist_ok=True)
        targets.append(rr.FileSink(str(sinks.save)))
        where = where or str(sinks.save)
    rec.set_sinks(*targets, default_blueprint=bp)
    if bp is not None and (sinks.spawn or sinks.serve):
        rec.send_blueprint(bp)  # active at once in a viewer that holds an older one
    if sinks.serve:
        port = _bound_port(before, sinks.grpc_port)
        if port is None:
            rec.disconnect()
            raise RuntimeFailure(f"--serve: no gRPC server on {sinks.bind}:{sinks.grpc_port} "
                                 f"(port in use? choose another with --grpc-port)")
        host = "127.0.0.1" if sinks.bind in ("0.0.0.0", "::") else sinks.bind
        url = f"rerun+http://{host}:{port}/proxy"
        where = url
        if sinks.web_port is not None:
            before_web = _listening_ports()
            rr.serve_web_viewer(web_port=sinks.web_port, open_browser=False, connect_to=url)
            wport = sinks.web_port or _bound_port(before_web, 0)
            web_url = f"http://{host}:{wport}/?url={url}" if wport else None
    return Opened(rec, where, url, web_url)


def _bound_port(before: set[int], want: int) -> int | None:
    """The port a server just started in this process listens on (``want``, or the one new
    port if ``want`` is 0)."""
    deadline = time.monotonic() + BIND_WAIT_S
    while True:
        new = _listening_ports() - before
        if want and want in new:
            return want
        if not want and len(new) == 1:
            return next(iter(new))
        if time.monotonic() > deadline:
            return None
        time.sleep(0.01)  # polls a server starting in this very process


def send_run_info(rec: rr.RecordingStream, setup: RunSetup) -> None:
    """Recording name and the ``run`` property, as :func:`swarm.output.recording.write_recording`."""
    s = setup.scenario
    rec.send_recording_name(f"{setup.run} (live)")
    rec.send_property("run", rr.AnyValues(
        scenario=s.name, engine=setup.engine, seed=int(s.seed), dt_s=float(s.dt_s),
        duration_s=float(s.duration_s), n_uav=int(setup.formation.n)))
