"""The OSQP safety filter keeps limits and keep-out, and leaves safe commands alone."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.services.vehicles.safety import SHED, Limits, SafetyFilter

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


def test_partners_on_several_sides_shed_at_a_gentler_rate_instead_of_braking() -> None:
    """Approaching partners 120 degrees apart, the full shedding rate is beyond the limits;
    the filter falls back to a gentler rate (still shedding on both), not to braking."""
    f = SafetyFilter(Limits(2.0, 3.0, ()), 0.1)
    x = np.array([0.0, 0.0, 0.2, 1.5])
    bearings = np.array([[1.0, 0.0], [np.cos(2 * np.pi / 3), np.sin(2 * np.pi / 3)]])
    out = f.filter(x, np.array([0.0, 2.0]), bearings)
    assert out.status == "adjusted"
    closing = bearings @ x[2:]
    after = bearings @ (x[2:] + 0.1 * out.accel_m_s2)
    assert np.all(after <= np.maximum(0.0, closing - SHED[-1] * 2.0 * 0.1) + 1e-4)


@pytest.mark.parametrize("speed", [0.0, 1.0, 1.5, 2.0, 2.9])
def test_an_agent_alerted_at_its_radius_stops_short_of_d_min(speed: float) -> None:
    """Flying at a partner that stands still (the worst case: a partner it chased may stop),
    an agent alerted when it crosses the radius it asked for, and bound by the bearing from
    the step after, stops more than d_min away although its command pushes on."""
    d_min = 0.8
    f = SafetyFilter(Limits(2.0, 3.0, ()), 0.1)
    partner = np.array([0.0, 0.0])
    radius = f.alert_radius(np.array([0.0, 0.0, speed, 0.0]), 1.5, d_min)
    assert radius >= 1.5 and (speed <= 1.0 or radius > 1.5)
    x = np.array([-radius, 0.0, speed, 0.0])
    closest = radius
    for step in range(60):
        e = (partner - x[:2]) / np.linalg.norm(partner - x[:2])
        bearings = e[None] if step >= 1 else None  # the bearing arrives a step after the alert
        x = _fly(x, f.filter(x, np.array([2.0, 0.0]), bearings).accel_m_s2)
        closest = min(closest, float(np.linalg.norm(x[:2] - partner)))
    assert closest > d_min


@pytest.mark.parametrize("wind", [(0.6, 0.0), (0.5, -0.5), (-0.4, 0.3)])
def test_in_a_known_wind_the_command_keeps_limits_and_keep_out(wind: tuple[float, float]) -> None:
    """Given the wind, the filter plans the accelerations really had (command plus wind):
    flying at the obstacle with the wind behind it, it never enters, and every command is
    within the limits."""
    w = np.array(wind)
    f = SafetyFilter(Limits(2.0, 3.0, (OBSTACLE,)), 0.1)
    x = np.array([0.0, 5.0, 2.5, 0.0])
    clearance = []
    for _ in range(80):
        out = f.filter(x, np.array([2.0, 0.0]), disturbance=w)
        assert np.all(np.abs(out.accel_m_s2) <= 2.0 + 1e-9)
        x = _fly(x, out.accel_m_s2 + w)
        clearance.append(np.linalg.norm(x[:2] - np.array(OBSTACLE[0])) - OBSTACLE[1])
    assert min(clearance) >= 0.0


def test_a_safe_command_in_a_wind_is_the_desired_one_less_the_wind() -> None:
    f = SafetyFilter(Limits(2.0, 3.0, (OBSTACLE,)), 0.1)
    out = f.filter(
        np.array([0.0, 0.0, 1.0, 0.0]), np.array([0.5, 0.2]), disturbance=np.array([0.3, -0.1])
    )
    assert out.status == "secure"
    np.testing.assert_allclose(out.accel_m_s2, [0.2, 0.3], atol=1e-4)
