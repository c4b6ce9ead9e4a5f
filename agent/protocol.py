"""Messages between the world and the robots: frozen dataclasses, msgpack on the wire.

Per tick k (dt = run.dt_s):
    world -> robot i : Sense    (own proprioception at t_k, camera + tracer of t_k, radio
                                 receptions of tick k-1 with the payloads sent then)
    robot i -> world : Actuate  (ideal torques u_k)
                       Radio    (broadcast payload: theta, v, Phi at t_k and the torque the
                                 actuator applies over [t_k, t_k+1])
                       Estimate (for the recorder only)
    world -> all     : Clock    (k, t, state of the run), Truth (recorder/launcher only)
    robot -> world   : JoinRequest (a query on world/join/<id|any>), answered by JoinReply

Wire format: a msgpack map {"schema": "hunt.Sense", "version": 1, "seq": n, "stamp_ns": t, ...fields}.
Sense.receptions, the one large field, travels as a msgpack bin: the (M, 8) block of
estimate.Receptions as little-endian float64, row by row (64 bytes a packet, the sender's id
as a float); decode also takes it as a list of 8-item lists, the form of recordings and JSON.
`decode` checks every field (type, shape, finiteness, ranges, sizes) and raises
ProtocolError naming the field; a node counts and drops such a message, never crashes.
Floats travel as float64, so a message decodes to exactly the values that were encoded.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from agent import kernels
from agent.estimate import NO_RECEPTIONS, RECEPTION_FIELDS, Reception, Receptions

SCHEMA_VERSION = 1
MAX_ITEMS = 4096  # longest list accepted in any field (robots, receptions, teammates)
MAX_BYTES = 4 * 1024 * 1024  # largest message accepted
MAX_ROBOT_ID = 1_000_000
MAX_ABS = 1e9  # largest magnitude of any float field (positions, speeds, torques, angles, times)
MAX_RSS_DB = 1000.0  # received signal strength: the filters take exp(rss / alpha) of it


class ProtocolError(ValueError):
    """A message that does not decode to a valid value; the text names the field."""


# ---------------------------------------------------------------- key expressions


def key_root(run: str) -> str:
    return f"hunt/{run}"


def key_robot(run: str, robot: int | str, topic: str) -> str:
    """hunt/<run>/robot/<id>/{sense,radio,actuate,estimate}; robot may be '*'."""
    return f"hunt/{run}/robot/{robot}/{topic}"


def key_world(run: str, topic: str) -> str:
    """hunt/<run>/world/{clock,truth,join,alive}."""
    return f"hunt/{run}/world/{topic}"


JOIN_ANY = "any"  # last chunk of a join key that asks the world to assign an id


def key_join(run: str, robot: int | str | None) -> str:
    """hunt/<run>/world/join/<id>: where a robot asks to join as <id>; .../join/any (robot
    None or < 0) asks for any free id; robot '*' gives the world's queryable. The id is in
    the key, not only in the request, so that the router's ACL ties it to the asker's
    credentials: robot-<i> may query join/<i> only (docs/SECURITY.md)."""
    if robot is None or (isinstance(robot, int) and robot < 0):
        robot = JOIN_ANY
    return f"hunt/{run}/world/join/{robot}"


def key_alive(run: str, robot: int | str) -> str:
    return f"hunt/{run}/alive/robot/{robot}"


def key_log(run: str, source: str) -> str:
    return f"hunt/{run}/log/{source}"


def robot_from_key(key: str) -> int | None:
    """The <id> of hunt/<run>/robot/<id>/... or hunt/<run>/alive/robot/<id>; None if absent."""
    parts = str(key).split("/")
    for n, p in enumerate(parts[:-1]):
        if p == "robot":
            try:
                return int(parts[n + 1])
            except ValueError:
                return None
    return None


# ---------------------------------------------------------------- messages


@dataclass(frozen=True)
class Sense:
    robot: int
    k: int
    t_s: float
    theta: float  # own body angle (precise, INS/compass)
    v: float  # own front wheel speed
    phi: float  # own steering angle
    tau_prev: tuple[float, float]  # torque the actuator applied over [t_k-1, t_k]
    u_prev: tuple[float, float]  # ideal command the world applied at tick k-1 (held if late)
    camera: tuple[float, float] | None  # (range m, bearing rad) of the target, Eq 73
    tracer: tuple[float, float] | None  # (x_it, y_it) m from the overhead tracer, Eq 77
    receptions: Receptions  # radio packets of tick k-1 (a tuple of Reception is converted)
    n_alive: int  # robots in the run (for logging only; the controller counts what it hears)
    # proximity sensor (ours, issue 14): (range m, bearing rad) of the nearest point of every
    # body within sensors.proximity_radius_m, nearest first, no ids; bearings as the camera's
    proximity: tuple[tuple[float, float], ...] = ()

    def __post_init__(self):
        if type(self.receptions) is not Receptions:
            object.__setattr__(self, "receptions", Receptions.of(self.receptions))


@dataclass(frozen=True)
class Actuate:
    robot: int
    k: int
    u: tuple[float, float]  # ideal [u1, u2]
    # what the robot's radio broadcasts this tick, (theta, v, Phi, tau1, tau2) as the Radio
    # message holds them; None: the radio is silent (no teammate hears the robot this tick).
    # Carried with the command so that a robot sends the world one message a tick (issue 15).
    radio: tuple[float, float, float, float, float] | None = None

    def broadcast(self) -> "Radio | None":
        """The Radio packet the world's medium sends on (None when silent)."""
        if self.radio is None:
            return None
        th, v, phi, t1, t2 = self.radio
        return Radio(robot=self.robot, k=self.k, theta=th, v=v, phi=phi, tau=(t1, t2))


