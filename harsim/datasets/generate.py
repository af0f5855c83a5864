"""Recipe -> jobs -> workers -> dataset: the runner behind ``harsim generate``.

A recipe (`harsim.datasets.recipe`) expands into a deterministic list of `ClipJob`s
(`plan_jobs`); each job is turned into one `Sequence` by a *synthesizer*, a
plain function ``synthesize(job, recipe) -> Sequence`` (the simulator's
``harsim.datasets.synth:synthesize_clip`` by default), run in a process pool or on Ray.
Each finished sequence is stored at once as ``parts/<id>.arrow``; when all
jobs have run, the parts are joined in job order into ``frames.parquet`` and
``manifest.json`` is written (`harsim.datasets.dataset.finalize`).

Guarantees
----------
- The job list depends only on the recipe and the sources found; the seed of
  job *i* depends only on (recipe seed, *i*): it is the 63-bit integer drawn
  from ``SeedSequence(recipe.seed).spawn(2)[0].spawn(i + 1)[i]``. A job's
  ``subject_seed`` depends only on (recipe seed, subject name) (branch 1 of
  the same tree, keyed by the CRC-32 of the name): a synthesizer that draws
  the body from it gives each simulated person one body across all clips.
  So the same recipe and seed give byte-identical ``frames.parquet`` and
  ``manifest.json`` whatever ``workers`` and ``engine`` (the manifest records
  neither, nor any time), provided the synthesizer draws only from these seeds.
- Resume: a job whose part exists, matches its sha256 sidecar and holds the
  job's id and seed is not run again; a part that does not match (bytes
  changed anywhere in it, no sidecar, unreadable) is deleted and redone, and
  the run says so ("redid 2 damaged parts: ..."). Parts and sidecars are
  written under a temporary name and renamed when complete, so an interrupted
  run (Ctrl-C, kill -9, a killed machine) loses at most the jobs in flight;
  the temporary files it leaves are removed by the next run. Every run
  rebuilds ``frames.parquet`` and ``manifest.json`` from the verified parts,
  so a run killed at any point and rerun gives the same bytes in every file
  of the folder as an uninterrupted run (tested with kill -9 at random points,
  during the final write too). ``run.json`` records the recipe fingerprint: a
  folder started by another recipe or seed is refused instead of mixed.
- Before any work the recipe's size is checked (`harsim.datasets.recipe.size_estimate`:
  jobs, frames and memory per job from the job counts, without building the
  job list) against its ``[limits]``; the output folder must be new, empty, or
  a harsim dataset / run (else ``force``).
- A job that raises is recorded in the manifest's ``failures`` (job index, id,
  seed, source, exception) and printed; every other job still completes and
  the dataset is finalized without it. A rerun retries failed jobs. When every
  job fails, no dataset is written (`NoSequencesError`).

The synthesizer must be importable by the workers: a top-level function of a
module (passed as the function or as ``"package.module:function"``). It must
return a Sequence of ``job.activity``; the runner sets its ``meta`` id,
subject, source and seed from the job.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import importlib
import importlib.metadata
import json
import multiprocessing
import os
import re
import sys
import time
import traceback
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence as SequenceABC
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from recognizer import cad60
from recognizer.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, bad_input
from recognizer.files import OutputExistsError, atomic_write, check_output
from recognizer.skeleton import Sequence

from harsim.datasets import dataset
from harsim.datasets.jobs import ClipJob, Synthesizer
from harsim.datasets.recipe import Recipe, RecipeError, check_size, load_recipe, size_estimate

__all__ = [
    "DATA_VERSION", "DEFAULT_SYNTHESIZER", "FORMER_SYNTHESIZERS", "ClipJob", "GenerateError", "NoSequencesError",
    "OtherRunError", "RunFailedError", "clip_library", "data_fingerprint", "discover_sources", "estimate_run",
    "generate", "job_seed", "main_generate", "plan_jobs", "resolve_synthesizer", "subject_seed",
]

DEFAULT_SYNTHESIZER = "harsim.datasets.synth:synthesize_clip"
#: Synthesizer names that earlier versions (flat modules, before the layer subpackages) stored in
#: run.json and manifests, read as today's names so that their unfinished datasets still resume.
FORMER_SYNTHESIZERS = {"harsim.synth:synthesize_clip": DEFAULT_SYNTHESIZER}
# The built-in clip catalogue: a function returning {activity: [clip name, ...]}.
BUILTIN_CLIPS = "harsim.motion.clips:list_clips"
#: Bumped whenever the synthesizer makes other data from the same recipe and clips (the data
#: fingerprint and a run's claim hold it, so caches and resumed runs of older code are not reused).
#: 2: NiTE's kept thigh and head lengths (`harsim.sensing.sensor.keep_lengths`).
#: 3: physics (pushes, falls) steps of 3.70 ms instead of 1.96 ms.
#: 4: a fall holds the lying pose once the person has lain still (`harsim.motion.physics.REST_STOP_S`).
DATA_VERSION = 4
RUN_FILE = "run.json"
LOCK_FILE = ".harsim.lock"



class GenerateError(RuntimeError):
    """The run cannot start or continue (bad synthesizer, foreign output folder, no Ray, ...)."""


class OtherRunError(GenerateError):
    """The output folder holds a run of another recipe, seed, clip library, synthesis code or
    synthesizer (its run.json says so): resuming it would mix two datasets. ``folder`` and
    ``what`` (what it holds) are kept for callers that handle it."""

    def __init__(self, folder: Path, what: str) -> None:
        self.folder, self.what = Path(folder), what
        super().__init__(f"{folder}: holds a run of {what} ({self.folder / RUN_FILE}); use another --out or "
                         "delete the folder")


class RunFailedError(GenerateError):
    """The run started and failed (a Ray worker died, every job failed): a failed run, exit 1, not
    bad input (exit 2, the other GenerateErrors)."""


class NoSequencesError(RunFailedError):
    """Every job failed: no dataset was written. ``failures`` lists them (as the manifest would)."""

    def __init__(self, message: str, failures: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.failures = failures


# --- Jobs ---------------------------------------------------------------------------
def _state(seed: int, key: tuple[int, ...]) -> int:
    # SeedSequence(seed, spawn_key=k) is exactly the child that .spawn() would hand out at k.
    ss = np.random.SeedSequence(seed, spawn_key=key)
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def job_seed(recipe_seed: int, index: int) -> int:
    """Seed of job `index`: ``SeedSequence(recipe_seed).spawn(2)[0].spawn(index + 1)[index]``, 63 bits."""
    return _state(recipe_seed, (0, index))


def subject_seed(recipe_seed: int, subject: str) -> int:
    """Seed of a subject's body: branch 1 of the recipe's seed tree, keyed by CRC-32 of the name."""
    return _state(recipe_seed, (1, zlib.crc32(subject.encode("utf-8"))))


def slug(name: str) -> str:
    """``"cooking (chopping)"`` -> ``"cooking-chopping"``."""
    s = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    return s or "activity"


def discover_sources(recipe: Recipe) -> dict[str, list[str]]:
    """The source refs each enabled source offers, per activity.

    Built-in clips come from ``harsim.motion.clips.list_clips()`` (``{activity: [clip
    name, ...]}``, imported lazily); CAD-60 recordings from the label files of
    ``recipe.sources.cad60`` (every subject folder, sorted naturally).

    Returns
    -------
    dict of str to list of str
        ``{activity: ["builtin:<clip>", ..., "cad60:<subject>/<id>", ...]}``.

    Raises
    ------
    GenerateError
        The built-in catalogue is not importable, or a CAD-60 label file is malformed.
    """
    found: dict[str, list[str]] = {}
    if recipe.sources.builtin:
        provider = _import_callable(BUILTIN_CLIPS, what="built-in clip catalogue")
        clips = provider()
        if not isinstance(clips, Mapping):
            raise GenerateError(f"{BUILTIN_CLIPS}() must return {{activity: [clip name, ...]}}, "
                                f"got {type(clips).__name__}")
        for activity, names in clips.items():
            found.setdefault(str(activity), []).extend(f"builtin:{n}" for n in sorted(map(str, names)))
    if recipe.sources.cad60 is not None:
        root = recipe.sources.cad60
        folders = sorted((d for d in root.iterdir() if d.is_dir() and (
            re.fullmatch(r"data\d+", d.name) or (d / cad60.LABEL_FILE).is_file())),
            key=lambda d: cad60.natural_key(d.name))
        try:
            declared = cad60.read_activity_set(root)    # a folder's own activity set (activities.txt)
        except (OSError, ValueError) as exc:
            raise GenerateError(f"sources.cad60: {exc}") from None
        for folder in folders:
            try:
                labels = cad60.read_labels(folder, known=declared)
            except (OSError, ValueError) as exc:
                raise GenerateError(f"sources.cad60: {exc}") from None
            for seq_id in sorted(labels):
                found.setdefault(labels[seq_id], []).append(f"cad60:{folder.name}/{seq_id}")
    return found


def _selected_refs(recipe: Recipe, available: Mapping[str, SequenceABC[str]]) -> tuple[list[str], dict]:
    """The activities of the run, in order, and their usable source refs (checked like `plan_jobs`)."""
    src = recipe.sources
    wanted_subjects = set(src.cad60_subjects)

    def usable(ref: str) -> bool:
        kind, _, name = ref.partition(":")
        if kind == "builtin":
            return src.builtin
        if kind == "cad60":
            return src.cad60 is not None and (not wanted_subjects or name.split("/")[0] in wanted_subjects)
        raise RecipeError(f"{recipe.path or recipe.name}: unknown source kind in ref {ref!r}")

    excluded = {f"builtin:{name}" for name in src.exclude_clips}
    offered = {r for rs in available.values() for r in rs}
    unknown = sorted(excluded - offered)
    if unknown:
        raise RecipeError(f"{recipe.path or recipe.name}: sources.exclude_clips: "
                          f"{[u.partition(':')[2] for u in unknown]} are not built-in clips")
    refs = {a: [r for r in rs if usable(r) and r not in excluded] for a, rs in available.items()}
    refs = {a: rs for a, rs in refs.items() if rs}
    if src.activities:
        absent = [a for a in src.activities if a not in refs]
        if absent:
            raise RecipeError(f"{recipe.path or recipe.name}: sources.activities: {absent} not offered "
                              f"by the enabled sources; available: {sorted(refs)}")
        return list(src.activities), refs
    return sorted(refs), refs


def estimate_run(recipe: Recipe, available: Mapping[str, SequenceABC[str]]):
    """The size of the run (`harsim.datasets.recipe.SizeEstimate`) from the job counts, without the job list.

    Each built-in activity makes ``subjects.count * clips.per_activity`` jobs;
    each CAD-60 recording ``clips.per_activity`` jobs, its length estimated from
    its file size (see `harsim.datasets.recipe.size_estimate`). Fast for any count.
    """
    activities, refs = _selected_refs(recipe, available)
    n_builtin = sum(1 for a in activities if any(r.startswith("builtin:") for r in refs[a]))
    recorded = []
    for a in activities:
        for ref in refs[a]:
            if ref.startswith("cad60:") and recipe.sources.cad60 is not None:
                try:
                    recorded.append((recipe.sources.cad60 / f"{ref.split(':', 1)[1]}.txt").stat().st_size)
                except OSError:
                    recorded.append(0)  # a missing file fails its job, with its name
    return size_estimate(recipe, builtin_jobs=n_builtin * recipe.subjects.count * recipe.clips.per_activity,
                         recorded_bytes=recorded)


def plan_jobs(recipe: Recipe, available: Mapping[str, SequenceABC[str]]) -> list[ClipJob]:
    """Expand a recipe into its jobs, deterministically.

    Order: activities in the recipe's order (``sources.activities``) or sorted
    by name; within an activity, built-in jobs (subject 1..count, clip
    1..per_activity; subject *k*'s clip *c* uses the activity's clips in turn)
    then CAD-60 jobs (each recording in subject, id order, variants
    1..per_activity).

    Parameters
    ----------
    recipe : Recipe
    available : mapping of str to list of str
        Source refs per activity, as `discover_sources` returns. Refs of a
        source the recipe does not enable are ignored.

    Returns
    -------
    list of ClipJob

    Raises
    ------
    RecipeError
        ``sources.activities`` names an activity no enabled source has, the
        recipe yields no job, or the run is over the recipe's ``[limits]``
        (checked first, from the counts: a huge recipe is refused at once).
    """
    check_size(recipe, estimate_run(recipe, available))
    activities, refs = _selected_refs(recipe, available)

    jobs: list[ClipJob] = []
    per = recipe.clips.per_activity

    def add(activity: str, subject: str, clip: int, source: str, sequence_id: str) -> None:
        i = len(jobs)
        jobs.append(ClipJob(i, sequence_id, activity, subject, clip, source,
                            job_seed(recipe.seed, i), subject_seed(recipe.seed, subject)))

    for activity in activities:
        builtin = [r for r in refs[activity] if r.startswith("builtin:")]
        recorded = [r for r in refs[activity] if r.startswith("cad60:")]
        if builtin:
            for s in range(1, recipe.subjects.count + 1):
                subject = f"s{s:02d}"
                for c in range(1, per + 1):
                    ref = builtin[((s - 1) * per + c - 1) % len(builtin)]
                    add(activity, subject, c, ref, f"{slug(activity)}-{subject}-c{c:02d}")
        for ref in recorded:
            subject, rec_id = ref.split(":", 1)[1].split("/", 1)
            for v in range(1, per + 1):
                add(activity, subject, v, ref, f"cad60-{subject}-{rec_id}-v{v:02d}")
    if not jobs:
        raise RecipeError(f"{recipe.path or recipe.name}: sources: the recipe yields no job "
                          f"(no clip or recording found for its sources)")
    seen: dict[str, ClipJob] = {}
    for job in jobs:
        if job.sequence_id in seen:
            raise RecipeError(f"{recipe.path or recipe.name}: sources.activities: {seen[job.sequence_id].activity!r} "
                              f"and {job.activity!r} give the same sequence id {job.sequence_id!r}")
        seen[job.sequence_id] = job
    return jobs


# --- Synthesizer resolution ---------------------------------------------------------
def _import_callable(spec: str, *, what: str) -> Callable:
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise GenerateError(f"{what} {spec!r}: expected 'package.module:function'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise GenerateError(f"{what} {spec!r}: cannot import {module_name} ({exc}); is it installed?"
                            ) from None
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise GenerateError(f"{what} {spec!r}: {module_name} has no {attr}")
    if not callable(obj):
        raise GenerateError(f"{what} {spec!r}: not callable")
    return obj


def resolve_synthesizer(synthesize: Synthesizer | str) -> tuple[Synthesizer | str, str]:
    """Check a synthesizer before any work; return (what to send to workers, its name).

    A ``"module:function"`` string is imported here (so a typo fails at once) and
    sent as the string; a function must be a top-level function of an importable
    module (so the worker processes can import it).
    """
    if isinstance(synthesize, str):
        synthesize = FORMER_SYNTHESIZERS.get(synthesize, synthesize)
        try:
            _import_callable(synthesize, what="synthesizer")
        except GenerateError as exc:
            if synthesize != DEFAULT_SYNTHESIZER:
                raise
            raise GenerateError(f"{exc}: the simulator's clip synthesizer is not installed; pass "
                                f"--synthesizer package.module:function") from None
        return synthesize, synthesize
    if not callable(synthesize):
        raise GenerateError(f"synthesizer must be a function or 'module:function', got {synthesize!r}")
    module = getattr(synthesize, "__module__", None)
    qualname = getattr(synthesize, "__qualname__", "")
    if not module or "<locals>" in qualname or "<lambda>" in qualname:
        raise GenerateError(f"synthesizer {synthesize!r} must be a top-level function of a module "
                            f"(worker processes import it by name)")
    return synthesize, f"{module}:{qualname}"


_CACHE: dict[str, Callable] = {}


def _load(synth: Synthesizer | str) -> Synthesizer:
    if not isinstance(synth, str):
        return synth
    if synth not in _CACHE:
        _CACHE[synth] = _import_callable(synth, what="synthesizer")
    return _CACHE[synth]


# --- One job (runs in a worker) -----------------------------------------------------
def run_job(job: ClipJob, recipe: Recipe, synth: Synthesizer | str) -> dict[str, Any]:
    """Synthesize one job and return its part bytes, or the failure; never raises for the job's errors."""
    try:
        seq = _load(synth)(job, recipe)
        if not isinstance(seq, Sequence):
            raise TypeError(f"the synthesizer returned {type(seq).__name__}, not a recognizer Sequence")
        if seq.activity != job.activity:
            raise ValueError(f"the synthesizer returned activity {seq.activity!r} for a job of "
                             f"{job.activity!r}")
        seq.meta.update(id=job.sequence_id, subject=job.subject, source=job.source, seed=job.seed)
        return {"index": job.index, "ok": True, "part": dataset.part_bytes(seq), "frames": seq.n_frames}
    except Exception as exc:  # reported per job: the rest of the dataset goes on
        return {"index": job.index, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc()}


