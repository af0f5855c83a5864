"""Read and write the CAD-60 skeleton format (Cornell Activity Dataset).

A sequence file has one line per frame and a last line ``END``. A frame line
holds 171 numbers, each followed by a comma::

    frame, ORI(1), P(1), ..., ORI(11), P(11), P(12), ..., P(15)

``ORI(j)`` is a row-major 3x3 rotation matrix and a 0/1 confidence (10 values),
``P(j)`` is x, y, z in millimetres and a 0/1 confidence (4 values). Joints
1-11 have ORI and P, joints 12-15 (the hands and feet) only P. A subject folder
(``data1`` .. ``data4``) holds the sequences and ``activityLabel.txt`` with
one ``<id>,<activity name>,`` line per sequence.

Millimetres exist only in the files: a `Sequence` holds metres. Everything a
file holds beyond positions and confidence (frame numbers, orientations and
their confidence, whether ``END`` ends with a newline) is kept in
``Sequence.meta`` so that `write_sequence` gives back the file byte for byte.

What is refused and what is reported (docs/validation.md):

* errors (`Cad60FormatError`, naming file, line and column): anything that is
  not the format, a non-finite value, a fractional frame number, a confidence
  outside [0, 1], frame numbers that do not increase (a repeated or
  decreasing frame number: the frames are out of order or duplicated; gaps
  are fine, a tracker drops frames), a label file that is not UTF-8 text
  (binary, NUL bytes, bad UTF-8), a malformed, repeated or unknown label;
* counted warnings (`Cad60Warning`, one per subject folder, the data is still
  read): sequence files the label file does not list (skipped), and sequences
  shorter than `MIN_FRAMES` frames (1 s; kept: a short sequence gives one
  window, whose velocities cover less than a second; CAD-60's shortest
  holds 147 frames).
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .files import atomic_write as _atomic_write
from .skeleton import JOINTS, N_JOINTS, Sequence

__all__ = [
    "ACTIVITIES", "COLUMN_NAMES", "EXTRA_ACTIVITIES", "FPS", "LABEL_FILE", "LOCATIONS", "MIN_FRAMES", "N_COLUMNS",
    "SHORT_NAMES", "Cad60FormatError", "Cad60Warning", "default_data_dir", "read_dataset", "read_labels",
    "read_sequence", "write_dataset", "write_sequence", "ACTIVITY_SET_FILE", "read_activity_set",
    "write_activity_set", "with_dropped_frames", "MAX_GAP_GROWTH",
]

FPS = 30.0
LABEL_FILE = "activityLabel.txt"
MIN_FRAMES = 30  # shorter sequences are read but reported (1 s at 30 Hz; CAD-60's shortest: 147)
N_ORI_JOINTS = 11  # joints 1..11 carry an orientation; hands and feet do not
N_COLUMNS = 1 + N_ORI_JOINTS * 14 + (N_JOINTS - N_ORI_JOINTS) * 4  # 171

# The evaluation protocol of the seed (after Sung et al.): each location is its
# own classification problem. Names exactly as in activityLabel.txt.
LOCATIONS: dict[str, tuple[str, ...]] = {
    "bathroom": ("rinsing mouth with water", "brushing teeth", "wearing contact lenses"),
    "bedroom": ("talking on the phone", "drinking water", "opening pill container"),
    "kitchen": ("cooking (chopping)", "cooking (stirring)", "drinking water",
                "opening pill container"),
    "living room": ("talking on the phone", "drinking water", "talking on couch",
                    "relaxing on couch"),
    "office": ("talking on the phone", "writing on whiteboard", "drinking water",
               "working on computer"),
}

# CAD-60 activity name -> the seed's short row name in its tables.
SHORT_NAMES: dict[str, str] = {
    "rinsing mouth with water": "rinsing water",
    "brushing teeth": "brushing teeth",
    "wearing contact lenses": "wearing lens",
    "talking on the phone": "talking on phone",
    "drinking water": "drinking water",
    "opening pill container": "opening container",
    "cooking (chopping)": "chopping",
    "cooking (stirring)": "stirring",
    "talking on couch": "talking on couch",
    "relaxing on couch": "relaxing on couch",
    "writing on whiteboard": "writing on board",
    "working on computer": "working on computer",
}

# The 12 activities, in the order of `SHORT_NAMES`.
ACTIVITIES: tuple[str, ...] = tuple(SHORT_NAMES)
# In the official download but in no location of the protocol (absent from the
# copy in ../shared): accepted by the readers, with ``meta["locations"] == ()``.
EXTRA_ACTIVITIES: tuple[str, ...] = ("still", "random")
_KNOWN = frozenset(ACTIVITIES) | frozenset(EXTRA_ACTIVITIES)

_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_MAX_ID = 200  # characters of a sequence id (its file name <id>.txt must fit the file system's 255)
_SUBJECT_RE = re.compile(r"data\d+")

# --- Column layout (0-based) -------------------------------------------------
_ORI_COLS = np.array([[1 + 14 * j + k for k in range(9)] for j in range(N_ORI_JOINTS)])   # (11, 9)
_OCONF_COLS = np.array([10 + 14 * j for j in range(N_ORI_JOINTS)])                      # (11,)
_POS_COLS = np.array([[11 + 14 * j + k for k in range(3)] for j in range(N_ORI_JOINTS)]
                     + [[155 + 4 * k + c for c in range(3)] for k in range(N_JOINTS - N_ORI_JOINTS)])
_PCONF_COLS = np.array([14 + 14 * j for j in range(N_ORI_JOINTS)]
                       + [158 + 4 * k for k in range(N_JOINTS - N_ORI_JOINTS)])         # (15,)


def _column_names() -> tuple[str, ...]:
    names = ["frame number"] + [""] * (N_COLUMNS - 1)
    for j in range(N_JOINTS):
        for c, axis in enumerate("xyz"):
            names[_POS_COLS[j, c]] = f"{JOINTS[j]} {axis}"
        names[_PCONF_COLS[j]] = f"{JOINTS[j]} position confidence"
    for j in range(N_ORI_JOINTS):
        for k in range(9):
            names[_ORI_COLS[j, k]] = f"{JOINTS[j]} orientation R{k // 3 + 1}{k % 3 + 1}"
        names[_OCONF_COLS[j]] = f"{JOINTS[j]} orientation confidence"
    return tuple(names)


COLUMN_NAMES: tuple[str, ...] = _column_names()

# One frame line: frame, ORI as %.10f, confidences as pre-formatted strings
# (%s), positions as %.1f mm -- the formats of the original files.
_LINE_FORMAT = ",".join(
    "%d" if c == 0 else "%s" if c in set(_OCONF_COLS) | set(_PCONF_COLS)
    else "%.10f" if c in set(_ORI_COLS.ravel()) else "%.1f"
    for c in range(N_COLUMNS)
) + ","


class Cad60FormatError(ValueError):
    """A CAD-60 file does not follow the format; the message names the file and line."""

    def __init__(self, path: str | os.PathLike, line: int, message: str) -> None:
        self.path = str(path)
        self.line = int(line)
        super().__init__(f"{self.path}, line {self.line}: {message}")


class Cad60Warning(UserWarning):
    """Something in a CAD-60 folder was skipped (e.g. a sequence file with no label)."""


# --- Reading -----------------------------------------------------------------
def read_sequence(path: str | os.PathLike, *, activity: str | None = None,
                  subject: str | None = None, seq_id: str | None = None) -> Sequence:
    """Read one CAD-60 sequence file.

    Parameters
    ----------
    path : path-like
        The ``<id>.txt`` file.
    activity, subject : str, optional
        Stored in ``Sequence.activity`` and ``meta["subject"]``.
    seq_id : str, optional
        ``meta["id"]``; the file name without ``.txt`` when omitted.

    Returns
    -------
    Sequence
        positions (T, 15, 3) in metres, confidence (T, 15) from the position
        flags, fps 30. ``meta`` holds ``id``, ``subject``, ``source="cad60"``,
        ``path``, ``frame_numbers`` (T,) int, ``orientation`` (T, 11, 3, 3),
        ``orientation_confidence`` (T, 11) and ``end_newline`` (bool).

    Raises
    ------
    Cad60FormatError
        The file is empty, truncated (no ``END``), has text after ``END``, a
        line with the wrong number of values, a value that is not a finite
        number, a fractional frame number, a frame number that does not
        increase (repeated or decreasing) or a confidence outside [0, 1].
    """
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise Cad60FormatError(path, raw[:exc.start].count(b"\n") + 1, "not a text file") from None
    if "\r" in text:
        text = text.replace("\r\n", "\n")
    if not text.strip():
        raise Cad60FormatError(path, 1, "empty file")
    lines = text.split("\n")
    end = _find_end(path, lines)
    body = lines[:end]
    if not body:
        raise Cad60FormatError(path, 1, "no frame before END")
    for i, line in enumerate(body):
        if not (line.endswith(",") and line.count(",") == N_COLUMNS):
            n = 0 if not line.strip() else line.count(",") + (not line.endswith(","))
            if n == N_COLUMNS:
                continue  # no trailing comma: tolerated
            raise Cad60FormatError(path, i + 1, f"expected {N_COLUMNS} numbers, got {n}")
    data = _to_array(path, body)

    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise Cad60FormatError(path, r + 1, f"column {c + 1} ({COLUMN_NAMES[c]}): "
                                            f"non-finite value {body[r].split(',')[c].strip()!r}")
    frames = data[:, 0]
    frac = frames != np.round(frames)
    if frac.any():
        r = int(np.argmax(frac))
        raise Cad60FormatError(path, r + 1, f"column 1 (frame number): not an integer: {frames[r]!r}")
    steps = np.diff(frames)
    if (steps <= 0).any():
        r = int(np.argmax(steps <= 0)) + 1
        how = "repeats" if steps[r - 1] == 0 else "is smaller than"
        raise Cad60FormatError(path, r + 1, f"column 1 (frame number): {frames[r]:.0f} {how} the previous "
                                            f"line's {frames[r - 1]:.0f}; frame numbers must increase")
    for cols in (_PCONF_COLS, _OCONF_COLS):
        vals = data[:, cols]
        out = (vals < 0) | (vals > 1)
        if out.any():
            r, k = np.argwhere(out)[0]
            c = cols[k]
            raise Cad60FormatError(path, r + 1, f"column {c + 1} ({COLUMN_NAMES[c]}): "
                                                f"confidence must lie in [0, 1], got {data[r, c]:g}")

    T = data.shape[0]
    meta = {
        "id": seq_id if seq_id is not None else path.stem,
        "subject": subject,
        "source": "cad60",
        "path": str(path),
        "frame_numbers": frames.astype(np.int64),
        "orientation": data[:, _ORI_COLS].reshape(T, N_ORI_JOINTS, 3, 3),
        "orientation_confidence": data[:, _OCONF_COLS],
        "end_newline": end + 1 < len(lines),
    }
    return Sequence(positions=data[:, _POS_COLS] / 1000.0, confidence=data[:, _PCONF_COLS],
                    fps=FPS, activity=activity, meta=meta)


def _find_end(path: Path, lines: list[str]) -> int:
    """Index of the END line; only blank lines may follow it."""
    try:
        end = lines.index("END")
    except ValueError:
        stripped = [i for i, line in enumerate(lines) if line.strip() == "END"]
        if not stripped:
            n_lines = len(lines) - (lines[-1] == "")
            raise Cad60FormatError(path, n_lines + 1, "file ends without END (truncated?)") from None
        end = stripped[0]
    for i in range(end + 1, len(lines)):
        if lines[i].strip():
            raise Cad60FormatError(path, i + 1, f"text after END: {lines[i][:40]!r}")
    return end


def _to_array(path: Path, body: list[str]) -> np.ndarray:
    """(T, 171) floats from validated frame lines; the bad value is located only on failure."""
    try:
        return np.loadtxt(body, delimiter=",", usecols=range(N_COLUMNS), comments=None,
                          dtype=np.float64, ndmin=2)
    except ValueError as exc:
        for i, line in enumerate(body):
            for c, field in enumerate(line.split(",")[:N_COLUMNS]):
                if not _is_number(field):
                    raise Cad60FormatError(path, i + 1, f"column {c + 1} ({COLUMN_NAMES[c]}): "
                                                        f"not a number: {field.strip()!r}") from None
        raise Cad60FormatError(path, 1, f"cannot parse the numbers: {exc}") from None


def _is_number(field: str) -> bool:
    # float() also takes "1_0" and non-ASCII digits, which np.loadtxt rejects.
    if not field.isascii() or "_" in field:
        return False
    try:
        float(field)
    except ValueError:
        return False
    return True


#: A dataset's own activity set, one name per line at the root of a CAD-60-layout folder
#: (``#`` starts a comment): strict reading checks labels against it instead of CAD-60's names.
ACTIVITY_SET_FILE = "activities.txt"
_MAX_ACTIVITIES = 10_000


def read_activity_set(root: str | os.PathLike) -> tuple[str, ...] | None:
    """The activity names ``root/activities.txt`` declares, in file order (None: no such file).

    Raises `Cad60FormatError` (file and line) for text that is not UTF-8, a name with a comma, a
    repeated name, an empty file or more than 10,000 names.
    """
    path = Path(root) / ACTIVITY_SET_FILE
    if not path.is_file():
        return None
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise Cad60FormatError(path, raw[:exc.start].count(b"\n") + 1, "not UTF-8 text") from None
    names: list[str] = []
    for n, line in enumerate(text.split("\n"), start=1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        if "," in name or "\0" in name:
            raise Cad60FormatError(path, n, f"an activity name may not hold a comma or a NUL byte: {name!r}")
        if name in names:
            raise Cad60FormatError(path, n, f"activity {name!r} is declared twice")
        names.append(name)
        if len(names) > _MAX_ACTIVITIES:
            raise Cad60FormatError(path, n, f"more than {_MAX_ACTIVITIES:,} activities")
    if not names:
        raise Cad60FormatError(path, 1, "declares no activity")
    return tuple(names)


def write_activity_set(root: str | os.PathLike, names: Iterable[str]) -> Path:
    """Write ``root/activities.txt`` (atomically): the dataset declares its own activity set."""
    names = list(dict.fromkeys(str(n) for n in names))
    for n in names:
        if not n.strip() or "," in n or "\n" in n or "#" in n:
            raise ValueError(f"activity name {n!r}: must be non-empty, without commas, '#' or line breaks")
    path = Path(root) / ACTIVITY_SET_FILE
    text = "# the activities of this dataset (recognizer.cad60.read_activity_set), one per line\n"
    _atomic_write(path, (text + "".join(f"{n}\n" for n in names)).encode("utf-8"))
    return path


def read_labels(folder: str | os.PathLike, *, strict: bool = True,
                known: Iterable[str] | None = None) -> dict[str, str]:
    """Read a subject folder's ``activityLabel.txt``.

    Parameters
    ----------
    folder : path-like
        The subject folder (or the label file itself).
    strict : bool, default=True
        Only CAD-60's activity names (plus ``still`` and ``random``) are valid,
        or the names of ``known``. ``False`` accepts any name (UTF-8 text
        without commas), for your own recordings in the CAD-60 layout.
    known : iterable of str, optional
        The activity set the dataset declares (`read_activity_set`), checked
        instead of CAD-60's names when ``strict``.

    Returns
    -------
    dict of str to str
        Sequence id -> CAD-60 activity name, in file order.

    Raises
    ------
    Cad60FormatError
        The file is not UTF-8 text (binary, a NUL byte, bad UTF-8), a line is
        not ``<id>,<activity name>[,]``, repeats an id, names an unknown
        activity or a sequence file that does not exist.
    FileNotFoundError
        There is no label file.
    """
    folder = Path(folder)
    label_path = folder if folder.is_file() else folder / LABEL_FILE
    folder = label_path.parent
    if not label_path.is_file():
        raise FileNotFoundError(f"{folder}: no {LABEL_FILE}")
    labels: dict[str, str] = {}
    valid = set(known) if known is not None else _KNOWN
    raw = label_path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line_no = raw[:exc.start].count(b"\n") + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise Cad60FormatError(label_path, line_no, f"column {col}: not UTF-8 text (byte "
                                                    f"0x{raw[exc.start]:02x}); is this a label file?") from None
    if "\0" in text:
        i = text.index("\0")
        raise Cad60FormatError(label_path, text.count("\n", 0, i) + 1, "a NUL byte: a binary file, not a label file")
    for n, line in enumerate(text.split("\n"), start=1):
        line = line.strip()
        if not line:
            continue
        parts = [p.strip() for p in (line[:-1] if line.endswith(",") else line).split(",")]
        if len(parts) != 2 or not _ID_RE.fullmatch(parts[0]) or not parts[1]:
            raise Cad60FormatError(label_path, n, f"expected '<id>,<activity name>,', got {line!r}")
        seq_id, activity = parts
        if seq_id in labels:
            raise Cad60FormatError(label_path, n, f"sequence {seq_id} is labelled twice")
        if strict and activity not in valid:
            where = f"declared in {ACTIVITY_SET_FILE}" if known is not None else "CAD-60's"
            raise Cad60FormatError(label_path, n, f"unknown activity {activity!r}; known ({where}): "
                                                  f"{sorted(valid)}")
        if len(seq_id) > _MAX_ID:
            raise Cad60FormatError(label_path, n, f"sequence id of {len(seq_id)} characters (at most {_MAX_ID}): "
                                                  f"{seq_id[:20]!r}...")
        try:
            exists = (folder / f"{seq_id}.txt").is_file()
        except OSError as exc:  # e.g. a name the file system refuses
            raise Cad60FormatError(label_path, n, f"cannot look for {seq_id}.txt: {exc.strerror or exc}") from None
        if not exists:
            raise Cad60FormatError(label_path, n, f"labels {seq_id}.txt, which does not exist "
                                                  f"in {folder}")
        labels[seq_id] = activity
    return labels


def read_dataset(root: str | os.PathLike, *, subjects: Iterable[str | int] | None = None,
                 progress: bool = False, strict: bool = True) -> list[Sequence]:
    """Read every labelled sequence of a CAD-60 folder.

    Parameters
    ----------
    root : path-like
        Folder holding the subject folders (``data1`` .. ``data4``, or any
        folder with an ``activityLabel.txt``).
    subjects : iterable of str or int, optional
        Subjects to read, by folder name or number (``2`` is ``"data2"``).
    progress : bool, default=False
        Print one line per subject to stderr.
    strict : bool, default=True
        Only CAD-60 activity names are valid (see `read_labels`), or, when
        ``root`` holds an ``activities.txt`` (`read_activity_set`), the names
        it declares.

    Returns
    -------
    list of Sequence
        Sorted by (subject, id); ``activity`` and ``meta["subject"]`` set and
        ``meta["locations"]`` the locations whose protocol includes the activity.

    Warns
    -----
    Cad60Warning
        Once per subject folder, counted: the sequence files its label file
        does not list (skipped), and the sequences shorter than `MIN_FRAMES`
        frames (kept).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"CAD-60 folder not found: {root}")
    folders = sorted((d for d in root.iterdir()
                      if d.is_dir() and (_SUBJECT_RE.fullmatch(d.name) or (d / LABEL_FILE).is_file())),
                     key=lambda d: natural_key(d.name))
    if not folders:
        raise FileNotFoundError(f"{root}: no subject folder (data1, data2, ... holding {LABEL_FILE})")
    if subjects is not None:
        wanted = [f"data{s}" if isinstance(s, int) else str(s) for s in subjects]
        names = [d.name for d in folders]
        missing = [s for s in wanted if s not in names]
        if missing:
            raise ValueError(f"{root}: no subject folder {missing}; found {names}")
        folders = [d for d in folders if d.name in wanted]

    declared = read_activity_set(root) if strict else None
    sequences = []
    for folder in folders:
        labels = read_labels(folder, strict=strict, known=declared)
        unlisted = [f.name for f in sorted(folder.glob("*.txt")) if f.name != LABEL_FILE and f.stem not in labels]
        if unlisted:
            warnings.warn(f"{folder}: {len(unlisted)} sequence file{'s' * (len(unlisted) > 1)} not listed in "
                          f"{LABEL_FILE}, skipped: {_few(unlisted)}", Cad60Warning, stacklevel=2)
        n_frames = 0
        short = []
        for seq_id in sorted(labels):
            seq = read_sequence(folder / f"{seq_id}.txt", activity=labels[seq_id],
                                subject=folder.name, seq_id=seq_id)
            seq.meta["locations"] = _locations_of(labels[seq_id])
            sequences.append(seq)
            n_frames += seq.n_frames
            if seq.n_frames < MIN_FRAMES:
                short.append(f"{seq_id}.txt ({seq.n_frames} frame{'s' * (seq.n_frames > 1)})")
        if short:
            warnings.warn(f"{folder}: {len(short)} sequence{'s' * (len(short) > 1)} shorter than {MIN_FRAMES} "
                          f"frames ({MIN_FRAMES / FPS:g} s), kept: {_few(short)}", Cad60Warning, stacklevel=2)
        if progress:
            print(f"{folder}: {len(labels)} sequences, {n_frames} frames", file=sys.stderr)
    sequences.sort(key=lambda s: (natural_key(s.meta["subject"]), s.meta["id"]))
    return sequences


