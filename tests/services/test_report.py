"""``swarmshare report`` and the metrics it shows: recovery time, control effort, every plot.

The run folder is synthetic but self-consistent: a fixture flies a 4-agent team in plaintext
with the paper scenario's gain (the controller the servers evaluate on shares), writes each
agent's per-step records as an agent does (a small known error on the "secure" controls, the
local fallback inside the failure window), and computes ``metrics.json`` from them with
:mod:`services.analysis.metrics`, as the launcher does at the end of a run.
"""

from __future__ import annotations

import html
import json
import shutil
import struct
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmshare.protocol.control import INPUT, agent_dynamics, stack_inputs
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.services.analysis import figures, metrics, report, runs
from swarmshare.services.cli import main
from swarmshare.services.config import Config, load_config
from swarmshare.services.launcher import prepare
from swarmshare.services.mission import fallback_of, plan_of, public_gain
from swarmshare.services.nodes.records import StepRecord
from tests.browser import open_page
from tests.tools import require

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
AGENTS = 4
WINDOW_S = (2.0, 3.5)
OVERRIDES: dict[str, object] = {
    "mission.agents": AGENTS,
    "mission.duration_s": 6.0,
    "mission.failure_window_s": list(WINDOW_S),
    "protocol.privacy": "state",
    "timing.speed": "max",
}
#: The "secure" controls are the plaintext ones plus this, per axis (m/s²).
SECURE_ERROR = 1e-7
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class Synthetic:
    """A synthetic run folder and what the fixture knows about it."""

    out: Path
    cfg: Config
    plain: list[list[np.ndarray | None]]  # per agent and step, None where no secure control
    secure: list[list[np.ndarray | None]]
    flown: list[list[np.ndarray]]
    metrics: dict[str, Any]


def _fly(cfg: Config) -> tuple[list[list[StepRecord]], list[list[np.ndarray | None]]]:
    """Per-agent records of a plaintext flight, and the plaintext controls of secure steps."""
    plan, fallback, gain = plan_of(cfg), fallback_of(cfg), public_gain(cfg)
    a, b = agent_dynamics(cfg.mission.dt_s)
    dt, horizon, limit = cfg.mission.dt_s, cfg.mission.horizon, cfg.control.accel_limit_m_s2
    x = [np.concatenate([plan.agent_refs(0.0)[0, i, :2], [0.0, 0.0]]) for i in range(AGENTS)]
    records: list[list[StepRecord]] = [[] for _ in range(AGENTS)]
    plain: list[list[np.ndarray | None]] = [[] for _ in range(AGENTS)]
    length = horizon + cfg.control.plan_steps - 1
    before: np.ndarray | None = None  # last step's plans
    for k in range(cfg.mission.steps):
        t = k * dt
        up = not WINDOW_S[0] <= t < WINDOW_S[1]
        u_all = gain @ stack_inputs(np.concatenate(x), plan.horizon_refs(k, dt, length))
        own = plan.agent_refs((k + np.arange(horizon + 1)) * dt)
        # every fifth step flies the second input of the last step's plan, as when the
        # answers came a step late
        ahead = 1 if k % 5 == 4 and before is not None else 0
        for i in range(AGENTS):
            row = INPUT * (ahead * AGENTS + i)
            source = before if ahead and before is not None else u_all
            want = source[row : row + INPUT]
            secure = want + SECURE_ERROR if up else None
            u = np.clip(
                secure if secure is not None else fallback.control(x[i], own[:, i]), -limit, limit
            )
            records[i].append(
                StepRecord(
                    step=k,
                    t_s=t,
                    x=x[i],
                    u=u,
                    secure=secure,
                    basis=(k - ahead,) * AGENTS if up else None,
                    ahead=ahead if up else 0,
                    shares=13 if up else 0,
                    latency_ms=40.0 + 10.0 * np.sin(k) if up else 0.0,
                    link_up=up,
                    safety="secure" if k % 17 else "adjusted",
                )
            )
            plain[i].append(want if up else None)
        before = u_all if up else None
        x = [a @ x[i] + b @ records[i][-1].u for i in range(AGENTS)]
    return records, plain


