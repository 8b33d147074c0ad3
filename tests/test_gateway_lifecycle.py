"""The gateway's lifecycle: the moves it allows, the ones it refuses, and its ends."""

from __future__ import annotations

import itertools

import pytest

from rtforce.gateway.lifecycle import ALLOWED, IllegalTransition, Lifecycle, State

S = State


def at(state: State) -> Lifecycle:
    """A lifecycle brought to ``state`` by allowed moves (the shortest way from checking)."""
    paths = {
        S.CHECKING: [],
        S.STARTING: [S.STARTING],
        S.RUNNING: [S.STARTING, S.RUNNING],
        S.STOPPING: [S.STARTING, S.RUNNING, S.STOPPING],
        S.STOPPED: [S.STOPPED],
        S.SAFE: [S.STARTING, S.RUNNING, S.SAFE],
        S.REFUSED: [S.STARTING, S.REFUSED],
        S.FAILED: [S.STARTING, S.FAILED],
    }
    life = Lifecycle()
    for step in paths[state]:
        life.transition(step)
    assert life.state is state
    return life


@pytest.mark.parametrize(
    "path",
    [
        [S.STOPPED],  # a signal during the checks
        [S.STARTING, S.STOPPED],  # a signal while the controller compiled
        [S.STARTING, S.REFUSED],  # real time refused under require_rt, or no bus
        [S.STARTING, S.FAILED],  # a check refused after the spawn, or the controller died
        [S.STARTING, S.RUNNING, S.STOPPING, S.STOPPED],  # SIGTERM: user_stop
        [S.STARTING, S.RUNNING, S.SAFE],  # a controller fault, in the safe state
        [S.STARTING, S.RUNNING, S.FAILED],  # no report from the controller
        [S.STARTING, S.STOPPING, S.STOPPED],  # SIGTERM before the loop started
    ],
)
def test_the_services_paths_are_allowed(path):
    life = Lifecycle()
    assert life.state is S.CHECKING
    for step in path:
        life.transition(step)
    assert life.state is path[-1] and life.ended


@pytest.mark.parametrize(
    "start, to",
    [
        (S.CHECKING, S.RUNNING),  # never run before the controller is spawned
        (S.CHECKING, S.SAFE),
        (S.RUNNING, S.STARTING),
        (S.RUNNING, S.REFUSED),  # a running controller can fault, not refuse
        (S.STOPPING, S.RUNNING),  # once stopping, never back
        (S.STOPPED, S.STARTING),
        (S.SAFE, S.STOPPED),
        (S.FAILED, S.STOPPED),
        (S.STARTING, S.STARTING),
    ],
)
def test_a_move_outside_the_table_is_refused_and_changes_nothing(start, to):
    life = at(start)
    with pytest.raises(IllegalTransition, match=f"{start.value} -> {to.value}"):
        life.transition(to)
    assert life.state is start


def test_every_state_has_a_row_and_the_ends_are_exactly_the_final_states():
    assert set(ALLOWED) == set(State)
    assert {s for s in State if not ALLOWED[s]} == {S.STOPPED, S.SAFE, S.REFUSED, S.FAILED}
    # every state is reachable from checking, and every non-final state can reach an end
    reachable, frontier = {S.CHECKING}, [S.CHECKING]
    while frontier:
        for nxt in ALLOWED[frontier.pop()] - reachable:
            reachable.add(nxt)
            frontier.append(nxt)
    assert reachable == set(State)
    for state, to in itertools.product(State, State):
        life = at(state)
        if to in ALLOWED[state]:
            life.transition(to)
            assert life.state is to
        else:
            with pytest.raises(IllegalTransition):
                life.transition(to)


def test_the_status_file_keeps_its_state_strings():
    assert [s.value for s in State] == [
        "checking", "starting", "running", "stopping", "stopped", "safe", "refused", "failed",
    ]  # fmt: skip
