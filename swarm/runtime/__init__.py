"""The multi-process runtime: the formation flown by separate OS processes over Zenoh
(the lockstep and realtime engines).

- :mod:`~swarm.runtime.agent_node` / :mod:`~swarm.runtime.agent_proc`: one UAV's agent,
  sans I/O and its zenoh/asyncio shell (an :class:`~swarm.core.agent.AgentBatch` of one);
- :mod:`~swarm.runtime.world_proc`: the world process, the shell of :class:`world.node.WorldNode`;
- :mod:`~swarm.runtime.router`: a zenoh router in a Python process;
- :mod:`~swarm.runtime.launch`: ``swarm run --engine lockstep|realtime`` spawns them all;
- :mod:`~swarm.runtime.commands`: the ``swarm router|world|agent`` subcommands;
- :mod:`~swarm.runtime.lifecycle`: logging, dying with the launcher, signals.

The wire protocol is in docs/PROTOCOL.md, its code in :mod:`swarm.wire`.
"""
