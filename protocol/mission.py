"""The public side of a mission: the formation centre's path, slots, references, and the
agents' local fallback controller (pure; everything here is known to every node).

The centre c(t) follows a path from A to B with a trapezoidal speed profile (accelerate,
cruise, brake) and then holds at B. Agent i's slot is the angle
``theta_i = theta0 + 2 pi i / N`` on a circle of radius R, so ``p_i_ref(t) = c(t) + R (cos,
sin)(theta_i)`` and ``v_i_ref(t) = c'(t)``.

The team may shrink on a public schedule (:class:`Team`): a leaving agent moves out beside
the formation's lane, brakes and lands there, while the others re-form evenly on the circle
(:meth:`Plan.without`, :meth:`Timeline.of`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmshare.protocol.control import (
    STATE,
    Formation,
    agent_dynamics,
    formation_model,
    gain_matrix,
    origin,
)
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import DoubleDouble, affine_dd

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

    @cached_property
    def _segments(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Segment lengths, cumulative arc length at each waypoint, unit directions."""
        steps = np.diff(self.waypoints_m, axis=0)
        seg = np.linalg.norm(steps, axis=1)
        return seg, np.concatenate([[0.0], np.cumsum(seg)]), steps / np.maximum(seg, 1e-12)[:, None]

    @property
    def length_m(self) -> float:
        """Arc length of the polyline."""
        return float(self._segments[1][-1])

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

    def progress(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Fraction of the path done (T,) and its rate (T,) in 1/s at times ``t_s``."""
        s, speed = self._profile(np.asarray(t_s, dtype=np.float64))
        length = max(self.length_m, 1e-9)
        return s / length, speed / length

    def centre(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Centre position (T, 2) and velocity (T, 2) at times ``t_s`` (T,)."""
        s, speed = self._profile(np.asarray(t_s, dtype=np.float64))
        seg, edges, directions = self._segments
        k = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(seg) - 1)
        return _along(self, s), directions[k] * speed[:, None]