@dataclass(frozen=True)
class Radio:
    """A robot's broadcast as the medium takes it (Actuate.radio). In recordings of format
    <= 2 also its own channel robot/<i>/radio; no process sends it on the wire any more."""

    robot: int
    k: int
    theta: float
    v: float
    phi: float
    tau: tuple[float, float]


@dataclass(frozen=True)
class Estimate:
    robot: int
    k: int
    teammates: tuple[int, ...]
    rel_pos: tuple[tuple[float, float], ...]  # p_j - p_i per teammate
    target: tuple[float, float, float, float]  # X_hat_it (NaN before the first camera fix)
    force: tuple[float, float]  # F_hat_t^i


@dataclass(frozen=True)
class Clock:
    k: int
    t_s: float
    state: str  # "waiting" | "running" | "done"
    robots: tuple[int, ...]  # live robots at tick k


@dataclass(frozen=True)
class Truth:
    """True state at t_k and what the world applied over [t_k, t_k+1] (recorder only)."""

    k: int
    t_s: float
    robots: tuple[int, ...]
    states: tuple[tuple[float, ...], ...]  # (N, 8)
    u: tuple[tuple[float, float], ...]  # (N, 2) ideal command applied at tick k
    tau: tuple[tuple[float, float], ...]  # (N, 2) applied torque over [t_k, t_k+1] (NaN at the end)
    target: tuple[float, float, float, float]
    force: tuple[float, float]
    events: tuple[tuple[float, int, str], ...]  # membership events at this tick (t_s, robot, kind)
    # contacts that began over [t_k, t_k+1] (ours, issue 14): (t_s = t_k+1, body a, body b,
    # relative speed m/s at impact); a body is a robot id or -1 for the target (a < b)
    contacts: tuple[tuple[float, int, int, float], ...] = ()


@dataclass(frozen=True)
class Stats:
    """The world's message counts at the end of a run."""

    rejected: int  # malformed, impersonating or unknown-robot messages dropped
    late: int  # commands that missed their tick (held instead)
    rejected_commands: int  # non-finite torques refused before the physics
    latency_p50_ms: float  # sense sent -> actuate received (NaN if none)
    latency_p99_ms: float
    wall_s: float  # wall time of the tick loop (NaN for an agent)
    ticks: int  # ticks run


@dataclass(frozen=True)
class LogLine:
    """A process's log line, also published on hunt/<run>/log/<source> (recorder: foxglove.Log)."""

    level: str  # "info" | "warning" | "error"
    source: str  # "world", "agent 3", "launcher", ...
    text: str


@dataclass(frozen=True)
class JoinRequest:
    robot: int  # requested id, -1 = assign one
    nonce: str  # identifies the asking process in the world's log


