"""What a pilot flies from the servers' answers: this step's, or a late answer's plan."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.control import INPUT, agent_dynamics, stack_inputs
from swarmshare.protocol.decoding import CLEAR_LIAR, EXACT, consistent
from swarmshare.protocol.messages import Answer, Input
from swarmshare.protocol.mission import anchor_of
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.separation import PairShares, Separation
from swarmshare.protocol.wire import Payload, decode_payload, encode_payload
from swarmshare.services.config import Config, load_config
from swarmshare.services.mission import public_gain
from swarmshare.services.nodes.pilot import Decision, Pilot, record
from swarmshare.services.nodes.steps import Frame, step_outputs

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
STEP = 40  # the step being flown


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(PAPER, {"protocol.privacy": "state", "control.separation": False})


def _states(cfg: Config, step: int) -> np.ndarray:
    """Every agent's state at ``step``: its reference slot, a little off, moving."""
    pilots = [Pilot(cfg, i, SeededGaussian(i)) for i in range(cfg.mission.agents)]
    gen = np.random.default_rng(step)
    states = np.stack([p.timeline.at(step)[p.i] for p in pilots])
    return np.asarray(states + gen.normal(0.0, 0.2, (6, 4)))


def _answers(cfg: Config, step: int, basis: list[int] | None = None) -> dict[int, Answer]:
    """Every server's answer to agent 0 for ``step``, computed from the states of ``step``."""
    pilots = [Pilot(cfg, i, SeededGaussian(100 + i)) for i in range(cfg.mission.agents)]
    x = _states(cfg, step)
    sent = [p.inputs(step, x[p.i]) for p in pilots]
    frame = Frame.at(pilots[0].timeline, pilots[0].formation, step)
    out = {}
    for j in range(cfg.protocol.servers):
        answers = step_outputs(
            cfg,
            frame,
            public_gain(cfg),
            [s[j].state for s in sent],
            basis or [step] * cfg.mission.agents,
            mask=None,
            separation=None,
            contributions={},
        )
        out[j] = _received(cfg, None, answers[0])
    return out


def _received(cfg: Config, sep: Separation | None, answer: Answer) -> Answer:
    """An answer as the agent reads it off the wire."""
    payload = decode_payload(encode_payload(Payload(arrays=answer.arrays())))
    plan = cfg.control.plan_steps
    return Answer.parse(payload, agents=cfg.mission.agents, plan_steps=plan, separation=sep)


def _pilot(cfg: Config, shared: range) -> Pilot:
    """Agent 0's pilot, having shared its states of the steps ``shared``."""
    pilot = Pilot(cfg, 0, SeededGaussian(7))
    for step in shared:
        pilot.inputs(step, _states(cfg, step)[0])
    return pilot


def _plan_input(cfg: Config, step: int, ahead: int) -> np.ndarray:
    """The plaintext plan's input ``ahead`` steps after ``step``, for agent 0."""
    pilot = Pilot(cfg, 0)
    length = pilot.formation.horizon + pilot.formation.plan_steps
    refs = pilot.timeline.window(step, length).reshape(length, -1)
    plan = public_gain(cfg) @ stack_inputs(_states(cfg, step).reshape(-1), refs)
    row = INPUT * ahead * cfg.mission.agents
    return plan[row : row + INPUT]


def test_an_answer_in_time_flies_its_first_input(cfg: Config) -> None:
    pilot = _pilot(cfg, range(STEP - 1, STEP + 1))
    answers = {STEP: _answers(cfg, STEP), STEP - 1: _answers(cfg, STEP - 1)}
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], answers)
    assert decision.ahead == 0 and decision.secure is not None
    np.testing.assert_allclose(decision.secure, _plan_input(cfg, STEP, 0), rtol=1e-9, atol=1e-12)
    assert np.array_equal(decision.u, decision.secure)  # no correction for the state it shared


@pytest.mark.parametrize("late", [1, 2, 3])
def test_a_late_answer_flies_its_plan_for_the_step_at_hand(cfg: Config, late: int) -> None:
    since = STEP - late
    pilot = _pilot(cfg, range(since, STEP + 1))
    x = _states(cfg, STEP)[0]
    decision = pilot.decide(STEP, x, {since: _answers(cfg, since)})
    assert decision.ahead == late and decision.basis == (since,) * 6
    assert decision.secure is not None
    want = _plan_input(cfg, since, late)
    np.testing.assert_allclose(decision.secure, want, rtol=1e-9, atol=1e-12)
    # the plan's later inputs differ from its first: flying the first would be wrong
    assert np.linalg.norm(want - _plan_input(cfg, since, 0)) > 1e-3
    # flown: the plan's input plus the fallback's feedback on the agent's distance from
    # where the plan's earlier inputs would have put it
    a, b = agent_dynamics(cfg.mission.dt_s)
    predicted = _states(cfg, since)[0]
    for ahead in range(late):
        predicted = a @ predicted + b @ _plan_input(cfg, since, ahead)
    gain = pilot.fallback.gain[:, :4]
    np.testing.assert_allclose(decision.u - decision.secure, gain @ (x - predicted), atol=1e-9)
    assert np.linalg.norm(x - predicted) > 0.05  # this test's states are off the plan


