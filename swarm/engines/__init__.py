"""The in-process engine (:mod:`~swarm.engines.inproc`): the world and one agent batch of
every UAV in one process, deterministic; leader states pass through
:mod:`~swarm.engines.bus`. The lockstep and realtime engines are :mod:`swarm.runtime`;
:func:`swarm.run.run` picks one."""
