"""``swarmshare server --id J``: one computing server.

It never sees a plaintext state. Each step it collects the agents' encrypted state shares,
predicts silent agents in the share domain and computes every agent's output share
(:mod:`services.nodes.steps`, the step logic without I/O), and sends each agent its share
encrypted for that agent alone. Interactive work runs as round programs with the other
servers (:mod:`services.nodes.round_link`): the gain computation on shares
(:mod:`services.nodes.gains`), the zero masks (:mod:`services.nodes.masks`) and the refresh
of the gain shares (:mod:`services.nodes.refresh`); which servers those wait for is the live
view (:mod:`services.nodes.liveness`). How a server gets from
starting to serving, and how a restarted one rejoins a running mission, is
:mod:`services.nodes.lifecycle`.

:class:`Server` is the I/O shell that wires these together: it routes what arrives, serves
the steps the core lets through and writes the result file.
"""

from __future__ import annotations

import asyncio
import os

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.arithmetic import Context
from swarmshare.protocol.control import Scales, SharedModel
from swarmshare.protocol.errors import RemoteError, SwarmshareError
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.messages import HEARTBEAT, RECOVERY_TAGS, Input, parse_model, round_tag
from swarmshare.protocol.parties import AGENT_BASE, agent_name, node_of, server_name
from swarmshare.protocol.rng import ChaChaGaussian
from swarmshare.protocol.settings import MASK_BLOCK, Items
from swarmshare.protocol.wire import Payload
from swarmshare.services.config import Config, refresh_blocks
from swarmshare.services.mission import public_gains
from swarmshare.services.nodes.conduct import Conduct
from swarmshare.services.nodes.gains import Gains
from swarmshare.services.nodes.lifecycle import Lifecycle, Phase
from swarmshare.services.nodes.liveness import LiveView
from swarmshare.services.nodes.masks import Masks
from swarmshare.services.nodes.node import Node, private_files
from swarmshare.services.nodes.records import write_inputs
from swarmshare.services.nodes.refresh import Refresh
from swarmshare.services.nodes.round_link import RoundLink
from swarmshare.services.nodes.steps import Arrival, Steps

FloatArray = NDArray[np.float64]