# --- The run ------------------------------------------------------------------------
VERSIONED = ("harsim", "recognizer", "numpy", "mujoco", "pandas", "pyarrow")


def package_versions() -> dict[str, str | None]:
    """Versions of the packages a dataset depends on (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in VERSIONED:
        if name in ("harsim", "recognizer"):
            out[name] = importlib.import_module(name).__version__
            continue
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = ".".join(map(str, sys.version_info[:3]))
    return out


def generate(recipe: Recipe, out_dir: str | os.PathLike, synthesize: Synthesizer | str, *,
             workers: int = 1, engine: str = "local", progress: bool = True,
             available: Mapping[str, SequenceABC[str]] | None = None, force: bool = False) -> dict[str, Any]:
    """Run a recipe into a dataset folder, resuming what a previous run finished.

    Parameters
    ----------
    recipe : Recipe
    out_dir : path-like
        The dataset folder (created). A folder of an unfinished run of the same
        recipe and seed is resumed (its parts verified, damaged ones redone), a
        finished one rebuilt from its parts; one of another recipe is refused,
        and so is a non-empty folder that is not a harsim dataset or run.
    synthesize : function or "module:function"
        ``synthesize(job, recipe) -> Sequence``; a top-level importable function.
    workers : int, default=1
        Processes (local) or CPUs (a Ray instance started here). With 1 and the
        local engine, jobs run in this process.
    engine : {"local", "ray"}, default="local"
        ``"ray"`` runs the same jobs as Ray tasks: it joins the cluster at
        ``$RAY_ADDRESS`` when set (or an already initialised Ray), else starts a
        local Ray with ``num_cpus=workers``. Needs ``pip install 'harsim[ray]'``.
    progress : bool, default=True
        Show a tqdm progress bar on stderr.
    available : mapping, optional
        Source refs per activity (see `plan_jobs`); default `discover_sources`.
    force : bool, default=False
        Write into a non-empty folder that is not a harsim dataset (its other
        files are left alone; a run of another recipe is still refused).

    Returns
    -------
    dict
        The manifest written (see `harsim.datasets.dataset.finalize`): ``name``, ``seed``,
        ``recipe``, ``synthesizer``, ``versions``, ``counts`` (jobs, sequences,
        frames, failures, per_activity), ``failures``, ``sequence_ids``,
        ``sequences``.

    Raises
    ------
    GenerateError, RecipeError, recognizer.files.OutputExistsError
        Before any work: bad arguments, synthesizer, sources, a run over the
        recipe's ``[limits]``, or a foreign folder. `NoSequencesError` (a
        GenerateError) when every job failed: nothing is written then.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise GenerateError(f"workers must be an int >= 1, got {workers!r}")
    if engine not in ("local", "ray"):
        raise GenerateError(f"engine must be 'local' or 'ray', got {engine!r}")
    synth, synth_name = resolve_synthesizer(synthesize)
    try:
        out = check_output(out_dir, kind="dir", force=force, ours=dataset.is_dataset_folder,
                           what="harsim generate")
    except OutputExistsError as exc:
        raise OutputExistsError(f"{exc} (it holds no harsim dataset)") from None
    except ValueError as exc:
        raise GenerateError(str(exc)) from None
    jobs = plan_jobs(recipe, discover_sources(recipe) if available is None else available)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GenerateError(f"{out}: cannot create the folder ({exc.strerror or exc})") from None
    say = functools.partial(print, file=sys.stderr)
    with _lock(out):
        parts = out / dataset.PARTS_DIR
        stale = _remove_temporaries(out)  # left by a killed run; we hold the lock
        if stale:
            say(f"harsim generate: {out}: removed {stale} temporary file{'s' * (stale > 1)} "
                f"left by an interrupted run")
        _claim(out, recipe, synth_name, len(jobs))
        if parts.exists() and not parts.is_dir():
            raise GenerateError(f"{parts}: is a file where the dataset's parts folder belongs; remove it")
        parts.mkdir(exist_ok=True)
        pending, damaged = [], {}
        for job in jobs:
            state = _part_state(out, job)
            if state is not None:
                pending.append(job)
                if state:
                    damaged[job.sequence_id] = state
        failures: dict[int, dict[str, Any]] = {}
        bar = _progress(total=len(jobs), initial=len(jobs) - len(pending), desc=recipe.name,
                        disable=not progress)
        with bar:
            runner = _run_ray if engine == "ray" else _run_local
            for result in runner(pending, recipe, synth, workers):
                job = jobs[result["index"]]
                if result["ok"]:
                    dataset.write_part_bytes(out, job.sequence_id, result["part"])
                else:
                    failures[job.index] = {"index": job.index, "sequence_id": job.sequence_id,
                                           "activity": job.activity, "subject": job.subject,
                                           "source": job.source, "seed": job.seed,
                                           "error": result["error"]}
                    bar.write(f"harsim: job {job.index} {job.sequence_id} (seed {job.seed}) failed: "
                              f"{result['error']}\n{result['traceback'].rstrip()}", file=sys.stderr)
                bar.update(1)
        if damaged:
            _report_redone(say, out, damaged, {f["sequence_id"] for f in failures.values()})
        done = [j.sequence_id for j in jobs if j.index not in failures]
        if not done:
            listed = [failures[i] for i in sorted(failures)]
            raise NoSequencesError(f"{out}: every one of the {len(jobs)} jobs failed (the first: "
                                   f"{listed[0]['sequence_id']}: {listed[0]['error']}); no dataset written",
                                   listed)
        manifest = {
            "name": recipe.name,
            "seed": recipe.seed,
            "recipe": recipe.to_dict(),
            "synthesizer": synth_name,
            "versions": package_versions(),
            "counts": {"jobs": len(jobs)},
            "failures": [failures[i] for i in sorted(failures)],
        }
        return dataset.finalize(out, done, manifest)


