"""Perturbations: how a drawn `Perturbation` changes a `Motion`.

A frozen `Perturbation` holds every drawn value of one clip (its
`Perturbation.to_dict` goes into the manifest); `harsim.datasets.variation.draw` draws
it from a recipe's ``[perturb]``, ``[subjects]`` and ``[camera]`` sections.
`apply` applies it to a Motion, `body_shape` gives the drawn body and
`camera_pose` the drawn camera. `pushes_for` turns the drawn pushes into
`harsim.motion.physics.Push` objects for `harsim.motion.physics.track`.

What `apply` does, in order
---------------------------
1. Time: output frame j (at the input fps) shows the input at frame
   position ``x_j`` (`time_map`): start at ``start_phase`` x the clip length,
   play at ``speed`` (the output lasts input / speed, +-1 frame) with a
   smooth monotonic time warp: the playback rate is ``1 + sum_k a_k
   sin(2 pi f_k t + phi_k)`` (3 sines, f_k in [0.1, 0.5] Hz, rate sd =
   ``time_warp``), normalised to mean 1 and kept >= 0.5 (so x is strictly
   increasing). Looping clips (``loop=True``, or meta "loop"/"looping" true
   and the last frame joining the first seamlessly) are *rotated*: the output
   starts at the phase and wraps around, one full cycle long; other clips are
   *cut*: the part before the phase is dropped. qpos is interpolated (hinges
   and root position linearly, the root quaternion by normalised lerp);
   each output frame takes the label of the nearest input frame, and a label
   segment that falls between two output frames (short segments at high
   speed) is given one frame of a neighbour that has more than one, so no
   segment is lost and none invented; one that cannot be kept is counted in
   ``meta["perturb_stats"]["label_segments_dropped"]``.
2. Joint space: hinge deviations from the clip's mean pose are scaled by
   ``amplitude``, the ``posture`` offsets (degrees per hinge: a constant change
   of the clip's posture, e.g. fitted to recorded people by `harsim sim2real
   --fit-posture`) are added, smooth style noise is added to the upper-body hinges
   (`STYLE_JOINTS`: waist, neck, shoulders, elbows; per hinge a constant
   plus 3 sines below 0.8 Hz, sd ``style_noise_deg``, from ``style_seed``;
   the legs get none, see `STYLE_JOINTS`), and the hinges are clipped to
   the joint ranges.
3. Body and floor: with ``reshape=True`` the motion is carried over to
   `body_shape` (joint angles are shape-independent). After joint edits or
   a new body the root is re-solved per frame so the feet stay consistent
   with the floor: the lowest sole point keeps its height (scaled to the new
   body) and the support foot (the lower one) keeps its horizontal motion
   (none when planted), so edited legs neither sink, float nor skate and a
   taller body takes longer steps. Both are weighted by how much the person
   stands (the pelvis above 75 % of its standing height: fully; below 60 %,
   seated or lying: not at all, the root stays as authored). Without edits
   and with the same body this step is skipped (exact identity).
4. Mirror: across the person's mean sagittal plane (`mirror`).
5. Placement (``place=True``): a rigid motion of the whole trajectory that
   puts the mean pelvis position at ``distance_m`` in front of the camera
   along its axis and ``lateral_m`` to the side (positive = to the camera's
   left = world +y for the default camera = OpenNI sensor +x), and turns the
   person so that the mean facing is ``heading_deg`` from facing the camera
   (0 = facing it, positive = turned counter-clockwise seen from above, i.e.
   to the person's own left).

Camera convention (`camera_pose`)
---------------------------------
The nominal camera stands at ``camera_xy`` (default: the world origin, where
models/scene.xml has its Kinect) looking horizontally along ``camera_yaw``
(default 0 = +x), i.e. at the spot ``distance_m`` ahead on its axis where the
person is placed (offset by ``lateral_m``). `camera_pose` puts it at
``camera_height_m`` above the floor, tilted down by ``camera_tilt_deg``
(pitch = -tilt; positive = looking down, as in the recipe) and shifted by
``camera_shift_m`` along its horizontal viewing direction (the recipe's
``distance_jitter_m``; positive = toward the person; the height stays the
drawn one). So with ``lateral_m = 0`` the person's torso is on the image's
vertical centre line, and vertically within the tilt / height offset.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from harsim.world.body import FACTORS, Body, BodyShape, shared_body
from harsim.motion import _physics_kernels as _pk
from harsim.motion.physics import Push
from harsim.world.camera import CameraPose
from harsim.motion.trajectory import Motion

__all__ = [
    "Perturbation", "PushSpec", "body_shape", "shape_with_height", "apply", "mirror", "time_map",
    "camera_pose", "pushes_for", "forward_xy", "rigid", "WARP_SINES", "WARP_BAND_HZ", "STYLE_SINES",
    "STYLE_JOINTS", "PUSH_T_FRAC", "PUSH_DURATION_S",
]

#: Number of sines of the time warp and their frequency band (Hz).
WARP_SINES = 3
WARP_BAND_HZ = (0.1, 0.5)
#: Lowest playback rate relative to the mean (keeps the time map strictly increasing).
WARP_MIN_RATE = 0.5
#: Number of sines per hinge of the style noise and their band (Hz, all below 1 Hz).
STYLE_SINES = 3
STYLE_BAND_HZ = (0.05, 0.8)
#: Hinges (name prefixes) that get style noise: the upper body. The legs get none: with both feet
#: on the floor their angles are tied by the contacts, and independent noise would make the feet
#: slide against each other (infeasible for `harsim.motion.physics`, foot skating in the skeleton).
STYLE_JOINTS = ("waist_", "neck_", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow")
#: Push draws: start (fraction of the clip), duration (s).
PUSH_T_FRAC = (0.2, 0.6)
PUSH_DURATION_S = (0.1, 0.3)


# --------------------------------------------------------------------------- the drawn values
@dataclass(frozen=True)
class PushSpec:
    """A drawn push, relative to the clip and the person (resolved by `pushes_for`).

    t_frac: start as a fraction of the perturbed clip's duration.
    direction_deg: horizontal direction of the force relative to the
    person's facing at that moment, counter-clockwise from above: 0 =
    pushed from behind (toward where they face), 90 = toward their left.
    force_n: magnitude (N). duration_s: how long it acts. body: MuJoCo body.
    """

    t_frac: float
    direction_deg: float
    force_n: float
    duration_s: float
    body: str = "torso"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Perturbation:
    """Every value drawn for one clip (see the module docstring for their meaning).

    Fields: ``height`` (standing height, m) and ``proportions`` (the eight
    `harsim.world.body.FACTORS`); ``speed``; ``time_warp`` (rate sd) with
    ``warp_amplitudes``, ``warp_freqs_hz``, ``warp_phases`` (rad);
    ``amplitude``; ``style_noise_deg`` and ``style_seed``; ``mirror``;
    ``start_phase`` (fraction of the clip); ``distance_m``, ``lateral_m``,
    ``heading_deg`` (placement); ``camera_height_m``, ``camera_tilt_deg``,
    ``camera_shift_m``; ``pushes`` (tuple of `PushSpec`); ``seed`` (the
    integer every group's stream derives from); ``posture`` (hinge name ->
    offset in degrees, from the recipe's ``[posture."<activity>"]``; not drawn).
    """

    height: float
    proportions: dict[str, float]
    speed: float = 1.0
    time_warp: float = 0.0
    warp_amplitudes: tuple[float, ...] = ()
    warp_freqs_hz: tuple[float, ...] = ()
    warp_phases: tuple[float, ...] = ()
    amplitude: float = 1.0
    style_noise_deg: float = 0.0
    style_seed: int = 0
    mirror: bool = False
    start_phase: float = 0.0
    distance_m: float = 2.5
    lateral_m: float = 0.0
    heading_deg: float = 0.0
    camera_height_m: float = 1.0
    camera_tilt_deg: float = 0.0
    camera_shift_m: float = 0.0
    pushes: tuple[PushSpec, ...] = ()
    seed: int = 0
    posture: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        props = dict(self.proportions)
        unknown = sorted(set(props) - set(FACTORS))
        if unknown:
            raise ValueError(f"Perturbation.proportions: unknown segment(s) {unknown}; known: {', '.join(FACTORS)}")
        object.__setattr__(self, "proportions", {k: float(props.get(k, 1.0)) for k in FACTORS})
        n = len(self.warp_amplitudes)
        if len(self.warp_freqs_hz) != n or len(self.warp_phases) != n:
            raise ValueError("Perturbation: warp_amplitudes, warp_freqs_hz and warp_phases must have equal lengths")
        for name in ("warp_amplitudes", "warp_freqs_hz", "warp_phases"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"Perturbation.speed must be > 0, got {self.speed!r}")
        if not 0.0 <= self.start_phase <= 1.0:
            raise ValueError(f"Perturbation.start_phase must be in [0, 1], got {self.start_phase!r}")
        if self.amplitude < 0 or self.style_noise_deg < 0 or self.time_warp < 0:
            raise ValueError("Perturbation: amplitude, style_noise_deg and time_warp must be >= 0")
        if not (self.distance_m > 0):
            raise ValueError(f"Perturbation.distance_m must be > 0, got {self.distance_m!r}")
        if not (self.camera_height_m > 0):
            raise ValueError(f"Perturbation.camera_height_m must be > 0, got {self.camera_height_m!r}")
        if not -90.0 < self.camera_tilt_deg < 90.0:
            raise ValueError(f"Perturbation.camera_tilt_deg must be in (-90, 90), got {self.camera_tilt_deg!r}")
        pushes = tuple(self.pushes)
        for p in pushes:
            if not isinstance(p, PushSpec):
                raise TypeError(f"Perturbation.pushes must hold PushSpec objects, got {type(p).__name__}")
        object.__setattr__(self, "pushes", pushes)
        object.__setattr__(self, "mirror", bool(self.mirror))
        object.__setattr__(self, "style_seed", int(self.style_seed))
        object.__setattr__(self, "seed", int(self.seed))
        posture = {str(k): float(v) for k, v in dict(self.posture).items()}
        bad = sorted(k for k, v in posture.items() if not math.isfinite(v))
        if bad:
            raise ValueError(f"Perturbation.posture: the offsets of {bad} must be finite degrees")
        object.__setattr__(self, "posture", dict(sorted(posture.items())))

    def __hash__(self) -> int:  # proportions is a dict: hash the canonical JSON
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    @classmethod
    def neutral(cls, shape: BodyShape | None = None, **changes: Any) -> "Perturbation":
        """The perturbation that changes nothing but placement (body = ``shape``), with ``changes``."""
        shape = BodyShape() if shape is None else shape
        base = cls(height=shape.standing_height, proportions=shape.factors())
        return dataclasses.replace(base, **changes) if changes else base

    def replace(self, **changes: Any) -> "Perturbation":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Perturbation":
        """Inverse of `to_dict` (e.g. read back from a manifest); an unknown key is an error naming it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"Perturbation.from_dict: unknown key(s) {unknown}")
        values = dict(data)
        values["pushes"] = tuple(PushSpec(**d) if isinstance(d, Mapping) else d for d in values.get("pushes", ()))
        return cls(**values)

    @property
    def shape(self) -> BodyShape:
        """`body_shape` of this perturbation."""
        return body_shape(self)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every drawn value (for the manifest)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "pushes":
                v = [p.to_dict() for p in v]
            elif f.name == "posture":
                if not v:           # left out when empty: the manifests of recipes without it are unchanged
                    continue
                v = dict(v)
            elif f.name == "proportions":
                v = dict(v)
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out


