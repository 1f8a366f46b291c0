"""The benchmark's reporting of mission results, failed missions included."""

from __future__ import annotations

from pathlib import Path

from swarmshare.services.bench import measure

OK = {
    "step_latency_ms": {"p50": 55.0, "p99": 70.0, "max": 90.0},
    "deadline_misses": 3,
    "bytes_per_step": 150e3,
    "processes": {"server": {"cpu_ms_per_step_mean": 10.0}},
}
NO_SECURE_STEP = {**OK, "step_latency_ms": {"p50": None, "p99": None, "max": None}}
FAILED = {"error": "child processes failed: {'agent-0': 1} (see logs/)", "last_words": {}}


def test_a_failed_mission_is_reported_and_left_out_of_the_plot(tmp_path: Path) -> None:
    result = {"agents": {"6": OK, "12": NO_SECURE_STEP, "25": FAILED}, "servers": {"13": OK}}
    text = measure.render_missions(result)
    assert "agents 25" in text and "failed: child processes failed" in text
    assert "agents 6" in text and "p50    55.0 ms" in text
    path = measure.plot_scaling(result, tmp_path / "scaling.png")
    assert path.read_bytes().startswith(b"\x89PNG")


def test_each_mission_is_printed_next_to_its_target() -> None:
    """The longest matching path's target applies; each bound is checked, the unmet named."""
    fast = {
        **OK,
        "step_latency_ms": {"p50": 12.0, "p99": 30.0, "max": 40.0},
        "deadline_misses": 0,
        "secure_steps": 2400,
        "processes": {"all": {"cpu_ms_per_step": 39.0}},
    }
    text = measure.render_missions(
        {"state": fast, "beaver": OK, "state_one_core_busy": {**OK, "secure_steps": 297}},
        path=("latency",),
    )
    lines = text.splitlines()
    assert "target p50 <= 15 ms, p99 <= 35 ms, 0 misses, CPU <= 40 ms: met" in lines[1]
    assert "NOT met (p50 <= 15 ms; p99 <= 35 ms; 0 misses; CPU <= 40 ms)" in lines[3]
    assert "target >= 99 % secure: met" in lines[5]  # 297 of 300 link-up agent-steps
    few = measure.render_missions({"agents": {"50": {**OK, "secure_steps": 7}}}, ("scaling",))
    assert "target >= 95 % secure: NOT met" in few


def test_last_words_are_the_error_lines_of_the_nodes_that_died(tmp_path: Path) -> None:
    (tmp_path / "agent-0.log").write_text(
        '{"event": "start"}\nswarmshare agent: timed out waiting for nodes to be ready\n'
    )
    (tmp_path / "server-0.log").write_text('{"event": "stopped"}\n')
    assert measure.last_words(tmp_path) == {
        "agent-0": "swarmshare agent: timed out waiting for nodes to be ready"
    }


def test_a_step_costs_every_phase_something() -> None:
    """The per-process step cost flies the paper mission's first steps through the
    runtime's own sealing, opening and step code; a phase that did nothing (a message not
    opened, a step not served) would cost nothing."""
    from swarmshare.services.bench import step_cost

    result = step_cost.paper("state", steps=3)
    phases = result["ms_per_process_step"]
    assert set(phases) == set(step_cost.PHASES)
    assert all(ms > 0 for ms in phases.values()), phases