def _write_nodes(cfg: Config, out: Path, records: list[list[StepRecord]]) -> None:
    nodes = out / "nodes"
    nodes.mkdir()
    for i, recs in enumerate(records):
        (nodes / f"{agent_name(i)}.steps.jsonl").write_text("".join(r.line() for r in recs))
        result = {"node": agent_name(i), "bytes_sent": 5000, "setup_bytes": 1000, "faults": {}}
        (nodes / f"{agent_name(i)}.json").write_text(json.dumps(result))
    for j in range(cfg.protocol.servers):
        result = {
            "node": server_name(j),
            "bytes_sent": 9000,
            "setup_bytes": 3000,
            "rounds": 80,
            "setup_rounds": 20,
            "faults": {"round_stale": 1},
        }
        (nodes / f"{server_name(j)}.json").write_text(json.dumps(result))


def make_run_folder(folder: Path) -> Synthetic:
    """A run folder of a short flight in ``folder``/run, made in this process."""
    out = folder / "run"
    out.mkdir()
    cfg, _ = prepare(load_config(PAPER, OVERRIDES), out, None)  # keys, run.toml, run.json
    records, plain = _fly(cfg)
    _write_nodes(cfg, out, records)
    summary = metrics.write(cfg, out)
    secure = [[r.secure for r in rs] for rs in records]
    flown = [[r.u for r in rs] for rs in records]
    return Synthetic(out, cfg, plain, secure, flown, summary)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Synthetic:
    return make_run_folder(tmp_path_factory.mktemp("report"))


@pytest.fixture(scope="module")
def built(run: Synthetic) -> Path:
    return report.build(run.out)


# -- metrics ----------------------------------------------------------------------------------


def test_control_nmse_sees_the_known_error(run: Synthetic) -> None:
    plain = [u for us in run.plain for u in us if u is not None]
    want = len(plain) * INPUT * SECURE_ERROR**2 / sum(float(u @ u) for u in plain)
    assert run.metrics["control_nmse"] == pytest.approx(want, rel=1e-6)


def test_control_effort_per_agent(run: Synthetic) -> None:
    dt = run.cfg.mission.dt_s
    effort = run.metrics["control_effort"]
    assert sorted(effort) == [agent_name(i) for i in range(AGENTS)]
    for i in range(AGENTS):
        got = effort[agent_name(i)]
        secure = [u for u in run.secure[i] if u is not None]
        plain = [u for u in run.plain[i] if u is not None]
        assert len(secure) < len(run.flown[i])  # the window's steps have no secure control
        assert got["encrypted"] == pytest.approx(sum(float(u @ u) for u in secure) * dt)
        assert got["plaintext"] == pytest.approx(sum(float(u @ u) for u in plain) * dt)
        assert got["flown"] == pytest.approx(sum(float(u @ u) for u in run.flown[i]) * dt)
        assert got["encrypted"] != got["plaintext"]


def test_recovery_metrics_are_in_metrics_json(run: Synthetic) -> None:
    # the plaintext team never leaves its shape by a centimetre: the floor, recovered at once
    assert run.metrics["recovery_level_m"] == metrics.RECOVERY_FLOOR_M
    assert run.metrics["recovery_time_s"] == 0.0


#: Step times of the recovery examples, 0 to 9.9 s.
T_S = np.round(np.arange(100) * 0.1, 10)


def _ramp_down(start_s: float, peak_m: float, zero_s: float) -> np.ndarray:
    """Shape error: 15 mm before the window (4–6 s), ``peak_m`` in it, then linear to 0."""
    shape = np.where(T_S < 4.0, 0.015, peak_m)
    after = np.greater_equal(T_S, start_s)
    shape[after] = peak_m * np.clip(1 - (T_S[after] - start_s) / (zero_s - start_s), 0, None)
    return shape


