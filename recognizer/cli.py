"""``recognizer`` command line: evaluate on CAD-60, train a model, predict with it."""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

from . import __version__
from .cache import first_compile_notice
from .cad60 import LABEL_FILE, read_dataset, read_labels, read_sequence, with_dropped_frames, write_dataset
from .exits import EXIT_FAILED, EXIT_OK, bad_input
from .files import atomic_write_json, check_output
from .ntu import SPLITS, read_folder
from .outputs import check_report, marked, npz_ours, png_ours


def _e_min(text: str):
    if text == "adaptive":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'adaptive', got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def unknown_threshold_arg(text: str):
    """argparse type of ``--unknown-threshold``: ``auto`` (`recognizer.forest.unknown_threshold_for`:
    min(0.45, 2 / n_classes)) or a share in [0, 1)."""
    from .forest import AUTO  # heavy: recognizer.forest loads sklearn and numba

    if text.strip().lower() == AUTO:
        return AUTO
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {AUTO!r} or a share in [0, 1), got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected {AUTO!r} or a share in [0, 1), got {text!r}")
    return value


UNKNOWN_HELP = ("DE forest: answer 'unknown' under this vote share; 'auto' (default) = min(0.45, 2 / classes): "
                "the seed's 0.45 for CAD-60's 3-4 activities per location, 0.25 for 8, 1/6 for 12")


def _add_selection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--approach", type=int, choices=(1, 2), default=2,
                   help="1: fixed 120-frame windows (566 features); 2: key-pose windows (264 features)")
    p.add_argument("--e-min", type=_e_min, default=None,
                   help="key-pose energy threshold (default 0.0028), or 'adaptive' (seed 5.2.1)")
    p.add_argument("--energy-units", choices=("frame-time", "per-frame", "per-second"), default=None,
                   help="units of the kinetic energy the threshold applies to")


def _selection(args):
    from .selection import SelectionConfig  # heavy: numba kernels, not needed for --help

    changes = {"approach": args.approach}
    if args.e_min is not None:
        changes["e_min"] = args.e_min
    if args.energy_units is not None:
        changes["energy_units"] = args.energy_units
    return SelectionConfig(**changes)


