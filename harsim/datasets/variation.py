"""Perturbations drawn from a recipe: `draw` (one clip's `harsim.motion.perturb.Perturbation`) and
`draw_shape` (a person's body).

`draw` turns the recipe's ``[perturb]``, ``[subjects]`` and ``[camera]``
sections and a ``numpy.random.Generator`` into a frozen `Perturbation`
holding every drawn value; `harsim.motion.perturb.apply` applies it to a motion.

Randomness
----------
`draw` takes one 63-bit integer from ``rng`` (``Perturbation.seed``) and
derives an independent stream per group (body, speed, warp, amplitude,
style, mirror, phase, placement, camera, push) from it, so the same ``rng``
state gives the same Perturbation, and fixing one range in the recipe does
not change what is drawn for the others. Every range is drawn even when
``lo == hi`` (the value is then ``lo`` exactly).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from harsim.world.body import FACTORS, BodyShape
from harsim.motion.perturb import (PUSH_DURATION_S, PUSH_T_FRAC, WARP_BAND_HZ, WARP_SINES, Perturbation, PushSpec,
                                   shape_with_height)
from harsim.datasets.recipe import Camera, Perturb, Range, Subjects, parse_recipe

__all__ = ["draw", "draw_shape"]


def _stream(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(name.encode("utf-8"))])


def _sections(perturb, subjects, camera):
    """The three recipe sections as harsim.datasets.recipe dataclasses (dicts are validated by parse_recipe)."""
    given = {"perturb": (perturb, Perturb), "subjects": (subjects, Subjects), "camera": (camera, Camera)}
    raw: dict[str, Any] = {}
    out: dict[str, Any] = {}
    for name, (value, cls) in given.items():
        if value is None:
            out[name] = cls()
        elif isinstance(value, cls):
            out[name] = value
        elif isinstance(value, Mapping):
            raw[name] = {k: (v.to_list() if isinstance(v, Range) else v) for k, v in value.items()}
        else:
            raise TypeError(f"draw: {name} must be a harsim.datasets.recipe.{cls.__name__}, a dict or None, "
                            f"got {type(value).__name__}")
    if raw:
        rec = parse_recipe({"name": "variation.draw", "seed": 0, **raw}, source="variation.draw")
        for name in raw:
            out[name] = getattr(rec, name)
    return out["perturb"], out["subjects"], out["camera"]


def _u(gen: np.random.Generator, rng_value) -> float:
    lo, hi = rng_value.lo, rng_value.hi
    v = float(gen.uniform(lo, hi))
    return lo if lo == hi else min(max(v, lo), hi)


def draw_shape(subjects=None, rng: np.random.Generator | None = None, *, seed: int | None = None) -> BodyShape:
    """A body drawn from ``[subjects]``: standing height in ``height_m``, each factor in ``proportions``.

    The eight segment factors (`harsim.world.body.FACTORS`, symmetric left/right
    by construction) are drawn independently and uniformly in the
    proportions range; the overall scale is then set so that the standing
    height is the drawn height. Pass ``rng`` or ``seed`` (e.g. a job's
    ``subject_seed``, so one person keeps one body).
    """
    _, subj, _ = _sections(None, subjects, None)
    if seed is None:
        if rng is None:
            raise TypeError("draw_shape: give rng or seed")
        seed = int(rng.integers(0, 2 ** 63))
    gen = _stream(seed, "body")
    return _shape_from(gen, subj)


def _shape_from(gen: np.random.Generator, subj) -> BodyShape:
    height = _u(gen, subj.height_m)
    factors = {name: _u(gen, subj.proportions) for name in FACTORS}
    return shape_with_height(height, factors)


def draw(perturb=None, subjects=None, camera=None, rng: np.random.Generator | None = None, *,
         shape: BodyShape | None = None) -> Perturbation:
    """Draw one clip's `Perturbation`.

    Parameters
    ----------
    perturb, subjects, camera : harsim.datasets.recipe.Perturb / Subjects / Camera, dict, or None
        The recipe sections (``recipe.perturb``, ...); a dict is validated
        like the TOML table (unknown keys and bad ranges raise
        `harsim.datasets.recipe.RecipeError`); None = the recipe defaults.
    rng : numpy.random.Generator
        Exactly one integer is drawn from it.
    shape : BodyShape, optional
        Use this body instead of drawing one (e.g. `draw_shape` from the
        subject's seed, so a simulated person keeps one body for all clips).

    Returns
    -------
    Perturbation
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"draw: rng must be a numpy.random.Generator, got {type(rng).__name__}")
    pert, subj, cam = _sections(perturb, subjects, camera)
    seed = int(rng.integers(0, 2 ** 63))

    if shape is None:
        shape = _shape_from(_stream(seed, "body"), subj)
    elif not isinstance(shape, BodyShape):
        raise TypeError(f"draw: shape must be a BodyShape, got {type(shape).__name__}")

    speed = _u(_stream(seed, "speed"), pert.speed)
    g = _stream(seed, "warp")
    freqs = g.uniform(*WARP_BAND_HZ, WARP_SINES)
    phases = g.uniform(0.0, 2 * math.pi, WARP_SINES)
    amps = g.standard_normal(WARP_SINES) * pert.time_warp * math.sqrt(2.0 / WARP_SINES)
    amplitude = _u(_stream(seed, "amplitude"), pert.amplitude)
    style_seed = int(_stream(seed, "style").integers(0, 2 ** 63))
    mirrored = bool(_stream(seed, "mirror").random() < pert.mirror_probability)
    start_phase = _u(_stream(seed, "phase"), pert.start_phase)
    g = _stream(seed, "placement")
    distance, lateral, heading = _u(g, pert.distance_m), _u(g, pert.lateral_m), _u(g, pert.heading_deg)
    g = _stream(seed, "camera")
    cam_h, cam_tilt = _u(g, cam.height_m), _u(g, cam.tilt_deg)
    shift = float(g.uniform(-cam.distance_jitter_m, cam.distance_jitter_m))
    g = _stream(seed, "push")
    happens = g.random() < pert.push_probability
    spec = PushSpec(t_frac=float(g.uniform(*PUSH_T_FRAC)), direction_deg=float(g.uniform(0.0, 360.0)),
                    force_n=_u(g, pert.push_force_n), duration_s=float(g.uniform(*PUSH_DURATION_S)))
    pushes = (spec,) if happens else ()

    return Perturbation(
        height=shape.standing_height, proportions=shape.factors(), speed=speed, time_warp=pert.time_warp,
        warp_amplitudes=tuple(amps), warp_freqs_hz=tuple(freqs), warp_phases=tuple(phases),
        amplitude=amplitude, style_noise_deg=pert.style_noise_deg, style_seed=style_seed, mirror=mirrored,
        start_phase=start_phase, distance_m=distance, lateral_m=lateral, heading_deg=heading,
        camera_height_m=cam_h, camera_tilt_deg=cam_tilt, camera_shift_m=shift, pushes=pushes, seed=seed,
    )
