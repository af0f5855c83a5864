"""harsim's warm-up: the simulator's probes for `recognizer.warmup.warm`, and ``harsim warmup``.

A first run compiles every numba kernel it calls, one after another (about 75 s
of compiling for the kernels of ``harsim demo`` and an env on a slow 2-core
machine). `warm` compiles them on all cores at once, from small real calls of
the generation path (`probe_place`, `probe_scene`, `probe_fall`) and of the
recognizer (`recognizer.warmup.probe_forest`, `recognizer.warmup.probe_stream`).
Each process runs one group of probes in order; a kernel another process has
written to the cache by then is loaded, not compiled again, so the groups are
ordered for that: `probe_place` compiles the forward kinematics first, and the
fall comes after the forest, by when the kinematics are in the cache.

The command line (`harsim.cli`) calls `warm_if_cold` before a command that
computes: with more than one core, the command's groups (`FOR_COMMAND`) whose
kernels are not in numba's cache yet are compiled first, on every core (all of
them on a first run; a `harsim demo` after a `harsim generate`, only the forest).
``HARSIM_NO_WARMUP=1`` turns that off (the kernels then compile on first use);
``harsim warmup`` runs it on demand (a Docker image's build, a CI step before
the tests). In Python, call `warm` once before the first ``gym.make(...).reset()``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from recognizer import warmup as _rw
from recognizer.cache import first_compile_notice
from recognizer.exits import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK

__all__ = ["probe_place", "probe_scene", "probe_fall", "GROUPS", "GENERATION", "TRAINING", "FOR_COMMAND", "warm", "warm_if_cold", "main_warmup"]

#: The smoke recipe's jobs the probes run: a seated clip at a desk (the seat placement, furniture
#: occlusion), a standing one, and the fall (MuJoCo).
SCENE_ACTIVITIES = ("working on computer", "walking")
FALL_ACTIVITY = "falling"


def _smoke_jobs(activities: Sequence[str]):
    from harsim.datasets.generate import discover_sources, plan_jobs  # noqa: PLC0415  (runs in the probe's process)
    from harsim.datasets.recipe import load_recipe  # noqa: PLC0415

    recipe = load_recipe("smoke")
    jobs = plan_jobs(recipe, discover_sources(recipe))
    chosen = []
    for activity in activities:
        found = [j for j in jobs if j.activity == activity]
        if not found:
            raise LookupError(f"the smoke recipe has no {activity!r} job")
        chosen.append(found[0])
    return recipe, chosen


@_rw.compiles("pkg-harsim-world/_fk_kernels.geom_poses-*.nbi", "pkg-harsim-motion/_placement_kernels.seat_bisect-*.nbi")
def probe_place() -> None:
    """The performances of the scene jobs (`harsim.datasets.synth.perform`): playback, perturbation and
    placement, the seated legs' bisection included, on the kinematics kernels."""
    from harsim.datasets.synth import perform  # noqa: PLC0415

    recipe, jobs = _smoke_jobs(SCENE_ACTIVITIES)
    for job in jobs:
        perform(job, recipe)


@_rw.compiles("pkg-harsim-sensing/_occlusion_kernels.occlusion_mask-*.nbi",
              "pkg-harsim-sensing/_sensor_kernels.perturb_inplace-*.nbi")
def probe_scene() -> None:
    """The scene jobs through the whole generation path (`harsim.datasets.generate.run_job`): after
    `probe_place`, the body's and the furniture's occlusion, the Kinect model, a dataset part."""
    from harsim.datasets.generate import DEFAULT_SYNTHESIZER, run_job  # noqa: PLC0415

    recipe, jobs = _smoke_jobs(SCENE_ACTIVITIES)
    for job in jobs:
        done = run_job(job, recipe, DEFAULT_SYNTHESIZER)
        if not done["ok"]:
            raise RuntimeError(f"the smoke job {job.sequence_id}: {done['error']}")


@_rw.compiles("pkg-harsim-motion/_physics_kernels.run-*.nbi")
def probe_fall() -> None:
    """The smoke recipe's fall: perturbation and MuJoCo's simulation (`harsim.datasets.synth.perform`),
    not the sensor (`probe_scene` compiles that)."""
    from harsim.datasets.synth import perform  # noqa: PLC0415

    recipe, (job,) = _smoke_jobs((FALL_ACTIVITY,))
    perform(job, recipe)


#: What ``harsim generate`` compiles: the scene on one process, the fall on another (which compiles the
#: kinematics too: the two start together).
GENERATION: tuple[tuple[_rw.Probe, ...], ...] = ((probe_place, probe_scene), (probe_fall,))

#: What a command that generates and trains compiles (``harsim demo``): the forest and then the fall on
#: one process (the kinematics are in the cache by then), the scene on the other; about 31 and 36 s of
#: compiling on a slow 2-core machine, against 64 s in one process.
TRAINING: tuple[tuple[_rw.Probe, ...], ...] = ((probe_place, probe_scene), (_rw.probe_forest, probe_fall))

#: Everything, the stream recognizer and its fall detector included (the envs, the stream benchmark).
GROUPS: tuple[tuple[_rw.Probe, ...], ...] = ((probe_place, probe_scene, probe_fall),
                                              (_rw.probe_forest, _rw.probe_stream))

#: The commands that warm up before their work (`warm_if_cold`), and the groups each one compiles.
FOR_COMMAND: dict[str, tuple[tuple[_rw.Probe, ...], ...]] = {
    "generate": GENERATION,
    "demo": TRAINING,
    "evaluate": TRAINING,
    "sim2real": TRAINING,
    "robustness": GROUPS,
    "stream-eval": GROUPS,
    "train-agent": GROUPS,
    "evaluate-agent": GROUPS,
}


def warm(workers: int | None = None, *, progress: bool = True,
         groups: Sequence[Sequence[_rw.Probe]] = GROUPS) -> dict[str, float]:
    """Compile the kernels of `groups` (default: all of harsim's and recognizer's) on `workers` processes
    (default: every core); each probe's seconds and the total (`recognizer.warmup.warm`)."""
    return _rw.warm(groups, workers, progress=progress)


def warm_if_cold(command: str) -> float | None:
    """Warm up the groups of ``harsim <command>`` (`FOR_COMMAND`) that are not in numba's cache yet
    (`recognizer.warmup.warm_if_cold`): the seconds it took, or None (nothing missing, one core,
    ``HARSIM_NO_WARMUP``). A command not in `FOR_COMMAND` only gets the first-run notice."""
    if command not in FOR_COMMAND:
        notice = first_compile_notice(f"harsim {command}")
        if notice:
            print(notice, file=sys.stderr)
        return None
    return _rw.warm_if_cold(f"harsim {command}", FOR_COMMAND[command])


def main_warmup(argv=None) -> int:
    """``harsim warmup``: compile every kernel now, on all cores (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="harsim warmup", description="compile harsim's and the recognizer's numba "
                                 "kernels into numba's cache now, on several processes at once (a first run "
                                 "does it on its own)")
    ap.add_argument("--workers", type=int, default=None,
                    help=f"processes (default: every core this process may use, {_rw.default_workers()} here)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar, no timings")
    args = ap.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        print(f"harsim warmup: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        times = warm(args.workers, progress=not args.quiet)
    except _rw.WarmupError as exc:
        print(f"harsim warmup: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if not args.quiet:
        for name, seconds in times.items():
            if name != "total":
                print(f"  {seconds:6.1f} s  {name}")
        print(f"harsim warmup: done in {times['total']:.1f} s")
    return EXIT_OK
