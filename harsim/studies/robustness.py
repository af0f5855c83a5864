"""``harsim robustness``: recognition precision and recall as one simulated effect grows.

One *factor* of the simulation (sensor noise, occlusion, frame drops and
latency, or viewpoint) is set to a series of *levels*; at each level the
recipe's dataset is generated again with only that factor changed (same job
list, same job seeds, so the same people doing the same clips from the same
draws), one or more recognizers are evaluated on it, and the result is written
as a CSV table and a PNG plot of precision and recall against the level::

    harsim robustness --recipe datasets/daily-living.toml --factor noise \\
        --levels 0,0.5,1,2,4 --workers 2
    # -> out/robustness-noise/robustness.csv, robustness.png, robustness.json

Levels
------
A level is a multiple of the recipe's own setting of the factor: level 1 is the
recipe unchanged, level 0 switches the factor off, level 2 doubles it. Each
factor is a function ``(recipe, level) -> recipe`` that changes only its own
keys (`FACTORS`); every other setting, the seed and the job list stay as they
are. *Base* below is the recipe's value; when the recipe switches the effect
off (a zero value or a false switch), the base is the `harsim.sensing.sensor.KinectConfig`
default (or the stated fallback) instead, so that the levels still mean
something — level 1 then is that default, not the recipe.

``noise`` (`apply_noise`)
    ``sensor.noise = level x base`` (base: the recipe's ``sensor.noise``, 1.0 in
    ``daily-living``; so there ``sensor.noise = level``). It scales every
    position error of the Kinect model (per-subject bias, depth-dependent
    correlated jitter, outlier jumps); level 0 = exact joint positions. The other
    sensor effects (occlusion flags, field of view, latency, drops,
    quantisation) stay as in the recipe.
``occlusion`` (`apply_occlusion`)
    Level 0: ``sensor.occlusion = false``: self-occluded joints stay tracked
    (confidence 1, a tracked joint's error, no outlier jumps); joints outside the
    field of view keep the recipe's error factor. Level L > 0: ``occlusion =
    true``, ``inferred_noise_factor = max(0, 1 + (base - 1) x L)`` (the *excess*
    error of a guessed joint scales: x2, x3, x5, x9 at L = 0.5, 1, 2, 4 with the
    default 3) and ``outlier_prob = min(1, base x L)`` (default 2 %: 1, 2, 4, 8 %).
``drop`` (`apply_drop`)
    ``p_drop = min(0.9, base x L)`` (default 0.01: 1 % per level),
    ``drop_burst = min(0.95, base x L)`` (the recipe's value; 0 = isolated
    drops — the default recipe has no bursts, set ``sensor.drop_burst`` to study
    them) and ``latency_frames = round(base x L)`` (default 2: 0, 1, 2, 4, 8
    frames at L = 0, 0.5, 1, 2, 4). ``drops = true`` for L > 0.
``viewpoint`` (`apply_viewpoint`)
    The person's heading range ``perturb.heading_deg`` and the camera's tilt
    range ``camera.tilt_deg`` are multiplied by L (both ends, about 0), then
    clipped to [-180, 180] and [-60, 60] degrees. Level 0: every person faces
    the camera and the camera looks level. ``daily-living`` (heading [-35, 35],
    tilt [-5, 15]) at L = 4: heading [-140, 140], tilt [-20, 60]. A recipe range
    of [0, 0] uses the base heading [-45, 45] / tilt [-5, 15].

Because the simulator draws every effect from its own named stream (the
sensor's effects from separate child generators, the placement and camera from
separate perturbation streams), changing one factor leaves the other draws
unchanged: at noise level 0 and 1 the motion, the body, the camera, the
occlusion flags and the dropped frames are identical; only the position errors
differ.

Recognizers
-----------
``--model`` (repeatable) is either a saved `recognizer.model.ActivityModel`
(``.npz`` from ``recognizer train`` or ``harsim demo``: Approach I or II with the
DE forest) or a spec ``approach{1,2}:{de-forest,random-forest}`` (also ``a1:rf``).
A spec is trained here, in-process (scikit-learn's forest cannot be saved
without pickle), on the level-1 dataset (the recipe's own setting) of the
*training* subjects, with mirrored copies, as ``harsim demo`` trains
(`harsim.studies.demo.split_subjects`: the last third of the subjects is held out).
Every recognizer, saved ones included, is tested on the *held-out* subjects at
every level, so no test subject is ever seen in training (provided a saved
model was trained with the same split, as ``harsim demo`` does). Default: the
four specs. DE forests answer ``unknown`` below a vote share of
``min(0.45, 2 / classes)`` (``--unknown-threshold auto``, the default, as
``harsim demo``: 1/12 for the 24 activities of ``daily-living``, 1/6 for
CAD-60's 12; a number sets it, e.g. 0.25, the fixed value before issue 9);
scikit-learn's RF never does.

Real motion (``--data CAD60_DIR``)
----------------------------------
The recipe's recordings come from the CAD-60 folder ``CAD60_DIR``
(``sources.cad60``; default recipe ``datasets/cad60-robustness.toml``: every
recording replayed once on the humanoid, as recorded: no change of speed,
amplitude or style, placed in front of the Kinect as in CAD-60's rooms). Each
level re-observes the same replays with only the factor changed, so a
recognizer is measured on real movement under simulated degradation, next to
the synthetic sweep of ``daily-living``::

    harsim robustness --data ../shared/data/cad60 --factor noise --workers 2
    # -> out/robustness-cad60-noise/robustness.csv, .png, .json

The subjects split as above (CAD-60's data1-data3 train the specs, data4 is
held out). A saved model trained on CAD-60 itself must not have seen the
held-out subject. A recording the retargeting cannot replay is listed under
``failures`` in robustness.json (and on stderr), never dropped silently.

Metrics
-------
Per window, as `harsim.studies.demo` and the seed: ``precision`` is the mean over the
activities of `recognizer.evaluate.fold_metrics` precision (%, a class never
predicted counts 0), ``recall`` the mean recall (%, ``unknown`` is a miss);
``n_windows`` and ``n_sequences`` are the test windows and sequences behind the
point and ``unknown_share`` the share of windows answered ``unknown``.

Caching
-------
Each level's dataset is generated (all subjects, resumable, ``--workers``
processes) into ``<cache>/<recipe name>-<fingerprint>`` with the fingerprint of
the level's recipe after dropping sensor keys equal to their defaults, so a
level whose recipe equals another's (level 1 of every factor) is generated
once, and a rerun only reads the datasets back. Default cache:
``harsim.paths.cache_dir("robustness")`` (``$HARSIM_CACHE/robustness`` or the user cache folder).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence as Seq

import numpy as np

from recognizer.exits import EXIT_INTERRUPTED, EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_write, check_output
from recognizer.cli import UNKNOWN_HELP, unknown_threshold_arg
from recognizer.outputs import json_ours, marked, png_metadata, png_ours
from recognizer.skeleton import UNKNOWN

from harsim import paths
from harsim.paths import data_path
from harsim.datasets.recipe import Range, Recipe, RecipeError, load_recipe

__all__ = [
    "DEFAULT_LEVELS", "DEFAULT_MODELS", "FACTORS", "Recognizer", "apply_drop", "apply_factor",
    "apply_noise", "apply_occlusion", "apply_viewpoint", "canonical", "dataset_for", "level_recipe",
    "main_robustness", "parse_levels", "parse_model", "plot_results", "run_robustness", "write_csv",
    "recipe_for", "failed_jobs", "REAL_MOTION_RECIPE",
]

DEFAULT_LEVELS = (0.0, 0.5, 1.0, 2.0, 4.0)
DEFAULT_MODELS = ("approach1:de-forest", "approach1:random-forest",
                  "approach2:de-forest", "approach2:random-forest")
#: The recipe of ``--data CAD60_DIR``: each real recording replayed once, as recorded.
REAL_MOTION_RECIPE = data_path("datasets/cad60-robustness.toml")
DEFAULT_UNKNOWN_THRESHOLD = "auto"  # min(0.45, 2 / classes): 1/12 for the 24 of the default recipe, as harsim demo
TRAIN_LEVEL = 1.0
CSV_COLUMNS = ("recognizer", "factor", "level", "precision", "recall", "n_windows", "n_sequences",
               "unknown_share")
SYNTHESIZER = "harsim.datasets.synth:synthesize_clip"

# Fallback bases when a recipe switches an effect off (see the module docstring).
VIEW_HEADING_BASE = (-45.0, 45.0)
VIEW_TILT_BASE = (-5.0, 15.0)
VIEW_TILT_LIMIT = 60.0
P_DROP_MAX = 0.9
DROP_BURST_MAX = 0.95


# --- Factors --------------------------------------------------------------------------
def _kinect_defaults() -> dict[str, Any]:
    from harsim.sensing.sensor import KinectConfig  # noqa: PLC0415 (heavy: numba)

    return KinectConfig().to_dict()


def _effective(recipe: Recipe) -> dict[str, Any]:
    """The recipe's full KinectConfig settings (defaults filled in)."""
    return {**_kinect_defaults(), **recipe.sensor.config_kwargs()}


