"""The MAVSDK driver (services.vehicles.px4) flying the MAVLink emulator
(services.vehicles.emulator).

Everything is real: MAVSDK-Python in this process, the emulator on a thread (or as the
``swarmshare vehicle-sim`` process), MAVLink 2 over UDP on loopback, a fresh port per test.
Flights are short and low (0.5 m) and paced in real time, as the vehicle is.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from swarmshare.protocol.errors import ConfigError
from swarmshare.services.cli import main
from swarmshare.services.config import ControlConfig, VehicleConfig, load_config
from swarmshare.services.vehicles import make_vehicle
from swarmshare.services.vehicles.builtin import SimVehicle, VehicleError
from swarmshare.services.vehicles.emulator import (
    HOLD,
    LAND,
    OFFBOARD,
    TAKEOFF,
    VELOCITY_TAU_S,
    EmulatorOptions,
    VehicleEmulator,
)
from swarmshare.services.vehicles.px4 import MavsdkVehicle

pytestmark = [pytest.mark.system, pytest.mark.timeout(60)]

REPO = Path(__file__).resolve().parents[2]
Z0_M = 0.5
LIMITS = ControlConfig()  # the emulator's defaults: 2 m/s² per axis, 3 m/s
DT_S = 0.1
#: The emulator steps at 50 Hz; a state read from another thread is up to one tick old, and
#: a new setpoint takes effect at the next tick.
TICK_S = 0.02


def free_udp_port() -> int:
    """An unused UDP port on loopback (MAVSDK listens on it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def emulator(
    start_m: tuple[float, float] = (0.0, 0.0),
    *,
    refuse_arm: bool = False,
    reject_offboard: bool = False,
) -> Iterator[VehicleEmulator]:
    """A vehicle emulator serving on a thread, for the duration of the block."""
    options = EmulatorOptions(
        instance=0,
        start_m=start_m,
        base_port=free_udp_port(),
        refuse_arm=refuse_arm,
        reject_offboard=reject_offboard,
    )
    sim = VehicleEmulator(options)
    stop = threading.Event()
    thread = threading.Thread(target=sim.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield sim
    finally:
        stop.set()
        thread.join(timeout=5)
        sim.close()


def vehicle_config(port: int, **changes: Any) -> VehicleConfig:
    """A ``[vehicle]`` section for the vehicle on ``port``: low takeoff, short timeout."""
    cfg = VehicleConfig(kind="mavsdk", base_port=port, takeoff_altitude_m=Z0_M)
    return dataclasses.replace(cfg, **{"connect_timeout_s": 5.0, **changes})


def driver(sim: VehicleEmulator, **changes: Any) -> MavsdkVehicle:
    start = np.array([*sim.options.start_m, 0.0, 0.0])
    return MavsdkVehicle(vehicle_config(sim.options.port, **changes), 0, start, control=LIMITS)


@contextlib.asynccontextmanager
async def flying(vehicle: MavsdkVehicle) -> AsyncIterator[MavsdkVehicle]:
    """``vehicle``; ``stop()`` runs on the way out whatever happened, as the agent's does."""
    try:
        yield vehicle
    finally:
        await vehicle.stop()


def speed(sim: VehicleEmulator) -> float:
    return float(np.linalg.norm(sim.state[2:]))


async def until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


async def fly_for(vehicle: MavsdkVehicle, accel: np.ndarray, steps: int) -> np.ndarray:
    """One setpoint per control step, paced in real time; the last state fly() returned."""
    state = np.zeros(4)
    for _ in range(steps):
        state = await vehicle.fly(accel, DT_S)
        await asyncio.sleep(DT_S)
    return state


# -- the happy path ----------------------------------------------------------------------


def test_flies_like_the_double_integrator_then_lands() -> None:
    accel = np.array([1.0, -0.5])

    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim)) as vehicle:
            state = await vehicle.start()
            assert np.allclose(state, [1.0, 2.0, 0.0, 0.0], atol=0.02)
            assert sim.armed and sim.mode == OFFBOARD
            # While the agent gets ready (no fly() yet) the vehicle stays put at z0.
            await asyncio.sleep(1.5)
            assert abs(sim.altitude_m - Z0_M) < 0.05
            assert np.allclose(sim.state, [1.0, 2.0, 0.0, 0.0], atol=0.01)
            before, t0 = sim.state, time.monotonic()
            await fly_for(vehicle, accel, 15)
            after, elapsed = sim.state, time.monotonic() - t0
            # The double integrator's closed form under a constant acceleration, in the time
            # t the vehicle actually spent under it (from its own velocity change).
            t = float(np.mean((after[2:] - before[2:]) / accel))
            assert np.allclose(after[2:], before[2:] + accel * t, rtol=0, atol=1e-9)
            p_want = before[:2] + before[2:] * t + 0.5 * accel * t**2
            assert np.allclose(after[:2], p_want, rtol=0, atol=1e-9)
            assert abs(t - elapsed) < 0.25, "in real time"
            # fly() returns where the vehicle will be at the end of the step.
            reported = await vehicle.fly(accel, DT_S)
            await asyncio.sleep(DT_S)
            truth = sim.state
            assert np.allclose(reported, truth, atol=np.abs(truth[2:]).max() * 3 * TICK_S + 0.02)
            assert abs(sim.altitude_m - Z0_M) < 0.1, "the driver's vertical term holds z0"
            stopped_at = sim.state[:2]
            await vehicle.stop()
            assert not sim.armed and not sim.airborne and sim.mode == LAND
            assert np.linalg.norm(sim.state[:2] - stopped_at) < 1.0, "lands where it stopped"

    with emulator((1.0, 2.0)) as sim:
        asyncio.run(go(sim))


