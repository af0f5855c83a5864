"""`ClipJob`: one sequence of a dataset to synthesize (planned by `harsim.datasets.generate.plan_jobs`).

Its own module so that a synthesizer (`harsim.datasets.synth`, or a user's ``module:function``
named by ``--synthesizer``) can take jobs without importing the job runner that
loads it by name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from recognizer.skeleton import Sequence

from harsim.datasets.recipe import Recipe

__all__ = ["ClipJob", "Synthesizer"]


@dataclass(frozen=True)
class ClipJob:
    """One sequence to synthesize.

    Attributes
    ----------
    index : int
        Position in the job list (0-based); fixes the seed and the row order.
    sequence_id : str
        ``<activity-slug>-<subject>-c<clip>`` for built-in clips (``drinking-water-s03-c02``),
        ``cad60-<subject>-<recording id>-v<variant>`` for CAD-60 variants.
    activity : str
        The label of the sequence.
    subject : str
        ``s01`` .. ``sNN`` (simulated people) or the CAD-60 subject folder (``data1``).
    clip : int
        1-based clip number (built-in) or variant number (CAD-60).
    source : str
        ``builtin:<clip name>`` or ``cad60:<subject>/<recording id>`` (relative to
        ``recipe.sources.cad60``; see `source_path`).
    seed : int
        The job's seed (see the module docstring): ``np.random.default_rng(job.seed)``.
    subject_seed : int
        Same for every job of one subject: draw the body (height, proportions) from it.
    """

    index: int
    sequence_id: str
    activity: str
    subject: str
    clip: int
    source: str
    seed: int
    subject_seed: int

    @property
    def kind(self) -> str:
        """``"builtin"`` or ``"cad60"``."""
        return self.source.split(":", 1)[0]

    @property
    def source_name(self) -> str:
        """The part of `source` after ``kind:``."""
        return self.source.split(":", 1)[1]

    def source_path(self, recipe: Recipe) -> Path | None:
        """The CAD-60 sequence file of a ``cad60:`` job; None for built-in clips."""
        if self.kind != "cad60" or recipe.sources.cad60 is None:
            return None
        return recipe.sources.cad60 / f"{self.source_name}.txt"

    def rng(self) -> np.random.Generator:
        """A fresh generator seeded with `seed`."""
        return np.random.default_rng(self.seed)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: What a synthesizer is: ``(job, recipe) -> Sequence``.
Synthesizer = Callable[[ClipJob, Recipe], Sequence]
