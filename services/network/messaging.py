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
nodes' static keys), so two things keep one run's ciphertexts out of another, whatever the
clocks do:

- *Nonces never repeat.* A sender's sequence numbers (the nonces) start at its clock in
  microseconds, and at least past every number it ever used: the endpoint keeps a high-water
  mark in a file, reserved :data:`SEQ_RESERVE` numbers ahead before any is used, so a clock
  that steps back across a restart (no RTC, an NTP step) cannot make it reuse one.
- *Sessions.* Each start of a node is a new session, numbered by its first sequence number
  (so a later start has a greater one). A sender seals each ciphertext for the session it
  knows its recipient to be in (learned from the recipient's signed tokens and messages), and
  the recipient opens only those sealed for its current one (others: ``rejected_stale``): a
  message recorded before the recipient started, in this run or any earlier one, can never be
  opened again. Messages from a sender's earlier session, once a later one is known, are
  refused too. Within a session the replay window refuses repeats.

A node *confirms* a peer's session when it opens a message from it sealed for its own current
one: the peer knew this session, so it is up now, not a recording. Tokens (``live``,
``ready``, ``start``) are signed but can be copied and replayed by anyone on the router, so a
node acts on one only once its session is confirmed (:meth:`Endpoint.current`); the nodes
greet the peers they have not confirmed (:mod:`services.nodes.node`).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import msgpack

from swarmshare.protocol.crypto import (
    Channel,
    NodeKeys,
    ReplayWindow,
    Roster,
    sign_token,
    token_signed,
)
from swarmshare.protocol.errors import (
    AuthenticationError,
    ConfigError,
    RemoteError,
    ReplayError,
    StaleMessage,
    UnknownPeer,
    WireError,
    WrongType,
)
from swarmshare.protocol.parties import node_of, party_of
from swarmshare.protocol.wire import (
    BROADCAST,
    Envelope,
    Payload,
    decimal,
    decode_envelope,
    decode_payload,
    encode_envelope,
    encode_payload,
    envelope_headers,
)

MAX_RECIPIENTS = 256
#: How far apart the clocks of a mission's nodes may be (a token dated further ahead is
#: refused).
CLOCK_SKEW_S = 120.0
#: Sequence numbers reserved in the high-water file at a time (one write per this many sent).
SEQ_RESERVE = 1 << 20


@dataclass(frozen=True)
class Token:
    """A signed liveliness token: ``node`` announces ``kind`` at ``ms`` (Unix milliseconds)
    in its session ``session``."""

    node: str
    ms: int
    session: int


class Tokens:
    """Each node's newest genuine token of one ``kind``, as one endpoint reads them.

    Only the current ones count (:meth:`Endpoint.current`): a replayed or copied token of a
    node that is not up in that session counts for nothing.

    Parameters
    ----------
    endpoint:
        The reading node's endpoint.
    kind:
        The token kind (``live``, ``ready``, ``start``).
    accept:
        Which nodes' tokens to keep (by node name).
    keep:
        Keep a token after it goes (a ready node stays ready).
    """

    def __init__(
        self, endpoint: Endpoint, kind: str, accept: Callable[[str], bool], *, keep: bool = False
    ) -> None:
        self.endpoint = endpoint
        self.kind = kind
        self.accept = accept
        self.keep = keep
        self.held: dict[str, Token] = {}

    def update(self, token: Token | None, alive: bool) -> None:
        """A genuine token of this kind appeared (``alive``) or went; ``None``: not one."""
        if token is None or not self.accept(token.node):
            return
        held = self.held.get(token.node)
        if alive and (held is None or held.session <= token.session):
            self.held[token.node] = token
        elif not alive and not self.keep and held == token:
            del self.held[token.node]

    def current(self) -> dict[str, Token]:
        """The tokens that count, by node name."""
        return {name: t for name, t in self.held.items() if self.endpoint.current(t)}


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
        self._channels: dict[str, Channel] = {}
        self._windows: dict[int, ReplayWindow] = {}
        self._seq_file = seq_file
        self._seq = clock() // 1000
        self._reserved = 0
        if seq_file is not None:
            self._seq = max(self._seq, _read_high_water(seq_file))
            self._reserve()
        #: This start's session: every sequence number it uses is greater.
        self.session = self._seq
        #: Each peer's newest session known (from signed tokens and opened messages).
        self.sessions: dict[str, int] = {}
        #: Each peer's session confirmed by a message sealed for this node's session.
        self.confirmed: dict[str, int] = {}
        self.rejected: Counter[str] = Counter()
        #: The first sample refused for each reason, and why (what the node logs).
        self.first_rejected: dict[str, str] = {}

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
        """One envelope carrying a ciphertext of each payload for its recipient node, in the
        session this node knows it to be in; a recipient whose session is not known yet
        could open nothing, and is left out."""
        self._seq += 1
        if self._seq_file is not None and self._seq >= self._reserved:
            self._reserve()
        base = Envelope(
            kind=kind,
            mission=self.mission,
            step=step,
            round=round,
            sender=self.party,
            session=self.session,
            recipient=BROADCAST,
            recipient_session=0,
            seq=self._seq,
            timestamp_ns=self.clock(),
            body=b"",
        )
        known = {node: p for node, p in payloads.items() if node in self.sessions}
        recipients = [(party_of(node), self.sessions[node]) for node in known]
        headers = envelope_headers(base, recipients)
        body = {
            recipient: [
                session,
                self._channel(node).seal(header, encode_payload(payload), seq=self._seq),
            ]
            for (node, payload), (recipient, session), header in zip(
                known.items(), recipients, headers, strict=True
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
            self._reject(_reason(error), str(error))
            return None
        except UnknownPeer as error:
            self._reject("unknown_sender", str(error))
            return None

    def _reject(self, reason: str, why: str) -> None:
        self.rejected[reason] += 1
        self.first_rejected.setdefault(reason, why)

    def _open(self, data: bytes) -> Received | None:
        env = decode_envelope(data)
        if env.mission != self.mission:
            raise WrongType("mission", f"message for mission {env.mission!r}")
        if env.sender == self.party:
            return None
        sender = node_of(env.sender)
        if sender not in self.roster:
            raise AuthenticationError(f"sender {sender} is not in the roster")
        entry = _pick(env.body, self.party)
        if entry is None:
            return None
        session, blob = entry
        if session != self.session:
            raise StaleMessage(f"sealed for session {session}, not this one ({self.session})")
        known = self.sessions.get(sender, 0)
        if env.session < known:
            raise StaleMessage(f"from {sender}'s session {env.session}, before its {known}")
        window = self._windows.setdefault(env.sender, ReplayWindow())
        header = envelope_headers(env, ((self.party, self.session),))[0]
        plaintext = window.accept(
            env.seq, lambda: self._channel(sender).open(header, blob, seq=env.seq)
        )
        received = Received(env, decode_payload(plaintext))
        self.sessions[sender] = self.confirmed[sender] = env.session
        return received

    def learn(self, peer: str, session: int) -> bool:
        """Note that ``peer`` is in ``session`` (it signed a token there); whether that is
        newer than what was known."""
        if peer == self.keys.node or session <= self.sessions.get(peer, 0):
            return False
        self.sessions[peer] = session
        return True

    def current(self, token: Token) -> bool:
        """Whether ``token`` is from its node's newest session, and that session is
        confirmed: the node is up now and declared it (a copy or a replay of an old one is
        not). This node's own token: whether it is from this session."""
        if token.node == self.keys.node:
            return token.session == self.session
        newest = self.sessions.get(token.node)
        return token.session == newest and self.confirmed.get(token.node) == newest

    def unconfirmed(self) -> list[str]:
        """Peers whose newest known session has not sealed a message for this one."""
        return [
            peer for peer, session in self.sessions.items() if self.confirmed.get(peer) != session
        ]

    def token(self, prefix: str, kind: str, ms: int) -> str:
        """This node's signed liveliness token
        ``<prefix>/<kind>/<node>/<ms>/<session>/<signature>``: ``kind`` says what it
        announces (``live``, ``ready``, ``start``), ``ms`` when (Unix milliseconds)."""
        key = f"{prefix}/{kind}/{self.keys.node}/{ms}/{self.session}"
        return f"{key}/{sign_token(self.keys, key)}"

    def read_token(self, prefix: str, kind: str, key: str) -> Token | None:
        """A token of this ``kind`` signed by a roster member, or ``None`` (counted in
        :attr:`rejected` as ``fake_token``): a token anybody on the router can declare, so
        one that does not verify never changes what a node does. One from a session older
        than its node's newest known is a replay (``old_token``). Its session is learned
        (:meth:`learn`); act on it only if :meth:`current`."""
        parts = key.split("/")
        head = prefix.split("/")
        if len(parts) == len(head) + 5 and parts[: len(head)] == head and parts[len(head)] == kind:
            node, ms, session, signature = parts[-4:]
            when, number = decimal(ms), decimal(session)
            pub = self.roster.get(node)
            signed = "/".join(parts[:-1])
            if (
                when is not None
                and number is not None
                and pub is not None
                and token_signed(pub, signed, signature)
            ):
                if number < self.sessions.get(node, 0):
                    self.rejected["old_token"] += 1  # a replay: its node has started since
                    return None
                self.learn(node, number)
                return Token(node, when, number)
        self.rejected["fake_token"] += 1
        return None


def _pick(body: bytes, party: int) -> tuple[int, bytes] | None:
    """This party's ``(session, ciphertext)`` from a batch body."""
    try:
        batch = msgpack.unpackb(
            body, max_map_len=MAX_RECIPIENTS, max_bin_len=len(body), strict_map_key=False
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        # TypeError: an unhashable (list or map) key.
        raise WrongType("body", f"not a batch: {exc}") from None
    if not isinstance(batch, dict):
        raise WrongType("body", "not a batch map")
    entry = batch.get(party)
    if entry is None:
        return None
    if not (
        isinstance(entry, list)
        and len(entry) == 2
        and type(entry[0]) is int
        and isinstance(entry[1], bytes)
    ):
        raise WrongType(f"body.{party}", "not a [session, ciphertext] pair")
    return entry[0], entry[1]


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
    if isinstance(error, ReplayError):
        return "replayed"
    if isinstance(error, AuthenticationError):
        return "forged"
    if isinstance(error, WireError):
        return "malformed"
    return "invalid"
