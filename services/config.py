"""Configuration: one TOML file into a tree of typed, frozen dataclasses.

The file has one table per section (``[mission]``, ``[control]``, ``[protocol]``, ``[timing]``,
``[network]``, ``[files]``) whose keys are the field names of the matching dataclass. Every key
is optional and defaults to the paper scenario. Unknown keys, wrong types and values
out of range raise :class:`~protocol.errors.ConfigError` naming the dotted key
(``mission.agents``) and what is allowed.

TOML has no ``None``, so the optional values are spelled:

- ``timing.speed = "max"``: run as fast as possible (``TimingConfig.speed is None``);
- ``mission.failure_window_s = []``: no communication failure;
- ``protocol.points`` and ``[network.tls]``: left out.

Relative paths (``files.*``, ``network.tls.*``) are taken from the config file's directory;
in overrides, which come from the command line, from the current directory.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TypeVar

from swarmshare.protocol.arithmetic import Noise
from swarmshare.protocol.control import Formation, Scales
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.faults import Partition, Rule, key_expr_error
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.protocol.settings import MULT, PRIVACY, RICCATI, Mult, Privacy, Riccati, Settings
from swarmshare.protocol.sharing import Scheme, default_points

#: One of a setting's allowed strings (a mode).
_Choice = TypeVar("_Choice", bound=str)
if TYPE_CHECKING:
    from _typeshed import DataclassInstance

MAX_AGENTS: Final = 64
MIN_SERVERS: Final = 3
MAX_SERVERS: Final = 64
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
#: MAVSDK connection URL schemes.
CONNECTION_SCHEMES: Final = ("udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol")

_MISSION_NAME: Final = re.compile(r"[a-z0-9_-]{1,40}")
#: ``mission.formation_radius_m = "auto"``: the smallest radius, and how far beyond the
#: separation floor (see :func:`neighbour_floor`) neighbours then sit apart.
AUTO_RADIUS_MIN_M: Final = 2.0
AUTO_RADIUS_MARGIN_M: Final = 0.5
_ENDPOINT: Final = re.compile(
    r"(?P<proto>[A-Za-z0-9]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(?P<port>[0-9]{1,5})"
)
_PATH_KEYS: Final = frozenset(
    {
        "files.keys_dir",
        "files.out_dir",
        "network.tls.root_ca",
        "network.tls.cert",
        "network.tls.key",
    }
)
# How a None field is written in TOML; None fields not listed here are left out.
_NONE_AS: Final[Mapping[str, object]] = {"mission.failure_window_s": (), "timing.speed": "max"}


# --- the tree -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Obstacle:
    """A circular no-fly zone.

    Attributes
    ----------
    center_m:
        Centre (x, y) in metres.
    radius_m:
        Radius in metres, > 0.
    """

    center_m: tuple[float, float]
    radius_m: float


PAPER_OBSTACLES: Final = (Obstacle((8.0, 5.0), 3.0), Obstacle((18.0, 7.0), 3.0))


@dataclass(frozen=True)
class MissionConfig:
    """The scenario.

    Attributes
    ----------
    name:
        Mission name, 1–40 characters of ``[a-z0-9_-]``; part of every Zenoh key expression.
    agents:
        Number of agents N, 1..64.
    dt_s:
        Sampling interval Ts, 0.01..1 s.
    duration_s:
        Mission length, (0, 3600] s.
    horizon:
        Prediction horizon Np in steps, 1..50.
    formation_radius_m:
        Radius R of the formation circle, > 0, with neighbours at least the separation floor
        apart (:func:`neighbour_floor`); ``"auto"`` in a file (the default) is the smallest
        radius (in whole centimetres) that puts them :data:`AUTO_RADIUS_MARGIN_M` beyond it, at
        least :data:`AUTO_RADIUS_MIN_M`.
    theta0_rad:
        Angle of agent 0's slot on the circle.
    start_m, goal_m:
        Where the formation centre starts (A) and ends (B), (x, y) in metres.
    cruise_speed_m_s:
        Speed of the formation centre along its path, > 0 and at most the speed limit.
    obstacles:
        Circular obstacles (``[[mission.obstacles]]``).
    failure_window_s:
        ``(start, end)`` of the agent–server communication cut, ``0 <= start < end``, or
        ``None`` for no failure.
    owner:
        Index of the agent that shares the formation weights (``model`` privacy), in
        ``[0, agents)``.
    seed:
        Seed of the scenario's public randomness (start jitter), >= 0. Never used for secrets.
    start_jitter_m:
        Size of the random perturbation of the start positions, >= 0.
    groups:
        1, or 2 formations of half the agents each: the second flies from goal to start
        (two formations crossing).
    swap_slots:
        Every agent's slot moves to the opposite slot of its circle along the way.
    path_margin_m:
        The planned centre path keeps ``formation_radius_m + path_margin_m`` from every
        obstacle's edge; negative squeezes the formation through gaps narrower than itself.
    """

    name: str = "paper"
    agents: int = 6
    dt_s: float = 0.1
    duration_s: float = 40.0
    horizon: int = 10
    formation_radius_m: float = 2.0
    theta0_rad: float = 0.0
    start_m: tuple[float, float] = (0.0, 0.0)
    goal_m: tuple[float, float] = (30.0, 10.0)
    cruise_speed_m_s: float = 1.0
    obstacles: tuple[Obstacle, ...] = PAPER_OBSTACLES
    failure_window_s: tuple[float, float] | None = (10.0, 15.0)
    owner: int = 0
    seed: int = 0
    start_jitter_m: float = 0.0
    groups: int = 1
    swap_slots: bool = False
    path_margin_m: float = 0.5

    @property
    def steps(self) -> int:
        """Number of control steps, ``round(duration_s / dt_s)``."""
        return round(self.duration_s / self.dt_s)


@dataclass(frozen=True)
class ControlConfig:
    """Controller weights and the safety filter's limits; all > 0.

    Attributes
    ----------
    position_weight, shape_weight, effort_weight:
        Weights of the position error, the neighbour shape term and the control effort.
    accel_limit_m_s2:
        Bound on each of ``|a_x|`` and ``|a_y|``.
    speed_limit_m_s:
        Bound on ``|v|``.
    min_separation_m:
        Minimum pairwise distance ``d_min``.
    separation:
        Run the private separation test on shares and obey its bearings.
    alert_radius_m:
        A pair is alerted when its predicted distance is below this, > ``min_separation_m``.
    lookahead_s:
        Prediction times of the separation test, 1..4 values in [0, 5] s.
    plan_steps:
        D, 1..10: each answer carries the next D inputs of the plan from its step's state, so
        that an answer up to D - 1 steps late still gives a secure control (delays of up to
        (D - 1) Ts end to end cost no step).
    wind_compensation:
        Each agent estimates the acceleration it feels beyond its own command (wind) from its
        last two states and flies against it; local, nothing is sent.
    """

    position_weight: float = 10.0
    shape_weight: float = 5.0
    effort_weight: float = 0.1
    accel_limit_m_s2: float = 2.0
    speed_limit_m_s: float = 3.0
    min_separation_m: float = 0.8
    separation: bool = True
    alert_radius_m: float = 1.5
    lookahead_s: tuple[float, ...] = (0.0, 0.5, 1.0)
    plan_steps: int = 4
    wind_compensation: bool = True

    def formation(self, mission: MissionConfig) -> Formation:
        """The public formation-control problem of this mission.

        Parameters
        ----------
        mission:
            Supplies the number of agents, the sampling interval and the horizon.

        Returns
        -------
        Formation
            With a ring of neighbours.
        """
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
    """Secret sharing and the secure protocol.

    Attributes
    ----------
    servers:
        Number of servers n, 3..64.
    threshold:
        Sharing degree t, ``1..servers-1``; ``model`` privacy needs
        ``servers >= 2 * threshold + 2`` and ``reshare`` multiplication
        ``servers >= 2 * threshold + 1``.
    points:
        One distinct, finite, non-zero evaluation point per server, or ``None`` for
        :func:`protocol.sharing.default_points`.
    state_sigma:
        Standard deviation of the agents' state-sharing polynomial coefficients, > 0.
    share_ratio, mask_ratio:
        Noise levels of :class:`protocol.arithmetic.Noise`, > 0.
    privacy:
        ``"state"`` (public model) or ``"model"`` (secret model).
    riccati:
        ``"cached"`` (gains computed once) or ``"per-step"``.
    mult:
        Multiplication protocol, ``"beaver"`` or ``"reshare"``.
    prediction_steps:
        Steps of reference trajectory published ahead, 0..600.
    separation_mask_log_std:
        Std of the log of the separation test's secret positive masks, 0..10.
    """

    servers: int = 13
    threshold: int = 4
    points: tuple[float, ...] | None = None
    state_sigma: float = 1000.0
    share_ratio: float = 10.0
    mask_ratio: float = 1.0
    privacy: Privacy = "model"
    riccati: Riccati = "cached"
    mult: Mult = "beaver"
    prediction_steps: int = 60
    separation_mask_log_std: float = 5.0

    def scheme(self) -> Scheme:
        """The sharing scheme: the configured or default points, degree ``threshold``."""
        points = self.points if self.points is not None else default_points(self.servers)
        return Scheme(points, self.threshold)

    def noise(self) -> Noise:
        """The servers' noise levels."""
        return Noise(share_ratio=self.share_ratio, mask_ratio=self.mask_ratio)

    def settings(self, scales: Scales | None = None) -> Settings:
        """The protocol choices of :mod:`protocol.simulation`'s programs."""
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


