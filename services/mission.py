"""The public mission as every node derives it from the config."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import embed_plan, formation_model, plan_matrix
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.mission import (
    Circle,
    Fallback,
    Join,
    Leave,
    Plan,
    Squeeze,
    Team,
    Timeline,
    plan_path,
)
from swarmshare.protocol.separation import POSITION_SCALE_M, Separation
from swarmshare.services.config import Config, auto_radius_m, formation_of, neighbour_floor

#: How far inside the free space the formation circle keeps (the squeeze's margin).
SQUEEZE_MARGIN_M = 0.5


def plan_of(cfg: Config) -> Plan:
    """The formation centres' paths around the obstacles, the slots, and where the formation
    must shrink to fit between obstacles.

    With two groups, each flies in its own lane: both paths are moved to their right by the
    formation radius plus half a lane gap (the alert radius plus 0.5 m), so the formations
    pass each other instead of through each other. Public deconfliction; the separation test
    is the safety net.
    """
    m = cfg.mission
    obstacles = tuple(Circle(o.center_m, o.radius_m) for o in m.obstacles)
    ends = [(m.start_m, m.goal_m), (m.goal_m, m.start_m)][: m.groups]
    lane = m.formation_radius_m + (cfg.control.alert_radius_m + 0.5) / 2 if m.groups > 1 else 0.0
    paths = tuple(
        plan_path(
            *_shift_right(a, b, lane),
            obstacles,
            clearance_m=max(m.formation_radius_m + m.path_margin_m, 0.05),
            cruise_speed_m_s=m.cruise_speed_m_s,
        )
        for a, b in ends
    )
    per_group = m.agents // m.groups
    chord = 2 * m.formation_radius_m * np.sin(np.pi / per_group) if per_group > 1 else np.inf
    floor = cfg.control.alert_radius_m if cfg.control.separation else cfg.control.min_separation_m
    squeeze = tuple(
        Squeeze.along(
            path,
            obstacles,
            radius_m=m.formation_radius_m,
            margin_m=SQUEEZE_MARGIN_M,
            min_scale=min(1.0, (floor + 0.1) / chord),
        )
        for path in paths
    )
    return Plan(paths, m.agents, m.formation_radius_m, m.theta0_rad, m.swap_slots, squeeze)


def team_of(cfg: Config) -> Team:
    """Who is in the team at every step, from ``mission.events``."""
    m = cfg.mission
    leaves = tuple(
        Leave.at(e.leave, round(e.at_s / m.dt_s), m.dt_s) for e in m.events if e.leave is not None
    )
    joins = tuple(
        Join(e.join, round(e.at_s / m.dt_s), e.from_m)
        for e in m.events
        if e.join is not None and e.from_m is not None
    )
    return Team(m.agents, leaves, joins)


def timeline_of(cfg: Config, plan: Plan) -> Timeline:
    """The plan's references on the step grid (re-formed after each leave), far enough for
    every horizon and prediction of the mission."""
    m = cfg.mission
    steps = m.steps + m.horizon + cfg.protocol.prediction_steps + 1
    return Timeline.of(plan, m.dt_s, steps, team_of(cfg), aside_m(cfg))


def aside_m(cfg: Config) -> float:
    """How far from its formation's centre line a leaving agent stops and lands: the
    neighbour floor plus half a metre beyond the circle, so the formation passes clear."""
    floor, _ = neighbour_floor(cfg.control, cfg.mission.cruise_speed_m_s)
    return cfg.mission.formation_radius_m + floor + 0.5


def _shift_right(
    a: tuple[float, float], b: tuple[float, float], by_m: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Segment a -> b moved ``by_m`` to its right."""
    d = np.subtract(b, a)
    right = np.array([d[1], -d[0]]) / max(float(np.linalg.norm(d)), 1e-9) * by_m
    return (a[0] + right[0], a[1] + right[1]), (b[0] + right[0], b[1] + right[1])


def public_gain(cfg: Config, members: Sequence[int] | None = None) -> NDArray[np.float64]:
    """The plan gain in plaintext (``state`` privacy, and for offline evaluation): G when
    ``control.plan_steps`` is 1, else :func:`protocol.control.plan_matrix`; for the team of
    ``members`` (a changed team, :func:`team_of`), embedded in the whole team's
    (:func:`protocol.control.embed_plan`)."""
    formation = formation_of(cfg)
    if members is None or len(members) == formation.agents:
        return plan_matrix(formation_model(formation), formation.horizon, formation.plan_steps)
    small = replace(formation, agents=len(members))
    gain = plan_matrix(formation_model(small), small.horizon, small.plan_steps)
    return embed_plan(gain, members, formation.agents)


