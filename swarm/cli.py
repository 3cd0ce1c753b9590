"""The `swarm` command line: thin, argparse only, calling importable functions."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from swarm import __version__
from swarm.core.config import builtin_scenarios, load_scenario
from swarm.core.enums import ENGINES, Engine
from swarm.core.errors import ConfigError, Interrupted, SwarmError, clear_interrupted, raise_interrupted
from swarm.core.formation import builtin_formations, check_formation, load_formation, virtual_leader_graph
from swarm.core.geometry import check_bearing_graph
from swarm.output.rundir import default_run_dir
from swarm.runtime import commands as runtime_commands

# what the launcher starts, one process each: parsed without the rest of the command line,
# whose modules (the engines, the launcher, experiments, the monitor) such a process never
# uses and would import at each start (about 0.13 s of 0.45 s)
INTERNAL_COMMANDS = ("agent", "world", "router")


def _add_run(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run a scenario and write a run directory")
    p.add_argument("scenario", help="built-in scenario name or path to a scenario TOML")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory, new or empty (default runs/<scenario>-s<seed>-<time>-<pid>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key (TOML value), repeatable")
    p.add_argument("--no-maintenance", action="store_true", help="disable formation maintenance mode")
    p.add_argument("--engine", choices=ENGINES, default="inproc", help="in-process, lockstep or realtime")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-record", action="store_true", help="skip recording.rrd")
    p.add_argument("--rerun", nargs="?", const="spawn", default=None, choices=("spawn", "serve", "save"),
                   help="start a Rerun monitor alongside (lockstep and realtime engines)")
    p.add_argument("--timeout-s", type=float, default=60.0, help="start-up timeout (multi-process)")
    p.add_argument("--quiet", action="store_true", help="print only the run directory")
    p.add_argument("--insecure", action="store_true",
                   help="multi-process: no credentials on the run's router (anyone on the host may "
                   "join); by default it is secured with keys made for the run")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="K",
                   help="multi-process: K UAV agents in each agent process (default 1: one process per UAV)")
    p.add_argument("--wire", choices=("per-uav", "batched"), default="per-uav",
                   help="multi-process: per-uav (default) poses and commands on each UAV's keys; batched: "
                        "one message per agent process and tick each way (docs/PROTOCOL.md)")
    p.add_argument("--routers", type=int, default=1, metavar="N",
                   help="multi-process: N routers connected to each other; every process fails over "
                        "to another when its router goes (default 1)")
    p.set_defaults(func=cmd_run)


def _add_check(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("check", help="bearing rigidity and localizability of a formation")
    p.add_argument("formation", help="built-in formation name, 'v:K' or a formation TOML path")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_check)


def _add_list(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("list", help="list built-in formations, scenarios and experiments")
    p.set_defaults(func=cmd_list)


def build_parser(internal: bool = False) -> argparse.ArgumentParser:
    """The command line; ``internal``: only :data:`INTERNAL_COMMANDS` and ``keys``."""
    ap = argparse.ArgumentParser(prog="swarm", description="bearing-based UAV formation flight")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    if internal:
        runtime_commands.add_subcommands(sub)
        return ap
    from swarm import experiment
    from swarm.monitor import cli as monitor_cli

    _add_run(sub)
    _add_check(sub)
    _add_list(sub)
    for add in (runtime_commands.add_subcommands, monitor_cli.add_subcommands,
                experiment.add_subcommands):
        add(sub)
    return ap


def _pair(doc: dict[str, Any]) -> str:
    p, t = doc.get("min_interagent_pair"), doc.get("min_interagent_distance_t_s")
    return f" (UAVs {p[0]} and {p[1]} at {t:.2f} s)" if p and t is not None else ""


SUMMARY_ROWS = 20  # a run's summary lists at most this many UAVs (all of them: metrics.json)


def print_summary(doc: dict[str, Any], out: Path) -> None:
    conv = doc.get("convergence_time_s")
    flags = "" if doc.get("maintenance", True) else ", maintenance off"
    v = doc.get("verdict") or {"status": "ok", "reasons": []}
    print(f"{doc['scenario']} [{doc['engine']}{flags}] seed {doc['seed']}: {v['status']}, "
          f"converged {f'{conv:.2f} s' if conv is not None else 'never'}, "
          f"collisions {doc['collisions']} ({doc.get('inter_uav_collisions', 0)} between UAVs, "
          f"{doc.get('obstacle_collisions', 0)} with obstacles), min inter-UAV distance "
          f"{doc['min_interagent_distance_m']:.2f} m{_pair(doc)}")
    d_safe = doc.get("d_safe_m")
    uavs = list(doc["uav"].items())
    below = {uid: u.get("below_d_safe_s") or 0.0 for uid, u in uavs}  # s within d_safe
    shown = uavs
    if len(uavs) > SUMMARY_ROWS:  # a large formation: its worst UAVs, in formation order
        def worst(i: int) -> tuple[float, float, float]:
            uid, u = uavs[i]
            return (-below[uid], -(u["max_deviation_m"] or 0.0), -(u["final_deviation_m"] or 0.0))

        rank = sorted(range(len(uavs)), key=worst)
        shown = [uavs[i] for i in sorted(rank[:SUMMARY_ROWS])]
        print(f"the {SUMMARY_ROWS} of {len(uavs)} UAVs longest within d_safe, then deviating most "
              f"(every UAV: metrics.json, 'uav')")
    print(f"{'uav':>4} {'leaders':>8} {'layer':>5} {'max dev m':>9} {'final m':>8} {'clear m':>8} "
          f"{'avoid':>6} {'maint':>6}")

    def f(v: float | None) -> str:
        return f"{v:.2f}" if v is not None else "-"

    close = [f"UAV {uid} {below[uid]:.2f} s (closest {f(u['min_clearance_m'])} m)"
             for uid, u in uavs if below[uid] > 0]
    for uid, u in shown:
        mark = " <" if below[uid] > 0 else ""
        print(f"{uid:>4} {','.join(map(str, u['leaders'])) or '-':>8} {u['layer']:>5} "
              f"{f(u['max_deviation_m']):>9} {f(u['final_deviation_m']):>8} {f(u['min_clearance_m']):>8}"
              f"{mark:<2}{len(u['avoidance_intervals']):>4} {len(u['maintenance_intervals']):>6}")
    if close:
        lim = f" {d_safe:g} m" if d_safe is not None else ""
        more = f"; and {len(close) - SUMMARY_ROWS} more" if len(close) > SUMMARY_ROWS else ""
        print(f"< closer to an obstacle than d_safe{lim}: " + "; ".join(close[:SUMMARY_ROWS]) + more)
    if doc.get("lost"):
        print(f"lost: {doc['lost']}")
    rej = doc.get("rejected_messages") or {}
    if any(rej.values()):
        print(f"rejected messages: {rej}")
    for why in v["reasons"]:
        print(f"{v['status']}: {why}")
    print(f"results: {out}")


def cmd_run(args: argparse.Namespace) -> int:
    from swarm.run import run

    engine = Engine(args.engine)
    s = load_scenario(args.scenario, args.overrides, seed=args.seed)
    if args.no_maintenance:
        s = s.with_maintenance(False)
    out = Path(args.out) if args.out else default_run_dir(
        s.name, s.seed, engine=engine, maintenance=s.avoidance.maintenance)
    argv = ["swarm", *sys.argv[1:]] if sys.argv else []

    def announce() -> None:
        if args.quiet:
            return
        if engine.multiprocess:  # the launcher says where the router is, for `swarm monitor`
            logging.basicConfig(level=logging.INFO, format="swarm: %(message)s", stream=sys.stderr)
        else:
            print(f"swarm: {s.name} [{engine}] seed {s.seed}: {s.duration_s:g} s simulated -> {out}",
                  file=sys.stderr, flush=True)

    done = run(s, engine, out, argv=argv, figures=not args.no_figures, record=not args.no_record,
               rerun=args.rerun, timeout_s=args.timeout_s, on_start=announce,
               secure=not args.insecure, agents_per_process=args.agents_per_process, wire=args.wire,
               routers=args.routers)
    assert done.out is not None
    if args.quiet:
        print(done.out)
    else:
        print_summary(done.doc, done.out)
    return verdict_status(done.doc)


def verdict_status(doc: dict[str, Any]) -> int:
    """Exit status of a finished run: 1 if its verdict is ``failed`` (reasons on stderr)."""
    v = doc.get("verdict") or {}
    if v.get("status") != "failed":
        return 0
    print(f"swarm: error: the run failed: {'; '.join(v.get('reasons', []))} (its run directory "
          "is kept: metrics.json says what went wrong)", file=sys.stderr)
    return 1


def cmd_check(args: argparse.Namespace) -> int:
    f = load_formation(args.formation)
    res = check_formation(f)
    # the classical view: real UAVs only, bearing constraints along the slot bearings
    classical = check_bearing_graph(f.slots, list(f.links), [f.root])
    pos, vedges, _, vleaders, _ = virtual_leader_graph(f)
    report = {
        "formation": f.name,
        "source": f.source,
        "uavs": f.n,
        "layers": int(np.max(f.layer)) if f.n else 0,
        "with_virtual_leaders": {
            "nodes": int(pos.shape[0]), "edges": len(vedges), "leaders": len(vleaders),
            "rank": res.rank, "ibr_rank": res.ibr_rank, "ibr": res.ibr,
            "localizable": res.localizable, "lff_min_singular": res.lff_min_singular,
        },
        "classical_single_leader": {
            "rank": classical.rank, "ibr_rank": classical.ibr_rank, "ibr": classical.ibr,
            "localizable": classical.localizable,
        },
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for line in check_lines(report):
            print(line)
    if not res.localizable:
        print(f"swarm: error: {f.source}: formation is not bearing-localizable", file=sys.stderr)
        return 1
    return 0


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def check_lines(report: dict[str, Any]) -> list[str]:
    """The ``swarm check`` report as text: each finding, then what it means for the user."""
    v, c = report["with_virtual_leaders"], report["classical_single_leader"]
    yes = {True: "yes", False: "no"}
    out = [f"formation {report['formation']} ({report['source']}): {_plural(report['uavs'], 'UAV')}, "
           f"{_plural(report['layers'], 'layer')}",
           f"  with virtual leaders: {v['nodes']} nodes, {v['edges']} edges, rank(L) = {v['rank']} "
           f"(IBR needs {v['ibr_rank']}): IBR {yes[v['ibr']]}, bearing-localizable "
           f"{'yes' if v['localizable'] else 'NO'} (smallest singular value of L_ff "
           f"{v['lff_min_singular']:.3g})"]
    if v["localizable"]:
        out.append("    -> every follower's slot is fixed by its virtual leaders, so the whole formation "
                   "follows from the single leader's position and heading: it can be flown.")
    else:
        out.append("    -> some follower's slot is not fixed by its constraints (L_ff is singular): "
                   "the formation cannot be flown as written; give that follower another leader.")
    if v["ibr"]:
        out.append("    -> the bearing graph is infinitesimally rigid: its bearings fix the shape up to "
                   "translation and scale.")
    else:
        out.append("    -> the bearing graph is not infinitesimally rigid; that is sufficient, not "
                   "needed, for localizability, which is what flying needs (the line above).")
    out.append(f"  classical bearings to real leaders only: rank(L) = {c['rank']} (IBR needs "
               f"{c['ibr_rank']}): IBR {yes[c['ibr']]}, localizable {yes[c['localizable']]}")
    if c["localizable"]:
        out.append("    -> this formation would be fixed even without virtual leaders.")
    else:
        out.append("    -> with bearings to the real leaders alone the followers would not be fixed: "
                   "this is what the virtual leaders (paper Section 3) add.")
    return out


def cmd_list(args: argparse.Namespace) -> int:
    print("formations: " + ", ".join(builtin_formations()) + ", v:K (deep V, K layers)")
    print("scenarios:  " + ", ".join(builtin_scenarios()))
    from swarm import experiment

    print("experiments: " + ", ".join(experiment.builtin_experiments()))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = build_parser(internal=bool(argv) and argv[0] in INTERNAL_COMMANDS)
    args = ap.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C (staging directories are removed) and exits 143; the
    # multi-process launcher installs its own handler while it runs
    old = signal.signal(signal.SIGTERM, raise_interrupted)
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"swarm: error: {e}", file=sys.stderr)
        return 2
    except SwarmError as e:
        print(f"swarm: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("swarm: interrupted (Ctrl-C): every process stopped, nothing written", file=sys.stderr)
        return 128 + int(signal.SIGINT)
    except Interrupted as e:
        print(f"swarm: terminated ({signal.Signals(e.signum).name}): every process stopped, "
              "nothing written", file=sys.stderr)
        return 128 + e.signum
    finally:
        signal.signal(signal.SIGTERM, old)
        clear_interrupted()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
