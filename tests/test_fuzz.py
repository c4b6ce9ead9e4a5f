"""Fuzz every decoder: only the boundary error ever escapes (issue 6, STYLE.md 8, 9).

Entry points: `protocol.decode` with every `expect` the nodes pass (the world: JoinRequest,
Actuate; an agent: JoinReply, Sense, Clock; the launcher: Truth, Estimate, Stats,
Clock; the recorder: none) and without one; `mcap_io.message_from_json` (what `hunt report`
decodes from a recording's raw channels); `scenario.scenario_from_dict` on the scenario a
JoinReply carries (what an agent builds its Brain from; its boundary error is
ScenarioError). Inputs: random bytes, msgpack values of every shape, valid messages with a
field replaced, deleted, added or a nested item broken (NaN, inf, huge arrays, huge ints,
wrong types), wrong envelopes and schema versions, byte-level mutants of valid encodings,
JSON texts. Every accepted input must re-encode to a message that decodes to itself.

Each test counts the distinct inputs it fed and checks its share of the >= 100 000 total
(MIN_INPUTS); hypothesis runs derandomized, so the counts and the inputs are the same on
every run. Each runs twice over: `[quarter]` feeds a quarter of its floor in the README's
test command (the everyday run), `[full]` the whole floor in the CI group (`pytest -m
integration -n 0`, which `.ci/run` runs), so CI feeds the >= 100 000 every time. Drawing nested values is what hypothesis spends its time on (~20-40 ms per
example of `values` or `mutated_wire`, more than decoding them), so each hypothesis example
also seeds a plain `random.Random` that draws more inputs of the same kinds (`cheap_value`,
`cheap_mutated`: the same leaves, nesting, mutations and SPECIAL values; each well under a
millisecond); hypothesis still draws an input of its own in every example.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import re
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import kernels
from agent import protocol as P
from agent.estimate import Reception
from agent.params import Scenario
from agent.scenario import ScenarioError, scenario_from_dict, scenario_to_dict
from tools import mcap_io as M

# per test: hypothesis examples, and the distinct inputs the test must have fed
MIN_INPUTS = {
    "bytes": 2_000,
    "msgpack": 2_000,
    "mutated": 1_500 * 21,
    "byte_mutants": 1_500 * 40,
    "json": 1_500 * 3,
    "scenario": 1_000,
}
TOTAL_INPUTS = 100_000
EVERYDAY_DIVISOR = 4  # the README's command feeds MIN_INPUTS / 4 per test; the CI group all of it
SHARES = [
    pytest.param(EVERYDAY_DIVISOR, id="quarter"),
    pytest.param(1, id="full", marks=[pytest.mark.integration, pytest.mark.slow]),  # the CI group
]


def floor(kind: str, divisor: int) -> int:
    """The inputs a test must feed: MIN_INPUTS[kind] / divisor, rounded up."""
    return -(-MIN_INPUTS[kind] // divisor)
MUTANTS_PER_EXAMPLE = 40  # byte-level mutants of one valid encoding per hypothesis example
STRUCTURED_PER_EXAMPLE = 50  # numpy-drawn field mutants per drawn mutated message (cheap; hypothesis draws are not)
JSON_MUTANTS_PER_EXAMPLE = 2
# cheaply drawn inputs beside each hypothesis example's own (see the module docstring)
CHEAP_MSGPACK_PER_EXAMPLE = 4  # values and envelopes: an example feeds 2 + 2 x 4 inputs
CHEAP_JSON_PER_EXAMPLE = 4  # values or mutated messages as JSON, each with its byte mutants
CHEAP_SCENARIO_PER_EXAMPLE = 4  # mutated scenarios
FUZZ_SEED = 20260606  # seed of the numpy generator of the byte-level mutants
HUGE = P.MAX_ITEMS + 1  # a list longer than the protocol accepts


def fuzz_settings(n: int):
    return settings(
        max_examples=n,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


# ---------------------------------------------------------------- valid messages

_REC = Reception(sender=2, rss=9.1, psi=0.3, theta=0.1, v=0.2, phi=0.0, tau1=0.0, tau2=0.1)
VALID = [
    P.Sense(robot=1, k=7, t_s=0.35, theta=0.1, v=0.5, phi=-0.2, tau_prev=(0.1, 0.2), u_prev=(0.3, 0.4),
            camera=(5.0, 0.2), tracer=(1.0, 2.0), receptions=(_REC, _REC), n_alive=4,
            proximity=((0.8, 1.2), (3.5, -2.0))),
    P.Sense(robot=0, k=0, t_s=0.0, theta=0.0, v=0.0, phi=0.0, tau_prev=(0.0, 0.0), u_prev=(0.0, 0.0),
            camera=None, tracer=None, receptions=(), n_alive=1),
    P.Actuate(robot=3, k=12, u=(0.5, -4.0)),
    P.Actuate(robot=3, k=12, u=(0.5, -4.0), radio=(1.0, 0.4, 0.1, 0.2, 1.0)),
    P.Radio(robot=2, k=12, theta=1.0, v=0.4, phi=0.1, tau=(0.2, 1.0)),
    P.Estimate(robot=1, k=3, teammates=(0, 2), rel_pos=((1.0, 2.0), (math.nan, math.nan)),
               target=(1.0, 0.0, 2.0, 0.0), force=(math.nan, 0.1)),
    P.Clock(k=20, t_s=1.0, state="running", robots=(0, 1, 2)),
    P.Truth(k=1, t_s=0.05, robots=(0, 1), states=((0.0,) * 8, (1.0,) * 8), u=((0.0, 0.0), (1.0, 1.0)),
            tau=((0.0, 0.0), (math.nan, math.nan)), target=(0.0, 0.0, 0.0, 0.0), force=(0.1, 0.2),
            events=((0.0, 0, "join"), (0.05, 1, "leave")), contacts=((0.05, -1, 1, 1.5), (0.05, 0, 1, 0.0))),
    P.Stats(rejected=3, late=1, rejected_commands=0, latency_p50_ms=1.5, latency_p99_ms=math.nan,
            wall_s=2.0, ticks=100),
    P.LogLine(level="warning", source="agent 3", text="hello"),
    P.JoinRequest(robot=-1, nonce="abc"),
    P.JoinRequest(robot=5, nonce="abc"),
    P.JoinReply(accepted=True, robot=2, reason="", scenario=scenario_to_dict(Scenario()), clock="lockstep"),
]
TYPES = list(P.MESSAGE_TYPES.values())
EXPECTS = [None, *TYPES]


def wire(msg) -> dict:
    """The full wire map of `msg` (envelope and fields), as `encode` packs it."""
    return msgpack.unpackb(P.encode(msg, seq=5, stamp_ns=123), raw=False)


@pytest.mark.parametrize("msg", VALID, ids=lambda m: type(m).__name__)
def test_an_unknown_field_is_named_after_every_known_one(msg):
    """A field the message type does not have is refused by name, wherever it sits among
    the known ones (decode checks the keys at once and names the first unknown)."""
    d = wire(msg)
    for at in (0, len(d) // 2, len(d)):
        items = list(d.items())
        items.insert(at, ("zz_extra", 1))
        items.insert(at, ("speed_limit", [1.0]))
        with pytest.raises(P.ProtocolError, match=r"field 'speed_limit': unknown field of hunt\."):
            P.decode(pack(dict(items)), type(msg))


SCALAR_PROBES = [0, 1, -1, 7, P.MAX_ROBOT_ID, P.MAX_ROBOT_ID + 1, 2**62, 2**62 + 1, True, False, 0.0, -0.0, 0.35,
                 -0.35, 1e9, -1e9, 1e9 + 1e3, -1e9 - 1e3, 1e300, math.nan, math.inf, -math.inf, None, "0", [0.1]]


@pytest.mark.parametrize("field", ["robot", "k", "t_s", "theta", "v", "phi", "n_alive"])
def test_the_sense_fast_path_accepts_and_refuses_what_the_field_checks_do(field):
    """protocol._decode_fields checks a Sense's seven scalars at once (an agent decodes one a
    tick); protocol._sense_checked checks them one by one. For every scalar replaced by ints,
    bools, floats at and past every bound, NaN, inf, None, a string, a list: the same Sense
    or the same ProtocolError from both."""
    def outcome(f, d):
        try:
            return f(d)
        except P.ProtocolError as exc:
            return str(exc)

    seen = set()
    for msg in (m for m in VALID if type(m) is P.Sense):
        for value in SCALAR_PROBES:
            d = wire(msg)
            d[field] = value
            fast, slow = outcome(lambda x: P._decode_fields("Sense", x), d), outcome(P._sense_checked, d)
            assert type(fast) is type(slow) and (fast == slow if isinstance(fast, str) else P.encode(fast) == P.encode(slow)), \
                (field, value, fast, slow)
            seen.add(isinstance(fast, str))
    assert seen == {True, False}  # both kinds of outcome were probed


def pack(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def _check_accepted(msg) -> None:
    """An accepted message is a protocol message that survives encode/decode unchanged."""
    assert type(msg) in TYPES
    again = P.encode(msg)
    assert P.encode(P.decode(again)[0]) == again


def decode_everywhere(data) -> None:
    """Decode `data` as every node does (each expect, and none): only ProtocolError escapes."""
    for expect in EXPECTS:
        try:
            msg, seq, stamp = P.decode(data, expect)
        except P.ProtocolError:
            continue
        assert isinstance(seq, int) and isinstance(stamp, int)
        if expect is not None:
            assert type(msg) is expect
        _check_accepted(msg)


# ---------------------------------------------------------------- strategies

SPECIAL = [
    math.nan, math.inf, -math.inf, -0.0, 1e308, 5e-324, 2**63, -(2**63), 2**64 - 1, -1, 0, True, False,
    None, "", "x" * 300, b"\x00\xff", [], {}, [math.nan] * 8, [0.0] * HUGE, [[0.0] * 8] * 3,
    [[0.0, 0.0]] * HUGE, {"a": 1}, [1, "x", None], msgpack.ExtType(7, b"ext"), msgpack.Timestamp(1, 2),
]
leaves = (
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12) | st.binary(max_size=12)
    | st.sampled_from(SPECIAL)
)
values = st.recursive(
    leaves,
    lambda inner: st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=24,
)
SCHEMA_NAMES = [P.schema_name(t) for t in TYPES] + ["hunt.Nope", "hunt.", "Sense", ""]
schema_names = st.sampled_from(SCHEMA_NAMES)


def _paths(value, prefix=()):
    """Every path (tuple of keys / indices) into the nested lists and maps of `value`."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:12]):
            out += _paths(v, prefix + (i,))
    return out


