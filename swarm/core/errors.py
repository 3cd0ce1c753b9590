"""Typed errors. Library code raises these; only the CLI turns them into a line and a status."""

from __future__ import annotations


class SwarmError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(SwarmError):
    """A scenario, formation or experiment file (or a --set override) is invalid.

    ``source`` names the file (or ``--set``), ``key`` the offending key, dotted.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = str(source)
        self.key = key
        self.message = message
        super().__init__(f"{self.source}: {key}: {message}" if key else f"{self.source}: {message}")


class DecodeError(SwarmError):
    """A message on the mesh failed validation; ``kind`` is its message kind, ``field`` the field."""

    def __init__(self, kind: str, field: str, message: str) -> None:
        self.kind = kind
        self.field = field
        super().__init__(f"{kind}: {field}: {message}")


class RuntimeFailure(SwarmError):
    """A multi-process run failed (a child crashed, start-up timed out, ...)."""


class OutputError(SwarmError):
    """A run's output could not be written (a full disk, a read-only directory)."""


class Interrupted(BaseException):
    """Stopped by a signal (SIGTERM, SIGINT) on purpose: not a failure of the run, and not an
    ``Exception`` (like KeyboardInterrupt); the CLI exits with 128 + ``signum``."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"stopped by signal {self.signum}")


_pending_signal: int | None = None  # the signal raise_interrupted last raised for (see check_interrupted)


def raise_interrupted(signum: int, frame: object = None) -> None:
    """A signal handler: raise :class:`Interrupted`, and remember it, so that a raise that
    lands where Python swallows exceptions (a ``__del__``, a weakref or GC callback) is
    raised again by the next :func:`check_interrupted` of a long loop."""
    global _pending_signal
    _pending_signal = int(signum)
    raise Interrupted(signum)


def check_interrupted() -> None:
    """Raise :class:`Interrupted` if :func:`raise_interrupted` ran: long loops call it."""
    if _pending_signal is not None:
        raise Interrupted(_pending_signal)


def clear_interrupted() -> None:
    global _pending_signal
    _pending_signal = None
