"""The agent's local safety filter (SPEC §7): the only module that imports osqp.

Each step the agent solves a small QP over the next ``horizon`` accelerations: stay closest to
the secure control, subject to the per-axis acceleration limit, the speed limit (a polygon
inscribed in the speed circle) and the public obstacles' keep-out, linearised as half-planes
facing the agent, over the prediction. One solver per agent is warm-started from step to step
(sparsity fixed; only vectors and matrix values change). If the QP is infeasible or the solver
fails, the filter brakes as hard as the limits allow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

FloatArray = NDArray[np.float64]
_FACES = 16
#: Unit normals of the faces of the polygon inscribed in the speed circle.
_POLYGON = np.array([[np.cos(a), np.sin(a)] for a in np.arange(_FACES) * 2 * np.pi / _FACES])
_INF = 1e20


@dataclass(frozen=True)
class Limits:
    """Public limits and map."""

    accel_m_s2: float
    speed_m_s: float
    obstacles: tuple[tuple[tuple[float, float], float], ...]  # ((x, y), radius)
    margin_m: float = 0.3


@dataclass(frozen=True)
class Filtered:
    """The filter's decision."""

    accel_m_s2: FloatArray
    status: str  # "secure" (unchanged), "adjusted", "braking"


class SafetyFilter:
    """Closest safe acceleration to a desired one, for one agent.

    Parameters
    ----------
    limits:
        Acceleration and speed limits and the obstacle map.
    dt_s:
        Sampling interval.
    horizon:
        Steps of prediction the constraints hold over (default: enough to stop from full
        speed).
    """

    def __init__(self, limits: Limits, dt_s: float, horizon: int | None = None) -> None:
        self.limits = limits
        self.dt = dt_s
        # long enough to stop from full speed, so keep-out holds beyond the prediction too
        stop_steps = int(np.ceil(limits.speed_m_s / limits.accel_m_s2 / dt_s)) + 1
        self.h = horizon = stop_steps if horizon is None else horizon
        n = 2 * horizon
        # position and velocity after k+1 steps are affine in the accelerations
        self._vel_map = np.zeros((horizon, 2, n))
        self._pos_map = np.zeros((horizon, 2, n))
        for k in range(horizon):
            for j in range(k + 1):
                self._vel_map[k, :, 2 * j : 2 * j + 2] = dt_s * np.eye(2)
                weight = (k - j + 0.5) * dt_s**2
                self._pos_map[k, :, 2 * j : 2 * j + 2] = weight * np.eye(2)
        weights = np.full(n, 0.05)
        weights[:2] = 1.0  # the first acceleration is the one flown
        self._p = sparse.diags(2.0 * weights, format="csc")
        self._weights = weights
        a_mat, lower, upper = self._constraint_rows(np.array([1.0, 1.0, 0.0, 0.0]))
        # Fix the sparsity pattern once: obstacle rows are structurally dense in the
        # position map's columns even when a normal component happens to be zero.
        template = a_mat != 0
        template[2 * horizon + _FACES * horizon :, :] = True
        pattern = sparse.csc_matrix(template.astype(np.float64))
        self._rows, self._cols = pattern.nonzero()
        order = np.lexsort((self._rows, self._cols))  # csc order: by column, then row
        self._rows, self._cols = self._rows[order], self._cols[order]
        matrix = sparse.csc_matrix(
            (a_mat[self._rows, self._cols], (self._rows, self._cols)), shape=a_mat.shape
        )
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=self._p,
            q=np.zeros(n),
            A=matrix,
            l=lower,
            u=upper,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=1e-6,
            eps_rel=1e-6,
            max_iter=4000,
        )

    def _constraint_rows(self, state: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Dense A, l, u for the current state (fixed row layout)."""
        n, pos, vel = 2 * self.h, state[:2], state[2:]
        blocks, lower, upper = (
            [np.eye(n)],
            [np.full(n, -self.limits.accel_m_s2)],
            [np.full(n, self.limits.accel_m_s2)],
        )
        speed_face = self.limits.speed_m_s * np.cos(np.pi / _FACES)
        for k in range(self.h):
            v_k = vel  # v_{k+1} = v + vel_map @ a
            blocks.append(_POLYGON @ self._vel_map[k])
            lower.append(np.full(_FACES, -_INF))
            upper.append(speed_face - _POLYGON @ v_k)
        for centre, radius in self.limits.obstacles:
            c = np.asarray(centre, dtype=np.float64)
            away = pos - c
            normal = away / max(float(np.linalg.norm(away)), 1e-9)
            for k in range(self.h):
                p_free = pos + vel * (k + 1) * self.dt
                blocks.append((normal @ self._pos_map[k])[None, :])
                lower.append(
                    np.array([normal @ c + radius + self.limits.margin_m - normal @ p_free])
                )
                upper.append(np.array([_INF]))
        return np.vstack(blocks), np.concatenate(lower), np.concatenate(upper)

    def filter(self, state: FloatArray, desired_m_s2: FloatArray) -> Filtered:
        """Closest safe first acceleration to ``desired_m_s2`` (2,) from ``state`` (4,)."""
        a_mat, lower, upper = self._constraint_rows(state)
        target = np.tile(desired_m_s2, self.h)
        q = -2.0 * self._weights * target
        self._solver.update(q=q, l=lower, u=upper, Ax=a_mat[self._rows, self._cols])
        result = self._solver.solve(raise_error=False)
        if result.info.status not in ("solved", "solved inaccurate") or result.x is None:
            return Filtered(self.brake(state), "braking")
        accel = np.clip(
            np.asarray(result.x[:2], dtype=np.float64),
            -self.limits.accel_m_s2,
            self.limits.accel_m_s2,
        )
        changed = not np.allclose(accel, desired_m_s2, atol=1e-4)
        return Filtered(accel, "adjusted" if changed else "secure")

    def brake(self, state: FloatArray) -> FloatArray:
        """Strongest deceleration within the limits (the infeasible-QP fallback)."""
        return np.clip(-state[2:] / self.dt, -self.limits.accel_m_s2, self.limits.accel_m_s2)
