"""A pool of simulated scenarios, generated in parallel and kept on disk.

Training a recognizer or an agent over thousands of distinct scenarios, or
scoring hours of streams (`harsim stream-eval`), should simulate each scenario
once. `scenario_pool(seeds, ...)` draws ``harsim.envs.scenario.draw_scenario(seed,
...)`` for every seed, simulates the ones not on disk yet in worker processes
(spawned, one scenario per job, results in seed order whatever the worker
count) and keeps each as one ``.npz`` under ``harsim.paths.cache_dir("scenarios")
/ "pool"``. `simulated_scenarios(plans, ...)` does the same for explicit plans.

Files are keyed like `harsim.envs.simulation.ScenarioCache` (the plan, the recipe's
fingerprint, the noise factor, `harsim.envs.simulation.SIM_VERSION` and the clip library), written
atomically, and read back with ``allow_pickle=False``; a damaged or foreign
file is simulated again. Joint positions and qpos are stored as float32 (0.1
micrometre at 4 m) and every result, fresh or loaded, goes through that
rounding, so a cache hit returns exactly what a miss returns. qpos (only needed
for renders) is kept when ``keep_qpos=True``; otherwise ``qpos`` has zero
columns. A 60 s scenario is about 0.4 MB on disk without qpos.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import sys
from collections.abc import Iterable, Iterator, Sequence as SequenceABC
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np
from tqdm import tqdm

from recognizer.files import atomic_savez
from recognizer.skeleton import Sequence

from harsim.motion import clips
from harsim.paths import cache_dir
from harsim.envs.scenario import Scenario, Transitions, draw_scenario
from harsim.envs.simulation import ScenarioCache, SimulatedScenario, resolve_recipe, json_default, simulate
from harsim.world.camera import CameraPose

__all__ = ["scenario_pool", "iter_scenario_pool", "simulated_scenarios", "iter_simulated", "pool_dir",
           "draw_plans"]

POOL_FORMAT = 1


def pool_dir() -> Path:
    """Where the pool keeps its files (``cache_dir("scenarios") / "pool"``)."""
    return cache_dir("scenarios") / "pool"


def draw_plans(seeds: Iterable[int], *, duration_s: float = 60.0, activities: SequenceABC[str] | None = None,
               transitions: Transitions | None = None) -> list[Scenario]:
    """``draw_scenario(seed, ...)`` for each seed (plans are cheap; simulation is what the pool saves)."""
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"scenario_pool: seeds must be ints >= 0, got {s!r}")
        out.append(draw_scenario(int(s), duration_s=duration_s, activities=activities, transitions=transitions))
    return out


def _rounded(sim: SimulatedScenario, keep_qpos: bool) -> SimulatedScenario:
    seq = sim.sequence
    q = sim.qpos.astype(np.float32).astype(np.float64) if keep_qpos else np.zeros((seq.n_frames, 0))
    seq2 = Sequence(positions=seq.positions.astype(np.float32).astype(np.float64),
                    confidence=seq.confidence.astype(np.float32).astype(np.float64), fps=seq.fps,
                    labels=np.asarray([str(v) for v in seq.labels], dtype=object),
                    meta=json.loads(json.dumps(seq.meta, default=json_default)))
    return SimulatedScenario(seq2, q, sim.camera)


def _write(path: Path, sim: SimulatedScenario, keep_qpos: bool) -> None:
    seq = sim.sequence
    arrays = dict(format=np.array(POOL_FORMAT), positions=seq.positions.astype(np.float32),
                  confidence=seq.confidence.astype(np.float32), labels=np.asarray(seq.labels).astype(str),
                  fps=np.array(float(seq.fps)), camera=np.array(json.dumps(sim.camera.to_dict())),
                  meta=np.array(json.dumps(seq.meta, default=json_default)))
    if keep_qpos:
        arrays["qpos"] = sim.qpos.astype(np.float32)
    atomic_savez(path, **arrays)


def _read(path: Path, keep_qpos: bool) -> SimulatedScenario | None:
    """The stored scenario, or None when the file is absent, damaged, foreign or lacks a needed qpos."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            if int(f["format"]) != POOL_FORMAT or (keep_qpos and "qpos" not in f.files):
                return None
            pos = np.asarray(f["positions"], dtype=np.float64)
            conf = np.asarray(f["confidence"], dtype=np.float64)
            labels = f["labels"].astype(object)
            if pos.ndim != 3 or pos.shape[1:] != (15, 3) or conf.shape != pos.shape[:2] \
                    or labels.shape != pos.shape[:1] or not np.isfinite(pos).all():
                return None
            seq = Sequence(positions=pos, confidence=conf, fps=float(f["fps"]), labels=labels,
                           meta=json.loads(str(f["meta"])))
            q = np.asarray(f["qpos"], dtype=np.float64) if keep_qpos else np.zeros((len(pos), 0))
            return SimulatedScenario(seq, q, CameraPose.from_dict(json.loads(str(f["camera"]))))
    except (OSError, ValueError, KeyError, TypeError, EOFError):
        return None                    # damaged: simulated again and rewritten
    except Exception:                  # zipfile.BadZipFile and friends
        return None