class Server:
    """One server process (see the module docstring); ``conduct`` is honest but in tests."""

    def __init__(self, cfg: Config, index: int, conduct: Conduct) -> None:
        self.cfg = cfg
        self.agents = cfg.mission.agents
        self.conduct = conduct
        self.node = node = Node(cfg, server_name(index))
        self.steps = Steps(cfg, node.counters)
        formation = self.steps.formation
        scales = Scales.nominal(formation)
        settings = cfg.protocol.settings(scales)
        n = cfg.protocol.servers
        # One context per kind of program: gains, triples and zero-mask deals run
        # concurrently, and each kind's record of liars (which leaves them out of its
        # canonical sets) must change only between its own rounds, alike on every server.
        scheme, noise = cfg.protocol.scheme(), cfg.protocol.noise()
        self.contexts = [
            Context(index, scheme, ChaChaGaussian(os.urandom(32)), noise) for _ in range(4)
        ]
        gains_ctx, triple_ctx, mask_ctx, refresh_ctx = self.contexts
        self.link = RoundLink(node, index, n, sending=conduct.sending)
        self.live = LiveView(node, index, n, self.link.set_live)
        self.items = items = Items.of(
            settings, formation, scales, refresh_blocks=refresh_blocks(cfg)
        )
        self.masks = Masks(
            node,
            self.link,
            mask_ctx,
            items,
            live=self.live,
            liars=self.liars,
            recover=lambda item: self.life.recover(item),
        )
        self.refresh = Refresh(
            node,
            self.link,
            refresh_ctx,
            items,
            live=self.live,
            liars=self.liars,
            recover=lambda epoch: self.life.recover(f"gain.{epoch}"),
        )
        self.gains = Gains(
            node,
            self.link,
            gains_ctx,
            triple_ctx,
            formation=formation,
            settings=settings,
            scales=scales,
            live=self.live,
            liars=self.liars,
            instead=self.without_gains,
        )
        self.model_parts: dict[int, dict[str, DoubleDouble]] = {}
        #: The model shares are forgotten once the cached gains are computed (nothing needs
        #: them after; kept, they would outlive every refresh of the gain shares).
        self.model_forgotten = False
        self.life = Lifecycle(
            node,
            index,
            live=self.live,
            gains=self.gains,
            masks=self.masks,
            refresh=self.refresh,
            conduct=conduct,
            model=self.model,
            latest_step=lambda: self.steps.latest_step,
        )
        self.public_gain = public_gains(cfg) if cfg.protocol.privacy == "state" else None
        self.queue: asyncio.Queue[int] = asyncio.Queue()
        self.steps_served = 0
        self.setup_rounds = 0
        # Analysis only (files.record_inputs): every input share received, by (agent, step).
        self.recorded: dict[tuple[int, int], Input] | None = (
            {} if index in cfg.files.record_inputs else None
        )

    def liars(self) -> set[int]:
        """Servers every honest server caught sending a wrong value, in any program (left
        out of canonical sets from then on)."""
        return set().union(*(ctx.flagged for ctx in self.contexts))

    def suspects(self) -> set[int]:
        """Servers whose shares this server corrected in an opening (its own verdict)."""
        return set().union(*(ctx.suspects for ctx in self.contexts))

    def model(self) -> SharedModel:
        """This server's shares of the joint model (once every agent's block is in)."""
        return SharedModel.joint(self.model_parts, self.cfg.mission.owner)

    def without_gains(self, error: SwarmshareError) -> DoubleDouble | None:
        instead = self.conduct.without_gains(error, self.items.gain_shape)
        if instead is not None:
            self.node.log("serving_without_gains", error=str(error))
        return instead

    async def run(self) -> None:
        """Set up, serve steps until asked to stop, write the result file."""
        node, topics, life = self.node, self.node.topics, self.life
        node.install_signal_handlers()
        node.transport.subscribe(topics.all("in"), self.on_agent_sample)
        node.transport.subscribe(topics.all("round"), self.on_round_sample)
        node.transport.subscribe(topics.rounds_for(node.name), self.on_round_sample)
        node.greeted = self.live.on_heard
        node.start_greeting()
        node.watch_tokens(self.live.tokens, then=self.live.refresh)
        node.watch_tokens(life.ready_tokens)
        node.transport.declare(topics.outputs(node.name), block=False)
        node.transport.declare(topics.rounds(node.name), block=True)
        for peer in range(node.cfg.protocol.servers):
            if server_name(peer) != node.name:
                node.transport.declare(topics.rounds_to(node.name, server_name(peer)), block=True)
        jobs = (self.link.poll_forever(), self.live.heartbeat_forever(), self.serve())
        tasks = [asyncio.create_task(job) for job in jobs]
        setup = asyncio.create_task(life.setup())
        stopped = asyncio.create_task(node.stopping.wait())
        try:
            await asyncio.wait({setup, stopped}, return_when=asyncio.FIRST_COMPLETED)
            if setup.done():
                setup.result()  # raises what the setup raised
                if life.phase is not Phase.SERVING:
                    life.enter(Phase.SERVING)
                node.mark_setup_done()
                if self.cfg.protocol.riccati == "cached":
                    self.model_parts.clear()
                    self.model_forgotten = True
                self.setup_rounds = self.link.rounds
                node.transport.declare_token(node.token("ready"))
                node.log("ready", privacy=self.cfg.protocol.privacy)
                await stopped
        finally:
            for task in (*tasks, setup, stopped):
                task.cancel()
            if self.recorded is not None:
                path = self.cfg.files.out_dir / "nodes" / f"{node.name}.inputs.npz"
                write_inputs(path, self.recorded, self.steps.separation)
            unchecked = self.gains.unchecked_by
            node.write_result(
                {
                    "steps_served": self.steps_served,
                    "rounds": self.link.rounds,
                    "setup_rounds": self.setup_rounds,
                    "wrong_servers": sorted(self.liars() | self.suspects()),
                    "rejoined": life.rejoined,
                    "gains_unchecked_by": None if unchecked is None else sorted(unchecked),
                }
            )
            node.log("stopped", steps=self.steps_served)
            node.close()

    # -- what arrives ----------------------------------------------------------------------

    def on_round_sample(self, key: str, data: bytes) -> None:
        got = self.node.open(data)
        if got is None:
            return
        env, payload = got.envelope, got.payload
        if env.kind != "round" or env.sender >= AGENT_BASE:
            self.node.counters["unexpected"] += 1
            return
        self.live.on_heard(env.sender)
        tag = round_tag(payload)
        if tag == HEARTBEAT:
            return
        if tag in RECOVERY_TAGS:
            self.life.recovery.on_message(env.sender, env.step, tag, payload)
        else:
            self.link.receive(env.sender, env.step, env.round, payload)

    def on_agent_sample(self, key: str, data: bytes) -> None:
        got = self.node.open(data)
        if got is None:
            return
        env = got.envelope
        agent = env.sender - AGENT_BASE
        if not 0 <= agent < self.agents or env.kind not in ("input", "model"):
            self.node.counters["unexpected"] += 1
            return
        try:
            if env.kind == "input":
                self.on_input(agent, env.step, got.payload)
            else:
                self.on_model(agent, got.payload)
        except RemoteError as error:
            self.node.counters["invalid_input"] += 1
            self.node.log("invalid_input", sender=node_of(env.sender), error=str(error))

    def on_input(self, agent: int, step: int, payload: Payload) -> None:
        """Hold one agent's input for ``step`` (:meth:`services.nodes.steps.Steps.receive`); serve
        the step once every input is in, or when its input deadline passes."""
        separation, steps = self.steps.separation, self.cfg.mission.steps
        received = Input.parse(payload, separation, agent=agent, step=step, mission_steps=steps)
        arrival = self.steps.receive(agent, step, received)
        if self.recorded is not None and arrival is not Arrival.FAR:
            self.recorded.setdefault((agent, step), received)
        if arrival is Arrival.STARTED:
            self.node.loop.call_later(self.steps.input_wait_s, self.step_due, step)
        elif arrival is Arrival.COMPLETE:
            self.step_due(step)

    def step_due(self, step: int) -> None:
        """All inputs are in, or the input deadline passed: queue the step once."""
        if self.steps.close(step):
            self.queue.put_nowait(step)

    def on_model(self, agent: int, payload: Payload) -> None:
        """Model shares of one agent (its A_i, B_i; the owner also Q, R, P_f)."""
        owner = agent == self.cfg.mission.owner
        parts = parse_model(payload, agents=self.agents, owner=owner)
        if agent in self.model_parts or self.model_forgotten:
            return  # agents resend until every server is ready; a repeat is expected
        self.model_parts[agent] = parts
        if len(self.model_parts) == self.agents:
            self.life.model_ready.set()

    # -- serving steps ---------------------------------------------------------------------

    async def serve(self) -> None:
        """Serve queued steps in order."""
        while True:
            step = await self.queue.get()
            if step <= self.steps.done_step:
                continue
            try:
                if await self.serve_step(step):
                    self.steps.served(step)
            except Exception as error:  # one bad step must not stop the server
                self.node.counters["step_failed"] += 1
                self.node.log("step_failed", step=step, error=repr(error))

    async def serve_step(self, step: int) -> bool:
        """Compute and send every agent's output share for ``step``.

        Returns False, leaving the step open for late inputs, while some agent has never
        reported (there is nothing to predict it from).
        """
        life = self.life
        if life.phase is not Phase.SERVING:
            self.node.counters["steps_before_ready"] += 1
            return True
        basis = self.steps.basis(step)
        if basis is None:
            self.node.counters["step_without_inputs"] += 1
            return False
        mask = None
        gain: FloatArray | DoubleDouble | None = (
            None if self.public_gain is None else self.public_gain(step)
        )
        if self.cfg.protocol.privacy == "model":
            if self.cfg.protocol.riccati == "per-step":
                # servers reach a step up to an input deadline apart, and the gains
                # take seconds anyway: its rounds wait like setup rounds
                gain = await self.gains.compute(step, self.model(), setup=True)
            else:
                gain = await self.refresh.for_block(step // MASK_BLOCK)
            if gain is None:  # this epoch's share is being recovered from the others
                self.node.counters["steps_without_gain"] += 1
                return True
            mask = await self.masks.for_step(step)
            mask = mask or self.conduct.without_mask(self.items.mask_width)
            if mask is None:  # never an output without its mask
                self.node.counters["steps_without_mask"] += 1
                return True
        if gain is None:
            raise RuntimeError("no gains: setup did not finish")
        answers = self.steps.answers(step, basis, gain, mask)
        arrays = self.conduct.answering([answer.arrays() for answer in answers])
        members = self.steps.team.members(step)
        payloads = {agent_name(i): Payload(arrays=arrays[i]) for i in members}
        data = self.node.endpoint.seal("output", step=step, round=0, payloads=payloads)
        self.node.send(self.node.topics.outputs(self.node.name), data)
        self.steps_served += 1
        if life.rejoined and self.steps_served == 1:
            self.node.log("serving_again", step=step)
        return True


def main(cfg: Config, index: int, conduct: Conduct) -> int:
    """Entry point of ``swarmshare server`` (``conduct``: honest, or a Byzantine test's)."""
    private_files()

    async def go() -> None:
        await Server(cfg, index, conduct).run()

    asyncio.run(go())
    return 0