def test_velocity_setpoints_track_the_commanded_acceleration() -> None:
    accel = np.array([0.0, 1.0])

    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim, setpoint="velocity")) as vehicle:
            await vehicle.start()
            t0 = time.monotonic()
            await fly_for(vehicle, accel, 15)
            v, elapsed = sim.state[2:], time.monotonic() - t0
            assert abs(v[0]) < 0.05, "no motion across the commanded axis"
            # Each step asks for (measured velocity + a dt); a first-order velocity loop with
            # time constant tau gets a fraction 1 - exp(-dt / tau) of the way there per step.
            share = 1 - np.exp(-DT_S / VELOCITY_TAU_S)
            assert abs(v[1] / (accel[1] * elapsed) - share) < 0.2, (v, elapsed, share)
            await vehicle.stop()
            assert not sim.armed and not sim.airborne

    with emulator() as sim:
        asyncio.run(go(sim))


# -- failures at start -------------------------------------------------------------------


def test_no_vehicle_is_a_vehicle_error_within_the_timeout() -> None:
    cfg = vehicle_config(free_udp_port(), connect_timeout_s=1.0)
    vehicle = MavsdkVehicle(cfg, 0, np.zeros(4), control=LIMITS)

    async def go() -> None:
        t0 = time.monotonic()
        with pytest.raises(VehicleError, match="no autopilot heard within 1 s") as caught:
            await vehicle.start()
        assert time.monotonic() - t0 < 3.0
        assert caught.value.action == "connect" and "udpin://0.0.0.0:" in caught.value.vehicle
        await vehicle.stop()  # the agent always calls stop(); nothing to land

    asyncio.run(go())


def test_arm_denied_is_a_vehicle_error() -> None:
    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim)) as vehicle:
            with pytest.raises(VehicleError, match="arm failed: COMMAND_DENIED"):
                await vehicle.start()
            await vehicle.stop()
            assert not sim.armed and not sim.airborne

    with emulator(refuse_arm=True) as sim:
        asyncio.run(go(sim))


def test_offboard_rejected_is_a_vehicle_error_and_stop_lands() -> None:
    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim)) as vehicle:
            with pytest.raises(VehicleError, match="start offboard failed: COMMAND_DENIED"):
                await vehicle.start()
            assert sim.airborne and sim.mode in (TAKEOFF, HOLD), "took off, still hovering"
            await vehicle.stop()
            assert not sim.armed and not sim.airborne

    with emulator(reject_offboard=True) as sim:
        asyncio.run(go(sim))


def test_a_vehicle_away_from_the_start_slot_is_refused() -> None:
    async def go(sim: VehicleEmulator) -> None:
        async with flying(
            MavsdkVehicle(vehicle_config(sim.options.port), 0, np.zeros(4), control=LIMITS)
        ) as vehicle:
            with pytest.raises(VehicleError, match=r"at \[4.0, 3.0\] m but the agent starts at"):
                await vehicle.start()
            await vehicle.stop()
            assert not sim.armed, "never armed"

    with emulator((4.0, 3.0)) as sim:
        asyncio.run(go(sim))