def _report_redone(say, out: Path, damaged: dict[str, str], failed: set[str]) -> None:
    """One line per kind: parts that did not match their checksum, parts that had none."""
    unchecked = {i: r for i, r in damaged.items() if r.startswith("no checksum file")}
    for group, what in (({i: r for i, r in damaged.items() if i not in unchecked}, "damaged part"),
                        (unchecked, "part without a checksum file (written by an older harsim)")):
        if not group:
            continue
        redone = [i for i in group if i not in failed]
        shown = ", ".join(f"{i} ({group[i]})" if what == "damaged part" else i for i in redone[:5])
        plural = what.replace("part", "parts", 1) if len(redone) != 1 else what
        say(f"harsim generate: {out}: redid {len(redone)} {plural}" + (f": {shown}" if redone else "")
            + (", ..." if len(redone) > 5 else "")
            + (f" ({len(group) - len(redone)} more failed)" if len(redone) < len(group) else ""))


def _part_state(out: Path, job: ClipJob) -> str | None:
    """None: the job's part is there and sound. "": no part (run the job). Else why it is damaged.

    A damaged part (and its sidecar) is deleted here, so a run killed before
    redoing it does not trust it either.
    """
    path = dataset.part_path(out, job.sequence_id)
    if not path.exists() and not path.is_symlink():
        return ""
    try:
        info = dataset.verify_part(path)
        if info.get("id") != job.sequence_id or info.get("seed") != job.seed:
            reason = f"holds {info.get('id')!r} seed {info.get('seed')!r}"
        else:
            return None
    except dataset.DatasetError as exc:
        text = str(exc)
        reason = text[len(str(path)) + 2:] if text.startswith(f"{path}: ") else text
    for victim in (path, dataset.checksum_path(path)):
        if victim.is_dir() and not victim.is_symlink():
            raise GenerateError(f"{victim}: is a folder where a file of the dataset belongs; remove it")
        victim.unlink(missing_ok=True)
    return reason