def test_a_late_answer_without_the_state_it_was_computed_from_is_not_flown(cfg: Config) -> None:
    pilot = _pilot(cfg, range(STEP, STEP + 1))  # as after a restart: step - 1 not shared
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {STEP - 1: _answers(cfg, STEP - 1)})
    assert decision.secure is None


def test_an_answer_older_than_the_plan_is_not_flown(cfg: Config) -> None:
    since = STEP - cfg.control.plan_steps
    pilot = _pilot(cfg, range(since, STEP + 1))
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {since: _answers(cfg, since)})
    assert decision.secure is None and decision.basis is None


def test_a_plan_from_a_guess_of_the_agents_own_state_is_not_flown(cfg: Config) -> None:
    """Servers that predicted agent 0 (its shares came too late) answer for a state it may
    not be in; the older answer computed from its own shares wins."""
    pilot = _pilot(cfg, range(STEP - 3, STEP + 1))
    guessed = [STEP - 3] + [STEP - 1] * 5
    answers = {STEP - 1: _answers(cfg, STEP - 1, guessed), STEP - 2: _answers(cfg, STEP - 2)}
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], answers)
    assert decision.ahead == 2 and decision.basis == (STEP - 2,) * 6


def test_exactly_degree_plus_one_answers_fly_the_fallback_and_say_why(cfg: Config) -> None:
    """t + 1 = 5 answers (state privacy) decode, but nothing checks them: one share off by
    1e6 would be flown as a control of ~3e5 m/s^2. The agent flies the fallback instead."""
    pilot = _pilot(cfg, range(STEP, STEP + 1))
    answers = _answers(cfg, STEP)
    few = {j: answers[j] for j in range(cfg.protocol.threshold + 1)}
    few[0].u[0][0] += 1e6
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {STEP: few})
    assert decision.secure is None
    assert decision.why == "no redundancy to check the shares"
    assert np.all(np.abs(decision.u) < 10.0)


def test_one_share_to_spare_decodes_and_names_nobody(cfg: Config) -> None:
    pilot = _pilot(cfg, range(STEP, STEP + 1))
    answers = _answers(cfg, STEP)
    spare = {j: answers[j] for j in range(cfg.protocol.threshold + 2)}
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {STEP: spare})
    assert decision.secure is not None and decision.why is None and decision.wrong == ()
    np.testing.assert_allclose(decision.secure, _plan_input(cfg, STEP, 0), rtol=1e-9, atol=1e-12)


def test_a_just_detectable_offset_is_named(cfg: Config) -> None:
    """A server adds 1e-8 of its share's size to one element: far below float64 tolerances
    of old, far above the exact check's. It is corrected and named."""
    pilot = _pilot(cfg, range(STEP, STEP + 1))
    answers = _answers(cfg, STEP)
    answers[6].u[0][1] += 1e-8 * abs(answers[6].u[0][1])
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {STEP: answers})
    assert decision.wrong == (6,) and 6 in pilot.wrong_servers
    assert decision.secure is not None
    np.testing.assert_allclose(decision.secure, _plan_input(cfg, STEP, 0), rtol=1e-9, atol=1e-12)


def test_a_share_left_out_too_near_the_tolerance_to_name_anyone_is_reported(
    cfg: Config,
) -> None:
    """Two servers probe the check's edge: 6 is clearly off, 7 sits between an eighth of
    the tolerance and the tolerance. The value is decoded without 6, but the rest hold
    only to the tolerance, so nobody is named (it could be pinned on an honest sender);
    the decision says whose share was left out, and the step record carries it."""
    pilot = _pilot(cfg, range(STEP, STEP + 1))
    answers = _answers(cfg, STEP)
    answers[6].u[0][1] += 1e-8 * abs(answers[6].u[0][1])
    parties = tuple(p for p in sorted(answers) if p != 6)
    hi = np.stack([answers[p].u[0] for p in parties])
    lo = np.stack([answers[p].u[1] for p in parties])
    at = parties.index(7)

    def holds(offset: float, bound: float) -> bool:
        moved = lo.copy()  # the low word: an offset far below the share's own ulp
        moved[at, 1] += offset
        return consistent(hi, moved, pilot.scheme, parties, pilot.degree, bound)

    low, high = 0.0, 1e-6 * abs(hi[at, 1])  # holds at EXACT / 8 at low, fails EXACT at high
    for _ in range(200):
        mid = (low + high) / 2
        low, high = (mid, high) if holds(mid, EXACT) else (low, mid)
    offset = low * 0.99
    assert holds(offset, EXACT) and not holds(offset, EXACT / CLEAR_LIAR)
    answers[7].u[1][1] += offset
    decision = pilot.decide(STEP, _states(cfg, STEP)[0], {STEP: answers})
    assert decision.secure is not None and decision.wrong == () and decision.unnamed == (6,)
    assert pilot.wrong_servers == set()
    rec = record(STEP, 0.0, np.zeros(4), decision.u, decision, 1.0, True, "secure")
    assert rec.left_out == (6,)