def _check_level(level: float) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float, np.integer, np.floating)):
        raise ValueError(f"level must be a number >= 0, got {level!r}")
    level = float(level)
    if not (math.isfinite(level) and level >= 0):
        raise ValueError(f"level must be a finite number >= 0, got {level!r}")
    return level


def _with_sensor(recipe: Recipe, **changes: Any) -> Recipe:
    """The recipe with sensor keys set (``noise`` or any KinectConfig field), validated."""
    noise = float(changes.pop("noise", recipe.sensor.noise))
    options = dict(recipe.sensor.options)
    options.update(changes)
    sensor = dataclasses.replace(recipe.sensor, noise=noise, options=tuple(sorted(options.items())))
    sensor.kinect_config()  # raises ValueError naming the field
    return dataclasses.replace(recipe, sensor=sensor)


def apply_noise(recipe: Recipe, level: float) -> Recipe:
    """``sensor.noise = level x base`` (base: the recipe's noise, or 1 when it is 0)."""
    level = _check_level(level)
    base = recipe.sensor.noise if recipe.sensor.noise > 0 else 1.0
    return _with_sensor(recipe, noise=base * level)


def apply_occlusion(recipe: Recipe, level: float) -> Recipe:
    """Level 0: occlusion off; L > 0: on, inferred_noise_factor = 1 + (base - 1) L, outlier_prob = base L."""
    level = _check_level(level)
    eff = _effective(recipe)
    if level == 0:
        return _with_sensor(recipe, occlusion=False)
    d = _kinect_defaults()
    on = bool(eff["occlusion"])
    factor_base = float(eff["inferred_noise_factor"]) if on else float(d["inferred_noise_factor"])
    prob_base = float(eff["outlier_prob"]) if on and eff["outlier_prob"] > 0 else float(d["outlier_prob"])
    return _with_sensor(recipe, occlusion=True,
                        inferred_noise_factor=max(0.0, 1.0 + (factor_base - 1.0) * level),
                        outlier_prob=min(1.0, prob_base * level))