def test_recovery_time_from_a_known_curve() -> None:
    # 0.1 m at 6 s down to 0 at 8.05 s: under 15 mm (the pre-failure max) from 7.74 s on,
    # so at the 7.8 s step
    level, recovered = metrics.recovery(T_S, _ramp_down(6.0, 0.1, 8.05), (4.0, 6.0))
    assert level == pytest.approx(0.015)
    assert recovered == pytest.approx(1.8)


def test_recovery_ignores_a_brief_dip() -> None:
    shape = _ramp_down(6.0, 0.1, 8.05)
    shape[np.isclose(T_S, 6.5)] = 0.001  # one step under the level, then up again
    _, recovered = metrics.recovery(T_S, shape, (4.0, 6.0))
    assert recovered == pytest.approx(1.8)


def test_recovery_level_has_a_floor() -> None:
    shape = np.where((T_S >= 4.0) & (T_S < 6.5), 0.05, 1e-9)
    level, recovered = metrics.recovery(T_S, shape, (4.0, 6.0))
    assert level == metrics.RECOVERY_FLOOR_M
    assert recovered == pytest.approx(0.5)


def test_recovery_none_without_window_or_recovery() -> None:
    assert metrics.recovery(T_S, np.zeros_like(T_S), None) == (None, None)
    level, recovered = metrics.recovery(T_S, np.where(T_S < 4.0, 0.0, 0.05), (4.0, 6.0))
    assert (level, recovered) == (metrics.RECOVERY_FLOOR_M, None)
    _, inside = metrics.recovery(T_S, np.zeros_like(T_S), (9.0, 12.0))  # run ends in the window
    assert inside is None


# -- the report -------------------------------------------------------------------------------


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_every_plot_is_a_png(run: Synthetic, built: Path) -> None:
    assert built == run.out / report.REPORT_NAME
    names = [name for name, _, _ in figures.FIGURES]
    assert len(names) == 7
    for name in names:
        path = run.out / report.PLOTS_DIR / name
        width, height = _png_size(path)
        assert width >= 800 and height >= 300, name
        assert path.stat().st_size > 20_000, f"{name} is nearly empty"


def test_html_shows_every_plot_and_metric(run: Synthetic, built: Path) -> None:
    page = built.read_text()
    for name, caption, _ in figures.FIGURES:
        assert f"src='{report.PLOTS_DIR}/{name}'" in page
        assert caption in page
    m = run.metrics
    for key in (
        "formation_error_rms_m",
        "formation_error_max_m",
        "shape_error_rms_m",
        "min_pair_distance_m",
        "min_obstacle_clearance_m",
        "control_nmse",
        "recovery_level_m",
        "recovery_time_s",
    ):
        label = report.metric_label(key)
        assert f"<td>{label}</td><td class='num'>{report.format_value(m[key])}</td>" in page, key
    assert f"<td class='num'>{report.format_value(m['step_latency_ms']['p99'])}</td>" in page
    for agent, kinds in m["control_effort"].items():
        row = "".join(
            f"<td class='num'>{report.format_value(kinds[k])}</td>"
            for k in ("encrypted", "plaintext", "flown")
        )
        assert f"<td>{agent}</td>{row}" in page
    assert "2–3.5 s" in page  # the failure window, from run.toml
    assert f"{AGENTS} agents, 13 servers" in page
    assert "[mission]" in page  # the resolved run.toml itself


def test_metrics_added_later_are_shown(run: Synthetic) -> None:
    loaded = runs.load_run(run.out)
    summary = {**loaded.summary, "disclosures": {"agent-0": {"alerts": 3}}, "gap_m": 0.25}
    page = report.render_html(replace(loaded, summary=summary), [])
    assert "<td>disclosures › agent-0 › alerts</td><td class='num'>3</td><td></td>" in page
    assert "<td>gap m</td><td class='num'>0.25</td><td>m</td>" in page


