"""The configuration tree: its sections, and every setting with its default, its allowed
values and what it means, in one place.

Each field of a section is declared with :func:`setting`, whose :class:`Setting` metadata
the reader checks values against (:mod:`services.config.table`) and the configuration
reference is generated from (:func:`services.config.writing.reference`). A constraint that
depends on another setting (``protocol.threshold`` against ``protocol.servers``) is checked
where the section is read (:mod:`services.config.sections`) and described in ``rule``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from swarmshare.protocol.arithmetic import Noise
from swarmshare.protocol.control import Formation, Scales
from swarmshare.protocol.faults import Partition, Rule
from swarmshare.protocol.settings import (
    MASK_BLOCK,
    MULT,
    PRIVACY,
    RICCATI,
    Mult,
    Privacy,
    Riccati,
    Settings,
)
from swarmshare.protocol.sharing import Scheme, default_points

MAX_AGENTS: Final = 64
MIN_SERVERS: Final = 3
MAX_SERVERS: Final = 64
MAX_SEED: Final = 2**63 - 1
MODES: Final = ("peer", "client")
PROTOCOLS: Final = ("tcp", "udp", "tls", "quic")
SECTIONS: Final = (
    "mission",
    "control",
    "protocol",
    "timing",
    "network",
    "files",
    "faults",
    "vehicle",
)
VEHICLES: Final = ("sim", "mavsdk")
SETPOINTS: Final = ("accel", "velocity")
ORIGINS: Final = ("mission", "start")
#: MAVSDK connection URL schemes.
CONNECTION_SCHEMES: Final = ("udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol")
#: How a Byzantine test server corrupts its shares, and where.
BYZANTINE_MODES: Final = ("random", "scaled", "offset", "subtle")
BYZANTINE_TARGETS: Final = ("outputs", "rounds", "masks", "refresh", "resharing", "recovery")
MISSION_NAME: Final = re.compile(r"[a-z0-9_-]{1,40}")
#: ``mission.formation_radius_m = "auto"``: the smallest radius, and how far beyond the
#: separation floor (see :func:`services.config.sections.neighbour_floor`) neighbours then
#: sit apart.
AUTO_RADIUS_MIN_M: Final = 2.0
AUTO_RADIUS_MARGIN_M: Final = 0.5
#: Longest injectable delay; anything longer is a partition.
MAX_FAULT_DELAY_MS: Final = 60_000.0


@dataclass(frozen=True)
class Setting:
    """What one setting allows and means.

    ``low``/``high`` bound a number (``open_low``: the low bound itself is not allowed);
    ``choices`` are the strings allowed; ``rule`` says in words what is checked against
    other settings; ``doc`` is what the setting does.
    """

    doc: str
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    choices: tuple[str, ...] = ()
    rule: str = ""

    def allowed(self) -> str:
        """The allowed values in words (empty when any value of its type is)."""
        parts = []
        if self.choices:
            parts.append(" or ".join(f'"{c}"' for c in self.choices))
        if self.low is not None or self.high is not None:
            parts.append(range_text(self.low, self.high, self.open_low))
        if self.rule:
            parts.append(self.rule)
        return "; ".join(parts)


def range_text(low: float | None, high: float | None, open_low: bool) -> str:
    """``> 0``, ``>= 0``, ``<= 5`` or ``in [1, 64]`` (``(0, 3600]`` when ``open_low``)."""
    if high is None:
        return f"{'>' if open_low else '>='} {low!r}"
    if low is None:
        return f"<= {high!r}"
    return f"in {'(' if open_low else '['}{low!r}, {high!r}]"


#: The default of a setting that has none: it must be given.
REQUIRED: Final = dataclasses.MISSING


def setting(default: Any, doc: str, **allowed: Any) -> Any:
    """A section field: its default (or :data:`REQUIRED`) and its :class:`Setting` (``doc``
    and what is allowed)."""
    return field(default=default, metadata={"setting": Setting(doc, **allowed)})


def positive(default: Any, doc: str, high: float | None = None, **more: Any) -> Any:
    """A setting that must be > 0 (and at most ``high``)."""
    return setting(default, doc, low=0.0, high=high, open_low=True, **more)


@dataclass(frozen=True)
class Obstacle:
    """A circular no-fly zone (``[[mission.obstacles]]``)."""

    center_m: tuple[float, float] = setting(REQUIRED, "Centre (x, y) in metres.")
    radius_m: float = positive(REQUIRED, "Radius in metres.")


PAPER_OBSTACLES: Final = (Obstacle((8.0, 5.0), 3.0), Obstacle((18.0, 7.0), 3.0))


@dataclass(frozen=True)
class Event:
    """A change of the team at a mission time (``[[mission.events]]``): agent ``leave``
    leaves the formation (it moves out beside the lane and lands, the others re-form), or
    agent ``join``, waiting at ``from_m`` until then, flies in to a slot (the others make
    room)."""

    at_s: float = setting(REQUIRED, "Mission time of the event, s, rounded to a step.")
    leave: int | None = setting(None, "The agent that leaves.", rule="leave or join")
    join: int | None = setting(None, "The agent that joins.", rule="leave or join")
    from_m: tuple[float, float] | None = setting(
        None,
        "Where a joining agent waits (x, y) in metres, hovering outside the team, until it joins.",
        rule="with join only; clear of the formation while it waits",
    )


@dataclass(frozen=True)
class MissionConfig:
    """The scenario (``[mission]``)."""

    name: str = setting(
        "paper",
        "Mission name; part of every Zenoh key expression.",
        rule="1 to 40 characters of a-z, 0-9, _ and -",
    )
    agents: int = setting(6, "Number of agents N.", low=1, high=MAX_AGENTS)
    dt_s: float = setting(0.1, "Sampling interval Ts, s.", low=0.01, high=1.0)
    duration_s: float = positive(40.0, "Mission length, s.", 3600.0)
    horizon: int = setting(10, "Prediction horizon Np, steps.", low=1, high=50)
    formation_radius_m: float = positive(
        2.0,
        'Radius R of the formation circle, m. "auto" (the default in a file) is the smallest '
        f"radius, in whole centimetres, that puts neighbours {AUTO_RADIUS_MARGIN_M} m beyond "
        f"the separation floor, at least {AUTO_RADIUS_MIN_M} m.",
        rule='or "auto"; neighbouring slots at least control.alert_radius_m apart (without the '
        "separation test: control.min_separation_m plus the braking distance at cruise)",
    )
    theta0_rad: float = setting(0.0, "Angle of agent 0's slot on the circle, rad.")
    start_m: tuple[float, float] = setting(
        (0.0, 0.0), "Where the formation centre starts (A), (x, y) in metres."
    )
    goal_m: tuple[float, float] = setting(
        (30.0, 10.0), "Where the formation centre ends (B), (x, y) in metres."
    )
    cruise_speed_m_s: float = positive(
        1.0,
        "Speed of the formation centre along its path, m/s.",
        rule="at most control.speed_limit_m_s",
    )
    obstacles: tuple[Obstacle, ...] = setting(
        PAPER_OBSTACLES, "Circular obstacles ([[mission.obstacles]]: center_m, radius_m > 0)."
    )
    events: tuple[Event, ...] = setting(
        (),
        "Changes of the team ([[mission.events]]: at_s, and leave = agent, or join = agent "
        "with from_m): a leaver moves out beside the lane and lands, a joiner flies in from "
        "where it waits; the others re-form on the circle.",
        rule="in time order, at least 7.5 s apart, inside the mission; each agent joins and "
        "leaves once at most, in that order; state privacy; every group keeps an agent",
    )
    failure_window_s: tuple[float, float] | None = setting(
        (10.0, 15.0),
        "[start, end) of the agent-server communication cut, s; [] for none.",
        rule="0 <= start < end",
    )
    owner: int = setting(
        0,
        "The agent that shares the formation weights (model privacy).",
        rule="an agent index, below mission.agents",
    )
    seed: int = setting(
        0, "Seed of the scenario's public randomness; never used for secrets.", low=0, high=MAX_SEED
    )
    start_jitter_m: float = setting(
        0.0, "Size of the random perturbation of the start positions, m.", low=0.0
    )
    groups: int = setting(
        1,
        "1, or 2 formations of half the agents each, the second flying from goal to start.",
        low=1,
        high=2,
        rule="at most mission.agents",
    )
    swap_slots: bool = setting(
        False, "Every agent's slot moves to the opposite slot of its circle along the way."
    )
    path_margin_m: float = setting(
        0.5,
        "The centre path keeps formation_radius_m plus this from every obstacle's edge, m; "
        "negative squeezes the formation through gaps narrower than itself.",
        high=100.0,
        rule="at least -formation_radius_m",
    )

    @property
    def steps(self) -> int:
        """Number of control steps, ``round(duration_s / dt_s)``."""
        return round(self.duration_s / self.dt_s)


@dataclass(frozen=True)
class ControlConfig:
    """Controller weights and the safety filter's limits (``[control]``)."""

    position_weight: float = positive(10.0, "Weight of the position error.")
    shape_weight: float = positive(5.0, "Weight of the neighbour shape term.")
    effort_weight: float = positive(0.1, "Weight of the control effort.")
    accel_limit_m_s2: float = positive(2.0, "Bound on each of |a_x| and |a_y|, m/s^2.")
    speed_limit_m_s: float = positive(3.0, "Bound on |v|, m/s.")
    min_separation_m: float = positive(0.8, "Minimum pairwise distance d_min, m.")
    separation: bool = setting(
        True,
        "Run the private separation test on shares and obey its bearings.",
        rule="needs protocol.servers >= 2 * threshold + 2",
    )
    alert_radius_m: float = positive(
        1.5,
        "A pair is alerted when its distance now or predicted ahead is below this, m.",
        rule="more than control.min_separation_m",
    )
    lookahead_s: tuple[float, ...] = setting(
        (0.0, 0.5, 1.0),
        "Prediction times of the separation test, s.",
        rule="1 to 4 values in [0, 5]",
    )
    separation_bound_m: float = positive(
        1.0,
        "Each agent keeps its predicted positions within this of its reference's, or is "
        "tested against every partner; pairs whose references stay farther apart than the "
        "widest alert radius plus twice this are not tested, m.",
        high=20.0,
    )
    plan_steps: int = setting(
        4,
        "D: each answer carries the next D inputs of the plan, so an answer up to D - 1 "
        "steps late still gives a secure control.",
        low=1,
        high=10,
    )
    wind_compensation: bool = setting(
        True,
        "Each agent estimates the acceleration it feels beyond its command (wind) from its "
        "last two states and flies against it; local, nothing is sent.",
    )

    def formation(self, mission: MissionConfig) -> Formation:
        """The public formation-control problem of ``mission`` (a ring of neighbours)."""
        return Formation(
            agents=mission.agents,
            dt_s=mission.dt_s,
            horizon=mission.horizon,
            position_weight=self.position_weight,
            shape_weight=self.shape_weight,
            effort_weight=self.effort_weight,
            plan_steps=self.plan_steps,
        )


