"""Node keys, pairwise AEAD channels, broadcast signatures and replay windows.

Every node (``"server-3"``, ``"agent-1"``) holds an X25519 key for confidentiality and an
Ed25519 key for broadcast signatures; the public halves of all nodes form the :class:`Roster`
that provisioning hands out. Two nodes derive a pairwise key per mission (:func:`pairwise_key`)
and exchange ChaCha20-Poly1305 ciphertexts over a :class:`Channel`; broadcasts are signed
(:func:`sign`, :func:`verify`). In both cases the canonical envelope header
(:func:`protocol.wire.envelope_header`) is authenticated with the body, binding a message to its
mission, step, round, sender, recipient, kind and sequence number. A :class:`ReplayWindow` per
sender rejects repeated and too-old sequence numbers.

Receiving, in order: decode the envelope; check that its ``sender`` is the channel's peer (the
caller maps party ids to node names); ``window.check(env.seq)``; open or verify with
``envelope_header(env)``; and only then ``window.check_and_update(env.seq)``. Updating the window
before authentication would let a forger burn sequence numbers that the real sender has yet
to use. :meth:`ReplayWindow.accept` does the last three steps in one call.

Apart from key generation (:meth:`NodeKeys.generate`, which uses the OS entropy behind
``cryptography``) nothing here reads a clock or draws randomness: nonces are derived from
sequence numbers, so choosing those well is the caller's job (see :class:`Channel`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

import msgpack
from cryptography.exceptions import InvalidSignature, InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from swarmshare.protocol.errors import (
    AuthenticationError,
    ConfigError,
    ReplayError,
    SchemeError,
    SequenceError,
    UnknownPeer,
)

KEYS_VERSION: Final = 1
"""Version of the private-key and roster files."""

KEY_BYTES: Final = 32
SIGNATURE_BYTES: Final = 64
MAX_SEQ: Final = 2**63 - 1
"""Largest sequence number; the envelope carries it as a non-negative int64."""

DEFAULT_REPLAY_WINDOW: Final = 1024

_HKDF_SALT: Final = b"swarmshare/v1"
_KEY_LABEL: Final = "swarmshare/v1 pairwise key"
_MASK_LABEL: Final = "swarmshare/v1 pairwise mask seed"
_SIGNATURE_CONTEXT: Final = b"swarmshare/v1 broadcast signature\x00"
_TOKEN_CONTEXT: Final = b"swarmshare/v1 liveliness token\x00"
_NODE_NAME_MAX: Final = 256
# Key files are small and local, but still parsed with bounded containers.
_MAX_KEY_FILE_BYTES: Final = 16 * 1024 * 1024
_MAX_ROSTER_NODES: Final = 65_536

_NONCE: Final = struct.Struct(">B3xQ")
"""Nonce layout: direction byte, three zero bytes, 64-bit big-endian sequence number."""

_R = TypeVar("_R")


# --- parsing helpers for key files (a bad file is a local problem: ConfigError) -----------------


def _check_node(name: object, where: str) -> str:
    if type(name) is not str or not 1 <= len(name) <= _NODE_NAME_MAX:
        raise ConfigError(where, f"node name must be 1 to {_NODE_NAME_MAX} characters of text")
    return name


def _check_key_bytes(value: object, where: str) -> bytes:
    if type(value) is not bytes or len(value) != KEY_BYTES:
        raise ConfigError(where, f"expected {KEY_BYTES} raw key bytes")
    return value


def _unpack_map(data: bytes, where: str, keys: frozenset[str]) -> Mapping[Any, Any]:
    if not isinstance(data, bytes | bytearray) or len(data) > _MAX_KEY_FILE_BYTES:
        raise ConfigError(where, f"expected at most {_MAX_KEY_FILE_BYTES} bytes")
    try:
        obj: object = msgpack.unpackb(
            data,
            raw=False,
            max_str_len=4 * _NODE_NAME_MAX,
            max_bin_len=KEY_BYTES,
            max_array_len=_MAX_ROSTER_NODES,
            max_map_len=8,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise ConfigError(where, f"not a valid msgpack file: {exc}") from exc
    if not isinstance(obj, dict) or obj.get("v") != KEYS_VERSION or type(obj["v"]) is not int:
        raise ConfigError(where, f"expected a map with version v={KEYS_VERSION}")
    if set(obj) != keys:
        raise ConfigError(
            where, f"expected exactly the fields {sorted(keys)}, got {sorted(map(repr, obj))}"
        )
    return obj


# --- keys ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PublicKeys:
    """The public keys of one node, as listed in the roster.

    Attributes
    ----------
    node:
        Node name (``"server-3"``).
    x25519:
        Raw 32-byte X25519 public key (key agreement).
    ed25519:
        Raw 32-byte Ed25519 public key (broadcast signatures).

    Raises
    ------
    ConfigError
        If the name is not 1–256 characters or a key is not 32 bytes.
    """

    node: str
    x25519: bytes
    ed25519: bytes

    def __post_init__(self) -> None:
        node = _check_node(self.node, "roster.node")
        _check_key_bytes(self.x25519, f"roster.{node}.x25519")
        _check_key_bytes(self.ed25519, f"roster.{node}.ed25519")


@dataclass(frozen=True, eq=False)
class NodeKeys:
    """The private keys of this node.

    Equality is identity, and the keys are left out of ``repr`` so they do not end up in logs.

    Attributes
    ----------
    node:
        Node name (``"agent-1"``).
    x25519:
        X25519 private key (key agreement).
    ed25519:
        Ed25519 private key (broadcast signatures).
    """

    node: str
    x25519: X25519PrivateKey = field(repr=False)
    ed25519: Ed25519PrivateKey = field(repr=False)

    def __post_init__(self) -> None:
        _check_node(self.node, "node_keys.node")

    @classmethod
    def generate(cls, node: str) -> NodeKeys:
        """Generate fresh keys from the operating system's entropy.

        Parameters
        ----------
        node:
            Node name.

        Returns
        -------
        NodeKeys
            New keys.
        """
        return cls(node, X25519PrivateKey.generate(), Ed25519PrivateKey.generate())

    def to_private_bytes(self) -> bytes:
        """Serialise the private keys for a key file (keep it secret).

        Returns
        -------
        bytes
            The msgpack map ``{"v": 1, "node": name, "x25519": 32 bytes, "ed25519": 32 bytes}``.
        """
        data: bytes = msgpack.packb(
            {
                "v": KEYS_VERSION,
                "node": self.node,
                "x25519": self.x25519.private_bytes_raw(),
                "ed25519": self.ed25519.private_bytes_raw(),
            },
            use_bin_type=True,
        )
        return data

    @classmethod
    def from_private_bytes(cls, node: str, data: bytes) -> NodeKeys:
        """Load private keys written by :meth:`to_private_bytes`.

        Parameters
        ----------
        node:
            The node these keys must belong to; a file for another node is refused, so a
            misplaced key file cannot make one node impersonate another.
        data:
            The file's bytes.

        Returns
        -------
        NodeKeys
            The keys.

        Raises
        ------
        ConfigError
            If the file is malformed, of another version, or for another node.
        """
        obj = _unpack_map(data, "node_keys", frozenset({"v", "node", "x25519", "ed25519"}))
        if obj["node"] != node:
            raise ConfigError("node_keys.node", f"file holds keys of {obj['node']!r}, not {node!r}")
        x_raw = _check_key_bytes(obj["x25519"], "node_keys.x25519")
        ed_raw = _check_key_bytes(obj["ed25519"], "node_keys.ed25519")
        return cls(
            node,
            X25519PrivateKey.from_private_bytes(x_raw),
            Ed25519PrivateKey.from_private_bytes(ed_raw),
        )

    def public(self) -> PublicKeys:
        """The public halves, for the roster.

        Returns
        -------
        PublicKeys
            This node's public keys.
        """
        return PublicKeys(
            self.node,
            self.x25519.public_key().public_bytes_raw(),
            self.ed25519.public_key().public_bytes_raw(),
        )


class Roster(Mapping[str, PublicKeys]):
    """The public keys of every node in a deployment, by node name.

    ``roster[name]`` raises :class:`~protocol.errors.UnknownPeer` (a ``KeyError``) for a name
    that is not listed.

    Parameters
    ----------
    peers:
        The nodes' public keys.

    Raises
    ------
    ConfigError
        If a name appears twice or an entry is not :class:`PublicKeys`.
    """

    def __init__(self, peers: Iterable[PublicKeys]) -> None:
        entries: dict[str, PublicKeys] = {}
        for pub in peers:
            if not isinstance(pub, PublicKeys):
                raise ConfigError("roster", f"expected PublicKeys, got {type(pub).__name__}")
            if pub.node in entries:
                raise ConfigError(f"roster.{pub.node}", "node name listed twice")
            entries[pub.node] = pub
        self._entries = entries

    def __getitem__(self, node: str) -> PublicKeys:
        try:
            return self._entries[node]
        except KeyError:
            raise UnknownPeer(node) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Roster({sorted(self._entries)})"

    def to_bytes(self) -> bytes:
        """Serialise the roster (public data).

        Returns
        -------
        bytes
            The msgpack map ``{"v": 1, "nodes": [{"node", "x25519", "ed25519"}, ...]}``, nodes
            sorted by name. A list rather than a map, so that a duplicate name in a file is
            seen instead of silently overwritten by the parser.
        """
        nodes = [
            {"node": pub.node, "x25519": pub.x25519, "ed25519": pub.ed25519}
            for _, pub in sorted(self._entries.items())
        ]
        data: bytes = msgpack.packb({"v": KEYS_VERSION, "nodes": nodes}, use_bin_type=True)
        return data

    @classmethod
    def from_bytes(cls, data: bytes) -> Roster:
        """Load a roster written by :meth:`to_bytes`.

        Parameters
        ----------
        data:
            The file's bytes.

        Returns
        -------
        Roster
            The roster.

        Raises
        ------
        ConfigError
            If the file is malformed, of another version, has a key of the wrong length, or
            lists a name twice.
        """
        obj = _unpack_map(data, "roster", frozenset({"v", "nodes"}))
        nodes = obj["nodes"]
        if not isinstance(nodes, list):
            raise ConfigError("roster.nodes", "expected a list")
        return cls(_public_keys_from(entry, index) for index, entry in enumerate(nodes))


def _public_keys_from(entry: object, index: int) -> PublicKeys:
    if not isinstance(entry, dict) or set(entry) != {"node", "x25519", "ed25519"}:
        raise ConfigError(f"roster.nodes[{index}]", "expected a map {node, x25519, ed25519}")
    return PublicKeys(entry["node"], entry["x25519"], entry["ed25519"])


# --- pairwise keys and channels -----------------------------------------------------------------


def _check_mission(mission: object) -> str:
    if type(mission) is not str or not mission:
        raise ConfigError("mission", "mission name must be non-empty text")
    return mission


def pairwise_key(mine: NodeKeys, peer: PublicKeys, *, mission: str) -> bytes:
    """Derive the symmetric key that this node shares with a peer for one mission.

    X25519 gives a shared secret; HKDF-SHA256 (RFC 5869) turns it into 32 key bytes with salt
    ``b"swarmshare/v1"`` and an info string that binds the mission, the two node names and the
    two X25519 public keys, each pair in sorted name order so both sides derive the same key.
    Binding the mission keeps ciphertexts of one mission useless in another.

    Parameters
    ----------
    mine:
        This node's private keys.
    peer:
        The peer's public keys.
    mission:
        Mission name.

    Returns
    -------
    bytes
        32-byte ChaCha20-Poly1305 key.

    Raises
    ------
    SchemeError
        If ``peer`` is this node: a channel needs two distinct nodes.
    ConfigError
        If the mission name is empty, or the peer's X25519 key is a small-order point (the
        shared secret would be all zeros).
    """
    return _agreed_key(mine, peer, mission=mission, label=_KEY_LABEL, extra=())


def mask_seed(mine: NodeKeys, peer: PublicKeys, *, mission: str, context: bytes) -> bytes:
    """A secret that only this node and ``peer`` can compute, for one ``context``.

    It seeds a mask stream that the two nodes add with opposite signs, so the masks cancel in a
    sum that a third party receives (share recovery, :mod:`protocol.recovery`). Derived like
    :func:`pairwise_key` but under its own HKDF label and with ``context`` in the info string,
    so it is independent of the channel key and of every other context.

    Parameters
    ----------
    mine:
        This node's private keys.
    peer:
        The peer's public keys.
    mission:
        Mission name.
    context:
        What the mask is for (e.g. the requester, nonce and helper set of one recovery).

    Returns
    -------
    bytes
        32 secret bytes (a ChaCha20 key).

    Raises
    ------
    SchemeError, ConfigError
        As :func:`pairwise_key`.
    """
    return _agreed_key(mine, peer, mission=mission, label=_MASK_LABEL, extra=(context,))


def _agreed_key(
    mine: NodeKeys, peer: PublicKeys, *, mission: str, label: str, extra: tuple[bytes, ...]
) -> bytes:
    """HKDF-SHA256 of the X25519 secret of two nodes, bound to ``label``, the mission, both
    names and both public keys (sorted by name), and ``extra``."""
    mission = _check_mission(mission)
    if mine.node == peer.node:
        raise SchemeError(f"no pairwise key of {mine.node!r} with itself")
    try:
        secret = mine.x25519.exchange(X25519PublicKey.from_public_bytes(peer.x25519))
    except ValueError as exc:
        raise ConfigError(f"roster.{peer.node}.x25519", "unusable (small-order) key") from exc
    sides = sorted([(mine.node, mine.public().x25519), (peer.node, peer.x25519)])
    # msgpack's length prefixes keep the fields unambiguous, unlike plain concatenation.
    info: bytes = msgpack.packb(
        [label, mission, sides[0][0], sides[1][0], sides[0][1], sides[1][1], *extra],
        use_bin_type=True,
    )
    hkdf = HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=_HKDF_SALT, info=info)
    return hkdf.derive(secret)


class Channel:
    """Authenticated encryption between this node and one peer, for one mission.

    ChaCha20-Poly1305 (RFC 8439) under :func:`pairwise_key`, with the envelope header as
    associated data: changing any of kind, mission, step, round, sender, recipient, their
    sessions, seq or timestamp makes :meth:`open` fail.

    Nonces are never stored or sent; each is derived from the sending direction and the sequence
    number: ``direction byte || 3 zero bytes || seq (64-bit big-endian)``. The direction byte is
    0 when the node whose name sorts first is sending and 1 otherwise, so the two directions
    under the one shared key never collide. Within a direction a nonce repeats only if the
    sender reuses a sequence number, and ChaCha20-Poly1305 with a repeated nonce leaks the XOR
    of plaintexts and allows forgeries. Hence:

    - :meth:`seal` refuses a sequence number that is not greater than the last one sealed on
      this channel (:class:`~protocol.errors.SequenceError`). To resend, send the same bytes
      again; do not re-seal.
    - Across restarts that guard is gone, so a sender must never restart its sequence numbers
      for the same mission and peer: start them from a clock value (``time.time_ns()`` at
      start-up leaves room for about 290 years) or from a persisted counter. Choosing ``seq`` is
      the caller's responsibility; this class reads no clock.

    Parameters
    ----------
    mine:
        This node's private keys.
    peer:
        The peer's public keys.
    mission:
        Mission name.

    Raises
    ------
    SchemeError, ConfigError
        As :func:`pairwise_key`.
    """

    def __init__(self, mine: NodeKeys, peer: PublicKeys, *, mission: str) -> None:
        self._aead = ChaCha20Poly1305(pairwise_key(mine, peer, mission=mission))
        self.node: Final = mine.node
        self.peer: Final = peer.node
        self.mission: Final = mission
        self._send_direction: Final = 0 if mine.node < peer.node else 1
        self._receive_direction: Final = 1 - self._send_direction
        self._last_sealed = -1

    def __repr__(self) -> str:
        return f"Channel({self.node!r} <-> {self.peer!r}, mission={self.mission!r})"

    def seal(self, header: bytes, plaintext: bytes, *, seq: int) -> bytes:
        """Encrypt and authenticate a message to the peer.

        Parameters
        ----------
        header:
            :func:`~protocol.wire.envelope_header` of the envelope that will carry the result.
        plaintext:
            The encoded payload.
        seq:
            The envelope's sequence number; must exceed every one sealed before on this
            channel.

        Returns
        -------
        bytes
            Ciphertext followed by the 16-byte tag, for the envelope's body.

        Raises
        ------
        SequenceError
            If ``seq`` is not an integer in [0, 2**63) greater than the last one sealed.
        """
        if type(seq) is not int or not self._last_sealed < seq <= MAX_SEQ:
            raise SequenceError(peer=self.peer, seq=seq, last=self._last_sealed)
        self._last_sealed = seq
        return self._aead.encrypt(_NONCE.pack(self._send_direction, seq), plaintext, header)

    def open(self, header: bytes, blob: bytes, *, seq: int) -> bytes:
        """Authenticate and decrypt a message from the peer.

        Call :meth:`ReplayWindow.check` before and :meth:`ReplayWindow.check_and_update` after
        (or use :meth:`ReplayWindow.accept`); this method keeps no replay state.

        Parameters
        ----------
        header:
            :func:`~protocol.wire.envelope_header` of the received envelope.
        blob:
            The envelope's body.
        seq:
            The envelope's sequence number.

        Returns
        -------
        bytes
            The plaintext.

        Raises
        ------
        AuthenticationError
            If the tag does not verify: wrong key, tampered body, or a header that differs from
            the sender's.
        """
        if type(seq) is not int or not 0 <= seq <= MAX_SEQ:
            raise AuthenticationError(f"message from {self.peer}: invalid sequence number {seq!r}")
        try:
            return self._aead.decrypt(_NONCE.pack(self._receive_direction, seq), blob, header)
        except InvalidTag:
            raise AuthenticationError(
                f"message from {self.peer} (seq {seq}) failed authentication"
            ) from None


# --- broadcast signatures -----------------------------------------------------------------------


def _signed_bytes(header: bytes, payload: bytes) -> bytes:
    # The context string keeps these signatures from being valid for any other use of the key;
    # the length prefix keeps (header, payload) splits unambiguous.
    return _SIGNATURE_CONTEXT + struct.pack(">Q", len(header)) + header + payload


def sign(keys: NodeKeys, header: bytes, payload: bytes) -> bytes:
    """Sign a broadcast with this node's Ed25519 key (RFC 8032).

    Parameters
    ----------
    keys:
        This node's private keys.
    header:
        :func:`~protocol.wire.envelope_header` of the envelope that will carry the result.
    payload:
        The encoded payload (sent in the clear: broadcasts are authenticated, not secret).

    Returns
    -------
    bytes
        ``payload || signature`` (64 bytes), for the envelope's body.
    """
    return payload + keys.ed25519.sign(_signed_bytes(header, payload))


def verify(pub: PublicKeys, header: bytes, blob: bytes) -> bytes:
    """Check a signed broadcast and return its payload.

    Parameters
    ----------
    pub:
        The claimed sender's public keys.
    header:
        :func:`~protocol.wire.envelope_header` of the received envelope.
    blob:
        The envelope's body, as made by :func:`sign`.

    Returns
    -------
    bytes
        The payload.

    Raises
    ------
    AuthenticationError
        If the blob is too short or the signature does not verify for this key and header.
    """
    if len(blob) < SIGNATURE_BYTES:
        raise AuthenticationError(f"broadcast from {pub.node}: shorter than a signature")
    payload, signature = blob[:-SIGNATURE_BYTES], blob[-SIGNATURE_BYTES:]
    try:
        key = Ed25519PublicKey.from_public_bytes(pub.ed25519)
        key.verify(signature, _signed_bytes(header, payload))
    except (InvalidSignature, ValueError):
        raise AuthenticationError(f"broadcast from {pub.node}: bad signature") from None
    return payload


def sign_token(keys: NodeKeys, key_expr: str) -> str:
    """This node's Ed25519 signature of a liveliness token's key expression, as lowercase
    hex (128 characters, valid in a key expression): the token's last chunk."""
    return keys.ed25519.sign(_TOKEN_CONTEXT + key_expr.encode()).hex()


