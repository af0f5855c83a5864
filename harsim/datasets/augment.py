"""``harsim evaluate``: the recognizer's CAD-60 protocol, with and without synthetic variants.

The recipe (e.g. ``datasets/cad60-augmented.toml``) turns each CAD-60 recording
into perturbed, re-observed variants (retargeted to the humanoid, new body,
speed, style, placement, viewpoint, Kinect noise). Each fold of the protocol
then trains on its three training subjects' recordings *plus their variants*
(a variant keeps the subject it was made from, so the test subject's variants
never enter its fold) and is tested on the held-out subject's real recordings.
The same run without variants is the baseline; the report gives both and the
change. The variants are generated once into a cache folder (resumable) and
reused by later runs with the same recipe and seed.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from recognizer.exits import EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_write_json
from recognizer.cad60 import default_data_dir, read_dataset
from recognizer.cli import (EVALUATE_KEYS, UNKNOWN_HELP, check_json_target, check_plot_targets, one_line_warnings,
                            unknown_threshold_arg)
from recognizer.evaluate import (AUGMENT_POLICIES, EvalConfig, confusion_paths, evaluate_cad60, format_report,
                                 plot_confusions)
from recognizer.outputs import marked
from recognizer.selection import SelectionConfig

from harsim.datasets.dataset import read_dataset as read_synthetic
from harsim.datasets.generate import GenerateError, RunFailedError, generate
from harsim.paths import cache_dir
from harsim.datasets.recipe import load_recipe

SYNTHESIZER = "harsim.datasets.synth:synthesize_clip"
WRITTEN_BY = "harsim evaluate"  # the marker of its JSON and PNGs (recognizer.outputs)


def variants(recipe_path: str | os.PathLike, data: Path, *, seed: int | None = None, workers: int = 1,
             cache: str | os.PathLike | None = None, progress: bool = True):
    """Generate (or reuse) the recipe's variants of the recordings in ``data``."""
    # the variants must come from the recordings being evaluated (the recipe's own folder need not exist)
    recipe = load_recipe(recipe_path, cad60=data)
    if seed is not None:
        recipe = recipe.with_seed(seed)
    if recipe.sources.builtin:
        raise ValueError(f"{recipe_path}: --augment needs a recipe whose only source is CAD-60 "
                         "(sources.builtin = false, sources.cad60 set), like datasets/cad60-augmented.toml")
    root = Path(cache) if cache else cache_dir("augment")
    out = root / f"{recipe.name}-seed{recipe.seed}-{recipe.fingerprint()[:12]}"
    manifest = generate(recipe, out, SYNTHESIZER, workers=workers, progress=progress)
    if manifest["failures"]:
        print(f"harsim evaluate: {len(manifest['failures'])} variants failed (listed in {out}/manifest.json); "
              "evaluating with the others", file=sys.stderr)
    return read_synthetic(out), out


def change(with_aug: dict, without: dict) -> dict:
    """Per location and overall differences (with minus without), percentage points."""
    out = {"overall": {k: with_aug["overall"][k] - without["overall"][k] for k in ("precision", "recall")},
           "locations": {}, "per_subject": {}}
    for loc, lr in with_aug["locations"].items():
        base = without["locations"][loc]
        out["locations"][loc] = {k: lr[k] - base[k] for k in ("precision", "recall")}
        subj = lr.get("per_subject") or {}
        out["per_subject"][loc] = {s: {k: v[k] - base["per_subject"][s][k] for k in ("precision", "recall")}
                                   for s, v in subj.items() if s in (base.get("per_subject") or {})}
    return out


def format_change(with_aug: dict, without: dict) -> str:
    d = change(with_aug, without)
    lines = ["", f"{'Location':<14} {'without P / R':>16} {'with P / R':>16} {'change P / R':>16}", "-" * 66]
    for loc, lr in with_aug["locations"].items():
        b = without["locations"][loc]
        lines.append(f"{loc:<14} {b['precision']:7.2f} /{b['recall']:6.2f} {lr['precision']:7.2f} /{lr['recall']:6.2f} "
                     f"{d['locations'][loc]['precision']:+7.2f} /{d['locations'][loc]['recall']:+6.2f}")
    o, b = with_aug["overall"], without["overall"]
    lines += ["-" * 66, f"{'overall':<14} {b['precision']:7.2f} /{b['recall']:6.2f} {o['precision']:7.2f} /"
              f"{o['recall']:6.2f} {d['overall']['precision']:+7.2f} /{d['overall']['recall']:+6.2f}"]
    subjects = sorted({s for v in d["per_subject"].values() for s in v})
    if subjects:
        lines += ["", "change P / R per fold (its held-out subject):",
                  f"{'Location':<14} " + " ".join(f"{s:>15}" for s in subjects)]
        for loc, v in d["per_subject"].items():
            lines.append(f"{loc:<14} " + " ".join(
                f"{v[s]['precision']:+7.2f} /{v[s]['recall']:+6.2f}" if s in v else f"{'-':>15}" for s in subjects))
    return "\n".join(lines)


