"""The stream benchmark (`harsim stream-eval`): what an agent sees, scored frame by frame.

Seeded scenarios (`harsim.envs.scenario.draw_scenario`, simulated and cached by
`harsim.envs.pool`) are streamed through `recognizer.stream.StreamRecognizer`
(the model and, when `recognizer.falls` is there, its `FallDetector`); the
recognizer's *current* answer at every frame is what is scored.

Seeds
-----
Seeds come in three disjoint ranges (`harsim.envs.seeds`):

========== ========================== ===================================================
split      seeds                      used for
========== ========================== ===================================================
train      0 - 999,999                training recognizers, fall detectors and agents
validation 1,000,000 - 1,999,999      choosing settings (windows, thresholds, budgets)
test       2,000,000 - 2,999,999      reported figures: `stream-eval`'s default
========== ========================== ===================================================

``--seed S`` (default 2,000,000, the first test seed; ``--split validation``
starts at 1,000,000 and checks every seed is a validation one) is the first episode
seed: the episodes are S .. S+N-1 and the fall-free streams S+100,000 ..
(``FALL_FREE_OFFSET``; fixed whatever N, so runs of different sizes share the
cached streams). Every seed used must lie in one split, else the command
refuses to run. Tune on the validation split, report on the test split.

What is streamed
----------------
* ``episodes`` (default 200) scenarios of ``episode_s`` (60 s) drawn with
  ``Transitions(fall_probability=1.0)``: daily activities and a fall (the
  fall types are the fall clips of the library, taken in turn through
  ``Transitions.clip_weights``, so 200 falls hold 40 of each of 5 types;
  reported per type), possibly followed by getting up.
* fall-free streams of ``stream_s`` (at most 600 s each) adding up to
  ``fall_free_hours`` (default 20 h), ``fall_probability=0.0`` and the
  look-alikes (`harsim.envs.scenario.LOOK_ALIKES`, or jumping and sitting down
  where that does not exist) weighted up x``LOOK_ALIKE_WEIGHT``; a drawn plan
  without any look-alike is skipped (the next seed is taken) and counted.
* ``--real-data DIR``: the real CAD-60 recordings (`recognizer.cad60`), each
  streamed on its own from a reset; they hold no fall.

The metrics follow online action detection on skeleton streams (OAD,
PKU-MMD: per-frame scores of the current answer, start latency).

Scoring (`score_stream`, a pure function of the true labels, the falls and the `Track`)
--------------------------------------------------------------------------------------
* A frame is right when the current answer names its true activity; an
  answer of none yet, ``unknown`` or ``transition`` is wrong. ``coverage``:
  share of frames whose answer is an activity. ``frame_accuracy``: share of
  right frames over every frame of the episodes.
* ``per_activity``: frame recall (right frames / frames of the activity) and
  precision (right frames / frames answered with it; 0 when it is never
  answered); ``frame_macro_f1`` is the mean F1 over the activities present in
  the episodes' truth.
* ``start_latency_median_s``: for each segment (a run of one true activity),
  the time from its first frame until the first frame inside it whose answer
  names it; the median over the segments that are named at all
  (``segments_named`` says how many are).
* Fall alarm at frame t: the fall detector's confirmed state (``fall == 2``)
  or the answer ``falling`` (what an agent would act on; with a fall detector
  `StreamRecognizer` answers ``falling`` when it confirms). Suspected:
  ``fall == 1``. Alarm *events*: runs of alarm frames, where a run starting
  at most ``MERGE_S`` (5 s) after the last alarm frame of the previous one
  belongs to the same alarm.
* A fall is detected when an alarm is raised (the alarm turns on) in its
  window: from the first frame of its ``falling`` segment to the end of that
  segment (and of a directly following ``getting up`` segment); an alarm
  already on since before the segment was raised before anything happened and
  does not count. The delay is that frame minus the physics fall onset
  (``fall_onset_frame``), clipped at 0 (an alarm from the segment's start
  counts). ``fall_delay_median_s`` and ``fall_delay_p90_s`` are over the
  detected falls.
* ``false_fall_alarms_per_hour``: alarm events of the fall-free streams per
  hour of them (``false_fall_alarms_by_source`` and ``fall_recall_by_source``
  split them into the detector's confirmed state and the answer ``falling``
  while the detector does not confirm). Alarm events of the fall episodes whose onset is outside the
  fall windows are reported beside it (``episode_false_fall_alarms``).
* ``real_false_fall_alarms``: alarm events on the real recordings (every one
  is false); ``real_minutes``; ``real_armed_share``: share of their frames on
  which the fall detector was able to fire.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections import Counter
from collections.abc import Iterable, Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recognizer.cad60 import read_dataset
from recognizer.cli import one_line_warnings
from recognizer.exits import EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_write_json, check_output, json_safe
from recognizer.outputs import json_ours, marked, png_ours

from harsim.envs.seeds import SPLITS, check_split

__all__ = [
    "FallEvent", "StreamScore", "score_stream", "summarize", "alarm_mask", "alarm_events", "answer_names",
    "segments_of", "falls_of", "look_alikes", "fall_types", "fall_free_plans", "episode_plans", "stream_eval",
    "make_stream_recognizer", "default_recognizer", "real_data_scores", "plot_timeline", "format_table", "main_stream_eval",
    "MERGE_S", "FALL_FREE_OFFSET", "LOOK_ALIKE_WEIGHT", "FALLING", "GETTING_UP",
]

#: Alarm runs at most this far apart (s, from the last alarm frame to the next onset) are one alarm.
MERGE_S = 5.0
#: Fall-free stream seeds start this far after the first episode seed.
FALL_FREE_OFFSET = 100_000
#: How much more often the look-alikes are chosen in fall-free streams.
LOOK_ALIKE_WEIGHT = 4.0
#: Look-alikes used when `harsim.envs.scenario.LOOK_ALIKES` does not exist.
FALLBACK_LOOK_ALIKES = ("jumping", "sitting down")
FALLING = "falling"
GETTING_UP = "getting up"
_NO_ANSWER = ("none", "unknown", "transition")


# --------------------------------------------------------------------------- pure scoring
@dataclass(frozen=True)
class FallEvent:
    """One fall of a stream: its ``falling`` segment [start, end), the frames where an alarm
    detects it [start, window_end), the physics onset frame and the fall type (clip)."""

    start: int
    end: int
    onset: int
    type: str = FALLING
    window_end: int | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.end:
            raise ValueError(f"FallEvent: needs 0 <= start < end, got {self.start}, {self.end}")
        if self.window_end is None:
            object.__setattr__(self, "window_end", self.end)
        if self.window_end < self.end:
            raise ValueError(f"FallEvent: window_end {self.window_end} before the segment end {self.end}")


def answer_names(track) -> np.ndarray:
    """(T,) object array: the answer at every frame ("none", "unknown", "transition" or a class)."""
    label = np.asarray(track.label).astype(np.int64)
    classes = [str(c) for c in track.classes]
    names = np.array(classes + ["transition", "unknown", "none"], dtype=object)
    if len(label) and (label.min() < -3 or label.max() >= len(classes)):
        bad = label[(label < -3) | (label >= len(classes))][0]
        raise ValueError(f"track label {bad} is neither a class index (0..{len(classes) - 1}) nor -1, -2, -3")
    idx = np.where(label >= 0, label, len(classes) + 3 + label)   # -1 -> none, -2 -> unknown, -3 -> transition
    return names[idx]


def alarm_mask(track) -> np.ndarray:
    """(T,) bool: a confirmed fall alarm (``fall == 2``) or the answer ``falling``."""
    fall = np.asarray(track.fall)
    alarm = fall == 2
    classes = [str(c) for c in track.classes]
    if FALLING in classes:
        alarm = alarm | (np.asarray(track.label) == classes.index(FALLING))
    return alarm


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] frames (inclusive) of each run of True."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return []
    d = np.diff(np.r_[0, m.astype(np.int8), 0])
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _first_onset(mask: np.ndarray, start: int, end: int) -> int | None:
    """The first frame in [start, end) where ``mask`` turns on (an alarm already on at ``start``
    was raised before it and does not count)."""
    m = np.asarray(mask, dtype=bool)
    prev = np.r_[False, m[:-1]]
    hit = np.flatnonzero(m[start:end] & ~prev[start:end])
    return start + int(hit[0]) if len(hit) else None


def alarm_events(alarm: np.ndarray, fps: float, merge_s: float = MERGE_S) -> list[tuple[int, int]]:
    """Alarm events as [first, last] frames: runs of alarm frames, a run that starts at most
    ``merge_s`` after the last frame of the previous event joining it (as
    `recognizer.falls.alarm_onsets`)."""
    out: list[list[int]] = []
    for a, b in _runs(alarm):
        if out and (a - out[-1][1]) / fps <= merge_s:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def segments_of(labels: SequenceABC[str]) -> list[tuple[str, int, int]]:
    """(activity, start, end) of each run of one label, end exclusive."""
    lab = np.asarray(labels, dtype=object)
    if len(lab) == 0:
        return []
    cut = np.flatnonzero(lab[1:] != lab[:-1]) + 1
    bounds = np.r_[0, cut, len(lab)]
    return [(str(lab[a]), int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


@dataclass
class StreamScore:
    """The counts of one scored stream (summed by `summarize`)."""

    n_frames: int
    fps: float
    correct: int
    covered: int
    pairs: Counter                                   # (true, answer) -> frames
    latencies: list[tuple[str, float | None]]        # (activity, start latency in s or None: never named)
    falls: list[dict[str, Any]]                      # one dict per fall
    false_alarms: int                                # alarm events outside every fall window
    false_suspected: int                             # suspected-state events outside every fall window
    armed: int                                       # frames on which the detector could fire
    meta: dict[str, Any] = field(default_factory=dict)
    false_by_source: dict[str, int] = field(default_factory=dict)   # "detector" (fall == 2), "answer" (falling)

    @property
    def hours(self) -> float:
        return self.n_frames / self.fps / 3600.0


def score_stream(labels: SequenceABC[str], track, *, fps: float, falls: Iterable[FallEvent] | None = None,
                 merge_s: float = MERGE_S) -> StreamScore:
    """Score one stream: the true label of every frame against the recognizer's `Track`.

    ``falls``: the falls of the stream (default: every run of ``falling`` in
    ``labels``, onset at its first frame). See the module docstring for the rules.
    """
    truth = np.asarray(labels, dtype=object)
    T = len(truth)
    if len(track.label) != T:
        raise ValueError(f"score_stream: {T} labels but a track of {len(track.label)} frames")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"score_stream: fps must be positive, got {fps!r}")
    pred = answer_names(track)
    right = truth == pred
    covered = ~np.isin(pred, _NO_ANSWER)
    # confusion pairs, counted on integer codes
    names, inv = np.unique(np.concatenate([truth.astype(str), pred.astype(str)]), return_inverse=True)
    code = inv[:T] * len(names) + inv[T:]
    u, n = np.unique(code, return_counts=True)
    pairs = Counter({(str(names[c // len(names)]), str(names[c % len(names)])): int(k) for c, k in zip(u, n)})
    latencies = []
    for act, a, b in segments_of(truth):
        hit = np.flatnonzero(right[a:b])
        latencies.append((act, float(hit[0] / fps) if len(hit) else None))

    if falls is None:
        falls = [FallEvent(a, b, a) for act, a, b in segments_of(truth) if act == FALLING]
    falls = list(falls)
    alarm = alarm_mask(track)
    suspected = np.asarray(track.fall) == 1
    sources = {"detector": np.asarray(track.fall) == 2, "answer": alarm & (np.asarray(track.fall) != 2)}
    in_window = np.zeros(T, dtype=bool)
    fall_rows = []
    for f in falls:
        if f.window_end > T:
            raise ValueError(f"score_stream: a fall window ends at frame {f.window_end}, the stream has {T}")
        in_window[f.start:f.window_end] = True
        hit = _first_onset(alarm, f.start, f.window_end)
        sus = _first_onset(suspected, f.start, f.window_end)
        row = {"type": f.type, "start_s": f.start / fps, "onset_s": f.onset / fps, "detected": hit is not None,
               "delay_s": None if hit is None else max(0.0, (hit - f.onset) / fps),
               "suspected_delay_s": None if sus is None else max(0.0, (sus - f.onset) / fps)}
        row["detected_by"] = {k: _first_onset(m, f.start, f.window_end) is not None for k, m in sources.items()}
        fall_rows.append(row)
    false_alarms = sum(1 for a, _ in alarm_events(alarm, fps, merge_s) if not in_window[a])
    false_sus = sum(1 for a, _ in alarm_events(suspected, fps, merge_s) if not in_window[a])
    by_source = {k: sum(1 for a, _ in alarm_events(m, fps, merge_s) if not in_window[a]) for k, m in sources.items()}
    return StreamScore(T, float(fps), int(right.sum()), int(covered.sum()), pairs, latencies, fall_rows,
                       int(false_alarms), int(false_sus), int(np.asarray(track.armed, dtype=bool).sum()),
                       false_by_source=by_source)


def _median(v) -> float | None:
    return float(np.median(v)) if len(v) else None


def _p90(v) -> float | None:
    return float(np.percentile(v, 90)) if len(v) else None


def _frame_metrics(scores: SequenceABC[StreamScore]) -> dict[str, Any]:
    pairs: Counter = Counter()
    for s in scores:
        pairs.update(s.pairs)
    frames = sum(s.n_frames for s in scores)
    truth_n: Counter = Counter()
    pred_n: Counter = Counter()
    tp: Counter = Counter()
    for (t, p), n in pairs.items():
        truth_n[t] += n
        pred_n[p] += n
        if t == p:
            tp[t] += n
    lat_by: dict[str, list[float]] = {}
    named = 0
    n_segments = 0
    for s in scores:
        for act, lat in s.latencies:
            n_segments += 1
            if lat is not None:
                named += 1
                lat_by.setdefault(act, []).append(lat)
    per: dict[str, dict[str, Any]] = {}
    f1s = []
    for act in sorted(set(truth_n) | {p for p in pred_n if p not in _NO_ANSWER}):
        rec = tp[act] / truth_n[act] if truth_n[act] else None
        prec = tp[act] / pred_n[act] if pred_n[act] else 0.0
        f1 = None
        if rec is not None:
            f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
            f1s.append(f1)
        per[act] = {"frames": int(truth_n[act]), "answered_frames": int(pred_n[act]), "recall": rec,
                    "precision": prec, "f1": f1, "start_latency_median_s": _median(lat_by.get(act, []))}
    lats = [v for vs in lat_by.values() for v in vs]
    return {
        "frames": int(frames),
        "coverage": sum(s.covered for s in scores) / frames if frames else None,
        "frame_accuracy": sum(s.correct for s in scores) / frames if frames else None,
        "frame_macro_f1": float(np.mean(f1s)) if f1s else None,
        "start_latency_median_s": _median(lats),
        "start_latency_p90_s": _p90(lats),
        "segments": n_segments,
        "segments_named": named,
        "answer_shares": {k: pred_n[k] / frames for k in _NO_ANSWER} if frames else {},
        "per_activity": per,
    }


def summarize(episodes: SequenceABC[StreamScore], fall_free: SequenceABC[StreamScore] = (),
              real: SequenceABC[StreamScore] | None = None) -> dict[str, Any]:
    """The benchmark's figures from scored streams (the JSON of `harsim stream-eval`)."""
    out: dict[str, Any] = {"episodes": len(episodes)}
    out.update(_frame_metrics(episodes))
    falls = [dict(f, seed=s.meta.get("seed")) for s in episodes for f in s.falls]
    delays = [f["delay_s"] for f in falls if f["detected"]]
    out["falls"] = len(falls)
    out["fall_recall"] = sum(f["detected"] for f in falls) / len(falls) if falls else None
    out["fall_delay_median_s"] = _median(delays)
    out["fall_delay_p90_s"] = _p90(delays)
    sus = [f["suspected_delay_s"] for f in falls if f["suspected_delay_s"] is not None]
    out["fall_suspected_recall"] = len(sus) / len(falls) if falls else None
    out["fall_suspected_delay_median_s"] = _median(sus)
    per_type: dict[str, dict[str, Any]] = {}
    for typ in sorted({f["type"] for f in falls}):
        fs = [f for f in falls if f["type"] == typ]
        d = [f["delay_s"] for f in fs if f["detected"]]
        per_type[typ] = {"falls": len(fs), "recall": sum(f["detected"] for f in fs) / len(fs),
                         "delay_median_s": _median(d), "delay_p90_s": _p90(d)}
    out["falls_per_type"] = per_type
    out["episode_false_fall_alarms"] = sum(s.false_alarms for s in episodes)
    out["episode_hours"] = sum(s.hours for s in episodes)
    hours = sum(s.hours for s in fall_free)
    out["fall_free_hours"] = hours
    out["fall_free_streams"] = len(fall_free)
    out["false_fall_alarms"] = sum(s.false_alarms for s in fall_free)
    out["false_fall_alarms_per_hour"] = out["false_fall_alarms"] / hours if hours > 0 else None
    out["false_fall_alarms_by_source"] = {k: sum(s.false_by_source.get(k, 0) for s in fall_free)
                                          for k in ("detector", "answer")}
    out["fall_recall_by_source"] = {k: sum(f["detected_by"][k] for f in falls) / len(falls) if falls else None
                                    for k in ("detector", "answer")}
    out["false_suspected_per_hour"] = sum(s.false_suspected for s in fall_free) / hours if hours > 0 else None
    out["fall_free_frame_accuracy"] = _frame_metrics(fall_free)["frame_accuracy"] if fall_free else None
    frames_all = sum(s.n_frames for s in list(episodes) + list(fall_free))
    out["armed_share"] = sum(s.armed for s in list(episodes) + list(fall_free)) / frames_all if frames_all else None
    out["fall_list"] = falls
    if real is not None:
        frames = sum(s.n_frames for s in real)
        out["real_sequences"] = len(real)
        out["real_false_fall_alarms"] = sum(s.false_alarms for s in real)
        out["real_minutes"] = sum(s.n_frames / s.fps for s in real) / 60.0
        out["real_armed_share"] = sum(s.armed for s in real) / frames if frames else None
        out["real_frame_accuracy"] = sum(s.correct for s in real) / frames if frames else None
        out["real_alarm_sequences"] = [s.meta.get("id") for s in real if s.false_alarms]
        out["real_false_fall_alarms_by_source"] = {k: sum(s.false_by_source.get(k, 0) for s in real)
                                                   for k in ("detector", "answer")}
    return out


