"""`RecognizerObservation`: the agent sees what the online recognizer says, not the joints.
`DecisionPoints`: one step of `harsim/AssistiveRobot-v1` per recognizer answer (see its docstring).

Each frame of a `harsim.envs.env.ActivityStreamEnv` goes to a
`recognizer.online.StreamingRecognizer`; the observation is
``Box((n_classes + 2,), float32)``:

* ``[0, n_classes)``: the class shares of the recognizer's latest answer
  (one per key-pose window; zeros before the first), columns as ``classes``;
* ``n_classes``: 1.0 when that answer is "unknown" (largest share below the
  model's threshold) or there is none yet, else 0.0;
* ``n_classes + 1``: seconds since the last key pose, clipped to
  ``[0, max_time_s]`` (``max_time_s`` before the first key pose): a long
  time means the person holds still, or the stream is stuck.

info gains ``event``, the latest answer as a plain dict (``activity``,
``shares``, ``first``, ``last``, ``t_first``, ``t_last``; activity "none",
zero shares and -1 before the first), ``recognized`` (its activity) and
``new_event`` (a window closed at this frame). The `recognizer.online.Event`
itself is `RecognizerObservation.latest_event`.

The recognizer only looks at past frames, and the stream does not depend on
the agent's actions, so with ``precompute=True`` (the default) the wrapper
runs it over the whole stream at reset (causally, frame by frame, exactly
the per-step computation) and caches the result per stream and model; a step
is then an index. ``precompute=False`` pushes each frame as it comes.

The model: an `ActivityModel`, a path to a saved one, or None for
`harsim.envs.keypose_model.default_model` (trained once from the built-in
clips and cached under ``harsim.paths.cache_dir("models")``).
"""

from __future__ import annotations

import collections
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from recognizer.online import StreamingRecognizer
from recognizer.skeleton import UNKNOWN

from harsim.envs.actions import WAIT
from harsim.envs.keypose_model import resolve_model

__all__ = ["RecognizerObservation", "DecisionPoints"]

# Recognizer outputs per (stream, model, clip): each is ~ (T, n_classes + 2) float32 plus the events.
_TRACKS: collections.OrderedDict[tuple[str, str, float], "_Track"] = collections.OrderedDict()
_TRACKS_MAX = 16


class _Track:
    """The recognizer's view of every frame of one stream: observations and the latest events."""

    __slots__ = ("obs", "latest", "new")

    def __init__(self, obs: np.ndarray, latest: list, new: np.ndarray) -> None:
        self.obs, self.latest, self.new = obs, latest, new


