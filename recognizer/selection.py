"""Feature selection into training/test examples (seed Sects. 3.4 and 3.5).

Approach I  (`approach1`): fixed-size windows (about 120 frames); per window the
            max and the min of every per-frame feature [v | theta | delta] plus
            the two log-cov energies, Eq. 3.18 -> 566 features.
Approach II (`approach2`): variable windows between consecutive key poses
            (Eqs. 3.19-3.20 with a hysteresis upper bound E_u); static features
            [theta | normals] at both key poses and max-min dynamic features
            [v | omega] over the frames between them, Eqs. 3.22-3.24 -> 264.

`sequence_windows` runs `preprocess` and the chosen approach on one `Sequence`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .features import (
    ENERGY_UNITS,
    LOGCOV_EPS,
    angular_velocities,
    kinetic_energy,
    logcov_energy,
    projected_angles,
    projected_distances,
    triangle_normals,
    velocities,
)
from .preprocess import (
    CALIBRATION_FRAMES,
    FILL_MODES,
    HEIGHT_MODES,
    check_positions,
    height_or_raw,
    calibration_heights,
    fill_untracked,
    preprocess,
)
from .skeleton import (
    ANGLE_TRIPLETS,
    DISTANCE_PAIRS,
    JOINTS,
    NORMAL_TRIPLETS,
    J,
    PROJECTION_NAMES,
    VELOCITY_JOINTS,
    Sequence,
)

# Adaptive E_min (seed 5.2.1 says only "based on an averaging of the previous
# skeleton kinetic energies"): E_min_t = ADAPTIVE_FACTOR * mean(E_0 .. E_{t-1}),
# causal. On CAD-60 the share of frames under the threshold is close to the
# factor itself; 0.2 makes the quietest ~19% of frames candidates and gives
# 43 key poses per sequence on average (min 4, max 95; one per 26 frames,
# ~0.9 s; no sequence with < 2), against 97 for the fixed E_min = 0.0028 (which
# 92% of CAD-60 frames pass) and ~16-24 implied by the seed's example counts.
# Factor -> mean key poses per sequence (min): 0.1 -> 22 (0, 4 sequences fall
# back), 0.15 -> 34 (2), 0.2 -> 43 (4), 0.3 -> 56 (5), 0.5 -> 68 (5).
# Being a ratio it does not depend on the energy units.
ADAPTIVE_FACTOR = 0.2

# How E_u is obtained (see SelectionConfig.e_u_mode).
E_U_MODES = ("sequence", "running")

_N_V = 3 * len(VELOCITY_JOINTS)          # 36
_N_THETA = 3 * len(ANGLE_TRIPLETS)       # 36
_N_DELTA = 3 * len(DISTANCE_PAIRS)       # 210
_N_NORMAL = 3 * len(NORMAL_TRIPLETS)     # 24


@dataclass(frozen=True)
class SelectionConfig:
    """Settings of the window selection.

    approach : 1 (fixed windows) or 2 (key-pose windows).
    window : Approach I window length in frames; a sequence of T frames gives
        max(1, round(T / window)) nearly equal consecutive windows.
    e_min : key-pose threshold E_min (Eq. 3.20), or "adaptive" (seed 5.2.1).
    e_u_factor : hysteresis upper bound E_u = e_u_factor * mean(E) of the sequence.
    energy_units : "frame-time" (default), "per-frame" or "per-second"; see
        `features.kinetic_energy` for what E_min = 0.0028 selects in each.
    adaptive_factor : for e_min="adaptive", E_min_t = adaptive_factor * mean(E_0..E_{t-1}).
    logcov_eps : regulariser of the log-covariance energies (Approach I).
    fill_untracked : replace zero-confidence joints by their last confident
        position before everything else (`preprocess.fill_untracked`). Off by
        default: OpenNI still reports an inferred position for such joints, and
        on CAD-60 keeping it is worth 8 points of precision (Approach I with
        scikit-learn's RF: 93.8 / 90.8 kept, 85.6 / 86.1 held).

    Causal options (the defaults keep the whole-sequence behaviour; with all
    three set, see `causal_config`, Approach II on frames 0..t gives the
    windows that `recognizer.online.StreamingRecognizer` reports by frame t):

    e_u_mode : "sequence" (default): E_u = e_u_factor * mean(E_0 .. E_{T-1}),
        one bound for the sequence. "running": E_u_t = e_u_factor *
        mean(E_0 .. E_{t-1}), the mean of the previous frames' energies (+inf
        at t = 0), like the adaptive E_min (`running_bound`).
    height_mode : "sequence" (default): the subject's height is
        `preprocess.subject_height` of the whole sequence. "calibration":
        frame t is divided by h_t = subject_height(frames 0 .. min(t, n-1)),
        n = ``calibration_frames``: the estimate over the frames seen so far,
        fixed once n frames have been seen (`preprocess.calibration_heights`).
    calibration_frames : n of height_mode="calibration" (default 30, 1 s at 30 Hz).
    fill_mode : with fill_untracked=True only. "sequence" (default): a joint
        gets its first confident position before its first confident frame.
        "causal": it sits on the torso until then (`fill_untracked(causal=True)`).
    """

    approach: int = 2
    window: int = 120
    e_min: float | str = 0.0028
    e_u_factor: float = 2.0
    energy_units: str = "frame-time"
    adaptive_factor: float = ADAPTIVE_FACTOR
    logcov_eps: float = LOGCOV_EPS
    fill_untracked: bool = False
    e_u_mode: str = "sequence"
    height_mode: str = "sequence"
    calibration_frames: int = CALIBRATION_FRAMES
    fill_mode: str = "sequence"

    @property
    def is_causal(self) -> bool:
        """True when every step only uses frames up to the current one (Approach II,
        running E_u, calibration height, causal fill when filling)."""
        return (self.approach == 2 and self.e_u_mode == "running" and self.height_mode == "calibration"
                and (not self.fill_untracked or self.fill_mode == "causal"))

    def __post_init__(self) -> None:
        if self.approach not in (1, 2):
            raise ValueError(f"approach must be 1 or 2, got {self.approach!r}")
        if not (isinstance(self.window, (int, np.integer)) and self.window >= 1):
            raise ValueError(f"window must be a positive integer, got {self.window!r}")
        if isinstance(self.e_min, str):
            if self.e_min != "adaptive":
                raise ValueError(f"e_min must be a number or 'adaptive', got {self.e_min!r}")
        elif not (np.isfinite(self.e_min) and self.e_min > 0):
            raise ValueError(f"e_min must be positive, got {self.e_min!r}")
        if not (np.isfinite(self.e_u_factor) and self.e_u_factor > 0):
            raise ValueError(f"e_u_factor must be positive, got {self.e_u_factor!r}")
        if self.energy_units not in ENERGY_UNITS:
            raise ValueError(f"energy_units must be one of {ENERGY_UNITS}, got {self.energy_units!r}")
        if not (np.isfinite(self.adaptive_factor) and self.adaptive_factor > 0):
            raise ValueError(f"adaptive_factor must be positive, got {self.adaptive_factor!r}")
        if not (np.isfinite(self.logcov_eps) and self.logcov_eps > 0):
            raise ValueError(f"logcov_eps must be positive, got {self.logcov_eps!r}")
        if self.e_u_mode not in E_U_MODES:
            raise ValueError(f"e_u_mode must be one of {E_U_MODES}, got {self.e_u_mode!r}")
        if self.height_mode not in HEIGHT_MODES:
            raise ValueError(f"height_mode must be one of {HEIGHT_MODES}, got {self.height_mode!r}")
        if not (isinstance(self.calibration_frames, (int, np.integer)) and self.calibration_frames >= 1):
            raise ValueError(f"calibration_frames must be a positive integer, got {self.calibration_frames!r}")
        if self.fill_mode not in FILL_MODES:
            raise ValueError(f"fill_mode must be one of {FILL_MODES}, got {self.fill_mode!r}")


def causal_config(config: SelectionConfig | None = None, **changes) -> SelectionConfig:
    """``config`` (default `SelectionConfig()`) with every causal option on:
    e_u_mode="running", height_mode="calibration", fill_mode="causal"; other
    fields kept (``changes`` override any field)."""
    config = config or SelectionConfig()
    return replace(config, **{"e_u_mode": "running", "height_mode": "calibration", "fill_mode": "causal",
                              **changes})


@dataclass
class Windows:
    """The examples of one sequence."""

    X: np.ndarray          # (n_windows, n_features) float64
    bounds: np.ndarray     # (n_windows, 2) int64: first and last frame (inclusive)
    key_poses: np.ndarray  # (k,) int64 key-pose frames (Approach II; empty for I)
    fallback: bool         # fewer than 2 key poses: one whole-sequence window

    def __len__(self) -> int:
        return self.X.shape[0]


# --- key poses -----------------------------------------------------------------------

def adaptive_threshold(E: np.ndarray, factor: float = ADAPTIVE_FACTOR) -> np.ndarray:
    """Causal E_min_t = factor * mean(E_0 .. E_{t-1}), shape (T,); -inf at t = 0
    (no history yet, so frame 0 is never a key pose under the adaptive rule)."""
    E = np.asarray(E, dtype=np.float64)
    thr = np.full(E.shape, -np.inf)
    if E.size > 1:
        thr[1:] = factor * np.cumsum(E)[:-1] / np.arange(1, E.size)
    return thr


def running_bound(E: np.ndarray, factor: float = 2.0) -> np.ndarray:
    """Causal hysteresis bound E_u_t = factor * mean(E_0 .. E_{t-1}), shape (T,);
    +inf at t = 0 (e_u_mode="running")."""
    E = np.asarray(E, dtype=np.float64)
    bound = np.full(E.shape, np.inf)
    if E.size > 1:
        bound[1:] = factor * np.cumsum(E)[:-1] / np.arange(1, E.size)
    return bound


def key_poses(E: np.ndarray, e_min: float | str = 0.0028, e_u: float | np.ndarray | None = None, *,
              adaptive_factor: float | None = None) -> np.ndarray:
    """Key-pose frames of an energy sequence: hysteresis detector of Sect. 3.5.

    Frame t is a key pose when E_t < E_min (Eq. 3.20) and the detector is armed.
    It starts armed; a key pose disarms it; it is re-armed at the first later
    frame where E_t > E_u. So between two key poses E exceeds E_u at least once
    (and there is at least one frame between them when E_u >= E_min).

    Parameters
    ----------
    E : (T,) energies.
    e_min : fixed E_min, or "adaptive".
    e_u : upper bound; default 2 * mean(E). An array (T,) is a per-frame bound
        E_u_t (e.g. `running_bound`).
    adaptive_factor : when given (or when e_min == "adaptive", with default
        `ADAPTIVE_FACTOR`), E_min is the causal running threshold
        `adaptive_threshold(E, adaptive_factor)` and a numeric e_min is ignored.

    Returns
    -------
    (k,) int64 frame indices, increasing.
    """
    E = np.asarray(E, dtype=np.float64).ravel()
    T = E.size
    if T == 0:
        return np.zeros(0, dtype=np.int64)
    if e_u is None:
        e_u = 2.0 * float(E.mean())
    elif np.ndim(e_u) != 0:
        e_u = np.asarray(e_u, dtype=np.float64)
        if e_u.shape != (T,):
            raise ValueError(f"e_u must be a number or one bound per frame ({T},), got shape {e_u.shape}")
    if adaptive_factor is not None or (isinstance(e_min, str) and e_min == "adaptive"):
        thr = adaptive_threshold(E, ADAPTIVE_FACTOR if adaptive_factor is None else adaptive_factor)
    elif isinstance(e_min, str):
        raise ValueError(f"e_min must be a number or 'adaptive', got {e_min!r}")
    else:
        thr = np.full(T, float(e_min))
    below = (E < thr).tolist()
    above = (E > e_u).tolist()
    out = []
    armed = True
    for t in range(T):
        if armed:
            if below[t]:
                out.append(t)
                armed = False
        elif above[t]:
            armed = True
    return np.asarray(out, dtype=np.int64)


# --- feature names -------------------------------------------------------------------

def _names_v(tag: str) -> list[str]:
    return [f"v_{tag}[{JOINTS[j]}].{d}" for j in VELOCITY_JOINTS for d in "xyz"]


def _names_theta(tag: str, sym: str = "theta") -> list[str]:
    return [f"{sym}_{tag}[{i}].{p}" for i in range(len(ANGLE_TRIPLETS)) for p in PROJECTION_NAMES]


def _names_delta(tag: str) -> list[str]:
    return [f"delta_{tag}[{JOINTS[a]}-{JOINTS[b]}].{p}" for a, b in DISTANCE_PAIRS for p in PROJECTION_NAMES]


def _names_normal(tag: str) -> list[str]:
    return [f"normal_{tag}[{k}].{d}" for k in range(len(NORMAL_TRIPLETS)) for d in "xyz"]


def feature_names(config: SelectionConfig | None = None) -> list[str]:
    """Names of the columns of `Windows.X`, in order.

    Approach I  (Eq. 3.18): v_max, theta_max, delta_max, v_min, theta_min,
                delta_min, lcov_p, lcov_theta.
    Approach II (Eqs. 3.22-3.24): theta_first, normal_first, v_max, omega_max,
                v_min, omega_min, theta_last, normal_last.
    Velocities are named by joint ("v_max[L_SHOULDER].x"), distances by the
    joint pair, angles / normals by their 0-based row in
    `skeleton.ANGLE_TRIPLETS` / `NORMAL_TRIPLETS` ("theta_min[3].yz" is the
    seed's angle 4 of Table 5.1 in the yz projection).
    """
    config = config or SelectionConfig()
    if config.approach == 1:
        names = []
        for tag in ("max", "min"):
            names += _names_v(tag) + _names_theta(tag) + _names_delta(tag)
        return names + ["lcov_p", "lcov_theta"]
    return (_names_theta("first") + _names_normal("first")
            + _names_v("max") + _names_theta("max", "omega") + _names_v("min") + _names_theta("min", "omega")
            + _names_theta("last") + _names_normal("last"))


def n_features(config: SelectionConfig | None = None) -> int:
    """566 for Approach I, 264 for Approach II (seed 5.1.1 / 5.1.2)."""
    config = config or SelectionConfig()
    if config.approach == 1:
        return 2 * (_N_V + _N_THETA + _N_DELTA) + 2
    return 2 * (_N_THETA + _N_NORMAL) + 2 * (_N_V + _N_THETA)


# --- the two approaches --------------------------------------------------------------

def _check_P(P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (len(JOINTS), 3) or P.shape[0] == 0:
        raise ValueError(f"P must have shape (T>=1, {len(JOINTS)}, 3), got {P.shape}")
    return P


def _segment_maxmin(F: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column-wise max and min of F[s:e] (e exclusive, e > s) for each segment."""
    if F.shape[1] == 0 or len(starts) == 0:
        return np.zeros((len(starts), F.shape[1])), np.zeros((len(starts), F.shape[1]))
    # reduceat over the concatenation of the (possibly overlapping) segments
    idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)])
    offsets = np.concatenate([[0], np.cumsum(ends - starts)[:-1]])
    G = F[idx]
    return np.maximum.reduceat(G, offsets, axis=0), np.minimum.reduceat(G, offsets, axis=0)