# --------------------------------------------------------------------------- the drawn body
def shape_with_height(height: float, factors: Mapping[str, float]) -> BodyShape:
    """The body of standing height ``height`` (m) with the segment ``factors`` (`harsim.world.body.FACTORS`)."""
    try:
        probe = BodyShape(height=height, **factors)
        return probe.replace(height=height * height / probe.standing_height)
    except ValueError as exc:
        raise ValueError(f"subjects: the drawn body (height {height:.3f} m, proportions "
                         f"{ {k: round(v, 3) for k, v in factors.items()} }) is not plausible: {exc}") from None


def body_shape(p: Perturbation) -> BodyShape:
    """The drawn body: standing height ``p.height`` with the drawn segment proportions."""
    return shape_with_height(p.height, p.proportions)


# --------------------------------------------------------------------------- time
def _warped(p: Perturbation) -> bool:
    return bool(np.any(np.array(p.warp_amplitudes, dtype=float)))


def _warp_G(p: Perturbation, u: np.ndarray, duration_s: float) -> tuple[np.ndarray, float]:
    """Normalised warp G(u) on [0, 1] (G(0) = 0, G(1) = 1) and its smallest slope."""
    a = np.array(p.warp_amplitudes, dtype=float)
    if a.size == 0 or not np.any(a) or duration_s <= 0:
        return u.copy(), 1.0
    w = 2 * math.pi * np.array(p.warp_freqs_hz) * duration_s
    ph = np.array(p.warp_phases)
    grid = np.linspace(0.0, 1.0, 2049)
    scale = 1.0
    for _ in range(60):
        aa = a * scale
        rate = 1.0 + np.sin(np.outer(grid, w) + ph) @ aa
        R1 = 1.0 + float(np.sum(aa * (np.cos(ph) - np.cos(w + ph)) / w))
        if R1 > 0 and rate.min() / R1 >= WARP_MIN_RATE:
            break
        scale *= 0.8
    else:  # pragma: no cover - 0.8**60 is negligible
        return u.copy(), 1.0
    R = u + (np.cos(ph) - np.cos(np.outer(u, w) + ph)) @ (aa / w)
    return R / R1, float(rate.min() / R1)


