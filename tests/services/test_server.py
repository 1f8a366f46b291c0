"""The server's sans-I/O pieces."""

from __future__ import annotations

from services.server import STEP_WINDOW, StepWindow


def test_one_agent_claiming_a_far_step_moves_the_team_by_nothing() -> None:
    window = StepWindow.of(6)
    for agent in range(6):
        assert window.admit(agent, 0)
    assert not window.admit(3, 10**9)  # refused: the server would skip everybody's steps
    assert window.team_step == 0
    for agent in range(6):
        assert window.admit(agent, 1)
    assert window.team_step == 1
    assert not window.admit(3, 2 + STEP_WINDOW)  # still refused once the team moves on
    assert window.admit(3, 1 + STEP_WINDOW)  # running ahead within the window is fine


def test_a_server_that_starts_late_follows_the_team_once_half_have_sent() -> None:
    """A restarted server sees step 3000 first: taken once the lower median reaches it."""
    window = StepWindow.of(6)
    assert [window.admit(agent, 3000) for agent in range(6)] == [False] * 3 + [True] * 3
    assert window.team_step == 3000
    assert all(window.admit(agent, 3001) for agent in range(6))


def test_two_agents_one_running_away() -> None:
    window = StepWindow.of(2)
    assert window.admit(0, 5) is True  # the lower median is agent 1's -1: 5 is in the window
    assert window.admit(1, 10**6) is False
    assert window.team_step == 5
