"""Agents for ``harsim/AssistiveRobot-v1``, from the upper bound down.

Every agent has ``reset()`` and ``act(obs, info) -> action`` (one of
`harsim.envs.env.ACTIONS`) for a `harsim.envs.env.AssistiveRobotV1Env` observation
(`harsim.envs.env.V1Layout`: the recognizer's current shares, a new-answer flag,
the time since that answer, the fall detector's state, the last non-wait
action). Right responses pay once per segment and an alert without a fall
costs -1 per step, so a good agent answers a new recognition once, then waits.

`OracleAgent` (``--agent oracle``)
    Reads the true activity (``info["activity"]``) and gives its response at
    the first frame of each segment (a fall: an alert at the first frame of
    the ``falling`` segment, before the physics onset, which pays 1). Its
    mean return is the best achievable one: the yardstick of the others.
`ReactiveAgent` (``--agent reactive``)
    A rule: when a new answer names an activity with a winning share of at
    least ``threshold`` it gives that activity's response (`harsim.envs.env.RESPONSES`),
    once; it alerts when the fall detector confirms a fall (once per fall: not
    again within the observation's ``max_time_s``, 10 s, of its last alert) or
    when the recognizer itself names ``falling`` with a share of at least
    ``alert_threshold``.
`harsim.agents.policy.PolicyAgent` (``--agent learned``, ``harsim train-agent --algo cem``, the default)
    A response rule of ten parameters (share thresholds, how long an answer
    must last, when to repeat a response, which fall state to alert on)
    learned by the cross-entropy method from the return of training episodes.
`TabularAgent` (``--agent learned`` with a file of ``--algo tabular``)
    Semi-Markov Q-learning over a small discrete state built from the same
    observation (the leading class, even of an ``unknown`` answer; its share
    bin; the fall detector's state; whether the last non-wait action already
    answered that class), deciding at the decision points of
    `harsim.envs.wrappers.DecisionPoints` (a new answer or a change of the fall
    state) and waiting in between, trained from the environment's reward
    alone by ``harsim train-agent --algo tabular``. It starts from the
    reactive rule's choices (optimistic initial values on them) and leaves
    them only for actions tried often enough (a conservative improvement).
`harsim.agents.sb3.SB3Agent` (``--agent sb3``)
    A stable-baselines3 PPO or DQN policy (``harsim train-agent --algo ppo|dqn``;
    the optional extra ``rl``). A DQN acts with a response margin on its
    Q-values (`harsim.agents.sb3.margin_action`), chosen on validation episodes.

`evaluate_agent` runs seeded episodes and measures the return, the fall
detection rate and delay (an alert counts from the first frame of the
``falling`` segment; delay = alert time - physics onset, clipped at 0),
false alarms per hour (alert actions outside a ``falling`` segment) and the
share of segments answered right per activity; ``harsim evaluate-agent``
prints and writes them. Default seeds: evaluation from the test split,
training from the training split (`harsim.envs.seeds`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from recognizer.exits import EXIT_OK, bad_input
from recognizer.files import atomic_savez, atomic_write_json, check_output, json_safe
from recognizer.outputs import json_ours, marked, npz_ours
from recognizer.validate import ModelFileError, int_scalar, json_scalar, read_npz, real_array

from harsim.envs.env import ACTIONS, ALERT, WAIT, AssistiveRobotV1Env, ObservationView, check_duration, response_for
from harsim.agents.policy import PolicyAgent, fit_policy, is_policy_file, policy_episodes
from harsim.envs.pool import scenario_pool
from harsim.agents.sb3 import (META_FORMAT, SB3Agent, check_hyper, check_margin, load_sb3, sb3_meta_path, sb3_zip_path,
                               train_sb3)
from harsim.envs.seeds import TEST, TRAIN, VALIDATION, check_split

AGENT_FORMAT_VERSION = 2
SHARE_BINS = (0.15, 0.3, 0.5)  # share bin edges of the tabular state (0.15: the reactive threshold)
FALLING = "falling"


class OracleAgent:
    """The best achievable agent: the right response at the first frame of each segment.

    It reads ``info["activity"]`` / ``info["response"]`` and ``info["segment"]``
    (the truth), not the observation, so it needs ``info``.
    """

    name = "oracle"

    def __init__(self, classes=None):
        self.classes = None if classes is None else [str(c) for c in classes]
        self._segment = None

    def reset(self) -> None:
        self._segment = None

    def act(self, obs, info: dict | None = None) -> int:
        if info is None or "segment" not in info or "response" not in info:
            raise ValueError("OracleAgent.act needs the env's info (segment, response)")
        if info["segment"] == self._segment:
            return WAIT
        self._segment = info["segment"]
        return ACTIONS.index(info["response"])


class ReactiveAgent:
    """Respond to a new recognised activity once; alert on the fall detector (see the module docstring).

    Parameters
    ----------
    classes : sequence of str
        The recognizer's classes (``env.classes``), in observation order.
    threshold : float, default=0.15 (chosen on validation seeds: 0.0-0.15 beat 0.25 and 0.3 clearly)
        Minimum winning share of an answer to respond to it.
    alert_threshold : float, default=0.5
        Minimum share of a ``falling`` answer of the recognizer itself to alert on it
        (a confirmed fall of the detector alerts whatever the shares).
    """

    name = "reactive"

    def __init__(self, classes, *, threshold: float = 0.15, alert_threshold: float = 0.5, alert_state: int = 2):
        if not (0 <= threshold <= 1 and 0 <= alert_threshold <= 1):
            raise ValueError(f"ReactiveAgent: thresholds must be in [0, 1], got threshold={threshold}, "
                             f"alert_threshold={alert_threshold}")
        if alert_state not in (1, 2):
            raise ValueError(f"ReactiveAgent: alert_state must be 1 (suspected) or 2 (confirmed), got {alert_state!r}")
        self.alert_state = int(alert_state)
        self.classes = [str(c) for c in classes]
        self.threshold, self.alert_threshold = float(threshold), float(alert_threshold)
        self.actions = np.array([ACTIONS.index(response_for(c)) for c in self.classes], dtype=np.int64)
        self._view = ObservationView(len(self.classes))
        self._alerted = False

    def reset(self) -> None:
        self._view.reset()
        self._alerted = False

    def rule(self, label: int, share: float, unknown: bool, fall: int, answered: int) -> int:
        """The rule's action for one decision state (also the prior of `TabularAgent`)."""
        if fall >= self.alert_state:
            return WAIT if answered == ALERT else ALERT
        if label < 0 or unknown:
            return WAIT
        act = int(self.actions[label])
        need = self.alert_threshold if act == ALERT else self.threshold
        if share < need or act == answered:
            return WAIT
        return act

    def act(self, obs, info: dict | None = None) -> int:
        v = self._view
        obs = v.check(obs)
        fall = v.fall_state(obs, v.L)
        if fall >= self.alert_state and not self._alerted:
            self._alerted = True
            v.decision(obs)
            # one alert per fall: a confirmation that comes back while the person gets up (the alarm
            # cleared and returned within the observation's max_time_s of the last alert) is the same fall
            if v.last_action(obs) == ALERT:
                return WAIT
            return ALERT
        if fall == 0:
            self._alerted = False
        if not v.decision(obs):
            return WAIT
        if fall >= self.alert_state:
            return WAIT
        label, share = v.leading(obs)
        a = self.rule(label, share, obs[v.L.unknown] >= 0.5, fall, v.last_action(obs))
        if a == ALERT:
            self._alerted = True
        return a


