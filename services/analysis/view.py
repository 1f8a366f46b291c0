"""The mission as Foxglove channels: a ``run.mcap`` recording of every run, and a live view.

Channels (timestamps are the mission's: its launch time plus each step's ``t_s``; live, the
time a step is seen):

=================  =======================  ===============================================
topic              schema                   what
=================  =======================  ===============================================
/mission/scene     foxglove.SceneUpdate     obstacles, the planned centre path, the
                                            formation slots at the step (public plan)
/agents/status     swarmshare.AgentStatus   per agent and step: secure / plan / fallback /
                                            offline, latency, shares, servers named, the
                                            safety filter (what the nodes publish anyway)
/log               foxglove.Log             a server named, a link cut or restored, the
                                            safety filter taking over
/eval/agents       foxglove.SceneUpdate     true positions, coloured by status
                                            (evaluation only: no node ever shares them)
/eval/steps        swarmshare.StepRecord    each agent's step record, true state included
                                            (evaluation only; the report is rebuilt from it)
=================  =======================  ===============================================

Evaluation-only channels carry ``evaluation_only = "true"`` in their metadata. The recording
also holds ``run.toml``, ``run.json`` and ``metrics.json`` as attachments, so that
:func:`unpack` makes a run folder of it again. ``swarmshare view`` (a deployed mission) has
only the public channels.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import foxglove
from foxglove.channels import LogChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    LinePrimitive,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from swarmshare.protocol.parties import agent_name
from swarmshare.services.analysis import metrics
from swarmshare.services.analysis.metrics import RunFolderError
from swarmshare.services.config import Config, check_endpoint, load_config
from swarmshare.services.mission import plan_of, team_of, timeline_of
from swarmshare.services.network.topics import Topics
from swarmshare.services.network.transport import Transport
from swarmshare.services.nodes.records import STATUSES, Progress, StepRecord

RECORDING = "run.mcap"
FRAME = "mission"
#: What a run folder holds besides the step records, attached to the recording.
ATTACHED = {"run.toml": "application/toml", "run.json": "application/json",
            "metrics.json": "application/json"}  # fmt: skip
#: Status colours (r, g, b) of :data:`services.nodes.records.STATUSES`: secure green, plan blue,
#: fallback orange, offline grey, standby (waiting to join) light grey, landed (left the team)
#: dark grey.
COLOURS = {
    "secure": (0.18, 0.63, 0.17),
    "plan": (0.12, 0.47, 0.71),
    "fallback": (1.0, 0.5, 0.05),
    "offline": (0.5, 0.5, 0.5),
    "standby": (0.75, 0.75, 0.75),
    "landed": (0.25, 0.25, 0.25),
}
AGENT_RADIUS_M = 0.15
PATH_SAMPLES = 200

STATUS_SCHEMA = {
    "type": "object",
    "title": "swarmshare.AgentStatus",
    "properties": {
        "agent": {"type": "string"},
        "step": {"type": "integer"},
        "t_s": {"type": "number"},
        "status": {"type": "string", "enum": list(STATUSES)},
        "latency_ms": {"type": ["number", "null"]},
        "shares": {"type": "integer"},
        "named": {"type": "array", "items": {"type": "integer"}},
        "safety": {"type": "string"},
        "link_up": {"type": "boolean"},
    },
    "required": ["agent", "step", "t_s", "status"],
}
STEP_SCHEMA = {
    "type": "object",
    "title": "swarmshare.StepRecord",
    "properties": {"agent": {"type": "string"}, "record": {"type": "object"}},
    "required": ["agent", "record"],
}


def public_status(agent: str, rec: StepRecord) -> dict[str, Any]:
    """An agent's status at one step, without its state."""
    return {
        "agent": agent,
        "step": rec.step,
        "t_s": rec.t_s,
        "status": rec.status,
        "latency_ms": rec.latency_ms if rec.secure is not None else None,
        "shares": rec.shares,
        "named": list(rec.wrong),
        "safety": rec.safety,
        "link_up": rec.link_up,
    }


