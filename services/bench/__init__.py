"""Benchmarks and sweeps: ``swarmshare bench``."""

from __future__ import annotations

from pathlib import Path

#: The scenarios the benches fly: scenarios/ in the repository, swarmshare/scenarios installed.
SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
