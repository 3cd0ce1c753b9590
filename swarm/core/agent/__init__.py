"""The sans-I/O agent (paper Sections 3-4): :class:`AgentBatch` flies n UAVs of a formation,
one UAV being a batch of one, in every engine.

- :mod:`~swarm.core.agent.batch`: the control law (virtual leaders, the three modes, the PI
  and heading laws, the root's trajectory tracking);
- :mod:`~swarm.core.agent.avoidance`: what the avoidance mode needs of the sensed obstacles;
- :mod:`~swarm.core.agent.leaders`: the newest state held of each leader.
"""

from swarm.core.agent.batch import AgentBatch, AgentParams, StepOutput

__all__ = ["AgentBatch", "AgentParams", "StepOutput"]
