"""The server's step logic without I/O (:mod:`services.nodes.steps`): when a step is due, what is
held, how a silent agent is predicted on its share, and what is answered."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.control import formation_model, plan_matrix
from swarmshare.protocol.exact import reconstruct_dd
from swarmshare.protocol.messages import Input
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.services.config import Config, formation_of, load_config
from swarmshare.services.config.tree import Event
from swarmshare.services.mission import public_gain, public_gains, team_of
from swarmshare.services.nodes.pilot import Pilot
from swarmshare.services.nodes.steps import (
    STEP_WINDOW,
    Arrival,
    Frame,
    Steps,
    StepWindow,
    step_outputs,
)

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
STEP = 40


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(PAPER, {"protocol.privacy": "state", "mission.failure_window_s": []})


def _truth(cfg: Config, step: int) -> np.ndarray:
    """Every agent's state at ``step``, near its slot, (N, 4)."""
    offsets = np.array([0.05, -0.03, 0.01, 0.02]) * np.arange(1, cfg.mission.agents + 1)[:, None]
    return np.asarray(Pilot(cfg, 0).timeline.at(step) + offsets)


def _inputs(cfg: Config, step: int) -> list[list[Input]]:
    """Per agent, its inputs for ``step`` (one per server), from :func:`_truth`'s state."""
    states = _truth(cfg, step)
    return [
        Pilot(cfg, i, SeededGaussian(10 * step + i)).inputs(step, states[i])
        for i in range(cfg.mission.agents)
    ]


def test_a_step_is_due_once_every_input_is_in_and_answered_as_computed_directly(
    cfg: Config,
) -> None:
    core = Steps(cfg)
    sent = _inputs(cfg, STEP)
    arrivals = [core.receive(i, STEP, sent[i][0]) for i in range(cfg.mission.agents)]
    assert arrivals == [Arrival.STARTED] + [Arrival.WAITING] * 4 + [Arrival.COMPLETE]
    assert core.close(STEP) and not core.close(STEP)  # served once
    basis = core.basis(STEP)
    assert basis == [STEP] * cfg.mission.agents
    got = core.answers(STEP, basis, public_gain(cfg), None)
    frame = Frame.at(core.timeline, core.formation, STEP)
    want = step_outputs(
        cfg,
        frame,
        public_gain(cfg),
        [s[0].state for s in sent],
        basis,
        mask=None,
        separation=core.separation,
        contributions={i: c for i, s in enumerate(sent) if (c := s[0].contribution) is not None},
    )
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.u[0], b.u[0])
        assert a.basis == b.basis
        assert a.pairs is not None and b.pairs is not None
        np.testing.assert_array_equal(a.pairs.partners, b.pairs.partners)
        np.testing.assert_array_equal(a.pairs.m, b.pairs.m)


def test_a_silent_agent_is_predicted_on_its_share_through_the_fallback(cfg: Config) -> None:
    """Agent 2 sends step 40 and then nothing: every server predicts its step-41 and
    step-43 shares from its step-40 share; decoded, they are the fallback closed loop's
    prediction of its true state (relative to each step's origin), and the separation
    test leaves it out (its position would be a guess)."""
    servers = cfg.protocol.servers
    cores = [Steps(cfg) for _ in range(servers)]
    first, later = _inputs(cfg, STEP), {k: _inputs(cfg, k) for k in (STEP + 1, STEP + 3)}
    for j, core in enumerate(cores):
        for i in range(cfg.mission.agents):
            core.receive(i, STEP, first[i][j])
        core.close(STEP)
        core.served(STEP)
        for k, sent in later.items():
            arrivals = [core.receive(i, k, sent[i][j]) for i in range(cfg.mission.agents) if i != 2]
            assert Arrival.COMPLETE not in arrivals  # waits for agent 2 until the deadline
            assert core.close(k)
    assert cores[0].counters["steps_with_predicted_agents"] == 2
    truth = _truth(cfg, STEP)[2]
    core = cores[0]
    scheme = cfg.protocol.scheme()
    for k in later:
        basis = core.basis(k)
        assert basis is not None and basis[2] == STEP and basis[0] == k
        shares = [c.state_share(2, k, STEP) for c in cores]
        hi = np.stack([s[0] for s in shares])
        lo = np.stack([s[1] for s in shares])
        decoded = reconstruct_dd(hi, lo, scheme, tuple(range(servers)), degree=scheme.threshold)
        refs = core.timeline.window(STEP, k - STEP + core.formation.horizon + 1)[:, 2]
        want = core.fallback.predict((truth, np.zeros(4)), refs, k - STEP)
        np.testing.assert_allclose(
            decoded, want[0] - core.timeline.origins(k)[2], rtol=0, atol=1e-9
        )
        answers = core.answers(k, basis, public_gain(cfg), None)
        pairs = answers[0].pairs
        assert pairs is not None and not pairs.partners[2]


