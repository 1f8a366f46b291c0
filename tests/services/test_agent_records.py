"""What a restarted agent reads back of its earlier steps
(services.nodes.agent.previous_records)."""

from __future__ import annotations

import json
from pathlib import Path

from swarmshare.services.nodes.agent import previous_records


def test_a_line_cut_short_by_a_kill_ends_the_records(tmp_path: Path) -> None:
    path = tmp_path / "agent-0.steps.jsonl"
    lines = [json.dumps({"step": k, "x": [0.0] * 4}) for k in range(3)]
    path.write_text("\n".join(lines) + '\n{"step": 3, "x": [0.0, 1.')
    assert [r["step"] for r in previous_records(path)] == [0, 1, 2]


def test_no_file_means_no_earlier_steps(tmp_path: Path) -> None:
    assert previous_records(tmp_path / "missing.jsonl") == []


def test_a_line_that_is_not_an_object_ends_the_records(tmp_path: Path) -> None:
    path = tmp_path / "agent-0.steps.jsonl"
    path.write_text('{"step": 0}\n[1, 2]\n{"step": 2}\n')
    assert previous_records(path) == [{"step": 0}]
