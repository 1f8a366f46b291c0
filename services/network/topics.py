"""Zenoh key expressions of a mission (documented in docs/architecture.md).

Everything lives under ``swarmshare/<mission>/``; one key per sending node and message kind,
so a subscriber picks traffic by wildcard and every message is one publication (batched:
a node's message for all its recipients travels as one sample), but for a round's large
contributions, which go to each recipient on a key of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "swarmshare"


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

    def rounds_to(self, server: str, recipient: str) -> str:
        """Server -> one server: a round's large contribution for that server alone."""
        return f"{self.prefix}/round/{server}/{recipient}"

    def rounds_for(self, recipient: str) -> str:
        """Wildcard over every server's :meth:`rounds_to` ``recipient``."""
        return f"{self.prefix}/round/*/{recipient}"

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
