"""recognizer.stream: the per-frame current answer."""

from __future__ import annotations

import numpy as np
import pytest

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
