"""Read NTU RGB+D / NTU RGB+D 120 ``.skeleton`` files (Kinect v2, 25 joints) as 15-joint sequences.

A ``.skeleton`` file is text, whitespace separated (the dataset authors'
``read_skeleton_file.m``)::

    n_frames
    per frame:  n_bodies
      per body: bodyID clippedEdges handLeftConfidence handLeftState
                handRightConfidence handRightState isRestricted leanX leanY trackingState
                n_joints (25)
        per joint: x y z depthX depthY colorX colorY qW qX qY qZ trackingState

x, y, z are metres in the Kinect v2 camera frame, which points the same way as
the OpenNI frame of `recognizer.skeleton.Sequence` (x to the camera's right as
it looks at the person, so a person facing it has the left shoulder at
smaller x; y up; z away from the camera); checked on CAD-60 and on NTU's
``S001C001P001R001A001``, where the left shoulder lies 0.26 m and 0.21 m to
smaller x than the right one. A joint's trackingState (0 not tracked, 1
inferred, 2 tracked) becomes confidence 0, 0.5, 1, the convention of
`Sequence` (OpenNI).

**Joint map** (`OPENNI_FROM_NTU`, Kinect v2 joint names, 1-based numbers as
in the dataset's documentation)::

    HEAD        Head (4)
    NECK        mean of ShoulderLeft (5) and ShoulderRight (9)
    TORSO       SpineMid (2)
    L_SHOULDER  ShoulderLeft (5)      R_SHOULDER  ShoulderRight (9)
    L_ELBOW     ElbowLeft (6)         R_ELBOW     ElbowRight (10)
    L_HAND      HandLeft (8)          R_HAND      HandRight (12)
    L_HIP       HipLeft (13)          R_HIP       HipRight (17)
    L_KNEE      KneeLeft (14)         R_KNEE      KneeRight (18)
    L_FOOT      FootLeft (16)         R_FOOT      FootRight (20)

NiTE's NECK (CAD-60) is the midpoint of the shoulders (within 0.1 mm on
every CAD-60 frame), where Kinect v2's Neck sits 11 cm higher, hence the
mean, whose confidence is the smaller of the two. The other choices follow
bone lengths measured on CAD-60 subject 1 against NTU's sample: knee-foot
0.352 m vs FootLeft 0.351 m (AnkleLeft 0.327 m), elbow-hand 0.260 m vs
HandLeft 0.273 m (WristLeft 0.233 m), neck-torso 0.199 m vs SpineShoulder-
SpineMid 0.202 m. The thumbs, hand tips, wrists, ankles, SpineBase,
SpineShoulder and Neck are not used.

**Bodies.** A file may hold several bodies (tracking ids); `read_skeleton_file`
keeps them all. `body_sequence` makes a `Sequence` of one: by default the
*main* body, the one present on most frames, ties broken by the larger motion
(summed per-axis standard deviation of its joints, as MMAction2 ranks
bodies). Frames where the chosen body is missing inside its span repeat its
last pose with confidence 0; frames before its first and after its last
appearance are cut (``meta["frame_numbers"]`` keeps the original 1-based
frame numbers).

**File names** ``SsssCcccPpppRrrrAaaa``: setup, camera, performer (subject),
replication, action (`parse_name`). `NTU_ACTIONS` holds the 120 action names
of the dataset's README (NTU RGB+D is A001-A060). The standard splits
(`split_of`): cross-subject (``xsub``: the training performers of the NTU RGB+D
paper, `XSUB_TRAIN_SUBJECTS_60`, and of NTU RGB+D 120, `XSUB_TRAIN_SUBJECTS_120`),
cross-view (``xview``: cameras 2 and 3 train) and cross-setup (``xset``: even
setups train).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .skeleton import J, N_JOINTS, Sequence

__all__ = ["NTU_JOINTS", "NTU_ACTIONS", "OPENNI_FROM_NTU", "XSUB_TRAIN_SUBJECTS_60", "XSUB_TRAIN_SUBJECTS_120",
           "XVIEW_TRAIN_CAMERAS", "SPLITS", "NtuFormatError", "NtuBody", "NtuSkeleton", "parse_name", "split_of",
           "read_skeleton_file", "body_sequence", "read_sequence", "read_folder", "FPS"]

#: Kinect v2 sampling rate of NTU RGB+D.
FPS = 30.0

#: The 25 Kinect v2 joints in file order (0-based here; the dataset numbers them 1-25).
NTU_JOINTS: tuple[str, ...] = (
    "SpineBase", "SpineMid", "Neck", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight", "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight", "SpineShoulder", "HandTipLeft", "ThumbLeft",
    "HandTipRight", "ThumbRight",
)
_NJ = len(NTU_JOINTS)
_K = {name: i for i, name in enumerate(NTU_JOINTS)}

#: OpenNI joint -> the Kinect v2 joints it is the mean of (module docstring).
OPENNI_FROM_NTU: dict[str, tuple[str, ...]] = {
    "HEAD": ("Head",), "NECK": ("ShoulderLeft", "ShoulderRight"), "TORSO": ("SpineMid",),
    "L_SHOULDER": ("ShoulderLeft",), "L_ELBOW": ("ElbowLeft",), "R_SHOULDER": ("ShoulderRight",),
    "R_ELBOW": ("ElbowRight",), "L_HIP": ("HipLeft",), "L_KNEE": ("KneeLeft",), "R_HIP": ("HipRight",),
    "R_KNEE": ("KneeRight",), "L_HAND": ("HandLeft",), "R_HAND": ("HandRight",), "L_FOOT": ("FootLeft",),
    "R_FOOT": ("FootRight",),
}
assert set(OPENNI_FROM_NTU) == set(J)

#: Action names A001-A120, as the dataset's README lists them (apostrophes as ASCII).
NTU_ACTIONS: tuple[str, ...] = (
    'drink water', 'eat meal/snack', 'brushing teeth', 'brushing hair', 'drop', 'pickup', 'throw',
    'sitting down', 'standing up (from sitting position)', 'clapping', 'reading', 'writing', 'tear up paper',
    'wear jacket', 'take off jacket', 'wear a shoe', 'take off a shoe', 'wear on glasses', 'take off glasses',
    'put on a hat/cap', 'take off a hat/cap', 'cheer up', 'hand waving', 'kicking something',
    'reach into pocket', 'hopping (one foot jumping)', 'jump up', 'make a phone call/answer phone',
    'playing with phone/tablet', 'typing on a keyboard', 'pointing to something with finger',
    'taking a selfie', 'check time (from watch)', 'rub two hands together', 'nod head/bow', 'shake head',
    'wipe face', 'salute', 'put the palms together', 'cross hands in front (say stop)', 'sneeze/cough',
    'staggering', 'falling', 'touch head (headache)', 'touch chest (stomachache/heart pain)',
    'touch back (backache)', 'touch neck (neckache)', 'nausea or vomiting condition',
    'use a fan (with hand or paper)/feeling warm', 'punching/slapping other person', 'kicking other person',
    'pushing other person', 'pat on back of other person', 'point finger at the other person',
    'hugging other person', 'giving something to other person', "touch other person's pocket", 'handshaking',
    'walking towards each other', 'walking apart from each other', 'put on headphone', 'take off headphone',
    'shoot at the basket', 'bounce ball', 'tennis bat swing', 'juggling table tennis balls', 'hush (quite)',
    'flick hair', 'thumb up', 'thumb down', 'make ok sign', 'make victory sign', 'staple book',
    'counting money', 'cutting nails', 'cutting paper (using scissors)', 'snapping fingers', 'open bottle',
    'sniff (smell)', 'squat down', 'toss a coin', 'fold paper', 'ball up paper', 'play magic cube',
    'apply cream on face', 'apply cream on hand back', 'put on bag', 'take off bag',
    'put something into a bag', 'take something out of a bag', 'open a box', 'move heavy objects',
    'shake fist', 'throw up cap/hat', 'hands up (both hands)', 'cross arms', 'arm circles', 'arm swings',
    'running on the spot', 'butt kicks (kick backward)', 'cross toe touch', 'side kick', 'yawn',
    'stretch oneself', 'blow nose', 'hit other person with something', 'wield knife towards other person',
    'knock over other person (hit with body)', "grab other person's stuff",
    'shoot at other person with a gun', 'step on foot', 'high-five', 'cheers and drink',
    'carry something with other person', 'take a photo of other person', 'follow other person',
    "whisper in other person's ear", 'exchange things with other person', 'support somebody with hand',
    'finger-guessing game (playing rock-paper-scissors)',
)
assert len(NTU_ACTIONS) == 120 and len(set(NTU_ACTIONS)) == 120

#: Cross-subject training performers of NTU RGB+D (Shahroudy et al., CVPR 2016).
XSUB_TRAIN_SUBJECTS_60: frozenset[int] = frozenset(
    (1, 2, 4, 5, 8, 9, 13, 14, 15, 16, 17, 18, 19, 25, 27, 28, 31, 34, 35, 38))
#: Cross-subject training performers of NTU RGB+D 120 (Liu et al., TPAMI 2019).
XSUB_TRAIN_SUBJECTS_120: frozenset[int] = XSUB_TRAIN_SUBJECTS_60 | frozenset(
    (45, 46, 47, 49, 50, 52, 53, 54, 55, 56, 57, 58, 59, 70, 74, 78, 80, 81, 82, 83, 84, 85, 86, 89, 91, 92,
     93, 94, 95, 97, 98, 100, 103))
#: Cross-view training cameras of NTU RGB+D.
XVIEW_TRAIN_CAMERAS: frozenset[int] = frozenset((2, 3))
#: `split_of`'s benchmarks.
SPLITS = ("xsub60", "xsub120", "xview", "xset")

_NAME_RE = re.compile(r"S(\d{3})C(\d{3})P(\d{3})R(\d{3})A(\d{3})")
#: Most frames / bodies / joints a file may declare (NTU's longest clips hold ~300 frames).
MAX_FRAMES = 100_000
MAX_BODIES = 16


class NtuFormatError(ValueError):
    """A ``.skeleton`` file that is not in the NTU format (message: file, line, what)."""

    def __init__(self, path, line: int | None, message: str):
        where = f"{path}" + (f", line {line}" if line is not None else "")
        super().__init__(f"{where}: {message}")


@dataclass
class NtuBody:
    """One tracked body of a file: its frames (0-based indices into the file's frames) and joints."""

    body_id: str
    frames: np.ndarray            # (n,) int64, increasing
    xyz: np.ndarray               # (n, 25, 3) float64, metres
    state: np.ndarray             # (n, 25) int8: 0 not tracked, 1 inferred, 2 tracked

    @property
    def motion(self) -> float:
        """Summed per-axis standard deviation of the joints over the body's frames."""
        return float(sum(self.xyz[..., k].std() for k in range(3))) if len(self.frames) else 0.0


@dataclass
class NtuSkeleton:
    """A whole ``.skeleton`` file: its frame count and every body in it (first appearance order)."""

    path: Path
    n_frames: int
    bodies: list[NtuBody] = field(default_factory=list)

    def main_body(self) -> NtuBody:
        """The body present on most frames (ties: the larger `NtuBody.motion`, then the first seen)."""
        if not self.bodies:
            raise NtuFormatError(self.path, None, "no body is tracked in any frame (one of NTU's samples "
                                                  "with missing skeletons?)")
        return max(self.bodies, key=lambda b: (len(b.frames), b.motion, -self.bodies.index(b)))


def parse_name(name: str | os.PathLike) -> dict[str, int]:
    """``setup, camera, subject, replication, action`` (ints) from a name like ``S001C002P003R002A013``."""
    stem = Path(name).name
    m = _NAME_RE.search(stem)
    if m is None:
        raise ValueError(f"{stem}: not an NTU RGB+D file name (SsssCcccPpppRrrrAaaa.skeleton)")
    setup, camera, subject, replication, action = (int(g) for g in m.groups())
    if not 1 <= action <= len(NTU_ACTIONS):
        raise ValueError(f"{stem}: action A{action:03d} is not one of NTU's A001-A{len(NTU_ACTIONS):03d}")
    return {"setup": setup, "camera": camera, "subject": subject, "replication": replication, "action": action}


def split_of(name: str | os.PathLike, benchmark: str = "xsub60") -> str:
    """``"train"`` or ``"test"`` for a file under one of the standard benchmarks (`SPLITS`)."""
    info = parse_name(name)
    if benchmark == "xsub60":
        return "train" if info["subject"] in XSUB_TRAIN_SUBJECTS_60 else "test"
    if benchmark == "xsub120":
        return "train" if info["subject"] in XSUB_TRAIN_SUBJECTS_120 else "test"
    if benchmark == "xview":
        return "train" if info["camera"] in XVIEW_TRAIN_CAMERAS else "test"
    if benchmark == "xset":
        return "train" if info["setup"] % 2 == 0 else "test"
    raise ValueError(f"benchmark must be one of {SPLITS}, got {benchmark!r}")


class _Tokens:
    """Whitespace tokens of a text with their line numbers, for messages."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.lines = text.split("\n")
        self.row = 0
        self.fields: list[str] = []

    def line(self, n: int, what: str) -> list[str]:
        while self.row < len(self.lines) and not self.lines[self.row].strip():
            self.row += 1
        if self.row >= len(self.lines):
            raise NtuFormatError(self.path, None, f"ends early: expected {what}")
        fields = self.lines[self.row].split()
        self.row += 1
        if len(fields) != n:
            raise NtuFormatError(self.path, self.row, f"expected {what} ({n} value{'s' * (n != 1)}), "
                                                      f"got {len(fields)}")
        return fields

    def count(self, what: str, hi: int) -> int:
        (v,) = self.line(1, what)
        try:
            n = int(v)
        except ValueError:
            raise NtuFormatError(self.path, self.row, f"{what} must be an integer, got {v!r}") from None
        if not 0 <= n <= hi:
            raise NtuFormatError(self.path, self.row, f"{what} must lie in [0, {hi}], got {n}")
        return n


def read_skeleton_file(path: str | os.PathLike) -> NtuSkeleton:
    """Every body of an NTU ``.skeleton`` file, validated (errors name the file and line).

    Refused: missing or extra values on a line, non-numeric or non-finite
    numbers, a joint count other than 25, a trackingState outside 0-2, a body
    id twice in one frame, text after the last frame.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("ascii")
    except UnicodeDecodeError as e:
        raise NtuFormatError(path, None, f"not a text .skeleton file (byte {e.start} is not ASCII)") from None
    tok = _Tokens(path, text)
    n_frames = tok.count("the frame count", MAX_FRAMES)
    rows: dict[str, tuple[list[int], list[np.ndarray]]] = {}
    for t in range(n_frames):
        n_bodies = tok.count(f"the body count of frame {t + 1}", MAX_BODIES)
        seen = set()
        for _ in range(n_bodies):
            info = tok.line(10, f"the body line of frame {t + 1}")
            body_id = info[0]
            if body_id in seen:
                raise NtuFormatError(path, tok.row, f"body {body_id} appears twice in frame {t + 1}")
            seen.add(body_id)
            n_joints = tok.count(f"the joint count of frame {t + 1}", 10_000)
            if n_joints != _NJ:
                raise NtuFormatError(path, tok.row, f"a Kinect v2 body has {_NJ} joints, got {n_joints}")
            start = tok.row
            block = [tok.line(12, f"joint {j + 1} of frame {t + 1}") for j in range(_NJ)]
            try:
                values = np.array(block, dtype=np.float64)
            except ValueError:
                bad = next(i for i, r in enumerate(block) if not all(_is_float(v) for v in r))
                raise NtuFormatError(path, start + bad + 1, "a joint value is not a number") from None
            if not np.isfinite(values).all():
                bad = int(np.argmax(~np.isfinite(values).all(axis=1)))
                raise NtuFormatError(path, start + bad + 1, "a joint value is not finite")
            state = values[:, 11]
            if not np.isin(state, (0, 1, 2)).all():
                bad = int(np.argmax(~np.isin(state, (0, 1, 2))))
                raise NtuFormatError(path, start + bad + 1, f"trackingState must be 0, 1 or 2, got {state[bad]:g}")
            frames, joints = rows.setdefault(body_id, ([], []))
            frames.append(t)
            joints.append(values)
    rest = "\n".join(tok.lines[tok.row:]).strip()
    if rest:
        raise NtuFormatError(path, tok.row + 1, f"text after the last of the {n_frames} frames")
    bodies = []
    for body_id, (frames, joints) in rows.items():
        arr = np.stack(joints)
        bodies.append(NtuBody(body_id, np.asarray(frames, np.int64), np.ascontiguousarray(arr[:, :, :3]),
                              arr[:, :, 11].astype(np.int8)))
    return NtuSkeleton(path, n_frames, bodies)


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


_CONFIDENCE = np.array([0.0, 0.5, 1.0])


def to_openni(xyz: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (T, 15, 3), confidence (T, 15)) of Kinect v2 joints (T, 25, 3) / states (T, 25)."""
    conf25 = _CONFIDENCE[state.astype(np.int64)]
    pos = np.empty((xyz.shape[0], N_JOINTS, 3))
    conf = np.empty((xyz.shape[0], N_JOINTS))
    for name, sources in OPENNI_FROM_NTU.items():
        idx = [_K[s] for s in sources]
        pos[:, J[name]] = xyz[:, idx].mean(axis=1)
        conf[:, J[name]] = conf25[:, idx].min(axis=1)
    return pos, conf


def body_sequence(skeleton: NtuSkeleton, body: NtuBody | None = None, *, activity: str | None = None,
                  subject: str | None = None) -> Sequence:
    """One body of a file as a 15-joint `Sequence` (the main body by default; module docstring)."""
    body = skeleton.main_body() if body is None else body
    span = np.arange(body.frames[0], body.frames[-1] + 1)
    at = np.searchsorted(body.frames, span, side="right") - 1     # last frame of the body at or before t
    present = body.frames[at] == span
    pos, conf = to_openni(body.xyz[at], body.state[at])
    conf[~present] = 0.0
    name = skeleton.path.name.split(".")[0]
    meta = {"id": name, "path": str(skeleton.path), "source": "ntu", "body_id": body.body_id,
            "bodies": len(skeleton.bodies), "frame_numbers": span + 1, "missing_frames": int((~present).sum())}
    try:
        info = parse_name(name)
    except ValueError:
        info = None
    if info is not None:
        meta.update(info)
        activity = NTU_ACTIONS[info["action"] - 1] if activity is None else activity
        subject = f"P{info['subject']:03d}" if subject is None else subject
    if subject is not None:
        meta["subject"] = subject
    return Sequence(positions=pos, confidence=conf, fps=FPS, activity=activity, meta=meta)


def read_sequence(path: str | os.PathLike) -> Sequence:
    """The main body of an NTU ``.skeleton`` file as a `Sequence` (activity and subject from its name)."""
    return body_sequence(read_skeleton_file(path))


def read_folder(folder: str | os.PathLike, *, actions=None, split: str | None = None, part: str | None = None,
                progress=None) -> tuple[list[Sequence], list[str]]:
    """Every ``*.skeleton`` file of ``folder`` (sorted) as a `Sequence`, and the files without a body.

    ``actions`` (numbers 1-120) keeps those actions only; ``split`` (one of
    `SPLITS`) with ``part`` ("train" or "test") keeps one side of a standard
    benchmark, and each sequence's ``meta["split"]`` says its side. Files in
    which no body is ever tracked (NTU lists 302 + 535 of them) are returned
    by name, never silently dropped. ``progress(done, total)`` is called per file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of NTU .skeleton files")
    if part is not None and part not in ("train", "test"):
        raise ValueError(f"part must be 'train' or 'test', got {part!r}")
    if part is not None and split is None:
        raise ValueError("part needs split (one of %s)" % (SPLITS,))
    files = sorted(folder.glob("*.skeleton"))
    if not files:
        raise FileNotFoundError(f"{folder}: holds no .skeleton file")
    keep_actions = None if actions is None else {int(a) for a in actions}
    sequences, empty = [], []
    for k, path in enumerate(files):
        info = parse_name(path.name)
        side = split_of(path.name, split) if split else None
        if (keep_actions is None or info["action"] in keep_actions) and (part is None or side == part):
            skeleton = read_skeleton_file(path)
            if not skeleton.bodies:
                empty.append(path.name)
            else:
                seq = body_sequence(skeleton)
                if side is not None:
                    seq.meta["split"] = side
                sequences.append(seq)
        if progress is not None:
            progress(k + 1, len(files))
    return sequences, empty
