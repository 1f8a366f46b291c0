"""The command line: usage errors are one line and exit code 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from services.cli import main


def test_unknown_subcommand_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["fly-to-the-moon"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_bad_bench_target_exits_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "everything"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "invalid choice: 'everything'" in proc.stderr
