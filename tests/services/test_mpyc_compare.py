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


def _oracle(horizon: int) -> np.ndarray:
    _, model, x0 = mpyc_compare.problem(horizon)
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


@needs_mpyc
def test_both_sides_compute_the_oracle_control() -> None:
    result = mpyc_compare.run(parties=4, horizon=2)
    want = _oracle(2)
    assert result["problem"]["u0_plain"] == pytest.approx(want.tolist())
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
    table = mpyc_compare.render(result)
    assert "MPyC 0." in table and "swarmshare beaver" in table and "swarmshare reshare" in table
    for mult in ("beaver", "reshare"):  # the rounds each side really ran, side by side
        rounds = result["ours_zenoh"][mult]["rounds"]
        assert rounds > mpyc_compare.online_rounds(mpyc_compare.problem(2)[0])
        assert f"{rounds:8.0f}" in table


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
