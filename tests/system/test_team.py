"""A team that shrinks in flight (``[[mission.events]]``), with real processes in real time.

``scenarios/leave.toml``: the paper mission in state privacy, agent 4 leaving at 18 s and
agent 1 at 28 s. Each leaver moves out beside the lane, brakes and lands; the others re-form
on the circle; the servers serve the smaller team from each landing on.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmshare.protocol.mission import LEAVE_S
from tests.system.helpers import REPO, agent_steps, event, read_json, run_mission, tracebacks

pytestmark = [pytest.mark.system, pytest.mark.timeout(400)]

LEAVE = REPO / "scenarios" / "leave.toml"
NMSE_TOL = 1e-12
LEAVES = {4: 180, 1: 280}  # agent: the step it leaves at


def test_two_agents_leave_land_clear_and_the_others_re_form_within_5_s(tmp_path: Path) -> None:
    run = run_mission(tmp_path / "run", "--scenario", str(LEAVE), timeout=300)
    assert run.returncode == 0, run.tail
    assert tracebacks(run.out) == []
    m = run.metrics
    assert m["collisions"] == 0
    assert m["control_nmse"] is not None and m["control_nmse"] <= NMSE_TOL
    assert m["reached_goal"]
    assert [(e["leave"], e["at_s"]) for e in m["events"]] == [(4, 18.0), (1, 28.0)]
    for e in m["events"]:
        assert e["reformed_s"] is not None and e["reformed_s"] <= 5.0, m["events"]
    landed_steps = 0
    for i, records in enumerate(agent_steps(run.out)):
        assert len(records) == m["steps"]
        if i not in LEAVES:
            assert all(r.status != "landed" for r in records)
            continue
        landed = LEAVES[i] + round(LEAVE_S / 0.1)
        assert [r.step for r in records if r.status == "landed"] == list(range(landed, m["steps"]))
        landed_steps += m["steps"] - landed
        # it flew on shares to its landing spot, then stood there
        assert sum(r.secure is not None for r in records[LEAVES[i] : landed]) > 0.8 * (
            landed - LEAVES[i]
        )
        ground = {tuple(r.x[:2]) for r in records[landed:]}
        assert len(ground) == 1
        where = event(run.out / "logs" / f"agent-{i}.log", "landing")
        assert where is not None and where["step"] == landed
    assert m["landed_steps"] == landed_steps
    # no server was sent an input by an agent that had landed, nor waited for one
    for j in range(13):
        node = read_json(run.out / "nodes" / f"server-{j}.json")
        assert node is not None
        assert node["faults"].get("landed_agent_input", 0) == 0