def apply_drop(recipe: Recipe, level: float) -> Recipe:
    """p_drop = base L, drop_burst = base L, latency_frames = round(base L); drops on for L > 0."""
    level = _check_level(level)
    eff = _effective(recipe)
    d = _kinect_defaults()
    on = bool(eff["drops"])
    p_base = float(eff["p_drop"]) if on and eff["p_drop"] > 0 else float(d["p_drop"])
    burst_base = float(eff["drop_burst"]) if on else float(d["drop_burst"])
    lat_base = int(eff["latency_frames"]) if eff["latency_frames"] > 0 else int(d["latency_frames"])
    changes: dict[str, Any] = {
        "p_drop": min(P_DROP_MAX, p_base * level),
        "drop_burst": min(DROP_BURST_MAX, burst_base * level),
        "latency_frames": int(round(lat_base * level)),
    }
    if level > 0 and not on:
        changes["drops"] = True
    return _with_sensor(recipe, **changes)


def _scaled(r: Range, base: tuple[float, float], level: float, limit: float) -> Range:
    lo, hi = (r.lo, r.hi) if (r.lo, r.hi) != (0.0, 0.0) else base
    clip = lambda v: float(min(max(v * level, -limit), limit)) + 0.0  # noqa: E731 (+0.0: no -0.0)
    return Range(clip(lo), clip(hi))


def apply_viewpoint(recipe: Recipe, level: float) -> Recipe:
    """perturb.heading_deg and camera.tilt_deg ranges x level (clipped to +-180 / +-60 degrees)."""
    level = _check_level(level)
    heading = _scaled(recipe.perturb.heading_deg, VIEW_HEADING_BASE, level, 180.0)
    tilt = _scaled(recipe.camera.tilt_deg, VIEW_TILT_BASE, level, VIEW_TILT_LIMIT)
    return dataclasses.replace(recipe, perturb=dataclasses.replace(recipe.perturb, heading_deg=heading),
                               camera=dataclasses.replace(recipe.camera, tilt_deg=tilt))


FACTORS: dict[str, Callable[[Recipe, float], Recipe]] = {
    "noise": apply_noise,
    "occlusion": apply_occlusion,
    "drop": apply_drop,
    "viewpoint": apply_viewpoint,
}

# What each factor may change: (section, key) of Recipe.to_dict().
FACTOR_KEYS: dict[str, frozenset[tuple[str, str]]] = {
    "noise": frozenset({("sensor", "noise")}),
    "occlusion": frozenset({("sensor", "occlusion"), ("sensor", "inferred_noise_factor"),
                            ("sensor", "outlier_prob")}),
    "drop": frozenset({("sensor", "p_drop"), ("sensor", "drop_burst"), ("sensor", "latency_frames"),
                       ("sensor", "drops")}),
    "viewpoint": frozenset({("perturb", "heading_deg"), ("camera", "tilt_deg")}),
}

FACTOR_AXIS = {
    "noise": "noise level (x the recipe's sensor.noise; 0 = exact joint positions)",
    "occlusion": "occlusion level (x the inferred-joint error and outlier rate; 0 = off)",
    "drop": "drop level (x p_drop, drop_burst and latency; 0 = none)",
    "viewpoint": "viewpoint level (x heading and tilt ranges; 0 = frontal, level camera)",
}


def apply_factor(recipe: Recipe, factor: str, level: float) -> Recipe:
    """The recipe with `factor` set to `level` (see `FACTORS`)."""
    try:
        fn = FACTORS[factor]
    except KeyError:
        raise ValueError(f"unknown factor {factor!r}; expected one of {', '.join(FACTORS)}") from None
    return fn(recipe, level)


def canonical(recipe: Recipe) -> Recipe:
    """The recipe without sensor keys equal to their KinectConfig defaults (the same simulation)."""
    defaults = _kinect_defaults()
    kept = tuple((k, v) for k, v in recipe.sensor.options
                 if k not in defaults or _freeze(defaults[k]) != v or type(defaults[k]) is not type(v))
    return dataclasses.replace(recipe, sensor=dataclasses.replace(recipe.sensor, options=kept))


def _freeze(value: Any) -> Any:
    return tuple(_freeze(v) for v in value) if isinstance(value, (list, tuple)) else value


def level_recipe(recipe: Recipe, factor: str, level: float) -> Recipe:
    """The recipe a level's dataset is generated from: `apply_factor`, then `canonical`."""
    return canonical(apply_factor(recipe, factor, level))


# --- Datasets -------------------------------------------------------------------------
def cache_folder(recipe: Recipe, cache_dir: str | os.PathLike | None = None) -> Path:
    """``<cache_dir>/<name>-<first 16 hex digits of its data fingerprint>`` (the recipe and the clip
    library, `harsim.datasets.generate.data_fingerprint`); default ``cache_dir``:
    ``harsim.paths.cache_dir("robustness")``."""
    from harsim.datasets.generate import data_fingerprint  # noqa: PLC0415 (heavy: pandas, pyarrow)

    base = Path(cache_dir) if cache_dir is not None else paths.cache_dir("robustness")
    return base / f"{recipe.name}-{data_fingerprint(recipe)[:16]}"


def _complete(folder: Path, recipe: Recipe) -> bool:
    """A finished dataset of exactly this recipe with no failed job: no need to call generate."""
    try:
        run = json.loads((folder / "run.json").read_text(encoding="utf-8"))
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    return (run.get("recipe_fingerprint") == recipe.fingerprint() and run.get("synthesizer") == SYNTHESIZER
            and manifest.get("counts", {}).get("failures", 1) == 0
            and manifest.get("counts", {}).get("sequences") == run.get("jobs"))


def failed_jobs(folder: str | os.PathLike) -> list[dict[str, Any]]:
    """The failed jobs listed in a generated dataset's manifest (``[]`` when none)."""
    manifest = json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))
    failed = manifest.get("failures") or []
    return [f for f in failed if isinstance(f, dict)] if isinstance(failed, list) else []


