"""The wire protocol of the multi-process runtime (docs/PROTOCOL.md): :mod:`~swarm.wire.codec`
(msgpack schema, validation of every field) and :mod:`~swarm.wire.transport` (zenoh
sessions, key expressions, the callback-to-asyncio bridge)."""