def public_gains(cfg: Config) -> Callable[[int], NDArray[np.float64]]:
    """The public plan gain of each step's team (``state`` privacy), each made once."""
    team = team_of(cfg)
    made: dict[tuple[int, ...], NDArray[np.float64]] = {}

    def at(step: int) -> NDArray[np.float64]:
        members = team.members(step)
        if members not in made:
            made[members] = public_gain(cfg, members)
        return made[members]

    return at


def fallback_of(cfg: Config) -> Fallback:
    """The agents' local controller."""
    return Fallback.for_formation(formation_of(cfg), cfg.control.accel_limit_m_s2)


def separation_of(cfg: Config) -> Separation | None:
    """The separation test's public parameters, or None when it is switched off."""
    if not cfg.control.separation:
        return None
    return Separation(
        agents=cfg.mission.agents,
        alert_radius_m=cfg.control.alert_radius_m,
        lookahead_s=cfg.control.lookahead_s,
        noise_ratio=cfg.protocol.state_sigma / POSITION_SCALE_M,
        bound_m=cfg.control.separation_bound_m,
        mask_log_std=cfg.protocol.separation_mask_log_std,
    )


def start_state(cfg: Config, index: int, plan: Plan | None = None) -> NDArray[np.float64]:
    """Agent ``index``'s start (px, py, vx, vy): its slot at t = 0 (a joiner's standby
    spot), at rest; perturbed by the public seed when ``mission.start_jitter_m`` > 0, by at
    most what keeps every pair of starts more than ``d_min`` apart (a start inside ``d_min``
    would be a collision before the first step)."""
    slots = timeline_of(cfg, plan or plan_of(cfg)).at(0)[:, :2]  # a joiner's: where it waits
    start = slots[index]
    if index in team_of(cfg).standby(0):
        return np.concatenate([start, np.zeros(2)])
    jitter = cfg.mission.start_jitter_m
    if jitter > 0:
        gen = np.random.default_rng([cfg.mission.seed, index])
        offset = gen.normal(0.0, jitter, 2)
        gaps = np.linalg.norm(slots[:, None] - slots[None], axis=2)
        closest = float(np.min(gaps + np.diag(np.full(len(slots), np.inf))))
        cap = max(0.0, (closest - cfg.control.min_separation_m) / 2 - 0.1)
        size = float(np.linalg.norm(offset))
        start = start + (offset * min(1.0, cap / size) if size > 0 else offset)
    return np.concatenate([start, np.zeros(2)])


def obstacle_incursion(cfg: Config) -> tuple[float, int, int, float] | None:
    """Where the deepest slot reference of the mission lies inside an obstacle, as
    (depth m, agent, obstacle, t s), or None if every reference stays outside all of them."""
    t_s, positions = _slot_positions(cfg)
    worst = None
    for k, o in enumerate(cfg.mission.obstacles):
        depth = o.radius_m - np.linalg.norm(positions - np.asarray(o.center_m), axis=2)
        step, agent = np.unravel_index(int(np.argmax(depth)), depth.shape)
        if depth[step, agent] > 0 and (worst is None or depth[step, agent] > worst[0]):
            worst = (float(depth[step, agent]), int(agent), k, float(t_s[step]))
    return worst


def check_fits(cfg: Config) -> None:
    """Refuse a mission that collides by construction: some agent's slot reference (start,
    goal or anywhere between, after the path planning and the squeeze through gaps) lies
    inside an obstacle, or, without the separation test to keep them apart, two agents'
    references come closer than the separation floor (swapped slots cross in the middle).

    Raises
    ------
    ConfigError
        Naming the team size (or the explicit radius), where the slot enters which obstacle,
        and the largest team (or radius) that fits this map.
    """
    _check_crossings(cfg)
    _check_standby(cfg)
    found = obstacle_incursion(cfg)
    if found is None:
        return
    depth, agent, k, t_s = found
    m = cfg.mission
    centre = m.obstacles[k].center_m
    for i, leave in enumerate(team_of(cfg).leaves):
        if leave.agent == agent and round(t_s / m.dt_s) >= leave.step:
            raise ConfigError(
                f"mission.events[{i}]",
                f"agent {agent}'s way out after leaving at {m.events[i].at_s:g} s enters "
                f"obstacle {k} at ({centre[0]:g}, {centre[1]:g}) by {depth:.2f} m at "
                f"t = {t_s:.1f} s: a leaver moves out to {aside_m(cfg):.2f} m beside its "
                "formation's centre line and lands there; leave while the formation is clear "
                "of the obstacles on that side",
            )
    if m.events:  # the slots' own incursion: what fits is a question without the events
        check_fits(replace(cfg, mission=replace(m, events=())))
    problem = (
        f"a formation of radius {m.formation_radius_m:g} m cannot pass the obstacles: agent "
        f"{agent}'s slot enters obstacle {k} at ({centre[0]:g}, {centre[1]:g}) by {depth:.2f} m "
        f"at t = {t_s:.1f} s"
    )
    auto = _with_agents(cfg, m.agents)
    if m.formation_radius_m != auto.mission.formation_radius_m and not obstacle_incursion(auto):
        low, high = auto.mission.formation_radius_m, m.formation_radius_m  # fits, does not
        while high - low > 0.005:
            mid = (low + high) / 2
            trial = replace(cfg, mission=replace(m, formation_radius_m=mid))
            low, high = (mid, high) if obstacle_incursion(trial) is None else (low, mid)
        raise ConfigError(
            "mission.formation_radius_m",
            f"{problem}; at most {int(100 * low) / 100:.2f} m fits this map",
        )
    fits = [
        n
        for n in range(m.agents - m.groups, 0, -m.groups)
        if obstacle_incursion(_with_agents(cfg, n)) is None
    ][:1]
    advice = f"at most {fits[0]} agents fit this map" if fits else "no team fits this map"
    raise ConfigError(
        "mission.agents", f"{m.agents} agents: {problem}; {advice} (or move the obstacles)"
    )