class _Progress:
    """A tqdm bar per stage, on stderr."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.bars = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm  # heavy: ~45 ms, a third of this module's import; only with a bar

        bar = self.bars.get(stage)
        if bar is None:
            bar = self.bars[stage] = tqdm(total=total, desc=stage, unit="", leave=False, file=sys.stderr)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    def close(self):
        for bar in self.bars.values():
            bar.close()


# keys that only each command's JSON has (files written before the "written_by" marker)
EVALUATE_KEYS = ("approach", "classifier", "locations", "metric_unit", "overall", "seed_figures")


def _write_json(obj, path: str, what: str) -> None:
    atomic_write_json(path, marked(obj, what))


def check_json_target(path, what: str, force: bool, legacy_keys=(), legacy_without=()) -> None:
    """Refuse (one line) a JSON target that exists and was not written by ``what``, unless ``force``."""
    check_report(path, what, force=force, legacy_keys=legacy_keys, legacy_without=legacy_without)


def check_plot_targets(folder, files, what: str, force: bool) -> None:
    """A folder of PNGs: path errors for the folder, and each PNG ``what`` writes there must be its own.

    Other files in the folder are left alone, so they do not block the command.
    """
    check_output(folder, force=True, kind="dir", what=what)
    for f in files:
        check_output(f, force=force, ours=png_ours(what), kind="file", what=what)


def cmd_evaluate(args) -> int:
    from .evaluate import (ALL_ACTIVITIES, SPLIT_FILE, EvalConfig, choose_protocol,  # heavy: sklearn, numba
                           confusion_paths, evaluate_cad60, format_report, plot_confusions, read_split, split_folds)

    what = "recognizer evaluate"
    if args.json:
        check_json_target(args.json, what, args.force, EVALUATE_KEYS, ("baseline", "change"))
    if args.plots:
        check_plot_targets(args.plots, confusion_paths(args.plots, args.approach, args.classifier).values(),
                           what, args.force)
    sequences = [with_dropped_frames(q, args.fps) for q in read_dataset(args.data, strict=not args.no_strict)]
    dropped = sum(q.meta["dropped_frames"] for q in sequences)
    train_subjects = read_split(args.data)
    protocol, problems = choose_protocol(sequences, args.protocol, has_split=train_subjects is not None)
    folds = None
    if protocol == "split":
        if train_subjects is None:
            raise ValueError(f"--protocol split: {Path(args.data) / SPLIT_FILE} does not exist (one training "
                             "subject per line; recognizer import-ntu --split writes it)")
        folds = split_folds(sequences, train_subjects, where=str(Path(args.data) / SPLIT_FILE))
    if not args.quiet:
        how = {"locations": " (CAD-60's five locations, each its own problem)",
               "loso": f" (one problem over {len(problems[ALL_ACTIVITIES])} activities, leave one subject out)",
               "split": f" (one problem over {len(problems[ALL_ACTIVITIES])} activities, the {SPLIT_FILE} split: "
                        f"{len(train_subjects or ())} training subjects, {len((folds or {}).get('test', ()))} test)"}
        print(f"recognizer evaluate: protocol {protocol}{how[protocol]}"
              + ((" chosen from " + (SPLIT_FILE if protocol == "split" else "the activities"))
                 if args.protocol == "auto" else ""), file=sys.stderr)
    config = EvalConfig(selection=_selection(args), classifier=args.classifier, seed=args.seed,
                        unknown_threshold=args.unknown_threshold, normalize=args.normalize)
    progress = _Progress(not args.quiet)
    try:
        result = evaluate_cad60(sequences, config, progress=progress, locations=problems, short_policy=args.short,
                                folds=folds)
    finally:
        progress.close()
    result["protocol"] = protocol
    result["fps"] = args.fps
    result["dropped_frames"] = {"total": int(dropped), "sequences": sum(q.meta["dropped_frames"] > 0 for q in sequences)}
    if dropped and not args.quiet:
        print(f"recognizer evaluate: {dropped} dropped frames in {result['dropped_frames']['sequences']} sequences "
              f"(gaps in the frame numbers at {args.fps:g} Hz), each filled with the last frame delivered",
              file=sys.stderr)
    print(format_report(result))
    if args.json:
        _write_json(result, args.json, what)
        print(f"wrote {args.json}")
    if args.plots:
        paths = plot_confusions(result, args.plots, written_by=what)
        print(f"wrote {len(paths)} confusion matrices to {args.plots}")
    return EXIT_OK


def cmd_train(args) -> int:
    from .forest import DEForestClassifier  # heavy: sklearn, numba
    from .model import ActivityModel  # heavy: sklearn, numba

    check_output(args.out, force=args.force, ours=npz_ours(["model_format_version"]), kind="file",
                 what="recognizer train")
    sequences = read_dataset(args.data, strict=False)
    if args.activities:
        wanted = set(args.activities)
        missing = wanted - {s.activity for s in sequences}
        if missing:
            raise ValueError(f"--activities: not in {args.data}: {sorted(missing)}")
        sequences = [s for s in sequences if s.activity in wanted]

    from .evaluate import EvalConfig, warm_up  # heavy: sklearn, numba
    from .model import windows_dataset  # heavy: sklearn, numba

    config = _selection(args)
    model = ActivityModel(config, DEForestClassifier(random_state=args.seed), normalize=args.normalize,
                          unknown_threshold=args.unknown_threshold)
    quiet = args.quiet
    if not quiet:
        print("recognizer train: preparing the numba kernels (compiled on the first run only, about 25 s "
              "on 2 cores; read from the cache afterwards)...", file=sys.stderr, flush=True)
    t_kernels = warm_up(EvalConfig())
    if not quiet:
        print(f"recognizer train: kernels ready in {t_kernels:.1f} s", file=sys.stderr, flush=True)
    progress = _Progress(not quiet)
    try:       # each sequence and its mirrored copy (seed 3.1), as ActivityModel.fit
        X, y = windows_dataset(sequences, config, mirror=True,
                               progress=lambda k: progress("windows", k, len(sequences)))
    finally:
        progress.close()
    if not quiet:
        print(f"recognizer train: fitting {model.forest.n_estimators} trees on {len(X)} windows of "
              f"{X.shape[1]} features...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    model.fit_windows(X, y)
    fit_s = time.perf_counter() - t0
    model.save(args.out)
    forest = model.forest
    print(f"trained on {len(sequences)} sequences ({len(X)} windows, fit {fit_s:.1f} s), {sum(forest.n_nodes_)} "
          f"nodes in {forest.n_estimators} trees, classes {list(model.classes_)}, unknown threshold "
          f"{forest.unknown_threshold:.3g}{' (auto)' if args.unknown_threshold == 'auto' else ''}; wrote {args.out}")
    return EXIT_OK


def cmd_predict(args) -> int:
    from .model import ActivityModel  # heavy: sklearn, numba

    if args.json:
        check_json_target(args.json, "recognizer predict", args.force)
    model = ActivityModel.load(args.model)
    target = Path(args.data)
    if (target / LABEL_FILE).is_file():  # one subject folder
        labels = read_labels(target, strict=False)
        sequences = [read_sequence(target / f"{i}.txt", activity=a, subject=target.name, seq_id=i)
                     for i, a in labels.items()]
    elif target.is_dir():
        sequences = read_dataset(target, strict=False)
    elif target.is_file():
        sequences = [read_sequence(target)]
    else:
        raise FileNotFoundError(f"--data: {target} does not exist")
    rows = []
    for seq in sequences:
        pred = model.predict(seq)
        rows.append({
            "id": seq.meta.get("id"),
            "subject": seq.meta.get("subject"),
            "true": seq.activity or None,
            "predicted": pred.sequence_label,
            "windows": [{"first": int(b[0]), "last": int(b[1]), "label": str(lab),
                         "share": float(p.max())}
                        for b, lab, p in zip(pred.windows.bounds, pred.labels, pred.proba)],
        })
        truth = f" (true: {seq.activity})" if seq.activity else ""
        print(f"{seq.meta.get('id', target.name)}: {pred.sequence_label}{truth}  "
              f"[{len(pred.labels)} windows]")
    if args.json:
        _write_json({"model": str(args.model), "data": str(args.data), "sequences": rows}, args.json,
                    "recognizer predict")
        print(f"wrote {args.json}")
    return EXIT_OK


def _action_list(text: str) -> list[int]:
    """``1-60`` / ``1,8,9`` / ``8-10,43``: NTU action numbers."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip().upper().replace("A", "")
        try:
            lo, _, hi = part.partition("-")
            lo_i = int(lo)
            hi_i = int(hi) if hi else lo_i
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected action numbers like 1-60 or 8,9,43, got {text!r}") from None
        if not 1 <= lo_i <= hi_i <= 120:
            raise argparse.ArgumentTypeError(f"action numbers lie in 1-120, got {part!r}")
        out.extend(range(lo_i, hi_i + 1))
    return sorted(set(out))


