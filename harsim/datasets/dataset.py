"""Synthetic datasets on disk: Parquet frames + ``manifest.json`` and their readers (exports: `harsim.datasets.export`).

A dataset is a folder::

    <folder>/
        frames.parquet      every frame of every sequence, in job order
        manifest.json       recipe, seed, versions, counts, ordered sequence ids,
                            per-sequence entries, failures (see harsim.datasets.generate)
        parts/<id>.arrow    one finished sequence each (what a rerun resumes from)
        parts/<id>.arrow.sha256
                            the part's sha256 (``sha256sum -c`` format), written
                            before the part; a rerun redoes a part that does not match
        run.json            the recipe fingerprint of the run that owns the folder

``frames.parquet`` has one row per frame (`FRAME_COLUMNS`, in this order):

=================  =========  ==============================================
column             type       meaning
=================  =========  ==============================================
sequence_id        string     the sequence (job) id, e.g. ``wave-s01-c02``
frame              int32      frame number: ``meta["frame_numbers"]`` when the
                              sequence has them (a sensor that drops frames),
                              else 0 .. T-1
time               float64    seconds: ``meta["time"]`` when given, else
                              ``(frame - frame[0]) / fps``
<JOINT>_x/_y/_z    float32    position in metres, OpenNI sensor frame (x right,
                              y up, z away from the camera), for each of the 15
                              joints in `recognizer.skeleton.JOINTS` order
                              (``HEAD_x, HEAD_y, HEAD_z, HEAD_conf, NECK_x, ...``)
<JOINT>_conf       float32    tracking confidence in [0, 1] (0 lost, 0.5
                              inferred, 1 tracked)
label              string     per-frame activity label
subject            string     per-sequence: the subject (``s01`` simulated,
                              ``data1`` a CAD-60 subject)
activity           string     per-sequence: the sequence's activity
fps                float64    per-sequence: frame rate (Hz)
=================  =========  ==============================================

The per-sequence columns repeat on every row; Parquet's dictionary and run-length
encoding make them nearly free, and they let a frame table stand alone.
`frames_to_sequences` is the exact inverse of `sequence_to_frame_table` up to
float32 rounding of positions and confidences. Of ``Sequence.meta``, ``id``,
``subject``, ``source`` and ``seed`` are columns or manifest fields,
``frame_numbers`` and ``time`` are columns, and other JSON-able values (str,
numbers, bools, lists, dicts) go to the manifest's per-sequence ``meta``;
array-valued metadata (e.g. CAD-60 orientations) is not stored.

Parts (``parts/<id>.arrow``, one per sequence, the unit of resuming) are the
run's own intermediate files, written and read back for speed: the frame table
as an Arrow IPC file (LZ4 frames; `PART_FORMAT`), its manifest entry in the
schema metadata. ``frames.parquet`` is written for its readers (zstd level 3,
dictionaries, statistics); its bytes do not depend on how the parts were
written (parts of earlier versions were Parquet files, ``<id>.parquet``; a
folder holding those belongs to an older `harsim.datasets.generate.DATA_VERSION`
and is refused, not resumed).

Every file is written under a temporary name and renamed when complete, so an
interrupted write never leaves a partial file (a leftover ``.<name>.*.tmp`` is
removed by the next ``harsim generate`` on the folder). Writing the same
content twice gives byte-identical files (fixed row groups, compression and
metadata; no timestamps).

Checksums
---------
Every part has a sha256 sidecar; `finalize` builds ``frames.parquet`` only
from parts that match theirs, and the manifest records ``parts_sha256`` (per
sequence id), ``frames_sha256`` and, as its last key, ``manifest_sha256``: the
sha256 of ``manifest.json``'s own bytes with that value's 64 hex digits set to
``0`` (`manifest_digest`).
`read_dataset` and the exports (`harsim.datasets.export`) check the manifest and ``frames.parquet``
against them by default (``verify=False`` skips it), so one flipped bit
anywhere in ``frames.parquet`` or ``manifest.json`` is an error
naming the file; every read error names the file. Manifests of format 1
(before checksums) carry ``frames_sha256`` only; it is still checked.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from recognizer.files import atomic_path, atomic_write
from recognizer.skeleton import JOINTS, N_JOINTS, Sequence

__all__ = [
    "FORMAT_VERSION", "FRAMES_FILE", "FRAME_COLUMNS", "FRAME_SCHEMA", "MANIFEST_FILE", "PARTS_DIR", "PART_FORMAT",
    "PART_SUFFIX",
    "DatasetError", "as_sequences", "checksum_path", "finalize", "frames_to_sequences", "is_temp_name",
    "is_dataset_folder", "part_bytes", "part_path", "read_dataset", "read_manifest", "read_part_info",
    "sequence_to_frame_table", "verify_part", "write_part",
]

FORMAT_VERSION = 2                # of manifest.json (2: parts_sha256 and manifest_sha256)
PARQUET_FORMAT = 1                # the ``harsim.format`` key of the Parquet files
FRAMES_FILE = "frames.parquet"
MANIFEST_FILE = "manifest.json"
PARTS_DIR = "parts"
ROW_GROUP_SIZE = 65_536           # fixed, so the file layout depends on the content only
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 3
_PART_KEY = b"harsim.sequence"    # Parquet key-value metadata of a part: its sequence entry (JSON)
_FORMAT_KEY = b"harsim.format"
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")

_XYZ = [f"{j}_{a}" for j in JOINTS for a in "xyz"]
_CONF = [f"{j}_conf" for j in JOINTS]
FRAME_COLUMNS: tuple[str, ...] = (
    "sequence_id", "frame", "time",
    *[c for j in JOINTS for c in (f"{j}_x", f"{j}_y", f"{j}_z", f"{j}_conf")],
    "label", "subject", "activity", "fps",
)
_TYPES = {"sequence_id": pa.string(), "frame": pa.int32(), "time": pa.float64(),
          "label": pa.string(), "subject": pa.string(), "activity": pa.string(), "fps": pa.float64()}
FRAME_SCHEMA = pa.schema([pa.field(c, _TYPES.get(c, pa.float32()), nullable=False) for c in FRAME_COLUMNS],
                         metadata={_FORMAT_KEY: str(PARQUET_FORMAT).encode()})
_RESERVED_META = frozenset({"id", "subject", "source", "seed", "frame_numbers", "time"})


class DatasetError(ValueError):
    """A dataset folder or file is missing, incomplete or malformed; the message names the file."""


# --- One sequence <-> one frame table ------------------------------------------------
def sequence_to_arrow(seq: Sequence) -> pa.Table:
    """The frames of `seq` as an Arrow table with `FRAME_SCHEMA` (see the module docstring)."""
    seq_id = seq.meta.get("id")
    if not isinstance(seq_id, str) or not ID_RE.fullmatch(seq_id):
        raise DatasetError(f"{seq!r}: meta['id'] must be a file-name-safe string "
                           f"(letters, digits, '_', '.', '-'), got {seq_id!r}")
    T = seq.n_frames
    frames = np.asarray(seq.meta.get("frame_numbers", np.arange(T)))
    if frames.shape != (T,) or (frames != np.round(frames)).any():
        raise DatasetError(f"{seq_id}: meta['frame_numbers'] must be {T} integers")
    frames = frames.astype(np.int64)
    if frames.min() < np.iinfo(np.int32).min or frames.max() > np.iinfo(np.int32).max:
        raise DatasetError(f"{seq_id}: meta['frame_numbers'] do not fit in int32")
    if seq.meta.get("time") is not None:
        time = np.asarray(seq.meta["time"], dtype=np.float64)
        if time.shape != (T,) or not np.isfinite(time).all():
            raise DatasetError(f"{seq_id}: meta['time'] must be {T} finite numbers")
    else:
        time = _default_time(frames, seq.fps)
    subject = seq.meta.get("subject")
    subject = "" if subject is None else str(subject)
    # one contiguous row per column (pyarrow takes those without a copy), the per-sequence columns repeated
    pos = np.ascontiguousarray(seq.positions.astype(np.float32).reshape(T, N_JOINTS * 3).T)
    conf = np.ascontiguousarray(seq.confidence.astype(np.float32).T)
    arrays: dict[str, Any] = {"sequence_id": pa.repeat(pa.scalar(seq_id, pa.string()), T),
                              "frame": pa.array(frames.astype(np.int32)),
                              "time": pa.array(time)}
    for j in range(N_JOINTS):
        for a in range(3):
            arrays[_XYZ[3 * j + a]] = pa.array(pos[3 * j + a])
        arrays[_CONF[j]] = pa.array(conf[j])
    arrays["label"] = pa.array([str(x) for x in seq.labels], pa.string())
    arrays["subject"] = pa.repeat(pa.scalar(subject, pa.string()), T)
    arrays["activity"] = pa.repeat(pa.scalar(seq.activity or "", pa.string()), T)
    arrays["fps"] = pa.array(np.full(T, seq.fps, dtype=np.float64))
    return pa.Table.from_arrays([arrays[c] for c in FRAME_COLUMNS], schema=FRAME_SCHEMA)


def _default_time(frames: np.ndarray, fps: float) -> np.ndarray:
    return (frames - frames[0]).astype(np.float64) / float(fps)


def sequence_to_frame_table(seq: Sequence) -> pd.DataFrame:
    """One row per frame of `seq`, columns `FRAME_COLUMNS` (dtypes as in the module docstring).

    Parameters
    ----------
    seq : Sequence
        With ``meta["id"]`` (a file-name-safe string) and usually ``meta["subject"]``.

    Returns
    -------
    pandas.DataFrame
        T rows.
    """
    return sequence_to_arrow(seq).to_pandas()


def frames_to_sequences(frames: pd.DataFrame | pa.Table, *, where: str = "frame table") -> list[Sequence]:
    """Split a frame table into Sequences, in order of first appearance of each sequence_id.

    The inverse of `sequence_to_frame_table` (positions and confidences come back
    as float64 of their float32 values). ``meta`` holds ``id`` and ``subject``,
    plus ``frame_numbers`` / ``time`` when they are not the defaults.

    Parameters
    ----------
    frames : pandas.DataFrame or pyarrow.Table
        With the columns of `FRAME_COLUMNS` (``fps`` may be absent only if ``time``
        is regular; it is then estimated).
    where : str
        Name used in error messages (the file).

    Returns
    -------
    list of Sequence

    Raises
    ------
    DatasetError
        A column is missing, or a per-sequence column varies within a sequence.
    """
    names = list(frames.column_names if isinstance(frames, pa.Table) else frames.columns)
    missing = [c for c in FRAME_COLUMNS if c not in names and c != "fps"]
    if missing:
        raise DatasetError(f"{where}: missing columns {missing[:6]}{' ...' if len(missing) > 6 else ''}")

    def col(name: str, dtype=None) -> np.ndarray:
        if isinstance(frames, pa.Table):
            values = frames.column(name).to_numpy()
        else:
            values = frames[name].to_numpy()
        return values if dtype is None else np.asarray(values, dtype=dtype)

    n = len(frames)
    if n == 0:
        return []
    ids = col("sequence_id", object)
    codes, uniques = pd.factorize(ids, sort=False)
    order = np.argsort(codes, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(codes, minlength=len(uniques)))])
    pos = np.stack([col(c, np.float64) for c in _XYZ], axis=1).reshape(n, N_JOINTS, 3)
    conf = np.stack([col(c, np.float64) for c in _CONF], axis=1)
    frame = col("frame", np.int64)
    time = col("time", np.float64)
    labels = col("label", object)
    subject = col("subject", object)
    activity = col("activity", object)
    fps = col("fps", np.float64) if "fps" in names else None

    out = []
    for k, seq_id in enumerate(uniques):
        idx = order[bounds[k]:bounds[k + 1]]
        per_seq = {}
        for cname, values in (("subject", subject), ("activity", activity), ("fps", fps)):
            if values is None:
                continue
            v = values[idx]
            if not (v == v[0]).all():
                raise DatasetError(f"{where}: sequence {seq_id!r}: column {cname!r} varies within the sequence")
            per_seq[cname] = v[0]
        f, t = frame[idx], time[idx]
        if "fps" in per_seq:
            rate = float(per_seq["fps"])
        else:
            steps = np.diff(t)
            rate = float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else 30.0
        meta: dict[str, Any] = {"id": str(seq_id), "subject": str(per_seq.get("subject", ""))}
        if not np.array_equal(f, np.arange(len(idx))):
            meta["frame_numbers"] = f
        if not np.array_equal(t, _default_time(f, rate)):
            meta["time"] = t
        out.append(Sequence(positions=pos[idx], confidence=conf[idx], fps=rate,
                            labels=labels[idx].astype(str).astype(object),
                            activity=str(per_seq["activity"]), meta=meta))
    return out


# --- Parts --------------------------------------------------------------------------
def part_path(folder: str | os.PathLike, sequence_id: str) -> Path:
    """``<folder>/parts/<sequence_id>.arrow``."""
    return Path(folder) / PARTS_DIR / f"{sequence_id}{PART_SUFFIX}"


def sequence_entry(seq: Sequence) -> dict[str, Any]:
    """The manifest's record of one sequence (id, subject, activity, source, seed, frames, fps, meta)."""
    meta = {k: _jsonable(v) for k, v in sorted(seq.meta.items()) if k not in _RESERVED_META}
    seed = seq.meta.get("seed")
    return {
        "id": seq.meta.get("id"),
        "subject": "" if seq.meta.get("subject") is None else str(seq.meta["subject"]),
        "activity": seq.activity or "",
        "source": "" if seq.meta.get("source") is None else str(seq.meta["source"]),
        "seed": None if seed is None else int(seed),
        "frames": seq.n_frames,
        "fps": seq.fps,
        "meta": {k: v for k, v in meta.items() if v is not _SKIP},
    }


