"""The control core: the paper's method as pure computation (numpy and the standard
library only: no world, no fault layer, no engine, no I/O).

- :mod:`~swarm.core.geometry`: bearings, the bearing Laplacian, IBR, localizability (Eq 1-9);
- :mod:`~swarm.core.formation`: slots, the leader hierarchy, virtual-leader offsets (Section 3);
- :mod:`~swarm.core.agent`: the sans-I/O agent, formation tracking, collision avoidance and
  formation maintenance (Section 4, Eq 10-21);
- :mod:`~swarm.core.obstacles`, :mod:`~swarm.core.trajectory`: obstacle shapes (signed
  clearance) and the root's reference trajectories, as data the agent and the world share;
- :mod:`~swarm.core.config`, :mod:`~swarm.core.faults_config`: the scenario file's schema,
  parsed once into typed values;
- :mod:`~swarm.core.messages`, :mod:`~swarm.core.enums`, :mod:`~swarm.core.errors`: the
  messages of the mesh, the modes and engines, the typed errors.

Everything else builds on this package: the simulator (:mod:`world`), the fault layer
(:mod:`faults`), the engines, the runtime, the outputs and the apps.
"""
