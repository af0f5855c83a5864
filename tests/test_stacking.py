"""recognizer.stacking: the second stage over the recent steady answers."""

from __future__ import annotations

import numpy as np
import pytest

import harsim.envs.stream_model as sm  # before any numba kernel (harsim checks the threading layer)

from recognizer.model import ActivityModel
from recognizer.stacking import AnswerStacker, StackConfig, history_features
from recognizer.stream import StreamRecognizer
from recognizer.validate import ModelFileError

from test_stream import _labelled_stream


def test_history_features_lags_and_means_clamp_to_the_first_answer():
    hist = np.arange(12, dtype=float).reshape(6, 2)         # answers 0..5, newest last
    x = history_features(hist, (0, 1, 8), (2, 10))
    assert x.shape == (StackConfig(lags=(0, 1, 8), means=(2, 10)).n_features(2),) == (10,)
    np.testing.assert_array_equal(x[0:2], hist[5])          # lag 0: the newest
    np.testing.assert_array_equal(x[2:4], hist[4])
    np.testing.assert_array_equal(x[4:6], hist[0])          # lag 8 reaches before answer 0
    np.testing.assert_array_equal(x[6:8], hist[4:].mean(0))
    np.testing.assert_array_equal(x[8:10], hist.mean(0))    # a 10-answer mean over the 6 there are
    assert StackConfig().history == 60 and StackConfig(lags=(0, 70), means=(5,)).history == 71


@pytest.mark.parametrize("bad", [dict(lags=()), dict(lags=(0, 0)), dict(lags=(-1,)), dict(means=(0,)),
                                 dict(C=0.0), dict(C=float("nan")), dict(lags=[0, 1]), dict(lags=(0, 1.5))])
def test_stack_config_refuses_bad_values(bad):
    with pytest.raises(ValueError, match="StackConfig"):
        StackConfig(**bad)


