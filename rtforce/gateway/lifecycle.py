"""The gateway's lifecycle: its states, the transitions allowed between them, and one way to move.

::

    checking --> starting --> running --> stopping --> stopped | safe | failed
        |            |           |
        |            |           +--> stopped | safe | failed
        |            +--> stopping | stopped | refused | safe | failed
        +--> stopped

``checking``: the start-up checks run; ``starting``: the controller process is spawned and
compiles while the last checks run; ``running``: its loop runs; ``stopping``: a stop signal
came, the controller is told to stop into the safe state. Ends: ``stopped`` (asked to, or the
plan ended), ``safe`` (a controller fault ended in the safe state), ``refused`` (the controller
would not run), ``failed`` (no report from the controller, or a check refused after it was
spawned). The status file writes a state's value.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["ALLOWED", "IllegalTransition", "Lifecycle", "State"]


class State(Enum):
    CHECKING = "checking"
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"
    SAFE = "safe"
    REFUSED = "refused"
    FAILED = "failed"


ALLOWED: dict[State, frozenset[State]] = {
    State.CHECKING: frozenset({State.STARTING, State.STOPPED}),
    State.STARTING: frozenset(
        {State.RUNNING, State.STOPPING, State.STOPPED, State.REFUSED, State.SAFE, State.FAILED}
    ),
    State.RUNNING: frozenset({State.STOPPING, State.STOPPED, State.SAFE, State.FAILED}),
    State.STOPPING: frozenset({State.STOPPED, State.REFUSED, State.SAFE, State.FAILED}),
    State.STOPPED: frozenset(),
    State.SAFE: frozenset(),
    State.REFUSED: frozenset(),
    State.FAILED: frozenset(),
}


class IllegalTransition(RuntimeError):
    """A move the lifecycle does not allow (a bug in the service, never a user's error)."""


class Lifecycle:
    """Where one gateway run stands; starts in ``checking``."""

    def __init__(self) -> None:
        self.state = State.CHECKING

    @property
    def ended(self) -> bool:
        """In an end state (nothing follows it)."""
        return not ALLOWED[self.state]

    def transition(self, to: State) -> None:
        """Move to ``to``; raises :class:`IllegalTransition` if the table does not allow it."""
        if to not in ALLOWED[self.state]:
            raise IllegalTransition(f"gateway lifecycle: {self.state.value} -> {to.value} is not allowed")
        self.state = to
