"""``swarmshare report``: the plots and ``report.html`` of a run folder.

Everything is rebuilt from what a run leaves behind: ``run.toml`` (the resolved config),
``run.json``, ``metrics.json``, ``trajectories.csv`` and the agents' per-step records
``nodes/agent-I.steps.jsonl``. The figures follow the paper's figs. 8–13, plus the secure
latency; they are drawn on bare :class:`matplotlib.figure.Figure` objects (Agg canvas, no
pyplot state), written as PNG to ``DIR/plots/`` and shown by ``DIR/report.html`` with the
metrics table and the configuration.
"""

from __future__ import annotations

import html
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.ticker import LogLocator, MaxNLocator, NullFormatter, ScalarFormatter

from services import metrics
from services.config import Config, load_config
from services.metrics import Effort, Flight, FloatArray, RunFolderError
from services.mission import plan_of
from services.safety import safety_of

REPORT_NAME = "report.html"
PLOTS_DIR = "plots"
#: Formation snapshots in the trajectory plot, this far apart.
SNAPSHOT_S = 5.0
#: Window of the running effort-per-metre curve.
EFFICIENCY_WINDOW_S = 1.0
DPI = 110
#: Bottom of the log axes of effort per metre (cruising at constant velocity is ~0).
EFFICIENCY_FLOOR_M_S3 = 1e-4
#: Shape errors below this are drawn at the bottom of the log axis.
SHAPE_FLOOR_MM = 1e-3
_MM = 1e3
_LINK_COLOUR = "tab:red"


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
    steps: list[list[dict[str, Any]]]
    efforts: list[Effort]

    @property
    def agents(self) -> int:
        return self.cfg.mission.agents

    @cached_property
    def link_down_spans(self) -> list[tuple[float, float]]:
        """Time spans (s) in which at least one agent's link to the servers was cut."""
        dt = self.cfg.mission.dt_s
        down = sorted({rec["t_s"] for recs in self.steps for rec in recs if not rec["link_up"]})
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


def collect(cfg: Config, out: Path) -> dict[str, Any]:
    """Make a run folder of the results collected from a deployment's nodes, flown with
    ``cfg``: ``out/nodes`` holds every node's ``<node>.json`` and each agent's step log (copied
    off the machines, or out of docker-compose's results volume). Writes ``run.toml``,
    ``run.json`` and ``metrics.json``; returns the metrics.

    Raises
    ------
    RunFolderError
        If ``out`` has no ``nodes`` folder, or a file in it is missing or corrupt.
    """
    if not (out / "nodes").is_dir():
        raise RunFolderError(
            out, "no nodes/ folder: copy every node's results folder (nodes/) here first"
        )
    endpoint = ", ".join(cfg.network.connect) or "?"
    metrics.write_run_files(cfg, out, endpoint=endpoint, started_unix_s=None)
    return metrics.write(cfg, out)


def build(out: Path) -> Path:
    """Write every plot and ``report.html`` for the run in ``out``; returns the report's path.

    Raises
    ------
    RunFolderError, ConfigError
        As :func:`load_run`.
    """
    run = load_run(out)
    plots = out / PLOTS_DIR
    plots.mkdir(exist_ok=True)
    shown = []
    for name, caption, draw in FIGURES:
        fig = draw(run)
        fig.savefig(plots / name, dpi=DPI)
        shown.append((f"{PLOTS_DIR}/{name}", caption))
    path = out / REPORT_NAME
    path.write_text(render_html(run, shown))
    return path


# --- the figures ------------------------------------------------------------------------------


def _colours(n: int) -> list[Any]:
    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


@dataclass(frozen=True)
class Margins:
    """Space around the axes in inches, and between them as fractions of an axes' size.

    Fixed margins instead of a layout engine: constrained layout redraws every figure
    several times and would double the report's time.
    """

    left: float = 0.8
    right: float = 0.2
    bottom: float = 0.6
    top: float = 0.45
    hspace: float = 0.2
    wspace: float = 0.2


def _figure(width: float, height: float, margins: Margins) -> Figure:
    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(
        left=margins.left / width,
        right=1 - margins.right / width,
        bottom=margins.bottom / height,
        top=1 - margins.top / height,
        hspace=margins.hspace,
        wspace=margins.wspace,
    )
    return fig