_SKIP = object()


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, float):
        return value if np.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)):
        items = [_jsonable(v) for v in value]
        return _SKIP if any(v is _SKIP for v in items) else items
    if isinstance(value, Mapping):
        items = {str(k): _jsonable(v) for k, v in value.items()}
        return _SKIP if any(v is _SKIP for v in items.values()) else items
    return _SKIP  # arrays and objects: not stored (see the module docstring)


def part_bytes(seq: Sequence) -> bytes:
    """The bytes of one part: the frame table of `seq` as an Arrow IPC file (`PART_FORMAT`), its
    manifest entry in the schema metadata."""
    table = sequence_to_arrow(seq)
    entry = json.dumps(sequence_entry(seq), sort_keys=True, separators=(",", ":"))
    table = table.replace_schema_metadata({**FRAME_SCHEMA.metadata, _PART_KEY: entry.encode("utf-8")})
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, table.schema, options=_IPC_OPTIONS) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


#: How a part is stored. Parts are the run's own intermediate files (read back by `finalize` and on
#: resume): an Arrow IPC file with LZ4 frames is written and read back in 1.0 + 1.3 ms a sequence
#: against 3.6 + 4.3 ms for the LZ4 Parquet parts of earlier versions (67 columns: Parquet's per-column
#: pages and Thrift footer dominate at a few hundred rows), for 8% more bytes (22.9 against 21.3 MB for
#: daily-living's 432 parts). ``frames.parquet`` keeps zstd, dictionaries and statistics.
PART_FORMAT = "arrow-ipc-lz4"
PART_SUFFIX = ".arrow"
_IPC_OPTIONS = pa.ipc.IpcWriteOptions(compression="lz4")


