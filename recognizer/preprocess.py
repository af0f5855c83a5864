"""Preprocessing of 3D skeleton data (seed Sect. 3.1).

The chain, applied by `preprocess` in this order, each step its own function on
arrays of shape (T, 15, 3) (+ confidence (T, 15) where it matters):

1. `fill_untracked`   replace zero-confidence joints by their last confident position;
2. `translate`        centre every frame on the torso (Eq. 3.1);
3. `normalize`        divide by the subject's height (Eq. 3.2), from `subject_height`;
4. `torso_rotations` / `rotate`
                      per-frame rotation taking the torso plane (torso, left hip,
                      right hip) parallel to the camera plane (Eqs. 3.3-3.6);
5. `mirror`           optional left/right symmetrised copy (last paragraph of 3.1).

Coordinates are the OpenNI sensor frame of `recognizer.skeleton.Sequence`:
x right, y up, z away from the camera. The camera plane is the xy plane, so its
unit normal is e_perp = (0, 0, 1) (`CAMERA_NORMAL`).
"""

from __future__ import annotations

import numpy as np

from .skeleton import J, MIRROR, N_JOINTS, Sequence

TORSO = J["TORSO"]
CAMERA_NORMAL = np.array([0.0, 0.0, 1.0])  # e_perp: normal of the camera (xy) plane

# Below this norm a vector is treated as zero (positions are metres or
# height-normalised units, so 1e-9 is far under any real measurement).
_TINY = 1e-9

# Segments summed by `subject_height`: (a, b) pairs; the leg segments are
# averaged over the two sides.
_TRUNK_SEGMENTS = ((J["HEAD"], J["NECK"]), (J["NECK"], J["TORSO"]))
_THIGHS = ((J["L_HIP"], J["L_KNEE"]), (J["R_HIP"], J["R_KNEE"]))
_SHANKS = ((J["L_KNEE"], J["L_FOOT"]), (J["R_KNEE"], J["R_FOOT"]))


def check_positions(positions: np.ndarray) -> np.ndarray:
    """``positions`` as a float64 array, or ValueError when its shape is not (T, 15, 3)."""
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"positions must have shape (T, {N_JOINTS}, 3), got {P.shape}")
    return P


def _check_confidence(confidence: np.ndarray | None, T: int) -> np.ndarray:
    if confidence is None:
        return np.ones((T, N_JOINTS))
    C = np.asarray(confidence, dtype=np.float64)
    if C.shape != (T, N_JOINTS):
        raise ValueError(f"confidence must have shape ({T}, {N_JOINTS}), got {C.shape}")
    return C


# --- 1. untracked joints -------------------------------------------------------------