@dataclass(frozen=True)
class TimingConfig:
    """Pacing and deadlines; all durations > 0, in seconds.

    Attributes
    ----------
    speed:
        Real-time factor (> 0), or ``None`` to run as fast as possible (TOML ``"max"``).
    input_wait_s, output_wait_s:
        How long servers wait for input shares and agents for output shares within a step;
        each less than ``mission.dt_s`` unless ``speed`` is ``None``.
    round_timeout_s:
        Deadline of one server-to-server round.
    max_wait_s:
        At full speed, how long an agent waits for its control before falling back.
    straggler_wait_s:
        Once an agent holds enough output shares to decode its control and read the
        separation test with one share to spare, how much longer it waits for the rest (a
        slow server costs this, not the whole output wait, every step).
    silence_s:
        How long (>= 4) a server counts another as up without hearing from it (servers send
        each other a sealed heartbeat 4 times in that time): a liveliness token alone does
        not keep a crashed server in the live view (anyone on a plain-TCP router can copy a genuine
        token and keep declaring it).
    """

    speed: float | None = 1.0
    input_wait_s: float = 0.09
    output_wait_s: float = 0.09
    round_timeout_s: float = 0.5
    max_wait_s: float = 2.0
    straggler_wait_s: float = 0.01
    silence_s: float = 20.0


@dataclass(frozen=True)
class TlsConfig:
    """Zenoh TLS material (``[network.tls]``).

    Attributes
    ----------
    root_ca:
        CA certificate that peers' certificates must chain to.
    cert, key:
        This node's certificate and private key, for mutual TLS; both or neither.
    """

    root_ca: Path
    cert: Path | None = None
    key: Path | None = None


@dataclass(frozen=True)
class NetworkConfig:
    """How this process joins Zenoh.

    Attributes
    ----------
    mode:
        ``"client"`` (through a router) or ``"peer"``.
    connect, listen:
        Endpoints ``<proto>/<host>:<port>``, proto one of tcp, udp, tls, quic.
    multicast_scouting:
        Discover peers by UDP multicast.
    tls:
        TLS material, required when an endpoint is ``tls/`` or ``quic/``.
    """

    mode: str = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: TlsConfig | None = None


@dataclass(frozen=True)
class FilesConfig:
    """Where keys are read and results written.

    Attributes
    ----------
    keys_dir:
        Directory of node keys and the roster (``swarmshare keygen``).
    out_dir:
        Directory of the run's result files.
    record_inputs:
        Servers that write every input share they receive to
        ``out_dir/nodes/server-J.inputs.npz`` at shutdown: an analysis feature for the
        colluding-servers experiment (``swarmshare bench collusion``), never for deployment.
    """

    keys_dir: Path = Path("keys")
    out_dir: Path = Path("runs/paper")
    record_inputs: tuple[int, ...] = ()


