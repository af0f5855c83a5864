"""Exports of a generated dataset to other tools' layouts: CAD-60 text files (`export_cad60`,
read back by `recognizer.cad60`) and a PySKL annotation pickle (`export_pyskl`, with
`OPENNI15_GRAPH` for their GCNs); ``harsim export`` (`main_export`).

Both read the dataset through `harsim.datasets.dataset` (checksums verified by default)
and write atomically; a target that is not a previous export of the same kind is refused
without ``force``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import os
import pickle
import pickletools
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from recognizer import cad60
from recognizer.exits import EXIT_OK, bad_input
from recognizer.files import OutputExistsError, atomic_write, check_output
from recognizer.skeleton import JOINTS, J, Sequence

from harsim.datasets.dataset import DatasetError, as_sequences

__all__ = ["export_cad60", "export_pyskl", "OPENNI15_GRAPH", "ID_MAP_FILE", "main_export"]


ID_MAP_FILE = "harsim_ids.csv"
ID_MAP_HEADER = ("cad60_subject", "cad60_id", "subject", "sequence_id", "activity")


def _cad60_export_rows(folder: Path) -> list[list[str]] | None:
    """The rows of a previous `export_cad60` in `folder` (its id map), or None if it holds none."""
    try:
        text = (folder / ID_MAP_FILE).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or tuple(rows[0]) != ID_MAP_HEADER:
        return None
    return rows[1:]


def _is_cad60_export(folder: Path) -> bool:
    return _cad60_export_rows(folder) is not None


def _remove_cad60_export(folder: Path) -> None:
    """Delete the files a previous export listed in its id map (nothing else), then the map."""
    rows = _cad60_export_rows(folder) or []
    subjects = set()
    for row in rows:
        if len(row) >= 2 and re.fullmatch(r"data\d+", row[0]) and re.fullmatch(r"\d{10}", row[1]):
            (folder / row[0] / f"{row[1]}.txt").unlink(missing_ok=True)
            subjects.add(row[0])
    for subject in subjects:
        (folder / subject / cad60.LABEL_FILE).unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            (folder / subject).rmdir()  # only when empty
    (folder / cad60.ACTIVITY_SET_FILE).unlink(missing_ok=True)
    (folder / ID_MAP_FILE).unlink(missing_ok=True)


def export_cad60(data: Iterable[Sequence] | str | os.PathLike, out_dir: str | os.PathLike, *,
                 force: bool = False, verify: bool = True) -> list[Path]:
    """Export sequences as a CAD-60 folder that any CAD-60 tool (and `recognizer.cad60`) reads.

    Subjects become ``data1`` .. ``dataN`` in natural order of their names; sequences
    are numbered ``0000000001``, ``0000000002``, ... in the given order (both
    deterministic). ``<out_dir>/harsim_ids.csv`` maps them back (columns
    cad60_subject, cad60_id, subject, sequence_id, activity); it is written
    first and marks the folder as this export's. Positions are written in
    millimetres with 0.1 mm resolution.

    Parameters
    ----------
    data : iterable of Sequence, or a dataset folder
    out_dir : path-like
        A new or empty folder, or a previous export (it has ``harsim_ids.csv``):
        the files that export listed are deleted first, other files are kept.
    force : bool, default=False
        Also write into a non-empty folder that is not an export (files of the
        same names are overwritten).
    verify : bool, default=True
        When `data` is a folder: check its checksums (see `read_dataset`).

    Returns
    -------
    list of pathlib.Path
        The sequence files written.

    Activities that are not CAD-60's (``falling``, ``waving with arm``, ...)
    are written as named, and ``activities.txt`` at the root declares the
    export's activity set, so `recognizer.cad60.read_dataset` reads it back
    strictly (checking every label against that set).

    Raises
    ------
    DatasetError
        `data` is a damaged or malformed dataset folder.
    recognizer.files.OutputExistsError
        `out_dir` is not empty and not an export (without `force`).
    ValueError
        `out_dir` is a file or below one.
    """
    out_dir = check_output(out_dir, kind="dir", force=force, ours=_is_cad60_export,
                           what="harsim export --to cad60")
    seqs = as_sequences(data, verify)
    subjects = sorted({_subject_of(s) for s in seqs}, key=cad60.natural_key)
    folder_of = {name: f"data{i}" for i, name in enumerate(subjects, start=1)}
    renamed, rows = [], []
    for i, seq in enumerate(seqs, start=1):
        cad_id = f"{i:010d}"
        meta = {**seq.meta, "subject": folder_of[_subject_of(seq)], "id": cad_id}
        renamed.append(Sequence(positions=seq.positions, confidence=seq.confidence, fps=seq.fps,
                                labels=seq.labels, activity=seq.activity, meta=meta))
        rows.append([meta["subject"], cad_id, _subject_of(seq), str(seq.meta.get("id", "")), seq.activity])
    if out_dir.is_dir() and _is_cad60_export(out_dir):
        _remove_cad60_export(out_dir)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(ID_MAP_HEADER)
    w.writerows(rows)
    # the id map first: a killed export leaves a folder recognised (and cleaned) as ours
    atomic_write(out_dir / ID_MAP_FILE, buf.getvalue().encode("utf-8"))
    # activities outside CAD-60's twelve (falling, waving with arm, ...) are written as they
    # are, and activities.txt declares the set (strict reading checks the labels against it)
    return cad60.write_dataset(renamed, out_dir, strict=False)


def _subject_of(seq: Sequence) -> str:
    s = seq.meta.get("subject")
    return "" if s is None else str(s)


PYSKL_IMG_SHAPE = (480, 640)  # Kinect v1 depth image (height, width)


PYSKL_MARK = ("harsim", "pyskl-export")  # the pickle's first key and its value


def _is_pyskl_export(path: Path) -> bool:
    """True for a pickle written by `export_pyskl` (read as opcodes, never unpickled)."""
    with open(path, "rb") as f:
        head = f.read(512)
    strings: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(io.BytesIO(head)):
            if "UNICODE" in op.name and isinstance(arg, str):
                strings.append(arg)
                if len(strings) == 2:
                    break
            elif op.name not in ("PROTO", "FRAME", "EMPTY_DICT", "MEMOIZE", "MARK", "BINPUT", "PUT"):
                return False
    except Exception:  # noqa: BLE001 - not a pickle, or a truncated one: not ours
        return False
    return tuple(strings) == PYSKL_MARK


def _openni15_graph() -> dict[str, Any]:
    """The 15 OpenNI joints as a skeleton graph, in the form MMAction2's ``Graph(layout=dict(...))``
    takes: ``num_node``, ``inward`` (child -> parent edges, toward the centre) and ``center`` (TORSO)."""
    edges = [("HEAD", "NECK"), ("NECK", "TORSO"), ("L_SHOULDER", "NECK"), ("L_ELBOW", "L_SHOULDER"),
             ("L_HAND", "L_ELBOW"), ("R_SHOULDER", "NECK"), ("R_ELBOW", "R_SHOULDER"), ("R_HAND", "R_ELBOW"),
             ("L_HIP", "TORSO"), ("L_KNEE", "L_HIP"), ("L_FOOT", "L_KNEE"), ("R_HIP", "TORSO"),
             ("R_KNEE", "R_HIP"), ("R_FOOT", "R_KNEE")]
    return {"num_node": len(JOINTS), "inward": [(J[a], J[b]) for a, b in edges], "center": J["TORSO"]}


#: The OpenNI-15 skeleton graph of the exports (`JOINTS` order), as MMAction2's ``Graph`` takes a layout:
#: ``model=dict(backbone=dict(type='STGCN', graph_cfg=dict(layout=OPENNI15_GRAPH, mode='spatial')))``.
OPENNI15_GRAPH: dict[str, Any] = _openni15_graph()


def export_pyskl(data: Iterable[Sequence] | str | os.PathLike, out_path: str | os.PathLike,
                 splits: Mapping[str, Iterable[str]] | None = None, *,
                 label_names: Iterable[str] | None = None, force: bool = False,
                 verify: bool = True, scores: bool = False) -> dict[str, Any]:
    """Export sequences as a PySKL annotation pickle (PySKL's own format, for its 3D skeleton models).

    The pickle holds ``{"harsim": "pyskl-export", "split": {name: [frame_dir,
    ...]}, "annotations": [...], "label_names": [...]}`` (PySKL reads
    ``split`` and ``annotations``; the first key marks the file as this
    export's, so a rerun may replace it); each annotation has ``frame_dir`` (the sequence id),
    ``label`` (int index into ``label_names``), ``img_shape`` and
    ``original_shape`` ((480, 640), the Kinect v1 depth image), ``total_frames``
    T and ``keypoint`` float32 [1, T, 15, 3] (metres, sensor frame, `JOINTS` order).
    ``graph`` holds `OPENNI15_GRAPH`, the skeleton's layout for their GCNs.

    The confidences are left out by default: PySKL's and MMAction2's
    ``GenSkeFeat`` assert that only 2D keypoints carry ``keypoint_score``, so a
    3D export with them fails their skeleton pipelines. ``scores=True`` adds
    ``keypoint_score`` float32 [1, T, 15] for pipelines of your own.

    Parameters
    ----------
    data : iterable of Sequence, or a dataset folder
    out_path : path-like
        The ``.pkl`` file (written atomically).
    splits : mapping of str to list of sequence ids, optional
        Default: cross-subject, PySKL's names: ``xsub_val`` holds every sequence
        of the last subject (natural order of names), ``xsub_train`` the others
        (``xsub_val`` is empty when there is one subject).
    label_names : iterable of str, optional
        The class order (to share indices between datasets); default the sorted
        activity names found.
    force : bool, default=False
        Replace an existing file that is not an export of this function.
    verify : bool, default=True
        When `data` is a folder: check its checksums (see `read_dataset`).
    scores : bool, default=False
        Add ``keypoint_score`` (the confidences) to every annotation.

    Returns
    -------
    dict
        What was pickled.

    Raises
    ------
    DatasetError
        A damaged dataset folder, repeated sequence ids, a split naming an
        unknown id, or an activity missing from `label_names`.
    recognizer.files.OutputExistsError
        `out_path` exists and is not a previous export (without `force`).
    """
    out_path = check_output(out_path, kind="file", force=force, ours=_is_pyskl_export,
                            what="harsim export --to pyskl")
    seqs = as_sequences(data, verify)
    ids = [str(s.meta.get("id", "")) for s in seqs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise DatasetError(f"export_pyskl: repeated sequence ids {dup[:5]}")
    names = list(label_names) if label_names is not None else sorted({s.activity for s in seqs})
    index = {n: i for i, n in enumerate(names)}
    missing = sorted({s.activity for s in seqs} - set(index))
    if missing:
        raise DatasetError(f"export_pyskl: activities {missing} are not in label_names {names}")
    if splits is None:
        subjects = sorted({_subject_of(s) for s in seqs}, key=cad60.natural_key)
        val = subjects[-1:] if len(subjects) > 1 else []
        split = {"xsub_train": [i for i, s in zip(ids, seqs) if _subject_of(s) not in val],
                 "xsub_val": [i for i, s in zip(ids, seqs) if _subject_of(s) in val]}
    else:
        known = set(ids)
        split = {}
        for name, members in splits.items():
            members = [str(m) for m in members]
            unknown = [m for m in members if m not in known]
            if unknown:
                raise DatasetError(f"export_pyskl: split {name!r} names unknown sequences {unknown[:5]}")
            split[str(name)] = members
    annotations = []
    for seq_id, seq in zip(ids, seqs):
        annotations.append({
            "frame_dir": seq_id,
            "label": index[seq.activity],
            "img_shape": PYSKL_IMG_SHAPE,
            "original_shape": PYSKL_IMG_SHAPE,
            "total_frames": seq.n_frames,
            "keypoint": seq.positions.astype(np.float32)[None],
        })
        if scores:
            annotations[-1]["keypoint_score"] = seq.confidence.astype(np.float32)[None]
    out = {PYSKL_MARK[0]: PYSKL_MARK[1], "split": split, "annotations": annotations, "label_names": names,
           "graph": {k: (list(v) if isinstance(v, list) else v) for k, v in OPENNI15_GRAPH.items()}}
    atomic_write(Path(out_path), pickle.dumps(out, protocol=4))
    return out


def main_export(argv: list[str] | None = None) -> int:
    """``harsim export DATASET --to {cad60,pyskl} --out PATH [--force] [--no-verify]``.

    Returns 0, or 2 (bad input, `recognizer.exits`) with one line on stderr (a
    damaged or malformed dataset, an existing target that is not a previous
    export, a path error).
    """
    ap = argparse.ArgumentParser(prog="harsim export", description="Export a generated dataset.")
    ap.add_argument("dataset", help="a folder written by `harsim generate`")
    ap.add_argument("--to", choices=("cad60", "pyskl"), required=True)
    ap.add_argument("--out", required=True,
                    help="CAD-60: a new or empty folder, or a previous export; PySKL: a .pkl file")
    ap.add_argument("--force", action="store_true",
                    help="write over a target that is not a previous harsim export")
    ap.add_argument("--no-verify", action="store_true",
                    help="skip the checksums of the dataset (faster; the structure is still checked)")
    ap.add_argument("--scores", action="store_true",
                    help="PySKL: add keypoint_score (the confidences); PySKL's and MMAction2's 3D pipelines "
                         "refuse it, so it is off by default")
    args = ap.parse_args(argv)
    try:
        if args.to == "cad60":
            written = export_cad60(args.dataset, args.out, force=args.force, verify=not args.no_verify)
            print(f"wrote {len(written)} CAD-60 sequence files to {args.out} (ids mapped in {ID_MAP_FILE})")
        else:
            ann = export_pyskl(args.dataset, args.out, force=args.force, verify=not args.no_verify,
                               scores=args.scores)
            print(f"wrote {len(ann['annotations'])} annotations, splits {sorted(ann['split'])}, to {args.out}")
    except (DatasetError, OutputExistsError, OSError, ValueError) as exc:
        return bad_input("harsim export", exc)
    return EXIT_OK
