"""The authored clip library: keyframed activities in joint space, played into `Motion`.

One TOML file per clip in ``datasets/motions/`` (the format is documented in
``datasets/motions/README.md``): an activity label, a posture (standing, or
sitting on a piece of furniture), keyframes of hinge angles in degrees with
optional root offsets (whole poses with ``fill = "hold"``, per-joint curves
with ``fill = "interpolate"``), a loop section for cyclic activities and
variation ranges. `load_clip` validates a file strictly (unknown keys, unknown hinges,
angles outside the model's joint ranges, non-increasing times: a `ClipError`
names the file and the key). `play` turns a clip into a `Motion` for one body:
it draws the variations from a `numpy.random.Generator`, repeats the loop to
the requested duration, interpolates smoothly, clips to the joint ranges and
places the root so the body rests on the floor (or on the seat).

Root placement, per frame
-------------------------
* on the floor (``sit`` = 0): the pelvis height is chosen so that the lowest
  point of the body's geometry (a sole, when standing) is at ``dz`` above
  z = 0, plus the ballistic height of any ``flight`` interval;
* seated (``sit`` = 1): the lowest point of the pelvis and of the hip ends of
  the thighs rests on the seat of the clip's furniture (plus ``dz``); the
  knees and ankles are adjusted so the soles reach the floor (tall bodies
  raise the knees, short ones point the toes);
* in between (sitting down, standing up) the two heights and leg adjustments
  are blended by ``sit``.
With ``feet = "planted"`` the lower foot stays where it is on the floor while
the person is not seated, so the root's horizontal motion follows from the
legs (walking, turning, rising from a chair) and ``dx``/``dy`` keys are only
used where ``sit`` = 1.

The motion is expressed in the clip's frame: at the start the root is at
x = y = 0 facing +x (for furniture clips that frame is the furniture's
anchor, see `FURNITURE`); ``play(..., at_furniture=True)`` puts it at the
furniture of models/scene.xml instead. Every frame carries the clip's
activity label, transitions (sitting down, standing up) included.
"""

from __future__ import annotations

import difflib
import fnmatch
import functools
import math
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from harsim.world.body import Body, BodyShape, GeomPoses, build_model
from harsim.motion.trajectory import Motion
from harsim.paths import CLIPS_DIR

__all__ = [
    "CLIPS_DIR", "ClipError", "Clip", "Keyframe", "Variation", "VariationGroup", "FURNITURE", "FALL_MODES",
    "ROOT_CHANNELS", "Track", "furniture_anchor", "furniture_anchor_at", "furniture_body", "get_clip", "list_clips", "load_all", "load_clip",
    "play", "table_height",
]

#: The shipped clip library.

#: Root offsets a keyframe may set: metres (dx forward, dy to the person's
#: left, dz up) and degrees (dyaw + = turn left, dpitch + = lean forward,
#: droll + = lean to the left), all in the clip's frame.
ROOT_CHANNELS: tuple[str, ...] = ("dx", "dy", "dz", "dyaw", "dpitch", "droll")
_ANGLE_ROOT = frozenset({"dyaw", "dpitch", "droll"})
POSTURES = ("standing", "sitting")
INTERPOLATIONS = ("monotone", "catmull-rom", "min-jerk")
FEET = ("free", "planted")
FILLS = ("hold", "interpolate")
PHYSICS = ("none", "fall")
#: How physics takes over a fall clip (`harsim.motion.physics.simulate_fall`'s ``mode``).
FALL_MODES = ("push", "faint")

#: Furniture of models/scene.xml a clip can use: the scene site that anchors
#: the clip's frame, where the person stands or sits relative to it (clip frame
#: origin, metres, in the site's frame) and whether it has a seat.
FURNITURE: dict[str, dict[str, Any]] = {
    "none": {"site": None, "seat": False},
    # sitting spot, facing the camera (and the table in front of the chair)
    "chair": {"site": "chair_sit", "offset": (0.0, 0.0), "yaw_deg": 0.0, "seat": True},
    "couch": {"site": "couch_sit", "offset": (0.0, 0.0), "yaw_deg": 0.0, "seat": True},
    # standing at the table's +y long side, facing it (-y), hands over the top
    "table": {"site": "table_top", "offset": (0.0, 0.75), "yaw_deg": -90.0, "seat": False},
}

_GRAVITY = 9.81
_TOP_KEYS = {
    "activity", "description", "posture", "furniture", "feet", "interpolation", "fill", "loop", "pose",
    "keyframes", "flight", "physics", "push_time", "push_direction_deg", "fall_mode", "variation",
}
_VARIATION_KEYS = {"speed", "phase", "amplitude", "offset", "noise", "groups"}
_GROUP_KEYS = {"joints", "amplitude", "offset", "lag", "noise"}
_SEAT_GEOMS = ("pelvis",)            # rest on the seat, with the hip ends of the thighs
_THIGH_GEOMS = ("l_thigh", "r_thigh")
_FOOT_GEOMS = ("l_foot", "r_foot")
# Clip-wide offset and noise leave the legs alone (feet stay flat); groups can vary them.
_LEG_PREFIXES = ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")


class ClipError(ValueError):
    """A clip file is malformed; the message names the file and the key."""


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Keyframe:
    """One keyframe as written: time (s) and the channels it sets (degrees, metres, sit weight)."""

    t: float
    values: Mapping[str, float]


@dataclass(frozen=True)
class VariationGroup:
    """Variation ranges of a group of channels (hinges, or root channels for amplitude/lag)."""

    name: str
    channels: tuple[str, ...]
    amplitude: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)      # degrees, per hinge
    lag: tuple[float, float] = (0.0, 0.0)         # seconds of clip time
    noise: float | None = None                    # degrees; None = the clip's noise


@dataclass(frozen=True)
class Variation:
    """The clip-wide variation ranges (drawn once per played clip)."""

    speed: tuple[float, float] = (1.0, 1.0)
    phase: tuple[float, float] = (0.0, 0.0)
    amplitude: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    noise: float = 0.0
    groups: tuple[VariationGroup, ...] = ()


@dataclass(frozen=True, eq=False)
class Track:
    """The keys of one channel: times (s, increasing, the first at 0) and values (radians, metres, sit)."""

    times: np.ndarray
    values: np.ndarray


@dataclass(frozen=True, eq=False)
class Clip:
    """A validated clip (see datasets/motions/README.md for the meaning of each field).

    ``keyframes`` are as written (degrees, metres); ``tracks`` holds, for
    every channel (`channels`: the hinges in `Body.joint_names` order, then
    `ROOT_CHANNELS` and ``sit``), the keys its curve passes through in SI
    units (radians): the pose value at t = 0 unless the first keyframe sets
    it, and in a looping clip keys at loop.start and loop.end.
    """

    name: str
    path: Path | None
    activity: str
    description: str
    posture: str
    furniture: str
    feet: str
    interpolation: str
    fill: str
    pose: Mapping[str, float]
    keyframes: tuple[Keyframe, ...]
    loop: tuple[float, float] | None
    flight: tuple[tuple[float, float], ...]
    physics: str
    push_time: float | None
    push_direction_deg: float
    variation: Variation
    channels: tuple[str, ...] = field(repr=False)
    tracks: Mapping[str, Track] = field(repr=False)
    fall_mode: str = "push"               # with physics = "fall": "push" or "faint" (a collapse)

    @property
    def looping(self) -> bool:
        return self.loop is not None

    @property
    def duration(self) -> float:
        """Length of the authored timeline (s): to the loop end, or to the last keyframe."""
        return self.loop[1] if self.loop else self.keyframes[-1].t

    @property
    def cycle(self) -> float | None:
        """Length of one loop cycle (s), None for one-shot clips."""
        return None if self.loop is None else self.loop[1] - self.loop[0]


