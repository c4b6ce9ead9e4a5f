"""Foxglove channels of a recording: the run drawn from truth, estimates and log lines.

Pure functions and one small stateful builder (trails, who left); no zenoh, no file. Every
message is built with the official foxglove-sdk message types (foxglove.messages) and
encoded by the SDK as protobuf; `CHANNELS` gives each channel's definition (topic, schema
name, schema encoding "protobuf", schema data = the SDK's FileDescriptorSet, message encoding
"protobuf"), which is what the recorder writes and what a live server advertises.

Topics (frame "world" is the arena, x east, y north, z up; sizes in m):
    /foxglove/scene      foxglove.SceneUpdate, every tick: each live robot a box with a heading
                         arrow and its id as text, drawn in its own frame robot/<id> (frame
                         locked: /foxglove/tf moves it); the target a sphere in frame
                         "target"; robots that left are deleted. Each tick's message differs
                         from the last only by robots that came or went and its timestamps,
                         so it costs the file almost nothing
    /foxglove/trails     foxglove.SceneUpdate, every `trail_every` ticks: the recent paths of
                         the robots and the target as line strips
    /foxglove/estimates  foxglove.SceneUpdate, every `trail_every` ticks, one message per
                         robot i: lines from i to where it believes its teammates are, and a
                         small sphere where it believes the target is (drawn from i's true
                         position at that tick; the estimates are relative, Eqs 51, 76)
    /foxglove/tf         foxglove.FrameTransforms, every tick: world -> robot/<id>, world -> target
    /foxglove/log        foxglove.Log, every log line of the world, the agents and the recorder
Timestamps are the world's stamp of the tick (the MCAP publish_time of its truth message).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import foxglove.messages as FM

from agent import protocol as P
from agent.params import Scenario

SCENE = "foxglove.SceneUpdate"
TRANSFORMS = "foxglove.FrameTransforms"
LOG = "foxglove.Log"
_TYPES = {SCENE: FM.SceneUpdate, TRANSFORMS: FM.FrameTransforms, LOG: FM.Log}

TOPIC_SCENE = "/foxglove/scene"
TOPIC_TRAILS = "/foxglove/trails"
TOPIC_ESTIMATES = "/foxglove/estimates"
TOPIC_TF = "/foxglove/tf"
TOPIC_LOG = "/foxglove/log"
TOPICS = {TOPIC_SCENE: SCENE, TOPIC_TRAILS: SCENE, TOPIC_ESTIMATES: SCENE, TOPIC_TF: TRANSFORMS,
          TOPIC_LOG: LOG}
FRAME_WORLD = "world"
FRAME_TARGET = "target"
ENCODING = "protobuf"  # MCAP message encoding and schema encoding of every Foxglove channel


@dataclass(frozen=True)
class ChannelDef:
    """What a Foxglove channel is: MCAP channel + schema, or a live server's advertisement."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes  # a protobuf FileDescriptorSet (foxglove-sdk's, as shipped)
    message_encoding: str


def schema_data(name: str) -> bytes:
    """The official protobuf schema of Foxglove message type `name`: the FileDescriptorSet
    that foxglove-sdk ships with the type (and writes into its own MCAP files)."""
    schema = _TYPES[name].get_schema()
    assert schema.name == name and schema.encoding == ENCODING, (schema.name, schema.encoding)
    return bytes(schema.data)


CHANNELS: dict[str, ChannelDef] = {
    topic: ChannelDef(topic, name, ENCODING, schema_data(name), ENCODING) for topic, name in TOPICS.items()
}

LOG_LEVELS = {"info": FM.LogLevel.Info, "warning": FM.LogLevel.Warning, "error": FM.LogLevel.Error}
# drawn coordinates and rotations on binary grids (the raw channels keep the values): a
# multiple of a power of two leaves the low bytes of its 64-bit float zero, which zstd
# compresses (a decimal rounding leaves them random: 0.3 MB more in a 16-robot 30 s file)
GRID_M = 2.0**-13  # m, 0.12 mm
QUATERNION_GRID = 2.0**-20  # quaternion components (norm within 1e-6 of 1)
_INV_GRID, _INV_QGRID = 1.0 / GRID_M, 1.0 / QUATERNION_GRID
_WHITE = FM.Color(r=1.0, g=1.0, b=1.0, a=1.0)
_IDENTITY = FM.Pose(position=FM.Vector3(x=0.0, y=0.0, z=0.0), orientation=FM.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
# tab10: robot i gets _PALETTE[i % 10]
_PALETTE = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173), (0.839, 0.153, 0.157),
            (0.580, 0.404, 0.741), (0.549, 0.337, 0.294), (0.890, 0.467, 0.761), (0.498, 0.498, 0.498),
            (0.737, 0.741, 0.133), (0.090, 0.745, 0.812))
_TARGET_RGB = (0.85, 0.1, 0.1)


# ------------------------------------------------------------------------------ basics


