"""The optional parts of swarmshare and the extra that installs each.

A server or an agent needs only the base install. Plots and the HTML report, the MAVSDK
vehicle and its emulator, and the MPyC comparison need libraries of their own, installed by
``pip install 'swarmshare[<extra>]'`` (``all`` for every one). The code that uses one
imports it inside :func:`needed`, so a missing library is a one-line error naming the extra
rather than a traceback.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Final

from swarmshare.protocol.errors import LocalError

#: What each extra installs, by the top-level import name of its libraries.
EXTRAS: Final[dict[str, tuple[str, ...]]] = {
    "plots": ("matplotlib",),
    "px4": ("mavsdk", "pymavlink"),
    "mpyc": ("mpyc", "gmpy2"),
}


class MissingExtra(LocalError):
    """A part of swarmshare was asked for whose extra is not installed."""

    def __init__(self, what: str, extra: str, library: str) -> None:
        self.extra = extra
        super().__init__(
            f"{what} needs the {extra!r} extra ({library} is not installed): "
            f"pip install 'swarmshare[{extra}]'"
        )


@contextmanager
def needed(extra: str, what: str) -> Iterator[None]:
    """Import inside this block what ``what`` needs of ``extra``.

    Raises
    ------
    MissingExtra
        If one of the extra's libraries is missing (any other missing module is re-raised:
        that is a broken install, not an extra left out).
    """
    try:
        yield
    except ModuleNotFoundError as error:
        library = (error.name or "").partition(".")[0]
        if library not in EXTRAS[extra]:
            raise
        raise MissingExtra(what, extra, library) from None