# --------------------------------------------------------------------------- reference model
@functools.lru_cache(maxsize=1)
def _reference() -> tuple[tuple[str, ...], np.ndarray]:
    """Hinge names and ranges (radians) of models/humanoid.xml (the same for every body shape)."""
    m = build_model(BodyShape())
    hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    return tuple(m.joint(j).name for j in hinges), np.array(m.jnt_range[hinges], dtype=np.float64)


@functools.lru_cache(maxsize=1)
def _scene_sites() -> dict[str, tuple[np.ndarray, float]]:
    """World position and yaw (radians) of the furniture sites of models/scene.xml."""
    m = build_model(BodyShape(), scene=True)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    out = {}
    for spec in FURNITURE.values():
        name = spec["site"]
        if name is None:
            continue
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise ValueError(f"models/scene.xml has no site {name!r}")
        R = d.site_xmat[sid].reshape(3, 3)
        out[name] = (d.site_xpos[sid].copy(), math.atan2(R[1, 0], R[0, 0]))
    return out


def furniture_anchor(furniture: str) -> tuple[np.ndarray, float, float | None]:
    """The clip frame of ``furniture`` in the scene: origin (x, y), yaw (rad), seat height (m) or None."""
    spec = FURNITURE[furniture]
    if spec["site"] is None:
        return np.zeros(2), 0.0, None
    pos, site_yaw = _scene_sites()[spec["site"]]
    c, s = math.cos(site_yaw), math.sin(site_yaw)
    ox, oy = spec["offset"]
    origin = pos[:2] + np.array([c * ox - s * oy, s * ox + c * oy])
    return origin, site_yaw + math.radians(spec["yaw_deg"]), (float(pos[2]) if spec["seat"] else None)


@functools.lru_cache(maxsize=None)
def furniture_body(furniture: str) -> tuple[tuple[float, float], float]:
    """World (x, y) and yaw (rad) of ``furniture``'s body in models/scene.xml (the frame a layout moves)."""
    if FURNITURE[furniture]["site"] is None:
        raise ValueError(f"furniture_body: {furniture!r} is not a piece of furniture")
    m = build_model(BodyShape(), scene=True)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, furniture)
    if bid < 0:
        raise ValueError(f"models/scene.xml has no body {furniture!r}")
    w, _, _, z = (float(v) for v in m.body_quat[bid])
    return (float(m.body_pos[bid][0]), float(m.body_pos[bid][1])), 2.0 * math.atan2(z, w)


def furniture_anchor_at(furniture: str, pose) -> tuple[np.ndarray, float, float | None]:
    """`furniture_anchor` for the piece moved to ``pose`` = (x, y, yaw_deg) of its body (a layout entry)."""
    origin, yaw, seat = furniture_anchor(furniture)
    (bx, by), byaw = furniture_body(furniture)
    x, y, yaw_deg = (float(v) for v in pose)
    turn = math.radians(yaw_deg) - byaw
    c, s = math.cos(turn), math.sin(turn)
    rx, ry = origin[0] - bx, origin[1] - by
    return np.array([x + c * rx - s * ry, y + s * rx + c * ry]), yaw + turn, seat


#: How far in front of its chair a desk (the table) stands, body to body, as in models/scene.xml.
DESK_OFFSET_M = 0.7


def desk_pose(chair_pose, offset_m: float = DESK_OFFSET_M) -> tuple[float, float, float]:
    """The layout entry (x, y, yaw_deg) of a table standing as a desk in front of a chair at
    ``chair_pose`` (x, y, yaw_deg of the chair's body), turned with it as in models/scene.xml
    (the sitter's hands on its top)."""
    (cx, cy), cyaw = furniture_body("chair")
    (tx, ty), tyaw = furniture_body("table")
    x, y, yaw_deg = (float(v) for v in chair_pose)
    turn = math.radians(yaw_deg) - cyaw
    c, s = math.cos(turn), math.sin(turn)
    rx, ry = tx - cx, ty - cy
    scale = offset_m / math.hypot(rx, ry)
    rx, ry = rx * scale, ry * scale
    return x + c * rx - s * ry, y + s * rx + c * ry, math.degrees(tyaw + turn)


def table_height() -> float:
    """Height of the scene's table top (m)."""
    return float(_scene_sites()["table_top"][0][2])


# --------------------------------------------------------------------------- loading
def _err(path, key: str, msg: str) -> ClipError:
    where = f"{path}: " if path is not None else ""
    return ClipError(f"{where}{key}: {msg}" if key else f"{where}{msg}")


