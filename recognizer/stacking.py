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
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from .validate import ModelFileError, json_scalar, real_array

__all__ = ["StackConfig", "AnswerStacker", "history_features", "STACKER_KEYS", "MAX_HISTORY"]

#: Longest history (answers) a stacker may look back: a larger value in a file is damage, not a model.
MAX_HISTORY = 10_000

#: Keys of a stacker inside a model file (each prefixed with ``stacker.``).
STACKER_KEYS = ("config", "coef", "intercept", "columns")


@dataclass(frozen=True)
class StackConfig:
    """Which history the stacker reads and how strongly its regression is regularised.

    lags : answers back whose shares are features (0 = the current answer).
    means : lengths (answers) of trailing means of the shares.
    C : inverse L2 strength of the logistic regression (scikit-learn's ``C``).
    """

    lags: tuple[int, ...] = (0, 1, 2, 4, 8, 16)
    means: tuple[int, ...] = (20, 60)
    C: float = 1.0

    def __post_init__(self) -> None:
        for name in ("lags", "means"):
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

    @property
    def history(self) -> int:
        """How many answers back the features reach (the length of the online ring)."""
        return max(max(self.lags) + 1, max(self.means, default=1))

    def n_features(self, n_classes: int) -> int:
        return (len(self.lags) + len(self.means)) * int(n_classes)

    def to_json(self) -> str:
        return json.dumps({"lags": list(self.lags), "means": list(self.means), "C": float(self.C)})

    @classmethod
    def from_json(cls, data: Any, where: Any, field: str = "stacker.config") -> "StackConfig":
        if not isinstance(data, dict):
            raise ModelFileError(where, f"{field}: expected a JSON object, got {type(data).__name__}")
        unknown = sorted(set(map(str, data)) - {"lags", "means", "C"})
        if unknown:
            raise ModelFileError(where, f"{field}: unknown field(s) {unknown}; known: ['C', 'lags', 'means']")
        kw = {}
        for name in ("lags", "means"):
            if name in data:
                v = data[name]
                if not isinstance(v, list):
                    raise ModelFileError(where, f"{field}.{name} must be a list of integers, got {v!r}")
                kw[name] = tuple(v)
        if "C" in data:
            kw["C"] = data["C"]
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


class AnswerStacker:
    """Multinomial logistic regression over the recent answers' class shares.

    ``coef`` (K, F) and ``intercept`` (K,) give the logits of the model classes
    ``columns`` (K indices into the forest's classes, the ones the stacking data
    held); `shares` returns a row over all ``n_classes`` (zero for the others).
    """

    def __init__(self, config: StackConfig, coef: np.ndarray, intercept: np.ndarray, columns: np.ndarray,
                 n_classes: int):
        self.config = config
        self.coef = np.ascontiguousarray(coef, dtype=np.float64)
        self.intercept = np.ascontiguousarray(intercept, dtype=np.float64)
        self.columns = np.ascontiguousarray(columns, dtype=np.int64)
        self.n_classes = int(n_classes)
        F = config.n_features(self.n_classes)
        K = len(self.columns)
        if self.coef.shape != (K, F) or self.intercept.shape != (K,):
            raise ValueError(f"stacker: coef {self.coef.shape} and intercept {self.intercept.shape} do not fit "
                             f"{K} classes and {F} features")
        if K < 1 or len(np.unique(self.columns)) != K or self.columns.min() < 0 or self.columns.max() >= n_classes:
            raise ValueError(f"stacker: columns must be distinct class indices in [0, {n_classes}), "
                             f"got {self.columns.tolist()}")

    # -- answers ----------------------------------------------------------------------
    def shares(self, hist: np.ndarray) -> np.ndarray:
        """The stacked shares (n_classes,) of the newest answer of ``hist`` (k, n_classes)."""
        x = history_features(hist, self.config.lags, self.config.means)
        z = self.coef @ x + self.intercept
        z = np.exp(z - z.max())
        out = np.zeros(self.n_classes)
        out[self.columns] = z / z.sum()
        return out

    def transform(self, proba: np.ndarray) -> np.ndarray:
        """Stacked shares of every answer of one stream, offline: ``proba`` (n, n_classes), the
        forest's shares in answer order; row i uses rows ..i only (as `shares` online)."""
        proba = np.ascontiguousarray(proba, dtype=np.float64)
        if proba.ndim != 2 or proba.shape[1] != self.n_classes:
            raise ValueError(f"stacker.transform: expected (n, {self.n_classes}) shares, got {proba.shape}")
        H = self.config.history
        out = np.empty_like(proba)
        for i in range(len(proba)):
            out[i] = self.shares(proba[max(0, i + 1 - H):i + 1])
        return out

    # -- fitting ----------------------------------------------------------------------
    @classmethod
    def fit(cls, streams: Iterable[tuple[np.ndarray, np.ndarray]], n_classes: int,
            config: StackConfig | None = None) -> "AnswerStacker":
        """Fit on held-out streams: pairs of (forest shares (n, n_classes), labels (n,) int: the model
        class index the answer should name, -1 for rows to leave out). Deterministic (one BLAS thread)."""
        from sklearn.exceptions import ConvergenceWarning  # heavy: sklearn
        from sklearn.linear_model import LogisticRegression
        from threadpoolctl import threadpool_limits

        config = config or StackConfig()
        X, y = [], []
        for proba, labels in streams:
            proba = np.ascontiguousarray(proba, dtype=np.float64)
            labels = np.asarray(labels, dtype=np.int64)
            if proba.ndim != 2 or proba.shape[1] != n_classes or labels.shape != (len(proba),):
                raise ValueError(f"stacker.fit: shares must be (n, {n_classes}) with (n,) labels, got "
                                 f"{proba.shape} and {labels.shape}")
            if len(proba) == 0:
                continue
            H = config.history
            X.append(np.stack([history_features(proba[max(0, i + 1 - H):i + 1], config.lags, config.means)
                               for i in range(len(proba))]))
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
        lr = LogisticRegression(C=float(config.C), max_iter=300, tol=1e-3)
        with threadpool_limits(1), warnings.catch_warnings():
            # tol 1e-3 is met long before the regression would move an answer; lbfgs still reports
            # the iteration cap on some draws
            warnings.simplefilter("ignore", ConvergenceWarning)
            lr.fit(X, y)
        return cls(config, lr.coef_, lr.intercept_, lr.classes_.astype(np.int64), n_classes)

    # -- persistence ------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"config": np.array(self.config.to_json()), "coef": self.coef, "intercept": self.intercept,
                "columns": self.columns}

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
        try:
            return cls(config, coef, intercept, columns, n_classes)
        except ValueError as exc:
            raise ModelFileError(where, str(exc)) from None
