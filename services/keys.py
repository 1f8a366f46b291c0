"""Node key provisioning (the ``swarmshare keygen`` backend) and loading keys back (SPEC §6).

:func:`keygen` fills one directory (created with mode 0700):

- ``<node>.key`` for every server and agent: the node's private keys
  (:meth:`protocol.crypto.NodeKeys.to_private_bytes`), mode 0600;
- ``roster.bin``: every node's public keys (:meth:`protocol.crypto.Roster.to_bytes`), mode 0644.

In a deployment each node gets only its own ``.key`` file and the roster. As ssh does, loading
refuses a key file that group or others can access (it would leak the node's identity) and a
roster that group or others can write (anyone could substitute a peer's public keys).
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
from pathlib import Path
from typing import Final

from protocol.crypto import NodeKeys, Roster
from protocol.errors import ConfigError
from services.config import MAX_AGENTS, MAX_SERVERS, MIN_SERVERS
from services.topics import agent_name, server_name

ROSTER_FILE: Final = "roster.bin"
KEY_SUFFIX: Final = ".key"

_KEYS_DIR: Final = "files.keys_dir"
_NODE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")
# Key files and rosters are small; a bound keeps a wrong path from being read whole.
_MAX_FILE_BYTES: Final = 16 * 1024 * 1024


def node_names(servers: int, agents: int) -> tuple[str, ...]:
    """Names of every node of a topology: servers first, then agents.

    Parameters
    ----------
    servers:
        Number of servers, 3..64.
    agents:
        Number of agents, 1..64.

    Returns
    -------
    tuple of str
        ``("server-0", ..., "agent-0", ...)``.

    Raises
    ------
    ConfigError
        Keyed ``protocol.servers`` or ``mission.agents`` if a count is out of range.
    """
    _check_count("protocol.servers", servers, MIN_SERVERS, MAX_SERVERS)
    _check_count("mission.agents", agents, 1, MAX_AGENTS)
    return (
        *(server_name(j) for j in range(servers)),
        *(agent_name(i) for i in range(agents)),
    )


def key_path(keys_dir: Path, node: str) -> Path:
    """Path of a node's private key file, ``<keys_dir>/<node>.key``.

    Raises
    ------
    ConfigError
        If ``node`` is not 1–64 characters of letters, digits, ``_`` and ``-`` (so it cannot
        name a file outside ``keys_dir``).
    """
    if not isinstance(node, str) or not _NODE.fullmatch(node):
        raise ConfigError("node", f"not a node name: {node!r}")
    return keys_dir / f"{node}{KEY_SUFFIX}"


def roster_path(keys_dir: Path) -> Path:
    """Path of the roster, ``<keys_dir>/roster.bin``."""
    return keys_dir / ROSTER_FILE


# --- writing ------------------------------------------------------------------------------------


def keygen(keys_dir: Path, *, servers: int, agents: int, overwrite: bool = False) -> Roster:
    """Generate keys for every node of a topology and write them with the roster.

    Each file is written to a temporary file in ``keys_dir`` and renamed into place, so a
    crash leaves either the old file or the new one, never half of one. The roster is written
    last.

    Parameters
    ----------
    keys_dir:
        Directory to fill; created with mode 0700 if missing (an existing one is left as it is).
    servers:
        Number of servers, 3..64.
    agents:
        Number of agents, 1..64.
    overwrite:
        Replace existing key files and roster. Every node must then get its new key file.

    Returns
    -------
    Roster
        The public keys of every node.

    Raises
    ------
    ConfigError
        If a count is out of range, the directory already holds keys of one of the nodes (or a
        roster) and ``overwrite`` is false, or a file cannot be written.
    """
    nodes = node_names(servers, agents)
    _make_dir(keys_dir)
    if not overwrite:
        _refuse_existing(keys_dir, nodes)
    keys = [NodeKeys.generate(node) for node in nodes]
    for k in keys:
        _write_atomic(key_path(keys_dir, k.node), k.to_private_bytes(), mode=0o600)
    roster = Roster(k.public() for k in keys)
    _write_atomic(roster_path(keys_dir), roster.to_bytes(), mode=0o644)
    _sync_dir(keys_dir)
    return roster


def _check_count(key: str, value: int, low: int, high: int) -> None:
    if type(value) is not int or not low <= value <= high:
        raise ConfigError(key, f"must be an integer in [{low}, {high}], got {value!r}")


def _make_dir(keys_dir: Path) -> None:
    try:
        keys_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(_KEYS_DIR, f"cannot create {keys_dir}: {exc.strerror or exc}") from exc


def _refuse_existing(keys_dir: Path, nodes: tuple[str, ...]) -> None:
    paths = [*(key_path(keys_dir, node) for node in nodes), roster_path(keys_dir)]
    existing = [p.name for p in paths if p.exists() or p.is_symlink()]
    if existing:
        more = f" and {len(existing) - 3} more" if len(existing) > 3 else ""
        raise ConfigError(
            _KEYS_DIR,
            f"{keys_dir} already holds {', '.join(existing[:3])}{more}; refusing to overwrite "
            "keys (new keys invalidate every node's old ones): remove them, or overwrite "
            "deliberately (swarmshare keygen --force)",
        )


def _write_atomic(path: Path, data: bytes, *, mode: int) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise ConfigError(_KEYS_DIR, f"cannot write in {path.parent}: {exc.strerror}") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise ConfigError(_KEYS_DIR, f"cannot write {path}: {exc.strerror or exc}") from exc


def _sync_dir(directory: Path) -> None:
    # Makes the renames durable; not every file system lets a directory be fsync'ed.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --- reading ------------------------------------------------------------------------------------


def load_node_keys(keys_dir: Path, node: str) -> NodeKeys:
    """Load one node's private keys.

    Parameters
    ----------
    keys_dir:
        Directory written by :func:`keygen`.
    node:
        Node name (``"server-3"``).

    Returns
    -------
    NodeKeys
        The node's keys.

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir`` if there is no key file for the node; keyed by the file's
        path if it is not a regular file, group or others can access it, it cannot be read,
        or it is corrupt or holds another node's keys.
    """
    path = key_path(keys_dir, node)
    data = _read_checked(path, what=f"key file for {node}", private=True)
    try:
        return NodeKeys.from_private_bytes(node, data)
    except (ConfigError, ValueError) as exc:
        raise ConfigError(str(path), f"corrupt key file: {exc}") from exc


def load_roster(keys_dir: Path) -> Roster:
    """Load the roster of public keys.

    Parameters
    ----------
    keys_dir:
        Directory written by :func:`keygen`.

    Returns
    -------
    Roster
        Every provisioned node's public keys.

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir`` if there is no roster; keyed by the file's path if it is not a
        regular file, group or others can write it, it cannot be read, or it is corrupt.
    """
    path = roster_path(keys_dir)
    data = _read_checked(path, what="roster", private=False)
    try:
        return Roster.from_bytes(data)
    except (ConfigError, ValueError) as exc:
        raise ConfigError(str(path), f"corrupt roster: {exc}") from exc


def check_roster(roster: Roster, servers: int, agents: int) -> None:
    """Check that a roster lists every node of the configured topology.

    Extra nodes (say, from a larger earlier topology) are allowed.

    Parameters
    ----------
    roster:
        The loaded roster.
    servers, agents:
        The configured counts (``protocol.servers``, ``mission.agents``).

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir``, naming the missing nodes.
    """
    missing = [node for node in node_names(servers, agents) if node not in roster]
    if missing:
        raise ConfigError(
            _KEYS_DIR,
            f"the roster lacks {', '.join(missing)} (configured: {servers} servers, {agents} "
            "agents); run 'swarmshare keygen' for this topology",
        )


def _read_checked(path: Path, *, what: str, private: bool) -> bytes:
    try:
        with path.open("rb") as f:
            _check_mode(path, os.fstat(f.fileno()), private=private)
            data = f.read(_MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(_KEYS_DIR, f"no {what} at {path}; run 'swarmshare keygen'") from None
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read the {what}: {exc.strerror or exc}") from exc
    if len(data) > _MAX_FILE_BYTES:
        raise ConfigError(str(path), f"corrupt {what}: larger than {_MAX_FILE_BYTES} bytes")
    return data


def _check_mode(path: Path, st: os.stat_result, *, private: bool) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(str(path), "not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if private and mode & 0o077:
        raise ConfigError(
            str(path),
            f"permissions {mode:04o} are too open: a private key file must not be accessible "
            f"by group or others; run 'chmod 600 {path}'",
        )
    if not private and mode & 0o022:
        raise ConfigError(
            str(path),
            f"permissions {mode:04o} are too open: group or others could replace the public "
            f"keys; run 'chmod 644 {path}'",
        )