@dataclass(frozen=True)
class FaultsConfig:
    """Injected faults, for tests and measurements (``[faults]``).

    Attributes
    ----------
    seed:
        Seed of the fault decisions, >= 0; each node draws from its own generator derived
        from this seed and its name (:func:`protocol.faults.node_rng`).
    epoch_unix_s:
        When the fault clock started (Unix time), which partition windows count from;
        ``swarmshare run`` sets it to its own start, ``None`` counts from each process's start.
    rules:
        Per key expression, delay, jitter, loss, reordering and duplication of received
        samples (``[[faults.rules]]``, :class:`protocol.faults.Rule`); the first match applies.
    partitions:
        Nodes cut from everyone for a window (``[[faults.partitions]]``).
    byzantine:
        Server indices that send wrong shares (a test mode).
    byzantine_mode:
        How they are wrong: ``"random"`` (noise as large as the share), ``"scaled"`` (3x the
        share), ``"offset"`` (the share plus 1e-6 of itself: small, consistent-looking) or
        ``"subtle"`` (plus 0.99e-9 of itself, inside a 1e-9 relative tolerance).
    byzantine_in:
        Where: ``"outputs"`` (to agents), ``"rounds"`` (the gain computation's messages to
        servers), ``"masks"`` (as a zero-mask dealer, a sharing of
        :data:`protocol.faults.MASK_BIAS` instead of zero), ``"resharing"`` (as a combiner
        of the gain computation's re-sharings, ``h +`` :data:`protocol.faults.RESHARE_SHIFT`
        instead of its share h, consistently), ``"recovery"`` (as a helper of a restarted
        server, its gain and mask shares tampered as ``byzantine_mode`` says), or several.
    """

    seed: int = 0
    epoch_unix_s: float | None = None
    rules: tuple[Rule, ...] = ()
    partitions: tuple[Partition, ...] = ()
    byzantine: tuple[int, ...] = ()
    byzantine_mode: str = "random"
    byzantine_in: tuple[str, ...] = ("outputs", "rounds")


@dataclass(frozen=True)
class VehicleConfig:
    """What the agents fly (``[vehicle]``).

    Attributes
    ----------
    kind:
        ``"sim"`` (the built-in double integrator) or ``"mavsdk"`` (PX4, or
        ``swarmshare vehicle-sim``, through MAVSDK; real time only: ``timing.speed = 1``).
    connection:
        MAVSDK connection URL of agent i's vehicle; ``{port}`` becomes ``base_port + i``.
    base_port:
        Port of agent 0's vehicle (PX4 SITL: 14540 + instance).
    takeoff_altitude_m:
        Altitude z0 the vehicles take off to and fly the 2-D mission at, (0, 120] m.
    setpoint:
        What is streamed each step: ``"accel"`` (the safety filter's output as is) or
        ``"velocity"`` (the velocity it reaches by the end of the step).
    connect_timeout_s:
        How long to wait for the vehicle to appear and report a position, (0, 600] s.
    hold_after_s:
        With no new control for this long the driver switches the vehicle to Hold,
        > ``mission.dt_s`` (checked for ``"mavsdk"``); the next control takes offboard
        control back.
    gust_m_s2, gust_time_s:
        Wind on the built-in vehicles: a random acceleration per axis with this std,
        [0, 10] m/s^2, correlated over this time, (0, 60] s (Ornstein-Uhlenbeck), drawn from
        the public ``mission.seed``. Without it the local fallback tracks its reference as
        well as the formation controller and a link cut shows no degradation.
    origin:
        ``"mission"``: a MAVSDK vehicle's local NED origin is the mission origin (the emulator,
        or PX4 fleets given one shared origin), checked at connect; ``"start"``: each vehicle's
        own origin, wherever it is; where it stands at connect is taken as its start slot
        (PX4 SITL instances, drones whose origin is their own first GPS fix).
    """

    kind: str = "sim"
    connection: str = "udpin://0.0.0.0:{port}"
    base_port: int = 14540
    takeoff_altitude_m: float = 2.5
    setpoint: str = "accel"
    connect_timeout_s: float = 30.0
    hold_after_s: float = 0.5
    gust_m_s2: float = 0.3
    gust_time_s: float = 1.0
    origin: str = "mission"

    def url(self, index: int) -> str:
        """Agent ``index``'s connection URL."""
        return self.connection.format(port=self.base_port + index)


@dataclass(frozen=True)
class Config:
    """The whole configuration.

    Attributes
    ----------
    mission, control, protocol, timing, network, files, faults, vehicle:
        The sections.
    source:
        Where it was loaded from (not part of equality).
    """

    mission: MissionConfig = field(default_factory=MissionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    files: FilesConfig = field(default_factory=FilesConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    source: str = field(default="<defaults>", compare=False)


_SECTION_TYPES: Final[Mapping[str, type[DataclassInstance]]] = {
    "mission": MissionConfig,
    "control": ControlConfig,
    "protocol": ProtocolConfig,
    "timing": TimingConfig,
    "network": NetworkConfig,
    "files": FilesConfig,
    "faults": FaultsConfig,
    "vehicle": VehicleConfig,
}


def formation_of(cfg: Config) -> Formation:
    """The public formation-control problem of a configuration (see ControlConfig.formation)."""
    return cfg.control.formation(cfg.mission)


# --- loading ------------------------------------------------------------------------------------


def load_config(path: Path, overrides: Mapping[str, object] | None = None) -> Config:
    """Load and validate a TOML configuration file.

    Parameters
    ----------
    path:
        The file. Relative paths inside it are taken from its directory.
    overrides:
        Dotted keys and values (``{"protocol.privacy": "state", "timing.speed": "max"}``)
        applied over the file before validation; see :func:`parse_config`.

    Returns
    -------
    Config
        The validated configuration, ``source`` set to ``str(path)``.

    Raises
    ------
    ConfigError
        Keyed by the path if the file is missing, unreadable or not valid TOML (the message
        carries TOML's line and column); keyed by the dotted key for a bad value.
    """
    data = _read_toml(path)
    return parse_config(
        data, source=str(path), base_dir=path.absolute().parent, overrides=overrides
    )


def parse_config(
    data: Mapping[str, object],
    *,
    source: str,
    base_dir: Path | None = None,
    overrides: Mapping[str, object] | None = None,
) -> Config:
    """Validate parsed TOML into a :class:`Config`.

    Parameters
    ----------
    data:
        The parsed document (``tomllib.loads``), section tables at the top.
    source:
        Where it came from, for :attr:`Config.source`.
    base_dir:
        Directory that relative paths are taken from; ``None`` leaves them relative.
    overrides:
        Dotted keys (``"mission.agents"``, ``"network.tls.root_ca"``) and values, set before
        validation; a value may be written as in TOML or as the field's Python value. Relative
        paths in overrides are taken from the current directory.

    Returns
    -------
    Config
        The validated configuration.

    Raises
    ------
    ConfigError
        Naming the dotted key: an unknown key (in the data or the overrides), a wrong type, a
        value out of range, or values that contradict each other.
    """
    raw = _apply_overrides(data, overrides or {})
    _reject_unknown("", raw, SECTIONS)
    control = _control(_section(raw, "control"))
    mission = _mission(_section(raw, "mission"), control)
    _check_cruise(mission, control)
    protocol = _protocol(_section(raw, "protocol"))
    _check_separation(control, protocol)
    timing = _timing(_section(raw, "timing"), mission.dt_s)
    return Config(
        mission=mission,
        control=control,
        protocol=protocol,
        timing=timing,
        network=_network(_section(raw, "network"), base_dir),
        files=_files(_section(raw, "files"), base_dir, protocol.servers),
        faults=_faults(_section(raw, "faults"), mission, protocol),
        vehicle=_vehicle(_section(raw, "vehicle"), mission, timing),
        source=source,
    )


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "no such config file") from None
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read the config file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), f"not UTF-8 text: {exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"invalid TOML: {exc}") from exc


