"""Small synthetic skeleton streams for tests that must run without CAD-60.

Each activity moves one or both hands on a sinusoid with its own amplitude,
frequency and height, so the classes are separable and key poses appear at the
turning points (zero velocity), like a person waving or stirring.
"""

from __future__ import annotations

import numpy as np

from recognizer.skeleton import J, Sequence

# A standing person 2.5 m in front of the camera, facing it (OpenNI frame, metres).
# As in CAD-60, the person's left joints are at smaller x than the right ones.
STANDING = {
    "HEAD": (0.0, 0.65, 2.5), "NECK": (0.0, 0.45, 2.5), "TORSO": (0.0, 0.20, 2.5),
    "L_SHOULDER": (-0.18, 0.43, 2.5), "L_ELBOW": (-0.25, 0.18, 2.5),
    "R_SHOULDER": (0.18, 0.43, 2.5), "R_ELBOW": (0.25, 0.18, 2.5),
    "L_HIP": (-0.10, -0.05, 2.5), "L_KNEE": (-0.11, -0.45, 2.5),
    "R_HIP": (0.10, -0.05, 2.5), "R_KNEE": (0.11, -0.45, 2.5),
    "L_HAND": (-0.28, -0.05, 2.45), "R_HAND": (0.28, -0.05, 2.45),
    "L_FOOT": (-0.12, -0.85, 2.5), "R_FOOT": (0.12, -0.85, 2.5),
}
BASE = np.array([STANDING[name] for name in J], dtype=float)

# activity -> (hand joints, amplitude m, frequency Hz, hand height offset m)
ACTIVITIES = {
    "wave": (("R_HAND",), 0.25, 0.8, 0.75),
    "stir": (("R_HAND", "L_HAND"), 0.08, 1.2, 0.25),
    "drink": (("L_HAND",), 0.15, 0.4, 0.55),
    "still": ((), 0.0, 0.5, 0.0),
}


def make_sequence(activity: str, subject: str, seed: int, n_frames: int = 240, fps: float = 30.0,
                  noise_m: float = 0.001) -> Sequence:
    """One synthetic sequence of `activity` by `subject` (the subject sets the height)."""
    rng = np.random.default_rng(seed)
    hands, amp, freq, lift = ACTIVITIES[activity]
    scale = 1.0 + 0.025 * (sum(map(ord, subject)) % 5 - 2)  # subjects differ in size
    t = np.arange(n_frames) / fps
    pos = np.repeat(BASE[None] * [scale, scale, 1.0], n_frames, axis=0)
    phase = rng.uniform(0, 2 * np.pi)
    for name in hands:
        j = J[name]
        pos[:, j, 1] += lift
        pos[:, j, 0] += amp * np.sin(2 * np.pi * freq * t + phase)
        elbow = J[name.replace("HAND", "ELBOW")]
        pos[:, elbow, 1] += 0.5 * lift
        pos[:, elbow, 0] += 0.4 * amp * np.sin(2 * np.pi * freq * t + phase)
    pos += rng.normal(scale=noise_m, size=pos.shape)
    conf = np.ones((n_frames, len(J)))
    return Sequence(pos, conf, fps=fps, activity=activity,
                    meta={"id": f"{subject}-{activity}-{seed}", "subject": subject, "source": "synthetic"})


def make_dataset(subjects=("s1", "s2", "s3", "s4"), activities=tuple(ACTIVITIES), per_activity: int = 1,
                 n_frames: int = 240) -> list[Sequence]:
    out = []
    for si, subject in enumerate(subjects):
        for ai, activity in enumerate(activities):
            for k in range(per_activity):
                out.append(make_sequence(activity, subject, seed=1000 * si + 10 * ai + k, n_frames=n_frames))
    return out


CAD60_LIKE_NAMES = {"wave": "brushing teeth", "stir": "rinsing mouth with water", "drink": "wearing contact lenses"}


def write_cad60_like(root, n_frames: int):
    """A small CAD-60-layout folder at ``root``: the three bathroom activities (CAD-60 names) of data1 and data2."""
    from recognizer.cad60 import write_dataset

    seqs = make_dataset(subjects=("data1", "data2"), activities=tuple(CAD60_LIKE_NAMES), n_frames=n_frames)
    for i, s in enumerate(seqs):
        s.activity = CAD60_LIKE_NAMES[s.activity]
        s.labels[:] = s.activity
        s.meta["id"] = f"{1000000000 + i:010d}"
    write_dataset(seqs, root)
    return root