def _check_standby(cfg: Config) -> None:
    """A joiner waits outside the separation test: the others' references must keep the
    neighbour floor plus half a metre from its standby spot while it waits."""
    floor, why = neighbour_floor(cfg.control, cfg.mission.cruise_speed_m_s)
    t_s, positions = _slot_positions(cfg)
    team = team_of(cfg)
    for i, event in enumerate(cfg.mission.events):
        join = next((j for j in team.joins if j.agent == event.join), None)
        if join is None:
            continue
        waiting = slice(0, min(join.step, len(t_s)))
        others = [a for a in range(cfg.mission.agents) if a != join.agent]
        gaps = np.linalg.norm(positions[waiting, others] - np.asarray(join.spot_m), axis=2)
        landed = ~flying(cfg, len(t_s))[waiting][:, others]
        gaps[landed] = np.inf
        if gaps.size and float(np.min(gaps)) < floor + 0.5 - 1e-9:
            step, k = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
            raise ConfigError(
                f"mission.events[{i}].from_m",
                f"agent {others[k]}'s reference passes {float(gaps[step, k]):.2f} m from where "
                f"agent {join.agent} waits at t = {t_s[step]:.1f} s, inside {why} plus 0.5 m "
                f"({floor + 0.5:.2f} m): a waiting agent is outside the separation test; wait "
                "farther from the formation's lane",
            )


def _check_crossings(cfg: Config) -> None:
    if cfg.control.separation:
        return  # crossing references are what the separation test resolves
    floor, why = neighbour_floor(cfg.control, cfg.mission.cruise_speed_m_s)
    t_s, positions = _slot_positions(cfg)
    gaps = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=3)
    gaps[:, np.arange(cfg.mission.agents), np.arange(cfg.mission.agents)] = np.inf
    landed = ~flying(cfg, len(t_s))
    gaps[landed] = np.inf  # a landed agent's row
    gaps.transpose(0, 2, 1)[landed] = np.inf  # and column
    step, a, b = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
    if gaps[step, a, b] < floor - 1e-9:
        raise ConfigError(
            "control.separation",
            f"false, but agents {min(a, b)} and {max(a, b)}'s references come "
            f"{gaps[step, a, b]:.2f} m apart at t = {t_s[step]:.1f} s, inside {why} "
            f"({floor:.2f} m): turn the separation test on",
        )


def _slot_positions(cfg: Config) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every step's time (T,) and every agent's reference position there (T, N, 2)."""
    count = cfg.mission.steps + 1
    t_s = np.arange(count, dtype=np.float64) * cfg.mission.dt_s
    return t_s, timeline_of(cfg, plan_of(cfg)).window(0, count)[:, :, :2]


def flying(cfg: Config, steps: int) -> NDArray[np.bool_]:
    """(steps, N): whether each agent is in the air (not yet landed after leaving) at each
    of the steps 0 .. ``steps`` - 1."""
    out = np.ones((steps, cfg.mission.agents), dtype=bool)
    for leave in team_of(cfg).leaves:
        out[leave.landed :, leave.agent] = False
    return out


def in_formation(cfg: Config, steps: int) -> NDArray[np.bool_]:
    """(steps, N): whether each agent holds a slot (has joined, has not left) at each of the
    steps 0 .. ``steps`` - 1."""
    team = team_of(cfg)
    out = np.ones((steps, cfg.mission.agents), dtype=bool)
    for leave in team.leaves:
        out[leave.step :, leave.agent] = False
    for join in team.joins:
        out[: join.step, join.agent] = False
    return out


def _with_agents(cfg: Config, agents: int) -> Config:
    """``cfg`` with another team size and its automatic radius."""
    m = cfg.mission
    radius = auto_radius_m(agents // m.groups, cfg.control, m.cruise_speed_m_s)
    return replace(cfg, mission=replace(m, agents=agents, formation_radius_m=radius))
