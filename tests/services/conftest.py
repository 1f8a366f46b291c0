"""Fixtures of the service tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from swarmshare.services.launcher import free_port
from swarmshare.services.network.transport import Router, router_config


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A Zenoh router hosted in this process on a free loopback port: its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(router_config([endpoint]))
    yield endpoint
    router.close()
