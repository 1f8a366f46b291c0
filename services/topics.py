"""Zenoh key expressions of a mission (documented in docs/architecture.md).

Everything lives under ``swarmshare/<mission>/``; one key per sending node and message kind,
so a subscriber picks traffic by wildcard and every message is one publication (batched:
a node's message for all its recipients travels as one sample).
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.wire import decimal

ROOT = "swarmshare"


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


@dataclass(frozen=True)
class Topics:
    """Key expressions of one mission."""

    mission: str

    @property
    def prefix(self) -> str:
        """``swarmshare/<mission>``."""
        return f"{ROOT}/{self.mission}"

    def inputs(self, agent: str) -> str:
        """Agent -> servers: state and prediction shares (and model shares at start)."""
        return f"{self.prefix}/in/{agent}"

    def rounds(self, server: str) -> str:
        """Server -> servers: round-program traffic."""
        return f"{self.prefix}/round/{server}"

    def outputs(self, server: str) -> str:
        """Server -> agents: control shares."""
        return f"{self.prefix}/out/{server}"

    def hello(self, node: str) -> str:
        """Node -> node: greetings that confirm each other's sessions."""
        return f"{self.prefix}/hello/{node}"

    def status(self, node: str) -> str:
        """Public progress (step number and latency only; no secrets)."""
        return f"{self.prefix}/status/{node}"

    def all(self, kind: str) -> str:
        """Wildcard over every node's key of one kind (``in``, ``round``, ...)."""
        return f"{self.prefix}/{kind}/*"
