"""The default key-pose recognizer of the envs: `default_model`, trained once from the built-in clips
(`TRAINING_SETTINGS`) and cached under ``harsim.paths.cache_dir("models")``, and `resolve_model`, what
an env's ``model=`` (an `ActivityModel`, a path to a saved one, or None) becomes.

The stream recognizer (steady-rate windows, trained on scenarios) is `harsim.envs.stream_model`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import threading
import time
import weakref
from pathlib import Path
from typing import Any

from recognizer.forest import DEForestClassifier
from recognizer.model import ActivityModel
from recognizer.selection import SelectionConfig, causal_config
from recognizer.validate import ModelFileError, ModelFileNotFoundError

from harsim.datasets.generate import discover_sources, plan_jobs
from harsim.datasets.recipe import load_recipe, parse_recipe
from harsim.datasets.synth import synthesize_clip
from harsim.motion import clips
from harsim.paths import cache_dir, data_path, file_lock

__all__ = ["TRAINING_SETTINGS", "default_model", "train_default_model", "resolve_model", "model_dir", "settings_key"]

#: How `default_model` trains: a daily-living draw of the built-in clips (6 subjects x 2 clips per
#: activity, 6-10 s each: 240 clips), Approach II with the causal selection (so the online answers
#: equal the offline ones), the seed's DE forest with the demo's unknown threshold.
TRAINING_SETTINGS: dict[str, Any] = {
    "recipe": "datasets/daily-living.toml",
    "subjects": 6,
    "per_activity": 2,
    "duration_s": [6.0, 10.0],
    "unknown_threshold": 0.25,
    "random_state": 20240601,
    "version": 1,
}

_MEMO: dict[str, ActivityModel] = {}
_MEMO_LOCK = threading.Lock()
_TOKENS: "weakref.WeakKeyDictionary[ActivityModel, str]" = weakref.WeakKeyDictionary()
_COUNTER = itertools.count()


def settings_key(settings: dict[str, Any]) -> str:
    """The cache key of training settings and of the clip library they train on (the file name
    of the model they train)."""
    text = json.dumps([settings, clips.library_fingerprint()], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def model_dir() -> Path:
    """Where `default_model` keeps its trained models: ``harsim.paths.cache_dir("models")``."""
    return cache_dir("models")


def train_default_model(settings: dict[str, Any] | None = None) -> ActivityModel:
    """Train the default model from the built-in clips (deterministic; ~10 s on one core)."""
    s = dict(TRAINING_SETTINGS if settings is None else settings)
    base = load_recipe(data_path(s["recipe"])).to_dict()
    base["subjects"]["count"] = int(s["subjects"])
    base["clips"] = {"per_activity": int(s["per_activity"]), "duration_s": list(s["duration_s"])}
    recipe = parse_recipe(base, source=f"default model ({s['recipe']})")
    sequences = [synthesize_clip(job, recipe) for job in plan_jobs(recipe, discover_sources(recipe))]
    model = ActivityModel(causal_config(SelectionConfig(approach=2)),
                          DEForestClassifier(unknown_threshold=float(s["unknown_threshold"]),
                                             random_state=int(s["random_state"])))
    return model.fit(sequences)


def default_model(*, directory: str | os.PathLike | None = None, verbose: bool = False) -> ActivityModel:
    """The recognizer trained from the built-in clips (`TRAINING_SETTINGS`), cached on disk.

    The first call trains it (about 10 s: 240 clips synthesised, then the
    forest) and saves it to ``model_dir() / "default-<settings hash>.npz"``;
    later calls (and other processes) load that file (well under a second).
    """
    folder = model_dir() if directory is None else Path(directory)
    path = folder / f"default-{settings_key(TRAINING_SETTINGS)}.npz"
    key = str(path)
    with _MEMO_LOCK:
        if key in _MEMO:
            return _MEMO[key]
        with file_lock(folder / ".default-model.lock"):
            if path.is_file():
                model = ActivityModel.load(path)
            else:
                t0 = time.perf_counter()
                model = train_default_model()
                model.save(path)
                if verbose:
                    print(f"harsim: trained the default recognizer in {time.perf_counter() - t0:.1f} s -> {path}")
        _MEMO[key] = model
        return model


def resolve_model(model) -> tuple[ActivityModel, str]:
    """(model, cache token) for an `ActivityModel`, a path to one, or None (`default_model`).

    A path is read by `ActivityModel.load` (validated in full: a bad file raises
    `recognizer.ModelFileError`, a ValueError naming it; a missing one
    `recognizer.ModelFileNotFoundError`, also a FileNotFoundError)."""
    if model is None:
        m = default_model()
        return m, f"default:{settings_key(TRAINING_SETTINGS)}"
    if isinstance(model, (str, os.PathLike)):
        path = Path(model).resolve()
        try:
            stamp = path.stat().st_mtime_ns
        except FileNotFoundError:
            raise ModelFileNotFoundError(path, "cannot read the recognizer model file: no such file") from None
        except OSError as exc:
            raise ModelFileError(path, f"cannot read the recognizer model file ({exc.strerror or exc})") from None
        key = f"file:{path}:{stamp}"
        with _MEMO_LOCK:
            if key not in _MEMO:
                _MEMO[key] = ActivityModel.load(path)
            return _MEMO[key], key
    if isinstance(model, ActivityModel):
        with _MEMO_LOCK:          # a token per live object: an id() can be reused after garbage collection
            token = _TOKENS.setdefault(model, f"object:{next(_COUNTER)}")
        return model, token
    raise TypeError(f"model must be an ActivityModel, a path or None, got {type(model).__name__}")