@dataclass(frozen=True)
class Squeeze:
    """The formation's radius scale along a path: where obstacles leave less room than the
    radius, the formation shrinks ahead of the gap and widens after it.

    Attributes
    ----------
    arc_m:
        (K,) arc lengths of the samples, increasing.
    scale:
        (K,) radius factor in (0, 1] at each sample.
    """

    arc_m: FloatArray
    scale: FloatArray

    @classmethod
    def along(
        cls,
        path: Path,
        obstacles: tuple[Circle, ...],
        *,
        radius_m: float,
        margin_m: float,
        min_scale: float,
        spacing_m: float = 0.1,
    ) -> Squeeze:
        """The scale that keeps the circle ``margin_m`` inside the free space at every point
        (at least ``min_scale``), taken as the smallest over the next and last ``2 R`` of path
        and smoothed over ``2 R``, so the change is gradual and done before the gap."""
        arc = np.arange(0.0, path.length_m + spacing_m, spacing_m)
        pos = _along(path, arc)
        room = np.full(len(arc), np.inf)
        for o in obstacles:
            edge = np.linalg.norm(pos - np.asarray(o.center_m), axis=1) - o.radius_m
            room = np.minimum(room, edge - margin_m)
        raw = np.clip(room / radius_m, min_scale, 1.0)
        half = max(1, round(2 * radius_m / spacing_m))
        padded = np.pad(raw, half, mode="edge")
        windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
        lowest = windows.min(axis=1)
        smooth = np.convolve(np.pad(lowest, half, mode="edge"), np.ones(2 * half + 1), "valid")
        return cls(arc, np.minimum(smooth / (2 * half + 1), 1.0))

    def at(self, arc_m: FloatArray, speed_m_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Scale (T,) and its rate (T,) in 1/s at arc lengths ``arc_m`` flown at ``speed_m_s``."""
        k = np.interp(arc_m, self.arc_m, self.scale)
        return k, np.interp(arc_m, self.arc_m, self._slope) * speed_m_s

    @cached_property
    def _slope(self) -> FloatArray:
        if len(self.arc_m) < 2:
            return np.zeros(len(self.arc_m))
        return np.asarray(np.gradient(self.scale, self.arc_m), dtype=np.float64)


def _along(path: Path, arc_m: FloatArray) -> FloatArray:
    """(K, 2) points of ``path`` at arc lengths ``arc_m``."""
    seg, edges, directions = path._segments
    k = np.clip(np.searchsorted(edges, arc_m, side="right") - 1, 0, len(seg) - 1)
    return path.waypoints_m[k] + directions[k] * (arc_m - edges[k])[:, None]


def groups_of(agents: int, groups: int) -> tuple[NDArray[np.intp], ...]:
    """Agent indices of each of ``groups`` groups of consecutive indices (the first ones a
    member larger when they do not divide evenly)."""
    return tuple(np.array_split(np.arange(agents), groups))


@dataclass(frozen=True)
class Plan:
    """References of every agent, derived from the centre paths and the slots.

    The agents form ``len(paths)`` groups of consecutive indices, each a circle of slots
    around its own centre path. With ``swap``, every agent's slot moves in a straight line to
    the opposite slot of its circle as its centre progresses along the path (a stress case:
    everyone crosses the middle).
    """

    paths: tuple[Path, ...]
    agents: int
    radius_m: float
    theta0_rad: float = 0.0
    swap: bool = False
    squeeze: tuple[Squeeze, ...] | None = None  # per group; None: the radius never changes
    #: Agents that have left: the others of each group share its circle, spaced evenly and
    #: turned to stay nearest the slots they had (the left agents' rows are meaningless).
    left: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if not 1 <= len(self.paths) <= self.agents:
            raise SchemeError("need between 1 and N groups")

    def groups(self) -> list[NDArray[np.intp]]:
        """Agent indices of each group."""
        return list(self._groups)

    @cached_property
    def _groups(self) -> tuple[NDArray[np.intp], ...]:
        return groups_of(self.agents, len(self.paths))

    def slot_offsets(self, *, final: bool = False) -> FloatArray:
        """(N, 2) offsets of the slots from their group's centre, at the start (or the end)."""
        return self._slots[1 if final else 0].copy()

    @cached_property
    def _slots(self) -> tuple[FloatArray, FloatArray]:
        return self._offsets(final=False), self._offsets(final=True)

    def without(self, left: frozenset[int]) -> Plan:
        """The plan of the team less the agents ``left``."""
        return replace(self, left=frozenset(left))

    def _offsets(self, *, final: bool) -> FloatArray:
        out = np.zeros((self.agents, 2))
        for group in self.groups():
            stay = np.array([i for i, a in enumerate(group) if a not in self.left], dtype=np.intp)
            if not len(stay):
                continue
            k = np.arange(len(stay))
            if final and self.swap:
                k = (k + len(stay) // 2) % len(stay)
            # the turn that keeps the staying agents nearest their slots in the whole group
            had = 2 * np.pi * stay / len(group) - 2 * np.pi * np.arange(len(stay)) / len(stay)
            turn = float(np.angle(np.mean(np.exp(1j * had)))) if len(stay) < len(group) else 0.0
            theta = self.theta0_rad + turn + 2 * np.pi * k / len(stay)
            out[group[stay]] = self.radius_m * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        return out

    def agent_refs(self, t_s: ArrayLike) -> FloatArray:
        """References (T, N, 4): slot position and velocity per agent."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        start, end = self._slots
        refs = np.zeros((len(t), self.agents, 4))
        for g, (path, members) in enumerate(zip(self.paths, self._groups, strict=True)):
            pos, vel = path.centre(t)
            done, rate = path.progress(t)
            d = end[members] - start[members]
            offset = start[members] + done[:, None, None] * d  # (T, M, 2)
            offset_rate = rate[:, None, None] * d
            if self.squeeze is not None:
                k, k_rate = self.squeeze[g].at(done * path.length_m, rate * path.length_m)
                offset_rate = k_rate[:, None, None] * offset + k[:, None, None] * offset_rate
                offset = k[:, None, None] * offset
            refs[:, members, :2] = pos[:, None] + offset
            refs[:, members, 2:] = vel[:, None] + offset_rate
        return refs

    def origins(self, step: int, dt_s: float) -> FloatArray:
        """(N, 4) origins of the agents' relative coordinates at ``step`` (see
        :func:`protocol.control.origin`): reference positions, zero velocity."""
        return origins_of(self.agent_refs(step * dt_s)[0])

    def anchor(self, step: int, dt_s: float) -> FloatArray:
        """(2,) mean reference position at ``step``: the public point the separation test
        measures positions from (keeps the shared numbers small)."""
        return anchor_of(self.agent_refs(step * dt_s)[0])

    def horizon_refs(self, step: int, dt_s: float, horizon: int) -> FloatArray:
        """Joint references r_step .. r_step+horizon, shape (horizon + 1, 4N)."""
        t = (step + np.arange(horizon + 1)) * dt_s
        return self.agent_refs(t).reshape(horizon + 1, STATE * self.agents)


@dataclass(frozen=True)
class Timeline:
    """A plan's references on the step grid, evaluated once (the per-step lookups of agents
    and servers are slices, not path evaluations).

    Rows are steps 0, 1, ...; a step past the table reads the last row, which is exact: the
    table reaches past the plan's end, and references hold at the goal from there on.
    """

    refs: FloatArray  # (K, N, 4)

    @classmethod
    def of(
        cls, plan: Plan, dt_s: float, steps: int, team: Team | None = None, aside_m: float = 0.0
    ) -> Timeline:
        """The table for steps 0 .. ``steps`` - 1 (and on to the plan's end).

        With ``team``, each leave re-forms the others: :data:`REFORM_DELAY_S` after its
        step their references move to the smaller team's slots over :data:`REFORM_S` (a
        smooth blend of the two layouts), and the leaving agent's moves out sideways, to
        ``aside_m`` from its formation's centre line, over :data:`EXIT_S`, then brakes to a
        stop over :data:`BRAKE_S` and holds there (where it lands), clear of the lane the
        formation flies on. A joining agent's reference is its standby spot until it joins,
        then blends into its slot (over :meth:`Join.approach_s`) while the others make room
        at once, over :data:`REFORM_S`."""
        end = max(p.duration_s for p in plan.paths)
        count = max(steps, int(np.ceil(end / dt_s)) + 2)
        t = np.arange(count, dtype=np.float64) * dt_s
        team = team or Team(plan.agents)
        refs = plan.without(team.standby(0)).agent_refs(t)
        for join in team.joins:
            refs[:, join.agent] = [*join.spot_m, 0.0, 0.0]
        for event in team.events():
            out = team.out(event.step)  # the agents without a slot once it happened
            at_s = event.step * dt_s
            stay = [i for i in range(plan.agents) if i not in out and i != event.agent]
            new = plan.without(out).agent_refs(t)
            # a leaver first moves out of the way
            delay = 0.0 if isinstance(event, Join) else REFORM_DELAY_S
            refs[:, stay] = _blend(refs[:, stay], new[:, stay], t, at_s + delay, REFORM_S)
            if isinstance(event, Join):
                spot = np.broadcast_to(refs[event.step, event.agent], (count, 4))
                slot = new[:, event.agent]
                took = event.approach_s(float(np.linalg.norm(slot[event.step, :2] - spot[0, :2])))
                refs[:, event.agent] = _blend(spot, slot, t, at_s, took)
            else:
                group = next(g for g, members in enumerate(plan.groups()) if event.agent in members)
                centre = plan.paths[group].centre(np.array([at_s]))[0][0]
                tau = t[: count - event.step]
                refs[event.step :, event.agent] = _exit(
                    refs[event.step :, event.agent], centre, aside_m, tau
                )
        return cls(refs)

    def window(self, step: int, count: int) -> FloatArray:
        """References (count, N, 4) at steps ``step`` .. ``step + count - 1``."""
        last = len(self.refs) - 1
        if step + count - 1 <= last:
            return self.refs[step : step + count]
        return self.refs[np.minimum(np.arange(step, step + count), last)]

    def at(self, step: int) -> FloatArray:
        """References (N, 4) at ``step``."""
        row: FloatArray = self.refs[min(step, len(self.refs) - 1)]
        return row

    def origins(self, step: int) -> FloatArray:
        """(N, 4) origins of the agents' relative coordinates at ``step``."""
        return origins_of(self.at(step))