def token_signed(pub: PublicKeys, key_expr: str, signature: str) -> bool:
    """Whether ``signature`` (:func:`sign_token`'s hex) is ``pub``'s for ``key_expr``."""
    if len(signature) != 2 * SIGNATURE_BYTES:
        return False
    try:
        raw = bytes.fromhex(signature)
        Ed25519PublicKey.from_public_bytes(pub.ed25519).verify(
            raw, _TOKEN_CONTEXT + key_expr.encode()
        )
    except (InvalidSignature, ValueError):
        return False
    return True


# --- replay protection --------------------------------------------------------------------------


class ReplayWindow:
    """Sliding replay window over one sender's sequence numbers (as IPsec, RFC 4303 §3.4.3).

    Remembers the highest sequence number accepted and a bitmap of which of the ``size`` numbers
    at and below it were seen: a number above the highest is new, one within the window is new
    if its bit is clear, and one below the window is refused as too old. Memory is ``size``
    bits whatever the sequence numbers are.

    Only record a number after the message authenticated (:meth:`check` first,
    :meth:`check_and_update` after, or :meth:`accept` for both); otherwise a forged message
    could block the real one. A fresh window accepts anything, so a restarted receiver relies
    on the envelope's step and timestamp to drop stale traffic.

    Parameters
    ----------
    size:
        Window length W in sequence numbers.

    Raises
    ------
    ConfigError
        If ``size`` is not a positive integer.
    """

    def __init__(self, size: int = DEFAULT_REPLAY_WINDOW) -> None:
        if type(size) is not int or size < 1:
            raise ConfigError("replay_window", f"must be a positive integer, not {size!r}")
        self._size: Final = size
        self._mask: Final = (1 << size) - 1
        self._highest = -1
        # Bit i set: sequence number highest - i was accepted.
        self._seen = 0

    @property
    def size(self) -> int:
        """Window length W."""
        return self._size

    @property
    def highest(self) -> int | None:
        """Highest sequence number accepted so far, or ``None``."""
        return self._highest if self._highest >= 0 else None

    def check(self, seq: int) -> None:
        """Refuse ``seq`` if it was seen or is too old; record nothing.

        Parameters
        ----------
        seq:
            Sequence number of a received envelope.

        Raises
        ------
        ReplayError
            If ``seq`` is not a non-negative integer, was accepted before, or is ``size`` or more
            below the highest accepted.
        """
        if type(seq) is not int or seq < 0:
            raise ReplayError(f"sequence number {seq!r} is not a non-negative integer")
        if seq > self._highest:
            return
        behind = self._highest - seq
        if behind >= self._size:
            raise ReplayError(
                f"sequence number {seq} is older than the replay window "
                f"({self._size} below {self._highest})"
            )
        if self._seen >> behind & 1:
            raise ReplayError(f"sequence number {seq} was already accepted")

    def check_and_update(self, seq: int) -> None:
        """Check ``seq`` again and record it; call only after the message authenticated.

        Parameters
        ----------
        seq:
            Sequence number of an authenticated envelope.

        Raises
        ------
        ReplayError
            As :meth:`check`; nothing is recorded then.
        """
        self.check(seq)
        if seq <= self._highest:
            self._seen |= 1 << (self._highest - seq)
            return
        shift = seq - self._highest
        # A jump of the whole window forgets everything; shifting by it would also allocate
        # an integer as large as the jump.
        self._seen = 1 if shift >= self._size else ((self._seen << shift) | 1) & self._mask
        self._highest = seq

    def accept(self, seq: int, authenticate: Callable[[], _R]) -> _R:
        """Check ``seq``, run ``authenticate``, and record ``seq`` only if it returned.

        Parameters
        ----------
        seq:
            Sequence number of a received envelope.
        authenticate:
            Opens or verifies the message, e.g.
            ``lambda: channel.open(header, env.body, seq=env.seq)``; it raises on failure.

        Returns
        -------
        object
            What ``authenticate`` returned.

        Raises
        ------
        ReplayError
            If ``seq`` is a replay or too old; ``authenticate`` is not called then.
        AuthenticationError
            Or whatever else ``authenticate`` raises; ``seq`` is not recorded then.
        """
        self.check(seq)
        result = authenticate()
        self.check_and_update(seq)
        return result
