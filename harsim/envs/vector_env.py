"""Native batched vector environments: N harsim streams stepped as numpy arrays in one process.

``gymnasium.make_vec("harsim/ActivityStream-v0", n)`` (and the same for
``harsim/AssistiveRobot-v0``) returns one of these: Gymnasium 1.x picks the
spec's ``vector_entry_point`` when ``vectorization_mode`` is left at None
(`gymnasium.envs.registration.make_vec`), so no argument is needed.
``vectorization_mode="sync"`` / ``"async"`` still give Gymnasium's own
`SyncVectorEnv` / `AsyncVectorEnv` over single environments.

How it works
    Every stream keeps a single environment of its own (`ActivityStreamEnv`
    or `AssistiveRobotEnv`, sharing one `ScenarioCache`) that is used for
    resets only: its ``reset`` draws the scenario, seeds, simulates (or loads
    from the cache) and, for AssistiveRobot, runs the recognizer over the
    stream (``precompute``). The per-frame arrays of that episode (joints and
    confidences or the recognizer's track, labels, segments, right responses,
    fall onsets) are then copied into (num_envs, frames) buffers, and a step is
    one small numba kernel over all streams (the reward table, the fall
    timeout, the time limit) plus a few gathers: no Python per stream.

Equal to N single environments
    Seeds, scenario draws, observations, rewards, terminations, truncations
    and infos are those of ``gymnasium.make_vec(id, n, vectorization_mode="sync")``
    stepped with the same actions (tested, autoresets included): ``reset(seed=s)``
    seeds stream i with ``s + i``, a list gives one seed per stream, and
    ``max_episode_steps`` (1800 from the registry, as `gymnasium.make`'s
    ``TimeLimit``) truncates an episode after that many steps.
Autoreset
    ``autoreset_mode`` (a `gymnasium.vector.AutoresetMode` or its value, as a
    keyword of `gymnasium.make_vec`, since Gymnasium refuses ``vector_kwargs``
    for a vector entry point): ``NEXT_STEP`` (default, as Gymnasium's),
    ``SAME_STEP`` (the finished episode's observation and info in
    ``info["final_obs"]`` / ``info["final_info"]``) and ``DISABLED`` (reset
    finished streams yourself with ``reset(options={"reset_mask": mask})``).
info
    The single environment's keys in Gymnasium's vector layout: one array per
    key (numbers as int64 / float64 / bool, strings as object arrays, nested
    dicts such as AssistiveRobot's ``event`` as nested dicts) and a boolean
    ``_key`` mask beside each (all True: every stream reports every key).
Rendering
    ``render_mode="rgb_array"``: ``render()`` returns one frame per stream
    (each stream's single environment is brought to the current frame first).
Pools of scenarios
    ``n_scenarios`` and ``cache`` / ``disk_cache`` are the single env's; the
    streams share one `ScenarioCache` (by default ``max(cache_size, 2 *
    num_envs, min(n_scenarios, 256))`` scenarios in memory). `pool_cache`
    serves a `harsim.envs.pool.scenario_pool` (simulated once, on disk) from memory:
    ``make_vec(id, 64, n_scenarios=64, cache=pool_cache(range(64)))`` never
    simulates. The last ``max(128, 2 * num_envs)`` episodes are also kept as
    arrays, so a scenario seen before resets by a copy (about 0.1 ms).

Fork safety
    `harsim` selects numba's fork-safe threading layer on import (see
    ``harsim/__init__.py``), so ``vectorization_mode="async"`` works with the
    default fork context as well.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit

from harsim.envs._reward_kernels import MISSED_FALL, fall_missed, reward_step
from harsim.envs.env import ACTIONS, ActivityStreamEnv, AssistiveRobotEnv, check_reset_options
from harsim.envs.pool import draw_plans, simulated_scenarios
from harsim.envs.simulation import ScenarioCache, resolve_recipe, scenario_cache_dir
from harsim.motion import clips

__all__ = ["ActivityStreamVectorEnv", "AssistiveRobotVectorEnv", "PoolCache", "pool_cache"]

_ACTION_NAMES = np.array(ACTIONS, dtype=object)
if ACTIONS.index("wait") != 0 or ACTIONS.index("alert") != 4:      # the codes _step_streams is written for
    raise ImportError(f"harsim.envs.vector_env expects wait = 0 and alert = 4 in harsim.envs.env.ACTIONS, got {ACTIONS}")
_MAX_SHARED_CACHE = 256
_EPISODE_MEMO = 128
_RESET_OPTIONS = frozenset({"scenario", "noise", "duration_s"})        # as ActivityStreamEnv.reset


class _Episode(NamedTuple):
    """One stream's episode as arrays, kept per (plan, noise) so a repeated scenario resets by a copy."""

    scenario: Any
    sim: Any
    noise: float
    stream_key: str
    T: int
    frame: int
    fps: float
    fall_onset_s: float
    timeout: int
    decay: float
    n_segments: int
    answered: np.ndarray
    frames: np.ndarray          # (T, 4) int32: right response, segment, fall onset frame, label code
    obs: dict
    extra: Any = None