class TabularAgent:
    """Tabular semi-Markov Q-learning over the v1 observation (see the module docstring).

    State: (leading class or none, share bin of `SHARE_BINS`, fall detector
    state 0/1/2, answered: the recent last non-wait action equals the
    leading class's response, or is an alert while the detector reports a
    fall). The agent decides at decision points (the
    first frame, a new answer, a change of the fall state) and waits in
    between; the reward of a decision is everything the environment pays
    until the next one. ``Q`` has shape (n_states, 5) and starts with an
    optimistic ``prior`` on the reactive rule's choice; updates are sample
    averages (step 1/n, the prior counting as ``prior_count`` visits, at
    least ``alpha``), and the greedy policy leaves the reactive choice only
    for an action tried ``min_visits`` times in that state.
    """

    name = "learned"

    def __init__(self, classes, *, alpha: float = 0.1, gamma: float = 0.9, epsilon: float = 0.2,
                 prior: float = 0.2, prior_count: float = 3.0, min_visits: int = 10, seed: int = 0):
        self.classes = [str(c) for c in classes]
        self.alpha, self.gamma, self.epsilon = float(alpha), float(gamma), float(epsilon)
        n = len(self.classes)
        # leading class (n = none) x share bin x unknown flag x fall state x answered
        self.shape = (n + 1, len(SHARE_BINS) + 1, 2, 3, 2)
        self.Q = np.zeros((int(np.prod(self.shape)), len(ACTIONS)))
        self.N = np.full_like(self.Q, float(prior_count))
        self.prior, self.prior_count, self.min_visits = float(prior), float(prior_count), int(min_visits)
        self.rng = np.random.default_rng(seed)
        self._view = ObservationView(n)
        self._reactive = ReactiveAgent(self.classes)
        self._set_prior(self.prior)

    def _set_prior(self, prior: float) -> None:
        """Optimistic values on the reactive rule's choice: learning starts from that policy."""
        r = self._reactive
        self.default = np.zeros(len(self.Q), dtype=np.int64)
        for idx in np.ndindex(*self.shape):
            c, b, unknown, fall, answered = idx
            label = -1 if c == len(self.classes) else c
            share = 0.0 if b == 0 else SHARE_BINS[b - 1]
            resp = ALERT if fall == 2 else (int(r.actions[label]) if label >= 0 else WAIT)
            act = r.rule(label, share, bool(unknown), fall, resp if answered else -1)
            s = np.ravel_multi_index(idx, self.shape)
            self.Q[s, act] += prior
            self.default[s] = act

    def reset(self) -> None:
        self._view.reset()

    def state(self, obs: np.ndarray) -> int:
        v = self._view
        label, share = v.leading(obs)
        fall = v.fall_state(obs, v.L)
        c = len(self.classes) if label < 0 else label
        b = int(np.searchsorted(SHARE_BINS, share, side="right"))
        resp = ALERT if fall == 2 else (int(self._reactive.actions[label]) if label >= 0 else WAIT)
        last = v.last_action(obs)
        # a recent alert answers any fall state: the alarm that returns while the person gets up is the same fall
        answered = int((resp != WAIT and last == resp) or (fall >= 1 and last == ALERT))
        unknown = int(obs[v.L.unknown] >= 0.5)
        return int(np.ravel_multi_index((c, b, unknown, fall, answered), self.shape))

    def observe(self, obs) -> int | None:
        """The decision state at a decision point, else None."""
        obs = self._view.check(obs)
        if not self._view.decision(obs):
            return None
        return self.state(obs)

    def choose(self, s: int, *, explore: bool = False) -> int:
        """Greedy (or epsilon-greedy when exploring) action; the learned policy leaves the
        reactive rule's action only for an action tried at least ``min_visits`` times."""
        if explore and self.rng.random() < self.epsilon:
            return int(self.rng.integers(len(ACTIONS)))
        q = self.Q[s]
        best = int(np.flatnonzero(q == q.max())[0])
        if not explore and self.N[s, best] - self.prior_count < self.min_visits:
            return int(self.default[s])
        return best

    def act(self, obs, info: dict | None = None) -> int:
        s = self.observe(obs)
        return WAIT if s is None else self.choose(s)

    def learn(self, s: int, a: int, reward: float, s2: int | None) -> None:
        """One semi-Markov update: ``reward`` collected over the decision, next decision ``s2``."""
        target = reward if s2 is None else reward + self.gamma * self.Q[s2].max()
        self.N[s, a] += 1.0
        self.Q[s, a] += max(self.alpha, 1.0 / self.N[s, a]) * (target - self.Q[s, a])

    # -- persistence (a plain .npz, loaded with allow_pickle=False) ----------------------
    def save(self, path) -> Path:
        meta = {"classes": self.classes, "alpha": self.alpha, "gamma": self.gamma, "epsilon": self.epsilon,
                "prior": self.prior, "prior_count": self.prior_count, "min_visits": self.min_visits,
                "shape": list(self.shape), "env": "harsim/AssistiveRobot-v1"}
        return atomic_savez(path, format_version=np.array(AGENT_FORMAT_VERSION), Q=self.Q, N=self.N,
                            meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path) -> "TabularAgent":
        """Read an agent written by `save`: untrusted input, checked before use (no pickle).

        The .npz is read with `recognizer.validate.read_npz`; its keys, format version, the
        ``meta`` JSON (known fields of the right types: classes, learning settings, the state
        shape) and ``Q`` / ``N`` (finite, ``N >= 0``, shape (states, actions) matching the
        classes) are validated. Raises `recognizer.ModelFileError` (a ValueError, one line
        naming the file) or `recognizer.ModelFileNotFoundError` (also a FileNotFoundError).
        """
        f = read_npz(path, what="harsim agent", known=("format_version", "Q", "N", "meta"),
                     scalars=("format_version", "meta"))
        version = int_scalar(f, "format_version", path) if "format_version" in f else None
        if version != AGENT_FORMAT_VERSION:
            hint = " (an AssistiveRobot-v0 agent: retrain it with harsim train-agent)" if version == 1 else ""
            raise ModelFileError(path, f"not a harsim agent file of format {AGENT_FORMAT_VERSION}{hint}")
        meta = json_scalar(f, "meta", path)
        if not isinstance(meta, dict):
            raise ModelFileError(path, f"meta: expected a JSON object, got {type(meta).__name__}")
        unknown = sorted(str(k) for k in meta if k not in _META_CHECKS)
        if unknown:
            raise ModelFileError(path, f"meta: unknown field(s) {unknown}")
        for key, (required, ok, want) in _META_CHECKS.items():
            if key not in meta:
                if required:
                    raise ModelFileError(path, f"meta: missing field {key!r}")
                continue
            if not ok(meta[key]):
                raise ModelFileError(path, f"meta.{key} must be {want}, got {_clip(meta[key])}")
        classes = meta["classes"]
        if len(set(classes)) != len(classes):
            raise ModelFileError(path, "meta.classes holds duplicate names")
        shape = (len(classes) + 1, len(SHARE_BINS) + 1, 2, 3, 2)
        if tuple(meta["shape"]) != shape:
            raise ModelFileError(path, f"meta.shape {meta['shape']} does not match {list(shape)} "
                                       f"({len(classes)} classes)")
        Q = real_array(f, "Q", path, ndim=2)
        N = real_array(f, "N", path, ndim=2)
        want_q = (int(np.prod(shape)), len(ACTIONS))
        for key, arr in (("Q", Q), ("N", N)):
            if arr.shape != want_q:
                raise ModelFileError(path, f"{key} has shape {arr.shape}, expected {want_q} "
                                           f"(states x actions for {len(classes)} classes)")
        if (N < 0).any():
            raise ModelFileError(path, "N holds negative visit counts")
        agent = cls(classes, alpha=meta["alpha"], gamma=meta["gamma"], epsilon=meta["epsilon"],
                    prior=meta.get("prior", 0.2), prior_count=meta["prior_count"], min_visits=meta["min_visits"])
        agent.Q, agent.N = Q, N
        return agent


