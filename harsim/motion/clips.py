"""The authored clip library: keyframed activities in joint space, the clip files and their catalogue.

One TOML file per clip in ``datasets/motions/`` (the format is documented in
``datasets/motions/README.md``): an activity label, a posture (standing, or
sitting on a piece of furniture), keyframes of hinge angles in degrees with
optional root offsets (whole poses with ``fill = "hold"``, per-joint curves
with ``fill = "interpolate"``), a loop section for cyclic activities and
variation ranges. `load_clip` validates a file strictly (unknown keys, unknown hinges,
angles outside the model's joint ranges, non-increasing times: a `ClipError`
names the file and the key) into a frozen `Clip`; `load_all`, `list_clips` and
`get_clip` read the shipped library (`CLIPS_DIR`). The furniture a clip is
performed at (`FURNITURE`) is placed by `furniture_anchor` and its relatives.
`harsim.motion.motions.play` turns a clip into a `Motion`.
"""

from __future__ import annotations

import difflib
import fnmatch
import functools
import hashlib
import math
import os
import stat
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from harsim.world.body import BodyShape, build_model
from harsim.paths import CLIPS_DIR

__all__ = [
    "CLIPS_DIR", "ClipError", "Clip", "Keyframe", "Variation", "VariationGroup", "FURNITURE", "FALL_MODES",
    "ROOT_CHANNELS", "Track", "desk_pose", "furniture_anchor", "furniture_anchor_at", "furniture_body", "get_clip",
    "library_fingerprint", "list_clips", "load_all", "load_clip", "table_height",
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

_TOP_KEYS = {
    "activity", "description", "posture", "furniture", "feet", "interpolation", "fill", "loop", "pose",
    "keyframes", "flight", "physics", "push_time", "push_direction_deg", "fall_mode", "variation",
}
_VARIATION_KEYS = {"speed", "phase", "amplitude", "offset", "noise", "groups"}
_GROUP_KEYS = {"joints", "amplitude", "offset", "lag", "noise"}
# Clip-wide offset and noise leave the legs alone (feet stay flat); groups can vary them.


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


def hinge_names() -> tuple[str, ...]:
    """The humanoid's hinges (models/humanoid.xml, in qpos order): what clips and recipes name."""
    return _reference()[0]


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


def library_fingerprint(folder=None) -> str:
    """sha256 of the clip library in ``folder`` (default: the shipped one): every file's name and
    bytes, in name order. It changes whenever a clip is added, removed or edited, so the caches
    of data made from the clips (scenarios, generated datasets, default models) key on it."""
    root = _folder(folder)
    try:
        with os.scandir(root) as entries:  # one directory read; the files are hashed again only when a stamp moves
            stamp = tuple(sorted((e.name, e.stat().st_mtime_ns, e.stat().st_size) for e in entries
                                 if e.name.endswith(".toml") and e.is_file()))
    except FileNotFoundError:
        stamp = ()
    return _library_hash(str(root), stamp)


@functools.lru_cache(maxsize=16)
def _library_hash(root: str, stamp: tuple[tuple[str, int, int], ...]) -> str:
    h = hashlib.sha256()
    for name, _, _ in stamp:
        h.update(name.encode("utf-8") + b"\0")
        h.update((Path(root) / name).read_bytes() + b"\0")
    return h.hexdigest()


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
    try:
        st = path.stat()        # one stat: is it a file, and its stamp for the cache (edited clips reload)
    except OSError:
        st = None
    if st is None or not stat.S_ISREG(st.st_mode):
        known = sorted(p.stem for p in _folder(folder).glob("*.toml"))
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise KeyError(f"no clip {name!r} in {_folder(folder)}{hint}")
    return _load_cached(str(path), st.st_mtime_ns)


