"""A run folder, read and checked: what the report and its figures are drawn from.

Everything is read from what a run leaves behind: ``run.toml`` (the resolved config),
``run.json``, ``metrics.json``, ``trajectories.csv`` and the agents' per-step records
``nodes/agent-I.steps.jsonl``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from swarmshare.services.analysis import metrics
from swarmshare.services.analysis.metrics import Effort, Flight, RunFolderError
from swarmshare.services.config import Config, load_config
from swarmshare.services.nodes.records import StepRecord


@dataclass(frozen=True)
class Run:
    """A run folder, read and checked.

    Attributes
    ----------
    out:
        The folder.
    cfg:
        Its resolved configuration (``run.toml``).
    info:
        ``run.json``.
    summary:
        ``metrics.json``.
    flight:
        The team's true flight (``trajectories.csv``).
    steps:
        Each agent's per-step records.
    efforts:
        Each agent's per-step control effort, encrypted, plaintext and flown.
    """

    out: Path
    cfg: Config
    info: dict[str, Any]
    summary: dict[str, Any]
    flight: Flight
    steps: list[list[StepRecord]]
    efforts: list[Effort]

    @property
    def agents(self) -> int:
        return self.cfg.mission.agents

    @cached_property
    def link_down_spans(self) -> list[tuple[float, float]]:
        """Time spans (s) in which at least one agent's link to the servers was cut."""
        dt = self.cfg.mission.dt_s
        down = sorted({rec.t_s for recs in self.steps for rec in recs if not rec.link_up})
        spans: list[tuple[float, float]] = []
        for t in down:
            if spans and t <= spans[-1][1] + 1e-9:
                spans[-1] = (spans[-1][0], t + dt)
            else:
                spans.append((t, t + dt))
        return spans

    def recovery(self) -> tuple[float | None, float | None]:
        """Pre-failure shape-error level and recovery time (see :func:`metrics.recovery`)."""
        fl = self.flight
        return metrics.recovery(fl.t_s, fl.team_shape_error_m, self.cfg.mission.failure_window_s)


def load_run(out: Path) -> Run:
    """Read a run folder.

    Raises
    ------
    RunFolderError
        Naming the folder if it is not a run folder, or the file that is missing or corrupt.
    ConfigError
        If ``run.toml`` is not a valid configuration.
    """
    if not out.exists():
        raise RunFolderError(out, "no such folder")
    if not out.is_dir():
        raise RunFolderError(out, "not a folder")
    for name in ("run.json", "run.toml"):
        if not (out / name).is_file():
            raise RunFolderError(
                out, f"not a run folder (no {name}; 'swarmshare run --out DIR' writes one)"
            )
    cfg = load_config(out / "run.toml")
    info = metrics.read_json(out / "run.json")
    summary = metrics.read_json(out / "metrics.json")
    flight = metrics.read_flight(cfg, out / "trajectories.csv")
    steps = metrics.load_steps(out, cfg.mission.agents)
    plain = metrics.plaintext_controls(cfg, steps)
    return Run(out, cfg, info, summary, flight, steps, metrics.efforts(cfg, steps, plain))
