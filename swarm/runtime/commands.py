"""``swarm router | world | agent``: the runtime's pieces, each runnable by hand.

    swarm router --listen tcp/127.0.0.1:7447
    swarm world v-straight --connect tcp/127.0.0.1:7447 --engine lockstep --run demo --out runs/demo
    swarm agent --id 3 --connect tcp/127.0.0.1:7447 --run demo      # one per UAV, any terminal/host
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from swarm.core.config import load_scenario, scenario_from_dict
from swarm.core.enums import Engine
from swarm.core.errors import ConfigError
from swarm.core.formation import read_text
from swarm.output.rundir import check_out_dir
from swarm.runtime.agent_proc import AgentOptions, run_agent
from swarm.runtime.lifecycle import setup_logging
from swarm.runtime.router import DEFAULT_LISTEN, run_router
from swarm.runtime.world_proc import WorldOptions, run_world
from swarm.wire.transport import endpoints

DEFAULT_RUN = "default"


def _connect_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", "-e", action="append", required=True, metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run", default=DEFAULT_RUN, help=f"run id (default {DEFAULT_RUN!r})")
    p.add_argument("--timeout-s", type=float, default=60.0, help="start-up timeout, s")


def add_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("router", help="a zenoh router (multi-process runs)")
    p.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/127.0.0.1:7447; port 0: any free port)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("world", help="the world process of a multi-process run")
    p.add_argument("scenario", help="built-in scenario name, scenario TOML, or a resolved .json")
    _connect_arg(p)
    p.add_argument("--engine", choices=[e.value for e in Engine if e.multiprocess], default="lockstep")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE")
    p.add_argument("--out", type=Path, default=None, help="write the run directory here")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-record", action="store_true")
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("agent", help="one UAV's agent process of a multi-process run")
    p.add_argument("--id", type=int, required=True, dest="uav", help="UAV id")
    _connect_arg(p)
    p.set_defaults(func=cmd_agent)


def cmd_router(args: argparse.Namespace) -> int:
    setup_logging("router")
    return run_router(endpoints(args.listen or [DEFAULT_LISTEN]))


def resolved_scenario_file(path: Path, scenario: Any, argv: list[str]) -> None:
    """What the launcher hands the world: the scenario as resolved by ``swarm run``."""
    data = {"scenario": scenario.to_toml_dict(), "source": scenario.source,
            "base_dir": str(Path(scenario.base_dir).resolve()), "argv": argv}
    path.write_text(json.dumps(data))


def load_world_scenario(args: argparse.Namespace) -> tuple[Any, list[str]]:
    ref = args.scenario
    if ref.endswith(".json"):
        try:
            data = json.loads(read_text(Path(ref), "JSON"))
            scen, source, base = data["scenario"], data["source"], data["base_dir"]
            if not (isinstance(scen, dict) and isinstance(source, str) and isinstance(base, str)):
                raise ValueError("scenario, source and base_dir must be a table and two strings")
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(ref, "", f"not a resolved scenario: {e}") from None
        s = scenario_from_dict(scen, source, base)
        s.flight_formation  # noqa: B018 - loads and validates the formation (held)
        return s, list(data.get("argv", []))
    s = load_scenario(ref, args.overrides, seed=args.seed)
    return s, ["swarm", *sys.argv[1:]]


def cmd_world(args: argparse.Namespace) -> int:
    setup_logging("world")
    s, argv = load_world_scenario(args)
    if args.out is not None:
        check_out_dir(Path(args.out))
    opts = WorldOptions(engine=Engine(args.engine), run=args.run, connect=endpoints(args.connect),
                        out=args.out, argv=argv, figures=not args.no_figures,
                        record=not args.no_record, timeout_s=args.timeout_s)
    return run_world(s, opts)


def cmd_agent(args: argparse.Namespace) -> int:
    setup_logging(f"agent-{args.uav}")
    return run_agent(AgentOptions(uav=args.uav, run=args.run, connect=endpoints(args.connect),
                                  timeout_s=args.timeout_s))
