"""Reading one TOML table of a section: each value of the right type and within what its
:class:`~services.config.tree.Setting` allows, or a :class:`~protocol.errors.ConfigError`
naming the dotted key and what is allowed."""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.faults import Partition, Rule
from swarmshare.services.config.tree import Event, Obstacle, Setting, TlsConfig, range_text
from swarmshare.services.config.writing import plain_table

#: One of a setting's allowed strings (a mode).
_Choice = TypeVar("_Choice", bound=str)


class Table:
    """One TOML table being read (of section class ``cls``): its dotted name and its values
    over the defaults. A bound not passed is the field's :class:`Setting`'s."""

    def __init__(
        self,
        prefix: str,
        value: object,
        cls: type[Any],
        defaults: Mapping[str, object] | None = None,
    ) -> None:
        table = as_table(prefix, value)
        reject_unknown(prefix, table, names(cls))
        self.prefix = prefix
        self.values: dict[str, object] = {**(defaults or {}), **table}
        self.settings: dict[str, Setting] = {
            f.name: f.metadata["setting"]
            for f in dataclasses.fields(cls)
            if "setting" in f.metadata
        }

    def key(self, name: str) -> str:
        return join(self.prefix, name)

    def get(self, name: str) -> object:
        if name not in self.values:
            raise ConfigError(self.key(name), "required, but missing")
        return self.values[name]

    def _setting(self, name: str) -> Setting:
        return self.settings.get(name) or Setting("")

    def integer(
        self, name: str, low: int | None = None, high: int | None = None, *, hint: str = ""
    ) -> int:
        spec = self._setting(name)
        value = as_int(self.key(name), self.get(name))
        low = int(spec.low) if low is None and spec.low is not None else low
        high = int(spec.high) if high is None and spec.high is not None else high
        check_range(self.key(name), value, low, high, hint=hint)
        return value

    def number(self, name: str, low: float | None = None, high: float | None = None) -> float:
        spec = self._setting(name)
        value = as_float(self.key(name), self.get(name))
        low = spec.low if low is None else low
        high = spec.high if high is None else high
        check_range(self.key(name), value, low, high, open_low=spec.open_low)
        return value

    def choice(self, name: str, allowed: tuple[_Choice, ...]) -> _Choice:
        value = as_str(self.key(name), self.get(name))
        if value not in allowed:
            options = " or ".join(f'"{a}"' for a in allowed)
            raise ConfigError(self.key(name), f"must be {options}, got {value!r}")
        return allowed[allowed.index(value)]

    def flag(self, name: str) -> bool:
        value = self.get(name)
        if type(value) is not bool:
            raise ConfigError(self.key(name), f"expected true or false, got {show(value)}")
        return value

    def pair(self, name: str) -> tuple[float, float]:
        return as_pair(self.key(name), self.get(name))

    def path(self, name: str, base: Path | None) -> Path:
        return as_path(self.key(name), self.get(name), base)

    def optional_path(self, name: str, base: Path | None) -> Path | None:
        value = self.values.get(name)
        return None if value is None else as_path(self.key(name), value, base)


def join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def names(cls: type[Any]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def reject_unknown(prefix: str, table: Mapping[str, object], allowed: tuple[str, ...]) -> None:
    for name in table:
        if name not in allowed:
            raise ConfigError(join(prefix, str(name)), "unknown key" + suggest(name, allowed))


def suggest(name: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(str(name), candidates, n=1)
    if close:
        return f"; did you mean {close[0]!r}?"
    return f"; expected one of: {', '.join(candidates)}"


def show(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a table"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def as_table(key: str, value: object) -> dict[str, object]:
    if isinstance(value, Obstacle | Event | TlsConfig | Rule | Partition):
        return plain_table(key, value)
    if not isinstance(value, Mapping):
        raise ConfigError(key, f"expected a table, got {show(value)}")
    return dict(value)


def as_int(key: str, value: object) -> int:
    if type(value) is not int:
        raise ConfigError(key, f"expected an integer, got {show(value)}")
    return value


def as_float(key: str, value: object) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(key, f"expected a number, got {show(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(key, f"expected a finite number, got {number!r}")
    return number


def as_str(key: str, value: object) -> str:
    if not isinstance(value, str):
        raise ConfigError(key, f"expected a string, got {show(value)}")
    return value


def as_list(key: str, value: object) -> list[object]:
    if not isinstance(value, list | tuple):
        raise ConfigError(key, f"expected an array, got {show(value)}")
    return list(value)


def as_pair(key: str, value: object) -> tuple[float, float]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ConfigError(key, f"expected an array of 2 numbers [x, y], got {show(value)}")
    return as_float(f"{key}[0]", value[0]), as_float(f"{key}[1]", value[1])


def as_path(key: str, value: object, base: Path | None) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise ConfigError(key, f"expected a non-empty path string, got {show(value)}")
    path = Path(value).expanduser()
    return base / path if base is not None and not path.is_absolute() else path


def check_range(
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
        raise ConfigError(key, f"must be {range_text(low, high, open_low)}, got {value!r}{hint}")
