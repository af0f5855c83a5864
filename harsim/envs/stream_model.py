"""The default stream recognizer: trained on what a stream shows, cached on disk.

`train_stream_model` cuts steady-rate windows (`recognizer.selection.StreamConfig`:
the last ``window`` frames, one every ``train_hop`` frames) out of simulated
scenarios of the TRAINING seed range (`harsim.envs.seeds`), transitions included,
each labelled by the activity that holds most of its frames (``labels =
"majority"``) or ``transition`` when none holds ``transition_share`` of them
(``labels = "transition"``), adds their mirrored copies, and fits the DE
forest on them (argmax answers: an ``unknown`` answer only counts as wrong in
a stream). The classes are whatever the scenarios hold, i.e. whatever the clip
library offers. With ``stacker`` (default) a second stage
(`recognizer.stacking.AnswerStacker`) is fitted on ``stack_scenarios`` further
training scenarios, which the forest does not train on (`fit_stacker`): a perceptron
over the recent answers' shares and the body's signals (``stack_hidden``, ``stack_motion``). Optionally the key-pose windows of the same streams are added
(``keypose_windows``), which a model answering at key poses too needs.

`default_stream_model` trains it once with `TRAINING_SETTINGS` and keeps it
under ``harsim.paths.cache_dir("models")``, keyed by the settings and
`harsim.envs.simulation.SIM_VERSION`; other processes load that file.

Choices (per-frame scores of `frame_scores` on 20 VALIDATION scenarios,
seeds 1,000,000-1,000,019, 36,000 frames; accuracy / macro-F1; the clip library
changed between some of these runs, so only rows of one run compare exactly):

* run A (40 training scenarios, train_hop 5, 264 features): window 30 / 60 / 90
  frames 0.749 / 0.710 / 0.639 (window 45: 0.735); smoothing the shares over
  the last 3 / 6 answers or an EMA costs 1-3 points (0.739, 0.722, 0.730 at
  window 30): answering late costs more than a noisy answer.
* run B: labels of the last frame instead of the majority 0.745 vs 0.749;
  min-max normalisation 0.756 (the DE forest's oblique splits see scales).
* run C (same data): the 12 global features 0.770 vs 0.755 without.
* run D (80 scenarios, train_hop 10): 0.769 / 0.705 at hop 5, 0.778 / 0.715
  at hop 3 (chosen); last-frame labels 0.779 / 0.713; window 20 + last-frame
  labels 0.781 / 0.713; without the mirrored copies 0.762 / 0.692. Answering
  every frame (hop 1) 0.782 / 0.720 at 3x the cost per frame.
* run E (second pass; window 30, hop 3, train_hop 10; scored offline from
  `ActivityModel.predict_steady`, the latest window's argmax at each frame,
  which is what `frame_scores` computes without a fall detector): 80 scenarios
  0.778 / 0.715; multi-scale context (`StreamConfig.context`, max/min of the 72
  dynamic features + 6 torso-motion features over the last 2-3 s) 0.758 / 0.710
  at 60 frames, 0.761 / 0.717 at 90; context 60 + last-frame labels
  0.765 / 0.704; last-frame labels alone 0.779 / 0.713; class-balanced
  resampling (``class_weight="balanced"``) 0.762 / 0.724. 160 scenarios
  0.795 / 0.752; + the 6 torso-motion context features only over 90 frames
  (``context_mode="global"``) 0.799 / 0.760; + the full context over 90
  frames 0.770 / 0.730 (the 144 dynamic context features cost accuracy near
  activity changes, which are 44% of the frames); global context over 150
  frames 0.796 / 0.754; global context 90 + balanced 0.786 / 0.750.
  Chosen then: 160 scenarios, ``context=90``, ``context_mode="global"`` (training
  53 s from the cached pool, 2 workers); ``train_hop`` 5 on top of it gives
  0.804 / 0.764 but trains in 121 s, so 10 is kept. `frame_scores` of the
  default model on the same 20 scenarios: 0.799 / 0.760 (the offline figure);
  ``harsim stream-eval --split validation --episodes 30 --fall-free-hours 1``:
  frame accuracy 0.792, macro-F1 0.741.

* run F (more training scenarios, everything else as chosen in run E): 160
  scenarios 0.799 / 0.760, 320 0.814 / 0.781, 640 0.827 / 0.793 (about +1.4
  points of accuracy per doubling). 640 scenarios give 230,000 windows with
  their mirrored copies, and 100 trees on them a 1.13 GB model file (1.2 GB in
  memory, over `recognizer.validate.MAX_NPZ_BYTES`), in every process that
  loads it; 50 trees: 0.822 / 0.787 at half the size. Chosen: 640 scenarios,
  50 trees.

* run G (the stacker, `recognizer.stacking.AnswerStacker`: a logistic
  regression over the shares of the last answers, fitted on ``stack_scenarios``
  training scenarios after the forest's, which the forest never saw; scored by
  ``harsim stream-eval --split validation --episodes 200``, i.e. with the fall
  detector and with the stacker's own ``falling`` answer masked as the forest's
  is): without 0.793 / 0.788 (start latency 0.67 s), with it 0.817 / 0.812
  (0.60 s). Offline on the same episodes, fitted on 600 training fall
  episodes instead of the pool's scenarios: 0.818 / 0.810, and 0.819 / 0.812
  with the forest's ``falling`` share left out of the inputs. In a first
  offline scoring that (wrongly) let the stacker answer ``falling``, 150 /
  300 / 600 stacking streams gave 0.827 / 0.832 / 0.834, lags up to 32
  answers with a 120-answer mean 0.834, labels one frame later 0.834; C = 0.1
  or 10 half a point under C = 1 (fitted on 100 validation episodes, scored on
  100 others). A causal HMM filter over the forest's
  shares (transition matrix from labels, emissions the shares to a power
  0.3-2, with or without dividing by the class prior) lost 0.7-8.6 points on 50
  validation scenarios. Chosen: 600 scenarios, lags 0, 1, 2, 4, 8, 16, means
  over 20 and 60 answers, C = 1.

* run H (stop 23; the stacker's motion features, ``stack_motion``: the fall
  detector's signals at the answer's last frame, their changes over 6 and 15
  frames, mean magnitudes over 10 frames, the armed flag; offline on 150
  validation scenarios, seeds 1,000,000-1,000,149, current answer per frame):
  without 0.841 (that regression unstandardised), with them 0.859 (changes over 3, 6, 15, 30 frames: 0.859;
  over 6, 15, 45 with a 30-frame mean: 0.859; the signals now without changes
  or means: 0.854); a gradient-boosted stacker on the same rows 0.781.
  ``harsim stream-eval --split validation --episodes 200``: 0.835 / 0.829
  (0.820 / 0.815 without), start latency 0.50 s (0.57). Chosen: on.

* run I (stop 23; the same rows read by a perceptron, ``stack_hidden``; offline
  as run H): one hidden layer of 64 ReLU units 0.877 (LR 0.859), 32 units 0.874,
  128 + 64 units 0.871, 64 units with alpha 1e-2 0.876; stream-eval
  validation 0.850 / 0.845, start latency 0.47 s. Fitted on 1,200 stacking
  scenarios instead of 600 (``stack_scenarios``): 0.858 / 0.856, 0.43 s (1,800:
  0.858 / 0.855, 0.43 s). The
  forest on 1,280 scenarios with 25 trees instead (a file of the same size, LR
  stacker with motion): 0.833 / 0.823. Chosen: 64 units, alpha 1e-3, 1,200
  scenarios.

`frame_scores` is the small per-frame scoring used to choose the settings on
VALIDATION seeds (share of frames whose current answer is the true label,
macro-F1 over the activities present, coverage); `harsim.studies.stream_eval` is the
full benchmark.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from recognizer.forest import DEForestClassifier
from recognizer.model import LABEL_MODES, ActivityModel, stream_windows_dataset, window_labels
from recognizer.selection import SelectionConfig, StreamConfig, causal_config
from recognizer.falls import FallParams
from recognizer.stacking import AnswerStacker, StackConfig, signal_rows
from recognizer.stream import TRANSITION_CLASS, StreamRecognizer
from recognizer.validate import MAX_NPZ_BYTES

from harsim.motion import clips
from harsim.paths import cache_dir, file_lock
from harsim.envs.pool import scenario_pool
from harsim.envs.simulation import SIM_VERSION
from harsim.envs.seeds import check_split, split_seeds

__all__ = ["TRAINING_SETTINGS", "LABEL_MODES", "window_labels", "stream_windows_dataset", "train_stream_model",
           "default_stream_model", "stream_model_path", "frame_scores", "stream_config_of", "CLASS_WEIGHTS", "balanced_resample", "fit_stacker"]

#: How `default_stream_model` trains (chosen on validation seeds; see the README).
TRAINING_SETTINGS: dict[str, Any] = {
    "split": "train",
    "n_scenarios": 640,
    "seed_offset": 0,
    "duration_s": 60.0,
    "noise": 1.0,
    "window": 30,
    "hop": 3,
    "train_hop": 10,
    "keypose": False,
    "keypose_windows": False,
    "global_features": True,
    "smooth": 1,
    "smooth_mode": "mean",
    "labels": "majority",
    "transition_share": 0.6,
    "transition_answers": True,
    "mirror": True,
    "context": 90,
    "context_mode": "global",
    "class_weight": "none",
    "normalize": True,
    "n_estimators": 50,
    "unknown_threshold": 0.0,
    "random_state": 20261216,
    "stacker": True,
    "stack_scenarios": 1200,
    "stack_C": 1.0,
    "stack_motion": True,
    "stack_hidden": [64],
    "stack_alpha": 1e-3,
    "version": 1,
}


#: ``class_weight`` settings: "none" (every window once) or "balanced" (as many windows
#: per class, the same total: `balanced_resample`).
CLASS_WEIGHTS = ("none", "balanced")


def balanced_resample(y: np.ndarray, seed: int) -> np.ndarray:
    """Row indices drawing round(n / C) windows of each of the C classes of ``y``
    (without replacement where a class has that many, with replacement otherwise),
    in increasing order; deterministic given ``seed``."""
    y = np.asarray(y)
    classes = np.unique(y)
    k = int(round(len(y) / len(classes)))
    rng = np.random.default_rng(seed)
    idx = []
    for c in classes:
        rows = np.flatnonzero(y == c)
        idx.append(rng.choice(rows, size=k, replace=len(rows) < k))
    return np.sort(np.concatenate(idx))


_MEMO: dict[str, ActivityModel] = {}
_MEMO_LOCK = threading.Lock()


def stream_config_of(settings: dict[str, Any]) -> StreamConfig:
    """The `StreamConfig` a settings dict describes."""
    return StreamConfig(window=int(settings["window"]), hop=int(settings["hop"]),
                        keypose=bool(settings["keypose"]), global_features=bool(settings["global_features"]),
                        smooth=int(settings["smooth"]), transition_answers=bool(settings["transition_answers"]),
                        smooth_mode=str(settings["smooth_mode"]), train_hop=int(settings["train_hop"]),
                        context=int(settings.get("context", 0)),
                        context_mode=str(settings.get("context_mode", "dynamic")))


def _check_settings(s: dict[str, Any]) -> None:
    unknown = set(s) - set(TRAINING_SETTINGS)
    if unknown:
        raise ValueError(f"stream model settings: unknown key(s) {sorted(unknown)}; known: {sorted(TRAINING_SETTINGS)}")
    if s["labels"] not in LABEL_MODES:
        raise ValueError(f"stream model settings: labels must be one of {LABEL_MODES}, got {s['labels']!r}")
    if s["split"] not in ("train", "validation"):
        raise ValueError(f"stream model settings: split must be 'train' or 'validation' (never test), "
                         f"got {s['split']!r}")
    if s["class_weight"] not in CLASS_WEIGHTS:
        raise ValueError(f"stream model settings: class_weight must be one of {CLASS_WEIGHTS}, "
                         f"got {s['class_weight']!r}")
    if int(s["n_scenarios"]) < 1:
        raise ValueError(f"stream model settings: n_scenarios must be >= 1, got {s['n_scenarios']!r}")
    if s["stacker"] and int(s["stack_scenarios"]) < 1:
        raise ValueError(f"stream model settings: stack_scenarios must be >= 1 with a stacker, "
                         f"got {s['stack_scenarios']!r}")


def training_sims(settings: dict[str, Any] | None = None, *, workers: int | None = None, progress: bool = False,
                  stacking: bool = False):
    """The simulated scenarios `train_stream_model` trains the forest on (from the scenario pool), or
    with ``stacking`` the ``stack_scenarios`` after them that the stacker is fitted on."""
    s = {**TRAINING_SETTINGS, **(settings or {})}
    _check_settings(s)
    if stacking:
        seeds = split_seeds(s["split"], int(s["stack_scenarios"]), int(s["seed_offset"]) + int(s["n_scenarios"]))
    else:
        seeds = split_seeds(s["split"], int(s["n_scenarios"]), int(s["seed_offset"]))
    check_split(seeds, s["split"])
    return scenario_pool(seeds, duration_s=float(s["duration_s"]), noise=float(s["noise"]), workers=workers,
                         progress=progress)


def train_stream_model(settings: dict[str, Any] | None = None, *, sims=None, stack_sims=None,
                       workers: int | None = None, progress: bool = False) -> ActivityModel:
    """Train a stream recognizer (deterministic given the settings).

    ``settings`` override `TRAINING_SETTINGS` key by key. ``sims`` (simulated
    scenarios or Sequences with per-frame labels) replaces the pool draw of
    ``n_scenarios`` training seeds, ``stack_sims`` the draw of the
    ``stack_scenarios`` after them that the stacker (``settings["stacker"]``)
    is fitted on.
    """
    s = {**TRAINING_SETTINGS, **(settings or {})}
    _check_settings(s)
    if s["stacker"] and sims is not None and stack_sims is None:
        raise ValueError("train_stream_model: with sims, pass stack_sims too (streams the forest does not "
                         "train on) or settings {'stacker': False}")
    if sims is None:
        sims = training_sims(s, workers=workers, progress=progress)
    sequences = [getattr(x, "sequence", x) for x in sims]
    config = causal_config(SelectionConfig(approach=2))
    stream = stream_config_of(s)
    X, y = stream_windows_dataset(sequences, config, stream, mirror=bool(s["mirror"]), labels=s["labels"],
                                  transition_share=float(s["transition_share"]),
                                  keypose_windows=bool(s["keypose_windows"]))
    if s["class_weight"] == "balanced":
        keep = balanced_resample(y, int(s["random_state"]))
        X, y = X[keep], y[keep]
    forest = DEForestClassifier(n_estimators=int(s["n_estimators"]), unknown_threshold=float(s["unknown_threshold"]),
                                random_state=int(s["random_state"]), n_jobs=workers)
    model = ActivityModel(config, forest, normalize=bool(s["normalize"]), stream=stream).fit_windows(X, y)
    del X, y
    if s["stacker"]:
        if stack_sims is None:
            stack_sims = training_sims(s, workers=workers, progress=progress, stacking=True)
        config = StackConfig(C=float(s["stack_C"]), motion=bool(s["stack_motion"]),
                             hidden=tuple(int(v) for v in s["stack_hidden"]), alpha=float(s["stack_alpha"]))
        model.attach_stacker(fit_stacker(model, stack_sims, config))
    return model


def fit_stacker(model: ActivityModel, sims, config: StackConfig | None = None) -> AnswerStacker:
    """The second stage of ``model`` (`recognizer.stacking.AnswerStacker`) fitted on labelled streams
    the forest did not train on: each steady answer should name the activity at its window's last
    frame (frames of other labels are left out)."""
    index = {str(c): i for i, c in enumerate(model.classes_)}
    streams = []
    for x in sims:
        seq = getattr(x, "sequence", x)
        pred = model.predict_steady(seq)
        ends = pred.windows.bounds[:, 1]
        labels = np.array([index.get(v, -1) for v in np.asarray(seq.labels).astype(str)[ends]], dtype=np.int64)
        if config is not None and config.motion:
            streams.append((pred.proba, labels, signal_rows(config, FallParams(), seq.positions, seq.confidence,
                                                            seq.fps, ends)))
        else:
            streams.append((pred.proba, labels))
    return AnswerStacker.fit(streams, len(model.classes_), config, FallParams())


def stream_model_path(settings: dict[str, Any] | None = None, directory: str | os.PathLike | None = None) -> Path:
    """Where the model of ``settings`` is cached (key: settings, SIM_VERSION and the clip library)."""
    s = {**TRAINING_SETTINGS, **(settings or {})}
    key = hashlib.sha256(json.dumps([s, SIM_VERSION, clips.library_fingerprint()], sort_keys=True).encode()).hexdigest()[:16]
    folder = cache_dir("models") if directory is None else Path(directory)
    return folder / f"stream-{key}.npz"




def default_stream_model(*, directory: str | os.PathLike | None = None, verbose: bool = False,
                         workers: int | None = None) -> ActivityModel:
    """The stream recognizer of `TRAINING_SETTINGS`, trained once and cached on disk
    (``cache_dir("models")/stream-<key>.npz``; a damaged file is retrained)."""
    path = stream_model_path(None, directory)
    key = str(path)
    with _MEMO_LOCK:
        if key in _MEMO:
            return _MEMO[key]
        with file_lock(path.parent / ".stream-model.lock"):
            model = None
            if path.is_file():
                try:
                    model = ActivityModel.load(path)
                except ValueError as exc:
                    if verbose:
                        print(f"harsim: {exc}; retraining")
            if model is None:
                t0 = time.perf_counter()
                model = train_stream_model(workers=workers, progress=verbose)
                model.save(path)
                if path.stat().st_size > MAX_NPZ_BYTES:     # it could never be read back: retrained every time
                    raise ValueError(f"{path}: the stream model is {path.stat().st_size} bytes, over the "
                                     f"{MAX_NPZ_BYTES} bytes a model file may have; use fewer trees or scenarios")
                if verbose:
                    print(f"harsim: trained the stream recognizer in {time.perf_counter() - t0:.1f} s -> {path}")
        _MEMO[key] = model
        return model


def frame_scores(model, sims, *, fall_detector=None) -> dict[str, Any]:
    """Per-frame scores of the current answer of `StreamRecognizer` over labelled streams:
    ``frame_accuracy`` (none / unknown / transition count as wrong), ``frame_macro_f1``
    (over the activities present), ``coverage`` (share of frames with an activity
    answer), ``frames`` and per-activity ``recall``."""
    rec = StreamRecognizer(model, fall_detector=fall_detector)
    truth, pred = [], []
    for x in sims:
        seq = getattr(x, "sequence", x)
        rec.reset()
        track = rec.run(seq.positions, seq.confidence)
        truth.append(np.asarray(seq.labels).astype(str))
        pred.append(np.asarray(track.activities(), dtype=str))
    truth = np.concatenate(truth)
    pred = np.concatenate(pred)
    present = sorted(set(truth.tolist()))
    f1s, recall = [], {}
    for c in present:
        tp = int(np.sum((truth == c) & (pred == c)))
        n_true = int(np.sum(truth == c))
        n_pred = int(np.sum(pred == c))
        r = tp / n_true
        p = tp / n_pred if n_pred else 0.0
        recall[c] = r
        f1s.append(0.0 if p + r == 0 else 2 * p * r / (p + r))
    coverage = float(np.mean(~np.isin(pred, ["none", "unknown", TRANSITION_CLASS])))
    return {"frame_accuracy": float(np.mean(truth == pred)), "frame_macro_f1": float(np.mean(f1s)),
            "coverage": coverage, "frames": int(len(truth)), "recall": recall}
