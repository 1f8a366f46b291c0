"""The server's lifecycle table."""

from __future__ import annotations

from services.server import NEXT, Phase


def test_every_phase_is_reached_from_starting_and_every_path_ends_serving() -> None:
    reached, frontier = {Phase.STARTING}, [Phase.STARTING]
    while frontier:
        for nxt in NEXT[frontier.pop()]:
            if nxt not in reached:
                reached.add(nxt)
                frontier.append(nxt)
    assert reached == set(Phase)
    assert [p for p in Phase if not NEXT[p]] == [Phase.SERVING]  # the only end
    assert Phase.STARTING not in set().union(*NEXT.values())  # nothing goes back
