"""Preprocessing (seed Sect. 3.1): properties from the seed's definitions."""

import numpy as np
import pytest

from recognizer.preprocess import (
    CAMERA_NORMAL,
    fill_untracked,
    mirror,
    normalize,
    preprocess,
    rotate,
    subject_height,
    torso_normals,
    torso_rotations,
    translate,
)
from recognizer.skeleton import JOINTS, MIRROR, J, Sequence

# A standing skeleton facing the camera, torso at the origin, metres, OpenNI
# axes (x right, y up, z away from the camera); left joints at negative x as in
# CAD-60 (the sensor mirrors the image).
STAND = np.zeros((15, 3))
for name, xyz in {
    "HEAD": (0, 0.45, 0), "NECK": (0, 0.25, 0), "TORSO": (0, 0, 0),
    "L_SHOULDER": (-0.18, 0.25, 0), "L_ELBOW": (-0.25, 0.0, 0.02), "L_HAND": (-0.28, -0.25, 0.0),
    "R_SHOULDER": (0.18, 0.25, 0), "R_ELBOW": (0.25, 0.0, 0.02), "R_HAND": (0.28, -0.25, -0.05),
    "L_HIP": (-0.1, -0.2, 0), "L_KNEE": (-0.1, -0.6, 0.02), "L_FOOT": (-0.1, -1.0, 0.05),
    "R_HIP": (0.1, -0.2, 0), "R_KNEE": (0.1, -0.6, 0.02), "R_FOOT": (0.1, -1.0, 0.05),
}.items():
    STAND[J[name]] = xyz