@dataclass(frozen=True)
class JoinReply:
    accepted: bool
    robot: int
    reason: str
    scenario: dict  # agent.scenario.scenario_to_dict of the world's scenario
    clock: str  # "lockstep" | "realtime"


# per message type: fields whose floats may be NaN (all others must be finite)
_NAN_OK = {
    "Estimate": {"target", "force", "rel_pos"},
    "Truth": {"tau"},
    "Stats": {"latency_p50_ms", "latency_p99_ms", "wall_s"},
}
# (field, minimum, maximum) range checks
_RANGES = {
    "robot": (0, MAX_ROBOT_ID),
    "k": (0, 2**62),
    "n_alive": (0, MAX_ROBOT_ID),
    "t_s": (0.0, 1e9),
}
_K_MAX = _RANGES["k"][1]
_T_MIN, _T_MAX = _RANGES["t_s"][0], min(_RANGES["t_s"][1], MAX_ABS)
MESSAGE_TYPES = {
    c.__name__: c
    for c in (Sense, Actuate, Radio, Estimate, Clock, Truth, Stats, LogLine, JoinRequest, JoinReply)
}


ENVELOPE = ("schema", "version", "seq", "stamp_ns")
_FIELDS = {
    name: set(ENVELOPE) | {f.name for f in dataclasses.fields(cls)} for name, cls in MESSAGE_TYPES.items()
}


def schema_name(cls_or_msg) -> str:
    cls = cls_or_msg if isinstance(cls_or_msg, type) else type(cls_or_msg)
    return f"hunt.{cls.__name__}"


def _plain(value):
    if isinstance(value, Receptions):
        return [_plain(r) for r in value]
    if isinstance(value, Reception):
        return [value.sender, value.rss, value.psi, value.theta, value.v, value.phi, value.tau1, value.tau2]
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def to_wire(msg) -> dict:
    """The map that goes on the wire, without the envelope (also the JSON of the recorder)."""
    return {name: _plain(getattr(msg, name)) for name in _FIELD_NAMES[type(msg)]}


_FIELD_NAMES = {cls: tuple(f.name for f in dataclasses.fields(cls)) for cls in MESSAGE_TYPES.values()}
_SCHEMA_NAMES = {cls: schema_name(cls) for cls in MESSAGE_TYPES.values()}


def encode(msg, seq: int = 0, stamp_ns: int = 0) -> bytes:
    cls = type(msg)
    body = {"schema": _SCHEMA_NAMES[cls], "version": SCHEMA_VERSION, "seq": int(seq), "stamp_ns": int(stamp_ns)}
    for name in _FIELD_NAMES[cls]:
        # msgpack packs tuples as arrays itself, and a Receptions block as a bin (_packed):
        # the bytes equal packb of `to_wire(msg)` but for that block
        body[name] = getattr(msg, name)
    return msgpack.packb(body, use_bin_type=True, default=_packed)


def _packed(value):
    """msgpack's hook for the types it does not know: Sense.receptions as its bin."""
    if type(value) is Receptions:
        return value.array.astype("<f8", copy=False).tobytes()
    raise TypeError(f"cannot encode {type(value).__name__}")


# ---------------------------------------------------------------- validation


_SHORT = reprlib.Repr()  # the offending value in an error message: a few items of it, never all
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxtuple, _SHORT.maxdict = 2, 6, 6, 4
_SHORT.maxstring, _SHORT.maxlong, _SHORT.maxother = 60, 40, 60


def _fail(path: str, what: str, value) -> ProtocolError:
    text = _SHORT.repr(value)  # a flood of 4097-item lists must not cost a full repr each
    if len(text) > 60:
        text = text[:57] + "..."
    return ProtocolError(f"field '{path}': {what}, got {text}")


def _float(v, path, nan_ok=False) -> float:
    if type(v) is float and -MAX_ABS <= v <= MAX_ABS and path not in _RANGES:  # fast path
        return v
    if isinstance(v, bool) or not isinstance(v, (float, int)):
        raise _fail(path, "expected a number", v)
    f = float(v)
    if not nan_ok and not math.isfinite(f):
        raise _fail(path, "expected a finite number", v)
    if nan_ok and math.isinf(f):
        raise _fail(path, "expected a finite number or NaN", v)
    if abs(f) > MAX_ABS:
        raise _fail(path, f"magnitude above {MAX_ABS:g}", v)
    lo_hi = _RANGES.get(path)
    if lo_hi is not None and not (lo_hi[0] <= f <= lo_hi[1]):
        raise _fail(path, f"out of range [{lo_hi[0]}, {lo_hi[1]}]", v)
    return f