@dataclass(frozen=True)
class ProtocolConfig:
    """Secret sharing and the secure protocol (``[protocol]``)."""

    servers: int = setting(13, "Number of servers n.", low=MIN_SERVERS, high=MAX_SERVERS)
    threshold: int = setting(
        4,
        "Sharing degree t: any t servers together learn nothing.",
        low=1,
        rule="below protocol.servers; model privacy needs servers >= 2t + 2 and t <= 5, "
        "reshare multiplication servers >= 2t + 1; every output's shares within 2^70 of its "
        "value (see the notes above)",
    )
    points: tuple[float, ...] | None = setting(
        None,
        "One evaluation point per server (left out: +-0.5 ... +-3, 3.5 for 13).",
        rule="protocol.servers distinct, finite, non-zero numbers",
    )
    state_sigma: float = positive(
        1000.0, "Std of the agents' state-sharing polynomial coefficients."
    )
    share_ratio: float = positive(
        10.0, "Noise of server-made sharings relative to the public scales."
    )
    mask_ratio: float = positive(1.0, "Noise of Beaver masks relative to the public scales.")
    privacy: Privacy = setting(
        "model", "What is secret: the states only, or the model too.", choices=PRIVACY
    )
    riccati: Riccati = setting(
        "cached", "When the gains are computed on shares: once, or every step.", choices=RICCATI
    )
    mult: Mult = setting("beaver", "How shares are multiplied.", choices=MULT)
    prediction_steps: int = setting(
        60, "How far a silent agent is predicted before its prediction is held.", low=0, high=600
    )
    separation_mask_log_std: float = setting(
        5.0, "Std of ln rho, the separation test's secret positive masks.", low=0.0, high=10.0
    )
    refresh_every_s: float = setting(
        0.0,
        "How often the servers refresh their gain shares (model privacy): new shares of the "
        "same gains, worthless with those of before; 0: never. Rounded down to whole mask "
        "blocks of 64 steps; in state privacy the servers hold nothing long-lived.",
        low=0.0,
        rule='0 or at least 64 * mission.dt_s; not with riccati = "per-step"',
    )

    def scheme(self) -> Scheme:
        """The sharing scheme: the configured or default points, degree ``threshold``."""
        points = self.points if self.points is not None else default_points(self.servers)
        return Scheme(points, self.threshold)

    def noise(self) -> Noise:
        """The servers' noise levels."""
        return Noise(share_ratio=self.share_ratio, mask_ratio=self.mask_ratio)

    def settings(self, scales: Scales | None = None) -> Settings:
        """The protocol choices of the round programs."""
        return Settings(
            privacy=self.privacy,
            riccati=self.riccati,
            mult=self.mult,
            servers=self.servers,
            threshold=self.threshold,
            state_sigma=self.state_sigma,
            noise=self.noise(),
            scales=scales,
        )


