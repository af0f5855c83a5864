"""The policy-search agent: a ten-parameter response rule whose parameters are learned from the env's return.

`PolicyAgent` (``--agent learned`` with a file from ``harsim train-agent
--algo cem``) acts on every frame of ``harsim/AssistiveRobot-v1`` by the
rule of `PolicyParams`: give the response of the recognised activity once
the answer is confident (share threshold per response) and has lasted
``hold_s``; give it again after ``gap_*_s`` or at once when another class
asks for the same response (sitting down, then standing up: two assists);
alert once per fall on the detector's suspected or confirmed state, or on
the recognizer's own confident ``falling`` answer. The rule's numbers are
not set by hand: `fit_policy` finds them with the cross-entropy method
(Rubinstein 1999; the policy search of Szita and Lorincz 2006), maximising
the mean return on training episodes, starting from the reactive rule.

Training replays the episodes instead of stepping the env: an agent's
actions change neither the recognizer's answers nor the fall detector, only
the observation's last-action columns, which this agent does not read (it
keeps its own), and the reward is a fixed function of the actions and the
episode's truth (`harsim.envs._reward_kernels`, the env's table). So each
training episode's observations are computed once
(`AssistiveRobotV1Env.observations`) and every candidate is played on them
by one numba kernel (`harsim.agents._policy_kernels.population_returns`); the
returns equal stepping the env (tested) and the frames so played are
counted as the training budget.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from recognizer.files import atomic_savez
from recognizer.outputs import npz_ours
from recognizer.validate import ModelFileError, int_scalar, json_scalar, read_npz, real_array

from harsim.agents import _policy_kernels as K
from harsim.envs.actions import ACTIONS, response_for
from harsim.envs.env import ObservationView, V1Layout

__all__ = ["PolicyParams", "PolicyAgent", "PolicyEpisodes", "policy_inputs", "policy_episodes", "fit_policy",
           "POLICY_FORMAT_VERSION", "is_policy_file"]

POLICY_FORMAT_VERSION = 1
AGENT_KIND = "policy-search"
ALERT_GAP_S = 10.0          # no second alert within this time (one alert per fall, as the reactive rule)


@dataclass(frozen=True)
class PolicyParams:
    """The rule's parameters (the slots of `harsim.agents._policy_kernels`, in this order).

    threshold_* : minimum winning share of the current answer to greet / follow / assist.
    gap_*_s : seconds before the same response is given again (a right response pays once per
        segment, a wrong one costs per step: repeating trades one against the other).
    repeat_on_change : give a response again at once when another class asks for it.
    alert_on_suspected : alert on the fall detector's suspected state (else on the confirmed one).
    falling_share : minimum share of the recognizer's own ``falling`` answer to alert on it (> 1: never).
    hold_s : seconds the current answer must have lasted before it is answered (filters flicker).
    """

    threshold_greet: float = 0.15
    threshold_follow: float = 0.15
    threshold_assist: float = 0.15
    gap_greet_s: float = 10.0
    gap_follow_s: float = 10.0
    gap_assist_s: float = 10.0
    repeat_on_change: float = 0.0
    alert_on_suspected: float = 0.0
    falling_share: float = 0.5
    hold_s: float = 0.0

    #: The box every parameter must lie in (files are checked against it) and the one searched.
    LIMITS = {"threshold": (0.0, 1.0), "gap": (0.0, 60.0), "flag": (0.0, 1.0), "falling_share": (0.0, 2.0),
              "hold_s": (0.0, 10.0)}
    #: ``falling_share`` is searched from 0.5 (the reactive rule's setting) up: on 100 validation
    #: episodes an alert on a weaker ``falling`` answer (0.34, as the search found with 0.3 allowed)
    #: raised 2 false alarms in 1.7 h for +0.002 of mean return.
    SEARCH = {"threshold": (0.0, 0.6), "gap": (0.1, 10.0), "flag": (0.0, 1.0), "falling_share": (0.5, 1.01),
              "hold_s": (0.0, 2.0)}

    @staticmethod
    def _group(name: str) -> str:
        if name.startswith("threshold"):
            return "threshold"
        if name.startswith("gap"):
            return "gap"
        if name in ("repeat_on_change", "alert_on_suspected"):
            return "flag"
        return name

    @classmethod
    def bounds(cls, which: str = "LIMITS") -> tuple[np.ndarray, np.ndarray]:
        box = getattr(cls, which)
        lo = np.array([box[cls._group(f.name)][0] for f in fields(cls)])
        hi = np.array([box[cls._group(f.name)][1] for f in fields(cls)])
        return lo, hi

    def __post_init__(self) -> None:
        lo, hi = self.bounds()
        for f, a, b in zip(fields(self), lo, hi):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(v) or not a <= v <= b:
                raise ValueError(f"PolicyParams.{f.name} must be a number in [{a:g}, {b:g}], got {v!r}")

    def array(self) -> np.ndarray:
        return np.array([float(getattr(self, f.name)) for f in fields(self)], dtype=np.float64)

    @classmethod
    def from_array(cls, a) -> "PolicyParams":
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (K.N_PARAMS,):
            raise ValueError(f"PolicyParams: expected {K.N_PARAMS} values, got shape {a.shape}")
        return cls(**{f.name: float(v) for f, v in zip(fields(cls), a)})


assert len(fields(PolicyParams)) == K.N_PARAMS


def policy_inputs(obs: np.ndarray, layout: V1Layout, max_time_s: float = 10.0):
    """What the rule reads from v1 observations (rows of ``obs``): (leading class or -1, its share,
    unknown, seconds since the current answer, fall state 0/1/2), one array each."""
    obs = np.asarray(obs)
    sh = obs[:, layout.shares]
    has = sh.sum(axis=1) > 0
    lead = np.where(has, sh.argmax(axis=1), -1).astype(np.int64)
    share = np.where(has, sh.max(axis=1), 0.0).astype(np.float64)
    unknown = obs[:, layout.unknown] >= 0.5
    since = obs[:, layout.since].astype(np.float64) * float(max_time_s)
    fall = np.where(obs[:, layout.confirmed] >= 0.5, 2, np.where(obs[:, layout.suspected] >= 0.5, 1, 0))
    return lead, share, unknown, since, fall.astype(np.int64)


def _responses(classes) -> np.ndarray:
    return np.array([ACTIONS.index(response_for(str(c))) for c in classes], dtype=np.int64)


class PolicyAgent:
    """The rule of `PolicyParams` on ``harsim/AssistiveRobot-v1`` observations (see the module docstring)."""

    name = "learned"

    def __init__(self, classes, params: PolicyParams | None = None, *, fps: float = 30.0,
                 max_time_s: float = 10.0, training: dict | None = None):
        self.classes = [str(c) for c in classes]
        self.params = params if params is not None else PolicyParams()
        if not (math.isfinite(fps) and fps > 0 and math.isfinite(max_time_s) and max_time_s > 0):
            raise ValueError(f"PolicyAgent: fps and max_time_s must be > 0, got {fps!r}, {max_time_s!r}")
        self.fps, self.max_time_s = float(fps), float(max_time_s)
        self.training = dict(training or {})
        self._view = ObservationView(len(self.classes))
        self.layout = self._view.L
        self._response = _responses(self.classes)
        self._p = self.params.array()
        self._gap = int(round(ALERT_GAP_S * self.fps))
        self._state = np.empty(K.STATE_SIZE, np.int64)
        self.reset()

    def reset(self) -> None:
        K.policy_reset(self._state)

    def act(self, obs, info: dict | None = None) -> int:
        obs = self._view.check(obs)
        lead, share, unknown, since, fall = policy_inputs(obs[None], self.layout, self.max_time_s)
        return int(K.policy_step(self._state, lead[0], share[0], unknown[0], since[0], fall[0], self._response,
                                 self._p, self.fps, self._gap))

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """The actions of a whole episode's observations (rows from a reset), as `act` gives them."""
        lead, share, unknown, since, fall = policy_inputs(obs, self.layout, self.max_time_s)
        return K.policy_run(lead, share, unknown, since, fall, self._response, self._p, self.fps, self._gap)

    # -- persistence (a plain .npz, loaded with allow_pickle=False) ----------------------
    def save(self, path) -> Path:
        meta = {"agent": AGENT_KIND, "classes": self.classes, "fps": self.fps, "max_time_s": self.max_time_s,
                "params": asdict(self.params), "training": self.training, "env": "harsim/AssistiveRobot-v1"}
        return atomic_savez(path, format_version=np.array(POLICY_FORMAT_VERSION), params=self._p,
                            meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path) -> "PolicyAgent":
        """Read an agent written by `save`: untrusted input, checked before use (no pickle).

        Keys, format version, the ``meta`` JSON (agent kind, classes, fps, max_time_s) and
        ``params`` (10 finite numbers inside `PolicyParams.LIMITS`) are validated. Raises
        `recognizer.ModelFileError` (a ValueError, one line naming the file) or
        `recognizer.ModelFileNotFoundError`.
        """
        f = read_npz(path, what="harsim agent", known=("format_version", "params", "meta"),
                     scalars=("format_version", "meta"))
        for key in ("format_version", "params", "meta"):
            if key not in f:
                raise ModelFileError(path, f"not a policy-search agent file: no {key!r}")
        if int_scalar(f, "format_version", path) != POLICY_FORMAT_VERSION:
            raise ModelFileError(path, f"not a policy-search agent file of format {POLICY_FORMAT_VERSION}")
        meta = json_scalar(f, "meta", path)
        if not isinstance(meta, dict) or meta.get("agent") != AGENT_KIND:
            raise ModelFileError(path, f'meta: expected a JSON object with "agent": "{AGENT_KIND}"')
        unknown = sorted(str(k) for k in meta if k not in ("agent", "classes", "fps", "max_time_s", "params",
                                                           "training", "env"))
        if unknown:
            raise ModelFileError(path, f"meta: unknown field(s) {unknown}")
        classes = meta.get("classes")
        if not (isinstance(classes, list) and 1 <= len(classes) <= 1000 and all(isinstance(c, str) for c in classes)
                and len(set(classes)) == len(classes)):
            raise ModelFileError(path, "meta.classes must be a list of 1 to 1000 distinct class names")
        for key in ("fps", "max_time_s"):
            v = meta.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 < v <= 1e4):
                raise ModelFileError(path, f"meta.{key} must be a number in (0, 10000], got {v!r}")
        if not isinstance(meta.get("training", {}), dict):
            raise ModelFileError(path, "meta.training must be a JSON object")
        p = real_array(f, "params", path, ndim=1)
        try:
            params = PolicyParams.from_array(p)
        except ValueError as exc:
            raise ModelFileError(path, f"params: {exc}") from None
        return cls(classes, params, fps=float(meta["fps"]), max_time_s=float(meta["max_time_s"]),
                   training=meta.get("training", {}))