def _separation_answers(cfg: Config, step: int, states: np.ndarray) -> dict[int, Answer]:
    """Every server's answer to agent 0 with the separation test on (state privacy)."""
    pilots = [Pilot(cfg, i, SeededGaussian(200 + i)) for i in range(cfg.mission.agents)]
    sent = [p.inputs(step, states[p.i]) for p in pilots]
    frame = Frame.at(pilots[0].timeline, pilots[0].formation, step)
    sep = pilots[0].separation
    out = {}
    for j in range(cfg.protocol.servers):
        contributions = {
            i: Input.parse(
                Payload(arrays=s[j].arrays()),
                sep,
                agent=i,
                step=step,
                mission_steps=cfg.mission.steps,
            ).contribution
            for i, s in enumerate(sent)
        }
        answers = step_outputs(
            cfg,
            frame,
            public_gain(cfg),
            [s[j].state for s in sent],
            [step] * cfg.mission.agents,
            mask=None,
            separation=sep,
            contributions={i: c for i, c in contributions.items() if c is not None},
        )
        out[j] = _received(cfg, sep, answers[0])
    return out


def test_one_dissenting_scope_cannot_switch_the_test_off_and_is_left_out() -> None:
    """Agent 1 is 0.85 m from agent 0 (alert radius 1.5 m). One server claims agent 1 did
    not cover agent 0 (its outputs about the others only, a ``sep_valid`` unlike the
    others'): the majority's scope stands and the alert is raised. That server is left out
    but not named: an honest server that missed agent 1's input in time says the same."""
    cfg = load_config(PAPER, {"protocol.privacy": "state"})
    states = _states(cfg, STEP)
    states[1, :2] = states[0, :2] + np.array([0.85, 0.0])
    states[1, 2:] = states[0, 2:]
    answers = _separation_answers(cfg, STEP, states)
    lying = answers[5]
    assert lying.pairs is not None
    p = lying.pairs
    partners = p.partners.copy()
    row = int(np.count_nonzero(partners[:1]))  # agent 1's row among the partners
    partners[1] = False
    keep = np.arange(len(p.m)) != row
    answers[5] = Answer(
        lying.u,
        lying.basis,
        PairShares(p.m[keep], p.m_lo[keep], p.bearing[keep], p.bearing_lo[keep], partners),
        lying.outside,
    )
    pilot = Pilot(cfg, 0, SeededGaussian(7))
    pilot.inputs(STEP, states[0])
    reading = pilot.read_separation(STEP, answers)
    assert reading is not None and bool(reading.alerts[1])
    assert 5 not in reading.wrong and not pilot.wrong_servers
    # with the dissenter alone the majority still reads the test; with exactly 2t + 1
    # agreeing answers there is no share to spare, and nothing is read
    few = {j: answers[j] for j in range(2 * cfg.protocol.threshold + 1)}
    assert Pilot(cfg, 0, SeededGaussian(8)).read_separation(STEP, few) is None