# --------------------------------------------------------------------------- streams
def falls_of(sequence) -> list[FallEvent]:
    """The falls of a simulated scenario, from ``meta["segments"]`` (onset: the segment's
    ``fall_onset_frame``, else ``meta["fall_onset_frame"]``, else the segment start)."""
    segs = sequence.meta.get("segments") or []
    out = []
    for i, s in enumerate(segs):
        if s.get("activity") != FALLING:
            continue
        start, end = int(s["start"]), int(s["end"])
        onset = s.get("fall_onset_frame")
        if onset is None:
            onset = sequence.meta.get("fall_onset_frame")
        onset = start if onset is None else int(onset)
        window_end = end
        if i + 1 < len(segs) and segs[i + 1].get("activity") == GETTING_UP:
            window_end = int(segs[i + 1]["end"])
        out.append(FallEvent(start, end, onset, str(s.get("clip", FALLING)), window_end))
    return out


def look_alikes() -> tuple[str, ...]:
    """The look-alike activities the clip library holds (`harsim.envs.scenario.LOOK_ALIKES`, or the fallback)."""
    from harsim.envs import scenario  # heavy: MuJoCo, numba (harsim stream-eval --help, harsim view stay light)

    names = getattr(scenario, "LOOK_ALIKES", FALLBACK_LOOK_ALIKES)
    known = set(scenario.catalogue().activities)
    out = tuple(a for a in names if a in known)
    if not out:
        raise ValueError(f"none of the look-alikes {tuple(names)} is an activity of the clip library")
    return out


