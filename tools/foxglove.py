"""Foxglove channels of a recording: the run drawn from truth, estimates and log lines.

Pure functions and one small stateful builder (trails, who left); no zenoh, no file. Every
message is a plain dict that validates against the official Foxglove JSON Schema of its type
(tools/foxglove_schemas/*.json, copied from the foxglove-sdk; every SceneEntity field is
required, times are {sec, nsec}, colors {r, g, b, a}, poses {position, orientation}).

Topics (frame "world" is the arena, x east, y north, z up; sizes in m):
    /foxglove/scene      foxglove.SceneUpdate, every tick: each live robot a box oriented by
                         theta with a heading arrow and its id as text; the target a sphere;
                         robots that left are deleted
    /foxglove/trails     foxglove.SceneUpdate, every `trail_every` ticks: the recent paths of
                         the robots and the target as line strips
    /foxglove/estimates  foxglove.SceneUpdate, every `trail_every` ticks, one message per
                         robot i: lines from i to where it believes its teammates are, and a
                         small sphere where it believes the target is (drawn from i's true
                         position at that tick; the estimates are relative, Eqs 51, 76)
    /foxglove/tf         foxglove.FrameTransforms, every tick: world -> robot/<id>, world -> target
    /foxglove/log        foxglove.Log, every log line of the world and the agents
Timestamps are the world's stamp of the tick (the MCAP publish_time of its truth message).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from importlib import resources

from agent import protocol as P
from agent.params import Scenario

SCENE = "foxglove.SceneUpdate"
TRANSFORMS = "foxglove.FrameTransforms"
LOG = "foxglove.Log"
SCHEMA_FILES = {SCENE: "SceneUpdate.json", TRANSFORMS: "FrameTransforms.json", LOG: "Log.json"}

TOPIC_SCENE = "/foxglove/scene"
TOPIC_TRAILS = "/foxglove/trails"
TOPIC_ESTIMATES = "/foxglove/estimates"
TOPIC_TF = "/foxglove/tf"
TOPIC_LOG = "/foxglove/log"
TOPICS = {TOPIC_SCENE: SCENE, TOPIC_TRAILS: SCENE, TOPIC_ESTIMATES: SCENE, TOPIC_TF: TRANSFORMS,
          TOPIC_LOG: LOG}
FRAME_WORLD = "world"

LOG_LEVELS = {"info": 2, "warning": 3, "error": 4}  # foxglove.LogLevel INFO, WARNING, ERROR
LINE_STRIP, LINE_LIST = 0, 2  # foxglove.LineType
MATCHING_ID = 0  # foxglove.SceneEntityDeletionType
DIGITS = 4  # decimals kept in drawn coordinates (0.1 mm; the raw channels keep every bit)
_ZERO_DURATION = {"sec": 0, "nsec": 0}
_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
# tab10: robot i gets _PALETTE[i % 10]
_PALETTE = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173), (0.839, 0.153, 0.157),
            (0.580, 0.404, 0.741), (0.549, 0.337, 0.294), (0.890, 0.467, 0.761), (0.498, 0.498, 0.498),
            (0.737, 0.741, 0.133), (0.090, 0.745, 0.812))
_TARGET_RGB = (0.85, 0.1, 0.1)
_WHITE = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}


def schema_data(name: str) -> bytes:
    """The official JSON Schema of Foxglove message type `name`, as packaged (bytes as shipped)."""
    return resources.files("tools").joinpath("foxglove_schemas", SCHEMA_FILES[name]).read_bytes()


# ------------------------------------------------------------------------------ basics


def timestamp(ns: int) -> dict:
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def color(robot: int | None, alpha: float = 1.0) -> dict:
    r, g, b = _TARGET_RGB if robot is None else _PALETTE[robot % len(_PALETTE)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def vec(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": round(x, DIGITS), "y": round(y, DIGITS), "z": round(z, DIGITS)}


def yaw(theta: float) -> dict:
    """Quaternion of a rotation by theta about z."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * theta), "w": math.cos(0.5 * theta)}


def pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> dict:
    return {"position": vec(x, y, z), "orientation": yaw(theta)}


def entity(eid: str, ts: dict, *, arrows=(), cubes=(), spheres=(), lines=(), texts=(), metadata=()) -> dict:
    """A foxglove.SceneEntity in frame "world" with every (required) field set."""
    return {
        "timestamp": ts,
        "frame_id": FRAME_WORLD,
        "id": eid,
        "lifetime": _ZERO_DURATION,
        "frame_locked": False,
        "metadata": [{"key": str(k), "value": str(v)} for k, v in metadata],
        "arrows": list(arrows),
        "cubes": list(cubes),
        "spheres": list(spheres),
        "cylinders": [],
        "lines": list(lines),
        "triangles": [],
        "texts": list(texts),
        "models": [],
    }


def line(kind: int, points: list[dict], rgba: dict, thickness_m: float) -> dict:
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness_m, "scale_invariant": False,
            "points": points, "color": rgba, "colors": [], "indices": []}


