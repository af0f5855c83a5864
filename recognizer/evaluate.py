"""The seed's CAD-60 protocol: per location, leave one subject out, metrics per window.

For each of the five locations of CAD-60, a classifier is trained on the windows
of three subjects' sequences of that location's activities (each sequence plus
its mirrored copy, seed 3.1) and tested on the fourth subject's windows (the
original sequences only). Precision and recall are computed per activity and
fold, then averaged over the four folds; a location's figure is the mean over
its activities and the overall figure the mean over locations (as the seed's
"Overall Average"). Metrics are per window, as the seed's are per example.

A window answered ``unknown`` (DE forest below its vote threshold) is a miss
for its true class (it lowers recall) and a prediction of no class (it does not
touch any class's precision). A class never predicted in a fold has precision 0
in that fold.
"""

from __future__ import annotations

import time
from pathlib import Path
from dataclasses import dataclass, field
from typing import Callable, Sequence as Seq

import numpy as np

from .cad60 import LOCATIONS, SHORT_NAMES
from .features import MinMaxNormalizer
from .files import atomic_write
from .forest import AUTO, DEForestClassifier, resolve_unknown_threshold, seed_random_forest
from .outputs import png_metadata
from .seed_results import SEED_N_FEATURES, SEED_TRAIN_EXAMPLES, seed_average, seed_table
from .selection import SelectionConfig, Windows, n_features, sequence_windows
from .skeleton import UNKNOWN, Sequence