def _remove_temporaries(out: Path) -> int:
    """Delete the temporary files of interrupted atomic writes (``.<name>.<random>.tmp``)."""
    n = 0
    for folder in (out, out / dataset.PARTS_DIR):
        if not folder.is_dir():
            continue
        for entry in folder.iterdir():
            if dataset.is_temp_name(entry.name) and entry.is_file():
                entry.unlink(missing_ok=True)
                n += 1
    return n


def clip_library(recipe: Recipe) -> str | None:
    """The fingerprint of the clip library a recipe draws on (`harsim.motion.clips.library_fingerprint`),
    None for a recipe without built-in clips."""
    if not recipe.sources.builtin:
        return None
    from harsim.motion.clips import library_fingerprint  # noqa: PLC0415 (heavy: MuJoCo)

    return library_fingerprint()


def data_fingerprint(recipe: Recipe) -> str:
    """sha256 of the recipe's fingerprint, the clip library it draws on and `DATA_VERSION`: the key
    of any cache of the data a recipe makes (an edited clip makes new data from the same recipe)."""
    text = json.dumps([recipe.fingerprint(), clip_library(recipe), DATA_VERSION])
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _claim(out: Path, recipe: Recipe, synth_name: str, n_jobs: int) -> None:
    """Write run.json, or check that the folder belongs to this recipe, seed, clip library and
    synthesizer."""
    claim = {"format": "harsim-run", "recipe_fingerprint": recipe.fingerprint(), "seed": recipe.seed,
             "synthesizer": synth_name, "jobs": n_jobs}
    if recipe.sources.builtin:
        claim["clip_library"] = clip_library(recipe)
    claim["data_version"] = DATA_VERSION
    path = out / RUN_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            old = None
        if isinstance(old, dict) and isinstance(old.get("synthesizer"), str):
            old["synthesizer"] = FORMER_SYNTHESIZERS.get(old["synthesizer"], old["synthesizer"])
        if old != claim:
            raise OtherRunError(out, "another recipe, seed, clip library, synthesis code or synthesizer"
                                if isinstance(old, dict) else "an unreadable run.json")
        return
    parts = out / dataset.PARTS_DIR
    if parts.is_dir() and any(next(parts.glob(f"*{suffix}"), None) for suffix in (dataset.PART_SUFFIX, ".parquet")):
        raise GenerateError(f"{out}: has parts but no {RUN_FILE}; use another --out or delete the folder")
    atomic_write(path, (json.dumps(claim, indent=2) + "\n").encode("utf-8"))


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the folder: two runs must not write the same parts."""
    try:
        import fcntl  # noqa: PLC0415 (POSIX only: no lock on Windows)
    except ImportError:  # pragma: no cover - Windows: no lock
        yield
        return
    with open(out / LOCK_FILE, "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise GenerateError(f"{out}: another harsim generate is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _progress(**kwargs):
    return tqdm(unit="seq", file=sys.stderr, dynamic_ncols=True, **kwargs)


def _run_local(jobs: list[ClipJob], recipe: Recipe, synth, workers: int) -> Iterator[dict[str, Any]]:
    if not jobs:
        return
    if workers == 1:
        for job in jobs:
            yield run_job(job, recipe, synth)
        return
    # spawn: a clean interpreter per worker (MuJoCo/OpenGL state does not survive fork)
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx)
    try:
        # At most 2 jobs per worker in flight: results (part bytes) do not pile up in memory.
        queue = iter(jobs)
        running = set()
        for job in queue:
            running.add(pool.submit(run_job, job, recipe, synth))
            if len(running) >= 2 * workers:
                break
        while running:
            finished, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                yield fut.result()
                nxt = next(queue, None)
                if nxt is not None:
                    running.add(pool.submit(run_job, nxt, recipe, synth))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _import_ray():
    try:
        import ray  # noqa: PLC0415 (optional extra: harsim[ray])
    except ImportError:
        raise GenerateError("--engine ray needs Ray: pip install 'harsim[ray]'") from None
    return ray


def _run_ray(jobs: list[ClipJob], recipe: Recipe, synth, workers: int) -> Iterator[dict[str, Any]]:
    ray = _import_ray()
    if not jobs:
        return
    started = False
    if not ray.is_initialized():
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)
        else:
            # A local Ray: its workers get our import path, like spawned processes do.
            path = os.pathsep.join(p for p in sys.path if p)
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": path}})
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        recipe_ref = ray.put(recipe)
        queue = iter(jobs)
        running = []
        limit = 2 * max(workers, int(ray.cluster_resources().get("CPU", workers)))
        for job in queue:
            running.append(task.remote(job, recipe_ref, synth))
            if len(running) >= limit:
                break
        while running:
            ready, running = ray.wait(running, num_returns=1)
            for ref in ready:
                try:
                    yield ray.get(ref)
                except Exception as exc:  # the worker itself died (run_job catches the job's errors)
                    raise RunFailedError(f"a Ray worker failed: {exc}") from exc
                nxt = next(queue, None)
                if nxt is not None:
                    running.append(task.remote(nxt, recipe_ref, synth))
    finally:
        if started:
            ray.shutdown()


# --- Command line -------------------------------------------------------------------
def build_parser(prog: str = "harsim generate") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Generate a synthetic skeleton dataset from a recipe.")
    p.add_argument("recipe", metavar="RECIPE", help="recipe file, or a built-in recipe by name (smoke, daily-living, ...)")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (resumed if unfinished)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="parallel workers (default 1)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local process pool or Ray (pip install 'harsim[ray]')")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="override the recipe's seed")
    p.add_argument("--synthesizer", default=DEFAULT_SYNTHESIZER, metavar="MODULE:FUNCTION",
                   help=f"clip synthesizer (default {DEFAULT_SYNTHESIZER})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true",
                   help="write into a non-empty folder that is not a harsim dataset")
    p.add_argument("--max-jobs", type=int, default=None, metavar="N",
                   help="refuse a run of more jobs (default: the recipe's limits.max_jobs, 100000)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="refuse a run of more frames (default: limits.max_frames, 50000000)")
    p.add_argument("--max-job-memory", type=float, default=None, metavar="GIB",
                   help="refuse jobs estimated to need more memory (default: limits.max_job_memory_gib, 4)")
    return p


def main_generate(argv: list[str] | None = None) -> int:
    """``harsim generate RECIPE --out DIR [--workers N] [--engine {local,ray}] [--seed N] [--synthesizer M:F]
    [--force] [--max-jobs N] [--max-frames N] [--max-job-memory GIB]``.

    Returns
    -------
    int
        The codes of `recognizer.exits`: 0 when every job succeeded, 1 when some
        failed (the dataset holds the others and the manifest lists the
        failures; when all failed, nothing is written) or a Ray worker died, 2
        for a bad recipe, output folder or arguments (nothing was run; one line
        on stderr), 130 when interrupted (rerun to resume).
    """
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    try:
        recipe = load_recipe(args.recipe)
        if args.seed is not None:
            recipe = recipe.with_seed(args.seed)
        if (args.max_jobs, args.max_frames, args.max_job_memory) != (None, None, None):
            recipe = recipe.with_limits(max_jobs=args.max_jobs, max_frames=args.max_frames,
                                        max_job_memory_gib=args.max_job_memory)
        manifest = generate(recipe, args.out, args.synthesizer, workers=args.workers,
                            engine=args.engine, progress=not args.no_progress, force=args.force)
    except RunFailedError as exc:  # every job failed (nothing written) or a Ray worker died
        print(f"harsim generate: error: {exc}", file=sys.stderr)
        for f in getattr(exc, "failures", ()):
            print(f"  failed: job {f['index']} {f['sequence_id']} seed {f['seed']}: {f['error']}", file=sys.stderr)
        return EXIT_FAILED
    except (RecipeError, GenerateError, dataset.DatasetError, OutputExistsError) as exc:
        return bad_input("harsim generate", exc)
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return bad_input("harsim generate", f"{where}{exc.strerror or exc}")
    except KeyboardInterrupt:
        print(f"harsim generate: interrupted; finished sequences are kept in {args.out}/parts: "
              f"rerun the same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    c = manifest["counts"]
    print(f"harsim generate: {args.out}: {c['sequences']} sequences, {c['frames']} frames, "
          f"{c['failures']} failed ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    for f in manifest["failures"]:
        print(f"  failed: job {f['index']} {f['sequence_id']} seed {f['seed']}: {f['error']}", file=sys.stderr)
    return EXIT_FAILED if c["failures"] else EXIT_OK


if __name__ == "__main__":
    sys.exit(main_generate())