def write_part(seq: Sequence, folder: str | os.PathLike) -> Path:
    """Write one sequence as ``<folder>/parts/<id>.arrow``, atomically.

    Parameters
    ----------
    seq : Sequence
        With ``meta["id"]``; ``meta["seed"]`` and ``meta["source"]`` are kept for
        the manifest.
    folder : path-like
        The dataset folder.

    Returns
    -------
    pathlib.Path
        The part written. It exists only complete: the bytes go to a temporary
        file that is renamed over the part when written and flushed.
    """
    data = part_bytes(seq)
    return write_part_bytes(folder, seq.meta["id"], data)


def write_part_bytes(folder: str | os.PathLike, sequence_id: str, data: bytes) -> Path:
    """Atomically store part bytes made by `part_bytes` (e.g. in a worker process).

    The sha256 sidecar (`checksum_path`) is written first, then the part: a
    part on disk always has its sidecar, and a run killed between the two
    leaves a sidecar without a part (the job is simply redone). Neither is
    fsynced (`recognizer.files.atomic_path`'s ``durable=False``: writing the
    432 parts of daily-living took 1.3-1.6 s with them, 0.4-0.5 s without): every read
    of a part checks it against its sidecar, so a part that a power cut left
    empty or short is found damaged and made again on resume, never used.
    ``frames.parquet`` and ``manifest.json`` are fsynced.
    """
    path = part_path(folder, sequence_id)
    digest = hashlib.sha256(data).hexdigest()
    atomic_write(checksum_path(path), f"{digest}  {path.name}\n".encode("ascii"), durable=False)
    atomic_write(path, data, durable=False)
    return path


