"""System tests: real router, server and agent processes started by ``swarmshare run``."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "system: launches real swarmshare processes (slow; run one at a time on small machines)",
    )