def dataset_for(recipe: Recipe, cache_dir: str | os.PathLike | None = None, *, workers: int = 1,
                progress: bool = True) -> Path:
    """Generate (or reuse) the dataset of `recipe` in the cache; returns its folder."""
    from harsim.datasets.generate import generate  # noqa: PLC0415 (heavy: pandas, pyarrow)

    folder = cache_folder(recipe, cache_dir)
    if not _complete(folder, recipe):
        generate(recipe, folder, SYNTHESIZER, workers=workers, progress=progress)
    return folder


# --- Recognizers ----------------------------------------------------------------------
_APPROACH = {"approach1": 1, "a1": 1, "1": 1, "approach2": 2, "a2": 2, "2": 2}
_CLASSIFIER = {"de-forest": "de-forest", "de": "de-forest", "deforest": "de-forest",
               "random-forest": "random-forest", "rf": "random-forest", "randomforest": "random-forest"}


@dataclass(frozen=True)
class Recognizer:
    """One recognizer to evaluate: a spec trained here, or a saved model file."""

    name: str
    approach: int
    classifier: str             # "de-forest" or "random-forest"
    path: Path | None = None    # a saved ActivityModel (.npz); None = train from the spec

    @property
    def trained_here(self) -> bool:
        return self.path is None


def parse_model(text: str) -> Recognizer:
    """``approach{1,2}:{de-forest,random-forest}`` (or ``a2:rf``), or the path of a saved model (.npz)."""
    raw = str(text).strip()
    path = Path(raw)
    if raw.endswith(".npz") or path.is_file():
        if not path.is_file():
            raise ValueError(f"model file not found: {path}")
        from recognizer.model import ActivityModel  # noqa: PLC0415 (heavy: sklearn, numba)

        model = ActivityModel.load(path)  # ValueError when not a model file
        return Recognizer(f"{path.stem} (approach{model.config.approach}:de-forest)",
                          model.config.approach, "de-forest", path)
    approach, sep, classifier = raw.lower().partition(":")
    if not sep or approach not in _APPROACH or classifier not in _CLASSIFIER:
        raise ValueError(f"model {raw!r}: expected a saved model (.npz) or approach1|approach2:"
                         f"de-forest|random-forest, e.g. approach2:de-forest")
    a, c = _APPROACH[approach], _CLASSIFIER[classifier]
    return Recognizer(f"approach{a}:{c}", a, c)


class _Fitted:
    """A trained classifier with one predict interface: labels (with ``unknown`` for DE forests)."""

    def __init__(self, recognizer: Recognizer, selection, model) -> None:
        self.recognizer = recognizer
        self.selection = selection
        self.model = model

    def predict(self, X: np.ndarray) -> np.ndarray:
        from recognizer.model import ActivityModel  # noqa: PLC0415 (heavy: sklearn, numba)

        if isinstance(self.model, ActivityModel):
            return self.model.predict_windows(X)[0]
        return np.asarray(self.model.predict(X), dtype=object)

    @property
    def classes(self) -> list[str]:
        return [str(c) for c in self.model.classes_]

    @property
    def unknown_threshold(self) -> float | None:
        """The vote share under which it answers ``unknown`` (None: scikit-learn's RF never does)."""
        forest = getattr(self.model, "forest", None)
        return None if forest is None else float(forest.unknown_threshold)


def _train(rec: Recognizer, selection, X: np.ndarray, y: np.ndarray, *, n_estimators: int,
           unknown_threshold: float | str, seed: int, n_jobs: int) -> _Fitted:
    from recognizer.forest import DEForestClassifier, seed_random_forest  # noqa: PLC0415 (heavy: sklearn, numba)
    from recognizer.model import ActivityModel  # noqa: PLC0415 (heavy: sklearn, numba)

    if rec.classifier == "de-forest":
        forest = DEForestClassifier(n_estimators=n_estimators, random_state=seed, n_jobs=n_jobs)
        model = ActivityModel(selection, forest, unknown_threshold=unknown_threshold).fit_windows(X, y)
    else:
        model = seed_random_forest(X.shape[1], random_state=seed, n_jobs=n_jobs)
        model.set_params(n_estimators=n_estimators).fit(X, y)
    return _Fitted(rec, selection, model)


def _load(rec: Recognizer) -> _Fitted:
    from recognizer.model import ActivityModel  # noqa: PLC0415 (heavy: sklearn, numba)

    model = ActivityModel.load(rec.path)
    return _Fitted(rec, model.config, model)


# --- The run --------------------------------------------------------------------------
def parse_levels(text: str | Iterable[float]) -> tuple[float, ...]:
    """``"0,0.5,1,2,4"`` -> (0.0, 0.5, 1.0, 2.0, 4.0): sorted, unique, each >= 0."""
    items = [t for t in text.replace(" ", "").split(",") if t] if isinstance(text, str) else list(text)
    try:
        levels = sorted({_check_level(float(t) if isinstance(t, str) else t) for t in items})
    except ValueError as exc:
        raise ValueError(f"levels: {exc} (expected e.g. 0,0.5,1,2,4)") from None
    if not levels:
        raise ValueError("levels: none given (expected e.g. 0,0.5,1,2,4)")
    return tuple(levels)


def _summary(y_true: np.ndarray, y_pred: np.ndarray, activities: list[str]) -> dict[str, Any]:
    from recognizer.evaluate import fold_metrics  # noqa: PLC0415 (heavy: sklearn, numba)

    m = fold_metrics(y_true, y_pred, activities)
    recalls = [m[a][1] for a in activities if not math.isnan(m[a][1])]
    return {"precision": float(np.mean([m[a][0] for a in activities])),
            "recall": float(np.mean(recalls)) if recalls else float("nan"),
            "unknown_share": float(np.mean(y_pred == UNKNOWN)) if len(y_pred) else 0.0,
            "activities": {a: {"precision": m[a][0], "recall": m[a][1]} for a in activities}}


