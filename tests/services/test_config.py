"""Tests of services.config: defaults, paper.toml, round trips, overrides and every bad input."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from swarmshare.protocol.control import Formation
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.sharing import default_points
from swarmshare.services.config import (
    Config,
    ControlConfig,
    FilesConfig,
    MissionConfig,
    NetworkConfig,
    Obstacle,
    ProtocolConfig,
    TimingConfig,
    TlsConfig,
    config_to_toml,
    formation_of,
    load_config,
    parse_config,
    parse_override,
    refresh_blocks,
)
from swarmshare.services.config.tree import SECTION_TYPES, Setting, range_text
from swarmshare.services.config.writing import BEGIN, END, reference

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def parse(data: dict[str, Any], **overrides: object) -> Config:
    return parse_config(data, source="<test>", overrides=overrides or None)


def write(tmp_path: Path, text: str, name: str = "mission.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- defaults and the paper scenario -------------------------------------------------------------


def test_empty_document_is_the_paper_scenario() -> None:
    cfg = parse({})
    assert cfg == Config()
    assert cfg.mission.agents == 6 and cfg.protocol.servers == 13 and cfg.protocol.threshold == 4
    assert cfg.mission.obstacles == (Obstacle((8.0, 5.0), 3.0), Obstacle((18.0, 7.0), 3.0))
    assert cfg.mission.failure_window_s == (10.0, 15.0)
    assert cfg.mission.steps == 400


@pytest.mark.parametrize(
    ("agents", "groups", "radius"),
    [(2, 1, 2.0), (6, 1, 2.0), (9, 1, 2.93), (12, 1, 3.87), (24, 2, 3.87), (50, 1, 15.93)],
)
def test_the_automatic_radius_puts_neighbours_half_a_metre_beyond_the_alert_radius(
    agents: int, groups: int, radius: float
) -> None:
    cfg = parse({"mission": {"agents": agents, "groups": groups}})
    assert cfg.mission.formation_radius_m == radius
    per_group = agents // groups
    gap = 2 * radius * math.sin(math.pi / per_group)
    assert gap >= cfg.control.alert_radius_m + 0.5 or radius == 2.0
    # what a node reads back (run.toml holds the resolved radius) is the same mission
    assert parse(tomllib.loads(config_to_toml(cfg))).mission == cfg.mission


def test_every_shipped_scenario_is_accepted() -> None:
    for path in sorted(PAPER.parent.glob("**/*.toml")):
        load_config(path)


def test_paper_toml_equals_the_defaults() -> None:
    data = tomllib.loads(PAPER.read_text())
    assert parse_config(data, source=str(PAPER)) == Config()


def test_paper_toml_loads_with_paths_from_its_directory() -> None:
    cfg = load_config(PAPER)
    here = PAPER.parent
    want = replace(Config(), files=FilesConfig(here / "keys", here / "runs" / "paper"))
    assert cfg == want
    assert cfg.source == str(PAPER)


def test_numbers_with_units_are_floats() -> None:
    cfg = parse(
        {
            "mission": {
                "dt_s": 1,
                "start_m": [1, 2],
                "obstacles": [{"center_m": [3, 4], "radius_m": 1}],
            }
        }
    )
    assert type(cfg.mission.dt_s) is float
    assert all(type(v) is float for v in cfg.mission.start_m)
    assert cfg.mission.obstacles == (Obstacle((3.0, 4.0), 1.0),)
    assert type(cfg.mission.obstacles[0].radius_m) is float


@pytest.mark.parametrize(
    ("every_s", "dt_s", "blocks"), [(0.0, 0.1, 0), (6.4, 0.1, 1), (10.0, 0.1, 1), (30.0, 0.05, 9)]
)
def test_a_refresh_epoch_is_the_whole_mask_blocks_within_the_interval(
    every_s: float, dt_s: float, blocks: int
) -> None:
    """At least as often as asked: 10 s at 6.4 s a block is every block."""
    cfg = parse(
        {"protocol": {"refresh_every_s": every_s}, "mission": {"dt_s": dt_s}},
        **{"timing.speed": "max"},
    )
    assert refresh_blocks(cfg) == blocks


def test_source_is_not_part_of_equality() -> None:
    assert parse_config({}, source="a") == parse_config({}, source="b")


def test_scheme_noise_and_formation() -> None:
    cfg = Config()
    scheme = cfg.protocol.scheme()
    assert scheme.points == default_points(13) and scheme.threshold == 4
    custom = ProtocolConfig(servers=3, threshold=1, points=(1.0, 2.0, 3.0), privacy="state")
    assert custom.scheme().points == (1.0, 2.0, 3.0)
    noise = ProtocolConfig(share_ratio=3.0, mask_ratio=0.5).noise()
    assert (noise.share_ratio, noise.mask_ratio) == (3.0, 0.5)
    assert formation_of(cfg) == Formation(
        agents=6,
        dt_s=0.1,
        horizon=10,
        position_weight=10.0,
        shape_weight=5.0,
        effort_weight=0.1,
        plan_steps=4,
    )
    assert cfg.control.formation(replace(cfg.mission, agents=3)).agents == 3


# --- writing back ---------------------------------------------------------------------------------

EVERYTHING_CHANGED = Config(
    mission=MissionConfig(
        name="night_run-2",
        agents=8,
        dt_s=0.05,
        duration_s=12.5,
        horizon=7,
        formation_radius_m=3.25,
        theta0_rad=-0.7853981633974483,
        start_m=(-1.5, 2e-7),
        goal_m=(1e5, -3.0),
        cruise_speed_m_s=2.5,
        obstacles=(),
        failure_window_s=None,
        owner=7,
        seed=12345678901,
        start_jitter_m=0.1,
    ),
    control=ControlConfig(1.5, 2.5, 0.01, 4.0, 5.0, 1.2, plan_steps=2),
    protocol=ProtocolConfig(
        servers=6,
        threshold=2,
        points=(0.25, -0.25, 1.0 / 3.0, -2.0, 7.5, 3.0),
        state_sigma=10.0,
        share_ratio=2.0,
        mask_ratio=0.5,
        privacy="state",
        riccati="per-step",
        mult="reshare",
        prediction_steps=0,
    ),
    timing=TimingConfig(
        speed=None,
        input_wait_s=0.5,
        output_wait_s=0.7,
        round_timeout_s=1.0,
        max_wait_s=9.0,
        straggler_wait_s=0.3,
    ),
    network=NetworkConfig(
        mode="peer",
        connect=(),
        listen=("tls/[::1]:7448", "quic/router.example.org:7449"),
        multicast_scouting=True,
        tls=TlsConfig(Path("/etc/ss/ca.pem"), Path("/etc/ss/n.pem"), Path("/etc/ss/n-key.pem")),
    ),
    files=FilesConfig(keys_dir=Path('we"ird\\dir\x7f\t/ü😀'), out_dir=Path("/abs/out")),
)


@pytest.mark.parametrize(
    "cfg",
    [
        Config(),
        EVERYTHING_CHANGED,
        replace(
            EVERYTHING_CHANGED,
            network=replace(EVERYTHING_CHANGED.network, tls=None, listen=("udp/10.0.0.1:9",)),
        ),
        replace(Config(), network=replace(Config().network, tls=TlsConfig(Path("ca.pem")))),
        replace(Config(), timing=TimingConfig(speed=0.25)),
    ],
    ids=["defaults", "everything", "no-tls", "tls-root-only", "slow"],
)
def test_config_to_toml_round_trips(cfg: Config) -> None:
    text = config_to_toml(cfg)
    assert parse_config(tomllib.loads(text), source="<written>") == cfg


def test_written_file_loads_back_equal(tmp_path: Path) -> None:
    cfg = load_config(PAPER)
    path = write(tmp_path, config_to_toml(cfg), "run.toml")
    assert load_config(path) == cfg


def test_written_file_spells_none() -> None:
    text = config_to_toml(EVERYTHING_CHANGED)
    assert 'speed = "max"' in text
    assert "failure_window_s = []" in text
    assert "obstacles = []" in text
    assert "points" not in config_to_toml(Config())
    assert "[network.tls]" not in config_to_toml(Config())


# --- bad values ----------------------------------------------------------------------------------

BAD: list[tuple[str, dict[str, Any], str, str]] = [
    # (id, document, key named, text in the reason)
    ("unknown-section", {"missoin": {}}, "missoin", "did you mean 'mission'"),
    ("unknown-key", {"mission": {"agnets": 6}}, "mission.agnets", "did you mean 'agents'"),
    ("unknown-far-key", {"timing": {"zzz": 1}}, "timing.zzz", "expected one of: speed"),
    ("section-not-table", {"mission": 3}, "mission", "expected a table, got 3"),
    (
        "agents-text",
        {"mission": {"agents": "six"}},
        "mission.agents",
        "expected an integer, got 'six'",
    ),
    ("agents-float", {"mission": {"agents": 6.0}}, "mission.agents", "expected an integer"),
    ("agents-bool", {"mission": {"agents": True}}, "mission.agents", "got true"),
    ("agents-0", {"mission": {"agents": 0}}, "mission.agents", "must be in [1, 64], got 0"),
    ("agents-65", {"mission": {"agents": 65}}, "mission.agents", "[1, 64]"),
    ("dt-text", {"mission": {"dt_s": "fast"}}, "mission.dt_s", "expected a number, got 'fast'"),
    ("dt-nan", {"mission": {"dt_s": float("nan")}}, "mission.dt_s", "finite"),
    ("dt-small", {"mission": {"dt_s": 0.001}}, "mission.dt_s", "in [0.01, 1.0]"),
    ("dt-large", {"mission": {"dt_s": 2}}, "mission.dt_s", "in [0.01, 1.0]"),
    ("duration-0", {"mission": {"duration_s": 0}}, "mission.duration_s", "in (0.0, 3600.0]"),
    ("duration-long", {"mission": {"duration_s": 3601}}, "mission.duration_s", "3600"),
    ("horizon-51", {"mission": {"horizon": 51}}, "mission.horizon", "[1, 50]"),
    ("radius-0", {"mission": {"formation_radius_m": 0}}, "mission.formation_radius_m", "> 0.0"),
    (
        "radius-word",
        {"mission": {"formation_radius_m": "big"}},
        "mission.formation_radius_m",
        "number",
    ),
    (
        "radius-neighbours-alerted",
        {"mission": {"formation_radius_m": 0.3}},
        "mission.formation_radius_m",
        '0.30 m apart, inside control.alert_radius_m (1.5 m): use at least 1.50 m, or "auto"',
    ),
    (
        "radius-nine-agents",
        {"mission": {"agents": 9, "formation_radius_m": 2.0}},
        "mission.formation_radius_m",
        "9-agent formation 1.37 m apart, inside control.alert_radius_m (1.5 m): use at least 2.19",
    ),
    (
        "radius-two-groups",
        {"mission": {"agents": 8, "groups": 2, "formation_radius_m": 1.0}},
        "mission.formation_radius_m",
        "4-agent formation 1.41 m apart",
    ),
    (
        "radius-no-separation",
        {"mission": {"formation_radius_m": 0.9}, "control": {"separation": False}},
        "mission.formation_radius_m",
        "control.min_separation_m plus the braking distance at cruise speed (1.05 m)",
    ),
    ("cruise-0", {"mission": {"cruise_speed_m_s": 0.0}}, "mission.cruise_speed_m_s", "> 0.0"),
    (
        "cruise-over-limit",
        {"mission": {"cruise_speed_m_s": 4.0}},
        "mission.cruise_speed_m_s",
        "control.speed_limit_m_s",
    ),
    ("owner-out", {"mission": {"owner": 6}}, "mission.owner", "[0, 5]"),
    ("owner-fewer-agents", {"mission": {"agents": 2, "owner": 3}}, "mission.owner", "agents = 2"),
    ("seed-negative", {"mission": {"seed": -1}}, "mission.seed", "in [0, "),
    ("jitter-negative", {"mission": {"start_jitter_m": -0.5}}, "mission.start_jitter_m", ">= 0.0"),
    ("start-short", {"mission": {"start_m": [1]}}, "mission.start_m", "2 numbers"),
    ("start-text", {"mission": {"start_m": [1, "a"]}}, "mission.start_m[1]", "expected a number"),
    ("theta-text", {"mission": {"theta0_rad": "pi"}}, "mission.theta0_rad", "expected a number"),
    (
        "window-reversed",
        {"mission": {"failure_window_s": [15, 10]}},
        "mission.failure_window_s",
        "start < end",
    ),
    (
        "window-negative",
        {"mission": {"failure_window_s": [-1, 5]}},
        "mission.failure_window_s",
        "0 <= start",
    ),
    (
        "window-three",
        {"mission": {"failure_window_s": [1, 2, 3]}},
        "mission.failure_window_s",
        "2 numbers",
    ),
    ("name-upper", {"mission": {"name": "Paper"}}, "mission.name", "a-z, 0-9"),
    ("name-empty", {"mission": {"name": ""}}, "mission.name", "1 to 40"),
    ("name-long", {"mission": {"name": "a" * 41}}, "mission.name", "1 to 40"),
    ("name-slash", {"mission": {"name": "a/b"}}, "mission.name", "Zenoh key"),
    ("name-wildcard", {"mission": {"name": "*"}}, "mission.name", "got '*'"),
    ("name-number", {"mission": {"name": 7}}, "mission.name", "expected a string"),
    (
        "obstacles-table",
        {"mission": {"obstacles": {"center_m": [1, 1]}}},
        "mission.obstacles",
        "expected an array",
    ),
    (
        "obstacle-not-table",
        {"mission": {"obstacles": [3]}},
        "mission.obstacles[0]",
        "expected a table",
    ),
    (
        "obstacle-unknown",
        {"mission": {"obstacles": [{"center_m": [1, 1], "radius_m": 1, "height_m": 2}]}},
        "mission.obstacles[0].height_m",
        "unknown key",
    ),
    (
        "obstacle-missing",
        {"mission": {"obstacles": [{"center_m": [1, 1], "radius_m": 1}, {"center_m": [1, 1]}]}},
        "mission.obstacles[1].radius_m",
        "missing",
    ),
    (
        "obstacle-radius",
        {"mission": {"obstacles": [{"center_m": [1, 1], "radius_m": 0}]}},
        "mission.obstacles[0].radius_m",
        "> 0.0",
    ),
    ("weight-negative", {"control": {"effort_weight": -1}}, "control.effort_weight", "> 0.0"),
    ("accel-0", {"control": {"accel_limit_m_s2": 0}}, "control.accel_limit_m_s2", "> 0.0"),
    (
        "separation-text",
        {"control": {"min_separation_m": "1m"}},
        "control.min_separation_m",
        "expected a number",
    ),
    (
        "separation-few-servers",
        {"protocol": {"threshold": 7, "privacy": "state"}},
        "control.separation",
        "needs protocol.servers >= 2 * threshold + 2 = 16",
    ),
    (
        "alert-inside-dmin",
        {"control": {"alert_radius_m": 0.5}},
        "control.alert_radius_m",
        "must exceed control.min_separation_m",
    ),
    ("lookahead-empty", {"control": {"lookahead_s": []}}, "control.lookahead_s", "1 to 4"),
    ("plan-steps-zero", {"control": {"plan_steps": 0}}, "control.plan_steps", "1"),
    ("plan-steps-float", {"control": {"plan_steps": 2.5}}, "control.plan_steps", "integer"),
    (
        "lookahead-far",
        {"control": {"lookahead_s": [0.0, 9.0]}},
        "control.lookahead_s[1]",
        "[0.0, 5.0]",
    ),
    ("groups-3", {"mission": {"groups": 3}}, "mission.groups", "[1, 2]"),
    ("swap-text", {"mission": {"swap_slots": "yes"}}, "mission.swap_slots", "true or false"),
    ("servers-2", {"protocol": {"servers": 2}}, "protocol.servers", "[3, 64]"),
    ("servers-65", {"protocol": {"servers": 65}}, "protocol.servers", "[3, 64]"),
    ("threshold-0", {"protocol": {"threshold": 0}}, "protocol.threshold", "[1, 12]"),
    ("threshold-n", {"protocol": {"threshold": 13}}, "protocol.threshold", "[1, 12]"),
    (
        "threshold-model",
        {"protocol": {"threshold": 7}},
        "protocol.threshold",
        'privacy = "model" needs protocol.servers >= 2 * threshold + 2, so at most 5',
    ),
    (
        "threshold-reshare",
        {"protocol": {"threshold": 7, "privacy": "state", "mult": "reshare"}},
        "protocol.threshold",
        'mult = "reshare"',
    ),
    ("threshold-few-servers", {"protocol": {"servers": 4}}, "protocol.threshold", "[1, 3]"),
    (
        "precision-separation",
        {"protocol": {"servers": 64, "threshold": 10, "privacy": "state"}},
        "protocol.threshold",
        "degree-2t outputs (degree 20) shares 2^85 times their value, past the 2^70 that keeps "
        "them within the accuracy budget: at most t = 8 here",
    ),
    (
        "precision-controls",
        {
            "protocol": {"servers": 64, "threshold": 20, "privacy": "state"},
            "control": {"separation": False},
        },
        "protocol.threshold",
        "controls (degree 20)",
    ),
    (
        "precision-sigma",
        {"protocol": {"servers": 64, "threshold": 8, "privacy": "state", "state_sigma": 1e4}},
        "protocol.threshold",
        "at most t = 7 here",
    ),
    (
        "precision-model",
        {"protocol": {"servers": 25, "threshold": 6}},
        "protocol.threshold",
        "exact to the 1e-12 budget only up to t = 5, got 6",
    ),
    ("points-count", {"protocol": {"points": [1, 2, 3]}}, "protocol.points", "expected 13"),
    (
        "points-zero",
        {"protocol": {"servers": 4, "threshold": 1, "points": [1, 0, 2, 3]}},
        "protocol.points[1]",
        "non-zero",
    ),
    (
        "points-repeat",
        {"protocol": {"servers": 4, "threshold": 1, "points": [1, 2, 1.0, 3]}},
        "protocol.points[2]",
        "repeats protocol.points[0]",
    ),
    (
        "points-text",
        {"protocol": {"servers": 4, "threshold": 1, "points": [1, "x", 2, 3]}},
        "protocol.points[1]",
        "expected a number",
    ),
    (
        "points-inf",
        {"protocol": {"servers": 4, "threshold": 1, "points": [1, float("inf"), 2, 3]}},
        "protocol.points[1]",
        "finite",
    ),
    ("sigma-0", {"protocol": {"state_sigma": 0}}, "protocol.state_sigma", "> 0.0"),
    ("ratio-negative", {"protocol": {"mask_ratio": -1}}, "protocol.mask_ratio", "> 0.0"),
    ("privacy", {"protocol": {"privacy": "secret"}}, "protocol.privacy", '"state" or "model"'),
    ("riccati", {"protocol": {"riccati": "never"}}, "protocol.riccati", '"per-step"'),
    ("mult", {"protocol": {"mult": "gmw"}}, "protocol.mult", '"beaver" or "reshare"'),
    ("refresh-negative", {"protocol": {"refresh_every_s": -1}}, "protocol.refresh_every_s", ">= 0"),
    (
        "refresh-within-a-block",
        {"protocol": {"refresh_every_s": 6.3}},
        "protocol.refresh_every_s",
        "at least one mask block, 64 steps of mission.dt_s = 6.4 s",
    ),
    (
        "refresh-per-step",
        {"protocol": {"refresh_every_s": 10, "riccati": "per-step"}},
        "protocol.refresh_every_s",
        'riccati = "per-step" computes the gains again every step',
    ),
    (
        "prediction",
        {"protocol": {"prediction_steps": 601}},
        "protocol.prediction_steps",
        "[0, 600]",
    ),
    ("speed-0", {"timing": {"speed": 0}}, "timing.speed", "> 0.0"),
    ("speed-word", {"timing": {"speed": "fast"}}, "timing.speed", '"max"'),
    ("speed-bool", {"timing": {"speed": True}}, "timing.speed", "expected a number"),
    (
        "input-wait-dt",
        {"timing": {"input_wait_s": 0.1}},
        "timing.input_wait_s",
        "< mission.dt_s (0.1)",
    ),
    (
        "output-wait-dt",
        {"timing": {"output_wait_s": 0.2}},
        "timing.output_wait_s",
        "< mission.dt_s",
    ),
    ("output-wait-0", {"timing": {"output_wait_s": 0}}, "timing.output_wait_s", "> 0.0"),
    (
        "straggler-wait-dt",
        {"timing": {"straggler_wait_s": 0.1}},
        "timing.straggler_wait_s",
        "< mission.dt_s",
    ),
    ("round-timeout", {"timing": {"round_timeout_s": -1}}, "timing.round_timeout_s", "> 0.0"),
    ("max-wait", {"timing": {"speed": "max", "max_wait_s": 0}}, "timing.max_wait_s", "> 0.0"),
    ("mode", {"network": {"mode": "router"}}, "network.mode", '"peer" or "client"'),
    (
        "connect-string",
        {"network": {"connect": "tcp/127.0.0.1:7447"}},
        "network.connect",
        "expected an array",
    ),
    (
        "endpoint-colon",
        {"network": {"connect": ["tcp:127.0.0.1:7447"]}},
        "network.connect[0]",
        "<proto>/<host>:<port>",
    ),
    (
        "endpoint-proto",
        {"network": {"connect": ["http/example.org:80"]}},
        "network.connect[0]",
        "tcp, udp, tls, quic",
    ),
    (
        "endpoint-no-port",
        {"network": {"connect": ["tcp/127.0.0.1"]}},
        "network.connect[0]",
        "<proto>/<host>:<port>",
    ),
    (
        "endpoint-port-0",
        {"network": {"connect": ["tcp/127.0.0.1:0"]}},
        "network.connect[0]",
        "[1, 65535]",
    ),
    (
        "endpoint-port-big",
        {"network": {"listen": ["tcp/0.0.0.0:7447", "udp/0.0.0.0:70000"]}},
        "network.listen[1]",
        "[1, 65535]",
    ),
    (
        "endpoint-number",
        {"network": {"connect": [7447]}},
        "network.connect[0]",
        "expected a string",
    ),
    ("client-alone", {"network": {"connect": []}}, "network.connect", "at least one endpoint"),
    (
        "scouting-text",
        {"network": {"multicast_scouting": "yes"}},
        "network.multicast_scouting",
        "expected true or false, got 'yes'",
    ),
    ("tls-needed", {"network": {"connect": ["tls/router:7447"]}}, "network.tls", "root_ca"),
    ("tls-not-table", {"network": {"tls": "ca.pem"}}, "network.tls", "expected a table"),
    (
        "tls-unknown",
        {"network": {"tls": {"root_ca": "ca.pem", "ca": "x"}}},
        "network.tls.ca",
        "unknown key",
    ),
    ("tls-no-root", {"network": {"tls": {}}}, "network.tls.root_ca", "missing"),
    (
        "tls-cert-alone",
        {"network": {"tls": {"root_ca": "ca.pem", "cert": "c.pem"}}},
        "network.tls.key",
        "both",
    ),
    (
        "tls-key-alone",
        {"network": {"tls": {"root_ca": "ca.pem", "key": "k.pem"}}},
        "network.tls.cert",
        "both",
    ),
    ("keys-dir-number", {"files": {"keys_dir": 3}}, "files.keys_dir", "path"),
    ("out-dir-empty", {"files": {"out_dir": ""}}, "files.out_dir", "non-empty"),
    ("record-not-list", {"files": {"record_inputs": 3}}, "files.record_inputs", "array"),
    (
        "record-out-of-range",
        {"files": {"record_inputs": [0, 13]}},
        "files.record_inputs[1]",
        "protocol.servers = 13",
    ),
    ("record-twice", {"files": {"record_inputs": [2, 2]}}, "files.record_inputs", "twice"),
    (
        "event-not-table",
        {"mission": {"events": [3]}, "protocol": {"privacy": "state"}},
        "mission.events[0]",
        "table",
    ),
    (
        "event-without-agent",
        {"mission": {"events": [{"at_s": 5.0}]}, "protocol": {"privacy": "state"}},
        "mission.events[0]",
        "either leave = <agent> or join = <agent>",
    ),
    (
        "event-leave-and-join",
        {"mission": {"events": [{"at_s": 5.0, "leave": 1, "join": 2, "from_m": [0, -5]}]}},
        "mission.events[0]",
        "not both",
    ),
    (
        "join-without-spot",
        {"mission": {"events": [{"at_s": 5.0, "join": 2}]}, "protocol": {"privacy": "state"}},
        "mission.events[0].from_m",
        "a join needs from_m",
    ),
    (
        "leave-with-spot",
        {
            "mission": {"events": [{"at_s": 5.0, "leave": 2, "from_m": [0, -5]}]},
            "protocol": {"privacy": "state"},
        },
        "mission.events[0].from_m",
        "is for a join",
    ),
    (
        "leave-before-join",
        {
            "mission": {
                "events": [
                    {"at_s": 5.0, "leave": 2},
                    {"at_s": 15.0, "join": 2, "from_m": [10, -5]},
                ]
            },
            "protocol": {"privacy": "state"},
        },
        "mission.events[0].leave",
        "agent 2 has not joined yet",
    ),
    (
        "join-twice",
        {
            "mission": {
                "events": [
                    {"at_s": 5.0, "join": 2, "from_m": [3, -5]},
                    {"at_s": 15.0, "join": 2, "from_m": [10, -5]},
                ]
            },
            "protocol": {"privacy": "state"},
        },
        "mission.events[1].join",
        "agent 2 joins twice",
    ),
    (
        "everybody-joins-later",
        {
            "mission": {
                "agents": 1,
                "events": [{"at_s": 5.0, "join": 0, "from_m": [3, -5]}],
            },
            "protocol": {"privacy": "state"},
        },
        "mission.events",
        "one must fly from the start",
    ),
    (
        "event-unknown-agent",
        {"mission": {"events": [{"at_s": 5.0, "leave": 6}]}, "protocol": {"privacy": "state"}},
        "mission.events[0].leave",
        "mission.agents = 6",
    ),
    (
        "event-after-the-end",
        {"mission": {"events": [{"at_s": 40.0, "leave": 1}]}, "protocol": {"privacy": "state"}},
        "mission.events[0].at_s",
        "not inside the mission (0, 40) s",
    ),
    (
        "events-too-close",
        {
            "mission": {"events": [{"at_s": 20.0, "leave": 1}, {"at_s": 25.0, "leave": 4}]},
            "protocol": {"privacy": "state"},
        },
        "mission.events[1].at_s",
        "less than 7.5 s after the event before (20.0 s)",
    ),
    (
        "event-twice",
        {
            "mission": {"events": [{"at_s": 10.0, "leave": 1}, {"at_s": 20.0, "leave": 1}]},
            "protocol": {"privacy": "state"},
        },
        "mission.events[1].leave",
        "agent 1 has left already",
    ),
    (
        "events-empty-the-team",
        {
            "mission": {
                "agents": 2,
                "events": [{"at_s": 5.0, "leave": 0}, {"at_s": 15.0, "leave": 1}],
            },
            "protocol": {"privacy": "state"},
        },
        "mission.events",
        "is out after mission.events[1]: one must stay",
    ),
    (
        "events-empty-a-group",
        {
            "mission": {
                "agents": 4,
                "groups": 2,
                "events": [{"at_s": 5.0, "leave": 2}, {"at_s": 15.0, "leave": 3}],
            },
            "protocol": {"privacy": "state"},
        },
        "mission.events",
        "every agent of a group is out after mission.events[1]",
    ),
    (
        "events-in-model-privacy",
        {"mission": {"events": [{"at_s": 5.0, "leave": 1}]}},
        "mission.events",
        'state privacy only (protocol.privacy = "state")',
    ),
]


@pytest.mark.parametrize(("data", "key", "reason"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_values_name_the_key(data: dict[str, Any], key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse(data)
    assert exc.value.key == key
    assert reason in exc.value.reason
    assert str(exc.value).startswith(f"{key}: ")


def test_type_error_message_reads_well() -> None:
    with pytest.raises(ConfigError, match=r"^mission\.agents: expected an integer, got 'six'$"):
        parse({"mission": {"agents": "six"}})


@pytest.mark.parametrize(
    "data",
    [
        {"protocol": {"threshold": 5}, "control": {"separation": False}},
        {"protocol": {"threshold": 12, "privacy": "state"}, "control": {"separation": False}},
        {"protocol": {"servers": 64, "threshold": 8, "privacy": "state"}},
        {
            "protocol": {"servers": 64, "threshold": 15, "privacy": "state"},
            "control": {"separation": False},
        },
        {"protocol": {"servers": 25, "threshold": 5}},
        {"protocol": {"servers": 4, "threshold": 1}},
        {"timing": {"speed": "max", "input_wait_s": 5.0, "output_wait_s": 5.0}},
        {"mission": {"failure_window_s": []}},
        {"mission": {"obstacles": []}},
        {"mission": {"agents": 1, "owner": 0}},
        {"network": {"mode": "peer", "connect": [], "listen": ["tcp/[::]:7447"]}},
        {"network": {"connect": [], "multicast_scouting": True}},
        {"network": {"connect": ["quic/host-1.local:1"], "tls": {"root_ca": "ca.pem"}}},
    ],
)
def test_edge_values_are_accepted(data: dict[str, Any]) -> None:
    parse(data)


def test_none_spellings() -> None:
    cfg = parse({"timing": {"speed": "max"}, "mission": {"failure_window_s": []}})
    assert cfg.timing.speed is None
    assert cfg.mission.failure_window_s is None


# --- files ---------------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.key == str(path)
    assert "no such config file" in exc.value.reason


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(tmp_path)
    assert exc.value.key == str(tmp_path)
    assert "cannot read" in exc.value.reason


def test_invalid_toml_gives_the_line(tmp_path: Path) -> None:
    path = write(tmp_path, '[mission]\nagents = 6\nname = "unterminated\n')
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.key == str(path)
    assert "invalid TOML" in exc.value.reason
    assert "line 3" in exc.value.reason


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin.toml"
    path.write_bytes(b'[mission]\nname = "caf\xe9"\n')
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(path)


def test_bad_value_in_a_file_names_the_key(tmp_path: Path) -> None:
    path = write(tmp_path, "[protocol]\nservers = 13\nthreshold = 9\n")
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.key == "protocol.threshold"


def test_relative_paths_are_taken_from_the_file(tmp_path: Path) -> None:
    text = (
        '[files]\nkeys_dir = "k"\nout_dir = "/abs/out"\n'
        '[network.tls]\nroot_ca = "certs/ca.pem"\ncert = "c.pem"\nkey = "~/k.pem"\n'
    )
    cfg = load_config(write(tmp_path, text))
    assert cfg.files.keys_dir == tmp_path / "k"
    assert cfg.files.out_dir == Path("/abs/out")
    assert cfg.network.tls == TlsConfig(
        tmp_path / "certs" / "ca.pem", tmp_path / "c.pem", Path("~/k.pem").expanduser()
    )


# --- overrides -----------------------------------------------------------------------------------


def test_overrides_apply_before_validation(tmp_path: Path) -> None:
    path = write(tmp_path, '[protocol]\nprivacy = "model"\nthreshold = 4\n')
    cfg = load_config(
        path,
        {
            "protocol.privacy": "state",
            "timing.speed": "max",
            "protocol.threshold": 5,
            "mission.agents": 3,
        },
    )
    assert cfg.protocol.privacy == "state" and cfg.protocol.threshold == 5
    assert cfg.timing.speed is None
    assert cfg.mission.agents == 3


def test_override_makes_a_combination_valid() -> None:
    # threshold 7 of 13 is only valid once privacy is "state" and separation is off.
    with pytest.raises(ConfigError):
        parse({"protocol": {"threshold": 7}})
    overrides = {"protocol.privacy": "state", "control.separation": False}
    assert parse({"protocol": {"threshold": 7}}, **overrides).protocol.threshold == 7


def test_override_values_are_validated() -> None:
    with pytest.raises(ConfigError) as exc:
        parse({}, **{"mission.agents": "six"})
    assert exc.value.key == "mission.agents"


def test_override_into_a_new_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = parse({}, **{"network.tls.root_ca": "ca.pem", "files.out_dir": "runs/x"})
    assert cfg.network.tls == TlsConfig(tmp_path / "ca.pem")
    assert cfg.files.out_dir == tmp_path / "runs" / "x"


def test_override_python_values() -> None:
    cfg = parse(
        {},
        **{
            "mission.obstacles": (Obstacle((1.0, 2.0), 0.5),),
            "mission.failure_window_s": None,
            "mission.goal_m": (5, 6),
            "network.tls": TlsConfig(Path("/ca.pem")),
        },
    )
    assert cfg.mission.obstacles == (Obstacle((1.0, 2.0), 0.5),)
    assert cfg.mission.failure_window_s is None
    assert cfg.mission.goal_m == (5.0, 6.0)
    assert cfg.network.tls == TlsConfig(Path("/ca.pem"))


@pytest.mark.parametrize(
    ("key", "hint"),
    [
        ("protocol.privcy", "did you mean 'protocol.privacy'"),
        ("protocol", "e.g. 'protocol.servers'"),
        ("nosuch.key", "expected one of: mission, control"),
        ("misison.agents", "did you mean 'mission'"),
        ("mission.obstacles.0.radius_m", "unknown key"),
        ("network.tls.ca", "did you mean"),
    ],
)
def test_unknown_override_keys_fail(key: str, hint: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse({}, **{key: 1})
    assert exc.value.key == key
    assert hint in exc.value.reason


def test_override_under_a_non_table() -> None:
    with pytest.raises(ConfigError) as exc:
        parse({"network": {"tls": "x"}}, **{"network.tls.root_ca": "ca.pem"})
    assert exc.value.key == "network.tls"


def test_overrides_do_not_touch_the_input() -> None:
    data: dict[str, Any] = {"mission": {"agents": 4}}
    parse(data, **{"mission.agents": 5})
    assert data == {"mission": {"agents": 4}}


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("mission.agents=8", ("mission.agents", 8)),
        ("protocol.privacy=state", ("protocol.privacy", "state")),
        ('protocol.privacy="state"', ("protocol.privacy", "state")),
        ("timing.speed = max", ("timing.speed", "max")),
        ("mission.failure_window_s=[]", ("mission.failure_window_s", [])),
        ("mission.goal_m=[3, 4.5]", ("mission.goal_m", [3, 4.5])),
        ("network.multicast_scouting=true", ("network.multicast_scouting", True)),
        ("files.out_dir=runs/a=b", ("files.out_dir", "runs/a=b")),
    ],
)
def test_parse_override(text: str, want: tuple[str, object]) -> None:
    assert parse_override(text) == want


@pytest.mark.parametrize("text", ["mission.agents", "=8", ""])
def test_parse_override_needs_key_and_value(text: str) -> None:
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override(text)


# --- faults --------------------------------------------------------------------------------------

FAULTS_TOML = """
[faults]
seed = 9

