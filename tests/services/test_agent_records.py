"""The agents' step records and public progress (services.nodes.records), and what a
restarted agent reads back of its earlier steps (services.nodes.agent.previous_records)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmshare.services.nodes.agent import previous_records
from swarmshare.services.nodes.records import Progress, Status, StepRecord

AGENTS = 3


def _rec(step: int, **changes: Any) -> StepRecord:
    return replace(
        StepRecord(step, step / 10, np.arange(4.0), np.ones(2), None, None, 2.5, True), **changes
    )


def test_a_record_reads_back_as_written() -> None:
    rec = _rec(
        7,
        secure=np.array([0.25, -1.0 / 3.0]),
        basis=(7, 6, 7),
        ahead=1,
        wrong=(4,),
        left_out=(2, 9),
        alerts=(1,),
        bearings=(1, 2),
        held_bearings=(2,),
        separation_read=True,
        safety="adjusted",
        agent_down=True,
    )
    again = StepRecord.parse(json.loads(rec.line()), AGENTS)
    assert again.to_json() == rec.to_json()
    assert again.status == "plan"
    assert again.secure is not None and again.secure[1] == -1.0 / 3.0  # exact through JSON


def test_what_flew_follows_the_record() -> None:
    secure = np.zeros(2)
    assert _rec(3, secure=secure, basis=(3,) * AGENTS).status == "secure"
    assert _rec(3, secure=secure, basis=(2,) * AGENTS, ahead=1).status == "plan"
    assert _rec(3).status == "fallback"
    assert _rec(3, link_up=False).status == "offline"


def test_a_record_of_an_older_run_reads_with_defaults() -> None:
    old = {k: v for k, v in _rec(2).to_json().items() if k in ("step", "t_s", "x", "u")}
    old |= {"secure": None, "basis": None, "latency_ms": 1.0, "link_up": False}
    rec = StepRecord.parse(old, AGENTS)
    assert (rec.ahead, rec.wrong, rec.safety, rec.agent_down) == (0, (), "", False)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"x": [1.0, 2.0]}, "x is not a list of 4 numbers"),
        ({"u": [1.0, True]}, "u is not a list of 2 numbers"),
        ({"secure": [0.0, 0.0]}, "a secure control needs the basis"),
        ({"basis": [1, 2]}, "basis is not a list of 3 steps"),
        ({"basis": [1, 2, -2]}, "basis is not a list of 3 steps"),
        ({"step": -1}, "step is not a count"),
        ({"ahead": 9}, "ahead is not a step count in [0, step]"),
        ({"wrong": ["4"]}, "wrong is not a list of non-negative integers"),
        ({"link_up": 1}, "link_up is not true or false"),
        ({"latency_ms": "fast"}, "latency_ms is not a number"),
        ({"why": 3}, "why is not text or null"),
        ({"safety": None}, "safety is not text"),
    ],
)
def test_a_wrong_record_is_refused_naming_the_field(change: dict[str, Any], reason: str) -> None:
    with pytest.raises(ValueError, match=reason.replace("[", r"\[")):
        StepRecord.parse(_rec(2).to_json() | change, AGENTS)


def test_a_record_lacking_a_field_is_refused() -> None:
    obj = _rec(2).to_json()
    del obj["link_up"], obj["x"]
    with pytest.raises(ValueError, match="lacks x, link_up"):
        StepRecord.parse(obj, AGENTS)
    with pytest.raises(ValueError, match="not a JSON object"):
        StepRecord.parse([1, 2], AGENTS)


def test_a_line_cut_short_by_a_kill_ends_the_records(tmp_path: Path) -> None:
    path = tmp_path / "agent-0.steps.jsonl"
    text = "".join(_rec(k).line() for k in range(4))
    path.write_text(text[: -len(_rec(3).line()) // 2])
    assert [r.step for r in previous_records(path, AGENTS)] == [0, 1, 2]


def test_no_file_means_no_earlier_steps(tmp_path: Path) -> None:
    assert previous_records(tmp_path / "missing.jsonl", AGENTS) == []


def test_a_line_that_is_not_a_record_ends_the_records(tmp_path: Path) -> None:
    path = tmp_path / "agent-0.steps.jsonl"
    path.write_text(_rec(0).line() + "[1, 2]\n" + _rec(2).line())
    assert [r.step for r in previous_records(path, AGENTS)] == [0]


def test_an_agent_s_progress_reads_back_as_published() -> None:
    progress = Progress(2, 30, 400, "plan", 41.257, {"secure": 20, "plan": 3}, (4,))
    back = Progress.parse(progress.encode(), AGENTS)
    everything: dict[Status, int] = {
        "secure": 20,
        "plan": 3,
        "fallback": 0,
        "offline": 0,
        "standby": 0,
        "landed": 0,
    }
    assert back == replace(progress, latency_ms=41.26, counts=everything)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"\xff", "not JSON"),
        (b'{"node": "agent-3", "step": 1}', "node is not an agent of the team"),
        (b'{"node": "agent-01", "step": 1}', "node is not an agent of the team"),
        (b'{"node": "agent-1", "step": 1, "counts": {"won": 3}}', "counts is not a count"),
        (b'{"node": "agent-1", "step": 1, "latency_ms": true}', "latency_ms is not a number"),
    ],
)
def test_a_progress_that_is_not_one_is_refused_naming_why(data: bytes, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        Progress.parse(data, AGENTS)
