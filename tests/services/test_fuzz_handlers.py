"""Malformed-input fuzzing of the receive path of every node and of each handler's payload
validation.

- :meth:`services.network.messaging.Endpoint.open`, which every received sample goes through: raw
  bytes, mutated sealed batches, authenticated batches with hostile plaintexts, hostile batch
  bodies. It never raises, counts every rejection, and hands out only what the sender sealed.
- The handlers' validation, on payloads that decoded fine but are wrong for the handler:
  the agent's :meth:`protocol.messages.Answer.parse`, the server's
  :meth:`protocol.messages.Input.parse`, :func:`~protocol.messages.parse_model` and
  :meth:`~protocol.messages.RoundPart.parse`. Each returns checked arrays or raises a
  :class:`~protocol.errors.WireError` naming the array.
- What an agent makes of hostile but well-formed answers (:meth:`services.nodes.pilot.Pilot.decide`
  and the safety filter): never an exception, never a non-finite or out-of-limit command.
- The parsers of names and liveliness keys in services.network.topics and services.nodes.node.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmshare.protocol.crypto import Channel, NodeKeys, Roster
from swarmshare.protocol.errors import WireError
from swarmshare.protocol.messages import Answer, Input, RoundPart, parse_model
from swarmshare.protocol.parties import agent_name, node_of, party_of, server_name, server_party
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.separation import PairShares
from swarmshare.protocol.wire import (
    BROADCAST,
    Envelope,
    Payload,
    decode_payload,
    encode_envelope,
    encode_payload,
    envelope_header,
)
from swarmshare.services.config import load_config
from swarmshare.services.mission import separation_of
from swarmshare.services.network.messaging import Endpoint, Received, Token
from swarmshare.services.nodes.pilot import Pilot
from tests.fuzzing import cases, check_message, mutated, only_remote_errors

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"
CFG = load_config(PAPER)
SEP = separation_of(CFG)
N_AGENTS = CFG.mission.agents
MISSION = "paper"

NAMES = [server_name(j) for j in range(4)] + [agent_name(i) for i in range(2)]
KEYS = {name: NodeKeys.generate(name) for name in NAMES}
ROSTER = Roster(k.public() for k in KEYS.values())
ME = "server-1"
#: Every endpoint here reads this one clock reading, so every one of a node is in the same
#: session: samples sealed at import open at a receiver made later (sessions have their own
#: tests).
EPOCH_NS = time.time_ns()
SESSION = EPOCH_NS // 1000


def endpoint(name: str) -> Endpoint:
    made = Endpoint(KEYS[name], ROSTER, MISSION, clock=lambda: EPOCH_NS)
    for peer in NAMES:
        made.learn(peer, SESSION)
    return made


def output_arrays() -> dict[str, np.ndarray]:
    assert SEP is not None
    gen = np.random.default_rng(0)
    return {
        "u": np.stack([gen.normal(0, 1e5, 2), gen.normal(0, 1e-11, 2)]),
        "basis": np.arange(N_AGENTS, dtype=np.int64),
        "sep_valid": np.arange(N_AGENTS) != 0,  # agent 0's answer: about the others
        "sep": gen.normal(0, 1e3, (2, SEP.output_size(N_AGENTS - 1))) * np.array([[1.0], [1e-16]]),
        "sep_out": np.zeros(N_AGENTS, dtype=np.bool_),
    }


ORIGINAL = Payload(arrays=output_arrays(), meta={"tag": "gains"})
SAMPLE_SENDER = endpoint("server-0")
SAMPLES = [
    SAMPLE_SENDER.seal(
        "output",
        step=5,
        round=0,
        payloads={ME: ORIGINAL, "server-2": ORIGINAL, "agent-0": ORIGINAL},
    ),
    SAMPLE_SENDER.seal("round", step=9, round=3, payloads={ME: Payload()}),
]


def check_open(receiver: Endpoint, data: bytes) -> Received | None:
    """Endpoint.open: no exception; a None for a bad sample is counted."""
    before = sum(receiver.rejected.values())
    got = receiver.open(data)
    counted = sum(receiver.rejected.values()) - before
    assert counted in (0, 1)
    if got is not None:
        assert counted == 0
    assert set(receiver.rejected) <= {
        "malformed",
        "forged",
        "replayed",
        "stale",
        "invalid",
        "unknown_sender",
    }
    return got


# --- Endpoint.open --------------------------------------------------------------------------


@cases(200)
@given(st.binary(max_size=400))
def test_fuzz_open_raw_bytes(data: bytes) -> None:
    assert check_open(endpoint(ME), data) is None


@cases(500)
@given(mutated(st.sampled_from(SAMPLES)))
def test_fuzz_open_mutated_batches(data: bytes) -> None:
    """Only the payload the sender sealed for this node ever comes out."""
    got = check_open(endpoint(ME), data)
    if got is not None:
        assert got.sender == "server-0"
        if got.envelope.kind == "output":
            assert got.payload.arrays.keys() == ORIGINAL.arrays.keys()
            for name, array in ORIGINAL.arrays.items():
                np.testing.assert_array_equal(got.payload.arrays[name], array)


def seal_raw(sender: str, plaintext: bytes, *, seq: int, body: object = None) -> bytes:
    """What Endpoint.seal makes, but with any plaintext (or any batch body) for ME."""
    base = Envelope(
        "input", MISSION, 3, 0, party_of(sender), SESSION, BROADCAST, 0, seq, EPOCH_NS, b""
    )
    header = envelope_header(replace(base, recipient=party_of(ME), recipient_session=SESSION))
    channel = Channel(KEYS[sender], ROSTER[ME], mission=MISSION)
    if body is None:
        body = {party_of(ME): [SESSION, channel.seal(header, plaintext, seq=seq)]}
    return encode_envelope(replace(base, body=msgpack.packb(body)))


hostile_plaintexts = st.one_of(
    st.binary(max_size=200),
    mutated(st.just(encode_payload(ORIGINAL))),
    st.builds(
        lambda a: msgpack.packb({"v": 1, "arrays": a, "meta": {}}),
        st.dictionaries(
            st.text(max_size=4), st.binary(max_size=8) | st.integers(-(2**63), 2**63), max_size=3
        ),
    ),
)


@cases(300)
@given(hostile_plaintexts, st.sampled_from(["agent-0", "server-0", "server-3"]))
def test_fuzz_open_authenticated_garbage(plaintext: bytes, sender: str) -> None:
    """A peer with keys sends junk plaintext: decoded as strictly as any other input."""
    receiver = endpoint(ME)
    got = check_open(receiver, seal_raw(sender, plaintext, seq=7))
    if got is None:
        assert receiver.rejected == {"malformed": 1}
    # The sequence number was spent on an authentic message, even a malformed one.
    assert check_open(receiver, seal_raw(sender, plaintext, seq=7)) is None
    assert receiver.rejected["replayed"] == 1


INT64 = st.integers(-(2**63), 2**63 - 1)
batch_keys = st.one_of(
    st.integers(-(2**63), 2**64 - 1),
    st.text(max_size=4),
    st.binary(max_size=4),
    st.floats(),
    st.lists(INT64, max_size=2),
    st.just(party_of(ME)),
)
batch_values = st.one_of(st.binary(max_size=40), INT64, st.none(), st.lists(INT64, max_size=2))


@cases(200)
@given(
    st.one_of(
        st.dictionaries(
            batch_keys.map(lambda k: tuple(k) if isinstance(k, list) else k),
            batch_values,
            max_size=6,
        ),
        st.lists(batch_values, max_size=4),
        st.binary(max_size=20),
        INT64,
    )
)
def test_fuzz_open_hostile_batch_bodies(body: object) -> None:
    assert check_open(endpoint(ME), seal_raw("agent-0", b"", seq=1, body=body)) is None


@pytest.mark.parametrize(
    "body",
    [
        b"\x81\x91\x01\xc4\x00",
        b"\x81\x80\xc4\x00",
        b"\x91" * 5000 + b"\xc0",
        b"\xc6\xff\xff\xff\xff",
    ],
    ids=["list-key", "map-key", "deep", "huge-bin"],
)
def test_batch_bodies_that_msgpack_itself_refuses_are_counted(body: bytes) -> None:
    """A list or map as a batch key used to raise TypeError out of Endpoint.open."""
    env = Envelope("input", MISSION, 3, 0, party_of("agent-0"), 1, BROADCAST, 0, 1, EPOCH_NS, body)
    receiver = endpoint(ME)
    assert receiver.open(encode_envelope(env)) is None
    assert receiver.rejected == {"malformed": 1}


# --- the handlers' validation --------------------------------------------------------------------


def input_arrays() -> dict[str, np.ndarray]:
    pilot = Pilot(CFG, 0, SeededGaussian(0))
    return pilot.inputs(3, pilot.initial_state())[1].arrays()


def model_arrays(owner: bool) -> dict[str, np.ndarray]:
    n4, n2 = 4 * N_AGENTS, 2 * N_AGENTS
    arrays = {"a": np.eye(4), "b": np.ones((4, 2))}
    if owner:
        arrays |= {"q": np.eye(n4), "r": np.eye(n2), "pf": np.eye(n4)}
    return arrays | {k + ".lo": np.zeros_like(v) for k, v in arrays.items()}


VALID = {
    "output": output_arrays(),
    "input": input_arrays(),
    "model": model_arrays(owner=False),
    "owner_model": model_arrays(owner=True),
    "round": {"x": np.ones(3), "y": np.zeros((2, 2))},
}
DTYPES = [np.float64, np.int64, np.uint8, np.bool_]


@st.composite
def wrong_payloads(draw: st.DrawFn, kind: str) -> Payload:
    """A handler's valid arrays with 0-3 changes: an array missing, of another dtype or
    shape, or an extra one; meta changed. Then through the codec, as on the wire."""
    arrays = dict(VALID[kind])
    meta: dict[str, Any] = {"tag": "gains"}
    for _ in range(draw(st.integers(0, 3))):
        change = draw(st.sampled_from(["drop", "dtype", "shape", "extra", "meta"]))
        name = draw(st.sampled_from(sorted(arrays))) if arrays else None
        if change == "drop" and name is not None:
            del arrays[name]
        elif change == "dtype" and name is not None:
            arrays[name] = np.zeros(arrays[name].shape, dtype=draw(st.sampled_from(DTYPES)))
        elif change == "shape" and name is not None:
            dims = draw(st.lists(st.integers(0, 7), max_size=4))
            arrays[name] = np.zeros(dims, dtype=arrays[name].dtype)
        elif change == "extra":
            arrays[draw(st.text(min_size=1, max_size=6))] = np.zeros(draw(st.integers(0, 3)))
        else:
            meta = {"tag": draw(INT64 | st.text(max_size=3) | st.booleans())}
    return decode_payload(encode_payload(Payload(arrays=arrays, meta=meta)))


def expect_checked(call: Any, payload: Payload) -> Any:
    """The handler's result, or None after a WireError that names a field of the payload."""
    with only_remote_errors() as errors:
        return call(payload)
    assert len(errors) == 1 and isinstance(errors[0], WireError)
    check_message(errors[0])
    assert errors[0].field.split(".")[0] in ("arrays", "meta", "step")
    return None