def _shade_links(ax: Axes, run: Run, *, label: bool = False) -> None:
    for k, (start, end) in enumerate(run.link_down_spans):
        ax.axvspan(
            start,
            end,
            color=_LINK_COLOUR,
            alpha=0.12,
            lw=0,
            label="links to servers cut" if label and k == 0 else None,
        )


def _map_figure(run: Run, margins: Margins) -> Figure:
    """An 11-inch wide figure whose height fits the map's aspect ratio."""
    margin = safety_of(run.cfg).limits.margin_m
    xy = [run.flight.pos_m.reshape(-1, 2)]
    for o in run.cfg.mission.obstacles:
        r = o.radius_m + margin
        xy.append(np.array(o.center_m) + np.array([[-r, -r], [r, r]]))
    span = np.ptp(np.concatenate(xy), axis=0) + 2.0
    axes_width = 11 - margins.left - margins.right
    height = axes_width * span[1] / span[0] + margins.top + margins.bottom
    return _figure(11, float(np.clip(height, 3.5, 10.0)), margins)


def _draw_map(ax: Axes, run: Run) -> None:
    """Obstacles with radius, the safety filter's keep-out, and the planned centre path."""
    margin = safety_of(run.cfg).limits.margin_m
    for k, o in enumerate(run.cfg.mission.obstacles):
        first = k == 0
        ax.add_patch(
            Circle(o.center_m, o.radius_m, fc="0.8", ec="0.35", label="obstacle" if first else None)
        )
        ax.add_patch(
            Circle(
                o.center_m,
                o.radius_m + margin,
                fill=False,
                ls="--",
                ec="0.35",
                label=f"keep-out (obstacle + {margin:g} m)" if first else None,
            )
        )
        ax.annotate(
            f"r = {o.radius_m:g} m",
            o.center_m,
            ha="center",
            va="center",
            fontsize=8,
            color="0.2",
        )
    t = np.linspace(0.0, run.cfg.mission.duration_s, 400)
    for k, path in enumerate(plan_of(run.cfg).paths):
        centre, _ = path.centre(t)
        label = "planned centre c(t)" if k == 0 else None
        ax.plot(centre[:, 0], centre[:, 1], "k--", lw=1, label=label)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)


def fig_trajectories(run: Run) -> Figure:
    """Fig. 8: paths, obstacles, start and goal, formation snapshots."""
    fig = _map_figure(run, Margins(left=0.7, right=2.5))
    ax = fig.add_subplot()
    _draw_map(ax, run)
    fl, colours = run.flight, _colours(run.agents)
    for i in range(run.agents):
        ax.plot(fl.pos_m[:, i, 0], fl.pos_m[:, i, 1], color=colours[i], lw=1.2, label=f"agent {i}")
    every = max(1, round(SNAPSHOT_S / run.cfg.mission.dt_s))
    groups = plan_of(run.cfg).groups()
    for k, g in ((k, g) for k in range(0, len(fl.t_s), every) for g in groups):
        ax.add_patch(
            Polygon(
                fl.pos_m[k, g],
                closed=True,
                fill=False,
                ec="0.25",
                lw=0.8,
                label=f"formation every {SNAPSHOT_S:g} s" if k == 0 and g[0] == 0 else None,
            )
        )
        ax.scatter(fl.pos_m[k, g, 0], fl.pos_m[k, g, 1], c=[colours[i] for i in g], s=14, zorder=3)
        ax.annotate(
            f"{fl.t_s[k]:.0f} s",
            fl.pos_m[k, g].mean(axis=0),
            xytext=(0, -10),  # below the centre, clear of the A and B markers
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=7,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
        )
    m = run.cfg.mission
    for where, name, colour in ((m.start_m, "A (start)", "tab:green"), (m.goal_m, "B (goal)", "k")):
        ax.plot(*where, marker="*", ms=15, color=colour, mec="white", ls="", label=name, zorder=5)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    ax.set_title(
        f"Fig. 8: trajectories of {run.agents} agents around the obstacles; "
        f"formation polygon every {SNAPSHOT_S:g} s"
    )
    return fig