def fall_types() -> tuple[str, ...]:
    """The fall types of the clip library (its fall clips), sorted."""
    from harsim.envs.scenario import catalogue  # heavy: MuJoCo, numba

    return tuple(sorted(catalogue().fall))


def episode_plans(seed: int, n: int, duration_s: float, *, balanced: bool = True) -> list:
    """Fall episodes: ``draw_scenario(s, transitions=Transitions(fall_probability=1.0))`` for
    s = seed .. seed+n-1. ``balanced``: episode i falls with type ``fall_types()[i % n_types]``
    (``Transitions.clip_weights`` 1 for it, 0 for the other fall clips), so that every type
    gets n / n_types falls; otherwise the type is drawn at random."""
    from harsim.envs.scenario import Transitions, draw_scenario  # heavy: MuJoCo, numba

    tr = Transitions(fall_probability=1.0)
    types = fall_types()
    can_balance = balanced and types and any(f.name == "clip_weights" for f in dataclasses.fields(Transitions))
    out = []
    for i in range(n):
        t = tr
        if can_balance:
            chosen = types[i % len(types)]
            t = dataclasses.replace(tr, clip_weights={c: float(c == chosen) for c in types})
        out.append(draw_scenario(seed + i, duration_s=duration_s, transitions=t))
    return out


