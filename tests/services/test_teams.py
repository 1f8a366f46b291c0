"""The team sweep flies small teams safely and exactly in both modes, lists a team the map
cannot take as refused, and fails on any unsafe or inexact flight."""

from __future__ import annotations

from typing import Any

import pytest

from swarmshare.protocol.errors import SchemeError
from swarmshare.services.bench import flight, teams


def test_a_fast_subset_of_the_sweep_flies_safely_and_exactly() -> None:
    result = teams.run(agents=(3, 24), servers=(5,), seeds=1)
    flown = [c for c in result["cells"] if "flights" in c]
    assert {(c["agents"], c["privacy"]) for c in flown} == {(3, "state"), (3, "model")}
    for cell in flown:
        (f,) = cell["flights"]
        assert f["problems"] == [], cell
        assert f["control_nmse"] <= teams.NMSE_MAX and f["collisions"] == 0
        assert f["reached_goal"]
    refused = [c for c in result["cells"] if "refused" in c]
    assert [c["agents"] for c in refused] == [24, 24]
    assert "at most 18 agents fit this map" in refused[0]["refused"]
    assert result["failed_flights"] == 0
    teams.check(result)  # passes


GOOD: dict[str, Any] = {
    "collisions": 0,
    "min_pair_distance_m": 1.9,
    "min_obstacle_clearance_m": 0.4,
    "reached_goal": True,
    "control_nmse": 1e-20,
}


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"collisions": 1, "min_pair_distance_m": 0.5}, "closest pair 0.50 m (d_min 0.8 m)"),
        ({"min_pair_distance_m": 0.79}, "closest pair 0.79 m (d_min 0.8 m)"),
        ({"min_obstacle_clearance_m": -0.01}, "entered an obstacle by 0.01 m"),
        ({"reached_goal": False}, "goal not reached"),
        ({"control_nmse": 2e-12}, "control NMSE 2e-12"),
        ({"control_nmse": None}, "control NMSE None"),
    ],
)
def test_each_kind_of_failure_fails_the_sweep(change: dict[str, Any], problem: str) -> None:
    assert teams.problems(GOOD, 0.8) == []
    flight = {**GOOD, **change, "seed": 0}
    flight["problems"] = teams.problems(flight, 0.8)
    assert flight["problems"] == [problem]
    cell = {"agents": 9, "servers": 7, "privacy": "model", "flights": [flight]}
    with pytest.raises(teams.TeamFailure) as failed:
        teams.check({"cells": [cell]})
    assert str(failed.value) == f"1 failed flights: 9 agents on 7 servers (model) seed 0: {problem}"


def test_a_failed_gain_computation_fails_its_flights_and_the_sweep(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def refuse(cfg: object) -> None:
        raise SchemeError("the masked matrix is singular (condition 1.0e+13)")

    monkeypatch.setattr(flight, "model_gains", refuse)
    result = teams.run(agents=(3,), servers=(5,), privacy=("model",), seeds=2)
    (cell,) = result["cells"]
    assert cell["failed"] == 2 and result["failed_flights"] == 2
    assert cell["flights"][0]["problems"] == [
        "gain computation: the masked matrix is singular (condition 1.0e+13)"
    ]
    assert "failed 2/2: gain computation" in teams.render(result)
    with pytest.raises(teams.TeamFailure, match="3 agents on 5 servers \\(model\\) seed 1"):
        teams.check(result)
