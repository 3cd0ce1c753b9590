"""The inbox's receive paths on real zenoh sessions through a router: a sample that wakes
the event loop, one queued for the next poll (``wake=False``), one left in a zenoh ring
(:meth:`Mesh.subscribe_polled`); what each hands over and what each counts."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from swarm.wire import codec
from swarm.wire.transport import Keys, Mesh, open_session

# outside swarm/<run>/: the router's size limits do not apply, the inbox's own byte caps
# (by the key's last part) do
POSE, STATE, MARK = "inboxtest/a/pose", "inboxtest/a/state", "inboxtest/a/tick"


async def until(pred: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    """Let the event loop run until ``pred()`` holds (readiness, not a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


def with_mesh(router: str, body: Callable[[Mesh, Any], Awaitable[None]]) -> None:
    """``body(mesh, publishing session)`` with two client sessions on ``router``."""
    async def go() -> None:
        loop = asyncio.get_running_loop()
        mesh = Mesh.open(Keys("t"), loop, connect=[router])
        pub = open_session(connect=[router])
        try:
            await body(mesh, pub)
        finally:
            mesh.close()
            pub.close()

    asyncio.run(go())


async def matched(session: Any, key: str) -> Any:
    p = session.declare_publisher(key)
    await until(lambda: p.matching_status.matching, f"a subscriber of {key}")
    return p


def test_a_polled_ring_hands_over_its_newest_sample_at_the_poll_only(router: str) -> None:
    got: list[tuple[str, bytes, int]] = []
    marks: list[bytes] = []

    async def body(mesh: Mesh, s: Any) -> None:
        mesh.subscribe_polled(POSE, lambda k, p, ns: got.append((k, p, ns)), timed=True)
        mesh.subscribe(MARK, lambda k, p: marks.append(p))
        pose, mark = await matched(s, POSE), await matched(s, MARK)
        t0 = time.time_ns()
        for j in range(3):
            pose.put(b"pose %d" % j)
        pose.put(b"x" * (codec.MAX_BYTES["pose"] + 1))  # oversize: dropped unread, counted
        mark.put(b"after")  # same session, same priority: after the poses
        await until(lambda: marks == [b"after"], "the marker")
        assert got == []  # nothing ran on arrival, nor at the marker's wake-up
        tp = time.time_ns()
        mesh.poll()
        assert [(k, p) for k, p, _ in got] == [(POSE, b"pose 2")]  # the newest only
        ns = got[0][2]
        assert t0 <= ns < tp  # when the router passed it on, not when it was polled
        counts = mesh.inbox.counts()
        assert counts["superseded"] == {"pose": 2} and counts["oversize"] == {"pose": 1}
        mesh.poll()  # nothing new: nothing handed over again
        assert len(got) == 1

    with_mesh(router, body)


def test_a_sample_that_does_not_wake_waits_for_the_poll_and_keeps_its_rank(router: str) -> None:
    """``wake=False``: checked and ranked in zenoh's callback as before (a replayed old
    state cannot push out the newest), handed over at the next poll."""
    got: list[bytes] = []

    async def body(mesh: Mesh, s: Any) -> None:
        cb = mesh.inbox.sample_callback(lambda k, p: got.append(p), wake=False,
                                        rank=lambda p: int(p.split()[1]))
        sub = mesh.session.declare_subscriber(STATE, cb)
        try:
            st = await matched(s, STATE)
            st.put(b"seq 7")
            st.put(b"seq 5")  # older, arriving later: the waiting seq 7 stays
            await until(lambda: mesh.inbox.superseded["state"] == 1, "both states")
            assert got == []
            mesh.poll()
            assert got == [b"seq 7"]
        finally:
            sub.undeclare()

    with_mesh(router, body)


def test_polled_rings_are_one_exact_key_and_go_with_their_scope(router: str) -> None:
    got: list[bytes] = []

    async def body(mesh: Mesh, s: Any) -> None:
        with pytest.raises(ValueError, match="exact key"):
            mesh.subscribe_polled("inboxtest/*/pose", lambda k, p: None)
        with pytest.raises(ValueError, match="woken"):
            mesh.inbox.sample_callback(lambda k, p: None, every=True, wake=False)
        scope = mesh.scope()
        scope.subscribe_polled(POSE, lambda k, p: got.append(p))
        pose = await matched(s, POSE)
        pose.put(b"one")
        await until(lambda: (scope.poll(), got)[1] == [b"one"], "the first pose")
        scope.close()  # a composed agent leaving: its rings are no longer read
        scope.poll()
        mesh.poll()
        assert got == [b"one"]

    with_mesh(router, body)


def test_a_publishers_matching_flag_follows_its_subscribers(router: str) -> None:
    """Mesh.matching: off with no subscriber, on once one in another session matches, off
    again when it goes (what a realtime agent reads before encoding a state)."""
    async def body(mesh: Mesh, s: Any) -> None:
        m = mesh.matching(mesh.publisher(STATE, reliable=False))
        assert not m.on
        sub = s.declare_subscriber("inboxtest/*/state", lambda _: None)
        await until(lambda: m.on, "the flag on")
        sub.undeclare()
        await until(lambda: not m.on, "the flag off")

    with_mesh(router, body)
