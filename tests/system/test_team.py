"""A team that changes in flight (``[[mission.events]]``), with real processes in real time.

``scenarios/team.toml``: the paper mission in state privacy with a roster of 7: agent 4
leaves at 8 s, agent 6 (waiting beside the lane) joins at 19 s, agent 1 leaves at 28 s. A
leaver moves out beside the lane, brakes and lands; the joiner flies in; the others re-form
on the circle; the servers serve each step's team.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmshare.protocol.mission import LEAVE_S
from swarmshare.services.analysis.metrics import load_steps
from swarmshare.services.config import load_config
from tests.system.helpers import REPO, event, read_json, run_mission, tracebacks

#: A whole 40 s mission in real time: with `make test-slow` (the in-process flight of the same
#: scenario is in `make test`: tests/services/test_flight.py).
pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(400)]

TEAM = REPO / "scenarios" / "team.toml"
NMSE_TOL = 1e-12
DT_S = 0.1
LEAVES = {4: 80, 1: 280}  # agent: the step it leaves at
JOIN = (6, 190)  # the spare and the step it joins at


def test_agents_leave_and_land_a_spare_joins_and_the_team_re_forms_within_5_s(
    tmp_path: Path,
) -> None:
    run = run_mission(tmp_path / "run", "--scenario", str(TEAM), timeout=300)
    assert run.returncode == 0, run.tail
    assert tracebacks(run.out) == []
    m = run.metrics
    assert m["collisions"] == 0
    assert m["control_nmse"] is not None and m["control_nmse"] <= NMSE_TOL
    assert m["reached_goal"]
    assert [(e.get("leave"), e.get("join"), e["at_s"]) for e in m["events"]] == [
        (4, None, 8.0),
        (None, 6, 19.0),
        (1, None, 28.0),
    ]
    for e in m["events"]:
        assert e["reformed_s"] is not None and e["reformed_s"] <= 5.0, m["events"]
        assert e["secure_fraction"] >= 0.8, m["events"]  # the team flew secure through it
    cfg = load_config(run.out / "run.toml")
    records = load_steps(run.out, cfg.mission.agents)
    steps = m["steps"]
    landed_steps = 0
    for i, recs in enumerate(records):
        assert len(recs) == steps
        statuses = [r.status for r in recs]
        if i in LEAVES:
            landed = LEAVES[i] + round(LEAVE_S / DT_S)
            assert [k for k, s in enumerate(statuses) if s == "landed"] == list(
                range(landed, steps)
            )
            landed_steps += steps - landed
            # it flew on shares to its landing spot, then stood there
            flown = recs[LEAVES[i] : landed]
            assert sum(r.secure is not None for r in flown) > 0.8 * len(flown)
            assert len({tuple(r.x[:2]) for r in recs[landed:]}) == 1
            where = event(run.out / "logs" / f"agent-{i}.log", "landing")
            assert where is not None and where["step"] == landed
        elif i == JOIN[0]:
            assert statuses[: JOIN[1]] == ["standby"] * JOIN[1]
            joined = recs[JOIN[1] :]
            assert sum(r.secure is not None for r in joined) > 0.8 * len(joined)
        else:
            assert "landed" not in statuses and "standby" not in statuses
    assert m["landed_steps"] == landed_steps
    assert m["standby_steps"] == JOIN[1]
    # no server was sent an input by an agent out of the team
    for j in range(13):
        node = read_json(run.out / "nodes" / f"server-{j}.json")
        assert node is not None
        assert node["faults"].get("input_outside_team", 0) == 0
