"""In-process flight: the whole closed loop on shares in one process, without a network.

Every step, each agent's :class:`services.nodes.pilot.Pilot` shares its state and separation
contribution, every server's step core (:class:`services.nodes.steps.Steps`, what the runtime's
servers run) takes exactly what it would receive and answers, and each pilot decodes,
filters and flies on a built-in vehicle: the same code as the runtime, minus Zenoh,
encryption and clocks. It runs a mission
in seconds, so the stress scenarios and the team sweep can be flown over many seeds
(``swarmshare bench stress``, ``swarmshare bench teams``).

In ``model`` privacy the servers' gain shares come from the gain computation on shares
(:func:`model_gains`, the servers' own program on an in-memory bus) and every step's outputs
are masked with a fresh degree-2t zero sharing of the size the servers' dealt masks have, so
the agents decode degree-2t outputs as in the runtime. ``state`` privacy uses the public
gain. Randomness is seeded, so a flight is reproducible.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT, Scales
from swarmshare.protocol.dealing import zero_spread
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.exact import DoubleDouble, share_dd
from swarmshare.protocol.messages import Answer
from swarmshare.protocol.parties import agent_name
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.settings import zero_mask_scale
from swarmshare.protocol.sharing import Scheme
from swarmshare.protocol.simulation import EncryptedLQR
from swarmshare.services.analysis import metrics
from swarmshare.services.config import Config, formation_of
from swarmshare.services.mission import public_gains, team_of
from swarmshare.services.nodes.pilot import Pilot, record
from swarmshare.services.nodes.records import OUT_OF_TEAM, StepRecord
from swarmshare.services.nodes.steps import Steps
from swarmshare.services.vehicles.builtin import sim_vehicle

FloatArray = NDArray[np.float64]


def model_gains(cfg: Config, *, seed: int = 0) -> dict[int, DoubleDouble]:
    """Every server's share of the plan gain, computed on shares of the secret model
    (``model`` privacy: the servers' triples, if any, then their gain program)."""
    lqr = EncryptedLQR(formation_of(cfg), cfg.protocol.settings(), seed=seed)
    if lqr.scheme.points != cfg.protocol.scheme().points:
        raise ConfigError("protocol.points", "the in-process flight uses the default points")
    lqr.pregenerate_triples()
    lqr.compute_gains()
    return lqr.gain_shares


def server_gains(
    cfg: Config, *, seed: int = 0
) -> Callable[[int], Mapping[int, FloatArray | DoubleDouble]]:
    """What each server multiplies the states by at a step: its share of the plan gain in
    ``model`` privacy (:func:`model_gains`), the public gain of the step's team in ``state``
    privacy."""
    if cfg.protocol.privacy == "model":
        shares = model_gains(cfg, seed=seed)
        return lambda _: shares
    public = public_gains(cfg)
    return lambda step: dict.fromkeys(range(cfg.protocol.servers), public(step))


def fly(
    cfg: Config, *, seed: int = 0, gains: dict[int, DoubleDouble] | None = None
) -> list[list[StepRecord]]:
    """Fly ``cfg``'s mission; returns every agent's step records (as in ``steps.jsonl``).

    ``gains``: in ``model`` privacy, the servers' gain shares (:func:`model_gains`, computed
    here if not given; they do not depend on the seed).
    """
    if cfg.protocol.riccati != "cached":
        cfg = replace(cfg, protocol=replace(cfg.protocol, riccati="cached"))
    n_agents, dt = cfg.mission.agents, cfg.mission.dt_s
    model = cfg.protocol.privacy == "model"
    pilots = [Pilot(cfg, i, SeededGaussian(seed * 1000 + i)) for i in range(n_agents)]
    vehicles = [sim_vehicle(cfg, p.i, p.initial_state()) for p in pilots]
    shared = (lambda _: gains) if model and gains is not None else server_gains(cfg, seed=seed)
    team = team_of(cfg)
    masks = ZeroMasks(cfg, seed) if model else None
    cores = [Steps(cfg) for _ in range(cfg.protocol.servers)]
    states = [v.state.copy() for v in vehicles]
    records: list[list[StepRecord]] = [[] for _ in pilots]
    for step in range(cfg.mission.steps):
        t_s = step * dt
        up = pilots[0].link_up(t_s)  # the failure window cuts every agent
        answers: list[dict[int, Answer]] = [{} for _ in pilots]
        members = team.members(step)
        if up:
            sent = {i: pilots[i].inputs(step, states[i]) for i in members}
            mask = None if masks is None else masks.next()
            gain = shared(step)
            for j, core in enumerate(cores):
                for i, shares in sent.items():
                    core.receive(i, step, shares[j])
                core.close(step)
                basis = core.basis(step)
                assert basis is not None  # every input of the step is in
                mask_j = None if mask is None else (mask[0][j], mask[1][j])
                for i, answer in enumerate(core.answers(step, basis, gain[j], mask_j)):
                    answers[i][j] = answer
                core.served(step)
        for i, (pilot, vehicle) in enumerate(zip(pilots, vehicles, strict=True)):
            x = states[i]
            if pilot.landed(step):  # it stays where it touched down
                states[i] = np.concatenate([x[:2], np.zeros(2)])
                records[i].append(
                    record(step, t_s, states[i], np.zeros(2), pilot.on_ground(), 0.0, up, "")
                )
                continue
            if i not in members:
                decision = pilot.standing_by(step, x)
            elif up:
                decision = pilot.decide(step, x, {step: answers[i]})
            else:
                decision = pilot.offline(step, x)
            filtered = pilot.safe(step, x, decision)
            records[i].append(
                record(step, t_s, x, filtered.accel_m_s2, decision, 0.0, up, filtered.status)
            )
            states[i] = vehicle.step(filtered.accel_m_s2, dt)
    return records


class ZeroMasks:
    """Each step's degree-2t zero sharing of the outputs, as large as the servers' dealt
    ones: the sum of t + 1 dealers' sharings, each of :func:`protocol.settings.zero_mask_scale`
    spread as :func:`protocol.dealing.deal_zero` spreads it."""

    def __init__(self, cfg: Config, seed: int) -> None:
        p = cfg.protocol
        self.scheme = Scheme(p.scheme().points, 2 * p.threshold)
        formation = formation_of(cfg)
        self.size = INPUT * cfg.mission.agents * formation.plan_steps
        dealers = p.threshold + 1
        scale = zero_mask_scale(p.settings(), Scales.nominal(formation))
        self.scale = scale * zero_spread(2 * p.threshold, p.threshold) * float(np.sqrt(dealers))
        self.rng = SeededGaussian(seed * 1000 + 999)

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        return share_dd(np.zeros(self.size), self.scheme, self.rng, sigma=self.scale)


def flight_metrics(cfg: Config, records: list[list[StepRecord]]) -> dict[str, Any]:
    """:func:`write_run`'s metrics, the files written to a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        return write_run(cfg, Path(tmp), records)


def write_run(cfg: Config, out: Path, records: list[list[StepRecord]]) -> dict[str, Any]:
    """Write the records like a run folder's and return the flight metrics.

    ``out/nodes/agent-I.steps.jsonl`` and ``out/trajectories.csv``; the metrics are the
    runtime's :func:`services.analysis.metrics.flight`, plus the separation's disclosures.
    """
    nodes = out / "nodes"
    nodes.mkdir(parents=True, exist_ok=True)
    for i, recs in enumerate(records):
        with open(nodes / f"{agent_name(i)}.steps.jsonl", "w") as f:
            for rec in recs:
                f.write(rec.line())
    csv_path = metrics.write_trajectories(out, records)
    result = metrics.flight(cfg, csv_path)
    result["disclosures"] = metrics.disclosures(cfg, records)
    result["fallback_steps"] = sum(
        1 for recs in records for r in recs if r.secure is None and r.status not in OUT_OF_TEAM
    )
    return result


def summary(result: dict[str, Any]) -> dict[str, Any]:
    """The safety-relevant numbers of one flight."""
    keys = (
        "collisions",
        "min_pair_distance_m",
        "min_obstacle_clearance_m",
        "formation_error_rms_m",
        "reached_goal",
        "fallback_steps",
    )
    out = {k: result.get(k) for k in keys}
    per_agent = result.get("disclosures", {}).get("per_agent", {})
    out["alerts"] = int(np.sum([v["alerts"] for v in per_agent.values()]))
    out["bearings"] = int(np.sum([v["bearings"] for v in per_agent.values()]))
    return out