class RecognizerObservation(gym.Wrapper):
    """Observe an `ActivityStreamEnv` through the online recognizer (see the module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        An `ActivityStreamEnv` (possibly wrapped): ``env.unwrapped`` provides
        ``joints``, ``confidence``, ``frame``, ``fps``, ``stream_key`` and ``set_overlay``.
    model : ActivityModel, path or None
        An Approach II model (None = `default_model`).
    precompute : bool, default=True
        Run the recognizer over the whole stream at reset (cached) instead of per step.
    max_time_s : float, default=10
        Clip of the time since the last key pose.
    """

    def __init__(self, env: gym.Env, model=None, *, precompute: bool = True, max_time_s: float = 10.0) -> None:
        super().__init__(env)
        if not (math.isfinite(max_time_s) and max_time_s > 0):
            raise ValueError(f"max_time_s must be > 0, got {max_time_s!r}")
        self.model, self._model_key = resolve_model(model)
        self.recognizer = StreamingRecognizer(self.model)    # 30 Hz; re-made at reset for another rate
        self.classes = np.asarray(self.recognizer.classes)
        self.n_classes = len(self.classes)
        self.precompute = bool(precompute)
        self.max_time_s = float(max_time_s)
        high = np.ones(self.n_classes + 2, dtype=np.float32)
        high[-1] = self.max_time_s
        self.observation_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
        self._track: _Track | None = None
        self._latest = None
        self._new = False

    # ----------------------------------------------------------------- recognizer
    def _encode(self, event, since: float) -> np.ndarray:
        out = np.zeros(self.n_classes + 2, dtype=np.float32)
        if event is not None:
            out[:self.n_classes] = event.shares
        out[self.n_classes] = 1.0 if event is None or event.activity == UNKNOWN else 0.0
        out[-1] = self.max_time_s if not math.isfinite(since) else min(max(since, 0.0), self.max_time_s)
        return out

    def _push(self, t: int) -> np.ndarray:
        base = self.env.unwrapped
        ts = t / base.fps
        ev = self.recognizer.push(base.joints[t], base.confidence[t], ts)
        self._new = ev is not None
        self._latest = self.recognizer.latest
        return self._encode(self._latest, self.recognizer.time_since_key_pose(ts))

    def _compute_track(self) -> _Track:
        base = self.env.unwrapped
        key = (base.stream_key, self._model_key, self.max_time_s)
        track = _TRACKS.get(key)
        if track is not None:
            _TRACKS.move_to_end(key)
            return track
        self.recognizer.reset()
        T = base.joints.shape[0]
        obs = np.empty((T, self.n_classes + 2), dtype=np.float32)
        latest, new = [None] * T, np.zeros(T, dtype=bool)
        for t in range(T):
            obs[t] = self._push(t)
            latest[t], new[t] = self._latest, self._new
        obs.setflags(write=False)
        track = _Track(obs, latest, new)
        _TRACKS[key] = track
        while len(_TRACKS) > _TRACKS_MAX:
            _TRACKS.popitem(last=False)
        return track

    def _observe(self, t: int) -> np.ndarray:
        if self._track is not None:
            self._latest, self._new = self._track.latest[t], bool(self._track.new[t])
            return self._track.obs[t].copy()
        return self._push(t)

    def _annotate(self, info: dict[str, Any]) -> dict[str, Any]:
        ev = self._latest
        if ev is None:
            info["event"] = {"activity": "none", "shares": np.zeros(self.n_classes), "first": -1, "last": -1,
                             "t_first": -1.0, "t_last": -1.0}
        else:
            info["event"] = {"activity": str(ev.activity), "shares": np.array(ev.shares, dtype=np.float64),
                             "first": int(ev.first), "last": int(ev.last), "t_first": float(ev.t_first),
                             "t_last": float(ev.t_last)}
        info["recognized"] = info["event"]["activity"]
        info["new_event"] = self._new
        return info

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        if base.fps != self.recognizer.fps:                  # velocities and energies are per second

            self.recognizer = StreamingRecognizer(self.model, fps=base.fps)
        if self.precompute:
            self._track = self._compute_track()
        else:
            self._track = None
            self.recognizer.reset()
        obs = self._observe(base.frame)
        return obs, self._annotate(info)

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        obs = self._observe(self.env.unwrapped.frame)
        return obs, reward, terminated, truncated, self._annotate(info)

    @property
    def latest_event(self):
        """The recognizer's latest `recognizer.online.Event` at the current frame (None before the first)."""
        return self._latest

    def render(self):
        ev = self._latest
        text = "recognised: none yet" if ev is None else \
            f"recognised: {ev.activity} ({float(np.max(ev.shares)):.2f})"
        self.env.unwrapped.set_overlay([text])
        return self.env.render()


class DecisionPoints(gym.Wrapper):
    """One step = one recognizer answer: the agent acts only at decision points.

    Wraps `harsim.envs.env.AssistiveRobotV1Env` (or anything whose info carries
    ``new_event`` and ``fall_state``). A decision point is a frame where the
    recognizer's answer changes (``info["new_event"]``) or the fall detector's
    state changes (``info["fall_state"]``), and the first frame of an episode.
    ``step(action)`` applies ``action`` to the current decision frame, then
    plays ``wait`` on every frame until the next decision point (or the end of
    the episode), and returns that frame's observation with the **sum** of the
    rewards of all the frames it played. Observation and action spaces are the
    wrapped env's.

    info gains ``frames``: the 30 Hz frames this step played (>= 1), and
    ``frames_total`` since reset. Training budgets count frames, not steps
    (`harsim.agents.sb3` stops on ``frames``), so a budget means the same whatever
    the wrapper. ``max_wait_s`` (optional) adds a decision point every that
    many seconds without one, so a long silence of the recognizer still
    lets the agent act.
    """

    def __init__(self, env: gym.Env, *, max_wait_s: float | None = None) -> None:
        super().__init__(env)
        if max_wait_s is not None and not (math.isfinite(max_wait_s) and max_wait_s > 0):
            raise ValueError(f"max_wait_s must be > 0 or None, got {max_wait_s!r}")
        self.max_wait_s = None if max_wait_s is None else float(max_wait_s)
        self._fall = 0
        self._frames_total = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._fall = int(info.get("fall_state", 0))
        self._frames_total = 0
        info["frames"], info["frames_total"] = 0, 0
        return obs, info

    def step(self, action):
        total, frames, a = 0.0, 0, action
        fps = float(getattr(self.env.unwrapped, "fps", 30.0))
        limit = math.inf if self.max_wait_s is None else self.max_wait_s * fps
        while True:
            obs, reward, terminated, truncated, info = self.env.step(a)
            total += float(reward)
            frames += 1
            a = WAIT
            fall = int(info.get("fall_state", 0))
            point = bool(info.get("new_event", False)) or fall != self._fall or frames >= limit
            self._fall = fall
            if point or terminated or truncated:
                break
        self._frames_total += frames
        info["frames"], info["frames_total"] = frames, self._frames_total
        return obs, total, terminated, truncated, info