def fig_accelerations(run: Run) -> Figure:
    """Fig. 9: flown accelerations per agent and axis, with the limits."""
    n, limit = run.agents, run.cfg.control.accel_limit_m_s2
    fig = _figure(11, 1.3 * n + 1.5, Margins(left=0.9, bottom=0.9, top=0.75, wspace=0.06))
    axes = fig.subplots(n, 2, sharex=True, sharey=True, squeeze=False)
    fl = run.flight
    for i in range(n):
        adjusted = np.array([rec["safety"] != "secure" for rec in run.steps[i]], dtype=bool)
        for j, (name, colour) in enumerate((("a_x", "tab:blue"), ("a_y", "tab:red"))):
            ax = axes[i, j]
            _shade_links(ax, run, label=i == 0 and j == 0)
            ax.plot(fl.t_s, fl.accel_m_s2[:, i, j], color=colour, lw=1, label=f"{name} flown")
            ax.axhline(limit, color="k", ls="--", lw=0.8, label=f"±{limit:g} m/s² limit")
            ax.axhline(-limit, color="k", ls="--", lw=0.8)
            if adjusted.size == fl.t_s.size and adjusted.any():
                ax.plot(
                    fl.t_s[adjusted],
                    fl.accel_m_s2[adjusted, i, j],
                    ".",
                    color="tab:orange",
                    ms=3,
                    label="changed by safety filter",
                )
            ax.set_ylim(-1.25 * limit, 1.25 * limit)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(f"agent {i}\n[m/s²]")
            if i == 0:
                ax.set_title(f"{name} (flown, after the safety filter)")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncols=5, fontsize=8)
    fig.suptitle("Fig. 9: per-agent accelerations with the acceleration limits")
    return fig


