"""``swarmshare agent --id I``: one drone.

Each step it shares its true state with every server, encrypted per server; reconstructs its
own control robustly from whatever output shares arrive by its deadline; falls back to its
local controller when they do not; flies the result; and records its own trajectory for
offline evaluation.
"""

from __future__ import annotations

import asyncio
import csv
import json
import os
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.control import INPUT, Scales, agent_dynamics, formation_model
from protocol.errors import ReconstructionError, RemoteError, SwarmshareError
from protocol.exact import share_dd
from protocol.rng import ChaChaGaussian
from protocol.sharing import share
from protocol.simulation import decode_output
from protocol.wire import Payload, expect_array
from services.config import Config, formation_of
from services.mission import fallback_of, plan_of, safety_of
from services.node import Node, parse_ready, ready_key
from services.topics import agent_name, server_name, server_party
from services.vehicles import SimVehicle, Vehicle

FloatArray = NDArray[np.float64]

#: How long an agent waits for every node to come up before giving up.
STARTUP_TIMEOUT_S = 120.0
#: Lead time between "everyone ready" and the first step, so all agents start together.
START_LEAD_S = 1.0
#: How long agents wait for missing servers once a quorum is ready.
STARTUP_GRACE_S = 15.0
#: How often model shares are re-sent to servers that are up but not yet ready.
MODEL_RESEND_S = 1.0


class StartupError(SwarmshareError):
    """The mission could not start: nodes did not come up or get ready in time."""


@dataclass(frozen=True)
class Decision:
    """What the agent flew at one step and why."""

    u: FloatArray
    secure: FloatArray | None
    basis: tuple[int, ...] | None
    wrong: tuple[int, ...]
    shares: int


