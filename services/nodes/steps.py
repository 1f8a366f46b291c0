"""A server's step logic, without I/O: the inputs it holds, when a step is due, the answers.

The server (:mod:`services.nodes.server`) hands :class:`Steps` each agent's parsed input with the
time it arrived, starts a timer when :meth:`Steps.receive` says a step began waiting,
serves the steps :meth:`Steps.close` lets through, and asks :meth:`Steps.answers` for what
to send. Nothing here touches Zenoh, a clock or an event loop (times are passed in), so
this is what the unit tests and the in-process flight (:mod:`services.bench.flight`) drive.

A step is served once every agent's input for it is in, or when the input deadline passes
(``timing.input_wait_s`` after its first input): an agent whose input is missing is then
predicted on its share, from the newest step it sent, through the agents' public fallback
closed loop (affine, so it runs on a share). Every agent means every member of the step's
team (:func:`services.mission.team_of`): an agent that has left and landed is waited for no
more and answered nothing; its state is a public zero that the smaller team's gain does not
read.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT, STATE, Formation, output_shares
from swarmshare.protocol.exact import DoubleDouble, shift_dd
from swarmshare.protocol.messages import Answer, Input
from swarmshare.protocol.mission import Timeline, anchor_of, origins_of
from swarmshare.protocol.separation import (
    Contribution,
    PairShares,
    Separation,
    outside_agents,
    server_outputs,
)
from swarmshare.services.config import Config, formation_of
from swarmshare.services.mission import (
    fallback_of,
    plan_of,
    separation_of,
    team_of,
    timeline_of,
)

FloatArray = NDArray[np.float64]

#: How many steps ahead of the team (:class:`StepWindow`) an agent's input may be; a server
#: refuses later ones. Agents step together: real-time lag is a few steps, a restarted
#: agent resumes at the team's step.
STEP_WINDOW = 64


@dataclass
class AgentInputs:
    """The state shares this server holds of one agent, by step."""

    shares: dict[int, DoubleDouble] = field(default_factory=dict)
    separation: dict[int, Contribution] = field(default_factory=dict)

    def basis_for(self, step: int) -> int | None:
        """The step whose share stands in for ``step``: itself, else the latest earlier."""
        if step in self.shares:
            return step
        earlier = [k for k in self.shares if k < step]
        return max(earlier) if earlier else None

    def forget_before(self, step: int) -> None:
        """Drop shares older than ``step`` except the newest (still needed as a basis)."""
        keep = max(self.shares) if self.shares else None
        for k in [k for k in self.shares if k < step and k != keep]:
            del self.shares[k]
        for k in [k for k in self.separation if k < step]:
            del self.separation[k]


@dataclass
class StepWindow:
    """Which agents' input steps a server takes: none more than :data:`STEP_WINDOW` ahead of
    the team's step, the lower median of the newest step each member of the team has sent
    (an agent that runs ahead, or claims a step far ahead, moves it by nothing; one that has
    left and landed holds it back by nothing)."""

    claimed: list[int]  # per agent, the newest step it sent, taken or not

    @classmethod
    def of(cls, agents: int) -> StepWindow:
        return cls([-1] * agents)

    def team_step(self, members: Sequence[int] | None = None) -> int:
        """The lower median of the newest steps of ``members`` (default: every agent)."""
        claims = sorted(self.claimed if members is None else [self.claimed[i] for i in members])
        return claims[(len(claims) - 1) // 2]

    def admit(self, agent: int, step: int, members: Sequence[int] | None = None) -> bool:
        """Note that ``agent`` sent ``step``; whether to take it."""
        self.claimed[agent] = max(self.claimed[agent], step)
        return step <= self.team_step(members) + STEP_WINDOW


@dataclass(frozen=True)
class Prediction:
    """A silent agent's state share predicted from its ``basis`` step to ``step``, absolute
    (origin added), as a double-double."""

    basis: int
    step: int
    absolute: DoubleDouble


@dataclass(frozen=True)
class Frame:
    """The public numbers of one step: origins (N, 4), relative references
    (Np + D, 4N) for the plan and the separation anchor (2,)."""

    origins: FloatArray
    refs: FloatArray
    anchor_m: FloatArray

    @classmethod
    def at(cls, timeline: Timeline, formation: Formation, step: int) -> Frame:
        """The frame of ``step``."""
        refs = timeline.window(step, formation.horizon + formation.plan_steps)
        origins = origins_of(refs[0])
        relative = refs.reshape(len(refs), -1) - origins.reshape(1, -1)
        return cls(origins, relative, anchor_of(refs[0]))


class Arrival(enum.Enum):
    """What became of one input (:meth:`Steps.receive`)."""

    FAR = "far_step"  #: more than STEP_WINDOW ahead of the team: refused
    OUTSIDE = "input_outside_team"  #: from an agent out of the step's team: refused
    DUPLICATE = "duplicate_input"  #: this agent's input for the step is in already
    LATE = "late_input"  #: the step is served: kept only as a basis for predictions
    STARTED = "started"  #: the step's first input: start its deadline
    WAITING = "waiting"  #: more inputs of the step to come
    COMPLETE = "complete"  #: every agent's input is in: the step is due now


@dataclass
class Steps:
    """One server's inputs and step bookkeeping (see the module docstring).

    ``counters`` receives the server's step counters (refused, duplicate and late inputs,
    steps served with predicted agents); the server passes its own.
    """

    cfg: Config
    counters: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        cfg = self.cfg
        self.agents = cfg.mission.agents
        self.team = team_of(cfg)
        self.formation = formation_of(cfg)
        self.timeline = timeline_of(cfg, plan_of(cfg))
        self.fallback = fallback_of(cfg)
        self.separation: Separation | None = separation_of(cfg)
        self.inputs = {i: AgentInputs() for i in range(self.agents)}
        self.window = StepWindow.of(self.agents)
        self.predicted: dict[int, Prediction] = {}
        self.waiting: dict[int, set[int]] = {}  # step: agents whose input is in
        self.done_step = -1  # newest step served
        self.latest_step = -1  # newest step of an accepted input
        timing = cfg.timing
        #: How long after its first input a step is served without the missing ones. At
        #: speed "max" nothing is due at a wall-clock time: agents are paced by their
        #: controls, so wait long enough to absorb scheduling jitter on a loaded machine.
        self.input_wait_s = (
            timing.input_wait_s if timing.speed is not None else timing.max_wait_s / 2
        )

    def receive(self, agent: int, step: int, got: Input) -> Arrival:
        """Hold ``agent``'s input for ``step``.

        A late input (its step served) is still kept as the basis of the agent's next
        predictions: dropping it would leave the server predicting from ever older shares.
        """
        members = self.team.members(step)
        if not self.window.admit(agent, step, members):
            return self._count(Arrival.FAR)
        if agent not in members:
            return self._count(Arrival.OUTSIDE)
        held = self.inputs[agent]
        self.latest_step = max(self.latest_step, step)
        if step in held.shares:
            return self._count(Arrival.DUPLICATE)
        held.shares[step] = got.state
        if step <= self.done_step:
            return self._count(Arrival.LATE)
        if got.contribution is not None:
            held.separation[step] = got.contribution
        arrived = self.waiting.get(step)
        started = arrived is None
        if arrived is None:
            arrived = self.waiting[step] = set()
        arrived.add(agent)
        if len(arrived) == len(members):
            return Arrival.COMPLETE
        return Arrival.STARTED if started else Arrival.WAITING

    def close(self, step: int) -> bool:
        """Stop waiting for ``step``'s inputs (all are in, or its deadline passed); whether
        it was waiting (so is to be served now, once)."""
        arrived = self.waiting.pop(step, None)
        if arrived is None:
            return False
        if len(arrived) < len(self.team.members(step)):
            self.counters["steps_with_predicted_agents"] += 1
        return True

    def basis(self, step: int) -> list[int] | None:
        """Per agent, the step whose share stands in for ``step`` (-1 for an agent out of
        the step's team); None while some member has sent nothing at all (nothing to
        predict it from)."""
        members = self.team.members(step)
        basis = [self.inputs[i].basis_for(step) if i in members else -1 for i in range(self.agents)]
        return None if any(b is None for b in basis) else [b for b in basis if b is not None]

    def state_share(self, agent: int, step: int, basis: int) -> DoubleDouble:
        """Agent's share for ``step`` relative to that step's origin: received, or predicted
        from its ``basis`` share (for at most ``protocol.prediction_steps``, then held).

        The prediction is affine with public coefficients: the origins and references enter
        the high part once, the low part goes through the linear map alone. It continues
        from the last prediction made from the same basis (the same operations in the same
        order as from the basis itself), so a silent agent costs one step of it per step.
        An agent out of the team (``basis`` -1) is a public zero.
        """
        if basis < 0:
            return np.zeros(STATE), np.zeros(STATE)
        hi, lo = self.inputs[agent].shares[basis]
        target = basis + min(step - basis, self.cfg.protocol.prediction_steps)
        if target == basis:
            return hi, lo
        made = self.predicted.get(agent)
        if made is None or made.basis != basis or made.step > target:
            made = Prediction(basis, basis, shift_dd(hi, lo, self.timeline.origins(basis)[agent]))
        if made.step < target:
            ahead = target - made.step
            refs = self.timeline.window(made.step, ahead + self.formation.horizon + 1)[:, agent]
            made = Prediction(basis, target, self.fallback.predict(made.absolute, refs, ahead))
            self.predicted[agent] = made
        return shift_dd(*made.absolute, -self.timeline.origins(step)[agent])

    def answers(
        self,
        step: int,
        basis: Sequence[int],
        gain: FloatArray | DoubleDouble,
        mask: DoubleDouble | None,
    ) -> list[Answer]:
        """Every agent's answer for ``step`` from the inputs ``basis`` names
        (:meth:`basis`): the separation test takes only the agents whose input for this very
        step is in."""
        states = [self.state_share(i, step, b) for i, b in enumerate(basis)]
        fresh = {
            i: held.separation[step]
            for i, held in self.inputs.items()
            if basis[i] == step and step in held.separation
        }
        frame = Frame.at(self.timeline, self.formation, step)
        return step_outputs(
            self.cfg,
            frame,
            gain,
            states,
            basis,
            mask=mask,
            separation=self.separation,
            contributions=fresh,
        )

    def served(self, step: int) -> None:
        """``step`` was served: later inputs of it are late; old shares are forgotten."""
        self.done_step = max(self.done_step, step)
        for held in self.inputs.values():
            held.forget_before(step - 2)

    def _count(self, arrival: Arrival) -> Arrival:
        self.counters[arrival.value] += 1
        return arrival


def step_outputs(
    cfg: Config,
    frame: Frame,
    gain: FloatArray | DoubleDouble,
    states: Sequence[DoubleDouble],
    basis: Sequence[int],
    *,
    mask: DoubleDouble | None,
    separation: Separation | None,
    contributions: Mapping[int, Contribution],
) -> list[Answer]:
    """One server's answer to every agent at ``step`` (pure: shares in, shares out).

    Parameters
    ----------
    gain:
        This server's share of G, a double-double (or the public G).
    states:
        Per agent, this server's double-double share of its state relative to the step's
        origin (received, or predicted from ``basis``).
    mask:
        This server's share of a degree-2t zero sharing (``model`` privacy), or None.
    separation:
        The separation test's parameters, or None when it is off.
    contributions:
        Separation contributions of the agents whose shares for this very step arrived:
        only they take part (a predicted position is a guess). Each agent's answer says which
        partners its outputs are about (those whose contributions covered it), and every
        answer which agents covered everybody.
    """
    n = cfg.mission.agents
    joint = (np.concatenate([p[0] for p in states]), np.concatenate([p[1] for p in states]))
    u_hi, u_lo = output_shares(gain, joint, frame.refs, zero_mask=mask)
    # the plan's rows are [u_0 of agents 0..N-1; u_1 ...]: agent i gets (D, 2)
    u_hi, u_lo = u_hi.reshape(-1, n, INPUT), u_lo.reshape(-1, n, INPUT)
    plans = [(u_hi[:, i].ravel(), u_lo[:, i].ravel()) for i in range(n)]
    steps = tuple(int(b) for b in basis)
    if separation is None:
        return [Answer(plan, steps) for plan in plans]
    stacked = (np.stack([p[0] for p in states]), np.stack([p[1] for p in states]))
    outputs = server_outputs(separation, stacked, frame.origins, contributions, frame.anchor_m)
    outside = outside_agents(separation, contributions)
    nothing = PairShares.empty(n, separation.taus)
    return [Answer(plan, steps, outputs.get(i, nothing), outside) for i, plan in enumerate(plans)]