[[faults.rules]]
keys = "swarmshare/*/round/**"
delay_ms = 100
jitter_ms = 30.0
drop = 0.05

[[faults.rules]]
keys = "swarmshare/**"
reorder = 0.2
duplicate = 0.1

[[faults.partitions]]
nodes = ["server-0", "agent-5"]
window_s = [10, 15.5]
"""


def test_faults_load_and_round_trip(tmp_path: Path) -> None:
    from swarmshare.protocol.faults import Partition, Rule

    cfg = load_config(write(tmp_path, FAULTS_TOML))
    assert cfg.faults.seed == 9 and cfg.faults.epoch_unix_s is None
    assert cfg.faults.rules == (
        Rule("swarmshare/*/round/**", delay_ms=100.0, jitter_ms=30.0, drop=0.05),
        Rule("swarmshare/**", reorder=0.2, duplicate=0.1),
    )
    assert cfg.faults.partitions == (Partition(("server-0", "agent-5"), (10.0, 15.5)),)
    stamped = replace(cfg, faults=replace(cfg.faults, epoch_unix_s=1.7e9))
    assert load_config(write(tmp_path, config_to_toml(stamped), "run.toml")) == stamped
    assert parse({}).faults.rules == () and "[[faults" not in config_to_toml(Config())


def test_faults_from_overrides_and_a_faults_file(tmp_path: Path) -> None:
    from swarmshare.services.config import faults_overrides

    key, value = parse_override('faults.rules=[{keys = "swarmshare/**", drop = 0.05}]')
    assert parse({}, **{key: value}).faults.rules[0].drop == 0.05
    over = faults_overrides(write(tmp_path, FAULTS_TOML, "faults.toml"))
    assert parse({}, **over).faults == load_config(write(tmp_path, FAULTS_TOML)).faults
    with pytest.raises(ConfigError, match="only a \\[faults\\] table") as exc:
        faults_overrides(write(tmp_path, "[mission]\nagents = 3\n", "not-faults.toml"))
    assert exc.value.key.endswith("not-faults.toml: mission")
    with pytest.raises(ConfigError, match="did you mean 'seed'") as exc:
        faults_overrides(write(tmp_path, "[faults]\nsede = 3\n", "typo.toml"))
    assert exc.value.key.endswith("typo.toml: faults.sede")


RULE = {"keys": "swarmshare/**"}
BAD_FAULTS: list[tuple[str, dict[str, Any], str, str]] = [
    ("rule-no-keys", {"rules": [{"drop": 0.1}]}, "faults.rules[0].keys", "required"),
    (
        "rule-bad-keys",
        {"rules": [{"keys": "swarmshare//in"}]},
        "faults.rules[0].keys",
        "not a Zenoh key expression: empty chunks",
    ),
    ("rule-star", {"rules": [{"keys": "a/b*"}]}, "faults.rules[0].keys", "whole chunk"),
    ("drop-high", {"rules": [{**RULE, "drop": 1.5}]}, "faults.rules[0].drop", "[0.0, 1.0]"),
    (
        "delay-neg",
        {"rules": [{**RULE, "delay_ms": -1}]},
        "faults.rules[0].delay_ms",
        "[0.0, 60000.0]",
    ),
    (
        "delay-huge",
        {"rules": [RULE, {**RULE, "jitter_ms": 1e9}]},
        "faults.rules[1].jitter_ms",
        "60000",
    ),
    ("rule-typo", {"rules": [{**RULE, "dupe": 0.1}]}, "faults.rules[0].dupe", "'duplicate'"),
    ("rules-not-list", {"rules": RULE}, "faults.rules", "expected an array"),
    (
        "unknown-node",
        {"partitions": [{"nodes": ["server-13"], "window_s": [1, 2]}]},
        "faults.partitions[0].nodes[0]",
        "server-0..server-12, agent-0..agent-5",
    ),
    (
        "repeated-node",
        {"partitions": [{"nodes": ["agent-1", "agent-1"], "window_s": [1, 2]}]},
        "faults.partitions[0].nodes[1]",
        "repeats",
    ),
    (
        "no-nodes",
        {"partitions": [{"nodes": [], "window_s": [1, 2]}]},
        "faults.partitions[0].nodes",
        "at least one",
    ),
    (
        "window-backwards",
        {"partitions": [{"nodes": ["agent-0"], "window_s": [3, 2]}]},
        "faults.partitions[0].window_s",
        "0 <= start < end",
    ),
    (
        "window-missing",
        {"partitions": [{"nodes": ["agent-0"]}]},
        "faults.partitions[0].window_s",
        "required",
    ),
    ("seed-negative", {"seed": -1}, "faults.seed", "must be in [0, "),
    ("epoch-text", {"epoch_unix_s": "now"}, "faults.epoch_unix_s", "expected a number"),
]


@pytest.mark.parametrize(
    ("table", "key", "reason"), [b[1:] for b in BAD_FAULTS], ids=[b[0] for b in BAD_FAULTS]
)
def test_bad_faults_name_the_key(table: dict[str, Any], key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse({"faults": table})
    assert exc.value.key == key
    assert reason in exc.value.reason


# -- one place for every setting ------------------------------------------------------------


def _settings() -> list[tuple[str, str, Setting]]:
    """Every field of every section with its declaration (a test fails without one)."""
    found = []
    for section, cls in SECTION_TYPES.items():
        for f in dataclasses.fields(cls):
            spec = f.metadata.get("setting")
            assert isinstance(spec, Setting), f"{section}.{f.name} is not declared a setting"
            found.append((section, f.name, spec))
    return found


def test_every_setting_says_what_it_means() -> None:
    assert all(spec.doc.strip() for _, _, spec in _settings())


@pytest.mark.parametrize(
    ("key", "spec"),
    [
        (f"{s}.{n}", spec)
        for s, n, spec in _settings()
        if spec.low is not None or spec.high is not None
    ],
)
def test_each_bound_the_tree_declares_is_the_one_the_reader_enforces(
    key: str, spec: Setting
) -> None:
    """Just outside each declared bound is refused, naming the key and the bound; the bound
    itself passes unless it is open. (A few keys need others set for their bound to be the
    binding one: a smaller wait needs no faster speed, and so on.)"""
    section, name = key.split(".")
    integer = type(getattr(getattr(Config(), section), name)) is int
    context = {"timing.speed": "max"} if section == "timing" else {}
    context |= {"vehicle.kind": "sim"} if section == "vehicle" else {}
    step = 1 if integer else 1e-6
    for bound, outside in ((spec.low, -step), (spec.high, step)):
        if bound is None:
            continue
        value = int(bound) + int(outside) if integer else bound + outside
        if name == "formation_radius_m" and outside > 0:
            continue
        with pytest.raises(ConfigError) as refused:
            parse_config({}, source="t", overrides={**context, key: value})
        assert refused.value.key == key
        assert range_text(spec.low, spec.high, spec.open_low).split()[-1] in str(refused.value)
        if not (spec.open_low and bound == spec.low) and name not in _CROSS_CHECKED:
            at = int(bound) if integer else bound
            parse_config({}, source="t", overrides={**context, key: at})


#: Keys whose bound alone may still be refused by a check against another setting.
_CROSS_CHECKED = {"duration_s", "dt_s", "agents", "horizon", "servers", "formation_radius_m"}


def test_the_reference_in_the_docs_is_the_one_the_tree_gives() -> None:
    text = DOCS.read_text()
    assert BEGIN in text and END in text, "make docs writes the reference between them"
    block = text.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    assert block == reference().strip(), "run `make docs`"
    for section, name, _ in _settings():
        assert f"`{section}.{name}`" in block