@njit(cache=True, nogil=True)
def _step_streams(actions, active, istate, fstate, frames, answered, max_steps, table, fout, flags,
                  gathered):  # pragma: no cover - compiled
    """Step every ``active`` stream by `ActivityStreamEnv.step`'s rules, then gather every stream's frame.

    ``istate`` (n, 3) = frame, n_frames, fall timeout (frames); ``fstate`` (n, 3) = alert decay per
    frame, fps, fall onset (s); ``frames`` (n, capacity, 4) = right response, segment, fall onset
    frame, label code; ``table`` = (correct, alert, false_alarm, wrong, missed_fall). Out:
    ``fout`` (3, n) = reward, time_s, fall_onset_s; ``flags`` (4, n) = terminated, truncated,
    fall_answered, done; ``gathered`` (5, n) = segment, right response, label code, frame, flat
    buffer index (row * capacity + frame). Returns ``-1 - (number of streams done)``, or the index
    of a stream stepped past its end (``n + i`` for a bad action of stream i).
    """
    n = actions.shape[0]
    cap = frames.shape[1]
    n_done = 0
    for i in range(n):
        if not active[i]:
            fout[0, i] = 0.0
            flags[0, i] = False
            flags[1, i] = False
            flags[3, i] = False
            continue
        ti = istate[i, 0]
        a = actions[i]
        if a < 0 or a > 4:
            return n + i
        if ti >= istate[i, 1] - 1:
            return i
        row = answered[i]
        r = reward_step(a, frames[i, ti, 0], frames[i, ti, 1], frames[i, ti, 2], ti, row, table, fstate[i, 0])
        ti += 1
        istate[i, 0] = ti
        term = False
        if fall_missed(ti, frames[i, ti, 2], frames[i, ti, 1], istate[i, 2], row):
            term = True
            r += table[MISSED_FALL]
        trunc = (not term) and ti >= istate[i, 1] - 1
        if max_steps > 0 and ti >= max_steps:         # gymnasium's TimeLimit
            trunc = True
        fout[0, i] = r
        flags[0, i] = term
        flags[1, i] = trunc
        flags[3, i] = term or trunc
        if term or trunc:
            n_done += 1
    for i in range(n):
        ti = istate[i, 0]
        s = frames[i, ti, 1]
        gathered[0, i] = s
        gathered[1, i] = frames[i, ti, 0]
        gathered[2, i] = frames[i, ti, 3]
        gathered[3, i] = ti
        gathered[4, i] = i * cap + ti
        fout[1, i] = ti / fstate[i, 1]
        fout[2, i] = fstate[i, 2]
        flags[2, i] = answered[i, s] and frames[i, ti, 0] == 4
    return -1 - n_done


class PoolCache(ScenarioCache):
    """A `ScenarioCache` that serves a pool of simulated scenarios from memory, and any other one as usual.

    ``pool`` maps `ScenarioCache.key` (plan, recipe, noise) to the simulated
    scenario; `pool_cache` builds it from `harsim.envs.pool`. Pass it as ``cache=``
    to the single or the vector envs (with ``n_scenarios`` = the pool's seeds
    ``range(n)``), so no reset simulates.
    """

    def __init__(self, pool: Mapping[str, Any], maxsize: int = 16, directory=None) -> None:
        super().__init__(maxsize=maxsize, directory=directory)
        self.pool = dict(pool)

    def get(self, scenario, recipe_or_settings=None, *, noise: float = 1.0):
        sim = self.pool.get(self.key(scenario, resolve_recipe(recipe_or_settings), noise))
        if sim is not None:
            self.hits += 1
            return sim
        return super().get(scenario, recipe_or_settings, noise=noise)


