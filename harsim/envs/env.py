"""Gymnasium environments: an assistive robot watches a simulated person through a Kinect v1.

`ActivityStreamEnv` (``harsim/ActivityStream-v0``) plays a `harsim.envs.scenario`
stream one sensor frame per step at 30 Hz; the agent answers each frame with a
response of the robot. `AssistiveRobotEnv` (``harsim/AssistiveRobot-v0``) is
the same stream behind `harsim.envs.wrappers.RecognizerObservation`: the agent sees
the online recognizer's answer instead of the joints. `AssistiveRobotV1Env`
(``harsim/AssistiveRobot-v1``) is the env to learn on: a flat observation with
the recognizer's current shares, a new-answer flag, the time since it, the fall
detector's output and the agent's last non-wait action and the time since it
(`V1Layout`); `harsim.envs.wrappers.DecisionPoints` makes one of its steps one
recognizer answer. Register them with `harsim.envs.registry.register_envs`.

Observation (ActivityStream)
    ``Dict(joints=Box(-10, 10, (15, 3), float32), confidence=Box(0, 1, (15,), float32))``:
    the noisy Kinect joints (metres, OpenNI sensor frame) and their
    confidences (1 tracked, 0.5 inferred, 0 not tracked) of the current frame.
Action
    ``Discrete(5)`` over `ACTIONS` = (wait, greet, follow, assist, alert).
Reward (`Rewards`, per step, for the response to the frame just observed)
    The right response for each activity is `RESPONSES` (default ``wait``).

    =====================  ============  ==================================================
    true activity          response      reward
    =====================  ============  ==================================================
    waving with arm        greet         +1 the first time in the segment, then 0
    follow me              follow        +1 the first time in the segment, then 0
    sitting down,          assist        +1 the first time in the segment, then 0
    standing up,
    opening pill container
    falling                alert         exp(-delay / 2 s) the first time, then 0; delay =
                                         seconds since the fall onset (0 before it)
    any                    alert, but    -1 per step (false alarm)
                           no fall
    any                    another       -0.1 per step (a wrong greet / follow / assist)
                           non-wait
    any                    wait          0
    fall unanswered 5 s    (ends)        -1 and ``terminated``
    =====================  ============  ==================================================

    Why these assists: sitting down and standing up are the transfers where
    older people fall most (a robot offers an arm or steadies the chair), and
    opening a pill container is the daily task where grip and dexterity fail
    (the robot opens it or hands the pills); drinking water, cooking or
    brushing teeth need no help, and a robot that hovers is a nuisance, so
    their response is wait. The right response pays once per segment (the
    robot answers a wave once; repeating it is neither rewarded nor punished),
    so the return counts the needs met, not the steps spent answering.
Episode end
    ``truncated`` at the last frame of the scenario; ``terminated`` when a
    fall has gone unanswered for more than ``Rewards.fall_timeout_s`` (5 s)
    after its onset (the onset of the physics fall, a few tenths of a second
    into the ``falling`` segment).
info
    ``activity`` (true label of the observed frame), ``segment`` (index),
    ``response`` (the right response, by name), ``frame``, ``time_s``,
    ``fall_onset_s`` (of the scenario's fall, -1.0 without one),
    ``fall_answered`` (an alert was given during the current fall).
reset options
    ``scenario``: a `harsim.envs.scenario.Scenario` (of at least 2 frames) or a
    seed int >= 0 (`draw_scenario`); ``noise``: factor on the recipe's sensor
    noise, a finite number in [0, `MAX_NOISE`] (0 = exact joints);
    ``duration_s``: length of a drawn scenario, a finite number of seconds
    giving at least `MIN_FRAMES` frames at 30 Hz (0.05 s: one step needs two
    frames) and at most `MAX_DURATION_S` (1 h). Without ``scenario`` one is
    drawn from ``self.np_random`` (from ``range(n_scenarios)`` when
    ``n_scenarios`` is set, so that the scenario cache makes resets cheap).
    Any other name, a bool, a string, NaN / inf or a value out of range is
    refused at reset (ValueError naming the option); the constructor's
    ``duration_s`` and ``noise`` follow the same rules.
Actions
    An integer in ``0..4`` (`ACTIONS`): a Python int, a numpy integer scalar
    or a 0-d integer array (what SB3 and Gymnasium's vector envs pass). Bools
    (``Discrete.contains(True)`` is true in Gymnasium), floats (also 2.0),
    strings, other arrays and out-of-range values are refused (ValueError
    naming the action): see `check_action`.
Rendering
    ``render_mode="rgb_array"``: the humanoid drawn by MuJoCo from the Kinect's
    pose (`harsim.envs.render.Renderer`, with the scenario's furniture where its plan
    puts it), the noisy skeleton over it, and the true activity (plus the
    recognised one for AssistiveRobot) written on the frame. The OpenGL
    context is created on the first render (``MUJOCO_GL=egl`` headless).

Vector forms
    ``gymnasium.make_vec(id, n)`` gives the native batched `harsim.envs.vector_env`
    env (the ids' ``vector_entry_point``; ``autoreset_mode=`` NEXT_STEP, the
    default, SAME_STEP or DISABLED). ``vectorization_mode="sync" | "async"``
    work as well; "async" with the default fork context too, since importing
    harsim or recognizer selects numba's fork-safe threading layer (see
    `harsim`). Rendering in forked workers after the parent rendered hangs in
    EGL: pass ``vector_kwargs={"context": "spawn"}`` for that.

A simulated 60 s scenario takes about 0.3-0.6 s (physics falls included);
`harsim.envs.simulation.ScenarioCache` keeps the last ones, so a repeated scenario
resets in microseconds and a step costs a few microseconds.
"""

