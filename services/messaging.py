"""Encrypted, authenticated, replay-proof batches between nodes.

A node sends one Zenoh sample per (kind, step, round): an envelope addressed to everyone
(``recipient = -1``) whose body maps each recipient's party id to a ciphertext sealed with
the pairwise key of sender and recipient. Each ciphertext's associated data is the envelope
header with *that* recipient filled in, so it is bound to (mission, kind, step, round, sender,
recipient, seq) and cannot be moved to another recipient, step or round. An eavesdropper on
``swarmshare/**`` sees only these ciphertexts and the public header fields.

Every way a received sample can be wrong is a :class:`~protocol.errors.RemoteError`; the
:class:`Endpoint` counts it by kind and drops the sample.

Freshness. The pairwise keys are the same in every run of a mission (they come from the
nodes' static keys), so two things keep one run's ciphertexts out of another:

- *Nonces never repeat.* A sender's sequence numbers (the nonces) start at its clock in
  microseconds, and at least past every number it ever used: the endpoint keeps a high-water
  mark in a file, reserved :data:`SEQ_RESERVE` numbers ahead before any is used, so a clock
  that steps back across a restart (no RTC, an NTP step) cannot make it reuse one.
- *Old messages are refused.* An envelope dated before its recipient started, less
  :data:`CLOCK_SKEW_S`, is from an earlier run (``rejected_stale``); one dated further ahead
  of the recipient's clock than that, from nowhere sensible (``rejected_future``). The date
  is in the authenticated header.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import msgpack

from protocol.crypto import Channel, NodeKeys, ReplayWindow, Roster, sign_token, token_signed
from protocol.errors import (
    AuthenticationError,
    ConfigError,
    FutureMessage,
    RemoteError,
    ReplayError,
    StaleMessage,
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
#: How far apart the clocks of a mission's nodes may be (a token or an envelope dated further
#: ahead is refused; an envelope dated this much before its recipient started, too).
CLOCK_SKEW_S = 120.0
#: Sequence numbers reserved in the high-water file at a time (one write per this many sent).
SEQ_RESERVE = 1 << 20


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
    seq_file:
        Where this node keeps its sequence numbers' high-water mark across restarts (module
        docstring); ``None`` keeps none (a node whose keys are new, as in tests).
    clock:
        Unix time in nanoseconds.

    Raises
    ------
    ConfigError
        Keyed ``files.out_dir`` if the high-water file cannot be read as one, or written.
    """

    def __init__(
        self,
        keys: NodeKeys,
        roster: Roster,
        mission: str,
        *,
        seq_file: Path | None = None,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.keys = keys
        self.roster = roster
        self.mission = mission
        self.party = party_of(keys.node)
        self.clock = clock
        self.started_ns = clock()
        self._channels: dict[str, Channel] = {}
        self._windows: dict[int, ReplayWindow] = {}
        self._seq_file = seq_file
        self._seq = self.started_ns // 1000
        self._reserved = 0
        if seq_file is not None:
            self._seq = max(self._seq, _read_high_water(seq_file))
            self._reserve()
        self.rejected: Counter[str] = Counter()

    def _reserve(self) -> None:
        """Persist a high-water mark past the next :data:`SEQ_RESERVE` numbers."""
        assert self._seq_file is not None
        mark = self._seq + SEQ_RESERVE
        _write_high_water(self._seq_file, mark)
        self._reserved = mark

    def _channel(self, peer: str) -> Channel:
        channel = self._channels.get(peer)
        if channel is None:
            channel = Channel(self.keys, self.roster[peer], mission=self.mission)
            self._channels[peer] = channel
        return channel

    def seal(self, kind: str, *, step: int, round: int, payloads: Mapping[str, Payload]) -> bytes:
        """One envelope carrying a ciphertext of each payload for its recipient node."""
        self._seq += 1
        if self._seq_file is not None and self._seq >= self._reserved:
            self._reserve()
        base = Envelope(
            kind=kind,
            mission=self.mission,
            step=step,
            round=round,
            sender=self.party,
            recipient=BROADCAST,
            seq=self._seq,
            timestamp_ns=self.clock(),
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
        skew_ns = int(CLOCK_SKEW_S * 1e9)
        if env.timestamp_ns < self.started_ns - skew_ns:
            raise StaleMessage(f"dated {env.timestamp_ns}, before this node started")
        if env.timestamp_ns > self.clock() + skew_ns:
            raise FutureMessage(f"dated {env.timestamp_ns}, ahead of this node's clock")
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


def _read_high_water(path: Path) -> int:
    try:
        text = path.read_text()
    except FileNotFoundError:
        return 0
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError("files.out_dir", f"cannot read {path}: {error}") from None
    mark = decimal(text.strip())
    if mark is None:
        raise ConfigError(
            "files.out_dir",
            f"{path} is not a sequence high-water mark (one decimal number); a node that "
            "cannot tell which nonces it used must not send: restore it, or provision new keys",
        )
    return mark


def _write_high_water(path: Path, mark: int) -> None:
    """Write ``mark`` so that a crash leaves the old mark or the new one, on disk."""
    tmp = path.with_suffix(".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w") as f:
            f.write(f"{mark}\n")
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except OSError as error:
        raise ConfigError("files.out_dir", f"cannot write {path}: {error}") from None


def _reason(error: RemoteError) -> str:
    if isinstance(error, StaleMessage):
        return "stale"
    if isinstance(error, FutureMessage):
        return "future"
    if isinstance(error, ReplayError):
        return "replayed"
    if isinstance(error, AuthenticationError):
        return "forged"
    if isinstance(error, WireError):
        return "malformed"
    return "invalid"
