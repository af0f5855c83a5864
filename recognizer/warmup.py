"""Compile the numba kernels before their first use, on several processes at once.

numba compiles a kernel the first time it is called with new argument types, in
the calling process, one kernel after another: on a 2-core machine a first
``harsim demo`` spends 45-60 s that way. The compiled code goes to numba's cache
(`recognizer.cache`), which every later process loads instead of compiling.

`warm` runs *probes* in separate processes: small real calls of the public API
(a forest fitted on a few dozen rows, a short stream recognised) that make numba
compile the kernels with the argument types the real calls use, so that N
processes compile N kernels at a time. A probe group runs in order in one
process: a group that needs a kernel another group compiles first would compile
it again, so the groups are made of disjoint kernels, longest first. Whatever a
probe misses is compiled on first use as before; a warm-up never changes a
result, only when the compiling happens.

`recognizer` has its probes here (`PROBES`: the forest, the stream recognizer
with its fall detector); ``harsim.studies.warmup`` adds the simulator's.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .cache import cold_numba_cache, first_compile_notice, numba_cache_folder

__all__ = ["Probe", "PROBES", "probe_forest", "probe_stream", "probe_sequences", "warm", "warm_if_cold",
           "default_workers", "WarmupError", "compiles", "missing_groups"]

#: A probe: a module-level function without arguments (it is called in a spawned process).
Probe = Callable[[], object]

#: Set to a non-empty value other than ``0``: the command lines never warm up on their own (`warm_if_cold`).
NO_WARMUP_ENV = "HARSIM_NO_WARMUP"


class WarmupError(RuntimeError):
    """A probe failed: the message names it and carries the probe's error."""


def compiles(*patterns: str):
    """Decorator: the numba cache entries (glob patterns under numba's cache folder, such as
    ``"pkg-recognizer/_forest_kernels.fit_trees-*.nbi"``) that are there once the probe has run: what
    `missing_groups` looks for. A probe without them always counts as missing."""
    def mark(probe):
        probe.compiles = tuple(patterns)
        return probe
    return mark


def missing_groups(groups: Sequence[Sequence[Probe]], folder) -> list[tuple[Probe, ...]]:
    """The groups with a probe whose cache entries (`compiles`) are not all in numba's cache ``folder``."""
    root = Path(folder)

    def done(probe) -> bool:
        patterns = getattr(probe, "compiles", ())
        return bool(patterns) and all(any(root.glob(p)) for p in patterns)

    return [tuple(g) for g in groups if not all(done(p) for p in g)]


def probe_sequences(n_frames: int = 150, fps: float = 30.0):
    """Three small synthetic activities (one hand or both on a sinusoid, still at the turning points)
    by two people: `Sequence` objects the probes fit and stream. Deterministic."""
    from .skeleton import J, N_JOINTS, Sequence  # noqa: PLC0415  (light; kept beside its only use)

    base = np.zeros((N_JOINTS, 3))
    base[:, 2] = 2.5
    base[:, 1] = np.linspace(0.65, -0.85, N_JOINTS)          # head high, feet low: a standing person
    base[:, 0] = np.where(np.arange(N_JOINTS) % 2 == 0, -0.2, 0.2)
    t = np.arange(n_frames) / fps
    out = []
    for s, subject in enumerate(("p1", "p2")):
        for a, (hands, amp, freq) in enumerate(((("R_HAND",), 0.25, 0.8), (("R_HAND", "L_HAND"), 0.08, 1.2),
                                                (("L_HAND",), 0.15, 0.4))):
            pos = np.repeat(base[None] * (1.0 + 0.03 * s), n_frames, axis=0)
            for name in hands:
                pos[:, J[name], 0] += amp * np.sin(2 * np.pi * freq * t + a + s)
                pos[:, J[name], 1] += 0.5
            pos += np.random.default_rng(10 * s + a).normal(scale=0.001, size=pos.shape)
            out.append(Sequence(pos, np.ones((n_frames, N_JOINTS)), fps=fps, activity=f"activity {a}",
                                meta={"id": f"{subject}-{a}", "subject": subject, "source": "warm-up"}))
    return out


@compiles("pkg-recognizer/_forest_kernels.fit_trees-*.nbi", "pkg-recognizer/_forest_kernels.predict_proba_batch-*.nbi")
def probe_forest() -> None:
    """The DE forest: fit (unweighted, as the commands fit it), the fast layout, batch prediction."""
    from .forest import DEForestClassifier  # noqa: PLC0415  (numba kernels: imported in the probe's process)

    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, 8))
    y = np.repeat(np.arange(3), 20)
    X[:, 0] += y
    DEForestClassifier(n_estimators=4, random_state=0, n_jobs=1).fit(X, y).predict_proba(X)