def fall_free_plans(seed: int, hours: float, stream_s: float = 600.0, *, max_tries: int = 10
                    ) -> tuple[list, int]:
    """Fall-free plans adding up to ``hours`` (equal streams of at most ``stream_s``), look-alikes
    weighted up; plans without a look-alike are skipped. Returns (plans, skipped)."""
    from harsim.envs.scenario import Transitions, draw_scenario  # heavy: MuJoCo, numba

    if hours <= 0:
        return [], 0
    n = max(1, math.ceil(hours * 3600.0 / stream_s - 1e-9))
    duration = hours * 3600.0 / n
    la = look_alikes()
    tr = Transitions(fall_probability=0.0, weights={a: LOOK_ALIKE_WEIGHT for a in la})
    plans, skipped, s = [], 0, seed
    while len(plans) < n:
        p = draw_scenario(s, duration_s=duration, transitions=tr)
        s += 1
        if any(a in la for a in p.activities):
            plans.append(p)
        else:
            skipped += 1
            if skipped > max_tries * n:
                raise RuntimeError(f"fall-free streams: {skipped} drawn plans hold none of the look-alikes {la}")
    return plans, skipped


def _load_fall_detector(kind: str, params: str | None):
    """A fresh fall detector: ``kind`` "default" (`recognizer.falls.FallDetector` with ``params``,
    a FallParams JSON file, or its fitted defaults) or "none" (returns None)."""
    if kind not in ("default", "none"):
        raise ValueError(f"fall detector must be 'default' or 'none', got {kind!r}")
    if kind == "none":
        if params:
            raise ValueError("--fall-params needs a fall detector (not --fall-detector none)")
        return None
    try:
        from recognizer.falls import FallDetector  # optional by design (see the except); heavy: numba
    except ImportError:
        if params:
            raise ValueError("--fall-params: recognizer.falls is not available") from None
        return None
    return FallDetector(params)