def _grid(fig: Figure, n: int, *, xlabel: str, ylabel: str) -> list[Axes]:
    """``n`` axes in rows of three sharing x; labels on the outer ones only."""
    cols = min(3, n)
    rows = -(-n // cols)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    shown = list(axes.flat[:n])
    for i, ax in enumerate(shown):
        if i + cols >= n:  # lowest in its column
            ax.xaxis.set_tick_params(labelbottom=True)
            ax.set_xlabel(xlabel)
        if i % cols == 0:
            ax.set_ylabel(ylabel)
    return shown


def fig_effort(run: Run) -> Figure:
    """Fig. 10: cumulative control effort, encrypted vs plaintext (and flown), per agent."""
    n = run.agents
    fig = _figure(
        11, 3.0 * -(-n // min(3, n)) + 1.2, Margins(left=0.9, top=0.75, hspace=0.3, wspace=0.22)
    )
    grid = _grid(fig, n, xlabel="time [s]", ylabel="cumulative Σ ‖u‖² Δt [m²/s³]")
    for i, ax in enumerate(grid):
        e = run.efforts[i]
        _shade_links(ax, run, label=i == 0)
        ax.plot(
            e.t_s, np.cumsum(e.plaintext), color="tab:blue", lw=4, alpha=0.35, label="plaintext"
        )
        ax.plot(e.t_s, np.cumsum(e.encrypted), color="tab:blue", lw=1.2, label="encrypted")
        ax.plot(e.t_s, np.cumsum(e.flown), color="k", ls=":", lw=1.2, label="flown (all steps)")
        totals = e.totals()
        rel = abs(totals["encrypted"] - totals["plaintext"]) / max(totals["plaintext"], 1e-300)
        ax.set_title(f"agent {i}: totals differ by {rel:.1e} (relative)", fontsize=9)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8, loc="lower right")  # rising curves leave this corner empty
    fig.suptitle(
        "Fig. 10: cumulative control effort, secure (encrypted) vs plaintext on the same inputs"
    )
    return fig


def fig_formation(run: Run) -> Figure:
    """Fig. 11: formation and shape error against time, link status, recovery."""
    fl, n = run.flight, run.agents
    fig = _figure(11, 7, Margins(left=1.0, hspace=0.12))
    top, mid, bottom = fig.subplots(3, 1, sharex=True, height_ratios=[3, 3, 1])
    error = fl.formation_error_m * _MM
    _shade_links(top, run, label=True)
    top.plot(fl.t_s, np.sqrt(np.mean(error**2, axis=1)), color="tab:blue", label="RMS over agents")
    top.plot(fl.t_s, np.max(error, axis=1), color="tab:blue", lw=0.8, ls="--", label="worst agent")
    top.set_ylabel("formation error\n‖p_i − p_i,ref‖ [mm]")
    top.legend(fontsize=8, loc="upper right")
    _shade_links(mid, run)
    mid.plot(
        fl.t_s,
        fl.team_shape_error_m * _MM,
        color="tab:green",
        label="shape error (RMS over agents; ignores a common offset)",
    )
    level, recovered = run.recovery()
    window = run.cfg.mission.failure_window_s
    if level is not None and window is not None:
        mid.axhline(
            level * _MM, color="k", ls=":", lw=1, label=f"pre-failure level {level * _MM:.3g} mm"
        )
        if recovered is None:
            mid.annotate("not recovered by the end of the run", (window[1], level * _MM))
        else:
            at = window[1] + recovered
            mid.axvline(
                at, color="k", lw=1.2, label=f"recovered {recovered:.1f} s after links return"
            )
    shape = fl.team_shape_error_m * _MM
    positive = shape[shape > 0]
    mid.set_yscale("log")
    mid.set_ylim(bottom=max(SHAPE_FLOOR_MM, float(positive.min()) if positive.size else 1.0))
    mid.set_ylabel("shape error around\nthe centroid [mm] (log)")
    mid.legend(fontsize=8, loc="upper right")
    up = np.array(
        [
            sum(bool(recs[k]["link_up"]) for recs in run.steps if k < len(recs))
            for k in range(len(fl.t_s))
        ]
    )
    bottom.step(fl.t_s, up, where="post", color=_LINK_COLOUR)
    bottom.set_ylim(-0.3, n + 0.3)
    bottom.yaxis.set_major_locator(MaxNLocator(integer=True, nbins=3))
    bottom.set_ylabel("agents with\nlink up")
    bottom.set_xlabel("time [s]")
    for ax in (top, mid, bottom):
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 11: formation quality and communication status")
    return fig


def _team_distance_effort(run: Run) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t, cumulative distance travelled by all agents [m], cumulative flown effort [m²/s³])."""
    fl = run.flight
    step_m = np.linalg.norm(np.diff(fl.pos_m, axis=0), axis=2).sum(axis=1)
    distance = np.concatenate([[0.0], np.cumsum(step_m)])
    # effort of step k moves the team between samples k and k + 1
    flown = np.sum([e.flown for e in run.efforts], axis=0)
    effort = np.concatenate([[0.0], np.cumsum(flown[:-1])])
    return fl.t_s, distance, effort


def fig_efficiency(run: Run) -> Figure:
    """Fig. 12: control effort per metre travelled, cumulative and over a running window."""
    t, distance, effort = _team_distance_effort(run)
    fig = _figure(11, 5.5, Margins(left=1.1, top=0.75, hspace=0.12))
    top, bottom = fig.subplots(2, 1, sharex=True)
    moving = distance > 0.1 * run.agents
    cumulative = np.where(moving, effort / np.where(moving, distance, 1.0), np.nan)
    _shade_links(top, run, label=True)
    top.plot(t, cumulative, color="tab:purple")
    top.set_ylabel("cumulative\nΣ‖u‖²Δt / distance\n[m/s³] (log)")
    if top.get_legend_handles_labels()[0]:  # the link windows, when there are any
        top.legend(fontsize=8, loc="upper right")
    w = max(1, round(EFFICIENCY_WINDOW_S / run.cfg.mission.dt_s))
    d_w = distance[w:] - distance[:-w]
    e_w = effort[w:] - effort[:-w]
    ok = d_w > 0.05 * run.agents * EFFICIENCY_WINDOW_S
    running = np.where(ok, e_w / np.where(ok, d_w, 1.0), np.nan)
    _shade_links(bottom, run)
    bottom.plot(t[w:], running, color="tab:purple")
    bottom.set_ylabel(f"over the last {EFFICIENCY_WINDOW_S:g} s\n[m/s³] (log)")
    bottom.set_xlabel("time [s]")
    for ax in (top, bottom):
        ax.set_yscale("log")
        ax.set_ylim(bottom=EFFICIENCY_FLOOR_M_S3)
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Fig. 12: energy efficiency, as control effort Σ‖u‖²Δt of all agents per metre they "
        "travelled\n(lower is more efficient; blank where the team is nearly at rest)"
    )
    return fig


def fig_error_map(run: Run) -> Figure:
    """Fig. 13: formation error coloured along every agent's path."""
    fl = run.flight
    margins = Margins(left=0.7, right=1.5)
    fig = _map_figure(run, margins)
    ax = fig.add_subplot()
    _draw_map(ax, run)
    error = fl.formation_error_m * _MM
    norm = Normalize(vmin=0.0, vmax=max(float(np.max(error)), 1e-6))
    dots = ax.scatter(
        fl.pos_m[:, :, 0].ravel(),
        fl.pos_m[:, :, 1].ravel(),
        c=error.ravel(),
        cmap="plasma",
        norm=norm,
        s=6,
        zorder=3,
    )
    box = ax.get_position()
    cax = fig.add_axes((1 - (margins.right - 0.25) / 11, box.y0, 0.15 / 11, box.height))
    fig.colorbar(dots, cax=cax, label="formation error ‖p_i − p_i,ref‖ [mm]")
    worst = np.unravel_index(int(np.argmax(error)), error.shape)
    ax.plot(
        *fl.pos_m[worst[0], worst[1]],
        "o",
        mfc="none",
        mec="k",
        ms=12,
        label=f"largest error {error[worst]:.3g} mm "
        f"(agent {worst[1]}, t = {fl.t_s[worst[0]]:.1f} s)",
    )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Fig. 13: spatial distribution of the formation error along the agents' paths")
    return fig