def timestamp(ns: int) -> FM.Timestamp:
    ns = max(0, int(ns))
    return FM.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def color(robot: int | None, alpha: float = 1.0) -> FM.Color:
    r, g, b = _TARGET_RGB if robot is None else _PALETTE[robot % len(_PALETTE)]
    return FM.Color(r=r, g=g, b=b, a=alpha)


def grid(v: float) -> float:
    """v on the GRID_M grid (a non-finite v as it is)."""
    return round(v * _INV_GRID) * GRID_M if math.isfinite(v) else v


def vec(x: float, y: float, z: float = 0.0) -> FM.Vector3:
    try:
        return FM.Vector3(x=round(x * _INV_GRID) * GRID_M, y=round(y * _INV_GRID) * GRID_M,
                          z=round(z * _INV_GRID) * GRID_M)
    except (ValueError, OverflowError):  # NaN, inf
        return FM.Vector3(x=grid(x), y=grid(y), z=grid(z))


def point(x: float, y: float, z: float = 0.0) -> FM.Point3:
    try:
        return FM.Point3(x=round(x * _INV_GRID) * GRID_M, y=round(y * _INV_GRID) * GRID_M,
                         z=round(z * _INV_GRID) * GRID_M)
    except (ValueError, OverflowError):  # NaN, inf
        return FM.Point3(x=grid(x), y=grid(y), z=grid(z))


def yaw(theta: float) -> FM.Quaternion:
    """Quaternion of a rotation by theta about z (components on QUATERNION_GRID)."""
    return FM.Quaternion(x=0.0, y=0.0, z=round(math.sin(0.5 * theta) * _INV_QGRID) * QUATERNION_GRID,
                         w=round(math.cos(0.5 * theta) * _INV_QGRID) * QUATERNION_GRID)


def pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> FM.Pose:
    return FM.Pose(position=vec(x, y, z), orientation=yaw(theta))


def entity(eid: str, ts: FM.Timestamp, *, arrows=(), cubes=(), spheres=(), lines=(), texts=(),
           metadata=(), frame: str = FRAME_WORLD) -> FM.SceneEntity:
    """A foxglove.SceneEntity (lifetime 0: until replaced or deleted); in a frame other than
    "world" it is frame locked (it moves with its frame's transforms)."""
    return FM.SceneEntity(
        timestamp=ts, frame_id=frame, id=eid, frame_locked=frame != FRAME_WORLD,
        metadata=[FM.KeyValuePair(key=str(k), value=str(v)) for k, v in metadata],
        arrows=list(arrows), cubes=list(cubes), spheres=list(spheres), lines=list(lines), texts=list(texts),
    )


def line(kind, points: list, rgba: FM.Color, thickness_m: float) -> FM.LinePrimitive:
    return FM.LinePrimitive(type=kind, pose=_IDENTITY, thickness=thickness_m, scale_invariant=False,
                            points=points, color=rgba)


def deletion(eid: str, ts: FM.Timestamp) -> FM.SceneEntityDeletion:
    return FM.SceneEntityDeletion(timestamp=ts, type=FM.SceneEntityDeletionType.MatchingId, id=eid)


def scene_update(entities: list, deletions: list = ()) -> bytes:
    return FM.SceneUpdate(deletions=list(deletions), entities=list(entities)).encode()


def log_message(msg: P.LogLine, stamp_ns: int) -> bytes:
    """foxglove.Log of a protocol LogLine, encoded."""
    return FM.Log(timestamp=timestamp(stamp_ns), level=LOG_LEVELS.get(msg.level, FM.LogLevel.Unknown),
                  message=msg.text, name=msg.source, file="", line=0).encode()


# ------------------------------------------------------------------------------ the scene


@dataclass(frozen=True)
class SceneParams:
    robot_length_m: float = 2.0  # L = 2d (Table 1)
    robot_width_m: float = 1.0
    robot_height_m: float = 0.5
    target_diameter_m: float = 1.0
    trail_every: int = 10  # ticks between trail points, and between trail/estimate messages
    trail_points: int = 20  # kept per trail: 20 x 10 ticks x 0.05 s = the last 10 s

    @classmethod
    def from_scenario(cls, sc: Scenario | None) -> SceneParams:
        if sc is None:
            return cls()
        length = float(sc.robot.L)
        # the footprints the world collides (issue 14): robot.width_m, the target's radius_m
        return cls(robot_length_m=length, robot_width_m=float(sc.robot.width_m), robot_height_m=0.25 * length,
                   target_diameter_m=2.0 * float(sc.target.radius_m))


def robot_id(r: int) -> str:
    return f"robot/{r}"


