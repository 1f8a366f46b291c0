"""What one mission step costs each process, without the network: the runtime's own code
for every message the agents and servers make and read, all in one process.

Each step, every agent's :class:`~services.nodes.pilot.Pilot` shares its state (and its
separation contribution) and seals one input per server (an
:class:`~services.network.messaging.Endpoint`, as on the wire); every server's
:class:`~services.nodes.steps.Steps` core opens and parses the inputs, answers, and seals
its answers; every agent opens and parses the servers' answers, decides and filters its
control, and its built-in vehicle flies it. Each phase is timed on its own, per process and
step: the least CPU time over the steps (on a shared machine that is the cost; the rest is
waiting). What Zenoh adds, a sample's hand-over between threads and processes, is
``zenoh_sample`` in ``bench core``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any

from swarmshare.protocol.crypto import NodeKeys, Roster
from swarmshare.protocol.messages import Answer, Input
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.wire import Payload
from swarmshare.services.bench import SCENARIOS
from swarmshare.services.bench.flight import ZeroMasks, server_gains
from swarmshare.services.config import Config, load_config
from swarmshare.services.network.messaging import Endpoint
from swarmshare.services.nodes.pilot import Pilot
from swarmshare.services.nodes.steps import Steps
from swarmshare.services.vehicles.builtin import sim_vehicle

#: The phases of a step, in order, and the role whose processes run each.
PHASES = {
    "agent_share": "agent",
    "agent_seal": "agent",
    "server_open": "server",
    "server_answer": "server",
    "server_seal": "server",
    "agent_open": "agent",
    "agent_decide": "agent",
}


class _Clock:
    """Per phase, the CPU time spent in the current step, and the least of any step."""

    def __init__(self) -> None:
        self.now = dict.fromkeys(PHASES, 0.0)
        self.best = dict.fromkeys(PHASES, float("inf"))

    @contextlib.contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        start = time.process_time()
        yield
        self.now[phase] += time.process_time() - start

    def next_step(self) -> None:
        for phase, spent in self.now.items():
            self.best[phase] = min(self.best[phase], spent)
        self.now = dict.fromkeys(PHASES, 0.0)


def step_cost(cfg: Config, *, steps: int = 20, seed: int = 0) -> dict[str, Any]:
    """Per process and step, the CPU milliseconds of each phase of ``cfg``'s mission step
    (the least over its first ``steps`` steps), each role's sum, and the sum over every
    process."""
    n_agents, n_servers = cfg.mission.agents, cfg.protocol.servers
    agents = [agent_name(i) for i in range(n_agents)]
    servers = [server_name(j) for j in range(n_servers)]
    keys = {name: NodeKeys.generate(name) for name in agents + servers}
    roster = Roster(k.public() for k in keys.values())
    endpoints = {name: Endpoint(k, roster, cfg.mission.name) for name, k in keys.items()}
    for endpoint in endpoints.values():
        for peer, other in endpoints.items():
            endpoint.learn(peer, other.session)
    pilots = [Pilot(cfg, i, SeededGaussian(seed * 1000 + i)) for i in range(n_agents)]
    vehicles = [sim_vehicle(cfg, p.i, p.initial_state()) for p in pilots]
    cores = [Steps(cfg) for _ in range(n_servers)]
    gains = server_gains(cfg, seed=seed)
    masks = ZeroMasks(cfg, seed) if cfg.protocol.privacy == "model" else None
    mission_steps = cfg.mission.steps
    clock = _Clock()
    for step in range(steps):
        inputs = []
        for pilot, vehicle, me in zip(pilots, vehicles, agents, strict=True):
            with clock("agent_share"):
                shares = pilot.inputs(step, vehicle.state)
            with clock("agent_seal"):
                payloads = {
                    s: Payload(arrays=share.arrays())
                    for s, share in zip(servers, shares, strict=True)
                }
                inputs.append(endpoints[me].seal("input", step=step, round=0, payloads=payloads))
        mask = None if masks is None else masks.next()
        gain = gains(step)
        outputs = []
        for j, (core, me) in enumerate(zip(cores, servers, strict=True)):
            with clock("server_open"):
                for i, data in enumerate(inputs):
                    got = endpoints[me].open(data)
                    assert got is not None
                    core.receive(
                        i,
                        step,
                        Input.parse(
                            got.payload,
                            core.separation,
                            agent=i,
                            step=step,
                            mission_steps=mission_steps,
                        ),
                    )
            with clock("server_answer"):
                core.close(step)
                basis = core.basis(step)
                assert basis is not None
                answers = core.answers(
                    step, basis, gain[j], None if mask is None else (mask[0][j], mask[1][j])
                )
                core.served(step)
            with clock("server_seal"):
                payloads = {
                    a: Payload(arrays=answer.arrays())
                    for a, answer in zip(agents, answers, strict=True)
                }
                outputs.append(endpoints[me].seal("output", step=step, round=0, payloads=payloads))
        for pilot, vehicle, me in zip(pilots, vehicles, agents, strict=True):
            with clock("agent_open"):
                answered: dict[int, Answer] = {}
                for j, data in enumerate(outputs):
                    opened = endpoints[me].open(data)
                    assert opened is not None
                    answered[j] = Answer.parse(
                        opened.payload,
                        agents=n_agents,
                        plan_steps=cfg.control.plan_steps,
                        separation=pilot.separation,
                    )
            with clock("agent_decide"):
                x = vehicle.state
                filtered = pilot.safe(step, x, pilot.decide(step, x, {step: answered}))
            vehicle.step(filtered.accel_m_s2, cfg.mission.dt_s)
        clock.next_step()
    count = {"agent": n_agents, "server": n_servers}
    per_process = {phase: clock.best[phase] * 1e3 / count[role] for phase, role in PHASES.items()}
    by_role = {
        role: sum(ms for phase, ms in per_process.items() if PHASES[phase] == role)
        for role in count
    }
    return {
        "agents": n_agents,
        "servers": n_servers,
        "privacy": cfg.protocol.privacy,
        "steps": steps,
        "ms_per_process_step": per_process,
        "agent_ms": by_role["agent"],
        "server_ms": by_role["server"],
        "all_processes_ms": sum(clock.best.values()) * 1e3,
    }


def paper(privacy: str, *, steps: int = 20) -> dict[str, Any]:
    """:func:`step_cost` of the paper mission in ``privacy``."""
    return step_cost(
        load_config(SCENARIOS / "paper.toml", {"protocol.privacy": privacy}), steps=steps
    )