def _json_schema(schema: dict[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(
        name=str(schema["title"]), encoding="jsonschema", data=json.dumps(schema).encode()
    )


def _pose(x: float, y: float, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0, y=0, z=0, w=1))


def _colour(name: str, alpha: float = 1.0) -> Color:
    r, g, b = COLOURS[name]
    return Color(r=r, g=g, b=b, a=alpha)


def _stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000)


class Channels:
    """The channels of one Foxglove context (a recording's, or a live server's)."""

    def __init__(self, context: foxglove.Context, *, evaluation: bool) -> None:
        self.context = context  # a context that is collected takes its sinks with it
        self.scene = SceneUpdateChannel("/mission/scene", context=context)
        self.status = foxglove.Channel(
            "/agents/status", schema=_json_schema(STATUS_SCHEMA), message_encoding="json",
            context=context,
        )  # fmt: skip
        self.log = LogChannel("/log", context=context)
        self.agents: SceneUpdateChannel | None = None
        self.steps: foxglove.Channel | None = None
        if evaluation:
            only = {"evaluation_only": "true"}
            self.agents = SceneUpdateChannel("/eval/agents", context=context, metadata=only)
            self.steps = foxglove.Channel(
                "/eval/steps", schema=_json_schema(STEP_SCHEMA), message_encoding="json",
                context=context, metadata=only,
            )  # fmt: skip


@dataclass
class Feed:
    """Turns a mission's step records (or public statuses) into messages on ``channels``."""

    cfg: Config
    channels: Channels
    last: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.plan = plan_of(self.cfg)
        self.timeline = timeline_of(self.cfg, self.plan)
        self.team = team_of(self.cfg)
        duration = self.cfg.mission.duration_s
        t = [duration * k / (PATH_SAMPLES - 1) for k in range(PATH_SAMPLES)]
        centre = self.plan.agent_refs(t)[:, :, :2].mean(axis=1)
        path = [Point3(x=float(x), y=float(y), z=0.0) for x, y in centre]
        grey = Color(r=0.4, g=0.4, b=0.4, a=0.6)
        obstacles = [
            CylinderPrimitive(
                pose=_pose(o.center_m[0], o.center_m[1], 0.25),
                size=Vector3(x=2 * o.radius_m, y=2 * o.radius_m, z=0.5),
                color=grey,
            )
            for o in self.cfg.mission.obstacles
        ]
        line = LinePrimitive(thickness=0.05, points=path, color=Color(r=0.2, g=0.2, b=0.2, a=0.8))
        # what never changes is built once, not at every step
        self.fixed = [
            SceneEntity(frame_id=FRAME, id="obstacles", cylinders=obstacles),
            SceneEntity(frame_id=FRAME, id="path", lines=[line]),
        ]

    def scene(self, t_s: float) -> SceneUpdate:
        """The public mission at ``t_s``: obstacles, planned centre path, formation slots."""
        rings = [
            SpherePrimitive(
                pose=_pose(float(p[0]), float(p[1])),
                size=Vector3(x=0.2, y=0.2, z=0.02),
                color=Color(r=0.3, g=0.3, b=0.3, a=0.5),
            )
            for p in self.slots(t_s)
        ]
        slots = SceneEntity(frame_id=FRAME, id="slots", spheres=rings)
        return SceneUpdate(entities=[*self.fixed, slots])

    def slots(self, t_s: float) -> list[tuple[float, float]]:
        """Where the agents in formation at ``t_s`` are meant to be (a leaver's, a waiting
        spare's are not slots)."""
        step = round(t_s / self.cfg.mission.dt_s)
        out = self.team.out(step)
        refs = self.timeline.at(step)
        return [(float(p[0]), float(p[1])) for i, p in enumerate(refs) if i not in out]

    def publish_scene(self, t_s: float, log_time_ns: int) -> None:
        self.channels.scene.log(self.scene(t_s), log_time=log_time_ns)

    def publish_status(self, status: dict[str, Any], log_time_ns: int) -> None:
        """One agent's public status, and the events it shows against the last one."""
        agent = str(status["agent"])
        before = self.last.get(agent)
        self.last[agent] = status
        self.channels.status.log(status, log_time=log_time_ns)
        for level, message in _events(before, status):
            log = Log(timestamp=_stamp(log_time_ns), level=level, message=message, name=agent)
            self.channels.log.log(log, log_time=log_time_ns)

    def publish_step(self, step_records: dict[str, StepRecord], log_time_ns: int) -> None:
        """Every channel for one step, from the agents' records of it."""
        if not step_records:
            return
        t_s = next(iter(step_records.values())).t_s
        self.publish_scene(t_s, log_time_ns)
        for agent, rec in sorted(step_records.items()):
            self.publish_status(public_status(agent, rec), log_time_ns)
            if self.channels.steps is not None:
                item = {"agent": agent, "record": rec.to_json()}
                self.channels.steps.log(item, log_time=log_time_ns)
        if self.channels.agents is not None:
            entities = [_agent_entity(agent, rec) for agent, rec in sorted(step_records.items())]
            self.channels.agents.log(SceneUpdate(entities=entities), log_time=log_time_ns)


