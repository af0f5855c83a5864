"""Posture offsets fitted to recorded people (``harsim sim2real --fit-posture``, issue 9).

For each activity of a recipe, the constant hinge offsets (degrees; the recipe's
``[posture."<activity>"]``, applied by `harsim.motion.perturb.apply`) that bring
the mean pose of the activity's built-in clips to the mean pose of the given
recorded sequences (CAD-60 subjects 1-2, the tuning subjects). The pose is
compared where the recognizer reads it: the 15 joints after
`recognizer.preprocess.preprocess` (torso at the origin, in units of the
subject's height, the torso plane facing the camera), averaged over a
sequence's frames and then over the sequences.

The clips are played on the reference body (`harsim.world.body.BodyShape`),
placed facing the camera and seen by a noise-free sensor with the recipe's NiTE
geometry (``sensor.nite_*``); their mean pose is a function of the offsets,
whose Jacobian is taken by forward differences (``FD_DEG``). A damped
Gauss-Newton step (``damping``) is taken ``iterations`` times, each offset kept
within ``max_deg``. A one-handed clip is fitted to the recorded people or to
their mirror image, whichever is nearer its own pose before the fit (the
clip keeps its handedness); ``harsim sim2real --fit-posture`` then has a clip
fitted to the mirror image performed mirrored (``[views."<activity>"]
mirror_probability = 1.0``, else 0.0), so the synthetic people use the hand
the recorded ones use.

What it measures is a statistic of the recordings (45 numbers per activity),
never a recording itself: no recorded frame is played, replayed or stored.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence as Seq
from typing import Any

import numpy as np

from recognizer.selection import SelectionConfig, preprocessed
from recognizer.skeleton import Sequence

from harsim.datasets.recipe import Recipe
from harsim.motion import clips, motions, perturb
from harsim.sensing.sensor import KinectConfig, KinectSensor
from harsim.world.body import BodyShape, shared_body

__all__ = ["FD_DEG", "fit_posture", "posture_toml", "mean_pose"]

#: The forward-difference step of the Jacobian (degrees).
FD_DEG = 2.0
_PLAY_S = 8.0           # how long each clip is played for the fit
_PLAY_SEED = 1          # the clip's own variation draws (one fixed performance)


def mean_pose(sequences: Seq[Sequence], *, mirror: bool = False,
              config: SelectionConfig | None = None) -> np.ndarray:
    """(15, 3) the mean over ``sequences`` of each one's mean preprocessed pose (``mirror``: of its mirror image)."""
    config = config or SelectionConfig()
    if not sequences:
        raise ValueError("mean_pose: no sequences")
    return np.mean([preprocessed(s, config, mirror=mirror).mean(axis=0) for s in sequences], axis=0)


def _clean_sensor(recipe: Recipe) -> KinectConfig:
    """A noise-free sensor with the recipe's NiTE geometry (every other effect off)."""
    kc = recipe.sensor.kinect_config()
    nite = {f.name: getattr(kc, f.name) for f in dataclasses.fields(kc) if f.name.startswith("nite_")}
    return dataclasses.replace(KinectConfig.perfect(), fps=recipe.fps, **nite)


class _ClipPoses:
    """The mean preprocessed pose of an activity's clips as a function of hinge offsets (radians)."""

    def __init__(self, names: Seq[str], recipe: Recipe, config: SelectionConfig) -> None:
        shape = BodyShape()
        self.body = body = shared_body(shape)
        self.config = config
        sensor = _clean_sensor(recipe)
        self.fps = sensor.fps
        self.runs = []
        for name in names:
            mo = motions.play(name, body, _PLAY_S, np.random.default_rng(_PLAY_SEED), fps=recipe.fps,
                              at_furniture=recipe.clips.furniture)
            p = perturb.Perturbation.neutral(shape)
            mo = perturb.apply(mo, p, body=body, reshape=False)
            self.runs.append((np.ascontiguousarray(mo.qpos), KinectSensor(sensor, perturb.camera_pose(p))))
        self.adr = body.joint_qpos_adr
        self.lo, self.hi = body.joint_ranges[:, 0], body.joint_ranges[:, 1]

    def __call__(self, delta: np.ndarray) -> np.ndarray:
        out = []
        for q0, sensor in self.runs:
            q = q0.copy()
            q[:, self.adr] = np.clip(q[:, self.adr] + delta, self.lo, self.hi)
            seq = sensor.observe(self.body.joints_batch(q), np.random.default_rng(0), fps=self.fps)
            out.append(preprocessed(seq, self.config).mean(axis=0))
        return np.mean(out, axis=0)


