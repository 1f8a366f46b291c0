"""A team that cannot pass the map's obstacles is refused before anything flies."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmshare.protocol.errors import ConfigError
from swarmshare.services.bench.stress import scenarios
from swarmshare.services.config import load_config
from swarmshare.services.mission import check_fits, obstacle_incursion

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
TEAM = PAPER.with_name("team.toml")


@pytest.mark.parametrize("path", [PAPER, TEAM, *scenarios()], ids=lambda p: p.stem)
def test_every_shipped_scenario_fits_its_map(path: Path) -> None:
    check_fits(load_config(path))


def test_a_leaver_whose_way_out_crosses_an_obstacle_is_refused_naming_the_event() -> None:
    """Agent 1 sits on the obstacles' side of the lane: leaving at 5 s, it would move out
    into the first obstacle; at 25 s the formation is past both."""
    events = [{"at_s": 25.0, "leave": 4}, {"at_s": 5.0, "leave": 1}][::-1]
    cfg = load_config(PAPER, {"mission.events": events, "protocol.privacy": "state"})
    with pytest.raises(ConfigError) as caught:
        check_fits(cfg)
    assert caught.value.key == "mission.events[0]"
    assert "agent 1's way out after leaving at 5 s enters obstacle 0 at (8, 5)" in str(caught.value)
    assert "moves out to 4.00 m beside its formation's centre line" in str(caught.value)
    later = [{"at_s": 25.0, "leave": 1}, {"at_s": 33.0, "leave": 4}]
    check_fits(load_config(PAPER, {"mission.events": later, "protocol.privacy": "state"}))


def test_a_joiner_waiting_where_the_formation_passes_is_refused_naming_the_spot() -> None:
    """A waiting agent is outside the separation test: the formation must pass its spot by
    the alert radius plus half a metre; (20, -1.5) is next to its lane."""
    join = {"at_s": 25.0, "join": 6, "from_m": [20.0, -1.5]}
    cfg = load_config(TEAM, {"mission.events": [join]})
    with pytest.raises(ConfigError) as caught:
        check_fits(cfg)
    assert caught.value.key == "mission.events[0].from_m"
    assert "from where agent 6 waits" in str(caught.value)
    assert str(caught.value).endswith("wait farther from the formation's lane")


@pytest.mark.parametrize("agents", range(1, 19))
def test_up_to_eighteen_agents_pass_the_paper_obstacles(agents: int) -> None:
    check_fits(load_config(PAPER, {"mission.agents": agents}))


def test_a_team_too_large_for_the_map_is_refused_with_the_largest_that_fits() -> None:
    cfg = load_config(PAPER, {"mission.agents": 24})
    depth, _, obstacle, _ = obstacle_incursion(cfg) or (0.0, 0, 0, 0.0)
    assert depth > 1.0 and obstacle == 1  # slots 2 m inside the second obstacle
    with pytest.raises(ConfigError) as caught:
        check_fits(cfg)
    assert caught.value.key == "mission.agents"
    assert "24 agents: a formation of radius 7.67 m cannot pass the obstacles" in str(caught.value)
    assert str(caught.value).endswith("at most 18 agents fit this map (or move the obstacles)")


def test_an_explicit_radius_too_wide_for_the_map_is_refused_with_the_widest_that_fits() -> None:
    cfg = load_config(PAPER, {"mission.agents": 16, "mission.formation_radius_m": 7.0})
    with pytest.raises(ConfigError) as caught:
        check_fits(cfg)
    assert caught.value.key == "mission.formation_radius_m"
    assert str(caught.value).endswith("at most 5.93 m fits this map")
    check_fits(load_config(PAPER, {"mission.agents": 16, "mission.formation_radius_m": 5.93}))


def test_swapped_slots_without_the_separation_test_are_refused() -> None:
    """Swapping slots sends every agent through the middle at once: with the separation
    test that is what it resolves (``bench stress``); without it, a collision by design."""
    swap = next(p for p in scenarios() if p.stem == "swap")
    check_fits(load_config(swap))
    with pytest.raises(ConfigError) as caught:
        check_fits(load_config(swap, {"control.separation": False}))
    assert caught.value.key == "control.separation"
    assert "references come 0.00 m apart" in str(caught.value)
    assert str(caught.value).endswith("(1.05 m): turn the separation test on")


def test_two_groups_in_their_lanes_need_no_separation_test_to_pass() -> None:
    crossing = next(p for p in scenarios() if p.stem == "crossing")
    check_fits(load_config(crossing, {"control.separation": False}))