from __future__ import annotations

import collections
import json
import math
from collections.abc import Mapping, Sequence as SequenceABC
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from recognizer.skeleton import N_JOINTS
from recognizer.stream import StreamRecognizer, code_name

from harsim.envs._reward_kernels import episode_return
from harsim.envs.actions import (ACTIONS, ALERT, ASSIST, FOLLOW, GREET, RESPONSE_ACTIONS, RESPONSES, WAIT,  # noqa: F401
                                 check_action, response_for)
from harsim.world.body import BodyShape
from harsim.motion.physics import place_furniture
from harsim.envs.scenario import FALLING, Scenario, Transitions, draw_scenario
from harsim.envs.simulation import ScenarioCache, SimulatedScenario, resolve_recipe, scenario_cache_dir
from harsim.envs.seeds import SPLITS

__all__ = ["ActivityStreamEnv", "AssistiveRobotEnv", "AssistiveRobotV1Env", "V1Layout", "ObservationView", "ACTIONS", "RESPONSES",
           "RESPONSE_ACTIONS", "Rewards", "response_for", "default_fall_detector", "check_action",
           "check_reset_options", "MIN_FRAMES", "MAX_DURATION_S", "MAX_NOISE"]

JOINT_LIMIT_M = 10.0
SCENARIO_FPS = 30.0       # the rate draw_scenario plans at (the env's default)
MIN_FRAMES = 2            # a step moves from one frame to the next: an episode needs two
MAX_DURATION_S = 3600.0   # one drawn scenario: 108,000 frames, ~0.1 GB simulated
MAX_NOISE = 100.0         # factor on the recipe's sensor noise


def _real(name: str, value) -> float:
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def check_noise(value, name: str = "options['noise']") -> float:
    """The noise factor as a float in [0, MAX_NOISE]; ValueError naming ``name`` otherwise."""
    v = _real(name, value)
    if not 0.0 <= v <= MAX_NOISE:
        raise ValueError(f"{name} must be in [0, {MAX_NOISE:g}] (a factor on the recipe's sensor noise), "
                         f"got {value!r}")
    return v


def check_duration(value, name: str = "options['duration_s']") -> float:
    """A scenario length in seconds giving MIN_FRAMES..MAX_DURATION_S; ValueError naming ``name`` otherwise."""
    v = _real(name, value)
    lo = (MIN_FRAMES - 0.5) / SCENARIO_FPS
    if round(v * SCENARIO_FPS) < MIN_FRAMES or v > MAX_DURATION_S:
        raise ValueError(f"{name} must give at least {MIN_FRAMES} frames at {SCENARIO_FPS:g} Hz (>= {lo:.3f} s; "
                         f"an episode steps from frame to frame) and be at most {MAX_DURATION_S:g} s, "
                         f"got {value!r}")
    return v


def check_reset_options(options: Mapping[str, Any] | None, known=frozenset({"scenario", "noise", "duration_s"})
                        ) -> dict[str, Any]:
    """Reset options checked (names and values); returns a new dict with ``noise`` / ``duration_s`` as floats.

    ValueError (one line, naming the option) for an unknown name or a bad
    value; ``scenario`` must be a `Scenario` of at least MIN_FRAMES frames or
    a seed int >= 0.
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ValueError(f"reset: options must be a dict, got {type(options).__name__}")
    opts = dict(options)
    unknown = sorted(map(repr, set(opts) - set(known)))
    if unknown:
        raise ValueError(f"reset: unknown options {', '.join(unknown)}; known: {sorted(known)}")
    if "noise" in opts:
        opts["noise"] = check_noise(opts["noise"])
    if "duration_s" in opts:
        opts["duration_s"] = check_duration(opts["duration_s"])
    if "scenario" in opts and opts["scenario"] is not None:
        sc = opts["scenario"]
        if isinstance(sc, Scenario):
            if sc.n_frames < MIN_FRAMES:
                raise ValueError(f"options['scenario'] has {sc.n_frames} frame(s); an episode needs "
                                 f"at least {MIN_FRAMES}")
        elif isinstance(sc, (bool, np.bool_)) or not isinstance(sc, (int, np.integer)) or sc < 0:
            raise ValueError(f"options['scenario'] must be a Scenario or a seed int >= 0, got {sc!r}")
    return opts


@dataclass(frozen=True)
class Rewards:
    """The reward table's numbers (see the module docstring).

    correct : reward of the right greet / follow / assist, once per segment.
    alert : reward of an alert at the fall onset; it decays as exp(-delay / alert_tau_s).
    false_alarm : an alert when nobody falls (per step).
    wrong : any other non-wait response that is not the right one (per step).
    missed_fall : added when the episode terminates on an unanswered fall.
    fall_timeout_s : how long a fall may go unanswered.
    """

    correct: float = 1.0
    alert: float = 1.0
    alert_tau_s: float = 2.0
    false_alarm: float = -1.0
    wrong: float = -0.1
    missed_fall: float = -1.0
    fall_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not (self.alert_tau_s > 0 and self.fall_timeout_s > 0):
            raise ValueError("Rewards: alert_tau_s and fall_timeout_s must be > 0")

    def table(self) -> np.ndarray:
        """The numbers as the reward kernels read them (`harsim.envs._reward_kernels`: correct, alert,
        false alarm, wrong, missed fall)."""
        return np.array([self.correct, self.alert, self.false_alarm, self.wrong, self.missed_fall], np.float64)


_RESET_OPTIONS = frozenset({"scenario", "noise", "duration_s"})


class RewardArrays(NamedTuple):
    """One episode's reward inputs (`ActivityStreamEnv.reward_arrays`), the arrays of `harsim.envs._reward_kernels`."""

    resp: np.ndarray        # (T,) right response per frame (an `ACTIONS` index)
    seg: np.ndarray         # (T,) segment index per frame
    onset: np.ndarray       # (T,) fall onset frame of the frame's segment, -1 outside falls
    n_segments: int
    timeout: int            # frames a fall may go unanswered
    decay: float            # alert decay per frame of delay
    table: np.ndarray       # (correct, alert, false alarm, wrong, missed fall)


