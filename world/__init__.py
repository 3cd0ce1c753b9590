"""The simulator: the world's truth of a run, below the engines.

- :mod:`world.dynamics`: the holonomic model (Eq 11) with input saturation (Eq 12),
  integrated exactly;
- :mod:`world.sim`: the world's state, initial conditions and obstacle sensing;
- :mod:`world.tick`, :mod:`world.ledger`: the tick and the bookkeeping of a run (lost
  UAVs, events, stale links, rejected messages), shared by every engine;
- :mod:`world.recorder`, :mod:`world.metrics`, :mod:`world.result`: what is recorded,
  what is measured (``metrics.json``), what a finished run is;
- :mod:`world.node`: the world's side of the multi-process protocol, sans I/O.

Depends on the control core (:mod:`swarm.core`) only.
"""
