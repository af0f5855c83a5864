"""``harsim sim2real``: how much of what synthetic data teaches holds on real people (issue 9).

The protocol, so the sim-to-real gap is one rerunnable number:

* **Real reference**: a recognizer trained on CAD-60 subjects ``data1`` and
  ``data2`` (each sequence plus its mirrored copy, as `ActivityModel.fit`).
* **Synthetic model**: the same recognizer trained on the recipe's generated
  dataset only (plus mirrored copies). The recipe must use the project's
  authored clips only: a recipe with ``sources.cad60`` set is refused, so no
  real recording enters the synthetic model, neither directly nor replayed on
  the humanoid. Its activities must be CAD-60 activities (default recipe
  ``datasets/sim2real.toml``: the 12 of them, 1,728 sequences).
* **Test**: every sequence of ``data3`` and ``data4`` (30 sequences), the
  originals only; 12 classes, no location given to the model, plain argmax
  (``unknown_threshold=0``); a window's label is the argmax of its class
  shares, a sequence's the argmax of its summed window shares (as
  `recognizer.model.WindowPrediction.sequence_label`).
* **Figures**: sequence accuracy, window recall (macro over the activities of
  the test set), each for sim and real, and their ratios (sim / real, ratio of
  the means over seeds). Everything is the mean over ``seeds`` forest seeds
  (the forest's ``random_state`` = seed k); the synthetic dataset is generated
  once from the recipe's seed (and cached). The classifier is the DE forest
  with the settings ``recognizer train`` uses (100 trees, the seed's DE
  parameters), or scikit-learn's seed forest (``--classifier rf``).
* **Discriminator** (the standard check of synthetic data fidelity): per
  activity, scikit-learn's ``RandomForestClassifier(n_estimators=200)`` learns
  to tell real from synthetic windows of that activity on the approach's
  features, 5-fold ``StratifiedGroupKFold`` grouped by sequence (no sequence's
  windows on both sides of a split); the out-of-fold real-vs-synthetic shares
  of all folds are pooled and scored by ROC AUC (0.5: indistinguishable, 1:
  always told apart); ``discriminator_auc`` is the mean over activities (and
  over ``discriminator_seeds`` of the forest seeds, which seed the forest and
  the fold shuffle; default the first only: one run takes about 45 s on 2
  cores against 1 s for the two recognizers of a seed, and the AUC moved by
  +-0.01 over seeds 0-4 in the first measurement). Its real
  windows come from ``data1`` and ``data2`` only, the *tuning* subjects: the
  discriminator is the tool that tells a simulator developer what to fix, and
  issue 9 lets simulator tuning look at subjects 1-2 only, so subjects 3-4 stay
  unseen by every tuning signal and the recognition figures measured on them
  stay honest. Original windows on both sides (no mirrored copies: the recipe
  mirrors a share of its clips itself). The features that separate the two
  most are ranked by the discriminator's impurity importances, averaged over
  folds, activities and seeds, and named by `recognizer.selection.feature_names`.
  ``discriminator_auc_real_pairs`` is the reference to read it by: the same
  discriminator (first seed) telling the training subjects' windows from the
  test subjects', two groups of real people. It is never a tuning signal.

``--tune`` is the tuning signal instead (`run_tune`): the synthetic model tested
on the tuning subjects ``data1`` and ``data2`` only, for ``--draws`` draws of the
recipe (its seed, seed + 1, ...; one draw moves Approach I's sequence accuracy
by up to 0.08 on them) and 3 forest seeds each; subjects 3-4 are not read. A
simulator change is chosen on it, then measured by the protocol above.

``--fit-posture RECIPE_OUT`` fits each activity's posture offsets and hand to
``data1`` and ``data2`` (`harsim.studies.posture_fit`; subjects 3-4 are not
read) and writes the recipe with them (`with_posture`); a fitted recipe refits
to itself.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tomllib
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence as Seq

import numpy as np
from tqdm import tqdm

from recognizer.cad60 import ACTIVITIES, SHORT_NAMES, read_dataset
from recognizer.cli import one_line_warnings
from recognizer.exits import EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_write, atomic_write_json, check_output, json_safe
from recognizer.forest import SEED_UNKNOWN_THRESHOLD, DEForestClassifier, seed_random_forest, unknown_threshold_for
from recognizer.outputs import json_ours, marked
from recognizer.selection import SelectionConfig, feature_names, n_features, sequence_windows
from recognizer.skeleton import J, Sequence

from harsim.datasets.dataset import read_dataset as read_synthetic
from harsim.datasets.generate import GenerateError, RunFailedError, clip_library
from harsim.paths import cache_dir, data_path
from harsim.datasets.recipe import Recipe, load_recipe, parse_recipe
from harsim.studies.posture_fit import fit_posture, posture_toml
from harsim.studies.robustness import dataset_for

__all__ = [
    "CLASSIFIERS", "DEFAULT_RECIPE", "REAL_TEST", "REAL_TRAIN", "WRITTEN_BY", "check_recipe", "discriminator",
    "format_table", "macro_recall", "main_sim2real", "make_classifier", "ratio", "run_sim2real",
    "body_frame", "motion_gap", "run_tune", "format_tune",
    "sequence_labels", "split_real", "stack_windows", "synthetic_sequences",
]

WRITTEN_BY = "harsim sim2real"  # the marker of its JSON (recognizer.outputs)
DEFAULT_RECIPE = data_path("datasets/sim2real.toml")
REAL_TRAIN = ("data1", "data2")  # the real reference's training subjects, and the tuning subjects
REAL_TEST = ("data3", "data4")   # where every figure is measured
CLASSIFIERS = ("de-forest", "rf")
DISCRIMINATOR_TREES = 200
DISCRIMINATOR_FOLDS = 5
TOP_FEATURES = 10
FIT_NOTE = "# Posture offsets fitted by harsim sim2real --fit-posture"  # the comment above the fitted tables


# --- inputs ---------------------------------------------------------------------------
def check_recipe(recipe: Recipe) -> None:
    """Refuse a recipe that could let a real recording into the synthetic model, or that has
    activities CAD-60 does not (ValueError, one line naming the recipe and the key)."""
    where = recipe.path or recipe.name
    if recipe.sources.cad60 is not None:
        raise ValueError(f"{where}: sources.cad60 is set ({recipe.sources.cad60}): the synthetic model of "
                         "harsim sim2real must see no real recording, neither directly nor replayed on the "
                         "humanoid; use built-in clips only (sources.cad60 = \"\")")
    if not recipe.sources.builtin:
        raise ValueError(f"{where}: sources.builtin is false: harsim sim2real trains on the built-in clips")
    acts = recipe.sources.activities
    if not acts:
        raise ValueError(f"{where}: sources.activities is [] (every built-in clip, also activities CAD-60 "
                         f"does not have): list CAD-60's activities, as datasets/sim2real.toml does")
    foreign = [a for a in acts if a not in ACTIVITIES]
    if foreign:
        raise ValueError(f"{where}: sources.activities: {foreign} are not CAD-60 activities "
                         f"(the test has CAD-60's 12 classes)")


def synthetic_sequences(recipe: Recipe, *, workers: int = 1, cache: str | os.PathLike | None = None,
                        progress: bool = True) -> tuple[list[Sequence], Path]:
    """Generate (or reuse, from the cache) the recipe's dataset; returns its sequences and folder."""
    check_recipe(recipe)
    folder = dataset_for(recipe, Path(cache) if cache is not None else cache_dir("sim2real"), workers=workers,
                         progress=progress)
    return read_synthetic(folder), folder