@compiles("pkg-recognizer/_online_kernels.stage2-*.nbi", "pkg-recognizer/_fall_kernels.*.nbi")
def probe_stream() -> None:
    """The stream recognizer of the envs: an Approach II model with the causal selection, answered frame
    by frame with the fall detector attached (`recognizer.stream.StreamRecognizer`)."""
    from .falls import FallDetector  # noqa: PLC0415
    from .forest import DEForestClassifier  # noqa: PLC0415
    from .model import ActivityModel  # noqa: PLC0415
    from .selection import SelectionConfig, causal_config  # noqa: PLC0415
    from .stream import StreamRecognizer  # noqa: PLC0415

    seqs = probe_sequences()
    model = ActivityModel(causal_config(SelectionConfig(approach=2)),
                          DEForestClassifier(n_estimators=4, random_state=0, n_jobs=1)).fit(seqs)
    pos = np.concatenate([s.positions for s in seqs])
    conf = np.concatenate([s.confidence for s in seqs])
    StreamRecognizer(model, fall_detector=FallDetector(), fps=30.0).run(pos, conf)


#: recognizer's probe groups, longest first: the forest, then the stream recognizer (whose fit loads the
#: forest's kernels from the cache once the first group has written them).
PROBES: tuple[tuple[Probe, ...], ...] = ((probe_forest, probe_stream),)


def default_workers() -> int:
    """The processes a warm-up uses by default: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _name(probe: Probe) -> str:
    return f"{probe.__module__}.{probe.__qualname__}"


def _run_group(group: Sequence[Probe]) -> list[tuple[str, float]]:
    """Run one group's probes in order (in a worker process); their seconds."""
    out = []
    for probe in group:
        t0 = time.perf_counter()
        try:
            probe()
        except Exception as exc:  # noqa: BLE001  (re-raised with the probe's name)
            raise WarmupError(f"warm-up probe {_name(probe)} failed: {type(exc).__name__}: {exc}") from exc
        out.append((_name(probe), time.perf_counter() - t0))
    return out


def warm(groups: Sequence[Sequence[Probe]], workers: int | None = None, *, progress: bool = True) -> dict[str, float]:
    """Run the probe `groups` (each in order, the groups side by side on `workers` processes; default
    `default_workers`), so numba compiles their kernels into its cache. Returns each probe's seconds
    and ``"total"``, the wall time. With one worker the groups run here, one after another.

    A failing probe raises `WarmupError` (naming it) once the other groups have finished. ``progress``:
    a tqdm bar of the groups on stderr. The worker processes are spawned, so a script that calls this
    with more than one worker must do so under ``if __name__ == "__main__":`` (Python's rule for
    spawned processes); ``harsim warmup`` on the command line needs nothing of the kind.
    """
    groups = [tuple(g) for g in groups if len(g)]
    for g in groups:
        for p in g:
            if not callable(p):
                raise TypeError(f"warm: a probe must be a callable without arguments, got {p!r}")
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"warm: workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    bar = None
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        bar = tqdm(total=len(groups), desc="compiling kernels", unit="group", file=sys.stderr, leave=False)
    errors: list[BaseException] = []
    try:
        if workers == 1 or len(groups) == 1:
            for g in groups:
                try:
                    times.update(_run_group(g))
                except WarmupError as exc:
                    errors.append(exc)
                if bar is not None:
                    bar.update()
        else:
            # spawn: a clean interpreter per worker (no inherited threads or numba state); the environment,
            # NUMBA_CACHE_DIR included (set by recognizer.cache), is inherited
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(groups)), mp_context=ctx) as pool:
                pending = {pool.submit(_run_group, g) for g in groups}
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        try:
                            times.update(f.result())
                        except Exception as exc:  # noqa: BLE001  (WarmupError, or a worker that died)
                            errors.append(exc)
                        if bar is not None:
                            bar.update()
    finally:
        if bar is not None:
            bar.close()
    if errors:
        raise WarmupError("; ".join(str(e) for e in errors)) from errors[0]
    times["total"] = time.perf_counter() - t0
    return times


def warm_if_cold(prog: str, groups: Sequence[Sequence[Probe]], *, workers: int | None = None) -> float | None:
    """What the command lines do before their work: `warm` the probe `groups` whose kernels are not in
    numba's cache yet (`missing_groups`) on every core, announced on stderr; returns the seconds it took,
    None when nothing was done. With one core, or ``$HARSIM_NO_WARMUP`` set (not ``0``), only a first
    run (`recognizer.cache.first_compile_notice`) is announced: the kernels then compile on first use,
    in the command's own process. A failed warm-up is reported and the command goes on."""
    folder = numba_cache_folder()
    if folder is None:
        return None
    todo = missing_groups(groups, folder)
    if not todo:
        return None
    first = cold_numba_cache() is not None
    workers = default_workers() if workers is None else int(workers)
    if os.environ.get(NO_WARMUP_ENV, "") not in ("", "0") or workers < 2:
        if first:
            print(first_compile_notice(prog), file=sys.stderr)
        return None
    what = "first run with this cache: compiling the numba kernels" if first else \
        "compiling the numba kernels it needs that are not in the cache yet"
    n = min(workers, len(todo))
    where = f" on {n} processes at once" if n > 1 else ""
    print(f"{prog}: {what}{where} (once) into {folder}; later runs load them", file=sys.stderr)
    try:
        seconds = warm(todo, workers)["total"]
    except WarmupError as exc:
        print(f"{prog}: warning: the warm-up failed ({exc}); the kernels compile on first use instead",
              file=sys.stderr)
        return None
    print(f"{prog}: compiled in {seconds:.0f} s", file=sys.stderr)
    return seconds
