"""The paper mission flown by ``docker compose up`` from the repository's docker-compose.yml.

``make compose-test`` runs this (``-m compose``; ``make test`` leaves it out). It uses the
Docker engine that runs here, or starts one (``dockerd --bridge=none --iptables=false``) and
stops only that one; builds the image with compose from a Debian bookworm base made with
debootstrap (no registry needed: Debian's packages and PyPI are enough), since the default base,
the official Python image, cannot be pulled here; brings the mission up with
``deploy/compose.host-network.yml`` (every container on the host's network, so traffic stays on
loopback), waits for the agents to land, stops the servers, copies the results volume out and
evaluates it with ``swarmshare report --config``: every node's result, every agent's steps,
no collision, the secure controls equal to the plaintext ones, secure steps. Everything is
torn down (``down -v``) whatever happens; the compose logs of a failed run are kept.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.tools import require, unavailable

pytestmark = pytest.mark.compose

ROOT = Path(__file__).resolve().parents[2]
FILES = ["-f", "docker-compose.yml", "-f", "deploy/compose.host-network.yml"]
PROJECT = "swarmshare-compose-test"
#: The image every swarmshare service runs (docker-compose.yml) and the base it is built on here.
IMAGE = "swarmshare:0.1.0"
BASE_IMAGE = "swarmshare-base:bookworm"
DEBIAN_MIRROR = os.environ.get("SWARMSHARE_DEBIAN_MIRROR", "http://deb.debian.org/debian")
ROUTER_PORT = 7447
SERVERS, AGENTS = 13, 6
STEPS = 400  # the paper mission: 40 s at 10 Hz
#: Setup over Zenoh (model privacy) takes 20-60 s here, then 40 s of flight.
MISSION_TIMEOUT_S = 420.0
#: 19 containers in real time on 2 cores: 64 % of the agent-steps secure on a quiet machine,
#: 8-16 % when the machine itself ran slow (the same code then gave `swarmshare run` 41 %
#: where it had given 84 %). The floor says the secure path works, not how fast it is.
SECURE_FRACTION = 0.03
ENGINE_START_S = 60.0


def _run(
    argv: list[str], *, timeout: float = 120.0, check: bool = True, **kwargs: object
) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, check=False, cwd=ROOT, **kwargs
    )  # type: ignore[call-overload]
    if check and done.returncode != 0:
        raise AssertionError(
            f"{' '.join(argv)} failed ({done.returncode}):\n{done.stdout[-3000:]}"
            f"{done.stderr[-3000:]}"
        )
    return done  # type: ignore[no-any-return]


def _engine_answers() -> bool:
    return _run(["docker", "info"], check=False, timeout=30).returncode == 0


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A Docker engine: the one running, or one started here and stopped afterwards."""
    require("docker", "dockerd", "debootstrap", "docker-compose")
    if _engine_answers():
        yield
        return
    if os.geteuid() != 0:
        unavailable("no Docker engine runs, and starting one needs root", tool=True)
    folder = tmp_path_factory.mktemp("dockerd")
    with (folder / "dockerd.log").open("wb") as log:
        dockerd = subprocess.Popen(
            [
                "dockerd",
                "--bridge=none",
                "--iptables=false",
                f"--pidfile={folder / 'dockerd.pid'}",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + ENGINE_START_S
        while not _engine_answers():
            if dockerd.poll() is not None or time.monotonic() > deadline:
                text = (folder / "dockerd.log").read_text(errors="replace")[-3000:]
                pytest.fail(f"dockerd did not come up:\n{text}")
            time.sleep(1.0)
        yield
    finally:
        dockerd.terminate()
        try:
            dockerd.wait(timeout=60)
        except subprocess.TimeoutExpired:
            dockerd.kill()
            dockerd.wait()


def _make_base_image() -> None:
    """A Debian bookworm image with Python 3.11 and venv, trusting what this machine trusts."""
    with tempfile.TemporaryDirectory(prefix="ss-base-") as tmp:
        root = Path(tmp) / "root"
        _run(
            [
                "debootstrap",
                "--variant=minbase",
                "--include=python3,python3-venv,ca-certificates",
                "bookworm",
                str(root),
                DEBIAN_MIRROR,
            ],
            timeout=900,
        )
        # This machine's own certificate authorities (a TLS-inspecting proxy's, say), so that
        # pip inside the build reaches PyPI as pip here does.
        local = Path("/usr/local/share/ca-certificates")
        if local.is_dir():
            for cert in local.glob("*.crt"):
                shutil.copy(cert, root / "usr/local/share/ca-certificates" / cert.name)
        _run(["chroot", str(root), "update-ca-certificates"])
        tar = subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE)
        try:
            _run(["docker", "import", "-", BASE_IMAGE], stdin=tar.stdout, timeout=600)
        finally:
            assert tar.stdout is not None
            tar.stdout.close()
            tar.wait()


def _compose_command() -> list[str]:
    """``docker compose`` where the plugin is installed, else ``docker-compose``."""
    if _run(["docker", "compose", "version"], check=False).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"]


@pytest.fixture(scope="module")
def compose(engine: None) -> list[str]:
    """The compose command for this project, with the image built."""
    if _run(["docker", "image", "inspect", BASE_IMAGE], check=False).returncode != 0:
        _make_base_image()
    command = [*_compose_command(), "-p", PROJECT, *FILES]
    _run([*command, "build", "--build-arg", f"BASE={BASE_IMAGE}", "keygen"], timeout=1800)
    return command


def _port_free(port: int) -> bool:
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _containers(command: list[str], service: str) -> list[str]:
    return _run([*command, "ps", "-a", "-q", service]).stdout.split()


def _state(container: str) -> tuple[str, int]:
    text = _run(["docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", container])
    status, code = text.stdout.split()
    return status, int(code)


def _wait_for_agents(command: list[str]) -> dict[str, tuple[str, int]]:
    """Each agent container's final state, once every one has exited."""
    agents = {f"agent-{i}": _containers(command, f"agent-{i}") for i in range(AGENTS)}
    assert all(len(ids) == 1 for ids in agents.values()), agents
    deadline = time.monotonic() + MISSION_TIMEOUT_S
    while True:
        states = {name: _state(ids[0]) for name, ids in agents.items()}
        if all(status == "exited" for status, _ in states.values()):
            return states
        if time.monotonic() > deadline:
            raise AssertionError(f"the agents did not finish in {MISSION_TIMEOUT_S} s: {states}")
        time.sleep(2.0)


@pytest.fixture
def mission(compose: list[str], tmp_path: Path) -> Iterator[tuple[Path, dict[str, int]]]:
    """Fly the mission; yields the copied results folder and every node's exit code."""
    _run([*compose, "down", "-v", "--remove-orphans"], timeout=300)  # a failed run's leftovers
    if not _port_free(ROUTER_PORT):
        pytest.fail(f"port {ROUTER_PORT} is taken on this host; the router needs it")
    ok = False
    try:
        _run([*compose, "up", "-d"], timeout=600)
        agents = _wait_for_agents(compose)
        _run([*compose, "stop"], timeout=300)  # SIGINT: the servers write their results
        codes = {name: code for name, (_, code) in agents.items()}
        for j in range(SERVERS):
            (container,) = _containers(compose, f"server-{j}")
            codes[f"server-{j}"] = _state(container)[1]
        (server0,) = _containers(compose, "server-0")
        results = tmp_path / "results"
        _run(["docker", "cp", f"{server0}:/var/lib/swarmshare/results", str(results)])
        yield results, codes
        ok = True
    finally:
        if not ok:
            logs = _run([*compose, "logs", "--no-color"], check=False, timeout=300)
            (tmp_path / "compose.log").write_text(logs.stdout + logs.stderr)
            print(f"compose logs: {tmp_path / 'compose.log'}", file=sys.stderr)
        _run([*compose, "down", "-v", "--remove-orphans"], check=False, timeout=300)


def test_docker_compose_up_flies_the_paper_mission(
    mission: tuple[Path, dict[str, int]],
) -> None:
    results, codes = mission
    assert codes == dict.fromkeys(codes, 0), codes
    names = sorted(p.stem for p in (results / "nodes").glob("*.json"))
    expected = sorted(
        [*(f"server-{j}" for j in range(SERVERS)), *(f"agent-{i}" for i in range(AGENTS))]
    )
    assert names == expected
    report = _run(
        [
            sys.executable,
            "-m",
            "swarmshare.services.cli",
            "report",
            str(results),
            "--config",
            "deploy/agent.toml",
        ],
        timeout=300,
    )
    assert "report:" in report.stdout
    m = json.loads((results / "metrics.json").read_text())
    assert m["steps"] == STEPS and m["agents"] == AGENTS and m["servers"] == SERVERS
    for i in range(AGENTS):
        lines = (results / "nodes" / f"agent-{i}.steps.jsonl").read_text().splitlines()
        assert len(lines) == STEPS, f"agent-{i}"
    assert m["collisions"] == 0
    assert m["control_nmse"] is not None and m["control_nmse"] <= 1e-12
    assert m["secure_steps"] >= SECURE_FRACTION * STEPS * AGENTS, m["fallback_reasons"]
    assert m["servers_flagged"] == []
    assert (results / "report.html").is_file()
