"""The in-process closed loop (services.bench.flight) and the stress benchmark's verdict."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmshare.services import cli
from swarmshare.services.analysis import metrics
from swarmshare.services.bench import flight, stress
from swarmshare.services.config import load_config

REPO = Path(__file__).resolve().parents[2]
SWAP = REPO / "scenarios" / "stress" / "swap.toml"
#: Four agents swap to the opposite slots over 8 m: all four references meet in the middle.
COMPACT = {
    "mission.agents": 4,
    "mission.goal_m": (8.0, 0.0),
    "mission.duration_s": 14.0,
    "mission.formation_radius_m": 2.0,
}


def test_swapping_agents_collide_without_the_separation_test(tmp_path: Path) -> None:
    cfg = load_config(SWAP, {**COMPACT, "control.separation": False})
    result = flight.summary(flight.write_run(cfg, tmp_path, flight.fly(cfg, seed=3)))
    assert result["collisions"] > 0
    assert result["alerts"] == 0


def test_the_separation_test_keeps_swapping_agents_apart(tmp_path: Path) -> None:
    cfg = load_config(SWAP, COMPACT)
    records = flight.fly(cfg, seed=3)
    result = flight.summary(flight.write_run(cfg, tmp_path, records))
    assert result["collisions"] == 0
    assert result["min_pair_distance_m"] >= cfg.control.min_separation_m
    assert result["alerts"] > 0 and result["bearings"] > 0
    # every agent read the test every step (no failure window here)
    assert all(r.separation_read for recs in records for r in recs)
    # a flight is reproducible from its seed
    again = flight.fly(cfg, seed=3)
    assert [r.x.tolist() for r in again[0]] == [r.x.tolist() for r in records[0]]


def test_stress_bench_fails_on_an_unsafe_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    unsafe = tmp_path / "unsafe.toml"
    unsafe.write_text(
        SWAP.read_text()
        .replace("agents = 6", "agents = 4")
        .replace("goal_m = [25.0, 0.0]", "goal_m = [8.0, 0.0]")
        .replace("duration_s = 36.0", "duration_s = 14.0")
        .replace("formation_radius_m = 3.0", "formation_radius_m = 2.0")
        + "\n[control]\nseparation = false\n"
    )
    out = tmp_path / "stress.json"
    code = cli.main(
        ["bench", "stress", "--scenario", str(unsafe), "--seeds", "1", "--out", str(out)]
    )
    assert code == cli.EXIT_FAILURE
    assert "1 unsafe flights: unsafe seed 0" in capsys.readouterr().err
    assert '"unsafe_flights": 1' in out.read_text()


def test_stress_bench_names_a_missing_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "stress", "--scenario", "nope.toml"]) == cli.EXIT_USAGE
    assert "--scenario: no such file: nope.toml" in capsys.readouterr().err


def test_the_shipped_stress_scenarios_load() -> None:
    names = {p.stem for p in stress.scenarios()}
    assert names >= {"crossing", "swap", "dense", "narrow", "twelve"}
    for path in stress.scenarios():
        cfg = load_config(path)
        assert cfg.mission.start_jitter_m > 0  # --seed perturbs the starts


def test_bearings_are_held_while_the_separation_test_cannot_be_read(tmp_path: Path) -> None:
    """Links cut while four swapping agents are alerted about each other: each keeps obeying
    the bearings it read last for as long as it cannot read the test, and they stay apart
    (flying the fallback with no bearings, the same cut comes to four collisions)."""
    cfg = load_config(SWAP, {**COMPACT, "mission.failure_window_s": (5.0, 6.5)})
    records = flight.fly(cfg, seed=3)
    result = flight.summary(flight.write_run(cfg, tmp_path, records))
    assert result["collisions"] == 0
    assert result["min_pair_distance_m"] >= cfg.control.min_separation_m
    for recs in records:
        cut = [r for r in recs if not r.link_up]
        last_read = next(r for r in reversed(recs) if r.link_up and r.t_s < 5.0)
        assert last_read.bearings  # alerted when the links went down
        assert all(r.held_bearings == last_read.bearings for r in cut)
        assert all(r.held_bearings == () for r in recs if r.link_up)


def test_in_process_leavers_land_clear_a_joiner_flies_in_and_the_team_re_forms(
    tmp_path: Path,
) -> None:
    """``scenarios/team.toml`` on shares in process: two agents leave and land, a spare
    joins, the team re-forms within 5 s of each event, exactly as the plaintext controller
    of each step's team would fly it, and nobody comes near anybody."""
    cfg = load_config(REPO / "scenarios" / "team.toml", {"timing.speed": "max"})
    records = flight.fly(cfg, seed=1)
    result = flight.write_run(cfg, tmp_path, records)
    assert result["collisions"] == 0
    assert result["min_pair_distance_m"] > cfg.control.alert_radius_m
    assert result["reached_goal"]
    assert [(e.get("leave"), e.get("join")) for e in result["events"]] == [
        (4, None),
        (None, 6),
        (1, None),
    ]
    assert all(e["reformed_s"] is not None and e["reformed_s"] <= 5.0 for e in result["events"])
    assert result["formation_error_rms_m"] < 0.05
    nmse = metrics.control_nmse(records, metrics.plaintext_controls(cfg, records))
    assert nmse is not None and nmse <= 1e-12
    assert result["fallback_steps"] == 0
    statuses = [{r.status for r in recs} for recs in records]
    assert [s == {"secure"} for s in statuses] == [True, False, True, True, False, True, False]
    assert statuses[1] == statuses[4] == {"secure", "landed"}
    assert statuses[6] == {"standby", "secure"}
    # the spare held its spot until it joined at 19 s, then flew secure only
    waiting = [r for r in records[6] if r.status == "standby"]
    assert [r.step for r in waiting] == list(range(190))
    assert max(float(np.linalg.norm(r.x[:2] - (21.0, -3.5))) for r in waiting) < 0.1