def _clip(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _real_in(lo: float, hi: float):
    return lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi


#: The fields of a `TabularAgent` file's ``meta``: (required, check, what it must be).
_META_CHECKS = {
    "classes": (True, lambda v: isinstance(v, list) and 1 <= len(v) <= 1000 and all(isinstance(c, str) for c in v),
                "a list of 1 to 1000 class names"),
    "alpha": (True, _real_in(0.0, 1.0), "a number in [0, 1]"),
    "gamma": (True, _real_in(0.0, 1.0), "a number in [0, 1]"),
    "epsilon": (True, _real_in(0.0, 1.0), "a number in [0, 1]"),
    "prior": (False, _real_in(-1e6, 1e6), "a finite number"),
    "prior_count": (True, _real_in(0.0, 1e12), "a finite number >= 0"),
    "min_visits": (True, lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 2**62,
                   "an integer >= 0"),
    "shape": (True, lambda v: isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool)
                                                           for x in v), "a list of integers"),
    "env": (False, lambda v: v == "harsim/AssistiveRobot-v1", '"harsim/AssistiveRobot-v1"'),
}


# --- environment loop ---------------------------------------------------------------

def make_env(model=None, *, duration_s: float = 60.0, split: str = "train", fall_detector="default",
             scenarios=None, **kwargs):
    """A `harsim.envs.env.AssistiveRobotV1Env` (``harsim/AssistiveRobot-v1``) for the agents."""
    return AssistiveRobotV1Env(model=model, duration_s=duration_s, split=split, fall_detector=fall_detector,
                               scenarios=scenarios, **kwargs)


