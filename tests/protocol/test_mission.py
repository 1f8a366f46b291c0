"""The public plan on the step grid (protocol.mission.Timeline), and a team that shrinks
(protocol.mission.Team)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from swarmshare.protocol.control import Formation, embed_plan, formation_model, plan_matrix
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.mission import (
    LAND_S,
    LEAVE_S,
    REFORM_DELAY_S,
    REFORM_S,
    Circle,
    Leave,
    Plan,
    Squeeze,
    Team,
    Timeline,
    origins_of,
    plan_path,
)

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


def _leaves(*leaves: tuple[int, float]) -> Team:
    return Team(6, tuple(Leave.at(agent, round(at_s / DT_S), DT_S) for agent, at_s in leaves))


def test_a_team_loses_each_leaver_when_it_has_landed_and_its_slot_at_once() -> None:
    team = _leaves((4, 18.0), (1, 28.0))
    first, second = team.leaves
    assert (first.step, first.landed) == (180, 180 + round(LEAVE_S / DT_S))
    assert team.members(first.landed - 1) == (0, 1, 2, 3, 4, 5)
    assert team.members(first.landed) == (0, 1, 2, 3, 5)
    assert team.members(10_000) == (0, 2, 3, 5)
    assert team.out(first.step - 1) == frozenset()
    assert team.out(first.step) == {4}
    assert team.changes() == (first.landed, second.landed)
    with pytest.raises(SchemeError, match="order"):
        Team(6, (second, first))


@pytest.mark.parametrize("left", [{4}, {0}, {1, 4}, {0, 1, 2, 3, 4}])
def test_the_others_share_the_circle_evenly_turned_to_stay_near_their_slots(left: set[int]) -> None:
    plan = _plan(swap=False)
    before, after = plan.slot_offsets(), plan.without(frozenset(left)).slot_offsets()
    stay = [i for i in range(6) if i not in left]
    angles = np.sort(np.mod(np.arctan2(after[stay, 1], after[stay, 0]), 2 * np.pi))
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * np.pi]]))
    assert np.allclose(gaps, 2 * np.pi / len(stay))
    assert np.allclose(np.linalg.norm(after[stay], axis=1), plan.radius_m)
    # no turn of the even spacing moves the staying agents less
    moved = np.sum(np.linalg.norm(after[stay] - before[stay], axis=1) ** 2)
    for turn in np.linspace(-np.pi / 6, np.pi / 6, 61):
        c, s = np.cos(turn), np.sin(turn)
        turned = after[stay] @ np.array([[c, s], [-s, c]])
        assert moved <= np.sum(np.linalg.norm(turned - before[stay], axis=1) ** 2) + 1e-9


def test_a_leave_re_forms_the_others_smoothly_and_parks_the_leaver_beside_the_lane() -> None:
    plan = _plan(swap=False)
    team = _leaves((4, 18.0))
    leave = team.leaves[0]
    aside = 4.0
    timeline = Timeline.of(plan, DT_S, 400, team, aside_m=aside)
    whole = Timeline.of(plan, DT_S, 400)
    assert np.array_equal(timeline.refs[: leave.step], whole.refs[: leave.step])
    stay = [0, 1, 2, 3, 5]
    t = np.arange(len(timeline.refs), dtype=np.float64) * DT_S
    settled = leave.step + round((REFORM_DELAY_S + REFORM_S) / DT_S)
    new = plan.without(frozenset({4})).agent_refs(t)
    assert np.allclose(timeline.refs[settled:, stay], new[settled:, stay])
    # the references stay continuous and within the safety filter's reach
    for agent in range(6):
        pos, vel = timeline.refs[:, agent, :2], timeline.refs[:, agent, 2:]
        assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) < 3.0 * DT_S
        integrated = pos[:-1] + DT_S * (vel[:-1] + vel[1:]) / 2
        assert np.max(np.linalg.norm(integrated - pos[1:], axis=1)) < 1e-2
    # the leaver is at rest before it lands, where the formation's circle passes at least
    # the alert radius (1.5 m) clear: aside_m = R + 1.5 m + 0.5 m from the centre line
    hold = timeline.refs[leave.landed - round(LAND_S / DT_S) :, 4]
    assert np.allclose(hold[:, 2:], 0.0) and np.allclose(hold[:, :2], hold[0, :2])
    centre, _ = plan.paths[0].centre(t[leave.step :])
    assert np.min(np.linalg.norm(centre - hold[0, :2], axis=1)) >= plan.radius_m + 1.5


def test_a_smaller_team_s_plan_gain_embeds_with_zeros_for_the_others() -> None:
    formation = Formation(agents=5, plan_steps=3)
    members = [0, 1, 3, 4]
    small = plan_matrix(formation_model(replace(formation, agents=4)), 10, 3)
    embedded = embed_plan(small, members, 5)
    z = np.random.default_rng(0).normal(size=(13, 5, 4))
    got = (embedded @ z.reshape(-1)).reshape(3, 5, 2)
    assert np.array_equal(got[:, 2], np.zeros((3, 2)))
    assert np.allclose(got[:, members].reshape(-1), small @ z[:, members].reshape(-1), atol=1e-12)