def _streams(rng, n_streams=40, n=120):
    """Class shares that name the true class only 2 answers late and flicker: a history helps."""
    out = []
    for _ in range(n_streams):
        y = np.repeat(rng.integers(0, 3, size=n // 20), 20)
        late = np.concatenate([[y[0], y[0]], y[:-2]])
        P = np.full((n, 4), 0.05)
        P[np.arange(n), late] = 0.6
        flip = rng.random(n) < 0.3
        P[np.flatnonzero(flip), rng.integers(0, 3, size=int(flip.sum()))] += 0.7
        out.append((P / P.sum(1, keepdims=True), y))
    return out


def test_fit_learns_from_the_history_and_transform_is_causal():
    rng = np.random.default_rng(0)
    train, test = _streams(rng), _streams(rng, 20)
    st = AnswerStacker.fit(train, 4, StackConfig(lags=(0, 1, 2, 4), means=(5,)))
    assert st.columns.tolist() == [0, 1, 2]                 # class 3 never asked for: share 0
    raw = np.mean(np.concatenate([P.argmax(1) == y for P, y in test]))
    stacked = np.mean(np.concatenate([st.transform(P).argmax(1) == y for P, y in test]))
    assert stacked > raw + 0.1
    P = test[0][0]
    out = st.transform(P)
    np.testing.assert_allclose(out.sum(1), 1.0)
    assert (out[:, 3] == 0).all()
    # row i depends on rows ..i only, and equals `shares` on the same history
    P2 = P.copy()
    P2[50:] = np.roll(P2[50:], 1, axis=1)
    np.testing.assert_array_equal(st.transform(P2)[:50], out[:50])
    for i in (0, 3, 49, 119):
        np.testing.assert_array_equal(st.shares(P[max(0, i + 1 - st.config.history):i + 1]), out[i])
    # deterministic
    again = AnswerStacker.fit(train, 4, StackConfig(lags=(0, 1, 2, 4), means=(5,)))
    np.testing.assert_array_equal(again.coef, st.coef)


def test_fit_checks_its_input():
    with pytest.raises(ValueError, match="no answers"):
        AnswerStacker.fit([], 3)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        AnswerStacker.fit([(np.zeros((4, 2)), np.zeros(4, int))], 3)
    with pytest.raises(ValueError, match="at least 2 classes"):
        AnswerStacker.fit([(np.full((4, 3), 1 / 3), np.zeros(4, int))], 3)
    with pytest.raises(ValueError, match="class indices"):
        AnswerStacker.fit([(np.full((4, 3), 1 / 3), np.array([0, 1, 5, 1]))], 3)


@pytest.fixture(scope="module")
def stacked_model():
    acts = ("wave", "stir", "drink")
    settings = {"n_estimators": 6, "window": 20, "hop": 4, "train_hop": 6}
    train = [_labelled_stream(s, acts=acts) for s in (0, 7)]
    stack = [_labelled_stream(s, acts=acts[::-1]) for s in (13, 19)]
    return sm.train_stream_model(settings, sims=train, stack_sims=stack)


def test_stream_answers_equal_offline_stacked_answers(stacked_model):
    assert stacked_model.stacker is not None and stacked_model.stacker.n_classes == len(stacked_model.classes_)
    seq = _labelled_stream(50, acts=("stir", "wave", "drink"))
    rec = StreamRecognizer(stacked_model)
    track = rec.run(seq.positions, seq.confidence)
    pred = stacked_model.predict_answers(seq)
    ends = pred.windows.bounds[:, 1]
    np.testing.assert_allclose(track.shares[ends, :len(stacked_model.classes_)], pred.proba, atol=1e-9)
    assert [track.activity(int(e)) for e in ends] == list(pred.labels)
    raw = stacked_model.predict_steady(seq)
    assert not np.allclose(raw.proba, pred.proba)          # the stacker changed the shares
    rec.reset()
    for i in range(0, len(seq)):
        a = rec.push(seq.positions[i], seq.confidence[i])
        assert a.label == track.label[i]
    with pytest.raises(ValueError, match="stack_sims"):
        sm.train_stream_model({"n_estimators": 2}, sims=[seq])


def test_stacker_saved_loaded_and_checked(stacked_model, tmp_path):
    path = stacked_model.save(tmp_path / "m.npz")
    back = ActivityModel.load(path)
    np.testing.assert_array_equal(back.stacker.coef, stacked_model.stacker.coef)
    assert back.stacker.config == stacked_model.stacker.config
    seq = _labelled_stream(60)
    a = StreamRecognizer(stacked_model).run(seq.positions, seq.confidence)
    b = StreamRecognizer(back).run(seq.positions, seq.confidence)
    np.testing.assert_array_equal(a.label, b.label)
    f = dict(np.load(path, allow_pickle=False))

    def refused(name, match, **change):
        g = {**f, **change}
        np.savez(tmp_path / name, **g)
        with pytest.raises(ModelFileError, match=match):
            ActivityModel.load(tmp_path / name)

    coef = f["stacker.coef"].copy()
    coef[0, 3] = np.nan
    refused("nan.npz", r"nan\.npz: stacker\.coef\[0, 3\] is nan", **{"stacker.coef": coef})
    refused("shape.npz", r"shape\.npz: stacker: coef", **{"stacker.coef": f["stacker.coef"][:, 1:]})
    refused("cols.npz", r"cols\.npz: stacker: columns", **{"stacker.columns": f["stacker.columns"] + 5})
    refused("cfg.npz", r"cfg\.npz: stacker\.config: unknown field", **{"stacker.config": np.array('{"lag": [0]}')})
    refused("cfg2.npz", r"cfg2\.npz: stacker\.config: StackConfig\.means",
            **{"stacker.config": np.array('{"means": [0]}')})
    refused("v2.npz", r"v2\.npz: stacker arrays in a version 2", model_format_version=np.array(2))
    g = {k: v for k, v in f.items() if k != "stacker.intercept"}
    np.savez(tmp_path / "part.npz", **g)
    with pytest.raises(ModelFileError, match=r"part\.npz: stacker\.intercept is missing"):
        ActivityModel.load(tmp_path / "part.npz")


def test_attach_stacker_needs_steady_answers_only(stacked_model):
    import dataclasses

    m = ActivityModel(stacked_model.config, stacked_model.forest, normalize=True,
                      stream=dataclasses.replace(stacked_model.stream_config, keypose=True, global_features=False,
                                                context_mode="dynamic", context=0))
    with pytest.raises(ValueError, match="keypose=False"):
        m.attach_stacker(stacked_model.stacker)
    m = ActivityModel(stacked_model.config, stacked_model.forest, normalize=True,
                      stream=dataclasses.replace(stacked_model.stream_config, smooth=3))
    with pytest.raises(ValueError, match="smooth=1"):
        m.attach_stacker(stacked_model.stacker)
    with pytest.raises(TypeError, match="AnswerStacker"):
        m.attach_stacker("not a stacker")


def test_with_a_detector_the_falling_share_stays_the_forests():
    from recognizer.stream import FALLING

    from test_stream import _FakeFalls

    def falls(s, acts):
        q = _labelled_stream(s, acts=acts)
        q.labels = np.where(q.labels == "drink", FALLING, q.labels).astype(object)
        return q

    acts = ("wave", "drink", "stir")
    settings = {"n_estimators": 6, "window": 20, "hop": 4, "train_hop": 6}
    model = sm.train_stream_model(settings, sims=[falls(s, acts) for s in (0, 7)],
                                  stack_sims=[falls(s, acts[::-1]) for s in (13, 19)])
    assert FALLING in model.classes_

    class Never(_FakeFalls):
        def push(self, frame, conf, t):
            super().push(frame, conf, t)
            return 0

    seq = falls(50, acts)
    gated = StreamRecognizer(model, fall_detector=Never()).run(seq.positions, seq.confidence)
    pred, raw = model.predict_answers(seq), model.predict_steady(seq)
    ends = pred.windows.bounds[:, 1]
    fc, mc = list(gated.classes).index(FALLING), list(model.classes_).index(FALLING)
    np.testing.assert_allclose(gated.shares[ends, fc], raw.proba[:, mc], atol=1e-9)     # the forest's
    others = [i for i, c in enumerate(model.classes_) if c != FALLING]
    cols = [list(gated.classes).index(model.classes_[i]) for i in others]
    np.testing.assert_allclose(gated.shares[np.ix_(ends, cols)], pred.proba[:, others], atol=1e-9)
    assert FALLING not in gated.activities()
    alone = StreamRecognizer(model).run(seq.positions, seq.confidence)       # no detector: the stacker's
    np.testing.assert_allclose(alone.shares[ends, fc], pred.proba[:, mc], atol=1e-9)


# ---------------------------------------------------------------------------- motion features
def test_motion_features_now_changes_means_and_armed_clamp_to_the_first_frame():
    from recognizer.falls import N_SIGNALS
    from recognizer.stacking import MOTION_SIGNALS, motion_features

    rng = np.random.default_rng(3)
    sig = rng.normal(size=(8, N_SIGNALS))
    armed = np.array([False] * 3 + [True] * 5)
    x = motion_features(sig, armed, (2, 20), 4)
    S = sig[:, MOTION_SIGNALS]
    m = len(MOTION_SIGNALS)
    assert m == N_SIGNALS - 1 and x.shape == (StackConfig(motion=True, motion_lags=(2, 20)).n_motion_features(),)
    assert x.shape == (4 * m + 1,)
    np.testing.assert_array_equal(x[:m], S[7])
    np.testing.assert_array_equal(x[m:2 * m], S[7] - S[5])
    np.testing.assert_array_equal(x[2 * m:3 * m], S[7] - S[0])                # lag 20 reaches before frame 0
    np.testing.assert_array_equal(x[3 * m:4 * m], np.abs(S[4:]).mean(0))
    assert x[-1] == 1.0 and motion_features(sig[:2], armed[:2], (2,), 4)[-1] == 0.0


def test_stack_config_motion_fields_checked_and_kept_in_json():
    cfg = StackConfig(motion=True, motion_lags=(3, 9), motion_mean=5)
    assert cfg.motion_history == 10 and StackConfig().motion_history == 0
    assert StackConfig().n_features(4) == 8 * 4 and cfg.n_features(4) == 8 * 4 + 4 * 7 + 1
    import json
    assert StackConfig.from_json(json.loads(cfg.to_json()), "f") == cfg
    assert "motion" not in json.loads(StackConfig().to_json())     # files of stackers without motion unchanged
    for bad in (dict(motion=1), dict(motion=True, motion_lags=(0,)), dict(motion_mean=0), dict(motion_mean=2.5)):
        with pytest.raises(ValueError, match="StackConfig.motion"):
            StackConfig(**bad)


def test_folded_scaling_gives_the_regressions_own_probabilities():
    """coef / intercept of raw rows equal scikit-learn's regression on the standardised rows."""
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(1)
    train = _streams(rng)
    cfg = StackConfig(lags=(0, 1, 2), means=(5,))
    st = AnswerStacker.fit(train, 4, cfg)
    H = cfg.history
    X = np.concatenate([np.stack([history_features(P[max(0, i + 1 - H):i + 1], cfg.lags, cfg.means)
                                  for i in range(len(P))]) for P, _ in train])
    y = np.concatenate([y for _, y in train])
    mu, sd = X.mean(0), X.std(0)
    lr = LogisticRegression(C=1.0, max_iter=300, tol=1e-3).fit((X - mu) / sd, y)
    P = train[0][0]
    ref = lr.predict_proba((X[:len(P)] - mu) / sd)
    np.testing.assert_allclose(st.transform(P)[:, st.columns], ref, atol=1e-9)


def test_motion_stacker_online_equals_offline_and_its_file_is_checked(stacked_model, tmp_path):
    st = stacked_model.stacker
    assert st.config.motion and st.signal_params is not None          # the default stream model's choice
    assert (st.hidden[0][0] if st.hidden else st.coef).shape[1] == st.config.n_features(len(stacked_model.classes_))
    seq = _labelled_stream(51, acts=("drink", "stir", "wave"))
    ends = stacked_model.predict_steady(seq).windows.bounds[:, 1]
    rows = st.motion_rows(seq.positions, seq.confidence, seq.fps, ends)
    rec = StreamRecognizer(stacked_model)
    seen = []
    orig = st.shares
    try:                                  # the rows the online stacker reads, frame by frame
        st.shares = lambda hist, motion=None: (seen.append(motion), orig(hist, motion))[1]
        rec.run(seq.positions, seq.confidence)
    finally:
        del st.shares
    np.testing.assert_array_equal(np.stack(seen), rows)
    with pytest.raises(ValueError, match="motion features"):
        st.transform(stacked_model.predict_steady(seq).proba)
    with pytest.raises(ValueError, match=r"motion rows must be"):
        st.transform(stacked_model.predict_steady(seq).proba, rows[:, 1:])

    path = stacked_model.save(tmp_path / "m.npz")
    f = dict(np.load(path, allow_pickle=False))
    assert ActivityModel.load(path).stacker.signal_params == st.signal_params

    def refused(name, match, drop=(), **change):
        g = {k: v for k, v in {**f, **change}.items() if k not in drop}
        np.savez(tmp_path / name, **g)
        with pytest.raises(ModelFileError, match=match):
            ActivityModel.load(tmp_path / name)

    refused("v3.npz", r"v3\.npz: a stacker with motion features or hidden layers in a version 3",
            model_format_version=np.array(3))
    refused("nosig.npz", r"nosig\.npz: stacker\.signal_params is missing", drop=("stacker.signal_params",))
    refused("badsig.npz", r"badsig\.npz: .*smooth_s", **{"stacker.signal_params": np.array('{"smooth_s": -1}')})
    refused("extra.npz", r"extra\.npz: stacker\.signal_params in a stacker without motion",
            **{"stacker.config": np.array(StackConfig().to_json())})


# ---------------------------------------------------------------------------- the perceptron
@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")     # the reference's epoch cap
def test_perceptron_stacker_gives_scikit_learns_probabilities_and_learns():
    from sklearn.neural_network import MLPClassifier

    rng = np.random.default_rng(2)
    train, test = _streams(rng), _streams(rng, 20)
    cfg = StackConfig(lags=(0, 1, 2, 4), means=(5,), hidden=(8,), alpha=1e-3)
    st = AnswerStacker.fit(train, 4, cfg)
    assert [w.shape for w, _ in st.hidden] == [(8, cfg.n_features(4))] and st.coef.shape == (3, 8)
    H = cfg.history
    X = np.concatenate([np.stack([history_features(P[max(0, i + 1 - H):i + 1], cfg.lags, cfg.means)
                                  for i in range(len(P))]) for P, _ in train])
    y = np.concatenate([y for _, y in train])
    mu, sd = X.mean(0), X.std(0)
    ref = MLPClassifier(hidden_layer_sizes=(8,), alpha=1e-3, early_stopping=True, max_iter=60,
                        random_state=0).fit((X - mu) / sd, y)
    P = train[0][0]
    np.testing.assert_allclose(st.transform(P)[:, st.columns], ref.predict_proba((X[:len(P)] - mu) / sd), atol=1e-9)
    raw = np.mean(np.concatenate([P.argmax(1) == y for P, y in test]))
    assert np.mean(np.concatenate([st.transform(P).argmax(1) == y for P, y in test])) > raw + 0.1
    again = AnswerStacker.fit(train, 4, cfg)
    np.testing.assert_array_equal(again.hidden[0][0], st.hidden[0][0])      # deterministic


def test_two_classes_give_two_logits():
    rng = np.random.default_rng(4)
    streams = [(P[:, :2] / P[:, :2].sum(1, keepdims=True), np.minimum(y, 1)) for P, y in _streams(rng, 10)]
    for cfg in (StackConfig(lags=(0, 1), means=()), StackConfig(lags=(0, 1), means=(), hidden=(4,))):
        st = AnswerStacker.fit(streams, 2, cfg)
        assert st.coef.shape[0] == 2
        out = st.transform(streams[0][0])
        np.testing.assert_allclose(out.sum(1), 1.0)


@pytest.mark.parametrize("bad", [dict(hidden=(0,)), dict(hidden=(8,) * 5), dict(hidden=(10_000,)),
                                 dict(alpha=-1.0), dict(alpha=float("inf")), dict(hidden=[8])])
def test_stack_config_refuses_bad_perceptrons(bad):
    with pytest.raises(ValueError, match="StackConfig"):
        StackConfig(**bad)


def test_perceptron_stacker_in_a_model_file_is_checked(tmp_path):
    acts = ("wave", "stir", "drink")
    settings = {"n_estimators": 6, "window": 20, "hop": 4, "train_hop": 6, "stack_hidden": [6, 5]}
    model = sm.train_stream_model(settings, sims=[_labelled_stream(s, acts=acts) for s in (0, 7)],
                                  stack_sims=[_labelled_stream(s, acts=acts[::-1]) for s in (13, 19)])
    assert model.stacker.config.hidden == (6, 5) and len(model.stacker.hidden) == 2
    seq = _labelled_stream(52, acts=("stir", "wave", "drink"))
    track = StreamRecognizer(model).run(seq.positions, seq.confidence)
    pred = model.predict_answers(seq)
    np.testing.assert_allclose(track.shares[pred.windows.bounds[:, 1], :len(model.classes_)], pred.proba, atol=1e-9)
    path = model.save(tmp_path / "mlp.npz")
    back = ActivityModel.load(path)
    np.testing.assert_array_equal(StreamRecognizer(back).run(seq.positions, seq.confidence).label, track.label)
    f = dict(np.load(path, allow_pickle=False))

    def refused(name, match, drop=(), **change):
        g = {k: v for k, v in {**f, **change}.items() if k not in drop}
        np.savez(tmp_path / name, **g)
        with pytest.raises(ModelFileError, match=match):
            ActivityModel.load(tmp_path / name)

    refused("miss.npz", r"miss\.npz: stacker\.hidden1\.bias is missing", drop=("stacker.hidden1.bias",))
    refused("extra.npz", r"extra\.npz: stacker\.hidden2\.weight in a stacker of 2 hidden",
            **{"stacker.hidden2.weight": f["stacker.hidden1.weight"]})
    refused("shape.npz", r"shape\.npz: stacker: hidden layer 1",
            **{"stacker.hidden1.weight": f["stacker.hidden1.weight"][:, 1:]})
    w = f["stacker.hidden0.weight"].copy()
    w[2, 1] = np.inf
    refused("inf.npz", r"inf\.npz: stacker\.hidden0\.weight", **{"stacker.hidden0.weight": w})


def test_an_attached_detector_with_the_stackers_parameters_is_run_once(stacked_model):
    """A FallDetector with the stacker's signal parameters gives the stacker its signals (one push a frame);
    any other detector leaves the stacker its own: the same answers either way."""
    from recognizer.falls import FallDetector

    class Wrapped:                          # the same detector, but not a FallDetector: not shared
        def __init__(self):
            self.d = FallDetector(stacked_model.stacker.signal_params)

        def reset(self):
            self.d.reset()

        def push(self, frame, conf, t):
            return self.d.push(frame, conf, t)

        @property
        def armed(self):
            return self.d.armed

    seq = _labelled_stream(53, acts=("wave", "drink", "stir"))
    det = FallDetector(stacked_model.stacker.signal_params)
    shared = StreamRecognizer(stacked_model, fall_detector=det)
    own = StreamRecognizer(stacked_model, fall_detector=Wrapped())
    assert shared._motion is det and own._motion is not own.fall_detector
    a = shared.run(seq.positions, seq.confidence)
    b = own.run(seq.positions, seq.confidence)
    for field in ("label", "shares", "fall", "armed", "new"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    other = StreamRecognizer(stacked_model, fall_detector=FallDetector(stacked_model.stacker.signal_params
                                                                       .replace(smooth_s=0.2)))
    assert other._motion is not other.fall_detector
    shared.reset()                          # reset resets the shared detector once, and the stream again
    np.testing.assert_array_equal(shared.run(seq.positions, seq.confidence).label, a.label)