def _simulate_to(path: str, scenario_dict: dict, recipe, noise: float, keep_qpos: bool) -> str:
    """Worker: simulate one plan and store it (returns the path)."""
    sim = simulate(Scenario.from_dict(scenario_dict), recipe, noise=noise)
    _write(Path(path), sim, keep_qpos)
    return path


def _workers(workers: int | None, n: int) -> int:
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    return max(1, min(int(workers), n))


def iter_simulated(plans: SequenceABC[Scenario], recipe=None, *, noise: float = 1.0, workers: int | None = None,
                   progress: bool = True, keep_qpos: bool = False, directory=None,
                   desc: str = "scenarios") -> Iterator[SimulatedScenario]:
    """Simulated ``plans`` in order, each from disk when there, else simulated (in parallel) and stored.

    Lazy: a result is yielded as soon as it and all before it are ready, so
    hours of streams need not sit in memory at once.
    """
    if not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
    for p in plans:
        if not isinstance(p, Scenario):
            raise TypeError(f"expected Scenario plans, got {type(p).__name__}")
    rec = resolve_recipe(recipe)
    folder = Path(directory) if directory is not None else pool_dir()
    library = clips.library_fingerprint()
    paths = [folder / f"{ScenarioCache.key(p, rec, noise, library)}.npz" for p in plans]
    missing = [i for i, path in enumerate(paths) if not path.is_file()]
    bar = tqdm(total=len(plans), desc=desc, unit="sc", disable=not progress or not missing, file=sys.stderr)
    n_workers = _workers(workers, len(missing)) if missing else 1
    if missing:
        folder.mkdir(parents=True, exist_ok=True)
    pending = set(missing)
    if n_workers == 1:
        for i, path in enumerate(paths):
            sim = _read(path, keep_qpos)
            if sim is None:
                sim = simulate(plans[i], rec, noise=noise)
                _write(path, sim, keep_qpos)
                sim = _rounded(sim, keep_qpos)
            bar.update(1)
            yield sim
        bar.close()
        return
    # spawn: a clean interpreter per worker (MuJoCo/OpenGL state does not survive fork)
    ctx = multiprocessing.get_context("spawn")
    ex = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx)
    try:
        queue = iter(sorted(pending))
        running: dict = {}

        def submit_next() -> None:
            i = next(queue, None)
            if i is not None:
                running[ex.submit(_simulate_to, str(paths[i]), plans[i].to_dict(), rec, float(noise),
                                  keep_qpos)] = i

        for _ in range(2 * n_workers):
            submit_next()
        done: set[int] = set()
        nxt = 0
        while nxt < len(plans):
            while nxt < len(plans) and (nxt not in pending or nxt in done):
                sim = _read(paths[nxt], keep_qpos)
                if sim is None:            # damaged or lacking qpos: redo here
                    sim = simulate(plans[nxt], rec, noise=noise)
                    _write(paths[nxt], sim, keep_qpos)
                    sim = _rounded(sim, keep_qpos)
                if nxt not in pending:
                    bar.update(1)
                yield sim
                nxt += 1
            if nxt >= len(plans):
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                i = running.pop(fut)
                fut.result()
                done.add(i)
                bar.update(1)
                submit_next()
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    bar.close()


def simulated_scenarios(plans: SequenceABC[Scenario], recipe=None, **kwargs) -> list[SimulatedScenario]:
    """`iter_simulated` as a list."""
    return list(iter_simulated(plans, recipe, **kwargs))


def iter_scenario_pool(seeds: Iterable[int], *, duration_s: float = 60.0, activities: SequenceABC[str] | None = None,
                       transitions: Transitions | None = None, noise: float = 1.0, recipe=None,
                       workers: int | None = None, progress: bool = True, keep_qpos: bool = False,
                       directory=None) -> Iterator[SimulatedScenario]:
    """Lazy `scenario_pool`."""
    plans = draw_plans(seeds, duration_s=duration_s, activities=activities, transitions=transitions)
    return iter_simulated(plans, recipe, noise=noise, workers=workers, progress=progress, keep_qpos=keep_qpos,
                          directory=directory)


def scenario_pool(seeds: Iterable[int], *, duration_s: float = 60.0, activities: SequenceABC[str] | None = None,
                  transitions: Transitions | None = None, noise: float = 1.0, recipe=None, workers: int | None = None,
                  progress: bool = True, keep_qpos: bool = False, directory=None) -> list[SimulatedScenario]:
    """Simulated scenarios of ``draw_scenario(seed, ...)`` for each seed, in order (see the module docstring).

    Parameters
    ----------
    seeds : iterable of int
        Scenario seeds (see `harsim.envs.seeds` for the train / validation / test ranges).
    duration_s, activities, transitions : as `harsim.envs.scenario.draw_scenario`.
    noise : float, default=1.0
        Factor on the recipe's sensor noise.
    recipe : Recipe, path, dict or None
        Default datasets/daily-living.toml.
    workers : int, optional
        Worker processes for the scenarios not on disk (default: the CPU count).
    progress : bool
        A tqdm bar on stderr while simulating.
    keep_qpos : bool
        Also store and return the humanoid's qpos (for renders).
    directory : path, optional
        Another folder than `pool_dir()`.
    """
    return list(iter_scenario_pool(seeds, duration_s=duration_s, activities=activities, transitions=transitions,
                                   noise=noise, recipe=recipe, workers=workers, progress=progress,
                                   keep_qpos=keep_qpos, directory=directory))