def _agent_entity(agent: str, rec: StepRecord) -> SceneEntity:
    """An agent where it truly is (evaluation only), coloured by its status, labelled."""
    x, y = float(rec.x[0]), float(rec.x[1])
    size = 2 * AGENT_RADIUS_M
    body = SpherePrimitive(
        pose=_pose(x, y, AGENT_RADIUS_M),
        size=Vector3(x=size, y=size, z=size),
        color=_colour(rec.status),
    )
    label = TextPrimitive(
        pose=_pose(x, y, 3 * AGENT_RADIUS_M),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=Color(r=0, g=0, b=0, a=1),
        text=agent,
    )
    return SceneEntity(frame_id=FRAME, id=agent, spheres=[body], texts=[label])


def _events(before: dict[str, Any] | None, now: dict[str, Any]) -> list[tuple[LogLevel, str]]:
    """What changed for an agent between two statuses, worth a line in the log."""
    out: list[tuple[LogLevel, str]] = []
    newly = sorted(set(now["named"]) - set(before["named"] if before else []))
    if newly:
        out.append((LogLevel.Warning, f"step {now['step']}: named server(s) {newly}"))
    if before is None:
        return out
    if before["link_up"] and not now["link_up"]:
        out.append((LogLevel.Warning, f"step {now['step']}: link to the servers cut"))
    elif not before["link_up"] and now["link_up"]:
        out.append((LogLevel.Info, f"step {now['step']}: link to the servers restored"))
    if now["status"] == "fallback" and before["status"] != "fallback":
        out.append((LogLevel.Info, f"step {now['step']}: flying the local fallback"))
    safety = now.get("safety", "")
    if safety and safety != before.get("safety") and safety not in ("secure", "plan"):
        out.append((LogLevel.Info, f"step {now['step']}: safety filter {safety}"))
    return out


def serve(cfg: Config, port: int, *, evaluation: bool) -> tuple[Any, Feed]:
    """A Foxglove WebSocket server on ``port`` of 127.0.0.1 (0: any free port) and the feed
    that publishes to it; stop the server with ``.stop()``."""
    context = foxglove.Context()
    server = foxglove.start_server(
        name=f"swarmshare {cfg.mission.name}", host="127.0.0.1", port=port, context=context
    )
    return server, Feed(cfg, Channels(context, evaluation=evaluation))


