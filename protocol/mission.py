"""The public side of a mission: the formation centre's path, slots, references, and the
agents' local fallback controller (pure; everything here is known to every node).

The centre c(t) follows a path from A to B with a trapezoidal speed profile (accelerate,
cruise, brake) and then holds at B. Agent i's slot is the angle
``theta_i = theta0 + 2 pi i / N`` on a circle of radius R, so ``p_i_ref(t) = c(t) + R (cos,
sin)(theta_i)`` and ``v_i_ref(t) = c'(t)`` (SPEC §3, §4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.control import (
    STATE,
    Formation,
    agent_dynamics,
    formation_model,
    gain_matrix,
    origin,
)
from protocol.errors import SchemeError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Path:
    """A polyline path for the formation centre, flown with a trapezoidal speed profile.

    Attributes
    ----------
    waypoints_m:
        (K, 2) points from start to goal.
    cruise_speed_m_s:
        Speed along the path between the acceleration and braking phases.
    accel_m_s2:
        Acceleration and braking rate along the path.
    """

    waypoints_m: FloatArray
    cruise_speed_m_s: float
    accel_m_s2: float = 0.5

    def __post_init__(self) -> None:
        if self.waypoints_m.ndim != 2 or self.waypoints_m.shape[1] != 2:
            raise SchemeError("waypoints must have shape (K, 2)")
        if self.cruise_speed_m_s <= 0 or self.accel_m_s2 <= 0:
            raise SchemeError("cruise speed and acceleration must be positive")

    @property
    def length_m(self) -> float:
        """Arc length of the polyline."""
        return float(np.sum(np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1)))

    def _phases(self) -> tuple[float, float, float]:
        """(ramp time, cruise time, peak speed) of the trapezoidal profile."""
        length, v, a = self.length_m, self.cruise_speed_m_s, self.accel_m_s2
        ramp = v / a
        if a * ramp**2 > length:  # never reaches cruise speed: triangular profile
            ramp = float(np.sqrt(length / a))
            v = a * ramp
        return ramp, (length - a * ramp**2) / v, v

    def _profile(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arc length and speed along the path at times ``t_s``."""
        length, a = self.length_m, self.accel_m_s2
        ramp, cruise, v = self._phases()
        t = np.clip(t_s, 0.0, 2 * ramp + cruise)
        s = np.where(
            t < ramp,
            0.5 * a * t**2,
            np.where(
                t < ramp + cruise,
                0.5 * a * ramp**2 + v * (t - ramp),
                length - 0.5 * a * (2 * ramp + cruise - t) ** 2,
            ),
        )
        speed = np.where(
            t < ramp, a * t, np.where(t < ramp + cruise, v, a * (2 * ramp + cruise - t))
        )
        return s, speed

    @property
    def duration_s(self) -> float:
        """Time to reach the goal."""
        ramp, cruise, _ = self._phases()
        return 2 * ramp + cruise

    def centre(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Centre position (T, 2) and velocity (T, 2) at times ``t_s`` (T,)."""
        s, speed = self._profile(np.asarray(t_s, dtype=np.float64))
        seg = np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1)
        edges = np.concatenate([[0.0], np.cumsum(seg)])
        k = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(seg) - 1)
        direction = np.diff(self.waypoints_m, axis=0)[k] / seg[k, None]
        pos = self.waypoints_m[k] + direction * (s - edges[k])[:, None]
        return pos, direction * speed[:, None]


@dataclass(frozen=True)
class Plan:
    """References of every agent, derived from the centre path and the slots."""

    path: Path
    agents: int
    radius_m: float
    theta0_rad: float = 0.0

    def slot_offsets(self) -> FloatArray:
        """(N, 2) offsets of the slots from the centre."""
        theta = self.theta0_rad + 2 * np.pi * np.arange(self.agents) / self.agents
        return self.radius_m * np.stack([np.cos(theta), np.sin(theta)], axis=1)

    def agent_refs(self, t_s: ArrayLike) -> FloatArray:
        """References (T, N, 4): slot position and centre velocity per agent."""
        pos, vel = self.path.centre(np.atleast_1d(np.asarray(t_s, dtype=np.float64)))
        slots = pos[:, None, :] + self.slot_offsets()[None, :, :]
        vels = np.broadcast_to(vel[:, None, :], slots.shape)
        return np.concatenate([slots, vels], axis=2)

    def origins(self, step: int, dt_s: float) -> FloatArray:
        """(N, 4) origins of the agents' relative coordinates at ``step`` (see
        :func:`protocol.control.origin`): reference positions, zero velocity."""
        return origin(self.agent_refs(step * dt_s)[0].reshape(-1)).reshape(self.agents, STATE)

    def horizon_refs(self, step: int, dt_s: float, horizon: int) -> FloatArray:
        """Joint references r_step .. r_step+horizon, shape (horizon + 1, 4N)."""
        t = (step + np.arange(horizon + 1)) * dt_s
        return self.agent_refs(t).reshape(horizon + 1, STATE * self.agents)


def straight_path(
    start_m: tuple[float, float], goal_m: tuple[float, float], *, cruise_speed_m_s: float
) -> Path:
    """The direct path from start to goal."""
    return Path(np.array([start_m, goal_m], dtype=np.float64), cruise_speed_m_s)


@dataclass(frozen=True)
class Circle:
    """A circular keep-out region (public map)."""

    center_m: tuple[float, float]
    radius_m: float


def plan_path(
    start_m: tuple[float, float],
    goal_m: tuple[float, float],
    obstacles: tuple[Circle, ...],
    *,
    clearance_m: float,
    cruise_speed_m_s: float,
    corners: int = 24,
) -> Path:
    """Shortest polyline from start to goal whose every point keeps ``clearance_m`` from
    each obstacle's edge (the formation radius plus a margin, so the rigid formation clears).

    A visibility graph over points on the inflated circles (placed on the circumscribed
    polygon, so chords between neighbours stay outside), searched with Dijkstra. Where no
    such path exists (an inflated obstacle covers the start or the goal, or they block every
    way), the clearance is halved until one does: the safety filter handles the rest.
    """
    inflate = clearance_m
    while True:
        path = _visibility_path(start_m, goal_m, obstacles, inflate, corners)
        if path is not None:
            return Path(path, cruise_speed_m_s)
        if inflate < 1e-3:
            return straight_path(start_m, goal_m, cruise_speed_m_s=cruise_speed_m_s)
        inflate /= 2


def _visibility_path(
    start_m: tuple[float, float],
    goal_m: tuple[float, float],
    obstacles: tuple[Circle, ...],
    inflate: float,
    corners: int,
) -> FloatArray | None:
    radii = [o.radius_m + inflate for o in obstacles]
    centres = [np.asarray(o.center_m, dtype=np.float64) for o in obstacles]
    ends = [np.asarray(start_m, dtype=np.float64), np.asarray(goal_m, dtype=np.float64)]
    if any(np.linalg.norm(e - c) < r for e in ends for c, r in zip(centres, radii, strict=True)):
        return None
    angles = 2 * np.pi * np.arange(corners) / corners
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) / np.cos(np.pi / corners)
    nodes = ends + [
        c + r * 1.001 * ring[k] for c, r in zip(centres, radii, strict=True) for k in range(corners)
    ]
    nodes = [p for i, p in enumerate(nodes) if i < 2 or _outside(p, centres, radii)]
    count = len(nodes)
    dist = np.full(count, np.inf)
    prev = np.full(count, -1)
    dist[0] = 0.0
    done = np.zeros(count, dtype=bool)
    for _ in range(count):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[u]) or u == 1:
            break
        done[u] = True
        for v in range(count):
            if done[v] or not _clear(nodes[u], nodes[v], centres, radii):
                continue
            alt = dist[u] + float(np.linalg.norm(nodes[v] - nodes[u]))
            if alt < dist[v]:
                dist[v], prev[v] = alt, u
    if not np.isfinite(dist[1]):
        return None
    order = [1]
    while order[-1] != 0:
        order.append(int(prev[order[-1]]))
    return np.array([nodes[i] for i in reversed(order)])


def _outside(p: FloatArray, centres: list[FloatArray], radii: list[float]) -> bool:
    return all(np.linalg.norm(p - c) >= r for c, r in zip(centres, radii, strict=True))


def _clear(a: FloatArray, b: FloatArray, centres: list[FloatArray], radii: list[float]) -> bool:
    """True when segment ab stays outside every circle (within a hair)."""
    ab = b - a
    length2 = float(ab @ ab)
    for c, r in zip(centres, radii, strict=True):
        s = 0.0 if length2 == 0 else float(np.clip((c - a) @ ab / length2, 0.0, 1.0))
        if np.linalg.norm(a + s * ab - c) < r * (1 - 1e-9):
            return False
    return True


@dataclass(frozen=True)
class Fallback:
    """The agent's local controller: decoupled LQR on its own reference (public gains).

    Used when the servers' answer does not arrive. The servers predict a silent agent by
    running the same (public, affine) closed loop on its last state share, so the prediction
    matches what the agent flies unless its acceleration saturates.
    """

    gain: FloatArray  # (2, 4 (Np + 1)): u = gain @ [x; r_1..r_Np]
    a: FloatArray
    b: FloatArray
    horizon: int
    accel_limit_m_s2: float

    @classmethod
    def for_formation(cls, formation: Formation, accel_limit_m_s2: float) -> Fallback:
        """The single-agent version of the formation's LQR (tracking and effort only)."""
        solo = Formation(
            agents=1,
            dt_s=formation.dt_s,
            horizon=formation.horizon,
            position_weight=formation.position_weight,
            shape_weight=0.0,
            effort_weight=formation.effort_weight,
            neighbours=(),
        )
        a, b = agent_dynamics(formation.dt_s)
        gain = gain_matrix(formation_model(solo), formation.horizon)
        return cls(gain, a, b, formation.horizon, accel_limit_m_s2)

    def control(self, x: FloatArray, refs: FloatArray, *, clip: bool = True) -> FloatArray:
        """Input for state ``x`` (4,) with own references ``refs`` (Np + 1, 4).

        Unclipped, the control is affine in ``x`` with public coefficients, so it may be
        applied to a *share* of x (servers predict silent agents that way, SPEC §4).
        """
        u = np.asarray(self.gain @ np.concatenate([x, refs[1:].reshape(-1)]), dtype=np.float64)
        return np.clip(u, -self.accel_limit_m_s2, self.accel_limit_m_s2) if clip else u

    def predict(self, x: FloatArray, refs: FloatArray, steps: int) -> FloatArray:
        """State after ``steps`` steps of the unclipped closed loop (affine in ``x``).

        Valid on a share of x as on x itself. ``refs`` are the agent's own references from
        the current step on, shape (steps + Np + 1, 4).
        """
        for k in range(steps):
            u = self.control(x, refs[k : k + self.horizon + 1], clip=False)
            x = self.a @ x + self.b @ u
        return np.asarray(x, dtype=np.float64)
