"""A trained recognizer: selection settings + optional normaliser + DE forest, in one file.

`ActivityModel` turns Sequences into windows (Approach I or II), classifies each
window and votes a label for the whole sequence. It saves to a single .npz with
a format version (no pickle), so a model trained by ``recognizer train`` is read
back by ``recognizer predict`` and by the online recognizer.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from .files import atomic_savez
from .features import MinMaxNormalizer
from .forest import AUTO, DEForestClassifier, resolve_unknown_threshold
from .selection import (SelectionConfig, StreamConfig, Windows, n_features, sequence_sliding_windows,
                        sequence_windows)
from .stacking import STACKER_KEYS, STACKER_OPTIONAL_KEYS, AnswerStacker
from .skeleton import Sequence
from .validate import (FOREST_KEYS, FOREST_OPTIONAL_KEYS, FOREST_SCALARS, ModelFileError, bool_scalar, config_from_json, int_scalar,
                       json_scalar, read_npz, real_array)

MODEL_FORMAT_VERSION = 4
#: Versions `ActivityModel.load` reads (1: no stream_config; 2: no stacker; 3: a stacker without
#: motion features or hidden layers).
READABLE_VERSIONS = (1, 2, 3, 4)


@dataclass
class WindowPrediction:
    """What the model says about one sequence: one row per window."""

    windows: Windows
    labels: np.ndarray  # (n_windows,) object: class label or "unknown"
    proba: np.ndarray  # (n_windows, n_classes) class shares
    classes: np.ndarray  # (n_classes,)

    @property
    def sequence_label(self) -> str:
        """Sequence-level answer: the class with the largest summed share over its windows."""
        return str(self.classes[int(np.argmax(self.proba.sum(axis=0)))])


def windows_dataset(sequences: Iterable[Sequence], config: SelectionConfig, *, mirror: bool = True,
                    progress=None):
    """Stack the windows of labelled sequences into (X, y).

    With ``mirror=True`` each sequence also contributes its symmetrised copy
    (seed 3.1: the mirrored skeleton is a duplicate training sample).
    ``progress(k)``, when given, is called after the k-th sequence (1, 2, ...).
    """
    xs, ys = [], []
    for k, seq in enumerate(sequences, start=1):
        for m in (False, True) if mirror else (False,):
            w = sequence_windows(seq, config, mirror=m)
            xs.append(w.X)
            ys.extend([seq.activity] * len(w.X))
        if progress is not None:
            progress(k)
    if not xs:
        raise ValueError("no sequences to train on")
    return np.concatenate(xs), np.asarray(ys, dtype=object)


#: How `window_labels` labels a window cut from a labelled stream.
LABEL_MODES = ("majority", "last", "transition")


def window_labels(labels: np.ndarray, bounds: np.ndarray, mode: str = "majority",
                  transition_share: float = 0.6) -> np.ndarray:
    """Label of each window [a, b] (inclusive) of per-frame ``labels``: the activity
    holding most of its frames (ties: the one holding the window's last frame, then the
    first in sorted order); with ``mode="last"``, the label of its last frame (the
    frame its answer is given at); with ``mode="transition"``, the majority, or
    ``transition`` when that activity holds less than ``transition_share`` of the frames."""
    if mode not in LABEL_MODES:
        raise ValueError(f"labels must be one of {LABEL_MODES}, got {mode!r}")
    labels = np.asarray(labels).astype(str)
    names, codes = np.unique(labels, return_inverse=True)
    onehot = np.zeros((len(labels) + 1, len(names)), dtype=np.int64)
    onehot[1:][np.arange(len(labels)), codes] = 1
    csum = np.cumsum(onehot, axis=0)
    bounds = np.asarray(bounds, dtype=np.int64).reshape(-1, 2)
    counts = csum[bounds[:, 1] + 1] - csum[bounds[:, 0]]
    top = counts.max(axis=1)
    last = codes[bounds[:, 1]]
    best = np.where(counts[np.arange(len(bounds)), last] == top, last, counts.argmax(axis=1))
    if mode == "last":
        best = last
    out = names[best].astype(object)
    if mode == "transition":
        share = top / (bounds[:, 1] - bounds[:, 0] + 1)
        out[share < transition_share] = "transition"
    return out


def stream_windows_dataset(sequences: Iterable[Sequence], config: SelectionConfig, stream: StreamConfig, *,
                           mirror: bool = True, labels: str = "majority", transition_share: float = 0.6,
                           keypose_windows: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of the steady-rate windows (every ``stream.train_hop`` frames) of labelled
    streams (``seq.labels`` per frame), plus their mirrored copies and, with
    ``keypose_windows``, the key-pose windows of the same streams."""
    if keypose_windows and stream.global_features:
        raise ValueError("keypose_windows needs stream.global_features=False (key-pose windows have 264 features)")
    xs, ys = [], []
    for seq in sequences:
        if seq.labels is None:
            raise ValueError(f"{seq.meta.get('id', 'sequence')}: a training stream needs per-frame labels")
        for m in (False, True) if mirror else (False,):
            w = sequence_sliding_windows(seq, config, stream, mirror=m, hop=stream.train_hop)
            xs.append(w.X)
            ys.append(window_labels(seq.labels, w.bounds, labels, transition_share))
            if keypose_windows:
                k = sequence_windows(seq, config, mirror=m)
                xs.append(k.X)
                ys.append(window_labels(seq.labels, k.bounds, labels, transition_share))
    if not xs:
        raise ValueError("no streams to train on")
    return np.concatenate(xs), np.concatenate(ys)