def default_recognizer():
    """The default stream recognizer (`harsim.envs.stream_model.default_stream_model` when there),
    else the built-in key-pose one (`harsim.envs.keypose_model.default_model`)."""
    try:
        from harsim.envs.stream_model import default_stream_model  # optional by design; heavy: sklearn; tests patch it
    except ImportError:
        from harsim.envs.keypose_model import default_model  # heavy: sklearn, pandas

        return default_model(), "default (harsim.envs.keypose_model.default_model)"
    return default_stream_model(), "default (harsim.envs.stream_model.default_stream_model)"


def make_stream_recognizer(model, fall_detector="default", fall_params: str | None = None, fps: float = 30.0):
    """`recognizer.stream.StreamRecognizer` over ``model`` with a fall detector (see `_load_fall_detector`)."""
    from recognizer.stream import StreamRecognizer  # heavy: numba

    det = _load_fall_detector(fall_detector, fall_params) if isinstance(fall_detector, str) else fall_detector
    return StreamRecognizer(model, fall_detector=det, fps=fps)


def real_data_scores(folder, recognizer, *, progress: bool = True) -> list[StreamScore]:
    """Each CAD-60 recording of ``folder`` streamed from a reset and scored (no falls in them)."""
    from tqdm import tqdm  # heavy: ~30 ms, a seventh of this module's import

    seqs = read_dataset(folder)
    out = []
    for seq in tqdm(seqs, desc="real CAD-60", unit="seq", disable=not progress, file=sys.stderr):
        recognizer.reset()
        track = recognizer.run(seq.positions, seq.confidence)
        labels = np.full(seq.n_frames, str(seq.activity), dtype=object)
        s = score_stream(labels, track, fps=seq.fps, falls=[])
        s.meta = {"id": f"{seq.meta.get('subject')}/{seq.meta.get('id')}", "activity": seq.activity}
        out.append(s)
    return out


def _check_seeds(seeds: list[int], split: str | None = None) -> str:
    return check_split(seeds, split)


