"""Encrypted, authenticated, replay-proof batches between nodes.

A node sends one Zenoh sample per (kind, step, round): an envelope addressed to everyone
(``recipient = -1``) whose body maps each recipient's party id to a ciphertext sealed with
the pairwise key of sender and recipient. Each ciphertext's associated data is the envelope
header with *that* recipient filled in, so it is bound to (mission, kind, step, round, sender,
recipient, seq) and cannot be moved to another recipient, step or round. An eavesdropper on
``swarmshare/**`` sees only these ciphertexts and the public header fields.

Every way a received sample can be wrong is a :class:`~protocol.errors.RemoteError`; the
:class:`Endpoint` counts it by kind and drops the sample.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, replace

import msgpack

from protocol.crypto import Channel, NodeKeys, ReplayWindow, Roster, sign_token, token_signed
from protocol.errors import (
    AuthenticationError,
    RemoteError,
    ReplayError,
    UnknownPeer,
    WireError,
    WrongType,
)
from protocol.wire import (
    BROADCAST,
    Envelope,
    Payload,
    decode_envelope,
    decode_payload,
    encode_envelope,
    encode_payload,
    envelope_headers,
)
from services.topics import decimal, node_of, party_of

MAX_RECIPIENTS = 256


@dataclass(frozen=True)
class Received:
    """A message that passed every check."""

    envelope: Envelope
    payload: Payload

    @property
    def sender(self) -> str:
        """Node name of the sender."""
        return node_of(self.envelope.sender)


class Endpoint:
    """Seal and open batches for one node.

    Parameters
    ----------
    keys:
        This node's keys.
    roster:
        Public keys of every node of the mission.
    mission:
        Mission name (bound into every key and header).
    """

    def __init__(self, keys: NodeKeys, roster: Roster, mission: str) -> None:
        self.keys = keys
        self.roster = roster
        self.mission = mission
        self.party = party_of(keys.node)
        self._channels: dict[str, Channel] = {}
        self._windows: dict[int, ReplayWindow] = {}
        # Sequence numbers start from the clock so a restarted node never reuses a nonce.
        self._seq = time.time_ns() // 1000
        self.rejected: Counter[str] = Counter()

    def _channel(self, peer: str) -> Channel:
        channel = self._channels.get(peer)
        if channel is None:
            channel = Channel(self.keys, self.roster[peer], mission=self.mission)
            self._channels[peer] = channel
        return channel

    def seal(self, kind: str, *, step: int, round: int, payloads: Mapping[str, Payload]) -> bytes:
        """One envelope carrying a ciphertext of each payload for its recipient node."""
        self._seq += 1
        base = Envelope(
            kind=kind,
            mission=self.mission,
            step=step,
            round=round,
            sender=self.party,
            recipient=BROADCAST,
            seq=self._seq,
            timestamp_ns=time.time_ns(),
            body=b"",
        )
        recipients = [party_of(node) for node in payloads]
        headers = envelope_headers(base, recipients)
        body = {
            recipient: self._channel(node).seal(header, encode_payload(payload), seq=self._seq)
            for (node, payload), recipient, header in zip(
                payloads.items(), recipients, headers, strict=True
            )
        }
        return encode_envelope(replace(base, body=msgpack.packb(body)))

    def open(self, data: bytes) -> Received | None:
        """The payload addressed to this node, or ``None`` if there is none.

        A sample that is malformed, forged, replayed or from an unknown node is counted in
        :attr:`rejected` (by reason) and ``None`` is returned.
        """
        try:
            return self._open(data)
        except RemoteError as error:
            self.rejected[_reason(error)] += 1
            return None
        except UnknownPeer:
            self.rejected["unknown_sender"] += 1
            return None

    def _open(self, data: bytes) -> Received | None:
        env = decode_envelope(data)
        if env.mission != self.mission:
            raise WrongType("mission", f"message for mission {env.mission!r}")
        if env.sender == self.party:
            return None
        sender = node_of(env.sender)
        if sender not in self.roster:
            raise AuthenticationError(f"sender {sender} is not in the roster")
        blob = _pick(env.body, self.party)
        if blob is None:
            return None
        window = self._windows.setdefault(env.sender, ReplayWindow())
        header = envelope_headers(env, (self.party,))[0]
        plaintext = window.accept(
            env.seq, lambda: self._channel(sender).open(header, blob, seq=env.seq)
        )
        return Received(env, decode_payload(plaintext))

    def token(self, prefix: str, kind: str, ms: int) -> str:
        """This node's signed liveliness token ``<prefix>/<kind>/<node>/<ms>/<signature>``:
        ``kind`` says what it announces (``live``, ``ready``, ``start``), ``ms`` when (Unix
        milliseconds)."""
        key = f"{prefix}/{kind}/{self.keys.node}/{ms}"
        return f"{key}/{sign_token(self.keys, key)}"

    def read_token(self, prefix: str, kind: str, key: str) -> tuple[str, int] | None:
        """``(node, ms)`` of a token of this ``kind`` signed by a roster member, or ``None``
        (counted in :attr:`rejected` as ``fake_token``): a token anybody on the router can
        declare, so one that does not verify never changes what a node does."""
        parts = key.split("/")
        head = prefix.split("/")
        if len(parts) == len(head) + 4 and parts[: len(head)] == head and parts[len(head)] == kind:
            node, ms, signature = parts[-3:]
            when = decimal(ms)
            pub = self.roster.get(node)
            signed = "/".join(parts[:-1])
            if when is not None and pub is not None and token_signed(pub, signed, signature):
                return node, when
        self.rejected["fake_token"] += 1
        return None


def _pick(body: bytes, party: int) -> bytes | None:
    """This party's ciphertext from a batch body."""
    try:
        batch = msgpack.unpackb(
            body, max_map_len=MAX_RECIPIENTS, max_bin_len=len(body), strict_map_key=False
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        # TypeError: an unhashable (list or map) key.
        raise WrongType("body", f"not a batch: {exc}") from None
    if not isinstance(batch, dict):
        raise WrongType("body", "not a batch map")
    blob = batch.get(party)
    if blob is not None and not isinstance(blob, bytes):
        raise WrongType(f"body.{party}", "ciphertext is not bytes")
    return blob


def _reason(error: RemoteError) -> str:
    if isinstance(error, ReplayError):
        return "replayed"
    if isinstance(error, AuthenticationError):
        return "forged"
    if isinstance(error, WireError):
        return "malformed"
    return "invalid"
