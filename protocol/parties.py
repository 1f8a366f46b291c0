"""Who is who: node names (``server-3``, ``agent-0``) and the party ids envelopes carry."""

from __future__ import annotations

from swarmshare.protocol.wire import decimal


def server_name(j: int) -> str:
    """Node name of server ``j``."""
    return f"server-{j}"


def agent_name(i: int) -> str:
    """Node name of agent ``i``."""
    return f"agent-{i}"


#: Envelope party ids: servers are 0..n-1, agents AGENT_BASE + i.
AGENT_BASE = 1000


def party_of(node: str) -> int:
    """Envelope party id of a node name (``"server-3"``, ``"agent-0"``; canonical only, so
    ``node_of(party_of(name)) == name``)."""
    role, _, index = node.partition("-")
    number = decimal(index)
    if role == "server" and number is not None and number < AGENT_BASE:
        return number
    if role == "agent" and number is not None:
        return AGENT_BASE + number
    raise ValueError(f"not a node name: {node!r}")


def node_of(party: int) -> str:
    """Node name of an envelope party id."""
    return agent_name(party - AGENT_BASE) if party >= AGENT_BASE else server_name(party)


def server_party(node: str, servers: int) -> int | None:
    """Party id of a server name from a liveliness key, or None for anything else.

    Liveliness tokens are not authenticated (Zenoh ACLs are the deploy-time guard), so a
    malformed or out-of-range name from an outsider is ignored rather than trusted.
    """
    role, _, index = node.partition("-")
    number = decimal(index)
    if role != "server" or number is None or number >= servers:
        return None
    return number
