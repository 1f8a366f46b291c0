"""What a vehicle is (:class:`Vehicle`), and the built-in one (:class:`SimVehicle`).

A vehicle takes an acceleration command for one sampling interval and reports its true
state, in the mission frame (x east, y north).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import SwarmshareError
from swarmshare.services.config import Config

FloatArray = NDArray[np.float64]


class VehicleError(SwarmshareError):
    """A vehicle could not be reached, or would not do what it was told.

    Attributes
    ----------
    vehicle:
        Which vehicle (``"vehicle 0 at udpin://0.0.0.0:14540"``).
    action:
        What failed (``"arm"``, ``"start offboard"``).
    reason:
        Why, as the vehicle or the link reported it.
    """

    def __init__(self, vehicle: str, action: str, reason: str) -> None:
        super().__init__(f"{vehicle}: {action} failed: {reason}")
        self.vehicle = vehicle
        self.action = action
        self.reason = reason


class Vehicle(Protocol):
    """What an agent needs from a vehicle."""

    async def start(self) -> FloatArray:
        """Get ready to fly; returns the state (px, py, vx, vy)."""
        ...

    async def fly(self, accel_m_s2: FloatArray, dt_s: float) -> FloatArray:
        """Apply ``accel_m_s2`` (2,) for ``dt_s``; returns the new state."""
        ...

    async def stop(self) -> None:
        """Hold position / land and release the vehicle."""
        ...


@dataclass
class SimVehicle:
    """Double integrator with per-axis acceleration limits and a speed limit.

    Parameters
    ----------
    state:
        Initial (px, py, vx, vy) in m and m/s.
    accel_limit_m_s2:
        Per-axis acceleration limit; commands beyond it are saturated.
    speed_limit_m_s:
        Limit on the speed's norm; the velocity is scaled back onto it.
    gust_m_s2, gust_time_s:
        Std and correlation time of the wind's acceleration (an Ornstein-Uhlenbeck process
        per axis, added to the command after saturation); 0 for calm air.
    seed:
        Seed of the wind (public randomness of the scenario, never a secret).
    """

    state: FloatArray
    accel_limit_m_s2: float = 2.0
    speed_limit_m_s: float = 3.0
    gust_m_s2: float = 0.0
    gust_time_s: float = 1.0
    seed: int | tuple[int, ...] = 0
    gust: FloatArray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        self._wind = np.random.default_rng(self.seed)

    async def start(self) -> FloatArray:
        """The initial state."""
        return self.state.copy()

    async def fly(self, accel_m_s2: FloatArray, dt_s: float) -> FloatArray:
        """One :meth:`step`."""
        return self.step(accel_m_s2, dt_s)

    def step(self, accel_m_s2: FloatArray, dt_s: float) -> FloatArray:
        """Exact zero-order-hold step, then saturate the speed; returns the new state.

        The MAVLink emulator (``swarmshare vehicle-sim``) integrates with this too, so both
        vehicles have the same dynamics.
        """
        a = np.clip(accel_m_s2, -self.accel_limit_m_s2, self.accel_limit_m_s2)
        if self.gust_m_s2 > 0:
            keep = np.exp(-dt_s / self.gust_time_s)
            kick = self.gust_m_s2 * np.sqrt(1.0 - keep**2) * self._wind.normal(size=2)
            self.gust = keep * self.gust + kick
            a = a + self.gust
        p, v = self.state[:2], self.state[2:]
        p = p + v * dt_s + 0.5 * a * dt_s**2
        v = v + a * dt_s
        speed = float(np.linalg.norm(v))
        if speed > self.speed_limit_m_s:
            v = v * (self.speed_limit_m_s / speed)
        self.state = np.concatenate([p, v])
        return self.state.copy()

    async def stop(self) -> None:
        """Nothing to release."""


def sim_vehicle(cfg: Config, index: int, initial_state: FloatArray) -> SimVehicle:
    """Agent ``index``'s built-in vehicle, with the scenario's limits and wind."""
    return SimVehicle(
        initial_state,
        cfg.control.accel_limit_m_s2,
        cfg.control.speed_limit_m_s,
        gust_m_s2=cfg.vehicle.gust_m_s2,
        gust_time_s=cfg.vehicle.gust_time_s,
        seed=(cfg.mission.seed, index),
    )