def _loops(motion: Motion, loop: bool | None) -> bool:
    if loop is not None:
        return bool(loop)
    if not (motion.meta.get("loop") or motion.meta.get("looping")):
        return False
    q = motion.qpos[:, 7:]
    if len(q) < 3:
        return False
    step = float(np.abs(np.diff(q, axis=0)).max())
    return float(np.abs(q[0] - q[-1]).max()) <= 2.0 * step + 1e-9


def time_map(p: Perturbation, n_in: int, fps: float, *, loop: bool = False,
             n_frames: int | None = None) -> np.ndarray:
    """Input frame positions (float, unwrapped for loops) shown by each output frame.

    Strictly increasing; ``len = n_frames`` or ``round(n_avail / speed)``
    (n_avail = n_in for loops, the frames from the start phase on otherwise).
    ``n_frames`` (loops only) asks for a longer/shorter output that keeps
    wrapping around the cycle.
    """
    if n_in < 1:
        raise ValueError("time_map: the motion has no frames")
    s0 = p.start_phase * n_in if loop else min(p.start_phase * n_in, n_in - 1.0)
    if loop:
        T_out = int(n_frames) if n_frames is not None else max(1, int(round(n_in / p.speed)))
        span = n_in if n_frames is None else T_out * p.speed
        if not _warped(p):
            return s0 + np.arange(T_out) * (span / T_out)          # exact steps of 1 at speed 1
        u = np.arange(T_out) / T_out
        G, _ = _warp_G(p, u, T_out / fps)
        return s0 + span * G
    if n_frames is not None:
        raise ValueError("time_map: n_frames is only for looping clips (a one-shot clip is cut, not repeated)")
    T_out = max(1, int(round((n_in - s0) / p.speed)))
    if T_out == 1:
        return np.array([s0])
    span = n_in - 1 - s0
    if not _warped(p):
        return s0 + np.arange(T_out) * (span / (T_out - 1))
    u = np.arange(T_out) / (T_out - 1)
    G, _ = _warp_G(p, u, T_out / fps)
    return s0 + span * G