def split_real(sequences: Seq[Sequence]) -> tuple[list[Sequence], list[Sequence]]:
    """(training: data1 + data2, test: data3 + data4) among CAD-60's 12 activities."""
    keep = [s for s in sequences if s.activity in ACTIVITIES]
    train = [s for s in keep if s.meta.get("subject") in REAL_TRAIN]
    test = [s for s in keep if s.meta.get("subject") in REAL_TEST]
    for name, part, subjects in (("training", train, REAL_TRAIN), ("test", test, REAL_TEST)):
        found = {s.meta.get("subject") for s in part}
        if found != set(subjects):
            raise ValueError(f"CAD-60 data: the {name} subjects {list(subjects)} are needed, found "
                             f"{sorted(found) or 'none'}")
    return train, test


# --- windows and the sequence rule ---------------------------------------------------
def stack_windows(sequences: Seq[Sequence], config: SelectionConfig, *, mirror: bool,
                  progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, y, group) of the windows of ``sequences``: ``group`` is the index of the sequence a
    window came from (its mirrored copy's windows, with ``mirror``, share the index)."""
    return _stack(sequences, config, mirror=mirror, progress=progress)[:3]


def _stack(sequences: Seq[Sequence], config: SelectionConfig, *, mirror: bool,
           progress: Callable[[int], None] | None = None):
    """`stack_windows` plus ``copy`` (n,) bool: the rows of mirrored copies (the others are exactly the
    windows of ``mirror=False``, in the same order)."""
    xs, ys, gs, cs = [], [], [], []
    for i, seq in enumerate(sequences):
        for m in (False, True) if mirror else (False,):
            w = sequence_windows(seq, config, mirror=m)
            xs.append(w.X)
            ys += [seq.activity] * len(w.X)
            gs += [i] * len(w.X)
            cs += [m] * len(w.X)
        if progress:
            progress(1)
    if not xs:
        raise ValueError("no sequences")
    return np.concatenate(xs), np.asarray(ys, dtype=object), np.asarray(gs, dtype=np.int64), np.asarray(cs, dtype=bool)


def _top_features(importances: np.ndarray, config: SelectionConfig, k: int = TOP_FEATURES) -> list[dict[str, Any]]:
    """The ``k`` features of largest importance: index, name (`feature_names`), importance."""
    names = feature_names(config)
    order = np.argsort(importances)[::-1][:k]
    return [{"index": int(j), "name": names[j], "importance": float(importances[j])} for j in order]


def sequence_labels(proba: np.ndarray, groups: np.ndarray, classes: Seq[str], n_groups: int) -> np.ndarray:
    """Per sequence 0..n_groups-1, the class with the largest summed window share (`ActivityModel`'s
    rule); a sequence without windows gets ``None``."""
    proba = np.asarray(proba, dtype=float)
    groups = np.asarray(groups, dtype=np.int64)
    sums = np.zeros((n_groups, proba.shape[1]))
    np.add.at(sums, groups, proba)
    has = np.bincount(groups, minlength=n_groups) > 0
    classes = np.asarray(classes, dtype=object)
    out = classes[np.argmax(sums, axis=1)].astype(object)
    out[~has] = None
    return out


def per_activity_recall(y_true: np.ndarray, y_pred: np.ndarray, activities: Seq[str]) -> dict[str, float]:
    """Recall (share, 0-1) of each activity that has windows in ``y_true``."""
    y_true, y_pred = np.asarray(y_true, dtype=object), np.asarray(y_pred, dtype=object)
    return {a: float(np.mean(y_pred[y_true == a] == a)) for a in activities if np.any(y_true == a)}


def macro_recall(y_true: np.ndarray, y_pred: np.ndarray, activities: Seq[str] | None = None) -> float:
    """Mean over activities (those of ``y_true`` when not given) of the per-activity recall (0-1)."""
    acts = sorted(set(np.asarray(y_true, dtype=object))) if activities is None else activities
    r = per_activity_recall(y_true, y_pred, acts)
    return float(np.mean(list(r.values()))) if r else float("nan")


def ratio(sim: float | None, real: float | None) -> float | None:
    """sim / real; None when either is missing or real is 0."""
    if sim is None or real is None or not np.isfinite(sim) or not np.isfinite(real) or real == 0:
        return None
    return float(sim) / float(real)


# --- classifiers ----------------------------------------------------------------------
def make_classifier(classifier: str, n_feat: int, seed: int, n_jobs: int | None = None):
    """The recognizer's forest: ``recognizer train``'s DE forest (its defaults, argmax), or
    scikit-learn's seed forest (`recognizer.forest.seed_random_forest`)."""
    if classifier == "de-forest":
        return DEForestClassifier(unknown_threshold=0.0, random_state=seed, n_jobs=n_jobs)
    if classifier == "rf":
        return seed_random_forest(n_feat, random_state=seed, n_jobs=n_jobs)
    raise ValueError(f"classifier: expected one of {CLASSIFIERS}, got {classifier!r}")


def _fit_predict(classifier: str, n_feat: int, seed: int, n_jobs: int | None, X: np.ndarray, y: np.ndarray,
                 X_test: np.ndarray, labels: Seq[str]) -> tuple[np.ndarray, np.ndarray]:
    """Fit `make_classifier` on (X, y); (class shares in the order of ``labels``, argmax labels) of X_test."""
    clf = make_classifier(classifier, n_feat, seed, n_jobs)
    clf.fit(X, y)
    proba = _full_proba(clf, X_test, labels)
    return proba, np.asarray(labels, dtype=object)[np.argmax(proba, axis=1)]


def _full_proba(clf, X: np.ndarray, labels: Seq[str]) -> np.ndarray:
    """Class shares in the order of ``labels`` (0 for classes the model never saw)."""
    p = clf.predict_proba(X)
    out = np.zeros((len(X), len(labels)))
    col = {a: i for i, a in enumerate(labels)}
    for j, c in enumerate(clf.classes_):
        out[:, col[str(c)]] = p[:, j]
    return out


# --- the discriminator ----------------------------------------------------------------
def discriminator(X_real: np.ndarray, y_real: np.ndarray, g_real: np.ndarray, X_sim: np.ndarray,
                  y_sim: np.ndarray, g_sim: np.ndarray, *, seed: int = 0, n_splits: int = DISCRIMINATOR_FOLDS,
                  n_estimators: int = DISCRIMINATOR_TREES, n_jobs: int | None = None,
                  activities: Seq[str] | None = None,
                  progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Real-vs-synthetic ROC AUC per activity, and the mean impurity importances.

    For each activity with windows on both sides, a RandomForestClassifier(``n_estimators``,
    ``random_state=seed``) is cross-validated with StratifiedGroupKFold(``n_splits``, shuffled with
    ``seed``) grouped by sequence (``g_real`` / ``g_sim``: sequence indices, kept apart); the
    out-of-fold shares of "real" are pooled over the folds and scored with ROC AUC. An activity
    needs at least 2 sequences on each side (else its AUC is None and it is skipped).

    Returns ``{"auc": mean over activities, "per_activity": {activity: auc}, "importances": (n_features,)
    mean over folds and activities}``.
    """
    from sklearn.ensemble import RandomForestClassifier  # noqa: PLC0415 (heavy: ~0.5 s, only for the discriminator)
    from sklearn.metrics import roc_auc_score  # noqa: PLC0415 (heavy: only for the discriminator)
    from sklearn.model_selection import StratifiedGroupKFold  # noqa: PLC0415 (heavy: only for the discriminator)

    y_real, y_sim = np.asarray(y_real, dtype=object), np.asarray(y_sim, dtype=object)
    acts = sorted(set(y_real) & set(y_sim)) if activities is None else list(activities)
    per, imps = {}, []
    for a in acts:
        r, s = y_real == a, y_sim == a
        gr, gs = np.unique(g_real[r]), np.unique(g_sim[s])
        if len(gr) < 2 or len(gs) < 2:
            per[a] = None
            if progress:
                progress(1)
            continue
        X = np.concatenate([X_real[r], X_sim[s]])
        y = np.r_[np.ones(r.sum(), dtype=np.int64), np.zeros(s.sum(), dtype=np.int64)]
        groups = np.r_[g_real[r], g_sim[s] + int(g_real.max()) + 1]  # distinct ids on both sides
        k = min(n_splits, len(np.unique(groups)))
        cv = StratifiedGroupKFold(n_splits=k, shuffle=True, random_state=seed)
        oof = np.full(len(y), np.nan)
        fold_imps = []
        with warnings.catch_warnings():  # the real side has only 2-6 sequences: fewer than the folds
            warnings.filterwarnings("ignore", message="The least populated class", category=UserWarning)
            splits = list(cv.split(X, y, groups))
        for tr, te in splits:
            if len(np.unique(y[tr])) < 2:  # a fold without one side: its test windows cannot be scored
                continue
            rf = RandomForestClassifier(n_estimators=n_estimators, random_state=seed, n_jobs=n_jobs)
            rf.fit(X[tr], y[tr])
            oof[te] = rf.predict_proba(X[te])[:, list(rf.classes_).index(1)]
            fold_imps.append(rf.feature_importances_)
        ok = np.isfinite(oof)  # every window is scored once, unless a fold lacked one side
        per[a] = float(roc_auc_score(y[ok], oof[ok])) if len(np.unique(y[ok])) == 2 else None
        if fold_imps:
            imps.append(np.mean(fold_imps, axis=0))
        if progress:
            progress(1)
    scored = [v for v in per.values() if v is not None]
    return {"auc": float(np.mean(scored)) if scored else None, "per_activity": per,
            "importances": np.mean(imps, axis=0) if imps else np.zeros(X_real.shape[1])}


def feature_layout(approach: int) -> str:
    """One line on the order of the feature columns (for reading indices)."""
    if approach == 1:
        return ("Approach I (566): v_max (36), theta_max (36), delta_max (210), v_min, theta_min, delta_min, "
                "lcov_p, lcov_theta")
    return ("Approach II (264): theta_first (36), normal_first (24), v_max (36), omega_max (36), v_min (36), "
            "omega_min (36), theta_last (36), normal_last (24)")


# --- motion gap ------------------------------------------------------------------------
def body_frame(positions: np.ndarray) -> np.ndarray:
    """(T, 15, 3) joints relative to TORSO in the person's own frame, metres: x from the left to
    the right shoulder, y up the trunk (TORSO -> NECK), z = x cross y (negative in front of the
    body). Where the person stands and faces, and the camera, drop out."""
    P = np.asarray(positions, dtype=np.float64)
    o = P[:, J["TORSO"]]
    y = P[:, J["NECK"]] - o
    y = y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-9)
    x = P[:, J["R_SHOULDER"]] - P[:, J["L_SHOULDER"]]
    x = x - (x * y).sum(axis=1, keepdims=True) * y
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    return np.einsum("tij,tkj->tki", R, P - o[:, None])


def motion_gap(real: Seq[Sequence], synthetic: Seq[Sequence], *, top: int = 3) -> dict[str, Any]:
    """Per activity: where each joint sits on average in the person's frame (`body_frame`), real
    against synthetic, and the joints that differ most (the motion realism of issue 9: what a
    clip should change, measured on the real people given, e.g. CAD-60 subjects 1-2)."""
    out: dict[str, Any] = {}
    names = list(J)
    for act in sorted({s.activity for s in real} & {s.activity for s in synthetic}):
        r = np.concatenate([body_frame(s.positions) for s in real if s.activity == act]).mean(axis=0)
        m = np.concatenate([body_frame(s.positions) for s in synthetic if s.activity == act]).mean(axis=0)
        dist = np.linalg.norm(r - m, axis=1)
        order = np.argsort(-dist, kind="stable")[:top]
        out[act] = {"mean_distance_m": float(dist.mean()),
                    "worst": [{"joint": names[j], "distance_m": float(dist[j]), "real": r[j].round(3).tolist(),
                               "synthetic": m[j].round(3).tolist()} for j in order]}
    return out


# --- the protocol ---------------------------------------------------------------------
def run_sim2real(real: Seq[Sequence], synthetic: Seq[Sequence], *, approach: int = 2,
                 seeds: Seq[int] = (0, 1, 2, 3, 4), classifier: str = "de-forest", n_jobs: int | None = None,
                 discriminator_folds: int = DISCRIMINATOR_FOLDS, discriminator_trees: int = DISCRIMINATOR_TREES,
                 discriminator_seeds: int = 1, progress: bool = False) -> dict[str, Any]:
    """The sim-to-real protocol (module docstring) on CAD-60 ``real`` sequences (``meta["subject"]``
    data1..data4) and ``synthetic`` ones; returns the JSON-ready result (without ``written_by``)."""
    if classifier not in CLASSIFIERS:
        raise ValueError(f"classifier: expected one of {CLASSIFIERS}, got {classifier!r}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: at least one forest seed is needed")
    foreign = sorted({s.activity for s in synthetic} - set(ACTIVITIES))
    if foreign:
        raise ValueError(f"synthetic sequences of activities CAD-60 does not have: {foreign}")
    if not synthetic:
        raise ValueError("no synthetic sequences")
    train, test = split_real(real)
    config = SelectionConfig(approach=approach)
    n_feat = n_features(config)
    t_start = time.perf_counter()

    def bar(total, desc):
        b = tqdm(total=total, desc=desc, unit="", leave=False, file=sys.stderr, disable=not progress)
        return b, (lambda k: b.update(k))

    b, up = bar(len(train) + len(test) + len(synthetic), "windows")
    with b:
        Xr, yr, gr, cr = _stack(train, config, mirror=True, progress=up)
        Xs, ys, gs, cs = _stack(synthetic, config, mirror=True, progress=up)
        Xt, yt, gt = stack_windows(test, config, mirror=False, progress=up)
    t_windows = time.perf_counter() - t_start
    # the discriminator's inputs: original windows only (mirror=False rows)
    Xr0, yr0, gr0 = Xr[~cr], yr[~cr], gr[~cr]
    Xs0, ys0, gs0 = Xs[~cs], ys[~cs], gs[~cs]
    labels = list(ACTIVITIES)
    test_acts = [a for a in labels if np.any(yt == a)]
    seq_true = np.array([s.activity for s in test], dtype=object)

    per_seed = []
    auto_threshold = unknown_threshold_for(len(labels))
    t0 = time.perf_counter()
    b, up = bar(len(seeds), "forests")
    with b:
        for seed in seeds:
            row: dict[str, Any] = {"seed": seed}
            for side, (X, y) in (("sim", (Xs, ys)), ("real", (Xr, yr))):
                proba, pred = _fit_predict(classifier, n_feat, seed, n_jobs, X, y, Xt, labels)
                seq_pred = sequence_labels(proba, gt, labels, len(test))
                hits = seq_pred == seq_true
                row[side] = {
                    "sequence_accuracy": float(np.mean(hits)),
                    "window_recall": macro_recall(yt, pred, test_acts),
                    "window_recall_per_activity": per_activity_recall(yt, pred, test_acts),
                    "sequence_hits_per_activity": {a: int(hits[seq_true == a].sum()) for a in test_acts},
                    "sequence_predictions": [str(p) for p in seq_pred],
                    "window_predictions": pred,
                    # what the unknown rule would reject (the figures above are argmax)
                    "unknown_share_seed_rule": float(np.mean(proba.max(axis=1) < SEED_UNKNOWN_THRESHOLD)),
                    "unknown_share_auto": float(np.mean(proba.max(axis=1) < auto_threshold)),
                }
            row["sequence_ratio"] = ratio(row["sim"]["sequence_accuracy"], row["real"]["sequence_accuracy"])
            row["window_ratio"] = ratio(row["sim"]["window_recall"], row["real"]["window_recall"])
            per_seed.append(row)
            up(1)
    t_forests = time.perf_counter() - t0

    t0 = time.perf_counter()
    disc_acts = [a for a in labels if np.any(yr0 == a) and np.any(ys0 == a)]
    discs = []
    disc_seeds = seeds[:max(1, int(discriminator_seeds))]
    b, up = bar((len(disc_seeds) + 1) * len(disc_acts), "discriminator")
    with b:
        for seed in disc_seeds:
            discs.append(discriminator(Xr0, yr0, gr0, Xs0, ys0, gs0, seed=seed, n_splits=discriminator_folds,
                                       n_estimators=discriminator_trees, n_jobs=n_jobs, activities=disc_acts,
                                       progress=up))
        # the reference: the same discriminator telling two groups of real people apart (the
        # training subjects from the test subjects, original windows): what the AUC of data as
        # real as real looks like under this protocol. It is a figure to read the AUC by, not a
        # tuning signal (`run_tune` never computes it).
        pairs = discriminator(Xr0, yr0, gr0, Xt, yt, gt, seed=disc_seeds[0], n_splits=discriminator_folds,
                              n_estimators=discriminator_trees, n_jobs=n_jobs, activities=disc_acts, progress=up)
    t_disc = time.perf_counter() - t0

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    seq_sim = mean([r["sim"]["sequence_accuracy"] for r in per_seed])
    seq_real = mean([r["real"]["sequence_accuracy"] for r in per_seed])
    win_sim = mean([r["sim"]["window_recall"] for r in per_seed])
    win_real = mean([r["real"]["window_recall"] for r in per_seed])
    n_seq = {a: int(np.sum(seq_true == a)) for a in test_acts}
    def taken_for(side, a):
        """The wrong answers to ``a``'s test windows, as shares of its windows, pooled over seeds (top 3)."""
        wrong = np.concatenate([r[side]["window_predictions"][(yt == a)] for r in per_seed])
        wrong = wrong[wrong != a]
        names, counts = np.unique(wrong.astype(str), return_counts=True)
        top = np.argsort(-counts, kind="stable")[:3]
        total = len(seeds) * int(np.sum(yt == a))
        return {str(names[i]): float(counts[i] / total) for i in top}

    per_activity = {}
    for a in test_acts:
        per_activity[a] = {
            "test_sequences": n_seq[a],
            "test_windows": int(np.sum(yt == a)),
            "window_recall_sim": mean([r["sim"]["window_recall_per_activity"][a] for r in per_seed]),
            "window_recall_real": mean([r["real"]["window_recall_per_activity"][a] for r in per_seed]),
            "sequence_hits_sim": mean([r["sim"]["sequence_hits_per_activity"][a] for r in per_seed]),
            "sequence_hits_real": mean([r["real"]["sequence_hits_per_activity"][a] for r in per_seed]),
            "discriminator_auc": mean([d["per_activity"].get(a) for d in discs]),
            "discriminator_auc_real_pairs": pairs["per_activity"].get(a),
            "windows_taken_for_sim": taken_for("sim", a),
            "windows_taken_for_real": taken_for("real", a),
        }
    top = _top_features(np.mean([d["importances"] for d in discs], axis=0), config)
    return {
        "sequence_accuracy_sim": seq_sim,
        "sequence_accuracy_real": seq_real,
        "sequence_ratio": ratio(seq_sim, seq_real),
        "window_recall_sim": win_sim,
        "window_recall_real": win_real,
        "window_ratio": ratio(win_sim, win_real),
        "discriminator_auc": mean([d["auc"] for d in discs]),
        "discriminator_auc_real_pairs": pairs["auc"],
        # body-frame joint positions, real training subjects vs synthetic (what the clips miss)
        "motion_gap": motion_gap(train, synthetic),
        # share of the test windows the unknown rule would reject: the seed's 0.45 and the scaled
        # min(0.45, 2 / classes) (issue 9 item 3); the accuracies above use argmax
        "unknown_share_seed_rule_sim": mean([r["sim"]["unknown_share_seed_rule"] for r in per_seed]),
        "unknown_share_seed_rule_real": mean([r["real"]["unknown_share_seed_rule"] for r in per_seed]),
        "unknown_share_auto_sim": mean([r["sim"]["unknown_share_auto"] for r in per_seed]),
        "unknown_share_auto_real": mean([r["real"]["unknown_share_auto"] for r in per_seed]),
        "unknown_threshold_auto": auto_threshold,
        "per_activity": per_activity,
        "top_features": top,
        "feature_layout": feature_layout(approach),
        "per_seed": [{"seed": r["seed"],
                      "sequence_accuracy_sim": r["sim"]["sequence_accuracy"],
                      "sequence_accuracy_real": r["real"]["sequence_accuracy"],
                      "sequence_ratio": r["sequence_ratio"],
                      "window_recall_sim": r["sim"]["window_recall"],
                      "window_recall_real": r["real"]["window_recall"],
                      "window_ratio": r["window_ratio"],
                      "sequence_predictions_sim": r["sim"]["sequence_predictions"],
                      "sequence_predictions_real": r["real"]["sequence_predictions"]}
                     for r in per_seed],
        "discriminator_per_seed": [{"seed": s, "auc": d["auc"], "per_activity": d["per_activity"]}
                                   for s, d in zip(disc_seeds, discs)],
        "test_sequences": [{"id": s.meta.get("id"), "subject": s.meta.get("subject"), "activity": s.activity}
                           for s in test],
        "settings": {
            "approach": approach,
            "n_features": n_feat,
            "classifier": classifier,
            "classifier_params": make_classifier(classifier, n_feat, 0).get_params(),
            "unknown_threshold": 0.0,
            "sequence_rule": "argmax of the summed window shares",
            "seeds": seeds,
            "classes": labels,
            "real_train_subjects": list(REAL_TRAIN),
            "real_test_subjects": list(REAL_TEST),
            "mirrored_training_copies": True,
            "discriminator": {"model": f"sklearn RandomForestClassifier(n_estimators={discriminator_trees})",
                              "cv": f"StratifiedGroupKFold({discriminator_folds}) by sequence, out-of-fold "
                                    "shares pooled per activity",
                              "real_subjects": list(REAL_TRAIN), "mirrored": False, "seeds": disc_seeds,
                              "activities": disc_acts},
            "counts": {"real_train_sequences": len(train), "real_test_sequences": len(test),
                       "synthetic_sequences": len(synthetic), "real_train_windows": int(len(Xr)),
                       "synthetic_train_windows": int(len(Xs)), "test_windows": int(len(Xt)),
                       "discriminator_real_windows": int(len(Xr0)),
                       "discriminator_synthetic_windows": int(len(Xs0))},
            "seconds": {"windows": t_windows, "forests": t_forests, "discriminator": t_disc,
                        "total": time.perf_counter() - t_start},
        },
    }


# --- the tuning signal ----------------------------------------------------------------
def run_tune(real: Seq[Sequence], draws: Seq[Seq[Sequence]], *, approach: int = 2, seeds: Seq[int] = (0, 1, 2),
             classifier: str = "de-forest", n_jobs: int | None = None, discriminator_draws: int = 0,
             discriminator_trees: int = DISCRIMINATOR_TREES) -> dict[str, Any]:
    """The tuning signal of issue 9: the synthetic model tested on the *tuning* subjects (``data1``
    and ``data2``, originals only), for each synthetic draw (the same recipe at other seeds) and
    forest seed; returns the JSON-ready result. Subjects 3-4 are not read: a simulator change is
    chosen on this, and `run_sim2real` measures it.

    ``discriminator_draws = k``: also the real-vs-synthetic discriminator (`discriminator`, forest
    seed 0) of the tuning subjects' windows against each of the first k draws (originals only, as
    in `run_sim2real`, whose ``discriminator_auc`` is this figure for its one draw):
    ``discriminator_auc`` is the mean over those draws, ``discriminator_per_activity`` and
    ``discriminator_top_features`` those of the first."""
    if not draws:
        raise ValueError("no synthetic draws")
    train, _ = split_real(real)
    config = SelectionConfig(approach=approach)
    n_feat = n_features(config)
    labels = list(ACTIVITIES)
    Xt, yt, gt = stack_windows(train, config, mirror=False)
    seq_true = np.array([s.activity for s in train], dtype=object)
    acts = [a for a in labels if np.any(yt == a)]
    rows, originals = [], []
    for k, synthetic in enumerate(draws):
        Xs, ys, gs, copy = _stack(synthetic, config, mirror=True)
        if k < discriminator_draws:                      # the discriminator's inputs: original windows only
            originals.append((Xs[~copy], ys[~copy], gs[~copy]))
        for seed in seeds:
            proba, pred = _fit_predict(classifier, n_feat, int(seed), n_jobs, Xs, ys, Xt, labels)
            per = per_activity_recall(yt, pred, acts)
            rows.append({"draw": k, "seed": int(seed),
                         "sequence_accuracy": float(np.mean(sequence_labels(proba, gt, labels, len(train)) == seq_true)),
                         "window_recall": float(np.mean(list(per.values()))), "window_recall_per_activity": per})

    def mean(key, draw=None):
        return float(np.mean([r[key] for r in rows if draw is None or r["draw"] == draw]))
    disc = {}
    if originals:
        discs = [discriminator(Xt, yt, gt, Xs0, ys0, gs0, seed=0, n_estimators=discriminator_trees, n_jobs=n_jobs,
                               activities=[a for a in acts if np.any(ys0 == a)]) for Xs0, ys0, gs0 in originals]
        scored = [d["auc"] for d in discs if d["auc"] is not None]
        disc = {"discriminator_auc": float(np.mean(scored)) if scored else None,
                "discriminator_draws": len(discs), "discriminator_per_activity": discs[0]["per_activity"],
                "discriminator_top_features": [f["name"] for f in _top_features(discs[0]["importances"], config, 5)]}
    return {
        **disc,
        "mode": "tune", "tested_on": list(REAL_TRAIN), "draws": len(draws),
        "sequence_accuracy_sim": mean("sequence_accuracy"), "window_recall_sim": mean("window_recall"),
        "per_draw": [{"sequence_accuracy_sim": mean("sequence_accuracy", k), "window_recall_sim": mean("window_recall", k)}
                     for k in range(len(draws))],
        "per_activity": {a: float(np.mean([r["window_recall_per_activity"][a] for r in rows])) for a in acts},
        "runs": rows,
        "settings": {"approach": approach, "classifier": classifier, "seeds": [int(x) for x in seeds],
                     "test_sequences": len(train)},
    }


def format_tune(result: dict) -> str:
    s = result["settings"]
    lines = [f"sim2real --tune, Approach {s['approach']} + {s['classifier']}: the synthetic model tested on "
             f"{'+'.join(result['tested_on'])} ({s['test_sequences']} seq.), {result['draws']} draws x forest seeds "
             f"{s['seeds']}"]
    for k, d in enumerate(result["per_draw"]):
        lines.append(f"  draw {k} (recipe seed {result['recipe_seeds'][k]}): sequence accuracy "
                     f"{_pct(d['sequence_accuracy_sim'])}%  window recall {_pct(d['window_recall_sim'])}%")
    lines.append(f"  mean: sequence accuracy {_pct(result['sequence_accuracy_sim'])}%  window recall "
                 f"{_pct(result['window_recall_sim'])}%")
    if "discriminator_auc" in result:
        auc = result["discriminator_auc"]
        lines.append(f"  discriminator AUC (real {'+'.join(result['tested_on'])} against the first "
                     f"{result['discriminator_draws']} draw(s)): {'-' if auc is None else f'{auc:.3f}'}; features that "
                     f"separate them most: {', '.join(result['discriminator_top_features'])}")
    lines += [f"    {SHORT_NAMES.get(a, a):<20} {_pct(v)}%" for a, v in result["per_activity"].items()]
    return "\n".join(lines)


def _pct(v) -> str:
    return "     -" if v is None else f"{100 * v:6.1f}"


def format_table(result: dict) -> str:
    """Sim vs real per activity, the summary and the separating features."""
    s = result["settings"]
    lines = [f"sim2real, Approach {s['approach']} + {s['classifier']}, mean over seeds {s['seeds']}: trained on "
             f"synthetic ({s['counts']['synthetic_sequences']} seq.) vs real {'+'.join(s['real_train_subjects'])}; "
             f"tested on {'+'.join(s['real_test_subjects'])} ({s['counts']['real_test_sequences']} seq., 12 classes, "
             "argmax)",
             f"{'activity':<22} {'win rec sim':>11} {'real':>6} {'seq hits sim':>12} {'real':>5} {'of':>3} "
             f"{'disc AUC':>8}", "-" * 74]
    for a, m in result["per_activity"].items():
        auc = "     -" if m["discriminator_auc"] is None else f"{m['discriminator_auc']:8.3f}"
        lines.append(f"{SHORT_NAMES.get(a, a):<22} {_pct(m['window_recall_sim']):>11} {_pct(m['window_recall_real'])} "
                     f"{m['sequence_hits_sim']:12.1f} {m['sequence_hits_real']:5.1f} {m['test_sequences']:3d} {auc:>8}")

    def r(v):
        return "-" if v is None else f"{v:.3f}"

    lines += ["-" * 74, "the synthetic model's commonest wrong answers (share of the activity's test windows):"]
    for a, m in result["per_activity"].items():
        wrong = ", ".join(f"{SHORT_NAMES.get(k, k)} {100 * v:.0f}%" for k, v in m["windows_taken_for_sim"].items())
        lines.append(f"  {SHORT_NAMES.get(a, a):<20} -> {wrong or '-'}")
    lines += ["-" * 74,
              f"sequence accuracy  sim {_pct(result['sequence_accuracy_sim'])}%  real "
              f"{_pct(result['sequence_accuracy_real'])}%  ratio {r(result['sequence_ratio'])}",
              f"window recall      sim {_pct(result['window_recall_sim'])}%  real "
              f"{_pct(result['window_recall_real'])}%  ratio {r(result['window_ratio'])}  (macro over activities)",
              f"discriminator AUC  {r(result['discriminator_auc'])}  (real {'+'.join(s['real_train_subjects'])} vs "
              "synthetic, per activity, 0.5 = indistinguishable)",
              f"                   {r(result['discriminator_auc_real_pairs'])}  (the same, real "
              f"{'+'.join(s['real_train_subjects'])} vs real {'+'.join(s['real_test_subjects'])}: two groups of "
              "real people)",
              f"unknown rule (not applied above): rejects sim {_pct(result['unknown_share_seed_rule_sim'])}% / real "
              f"{_pct(result['unknown_share_seed_rule_real'])}% of the test windows at 0.45, sim "
              f"{_pct(result['unknown_share_auto_sim'])}% / real {_pct(result['unknown_share_auto_real'])}% at "
              f"auto = {result['unknown_threshold_auto']:.3g}",
              "features that separate real from synthetic most (discriminator impurity importance):"]
    tail = ["", f"motion gap, {'+'.join(s['real_train_subjects'])} vs synthetic: mean joint position in the person's "
                "frame (x right, y up the trunk, z < 0 in front; m), the joints that differ most:"]
    for t in result["top_features"]:
        lines.append(f"  {t['index']:4d}  {t['name']:<34} {t['importance']:.4f}")
    lines.append(f"  ({result['feature_layout']})")
    for a, g in (result.get("motion_gap") or {}).items():
        worst = "; ".join(f"{w['joint']} {w['distance_m']:.2f} (real {_xyz(w['real'])} / sim {_xyz(w['synthetic'])})"
                          for w in g["worst"])
        tail.append(f"  {SHORT_NAMES.get(a, a):<20} mean {g['mean_distance_m']:.2f} | {worst}")
    return "\n".join(lines + (tail if result.get("motion_gap") else []))


def _xyz(v) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


# --- command line ---------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="harsim sim2real", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="CAD-60 folder holding data1..data4")
    ap.add_argument("--recipe", default=str(DEFAULT_RECIPE),
                    help="synthetic dataset recipe, built-in clips only (default datasets/sim2real.toml)")
    ap.add_argument("--approach", type=int, choices=(1, 2), default=2)
    ap.add_argument("--classifier", choices=CLASSIFIERS, default="de-forest",
                    help="de-forest: recognizer train's DE forest (default); rf: scikit-learn's seed forest")
    ap.add_argument("--seeds", type=int, default=None,
                    help="forest seeds 0..N-1 the figures are averaged over (default 5; 3 per draw with --tune)")
    ap.add_argument("--discriminator-seeds", type=int, default=1,
                    help="how many of the forest seeds the discriminator is also run with (default 1: seed 0; "
                         "one run costs about 45 s on 2 cores)")
    ap.add_argument("--workers", type=int, default=1, help="generation processes and forest threads")
    ap.add_argument("--cache", default=None, help="where the synthetic dataset is kept (default $HARSIM_CACHE/sim2real or the user cache folder)")
    ap.add_argument("--tune", action="store_true",
                    help="the tuning signal instead: the synthetic model tested on data1+data2 (the tuning "
                         "subjects; data3-4 are not read), over --draws draws of the recipe")
    ap.add_argument("--draws", type=int, default=3,
                    help="with --tune: the recipe at seeds seed, seed+1, ... (default 3)")
    ap.add_argument("--discriminator-draws", type=int, default=0, metavar="K",
                    help="with --tune: also the real-vs-synthetic discriminator AUC of data1+data2 against the "
                         "first K draws (about 45 s each on 2 cores; default 0: off)")
    ap.add_argument("--fit-posture", default=None, metavar="RECIPE_OUT",
                    help="instead: fit each activity's posture offsets to data1+data2 (harsim.studies.posture_fit; "
                         "data3-4 are not read) and write the recipe with those [posture] tables and the "
                         "people's hand ([views] mirror_probability) to RECIPE_OUT")
    ap.add_argument("--json", required=True, help="write the figures here (JSON)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--force", action="store_true", help="overwrite --json even if harsim sim2real did not write it")
    return ap


def main_sim2real(argv: list[str] | None = None) -> int:
    with one_line_warnings(WRITTEN_BY):
        return _main(argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.seeds is None:
        args.seeds = 3 if args.tune else 5
    try:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if args.discriminator_draws and not args.tune:
            raise ValueError("--discriminator-draws applies to --tune (the protocol's own discriminator: "
                             "--discriminator-seeds)")
        check_output(args.json, force=args.force, ours=json_ours(WRITTEN_BY), kind="file", what=WRITTEN_BY)
        recipe = load_recipe(args.recipe)
        check_recipe(recipe)
        if not Path(args.data).is_dir():
            raise FileNotFoundError(f"--data {args.data}: no such folder")
        real = read_dataset(args.data)
        split_real(real)  # the subjects are there, before generating anything
        if args.tune and args.fit_posture:
            raise ValueError("--tune and --fit-posture are two different runs: give one")
        if args.tune:
            return _tune(args, recipe, real)
        if args.fit_posture:
            return _fit_posture(args, recipe, real)
        t0 = time.perf_counter()
        synth, folder = synthetic_sequences(recipe, workers=args.workers, cache=args.cache,
                                            progress=not args.quiet)
        t_gen = time.perf_counter() - t0
        result = run_sim2real(real, synth, approach=args.approach, seeds=range(args.seeds),
                              classifier=args.classifier, n_jobs=args.workers,
                              discriminator_seeds=args.discriminator_seeds, progress=not args.quiet)
    except RunFailedError as exc:  # generating the synthetic dataset failed (every job)
        return run_failed(WRITTEN_BY, exc)
    except (ValueError, OSError, GenerateError) as exc:  # bad arguments, recipe, data, output path
        return bad_input(WRITTEN_BY, exc)
    result["settings"].update({"recipe": str(args.recipe), "recipe_name": recipe.name, "recipe_seed": recipe.seed,
                               "recipe_fingerprint": recipe.fingerprint(), "clip_library": clip_library(recipe),
                               "synthetic_dataset": str(folder),
                               "data": str(args.data), "workers": args.workers})
    result["settings"]["seconds"]["dataset"] = t_gen
    print(format_table(result))
    atomic_write_json(args.json, marked(json_safe(result), WRITTEN_BY))
    print(f"wrote {args.json}")
    return EXIT_OK


def _tune(args, recipe: Recipe, real: list[Sequence]) -> int:
    if args.draws < 1:
        raise ValueError(f"--draws must be >= 1, got {args.draws}")
    if not 0 <= args.discriminator_draws <= args.draws:
        raise ValueError(f"--discriminator-draws must be in 0..--draws ({args.draws}), got {args.discriminator_draws}")
    recipes = [recipe.with_seed(recipe.seed + k) for k in range(args.draws)]
    draws = [synthetic_sequences(r, workers=args.workers, cache=args.cache, progress=not args.quiet)[0] for r in recipes]
    result = run_tune(real, draws, approach=args.approach, seeds=range(args.seeds), classifier=args.classifier,
                      n_jobs=args.workers, discriminator_draws=args.discriminator_draws)
    result["recipe_seeds"] = [r.seed for r in recipes]
    result["settings"].update({"recipe": str(args.recipe), "recipe_fingerprint": recipe.fingerprint(),
                               "clip_library": clip_library(recipe), "data": str(args.data)})
    print(format_tune(result))
    atomic_write_json(args.json, marked(json_safe(result), WRITTEN_BY))
    print(f"wrote {args.json}")
    return EXIT_OK


def with_posture(recipe_text: str, posture: dict[str, dict[str, float]], note: str,
                 mirror: dict[str, float] | None = None) -> str:
    """``recipe_text`` with its ``[posture."..."]`` tables (if any) replaced by ``posture``'s, after a ``note``
    comment line; ``mirror`` (activity -> probability) adds ``[views."<activity>"] mirror_probability`` tables
    (replacing those of earlier fits; an activity that has a view of its own is refused: set it there)."""
    kept, skipping, views = [], False, set()
    lines = recipe_text.splitlines()
    for k, line in enumerate(lines):
        head = line.strip()
        if head.startswith("["):
            view = head.startswith('[views."') and head.endswith('"]')
            fitted = view and k + 1 < len(lines) and lines[k + 1].strip().startswith("mirror_probability") and \
                (k + 2 >= len(lines) or not lines[k + 2].strip() or lines[k + 2].strip().startswith("["))
            skipping = head.startswith("[posture.") or head == "[posture]" or fitted
            if view and not fitted:
                views.add(head[len('[views."'):-2])
        if not skipping and not head.startswith(FIT_NOTE):
            kept.append(line)
    clash = sorted(set(mirror or {}) & views)
    if clash:
        raise ValueError(f"the recipe has [views] of its own for {clash}: set their mirror_probability there")
    text = "\n".join(kept).rstrip() + "\n"
    if posture or mirror:
        text += "\n" + f"# {note}\n" + posture_toml(posture)
        text += "".join(f'[views."{a}"]\nmirror_probability = {p:.1f}\n\n' for a, p in sorted((mirror or {}).items()))
    return text


def _fit_posture(args, recipe: Recipe, real: list[Sequence]) -> int:
    if recipe.path is None:
        raise ValueError("--fit-posture needs a recipe file")
    out = Path(args.fit_posture)
    check_output(out, force=args.force, kind="file", what="--fit-posture")
    train, _ = split_real(real)   # the tuning subjects only
    t0 = time.perf_counter()
    b = tqdm(total=len(recipe.sources.activities), desc="posture", unit="activity", leave=False, file=sys.stderr,
             disable=args.quiet)
    with b:
        fit = fit_posture(train, recipe, progress=b.update)
    note = f"{FIT_NOTE[2:]} to CAD-60 {' + '.join(REAL_TRAIN)} (harsim.studies.posture_fit)"
    # the recorded people's hand: a clip fitted to their mirror image is performed mirrored
    mirror = {a: 1.0 if r["target"] == "mirrored" else 0.0 for a, r in fit["activities"].items()}
    text = with_posture(Path(recipe.path).read_text(encoding="utf-8"), fit["posture"], note, mirror)
    parse_recipe(tomllib.loads(text), source=str(out), base_dir=Path(recipe.path).resolve().parent)  # it reads back
    atomic_write(out, text.encode("utf-8"))
    result = {"recipe": str(args.recipe), "recipe_out": str(out), "subjects": list(REAL_TRAIN),
              "seconds": time.perf_counter() - t0, "mirror_probability": mirror, **fit}
    for act, r in fit["activities"].items():
        print(f"{act:26s} {r['target']:11s} mean joint gap {r['gap_before']:.3f} -> {r['gap_after']:.3f} "
              f"(height units), largest offset {r['max_offset_deg']:.1f} deg")
    atomic_write_json(args.json, marked(json_safe(result), WRITTEN_BY))
    print(f"wrote {out} and {args.json}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main_sim2real())
