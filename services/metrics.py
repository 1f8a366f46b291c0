"""Offline evaluation of a run folder: ``trajectories.csv`` and ``metrics.json``.

The evaluation knows what no server does: every agent's true states (each agent wrote its
own, for evaluation only) and, in ``model`` privacy, the model. It re-runs the plaintext
controller on exactly the inputs the servers used at each step (received states, or the
share-domain predictions named by the output's basis) and compares each applied secure
control with it.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from protocol.control import INPUT, stack_inputs
from protocol.leakage import mission_ledger
from services.config import Config, formation_of
from services.mission import fallback_of, plan_of, public_gain
from services.topics import agent_name

TRAJECTORY_HEADER = ("t_s", "agent", "px_m", "py_m", "vx_m_s", "vy_m_s", "ax_m_s2", "ay_m_s2")


def load_steps(out: Path, agents: int) -> list[list[dict[str, Any]]]:
    """Each agent's per-step records."""
    steps = []
    for i in range(agents):
        path = out / "nodes" / f"{agent_name(i)}.steps.jsonl"
        with open(path) as f:
            steps.append([json.loads(line) for line in f])
    return steps


def write_trajectories(out: Path, steps: list[list[dict[str, Any]]]) -> Path:
    """Merge the agents' true states into ``trajectories.csv``."""
    path = out / "trajectories.csv"
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(TRAJECTORY_HEADER)
        rows = [
            (rec["t_s"], i, *rec["x"], *rec["u"]) for i, recs in enumerate(steps) for rec in recs
        ]
        for row in sorted(rows, key=lambda r: (r[0], r[1])):
            writer.writerow([f"{row[0]:.4f}", row[1], *(f"{v:.6f}" for v in row[2:])])
    return path


def control_nmse(cfg: Config, steps: list[list[dict[str, Any]]]) -> float | None:
    """NMSE of the applied secure controls against plaintext on the same inputs."""
    formation = formation_of(cfg)
    gain = public_gain(cfg)
    plan, fallback = plan_of(cfg), fallback_of(cfg)
    dt, horizon = cfg.mission.dt_s, formation.horizon
    states = [{rec["step"]: np.array(rec["x"]) for rec in recs} for recs in steps]
    err = ref = 0.0
    for i, recs in enumerate(steps):
        for rec in recs:
            if rec["secure"] is None:
                continue
            k = rec["step"]
            joint = np.concatenate(
                [
                    _used_state(states[m], m, k, b, plan, fallback, cfg)
                    for m, b in enumerate(rec["basis"])
                ]
            )
            refs = plan.horizon_refs(k, dt, horizon)
            want = (gain @ stack_inputs(joint, refs))[INPUT * i : INPUT * (i + 1)]
            err += float(np.sum((np.array(rec["secure"]) - want) ** 2))
            ref += float(np.sum(want**2))
    return err / ref if ref > 0 else None


def _used_state(
    states: dict[int, np.ndarray],
    agent: int,
    step: int,
    basis: int,
    plan: Any,
    fallback: Any,
    cfg: Config,
) -> np.ndarray:
    x = states[basis]
    ahead = min(step - basis, cfg.protocol.prediction_steps)
    if ahead == 0:
        return x
    times = (basis + np.arange(ahead + fallback.horizon + 1)) * cfg.mission.dt_s
    refs = plan.agent_refs(times)[:, agent, :]
    return np.asarray(fallback.predict(x, refs, ahead))


def leakage(cfg: Config, steps: int) -> dict[str, dict[str, float]]:
    """Bits per scalar that the worst coalition of t servers learns, by secret."""
    model = cfg.protocol.privacy == "model"
    beaver = model and cfg.protocol.mult == "beaver"
    gains = (steps if cfg.protocol.riccati == "per-step" else 1) if model else 0
    ledger = mission_ledger(
        cfg.protocol.scheme(),
        state_sigma=cfg.protocol.state_sigma,
        steps=steps,
        model_share_ratio=cfg.protocol.share_ratio if model else None,
        mask_ratio=cfg.protocol.mask_ratio if beaver else None,
        gain_computations=gains,
    )
    return ledger.report()


