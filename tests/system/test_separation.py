"""The separation test through the real runtime: agents swapping slots keep apart."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from tests.system.helpers import agent_steps, run_mission

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

AGENTS = 4
#: Four agents fly to the opposite slots over 8 m: every reference meets in the middle.
SWAP = (
    "--speed", "max", "--privacy", "state", "--agents", str(AGENTS), "--duration", "14",
    "--set", "mission.swap_slots=true", "--set", "mission.obstacles=[]",
    "--set", "mission.goal_m=[8.0, 0.0]", "--set", "mission.failure_window_s=[]",
)  # fmt: skip


def test_swapping_agents_keep_apart_through_the_runtime(tmp_path: Path) -> None:
    run = run_mission(tmp_path / "swap", *SWAP)
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert m["collisions"] == 0
    assert m["min_pair_distance_m"] >= 0.8
    assert m["control_nmse"] <= 1e-12
    per_agent = m["disclosures"]["per_agent"]
    assert sum(a["alerts"] for a in per_agent.values()) > 0
    assert sum(a["bearings"] for a in per_agent.values()) > 0
    steps = agent_steps(tmp_path / "swap", AGENTS)
    # the agents read the test on (nearly) every step: the servers computed it each time
    read = sum(r.separation_read for recs in steps for r in recs)
    assert read >= 0.95 * sum(len(recs) for recs in steps)
    # a bearing only ever comes with an alert of the step before (the partner's grant)
    for recs in steps:
        for before, now in itertools.pairwise(recs):
            assert set(now.bearings) <= set(before.alerts)
