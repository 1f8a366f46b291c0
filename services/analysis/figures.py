"""The report's figures: the paper's figs. 8–13 and the secure latency (needs the ``plots``
extra, matplotlib).

Each is drawn on a bare :class:`matplotlib.figure.Figure` (Agg canvas, no pyplot state) from
a read run folder (:class:`services.analysis.runs.Run`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.ticker import LogLocator, MaxNLocator, NullFormatter, ScalarFormatter

from swarmshare.services.analysis.metrics import FloatArray
from swarmshare.services.analysis.runs import Run
from swarmshare.services.config import Config
from swarmshare.services.mission import plan_of, team_of
from swarmshare.services.vehicles.safety import safety_of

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
    slotted = fl.slotted
    for k, whole in ((k, g) for k in range(0, len(fl.t_s), every) for g in groups):
        g = whole[slotted[k, whole]]  # the agents in formation: leavers drop out
        if not len(g):
            continue
        ax.add_patch(
            Polygon(
                fl.pos_m[k, g],
                closed=True,
                fill=False,
                ec="0.25",
                lw=0.8,
                label=f"formation every {SNAPSHOT_S:g} s" if k == 0 and whole[0] == 0 else None,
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
    team = team_of(run.cfg)
    marks = [(v.agent, v.step, "X", "leaves") for v in team.leaves]
    marks += [(v.agent, v.landed, "v", "lands") for v in team.leaves]
    marks += [(j.agent, j.step, "P", "joins") for j in team.joins]
    labelled: set[str] = set()
    for agent, k, marker, what in marks:
        k = min(k, len(fl.t_s) - 1)
        ax.plot(
            *fl.pos_m[k, agent],
            marker=marker,
            ms=9,
            color=colours[agent],
            mec="k",
            ls="",
            zorder=4,
            label=None if what in labelled else f"an agent {what}",
        )
        labelled.add(what)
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
        adjusted = np.array([rec.safety != "secure" for rec in run.steps[i]], dtype=bool)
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
    rms = np.sqrt(np.nanmean(error**2, axis=1))
    top.plot(fl.t_s, rms, color="tab:blue", label="RMS over the agents in formation")
    top.plot(
        fl.t_s, np.nanmax(error, axis=1), color="tab:blue", lw=0.8, ls="--", label="worst agent"
    )
    _mark_events(top, run)
    _mark_events(mid, run, reformed=True)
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
        [sum(recs[k].link_up for recs in run.steps if k < len(recs)) for k in range(len(fl.t_s))]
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


def _mark_events(ax: Axes, run: Run, *, reformed: bool = False) -> None:
    """A line at each leave or join of ``mission.events`` (and, with ``reformed``, one where
    the new team's shape is back under its level around its own slots)."""
    events = run.summary.get("events") or []
    for n, event in enumerate(events):
        at = float(event["at_s"])
        ax.axvline(at, color="tab:red", lw=1, ls="--", label="the team changes" if n == 0 else None)
        what = (
            f"agent {event['join']} joins" if "join" in event else f"agent {event['leave']} leaves"
        )
        ax.annotate(
            what,
            (at, 1),
            xycoords=("data", "axes fraction"),
            xytext=(3, -10),
            textcoords="offset points",
            fontsize=7,
            color="tab:red",
        )
        back = event.get("reformed_s")
        if reformed and back is not None:
            ax.axvline(
                at + float(back),
                color="tab:red",
                lw=1.2,
                label="re-formed (its time after the leave)" if n == 0 else None,
            )
            ax.annotate(
                f"{float(back):.1f} s",
                (at + float(back), 0),
                xycoords=("data", "axes fraction"),
                xytext=(3, 4),
                textcoords="offset points",
                fontsize=7,
                color="tab:red",
            )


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
    slotted = fl.slotted  # a leaver's way out and landing are not formation flight
    error = np.where(slotted, error, 0.0)
    norm = Normalize(vmin=0.0, vmax=max(float(np.max(error)), 1e-6))
    dots = ax.scatter(
        fl.pos_m[:, :, 0][slotted],
        fl.pos_m[:, :, 1][slotted],
        c=error[slotted],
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
        np.array([(r.t_s, r.latency_ms) for r in recs if r.secure is not None])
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
