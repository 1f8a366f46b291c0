"""The OSQP safety filter keeps limits and keep-out, and leaves safe commands alone."""

from __future__ import annotations

import numpy as np
import pytest

from services.safety import Limits, SafetyFilter

OBSTACLE = ((8.0, 5.0), 3.0)


def _fly(x: np.ndarray, a: np.ndarray, dt: float = 0.1) -> np.ndarray:
    return np.concatenate([x[:2] + x[2:] * dt + 0.5 * a * dt**2, x[2:] + a * dt])


def test_safe_command_passes_unchanged() -> None:
    f = SafetyFilter(Limits(2.0, 3.0, (OBSTACLE,)), 0.1)
    out = f.filter(np.array([0.0, 0.0, 1.0, 0.0]), np.array([0.5, 0.2]))
    assert out.status == "secure"
    np.testing.assert_allclose(out.accel_m_s2, [0.5, 0.2], atol=1e-4)


@pytest.mark.parametrize("speed", [1.0, 2.0, 2.9])
def test_flying_at_an_obstacle_never_enters_it(speed: float) -> None:
    limits = Limits(2.0, 3.0, (OBSTACLE,))
    f = SafetyFilter(limits, 0.1)
    x = np.array([0.0, 5.0, speed, 0.0])
    clearance = []
    for _ in range(80):
        out = f.filter(x, np.array([2.0, 0.0]))  # the desired command drives into it
        assert np.all(np.abs(out.accel_m_s2) <= 2.0 + 1e-9)
        x = _fly(x, out.accel_m_s2)
        clearance.append(np.linalg.norm(x[:2] - np.array(OBSTACLE[0])) - OBSTACLE[1])
        assert np.linalg.norm(x[2:]) <= 3.0 + 1e-6
    assert min(clearance) >= 0.0


def test_speed_limit_holds_under_a_push() -> None:
    f = SafetyFilter(Limits(2.0, 3.0, ()), 0.1)
    x = np.array([0.0, 0.0, 2.5, 0.0])
    for _ in range(30):
        x = _fly(x, f.filter(x, np.array([2.0, 2.0])).accel_m_s2)
        assert np.linalg.norm(x[2:]) <= 3.0 + 1e-6


def test_infeasible_problem_brakes() -> None:
    f = SafetyFilter(Limits(2.0, 3.0, (OBSTACLE,)), 0.1)
    # already inside the keep-out margin, moving in fast: no feasible plan
    x = np.array([4.9, 5.0, 3.0, 0.0])
    out = f.filter(x, np.array([2.0, 0.0]))
    assert out.status == "braking"
    np.testing.assert_allclose(out.accel_m_s2, [-2.0, 0.0])