def stream_eval(model=None, *, episodes: int = 200, seed: int | None = None, fall_free_hours: float = 20.0,
                noise: float = 1.0, episode_s: float = 60.0, stream_s: float = 600.0,
                fall_free_seed: int | None = None, real_data=None, workers: int | None = None,
                fall_detector="default", fall_params: str | None = None, progress: bool = True,
                keep_episode: int | None = 0, recipe=None, split: str | None = None
                ) -> tuple[dict[str, Any], dict | None]:
    """Run the benchmark. Returns (the figures, the kept episode for `plot_timeline` or None).

    ``model``: an `ActivityModel`, a path to one, or None (the default
    recognizer). Seeds: see the module docstring (ValueError when they
    straddle splits); ``split`` names the split the seeds must be in, and
    without ``seed`` the episodes start at its first seed (default: test).
    """
    from tqdm import tqdm  # heavy: ~30 ms, a seventh of this module's import

    from recognizer.model import ActivityModel  # heavy: sklearn, numba

    from harsim.envs.env import MAX_NOISE, check_duration  # heavy: MuJoCo, gymnasium, numba
    from harsim.envs.pool import iter_simulated  # heavy: MuJoCo

    if isinstance(episodes, bool) or not 1 <= int(episodes) <= MAX_EPISODES:
        raise ValueError(f"episodes must be >= 1 and at most {MAX_EPISODES:,}, got {episodes!r}")
    if not (math.isfinite(fall_free_hours) and 0 <= fall_free_hours <= MAX_FALL_FREE_HOURS):
        raise ValueError(f"fall_free_hours must be in [0, {MAX_FALL_FREE_HOURS:g}], got {fall_free_hours!r}")
    if not (math.isfinite(noise) and 0 <= noise <= MAX_NOISE):
        raise ValueError(f"noise must be in [0, {MAX_NOISE:g}], got {noise!r}")
    episode_s = check_duration(episode_s, "episode_s")      # >= 2 frames, <= 1 h: before any planning
    stream_s = check_duration(stream_s, "stream_s")
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    seed = SPLITS[split or "test"].start if seed is None else int(seed)
    ff_seed = seed + FALL_FREE_OFFSET if fall_free_seed is None else int(fall_free_seed)
    if seed < 0 or ff_seed < 0:
        raise ValueError("seeds must be >= 0")
    t0 = time.perf_counter()
    ep_plans = episode_plans(seed, int(episodes), episode_s)
    ff_plans, skipped = fall_free_plans(ff_seed, fall_free_hours, stream_s)
    used = [p.seed for p in ep_plans] + [p.seed for p in ff_plans]
    split = _check_seeds(used, split)
    if model is None:
        model, model_name = default_recognizer()
    elif isinstance(model, (str, Path)):
        model_name = str(model)
        model = ActivityModel.load(model)
    else:
        model_name = type(model).__name__
    rec = make_stream_recognizer(model, fall_detector, fall_params)

    def run(plans, desc):
        scores, kept = [], None
        sims = iter_simulated(plans, recipe, noise=noise, workers=workers, progress=progress,
                              desc=f"simulating {desc}")
        bar = tqdm(total=len(plans), desc=f"recognising {desc}", unit="stream", disable=not progress,
                   file=sys.stderr)
        for i, sim in enumerate(sims):
            seq = sim.sequence
            rec.reset()
            track = rec.run(seq.positions, seq.confidence)
            s = score_stream(seq.labels, track, fps=seq.fps, falls=falls_of(seq))
            s.meta = {"seed": plans[i].seed}
            scores.append(s)
            if desc == "episodes" and keep_episode is not None and i == keep_episode:
                kept = {"labels": np.asarray(seq.labels, dtype=object), "track": track, "fps": seq.fps,
                        "falls": falls_of(seq), "seed": plans[i].seed}
            bar.update(1)
        bar.close()
        return scores, kept

    ep_scores, kept = run(ep_plans, "episodes")
    ff_scores, _ = run(ff_plans, "fall-free streams")
    real = real_data_scores(real_data, rec, progress=progress) if real_data is not None else None
    out = summarize(ep_scores, ff_scores, real)
    la = look_alikes()
    from harsim.envs.scenario import catalogue  # heavy: MuJoCo, numba

    out["fall_types_missing"] = sorted(set(catalogue().fall) - set(out["falls_per_type"]))
    out["fall_types"] = list(fall_types())
    out["look_alikes"] = list(la)
    out["look_alike_segments"] = sum(a in la for p in ff_plans for a in p.activities)
    out["fall_free_plans_skipped"] = skipped
    out["settings"] = {
        "recognizer": model_name, "classes": list(rec.classes),
        "fall_detector": None if rec.fall_detector is None else type(rec.fall_detector).__name__,
        "fall_params": fall_params, "split": split, "noise": float(noise), "episode_s": float(episode_s),
        "stream_s": float(stream_s), "episode_seeds": [seed, seed + int(episodes) - 1],
        "fall_free_seeds": [ff_plans[0].seed, ff_plans[-1].seed] if ff_plans else None,
        "merge_s": MERGE_S, "look_alike_weight": LOOK_ALIKE_WEIGHT,
        "real_data": None if real_data is None else str(real_data), "seconds": None,
    }
    out["settings"]["seconds"] = time.perf_counter() - t0
    return out, kept


