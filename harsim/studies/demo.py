"""``harsim demo`` (what ``make run`` does): synthesise the default dataset, train, report.

1. ``harsim generate datasets/daily-living.toml`` into ``out/daily-living``
   (built-in clips only: no recorded data needed; resumes if interrupted);
2. train the recognizer (Approach II + DE forest, the seed's settings) on the
   first subjects and test it on the held-out ones (a subject split);
3. print per-activity precision / recall (per window, ``unknown`` as a miss),
   write the model, a JSON report and a confusion-matrix PNG.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from recognizer.exits import EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_write_json, check_output
from recognizer.evaluate import confusion, fold_metrics, plot_confusion
from recognizer.outputs import json_ours, marked, npz_ours, png_ours
from recognizer.forest import DEForestClassifier
from recognizer.model import ActivityModel, windows_dataset
from recognizer.selection import SelectionConfig
from recognizer.skeleton import UNKNOWN

from harsim.datasets.dataset import is_dataset_folder, read_dataset
from harsim.datasets.generate import DEFAULT_SYNTHESIZER, GenerateError, OtherRunError, RunFailedError, generate
from harsim.paths import data_path
from harsim.datasets.recipe import load_recipe

DEFAULT_RECIPE = data_path("datasets/daily-living.toml")
WRITTEN_BY = "harsim demo"  # the marker of its report JSON and PNG (recognizer.outputs)
# keys only the demo's report has (reports written before the written_by marker)
REPORT_KEYS = ("recipe", "dataset", "train_subjects", "test_subjects", "confusion_png", "generate_seconds")


def targets(out, recipe_name: str) -> dict[str, Path]:
    """What the demo writes into ``out``: the dataset folder, the model, the PNG and the report."""
    out = Path(out)
    return {"dataset": out / recipe_name, "model": out / f"{recipe_name}-model.npz",
            "png": out / f"{recipe_name}-confusion.png", "report": out / f"{recipe_name}-report.json"}


def _dataset_ours(folder: Path) -> bool:
    # a folder harsim generate started or finished (harsim.datasets.dataset.is_dataset_folder); generate itself
    # then refuses a run of another recipe or seed
    return is_dataset_folder(folder)


def check_targets(out, recipe_name: str, *, force: bool = False) -> dict[str, Path]:
    """Refuse (one line) any target in ``out`` that the demo did not write, before any work.

    Other files in ``out`` are left alone and do not block the demo.
    """
    t = targets(out, recipe_name)
    check_output(out, force=True, kind="dir", what=WRITTEN_BY)
    check_output(t["dataset"], force=force, ours=_dataset_ours, kind="dir", what=WRITTEN_BY)
    check_output(t["model"], force=force, ours=npz_ours(["model_format_version"]), what=WRITTEN_BY)
    check_output(t["png"], force=force, ours=png_ours(WRITTEN_BY), what=WRITTEN_BY)
    check_output(t["report"], force=force, ours=json_ours(WRITTEN_BY, REPORT_KEYS), what=WRITTEN_BY)
    return t


def split_subjects(subjects: list[str], test_share: float = 1 / 3) -> tuple[list[str], list[str]]:
    """The last third of the subjects (at least one) is the test set."""
    n_test = max(1, int(round(len(subjects) * test_share)))
    if len(subjects) < 2:
        raise ValueError(f"a subject split needs at least 2 subjects, got {subjects}")
    return subjects[:-n_test], subjects[-n_test:]


def run(recipe_path=DEFAULT_RECIPE, out="out", *, workers: int = 2, seed: int | None = None,
        progress: bool = True, force: bool = False) -> dict:
    recipe = load_recipe(recipe_path)
    if seed is not None:
        recipe = recipe.with_seed(seed)
    out = Path(out)
    t = check_targets(out, recipe.name, force=force)
    folder = t["dataset"]
    t0 = time.perf_counter()
    try:
        manifest = generate(recipe, folder, DEFAULT_SYNTHESIZER, workers=workers, progress=progress, force=force)
    except OtherRunError as exc:
        # the demo's own dataset folder from an older run (other clips or synthesis code, or another
        # seed): made again, so that `make run` after an update just works
        if not _dataset_ours(folder):
            raise
        print(f"{WRITTEN_BY}: {exc.folder}: holds a run of {exc.what}; making it again", file=sys.stderr)
        shutil.rmtree(folder)
        manifest = generate(recipe, folder, DEFAULT_SYNTHESIZER, workers=workers, progress=progress, force=force)
    t_gen = time.perf_counter() - t0
    seqs = read_dataset(folder)
    subjects = sorted({s.meta["subject"] for s in seqs})
    train_subj, test_subj = split_subjects(subjects)
    train = [s for s in seqs if s.meta["subject"] in train_subj]
    test = [s for s in seqs if s.meta["subject"] in test_subj]

    config = SelectionConfig(approach=2)
    # the unknown rule scaled to the recipe's classes (min(0.45, 2 / n): 1/12 for daily-living's 24)
    model = ActivityModel(config, DEForestClassifier(random_state=recipe.seed % 2**32), unknown_threshold="auto")
    t0 = time.perf_counter()
    X, y = windows_dataset(train, config, mirror=True)
    model.fit_windows(X, y)
    t_fit = time.perf_counter() - t0
    X_te, y_te = windows_dataset(test, config, mirror=False)
    y_pred, _ = model.predict_windows(X_te)
    activities = sorted(set(y_te) | set(y))
    metrics = fold_metrics(y_te, y_pred, activities)
    cm = confusion(y_te, y_pred, activities)
    model_path = model.save(t["model"])
    plot_path = t["png"]
    prec = float(np.mean([metrics[a][0] for a in activities]))
    rec = float(np.nanmean([metrics[a][1] for a in activities]))
    plot_confusion(cm, activities, activities + [UNKNOWN], plot_path,
                   f"{recipe.name}: trained on {len(train_subj)} subjects, tested on {len(test_subj)}\n"
                   f"P {prec:.1f} / R {rec:.1f} per window (Approach II + DE forest)", written_by=WRITTEN_BY)
    report = {
        "recipe": str(recipe_path), "seed": recipe.seed, "dataset": str(folder),
        "sequences": manifest["counts"]["sequences"], "frames": manifest["counts"]["frames"],
        "failures": manifest["counts"]["failures"], "generate_seconds": t_gen,
        "train_subjects": train_subj, "test_subjects": test_subj,
        "train_windows": int(len(X)), "test_windows": int(len(X_te)), "fit_seconds": t_fit,
        "unknown_threshold": float(model.forest.unknown_threshold),
        "precision": prec, "recall": rec,
        "activities": {a: {"precision": metrics[a][0], "recall": metrics[a][1]} for a in activities},
        "unknown_share": float(np.mean(y_pred == UNKNOWN)),
        "model": str(model_path), "confusion_png": str(plot_path),
    }
    atomic_write_json(t["report"], marked(report, WRITTEN_BY))
    return report


def format_report(r: dict) -> str:
    lines = [f"dataset {r['dataset']}: {r['sequences']} sequences, {r['frames']} frames, "
             f"{r['failures']} failed ({r['generate_seconds']:.1f} s)",
             f"trained on subjects {', '.join(r['train_subjects'])} ({r['train_windows']} windows, "
             f"{r['fit_seconds']:.2f} s); tested on {', '.join(r['test_subjects'])} ({r['test_windows']} windows)",
             "", f"{'activity':<28} {'Prec':>7} {'Rec':>7}", "-" * 44]
    for a, m in r["activities"].items():
        lines.append(f"{a:<28} {m['precision']:7.2f} {m['recall']:7.2f}")
    lines += ["-" * 44, f"{'average':<28} {r['precision']:7.2f} {r['recall']:7.2f}",
              f"(per window; {100 * r['unknown_share']:.1f}% of windows answered unknown, vote share < "
              f"{r['unknown_threshold']:.3g}: min(0.45, 2 / {len(r['activities'])} activities))",
              f"model {r['model']}; confusion matrix {r['confusion_png']}"]
    return "\n".join(lines)


def main_demo(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harsim demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", default=str(DEFAULT_RECIPE))
    ap.add_argument("--out", default="out")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--force", action="store_true",
                    help="overwrite the dataset, model, PNG and report in --out even if the demo did not write them")
    args = ap.parse_args(argv)
    try:
        report = run(args.recipe, args.out, workers=args.workers, seed=args.seed, progress=not args.quiet,
                     force=args.force)
    except RunFailedError as exc:  # generating the dataset failed (every job)
        return run_failed("harsim demo", exc)
    except (ValueError, OSError, GenerateError) as exc:  # a bad recipe, argument or refused output
        return bad_input("harsim demo", exc)
    print(format_report(report))
    return EXIT_OK