def deadline_ms(cfg: Config) -> float:
    """How long an agent waits for its output shares before it falls back, in ms."""
    speed = cfg.timing.speed
    wait = cfg.timing.max_wait_s if speed is None else cfg.timing.output_wait_s / speed
    return wait * 1e3


def _plain_log_ticks(axis: Any) -> None:
    """Ticks at 1, 2, 5 × 10^k written as plain numbers."""
    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def fig_latency(run: Run) -> Figure:
    """Secure per-step latency: histogram and timeline, with the agents' deadline."""
    deadline = deadline_ms(run.cfg)
    speed = run.cfg.timing.speed
    waits = "max_wait_s" if speed is None else "output_wait_s / speed"
    fig = _figure(11, 4.5, Margins(right=1.7, top=0.7, wspace=0.25))
    hist, line = fig.subplots(1, 2, width_ratios=[1, 1.5])
    per_agent = [
        np.array([(r["t_s"], r["latency_ms"]) for r in recs if r["secure"] is not None])
        for recs in run.steps
    ]
    values = np.concatenate([pts[:, 1] for pts in per_agent if pts.size] or [np.zeros(0)])
    top = max(deadline, float(values.max()) if values.size else deadline) * 1.15
    low = max(0.5, float(values.min()) * 0.8 if values.size else 1.0)
    hist.hist(values, bins=np.geomspace(low, top, 60), color="tab:blue", alpha=0.8)
    hist.set_xscale("log")
    hist.axvline(deadline, color=_LINK_COLOUR, ls="--", label=f"deadline {deadline:.0f} ms")
    for q, style in ((50, "-"), (99, ":")):
        if values.size:
            v = float(np.percentile(values, q))
            hist.axvline(v, color="k", ls=style, lw=1, label=f"p{q} {v:.1f} ms")
    _plain_log_ticks(hist.xaxis)
    hist.set_xlabel("latency per step [ms] (log)")
    hist.set_ylabel("secure steps (all agents)")
    hist.legend(fontsize=8, loc="upper right", bbox_to_anchor=(0.94, 1.0))
    _shade_links(line, run, label=True)
    colours = _colours(run.agents)
    for i, pts in enumerate(per_agent):
        if pts.size:
            line.plot(pts[:, 0], pts[:, 1], ".", ms=2, color=colours[i], label=f"agent {i}")
    line.axhline(deadline, color=_LINK_COLOUR, ls="--", label="deadline")
    line.set_yscale("log")
    line.set_ylim(low, top)
    _plain_log_ticks(line.yaxis)
    line.set_xlabel("time [s]")
    line.set_ylabel("latency [ms] (log)")
    line.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=3)
    for ax in (hist, line):
        ax.grid(alpha=0.3)
    pace = "speed max" if speed is None else f"{speed:g}× real time"
    fig.suptitle(
        f"Secure control latency per step (shares sent → control reconstructed), {pace}\n"
        f"deadline = {waits}; {run.summary.get('deadline_misses', '?')} deadline misses"
    )
    return fig


Draw = Callable[[Run], Figure]
#: (file name, caption, drawing function) of every figure, in report order.
FIGURES: tuple[tuple[str, str, Draw], ...] = (
    ("fig08_trajectories.png", "Trajectories, obstacles and formation snapshots", fig_trajectories),
    ("fig09_accelerations.png", "Per-agent accelerations with the limits", fig_accelerations),
    ("fig10_control_effort.png", "Cumulative control effort, encrypted vs plaintext", fig_effort),
    ("fig11_formation_quality.png", "Formation quality and link status", fig_formation),
    ("fig12_energy_efficiency.png", "Energy efficiency over time", fig_efficiency),
    ("fig13_error_map.png", "Spatial distribution of the formation error", fig_error_map),
    ("latency.png", "Secure latency per step against the deadline", fig_latency),
)