def _number(path, key, value, *, lo=None, hi=None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(path, key, f"expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise _err(path, key, f"expected a finite number, got {value!r}")
    if lo is not None and v < lo:
        raise _err(path, key, f"{v:g} is below the minimum {lo:g}")
    if hi is not None and v > hi:
        raise _err(path, key, f"{v:g} is above the maximum {hi:g}")
    return v


def _range(path, key, value, *, lo=None, hi=None, symmetric=False) -> tuple[float, float]:
    """[lo, hi] (or, with ``symmetric``, a number x meaning [-x, x])."""
    if symmetric and not isinstance(value, (list, tuple)):
        x = _number(path, key, value, lo=0.0)
        return (-x, x)
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise _err(path, key, f"expected a range [lo, hi], got {value!r}")
    a = _number(path, f"{key}[0]", value[0], lo=lo, hi=hi)
    b = _number(path, f"{key}[1]", value[1], lo=lo, hi=hi)
    if a > b:
        raise _err(path, key, f"range [{a:g}, {b:g}] has lo > hi")
    return (a, b)


def _choice(path, key, value, options) -> str:
    if value not in options:
        raise _err(path, key, f"expected one of {', '.join(map(repr, options))}, got {value!r}")
    return value


def _unknown(path, where: str, keys, allowed) -> None:
    for k in keys:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), sorted(allowed), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise _err(path, f"{where}{k}" if where else str(k), f"unknown key{hint}")


def _channel_value(path, key, name, value, ranges, furniture) -> float:
    """A pose/keyframe entry converted to SI (radians for angles), range-checked."""
    hinges, limits = ranges
    if name in hinges:
        v = _number(path, key, value)
        lo, hi = np.degrees(limits[hinges.index(name)])
        if not (lo - 1e-9 <= v <= hi + 1e-9):
            raise _err(path, key, f"{v:g} deg is outside the joint range [{lo:g}, {hi:g}] deg")
        return math.radians(v)
    if name == "sit":
        if not FURNITURE[furniture]["seat"]:
            raise _err(path, key, f"'sit' needs furniture with a seat (chair, couch), not {furniture!r}")
        return _number(path, key, value, lo=0.0, hi=1.0)
    if name in _ANGLE_ROOT:
        return math.radians(_number(path, key, value, lo=-3600.0, hi=3600.0))
    return _number(path, key, value, lo=-50.0, hi=50.0)


def _channel_keys(ranges) -> set[str]:
    return set(ranges[0]) | set(ROOT_CHANNELS) | {"sit"}


def load_clip(path) -> Clip:
    """Read and validate one clip file (TOML).

    Raises
    ------
    ClipError
        Naming the file and the key (``keyframes[3].r_elbow``, ``loop.end``,
        ``variation.groups.arm.joints[0]``, ...) for unknown keys or hinges,
        angles outside the joint ranges, non-increasing keyframe times, a loop
        that does not close, and any malformed value.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise ClipError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ClipError(f"{path}: invalid TOML: {exc}") from None
    return _parse(raw, name=path.stem, path=path)


def _parse(raw: Mapping[str, Any], *, name: str, path: Path | None) -> Clip:
    """Validate the TOML table of a clip and build its `Clip`.

    The steps, in file order (so the first error found is the one reported):
    `_parse_header` (activity, posture, furniture, feet, interpolation, fill),
    `_parse_pose` (the base pose), `_parse_keyframes`, `_parse_loop`, the
    per-channel keys (`_hold_keys` for ``fill = "hold"``) and their
    `Track` s (`_channel_track`), `_parse_flight`, `_parse_physics` and
    `_parse_variation`.
    """
    P = path if path is not None else name
    ranges = _reference()
    hinges = ranges[0]
    _unknown(P, "", raw, _TOP_KEYS)
    head = _parse_header(P, raw)
    channels = (*hinges, *ROOT_CHANNELS, "sit")
    col = {c: i for i, c in enumerate(channels)}
    base, pose = _parse_pose(P, raw, channels, col, ranges, head)
    keyframes, keys = _parse_keyframes(P, raw, channels, ranges, head)
    loop = _parse_loop(P, raw, keyframes)
    if head.fill == "hold":
        keys = _hold_keys(keys, keyframes, base, col)
    tracks = {c: _channel_track(P, c, keys[c], base[col[c]], loop, hinges) for c in channels}
    duration = loop[1] if loop else keyframes[-1].t
    flight = _parse_flight(P, raw, duration, loop)
    physics, push_time, push_dir, fall_mode = _parse_physics(P, raw, duration, loop)
    variation = _parse_variation(P, raw.get("variation", {}), hinges, loop is not None)

    return Clip(name=name, path=path, activity=head.activity, description=head.description,
                posture=head.posture, furniture=head.furniture, feet=head.feet, interpolation=head.interpolation,
                fill=head.fill, pose=types.MappingProxyType(pose), keyframes=keyframes, loop=loop,
                flight=flight, physics=physics, push_time=push_time, push_direction_deg=push_dir,
                variation=variation, channels=channels, tracks=types.MappingProxyType(tracks),
                fall_mode=fall_mode)


@dataclass(frozen=True)
class _Header:
    """The clip-wide scalar keys of a clip file, validated."""

    activity: str            # stripped
    description: str         # stripped
    posture: str
    furniture: str
    feet: str
    interpolation: str
    fill: str


def _parse_header(P, raw: Mapping[str, Any]) -> _Header:
    for req in ("activity", "keyframes"):
        if req not in raw:
            raise _err(P, req, "missing (required)")
    activity = raw["activity"]
    if not isinstance(activity, str) or not activity.strip():
        raise _err(P, "activity", f"expected a non-empty string, got {activity!r}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise _err(P, "description", f"expected a string, got {description!r}")
    posture = _choice(P, "posture", raw.get("posture", "standing"), POSTURES)
    furniture = _choice(P, "furniture", raw.get("furniture", "none"), tuple(FURNITURE))
    if posture == "sitting" and not FURNITURE[furniture]["seat"]:
        raise _err(P, "furniture", f"a sitting clip needs a seat (chair or couch), got {furniture!r}")
    feet = _choice(P, "feet", raw.get("feet", "free"), FEET)
    interpolation = _choice(P, "interpolation", raw.get("interpolation", "monotone"), INTERPOLATIONS)
    fill = _choice(P, "fill", raw.get("fill", "hold"), FILLS)
    return _Header(activity=activity.strip(), description=description.strip(), posture=posture,
                   furniture=furniture, feet=feet, interpolation=interpolation, fill=fill)


def _parse_pose(P, raw: Mapping[str, Any], channels: tuple[str, ...], col: Mapping[str, int], ranges,
                head: _Header) -> tuple[np.ndarray, dict[str, float]]:
    """The base pose: every channel's value (SI) where no keyframe sets it, and the ``pose`` table as written."""
    pose_raw = raw.get("pose", {})
    if not isinstance(pose_raw, Mapping):
        raise _err(P, "pose", "expected a table of channel = value")
    _unknown(P, "pose.", pose_raw, _channel_keys(ranges))
    base = np.zeros(len(channels))
    base[col["sit"]] = 1.0 if head.posture == "sitting" else 0.0
    pose = {}
    for k, v in pose_raw.items():
        base[col[k]] = _channel_value(P, f"pose.{k}", k, v, ranges, head.furniture)
        pose[k] = float(v)
    return base, pose


def _parse_keyframes(P, raw: Mapping[str, Any], channels: tuple[str, ...], ranges, head: _Header
                     ) -> tuple[tuple[Keyframe, ...], dict[str, list[tuple[float, float, int]]]]:
    """The keyframes as written, and per channel the keys they set: (t, value in SI, keyframe index)."""
    kfs_raw = raw["keyframes"]
    if not isinstance(kfs_raw, list) or not kfs_raw:
        raise _err(P, "keyframes", "expected a non-empty array of tables ([[keyframes]])")
    allowed = _channel_keys(ranges)
    keyframes: list[Keyframe] = []
    keys: dict[str, list[tuple[float, float, int]]] = {c: [] for c in channels}
    for i, kf in enumerate(kfs_raw):
        where = f"keyframes[{i}]"
        if not isinstance(kf, Mapping):
            raise _err(P, where, f"expected a table, got {kf!r}")
        if "t" not in kf:
            raise _err(P, f"{where}.t", "missing (every keyframe needs a time in seconds)")
        _unknown(P, f"{where}.", kf, allowed | {"t"})
        t = _number(P, f"{where}.t", kf["t"], lo=0.0)
        if i == 0 and t != 0.0:
            raise _err(P, f"{where}.t", f"the first keyframe must be at t = 0, got {t:g}")
        if keyframes and t <= keyframes[-1].t:
            raise _err(P, f"{where}.t", f"keyframe times must increase: {t:g} s after {keyframes[-1].t:g} s")
        vals = {}
        for k, v in kf.items():
            if k == "t":
                continue
            keys[k].append((t, _channel_value(P, f"{where}.{k}", k, v, ranges, head.furniture), i))
            vals[k] = float(v)
        if head.feet == "planted" and t > 0 and ("dx" in vals or "dy" in vals) and vals.get("sit") != 1.0:
            raise _err(P, where, "with feet = 'planted' the root's dx/dy follow from the legs while the "
                       "person is not seated: a keyframe after t = 0 may set dx/dy only together with sit = 1")
        keyframes.append(Keyframe(t=t, values=types.MappingProxyType(vals)))
    return tuple(keyframes), keys


def _parse_loop(P, raw: Mapping[str, Any], keyframes: tuple[Keyframe, ...]) -> tuple[float, float] | None:
    """The loop (start, end) or None; a looping clip may have no keyframe after its end."""
    if "loop" not in raw:
        return None
    last_t = keyframes[-1].t
    loop = None
    lr = raw["loop"]
    if lr is True:
        if last_t <= 0:
            raise _err(P, "loop", "loop = true needs keyframes after t = 0")
        loop = (0.0, last_t)
    elif isinstance(lr, Mapping):
        _unknown(P, "loop.", lr, {"start", "end"})
        for k in ("start", "end"):
            if k not in lr:
                raise _err(P, f"loop.{k}", "missing")
        s = _number(P, "loop.start", lr["start"], lo=0.0)
        e = _number(P, "loop.end", lr["end"], lo=0.0)
        if e <= s:
            raise _err(P, "loop.end", f"must be after loop.start ({e:g} <= {s:g})")
        loop = (s, e)
    elif lr is not False:
        raise _err(P, "loop", f"expected true/false or {{ start = .., end = .. }}, got {lr!r}")
    if loop is not None:
        e = loop[1]
        for i, kf in enumerate(keyframes):
            if kf.t > e + 1e-9:
                raise _err(P, f"keyframes[{i}].t", f"{kf.t:g} s is after loop.end = {e:g} s "
                           "(a looping clip ends with its loop)")
    return loop


def _hold_keys(keys: Mapping[str, list[tuple[float, float, int]]], keyframes: tuple[Keyframe, ...],
               base: np.ndarray, col: Mapping[str, int]) -> dict[str, list[tuple[float, float, int]]]:
    """``fill = "hold"``: every keyframe is a full pose, a channel it does not list keeps its previous value."""
    out = {}
    for c, kc in keys.items():
        value, filled = base[col[c]], []
        given = {k[2]: k for k in kc}
        for i, kf in enumerate(keyframes):
            if i in given:
                value = given[i][1]
                filled.append(given[i])
            else:
                filled.append((kf.t, value, -1))
        out[c] = filled
    return out


def _channel_track(P, c: str, kc: list[tuple[float, float, int]], base_value: float,
                   loop: tuple[float, float] | None, hinges: tuple[str, ...]) -> Track:
    """The read-only `Track` of channel ``c``: its keys, the base value at t = 0 unless keyed there, and in a
    looping clip keys at loop.start (held from the last earlier key) and loop.end (= the start value)."""
    if not kc or kc[0][0] > 0.0:
        kc = [(0.0, base_value, -1), *kc]
    if loop is not None:
        s, e = loop
        before = [k for k in kc if k[0] <= s + 1e-9]
        v_s = before[-1][1]                         # keyed at start, else held from the last earlier key
        if not any(abs(k[0] - s) <= 1e-9 for k in kc):
            kc = [*before, (s, v_s, -1), *[k for k in kc if k[0] > s + 1e-9]]
        at_end = [k for k in kc if abs(k[0] - e) <= 1e-9]
        if at_end:
            if c not in ("dx", "dy", "dyaw") and abs(at_end[0][1] - v_s) > 1e-6:
                conv = math.degrees if (c in hinges or c in _ANGLE_ROOT) else float
                raise _err(P, f"keyframes[{at_end[0][2]}].{c}",
                           f"the value at loop.end must repeat its value at loop.start ({conv(at_end[0][1]):g} "
                           f"!= {conv(v_s):g}); leave it out to close the loop automatically")
        else:
            kc = [*kc, (e, v_s, -1)]
    tr = Track(times=np.array([k[0] for k in kc]), values=np.array([k[1] for k in kc]))
    tr.times.setflags(write=False)
    tr.values.setflags(write=False)
    return tr


def _parse_flight(P, raw: Mapping[str, Any], duration: float,
                  loop: tuple[float, float] | None) -> tuple[tuple[float, float], ...]:
    """The flight intervals (takeoff, landing) of the ballistic root height: in order, within the clip."""
    flight = []
    fr = raw.get("flight", [])
    if not isinstance(fr, list):
        raise _err(P, "flight", "expected an array of [takeoff, landing] pairs (s)")
    for i, pair in enumerate(fr):
        a, b = _range(P, f"flight[{i}]", pair, lo=0.0, hi=duration)
        if b <= a:
            raise _err(P, f"flight[{i}]", "landing must be after takeoff")
        if flight and a < flight[-1][1]:
            raise _err(P, f"flight[{i}]", "flight intervals must be in order and not overlap")
        if loop is not None and a < loop[0] < b:
            raise _err(P, f"flight[{i}]", "a flight interval may not straddle loop.start")
        flight.append((a, b))
    return tuple(flight)


def _parse_physics(P, raw: Mapping[str, Any], duration: float, loop: tuple[float, float] | None
                   ) -> tuple[str, float | None, float, str]:
    """The physics hand-over: (physics, push_time, push_direction_deg, fall_mode)."""
    physics = _choice(P, "physics", raw.get("physics", "none"), PHYSICS)
    push_time, push_dir, fall_mode = None, 0.0, "push"
    if physics == "none":
        for k in ("push_time", "push_direction_deg", "fall_mode"):
            if k in raw:
                raise _err(P, k, "only meaningful with physics = 'fall'")
    else:
        if loop is not None:
            raise _err(P, "physics", "a clip handed over to physics cannot loop")
        if "push_time" not in raw:
            raise _err(P, "push_time", "missing (required with physics = 'fall')")
        push_time = _number(P, "push_time", raw["push_time"], lo=0.0, hi=duration)
        push_dir = _number(P, "push_direction_deg", raw.get("push_direction_deg", 0.0), lo=-360.0, hi=360.0)
        fall_mode = _choice(P, "fall_mode", raw.get("fall_mode", "push"), FALL_MODES)
    return physics, push_time, push_dir, fall_mode


def _parse_variation(P, raw, hinges, looping: bool) -> Variation:
    if not isinstance(raw, Mapping):
        raise _err(P, "variation", "expected a table")
    _unknown(P, "variation.", raw, _VARIATION_KEYS)
    kw: dict[str, Any] = {}
    if "speed" in raw:
        kw["speed"] = _range(P, "variation.speed", raw["speed"], lo=0.05, hi=20.0)
    if "phase" in raw:
        if not looping:
            raise _err(P, "variation.phase", "only looping clips have a phase")
        kw["phase"] = _range(P, "variation.phase", raw["phase"], lo=0.0, hi=1.0)
    if "amplitude" in raw:
        kw["amplitude"] = _range(P, "variation.amplitude", raw["amplitude"], lo=0.0, hi=5.0)
    if "offset" in raw:
        kw["offset"] = _range(P, "variation.offset", raw["offset"], lo=-90.0, hi=90.0, symmetric=True)
    if "noise" in raw:
        kw["noise"] = _number(P, "variation.noise", raw["noise"], lo=0.0, hi=30.0)
    groups = []
    graw = raw.get("groups", {})
    if not isinstance(graw, Mapping):
        raise _err(P, "variation.groups", "expected a table of named groups ([variation.groups.<name>])")
    owner: dict[str, str] = {}
    everything = (*hinges, *ROOT_CHANNELS)
    for gname, g in graw.items():
        where = f"variation.groups.{gname}"
        if not isinstance(g, Mapping):
            raise _err(P, where, "expected a table")
        _unknown(P, f"{where}.", g, _GROUP_KEYS)
        if "joints" not in g:
            raise _err(P, f"{where}.joints", "missing (a list of hinge names or patterns like 'r_shoulder_*')")
        pats = g["joints"]
        if not isinstance(pats, list) or not pats:
            raise _err(P, f"{where}.joints", "expected a non-empty list of names or patterns")
        chans: list[str] = []
        for i, pat in enumerate(pats):
            if not isinstance(pat, str):
                raise _err(P, f"{where}.joints[{i}]", f"expected a string, got {pat!r}")
            hit = [c for c in everything if fnmatch.fnmatchcase(c, pat)]
            if not hit:
                raise _err(P, f"{where}.joints[{i}]", f"{pat!r} matches no hinge or root channel")
            for c in hit:
                if c in owner and owner[c] != gname:
                    raise _err(P, f"{where}.joints[{i}]", f"{c!r} is already in group {owner[c]!r}")
                owner[c] = gname
                if c not in chans:
                    chans.append(c)
        root = [c for c in chans if c in ROOT_CHANNELS]
        if root and any(k in g for k in ("offset", "noise")):
            raise _err(P, where, f"offset and noise apply to hinges only; this group has root channels {root}")
        gk: dict[str, Any] = {}
        if "amplitude" in g:
            gk["amplitude"] = _range(P, f"{where}.amplitude", g["amplitude"], lo=0.0, hi=5.0)
        if "offset" in g:
            gk["offset"] = _range(P, f"{where}.offset", g["offset"], lo=-90.0, hi=90.0, symmetric=True)
        if "lag" in g:
            gk["lag"] = _range(P, f"{where}.lag", g["lag"], lo=-5.0, hi=5.0, symmetric=True)
        if "noise" in g:
            gk["noise"] = _number(P, f"{where}.noise", g["noise"], lo=0.0, hi=30.0)
        groups.append(VariationGroup(name=str(gname), channels=tuple(chans), **gk))
    return Variation(groups=tuple(groups), **kw)


# --------------------------------------------------------------------------- catalogue
def _folder(folder) -> Path:
    return CLIPS_DIR if folder is None else Path(folder)


@functools.lru_cache(maxsize=256)
def _load_cached(path: str, mtime_ns: int) -> Clip:
    return load_clip(path)


def _load(path: Path) -> Clip:
    return _load_cached(str(path), path.stat().st_mtime_ns)


def load_all(folder=None) -> dict[str, Clip]:
    """Every clip of ``folder`` (default: the shipped library), by clip name (the file stem)."""
    root = _folder(folder)
    if not root.is_dir():
        raise ClipError(f"{root}: clip folder not found")
    return {p.stem: _load(p) for p in sorted(root.glob("*.toml"))}


def list_clips(folder=None) -> dict[str, list[str]]:
    """``{activity: [clip name, ...]}`` of the clips in ``folder`` (default: datasets/motions).

    Clip names are the file stems (``brushing-teeth``), sorted; every file is
    validated, so a broken clip fails here with its file and key named.
    """
    out: dict[str, list[str]] = {}
    for name, clip in load_all(folder).items():
        out.setdefault(clip.activity, []).append(name)
    return {a: sorted(n) for a, n in sorted(out.items())}


def get_clip(name: str, folder=None) -> Clip:
    """The clip called ``name`` (file stem; a ``builtin:`` prefix is accepted) in ``folder``."""
    if name.startswith("builtin:"):
        name = name[len("builtin:"):]
    path = _folder(folder) / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in _folder(folder).glob("*.toml"))
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise KeyError(f"no clip {name!r} in {_folder(folder)}{hint}")
    return _load(path)


