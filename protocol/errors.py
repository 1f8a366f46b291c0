"""The exception tree of swarmshare.

Two branches, after h11's Local/RemoteProtocolError: :class:`LocalError` is something this
process did wrong (bad configuration, misuse of an API, an unmet precondition), and
:class:`RemoteError` is something a peer sent wrong (a malformed, forged or replayed message, an
inconsistent share). Long-running processes catch :class:`RemoteError`, count it and drop the
message; a :class:`LocalError` is a bug or a configuration problem and is reported to the user.
"""

from __future__ import annotations


class SwarmshareError(Exception):
    """Root of every error raised by swarmshare."""


class LocalError(SwarmshareError):
    """This process did something wrong: configuration, API misuse, unmet precondition."""


class RemoteError(SwarmshareError):
    """A peer sent something wrong; the message is dropped and counted."""


class ConfigError(LocalError):
    """A configuration value is missing, of the wrong type or out of range.

    Attributes
    ----------
    key:
        Dotted path of the offending key (``"sharing.threshold"``), or the file name.
    reason:
        What is wrong and what is allowed.
    """

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


class SchemeError(LocalError):
    """A sharing scheme or protocol parameter is unusable (points, degree, shapes)."""


class EncodeError(LocalError):
    """This process tried to encode a message that a peer would reject.

    Raised by the ``encode_*`` functions of :mod:`protocol.wire` for the same checks that decoding
    makes (types, ranges, shapes, finiteness, sizes), so a bad message fails where it is built.

    Attributes
    ----------
    field:
        Dotted path of the offending field (``"arrays.x.data"``), or ``"<message>"``.
    reason:
        What is wrong.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"cannot encode {field}: {reason}")
        self.field = field
        self.reason = reason


class UnknownPeer(LocalError, KeyError):
    """No public keys are known for a node name.

    Also a :class:`KeyError`, so that a roster keeps the :class:`~collections.abc.Mapping`
    contract (``in``, ``get``) while ``roster[name]`` names the missing node clearly.

    Attributes
    ----------
    node:
        The node name that is not in the roster.
    """

    def __init__(self, node: str) -> None:
        super().__init__(f"unknown peer {node!r}: not in the roster")
        self.node = node

    def __str__(self) -> str:
        # KeyError.__str__ would repr() the message and wrap it in quotes.
        return str(self.args[0])


class SequenceError(LocalError):
    """A sending sequence number was reused, went backwards or is out of range.

    Sealing twice with one sequence number on one channel would reuse an AEAD nonce, which breaks
    ChaCha20-Poly1305; the channel refuses instead.

    Attributes
    ----------
    peer:
        Node name of the channel's peer.
    seq:
        The refused sequence number.
    last:
        The last sequence number sealed on that channel (``-1`` if none).
    """

    def __init__(self, *, peer: str, seq: int, last: int) -> None:
        super().__init__(
            f"channel to {peer}: sequence number {seq} refused (last sealed {last}); sequence "
            f"numbers must be integers in [0, 2**63) that strictly increase"
        )
        self.peer = peer
        self.seq = seq
        self.last = last


class QuorumLost(LocalError):
    """Too few parties answered a round: before its deadline, or while too few were up for
    it to reach its quorum.

    Attributes
    ----------
    step, round:
        Where it happened.
    missing:
        Party ids the round waited for whose messages never arrived.
    down:
        Party ids not up (from liveliness) when it failed.
    needed, received:
        How many contributions were needed and how many arrived.
    """

    def __init__(
        self,
        *,
        step: int,
        round: int,
        missing: tuple[int, ...],
        needed: int,
        received: int,
        down: tuple[int, ...] = (),
    ) -> None:
        super().__init__(
            f"step {step} round {round}: quorum lost, {received} of {needed} needed "
            f"(missing {list(missing)}, down {list(down)})"
        )
        self.step = step
        self.round = round
        self.missing = missing
        self.down = down
        self.needed = needed
        self.received = received


class ReconstructionError(RemoteError):
    """Shares cannot be decoded: too few, or more wrong ones than can be corrected.

    Attributes
    ----------
    received:
        Number of shares offered.
    degree:
        Degree of the sharing polynomial.
    correctable:
        Number of wrong shares that ``received`` shares could correct.
    """

    def __init__(self, reason: str, *, received: int, degree: int, correctable: int) -> None:
        super().__init__(
            f"cannot reconstruct: {reason} ({received} shares, degree {degree}, "
            f"up to {correctable} correctable)"
        )
        self.reason = reason
        self.received = received
        self.degree = degree
        self.correctable = correctable


class WireError(RemoteError):
    """A message could not be decoded or failed validation.

    Attributes
    ----------
    field:
        The field (dotted path) that is wrong, or ``"<message>"`` for the whole message.
    reason:
        What is wrong.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class TruncatedMessage(WireError):
    """The bytes end before the message does."""


class OversizedMessage(WireError):
    """The message or one of its arrays is larger than the configured limit."""


class WrongType(WireError):
    """A field has the wrong type, or a required field is missing or unknown."""


class WrongShape(WireError):
    """An array's shape or byte length does not match what the message declares or expects."""


class NonFinite(WireError):
    """An array holds NaN or infinity."""


class UnsupportedVersion(WireError):
    """The message's version field is not one this build speaks."""


class AuthenticationError(RemoteError):
    """A ciphertext or signature did not verify: forged, tampered, or the wrong header or key."""


class ReplayError(RemoteError):
    """A message was seen before, or is too old for the replay window."""


class StaleMessage(ReplayError):
    """A message was sealed for a session its recipient is no longer in, or by a session its
    sender has left: recorded before a restart (in this run or an earlier one, under the same
    keys) and played back."""