@cases(300)
@given(wrong_payloads("output"))
def test_fuzz_agent_output_validation(payload: Payload) -> None:
    answer = expect_checked(
        lambda p: Answer.parse(
            p, agents=CFG.mission.agents, plan_steps=CFG.control.plan_steps, separation=SEP
        ),
        payload,
    )
    if answer is not None:
        assert SEP is not None
        assert answer.u[0].shape == answer.u[1].shape == (2,)
        assert len(answer.basis) == N_AGENTS
        if answer.pairs is not None:
            k = int(np.count_nonzero(answer.pairs.partners))
            assert answer.pairs.m.shape == answer.pairs.m_lo.shape == (k, SEP.taus)
            assert answer.pairs.bearing.shape == answer.pairs.bearing_lo.shape == (k, 2)
            assert answer.pairs.partners.dtype == np.bool_
            assert answer.outside is not None and answer.outside.shape == (N_AGENTS,)


@cases(300)
@given(wrong_payloads("input"), st.integers(0, 2**63 - 1))
def test_fuzz_server_input_validation(payload: Payload, step: int) -> None:
    parsed = expect_checked(
        lambda p: Input.parse(p, SEP, agent=0, step=step, mission_steps=CFG.mission.steps),
        payload,
    )
    if parsed is not None:
        assert step < CFG.mission.steps
        (x, x_lo), parts = parsed.state, parsed.contribution
        assert x.shape == x_lo.shape == (4,) and x.flags.writeable
        assert SEP is not None and parts is not None and not parts.covers[0]
        assert parts.words.shape == (2, SEP.size(parts.partners)) and parts.words.flags.writeable