def test_the_page_leads_with_the_verdict_then_the_figures_then_every_metric(
    run: Synthetic, built: Path
) -> None:
    page = built.read_text()
    lines = report.verdict(run.metrics)
    m = run.metrics
    agent_steps = m["steps"] * AGENTS
    assert lines[0].startswith("No collision (closest pair ")
    assert f"{m['secure_steps']:,} of {agent_steps:,} agent-steps" in lines[1]
    assert f"Formation error RMS {100 * m['formation_error_rms_m']:.1f} cm" in lines[2]
    assert lines[-1] == "No server was named for wrong shares."
    first = [page.index(f"<p class='verdict'>{html.escape(line)}</p>") for line in lines]
    assert first == sorted(first)
    assert first[-1] < page.index("<figure>") < page.index("Appendix: every metric")
    named = report.verdict({**m, "servers_flagged": [3, 7], "collisions": 2})
    assert named[0].startswith("2 collision(s)") and named[-1].endswith(": 3, 7.")
    events = [
        {"at_s": 18.0, "leave": 4, "level_m": 0.01, "reformed_s": 3.3},
        {"at_s": 28.0, "leave": 1, "level_m": 0.01, "reformed_s": None},
    ]
    left = report.verdict({**m, "events": events, "landed_steps": 100})
    assert left[1] == (
        "Agent 4 left at 18 s, the others re-formed 3.3 s later; "
        "agent 1 left at 28 s, the others were not re-formed by the end."
    )
    assert f"of {agent_steps - 100:,} agent-steps" in left[2]
    assert left[2].endswith("; 100 more were on the ground after leaving the team.")


# -- the command line -------------------------------------------------------------------------

_REPORT_FILES = shutil.ignore_patterns(report.PLOTS_DIR, report.REPORT_NAME)