class ActivityStreamEnv(gym.Env):
    """One Kinect frame of a simulated scenario per step; the action is the robot's response.

    Parameters
    ----------
    render_mode : None or "rgb_array"
    recipe : Recipe, path or dict, optional
        Subjects, perturbations, camera and sensor (default datasets/daily-living.toml).
    duration_s : float, default=60
        Length of drawn scenarios (``options["duration_s"]`` overrides it per reset).
    noise : float, default=1.0
        Factor on the recipe's sensor noise (``options["noise"]`` per reset).
    activities : sequence of str, optional
        Activities drawn scenarios may contain (default: all built-in ones).
    transitions : harsim.envs.scenario.Transitions, optional
        Ordering knobs of `draw_scenario` (e.g. ``fall_probability``).
    n_scenarios : int, optional
        Draw scenario seeds from ``range(n_scenarios)`` instead of 63-bit ones:
        a fixed pool of scenarios, cheap to reset once cached.
    rewards : Rewards, optional
    cache : ScenarioCache, optional
        Default: one per environment (``cache_size`` scenarios in memory;
        with ``disk_cache=True`` also on disk under `harsim.envs.simulation.scenario_cache_dir`).
    render_width, render_height : int, default 640 x 480
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, *, recipe=None, duration_s: float = 60.0,
                 noise: float = 1.0, activities: SequenceABC[str] | None = None,
                 transitions: Transitions | None = None, n_scenarios: int | None = None,
                 rewards: Rewards | None = None, cache: ScenarioCache | None = None, cache_size: int = 8,
                 disk_cache: bool = False, render_width: int = 640, render_height: int = 480) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if n_scenarios is not None and (isinstance(n_scenarios, bool) or int(n_scenarios) < 1):
            raise ValueError(f"n_scenarios must be a positive int or None, got {n_scenarios!r}")
        self.render_mode = render_mode
        self.recipe = recipe
        self.duration_s = check_duration(duration_s, "duration_s")
        self.noise = check_noise(noise, "noise")
        self.activities = None if activities is None else tuple(activities)
        self.transitions = transitions
        self.n_scenarios = None if n_scenarios is None else int(n_scenarios)
        self.rewards = Rewards() if rewards is None else rewards
        self.cache = cache if cache is not None else ScenarioCache(
            maxsize=cache_size, directory=scenario_cache_dir() if disk_cache else None)
        self.render_size = (int(render_width), int(render_height))

        self.observation_space = spaces.Dict({
            "joints": spaces.Box(-JOINT_LIMIT_M, JOINT_LIMIT_M, (N_JOINTS, 3), dtype=np.float32),
            "confidence": spaces.Box(0.0, 1.0, (N_JOINTS,), dtype=np.float32),
        })
        self.action_space = spaces.Discrete(len(ACTIONS))

        self._drawn: dict[tuple, Scenario] = {}
        self._renderer = None
        self._overlay: list[str] = []
        self.scenario: Scenario | None = None
        self.simulated = None
        self.stream_key: str | None = None
        self._t = 0
        self._T = 0

    # ----------------------------------------------------------------- episode
    def resolve_scenario(self, choice, duration_s: float) -> Scenario:
        """The scenario of a reset option: a `Scenario` as it is, a seed (int >= 0) drawn (memoised), None a
        seed from the env's generator (below ``n_scenarios`` when set)."""
        if isinstance(choice, Scenario):
            return choice
        if choice is None:
            hi = 2 ** 63 if self.n_scenarios is None else self.n_scenarios
            choice = int(self.np_random.integers(0, hi))
        elif isinstance(choice, bool) or not isinstance(choice, (int, np.integer)) or choice < 0:
            raise ValueError(f"options['scenario'] must be a Scenario or a seed int >= 0, got {choice!r}")
        key = (int(choice), duration_s)
        sc = self._drawn.get(key)
        if sc is None:
            sc = draw_scenario(int(choice), duration_s=duration_s, activities=self.activities,
                               transitions=self.transitions)
            if len(self._drawn) > 256:
                self._drawn.clear()
            self._drawn[key] = sc
        return sc

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        options = check_reset_options(options, _RESET_OPTIONS)
        super().reset(seed=seed)
        noise = options.get("noise", self.noise)
        duration_s = options.get("duration_s", self.duration_s)
        scenario = self.resolve_scenario(options.get("scenario"), duration_s)
        sim = self.cache.get(scenario, self.recipe, noise=noise)
        self.load_scenario(scenario, sim, noise)
        return self._obs(0), self._info(0)

    def load_scenario(self, scenario: Scenario, sim, noise: float) -> None:
        """Make ``scenario`` with its simulation ``sim`` (at ``noise``) the current episode (what `reset` does
        after the simulation; the vector envs call it with pooled simulations)."""
        seq = sim.sequence
        if seq.n_frames != scenario.n_frames:
            raise ValueError(f"the sensor gives {seq.n_frames} frames for a {scenario.n_frames}-frame "
                             f"scenario: the sensor fps must equal the scenario's ({scenario.fps:g} Hz)")
        self.scenario, self.simulated = scenario, sim
        self.stream_key = f"{self.cache.key(scenario, resolve_recipe(self.recipe), noise)}"
        self.fps = float(scenario.fps)
        self.joints = np.clip(seq.positions, -JOINT_LIMIT_M, JOINT_LIMIT_M).astype(np.float32)
        self.confidence = seq.confidence.astype(np.float32)
        self.joints.setflags(write=False)
        self.confidence.setflags(write=False)
        segments = seq.meta["segments"]
        seg = scenario.segment_index()
        self._labels = [str(v) for v in seq.labels]
        self._seg = seg.tolist()
        resp = {a: ACTIONS.index(response_for(a)) for a in set(self._labels)}    # a few activities, 1,800 frames
        self._resp = [resp[a] for a in self._labels]
        onset_of_seg = []
        for s in segments:
            f = s.get("fall_onset_frame")
            onset_of_seg.append(int(f) if f is not None else (s["start"] if s["activity"] == FALLING else -1))
        self._onset = [onset_of_seg[k] for k in self._seg]          # fall onset of the frame's segment
        first = seq.meta.get("fall_onset_frame")
        self._fall_onset_s = float(first) / self.fps if first is not None else -1.0
        self._answered = [False] * len(segments)
        self._timeout = int(math.ceil(self.rewards.fall_timeout_s * self.fps))
        self._decay = 1.0 / (self.rewards.alert_tau_s * self.fps)     # per frame of delay
        self._T = scenario.n_frames
        self._t = 0
        self._overlay = []

    @property
    def frame(self) -> int:
        """Index of the frame the last observation showed."""
        return self._t

    @property
    def sequence(self):
        """The Kinect `Sequence` of the current episode."""
        return None if self.simulated is None else self.simulated.sequence

    def _obs(self, t: int) -> dict[str, np.ndarray]:
        return {"joints": self.joints[t].copy(), "confidence": self.confidence[t].copy()}

    def _info(self, t: int) -> dict[str, Any]:
        seg = self._seg[t]
        return {"activity": self._labels[t], "segment": seg, "response": ACTIONS[self._resp[t]], "frame": t,
                "time_s": t / self.fps, "fall_onset_s": self._fall_onset_s, "fall_answered": self._answered[seg]
                and self._resp[t] == ALERT}

    def step(self, action):
        if self.scenario is None:
            raise RuntimeError("step() before reset()")
        a = check_action(action)
        t = self._t
        if t >= self._T - 1:
            raise RuntimeError("step() after the end of the episode: call reset()")
        right = self._resp[t]
        seg = self._seg[t]
        r = self.rewards
        reward = 0.0
        if a == ALERT:
            if right == ALERT:
                if not self._answered[seg]:
                    self._answered[seg] = True
                    reward = r.alert * math.exp(-max(0, t - self._onset[t]) * self._decay)
            else:
                reward = r.false_alarm
        elif a != WAIT:
            if a == right:
                if not self._answered[seg]:
                    self._answered[seg] = True
                    reward = r.correct
            else:
                reward = r.wrong
        t += 1
        self._t = t
        terminated = False
        onset = self._onset[t]
        if onset >= 0 and t - onset > self._timeout and not self._answered[self._seg[t]]:
            terminated = True
            reward += r.missed_fall
        truncated = not terminated and t >= self._T - 1
        return self._obs(t), reward, terminated, truncated, self._info(t)

    def reward_arrays(self) -> RewardArrays:
        """The loaded episode's per-frame truth that the reward reads (right response, segment, fall onset)."""
        if self.scenario is None:
            raise RuntimeError("reward_arrays() before reset()")
        return RewardArrays(np.asarray(self._resp, np.int64), np.asarray(self._seg, np.int64),
                            np.asarray(self._onset, np.int64), len(self._answered), int(self._timeout),
                            float(self._decay), self.rewards.table())

    def replay(self, actions) -> tuple[float, int]:
        """(return, frames stepped) that `step` would pay for ``actions[t]`` at frames 0, 1, ... of the
        loaded episode from its start, up to its termination or truncation (one numba call; the
        env's own state is left as it is)."""
        ra = self.reward_arrays()
        a = np.asarray(actions)
        if a.shape != (self._T,) or a.dtype.kind not in "iu" or not (0 <= a.min() and a.max() < len(ACTIONS)):
            raise ValueError(f"replay: actions must be {self._T} integers in 0..{len(ACTIONS) - 1} (one per frame), "
                             f"got shape {a.shape} of {a.dtype}")
        total, n = episode_return(a.astype(np.int64), ra.resp, ra.seg, ra.onset, ra.n_segments, ra.timeout,
                                  ra.table, ra.decay)
        return float(total), int(n)

    # ----------------------------------------------------------------- rendering
    def set_overlay(self, lines: SequenceABC[str]) -> None:
        """Extra text lines written on rendered frames (e.g. the recognised activity)."""
        self._overlay = [str(s) for s in lines]

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self.scenario is None:
            raise RuntimeError("render() before reset()")
        return self._render_frame(self._t)

    def _render_frame(self, t: int) -> np.ndarray:
        from harsim.envs.render import Renderer, text_box, draw_skeleton  # heavy: cv2, only for render_mode='rgb_array'

        shape = BodyShape(**self.simulated.sequence.meta["body_shape"])
        if self._renderer is None or self._renderer.shape != shape:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = Renderer(shape, *self.render_size, furniture=True)
            self._placed = None
        r = self._renderer
        layout = self.scenario.layout
        if getattr(self, "_placed", None) != layout:    # the scenario's furniture, where its plan puts it
            place_furniture(r.model, layout)
            self._placed = layout
        camera = self.simulated.camera
        rgb = r.render(self.simulated.qpos[t], camera)
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        pix = r.image_camera(camera).project(self.simulated.sequence.positions[t])
        draw_skeleton(bgr, pix, self.simulated.sequence.confidence[t])
        lines = [f"true: {self._labels[t]}", *self._overlay,
                 f"t = {t / self.fps:5.2f} s   frame {t}   segment {self._seg[t]}"]
        text_box(bgr, lines, (8, 8))                     # cv2.putText on a darkened box
        return np.ascontiguousarray(bgr[..., ::-1])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()