def cmd_import_ntu(args) -> int:
    from .evaluate import write_split  # heavy: sklearn, numba

    check_output(args.out, force=args.force, ours=lambda p: (Path(p) / "activities.txt").is_file(), kind="dir",
                 what="recognizer import-ntu")
    progress = _Progress(not args.quiet)
    try:
        sequences, empty = read_folder(args.src, actions=args.actions, split=args.split,
                                       progress=lambda k, n: progress("files", k, n))
    finally:
        progress.close()
    if not sequences:
        raise ValueError(f"{args.src}: no sequence of the chosen actions with a tracked body")
    if args.split in ("xview", "xset"):
        # the unit of a fold is the subject folder: one per camera (xview) or per setup (xset)
        for q in sequences:
            q.meta["subject"] = (f"C{q.meta['camera']:03d}" if args.split == "xview" else f"S{q.meta['setup']:03d}")
    write_dataset(sequences, args.out, strict=False)
    if args.split:      # each subject folder lies on one side of the benchmark (recognizer.ntu.split_of)
        write_split(args.out, sorted({q.meta["subject"] for q in sequences if q.meta["split"] == "train"}))
    missing = sum(q.meta["missing_frames"] for q in sequences)
    multi = sum(q.meta["bodies"] > 1 for q in sequences)
    print(f"recognizer import-ntu: {len(sequences)} sequences of {len({q.activity for q in sequences})} actions, "
          f"{len({q.meta['subject'] for q in sequences})} subject folders -> {args.out}"
          + (f" (+ split.txt: {args.split})" if args.split else "")
          + f"; {multi} files with several bodies (the main one kept), {missing} frames without it "
            "(last pose, confidence 0)")
    if empty:
        print(f"recognizer import-ntu: {len(empty)} files with no tracked body skipped: "
              + ", ".join(empty[:10]) + (" ..." if len(empty) > 10 else ""), file=sys.stderr)
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recognizer", description=__doc__)
    parser.add_argument("--version", action="version", version=f"recognizer {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("evaluate", help="the seed's CAD-60 protocol (per location, leave one subject out), or "
                                        "leave one subject out on any dataset in the CAD-60 layout")
    p.add_argument("--data", required=True, help="CAD-60-layout folder of subject folders (data1..data4, ...)")
    p.add_argument("--protocol", choices=("auto", "locations", "loso", "split"), default="auto",
                   help="locations: CAD-60's five locations, each its own problem; loso: one problem over every "
                        "activity, leave one subject out; split: one problem, trained on the subjects the "
                        "folder's split.txt names, tested on the others; auto (default): split when split.txt "
                        "exists, else locations when every activity is one of CAD-60's twelve, else loso")
    p.add_argument("--fps", type=_positive_float, default=30.0,
                   help="nominal frame rate of the recordings (default 30, CAD-60's); gaps in a file's frame "
                        "numbers are read as dropped frames (each repeats the last frame delivered)")
    p.add_argument("--short", choices=("keep", "drop"), default="keep",
                   help="a sequence with fewer than 2 key poses: keep it as one whole-sequence window (default, "
                        "as the seed) or drop it from every fold; listed in the JSON either way")
    p.add_argument("--no-strict", action="store_true",
                   help="accept any activity name (default: CAD-60's names, or those the folder's activities.txt "
                        "declares)")
    _add_selection_args(p)
    p.add_argument("--classifier", choices=("de-forest", "random-forest"), default="de-forest")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unknown-threshold", type=unknown_threshold_arg, default="auto", help=UNKNOWN_HELP)
    p.add_argument("--normalize", action="store_true", help="min-max normalise features (Eq. 3.14)")
    p.add_argument("--json", help="write the full result here")
    p.add_argument("--plots", help="write row-normalised confusion matrices (PNG) to this folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true",
                   help="overwrite --json / --plots files that recognizer evaluate did not write")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("train", help="train a DE-forest model on a folder in the CAD-60 format")
    p.add_argument("--data", required=True, help="folder of subject folders with activityLabel.txt")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    _add_selection_args(p)
    p.add_argument("--activities", nargs="+", help="train on these activities only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unknown-threshold", type=unknown_threshold_arg, default="auto", help=UNKNOWN_HELP)
    p.add_argument("--normalize", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--force", action="store_true", help="overwrite --out even if it is not a model file")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("import-ntu", help="convert NTU RGB+D .skeleton files to the CAD-60 layout (15 joints)")
    p.add_argument("src", help="folder of NTU RGB+D / NTU RGB+D 120 .skeleton files")
    p.add_argument("--out", required=True, help="CAD-60-layout folder to write (subject folders P001, ...)")
    p.add_argument("--actions", type=_action_list, help="action numbers to keep, e.g. 1-60 or 8,9,43 (default all)")
    p.add_argument("--split", choices=SPLITS,
                   help="write split.txt for the standard benchmark, so recognizer evaluate runs it (xview / xset "
                        "group the sequences by camera / setup instead of performer)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="write into --out even if import-ntu did not make it")
    p.set_defaults(func=cmd_import_ntu)

    p = sub.add_parser("predict", help="classify sequences with a saved model")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True,
                   help="a CAD-60 sequence file, a subject folder, or a folder of subject folders")
    p.add_argument("--json", help="write per-window predictions here ({'written_by', 'model', 'data', "
                                  "'sequences': [one row per sequence]})")
    p.add_argument("--force", action="store_true", help="overwrite --json even if recognizer predict did not "
                                                       "write it")
    p.set_defaults(func=cmd_predict)
    return parser


def one_line_warnings(prog: str):
    """A context in which each warning prints as one line ``<prog>: warning: <message>`` on stderr."""
    ctx = warnings.catch_warnings()

    class _Ctx:
        def __enter__(self):
            ctx.__enter__()

            def show(message, category, filename, lineno, file=None, line=None):
                print(f"{prog}: warning: {message}", file=sys.stderr)

            warnings.showwarning = show
            return self

        def __exit__(self, *exc):
            return ctx.__exit__(*exc)

    return _Ctx()


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    prog = f"recognizer {args.command}"
    notice = first_compile_notice(prog)
    if notice:
        print(notice, file=sys.stderr)
    try:
        with one_line_warnings(prog):
            return args.func(args)
    except BrokenPipeError:  # `recognizer predict ... | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED
    except (ValueError, OSError) as exc:  # a bad argument value, input file or output path
        return bad_input(prog, exc)


if __name__ == "__main__":
    sys.exit(main())