# --- the HTML ---------------------------------------------------------------------------------

#: What each metric means and its unit, in table order; other keys (metrics added later) follow
#: in name order with the unit their name's suffix gives.
METRIC_INFO: dict[str, tuple[str, str]] = {
    "formation_error_rms_m": ("RMS of ‖p_i − p_i,ref‖, outside the failure window", "m"),
    "formation_error_max_m": ("largest ‖p_i − p_i,ref‖, outside the failure window", "m"),
    "shape_error_rms_m": ("RMS shape error around the actual centroid, outside the window", "m"),
    "min_pair_distance_m": ("smallest distance between two agents", "m"),
    "min_obstacle_clearance_m": ("smallest distance to an obstacle's edge", "m"),
    "collisions": ("pair approaches closer than d_min, plus steps inside an obstacle", ""),
    "reached_goal": ("team centroid within 0.5 m of B at the end", ""),
    "recovery_level_m": ("pre-failure shape-error level (max over 2 s before, ≥ 1 cm)", "m"),
    "recovery_time_s": ("after the window, time until the shape error is back under it", "s"),
    "control_nmse": ("NMSE of the secure controls vs plaintext on the same inputs", ""),
    "control_effort": ("Σ‖u‖²Δt per agent (table below)", "m²/s³"),
    "step_latency_ms": ("secure latency per step (shares sent → control reconstructed)", "ms"),
    "secure_steps": ("agent-steps flown on a secure control", ""),
    "deadline_misses": ("agent-steps with a link but no secure control in time", ""),
    "rounds_per_step": ("server-to-server rounds per step (mission, setup excluded)", ""),
    "bytes_per_step": ("bytes sent by all nodes per step (setup excluded)", "B"),
    "leakage_bits_per_scalar": ("what the worst t servers learn per secret scalar", "bit"),
    "disclosures": ("what the separation test reveals on purpose, per agent", ""),
    "faults": ("messages counted and dropped, by kind", ""),
    "servers_flagged": ("servers caught sending wrong shares", ""),
    "servers_left_out_unnamed": (
        "agent-steps a server's share was left out, too near the tolerance to name it",
        "",
    ),
    "steps": ("control steps flown", ""),
    "agents": ("agents N", ""),
    "servers": ("servers n", ""),
    "privacy": ("what is secret", ""),
    "riccati": ("Riccati schedule", ""),
    "mult": ("multiplication protocol", ""),
}
_SUFFIX_UNITS = (("_m_s2", "m/s²"), ("_m_s", "m/s"), ("_ms", "ms"), ("_s", "s"), ("_m", "m"))
_LEAF_UNITS = {"bits": "bit", "observations": ""}
#: Rendered as their own table.
_OWN_TABLE = ("control_effort",)
_EFFORT_KINDS = ("encrypted", "plaintext", "flown")


def verdict(summary: dict[str, Any]) -> list[str]:
    """The run in a few sentences, as a person would sum it up: safe or not, how well the
    formation flew, how much of it was secure, who was named."""
    agent_steps = int(summary.get("steps", 0)) * int(summary.get("agents", 0))
    collisions = summary.get("collisions")
    pair, edge = summary.get("min_pair_distance_m"), summary.get("min_obstacle_clearance_m")
    closest = ", ".join(
        f"{what} {value:.2f} m"
        for what, value in (("closest pair", pair), ("closest obstacle edge", edge))
        if isinstance(value, int | float)
    )
    safe = "No collision" if collisions == 0 else f"{collisions} collision(s)"
    reached = summary.get("reached_goal")
    goal = "" if not isinstance(reached, bool) else "; the goal was reached"
    if reached is False:
        goal = "; the goal was not reached"
    out = [f"{safe} ({closest}){goal}." if closest else f"{safe}{goal}."]
    secure = int(summary.get("secure_steps", 0))
    plan = int(summary.get("secure_steps_from_plan", 0))
    misses = int(summary.get("deadline_misses", 0))
    if agent_steps:
        share = f"{secure:,} of {agent_steps:,} agent-steps ({100 * secure / agent_steps:.0f} %)"
        parts = [f"{share} flew a secure control"]
        if plan:
            parts.append(f"{plan:,} of them from a plan made a step or more ahead")
        if misses:
            parts.append(f"{misses:,} missed their deadline and flew the local fallback")
        offline = agent_steps - secure - misses
        if offline > 0:
            parts.append(f"{offline:,} flew offline (link cut)")
        out.append("; ".join(parts) + ".")
    rms, nmse = summary.get("formation_error_rms_m"), summary.get("control_nmse")
    quality = []
    if isinstance(rms, int | float):
        quality.append(f"Formation error RMS {100 * rms:.1f} cm")
    if isinstance(nmse, int | float):
        quality.append(f"secure controls equal the plaintext ones to NMSE {nmse:.1e}")
    latency = summary.get("step_latency_ms") or {}
    if isinstance(latency.get("p50"), int | float) and isinstance(latency.get("p99"), int | float):
        quality.append(f"latency p50 {latency['p50']:.0f} ms, p99 {latency['p99']:.0f} ms")
    if quality:
        out.append("; ".join(quality) + ".")
    flagged = summary.get("servers_flagged") or []
    out.append(
        "Servers named for wrong shares: " + ", ".join(map(str, flagged)) + "."
        if flagged
        else "No server was named for wrong shares."
    )
    return out