def by_step(steps: Sequence[Sequence[StepRecord]]) -> list[dict[str, StepRecord]]:
    """Records grouped per step: ``[{agent: record}, ...]`` in step order."""
    grouped: dict[int, dict[str, StepRecord]] = {}
    for i, recs in enumerate(steps):
        for rec in recs:
            grouped.setdefault(rec.step, {})[agent_name(i)] = rec
    return [grouped[k] for k in sorted(grouped)]


def record(out: Path) -> Path:
    """Write ``out/run.mcap`` from the run folder ``out``; returns its path.

    Raises
    ------
    RunFolderError, ConfigError
        If ``run.toml``, ``run.json``, ``metrics.json`` or a step log is missing or corrupt.
    """
    cfg = load_config(out / "run.toml")
    info = metrics.read_json(out / "run.json")
    metrics.read_json(out / "metrics.json")
    steps = metrics.load_steps(out, cfg.mission.agents)
    started = info.get("started_unix_s")
    t0_ns = int(started * 1e9) if isinstance(started, int | float) else 0
    path = out / RECORDING
    context = foxglove.Context()
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=context)
    try:
        feed = Feed(cfg, Channels(context, evaluation=True))
        for step in by_step(steps):
            t_s = next(iter(step.values())).t_s
            feed.publish_step(step, t0_ns + round(t_s * 1e9))
        for name, media_type in ATTACHED.items():
            writer.attach(
                log_time=t0_ns, create_time=time.time_ns(), name=name, media_type=media_type,
                data=(out / name).read_bytes(),
            )  # fmt: skip
    finally:
        writer.close()
    return path


def unpack(recording: Path, folder: Path) -> Path:
    """Make a run folder of a recording: its attachments, each agent's step log and
    ``trajectories.csv``; returns the folder.

    Raises
    ------
    RunFolderError
        If the file is not an MCAP recording of a run.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    attached: dict[str, bytes] = {}
    items: dict[str, list[object]] = {}
    try:
        with recording.open("rb") as f:
            reader = make_reader(f)
            for attachment in reader.iter_attachments():
                attached[attachment.name] = attachment.data
            for _, _, message in reader.iter_messages(topics=["/eval/steps"]):
                item = json.loads(message.data)
                items.setdefault(str(item["agent"]), []).append(item["record"])
    except FileNotFoundError:
        raise RunFolderError(recording, "missing") from None
    except (OSError, McapError, ValueError, KeyError, TypeError) as error:
        raise RunFolderError(recording, f"not an MCAP recording of a run ({error})") from None
    missing = [name for name in ATTACHED if name not in attached]
    if missing:
        raise RunFolderError(recording, f"not a recording of a run (no {', '.join(missing)})")
    (folder / "nodes").mkdir(parents=True, exist_ok=True)
    for name in ATTACHED:
        (folder / name).write_bytes(attached[name])
    cfg = load_config(folder / "run.toml")
    names = {agent_name(i) for i in range(cfg.mission.agents)}
    for agent, objs in items.items():
        if agent not in names:
            raise RunFolderError(recording, f"step records of {agent!r}, not an agent of the run")
        try:
            recs = [StepRecord.parse(obj, cfg.mission.agents) for obj in objs]
        except ValueError as error:
            raise RunFolderError(recording, f"a step record of {agent}: {error}") from None
        lines = "".join(rec.line() for rec in sorted(recs, key=lambda r: r.step))
        (folder / "nodes" / f"{agent}.steps.jsonl").write_text(lines)
    metrics.write_trajectories(folder, metrics.load_steps(folder, cfg.mission.agents))
    return folder


class StepTail:
    """New complete lines of the agents' step logs as they are written (the live view)."""

    #: how long a step some agent has not recorded yet is held back for it (a dead agent
    #: holds no one up for longer; a busy one is seldom this late)
    HOLD_S = 2.0

    def __init__(self, out: Path, agents: int) -> None:
        self.paths = {agent_name(i): out / "nodes" / f"{agent_name(i)}.steps.jsonl"
                      for i in range(agents)}  # fmt: skip
        self.agents = agents
        self.offsets = dict.fromkeys(self.paths, 0)
        self.pending: dict[int, dict[str, StepRecord]] = {}
        self.first_seen: dict[int, float] = {}
        self.done = -1  # the last step handed on

    def poll(self, now: float, *, final: bool = False) -> list[dict[str, StepRecord]]:
        """Steps every agent has now recorded, in order (``now``: a monotonic clock, s); a
        step some agent has not recorded is handed on once it has waited :attr:`HOLD_S`,
        or at once when ``final`` (the agents have exited)."""
        for agent, path in self.paths.items():
            for rec in self._read(agent, path):
                if rec.step > self.done:
                    self.pending.setdefault(rec.step, {})[agent] = rec
                    self.first_seen.setdefault(rec.step, now)
        ready = []
        for step in sorted(self.pending):
            whole = len(self.pending[step]) == len(self.paths)
            if not (whole or final or now - self.first_seen[step] >= self.HOLD_S):
                break
            ready.append(self.pending.pop(step))
            del self.first_seen[step]
            self.done = step
        return ready

    def _read(self, agent: str, path: Path) -> list[StepRecord]:
        try:
            with path.open("rb") as f:
                if f.seek(0, 2) < self.offsets[agent]:
                    self.offsets[agent] = 0  # rewritten (a rejoining agent starts it over)
                f.seek(self.offsets[agent])
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        self.offsets[agent] += end
        out = []
        for line in data[:end].splitlines():
            try:
                out.append(StepRecord.parse(json.loads(line), self.agents))
            except ValueError:
                continue
        return out


