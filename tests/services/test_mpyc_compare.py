"""The MPyC comparison: both sides compute the oracle's u_0; the CLI wires it up."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.control import lqr_control
from swarmshare.services.bench import mpyc_compare
from swarmshare.services.cli import main
from swarmshare.services.launcher import LaunchError

needs_mpyc = pytest.mark.skipif(
    not mpyc_compare.available(), reason="MPyC is not installed (pip install 'swarmshare[mpyc]')"
)

#: MPyC's default SecFxp32 keeps 16 fractional bits (resolution 1.5e-5) through the recursion.
MPYC_NMSE = 1e-5
#: Reconstruction against plaintext.
OUR_NMSE = 1e-12


def _oracle(horizon: int, agents: int = 1) -> np.ndarray:
    _, model, x0 = mpyc_compare.problem(horizon, agents)
    return lqr_control(model, x0, np.zeros((horizon + 1, x0.size)))


def _our_children() -> list[int]:
    """Live (not yet reaped) children of this process."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == os.getpid():
            kids.append(int(stat.parent.name))
    return kids


def test_the_joint_problem_couples_the_agents_and_gives_each_its_own_state() -> None:
    formation, model, x0 = mpyc_compare.problem(10, agents=6)
    assert (x0.size, model.b.shape[1], formation.shape_weight) == (24, 12, 5.0)
    assert np.any(model.q[:4, 4:8] != 0)  # neighbours' positions weigh on each other
    states = x0.reshape(6, 4)
    assert np.allclose(np.linalg.norm(states, axis=1), np.linalg.norm(mpyc_compare.X0))
    assert len({tuple(np.round(s, 9)) for s in states}) == 6
    one, model1, x1 = mpyc_compare.problem(10)
    assert one.shape_weight == 0.0 and x1.tolist() == list(mpyc_compare.X0)
    assert model1.q.tolist() == np.diag([10.0, 10.0, 0.0, 0.0]).tolist()


@needs_mpyc
def test_both_sides_compute_the_oracle_control_of_a_joint_problem() -> None:
    result = mpyc_compare.run(parties=4, agents=2, horizon=2)
    want = _oracle(2, agents=2)
    assert result["problem"]["u0_plain"] == pytest.approx(want.tolist())
    assert result["problem"]["states"] == 8
    assert result["threshold"] == 1
    mpyc = result["mpyc"]
    np.testing.assert_allclose(mpyc["u0"], want, atol=1e-2)
    assert mpyc["nmse"] < MPYC_NMSE
    assert mpyc["messages"] > 0 and mpyc["bytes"] > 0
    for mult in ("beaver", "reshare"):
        ours = result["ours"][mult]
        np.testing.assert_allclose(ours["u0"], want, rtol=1e-6)
        assert ours["nmse"] < OUR_NMSE
        assert result["ratio_mpyc_over_ours_zenoh"][mult]["time"] > 0
        assert result["ours_zenoh"][mult]["nmse"] < OUR_NMSE
    assert result["ours"]["beaver"]["triples"] > 0
    assert result["ours"]["reshare"]["triples"] == 0
    zenoh = result["ours_zenoh"]  # the time compared with MPyC's includes beaver's triples
    assert zenoh["beaver"]["triples_s"] > 0 and zenoh["reshare"]["triples_s"] == 0
    for r in zenoh.values():
        assert r["total_s"] == r["triples_s"] + r["gains_s"]
    table = mpyc_compare.render(result)
    assert "MPyC 0." in table and "swarmshare beaver" in table and "swarmshare reshare" in table
    for mult in ("beaver", "reshare"):  # the rounds each side really ran, side by side
        rounds = result["ours_zenoh"][mult]["rounds"]
        assert rounds > mpyc_compare.online_rounds(mpyc_compare.problem(2, agents=2)[0])
        assert f"{rounds:8.0f}" in table
        assert f"{zenoh[mult]['total_s']:9.2f}" in table


@needs_mpyc
@pytest.mark.slow
def test_cli_writes_the_side_by_side_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "mpyc.json"
    assert main(["bench", "mpyc", "--parties", "4", "--json", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == printed
    assert printed["parties"] == 4 and printed["problem"]["horizon"] == 10
    assert printed["mpyc"]["nmse"] < MPYC_NMSE
    assert printed["ours"]["reshare"]["nmse"] < OUR_NMSE


@needs_mpyc
def test_a_party_that_overruns_is_reported_and_killed() -> None:
    with pytest.raises(LaunchError, match=r"MPyC party \d+ did not finish within 0.2 s"):
        mpyc_compare.run(parties=4, horizon=2, timeout_s=0.2)
    assert _our_children() == []


def test_rounds_grow_by_one_each_time_the_horizon_doubles() -> None:
    """The powers of A come by doubling; everything else is a fixed number of rounds."""
    rounds = {h: mpyc_compare.online_rounds(mpyc_compare.problem(h)[0]) for h in (2, 4, 8, 16)}
    assert [rounds[4] - rounds[2], rounds[8] - rounds[4], rounds[16] - rounds[8]] == [1, 1, 1]
    assert mpyc_compare.online_rounds(mpyc_compare.problem(10)[0]) == rounds[16]


def test_without_mpyc_the_cli_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "mpyc", None)  # blocks the import, as if absent
    assert main(["bench", "mpyc", "--parties", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["swarmshare bench: MPyC is not installed: pip install 'swarmshare[mpyc]'"]


def test_too_few_parties_exit_2_naming_the_flag(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "mpyc", "--parties", "3"]) == 2
    assert "--parties: needs at least 4 parties" in capsys.readouterr().err


def test_more_than_one_team_size_exits_2_naming_the_flag(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "mpyc", "--agents", "2", "--agents", "6"]) == 2
    assert "--agents: mpyc takes one team size, got [2, 6]" in capsys.readouterr().err
