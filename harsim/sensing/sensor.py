"""A Kinect v1 / OpenNI skeleton sensor: camera pose, noise model, occlusion.

Frames
------
MuJoCo's world is z-up. The sensor frame is OpenNI's "real world" frame, the
frame of every `recognizer.skeleton.Sequence`: metres, y up, z along the optical
axis away from the camera, x = y cross z. That frame is right-handed, so x
points to the camera's *left* when you stand behind it, which is "right" in
OpenNI's default mirrored depth map. CAD-60 confirms it: a subject facing the
camera has L_SHOULDER at smaller x than R_SHOULDER, and (L - R) x (NECK - TORSO)
points along -z, toward the camera, as the subject's forward direction must in
a right-handed frame. The conversion from world to sensor lives here, in
`CameraPose`, and nowhere else.

Effects, in the order `KinectSensor.observe` applies them
---------------------------------------------------------
0. resampling: the sensor samples the world at ``config.fps`` (30 Hz); input at
   another rate is sampled and held (frame ``floor(k * fps_in / fps_out)``).
1. NiTE skeleton geometry (``nite_skeleton``, off by default): the joints are
   placed as NiTE 1 places them (`nite_geometry`), not at the humanoid's
   anatomical joint centres; then the camera transform: world -> sensor frame
   (`CameraPose.world_to_sensor`).
2. visibility: joints outside the field of view or the depth range are not
   tracked (confidence 0).
3. occlusion: joints flagged in ``occluded`` (see `ray_occlusion`) that are in
   view become inferred (confidence 0.5).
4. per-subject bias: a constant offset per joint for the sequence.
5. depth-dependent, temporally correlated noise: AR(1) per joint and axis with
   the marginal sd of Nguyen et al. (2012), times ``inferred_noise_factor`` for
   inferred and untracked joints.
6. outliers: inferred / untracked joints jump by a large offset with
   probability ``outlier_prob`` per frame.
   With ``nite_skeleton``, the thighs and the head are then put back at their
   lengths along their noisy directions (`keep_lengths`), as NiTE keeps them.
   Then untracked joints are handled: ``untracked="hold"`` repeats the last
   reported position (the leading frames before any report keep the noisy
   estimate of steps 4-6: finite, but not to be trusted); ``"estimate"`` keeps
   reporting the noisy estimate, as NiTE 1 did in CAD-60.
7. latency: output frame t carries the measurement of true frame t - k (the
   first k frames repeat frame 0). Labels are *not* shifted.
8. Holt smoothing (the SDK's TransformSmoothParameters filter), off by default.
   It runs before the drops because the SDK filters every frame the tracker
   produces; a drop happens downstream (USB, the application), so a dropped
   frame is an exact copy of the previous *output* frame.
9. dropped frames: a dropped frame repeats the previous output frame
   (positions and confidence), randomly (``p_drop``, bursts ``drop_burst``)
   and at the explicit frames ``drop``. The output keeps one frame per input
   frame: nothing is lost, a repeat stands in for the missing one, and each
   output frame keeps the label of its true time.
10. quantisation to ``quantum`` (1 mm).

``noise`` scales every position error (bias, depth noise, outliers); it does
not change probabilities, visibility or timing, which have their own
switches. ``KinectConfig.perfect()`` turns everything off.

Parameter sources
-----------------
- Axial noise: Nguyen, Izadi, Lovell, "Modeling Kinect Sensor Noise for Improved
  3D Reconstruction and Tracking", 3DIMPVT 2012: sigma_z(z) = 0.0012 +
  0.0019 (z - 0.4)^2 m (for surfaces at 10-60 degrees to the camera).
- Lateral noise, same paper: sigma_L = 0.8 px (+ a term in the surface angle,
  ~0 for surfaces facing the camera, ignored here), sigma_L[m] = sigma_L[px] z / f,
  f the focal length in pixels (the paper's is ~585 px; ours comes from the
  camera: 609 px for fovy = 43 deg at 480 rows).
- Range 0.8-4.0 m: Kinect for Windows v1 default-mode depth/skeleton range
  (Microsoft). Field of view 57 x 43 deg (Microsoft's nominal figures); MuJoCo
  cameras have square pixels, so fovy = 43 deg at 640x480 gives 55.4 deg
  horizontally.
- Temporal correlation rho = 0.8 at 30 Hz: skeleton jitter is not white (the
  tracker fits a body model over a few frames); 0.7-0.9 is the plausible range.
- Per-subject bias sd = 1.5 cm per axis: OpenNI/NiTE joint centres sit a few
  centimetres off the anatomical joint centres, consistently for one person
  (e.g. Obdrzalek et al., EMBC 2012, against motion capture).
- Inferred joints: confidence 0.5 (OpenNI/NiTE), error x3, 2 % outliers of
  10 cm sd per axis: inferred joints are extrapolated and jump when NiTE
  guesses wrong. These three are assumptions, not measurements.
- NiTE skeleton geometry, measured on CAD-60 subjects 1-2 (every frame of
  data1 and data2, 30 sequences, 33,212 frames; the tuning subjects): NiTE
  tracks the trunk as one rigid body. The neck is the shoulders' midpoint
  (within 0.1 mm), the torso the midpoint of neck and hip centre (fraction
  0.500, p5-p95 0.494-0.506), the hips sit at a fixed place in the trunk frame
  (sd 3-5 mm) and the hip line is parallel to the shoulder line (median 1.0
  deg). The humanoid's trunk bends and twists instead (neck 3 cm off the
  shoulder midpoint, hips sd 4-8 cm, hip line 12 deg off). Its bones are also
  shorter than the humanoid's at the recipes' 1.55-1.95 m (median lengths,
  CAD-60 / humanoid): torso half 0.199 / 0.251 m, shoulder half-width 0.143 /
  0.171, hip half-width 0.092 / 0.095, upper arm 0.242 / 0.295, forearm
  0.261 / 0.329, thigh 0.397 / 0.434, shin 0.356 / 0.439; head-neck 0.202 /
  0.204 (unchanged). The ``nite_*_scale`` defaults are these ratios.
- Latency: 2 frames (67 ms). Published end-to-end skeleton latencies of the
  Kinect v1 are of the order of 100 ms or more including display; two frames
  is the part assigned to sensing and tracking. An assumption.
- Drops: 1 % by default, an assumption. Note that CAD-60 itself shows no exact
  duplicate frame and no gap in its frame counter in 68,868 frames; set
  ``p_drop=0`` for CAD-60-like streams.
- Holt filter defaults: the Kinect SDK 1.x defaults of TransformSmoothParameters
  (smoothing 0.5, correction 0.5, prediction 0.5, jitter radius 0.05 m, maximum
  deviation radius 0.04 m). CAD-60 was recorded with OpenNI/NiTE, not the SDK,
  so the filter is off by default.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from recognizer.skeleton import J as _J, N_JOINTS, Sequence

from harsim.sensing import _sensor_kernels as _k
from harsim.world.camera import CameraPose
from harsim.checks import check_real, fail, from_mapping

TRACKED = 1.0
INFERRED = 0.5
NOT_TRACKED = 0.0

__all__ = [
    "KinectConfig", "KinectSensor", "keep_lengths", "nite_geometry", "nite_rigid_lengths",
    "TRACKED", "INFERRED", "NOT_TRACKED",
]


# --------------------------------------------------------------------------- config

@dataclass(frozen=True)
class KinectConfig:
    """Every effect of the Kinect model, each switchable (see the module docstring for sources).

    Position errors are scaled by ``noise`` (0 = exact positions).

    Parameters
    ----------
    noise : global scale of every position error (bias, depth noise, outliers); >= 0.
    depth_noise : axial + lateral noise growing with depth (Nguyen et al. 2012).
    axial_a, axial_b, axial_z0 : sigma_z(z) = axial_a + axial_b (z - axial_z0)^2, metres.
    lateral_px : lateral sd in pixels; sigma_L(z) = lateral_px * z / f metres.
    jitter_rho : lag-1 correlation (at ``fps``) of the AR(1) noise per joint and
        axis, in [0, 1); 0 = white. The marginal sd stays sigma(z).
    bias, bias_sd : per-subject constant offset per joint and axis (sd, m).
    occlusion : joints in the ``occluded`` mask become inferred (confidence 0.5).
    own_limbs : the occlusion mask (`harsim.datasets.synth.observe`) never lets a joint be hidden
        by the limb it sits on (`harsim.sensing.occlusion.BodyOcclusion.own_limbs`: a bent knee
        by its shin, the head bent forward by itself); off by default (SIM_VERSION 2).
    inferred_noise_factor : noise sd multiplier for inferred and untracked joints.
    outlier_prob, outlier_sd : per-frame probability of a jump of an inferred or
        untracked joint, and the jump's sd per axis (m).
    nite_skeleton : place the joints as NiTE does (`nite_geometry`: a rigid trunk, NiTE's bone
        lengths); off by default (the humanoid's anatomical joint centres).
    nite_torso_scale, nite_shoulder_scale, nite_hip_scale, nite_upper_arm_scale,
    nite_forearm_scale, nite_thigh_scale, nite_shin_scale : NiTE's lengths as shares of the
        humanoid's (trunk half-length, shoulder and hip half-widths, the four limb bones).
    fov_range : joints outside the field of view or the depth range get confidence 0.
    untracked : "estimate" (default: report the noisy estimate, as NiTE 1 did in
        CAD-60, whose recognizer keeps such joints) or "hold" (repeat the last
        reported position).
    drops, p_drop, drop_burst : a dropped frame repeats the previous output frame;
        P(drop | previous delivered) = p_drop, P(drop | previous dropped) = drop_burst.
    latency_frames : measurement delay in frames relative to the labels.
    quantize, quantum : rounding of the output positions (m).
    holt_filter, holt_smoothing, holt_correction, holt_prediction,
    holt_jitter_radius, holt_max_deviation_radius : the Kinect SDK's
        TransformSmoothParameters (Holt double-exponential filter); off by default.
    fps : output frame rate (Hz).
    """

    noise: float = 1.0
    depth_noise: bool = True
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    axial_z0: float = 0.4
    lateral_px: float = 0.8
    jitter_rho: float = 0.8
    bias: bool = True
    bias_sd: float = 0.015
    occlusion: bool = True
    own_limbs: bool = False
    inferred_noise_factor: float = 3.0
    outlier_prob: float = 0.02
    outlier_sd: float = 0.10
    nite_skeleton: bool = False
    nite_torso_scale: float = 0.80
    nite_shoulder_scale: float = 0.84
    nite_hip_scale: float = 0.97
    nite_upper_arm_scale: float = 0.82
    nite_forearm_scale: float = 0.79
    nite_thigh_scale: float = 0.91
    nite_shin_scale: float = 0.81
    fov_range: bool = True
    untracked: str = "estimate"
    drops: bool = True
    p_drop: float = 0.01
    drop_burst: float = 0.0
    latency_frames: int = 2
    quantize: bool = True
    quantum: float = 0.001
    holt_filter: bool = False
    holt_smoothing: float = 0.5
    holt_correction: float = 0.5
    holt_prediction: float = 0.5
    holt_jitter_radius: float = 0.05
    holt_max_deviation_radius: float = 0.04
    fps: float = 30.0

    _SWITCHES = ("depth_noise", "bias", "occlusion", "own_limbs", "nite_skeleton", "fov_range", "drops", "quantize",
                 "holt_filter")
    _NITE_SCALES = ("nite_torso_scale", "nite_shoulder_scale", "nite_hip_scale", "nite_upper_arm_scale",
                    "nite_forearm_scale", "nite_thigh_scale", "nite_shin_scale")

    def __post_init__(self) -> None:
        c = "KinectConfig"
        for key in self._SWITCHES:
            if not isinstance(getattr(self, key), (bool, np.bool_)):
                fail(c, key, "True or False", getattr(self, key))
            object.__setattr__(self, key, bool(getattr(self, key)))
        ranges = {
            "noise": dict(lo=0.0),
            "axial_a": dict(lo=0.0),
            "axial_b": dict(lo=0.0),
            "axial_z0": dict(),
            "lateral_px": dict(lo=0.0),
            "jitter_rho": dict(lo=0.0, hi=1.0, hi_open=True),
            "bias_sd": dict(lo=0.0),
            "inferred_noise_factor": dict(lo=0.0),
            "outlier_prob": dict(lo=0.0, hi=1.0),
            "outlier_sd": dict(lo=0.0),
            "p_drop": dict(lo=0.0, hi=1.0, hi_open=True),
            "drop_burst": dict(lo=0.0, hi=1.0, hi_open=True),
            "quantum": dict(lo=0.0, lo_open=True),
            "holt_smoothing": dict(lo=0.0, hi=1.0, hi_open=True),
            "holt_correction": dict(lo=0.0, hi=1.0),
            "holt_prediction": dict(lo=0.0),
            "holt_jitter_radius": dict(lo=0.0),
            "holt_max_deviation_radius": dict(lo=0.0),
            "fps": dict(lo=0.0, lo_open=True),
            **{key: dict(lo=0.0, lo_open=True, hi=2.0) for key in self._NITE_SCALES},
        }
        for key, kw in ranges.items():
            object.__setattr__(self, key, check_real(c, key, getattr(self, key), **kw))
        k = self.latency_frames
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            fail(c, "latency_frames", "an integer >= 0", k)
        object.__setattr__(self, "latency_frames", int(k))
        if self.untracked not in ("hold", "estimate"):
            fail(c, "untracked", "'hold' or 'estimate'", self.untracked)

    @classmethod
    def perfect(cls, **overrides) -> "KinectConfig":
        """Every effect off and noise 0: the sensor reports the true sensor-frame joints."""
        off = dict(noise=0.0, depth_noise=False, bias=False, occlusion=False, fov_range=False,
                   drops=False, latency_frames=0, quantize=False, holt_filter=False)
        off.update(overrides)
        return cls(**off)

    def axial_sigma(self, z) -> np.ndarray:
        """Axial (depth) noise sd in metres at depth z (m), before the ``noise`` factor."""
        z = np.asarray(z, dtype=float)
        return self.axial_a + self.axial_b * (z - self.axial_z0) ** 2

    def lateral_sigma(self, z, focal_px: float) -> np.ndarray:
        """Lateral noise sd in metres at depth z (m) for a focal length in pixels."""
        return self.lateral_px * np.abs(np.asarray(z, dtype=float)) / focal_px

    def effects(self) -> dict[str, bool]:
        """Which effects are on (position errors need noise > 0)."""
        err = self.noise > 0
        return {
            "depth_noise": self.depth_noise and err,
            "correlated_jitter": self.depth_noise and err and self.jitter_rho > 0,
            "bias": self.bias and err and self.bias_sd > 0,
            "occlusion": self.occlusion,
            "nite_skeleton": self.nite_skeleton,
            "outliers": self.occlusion and err and self.outlier_prob > 0 and self.outlier_sd > 0,
            "fov_range": self.fov_range,
            "drops": self.drops,
            "latency": self.latency_frames > 0,
            "holt_filter": self.holt_filter,
            "quantize": self.quantize,
        }

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "KinectConfig":
        """From a mapping (e.g. a TOML table); an unknown key is an error that names it."""
        return from_mapping(cls, data)


# --------------------------------------------------------------------------- NiTE geometry

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


#: (parent, child, scale field) of the limb bones, parents first.
_LIMBS = tuple((f"{s}_{a}", f"{s}_{b}", f"nite_{k}_scale") for s in "LR" for a, b, k in (
    ("SHOULDER", "ELBOW", "upper_arm"), ("ELBOW", "HAND", "forearm"), ("HIP", "KNEE", "thigh"),
    ("KNEE", "FOOT", "shin")))


def nite_geometry(joints: np.ndarray, config: "KinectConfig") -> np.ndarray:
    """The joints (T, 15, 3) of one person as NiTE 1 places them (see the module docstring).

    The trunk is one rigid body: its centre is the midpoint of the shoulder midpoint and the hip
    centre, its up axis points from the hip centre to the shoulder midpoint, its side axis is the
    mean of the shoulder and hip lines made orthogonal to it; the neck and the shoulders lie on the
    top edge, the hips on the bottom edge, at the person's median half-length and half-widths over
    the sequence times the ``nite_*_scale`` shares. The head keeps its offset from the neck; each
    limb bone keeps its direction and is scaled, parents first. A function of each frame and of
    the sequence's medians only, so a rigid motion of the input moves the output the same way.
    """
    X = np.asarray(joints, dtype=float)
    c = config
    ls, rs, lh, rh = (X[:, _J[k]] for k in ("L_SHOULDER", "R_SHOULDER", "L_HIP", "R_HIP"))
    top, bottom = (ls + rs) / 2, (lh + rh) / 2
    up = _unit(top - bottom)
    side = (rs - ls) + (rh - lh)
    side = _unit(side - (side * up).sum(axis=1, keepdims=True) * up)
    half = float(np.median(np.linalg.norm(top - bottom, axis=1))) / 2 * c.nite_torso_scale
    sw = float(np.median(np.linalg.norm(rs - ls, axis=1))) / 2 * c.nite_shoulder_scale
    hw = float(np.median(np.linalg.norm(rh - lh, axis=1))) / 2 * c.nite_hip_scale
    centre = (top + bottom) / 2
    neck = centre + half * up
    out = np.empty_like(X)
    out[:, _J["TORSO"]] = centre
    out[:, _J["NECK"]] = neck
    out[:, _J["L_SHOULDER"]] = neck - sw * side
    out[:, _J["R_SHOULDER"]] = neck + sw * side
    out[:, _J["L_HIP"]] = centre - half * up - hw * side
    out[:, _J["R_HIP"]] = centre - half * up + hw * side
    out[:, _J["HEAD"]] = neck + (X[:, _J["HEAD"]] - X[:, _J["NECK"]])
    for parent, child, scale in _LIMBS:
        p, q = _J[parent], _J[child]
        out[:, q] = out[:, p] + getattr(c, scale) * (X[:, q] - X[:, p])
    return out


#: (parent, child, carried) bones whose length NiTE keeps: the child is put back at the bone's length
#: along its noisy direction, and the carried joint moves with it.
_RIGID_BONES = tuple((_J[a], _J[b], None if c is None else _J[c]) for a, b, c in (
    ("L_HIP", "L_KNEE", "L_FOOT"), ("R_HIP", "R_KNEE", "R_FOOT"), ("NECK", "HEAD", None)))


def nite_rigid_lengths(joints: np.ndarray) -> np.ndarray:
    """The median lengths of the bones NiTE keeps (thighs, neck-head) over a sequence (T, 15, 3)."""
    return np.array([np.median(np.linalg.norm(joints[:, b] - joints[:, a], axis=1)) for a, b, _ in _RIGID_BONES])


def keep_lengths(M: np.ndarray, lengths: np.ndarray) -> None:
    """Put the thighs and the head back at NiTE's lengths (in place, after the position errors).

    In CAD-60 subjects 1-2 (every frame of data1-2) NiTE's thigh keeps its length to a median
    coefficient of variation of 0.001 and the neck-head to 0.010, while independent errors of
    hip, knee and head give the Kinect model 0.015 and 0.039; the arms vary in NiTE as well
    (upper arm 0.094, forearm 0.048), so they keep their errors.
    """
    for (a, b, carried), length in zip(_RIGID_BONES, lengths):
        v = M[:, b] - M[:, a]
        new = M[:, a] + _unit(v) * length
        if carried is not None:
            M[:, carried] += new - M[:, b]
        M[:, b] = new


# --------------------------------------------------------------------------- sensor

def _spawn(rng: np.random.Generator, n: int) -> list[np.random.Generator]:
    """Independent child generators, one per effect (common random numbers across configs)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    ss = np.random.SeedSequence([int(v) for v in rng.integers(0, 2**63, size=2)])
    return [np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(n)]


class KinectSensor:
    """A Kinect v1 skeleton tracker looking at the world through `CameraPose`.

    Parameters
    ----------
    config : KinectConfig, default=KinectConfig()
    camera : CameraPose, default=CameraPose()

    Examples
    --------
    >>> import numpy as np
    >>> cam = CameraPose.look_at((0.0, -2.5, 1.0), (0.0, 0.0, 1.0))
    >>> world = np.tile([0.0, 0.0, 1.0], (90, 15, 1))  # 3 s of 15 joints 2.5 m in front
    >>> seq = KinectSensor(KinectConfig(), cam).observe(world, np.random.default_rng(0),
    ...                                                 labels=["still"] * 90)
    >>> seq.positions.shape, seq.fps, seq.activity
    ((90, 15, 3), 30.0, 'still')
    >>> round(float(seq.positions[..., 2].mean()), 1), float(seq.confidence.min())
    (2.5, 1.0)
    """

    def __init__(self, config: KinectConfig | None = None, camera: CameraPose | None = None) -> None:
        self.config = KinectConfig() if config is None else config
        self.camera = CameraPose() if camera is None else camera
        if not isinstance(self.config, KinectConfig):
            raise TypeError("config must be a KinectConfig")
        if not isinstance(self.camera, CameraPose):
            raise TypeError("camera must be a CameraPose")

    def __repr__(self) -> str:
        return f"KinectSensor({self.config!r}, {self.camera!r})"

    def draw_bias(self, rng: np.random.Generator) -> np.ndarray:
        """One subject's joint bias (15, 3) in metres (sd ``noise * bias_sd``), to reuse across sequences."""
        c = self.config
        return rng.standard_normal((N_JOINTS, 3)) * (c.noise * c.bias_sd)

    def observe(self, world_joints: np.ndarray, rng: np.random.Generator, *, labels=None,
                occluded: np.ndarray | None = None, fps: float = 30.0, meta: Mapping[str, Any] | None = None,
                bias: np.ndarray | None = None, drop: np.ndarray | None = None) -> Sequence:
        """Observe world joint positions (T, 15, 3) and return the Kinect's `Sequence`.

        Parameters
        ----------
        world_joints : (T, 15, 3) world positions (m), joints in `recognizer.skeleton.JOINTS` order.
        rng : the only source of randomness; the same generator state gives the same output.
        labels : (T,) per-frame labels of the true time (kept for every output frame).
        occluded : (T, 15) bool, joints hidden from the camera (e.g. `ray_occlusion`).
        fps : rate of ``world_joints``; resampled (sample and hold) to ``config.fps``.
        meta : copied into the output's meta, with a "sensor" entry added.
        bias : (15, 3) metres, replaces the random per-subject bias (see `draw_bias`);
            applied when ``config.bias`` is on.
        drop : (T_out,) bool, frames to drop (repeat) in addition to the random drops;
            frame 0 is never dropped (nothing precedes it).

        Returns
        -------
        Sequence
            T_out = T frames at ``config.fps`` (fewer or more when ``fps`` differs),
            positions in the sensor frame, confidence 1 / 0.5 / 0, ``labels`` of the
            true time, and ``meta["sensor"]``: the effects on, the config, the
            camera, and counts of dropped, inferred, untracked and outlier samples.

        Each effect draws from its own child generator spawned from ``rng``, so
        switching one effect on or off leaves the draws of the others unchanged.
        """
        c = self.config
        cam = self.camera
        X = np.asarray(world_joints, dtype=float)
        if X.ndim != 3 or X.shape[1:] != (N_JOINTS, 3) or X.shape[0] == 0:
            raise ValueError(f"world_joints must have shape (T, {N_JOINTS}, 3) with T >= 1, got {X.shape}")
        if not np.isfinite(X).all():
            raise ValueError("world_joints must be finite")
        T_in = X.shape[0]
        lab = None if labels is None else np.asarray(labels, dtype=object)
        if lab is not None and lab.shape != (T_in,):
            raise ValueError(f"labels must have shape ({T_in},), got {lab.shape}")
        occ = None
        if occluded is not None:
            occ = np.asarray(occluded)
            if occ.shape != (T_in, N_JOINTS):
                raise ValueError(f"occluded must have shape ({T_in}, {N_JOINTS}), got {occ.shape}")
            occ = occ.astype(bool)
        fps = check_real("observe", "fps", fps, lo=0.0, lo_open=True)

        # 0. sample the world at the sensor's rate
        if abs(fps - c.fps) > 1e-9 * c.fps:
            n_out = int(math.floor((T_in - 1) * c.fps / fps + 1e-9)) + 1
            src = np.minimum(np.floor(np.arange(n_out) * (fps / c.fps) + 1e-9).astype(np.int64), T_in - 1)
            X = X[src]
            lab = None if lab is None else lab[src]
            occ = None if occ is None else occ[src]
        T = X.shape[0]

        g_bias, g_noise, g_out, g_drop = _spawn(rng, 4)

        # 1. NiTE's skeleton geometry, then the camera transform
        if c.nite_skeleton:
            X = nite_geometry(X, c)
        P = cam.world_to_sensor(X)

        # 2-3. visibility and occlusion -> confidence
        visible = cam.in_view(P) if c.fov_range else np.ones((T, N_JOINTS), dtype=bool)
        inferred = visible & occ if (c.occlusion and occ is not None) else np.zeros((T, N_JOINTS), dtype=bool)
        conf = np.where(visible, np.where(inferred, INFERRED, TRACKED), NOT_TRACKED)
        degraded = inferred | ~visible  # joints whose position is a guess

        # 4-5. per-subject bias and depth-dependent, temporally correlated noise (one pass)
        lengths = nite_rigid_lengths(P) if c.nite_skeleton else None  # before any error
        M = P  # a fresh array from world_to_sensor; P is not needed afterwards
        b_used = None
        if c.bias:
            if bias is not None:
                b_used = np.asarray(bias, dtype=float)
                if b_used.shape != (N_JOINTS, 3) or not np.isfinite(b_used).all():
                    raise ValueError(f"bias must be a finite ({N_JOINTS}, 3) array, got shape {b_used.shape}")
            elif c.noise > 0 and c.bias_sd > 0:
                b_used = self.draw_bias(g_bias)
        noisy = c.depth_noise and c.noise > 0
        if noisy:
            e = g_noise.standard_normal((T, N_JOINTS * 3))
            if c.jitter_rho > 0:
                _k.ar1_inplace(e, c.jitter_rho)
            _k.perturb_inplace(M, np.zeros((N_JOINTS, 3)) if b_used is None else b_used, e, degraded,
                               c.axial_a, c.axial_b, c.axial_z0, c.lateral_px / cam.focal,
                               c.noise, c.noise * c.inferred_noise_factor)
        elif b_used is not None:
            M += b_used

        # 6. outliers of inferred / untracked joints
        n_outliers = 0
        if c.occlusion and c.noise > 0 and c.outlier_prob > 0 and c.outlier_sd > 0:
            jump = (g_out.random((T, N_JOINTS)) < c.outlier_prob) & degraded
            n_outliers = int(jump.sum())
            if n_outliers:
                M[jump] += g_out.standard_normal((n_outliers, 3)) * (c.noise * c.outlier_sd)

        #    NiTE keeps its thighs' and head's lengths through every error
        if lengths is not None:
            keep_lengths(M, lengths)

        #    untracked joints: hold the last reported position
        untracked = ~visible
        if c.untracked == "hold" and untracked.any():
            t_idx = np.arange(T)[:, None]
            src = np.where(untracked, -1, t_idx)
            np.maximum.accumulate(src, axis=0, out=src)
            src = np.where(src < 0, t_idx, src)
            M = M[src, np.arange(N_JOINTS)[None, :]]

        # 7. latency
        k = c.latency_frames
        if k > 0:
            idx = np.maximum(np.arange(T) - k, 0)
            M = M[idx]
            conf = conf[idx]

        # 8. Holt smoothing (SDK TransformSmoothParameters)
        if c.holt_filter:
            M = _k.holt_filter(np.ascontiguousarray(M), conf > 0, conf == INFERRED, c.holt_smoothing,
                               c.holt_correction, c.holt_prediction, c.holt_jitter_radius,
                               c.holt_max_deviation_radius)

        # 9. dropped frames repeat the previous output frame
        dropped = np.zeros(T, dtype=bool)
        if c.drops and (c.p_drop > 0):
            dropped |= _k.markov_drops(g_drop.random(T), c.p_drop, c.drop_burst)
        if drop is not None:
            dm = np.asarray(drop, dtype=bool)
            if dm.shape != (T,):
                raise ValueError(f"drop must have shape ({T},) (output frames), got {dm.shape}")
            dropped |= dm
        dropped[0] = False
        n_dropped = int(dropped.sum())
        if n_dropped:
            src = np.where(dropped, 0, np.arange(T))
            np.maximum.accumulate(src, out=src)
            M = M[src]
            conf = conf[src]

        # 10. quantisation
        if c.quantize:
            M = M / c.quantum
            np.rint(M, out=M)
            M *= c.quantum

        out_meta = dict(meta or {})
        out_meta["sensor"] = {
            "model": "kinect_v1",
            "effects": {**c.effects(), "occlusion": c.occlusion and occ is not None,
                        "resampled": T != T_in or abs(fps - c.fps) > 1e-9 * c.fps},
            "config": c.to_dict(),
            "camera": cam.to_dict(),
            "input_fps": fps,
            "input_frames": T_in,
            "n_dropped": n_dropped,
            "n_inferred": int((conf == INFERRED).sum()),
            "n_untracked": int((conf == NOT_TRACKED).sum()),
            "n_outliers": n_outliers,
            "bias": None if b_used is None else b_used.round(6).tolist(),
        }
        return Sequence(positions=M, confidence=conf, fps=c.fps, labels=lab, meta=out_meta)
