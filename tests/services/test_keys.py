"""Tests of services.network.keys: keygen files and modes, refusing to overwrite, loading and
checks."""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import pytest

from swarmshare.protocol.crypto import NodeKeys, Roster
from swarmshare.protocol.errors import ConfigError, LocalError
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.services.network.keys import (
    check_roster,
    key_path,
    keygen,
    load_node_keys,
    load_roster,
    node_names,
    roster_path,
)

S, A = 3, 2
SMALL_NODES = ("server-0", "server-1", "server-2", "agent-0", "agent-1")


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def keys_dir(tmp_path: Path) -> Path:
    path = tmp_path / "deploy" / "keys"
    keygen(path, servers=S, agents=A)
    return path


def test_names() -> None:
    assert server_name(3) == "server-3"
    assert agent_name(1) == "agent-1"
    assert node_names(3, 2) == SMALL_NODES
    assert len(node_names(13, 6)) == 19


@pytest.mark.parametrize(
    ("servers", "agents", "key"),
    [
        (2, 1, "protocol.servers"),
        (65, 1, "protocol.servers"),
        (3, 0, "mission.agents"),
        (3, 65, "mission.agents"),
        (3, True, "mission.agents"),
    ],
)
def test_node_names_checks_counts(servers: int, agents: int, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        node_names(servers, agents)
    assert exc.value.key == key


def test_keygen_writes_private_keys_and_roster(keys_dir: Path) -> None:
    assert mode(keys_dir) == 0o700
    assert sorted(p.name for p in keys_dir.iterdir()) == sorted(
        [*(f"{n}.key" for n in SMALL_NODES), "roster.bin"]
    )
    for node in SMALL_NODES:
        assert mode(key_path(keys_dir, node)) == 0o600
    assert mode(roster_path(keys_dir)) == 0o644


def test_keys_load_back(keys_dir: Path) -> None:
    roster = load_roster(keys_dir)
    assert sorted(roster) == sorted(SMALL_NODES)
    for node in SMALL_NODES:
        keys = load_node_keys(keys_dir, node)
        assert keys.node == node
        assert keys.public() == roster[node]


def test_keygen_returns_the_written_roster(tmp_path: Path) -> None:
    roster = keygen(tmp_path / "k", servers=13, agents=6)
    assert len(roster) == 19
    assert roster.to_bytes() == load_roster(tmp_path / "k").to_bytes()
    check_roster(roster, 13, 6)


def test_keygen_refuses_to_overwrite(keys_dir: Path) -> None:
    before = {p.name: p.read_bytes() for p in keys_dir.iterdir()}
    with pytest.raises(ConfigError) as exc:
        keygen(keys_dir, servers=S, agents=A)
    assert isinstance(exc.value, LocalError)
    assert exc.value.key == "files.keys_dir"
    assert "refusing to overwrite" in exc.value.reason
    assert {p.name: p.read_bytes() for p in keys_dir.iterdir()} == before


def test_keygen_refuses_if_only_the_roster_exists(tmp_path: Path) -> None:
    keygen(tmp_path, servers=S, agents=A)
    for node in SMALL_NODES:
        key_path(tmp_path, node).unlink()
    with pytest.raises(ConfigError, match=r"roster\.bin"):
        keygen(tmp_path, servers=S, agents=A)


def test_keygen_overwrites_when_asked(keys_dir: Path) -> None:
    old = load_roster(keys_dir)
    new = keygen(keys_dir, servers=S, agents=A, overwrite=True)
    assert new["agent-0"] != old["agent-0"]
    assert load_node_keys(keys_dir, "agent-0").public() == new["agent-0"]
    assert not [p for p in keys_dir.iterdir() if p.name.endswith(".tmp")]


def test_keygen_into_an_unwritable_place(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError) as exc:
        keygen(blocker / "keys", servers=S, agents=A)
    assert exc.value.key == "files.keys_dir"


def test_missing_key_file(keys_dir: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "server-3")
    assert exc.value.key == "files.keys_dir"
    assert f"no key file for server-3 at {keys_dir / 'server-3.key'}" in exc.value.reason
    assert "swarmshare keygen" in exc.value.reason


def test_missing_roster(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_roster(tmp_path)
    assert exc.value.key == "files.keys_dir"
    assert "no roster" in exc.value.reason


@pytest.mark.parametrize("bits", [0o640, 0o604, 0o610, 0o660])
def test_key_file_too_open(keys_dir: Path, bits: int) -> None:
    path = key_path(keys_dir, "server-1")
    path.chmod(bits)
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "server-1")
    assert exc.value.key == str(path)
    assert f"permissions {bits:04o} are too open" in exc.value.reason


def test_owner_only_key_file_modes_are_fine(keys_dir: Path) -> None:
    path = key_path(keys_dir, "server-1")
    path.chmod(0o400)
    assert load_node_keys(keys_dir, "server-1").node == "server-1"


@pytest.mark.parametrize("bits", [0o664, 0o646])
def test_roster_writable_by_others(keys_dir: Path, bits: int) -> None:
    path = roster_path(keys_dir)
    path.chmod(bits)
    with pytest.raises(ConfigError) as exc:
        load_roster(keys_dir)
    assert exc.value.key == str(path)
    assert "too open" in exc.value.reason


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a file away takes root")
@pytest.mark.parametrize("which", ["key", "roster", "folder"])
def test_keys_owned_by_another_user_are_refused(keys_dir: Path, which: str) -> None:
    """Its owner could replace the keys (root runs the suite here: chown works)."""
    path = {"key": key_path(keys_dir, "server-1"), "roster": roster_path(keys_dir)}.get(
        which, keys_dir
    )
    os.chown(path, 4242, 4242)
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "server-1") if which == "key" else load_roster(keys_dir)
    assert exc.value.key == str(path)
    assert "owned by uid 4242" in exc.value.reason and "chown" in exc.value.reason


