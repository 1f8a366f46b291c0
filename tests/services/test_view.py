"""``run.mcap`` read back with the ``mcap`` reader, the report rebuilt from it alone, the live
view's step tail and the public status parser.

The run folder is test_report's synthetic, self-consistent one (a 4-agent team with a
failure window).
"""

from __future__ import annotations

import itertools
import json
import re
import shutil
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import pytest
from mcap.reader import make_reader

from swarmshare.protocol.parties import agent_name
from swarmshare.services.analysis import figures, metrics, report, view
from swarmshare.services.cli import main
from swarmshare.services.config import load_config
from swarmshare.services.nodes.records import StepRecord
from tests.services.test_report import AGENTS, Synthetic, run

__all__ = ["run"]

PUBLIC = ("/mission/scene", "/agents/status", "/log")
EVALUATION = ("/eval/agents", "/eval/steps")


@pytest.fixture(scope="module")
def recording(run: Synthetic, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = shutil.copytree(run.out, tmp_path_factory.mktemp("view") / "run")
    return view.record(out)


def _read(
    path: Path,
) -> tuple[dict[str, Any], dict[str, list[tuple[int, bytes]]], dict[str, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {
            c.topic: {
                "encoding": c.message_encoding,
                "schema": summary.schemas[c.schema_id].name,
                "metadata": dict(c.metadata),
            }
            for c in summary.channels.values()
        }
        messages: dict[str, list[tuple[int, bytes]]] = {}
        for _, channel, message in reader.iter_messages(log_time_order=True):
            messages.setdefault(channel.topic, []).append((message.log_time, message.data))
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return channels, messages, attachments


def test_every_channel_has_its_schema_count_and_time_range(
    run: Synthetic,
    recording: Path,
) -> None:
    channels, messages, attachments = _read(recording)
    assert channels == {
        "/mission/scene": {
            "encoding": "protobuf",
            "schema": "foxglove.SceneUpdate",
            "metadata": {},
        },
        "/agents/status": {"encoding": "json", "schema": "swarmshare.AgentStatus", "metadata": {}},
        "/log": {"encoding": "protobuf", "schema": "foxglove.Log", "metadata": {}},
        "/eval/agents": {
            "encoding": "protobuf",
            "schema": "foxglove.SceneUpdate",
            "metadata": {"evaluation_only": "true"},
        },
        "/eval/steps": {
            "encoding": "json",
            "schema": "swarmshare.StepRecord",
            "metadata": {"evaluation_only": "true"},
        },
    }
    steps = metrics.load_steps(run.out, AGENTS)
    n = run.cfg.mission.steps
    assert [len(messages[t]) for t in ("/mission/scene", "/eval/agents")] == [n, n]
    assert [len(messages[t]) for t in ("/agents/status", "/eval/steps")] == [n * AGENTS] * 2
    t0 = round(json.loads((run.out / "run.json").read_text())["started_unix_s"] * 1e9)
    dt_ns = round(run.cfg.mission.dt_s * 1e9)
    for topic in PUBLIC[:2] + EVALUATION:
        times = [t for t, _ in messages[topic]]
        assert abs(times[0] - t0) <= 1 and abs(times[-1] - (t0 + (n - 1) * dt_ns)) <= 1, topic
    # the status channel is each step record less the state, in step order
    statuses = [json.loads(data) for _, data in messages["/agents/status"]]
    expected = [
        view.public_status(agent_name(i), rec) for k in range(n) for i, rec in
        enumerate(recs[k] for recs in steps)
    ]  # fmt: skip
    assert statuses == expected
    assert all("x" not in s and "u" not in s for s in statuses)
    records = [json.loads(data) for _, data in messages["/eval/steps"]]
    assert sorted((r["agent"], r["record"]["step"]) for r in records) == sorted(
        (agent_name(i), rec.step) for i, recs in enumerate(steps) for rec in recs
    )
    assert [r["record"] for r in records if r["agent"] == agent_name(0)] == [
        rec.to_json() for rec in steps[0]
    ]
    # the failure window cuts and restores every agent's link: a log line each; the others
    # say when the safety filter changed a control
    logs = [data for _, data in messages["/log"]]
    assert sum(b"link to the servers cut" in d for d in logs) == AGENTS
    assert sum(b"link to the servers restored" in d for d in logs) == AGENTS
    adjusted = sum(
        1
        for recs in steps
        for before, rec in itertools.pairwise(recs)
        if rec.safety != before.safety and rec.safety != "secure"
    )
    assert sum(b"safety filter" in d for d in logs) == adjusted == len(logs) - 2 * AGENTS
    for name in ("run.toml", "run.json", "metrics.json"):
        assert attachments[name] == (run.out / name).read_bytes()


def test_statuses_name_what_flew(run: Synthetic) -> None:
    recs = [r for recs in metrics.load_steps(run.out, AGENTS) for r in recs]
    seen = {r.status for r in recs}
    assert seen == {"secure", "plan", "offline"}  # the synthetic run has no deadline miss
    window = [r for r in recs if not r.link_up]
    assert window and all(r.status == "offline" for r in window)


def test_the_report_is_rebuilt_from_the_recording_alone(
    run: Synthetic,
    recording: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    alone = tmp_path / "run.mcap"
    shutil.copy(recording, alone)
    assert main(["report", str(alone)]) == 0
    folder = tmp_path / "run-report"
    assert capsys.readouterr().out.strip() == f"report: {folder / report.REPORT_NAME}"
    assert json.loads((folder / "metrics.json").read_text()) == run.metrics
    assert (folder / "trajectories.csv").read_text() == (run.out / "trajectories.csv").read_text()
    for i in range(AGENTS):
        name = f"nodes/{agent_name(i)}.steps.jsonl"
        assert [json.loads(line) for line in (folder / name).read_text().splitlines()] == [
            json.loads(line) for line in (run.out / name).read_text().splitlines()
        ]
    assert all((folder / report.PLOTS_DIR / name).is_file() for name, _, _ in figures.FIGURES)


@pytest.mark.parametrize("what", ["missing", "not-mcap", "no-attachments", "foreign", "bad-record"])
def test_report_names_what_is_wrong_with_a_recording(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    run: Synthetic,
) -> None:
    path = tmp_path / "x.mcap"
    reason = "missing"
    if what == "not-mcap":
        path.write_bytes(b"hello, not an mcap file")
        reason = "not an MCAP recording of a run"
    elif what == "no-attachments":
        context = foxglove.Context()
        with foxglove.open_mcap(path, context=context):
            pass
        reason = "not a recording of a run (no run.toml, run.json, metrics.json)"
    elif what in ("foreign", "bad-record"):
        # a genuine run's attachments, and one step record a crafted file adds: for an agent
        # name that would put its log outside the folder, or a record that is not one
        rec = metrics.load_steps(run.out, AGENTS)[0][0].to_json()
        agent, reason = "../../evil", "step records of '../../evil', not an agent of the run"
        if what == "bad-record":
            agent, rec, reason = "agent-1", rec | {"x": [0.0]}, "a step record of agent-1: x is"
        context = foxglove.Context()
        with foxglove.open_mcap(path, context=context) as writer:
            for name in view.ATTACHED:
                data = (run.out / name).read_bytes()
                writer.attach(log_time=0, create_time=0, name=name, media_type="x", data=data)
            channel = foxglove.Channel("/eval/steps", message_encoding="json", context=context)
            channel.log({"agent": agent, "record": rec}, log_time=0)
    assert main(["report", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"swarmshare report: {path}: {reason}"), err


def _append(path: Path, recs: list[dict[str, Any]], partial: str = "") -> None:
    with path.open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in recs) + partial)


def _rec(step: int) -> dict[str, Any]:
    return StepRecord(step, step / 10, np.zeros(4), np.zeros(2), None, None, 1.0, True).to_json()


def _steps(got: list[dict[str, StepRecord]]) -> list[tuple[int, list[str]]]:
    return [(next(iter(s.values())).step, sorted(s)) for s in got]


def test_the_step_tail_hands_on_whole_steps_in_order(tmp_path: Path) -> None:
    (tmp_path / "nodes").mkdir()
    paths = [tmp_path / "nodes" / f"{agent_name(i)}.steps.jsonl" for i in range(2)]
    tail = view.StepTail(tmp_path, 2)
    hold = view.StepTail.HOLD_S
    assert tail.poll(0.0) == []  # no file yet
    _append(paths[0], [_rec(0), _rec(1)], partial='{"step": 2, "t_')
    _append(paths[1], [_rec(0)])
    assert _steps(tail.poll(0.0)) == [(0, ["agent-0", "agent-1"])]  # step 0 only
    _append(paths[0], [], partial=json.dumps(_rec(2)).removeprefix('{"step": 2, "t_') + "\n")
    _append(paths[1], [_rec(1)])
    assert _steps(tail.poll(0.1)) == [(1, ["agent-0", "agent-1"])]
    # agent 1 is busy: however far agent 0 runs ahead, step 2 waits for it ...
    _append(paths[0], [_rec(3), _rec(4), _rec(5)])
    assert tail.poll(0.1 + hold / 2) == []
    _append(paths[1], [_rec(2), _rec(3)])
    assert _steps(tail.poll(0.1 + hold * 0.9)) == [
        (2, ["agent-0", "agent-1"]),
        (3, ["agent-0", "agent-1"]),
    ]
    # ... but a dead one holds no one up longer than the hold (4, 5 seen at 0.1 + hold / 2)
    assert tail.poll(0.1 + hold * 1.4) == []
    assert _steps(tail.poll(0.1 + hold * 1.5)) == [(4, ["agent-0"]), (5, ["agent-0"])]
    _append(paths[0], [_rec(6)])
    assert tail.poll(0.1 + hold * 2) == []
    # a rejoining agent rewrites its log from the start: nothing is handed on twice
    paths[1].write_text("".join(json.dumps(_rec(k)) + "\n" for k in range(7)))
    assert _steps(tail.poll(0.1 + hold * 2)) == [(6, ["agent-0", "agent-1"])]
    # the agents have exited: what they wrote is handed on at once
    _append(paths[0], [_rec(7)])
    assert _steps(tail.poll(0.1 + hold * 2, final=True)) == [(7, ["agent-0"])]


@pytest.mark.parametrize(
    "data",
    [
        b"not json",
        b"[]",
        b'{"node": "server-1", "step": 3}',
        b'{"node": "agent-9", "step": 3}',
        b'{"node": "agent-1", "step": -1}',
        b'{"node": "agent-1", "step": 2.5}',
        b'{"node": "agent-1", "step": 3, "status": "hacked"}',
        b'{"node": "agent-1", "step": 3, "named": ["x"]}',
        b'{"node": "agent-1", "step": 3, "latency_ms": "fast"}',
    ],
)
def test_a_public_status_that_is_not_one_is_ignored(data: bytes) -> None:
    assert view.parse_status(data, AGENTS) is None


def test_a_public_status_is_read() -> None:
    data = json.dumps(
        {
            "node": "agent-2",
            "step": 30,
            "latency_ms": 41.5,
            "status": "plan",
            "named": [4],
            "counts": {"secure": 20},
            "steps": 400,
        }
    ).encode()
    status = view.parse_status(data, AGENTS)
    assert status is not None
    assert (status["agent"], status["step"], status["status"]) == ("agent-2", 30, "plan")
    assert status["named"] == [4] and status["latency_ms"] == 41.5


def test_the_foxglove_layout_shows_the_view_s_channels() -> None:
    """docs/foxglove-layout.json: every panel it places is configured, and every topic it
    names is one the view publishes."""
    layout = json.loads((Path(__file__).parents[2] / "docs" / "foxglove-layout.json").read_text())

    def placed(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return placed(node["first"]) + placed(node["second"])

    panels = placed(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])
    text = json.dumps(layout["configById"])
    named = set(re.findall(r'"(/[a-z]+(?:/[a-z]+)?)[{"]', text.replace('\\"', '"')))
    topics = {*PUBLIC, *EVALUATION}
    assert named and named <= topics, named - topics


def test_the_scene_shows_the_slots_of_the_agents_in_formation_only() -> None:
    """``scenarios/team.toml``: six slots while the spare waits, five after agent 4 left,
    six again once the spare joined, five after agent 1 left."""
    cfg = load_config(Path(__file__).resolve().parents[2] / "scenarios" / "team.toml")
    feed = view.Feed(cfg, view.Channels(foxglove.Context(), evaluation=False))
    assert [len(feed.slots(t_s)) for t_s in (1.0, 10.0, 20.0, 30.0)] == [6, 5, 6, 5]
    feed.scene(20.0)  # and the scene is made of them
