"""``swarmshare vehicle-sim``: a PX4-compatible MAVLink vehicle for machines without PX4.

It speaks MAVLink 2 over UDP the way a PX4 SITL instance's offboard link does: instance ``i``
is system ``1 + i``, component 1 (autopilot), and sends to ``127.0.0.1:14540 + i`` (MAVSDK
listens there with ``udpin://0.0.0.0:14540+i``) from an ephemeral port that MAVSDK answers.
Enough of PX4 is emulated for MAVSDK's action, offboard, telemetry and param plugins:

- streams: HEARTBEAT (1 Hz and on every mode or arming change; PX4 autopilot, quadrotor,
  ``base_mode`` armed and custom-mode flags, ``custom_mode`` = main mode << 16 | sub mode << 24),
  LOCAL_POSITION_NED (50 Hz), ATTITUDE_QUATERNION and GLOBAL_POSITION_INT (10 Hz), SYS_STATUS
  and EXTENDED_SYS_STATE (2 Hz), HOME_POSITION (1 Hz); the rates are fixed
  (MAV_CMD_SET_MESSAGE_INTERVAL is acknowledged and ignored);
- commands, each answered with COMMAND_ACK: arm/disarm, takeoff (to ``MIS_TAKEOFF_ALT``), land,
  DO_SET_MODE (Hold, Position, Offboard, Takeoff, Land), REQUEST_MESSAGE for AUTOPILOT_VERSION
  and HOME_POSITION; anything else is UNSUPPORTED;
- parameters ``MIS_TAKEOFF_ALT`` and ``COM_OF_LOSS_T`` (PARAM_SET, PARAM_REQUEST_READ/LIST);
- SET_POSITION_TARGET_LOCAL_NED in ``MAV_FRAME_LOCAL_NED``: acceleration, velocity or position
  setpoints, chosen by ``type_mask`` as PX4 does;
- offboard-loss failsafe: in Offboard with no setpoint for ``COM_OF_LOSS_T`` seconds it
  switches to Hold; Offboard is refused unless setpoints are arriving.

Frames: the local NED origin is the mission origin, so LOCAL_POSITION_NED ``x`` (north) is the
mission's y, ``y`` (east) its x, ``z`` the negated altitude; ``--start X Y`` puts home, on the
ground, at mission (X, Y). Horizontal motion is
:meth:`services.vehicles.builtin.SimVehicle.step` (the built-in vehicle's double integrator and
limits) driven by the setpoint, or by a position-holding PD law outside Offboard; altitude is a
separate first-order loop.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from swarmshare.protocol.errors import ConfigError
from swarmshare.services.log import Log
from swarmshare.services.vehicles.builtin import SimVehicle

FloatArray = NDArray[np.float64]

#: Step and LOCAL_POSITION_NED rate, and the longest step taken after a stall.
TICK_HZ: Final = 50
MAX_STEP_S: Final = 0.1
#: Ticks between messages of each stream.
EVERY: Final = {"attitude": 5, "global": 5, "status": 25, "heartbeat": 50, "home": 50}
#: PX4 main modes and AUTO sub modes (px4_custom_mode.h).
MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD = 3, 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_LAND = 2, 3, 6
HOLD: Final = (MAIN_AUTO, SUB_LOITER)
TAKEOFF: Final = (MAIN_AUTO, SUB_TAKEOFF)
LAND: Final = (MAIN_AUTO, SUB_LAND)
POSCTL: Final = (MAIN_POSCTL, 0)
OFFBOARD: Final = (MAIN_OFFBOARD, 0)
MODE_NAMES: Final = {
    HOLD: "hold",
    TAKEOFF: "takeoff",
    LAND: "land",
    POSCTL: "position",
    OFFBOARD: "offboard",
}
#: PX4 defaults: MPC_TKO_SPEED, MPC_LAND_SPEED, MPC_Z_VEL_MAX_UP.
TAKEOFF_SPEED_M_S, LAND_SPEED_M_S, MAX_CLIMB_M_S = 1.5, 0.7, 3.0
#: Altitude loop gain (1/s) and how close to the takeoff altitude counts as reached.
ALT_GAIN, ALT_REACHED_M = 2.0, 0.05
#: Position hold: a critically damped PD with natural frequency HOLD_RAD_S. Aimed at
#: p + v / HOLD_RAD_S, it brakes without overshoot: the velocity decays as exp(-HOLD_RAD_S t).
HOLD_RAD_S: Final = 1.5
HOLD_KP, HOLD_KD = HOLD_RAD_S**2, 2 * HOLD_RAD_S
#: Velocity setpoints are tracked with this time constant.
VELOCITY_TAU_S: Final = 0.1
#: Home of PX4 SITL (Zurich), where the mission origin sits on the globe.
ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_AMSL_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M: Final = 6_378_137.0
#: SET_POSITION_TARGET_LOCAL_NED type_mask bits that ignore position, velocity, acceleration.
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0b111, 0b111 << 3, 0b111 << 6
FORCE_DISARM: Final = 21196
#: SYS_STATUS sensors: gyro, accel, mag, baro, GPS, motor outputs, AHRS, battery.
SENSORS: Final = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)


@dataclass(frozen=True)
class EmulatorOptions:
    """How one emulated vehicle is set up.

    Attributes
    ----------
    instance:
        PX4 SITL instance number i >= 0: system id ``1 + i``, sends to ``base_port + i``.
    start_m:
        Home (x, y) in the mission frame, metres.
    host, base_port:
        Where MAVSDK listens (``host:base_port + instance``).
    accel_limit_m_s2, speed_limit_m_s:
        The built-in vehicle's limits (per-axis acceleration, speed).
    offboard_loss_s:
        ``COM_OF_LOSS_T``: setpoint silence that ends Offboard.
    refuse_arm, reject_offboard:
        Injected failures: deny every arm command / every switch to Offboard.
    """

    instance: int
    start_m: tuple[float, float] = (0.0, 0.0)
    host: str = "127.0.0.1"
    base_port: int = 14540
    accel_limit_m_s2: float = 2.0
    speed_limit_m_s: float = 3.0
    offboard_loss_s: float = 0.5
    refuse_arm: bool = False
    reject_offboard: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 254:
            raise ConfigError("--instance", f"must be in [0, 254], got {self.instance}")
        if not 1 <= self.base_port + self.instance <= 65535:
            raise ConfigError(
                "--base-port",
                f"base port + instance must be in [1, 65535], got {self.base_port + self.instance}",
            )
        if not all(math.isfinite(c) for c in self.start_m):
            raise ConfigError("--start", f"must be two finite numbers, got {self.start_m}")
        for key, value in (
            ("--accel-limit", self.accel_limit_m_s2),
            ("--speed-limit", self.speed_limit_m_s),
            ("--offboard-loss", self.offboard_loss_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(key, f"must be a finite number > 0, got {value}")

    @property
    def port(self) -> int:
        """The UDP port MAVSDK listens on."""
        return self.base_port + self.instance


@dataclass
class Setpoint:
    """The latest offboard setpoint: ``kind`` with its (north, east, down) vector."""

    kind: str  # "accel", "velocity" or "position"
    ned: FloatArray
    received_s: float


class _Datagrams:
    """The file pymavlink writes packed messages to: one UDP datagram each."""

    def __init__(self, sock: socket.socket, address: tuple[str, int]) -> None:
        self.sock = sock
        self.address = address
        self.errors = 0

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.address)
        except OSError:
            self.errors += 1  # nobody listening yet; telemetry is best effort, as on PX4


class VehicleEmulator:
    """One emulated PX4 quadrotor; :meth:`run` serves it until a stop event."""

    def __init__(self, options: EmulatorOptions) -> None:
        self.options = options
        self.log = Log(f"vehicle-{options.instance}")
        self.system_id = 1 + options.instance
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0", 0))
        self.sock.setblocking(False)
        self.out = _Datagrams(self.sock, (options.host, options.port))
        self.mav = mavlink.MAVLink(self.out, srcSystem=self.system_id, srcComponent=1)
        self.mav.robust_parsing = True
        self.home_m = np.array(options.start_m, dtype=np.float64)
        self.sim = SimVehicle(
            np.concatenate([self.home_m, np.zeros(2)]),
            options.accel_limit_m_s2,
            options.speed_limit_m_s,
        )
        self.params: dict[str, float] = {
            "MIS_TAKEOFF_ALT": 2.5,
            "COM_OF_LOSS_T": options.offboard_loss_s,
        }
        self.altitude_m = 0.0
        self.climb_m_s = 0.0
        self.altitude_target_m = 0.0
        self.hold_m = self.home_m.copy()
        self.armed = False
        self.airborne = False
        self.mode: tuple[int, int] = HOLD
        self.setpoint: Setpoint | None = None
        self.boot_s = time.monotonic()
        self.ticks = 0
        self.dropped = 0
        self.offboard_losses = 0

    @property
    def local_port(self) -> int:
        """The UDP port this vehicle receives on."""
        return int(self.sock.getsockname()[1])

    @property
    def state(self) -> FloatArray:
        """(px, py, vx, vy) in the mission frame."""
        return self.sim.state.copy()

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE."""
        if not self.airborne:
            return int(mavlink.MAV_LANDED_STATE_ON_GROUND)
        if self.mode == TAKEOFF:
            return int(mavlink.MAV_LANDED_STATE_TAKEOFF)
        if self.mode == LAND:
            return int(mavlink.MAV_LANDED_STATE_LANDING)
        return int(mavlink.MAV_LANDED_STATE_IN_AIR)

    # -- the loop ---------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Step at :data:`TICK_HZ` in real time and answer messages as they come, until
        ``stop`` is set."""
        self.log(
            "started",
            port=self.options.port,
            local_port=self.local_port,
            start_m=list(self.options.start_m),
        )
        period = 1.0 / TICK_HZ
        last = next_tick = time.monotonic()
        while not stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], max(0.0, next_tick - time.monotonic()))
            if ready:
                self.receive()
            now = time.monotonic()
            if now >= next_tick:
                # After a stall (a loaded machine, a suspended process), slow down rather
                # than integrate one long step.
                self.tick(min(now - last, MAX_STEP_S), now)
                last = now
                next_tick = max(next_tick + period, now)  # after a stall, do not catch up
        self.log(
            "stopped",
            armed=self.armed,
            altitude_m=round(self.altitude_m, 3),
            send_errors=self.out.errors,
            receive_errors=self.dropped,
        )

    def close(self) -> None:
        """Release the socket."""
        self.sock.close()

    def receive(self) -> None:
        """Handle every datagram waiting on the socket."""
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            except OSError:
                self.dropped += 1
                return
            for msg in self.mav.parse_buffer(data) or []:
                self.handle(msg)

    def tick(self, dt_s: float, now_s: float) -> None:
        """Advance the dynamics by ``dt_s`` and send what is due."""
        self.receive()  # a setpoint waiting in the socket counts, however late this tick runs
        if self.mode == OFFBOARD and self.setpoint_age(now_s) > self.params["COM_OF_LOSS_T"]:
            self.offboard_losses += 1
            self.log("offboard_lost", silent_s=round(self.setpoint_age(now_s), 3))
            self.text("Failsafe: no offboard setpoints, holding")
            self.set_mode(HOLD)
        if self.airborne:
            self.sim.step(self.horizontal_accel(), dt_s)
            self.vertical(dt_s)
        self.stream()
        self.ticks += 1

    def setpoint_age(self, now_s: float) -> float:
        """Seconds since the last setpoint (infinite if none)."""
        return math.inf if self.setpoint is None else now_s - self.setpoint.received_s

    # -- dynamics ---------------------------------------------------------------------------

    def horizontal_accel(self) -> FloatArray:
        """The acceleration (x, y) the flight mode asks for; SimVehicle saturates it."""
        p, v = self.sim.state[:2], self.sim.state[2:]
        sp = self.setpoint
        if self.mode == OFFBOARD and sp is not None:
            xy = np.array([sp.ned[1], sp.ned[0]])
            if sp.kind == "accel":
                return xy
            if sp.kind == "velocity":
                return np.asarray((xy - v) / VELOCITY_TAU_S, dtype=np.float64)
            return np.asarray(HOLD_KP * (xy - p) - HOLD_KD * v, dtype=np.float64)
        return np.asarray(HOLD_KP * (self.hold_m - p) - HOLD_KD * v, dtype=np.float64)

    def vertical(self, dt_s: float) -> None:
        """Altitude: climb, descend, hold, or follow the offboard setpoint's down axis."""
        sp = self.setpoint
        hold = ALT_GAIN * (self.altitude_target_m - self.altitude_m)
        if self.mode == LAND:
            climb = -LAND_SPEED_M_S
        elif self.mode == OFFBOARD and sp is not None and sp.kind == "accel":
            climb = self.climb_m_s - sp.ned[2] * dt_s
        elif self.mode == OFFBOARD and sp is not None and sp.kind == "velocity":
            climb = -sp.ned[2]
        elif self.mode == OFFBOARD and sp is not None:
            climb = ALT_GAIN * (-sp.ned[2] - self.altitude_m)
        else:
            climb = min(hold, TAKEOFF_SPEED_M_S) if self.mode == TAKEOFF else hold
        self.climb_m_s = float(np.clip(climb, -MAX_CLIMB_M_S, MAX_CLIMB_M_S))
        self.altitude_m += self.climb_m_s * dt_s
        if self.mode == TAKEOFF and self.altitude_m >= self.altitude_target_m - ALT_REACHED_M:
            self.log("takeoff_done", altitude_m=round(self.altitude_m, 3))
            self.set_mode(HOLD)
        if self.altitude_m <= 0.0 and self.mode != TAKEOFF:
            self.touch_down()

    def touch_down(self) -> None:
        """On the ground: stop dead where it is."""
        self.altitude_m = self.climb_m_s = self.altitude_target_m = 0.0
        self.sim.state = np.concatenate([self.sim.state[:2], np.zeros(2)])
        self.airborne = False
        self.log("landed", position_m=[round(float(c), 3) for c in self.sim.state[:2]])
        self.heartbeat()

    def set_mode(self, mode: tuple[int, int], altitude_m: float | None = None) -> None:
        """Enter ``mode``, holding where the vehicle stops (Takeoff: climbing to ``altitude_m``)."""
        self.hold_m = self.sim.state[:2] + self.sim.state[2:] / HOLD_RAD_S
        self.altitude_target_m = self.altitude_m if altitude_m is None else altitude_m
        if mode == TAKEOFF:
            self.airborne = True
        if mode != self.mode:
            self.log("mode", mode=MODE_NAMES[mode])
        self.mode = mode
        self.heartbeat()

    # -- incoming ---------------------------------------------------------------------------

    def handle(self, msg: Any) -> None:
        """Dispatch one received message."""
        if getattr(msg, "target_system", None) not in (0, self.system_id):
            return  # not addressed to this vehicle, or a broadcast such as a GCS heartbeat
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.command(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.on_setpoint(msg)
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"):
            self.on_param(msg)

    def on_setpoint(self, msg: Any) -> None:
        """Store an acceleration, velocity or position setpoint (PX4's type_mask rules)."""
        mask = int(msg.type_mask)
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return
        if mask & IGNORE_POS != IGNORE_POS:
            kind, ned = "position", (msg.x, msg.y, msg.z)
        elif mask & IGNORE_VEL != IGNORE_VEL:
            kind, ned = "velocity", (msg.vx, msg.vy, msg.vz)
        elif mask & IGNORE_ACC != IGNORE_ACC:
            kind, ned = "accel", (msg.afx, msg.afy, msg.afz)
        else:
            return
        vector = np.array(ned, dtype=np.float64)
        if np.all(np.isfinite(vector)):
            self.setpoint = Setpoint(kind, vector, time.monotonic())

    def command(self, msg: Any) -> None:
        """Carry out a COMMAND_LONG / COMMAND_INT and acknowledge it."""
        handlers = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self.cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self.cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self.cmd_land,
            mavlink.MAV_CMD_DO_SET_MODE: self.cmd_set_mode,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self.cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.cmd_capabilities,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self.cmd_accept,
        }
        handler = handlers.get(msg.command)
        if handler is None:
            self.log("unsupported", command=int(msg.command))
        result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(msg)
        self.mav.command_ack_send(
            msg.command,
            result,
            target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(),
        )

    def cmd_accept(self, msg: Any) -> int:
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_arm(self, msg: Any) -> int:
        if msg.param1 == 1.0:
            if self.options.refuse_arm:
                self.log("denied", command="arm", reason="--refuse-arm")
                self.text("Arming denied: emulator started with --refuse-arm")
                return int(mavlink.MAV_RESULT_DENIED)
            if not self.armed:
                self.armed = True
                self.log("armed")
                self.heartbeat()
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if self.airborne and msg.param2 != FORCE_DISARM:
            self.text("Disarming denied: not landed")
            return int(mavlink.MAV_RESULT_DENIED)
        if self.airborne:
            self.touch_down()
        if self.armed:
            self.armed = False
            self.log("disarmed")
            self.heartbeat()
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_takeoff(self, msg: Any) -> int:
        # Param 7 is an AMSL altitude; MAVSDK sends NaN, and PX4 then uses MIS_TAKEOFF_ALT.
        amsl = float(msg.param7)
        return self.takeoff(amsl - ORIGIN_AMSL_M if math.isfinite(amsl) else None)

    def takeoff(self, altitude_m: float | None = None) -> int:
        if not self.armed:
            self.text("Takeoff denied: disarmed")
            return int(mavlink.MAV_RESULT_DENIED)
        target = self.params["MIS_TAKEOFF_ALT"] if altitude_m is None else altitude_m
        self.set_mode(TAKEOFF, max(0.1, target))
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_land(self, msg: Any) -> int:
        return self.land()

    def land(self) -> int:
        if self.airborne:
            self.set_mode(LAND)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_set_mode(self, msg: Any) -> int:
        mode = (int(msg.param2), int(msg.param3) if int(msg.param2) == MAIN_AUTO else 0)
        if (
            not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            or mode not in MODE_NAMES
        ):
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        if mode == OFFBOARD and self.options.reject_offboard:
            self.log("denied", command="offboard", reason="--reject-offboard")
            self.text("Offboard denied: emulator started with --reject-offboard")
            return int(mavlink.MAV_RESULT_DENIED)
        if mode == OFFBOARD and self.setpoint_age(time.monotonic()) > self.params["COM_OF_LOSS_T"]:
            self.log("denied", command="offboard", reason="no setpoints")
            self.text("Offboard denied: no setpoints")
            return int(mavlink.MAV_RESULT_DENIED)
        if mode == TAKEOFF:
            return self.takeoff()
        if mode == LAND:
            return self.land()
        self.set_mode(mode)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_request_message(self, msg: Any) -> int:
        wanted = int(msg.param1)
        if wanted == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.autopilot_version()
        elif wanted == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self.home_position()
        else:
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def cmd_capabilities(self, msg: Any) -> int:
        self.autopilot_version()
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def on_param(self, msg: Any) -> None:
        """The parameter protocol, for the few parameters the emulator uses."""
        names = list(self.params)
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for name in names:
                self.param_value(name)
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else ""
        if name not in self.params:
            return  # PX4 ignores unknown parameters; the client times out
        if kind == "PARAM_SET" and math.isfinite(msg.param_value):
            self.params[name] = float(msg.param_value)
            self.log("param", name=name, value=self.params[name])
        self.param_value(name)

    # -- outgoing ---------------------------------------------------------------------------

    def stream(self) -> None:
        """Send the messages due at this tick."""
        self.local_position()
        due = {name for name, every in EVERY.items() if self.ticks % every == 0}
        if "attitude" in due:
            self.mav.attitude_quaternion_send(self.boot_ms(), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        if "global" in due:
            self.global_position()
        if "status" in due:
            self.sys_status()
            self.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if "heartbeat" in due:
            self.heartbeat()
        if "home" in due:
            self.home_position()

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.boot_s) * 1e3) & 0xFFFFFFFF

    def heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode[0] == MAIN_AUTO:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.mav.heartbeat_send(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base,
            (self.mode[0] << 16) | (self.mode[1] << 24),
            status,
        )

    def local_position(self) -> None:
        px, py, vx, vy = (float(c) for c in self.sim.state)
        self.mav.local_position_ned_send(
            self.boot_ms(), py, px, -self.altitude_m, vy, vx, -self.climb_m_s
        )

    def geodetic(self, xy_m: FloatArray) -> tuple[int, int]:
        """Latitude and longitude (degE7) of mission (x, y), flat earth around the origin."""
        lat = ORIGIN_LAT_DEG + math.degrees(float(xy_m[1]) / EARTH_RADIUS_M)
        lon = ORIGIN_LON_DEG + math.degrees(
            float(xy_m[0]) / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG)))
        )
        return round(lat * 1e7), round(lon * 1e7)

    def global_position(self) -> None:
        lat, lon = self.geodetic(self.sim.state[:2])
        vx, vy = (round(float(c) * 100) for c in self.sim.state[2:])
        self.mav.global_position_int_send(
            self.boot_ms(),
            lat,
            lon,
            round((ORIGIN_AMSL_M + self.altitude_m) * 1e3),
            round(self.altitude_m * 1e3),
            vy,
            vx,
            round(-self.climb_m_s * 100),
            0,
        )

    def home_position(self) -> None:
        lat, lon = self.geodetic(self.home_m)
        x, y = (float(c) for c in self.home_m)
        self.mav.home_position_send(
            lat, lon, round(ORIGIN_AMSL_M * 1e3), y, x, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
        )

    def sys_status(self) -> None:
        self.mav.sys_status_send(SENSORS, SENSORS, SENSORS, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def autopilot_version(self) -> None:
        capabilities = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        )
        version = (1 << 24) | (15 << 16) | 255  # reported as PX4 v1.15.0, release
        self.mav.autopilot_version_send(
            capabilities, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id
        )

    def param_value(self, name: str) -> None:
        names = list(self.params)
        self.mav.param_value_send(
            name.encode(),
            self.params[name],
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(names),
            names.index(name),
        )

    def text(self, message: str) -> None:
        """A STATUSTEXT, as PX4 explains its refusals."""
        self.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, message.encode()[:50])


def main(options: EmulatorOptions) -> int:
    """Entry point of ``swarmshare vehicle-sim``: serve until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    emulator = VehicleEmulator(options)
    print(
        f"vehicle-sim instance {options.instance}: system {emulator.system_id}, sending to "
        f"{options.host}:{options.port}, start {options.start_m}",
        flush=True,
    )
    try:
        emulator.run(stop)
    finally:
        emulator.close()
    return 0
