"""In-process flight: the whole closed loop on shares in one process, without a network.

Every step, each agent's :class:`services.pilot.Pilot` shares its state and separation
contribution, every server's :func:`services.server.step_outputs` computes its output shares
from exactly what it would receive, and each pilot decodes, filters and flies on a built-in
vehicle: the same code as the runtime, minus Zenoh, encryption and clocks. It runs a mission
in seconds, so the stress scenarios can be flown over many seeds (``swarmshare bench
stress``).

The servers use ``state`` privacy's arithmetic (public gains, degree-t outputs): ``model``
privacy computes the same controls (NMSE ~1e-13 in the runtime), and the safety outcome
depends only on them. Randomness is seeded, so a flight is reproducible.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol.rng import SeededGaussian
from protocol.separation import PairShares
from services import metrics
from services.config import Config
from services.mission import public_gain
from services.pilot import Answer, Pilot, record
from services.server import Frame, step_outputs
from services.topics import agent_name
from services.vehicles import sim_vehicle


def fly(cfg: Config, *, seed: int = 0) -> list[list[dict[str, Any]]]:
    """Fly ``cfg``'s mission; returns every agent's step records (as in ``steps.jsonl``)."""
    cfg = replace(cfg, protocol=replace(cfg.protocol, privacy="state"))
    n_agents, dt = cfg.mission.agents, cfg.mission.dt_s
    pilots = [Pilot(cfg, i, SeededGaussian(seed * 1000 + i)) for i in range(n_agents)]
    vehicles = [sim_vehicle(cfg, p.i, p.initial_state()) for p in pilots]
    gain = public_gain(cfg)
    states = [v.state.copy() for v in vehicles]
    records: list[list[dict[str, Any]]] = [[] for _ in pilots]
    for step in range(cfg.mission.steps):
        t_s = step * dt
        up = pilots[0].link_up(t_s)  # the failure window cuts every agent
        answers: list[dict[int, Answer]] = [{} for _ in pilots]
        if up:
            sent = [p.inputs(step, x) for p, x in zip(pilots, states, strict=True)]
            basis = [step] * n_agents
            frame = Frame.at(pilots[0].timeline, pilots[0].formation, step)
            for j in range(cfg.protocol.servers):
                arrays = step_outputs(
                    cfg,
                    frame,
                    gain,
                    [(s[j]["x"], s[j]["x_lo"]) for s in sent],
                    basis,
                    mask=None,
                    separation=pilots[0].separation,
                    contributions={
                        i: {k[4:]: v for k, v in s[j].items() if k.startswith("sep_")}
                        for i, s in enumerate(sent)
                    },
                )
                for i, out in enumerate(arrays):
                    answers[i][j] = _answer(out)
        for i, (pilot, vehicle) in enumerate(zip(pilots, vehicles, strict=True)):
            x = states[i]
            decision = pilot.decide(step, x, {step: answers[i]}) if up else pilot.offline(step, x)
            filtered = pilot.safe(step, x, decision)
            records[i].append(
                record(step, t_s, x, filtered.accel_m_s2, decision, 0.0, up, filtered.status)
            )
            states[i] = vehicle.step(filtered.accel_m_s2, dt)
    return records


def _answer(arrays: dict[str, Any]) -> Answer:
    pairs = valid = None
    if "sep_m" in arrays:
        pairs = PairShares(*(arrays[k] for k in ("sep_m", "sep_m_lo", "sep_b", "sep_b_lo")))
        valid = arrays["sep_valid"]
    return Answer(
        (arrays["u"], arrays["u_lo"]), tuple(int(b) for b in arrays["basis"]), pairs, valid
    )


def write_run(cfg: Config, out: Path, records: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """Write the records like a run folder's and return the flight metrics.

    ``out/nodes/agent-I.steps.jsonl`` and ``out/trajectories.csv``; the metrics are the
    runtime's :func:`services.metrics.flight`, plus the separation's disclosures.
    """
    nodes = out / "nodes"
    nodes.mkdir(parents=True, exist_ok=True)
    for i, recs in enumerate(records):
        with open(nodes / f"{agent_name(i)}.steps.jsonl", "w") as f:
            for rec in recs:
                f.write(json.dumps(rec) + "\n")
    csv_path = metrics.write_trajectories(out, records)
    result = metrics.flight(cfg, csv_path)
    result["disclosures"] = metrics.disclosures(cfg, records)
    result["fallback_steps"] = sum(1 for recs in records for r in recs if r["secure"] is None)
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