def _int(v, path) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(path, "expected an integer", v)
    lo_hi = _RANGES.get(path.split(".")[-1].split("[")[0])
    if lo_hi is not None and not (lo_hi[0] <= v <= lo_hi[1]):
        raise _fail(path, f"out of range [{lo_hi[0]}, {lo_hi[1]}]", v)
    return v


def _list(v, path, n: int | None = None) -> list:
    if not isinstance(v, (list, tuple)):
        raise _fail(path, "expected a list", v)
    if len(v) > MAX_ITEMS:
        raise _fail(path, f"list longer than {MAX_ITEMS}", f"<{len(v)} items>")
    if n is not None and len(v) != n:
        raise _fail(path, f"expected {n} items", v)
    return list(v)


def _floats(v, path, n, nan_ok=False) -> tuple[float, ...]:
    # fast path: a list of n floats within +-MAX_ABS (NaN fails the comparison); anything
    # else takes the checking path below, which names the offending item
    if type(v) is list and (n is None or len(v) == n) and len(v) <= MAX_ITEMS:
        for x in v:
            if type(x) is not float or not -MAX_ABS <= x <= MAX_ABS:
                break
        else:
            return tuple(v)
    return tuple(_float(x, f"{path}[{i}]", nan_ok) for i, x in enumerate(_list(v, path, n)))


def _pairs(v, path) -> tuple[tuple[float, float], ...]:
    """A list of [float, float] (Sense.proximity). Fast path: every item a list of two floats
    within +-MAX_ABS (a crowd of 48 robots has ~10, each checked by _floats with its own
    path string cost ~2 us); anything else takes the checking path, which names the item."""
    if type(v) is list and len(v) <= MAX_ITEMS:
        out = []
        for p in v:
            if type(p) is not list or len(p) != 2:
                break
            a, b = p
            if type(a) is not float or type(b) is not float or not (-MAX_ABS <= a <= MAX_ABS and -MAX_ABS <= b <= MAX_ABS):
                break
            out.append((a, b))
        else:
            return tuple(out)
    return tuple(_floats(p, f"{path}[{i}]", 2) for i, p in enumerate(_list(v, path)))


def _str(v, path, choices=None, max_len=256) -> str:
    if not isinstance(v, str):
        raise _fail(path, "expected a string", v)
    if len(v) > max_len:
        raise _fail(path, f"string longer than {max_len}", v)
    if choices is not None and v not in choices:
        raise _fail(path, f"expected one of {choices}", v)
    return v


_PACKET_BYTES = 8 * RECEPTION_FIELDS
_FEW_PACKETS = 6  # without the kernels, up to this many packets are checked as floats, not by numpy
# |value| bounds of a packet's items: sender id, signal strength, then the 6 other floats
_PACKET_LIMITS = np.array([MAX_ROBOT_ID, MAX_RSS_DB] + [MAX_ABS] * (RECEPTION_FIELDS - 2))