def fit_posture(real: Seq[Sequence], recipe: Recipe, *, iterations: int = 4, damping: float = 0.05,
                max_deg: float = 40.0, min_deg: float = 0.5,
                progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Per activity of ``recipe`` (its ``sources.activities``, built-in clips less ``exclude_clips``) with
    sequences in ``real``: the fitted offsets and how far the mean pose was from the recorded one before
    and after (mean joint distance, in units of the subject's height).

    Returns ``{"posture": {activity: {hinge: degrees}}, "activities": {activity: {"clips", "target",
    "gap_before", "gap_after", "max_offset_deg"}}}``; offsets under ``min_deg`` are left out.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not (damping > 0 and math.isfinite(damping)):
        raise ValueError(f"damping must be > 0, got {damping}")
    if not 0 < max_deg <= 90:
        raise ValueError(f"max_deg must be in (0, 90], got {max_deg}")
    config = SelectionConfig()
    library = clips.list_clips()
    excluded = set(recipe.sources.exclude_clips)
    hinges = clips.hinge_names()
    bound, eps = math.radians(max_deg), math.radians(FD_DEG)
    posture: dict[str, dict[str, float]] = {}
    report: dict[str, Any] = {}
    for act in recipe.sources.activities:
        recorded = [s for s in real if s.activity == act]
        names = [c for c in library.get(act, []) if c not in excluded]
        if not recorded or not names:
            if progress:
                progress(1)
            continue
        poses = _ClipPoses(names, recipe, config)
        d = np.zeros(len(hinges))
        before = poses(d)
        as_recorded, mirrored = mean_pose(recorded, config=config), mean_pose(recorded, mirror=True, config=config)
        use_mirror = np.linalg.norm(before - mirrored) < np.linalg.norm(before - as_recorded)
        target = mirrored if use_mirror else as_recorded
        for _ in range(iterations):
            P = poses(d)
            r = (P - target).ravel()
            J = np.empty((r.size, d.size))
            for k in range(d.size):
                e = np.zeros(d.size)
                e[k] = eps
                J[:, k] = (poses(d + e) - P).ravel() / eps
            step = np.linalg.solve(J.T @ J + damping * np.eye(d.size), -(J.T @ r))
            d = np.clip(d + step, -bound, bound)
        after = poses(d)
        deg = np.degrees(d)
        posture[act] = {h: round(float(v), 1) for h, v in zip(hinges, deg) if abs(v) >= min_deg}
        report[act] = {"clips": names, "target": "mirrored" if use_mirror else "as recorded",
                       "gap_before": float(np.linalg.norm(before - target, axis=1).mean()),
                       "gap_after": float(np.linalg.norm(after - target, axis=1).mean()),
                       "max_offset_deg": float(np.abs(deg).max())}
        if progress:
            progress(1)
    return {"posture": {a: v for a, v in posture.items() if v}, "activities": report}


def posture_toml(posture: dict[str, dict[str, float]]) -> str:
    """The ``[posture."<activity>"]`` tables of ``posture`` as TOML text."""
    out = []
    for act in sorted(posture):
        out.append(f'[posture."{act}"]')
        out += [f"{h} = {v:.1f}" for h, v in sorted(posture[act].items())]
        out.append("")
    return "\n".join(out)
