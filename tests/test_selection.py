"""Selection Approaches I and II (seed Sects. 3.4, 3.5, 5.1)."""

import glob
import os

import numpy as np
import pytest

from recognizer.features import projected_angles, projected_distances, velocities
from recognizer.selection import (
    SelectionConfig,
    adaptive_threshold,
    approach1,
    approach2,
    feature_names,
    key_poses,
    n_features,
    sequence_windows,
    windows_from_key_poses,
)
from recognizer.skeleton import Sequence

CFG1 = SelectionConfig(approach=1)
CFG2 = SelectionConfig(approach=2)


def random_sequence(T, seed=0, fps=30.0):
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=0.3, size=(15, 3)) + np.array([0, 0, 2.5])
    walk = np.cumsum(rng.normal(scale=0.01, size=(T, 15, 3)), axis=0)
    conf = (rng.uniform(size=(T, 15)) > 0.1).astype(float)
    return Sequence(base + walk, conf, fps=fps)


def translating_skeleton(E, seed=0):
    """A skeleton whose every joint moves by the same step along x, so that the
    per-frame kinetic energy of frame t >= 1 is exactly E[t] (15 joints:
    E = 1/2 * 15 * step^2)."""
    rng = np.random.default_rng(seed)
    steps = np.sqrt(2 * np.asarray(E, float) / 15)
    steps[0] = 0.0
    x = np.cumsum(steps)
    P = np.repeat(rng.normal(size=(1, 15, 3)), len(E), axis=0)
    P[:, :, 0] += x[:, None]
    return P


# --- sizes and names -----------------------------------------------------------------

def test_feature_counts_match_seed():
    assert n_features(CFG1) == 566 == (1 + 1) * (36 + 36 + 210) + 2
    assert n_features(CFG2) == 264 == 2 * (36 + 24) + (1 + 1) * (36 + 36)
    for cfg in (CFG1, CFG2):
        names = feature_names(cfg)
        assert len(names) == n_features(cfg) and len(set(names)) == len(names)
    assert "v_max[L_SHOULDER].x" in feature_names(CFG1) and "theta_min[3].yz" in feature_names(CFG1)
    assert feature_names(CFG1)[-2:] == ["lcov_p", "lcov_theta"]
    n2 = feature_names(CFG2)
    # Eqs 3.22 / 3.24 order: static(first) | v_max, w_max, v_min, w_min | static(last)
    assert n2[0] == "theta_first[0].xy" and n2[60] == "v_max[L_SHOULDER].x"
    assert n2[96] == "omega_max[0].xy" and n2[132].startswith("v_min") and n2[168].startswith("omega_min")
    assert n2[204] == "theta_last[0].xy" and n2[-1] == "normal_last[7].z"


def test_config_validation():
    with pytest.raises(ValueError):
        SelectionConfig(approach=3)
    with pytest.raises(ValueError):
        SelectionConfig(e_min="sometimes")
    with pytest.raises(ValueError):
        SelectionConfig(energy_units="per-hour")
    SelectionConfig(e_min="adaptive")


# --- key poses -----------------------------------------------------------------------

# Fig. 3.3 (1-based poses 1..10): 3 and 8 are key poses; 4 is under E_min but
# the detector is not re-armed until pose 5 exceeds E_u.
FIG33 = np.array([0.01, 0.01, 0.001, 0.002, 0.05, 0.01, 0.005, 0.001, 0.02, 0.03])