def run_robustness(recipe: Recipe, factor: str = "noise", levels: Iterable[float] = DEFAULT_LEVELS,
                   models: Iterable[str | Recognizer] | None = None, *,
                   out_dir: str | os.PathLike | None = None,
                   cache_dir: str | os.PathLike | None = None, workers: int = 1,
                   n_estimators: int = 100, unknown_threshold: float | str = DEFAULT_UNKNOWN_THRESHOLD,
                   progress: bool = True, plot: bool = True, force: bool = False) -> dict[str, Any]:
    """Evaluate recognizers on the recipe's datasets at each level of one factor.

    Parameters
    ----------
    recipe : Recipe
    factor : {"noise", "occlusion", "drop", "viewpoint"}
    levels : iterable of float >= 0
        Multiples of the recipe's setting of the factor (1 = the recipe).
    models : iterable of str or Recognizer, optional
        Specs (``approach2:de-forest``) or saved model paths; default `DEFAULT_MODELS`.
    out_dir : path-like, optional
        Where ``robustness.csv``, ``robustness.png`` and ``robustness.json`` go;
        default ``out/robustness-<factor>``.
    cache_dir : path-like, optional
        Generated datasets, one folder per distinct level recipe (`cache_folder`;
        default ``harsim.paths.cache_dir("robustness")``).
    workers : int
        Generation processes; also the threads of each forest.
    n_estimators : int
        Trees of the forests trained here.
    unknown_threshold : float or "auto"
        Vote share under which a DE forest trained here answers ``unknown``; "auto":
        min(0.45, 2 / n_classes) (`recognizer.forest.unknown_threshold_for`).
    progress : bool
        tqdm bars on stderr.
    plot : bool
        Write the PNG.
    force : bool
        Overwrite ``robustness.csv`` / ``.png`` / ``.json`` in ``out_dir`` even
        when this command did not write them (checked before any work, see
        `check_targets`).

    Returns
    -------
    dict
        ``rows`` (one per recognizer x level, the CSV's columns), the paths
        written, the train / test subjects, the datasets and timings.
    """
    from recognizer.model import windows_dataset  # noqa: PLC0415 (heavy: sklearn, numba)
    from recognizer.selection import SelectionConfig  # noqa: PLC0415 (heavy: numba)

    from harsim.datasets.dataset import read_dataset  # noqa: PLC0415 (heavy: pandas, pyarrow)
    from harsim.studies.demo import split_subjects  # noqa: PLC0415 (heavy: sklearn, pandas)

    if factor not in FACTORS:
        raise ValueError(f"unknown factor {factor!r}; expected one of {', '.join(FACTORS)}")
    levels = parse_levels(levels)
    recognizers = [m if isinstance(m, Recognizer) else parse_model(m)
                   for m in (DEFAULT_MODELS if models is None else models)]
    if not recognizers:
        raise ValueError("no recognizer to evaluate")
    names = [r.name for r in recognizers]
    if len(set(names)) != len(names):
        raise ValueError(f"a recognizer is given twice: {names}")
    out = Path(out_dir) if out_dir is not None else Path("out") / f"robustness-{factor}"
    check_targets(out, plot=plot, force=force)
    seed = recipe.seed % 2**32
    timings: dict[str, float] = {}

    # 1. datasets: one per level (+ the training level), all subjects
    t0 = time.perf_counter()
    need_train = any(r.trained_here for r in recognizers)
    gen_levels = sorted(set(levels) | ({TRAIN_LEVEL} if need_train else set()))
    level_recipes = {lv: level_recipe(recipe, factor, lv) for lv in gen_levels}
    folders: dict[float, Path] = {}
    for lv in gen_levels:
        if progress:
            print(f"harsim robustness: {factor} level {lv:g}: dataset {cache_folder(level_recipes[lv], cache_dir)}",
                  file=sys.stderr)
        folders[lv] = dataset_for(level_recipes[lv], cache_dir, workers=workers, progress=progress)
    failures = {lv: failed_jobs(folders[lv]) for lv in gen_levels}
    for lv, failed in failures.items():
        if failed:      # nothing is dropped silently: the run goes on with the others and says so
            print(f"harsim robustness: {factor} level {lv:g}: {len(failed)} job(s) failed, evaluating without "
                  f"them (listed in {folders[lv] / 'manifest.json'} and robustness.json 'failures'): "
                  + ", ".join(f["sequence_id"] for f in failed[:5]) + (" ..." if len(failed) > 5 else ""),
                  file=sys.stderr)
    timings["datasets_s"] = time.perf_counter() - t0

    # 2. subjects: the same split at every level (the job lists are identical)
    t0 = time.perf_counter()
    data = {lv: read_dataset(folders[lv]) for lv in gen_levels}
    ref_level = TRAIN_LEVEL if TRAIN_LEVEL in data else levels[0]
    subjects = sorted({s.meta["subject"] for s in data[ref_level]})
    train_subj, test_subj = split_subjects(subjects)
    timings["read_s"] = time.perf_counter() - t0

    selections: dict[str, Any] = {}
    fitted_saved = {r.name: _load(r) for r in recognizers if not r.trained_here}
    for r in recognizers:
        selections[r.name] = fitted_saved[r.name].selection if r.name in fitted_saved \
            else SelectionConfig(approach=r.approach)
    distinct = list(dict.fromkeys(selections.values()))

    steps = (len(distinct) * len(levels) + (len(distinct) if need_train else 0)
             + sum(r.trained_here for r in recognizers) + len(recognizers) * len(levels))
    bar = _bar(steps, progress)
    windows_train: dict[Any, tuple[np.ndarray, np.ndarray]] = {}
    windows_test: dict[tuple[Any, float], tuple[np.ndarray, np.ndarray, int]] = {}
    t_feat = t_fit = t_pred = 0.0
    with bar:
        # 3. features: test windows of the held-out subjects at each level (and the training windows)
        t = time.perf_counter()
        for sel in distinct:
            if need_train and any(selections[r.name] == sel and r.trained_here for r in recognizers):
                bar.set_description(f"windows train approach{sel.approach}")
                train = [s for s in data[TRAIN_LEVEL] if s.meta["subject"] in train_subj]
                windows_train[sel] = windows_dataset(train, sel, mirror=True)
                bar.update(1)
            for lv in levels:
                bar.set_description(f"windows approach{sel.approach} level {lv:g}")
                test = [s for s in data[lv] if s.meta["subject"] in test_subj]
                X, y = windows_dataset(test, sel, mirror=False)
                windows_test[(sel, lv)] = (X, y, len(test))
                bar.update(1)
        t_feat += time.perf_counter() - t

        # 4. train the specs on the training level, evaluate everything at every level
        rows: list[dict[str, Any]] = []
        details: list[dict[str, Any]] = []
        for r in recognizers:
            sel = selections[r.name]
            if r.trained_here:
                bar.set_description(f"train {r.name}")
                t = time.perf_counter()
                X_tr, y_tr = windows_train[sel]
                fitted = _train(r, sel, X_tr, y_tr, n_estimators=n_estimators,
                                unknown_threshold=unknown_threshold, seed=seed, n_jobs=workers)
                t_fit += time.perf_counter() - t
                bar.update(1)
                n_train = int(len(X_tr))
            else:
                fitted, n_train = fitted_saved[r.name], None
            for lv in levels:
                bar.set_description(f"test {r.name} level {lv:g}")
                t = time.perf_counter()
                X, y, n_seq = windows_test[(sel, lv)]
                y_pred = fitted.predict(X)
                t_pred += time.perf_counter() - t
                activities = sorted(set(map(str, y)) | set(fitted.classes))
                s = _summary(y, y_pred, activities)
                row = {"recognizer": r.name, "factor": factor, "level": lv, "precision": s["precision"],
                       "recall": s["recall"], "n_windows": int(len(X)), "n_sequences": int(n_seq),
                       "unknown_share": s["unknown_share"]}
                rows.append(row)
                details.append({**row, "train_windows": n_train, "activities": s["activities"],
                                "dataset": str(folders[lv]), "unknown_threshold": fitted.unknown_threshold})
                bar.update(1)
    timings.update(features_s=t_feat, fit_s=t_fit, predict_s=t_pred)

    out.mkdir(parents=True, exist_ok=True)
    csv_path = write_csv(rows, out / "robustness.csv")
    png_path = None
    if plot:
        title = (f"{recipe.name}: robustness to {factor} — trained at level {TRAIN_LEVEL:g} on "
                 f"{len(train_subj)} subjects, tested on {len(test_subj)} held-out")
        png_path = plot_results(rows, out / "robustness.png", factor=factor, title=title)
    result = {
        "recipe": recipe.path or recipe.name, "recipe_name": recipe.name, "seed": recipe.seed,
        "factor": factor, "levels": list(levels), "train_level": TRAIN_LEVEL if need_train else None,
        "recognizers": [{"name": r.name, "approach": r.approach, "classifier": r.classifier,
                         "path": None if r.path is None else str(r.path)} for r in recognizers],
        "n_estimators": n_estimators, "unknown_threshold": unknown_threshold,
        "train_subjects": train_subj, "test_subjects": test_subj,
        "level_recipes": {f"{lv:g}": level_recipes[lv].to_dict() for lv in gen_levels},
        "datasets": {f"{lv:g}": str(folders[lv]) for lv in gen_levels},
        "rows": rows, "details": details, "timings": timings,
        "failures": {f"{lv:g}": [{"sequence_id": f.get("sequence_id"), "subject": f.get("subject"),
                                  "activity": f.get("activity"), "error": f.get("error")} for f in failed]
                     for lv, failed in failures.items()},
        "csv": str(csv_path), "png": None if png_path is None else str(png_path),
        "monotone": monotonicity(rows),
    }
    text = json.dumps(marked(result, WRITTEN_BY), indent=2, allow_nan=True, default=str)
    atomic_write(out / "robustness.json", (text + "\n").encode("utf-8"))
    return result