def checksum_path(part: str | os.PathLike) -> Path:
    """The sha256 sidecar of a part: ``parts/<id>.arrow.sha256``."""
    part = Path(part)
    return part.with_name(part.name + CHECKSUM_SUFFIX)


CHECKSUM_SUFFIX = ".sha256"
_HEX64 = re.compile(r"[0-9a-f]{64}")


def _read_checksum(part: Path) -> str:
    side = checksum_path(part)
    try:
        text = side.read_bytes().decode("ascii")
    except FileNotFoundError:
        raise DatasetError(f"{part}: no checksum file {side.name}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{side}: unreadable checksum file ({exc})") from None
    fields = text.split()
    if len(fields) != 2 or not _HEX64.fullmatch(fields[0]) or fields[1] != part.name \
            or text != f"{fields[0]}  {part.name}\n":
        raise DatasetError(f"{side}: not a sha256 line for {part.name}")
    return fields[0]


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found") from None
    except IsADirectoryError:
        raise DatasetError(f"{path}: is a folder, not a file") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read it ({exc.strerror or exc})") from None


def _verified_part_bytes(path: Path) -> tuple[bytes, str]:
    """A part's bytes and sha256, checked against its sidecar."""
    want = _read_checksum(path)
    data = _read_bytes(path)
    got = hashlib.sha256(data).hexdigest()
    if got != want:
        raise DatasetError(f"{path}: damaged: its sha256 {got[:16]}... does not match "
                           f"{checksum_path(path).name} ({want[:16]}...)")
    return data, got


