"""recognizer.stream: the per-frame current answer."""

from __future__ import annotations

import numpy as np
import pytest

import harsim.envs.stream_model as sm  # before any numba parallel kernel (harsim checks the threading layer)

from recognizer.forest import DEForestClassifier
from recognizer.model import ActivityModel
from recognizer.online import StreamingRecognizer
from recognizer.selection import causal_config
from recognizer.stream import FALLING, NONE, TRANSITION, UNKNOWN_CODE, StreamRecognizer, Track, code_name
from synthetic import make_dataset, make_sequence


def _forest(n=10, thr=0.3):
    return DEForestClassifier(n_estimators=n, random_state=3, n_jobs=1, unknown_threshold=thr)


@pytest.fixture(scope="module")
def model():
    return ActivityModel(causal_config(), _forest()).fit(make_dataset(n_frames=240))


def _long_stream():
    seqs = [make_sequence(a, "s9", seed=40 + i, n_frames=200) for i, a in enumerate(("wave", "stir", "drink"))]
    pos = np.concatenate([s.positions for s in seqs])
    conf = np.concatenate([s.confidence for s in seqs])
    return pos, conf


class _FakeFalls:
    """A stand-in detector: suspected from frame 100, confirmed from 130, armed after 10 frames."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.n = 0
        self.armed = False

    def push(self, frame, conf, t):
        n = self.n
        self.n += 1
        self.armed = n >= 10
        return 2 if n >= 130 else 1 if n >= 100 else 0


def test_run_equals_push_and_keypose_events(model):
    pos, conf = _long_stream()
    times = 5.0 + np.arange(len(pos)) / 30.0
    rec = StreamRecognizer(model)
    track = rec.run(pos, conf, times)
    assert isinstance(track, Track) and len(track) == len(pos)
    assert track.label.dtype == np.int16 and track.shares.dtype == np.float32
    assert track.since.dtype == np.float32 and track.fall.dtype == np.int8 and track.armed.dtype == bool
    rec.reset()
    for i in range(len(pos)):
        a = rec.push(pos[i], conf[i], times[i])
        assert a.label == track.label[i] and a.new == track.new[i] and a.since == track.since[i]
        np.testing.assert_array_equal(a.shares, track.shares[i])
        assert a.activity == track.activity(i)
    # the answer is the latest key-pose event of the plain streaming recognizer
    kp = StreamingRecognizer(model)
    current = "none"
    names = track.activities()
    for i in range(len(pos)):
        ev = kp.push(pos[i], conf[i], times[i])
        if ev is not None:
            current = ev.activity
        assert names[i] == current
    assert track.classes[-1] == FALLING and FALLING not in model.classes_
    assert (track.fall == 0).all() and not track.armed.any()


def test_new_and_since_follow_changes(model):
    pos, conf = _long_stream()
    track = StreamRecognizer(model).run(pos, conf)
    assert track.label[0] == NONE and not track.new[0] and track.since[0] == 0
    changed = np.r_[False, track.label[1:] != track.label[:-1]]
    np.testing.assert_array_equal(track.new, changed)
    last = 0
    for i in range(len(pos)):
        if track.new[i]:
            last = i
        assert track.since[i] == pytest.approx((i - last) / 30.0, abs=1e-5)
    assert (track.label >= 0).any()


def test_fall_detector_wired(model):
    pos, conf = _long_stream()
    track = StreamRecognizer(model, fall_detector=_FakeFalls()).run(pos, conf)
    np.testing.assert_array_equal(track.fall[:100], 0)
    np.testing.assert_array_equal(track.fall[100:130], 1)
    np.testing.assert_array_equal(track.fall[130:], 2)
    np.testing.assert_array_equal(track.armed, np.arange(len(pos)) >= 10)
    assert all(a == FALLING for a in track.activities()[130:])
    assert track.new[130] or track.label[129] == track.classes.index(FALLING)
    assert track.activity(130 / 30.0 + 1e-9) == FALLING
    # reset forgets the detector's state too
    rec = StreamRecognizer(model, fall_detector=_FakeFalls())
    rec.run(pos[:150], conf[:150])
    rec.reset()
    assert rec.push(pos[0], conf[0], 0.0).fall == 0


def test_codes_and_errors(model):
    assert code_name(NONE, ("a",)) == "none" and code_name(UNKNOWN_CODE, ("a",)) == "unknown"
    assert code_name(TRANSITION, ("a",)) == "transition" and code_name(0, ("a",)) == "a"
    with pytest.raises(ValueError, match="label -7"):
        code_name(-7, ("a",))
    rec = StreamRecognizer(model)
    with pytest.raises(ValueError, match=r"\(T, 15, 3\)"):
        rec.run(np.zeros((10, 14, 3)), np.ones((10, 14)))
    with pytest.raises(ValueError, match="fps"):
        StreamRecognizer(model, fps=0)


# --- steady-rate models ----------------------------------------------------------------

import dataclasses  # noqa: E402

from recognizer.model import stream_windows_dataset  # noqa: E402
from recognizer.selection import StreamConfig  # noqa: E402
from recognizer.skeleton import Sequence  # noqa: E402


def _labelled_stream(seed=0, acts=("wave", "stir", "drink", "still"), n=150):
    seqs = [make_sequence(a, "s9", seed=seed + i, n_frames=n) for i, a in enumerate(acts)]
    return Sequence(np.concatenate([s.positions for s in seqs]), np.concatenate([s.confidence for s in seqs]),
                    fps=30.0, labels=np.concatenate([[a] * n for a in acts]).astype(object),
                    meta={"id": f"stream-{seed}"})


@pytest.fixture(scope="module")
def steady_model():
    stream = StreamConfig(window=24, hop=4)
    cfg = causal_config()
    X, y = stream_windows_dataset([_labelled_stream(s) for s in (0, 10, 20)], cfg, stream)
    return ActivityModel(cfg, _forest(thr=0.0), normalize=True, stream=stream).fit_windows(X, y)


def test_steady_answer_is_latest_offline_window(steady_model):
    seq = _labelled_stream(100)
    track = StreamRecognizer(steady_model).run(seq.positions, seq.confidence)
    pred = steady_model.predict_steady(seq)
    ends = pred.windows.bounds[:, 1]
    k = np.searchsorted(ends, np.arange(len(seq)), side="right") - 1      # latest window closed by t
    expect = np.where(k >= 0, pred.labels[np.maximum(k, 0)], "none")
    assert track.activities() == list(expect)
    np.testing.assert_allclose(track.shares[ends, :len(steady_model.classes_)], pred.proba, atol=1e-6)
    assert set(track.classes) == set(steady_model.classes_) | {FALLING}
    assert np.mean(np.array(track.activities()) == seq.labels) > 0.5


@pytest.mark.parametrize("mode", ["mean", "ema"])
def test_smoothed_run_equals_push(steady_model, mode):
    m = ActivityModel(steady_model.config, steady_model.forest, normalize=True,
                      stream=dataclasses.replace(steady_model.stream_config, smooth=3, smooth_mode=mode))
    m.normalizer = steady_model.normalizer
    seq = _labelled_stream(200)
    rec = StreamRecognizer(m)
    track = rec.run(seq.positions, seq.confidence)
    rec.reset()
    pred = steady_model.predict_steady(seq)
    ends = pred.windows.bounds[:, 1]
    smoothed = []
    avg = None
    for i, p in enumerate(pred.proba):
        if mode == "mean":
            avg = pred.proba[max(0, i - 2):i + 1].mean(axis=0)
        else:
            avg = p if avg is None else p / 3 + (1 - 1 / 3) * avg
        smoothed.append(int(np.argmax(avg)))
    names = [str(c) for c in steady_model.classes_]
    assert [track.activity(int(e)) for e in ends] == [names[s] for s in smoothed]
    for i in range(len(seq)):
        a = rec.push(seq.positions[i], seq.confidence[i])
        assert a.label == track.label[i] and a.since == track.since[i]


def test_stream_model_save_load(steady_model, tmp_path):
    path = steady_model.save(tmp_path / "m.npz")
    back = ActivityModel.load(path)
    assert back.stream_config == steady_model.stream_config
    seq = _labelled_stream(300)
    a = StreamRecognizer(steady_model).run(seq.positions, seq.confidence)
    b = StreamRecognizer(back).run(seq.positions, seq.confidence)
    np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_array_equal(a.shares, b.shares)
    # a damaged stream_config is refused with the file named
    f = dict(np.load(path, allow_pickle=False))
    f["stream_config"] = np.array('{"window": 1, "hop": 4}')
    np.savez(tmp_path / "bad.npz", **f)
    with pytest.raises(ValueError, match=r"bad\.npz.*StreamConfig\.window"):
        ActivityModel.load(tmp_path / "bad.npz")
    f["stream_config"] = np.array('{"windw": 30}')
    np.savez(tmp_path / "bad2.npz", **f)
    with pytest.raises(ValueError, match=r"bad2\.npz: stream_config"):
        ActivityModel.load(tmp_path / "bad2.npz")
    with pytest.raises(ValueError, match="Approach II"):
        ActivityModel(dataclasses.replace(causal_config(), approach=1), stream=StreamConfig())


# --- harsim.envs.stream_model ---------------------------------------------------------------

def test_train_stream_model_classes_from_data_and_scores():
    train = [_labelled_stream(s, acts=("wave", "stir", "drink")) for s in (0, 7)]
    settings = {"n_estimators": 6, "window": 20, "hop": 4, "train_hop": 6, "stacker": False}
    model = sm.train_stream_model(settings, sims=train)
    assert sorted(model.classes_) == ["drink", "stir", "wave"]          # whatever the streams hold
    assert model.stream_config == sm.stream_config_of({**sm.TRAINING_SETTINGS, **settings})
    val = [_labelled_stream(50, acts=("wave", "stir", "drink"))]
    sc = sm.frame_scores(model, val)
    track = StreamRecognizer(model).run(val[0].positions, val[0].confidence)
    acc = np.mean(np.array(track.activities()) == val[0].labels)
    assert sc["frame_accuracy"] == pytest.approx(acc) and sc["frames"] == len(val[0])
    assert 0 < sc["coverage"] <= 1 and set(sc["recall"]) == {"wave", "stir", "drink"}
    # the transition mode adds a class that the stream reports as code -3
    tmodel = sm.train_stream_model({**settings, "labels": "transition", "transition_share": 0.95}, sims=train)
    assert "transition" in tmodel.classes_
    rec = StreamRecognizer(tmodel)
    assert "transition" not in rec.classes
    t_on = rec.run(val[0].positions, val[0].confidence)
    assert (t_on.label == TRANSITION).any()                     # windows across the two boundaries
    tmodel.stream_config = dataclasses.replace(tmodel.stream_config, transition_answers=False)
    t_off = StreamRecognizer(tmodel).run(val[0].positions, val[0].confidence)
    assert not (t_off.label == TRANSITION).any()
    keep = t_on.label >= 0                                      # elsewhere the same answers
    np.testing.assert_array_equal(t_off.label[keep], t_on.label[keep])


def test_stream_model_settings_checked_and_keyed():
    with pytest.raises(ValueError, match="unknown key"):
        sm.train_stream_model({"windows": 3}, sims=[])
    with pytest.raises(ValueError, match="never test"):
        sm.train_stream_model({"split": "test"}, sims=[])
    p1 = sm.stream_model_path()
    assert p1 == sm.stream_model_path(dict(sm.TRAINING_SETTINGS)) and p1.name.startswith("stream-")
    assert sm.stream_model_path({"window": 31}) != p1
    assert sm.stream_model_path({"context": sm.TRAINING_SETTINGS["context"] + 30}) != p1
    with pytest.raises(ValueError, match="class_weight must be one of"):
        sm.train_stream_model({"class_weight": "inverse"}, sims=[])
    assert sm.stream_config_of({**sm.TRAINING_SETTINGS, "context": 120}).context == 120


def test_balanced_resample_draws_equal_class_counts():
    y = np.array(["a"] * 90 + ["b"] * 9 + ["c"] * 21, dtype=object)
    idx = sm.balanced_resample(y, 7)
    assert len(idx) == 120 and np.all(np.diff(idx) >= 0)
    names, counts = np.unique(y[idx], return_counts=True)
    assert list(names) == ["a", "b", "c"] and list(counts) == [40, 40, 40]
    # the large class is subsampled without repeats; the small ones are repeated
    a = idx[y[idx] == "a"]
    assert len(np.unique(a)) == 40
    assert set(idx[y[idx] == "b"]) <= set(range(90, 99))
    np.testing.assert_array_equal(idx, sm.balanced_resample(y, 7))
    assert not np.array_equal(idx, sm.balanced_resample(y, 8))


def test_model_falling_only_with_detector_confirmation(steady_model):
    stream = steady_model.stream_config
    seqs = []
    for s in (0, 10):
        q = _labelled_stream(s)
        q.labels = np.where(q.labels == "drink", FALLING, q.labels).astype(object)   # a class named falling
        seqs.append(q)
    X, y = stream_windows_dataset(seqs, causal_config(), stream)
    model = ActivityModel(causal_config(), _forest(thr=0.0), stream=stream).fit_windows(X, y)
    test = _labelled_stream(100)
    alone = StreamRecognizer(model).run(test.positions, test.confidence)
    assert FALLING in alone.activities()                          # the model says it by itself

    class Never(_FakeFalls):
        def push(self, frame, conf, t):
            super().push(frame, conf, t)
            return 0

    gated = StreamRecognizer(model, fall_detector=Never()).run(test.positions, test.confidence)
    assert FALLING not in gated.activities() and (gated.label >= 0).any()
    np.testing.assert_array_equal(gated.shares, alone.shares)     # shares are the model's either way
    both = StreamRecognizer(model, fall_detector=Never(), model_falls=True).run(test.positions, test.confidence)
    assert both.activities() == alone.activities()