def fill_untracked(positions: np.ndarray, confidence: np.ndarray, *, causal: bool = False) -> np.ndarray:
    """Copy of ``positions`` with zero-confidence joints replaced by a held position.

    A joint whose confidence is 0 at frame t is taken as not measured there; it
    gets its position at the last frame t' < t where its confidence was > 0
    (sample-and-hold, causal). Before a joint's first confident frame it gets
    the position of that first confident frame (the only non-causal part). A
    joint that is never confident in the sequence gets the (filled) torso
    position of each frame, i.e. it collapses onto the torso (zero after
    `translate`). If the torso itself is never confident it is left as given.

    ``causal=True`` (what a stream can do, `recognizer.online`): before a
    joint's first confident frame it gets the (filled) torso position of that
    frame, as a never-confident joint does; before the torso's own first
    confident frame the torso is left as given. Frame t then depends on frames
    0..t only.

    Parameters
    ----------
    positions : (T, 15, 3) array
    confidence : (T, 15) array; only ``confidence > 0`` matters.

    Returns
    -------
    (T, 15, 3) float64 array, a new array.
    """
    P = check_positions(positions)
    T = P.shape[0]
    ok = _check_confidence(confidence, T) > 0
    out = P.copy()
    if T == 0:
        return out
    frames = np.arange(T)[:, None]
    # index of the last confident frame at or before t (-1 if none yet)
    last = np.maximum.accumulate(np.where(ok, frames, -1), axis=0)
    if causal:
        cols = np.arange(N_JOINTS)[None, :]
        out = P[np.maximum(last, 0), cols]
        torso_known = last[:, TORSO] >= 0
        out[~torso_known, TORSO] = P[~torso_known, TORSO]
        none_yet = last < 0
        none_yet[:, TORSO] = False
        t_idx, j_idx = np.nonzero(none_yet)
        out[t_idx, j_idx] = out[t_idx, TORSO]
        return out
    ever = ok.any(axis=0)
    first = np.argmax(ok, axis=0)                       # first confident frame (0 if never)
    src = np.where(last >= 0, last, first[None, :])     # back-fill the start
    cols = np.arange(N_JOINTS)[None, :]
    out = P[src, cols]                                  # (T, 15, 3)
    if ever[TORSO]:
        torso = out[:, TORSO]
    else:
        torso = P[:, TORSO]
        out[:, TORSO] = torso
    never = np.flatnonzero(~ever)
    never = never[never != TORSO]
    if never.size:
        out[:, never] = torso[:, None, :]
    return out


# --- 2./3. translation and height normalisation --------------------------------------

def translate(positions: np.ndarray, origin: int = TORSO) -> np.ndarray:
    """Eq. 3.1: C_j^t = P_j^t - P*, with P* the joint ``origin`` of the same frame."""
    P = check_positions(positions)
    return P - P[:, origin:origin + 1, :]


def _segment_term(P: np.ndarray, ok: np.ndarray, a: int, b: int) -> tuple[float, bool]:
    """Median length of segment (a, b) over frames where both joints are confident
    (all frames if there is none); second value: whether confident frames existed."""
    lengths = np.linalg.norm(P[:, a] - P[:, b], axis=1)
    both = ok[:, a] & ok[:, b]
    if both.any():
        return float(np.median(lengths[both])), True
    return float(np.median(lengths)), False


def subject_height(positions: np.ndarray, confidence: np.ndarray | None = None) -> float:
    """Robust skeleton height h of Eq. 3.2 (the seed does not say how h is obtained).

    h = |head-neck| + |neck-torso| + |torso-midhip| + mean(|hip-knee|) + mean(|knee-foot|),
    each segment length being its median over the frames where both of its
    joints are confident (over all frames when there is none). A left/right
    pair is averaged over the sides that have confident frames (both sides when
    neither has). Taking the median per segment rather than the median of the
    per-frame sum means one never-tracked joint costs only its own segment, not
    every frame of the sequence. (The top of the head and the foot-to-floor
    distance are not joints, so h is about 0.8 of the standing height.)

    Raises
    ------
    ValueError
        If the estimate is not a positive finite number (e.g. every joint at the
        same point in every frame).
    """
    P = check_positions(positions)
    T = P.shape[0]
    if T == 0:
        raise ValueError("subject_height: empty sequence")
    ok = _check_confidence(confidence, T) > 0
    h = 0.0
    for a, b in _TRUNK_SEGMENTS:
        h += _segment_term(P, ok, a, b)[0]
    # torso to the mid-point of the hips
    mid = 0.5 * (P[:, J["L_HIP"]] + P[:, J["R_HIP"]])
    lengths = np.linalg.norm(P[:, TORSO] - mid, axis=1)
    good = ok[:, TORSO] & ok[:, J["L_HIP"]] & ok[:, J["R_HIP"]]
    h += float(np.median(lengths[good] if good.any() else lengths))
    for pair in (_THIGHS, _SHANKS):
        terms = [_segment_term(P, ok, a, b) for a, b in pair]
        confident = [v for v, c in terms if c]
        h += float(np.mean(confident if confident else [v for v, _ in terms]))
    if not np.isfinite(h) or h <= _TINY:
        raise ValueError(f"subject_height: degenerate skeleton (height estimate {h!r}); "
                         "are all joints at the same point?")
    return h


