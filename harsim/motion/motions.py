"""Playing an authored clip (`harsim.motion.clips`) into a `Motion` for one body: `play`.

`play` draws the clip's variations from a `numpy.random.Generator`, repeats
the loop to the requested duration, interpolates smoothly, clips to the joint
ranges and places the root so the body rests on the floor (or on the seat).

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
anchor, see `harsim.motion.clips.FURNITURE`); ``play(..., at_furniture=True)`` puts it at the
furniture of models/scene.xml instead. Every frame carries the clip's
activity label, transitions (sitting down, standing up) included.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from harsim.motion.clips import ROOT_CHANNELS, Clip, Variation, furniture_anchor, get_clip
from harsim.motion.trajectory import Motion
from harsim.motion import _placement_kernels as _pk
from harsim.world.body import Body, BodyShape, GeomPoses, KinematicTree, shared_body

__all__ = ["play"]

_GRAVITY = 9.81
_SEAT_GEOMS = ("pelvis",)            # rest on the seat, with the hip ends of the thighs
_THIGH_GEOMS = ("l_thigh", "r_thigh")
_FOOT_GEOMS = ("l_foot", "r_foot")
_BOUNDED = (_pk.CAPSULE, _pk.SPHERE, _pk.ELLIPSOID, _pk.BOX, _pk.CYLINDER)   # geom types `lowest` can bound
_LEG_PREFIXES = ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")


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


def _draws(rng: np.random.Generator, rng_range: tuple[float, float], neutral: float, scale: float,
           n: int) -> np.ndarray:
    """``n`` `_draw` at once: one ``uniform(size=n)`` gives the numbers of n scalar draws in turn, bit for bit."""
    u = rng.uniform(rng_range[0], rng_range[1], size=n) if rng_range[1] > rng_range[0] else np.full(n, rng_range[0])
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
        self.type = m.geom_type[self.ids].astype(np.int64)
        self.size = np.ascontiguousarray(m.geom_size[self.ids], dtype=np.float64)
        name = [m.geom(int(g)).name for g in self.ids]
        self.foot = [name.index(n) for n in _FOOT_GEOMS]
        self.seat = [name.index(n) for n in _SEAT_GEOMS]
        self.thigh = [name.index(n) for n in _THIGH_GEOMS]

        for gt in self.type:
            if int(gt) not in _BOUNDED:
                raise ValueError(f"harsim.motion.motions cannot bound geom type {int(gt)}")
        self._all = np.arange(self.ids.size, dtype=np.int64)
        self.poses = GeomPoses(m, self.ids)
        # the ankle sites L_FOOT, R_FOOT on the legs' bodies only: the same bits as the whole tree, less work
        self._ankles = KinematicTree(m, body.site_ids[13:15])
        self._some: dict[tuple[int, ...], tuple[GeomPoses, np.ndarray, np.ndarray]] = {}   # by `_poses_of`

    def run(self, qpos: np.ndarray, ankles: bool = True):
        """Geom positions (T, G, 3), rotations (T, G, 3, 3) and ankles (T, 2, 3): numba forward kinematics
        (`harsim.world.body.GeomPoses`, equal to MuJoCo's ``geom_xpos`` / ``geom_xmat``)."""
        q = np.ascontiguousarray(qpos, dtype=np.float64)
        xpos, xmat = self.poses(q)
        ank = self._ankles.sites(q) if ankles else None   # L_FOOT, R_FOOT (ankles)
        return xpos, xmat, ank

    def lowest(self, xpos: np.ndarray, xmat: np.ndarray, only=None) -> np.ndarray:
        """(T, G) lowest world z of every geom (of the geoms ``only`` lists, as (T, len(only)))."""
        which = self._all if only is None else np.asarray(only, dtype=np.int64)
        low = np.empty((xpos.shape[0], which.size))
        _pk.lowest_z(self.type, self.size, which, np.ascontiguousarray(xpos), np.ascontiguousarray(xmat), low)
        return low

    def sole_change(self, qs: np.ndarray, sel: np.ndarray, f: int, joints: tuple[int, int, int],
                    raise_knee: bool, top: float, lo: np.ndarray, hi: np.ndarray, steps: int) -> np.ndarray:
        """(len(sel),) the smallest change of leg ``f`` (0 left, 1 right) that brings the sole of frames
        ``qs[sel]`` to the floor, by ``steps`` bisections in [0, top] (see `_seat_legs`); ``joints`` the qpos
        indices of its hip swing, knee and ankle flexion. One kernel call on the forward kinematics of that
        leg alone (`harsim.motion._placement_kernels.seat_bisect`)."""
        g = self.foot[f]
        poses = self._poses_of((g,))[0]    # one foot's geom alone: its kinematics runs over the leg's bodies only
        out = np.empty(sel.size)
        hip, knee, ankle = joints
        _pk.seat_bisect(np.ascontiguousarray(qs, dtype=np.float64), np.ascontiguousarray(sel, dtype=np.int64),
                        bool(raise_knee), int(hip), int(knee), int(ankle), lo, hi, float(top), int(steps),
                        poses.tree.fk_tree, poses.geom_body, poses.geom_pos, poses.geom_mat,
                        int(self.type[g]), self.size[g], out)
        return out

    def _poses_of(self, which: tuple[int, ...]) -> tuple[GeomPoses, np.ndarray, np.ndarray]:
        """The kinematics of the geoms ``which`` alone (their bodies and the bodies' ancestors: the same bits
        as the whole tree's) and their types and sizes, built once per set."""
        got = self._some.get(which)
        if got is None:
            sel = list(which)
            got = self._some[which] = (GeomPoses(self.m, self.ids[sel]), self.type[sel].copy(),
                                       np.ascontiguousarray(self.size[sel]))
        return got

    def _lowest_of(self, which: tuple[int, ...], qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T, len(which)) lowest world z of the geoms ``which`` over qpos, with their positions and rotations
        (as `lowest` on `run`'s poses, from the kinematics of those geoms only)."""
        poses, gtype, size = self._poses_of(which)
        xpos, xmat = poses(qpos)
        low = np.empty((xpos.shape[0], len(which)))
        _pk.lowest_z(gtype, size, np.arange(len(which), dtype=np.int64), xpos, xmat, low)
        return low, xpos, xmat

    def seat_contact_of(self, qpos: np.ndarray) -> np.ndarray:
        """`seat_contact` of qpos (T, nq), from the kinematics of the pelvis and the thighs only."""
        ns = len(self.seat)
        low, xpos, xmat = self._lowest_of((*self.seat, *self.thigh), qpos)
        return self._seat_low(low[:, :ns].min(axis=1), xpos[:, ns:], xmat[:, ns:])

    def foot_lowest_of(self, qpos: np.ndarray) -> np.ndarray:
        """(T, 2) lowest z of the soles (left, right) over qpos (T, nq), from the legs' kinematics only."""
        return self._lowest_of(tuple(self.foot), qpos)[0]

    def _seat_low(self, low: np.ndarray, thigh_pos: np.ndarray, thigh_mat: np.ndarray) -> np.ndarray:
        """The seat contact: ``low`` (the pelvis) or the hip-end spheres of the thighs (poses (T, 2, ...)) if
        lower."""
        for k, g in enumerate(self.thigh):
            axis = thigh_mat[:, k, :, 2]
            top = thigh_pos[:, k] + axis * self.size[g, 1] * np.sign(axis[:, 2:3] + 1e-12)   # upper end
            low = np.minimum(low, top[:, 2] - self.size[g, 0])
        return low

    def seat_contact(self, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """(T,) lowest z of the pelvis and of the hip-end spheres of the thighs."""
        return self._seat_low(self.lowest(xpos, xmat, self.seat).min(axis=1), xpos[:, self.thigh],
                              xmat[:, self.thigh])


@functools.lru_cache(maxsize=32)
def _geometry(body: Body) -> _Geometry:
    """The `_Geometry` of a body, built once per body (bodies hash by identity)."""
    return _Geometry(body)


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
    keys = _varied_keys(clip, nh, cv)
    tc_frames, curves = _channel_curves(clip, keys, t_out, draws.speed, draws.phase, cv.lag)
    ch = {c: i for i, c in enumerate(clip.channels)}
    hinge = _hinge_angles(body, curves[:, :nh], cv.noise_deg, draws.noise_shape)
    root = {c: curves[:, ch[c]] for c in ROOT_CHANNELS}
    sit = np.clip(curves[:, ch["sit"]], 0.0, 1.0)
    flight_h = _flight_height(clip, tc_frames, draws.speed)

    q = _assemble_qpos(body, hinge, root)
    seat_h, low, ankles, geo = _place_root(body, clip, q, sit, root["dz"], flight_h, ankles=clip.feet == "planted")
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
        body = shared_body()
    elif isinstance(body_or_shape, BodyShape):
        body = shared_body(body_or_shape)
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
    offsets = _draws(rng, var.offset, 0.0, variation, nh)
    gdraws = []
    for g in var.groups:
        ga = _draw(rng, g.amplitude, 1.0, variation)
        go = _draws(rng, g.offset, 0.0, variation, len(g.channels))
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


@dataclass(frozen=True, eq=False)
class _KeyGroup:
    """The channels of a clip keyed at the same times: their keys as one matrix, and what an amplitude
    scales (the keys from the loop's start on, or all of them, about the mean of the loop's keys or the
    first value)."""

    times: np.ndarray       # (K,)
    cols: np.ndarray        # (C,) int64: the channels, in the clip's order
    values: np.ndarray      # (K, C), as written (radians, metres, sit)
    scaled: np.ndarray      # (K,) bool: the keys an amplitude scales (the same for every channel)
    centre: np.ndarray      # (C,) what it scales them about


@functools.lru_cache(maxsize=256)
def _key_groups(clip: Clip) -> tuple[_KeyGroup, ...]:
    """The `_KeyGroup` of a clip (clips hash by identity), in the order their first channel comes."""
    seen: dict[bytes, list[int]] = {}
    for j, c in enumerate(clip.channels):
        seen.setdefault(clip.tracks[c].times.tobytes(), []).append(j)
    out = []
    for cols in seen.values():
        times = clip.tracks[clip.channels[cols[0]]].times
        values = np.stack([clip.tracks[clip.channels[j]].values for j in cols], axis=1)
        if clip.loop is not None:
            sel = times >= clip.loop[0] - 1e-9
            loop = sel & (times < clip.loop[1] - 1e-9)
            # one channel's mean at a time: numpy sums a column of a matrix in another order than a vector
            centre = np.array([values[loop, k].mean() for k in range(len(cols))])
        else:
            sel = np.ones(times.size, dtype=bool)
            centre = values[0].copy()
        out.append(_KeyGroup(times=times, cols=np.array(cols, dtype=np.int64), values=values,
                             scaled=sel, centre=centre))
    return tuple(out)


def _varied_keys(clip: Clip, nh: int, cv: _ChannelVariation) -> list[tuple[_KeyGroup, np.ndarray]]:
    """Per group of key times (`_key_groups`) the keys (K, C) with the amplitude (about the loop mean or the
    first value) and the hinge offsets applied: element by element the arithmetic of one channel at a time."""
    out = []
    for grp in _key_groups(clip):
        vv = grp.values.copy()
        amp = cv.amplitude[grp.cols]
        if (amp != 1.0).any():
            mask = grp.scaled[:, None] & (amp != 1.0)[None, :]
            vv[mask] = (grp.centre + amp * (vv - grp.centre))[mask]
        hinge = np.flatnonzero(grp.cols < nh)
        if hinge.size:
            vv[:, hinge] = vv[:, hinge] + np.array([math.radians(cv.offset_deg[j]) for j in grp.cols[hinge]])
        out.append((grp, vv))
    return out


def _channel_curves(clip: Clip, keys: list[tuple[_KeyGroup, np.ndarray]], t_out: np.ndarray,
                    speed: float, phase: float, lag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The timeline: clip time of every frame (speed, phase) and every channel evaluated there (T, C), the
    loop repeated as often as needed (turning loops composed exactly, `_compose_planar`); ``keys`` from
    `_varied_keys`."""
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
    for grp, vv in keys:
        lags = lag[grp.cols]
        for lag_j in dict.fromkeys(lags.tolist()):                  # channels with the same times and lag
            sub = np.flatnonzero(lags == lag_j)
            tq = tc_frames + lag_j
            if first_cycle == 0:
                tq = np.maximum(tq, 0.0)
            values = vv if sub.size == grp.cols.size else vv[:, sub]
            curves[:, grp.cols[sub]] = _track_curve(clip, grp.times, values, tq, n_cycles, first_cycle)
    if clip.loop is not None:
        ch = {c: i for i, c in enumerate(clip.channels)}
        root = {}
        for grp, vv in keys:
            for k, j in enumerate(grp.cols):
                if clip.channels[j] in ("dx", "dy", "dyaw"):
                    root[clip.channels[j]] = (grp.times, vv[:, k])
        curves[:, ch["dx"]], curves[:, ch["dy"]] = _compose_planar(
            clip, root, tc_frames, curves[:, ch["dx"]], curves[:, ch["dy"]], curves[:, ch["dyaw"]])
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


def _place_root(body: Body, clip: Clip, q: np.ndarray, sit: np.ndarray, dz: np.ndarray, flight_h: np.ndarray,
                *, ankles: bool = True):
    """Set the pelvis height of ``q`` (in place; seated frames also get their legs, `_seat_legs`): on the floor,
    on the seat, blended by ``sit``, never through the floor.

    Returns the seat height (or None), the lowest z of every geom (T, G), the ankles (T, 2, 3; None when
    ``ankles`` is False) and the `_Geometry`, all of the pose before the height is set (what `_plant_feet`
    needs).
    """
    geo = _geometry(body)
    _, _, seat_h = furniture_anchor(clip.furniture)
    seated = sit > 0
    if seated.any():
        _seat_legs(body, geo, q, sit, dz, seat_h)
    xpos, xmat, ankles = geo.run(q, ankles=ankles)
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
    T = q.shape[0]
    if T > 1:
        k, f = np.arange(1, T), support[1:]
        step = rel[k, f] - rel[k - 1, f]                         # the support foot's move, frame k - 1 -> k
        # frame k = frame k - 1 minus that move; a fully seated frame starts again from the authored root.
        # Each run from such a frame (or frame 0) on is one running sum: add.accumulate adds in order, the
        # same bits as the frame-by-frame loop
        restart = np.r_[0, np.flatnonzero(sit[1:] >= 1.0) + 1, T]
        for a, b in zip(restart[:-1], restart[1:]):
            if b - a > 1:
                locked[a:b] = np.add.accumulate(np.concatenate([auth[a:a + 1], -step[a:b - 1]]), axis=0)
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

    def place(qq):    # the kinematics of the geoms each step reads only (the same bits as the whole tree's)
        z0 = qq[:, 2] - geo.seat_contact_of(qq) + seat_h + dz[rows]
        qq = qq.copy()
        qq[:, 2] = z0
        return qq, geo.foot_lowest_of(qq)

    qs, foot = place(qs)
    lo, hi = body.qpos_lower, body.qpos_upper
    w = sit[rows]
    for f, side in enumerate("lr"):
        knee = body.qpos_index(f"{side}_knee")
        ankle = body.qpos_index(f"{side}_ankle_flex")

        hip = body.qpos_index(f"{side}_hip_swing")
        for raise_knee, mask, top in ((True, foot[:, f] < 0.0, math.radians(45)),
                                      (False, foot[:, f] > 0.005, math.radians(40))):
            sel = np.flatnonzero(mask)
            if not sel.size:
                continue
            # bisection (14 steps): b ends at the smallest change reaching the floor; a raised knee flexes
            # hip and knee together (the thigh tilts up, the shin keeps its angle), else the toes go down
            b = geo.sole_change(qs, sel, f, (hip, knee, ankle), raise_knee, top, lo, hi, 14)
            d = b * w[sel]
            r = rows[sel]
            if raise_knee:
                q[r, hip] += d
                q[r, knee] += d
            else:
                q[r, ankle] -= d
    q[rows] = np.clip(q[rows], lo, hi)
