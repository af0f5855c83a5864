"""DE forest against scikit-learn's random forest on one CAD-60 fold (Approach II).

Prints, never asserts. Both forests grow 100 trees on the same training set
with one thread (``n_jobs=1``; numba limited to one thread), the peer being
``seed_random_forest`` (entropy, K = int(log2(M+1))+1, Weka's defaults).

    python bench/forest.py --data ../shared/data/cad60 [--location office] [--json FILE]

Figures: ``fit_ratio`` = DE fit seconds / sklearn fit seconds (target <= 1.0),
``predict_latency_ratio`` = DE single-window latency / sklearn ``predict_proba``
on one row (target <= 0.01). Compile time is measured apart: once with an
empty numba cache in a fresh interpreter, once loading from the cache.

Loading (issue 8: model files are untrusted input, read and validated in full):
``load_validate_ms`` = `DEForestClassifier.load` of the fitted 100-tree forest
(read without pickle, CRC-checked, every array and tree checked; target well
under 50 ms), ``validate_ms`` = the checks alone
(`recognizer.validate.check_forest_arrays`), ``model_load_ms`` = the same
forest in an `ActivityModel` file, and ``default_*_load_ms`` = the cached
default recognizers of harsim when present (not trained here). Best of
``--load-repeats``. ``--load-only`` fits the DE forest once and measures loading only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recognizer.outputs import check_report, write_report  # noqa: E402
from recognizer.cad60 import LOCATIONS, default_data_dir, read_dataset  # noqa: E402
from recognizer.forest import DEForestClassifier, seed_random_forest  # noqa: E402
from recognizer.model import windows_dataset  # noqa: E402
from recognizer.selection import SelectionConfig  # noqa: E402


def fold_training_set(data: Path, location: str, test_subject: str):
    seqs = read_dataset(data)
    acts = LOCATIONS[location]
    train = [s for s in seqs if s.activity in acts and s.meta["subject"] != test_subject]
    return windows_dataset(train, SelectionConfig(approach=2), mirror=True)


_COMPILE_SNIPPET = """
import time, numpy as np
t0 = time.perf_counter()
from recognizer.forest import DEForestClassifier
X = np.random.default_rng(0).normal(size=(50, 8)); y = (X[:, 0] > 0).astype(int)
DEForestClassifier(n_estimators=2, random_state=0, n_jobs=1).fit(X, y).predict_proba_one(X[0])
print(time.perf_counter() - t0)
"""


def cold_compile_seconds() -> float:
    """Compile time of the kernels with an empty numba cache, in a fresh interpreter."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET], env=env, check=True,
                             capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    return float(out.stdout.strip().splitlines()[-1])


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def latency_us(fn, n: int) -> float:
    for _ in range(min(n, 50)):
        fn()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1000.0


