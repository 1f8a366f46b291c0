"""Byzantine servers: tampered shares in rounds and outputs, through the runtime."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.system.helpers import agent_steps, run_mission

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

SHORT = ("--speed", "max", "--duration", "3", "--set", "mission.failure_window_s=[]")


@pytest.mark.slow
def test_two_byzantine_servers_are_corrected_and_named(tmp_path: Path) -> None:
    """model/beaver, t = 4, n = 13: servers 3 and 7 send random shares in every Beaver
    opening of the Riccati recursion and in every output. Openings and outputs are
    decoded robustly: the gains and every control stay exact, both servers are named, and
    the agents stop listening to them."""
    run = run_mission(
        tmp_path / "byz2",
        *SHORT,
        "--privacy", "model", "--mult", "beaver",
        "--set", "faults.byzantine=[3, 7]", "--set", 'faults.byzantine_mode="random"',
    )  # fmt: skip
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert {3, 7} <= set(m["servers_flagged"])  # what the liars report themselves is noise
    assert m["servers_first_named_at_step"] == {"server-3": 0, "server-7": 0}
    assert m["deadline_misses"] == 0 and m["secure_steps"] == m["steps"] * m["agents"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    honest = [run.out / "nodes" / f"server-{j}.json" for j in range(13) if j not in (3, 7)]
    flagged_in_rounds = {s for p in honest for s in json.loads(p.read_text())["wrong_servers"]}
    assert flagged_in_rounds == {3, 7}  # caught in the Riccati's openings too
    steps = agent_steps(run.out)
    # after the first step nobody decodes with their shares any more
    assert all(not r.wrong for recs in steps for r in recs[1:])


@pytest.mark.slow
def test_too_many_byzantine_servers_make_agents_fall_back(tmp_path: Path) -> None:
    """Three tampering servers exceed what degree-2t outputs from 13 servers can correct (2):
    decoding fails, and the agents fly their local fallback instead of a wrong control (the
    outputs are all that is tampered, so the cheaper ``reshare`` setup does)."""
    run = run_mission(
        tmp_path / "byz3",
        *SHORT,
        "--privacy", "model", "--mult", "reshare",
        "--set", "faults.byzantine=[1, 5, 9]", "--set", 'faults.byzantine_mode="scaled"',
        "--set", 'faults.byzantine_in=["outputs"]',
    )  # fmt: skip
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert m["secure_steps"] == 0  # never a control decoded from tampered shares
    assert m["deadline_misses"] == m["steps"] * m["agents"]
    assert m["fallback_reasons"] == {
        "shares are inconsistent beyond what can be corrected": m["steps"] * m["agents"]
    }
    assert m["collisions"] == 0
    steps = agent_steps(run.out)
    assert all(r.secure is None and r.shares > 0 for recs in steps for r in recs)


def test_subtle_liars_are_named_at_once_and_a_wrong_share_dealer_costs_nothing(
    tmp_path: Path,
) -> None:
    """model/reshare, n = 13: servers 4 and 9 add 0.99e-9 of each output share's size to it,
    just inside what the former relative check (1e-9) accepted, where the control moved by
    about 3 m/s^2; and server 4, one of the canonical zero-mask dealers, deals the strongest
    deal its check keeps: wrong shares to the t = 4 servers 9 to 12 (read past, so it is
    not named). Each of them sees that its own check answer was read past, so it knows its
    masks are wrong and recovers them from the others before it answers (unwarned, three
    honest servers would answer every agent with wrong shares, and with the two liars the
    agents could not correct them). The agents' exact check names both liars at the first
    step and corrects them; every control stays exact."""
    run = run_mission(
        tmp_path / "subtle",
        *SHORT,
        "--privacy", "model", "--mult", "reshare",
        "--set", "faults.byzantine=[4, 9]", "--set", 'faults.byzantine_mode="subtle"',
        "--set", 'faults.byzantine_in=["outputs", "masks"]',
    )  # fmt: skip
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert m["servers_flagged"] == [4, 9]
    assert m["servers_first_named_at_step"] == {"server-4": 0, "server-9": 0}
    assert m["secure_steps"] == m["steps"] * m["agents"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    for j in range(13):
        if j in (4, 9):
            continue
        result = json.loads((run.out / "nodes" / f"server-{j}.json").read_text())
        assert result["wrong_servers"] == [], j
        log = [json.loads(line) for line in (run.out / "logs" / f"server-{j}.log").open()]
        wronged = {e["block"] for e in log if e["event"] == "masks_dealt_wrong"}
        recovered = {e["block"] for e in log if e["event"] == "mask_part_recovered"}
        assert all(e["dealer"] == 4 for e in log if e["event"] == "mask_part_recovered")
        assert (wronged, recovered) == (({0, 1}, {0, 1}) if j >= 10 else (set(), set())), j


def test_a_combiner_resharing_a_shifted_value_is_named_and_the_gains_computed_without_it(
    tmp_path: Path,
) -> None:
    """model/reshare, n = 13: server 6 re-shares h + 1e-3 instead of its share h in every
    degree reduction of the gain computation and in the final exact re-sharing, the same
    to every server (consistent: unchecked, the gain would be off for the whole mission and
    no agent could see it). The re-sharing checks name it at setup; every honest server
    computes the gains again without it, and every control is exact."""
    run = run_mission(
        tmp_path / "combiner",
        *SHORT,
        "--privacy", "model", "--mult", "reshare",
        "--set", "faults.byzantine=[6]", "--set", 'faults.byzantine_in=["resharing"]',
    )  # fmt: skip
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert m["secure_steps"] == m["steps"] * m["agents"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    for j in (0, 5, 12):
        result = json.loads((run.out / "nodes" / f"server-{j}.json").read_text())
        assert result["wrong_servers"] == [6]
        log = [json.loads(line) for line in (run.out / "logs" / f"server-{j}.log").open()]
        again = [e for e in log if e["event"] == "gains_again"]
        assert [e["named"] for e in again] == [[6]]


def test_gain_shares_are_refreshed_and_a_refresh_dealer_of_the_wrong_degree_is_named(
    tmp_path: Path,
) -> None:
    """model/reshare, n = 13, the gain shares refreshed every mask block (6.4 s), at half
    real time (at speed max the servers reach a deal seconds apart, and a deal whose
    rounds time out is skipped by all): server 3, one of the t + 1 canonical dealers, deals
    its sharings of zero one degree too high (blinding included), so no check of its deal
    can be read. Unnamed, it would fail every refresh it is a dealer of. The 13 answers
    correct any t lying openers, so the unreadable check is the dealer's: it is named, its
    deal left out, and the servers refresh; each epoch is settled alike on every server,
    and every control is exact."""
    run = run_mission(
        tmp_path / "refresh",
        "--speed", "0.5", "--duration", "13", "--set", "mission.failure_window_s=[]",
        "--privacy", "model", "--mult", "reshare", "--set", "protocol.refresh_every_s=6.4",
        "--set", "faults.byzantine=[3]", "--set", 'faults.byzantine_in=["refresh"]',
    )  # fmt: skip
    assert run.returncode == 0, run.tail
    m = run.metrics
    # (deadline misses are not this test's: a real-time run on 2 loaded cores misses some)
    assert m["secure_steps"] > 0.5 * m["steps"] * m["agents"], m["fallback_reasons"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    settled = {}
    for j in range(13):
        log = [json.loads(line) for line in (run.out / "logs" / f"server-{j}.log").open()]
        settled[j] = {
            e["epoch"]: e["event"] for e in log if e["event"] in ("refreshed", "refresh_skipped")
        }
        assert not [e for e in log if e["event"] == "gain_recovered"], j
        if j != 3:
            result = json.loads((run.out / "nodes" / f"server-{j}.json").read_text())
            assert result["wrong_servers"] == [3], j
    assert all(epochs == settled[0] for epochs in settled.values()), settled
    assert sorted(settled[0]) == [1, 2], settled[0]
    assert "refreshed" in settled[0].values(), settled[0]
