"""`harsim stream-eval`: the scoring rules on hand-made tracks, then a small end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from harsim.studies import stream_eval as se
from recognizer.stream import Track

FPS = 30.0
CLASSES = ("sitting down", "walking", "waving with arm", "falling")
IDX = {c: i for i, c in enumerate(CLASSES)}
CODE = {"none": -1, "unknown": -2, "transition": -3}


def track(answers, fall=None, armed=None, classes=CLASSES):
    """A Track from per-frame answer names (a class, "none", "unknown" or "transition")."""
    idx = {c: i for i, c in enumerate(classes)}
    label = np.array([idx[a] if a in idx else CODE[a] for a in answers], dtype=np.int16)
    T = len(label)
    return Track(classes=tuple(classes), times=np.arange(T) / FPS, label=label,
                 shares=np.zeros((T, len(classes)), np.float32), new=np.zeros(T, bool),
                 since=np.zeros(T, np.float32),
                 fall=np.zeros(T, np.int8) if fall is None else np.asarray(fall, np.int8),
                 armed=np.ones(T, bool) if armed is None else np.asarray(armed, bool))


def runs(*parts):
    """[("walking", 10), ("none", 5)] -> a per-frame list."""
    return [name for name, n in parts for _ in range(n)]


# --------------------------------------------------------------------------- frames
def test_no_answer_unknown_and_transition_count_as_wrong_and_coverage():
    truth = runs(("walking", 40))
    ans = runs(("none", 10), ("unknown", 10), ("transition", 5), ("walking", 15))
    s = se.score_stream(truth, track(ans), fps=FPS, falls=[])
    r = se.summarize([s])
    assert r["frame_accuracy"] == pytest.approx(15 / 40)
    assert r["coverage"] == pytest.approx(15 / 40)
    assert r["answer_shares"] == pytest.approx({"none": 10 / 40, "unknown": 10 / 40, "transition": 5 / 40})
    # a wrong activity answer is covered but not right
    s2 = se.score_stream(truth, track(runs(("waving with arm", 40))), fps=FPS, falls=[])
    r2 = se.summarize([s2])
    assert r2["coverage"] == 1.0 and r2["frame_accuracy"] == 0.0


def test_per_activity_recall_precision_and_macro_f1_over_present_activities():
    truth = runs(("walking", 60), ("sitting down", 40))
    ans = runs(("walking", 30), ("sitting down", 30), ("sitting down", 20), ("waving with arm", 20))
    r = se.summarize([se.score_stream(truth, track(ans), fps=FPS, falls=[])])
    w, sd, wave = (r["per_activity"][a] for a in ("walking", "sitting down", "waving with arm"))
    assert w["recall"] == pytest.approx(0.5) and w["precision"] == pytest.approx(1.0)
    assert sd["recall"] == pytest.approx(0.5) and sd["precision"] == pytest.approx(20 / 50)
    # waving is answered but never true: precision 0, no recall, left out of the macro mean
    assert wave["frames"] == 0 and wave["recall"] is None and wave["precision"] == 0.0
    f1_w = 2 * 1.0 * 0.5 / 1.5
    f1_sd = 2 * 0.4 * 0.5 / 0.9
    assert r["frame_macro_f1"] == pytest.approx((f1_w + f1_sd) / 2)
    assert r["frame_accuracy"] == pytest.approx(50 / 100)


def test_frames_pooled_over_streams():
    a = se.score_stream(runs(("walking", 10)), track(runs(("walking", 10))), fps=FPS, falls=[])
    b = se.score_stream(runs(("walking", 30)), track(runs(("none", 30))), fps=FPS, falls=[])
    r = se.summarize([a, b])
    assert r["frame_accuracy"] == pytest.approx(10 / 40) and r["frames"] == 40 and r["episodes"] == 2


def test_start_latency_from_segment_start_to_first_right_answer():
    truth = runs(("walking", 60), ("sitting down", 60), ("waving with arm", 30))
    # walking named at frame 15 (0.5 s), sitting down at 60 + 45 (1.5 s), waving never
    ans = runs(("none", 15), ("walking", 45), ("walking", 45), ("sitting down", 15), ("unknown", 30))
    s = se.score_stream(truth, track(ans), fps=FPS, falls=[])
    assert s.latencies == [("walking", 0.5), ("sitting down", 1.5), ("waving with arm", None)]
    r = se.summarize([s])
    assert r["start_latency_median_s"] == pytest.approx(1.0)      # median over the named segments
    assert r["segments"] == 3 and r["segments_named"] == 2
    assert r["per_activity"]["walking"]["start_latency_median_s"] == pytest.approx(0.5)
    # an answer already right at the first frame: latency 0
    s0 = se.score_stream(runs(("walking", 5)), track(runs(("walking", 5))), fps=FPS, falls=[])
    assert s0.latencies == [("walking", 0.0)]


def test_bad_track_labels_and_lengths_are_refused():
    with pytest.raises(ValueError, match="labels but a track"):
        se.score_stream(runs(("walking", 5)), track(runs(("walking", 4))), fps=FPS)
    t = track(runs(("walking", 3)))
    t.label[1] = 9
    with pytest.raises(ValueError, match="neither a class index"):
        se.answer_names(t)


# --------------------------------------------------------------------------- alarms
def test_alarm_events_merge_within_5_s_of_the_last_alarm_frame():
    a = np.zeros(2000, bool)
    a[0:10] = True           # event 1
    a[100:110] = True        # 90 frames (3 s) after the last alarm frame: same event
    a[259:270] = True        # 150 frames (5 s) after frame 109: still merged (at most 5 s)
    a[421:430] = True        # 151 frames after frame 269: a new event
    a[1000:1001] = True
    assert se.alarm_events(a, FPS) == [(0, 269), (421, 429), (1000, 1000)]
    # alarm onsets counted like recognizer.falls.alarm_onsets
    from recognizer.falls import alarm_onsets

    assert [e[0] for e in se.alarm_events(a, FPS)] == list(alarm_onsets(a, FPS))


def test_false_alarms_per_hour_on_fall_free_streams():
    T = 3600                                     # 2 minutes
    truth = ["walking"] * T
    fall = np.zeros(T, np.int8)
    fall[100:130] = 2                           # confirmed by the detector
    fall[200:230] = 2                           # 70 frames later: merged
    fall[1000:1010] = 1                         # suspected only: not an alarm
    ans = ["walking"] * T
    ans[2000:2050] = ["falling"] * 50           # the answer "falling" is an alarm as well
    s = se.score_stream(truth, track(ans, fall), fps=FPS, falls=[])
    assert s.false_alarms == 2 and s.false_suspected == 1
    assert s.false_by_source == {"detector": 1, "answer": 1}
    r = se.summarize([], [s])
    assert r["false_fall_alarms_by_source"] == {"detector": 1, "answer": 1}
    assert r["fall_free_hours"] == pytest.approx(T / FPS / 3600)
    assert r["false_fall_alarms"] == 2
    assert r["false_fall_alarms_per_hour"] == pytest.approx(2 / (T / FPS / 3600))
    assert r["false_suspected_per_hour"] == pytest.approx(1 / (T / FPS / 3600))


def fall_stream(alarm_from, *, T=600, start=300, onset=315, kind="falling"):
    truth = runs(("walking", start), ("falling", T - start))
    fall = np.zeros(T, np.int8)
    if alarm_from is not None:
        fall[alarm_from:] = 2
    f = se.FallEvent(start, T, onset, kind)
    return se.score_stream(truth, track(["walking"] * T, fall), fps=FPS, falls=[f])


def test_fall_delay_from_physics_onset_clipped_at_zero_from_the_segment_start():
    assert fall_stream(345).falls[0]["delay_s"] == pytest.approx(1.0)      # 30 frames after onset
    early = fall_stream(305).falls[0]                                    # after the segment start, before onset
    assert early["detected"] and early["delay_s"] == 0.0
    at_start = fall_stream(300).falls[0]
    assert at_start["detected"] and at_start["delay_s"] == 0.0
    miss = fall_stream(None)
    assert not miss.falls[0]["detected"] and miss.falls[0]["delay_s"] is None


def test_an_alarm_raised_before_the_falling_segment_does_not_detect_it():
    s = fall_stream(250)                         # on since 50 frames before the segment, never re-raised
    assert not s.falls[0]["detected"]
    assert s.false_alarms == 1                   # and it was a false alarm
    r = se.summarize([s])
    assert r["fall_recall"] == 0.0 and r["episode_false_fall_alarms"] == 1
    # an alarm inside the fall window is not a false alarm
    assert fall_stream(400).false_alarms == 0


def test_fall_window_extends_over_a_following_getting_up_segment():
    T = 900
    truth = runs(("walking", 300), ("falling", 200), ("getting up", 100), ("walking", 300))
    fall = np.zeros(T, np.int8)
    fall[550:560] = 2                           # while getting up
    fall[800:810] = 2                           # > 5 s later, walking again: a false alarm
    meta = {"segments": [{"activity": "walking", "clip": "walking", "start": 0, "end": 300},
                         {"activity": "falling", "clip": "falling-backward", "start": 300, "end": 500,
                          "fall_onset_frame": 312},
                         {"activity": "getting up", "clip": "getting-up", "start": 500, "end": 600},
                         {"activity": "walking", "clip": "walking", "start": 600, "end": 900}],
            "fall_onset_frame": 312}

    class Seq:
        pass

    seq = Seq()
    seq.meta = meta
    falls = se.falls_of(seq)
    assert falls == [se.FallEvent(300, 500, 312, "falling-backward", 600)]
    s = se.score_stream(truth, track(["walking"] * T, fall), fps=FPS, falls=falls)
    assert s.falls[0]["detected"] and s.falls[0]["delay_s"] == pytest.approx((550 - 312) / FPS)
    assert s.false_alarms == 1


def test_default_falls_are_the_falling_runs_and_answer_falling_counts():
    truth = runs(("walking", 100), ("falling", 100))
    ans = runs(("walking", 130), ("falling", 70))
    s = se.score_stream(truth, track(ans), fps=FPS)
    assert s.falls[0]["detected"] and s.falls[0]["delay_s"] == pytest.approx(1.0)
    assert s.falls[0]["detected_by"] == {"detector": False, "answer": True}
    assert se.summarize([s])["fall_recall_by_source"] == {"detector": 0.0, "answer": 1.0}


def test_summary_of_falls_per_type_recall_and_delays():
    scores = [fall_stream(315 + 30 * k, kind="falling") for k in range(4)]           # delays 0, 1, 2, 3 s
    scores += [fall_stream(None, kind="falling-sideways"), fall_stream(330, kind="falling-sideways")]
    r = se.summarize(scores)
    assert r["falls"] == 6 and r["fall_recall"] == pytest.approx(5 / 6)
    delays = [0.0, 1.0, 2.0, 3.0, 0.5]
    assert r["fall_delay_median_s"] == pytest.approx(np.median(delays))
    assert r["fall_delay_p90_s"] == pytest.approx(np.percentile(delays, 90))
    assert r["falls_per_type"]["falling"] == {"falls": 4, "recall": 1.0, "delay_median_s": 1.5,
                                              "delay_p90_s": pytest.approx(np.percentile([0, 1, 2, 3], 90))}
    assert r["falls_per_type"]["falling-sideways"]["recall"] == 0.5
    assert len(r["fall_list"]) == 6


def test_armed_share_and_real_data_figures():
    T = 1800
    armed = np.ones(T, bool)
    armed[:180] = False
    fall = np.zeros(T, np.int8)
    fall[900:960] = 2
    s = se.score_stream(["still"] * T, track(["walking"] * T, fall, armed), fps=FPS, falls=[])
    s.meta = {"id": "data1/x"}
    r = se.summarize([s], [], real=[s])
    assert r["real_false_fall_alarms"] == 1 and r["real_alarm_sequences"] == ["data1/x"]
    assert r["real_minutes"] == pytest.approx(1.0)
    assert r["real_armed_share"] == pytest.approx(0.9)


# --------------------------------------------------------------------------- streams and seeds
def test_fall_free_plans_hold_a_look_alike_and_add_up_to_the_hours():
    plans, skipped = se.fall_free_plans(2_100_000, 0.05, stream_s=120.0)
    la = se.look_alikes()
    assert len(plans) == 2 and skipped >= 0
    assert sum(p.duration_s for p in plans) == pytest.approx(180.0, abs=0.1)
    for p in plans:
        assert any(a in la for a in p.activities)
        assert "falling" not in p.activities


def test_seeds_straddling_splits_are_refused():
    with pytest.raises(ValueError, match="straddle"):
        se.stream_eval(episodes=5, seed=999_998, fall_free_hours=0)
    with pytest.raises(ValueError, match="outside the seed splits"):   # fall-free streams beyond test
        se.stream_eval(episodes=1, seed=2_950_000, fall_free_hours=0.01)
    assert se.main_stream_eval(["--episodes", "3", "--seed", "1999999", "--fall-free-hours", "0",
                                "--quiet"]) == 2
    with pytest.raises(ValueError, match="expected seeds of the validation split"):
        se.stream_eval(episodes=2, seed=2_000_000, fall_free_hours=0, split="validation")


def test_help_documents_the_three_seed_ranges(capsys):
    with pytest.raises(SystemExit):
        se.main_stream_eval(["--help"])
    out = capsys.readouterr().out
    for text in ("0-999,999", "1,000,000-1,999,999", "2,000,000-2,999,999"):
        assert text in out
    from harsim.cli import COMMANDS

    assert "stream-eval" in COMMANDS


@pytest.fixture(scope="module")
def small_model_path(tmp_path_factory):
    from harsim.envs.keypose_model import default_model

    path = tmp_path_factory.mktemp("model") / "model.npz"
    default_model().save(path)
    return path


def test_end_to_end_small_run_writes_json_and_timeline(tmp_path, small_model_path, monkeypatch):
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    out, png = tmp_path / "r.json", tmp_path / "t.png"
    rc = se.main_stream_eval(["--recognizer", str(small_model_path), "--episodes", "2", "--episode-s", "20",
                              "--fall-free-hours", "0.05", "--workers", "1", "--json", str(out),
                              "--plot", str(png), "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("coverage", "frame_accuracy", "frame_macro_f1", "start_latency_median_s", "falls",
                "fall_recall", "fall_delay_median_s", "fall_delay_p90_s", "false_fall_alarms_per_hour",
                "fall_free_hours", "episodes", "per_activity", "falls_per_type"):
        assert key in r
    assert r["episodes"] == 2 and r["falls"] == 2
    assert r["fall_free_hours"] == pytest.approx(0.05, abs=1e-3)
    assert r["settings"]["split"] == "test" and r["settings"]["episode_seeds"] == [2_000_000, 2_000_001]
    assert 0.0 <= r["frame_accuracy"] <= r["coverage"] <= 1.0
    assert r["frames"] == 2 * 600
    assert "falling" in r["per_activity"] and r["per_activity"]["falling"]["frames"] > 0
    assert png.stat().st_size > 10_000
    # same seeds, same figures (the second run reads the cached scenarios)
    out2 = tmp_path / "r2.json"
    assert se.main_stream_eval(["--recognizer", str(small_model_path), "--episodes", "2", "--episode-s", "20",
                                "--fall-free-hours", "0.05", "--workers", "1", "--json", str(out2),
                                "--quiet"]) == 0
    r2 = json.loads(out2.read_text())
    r.pop("settings"), r2.pop("settings")
    assert r == r2


def test_bad_arguments_give_clear_errors(tmp_path, capsys):
    bad = tmp_path / "nope.npz"
    assert se.main_stream_eval(["--recognizer", str(bad), "--episodes", "1", "--fall-free-hours", "0",
                                "--quiet"]) == 2
    assert "nope.npz" in capsys.readouterr().err
    assert se.main_stream_eval(["--episodes", "0", "--quiet"]) == 2
    assert "episodes must be >= 1" in capsys.readouterr().err
    assert se.main_stream_eval(["--real-data", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "--real-data" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--fall-params needs a fall detector"):
        se.make_stream_recognizer(None, "none", "params.json")


def test_episode_plans_take_every_fall_type_in_turn():
    types = se.fall_types()
    plans = se.episode_plans(2_000_000, 2 * len(types), 30.0)
    drawn = [next(s.clip for s in p.segments if s.activity == "falling") for p in plans]
    assert drawn == list(types) * 2
    assert [p.seed for p in plans] == list(range(2_000_000, 2_000_000 + 2 * len(types)))
