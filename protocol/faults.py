"""Fault injection decisions: which sample is dropped, delayed, reordered or duplicated (pure).

The Zenoh adapter (:mod:`services.network.transport`) asks a :class:`FaultInjector` what to do with
each sample and schedules the answer; everything random comes from the numpy generator the
caller injects, so a run with the same seed and the same arrival order makes the same
decisions. Faults are applied where a sample is received, so every sender-to-receiver link
gets its own delay, loss and duplication, as on a network. A partition is enforced by the
nodes inside it: while it lasts they neither send nor receive.

Rules pick samples by Zenoh key expression (``swarmshare/*/round/**``): chunks separated by
``/``, ``*`` matches one chunk, ``**`` any number of chunks (none included), ``$*`` any
characters inside a chunk. :func:`key_expr_error` accepts the canonical forms Zenoh accepts.

These are test and measurement tools; nothing here protects a secret.
"""

from __future__ import annotations

import itertools
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import two_sum

#: How many uniforms one received sample consumes: drop, duplicate, then (jitter, reorder) for
#: each of the two possible copies. Fixed, so one rate's decisions do not depend on the others.
_DRAWS = 6
#: Keys whose rule is remembered; the subscriptions' wildcards let anyone publish new keys.
_RULE_CACHE = 4096


@dataclass(frozen=True)
class Rule:
    """What happens to received samples whose key matches ``keys``.

    Attributes
    ----------
    keys:
        Zenoh key expression selecting the samples.
    delay_ms, jitter_ms:
        Each copy is delivered ``delay_ms`` plus a uniform draw from ``[-jitter_ms, jitter_ms]``
        after it arrived (never earlier than on arrival), both >= 0.
    drop:
        Probability that a sample is lost, in [0, 1].
    reorder:
        Probability that a copy is held ``reorder_ms`` more, so later samples overtake it.
    reorder_ms:
        The extra hold of a reordered copy, >= 0.
    duplicate:
        Probability that a sample is delivered twice (each copy with its own delay).
    """

    keys: str
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    drop: float = 0.0
    reorder: float = 0.0
    reorder_ms: float = 50.0
    duplicate: float = 0.0


@dataclass(frozen=True)
class Partition:
    """Nodes cut from everyone, in both directions, during ``[start, end)`` of ``window_s``.

    Attributes
    ----------
    nodes:
        Node names (``server-3``, ``agent-0``).
    window_s:
        ``(start, end)`` in seconds since the run's fault clock started, ``0 <= start < end``.
    """

    nodes: tuple[str, ...]
    window_s: tuple[float, float]

    def active(self, t_s: float) -> bool:
        """Whether the cut is in force at ``t_s`` (start included, end excluded)."""
        return self.window_s[0] <= t_s < self.window_s[1]


def key_expr_error(text: str) -> str | None:
    """Why ``text`` is not a canonical Zenoh key expression, or ``None`` if it is one.

    Parameters
    ----------
    text:
        A key expression such as ``swarmshare/*/round/**``.

    Returns
    -------
    str or None
        The first problem found.
    """
    if not text or text.startswith("/") or text.endswith("/") or "//" in text:
        return "empty chunks are not allowed (no leading, trailing or double '/')"
    if "#" in text or "?" in text:
        return "'#' and '?' are not allowed"
    chunks = text.split("/")
    for chunk in chunks:
        if chunk in ("*", "**"):
            continue
        if chunk == "$*":
            return "a chunk that is only '$*' must be written '*'"
        if "$*$*" in chunk:
            return "'$*$*' must be written '$*'"
        rest = chunk.replace("$*", "")
        if "*" in rest:
            return f"'*' must be a whole chunk ('*' or '**') or part of '$*', got {chunk!r}"
        if "$" in rest:
            return f"'$' is only allowed in '$*', got {chunk!r}"
    for first, second in itertools.pairwise(chunks):
        if first == "**" and second in ("*", "**"):
            return f"'**/{second}' must be written {'*/**' if second == '*' else '**'!r}"
    return None


def key_matches(pattern: str, key: str) -> bool:
    """Whether the key expression ``pattern`` includes the concrete ``key``.

    Parameters
    ----------
    pattern:
        A key expression accepted by :func:`key_expr_error`.
    key:
        A key without wildcards, as a sample carries it.
    """
    return _match(tuple(pattern.split("/")), tuple(key.split("/")))