@cases(200)
@given(st.sampled_from(["model", "owner_model"]).flatmap(wrong_payloads), st.integers(0, 5))
def test_fuzz_server_model_validation(payload: Payload, agent: int) -> None:
    parts = expect_checked(
        lambda p: parse_model(p, agents=N_AGENTS, owner=agent == CFG.mission.owner), payload
    )
    if parts is not None:
        wanted = {"a", "b", "q", "r", "pf"} if agent == CFG.mission.owner else {"a", "b"}
        assert set(parts) == wanted


@cases(200)
@given(wrong_payloads("round"))
def test_fuzz_server_round_validation(payload: Payload) -> None:
    part = expect_checked(RoundPart.parse, payload)
    if part is not None:
        assert type(part.tag) is str and all(a.dtype == np.float64 for a in part.arrays.values())
        assert type(part.request) is bool


# --- what an agent flies on hostile answers ---------------------------------------------------


@st.composite
def hostile_answers(draw: st.DrawFn) -> dict[int, dict[int, Answer]]:
    """Answers of 0-13 servers to the step flown (3) and to the steps its plan reaches back
    to, each well-formed, with shares of any magnitude, some bases disagreeing, some with
    separation outputs."""
    assert SEP is not None
    gen = np.random.default_rng(draw(st.integers(0, 2**32)))
    plan = CFG.control.plan_steps
    out: dict[int, dict[int, Answer]] = {}
    for since in range(max(0, 4 - plan), 4):
        servers = gen.permutation(CFG.protocol.servers)
        servers = servers[: draw(st.integers(0, CFG.protocol.servers))]
        answers = {}
        for j in servers.tolist():
            scale = 10.0 ** float(gen.integers(-300, 308))
            u = gen.normal(0.0, 1.0, 2 * plan) * scale
            basis = (
                tuple([since] * N_AGENTS)
                if gen.integers(0, 4)
                else tuple(gen.integers(0, 9, N_AGENTS))
            )
            pairs = outside = None
            if gen.integers(0, 2):
                partners = gen.integers(0, 2, N_AGENTS).astype(bool)  # itself too, at times
                k = int(partners.sum())
                m = gen.normal(0, 1, (k, SEP.taus)) * scale
                b = gen.normal(0, 1, (k, 2)) * scale
                pairs = PairShares(m, m * 1e-17, b, b * 1e-17, partners)
                outside = gen.integers(0, 2, N_AGENTS).astype(bool)
            answers[j] = Answer((u, u * 1e-17), tuple(int(b) for b in basis), pairs, outside)
        out[since] = answers
    return out