HEIGHT_MODES = ("sequence", "calibration")
FILL_MODES = ("sequence", "causal")
CALIBRATION_FRAMES = 30


def height_or_raw(P: np.ndarray, confidence: np.ndarray | None, raw: np.ndarray) -> float:
    """`subject_height` of P, falling back to the skeleton as recorded (``raw``)."""
    try:
        return subject_height(P, confidence)
    except ValueError:
        # e.g. nothing ever confident, so `fill_untracked` put every joint on the
        # torso: the size of the skeleton as recorded is the only scale left
        return subject_height(raw)


def calibration_heights(positions: np.ndarray, confidence: np.ndarray | None = None,
                        calibration_frames: int = CALIBRATION_FRAMES, *,
                        raw: np.ndarray | None = None) -> np.ndarray:
    """Causal per-frame heights h_t, shape (T,): the height known at frame t.

    h_t = subject_height(frames 0 .. min(t, n - 1)) with n = ``calibration_frames``:
    the estimate of `subject_height` over the frames seen so far during the
    first n frames, then fixed at its value over frames 0 .. n-1. So frame t
    depends on frames 0..t only, and a sequence of at most n frames ends with
    the whole-sequence height. When the estimate of a prefix is degenerate it is
    taken from ``raw`` (the positions as recorded, default ``positions``), as
    `preprocess` does for a whole sequence.
    """
    P = check_positions(positions)
    T = P.shape[0]
    if T == 0:
        raise ValueError("calibration_heights: empty sequence")
    n_cal = int(calibration_frames)
    if n_cal < 1:
        raise ValueError(f"calibration_frames must be >= 1, got {calibration_frames!r}")
    C = None if confidence is None else _check_confidence(confidence, T)
    R = P if raw is None else check_positions(raw)
    n = min(T, n_cal)
    h = np.empty(T)
    for k in range(n):
        h[k] = height_or_raw(P[:k + 1], None if C is None else C[:k + 1], R[:k + 1])
    h[n:] = h[n - 1]
    return h


def normalize(positions: np.ndarray, height) -> np.ndarray:
    """Eq. 3.2: N_j^t = C_j^t / h; ``height`` a number, or one per frame (T,)."""
    P = check_positions(positions)
    if np.ndim(height) == 1:
        h = np.asarray(height, dtype=np.float64)
        if h.shape != (P.shape[0],) or not (np.isfinite(h).all() and (h > 0).all()):
            raise ValueError(f"normalize: per-frame heights must be ({P.shape[0]},) positive and finite")
        return P / h[:, None, None]
    if not (np.isfinite(height) and height > 0):
        raise ValueError(f"normalize: height must be positive and finite, got {height!r}")
    return P / float(height)


# --- 4. rotation ---------------------------------------------------------------------

def _skew(x: np.ndarray) -> np.ndarray:
    """Eq. 3.6 for a stack of axes x (..., 3)."""
    A = np.zeros(x.shape[:-1] + (3, 3))
    A[..., 0, 1], A[..., 0, 2] = -x[..., 2], x[..., 1]
    A[..., 1, 0], A[..., 1, 2] = x[..., 2], -x[..., 0]
    A[..., 2, 0], A[..., 2, 1] = -x[..., 1], x[..., 0]
    return A


def torso_normals(positions: np.ndarray) -> np.ndarray:
    """Unnormalised normal pi_perp of the plane (torso, left hip, right hip), (T, 3).

    Oriented as (L_HIP - TORSO) x (R_HIP - TORSO). For a person facing the
    camera in CAD-60 / OpenNI coordinates (left hip at smaller x than the right
    one, hips below the torso) this points to +z, i.e. along e_perp, so the
    rotation of a person facing the camera is near the identity.
    """
    P = check_positions(positions)
    t = P[:, TORSO]
    return np.cross(P[:, J["L_HIP"]] - t, P[:, J["R_HIP"]] - t)