@lru_cache(maxsize=4096)
def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pattern:
        return not key
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return _match(rest, key) or (bool(key) and _match(pattern, key[1:]))
    return bool(key) and _chunk_matches(head, key[0]) and _match(rest, key[1:])


def _chunk_matches(pattern: str, chunk: str) -> bool:
    if pattern == "*":
        return True
    if "$*" not in pattern:
        return pattern == chunk
    regex = "[^/]*".join(re.escape(part) for part in pattern.split("$*"))
    return re.fullmatch(regex, chunk) is not None


def node_rng(seed: int, node: str) -> np.random.Generator:
    """The fault generator of ``node`` in a run seeded ``seed`` (distinct per node name)."""
    return np.random.default_rng([seed, *node.encode()])


class FaultInjector:
    """One node's fault decisions, with counts of what was injected.

    Parameters
    ----------
    rules:
        The first rule whose ``keys`` matches a sample's key applies; other samples pass.
    partitions:
        Partitions; only those naming ``node`` concern it.
    node:
        This node's name.
    rng:
        Source of every random decision.

    Attributes
    ----------
    counts:
        Injected faults by kind: ``dropped``, ``duplicated``, ``delayed`` and ``reordered``
        (copies), ``cut_in`` and ``cut_out`` (samples not received or not sent in a partition).
    """

    def __init__(
        self,
        rules: Sequence[Rule],
        partitions: Sequence[Partition],
        *,
        node: str,
        rng: np.random.Generator,
    ) -> None:
        self.rules = tuple(rules)
        self.partitions = tuple(p for p in partitions if node in p.nodes)
        self.node = node
        self.counts: Counter[str] = Counter()
        self._rng = rng
        self._rule_of: dict[str, Rule | None] = {}

    @property
    def active(self) -> bool:
        """Whether any rule or partition can affect this node."""
        return bool(self.rules or self.partitions)

    def cut(self, t_s: float) -> bool:
        """Whether this node is inside a partition at ``t_s``."""
        return any(p.active(t_s) for p in self.partitions)

    def rule_for(self, key: str) -> Rule | None:
        """The rule that applies to ``key`` (the first that matches), or ``None``."""
        if key not in self._rule_of:
            if len(self._rule_of) >= _RULE_CACHE:
                self._rule_of.clear()
            self._rule_of[key] = next((r for r in self.rules if key_matches(r.keys, key)), None)
        return self._rule_of[key]

    def on_send(self, t_s: float) -> bool:
        """Whether a sample this node publishes at ``t_s`` goes out."""
        if self.cut(t_s):
            self.counts["cut_out"] += 1
            return False
        return True

    def on_receive(self, key: str, t_s: float) -> tuple[float, ...]:
        """The delays, in seconds, of the copies of a sample on ``key`` received at ``t_s``.

        Returns
        -------
        tuple of float
            Empty if the sample is lost, one delay per copy to deliver otherwise.
        """
        if self.cut(t_s):
            self.counts["cut_in"] += 1
            return ()
        rule = self.rule_for(key)
        if rule is None:
            return (0.0,)
        u = self._rng.random(_DRAWS)
        if u[0] < rule.drop:
            self.counts["dropped"] += 1
            return ()
        copies = 2 if u[1] < rule.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1
        return tuple(self._delay_s(rule, u[2 + 2 * c], u[3 + 2 * c]) for c in range(copies))

    def _delay_s(self, rule: Rule, u_jitter: float, u_reorder: float) -> float:
        delay_ms = max(0.0, rule.delay_ms + rule.jitter_ms * (2.0 * u_jitter - 1.0))
        if u_reorder < rule.reorder:
            delay_ms += rule.reorder_ms
            self.counts["reordered"] += 1
        if delay_ms > 0.0:
            self.counts["delayed"] += 1
        return delay_ms / 1e3