def load_timings(de, repeats: int) -> dict:
    """Best-of-``repeats`` load + validation times (ms) of ``de`` saved, and of harsim's cached defaults."""
    import tempfile

    from recognizer.forest import _PARAM_NAMES
    from recognizer.model import ActivityModel
    from recognizer.validate import check_forest_arrays, read_npz

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = de.save(Path(tmp) / "forest.npz")
        DEForestClassifier.load(path)
        out["load_validate_ms"] = 1e3 * best_of(lambda: DEForestClassifier.load(path), repeats)
        arrays = read_npz(path)
        out["validate_ms"] = 1e3 * best_of(lambda: check_forest_arrays(arrays, path, param_names=_PARAM_NAMES),
                                           repeats)
        model = ActivityModel(SelectionConfig(approach=2), de).save(Path(tmp) / "model.npz")
        out["model_load_ms"] = 1e3 * best_of(lambda: ActivityModel.load(model), repeats)
        out["forest_nodes"] = int(de.tree_offsets_[-1])
        out["forest_file_bytes"] = path.stat().st_size
    try:
        from harsim.envs.stream_model import stream_model_path
        from harsim.envs.keypose_model import TRAINING_SETTINGS, model_dir, settings_key
    except ImportError:
        return out
    for name, p in (("default_model", model_dir() / f"default-{settings_key(TRAINING_SETTINGS)}.npz"),
                    ("default_stream_model", stream_model_path())):
        if p.is_file():
            ActivityModel.load(p)
            n = repeats if p.stat().st_size < 50e6 else max(1, repeats // 5)
            out[f"{name}_load_ms"] = 1e3 * best_of(lambda: ActivityModel.load(p), n)
            out[f"{name}_bytes"] = p.stat().st_size
    return out


def print_load_timings(t: dict) -> None:
    print(f"load     DE forest ({t['forest_nodes']} nodes, {t['forest_file_bytes']} bytes) load + validate "
          f"{t['load_validate_ms']:.1f} ms (target well under 50), checks alone {t['validate_ms']:.1f} ms, "
          f"as an ActivityModel {t['model_load_ms']:.1f} ms")
    for name in ("default_model", "default_stream_model"):
        if f"{name}_load_ms" in t:
            print(f"load     harsim {name} ({t[name + '_bytes'] / 1e6:.0f} MB) {t[name + '_load_ms']:.0f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="CAD-60 folder (default: $CAD60_DIR or ../shared/data/cad60)")
    ap.add_argument("--location", default="office", choices=list(LOCATIONS))
    ap.add_argument("--test-subject", default="data1")
    ap.add_argument("--repeats", type=int, default=3, help="fits per forest (best is kept)")
    ap.add_argument("--load-repeats", type=int, default=20, help="loads per file timed (best is kept)")
    ap.add_argument("--load-only", action="store_true", help="fit the DE forest once, measure loading only")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_report(args.json, "bench/forest.py", force=args.force,
                         legacy_keys=("fit_ratio", "predict_latency_ratio", "de_nodes_per_tree"))
        except ValueError as exc:
            print(f"bench/forest.py: error: {exc}", file=sys.stderr)
            return 2

    data = Path(args.data) if args.data else default_data_dir()
    if data is None or not Path(data).is_dir():
        print("CAD-60 not found: pass --data DIR or set CAD60_DIR", file=sys.stderr)
        return 2
    import numba

    numba.set_num_threads(1)
    X, y = fold_training_set(Path(data), args.location, args.test_subject)
    print(f"training set: {args.location}, test subject {args.test_subject}: {X.shape[0]} windows x "
          f"{X.shape[1]} features, {len(set(y))} classes")

    if args.load_only:
        de = DEForestClassifier(random_state=0, n_jobs=1).fit(X, y)
        timings = load_timings(de, args.load_repeats)
        print_load_timings(timings)
        if args.json:
            write_report(args.json, timings, "bench/forest.py")
            print(f"wrote {args.json}")
        return 0

    t0 = time.perf_counter()
    DEForestClassifier(n_estimators=2, random_state=0, n_jobs=1).fit(X[:50], y[:50]).predict_proba_one(X[0])
    cached_compile_seconds = time.perf_counter() - t0
    compile_seconds = cold_compile_seconds()

    de = DEForestClassifier(random_state=0, n_jobs=1)
    de_fit = best_of(lambda: de.fit(X, y), args.repeats)
    sk = seed_random_forest(X.shape[1], random_state=0, n_jobs=1)
    sk_fit = best_of(lambda: sk.fit(X, y), args.repeats)

    row = X[len(X) // 2]
    de_us = latency_us(lambda: de.predict_proba_one(row), 2000)
    sk_us = latency_us(lambda: sk.predict_proba(row[None, :]), 200)
    de_nodes = float(np.mean(de.n_nodes_))
    sk_nodes = float(np.mean([t.tree_.node_count for t in sk.estimators_]))

    out = {
        "training_windows": int(X.shape[0]),
        "n_features": int(X.shape[1]),
        "de_fit_seconds": de_fit,
        "sklearn_fit_seconds": sk_fit,
        "fit_ratio": de_fit / sk_fit,
        "de_predict_us": de_us,
        "sklearn_predict_us": sk_us,
        "predict_latency_ratio": de_us / sk_us,
        "compile_seconds": compile_seconds,
        "cached_compile_seconds": cached_compile_seconds,
        "de_nodes_per_tree": de_nodes,
        "sklearn_nodes_per_tree": sk_nodes,
        "threads": 1,
        "cpu_count": os.cpu_count(),
        **load_timings(de, args.load_repeats),
    }
    print(f"fit      DE forest {de_fit:8.3f} s   sklearn RF {sk_fit:8.3f} s   ratio {out['fit_ratio']:.3f} "
          f"(target <= 1.0)")
    print(f"predict  DE forest {de_us:8.1f} us  sklearn RF {sk_us:8.1f} us  ratio {out['predict_latency_ratio']:.4f} "
          f"(target <= 0.01; one window)")
    print(f"nodes per tree: DE {de_nodes:.1f}, sklearn {sk_nodes:.1f}; numba compile {compile_seconds:.2f} s "
          f"(empty cache), {cached_compile_seconds:.2f} s (from cache)")
    print_load_timings(out)
    if args.json:
        write_report(args.json, out, "bench/forest.py")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