class ActivityModel:
    """Selection (Approach I or II) + optional min-max normalisation + DE forest.

    Parameters
    ----------
    config : SelectionConfig, default=SelectionConfig()
        Window selection settings (approach, key-pose thresholds, ...).
    forest : DEForestClassifier, optional
        The classifier; defaults to the seed's settings.
    unknown_threshold : float or "auto", optional
        Set the forest's ``unknown_threshold`` at `fit`: ``"auto"``
        (`recognizer.forest.unknown_threshold_for`: min(0.45, 2 / n_classes), the
        seed's 0.45 for 3-4 classes and 0.25 for 8) or a share in [0, 1]. None
        keeps the forest's own. Default: ``"auto"`` without a ``forest``, None
        with one.
    normalize : bool, default=False
        Apply Eq. 3.14 with the training set's column minima and maxima.
    stream : StreamConfig, optional
        Steady-rate windows for streams (`recognizer.stream`, `recognizer.online`);
        saved with the model. Needs Approach II (the windows share its features).
    stacker : AnswerStacker, optional
        A second stage over the recent steady answers (`recognizer.stacking`);
        needs a ``stream`` without key-pose answers. Set it after `fit`
        (`attach_stacker`); saved with the model.

    Examples
    --------
    >>> model = ActivityModel().fit(train_sequences)          # doctest: +SKIP
    >>> model.predict(test_sequence).sequence_label           # doctest: +SKIP
    'brushing teeth'
    """

    def __init__(self, config: SelectionConfig | None = None, forest: DEForestClassifier | None = None,
                 normalize: bool = False, stream: StreamConfig | None = None, *,
                 unknown_threshold: float | str | None = None, stacker: AnswerStacker | None = None):
        self.config = config or SelectionConfig()
        if stream is not None:
            if not isinstance(stream, StreamConfig):
                raise TypeError(f"stream must be a StreamConfig, got {type(stream).__name__}")
            if self.config.approach != 2:
                raise ValueError("a stream config needs an Approach II model (its windows use those features)")
        self.stream_config = stream
        if unknown_threshold is None and forest is None:
            unknown_threshold = AUTO
        if unknown_threshold is not None:
            resolve_unknown_threshold(unknown_threshold, 1)      # a bad value fails here, not at fit
        self.unknown_threshold = unknown_threshold
        self.forest = forest or DEForestClassifier()
        self.normalize = normalize
        self.normalizer: MinMaxNormalizer | None = None
        self.stacker: AnswerStacker | None = None
        if stacker is not None:
            self.attach_stacker(stacker)

    def attach_stacker(self, stacker: AnswerStacker | None) -> "ActivityModel":
        """Set (or with None remove) the second stage over the steady answers."""
        if stacker is not None:
            if not isinstance(stacker, AnswerStacker):
                raise TypeError(f"stacker must be an AnswerStacker, got {type(stacker).__name__}")
            if self.stream_config is None or self.stream_config.keypose:
                raise ValueError("a stacker reads steady answers only: it needs a stream config with keypose=False")
            if self.stream_config.smooth != 1:
                raise ValueError("a stacker replaces smoothing: it needs a stream config with smooth=1")
        self.stacker = stacker
        return self

    # -- training -------------------------------------------------------------------
    def fit(self, sequences: Iterable[Sequence], *, mirror: bool = True) -> "ActivityModel":
        X, y = windows_dataset(sequences, self.config, mirror=mirror)
        return self.fit_windows(X, y)

    def fit_windows(self, X: np.ndarray, y: np.ndarray) -> "ActivityModel":
        if self.unknown_threshold is not None:
            n_classes = len({str(v) for v in np.asarray(y, dtype=object).ravel()})
            self.forest.unknown_threshold = resolve_unknown_threshold(self.unknown_threshold, n_classes)
        if self.normalize:
            self.normalizer = MinMaxNormalizer().fit(X)
            X = self.normalizer.transform(X)
        self.forest.fit(X, y)
        return self

    @property
    def classes_(self) -> np.ndarray:
        return self.forest.classes_

    # -- prediction -----------------------------------------------------------------
    def transform(self, X: np.ndarray) -> np.ndarray:
        return self.normalizer.transform(X) if self.normalizer is not None else X

    def predict_windows(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Labels (with ``unknown``) and class shares for rows of window features."""
        proba = self.forest.predict_proba(self.transform(X))
        return self.forest.labels_from_proba(proba).astype(object), proba

    def predict(self, seq: Sequence) -> WindowPrediction:
        w = sequence_windows(seq, self.config, mirror=False)
        labels, proba = self.predict_windows(w.X)
        return WindowPrediction(w, labels, proba, self.forest.classes_)

    def predict_steady(self, seq: Sequence) -> WindowPrediction:
        """The steady-rate windows of ``stream_config`` over a whole sequence (the offline
        counterpart of the online ``kind="steady"`` events) and their answers."""
        if self.stream_config is None:
            raise ValueError("this model has no stream_config")
        w = sequence_sliding_windows(seq, self.config, self.stream_config)
        labels, proba = self.predict_windows(w.X)
        return WindowPrediction(w, labels, proba, self.forest.classes_)

    def predict_answers(self, seq: Sequence) -> WindowPrediction:
        """`predict_steady` followed by the stacker (when the model has one): the shares a stream
        answers at each steady window, offline."""
        pred = self.predict_steady(seq)
        if self.stacker is None:
            return pred
        motion = self.stacker.motion_rows(seq.positions, seq.confidence, seq.fps, pred.windows.bounds[:, 1])
        proba = self.stacker.transform(pred.proba, motion)
        return WindowPrediction(pred.windows, self.forest.labels_from_proba(proba).astype(object), proba,
                                self.forest.classes_)

    # -- persistence ----------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to one .npz (atomically); returns the path."""
        arrays = {f"forest.{k}": v for k, v in self.forest.to_arrays().items()}
        arrays["model_format_version"] = np.array(MODEL_FORMAT_VERSION)
        arrays["selection_config"] = np.array(json.dumps(asdict(self.config)))
        arrays["normalize"] = np.array(self.normalize)
        if self.stream_config is not None:
            arrays["stream_config"] = np.array(json.dumps(asdict(self.stream_config)))
        if self.normalizer is not None:
            arrays["normalizer.min"] = self.normalizer.min_
            arrays["normalizer.max"] = self.normalizer.max_
        if self.stacker is not None:
            arrays.update({f"stacker.{k}": v for k, v in self.stacker.to_arrays().items()})
        return atomic_savez(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ActivityModel":
        """Read a model written by `save`; the file is untrusted input, checked in full.

        No pickle: the .npz is read array by array (`recognizer.validate.read_npz`),
        the format version, every key, the JSON configs (known fields of the right
        types), the normaliser (finite, one min and max per forest feature) and the
        forest (`DEForestClassifier.from_arrays`) are validated before use.

        Raises
        ------
        recognizer.validate.ModelFileNotFoundError
            The file does not exist (a FileNotFoundError and a ModelFileError).
        recognizer.validate.ModelFileError
            A ValueError with one line naming the file, the key and what is wrong.
        """
        path = Path(path)
        f = read_npz(path, what="recognizer model", known=_MODEL_KEYS, scalars=_MODEL_SCALARS)
        if "model_format_version" not in f:
            raise ModelFileError(path, "not a recognizer model file (no model_format_version)")
        version = int_scalar(f, "model_format_version", path)
        if version not in READABLE_VERSIONS:
            raise ModelFileError(path, f"model format version {version}, this recognizer reads "
                                       f"{', '.join(map(str, READABLE_VERSIONS))}")
        if version < 2 and "stream_config" in f:
            raise ModelFileError(path, f"stream_config in a version {version} model file")
        config = config_from_json(SelectionConfig, json_scalar(f, "selection_config", path), path,
                                  "selection_config")
        stream, absent = None, []
        if "stream_config" in f:
            data = json_scalar(f, "stream_config", path)
            stream = config_from_json(StreamConfig, data, path, "stream_config")
            absent = [k.name for k in dataclasses.fields(StreamConfig) if k.name not in data]
        _check_frame_counts(config, stream, path)
        normalize = bool_scalar(f, "normalize", path)
        has = ("normalizer.min" in f, "normalizer.max" in f)
        if has[0] != has[1]:
            raise ModelFileError(path, "normalizer.min and normalizer.max come together")
        if has[0] != normalize:
            raise ModelFileError(path, f"normalize is {normalize} but the file "
                                       f"{'has' if has[0] else 'has no'} normalizer")
        forest = DEForestClassifier.from_arrays({k[len("forest."):]: v for k, v in f.items()
                                                 if k.startswith("forest.")}, where=path, prefix="forest.")
        try:
            model = cls(config, forest, normalize=normalize, stream=stream)
        except (TypeError, ValueError) as exc:
            raise ModelFileError(path, str(exc)) from None
        want = stream.n_features if stream is not None else n_features(config)
        if forest.n_features_in_ != want:
            raise ModelFileError(path, f"forest.n_features_in is {forest.n_features_in_} but the "
                                       f"{'stream_config' if stream is not None else 'selection_config'} "
                                       f"windows have {want} features"
                                       + (f" (it lacks the later stream_config field(s) {absent}: written by an "
                                          f"older version)" if absent else ""))
        if normalize:
            lo = real_array(f, "normalizer.min", path)
            hi = real_array(f, "normalizer.max", path)
            d = forest.n_features_in_
            for key, a in (("normalizer.min", lo), ("normalizer.max", hi)):
                if a.shape != (d,):
                    raise ModelFileError(path, f"{key} has shape {a.shape}, expected ({d},) "
                                               f"(forest.n_features_in)")
            if (lo > hi).any():
                j = int(np.flatnonzero(lo > hi)[0])
                raise ModelFileError(path, f"normalizer column {j}: min {lo[j]} is above max {hi[j]}")
            model.normalizer = MinMaxNormalizer()
            model.normalizer.min_, model.normalizer.max_ = lo, hi
        stack = {k[len("stacker."):]: v for k, v in f.items() if k.startswith("stacker.")}
        if stack:
            if version < 3:
                raise ModelFileError(path, f"stacker arrays in a version {version} model file")
            stacker = AnswerStacker.from_arrays(stack, len(forest.classes_), path)
            if version < 4 and (stacker.config.motion or stacker.config.hidden):
                raise ModelFileError(path, f"a stacker with motion features or hidden layers in a version "
                                           f"{version} model file")
            try:
                model.attach_stacker(stacker)
            except ValueError as exc:
                raise ModelFileError(path, str(exc)) from None
        return model


_MODEL_KEYS = frozenset({"model_format_version", "selection_config", "normalize", "normalizer.min", "normalizer.max",
                         "stream_config", *(f"forest.{k}" for k in FOREST_KEYS + FOREST_OPTIONAL_KEYS),
                         *(f"stacker.{k}" for k in STACKER_KEYS + STACKER_OPTIONAL_KEYS)})
_MODEL_SCALARS = frozenset({"model_format_version", "selection_config", "normalize", "stream_config", "stacker.config",
                            "stacker.signal_params",
                            *(f"forest.{k}" for k in FOREST_SCALARS)})

#: Largest frame count a model file's configs may hold (one hour at 30 Hz): a recognizer keeps
#: rings of that many frames, so a larger value is a damaged (or hostile) file, not a model.
MAX_CONFIG_FRAMES = 30 * 3600


def _check_frame_counts(config: SelectionConfig, stream: StreamConfig | None, path: Path) -> None:
    fields = [("selection_config", config, ("window", "calibration_frames"))]
    if stream is not None:
        fields.append(("stream_config", stream, ("window", "hop", "smooth", "train_hop", "context")))
    for field, cfg, names in fields:
        for name in names:
            v = getattr(cfg, name)
            if v > MAX_CONFIG_FRAMES:
                raise ModelFileError(path, f"{field}.{name} is {v} frames, more than the {MAX_CONFIG_FRAMES} "
                                           f"(1 h at 30 Hz) a model may hold")
