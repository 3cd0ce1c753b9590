"""The fault layer: seeded, pure fault injection on the links between UAVs (delay, loss,
duplication, reordering, corruption, partitions, measurement noise).

- :mod:`faults.models`: each model as a pure function of its parameters and its draws;
- :mod:`faults.layer`: :class:`~faults.layer.FaultLayer`, the one place in the message
  path of every engine where links misbehave, and the :class:`~faults.layer.DelayQueue`
  that holds copies until they are due.

Its configuration is the scenario's ``[faults]`` table
(:mod:`swarm.core.faults_config`); process faults (kill and restart) are the world's
(:mod:`world.tick`). Imports only numpy, the standard library and the control core;
time comes in as ``now`` (s), randomness from the run's seed.
"""
