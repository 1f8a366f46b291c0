"""The public mission as every node derives it from the config."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from protocol.control import formation_model, gain_matrix
from protocol.mission import Fallback, Plan, straight_path
from services.config import Config, formation_of


def plan_of(cfg: Config) -> Plan:
    """The formation centre's path and the slots."""
    m = cfg.mission
    path = straight_path(m.start_m, m.goal_m, cruise_speed_m_s=m.cruise_speed_m_s)
    return Plan(path, m.agents, m.formation_radius_m, m.theta0_rad)


def public_gain(cfg: Config) -> NDArray[np.float64]:
    """The gain matrix G in plaintext (``state`` privacy, and for offline evaluation)."""
    formation = formation_of(cfg)
    return gain_matrix(formation_model(formation), formation.horizon)


def fallback_of(cfg: Config) -> Fallback:
    """The agents' local controller."""
    return Fallback.for_formation(formation_of(cfg), cfg.control.accel_limit_m_s2)