#: After a leave, the others' slots move to the smaller formation's over this long, s,
REFORM_S = 2.5
#: starting this long after it (the leaver is on its way out by then), s.
REFORM_DELAY_S = 1.0
#: A leaver near the front (back) of its circle also moves ahead (back) on its way out, by
#: this fraction of its circle's radius less its offset beside the lane.
EXIT_ALONG = 0.8
#: The leaving agent's reference moves out beside the formation's lane over this long, s,
EXIT_S = 4.0
#: then brakes to a stop over this long, s,
BRAKE_S = 1.5
#: and it lands there over this long, s: out of the team from then on.
LAND_S = 2.0
#: From a leave until the leaver has landed, s.
LEAVE_S = EXIT_S + BRAKE_S + LAND_S
#: A joining agent's way in from its standby spot to its slot takes at least this long, s,
APPROACH_MIN_S = 3.0
#: and this long per metre of it, s/m (peak speed ~1.9 m/s on top of the formation's).
APPROACH_S_PER_M = 1.0


@dataclass(frozen=True)
class Leave:
    """Agent ``agent`` leaves the formation at ``step``: its slot is dropped, and it flies to
    its hold point on shares with the others until it has landed, from step ``landed`` on."""

    agent: int
    step: int
    landed: int

    @classmethod
    def at(cls, agent: int, step: int, dt_s: float) -> Leave:
        """The leave of ``agent`` at ``step``, landed :data:`LEAVE_S` later."""
        return cls(agent, step, step + math.ceil(LEAVE_S / dt_s - 1e-9))