def test_duplicate_late_and_far_inputs_are_counted_and_a_late_one_kept_as_a_basis(
    cfg: Config,
) -> None:
    core = Steps(cfg)
    sent = _inputs(cfg, STEP)
    for i in range(cfg.mission.agents - 1):
        core.receive(i, STEP, sent[i][0])
    assert core.receive(0, STEP, sent[0][0]) is Arrival.DUPLICATE
    assert core.close(STEP)
    core.served(STEP)
    last = cfg.mission.agents - 1
    assert core.receive(last, STEP, sent[last][0]) is Arrival.LATE
    assert core.basis(STEP + 1) == [STEP] * cfg.mission.agents  # the late share stands in
    assert core.receive(0, STEP + 10**6, sent[0][0]) is Arrival.FAR
    assert core.counters == {
        "duplicate_input": 1,
        "late_input": 1,
        "far_step": 1,
        "steps_with_predicted_agents": 1,
    }


def test_served_steps_forget_old_shares_but_keep_each_agents_newest(cfg: Config) -> None:
    core = Steps(cfg)
    for k in range(STEP, STEP + 5):
        sent = _inputs(cfg, k)
        agents = range(cfg.mission.agents) if k < STEP + 2 else range(1, cfg.mission.agents)
        for i in agents:
            core.receive(i, k, sent[i][0])
        core.close(k)
        core.served(k)
    assert sorted(core.inputs[1].shares) == [STEP + 2, STEP + 3, STEP + 4]
    assert sorted(core.inputs[0].shares) == [STEP + 1]  # silent since: its newest is kept


def test_one_agent_claiming_a_far_step_moves_the_team_by_nothing() -> None:
    window = StepWindow.of(6)
    for agent in range(6):
        assert window.admit(agent, 0)
    assert not window.admit(3, 10**9)  # refused: the server would skip everybody's steps
    assert window.team_step() == 0
    for agent in range(6):
        assert window.admit(agent, 1)
    assert window.team_step() == 1
    assert not window.admit(3, 2 + STEP_WINDOW)  # still refused once the team moves on
    assert window.admit(3, 1 + STEP_WINDOW)  # running ahead within the window is fine


def test_agents_that_have_left_hold_the_team_step_back_by_nothing() -> None:
    window = StepWindow.of(6)
    for agent in range(6):
        window.admit(agent, 100)
    assert window.team_step() == 100
    stay = (0, 1, 2)  # three have landed after step 100
    for agent in stay:
        assert window.admit(agent, 100 + STEP_WINDOW, stay)
    assert window.team_step(stay) == 100 + STEP_WINDOW
    assert window.admit(0, 100 + 2 * STEP_WINDOW, stay)
    assert not window.admit(0, 101 + 2 * STEP_WINDOW, stay)