def test_cli_rebuilds_the_report(
    run: Synthetic, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = shutil.copytree(run.out, tmp_path / "run", ignore=_REPORT_FILES)
    assert main(["report", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"report: {out / report.REPORT_NAME}"
    assert all((out / report.PLOTS_DIR / name).is_file() for name, _, _ in figures.FIGURES)


def _corrupt_steps(out: Path) -> str:
    path = out / "nodes" / "agent-1.steps.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([*lines[:5], lines[5][:30], *lines[6:]]) + "\n")
    return "agent-1.steps.jsonl: line 6 is not JSON"


def _wrong_record(out: Path) -> str:
    path = out / "nodes" / "agent-2.steps.jsonl"
    lines = path.read_text().splitlines()
    rec = json.loads(lines[3])
    rec["x"] = [1.0, 2.0]
    lines[3] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    return "agent-2.steps.jsonl: line 4: x is not a list of 4 numbers"


def _drop(name: str) -> Any:
    def drop(out: Path) -> str:
        (out / name).unlink()
        return f"{out / name}: missing"

    return drop


def _garble(name: str) -> Any:
    def garble(out: Path) -> str:
        (out / name).write_text("{not json")
        return f"{out / name}: not readable as JSON"

    return garble


def _short_csv(out: Path) -> str:
    path = out / "trajectories.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")  # one agent's row of the last step gone
    return "trajectories.csv: expected 8 numbers per row, one row per agent and step"


BROKEN = {
    "corrupt-steps": _corrupt_steps,
    "wrong-record": _wrong_record,
    "missing-steps": _drop("nodes/agent-3.steps.jsonl"),
    "missing-metrics": _drop("metrics.json"),
    "corrupt-metrics": _garble("metrics.json"),
    "corrupt-run-json": _garble("run.json"),
    "missing-trajectories": _drop("trajectories.csv"),
    "short-trajectories": _short_csv,
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_cli_names_the_broken_file(
    run: Synthetic, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    out = shutil.copytree(run.out, tmp_path / "run", ignore=_REPORT_FILES)
    expected = BROKEN[case](out)
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("swarmshare report: ")
    assert expected in err
    assert not (out / report.PLOTS_DIR).exists()  # checked before anything is drawn


@pytest.mark.parametrize("what", ["empty-folder", "no-folder", "a-file"])
def test_cli_rejects_what_is_not_a_run_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], what: str
) -> None:
    target = tmp_path / "x"
    if what == "empty-folder":
        target.mkdir()
    elif what == "a-file":
        target.write_text("hello")
    assert main(["report", str(target)]) == 2
    reasons = {
        "empty-folder": "not a run folder (no run.json; 'swarmshare run --out DIR' writes one)",
        "no-folder": "no such folder",
        "a-file": "not a folder",
    }
    assert capsys.readouterr().err.strip() == f"swarmshare report: {target}: {reasons[what]}"


def test_cli_evaluates_results_collected_from_a_deployment(
    run: Synthetic, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Only ``nodes/`` from the machines (or compose's results volume) and a node's config:
    ``report --config`` computes the same metrics the launcher did, then the report."""
    out = tmp_path / "collected"
    shutil.copytree(run.out / "nodes", out / "nodes")
    config = tmp_path / "node.toml"
    config.write_text((run.out / "run.toml").read_text())
    assert main(["report", str(out), "--config", str(config)]) == 0
    printed = capsys.readouterr().out
    assert f"results: {out / 'metrics.json'}" in printed and "logs in" not in printed
    assert printed.strip().endswith(f"report: {out / report.REPORT_NAME}")
    assert json.loads((out / "metrics.json").read_text()) == run.metrics
    info = json.loads((out / "run.json").read_text())
    assert info["mission"] == run.cfg.mission.name and info["started_unix_s"] is None
    assert (out / report.REPORT_NAME).is_file()


def test_cli_says_what_a_collected_folder_lacks(
    run: Synthetic, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "node.toml"
    config.write_text((run.out / "run.toml").read_text())
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty), "--config", str(config)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"swarmshare report: {empty}: no nodes/ folder: copy every node's results folder "
        "(nodes/) here first"
    )
    partial = tmp_path / "partial"
    shutil.copytree(run.out / "nodes", partial / "nodes")
    (partial / "nodes" / "agent-2.steps.jsonl").unlink()
    assert main(["report", str(partial), "--config", str(config)]) == 2
    assert "agent-2.steps.jsonl: missing" in capsys.readouterr().err


# -- the report in a real browser ---------------------------------------------------------------


def test_the_report_renders_in_a_browser_with_every_figure_and_no_error(
    run: Synthetic, built: Path
) -> None:
    require("chromium")
    page = open_page(built)
    assert page.errors == []
    assert len(page.images) == len(figures.FIGURES)
    for image in page.images:
        assert image["complete"] and image["naturalWidth"] > 300, image
    assert page.text.startswith(f"swarmshare mission “{run.cfg.mission.name}”")
    first = report.verdict(run.metrics)[0]
    assert page.text.index(first) < page.text.index("Appendix: every metric")
    assert "formation error rms m" in page.text
    assert page.screenshot_png.startswith(PNG_SIGNATURE)


def test_cpu_per_step_leaves_the_setup_out() -> None:
    """A server that spent 6 s setting up and 4 s flying 400 steps costs 10 ms a step, not
    25; ``all`` sums the mission's CPU per step over every process."""
    nodes = {
        "server-0": {"cpu_s": 10.0, "setup_cpu_s": 6.0, "max_rss_mb": 600.0},
        "server-1": {"cpu_s": 12.0, "setup_cpu_s": 6.0, "max_rss_mb": 640.0},
        "agent-0": {"cpu_s": 5.0, "setup_cpu_s": 1.0, "max_rss_mb": 300.0},
    }
    got = metrics.processes(nodes, steps=400)
    assert got["server"]["cpu_ms_per_step_mean"] == pytest.approx(12.5)
    assert got["server"]["setup_cpu_s_mean"] == pytest.approx(6.0)
    assert got["agent"]["cpu_ms_per_step_mean"] == pytest.approx(10.0)
    assert got["all"]["cpu_ms_per_step"] == pytest.approx(10.0 + 15.0 + 10.0)