def test_origin_start_takes_the_vehicle_position_as_the_start_slot() -> None:
    """A PX4 instance at its own local origin (0, 0) flies an agent whose slot is (4, 3):
    states come out in the mission frame, and commands move it as in that frame."""

    async def go(sim: VehicleEmulator) -> None:
        slot = np.array([4.0, 3.0, 0.0, 0.0])
        cfg = vehicle_config(sim.options.port, origin="start")
        async with flying(MavsdkVehicle(cfg, 0, slot, control=LIMITS)) as vehicle:
            state = await vehicle.start()
            assert state[:2] == pytest.approx(slot[:2], abs=0.05)
            await fly_for(vehicle, np.array([1.0, 0.0]), 10)
            await asyncio.sleep(0.3)
            moved = vehicle.state()[:2] - slot[:2]
            local = sim.state[:2]  # the emulator's own frame: it started at (0, 0)
            assert moved == pytest.approx(local, abs=0.05)
            assert moved[0] > 0.3 and abs(moved[1]) < 0.05

    with emulator((0.0, 0.0)) as sim:
        asyncio.run(go(sim))


# -- losing the control input ------------------------------------------------------------


def test_no_control_input_holds_then_the_next_control_resumes() -> None:
    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim, hold_after_s=0.3)) as vehicle:
            await vehicle.start()
            await fly_for(vehicle, np.array([1.0, 0.0]), 10)
            assert sim.state[2] > 0.8
            # The agent stops deciding; MAVSDK alone would repeat the last acceleration.
            await until(lambda: sim.mode == HOLD, 2.0, "the vehicle to leave offboard")
            assert sim.offboard_losses == 0, "the driver asked for Hold; no failsafe"
            await until(lambda: speed(sim) < 0.02, 8.0, "the vehicle to stop")
            await until(lambda: vehicle.flight_mode == "HOLD", 2.0, "the driver to see Hold")
            held = sim.state[:2]
            await asyncio.sleep(0.5)
            assert np.linalg.norm(sim.state[:2] - held) < 0.02, "holds its position"
            await vehicle.fly(np.array([0.0, 0.5]), DT_S)
            assert sim.mode == OFFBOARD, "the next control takes offboard back"
            await vehicle.stop()
            assert not sim.armed and not sim.airborne

    with emulator() as sim:
        asyncio.run(go(sim))


def test_a_vehicle_leaving_offboard_on_its_own_is_an_error() -> None:
    async def go(sim: VehicleEmulator) -> None:
        async with flying(driver(sim)) as vehicle:
            await vehicle.start()
            await fly_for(vehicle, np.array([0.5, 0.0]), 3)
            # A pilot (or ground station) switches the vehicle to Hold behind the agent's back.
            pilot = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{sim.local_port}", source_system=255, source_component=190
            )
            pilot.mav.command_long_send(
                sim.system_id,
                1,
                mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                0,
                mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                HOLD[0],
                HOLD[1],
                0,
                0,
                0,
                0,
            )
            pilot.close()
            await until(lambda: vehicle.flight_mode == "HOLD", 2.0, "the driver to see Hold")
            with pytest.raises(VehicleError, match=r"left offboard mode \(now HOLD\)"):
                await vehicle.fly(np.array([0.5, 0.0]), DT_S)
            assert sim.mode == HOLD, "the driver did not take control back"
            await vehicle.stop()
            assert not sim.armed and not sim.airborne

    with emulator() as sim:
        asyncio.run(go(sim))


AGENT_SCRIPT = textwrap.dedent(
    """
    import asyncio, sys
    import numpy as np
    from swarmshare.services.config import ControlConfig, VehicleConfig
    from swarmshare.services.vehicles.px4 import MavsdkVehicle

    async def main():
        cfg = VehicleConfig(kind="mavsdk", base_port=int(sys.argv[1]), takeoff_altitude_m=0.5)
        vehicle = MavsdkVehicle(cfg, 0, np.zeros(4), control=ControlConfig())
        await vehicle.start()
        for step in range(10_000):  # until killed
            await vehicle.fly(np.array([1.0, 0.0]), 0.1)
            if step == 10:
                print("flying", flush=True)
            await asyncio.sleep(0.1)

    asyncio.run(main())
    """
)