# --------------------------------------------------------------------------- interpolation
def _interpolate(times: np.ndarray, values: np.ndarray, t: np.ndarray, method: str) -> np.ndarray:
    """C1 piecewise-cubic (or minimum-jerk) curves through the keys, evaluated at t (held outside).

    times (K,) strictly increasing, values (K, C), t (N,) -> (N, C).
    """
    K = times.size
    if K == 1:
        return np.repeat(values[:1], t.size, axis=0)
    t = np.clip(t, times[0], times[-1])
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, K - 2)
    h = (times[1:] - times[:-1])                      # (K-1,)
    s = ((t - times[i]) / h[i])[:, None]
    y0, y1 = values[i], values[i + 1]
    if method == "min-jerk":
        return y0 + (y1 - y0) * (s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s))
    d = (values[1:] - values[:-1]) / h[:, None]       # secant slopes (K-1, C)
    m = np.zeros_like(values)
    if method == "catmull-rom":
        m[1:-1] = (values[2:] - values[:-2]) / (times[2:] - times[:-2])[:, None]
    else:  # monotone: Fritsch-Carlson (PCHIP) tangents, no overshoot, flat holds stay flat
        hl, hr = h[:-1, None], h[1:, None]
        dl, dr = d[:-1], d[1:]
        w1, w2 = 2.0 * hr + hl, hr + 2.0 * hl
        same = (dl * dr) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / dl + w2 / dr)
        m[1:-1] = np.where(same, hm, 0.0)
    hh = h[i][:, None]
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * y0 + (s3 - 2 * s2 + s) * hh * m[i]
            + (-2 * s3 + 3 * s2) * y1 + (s3 - s2) * hh * m[i + 1])


