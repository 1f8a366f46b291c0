"""``pip install .`` in a fresh virtual environment, as a user without the repository's
tooling would: one package, ``swarmshare``, and a mission flies with no extra installed."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.system.helpers import REPO, SCENARIO

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(900)]


def _run(argv: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        argv, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False
    )


def test_a_fresh_install_is_one_package_and_flies_a_mission_without_extras(
    tmp_path: Path,
) -> None:
    venv = tmp_path / "venv"
    made = _run([sys.executable, "-m", "venv", str(venv)], tmp_path, 120)
    assert made.returncode == 0, made.stderr
    # What the package is built from (as the image's Dockerfile copies it): a copy, so the
    # build leaves nothing in the checkout.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    for name in ("protocol", "services", "scenarios"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    pip = _run([str(venv / "bin" / "pip"), "install", "--quiet", str(source)], tmp_path, 600)
    assert pip.returncode == 0, pip.stderr[-3000:]

    # Every file of the distribution is under swarmshare/ (or its metadata, or the script).
    (record,) = venv.glob("lib/python3*/site-packages/swarmshare-*.dist-info/RECORD")
    tops = {Path(row[0]).parts[0] for row in csv.reader(record.read_text().splitlines())}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"swarmshare", ".."}, tops
    site = record.parent.parent
    assert (site / "swarmshare" / "scenarios" / "paper.toml").is_file()
    assert not (site / "protocol").exists() and not (site / "services").exists()

    # Outside the repository, with the installed command: a short mission flies.
    home = tmp_path / "elsewhere"
    home.mkdir()
    out = home / "run"
    swarmshare = str(venv / "bin" / "swarmshare")
    flown = _run(
        [
            *(swarmshare, "run", "--scenario", str(SCENARIO), "--out", str(out)),
            *("--speed", "max", "--set", "mission.duration_s=2"),
            *("--set", "mission.failure_window_s=[]", "--set", "protocol.privacy=state"),
        ],
        home,
        300,
    )
    assert flown.returncode == 0, flown.stderr[-3000:]
    result = json.loads((out / "metrics.json").read_text())
    assert result["collisions"] == 0 and result["secure_steps"] == result["steps"] * 6
    assert "no report: the report's figures needs the 'plots' extra" in flown.stderr
    assert not (out / "report.html").exists()

    # What needs an extra says which, in one line, with the usage exit code.
    report = _run([swarmshare, "report", str(out)], home, 120)
    assert report.returncode == 2
    assert report.stderr.strip().endswith("pip install 'swarmshare[plots]'"), report.stderr
