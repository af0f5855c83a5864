"""Online recognizer: a skeleton stream in, one answer per key-pose window out.

`StreamingRecognizer` runs the offline chain of an Approach II `ActivityModel`
(`preprocess`, the features of Sect. 3.2, the key-pose detector of Sect. 3.5,
the window features of Eqs. 3.22-3.24, the optional min-max normaliser and the
DE forest) one frame at a time, with a fixed-size state: nothing about the
past is recomputed or even kept beyond what the next frame needs (the previous
preprocessed frame and its angles and normals, the last valid torso rotation,
the running sum of the energies, the hysteresis flag, the running max/min of
the 72 dynamic features since the last key pose and the static features at
that key pose). `push` returns an `Event` when a window closes, i.e. at the
frame of every key pose after the first.

Exactness. Two steps of the offline chain look at the whole sequence: the
subject's height (a median over all frames) and the hysteresis bound
E_u = e_u_factor * mean(E). A stream cannot, so it runs the causal variants
of `selection.SelectionConfig` (see `selection.causal_config`):
``height_mode="calibration"`` (height from the frames seen so far, fixed after
``calibration_frames``), ``e_u_mode="running"`` (E_u_t from the mean energy of
the previous frames) and, with ``fill_untracked``, ``fill_mode="causal"``.

* A model trained with a causal config (``config.is_causal``; e.g.
  ``ActivityModel(causal_config())``): the events of a stream are the windows
  of ``model.predict(seq)`` on the same frames (same bounds, features equal to
  rounding, same labels and shares); `finish` adds the single whole-stream
  window that the offline pipeline reports when a sequence has fewer than two
  key poses. So the answer at frame t is what the offline pipeline gives on
  frames 0..t, at O(1) cost per frame.
* A model trained with the default (whole-sequence) config still works: it is
  run with the causal counterpart of its config, so the key poses and the
  features differ slightly from the offline ones. On CAD-60 (the seed's 20
  folds, 100 trees, ``bench/online.py --agreement``): 81% of the offline
  windows are found online with the same bounds, 98% of those with the same
  label; 96% of the frames get the same label (each frame labelled by the
  window covering it); every one of the 92 test sequences gets the same
  sequence label.

Steady-rate windows. With a `selection.StreamConfig` (``stream=`` or the
model's ``stream_config``) a window over the last ``stream.window`` frames
also closes every ``stream.hop`` frames (an `Event` of ``kind="steady"``), so
an answer never waits for a key pose; a ring of the last ``window`` frames'
features is all it keeps. Its offline counterpart is
`selection.sliding_windows` (`ActivityModel.predict_steady`): same bounds,
features to rounding, same labels and shares. With ``stream.context`` the ring
keeps the last ``context`` frames and the event's features end with the
context features of the longer window (`StreamConfig.context`).

Mirroring is a training-time augmentation only: the stream is not mirrored.
Only Approach II streams: Approach I's windows split a sequence into
round(T / window) equal parts, which depends on the length T of the whole
sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _online_kernels as _k
from .features import ENERGY_UNITS
from .preprocess import height_or_raw
from .selection import SelectionConfig, StreamConfig, causal_config
from .skeleton import N_JOINTS, UNKNOWN

__all__ = ["Event", "StreamingRecognizer"]

_F64 = np.dtype(np.float64)
_FRAME_SHAPE = (N_JOINTS, 3)
_CONF_SHAPE = (N_JOINTS,)
DEFAULT_FPS = 30.0
# numpy's arccos, as `features.projected_angles` (see `_online_kernels`)
_arccos = np.arccos


@dataclass(slots=True)
class Event:
    """One closed key-pose window and the model's answer.

    activity : the class with the largest share, or ``"unknown"`` when that
        share is below the forest's ``unknown_threshold`` (as `ActivityModel.predict`).
    shares : (n_classes,) class shares (sum to 1), columns as ``classes``.
    classes : (n_classes,) the model's classes.
    first, last : frame indices (0-based, inclusive) of the window: the two key
        poses that bound it (for a ``fallback`` window: 0 and the last frame).
    t_first, t_last : the timestamps pushed with those frames.
    key_pose : the frame of the key pose that closed the window (= ``last``).
    features : (264,) the window's features before normalisation (the row of
        `selection.Windows.X` the offline pipeline computes for it).
    fallback : True for the whole-stream window of `StreamingRecognizer.finish`.
    kind : "keypose" (a key-pose window, or the fallback) or "steady" (a window
        over the last ``stream.window`` frames; ``key_pose`` is then its last frame).
    """

    activity: str
    shares: np.ndarray
    classes: np.ndarray
    first: int
    last: int
    t_first: float
    t_last: float
    key_pose: int
    features: np.ndarray
    fallback: bool = False
    kind: str = "keypose"

    @property
    def bounds(self) -> tuple[int, int]:
        return (self.first, self.last)

    @property
    def duration(self) -> float:
        return self.t_last - self.t_first


class StreamingRecognizer:
    """Incremental Approach II recognizer over a stream of skeleton frames.

    Parameters
    ----------
    model : ActivityModel
        A fitted Approach II model. Its config is run in its causal form
        (``self.config``); results equal the offline ones exactly when
        ``model.config.is_causal`` (``self.matches_offline``).
    fps : float, optional
        Frame rate of the stream in Hz, used for the velocities and the energy
        exactly as the offline ``Sequence.fps`` (default 30, CAD-60's rate).
        Timestamps are only reported, never used for the features.
    height : float, optional
        The subject's height in metres-of-skeleton (as `preprocess.subject_height`)
        when known beforehand: every frame is divided by it and no calibration
        takes place (the offline counterpart is ``preprocess(seq, height=...)``).

    Examples
    --------
    >>> rec = StreamingRecognizer(ActivityModel(causal_config()).fit(train))  # doctest: +SKIP
    >>> for frame, conf, t in camera:                                         # doctest: +SKIP
    ...     event = rec.push(frame, conf, t)
    ...     if event is not None:
    ...         print(event.activity, event.t_first, event.t_last)
    """

    def __init__(self, model, *, fps: float | None = None, height: float | None = None,
                 stream: StreamConfig | None = None):
        config: SelectionConfig = model.config
        if config.approach != 2:
            raise ValueError("StreamingRecognizer supports Approach II models only: Approach I's fixed "
                             "windows split a sequence into round(T / window) parts, which depends on the "
                             "length T of the whole sequence")
        forest = model.forest
        if not hasattr(forest, "_model"):
            raise ValueError("StreamingRecognizer needs a fitted model")
        self.model = model
        self.config = causal_config(config)
        self.matches_offline = bool(config.is_causal and height is None)
        self.fps = DEFAULT_FPS if fps is None else float(fps)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {fps!r}")
        if height is not None and not (math.isfinite(height) and height > 0):
            raise ValueError(f"height must be positive, got {height!r}")
        self.height = None if height is None else float(height)
        self.classes = np.asarray(model.classes_)
        self._threshold = float(forest.unknown_threshold)
        if self._threshold > 0 and np.any(self.classes == UNKNOWN):
            raise ValueError(f"a class is named {UNKNOWN!r}: unknown_threshold > 0 would be ambiguous")
        self._proba_one = forest.predict_proba_one
        if stream is None:
            stream = getattr(model, "stream_config", None)
        if stream is not None and not isinstance(stream, StreamConfig):
            raise TypeError(f"stream must be a selection.StreamConfig, got {type(stream).__name__}")
        self.stream = stream
        # a model whose steady windows carry the global features classifies those only
        self._kp_events = stream is None or not (stream.global_features or stream.context)
        lo = span = None
        if model.normalizer is not None and self._kp_events:
            lo = np.asarray(model.normalizer.min_, dtype=np.float64)
            span = np.asarray(model.normalizer.max_, dtype=np.float64) - lo
            if lo.shape != (_k.N_FEATURES,):
                raise ValueError(f"the model's normaliser has {lo.shape} columns, expected {_k.N_FEATURES}")
        adaptive = isinstance(config.e_min, str)
        self._S = _k.new_state(self.fps, 0.0 if adaptive else float(config.e_min), adaptive,
                               float(config.adaptive_factor), float(config.e_u_factor),
                               float(ENERGY_UNITS.index(config.energy_units)), bool(config.fill_untracked),
                               lo, span)
        self._n_cal = 0 if self.height is not None else int(self.config.calibration_frames)
        self._cal_P = np.empty((self._n_cal, N_JOINTS, 3))
        self._cal_R = np.empty((self._n_cal, N_JOINTS, 3))
        self._cal_C = np.empty((self._n_cal, N_JOINTS))
        self._ring = None if stream is None else np.zeros(
            (stream.ring_size, _k.RING_WIDTH + (_k.N_GLOBAL_FRAME if stream.global_features else 0)))
        n_steady = _k.N_FEATURES if stream is None else stream.n_features
        self._steady_x = np.zeros(n_steady)
        self._normalize = model.normalizer.transform if model.normalizer is not None else None
        self._cos = self._S[_k.COS:_k.COS + _k.N_ANGLES]
        self._acos = self._S[_k.ACOS:_k.ACOS + _k.N_ANGLES]
        self.reset()

    # -- state ------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the stream: the next frame pushed is frame 0 of a new one."""
        _k.reset_state(self._S)
        if self.height is not None:
            self._S[_k.H] = self.height
        self._n = 0
        self._t0 = 0.0
        self._t_last = 0.0
        self._kp = -1
        self._t_kp = math.nan
        self._latest: Event | None = None
        if getattr(self, "_ring", None) is not None:
            self._times = np.zeros(self.stream.ring_size)

    @property
    def frames_seen(self) -> int:
        """Frames pushed since the start (or the last `reset`)."""
        return self._n

    @property
    def latest(self) -> Event | None:
        """The last event returned (None before the first)."""
        return self._latest

    @property
    def n_key_poses(self) -> int:
        """Key poses found so far (frame 0's is known from frame 1 on)."""
        return int(self._S[_k.NKP])

    @property
    def last_key_pose(self) -> int | None:
        """Frame index of the last key pose, None before the first."""
        return None if self._kp < 0 else self._kp

    @property
    def height_estimate(self) -> float:
        """The height frames are divided by now (1.0 before the first frame)."""
        return float(self._S[_k.H])

    def time_since_key_pose(self, t: float) -> float:
        """Seconds from the last key pose to time ``t`` (inf before the first key pose)."""
        return math.inf if self._kp < 0 else float(t) - self._t_kp

    # -- frames -----------------------------------------------------------------------
    def push(self, frame: np.ndarray, confidence: np.ndarray, t: float | None = None) -> Event | None:
        """Add one frame; returns the `Event` of the window it closes, if any (with
        steady windows on and both kinds closing at this frame: the steady one;
        `push_events` returns both).

        Parameters
        ----------
        frame : (15, 3) joint positions in metres, OpenNI sensor frame, joints
            in the order of `skeleton.JOINTS` (a row of ``Sequence.positions``).
        confidence : (15,) per-joint confidence in [0, 1].
        t : timestamp in seconds (default: frames_seen / fps); reported in events.

        Raises
        ------
        ValueError
            Wrong shapes, a non-finite position or a confidence outside [0, 1]
            (the frame is then ignored: the state is unchanged).
        """
        kp, steady = self._push(frame, confidence, t)
        return kp if steady is None else steady

    def push_events(self, frame: np.ndarray, confidence: np.ndarray, t: float | None = None) -> list[Event]:
        """Add one frame (as `push`); returns every window it closes: the key-pose
        window first, then the steady one (0, 1 or 2 events)."""
        kp, steady = self._push(frame, confidence, t)
        if kp is None:
            return [] if steady is None else [steady]
        return [kp] if steady is None else [kp, steady]

    def _push(self, frame, confidence, t):
        if frame.__class__ is not np.ndarray or frame.dtype is not _F64 or not frame.flags.c_contiguous:
            frame = np.ascontiguousarray(frame, dtype=np.float64)
        if confidence.__class__ is not np.ndarray or confidence.dtype is not _F64 \
                or not confidence.flags.c_contiguous:
            confidence = np.ascontiguousarray(confidence, dtype=np.float64)
        if frame.shape != _FRAME_SHAPE or confidence.shape != _CONF_SHAPE:
            raise ValueError(f"frame must be {_FRAME_SHAPE} and confidence {_CONF_SHAPE}, "
                             f"got {frame.shape} and {confidence.shape}")
        S = self._S
        n = self._n
        if n < self._n_cal:
            ok = self._calibrate(frame, confidence, n)
        else:
            ok = _k.fill_stage1(S, frame, confidence) == 0
        if not ok:
            raise ValueError(f"frame {n}: positions must be finite and confidences in [0, 1]")
        _arccos(self._cos, out=self._acos)
        code = _k.stage2(S)
        t = n / self.fps if t is None else float(t)
        self._n = n + 1
        self._t_last = t
        if n == 0:
            self._t0 = t
        steady = None
        if self._ring is not None:
            _k.ring_push(S, self._ring)
            self._times[n % self.stream.ring_size] = t
            if (n + 1) % self.stream.hop == 0:
                steady = self._steady_event(n)
        if code == 0:
            return None, steady
        event = None
        if code & _k.KP_FRAME0:
            self._kp, self._t_kp = 0, self._t0
        if code & _k.WINDOW and self._kp_events:
            event = self._event(self._kp, n, self._t_kp, t, False)
        if code & _k.KP_NOW:
            self._kp, self._t_kp = n, t
        return event, steady

    def _steady_event(self, n) -> Event:
        x = self._steady_x
        st = self.stream
        _k.slide_features(self._S, self._ring, st.window, x)
        if st.context:
            _k.context_features(self._S, self._ring, st.context, x,
                                _k.N_FEATURES + (_k.N_GLOBAL if st.global_features else 0),
                                st.context_mode == "dynamic")
        shares = self._proba_one(x if self._normalize is None else self._normalize(x[None])[0])
        best = int(shares.argmax())
        label = self.classes[best]
        if self._threshold > 0 and shares[best] < self._threshold:
            label = UNKNOWN
        W, R = st.window, st.ring_size
        first = max(0, n - W + 1)
        event = Event(label, shares, self.classes, first, n, float(self._times[first % R]),
                      float(self._times[n % R]), n, self._steady_x.copy(), False, "steady")
        self._latest = event
        return event

    def _calibrate(self, frame, confidence, n) -> bool:
        """`stage1` of a calibration frame: the height over the frames seen so far."""
        S = self._S
        saved = S.copy()
        if not _k.fill_frame(S, frame, confidence):
            return False
        self._cal_P[n] = S[_k.FILLED:_k.FILLED + 3 * N_JOINTS].reshape(_FRAME_SHAPE)
        self._cal_R[n] = frame
        self._cal_C[n] = confidence
        try:
            S[_k.H] = height_or_raw(self._cal_P[:n + 1], self._cal_C[:n + 1], self._cal_R[:n + 1])
        except ValueError as exc:  # a degenerate skeleton (all joints at one point): frame ignored
            S[:] = saved
            raise ValueError(f"frame {n}: {exc}") from None
        _k.stage1(S, confidence)
        return True

    def _event(self, first, last, t_first, t_last, fallback) -> Event:
        S = self._S
        shares = self._proba_one(S[_k.XN:_k.XN + _k.N_FEATURES])
        best = int(shares.argmax())
        label = self.classes[best]
        if self._threshold > 0 and shares[best] < self._threshold:
            label = UNKNOWN
        event = Event(label, shares, self.classes, first, last, t_first, t_last, last,
                      S[_k.X:_k.X + _k.N_FEATURES].copy(), fallback)
        self._latest = event
        return event

    def finish(self) -> Event | None:
        """End of the stream: the whole-stream window [0, frames_seen - 1] when fewer
        than two key poses were found (the offline pipeline's ``fallback``
        window), else None (every window has already been reported). The state is
        kept; call `reset` to start a new stream."""
        if self._n == 0 or self._S[_k.NKP] >= 2 or not self._kp_events:
            return None
        _k.fallback_window(self._S)
        return self._event(0, self._n - 1, self._t0, self._t_last, True)

    def push_many(self, frames: np.ndarray, confidences: np.ndarray, times: np.ndarray | None = None,
                  *, finish: bool = False) -> list[Event]:
        """`push_events` every frame of (T, 15, 3) positions and (T, 15) confidences;
        returns the events in order (plus `finish`'s when ``finish=True``)."""
        frames = np.ascontiguousarray(frames, dtype=np.float64)
        confidences = np.ascontiguousarray(confidences, dtype=np.float64)
        if frames.ndim != 3 or confidences.shape != frames.shape[:2]:
            raise ValueError(f"frames must be (T, 15, 3) and confidences (T, 15), got {frames.shape} "
                             f"and {confidences.shape}")
        n0 = self._n
        if times is None:
            times = (n0 + np.arange(len(frames))) / self.fps
        times = np.asarray(times, dtype=np.float64)
        out = []
        push = self.push
        push = self.push_events
        for i in range(len(frames)):
            evs = push(frames[i], confidences[i], float(times[i]))
            if evs:
                out.extend(evs)
        if finish:
            ev = self.finish()
            if ev is not None:
                out.append(ev)
        return out