def is_policy_file(path) -> bool:
    """Whether the agent .npz ``path`` holds a policy-search agent (its ``params`` array), from the
    archive's member names only (any problem with the file is left to the loader to report)."""
    return npz_ours(["format_version", "params", "meta"])(Path(path))


# --- training --------------------------------------------------------------------------

@dataclass
class PolicyEpisodes:
    """Training episodes as the kernels read them: per-frame arrays of all episodes, concatenated."""

    starts: np.ndarray      # (E + 1,) first frame of each episode
    lead: np.ndarray
    share: np.ndarray
    unknown: np.ndarray
    since: np.ndarray
    fall: np.ndarray
    resp: np.ndarray
    seg: np.ndarray
    onset: np.ndarray
    n_segments: np.ndarray  # (E,)
    timeout: np.ndarray     # (E,)
    decay: np.ndarray       # (E,)
    table: np.ndarray
    fps: float
    max_time_s: float

    @property
    def n_episodes(self) -> int:
        return len(self.starts) - 1


def policy_episodes(env, sims, *, progress: bool = False) -> PolicyEpisodes:
    """Each scenario of ``sims`` reset on ``env`` (an `AssistiveRobotV1Env`), its observations and
    reward truth kept (`AssistiveRobotV1Env.observations`, `ActivityStreamEnv.reward_arrays`)."""
    parts: dict[str, list] = {k: [] for k in ("lead", "share", "unknown", "since", "fall", "resp", "seg", "onset")}
    starts, nseg, timeout, decay, table, fps = [0], [], [], [], None, None
    for sim in tqdm(list(sims), desc="episodes", unit="ep", disable=not progress, file=sys.stderr):
        env.reset(options={"simulated": sim})
        inputs = policy_inputs(env.observations(), env.layout, env.max_time_s)
        ra = env.stream.reward_arrays()
        for k, v in zip(("lead", "share", "unknown", "since", "fall"), inputs):
            parts[k].append(v)
        parts["resp"].append(ra.resp)
        parts["seg"].append(ra.seg)
        parts["onset"].append(ra.onset)
        starts.append(starts[-1] + len(ra.resp))
        nseg.append(ra.n_segments)
        timeout.append(ra.timeout)
        decay.append(ra.decay)
        if table is not None and not np.array_equal(table, ra.table) or fps is not None and fps != env.fps:
            raise ValueError("policy_episodes: every episode must share one reward table and frame rate")
        table, fps = ra.table, float(env.fps)
    if table is None:
        raise ValueError("policy_episodes: no scenarios")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return PolicyEpisodes(np.array(starts, np.int64), **cat, n_segments=np.array(nseg, np.int64),
                          timeout=np.array(timeout, np.int64), decay=np.array(decay, np.float64), table=table,
                          fps=fps, max_time_s=float(env.max_time_s))