def test_fig_3_3():
    e_u = 2 * FIG33.mean()
    assert FIG33[3] < 0.0028 and FIG33[4] > e_u          # the premises of the figure
    kp = key_poses(FIG33, 0.0028)
    assert kp.tolist() == [2, 7]                            # poses 3 and 8
    P = translating_skeleton(FIG33)     # per-frame energies equal FIG33
    w = approach2(P, 30.0, SelectionConfig(approach=2, energy_units="per-frame"))
    assert w.key_poses.tolist() == [2, 7] and not w.fallback
    # the same figure in the default frame-time units (E per-frame * fps)
    wt = approach2(translating_skeleton(FIG33 / 30.0), 30.0, CFG2)
    assert wt.key_poses.tolist() == [2, 7]
    assert w.bounds.tolist() == [[2, 7]]
    assert w.bounds[0, 1] - w.bounds[0, 0] + 1 == 6           # a window of 6 frames
    # dynamic features from poses 4..7 (0-based 3..6), static at poses 3 and 8
    v = velocities(P, 30.0).reshape(len(P), -1)
    X = w.X[0]
    assert np.allclose(X[60:96], v[3:7].max(axis=0)) and np.allclose(X[132:168], v[3:7].min(axis=0))
    # min of the x velocity is pose 4's (E = 0.002), not pose 3's or 8's (E = 0.001)
    assert X[132] == pytest.approx(np.sqrt(2 * 0.002 / 15) * 30.0)
    th = projected_angles(P).reshape(len(P), -1)
    assert np.allclose(X[:36], th[2]) and np.allclose(X[204:240], th[7])


@pytest.mark.parametrize("seed", range(20))
def test_hysteresis_property(seed):
    rng = np.random.default_rng(seed)
    E = rng.gamma(0.7, 0.002, size=300)
    e_min, e_u = 0.0015, 2 * E.mean()
    kp = key_poses(E, e_min, e_u)
    assert np.all(E[kp] < e_min)
    for a, b in zip(kp[:-1], kp[1:]):
        assert b - a >= 2 and E[a + 1:b].max() > e_u          # E rose above E_u in between
    # complete: any frame under E_min not taken is one where E has not yet passed E_u
    armed, k = True, set(kp.tolist())
    for t in range(len(E)):
        if armed and E[t] < e_min:
            assert t in k
            armed = False
        elif not armed and E[t] > e_u:
            armed = True
        else:
            assert t not in k


def test_adaptive_threshold_is_causal():
    rng = np.random.default_rng(3)
    E = rng.gamma(0.7, 0.002, size=200)
    thr = adaptive_threshold(E, 0.5)
    assert thr[0] == -np.inf
    assert np.allclose(thr[1:], 0.5 * np.cumsum(E)[:-1] / np.arange(1, 200))
    kp = key_poses(E, "adaptive", e_u=0.004, adaptive_factor=0.5)
    assert np.all(E[kp] < thr[kp])
    # the past does not depend on the future (fixed E_u)
    E2 = E.copy()
    E2[150:] *= 10
    kp2 = key_poses(E2, "adaptive", e_u=0.004, adaptive_factor=0.5)
    assert kp2[kp2 < 150].tolist() == kp[kp < 150].tolist()


# --- fallback and short sequences ----------------------------------------------------

def test_fallback_whole_sequence_window():
    E = np.full(20, 0.01)                         # never under E_min: no key pose
    P = translating_skeleton(E)
    w = approach2(P, 30.0, CFG2)
    assert w.fallback and w.key_poses.size == 0
    assert w.bounds.tolist() == [[0, 19]] and w.X.shape == (1, 264)
    th = projected_angles(P).reshape(20, -1)
    assert np.allclose(w.X[0, :36], th[0]) and np.allclose(w.X[0, 204:240], th[19])
    one = windows_from_key_poses(P, 30.0, [5])
    assert one.fallback and one.bounds.tolist() == [[0, 19]]


@pytest.mark.parametrize("T", [1, 2, 3, 5])
@pytest.mark.parametrize("cfg", [CFG1, CFG2, SelectionConfig(e_min="adaptive")], ids=["I", "II", "II-adaptive"])
def test_short_sequences(T, cfg):
    seq = random_sequence(T, seed=T)
    for m in (False, True):
        w = sequence_windows(seq, cfg, mirror=m)
        assert len(w) >= 1 and w.X.shape[1] == n_features(cfg) and np.isfinite(w.X).all()
        assert w.X.dtype == np.float64 and w.bounds.dtype == np.int64 and w.key_poses.dtype == np.int64
        assert (w.bounds[:, 0] <= w.bounds[:, 1]).all() and w.bounds.min() >= 0 and w.bounds.max() < T