# --- overrides ----------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[str, object]:
    """Split a command-line override ``KEY=VALUE`` into a dotted key and a value.

    The value is read as a TOML value (``8``, ``0.05``, ``true``, ``[10, 15]``, ``"x"``); text
    that is not one is taken as a plain string, so ``protocol.privacy=state`` works unquoted.

    Parameters
    ----------
    text:
        ``"mission.agents=8"``.

    Returns
    -------
    tuple of (str, object)
        The key and the value.

    Raises
    ------
    ConfigError
        If there is no ``=`` or the key is empty.
    """
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(text, "an override must look like KEY=VALUE, e.g. mission.agents=8")
    try:
        return key, tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


@cache
def _known_keys() -> tuple[str, ...]:
    keys = [f"{s}.{name}" for s in SECTIONS for name in _names(_SECTION_TYPES[s])]
    return (*keys, *(f"network.tls.{name}" for name in _names(TlsConfig)))


def _apply_overrides(
    data: Mapping[str, object], overrides: Mapping[str, object]
) -> dict[str, object]:
    raw: dict[str, object] = copy.deepcopy(dict(data))
    for dotted, value in overrides.items():
        if dotted not in _known_keys():
            raise ConfigError(dotted, "unknown key" + _override_hint(dotted))
        _assign(raw, dotted.split("."), _override_value(dotted, value))
    return raw


def _override_hint(dotted: str) -> str:
    section, dot, _ = dotted.partition(".")
    if section not in SECTIONS:
        return _suggest(section, SECTIONS)
    if not dot:
        example = f"{section}.{_names(_SECTION_TYPES[section])[0]}"
        return f"; an override names one field, e.g. {example!r}"
    return _suggest(dotted, [key for key in _known_keys() if key.startswith(f"{section}.")])


def _override_value(dotted: str, value: object) -> object:
    if dotted in _PATH_KEYS and isinstance(value, str | Path) and str(value):
        return str(Path(value).expanduser().absolute())
    return value


def _assign(raw: dict[str, object], parts: Sequence[str], value: object) -> None:
    node = raw
    for depth, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = {}
        elif not isinstance(child, Mapping):
            key = ".".join(parts[: depth + 1])
            raise ConfigError(key, f"expected a table, got {_show(child)}")
        node[part] = child = dict(child)
        node = child
    node[parts[-1]] = value


# --- sections -----------------------------------------------------------------------------------


def _section(raw: Mapping[str, object], name: str) -> _Table:
    return _Table(name, raw.get(name, {}), _names(_SECTION_TYPES[name]), _default_data()[name])