def episode_pool(seeds, *, duration_s: float = 60.0, progress: bool = True, workers: int | None = None):
    """The simulated scenarios of ``seeds`` through `harsim.envs.pool.scenario_pool` (parallel, cached on disk)."""
    return scenario_pool(list(seeds), duration_s=duration_s, progress=progress, workers=workers)


def _reset(env, seed: int, sims, ep: int):
    if sims is None:
        return env.reset(seed=seed + ep)
    return env.reset(seed=seed + ep, options={"simulated": sims[ep % len(sims)]})


def train(env, agent: TabularAgent, episodes: int | None = None, *, frames: int | None = None, seed: int = 0,
          sims=None, progress: bool = True) -> list[float]:
    """Semi-Markov Q-learning over seeded episodes (``seed``, ``seed + 1``, ...; with ``sims``, episode
    k plays ``sims[k % len(sims)]``) until ``episodes`` episodes or ``frames`` 30 Hz frames (the
    episode that reaches the budget stops there). Returns the episode returns."""
    if (episodes is None) == (frames is None):
        raise ValueError("train: give episodes or frames")
    returns: list[float] = []
    used = 0
    bar = tqdm(total=episodes if frames is None else frames, desc="train-agent", unit="ep" if frames is None
               else "frame", disable=not progress, file=sys.stderr)
    ep = 0
    while (episodes is None or ep < episodes) and (frames is None or used < frames):
        obs, _ = _reset(env, seed, sims, ep)
        agent.reset()
        total, done, n = 0.0, False, 0
        pending: tuple[int, int] | None = None  # (state, action) of the open decision
        collected = 0.0
        while not done:
            s = agent.observe(obs)
            a = WAIT
            if s is not None:
                if pending is not None:
                    agent.learn(*pending, collected, s)
                a = agent.choose(s, explore=True)
                pending, collected = (s, a), 0.0
            obs, r, terminated, truncated, _ = env.step(a)
            total += r
            collected += r
            n += 1
            done = terminated or truncated or (frames is not None and used + n >= frames)
        if pending is not None:
            agent.learn(*pending, collected, None)
        used += n
        returns.append(total)
        ep += 1
        bar.update(1 if frames is None else n)
        bar.set_postfix(mean_return=f"{np.mean(returns[-20:]):.2f}")
    bar.close()
    return returns


def evaluate_agent(env, agent, episodes: int, *, seed: int | None = None, sims=None,
                   progress: bool = True) -> dict[str, Any]:
    """Seeded episodes (``seed``, ``seed + 1``, ...; default: the first test seeds; with ``sims``
    episode k plays ``sims[k]``): returns, falls, false alarms, right responses.

    Each ``falling`` segment the episode reaches is one fall. It is detected when
    the agent alerts at any frame of that segment (from its first frame, before
    the physics onset too); the delay is the alert's time minus the physics
    onset, clipped at 0. Every alert outside a ``falling`` segment is a false
    alarm. A segment is answered right when its response was given (for a
    ``wait`` activity: when no other action was).
    """
    seed = TEST.start if seed is None else int(seed)
    returns, delays, falls, detected = [], [], 0, 0
    false_alarms, frames = 0, 0
    per_activity: dict[str, list[int]] = {}
    for ep in tqdm(range(episodes), desc=f"evaluate {agent.name}", unit="ep", disable=not progress,
                   file=sys.stderr):
        obs, info = _reset(env, seed, sims, ep)
        agent.reset()
        total, done = 0.0, False
        segment, seg_activity, seg_actions = info["segment"], info["activity"], set()
        fall_alert = None
        while not done:
            a = int(agent.act(obs, info))
            if a == ALERT:
                if info["activity"] == FALLING:
                    if fall_alert is None:
                        fall_alert = info["time_s"]
                else:
                    false_alarms += 1
            seg_actions.add(a)
            onset = info["segment_fall_onset_s"] if info["activity"] == FALLING else -1.0
            obs, r, terminated, truncated, info2 = env.step(a)
            total += r
            frames += 1
            done = terminated or truncated
            if done or info2["segment"] != segment:
                _score_segment(per_activity, seg_activity, seg_actions)
                if seg_activity == FALLING:
                    falls += 1
                    if fall_alert is not None:
                        detected += 1
                        delays.append(max(0.0, fall_alert - (onset if onset >= 0 else fall_alert)))
                segment, seg_activity, seg_actions = info2["segment"], info2["activity"], set()
                fall_alert = None
            info = info2
        returns.append(total)
    seconds = frames / 30.0
    share = {a: float(np.mean(v)) for a, v in sorted(per_activity.items())}
    return {
        "agent": agent.name,
        "episodes": episodes,
        "seed": seed,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": [float(x) for x in returns],
        "falls": falls,
        "fall_detection_rate": (detected / falls) if falls else float("nan"),
        "fall_delay_median_s": float(np.median(delays)) if delays else float("nan"),
        "false_alarms": false_alarms,
        "false_alarms_per_hour": false_alarms / (seconds / 3600.0) if seconds else float("nan"),
        "correct_response_share": share,
        "correct_response_share_mean": float(np.mean(list(share.values()))) if share else float("nan"),
        "hours": seconds / 3600.0,
    }