# --- Approach I ----------------------------------------------------------------------

@pytest.mark.parametrize("T", [100, 179, 181, 1000])
def test_approach1_windows(T):
    seq = random_sequence(T, seed=T)
    w = sequence_windows(seq, CFG1)
    n_w = max(1, round(T / 120))
    assert len(w) == n_w and w.X.shape == (n_w, 566) and not w.fallback and w.key_poses.size == 0
    # consecutive, covering every frame, nearly equal sizes
    assert w.bounds[0, 0] == 0 and w.bounds[-1, 1] == T - 1
    assert np.all(w.bounds[1:, 0] == w.bounds[:-1, 1] + 1)
    sizes = w.bounds[:, 1] - w.bounds[:, 0] + 1
    assert sizes.max() - sizes.min() <= 1


def test_approach1_is_max_min_of_frame_features():
    from recognizer.preprocess import preprocess

    seq = random_sequence(300, seed=4)
    P = preprocess(seq)
    w = approach1(P, seq.fps, CFG1)
    a, b = w.bounds[1]
    X = w.X[1]
    v = velocities(P, seq.fps).reshape(300, -1)[a:b + 1]
    th = projected_angles(P).reshape(300, -1)[a:b + 1]
    d = projected_distances(P).reshape(300, -1)[a:b + 1]
    assert np.allclose(X[:36], v.max(0)) and np.allclose(X[282:318], v.min(0))
    assert np.allclose(X[36:72], th.max(0)) and np.allclose(X[318:354], th.min(0))
    assert np.allclose(X[72:282], d.max(0)) and np.allclose(X[354:564], d.min(0))
    assert np.isfinite(w.X[:, 564:]).all()


def test_deterministic():
    seq = random_sequence(400, seed=9)
    for cfg in (CFG1, CFG2):
        assert np.array_equal(sequence_windows(seq, cfg).X, sequence_windows(seq, cfg).X)


# --- real CAD-60 ---------------------------------------------------------------------

CAD60 = os.environ.get("CAD60_DIR") or os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cad60")


def _read_cad60(path):
    with open(path) as f:
        text = f.read()
    end = text.rfind("END")
    if end >= 0:
        text = text[:end]
    a = np.array(text.replace(",", " ").split(), dtype=np.float64).reshape(-1, 171)
    pos = np.empty((len(a), 15, 3))
    conf = np.empty((len(a), 15))
    for j in range(11):
        pos[:, j] = a[:, 11 + 14 * j:14 + 14 * j]
        conf[:, j] = a[:, 14 + 14 * j]
    for k in range(4):
        pos[:, 11 + k] = a[:, 155 + 4 * k:158 + 4 * k]
        conf[:, 11 + k] = a[:, 158 + 4 * k]
    return Sequence(pos / 1000.0, conf, fps=30.0, meta={"path": path})


def _reader():
    try:                                   # the project's reader when it is there
        from recognizer.cad60 import read_sequence
        return read_sequence
    except ImportError:
        return _read_cad60


@pytest.mark.cad60
def test_cad60_every_sequence_gives_windows():
    files = sorted(glob.glob(os.path.join(CAD60, "data*", "[0-9]*.txt")))
    if not files:
        pytest.skip(f"CAD-60 not found at {os.path.abspath(CAD60)} (set CAD60_DIR)")
    read = _reader()
    per_frame = SelectionConfig(approach=2, energy_units="per-frame")
    n_fallback = {CFG2: 0, per_frame: 0}
    for path in files:
        seq = read(path)
        for cfg in (CFG1, CFG2, per_frame):
            w = sequence_windows(seq, cfg)
            assert len(w) >= 1, path                 # no sequence vanishes
            assert w.X.shape[1] == n_features(cfg) and np.isfinite(w.X).all(), path
            if cfg.approach == 2:
                n_fallback[cfg] += w.fallback
    assert n_fallback[per_frame] == 0   # per-frame: the threshold hardly binds, every sequence has key poses
    assert n_fallback[CFG2] <= 3        # frame-time (default): a few near-still sequences become one window