def pool_cache(seeds, *, duration_s: float = 60.0, activities=None, transitions=None, noise: float = 1.0,
               recipe=None, workers: int | None = None, progress: bool = False, keep_qpos: bool = False) -> PoolCache:
    """`PoolCache` of ``harsim.envs.pool.scenario_pool(seeds, ...)`` (simulated once, then loaded from disk).

    The pool's streams are stored as float32 (`harsim.envs.pool`), so they equal a
    fresh `simulate` to 0.1 micrometre, not bit for bit. Rendering needs the
    humanoid's qpos: pass ``keep_qpos=True`` for envs made with ``render_mode``.
    """
    rec = resolve_recipe(recipe)
    plans = draw_plans(seeds, duration_s=duration_s, activities=activities, transitions=transitions)
    sims = simulated_scenarios(plans, rec, noise=noise, workers=workers, progress=progress, keep_qpos=keep_qpos)
    library = clips.library_fingerprint()
    return PoolCache({ScenarioCache.key(p, rec, noise, library): s for p, s in zip(plans, sims)})


def _autoreset_mode(value) -> AutoresetMode:
    if isinstance(value, AutoresetMode):
        return value
    try:
        return AutoresetMode(value)
    except ValueError:
        raise ValueError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                         f"got {value!r}") from None


class _Buffers:
    """Per-stream, per-frame arrays of the current episodes: (num_envs, capacity) each."""

    def __init__(self, n: int, obs_shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
        self.n = n
        self.rows = np.arange(n)
        self.obs_shapes = obs_shapes
        self.capacity = 0
        self.n_segments = 0
        self.answered = np.zeros((n, 0), dtype=np.bool_)
        self._alloc(1)

    def _alloc(self, capacity: int) -> None:
        old = None if self.capacity == 0 else self.__dict__.copy()
        n = self.n
        self.frames = np.zeros((n, capacity, 4), np.int32)      # response, segment, fall onset, label
        self.frames[:, :, 2] = -1
        self.obs = {k: np.zeros((n, capacity, *shape), dtype) for k, (shape, dtype) in self.obs_shapes.items()}
        if old is not None:
            c = old["capacity"]
            self.frames[:, :c] = old["frames"]
            for k in self.obs:
                self.obs[k][:, :c] = old["obs"][k]
        self.capacity = capacity
        self.obs_flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in self.obs.items()}

    def ensure(self, n_frames: int, n_segments: int) -> None:
        if n_frames > self.capacity:
            self._alloc(max(n_frames, 2 * self.capacity))
        if n_segments > self.n_segments:
            grown = np.zeros((self.n, max(n_segments, 2 * self.n_segments)), np.bool_)
            grown[:, :self.n_segments] = self.answered
            self.answered, self.n_segments = grown, grown.shape[1]


