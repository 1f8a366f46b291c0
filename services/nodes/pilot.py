"""One agent's decisions, without I/O: what it shares each step, what it makes of the
servers' answers, and what it flies.

:class:`services.nodes.agent.Agent` wraps a pilot with Zenoh and a vehicle; the in-process flight
simulator (:mod:`services.bench.flight`) drives the same pilots directly, so both fly the same code.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT
from swarmshare.protocol.decoding import EXACT, decode_output
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import share_dd
from swarmshare.protocol.messages import Answer, Input
from swarmshare.protocol.mission import anchor_of, origins_of
from swarmshare.protocol.rng import ChaChaGaussian, GaussianSource
from swarmshare.protocol.separation import (
    OUTSIDE_FRACTION,
    Contribution,
    Reading,
    contribution,
    quorum,
    read,
)
from swarmshare.protocol.sharing import Decoded
from swarmshare.services.config import Config, formation_of
from swarmshare.services.mission import (
    fallback_of,
    plan_of,
    separation_of,
    start_state,
    team_of,
    timeline_of,
)
from swarmshare.services.nodes.records import LANDED, STANDBY, StepRecord
from swarmshare.services.vehicles.safety import Filtered, safety_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Decision:
    """What the agent flies at one step and why."""

    u: FloatArray
    secure: FloatArray | None
    basis: tuple[int, ...] | None
    wrong: tuple[int, ...]
    shares: int
    reading: Reading | None = None
    bearings: FloatArray | None = None  # (N, 2) what the safety filter obeys: read or held
    ahead: int = 0  # the answers are for this many steps back: ``secure`` is their plan's
    #: Why no secure control flies (None when one does): no answers, or why they did not
    #: decode (e.g. no redundancy to check them, shares inconsistent beyond correction).
    why: str | None = None
    #: Servers whose shares were left out with nobody named: the inconsistency was too near
    #: the tolerance to tell who was off (a liar probing the check's edge shows up here).
    unnamed: tuple[int, ...] = ()

    @property
    def held(self) -> bool:
        """The bearings obeyed are the last ones read, the test being unreadable."""
        return self.reading is None and self.bearings is not None


@dataclass
class Wind:
    """The agent's estimate of the acceleration it feels beyond its command (wind, a
    mis-trimmed vehicle), from its own states only: nothing about it is sent.

    After each step the velocity's change less the command's is what the air added over that
    interval; the next interval is assumed to bring the same (gusts change over seconds, the
    interval is 0.1 s). Steps that ended on the speed limit say nothing (the vehicle scaled
    its velocity back), nor do gaps; the estimate is bounded by half the acceleration limit, so
    compensating never takes more than half the vehicle's authority.
    """

    dt_s: float
    accel_limit_m_s2: float
    speed_limit_m_s: float
    estimate: FloatArray = field(default_factory=lambda: np.zeros(INPUT))
    last: tuple[int, FloatArray, FloatArray] | None = None  # step, state, command

    def update(self, step: int, x: FloatArray) -> FloatArray:
        """The estimate for ``step``, whose state ``x`` the vehicle just reported."""
        if self.last is not None and self.last[0] == step - 1:
            _, before, command = self.last
            limited = np.linalg.norm(x[2:]) >= self.speed_limit_m_s * (1.0 - 1e-6)
            if not limited:
                felt = (x[2:] - before[2:]) / self.dt_s - command
                bound = 0.5 * self.accel_limit_m_s2
                self.estimate = np.clip(felt, -bound, bound)
        return self.estimate

    def flown(self, step: int, x: FloatArray, command: FloatArray) -> None:
        """Note the command flown from ``x`` at ``step``."""
        self.last = (step, np.array(x, dtype=np.float64), np.array(command, dtype=np.float64))


class Pilot:
    """Agent ``index``'s sharing, decoding and safety decisions."""

    def __init__(self, cfg: Config, index: int, rng: GaussianSource | None = None) -> None:
        self.cfg = cfg
        self.i = index
        self.formation = formation_of(cfg)
        self.plan = plan_of(cfg)
        self.team = team_of(cfg)
        self.timeline = timeline_of(cfg, self.plan)
        self.fallback = fallback_of(cfg)
        self.safety = safety_of(cfg)
        self.separation = separation_of(cfg)
        #: The widest radius an agent asks while it keeps to the speed limit: every agent
        #: works it out alike from the public limits, so they agree on the pairs to test.
        self.reach_m = self.safety.widest_radius(
            cfg.control.alert_radius_m, cfg.control.min_separation_m
        )
        #: The most a prediction can move off its reference's in a step within the limits.
        self.drift_m = self.safety.drift_per_step(max(cfg.control.lookahead_s))
        self.scheme = cfg.protocol.scheme()
        self.rng = rng or ChaChaGaussian(os.urandom(32))
        self.degree = cfg.protocol.threshold * (2 if cfg.protocol.privacy == "model" else 1)
        # what the output check tolerates: a public gain makes them exact, a shared one rounded
        self.alerts = np.zeros(cfg.mission.agents, dtype=bool)  # last step's, = next grants
        self.wrong_servers: set[int] = set()
        self.last_bearings = np.zeros((cfg.mission.agents, 2))  # last read, held when unread
        #: As the last separation reading said: who covered everybody, who alerted this agent.
        self.others_outside = np.zeros(cfg.mission.agents, dtype=bool)
        self.last_alerts = np.zeros(cfg.mission.agents, dtype=bool)
        self.read_step: int | None = None  # the step of the last reading (or the first flown)
        #: Why the last contribution covered everybody (fast, outside), or None.
        self.everybody_why: str | None = None
        self.sent: dict[int, FloatArray] = {}  # the states shared, for the plans' corrections
        control = cfg.control
        self.wind = (
            Wind(cfg.mission.dt_s, control.accel_limit_m_s2, control.speed_limit_m_s)
            if control.wind_compensation
            else None
        )

    def member(self, step: int) -> bool:
        """This agent is in the team at ``step`` (it shares and is answered)."""
        return self.i in self.team.members(step)

    def landed(self, step: int) -> bool:
        """This agent has left the team and landed by ``step``: it shares nothing more."""
        return not self.member(step) and self.i not in self.team.standby(step)

    def on_ground(self) -> Decision:
        """A step after landing: nothing flown, nothing shared."""
        return Decision(np.zeros(INPUT), None, None, (), 0, why=LANDED)

    def standing_by(self, step: int, x: FloatArray) -> Decision:
        """A step before joining: the local controller holds the agent at its spot (its
        reference), nothing shared."""
        return Decision(
            self.fallback.control(x, self.own_refs(step)), None, None, (), 0, why=STANDBY
        )

    def initial_state(self) -> FloatArray:
        """Where this agent starts (:func:`services.mission.start_state`)."""
        return start_state(self.cfg, self.i, self.plan)

    def own_refs(self, step: int) -> FloatArray:
        """This agent's references over the horizon from ``step``, (Np + 1, 4)."""
        return self.timeline.window(step, self.formation.horizon + 1)[:, self.i, :]

    def link_up(self, t_s: float) -> bool:
        """False inside the scenario's communication-failure window."""
        window = self.cfg.mission.failure_window_s
        return window is None or not window[0] <= t_s < window[1]

    def inputs(self, step: int, x: FloatArray) -> list[Input]:
        """Per server, this agent's input for ``step``: its state shares relative to the
        step's origin (double-double), and its separation contribution."""
        self.sent[step] = np.array(x, dtype=np.float64)
        for old in [k for k in self.sent if k <= step - self.formation.plan_steps]:
            del self.sent[old]
        refs = self.timeline.at(step)
        relative = x - origins_of(refs)[self.i]
        hi, lo = share_dd(relative, self.scheme, self.rng, sigma=self.cfg.protocol.state_sigma)
        if self.separation is None:
            return [Input(words) for words in np.stack([hi, lo], axis=1)]
        sep = self.separation
        radius = self.safety.alert_radius(x, sep.alert_radius_m, self.cfg.control.min_separation_m)
        covers = self.covers(step, x, refs, radius)
        parts = contribution(
            sep, self.i, x, anchor_of(refs), self.alerts, covers, self.scheme, self.rng, radius
        )
        words = zip(np.stack([hi, lo], axis=1), np.stack(parts, axis=1), strict=True)
        return [Input(state, Contribution(c, covers)) for state, c in words]

    def covers(self, step: int, x: FloatArray, refs: FloatArray, radius_m: float) -> BoolArray:
        """The partners this agent's contribution at ``step`` is about: those whose references
        are near its own (:meth:`protocol.separation.Separation.nearby`, out to what a
        partner can have drifted since the last reading, or since the first step shared:
        the team starts on its slots), and those it was alerted about and that covered
        everybody as that reading said; everybody while it is outside its promise
        (:meth:`~protocol.separation.Separation.outside`) or needs a radius wider than the
        widest."""
        sep = self.separation
        assert sep is not None
        anchor = anchor_of(refs)
        if self.read_step is None:
            self.read_step = step
        if radius_m > self.reach_m:
            self.everybody_why = "fast"
        elif sep.outside(x, refs[self.i], anchor):
            self.everybody_why = "outside"
        else:
            self.everybody_why = None
        if self.everybody_why is not None:
            out = np.ones(sep.agents, dtype=bool)
        else:
            # a reading of the last step is the news this step is meant to have (the margin
            # past OUTSIDE_FRACTION covers it); older news leaves more room to drift
            late = max(0, step - self.read_step - 1)
            drift = OUTSIDE_FRACTION * sep.bound_m + late * self.drift_m
            near = sep.nearby(refs, anchor, self.reach_m, drift)[self.i]
            out = near | self.last_alerts | self.others_outside
        out[self.i] = False
        return out

    def offline(self, step: int, x: FloatArray) -> Decision:
        """The local fallback (no answer from the servers); separation is unknown, so the
        last bearings are held (:meth:`obeyed`)."""
        self.alerts[:] = False
        u = self.fallback.control(x, self.own_refs(step))
        return Decision(u, None, None, (), 0, bearings=self.obeyed(None), why="no answers")

    def obeyed(self, reading: Reading | None) -> FloatArray | None:
        """The bearings to obey this step: the reading's, or without one (too few answers,
        a link cut) the last ones read, until the test is read again. Stale, they still keep
        the agent from closing in on the partners it was alerted about, where the
        alternative is no separation constraint at all."""
        if self.separation is None:
            return None
        if reading is not None:
            self.last_bearings = reading.bearings
            return reading.bearings
        return self.last_bearings if self.last_bearings.any() else None

    def decide(
        self, step: int, x: FloatArray, answers: Mapping[int, Mapping[int, Answer]]
    ) -> Decision:
        """The secure control from the freshest step whose answers decode: this step's, or
        (answers that came late) one of the last D - 1 steps', whose plan then gives the
        input for this step, flown with a local :meth:`correction`. The separation reading
        comes from the same group of answers; the fallback flies if nothing decodes.

        ``answers`` maps a step to the servers' answers for it. A group is the largest set of
        one step's answers with the same basis, computed from this agent's own shares of
        that step. Servers once found sending wrong shares are left out from then on, so
        each new error meets the decoder's full correction budget.
        """
        tried: tuple[int, tuple[int, ...], list[int], str] | None = None
        for since in range(step, step - self.formation.plan_steps, -1):
            group = self.group(since, answers.get(since, {}))
            if group is None or since not in self.sent:
                continue
            basis, servers = group
            decoded = self.decode({p: answers[since][p] for p in servers})
            if isinstance(decoded, str):
                # the largest group that failed says best why nothing decoded
                if tried is None or len(servers) > len(tried[2]):
                    tried = (since, basis, servers, decoded)
            else:
                reading = self.read_separation(since, {p: answers[since][p] for p in servers})
                self.wrong_servers.update(decoded.wrong)
                ahead = step - since
                planned = decoded.value[INPUT * ahead : INPUT * (ahead + 1)]
                return Decision(
                    planned + self.correction(since, decoded.value[: INPUT * ahead], x),
                    planned,
                    basis,
                    decoded.wrong,
                    len(servers),
                    reading,
                    self.obeyed(reading),
                    ahead,
                    unnamed=tuple(sorted(set(servers) - set(decoded.used) - set(decoded.wrong))),
                )
        if tried is None:
            return self.offline(step, x)
        since, basis, servers, why = tried
        reading = self.read_separation(since, {p: answers[since][p] for p in servers})
        u = self.fallback.control(x, self.own_refs(step))
        return Decision(u, None, basis, (), len(servers), reading, self.obeyed(reading), why=why)

    def correction(self, since: int, inputs: FloatArray, x: FloatArray) -> FloatArray:
        """Local feedback on how far the agent is from where the plan of ``since`` put it.

        The plan's later inputs are for the state the model predicts under the plan's own
        earlier ``inputs``; wind and the steps flown otherwise move the agent off it. Its own
        part of that prediction is its own: its state when it shared, its own dynamics and
        inputs. The fallback's state gain closes the loop on the difference at once, where
        the plan alone would correct it only in the next answer, steps later.
        """
        fb = self.fallback
        predicted = self.sent[since]
        for u in inputs.reshape(-1, INPUT):
            predicted = fb.a @ predicted + fb.b @ u
        return np.asarray(fb.gain[:, : fb.a.shape[0]] @ (x - predicted), dtype=np.float64)

    def group(
        self, since: int, answers: Mapping[int, Answer]
    ) -> tuple[tuple[int, ...], list[int]] | None:
        """The largest group of ``since``'s answers that agree on the basis and were computed
        from this agent's own shares of ``since`` (None if there is none)."""
        groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for server, answer in answers.items():
            # Once caught, a server is not heard again; and an answer computed from a
            # prediction of this agent's own state (its shares came too late) is a control
            # for where the servers guessed it is, not for where it is.
            if server not in self.wrong_servers and answer.basis[self.i] == since:
                groups[answer.basis].append(server)
        if not groups:
            return None
        return max(groups.items(), key=lambda kv: (len(kv[1]), kv[0]))

    def decode(self, answers: Mapping[int, Answer]) -> Decoded | str:
        """The plan (D inputs) from one group's control shares, checked; or why not.

        Only a group with a share to spare is decoded (:func:`protocol.decoding.decode`), so
        a single wrong share can never pass for a control.
        """
        try:
            return decode_output(
                {p: a.u for p, a in answers.items()},
                self.scheme,
                degree=self.degree,
                bound=EXACT,
            )
        except ReconstructionError as error:
            return error.reason

    def read_separation(self, since: int, answers: Mapping[int, Answer]) -> Reading | None:
        """Alerts and bearings from ``since``'s answers, or None (and no alerts) without
        enough shares about the same partners."""
        sep = self.separation
        granted = self.alerts.copy()
        self.alerts[:] = False
        if sep is None:
            return None
        # Which partners the test covers is decided by the most servers: one server's
        # dissenting scope can neither switch the test off nor change it. A dissenter is
        # left out, not named: an honest server that missed a partner's late input dissents
        # too.
        by_scope: dict[bytes, list[int]] = defaultdict(list)
        for p, a in answers.items():
            if a.pairs is not None:
                by_scope[np.asarray(a.pairs.partners, dtype=bool).tobytes()].append(p)
        if not by_scope:
            return None
        _, servers = max(by_scope.items(), key=lambda kv: (len(kv[1]), kv[0]))
        if len(servers) < quorum(self.scheme):
            return None
        try:
            reading = read(
                sep,
                self.i,
                {p: pairs for p in servers if (pairs := answers[p].pairs) is not None},
                granted,
                self.scheme,
            )
        except (ReconstructionError, SchemeError):
            return None
        self.alerts[:] = reading.alerts
        self.last_alerts = reading.alerts.copy()
        self.wrong_servers.update(reading.wrong)
        # who covered everybody: any one server's word adds a partner to cover (never drops one)
        self.others_outside = np.zeros(sep.agents, dtype=bool)
        for p in servers:
            if (outside := answers[p].outside) is not None:
                self.others_outside |= outside
        self.read_step = since
        return reading

    def safe(self, step: int, x: FloatArray, decision: Decision) -> Filtered:
        """The command to fly at ``step``: the safety filter's acceleration for the decided
        control and bearings, less the wind felt (with :attr:`wind` on)."""
        bearings = None
        if decision.bearings is not None:
            rows = decision.bearings
            bearings = rows[np.linalg.norm(rows, axis=1) > 0]
        if self.wind is None:
            return self.safety.filter(x, decision.u, bearings)
        filtered = self.safety.filter(x, decision.u, bearings, self.wind.update(step, x))
        self.wind.flown(step, x, filtered.accel_m_s2)
        return filtered