def _few(names: list[str], n: int = 5) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names) - n} more)" if len(names) > n else "")


def _locations_of(activity: str) -> tuple[str, ...]:
    return tuple(loc for loc, acts in LOCATIONS.items() if activity in acts)


def natural_key(name: str) -> tuple:
    # "data2" before "data10"
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


# --- Writing -----------------------------------------------------------------
def write_sequence(seq: Sequence, path: str | os.PathLike) -> Path:
    """Write a sequence in the CAD-60 format, atomically.

    Positions are written in mm with 1 decimal, orientations with 10 decimals,
    frame numbers as integers and confidences in their shortest exact form
    (``1``, ``0``, ``0.5``: like ``%g`` for these, so a simulator's 0.5 =
    inferred survives, though CAD-60's own files only hold 0/1). Without
    ``meta["orientation"]`` the orientations are identity matrices with the
    position confidence; without ``meta["frame_numbers"]`` frames are 1..T.
    ``END`` is followed by a newline only if ``meta["end_newline"]`` (58 of
    the 60 real files have none). A file read by `read_sequence` is written
    back byte for byte.

    Parameters
    ----------
    seq : Sequence
    path : path-like
        Destination; its folder is created if needed.

    Returns
    -------
    pathlib.Path
        The path written.
    """
    path = Path(path)
    T = seq.n_frames
    meta = seq.meta
    frames = _meta_array(meta, "frame_numbers", (T,), np.arange(1, T + 1))
    if (frames != np.round(frames)).any():
        raise ValueError("meta['frame_numbers'] must be integers")
    if (np.diff(frames) <= 0).any():
        raise ValueError("meta['frame_numbers'] must increase (read_sequence refuses repeated or "
                         "decreasing frame numbers)")
    ori = _meta_array(meta, "orientation", (T, N_ORI_JOINTS, 3, 3),
                      np.broadcast_to(np.eye(3), (T, N_ORI_JOINTS, 3, 3)))
    oconf = _meta_array(meta, "orientation_confidence", (T, N_ORI_JOINTS),
                        seq.confidence[:, :N_ORI_JOINTS])
    if not np.isfinite(ori).all():
        raise ValueError("meta['orientation'] must be finite")
    if not ((oconf >= 0) & (oconf <= 1)).all():
        raise ValueError("meta['orientation_confidence'] must lie in [0, 1]")

    table = np.empty((T, N_COLUMNS), dtype=object)
    table[:, 0] = frames.astype(np.int64)
    table[:, _ORI_COLS] = ori.reshape(T, N_ORI_JOINTS, 9)
    table[:, _OCONF_COLS] = _confidence_strings(oconf)
    table[:, _POS_COLS] = seq.positions * 1000.0
    table[:, _PCONF_COLS] = _confidence_strings(seq.confidence)
    lines = [_LINE_FORMAT % tuple(row) for row in table.tolist()]
    lines.append("END\n" if meta.get("end_newline", False) else "END")
    _atomic_write(path, "\n".join(lines).encode("ascii"))
    return path


