"""``swarmshare bench stress``: the stress scenarios over many seeds, failing on any collision.

Each scenario in ``scenarios/stress/`` (and any given on the command line) is flown with
:func:`services.bench.flight.fly` for seeds 0..K-1 (``--seed`` perturbs the start positions). A
flight fails when two agents come closer than ``d_min`` or an agent enters an obstacle;
the result lists every flight and the benchmark exits 1 if any failed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from swarmshare.protocol.errors import SwarmshareError
from swarmshare.services.bench import SCENARIOS, flight
from swarmshare.services.config import load_config

#: The stress scenarios shipped with the project.
STRESS_DIR = SCENARIOS / "stress"


class StressFailure(SwarmshareError):
    """Some stress flight collided or entered an obstacle (exit code 1)."""


def scenarios() -> list[Path]:
    """The shipped stress scenarios."""
    return sorted(STRESS_DIR.glob("*.toml"))


def fly_one(path: Path, seed: int) -> dict[str, Any]:
    """One flight's safety summary (plus its wall time)."""
    cfg = load_config(path, {"mission.seed": seed})
    started = time.perf_counter()
    records = flight.fly(cfg, seed=seed)
    summary = flight.summary(flight.flight_metrics(cfg, records))
    d_min = cfg.control.min_separation_m
    clearance = summary["min_obstacle_clearance_m"]
    summary["safe"] = (
        summary["collisions"] == 0
        and (clearance is None or clearance >= 0.0)
        and summary["min_pair_distance_m"] >= d_min
    )
    summary["seed"] = seed
    summary["wall_s"] = round(time.perf_counter() - started, 2)
    return summary


def run(
    paths: Sequence[Path],
    seeds: int,
    *,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Fly every scenario for ``seeds`` seeds; the JSON-ready result."""
    out: dict[str, Any] = {"seeds": seeds, "scenarios": {}}
    for path in paths:
        flights = []
        for seed in range(seeds):
            flights.append(fly_one(path, seed))
            last = flights[-1]
            progress(
                f"{path.stem} seed {seed}: min pair {last['min_pair_distance_m']:.2f} m, "
                f"collisions {last['collisions']}, {last['wall_s']} s"
            )
        clearances = [f["min_obstacle_clearance_m"] for f in flights]
        out["scenarios"][path.stem] = {
            "file": str(path),
            "flights": flights,
            "unsafe_flights": sum(1 for f in flights if not f["safe"]),
            "min_pair_distance_m": min(f["min_pair_distance_m"] for f in flights),
            "min_obstacle_clearance_m": None
            if clearances[0] is None
            else min(c for c in clearances if c is not None),
            "reached_goal": sum(1 for f in flights if f["reached_goal"]),
            "alerts": sum(f["alerts"] for f in flights),
        }
    out["unsafe_flights"] = sum(s["unsafe_flights"] for s in out["scenarios"].values())
    return out


def check(result: dict[str, Any]) -> None:
    """Raise :class:`StressFailure` naming the unsafe flights, if any."""
    bad = [
        f"{name} seed {f['seed']}"
        for name, s in result["scenarios"].items()
        for f in s["flights"]
        if not f["safe"]
    ]
    if bad:
        raise StressFailure(f"{len(bad)} unsafe flights: {', '.join(bad)}")


def render(result: dict[str, Any]) -> str:
    """One line per scenario."""
    lines = [f"stress scenarios, {result['seeds']} seeds each (in-process flights on shares)"]
    for name, s in result["scenarios"].items():
        clearance = s["min_obstacle_clearance_m"]
        lines.append(
            f"  {name:10s} unsafe {s['unsafe_flights']:2d}"
            f"  min pair {s['min_pair_distance_m']:.2f} m"
            f"  min clearance {'-' if clearance is None else f'{clearance:.2f} m'}"
            f"  goal {s['reached_goal']}/{result['seeds']}  alerts {s['alerts']}"
        )
    return "\n".join(lines)