def _replace(value, path, new):
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        return {**value, head: _replace(value[head], rest, new)}
    out = list(value)
    out[head] = _replace(out[head], rest, new)
    return out


def _delete(value, path):
    head, rest = path[0], path[1:]
    if rest:
        return _replace(value, (head,), _delete(value[head], rest))
    if isinstance(value, dict):
        return {k: v for k, v in value.items() if k != head}
    return value[:head] + value[head + 1 :]


def _grow(d, path):
    """A list one item longer, or a map with an unknown key, at the parent of `path`."""
    parent = d
    for p in path[:-1]:
        parent = parent[p]
    if isinstance(parent, list):
        return _replace(d, path[:-1], parent + [parent[path[-1]]])
    return _replace(d, path[:-1], {**parent, "zz": parent[path[-1]]})


@st.composite
def mutated_wire(draw):
    """The wire map of a valid message with 1-3 mutations anywhere (envelope included)."""
    d = wire(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(d)
        path = draw(st.sampled_from(paths[1:] if len(paths) > 1 else paths))
        op = draw(st.sampled_from(["replace", "replace", "delete", "extra", "duplicate"]))
        if op == "replace" or not path:
            d = _replace(d, path, draw(values))
        elif op == "delete":
            d = _delete(d, path)
        elif op == "extra":
            d = {**d, draw(st.text(max_size=8)): draw(values)}
        else:
            d = _grow(d, path)
        if not isinstance(d, dict):
            break
    return d


# ---------------------------------------------------------------- the same kinds of input, drawn cheaply

_INT_EDGES = [0, 1, -1, 127, 128, 255, 256, -32, -33, -128, -129, 2**15, 2**16, -(2**15) - 1, 2**31 - 1, 2**31,
              -(2**31), -(2**31) - 1, 2**32, 2**53 + 1, 2**63 - 1, 2**63, -(2**63), 2**64 - 1]
_FLOAT_EDGES = [0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 5e-324, -5e-324, 2.2250738585072014e-308,
                1.7976931348623157e308, -1.7976931348623157e308, 1e9, 1e9 + 1.0, -1e9 - 1.0, 1e300, 0.5, 1.0]
# code point bands of cheap_text: ASCII (controls included), two-byte, the rest of the BMP, astral planes
_TEXT_BANDS = [(0x00, 0x80), (0x80, 0x800), (0x800, 0x10000), (0x10000, 0x110000)]


def cheap_rng(seed: int) -> random.Random:
    """The generator of the cheap draws below, seeded by a hypothesis-drawn int (Python's
    Mersenne Twister: a scalar draw costs ~0.1 us, numpy's Generator ~2 us)."""
    return random.Random(FUZZ_SEED * 2**32 + seed)


def cheap_text(r: random.Random, max_size: int = 12) -> str:
    """A string of up to max_size code points from every plane (no lone surrogates: those
    are not UTF-8, as in st.text())."""
    out = []
    for _ in range(r.randrange(max_size + 1)):
        lo, hi = _TEXT_BANDS[r.randrange(4)]
        cp = r.randrange(lo, hi)
        out.append(chr(cp - 0x800 if 0xD800 <= cp < 0xE000 else cp))
    return "".join(out)


def cheap_leaf(r: random.Random):
    """One leaf of `values`: None, a bool, an int of any 64-bit range, a float of any bit
    pattern, text, bytes or a SPECIAL value."""
    kind = r.randrange(7)
    if kind == 0:
        return None
    if kind == 1:
        return r.random() < 0.5
    if kind == 2:
        c = r.randrange(3)
        if c == 0:
            return r.randrange(-300, 301)
        if c == 1:
            return _INT_EDGES[r.randrange(len(_INT_EDGES))]
        bits = r.getrandbits(64)
        return bits - 2**63 if r.random() < 0.5 else bits  # int64 or uint64
    if kind == 3:
        c = r.randrange(3)
        if c == 0:
            return r.gauss(0.0, 1.0) * 10.0 ** r.randrange(-6, 12)
        if c == 1:
            return _FLOAT_EDGES[r.randrange(len(_FLOAT_EDGES))]
        return struct.unpack("<d", r.randbytes(8))[0]  # NaN payloads, subnormals, infinities
    if kind == 4:
        return cheap_text(r)
    if kind == 5:
        return r.randbytes(r.randrange(13))
    return SPECIAL[r.randrange(len(SPECIAL))]


def cheap_key(r: random.Random, only_str: bool = False):
    """A map key: text as in `values`, one time in ten an int or bytes (decode wants str keys)."""
    c = 2 if only_str else r.randrange(20)
    if c == 0:
        return r.randrange(-5, 6)
    if c == 1:
        return r.randbytes(r.randrange(5))
    return cheap_text(r)


def cheap_value(r: random.Random, max_leaves: int = 24, str_keys: bool = False):
    """A value of `values`' shape: leaves, lists of up to 8 and maps of up to 6 items,
    nested, at most max_leaves leaves; `str_keys`: only text keys (JSON's, as in `values`)."""
    budget = [max_leaves]

    def draw(depth: int):
        if budget[0] <= 1 or depth > 6 or r.random() < 0.45:
            budget[0] -= 1
            return cheap_leaf(r)
        if r.random() < 0.5:
            out = []
            for _ in range(r.randrange(9)):
                if budget[0] <= 0:
                    break
                out.append(draw(depth + 1))
            return out
        out = {}
        for _ in range(r.randrange(7)):
            if budget[0] <= 0:
                break
            out[cheap_key(r, str_keys)] = draw(depth + 1)
        return out

    return draw(0)


def cheap_mutated(r: random.Random, d: dict, duplicate: bool = True, str_keys: bool = False) -> dict | object:
    """`mutated_wire`'s mutations of the map d: 1-3 of replace (twice as likely), delete,
    extra field and (`duplicate`) duplicate: a list one item longer, a map with an unknown
    key; the values cheap_value's. `duplicate=False` is `mutated_scenario`'s set."""
    ops = ["replace", "replace", "delete", "extra"] + (["duplicate"] if duplicate else [])
    for _ in range(r.randrange(1, 4)):
        paths = _paths(d)
        path = paths[r.randrange(1, len(paths))] if len(paths) > 1 else paths[0]
        op = ops[r.randrange(len(ops))]
        if op == "replace" or not path:
            d = _replace(d, path, cheap_value(r, str_keys=str_keys))
        elif op == "delete":
            d = _delete(d, path)
        elif op == "extra":
            d = {**d, cheap_text(r, 8): cheap_value(r, str_keys=str_keys)}
        else:
            d = _grow(d, path)
        if not isinstance(d, dict):
            break
    return d


_VALID_WIRES = [wire(m) for m in VALID]


def cheap_mutated_wire(r: random.Random, str_keys: bool = False) -> dict | object:
    """`mutated_wire`, drawn cheaply: a valid message's wire map with 1-3 mutations."""
    return cheap_mutated(r, _VALID_WIRES[r.randrange(len(_VALID_WIRES))], str_keys=str_keys)


def test_cheap_draws_cover_the_kinds_hypothesis_draws():
    """The cheap generators are not a narrower fuzz: in 2 000 values every leaf kind, both
    containers, non-str keys, nesting and every SPECIAL value come up, and in 1 000 mutated
    messages every message type, also ones that still decode."""
    rng = cheap_rng(0)
    kinds, depth, specials, non_str_keys = set(), 0, set(), 0
    special_ids = {id(x): i for i, x in enumerate(SPECIAL)}

    def walk(v, level):
        nonlocal depth, non_str_keys
        depth = max(depth, level)
        kinds.add(type(v).__name__)
        if id(v) in special_ids:
            specials.add(special_ids[id(v)])
        if isinstance(v, dict):
            non_str_keys += sum(not isinstance(k, str) for k in v)
            for x in v.values():
                walk(x, level + 1)
        elif isinstance(v, list) and len(v) <= 8:  # not into SPECIAL's 4097-item lists
            for x in v:
                walk(x, level + 1)

    for _ in range(2000):
        walk(cheap_value(rng), 0)
    assert kinds >= {"NoneType", "bool", "int", "float", "str", "bytes", "list", "dict", "ExtType", "Timestamp"}, kinds
    assert depth >= 4 and non_str_keys > 0 and specials == set(range(len(SPECIAL))), (depth, non_str_keys, specials)
    texts = "".join(cheap_text(rng) for _ in range(500))
    assert max(map(ord, texts)) > 0xFFFF and min(map(ord, texts)) < 0x20
    schemas, decoded = set(), set()
    for _ in range(1000):
        d = cheap_mutated_wire(rng)
        if isinstance(d, dict) and isinstance(d.get("schema"), str):
            schemas.add(d["schema"])
        try:
            decoded.add(type(P.decode(pack(d))[0]))
        except P.ProtocolError:
            pass
    assert {P.schema_name(t) for t in TYPES} <= schemas, schemas
    assert len(decoded) >= len(TYPES) // 2, decoded  # mutants near enough to valid to decode


# ---------------------------------------------------------------- protocol.decode


@pytest.mark.parametrize("divisor", SHARES)
def test_random_bytes_raise_only_protocol_error(divisor):
    n = [0]

    @fuzz_settings(floor("bytes", divisor))
    @given(st.binary(max_size=400))
    def check(data):
        decode_everywhere(data)
        n[0] += 1

    check()
    for data in (b"", b"\xc1", b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\x91" * 100_000,
                 b"\x00" * (P.MAX_BYTES + 1), "not bytes", None, 12):
        decode_everywhere(data)
        n[0] += 1
    assert n[0] >= floor("bytes", divisor)


@pytest.mark.slow
@pytest.mark.parametrize("divisor", SHARES)
def test_msgpack_of_any_shape_raises_only_protocol_error(divisor):
    n = [0]
    per_example = 2 + 2 * CHEAP_MSGPACK_PER_EXAMPLE

    def envelope(schema, fields) -> dict:  # a right-looking envelope around fields of any shape
        return {"schema": schema, "version": P.SCHEMA_VERSION, "seq": 0, "stamp_ns": 0, **fields}

    @fuzz_settings(-(-floor("msgpack", divisor) // per_example))  # rounded up
    @given(values, schema_names, st.dictionaries(st.text(max_size=12), values, max_size=8), st.integers(0, 2**32 - 1))
    def check(value, schema, fields, seed):
        decode_everywhere(pack(value))  # any msgpack value
        decode_everywhere(pack(envelope(schema, fields)))
        r = cheap_rng(seed)
        for _ in range(CHEAP_MSGPACK_PER_EXAMPLE):
            decode_everywhere(pack(cheap_value(r)))
            fields = {cheap_key(r): cheap_value(r) for _ in range(r.randrange(9))}
            decode_everywhere(pack(envelope(SCHEMA_NAMES[r.randrange(len(SCHEMA_NAMES))], fields)))
        n[0] += per_example

    check()
    assert n[0] >= floor("msgpack", divisor)


def _structured_mutants(d: dict, rng: np.random.Generator, n: int) -> list[dict]:
    """n copies of the wire map d, each with one nested value replaced by a SPECIAL one."""
    paths = _paths(d)[1:] or [()]
    out = []
    for _ in range(n):
        path = paths[int(rng.integers(0, len(paths)))]
        new = SPECIAL[int(rng.integers(0, len(SPECIAL)))]
        m = _replace(d, path, new)
        out.append(m if isinstance(m, dict) else {"schema": m})
    return out


@pytest.mark.slow
@pytest.mark.parametrize("divisor", SHARES)
def test_mutated_valid_messages_raise_only_protocol_error(divisor):
    n = [0]

    @fuzz_settings(-(-floor("mutated", divisor) // (1 + STRUCTURED_PER_EXAMPLE)))  # rounded up
    @given(mutated_wire(), st.integers(0, 2**32 - 1))
    def check(d, seed):
        decode_everywhere(pack(d))
        rng = np.random.default_rng([FUZZ_SEED, seed])
        for m in _structured_mutants(d, rng, STRUCTURED_PER_EXAMPLE):
            data = pack(m)
            for expect in (None, P.MESSAGE_TYPES.get(str(m.get("schema", ""))[5:])):
                try:
                    msg, _, _ = P.decode(data, expect)
                except P.ProtocolError:
                    continue
                _check_accepted(msg)
        n[0] += 1 + STRUCTURED_PER_EXAMPLE

    check()
    assert n[0] >= floor("mutated", divisor)


def test_envelopes_and_schema_versions_are_refused():
    """Not random: every message type with each wrong envelope value is refused."""
    for msg in VALID:
        d = wire(msg)
        bad = [("version", v) for v in (0, 2, -1, 2**40, "1", 1.0, True, None)]
        bad += [("seq", v) for v in (-1, 1.5, "0", True, None)] + [("stamp_ns", v) for v in (1.5, "0", None)]
        bad += [("schema", v) for v in ("hunt.Nope", P.schema_name(msg)[5:], None, 3, ["hunt.Sense"])]
        for key, value in bad:
            data = pack({**d, key: value})
            for expect in (None, type(msg)):
                try:
                    P.decode(data, expect)
                except P.ProtocolError as exc:
                    assert f"'{key}'" in str(exc)
                else:
                    raise AssertionError(f"{type(msg).__name__} with {key} = {value!r} was accepted")


def _check_path(monkeypatch, path: str) -> list:
    """Make protocol._receptions check a block by `path` ("floats" / "numpy": as in a process
    without the kernels, e.g. the world or the recorder, up to / above _FEW_PACKETS packets;
    "kernel", "kernel-few": the compiled check, as in an agent); the list counts the
    kernel's calls."""
    calls = []
    if path in ("kernel", "kernel-few"):
        if not kernels.available():
            pytest.skip(f"the kernels are off: {kernels.why_not()}")
        real = kernels.receptions_check
        monkeypatch.setattr(kernels, "receptions_check", lambda a, lim: calls.append(len(a)) or real(a, lim))
    else:
        monkeypatch.setattr(kernels, "loaded", lambda: False)
    return calls


@pytest.mark.parametrize("M, path", [(3, "floats"), (20, "numpy"), (20, "kernel"), (3, "kernel-few")])
def test_the_receptions_block_is_checked_packet_by_packet(M, path, monkeypatch):
    """Not random: Sense.receptions travels as a bin of (M, 8) little-endian float64
    (protocol module docstring); each bad value in it is refused naming its packet and item,
    a bin of the wrong length is refused, and the list form decodes to the same Sense; by
    each of the three checks (floats for a few packets, numpy, the compiled one)."""
    assert 3 <= P._FEW_PACKETS < 20
    calls = _check_path(monkeypatch, path)
    recs = (_REC, Reception(5, -40.0, -1.0, 0.3, 0.4, 0.1, -0.2, 0.3)) + tuple(
        Reception(n, -float(n), 0.1 * n, 0.0, 0.0, 0.0, 0.0, 0.0) for n in range(M - 2))
    msg = dataclasses.replace(VALID[0], receptions=recs)
    d = wire(msg)
    block = np.frombuffer(d["receptions"], dtype="<f8").reshape(M, 8)
    np.testing.assert_array_equal(block, np.array(recs, dtype=float))  # the layout, row by row
    bad = [(0, math.nan), (0, -1.0), (0, 2.5), (0, P.MAX_ROBOT_ID + 1.0), (0, math.inf),
           (1, P.MAX_RSS_DB * 1.01), (1, math.nan), (2, -math.inf), (4, P.MAX_ABS * 2), (7, math.nan)]
    for i in (0, 1, M - 1):
        for j, value in bad:
            b = block.copy()
            b[i, j] = value
            with pytest.raises(P.ProtocolError, match=re.escape(f"field 'receptions[{i}][{j}]'")):
                P.decode(pack({**d, "receptions": b.astype("<f8").tobytes()}), P.Sense)
    for length in (1, 63, 65, 64 * (P.MAX_ITEMS + 1)):
        with pytest.raises(P.ProtocolError, match="field 'receptions'"):
            P.decode(pack({**d, "receptions": bytes(length)}), P.Sense)
    got, _, _ = P.decode(pack({**d, "receptions": [list(r) for r in recs]}), P.Sense)
    assert got == msg and list(got.receptions) == list(recs)
    assert type(got.receptions[0].sender) is int
    empty, _, _ = P.decode(pack({**d, "receptions": b""}), P.Sense)
    assert len(empty.receptions) == 0 and not empty.receptions
    assert (len(calls) >= 30) == path.startswith("kernel")  # the path under test ran (30 bad blocks)


def test_the_proximity_list_is_checked_return_by_return():
    """Not random: Sense.proximity (a list of [range, bearing]) decodes by a fast path when
    every return is two floats in bounds; each bad return or value is refused naming it,
    whichever item is bad, and ints and an empty list decode as the checking path has them."""
    rets = tuple((1.0 + 0.5 * n, -3.0 + 0.6 * n) for n in range(10))
    msg = dataclasses.replace(VALID[0], proximity=rets)
    d = wire(msg)
    got, _, _ = P.decode(pack(d), P.Sense)
    assert got == msg and got.proximity == rets and all(type(r) is tuple for r in got.proximity)
    bad_values = [math.nan, math.inf, -math.inf, P.MAX_ABS * 2, "1.0", None, True]
    for i in (0, 4, 9):
        for j in (0, 1):
            for value in bad_values:
                items = [list(r) for r in rets]
                items[i][j] = value
                with pytest.raises(P.ProtocolError, match=re.escape(f"field 'proximity[{i}][{j}]'")):
                    P.decode(pack({**d, "proximity": items}), P.Sense)
        for item in ([1.0], [1.0, 2.0, 3.0], 1.0, None, {"r": 1.0}):
            items = [list(r) for r in rets]
            items[i] = item
            with pytest.raises(P.ProtocolError, match=re.escape(f"field 'proximity[{i}]'")):
                P.decode(pack({**d, "proximity": items}), P.Sense)
    for v in (None, 1.0, {"a": 1}, [[1.0, 2.0]] * (P.MAX_ITEMS + 1)):
        with pytest.raises(P.ProtocolError, match="field 'proximity'"):
            P.decode(pack({**d, "proximity": v}), P.Sense)
    ints, _, _ = P.decode(pack({**d, "proximity": [[2, 1], [3.0, 0]]}), P.Sense)
    assert ints.proximity == ((2.0, 1.0), (3.0, 0.0)) and all(type(x) is float for r in ints.proximity for x in r)
    empty, _, _ = P.decode(pack({**d, "proximity": []}), P.Sense)
    assert empty.proximity == ()


def test_the_compiled_receptions_check_decides_as_numpy_does(monkeypatch):
    """Random: 3000 blocks of 1-40 packets, most with one to three bad values (NaN, +-inf,
    out of range, a fractional or negative sender, values just inside and just outside each
    bound), decoded by the compiled check and by numpy: the same accepted blocks, and for
    the refused ones the same error."""
    if not kernels.available():
        pytest.skip(f"the kernels are off: {kernels.why_not()}")
    rng = np.random.default_rng(13)
    lim = P._PACKET_LIMITS
    edges = [math.nan, math.inf, -math.inf, 0.5, -1.0, -0.0]
    d = wire(VALID[0])
    outcomes = {"numpy": [], "kernel": []}
    blocks = []
    for _ in range(3000):
        M = int(rng.integers(1, 41))
        b = rng.uniform(-1.0, 1.0, size=(M, 8)) * lim * 0.999
        b[:, 0] = rng.integers(0, P.MAX_ROBOT_ID + 1, size=M)
        for _ in range(int(rng.integers(0, 4))):
            i, j = int(rng.integers(0, M)), int(rng.integers(0, 8))
            pick = rng.random()
            if pick < 0.4:
                b[i, j] = edges[int(rng.integers(0, len(edges)))]
            else:  # on either side of the bound
                b[i, j] = float(rng.choice([-1.0, 1.0])) * lim[j] * float(rng.choice([1.0, 1.0 + 1e-12, 1.5]))
        blocks.append(pack({**d, "receptions": b.astype("<f8").tobytes()}))
    for path in outcomes:
        with monkeypatch.context() as m:
            _check_path(m, path)
            for data in blocks:
                try:
                    got, _, _ = P.decode(data, P.Sense)
                    outcomes[path].append(got.receptions.array.tobytes())
                except P.ProtocolError as exc:
                    outcomes[path].append(str(exc))
    refused = sum(isinstance(o, str) for o in outcomes["numpy"])
    assert 1000 < refused < 2800  # both kinds well represented
    assert outcomes["kernel"] == outcomes["numpy"]


def _byte_mutants(data: bytes, rng: np.random.Generator, n: int) -> list[bytes]:
    """n byte-level mutants of `data`: flips, overwrites, truncations, insertions, deletions,
    repeated slices and splices with random bytes."""
    out = []
    b = np.frombuffer(data, dtype=np.uint8)
    for _ in range(n):
        kind = int(rng.integers(0, 7))
        m = b.copy()
        if kind == 0:  # flip bits
            idx = rng.integers(0, m.size, size=int(rng.integers(1, 4)))
            m[idx] ^= (1 << rng.integers(0, 8, size=idx.size)).astype(np.uint8)
        elif kind == 1:  # overwrite bytes with random / boundary values
            idx = rng.integers(0, m.size, size=int(rng.integers(1, 4)))
            m[idx] = rng.choice([0x00, 0x7F, 0x80, 0xC0, 0xC1, 0xCB, 0xDC, 0xDD, 0xDE, 0xDF, 0xFF], size=idx.size)
        mb = m.tobytes()
        if kind == 2:
            mb = mb[: int(rng.integers(0, len(mb)))]
        elif kind == 3:
            at = int(rng.integers(0, len(mb) + 1))
            mb = mb[:at] + rng.bytes(int(rng.integers(1, 9))) + mb[at:]
        elif kind == 4:
            at = int(rng.integers(0, len(mb)))
            mb = mb[:at] + mb[at + int(rng.integers(1, 9)) :]
        elif kind == 5:
            a = int(rng.integers(0, len(mb)))
            mb = mb[:a] + mb[a : a + int(rng.integers(1, 32))] * int(rng.integers(2, 5)) + mb[a:]
        elif kind == 6:
            mb = mb + rng.bytes(int(rng.integers(1, 16)))
        out.append(mb)
    return out


@pytest.mark.parametrize("divisor", SHARES)
def test_byte_mutants_of_valid_encodings_raise_only_protocol_error(divisor):
    n = [0]
    encodings = [P.encode(m, seq=1, stamp_ns=2) for m in VALID]

    @fuzz_settings(-(-floor("byte_mutants", divisor) // MUTANTS_PER_EXAMPLE))  # rounded up
    @given(st.integers(0, len(encodings) - 1), st.integers(0, 2**32 - 1))
    def check(which, seed):
        rng = np.random.default_rng([FUZZ_SEED, seed])
        data = encodings[which]
        expect = type(VALID[which])
        for m in _byte_mutants(data, rng, MUTANTS_PER_EXAMPLE):
            for e in (None, expect):  # the receiver's expect and the recorder's (none)
                try:
                    msg, _, _ = P.decode(m, e)
                except P.ProtocolError:
                    continue
                _check_accepted(msg)
            n[0] += 1

    check()
    assert n[0] >= floor("byte_mutants", divisor)


@given(st.sampled_from(VALID), st.integers(0, 2**63 - 1), st.integers(-(2**63), 2**63 - 1))
@fuzz_settings(300)
def test_valid_messages_round_trip(msg, seq, stamp):
    got, s, t = P.decode(P.encode(msg, seq, stamp), type(msg))
    assert (s, t) == (seq, stamp)
    assert P.encode(got) == P.encode(msg)  # equal, NaN included (same float64 bits)


# ---------------------------------------------------------------- recordings: raw channels (JSON)


def _json_text(value) -> bytes:
    return json.dumps(M._null_nan(value) if isinstance(value, (dict, list)) else value,
                      allow_nan=True, default=repr).encode("utf-8", "surrogatepass")


def _from_json(schema, data) -> None:
    try:
        msg = M.message_from_json(schema, data)
    except P.ProtocolError:
        return
    _check_accepted(msg)


@pytest.mark.slow
@pytest.mark.parametrize("divisor", SHARES)
def test_recording_json_raises_only_protocol_error(divisor):
    n = [0]
    specials = [b"", b"null", b"[]", b"NaN", b'{"robot": ' + b"9" * 5000 + b"}", b'{"robot": 1' + b"0" * 30 + b"}",
                b'{"source": "\\ud800"}', b"[" * 50_000 + b"]" * 50_000, b'{"u": ' + b"[" * 2_000 + b"]" * 2_000 + b"}",
                b'{"target": [Infinity, -Infinity, NaN, 1e999]}', b"\xff\xfe\x00"]

    per_example = 1 + JSON_MUTANTS_PER_EXAMPLE + CHEAP_JSON_PER_EXAMPLE * JSON_MUTANTS_PER_EXAMPLE

    def text_and_mutants(schema, value, rng) -> None:
        text = _json_text({k: v for k, v in value.items() if k not in P.ENVELOPE} if isinstance(value, dict) else value)
        _from_json(schema, text)
        for m in _byte_mutants(text or b" ", rng, JSON_MUTANTS_PER_EXAMPLE - 1):
            _from_json(schema, m)

    @fuzz_settings(-(-floor("json", divisor) // per_example))  # rounded up
    @given(schema_names, mutated_wire() | values, st.integers(0, 2**32 - 1), st.sampled_from(specials))
    def check(schema, value, seed, special):
        rng = np.random.default_rng([FUZZ_SEED, seed])
        text_and_mutants(schema, value, rng)
        _from_json(schema, special)
        r = cheap_rng(seed)
        for _ in range(CHEAP_JSON_PER_EXAMPLE):  # as `mutated_wire() | values`: either, equally likely
            cheap = cheap_mutated_wire(r, str_keys=True) if r.random() < 0.5 else cheap_value(r, str_keys=True)
            text_and_mutants(SCHEMA_NAMES[r.randrange(len(SCHEMA_NAMES))], cheap, rng)
        n[0] += per_example

    check()
    for msg in VALID:  # the raw channels hold exactly this JSON: it decodes back to the message
        assert P.encode(M.message_from_json(P.schema_name(msg), M.message_json(msg))) == P.encode(msg)
    assert n[0] >= floor("json", divisor)


# ---------------------------------------------------------------- the scenario of a JoinReply


@st.composite
def mutated_scenario(draw):
    d = scenario_to_dict(Scenario())
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths(d)[1:]))
        op = draw(st.sampled_from(["replace", "replace", "delete", "extra"]))
        if op == "replace":
            d = _replace(d, path, draw(values))
        elif op == "delete":
            d = _delete(d, path)
        else:
            d = {**d, draw(st.text(max_size=8)): draw(values)}
        if not isinstance(d, dict):
            break
    return d


@pytest.mark.slow
@pytest.mark.parametrize("divisor", SHARES)
def test_join_reply_scenarios_raise_only_scenario_error(divisor):
    """What an agent does with a JoinReply: decode it, then scenario_from_dict its scenario
    (agent/node.py refuses to join on ScenarioError)."""
    n = [0]
    base = wire(VALID[-1])
    default = scenario_to_dict(Scenario())

    def join(sc) -> None:
        n[0] += 1
        try:
            reply, _, _ = P.decode(pack({**base, "scenario": sc}), P.JoinReply)
        except P.ProtocolError:
            return
        try:
            scenario_from_dict(reply.scenario)
        except ScenarioError:
            pass

    @fuzz_settings(-(-floor("scenario", divisor) // (1 + CHEAP_SCENARIO_PER_EXAMPLE)))  # rounded up
    @given(mutated_scenario(), st.integers(0, 2**32 - 1))
    def check(sc, seed):
        join(sc)
        r = cheap_rng(seed)
        for _ in range(CHEAP_SCENARIO_PER_EXAMPLE):
            join(cheap_mutated(r, default, duplicate=False, str_keys=True))

    check()
    assert n[0] >= floor("scenario", divisor)


def test_minimum_counts_add_up_to_the_issue_bar():
    assert sum(MIN_INPUTS.values()) >= TOTAL_INPUTS
    # every floor is fed whole in the CI group (.ci/run: -m integration), a quarter everyday
    full = [p for p in SHARES if p.values == (1,)]
    assert len(full) == 1 and {m.name for m in full[0].marks} >= {"integration", "slow"}
