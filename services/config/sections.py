"""Reading each section of a configuration, and the checks that relate one setting to
another (a threshold to the servers, a radius to the alert radius, a deadline to the
sampling interval); each setting's own bounds come from the tree
(:mod:`services.config.tree`)."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Final

from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.faults import Partition, Rule, key_expr_error
from swarmshare.protocol.mission import LEAVE_S, groups_of
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.protocol.settings import (
    MASK_BLOCK,
    MODEL_THRESHOLD,
    MULT,
    PRECISION_BITS,
    PRIVACY,
    RICCATI,
    precision_margin,
)
from swarmshare.services.config.table import (
    Table,
    as_float,
    as_int,
    as_list,
    as_pair,
    as_str,
    check_range,
)
from swarmshare.services.config.tree import (
    AUTO_RADIUS_MARGIN_M,
    AUTO_RADIUS_MIN_M,
    BYZANTINE_MODES,
    BYZANTINE_TARGETS,
    CONNECTION_SCHEMES,
    MAX_FAULT_DELAY_MS,
    MISSION_NAME,
    MODES,
    ORIGINS,
    PROTOCOLS,
    SECTION_TYPES,
    SETPOINTS,
    VEHICLES,
    Config,
    ControlConfig,
    Event,
    FaultsConfig,
    FilesConfig,
    MissionConfig,
    NetworkConfig,
    Obstacle,
    ProtocolConfig,
    TimingConfig,
    TlsConfig,
    VehicleConfig,
    blocks_within,
)
from swarmshare.services.config.writing import default_data


def read_sections(raw: Mapping[str, object], source: str, base_dir: Path | None) -> Config:
    """The configuration of the section tables ``raw`` (defaults filled in), checked."""
    control = _control(_section(raw, "control"))
    mission = _mission(_section(raw, "mission"), control)
    _check_cruise(mission, control)
    protocol = _protocol(_section(raw, "protocol"))
    _check_separation(control, protocol)
    _check_precision(control, protocol)
    _check_refresh(mission, protocol)
    _check_events(mission, protocol)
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


def _section(raw: Mapping[str, object], name: str) -> Table:
    return Table(name, raw.get(name, {}), SECTION_TYPES[name], default_data()[name])


_ENDPOINT: Final = re.compile(
    r"(?P<proto>[A-Za-z0-9]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(?P<port>[0-9]{1,5})"
)


def _mission(t: Table, control: ControlConfig) -> MissionConfig:
    agents = t.integer("agents")
    groups = t.integer("groups", 1, min(2, agents), hint=f" (mission.agents = {agents})")
    radius = _formation_radius(t, agents // groups, control, t.number("cruise_speed_m_s"))
    return MissionConfig(
        name=_mission_name(t),
        agents=agents,
        dt_s=t.number("dt_s"),
        duration_s=t.number("duration_s"),
        horizon=t.integer("horizon"),
        formation_radius_m=radius,
        theta0_rad=t.number("theta0_rad"),
        start_m=t.pair("start_m"),
        goal_m=t.pair("goal_m"),
        cruise_speed_m_s=t.number("cruise_speed_m_s"),
        obstacles=_obstacles(t),
        events=_events(t, agents, groups),
        failure_window_s=_failure_window(t),
        owner=t.integer(
            "owner", 0, agents - 1, hint=f" (an agent index; mission.agents = {agents})"
        ),
        seed=t.integer("seed"),
        start_jitter_m=t.number("start_jitter_m"),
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


def _formation_radius(t: Table, per_group: int, control: ControlConfig, cruise_m_s: float) -> float:
    if t.get("formation_radius_m") == "auto":
        return auto_radius_m(per_group, control, cruise_m_s)
    floor, why = neighbour_floor(control, cruise_m_s)
    chord = 2 * math.sin(math.pi / per_group) if per_group > 1 else None  # per metre of radius
    radius = t.number("formation_radius_m")
    if chord is not None and radius * chord < floor - 1e-9:
        raise ConfigError(
            t.key("formation_radius_m"),
            f"{radius!r} puts neighbouring slots of a {per_group}-agent formation "
            f"{radius * chord:.2f} m apart, inside {why} ({floor:g} m): use at least "
            f'{floor / chord:.2f} m, or "auto"',
        )
    return radius


def _mission_name(t: Table) -> str:
    key = t.key("name")
    name = as_str(key, t.get("name"))
    if not MISSION_NAME.fullmatch(name):
        raise ConfigError(
            key,
            "must be 1 to 40 characters from a-z, 0-9, '_' and '-' (it is part of Zenoh key "
            f"expressions), got {name!r}",
        )
    return name


def _obstacles(t: Table) -> tuple[Obstacle, ...]:
    key = t.key("obstacles")
    items = as_list(key, t.get("obstacles"))
    return tuple(_obstacle(f"{key}[{i}]", item) for i, item in enumerate(items))


def _obstacle(key: str, value: object) -> Obstacle:
    o = Table(key, value, Obstacle)
    return Obstacle(center_m=o.pair("center_m"), radius_m=o.number("radius_m"))


#: How far apart events must be, s: the last leaver has landed.
EVENT_GAP_S: Final = LEAVE_S


def _events(t: Table, agents: int, groups: int) -> tuple[Event, ...]:
    key = t.key("events")
    items = as_list(key, t.get("events"))
    events = tuple(_event(f"{key}[{i}]", item, agents) for i, item in enumerate(items))
    duration = t.number("duration_s")
    joiners = {e.join for e in events if e.join is not None}
    out, left, joined = set(joiners), set(), set()
    split = [set(group.tolist()) for group in groups_of(agents, groups)]
    if any(group <= out for group in split):
        raise ConfigError(key, "every agent of a group joins later: one must fly from the start")
    for i, event in enumerate(events):
        here = f"{key}[{i}]"
        if not 0 < event.at_s < duration:
            raise ConfigError(
                f"{here}.at_s", f"{event.at_s!r} is not inside the mission (0, {duration:g}) s"
            )
        if i and event.at_s < events[i - 1].at_s + EVENT_GAP_S - 1e-9:
            raise ConfigError(
                f"{here}.at_s",
                f"{event.at_s!r} s comes less than {EVENT_GAP_S:g} s after the event before "
                f"({events[i - 1].at_s!r} s): events go in time order, each once the last "
                "leaver has landed",
            )
        if event.join is not None:
            if event.join in joined:
                raise ConfigError(f"{here}.join", f"agent {event.join} joins twice")
            joined.add(event.join)
            out.discard(event.join)
            continue
        assert event.leave is not None
        if event.leave in left:
            raise ConfigError(f"{here}.leave", f"agent {event.leave} has left already")
        if event.leave in out:
            raise ConfigError(f"{here}.leave", f"agent {event.leave} has not joined yet")
        left.add(event.leave)
        out.add(event.leave)
        if any(group <= out for group in split):
            raise ConfigError(
                key,
                f"every agent of {'the team' if groups == 1 else 'a group'} is out after "
                f"{here}: one must stay to fly the mission",
            )
    return events


def _event(key: str, value: object, agents: int) -> Event:
    e = Table(key, value, Event)
    hint = f" (an agent index; mission.agents = {agents})"
    given = {name for name in ("leave", "join", "from_m") if e.values.get(name) is not None}
    leave = e.integer("leave", 0, agents - 1, hint=hint) if "leave" in given else None
    join = e.integer("join", 0, agents - 1, hint=hint) if "join" in given else None
    if (leave is None) == (join is None):
        raise ConfigError(key, "an event is either leave = <agent> or join = <agent>, not both")
    spot = e.pair("from_m") if "from_m" in given else None
    if (join is None) != (spot is None):
        raise ConfigError(
            f"{key}.from_m",
            "a join needs from_m, where the agent waits" if spot is None else "is for a join",
        )
    return Event(at_s=e.number("at_s"), leave=leave, join=join, from_m=spot)


def _failure_window(t: Table) -> tuple[float, float] | None:
    key = t.key("failure_window_s")
    value = t.get("failure_window_s")
    if value is None or (isinstance(value, list | tuple) and not value):
        return None
    start, end = as_pair(key, value)
    if not 0.0 <= start < end:
        raise ConfigError(
            key, f"must be [start, end] with 0 <= start < end, or [] for none, got {[start, end]}"
        )
    return start, end


def _control(t: Table) -> ControlConfig:
    return ControlConfig(
        position_weight=t.number("position_weight"),
        shape_weight=t.number("shape_weight"),
        effort_weight=t.number("effort_weight"),
        accel_limit_m_s2=t.number("accel_limit_m_s2"),
        speed_limit_m_s=t.number("speed_limit_m_s"),
        min_separation_m=t.number("min_separation_m"),
        separation=t.flag("separation"),
        alert_radius_m=_alert_radius(t),
        lookahead_s=_lookahead(t),
        separation_bound_m=t.number("separation_bound_m"),
        plan_steps=t.integer("plan_steps"),
        wind_compensation=t.flag("wind_compensation"),
    )


def _alert_radius(t: Table) -> float:
    radius, floor = t.number("alert_radius_m"), t.number("min_separation_m")
    if radius <= floor:
        raise ConfigError(
            t.key("alert_radius_m"),
            f"must exceed control.min_separation_m ({floor!r}), got {radius!r}",
        )
    return radius


def _lookahead(t: Table) -> tuple[float, ...]:
    key = t.key("lookahead_s")
    items = as_list(key, t.get("lookahead_s"))
    if not 1 <= len(items) <= 4:
        raise ConfigError(key, f"expected 1 to 4 times, got {len(items)}")
    values = tuple(as_float(f"{key}[{k}]", v) for k, v in enumerate(items))
    for k, v in enumerate(values):
        check_range(f"{key}[{k}]", v, 0.0, 5.0)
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


def _check_precision(control: ControlConfig, protocol: ProtocolConfig) -> None:
    """Refuse a team whose outputs would come back less exact than the accuracy budget: the
    shares of a degree-d output outsize the value by more than double-double keeps
    (:data:`protocol.settings.PRECISION_BITS`), or model privacy above the threshold its
    gain computation stays exact at."""
    key, t, n = "protocol.threshold", protocol.threshold, protocol.servers
    if protocol.privacy == "model" and t > MODEL_THRESHOLD:
        raise ConfigError(
            key,
            f'protocol.privacy = "model" computes the gains on shares, exact to the 1e-12 '
            f"budget only up to t = {MODEL_THRESHOLD}, got {t}",
        )
    doubled = control.separation or protocol.privacy == "model"
    points = protocol.scheme().points

    def fits(degree: int) -> bool:
        return precision_margin(points, degree, protocol.state_sigma) <= PRECISION_BITS

    for degree, what in ((t, "controls"), (2 * t, "degree-2t outputs")):
        if degree == 2 * t and not doubled:
            continue
        if not fits(degree):
            most = max(
                (s for s in range(1, t) if fits(s) and (not doubled or fits(2 * s))), default=0
            )
            margin = precision_margin(points, degree, protocol.state_sigma)
            raise ConfigError(
                key,
                f"t = {t} over {n} servers makes the {what} (degree {degree}) shares "
                f"2^{margin:.0f} times their value, past the 2^{PRECISION_BITS:.0f} that keeps "
                f"them within the accuracy budget: at most t = {most} here (or fewer servers, "
                "a smaller protocol.state_sigma"
                + (", control.separation = false)" if control.separation else ")"),
            )


def _check_refresh(mission: MissionConfig, protocol: ProtocolConfig) -> None:
    every, block_s = protocol.refresh_every_s, MASK_BLOCK * mission.dt_s
    if not every:
        return
    key = "protocol.refresh_every_s"
    if blocks_within(every, mission.dt_s) < 1:
        raise ConfigError(
            key,
            f"must be 0 (never) or at least one mask block, 64 steps of mission.dt_s = "
            f"{block_s:g} s (shares are refreshed at block starts), got {every!r}",
        )
    if protocol.riccati == "per-step":
        raise ConfigError(
            key,
            'riccati = "per-step" computes the gains again every step, from model shares '
            "that a refresh would have to change between two steps on every server at "
            'once; refresh with riccati = "cached", or set it to 0',
        )


def _check_events(mission: MissionConfig, protocol: ProtocolConfig) -> None:
    if mission.events and protocol.privacy == "model":
        raise ConfigError(
            "mission.events",
            "a team that changes is flown in state privacy only (protocol.privacy = "
            '"state"): in model privacy the smaller team\'s weights would have to be shared '
            "and its gains computed on shares, which is not built yet",
        )


def _check_cruise(mission: MissionConfig, control: ControlConfig) -> None:
    if mission.cruise_speed_m_s > control.speed_limit_m_s:
        raise ConfigError(
            "mission.cruise_speed_m_s",
            f"must be at most control.speed_limit_m_s ({control.speed_limit_m_s!r}), "
            f"got {mission.cruise_speed_m_s!r}",
        )


def _protocol(t: Table) -> ProtocolConfig:
    servers = t.integer("servers")
    threshold = t.integer("threshold", 1, servers - 1, hint=f" (protocol.servers = {servers})")
    privacy = t.choice("privacy", PRIVACY)
    mult = t.choice("mult", MULT)
    _check_quorum(t.key("threshold"), servers, threshold, privacy=privacy, mult=mult)
    return ProtocolConfig(
        servers=servers,
        threshold=threshold,
        points=_points(t, servers),
        state_sigma=t.number("state_sigma"),
        share_ratio=t.number("share_ratio"),
        mask_ratio=t.number("mask_ratio"),
        privacy=privacy,
        riccati=t.choice("riccati", RICCATI),
        mult=mult,
        prediction_steps=t.integer("prediction_steps"),
        separation_mask_log_std=t.number("separation_mask_log_std"),
        refresh_every_s=t.number("refresh_every_s"),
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


def _points(t: Table, servers: int) -> tuple[float, ...] | None:
    key = t.key("points")
    value = t.values.get("points")
    if value is None:
        return None
    items = as_list(key, value)
    if len(items) != servers:
        raise ConfigError(
            key, f"expected {servers} numbers, one per server (protocol.servers), got {len(items)}"
        )
    points = tuple(as_float(f"{key}[{i}]", item) for i, item in enumerate(items))
    for i, point in enumerate(points):
        if point == 0.0:
            raise ConfigError(f"{key}[{i}]", "must be non-zero (the secret sits at 0)")
        if point in points[:i]:
            first = points.index(point)
            raise ConfigError(
                f"{key}[{i}]", f"repeats {key}[{first}] = {point!r}; must be distinct"
            )
    return points


def _timing(t: Table, dt_s: float) -> TimingConfig:
    speed = _speed(t)
    return TimingConfig(
        speed=speed,
        input_wait_s=_wait(t, "input_wait_s", dt_s, speed),
        output_wait_s=_wait(t, "output_wait_s", dt_s, speed),
        round_timeout_s=t.number("round_timeout_s"),
        max_wait_s=t.number("max_wait_s"),
        straggler_wait_s=_wait(t, "straggler_wait_s", dt_s, speed),
        silence_s=t.number("silence_s"),
    )


def _speed(t: Table) -> float | None:
    value = t.get("speed")
    if value is None or value == "max":
        return None
    if isinstance(value, str):
        raise ConfigError(t.key("speed"), f'expected a number > 0 or "max", got {value!r}')
    return t.number("speed")


def _wait(t: Table, name: str, dt_s: float, speed: float | None) -> float:
    wait = t.number(name)
    if speed is not None and wait >= dt_s:
        raise ConfigError(
            t.key(name),
            f'must be < mission.dt_s ({dt_s!r}) unless timing.speed = "max", got {wait!r}',
        )
    return wait


def _network(t: Table, base: Path | None) -> NetworkConfig:
    cfg = NetworkConfig(
        mode=t.choice("mode", MODES),
        connect=_endpoints(t, "connect"),
        listen=_endpoints(t, "listen"),
        multicast_scouting=t.flag("multicast_scouting"),
        tls=_tls(t, base),
    )
    _check_network(cfg)
    return cfg


def _endpoints(t: Table, name: str) -> tuple[str, ...]:
    key = t.key(name)
    items = as_list(key, t.get(name))
    return tuple(_endpoint(f"{key}[{i}]", item) for i, item in enumerate(items))


def check_endpoint(key: str, value: object) -> str:
    """A Zenoh endpoint ``<proto>/<host>:<port>``, or :class:`ConfigError` naming ``key``."""
    return _endpoint(key, value)


def _endpoint(key: str, value: object) -> str:
    text = as_str(key, value)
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


def _tls(t: Table, base: Path | None) -> TlsConfig | None:
    value = t.values.get("tls")
    if value is None:
        return None
    tls = Table(t.key("tls"), value, TlsConfig)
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


def _files(t: Table, base: Path | None, servers: int) -> FilesConfig:
    return FilesConfig(
        keys_dir=t.path("keys_dir", base),
        out_dir=t.path("out_dir", base),
        record_inputs=_server_list(t, "record_inputs", servers),
    )


def _vehicle(t: Table, mission: MissionConfig, timing: TimingConfig) -> VehicleConfig:
    top = 65535 - (mission.agents - 1)
    cfg = VehicleConfig(
        kind=t.choice("kind", VEHICLES),
        connection=_connection(t),
        base_port=t.integer("base_port", 1, top, hint=f" (mission.agents = {mission.agents})"),
        takeoff_altitude_m=t.number("takeoff_altitude_m"),
        setpoint=t.choice("setpoint", SETPOINTS),
        connect_timeout_s=t.number("connect_timeout_s"),
        hold_after_s=t.number("hold_after_s"),
        gust_m_s2=t.number("gust_m_s2"),
        gust_time_s=t.number("gust_time_s"),
        origin=t.choice("origin", ORIGINS),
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


def _connection(t: Table) -> str:
    key = t.key("connection")
    text = as_str(key, t.get("connection"))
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


def _faults(t: Table, mission: MissionConfig, protocol: ProtocolConfig) -> FaultsConfig:
    epoch = t.values.get("epoch_unix_s")
    rules_key, parts_key = t.key("rules"), t.key("partitions")
    return FaultsConfig(
        seed=t.integer("seed"),
        epoch_unix_s=None if epoch is None else t.number("epoch_unix_s"),
        rules=tuple(
            _fault_rule(f"{rules_key}[{i}]", item)
            for i, item in enumerate(as_list(rules_key, t.get("rules")))
        ),
        partitions=tuple(
            _partition(f"{parts_key}[{i}]", item, protocol.servers, mission.agents)
            for i, item in enumerate(as_list(parts_key, t.get("partitions")))
        ),
        byzantine=_byzantine(t, protocol.servers),
        byzantine_mode=t.choice("byzantine_mode", BYZANTINE_MODES),
        byzantine_in=_byzantine_in(t),
    )


def _byzantine(t: Table, servers: int) -> tuple[int, ...]:
    return _server_list(t, "byzantine", servers)


def _server_list(t: Table, name: str, servers: int) -> tuple[int, ...]:
    """A list of distinct server indices, sorted."""
    key = t.key(name)
    items = [as_int(f"{key}[{k}]", v) for k, v in enumerate(as_list(key, t.get(name)))]
    for k, v in enumerate(items):
        check_range(f"{key}[{k}]", v, 0, servers - 1, hint=f" (protocol.servers = {servers})")
    if len(set(items)) != len(items):
        raise ConfigError(key, f"lists a server twice: {items}")
    return tuple(sorted(items))


def _byzantine_in(t: Table) -> tuple[str, ...]:
    key = t.key("byzantine_in")
    items = [as_str(f"{key}[{k}]", v) for k, v in enumerate(as_list(key, t.get("byzantine_in")))]
    for k, v in enumerate(items):
        if v not in BYZANTINE_TARGETS:
            allowed = ", ".join(f'"{target}"' for target in BYZANTINE_TARGETS)
            raise ConfigError(f"{key}[{k}]", f"must be one of {allowed}, got {v!r}")
    return tuple(items)


_RULE_DEFAULTS: Final[Mapping[str, object]] = {
    f.name: f.default for f in dataclasses.fields(Rule) if f.default is not dataclasses.MISSING
}


def _fault_rule(key: str, value: object) -> Rule:
    r = Table(key, value, Rule, _RULE_DEFAULTS)
    keys = as_str(r.key("keys"), r.get("keys"))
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
    p = Table(key, value, Partition)
    nodes_key = p.key("nodes")
    items = as_list(nodes_key, p.get("nodes"))
    if not items:
        raise ConfigError(nodes_key, "expected at least one node name")
    nodes = tuple(as_str(f"{nodes_key}[{i}]", item) for i, item in enumerate(items))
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