@cases(100)
@given(hostile_answers())
def test_fuzz_agent_flies_only_finite_bounded_commands(
    answers: dict[int, dict[int, Answer]],
) -> None:
    pilot = Pilot(CFG, 1, SeededGaussian(1))
    x = pilot.initial_state()
    with np.errstate(all="ignore"):
        decision = pilot.decide(3, x, answers)
        filtered = pilot.safe(3, x, decision)
    assert np.all(np.isfinite(decision.u)), decision
    assert decision.u.shape == (2,) and 0 <= decision.ahead < CFG.control.plan_steps
    limit = CFG.control.accel_limit_m_s2
    assert np.all(np.isfinite(filtered.accel_m_s2)), (decision, filtered)
    assert np.all(np.abs(filtered.accel_m_s2) <= limit + 1e-9)


# --- names and liveliness keys -----------------------------------------------------------------


@cases(300)
@given(
    st.one_of(
        st.text(max_size=30),
        st.from_regex(r"(server|agent)-[0-9²٣]{0,25}", fullmatch=True),
        st.builds(lambda n: "server-" + "1" * n, st.integers(4000, 5000)),
    )
)
def test_fuzz_node_names(name: str) -> None:
    """Peer-supplied names never crash a parser; a name maps to a party only when it is
    exactly what that party is called."""
    party = server_party(name, 13)
    assert party is None or (0 <= party < 13 and server_name(party) == name)
    try:
        number = party_of(name)
    except ValueError as error:
        assert str(error)
    else:
        assert node_of(number) == name
    reader = endpoint("agent-0")
    prefix = f"swarmshare/{MISSION}"
    assert reader.read_token(prefix, "ready", f"{prefix}/ready/server-1/{name}") is None
    genuine = endpoint("server-1").token(prefix, "ready", 1_000)
    assert reader.read_token(prefix, "ready", genuine) == Token("server-1", 1_000, SESSION)
    # the signature covers kind, node, time and session: no chunk can be swapped
    for forged in (
        genuine.replace("/ready/", "/start/"),
        genuine.replace("/1000/", "/1001/"),
        genuine.replace(f"/{SESSION}/", f"/{SESSION + 1}/"),
        genuine.replace("server-1", "server-2"),
        genuine.replace("/ready/server-1/", f"/ready/{name}/"),
    ):
        kind = forged.split("/")[2]
        assert forged == genuine or reader.read_token(prefix, kind, forged) is None


