"""A per-frame fall detector on the raw Kinect skeleton, to run beside the forest.

`FallDetector` reads the 15 OpenNI joints (metres, sensor frame: x right,
y up, z away from the camera; confidence 1 / 0.5 / 0) one frame at a time and
answers 0 (nothing), 1 (fall suspected: the trunk came down fast and is now
low) or 2 (fall confirmed: the person stays down). It needs no calibration
step and no camera pose:

* **Up direction.** Starts at the sensor's +y and follows the feet -> neck
  line of the person whenever they stand straight (trunk and legs both within
  ``gate_deg`` of the current estimate), averaged over time (running mean of
  the first samples, then an exponential average with time constant
  ``up_time_s``). A camera tilted by 15-20 degrees converges within the first
  seconds of standing.
* **Floor.** The lower tracked foot whenever the hips are at least 0.3 m
  above it along up (standing, walking, sitting on a seat; not lying, not
  sitting on the floor); with no foot tracked, the lower foot estimate, only
  while standing straight. The floor is kept as a point: the running mean of
  those foot positions, then an exponential average (``floor_time_s``) whose
  steps along up are clipped to 0.1 m (a foot outlier cannot move it); its
  level is that point projected on the current up, so it follows the up
  estimate. The detector is **armed** (able to fire) once
  ``calibration_frames`` floor samples are in, and stays armed afterwards,
  whatever the feet's confidence. A person never seen with the hips above the
  feet (lying from the first frame) leaves it unarmed.
* **Signals** (`FallTrack`): heights above the floor of the head and of the
  trunk centre (torso joint and the two hips, hips weighted twice), the
  trunk's vertical speed and 3-D speed, the body axis angle (mid-hips ->
  neck against up), all from positions smoothed with time constant
  ``smooth_s``. Every joint is used whatever its confidence (NiTE and the
  simulated Kinect report an estimate for untracked joints); only the floor
  needs a foot with confidence > 0.
* **Decision.** *Down*: trunk centre under ``down_height_m`` and either the
  body axis over ``lying_axis_deg`` or the head under ``head_down_m``; or
  the head under ``head_floor_m`` with the axis over ``lying_axis_deg`` (head
  on the floor, hips still on a seat); or *slumped*: trunk centre under
  ``slump_trunk_m`` and head under ``slump_head_m`` (half reclined on the
  floor or against furniture after falling backward), entered only within
  ``impact_window_s`` of a *tilted impact* (head coming down faster than
  ``tilt_impact_speed_mps`` and trunk faster than ``tilt_trunk_speed_mps``
  while the body axis is over ``tilt_impact_deg``: sitting down keeps the
  trunk upright, bending or kneeling lowers it slowly); or *slumped back*:
  trunk centre under ``back_trunk_m`` and head under ``back_head_m``, entered
  only within ``impact_window_s`` of a *backward impact* (head coming down
  faster than ``tilt_impact_speed_mps`` and trunk faster than
  ``back_trunk_speed_mps`` while the body leans back by more than
  ``back_impact_deg``: a fall onto a seat or against furniture; bending and
  kneeling lean forward, and lying down on a couch leans back with the trunk
  already at rest on the seat). The backward lean is the body axis's angle
  in the sagittal plane, forward being up x (left hip -> right hip). It is left only
  beyond the margins (``hysteresis_m`` on every height, 15 degrees on the
  axis). *Impact*: the
  trunk's vertical speed under ``-impact_speed_mps`` or the head's under
  ``-head_impact_speed_mps``, at most ``impact_window_s`` before going down,
  or while down. State 1 while down after an impact; state 2 (confirmed) once down for ``confirm_s`` after an
  impact, or ``long_lie_s`` without one (a slow collapse), with the trunk
  speed under ``still_speed_mps`` (lying still); it holds until the person is
  up again.

``run`` equals a loop of ``push`` at times ``i / fps`` exactly (the same
numba kernel, `recognizer._fall_kernels.step`, runs both).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from . import _fall_kernels as _k
from . import cad60
from .files import atomic_write_json
from .skeleton import N_JOINTS, Sequence
from .validate import ModelFileError, read_json_file

__all__ = ["FallParams", "FallDetector", "FallTrack", "RealDataCheck", "alarm_onsets", "real_data_check",
           "real_data_rows", "estimate_signals", "decide_states", "N_SIGNALS",
           "NOTHING", "SUSPECTED", "CONFIRMED"]

NOTHING, SUSPECTED, CONFIRMED = 0, 1, 2


# (name, lo, hi, lo_open): allowed range of each field
_RANGES: dict[str, tuple[float, float, bool]] = {
    "down_height_m": (0.0, 1.5, True),
    "hysteresis_m": (0.0, 0.5, False),
    "head_down_m": (0.0, 2.0, False),
    "lying_axis_deg": (15.0, 180.0, False),
    "impact_speed_mps": (0.0, 10.0, True),
    "impact_window_s": (0.0, 10.0, False),
    "confirm_s": (0.0, 30.0, False),
    "long_lie_s": (0.0, 600.0, False),
    "still_speed_mps": (0.0, 100.0, True),
    "head_floor_m": (0.0, 2.0, False),
    "head_impact_speed_mps": (0.0, 10.0, True),
    "smooth_s": (0.0, 2.0, True),
    "gate_deg": (1.0, 90.0, False),
    "up_time_s": (0.0, 3600.0, True),
    "floor_time_s": (0.0, 3600.0, True),
    "calibration_frames": (1.0, 10000.0, False),
    "slump_trunk_m": (0.0, 1.5, False),
    "slump_head_m": (0.0, 2.0, False),
    "tilt_impact_deg": (15.0, 180.0, False),
    "tilt_impact_speed_mps": (0.0, 10.0, True),
    "tilt_trunk_speed_mps": (0.0, 10.0, True),
    "back_impact_deg": (0.0, 180.0, False),
    "back_trunk_speed_mps": (0.0, 10.0, True),
    "back_trunk_m": (0.0, 1.5, False),
    "back_head_m": (0.0, 2.0, False),
}


@dataclass(frozen=True)
class FallParams:
    """The detector's thresholds (see the module docstring for what each does).

    The decision thresholds were fitted on simulated TRAINING people in
    three stages of ``python -m harsim.studies.fall_fit``: the lying rule
    (down_height_m .. head_impact_speed_mps; SIM_VERSION 2) on 120 fall
    streams and 1.5 h of fall-free streams with look-alikes
    (`harsim.studies.fall_fit.GRID_STAGE1`); the slumped rule (slump_trunk_m ..
    tilt_trunk_speed_mps, and confirm_s again; SIM_VERSION 2) on those 120
    plus 400 balanced 60 s fall episodes and 3 h of fall-free streams
    (`harsim.studies.fall_fit.GRID_STAGE2`: 9 misses of 520, no false alarm);
    then the backward rule (back_impact_deg .. back_head_m; SIM_VERSION 3) by
    ``python -m harsim.studies.fall_fit --json out/fall-fit.json --workers 2``
    on the same streams (`harsim.studies.fall_fit.GRID`; no candidate reached
    the 0.99 training recall, so the fallback rule chose: 6 misses of 520
    instead of 13, no false alarm). On VALIDATION people (200 random-type
    streams, 2 h fall-free; 200 balanced episodes as ``harsim stream-eval``
    draws them) they give recall 0.990 / 0.995 (without the backward rule:
    0.985 / 0.980), delay median 1.07 s / p90 1.50 s, 0 false alarms, and 0 alarms on
    the real CAD-60 recordings; on 400 more validation episodes (seeds from
    1,500,000) and 3 h fall-free, 0.985 against 0.943 without it (backward
    falls 0.988 against 0.80), no false alarm. hysteresis_m, impact_window_s
    and the estimation settings (smooth_s .. calibration_frames) were set by
    hand.
    """

    down_height_m: float = 0.30
    hysteresis_m: float = 0.10
    head_down_m: float = 0.40
    lying_axis_deg: float = 40.0
    impact_speed_mps: float = 0.9
    impact_window_s: float = 1.5
    confirm_s: float = 0.3
    long_lie_s: float = 2.5
    still_speed_mps: float = 1.2
    head_floor_m: float = 0.20
    head_impact_speed_mps: float = 1.2
    smooth_s: float = 0.1
    gate_deg: float = 25.0
    up_time_s: float = 5.0
    floor_time_s: float = 3.0
    calibration_frames: int = 15
    slump_trunk_m: float = 0.6
    slump_head_m: float = 1.0
    tilt_impact_deg: float = 55.0
    tilt_impact_speed_mps: float = 1.5
    tilt_trunk_speed_mps: float = 1.3
    back_impact_deg: float = 30.0
    back_trunk_speed_mps: float = 0.3
    back_trunk_m: float = 0.85
    back_head_m: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"FallParams.{f.name} must be a number, got {v!r}")
            v = float(v)
            lo, hi, lo_open = _RANGES[f.name]
            if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
                raise ValueError(f"FallParams.{f.name} must be finite and in {'(' if lo_open else '['}{lo:g}, "
                                 f"{hi:g}], got {v!r}")
            if f.name == "calibration_frames":
                if v != int(v):
                    raise ValueError(f"FallParams.calibration_frames must be an integer, got {v!r}")
                v = int(v)
            object.__setattr__(self, f.name, v)

    def to_array(self) -> np.ndarray:
        """float64 vector in field order (the kernel's ``P``)."""
        return np.array([float(getattr(self, f.name)) for f in dataclasses.fields(self)], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "FallParams":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "FallParams") -> "FallParams":
        """Validated params from a mapping (unknown keys are an error; missing ones take the defaults)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: expected an object of fall-detector parameters, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in data if k not in names)
        if unknown:
            raise ValueError(f"{source}: unknown fall-detector parameter(s) {unknown}; known: {sorted(names)}")
        try:
            return cls(**dict(data))
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None

    def save(self, path: str | os.PathLike) -> Path:
        """Write as JSON (atomically)."""
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FallParams":
        """Read a JSON file written by `save` (or by hand, or a ``fall_fit`` report); every value
        is validated. Raises `recognizer.validate.ModelFileError` (a ValueError, one line naming
        the file) for a bad file, `recognizer.validate.ModelFileNotFoundError` (also a
        FileNotFoundError) when it does not exist."""
        path = Path(path)
        data = read_json_file(path, what="fall-detector parameters")
        if isinstance(data, dict) and "params" in data and isinstance(data["params"], dict):
            data = data["params"]          # a fall_fit report holds its fitted params under "params"
        try:
            return cls.from_dict(data, source=str(path))
        except ValueError as e:
            msg, head = str(e), f"{path}: "
            raise ModelFileError(path, msg[len(head):] if msg.startswith(head) else msg) from None


@dataclass(frozen=True, eq=False)
class FallTrack:
    """Per-frame output of `FallDetector.run`.

    state : (T,) int8, 0 / 1 / 2; armed : (T,) bool; head_height, torso_height :
    (T,) m above the estimated floor (torso = trunk centre); vertical_speed :
    (T,) m/s of the trunk (+ up); axis_deg : (T,) body axis angle from up;
    speed : (T,) trunk speed (m/s); floor : (T,) floor level along the estimated up (sensor frame);
    head_vertical_speed : (T,) m/s of the head (+ up); back_lean_deg : (T,) lean of the body axis in
    the sagittal plane (deg, + backward, - forward), None when not recorded.
    """

    state: np.ndarray
    armed: np.ndarray
    head_height: np.ndarray
    torso_height: np.ndarray
    vertical_speed: np.ndarray
    axis_deg: np.ndarray
    speed: np.ndarray
    floor: np.ndarray
    fps: float
    head_vertical_speed: np.ndarray
    back_lean_deg: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.state)

    def alarms(self, merge_s: float = 5.0) -> np.ndarray:
        """Frames of confirmed-alarm onsets (state entering 2), merged within ``merge_s``."""
        return alarm_onsets(self.state == CONFIRMED, self.fps, merge_s)

    @property
    def armed_share(self) -> float:
        return float(self.armed.mean()) if len(self.armed) else 0.0


def alarm_onsets(alarm: np.ndarray, fps: float, merge_s: float = 5.0) -> np.ndarray:
    """Frames where ``alarm`` (T,) bool switches on; an onset within ``merge_s`` of the previous alarm frame is merged."""
    a = np.asarray(alarm, dtype=bool)
    on = np.flatnonzero(a & ~np.r_[False, a[:-1]])
    out = []
    last_on_frame = None                    # last frame the alarm was on, up to the current onset
    ends = np.flatnonzero(a & ~np.r_[a[1:], False])
    for f in on:
        if last_on_frame is None or (f - last_on_frame) / fps > merge_s:
            out.append(int(f))
        e = ends[np.searchsorted(ends, f)]
        last_on_frame = int(e)
    return np.array(out, dtype=np.int64)


class FallDetector:
    """Per-frame fall detector (see the module docstring).

    Parameters
    ----------
    params : FallParams, mapping, path to a JSON file, or None (the fitted defaults)
    """

    def __init__(self, params: FallParams | Mapping[str, Any] | str | os.PathLike | None = None) -> None:
        if params is None:
            params = FallParams()
        elif isinstance(params, (str, os.PathLike)):
            params = FallParams.load(params)
        elif isinstance(params, Mapping):
            params = FallParams.from_dict(params)
        elif not isinstance(params, FallParams):
            raise TypeError(f"FallDetector: params must be FallParams, a mapping, a path or None, "
                            f"got {type(params).__name__}")
        self.params = params
        self._P = params.to_array()
        self._S = _k.new_state()
        self._sig = np.zeros((1, _k.N_SIGNALS))
        self.state = NOTHING

    def reset(self) -> None:
        """Forget the stream (floor, up direction, alarms)."""
        _k.reset_state(self._S)
        self._sig[:] = 0.0
        self.state = NOTHING

    @property
    def armed(self) -> bool:
        """True when the last frame was processed with a floor estimate (the detector could fire)."""
        return bool(self._S[_k.ARMED] == 1.0)

    @property
    def signals(self) -> dict[str, float]:
        """The last frame's signals (heights, speeds, axis angle, floor, backward lean)."""
        s = self._sig[0]
        return {"head_height": float(s[_k.SIG_HEAD]), "torso_height": float(s[_k.SIG_TORSO]),
                "vertical_speed": float(s[_k.SIG_VSPEED]), "axis_deg": float(s[_k.SIG_AXIS]),
                "speed": float(s[_k.SIG_SPEED]), "floor": float(s[_k.SIG_FLOOR]),
                "head_vertical_speed": float(s[_k.SIG_HVSPEED]), "back_lean_deg": float(s[_k.SIG_BACK])}

    @property
    def signal_row(self) -> np.ndarray:
        """A copy of the last frame's signals (`N_SIGNALS`,), in `estimate_signals`'s column order."""
        return self._sig[0].copy()

    def push(self, frame: np.ndarray, confidence: np.ndarray, t: float) -> int:
        """One frame: (15, 3) positions (m), (15,) confidence, time ``t`` (s, non-decreasing) -> 0 / 1 / 2."""
        frame = np.asarray(frame, dtype=np.float64)
        conf = np.asarray(confidence, dtype=np.float64)
        if frame.shape != (N_JOINTS, 3):
            raise ValueError(f"FallDetector.push: frame must have shape ({N_JOINTS}, 3), got {frame.shape}")
        if conf.shape != (N_JOINTS,):
            raise ValueError(f"FallDetector.push: confidence must have shape ({N_JOINTS},), got {conf.shape}")
        r = _k.step(self._S, self._P, np.ascontiguousarray(frame[None]), np.ascontiguousarray(conf[None]), 0,
                    float(t), self._sig)
        if r == _k.BAD_INPUT:
            raise ValueError(_bad_input(self._S, frame, conf, t, "FallDetector.push"))
        self.state = int(r)
        return self.state

    def run(self, positions: np.ndarray | Sequence, confidence: np.ndarray | None = None,
            fps: float | None = None) -> FallTrack:
        """The detector over a whole stream from a reset state (equal to ``push`` at ``t = i / fps``).

        ``positions`` (T, 15, 3) with ``confidence`` (T, 15) and ``fps``, or a
        `Sequence`. The detector is left in the state after the last frame.
        """
        if isinstance(positions, Sequence):
            seq = positions
            positions, confidence = seq.positions, seq.confidence
            fps = seq.fps if fps is None else fps
        if confidence is None or fps is None:
            raise TypeError("FallDetector.run: needs positions, confidence and fps (or a Sequence)")
        pos, conf, fps = _checked_stream(positions, confidence, fps, "FallDetector.run")
        self.reset()
        state, armed, sig, bad = _run_stream(self._S, self._P, pos, conf, fps)
        if bad >= 0:
            raise ValueError(_bad_input(self._S, pos[bad], conf[bad], bad / fps, f"FallDetector.run: frame {bad}"))
        if len(pos):
            self._sig[0] = sig[-1]
            self.state = int(state[-1])
        return FallTrack(state, armed, sig[:, _k.SIG_HEAD], sig[:, _k.SIG_TORSO], sig[:, _k.SIG_VSPEED],
                         sig[:, _k.SIG_AXIS], sig[:, _k.SIG_SPEED], sig[:, _k.SIG_FLOOR], fps,
                         sig[:, _k.SIG_HVSPEED], sig[:, _k.SIG_BACK])


def _checked_stream(positions, confidence, fps, where: str) -> tuple[np.ndarray, np.ndarray, float]:
    """A whole stream's arrays as the kernel takes them, or ValueError naming ``where`` and the field."""
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    conf = np.ascontiguousarray(confidence, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"{where}: positions must have shape (T, {N_JOINTS}, 3), got {pos.shape}")
    if conf.shape != pos.shape[:2]:
        raise ValueError(f"{where}: confidence must have shape {pos.shape[:2]}, got {conf.shape}")
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{where}: fps must be positive, got {fps!r}")
    return pos, conf, fps


def _run_stream(S: np.ndarray, P: np.ndarray, pos: np.ndarray, conf: np.ndarray, fps: float):
    """The kernel over a checked stream from state ``S``: (state, armed, signals, first bad frame or -1)."""
    T = pos.shape[0]
    state = np.zeros(T, np.int8)
    armed = np.zeros(T, np.bool_)
    sig = np.zeros((T, _k.N_SIGNALS))
    bad = _k.run(S, P, pos, conf, fps, state, armed, sig)
    return state, armed, sig, bad


def _bad_input(S: np.ndarray, frame, conf, t, where: str) -> str:
    """Why the kernel refused a frame (it stops at the first one it cannot use)."""
    if not np.isfinite(frame).all():
        return f"{where}: positions are not finite"
    if not ((conf >= 0) & (conf <= 1)).all():
        return f"{where}: confidence must lie in [0, 1]"
    if not math.isfinite(float(t)):
        return f"{where}: time must be finite, got {t!r}"
    return f"{where}: time went backwards ({float(t):g} s after {S[_k.TPREV]:g} s)"


#: Columns of `estimate_signals`'s signal array (head and trunk height, vertical speeds, body axis, ...).
N_SIGNALS = _k.N_SIGNALS


def _param_vector(params: FallParams | np.ndarray) -> np.ndarray:
    if isinstance(params, FallParams):
        return params.to_array()
    P = np.ascontiguousarray(params, dtype=np.float64)
    if P.shape != (_k.N_PARAMS,) or not np.isfinite(P).all():
        raise ValueError(f"fall parameters: expected a FallParams or {_k.N_PARAMS} finite numbers "
                         f"(FallParams.to_array()), got shape {P.shape}")
    return P


def estimate_signals(params: FallParams | np.ndarray, positions: np.ndarray, confidence: np.ndarray,
                     fps: float) -> tuple[np.ndarray, np.ndarray]:
    """The detector's estimation over a whole stream, from a reset state: the per-frame signals
    (T, `N_SIGNALS`) and armed flags (T,) that its decision reads. With `decide_states` this is
    `FallDetector.run` in two halves, so that a fit of the decision thresholds replays cached
    signals (`harsim.studies.fall_fit`). Input is checked as `FallDetector.run` checks it."""
    P = _param_vector(params)
    pos, conf, fps = _checked_stream(positions, confidence, fps, "estimate_signals")
    S = _k.new_state()
    _, armed, sig, bad = _run_stream(S, P, pos, conf, fps)
    if bad >= 0:
        raise ValueError(_bad_input(S, pos[bad], conf[bad], bad / fps, f"estimate_signals: frame {bad}"))
    return sig, armed


def decide_states(params: FallParams | np.ndarray, signals: np.ndarray, armed: np.ndarray, fps: float) -> np.ndarray:
    """The detector's per-frame state (0 nothing, 1 suspected, 2 confirmed) from the signals and armed
    flags of `estimate_signals`, from a reset state (identical to `FallDetector.run`'s states when
    the signals were estimated with the same estimation parameters)."""
    P = _param_vector(params)
    sig = np.ascontiguousarray(signals, dtype=np.float64)
    arm = np.ascontiguousarray(armed, dtype=np.bool_)
    if sig.ndim != 2 or sig.shape[1] != _k.N_SIGNALS or arm.shape != sig.shape[:1]:
        raise ValueError(f"decide_states: signals (T, {_k.N_SIGNALS}) and armed flags (T,) expected, "
                         f"got {sig.shape} and {arm.shape}")
    state = np.zeros(len(arm), np.int8)
    _k.decide_run(_k.new_state(), P, sig, arm, float(fps), state)
    return state


class RealDataCheck(NamedTuple):
    """`real_data_check`'s answer: confirmed alarms (onsets merged within 5 s), minutes streamed, armed share."""

    alarms: int
    minutes: float
    armed_share: float


def real_data_rows(root: str | os.PathLike, params: FallParams | Mapping[str, Any] | None = None, *,
                   merge_s: float = 5.0) -> list[dict[str, Any]]:
    """Stream every recording of a CAD-60 folder through the detector (from a reset each).

    One dict per recording: ``subject``, ``id``, ``activity``, ``frames``, ``fps``, ``alarms``
    (confirmed-alarm onsets merged within ``merge_s``), ``armed`` (frames armed).
    """
    det = FallDetector(params)
    rows = []
    for seq in cad60.read_dataset(root):
        tr = det.run(seq)
        rows.append({"subject": seq.meta.get("subject"), "id": seq.meta.get("id"), "activity": seq.activity,
                     "frames": len(tr), "fps": seq.fps, "alarms": int(len(tr.alarms(merge_s))),
                     "armed": int(tr.armed.sum())})
    return rows


def real_data_check(root: str | os.PathLike, params: FallParams | Mapping[str, Any] | None = None, *,
                    merge_s: float = 5.0) -> RealDataCheck:
    """(alarms, minutes, armed_share) of the detector on the real CAD-60 recordings (`real_data_rows`).

    CAD-60 holds no fall: every confirmed alarm on it is a false alarm.
    """
    rows = real_data_rows(root, params, merge_s=merge_s)
    frames = sum(r["frames"] for r in rows)
    return RealDataCheck(sum(r["alarms"] for r in rows), sum(r["frames"] / r["fps"] for r in rows) / 60.0,
                         sum(r["armed"] for r in rows) / frames if frames else 0.0)
