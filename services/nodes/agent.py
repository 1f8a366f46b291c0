"""``swarmshare agent --id I``: one drone.

Each step it shares its true state with every server, encrypted per server; reconstructs its
own control robustly from whatever output shares arrive by its deadline; falls back to its
local controller when they do not; flies the result; and records its own trajectory for
offline evaluation.

An agent that restarts into a running mission (another agent's start token is up) rejoins at
the current step: the start time t0 comes from that token, and the built-in simulated
vehicle is rebuilt by replaying the steps the agent recorded; it held position (braking to
a hover) while the agent was down (:meth:`Agent.resume`).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import math
import statistics
import time
from collections import Counter, defaultdict
from collections.abc import Sequence, Set
from dataclasses import replace
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import Scales, agent_dynamics, formation_model, share_model
from swarmshare.protocol.errors import RemoteError
from swarmshare.protocol.messages import MODEL_BLOCK, MODEL_WEIGHTS, Answer
from swarmshare.protocol.parties import agent_name, server_name, server_party
from swarmshare.protocol.separation import quorum
from swarmshare.protocol.wire import Payload
from swarmshare.services.config import Config
from swarmshare.services.network.messaging import Tokens
from swarmshare.services.nodes.node import (
    SETUP_LOST_S,
    Node,
    StartupError,
    private_files,
    too_few_servers,
)
from swarmshare.services.nodes.pilot import Decision, Pilot, record
from swarmshare.services.nodes.records import Progress, StepRecord
from swarmshare.services.vehicles import make_vehicle
from swarmshare.services.vehicles.builtin import SimVehicle, Vehicle, sim_vehicle

FloatArray = NDArray[np.float64]

#: How long an agent waits for every node to come up before giving up: the servers' setup
#: in ``model`` privacy (triples, the gains and the plan on shares) takes
#: 10-15 s with 13 servers on 2 cores, but over two minutes with 25.
STARTUP_TIMEOUT_S = 600.0
#: Lead time between "everyone ready" and the first step, so all agents start together.
START_LEAD_S = 1.0
#: How long agents wait for missing servers once a quorum is ready.
STARTUP_GRACE_S = 15.0
#: How often model shares are re-sent to servers that are up but not yet ready.
MODEL_RESEND_S = 1.0
#: How long a starting agent looks for a running mission (start tokens have history)
#: before it announces itself ready.
REJOIN_PROBE_S = 1.0


class Agent:
    """One agent process."""

    def __init__(
        self, cfg: Config, index: int, vehicle: Vehicle | None = None, *, sharing: int = 1
    ) -> None:
        self.cfg = cfg
        self.i = index
        self.node = Node(cfg, agent_name(index), sharing=sharing)
        self.pilot = Pilot(cfg, index)
        self.steps = cfg.mission.steps
        self.vehicle = vehicle or make_vehicle(cfg, index, self.initial_state())
        self.degree = self.pilot.degree
        # Shares that decode the control and read the separation test, correcting one
        # wrong share: past this, a straggler is waited for only briefly.
        sep = quorum(self.pilot.scheme) if self.pilot.separation is not None else 0
        self.enough = min(cfg.protocol.servers, max(self.degree + 1, sep) + 2)
        self.outputs: dict[int, dict[int, Answer]] = defaultdict(dict)
        self.answered: dict[int, int] = {}  # per server, the newest step it answered
        self.behind = False  # the last step found every live server past it
        self.step = 0  # the step being flown
        self.arrived = asyncio.Event()
        servers = {server_name(j) for j in range(cfg.protocol.servers)}
        agents = {agent_name(i) for i in range(cfg.mission.agents)}
        # Signed tokens by node: acted on only while current (their session confirmed).
        self.live_tokens = Tokens(self.node.endpoint, "live", servers.__contains__)
        self.ready_tokens = Tokens(
            self.node.endpoint, "ready", (servers | agents).__contains__, keep=True
        )
        self.start_tokens = Tokens(self.node.endpoint, "start", agents.__contains__, keep=True)
        self.records: list[StepRecord] = []
        self.model_payloads: dict[str, Payload] | None = None
        self.rejoining = False
        self.steps_file: IO[str] | None = None
        self.on_ground = False  # landed after leaving the team

    def initial_state(self) -> FloatArray:
        """Where the vehicle starts: the pilot's slot at t = 0."""
        return self.pilot.initial_state()

    # -- wiring --------------------------------------------------------------------------

    async def run(self) -> None:
        """Join, wait for everyone, fly the mission, write the results."""
        node, topics = self.node, self.node.topics
        node.install_signal_handlers()
        node.transport.subscribe(topics.all("out"), self.on_output)
        node.start_greeting()
        for tokens in (self.live_tokens, self.ready_tokens, self.start_tokens):
            node.watch_tokens(tokens)
        node.transport.declare_token(node.token("live"))
        node.transport.declare(topics.inputs(node.name), block=False)
        node.transport.declare(topics.status(node.name), block=False)
        try:
            state = await self.vehicle.start()
            t0 = await self.join()
            if t0 is not None:
                first = 0
                if self.rejoining:
                    first, state = await self.resume(t0)
                await self.fly(state, t0, first=first)
        finally:
            if not self.on_ground:
                await self.vehicle.stop()
            self.write_outputs()
            node.close()

    @property
    def live_servers(self) -> set[int]:
        """Servers up now."""
        n = self.cfg.protocol.servers
        parties = (server_party(node, n) for node in self.live_tokens.current())
        return {p for p in parties if p is not None}

    @property
    def ready(self) -> dict[str, int]:
        """Nodes ready now: ``node -> ms`` of their ready announcement."""
        return {node: token.ms for node, token in self.ready_tokens.current().items()}

    @property
    def mission_t0(self) -> float | None:
        """The running mission's start time from another agent's start token, if any."""
        starts = self.start_tokens.current()
        starts.pop(self.node.name, None)
        return max(t.ms for t in starts.values()) / 1e3 if starts else None

    async def join(self) -> float | None:
        """Wait for the servers, hand them the model if needed, agree on the start time.

        An agent announces itself ready once every server is ready, or a quorum of them
        has been for :data:`STARTUP_GRACE_S` (a server that never comes up does not hold the
        mission). Every agent then computes the same start time from the *agents'* ready
        announcements, so they begin together without a coordinator, and announces it. An
        agent that sees another's start time before it announced itself (it looks for
        :data:`REJOIN_PROBE_S` first) has restarted into the running mission and takes that
        start time (:attr:`rejoining`). ``None`` if asked to stop meanwhile.

        Raises
        ------
        StartupError
            If nodes are not ready within :data:`STARTUP_TIMEOUT_S`, or, once enough were
            up, fewer servers than it needs answers from are up for :data:`SETUP_LOST_S`.
        """
        n, cfg = self.cfg.protocol.servers, self.cfg
        needed = self.degree + 1
        servers = [server_name(j) for j in range(n)]
        agents = [agent_name(i) for i in range(cfg.mission.agents)]
        started = time.monotonic()
        deadline = started + STARTUP_TIMEOUT_S
        quorum_since: float | None = None
        lost_since: float | None = None
        seen = False  # enough servers were up at some point
        announced = False
        last_model = -1e9
        while not (announced and all(a in self.ready for a in agents)):
            if self.node.stopping.is_set():
                return None
            now = time.monotonic()
            if not announced and self.mission_t0 is not None:
                # Others started without this agent's announcement of now: it restarted.
                self.rejoining = True
                ready_servers = [name for name in servers if name in self.ready]
                return self.started(self.mission_t0, servers_ready=len(ready_servers))
            if now > deadline:
                missing = [name for name in servers + agents if name not in self.ready]
                raise StartupError(f"timed out waiting for nodes to be ready: {missing}")
            ready_servers = [name for name in servers if name in self.ready]
            if len(self.live_servers) >= needed:
                lost_since, seen = None, True
            elif lost_since is None:
                # servers lost, not servers still starting (a crowded host starts slowly)
                lost_since = now if seen else None
            elif now - lost_since >= SETUP_LOST_S and not announced:
                raise too_few_servers(needed, n, self.live_servers, f"for {SETUP_LOST_S:.0f} s")
            probed = now - started >= REJOIN_PROBE_S  # a restarted agent sends no model
            if (
                probed
                and cfg.protocol.privacy == "model"
                and needed <= len(self.live_servers) != len(ready_servers)
                and now - last_model >= MODEL_RESEND_S
            ):
                self.send_model()
                last_model = now
            if len(ready_servers) >= needed and quorum_since is None:
                quorum_since = now
            waited = quorum_since is not None and now - quorum_since >= STARTUP_GRACE_S
            if not announced and probed and (len(ready_servers) == n or waited):
                self.node.transport.declare_token(self.node.token("ready"))
                announced = True
            await asyncio.sleep(0.05)
        t0 = max(self.ready[a] for a in agents) / 1e3 + START_LEAD_S
        return self.started(t0, servers_ready=len(ready_servers))

    def started(self, t0: float, *, servers_ready: int) -> float:
        """Announce the mission's start time ``t0`` (for agents that restart later)."""
        self.node.mark_setup_done()
        self.node.transport.declare_token(self.node.token("start", round(t0 * 1e3)))
        self.node.log("start", t0=t0, servers_ready=servers_ready, rejoining=self.rejoining)
        return t0

    async def resume(self, t0: float) -> tuple[int, FloatArray]:
        """The step to rejoin at and the vehicle's state there.

        The step is the next one due by the wall clock. The built-in vehicle lived in the
        process that stopped, so it is rebuilt by replaying the controls recorded in
        ``steps.jsonl`` (its wind is seeded, so the replay is exact); it flew the last one,
        then held position (braking to a hover at the acceleration limit) until now. Those
        steps are recorded as flown offline (``link_up`` false, ``agent_down`` true).

        Raises
        ------
        StartupError
            At speed ``"max"`` (steps follow no clock), with a MAVSDK vehicle (an airborne
            vehicle is not picked up again), or if the recorded steps do not replay.
        """
        cfg = self.cfg
        speed, dt = cfg.timing.speed, cfg.mission.dt_s
        if speed is None:
            raise StartupError("an agent cannot rejoin a mission flown at speed 'max'")
        if cfg.vehicle.kind != "sim":
            raise StartupError(f"an agent cannot rejoin with vehicle.kind = {cfg.vehicle.kind!r}")
        self.records = previous_records(self.steps_path(), cfg.mission.agents)
        due = math.floor((time.time() - t0) * speed / dt) + 1
        first = min(max(due, len(self.records)), self.steps)
        vehicle = self.replay()
        for k in range(len(self.records), first):
            state = vehicle.state
            brake = np.clip(-state[2:] / dt, -vehicle.accel_limit_m_s2, vehicle.accel_limit_m_s2)
            rec = record(
                k,
                k * dt,
                state,
                brake,
                Decision(brake, None, None, (), 0),
                0.0,
                False,
                "agent_down",
            )
            self.records.append(replace(rec, agent_down=True))
            vehicle.step(brake, dt)
        self.vehicle = vehicle
        self.node.log(
            "rejoin",
            first_step=first,
            recorded=sum(1 for r in self.records if not r.agent_down),
            held_steps=sum(1 for r in self.records if r.agent_down),
        )
        return first, await self.vehicle.start()

    def replay(self) -> SimVehicle:
        """A fresh built-in vehicle that has flown every recorded step again.

        Raises
        ------
        StartupError
            If the records are not steps 0, 1, ... or a replayed state differs from the
            recorded one (the file is from another mission or configuration).
        """
        vehicle = sim_vehicle(self.cfg, self.i, self.initial_state())
        for k, rec in enumerate(self.records):
            if rec.step != k or not np.allclose(vehicle.state, rec.x, rtol=0, atol=1e-9):
                raise StartupError(
                    f"{self.steps_path()}: step {k} does not replay; it is not this mission's"
                )
            vehicle.step(rec.u, self.cfg.mission.dt_s)
        return vehicle

    def steps_path(self) -> Path:
        """``DIR/nodes/<agent>.steps.jsonl``."""
        return self.cfg.files.out_dir / "nodes" / f"{self.node.name}.steps.jsonl"

    def send_model(self) -> None:
        """Share this agent's model (the owner also shares the formation weights).

        The sharing is made once: a resend must carry the *same* shares, or servers that
        missed the first copy would hold shares of a different polynomial than the rest.
        """
        if self.model_payloads is None:
            model = self.formation_model_parts()
            scales = Scales.nominal(self.pilot.formation)
            ratio = self.cfg.protocol.share_ratio
            shares = share_model(model, self.pilot.scheme, self.pilot.rng, scales, ratio)
            self.model_payloads = {
                server_name(j): Payload(
                    arrays={
                        key: part[j]
                        for k, (hi, lo) in shares.items()
                        for key, part in ((k, hi), (k + ".lo", lo))
                    }
                )
                for j in range(self.cfg.protocol.servers)
            }
        data = self.node.endpoint.seal("model", step=0, round=0, payloads=self.model_payloads)
        self.node.send(self.node.topics.inputs(self.node.name), data)

    def formation_model_parts(self) -> dict[str, FloatArray]:
        """This agent's A_i, B_i, and for the owner the joint weights."""
        a, b = agent_dynamics(self.cfg.mission.dt_s)
        parts = dict(zip(MODEL_BLOCK, (a, b), strict=True))
        if self.i == self.cfg.mission.owner:
            joint = formation_model(self.pilot.formation)
            parts.update(zip(MODEL_WEIGHTS, (joint.q, joint.r, joint.pf), strict=True))
        return parts

    # -- outputs ---------------------------------------------------------------------------

    def on_output(self, key: str, data: bytes) -> None:
        got = self.node.open(data)
        if got is None:
            return
        env = got.envelope
        if env.kind != "output" or env.sender >= self.cfg.protocol.servers:
            self.node.counters["unexpected"] += 1
            return
        try:
            answer = self.parse_output(got.payload)
        except RemoteError:
            self.node.counters["invalid_output"] += 1
            return
        # What a server answered last (:meth:`may_answer`), future steps too.
        if env.step > self.answered.get(env.sender, -1):
            self.answered[env.sender] = env.step
            self.arrived.set()
        if env.step > self.step + self.cfg.control.plan_steps + 1:
            # no honest server answers a step this agent has not shared yet: holding such
            # outputs would let a server grow this table without bound
            self.node.counters["future_output"] += 1
            return
        if env.step < self.step:
            self.node.counters["late_output"] += 1  # the step is flown already
            if env.step <= self.step - self.cfg.control.plan_steps:
                return  # and too old for its plan to cover the step being flown
        slot = self.outputs[env.step]
        if env.sender in slot:
            self.node.counters["duplicate_output"] += 1
            return
        slot[env.sender] = answer
        self.arrived.set()

    def parse_output(self, payload: Payload) -> Answer:
        """One server's output (validated: shapes, dtypes, finiteness)."""
        return Answer.parse(
            payload,
            agents=self.cfg.mission.agents,
            plan_steps=self.cfg.control.plan_steps,
            separation=self.pilot.separation,
        )

    async def collect(self, step: int, deadline: float) -> None:
        """Wait for the servers' answers to ``step``: until every live server answered, or
        (in real time) :attr:`enough` of those not caught lying did
        ``timing.straggler_wait_s`` ago, or the deadline passes."""
        speed = self.cfg.timing.speed
        # At speed "max" nothing is late: every live server is waited for.
        patience = math.inf if speed is None else self.cfg.timing.straggler_wait_s / speed
        since: float | None = None
        while True:
            now = time.monotonic()
            have = self.outputs.get(step, {})
            live = self.live_servers
            if have and len(have) >= max(len(live), self.degree + 1):
                return
            if live and not self.may_answer(step, live) - have.keys():
                return
            trusted = len(have.keys() - self.pilot.wrong_servers)
            if since is None and trusted >= self.enough:
                since = now
            until = deadline if since is None else min(deadline, since + patience)
            if now >= until:
                return
            self.arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.arrived.wait(), until - now)

    def may_answer(self, step: int, live: Set[int]) -> set[int]:
        """The servers of ``live`` that may still answer ``step``: not one that has answered
        a later step (a server answers steps in order)."""
        return {j for j in live if self.answered.get(j, -1) <= step}

    # -- the mission -----------------------------------------------------------------------

    async def fly(self, state: FloatArray, t0: float, *, first: int = 0) -> None:
        """Run every control step from ``first``, recording each as it is flown."""
        cfg, dt = self.cfg, self.cfg.mission.dt_s
        speed = cfg.timing.speed
        wall0 = time.time()
        self.open_steps_file()
        for step in range(first, self.steps):
            if self.node.stopping.is_set():
                break
            self.step = step
            if speed is not None:
                await asyncio.sleep(max(0.0, t0 + step * dt / speed - time.time()))
            t_s = step * dt
            if self.pilot.landed(step):  # out of the team: on the ground, sharing nothing
                state = await self.touch_down(state)
                self.keep(
                    record(step, t_s, state, np.zeros(2), self.pilot.on_ground(), 0.0, True, "")
                )
                if step % 10 == 0:
                    self.publish_status(step, 0.0)
                continue
            sent = time.monotonic()
            up = self.pilot.link_up(t_s)
            if not self.pilot.member(step):
                decision = self.pilot.standing_by(step, state)
            elif up:
                # Behind the servers (frozen, starved of CPU), an input would come after they
                # have served its step: fly through to theirs on what is in, sending nothing.
                live = self.live_servers
                behind = bool(live) and not self.may_answer(step, live)
                if behind and not self.behind:
                    at = min(self.answered[j] for j in live)
                    self.node.log("behind", step=step, servers_at=at)
                self.behind = behind
                if behind:
                    self.node.counters["steps_behind"] += 1
                else:
                    self.send_input(step, state)
                    timing = cfg.timing
                    wait = timing.max_wait_s if speed is None else timing.output_wait_s / speed
                    await self.collect(step, sent + wait)
                decision = self.pilot.decide(step, state, self.outputs)
                if decision.basis is not None and decision.secure is None:
                    self.node.counters["undecodable_output"] += 1
                self.node.counters["wrong_shares"] += len(decision.wrong)
                self.node.counters["shares_left_out_unnamed"] += len(decision.unnamed)
            else:
                decision = self.pilot.offline(step, state)
            latency_ms = (time.monotonic() - sent) * 1e3
            filtered = self.pilot.safe(step, state, decision)
            u = filtered.accel_m_s2
            self.keep(record(step, t_s, state, u, decision, latency_ms, up, filtered.status))
            state = await self.vehicle.fly(u, dt)
            if step % 10 == 0:
                self.publish_status(step, latency_ms)
            for old in [k for k in self.outputs if k <= step + 1 - cfg.control.plan_steps]:
                del self.outputs[old]  # no plan reaches the next step from these
        self.node.log("finished", steps=len(self.records), wall_s=round(time.time() - wall0, 2))

    async def touch_down(self, state: FloatArray) -> FloatArray:
        """Land and release the vehicle, the first step after leaving the team; where it
        stands, at rest."""
        if not self.on_ground:
            self.on_ground = True
            where = [round(float(v), 2) for v in state[:2]]
            self.node.log("landing", step=self.step, position_m=where)
            await self.vehicle.stop()
        return np.concatenate([state[:2], np.zeros(2)])

    def open_steps_file(self) -> IO[str]:
        """Start ``steps.jsonl`` with the records so far (a rejoining agent's earlier ones);
        each step is appended as it is flown, so a killed agent leaves its steps behind."""
        path = self.steps_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.steps_file = open(path, "w")  # noqa: SIM115 - closed in write_outputs
        for rec in self.records:
            self.steps_file.write(rec.line())
        self.steps_file.flush()
        return self.steps_file

    def keep(self, rec: StepRecord) -> None:
        """Record one flown step (and append it to ``steps.jsonl``)."""
        self.records.append(rec)
        if self.steps_file is not None:
            self.steps_file.write(rec.line())
            self.steps_file.flush()

    def send_input(self, step: int, x: FloatArray) -> None:
        """Share the state (and the separation contribution) with every server, each share
        encrypted for its server."""
        payloads = {
            server_name(j): Payload(arrays=shares.arrays())
            for j, shares in enumerate(self.pilot.inputs(step, x))
        }
        if self.pilot.everybody_why is not None:
            self.node.counters[f"separation_covers_all_{self.pilot.everybody_why}"] += 1
        data = self.node.endpoint.seal("input", step=step, round=0, payloads=payloads)
        self.node.send(self.node.topics.inputs(self.node.name), data)

    def publish_status(self, step: int, latency_ms: float) -> None:
        """Public progress: step, latency, what flew and how often, servers named (no
        state: ``swarmshare view`` shows it)."""
        progress = Progress(
            agent=self.i,
            step=step,
            steps=self.steps,
            status=self.records[-1].status,
            latency_ms=latency_ms,
            counts=dict(Counter(r.status for r in self.records)),
            named=tuple(sorted(self.pilot.wrong_servers)),
        )
        self.node.transport.put(self.node.topics.status(self.node.name), progress.encode())

    def write_outputs(self) -> None:
        """Trajectory CSV, per-step log and the result summary."""
        folder = self.cfg.files.out_dir / "nodes"
        folder.mkdir(parents=True, exist_ok=True)
        if self.steps_file is not None:
            self.steps_file.close()
        elif not self.rejoining:  # never flew (a rejoining agent keeps its earlier steps)
            self.open_steps_file().close()
        with open(folder / f"{self.node.name}.trajectory.csv", "w", newline="") as out:
            writer = csv.writer(out)
            for rec in self.records:
                writer.writerow([f"{rec.t_s:.4f}", self.i, *rec.x.tolist(), *rec.u.tolist()])
        latencies = [r.latency_ms for r in self.records if r.secure is not None]
        self.node.write_result(
            {
                "steps": len(self.records),
                "secure_steps": len(latencies),
                "latency_p50_ms": statistics.median(latencies) if latencies else None,
                "wrong_servers": sorted(self.pilot.wrong_servers),
            }
        )


def previous_records(path: Path, agents: int) -> list[StepRecord]:
    """The step records an earlier run of this agent left in ``path`` (none if it is
    missing), up to a last line cut short by a kill."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return []
    records = []
    for line in lines:
        try:
            records.append(StepRecord.parse(json.loads(line), agents))
        except ValueError:
            break
    return records


def main(cfg: Config, indices: Sequence[int]) -> int:
    """Entry point of ``swarmshare agent``: the agents ``indices`` in this process, each with
    its own keys, Zenoh session, pilot and vehicle (several only to simulate a large team on
    a small machine; a drone runs its own)."""

    private_files()

    async def go() -> None:
        agents = [Agent(cfg, i, sharing=len(indices)) for i in indices]
        await asyncio.gather(*(agent.run() for agent in agents))

    asyncio.run(go())
    return 0