def flight(cfg: Config, trajectory_csv: Path) -> dict[str, Any]:
    """Formation and safety figures from the true states in ``trajectories.csv`` alone.

    Formation error is ``||p_i - p_i_ref||`` over all agents and steps outside the
    communication-failure window; shape error is the same around the actual centroid with the
    slots' shape (centroid-relative), which ignores a common offset of the whole team.
    """
    with open(trajectory_csv, newline="") as f:
        rows = [[float(v) for v in r] for r in list(csv.reader(f))[1:]]
    data = np.array(rows).reshape(-1, cfg.mission.agents, len(TRAJECTORY_HEADER))
    t = data[:, 0, 0]
    pos = data[:, :, 2:4]
    plan = plan_of(cfg)
    refs = plan.agent_refs(t)[:, :, :2]
    window = cfg.mission.failure_window_s
    outside = (
        np.ones(t.shape, dtype=bool) if window is None else ~((t >= window[0]) & (t < window[1]))
    )
    error = np.linalg.norm(pos - refs, axis=2)[outside]
    slots = plan.slot_offsets() - plan.slot_offsets().mean(axis=0)
    shape = np.linalg.norm(pos - pos.mean(axis=1, keepdims=True) - slots[None], axis=2)[outside]
    n = cfg.mission.agents
    pairs = [
        np.linalg.norm(pos[:, i] - pos[:, j], axis=1) for i in range(n) for j in range(i + 1, n)
    ]
    min_pair = float(np.min(pairs)) if pairs else None
    clearance = [
        np.linalg.norm(pos - np.array(o.center_m), axis=2) - o.radius_m
        for o in cfg.mission.obstacles
    ]
    min_clearance = float(np.min(clearance)) if clearance else None
    collisions = sum(
        int(
            np.sum(
                np.diff(np.concatenate([[0], d < cfg.control.min_separation_m, [0]]).astype(int))
                == 1
            )
        )
        for d in pairs
    )
    incursions = sum(int(np.sum(c < 0)) for c in clearance)
    goal = np.asarray(cfg.mission.goal_m)
    return {
        "formation_error_rms_m": float(np.sqrt(np.mean(error**2))),
        "formation_error_max_m": float(np.max(error)),
        "shape_error_rms_m": float(np.sqrt(np.mean(shape**2))),
        "min_pair_distance_m": min_pair,
        "min_obstacle_clearance_m": min_clearance,
        "collisions": collisions + incursions,
        "reached_goal": bool(np.linalg.norm(pos[-1].mean(axis=0) - goal) < 0.5),
    }


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def compute(cfg: Config, out: Path) -> dict[str, Any]:
    """Every metric of the run in ``out``; also writes ``trajectories.csv``."""
    steps = load_steps(out, cfg.mission.agents)
    trajectory_csv = write_trajectories(out, steps)
    nodes = {p.stem: json.loads(p.read_text()) for p in (out / "nodes").glob("*.json")}
    latencies = [r["latency_ms"] for recs in steps for r in recs if r["secure"] is not None]
    misses = sum(1 for recs in steps for r in recs if r["link_up"] and r["secure"] is None)
    n_steps = max((len(recs) for recs in steps), default=0)
    servers = [v for k, v in nodes.items() if k.startswith("server-")]
    mission_bytes = sum(v["bytes_sent"] - v.get("setup_bytes", 0) for v in nodes.values())
    mission_rounds = [v["rounds"] - v.get("setup_rounds", 0) for v in servers]
    faults: dict[str, int] = {}
    for v in nodes.values():
        for key, count in v.get("faults", {}).items():
            faults[key] = faults.get(key, 0) + int(count)
    wrong = sorted({s for v in nodes.values() for s in v.get("wrong_servers", [])})
    return {
        "steps": n_steps,
        "agents": cfg.mission.agents,
        "servers": cfg.protocol.servers,
        "privacy": cfg.protocol.privacy,
        "riccati": cfg.protocol.riccati,
        "mult": cfg.protocol.mult,
        "control_nmse": control_nmse(cfg, steps),
        "step_latency_ms": {
            "p50": _percentile(latencies, 50),
            "p99": _percentile(latencies, 99),
            "max": max(latencies) if latencies else None,
        },
        "secure_steps": len(latencies),
        "deadline_misses": misses,
        "rounds_per_step": (
            float(np.mean(mission_rounds)) / n_steps if mission_rounds and n_steps else 0.0
        ),
        "bytes_per_step": mission_bytes / n_steps if n_steps else 0.0,
        "leakage_bits_per_scalar": leakage(cfg, n_steps),
        "faults": faults,
        "servers_flagged": wrong,
        **flight(cfg, trajectory_csv),
    }


def write(cfg: Config, out: Path) -> dict[str, Any]:
    """Compute and write ``metrics.json``; returns the metrics."""
    metrics = compute(cfg, out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return metrics
