"""The ``mavsdk`` vehicle: PX4 (SITL or real) or ``swarmshare vehicle-sim`` through MAVSDK.

The only module that imports mavsdk (MAVSDK-Python >= 4, the library in process, no
mavsdk_server). :class:`MavsdkVehicle` implements :class:`services.vehicles.builtin.Vehicle`:

- ``start`` connects, waits for a position, arms, takes off to z0, sends an initial setpoint
  (hold this position at z0) and starts offboard;
- ``fly`` sends one acceleration (or velocity) setpoint per control step and returns, as the
  protocol asks, the state at the end of the step: the latest measurement carried forward
  over its age and over the step with the built-in vehicle's model, so the controller and
  the safety filter see the vehicle where the next setpoint will find it;
- ``stop`` lands and disarms.

MAVSDK's blocking API is used: commands that wait for the vehicle's answer run in a worker
thread, setpoints (which only queue a message) are sent from the event loop directly, so a
control step never waits for a thread pool (mavsdk.asyncio sends every call through one);
telemetry callbacks only store the latest value or hand it to the loop. MAVSDK repeats the
last setpoint at 20 Hz, so a vehicle whose agent stopped deciding would keep accelerating: a
watchdog switches it to Hold after ``vehicle.hold_after_s`` without a new control, and the
next control takes offboard back. (If the agent dies, the setpoints stop with it and PX4's
offboard-loss failsafe holds the vehicle.)

Frames. The mission's x is east, y north, in metres. The vehicle's local NED frame must have
its origin at the mission origin (``swarmshare vehicle-sim --start X Y`` puts home there; a
PX4 fleet needs a shared local origin), so the state is (east, north, v_east, v_north) of
LOCAL_POSITION_NED and an acceleration (a_x, a_y) is sent as (north = a_y, east = a_x). The
vehicle flies at ``vehicle.takeoff_altitude_m``, held by a vertical term the driver adds.
"""

from __future__ import annotations

import asyncio
import contextlib
import statistics
import time
from collections.abc import Callable
from typing import Any, Final

import numpy as np
from mavsdk import ComponentType, Configuration, Mavsdk, MavsdkError, System
from mavsdk.logging import LogLevel, log_subscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import AccelerationNed, Offboard, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry

from swarmshare.protocol.parties import agent_name
from swarmshare.services.config import ControlConfig, VehicleConfig
from swarmshare.services.log import Log
from swarmshare.services.vehicles.builtin import FloatArray, SimVehicle, VehicleError

#: How far from the agent's start slot the vehicle may be found.
START_TOLERANCE_M: Final = 0.5
#: Takeoff counts as done this close to the takeoff altitude.
ALTITUDE_TOLERANCE_M: Final = 0.2
#: Above this altitude the vehicle counts as airborne.
AIRBORNE_M: Final = 0.1
#: Slowest climb and descent the take-off and landing timeouts allow for, and their slack.
SLOWEST_M_S, SLACK_S = 0.3, 10.0
#: Altitude hold: acceleration mode PD (1/s², 1/s), velocity mode P (1/s).
ALT_KP, ALT_KD, ALT_KP_VELOCITY = 1.0, 2.0, 1.0
#: How often waits look at the telemetry.
POLL_S: Final = 0.02


