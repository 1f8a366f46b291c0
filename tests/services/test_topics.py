"""Key expressions and node names."""

from __future__ import annotations

from swarmshare.protocol.parties import server_party


def test_liveliness_names_from_outsiders_are_not_trusted() -> None:
    assert server_party("server-3", 13) == 3
    for forged in ("server-13", "server--1", "server-x", "agent-3", "server-", "server-3/x"):
        assert server_party(forged, 13) is None