@dataclass(frozen=True)
class Join:
    """Agent ``agent`` joins the formation at ``step``: until then it holds at its standby
    spot ``spot_m``, outside the team (it shares nothing); from then on it is a member and
    flies in to its slot while the others make room."""

    agent: int
    step: int
    spot_m: tuple[float, float]

    @staticmethod
    def approach_s(distance_m: float) -> float:
        """How long the way in from the standby spot takes, s: at least
        :data:`APPROACH_MIN_S`, and :data:`APPROACH_S_PER_M` per metre to the slot."""
        return max(APPROACH_MIN_S, APPROACH_S_PER_M * distance_m)


@dataclass(frozen=True)
class Team:
    """Who is in the team at every step: ``agents`` at the start but those that join later
    (:class:`Join`), each from its join on, less each agent from the step it has landed
    after its :class:`Leave` (public: every node derives it alike)."""

    agents: int
    leaves: tuple[Leave, ...] = ()
    joins: tuple[Join, ...] = ()

    def __post_init__(self) -> None:
        for kind in (self.leaves, self.joins):
            if sorted(kind, key=lambda e: e.step) != list(kind):
                raise SchemeError("a team's leaves and joins go in the order of their steps")

    def members(self, step: int) -> tuple[int, ...]:
        """The agents in the secure loop at ``step``: all but those landed by then and those
        that have not joined yet (looked up per input: the teams are made once)."""
        starts, teams = self._teams
        return teams[max(0, bisect.bisect_right(starts, step) - 1)]

    @cached_property
    def _teams(self) -> tuple[tuple[int, ...], tuple[tuple[int, ...], ...]]:
        """The steps at which the members change (and 0), and the members from each on."""
        starts = tuple(sorted({0, *self.changes()}))
        teams = []
        for step in starts:
            gone = {v.agent for v in self.leaves if v.landed <= step}
            gone |= {j.agent for j in self.joins if j.step > step}
            teams.append(tuple(i for i in range(self.agents) if i not in gone))
        return starts, tuple(teams)

    def standby(self, step: int) -> frozenset[int]:
        """The agents waiting at their standby spots to join at ``step``."""
        return frozenset(j.agent for j in self.joins if j.step > step)

    def out(self, step: int) -> frozenset[int]:
        """The agents without a slot at ``step``: left (landed or not), or not joined yet."""
        return frozenset(v.agent for v in self.leaves if v.step <= step) | self.standby(step)

    def events(self) -> list[Leave | Join]:
        """The leaves and joins in the order of their steps."""
        return sorted([*self.leaves, *self.joins], key=lambda e: e.step)

    def changes(self) -> tuple[int, ...]:
        """The steps at which :meth:`members` changes."""
        return tuple(sorted([v.landed for v in self.leaves] + [j.step for j in self.joins]))


def _blend(
    old: FloatArray, new: FloatArray, t_s: FloatArray, start_s: float, duration_s: float
) -> FloatArray:
    """References (T, ..., 4) going from ``old`` to ``new`` over ``duration_s`` from
    ``start_s`` (:func:`_smoothstep`); the velocities include the blend's own rate."""
    w, w_rate = _smoothstep((t_s - start_s) / duration_s)
    shape = (-1,) + (1,) * (old.ndim - 1)
    w, w_rate = w.reshape(shape), (w_rate / duration_s).reshape(shape)
    out = (1 - w) * old + w * new
    out[..., 2:] += w_rate * (new[..., :2] - old[..., :2])
    return np.asarray(out)