def tamper(array: NDArray[np.float64], mode: str, rng: np.random.Generator) -> NDArray[np.float64]:
    """A Byzantine server's version of a share it sends (the tampering test modes).

    ``"random"``: replaced by noise as large as the share; ``"scaled"``: three times the share;
    ``"offset"``: the share plus 1e-6 of its own size, a wrong value that looks plausible;
    ``"subtle"``: the share plus 0.99e-9 of its size, just inside what a check at a relative
    tolerance of 1e-9 accepts (on an output share, a move of about 3 m/s^2 in the control).
    """
    a = np.asarray(array, dtype=np.float64)
    size = float(np.max(np.abs(a))) if a.size else 0.0
    if mode == "random":
        return np.asarray(rng.normal(0.0, max(size, 1.0), a.shape), dtype=np.float64)
    if mode == "scaled":
        return 3.0 * a
    if mode == "offset":
        return a + 1e-6 * max(size, 1.0)
    if mode == "subtle":
        return a + 0.99e-9 * max(size, 1.0)
    raise SchemeError(f"unknown tampering mode {mode!r}")


#: How far a Byzantine combiner moves every entry it re-shares
#: (``faults.byzantine_in = ["resharing"]``): small next to the products (~1e-3 of them),
#: far above the re-sharing check's tolerance.
RESHARE_SHIFT = 1e-3


def shifted_resharing(
    arrays: Mapping[str, NDArray[np.float64]], shift: float = RESHARE_SHIFT
) -> dict[str, NDArray[np.float64]]:
    """A Byzantine combiner's re-sharing to one server: every double-double sub-share
    (an array ``name`` with its ``name.lo``, but the checks' coins and combinations) moved
    by ``shift``, for every recipient alike, so it re-shares ``h + shift``, consistently:
    unchecked, the product would be off for everyone. Only a re-sharing's round is changed
    (it carries the combiners' coin parts, ``coinpart``): random deals and Beaver openings
    are double-doubles too."""
    out = dict(arrays)
    if "coinpart" not in arrays:
        return out
    for name, values in arrays.items():
        if name + ".lo" in arrays and not name.startswith(("check", "coin")):
            out[name] = values + shift
    return out


#: What a Byzantine zero dealer adds to every share of the parts it deals.
MASK_BIAS = 1.5


def biased_zero_deal(
    arrays: Mapping[str, NDArray[np.float64]], bias: float = MASK_BIAS
) -> dict[str, NDArray[np.float64]]:
    """A Byzantine dealer's zero deal to one server with every part R_k a sharing of its
    value plus ``bias`` (exactly: every share consistent, every check passes). A sharing of
    zero dealt whole so shifted would add the bias to every control; the deal's
    ``sum x^k R_k`` is zero at 0 whatever the R_k share."""
    return _shifted(arrays, "r", bias)


#: How far a Byzantine zero-mask dealer moves the parts it deals to t servers
#: (``faults.byzantine_in = ["masks"]``), times the deal's coefficient scale.
WRONG_SHARE = 1.0


def wrong_share_deal(
    arrays: Mapping[str, NDArray[np.float64]], scale: float
) -> dict[str, NDArray[np.float64]]:
    """A Byzantine dealer's zero deal to one of t servers it picks: the parts' shares moved
    off their polynomials by :data:`WRONG_SHARE` times ``scale``. The strongest deal the
    check still keeps: t wrong shares are read past, so the dealer is not named, and each
    of the t holds a share of no sharing (unless it knows, it would answer the agents with
    a wrong share)."""
    return _shifted(arrays, "r", WRONG_SHARE * scale)


def _shifted(
    arrays: Mapping[str, NDArray[np.float64]], name: str, shift: float
) -> dict[str, NDArray[np.float64]]:
    out = dict(arrays)
    if name in out and name + ".lo" in out:
        hi, err = two_sum(out[name], np.full_like(out[name], shift))
        out[name], out[name + ".lo"] = hi, out[name + ".lo"] + err
    return out


#: The coefficient a Byzantine refresh dealer adds at one degree above the sharing's
#: (``faults.byzantine_in = ["refresh"]``), times the gain's coefficient scale.
RAISED_DEGREE = 1.0


def raised_degree_deal(
    arrays: Mapping[str, NDArray[np.float64]], point: float, degree: int, scale: float
) -> dict[str, NDArray[np.float64]]:
    """A Byzantine dealer's deal of zero to the server at ``point``: its parts R_k and
    their blinding of degree ``degree + 1`` instead of ``degree`` (``RAISED_DEGREE * scale
    * x^(degree + 1)`` added, the same polynomial for every recipient), so no check of it
    reads at ``degree``: unnamed, such a dealer would fail every deal it deals in."""
    term = RAISED_DEGREE * scale * point ** (degree + 1)
    return _shifted(_shifted(arrays, "r", term), "k", term)