def test_tokens_are_read_only_when_signed_by_their_node() -> None:
    """Anyone on the router can declare a token: unsigned, signed by another node, or
    re-kinded ones are refused and counted."""
    prefix = f"swarmshare/{MISSION}"
    reader = endpoint("agent-0")
    genuine = endpoint("server-3").token(prefix, "live", 42)
    assert reader.read_token(prefix, "live", genuine) == Token("server-3", 42, SESSION)
    signature = genuine.rsplit("/", 1)[1]
    other = endpoint("server-2").token(prefix, "live", 42).rsplit("/", 1)[1]
    at = f"42/{SESSION}"
    refused = [
        f"{prefix}/live/server-3/{at}",  # unsigned
        f"{prefix}/live/server-3/42/{signature}",  # no session (the old layout)
        f"{prefix}/live/server-3/{at}/{other}",  # another node's signature
        f"{prefix}/live/server-3/{at}/{signature[:-2]}",  # truncated
        f"{prefix}/live/server-3/{at}/{'0' * 128}",
        f"{prefix}/live/outsider-0/{at}/{signature}",
        genuine + "/extra",
    ]
    assert all(reader.read_token(prefix, "live", key) is None for key in refused)
    assert reader.read_token(prefix, "ready", genuine) is None  # a live token is no ready one
    assert reader.rejected["fake_token"] == len(refused) + 1


def test_unicode_digits_are_not_node_indices() -> None:
    """'²'.isdigit() is True but int('²') raises: these used to crash the liveliness handler."""
    for name in ("server-²", "server-٣", "server-" + "1" * 5000, "server-03", "server-+3"):
        assert server_party(name, 13) is None
        prefix = f"swarmshare/{MISSION}"
        key = f"{prefix}/ready/server-1/{name[7:]}/1/{'0' * 128}"
        assert endpoint("agent-0").read_token(prefix, "ready", key) is None
        with pytest.raises(ValueError, match="not a node name"):
            party_of(name)
