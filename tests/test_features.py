"""Features (seed Sect. 3.2) and min-max normalisation (Sect. 3.3)."""

import numpy as np
import pytest

from recognizer.features import (
    MinMaxNormalizer,
    angular_velocities,
    kinetic_energy,
    logcov_energy,
    projected_angles,
    projected_distances,
    triangle_normals,
    velocities,
)
from recognizer.skeleton import ANGLE_TRIPLETS, DISTANCE_PAIRS, NORMAL_TRIPLETS, VELOCITY_JOINTS, J


def skel(T=1, seed=0):
    return np.random.default_rng(seed).normal(size=(T, 15, 3))


# --- distances and angles ------------------------------------------------------------

def test_projected_distances_hand_computed():
    P = np.zeros((1, 15, 3))
    P[0, 1] = (3.0, 4.0, 12.0)
    d = projected_distances(P, [(0, 1)])
    assert d.shape == (1, 1, 3)
    assert np.allclose(d[0, 0], [5.0, np.hypot(4, 12), np.hypot(12, 3)])   # xy, yz, zx
    assert projected_distances(skel(7)).shape == (7, len(DISTANCE_PAIRS), 3)


def test_projected_angles_hand_computed():
    P = np.zeros((3, 15, 3))
    # frame 0: right angle at b in xy; in yz the a-b segment vanishes; in zx a straight line
    P[0, 0], P[0, 1], P[0, 2] = (1, 0, 0), (0, 0, 0), (0, 1, 0)
    # frame 1: 60 degrees in xy, straight line through b in yz
    P[1, 0], P[1, 1], P[1, 2] = (1, 0, 0), (0, 0, 0), (np.cos(np.pi / 3), np.sin(np.pi / 3), 0)
    # frame 2: a=(0,1,1), b=0, c=(0,-1,-1): yz straight (pi); xy: a-b along +y, c-b along -y -> pi
    P[2, 0], P[2, 1], P[2, 2] = (0, 1, 1), (0, 0, 0), (0, -1, -1)
    th = projected_angles(P, [(0, 1, 2)])[:, 0]
    assert th[0, 0] == pytest.approx(np.pi / 2)
    assert th[1, 0] == pytest.approx(np.pi / 3)
    assert th[2, 0] == pytest.approx(np.pi) and th[2, 1] == pytest.approx(np.pi)
    # frame 0 yz: a projects onto b (zero-length segment) -> pi/2 (no previous frame)
    assert th[0, 1] == pytest.approx(np.pi / 2)
    # frame 1 yz: a projects onto b again -> held from frame 0
    assert th[1, 1] == th[0, 1]


def test_projected_angles_range_and_no_nan():
    P = skel(50, seed=1)
    P[10:20, 5] = P[10:20, 4]                  # coincident joints
    P[:, 7] = 0.0
    P[:, 8] = 0.0
    th = projected_angles(P)
    assert th.shape == (50, len(ANGLE_TRIPLETS), 3)
    assert np.isfinite(th).all() and (th >= 0).all() and (th <= np.pi).all()


def test_projected_angles_agree_with_vector_angle():
    P = skel(20, seed=2)
    th = projected_angles(P)
    for i, (a, b, c) in enumerate(ANGLE_TRIPLETS):
        for k, (x, y) in enumerate([(0, 1), (1, 2), (2, 0)]):
            u = P[:, a][:, [x, y]] - P[:, b][:, [x, y]]
            w = P[:, c][:, [x, y]] - P[:, b][:, [x, y]]
            ref = np.arctan2(np.abs(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]), (u * w).sum(1))
            assert np.allclose(th[:, i, k], ref, atol=1e-6)


# --- normals -------------------------------------------------------------------------

def test_triangle_normals_unit_and_hand_computed():
    n = triangle_normals(skel(30, seed=3))
    assert n.shape == (30, len(NORMAL_TRIPLETS), 3)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0)
    P = np.zeros((1, 15, 3))
    P[0, 0], P[0, 1], P[0, 2] = (0, 0, 0), (1, 0, 0), (0, 1, 0)
    # (a - b) x (a - c) = (-1,0,0) x (0,-1,0) = (0,0,1)
    assert np.allclose(triangle_normals(P, [(0, 1, 2)])[0, 0], [0, 0, 1])


def test_triangle_normals_degenerate():
    P = skel(4, seed=4)
    tri = [(0, 1, 2)]
    P[0, 1] = P[0, 0]                  # degenerate at frame 0: zeros
    P[2, 2] = P[2, 0]                  # degenerate at frame 2: frame 1's normal
    n = triangle_normals(P, tri)
    assert np.allclose(n[0, 0], 0)
    assert np.allclose(n[2, 0], n[1, 0]) and np.allclose(np.linalg.norm(n[1:, 0], axis=-1), 1)


# --- velocities and energy -----------------------------------------------------------

def test_velocities_and_angular_velocities():
    P = skel(10, seed=5)
    v = velocities(P, 30.0)
    assert v.shape == (10, len(VELOCITY_JOINTS), 3) == (10, 12, 3)
    assert np.allclose(v[0], 0)
    assert np.allclose(v[4], (P[4, VELOCITY_JOINTS] - P[3, VELOCITY_JOINTS]) * 30.0)
    assert J["HEAD"] not in VELOCITY_JOINTS and J["TORSO"] not in VELOCITY_JOINTS
    th = projected_angles(P)
    w = angular_velocities(th, 15.0)
    assert w.shape == th.shape and np.allclose(w[0], 0)
    assert np.allclose(w[1:], np.diff(th, axis=0) * 15.0)