WRITTEN_BY = "harsim robustness"
# keys only robustness.json has (reports written before the written_by marker)
ROBUSTNESS_KEYS = ("factor", "levels", "rows", "details", "monotone", "level_recipes")


def _csv_ours(path: Path) -> bool:
    with open(path, encoding="utf-8", errors="replace") as f:
        return f.readline().rstrip("\r\n") == ",".join(CSV_COLUMNS)


def check_targets(out: str | os.PathLike, *, plot: bool = True, force: bool = False) -> None:
    """Refuse (one line) an output folder whose robustness.csv / .png / .json this command did not write.

    Other files in the folder are left alone and do not block the run; the
    CSV is recognised by its header row, the PNG and JSON by their
    ``written_by`` marker (`recognizer.outputs`).
    """
    out = Path(out)
    check_output(out, force=True, kind="dir", what=WRITTEN_BY)
    check_output(out / "robustness.csv", force=force, ours=_csv_ours, what=WRITTEN_BY)
    check_output(out / "robustness.json", force=force, ours=json_ours(WRITTEN_BY, ROBUSTNESS_KEYS),
                 what=WRITTEN_BY)
    if plot:
        check_output(out / "robustness.png", force=force, ours=png_ours(WRITTEN_BY), what=WRITTEN_BY)