_BELOW_DT: Final = 'below mission.dt_s unless timing.speed = "max"'


@dataclass(frozen=True)
class TimingConfig:
    """Pacing and deadlines, in seconds (``[timing]``)."""

    speed: float | None = positive(1.0, 'Real-time factor, or "max": as fast as possible.')
    input_wait_s: float = positive(
        0.09,
        "How long a server waits for a step's inputs after its first.",
        rule=_BELOW_DT,
    )
    output_wait_s: float = positive(
        0.09, "How long an agent waits for its output shares.", rule=_BELOW_DT
    )
    round_timeout_s: float = positive(0.5, "Deadline of one server-to-server round.")
    max_wait_s: float = positive(
        2.0, 'At speed "max", how long an agent waits for its control before it falls back.'
    )
    straggler_wait_s: float = positive(
        0.01,
        "Once an agent holds enough shares to decode and read the separation test with one "
        "to spare, how much longer it waits for the rest.",
        rule=_BELOW_DT,
    )
    silence_s: float = setting(
        20.0,
        "How long a server counts another as up without hearing from it (servers send each "
        "other a sealed heartbeat 4 times in that time; a token alone does not count).",
        low=4.0,
    )


@dataclass(frozen=True)
class TlsConfig:
    """Zenoh TLS material (``[network.tls]``)."""

    root_ca: Path = setting(REQUIRED, "CA certificate that peers' certificates must chain to.")
    cert: Path | None = setting(
        None, "This node's certificate, for mutual TLS.", rule="with network.tls.key"
    )
    key: Path | None = setting(
        None, "This node's private key, for mutual TLS.", rule="with network.tls.cert"
    )