# --------------------------------------------------------------------------- output
def _fmt(v, spec=".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def format_table(r: dict[str, Any]) -> str:
    """The figures as a plain-text table."""
    s = r.get("settings", {})
    lines = [f"stream-eval: {r['episodes']} episodes, {r['falls']} falls, {_fmt(r['fall_free_hours'], '.2f')} "
             f"fall-free hours ({s.get('split', '?')} seeds, noise {s.get('noise', '?')}, recognizer "
             f"{s.get('recognizer', '?')}, fall detector {s.get('fall_detector')})", ""]
    rows = [("frame_accuracy", r["frame_accuracy"]), ("frame_macro_f1", r["frame_macro_f1"]),
            ("coverage", r["coverage"]), ("start_latency_median_s", r["start_latency_median_s"]),
            ("segments named / segments", f"{r['segments_named']} / {r['segments']}"),
            ("fall_recall", r["fall_recall"]), ("fall_delay_median_s", r["fall_delay_median_s"]),
            ("fall_delay_p90_s", r["fall_delay_p90_s"]), ("fall_suspected_recall", r["fall_suspected_recall"]),
            ("false_fall_alarms (fall-free)", r["false_fall_alarms"]),
            ("false_fall_alarms_per_hour", r["false_fall_alarms_per_hour"]),
            ("  of which detector / answer", "{detector} / {answer}".format(**r["false_fall_alarms_by_source"])),
            ("fall_recall detector / answer", " / ".join(_fmt(v) for v in r["fall_recall_by_source"].values())),
            ("episode_false_fall_alarms", r["episode_false_fall_alarms"]), ("armed_share", r["armed_share"])]
    if "real_false_fall_alarms" in r:
        rows += [("real_false_fall_alarms", r["real_false_fall_alarms"]),
                 ("  of which detector / answer",
                  "{detector} / {answer}".format(**r["real_false_fall_alarms_by_source"])),
                 ("real_minutes", r["real_minutes"]), ("real_armed_share", r["real_armed_share"]),
                 ("real_frame_accuracy", r["real_frame_accuracy"])]
    lines += [f"  {k:<32} {_fmt(v)}" for k, v in rows]
    sh = r.get("answer_shares", {})
    lines.append(f"  {'answer none / unknown / transition':<32} "
                 + " / ".join(_fmt(sh.get(k)) for k in _NO_ANSWER))
    lines += ["", f"  {'fall type':<28} {'falls':>6} {'recall':>7} {'delay med':>10} {'p90':>7}"]
    for typ, v in r["falls_per_type"].items():
        lines.append(f"  {typ:<28} {v['falls']:>6} {_fmt(v['recall']):>7} {_fmt(v['delay_median_s'], '.2f'):>10} "
                     f"{_fmt(v['delay_p90_s'], '.2f'):>7}")
    if r.get("fall_types_missing"):
        lines.append(f"  warning: no fall of type {', '.join(r['fall_types_missing'])} was drawn "
                     f"(more episodes cover every type)")
    lines += ["", f"  {'activity':<28} {'frames':>7} {'recall':>7} {'precision':>9} {'f1':>6} {'latency':>8}"]
    for act, v in r["per_activity"].items():
        lines.append(f"  {act:<28} {v['frames']:>7} {_fmt(v['recall']):>7} {_fmt(v['precision']):>9} "
                     f"{_fmt(v['f1']):>6} {_fmt(v['start_latency_median_s'], '.2f'):>8}")
    return "\n".join(lines)


def _colors(names: SequenceABC[str]) -> dict[str, Any]:
    import matplotlib  # heavy: only for plots

    fixed = {"none": (1.0, 1.0, 1.0), "unknown": (0.6, 0.6, 0.6), "transition": (0.35, 0.35, 0.35),
             FALLING: (0.85, 0.1, 0.1)}
    acts = sorted(n for n in set(names) if n not in fixed)
    cmap = matplotlib.colormaps["tab20"]
    palette = [cmap(i) for i in range(20) if i not in (6, 7, 14, 15)]   # no reds (falling), no greys
    palette += [matplotlib.colormaps["Set3"](i) for i in range(12)]
    out = dict(fixed)
    for i, a in enumerate(acts):
        out[a] = palette[i % len(palette)]
    return out


def plot_timeline(labels, track, fps: float, path, *, falls: SequenceABC[FallEvent] = (), title: str = "",
                  written_by: str | None = None) -> Path:
    """PNG: the true activity and the recognizer's answer as coloured bands over time, the fall
    onset(s), suspected and confirmed fall alarms, the fall detector's armed state."""
    import matplotlib  # heavy: only for plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: only for plots
    from matplotlib.patches import Patch  # heavy: only for plots

    truth = np.asarray(labels, dtype=object)
    pred = answer_names(track)
    colors = _colors(list(truth) + list(pred))
    fig, ax = plt.subplots(figsize=(13, 3.6))
    rows = {"true": 3.0, "recognised": 2.0}
    for name, lab in (("true", truth), ("recognised", pred)):
        for act, a, b in segments_of(lab):
            ax.broken_barh([(a / fps, (b - a) / fps)], (rows[name] - 0.4, 0.8), facecolors=[colors[act]],
                           edgecolor="black" if act == "none" else "none", linewidth=0.3)
    alarm = alarm_mask(track)
    sus = np.asarray(track.fall) == 1
    armed = np.asarray(track.armed, dtype=bool)
    for a, b in _runs(armed):
        ax.broken_barh([(a / fps, (b + 1 - a) / fps)], (0.6, 0.15), facecolors=[(0.3, 0.6, 0.3)])
    for a, b in _runs(sus):
        ax.broken_barh([(a / fps, (b + 1 - a) / fps)], (0.8, 0.35), facecolors=[(1.0, 0.65, 0.0)])
    for a, b in _runs(alarm):
        ax.broken_barh([(a / fps, (b + 1 - a) / fps)], (1.15, 0.35), facecolors=[(0.85, 0.1, 0.1)])
    for f in falls:
        ax.axvline(f.onset / fps, color="black", linestyle="--", linewidth=1.2)
        ax.text(f.onset / fps, 3.5, " fall onset", va="bottom", fontsize=8)
    ax.set_yticks([0.67, 1.0, 2.0, 3.0], ["armed", "fall: suspected /\nconfirmed", "recognised", "true"])
    ax.set_ylim(0.4, 3.8)
    ax.set_xlim(0, len(truth) / fps)
    ax.set_xlabel("time (s)")
    if title:
        ax.set_title(title, fontsize=10)
    shown = [n for n in colors if n in set(truth) | set(pred)]
    handles = [Patch(facecolor=colors[n], edgecolor="black", linewidth=0.3, label=n) for n in shown]
    handles += [Patch(facecolor=(1.0, 0.65, 0.0), label="fall suspected"),
                Patch(facecolor=(0.85, 0.1, 0.1), label="fall alarm (confirmed / answer falling)"),
                Patch(facecolor=(0.3, 0.6, 0.3), label="detector armed")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    from recognizer.evaluate import save_figure  # heavy: sklearn, numba; only for plots

    return save_figure(fig, path, written_by=written_by)



MAX_FALL_FREE_HOURS = 1000.0   # fall-free hours one run may ask for (planned before any work)
MAX_EPISODES = 100_000         # fall episodes one run may ask for (idem)
WRITTEN_BY = "harsim stream-eval"  # the marker of its JSON and PNG (recognizer.outputs)
# keys only this command's JSON has (reports written before the marker)
STREAM_EVAL_KEYS = ("settings", "fall_types_missing", "look_alike_segments", "fall_free_plans_skipped")

_EPILOG = """seeds (harsim.envs.seeds): train 0-999,999 (fitting recognizers, fall detectors, agents),
validation 1,000,000-1,999,999 (choosing settings), test 2,000,000-2,999,999 (reported figures;
the default). Episodes use seeds S..S+N-1, fall-free streams S+100,000.. (or --fall-free-seed);
all of them must lie in one split (--split validation: tune there, starting at 1,000,000).

scoring: every frame of the episodes counts; an answer of none yet, unknown or transition is
wrong (coverage: share of frames with an activity answer). A fall alarm is the detector's confirmed
state or the answer "falling"; an alarm raised from the start of the falling segment counts (delay
from the physics onset, clipped at 0; one already on before the segment does not). Alarm runs at most
5 s apart are one alarm."""


def main_stream_eval(argv: list[str] | None = None) -> int:
    with one_line_warnings("harsim stream-eval"):
        return _main_stream_eval(argv)


def _main_stream_eval(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="harsim stream-eval", epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The stream benchmark: seeded scenarios scored per frame on the recognizer's current\n"
                    "answer (what an agent sees), falls and false fall alarms.")
    ap.add_argument("--recognizer", default=None, metavar="MODEL.npz",
                    help="recognizer model (default: the built-in stream recognizer)")
    ap.add_argument("--episodes", type=int, default=200, help="fall episodes, one fall each (default 200)")
    ap.add_argument("--seed", type=int, default=None,
                    help="first episode seed (default: the first seed of --split)")
    ap.add_argument("--split", choices=("train", "validation", "test"), default=None,
                    help="the split every seed must be in (default: test when --seed is not given, else "
                         "the split of the seeds)")
    ap.add_argument("--fall-free-hours", type=float, default=20.0, metavar="H",
                    help="hours of fall-free streams with look-alikes (default 20)")
    ap.add_argument("--fall-free-seed", type=int, default=None, help="first fall-free seed (default seed+100,000)")
    ap.add_argument("--noise", type=float, default=1.0, help="factor on the recipe's sensor noise (default 1)")
    ap.add_argument("--episode-s", type=float, default=60.0, help="length of an episode in s (default 60)")
    ap.add_argument("--stream-s", type=float, default=600.0,
                    help="longest fall-free stream in s (default 600)")
    ap.add_argument("--real-data", default=None, metavar="DIR",
                    help="also stream the real CAD-60 recordings of DIR (no falls: every alarm is false)")
    ap.add_argument("--fall-detector", choices=("default", "none"), default="default",
                    help="recognizer.falls.FallDetector beside the model (default), or none")
    ap.add_argument("--fall-params", default=None, metavar="JSON", help="FallParams file for the detector")
    ap.add_argument("--workers", type=int, default=None, help="simulation processes (default: CPU count)")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON (atomically)")
    ap.add_argument("--plot", default=None, metavar="PNG", help="timeline of one episode")
    ap.add_argument("--plot-episode", type=int, default=0, help="which episode --plot shows (default 0)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--force", action="store_true",
                    help="overwrite --json / --plot files that harsim stream-eval did not write")
    args = ap.parse_args(argv)
    if args.plot is not None and not 0 <= args.plot_episode < args.episodes:
        ap.error(f"--plot-episode must be in 0..{args.episodes - 1}")
    try:
        if args.json:
            check_output(args.json, force=args.force, ours=json_ours(WRITTEN_BY, STREAM_EVAL_KEYS),
                         what=WRITTEN_BY)
        if args.plot:
            check_output(args.plot, force=args.force, ours=png_ours(WRITTEN_BY), what=WRITTEN_BY)
    except ValueError as exc:
        return bad_input("harsim stream-eval", exc)
    if args.real_data is not None and not Path(args.real_data).is_dir():
        return bad_input("harsim stream-eval", f"--real-data {args.real_data}: no such folder")
    try:
        result, kept = stream_eval(args.recognizer, episodes=args.episodes, seed=args.seed,
                                   fall_free_hours=args.fall_free_hours, noise=args.noise,
                                   episode_s=args.episode_s, stream_s=args.stream_s,
                                   fall_free_seed=args.fall_free_seed, real_data=args.real_data,
                                   workers=args.workers, fall_detector=args.fall_detector,
                                   fall_params=args.fall_params, progress=not args.quiet,
                                   keep_episode=args.plot_episode if args.plot else None, split=args.split)
    except (ValueError, OSError) as exc:    # a bad argument value, model or --fall-params file
        return bad_input("harsim stream-eval", exc)
    except RuntimeError as exc:             # the run: no fall-free plan drawn, a simulation failed
        return run_failed("harsim stream-eval", exc)
    print(format_table(result))
    if args.json:
        atomic_write_json(args.json, marked(json_safe(result), WRITTEN_BY))
        print(f"wrote {args.json}")
    if args.plot and kept is not None:
        plot_timeline(kept["labels"], kept["track"], kept["fps"], args.plot, falls=kept["falls"],
                      written_by=WRITTEN_BY,
                      title=f"episode seed {kept['seed']}: recognizer {result['settings']['recognizer']}, "
                            f"fall detector {result['settings']['fall_detector']}")
        print(f"wrote {args.plot}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main_stream_eval())