def _bar(total: int, enabled: bool):
    from tqdm.auto import tqdm  # noqa: PLC0415 (heavy: ~55 ms, a sixth of this module's import)

    return tqdm(total=total, desc="robustness", unit="step", file=sys.stderr, dynamic_ncols=True,
                disable=not enabled)


def monotonicity(rows: Seq[dict[str, Any]]) -> dict[str, dict[str, bool]]:
    """Per recognizer: is precision / recall non-increasing with the level, and lowest-level >= highest?"""
    out = {}
    for name in dict.fromkeys(r["recognizer"] for r in rows):
        mine = sorted((r for r in rows if r["recognizer"] == name), key=lambda r: r["level"])
        p = [r["precision"] for r in mine]
        q = [r["recall"] for r in mine]
        out[name] = {"precision_nonincreasing": all(a >= b for a, b in zip(p, p[1:])),
                     "recall_nonincreasing": all(a >= b for a, b in zip(q, q[1:])),
                     "precision_first_ge_last": p[0] >= p[-1], "recall_first_ge_last": q[0] >= q[-1]}
    return out


# --- Output ---------------------------------------------------------------------------
def write_csv(rows: Seq[dict[str, Any]], path: str | os.PathLike) -> Path:
    """One row per recognizer x level, columns `CSV_COLUMNS` (metrics in %, 3 decimals)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([r["recognizer"], r["factor"], f"{r['level']:g}", f"{r['precision']:.3f}",
                        f"{r['recall']:.3f}", r["n_windows"], r["n_sequences"], f"{r['unknown_share']:.4f}"])
    os.replace(tmp, path)
    return path


def plot_results(rows: Seq[dict[str, Any]], path: str | os.PathLike, *, factor: str,
                 title: str = "", train_level: float | None = TRAIN_LEVEL) -> Path:
    """Precision and recall (two panels) against the level, one line per recognizer,
    each point annotated with its number of test windows (in the line's colour)."""
    import matplotlib  # noqa: PLC0415 (heavy: only for plots)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 (heavy: only for plots)

    names = list(dict.fromkeys(r["recognizer"] for r in rows))
    levels = sorted({r["level"] for r in rows})
    span = (levels[-1] - levels[0]) or 1.0
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    markers = ["o", "s", "^", "D", "v", "P", "X", "*"]
    series = {name: sorted((r for r in rows if r["recognizer"] == name), key=lambda r: r["level"])
              for name in names}
    for ax, metric in zip(axes, ("precision", "recall")):
        finite = [r[metric] for r in rows if math.isfinite(r[metric])] or [0.0, 100.0]
        y_lo, y_hi = max(0.0, min(finite) - 6.0), min(103.0, max(finite) + 5.0)
        ax.set_ylim(y_lo, y_hi)
        ax.set_xlim(levels[0] - 0.07 * span, levels[-1] + 0.07 * span)
        for i, name in enumerate(names):
            mine = series[name]
            ax.plot([r["level"] for r in mine], [r[metric] for r in mine], marker=markers[i % len(markers)],
                    color=colors[i % len(colors)], label=name, lw=1.6, ms=5, zorder=3)
        # n_windows beside each point: right of it, or left, or shifted, whichever is free
        gap = 0.048 * (y_hi - y_lo)
        for lv in levels:
            pts = sorted(((r[metric], i, r["n_windows"]) for i, name in enumerate(names)
                          for r in series[name] if r["level"] == lv and math.isfinite(r[metric])),
                         reverse=True)
            taken: dict[int, list[float]] = {1: [], -1: []}
            sides = (1, -1) if lv < levels[-1] else (-1, 1)
            for y, i, n in pts:
                best = None
                for k in range(0, 12):
                    for dy in ((0.0,) if k == 0 else (-k * gap / 2, k * gap / 2)):
                        for side in sides:
                            if all(abs(y + dy - t) >= gap for t in taken[side]):
                                best = (side, y + dy)
                                break
                        if best:
                            break
                    if best:
                        break
                side, ly = best or (sides[0], y)
                taken[side].append(ly)
                ax.annotate(f"{n}", (lv, ly), textcoords="offset points", xytext=(6 * side, 0),
                            ha="left" if side > 0 else "right", va="center", fontsize=6.5,
                            color=colors[i % len(colors)], zorder=4,
                            bbox=dict(boxstyle="square,pad=0.05", fc="white", ec="none", alpha=0.75))
        if train_level is not None and levels[0] <= train_level <= levels[-1]:
            ax.axvline(train_level, color="0.6", ls="--", lw=0.9, zorder=1)
        ax.set_xticks(levels, [f"{lv:g}\n(recipe,\ntraining)" if lv == train_level else f"{lv:g}"
                               for lv in levels])
        ax.set_xlabel(FACTOR_AXIS.get(factor, f"{factor} level"), fontsize=8)
        ax.set_ylabel(f"{metric} (%, per window)")
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(names)), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.035))
    fig.text(0.5, 0.008, "numbers beside the points: test windows behind each point (held-out subjects; "
             "an unknown answer counts as a miss)", ha="center", fontsize=7, color="0.35")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, metadata=png_metadata(WRITTEN_BY) if path.suffix.lower() == ".png" else None)
    plt.close(fig)
    return path


def format_table(rows: Seq[dict[str, Any]]) -> str:
    """The rows as an aligned text table."""
    width = max([len("recognizer")] + [len(r["recognizer"]) for r in rows])
    lines = [f"{'recognizer':<{width}}  {'level':>5}  {'prec':>6}  {'rec':>6}  {'windows':>7}  "
             f"{'seqs':>5}  {'unknown':>7}", "-" * (width + 48)]
    for r in rows:
        lines.append(f"{r['recognizer']:<{width}}  {r['level']:>5g}  {r['precision']:6.1f}  "
                     f"{r['recall']:6.1f}  {r['n_windows']:>7d}  {r['n_sequences']:>5d}  "
                     f"{100 * r['unknown_share']:6.1f}%")
    return "\n".join(lines)


