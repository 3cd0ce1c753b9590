"""``swarm monitor``: the command line of the monitor, and the arguments the launcher
gives one (``swarm run --rerun``). Imported by the CLI for every command: rerun and
zenoh are imported only when a monitor starts (``cmd_monitor``)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import socket
from pathlib import Path
from typing import TYPE_CHECKING

from swarm.core.errors import ConfigError
from swarm.monitor import DEFAULT_GRPC_PORT, DEFAULT_RATE_HZ, DEFAULT_TIMEOUT_S, MODES
from swarm.output.rundir import check_out_file
from swarm.runtime.lifecycle import setup_logging
from swarm.runtime.router import DEFAULT_LISTEN
from swarm.wire.keys import load_key
from swarm.wire.transport import Keys, endpoints

if TYPE_CHECKING:
    from swarm.monitor.shell import MonitorOptions
    from swarm.monitor.sinks import Opened

log = logging.getLogger(__name__)


def add_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("monitor", help="watch a running multi-process swarm in Rerun",
                       description="Attach to a running swarm over zenoh (subscribe only) and "
                       "log it to Rerun with the entities of recording.rrd.")
    p.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--run", default=None,
                   help="run id (default: the only run whose world is on the router)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer (needs a display)")
    mode.add_argument("--serve", action="store_true",
                      help="serve over gRPC and print the URL a viewer connects to")
    p.add_argument("--save", type=Path, default=None, metavar="FILE",
                   help="write an .rrd (alone, or with --spawn/--serve)")
    p.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT,
                   help=f"--serve: gRPC port (default {DEFAULT_GRPC_PORT}; 0: any free port)")
    p.add_argument("--bind", default="0.0.0.0", help="--serve: address to listen on")
    p.add_argument("--web-port", type=int, default=None,
                   help="--serve: also serve the web viewer on this port (0: any)")
    p.add_argument("--stay", action="store_true",
                   help="--serve: keep serving after the run ends, until Ctrl-C")
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ,
                   help=f"log each UAV at most this often per simulated second (default "
                   f"{DEFAULT_RATE_HZ:g}; 0: every step)")
    p.add_argument("--key", type=Path, default=None, metavar="FILE",
                   help="the monitor's key file for a router with --secure (swarm keys; "
                   "`swarm run` prints the one of its run)")
    p.add_argument("--timeout-s", type=float, default=DEFAULT_TIMEOUT_S,
                   help="wait this long for the router, the run and its config, s")
    p.set_defaults(func=cmd_monitor)


def options_from_args(args: argparse.Namespace) -> MonitorOptions:
    # here, not at the top: this module is loaded for every `swarm` command, these load rerun
    from swarm.monitor.shell import MonitorOptions
    from swarm.monitor.sinks import Sinks, has_display

    connect = endpoints(args.connect or [DEFAULT_LISTEN])
    spawn, serve = bool(args.spawn), bool(args.serve)
    if not (spawn or serve or args.save):
        if has_display():
            spawn = True
        else:
            log.warning("no display: serving over gRPC instead of spawning a viewer "
                        "(--serve, --save FILE or --spawn choose)")
            serve = True
    if args.spawn and not has_display():
        raise ConfigError("swarm monitor", "--spawn", "no display (DISPLAY/WAYLAND_DISPLAY "
                          "unset): use --serve and connect a viewer, or --save FILE")
    if args.save is not None:
        check_out_file(args.save, "--save")
    sinks = Sinks(spawn=spawn, serve=serve, save=args.save, grpc_port=args.grpc_port,
                  bind=args.bind, web_port=args.web_port)
    sinks.check()
    if not args.timeout_s > 0:
        raise ConfigError("swarm monitor", "--timeout-s", "must be > 0")
    if not (args.rate_hz >= 0 and math.isfinite(args.rate_hz)):
        raise ConfigError("swarm monitor", "--rate-hz", "must be >= 0")
    key = load_key(args.key, user="monitor") if args.key is not None else None
    return MonitorOptions(connect=connect, run=args.run,
                          sinks=sinks, timeout_s=args.timeout_s, rate_hz=args.rate_hz,
                          stay=bool(args.stay), key=key)


def _print_ready(run: str, opened: Opened) -> None:
    print(f"ready {run} {opened.where}", flush=True)
    if opened.url is not None:
        host = socket.gethostname()
        remote = opened.url.replace("127.0.0.1", host, 1)
        log.info("connect a viewer: rerun --connect %s  (from another machine: "
                 "rerun --connect %s)", opened.url, remote)
    if opened.web_url is not None:
        log.info("web viewer: %s", opened.web_url)


def cmd_monitor(args: argparse.Namespace) -> int:
    from swarm.monitor.shell import run_monitor  # loads rerun (see options_from_args)

    setup_logging("monitor")
    opts = options_from_args(args)
    if opts.run is not None:
        Keys(opts.run)  # a bad run id is a usage error
    res = run_monitor(opts, _print_ready)
    doc = dict(res.summary, reason=res.reason)
    print("summary " + json.dumps(doc, sort_keys=True), flush=True)
    rej = sum(doc.get("rejected", {}).values())
    log.info("end (%s): %d states logged, %d invalid messages dropped", res.reason,
             doc.get("states_logged", 0), rej)
    return 0


def monitor_argv(endpoint: str, run_id: str, mode: str, save_path: Path | str | None = None,
                 *, grpc_port: int | None = None, rate_hz: float | None = None) -> list[str]:
    """The ``swarm ...`` arguments of a monitor of run ``run_id`` (after ``python -m``).

    ``mode`` is ``spawn``, ``serve`` or ``save``; ``save`` needs ``save_path``, which
    with ``spawn`` or ``serve`` also saves."""
    if mode not in MODES:
        raise ConfigError("--rerun", "mode", f"expected one of {', '.join(MODES)}, got {mode!r}")
    if mode == "save" and save_path is None:
        raise ConfigError("--rerun", "save", "needs a file to save to")
    args = ["monitor", "--connect", endpoint, "--run", run_id]
    if mode != "save":
        args.append(f"--{mode}")
    if save_path is not None:
        args += ["--save", str(save_path)]
    if grpc_port is not None:
        args += ["--grpc-port", str(int(grpc_port))]
    if rate_hz is not None:
        args += ["--rate-hz", f"{float(rate_hz):g}"]
    return args
