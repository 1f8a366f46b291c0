"""``swarmshare bench teams``: every team size on every server count, on shares, in process.

The paper mission is flown with :func:`services.bench.flight.fly` (at speed max, as ``bench
stress``) for each team of :data:`AGENTS` agents on each of :data:`SERVERS` servers, in both
privacy modes, over a few seeds (the wind and the shares' randomness), with the default
geometry (the automatic formation radius). A team the map cannot take is refused by the config check
(:func:`services.mission.check_fits`) and listed as refused, as ``swarmshare run`` would
refuse it. A flight fails on a collision, an obstacle incursion, a goal not reached, or a
control NMSE above :data:`NMSE_MAX` against the plaintext controller; the result lists
every flight and the benchmark exits 1 if any failed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from swarmshare.protocol.errors import ConfigError, SwarmshareError
from swarmshare.protocol.settings import PRIVACY, Privacy
from swarmshare.services.analysis import metrics
from swarmshare.services.bench import SCENARIOS, flight
from swarmshare.services.config import load_config
from swarmshare.services.mission import check_fits

PAPER = SCENARIOS / "paper.toml"
AGENTS = (2, 3, 4, 5, 7, 9, 12, 16, 24)
SERVERS = (5, 7, 13, 25)
NMSE_MAX = 1e-12


class TeamFailure(SwarmshareError):
    """Some team flight was unsafe or inexact (exit code 1)."""


def threshold_for(servers: int) -> int:
    """The sharing degree a team of ``servers`` runs at: the paper's t = 4 where the
    config allows it, else the largest it allows (degree-2t outputs checked with a share to
    spare need n >= 2t + 2)."""
    return min(4, (servers - 2) // 2)


def run(
    agents: Sequence[int] = AGENTS,
    servers: Sequence[int] = SERVERS,
    privacy: Sequence[Privacy] = PRIVACY,
    seeds: int = 3,
    *,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Fly every combination; the JSON-ready result."""
    cells: list[dict[str, Any]] = []
    for n_agents in agents:
        for n_servers in servers:
            for mode in privacy:
                cells.append(_cell(n_agents, n_servers, mode, seeds))
                progress(_line(cells[-1]))
    return {
        "scenario": str(PAPER),
        "seeds": seeds,
        "nmse_max": NMSE_MAX,
        "cells": cells,
        "failed_flights": sum(c.get("failed", 0) for c in cells),
    }


def _cell(n_agents: int, n_servers: int, mode: str, seeds: int) -> dict[str, Any]:
    t = threshold_for(n_servers)
    overrides: dict[str, object] = {
        "mission.agents": n_agents,
        "protocol.servers": n_servers,
        "protocol.threshold": t,
        "protocol.privacy": mode,
    }
    cell: dict[str, Any] = {"agents": n_agents, "servers": n_servers, "threshold": t}
    cell["privacy"] = mode
    cfg = load_config(PAPER, overrides)
    cell["radius_m"] = cfg.mission.formation_radius_m
    try:
        check_fits(cfg)
    except ConfigError as refused:
        cell["refused"] = str(refused)
        return cell
    started = time.perf_counter()
    try:
        gains = flight.model_gains(cfg) if mode == "model" else None
    except SwarmshareError as error:  # a failed gain computation fails every flight
        flights = [
            {"seed": seed, "problems": [f"gain computation: {error}"]} for seed in range(seeds)
        ]
        cell.update(flights=flights, failed=seeds)
        return cell
    cell["gains_s"] = round(time.perf_counter() - started, 2)
    flights = [_flight({**overrides, "mission.seed": seed}, seed, gains) for seed in range(seeds)]
    cell["flights"] = flights
    cell["failed"] = sum(1 for f in flights if f["problems"])
    return cell


def _flight(overrides: dict[str, object], seed: int, gains: Any) -> dict[str, Any]:
    cfg = load_config(PAPER, overrides)
    started = time.perf_counter()
    records = flight.fly(cfg, seed=seed, gains=gains)
    result = flight.flight_metrics(cfg, records)
    out = flight.summary(result)
    out["control_nmse"] = metrics.control_nmse(records, metrics.plaintext_controls(cfg, records))
    out["seed"] = seed
    out["wall_s"] = round(time.perf_counter() - started, 2)
    out["problems"] = problems(out, cfg.control.min_separation_m)
    return out


def problems(f: dict[str, Any], d_min: float) -> list[str]:
    """What is wrong with one flight's summary (empty if nothing)."""
    found = []
    if f["collisions"] or f["min_pair_distance_m"] < d_min:
        found.append(f"closest pair {f['min_pair_distance_m']:.2f} m (d_min {d_min:g} m)")
    clearance = f["min_obstacle_clearance_m"]
    if clearance is not None and clearance < 0:
        found.append(f"entered an obstacle by {-clearance:.2f} m")
    if not f["reached_goal"]:
        found.append("goal not reached")
    nmse = f["control_nmse"]
    if nmse is None or nmse > NMSE_MAX:
        found.append(f"control NMSE {nmse}")
    return found


def check(result: dict[str, Any]) -> None:
    """Raise :class:`TeamFailure` naming the failed flights, if any."""
    bad = [
        f"{c['agents']} agents on {c['servers']} servers ({c['privacy']}) seed {f['seed']}: "
        + "; ".join(f["problems"])
        for c in result["cells"]
        for f in c.get("flights", [])
        if f["problems"]
    ]
    if bad:
        raise TeamFailure(f"{len(bad)} failed flights: " + " | ".join(bad))


def _line(c: dict[str, Any]) -> str:
    head = f"{c['agents']:2d} agents {c['servers']:2d} servers t={c['threshold']} {c['privacy']:5s}"
    if "refused" in c:
        return f"{head}  refused: {c['refused']}"
    flights = c["flights"]
    if any("control_nmse" not in f for f in flights):
        return f"{head}  failed {c['failed']}/{len(flights)}: {flights[0]['problems'][0]}"
    nmse = max((f["control_nmse"] or float("inf")) for f in flights)
    return (
        f"{head}  failed {c['failed']}/{len(flights)}"
        f"  min pair {min(f['min_pair_distance_m'] for f in flights):.2f} m"
        f"  formation RMS {max(f['formation_error_rms_m'] for f in flights) * 100:.1f} cm"
        f"  NMSE <= {nmse:.1e}  goal {sum(f['reached_goal'] for f in flights)}/{len(flights)}"
    )


def render(result: dict[str, Any]) -> str:
    """One line per team, servers and mode."""
    lines = [f"team sweep, {result['seeds']} seeds each (in-process flights on shares)"]
    lines += [f"  {_line(c)}" for c in result["cells"]]
    return "\n".join(lines)