class ActivityStreamVectorEnv(VectorEnv):
    """``num_envs`` `ActivityStreamEnv` streams stepped as arrays (see the module docstring).

    Parameters
    ----------
    num_envs : int
    render_mode : None or "rgb_array"
    max_episode_steps : int or None
        Truncate after this many steps (`gymnasium.make_vec` passes the registry's 1800).
    autoreset_mode : AutoresetMode or str, default NEXT_STEP
    cache_size : int, default 8
        Scenarios kept in memory per stream (the streams share one cache).
    **kwargs
        Everything else goes to each stream's `ActivityStreamEnv` (recipe,
        duration_s, noise, activities, transitions, n_scenarios, rewards,
        cache, disk_cache, render_width, render_height).
    """

    def __init__(self, num_envs: int = 1, *, render_mode: str | None = None, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, cache_size: int = 8,
                 cache: ScenarioCache | None = None, disk_cache: bool = False, **kwargs) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if max_episode_steps is not None and (isinstance(max_episode_steps, bool) or int(max_episode_steps) < 1):
            raise ValueError(f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}")
        self.num_envs = int(num_envs)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._max_steps = self.max_episode_steps or 0
        if cache is None:
            n_sc = kwargs.get("n_scenarios")
            size = max(int(cache_size), 2 * self.num_envs, min(int(n_sc or 0), _MAX_SHARED_CACHE))
            cache = ScenarioCache(maxsize=size, directory=scenario_cache_dir() if disk_cache else None)
        self.cache = cache
        self.envs = [self._make_single(render_mode=render_mode, cache=cache, **kwargs)
                     for _ in range(self.num_envs)]
        first = self.envs[0]
        self.render_mode = render_mode
        self.metadata = {**first.metadata, "autoreset_mode": self.autoreset_mode}
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._table = self._stream(first).rewards.table()

        self._buf = _Buffers(self.num_envs, self._obs_layout())
        self._rows = self._buf.rows
        n = self.num_envs
        self._istate = np.zeros((n, 3), np.int64)       # frame, n_frames, fall timeout (views below)
        self._t, self._T, self._timeout = self._istate[:, 0], self._istate[:, 1], self._istate[:, 2]
        self._fstate = np.ones((n, 3), np.float64)      # alert decay, fps, fall onset (s)
        self._decay, self._fps, self._fall_onset_s = self._fstate[:, 0], self._fstate[:, 1], self._fstate[:, 2]
        self._ready = False
        self._vocab: dict[str, int] = {}
        self._vocab_arr = np.empty(0, dtype=object)
        self._loaded = np.zeros(n, np.bool_)
        self._autoreset = np.zeros(n, np.bool_)
        self._any_done = False
        self._all = np.ones(n, np.bool_)
        self._mask = np.ones(n, np.bool_)     # every info key's mask: all True, shared, read-only
        self._mask.setflags(write=False)
        self._slot: list[_Episode | None] = [None] * n
        self._episodes: collections.OrderedDict[tuple, _Episode] = collections.OrderedDict()
        self._episode_memo = max(_EPISODE_MEMO, 2 * n)
        drawn: dict = {}
        for env in self.envs:                 # one memo of drawn plans for all streams
            self._stream(env)._drawn = drawn

    # ----------------------------------------------------------------- per-kind hooks
    def _make_single(self, **kwargs) -> gym.Env:
        return ActivityStreamEnv(**kwargs)

    @staticmethod
    def _stream(env) -> ActivityStreamEnv:
        return env

    def _obs_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        sp = self.single_observation_space
        return {k: (sp[k].shape, sp[k].dtype) for k in ("joints", "confidence")}

    def _observe(self, flat: np.ndarray):
        return {k: v.take(flat, axis=0) for k, v in self._buf.obs_flat.items()}

    def _extra_info(self, info: dict[str, Any], frame: np.ndarray) -> None:
        pass

    # ----------------------------------------------------------------- loading an episode
    def _codes(self, labels) -> np.ndarray:
        vocab = self._vocab
        grew = False
        out = np.empty(len(labels), np.int32)
        for k, a in enumerate(labels):
            c = vocab.get(a)
            if c is None:
                c = vocab[a] = len(vocab)
                grew = True
            out[k] = c
        if grew:
            self._vocab_arr = np.array(list(vocab), dtype=object)
        return out

    def _episode(self, env, noise: float) -> _Episode:
        """The per-frame arrays of the episode ``env`` (a stream's single env) was just reset to."""
        s = self._stream(env)
        ra = s.reward_arrays()
        return _Episode(
            scenario=s.scenario, sim=s.simulated, noise=noise, stream_key=s.stream_key, T=int(s._T),
            frame=int(s.frame), fps=float(s.fps), fall_onset_s=float(s._fall_onset_s), timeout=ra.timeout,
            decay=ra.decay, n_segments=ra.n_segments, answered=np.asarray(s._answered, np.bool_),
            frames=np.stack([ra.resp.astype(np.int32), ra.seg.astype(np.int32), ra.onset.astype(np.int32),
                             self._codes(s._labels)], axis=1),
            obs=self._frame_obs(env))

    def _frame_obs(self, env) -> dict[str, np.ndarray]:
        return {"joints": env.joints, "confidence": env.confidence}

    def _install(self, i: int, ep: _Episode) -> None:
        """Copy episode ``ep`` into stream ``i``'s rows of the buffers."""
        T = ep.T
        b = self._buf
        b.ensure(T, ep.n_segments)
        b.frames[i, :T] = ep.frames
        for k, v in ep.obs.items():
            b.obs[k][i, :T] = v
        b.answered[i] = False
        b.answered[i, :ep.n_segments] = ep.answered
        self._t[i] = ep.frame
        self._T[i] = T
        self._fps[i] = ep.fps
        self._fall_onset_s[i] = ep.fall_onset_s
        self._timeout[i] = ep.timeout
        self._decay[i] = ep.decay
        self._slot[i] = ep
        self._loaded[i] = True
        self._ready = bool(self._loaded.all())

    def _remember(self, key, ep: _Episode) -> _Episode:
        self._episodes[key] = ep
        while len(self._episodes) > self._episode_memo:
            self._episodes.popitem(last=False)
        return ep

    def _recall(self, key) -> _Episode | None:
        ep = self._episodes.get(key)
        if ep is not None:
            self._episodes.move_to_end(key)
        return ep

    def _reset_one(self, i: int, seed=None, options=None) -> None:
        """Reset stream ``i`` as its single env would: same seeding and scenario draw; a scenario
        seen before is copied from memory, a new one goes through the single env's own reset."""
        env = self.envs[i]
        s = self._stream(env)
        opts = check_reset_options(options, _RESET_OPTIONS)
        noise = opts.get("noise", s.noise)
        duration_s = opts.get("duration_s", s.duration_s)
        self._install(i, self._draw(env, s, seed, opts, noise, duration_s))

    def _draw(self, env, s, seed, opts, noise: float, duration_s: float) -> _Episode:
        gym.Env.reset(s, seed=seed)
        state = s.np_random.bit_generator.state
        key = (s.resolve_scenario(opts.get("scenario"), duration_s).key, noise)
        ep = self._recall(key)
        if ep is None:
            s.np_random.bit_generator.state = state            # the single env's reset draws it again
            s.reset(options=opts or None)
            ep = self._remember(key, self._episode(env, noise))
        return ep

    # ----------------------------------------------------------------- results
    def _advance(self, actions: np.ndarray, active: np.ndarray):
        """Run the kernel (a step of the ``active`` streams); returns reward, flags, gathered."""
        n = self.num_envs
        b = self._buf
        fout = np.empty((3, n), np.float64)
        flags = np.empty((4, n), np.bool_)
        gathered = np.empty((5, n), np.int64)
        bad = _step_streams(actions, active, self._istate, self._fstate, b.frames, b.answered, self._max_steps,
                            self._table, fout, flags, gathered)
        if bad >= n:
            raise ValueError(f"actions must be in 0..{len(ACTIONS) - 1}, got {actions[bad - n]!r} "
                             f"for stream {bad - n}")
        if bad >= 0:
            raise RuntimeError(f"step(): stream {bad} is past the end of its episode: call reset()")
        return fout, flags, gathered, -1 - bad

    def _info(self, fout: np.ndarray, flags: np.ndarray, gathered: np.ndarray,
              rows: np.ndarray | None = None) -> dict[str, Any]:
        """The infos of the current frames (all streams; or ``rows`` only, the rest zero / None)."""
        frame = gathered[3]
        m = self._mask
        info = {
            "activity": self._vocab_arr.take(gathered[2]), "_activity": m,
            "segment": gathered[0], "_segment": m,
            "response": _ACTION_NAMES.take(gathered[1]), "_response": m,
            "frame": frame, "_frame": m,
            "time_s": fout[1], "_time_s": m,
            "fall_onset_s": fout[2], "_fall_onset_s": m,
            "fall_answered": flags[2], "_fall_answered": m,
        }
        self._extra_info(info, frame)
        return info if rows is None else _only(info, self.num_envs, rows)

    def _current(self, rows: np.ndarray | None = None):
        """Observation and info of every stream's current frame (no step)."""
        fout, flags, gathered, _ = self._advance(np.zeros(self.num_envs, np.int64), ~self._all)
        return self._observe(gathered[4]), self._info(fout, flags, gathered, rows)

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: Mapping[str, Any] | None = None):
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"reset: a list of seeds must have num_envs={n} entries, got {len(seeds)}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is not None:
            if not isinstance(mask, np.ndarray) or mask.shape != (n,) or mask.dtype != np.bool_:
                raise ValueError(f"reset: options['reset_mask'] must be a bool numpy array of shape ({n},), "
                                 f"got {mask!r}")
            if not mask.any():
                raise ValueError("reset: options['reset_mask'] has no True entry")
            if not self._loaded[~mask].all():
                raise RuntimeError("reset: a reset_mask needs every other stream reset before")
        else:
            mask = self._all
        for i in np.flatnonzero(mask):
            self._reset_one(int(i), seeds[i], options or None)
        self._autoreset[mask] = False
        self._any_done = bool(self._autoreset.any())
        return self._current(None if mask is self._all else np.flatnonzero(mask))

    def step(self, actions):
        if not self._ready:
            raise RuntimeError("step() before reset()")
        n = self.num_envs
        a = np.asarray(actions)
        if not isinstance(actions, np.ndarray) and a.ndim == 1 and not all(
                isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_)) for x in actions):
            a = np.asarray(actions, dtype=object)   # a list mixing bools or floats into ints: refused below
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise ValueError(f"actions must be an integer array of shape ({n},) with values in "
                             f"0..{len(ACTIONS) - 1} (no bools, floats or strings), got {a.dtype} {a.shape}: "
                             f"{_short(actions)}")
        a = a.astype(np.int64, copy=False)
        mode = self.autoreset_mode
        active = self._all
        if self._any_done:
            if mode == AutoresetMode.NEXT_STEP:
                for i in np.flatnonzero(self._autoreset):
                    self._reset_one(int(i))
                active = ~self._autoreset
            elif mode == AutoresetMode.DISABLED:
                raise RuntimeError(f"step(): streams {np.flatnonzero(self._autoreset).tolist()} have ended; "
                                   "with autoreset_mode DISABLED reset them: reset(options={'reset_mask': mask})")
        fout, flags, gathered, n_done = self._advance(a, active)
        reward, terminated, truncated, done = fout[0], flags[0], flags[1], flags[3]
        obs = self._observe(gathered[4])
        info = self._info(fout, flags, gathered)
        if n_done and mode == AutoresetMode.SAME_STEP:
            rows = np.flatnonzero(done)
            final_obs = np.full(n, None, dtype=object)
            for i in rows:
                final_obs[i] = _row(obs, int(i))
            final_info = _only(info, n, rows)
            for i in rows:
                self._reset_one(int(i))
            obs, info = self._current()
            info = {"final_obs": final_obs, "_final_obs": done.copy(), "final_info": final_info,
                    "_final_info": done.copy(), **info}
        self._autoreset = done
        self._any_done = n_done > 0
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        frames = []
        for i, env in enumerate(self.envs):
            self._sync(i)
            frames.append(env.render())
        return tuple(frames)

    def _sync(self, i: int) -> None:
        """Bring stream ``i``'s single environment to the batched state (for rendering)."""
        s = self._stream(self.envs[i])
        ep = self._slot[i]
        if s.scenario is not ep.scenario or s.stream_key != ep.stream_key:
            s.load_scenario(ep.scenario, ep.sim, ep.noise)
        s._t = int(self._t[i])
        s._answered = self._buf.answered[i, :len(s._answered)].tolist()

    def close_extras(self, **kwargs) -> None:
        for env in self.envs:
            env.close()


