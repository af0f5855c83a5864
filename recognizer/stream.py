"""One answer per frame: the recognizer as an agent (or a benchmark) sees a stream.

`StreamRecognizer` wraps a fitted model and, optionally, a fall detector, and
returns at every frame the *current* answer: the latest class the model named
(an index into ``classes``), or a code when there is no activity answer:

* ``NONE`` (-1): no answer yet (no window has closed since the stream started);
* ``UNKNOWN`` (-2): the model's winning share is under its unknown threshold;
* ``TRANSITION`` (-3): the model names its ``transition`` class (a model
  trained with one; the class is not listed in ``classes``).

When the fall detector confirms a fall (state 2) the answer is ``falling``
(``classes`` always ends with it when the model does not hold it already).
With a fall detector, the model's own ``falling`` class is not answered by
default (``model_falls=False``: the answer is then the best other class), so
that every ``falling`` answer is a confirmed alarm of the detector: a stream
benchmark counts a ``falling`` answer as a fall alarm, and the forest alone
says ``falling`` for look-alikes (lying down) too. Likewise a model's
``transition`` class is not answered when ``stream_config.transition_answers``
is False.

Answers come from the model's windows (`online.StreamingRecognizer`): without a
``model.stream_config``, the key-pose windows (an answer at every key pose
after the first); with one (`recognizer.selection.StreamConfig`), a window
over the last ``window`` frames every ``hop`` frames, plus the key-pose
windows when ``stream_config.keypose``. The class shares of the answers are
smoothed causally (``stream_config.smooth``: mean of the last n answers or an
exponential average), or, with a ``model.stacker`` (`recognizer.stacking`), read
with the shares of the answers before them by a second stage (a stacker with
motion features also reads the signals of a fall detector with its
``signal_params``, pushed every frame: ``fall_detector`` itself when it is a
`recognizer.falls.FallDetector` with those parameters, else one of its own); the current
answer is their argmax (``unknown``
under the forest's ``unknown_threshold``, when it has one). `run` over a whole
recording is exactly `push` frame by frame (tested).

``new[t]`` is True at the frames where the answer changes (including the first
answer and a fall alarm); ``since[t]`` counts the seconds from that change
(from the first frame before any answer).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .falls import FallDetector
from .online import StreamingRecognizer
from .stacking import motion_features
from .skeleton import N_JOINTS, UNKNOWN

__all__ = ["FALLING", "NONE", "UNKNOWN_CODE", "TRANSITION", "TRANSITION_CLASS", "FrameAnswer", "Track",
           "StreamRecognizer", "code_name"]

NONE = -1
UNKNOWN_CODE = -2
TRANSITION = -3
TRANSITION_CLASS = "transition"
FALLING = "falling"
_CODE_NAMES = {NONE: "none", UNKNOWN_CODE: UNKNOWN, TRANSITION: TRANSITION_CLASS}


def model_classes_index(model, name: str) -> int:
    """The column of class ``name`` in ``model.classes_`` (-1 when the model lacks it)."""
    names = [str(c) for c in model.classes_]
    return names.index(name) if name in names else -1


def code_name(label: int, classes) -> str:
    """The name of one label: a class, or "none" / "unknown" / "transition"."""
    label = int(label)
    if label >= 0:
        return str(classes[label])
    try:
        return _CODE_NAMES[label]
    except KeyError:
        raise ValueError(f"label {label} is neither a class index nor one of -1, -2, -3") from None


@dataclass(slots=True)
class FrameAnswer:
    """The answer at one frame (one row of a `Track`)."""

    label: int           # index into classes, or NONE / UNKNOWN_CODE / TRANSITION
    activity: str        # its name ("none", "unknown", "transition" or a class)
    shares: np.ndarray   # (C,) float32: class shares of the current answer (zeros before the first)
    new: bool            # the answer changed at this frame
    since: float         # seconds since the current answer was given
    fall: int            # 0 none, 1 suspected, 2 confirmed fall alarm
    armed: bool          # the fall detector was able to fire at this frame
    t: float             # the frame's timestamp


@dataclass
class Track:
    """Per-frame answers over a recording (what `StreamRecognizer.run` returns)."""

    classes: tuple
    times: np.ndarray    # (T,) float64
    label: np.ndarray    # (T,) int16
    shares: np.ndarray   # (T, C) float32
    new: np.ndarray      # (T,) bool
    since: np.ndarray    # (T,) float32
    fall: np.ndarray     # (T,) int8
    armed: np.ndarray    # (T,) bool

    def __len__(self) -> int:
        return len(self.label)

    def _index(self, t) -> int:
        if isinstance(t, (int, np.integer)):
            i = int(t)
            if not -len(self) <= i < len(self):
                raise IndexError(f"frame {i} outside a track of {len(self)} frames")
            return i
        i = int(np.searchsorted(self.times, float(t), side="right")) - 1
        if i < 0:
            raise IndexError(f"time {t} is before the first frame ({self.times[0] if len(self) else 'empty'})")
        return i

    def activity(self, t) -> str:
        """The answer at frame ``t`` (an int) or at time ``t`` in seconds (a float: the last
        frame at or before it): "none", "unknown", "transition" or a class name."""
        return code_name(self.label[self._index(t)], self.classes)

    def activities(self) -> list[str]:
        """The answer at every frame, as names."""
        names = {c: code_name(c, self.classes) for c in np.unique(self.label)}
        return [names[c] for c in self.label]


class StreamRecognizer:
    """Per-frame current answer of a model (+ optional fall detector) over a stream.

    Parameters
    ----------
    model : ActivityModel
        A fitted Approach II model (key-pose windows); with a ``stream_config``
        it also answers every ``hop`` frames.
    fall_detector : optional
        An object with ``reset()`` and ``push(frame, confidence, t) -> int``
        (0 none, 1 suspected, 2 confirmed) and an ``armed`` attribute
        (e.g. `recognizer.falls.FallDetector`). None: ``fall`` is 0 and
        ``armed`` False at every frame.
    fps : float
        Frame rate of the stream (velocities and energies, as offline).
    model_falls : bool, optional
        Whether the model's ``falling`` class may be the answer; default: only
        without a fall detector. The reported shares are the model's either way,
        with one exception: when the model has a stacker and may not answer
        ``falling``, the reported ``falling`` share is the forest's window share,
        not the stacker's (the stacker learned that lying on the floor goes on
        a fall, and says so for look-alikes such as lying down on the couch
        too; agents that alert on the share raised false alarms on it).
    """

    def __init__(self, model, *, fall_detector=None, fps: float = 30.0, model_falls: bool | None = None):
        self.model = model
        self.fps = float(fps)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {fps!r}")
        self._keypose = StreamingRecognizer(model, fps=self.fps)
        self.stream = self._keypose.stream
        self._use_kp = self.stream is None or bool(self.stream.keypose)
        self._smooth = 1 if self.stream is None else int(self.stream.smooth)
        self._ema = self.stream is not None and self.stream.smooth_mode == "ema"
        self._threshold = float(model.forest.unknown_threshold)
        self._stacker = getattr(model, "stacker", None)
        # a stacker with motion features reads the signals of a fall detector with its parameters: the
        # attached one when it has them (the same signals; run once a frame), else one of its own
        self._motion = None
        self._motion_shared = False
        if self._stacker is not None and self._stacker.config.motion:
            self._motion_shared = isinstance(fall_detector, FallDetector) \
                and fall_detector.params == self._stacker.signal_params
            self._motion = fall_detector if self._motion_shared else FallDetector(self._stacker.signal_params)
        self._fall_col = model_classes_index(model, FALLING)
        model_classes = [str(c) for c in model.classes_]
        self._model_classes = model_classes
        classes = [c for c in model_classes if c != TRANSITION_CLASS]
        if FALLING not in classes:
            classes.append(FALLING)
        self.classes: tuple = tuple(classes)
        self._falling = self.classes.index(FALLING)
        # model class column -> label code / column of `classes`
        self._code = np.array([TRANSITION if c == TRANSITION_CLASS else self.classes.index(c)
                               for c in model_classes], dtype=np.int64)
        self._cols = np.array([i for i, c in enumerate(model_classes) if c != TRANSITION_CLASS])
        self._dst = np.array([self.classes.index(model_classes[i]) for i in self._cols])
        self.fall_detector = fall_detector
        self.model_falls = fall_detector is None if model_falls is None else bool(model_falls)
        self._mask = None
        masked = [FALLING] if not self.model_falls else []
        if self.stream is not None and not self.stream.transition_answers:
            masked.append(TRANSITION_CLASS)
        if any(c in model_classes for c in masked):
            self._mask = np.array([0.0 if c in masked else 1.0 for c in model_classes])
        self.reset()

    # -- state ------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the stream: the next frame pushed is frame 0 of a new one."""
        self._keypose.reset()
        if self.fall_detector is not None:
            self.fall_detector.reset()
        self._n = 0
        self._model_label = NONE
        self._model_shares = np.zeros(len(self.classes), dtype=np.float32)
        self._label = NONE
        self._t_change = math.nan
        self._recent: deque = deque(maxlen=self._smooth)
        self._avg = None
        self._history: deque | None = None if self._stacker is None else deque(maxlen=self._stacker.config.history)
        if self._motion is not None:
            if not self._motion_shared:
                self._motion.reset()
            h = self._stacker.config.motion_history
            self._signals: deque = deque(maxlen=h)
            self._armed: deque = deque(maxlen=h)

    @property
    def frames_seen(self) -> int:
        return self._n

    def _shares(self, shares: np.ndarray) -> np.ndarray:
        out = np.zeros(len(self.classes), dtype=np.float32)
        out[self._dst] = shares[self._cols]
        return out

    def _from_event(self, shares: np.ndarray) -> None:
        if self._history is not None:        # steady answers only (a stacker needs keypose=False)
            self._history.append(np.asarray(shares, dtype=np.float64))
            motion = None
            if self._motion is not None:
                cfg = self._stacker.config
                motion = motion_features(np.array(self._signals), np.array(self._armed), cfg.motion_lags,
                                         cfg.motion_mean)
            shares = self._stacker.shares(np.array(self._history), motion)
        if self._smooth > 1:
            if self._ema:
                a = 1.0 / self._smooth
                self._avg = shares.copy() if self._avg is None else a * shares + (1.0 - a) * self._avg
                shares = self._avg
            else:
                self._recent.append(shares)
                shares = sum(self._recent) / len(self._recent)
        best = int(shares.argmax() if self._mask is None else (shares * self._mask).argmax())
        if self._threshold > 0 and shares[best] < self._threshold:
            self._model_label = UNKNOWN_CODE
        else:
            self._model_label = int(self._code[best])
        self._model_shares = self._shares(shares)
        if self._history is not None and not self.model_falls and self._fall_col >= 0:
            # the detector owns `falling`: the reported share stays the forest's window share
            self._model_shares[self._falling] = self._history[-1][self._fall_col]

    # -- frames -----------------------------------------------------------------------
    def push(self, frame: np.ndarray, confidence: np.ndarray, t: float | None = None) -> FrameAnswer:
        """Add one frame ((15, 3) positions, (15,) confidences, timestamp in s); returns
        the answer at that frame."""
        n = self._n
        t = n / self.fps if t is None else float(t)
        if self._motion is not None:        # this frame's signals, before the answer it may close
            state = int(self._motion.push(frame, confidence, t))
            self._signals.append(self._motion.signal_row)
            self._armed.append(self._motion.armed)
        for event in self._keypose.push_events(frame, confidence, t):
            if event.kind == "steady" or self._use_kp:
                self._from_event(event.shares)
        fall, armed = 0, False
        if self.fall_detector is not None:  # a shared detector has been pushed above, as the stacker's
            fall = state if self._motion_shared else int(self.fall_detector.push(frame, confidence, t))
            armed = bool(getattr(self.fall_detector, "armed", False))
        if n == 0:
            self._t_change = t
        self._n = n + 1
        label = self._falling if fall == 2 else self._model_label
        shares = self._model_shares
        if fall == 2:
            shares = np.zeros(len(self.classes), dtype=np.float32)
            shares[self._falling] = 1.0
        new = label != self._label
        if new:
            self._label = label
            self._t_change = t
        return FrameAnswer(label, code_name(label, self.classes), shares, bool(new),
                           float(np.float32(t - self._t_change)), fall, armed, t)

    def run(self, positions: np.ndarray, confidence: np.ndarray, times: np.ndarray | None = None) -> Track:
        """Answers for a whole recording ((T, 15, 3), (T, 15)), continuing the current
        stream (call `reset` first for a new one); equal to `push` at every frame."""
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        confidence = np.ascontiguousarray(confidence, dtype=np.float64)
        if positions.ndim != 3 or positions.shape[1:] != (N_JOINTS, 3) \
                or confidence.shape != positions.shape[:2]:
            raise ValueError(f"positions must be (T, 15, 3) and confidence (T, 15), got {positions.shape} "
                             f"and {confidence.shape}")
        T = len(positions)
        if times is None:
            times = (self._n + np.arange(T)) / self.fps
        times = np.asarray(times, dtype=np.float64)
        if times.shape != (T,):
            raise ValueError(f"times must be ({T},), got {times.shape}")
        C = len(self.classes)
        label = np.empty(T, np.int16)
        shares = np.empty((T, C), np.float32)
        new = np.empty(T, bool)
        since = np.empty(T, np.float32)
        fall = np.empty(T, np.int8)
        armed = np.empty(T, bool)
        push = self.push
        for i in range(T):
            a = push(positions[i], confidence[i], float(times[i]))
            label[i] = a.label
            shares[i] = a.shares
            new[i] = a.new
            since[i] = a.since
            fall[i] = a.fall
            armed[i] = a.armed
        return Track(self.classes, times, label, shares, new, since, fall, armed)