class MavsdkVehicle:
    """Agent ``index``'s vehicle behind MAVSDK.

    Parameters
    ----------
    cfg:
        The ``[vehicle]`` section: URL, takeoff altitude, setpoint kind, timeouts.
    index:
        The agent's index; the vehicle is reached at ``cfg.url(index)``.
    initial_state:
        The agent's start (px, py, vx, vy); the vehicle must be found within
        :data:`START_TOLERANCE_M` of it.
    control:
        The limits of the model that carries states forward (``[control]``).
    """

    def __init__(
        self,
        cfg: VehicleConfig,
        index: int,
        initial_state: FloatArray,
        *,
        control: ControlConfig,
    ) -> None:
        self.cfg = cfg
        self.control = control
        self.url = cfg.url(index)
        self.name = f"vehicle {index} at {self.url}"
        self.start_m = np.asarray(initial_state, dtype=np.float64)[:2].copy()
        #: mission frame = vehicle's local frame + offset (east, north); fixed at connect
        self.offset_m = np.zeros(2)
        self.log = Log(agent_name(index))
        self.fly_ms: list[float] = []
        self._mavsdk: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._sample: tuple[Any, float] | None = None  # PositionVelocityNed, when received
        self._accel = np.zeros(2)  # what the vehicle is flying now, for carrying states forward
        self._mode: Any = FlightMode.UNKNOWN
        self._landed: Any = LandedState.UNKNOWN
        self._armed = False
        self._in_offboard = False  # offboard was started and not handed back
        self._seen_offboard = False  # ... and the vehicle has reported it
        self._holding = False  # the watchdog put the vehicle in Hold
        self._watchdog: asyncio.TimerHandle | None = None
        self._hold_task: asyncio.Task[None] | None = None

    # -- the Vehicle protocol ---------------------------------------------------------------

    async def start(self) -> FloatArray:
        """Connect, check the position, arm, take off, start offboard.

        Returns
        -------
        FloatArray
            (px, py, vx, vy) in the mission frame, hovering at the takeoff altitude.

        Raises
        ------
        VehicleError
            The vehicle never appears or reports no position within
            ``vehicle.connect_timeout_s``, is not at the agent's start, refuses to arm or take
            off, or rejects offboard.
        """
        _route_mavsdk_logs(self.log)
        self._mavsdk = Mavsdk(
            Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        )
        try:
            self._mavsdk.add_any_connection_with_handle(self.url)
        except MavsdkError as error:
            raise VehicleError(self.name, "connect", str(error)) from error
        timeout = self.cfg.connect_timeout_s
        system = await self._first_autopilot(timeout)
        if system is None:
            raise VehicleError(self.name, "connect", f"no autopilot heard within {timeout:g} s")
        self._action, self._offboard = Action(system), Offboard(system)
        self._telemetry = Telemetry(system)
        self._watch(asyncio.get_running_loop())
        await self._until(lambda: self._sample is not None, timeout, "a local position")
        self._check_start()
        z0 = self.cfg.takeoff_altitude_m
        self.log("vehicle_connected", url=self.url, position_m=self._rounded(self.state()[:2]))
        await self._blocking("set the takeoff altitude", self._action.set_takeoff_altitude, z0)
        await self._blocking("arm", self._action.arm)
        self._armed = True
        await self._blocking("take off", self._action.takeoff)
        await self._until(
            lambda: self.altitude_m() >= z0 - ALTITUDE_TOLERANCE_M,
            SLACK_S + z0 / SLOWEST_M_S,
            f"the takeoff to {z0:g} m",
        )
        await self._take_control(None, 0.0)
        self.log("vehicle_offboard", altitude_m=round(self.altitude_m(), 3))
        return self.state()

    async def fly(self, accel_m_s2: FloatArray, dt_s: float) -> FloatArray:
        """Stream the acceleration (x, y) for the next ``dt_s``; returns the state predicted
        for the end of that interval.

        Raises
        ------
        VehicleError
            The vehicle left offboard mode on its own (failsafe, pilot); the driver does not
            take control back. Or the acceleration is not two finite numbers.
        """
        began = time.monotonic()
        accel = np.asarray(accel_m_s2, dtype=np.float64)
        if accel.shape != (2,) or not np.all(np.isfinite(accel)):
            raise VehicleError(self.name, "fly", f"not two finite numbers: {accel_m_s2!r}")
        if self._in_offboard and self._seen_offboard and self._mode != FlightMode.OFFBOARD:
            raise VehicleError(
                self.name, "fly", f"the vehicle left offboard mode (now {self._mode.name})"
            )
        if self._hold_task is not None:
            await self._hold_task
            self._hold_task = None
        if self._holding:
            await self._take_control(accel, dt_s)
            self.log("vehicle_resumed")
        else:
            self._send(accel, dt_s)
        self._rearm_watchdog()
        predicted = self.predict(accel, dt_s)
        self._accel = accel
        self.fly_ms.append((time.monotonic() - began) * 1e3)
        return predicted

    async def stop(self) -> None:
        """Land if airborne, disarm, release MAVSDK. Never raises: failures are logged."""
        if self._watchdog is not None:
            self._watchdog.cancel()
        try:
            if self._hold_task is not None:
                await self._hold_task
            if self._action is not None and self.airborne():
                self._in_offboard = False
                altitude = self.altitude_m()
                await self._blocking("land", self._action.land)
                await self._until(self.landed, SLACK_S + altitude / SLOWEST_M_S, "touchdown")
                self.log("vehicle_landed", position_m=self._rounded(self.state()[:2]))
            if self._action is not None and self._armed:
                await self._blocking("disarm", self._action.disarm)
                self._armed = False
        except VehicleError as error:
            self.log("vehicle_stop_failed", error=str(error))
        finally:
            self._release()
        if self.fly_ms:
            q = (
                statistics.quantiles(self.fly_ms, n=100, method="inclusive")
                if len(self.fly_ms) > 1
                else self.fly_ms
            )
            self.log(
                "vehicle_fly_ms",
                steps=len(self.fly_ms),
                p50=round(statistics.median(self.fly_ms), 3),
                p99=round(q[-1], 3),
                max=round(max(self.fly_ms), 3),
            )

    # -- telemetry --------------------------------------------------------------------------

    def state(self) -> FloatArray:
        """(px, py, vx, vy) of the latest local position, in the mission frame."""
        return self._mission(self._latest()[0])

    def _mission(self, sample: Any) -> FloatArray:
        state = _mission_state(sample)
        state[:2] += self.offset_m
        return state

    def predict(self, accel: FloatArray, dt_s: float) -> FloatArray:
        """The latest state carried forward to now under the acceleration being flown, then
        over ``dt_s`` under ``accel``, with the built-in vehicle's model and limits."""
        sample, received_s = self._latest()
        model = SimVehicle(
            self._mission(sample), self.control.accel_limit_m_s2, self.control.speed_limit_m_s
        )
        model.step(self._accel, max(0.0, time.monotonic() - received_s))
        return model.step(accel, dt_s)

    def _latest(self) -> tuple[Any, float]:
        if self._sample is None:
            raise VehicleError(self.name, "read the position", "none received yet")
        return self._sample

    def altitude_m(self) -> float:
        """Height above the local origin, m."""
        return 0.0 if self._sample is None else -float(self._sample[0].position.down_m)

    def climb_m_s(self) -> float:
        return 0.0 if self._sample is None else -float(self._sample[0].velocity.down_m_s)

    def airborne(self) -> bool:
        """In the air, or taking off or landing."""
        flying = (LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING)
        return self._landed in flying or self.altitude_m() > AIRBORNE_M

    def landed(self) -> bool:
        return self._landed == LandedState.ON_GROUND and self.altitude_m() <= AIRBORNE_M

    @property
    def flight_mode(self) -> str:
        """The flight mode the vehicle last reported (``"OFFBOARD"``, ``"HOLD"``, ...)."""
        return str(self._mode.name)

    def _watch(self, loop: asyncio.AbstractEventLoop) -> None:
        """Subscribe to telemetry. The callbacks run on MAVSDK's thread: the position (50 Hz)
        is only stored, the rest is handed to the event loop."""
        t = self._telemetry

        def later(handler: Callable[[Any], None]) -> Callable[[Any, Any], None]:
            def callback(value: Any, _: Any) -> None:
                with contextlib.suppress(RuntimeError):  # the loop closed before stop()
                    loop.call_soon_threadsafe(handler, value)

            return callback

        t.subscribe_position_velocity_ned(self._on_position)
        t.subscribe_flight_mode(later(self._on_mode))
        t.subscribe_landed_state(later(self._on_landed))
        t.subscribe_armed(later(self._on_armed))

    def _on_position(self, value: Any, _: Any) -> None:
        self._sample = (value, time.monotonic())  # one assignment: atomic under the GIL

    def _on_mode(self, value: Any) -> None:
        if value != self._mode:
            self.log("vehicle_mode", mode=value.name)
        self._mode = value
        if self._in_offboard and value == FlightMode.OFFBOARD:
            self._seen_offboard = True

    def _on_landed(self, value: Any) -> None:
        self._landed = value

    def _on_armed(self, value: Any) -> None:
        self._armed = bool(value)

    def _check_start(self) -> None:
        if self.cfg.origin == "start":  # where the vehicle stands is the agent's start slot
            self.offset_m = self.start_m - _mission_state(self._latest()[0])[:2]
            return
        where = self.state()[:2]
        if float(np.linalg.norm(where - self.start_m)) > START_TOLERANCE_M:
            raise VehicleError(
                self.name,
                "check the start position",
                f"the vehicle is at {self._rounded(where)} m but the agent starts at "
                f"{self._rounded(self.start_m)} m; its local NED origin must be the mission "
                'origin (swarmshare vehicle-sim --start X Y), or set vehicle.origin = "start"',
            )

    # -- control ----------------------------------------------------------------------------

    def _send(self, accel: FloatArray, dt_s: float) -> None:
        """One setpoint: the acceleration, or the velocity it reaches after ``dt_s``; the
        vertical axis holds the takeoff altitude."""
        error_m = self.cfg.takeoff_altitude_m - self.altitude_m()
        if self.cfg.setpoint == "accel":
            up = ALT_KP * error_m - ALT_KD * self.climb_m_s()
            setpoint = AccelerationNed(float(accel[1]), float(accel[0]), -up)
            self._now("send a setpoint", self._offboard.set_acceleration_ned, setpoint)
        else:
            v = self.state()[2:] + accel * dt_s
            up = ALT_KP_VELOCITY * error_m
            setpoint = VelocityNedYaw(float(v[1]), float(v[0]), -up, 0.0)
            self._now("send a setpoint", self._offboard.set_velocity_ned, setpoint)

    def _send_still(self) -> None:
        """Hold the current position at the takeoff altitude: MAVSDK repeats it for as long
        as the agent takes to get ready."""
        x, y = self.state()[:2] - self.offset_m  # position setpoints are in the local frame
        setpoint = PositionNedYaw(float(y), float(x), -self.cfg.takeoff_altitude_m, 0.0)
        self._now("send a setpoint", self._offboard.set_position_ned, setpoint)

    async def _take_control(self, accel: FloatArray | None, dt_s: float) -> None:
        """A setpoint first (PX4 needs one: ``accel``, or standing still), then offboard."""
        if accel is None:
            self._send_still()
        else:
            self._send(accel, dt_s)
        await self._blocking("start offboard", self._offboard.start)
        self._in_offboard, self._holding = True, False
        # The vehicle may have reported Offboard before the command's answer came back.
        self._seen_offboard = self._mode == FlightMode.OFFBOARD

    def _rearm_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        loop = asyncio.get_running_loop()
        self._watchdog = loop.call_later(self.cfg.hold_after_s, self._on_silence)

    def _on_silence(self) -> None:
        self._hold_task = asyncio.create_task(self._hold())

    async def _hold(self) -> None:
        """No control for ``hold_after_s``: hand the vehicle to PX4's Hold mode."""
        self._holding, self._in_offboard = True, False
        self._accel = np.zeros(2)  # braking, then still
        self.log("vehicle_hold", silent_s=self.cfg.hold_after_s)
        try:
            await self._blocking("hold", self._offboard.stop)
        except VehicleError as error:
            self.log("vehicle_hold_failed", error=str(error))

    # -- plumbing ---------------------------------------------------------------------------

    async def _first_autopilot(self, timeout_s: float) -> System | None:
        """The first autopilot heard within ``timeout_s``, without holding a thread (so that
        cancelling the wait ends it)."""
        loop = asyncio.get_running_loop()
        found: asyncio.Future[System | None] = loop.create_future()

        def settle(system: System | None) -> None:
            if not found.done():
                found.set_result(system)

        def on_result(system: System | None) -> None:
            loop.call_soon_threadsafe(settle, system)

        handle = self._mavsdk.first_autopilot_async(timeout_s, on_result)
        try:
            return await found
        finally:
            self._mavsdk.cancel_first_autopilot(handle)

    async def _blocking(self, action: str, request: Callable[..., Any], *args: Any) -> None:
        """Run a MAVSDK call that waits for the vehicle's answer, in a worker thread."""
        try:
            await asyncio.to_thread(request, *args)
        except MavsdkError as error:
            raise self._error(action, error) from error

    def _now(self, action: str, request: Callable[..., Any], *args: Any) -> None:
        """Run a MAVSDK call that does not wait (a setpoint) right here."""
        try:
            request(*args)
        except MavsdkError as error:
            raise self._error(action, error) from error

    def _error(self, action: str, error: MavsdkError) -> VehicleError:
        result = getattr(error, "result", None)
        reason = result.name if result is not None else (str(error) or type(error).__name__)
        return VehicleError(self.name, action, reason)

    async def _until(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise VehicleError(self.name, f"wait for {what}", f"not within {timeout_s:g} s")
            await asyncio.sleep(POLL_S)

    def _release(self) -> None:
        for plugin in (self._offboard, self._action, self._telemetry):
            if plugin is not None:
                plugin.destroy()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
        self._mavsdk = self._action = self._offboard = self._telemetry = None

    @staticmethod
    def _rounded(xy: FloatArray) -> list[float]:
        return [round(float(c), 3) for c in xy]


def _mission_state(sample: Any) -> FloatArray:
    """(px, py, vx, vy) = (east, north, v_east, v_north) of a PositionVelocityNed."""
    p, v = sample.position, sample.velocity
    return np.array([p.east_m, p.north_m, v.east_m_s, v.north_m_s], dtype=np.float64)


def _route_mavsdk_logs(log: Log) -> None:
    """MAVSDK's own log lines (info and up) become structured events of this process."""

    def on_line(level: Any, message: str, file: str | None, line: int) -> bool:
        if level >= LogLevel.INFO:
            log("mavsdk", level=level.name.lower(), message=message)
        return True  # instead of MAVSDK's coloured stdout

    log_subscribe(on_line)
