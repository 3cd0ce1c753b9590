"""``swarm keys | router | world | agent``: the runtime's pieces, each runnable by hand.

    swarm keys keys/ --formation v --run demo                        # credentials and ACL, once
    swarm router --listen tcp/127.0.0.1:7447 --secure keys/
    swarm world v-straight --connect tcp/127.0.0.1:7447 --engine lockstep --run demo --out runs/demo \
        --key keys/world.json5
    swarm agent --id 3 --connect tcp/127.0.0.1:7447 --run demo --key keys/uav-3.json5   # one per UAV

``--insecure`` (router) and no ``--key`` (the others) is the documented exception: a mesh
that anyone who reaches the router can join and steer.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from swarm.core.config import load_scenario, scenario_from_dict
from swarm.core.enums import Engine
from swarm.core.errors import ConfigError
from swarm.core.formation import load_formation, read_text
from swarm.output.rundir import check_out_dir
from swarm.runtime.lifecycle import setup_logging
from swarm.wire.codec import MAX_GROUP, WIRES
from swarm.wire.keys import ALL_RUNS, group_ids, group_role, load_key, load_keyset, make_keys, parse_ids, roles
from swarm.wire.transport import Keys, endpoints

DEFAULT_RUN = "default"
MAX_TOKEN_GRACE_S = 30.0  # a longer grace would hide a lost UAV for longer than a run tolerates


def _connect_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", "-e", action="append", required=True, metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run", default=DEFAULT_RUN, help=f"run id (default {DEFAULT_RUN!r})")
    p.add_argument("--timeout-s", type=float, default=60.0, help="start-up timeout, s")
    p.add_argument("--key", type=Path, default=None, metavar="FILE",
                   help="this process's key file (swarm keys) for a router with --secure")
    p.add_argument("--token-grace-s", type=float, default=0.0, metavar="S",
                   help="a liveliness token that goes counts only if not back within S "
                        "(several routers: a failover re-declares tokens; default 0: at once)")


def add_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("keys", help="credentials, access control and TLS for a secured mesh")
    p.add_argument("dir", type=Path, help="directory to write the key set in (new or empty)")
    p.add_argument("--formation", required=True, help="built-in formation name, 'v:K' or a formation TOML")
    p.add_argument("--run", default=ALL_RUNS, help="run id the set is for (default: any)")
    p.add_argument("--san", action="append", default=[], metavar="HOST",
                   help="a name or address the router is reached by (TLS; repeatable)")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="K",
                   help="also a role for each process of K UAVs in formation order (swarm agent --id a,b,c)")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("router", help="a zenoh router (multi-process runs)")
    p.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/127.0.0.1:7447; port 0: any free port)")
    p.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="another router of the mesh to connect to (several routers; repeatable)")
    p.add_argument("--lease-ms", type=int, default=None, metavar="MS",
                   help="this router's lease: its clients notice a cut link after about this long "
                        "and fail over (several routers; zenoh's default 10000)")
    sec = p.add_mutually_exclusive_group(required=True)
    sec.add_argument("--secure", type=Path, metavar="DIR",
                     help="serve with the credentials, ACL and TLS of this key set (swarm keys)")
    sec.add_argument("--insecure", action="store_true",
                     help="serve anyone who reaches it (no credentials, no access control)")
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
    p.add_argument("--wire", choices=WIRES, default="per-uav",
                   help="per-uav (default): poses and commands on each UAV's keys; batched: one "
                        "message per agent process and tick each way (needs --groups)")
    p.add_argument("--groups", default=None, metavar="IDS;IDS...",
                   help="batched wire: the UAVs of each agent process, e.g. '1-4;5-7' (every UAV once)")
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("agent", help="the agent process of one UAV (or several) of a multi-process run")
    p.add_argument("--id", required=True, dest="uav", metavar="IDS",
                   help="UAV id; several, composed in one process: 3,4,5 or 3-12")
    _connect_arg(p)
    p.set_defaults(func=cmd_agent)


def cmd_keys(args: argparse.Namespace) -> int:
    f = load_formation(args.formation)
    if args.run != ALL_RUNS:
        Keys(args.run)  # a run id the protocol accepts
    groups = group_ids(f.ids, args.agents_per_process) if args.agents_per_process != 1 else []
    out = make_keys(args.dir, f, run=args.run, sans=args.san, groups=groups)
    print(f"key set for formation {f.name} ({f.n} UAVs, run {args.run}) in {out}:")
    print(f"  router: swarm router --secure {out}")
    print(f"  clients: --key {out}/<role>.json5, roles: {', '.join(roles(f.ids, groups))}")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from swarm.runtime.router import DEFAULT_LISTEN, run_router  # each process imports its own part

    setup_logging("router")
    listen = endpoints(args.listen or [DEFAULT_LISTEN])
    secure = None
    if args.secure is not None:
        secure = load_keyset(args.secure, "--secure").dir
        for name in ("router.json5", "passwords.txt", "router-cert.pem", "router-key.pem"):
            if not (secure / name).is_file():
                raise ConfigError(str(secure / name), "--secure", "missing from the key set")
    if args.lease_ms is not None and not 100 <= args.lease_ms <= 600_000:
        raise ConfigError("--lease-ms", str(args.lease_ms), "must be within [100, 600000] ms")
    return run_router(listen, secure=secure, connect=endpoints(args.connect) if args.connect else (),
                      lease_ms=args.lease_ms)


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
    from swarm.runtime.world_proc import WorldOptions, run_world

    setup_logging("world")
    s, argv = load_world_scenario(args)
    if args.out is not None:
        check_out_dir(Path(args.out))
    key = None
    if args.key is not None:
        key = load_key(args.key, user="world")
        if key.keyset is not None:
            key.keyset.check(s.flight_formation, args.run, "--key")
    groups = parse_groups(args.groups, s.flight_formation.ids) if args.groups is not None else ()
    if args.wire == "batched" and not groups:
        raise ConfigError("--wire", "batched", "needs --groups (the UAVs of each agent process)")
    if groups and args.wire != "batched":
        raise ConfigError("--groups", args.groups, "only with --wire batched")
    opts = WorldOptions(engine=Engine(args.engine), run=args.run, connect=endpoints(args.connect),
                        out=args.out, argv=argv, figures=not args.no_figures,
                        record=not args.no_record, timeout_s=args.timeout_s, key=key,
                        wire=args.wire, groups=groups, token_grace_s=_grace(args.token_grace_s))
    return run_world(s, opts)


def _grace(v: float) -> float:
    if not (math.isfinite(v) and 0.0 <= v <= MAX_TOKEN_GRACE_S):
        raise ConfigError("--token-grace-s", str(v), f"must be within [0, {MAX_TOKEN_GRACE_S:g}] s")
    return float(v)


def parse_groups(text: str, ids: Any) -> tuple[tuple[int, ...], ...]:
    """``1-4;5-7``: the UAVs of each agent process, which must name every UAV of the
    formation exactly once (:class:`ConfigError` naming ``--groups`` otherwise)."""
    groups = tuple(parse_ids(part, "--groups") for part in str(text).split(";") if part.strip())
    flat = [u for g in groups for u in g]
    want = [int(u) for u in ids]
    if len(flat) != len(set(flat)):
        raise ConfigError("--groups", text, "a UAV is in two groups")
    if sorted(flat) != sorted(want):
        missing = sorted(set(want) - set(flat))
        extra = sorted(set(flat) - set(want))
        raise ConfigError("--groups", text, (f"misses UAVs {missing}" if missing else "")
                          + ("; " if missing and extra else "") + (f"names UAVs {extra} not in the formation"
                                                                   if extra else ""))
    if any(len(g) > MAX_GROUP for g in groups):
        raise ConfigError("--groups", text, f"at most {MAX_GROUP} UAVs in a group")
    return groups


def cmd_agent(args: argparse.Namespace) -> int:
    from swarm.runtime.agent_proc import AgentOptions, run_agents

    ids = parse_ids(args.uav)
    setup_logging(f"agent-{ids[0]}" if len(ids) == 1 else group_role(ids))
    key = load_key(args.key, user=group_role(ids)) if args.key is not None else None
    connect = endpoints(args.connect)
    grace = _grace(args.token_grace_s)
    group = [AgentOptions(uav=u, run=args.run, connect=connect, timeout_s=args.timeout_s, key=key,
                          token_grace_s=grace, report_inbox=j == 0) for j, u in enumerate(ids)]
    return run_agents(group)
