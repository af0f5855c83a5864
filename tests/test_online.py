"""recognizer.online: the streaming recognizer against the offline pipeline.

The point: with a causal config (`selection.causal_config`), pushing a
sequence frame by frame gives exactly the windows, features, labels and
shares that `ActivityModel.predict` computes on the whole sequence, and at
every frame t the events so far are the offline answer on frames 0..t.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from recognizer.forest import DEForestClassifier
from recognizer.model import ActivityModel
from recognizer.online import Event, StreamingRecognizer
from recognizer.preprocess import calibration_heights, fill_untracked, preprocess, subject_height
from recognizer.selection import (
    SelectionConfig,
    causal_config,
    key_poses,
    running_bound,
    sequence_energy,
    sequence_windows,
    windows_from_key_poses,
)
from recognizer.skeleton import J, UNKNOWN, Sequence
from synthetic import make_dataset, make_sequence

ACTS = ("wave", "stir", "drink", "still")


def _forest(n=12, thr=0.3):
    return DEForestClassifier(n_estimators=n, random_state=3, n_jobs=1, unknown_threshold=thr)


@pytest.fixture(scope="module")
def causal_model():
    return ActivityModel(causal_config(), _forest()).fit(make_dataset(n_frames=240))


@pytest.fixture(scope="module")
def causal_model_variant():
    """Filling, adaptive E_min, a short calibration and the min-max normaliser."""
    cfg = causal_config(fill_untracked=True, e_min="adaptive", calibration_frames=7)
    return ActivityModel(cfg, _forest(), normalize=True).fit(make_dataset(n_frames=240))


def _with_dropouts(seq: Sequence, seed: int) -> Sequence:
    """Zero confidence: random joints, a hand never tracked, torso/hips for a while."""
    rng = np.random.default_rng(seed)
    conf = seq.confidence.copy()
    conf[rng.random(conf.shape) < 0.08] = 0.0
    conf[:, J["L_HAND"]] = 0.0
    conf[40:55, [J["TORSO"], J["L_HIP"]]] = 0.0
    conf[:5, J["R_KNEE"]] = 0.0
    pos = seq.positions.copy()
    pos[conf == 0] += rng.normal(scale=0.002, size=(int((conf == 0).sum()), 3))  # OpenNI's guesses
    return Sequence(pos, conf, fps=seq.fps, activity=seq.activity, meta=seq.meta)


def _test_sequences():
    out = [make_sequence(a, "s9", seed=500 + i, n_frames=260 + 15 * i) for i, a in enumerate(ACTS)]
    out.append(_with_dropouts(make_sequence("wave", "s8", seed=71, n_frames=300), seed=1))
    out.append(_with_dropouts(make_sequence("stir", "s8", seed=72, n_frames=200), seed=2))
    return out


def _stream(model, seq, **kw):
    rec = StreamingRecognizer(model, fps=seq.fps, **kw)
    times = 100.0 + np.arange(len(seq)) / seq.fps
    return rec, rec.push_many(seq.positions, seq.confidence, times, finish=True)


def assert_events_equal_offline(model, seq, events):
    pred = model.predict(seq)
    w = pred.windows
    assert len(events) == len(w)
    np.testing.assert_array_equal(np.array([e.bounds for e in events]).reshape(-1, 2), w.bounds)
    F = np.array([e.features for e in events])
    np.testing.assert_allclose(F, w.X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([e.shares for e in events]), pred.proba, rtol=0, atol=1e-12)
    assert [e.activity for e in events] == list(pred.labels)
    assert all(e.fallback == w.fallback for e in events)
    return pred


# --- equality with the offline pipeline ------------------------------------------------

@pytest.mark.parametrize("variant", ["causal_model", "causal_model_variant"])
def test_events_equal_offline_causal_synthetic(variant, request):
    model = request.getfixturevalue(variant)
    n_windows = n_fallback = 0
    for seq in _test_sequences():
        rec, events = _stream(model, seq)
        assert rec.matches_offline
        pred = assert_events_equal_offline(model, seq, events)
        n_fallback += pred.windows.fallback
        n_windows += len(events)
        for e in events:
            assert e.key_pose == e.last
            assert e.t_first == pytest.approx(100.0 + e.first / seq.fps)
            assert e.t_last == pytest.approx(100.0 + e.last / seq.fps)
            np.testing.assert_allclose(e.shares.sum(), 1.0)
            assert e.activity in set(model.classes_) | {UNKNOWN}
    assert n_windows > 10 and n_fallback <= 1


def test_events_equal_offline_causal_cad60(cad60_dir):
    from recognizer.cad60 import read_dataset

    seqs = read_dataset(cad60_dir, subjects=[1, 2])
    train = [s for s in seqs if s.meta["subject"] == "data1"][::2]
    test = [s for s in seqs if s.meta["subject"] == "data2"][::3]
    for cfg, norm in ((causal_config(), False), (causal_config(fill_untracked=True, e_min="adaptive"), True)):
        model = ActivityModel(cfg, _forest(10, 0.45), normalize=norm).fit(train)
        n = 0
        for seq in test:
            _, events = _stream(model, seq)
            assert_events_equal_offline(model, seq, events)
            n += len(events)
        assert n > 50


def test_answer_at_frame_t_is_offline_on_frames_up_to_t(causal_model):
    seq = _with_dropouts(make_sequence("drink", "s7", seed=9, n_frames=240), seed=4)
    rec = StreamingRecognizer(causal_model, fps=seq.fps)
    events = []
    checks = {20, 61, 97, 150, 239}
    for t in range(len(seq)):
        ev = rec.push(seq.positions[t], seq.confidence[t], t / seq.fps)
        if ev is not None:
            events.append(ev)
        if t in checks:
            prefix = Sequence(seq.positions[:t + 1], seq.confidence[:t + 1], fps=seq.fps)
            w = sequence_windows(prefix, causal_model.config)
            if w.fallback:
                assert events == []
            else:
                np.testing.assert_array_equal(np.array([e.bounds for e in events]), w.bounds)
                np.testing.assert_allclose(np.array([e.features for e in events]), w.X, atol=1e-9, rtol=0)
    assert len(events) >= 3


# --- behaviour ---------------------------------------------------------------------------

def test_no_event_before_the_second_key_pose(causal_model):
    seq = make_sequence("wave", "s9", seed=31, n_frames=240)
    P = preprocess(seq, height_mode="calibration")
    cfg = causal_model.config
    E = sequence_energy(P, seq.fps, cfg)
    kp = key_poses(E, cfg.e_min, running_bound(E, cfg.e_u_factor))
    assert len(kp) >= 3
    rec = StreamingRecognizer(causal_model, fps=seq.fps)
    assert rec.time_since_key_pose(0.0) == math.inf and rec.last_key_pose is None
    for t in range(kp[1] + 1):
        ev = rec.push(seq.positions[t], seq.confidence[t], t / seq.fps)
        if t < kp[1]:
            assert ev is None
            assert rec.latest is None
    assert isinstance(ev, Event)
    assert ev.bounds == (kp[0], kp[1]) and ev.key_pose == kp[1]
    assert rec.latest is ev and rec.n_key_poses == 2 and rec.last_key_pose == kp[1]
    assert rec.time_since_key_pose(kp[1] / seq.fps + 0.5) == pytest.approx(0.5)
    assert rec.frames_seen == kp[1] + 1


def test_reset_and_determinism(causal_model):
    seq = make_sequence("stir", "s9", seed=41, n_frames=220)
    rec, first = _stream(causal_model, seq)
    assert rec.frames_seen == len(seq) and rec.latest is first[-1]
    rec.reset()
    assert rec.frames_seen == 0 and rec.latest is None and rec.n_key_poses == 0
    assert rec.finish() is None
    again = rec.push_many(seq.positions, seq.confidence, 100.0 + np.arange(len(seq)) / seq.fps, finish=True)
    _, other = _stream(causal_model, seq)
    for a, b, c in zip(first, again, other):
        for x in (b, c):
            assert (x.first, x.last, x.activity, x.t_first, x.t_last) == (a.first, a.last, a.activity,
                                                                          a.t_first, a.t_last)
            np.testing.assert_array_equal(x.features, a.features)
            np.testing.assert_array_equal(x.shares, a.shares)
    assert len(first) == len(again) == len(other) > 2


def test_confidence_zero_joints_like_offline(causal_model):
    seq = _with_dropouts(make_sequence("wave", "s6", seed=5, n_frames=260), seed=8)
    conf = seq.confidence.copy()
    conf[:12] = 0.0                     # nothing tracked at the start
    conf[100:104, J["TORSO"]] = 0.0
    seq = Sequence(seq.positions, conf, fps=seq.fps, activity=seq.activity)
    for fill in (False, True):
        model = replace_config(causal_model, fill_untracked=fill)
        _, events = _stream(model, seq)
        assert_events_equal_offline(model, seq, events)


def replace_config(model, **changes):
    """The same forest under another (causal) selection config (the forest does not care)."""
    other = ActivityModel(replace(model.config, **changes), model.forest, normalize=model.normalize)
    other.normalizer = model.normalizer
    return other


@pytest.mark.parametrize("T", [1, 2, 3, 5, 12, 40])
def test_short_streams_like_offline(causal_model, T):
    seq = make_sequence("drink", "s9", seed=50 + T, n_frames=T)
    rec = StreamingRecognizer(causal_model, fps=seq.fps)
    events = [e for e in (rec.push(seq.positions[t], seq.confidence[t]) for t in range(T)) if e is not None]
    ev = rec.finish()
    if ev is not None:
        events.append(ev)
    pred = assert_events_equal_offline(causal_model, seq, events)
    if T <= 3:  # at most one key pose fits in 3 frames: the whole-stream window, from `finish`
        assert pred.windows.fallback and events == [ev] and ev.fallback and ev.bounds == (0, T - 1)
    else:
        assert (ev is not None) == pred.windows.fallback


def test_no_key_poses_at_all_gives_the_fallback_window(causal_model):
    # per-second energies are far above E_min = 0.0028: no key pose (see features.kinetic_energy)
    model = replace_config(causal_model, energy_units="per-second")
    seq = make_sequence("wave", "s9", seed=3, n_frames=200)
    rec, events = _stream(model, seq)
    assert rec.n_key_poses == 0 and len(events) == 1 and events[0].fallback
    assert_events_equal_offline(model, seq, events)


def test_default_config_model_still_works_online():
    model = ActivityModel(SelectionConfig(), _forest()).fit(make_dataset(subjects=("s1", "s2"), n_frames=240))
    seq = make_sequence("wave", "s9", seed=12, n_frames=300)
    rec, events = _stream(model, seq)
    assert not rec.matches_offline and rec.config.is_causal and not model.config.is_causal
    offline = model.predict(seq)
    assert len(events) > 2 and all(e.activity in set(model.classes_) | {UNKNOWN} for e in events)
    # close to the offline windows, not equal: E_u and the height are causal online
    assert abs(len(events) - len(offline.windows)) <= max(2, len(offline.windows) // 3)


def test_fixed_height(causal_model):
    seq = make_sequence("stir", "s9", seed=14, n_frames=240)
    h = 1.234
    rec, events = _stream(causal_model, seq, height=h)
    assert not rec.matches_offline and rec.height_estimate == h
    P = preprocess(seq, height=h)
    cfg = causal_model.config
    E = sequence_energy(P, seq.fps, cfg)
    w = windows_from_key_poses(P, seq.fps, key_poses(E, cfg.e_min, running_bound(E, cfg.e_u_factor)))
    np.testing.assert_array_equal(np.array([e.bounds for e in events]), w.bounds)
    np.testing.assert_allclose(np.array([e.features for e in events]), w.X, atol=1e-9, rtol=0)


def test_saved_model_streams_the_same(causal_model, tmp_path):
    loaded = ActivityModel.load(causal_model.save(tmp_path / "m.npz"))
    assert loaded.config == causal_model.config
    seq = make_sequence("still", "s9", seed=19, n_frames=200)
    a = _stream(causal_model, seq)[1]
    b = _stream(loaded, seq)[1]
    assert [(e.bounds, e.activity) for e in a] == [(e.bounds, e.activity) for e in b]


def test_errors(causal_model):
    with pytest.raises(ValueError, match="Approach II"):
        StreamingRecognizer(ActivityModel(SelectionConfig(approach=1)))
    with pytest.raises(ValueError, match="fitted"):
        StreamingRecognizer(ActivityModel(causal_config()))
    rec = StreamingRecognizer(causal_model)
    frame, conf = np.zeros((15, 3)), np.ones(15)
    with pytest.raises(ValueError):
        rec.push(frame[:14], conf)
    bad = frame.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        rec.push(bad, conf)
    with pytest.raises(ValueError):
        rec.push(frame + 1.0, conf * 2)
    assert rec.frames_seen == 0
    with pytest.raises(ValueError, match="degenerate"):
        rec.push(frame, conf)         # every joint at one point: no height
    assert rec.frames_seen == 0
    seq = make_sequence("wave", "s9", seed=1, n_frames=50)
    rec.push(seq.positions[0].tolist(), seq.confidence[0].astype(np.float32))  # any array-like
    assert rec.frames_seen == 1


# --- the causal options of the offline pipeline ------------------------------------------

def test_causal_config_fields_and_defaults():
    d = SelectionConfig()
    assert (d.e_u_mode, d.height_mode, d.calibration_frames, d.fill_mode) == ("sequence", "sequence", 30,
                                                                               "sequence")
    assert not d.is_causal
    c = causal_config(d)
    assert c.is_causal and (c.e_u_mode, c.height_mode, c.fill_mode) == ("running", "calibration", "causal")
    assert not causal_config(approach=1).is_causal
    for bad in (dict(e_u_mode="future"), dict(height_mode="x"), dict(calibration_frames=0),
                dict(fill_mode="y")):
        with pytest.raises(ValueError):
            SelectionConfig(**bad)


def test_running_bound_and_calibration_heights():
    E = np.array([4.0, 2.0, 6.0, 0.0])
    np.testing.assert_allclose(running_bound(E, 2.0), [np.inf, 8.0, 6.0, 8.0])
    seq = _with_dropouts(make_sequence("wave", "s9", seed=2, n_frames=60), seed=3)
    h = calibration_heights(seq.positions, seq.confidence, 10)
    for t in (0, 4, 9):
        assert h[t] == subject_height(seq.positions[:t + 1], seq.confidence[:t + 1])
    assert np.all(h[10:] == h[9])
    # the default path is untouched: one whole-sequence height
    P = preprocess(seq)
    Q = preprocess(seq, height_mode="calibration", calibration_frames=len(seq))
    np.testing.assert_allclose(P[-1], Q[-1], atol=1e-12)


def test_causal_fill_only_looks_back():
    seq = _with_dropouts(make_sequence("stir", "s9", seed=6, n_frames=40), seed=5)
    full = fill_untracked(seq.positions, seq.confidence, causal=True)
    for t in (0, 3, 17, 39):
        part = fill_untracked(seq.positions[:t + 1], seq.confidence[:t + 1], causal=True)
        np.testing.assert_array_equal(part, full[:t + 1])
    # a never-tracked joint sits on the torso in both modes
    np.testing.assert_array_equal(full[:, J["L_HAND"]], full[:, J["TORSO"]])
    # the R_KNEE is untracked at frames 0-4: on the torso causally, back-filled otherwise
    np.testing.assert_array_equal(full[:5, J["R_KNEE"]], full[:5, J["TORSO"]])
    back = fill_untracked(seq.positions, seq.confidence)
    assert not np.allclose(back[:5, J["R_KNEE"]], full[:5, J["R_KNEE"]])


# --- steady-rate windows (selection.StreamConfig) --------------------------------------

from recognizer.model import stream_windows_dataset, window_labels  # noqa: E402
from recognizer.selection import StreamConfig, sliding_bounds  # noqa: E402


def _steady_model(stream, cfg=None, normalize=False):
    cfg = cfg or causal_config()
    X, y = stream_windows_dataset(make_dataset(n_frames=200), cfg, stream, mirror=True)
    return ActivityModel(cfg, _forest(), normalize=normalize, stream=stream).fit_windows(X, y)


STEADY_CASES = {
    "global": (StreamConfig(window=30, hop=4), None, False),
    "global-normalised-filled": (StreamConfig(window=17, hop=3), causal_config(fill_untracked=True,
                                                                               calibration_frames=7), True),
    "plain+keypose": (StreamConfig(window=25, hop=5, global_features=False, keypose=True), None, True),
    "global+context": (StreamConfig(window=12, hop=4, context=45), None, True),
    "global+global-context": (StreamConfig(window=9, hop=2, context=40, context_mode="global"), None, False),
    "plain+context-filled": (StreamConfig(window=10, hop=3, global_features=False, context=33),
                              causal_config(fill_untracked=True, calibration_frames=5), False),
}


@pytest.mark.parametrize("case", sorted(STEADY_CASES))
def test_steady_events_equal_offline(case):
    stream, cfg, norm = STEADY_CASES[case]
    model = _steady_model(stream, cfg, norm)
    n_steady = 0
    for seq in _test_sequences():
        rec = StreamingRecognizer(model, fps=seq.fps)
        times = 7.0 + np.arange(len(seq)) / seq.fps
        events = rec.push_many(seq.positions, seq.confidence, times)
        steady = [e for e in events if e.kind == "steady"]
        keyp = [e for e in events if e.kind == "keypose"]
        pred = model.predict_steady(seq)
        w = pred.windows
        assert len(steady) == len(w) == len(seq) // stream.hop
        np.testing.assert_array_equal(np.array([e.bounds for e in steady]), w.bounds)
        np.testing.assert_array_equal(w.bounds, sliding_bounds(len(seq), stream.window, stream.hop))
        assert w.X.shape[1] == stream.n_features
        np.testing.assert_allclose(np.array([e.features for e in steady]), w.X, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array([e.shares for e in steady]), pred.proba, rtol=0, atol=1e-12)
        assert [e.activity for e in steady] == list(pred.labels)
        for e in steady:
            assert e.key_pose == e.last and e.t_last == pytest.approx(7.0 + e.last / seq.fps)
            assert e.t_first == pytest.approx(7.0 + e.first / seq.fps)
        if stream.keypose:        # the key-pose events are still those of the offline pipeline
            kp_pred = model.predict(seq)
            assert [e.bounds for e in keyp] == [tuple(b) for b in kp_pred.windows.bounds][:len(keyp)]
            assert [e.activity for e in keyp] == list(kp_pred.labels)[:len(keyp)]
        else:
            assert keyp == []
        n_steady += len(steady)
    assert n_steady > 100


def test_sliding_bounds_and_window_labels():
    b = sliding_bounds(12, 5, 3)
    np.testing.assert_array_equal(b, [[0, 2], [1, 5], [4, 8], [7, 11]])
    assert sliding_bounds(2, 5, 3).shape == (0, 2)
    labels = np.array(["a"] * 6 + ["b"] * 4)
    bounds = np.array([[0, 9], [3, 9], [5, 8], [6, 9]])
    assert list(window_labels(labels, bounds)) == ["a", "b", "b", "b"]   # [3, 9]: a 3, b 4
    assert list(window_labels(labels, bounds, "last")) == ["b", "b", "b", "b"]
    assert list(window_labels(labels, [[0, 9], [1, 9]], "transition", 0.6)) == ["a", "transition"]
    with pytest.raises(ValueError, match="labels must be one of"):
        window_labels(labels, bounds, "vote")


def test_stream_config_validation():
    with pytest.raises(ValueError, match="StreamConfig.window"):
        StreamConfig(window=1)
    with pytest.raises(ValueError, match="keypose answers need global_features=False"):
        StreamConfig(keypose=True)
    with pytest.raises(ValueError, match="smooth_mode"):
        StreamConfig(smooth_mode="median")
    assert StreamConfig().n_features == 276 and StreamConfig(global_features=False).n_features == 264
    assert StreamConfig(window=30, context=90).n_features == 276 + 144 + 6
    assert StreamConfig(window=30, context=90, global_features=False).n_features == 264 + 144
    with pytest.raises(ValueError, match="keypose answers need context=0"):
        StreamConfig(window=30, context=60, keypose=True, global_features=False)
    assert StreamConfig(window=30, context=90, context_mode="global").n_features == 276 + 6
    with pytest.raises(ValueError, match="context_mode='global' needs global_features"):
        StreamConfig(window=30, context=60, context_mode="global", global_features=False)
    with pytest.raises(ValueError, match="StreamConfig.context_mode"):
        StreamConfig(window=30, context=60, context_mode="all")
    for bad in (30, 10, -1, True, 2.5):
        with pytest.raises(ValueError, match="StreamConfig.context"):
            StreamConfig(window=30, context=bad)


def test_context_features_from_definition():
    """The context block of a steady window closing at t: max / min of each dynamic feature
    over the frames strictly inside [max(0, t - C + 1), t]; torso displacement and speed
    extremes over the same frames; the short window's features are unchanged."""
    from recognizer.selection import _per_frame_features, global_frame_features, sliding_windows

    seq = make_sequence("wave", "s9", seed=4, n_frames=80)
    P = preprocess(seq)
    G = global_frame_features(seq.positions, 1.7, seq.fps)
    W, C, hop = 8, 20, 5
    short = sliding_windows(P, seq.fps, W, hop, G)
    long = sliding_windows(P, seq.fps, W, hop, G, context=C)
    np.testing.assert_array_equal(long.X[:, :276], short.X)
    _, dyn = _per_frame_features(P, seq.fps)
    for row, (_, t) in zip(long.X, long.bounds):
        a = max(0, t - C + 1)
        inner = slice(a + 1, t) if t - a >= 2 else slice(max(a, 1), t + 1)
        np.testing.assert_array_equal(row[276:276 + 72], dyn[inner].max(axis=0))
        np.testing.assert_array_equal(row[276 + 72:276 + 144], dyn[inner].min(axis=0))
        g = row[276 + 144:]
        assert g[0] == G[t, 4] - G[a, 4]
        assert g[1] == pytest.approx(np.hypot(G[t, 3] - G[a, 3], G[t, 5] - G[a, 5]), abs=1e-15)
        np.testing.assert_array_equal(g[2:4], G[inner, 6:8].max(axis=0))
        np.testing.assert_array_equal(g[4:6], G[inner, 6:8].min(axis=0))
    glob = sliding_windows(P, seq.fps, W, hop, G, context=C, context_mode="global")
    np.testing.assert_array_equal(glob.X, np.concatenate([short.X, long.X[:, 276 + 144:]], axis=1))
    with pytest.raises(ValueError, match="context must be 0 or > window"):
        sliding_windows(P, seq.fps, W, hop, G, context=W)