def record(
    step: int,
    t_s: float,
    x: FloatArray,
    u: FloatArray,
    d: Decision,
    latency_ms: float,
    up: bool,
    safety: str,
) -> StepRecord:
    """What the agent flew at ``step`` from true state ``x`` (acceleration ``u``) and why."""
    reading = d.reading
    return StepRecord(
        step=step,
        t_s=t_s,
        x=np.array(x, dtype=np.float64),
        u=np.array(u, dtype=np.float64),
        secure=None if d.secure is None else np.array(d.secure, dtype=np.float64),
        basis=d.basis,
        wrong=tuple(d.wrong),
        left_out=tuple(d.unnamed),
        shares=d.shares,
        alerts=() if reading is None else _rows(reading.alerts),
        bearings=() if reading is None else _rows(np.linalg.norm(reading.bearings, axis=1) > 0),
        separation_read=reading is not None,
        held_bearings=_rows(np.linalg.norm(d.bearings, axis=1) > 0)
        if d.held and d.bearings is not None
        else (),
        ahead=d.ahead,
        why=d.why,
        latency_ms=latency_ms,
        link_up=up,
        safety=safety,
    )


def _rows(mask: NDArray[np.bool_]) -> tuple[int, ...]:
    return tuple(int(k) for k in np.flatnonzero(mask))