def _score_segment(per_activity: dict[str, list[int]], activity: str, actions: set[int]) -> None:
    """A segment is answered right when its response was given (non-wait), or nothing else was."""
    right = ACTIONS.index(response_for(activity))
    ok = right in actions if right != WAIT else actions <= {WAIT}
    per_activity.setdefault(activity, []).append(int(ok))


# --- command line ---------------------------------------------------------------------


def format_metrics(m: dict) -> str:
    margin = f", response margin {m['margin']:g}" if m.get("margin") else ""
    lines = [f"{m['agent']} agent{margin}, {m['episodes']} episodes from seed {m['seed']} ({m['hours']:.2f} h of stream)",
             f"  mean return            {m['mean_return']:8.3f} (sd {m['std_return']:.3f})",
             f"  fall detection rate    {m['fall_detection_rate']:8.3f} over {m['falls']} falls",
             f"  fall delay, median     {m['fall_delay_median_s']:8.2f} s",
             f"  false alarms per hour  {m['false_alarms_per_hour']:8.2f} ({m['false_alarms']} alerts)",
             "  right responses per activity (share of segments):"]
    lines += [f"    {a:<28} {v:6.3f}" for a, v in m["correct_response_share"].items()]
    return "\n".join(lines)


def _seeds_or_error(ap, seed: int, n: int, allowed: tuple[str, ...], what: str) -> None:
    try:
        split = check_split(range(seed, seed + n))
    except ValueError as exc:
        ap.error(f"--seed: {exc}")
    if split not in allowed:
        ap.error(f"--seed: {what} uses seeds of the {' or '.join(allowed)} split, got {split} seeds "
                 f"({seed}..{seed + n - 1})")


TRAIN_HELP = """\
Train an agent on harsim/AssistiveRobot-v1 from the environment's reward alone.
--algo cem: the policy-search agent (harsim.agents.policy): the cross-entropy method learns the ten
parameters of a response rule from the return of --episodes training episodes (default 200; the
budget in frames is episodes x population x iterations, printed); a plain .npz agent file.
--algo tabular: semi-Markov Q-learning of the table (a plain .npz agent file).
--algo ppo|dqn: a stable-baselines3 policy (needs the optional extra: pip install -e '.[rl]');
its agent file is SB3's .zip, which holds pickled objects: load only files you trust. A dqn agent
gives greet / follow / assist only when its Q-value beats wait's by a margin (--margin), chosen after
training on validation episodes unless given.
Budgets count 30 Hz frames (--steps) or episodes; seeds come from the training split."""


def _duration_or_error(ap, duration: float) -> None:
    try:
        check_duration(duration, "--duration")
    except ValueError as exc:
        ap.error(str(exc))


def _margin_or_error(ap, margin, applies: bool, where: str) -> None:
    """A usage error unless ``--margin`` is absent, or given where it ``applies`` and in range."""
    if margin is None:
        return
    if not applies:
        ap.error(f"--margin applies to {where}")
    try:
        check_margin(margin, "--margin")
    except ValueError as exc:
        ap.error(str(exc))


