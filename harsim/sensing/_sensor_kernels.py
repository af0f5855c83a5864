"""Numba kernels for the sequential parts of the Kinect model (`harsim.sensing.sensor`).

Small free functions with explicit loops, ``cache=True``, no Python objects.
They take their random numbers already drawn (from the caller's
`numpy.random.Generator`), so a kernel never owns a random state.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def ar1_inplace(e, rho):
    """Turn i.i.d. N(0, 1) draws into AR(1) processes with unit marginal variance.

    ``e`` has shape (T, M): M independent series over T frames. Row 0 is kept
    (a stationary start); then ``e[t] = rho * e[t-1] + sqrt(1 - rho^2) * w[t]``
    where ``w[t]`` is the original row t. Works in place.
    """
    T, M = e.shape
    s = np.sqrt(1.0 - rho * rho)
    for t in range(1, T):
        for m in range(M):
            e[t, m] = rho * e[t - 1, m] + s * e[t, m]


@njit(cache=True)
def markov_drops(u, p_drop, p_continue):
    """Two-state (Gilbert) drop process from uniform draws ``u`` of shape (T,).

    A frame is dropped with probability ``p_drop`` after a delivered frame and
    ``p_continue`` after a dropped one. Frame 0 is never dropped (there is no
    earlier frame to repeat).
    """
    T = u.shape[0]
    out = np.zeros(T, dtype=np.bool_)
    prev = False
    for t in range(1, T):
        p = p_continue if prev else p_drop
        prev = u[t] < p
        out[t] = prev
    return out


@njit(cache=True)
def holt_filter(raw, valid, inferred, smoothing, correction, prediction, jitter_radius,
                max_deviation_radius):
    """The Kinect SDK's Holt double-exponential joint filter (TransformSmoothParameters).

    Follows the SDK's ``FilterDoubleExponential`` per joint and frame:
    an invalid joint resets the filter; the first frame passes through, the
    second averages with the previous raw value and seeds the trend; from then
    on a jitter-radius blend toward the previous filtered value, Holt's level
    and trend update, a prediction of ``prediction`` frames ahead, and a clamp
    of the prediction to ``max_deviation_radius`` around the raw value.
    Inferred joints get doubled jitter and deviation radii, as in the SDK.

    raw (T, J, 3) float64, valid (T, J) bool, inferred (T, J) bool -> (T, J, 3).
    """
    T, J, _ = raw.shape
    out = np.empty_like(raw)
    filt = np.zeros((J, 3))
    trend = np.zeros((J, 3))
    prev_raw = np.zeros((J, 3))
    count = np.zeros(J, dtype=np.int64)
    jr0 = max(jitter_radius, 1e-4)  # the SDK's divide-by-zero guard (0.1 mm)
    nf = np.empty(3)
    nt = np.empty(3)
    for t in range(T):
        for j in range(J):
            jr = jr0
            md = max_deviation_radius
            if inferred[t, j]:
                jr *= 2.0
                md *= 2.0
            if not valid[t, j]:
                count[j] = 0
            if count[j] == 0:
                for a in range(3):
                    nf[a] = raw[t, j, a]
                    nt[a] = 0.0
                count[j] = 1
            elif count[j] == 1:
                for a in range(3):
                    nf[a] = 0.5 * (raw[t, j, a] + prev_raw[j, a])
                    nt[a] = correction * (nf[a] - filt[j, a]) + (1.0 - correction) * trend[j, a]
                count[j] = 2
            else:
                d2 = 0.0
                for a in range(3):
                    d = raw[t, j, a] - filt[j, a]
                    d2 += d * d
                dist = np.sqrt(d2)
                for a in range(3):
                    if dist <= jr:
                        w = dist / jr
                        x = w * raw[t, j, a] + (1.0 - w) * filt[j, a]
                    else:
                        x = raw[t, j, a]
                    nf[a] = (1.0 - smoothing) * x + smoothing * (filt[j, a] + trend[j, a])
                    nt[a] = correction * (nf[a] - filt[j, a]) + (1.0 - correction) * trend[j, a]
            d2 = 0.0
            for a in range(3):
                out[t, j, a] = nf[a] + prediction * nt[a]
                d = out[t, j, a] - raw[t, j, a]
                d2 += d * d
            dist = np.sqrt(d2)
            if dist > md:
                w = md / dist
                for a in range(3):
                    out[t, j, a] = w * out[t, j, a] + (1.0 - w) * raw[t, j, a]
            for a in range(3):
                prev_raw[j, a] = raw[t, j, a]
                filt[j, a] = nf[a]
                trend[j, a] = nt[a]
    return out


@njit(cache=True)
def perturb_inplace(M, bias, e, degraded, axial_a, axial_b, axial_z0, lateral_per_m, s_tracked, s_degraded):
    """Add the per-subject bias and the depth-dependent noise to sensor-frame joints, in place.

    M (T, J, 3) holds the true positions on entry; the noise sd follows their
    depth z: lateral sd ``lateral_per_m * |z|`` on x and y, axial sd
    ``axial_a + axial_b (z - axial_z0)^2`` on z, times ``s_tracked`` or
    ``s_degraded`` (inferred / untracked joints). ``e`` (T, 3 J) are unit-variance
    noise draws (AR(1) already applied), ``bias`` (J, 3) a constant offset.
    """
    T, J, _ = M.shape
    for t in range(T):
        for j in range(J):
            z = M[t, j, 2]
            s = s_degraded if degraded[t, j] else s_tracked
            sl = s * lateral_per_m * abs(z)
            dz = z - axial_z0
            sz = s * (axial_a + axial_b * dz * dz)
            M[t, j, 0] += bias[j, 0] + sl * e[t, 3 * j]
            M[t, j, 1] += bias[j, 1] + sl * e[t, 3 * j + 1]
            M[t, j, 2] += bias[j, 2] + sz * e[t, 3 * j + 2]
