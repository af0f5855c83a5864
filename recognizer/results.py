"""``make results``: rerun the recognizer's documented CAD-60 figures and write the tables from them.

    python -m recognizer.results --data ../shared/data/cad60 [--seeds 5] [--check]

Runs `recognizer.evaluate.evaluate_cad60` for every row of the README's CAD-60
table (seed 0) and the seed sweep (seeds 0..N-1 of three Approach II rows),
writes every figure to ``docs/results.json``, the tables to ``docs/results.md``,
and replaces the README's tables between the markers ``<!-- results:cad60:begin -->``
/ ``<!-- results:cad60:end -->`` (seed 0) and ``<!-- results:sweep:begin -->`` /
``<!-- results:sweep:end -->`` (the seeds), so the README says what this code
prints on the machine it ran on. ``--check`` writes nothing and exits 1 when the README's
table differs from a fresh run (its figures drifted from the code).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .cad60 import read_dataset
from .exits import EXIT_FAILED, EXIT_OK, bad_input
from .files import atomic_write

__all__ = ["ROWS", "SWEEP", "run_rows", "table_markdown", "replace_block", "main"]

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- results:cad60:begin -->", "<!-- results:cad60:end -->"
SWEEP_BEGIN, SWEEP_END = "<!-- results:sweep:begin -->", "<!-- results:sweep:end -->"


@dataclass(frozen=True)
class Row:
    key: str
    approach: int
    classifier: str
    label_approach: str
    label_classifier: str
    unknown_threshold: float | str = "auto"
    e_min: float | str | None = None
    seed_key: str | None = None          # the seed's own row beside it, if any (its Tables 5.4-5.7)


ROWS: tuple[Row, ...] = (
    Row("a1-rf", 1, "random-forest", "I (566 features)", "scikit-learn RF", seed_key="rf"),
    Row("a1-de", 1, "de-forest", "I", "DE forest, unknown < 0.45"),
    Row("a2-rf", 2, "random-forest", "II (264 features)", "scikit-learn RF", seed_key="rf"),
    Row("a2-de0", 2, "de-forest", "II", "DE forest, no unknown", unknown_threshold=0.0),
    Row("a2-de", 2, "de-forest", "II", "DE forest, unknown < 0.45 (seed)", seed_key="de"),
    Row("a2a-de", 2, "de-forest", "II, adaptive E_min", "DE forest, unknown < 0.45", e_min="adaptive"),
    Row("a2a-rf", 2, "random-forest", "II, adaptive E_min", "scikit-learn RF", e_min="adaptive"),
)
#: Rows rerun over seeds 0..N-1 (mean +- standard deviation).
SWEEP: tuple[str, ...] = ("a2-de", "a2-de0", "a2-rf")


def _config(row: Row, seed: int):
    from .evaluate import EvalConfig  # heavy: sklearn, numba (not for --help)
    from .selection import SelectionConfig  # heavy: numba

    sel = {"approach": row.approach}
    if row.e_min is not None:
        sel["e_min"] = row.e_min
    return EvalConfig(selection=SelectionConfig(**sel), classifier=row.classifier, seed=seed,
                      unknown_threshold=row.unknown_threshold)


def run_rows(sequences, rows=ROWS, seeds=(0,), progress=None) -> dict:
    """{row key: {seed: result summary}} for every row and seed."""
    from .evaluate import evaluate_cad60  # heavy: sklearn, numba (not for --help)

    out: dict[str, dict[int, dict]] = {}
    for row in rows:
        for seed in seeds:
            t0 = time.perf_counter()
            r = evaluate_cad60(sequences, _config(row, seed))
            out.setdefault(row.key, {})[seed] = {
                "precision": r["overall"]["precision"], "recall": r["overall"]["recall"],
                "train_examples_mean": r["train_examples_mean"],
                "seed_figures": r["seed_figures"], "seconds": time.perf_counter() - t0,
            }
            if progress:
                progress(f"{row.key} seed {seed}: {r['overall']['precision']:.2f} / {r['overall']['recall']:.2f}")
    return out


def _pr(p, r, bold=False) -> str:
    s = f"{p:.2f} / {r:.2f}"
    return f"**{s}**" if bold else s


def table_markdown(figures: dict) -> str:
    """The README's CAD-60 table from ``figures`` (`run_rows` at seed 0); the seed's own figure beside
    a row where its tables have one, ours in bold where they are above it."""
    lines = ["| approach | classifier | ours P / R | seed P / R | training windows per fold (seed) |",
             "|---|---|---|---|---|"]
    for row in ROWS:
        f = figures[row.key][0]
        seed = f["seed_figures"]
        so = seed["overall"] if row.seed_key else None
        name = {"rf": "Weka RF", "de": "DRF"}.get(row.seed_key or "", "")
        bold = so is not None and f["precision"] > so["precision"] and f["recall"] > so["recall"]
        seed_cell = f"{_pr(so['precision'], so['recall'])} ({name})" if so else "–"
        train = f"{f['train_examples_mean']:.1f}"
        if so and seed.get("train_examples_mean"):
            train += f" ({seed['train_examples_mean']})"
        lines.append(f"| {row.label_approach} | {row.label_classifier} | {_pr(f['precision'], f['recall'], bold)} "
                     f"| {seed_cell} | {train} |")
    return "\n".join(lines)


def sweep_markdown(figures: dict) -> str:
    labels = {r.key: f"{r.label_approach}, {r.label_classifier}" for r in ROWS}
    lines = ["| row | seeds | P mean +- sd | R mean +- sd | P min-max | R min-max |", "|---|---|---|---|---|---|"]
    for key in SWEEP:
        runs = figures[key]
        P = np.array([v["precision"] for v in runs.values()])
        R = np.array([v["recall"] for v in runs.values()])
        lines.append(f"| {labels[key]} | {len(P)} | {P.mean():.2f} +- {P.std(ddof=1) if len(P) > 1 else 0:.2f} "
                     f"| {R.mean():.2f} +- {R.std(ddof=1) if len(R) > 1 else 0:.2f} | {P.min():.2f}-{P.max():.2f} "
                     f"| {R.min():.2f}-{R.max():.2f} |")
    return "\n".join(lines)


def replace_block(text: str, block: str, where: str = "README.md", begin: str = BEGIN, end: str = END) -> str:
    """``text`` with the part between ``begin`` and ``end`` replaced by ``block``."""
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"{where}: needs exactly one {begin} ... {end} block")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{block}\n{end}{tail}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m recognizer.results", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="the CAD-60 folder (data1..data4)")
    p.add_argument("--seeds", type=int, default=5, help="seeds of the sweep (default 5: 0..4)")
    p.add_argument("--readme", default=str(ROOT / "README.md"))
    p.add_argument("--docs", default=str(ROOT / "docs"), help="where results.json and results.md go")
    p.add_argument("--check", action="store_true", help="compare with the README and write nothing")
    args = p.parse_args(argv)
    try:
        if args.seeds < 1:
            raise ValueError("--seeds must be >= 1")
        readme = Path(args.readme)
        text = readme.read_text(encoding="utf-8")
        replace_block(replace_block(text, "", str(readme)), "", str(readme), SWEEP_BEGIN, SWEEP_END)  # markers first
        sequences = read_dataset(args.data)
        t0 = time.perf_counter()
        figures = run_rows(sequences, progress=lambda m: print(m, file=sys.stderr, flush=True))
        sweep = run_rows(sequences, [r for r in ROWS if r.key in SWEEP], seeds=range(1, args.seeds),
                         progress=lambda m: print(m, file=sys.stderr, flush=True))
        for key, runs in sweep.items():
            figures[key].update(runs)
        table = table_markdown(figures)
        new_text = replace_block(replace_block(text, table, str(readme)), sweep_markdown(figures), str(readme),
                                 SWEEP_BEGIN, SWEEP_END)
        print(table)
        print()
        print(sweep_markdown(figures))
        if args.check:
            same = new_text == text
            print(f"README table {'matches' if same else 'DIFFERS from'} this run", file=sys.stderr)
            return EXIT_OK if same else EXIT_FAILED  # the figures drifted from the code: a failed check
        docs = Path(args.docs)
        docs.mkdir(parents=True, exist_ok=True)
        meta = {"written_by": "python -m recognizer.results", "data": str(args.data),
                "machine": {"python": platform.python_version(), "platform": platform.platform(),
                            "processor": platform.processor() or platform.machine()},
                "seconds": time.perf_counter() - t0}
        import numba  # heavy: only for the versions in results.json
        import sklearn  # heavy: only for the versions in results.json

        meta["versions"] = {"recognizer": __version__, "numpy": np.__version__, "numba": numba.__version__,
                            "scikit-learn": sklearn.__version__}
        atomic_write(docs / "results.json", json.dumps({**meta, "figures": figures}, indent=1).encode())
        md = ("# CAD-60 figures of the recognizer\n\nWritten by `make results` (`python -m recognizer.results "
              f"--data {args.data} --seeds {args.seeds}`) on {meta['machine']['platform']}, "
              f"numba {meta['versions']['numba']}, scikit-learn {meta['versions']['scikit-learn']}.\n\n"
              f"## Seed 0\n\n{table}\n\n## Seeds 0-{args.seeds - 1}\n\n{sweep_markdown(figures)}\n")
        atomic_write(docs / "results.md", md.encode())
        atomic_write(readme, new_text.encode("utf-8"))
        print(f"wrote {docs / 'results.json'}, {docs / 'results.md'} and the table of {readme}", file=sys.stderr)
        return EXIT_OK
    except (ValueError, OSError) as exc:  # no data, a bad README (markers) or docs folder
        return bad_input("recognizer results", exc)


if __name__ == "__main__":
    sys.exit(main())