def check_agent_target(out, algo: str, *, force: bool = False) -> None:
    """Refuse (one line) an agent file that harsim train-agent did not write, before training.

    A tabular agent .npz is recognised by its arrays (format_version, Q, N,
    meta), an SB3 .zip by the ``<file>.json`` description beside it (its
    ``format``); that description is a target too.
    """
    what = "harsim train-agent"
    if algo in ("tabular", "cem"):     # either kind of .npz agent may replace the other
        tabular, policy = npz_ours(["format_version", "Q", "N", "meta"]), npz_ours(["format_version", "params",
                                                                                    "meta"])
        check_output(out, force=force, ours=lambda p: tabular(p) or policy(p), what=what)
        return

    def described(meta_path) -> bool:
        try:
            meta = json.loads(Path(meta_path).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(meta, dict) and meta.get("format") == META_FORMAT

    path = sb3_zip_path(out)
    check_output(path, force=force, ours=lambda p: described(sb3_meta_path(p)), what=what)
    check_output(sb3_meta_path(path), force=force, ours=described, what=what)


#: ``--max-wait`` of ``train-agent --algo dqn``: a decision at least every 0.3 s. On 100 validation
#: episodes (seed 1,000,000; 500k frames, 278 scenarios, training seed 0) the DQN returned 2.229
#: with it against 1.938 at the recognizer's answers alone (reactive 2.304, oracle 2.960).
DQN_MAX_WAIT_S = 0.3

#: Validation episodes ``train-agent --algo dqn`` chooses the response margin on (`harsim.agents.sb3.select_margin`).
MARGIN_EPISODES = 30

EVAL_WRITTEN_BY = "harsim evaluate-agent"  # the marker of its --json report
# keys only its report has (reports written before the written_by marker)
EVAL_KEYS = ("agent", "episodes", "mean_return", "fall_detection_rate", "correct_response_share")


#: First validation seed of ``train-agent --select-episodes`` (apart from the 1,000,000... episodes the
#: README's validation figures use).
SELECT_SEED = VALIDATION.start + 500_000


def _validation_score(args, detector, episodes: int):
    """``score(model, margin=0)`` for `harsim.agents.sb3.CheckpointSelector` and the margin choice: the mean
    return of the policy (as `SB3Agent` plays it) on ``episodes`` validation episodes from ``args.select_seed``."""
    sims = episode_pool(range(args.select_seed, args.select_seed + episodes),
                        duration_s=args.duration, progress=not args.quiet)
    env = make_env(args.recognizer, duration_s=args.duration, fall_detector=detector, split="validation")

    def score(model, margin: float = 0.0) -> float:
        agent = SB3Agent(model, env.classes, decision_points=args.decision_points == "on", algo=args.algo,
                         max_wait_s=args.max_wait, margin=margin)
        return evaluate_agent(env, agent, len(sims), seed=args.select_seed, sims=sims,
                              progress=False)["mean_return"]

    return score


def main_train_agent(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harsim train-agent", description=TRAIN_HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=("cem", "tabular", "ppo", "dqn"), default="cem")
    budget = ap.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, default=None, help="budget in env steps = 30 Hz frames")
    budget.add_argument("--episodes", type=int, default=None, help="budget in episodes (default 200 for "
                        "cem and tabular; ppo/dqn default --steps 500000)")
    ap.add_argument("--recognizer", "--model", dest="recognizer", default=None,
                    help="recognizer model (.npz); default: the built-in one (--model is the old spelling)")
    ap.add_argument("--no-fall-detector", action="store_true", help="observe without the fall detector")
    ap.add_argument("--seed", type=int, default=TRAIN.start, help="first training scenario seed (train split)")
    ap.add_argument("--scenarios", type=int, default=None,
                    help="distinct training scenarios (a cached pool; default: one per episode, at most 400)")
    ap.add_argument("--duration", type=float, default=60.0, help="scenario length, s")
    ap.add_argument("--decision-points", choices=("on", "off"), default="on",
                    help="ppo/dqn: one step per recognizer answer (harsim.envs.wrappers.DecisionPoints) or per frame")
    ap.add_argument("--max-wait", type=float, default=None, metavar="S",
                    help="ppo/dqn with decision points: also decide after S seconds without a decision point "
                         "(default: 0.3 for dqn, chosen on validation episodes; none for ppo)")
    ap.add_argument("--hyper", default=None, metavar="JSON",
                    help="ppo/dqn: a JSON object of keyword arguments of the SB3 algorithm, over harsim's "
                         "defaults, e.g. '{\"learning_rate\": 1e-4, \"gamma\": 0.9}' (the file's .json records them)")
    sel = ap.add_argument_group("ppo/dqn checkpoint selection (on validation episodes, never test)")
    sel.add_argument("--select-episodes", type=int, default=0, metavar="N",
                     help="keep the policy with the best mean return on N validation episodes, scored every "
                          "--select-every frames and at the end (default 0: keep the last policy)")
    sel.add_argument("--select-seed", type=int, default=SELECT_SEED,
                     help=f"first validation seed of those episodes (default {SELECT_SEED:,})")
    sel.add_argument("--select-every", type=int, default=50_000, metavar="FRAMES",
                     help="frames between two checks (default 50000)")
    sel.add_argument("--margin", type=float, default=None, metavar="M",
                     help="dqn: the response margin (greet / follow / assist only when its Q-value beats wait's "
                          "by more than M; harsim.agents.sb3.margin_action); default: chosen after training on "
                          "--margin-episodes validation episodes from --select-seed")
    sel.add_argument("--margin-episodes", type=int, default=MARGIN_EPISODES, metavar="N",
                     help=f"dqn: validation episodes the margin is chosen on (default {MARGIN_EPISODES}; "
                          "0: margin 0, the plain argmax)")
    cem = ap.add_argument_group("cem")
    cem.add_argument("--iterations", type=int, default=12, help="cem: iterations (default 12)")
    cem.add_argument("--population", type=int, default=32, help="cem: candidates per iteration (default 32)")
    cem.add_argument("--elite", type=int, default=6, help="cem: candidates kept per iteration (default 6)")
    ap.add_argument("--out", default=None, help="agent file (default out/agent.npz, out/agent-<algo>.zip)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--force", action="store_true", help="overwrite --out even if it is not an agent file "
                                                       "harsim train-agent wrote")
    args = ap.parse_args(argv)
    if args.steps is not None and args.steps < 1 or args.episodes is not None and args.episodes < 1:
        ap.error("--steps / --episodes must be >= 1")
    if args.algo == "cem":
        if args.steps is not None:
            ap.error("--algo cem takes --episodes (its budget in frames is episodes x population x iterations)")
        if not (args.iterations >= 1 and args.population >= 2 and 1 <= args.elite <= args.population):
            ap.error("--iterations must be >= 1, --population >= 2 and --elite in 1..population")
    _duration_or_error(ap, args.duration)
    if args.select_episodes < 0 or args.select_every < 1:
        ap.error("--select-episodes must be >= 0 and --select-every >= 1")
    if args.select_episodes and args.algo not in ("ppo", "dqn"):
        ap.error("--select-episodes applies to --algo ppo and dqn")
    _margin_or_error(ap, args.margin, args.algo == "dqn", "--algo dqn")
    if args.margin_episodes < 0:
        ap.error("--margin-episodes must be >= 0")
    choose_margin = args.algo == "dqn" and args.margin is None and args.margin_episodes > 0
    if choose_margin:
        _seeds_or_error(ap, args.select_seed, args.margin_episodes, ("validation",), "margin choice")
    hyper = None
    if args.hyper is not None:
        if args.algo not in ("ppo", "dqn"):
            ap.error("--hyper applies to --algo ppo and dqn")
        try:
            hyper = json.loads(args.hyper)
        except json.JSONDecodeError as exc:
            ap.error(f"--hyper is not JSON: {exc}")
        if not isinstance(hyper, dict) or not all(isinstance(k, str) and k.isidentifier() for k in hyper):
            ap.error("--hyper must be a JSON object of keyword arguments (names -> values)")
        try:
            check_hyper(args.algo, hyper)     # before any scenario is simulated
        except ImportError as exc:
            return bad_input("harsim train-agent", exc)
        except ValueError as exc:
            ap.error(str(exc))
    if args.select_episodes:
        _seeds_or_error(ap, args.select_seed, args.select_episodes, ("validation",), "checkpoint selection")
    if args.max_wait is None and args.algo == "dqn" and args.decision_points == "on":
        args.max_wait = DQN_MAX_WAIT_S
    fpe = int(round(args.duration * 30))
    if args.episodes is None and args.steps is None:
        if args.algo in ("tabular", "cem"):
            args.episodes = 200
        else:
            args.steps = 500_000
    n_eps = args.episodes if args.episodes is not None else -(-args.steps // fpe)
    n_pool = args.scenarios if args.scenarios is not None else min(n_eps, 400)
    if n_pool < 1:
        ap.error("--scenarios must be >= 1")
    _seeds_or_error(ap, args.seed, n_pool, ("train",), "training")
    out = args.out or ("out/agent.npz" if args.algo == "tabular" else f"out/agent-{args.algo}.zip")
    detector = None if args.no_fall_detector else "default"
    try:
        check_agent_target(out, args.algo, force=args.force)
        if args.recognizer is not None:     # a bad model file is refused before any scenario is simulated
            from harsim.envs.keypose_model import resolve_model  # heavy: sklearn and pandas (recognizer.model, harsim.datasets.generate)

            resolve_model(args.recognizer)
        sims = episode_pool(range(args.seed, args.seed + n_pool), duration_s=args.duration,
                            progress=not args.quiet)
        if args.algo == "cem":
            env = make_env(args.recognizer, duration_s=args.duration, fall_detector=detector)
            episodes = policy_episodes(env, [sims[k % len(sims)] for k in range(args.episodes)],
                                       progress=not args.quiet)
            agent, info = fit_policy(episodes, env.classes, iterations=args.iterations, population=args.population,
                                     elite=args.elite, seed=args.seed, progress=not args.quiet)
            path = agent.save(out)
            print(f"trained by the cross-entropy method: {info['iterations']} iterations x {info['population']} "
                  f"candidates on {info['episodes']} episodes ({info['frames']:,} frames played); mean return "
                  f"of the start rule {info['start_return']:.3f}, "
                  f"best {info['train_return']:.3f}; wrote {path}")
            print("  " + ", ".join(f"{k}={v:.3g}" for k, v in asdict(agent.params).items()))
        elif args.algo == "tabular":
            env = make_env(args.recognizer, duration_s=args.duration, fall_detector=detector, scenarios=sims)
            agent = TabularAgent(env.classes, seed=args.seed)
            returns = train(env, agent, args.episodes, frames=args.steps, seed=args.seed, sims=sims,
                            progress=not args.quiet)
            path = agent.save(out)
            k = max(1, len(returns) // 5)
            print(f"trained {len(returns)} episodes: mean return first {k} {np.mean(returns[:k]):.3f}, "
                  f"last {k} {np.mean(returns[-k:]):.3f}; wrote {path}")
        else:
            frames = args.steps if args.steps is not None else args.episodes * fpe
            select = None
            if args.select_episodes:
                select = (args.select_every, _validation_score(args, detector, args.select_episodes))
            margin_score = _validation_score(args, detector, args.margin_episodes) if choose_margin else None
            path, used = train_sb3(args.algo, frames, sims=sims, recognizer=args.recognizer, out=out,
                                   seed=args.seed, fall_detector=detector,
                                   decision_points=args.decision_points == "on", duration_s=args.duration,
                                   progress=not args.quiet, max_wait_s=args.max_wait, select=select,
                                   hyper=hyper, margin=args.margin or 0.0, margin_score=margin_score)
            print(f"trained {args.algo} for {used} frames over {n_pool} scenarios; wrote {path}")
            meta = json.loads(sb3_meta_path(path).read_text())
            if "margin_selection" in meta:
                print(f"  response margin {meta['margin']:g}, chosen on {args.margin_episodes} validation episodes "
                      "(margin: mean return) " + ", ".join(f"{m:g}: {r:.3f}" for m, r in meta["margin_selection"]))
    except (ValueError, OSError, ImportError) as exc:  # a bad model or output path, an extra not installed
        return bad_input("harsim train-agent", exc)
    return EXIT_OK


EVAL_HELP = """\
Seeded episodes of harsim/AssistiveRobot-v1 with one agent: mean return, fall detection rate and
median delay (an alert counts from the start of the falling segment), false alarms per hour, the
share of segments answered right per activity. Seeds default to the test split.
--agent sb3 loads a stable-baselines3 .zip: SB3 files hold pickled objects (unpickled on load),
so load only agent files you trust; the project's own files (.npz) never unpickle."""


def load_agent(kind: str, path, classes):
    """The agent ``kind`` (oracle / reactive / learned / sb3), from ``path`` where it needs a file.

    A learned agent's .npz (a policy-search agent, `harsim.agents.policy.PolicyAgent`, or a
    `TabularAgent`) is validated in full by its loader; an sb3 .zip is a pickle
    that stable-baselines3 unpickles (`harsim.agents.sb3.load_sb3` says so on stderr). A bad file raises
    `recognizer.ModelFileError` (a ValueError) naming it, also when its classes differ from
    ``classes``."""
    if kind == "oracle":
        return OracleAgent(classes)
    if kind == "reactive":
        return ReactiveAgent(classes)
    if kind == "learned":
        path = path or "out/agent.npz"
        agent = PolicyAgent.load(path) if is_policy_file(path) else TabularAgent.load(path)
    elif kind == "sb3":
        if not path:
            raise ValueError("--agent sb3 needs --model FILE (from harsim train-agent --algo ppo|dqn)")
        agent = load_sb3(path)
    else:
        raise ValueError(f"unknown agent {kind!r}")
    if agent.classes != [str(c) for c in classes]:
        raise ModelFileError(path, f"trained for classes {agent.classes}, the recognizer has {list(classes)}")
    return agent


def main_evaluate_agent(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harsim evaluate-agent", description=EVAL_HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", choices=("oracle", "reactive", "learned", "sb3"), required=True)
    ap.add_argument("--model", default=None, help="the agent file: learned .npz (default out/agent.npz) or "
                                                  "sb3 .zip (a pickle, see above)")
    ap.add_argument("--recognizer", default=None, help="recognizer model (.npz); default: the built-in one")
    ap.add_argument("--no-fall-detector", action="store_true", help="observe without the fall detector")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=TEST.start, help="first episode seed (default: the test split)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--margin", type=float, default=None, metavar="M",
                    help="sb3 dqn agents: act with this response margin instead of the file's "
                         "(harsim.agents.sb3.margin_action; 0: the plain argmax)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--force", action="store_true",
                    help="overwrite --json even if harsim evaluate-agent did not write it")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    _margin_or_error(ap, args.margin, args.agent == "sb3", "--agent sb3")
    _duration_or_error(ap, args.duration)
    _seeds_or_error(ap, args.seed, args.episodes, ("train", "validation", "test"), "evaluation")
    if args.agent == "sb3" and not args.model:
        return bad_input("harsim evaluate-agent", "--agent sb3 needs --model FILE (from harsim train-agent --algo "
                                                  "ppo|dqn)")
    try:
        if args.json:
            check_output(args.json, force=args.force, ours=json_ours(EVAL_WRITTEN_BY, EVAL_KEYS),
                         what=EVAL_WRITTEN_BY)
        # the model files first: a bad one is refused before any scenario is simulated
        env = make_env(args.recognizer, duration_s=args.duration,
                       fall_detector=None if args.no_fall_detector else "default")
        agent = load_agent(args.agent, args.model, env.classes)
        if args.margin is not None:
            try:
                agent.margin = args.margin              # SB3Agent refuses a margin for a ppo agent
            except ValueError as exc:
                raise ValueError(f"{args.model}: --{exc}") from None
        sims = episode_pool(range(args.seed, args.seed + args.episodes), duration_s=args.duration,
                            progress=not args.quiet)
        metrics = evaluate_agent(env, agent, args.episodes, seed=args.seed, sims=sims, progress=not args.quiet)
        if getattr(agent, "algo", None) == "dqn":
            metrics["margin"] = agent.margin
    except (ValueError, OSError, ImportError) as exc:  # a bad agent / model file or output path
        return bad_input("harsim evaluate-agent", exc)
    print(format_metrics(metrics))
    if args.json:
        atomic_write_json(args.json, marked(json_safe(metrics), EVAL_WRITTEN_BY))
        print(f"wrote {args.json}")
    return EXIT_OK
