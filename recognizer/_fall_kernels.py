"""Numba kernels of the fall detector (see `recognizer.falls`).

A stream's whole state is one float64 vector ``S`` (layout below), the
thresholds one float64 vector ``P`` (`recognizer.falls.FallParams.to_array`
order). `step` processes one frame; `run` loops `step` over a sequence, so
``run`` and a loop of ``push`` calls execute the very same arithmetic
(no fastmath: bit-identical results).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .skeleton import J

_HEAD = J["HEAD"]
_NECK = J["NECK"]
_TORSO = J["TORSO"]
_LHIP = J["L_HIP"]
_RHIP = J["R_HIP"]
_LFOOT = J["L_FOOT"]
_RFOOT = J["R_FOOT"]
_NJ = 15

# --- layout of P (the order of FallParams' fields) ---------------------------------
P_DOWN = 0           # trunk height (m above the floor) under which the person is down
P_HYST = 1           # ... and over which (+ this) they are up again
P_HEAD = 2           # head height (m) under which a low trunk counts as down whatever its axis
P_AXIS = 3           # body axis angle (deg from up) over which a low trunk counts as down
P_IMPACT = 4         # downward trunk speed (m/s) that marks an impact
P_WINDOW = 5         # s: an impact this long before going down still counts
P_CONFIRM = 6        # s down after an impact before the alarm is confirmed
P_LONGLIE = 7        # s down without an impact before the alarm is confirmed
P_STILL = 8          # trunk speed (m/s) under which the person counts as lying still
P_HEADFLOOR = 9      # head height (m) under which a tilted body is down whatever the trunk height
P_HEADIMPACT = 10    # downward head speed (m/s) that marks an impact
P_SMOOTH = 11        # s: time constant of the position smoothing
P_GATE = 12          # deg: standing-straight gate for the up / floor estimates
P_UPTAU = 13         # s: time constant of the up estimate
P_FLOORTAU = 14      # s: time constant of the floor estimate
P_CALIB = 15         # floor samples needed before the detector is armed
P_SLUMPTRUNK = 16    # trunk height (m) under which a body is slumped (after a tilted impact: down)
P_SLUMPHEAD = 17     # head height (m) under which a body is slumped
P_TILTDEG = 18       # deg: body axis over which a fast head descent is a tilted impact
P_TILTSPEED = 19     # downward head speed (m/s) of a tilted impact
P_TILTTRUNK = 20     # downward trunk speed (m/s) of a tilted impact
P_BACKDEG = 21       # deg: backward lean over which a fast descent of head and trunk is a backward impact
P_BACKTRUNKSPEED = 22  # downward trunk speed (m/s) of a backward impact (the head's: P_TILTSPEED)
P_BACKTRUNK = 23     # trunk height (m) under which a body is slumped after a backward impact
P_BACKHEAD = 24      # head height (m) under which a body is slumped after a backward impact
N_PARAMS = 25

# --- layout of S -------------------------------------------------------------------
N = 0                # frames processed
UX = 1               # up direction (unit, sensor frame)
UY = 2
UZ = 3
NUP = 4              # up samples accepted
FLOOR = 5            # floor level along up (m): up . FP
NFLOOR = 6           # floor samples accepted
TPREV = 7            # time of the previous frame
CX = 8               # smoothed trunk centre (3)
HX = 11              # smoothed head (3)
AX = 14              # smoothed body axis, mid-hips -> neck (3)
HS = 17              # smoothed trunk height of the previous frame (nan: none)
VS = 18              # smoothed vertical speed of the trunk (m/s)
SPEED = 19           # smoothed trunk speed (m/s)
LASTFAST = 20        # time of the last frame with vs < -impact speed
DOWN = 21            # 1.0 while down
DOWNSINCE = 22       # time the current down episode began
CONFIRMED = 23       # 1.0 while the confirmed alarm holds
ARMED = 24           # 1.0 when the last frame was processed armed
FP = 25              # a point of the floor (3): the feet's running mean, steps clipped along up
VH = 28              # smoothed vertical speed of the head (m/s)
HHS = 29             # head height of the previous frame (nan: none)
LASTTILT = 30        # time of the last tilted impact (fast head descent with the body tilted)
SLUMPED = 31         # 1.0 / 2.0 while the current down episode holds by the slumped / slumped-back rule
LX = 32              # smoothed hip line, left hip -> right hip (3)
LASTBACK = 35        # time of the last backward impact (fast descent of head and trunk, leaning back)
SIZE = 36

# signals written per frame into ``sig``
SIG_HEAD = 0         # head height above the floor (m)
SIG_TORSO = 1        # trunk-centre height above the floor (m)
SIG_VSPEED = 2       # vertical speed of the trunk (m/s, + up)
SIG_AXIS = 3         # body axis angle from up (deg)
SIG_SPEED = 4        # trunk speed (m/s)
SIG_FLOOR = 5        # floor level along up (m, sensor frame)
SIG_HVSPEED = 6      # vertical speed of the head (m/s, + up)
SIG_BACK = 7         # backward lean of the body axis in the sagittal plane (deg; + backward, - forward)
N_SIGNALS = 8

BAD_INPUT = -1


def new_state() -> np.ndarray:
    S = np.zeros(SIZE)
    reset_state(S)
    return S


def reset_state(S: np.ndarray) -> None:
    S[:] = 0.0
    S[UY] = 1.0
    S[HS] = np.nan
    S[HHS] = np.nan
    S[TPREV] = np.nan
    S[LASTFAST] = -np.inf
    S[LASTTILT] = -np.inf
    S[LASTBACK] = -np.inf
    S[DOWNSINCE] = np.inf


@njit(cache=True, nogil=True)
def _angle_deg(vx, vy, vz, ux, uy, uz):
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    if n < 1e-9:
        return 90.0
    c = (vx * ux + vy * uy + vz * uz) / n
    if c > 1.0:
        c = 1.0
    elif c < -1.0:
        c = -1.0
    return math.degrees(math.acos(c))


@njit(cache=True, nogil=True)
def step(S, P, positions, confidence, i, t, signals):
    """Frame ``i`` of (T, 15, 3) ``positions`` / (T, 15) ``confidence`` at time ``t``: update ``S``,
    write the signals into ``signals[i]``; returns 0 / 1 / 2 (or BAD_INPUT).

    Whole arrays and an index (no per-frame views: a view costs reference counting)."""
    for j in range(_NJ):
        c = confidence[i, j]
        if not (c >= 0.0 and c <= 1.0):
            return BAD_INPUT
        for d in range(3):
            if not np.isfinite(positions[i, j, d]):
                return BAD_INPUT
    if not np.isfinite(t):
        return BAD_INPUT
    if S[N] > 0 and t < S[TPREV]:
        return BAD_INPUT

    # time step and smoothing factor
    if S[N] == 0:
        dt = 0.0
        a = 1.0
    else:
        dt = t - S[TPREV]
        if dt > 1.0:
            dt = 1.0
        a = 1.0 - math.exp(-dt / P[P_SMOOTH])
    S[TPREV] = t
    S[N] += 1.0

    # raw points
    mhx = 0.5 * (positions[i, _LHIP, 0] + positions[i, _RHIP, 0])
    mhy = 0.5 * (positions[i, _LHIP, 1] + positions[i, _RHIP, 1])
    mhz = 0.5 * (positions[i, _LHIP, 2] + positions[i, _RHIP, 2])
    cx = (positions[i, _TORSO, 0] + 2.0 * mhx) / 3.0
    cy = (positions[i, _TORSO, 1] + 2.0 * mhy) / 3.0
    cz = (positions[i, _TORSO, 2] + 2.0 * mhz) / 3.0
    axx = positions[i, _NECK, 0] - mhx
    axy = positions[i, _NECK, 1] - mhy
    axz = positions[i, _NECK, 2] - mhz

    # smoothing (exponential, time constant P_SMOOTH)
    pcx, pcy, pcz = S[CX], S[CX + 1], S[CX + 2]
    S[CX] += a * (cx - S[CX])
    S[CX + 1] += a * (cy - S[CX + 1])
    S[CX + 2] += a * (cz - S[CX + 2])
    for d in range(3):
        S[HX + d] += a * (positions[i, _HEAD, d] - S[HX + d])
    S[AX] += a * (axx - S[AX])
    S[AX + 1] += a * (axy - S[AX + 1])
    S[AX + 2] += a * (axz - S[AX + 2])
    for d in range(3):
        S[LX + d] += a * (positions[i, _RHIP, d] - positions[i, _LHIP, d] - S[LX + d])
    if dt > 0.0:
        ddx = S[CX] - pcx
        ddy = S[CX + 1] - pcy
        ddz = S[CX + 2] - pcz
        sp = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz) / dt
        S[SPEED] += a * (sp - S[SPEED])

    ux, uy, uz = S[UX], S[UY], S[UZ]

    # up estimate: the feet -> neck line of a person standing straight
    mfx = 0.5 * (positions[i, _LFOOT, 0] + positions[i, _RFOOT, 0])
    mfy = 0.5 * (positions[i, _LFOOT, 1] + positions[i, _RFOOT, 1])
    mfz = 0.5 * (positions[i, _LFOOT, 2] + positions[i, _RFOOT, 2])
    gate = P[P_GATE]
    trunk_up = _angle_deg(axx, axy, axz, ux, uy, uz) < gate
    legs_up = _angle_deg(mhx - mfx, mhy - mfy, mhz - mfz, ux, uy, uz) < gate
    feet_ok = confidence[i, _LFOOT] > 0.0 or confidence[i, _RFOOT] > 0.0
    if trunk_up and legs_up and dt > 0.0:
        sx = positions[i, _NECK, 0] - mfx
        sy = positions[i, _NECK, 1] - mfy
        sz = positions[i, _NECK, 2] - mfz
        n = math.sqrt(sx * sx + sy * sy + sz * sz)
        if n > 0.5:
            w = 1.0 / (S[NUP] + 2.0)
            wt = 1.0 - math.exp(-dt / P[P_UPTAU])
            if wt > w:
                w = wt
            ux += w * (sx / n - ux)
            uy += w * (sy / n - uy)
            uz += w * (sz / n - uz)
            nu = math.sqrt(ux * ux + uy * uy + uz * uz)
            ux /= nu
            uy /= nu
            uz /= nu
            S[UX], S[UY], S[UZ] = ux, uy, uz
            S[NUP] += 1.0

    # floor estimate: the lower tracked foot when the hips are well above it (standing, walking,
    # sitting on a seat; not lying, not sitting on the floor); with no foot tracked, the lower
    # foot estimate, only while standing straight
    lo = np.inf
    lf = -1
    for f in (_LFOOT, _RFOOT):
        if confidence[i, f] > 0.0:
            h = positions[i, f, 0] * ux + positions[i, f, 1] * uy + positions[i, f, 2] * uz
            if h < lo:
                lo = h
                lf = f
    if not feet_ok and trunk_up and legs_up:
        for f in (_LFOOT, _RFOOT):
            h = positions[i, f, 0] * ux + positions[i, f, 1] * uy + positions[i, f, 2] * uz
            if h < lo:
                lo = h
                lf = f
    hip_h = mhx * ux + mhy * uy + mhz * uz
    if lf >= 0 and hip_h - lo > 0.3:
        if S[NFLOOR] == 0:
            for d in range(3):
                S[FP + d] = positions[i, lf, d]
        else:
            w = 1.0 / (S[NFLOOR] + 1.0)
            wt = 1.0 - math.exp(-dt / P[P_FLOORTAU]) if dt > 0.0 else 0.0
            if wt > w:
                w = wt
            ex = positions[i, lf, 0] - S[FP]
            ey = positions[i, lf, 1] - S[FP + 1]
            ez = positions[i, lf, 2] - S[FP + 2]
            e = ex * ux + ey * uy + ez * uz           # the step along up is clipped to 0.1 m
            c = e
            if c > 0.1:
                c = 0.1
            elif c < -0.1:
                c = -0.1
            S[FP] += w * (ex + (c - e) * ux)
            S[FP + 1] += w * (ey + (c - e) * uy)
            S[FP + 2] += w * (ez + (c - e) * uz)
        S[NFLOOR] += 1.0
    S[FLOOR] = S[FP] * ux + S[FP + 1] * uy + S[FP + 2] * uz

    # signals
    floor = S[FLOOR]
    hc = S[CX] * ux + S[CX + 1] * uy + S[CX + 2] * uz - floor
    hh = S[HX] * ux + S[HX + 1] * uy + S[HX + 2] * uz - floor
    axis = _angle_deg(S[AX], S[AX + 1], S[AX + 2], ux, uy, uz)
    if np.isfinite(S[HS]) and dt > 0.0:
        v = (hc - S[HS]) / dt
        S[VS] += a * (v - S[VS])
    S[HS] = hc
    if np.isfinite(S[HHS]) and dt > 0.0:
        vh = (hh - S[HHS]) / dt
        S[VH] += a * (vh - S[VH])
    S[HHS] = hh
    armed = S[NFLOOR] >= P[P_CALIB]
    if not armed:
        S[VS] = 0.0
        S[VH] = 0.0
    signals[i, SIG_HEAD] = hh
    signals[i, SIG_TORSO] = hc
    signals[i, SIG_VSPEED] = S[VS]
    signals[i, SIG_AXIS] = axis
    signals[i, SIG_SPEED] = S[SPEED]
    signals[i, SIG_FLOOR] = floor
    signals[i, SIG_HVSPEED] = S[VH]
    back = _back_lean(S, ux, uy, uz)
    signals[i, SIG_BACK] = back
    return decide(S, P, hh, hc, S[VS], S[VH], axis, S[SPEED], back, armed, t)


@njit(cache=True, nogil=True)
def _back_lean(S, ux, uy, uz):
    """Signed lean (deg) of the smoothed body axis in the sagittal plane: + backward, - forward, 0 when
    the hip line is too short to say where forward is. Forward is up x (left hip -> right hip) with
    the hip line taken across up (the OpenNI sensor frame: x right, y up, z away from the camera)."""
    lx, ly, lz = S[LX], S[LX + 1], S[LX + 2]
    c = lx * ux + ly * uy + lz * uz
    lx -= c * ux
    ly -= c * uy
    lz -= c * uz
    if math.sqrt(lx * lx + ly * ly + lz * lz) < 0.05:
        return 0.0
    fx = uy * lz - uz * ly
    fy = uz * lx - ux * lz
    fz = ux * ly - uy * lx
    nf = math.sqrt(fx * fx + fy * fy + fz * fz)
    a_f = (S[AX] * fx + S[AX + 1] * fy + S[AX + 2] * fz) / nf
    a_u = S[AX] * ux + S[AX + 1] * uy + S[AX + 2] * uz
    return math.degrees(math.atan2(-a_f, a_u))


@njit(cache=True, nogil=True)
def _down(P, hh, hc, axis, m, tilt):
    """Down with margins: trunk low and (tilted or head low), or head on the floor with the body tilted."""
    tilted = axis > P[P_AXIS] - tilt
    return (hc < P[P_DOWN] + m and (tilted or hh < P[P_HEAD] + m)) or (hh < P[P_HEADFLOOR] + m and tilted)


@njit(cache=True, nogil=True)
def _slumped(P, hh, hc, m, kind):
    """Slumped with margin ``m``: trunk and head both low (half reclined on the floor, against furniture);
    ``kind`` 1 after a tilted impact, 2 after a backward one (its own heights)."""
    if kind == 2:
        return hc < P[P_BACKTRUNK] + m and hh < P[P_BACKHEAD] + m
    return hc < P[P_SLUMPTRUNK] + m and hh < P[P_SLUMPHEAD] + m


@njit(cache=True, nogil=True)
def decide(S, P, hh, hc, vs, vh, axis, speed, back, armed, t):
    """The decision part of `step`: from one frame's signals (and ``S``'s decision block) to 0 / 1 / 2."""
    S[ARMED] = 1.0 if armed else 0.0
    if not armed:
        S[DOWN] = 0.0
        S[CONFIRMED] = 0.0
        S[DOWNSINCE] = np.inf
        S[LASTFAST] = -np.inf
        S[LASTTILT] = -np.inf
        S[LASTBACK] = -np.inf
        S[SLUMPED] = 0.0
        return 0

    # impact: a fast descent of the trunk or of the head
    if vs < -P[P_IMPACT] or vh < -P[P_HEADIMPACT]:
        S[LASTFAST] = t
    # tilted impact: head and trunk come down fast while the body axis is already tilted (a sit keeps it
    # upright, a bend to pick something up or a kneel to tie a shoe lowers the trunk slowly)
    if vh < -P[P_TILTSPEED] and vs < -P[P_TILTTRUNK] and axis > P[P_TILTDEG]:
        S[LASTTILT] = t
        S[LASTFAST] = t
    # backward impact: head and trunk come down fast while the body leans back (a fall onto a seat or
    # against furniture; lying down on a couch leans back with the trunk already at rest on the seat)
    if vh < -P[P_TILTSPEED] and vs < -P[P_BACKTRUNKSPEED] and back > P[P_BACKDEG]:
        S[LASTBACK] = t
        S[LASTFAST] = t

    # down: entered without margins, left only beyond the hysteresis (and 15 deg of axis); also
    # slumped (trunk and head low) within the impact window of a tilted impact, or slumped back (its own
    # heights) within that of a backward impact
    if S[DOWN] == 0.0:
        if _down(P, hh, hc, axis, 0.0, 0.0):
            S[DOWN] = 1.0
            S[DOWNSINCE] = t
            S[SLUMPED] = 0.0
        elif _slumped(P, hh, hc, 0.0, np.int64(1)) and t - S[LASTTILT] <= P[P_WINDOW]:
            S[DOWN] = 1.0
            S[DOWNSINCE] = t
            S[SLUMPED] = 1.0
        elif _slumped(P, hh, hc, 0.0, np.int64(2)) and t - S[LASTBACK] <= P[P_WINDOW]:
            S[DOWN] = 1.0
            S[DOWNSINCE] = t
            S[SLUMPED] = 2.0
    else:
        if S[SLUMPED] > 0.0 and _down(P, hh, hc, axis, 0.0, 0.0):
            S[SLUMPED] = 0.0        # lying now: from here on the lying rule's margins decide when it is up again
        if not (_down(P, hh, hc, axis, P[P_HYST], 15.0)
                or (S[SLUMPED] > 0.0 and _slumped(P, hh, hc, P[P_HYST], int(S[SLUMPED])))):
            S[DOWN] = 0.0
            S[DOWNSINCE] = np.inf
            S[CONFIRMED] = 0.0
            S[SLUMPED] = 0.0
    if S[DOWN] == 0.0:
        return 0
    since = t - S[DOWNSINCE]
    impact = S[LASTFAST] >= S[DOWNSINCE] - P[P_WINDOW]
    if S[CONFIRMED] == 0.0 and speed < P[P_STILL]:
        if (impact and since >= P[P_CONFIRM]) or since >= P[P_LONGLIE]:
            S[CONFIRMED] = 1.0
    if S[CONFIRMED] == 1.0:
        return 2
    return 1 if impact else 0


@njit(cache=True, nogil=True)
def decide_run(S, P, sig, armed, fps, state):
    """`decide` over precomputed signals (T, N_SIGNALS) and armed flags at times i / fps (what fitting uses)."""
    for i in range(sig.shape[0]):
        state[i] = decide(S, P, sig[i, SIG_HEAD], sig[i, SIG_TORSO], sig[i, SIG_VSPEED], sig[i, SIG_HVSPEED],
                          sig[i, SIG_AXIS], sig[i, SIG_SPEED], sig[i, SIG_BACK], armed[i], i / fps)


@njit(cache=True, nogil=True)
def run(S, P, positions, conf, fps, state, armed, sig):
    """`step` over frames 0..T-1 at times i / fps; returns the first bad frame or -1."""
    for i in range(positions.shape[0]):
        r = step(S, P, positions, conf, i, i / fps, sig)
        if r == BAD_INPUT:
            return i
        state[i] = r
        armed[i] = S[ARMED] == 1.0
    return -1