def test_a_server_that_starts_late_follows_the_team_once_half_have_sent() -> None:
    """A restarted server sees step 3000 first: taken once the lower median reaches it."""
    window = StepWindow.of(6)
    assert [window.admit(agent, 3000) for agent in range(6)] == [False] * 3 + [True] * 3
    assert window.team_step() == 3000
    assert all(window.admit(agent, 3001) for agent in range(6))


def test_two_agents_one_running_away() -> None:
    window = StepWindow.of(2)
    assert window.admit(0, 5) is True  # the lower median is agent 1's -1: 5 is in the window
    assert window.admit(1, 10**6) is False
    assert window.team_step() == 5


def test_after_a_leaver_has_landed_a_step_is_due_without_it_and_answered_as_the_smaller_team(
    cfg: Config,
) -> None:
    """Agent 4 leaves at 18 s and has landed 7.5 s later: from then its input is refused,
    the step is complete with the other five, and their controls are the five-agent team's
    plan on their states (the leaver's state a public zero its gain does not read)."""
    left = replace(cfg, mission=replace(cfg.mission, events=(Event(18.0, 4),)))
    landed = team_of(left).leaves[0].landed
    stay = [0, 1, 2, 3, 5]
    sent = _inputs(left, landed)
    servers = left.protocol.servers
    cores = [Steps(left) for _ in range(servers)]
    for core in cores:  # the servers have followed the team so far
        for i, shares in enumerate(_inputs(left, landed - 1)):
            core.receive(i, landed - 1, shares[0])
    assert cores[0].receive(4, landed, sent[4][0]) is Arrival.OUTSIDE
    arrivals = [cores[0].receive(i, landed, sent[i][0]) for i in stay]
    assert arrivals == [Arrival.STARTED] + [Arrival.WAITING] * 3 + [Arrival.COMPLETE]
    for j, core in enumerate(cores[1:], start=1):
        for i in stay:
            core.receive(i, landed, sent[i][j])
    gain = public_gains(left)(landed)
    assert np.array_equal(gain, public_gain(left, stay))
    answers = []
    for core in cores:
        assert core.close(landed)
        basis = core.basis(landed)
        assert basis == [landed] * 4 + [-1, landed]
        answers.append(core.answers(landed, basis, gain, None))
    frame = Frame.at(cores[0].timeline, cores[0].formation, landed)
    states = (_truth(left, landed) - frame.origins)[stay]
    small = replace(formation_of(left), agents=5)
    plan = plan_matrix(formation_model(small), small.horizon, small.plan_steps)
    refs = frame.refs.reshape(len(frame.refs), 6, 4)[1:, stay].reshape(-1)
    want = (plan @ np.concatenate([states.reshape(-1), refs])).reshape(-1, 5, 2)
    scheme = left.protocol.scheme()
    for m, i in enumerate(stay):
        hi = np.stack([a[i].u[0] for a in answers])
        lo = np.stack([a[i].u[1] for a in answers])
        u = reconstruct_dd(hi, lo, scheme, tuple(range(servers)), degree=scheme.threshold)
        np.testing.assert_allclose(u, want[:, m].reshape(-1), rtol=0, atol=1e-9)


def test_a_spare_waiting_to_join_is_refused_until_it_joins_and_then_waited_for(
    cfg: Config,
) -> None:
    spare = replace(
        cfg,
        mission=replace(cfg.mission, agents=7, events=(Event(5.0, join=6, from_m=(21.0, -3.5)),)),
    )
    core = Steps(spare)
    before = _inputs(spare, STEP)
    assert core.receive(6, STEP, before[6][0]) is Arrival.OUTSIDE
    assert [core.receive(i, STEP, before[i][0]) for i in range(6)][-1] is Arrival.COMPLETE
    assert core.close(STEP) and core.basis(STEP) == [STEP] * 6 + [-1]
    joined = team_of(spare).joins[0].step
    after = _inputs(spare, joined)
    assert [core.receive(i, joined, after[i][0]) for i in range(6)][-1] is Arrival.WAITING
    assert core.receive(6, joined, after[6][0]) is Arrival.COMPLETE
