"""A second stage over the steady answers: the recent history of class shares, read by a linear model.

A forest answering every ``hop`` frames from the last second sees one window at a
time. What it said a moment ago carries information it cannot see from inside one
window: an activity that the last seconds of answers agreed on does not turn into
another on one noisy window, and a sequence of answers (sitting down, then a
still pose) names what follows. `AnswerStacker` turns the class shares of the
last answers into a feature row (`history_features`: the shares of the answer
``lag`` answers back for every lag of ``lags``, and the mean shares over the
last ``m`` answers for every ``m`` of ``means``) and reads it with a multinomial
logistic regression fitted on streams the forest never trained on (stacked
generalisation, Wolpert 1992). Its output replaces the forest's shares as the
answer's shares.

The stacker is causal: each answer uses only answers already given. Online
(`recognizer.stream.StreamRecognizer`) and offline (`AnswerStacker.transform`)
run the same function on the same rows, so they agree to the last bit for equal
forest shares. Chosen on validation streams (see
`harsim.envs.stream_model`); the defaults are those: ``lags`` 0, 1, 2, 4, 8, 16
answers and ``means`` over 20 and 60 answers (at one answer per 3 frames: up to
0.5 s back for the lags, 2 s and 6 s for the means).

With ``motion`` the row also holds what the body does right now, which the
shares of a one-second window only show late: the fall detector's signals
(`recognizer.falls`: head and trunk height above the floor, vertical speeds of
trunk and head, trunk speed, body axis, backward lean) at the answer's last
frame, their changes over ``motion_lags`` frames, their mean magnitudes over
the last ``motion_mean`` frames and the detector's armed flag (`motion_features`).
They are estimated by a detector of the stacker's own (``signal_params``, saved
with it), whatever detector the stream has. A person sitting down or starting to
walk shows it in the trunk's height and speed within a few frames.

With ``hidden`` the row is read by a multilayer perceptron (ReLU hidden layers,
softmax out; scikit-learn's ``MLPClassifier`` fits it, the weights are saved as
arrays and the forward pass is NumPy) instead of the regression: what a signal
means depends on what the forest says (a trunk coming down is sitting down
after walking, lying down on a couch, tying a shoe when bending), which a
linear read cannot express.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from . import _fall_kernels as _fk
from .falls import FallParams, estimate_signals
from .validate import ModelFileError, json_scalar, real_array

__all__ = ["StackConfig", "AnswerStacker", "history_features", "motion_features", "signal_rows", "STACKER_KEYS",
           "STACKER_OPTIONAL_KEYS", "MAX_HISTORY", "MOTION_SIGNALS"]

#: Longest history (answers) a stacker may look back: a larger value in a file is damage, not a model.
MAX_HISTORY = 10_000

#: Keys of a stacker inside a model file (each prefixed with ``stacker.``).
STACKER_KEYS = ("config", "coef", "intercept", "columns")
#: Most hidden layers, and widest layer, a stacker's perceptron may have (larger is a damaged file).
MAX_HIDDEN_LAYERS = 4
MAX_HIDDEN_WIDTH = 4096
#: Keys only some stackers have: the detector's parameters of one with ``motion`` (JSON of
#: `FallParams`), the weights (out, in) and biases of a perceptron's hidden layers.
STACKER_OPTIONAL_KEYS = ("signal_params", *(f"hidden{i}.{w}" for i in range(MAX_HIDDEN_LAYERS) for w in ("weight", "bias")))

#: The fall detector's signals that the motion features read (every one but the floor level).
MOTION_SIGNALS = (_fk.SIG_HEAD, _fk.SIG_TORSO, _fk.SIG_VSPEED, _fk.SIG_AXIS, _fk.SIG_SPEED, _fk.SIG_HVSPEED,
                  _fk.SIG_BACK)


@dataclass(frozen=True)
class StackConfig:
    """Which history the stacker reads and how strongly its regression is regularised.

    lags : answers back whose shares are features (0 = the current answer).
    means : lengths (answers) of trailing means of the shares.
    C : inverse L2 strength of the logistic regression (scikit-learn's ``C``), on
        standardised features.
    motion : also read the body's signals (`motion_features`).
    motion_lags : frames back over which the signals' changes are features.
    motion_mean : frames of the trailing mean of the signals' magnitudes.
    hidden : widths of the hidden layers (ReLU) of a multilayer perceptron read
        instead of the logistic regression (scikit-learn's ``MLPClassifier``);
        () = the regression.
    alpha : L2 strength of the perceptron (scikit-learn's ``alpha``).
    """

    lags: tuple[int, ...] = (0, 1, 2, 4, 8, 16)
    means: tuple[int, ...] = (20, 60)
    C: float = 1.0
    motion: bool = False
    motion_lags: tuple[int, ...] = (6, 15)
    motion_mean: int = 10
    hidden: tuple[int, ...] = ()
    alpha: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("lags", "means", "motion_lags", "hidden"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ValueError(f"StackConfig.{name} must be a tuple of integers, got {v!r}")
            if len(set(v)) != len(v):
                raise ValueError(f"StackConfig.{name} repeats a value: {v!r}")
        if not self.lags:
            raise ValueError("StackConfig.lags must hold at least the current answer (0)")
        if min(self.lags) < 0 or max(self.lags) >= MAX_HISTORY:
            raise ValueError(f"StackConfig.lags must be in [0, {MAX_HISTORY - 1}], got {self.lags!r}")
        if self.means and (min(self.means) < 1 or max(self.means) > MAX_HISTORY):
            raise ValueError(f"StackConfig.means must be in [1, {MAX_HISTORY}], got {self.means!r}")
        if isinstance(self.C, bool) or not isinstance(self.C, (int, float)) or not (math.isfinite(self.C)
                                                                                  and self.C > 0):
            raise ValueError(f"StackConfig.C must be a positive finite number, got {self.C!r}")
        if not isinstance(self.motion, bool):
            raise ValueError(f"StackConfig.motion must be true or false, got {self.motion!r}")
        if self.motion_lags and (min(self.motion_lags) < 1 or max(self.motion_lags) >= MAX_HISTORY):
            raise ValueError(f"StackConfig.motion_lags must be in [1, {MAX_HISTORY - 1}], got {self.motion_lags!r}")
        if isinstance(self.motion_mean, bool) or not isinstance(self.motion_mean, int) \
                or not 1 <= self.motion_mean <= MAX_HISTORY:
            raise ValueError(f"StackConfig.motion_mean must be an integer in [1, {MAX_HISTORY}], "
                             f"got {self.motion_mean!r}")
        if len(self.hidden) > MAX_HIDDEN_LAYERS or (self.hidden and not 1 <= min(self.hidden) <= max(self.hidden)
                                                    <= MAX_HIDDEN_WIDTH):
            raise ValueError(f"StackConfig.hidden must hold at most {MAX_HIDDEN_LAYERS} widths in "
                             f"[1, {MAX_HIDDEN_WIDTH}], got {self.hidden!r}")
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)) \
                or not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ValueError(f"StackConfig.alpha must be a finite number >= 0, got {self.alpha!r}")

    @property
    def history(self) -> int:
        """How many answers back the features reach (the length of the online ring)."""
        return max(max(self.lags) + 1, max(self.means, default=1))

    @property
    def motion_history(self) -> int:
        """How many frames back the motion features reach (0 without ``motion``)."""
        if not self.motion:
            return 0
        return max(max(self.motion_lags, default=0) + 1, self.motion_mean)

    def n_motion_features(self) -> int:
        return (2 + len(self.motion_lags)) * len(MOTION_SIGNALS) + 1 if self.motion else 0

    def n_features(self, n_classes: int) -> int:
        return (len(self.lags) + len(self.means)) * int(n_classes) + self.n_motion_features()

    def to_json(self) -> str:
        out: dict[str, Any] = {"lags": list(self.lags), "means": list(self.means), "C": float(self.C)}
        if self.motion:
            out.update(motion=True, motion_lags=list(self.motion_lags), motion_mean=int(self.motion_mean))
        if self.hidden:
            out.update(hidden=list(self.hidden), alpha=float(self.alpha))
        return json.dumps(out)

    @classmethod
    def from_json(cls, data: Any, where: Any, field: str = "stacker.config") -> "StackConfig":
        if not isinstance(data, dict):
            raise ModelFileError(where, f"{field}: expected a JSON object, got {type(data).__name__}")
        known = {"lags", "means", "C", "motion", "motion_lags", "motion_mean", "hidden", "alpha"}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            raise ModelFileError(where, f"{field}: unknown field(s) {unknown}; known: {sorted(known)}")
        kw = {}
        for name in ("lags", "means", "motion_lags", "hidden"):
            if name in data:
                v = data[name]
                if not isinstance(v, list):
                    raise ModelFileError(where, f"{field}.{name} must be a list of integers, got {v!r}")
                kw[name] = tuple(v)
        for name in ("C", "motion", "motion_mean", "alpha"):
            if name in data:
                kw[name] = data[name]
        try:
            return cls(**kw)
        except ValueError as exc:
            raise ModelFileError(where, f"{field}: {exc}") from None


def history_features(hist: np.ndarray, lags: tuple[int, ...], means: tuple[int, ...]) -> np.ndarray:
    """The feature row of the newest answer: ``hist`` (k, C) the last k >= 1 answers' shares, newest
    last. A lag or mean reaching before the first answer uses the first one (clamped)."""
    k = len(hist)
    parts = [hist[max(k - 1 - lag, 0)] for lag in lags]
    parts += [hist[max(k - m, 0):].mean(axis=0) for m in means]
    return np.concatenate(parts)


def motion_features(signals: np.ndarray, armed: np.ndarray, lags: tuple[int, ...], mean: int) -> np.ndarray:
    """The motion part of the newest answer's row: ``signals`` (k, N_SIGNALS) and ``armed`` (k,) of
    the fall detector's last k >= 1 frames, newest last. The `MOTION_SIGNALS` now, their change over
    each lag of ``lags`` frames, the mean of their magnitudes over the last ``mean`` frames, the
    armed flag now. A lag or mean reaching before the first frame uses the first one (clamped)."""
    S = signals[:, MOTION_SIGNALS]
    k = len(S)
    now = S[k - 1]
    parts = [now] + [now - S[max(k - 1 - lag, 0)] for lag in lags]
    parts += [np.abs(S[max(k - mean, 0):]).mean(axis=0), np.array([1.0 if armed[k - 1] else 0.0])]
    return np.concatenate(parts)


class AnswerStacker:
    """Multinomial logistic regression (or a small perceptron) over the recent answers' class shares.

    ``coef`` (K, F) and ``intercept`` (K,) give the logits of the model classes
    ``columns`` (K indices into the forest's classes, the ones the stacking data
    held) from the feature row, or with ``config.hidden`` from the last of the
    ``hidden`` layers (weight (out, in), bias (out,), ReLU after each); `shares`
    returns a row over all ``n_classes`` (zero for the others).
    """

    def __init__(self, config: StackConfig, coef: np.ndarray, intercept: np.ndarray, columns: np.ndarray,
                 n_classes: int, signal_params: FallParams | None = None,
                 hidden: Iterable[tuple[np.ndarray, np.ndarray]] = ()):
        self.config = config
        if config.motion and signal_params is None:
            signal_params = FallParams()
        if signal_params is not None and not isinstance(signal_params, FallParams):
            raise TypeError(f"stacker: signal_params must be FallParams, got {type(signal_params).__name__}")
        #: the estimation parameters of the detector whose signals the motion features read (None without)
        self.signal_params = signal_params if config.motion else None
        self.coef = np.ascontiguousarray(coef, dtype=np.float64)
        self.intercept = np.ascontiguousarray(intercept, dtype=np.float64)
        self.columns = np.ascontiguousarray(columns, dtype=np.int64)
        self.n_classes = int(n_classes)
        #: the perceptron's hidden layers: (weight (out, in), bias (out,)) each, ReLU after each
        self.hidden = [(np.ascontiguousarray(w, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64))
                       for w, b in hidden]
        F = config.n_features(self.n_classes)
        if len(self.hidden) != len(config.hidden):
            raise ValueError(f"stacker: {len(self.hidden)} hidden layers for a config of {len(config.hidden)}")
        for i, ((w, b), width) in enumerate(zip(self.hidden, config.hidden)):
            if w.shape != (width, F) or b.shape != (width,):
                raise ValueError(f"stacker: hidden layer {i} weight {w.shape} and bias {b.shape} do not fit "
                                 f"{width} units over {F} inputs")
            F = width
        K = len(self.columns)
        if self.coef.shape != (K, F) or self.intercept.shape != (K,):
            raise ValueError(f"stacker: coef {self.coef.shape} and intercept {self.intercept.shape} do not fit "
                             f"{K} classes and {F} features")
        if K < 1 or len(np.unique(self.columns)) != K or self.columns.min() < 0 or self.columns.max() >= n_classes:
            raise ValueError(f"stacker: columns must be distinct class indices in [0, {n_classes}), "
                             f"got {self.columns.tolist()}")

    # -- answers ----------------------------------------------------------------------
    def shares(self, hist: np.ndarray, motion: np.ndarray | None = None) -> np.ndarray:
        """The stacked shares (n_classes,) of the newest answer of ``hist`` (k, n_classes); with
        ``config.motion``, ``motion`` is its `motion_features` row."""
        x = history_features(hist, self.config.lags, self.config.means)
        if self.config.motion:
            if motion is None:
                raise ValueError("stacker.shares: this stacker reads motion features; pass the answer's row")
            x = np.concatenate([x, motion])
        for w, b in self.hidden:
            x = np.maximum(w @ x + b, 0.0)
        z = self.coef @ x + self.intercept
        z = np.exp(z - z.max())
        out = np.zeros(self.n_classes)
        out[self.columns] = z / z.sum()
        return out

    def transform(self, proba: np.ndarray, motion: np.ndarray | None = None) -> np.ndarray:
        """Stacked shares of every answer of one stream, offline: ``proba`` (n, n_classes), the
        forest's shares in answer order; row i uses rows ..i only (as `shares` online). With
        ``config.motion``, ``motion`` (n, M) holds the answers' rows (`motion_rows`)."""
        proba = np.ascontiguousarray(proba, dtype=np.float64)
        if proba.ndim != 2 or proba.shape[1] != self.n_classes:
            raise ValueError(f"stacker.transform: expected (n, {self.n_classes}) shares, got {proba.shape}")
        motion = _checked_motion(self.config, motion, len(proba), "stacker.transform")
        H = self.config.history
        out = np.empty_like(proba)
        for i in range(len(proba)):
            out[i] = self.shares(proba[max(0, i + 1 - H):i + 1], None if motion is None else motion[i])
        return out

    def motion_rows(self, positions: np.ndarray, confidence: np.ndarray, fps: float,
                    ends: np.ndarray) -> np.ndarray | None:
        """The `motion_features` rows (n, M) of answers closing at frames ``ends`` of one stream
        ((T, 15, 3) positions, (T, 15) confidence), offline (None without ``config.motion``)."""
        if not self.config.motion:
            return None
        return signal_rows(self.config, self.signal_params, positions, confidence, fps, ends)

    # -- fitting ----------------------------------------------------------------------
    @classmethod
    def fit(cls, streams: Iterable[tuple], n_classes: int, config: StackConfig | None = None,
            signal_params: FallParams | None = None) -> "AnswerStacker":
        """Fit on held-out streams: tuples of (forest shares (n, n_classes), labels (n,) int: the model
        class index the answer should name, -1 for rows to leave out), with ``config.motion`` a third
        item, the answers' `motion_rows` (n, M) estimated with ``signal_params`` (default `FallParams()`).
        The regression, or with ``config.hidden`` the perceptron (adam, early stopping on 10% of the
        rows, at most 60 epochs, ``random_state`` 0), runs on standardised features; the scaling is
        folded into the first layer. Deterministic (one BLAS thread)."""
        from sklearn.exceptions import ConvergenceWarning  # heavy: sklearn
        from sklearn.linear_model import LogisticRegression
        from sklearn.neural_network import MLPClassifier
        from threadpoolctl import threadpool_limits

        config = config or StackConfig()
        X, y = [], []
        for item in streams:
            if len(item) != (3 if config.motion else 2):
                raise ValueError(f"stacker.fit: expected (shares, labels{', motion rows' if config.motion else ''})"
                                 f" per stream, got {len(item)} items")
            proba = np.ascontiguousarray(item[0], dtype=np.float64)
            labels = np.asarray(item[1], dtype=np.int64)
            if proba.ndim != 2 or proba.shape[1] != n_classes or labels.shape != (len(proba),):
                raise ValueError(f"stacker.fit: shares must be (n, {n_classes}) with (n,) labels, got "
                                 f"{proba.shape} and {labels.shape}")
            motion = _checked_motion(config, item[2] if config.motion else None, len(proba), "stacker.fit")
            if len(proba) == 0:
                continue
            H = config.history
            rows = np.stack([history_features(proba[max(0, i + 1 - H):i + 1], config.lags, config.means)
                             for i in range(len(proba))])
            X.append(rows if motion is None else np.hstack([rows, motion]))
            y.append(labels)
        if not X:
            raise ValueError("stacker.fit: no answers to fit on")
        X = np.concatenate(X)
        y = np.concatenate(y)
        keep = y >= 0
        if np.any(y[keep] >= n_classes):
            raise ValueError(f"stacker.fit: labels must be class indices < {n_classes}")
        X, y = X[keep], y[keep]
        columns = np.unique(y)
        if len(columns) < 2:
            raise ValueError(f"stacker.fit: needs answers of at least 2 classes, got {len(columns)}")
        mu = X.mean(axis=0)
        sd = X.std(axis=0)
        sd[sd < 1e-12] = 1.0                     # a constant column: left as it is
        if config.hidden:
            est = MLPClassifier(hidden_layer_sizes=config.hidden, alpha=float(config.alpha), early_stopping=True,
                                max_iter=60, random_state=0)
        else:
            est = LogisticRegression(C=float(config.C), max_iter=300, tol=1e-3)
        with threadpool_limits(1), warnings.catch_warnings():
            # tol 1e-3 is met long before the regression would move an answer; lbfgs still reports
            # the iteration cap on some draws (and the perceptron its epoch cap)
            warnings.simplefilter("ignore", ConvergenceWarning)
            est.fit((X - mu) / sd, y)
        if config.hidden:                        # scikit-learn's (in, out) matrices as (out, in)
            layers = [(w.T, b) for w, b in zip(est.coefs_, est.intercepts_)]
        else:
            layers = [(est.coef_, est.intercept_)]
        w0, b0 = layers[0]
        w0 = w0 / sd                             # the first layer on raw rows: w0 @ ((x - mu) / sd) + b0
        layers[0] = (w0, b0 - w0 @ mu)
        coef, intercept = layers[-1]
        if len(est.classes_) == 2:               # one logit z for the second class: logits (0, z)
            coef, intercept = np.vstack([np.zeros_like(coef), coef]), np.concatenate([[0.0], intercept])
        return cls(config, coef, intercept, est.classes_.astype(np.int64), n_classes, signal_params, layers[:-1])

    # -- persistence ------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"config": np.array(self.config.to_json()), "coef": self.coef, "intercept": self.intercept,
               "columns": self.columns}
        if self.signal_params is not None:
            out["signal_params"] = np.array(json.dumps(self.signal_params.to_dict()))
        for i, (w, b) in enumerate(self.hidden):
            out[f"hidden{i}.weight"], out[f"hidden{i}.bias"] = w, b
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], n_classes: int, where: Any,
                    prefix: str = "stacker.") -> "AnswerStacker":
        """A stacker from a model file's arrays (untrusted: every key checked)."""
        missing = [k for k in STACKER_KEYS if k not in arrays]
        if missing:
            raise ModelFileError(where, f"{prefix}{missing[0]} is missing (a stacker needs "
                                        f"{', '.join(prefix + k for k in STACKER_KEYS)})")
        config = StackConfig.from_json(json_scalar(arrays, "config", where, shown=prefix + "config"), where,
                                       prefix + "config")
        coef = real_array(arrays, "coef", where, shown=prefix + "coef", ndim=2)
        intercept = real_array(arrays, "intercept", where, shown=prefix + "intercept")
        columns = np.asarray(arrays["columns"])
        if columns.dtype.kind not in "iu" or columns.ndim != 1:
            raise ModelFileError(where, f"{prefix}columns: expected a 1-D integer array, got "
                                        f"{columns.dtype} of shape {columns.shape}")
        params = None
        if config.motion:
            if "signal_params" not in arrays:
                raise ModelFileError(where, f"{prefix}signal_params is missing (a stacker with motion features "
                                            f"needs its detector's parameters)")
            raw = json_scalar(arrays, "signal_params", where, shown=prefix + "signal_params")
            try:
                params = FallParams.from_dict(raw, source=f"{prefix}signal_params")
            except ValueError as exc:
                raise ModelFileError(where, str(exc)) from None
        elif "signal_params" in arrays:
            raise ModelFileError(where, f"{prefix}signal_params in a stacker without motion features")
        hidden = []
        for i in range(MAX_HIDDEN_LAYERS):
            names = (f"hidden{i}.weight", f"hidden{i}.bias")
            if i >= len(config.hidden):
                extra = [n for n in names if n in arrays]
                if extra:
                    raise ModelFileError(where, f"{prefix}{extra[0]} in a stacker of {len(config.hidden)} "
                                                f"hidden layers")
                continue
            missing = [n for n in names if n not in arrays]
            if missing:
                raise ModelFileError(where, f"{prefix}{missing[0]} is missing (the config has "
                                            f"{len(config.hidden)} hidden layers)")
            hidden.append((real_array(arrays, names[0], where, shown=prefix + names[0], ndim=2),
                           real_array(arrays, names[1], where, shown=prefix + names[1])))
        try:
            return cls(config, coef, intercept, columns, n_classes, params, hidden)
        except ValueError as exc:
            raise ModelFileError(where, str(exc)) from None