def _mission(t: _Table, control: ControlConfig) -> MissionConfig:
    agents = t.integer("agents", 1, MAX_AGENTS)
    groups = t.integer("groups", 1, min(2, agents), hint=f" (mission.agents = {agents})")
    radius = _formation_radius(t, agents // groups, control, t.positive("cruise_speed_m_s"))
    return MissionConfig(
        name=_mission_name(t),
        agents=agents,
        dt_s=t.number("dt_s", 0.01, 1.0),
        duration_s=t.positive("duration_s", 3600.0),
        horizon=t.integer("horizon", 1, 50),
        formation_radius_m=radius,
        theta0_rad=t.number("theta0_rad"),
        start_m=t.pair("start_m"),
        goal_m=t.pair("goal_m"),
        cruise_speed_m_s=t.positive("cruise_speed_m_s"),
        obstacles=_obstacles(t),
        failure_window_s=_failure_window(t),
        owner=t.integer(
            "owner", 0, agents - 1, hint=f" (an agent index; mission.agents = {agents})"
        ),
        seed=t.integer("seed", 0, 2**63 - 1),
        start_jitter_m=t.number("start_jitter_m", 0.0),
        groups=groups,
        swap_slots=t.flag("swap_slots"),
        path_margin_m=t.number("path_margin_m", -radius, 100.0),
    )


def neighbour_floor(control: ControlConfig, cruise_m_s: float) -> tuple[float, str]:
    """How far apart neighbouring slots must be, and what sets it: the alert radius with the
    separation test on (closer neighbours would alert each other all mission long and tear
    the formation apart); without it, the minimum separation plus the braking distance at
    cruise speed."""
    if control.separation:
        return control.alert_radius_m, "control.alert_radius_m"
    braking = cruise_m_s**2 / (2 * control.accel_limit_m_s2)
    return (
        control.min_separation_m + braking,
        "control.min_separation_m plus the braking distance at cruise speed",
    )


def auto_radius_m(per_group: int, control: ControlConfig, cruise_m_s: float) -> float:
    """``formation_radius_m = "auto"`` for formations of ``per_group`` agents."""
    if per_group <= 1:
        return AUTO_RADIUS_MIN_M
    floor, _ = neighbour_floor(control, cruise_m_s)
    chord = 2 * math.sin(math.pi / per_group)  # per metre of radius
    centimetres = math.ceil(100 * (floor + AUTO_RADIUS_MARGIN_M) / chord - 1e-9)
    return max(AUTO_RADIUS_MIN_M, centimetres / 100)


def _formation_radius(
    t: _Table, per_group: int, control: ControlConfig, cruise_m_s: float
) -> float:
    if t.get("formation_radius_m") == "auto":
        return auto_radius_m(per_group, control, cruise_m_s)
    floor, why = neighbour_floor(control, cruise_m_s)
    chord = 2 * math.sin(math.pi / per_group) if per_group > 1 else None  # per metre of radius
    radius = t.positive("formation_radius_m")
    if chord is not None and radius * chord < floor - 1e-9:
        raise ConfigError(
            t.key("formation_radius_m"),
            f"{radius!r} puts neighbouring slots of a {per_group}-agent formation "
            f"{radius * chord:.2f} m apart, inside {why} ({floor:g} m): use at least "
            f'{floor / chord:.2f} m, or "auto"',
        )
    return radius


def _mission_name(t: _Table) -> str:
    key = t.key("name")
    name = _as_str(key, t.get("name"))
    if not _MISSION_NAME.fullmatch(name):
        raise ConfigError(
            key,
            "must be 1 to 40 characters from a-z, 0-9, '_' and '-' (it is part of Zenoh key "
            f"expressions), got {name!r}",
        )
    return name


def _obstacles(t: _Table) -> tuple[Obstacle, ...]:
    key = t.key("obstacles")
    items = _as_list(key, t.get("obstacles"))
    return tuple(_obstacle(f"{key}[{i}]", item) for i, item in enumerate(items))


def _obstacle(key: str, value: object) -> Obstacle:
    o = _Table(key, value, _names(Obstacle))
    return Obstacle(center_m=o.pair("center_m"), radius_m=o.positive("radius_m"))


def _failure_window(t: _Table) -> tuple[float, float] | None:
    key = t.key("failure_window_s")
    value = t.get("failure_window_s")
    if value is None or (isinstance(value, list | tuple) and not value):
        return None
    start, end = _as_pair(key, value)
    if not 0.0 <= start < end:
        raise ConfigError(
            key, f"must be [start, end] with 0 <= start < end, or [] for none, got {[start, end]}"
        )
    return start, end


def _control(t: _Table) -> ControlConfig:
    return ControlConfig(
        position_weight=t.positive("position_weight"),
        shape_weight=t.positive("shape_weight"),
        effort_weight=t.positive("effort_weight"),
        accel_limit_m_s2=t.positive("accel_limit_m_s2"),
        speed_limit_m_s=t.positive("speed_limit_m_s"),
        min_separation_m=t.positive("min_separation_m"),
        separation=t.flag("separation"),
        alert_radius_m=_alert_radius(t),
        lookahead_s=_lookahead(t),
        plan_steps=t.integer("plan_steps", 1, 10),
        wind_compensation=t.flag("wind_compensation"),
    )


def _alert_radius(t: _Table) -> float:
    radius, floor = t.positive("alert_radius_m"), t.positive("min_separation_m")
    if radius <= floor:
        raise ConfigError(
            t.key("alert_radius_m"),
            f"must exceed control.min_separation_m ({floor!r}), got {radius!r}",
        )
    return radius


def _lookahead(t: _Table) -> tuple[float, ...]:
    key = t.key("lookahead_s")
    items = _as_list(key, t.get("lookahead_s"))
    if not 1 <= len(items) <= 4:
        raise ConfigError(key, f"expected 1 to 4 times, got {len(items)}")
    values = tuple(_as_float(f"{key}[{k}]", v) for k, v in enumerate(items))
    for k, v in enumerate(values):
        _check_range(f"{key}[{k}]", v, 0.0, 5.0)
    return values


def _check_separation(control: ControlConfig, protocol: ProtocolConfig) -> None:
    need = 2 * protocol.threshold + 2
    if control.separation and protocol.servers < need:
        raise ConfigError(
            "control.separation",
            f"needs protocol.servers >= 2 * threshold + 2 = {need} (degree-2t outputs, "
            f"checked with a share to spare), got {protocol.servers}; set it to false or use "
            "more servers",
        )


def _check_cruise(mission: MissionConfig, control: ControlConfig) -> None:
    if mission.cruise_speed_m_s > control.speed_limit_m_s:
        raise ConfigError(
            "mission.cruise_speed_m_s",
            f"must be at most control.speed_limit_m_s ({control.speed_limit_m_s!r}), "
            f"got {mission.cruise_speed_m_s!r}",
        )


def _protocol(t: _Table) -> ProtocolConfig:
    servers = t.integer("servers", MIN_SERVERS, MAX_SERVERS)
    threshold = t.integer("threshold", 1, servers - 1, hint=f" (protocol.servers = {servers})")
    privacy = t.choice("privacy", PRIVACY)
    mult = t.choice("mult", MULT)
    _check_quorum(t.key("threshold"), servers, threshold, privacy=privacy, mult=mult)
    return ProtocolConfig(
        servers=servers,
        threshold=threshold,
        points=_points(t, servers),
        state_sigma=t.positive("state_sigma"),
        share_ratio=t.positive("share_ratio"),
        mask_ratio=t.positive("mask_ratio"),
        privacy=privacy,
        riccati=t.choice("riccati", RICCATI),
        mult=mult,
        prediction_steps=t.integer("prediction_steps", 0, 600),
        separation_mask_log_std=t.number("separation_mask_log_std", 0.0, 10.0),
    )


def _check_quorum(key: str, servers: int, threshold: int, *, privacy: str, mult: str) -> None:
    # Model privacy's outputs are degree 2t, and agents decode them only with a share to
    # spare (2t + 2); degree reduction combines 2t + 1 servers' re-sharings.
    if privacy == "model" and servers < 2 * threshold + 2:
        raise ConfigError(
            key,
            'protocol.privacy = "model" needs protocol.servers >= 2 * threshold + 2, so at '
            f"most {(servers - 2) // 2} with {servers} servers, got {threshold}",
        )
    if mult == "reshare" and servers < 2 * threshold + 1:
        raise ConfigError(
            key,
            'protocol.mult = "reshare" needs protocol.servers >= 2 * threshold + 1, so at '
            f"most {(servers - 1) // 2} with {servers} servers, got {threshold}",
        )


def _points(t: _Table, servers: int) -> tuple[float, ...] | None:
    key = t.key("points")
    value = t.values.get("points")
    if value is None:
        return None
    items = _as_list(key, value)
    if len(items) != servers:
        raise ConfigError(
            key, f"expected {servers} numbers, one per server (protocol.servers), got {len(items)}"
        )
    points = tuple(_as_float(f"{key}[{i}]", item) for i, item in enumerate(items))
    for i, point in enumerate(points):
        if point == 0.0:
            raise ConfigError(f"{key}[{i}]", "must be non-zero (the secret sits at 0)")
        if point in points[:i]:
            first = points.index(point)
            raise ConfigError(
                f"{key}[{i}]", f"repeats {key}[{first}] = {point!r}; must be distinct"
            )
    return points


def _timing(t: _Table, dt_s: float) -> TimingConfig:
    speed = _speed(t)
    return TimingConfig(
        speed=speed,
        input_wait_s=_wait(t, "input_wait_s", dt_s, speed),
        output_wait_s=_wait(t, "output_wait_s", dt_s, speed),
        round_timeout_s=t.positive("round_timeout_s"),
        max_wait_s=t.positive("max_wait_s"),
        straggler_wait_s=_wait(t, "straggler_wait_s", dt_s, speed),
        silence_s=t.number("silence_s", 4.0, None),
    )


def _speed(t: _Table) -> float | None:
    value = t.get("speed")
    if value is None or value == "max":
        return None
    if isinstance(value, str):
        raise ConfigError(t.key("speed"), f'expected a number > 0 or "max", got {value!r}')
    return t.positive("speed")


def _wait(t: _Table, name: str, dt_s: float, speed: float | None) -> float:
    wait = t.positive(name)
    if speed is not None and wait >= dt_s:
        raise ConfigError(
            t.key(name),
            f'must be < mission.dt_s ({dt_s!r}) unless timing.speed = "max", got {wait!r}',
        )
    return wait


def _network(t: _Table, base: Path | None) -> NetworkConfig:
    cfg = NetworkConfig(
        mode=t.choice("mode", MODES),
        connect=_endpoints(t, "connect"),
        listen=_endpoints(t, "listen"),
        multicast_scouting=t.flag("multicast_scouting"),
        tls=_tls(t, base),
    )
    _check_network(cfg)
    return cfg


def _endpoints(t: _Table, name: str) -> tuple[str, ...]:
    key = t.key(name)
    items = _as_list(key, t.get(name))
    return tuple(_endpoint(f"{key}[{i}]", item) for i, item in enumerate(items))


def check_endpoint(key: str, value: object) -> str:
    """A Zenoh endpoint ``<proto>/<host>:<port>``, or :class:`ConfigError` naming ``key``."""
    return _endpoint(key, value)


def _endpoint(key: str, value: object) -> str:
    text = _as_str(key, value)
    match = _ENDPOINT.fullmatch(text)
    if match is None or match["proto"] not in PROTOCOLS:
        raise ConfigError(
            key,
            f"expected <proto>/<host>:<port> with proto one of {', '.join(PROTOCOLS)} "
            f"(e.g. 'tcp/127.0.0.1:7447'), got {text!r}",
        )
    if not 1 <= int(match["port"]) <= 65535:
        raise ConfigError(key, f"port must be in [1, 65535], got {match['port']} in {text!r}")
    return text


def _tls(t: _Table, base: Path | None) -> TlsConfig | None:
    value = t.values.get("tls")
    if value is None:
        return None
    tls = _Table(t.key("tls"), value, _names(TlsConfig))
    cert, key = tls.optional_path("cert", base), tls.optional_path("key", base)
    if (cert is None) != (key is None):
        raise ConfigError(
            tls.key("key" if key is None else "cert"),
            "network.tls.cert and network.tls.key go together: give both (mutual TLS) or neither",
        )
    return TlsConfig(root_ca=tls.path("root_ca", base), cert=cert, key=key)


def _check_network(cfg: NetworkConfig) -> None:
    if cfg.mode == "client" and not cfg.connect and not cfg.multicast_scouting:
        raise ConfigError(
            "network.connect",
            'mode "client" needs at least one endpoint (or network.multicast_scouting = true)',
        )
    secure = [e for e in (*cfg.connect, *cfg.listen) if e.split("/", 1)[0] in ("tls", "quic")]
    if secure and cfg.tls is None:
        raise ConfigError(
            "network.tls", f"endpoint {secure[0]!r} needs a [network.tls] table with root_ca"
        )


def _files(t: _Table, base: Path | None, servers: int) -> FilesConfig:
    return FilesConfig(
        keys_dir=t.path("keys_dir", base),
        out_dir=t.path("out_dir", base),
        record_inputs=_server_list(t, "record_inputs", servers),
    )


def _vehicle(t: _Table, mission: MissionConfig, timing: TimingConfig) -> VehicleConfig:
    top = 65535 - (mission.agents - 1)
    cfg = VehicleConfig(
        kind=t.choice("kind", VEHICLES),
        connection=_connection(t),
        base_port=t.integer("base_port", 1, top, hint=f" (mission.agents = {mission.agents})"),
        takeoff_altitude_m=t.positive("takeoff_altitude_m", 120.0),
        setpoint=t.choice("setpoint", SETPOINTS),
        connect_timeout_s=t.positive("connect_timeout_s", 600.0),
        hold_after_s=t.positive("hold_after_s"),
        gust_m_s2=t.number("gust_m_s2", 0.0, 10.0),
        gust_time_s=t.positive("gust_time_s", 60.0),
        origin=t.choice("origin", ("mission", "start")),
    )
    if cfg.kind == "sim":
        return cfg
    if cfg.hold_after_s <= mission.dt_s:
        raise ConfigError(
            t.key("hold_after_s"),
            f"must exceed mission.dt_s ({mission.dt_s!r}), got {cfg.hold_after_s!r}",
        )
    if timing.speed != 1.0:
        speed = "max" if timing.speed is None else repr(timing.speed)
        raise ConfigError(
            t.key("kind"),
            f'"mavsdk" vehicles fly in real time: needs timing.speed = 1.0, got {speed}',
        )
    return cfg


def _connection(t: _Table) -> str:
    key = t.key("connection")
    text = _as_str(key, t.get("connection"))
    scheme, sep, _ = text.partition("://")
    if not sep or scheme not in CONNECTION_SCHEMES:
        raise ConfigError(
            key,
            "expected a MAVSDK connection URL such as 'udpin://0.0.0.0:{port}', scheme one of "
            f"{', '.join(CONNECTION_SCHEMES)}, got {text!r}",
        )
    try:
        text.format(port=0)
    except (KeyError, IndexError, ValueError):
        raise ConfigError(
            key, f"'{{port}}' is the only substitution allowed, got {text!r}"
        ) from None
    return text


def _faults(t: _Table, mission: MissionConfig, protocol: ProtocolConfig) -> FaultsConfig:
    epoch = t.values.get("epoch_unix_s")
    rules_key, parts_key = t.key("rules"), t.key("partitions")
    return FaultsConfig(
        seed=t.integer("seed", 0, 2**63 - 1),
        epoch_unix_s=None if epoch is None else t.number("epoch_unix_s", 0.0),
        rules=tuple(
            _fault_rule(f"{rules_key}[{i}]", item)
            for i, item in enumerate(_as_list(rules_key, t.get("rules")))
        ),
        partitions=tuple(
            _partition(f"{parts_key}[{i}]", item, protocol.servers, mission.agents)
            for i, item in enumerate(_as_list(parts_key, t.get("partitions")))
        ),
        byzantine=_byzantine(t, protocol.servers),
        byzantine_mode=t.choice("byzantine_mode", BYZANTINE_MODES),
        byzantine_in=_byzantine_in(t),
    )


#: How a Byzantine test server corrupts its shares, and where.
BYZANTINE_MODES: Final = ("random", "scaled", "offset", "subtle")
BYZANTINE_TARGETS: Final = ("outputs", "rounds", "masks", "resharing", "recovery")


def _byzantine(t: _Table, servers: int) -> tuple[int, ...]:
    return _server_list(t, "byzantine", servers)


def _server_list(t: _Table, name: str, servers: int) -> tuple[int, ...]:
    """A list of distinct server indices, sorted."""
    key = t.key(name)
    items = [_as_int(f"{key}[{k}]", v) for k, v in enumerate(_as_list(key, t.get(name)))]
    for k, v in enumerate(items):
        _check_range(f"{key}[{k}]", v, 0, servers - 1, hint=f" (protocol.servers = {servers})")
    if len(set(items)) != len(items):
        raise ConfigError(key, f"lists a server twice: {items}")
    return tuple(sorted(items))


def _byzantine_in(t: _Table) -> tuple[str, ...]:
    key = t.key("byzantine_in")
    items = [_as_str(f"{key}[{k}]", v) for k, v in enumerate(_as_list(key, t.get("byzantine_in")))]
    for k, v in enumerate(items):
        if v not in BYZANTINE_TARGETS:
            allowed = ", ".join(f'"{target}"' for target in BYZANTINE_TARGETS)
            raise ConfigError(f"{key}[{k}]", f"must be one of {allowed}, got {v!r}")
    return tuple(items)


_RULE_DEFAULTS: Final[Mapping[str, object]] = {
    f.name: f.default for f in dataclasses.fields(Rule) if f.default is not dataclasses.MISSING
}
#: Longest injectable delay; anything longer is a partition.
MAX_FAULT_DELAY_MS: Final = 60_000.0


def _fault_rule(key: str, value: object) -> Rule:
    r = _Table(key, value, _names(Rule), _RULE_DEFAULTS)
    keys = _as_str(r.key("keys"), r.get("keys"))
    problem = key_expr_error(keys)
    if problem is not None:
        raise ConfigError(r.key("keys"), f"not a Zenoh key expression: {problem}, got {keys!r}")
    return Rule(
        keys=keys,
        delay_ms=r.number("delay_ms", 0.0, MAX_FAULT_DELAY_MS),
        jitter_ms=r.number("jitter_ms", 0.0, MAX_FAULT_DELAY_MS),
        drop=r.number("drop", 0.0, 1.0),
        reorder=r.number("reorder", 0.0, 1.0),
        reorder_ms=r.number("reorder_ms", 0.0, MAX_FAULT_DELAY_MS),
        duplicate=r.number("duplicate", 0.0, 1.0),
    )


def _partition(key: str, value: object, servers: int, agents: int) -> Partition:
    p = _Table(key, value, _names(Partition))
    nodes_key = p.key("nodes")
    items = _as_list(nodes_key, p.get("nodes"))
    if not items:
        raise ConfigError(nodes_key, "expected at least one node name")
    nodes = tuple(_as_str(f"{nodes_key}[{i}]", item) for i, item in enumerate(items))
    known = [server_name(j) for j in range(servers)] + [agent_name(i) for i in range(agents)]
    for i, node in enumerate(nodes):
        if node not in known:
            raise ConfigError(
                f"{nodes_key}[{i}]",
                f"not a node of this mission (server-0..server-{servers - 1}, "
                f"agent-0..agent-{agents - 1}), got {node!r}",
            )
        if node in nodes[:i]:
            raise ConfigError(f"{nodes_key}[{i}]", f"repeats {node!r}")
    start, end = p.pair("window_s")
    if not 0.0 <= start < end:
        raise ConfigError(
            p.key("window_s"), f"must be [start, end] with 0 <= start < end, got {[start, end]}"
        )
    return Partition(nodes=nodes, window_s=(start, end))


def faults_overrides(path: Path) -> dict[str, object]:
    """The ``[faults]`` table of a TOML file as overrides (``swarmshare run --faults FILE``).

    Raises
    ------
    ConfigError
        If the file cannot be read or holds anything but a ``[faults]`` table of known keys.
    """
    data = _read_toml(path)
    for name in data:
        if name != "faults":
            raise ConfigError(f"{path}: {name}", "a faults file holds only a [faults] table")
    table = _as_table(f"{path}: faults", data.get("faults", {}))
    _reject_unknown(f"{path}: faults", table, _names(FaultsConfig))
    return {f"faults.{name}": value for name, value in table.items()}


# --- reading one table --------------------------------------------------------------------------


class _Table:
    """One TOML table being read: its dotted name and its values over the defaults."""

    def __init__(
        self,
        prefix: str,
        value: object,
        allowed: tuple[str, ...],
        defaults: Mapping[str, object] | None = None,
    ) -> None:
        table = _as_table(prefix, value)
        _reject_unknown(prefix, table, allowed)
        self.prefix = prefix
        self.values: dict[str, object] = {**(defaults or {}), **table}

    def key(self, name: str) -> str:
        return _join(self.prefix, name)

    def get(self, name: str) -> object:
        if name not in self.values:
            raise ConfigError(self.key(name), "required, but missing")
        return self.values[name]

    def integer(self, name: str, low: int, high: int, *, hint: str = "") -> int:
        value = _as_int(self.key(name), self.get(name))
        _check_range(self.key(name), value, low, high, hint=hint)
        return value

    def number(
        self,
        name: str,
        low: float | None = None,
        high: float | None = None,
        *,
        open_low: bool = False,
    ) -> float:
        value = _as_float(self.key(name), self.get(name))
        _check_range(self.key(name), value, low, high, open_low=open_low)
        return value

    def positive(self, name: str, high: float | None = None) -> float:
        return self.number(name, 0.0, high, open_low=True)

    def choice(self, name: str, allowed: tuple[_Choice, ...]) -> _Choice:
        value = _as_str(self.key(name), self.get(name))
        if value not in allowed:
            options = " or ".join(f'"{a}"' for a in allowed)
            raise ConfigError(self.key(name), f"must be {options}, got {value!r}")
        return allowed[allowed.index(value)]

    def flag(self, name: str) -> bool:
        value = self.get(name)
        if type(value) is not bool:
            raise ConfigError(self.key(name), f"expected true or false, got {_show(value)}")
        return value

    def pair(self, name: str) -> tuple[float, float]:
        return _as_pair(self.key(name), self.get(name))

    def path(self, name: str, base: Path | None) -> Path:
        return _as_path(self.key(name), self.get(name), base)

    def optional_path(self, name: str, base: Path | None) -> Path | None:
        value = self.values.get(name)
        return None if value is None else _as_path(self.key(name), value, base)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _names(cls: type[DataclassInstance]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _reject_unknown(prefix: str, table: Mapping[str, object], allowed: tuple[str, ...]) -> None:
    for name in table:
        if name not in allowed:
            raise ConfigError(_join(prefix, str(name)), "unknown key" + _suggest(name, allowed))


def _suggest(name: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(str(name), candidates, n=1)
    if close:
        return f"; did you mean {close[0]!r}?"
    return f"; expected one of: {', '.join(candidates)}"


def _show(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a table"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _as_table(key: str, value: object) -> dict[str, object]:
    if isinstance(value, Obstacle | TlsConfig | Rule | Partition):
        return _plain_table(key, value)
    if not isinstance(value, Mapping):
        raise ConfigError(key, f"expected a table, got {_show(value)}")
    return dict(value)


def _as_int(key: str, value: object) -> int:
    if type(value) is not int:
        raise ConfigError(key, f"expected an integer, got {_show(value)}")
    return value


def _as_float(key: str, value: object) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(key, f"expected a number, got {_show(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(key, f"expected a finite number, got {number!r}")
    return number


def _as_str(key: str, value: object) -> str:
    if not isinstance(value, str):
        raise ConfigError(key, f"expected a string, got {_show(value)}")
    return value


def _as_list(key: str, value: object) -> list[object]:
    if not isinstance(value, list | tuple):
        raise ConfigError(key, f"expected an array, got {_show(value)}")
    return list(value)


def _as_pair(key: str, value: object) -> tuple[float, float]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ConfigError(key, f"expected an array of 2 numbers [x, y], got {_show(value)}")
    return _as_float(f"{key}[0]", value[0]), _as_float(f"{key}[1]", value[1])


def _as_path(key: str, value: object, base: Path | None) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise ConfigError(key, f"expected a non-empty path string, got {_show(value)}")
    path = Path(value).expanduser()
    return base / path if base is not None and not path.is_absolute() else path


def _check_range(
    key: str,
    value: float,
    low: float | None,
    high: float | None,
    *,
    open_low: bool = False,
    hint: str = "",
) -> None:
    too_low = low is not None and (value <= low if open_low else value < low)
    too_high = high is not None and value > high
    if too_low or too_high:
        raise ConfigError(key, f"must be {_range_text(low, high, open_low)}, got {value!r}{hint}")


def _range_text(low: float | None, high: float | None, open_low: bool) -> str:
    if high is None:
        return f"{'>' if open_low else '>='} {low!r}"
    if low is None:
        return f"<= {high!r}"
    return f"in {'(' if open_low else '['}{low!r}, {high!r}]"


# --- writing ------------------------------------------------------------------------------------


def config_to_toml(cfg: Config) -> str:
    """Write a configuration as TOML that :func:`load_config` reads back equal.

    Every key is written, including defaults, so the file documents the whole run. Paths are
    written as they are held (absolute once loaded from a file).

    Parameters
    ----------
    cfg:
        The configuration.

    Returns
    -------
    str
        The TOML document.
    """
    source = "".join(ch if ch.isprintable() else "?" for ch in cfg.source)
    lines = [f"# swarmshare configuration, resolved from {source}", ""]
    for name, table in _plain(cfg).items():
        lines += _render_table(name, table)
    return "\n".join(lines)


def _plain(cfg: Config) -> dict[str, dict[str, object]]:
    return {name: _plain_table(name, getattr(cfg, name)) for name in SECTIONS}


def _plain_table(prefix: str, obj: DataclassInstance) -> dict[str, object]:
    out: dict[str, object] = {}
    for f in dataclasses.fields(obj):
        value = _plain_value(f"{prefix}.{f.name}", getattr(obj, f.name))
        if value is not None:
            out[f.name] = value
    return out


def _plain_value(key: str, value: object) -> object:
    if value is None:
        return _plain_value(key, _NONE_AS[key]) if key in _NONE_AS else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Obstacle | TlsConfig | Rule | Partition):
        return _plain_table(key, value)
    if isinstance(value, tuple):
        return [_plain_value(key, item) for item in value]
    return value


@cache
def _default_data() -> dict[str, dict[str, object]]:
    data = _plain(Config())
    data["mission"]["formation_radius_m"] = "auto"
    return data


def _render_table(name: str, table: Mapping[str, object]) -> list[str]:
    lines = [f"[{name}]"]
    later: list[str] = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            later += ["", *_render_table(f"{name}.{key}", value)]
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            for item in value:
                later += ["", f"[[{name}.{key}]]", *_render_pairs(item)]
        else:
            lines.append(f"{key} = {_render_value(value)}")
    return [*lines, *later, ""]


def _render_pairs(table: Mapping[str, object]) -> list[str]:
    return [f"{key} = {_render_value(value)}" for key, value in table.items()]


def _render_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return _quote(value)
    if isinstance(value, list):
        return "[" + ", ".join(_render_value(item) for item in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _quote(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