def _receptions(v) -> Receptions:
    """Sense.receptions: the bin of the wire (the (M, 8) float64 block, checked a whole block
    at a time), or a list of 8-item lists (recordings, JSON). Every packet: a sender id, an
    integer in [0, MAX_ROBOT_ID], then 7 finite floats within +-MAX_ABS, the signal strength
    within +-MAX_RSS_DB. A bad value is named by its packet and item.

    The block's check: compiled (kernels.receptions_check) in a process that has loaded the
    kernels, i.e. an agent; else by numpy, or as floats up to _FEW_PACKETS packets. For 31
    packets ~3 us hot and ~30-45 with the caches evicted compiled, ~16 / ~98 by numpy; for 3
    packets ~3.5 / ~43 compiled, ~11 / ~83 as floats (issue 15, sessions 12-13); a list of
    lists ~38 us hot."""
    if type(v) is bytes:
        if len(v) % _PACKET_BYTES or len(v) // _PACKET_BYTES > MAX_ITEMS:
            raise _fail("receptions", f"expected at most {MAX_ITEMS} packets of {_PACKET_BYTES} bytes "
                        f"(8 little-endian float64)", f"<{len(v)} bytes>")
        if not v:
            return NO_RECEPTIONS
        a = np.frombuffer(v, dtype="<f8").astype(np.float64).reshape(-1, RECEPTION_FIELDS)
        bad = kernels.receptions_check(a, _PACKET_LIMITS) if kernels.loaded() else None
        if bad is not None:
            if bad < 0:
                return Receptions(a)
        elif len(a) <= _FEW_PACKETS:  # numpy's per-call cost loses on a few packets: floats
            x, F = a.ravel().tolist(), RECEPTION_FIELDS
            s, rss, rest = x[0::F], x[1::F], [y for n in range(2, F) for y in x[n::F]]
            try:
                finite = math.isfinite(math.fsum(x))  # NaN or +-inf anywhere: not finite
            except (ValueError, OverflowError):  # inf - inf
                finite = False
            if (finite and min(s) >= 0 and max(s) <= MAX_ROBOT_ID and all(map(float.is_integer, s))
                    and -MAX_RSS_DB <= min(rss) and max(rss) <= MAX_RSS_DB
                    and -MAX_ABS <= min(rest) and max(rest) <= MAX_ABS):
                return Receptions(a)
        else:
            s = a[:, 0]
            if (np.abs(a) <= _PACKET_LIMITS).all() and s.min() >= 0 and (np.floor(s) == s).all():  # NaN fails <=
                return Receptions(a)
        rows = a.tolist()
        for i, row in enumerate(rows):  # name the first bad item
            if not (0 <= row[0] <= MAX_ROBOT_ID and math.floor(row[0]) == row[0]):
                raise _fail(f"receptions[{i}][0]", f"sender id must be an integer in [0, {MAX_ROBOT_ID}]", row[0])
            _reception([int(row[0]), *row[1:]], f"receptions[{i}]")
        raise _fail("receptions", "malformed packets", f"<{len(v)} bytes>")  # not reached
    return Receptions.of([_reception(r, f"receptions[{i}]") for i, r in enumerate(_list(v, "receptions"))])


def _reception(v, path) -> Reception:
    if type(v) is list and len(v) == 8 and type(v[0]) is int and 0 <= v[0] <= MAX_ROBOT_ID:  # fast path
        for x in v[1:]:
            if type(x) is not float or not -MAX_ABS <= x <= MAX_ABS:
                break
        else:
            if -MAX_RSS_DB <= v[1] <= MAX_RSS_DB:
                return Reception(*v)
    items = _list(v, path, 8)
    sender = _int(items[0], f"{path}[0]")
    if not 0 <= sender <= MAX_ROBOT_ID:
        raise _fail(f"{path}[0]", f"sender id must be an integer in [0, {MAX_ROBOT_ID}]", sender)
    f = [_float(x, f"{path}[{i + 1}]") for i, x in enumerate(items[1:])]
    if not -MAX_RSS_DB <= f[0] <= MAX_RSS_DB:
        raise _fail(f"{path}[1]", f"signal strength outside +-{MAX_RSS_DB:g} dB", f[0])
    return Reception(sender, *f)


def _contact(v, path) -> tuple[float, int, int, float]:
    items = _list(v, path, 4)
    a, b = _int(items[1], f"{path}[1]"), _int(items[2], f"{path}[2]")
    for n, x in ((1, a), (2, b)):
        if not -1 <= x <= MAX_ROBOT_ID:
            raise _fail(f"{path}[{n}]", f"body must be a robot id or -1 (the target), out of range [-1, {MAX_ROBOT_ID}]", x)
    if a == b:
        raise _fail(path, "a contact needs two different bodies", v)
    speed = _float(items[3], f"{path}[3]")
    if speed < 0.0:
        raise _fail(f"{path}[3]", "relative speed must be >= 0", speed)
    return (_float(items[0], f"{path}[0]"), a, b, speed)


