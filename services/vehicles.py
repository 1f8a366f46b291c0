"""Vehicles an agent can fly. ``sim`` is the built-in one (SPEC §8).

A vehicle takes an acceleration command for one sampling interval and reports its true
state. The same interface will front the MAVSDK driver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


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
    """

    state: FloatArray
    accel_limit_m_s2: float = 2.0
    speed_limit_m_s: float = 3.0

    async def start(self) -> FloatArray:
        """The initial state."""
        return self.state.copy()

    async def fly(self, accel_m_s2: FloatArray, dt_s: float) -> FloatArray:
        """Exact zero-order-hold step, then saturate the speed."""
        a = np.clip(accel_m_s2, -self.accel_limit_m_s2, self.accel_limit_m_s2)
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