def quat_rotate(axis, angle, v):
    """Reference rotation of vectors v (..., 3) by quaternion q = (cos a/2, sin a/2 axis)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    w, u = np.cos(angle / 2), np.sin(angle / 2) * axis
    # v' = v + 2w (u x v) + 2 u x (u x v)
    uv = np.cross(u, v)
    return v + 2 * w * uv + 2 * np.cross(u, uv)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    angle = 2 * np.arccos(np.clip(q[0], -1, 1))
    axis = q[1:] if np.linalg.norm(q[1:]) > 1e-12 else np.array([0, 0, 1.0])
    return np.stack([quat_rotate(axis, angle, e) for e in np.eye(3)], axis=1)


def stream(rng, T=20, orient=None, noise=0.005):
    """T frames of STAND rotated by ``orient`` (3x3) and moved about, with jitter."""
    R = np.eye(3) if orient is None else orient
    base = STAND @ R.T
    P = base[None] + rng.normal(scale=noise, size=(T, 15, 3))
    P += np.array([0.3, 0.1, 2.5]) + rng.normal(scale=0.05, size=(T, 1, 3))
    return P


# --- translation and normalisation ---------------------------------------------------

def test_translate_puts_torso_at_origin():
    rng = np.random.default_rng(0)
    P = stream(rng)
    C = translate(P)
    assert np.allclose(C[:, J["TORSO"]], 0.0)
    # Eq 3.1: every joint minus the same point
    assert np.allclose(C - C[:, :1], P - P[:, :1])


def test_normalize_divides_by_height():
    rng = np.random.default_rng(1)
    P = stream(rng)
    assert np.allclose(normalize(P, 1.7), P / 1.7)
    with pytest.raises(ValueError):
        normalize(P, 0.0)


def test_subject_height_hand_computed():
    P = np.repeat(STAND[None], 5, axis=0)
    conf = np.ones((5, 15))
    # head-neck 0.2 + neck-torso 0.25 + torso-midhip 0.2 + thigh |(0,-0.4,0.02)| + shank |(0,-0.4,0.03)|
    expected = 0.2 + 0.25 + 0.2 + np.hypot(0.4, 0.02) + np.hypot(0.4, 0.03)
    assert subject_height(P, conf) == pytest.approx(expected)
    # invariant to translation and rotation, scales with the skeleton
    R = random_rotation(np.random.default_rng(2))
    assert subject_height(2.0 * P @ R.T + 5.0, conf) == pytest.approx(2 * expected)


def test_subject_height_ignores_unconfident_frames():
    P = np.repeat(STAND[None], 10, axis=0)
    conf = np.ones((10, 15))
    ref = subject_height(P, conf)
    P[3:5, J["L_FOOT"]] += 3.0           # garbage where the foot is not tracked
    conf[3:5, J["L_FOOT"]] = 0
    assert subject_height(P, conf) == pytest.approx(ref)


def test_subject_height_rejects_coincident_skeleton():
    with pytest.raises(ValueError, match="degenerate"):
        subject_height(np.ones((4, 15, 3)), np.ones((4, 15)))


# --- rotation (Eqs 3.3-3.6) ----------------------------------------------------------

def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_facing_camera_is_near_identity():
    rng = np.random.default_rng(3)
    P = translate(stream(rng, noise=0.0))
    R = torso_rotations(P, np.ones((len(P), 15)))
    assert np.allclose(R, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_rotated_torso_plane_faces_camera(seed):
    rng = np.random.default_rng(seed)
    T = 12
    orients = [random_rotation(rng) for _ in range(T)]
    P = np.stack([STAND @ Q.T for Q in orients]) + rng.normal(scale=0.3, size=(T, 1, 3))
    P = translate(P)
    R = torso_rotations(P, np.ones((T, 15)))
    Q = rotate(P, R)
    n = _unit(torso_normals(Q))
    # the torso plane's normal is the camera axis, oriented as for a person facing the camera
    assert np.allclose(n, CAMERA_NORMAL, atol=1e-9)
    # hips and torso in the plane z = 0 (torso-centred)
    assert np.allclose(Q[:, [J["TORSO"], J["L_HIP"], J["R_HIP"]], 2], 0, atol=1e-12)
    # orthonormal with det +1, and it is a rigid motion of the skeleton
    assert np.allclose(np.einsum("tij,tkj->tik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    d0 = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    d1 = np.linalg.norm(Q[:, :, None] - Q[:, None], axis=-1)
    assert np.allclose(d0, d1)


@pytest.mark.parametrize("seed", range(5))
def test_rodrigues_matches_axis_angle_reference(seed):
    rng = np.random.default_rng(100 + seed)
    Q = random_rotation(rng)
    P = translate((STAND @ Q.T)[None])
    pi = _unit(torso_normals(P))[0]
    e = CAMERA_NORMAL
    theta = np.arccos(np.clip(pi @ e, -1, 1))          # Eq 3.4
    x = np.cross(pi, e)                                  # Eq 3.5
    R = torso_rotations(P)[0]
    ref = np.stack([quat_rotate(x, theta, b) for b in np.eye(3)], axis=1)
    assert np.allclose(R, ref, atol=1e-10)
    assert np.allclose(R @ pi, e, atol=1e-10)
    # Eq 3.3 written out
    x = x / np.linalg.norm(x)
    A = np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    eq33 = np.eye(3) * np.cos(theta) + A * np.sin(theta) + (1 - np.cos(theta)) * np.outer(x, x)
    assert np.allclose(R, eq33, atol=1e-10)


def test_antiparallel_is_half_turn_about_y():
    P = translate((STAND * np.array([-1.0, 1.0, 1.0]))[None])  # mirrored x: normal points to -z
    assert np.allclose(_unit(torso_normals(P))[0], -CAMERA_NORMAL)
    R = torso_rotations(P)[0]
    assert np.allclose(R, np.diag([-1.0, 1.0, -1.0]))


def test_degenerate_frames_reuse_last_rotation_and_stay_finite():
    rng = np.random.default_rng(7)
    T = 8
    Qs = [random_rotation(rng) for _ in range(T)]
    P = translate(np.stack([STAND @ Q.T for Q in Qs]))
    conf = np.ones((T, 15))
    P[3, [J["L_HIP"], J["R_HIP"]]] = 0.0          # coincident torso and hips
    conf[5, J["TORSO"]] = 0.0                      # untracked torso
    conf[6, J["R_HIP"]] = 0.0                      # untracked hip
    R = torso_rotations(P, conf)
    assert np.isfinite(R).all()
    ok = torso_rotations(translate(np.stack([STAND @ Q.T for Q in Qs])))
    assert np.allclose(R[3], ok[2]) and np.allclose(R[5], ok[4]) and np.allclose(R[6], ok[4])
    assert np.allclose(R[[0, 1, 2, 4, 7]], ok[[0, 1, 2, 4, 7]])
    # nothing valid yet: identity
    conf0 = conf.copy()
    conf0[:2, J["TORSO"]] = 0
    assert np.allclose(torso_rotations(P, conf0)[:2], np.eye(3))
    # an all-degenerate sequence
    Z = np.zeros((4, 15, 3))
    assert np.allclose(torso_rotations(Z), np.eye(3))


# --- mirror --------------------------------------------------------------------------

def test_mirror_twice_is_identity_and_swaps_left_right():
    rng = np.random.default_rng(8)
    P = rng.normal(size=(6, 15, 3))
    M = mirror(P)
    assert np.allclose(mirror(M), P)
    for name in JOINTS:
        other = name.replace("L_", "#").replace("R_", "L_").replace("#", "R_")
        assert np.allclose(M[:, J[other]], P[:, J[name]] * np.array([-1, 1, 1]))
    conf = rng.uniform(size=(6, 15))
    M2, c2 = mirror(P, conf)
    assert np.allclose(M2, M) and np.allclose(c2, conf[:, MIRROR])


def test_mirrored_skeleton_still_faces_camera():
    rng = np.random.default_rng(9)
    Q = random_rotation(rng)
    P = translate((STAND @ Q.T)[None])
    P = rotate(P, torso_rotations(P))
    n = _unit(torso_normals(mirror(P)))[0]
    assert np.allclose(n, CAMERA_NORMAL)


# --- fill_untracked ------------------------------------------------------------------

def test_fill_untracked_holds_last_confident_position():
    rng = np.random.default_rng(10)
    T = 10
    P = rng.normal(size=(T, 15, 3))
    conf = np.ones((T, 15))
    j = J["R_HAND"]
    conf[4:7, j] = 0
    conf[:2, J["L_FOOT"]] = 0
    conf[:, J["R_ELBOW"]] = 0
    F = fill_untracked(P, conf)
    assert np.allclose(F[4:7, j], P[3, j])                  # held
    assert np.allclose(F[7:, j], P[7:, j])                  # measured again
    assert np.allclose(F[:2, J["L_FOOT"]], P[2, J["L_FOOT"]])   # back-filled start
    assert np.allclose(F[:, J["R_ELBOW"]], P[:, J["TORSO"]])    # never tracked -> torso
    keep = conf > 0
    assert np.allclose(F[keep], P[keep])                    # confident joints untouched
    assert not np.shares_memory(F, P)
    # causal (after the first confident frame): changing the future changes nothing earlier
    P2 = P.copy()
    P2[7:] += 1.0
    F2 = fill_untracked(P2, conf)
    assert np.allclose(F2[:7], F[:7])


# --- the chain -----------------------------------------------------------------------

def test_preprocess_chain():
    rng = np.random.default_rng(11)
    T = 30
    Q = random_rotation(rng)
    P = stream(rng, T, orient=Q)
    conf = np.ones((T, 15))
    conf[10:15, J["L_HAND"]] = 0
    conf[12, J["TORSO"]] = 0
    P[10:15, J["L_HAND"]] = 0.0                     # zeros where untracked
    seq = Sequence(P, conf)
    X = preprocess(seq, fill=True)
    assert X.dtype == np.float64 and X.shape == (T, 15, 3) and np.isfinite(X).all()
    assert np.allclose(X[:, J["TORSO"]], 0)
    # height-normalised: the torso-neck length over the height
    F = fill_untracked(P, conf)
    h = subject_height(F, conf)
    assert np.allclose(np.linalg.norm(X[:, J["NECK"]], axis=1),
                       np.linalg.norm(F[:, J["NECK"]] - F[:, J["TORSO"]], axis=1) / h)
    assert np.allclose(F[10:15, J["L_HAND"]], P[9, J["L_HAND"]])   # held, not the zeros
    n = _unit(torso_normals(X))
    assert np.allclose(n[np.arange(T) != 12], CAMERA_NORMAL, atol=1e-9)
    Xm = preprocess(seq, mirror=True, fill=True)
    assert np.allclose(Xm, mirror(X))


def test_preprocess_single_frame_and_nothing_tracked():
    P = (STAND + np.array([0, 0, 2.0]))[None]
    X = preprocess(Sequence(P, np.ones((1, 15))))
    assert X.shape == (1, 15, 3) and np.isfinite(X).all()
    # no joint ever confident: every joint collapses onto the torso, still finite
    untracked = Sequence(np.repeat(P, 3, axis=0), np.zeros((3, 15)))
    X = preprocess(untracked, fill=True)
    assert np.isfinite(X).all() and np.allclose(X, 0)
    # kept as recorded (the default): still finite, torso at the origin
    X = preprocess(untracked)
    assert np.isfinite(X).all() and np.allclose(X[:, 2], 0)
