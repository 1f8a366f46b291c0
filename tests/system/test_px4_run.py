"""``swarmshare run --vehicle mavsdk``: every agent flies its own ``vehicle-sim`` process (a
PX4-compatible MAVLink emulator) through the real MAVSDK library, in real time.

Short missions (8 s of the paper scenario, ``state`` privacy, no link failure); each test
picks its own block of UDP ports, so the emulators can be found (and never collide) by it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from swarmshare.protocol.mission import LEAVE_S
from tests.system.helpers import (
    AGENTS,
    DT_S,
    Finished,
    describe,
    event,
    launch,
    log_events,
    processes,
    run_mission,
    tracebacks,
)

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

DURATION_S = 8.0
STEPS = round(DURATION_S / DT_S)
NMSE_TOL = 1e-12
#: Seven servers (t = 2): with 6 emulators besides the agents, 13 servers leave a 2-core
#: machine too little CPU for 10 Hz when other tests run, and the agents then fly on so few
#: output shares that the separation test cannot be read (it needs 2t + 1).
FLAGS = (
    "--vehicle", "mavsdk", "--privacy", "state", "--servers", "7", "--threshold", "2",
    "--set", "mission.failure_window_s=[]",
)  # fmt: skip


def free_udp_block(count: int) -> int:
    """A base port with ``count`` consecutive free UDP ports on loopback."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            base = int(probe.getsockname()[1])
        if base + count > 65535:
            continue
        with contextlib.ExitStack() as stack:
            try:
                for port in range(base, base + count):
                    sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
                    sock.bind(("127.0.0.1", port))
            except OSError:
                continue
        return base
    raise AssertionError(f"no block of {count} free UDP ports")


def emulators(base_port: int) -> dict[int, list[str]]:
    """The ``vehicle-sim`` processes serving ``base_port`` (their argv names no run folder)."""
    return {
        pid: argv
        for pid, argv in processes()
        if "vehicle-sim" in argv and str(base_port) in argv and "--base-port" in argv
    }


def kill_emulators(base_port: int) -> None:
    for pid in emulators(base_port):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def vehicle_events(out: Path, i: int) -> list[str]:
    return [str(e.get("event")) for e in log_events(out / "logs" / f"vehicle-{i}.log")]


def fly_through_mavsdk(out: Path, duration_s: float, *flags: str) -> tuple[Finished, int]:
    """A mission of ``duration_s`` through MAVSDK and the emulators, on a block of free UDP
    ports (returned with the run), that ended cleanly: exit 0, no traceback, no process
    left behind."""
    base = free_udp_block(AGENTS)
    try:
        done = run_mission(
            out, *FLAGS, "--duration", str(duration_s), "--set", f"vehicle.base_port={base}", *flags
        )
        left = emulators(base)
    finally:
        kill_emulators(base)
    assert done.returncode == 0, done.tail
    assert tracebacks(out) == []
    assert done.leftovers == {} and left == {}, describe({**done.leftovers, **left})
    return done, base


def test_mission_flies_through_mavsdk(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done, base = fly_through_mavsdk(out, DURATION_S)
    m = done.metrics
    problems = []
    if m["steps"] != STEPS:
        problems.append(f"steps {m['steps']} != {STEPS}")
    if m["collisions"] != 0 or m["min_pair_distance_m"] < 0.8:
        problems.append(f"collisions {m['collisions']}, min distance {m['min_pair_distance_m']}")
    if m["formation_error_rms_m"] > 0.5:
        problems.append(f"formation_error_rms_m {m['formation_error_rms_m']} > 0.5")
    if m["control_nmse"] is None or m["control_nmse"] > NMSE_TOL:
        problems.append(f"control_nmse {m['control_nmse']} > {NMSE_TOL}")
    if m["secure_steps"] == 0:  # how many reach their deadline depends on the machine's load
        problems.append("no secure step")
    assert not problems, "\n".join([*problems, f"metrics: {m}"])
    for i in range(AGENTS):
        agent_log = out / "logs" / f"agent-{i}.log"
        connected = event(agent_log, "vehicle_connected")
        assert connected is not None and connected["url"] == f"udpin://0.0.0.0:{base + i}"
        assert event(agent_log, "vehicle_landed") is not None, f"agent {i} did not land"
        flown = event(agent_log, "vehicle_fly_ms")
        assert flown is not None and flown["steps"] == STEPS
        seen = vehicle_events(out, i)
        for name in ("armed", "mode", "landed", "disarmed", "stopped"):
            assert name in seen, f"vehicle {i} never logged {name!r}: {seen}"


@pytest.mark.slow
def test_a_leaver_lands_through_mavsdk_while_the_others_fly_on(tmp_path: Path) -> None:
    """Agent 4 leaves at 1 s: its vehicle lands (MAVSDK's land, touchdown, disarm) once it
    has reached its spot beside the lane, while the other five fly the rest of the mission
    and land at its end."""
    out = tmp_path / "run"
    duration_s = 12.0
    done, _ = fly_through_mavsdk(
        out, duration_s, "--set", "mission.events=[{at_s = 1.0, leave = 4}]"
    )
    m = done.metrics
    assert m["collisions"] == 0, m
    assert m["control_nmse"] is not None and m["control_nmse"] <= NMSE_TOL, m
    landed_step = round((1.0 + LEAVE_S) / DT_S)
    leaver = out / "logs" / "agent-4.log"
    landing = event(leaver, "landing")
    assert landing is not None and landing["step"] == landed_step
    touchdown = event(leaver, "vehicle_landed")
    assert touchdown is not None and touchdown["t"] > landing["t"]
    for name in ("landed", "disarmed"):
        assert name in vehicle_events(out, 4)
    for i in (0, 1, 2, 3, 5):
        finished = event(out / "logs" / f"agent-{i}.log", "finished")
        assert finished is not None and finished["steps"] == round(duration_s / DT_S)
        # the others flew on for the rest of the mission when the leaver began to land
        assert finished["t"] > landing["t"] + 1.0


@pytest.mark.slow
def test_ctrl_c_lands_every_vehicle(tmp_path: Path) -> None:
    """A terminal's Ctrl-C (SIGINT to the launcher's process group) mid-flight: the agents
    land and disarm their vehicles before the launcher stops the emulators."""
    base = free_udp_block(AGENTS)
    out = tmp_path / "run"
    run = launch(
        out, *FLAGS, "--duration", "120", "--set", f"vehicle.base_port={base}", new_session=True
    )
    try:
        for i in range(AGENTS):
            run.wait_for_event(f"agent-{i}", "vehicle_offboard")
        run.wait_for_event("agent-0", "start")
        assert len(emulators(base)) == AGENTS
        os.killpg(run.proc.pid, signal.SIGINT)
        returncode = run.wait(timeout=60)
        assert returncode != 0  # interrupted, not a finished mission
        assert "Traceback" not in run.stderr(), run.stderr_tail()
        deadline = time.monotonic() + 5
        while emulators(base) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert emulators(base) == {}, describe(emulators(base))
        for i in range(AGENTS):
            seen = vehicle_events(out, i)
            assert "landed" in seen and "disarmed" in seen, f"vehicle {i}: {seen}"
            assert seen.index("disarmed") < seen.index("stopped")
    finally:
        run.stop()
        kill_emulators(base)
