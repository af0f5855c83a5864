"""Test scaffolding for harsim.datasets.generate: tiny deterministic synthesizers (no simulation)
and a fake CAD-60 folder (label files and empty sequence files) for source discovery.

They are top-level functions of an importable module, as the runner requires,
so process-pool and Ray workers can import them. Every number comes from the
job's seeds, so the same job always gives the same Sequence.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from recognizer.skeleton import N_JOINTS, Sequence

# activity -> built-in clip names, standing in for harsim.motion.clips.list_clips()
AVAILABLE = {
    "drinking water": ["builtin:drink-a", "builtin:drink-b"],
    "brushing teeth": ["builtin:brush-a"],
    "waving": ["builtin:wave-a"],  # not a CAD-60 name
}
CAD60_AVAILABLE = {k: v for k, v in AVAILABLE.items() if k != "waving"}

MARKER_ENV = "HARSIM_TEST_MARKERS"  # folder: one file per synthesizer call
FAIL_ENV = "HARSIM_TEST_FAIL"       # sequence id whose job raises


def fake_cad60(root: Path, subjects=("data1", "data2")) -> Path:
    """A CAD-60-shaped folder (subject folders with a label file and empty sequence files)."""
    for i, s in enumerate(subjects):
        (root / s).mkdir(parents=True)
        ids = [f"05121645{i}{k}" for k in range(2)]
        (root / s / "activityLabel.txt").write_text(
            f"{ids[0]},drinking water,\n{ids[1]},brushing teeth,\n")
        for seq_id in ids:
            (root / s / f"{seq_id}.txt").write_text("")
    return root


def synthesize(job, recipe) -> Sequence:
    """A short random-walk skeleton; length from the recipe's duration range and the job's seed."""
    rng = np.random.default_rng(job.seed)
    body = np.random.default_rng(job.subject_seed).uniform(0.9, 1.1)
    T = max(2, int(round(recipe.clips.duration_s.sample(rng) * recipe.fps)))
    base = np.linspace(-0.8, 0.8, N_JOINTS)[:, None] * [0.3, body, 0.0] + [0.0, 0.0, 2.5]
    walk = np.cumsum(rng.normal(0.0, 0.01, size=(T, N_JOINTS, 3)), axis=0)
    conf = rng.choice([0.0, 0.5, 1.0], size=(T, N_JOINTS), p=[0.05, 0.15, 0.8])
    return Sequence(positions=base + walk, confidence=conf, fps=recipe.fps, activity=job.activity,
                    meta={"note": f"test clip {job.clip}"})


def counting_synthesize(job, recipe) -> Sequence:
    """`synthesize`, leaving a marker file per call in $HARSIM_TEST_MARKERS."""
    folder = Path(os.environ[MARKER_ENV])
    n = len(list(folder.glob(f"{job.sequence_id}.*")))
    (folder / f"{job.sequence_id}.{n}").write_text(str(job.seed))
    return synthesize(job, recipe)


def failing_synthesize(job, recipe) -> Sequence:
    """`synthesize`, but the job whose id is $HARSIM_TEST_FAIL raises."""
    if job.sequence_id == os.environ.get(FAIL_ENV):
        raise RuntimeError(f"simulated failure of {job.sequence_id}")
    return synthesize(job, recipe)