class AssistiveRobotVectorEnv(ActivityStreamVectorEnv):
    """``num_envs`` `AssistiveRobotEnv` streams stepped as arrays: the observation is the recognizer's track.

    Keyword arguments as `AssistiveRobotEnv` (``model``, ``max_time_s``, and
    the stream's); ``precompute`` is accepted for compatibility, the track is
    always precomputed (the wrapper's per-step pushes give the same values).
    """

    def __init__(self, num_envs: int = 1, *, model=None, precompute: bool = True, max_time_s: float = 10.0,
                 **kwargs) -> None:
        self._model, self._max_time_s = model, max_time_s
        super().__init__(num_envs, **kwargs)
        first = self.envs[0]
        self.classes = first.classes
        self._n_classes = len(first.classes)
        cap = self._buf.capacity
        self._ev_shares = np.zeros((self.num_envs, cap, self._n_classes), np.float64)
        self._ev_int = np.zeros((self.num_envs, cap, 4), np.int64)      # activity, first, last, new
        self._ev_time = np.zeros((self.num_envs, cap, 2), np.float64)   # t_first, t_last

    def _make_single(self, **kwargs) -> gym.Env:
        return AssistiveRobotEnv(model=self._model, precompute=True, max_time_s=self._max_time_s, **kwargs)

    @staticmethod
    def _stream(env) -> ActivityStreamEnv:
        return env.stream

    def _obs_layout(self):
        sp = self.single_observation_space
        return {"obs": (sp.shape, sp.dtype)}

    def _frame_obs(self, env):
        return {"obs": env._env._track.obs}

    def _observe(self, flat):
        return self._buf.obs_flat["obs"].take(flat, axis=0)

    def _draw(self, env, s, seed, opts, noise: float, duration_s: float) -> _Episode:
        gym.Env.reset(env, seed=seed)
        draw = int(env.np_random.integers(0, 2 ** 63))          # as AssistiveRobotEnv.reset
        gym.Env.reset(s, seed=draw)
        key = (s.resolve_scenario(opts.get("scenario"), duration_s).key, noise)
        ep = self._recall(key)
        if ep is None:
            env._env.reset(seed=draw, options=opts or None)     # the wrapper: stream reset + recognizer track
            ep = self._episode(env, noise)
            ep = self._remember(key, ep._replace(extra=(env._env._track, self._encode_track(env._env._track))))
        return ep

    def _encode_track(self, track) -> tuple:
        """Per-frame arrays of the latest event (as `RecognizerObservation._annotate` reports it)."""
        T = len(track.latest)
        shares = np.zeros((T, self._n_classes), np.float64)
        ints = np.empty((T, 4), np.int64)
        times = np.empty((T, 2), np.float64)
        none = int(self._codes(["none"])[0])
        prev, row = object(), None
        for t, ev in enumerate(track.latest):
            if ev is not prev:
                prev = ev
                if ev is None:
                    row = (None, (none, -1, -1), (-1.0, -1.0))
                else:
                    row = (np.array(ev.shares, dtype=np.float64),
                           (int(self._codes([str(ev.activity)])[0]), int(ev.first), int(ev.last)),
                           (float(ev.t_first), float(ev.t_last)))
            if row[0] is not None:
                shares[t] = row[0]
            ints[t, :3] = row[1]
            times[t] = row[2]
        ints[:, 3] = np.asarray(track.new, dtype=np.int64)
        return shares, ints, times

    def _install(self, i: int, ep: _Episode) -> None:
        super()._install(i, ep)
        cap = self._buf.capacity
        if self._ev_shares.shape[1] < cap:
            for name in ("_ev_shares", "_ev_int", "_ev_time"):
                old = getattr(self, name)
                new = np.zeros((self.num_envs, cap, *old.shape[2:]), old.dtype)
                new[:, :old.shape[1]] = old
                setattr(self, name, new)
        shares, ints, times = ep.extra[1]
        T = shares.shape[0]
        self._ev_shares[i, :T] = shares
        self._ev_int[i, :T] = ints
        self._ev_time[i, :T] = times

    def _extra_info(self, info, frame) -> None:
        cap = self._ev_shares.shape[1]
        fl = self._rows * cap + frame
        ints = self._ev_int.reshape(-1, 4).take(fl, axis=0).T
        times = self._ev_time.reshape(-1, 2).take(fl, axis=0).T
        act = self._vocab_arr.take(ints[0])
        m = self._mask
        info["event"] = {"activity": act, "_activity": m,
                         "shares": self._ev_shares.reshape(-1, self._n_classes).take(fl, axis=0), "_shares": m,
                         "first": ints[1].copy(), "_first": m, "last": ints[2].copy(), "_last": m,
                         "t_first": times[0].copy(), "_t_first": m, "t_last": times[1].copy(), "_t_last": m}
        info["_event"] = m
        info["recognized"] = act.copy()
        info["_recognized"] = m
        info["new_event"] = ints[3].astype(np.bool_)
        info["_new_event"] = m

    def _sync(self, i: int) -> None:
        super()._sync(i)
        w = self.envs[i]._env
        track = self._slot[i].extra[0]
        t = int(self._t[i])
        w._track = track
        w._latest, w._new = track.latest[t], bool(track.new[t])


def _row(obs, i: int):
    if isinstance(obs, dict):
        return {k: v[i] for k, v in obs.items()}
    return obs[i]


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _only(info: dict[str, Any], n: int, rows: np.ndarray) -> dict[str, Any]:
    """``info`` (vector layout, all streams) with only ``rows`` kept, as `VectorEnv._add_info` builds it."""
    out: dict[str, Any] = {}
    keep = np.zeros(n, np.bool_)
    keep[rows] = True
    for k, v in info.items():
        if k.startswith("_"):
            continue
        if isinstance(v, dict):
            out[k] = _only(v, n, rows)
        elif v.dtype == object:
            arr = np.full(n, None, dtype=object)
            arr[rows] = v[rows]
            out[k] = arr
        else:
            arr = np.zeros_like(v)
            arr[rows] = v[rows]
            out[k] = arr
        out[f"_{k}"] = keep.copy()
    return out