@dataclass(frozen=True)
class NetworkConfig:
    """How a process joins Zenoh (``[network]``)."""

    mode: str = setting("client", "Through a router, or peer to peer.", choices=MODES)
    connect: tuple[str, ...] = setting(
        ("tcp/127.0.0.1:7447",),
        "Endpoints to connect to, <proto>/<host>:<port>.",
        rule=f"proto one of {', '.join(PROTOCOLS)}; client mode needs one (or scouting)",
    )
    listen: tuple[str, ...] = setting(
        (), "Endpoints to listen on, <proto>/<host>:<port>.", rule="as network.connect"
    )
    multicast_scouting: bool = setting(False, "Discover peers by UDP multicast.")
    tls: TlsConfig | None = setting(
        None,
        "TLS material ([network.tls]: root_ca, cert, key).",
        rule="required when an endpoint is tls/ or quic/",
    )


@dataclass(frozen=True)
class FilesConfig:
    """Where keys are read and results written (``[files]``); relative paths are taken from
    the config file's folder."""

    keys_dir: Path = setting(Path("keys"), "Folder of node keys and the roster (keygen).")
    out_dir: Path = setting(Path("runs/paper"), "Folder of the run's result files.")
    record_inputs: tuple[int, ...] = setting(
        (),
        "Analysis only: these servers write every input share they receive to "
        "out_dir/nodes/server-J.inputs.npz (the colluding-servers experiment).",
        rule="distinct server indices",
    )