def torso_rotations(positions: np.ndarray, confidence: np.ndarray | None = None,
                    e_perp: np.ndarray = CAMERA_NORMAL) -> np.ndarray:
    """Per-frame rotation matrices R_t of Eqs. 3.3-3.6, shape (T, 3, 3).

    R = I cos(theta) + A sin(theta) + (1 - cos(theta)) x x^T with
    theta = arccos(pi . e), x = (pi x e) / |pi x e| and A the skew matrix of x,
    where pi is the unit normal of the torso plane (`torso_normals`) and e the
    unit camera-plane normal. R maps pi onto e, so after ``rotate`` the torso
    plane is parallel to the camera plane. cos(theta) and sin(theta) are taken
    as pi . e and |pi x e| (equal to cos/sin of arccos(pi . e) for unit vectors,
    without arccos's loss of precision near 0 and pi).

    Special frames:
    * degenerate - torso or either hip has confidence 0, or the three joints are
      (nearly) collinear/coincident so pi is undefined: the last valid frame's
      rotation is reused (identity before the first valid frame);
    * pi parallel to e: the identity (theta = 0);
    * pi antiparallel to e (axis undefined): 180 degrees about y, diag(-1, 1, -1).
    Output is always finite, orthonormal with determinant +1.
    """
    P = check_positions(positions)
    T = P.shape[0]
    e = np.asarray(e_perp, dtype=np.float64)
    e = e / np.linalg.norm(e)
    n = torso_normals(P)
    norm = np.linalg.norm(n, axis=1)
    # scale-aware degeneracy: |n| = |a||b| sin(angle); compare to the segment lengths
    t = P[:, TORSO]
    la = np.linalg.norm(P[:, J["L_HIP"]] - t, axis=1)
    lb = np.linalg.norm(P[:, J["R_HIP"]] - t, axis=1)
    valid = (norm > 1e-6 * la * lb) & (norm > _TINY ** 2) & np.isfinite(norm)
    if confidence is not None:
        C = _check_confidence(confidence, T)
        valid &= (C[:, TORSO] > 0) & (C[:, J["L_HIP"]] > 0) & (C[:, J["R_HIP"]] > 0)
    pi = np.zeros_like(n)
    pi[valid] = n[valid] / norm[valid, None]

    c = np.clip(pi @ e, -1.0, 1.0)                      # cos(theta)
    cr = np.cross(pi, e)                                # pi x e
    s = np.linalg.norm(cr, axis=1)                      # sin(theta) >= 0
    axis_ok = s > 1e-12
    x = np.zeros_like(cr)
    x[axis_ok] = cr[axis_ok] / s[axis_ok, None]
    I = np.eye(3)
    R = (c[:, None, None] * I + s[:, None, None] * _skew(x)
         + (1.0 - c)[:, None, None] * x[:, :, None] * x[:, None, :])
    parallel = ~axis_ok & (c > 0)
    anti = ~axis_ok & (c <= 0)
    R[parallel] = I
    R[anti] = np.diag([-1.0, 1.0, -1.0]) if np.allclose(e, CAMERA_NORMAL) else _half_turn(e)

    # degenerate frames: hold the last valid rotation (identity before the first)
    if not valid.all():
        idx = np.maximum.accumulate(np.where(valid, np.arange(T), -1))
        R = np.where((idx >= 0)[:, None, None], R[np.maximum(idx, 0)], I)
    return R


def _half_turn(e: np.ndarray) -> np.ndarray:
    """A 180-degree rotation about an axis orthogonal to e (about y when possible)."""
    y = np.array([0.0, 1.0, 0.0])
    axis = y - (y @ e) * e
    if np.linalg.norm(axis) < 1e-6:
        axis = np.array([1.0, 0.0, 0.0]) - e[0] * e
    axis /= np.linalg.norm(axis)
    return 2.0 * np.outer(axis, axis) - np.eye(3)


