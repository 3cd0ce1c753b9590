"""``swarm monitor``: watch a running multi-process swarm live in Rerun.

    swarm monitor --connect tcp/127.0.0.1:7447                   # the only run on the router
    swarm monitor --connect tcp/10.0.0.5:7447 --run demo --serve  # print a URL for viewers
    swarm monitor --connect tcp/127.0.0.1:7447 --save live.rrd

A separate process with its own zenoh **client** session (explicit endpoint,
multicast scouting and gossip off, :mod:`swarm.wire.transport`). It only listens:
it subscribes to ``swarm/<run>/**`` and to the run's liveliness tokens, asks
the world's ``world/config`` queryable for the scenario and formation (as an
agent does), and never publishes on the run's keys nor declares a liveliness
token, so it can attach and detach at any moment without the world or the
agents noticing. Every payload is decoded by :mod:`swarm.wire.codec`; invalid ones
are dropped and counted per kind.

What it logs goes through :class:`swarm.output.rerun_log.LiveLogger`, so a live view
and a saved ``recording.rrd`` have the same entities (docs/RERUN.md), all on
the ``sim_time`` timeline taken from the message stamps (``t_s``):

- a UAV's state message (position, heading, mode, A) is logged when the
  command of the same step arrives (it carries the target p*, hence the
  tracking error), or unmatched when the UAV's next state arrives first; at
  most once per ``1 / rate_hz`` of simulated time in bins shared by every UAV
  (Rerun's Python logging costs about 1.5 ms per state), plus every mode
  switch and the newest state at the end;
- the slots, targets, virtual leaders, links and deviations are logged once
  every live UAV has logged a state of a new step (or bin), so they are drawn
  from one instant (in lockstep exactly the run's own deviations);
- a UAV is lost when the world's tick lists it (the world declares it lost when
  its liveliness token goes away before the end of the run and says so in its
  next tick; the monitor follows the world rather than racing it).

The monitor ends by itself when the world announces the end of the run (a tick
with ``done``) or its liveliness token goes away, and on SIGINT or SIGTERM; in
each case it flushes and closes its sinks (a saved .rrd is complete) and exits
with status 0. Protocol on stdout, one line each: ``ready <run> <where>`` once
it is subscribed and logging (``<where>``: the gRPC URL, the .rrd path or
``viewer``), and ``summary <json>`` at the end (counts of messages received and
rejected per kind, why it ended). Everything else goes to stderr.

The package: :mod:`~swarm.monitor.core` (the sans-I/O monitor), :mod:`~swarm.monitor.sinks`
(Rerun sinks: a spawned viewer, a gRPC server, a file), :mod:`~swarm.monitor.discovery`
(finding a run on a router), :mod:`~swarm.monitor.shell` (zenoh and asyncio around the
core) and :mod:`~swarm.monitor.cli` (``swarm monitor``; imported by the CLI for every
command, it imports rerun and zenoh only when a monitor starts).
"""

MODES = ("spawn", "serve", "save")
DEFAULT_GRPC_PORT = 9876  # Rerun's own default
DEFAULT_TIMEOUT_S = 30.0  # the router, the run and its config within this, s
DEFAULT_RATE_HZ = 25.0  # a live view needs no more; each logged state costs about 1.5 ms CPU
