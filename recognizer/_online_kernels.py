"""Numba kernels of the streaming recognizer (see `recognizer.online`).

The whole state of a stream is one float64 vector ``S`` (layout below: scalar
parameters and counters first, then fixed-size blocks). A frame costs two
kernel calls with two or three array arguments, `stage1` (fill, preprocessing,
the cosines of the projected angles) and `stage2` (features, key poses,
windows), with ``numpy.arccos`` of the 36 cosines in between: numpy's SIMD
arccos and libm's (which numba calls) differ in the last bit for ~10% of
arguments, and near 0 or pi that is enough to move a window's features across
a split of the forest. Each step reproduces, for one frame,
the arithmetic of the offline code it mirrors, in the same order where that
order is visible (`preprocess.translate` / `normalize` / `torso_rotations` /
`rotate`, `features.projected_angles` / `triangle_normals` / `velocities` /
`angular_velocities` / `kinetic_energy`, `selection.key_poses` with
`adaptive_threshold` / `running_bound`, `selection.windows_from_key_poses`,
`features.MinMaxNormalizer.transform`), so the two agree to rounding (sums the
offline code leaves to numpy, e.g. the energy's einsum, may be added in another
order).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .features import NORMAL_EPS, SEGMENT_EPS
from .skeleton import ANGLE_TRIPLETS, J, NORMAL_TRIPLETS, PROJECTIONS, VELOCITY_JOINTS

_TORSO = J["TORSO"]
_LHIP = J["L_HIP"]
_RHIP = J["R_HIP"]
_NJ = 15
_ANG = np.ascontiguousarray(ANGLE_TRIPLETS)
_NRM = np.ascontiguousarray(NORMAL_TRIPLETS)
_VJ = np.ascontiguousarray(VELOCITY_JOINTS)
_PROJ = np.ascontiguousarray(PROJECTIONS)
_NA = 3 * ANGLE_TRIPLETS.shape[0]        # 36 angles
_NN = 3 * NORMAL_TRIPLETS.shape[0]       # 24 normal components
_NV = 3 * VELOCITY_JOINTS.shape[0]       # 36 velocities
_NS = _NA + _NN                          # 60 static features
_ND = _NV + _NA                          # 72 dynamic features
N_FEATURES = 2 * _NS + 2 * _ND           # 264
N_ANGLES = _NA

# --- layout of S ----------------------------------------------------------------
# parameters
FPS = 0
E_MIN = 1          # fixed threshold (ignored when ADAPTIVE)
ADAPTIVE = 2       # 1.0: E_min_t = AFAC * mean(E_0..E_{t-1})
AFAC = 3
EUFAC = 4          # E_u_t = EUFAC * mean(E_0..E_{t-1})
UNITS = 5          # 0 frame-time, 1 per-frame, 2 per-second
FILL = 6           # 1.0: causal fill of zero-confidence joints
H = 7              # current height (set by the caller)
NORM = 8           # 1.0: min-max normalise the window features
# counters / flags
T = 9              # frames processed
ARMED = 10
NKP = 11           # key poses found
LASTKP = 12        # frame of the last key pose (-1: none)
SUME = 13          # E_0 + ... + E_{t-1}
NE = 14            # number of energies in SUME
LAST_E = 15        # energy of the last frame
_NSCALAR = 16

_o = _NSCALAR
EVER = _o; _o += _NJ            # 1.0 once the joint has been confident (fill)
HELD = _o; _o += 3 * _NJ        # last confident raw position (fill)
FILLED = _o; _o += 3 * _NJ      # filled raw frame (scratch)
PREV = _o; _o += 3 * _NJ        # preprocessed previous frame
CUR = _o; _o += 3 * _NJ         # preprocessed current frame
RV = _o; _o += 9                # rotation of the last valid frame (row-major)
THETA = _o; _o += _NA           # angles of the previous frame (the held values)
COS = _o; _o += _NA             # clipped cosines of the current frame's angles
ACOS = _o; _o += _NA            # their arccos, computed by numpy between the two stages
VALID = _o; _o += _NA           # 1.0 where the current angle is defined
NORMALS = _o; _o += _NN         # normals of the previous frame (the held values)
STATIC = _o; _o += _NS          # static features of the current frame
STATIC0 = _o; _o += _NS         # ... of frame 0
STATIC_KP = _o; _o += _NS       # ... of the last key pose
DYN = _o; _o += _ND             # dynamic features of the current frame
PDYN = _o; _o += _ND            # ... of the previous frame
DMAX = _o; _o += _ND            # running max / min since the last key pose
DMIN = _o; _o += _ND
GMAX = _o; _o += _ND            # running max / min over frames 1..t-1 (fallback window)
GMIN = _o; _o += _ND
X = _o; _o += N_FEATURES        # features of the window that closed
XN = _o; _o += N_FEATURES       # the same, normalised (what the forest sees)
LO = _o; _o += N_FEATURES       # normaliser: column minima
SPAN = _o; _o += N_FEATURES     # normaliser: max - min
SIZE = _o

# return codes of `stage2` (bit flags) and `fill_stage1` (BAD_INPUT or 0)
KP_NOW = 1         # the current frame is a key pose
KP_FRAME0 = 2      # frame 0 was found (now, at frame 1) to be a key pose
WINDOW = 4         # a window closed: S[X:X+264] / S[XN:XN+264] hold its features
BAD_INPUT = -1     # non-finite position or confidence outside [0, 1]: nothing changed


def new_state(fps, e_min, adaptive, adaptive_factor, e_u_factor, units, fill, lo=None, span=None):
    """A fresh state vector for a stream."""
    S = np.zeros(SIZE)
    S[FPS] = fps
    S[E_MIN] = e_min
    S[ADAPTIVE] = 1.0 if adaptive else 0.0
    S[AFAC] = adaptive_factor
    S[EUFAC] = e_u_factor
    S[UNITS] = units
    S[FILL] = 1.0 if fill else 0.0
    S[H] = 1.0
    if lo is not None:
        S[NORM] = 1.0
        S[LO:LO + N_FEATURES] = lo
        S[SPAN:SPAN + N_FEATURES] = span
    reset_state(S)
    return S


def reset_state(S):
    """Forget the stream (parameters and normaliser kept)."""
    S[T:SIZE if S[NORM] == 0.0 else LO] = 0.0
    S[ARMED] = 1.0
    S[LASTKP] = -1.0
    S[RV + 0] = S[RV + 4] = S[RV + 8] = 1.0       # identity before the first valid frame
    S[THETA:THETA + _NA] = np.pi / 2               # angle undefined so far: pi/2
    S[DMAX:DMAX + _ND] = -np.inf
    S[DMIN:DMIN + _ND] = np.inf
    S[GMAX:GMAX + _ND] = -np.inf
    S[GMIN:GMIN + _ND] = np.inf


@njit(cache=True, nogil=True)
def _check(frame, conf):
    for j in range(_NJ):
        c = conf[j]
        if not (c >= 0.0 and c <= 1.0):
            return False
        for d in range(3):
            if not np.isfinite(frame[j, d]):
                return False
    return True


@njit(cache=True, nogil=True)
def _fill(S, frame, conf):
    """Causal `fill_untracked` of one frame into S[FILLED] (or a plain copy)."""
    if S[FILL] == 0.0:
        for j in range(_NJ):
            for d in range(3):
                S[FILLED + 3 * j + d] = frame[j, d]
        return
    for j in range(_NJ):
        if conf[j] > 0.0:
            S[EVER + j] = 1.0
            for d in range(3):
                S[HELD + 3 * j + d] = frame[j, d]
    for d in range(3):
        S[FILLED + 3 * _TORSO + d] = S[HELD + 3 * _TORSO + d] if S[EVER + _TORSO] != 0.0 else frame[_TORSO, d]
    for j in range(_NJ):
        if j == _TORSO:
            continue
        for d in range(3):
            S[FILLED + 3 * j + d] = S[HELD + 3 * j + d] if S[EVER + j] != 0.0 else S[FILLED + 3 * _TORSO + d]


@njit(cache=True, nogil=True)
def fill_frame(S, frame, conf):
    """Check and fill one frame into S[FILLED] (updating the held positions);
    False, with nothing changed, on bad input."""
    if not _check(frame, conf):
        return False
    _fill(S, frame, conf)
    return True


@njit(cache=True, nogil=True)
def _norm3(a, b, c):
    return np.sqrt(a * a + b * b + c * c)


@njit(cache=True, nogil=True)
def _rotation(S, conf):
    """`torso_rotations` of the current (translated, normalised) frame in S[CUR]:
    updates S[RV] when the frame is valid, else keeps the last valid rotation."""
    lx, ly, lz = S[CUR + 3 * _LHIP], S[CUR + 3 * _LHIP + 1], S[CUR + 3 * _LHIP + 2]
    rx, ry, rz = S[CUR + 3 * _RHIP], S[CUR + 3 * _RHIP + 1], S[CUR + 3 * _RHIP + 2]
    tx, ty, tz = S[CUR + 3 * _TORSO], S[CUR + 3 * _TORSO + 1], S[CUR + 3 * _TORSO + 2]
    ax, ay, az = lx - tx, ly - ty, lz - tz
    bx, by, bz = rx - tx, ry - ty, rz - tz
    n0 = ay * bz - az * by
    n1 = az * bx - ax * bz
    n2 = ax * by - ay * bx
    norm = _norm3(n0, n1, n2)
    la = _norm3(ax, ay, az)
    lb = _norm3(bx, by, bz)
    valid = (norm > 1e-6 * la * lb) and (norm > 1e-18) and np.isfinite(norm)
    valid = valid and conf[_TORSO] > 0.0 and conf[_LHIP] > 0.0 and conf[_RHIP] > 0.0
    if not valid:
        return
    p0, p1, p2 = n0 / norm, n1 / norm, n2 / norm
    c = min(max(p2, -1.0), 1.0)               # pi . e with e = (0, 0, 1)
    cr0, cr1 = p1, -p0                        # pi x e = (p1, -p0, 0)
    s = np.sqrt(cr0 * cr0 + cr1 * cr1 + 0.0)
    if s > 1e-12:
        x0, x1, x2 = cr0 / s, cr1 / s, 0.0 / s
        u = 1.0 - c
        # R = I c + A s + (1 - c) x x^T, A the skew matrix of x (Eq. 3.6)
        S[RV + 0] = (c + s * 0.0) + u * x0 * x0
        S[RV + 1] = (0.0 + s * -x2) + u * x0 * x1
        S[RV + 2] = (0.0 + s * x1) + u * x0 * x2
        S[RV + 3] = (0.0 + s * x2) + u * x1 * x0
        S[RV + 4] = (c + s * 0.0) + u * x1 * x1
        S[RV + 5] = (0.0 + s * -x0) + u * x1 * x2
        S[RV + 6] = (0.0 + s * -x1) + u * x2 * x0
        S[RV + 7] = (0.0 + s * x0) + u * x2 * x1
        S[RV + 8] = (c + s * 0.0) + u * x2 * x2
    else:
        sign = 1.0 if c > 0.0 else -1.0       # identity, or half turn about y
        for k in range(9):
            S[RV + k] = 0.0
        S[RV + 0] = sign
        S[RV + 4] = 1.0
        S[RV + 8] = sign


@njit(cache=True, nogil=True)
def _cosines(S):
    """S[COS]: clipped law-of-cosines values of the projected angles (Eq. 3.8) of
    the preprocessed frame S[CUR]; S[VALID]: 1.0 where both segments are long enough."""
    C = CUR
    for i in range(_ANG.shape[0]):
        a, b, c = _ANG[i, 0], _ANG[i, 1], _ANG[i, 2]
        for k in range(3):
            p, q = _PROJ[k, 0], _PROJ[k, 1]
            dp = S[C + 3 * a + p] - S[C + 3 * b + p]
            dq = S[C + 3 * a + q] - S[C + 3 * b + q]
            ab = np.sqrt(dp * dp + dq * dq)
            dp = S[C + 3 * b + p] - S[C + 3 * c + p]
            dq = S[C + 3 * b + q] - S[C + 3 * c + q]
            bc = np.sqrt(dp * dp + dq * dq)
            dp = S[C + 3 * a + p] - S[C + 3 * c + p]
            dq = S[C + 3 * a + q] - S[C + 3 * c + q]
            ac = np.sqrt(dp * dp + dq * dq)
            m = 3 * i + k
            if ab > SEGMENT_EPS and bc > SEGMENT_EPS:
                cs = (ab * ab + bc * bc - ac * ac) / (2.0 * ab * bc)
                S[VALID + m] = 1.0
            else:
                cs = 0.0                  # undefined angle: held from the previous frame
                S[VALID + m] = 0.0
            S[COS + m] = min(max(cs, -1.0), 1.0)


@njit(cache=True, nogil=True)
def _features(S, first):
    """Static (S[STATIC]) and dynamic (S[DYN]) features of the preprocessed frame
    S[CUR] (previous frame: S[PREV], S[THETA], S[NORMALS]; angles: S[ACOS] where
    S[VALID]); returns its energy before units (1/2 sum of squared per-frame
    displacements)."""
    fps = S[FPS]
    C = CUR
    # projected angles (Eq. 3.8), held when undefined
    for m in range(_NA):
        old = S[THETA + m]
        th = S[ACOS + m] if S[VALID + m] != 0.0 else old
        S[STATIC + m] = th
        S[DYN + _NV + m] = 0.0 if first else (th - old) * fps
        S[THETA + m] = th
    # triangle normals (Eq. 3.9), held when degenerate
    for i in range(_NRM.shape[0]):
        a, b, c = _NRM[i, 0], _NRM[i, 1], _NRM[i, 2]
        u0 = S[C + 3 * a] - S[C + 3 * b]
        u1 = S[C + 3 * a + 1] - S[C + 3 * b + 1]
        u2 = S[C + 3 * a + 2] - S[C + 3 * b + 2]
        w0 = S[C + 3 * a] - S[C + 3 * c]
        w1 = S[C + 3 * a + 1] - S[C + 3 * c + 1]
        w2 = S[C + 3 * a + 2] - S[C + 3 * c + 2]
        n0 = u1 * w2 - u2 * w1
        n1 = u2 * w0 - u0 * w2
        n2 = u0 * w1 - u1 * w0
        nn = _norm3(n0, n1, n2)
        if nn > NORMAL_EPS:
            S[NORMALS + 3 * i] = n0 / nn
            S[NORMALS + 3 * i + 1] = n1 / nn
            S[NORMALS + 3 * i + 2] = n2 / nn
        for d in range(3):
            S[STATIC + _NA + 3 * i + d] = S[NORMALS + 3 * i + d]
    # velocities (Eq. 3.12) and the kinetic energy (Eq. 3.19)
    e = 0.0
    if first:
        for m in range(_NV):
            S[DYN + m] = 0.0
    else:
        for i in range(_VJ.shape[0]):
            j = _VJ[i]
            for d in range(3):
                S[DYN + 3 * i + d] = (S[C + 3 * j + d] - S[PREV + 3 * j + d]) * fps
        for m in range(3 * _NJ):
            dd = S[C + m] - S[PREV + m]
            e += dd * dd
    return 0.5 * e


@njit(cache=True, nogil=True)
def _window_features(S, a_off, use_g, single):
    """S[X] = [static at a | dyn max | dyn min | static now]; then S[XN]."""
    for m in range(_NS):
        S[X + m] = S[a_off + m]
        S[X + _NS + 2 * _ND + m] = S[STATIC + m]
    for m in range(_ND):
        if single >= 0:
            hi = lo = S[single + m]
        elif use_g:
            hi, lo = S[GMAX + m], S[GMIN + m]
        else:
            hi, lo = S[DMAX + m], S[DMIN + m]
        S[X + _NS + m] = hi
        S[X + _NS + _ND + m] = lo
    if S[NORM] != 0.0:
        for m in range(N_FEATURES):
            span = S[SPAN + m]
            S[XN + m] = (S[X + m] - S[LO + m]) / span if span > 0 else 0.0
    else:
        for m in range(N_FEATURES):
            S[XN + m] = S[X + m]


@njit(cache=True, nogil=True)
def _key_pose(S, e):
    """Hysteresis detector (`selection.key_poses`) at frame t of energy e; True
    when t is a key pose. E_min / E_u from the mean of the previous energies."""
    ne = S[NE]
    if S[ADAPTIVE] != 0.0:
        thr = -np.inf if ne == 0.0 else S[AFAC] * S[SUME] / ne
    else:
        thr = S[E_MIN]
    e_u = np.inf if ne == 0.0 else S[EUFAC] * S[SUME] / ne
    kp = False
    if S[ARMED] != 0.0:
        if e < thr:
            kp = True
            S[ARMED] = 0.0
    elif e > e_u:
        S[ARMED] = 1.0
    S[SUME] += e
    S[NE] = ne + 1.0
    return kp


@njit(cache=True, nogil=True)
def stage1(S, conf):
    """The filled raw frame in S[FILLED] through preprocessing (height S[H]) into
    S[CUR], then the cosines of its angles (S[COS], S[VALID])."""
    h = S[H]
    # translate (Eq. 3.1) and normalise (Eq. 3.2)
    F = FILLED
    for j in range(_NJ):
        for d in range(3):
            S[CUR + 3 * j + d] = (S[F + 3 * j + d] - S[F + 3 * _TORSO + d]) / h
    # rotate (Eqs. 3.3-3.6): p' = R p. The terms are added in the order numpy's
    # einsum in `preprocess.rotate` adds them, (r0 q0 + r2 q2) + r1 q1, so the
    # positions are bit-identical (angles near 0 or pi, arccos's ill-conditioned
    # end, would turn a last-bit difference into ~1e-8 rad).
    _rotation(S, conf)
    for j in range(_NJ):
        q0, q1, q2 = S[CUR + 3 * j], S[CUR + 3 * j + 1], S[CUR + 3 * j + 2]
        for i in range(3):
            S[CUR + 3 * j + i] = (S[RV + 3 * i] * q0 + S[RV + 3 * i + 2] * q2) + S[RV + 3 * i + 1] * q1
    _cosines(S)


@njit(cache=True, nogil=True)
def stage2(S):
    """Features (angles from S[ACOS]), energy and the key-pose detector of the frame
    prepared by `stage1`; returns the bit flags KP_NOW | KP_FRAME0 | WINDOW."""
    t = int(S[T])
    first = t == 0
    # fallback accumulators: frames 1 .. t-1 (while fewer than two key poses)
    if t >= 2 and S[NKP] < 2.0:
        for m in range(_ND):
            v = S[PDYN + m]
            if v > S[GMAX + m]:
                S[GMAX + m] = v
            if v < S[GMIN + m]:
                S[GMIN + m] = v
    e = _features(S, first)
    units = S[UNITS]
    if units == 0.0:
        e = e * S[FPS]
    elif units == 2.0:
        e = e * (S[FPS] * S[FPS])
    code = 0
    if first:
        for m in range(_NS):
            S[STATIC0 + m] = S[STATIC + m]
    else:
        if t == 1:
            # frame 0 has no backward difference: it takes frame 1's energy
            if _key_pose(S, e):
                for m in range(_NS):
                    S[STATIC_KP + m] = S[STATIC0 + m]
                for m in range(_ND):
                    S[DMAX + m] = -np.inf
                    S[DMIN + m] = np.inf
                S[LASTKP] = 0.0
                S[NKP] = 1.0
                code |= KP_FRAME0
        if _key_pose(S, e):
            if S[NKP] >= 1.0:
                _window_features(S, STATIC_KP, False, -1)
                code |= WINDOW
            for m in range(_NS):
                S[STATIC_KP + m] = S[STATIC + m]
            for m in range(_ND):
                S[DMAX + m] = -np.inf
                S[DMIN + m] = np.inf
            S[LASTKP] = t
            S[NKP] += 1.0
            code |= KP_NOW
        else:
            for m in range(_ND):
                v = S[DYN + m]
                if v > S[DMAX + m]:
                    S[DMAX + m] = v
                if v < S[DMIN + m]:
                    S[DMIN + m] = v
    S[LAST_E] = e
    for m in range(3 * _NJ):
        S[PREV + m] = S[CUR + m]
    for m in range(_ND):
        S[PDYN + m] = S[DYN + m]
    S[T] = t + 1
    return code


@njit(cache=True, nogil=True)
def fill_stage1(S, frame, conf):
    """Check, fill and `stage1`; BAD_INPUT without any change when a position is
    not finite or a confidence is outside [0, 1], else 0."""
    if not _check(frame, conf):
        return BAD_INPUT
    _fill(S, frame, conf)
    stage1(S, conf)
    return 0


@njit(cache=True, nogil=True)
def fallback_window(S):
    """The whole-stream window [0, T-1] of a stream with fewer than two key poses
    (`windows_from_key_poses` with fallback): static at frames 0 and T-1,
    dynamic max/min over frames 1..T-2 (T >= 3), frame 1 (T = 2) or frame 0 (T = 1)."""
    t = int(S[T])
    if t >= 3:
        _window_features(S, STATIC0, True, -1)
    else:
        _window_features(S, STATIC0, False, DYN)


# --- steady-rate (sliding) windows ------------------------------------------------
# A ring of the last W frames' [static (60) | dynamic (72)] features, optionally
# followed by the 8 per-frame global values of `selection.global_frame_features`;
# the window closing at frame t is [a, t], a = max(0, t - W + 1)
# (`selection.sliding_windows`).
RING_WIDTH = _NS + _ND
N_GLOBAL_FRAME = 8
N_GLOBAL = 12
_HEAD = J["HEAD"]
_NECK = J["NECK"]
_LFOOT = J["L_FOOT"]
_RFOOT = J["R_FOOT"]


@njit(cache=True, nogil=True)
def ring_push(S, ring):
    """Store the features of the frame `stage2` just processed (frame S[T] - 1); with a
    ring wider than RING_WIDTH also its global values (raw filled frame S[FILLED],
    height S[H]), term by term as `selection.global_frame_features`."""
    W = ring.shape[0]
    t = int(S[T]) - 1
    r = t % W
    for m in range(_NS):
        ring[r, m] = S[STATIC + m]
    for m in range(_ND):
        ring[r, _NS + m] = S[DYN + m]
    if ring.shape[1] > RING_WIDTH:
        g = RING_WIDTH
        h = S[H]
        F = FILLED
        fy = min(S[F + 3 * _LFOOT + 1], S[F + 3 * _RFOOT + 1])
        ring[r, g] = (S[F + 3 * _HEAD + 1] - fy) / h
        ax = S[F + 3 * _NECK] - (S[F + 3 * _LHIP] + S[F + 3 * _RHIP]) * 0.5
        ay = S[F + 3 * _NECK + 1] - (S[F + 3 * _LHIP + 1] + S[F + 3 * _RHIP + 1]) * 0.5
        az = S[F + 3 * _NECK + 2] - (S[F + 3 * _LHIP + 2] + S[F + 3 * _RHIP + 2]) * 0.5
        norm = np.sqrt(ax * ax + ay * ay + az * az)
        ring[r, g + 1] = ay / norm if norm > 1e-12 else 0.0
        ring[r, g + 2] = (S[F + 3 * _HEAD + 1] - S[F + 3 * _TORSO + 1]) / h
        for d in range(3):
            ring[r, g + 3 + d] = S[F + 3 * _TORSO + d] / h
        if t == 0:
            ring[r, g + 6] = 0.0
            ring[r, g + 7] = 0.0
        else:
            q = (t - 1) % W
            dx = ring[r, g + 3] - ring[q, g + 3]
            dy = ring[r, g + 4] - ring[q, g + 4]
            dz = ring[r, g + 5] - ring[q, g + 5]
            ring[r, g + 6] = dy * S[FPS]
            ring[r, g + 7] = np.sqrt(dx * dx + dz * dz) * S[FPS]


@njit(cache=True, nogil=True)
def _slide_range(t, W):
    """[s, e) of `selection._dynamic_range` for the window [max(0, t - W + 1), t]."""
    a = max(0, t - W + 1)
    if t - a >= 2:
        return a, a + 1, t
    s = max(a, 1)
    if s <= t:
        return a, s, t + 1
    return a, a, t + 1


@njit(cache=True, nogil=True)
def _window_maxmin(ring, c0, n, s, e, out, o_hi, o_lo):
    """Max and min over ring frames [s, e) of columns c0 .. c0 + n - 1 into ``out[o_hi + m]`` / ``out[o_lo + m]``."""
    R = ring.shape[0]
    for m in range(n):
        hi = -np.inf
        lo = np.inf
        for f in range(s, e):
            v = ring[f % R, c0 + m]
            if v > hi:
                hi = v
            if v < lo:
                lo = v
        out[o_hi + m] = hi
        out[o_lo + m] = lo


@njit(cache=True, nogil=True)
def _torso_motion(ring, g, a, t, s, e, out, b):
    """Torso motion from frame a to t into ``out[b:b + 6]``: vertical displacement, horizontal
    displacement, then max and min of the two torso speeds over frames [s, e) (ring columns
    from ``g``: 3-5 torso x/y/z, 6-7 the speeds)."""
    R = ring.shape[0]
    ra = a % R
    rt = t % R
    out[b] = ring[rt, g + 4] - ring[ra, g + 4]
    dx = ring[rt, g + 3] - ring[ra, g + 3]
    dz = ring[rt, g + 5] - ring[ra, g + 5]
    out[b + 1] = np.sqrt(dx * dx + dz * dz)
    _window_maxmin(ring, g + 6, 2, s, e, out, b + 2, b + 4)


@njit(cache=True, nogil=True)
def slide_features(S, ring, W, out):
    """Features of the window [max(0, t - W + 1), t] closing at the current frame t
    into ``out[:264]`` (or [:276] with the global values; the ring holds at least the
    last W frames): static at both ends, dynamic max/min over
    `selection._dynamic_range`, then the 12 global features."""
    R = ring.shape[0]
    t = int(S[T]) - 1
    a, s, e = _slide_range(t, W)
    ra = a % R
    rt = t % R
    for m in range(_NS):
        out[m] = ring[ra, m]
        out[_NS + 2 * _ND + m] = ring[rt, m]
    _window_maxmin(ring, _NS, _ND, s, e, out, _NS, _NS + _ND)
    if ring.shape[1] > RING_WIDTH:
        g = RING_WIDTH
        o = N_FEATURES
        for k in range(3):
            out[o + k] = ring[ra, g + k]
            out[o + 9 + k] = ring[rt, g + k]
        _torso_motion(ring, g, a, t, s, e, out, o + 3)


@njit(cache=True, nogil=True)
def context_features(S, ring, C, out, o, dynamic):
    """Context features (`selection.StreamConfig.context`) of the window
    [max(0, t - C + 1), t] into ``out[o:]``: max then min of the 72 dynamic features
    over its `_dynamic_range`; with the global values, then the torso's dy and dh over
    it and the max / min of its two speeds (as `selection._context_features`);
    ``dynamic`` False: the global ones only, from ``out[o]``."""
    t = int(S[T]) - 1
    a, s, e = _slide_range(t, C)
    nd = _ND if dynamic else 0
    _window_maxmin(ring, _NS, nd, s, e, out, o, o + _ND)
    if ring.shape[1] > RING_WIDTH:
        g = RING_WIDTH
        _torso_motion(ring, g, a, t, s, e, out, o + 2 * nd)
