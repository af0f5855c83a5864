"""Shared fixtures: the real CAD-60 folder (or a clean skip) and a small synthetic sequence."""

from __future__ import annotations

import numpy as np
import pytest

from recognizer.cad60 import default_data_dir
from recognizer.skeleton import JOINTS, Sequence

# A standing person 2.5 m from the camera, facing it (metres, OpenNI frame). As
# in the CAD-60 files, the L_* joints of a person facing the camera have the
# smaller x.
_STANDING = {
    "HEAD": (0.0, 0.65, 2.5), "NECK": (0.0, 0.45, 2.5), "TORSO": (0.0, 0.20, 2.5),
    "L_SHOULDER": (-0.18, 0.43, 2.5), "L_ELBOW": (-0.25, 0.18, 2.5),
    "R_SHOULDER": (0.18, 0.43, 2.5), "R_ELBOW": (0.30, 0.60, 2.5),
    "L_HIP": (-0.10, -0.05, 2.5), "L_KNEE": (-0.11, -0.45, 2.5),
    "R_HIP": (0.10, -0.05, 2.5), "R_KNEE": (0.11, -0.45, 2.5),
    "L_HAND": (-0.28, -0.05, 2.45), "R_HAND": (0.30, 0.85, 2.5),
    "L_FOOT": (-0.12, -0.85, 2.5), "R_FOOT": (0.12, -0.85, 2.5),
}


@pytest.fixture(autouse=True)
def _no_default_stream_training(monkeypatch):
    """The default stream recognizer simulates 640 scenarios and trains for minutes on a fresh
    machine (CI): a test that reaches it (AssistiveRobot-v1 or stream-eval without a recognizer)
    fails at once, naming the fix, instead of making the suite take twice as long."""
    import harsim.envs.stream_model as sm

    def refuse(*args, **kwargs):
        raise AssertionError("a test reached harsim.envs.stream_model.default_stream_model (minutes on a fresh "
                             "machine): pass a small recognizer (model=... / --recognizer ...)")

    monkeypatch.setattr(sm, "default_stream_model", refuse)


@pytest.fixture(scope="session")
def cad60_dir():
    """The CAD-60 folder (data1..data4), or skip the test."""
    path = default_data_dir()
    if path is None:
        pytest.skip("CAD-60 data not found: set CAD60_DIR or put it at ../shared/data/cad60")
    return path


@pytest.fixture
def synthetic_sequence() -> Sequence:
    """90 frames (3 s) of a standing person waving the right hand at 1 Hz; all joints tracked."""
    T, fps = 90, 30.0
    t = np.arange(T) / fps
    pos = np.tile(np.array([_STANDING[j] for j in JOINTS]), (T, 1, 1))
    elbow = pos[:, JOINTS.index("R_ELBOW")]
    swing = 0.6 * np.sin(2 * np.pi * 1.0 * t)  # forearm angle from vertical, radians
    pos[:, JOINTS.index("R_HAND"), 0] = elbow[:, 0] + 0.25 * np.sin(swing)
    pos[:, JOINTS.index("R_HAND"), 1] = elbow[:, 1] + 0.25 * np.cos(swing)
    return Sequence(positions=pos, confidence=np.ones((T, len(JOINTS))), fps=fps,
                    activity="waving",
                    meta={"id": "synthetic-wave", "subject": "synthetic", "source": "synthetic"})