def _meta_array(meta: dict, key: str, shape: tuple, default: np.ndarray) -> np.ndarray:
    value = meta.get(key)
    if value is None:
        return np.asarray(default, dtype=np.float64)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"meta[{key!r}] must have shape {shape} to match the sequence, "
                         f"got {arr.shape}; slice it with the positions or drop it")
    return arr


def _confidence_strings(conf: np.ndarray) -> np.ndarray:
    """Shortest exact text of each confidence (1, 0, 0.5, ...), formatted once per distinct value."""
    values, inverse = np.unique(conf, return_inverse=True)
    text = np.array([str(int(v)) if v == int(v) else repr(float(v)) for v in values], dtype=object)
    return text[inverse].reshape(conf.shape)


def write_dataset(sequences: Iterable[Sequence], root: str | os.PathLike, *,
                  strict: bool = True) -> list[Path]:
    """Write sequences as a CAD-60 folder: ``root/<subject>/<id>.txt`` and ``activityLabel.txt``.

    Parameters
    ----------
    sequences : iterable of Sequence
        Each with ``meta["subject"]`` (the folder name), ``meta["id"]`` and a
        CAD-60 ``activity`` name (see `ACTIVITIES`).
    root : path-like
        Created if needed. Each file is written atomically; a label file is
        written after the sequences it lists.
    strict : bool, default=True
        Refuse activity names that are not CAD-60's. With ``False`` any name
        without a comma or line break is written, and ``root/activities.txt``
        declares them (`write_activity_set`, adding to a set already there), so
        ``read_dataset`` reads the folder back strictly.

    Returns
    -------
    list of pathlib.Path
        The sequence files written, sorted by (subject, id).
    """
    root = Path(root)
    by_subject: dict[str, dict[str, Sequence]] = {}
    for seq in sequences:
        subject, seq_id = seq.meta.get("subject"), seq.meta.get("id")
        where = f"sequence {seq_id!r} of subject {subject!r}"
        if not isinstance(subject, str) or not _ID_RE.fullmatch(subject):
            raise ValueError(f"{where}: meta['subject'] must be a folder name like 'data1'")
        if not isinstance(seq_id, str) or not _ID_RE.fullmatch(seq_id):
            raise ValueError(f"{where}: meta['id'] must be a file name stem like '0512164529'")
        if not strict:
            if not seq.activity or any(c in seq.activity for c in ",\r\n"):
                raise ValueError(f"{where}: activity {seq.activity!r} cannot be written to {LABEL_FILE}")
        elif seq.activity not in _KNOWN:
            hint = {short: name for name, short in SHORT_NAMES.items()}.get(seq.activity)
            raise ValueError(f"{where}: activity {seq.activity!r} is not a CAD-60 activity"
                             + (f" (use {hint!r})" if hint else f"; known: {sorted(_KNOWN)}"))
        if seq_id in by_subject.setdefault(subject, {}):
            raise ValueError(f"{where}: two sequences with this subject and id")
        by_subject[subject][seq_id] = seq

    written = []
    for subject in sorted(by_subject, key=natural_key):
        folder = root / subject
        folder.mkdir(parents=True, exist_ok=True)
        ids = sorted(by_subject[subject])
        for seq_id in ids:
            written.append(write_sequence(by_subject[subject][seq_id], folder / f"{seq_id}.txt"))
        labels = "".join(f"{i},{by_subject[subject][i].activity},\n" for i in ids)
        _atomic_write(folder / LABEL_FILE, labels.encode("utf-8"))
    if not strict:      # names beyond CAD-60's: the folder declares its set, so strict reading still checks them
        names = sorted({q.activity for subj in by_subject.values() for q in subj.values()})
        before = read_activity_set(root) or ()
        write_activity_set(root, list(before) + [n for n in names if n not in before])
    return written