def _se2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Compose planar poses (x, y, yaw): a then b (b expressed in a's frame)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def _se2_inv(a: np.ndarray) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-(c * a[0] + s * a[1]), -(-s * a[0] + c * a[1]), -a[2]])


def _track_curve(clip: Clip, times: np.ndarray, values: np.ndarray, t: np.ndarray, n_cycles: int,
                 first_cycle: int) -> np.ndarray:
    """Channels sharing the key times ``times`` (K,), values (K, C), evaluated at clip times t (N,) -> (N, C),
    their loop (if any) repeated additively. Every channel is computed on its own (column-wise arithmetic
    only), so batching channels changes no value."""
    if clip.loop is None:
        return _interpolate(times, values, t, clip.interpolation)
    s, e = clip.loop
    cyc = e - s
    intro = times < s - 1e-9
    inside = (times >= s - 1e-9) & (times < e - 1e-9)
    v_s, v_e = values[inside][0], values[-1]
    adv = v_e - v_s
    kt = [times[intro]]
    kv = [values[intro]]
    for k in range(first_cycle, n_cycles + 1):
        kt.append(times[inside] + k * cyc)
        kv.append(values[inside] + k * adv)
    kt.append(np.array([s + (n_cycles + 1) * cyc]))
    kv.append((v_s + (n_cycles + 1) * adv)[None])
    return _interpolate(np.concatenate(kt), np.concatenate(kv), t, clip.interpolation)


def _compose_planar(clip: Clip, tracks: Mapping[str, tuple[np.ndarray, np.ndarray]], tc: np.ndarray,
                    dx: np.ndarray, dy: np.ndarray, dyaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact root x, y of a loop whose cycle turns the person (the additive unrolling is exact otherwise)."""
    s, e = clip.loop
    cyc = e - s
    P_s = np.array([tracks[c][1][np.flatnonzero(tracks[c][0] >= s - 1e-9)[0]] for c in ("dx", "dy", "dyaw")])
    P_e = np.array([tracks[c][1][-1] for c in ("dx", "dy", "dyaw")])
    adv = P_e - P_s
    if abs(adv[2]) < 1e-12:
        return dx, dy
    D = _se2(_se2_inv(P_s), P_e)
    k = np.where(tc >= s, np.floor((tc - s) / cyc), 0).astype(int)
    x, y = dx.copy(), dy.copy()
    for kk in np.unique(k):
        Dk = np.zeros(3)
        step = D if kk >= 0 else _se2_inv(D)
        for _ in range(abs(int(kk))):
            Dk = _se2(Dk, step)
        base = _se2(_se2(P_s, Dk), _se2_inv(P_s))
        rows = np.flatnonzero(k == kk)
        c, sn = math.cos(base[2]), math.sin(base[2])
        wx, wy = dx[rows] - kk * adv[0], dy[rows] - kk * adv[1]
        x[rows] = base[0] + c * wx - sn * wy
        y[rows] = base[1] + sn * wx + c * wy
    return x, y


# --------------------------------------------------------------------------- variations
def _draw(rng: np.random.Generator, rng_range: tuple[float, float], neutral: float, scale: float) -> float:
    u = float(rng.uniform(rng_range[0], rng_range[1])) if rng_range[1] > rng_range[0] else rng_range[0]
    return neutral + scale * (u - neutral)


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, n: int) -> np.ndarray:
    """(len(t), n) smooth zero-mean drifts of unit standard deviation (three slow sinusoids each)."""
    f = rng.uniform(0.08, 0.6, size=(3, n))
    ph = rng.uniform(0.0, 2 * np.pi, size=(3, n))
    a = rng.uniform(0.5, 1.0, size=(3, n))
    a /= np.sqrt(0.5 * (a ** 2).sum(axis=0))
    return sum(a[k] * np.sin(2 * np.pi * f[k] * t[:, None] + ph[k]) for k in range(3))


# --------------------------------------------------------------------------- placement helpers
class _Geometry:
    """Lowest points of the humanoid's geoms over a batch of qpos (MuJoCo kinematics)."""

    def __init__(self, body: Body) -> None:
        m = body.model
        self.m = m
        root = m.body("pelvis").id
        self.ids = np.array([g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == root])
        self.type = m.geom_type[self.ids]
        self.size = m.geom_size[self.ids].copy()
        name = [m.geom(int(g)).name for g in self.ids]
        self.foot = [name.index(n) for n in _FOOT_GEOMS]
        self.seat = [name.index(n) for n in _SEAT_GEOMS]
        self.thigh = [name.index(n) for n in _THIGH_GEOMS]
        self.foot_site = [body.site_ids[13], body.site_ids[14]]   # L_FOOT, R_FOOT (ankles)

        self.body = body
        self.poses = GeomPoses(m, self.ids)
        self._foot_poses: list[GeomPoses] = []    # built by `foot_lowest` when first needed

    def run(self, qpos: np.ndarray, ankles: bool = True):
        """Geom positions (T, G, 3), rotations (T, G, 3, 3) and ankles (T, 2, 3): numba forward kinematics
        (`harsim.world.body.GeomPoses`, equal to MuJoCo's ``geom_xpos`` / ``geom_xmat``)."""
        q = np.ascontiguousarray(qpos, dtype=np.float64)
        xpos, xmat = self.poses(q)
        ank = self.body.joints_batch(q)[:, 13:15] if ankles else None   # L_FOOT, R_FOOT (ankles)
        return xpos, xmat, ank

    def lowest(self, xpos: np.ndarray, xmat: np.ndarray, only=None) -> np.ndarray:
        """(T, G) lowest world z of every geom (of the geoms ``only`` lists, as (T, len(only)))."""
        Rz = xmat[:, :, 2, :]                                      # third row: z of each local axis
        which = range(self.ids.size) if only is None else list(only)
        low = np.empty((xpos.shape[0], self.ids.size))
        for g in which:
            low[:, g] = _lowest_z(self.type[g], self.size[g], xpos[:, g], Rz[:, g])
        return low if only is None else low[:, list(only)]

    def foot_lowest(self, qpos: np.ndarray, f: int) -> np.ndarray:
        """(T,) lowest world z of foot ``f`` (0 left, 1 right): `lowest` of that geom alone, from the
        forward kinematics of its leg (the same values bit for bit)."""
        if not self._foot_poses:    # one foot's geom alone: its kinematics runs over the leg's bodies only
            self._foot_poses = [GeomPoses(self.m, self.ids[[g]]) for g in self.foot]
        xpos, xmat = self._foot_poses[f](qpos)
        g = self.foot[f]
        return _lowest_z(self.type[g], self.size[g], xpos[:, 0], xmat[:, 0, 2, :])

    def seat_contact(self, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """(T,) lowest z of the pelvis and of the hip-end spheres of the thighs."""
        low = self.lowest(xpos, xmat, self.seat).min(axis=1)
        for g in self.thigh:
            axis = xmat[:, g, :, 2]
            top = xpos[:, g] + axis * self.size[g, 1] * np.sign(axis[:, 2:3] + 1e-12)   # upper end
            low = np.minimum(low, top[:, 2] - self.size[g, 0])
        return low


def _lowest_z(geom_type: int, sz: np.ndarray, xpos: np.ndarray, Rz: np.ndarray) -> np.ndarray:
    """(T,) lowest world z of one geom of type ``geom_type`` and size ``sz`` at positions xpos (T, 3)
    with rotation third rows Rz (T, 3) (the world z of each local axis)."""
    if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
        e = np.abs(Rz[:, 2]) * sz[1] + sz[0]
    elif geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        e = np.full(xpos.shape[0], sz[0])
    elif geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        e = np.sqrt(((Rz * sz[:3]) ** 2).sum(axis=1))
    elif geom_type == mujoco.mjtGeom.mjGEOM_BOX:
        e = (np.abs(Rz) * sz[:3]).sum(axis=1)
    elif geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER:
        e = np.abs(Rz[:, 2]) * sz[1] + np.sqrt(np.maximum(0.0, 1 - Rz[:, 2] ** 2)) * sz[0]
    else:
        raise ValueError(f"harsim.motion.motions cannot bound geom type {geom_type}")
    return xpos[:, 2] - e


def _yaw_pitch_roll_quat(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Quaternions (T, 4) of Rz(yaw) Ry(pitch) Rx(-roll): pitch + = forward, roll + = to the left."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(-roll / 2), np.sin(-roll / 2)
    return np.stack([cy * cp * cr + sy * sp * sr,
                     cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr,
                     sy * cp * cr - cy * sp * sr], axis=1)


# --------------------------------------------------------------------------- play
def play(clip: Clip | str, body_or_shape: Body | BodyShape | None, duration_s: float,
         rng: np.random.Generator, *, fps: float = 30.0, variation: float = 1.0,
         at_furniture: bool = False) -> Motion:
    """Perform ``clip`` on a body for ``duration_s`` seconds.

    Parameters
    ----------
    clip : Clip or str
        A clip or the name of a shipped clip.
    body_or_shape : Body or BodyShape (None = the reference body)
    duration_s : float
        Length of the result; looping clips repeat their cycle, one-shot clips
        hold their last pose after the end (and are cut when longer).
    rng : numpy.random.Generator
        The only source of randomness: the same seed gives the same motion.
    fps : float, default=30.0
    variation : float, default=1.0
        Scale of every drawn variation around its neutral value (speed 1,
        amplitude 1, phase/offsets/lag/noise 0): 0 plays the clip as authored,
        1 uses the ranges as written.
    at_furniture : bool, default=False
        Place the clip's frame at its furniture in models/scene.xml
        (`FURNITURE`) instead of at the world origin facing +x.

    Returns
    -------
    Motion
        ``qpos`` (T, nq) with T = round(duration_s * fps), every frame labelled
        with the clip's activity; ``meta`` holds the clip name, the drawn
        variations, the furniture and, for clips handed over to physics, the
        push time and frame.

    The steps: `_play_inputs` (checks), `_draw_variations` (every random
    draw), `_channel_variation` (per-channel amplitude, offset, lag, noise),
    `_varied_keys`, `_channel_curves` (the timeline: loop repeated, speed,
    lag), `_hinge_angles`, `_flight_height`, `_assemble_qpos`, `_place_root`
    (floor or seat), `_plant_feet`, `_move_to_furniture` and `_play_meta`.
    """
    clip, body, duration_s, fps = _play_inputs(clip, body_or_shape, duration_s, rng, fps, variation)
    nh = len(body.joint_names)
    T = max(1, int(round(duration_s * fps)))
    t_out = np.arange(T) / fps

    draws = _draw_variations(rng, clip.variation, nh, variation, t_out)
    cv = _channel_variation(clip, body, draws, variation)
    tracks = _varied_keys(clip, nh, cv)
    tc_frames, curves = _channel_curves(clip, tracks, t_out, draws.speed, draws.phase, cv.lag)
    ch = {c: i for i, c in enumerate(clip.channels)}
    hinge = _hinge_angles(body, curves[:, :nh], cv.noise_deg, draws.noise_shape)
    root = {c: curves[:, ch[c]] for c in ROOT_CHANNELS}
    sit = np.clip(curves[:, ch["sit"]], 0.0, 1.0)
    flight_h = _flight_height(clip, tc_frames, draws.speed)

    q = _assemble_qpos(body, hinge, root)
    seat_h, low, ankles, geo = _place_root(body, clip, q, sit, root["dz"], flight_h)
    if clip.feet == "planted":
        _plant_feet(q, low[:, geo.foot], ankles, sit)
    origin, yaw0 = np.zeros(2), 0.0
    if at_furniture:
        origin, yaw0 = _move_to_furniture(q, clip.furniture)
    q = body.clip(q)

    meta = _play_meta(clip, body, draws, cv.upper, variation, seat_h, at_furniture, origin, yaw0)
    if clip.physics != "none":
        meta["physics"] = _physics_meta(clip, draws.speed, fps, T)
    labels = np.full(T, clip.activity, dtype=object)
    return Motion(qpos=q, fps=fps, shape=body.shape, labels=labels, activity=clip.activity, meta=meta)


def _play_inputs(clip: Clip | str, body_or_shape: Body | BodyShape | None, duration_s: float,
                 rng: np.random.Generator, fps: float, variation: float) -> tuple[Clip, Body, float, float]:
    """`play`'s arguments checked: the clip (a name is looked up), the body, duration and fps as floats."""
    if isinstance(clip, str):
        clip = get_clip(clip)
    if body_or_shape is None:
        body = Body()
    elif isinstance(body_or_shape, BodyShape):
        body = Body(body_or_shape)
    elif isinstance(body_or_shape, Body):
        body = body_or_shape
    else:
        raise TypeError(f"play: expected a Body or BodyShape, got {type(body_or_shape).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError("play: rng must be a numpy.random.Generator")
    duration_s = float(duration_s)
    fps = float(fps)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"play: duration_s must be positive, got {duration_s}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"play: fps must be positive, got {fps}")
    if not (math.isfinite(variation) and variation >= 0):
        raise ValueError(f"play: variation must be >= 0, got {variation}")
    if tuple(body.joint_names) != clip.channels[:len(body.joint_names)]:
        raise ValueError("play: the body's hinges differ from the clip library's reference model")
    return clip, body, duration_s, fps


@dataclass(frozen=True, eq=False)
class _Draws:
    """The random draws of one `play`, already scaled by ``variation`` around their neutral values."""

    speed: float
    phase: float
    amplitude: float
    offsets: np.ndarray                                     # (nh,) clip-wide hinge offsets (deg)
    groups: tuple[tuple[float, np.ndarray, float], ...]     # per group: amplitude, offsets (deg), lag (s)
    noise_shape: np.ndarray                                 # (T, nh) unit smooth noise


def _draw_variations(rng: np.random.Generator, var: Variation, nh: int, variation: float,
                     t_out: np.ndarray) -> _Draws:
    """Every draw of `play`: always the same number, in a fixed order (speed, phase, amplitude, offsets,
    per group amplitude / offsets / lag, then the noise curves)."""
    speed = _draw(rng, var.speed, 1.0, variation)
    speed = max(speed, 0.05)
    phase = _draw(rng, var.phase, 0.0, variation)
    amp = _draw(rng, var.amplitude, 1.0, variation)
    offsets = np.array([_draw(rng, var.offset, 0.0, variation) for _ in range(nh)])
    gdraws = []
    for g in var.groups:
        ga = _draw(rng, g.amplitude, 1.0, variation)
        go = np.array([_draw(rng, g.offset, 0.0, variation) for _ in g.channels])
        gl = _draw(rng, g.lag, 0.0, variation)
        gdraws.append((ga, go, gl))
    noise_shape = _smooth_noise(rng, t_out, nh)
    return _Draws(speed=speed, phase=phase, amplitude=amp, offsets=offsets, groups=tuple(gdraws),
                  noise_shape=noise_shape)


@dataclass(frozen=True, eq=False)
class _ChannelVariation:
    """The draws spread over the channels of a clip."""

    upper: np.ndarray       # (nh,) bool: hinge outside the legs (clip-wide offsets and noise apply)
    amplitude: np.ndarray   # (C,) factor about the channel's centre
    offset_deg: np.ndarray  # (nh,)
    noise_deg: np.ndarray   # (nh,) noise standard deviation, times ``variation``
    lag: np.ndarray         # (C,) seconds of clip time


def _channel_variation(clip: Clip, body: Body, draws: _Draws, variation: float) -> _ChannelVariation:
    """Clip-wide amplitude on the hinges, offsets and noise on the upper body, then the groups' own."""
    nh = len(body.joint_names)
    ch = {c: i for i, c in enumerate(clip.channels)}
    var = clip.variation
    upper = np.array([not n.startswith(_LEG_PREFIXES) for n in body.joint_names])
    amp_ch = np.ones(len(clip.channels))
    amp_ch[:nh] = draws.amplitude
    off_deg = np.where(upper, draws.offsets, 0.0)         # clip-wide offsets/noise: trunk, neck, arms
    noise_deg = np.where(upper, var.noise, 0.0)
    lag_ch = np.zeros(len(clip.channels))
    for g, (ga, go, gl) in zip(var.groups, draws.groups):
        for c, o in zip(g.channels, go):
            amp_ch[ch[c]] *= ga
            lag_ch[ch[c]] = gl
            if ch[c] < nh:
                off_deg[ch[c]] += o
                if g.noise is not None:
                    noise_deg[ch[c]] = g.noise
    return _ChannelVariation(upper=upper, amplitude=amp_ch, offset_deg=off_deg, noise_deg=noise_deg * variation,
                             lag=lag_ch)


def _varied_keys(clip: Clip, nh: int, cv: _ChannelVariation) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per channel the keys (times, values) with the amplitude (about the loop mean or the first value) and
    the hinge offsets applied."""
    tracks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for j, c in enumerate(clip.channels):
        tr = clip.tracks[c]
        tt, vv = tr.times.copy(), tr.values.copy()
        if cv.amplitude[j] != 1.0:
            if clip.loop is not None:
                sel = tt >= clip.loop[0] - 1e-9
                center = vv[sel & (tt < clip.loop[1] - 1e-9)].mean()
            else:
                sel = np.ones(tt.size, dtype=bool)
                center = vv[0]
            vv[sel] = center + cv.amplitude[j] * (vv[sel] - center)
        if j < nh:
            vv = vv + math.radians(cv.offset_deg[j])
        tracks[c] = (tt, vv)
    return tracks


def _channel_curves(clip: Clip, tracks: Mapping[str, tuple[np.ndarray, np.ndarray]], t_out: np.ndarray,
                    speed: float, phase: float, lag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The timeline: clip time of every frame (speed, phase) and every channel evaluated there (T, C), the
    loop repeated as often as needed (turning loops composed exactly, `_compose_planar`)."""
    shift = 0.0                                                     # clip time skipped at the start
    n_cycles, first_cycle = 0, 0
    if clip.loop is not None:
        cyc = clip.cycle
        shift = phase * cyc
        t_need = (t_out[-1] + abs(lag).max()) * speed + shift
        n_cycles = max(1, int(math.ceil((t_need - clip.loop[0]) / cyc)) + 1)
        first_cycle = -1 if clip.loop[0] <= 0 else 0
    tc_frames = t_out * speed + shift                                # clip time of each frame
    curves = np.empty((t_out.size, len(clip.channels)))
    groups: dict[tuple[bytes, float], list[int]] = {}     # channels with the same key times and lag
    for j, c in enumerate(clip.channels):
        groups.setdefault((tracks[c][0].tobytes(), float(lag[j])), []).append(j)
    for (_, lag_j), cols in groups.items():
        tq = tc_frames + lag_j
        if first_cycle == 0:
            tq = np.maximum(tq, 0.0)
        times = tracks[clip.channels[cols[0]]][0]
        values = np.stack([tracks[clip.channels[j]][1] for j in cols], axis=1)
        curves[:, cols] = _track_curve(clip, times, values, tq, n_cycles, first_cycle)
    if clip.loop is not None:
        ch = {c: i for i, c in enumerate(clip.channels)}
        curves[:, ch["dx"]], curves[:, ch["dy"]] = _compose_planar(
            clip, tracks, tc_frames, curves[:, ch["dx"]], curves[:, ch["dy"]], curves[:, ch["dyaw"]])
    return tc_frames, curves


def _hinge_angles(body: Body, curves: np.ndarray, noise_deg: np.ndarray, noise_shape: np.ndarray) -> np.ndarray:
    """Hinge curves plus the smooth noise, clipped to the joint ranges."""
    hinge = curves + np.radians(noise_deg) * noise_shape
    lo, hi = body.joint_ranges[:, 0], body.joint_ranges[:, 1]
    return np.clip(hinge, lo, hi)


def _flight_height(clip: Clip, tc_frames: np.ndarray, speed: float) -> np.ndarray:
    """(T,) ballistic root height of the frames inside a flight interval (clip time, folded into the loop)."""
    flight_h = np.zeros(tc_frames.size)
    if clip.flight:
        tc = tc_frames.copy()
        if clip.loop is not None:
            s, e = clip.loop
            tc = np.where(tc >= s, s + np.mod(tc - s, e - s), tc)
        for a, b in clip.flight:
            inside = (tc > a) & (tc < b)
            flight_h[inside] = 0.5 * _GRAVITY * (tc[inside] - a) * (b - tc[inside]) / speed ** 2
    return flight_h


def _assemble_qpos(body: Body, hinge: np.ndarray, root: Mapping[str, np.ndarray]) -> np.ndarray:
    """qpos (T, nq): the hinges, the root orientation and dx/dy; the height (1 m) is set by `_place_root`."""
    q = np.tile(body.qpos0, (hinge.shape[0], 1))
    q[:, body.joint_qpos_adr] = hinge
    q[:, 3:7] = _yaw_pitch_roll_quat(root["dyaw"], root["dpitch"], root["droll"])
    q[:, 0] = root["dx"]
    q[:, 1] = root["dy"]
    q[:, 2] = 1.0
    return q


def _place_root(body: Body, clip: Clip, q: np.ndarray, sit: np.ndarray, dz: np.ndarray, flight_h: np.ndarray):
    """Set the pelvis height of ``q`` (in place; seated frames also get their legs, `_seat_legs`): on the floor,
    on the seat, blended by ``sit``, never through the floor.

    Returns the seat height (or None), the lowest z of every geom (T, G), the ankles (T, 2, 3) and the
    `_Geometry`, all of the pose before the height is set (what `_plant_feet` needs).
    """
    geo = _Geometry(body)
    _, _, seat_h = furniture_anchor(clip.furniture)
    seated = sit > 0
    if seated.any():
        _seat_legs(body, geo, q, sit, dz, seat_h)
    xpos, xmat, ankles = geo.run(q)
    low = geo.lowest(xpos, xmat)
    z_floor = q[:, 2] - low.min(axis=1) + dz + flight_h
    z = z_floor
    if seated.any():
        z_seat = q[:, 2] - geo.seat_contact(xpos, xmat) + seat_h + dz
        z = np.maximum((1.0 - sit) * z_floor + sit * z_seat, z_floor)   # never through the floor
    q[:, 2] = z
    return seat_h, low, ankles, geo


def _plant_feet(q: np.ndarray, foot_low: np.ndarray, ankles: np.ndarray, sit: np.ndarray) -> None:
    """``feet = "planted"`` (in place): the lower foot stays put while not seated, the root x, y follow from
    the legs (blended with the authored x, y by ``sit``)."""
    support = np.argmin(foot_low, axis=1)
    rel = ankles[:, :, :2] - q[:, None, :2]                      # ankles relative to the root
    auth = q[:, :2].copy()
    locked = auth.copy()          # the root that keeps the support foot where it was
    for k in range(1, q.shape[0]):
        if sit[k] >= 1.0:
            continue
        f = support[k]
        locked[k] = locked[k - 1] - (rel[k, f] - rel[k - 1, f])
    q[:, :2] = sit[:, None] * auth + (1.0 - sit[:, None]) * locked


def _move_to_furniture(q: np.ndarray, furniture: str) -> tuple[np.ndarray, float]:
    """Move ``q`` (in place) from the clip's frame to ``furniture``'s anchor in the scene; returns the anchor."""
    origin, yaw0, _ = furniture_anchor(furniture)
    c0, s0 = math.cos(yaw0), math.sin(yaw0)
    x, y = q[:, 0].copy(), q[:, 1].copy()
    q[:, 0] = origin[0] + c0 * x - s0 * y
    q[:, 1] = origin[1] + s0 * x + c0 * y
    qy = np.array([math.cos(yaw0 / 2), 0.0, 0.0, math.sin(yaw0 / 2)])
    w1, v1 = qy[0], qy[1:]
    w2, v2 = q[:, 3].copy(), q[:, 4:7].copy()
    q[:, 3] = w1 * w2 - v2 @ v1
    q[:, 4:7] = w1 * v2 + w2[:, None] * v1 + np.cross(v1, v2)
    return origin, yaw0


def _play_meta(clip: Clip, body: Body, draws: _Draws, upper: np.ndarray, variation: float, seat_h: float | None,
               at_furniture: bool, origin: np.ndarray, yaw0: float) -> dict[str, Any]:
    """The ``meta`` of a played clip (without ``physics``)."""
    nh = len(body.joint_names)
    ch = {c: i for i, c in enumerate(clip.channels)}
    var = clip.variation
    return {
        "clip": clip.name,
        "source": f"builtin:{clip.name}",
        "activity": clip.activity,
        "posture": clip.posture,
        "furniture": clip.furniture,
        "seat_height_m": seat_h,
        "placed_at_furniture": bool(at_furniture),
        "frame_origin_xy": [float(origin[0]), float(origin[1])],
        "frame_yaw_deg": math.degrees(yaw0),
        "looping": clip.looping,
        "variation_scale": float(variation),
        "variation": {
            "speed": draws.speed,
            "phase": draws.phase,
            "amplitude": draws.amplitude,
            "offset_deg": {n: float(v) for n, v, u in zip(body.joint_names, draws.offsets, upper) if u},
            "noise_deg": float(var.noise * variation),
            "groups": {g.name: {"amplitude": ga, "lag_s": gl,
                                "offset_deg": {c: float(o) for c, o in zip(g.channels, go) if c in ch
                                               and ch[c] < nh}}
                       for g, (ga, go, gl) in zip(var.groups, draws.groups)},
        },
    }


def _physics_meta(clip: Clip, speed: float, fps: float, T: int) -> dict[str, Any]:
    """``meta["physics"]`` of a clip handed over to physics: the push time scaled by the speed, its frame."""
    t_push = clip.push_time / speed
    frame = int(round(t_push * fps))
    return {"mode": clip.physics, "push_time_s": t_push, "push_frame": frame if frame < T else None,
            "push_direction_deg": clip.push_direction_deg, "fall_mode": clip.fall_mode,
            "furniture": clip.furniture}


def _seat_legs(body: Body, geo: _Geometry, q: np.ndarray, sit: np.ndarray, dz: np.ndarray,
               seat_h: float) -> None:
    """Adjust knees/ankles (in place) of seated frames so the soles reach the floor, weighted by sit.

    Per leg: a foot below the floor raises the knee (hip and knee flex
    together, so the shin and foot keep their angle); a foot above it points
    the toes down (ankle plantar flexion) as far as the joint allows.
    """
    rows = np.flatnonzero(sit > 0)
    qs = q[rows].copy()

    def place(qq):
        xpos, xmat, _ = geo.run(qq, ankles=False)
        z0 = qq[:, 2] - geo.seat_contact(xpos, xmat) + seat_h + dz[rows]
        qq = qq.copy()
        qq[:, 2] = z0
        xpos, xmat, _ = geo.run(qq, ankles=False)
        return qq, geo.lowest(xpos, xmat, geo.foot)

    qs, foot = place(qs)
    lo, hi = body.qpos_lower, body.qpos_upper
    w = sit[rows]
    for f, side in enumerate("lr"):
        knee = body.qpos_index(f"{side}_knee")
        ankle = body.qpos_index(f"{side}_ankle_flex")

        hip = body.qpos_index(f"{side}_hip_swing")

        def sole(dlt, raise_knee, sel):
            qq = qs[sel].copy()
            if raise_knee:  # hip and knee flex together: the thigh tilts up, the shin keeps its angle
                qq[:, hip] = np.clip(qq[:, hip] + dlt, lo[hip], hi[hip])
                qq[:, knee] = np.clip(qq[:, knee] + dlt, lo[knee], hi[knee])
            else:           # plantar flexion: the toes go down
                qq[:, ankle] = np.clip(qq[:, ankle] - dlt, lo[ankle], hi[ankle])
            return geo.foot_lowest(qq, f)

        for raise_knee, mask, top in ((True, foot[:, f] < 0.0, math.radians(45)),
                                      (False, foot[:, f] > 0.005, math.radians(40))):
            sel = np.flatnonzero(mask)
            if not sel.size:
                continue
            a, b = np.zeros(sel.size), np.full(sel.size, top)
            for _ in range(14):     # bisection: b ends at the smallest change reaching the floor
                mid = 0.5 * (a + b)
                h = sole(mid, raise_knee, sel)
                more = (h < 0.0) if raise_knee else (h > 0.0)
                a, b = np.where(more, mid, a), np.where(more, b, mid)
            d = b * w[sel]
            r = rows[sel]
            if raise_knee:
                q[r, hip] += d
                q[r, knee] += d
            else:
                q[r, ankle] -= d
    q[rows] = np.clip(q[rows], lo, hi)
