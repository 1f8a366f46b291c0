"""The command line: usage errors are one line and exit code 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from swarmshare.services.cli import BLAS_THREADS, main


def test_unknown_subcommand_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["fly-to-the-moon"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_every_command_runs_blas_on_one_thread_unless_the_user_says_otherwise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in BLAS_THREADS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "4")
    with pytest.raises(SystemExit):
        main(["fly-to-the-moon"])
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert os.environ["OMP_NUM_THREADS"] == "1"
    assert os.environ["MKL_NUM_THREADS"] == "4"


def test_the_command_line_imports_numpy_only_after_main_sets_its_threads() -> None:
    probe = "import sys, swarmshare.services.cli; print('numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_bad_bench_target_exits_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmshare.services.cli", "bench", "everything"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "invalid choice: 'everything'" in proc.stderr


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--scenario", "a.toml", "--scenario", "b.toml"], "collusion takes one scenario file"),
        (["--scenario", "no-such.toml"], "no such file: no-such.toml"),
    ],
)
def test_bench_collusion_needs_one_scenario_file(
    flags: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "collusion", *flags]) == 2
    assert capsys.readouterr().err.strip() == f"swarmshare bench: --scenario: {message}"


def test_a_bad_faults_file_exits_2_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    faults = tmp_path / "faults.toml"
    faults.write_text('[[faults.rules]]\nkeys = "swarmshare/**"\ndrop = 2\n')
    scenario = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
    out = tmp_path / "run"
    code = main(["run", "--scenario", str(scenario), "--out", str(out), "--faults", str(faults)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["swarmshare run: faults.rules[0].drop: must be in [0.0, 1.0], got 2.0"]
    assert not out.exists()  # rejected before anything was launched


def test_keys_that_are_not_a_missions_exit_2_before_launching(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
    keys, out = tmp_path / "keys", tmp_path / "run"
    assert main(["keygen", "--out", str(keys), "--servers", "7", "--agents", "6"]) == 0
    capsys.readouterr()
    assert main(["run", "--scenario", str(scenario), "--out", str(out), "--keys", str(keys)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == (
        f"swarmshare run: --keys: {keys} does not hold the keys of 13 servers and 6 agents "
        "(write them with swarmshare keygen)"
    )
    assert not out.exists()


def test_a_team_that_cannot_pass_the_obstacles_exits_2_before_launching(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(scenario), "--out", str(out), "--agents", "24"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("swarmshare run: mission.agents: 24 agents: a formation of radius")
    assert line.endswith("at most 18 agents fit this map (or move the obstacles)")
    assert not out.exists()


def test_fault_matrix_rows_fail_on_each_regression() -> None:
    from swarmshare.services.bench.measure import failed_rows

    good = {
        "collisions": 0,
        "control_nmse": 1e-14,
        "formation_error_rms_m": 0.04,
        "secure_share_of_link_up": 0.9,
    }
    rows = {
        "none": good,
        "collided": {**good, "collisions": 1},
        "wrong_control": {**good, "control_nmse": 1e-9},
        "lost_formation": {**good, "formation_error_rms_m": 0.6},
        "delay_100ms_jitter_30ms": {**good, "secure_share_of_link_up": 0.5},
        "loss_5pct": {**good, "secure_share_of_link_up": 0.5},  # no floor on this row
    }
    assert failed_rows(rows) == [
        "collided",
        "wrong_control",
        "lost_formation",
        "delay_100ms_jitter_30ms",
    ]


def test_an_agent_named_twice_in_one_process_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "node.toml"
    config.write_text("")
    assert main(["agent", "--id", "1", "--id", "2", "--id", "1", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "--id" in err[-1] and "agent 1" in err[-1]