@dataclass(frozen=True)
class FaultsConfig:
    """Injected faults, for tests and measurements (``[faults]``)."""

    seed: int = setting(
        0,
        "Seed of the fault decisions; each node draws from a generator of (seed, its name).",
        low=0,
        high=MAX_SEED,
    )
    epoch_unix_s: float | None = setting(
        None,
        "When the fault clock started (Unix time), which partition windows count from; "
        "swarmshare run sets it to its own start; left out: each process's start.",
        low=0.0,
    )
    rules: tuple[Rule, ...] = setting(
        (),
        "Per Zenoh key expression (keys), delay_ms + uniform jitter_ms, loss (drop), extra "
        "hold (reorder, reorder_ms) and duplication (duplicate) of received samples "
        "([[faults.rules]]); the first matching rule applies.",
        rule=f"delays in [0, {MAX_FAULT_DELAY_MS:g}] ms, probabilities in [0, 1]",
    )
    partitions: tuple[Partition, ...] = setting(
        (),
        "Nodes that neither send nor receive during window_s = [start, end) "
        "([[faults.partitions]]).",
        rule="nodes of this mission, 0 <= start < end",
    )
    byzantine: tuple[int, ...] = setting(
        (), "Servers that lie (a test mode).", rule="distinct server indices"
    )
    byzantine_mode: str = setting(
        "random",
        "How they lie: noise as large as the share, 3x the share, the share plus 1e-6 of "
        "itself, or plus 0.99e-9 of itself.",
        choices=BYZANTINE_MODES,
    )
    byzantine_in: tuple[str, ...] = setting(
        ("outputs", "rounds"),
        "Where: answers to agents, the gain computation's messages, zero-mask deals, "
        "refresh deals, re-sharings, recovery answers.",
        rule="any of " + ", ".join(f'"{t}"' for t in BYZANTINE_TARGETS),
    )


@dataclass(frozen=True)
class VehicleConfig:
    """What the agents fly (``[vehicle]``)."""

    kind: str = setting(
        "sim",
        "The built-in double integrator, or PX4 (or swarmshare vehicle-sim) through MAVSDK.",
        choices=VEHICLES,
        rule='"mavsdk" needs timing.speed = 1',
    )
    connection: str = setting(
        "udpin://0.0.0.0:{port}",
        "MAVSDK connection URL of agent i's vehicle; {port} becomes base_port + i.",
        rule=f"scheme one of {', '.join(CONNECTION_SCHEMES)}",
    )
    base_port: int = setting(
        14540,
        "Port of agent 0's vehicle (PX4 SITL: 14540 + instance).",
        low=1,
        rule="base_port + mission.agents - 1 <= 65535",
    )
    takeoff_altitude_m: float = positive(
        2.5, "Altitude z0 the vehicles take off to and fly the mission at, m.", 120.0
    )
    setpoint: str = setting(
        "accel",
        "What is streamed each step: the safety filter's acceleration, or the velocity it "
        "reaches by the end of the step.",
        choices=SETPOINTS,
    )
    connect_timeout_s: float = positive(
        30.0, "How long to wait for the vehicle to appear and report a position, s.", 600.0
    )
    hold_after_s: float = positive(
        0.5,
        "With no new control for this long the vehicle is switched to Hold, s.",
        rule='more than mission.dt_s (for "mavsdk")',
    )
    gust_m_s2: float = setting(
        0.3,
        "Wind on the built-in vehicles: std of a random acceleration per axis "
        "(Ornstein-Uhlenbeck, seeded by mission.seed), m/s^2.",
        low=0.0,
        high=10.0,
    )
    gust_time_s: float = positive(1.0, "Correlation time of that wind, s.", 60.0)
    origin: str = setting(
        "mission",
        "A MAVSDK vehicle's local origin: the mission origin (checked at connect), or its own "
        "(where it stands at connect is its start slot).",
        choices=ORIGINS,
    )

    def url(self, index: int) -> str:
        """Agent ``index``'s connection URL."""
        return self.connection.format(port=self.base_port + index)


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``source`` is where it was loaded from (not compared)."""

    mission: MissionConfig = field(default_factory=MissionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    files: FilesConfig = field(default_factory=FilesConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    source: str = field(default="<defaults>", compare=False)


SECTION_TYPES: Final[dict[str, type[Any]]] = {
    "mission": MissionConfig,
    "control": ControlConfig,
    "protocol": ProtocolConfig,
    "timing": TimingConfig,
    "network": NetworkConfig,
    "files": FilesConfig,
    "faults": FaultsConfig,
    "vehicle": VehicleConfig,
}


def refresh_blocks(cfg: Config) -> int:
    """How many mask blocks a refresh epoch lasts (0: no refresh)."""
    return blocks_within(cfg.protocol.refresh_every_s, cfg.mission.dt_s)


def blocks_within(seconds: float, dt_s: float) -> int:
    """How many whole mask blocks of ``dt_s`` steps ``seconds`` holds (up to rounding: 64
    steps of a dt that is not a binary fraction can come out a hair above the interval)."""
    return math.floor(seconds / (MASK_BLOCK * dt_s) + 1e-9)


def formation_of(cfg: Config) -> Formation:
    """The public formation-control problem of a configuration."""
    return cfg.control.formation(cfg.mission)