class SceneBuilder:
    """Encoded Foxglove messages for each truth message; remembers trails, estimates and who left."""

    def __init__(self, params: SceneParams | None = None):
        self.p = params or SceneParams()
        self.trails: dict[int | None, deque] = {}  # robot id (None: target) -> recent points
        self.live: set[int] = set()
        self.estimates: dict[int, P.Estimate] = {}
        self._trail_gone: set[int] = set()  # left since the last trail/estimate messages

    def on_estimate(self, est: P.Estimate) -> None:
        self.estimates[est.robot] = est

    def on_truth(self, truth: P.Truth, stamp_ns: int) -> list[tuple[str, bytes]]:
        """(topic, encoded message) pairs for this tick, in the order they go into the file."""
        ts = timestamp(stamp_ns)
        p = self.p
        live = list(truth.robots)
        gone = self.live - set(live)
        self.live = set(live)
        for r in gone:
            self.trails.pop(r, None)
            self.estimates.pop(r, None)
        self._trail_gone |= gone
        xy = {r: (s[0], s[2], s[4]) for r, s in zip(live, truth.states)}
        tx, ty = truth.target[0], truth.target[2]

        entities = [self._robot(r, ts) for r in live]
        d = p.target_diameter_m
        entities.append(entity(
            "target", ts, metadata=[("kind", "target")], frame=FRAME_TARGET,
            spheres=[FM.SpherePrimitive(pose=pose(0.0, 0.0, 0.5 * d), size=vec(d, d, d), color=color(None, 0.95))],
        ))
        out = [(TOPIC_SCENE, scene_update(entities, [deletion(robot_id(r), ts) for r in sorted(gone)]))]
        transforms = [FM.FrameTransform(timestamp=ts, parent_frame_id=FRAME_WORLD, child_frame_id=robot_id(r),
                                        translation=vec(xy[r][0], xy[r][1]), rotation=yaw(xy[r][2])) for r in live]
        transforms.append(FM.FrameTransform(timestamp=ts, parent_frame_id=FRAME_WORLD, child_frame_id=FRAME_TARGET,
                                            translation=vec(tx, ty), rotation=yaw(0.0)))
        out.append((TOPIC_TF, FM.FrameTransforms(transforms=transforms).encode()))

        if truth.k % p.trail_every == 0:
            for key, (x, y) in [*((r, xy[r][:2]) for r in live), (None, (tx, ty))]:
                self.trails.setdefault(key, deque(maxlen=p.trail_points)).append(point(x, y, 0.05))
            out.append((TOPIC_TRAILS, self._trails(ts)))
            out.extend((TOPIC_ESTIMATES, m) for m in self._estimates(live, xy, ts))
            self._trail_gone = set()
        return out

    def _robot(self, r: int, ts) -> FM.SceneEntity:
        """Robot r in its own frame robot/<r> (x forward, the heading; /foxglove/tf places it)."""
        p = self.p
        length, h = p.robot_length_m, p.robot_height_m
        return entity(
            robot_id(r), ts, metadata=[("robot", r)], frame=robot_id(r),
            cubes=[FM.CubePrimitive(pose=pose(0.0, 0.0, 0.5 * h), size=vec(length, p.robot_width_m, h),
                                    color=color(r, 0.9))],
            arrows=[FM.ArrowPrimitive(pose=pose(0.0, 0.0, h + 0.05), shaft_length=0.55 * length,
                                      shaft_diameter=0.08 * length, head_length=0.25 * length,
                                      head_diameter=0.2 * length, color=_WHITE)],
            texts=[FM.TextPrimitive(pose=pose(0.0, 0.0, h + 0.6 * length), billboard=True, font_size=14.0,
                                    scale_invariant=True, color=_WHITE, text=str(r))],
        )

    def _trails(self, ts) -> bytes:
        entities = []
        for key, points in self.trails.items():
            if len(points) < 2:
                continue
            eid = "trail/target" if key is None else f"trail/{robot_id(key)}"
            entities.append(entity(eid, ts, lines=[line(FM.LinePrimitiveLineType.LineStrip, list(points),
                                                        color(key, 0.8), 0.08)]))
        dels = [deletion(f"trail/{robot_id(r)}", ts) for r in sorted(self._trail_gone)]
        return scene_update(entities, dels)

    def _estimates(self, live: list[int], xy: dict, ts) -> list[bytes]:
        out = []
        if self._trail_gone:
            out.append(scene_update([], [deletion(f"estimate/{robot_id(r)}", ts) for r in sorted(self._trail_gone)]))
        for r in live:
            est = self.estimates.get(r)
            if est is None:
                continue
            x, y = xy[r][0], xy[r][1]
            points = []
            for dx, dy in est.rel_pos:
                if math.isfinite(dx) and math.isfinite(dy):
                    points += [point(x, y, 0.1), point(x + dx, y + dy, 0.1)]
            spheres = []
            ex, ey = est.target[0], est.target[2]
            if math.isfinite(ex) and math.isfinite(ey):
                spheres.append(FM.SpherePrimitive(pose=pose(x + ex, y + ey, 0.2), size=vec(0.4, 0.4, 0.4),
                                                  color=color(r, 0.6)))
            lines = [line(FM.LinePrimitiveLineType.LineList, points, color(r, 0.4), 0.04)] if points else []
            out.append(scene_update([entity(f"estimate/{robot_id(r)}", ts, lines=lines, spheres=spheres,
                                            metadata=[("robot", r), ("estimate_k", est.k)])]))
        return out
