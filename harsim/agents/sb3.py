"""stable-baselines3 agents on ``harsim/AssistiveRobot-v1`` (the optional extra ``rl``).

``pip install -e '.[rl]'`` brings stable-baselines3 and a CPU torch; nothing
else in harsim imports this module, so the rest works (and tests) without it.

`train_sb3` trains PPO or DQN (``MlpPolicy``) on
`harsim.envs.env.AssistiveRobotV1Env` over a pool of training scenarios, by
default behind `harsim.envs.wrappers.DecisionPoints` (one step per recognizer
answer). The budget counts 30 Hz frames whatever the wrapper (`FrameBudget`
reads the wrapper's ``info["frames"]``). `load_sb3` gives an `SB3Agent` for
`harsim.agents.agents.evaluate_agent`; at evaluation the agent acts at the same
decision points it was trained on and waits in between.

A DQN acts with a **response margin** (`margin_action`): greet, follow or
assist only when its Q-value beats wait's by more than ``margin``; alert
and wait are the plain argmax. The margin is not learned by SB3: `train_sb3`
chooses it after training on validation episodes (``select_margin``) and
records it. Why: the DQN's Q-values of a response and of waiting differ by a
few hundredths where it is unsure, so the plain argmax answers again and
again (-0.1 each) where the recognizer's answer flickers. On 60 validation
episodes (seeds 1,000,000-1,000,059; oracle 3.100, reactive 2.322) two DQNs
(training seeds 0 and 1) returned 1.899 / 2.248 with the argmax and 2.694 /
2.797 with margin 0.2: the right responses stayed (156 -> 155 and 156 -> 153),
the wrong ones fell from 564 to 90 and from 422 to 65.

Files: the policy is SB3's ``.zip`` (``model.save``) and a small JSON beside it
(``<file>.json``: algorithm, classes, decision points, margin, frames trained). **An
SB3 .zip holds pickled Python objects (cloudpickle) that are unpickled on
load: load only agent files you trust.** The project's own formats (.npz
models and agents) are read with ``allow_pickle=False``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from recognizer.files import atomic_write_json
from recognizer.validate import ModelFileError, ModelFileNotFoundError, read_json_file

from harsim.envs.actions import ASSIST, FOLLOW, GREET
from harsim.envs.env import ACTIONS, WAIT, AssistiveRobotV1Env, ObservationView, V1Layout

__all__ = ["SB3Agent", "check_hyper", "check_margin", "margin_action", "select_margin", "MARGIN_GRID", "MAX_MARGIN",
           "train_sb3", "load_sb3", "FrameBudget", "require_sb3", "ALGOS", "PICKLE_NOTICE", "META_FORMAT",
           "sb3_meta_path", "sb3_zip_path"]

ALGOS = ("ppo", "dqn")
META_FORMAT = 1
#: The margins `select_margin` tries (`margin_action`); the largest allowed in a file is `MAX_MARGIN`.
MARGIN_GRID = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)
MAX_MARGIN = 1.0
_HELD_BACK = (GREET, FOLLOW, ASSIST)       # the responses the margin holds back (never alert)


def check_margin(margin, name: str = "margin") -> float:
    """``margin`` as a float, or ValueError naming ``name`` unless it is a finite number in [0, `MAX_MARGIN`]."""
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin) \
            or not 0.0 <= margin <= MAX_MARGIN:
        raise ValueError(f"{name} must be a number in [0, {MAX_MARGIN:g}], got {margin!r}")
    return float(margin)


def margin_action(q, margin: float) -> int:
    """The action for Q-values ``q`` (one per `ACTIONS`) under a response margin: the argmax, except
    that a greet, follow or assist whose value does not beat wait's by more than ``margin`` becomes
    wait. Alert is never held back (a missed fall costs far more than a response)."""
    a = int(np.argmax(q))
    if a in _HELD_BACK and not q[a] - q[WAIT] > margin:
        return WAIT
    return a


def require_sb3():
    """The stable_baselines3 module, or ImportError saying how to install the extra."""
    try:
        import stable_baselines3  # optional extra: rl
    except ImportError as exc:
        raise ImportError("stable-baselines3 is not installed: pip install -e '.[rl]' (the optional extra "
                          f"'rl': stable-baselines3 with a CPU torch) ({exc})") from None
    return stable_baselines3


def sb3_meta_path(path: Path) -> Path:
    """The JSON description written beside an SB3 agent file (``agent.zip.json``)."""
    return path.with_name(path.name + ".json")


def sb3_zip_path(path) -> Path:
    """The file SB3 writes for ``path`` (it appends ``.zip`` when missing)."""
    p = Path(path)
    return p if p.suffix == ".zip" else p.with_name(p.name + ".zip")


class SB3Agent:
    """A trained SB3 policy as a harsim agent (``reset`` / ``act(obs, info)``).

    ``margin`` (DQN only, > 0): act by `margin_action` on the Q-network's values instead of
    SB3's argmax (``model.predict``); 0 is SB3's own choice."""

    name = "sb3"

    def __init__(self, model, classes, *, decision_points: bool = True, algo: str = "ppo",
                 max_wait_s: float | None = None, fps: float = 30.0, margin: float = 0.0):
        self.model, self.classes = model, [str(c) for c in classes]
        self.decision_points, self.algo = bool(decision_points), str(algo)
        self.margin = margin
        self.max_wait_s = max_wait_s
        self._limit = math.inf if max_wait_s is None else float(max_wait_s) * fps
        self._view = ObservationView(len(self.classes))
        self._waited = 0

    def reset(self) -> None:
        self._view.reset()
        self._waited = 0

    def act(self, obs, info=None) -> int:
        """The policy's action at the decision points of `harsim.envs.wrappers.DecisionPoints` (the same
        ``max_wait_s``) it was trained with, ``wait`` in between."""
        obs = self._view.check(obs)
        if self.decision_points:
            self._waited += 1
            point = self._view.decision(obs) or self._waited >= self._limit
            if not point:
                return 0
            self._waited = 0
        if self.margin:
            return margin_action(self.q_values(obs), self.margin)
        action, _ = self.model.predict(obs, deterministic=True)
        return int(action)

    @property
    def margin(self) -> float:
        """The response margin (`margin_action`; 0: SB3's own argmax). Set it to change how a DQN acts."""
        return self._margin

    @margin.setter
    def margin(self, value) -> None:
        value = check_margin(value)
        if value and self.algo != "dqn":
            raise ValueError(f"margin applies to dqn agents (Q-values), not {self.algo}")
        self._margin = value

    def q_values(self, obs) -> np.ndarray:
        """The DQN's Q-values (one per action) for one observation."""
        import torch  # optional extra: rl

        with torch.no_grad():
            t, _ = self.model.policy.obs_to_tensor(np.asarray(obs))
            return self.model.q_net(t).cpu().numpy()[0]



def FrameBudget(frames: int, progress: bool = False):
    """An SB3 callback that stops training once ``frames`` 30 Hz frames were played (summed over
    the vectorised envs; a `DecisionPoints` step counts its ``info["frames"]``, a plain step 1)."""
    from stable_baselines3.common.callbacks import BaseCallback  # optional extra: rl

    class _Budget(BaseCallback):
        def __init__(self):
            super().__init__()
            self.frames = 0
            self.budget = int(frames)
            self._bar = None

        def _on_training_start(self) -> None:
            if progress:
                self._bar = tqdm(total=self.budget, desc="train-agent", unit="frame", file=sys.stderr)

        def _on_step(self) -> bool:
            n = sum(int(i.get("frames", 1)) for i in self.locals["infos"])
            self.frames += n
            if self._bar is not None:
                self._bar.update(n)
            return self.frames < self.budget

        def _on_training_end(self) -> None:
            if self._bar is not None:
                self._bar.close()

    return _Budget()


def CheckpointSelector(budget, every_frames: int, score):
    """An SB3 callback that keeps the best policy seen: every ``every_frames`` frames of ``budget`` (a
    `FrameBudget`) and at the end of training it scores the current policy (``score(model) -> float``,
    e.g. the mean return on validation episodes) and, when training ends, puts back the weights of
    the best score. ``history`` holds (frames, score) of every check."""
    import copy

    from stable_baselines3.common.callbacks import BaseCallback  # optional extra: rl

    if every_frames < 1:
        raise ValueError(f"every_frames must be >= 1, got {every_frames}")

    class _Select(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = int(every_frames)
            self.best, self.best_frames, self.state = -math.inf, 0, None
            self.history: list[tuple[int, float]] = []

        def _check(self) -> None:
            r = float(score(self.model))
            self.history.append((int(budget.frames), r))
            if r > self.best:
                self.best, self.best_frames = r, int(budget.frames)
                self.state = copy.deepcopy(self.model.policy.state_dict())

        def _on_step(self) -> bool:
            if budget.frames >= self.next:
                self.next += int(every_frames)
                self._check()
            return True

        def _on_training_end(self) -> None:
            if not self.history or self.history[-1][0] != budget.frames:
                self._check()
            if self.state is not None:
                self.model.policy.load_state_dict(self.state)

    return _Select()


def select_margin(model, score, grid=MARGIN_GRID) -> tuple[float, list[list[float]]]:
    """The margin of ``grid`` with the best ``score(model, margin)`` (e.g. the mean return on validation
    episodes; the smaller margin on a tie) and every ``[margin, score]`` tried."""
    tried = [[float(m), float(score(model, check_margin(m)))] for m in grid]
    best = max(tried, key=lambda ms: (ms[1], -ms[0]))
    return best[0], tried


def check_hyper(algo: str, hyper: dict | None) -> None:
    """ValueError unless ``algo`` is one of `ALGOS` and every key of ``hyper`` is a keyword argument of
    its SB3 class that harsim does not set itself (policy, env, seed, verbose, device) and that JSON can give."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    if not hyper:
        return
    import inspect

    cls = getattr(require_sb3(), algo.upper())
    known = {k for k in inspect.signature(cls.__init__).parameters if not k.startswith("_")} - {
        "self", "policy", "env", "seed", "verbose", "device", "replay_buffer_class"}   # a class: not from JSON
    unknown = sorted(set(hyper) - known)
    if unknown:
        raise ValueError(f"hyper: {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not a keyword argument of "
                         f"{cls.__name__} (known: {', '.join(sorted(known))})")


def _make_env(sims, recognizer, fall_detector, decision_points: bool, duration_s: float, seed: int,
              max_wait_s: float | None = None):
    from harsim.envs.wrappers import DecisionPoints  # heavy: sklearn, pandas (recognizer.model, harsim.datasets.generate)

    env = AssistiveRobotV1Env(model=recognizer, duration_s=duration_s, fall_detector=fall_detector, scenarios=sims)
    if decision_points:
        env = DecisionPoints(env, max_wait_s=max_wait_s)
    env.reset(seed=seed)
    return env


def frames_per_step(env, sims, n: int = 4) -> float:
    """Mean 30 Hz frames per `DecisionPoints` step over the first ``n`` scenarios of the pool
    (waiting at every decision point: the recognizer's answers do not depend on the actions)."""
    frames = steps = 0
    for sim in list(sims)[:n]:
        env.reset(options={"simulated": sim})
        done = False
        while not done:
            _, _, te, tr, info = env.step(WAIT)
            frames += info["frames"]
            steps += 1
            done = te or tr
    return frames / max(steps, 1)


def train_sb3(algo: str, frames: int, *, sims, recognizer=None, out="out/agent-ppo.zip", seed: int = 0,
              fall_detector="default", decision_points: bool = True, duration_s: float = 60.0, n_envs: int = 4,
              progress: bool = True, hyper: dict | None = None, max_wait_s: float | None = None,
              select: tuple[int, Any] | None = None, margin: float = 0.0,
              margin_score=None) -> tuple[Path, int]:
    """Train PPO or DQN for ``frames`` 30 Hz frames over the pool ``sims``; returns (file, frames used).

    ``margin`` (dqn): the response margin the agent acts with (`margin_action`), recorded in the
    file's JSON; with ``margin_score`` (``score(model, margin) -> float``, e.g. the mean return on
    validation episodes) it is chosen after training by `select_margin` over `MARGIN_GRID` instead.

    ``select = (every_frames, score)``: checkpoint selection (`CheckpointSelector`); the saved policy
    is the one of the best ``score(model)`` (scored every ``every_frames`` frames and at the end)
    instead of the last one. The training itself is the same (at most ``frames`` frames).

    ``n_envs`` copies of the env (each drawing scenarios of ``sims`` from its
    own seeded generator) step in one process (SB3's DummyVecEnv). ``hyper``
    overrides the algorithm's keyword arguments. ``max_wait_s`` (decision points only) adds a
    decision point after that many seconds without one (`harsim.envs.wrappers.DecisionPoints`).
    """
    sb3 = require_sb3()
    from stable_baselines3.common.env_util import make_vec_env  # optional extra: rl

    algo = algo.lower()
    check_hyper(algo, hyper)
    margin = check_margin(margin)
    if (margin or margin_score is not None) and algo != "dqn":
        raise ValueError(f"a response margin applies to dqn, not {algo}")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    import torch  # optional extra: rl

    torch.set_num_threads(1)
    if max_wait_s is not None and not decision_points:
        raise ValueError("max_wait_s applies to decision points only")
    venv = make_vec_env(lambda: _make_env(sims, recognizer, fall_detector, decision_points, duration_s, seed,
                                          max_wait_s),
                        n_envs=n_envs if algo == "ppo" else 1, seed=seed)
    if algo == "ppo":
        kw = dict(n_steps=256, batch_size=256, n_epochs=8, gamma=0.9 if decision_points else 0.99,
                  learning_rate=3e-4, ent_coef=0.01, gae_lambda=0.9)
        cls = sb3.PPO
    else:
        # chosen on 100 VALIDATION episodes (seeds 1,000,000-1,000,099, 278 training scenarios, 500k
        # frames): mean return 1.894 / 2.047 (training seeds 0 / 1) against 1.325 for the earlier
        # lr 5e-4, gamma 0.9, 100k buffer, 500 warm-up steps, target every 500, eps 0.5 -> 0.05, one
        # gradient step; lr 1e-3 + [128, 128] 0.702, gamma 0.9 + 4 gradient steps 1.185, lr 1e-4 +
        # [256, 256] 1.662 (reactive 2.208, oracle 2.960 on the same episodes)
        kw = dict(learning_rate=2e-4, buffer_size=200_000, learning_starts=2000, batch_size=64,
                  gamma=0.7 if decision_points else 0.99, train_freq=1, gradient_steps=2,
                  target_update_interval=250, exploration_fraction=0.3, exploration_final_eps=0.01)
        cls = sb3.DQN
    kw.update(hyper or {})
    try:
        model = cls("MlpPolicy", venv, seed=seed, verbose=0, device="cpu", **kw)
    except (TypeError, ValueError, AssertionError) as exc:   # SB3's own checks of the values
        venv.close()
        raise ValueError(f"hyper: {cls.__name__} refused {hyper}: {type(exc).__name__}: {exc}") from None
    budget = FrameBudget(frames, progress=progress)
    callbacks = [budget]
    selector = None
    if select is not None:
        selector = CheckpointSelector(budget, int(select[0]), select[1])
        callbacks.append(selector)
    # total_timesteps (which DQN's exploration schedule is relative to) is the expected number of
    # steps in the frame budget; the budget callback stops training at the frame budget itself
    fps_step = frames_per_step(venv.envs[0], sims) if decision_points else 1.0
    from stable_baselines3.common.callbacks import CallbackList  # optional extra: rl

    model.learn(total_timesteps=int(frames / fps_step * 1.5) + 1000, callback=CallbackList(callbacks))
    tried = None
    if margin_score is not None:
        margin, tried = select_margin(model, margin_score)
    path = sb3_zip_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    env0 = venv.envs[0].unwrapped
    meta = {"format": META_FORMAT, "algo": algo, "classes": [str(c) for c in env0.classes],
            "decision_points": bool(decision_points), "max_wait_s": max_wait_s, "frames": int(budget.frames), "seed": int(seed),
            "scenarios": len(sims), "env": "harsim/AssistiveRobot-v1", "hyper": {k: v for k, v in kw.items()},
            "margin": margin}
    if tried is not None:
        meta["margin_selection"] = tried
    if selector is not None:
        meta["selection"] = {"every_frames": int(select[0]), "best_score": selector.best,
                             "best_frames": selector.best_frames,
                             "history": [[f, r] for f, r in selector.history]}
    atomic_write_json(sb3_meta_path(path), meta)
    venv.close()
    return path, int(budget.frames)


#: The one-line notice `load_sb3` prints to stderr before stable-baselines3 unpickles a file.
PICKLE_NOTICE = ("harsim: {path} is a stable-baselines3 file: it holds pickled Python objects that are "
                 "unpickled now; load only agent files you trust")


def load_sb3(path, *, notice: bool = True) -> SB3Agent:
    """An `SB3Agent` from ``train_sb3``'s files.

    **The .zip is unpickled by stable-baselines3 (cloudpickle): load only files you trust.**
    Unpickling can run arbitrary code, so no validation of the .zip makes a hostile file safe;
    this path is kept apart from the project's own formats (.npz, read without pickle by
    `recognizer.validate`). With ``notice`` (the default) one line saying so goes to stderr
    before the unpickling. The JSON description beside it is validated first; a missing or bad
    file raises `recognizer.ModelFileError` (a ValueError) naming it.
    """
    sb3 = require_sb3()
    path = sb3_zip_path(path)
    meta_path = sb3_meta_path(path)
    if not path.is_file():
        raise ModelFileNotFoundError(path, "no such SB3 agent file")
    meta = read_json_file(meta_path, what="SB3 agent description")
    if not isinstance(meta, dict) or meta.get("format") != META_FORMAT or meta.get("algo") not in ALGOS:
        raise ModelFileError(meta_path, f"not a harsim SB3 agent description (format {META_FORMAT}, "
                                        f"algo one of {ALGOS})")
    classes = meta.get("classes")
    if not (isinstance(classes, list) and classes and all(isinstance(c, str) for c in classes)
            and len(set(classes)) == len(classes)):
        raise ModelFileError(meta_path, "classes must be a non-empty list of distinct class names")
    if not isinstance(meta.get("decision_points"), bool):
        raise ModelFileError(meta_path, "decision_points must be true or false")
    wait = meta.get("max_wait_s")
    if wait is not None and (isinstance(wait, bool) or not isinstance(wait, (int, float))
                             or not (math.isfinite(wait) and 0 < wait <= 3600)):
        raise ModelFileError(meta_path, f"max_wait_s must be null or a number of seconds in (0, 3600], got {wait!r}")
    try:
        margin = check_margin(meta.get("margin", 0.0))       # files written before the margin: 0
    except ValueError as exc:
        raise ModelFileError(meta_path, str(exc)) from None
    if margin and meta["algo"] != "dqn":
        raise ModelFileError(meta_path, f"margin applies to dqn agents, not {meta['algo']}")
    if notice:
        print(PICKLE_NOTICE.format(path=path), file=sys.stderr)
    cls = sb3.PPO if meta["algo"] == "ppo" else sb3.DQN
    try:
        model = cls.load(path, device="cpu")
    except Exception as exc:  # noqa: BLE001 - SB3 raises many kinds on a bad zip
        text = " ".join(str(exc).split())[:160]
        raise ModelFileError(path, f"cannot load the {meta['algo']} policy ({type(exc).__name__}: {text})") from None
    n = len(classes)
    if getattr(model.observation_space, "shape", None) != (V1Layout(n).size,):
        raise ModelFileError(path, f"policy observation shape {getattr(model.observation_space, 'shape', None)} "
                                   f"does not fit {n} classes")
    if getattr(model.action_space, "n", None) != len(ACTIONS):
        raise ModelFileError(path, f"policy action space {model.action_space} is not the {len(ACTIONS)} actions "
                                   f"of AssistiveRobot-v1")
    return SB3Agent(model, classes, decision_points=meta["decision_points"], algo=meta["algo"],
                    max_wait_s=None if wait is None else float(wait), margin=margin)
