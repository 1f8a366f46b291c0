"""The agent's local safety filter: the only module that imports osqp.

Each step the agent solves a small QP over the next ``horizon`` accelerations: stay closest to
the secure control, subject to the per-axis acceleration limit, the speed limit (a polygon
inscribed in the speed circle) and the public obstacles' keep-out, linearised as half-planes
facing the agent, over the prediction, and the separation bearings: towards an
alerted partner the agent may not close in (it brakes its approach to a standstill), and it
sidesteps to its right so two agents meeting head-on pass instead of blocking. It sheds
approach speed at nearly the full acceleration limit, and where that cannot be met towards
partners on several sides at once, at gentler rates (:data:`SHED`). Each agent keeps one
warm-started solver per number of bearings (sparsity fixed; only vectors and matrix values
change). If the QP is still infeasible or the solver fails, the filter brakes as hard as the
limits allow.

Given an estimate of the disturbance the agent feels (wind, :class:`services.nodes.pilot.Wind`), the
QP is over the accelerations the agent will really have, command plus disturbance, with the
command inside the limits; the command flown is the solution less the disturbance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

from swarmshare.services.config import Config

FloatArray = NDArray[np.float64]
_FACES = 16
#: Unit normals of the faces of the polygon inscribed in the speed circle.
_POLYGON = np.array([[np.cos(a), np.sin(a)] for a in np.arange(_FACES) * 2 * np.pi / _FACES])
_INF = 1e20
#: Largest constraint violation (m, m/s, m/s^2) accepted from an unconverged solve.
MAX_VIOLATION = 2e-3
#: Obstacles constrained at once (the nearest ones).
MAX_OBSTACLES = 3
#: Most partners constrained at once, and over how many steps of the prediction.
MAX_BEARINGS = 6
BEARING_STEPS = 5
#: Sidestep (to the right) and lean-away accelerations towards an alerted partner. A hard
#: back-off speed would be infeasible between two partners on opposite sides.
SIDESTEP_M_S2 = 0.5
REPEL_M_S2 = 0.5
#: Fractions of the acceleration limit an alerted agent sheds its approach speed with, tried
#: in turn: the first leaves room for the sidestep, the later ones for several bearings and
#: obstacles at once.
SHED = (0.9, 0.6, 0.3)
#: Spare distance (m) in the speed-dependent separation radius (:meth:`SafetyFilter.alert_radius`).
RADIUS_MARGIN_M = 0.2
_CALM = np.zeros(2)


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
        self._bearing_steps = min(BEARING_STEPS, horizon)
        self._speed_rows = np.vstack([_POLYGON @ self._vel_map[k] for k in range(horizon)])
        # one warm-started solver per number of bearings, made when first needed: most
        # steps have none, and their QP stays small
        self._solvers: dict[int, tuple[osqp.OSQP, NDArray[np.intp], NDArray[np.intp]]] = {}

    def _solver_for(self, bearings: int) -> tuple[osqp.OSQP, NDArray[np.intp], NDArray[np.intp]]:
        """The solver of QPs with ``bearings`` bearings, and its matrix's nonzero pattern."""
        if bearings in self._solvers:
            return self._solvers[bearings]
        units = np.tile([1.0, 0.0], (bearings, 1))
        a_mat, lower, upper = self._constraint_rows(np.array([1.0, 1.0, 0.0, 0.0]), units)
        # Fix the sparsity pattern once: obstacle and bearing rows are structurally dense
        # in their maps' columns even when a normal component happens to be zero.
        template = a_mat != 0
        template[2 * self.h + _FACES * self.h :, :] = True
        rows, cols = sparse.csc_matrix(template.astype(np.float64)).nonzero()
        order = np.lexsort((rows, cols))  # csc order: by column, then row
        rows, cols = rows[order], cols[order]
        matrix = sparse.csc_matrix((a_mat[rows, cols], (rows, cols)), shape=a_mat.shape)
        solver = osqp.OSQP()
        solver.setup(
            P=self._p,
            q=np.zeros(2 * self.h),
            A=matrix,
            l=lower,
            u=upper,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=1e-5,
            eps_rel=1e-5,
            max_iter=500,
        )
        self._solvers[bearings] = (solver, rows, cols)
        return self._solvers[bearings]

    def _constraint_rows(
        self,
        state: FloatArray,
        bearings: FloatArray,
        shed: float = SHED[0],
        disturbance: FloatArray = _CALM,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Dense A, l, u for the current state and bearings (fixed row layout), shedding
        approach speed at ``shed`` times the acceleration limit; the variables are the
        accelerations had, so the command's box is shifted by ``disturbance``."""
        n, pos, vel = 2 * self.h, state[:2], state[2:]
        ahead = np.arange(1, self.h + 1) * self.dt  # time of each predicted step
        speed_face = self.limits.speed_m_s * np.cos(np.pi / _FACES)
        blocks = [np.eye(n), self._speed_rows]  # v_{k+1} = v + vel_map_k a
        shift = np.tile(disturbance, self.h)
        lower = [shift - self.limits.accel_m_s2, np.full(_FACES * self.h, -_INF)]
        upper = [shift + self.limits.accel_m_s2, np.tile(speed_face - _POLYGON @ vel, self.h)]
        for centre, radius in self._nearest(pos):
            c = np.asarray(centre, dtype=np.float64)
            away = pos - c
            normal = away / max(float(np.linalg.norm(away)), 1e-9)
            blocks.append(np.einsum("d,kdn->kn", normal, self._pos_map))
            free = normal @ pos + (normal @ vel) * ahead  # where it would be, unaccelerated
            lower.append(normal @ c + radius + self.limits.margin_m - free)
            upper.append(np.full(self.h, _INF))
        steps = self._bearing_steps
        for e in bearings:
            closing = float(e @ vel)
            # v_{k+1} . e <= max(0, closing speed shed at `shed` times the limit)
            bound = np.maximum(0.0, closing - shed * self.limits.accel_m_s2 * ahead[:steps])
            blocks.append(np.einsum("d,kdn->kn", e, self._vel_map[:steps]))
            lower.append(np.full(steps, -_INF))
            upper.append(bound - closing)
        return np.vstack(blocks), np.concatenate(lower), np.concatenate(upper)

    def _nearest(self, pos: FloatArray) -> list[tuple[tuple[float, float], float]]:
        """The :data:`MAX_OBSTACLES` obstacles whose edges are nearest (a fixed count, so the
        QP keeps its shape; farther ones cannot be reached within the prediction first)."""
        obstacles = self.limits.obstacles
        edge = [float(np.linalg.norm(pos - np.asarray(c))) - r for c, r in obstacles]
        order = np.argsort(edge)[:MAX_OBSTACLES]
        return [obstacles[k] for k in order]

    def filter(
        self,
        state: FloatArray,
        desired_m_s2: FloatArray,
        bearings: FloatArray | None = None,
        disturbance: FloatArray = _CALM,
    ) -> Filtered:
        """The command to fly: the closest safe acceleration to ``desired_m_s2`` (2,) from
        ``state`` (4,), less the ``disturbance`` (2,) the vehicle adds to its command.

        ``bearings`` (K, 2) are unit directions towards alerted partners; beyond
        :data:`MAX_BEARINGS` the ones the agent approaches fastest are kept.
        """
        units = np.zeros((0, 2)) if bearings is None else np.asarray(bearings, dtype=np.float64)
        if len(units) > MAX_BEARINGS:
            units = units[np.argsort(-(units @ state[2:]))[:MAX_BEARINGS]]
        d = np.asarray(disturbance, dtype=np.float64)
        limit = self.limits.accel_m_s2
        a_mat, lower, upper = self._constraint_rows(state, units, disturbance=d)
        # sidestep to the right of each alerted partner, and lean away from it (a soft push
        # that opposite partners cancel, so it never makes the QP infeasible; it holds the
        # pair apart against disturbances the hard no-closing rows cannot see)
        sidestep = np.sum(
            SIDESTEP_M_S2 * (units @ np.array([[0.0, -1.0], [1.0, 0.0]])) - REPEL_M_S2 * units,
            axis=0,
        )
        target = np.tile(np.asarray(desired_m_s2) + sidestep, self.h)
        q = -2.0 * self._weights * target
        # The QP's unconstrained optimum repeats the target at every step; when that already
        # meets every constraint it is the answer, and no solve is needed.
        if len(units) == 0 and np.all(np.abs(desired_m_s2 - d) <= limit):
            values = a_mat @ target
            if np.all(values >= lower - 1e-9) and np.all(values <= upper + 1e-9):
                return Filtered(np.asarray(desired_m_s2 - d, dtype=np.float64), "secure")
        solver, rows, cols = self._solver_for(len(units))
        for shed in SHED if len(units) else SHED[:1]:
            if shed != SHED[0]:
                a_mat, lower, upper = self._constraint_rows(state, units, shed, d)
            solver.update(q=q, l=lower, u=upper, Ax=a_mat[rows, cols])
            result = solver.solve(raise_error=False)
            solved = result.x is not None and (
                result.info.status in ("solved", "solved inaccurate")
                # slow convergence, not infeasibility: take it when it violates nothing
                # noticeably
                or (
                    result.info.status == "maximum iterations reached"
                    and result.info.prim_res < MAX_VIOLATION
                )
            )
            if solved:
                break
        else:
            return Filtered(self.brake(state, d), "braking")
        had = np.asarray(result.x[:2], dtype=np.float64)
        changed = len(units) > 0 or not np.allclose(had, desired_m_s2, atol=1e-4)
        return Filtered(np.clip(had - d, -limit, limit), "adjusted" if changed else "secure")

    def alert_radius(self, state: FloatArray, radius_m: float, min_separation_m: float) -> float:
        """The separation radius this agent asks its partners to test it against: at least
        ``radius_m``, and wide enough to stop short of ``min_separation_m`` from its speed at
        the first shedding rate, after the bearing's step of lag and one of reaction, with
        :data:`RADIUS_MARGIN_M` to spare (its partner may stop rather than give way)."""
        speed = float(np.linalg.norm(state[2:]))
        stop = speed**2 / (2.0 * SHED[0] * self.limits.accel_m_s2) + 2.0 * self.dt * speed
        return max(radius_m, min_separation_m + stop + RADIUS_MARGIN_M)

    def widest_radius(self, radius_m: float, min_separation_m: float) -> float:
        """The widest :meth:`alert_radius` within the speed limit."""
        fastest = np.array([0.0, 0.0, self.limits.speed_m_s, 0.0])
        return self.alert_radius(fastest, radius_m, min_separation_m)

    def drift_per_step(self, lookahead_s: float) -> float:
        """The most a position predicted ``lookahead_s`` ahead (p + tau v) can move, in one
        step, off a reference's prediction when both keep within the limits: the velocities
        differ by at most twice the speed limit and their change by twice the (diagonal)
        acceleration limit."""
        limits = self.limits
        return self.dt * (
            2.0 * limits.speed_m_s + lookahead_s * 2.0 * math.sqrt(2.0) * limits.accel_m_s2
        )

    def brake(self, state: FloatArray, disturbance: FloatArray = _CALM) -> FloatArray:
        """The command of the strongest deceleration within the limits (the infeasible-QP
        fallback), against the ``disturbance`` too."""
        limit = self.limits.accel_m_s2
        return np.clip(-state[2:] / self.dt - disturbance, -limit, limit)


def safety_of(cfg: Config) -> SafetyFilter:
    """An agent's safety filter for the public limits and map."""
    limits = Limits(
        accel_m_s2=cfg.control.accel_limit_m_s2,
        speed_m_s=cfg.control.speed_limit_m_s,
        obstacles=tuple((o.center_m, o.radius_m) for o in cfg.mission.obstacles),
    )
    return SafetyFilter(limits, cfg.mission.dt_s)
