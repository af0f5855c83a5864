"""`Motion`: a body shape and its joint-space trajectory, what flows between replay,
perturbation, physics and the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harsim.world.body import BodyShape


@dataclass(eq=False)
class Motion:
    """A humanoid trajectory.

    Parameters
    ----------
    qpos : ndarray of shape (T, nq)
        Generalised positions of `models/humanoid.xml` (root xyz, root quaternion
        wxyz, hinge angles in radians), one row per frame.
    fps : float
        Frame rate in Hz.
    shape : BodyShape
        The body the trajectory is for.
    labels : ndarray of str of shape (T,), optional
        Per-frame activity label (defaults to ``activity`` on every frame).
    activity : str
        Label of the whole motion.
    meta : dict
        Provenance: source clip or recording, seeds, perturbations applied,
        retargeting residuals, ...
    """

    qpos: np.ndarray
    fps: float
    shape: BodyShape = field(default_factory=BodyShape)
    labels: np.ndarray | None = None
    activity: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        q = np.asarray(self.qpos, dtype=np.float64)
        if q.ndim != 2 or q.shape[0] == 0:
            raise ValueError(f"Motion.qpos must have shape (T, nq) with T >= 1, got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError(f"Motion.qpos has non-finite values at frame {int(np.argwhere(~np.isfinite(q))[0, 0])}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"Motion.fps must be positive, got {self.fps}")
        if self.labels is None:
            labels = np.full(q.shape[0], self.activity, dtype=object)
        else:
            labels = np.asarray(self.labels, dtype=object)
            if labels.shape != (q.shape[0],):
                raise ValueError(f"Motion.labels must have shape ({q.shape[0]},), got {labels.shape}")
        self.qpos = q
        self.labels = labels
        self.fps = float(self.fps)

    def __len__(self) -> int:
        return self.qpos.shape[0]

    @property
    def duration(self) -> float:
        return len(self) / self.fps