def metric_label(key: str) -> str:
    """``leakage_bits_per_scalar.position_if_constant`` → ``leakage bits per scalar ›
    position if constant``."""
    return " › ".join(part.replace("_", " ") for part in key.split("."))


def _unit(top: str, leaf: str) -> str:
    if leaf in _LEAF_UNITS and leaf != top:
        return _LEAF_UNITS[leaf]
    if top in METRIC_INFO:
        return METRIC_INFO[top][1]
    return next((unit for suffix, unit in _SUFFIX_UNITS if top.endswith(suffix)), "")


def format_value(value: object) -> str:
    """A metric value as the report shows it (floats to 4 significant digits)."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:,.0f}" if abs(value) >= 1e4 else f"{value:.4g}"
    if isinstance(value, list):
        return ", ".join(format_value(v) for v in value) or "none"
    return str(value)


def _metric_rows(data: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(key, value, unit, meaning) for every leaf, nested keys dotted; the meaning is on the
    first row of each metric."""
    rows: list[tuple[str, str, str, str]] = []

    def walk(top: str, key: str, value: object, meaning: str) -> str:
        if isinstance(value, dict) and value:
            for k in sorted(value):
                meaning = walk(top, f"{key}.{k}", value[k], meaning)
            return meaning
        shown = "none" if isinstance(value, dict) else format_value(value)
        rows.append((key, shown, _unit(top, key.rsplit(".", 1)[-1]), meaning))
        return ""

    known = [k for k in METRIC_INFO if k in data]
    for top in known + sorted(k for k in data if k not in METRIC_INFO):
        if top in _OWN_TABLE:
            continue
        walk(top, top, data[top], METRIC_INFO.get(top, ("", ""))[0])
    return rows


def _effort_rows(data: dict[str, Any]) -> list[list[str]]:
    """Per agent: encrypted, plaintext, flown effort and the encrypted/plaintext difference."""
    rows = []
    effort = data.get("control_effort")
    for agent, kinds in sorted(effort.items() if isinstance(effort, dict) else []):
        if not isinstance(kinds, dict):
            continue
        enc, plain = kinds.get("encrypted"), kinds.get("plaintext")
        diff = (
            abs(enc - plain) / plain
            if isinstance(enc, float) and isinstance(plain, float) and plain > 0
            else None
        )
        values = [format_value(kinds.get(k)) for k in _EFFORT_KINDS]
        rows.append([agent, *values, "—" if diff is None else f"{diff:.1e}"])
    return rows


