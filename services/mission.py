"""The public mission as every node derives it from the config."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from protocol.control import formation_model, gain_matrix
from protocol.mission import Circle, Fallback, Plan, plan_path
from services.config import Config, formation_of
from services.safety import Limits, SafetyFilter

#: Extra clearance of the planned path beyond the formation radius.
PATH_MARGIN_M = 0.5


def plan_of(cfg: Config) -> Plan:
    """The formation centre's path around the obstacles, and the slots."""
    m = cfg.mission
    obstacles = tuple(Circle(o.center_m, o.radius_m) for o in m.obstacles)
    path = plan_path(
        m.start_m,
        m.goal_m,
        obstacles,
        clearance_m=m.formation_radius_m + PATH_MARGIN_M,
        cruise_speed_m_s=m.cruise_speed_m_s,
    )
    return Plan(path, m.agents, m.formation_radius_m, m.theta0_rad)


def safety_of(cfg: Config) -> SafetyFilter:
    """An agent's safety filter for the public limits and map."""
    limits = Limits(
        accel_m_s2=cfg.control.accel_limit_m_s2,
        speed_m_s=cfg.control.speed_limit_m_s,
        obstacles=tuple((o.center_m, o.radius_m) for o in cfg.mission.obstacles),
    )
    return SafetyFilter(limits, cfg.mission.dt_s)


def public_gain(cfg: Config) -> NDArray[np.float64]:
    """The gain matrix G in plaintext (``state`` privacy, and for offline evaluation)."""
    formation = formation_of(cfg)
    return gain_matrix(formation_model(formation), formation.horizon)


def fallback_of(cfg: Config) -> Fallback:
    """The agents' local controller."""
    return Fallback.for_formation(formation_of(cfg), cfg.control.accel_limit_m_s2)