# --- Frame rate and dropped frames ------------------------------------------------
#: `with_dropped_frames` refuses to grow a sequence more than this many times (a corrupt frame number).
MAX_GAP_GROWTH = 10


def with_dropped_frames(seq: Sequence, fps: float = FPS) -> Sequence:
    """The sequence on its nominal frame grid: ``fps`` as its rate and every gap in its frame
    numbers (``meta["frame_numbers"]``) read as dropped frames, each repeating the last frame
    delivered (as a Kinect driver that skips a frame). ``meta["dropped_frames"]`` counts them.

    A sequence without frame numbers or without gaps keeps its frames (new fps only). Refuses
    (ValueError naming the file) a sequence the gaps would make more than `MAX_GAP_GROWTH`
    times longer: a corrupt frame number, not dropped frames.
    """
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    numbers = seq.meta.get("frame_numbers")
    meta = dict(seq.meta)
    if numbers is None or len(numbers) < 2:
        meta["dropped_frames"] = 0
        return Sequence(seq.positions, seq.confidence, float(fps), seq.labels, seq.activity, meta)
    f = np.asarray(numbers, dtype=np.int64)
    where = meta.get("path") or meta.get("id", "sequence")
    span = int(f[-1] - f[0]) + 1
    if np.any(np.diff(f) < 1):
        raise ValueError(f"{where}: frame numbers do not increase")
    if span > MAX_GAP_GROWTH * len(f):
        raise ValueError(f"{where}: frame numbers {int(f[0])}..{int(f[-1])} over {len(f)} frames would make "
                         f"{span} frames (more than {MAX_GAP_GROWTH}x): a corrupt frame number, not dropped frames")
    idx = np.searchsorted(f, f[0] + np.arange(span), side="right") - 1     # the last delivered frame
    for key, value in seq.meta.items():          # per-frame arrays (orientations, ...) follow the frames
        if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == len(f):
            meta[key] = value[idx]
    meta["dropped_frames"] = span - len(f)
    meta["frame_numbers"] = f[0] + np.arange(span)
    labels = None if seq.labels is None else np.asarray(seq.labels)[idx]
    return Sequence(np.asarray(seq.positions)[idx], np.asarray(seq.confidence)[idx], float(fps), labels,
                    seq.activity, meta)


# --- Locations ---------------------------------------------------------------
def default_data_dir() -> Path | None:
    """The CAD-60 folder: ``$CAD60_DIR``, else ``../shared/data/cad60`` beside the repository.

    Returns
    -------
    pathlib.Path or None
        The folder when it exists, else None.
    """
    env = os.environ.get("CAD60_DIR")
    if env:
        candidate = Path(env).expanduser()
    else:
        candidate = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cad60"
    return candidate.resolve() if candidate.is_dir() else None