def _part_reader(source: Any, path: str | os.PathLike) -> pa.ipc.RecordBatchFileReader:
    """An open part (bytes in a ``pyarrow.BufferReader``, or a path): its ``schema`` and
    ``read_all``; a file that is not a complete Arrow IPC file is a DatasetError naming it."""
    try:
        return pa.ipc.open_file(source)
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found") from None
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds on a damaged file
        raise DatasetError(f"{path}: not a readable part (an Arrow IPC file; {_one_line(exc)})") from None


def _read_part_table(reader: pa.ipc.RecordBatchFileReader, path: str | os.PathLike) -> pa.Table:
    try:
        return reader.read_all()
    except Exception as exc:  # noqa: BLE001 - e.g. an LZ4 error inside a damaged batch
        raise DatasetError(f"{path}: damaged part data ({_one_line(exc)})") from None


def _parquet_file(source: Any, path: str | os.PathLike) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(source)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds on a damaged file
        raise DatasetError(f"{path}: not a readable Parquet file ({_one_line(exc)})") from None


def _read_table(pf: pq.ParquetFile, path: str | os.PathLike) -> pa.Table:
    try:
        return pf.read()
    except Exception as exc:  # noqa: BLE001 - e.g. a ZSTD or Thrift error inside a damaged page
        raise DatasetError(f"{path}: damaged Parquet data ({_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    """``Type: message`` on one line (pyarrow's messages span several)."""
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def _part_entry(schema: pa.Schema, path: str | os.PathLike) -> dict[str, Any]:
    raw = (schema.metadata or {}).get(_PART_KEY)
    if raw is None:
        raise DatasetError(f"{path}: not a harsim part (no {_PART_KEY.decode()} metadata)")
    _check_schema(schema, path)
    try:
        entry = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: damaged {_PART_KEY.decode()} metadata ({exc})") from None
    if not isinstance(entry, dict) or not isinstance(entry.get("id"), str) \
            or not isinstance(entry.get("activity"), str) or not isinstance(entry.get("frames"), int):
        raise DatasetError(f"{path}: malformed {_PART_KEY.decode()} metadata")
    return entry


def read_part_info(path: str | os.PathLike) -> dict[str, Any]:
    """The sequence entry stored in a part's metadata (reads the footer only; no checksum).

    Raises
    ------
    DatasetError
        The file is not a complete part of this format (the message names it).
    """
    if Path(path).is_dir():
        raise DatasetError(f"{path}: is a folder, not a file")
    return _part_entry(_part_reader(str(path), path).schema, path)


def verify_part(path: str | os.PathLike) -> dict[str, Any]:
    """Check a part against its sha256 sidecar, then read its sequence entry.

    Returns
    -------
    dict
        The part's sequence entry (as `read_part_info`).

    Raises
    ------
    DatasetError
        No sidecar, a sha256 mismatch (bytes changed anywhere in the file), or
        not a harsim part; the message names the file.
    """
    path = Path(path)
    data, _ = _verified_part_bytes(path)
    return _part_entry(_part_reader(pa.BufferReader(data), path).schema, path)


def _check_schema(schema: pa.Schema, path: str | os.PathLike) -> None:
    if not schema.equals(FRAME_SCHEMA, check_metadata=False):
        have = dict(zip(schema.names, map(str, schema.types)))
        want = dict(zip(FRAME_SCHEMA.names, map(str, FRAME_SCHEMA.types)))
        missing = [c for c in want if c not in have]
        wrong = [f"{c} ({have[c]}, expected {want[c]})" for c in want if c in have and have[c] != want[c]]
        extra = [c for c in have if c not in want]
        detail = "; ".join(x for x in (
            f"missing columns {missing[:6]}" if missing else "",
            f"wrong types {wrong[:6]}" if wrong else "",
            f"unexpected columns {extra[:6]}" if extra else "",
            "columns out of order" if not (missing or wrong or extra) else "") if x)
        raise DatasetError(f"{path}: not the harsim frame schema: {detail}")


# --- Finalize -----------------------------------------------------------------------
def finalize(folder: str | os.PathLike, sequence_ids: Iterable[str],
             manifest: Mapping[str, Any]) -> dict[str, Any]:
    """Join finished parts into ``frames.parquet`` and write ``manifest.json``, both atomically.

    Parameters
    ----------
    folder : path-like
        The dataset folder holding ``parts/``.
    sequence_ids : iterable of str
        Parts to join, in the order the rows will have (the job order).
    manifest : mapping
        The caller's fields (recipe, seed, versions, failures, ...). This adds
        ``format``, ``format_version``, ``frames_file``, ``frames_sha256``,
        ``counts`` (merged with the caller's), ``sequence_ids``, ``sequences``
        (one entry each, from the parts), ``parts_sha256`` and, last,
        ``manifest_sha256``.

    Returns
    -------
    dict
        The manifest written. The same parts and manifest fields give
        byte-identical files.

    Raises
    ------
    DatasetError
        A part is missing, does not match its sha256 sidecar, or is malformed
        (the message names it); nothing is written then. No sequence at all:
        an empty dataset is never written.
    """
    folder = Path(folder)
    ids = list(sequence_ids)
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{folder}: finalize: repeated sequence ids")
    if not ids:
        raise DatasetError(f"{folder}: finalize: no sequence to write (an empty dataset is never written)")
    entries = []
    part_digests: dict[str, str] = {}
    frames_path = folder / FRAMES_FILE
    with atomic_path(frames_path) as tmp:
        writer = pq.ParquetWriter(tmp, FRAME_SCHEMA, compression=COMPRESSION,
                                  compression_level=COMPRESSION_LEVEL, use_dictionary=True,
                                  write_statistics=True)
        with contextlib.closing(writer):
            buffered: list[pa.Table] = []
            n_buffered = 0
            for seq_id in ids:
                path = part_path(folder, seq_id)
                if not path.is_file():
                    raise DatasetError(f"{path}: part of sequence {seq_id!r} not found")
                data, part_digests[seq_id] = _verified_part_bytes(path)
                reader = _part_reader(pa.BufferReader(data), path)
                entries.append(_part_entry(reader.schema, path))
                if entries[-1].get("id") != seq_id:
                    raise DatasetError(f"{path}: holds sequence {entries[-1].get('id')!r}, not {seq_id!r}")
                table = _read_part_table(reader, path)
                if table.num_rows != entries[-1]["frames"]:
                    raise DatasetError(f"{path}: {table.num_rows} rows, its metadata says "
                                       f"{entries[-1]['frames']} frames")
                table = table.replace_schema_metadata(FRAME_SCHEMA.metadata)
                buffered.append(table)
                n_buffered += table.num_rows
                while n_buffered >= ROW_GROUP_SIZE:  # row groups of exactly ROW_GROUP_SIZE rows
                    joined = pa.concat_tables(buffered)
                    writer.write_table(joined.slice(0, ROW_GROUP_SIZE).combine_chunks(),
                                       row_group_size=ROW_GROUP_SIZE)
                    rest = joined.slice(ROW_GROUP_SIZE)
                    buffered, n_buffered = [rest], rest.num_rows
            if n_buffered:
                writer.write_table(pa.concat_tables(buffered).combine_chunks(), row_group_size=ROW_GROUP_SIZE)
        digest = _sha256(tmp)

    per_activity: dict[str, dict[str, int]] = {}
    for e in entries:
        a = per_activity.setdefault(e["activity"], {"sequences": 0, "frames": 0})
        a["sequences"] += 1
        a["frames"] += e["frames"]
    failures = list(manifest.get("failures", []))
    counts = {**dict(manifest.get("counts", {})),
              "sequences": len(entries),
              "frames": sum(e["frames"] for e in entries),
              "failures": len(failures),
              "per_activity": dict(sorted(per_activity.items()))}
    out = {"format": "harsim-dataset", "format_version": FORMAT_VERSION}
    out.update({k: v for k, v in manifest.items() if k not in ("counts", "sequence_ids", "sequences")})
    out.update({"counts": counts, "failures": failures, "frames_file": FRAMES_FILE,
                "frames_sha256": digest, "sequence_ids": ids, "sequences": entries,
                "parts_sha256": part_digests})
    out.pop(_MANIFEST_DIGEST_KEY, None)
    out[_MANIFEST_DIGEST_KEY] = _BLANK_DIGEST  # last: the sha256 of the file with these zeros
    text = (json.dumps(out, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode("utf-8")
    out[_MANIFEST_DIGEST_KEY] = manifest_digest(text)
    blank = f'"{_MANIFEST_DIGEST_KEY}": "{_BLANK_DIGEST}"'.encode("ascii")
    head, _, tail = text.rpartition(blank)
    signed = f'"{_MANIFEST_DIGEST_KEY}": "{out[_MANIFEST_DIGEST_KEY]}"'.encode("ascii")
    atomic_write(folder / MANIFEST_FILE, head + signed + tail)
    return out


# --- Reading ------------------------------------------------------------------------
_MANIFEST_DIGEST_KEY = "manifest_sha256"


_BLANK_DIGEST = "0" * 64


def manifest_digest(text: bytes) -> str:
    """The ``manifest_sha256`` of a manifest file: the sha256 of its bytes with the digest's 64 hex
    digits (the last ``"manifest_sha256": "..."`` in the file) replaced by zeros."""
    marker = f'"{_MANIFEST_DIGEST_KEY}": "'.encode("ascii")
    at = text.rfind(marker)
    if at < 0:
        return hashlib.sha256(text).hexdigest()
    start = at + len(marker)
    return hashlib.sha256(text[:start] + _BLANK_DIGEST.encode("ascii") + text[start + 64:]).hexdigest()


def read_manifest(folder: str | os.PathLike, *, verify: bool = True) -> dict[str, Any]:
    """The dataset's ``manifest.json``, checked.

    Parameters
    ----------
    folder : path-like
    verify : bool, default=True
        Check ``manifest_sha256`` (format 2): any changed value is an error.

    Raises
    ------
    DatasetError
        It is missing (the generation did not finish: rerun it to resume), not
        JSON, not a harsim manifest, of an unknown format version, malformed
        (the field is named) or does not match its checksum.
    """
    path = Path(folder) / MANIFEST_FILE
    if not path.is_file():
        hint = (" (the generation did not finish; rerun harsim generate with the same --out to resume)"
                if (Path(folder) / PARTS_DIR).is_dir() else "")
        what = "is a folder" if path.is_dir() else "not found"
        raise DatasetError(f"{path}: {what}: not a harsim dataset folder{hint}")
    raw = _read_bytes(path)
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "harsim-dataset":
        raise DatasetError(f"{path}: not a harsim dataset manifest")
    version = manifest.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise DatasetError(f"{path}: format_version: expected 1 or 2, got {version!r}")
    if version > FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {version} is newer than this "
                           f"harsim reads ({FORMAT_VERSION}); upgrade harsim")
    if verify and version >= 2:
        want = manifest.get(_MANIFEST_DIGEST_KEY)
        if not isinstance(want, str) or not _HEX64.fullmatch(want):
            raise DatasetError(f"{path}: {_MANIFEST_DIGEST_KEY}: missing or not a sha256 "
                               f"(pass verify=False / --no-verify to read it anyway)")
        if manifest_digest(raw) != want:
            raise DatasetError(f"{path}: damaged or edited: its content does not match its "
                               f"{_MANIFEST_DIGEST_KEY} (pass verify=False / --no-verify to read it anyway)")
    _check_manifest(manifest, path)
    return manifest


def _check_manifest(m: dict[str, Any], path: Path) -> None:
    """The fields `read_dataset` relies on have the right shape (a hand-made manifest may not)."""
    def bad(key: str, what: str) -> DatasetError:
        return DatasetError(f"{path}: {key}: {what}")

    name = m.get("frames_file", FRAMES_FILE)
    if not isinstance(name, str) or not name or name != Path(name).name or name in (".", ".."):
        raise bad("frames_file", f"expected a file name in the folder, got {name!r}")
    ids = m.get("sequence_ids")
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise bad("sequence_ids", "expected a list of strings")
    seqs = m.get("sequences", [])
    if not isinstance(seqs, list) or not all(isinstance(e, dict) and isinstance(e.get("id"), str)
                                             and isinstance(e.get("meta", {}), dict) for e in seqs):
        raise bad("sequences", "expected a list of entries with an 'id' string and a 'meta' table")
    digest = m.get("frames_sha256")
    if digest is not None and (not isinstance(digest, str) or not _HEX64.fullmatch(digest)):
        raise bad("frames_sha256", f"not a sha256: {digest!r}")


def is_dataset_folder(folder: str | os.PathLike) -> bool:
    """True when `folder` holds a harsim dataset or an unfinished ``harsim generate`` run of one.

    Recognised by a ``manifest.json`` of format ``harsim-dataset``, a
    ``run.json`` of format ``harsim-run``, or nothing but the files a run
    creates first (its lock file and temporary files). What ``harsim generate
    --out`` may write into without ``--force``.
    """
    folder = Path(folder)
    for name, fmt in ((MANIFEST_FILE, "harsim-dataset"), ("run.json", "harsim-run")):
        try:
            data = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            continue
        if isinstance(data, dict) and data.get("format") == fmt:
            return True
    entries = list(folder.iterdir())
    return bool(entries) and all(e.is_file() and (e.name == ".harsim.lock" or is_temp_name(e.name))
                                 for e in entries)


def is_temp_name(name: str) -> bool:
    """A name `_atomic_path` gives its temporary files: ``.<target>.<random>.tmp``."""
    return name.startswith(".") and name.endswith(".tmp") and name.count(".") >= 3


def read_dataset(folder: str | os.PathLike, *, verify: bool = True) -> list[Sequence]:
    """Read a dataset folder written by `finalize` (``harsim generate``).

    Parameters
    ----------
    folder : path-like
    verify : bool, default=True
        Check the manifest against its ``manifest_sha256`` and ``frames.parquet``
        against ``frames_sha256`` (a single changed bit is an error). False
        skips both (a little faster; the structural checks stay).

    Returns
    -------
    list of Sequence
        In manifest order; ``meta`` holds ``id``, ``subject``, ``seed``,
        ``source``, the manifest's per-sequence ``meta`` fields, and
        ``frame_numbers`` / ``time`` when not the defaults.

    Raises
    ------
    DatasetError
        ``manifest.json`` or ``frames.parquet`` is missing, damaged (a checksum
        mismatch), unreadable, a column is missing or of the wrong type, or the
        frames do not match the manifest. The message names the file.
    """
    folder = Path(folder)
    manifest = read_manifest(folder, verify=verify)
    path = folder / manifest.get("frames_file", FRAMES_FILE)
    if not path.is_file():
        raise DatasetError(f"{path}: not found (listed by {folder / MANIFEST_FILE})")
    data = _read_bytes(path)
    if verify:
        want = manifest.get("frames_sha256")
        if want is None:
            raise DatasetError(f"{folder / MANIFEST_FILE}: frames_sha256: missing (pass verify=False / "
                               f"--no-verify to read {path.name} unchecked)")
        got = hashlib.sha256(data).hexdigest()
        if got != want:
            raise DatasetError(f"{path}: damaged: its sha256 {got[:16]}... does not match the manifest's "
                               f"frames_sha256 {want[:16]}...; rerun harsim generate with the same --out "
                               f"to rebuild it from the parts")
    pf = _parquet_file(pa.BufferReader(data), path)
    _check_schema(pf.schema_arrow, path)
    table = _read_table(pf, path)
    try:
        sequences = frames_to_sequences(table, where=str(path))
    except DatasetError:
        raise
    except (ValueError, TypeError, pa.ArrowException) as exc:
        raise DatasetError(f"{path}: {' '.join(str(exc).split())}") from None
    by_id = {e["id"]: e for e in manifest.get("sequences", [])}
    got_ids = [s.meta["id"] for s in sequences]
    if got_ids != list(manifest.get("sequence_ids", [])):
        raise DatasetError(f"{path}: its sequences {got_ids[:5]}... do not match the sequence_ids of "
                           f"{folder / MANIFEST_FILE}")
    for seq in sequences:
        entry = by_id.get(seq.meta["id"], {})
        seq.meta.update(entry.get("meta", {}))
        seq.meta.update({"source": entry.get("source", ""), "seed": entry.get("seed")})
    return sequences


def as_sequences(data: Iterable[Sequence] | str | os.PathLike, verify: bool = True) -> list[Sequence]:
    """A dataset folder read (`read_dataset`) or the given sequences as a list."""
    if isinstance(data, (str, os.PathLike)):
        return read_dataset(data, verify=verify)
    return list(data)


# --- Helpers ------------------------------------------------------------------------
def _sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