def main_evaluate(argv: list[str] | None = None) -> int:
    with one_line_warnings("harsim evaluate"):
        return _main_evaluate(argv)


def _main_evaluate(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harsim evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="CAD-60 folder (default: $CAD60_DIR or ../shared/data/cad60)")
    ap.add_argument("--approach", type=int, choices=(1, 2), default=2)
    ap.add_argument("--classifier", choices=("de-forest", "random-forest"), default="de-forest")
    ap.add_argument("--augment", required=True, help="recipe of the variants, e.g. datasets/cad60-augmented.toml")
    ap.add_argument("--seed", type=int, default=0, help="seed of the classifiers (the recipe has its own)")
    ap.add_argument("--recipe-seed", type=int, default=None, help="override the recipe's seed")
    ap.add_argument("--unknown-threshold", type=unknown_threshold_arg, default="auto", help=UNKNOWN_HELP)
    ap.add_argument("--augment-policy", choices=AUGMENT_POLICIES, default="validated",
                    help="validated (default): a fold adds the variants only when leave-one-subject-out among "
                         "its training subjects scores (precision + recall) at least as well with them; always: every fold adds them")
    ap.add_argument("--workers", type=int, default=1, help="processes generating the variants")
    ap.add_argument("--cache", default=None, help="where variants are kept (default $HARSIM_CACHE/augment or the user cache folder)")
    ap.add_argument("--json", help="write the augmented result (recognizer evaluate's keys) plus "
                                   "'baseline' and 'change'")
    ap.add_argument("--plots", help="confusion matrices of the augmented run")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--force", action="store_true",
                    help="overwrite --json / --plots files that harsim evaluate did not write")
    args = ap.parse_args(argv)
    try:
        if args.json:
            check_json_target(args.json, WRITTEN_BY, args.force, EVALUATE_KEYS + ("baseline", "change"))
        if args.plots:
            check_plot_targets(args.plots, confusion_paths(args.plots, args.approach, args.classifier).values(),
                               WRITTEN_BY, args.force)
        config = EvalConfig(selection=SelectionConfig(approach=args.approach), classifier=args.classifier,
                            seed=args.seed, unknown_threshold=args.unknown_threshold)
        data = Path(args.data) if args.data else default_data_dir()
        if data is None or not Path(data).is_dir():
            raise FileNotFoundError("CAD-60 not found: pass --data DIR or set CAD60_DIR")
        sequences = read_dataset(data)
        synth, folder = variants(args.augment, Path(data), seed=args.recipe_seed, workers=args.workers,
                                 cache=args.cache, progress=not args.quiet)
        without = evaluate_cad60(sequences, config)
        with_aug = evaluate_cad60(sequences, config, augment=synth, augment_policy=args.augment_policy)
    except RunFailedError as exc:  # generating the variants failed (every job)
        return run_failed("harsim evaluate", exc)
    except (ValueError, OSError, GenerateError) as exc:  # bad data, recipe, argument or refused output
        return bad_input("harsim evaluate", exc)
    print(format_report(with_aug))
    print(f"\nvariants: {len(synth)} sequences from {folder}; "
          f"{with_aug['augment']['train_examples_added_mean']:.1f} training windows added per fold; policy "
          f"{args.augment_policy}: {with_aug['augment']['folds_augmented']} of {len(with_aug['augment']['folds'])} "
          "folds augmented")
    print(format_change(with_aug, without))
    if args.json:
        result = dict(with_aug, baseline=without, change=change(with_aug, without), variants_folder=str(folder))
        atomic_write_json(args.json, marked(result, WRITTEN_BY))
        print(f"wrote {args.json}")
    if args.plots:
        plot_confusions(with_aug, args.plots, written_by=WRITTEN_BY)
    return EXIT_OK