def parse_status(data: bytes, agents: int) -> dict[str, Any] | None:
    """An agent's public status from the status topic, or ``None`` if it is not one (the
    topic is public: anyone who reaches the router may write to it)."""
    try:
        progress = Progress.parse(data, agents)
    except ValueError:
        return None
    return {
        "agent": agent_name(progress.agent),
        "step": progress.step,
        "t_s": None,
        "status": progress.status,
        "latency_ms": progress.latency_ms,
        "shares": 0,
        "named": list(progress.named),
        "safety": "",
        "link_up": progress.status != "offline",
    }


def watch(cfg: Config, connect: str | None, port: int) -> int:
    """``swarmshare view``: join a deployed mission's Zenoh, serve its public plan and the
    agents' public statuses to Foxglove until interrupted; returns the exit code.

    Raises
    ------
    ConfigError
        If ``connect`` is not a Zenoh endpoint.
    JoinError
        If the router cannot be reached.
    """
    net = cfg.network
    if connect is not None:
        check_endpoint("--connect", connect)
        net = replace(net, mode="client", connect=(connect,), listen=())
    dt = cfg.mission.dt_s

    async def go() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        transport = Transport(net, loop)
        server, feed = serve(cfg, port, evaluation=False)
        print(
            f"live view of {cfg.mission.name!r}: connect Foxglove to ws://127.0.0.1:{server.port}"
        )
        seen: list[tuple[int, float]] = []  # (step, when) of the latest status

        def on_status(_key: str, data: bytes) -> None:
            status = parse_status(data, cfg.mission.agents)
            if status is None:
                return
            status["t_s"] = status["step"] * dt
            feed.publish_status(status, time.time_ns())
            if not seen or status["step"] >= seen[0][0]:
                seen[:] = [(status["step"], time.monotonic())]

        try:
            transport.subscribe(Topics(cfg.mission.name).all("status"), on_status)
            while not stop.is_set():
                if seen:
                    step, when = seen[0]
                    t_s = min(step * dt + time.monotonic() - when, cfg.mission.duration_s)
                    feed.publish_scene(t_s, time.time_ns())
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), dt)
        finally:
            server.stop()
            transport.close()

    asyncio.run(go())
    return 0