def _config_rows(run: Run) -> list[tuple[str, str]]:
    m, p, c, tm = run.cfg.mission, run.cfg.protocol, run.cfg.control, run.cfg.timing
    started = run.info.get("started_unix_s")
    when = (
        time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started))
        if isinstance(started, int | float)
        else "?"
    )
    obstacles = "; ".join(
        f"({o.center_m[0]:g}, {o.center_m[1]:g}) r {o.radius_m:g} m" for o in m.obstacles
    )
    window = m.failure_window_s
    return [
        ("mission", f"{m.name} (started {when}, router {run.info.get('endpoint', '?')})"),
        ("team", f"{m.agents} agents, {p.servers} servers, threshold t = {p.threshold}"),
        ("protocol", f"privacy {p.privacy}, riccati {p.riccati}, mult {p.mult}"),
        (
            "sharing",
            f"σ = {p.state_sigma:g}, share ratio {p.share_ratio:g}, mask ratio {p.mask_ratio:g}",
        ),
        ("time", f"dt {m.dt_s:g} s, duration {m.duration_s:g} s, horizon {m.horizon} steps"),
        ("pace", "speed max" if tm.speed is None else f"{tm.speed:g}× real time"),
        ("formation", f"radius {m.formation_radius_m:g} m, cruise {m.cruise_speed_m_s:g} m/s"),
        (
            "route",
            f"A ({m.start_m[0]:g}, {m.start_m[1]:g}) → B ({m.goal_m[0]:g}, {m.goal_m[1]:g}) m",
        ),
        ("obstacles", obstacles or "none"),
        ("failure window", "none" if window is None else f"{window[0]:g}–{window[1]:g} s"),
        (
            "limits",
            f"|a| ≤ {c.accel_limit_m_s2:g} m/s² per axis, |v| ≤ {c.speed_limit_m_s:g} m/s, "
            f"d_min {c.min_separation_m:g} m",
        ),
        (
            "weights",
            f"position {c.position_weight:g}, shape {c.shape_weight:g}, effort {c.effort_weight:g}",
        ),
    ]


_STYLE = """
p.verdict { font-size: 1.1em; margin: 0.3em 0; }
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1250px; color: #222; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
td, th { border-bottom: 1px solid #ddd; padding: 0.25em 0.8em; text-align: left;
         vertical-align: top; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1.5em 0; } img { max-width: 100%; } figcaption { color: #555; }
pre { background: #f6f6f6; padding: 1em; overflow-x: auto; }
"""


def _table(header: list[str], rows: list[list[str]], *, numeric: set[int]) -> str:
    e = html.escape
    head = "".join(f"<th>{e(h)}</th>" for h in header)
    body = "\n".join(
        "<tr>"
        + "".join(
            f"<td class='num'>{e(v)}</td>" if j in numeric else f"<td>{e(v)}</td>"
            for j, v in enumerate(row)
        )
        + "</tr>"
        for row in rows
    )
    return f"<table><tr>{head}</tr>\n{body}</table>"


def render_html(run: Run, figures: list[tuple[str, str]]) -> str:
    """``report.html``: configuration, metrics tables, figures (by relative path), run.toml."""
    e = html.escape
    name = run.cfg.mission.name
    metrics_table = _table(
        ["metric", "value", "unit", "meaning"],
        [[metric_label(k), v, u, meaning] for k, v, u, meaning in _metric_rows(run.summary)],
        numeric={1},
    )
    summary = "".join(f"<p class='verdict'>{e(line)}</p>" for line in verdict(run.summary))
    effort_table = _table(
        [
            "agent",
            "encrypted [m²/s³]",
            "plaintext [m²/s³]",
            "flown [m²/s³]",
            "|enc − plain| / plain",
        ],
        _effort_rows(run.summary),
        numeric={1, 2, 3, 4},
    )
    config_table = _table(["", ""], [[k, v] for k, v in _config_rows(run)], numeric=set())
    figs = "\n".join(
        f"<figure><img src='{e(src)}' alt='{e(caption)}'>"
        f"<figcaption>{e(caption)} (<a href='{e(src)}'>{e(src)}</a>)</figcaption></figure>"
        for src, caption in figures
    )
    toml_text = (run.out / "run.toml").read_text()
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>swarmshare report: {e(name)}</title><style>{_STYLE}</style></head>
<body>
<h1>swarmshare mission “{e(name)}”</h1>
{summary}
{config_table}
<h2>Figures</h2>
{figs}
<h2>Appendix: every metric</h2>
<p>From <code>metrics.json</code> in the run folder <code>{e(str(run.out))}</code>; rebuild
this page with <code>swarmshare report {e(str(run.out))}</code>.</p>
{metrics_table}
<h3>Control effort per agent</h3>
<p>Σ‖u‖²Δt: <em>encrypted</em> over the steps with a secure control, <em>plaintext</em> the
same controller in plaintext on the same inputs and steps, <em>flown</em> after the safety
filter over every step (fallback steps in the failure window included).</p>
{effort_table}
<h2>Configuration</h2>
<details><summary>run.toml (the resolved configuration)</summary><pre>{e(toml_text)}</pre></details>
</body></html>
"""