def _sense_checked(d: dict) -> Sense:
    """Sense from its wire map field by field, naming the first bad one (the fast path of
    _decode_fields takes the usual message; tests/test_fuzz.py holds the two together)."""
    g = d.get
    return _sense(g, _int(g("robot"), "robot"), _int(g("k"), "k"), _float(g("t_s"), "t_s"),
                  _float(g("theta"), "theta"), _float(g("v"), "v"), _float(g("phi"), "phi"),
                  _int(g("n_alive"), "n_alive"))


def _sense(g, robot: int, k: int, t_s: float, theta: float, v: float, phi: float, n_alive: int) -> Sense:
    """Sense with its scalars checked already; the other fields are checked here (g: the
    wire map's get)."""
    cam, tr = g("camera"), g("tracer")
    return Sense(
        robot=robot, k=k, t_s=t_s, theta=theta, v=v, phi=phi,
        tau_prev=_floats(g("tau_prev"), "tau_prev", 2),
        u_prev=_floats(g("u_prev"), "u_prev", 2),
        camera=None if cam is None else _floats(cam, "camera", 2),
        tracer=None if tr is None else _floats(tr, "tracer", 2),
        receptions=_receptions(g("receptions")),
        n_alive=n_alive,
        proximity=_pairs(g("proximity"), "proximity"),
    )


def _decode_fields(name: str, d: dict):
    nan_ok = _NAN_OK.get(name, set())
    g = d.get
    if name == "Sense":
        r, k, t, th, v, ph, n = g("robot"), g("k"), g("t_s"), g("theta"), g("v"), g("phi"), g("n_alive")
        # fast path (an agent decodes one a tick): the seven scalars checked at once, exactly
        # what _int and _float accept for them (ints within their _RANGES, floats within
        # +-MAX_ABS, t_s within its range); anything else goes to _sense_checked, which names it
        if (type(r) is int and 0 <= r <= MAX_ROBOT_ID and type(k) is int and 0 <= k <= _K_MAX
                and type(n) is int and 0 <= n <= MAX_ROBOT_ID and type(t) is float and _T_MIN <= t <= _T_MAX
                and type(th) is float and -MAX_ABS <= th <= MAX_ABS and type(v) is float
                and -MAX_ABS <= v <= MAX_ABS and type(ph) is float and -MAX_ABS <= ph <= MAX_ABS):
            return _sense(g, r, k, t, th, v, ph, n)
        return _sense_checked(d)
    if name == "Actuate":
        radio = g("radio")
        return Actuate(robot=_int(g("robot"), "robot"), k=_int(g("k"), "k"), u=_floats(g("u"), "u", 2),
                       radio=None if radio is None else _floats(radio, "radio", 5))
    if name == "Radio":
        return Radio(
            robot=_int(g("robot"), "robot"),
            k=_int(g("k"), "k"),
            theta=_float(g("theta"), "theta"),
            v=_float(g("v"), "v"),
            phi=_float(g("phi"), "phi"),
            tau=_floats(g("tau"), "tau", 2),
        )
    if name == "Estimate":
        mates = tuple(_int(x, f"teammates[{i}]") for i, x in enumerate(_list(g("teammates"), "teammates")))
        rel = _list(g("rel_pos"), "rel_pos", len(mates))
        return Estimate(
            robot=_int(g("robot"), "robot"),
            k=_int(g("k"), "k"),
            teammates=mates,
            rel_pos=tuple(_floats(p, f"rel_pos[{i}]", 2, "rel_pos" in nan_ok) for i, p in enumerate(rel)),
            target=_floats(g("target"), "target", 4, True),
            force=_floats(g("force"), "force", 2, True),
        )
    if name == "Clock":
        return Clock(
            k=_int(g("k"), "k"),
            t_s=_float(g("t_s"), "t_s"),
            state=_str(g("state"), "state", ("waiting", "running", "done")),
            robots=tuple(_int(x, f"robots[{i}]") for i, x in enumerate(_list(g("robots"), "robots"))),
        )
    if name == "Truth":
        ids = tuple(_int(x, f"robots[{i}]") for i, x in enumerate(_list(g("robots"), "robots")))
        n = len(ids)
        return Truth(
            k=_int(g("k"), "k"),
            t_s=_float(g("t_s"), "t_s"),
            robots=ids,
            states=tuple(_floats(s, f"states[{i}]", 8) for i, s in enumerate(_list(g("states"), "states", n))),
            u=tuple(_floats(s, f"u[{i}]", 2) for i, s in enumerate(_list(g("u"), "u", n))),
            tau=tuple(_floats(s, f"tau[{i}]", 2, True) for i, s in enumerate(_list(g("tau"), "tau", n))),
            target=_floats(g("target"), "target", 4),
            force=_floats(g("force"), "force", 2),
            events=tuple(
                (
                    _float(_list(e, f"events[{i}]", 3)[0], f"events[{i}][0]"),
                    _int(e[1], f"events[{i}][1]"),
                    _str(e[2], f"events[{i}][2]", ("join", "leave")),
                )
                for i, e in enumerate(_list(g("events"), "events"))
            ),
            contacts=tuple(_contact(c, f"contacts[{i}]") for i, c in enumerate(_list(g("contacts"), "contacts"))),
        )
    if name == "Stats":
        return Stats(
            rejected=_int(g("rejected"), "rejected"),
            late=_int(g("late"), "late"),
            rejected_commands=_int(g("rejected_commands"), "rejected_commands"),
            latency_p50_ms=_float(g("latency_p50_ms"), "latency_p50_ms", True),
            latency_p99_ms=_float(g("latency_p99_ms"), "latency_p99_ms", True),
            wall_s=_float(g("wall_s"), "wall_s", True),
            ticks=_int(g("ticks"), "ticks"),
        )
    if name == "LogLine":
        return LogLine(
            level=_str(g("level"), "level", ("info", "warning", "error")),
            source=_str(g("source"), "source", max_len=64),
            text=_str(g("text"), "text", max_len=4096),
        )
    if name == "JoinRequest":
        robot = g("robot")
        robot = -1 if robot == -1 and not isinstance(robot, bool) else _int(robot, "robot")
        return JoinRequest(robot=robot, nonce=_str(g("nonce"), "nonce"))
    if name == "JoinReply":
        sc = g("scenario")
        if not isinstance(sc, dict):
            raise _fail("scenario", "expected a map", sc)
        return JoinReply(
            accepted=_bool(g("accepted"), "accepted"),
            robot=_int(g("robot"), "robot"),
            reason=_str(g("reason"), "reason", max_len=1024),
            scenario=sc,
            clock=_str(g("clock"), "clock", ("lockstep", "realtime")),
        )
    raise ProtocolError(f"field 'schema': unknown message type {name!r}")


