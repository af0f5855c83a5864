"""First-run compiling: ``harsim warmup`` on every core against the same probes in one process.

Prints, never asserts.

    python bench/compile.py [--repeats 1] [--workers N] [--json FILE]

Each run starts from an empty numba cache (a new temporary ``NUMBA_CACHE_DIR``)
and runs ``python -m harsim warmup --quiet`` in a fresh interpreter: once with
``--workers 1`` (the peer: what a first run costs when every kernel compiles in
one process, one after another, as before the warm-up existed) and once with
``--workers N`` (default: every core). Reported: the wall seconds of each
(``serial_s``, ``parallel_s``, the fastest of ``--repeats`` runs), their ratio
(``speedup``) and the parallel run's CPU seconds (``parallel_cpu_s``, children
included). The probes cover every kernel a demo, an env and the stream recognizer
call first (`harsim.studies.warmup.GROUPS`); the interpreter's start and the
imports are in both figures.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from recognizer.outputs import check_report, write_report
from recognizer.warmup import default_workers

ROOT = Path(__file__).resolve().parents[1]


def cold_warmup(workers: int) -> tuple[float, float]:
    """(wall s, CPU s of the children) of ``harsim warmup --workers N`` into an empty numba cache."""
    with tempfile.TemporaryDirectory(prefix="harsim-compile-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "harsim", "warmup", "--quiet", "--workers", str(workers)],
                              env=env, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if done.returncode != 0:
            raise RuntimeError(f"harsim warmup --workers {workers} failed:\n{done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each kind; the fastest is reported")
    ap.add_argument("--workers", type=int, default=default_workers(), help="processes of the parallel run")
    ap.add_argument("--json", default=None)
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.workers < 1:
        print("bench/compile.py: error: --repeats and --workers must be >= 1", file=sys.stderr)
        return 2
    if args.json:
        try:
            check_report(args.json, "bench/compile.py", force=args.force)
        except ValueError as exc:
            print(f"bench/compile.py: error: {exc}", file=sys.stderr)
            return 2
    serial, parallel = [], []
    for _ in range(args.repeats):        # interleaved, so a slow spell of the machine hits both kinds
        serial.append(cold_warmup(1))
        parallel.append(cold_warmup(args.workers))
    s, p = min(serial), min(parallel)
    out = {"serial_s": s[0], "parallel_s": p[0], "speedup": s[0] / p[0], "workers": args.workers,
           "serial_cpu_s": s[1], "parallel_cpu_s": p[1], "serial_runs_s": [r[0] for r in serial],
           "parallel_runs_s": [r[0] for r in parallel], "cores": default_workers()}
    print(f"first-run compile (empty numba cache, every probe of harsim.studies.warmup.GROUPS): one process "
          f"{s[0]:.1f} s, {args.workers} processes {p[0]:.1f} s ({out['speedup']:.2f}x; {p[1]:.0f} s of CPU "
          f"against {s[1]:.0f} s)")
    if args.json:
        write_report(args.json, out, "bench/compile.py")
    return 0


if __name__ == "__main__":
    sys.exit(main())