@pytest.mark.parametrize("bits", [0o720, 0o702, 0o777])
def test_a_keys_folder_others_can_write_is_refused(keys_dir: Path, bits: int) -> None:
    keys_dir.chmod(bits)
    for load in (lambda: load_node_keys(keys_dir, "agent-0"), lambda: load_roster(keys_dir)):
        with pytest.raises(ConfigError) as exc:
            load()
        assert exc.value.key == str(keys_dir)
        assert f"permissions {bits:04o} are too open" in exc.value.reason


def test_a_keys_folder_others_may_read_is_fine(keys_dir: Path) -> None:
    keys_dir.chmod(0o755)
    assert load_roster(keys_dir) and load_node_keys(keys_dir, "agent-0").node == "agent-0"


@pytest.mark.parametrize(
    "content", [b"", b"not msgpack \xc1", b"\x81\xa1v\x02", b"\x00" * 64], ids=repr
)
def test_corrupt_key_file(keys_dir: Path, content: bytes) -> None:
    path = key_path(keys_dir, "agent-1")
    path.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "agent-1")
    assert exc.value.key == str(path)
    assert "corrupt key file" in exc.value.reason


def test_key_file_of_another_node(keys_dir: Path) -> None:
    shutil.copyfile(key_path(keys_dir, "agent-0"), key_path(keys_dir, "agent-1"))
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "agent-1")
    assert exc.value.key == str(key_path(keys_dir, "agent-1"))
    assert "'agent-0'" in exc.value.reason


def test_corrupt_roster(keys_dir: Path) -> None:
    path = roster_path(keys_dir)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ConfigError) as exc:
        load_roster(keys_dir)
    assert exc.value.key == str(path)
    assert "corrupt roster" in exc.value.reason


def test_key_path_that_is_a_directory(keys_dir: Path) -> None:
    path = key_path(keys_dir, "agent-0")
    path.unlink()
    path.mkdir(mode=0o700)
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, "agent-0")
    assert exc.value.key == str(path)


@pytest.mark.parametrize("node", ["../agent-0", "", "a/b", ".hidden", "x" * 65])
def test_node_names_cannot_leave_the_directory(keys_dir: Path, node: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_node_keys(keys_dir, node)
    assert exc.value.key == "node"


def test_check_roster_names_missing_nodes(keys_dir: Path) -> None:
    roster = load_roster(keys_dir)
    check_roster(roster, 3, 2)
    check_roster(roster, 3, 1)  # extra nodes are allowed
    with pytest.raises(ConfigError) as exc:
        check_roster(roster, 4, 3)
    assert exc.value.key == "files.keys_dir"
    assert "lacks server-3, agent-2" in exc.value.reason


def test_check_roster_of_a_partial_roster() -> None:
    roster = Roster(NodeKeys.generate(n).public() for n in SMALL_NODES if n != "server-1")
    with pytest.raises(ConfigError, match="lacks server-1 "):
        check_roster(roster, 3, 2)