def _smoothstep(s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """From 0 to 1 as ``s`` goes from 0 to 1, with no jump in speed or acceleration at
    either end (6 s^5 - 15 s^4 + 10 s^3, clipped), and its slope in s."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2), 30 * s**2 * (1 - s) ** 2


def _exit(slot: FloatArray, centre: FloatArray, aside_m: float, tau_s: FloatArray) -> FloatArray:
    """A leaving agent's references (T, 4) at ``tau_s`` (0 at the leave) from those of its
    slot, ``slot`` (T, 4): the slot's, moved out sideways (to the agent's side of its
    formation's lane) until it is ``aside_m`` from the line through the formation's
    ``centre`` along the slot's velocity, over :data:`EXIT_S`; then decelerating evenly to a
    stop over :data:`BRAKE_S`, and holding there."""
    p, v = slot[0, :2], slot[0, 2:]
    speed = float(np.linalg.norm(v))
    offset = p - centre
    radius = float(np.linalg.norm(offset))
    if speed > 1e-6:
        ahead = v / speed
        side = np.array([-ahead[1], ahead[0]])
        lateral = float(side @ offset)
        side = side if lateral >= 0 else -side
        lateral = abs(lateral)
        # an agent near the front (back) of its circle also moves ahead (back), off the
        # neighbours it passes on its way out
        along = float(ahead @ offset)
        move = side * max(0.0, aside_m - lateral) + ahead * np.sign(along) * max(
            0.0, EXIT_ALONG * radius - lateral
        )
    else:  # at rest: straight out from the centre
        side = offset / radius if radius > 1e-9 else np.array([1.0, 0.0])
        move = side * max(0.0, aside_m - radius)
    s, s_rate = _smoothstep(tau_s / EXIT_S)
    out = slot.copy()
    out[:, :2] += move * s[:, None]
    out[:, 2:] += move * (s_rate / EXIT_S)[:, None]
    end = int(np.searchsorted(tau_s, EXIT_S - 1e-9))
    if end < len(tau_s):
        p_end, v_end = out[end, :2].copy(), slot[end, 2:].copy()
        brake = np.minimum(tau_s[end:] - tau_s[end], BRAKE_S)[:, None]
        out[end:, :2] = p_end + v_end * (brake - brake**2 / (2 * BRAKE_S))
        out[end:, 2:] = v_end * (1 - brake / BRAKE_S)
    return out


def origins_of(refs: FloatArray) -> FloatArray:
    """Origins (N, 4) from the references (N, 4) of one step."""
    return origin(np.asarray(refs).reshape(-1)).reshape(-1, STATE)


def anchor_of(refs: FloatArray) -> FloatArray:
    """Separation anchor (2,) from the references (N, 4) of one step."""
    return np.asarray(np.asarray(refs)[:, :2].mean(axis=0), dtype=np.float64)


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
    points = np.array(nodes)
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
        alt = dist[u] + np.linalg.norm(points - points[u], axis=1)
        better = ~done & _clear_from(points[u], points, centres, radii) & (alt < dist)
        dist[better], prev[better] = alt[better], u
    if not np.isfinite(dist[1]):
        return None
    order = [1]
    while order[-1] != 0:
        order.append(int(prev[order[-1]]))
    return np.array([nodes[i] for i in reversed(order)])


def _outside(p: FloatArray, centres: list[FloatArray], radii: list[float]) -> bool:
    return all(np.linalg.norm(p - c) >= r for c, r in zip(centres, radii, strict=True))


def _clear_from(
    a: FloatArray, ends: FloatArray, centres: list[FloatArray], radii: list[float]
) -> NDArray[np.bool_]:
    """(K,) whether each segment from ``a`` to ``ends[k]`` stays outside every circle (within
    a hair)."""
    clear = np.ones(len(ends), dtype=bool)
    ab = ends - a
    length2 = np.einsum("kd,kd->k", ab, ab)
    safe_length2 = np.where(length2 == 0, 1.0, length2)
    for c, r in zip(centres, radii, strict=True):
        s = np.where(length2 == 0, 0.0, np.clip((ab @ (c - a)) / safe_length2, 0.0, 1.0))
        closest = a + s[:, None] * ab
        clear &= np.linalg.norm(closest - c, axis=1) >= r * (1 - 1e-9)
    return clear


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
        applied to a *share* of x (servers predict silent agents that way).
        """
        u = np.asarray(self.gain @ np.concatenate([x, refs[1:].reshape(-1)]), dtype=np.float64)
        return np.clip(u, -self.accel_limit_m_s2, self.accel_limit_m_s2) if clip else u

    def predict(self, x: DoubleDouble, refs: FloatArray, steps: int) -> DoubleDouble:
        """State after ``steps`` steps of the unclipped closed loop, as a double-double.

        The loop is affine, ``x' = (A + B G_x) x + B G_r r``, with public coefficients, so it
        is valid on a share of x as on x itself; the product is exact (:func:`affine_dd`),
        so predicted shares stay on one polynomial as the shares they come from do. ``refs``
        are the agent's own references from the current step on, (steps + Np + 1, 4).
        """
        hi, lo = x
        state = self.a.shape[0]
        closed = self.a + self.b @ self.gain[:, :state]
        for k in range(steps):
            offset = self.b @ (self.gain[:, state:] @ refs[k + 1 : k + self.horizon + 1].ravel())
            hi, lo = affine_dd(closed, hi, lo, offset)
        return hi, lo