def rotate(positions: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Apply R_t to every joint of frame t: p' = R_t p (R of shape (T,3,3) or (3,3))."""
    P = check_positions(positions)
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        return P @ R.T
    return np.einsum("tij,tkj->tki", R, P)


# --- 5. symmetrisation ---------------------------------------------------------------

def mirror(positions: np.ndarray, confidence: np.ndarray | None = None):
    """Mirror image about the plane x = 0 (orthogonal to the camera plane, through
    the torso) with left/right joints swapped (`skeleton.MIRROR`).

    Meant for torso-centred, rotated skeletons, where x = 0 is the body's
    sagittal plane. An involution: ``mirror(mirror(P)) == P``.

    Returns the mirrored positions, or ``(positions, confidence)`` with the
    confidence columns swapped the same way when ``confidence`` is given.
    """
    P = check_positions(positions)
    out = P[:, MIRROR].copy()
    out[..., 0] *= -1.0
    if confidence is None:
        return out
    C = _check_confidence(confidence, P.shape[0])
    return out, C[:, MIRROR].copy()


_mirror = mirror  # `preprocess` has a keyword of the same name


# --- the chain -----------------------------------------------------------------------

def preprocess(seq: Sequence, *, mirror: bool = False, fill: bool = False, fill_mode: str = "sequence",
               height_mode: str = "sequence", calibration_frames: int = CALIBRATION_FRAMES,
               height: float | None = None) -> np.ndarray:
    """The full chain of Sect. 3.1 for one sequence: float64 (T, 15, 3), torso at the
    origin, in units of the subject's height, torso plane facing the camera,
    optionally mirrored.

    ``fill=False`` skips `fill_untracked` and keeps whatever the file holds at
    zero-confidence joints. In CAD-60 those are not zeros or frozen values but
    OpenNI's inferred positions: they move every frame (median step 7 mm vs
    4 mm when tracked) and keep plausible bone lengths, e.g. the writing hand
    of "writing on whiteboard", never confident for 2 of 4 subjects, moves
    4-7 cm (std) relative to the torso. They are kept by default, since they
    carry the motion (8 points of precision on CAD-60's Approach I); ``fill=True``
    holds the last confident position instead (or the torso when never confident).
    Either way the rotation ignores frames whose torso or hips are not confident.

    Causal variants (each frame then depends on the frames up to it only, as
    in `recognizer.online`): ``fill_mode="causal"`` is ``fill_untracked(...,
    causal=True)``; ``height_mode="calibration"`` divides frame t by
    `calibration_heights` h_t (the height over frames 0..min(t, n-1), n =
    ``calibration_frames``) instead of the height of the whole sequence;
    ``height`` (a positive number) fixes h for every frame, overriding
    ``height_mode``.
    """
    if fill_mode not in FILL_MODES:
        raise ValueError(f"fill_mode must be one of {FILL_MODES}, got {fill_mode!r}")
    if height_mode not in HEIGHT_MODES:
        raise ValueError(f"height_mode must be one of {HEIGHT_MODES}, got {height_mode!r}")
    conf = seq.confidence
    if fill:
        P = fill_untracked(seq.positions, conf, causal=fill_mode == "causal")
    else:
        P = check_positions(seq.positions).copy()
    if height is not None:
        h = float(height)
    elif height_mode == "calibration":
        h = calibration_heights(P, conf, calibration_frames, raw=seq.positions)
    else:
        h = height_or_raw(P, conf, seq.positions)
    P = normalize(translate(P), h)
    P = rotate(P, torso_rotations(P, conf))
    if mirror:
        P = _mirror(P)
    return np.ascontiguousarray(P, dtype=np.float64)
