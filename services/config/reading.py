"""Loading a configuration: the TOML file, the command line's overrides over it, and the
``[faults]`` table of a faults file."""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any, Final

from swarmshare.protocol.errors import ConfigError
from swarmshare.services.config.sections import read_sections
from swarmshare.services.config.table import as_table, names, reject_unknown, show, suggest
from swarmshare.services.config.tree import SECTION_TYPES, SECTIONS, Config, FaultsConfig, TlsConfig

_PATH_KEYS: Final = frozenset(
    {
        "files.keys_dir",
        "files.out_dir",
        "network.tls.root_ca",
        "network.tls.cert",
        "network.tls.key",
    }
)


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
    reject_unknown("", raw, SECTIONS)
    return read_sections(raw, source, base_dir)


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
    keys = [f"{s}.{name}" for s in SECTIONS for name in names(SECTION_TYPES[s])]
    return (*keys, *(f"network.tls.{name}" for name in names(TlsConfig)))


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
        return suggest(section, SECTIONS)
    if not dot:
        example = f"{section}.{names(SECTION_TYPES[section])[0]}"
        return f"; an override names one field, e.g. {example!r}"
    return suggest(dotted, [key for key in _known_keys() if key.startswith(f"{section}.")])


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
            raise ConfigError(key, f"expected a table, got {show(child)}")
        node[part] = child = dict(child)
        node = child
    node[parts[-1]] = value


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
    table = as_table(f"{path}: faults", data.get("faults", {}))
    reject_unknown(f"{path}: faults", table, names(FaultsConfig))
    return {f"faults.{name}": value for name, value in table.items()}