def test_the_vehicle_holds_when_its_agent_dies() -> None:
    """The agent process is killed mid-flight: MAVSDK's setpoint stream stops with it, and
    the vehicle's offboard-loss failsafe (PX4's COM_OF_LOSS_T) puts it in Hold."""
    with emulator() as sim:
        agent = subprocess.Popen(
            [sys.executable, "-c", AGENT_SCRIPT, str(sim.options.port)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            assert agent.stdout is not None
            assert agent.stdout.readline().strip() == "flying"
            assert sim.mode == OFFBOARD and sim.state[2] > 0.5
            agent.send_signal(signal.SIGKILL)
            agent.wait(timeout=5)
            asyncio.run(until(lambda: sim.mode == HOLD, 2.0, "the failsafe"))
            assert sim.offboard_losses == 1, "the failsafe, not a command, ended offboard"
            asyncio.run(until(lambda: speed(sim) < 0.05, 6.0, "a stop"))
            assert sim.airborne and sim.armed, "holds in the air"
        finally:
            agent.kill()
            agent.wait()


# -- the emulator as a process -----------------------------------------------------------


def test_vehicle_sim_process_serves_mavsdk_and_stops_on_sigint() -> None:
    port = free_udp_port()
    flags = ["--instance", "2", "--start", "-2.0", "1.5", "--base-port", str(port - 2)]
    cfg = vehicle_config(port - 2, connect_timeout_s=30.0)  # the process may start slowly
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmshare.services.cli", "vehicle-sim", *flags],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    async def go() -> None:
        start = np.array([-2.0, 1.5, 0.0, 0.0])
        async with flying(MavsdkVehicle(cfg, 2, start, control=LIMITS)) as vehicle:
            state = await vehicle.start()
            assert np.allclose(state[:2], [-2.0, 1.5], atol=0.02)
            await fly_for(vehicle, np.array([0.3, 0.3]), 3)
            await vehicle.stop()

    try:
        asyncio.run(go())
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "system 3, sending to 127.0.0.1:" in out
    for event in ('"armed"', '"mode": "offboard"', '"landed"', '"disarmed"', '"stopped"'):
        assert event in err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--instance", "-1"], "--instance: must be in [0, 254], got -1"),
        (["--instance", "3", "--base-port", "65535"], "must be in [1, 65535], got 65538"),
        (["--instance", "0", "--speed-limit", "0"], "--speed-limit: must be a finite number > 0"),
        (["--instance", "0", "--start", "1", "nan"], "--start: must be two finite numbers"),
    ],
)
def test_vehicle_sim_rejects_bad_flags(
    flags: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["vehicle-sim", *flags]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarmshare vehicle-sim: ")
    assert message in lines[0]


# -- configuration and construction ------------------------------------------------------


PAPER = REPO / "scenarios" / "paper.toml"


def test_vehicle_section_defaults_and_urls() -> None:
    cfg = load_config(PAPER)
    assert cfg.vehicle == VehicleConfig()
    assert cfg.vehicle.kind == "sim"
    assert cfg.vehicle.url(3) == "udpin://0.0.0.0:14543"
    assert isinstance(make_vehicle(cfg, 0, np.zeros(4)), SimVehicle)
    mavsdk = load_config(PAPER, {"vehicle.kind": "mavsdk", "vehicle.base_port": 15000})
    made = make_vehicle(mavsdk, 4, np.array([1.0, 2.0, 0.0, 0.0]))
    assert isinstance(made, MavsdkVehicle) and made.url == "udpin://0.0.0.0:15004"


@pytest.mark.parametrize(
    ("overrides", "key", "message"),
    [
        ({"vehicle.kind": "px4"}, "vehicle.kind", 'must be "sim" or "mavsdk"'),
        (
            {"vehicle.kind": "mavsdk", "timing.speed": "max"},
            "vehicle.kind",
            "needs timing.speed = 1.0, got max",
        ),
        ({"vehicle.connection": "udp:14540"}, "vehicle.connection", "scheme one of udpin"),
        ({"vehicle.connection": "udpin://0.0.0.0:{p}"}, "vehicle.connection", "only substitution"),
        ({"vehicle.base_port": 65533}, "vehicle.base_port", "must be in [1, 65530]"),
        ({"vehicle.takeoff_altitude_m": 0}, "vehicle.takeoff_altitude_m", "in (0.0, 120.0]"),
        ({"vehicle.setpoint": "position"}, "vehicle.setpoint", 'must be "accel" or "velocity"'),
        (
            {"vehicle.kind": "mavsdk", "vehicle.hold_after_s": 0.1},
            "vehicle.hold_after_s",
            "must exceed mission.dt_s (0.1)",
        ),
        ({"vehicle.port": 1}, "vehicle.port", "unknown key"),
    ],
)
def test_bad_vehicle_settings_name_the_key(
    overrides: dict[str, object], key: str, message: str
) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(PAPER, overrides)
    assert caught.value.key == key
    assert message in caught.value.reason


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--speed", "max"], 'vehicle.kind: "mavsdk" vehicles fly in real time'),
        (
            ["--set", "vehicle.connection=udpout://127.0.0.1:{port}"],
            "vehicle.connection: swarmshare run starts emulators that send to 127.0.0.1",
        ),
    ],
)
def test_run_with_mavsdk_vehicles_rejects_what_it_cannot_fly(
    flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(["run", "--scenario", str(PAPER), "--out", str(out), "--vehicle", "mavsdk", *flags])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and message in lines[0], lines
    assert not out.exists(), "refused before starting anything"