class AssistiveRobotEnv(gym.Env):
    """`ActivityStreamEnv` behind `harsim.envs.wrappers.RecognizerObservation`, as one environment.

    The observation is the online recognizer's view (``Box((n_classes + 2,), float32)``:
    the latest class shares, the unknown flag, the seconds since the last key
    pose); actions, rewards, episode ends and info are the stream's, info
    also carries the recognizer's latest answer. Parameters: ``model``
    (an `ActivityModel` or a path; default `harsim.envs.keypose_model.default_model`),
    ``precompute`` and ``max_time_s`` go to the wrapper, everything else to
    `ActivityStreamEnv`. Being an `Env` rather than a wrapper, its
    ``unwrapped`` is itself (so `gymnasium.utils.env_checker.check_env` checks
    the recognizer's observation space); the stream is ``self.stream``.
    """

    metadata = ActivityStreamEnv.metadata

    def __init__(self, render_mode: str | None = None, *, model=None, precompute: bool = True,
                 max_time_s: float = 10.0, **stream_kwargs) -> None:
        from harsim.envs.wrappers import RecognizerObservation  # heavy: sklearn, pandas (recognizer.model, harsim.datasets.generate)

        self._env = RecognizerObservation(ActivityStreamEnv(render_mode=render_mode, **stream_kwargs),
                                          model, precompute=precompute, max_time_s=max_time_s)
        self.render_mode = render_mode
        self.observation_space = self._env.observation_space
        self.action_space = self._env.action_space

    @property
    def stream(self) -> ActivityStreamEnv:
        return self._env.unwrapped

    @property
    def recognizer(self):
        return self._env.recognizer

    @property
    def classes(self) -> np.ndarray:
        return self._env.classes

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        check_reset_options(options, _RESET_OPTIONS)  # before any state changes (the stream checks again)
        super().reset(seed=seed)
        # the stream gets its seed from this env's generator: one seed drives both
        return self._env.reset(seed=int(self.np_random.integers(0, 2 ** 63)), options=options)

    def step(self, action):
        return self._env.step(check_action(action))

    def render(self):
        return self._env.render()

    def close(self) -> None:
        self._env.close()
        super().close()