def _bool(v, path) -> bool:
    if not isinstance(v, bool):
        raise _fail(path, "expected true or false", v)
    return v


def decode(data: bytes, expect: type | None = None) -> tuple[Any, int, int]:
    """bytes -> (message, seq, stamp_ns). Raises ProtocolError naming the bad field."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("field '<message>': expected bytes")
    if len(data) > MAX_BYTES:
        raise ProtocolError(f"field '<message>': larger than {MAX_BYTES} bytes ({len(data)})")
    try:
        d = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"field '<message>': not msgpack ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise _fail("<message>", "expected a map", d)
    schema = d.get("schema")
    if not isinstance(schema, str) or not schema.startswith("hunt."):
        raise _fail("schema", "expected 'hunt.<Type>'", schema)
    name = schema[5:]
    if name not in MESSAGE_TYPES:
        raise _fail("schema", "unknown message type", schema)
    if expect is not None and name != expect.__name__:
        raise _fail("schema", f"expected {schema_name(expect)}", schema)
    version = d.get("version")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise _fail("version", f"unsupported schema version (this build speaks {SCHEMA_VERSION})", version)
    seq = d.get("seq", 0)
    stamp = d.get("stamp_ns", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise _fail("seq", "expected a non-negative integer", seq)
    if isinstance(stamp, bool) or not isinstance(stamp, int):
        raise _fail("stamp_ns", "expected an integer", stamp)
    known = _FIELDS[name]
    if not known.issuperset(d):  # C-level over the keys; the first unknown one is named below
        extra = [key for key in d if key not in known]
        raise _fail(str(extra[0]), f"unknown field of {schema}", d[extra[0]])
    try:
        msg = _decode_fields(name, d)
    except ProtocolError:
        raise
    except (TypeError, ValueError, IndexError, KeyError, OverflowError) as exc:
        raise ProtocolError(f"field '<{name}>': malformed ({exc})") from None
    return msg, seq, stamp