def test_an_agent_covers_the_partners_that_can_meet_it() -> None:
    """On its reference: the partners whose references come near its own (out to what a
    partner can have drifted since the last reading), and those it was alerted about and
    that covered everybody as that reading said (held while readings fail); everybody off
    its reference, or asking a radius wider than the speed limit needs."""
    cfg = load_config(PAPER, {"protocol.privacy": "state", "mission.formation_radius_m": 8.0})
    pilot = Pilot(cfg, 0, SeededGaussian(1))
    sep = pilot.separation
    assert sep is not None
    refs = pilot.timeline.at(STEP)
    x = refs[0].copy()
    near = sep.nearby(refs, anchor_of(refs), pilot.reach_m)[0]
    assert near.any() and not near.all()  # the neighbours only, at 8 m
    everybody = np.arange(cfg.mission.agents) != 0

    def covers(state: np.ndarray = x, radius: float = 1.5, step: int = STEP) -> np.ndarray:
        return pilot.covers(step, state, refs, radius)

    assert np.array_equal(covers(), near)  # the first step: the team starts on its slots
    pilot.last_alerts[3] = True
    pilot.others_outside[2] = True
    assert np.array_equal(np.flatnonzero(covers()), sorted({*np.flatnonzero(near), 2, 3}))
    assert np.array_equal(covers(x + np.array([0.0, 0.6, 0.0, 0.0])), everybody)
    assert np.array_equal(covers(radius=pilot.reach_m + 0.1), everybody)
    # without news, out to what a partner can have drifted: soon the same, later everybody
    pilot.read_step = STEP - 1  # last step's reading: the news this step is meant to have
    assert np.array_equal(covers(step=STEP), covers(step=STEP - 1))
    assert covers(step=STEP + 2).sum() > covers().sum()
    assert np.array_equal(covers(step=STEP + 30), everybody)
    # and what it sends says so: the contribution is about the partners covered
    sent = pilot.inputs(STEP, x)
    assert all(s.contribution is not None for s in sent)
    assert all(np.array_equal(s.contribution.covers, covers()) for s in sent if s.contribution)


def _windy(pilot: Pilot, steps: int, wind: np.ndarray, desired: np.ndarray) -> list[np.ndarray]:
    """Fly ``pilot`` for ``steps`` on a built-in vehicle in a constant ``wind``, always
    wanting ``desired``; the accelerations the vehicle really had."""
    x = np.array([0.0, -20.0, 0.0, 0.0])  # far from the obstacles
    had = []
    for step in range(steps):
        decision = Decision(desired, desired, None, (), 0)
        command = pilot.safe(step, x, decision).accel_m_s2
        assert np.all(np.abs(command) <= pilot.cfg.control.accel_limit_m_s2 + 1e-12)
        a = np.clip(command, -2.0, 2.0) + wind
        x = np.concatenate([x[:2] + x[2:] * 0.1 + 0.5 * a * 0.01, x[2:] + a * 0.1])
        had.append(a)
    return had


def test_the_wind_felt_is_flown_against_from_the_second_step(cfg: Config) -> None:
    wind, desired = np.array([0.3, -0.2]), np.array([0.1, 0.05])
    had = _windy(Pilot(cfg, 0, SeededGaussian(1)), 5, wind, desired)
    np.testing.assert_allclose(had[0], desired + wind)  # nothing felt yet
    for a in had[1:]:
        np.testing.assert_allclose(a, desired, atol=1e-12)


def test_without_wind_compensation_the_wind_is_had(cfg: Config) -> None:
    off = load_config(PAPER, {"protocol.privacy": "state", "control.wind_compensation": False})
    wind, desired = np.array([0.3, -0.2]), np.array([0.1, 0.05])
    for a in _windy(Pilot(off, 0, SeededGaussian(1)), 4, wind, desired):
        np.testing.assert_allclose(a, desired + wind)


def test_the_compensation_never_takes_more_than_half_the_authority(cfg: Config) -> None:
    """A storm (or a vehicle that does not do what it is told) beyond half the limit is
    compensated only up to half of it; the command stays within the limits."""
    had = _windy(Pilot(cfg, 0, SeededGaussian(1)), 4, np.array([1.8, 0.0]), np.zeros(2))
    np.testing.assert_allclose(had[-1], [1.8 - 1.0, 0.0], atol=1e-12)


def test_a_gap_in_the_steps_forgets_nothing_but_learns_nothing(cfg: Config) -> None:
    pilot = Pilot(cfg, 0, SeededGaussian(1))
    x = np.array([0.0, -20.0, 0.0, 0.0])
    still = Decision(np.zeros(2), None, None, (), 0)
    pilot.safe(3, x, still)
    moved = np.array([0.0, -20.0, 0.5, 0.0])  # 5 m/s^2 over 0.1 s, were it one step
    assert np.all(pilot.safe(9, moved, still).accel_m_s2 == 0.0)


def test_a_larger_team_covers_as_many_partners_per_agent() -> None:
    """On their references, agents of 12 to 50 cover the same few partners each (their
    neighbours in the formation): a contribution's size does not grow with the team."""
    widest = {}
    for agents in (12, 50):
        cfg = load_config(
            PAPER, {"protocol.privacy": "state", "mission.agents": agents, "mission.obstacles": []}
        )
        pilot = Pilot(cfg, 0, SeededGaussian(1))
        counts = []
        for step in range(0, cfg.mission.steps, 25):
            refs = pilot.timeline.at(step)
            pilot.read_step = step - 1
            counts.append(int(pilot.covers(step, refs[0], refs, 1.5).sum()))
        widest[agents] = max(counts)
    assert widest[50] == widest[12] <= 8