def _checked_motion(config: StackConfig, motion, n: int, where: str) -> np.ndarray | None:
    """``motion`` rows as (n, M) float64 for a stacker with motion features (None without)."""
    if not config.motion:
        if motion is not None:
            raise ValueError(f"{where}: this stacker reads no motion features")
        return None
    if motion is None:
        raise ValueError(f"{where}: this stacker reads motion features; pass the answers' rows (motion_rows)")
    motion = np.ascontiguousarray(motion, dtype=np.float64)
    if motion.shape != (n, config.n_motion_features()):
        raise ValueError(f"{where}: motion rows must be ({n}, {config.n_motion_features()}), got {motion.shape}")
    return motion


def signal_rows(config: StackConfig, params: FallParams, positions: np.ndarray, confidence: np.ndarray,
                fps: float, ends: np.ndarray) -> np.ndarray:
    """`motion_features` of the frames ``ends`` of one stream, from its signals estimated by a fall
    detector with ``params`` (`recognizer.falls.estimate_signals`: checked input, reset state)."""
    sig, armed = estimate_signals(params, positions, confidence, fps)
    ends = np.asarray(ends, dtype=np.int64)
    if ends.ndim != 1 or (len(ends) and (ends.min() < 0 or ends.max() >= len(sig))):
        raise ValueError(f"stacker motion rows: answer frames must lie in [0, {len(sig)})")
    H = config.motion_history
    out = np.empty((len(ends), config.n_motion_features()))
    for i, e in enumerate(ends):
        lo = max(0, int(e) + 1 - H)
        out[i] = motion_features(sig[lo:e + 1], armed[lo:e + 1], config.motion_lags, config.motion_mean)
    return out
