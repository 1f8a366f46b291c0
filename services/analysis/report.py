"""``swarmshare report``: the plots and ``report.html`` of a run folder.

Everything is rebuilt from what a run leaves behind (:mod:`services.analysis.runs`). The
figures (:mod:`services.analysis.figures`, which needs the ``plots`` extra) are written as
PNG to ``DIR/plots/`` and shown by ``DIR/report.html`` with the metrics table and the
configuration; :func:`verdict` sums a run up in a few sentences.
"""

from __future__ import annotations

import html
import time
from pathlib import Path
from typing import Any

from swarmshare.services.analysis import metrics
from swarmshare.services.analysis.metrics import RunFolderError
from swarmshare.services.analysis.runs import Run, load_run
from swarmshare.services.config import Config
from swarmshare.services.extras import needed

REPORT_NAME = "report.html"
PLOTS_DIR = "plots"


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
        As :func:`services.analysis.runs.load_run`.
    MissingExtra
        Without the ``plots`` extra (matplotlib).
    """
    run = load_run(out)
    with needed("plots", "the report's figures"):
        from swarmshare.services.analysis.figures import DPI, FIGURES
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
    "landed_steps": ("agent-steps on the ground after leaving the team", ""),
    "standby_steps": ("agent-steps waiting at the standby spot to join the team", ""),
    "events": ("each leave or join, and how long after it the team was re-formed", "s"),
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


def _event_text(event: dict[str, Any]) -> str:
    """``agent 4 left at 18 s, the others re-formed 3.3 s later``."""
    back = event.get("reformed_s")
    after = "were not re-formed by the end" if back is None else f"re-formed {back:.1f} s later"
    if event.get("join") is not None:
        return f"agent {event['join']} joined at {event['at_s']:g} s, the team {after}"
    return f"agent {event['leave']} left at {event['at_s']:g} s, the others {after}"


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
    events = summary.get("events") or []
    if events:
        text = "; ".join(_event_text(e) for e in events)
        out.append(text[0].upper() + text[1:] + ".")
    secure = int(summary.get("secure_steps", 0))
    plan = int(summary.get("secure_steps_from_plan", 0))
    misses = int(summary.get("deadline_misses", 0))
    landed = int(summary.get("landed_steps", 0))
    standby = int(summary.get("standby_steps", 0))
    agent_steps -= landed + standby  # out of the team: on the ground, or waiting to join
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
        if standby:
            parts.append(f"{standby:,} more were waiting to join the team")
        if landed:
            parts.append(f"{landed:,} more were on the ground after leaving the team")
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