def population_returns(params: np.ndarray, episodes: PolicyEpisodes, classes) -> tuple[np.ndarray, int]:
    """(returns (candidates, episodes), frames played) of each row of ``params`` on ``episodes``."""
    e = episodes
    return K.population_returns(np.ascontiguousarray(params, np.float64), e.starts, e.lead, e.share, e.unknown,
                                e.since, e.fall, e.resp, e.seg, e.onset, e.n_segments, _responses(classes),
                                e.timeout, e.table, e.decay, e.fps, int(round(ALERT_GAP_S * e.fps)))


def fit_policy(episodes: PolicyEpisodes, classes, *, iterations: int = 12, population: int = 32,
               elite: int = 6, seed: int = 0, init: PolicyParams | None = None,
               progress: bool = True) -> tuple[PolicyAgent, dict[str, Any]]:
    """The cross-entropy method over `PolicyParams` (inside ``PolicyParams.SEARCH``), maximising the
    mean return on ``episodes``; deterministic given ``seed``.

    Each iteration draws ``population`` candidates from a Gaussian (the first is its mean), plays
    them all on every episode and refits mean and spread to the ``elite`` best (the spread kept
    at least 2% of each range). It starts at ``init`` (default: the reactive rule's settings).
    Returns the agent of the best candidate seen and a history (per iteration: best and mean
    return, the mean parameters; the frames played in all).
    """
    if not (iterations >= 1 and population >= 2 and 1 <= elite <= population):
        raise ValueError(f"fit_policy: need iterations >= 1, population >= 2 and 1 <= elite <= population, "
                         f"got {iterations}, {population}, {elite}")
    lo, hi = PolicyParams.bounds("SEARCH")
    rng = np.random.default_rng(seed)
    mu = np.clip((init or PolicyParams()).array(), lo, hi)
    sd = (hi - lo) / 3.0
    best_score, best = -math.inf, mu.copy()
    history: list[dict[str, Any]] = []
    frames = 0
    bar = tqdm(range(iterations), desc="train-agent (cem)", unit="it", disable=not progress, file=sys.stderr)
    for it in bar:
        cand = np.clip(mu + sd * rng.standard_normal((population, len(mu))), lo, hi)
        cand[0] = mu
        R, n = population_returns(cand, episodes, classes)
        frames += int(n)
        score = R.mean(axis=1)
        if it == 0:
            start_score = float(score[0])
        order = np.argsort(-score, kind="stable")
        if score[order[0]] > best_score:
            best_score, best = float(score[order[0]]), cand[order[0]].copy()
        top = cand[order[:elite]]
        mu = top.mean(axis=0)
        sd = np.maximum(top.std(axis=0), 0.02 * (hi - lo))
        history.append({"iteration": it, "best_return": float(score[order[0]]), "mean_return": float(score.mean()),
                        "mean_params": [float(v) for v in mu]})
        bar.set_postfix(best=f"{best_score:.3f}")
    bar.close()
    info = {"algo": "cem", "iterations": iterations, "population": population, "elite": elite, "seed": seed,
            "episodes": episodes.n_episodes, "frames": frames, "start_return": start_score,
            "train_return": best_score, "history": history}
    agent = PolicyAgent(classes, PolicyParams.from_array(best), fps=episodes.fps, max_time_s=episodes.max_time_s,
                        training={k: v for k, v in info.items() if k != "history"})
    return agent, info