CLASSIFIERS = ("de-forest", "random-forest")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one protocol run."""

    selection: SelectionConfig = field(default_factory=SelectionConfig)
    classifier: str = "de-forest"
    seed: int = 0
    # DE forest only: "auto" = min(0.45, 2 / classes of the problem), the seed's 0.45 for every
    # CAD-60 location (3-4 activities, 5.1.2), or a share in [0, 1)
    unknown_threshold: float | str = AUTO
    normalize: bool = False
    n_estimators: int = 100
    n_jobs: int = -1
    forest_params: dict = field(default_factory=dict)  # extra DEForestClassifier parameters

    def __post_init__(self):
        if self.classifier not in CLASSIFIERS:
            raise ValueError(f"classifier: expected one of {CLASSIFIERS}, got {self.classifier!r}")
        if self.unknown_threshold != AUTO and not (
                isinstance(self.unknown_threshold, (int, float)) and 0.0 <= self.unknown_threshold < 1.0):
            raise ValueError(f"unknown_threshold: expected {AUTO!r} or a share in [0, 1), "
                             f"got {self.unknown_threshold!r}")


#: How `evaluate_cad60` adds synthetic variants to a fold (see its ``augment_policy``).
AUGMENT_POLICIES = ("validated", "always")
#: What `evaluate_cad60` does with sequences too short for their own windows (``short_policy``).
SHORT_POLICIES = ("keep", "drop")


def make_classifier(config: EvalConfig, n_feat: int, seed: int, n_classes: int):
    """A fresh classifier for one fold of a problem of ``n_classes`` classes."""
    if config.classifier == "de-forest":
        threshold = resolve_unknown_threshold(config.unknown_threshold, n_classes)
        return DEForestClassifier(n_estimators=config.n_estimators, unknown_threshold=threshold,
                                  random_state=seed, n_jobs=config.n_jobs, **config.forest_params)
    rf = seed_random_forest(n_feat, random_state=seed, n_jobs=config.n_jobs)
    return rf.set_params(n_estimators=config.n_estimators)


def warm_up(config: EvalConfig) -> float:
    """Compile the numba kernels once on a tiny problem; returns the seconds it took."""
    if config.classifier != "de-forest":
        return 0.0
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 6))
    y = (X[:, 0] + X[:, 1] > 0).astype(int)
    t0 = time.perf_counter()
    clf = DEForestClassifier(n_estimators=2, random_state=0).fit(X, y)
    clf.predict_proba(X)
    clf.predict_proba_one(X[0])
    return time.perf_counter() - t0


def sequence_windows_all(sequences: Seq[Sequence], selection: SelectionConfig,
                         progress: Callable | None = None) -> dict[int, tuple[Windows, Windows]]:
    """Windows of every sequence, original and mirrored, computed once for all folds."""
    out = {}
    for i, seq in enumerate(sequences):
        out[i] = (sequence_windows(seq, selection, mirror=False), sequence_windows(seq, selection, mirror=True))
        if progress:
            progress(1)
    return out


def fold_metrics(y_true: np.ndarray, y_pred: np.ndarray, activities: Seq[str]) -> dict[str, tuple[float, float]]:
    """Per-activity (precision %, recall %) for one fold; ``unknown`` predicts no class."""
    out = {}
    for a in activities:
        tp = np.sum((y_pred == a) & (y_true == a))
        predicted = np.sum(y_pred == a)
        actual = np.sum(y_true == a)
        prec = 100.0 * tp / predicted if predicted else 0.0
        rec = 100.0 * tp / actual if actual else float("nan")
        out[a] = (float(prec), float(rec))
    return out


def confusion(y_true: np.ndarray, y_pred: np.ndarray, activities: Seq[str]) -> np.ndarray:
    """Counts (n_activities, n_activities + 1): rows true, columns predicted, last column unknown."""
    idx = {a: i for i, a in enumerate(activities)}
    cm = np.zeros((len(activities), len(activities) + 1), dtype=np.int64)
    for t, p in zip(y_true, y_pred):
        cm[idx[t], idx.get(p, len(activities))] += 1
    return cm


#: `choose_protocol`'s names: CAD-60's per-location protocol, leave one subject out over all activities,
#: or one fixed split of the subjects (a dataset's standard benchmark, declared in its `SPLIT_FILE`).
PROTOCOLS = ("locations", "loso", "split")
#: The file of a dataset folder naming its training subjects, one per line (`read_split`).
SPLIT_FILE = "split.txt"
#: The one "location" of the loso protocol.
ALL_ACTIVITIES = "all activities"


def choose_protocol(sequences: Seq[Sequence], protocol: str = "auto",
                    has_split: bool = False) -> tuple[str, dict[str, tuple[str, ...]]]:
    """(protocol, its problems: location -> activities) for ``sequences``.

    ``"locations"``: CAD-60's five locations (`recognizer.cad60.LOCATIONS`), each its own
    problem; every activity must be one of CAD-60's twelve. ``"loso"``: one problem over
    every activity present, leave one subject out. ``"split"``: one problem over every
    activity, one fold: the training subjects a `SPLIT_FILE` declares against the others.
    ``"auto"``: split when the folder declares one (``has_split``), else locations when
    every activity is one of CAD-60's twelve, else loso.
    """
    present = sorted({s.activity for s in sequences})
    foreign = [a for a in present if not any(a in acts for acts in LOCATIONS.values())]
    if protocol == "auto":
        protocol = "split" if has_split else "loso" if foreign else "locations"
    if protocol == "locations":
        if foreign:
            raise ValueError(f"--protocol locations needs CAD-60's activities; not in its locations: {foreign} "
                             "(use --protocol loso)")
        return "locations", dict(LOCATIONS)
    if protocol in ("loso", "split"):
        if len(present) < 2:
            raise ValueError(f"--protocol {protocol} needs at least 2 activities, got {present}")
        return protocol, {ALL_ACTIVITIES: tuple(present)}
    raise ValueError(f"protocol must be auto or one of {PROTOCOLS}, got {protocol!r}")


def read_split(root) -> tuple[str, ...] | None:
    """The training subjects ``root/split.txt`` declares (one folder name per line, ``#`` comments),
    or None when the folder has no such file."""
    path = Path(root) / SPLIT_FILE
    if not path.is_file():
        return None
    names = []
    for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        if any(c.isspace() for c in name) or "/" in name:
            raise ValueError(f"{path}, line {no}: expected one subject folder name, got {line!r}")
        if name in names:
            raise ValueError(f"{path}, line {no}: subject {name!r} listed twice")
        names.append(name)
    if not names:
        raise ValueError(f"{path}: names no training subject")
    return tuple(names)


def write_split(root, train_subjects) -> Path:
    """Write ``root/split.txt`` naming the training subjects (`read_split` reads it)."""
    names = list(dict.fromkeys(str(s) for s in train_subjects))
    text = "# training subjects of the standard split; every other subject is tested\n" + "".join(
        f"{n}\n" for n in names)
    return atomic_write(Path(root) / SPLIT_FILE, text.encode("utf-8"))


def split_folds(sequences: Seq[Sequence], train_subjects, where: str = SPLIT_FILE) -> dict[str, tuple[str, ...]]:
    """The one fold of a fixed split, ``{"test": test subjects}``, checked against the data: every
    declared training subject present, at least one subject on each side, and every activity on
    both sides (else its recall would be undefined)."""
    subjects = sorted({s.meta["subject"] for s in sequences})
    train = set(train_subjects)
    absent = sorted(train - set(subjects))
    if absent:
        raise ValueError(f"{where}: training subjects {absent[:5]}{' ...' if len(absent) > 5 else ''} have no "
                         "sequence in the data")
    test = tuple(s for s in subjects if s not in train)
    if not test:
        raise ValueError(f"{where}: every subject is a training subject; the split has no test set")
    for side, group in (("training", train), ("test", set(test))):
        have = {s.activity for s in sequences if s.meta["subject"] in group}
        missing = sorted({s.activity for s in sequences} - have)
        if missing:
            raise ValueError(f"{where}: no {side} sequence of {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return {"test": test}


def check_locations(sequences: Seq[Sequence], locations: dict[str, tuple[str, ...]]) -> None:
    """Refuse data on which a location's figures would be undefined (NaN), before any work.

    Every activity of every location needs sequences of at least 2 subjects
    (a fold tests one subject and trains on the others; an activity with no
    test sequence in any fold has no recall), and every subject needs at least
    one sequence of each location (else its fold has no test set). Raises
    ValueError with one line naming the location and what is missing.
    """
    by_activity: dict[str, set] = {}
    for s in sequences:
        by_activity.setdefault(s.activity, set()).add(s.meta["subject"])
    subjects = sorted({s.meta["subject"] for s in sequences})
    for loc, activities in locations.items():
        missing = [a for a in activities if a not in by_activity]
        if missing:
            raise ValueError(f"location {loc!r}: no sequences of {missing} in the data, so its recall "
                             f"would be undefined (nan); the protocol needs every activity of the location: "
                             f"{list(activities)}")
        single = [f"{a} (only {sorted(by_activity[a])[0]})" for a in activities if len(by_activity[a]) < 2]
        if single:
            raise ValueError(f"location {loc!r}: activities of a single subject: {single}; leave one subject "
                             "out needs each activity from at least 2 subjects")
        empty = [subj for subj in subjects if not any(subj in by_activity[a] for a in activities)]
        if empty:
            raise ValueError(f"location {loc!r}: subjects {empty} have no sequence of its activities "
                             f"{list(activities)}, so their folds have no test set")


def evaluate_cad60(sequences: Seq[Sequence], config: EvalConfig = EvalConfig(),
                   progress: Callable[[str, int, int], None] | None = None,
                   locations: dict[str, tuple[str, ...]] | None = None,
                   augment: Seq[Sequence] | None = None, augment_policy: str = "validated",
                   short_policy: str = "keep", folds: dict[str, Seq[str]] | None = None) -> dict:
    """Run the protocol; returns the result as a JSON-ready dict.

    Parameters
    ----------
    sequences : list of Sequence
        CAD-60 sequences with ``activity`` and ``meta["subject"]`` set.
    config : EvalConfig
    progress : callable(stage, done, total), optional
        Called after each sequence's windows and after each fold.
    locations : dict, default=CAD-60's five locations
        Location name -> its activities; each is its own classification problem.
    augment : list of Sequence, optional
        Extra training-only sequences (e.g. synthetic variants of the recordings),
        each with ``meta["subject"]`` naming the subject it was made from: a fold
        adds those of its training subjects only, never the test subject's.
    short_policy : "keep" (default) or "drop"
        A sequence with fewer than two key poses (Approach II) has one
        whole-sequence window, as the seed's pipeline gives it (Approach I
        always cuts round(T / 120) >= 1 windows). "keep" trains and tests on that window; "drop"
        leaves such sequences out of every fold. Either way
        ``short_sequences`` lists them and ``short_policy`` names the choice.
    folds : dict, optional
        Fold name -> the subjects it tests (trained on all others), e.g. `split_folds`'
        ``{"test": (...)}``; default: leave one subject out (each subject its own fold).
    augment_policy : "validated" (default) or "always"
        "always" adds the variants to every fold. "validated" decides fold by
        fold from the training subjects alone: leave one training subject out
        among them, with and without their variants, and add the variants when
        the mean of precision and recall of those inner folds is at least as
        good with them (``augment["folds"]`` records each decision, inner
        (precision, recall) without and with). Requiring both to hold instead
        augmented 6 of 20 folds on CAD-60 (Approach II) and did worse: overall
        +0.78 / -0.67 against +3.09 / +1.55. The test
        subject is never looked at, so augmentation is used only where the
        training people say it helps.
    """
    if augment_policy not in AUGMENT_POLICIES:
        raise ValueError(f"augment_policy must be one of {AUGMENT_POLICIES}, got {augment_policy!r}")
    if short_policy not in SHORT_POLICIES:
        raise ValueError(f"short_policy must be one of {SHORT_POLICIES}, got {short_policy!r}")
    locations_def = LOCATIONS if locations is None else locations
    if not sequences:
        raise ValueError("no sequences to evaluate")
    subjects = sorted({s.meta["subject"] for s in sequences})
    if len(subjects) < 2:
        raise ValueError(f"leave-one-subject-out needs at least 2 subjects, got {subjects}")
    if folds is None:
        check_locations(sequences, locations_def)
        fold_tests = {str(subj): (subj,) for subj in subjects}
    else:
        fold_tests = {str(k): tuple(v) for k, v in folds.items()}
        unknown = sorted({t for v in fold_tests.values() for t in v} - set(subjects))
        if unknown or not fold_tests:
            raise ValueError(f"folds: test subjects {unknown} are not in the data" if unknown else "folds is empty")
    compile_seconds = warm_up(config)

    n_seq = len(sequences)
    done = [0]

    def seq_progress(k):
        done[0] += k
        if progress:
            progress("windows", done[0], n_seq)

    windows = sequence_windows_all(sequences, config.selection, seq_progress)
    short = [i for i, (w, _) in windows.items() if w.fallback]      # one whole-sequence window each
    dropped = set(short) if short_policy == "drop" else set()
    if dropped and folds is None:
        check_locations([s for i, s in enumerate(sequences) if i not in dropped], locations_def)
    augment = list(augment or [])
    unknown_subjects = sorted({str(a.meta.get("subject")) for a in augment} - set(subjects))
    if unknown_subjects:
        raise ValueError(f"augment: sequences of subjects {unknown_subjects}, not among {subjects}: "
                         "a variant must name the recorded subject it was made from")
    aug_windows = sequence_windows_all(augment, config.selection)
    n_feat = n_features(config.selection)

    locations = {}
    train_sizes, added_sizes, fit_times, predict_us = [], [], [], []
    augment_folds: list[dict] = []
    n_folds_total = len(locations_def) * len(fold_tests)
    fold_no = 0

    def run_fold(train_idx, test_idx, aug_idx, activities, fold_seed):
        """Fit on the training sequences (+ the variants ``aug_idx``), answer the test windows:
        (y_true, y_pred, training windows, fit seconds, predict us per window)."""
        parts = [(sequences[i].activity, w) for i in train_idx for w in windows[i]]
        parts += [(augment[k].activity, w) for k in aug_idx for w in aug_windows[k]]
        X_tr = np.concatenate([w.X for _, w in parts])
        y_tr = np.array([a for a, w in parts for _ in range(len(w.X))], dtype=object)
        X_te = np.concatenate([windows[i][0].X for i in test_idx])
        y_te = np.array([sequences[i].activity for i in test_idx for _ in range(len(windows[i][0].X))],
                        dtype=object)
        if config.normalize:
            norm = MinMaxNormalizer().fit(X_tr)
            X_tr, X_te = norm.transform(X_tr), norm.transform(X_te)
        clf = make_classifier(config, n_feat, fold_seed, len(activities))
        t0 = time.perf_counter()
        clf.fit(X_tr, y_tr)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        proba = clf.predict_proba(X_te)
        pred_us = 1e6 * (time.perf_counter() - t0) / len(X_te)
        if config.classifier == "de-forest":
            y_pred = clf.labels_from_proba(proba).astype(object)
        else:
            y_pred = clf.classes_[np.argmax(proba, axis=1)].astype(object)
        return y_te, y_pred, len(X_tr), fit_s, pred_us

    def inner_score(train_idx, aug_idx, activities, fold_seed, with_aug):
        """(precision, recall) of leave-one-training-subject-out inside the training subjects (means
        over the inner folds of the means over the activities present), with or without their
        variants: the test subject is never looked at."""
        inner = sorted({sequences[i].meta["subject"] for i in train_idx})
        scores = []
        for k, held in enumerate(inner):
            tr = [i for i in train_idx if sequences[i].meta["subject"] != held]
            te = [i for i in train_idx if sequences[i].meta["subject"] == held]
            au = [j for j in aug_idx if augment[j].meta["subject"] != held] if with_aug else []
            seed_k = int(np.random.SeedSequence([fold_seed, k]).generate_state(1)[0])
            y_te, y_pred, *_ = run_fold(tr, te, au, activities, seed_k)
            m = fold_metrics(y_te, y_pred, activities)
            present = [a for a in activities if np.any(y_te == a)]
            scores.append((np.mean([m[a][0] for a in present]), np.mean([m[a][1] for a in present])))
        return tuple(float(v) for v in np.mean(scores, axis=0))

    for li, (loc, activities) in enumerate(locations_def.items()):
        per_fold = []
        cm_total = np.zeros((len(activities), len(activities) + 1), dtype=np.int64)
        for si, (test_subject, tested) in enumerate(fold_tests.items()):
            in_loc = [i for i, s in enumerate(sequences) if s.activity in activities and i not in dropped]
            train_idx = [i for i in in_loc if sequences[i].meta["subject"] not in tested]
            test_idx = [i for i in in_loc if sequences[i].meta["subject"] in tested]
            if not train_idx or not test_idx:
                raise ValueError(f"{loc}: subject {test_subject} leaves an empty train or test set")
            aug_idx = [k for k, a in enumerate(augment)
                       if a.activity in activities and a.meta["subject"] not in tested]
            fold_seed = int(np.random.SeedSequence([config.seed, li, si]).generate_state(1)[0])
            decision = None
            if aug_idx and augment_policy == "validated" and \
                    len({sequences[i].meta["subject"] for i in train_idx}) >= 2:
                s_without = inner_score(train_idx, aug_idx, activities, fold_seed, False)
                s_with = inner_score(train_idx, aug_idx, activities, fold_seed, True)
                decision = {"location": loc, "test_subject": test_subject, "inner_without": list(s_without),
                            "inner_with": list(s_with),
                            "augmented": s_with[0] + s_with[1] >= s_without[0] + s_without[1]}
                if not decision["augmented"]:
                    aug_idx = []
            elif aug_idx:
                decision = {"location": loc, "test_subject": test_subject, "inner_without": None,
                            "inner_with": None, "augmented": True}
            if decision is not None:
                augment_folds.append(decision)
            added_sizes.append(sum(len(w.X) for k in aug_idx for w in aug_windows[k]))
            y_te, y_pred, n_tr, fit_s, pred_us = run_fold(train_idx, test_idx, aug_idx, activities, fold_seed)
            fit_times.append(fit_s)
            predict_us.append(pred_us)
            train_sizes.append(n_tr)
            per_fold.append(fold_metrics(y_te, y_pred, activities))
            cm_total += confusion(y_te, y_pred, activities)
            fold_no += 1
            if progress:
                progress("folds", fold_no, n_folds_total)
        acts = {}
        for a in activities:
            p = float(np.mean([f[a][0] for f in per_fold]))
            r = float(np.nanmean([f[a][1] for f in per_fold]))
            acts[a] = {"precision": p, "recall": r}
        locations[loc] = {
            "activities": acts,
            "precision": float(np.mean([v["precision"] for v in acts.values()])),
            "recall": float(np.mean([v["recall"] for v in acts.values()])),
            "confusion": cm_total.tolist(),
            "confusion_labels": list(activities) + [UNKNOWN],
            # each fold (its held-out subject): mean precision / recall over the activities
            "per_subject": {str(subj): {"precision": float(np.mean([f[a][0] for a in activities])),
                                        "recall": float(np.nanmean([f[a][1] for a in activities]))}
                            for subj, f in zip(fold_tests, per_fold)},
        }

    short_ids = [sequences[i].meta.get("id", str(i)) for i in short]
    all_w = [w for pair in windows.values() for w in pair[:1]]
    kp = np.array([len(w.key_poses) for w in all_w])
    approach = config.selection.approach
    seed_avg = seed_average(approach, config.classifier)
    result = {
        "approach": approach,
        "classifier": config.classifier,
        "seed": config.seed,
        "selection": {k: getattr(config.selection, k) for k in config.selection.__dataclass_fields__},
        "unknown_threshold": config.unknown_threshold if config.classifier == "de-forest" else None,
        # the share each location's forests used ("auto": min(0.45, 2 / its activities))
        "unknown_threshold_used": ({loc: resolve_unknown_threshold(config.unknown_threshold, len(acts))
                                    for loc, acts in locations_def.items()}
                                   if config.classifier == "de-forest" else None),
        "normalize": config.normalize,
        "metric_unit": "window",
        "overall": {
            "precision": float(np.mean([v["precision"] for v in locations.values()])),
            "recall": float(np.mean([v["recall"] for v in locations.values()])),
        },
        "locations": locations,
        "n_sequences": n_seq,
        "subjects": subjects,
        "folds": {k: list(v) for k, v in fold_tests.items()},
        "n_features": n_feat,
        "train_examples_mean": float(np.mean(train_sizes)),
        "augment": ({"n_sequences": len(augment), "train_examples_added_mean": float(np.mean(added_sizes)),
                     "train_examples_added": added_sizes, "policy": augment_policy,
                     "folds_augmented": sum(d["augmented"] for d in augment_folds),
                     "folds": augment_folds} if augment else None),
        "fit_seconds_mean": float(np.mean(fit_times)),
        "predict_us_per_window": float(np.mean(predict_us)),
        "compile_seconds": compile_seconds,
        "windows_per_sequence_mean": float(np.mean([len(w.X) for w in all_w])),
        "key_poses_per_sequence": ({"mean": float(kp.mean()), "min": int(kp.min()), "max": int(kp.max())}
                                   if approach == 2 else None),
        "fallback_sequences": short_ids,
        "short_policy": short_policy,
        "short_sequences": short_ids,
        "seed_figures": {
            "overall": ({"precision": seed_avg[0], "recall": seed_avg[1]} if seed_avg else None),
            "train_examples_mean": SEED_TRAIN_EXAMPLES.get(approach),
            "n_features": SEED_N_FEATURES.get(approach),
        },
    }
    return result


def format_report(result: dict) -> str:
    """The result in the layout of the seed's Tables 5.4 / 5.5, the seed's figures beside ours."""
    table = seed_table(result["approach"], result["classifier"])
    name = {"de-forest": "DE forest", "random-forest": "scikit-learn RF"}[result["classifier"]]
    seed_name = {"de-forest": "seed DRF", "random-forest": "seed Weka RF"}[result["classifier"]]
    if result.get("protocol") == "loso":
        n_act = len(next(iter(result["locations"].values()))["activities"])
        title = f"Approach {result['approach']} + {name}, {n_act} activities in one problem (per window, leave one " \
                f"subject out over {len(result['subjects'])} subjects)"
    elif result.get("protocol") == "split":
        n_act = len(next(iter(result["locations"].values()))["activities"])
        n_test = len(result["folds"]["test"])
        title = f"Approach {result['approach']} + {name}, {n_act} activities in one problem (per window, the " \
                f"standard split: {len(result['subjects']) - n_test} training, {n_test} test subjects)"
    else:
        title = f"Approach {result['approach']} + {name} on CAD-60 (per window, leave one subject out)"
    lines = [title,
             f"{'Location':<12} {'Activity':<22} {'Prec':>7} {'Rec':>7}   {seed_name + ' Prec':>16} {'Rec':>7}",
             "-" * 78]

    def fmt(v):
        return f"{v:7.2f}" if v is not None else "      -"

    for loc, lr in result["locations"].items():
        first = True
        seed_rows = table.get(loc, {}) if table else {}
        for act, m in lr["activities"].items():
            short = SHORT_NAMES.get(act, act)
            sp = seed_rows.get(short)
            lines.append(f"{(loc if first else ''):<12} {short:<22} {m['precision']:7.2f} {m['recall']:7.2f}   "
                         f"{fmt(sp[0] if sp else None):>16} {fmt(sp[1] if sp else None)}")
            first = False
        if seed_rows:
            vals = [v for k, v in seed_rows.items() if k != "random+still"]
            sp = (sum(p for p, _ in vals) / len(vals), sum(r for _, r in vals) / len(vals))
        else:
            sp = None
        lines.append(f"{'':<12} {'average':<22} {lr['precision']:7.2f} {lr['recall']:7.2f}   "
                     f"{fmt(sp[0] if sp else None):>16} {fmt(sp[1] if sp else None)}")
    o = result["overall"]
    loso = result.get("protocol") in ("loso", "split")
    so = None if loso else result["seed_figures"]["overall"]      # the seed's figures are per location
    lines += ["-" * 78,
              f"{'Overall average':<35} {o['precision']:7.2f} {o['recall']:7.2f}   "
              f"{fmt(so['precision'] if so else None):>16} {fmt(so['recall'] if so else None)}",
              "(no seed figures: the seed reports CAD-60's location protocol only)" if loso else
              "(seed figures without its random+still rows, absent from this CAD-60 copy)",
              f"features {result['n_features']} | training examples per fold {result['train_examples_mean']:.1f} "
              f"(seed {result['seed_figures']['train_examples_mean']}) | fit {result['fit_seconds_mean']:.3f} s/fold "
              f"| predict {result['predict_us_per_window']:.1f} us/window"]
    if result.get("key_poses_per_sequence"):
        k = result["key_poses_per_sequence"]
        lines.append(f"key poses per sequence: mean {k['mean']:.1f}, min {k['min']}, max {k['max']} | "
                     f"windows per sequence {result['windows_per_sequence_mean']:.1f} | "
                     f"sequences with < 2 key poses (one whole-sequence window): {len(result['fallback_sequences'])}"
                     + (f", {'dropped' if result.get('short_policy') == 'drop' else 'kept'} (--short)"
                        if result.get("short_policy") else ""))
    used = result.get("unknown_threshold_used")
    if used:
        shown = ", ".join(f"{v:.3g}" for v in sorted(set(used.values())))
        lines.append(f"unknown threshold {result['unknown_threshold']}: {shown}"
                     + (" (min(0.45, 2 / activities of the location))" if result["unknown_threshold"] == AUTO else ""))
    return "\n".join(lines)


def plot_confusion(cm: np.ndarray, row_labels, col_labels, path, title: str, *, written_by: str | None = None):
    """One row-normalised confusion matrix (rows true, columns predicted) as a PNG; returns the path.

    ``written_by`` marks the PNG (a text chunk, see `recognizer.outputs`).
    """

    import matplotlib  # heavy: only for plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: only for plots

    cm = np.asarray(cm, dtype=float)
    big = max(cm.shape) > 6  # many classes: smaller text, empty cells left blank
    rows = cm.sum(axis=1, keepdims=True)
    cmn = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
    scale = (0.55, 0.45) if big else (1.1, 0.9)
    fig, ax = plt.subplots(figsize=(1.6 + scale[0] * cm.shape[1], 1.2 + scale[1] * cm.shape[0]))
    ax.imshow(cmn, cmap="Blues", vmin=0, vmax=1)
    for i in range(cmn.shape[0]):
        for j in range(cmn.shape[1]):
            if not big or cmn[i, j] >= 0.01:
                ax.text(j, i, f"{cmn[i, j]:.2f}", ha="center", va="center", fontsize=6 if big else 8,
                        color="white" if cmn[i, j] > 0.5 else "black")
    ax.set_xticks(range(cm.shape[1]), list(col_labels), rotation=60 if big else 35, ha="right",
                  fontsize=7 if big else 8)
    ax.set_yticks(range(cm.shape[0]), list(row_labels), fontsize=7 if big else 8)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path, written_by=written_by)


def confusion_paths(out_dir, approach: int, classifier: str, locations=None) -> dict[str, Path]:
    """Location -> the PNG `plot_confusions` writes for it (known before the run, to check the targets)."""
    out_dir = Path(out_dir)
    tag = f"approach{approach}-{classifier}"
    return {loc: out_dir / f"confusion-{tag}-{loc.replace(' ', '_')}.png"
            for loc in (LOCATIONS if locations is None else locations)}


def plot_confusions(result: dict, out_dir, *, written_by: str | None = None) -> list:
    """Write one row-normalised confusion matrix PNG per location; returns the paths."""

    targets = confusion_paths(out_dir, result["approach"], result["classifier"], result["locations"])
    paths = []
    for loc, lr in result["locations"].items():
        cm = np.asarray(lr["confusion"], dtype=float)
        labels = [SHORT_NAMES.get(a, a) for a in lr["confusion_labels"]]
        cols = labels if cm[:, -1].any() else labels[:-1]  # no unknown answers: drop the empty column
        title = (f"{loc}: approach {result['approach']}, {result['classifier']}\n"
                 f"P {lr['precision']:.1f} / R {lr['recall']:.1f} (fold means); "
                 "windows pooled over folds, row-normalised")
        paths.append(plot_confusion(cm[:, :len(cols)], labels[:len(cm)], cols, targets[loc], title,
                                    written_by=written_by))
    return paths


def save_figure(fig, path, *, dpi: int = 110, written_by: str | None = None) -> Path:
    """Lay out, write (parents created) and close a matplotlib figure; returns the path.

    ``written_by`` (a command name) goes into a PNG text chunk, so that the
    command recognises its own figure later (`recognizer.outputs.png_ours`).
    """
    import matplotlib.pyplot as plt  # heavy: only for plots

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    png = path.suffix.lower() == ".png"  # the other formats' metadata keys are fixed lists
    fig.savefig(path, dpi=dpi, metadata=png_metadata(written_by) if written_by and png else None)
    plt.close(fig)
    return path