# =====================================================================================================
# harsim/AssistiveRobot-v1: what a per-step policy needs, in the observation
# =====================================================================================================

#: Non-wait actions, in the order of the last-action one-hot of the v1 observation.


@dataclass(frozen=True)
class V1Layout:
    """Column slices of the `AssistiveRobotV1Env` observation for ``n_classes`` recognizer classes.

    ===================  ======================================================================
    columns              meaning (every entry in [0, 1])
    ===================  ======================================================================
    ``shares``           the recognizer's current class shares (``classes`` order; zeros
                         before the first answer; a confirmed fall shows as falling = 1)
    ``new``              1.0 on the frame where the current answer changed (a new answer)
    ``unknown``          1.0 when the current answer is none yet / unknown / transition
    ``since``            seconds since the current answer was given / ``max_time_s`` (clipped)
    ``suspected``        1.0 while the fall detector reports a suspected fall (state 1)
    ``confirmed``        1.0 while it reports a confirmed fall (state 2)
    ``armed``            1.0 when the fall detector was able to fire at this frame
    ``last_action``      one-hot of the last non-wait action (greet, follow, assist, alert);
                         all zeros before the first one
    ``since_action``     seconds since that action / ``max_time_s`` (clipped; 1.0 before any)
    ===================  ======================================================================
    """

    n_classes: int

    @property
    def shares(self) -> slice:
        return slice(0, self.n_classes)

    @property
    def new(self) -> int:
        return self.n_classes

    @property
    def unknown(self) -> int:
        return self.n_classes + 1

    @property
    def since(self) -> int:
        return self.n_classes + 2

    @property
    def suspected(self) -> int:
        return self.n_classes + 3

    @property
    def confirmed(self) -> int:
        return self.n_classes + 4

    @property
    def armed(self) -> int:
        return self.n_classes + 5

    @property
    def last_action(self) -> slice:
        return slice(self.n_classes + 6, self.n_classes + 6 + len(RESPONSE_ACTIONS))

    @property
    def since_action(self) -> int:
        return self.n_classes + 6 + len(RESPONSE_ACTIONS)

    @property
    def size(self) -> int:
        return self.since_action + 1

    def names(self, classes: SequenceABC[str]) -> list[str]:
        """One name per observation column."""
        return ([f"share:{c}" for c in classes] + ["new", "unknown", "since", "fall_suspected", "fall_confirmed",
                                                    "fall_armed"]
                + [f"last:{ACTIONS[a]}" for a in RESPONSE_ACTIONS] + ["since_action"])