class Agent:
    """One agent process."""

    def __init__(self, cfg: Config, index: int, vehicle: Vehicle | None = None) -> None:
        self.cfg = cfg
        self.i = index
        self.node = Node(cfg, agent_name(index))
        self.formation = formation_of(cfg)
        self.plan = plan_of(cfg)
        self.fallback = fallback_of(cfg)
        self.safety = safety_of(cfg)
        self.scheme = cfg.protocol.scheme()
        self.rng = ChaChaGaussian(os.urandom(32))
        self.steps = cfg.mission.steps
        self.vehicle = vehicle or SimVehicle(
            self.initial_state(), cfg.control.accel_limit_m_s2, cfg.control.speed_limit_m_s
        )
        self.degree = cfg.protocol.threshold * (2 if cfg.protocol.privacy == "model" else 1)
        self.outputs: dict[int, dict[int, tuple[tuple[FloatArray, FloatArray], tuple[int, ...]]]]
        self.outputs = defaultdict(dict)
        self.arrived = asyncio.Event()
        self.live_servers: set[int] = set()
        self.ready: dict[str, int] = {}
        self.records: list[dict[str, Any]] = []
        self.model_payloads: dict[str, Payload] | None = None
        self.wrong_servers: set[int] = set()

    def initial_state(self) -> FloatArray:
        """Slot position at t = 0 (optionally perturbed), at rest."""
        start = self.plan.agent_refs(np.array([0.0]))[0, self.i, :2]
        jitter = self.cfg.mission.start_jitter_m
        if jitter > 0:
            gen = np.random.default_rng([self.cfg.mission.seed, self.i])
            start = start + gen.normal(0.0, jitter, 2)
        return np.concatenate([start, np.zeros(2)])

    # -- wiring --------------------------------------------------------------------------

    async def run(self) -> None:
        """Join, wait for everyone, fly the mission, write the results."""
        node, topics = self.node, self.node.topics
        node.install_signal_handlers()
        node.transport.subscribe(topics.all("out"), self.on_output)
        node.transport.watch_liveliness(f"{topics.prefix}/live/*", self.on_liveliness)
        node.transport.watch_liveliness(f"{topics.prefix}/ready/**", self.on_ready)
        node.transport.declare_token(topics.live(node.name))
        try:
            state = await self.vehicle.start()
            t0 = await self.join()
            if t0 is not None:
                await self.fly(state, t0)
        finally:
            await self.vehicle.stop()
            self.write_outputs()
            node.close()

    def on_liveliness(self, key: str, alive: bool) -> None:
        party = server_party(key.rsplit("/", 1)[-1], self.cfg.protocol.servers)
        if party is not None:
            (self.live_servers.add if alive else self.live_servers.discard)(party)

    def on_ready(self, key: str, alive: bool) -> None:
        parsed = parse_ready(key)
        if parsed is not None and alive:
            self.ready[parsed[0]] = parsed[1]

    async def join(self) -> float | None:
        """Wait for the servers, hand them the model if needed, agree on the start time.

        An agent announces itself ready once every server is ready, or a quorum of them
        has been for :data:`STARTUP_GRACE_S` (a server that never comes up does not hold the
        mission). Every agent then computes the same start time from the *agents'* ready
        announcements, so they begin together without a coordinator. ``None`` if asked to
        stop meanwhile.
        """
        n, cfg = self.cfg.protocol.servers, self.cfg
        needed = self.degree + 1
        servers = [server_name(j) for j in range(n)]
        agents = [agent_name(i) for i in range(cfg.mission.agents)]
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        quorum_since: float | None = None
        announced = False
        last_model = -1e9
        while not (announced and all(a in self.ready for a in agents)):
            if self.node.stopping.is_set():
                return None
            now = time.monotonic()
            if now > deadline:
                missing = [name for name in servers + agents if name not in self.ready]
                raise StartupError(f"timed out waiting for nodes to be ready: {missing}")
            ready_servers = [name for name in servers if name in self.ready]
            if (
                cfg.protocol.privacy == "model"
                and needed <= len(self.live_servers) != len(ready_servers)
                and now - last_model >= MODEL_RESEND_S
            ):
                self.send_model()
                last_model = now
            if len(ready_servers) >= needed and quorum_since is None:
                quorum_since = now
            waited = quorum_since is not None and now - quorum_since >= STARTUP_GRACE_S
            if not announced and (len(ready_servers) == n or waited):
                self.node.transport.declare_token(
                    ready_key(self.node.topics, self.node.name, int(time.time() * 1e3))
                )
                announced = True
            await asyncio.sleep(0.05)
        self.node.mark_setup_done()
        t0 = max(self.ready[a] for a in agents) / 1e3 + START_LEAD_S
        self.node.log("start", t0=t0, servers_ready=len(ready_servers))
        return t0

    def send_model(self) -> None:
        """Share this agent's model (the owner also shares the formation weights).

        The sharing is made once: a resend must carry the *same* shares, or servers that
        missed the first copy would hold shares of a different polynomial than the rest.
        """
        if self.model_payloads is None:
            model = self.formation_model_parts()
            scales = Scales.nominal(self.formation)
            ratio = self.cfg.protocol.share_ratio
            shares = {
                name: share(
                    value,
                    self.scheme,
                    self.rng,
                    sigma=scales.model_sigma(name, ratio),
                )
                for name, value in model.items()
            }
            self.model_payloads = {
                server_name(j): Payload(arrays={k: v[j] for k, v in shares.items()})
                for j in range(self.cfg.protocol.servers)
            }
        data = self.node.endpoint.seal("control", step=0, round=0, payloads=self.model_payloads)
        self.node.send(self.node.topics.inputs(self.node.name), data)

    def formation_model_parts(self) -> dict[str, FloatArray]:
        """This agent's A_i, B_i, and for the owner the joint weights."""
        a, b = agent_dynamics(self.cfg.mission.dt_s)
        parts = {"a": a, "b": b}
        if self.i == self.cfg.mission.owner:
            joint = formation_model(self.formation)
            parts.update({"q": joint.q, "r": joint.r, "pf": joint.pf})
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
            u = expect_array(got.payload, "u", shape=(INPUT,))
            u_lo = expect_array(got.payload, "u_lo", shape=(INPUT,))
            basis = expect_array(
                got.payload, "basis", shape=(self.cfg.mission.agents,), dtype=np.int64
            )
        except RemoteError:
            self.node.counters["invalid_output"] += 1
            return
        slot = self.outputs[env.step]
        if env.sender in slot:
            self.node.counters["duplicate_output"] += 1
            return
        slot[env.sender] = ((np.array(u), np.array(u_lo)), tuple(int(b) for b in basis))
        self.arrived.set()

    async def collect(self, step: int, deadline: float) -> None:
        """Wait until every live server answered ``step`` or the deadline passes."""
        while time.monotonic() < deadline:
            have = self.outputs.get(step, {})
            if len(have) >= max(len(self.live_servers), self.degree + 1) and have:
                return
            self.arrived.clear()
            try:
                await asyncio.wait_for(self.arrived.wait(), deadline - time.monotonic())
            except TimeoutError:
                return

    def decide(self, step: int, x: FloatArray, own_refs: FloatArray) -> Decision:
        """Reconstruct the secure control from the largest consistent group of shares."""
        fallback = self.fallback.control(x, own_refs[: self.formation.horizon + 1])
        answers = self.outputs.pop(step, {})
        groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for server, (_, basis) in answers.items():
            groups[basis].append(server)
        if not groups:
            return Decision(fallback, None, None, (), 0)
        basis, servers = max(groups.items(), key=lambda kv: (len(kv[1]), kv[0]))
        try:
            decoded = decode_output(
                {p: answers[p][0] for p in servers}, self.scheme, degree=self.degree
            )
        except ReconstructionError as error:
            self.node.counters["undecodable_output"] += 1
            self.node.log("undecodable", step=step, error=str(error))
            return Decision(fallback, None, basis, (), len(servers))
        if decoded.wrong:
            self.wrong_servers.update(decoded.wrong)
            self.node.counters["wrong_shares"] += len(decoded.wrong)
        return Decision(decoded.value, decoded.value, basis, decoded.wrong, len(servers))

    # -- the mission -----------------------------------------------------------------------

    def link_up(self, t_s: float) -> bool:
        """False inside the scenario's communication-failure window."""
        window = self.cfg.mission.failure_window_s
        return window is None or not window[0] <= t_s < window[1]

    async def fly(self, state: FloatArray, t0: float) -> None:
        """Run every control step."""
        cfg, dt = self.cfg, self.cfg.mission.dt_s
        speed = cfg.timing.speed
        wall0 = time.time()
        for step in range(self.steps):
            if self.node.stopping.is_set():
                break
            if speed is not None:
                await asyncio.sleep(max(0.0, t0 + step * dt / speed - time.time()))
            t_s = step * dt
            times = (step + np.arange(self.formation.horizon + 1)) * dt
            own_refs = self.plan.agent_refs(times)[:, self.i, :]
            sent = time.monotonic()
            up = self.link_up(t_s)
            if up:
                self.send_input(step, state)
                wait = (
                    cfg.timing.output_wait_s / speed if speed is not None else cfg.timing.max_wait_s
                )
                await self.collect(step, sent + wait)
            decision = (
                self.decide(step, state, own_refs)
                if up
                else Decision(
                    self.fallback.control(state, own_refs[: self.formation.horizon + 1]),
                    None,
                    None,
                    (),
                    0,
                )
            )
            latency_ms = (time.monotonic() - sent) * 1e3
            filtered = self.safety.filter(state, decision.u)
            u = filtered.accel_m_s2
            self.record(step, t_s, state, u, decision, latency_ms, up, filtered.status)
            state = await self.vehicle.fly(u, dt)
            if step % 10 == 0:
                self.publish_status(step, latency_ms)
            self.outputs.pop(step - 1, None)
        self.node.log("finished", steps=len(self.records), wall_s=round(time.time() - wall0, 2))

    def send_input(self, step: int, x: FloatArray) -> None:
        """Share the state, relative to this step's reference origin, with every server (each
        share encrypted for its server)."""
        relative = x - self.plan.origins(step, self.cfg.mission.dt_s)[self.i]
        hi, lo = share_dd(relative, self.scheme, self.rng, sigma=self.cfg.protocol.state_sigma)
        payloads = {
            server_name(j): Payload(arrays={"x": hi[j], "x_lo": lo[j]})
            for j in range(self.cfg.protocol.servers)
        }
        data = self.node.endpoint.seal("input", step=step, round=0, payloads=payloads)
        self.node.send(self.node.topics.inputs(self.node.name), data)

    def record(
        self,
        step: int,
        t_s: float,
        x: FloatArray,
        u: FloatArray,
        d: Decision,
        latency_ms: float,
        up: bool,
        safety: str,
    ) -> None:
        self.records.append(
            {
                "step": step,
                "t_s": t_s,
                "x": x.tolist(),
                "u": u.tolist(),
                "secure": None if d.secure is None else d.secure.tolist(),
                "basis": None if d.basis is None else list(d.basis),
                "wrong": list(d.wrong),
                "shares": d.shares,
                "latency_ms": latency_ms,
                "link_up": up,
                "safety": safety,
            }
        )

    def publish_status(self, step: int, latency_ms: float) -> None:
        """Public progress: step number and latency (no state)."""
        status = json.dumps(
            {
                "node": self.node.name,
                "step": step,
                "steps": self.steps,
                "latency_ms": round(latency_ms, 2),
            }
        )
        self.node.transport.put(self.node.topics.status(self.node.name), status.encode())

    def write_outputs(self) -> None:
        """Trajectory CSV, per-step log and the result summary."""
        folder = self.cfg.files.out_dir / "nodes"
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / f"{self.node.name}.steps.jsonl", "w") as out:
            for rec in self.records:
                out.write(json.dumps(rec) + "\n")
        with open(folder / f"{self.node.name}.trajectory.csv", "w", newline="") as out:
            writer = csv.writer(out)
            for rec in self.records:
                writer.writerow([f"{rec['t_s']:.4f}", self.i, *rec["x"], *rec["u"]])
        latencies = [r["latency_ms"] for r in self.records if r["secure"] is not None]
        self.node.write_result(
            {
                "steps": len(self.records),
                "secure_steps": len(latencies),
                "latency_p50_ms": statistics.median(latencies) if latencies else None,
                "wrong_servers": sorted(self.wrong_servers),
            }
        )


def main(cfg: Config, index: int) -> int:
    """Entry point of ``swarmshare agent``."""

    async def go() -> None:
        await Agent(cfg, index).run()

    asyncio.run(go())
    return 0