def _resample(q: np.ndarray, x: np.ndarray, loop: bool) -> tuple[np.ndarray, np.ndarray]:
    """qpos at frame positions x (linear; nlerp for the root quaternion) and nearest input frames."""
    T = q.shape[0]
    k = np.floor(x).astype(np.int64)
    a = x - k
    if loop:
        disp = np.zeros(q.shape[1])
        if T > 1:
            disp[:2] = (q[-1, :2] - q[0, :2]) * T / (T - 1)       # root xy travelled per cycle
        c0, i0 = np.divmod(k, T)
        c1, i1 = np.divmod(k + 1, T)
        A = q[i0] + c0[:, None] * disp
        B = q[i1] + c1[:, None] * disp
        near = np.rint(x).astype(np.int64) % T
    else:
        i0 = np.clip(k, 0, T - 1)
        i1 = np.clip(k + 1, 0, T - 1)
        A, B = q[i0], q[i1]
        near = np.clip(np.rint(x).astype(np.int64), 0, T - 1)
    out = (1 - a)[:, None] * A + a[:, None] * B
    qa, qb = A[:, 3:7], B[:, 3:7]
    sign = np.where(np.einsum("ij,ij->i", qa, qb) < 0, -1.0, 1.0)[:, None]
    quat = (1 - a)[:, None] * qa + a[:, None] * sign * qb
    out[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return out, near


def _labels(labels: np.ndarray, x: np.ndarray, loop: bool) -> tuple[np.ndarray, int]:
    """Nearest-frame labels with every traversed segment kept (see the module docstring)."""
    T = labels.shape[0]
    run_start = np.r_[True, labels[1:] != labels[:-1]]
    run_id = np.cumsum(run_start) - 1                      # segment index of each input frame
    n_runs = int(run_id[-1]) + 1
    u = np.rint(x).astype(np.int64)
    if loop:
        c, i = np.divmod(u, T)
        uid = run_id[i] + c * n_runs                       # unwrapped segment numbers
        # a segment split by the wrap (first and last segment equal) is one segment
    else:
        i = np.clip(u, 0, T - 1)
        uid = run_id[i]
    own = uid.copy()
    dropped = 0
    gaps = np.flatnonzero(np.diff(own) > 1)
    # the loop below changes only frames next to a gap of more than one segment, and it starts at the
    # first one: none (a clip's one activity, the usual case) leaves every label as it is
    start = int(gaps[0]) if gaps.size else len(own)
    values, n_frames = np.unique(own, return_counts=True)
    counts: dict[int, int] = dict(zip(values.tolist(), n_frames.tolist()))
    for j in range(start, len(own) - 1):
        gap = int(own[j + 1] - own[j])
        if gap <= 1:
            continue
        missing = own[j] + 1
        if counts[int(own[j + 1])] > 1:
            counts[int(own[j + 1])] -= 1
            own[j + 1] = missing
        elif counts[int(own[j])] > 1:
            counts[int(own[j])] -= 1
            own[j] = missing
        else:
            dropped += gap - 1
            continue
        counts[int(missing)] = 1
        dropped += gap - 2
    # map (unwrapped) segment numbers back to labels
    first_frame = np.nonzero(run_start)[0]
    seg = own % n_runs if loop else own
    return labels[first_frame[seg]], dropped


# --------------------------------------------------------------------------- root geometry
def forward_xy(quat: np.ndarray) -> np.ndarray:
    """The horizontal facing direction (..., 2) of root quaternions (..., 4) (w, x, y, z): the local x axis in xy."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], axis=-1)


def _mean_frame(q: np.ndarray) -> tuple[np.ndarray, float]:
    """Mean pelvis xy and mean facing (yaw, rad) of a trajectory."""
    f = forward_xy(q[:, 3:7])
    n = np.linalg.norm(f, axis=1, keepdims=True)
    f = np.where(n > 1e-9, f / np.maximum(n, 1e-12), 0.0).mean(axis=0)
    yaw = math.atan2(float(f[1]), float(f[0])) if np.linalg.norm(f) > 1e-9 else 0.0
    return q[:, :2].mean(axis=0), yaw


def rigid(q: np.ndarray, centre: np.ndarray, theta: float, new_centre: np.ndarray) -> np.ndarray:
    """Rotate the root trajectory by theta about world z around ``centre`` and move ``centre`` to ``new_centre``."""
    out = q.copy()
    c, s = math.cos(theta), math.sin(theta)
    dx, dy = q[:, 0] - centre[0], q[:, 1] - centre[1]
    out[:, 0] = new_centre[0] + c * dx - s * dy
    out[:, 1] = new_centre[1] + s * dx + c * dy
    w1, z1 = math.cos(theta / 2), math.sin(theta / 2)     # (w1, 0, 0, z1) * q
    w, x, y, z = q[:, 3], q[:, 4], q[:, 5], q[:, 6]
    out[:, 3] = w1 * w - z1 * z
    out[:, 4] = w1 * x - z1 * y
    out[:, 5] = w1 * y + z1 * x
    out[:, 6] = w1 * z + z1 * w
    return out


def _body_for(shape: BodyShape, body: Body | None) -> Body:
    if body is not None and body.shape == shape:
        return body
    return shared_body(shape)


def mirror(motion: Motion, *, body: Body | None = None) -> Motion:
    """The left/right mirror image of a motion across the person's mean sagittal plane.

    The plane is vertical, through the mean pelvis position, along the mean
    facing; hinges are swapped left <-> right (`harsim.world.body.Body.mirror_qpos`).
    Applying it twice gives the motion back (to rounding).
    """
    b = _body_for(motion.shape, body)
    centre, yaw = _mean_frame(motion.qpos)
    q = rigid(motion.qpos, centre, -yaw, np.zeros(2))
    q = b.mirror_qpos(q)
    q = rigid(q, np.zeros(2), yaw, centre)
    meta = dict(motion.meta)
    meta["mirrored"] = not bool(meta.get("mirrored", False))
    return Motion(q, motion.fps, shape=motion.shape, labels=motion.labels.copy(), activity=motion.activity,
                  meta=meta)


def _feet(b: Body, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ankle positions (T, 2, 3) and the lowest point of each sole box (T, 2) per frame (MuJoCo kinematics).

    One ``mj_kinematics`` per frame: from compiled code where the C library is bound
    (`harsim.motion._physics_kernels.kinematics_rows`), else a Python loop into MjData views fetched once;
    the same numbers either way. The sole's lowest corner is then found for all frames at once.
    """
    m, d = b.model, b.data
    gids = np.array([m.geom(f"{side}_foot").id for side in "lr"], dtype=np.int64)
    sids = np.array([m.site(f"{side}_foot").id for side in "lr"], dtype=np.int64)
    T = q.shape[0]
    gpos, grot, spos = np.empty((T, 2, 3)), np.empty((T, 2, 9)), np.empty((T, 2, 3))
    kb = _pk.binding()
    if kb is not None:
        _pk.kinematics_rows(kb.mj_kinematics, m._address, d._address, d.qpos,
                            np.ascontiguousarray(q, dtype=np.float64), d.geom_xpos, d.geom_xmat, d.site_xpos, gids,
                            sids, gpos, grot, spos)
    else:
        qpos, xpos, xmat, sxpos = d.qpos, d.geom_xpos, d.geom_xmat, d.site_xpos
        for k in range(T):
            qpos[:] = q[k]
            mujoco.mj_kinematics(m, d)
            gpos[k] = xpos[gids]
            grot[k] = xmat[gids]
            spos[k] = sxpos[sids]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    low = np.empty((T, 2))
    for f, g in enumerate(gids):
        Rz = grot[:, f, 6:9]                                         # third row of each geom rotation
        corners = np.stack([Rz @ c for c in signs * m.geom_size[g]], axis=1)   # (T, 8) z of the corners
        low[:, f] = gpos[:, f, 2] + corners.min(axis=1)
    return spos, low


def _ground(b_in: Body, q_in: np.ndarray, b_out: Body, q: np.ndarray) -> None:
    """Keep the feet on the floor after joint edits / a new body (q modified in place).

    Per frame, with w = how much the person stands on the feet (1 when the
    pelvis is at >= 75 % of its standing height, 0 at <= 60 %: seated,
    lying): the root height moves by w x (the change of the lowest sole
    point), so a sole on the floor stays on it (scaled to the new body); and
    the root's horizontal step is w x the step that keeps the support foot
    (the lower one) moving as in ``q_in`` (stationary when planted) plus
    (1 - w) x the step of ``q_in``. Without edits both are the identity.
    """
    A_in, low_in = _feet(b_in, q_in)
    A_out, low_out = _feet(b_out, q)
    w = np.clip((q_in[:, 2] / b_in.qpos0[2] - 0.60) / 0.15, 0.0, 1.0)
    ratio = b_out.shape.scale / b_in.shape.scale
    q[:, 2] += w * (low_in.min(axis=1) * ratio - low_out.min(axis=1))
    support = np.argmin(low_in, axis=1)
    if q.shape[0] < 2:
        return
    rel_out = A_out[:, :, :2] - q[:, None, :2]
    k = np.arange(1, q.shape[0])
    f = support[1:]
    locked = (A_in[k, f, :2] - A_in[k - 1, f, :2]) - (rel_out[k, f] - rel_out[k - 1, f])
    authored = q_in[1:, :2] - q_in[:-1, :2]
    # xy[k] = (xy[k - 1] + w[k] locked[k]) + (1 - w[k]) authored[k], summed in that order:
    # one running sum over xy[0], then the two terms of every frame interleaved
    terms = np.empty((2 * q.shape[0] - 1, 2))
    terms[0] = q[0, :2]
    terms[1::2] = w[1:, None] * locked
    terms[2::2] = (1.0 - w[1:, None]) * authored
    q[:, :2] = np.cumsum(terms, axis=0)[::2]


# --------------------------------------------------------------------------- apply
def apply(motion: Motion, p: Perturbation, *, body: Body | None = None, loop: bool | None = None,
          n_frames: int | None = None, reshape: bool = True, place: bool = True,
          camera_xy=(0.0, 0.0), camera_yaw: float = 0.0) -> Motion:
    """The perturbed motion (see the module docstring for the steps and conventions).

    Parameters
    ----------
    motion : Motion
    p : Perturbation
    body : Body, optional
        A `Body` of the output shape (saves building one).
    loop : bool, optional
        Treat the clip as one seamless cycle (rotate by the start phase) or
        not (cut). Default: from ``motion.meta`` ("loop"/"looping") when the
        clip closes seamlessly.
    n_frames : int, optional
        Output length for a looping clip (it keeps cycling).
    reshape : bool
        Carry the motion over to `body_shape` (else keep ``motion.shape``).
    place : bool
        Place the person in front of the camera (else keep the root where it is).
    camera_xy, camera_yaw : the nominal camera (see `camera_pose`).

    Returns
    -------
    Motion with the same fps and activity; labels follow the time map; the
    meta gains "perturbation" (`Perturbation.to_dict`) and "perturb_stats".
    """
    if not isinstance(motion, Motion):
        raise TypeError(f"apply: motion must be a harsim.motion.trajectory.Motion, got {type(motion).__name__}")
    if not isinstance(p, Perturbation):
        raise TypeError(f"apply: p must be a Perturbation, got {type(p).__name__}")
    shape_out = body_shape(p) if reshape else motion.shape
    if body is not None and body.shape != shape_out:
        raise ValueError(f"apply: body is for {body.shape}, the output shape is {shape_out}")
    b_in = _body_for(motion.shape, body)
    b_out = _body_for(shape_out, body if body is not None else (b_in if shape_out == motion.shape else None))
    if motion.qpos.shape[1] != b_in.nq:
        raise ValueError(f"apply: motion.qpos has {motion.qpos.shape[1]} columns, the humanoid nq={b_in.nq}")
    fps = motion.fps
    is_loop = _loops(motion, loop)

    # 1. time
    x = time_map(p, len(motion), fps, loop=is_loop, n_frames=n_frames)
    q, _ = _resample(motion.qpos, x, is_loop)
    labels, dropped = _labels(np.asarray(motion.labels, dtype=object), x, is_loop)
    q_time = q.copy()

    # 2. joint space
    adr = b_in.joint_qpos_adr
    h = q[:, adr]
    if p.amplitude != 1.0:
        mean = motion.qpos[:, adr].mean(axis=0)
        h = mean + p.amplitude * (h - mean)
    if p.posture:
        h = h + posture_offsets(p.posture, b_in.joint_names)
    if p.style_noise_deg > 0:
        mask = np.array([name.startswith(STYLE_JOINTS) for name in b_in.joint_names], dtype=float)
        h = h + _style_noise(p, len(b_in.joint_names), len(q), fps) * mask
    q[:, adr] = np.clip(h, b_in.joint_ranges[:, 0], b_in.joint_ranges[:, 1])
    edited = p.amplitude != 1.0 or p.style_noise_deg > 0 or bool(p.posture)

    # 3. body and floor
    if edited or shape_out != motion.shape:
        _ground(b_in, q_time, b_out, q)

    out = Motion(q, fps, shape=shape_out, labels=labels, activity=motion.activity, meta=dict(motion.meta))
    # 4. mirror
    if p.mirror:
        out = mirror(out, body=b_out)
    # 5. placement
    if place:
        out.qpos = _place(out.qpos, p, camera_xy, camera_yaw)
    meta = dict(motion.meta)
    meta["perturbation"] = p.to_dict()
    meta["perturb_stats"] = {"loop": is_loop, "frames_in": len(motion), "frames_out": len(out),
                             "label_segments_dropped": int(dropped), "reshaped": shape_out != motion.shape,
                             "placed": bool(place)}
    if p.mirror:
        meta["mirrored"] = not bool(motion.meta.get("mirrored", False))
    return Motion(out.qpos, fps, shape=shape_out, labels=out.labels, activity=motion.activity, meta=meta)


def posture_offsets(posture: Mapping[str, float], hinges: Sequence[str]) -> np.ndarray:
    """(len(hinges),) radians: the ``posture`` offsets (hinge name -> degrees) in ``hinges`` order, 0 elsewhere;
    a name that is not one of ``hinges`` is a ValueError naming it."""
    unknown = sorted(set(posture) - set(hinges))
    if unknown:
        raise ValueError(f"posture: unknown hinge(s) {unknown}; the humanoid's: {', '.join(hinges)}")
    return np.array([math.radians(posture.get(name, 0.0)) for name in hinges])


def _style_noise(p: Perturbation, n_hinges: int, T: int, fps: float) -> np.ndarray:
    """(T, n_hinges) radians: per hinge a constant plus STYLE_SINES sines, each of variance sd^2 / (K + 1)."""
    g = np.random.default_rng(p.style_seed)
    K = STYLE_SINES
    const = g.standard_normal(n_hinges)
    amp = g.standard_normal((n_hinges, K)) * math.sqrt(2.0)
    freq = g.uniform(*STYLE_BAND_HZ, (n_hinges, K))
    phase = g.uniform(0.0, 2 * math.pi, (n_hinges, K))
    t = np.arange(T) / fps
    s = np.sin(2 * math.pi * freq[None] * t[:, None, None] + phase[None])        # (T, n, K)
    noise = const[None] + np.einsum("tnk,nk->tn", s, amp)
    return math.radians(p.style_noise_deg) * noise / math.sqrt(K + 1)


def _place(q: np.ndarray, p: Perturbation, camera_xy, camera_yaw: float) -> np.ndarray:
    cam = np.asarray(camera_xy, dtype=float)
    axis = np.array([math.cos(camera_yaw), math.sin(camera_yaw)])
    left = np.array([-axis[1], axis[0]])
    target = cam + p.distance_m * axis + p.lateral_m * left
    to_cam = cam - target
    facing = math.atan2(to_cam[1], to_cam[0]) + math.radians(p.heading_deg)
    centre, yaw = _mean_frame(q)
    return rigid(q, centre, facing - yaw, target)


# --------------------------------------------------------------------------- camera, pushes
def camera_pose(p: Perturbation, *, camera_xy=(0.0, 0.0), camera_yaw: float = 0.0, look_at=None, **kwargs):
    """The drawn `harsim.world.camera.CameraPose` (convention in the module docstring).

    ``look_at`` (a world point, e.g. the person's mean torso position) aims
    the optical axis exactly at it from the same position, replacing the
    drawn tilt. ``kwargs`` go to `CameraPose` (fovy, width, height, near, far).
    """
    cam = np.asarray(camera_xy, dtype=float)
    axis = np.array([math.cos(camera_yaw), math.sin(camera_yaw)])
    xy = cam + p.camera_shift_m * axis
    if look_at is not None:
        return CameraPose.look_at((float(xy[0]), float(xy[1]), float(p.camera_height_m)),
                                  np.asarray(look_at, dtype=float), **kwargs)
    return CameraPose(position=(float(xy[0]), float(xy[1]), float(p.camera_height_m)), yaw=float(camera_yaw),
                      pitch=-math.radians(p.camera_tilt_deg), roll=0.0, **kwargs)


def pushes_for(p: Perturbation, motion: Motion) -> tuple:
    """The drawn pushes as `harsim.motion.physics.Push` for ``motion`` (the perturbed clip).

    Time = ``t_frac`` x the clip's duration; the world direction turns
    ``direction_deg`` from the pelvis' facing at that frame.
    """
    out = []
    for s in p.pushes:
        t = s.t_frac * motion.duration
        k = min(int(round(t * motion.fps)), len(motion) - 1)
        f = forward_xy(motion.qpos[k, 3:7])
        ang = math.atan2(float(f[1]), float(f[0])) + math.radians(s.direction_deg)
        force = (s.force_n * math.cos(ang), s.force_n * math.sin(ang), 0.0)
        out.append(Push(t=t, body=s.body, force_n=force, duration_s=s.duration_s))
    return tuple(out)
