"""The public plan on the step grid (protocol.mission.Timeline)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.protocol.mission import Circle, Plan, Squeeze, Timeline, origins_of, plan_path

DT_S = 0.1


def _plan(*, swap: bool) -> Plan:
    obstacles = (Circle((8.0, 5.0), 3.0), Circle((18.0, 7.0), 3.0))
    path = plan_path((0.0, 0.0), (30.0, 10.0), obstacles, clearance_m=2.5, cruise_speed_m_s=1.0)
    squeeze = Squeeze.along(path, obstacles, radius_m=2.0, margin_m=0.5, min_scale=0.5)
    return Plan((path,), 6, 2.0, swap=swap, squeeze=(squeeze,))


@pytest.mark.parametrize("swap", [False, True])
def test_timeline_is_the_plan_on_the_grid_and_holds_at_the_goal(swap: bool) -> None:
    plan = _plan(swap=swap)
    timeline = Timeline.of(plan, DT_S, 50)
    end_step = int(np.ceil(plan.paths[0].duration_s / DT_S))
    assert len(timeline.refs) > end_step  # reaches past the plan's end, not only 50 steps
    for step in (0, 7, 49, end_step - 3):
        times = (step + np.arange(11)) * DT_S
        assert np.array_equal(timeline.window(step, 11), plan.agent_refs(times))
        assert np.array_equal(timeline.at(step), plan.agent_refs(step * DT_S)[0])
        assert np.array_equal(timeline.origins(step), origins_of(plan.agent_refs(step * DT_S)[0]))
    # past the table: the goal references, exactly as the plan gives them there
    late = len(timeline.refs) + 25
    times = (late + np.arange(11)) * DT_S
    assert np.array_equal(timeline.window(late - 5, 11), plan.agent_refs(times - 5 * DT_S))
    assert np.array_equal(timeline.at(late), plan.agent_refs(late * DT_S)[0])