def deletion(eid: str, ts: dict) -> dict:
    return {"timestamp": ts, "type": MATCHING_ID, "id": eid}


def scene_update(entities: list[dict], deletions: list[dict] = ()) -> dict:
    return {"deletions": list(deletions), "entities": list(entities)}


def log_message(msg: P.LogLine, stamp_ns: int) -> dict:
    """foxglove.Log of a protocol LogLine."""
    return {"timestamp": timestamp(stamp_ns), "level": LOG_LEVELS.get(msg.level, 0), "message": msg.text,
            "name": msg.source, "file": "", "line": 0}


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
        return cls(robot_length_m=length, robot_width_m=0.5 * length, robot_height_m=0.25 * length)


def robot_id(r: int) -> str:
    return f"robot/{r}"


class SceneBuilder:
    """Foxglove messages for each truth message; remembers trails, estimates and who left."""

    def __init__(self, params: SceneParams | None = None):
        self.p = params or SceneParams()
        self.trails: dict[int | None, deque] = {}  # robot id (None: target) -> recent (x, y)
        self.live: set[int] = set()
        self.estimates: dict[int, P.Estimate] = {}
        self._trail_gone: set[int] = set()  # left since the last trail/estimate messages

    def on_estimate(self, est: P.Estimate) -> None:
        self.estimates[est.robot] = est

    def on_truth(self, truth: P.Truth, stamp_ns: int) -> list[tuple[str, dict]]:
        """(topic, message) pairs for this tick, in the order they go into the file."""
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

        entities = [self._robot(r, *xy[r], ts) for r in live]
        entities.append(entity(
            "target", ts, metadata=[("kind", "target")],
            spheres=[{"pose": pose(tx, ty, 0.5 * p.target_diameter_m),
                      "size": vec(p.target_diameter_m, p.target_diameter_m, p.target_diameter_m),
                      "color": color(None, 0.95)}],
        ))
        out = [(TOPIC_SCENE, scene_update(entities, [deletion(robot_id(r), ts) for r in sorted(gone)]))]
        transforms = [{"timestamp": ts, "parent_frame_id": FRAME_WORLD, "child_frame_id": robot_id(r),
                       "translation": vec(xy[r][0], xy[r][1]), "rotation": yaw(xy[r][2])} for r in live]
        transforms.append({"timestamp": ts, "parent_frame_id": FRAME_WORLD, "child_frame_id": "target",
                           "translation": vec(tx, ty), "rotation": yaw(0.0)})
        out.append((TOPIC_TF, {"transforms": transforms}))

        if truth.k % p.trail_every == 0:
            for key, (x, y) in [*((r, xy[r][:2]) for r in live), (None, (tx, ty))]:
                self.trails.setdefault(key, deque(maxlen=p.trail_points)).append(vec(x, y, 0.05))
            out.append((TOPIC_TRAILS, self._trails(ts)))
            out.extend((TOPIC_ESTIMATES, m) for m in self._estimates(live, xy, ts))
            self._trail_gone = set()
        return out

    def _robot(self, r: int, x: float, y: float, theta: float, ts: dict) -> dict:
        p = self.p
        length, h = p.robot_length_m, p.robot_height_m
        return entity(
            robot_id(r), ts, metadata=[("robot", r)],
            cubes=[{"pose": pose(x, y, 0.5 * h, theta), "size": vec(length, p.robot_width_m, h),
                    "color": color(r, 0.9)}],
            arrows=[{"pose": pose(x, y, h + 0.05, theta), "shaft_length": 0.55 * length,
                     "shaft_diameter": 0.08 * length, "head_length": 0.25 * length,
                     "head_diameter": 0.2 * length, "color": _WHITE}],
            texts=[{"pose": pose(x, y, h + 0.6 * length), "billboard": True, "font_size": 14.0,
                    "scale_invariant": True, "color": _WHITE, "text": str(r)}],
        )

    def _trails(self, ts: dict) -> dict:
        entities = []
        for key, points in self.trails.items():
            if len(points) < 2:
                continue
            eid = "trail/target" if key is None else f"trail/{robot_id(key)}"
            entities.append(entity(eid, ts, lines=[line(LINE_STRIP, list(points), color(key, 0.8), 0.08)]))
        dels = [deletion(f"trail/{robot_id(r)}", ts) for r in sorted(self._trail_gone)]
        return scene_update(entities, dels)

    def _estimates(self, live: list[int], xy: dict, ts: dict) -> list[dict]:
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
                    points += [vec(x, y, 0.1), vec(x + dx, y + dy, 0.1)]
            spheres = []
            ex, ey = est.target[0], est.target[2]
            if math.isfinite(ex) and math.isfinite(ey):
                spheres.append({"pose": pose(x + ex, y + ey, 0.2), "size": vec(0.4, 0.4, 0.4),
                                "color": color(r, 0.6)})
            lines = [line(LINE_LIST, points, color(r, 0.4), 0.04)] if points else []
            out.append(scene_update([entity(f"estimate/{robot_id(r)}", ts, lines=lines, spheres=spheres,
                                            metadata=[("robot", r), ("estimate_k", est.k)])]))
        return out