class _Answers:
    """One stream's per-frame recognizer answers (a `recognizer.stream.Track`'s arrays, read-only)."""

    __slots__ = ("label", "shares", "new", "since", "fall", "armed", "names")

    def __init__(self, track, classes) -> None:
        self.label = np.asarray(track.label, dtype=np.int16)
        self.shares = np.asarray(track.shares, dtype=np.float32)
        self.new = np.asarray(track.new, dtype=bool)
        self.since = np.asarray(track.since, dtype=np.float32)
        self.fall = np.asarray(track.fall, dtype=np.int8)
        self.armed = np.asarray(track.armed, dtype=bool)
        self.names = {int(c): code_name(int(c), classes) for c in np.unique(self.label)}
        for a in (self.label, self.shares, self.new, self.since, self.fall, self.armed):
            a.setflags(write=False)


class ObservationView:
    """Reads a v1 observation: the current answer, decision points, what was answered."""

    def __init__(self, n_classes: int):
        self.n = int(n_classes)
        self.L = V1Layout(self.n)
        self.prev_fall = None

    def reset(self) -> None:
        self.prev_fall = None

    def check(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != (self.L.size,):
            raise ValueError(f"expected an AssistiveRobot-v1 observation of {self.L.size} values for "
                             f"{self.n} classes, got shape {obs.shape}")
        return obs

    @staticmethod
    def fall_state(obs: np.ndarray, L: V1Layout) -> int:
        return 2 if obs[L.confirmed] >= 0.5 else (1 if obs[L.suspected] >= 0.5 else 0)

    def decision(self, obs: np.ndarray) -> bool:
        """A decision point: the first frame, a new answer or a change of the fall detector's state."""
        fall = self.fall_state(obs, self.L)
        point = self.prev_fall is None or obs[self.L.new] >= 0.5 or fall != self.prev_fall
        self.prev_fall = fall
        return bool(point)

    def leading(self, obs: np.ndarray) -> tuple[int, float]:
        """(class with the largest share or -1 before any answer, its share)."""
        shares = obs[self.L.shares]
        if shares.sum() <= 0:
            return -1, 0.0
        c = int(np.argmax(shares))
        return c, float(shares[c])

    #: "recent": any non-wait action of the last ``max_time_s`` counts as answered;
    #: "answer": only one given since the current answer began. On 30 validation episodes
    #: the reactive rule returned 2.152 with "recent" and 2.126 with "answer".
    scope = "recent"

    def last_action(self, obs: np.ndarray) -> int:
        """The last non-wait action if it counts as answered (see `scope`), else -1: given
        within ``max_time_s`` (and, for ``scope = "answer"``, since the current answer began)."""
        one = obs[self.L.last_action]
        since_action = obs[self.L.since_action]
        if one.max() < 0.5 or since_action >= 1.0:
            return -1
        if self.scope == "answer" and since_action > obs[self.L.since] + 1e-6:
            return -1
        return int(RESPONSE_ACTIONS[int(np.argmax(one))])



def default_fall_detector():
    """The project's fall detector (`recognizer.falls`), or None where it is not available.

    Looks for ``recognizer.falls.default_detector()`` first (a detector with
    thresholds fitted on training people), then ``recognizer.falls.FallDetector()``.
    """
    try:
        from recognizer import falls  # optional by design: None where recognizer.falls is missing
    except ImportError:
        return None
    for name in ("default_detector", "default_fall_detector"):
        fn = getattr(falls, name, None)
        if callable(fn):
            return fn()
    cls = getattr(falls, "FallDetector", None)
    return cls() if cls is not None else None


def _detector_key(detector) -> str:
    """Identifies a detector's behaviour: its class and parameters (or the object, without ``params``)."""
    if detector is None:
        return "none"
    params = getattr(detector, "params", None)
    what = json.dumps(params.to_dict(), sort_keys=True) if hasattr(params, "to_dict") else f"object:{id(detector)}"
    return f"{type(detector).__module__}.{type(detector).__qualname__}:{what}"


class AssistiveRobotV1Env(gym.Env):
    """``harsim/AssistiveRobot-v1``: the stream seen through the recognizer and the fall detector.

    A per-step policy can learn this env without state of its own: the flat
    observation (`V1Layout`, ``Box(0, 1, (n_classes + 11,), float32)``) holds
    the recognizer's current shares, a new-answer flag, the time since that
    answer, the fall detector's output (suspected / confirmed / armed) and the
    agent's own last non-wait action with the time since it, so "a new answer
    just came" and "I already answered it" are both visible. Actions, rewards
    (`Rewards`), episode ends and the stream's info are those of
    `ActivityStreamEnv` (v0's table); info adds ``recognized`` (the current
    answer's name: a class, "none", "unknown" or "transition"), ``new_event``,
    ``fall_state`` (0 none, 1 suspected, 2 confirmed), ``fall_armed`` and
    ``segment_fall_onset_s`` (the physics fall onset of the frame's segment,
    -1.0 outside falls).

    The per-frame answers are `recognizer.stream.StreamRecognizer.run` over
    the whole stream at reset (the recognizer and the detector are causal and
    the stream does not depend on the actions, so this equals running them
    frame by frame); the result is kept per (stream, recognizer, detector)
    in a small LRU, so a repeated scenario resets cheaply.

    Parameters
    ----------
    model : ActivityModel, path or None
        The recognizer (None: the stream recognizer `harsim.envs.stream_model.default_stream_model`,
        trained once on training-split scenarios and cached).
    fall_detector : object, "default" or None
        A fall detector as `StreamRecognizer` takes it (``reset()``,
        ``push(frame, confidence, t) -> 0/1/2``, ``armed``); "default":
        `default_fall_detector`; None: no detector (fall columns stay 0).
    scenarios : sequence of SimulatedScenario, optional
        A pool (e.g. `harsim.envs.pool.scenario_pool`): a reset without a
        ``scenario`` option plays one of them, chosen by ``self.np_random``.
    split : "train", "validation" or "test", default "train"
        Without a pool, where a reset's scenario seed comes from: ``reset(seed=s)``
        plays ``draw_scenario(s)`` for any ``s`` of the three splits (``harsim.envs.seeds``,
        0 - 2,999,999: episode seed = scenario seed); a reset without a seed (or with a
        larger one) draws a scenario seed of ``split`` from the seeded generator.
    max_time_s : float, default=10
        Clip (and scale) of the two time columns.
    track_cache : int, default=512
        Streams whose answers are kept in memory.
    **stream_kwargs
        Passed to `ActivityStreamEnv` (recipe, duration_s, noise, activities,
        transitions, rewards, cache, render sizes, ...).

    reset options: those of `ActivityStreamEnv` plus ``simulated`` (a
    `harsim.envs.simulation.SimulatedScenario` to play as it is).
    """

    metadata = ActivityStreamEnv.metadata

    def __init__(self, render_mode: str | None = None, *, model=None, fall_detector="default",
                 scenarios: SequenceABC | None = None, split: str = "train", max_time_s: float = 10.0,
                 track_cache: int = 512, **stream_kwargs) -> None:
        from harsim.envs.keypose_model import resolve_model  # heavy: sklearn, pandas (recognizer.model, harsim.datasets.generate)

        if not (math.isfinite(max_time_s) and max_time_s > 0):
            raise ValueError(f"max_time_s must be > 0, got {max_time_s!r}")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
        if stream_kwargs.get("n_scenarios") is not None:
            raise ValueError("AssistiveRobot-v1 draws scenarios from its seed split or a pool (scenarios=...); "
                             "n_scenarios is not used")
        self.stream = ActivityStreamEnv(render_mode=render_mode, **stream_kwargs)
        self.render_mode = render_mode
        if model is None:
            # heavy (sklearn), and looked up at the call: the test suite replaces default_stream_model
            from harsim.envs.stream_model import default_stream_model, stream_model_path

            self.model, model_key = default_stream_model(), f"stream-default:{stream_model_path().name}"
        else:
            self.model, model_key = resolve_model(model)
        if isinstance(fall_detector, str):
            if fall_detector != "default":
                raise ValueError(f"fall_detector must be a detector, 'default' or None, got {fall_detector!r}")
            fall_detector = default_fall_detector()
        self.fall_detector = fall_detector
        self._recognizer = StreamRecognizer(self.model, fall_detector=fall_detector)
        self.classes = np.asarray(self._recognizer.classes)
        self.n_classes = len(self.classes)
        self.layout = V1Layout(self.n_classes)
        self.obs_names = self.layout.names([str(c) for c in self.classes])
        self.max_time_s = float(max_time_s)
        self._key = (model_key, _detector_key(fall_detector))
        self.split = split
        self.scenarios = None if scenarios is None else list(scenarios)
        if self.scenarios is not None and not self.scenarios:
            raise ValueError("scenarios: an empty pool")
        self._tracks: collections.OrderedDict = collections.OrderedDict()
        self._track_cache = max(1, int(track_cache))
        self.observation_space = spaces.Box(0.0, 1.0, (self.layout.size,), dtype=np.float32)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._ans: _Answers | None = None
        self._last_action = -1
        self._action_frame = -1

    # ----------------------------------------------------------------- answers
    def _answers(self) -> _Answers:
        base = self.stream
        key = (base.stream_key, *self._key)
        ans = self._tracks.get(key)
        if ans is not None:
            self._tracks.move_to_end(key)
            return ans
        if self._recognizer.fps != base.fps:
            self._recognizer = StreamRecognizer(self.model, fall_detector=self.fall_detector, fps=base.fps)
        self._recognizer.reset()
        ans = _Answers(self._recognizer.run(base.joints, base.confidence), self._recognizer.classes)
        self._tracks[key] = ans
        while len(self._tracks) > self._track_cache:
            self._tracks.popitem(last=False)
        return ans

    def _obs(self, t: int) -> np.ndarray:
        L, a = self.layout, self._ans
        out = np.zeros(L.size, dtype=np.float32)
        out[L.shares] = a.shares[t]
        out[L.new] = float(a.new[t])
        out[L.unknown] = float(a.label[t] < 0)
        out[L.since] = min(max(float(a.since[t]), 0.0) / self.max_time_s, 1.0)
        f = int(a.fall[t])
        out[L.suspected] = float(f == 1)
        out[L.confirmed] = float(f == 2)
        out[L.armed] = float(a.armed[t])
        if self._last_action >= 0:
            out[L.last_action.start + RESPONSE_ACTIONS.index(self._last_action)] = 1.0
            out[L.since_action] = min((t - self._action_frame) / (self.stream.fps * self.max_time_s), 1.0)
        else:
            out[L.since_action] = 1.0
        return out

    def observations(self) -> np.ndarray:
        """(frames, `V1Layout.size`) float32: every observation of the episode just reset, as `step`
        returns them to an agent that never acts (only the last-action columns depend on actions:
        here all zero, ``since_action`` 1.0). Row t is the observation at frame t."""
        if self._ans is None:
            raise RuntimeError("observations() before reset()")
        L, a = self.layout, self._ans
        out = np.zeros((len(a.label), L.size), dtype=np.float32)
        out[:, L.shares] = a.shares
        out[:, L.new] = a.new
        out[:, L.unknown] = a.label < 0
        out[:, L.since] = np.minimum(np.maximum(a.since.astype(np.float64), 0.0) / self.max_time_s, 1.0)
        out[:, L.suspected] = a.fall == 1
        out[:, L.confirmed] = a.fall == 2
        out[:, L.armed] = a.armed
        out[:, L.since_action] = 1.0
        return out

    def _annotate(self, info: dict[str, Any], t: int) -> dict[str, Any]:
        a, base = self._ans, self.stream
        info["recognized"] = a.names[int(a.label[t])]
        info["new_event"] = bool(a.new[t])
        info["fall_state"] = int(a.fall[t])
        info["fall_armed"] = bool(a.armed[t])
        onset = base._onset[t]
        info["segment_fall_onset_s"] = float(onset) / base.fps if onset >= 0 and base._labels[t] == FALLING \
            else -1.0
        return info

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        options = check_reset_options(options, _RESET_OPTIONS | {"simulated"})
        sim = options.pop("simulated", None)
        if sim is not None and not (isinstance(sim, SimulatedScenario) and "scenario" in sim.sequence.meta):
            raise ValueError(f"options['simulated'] must be a harsim.envs.simulation.SimulatedScenario (from "
                             f"harsim.envs.simulation.simulate or a pool), got {type(sim).__name__}")
        super().reset(seed=seed)
        base = self.stream
        if sim is None and "scenario" not in options:
            if self.scenarios is not None:
                sim = self.scenarios[int(self.np_random.integers(len(self.scenarios)))]
            else:
                r = SPLITS[self.split]
                seeded = seed is not None and 0 <= int(seed) < SPLITS["test"].stop
                options["scenario"] = int(seed) if seeded else int(self.np_random.integers(r.start, r.stop))
        if sim is not None:
            unknown = sorted(set(options) - {"noise"})
            if unknown:
                raise ValueError(f"reset: options {unknown} do not apply to a simulated scenario")
            scenario = Scenario.from_dict(sim.sequence.meta["scenario"])
            noise = float(sim.sequence.meta.get("noise", options.get("noise", base.noise)))
            base.load_scenario(scenario, sim, noise)
            info = base._info(0)
        else:
            _, info = base.reset(seed=int(self.np_random.integers(0, 2 ** 63)), options=options)
        self._ans = self._answers()
        self._last_action, self._action_frame = -1, -1
        return self._obs(0), self._annotate(info, 0)

    def step(self, action):
        a = check_action(action)
        _, reward, terminated, truncated, info = self.stream.step(a)
        if a != WAIT:
            self._last_action, self._action_frame = a, self.stream.frame - 1
        t = self.stream.frame
        return self._obs(t), reward, terminated, truncated, self._annotate(info, t)

    @property
    def frame(self) -> int:
        return self.stream.frame

    @property
    def fps(self) -> float:
        return self.stream.fps

    def render(self):
        t = self.stream.frame
        text = "recognised: none yet" if self._ans is None else f"recognised: {self._ans.names[int(self._ans.label[t])]}"
        if self._ans is not None and self._ans.fall[t]:
            text += "   FALL " + ("confirmed" if self._ans.fall[t] == 2 else "suspected")
        self.stream.set_overlay([text])
        return self.stream.render()

    def close(self) -> None:
        self.stream.close()
        super().close()
