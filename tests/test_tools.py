"""A missing system tool skips its test on a user's machine and fails it under CI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.tools import PACKAGES, hidden_path, missing

REPO = Path(__file__).resolve().parent.parent
#: A test that needs docker-compose and nothing that starts processes.
COMPOSE_TEST = "tests/services/test_deploy.py::test_docker_compose_config_validates_the_file"


def test_a_hidden_path_drops_exactly_the_named_tools(tmp_path: Path) -> None:
    path = hidden_path(["sh"], os.environ["PATH"], tmp_path)
    assert shutil.which("sh", path=path) is None
    assert shutil.which("env", path=path) is not None
    assert shutil.which("sh") is not None


def test_missing_names_each_absent_tool_with_its_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PATH", hidden_path(PACKAGES, os.environ["PATH"], tmp_path))
    assert missing("iptables", "ip") == (
        "not installed: 'iptables' (apt-get install iptables), 'ip' (apt-get install iproute2)"
    )


def _run_without_tools(tmp_path: Path, *, ci: bool) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PATH=hidden_path(PACKAGES, os.environ["PATH"], tmp_path))
    env.pop("CI", None)
    if ci:
        env["CI"] = "true"
    # the interpreter by its full path: the hidden PATH still has python, but maybe not this one
    argv = [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", COMPOSE_TEST]
    return subprocess.run(
        argv, cwd=REPO, env=env, capture_output=True, text=True, check=False, timeout=120
    )


def test_without_its_tool_a_test_skips_and_says_what_to_install(tmp_path: Path) -> None:
    run = _run_without_tools(tmp_path, ci=False)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 skipped" in run.stdout
    assert "not installed: 'docker-compose' (apt-get install docker-compose)" in run.stdout


def test_under_ci_a_missing_tool_fails_the_test(tmp_path: Path) -> None:
    run = _run_without_tools(tmp_path, ci=True)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "2 failed" in run.stdout
    assert "CI must run this test, but not installed: 'docker-compose'" in run.stdout


@pytest.mark.parametrize("tool", sorted(PACKAGES))
def test_ci_installs_the_package_of_every_tool(tool: str) -> None:
    """.ci/run installs what PACKAGES names; under CI every tool must then be there."""
    lines = (REPO / ".ci" / "run").read_text().splitlines()
    (install,) = [line for line in lines if line.startswith("apt-get install")]
    assert PACKAGES[tool] in install.split(), f".ci/run does not install {PACKAGES[tool]}"
    if os.environ.get("CI") == "true":
        assert shutil.which(tool) is not None, f"{tool}: .ci/run did not install {PACKAGES[tool]}"