def _dynamic_range(a: int, b: int) -> tuple[int, int]:
    """Frames [s, e) whose dynamic features describe the window [a, b]: those
    strictly between a and b; if there are none (b - a < 2), the frames of the
    window with a real backward difference (t >= 1), else the window itself."""
    if b - a >= 2:
        return a + 1, b
    s = max(a, 1)
    return (s, b + 1) if s <= b else (a, b + 1)


def approach1(P: np.ndarray, fps: float, config: SelectionConfig | None = None) -> Windows:
    """Selection Approach I (Sect. 3.4, Eq. 3.18) on a preprocessed sequence.

    The T frames are split into max(1, round(T / config.window)) nearly equal
    consecutive windows (``numpy.array_split`` sizes). Per window: the max and
    the min over its frames of v (36), theta (36) and delta (210), then
    l_cov_p (all 45 joint coordinates) and l_cov_theta (the 36 projected angles).
    The placeholder zero velocity of frame 0 is left out of the max/min when the
    window has other frames.
    """
    config = config or SelectionConfig(approach=1)
    P = _check_P(P)
    T = P.shape[0]
    theta = projected_angles(P)                                   # (T, 12, 3)
    v = velocities(P, fps).reshape(T, -1)
    th = theta.reshape(T, -1)
    static = np.concatenate([th, projected_distances(P).reshape(T, -1)], axis=1)
    n_w = max(1, int(round(T / config.window)))
    sizes = np.full(n_w, T // n_w) + (np.arange(n_w) < T % n_w)
    ends = np.cumsum(sizes)
    starts = ends - sizes
    v_starts = np.where((starts == 0) & (ends > 1), 1, starts)
    vmax, vmin = _segment_maxmin(v, v_starts, ends)
    smax, smin = _segment_maxmin(static, starts, ends)
    coords = P.reshape(T, -1)
    lcov = np.array([[logcov_energy(coords[s:e], config.logcov_eps), logcov_energy(th[s:e], config.logcov_eps)]
                     for s, e in zip(starts, ends)])
    X = np.concatenate([vmax, smax, vmin, smin, lcov], axis=1)
    bounds = np.stack([starts, ends - 1], axis=1).astype(np.int64)
    return Windows(X=np.ascontiguousarray(X), bounds=bounds, key_poses=np.zeros(0, dtype=np.int64), fallback=False)


def sequence_energy(P: np.ndarray, fps: float, config: SelectionConfig) -> np.ndarray:
    """Kinetic energy (Eq. 3.19) in the units of ``config``."""
    return kinetic_energy(P, fps, units=config.energy_units)


def approach2(P: np.ndarray, fps: float, config: SelectionConfig | None = None) -> Windows:
    """Selection Approach II (Sect. 3.5, Eqs. 3.19-3.24) on a preprocessed sequence.

    Key poses k_0 < k_1 < ... from `key_poses` on the kinetic energy (E_u =
    e_u_factor * mean(E), or `running_bound` with e_u_mode="running"); window i spans [k_i, k_{i+1}] (inclusive). Features:
    [theta, normals at k_i | v_max, omega_max, v_min, omega_min over the frames
    strictly between | theta, normals at k_{i+1}]. With fewer than 2 key poses
    the whole sequence [0, T-1] is one window (``fallback=True``).
    """
    config = config or SelectionConfig(approach=2)
    P = _check_P(P)
    E = sequence_energy(P, fps, config)
    if config.e_u_mode == "running":
        e_u = running_bound(E, config.e_u_factor)
    else:
        e_u = config.e_u_factor * float(E.mean())
    if config.e_min == "adaptive":
        kp = key_poses(E, e_u=e_u, adaptive_factor=config.adaptive_factor)
    else:
        kp = key_poses(E, float(config.e_min), e_u)
    return windows_from_key_poses(P, fps, kp)


def _per_frame_features(P: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Static [theta | normals] (T, 60) and dynamic [v | omega] (T, 72) features per frame."""
    T = P.shape[0]
    theta = projected_angles(P)
    static = np.concatenate([theta.reshape(T, -1), triangle_normals(P).reshape(T, -1)], axis=1)
    v = velocities(P, fps).reshape(T, -1)
    w = angular_velocities(theta, fps).reshape(T, -1)
    return static, np.concatenate([v, w], axis=1)


def _bounded_features(static: np.ndarray, dyn: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eqs. 3.22-3.24 for windows [a_i, b_i]: static at both ends, dynamic max/min over
    `_dynamic_range` (the layout of `feature_names` for Approach II)."""
    rng = np.array([_dynamic_range(int(s), int(e)) for s, e in zip(a, b)], dtype=np.int64).reshape(-1, 2)
    dmax, dmin = _segment_maxmin(dyn, rng[:, 0], rng[:, 1])
    return np.ascontiguousarray(np.concatenate([static[a], dmax, dmin, static[b]], axis=1))


def windows_from_key_poses(P: np.ndarray, fps: float, kp: np.ndarray) -> Windows:
    """The Approach II examples of a preprocessed sequence for given key poses.

    Window i is [kp[i], kp[i+1]]; static features (theta, normals) at both
    ends; dynamic max/min (v, omega) over the frames strictly between them (for
    a window without interior frames: over its frames t >= 1, see
    `_dynamic_range`). Fewer than 2 key poses: one window [0, T-1], static
    features at frames 0 and T-1, ``fallback=True``.
    """
    P = _check_P(P)
    T = P.shape[0]
    kp = np.asarray(kp, dtype=np.int64).ravel()
    if kp.size and (np.any(np.diff(kp) <= 0) or kp[0] < 0 or kp[-1] >= T):
        raise ValueError("key poses must be increasing frame indices within the sequence")
    fallback = kp.size < 2
    if fallback:
        a, b = np.array([0]), np.array([T - 1])
    else:
        a, b = kp[:-1], kp[1:]
    static, dyn = _per_frame_features(P, fps)
    X = _bounded_features(static, dyn, a, b)
    bounds = np.stack([a, b], axis=1).astype(np.int64)
    return Windows(X=X, bounds=bounds, key_poses=kp, fallback=bool(fallback))


# --- the steady-rate (sliding) windows of a stream -----------------------------------

SMOOTH_MODES = ("mean", "ema")
CONTEXT_MODES = ("dynamic", "global")


@dataclass(frozen=True)
class StreamConfig:
    """The steady-rate answers of a stream model (beside or instead of the key-pose windows).

    At every frame t with (t + 1) % hop == 0 a window closes over the last
    ``window`` frames [max(0, t - window + 1), t] (shorter at the start of a
    stream). Its 264 features are those of a key-pose window (Eqs. 3.22-3.24,
    `feature_names` of Approach II) with the window's first and last frames in
    place of the two key poses: static features [theta | normals] at both
    ends, max and min of the dynamic features [v | omega] over the frames
    strictly between them. So an answer never waits for a key pose.

    window : frames per window (>= 2).
    hop : frames between two answers (>= 1).
    keypose : the key-pose windows answer too (each closes with its own answer).
    global_features : add `N_GLOBAL` body-in-the-room features that the
        preprocessing (torso at the origin, torso plane facing the camera)
        removes: at both ends the vertical extent head - lower foot, the body
        axis' vertical component (hips centre -> neck, camera y) and head over
        torso; the torso's vertical and horizontal displacement over the window;
        max and min of its vertical and horizontal speed (`global_frame_features`).
        All in heights and seconds, and unchanged by mirroring. The key-pose
        windows do not have them, so ``keypose`` needs ``global_features=False``.
    smooth : causal smoothing of the class shares over the answers: the mean of
        the last ``smooth`` answers' shares (``smooth_mode="mean"``; 1 = none)
        or an exponential average with weight 1 / smooth on the newest
        (``"ema"``). The current answer is the argmax of the smoothed shares.
    train_hop : hop between the windows cut from training streams.
    transition_answers : for a model with a ``transition`` class: answer it
        (True) or answer the best other class (False; `recognizer.stream`).
    context : 0 (off) or a longer context window in frames (> ``window``): the
        features then also hold the max and min of the 72 dynamic features over
        the frames [max(0, t - context + 1), t] (the `_dynamic_range` of that
        window) and, with ``global_features``, the torso's vertical and
        horizontal displacement over it and the max and min of its vertical and
        horizontal speed (`N_CONTEXT_GLOBAL`): context for slow activities while
        the short window keeps the answer's latency low.
    context_mode : which context features: ``"dynamic"`` (all of the above) or
        ``"global"`` (the `N_CONTEXT_GLOBAL` torso ones only; needs
        ``global_features``).
    """

    window: int = 45
    hop: int = 5
    keypose: bool = False
    global_features: bool = True
    smooth: int = 1
    smooth_mode: str = "mean"
    train_hop: int = 5
    transition_answers: bool = True
    context: int = 0
    context_mode: str = "dynamic"

    def __post_init__(self) -> None:
        for name, lo in (("window", 2), ("hop", 1), ("smooth", 1), ("train_hop", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"StreamConfig.{name} must be an integer >= {lo}, got {v!r}")
        if not isinstance(self.keypose, (bool, np.bool_)):
            raise ValueError(f"StreamConfig.keypose must be a bool, got {self.keypose!r}")
        if not isinstance(self.transition_answers, (bool, np.bool_)):
            raise ValueError(f"StreamConfig.transition_answers must be a bool, got {self.transition_answers!r}")
        if not isinstance(self.global_features, (bool, np.bool_)):
            raise ValueError(f"StreamConfig.global_features must be a bool, got {self.global_features!r}")
        if self.keypose and self.global_features:
            raise ValueError("StreamConfig: keypose answers need global_features=False (key-pose windows "
                             "have the 264 Approach II features only)")
        if self.smooth_mode not in SMOOTH_MODES:
            raise ValueError(f"StreamConfig.smooth_mode must be one of {SMOOTH_MODES}, got {self.smooth_mode!r}")
        c = self.context
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or (c != 0 and c <= self.window):
            raise ValueError(f"StreamConfig.context must be 0 or an integer > window ({self.window}), got {c!r}")
        if self.context_mode not in CONTEXT_MODES:
            raise ValueError(f"StreamConfig.context_mode must be one of {CONTEXT_MODES}, "
                             f"got {self.context_mode!r}")
        if self.context_mode == "global" and not self.global_features:
            raise ValueError("StreamConfig: context_mode='global' needs global_features=True")
        if self.keypose and c:
            raise ValueError("StreamConfig: keypose answers need context=0 (key-pose windows "
                             "have the 264 Approach II features only)")


    @property
    def n_features(self) -> int:
        """Features of a steady window: 264, + `N_GLOBAL` with ``global_features``, + the
        context features (`N_CONTEXT`, + `N_CONTEXT_GLOBAL` with ``global_features``)."""
        n = n_features() + (N_GLOBAL if self.global_features else 0)
        if self.context:
            n += (0 if self.context_mode == "global" else N_CONTEXT) + \
                (N_CONTEXT_GLOBAL if self.global_features else 0)
        return n

    @property
    def ring_size(self) -> int:
        """Frames an online recognizer keeps: max(window, context)."""
        return max(self.window, self.context)


#: Per-frame global values (`global_frame_features`) and window features (`StreamConfig.global_features`).
N_GLOBAL_FRAME = 8
N_GLOBAL = 12
#: Context features (`StreamConfig.context`): max and min of the 72 dynamic features; with
#: global features also torso dy, dh over the context and max / min of its two speeds.
N_CONTEXT = 144
N_CONTEXT_GLOBAL = 6
GLOBAL_NAMES = ("extent_first", "axis_y_first", "head_over_torso_first", "torso_dy", "torso_dh",
                "torso_vy_max", "torso_vh_max", "torso_vy_min", "torso_vh_min",
                "extent_last", "axis_y_last", "head_over_torso_last")
_HEAD, _NECK, _TORSO, _LHIP, _RHIP, _LFOOT, _RFOOT = (J[n] for n in ("HEAD", "NECK", "TORSO", "L_HIP", "R_HIP",
                                                                   "L_FOOT", "R_FOOT"))


def global_frame_features(R: np.ndarray, h, fps: float) -> np.ndarray:
    """(T, 8) per-frame values of the raw (filled) frames R (T, 15, 3) divided by the
    height h (a number or one per frame): [extent, axis_y, head_over_torso, torso x, y,
    z, torso vertical speed, torso horizontal speed] (speeds per second, 0 at frame 0).
    The arithmetic is that of `recognizer._online_kernels.ring_push`, term by term."""
    R = np.asarray(R, dtype=np.float64)
    T = R.shape[0]
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), (T,))
    G = np.zeros((T, N_GLOBAL_FRAME))
    G[:, 0] = (R[:, _HEAD, 1] - np.minimum(R[:, _LFOOT, 1], R[:, _RFOOT, 1])) / h
    ax = R[:, _NECK, 0] - (R[:, _LHIP, 0] + R[:, _RHIP, 0]) * 0.5
    ay = R[:, _NECK, 1] - (R[:, _LHIP, 1] + R[:, _RHIP, 1]) * 0.5
    az = R[:, _NECK, 2] - (R[:, _LHIP, 2] + R[:, _RHIP, 2]) * 0.5
    norm = np.sqrt(ax * ax + ay * ay + az * az)
    G[:, 1] = np.where(norm > 1e-12, ay / np.where(norm > 1e-12, norm, 1.0), 0.0)
    G[:, 2] = (R[:, _HEAD, 1] - R[:, _TORSO, 1]) / h
    G[:, 3] = R[:, _TORSO, 0] / h
    G[:, 4] = R[:, _TORSO, 1] / h
    G[:, 5] = R[:, _TORSO, 2] / h
    if T > 1:
        dx = G[1:, 3] - G[:-1, 3]
        dy = G[1:, 4] - G[:-1, 4]
        dz = G[1:, 5] - G[:-1, 5]
        G[1:, 6] = dy * fps
        G[1:, 7] = np.sqrt(dx * dx + dz * dz) * fps
    return G


def _global_window_features(G: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 12) `GLOBAL_NAMES` of windows [a_i, b_i] from per-frame values G."""
    rng = np.array([_dynamic_range(int(s), int(e)) for s, e in zip(a, b)], dtype=np.int64).reshape(-1, 2)
    gmax, gmin = _segment_maxmin(G[:, 6:8], rng[:, 0], rng[:, 1])
    dx = G[b, 3] - G[a, 3]
    dz = G[b, 5] - G[a, 5]
    disp = np.stack([G[b, 4] - G[a, 4], np.sqrt(dx * dx + dz * dz)], axis=1)
    return np.concatenate([G[a, 0:3], disp, gmax, gmin, G[b, 0:3]], axis=1)


def sliding_bounds(T: int, window: int, hop: int) -> np.ndarray:
    """(n, 2) int64 bounds [max(0, t - window + 1), t] of the windows closing at the
    frames t < T with (t + 1) % hop == 0."""
    b = np.arange(hop - 1, T, hop, dtype=np.int64)
    return np.stack([np.maximum(b - window + 1, 0), b], axis=1).reshape(-1, 2)


def _context_features(dyn: np.ndarray | None, G: np.ndarray | None, a: np.ndarray,
                      b: np.ndarray) -> np.ndarray:
    """(n, `N_CONTEXT` [+ `N_CONTEXT_GLOBAL`]) context features of windows [a_i, b_i]
    (``dyn`` None: the global ones only)."""
    rng = np.array([_dynamic_range(int(s), int(e)) for s, e in zip(a, b)], dtype=np.int64).reshape(-1, 2)
    parts = []
    if dyn is not None:
        parts += list(_segment_maxmin(dyn, rng[:, 0], rng[:, 1]))
    if G is not None:
        gmax, gmin = _segment_maxmin(G[:, 6:8], rng[:, 0], rng[:, 1])
        dx = G[b, 3] - G[a, 3]
        dz = G[b, 5] - G[a, 5]
        parts += [np.stack([G[b, 4] - G[a, 4], np.sqrt(dx * dx + dz * dz)], axis=1), gmax, gmin]
    return np.concatenate(parts, axis=1)


def sliding_windows(P: np.ndarray, fps: float, window: int, hop: int, G: np.ndarray | None = None,
                    context: int = 0, context_mode: str = "dynamic") -> Windows:
    """The steady-rate windows of a preprocessed sequence (see `StreamConfig`): what
    `recognizer.online.StreamingRecognizer` reports frame by frame, from the whole
    sequence at once (same bounds, same features). With ``G`` (the sequence's
    `global_frame_features`) the `N_GLOBAL` global features follow the 264; with
    ``context`` > 0 the context features of the window of ``context`` frames
    closing at the same frame follow (`StreamConfig.context`, ``context_mode``)."""
    P = _check_P(P)
    if window < 2 or hop < 1:
        raise ValueError(f"window must be >= 2 and hop >= 1, got {window} and {hop}")
    if context and context <= window:
        raise ValueError(f"context must be 0 or > window ({window}), got {context}")
    if context_mode not in CONTEXT_MODES or (context_mode == "global" and G is None):
        raise ValueError(f"context_mode must be one of {CONTEXT_MODES} ('global' needs G), got {context_mode!r}")
    bounds = sliding_bounds(P.shape[0], int(window), int(hop))
    static, dyn = _per_frame_features(P, fps)
    X = _bounded_features(static, dyn, bounds[:, 0], bounds[:, 1]) if len(bounds) else \
        np.zeros((0, n_features()))
    if G is not None:
        if G.shape != (P.shape[0], N_GLOBAL_FRAME):
            raise ValueError(f"G must be ({P.shape[0]}, {N_GLOBAL_FRAME}), got {G.shape}")
        X = np.ascontiguousarray(np.concatenate(
            [X, _global_window_features(G, bounds[:, 0], bounds[:, 1]) if len(bounds)
             else np.zeros((0, N_GLOBAL))], axis=1))
    if context:
        ca = np.maximum(bounds[:, 1] - int(context) + 1, 0)
        dyn_c = None if context_mode == "global" else dyn
        n_ctx = (0 if dyn_c is None else N_CONTEXT) + (N_CONTEXT_GLOBAL if G is not None else 0)
        Xc = _context_features(dyn_c, G, ca, bounds[:, 1]) if len(bounds) else np.zeros((0, n_ctx))
        X = np.ascontiguousarray(np.concatenate([X, Xc], axis=1))
    return Windows(X=X, bounds=bounds, key_poses=np.zeros(0, dtype=np.int64), fallback=False)


def preprocessed(seq: Sequence, config: SelectionConfig, *, mirror: bool = False) -> np.ndarray:
    """`preprocess` with the settings of ``config`` (fill, height mode, calibration frames), optionally mirrored:
    the skeleton every approach's features are computed on."""
    return preprocess(seq, mirror=mirror, fill=config.fill_untracked, fill_mode=config.fill_mode,
                      height_mode=config.height_mode, calibration_frames=config.calibration_frames)


def sequence_sliding_windows(seq: Sequence, config: SelectionConfig, stream: StreamConfig, *,
                             mirror: bool = False, hop: int | None = None) -> Windows:
    """`preprocess` with ``config`` (optionally mirrored) then `sliding_windows` with
    ``stream.window`` and ``hop`` (default ``stream.hop``)."""
    if config.approach != 2:
        raise ValueError("steady-rate windows use the Approach II features (config.approach must be 2)")
    P = preprocessed(seq, config, mirror=mirror)
    G = None
    if stream.global_features:
        conf = seq.confidence
        if config.fill_untracked:
            R = fill_untracked(seq.positions, conf, causal=config.fill_mode == "causal")
        else:
            R = check_positions(seq.positions)
        if config.height_mode == "calibration":
            h = calibration_heights(R, conf, config.calibration_frames, raw=seq.positions)
        else:
            h = height_or_raw(R, conf, seq.positions)
        G = global_frame_features(R, h, seq.fps)     # mirroring leaves these values unchanged
    return sliding_windows(P, seq.fps, stream.window, stream.hop if hop is None else hop, G, stream.context,
                           stream.context_mode)


def sequence_windows(seq: Sequence, config: SelectionConfig | None = None, *, mirror: bool = False) -> Windows:
    """`preprocess` (optionally mirrored) then the approach of ``config``."""
    config = config or SelectionConfig()
    P = preprocessed(seq, config, mirror=mirror)
    if config.approach == 1:
        return approach1(P, seq.fps, config)
    return approach2(P, seq.fps, config)