def test_kinetic_energy_units_and_all_joints():
    P = skel(12, seed=6)
    fps = 30.0
    Ef = kinetic_energy(P, fps, units="per-frame")
    Es = kinetic_energy(P, fps, units="per-second")
    Et = kinetic_energy(P, fps, units="frame-time")
    assert np.allclose(Es, Ef * fps ** 2)
    assert np.allclose(Et, Es / fps)                   # 1/2 sum v^2 dt, dt = 1/fps
    assert np.array_equal(kinetic_energy(P, fps), Et)  # the default
    d = P[5] - P[4]
    assert Ef[5] == pytest.approx(0.5 * np.sum(d * d))
    assert Ef[0] == Ef[1]                              # no backward difference at frame 0
    # all 15 joints count, including head, neck and torso
    Q = np.zeros((3, 15, 3))
    Q[2, J["HEAD"], 0] = 0.1
    assert kinetic_energy(Q, fps, units="per-frame")[2] == pytest.approx(0.5 * 0.01)
    # Eq 3.19 with Eq 3.12 velocities over all joints
    v_all = velocities(P, fps, joints=np.arange(15))
    assert np.allclose(Es[1:], 0.5 * (v_all[1:] ** 2).sum(axis=(1, 2)))
    assert np.array_equal(kinetic_energy(P[:1], fps), [0.0])
    with pytest.raises(ValueError):
        kinetic_energy(P, fps, units="furlongs")


# --- log-cov -------------------------------------------------------------------------

def _with_covariance(C, n, rng):
    """n rows whose sample covariance (ddof=1) is exactly C."""
    Z = rng.normal(size=(n, C.shape[0]))
    Z -= Z.mean(axis=0)
    # whiten exactly, then colour with C^(1/2)
    lam, V = np.linalg.eigh(np.cov(Z, rowvar=False))
    Z = Z @ V @ np.diag(lam ** -0.5) @ V.T
    lam, V = np.linalg.eigh(C)
    return Z @ (V * np.sqrt(lam)) @ V.T + 3.0


def test_logcov_known_matrix():
    rng = np.random.default_rng(7)
    Qm, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    lam = np.array([0.5, 1.0, 2.0, 4.0])
    C = (Qm * lam) @ Qm.T
    A = _with_covariance(C, 50, rng)
    assert np.allclose(np.cov(A, rowvar=False), C)
    eps = 1e-3
    L = (Qm * np.log(lam + eps)) @ Qm.T             # logm(C + eps I), known eigen-decomposition
    ref = sum(L[i, j] ** 2 for i in range(4) for j in range(i, 4))
    assert logcov_energy(A, eps) == pytest.approx(ref, rel=1e-9)
    # diagonal case written out: sum of log(var + eps)^2
    D = _with_covariance(np.diag([0.1, 1.0, 10.0]), 40, rng)
    assert logcov_energy(D, eps) == pytest.approx(np.sum(np.log(np.array([0.1, 1.0, 10.0]) + eps) ** 2))


@pytest.mark.parametrize("shape", [(120, 45), (120, 36), (30, 5), (6, 12), (2, 3)])
def test_logcov_matches_numpy_eigh_reference(shape):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    A = rng.normal(size=shape) @ rng.normal(size=(shape[1], shape[1]))   # correlated columns
    eps = 1e-7
    X = A - A.mean(axis=0)
    lam, V = np.linalg.eigh(X.T @ X / (len(A) - 1))
    L = (V * np.log(np.maximum(lam, 0) + eps)) @ V.T
    ref = np.sum(L[np.triu_indices(shape[1])] ** 2)
    assert logcov_energy(A, eps) == pytest.approx(ref, rel=1e-8)


def test_logcov_singular_and_constant_columns():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(30, 5))
    base = logcov_energy(A)
    # exactly constant columns (e.g. the torso after translation) are dropped
    B = np.concatenate([A, np.zeros((30, 3)), np.full((30, 1), 7.0)], axis=1)
    assert logcov_energy(B) == pytest.approx(base)
    # rank-deficient (fewer frames than variables, collinear columns): finite
    C = np.concatenate([A[:4], 2 * A[:4]], axis=1)
    assert np.isfinite(logcov_energy(C))
    assert logcov_energy(A[:1]) == 0.0                 # one frame: no covariance, no crash
    assert logcov_energy(np.zeros((10, 4))) == 0.0


# --- normaliser ----------------------------------------------------------------------

def test_minmax_fits_on_train_only():
    rng = np.random.default_rng(9)
    Xtr = rng.normal(size=(40, 6))
    Xtr[:, 3] = 2.5                                    # constant column
    Xte = rng.normal(scale=3.0, size=(10, 6))
    norm = MinMaxNormalizer().fit(Xtr)
    assert np.allclose(norm.min_, Xtr.min(0)) and np.allclose(norm.max_, Xtr.max(0))
    T = norm.transform(Xtr)
    assert T.min() >= 0 and T.max() <= 1
    assert np.allclose(T[:, [0, 1, 2, 4, 5]].min(0), 0) and np.allclose(T[:, [0, 1, 2, 4, 5]].max(0), 1)
    assert np.allclose(T[:, 3], 0)
    U = norm.transform(Xte)
    ok = [0, 1, 2, 4, 5]
    assert np.allclose(U[:, ok], (Xte[:, ok] - Xtr.min(0)[ok]) / np.ptp(Xtr, axis=0)[ok])
    assert np.allclose(U[:, 3], 0)
    # fitting on train is not influenced by test rows; round trip through plain arrays
    again = MinMaxNormalizer.from_dict(norm.to_dict())
    assert np.array_equal(again.transform(Xte), U)
    assert all(isinstance(v, np.ndarray) for v in norm.to_dict().values())
    with pytest.raises(RuntimeError):
        MinMaxNormalizer().transform(Xte)