# --- Command line ---------------------------------------------------------------------
def recipe_for(recipe_path: str | os.PathLike | None, data: str | os.PathLike | None) -> Recipe:
    """The recipe of a run: ``recipe_path`` (default `harsim.studies.demo.DEFAULT_RECIPE`), or with ``data``
    (a CAD-60 folder) ``recipe_path`` or `REAL_MOTION_RECIPE` reading its recordings from ``data``."""
    from harsim.studies.demo import DEFAULT_RECIPE  # noqa: PLC0415 (heavy: sklearn, pandas)

    if data is None:
        return load_recipe(recipe_path if recipe_path is not None else DEFAULT_RECIPE)
    path = recipe_path if recipe_path is not None else REAL_MOTION_RECIPE
    if not Path(data).is_dir():
        raise ValueError(f"--data {data}: not a folder")
    recipe = load_recipe(path, cad60=data)       # the recipe's own sources.cad60 need not exist
    if recipe.sources.builtin:
        raise ValueError(f"{path}: --data needs a recipe whose only source is CAD-60 (sources.builtin = false, "
                         "sources.cad60 set), like datasets/cad60-robustness.toml")
    return recipe


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="harsim robustness",
        description="Precision and recall of recognizers as one simulated effect grows: the recipe's "
                    "dataset is generated at each level (same clips and seeds, only the factor "
                    "changes), recognizers trained at level 1 on the first subjects are tested on "
                    "the held-out ones; writes robustness.csv / .png / .json.",
        epilog="Levels are multiples of the recipe's setting (1 = the recipe, 0 = off); see "
               "harsim/studies/robustness.py for each factor's mapping.")
    p.add_argument("--recipe", default=None, metavar="R",
                   help="recipe file (default datasets/daily-living.toml; with --data "
                        "datasets/cad60-robustness.toml)")
    p.add_argument("--data", default=None, metavar="CAD60_DIR",
                   help="real motion: replay the CAD-60 recordings of this folder on the humanoid and "
                        "re-observe them at each level (the recipe's sources.cad60; its only source must "
                        "be CAD-60); default output out/robustness-cad60-<factor>")
    p.add_argument("--model", action="append", default=None, metavar="M",
                   help="a saved model (.npz, recognizer train / harsim demo) or a spec "
                        "approach{1,2}:{de-forest,random-forest}; repeatable; default: all four specs")
    p.add_argument("--factor", choices=tuple(FACTORS), default="noise", help="what to vary (default noise)")
    p.add_argument("--levels", default=",".join(f"{v:g}" for v in DEFAULT_LEVELS), metavar="L,L,...",
                   help="levels, comma-separated (default 0,0.5,1,2,4)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default out/robustness-<factor>)")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="generated datasets (default $HARSIM_CACHE/robustness or the user cache folder's)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="generation processes and forest threads (default 1)")
    p.add_argument("--trees", type=int, default=100, metavar="N", help="trees per forest trained here (default 100)")
    p.add_argument("--unknown-threshold", type=unknown_threshold_arg, default=DEFAULT_UNKNOWN_THRESHOLD, metavar="S",
                   help=UNKNOWN_HELP)
    p.add_argument("--seed", type=int, default=None, metavar="N", help="override the recipe's seed")
    p.add_argument("--no-plot", action="store_true", help="no PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true",
                   help="overwrite robustness.csv / .png / .json in --out even if this command did not write them")
    return p


def main_robustness(argv: list[str] | None = None) -> int:
    """``harsim robustness [--recipe R] [--model M ...] [--factor F] [--levels L,...] [--out DIR] ...``.

    Returns 0 on success, 2 for bad arguments or a bad recipe, 1 when the run fails, 130 on Ctrl-C
    (`recognizer.exits`).
    """
    from harsim.datasets.dataset import DatasetError  # noqa: PLC0415 (heavy: pandas, pyarrow)
    from harsim.datasets.generate import GenerateError  # noqa: PLC0415 (heavy: pandas, pyarrow)

    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    try:
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if args.trees < 1:
            raise ValueError(f"--trees must be >= 1, got {args.trees}")
        levels = parse_levels(args.levels)
        models = [parse_model(m) for m in (args.model or DEFAULT_MODELS)]
        recipe = recipe_for(args.recipe, args.data)
        if args.seed is not None:
            recipe = recipe.with_seed(args.seed)
        if args.out is None:
            args.out = Path("out") / (f"robustness-cad60-{args.factor}" if args.data else f"robustness-{args.factor}")
        check_targets(args.out, plot=not args.no_plot, force=args.force)
    except (ValueError, RecipeError) as exc:
        return bad_input("harsim robustness", exc)
    try:
        result = run_robustness(recipe, args.factor, levels, models, out_dir=args.out, cache_dir=args.cache,
                                workers=args.workers, n_estimators=args.trees,
                                unknown_threshold=args.unknown_threshold, progress=not args.no_progress,
                                plot=not args.no_plot, force=args.force)
    except (GenerateError, DatasetError, RecipeError, ValueError, OSError) as exc:  # the run, once started
        return run_failed("harsim robustness", exc)
    except KeyboardInterrupt:
        print(f"harsim robustness: interrupted; finished sequences are kept in {args.cache or paths.cache_dir('robustness')}: rerun to resume",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print(format_table(result["rows"]))
    print(f"\ntrained at level {TRAIN_LEVEL:g} on {', '.join(result['train_subjects'])}; tested on "
          f"{', '.join(result['test_subjects'])}; {time.perf_counter() - t0:.1f} s")
    print(f"wrote {result['csv']}" + (f", {result['png']}" if result["png"] else ""))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main_robustness())
