"""Configuration: one TOML file into a tree of typed, frozen dataclasses.

The file has one table per section (``[mission]``, ``[control]``, ``[protocol]``,
``[timing]``, ``[network]``, ``[files]``, ``[faults]``, ``[vehicle]``) whose keys are the
field names of the matching dataclass. Every key is optional and defaults to the paper
scenario. Unknown keys, wrong types and values out of range raise
:class:`~protocol.errors.ConfigError` naming the dotted key (``mission.agents``) and what is
allowed.

TOML has no ``None``, so the optional values are spelled:

- ``timing.speed = "max"``: run as fast as possible (``TimingConfig.speed is None``);
- ``mission.failure_window_s = []``: no communication failure;
- ``protocol.points`` and ``[network.tls]``: left out.

Relative paths (``files.*``, ``network.tls.*``) are taken from the config file's directory;
in overrides, which come from the command line, from the current directory.

The parts: :mod:`~services.config.tree` (the sections and every setting's default, bounds
and meaning), :mod:`~services.config.reading` (the file and the overrides),
:mod:`~services.config.sections` (each section, and the checks across settings),
:mod:`~services.config.table` (one table's values), :mod:`~services.config.writing`
(``run.toml`` and the reference in docs/configuration.md). What the rest of the code uses is
here.
"""

from swarmshare.services.config.reading import (
    faults_overrides,
    load_config,
    parse_config,
    parse_override,
)
from swarmshare.services.config.sections import auto_radius_m, check_endpoint, neighbour_floor
from swarmshare.services.config.tree import (
    MAX_AGENTS,
    MAX_SERVERS,
    MIN_SERVERS,
    Config,
    ControlConfig,
    FaultsConfig,
    FilesConfig,
    MissionConfig,
    NetworkConfig,
    Obstacle,
    ProtocolConfig,
    TimingConfig,
    TlsConfig,
    VehicleConfig,
    formation_of,
    refresh_blocks,
)
from swarmshare.services.config.writing import config_to_toml

__all__ = [
    "MAX_AGENTS",
    "MAX_SERVERS",
    "MIN_SERVERS",
    "Config",
    "ControlConfig",
    "FaultsConfig",
    "FilesConfig",
    "MissionConfig",
    "NetworkConfig",
    "Obstacle",
    "ProtocolConfig",
    "TimingConfig",
    "TlsConfig",
    "VehicleConfig",
    "auto_radius_m",
    "check_endpoint",
    "config_to_toml",
    "faults_overrides",
    "formation_of",
    "load_config",
    "neighbour_floor",
    "parse_config",
    "parse_override",
    "refresh_blocks",
]
