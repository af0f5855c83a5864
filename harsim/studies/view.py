"""``harsim view``: a sequence or a scenario as a Rerun recording (.rrd), to scrub in 3D.

    harsim view DATASET --sequence ID [--recognizer MODEL.npz] --out FILE.rrd
    harsim view --scenario SEED [--recognizer MODEL.npz] --out FILE.rrd

DATASET is a harsim dataset (``harsim generate``) or a folder in the CAD-60
layout. Open the file with ``rerun FILE.rrd`` (the viewer comes with the
optional extra ``viz``: ``pip install -e '.[viz]'``). The recording holds, on the
timelines ``frame`` and ``time``:

* ``world/skeleton/joints`` and ``world/skeleton/bones``: the 15 joints in the
  Kinect (OpenNI) frame, x right, y up, z away from the camera (Rerun's RUF),
  each joint and bone coloured by its tracking confidence (green 1, orange 0.5
  inferred, red 0 lost; a bone takes the lower of its two joints);
* ``world/kinect``: the camera at the origin, its 43 x 55 degree frustum;
* ``activity/true`` and ``activity/recognized``: a text event at each change of
  the true label and of the recognizer's current answer
  (`recognizer.stream.StreamRecognizer`, with the default fall detector);
* ``shares/<class>``: the recognizer's class shares as time series;
* ``events``: the key poses (Approach II, offline) and the fall alarms
  (suspected and confirmed onsets) and, for a scenario, the physics fall onsets.

The MP4 preview (``harsim render``) stays for those without the viewer.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from recognizer.cad60 import read_dataset as read_cad60
from recognizer.exits import EXIT_OK, bad_input
from recognizer.files import atomic_path
from recognizer.skeleton import BONES, JOINTS, Sequence

from harsim.studies.stream_eval import answer_names, default_recognizer, falls_of, make_stream_recognizer

__all__ = ["confidence_colors", "record", "load_sequence", "main_view"]

WRITTEN_BY = "harsim view"
_GREEN, _ORANGE, _RED = (40, 200, 70, 255), (255, 160, 20, 255), (230, 40, 40, 255)


def confidence_colors(conf: np.ndarray) -> np.ndarray:
    """RGBA uint8 colours of confidences: >= 0.75 green, >= 0.25 orange (inferred), else red (lost)."""
    conf = np.asarray(conf, dtype=float)
    out = np.empty(conf.shape + (4,), np.uint8)
    out[...] = _RED
    out[conf >= 0.25] = _ORANGE
    out[conf >= 0.75] = _GREEN
    return out


def _rerun():
    try:
        import rerun as rr  # optional extra: viz
    except ImportError:
        raise ImportError("harsim view needs the Rerun SDK: pip install -e '.[viz]' (rerun-sdk)") from None
    return rr


def _is_recording(path: Path) -> bool:
    """Whether ``path`` starts like a Rerun recording (the first bytes only)."""
    with open(path, "rb") as fh:
        return fh.read(3) == b"RRF"


def _change_events(names: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Frames where the label changes (the first included) and the new labels."""
    names = np.asarray(names, dtype=object)
    if len(names) == 0:
        return np.zeros(0, np.int64), []
    idx = np.flatnonzero(np.r_[True, names[1:] != names[:-1]])
    return idx, [str(names[i]) for i in idx]


def _text_events(rec, rr, path: str, frames: np.ndarray, texts: list[str], fps: float, level: str = "INFO") -> None:
    if len(frames) == 0:
        return
    frames = np.asarray(frames, np.int64)
    rec.send_columns(path, indexes=[rr.TimeColumn("frame", sequence=frames),
                                    rr.TimeColumn("time", duration=frames / fps)],
                     columns=rr.TextLog.columns(text=texts, level=[level] * len(texts)))


def record(seq: Sequence, out: str | Path, *, track=None, key_poses: np.ndarray | None = None,
           falls=(), title: str | None = None) -> Path:
    """Write ``seq`` (and the recognizer's ``track``, a `recognizer.stream.Track`) to a .rrd file.

    ``falls``: `harsim.studies.stream_eval.FallEvent` of a scenario (physics onsets). The
    file is written to a temporary name and renamed, so a failed run leaves no
    half-written recording."""
    rr = _rerun()
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"--out {out}: a Rerun recording ends in .rrd")
    T = seq.n_frames
    fps = float(seq.fps)
    frames = np.arange(T, dtype=np.int64)
    times = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("time", duration=frames / fps)]
    rec = rr.RecordingStream(application_id="harsim", send_properties=False)
    with atomic_path(out) as tmp:     # a failed run leaves no half-written recording
        rec.save(tmp)
        rec.log("world", rr.ViewCoordinates.RUF, static=True)
        fovy = math.radians(43.0)
        rec.log("world/kinect", rr.Pinhole(fov_y=fovy, aspect_ratio=640 / 480, camera_xyz=rr.ViewCoordinates.RUF,
                                           image_plane_distance=0.4), static=True)
        if title:
            rec.log("description", rr.TextDocument(title), static=True)
        pos = np.asarray(seq.positions, np.float32)
        conf = np.asarray(seq.confidence)
        rec.send_columns("world/skeleton/joints", indexes=times,
                         columns=rr.Points3D.columns(positions=pos.reshape(-1, 3),
                                                     colors=confidence_colors(conf).reshape(-1, 4),
                                                     radii=np.full(T * len(JOINTS), 0.025, np.float32))
                         .partition(np.full(T, len(JOINTS))))
        bones = np.array(BONES)
        strips = pos[:, bones]                                             # (T, B, 2, 3)
        bone_conf = np.minimum(conf[:, bones[:, 0]], conf[:, bones[:, 1]])
        rec.send_columns("world/skeleton/bones", indexes=times,
                         columns=rr.LineStrips3D.columns(strips=list(strips.reshape(-1, 2, 3)),
                                                         colors=confidence_colors(bone_conf).reshape(-1, 4),
                                                         radii=np.full(T * len(bones), 0.012, np.float32))
                         .partition(np.full(T, len(bones))))
        idx, names = _change_events(np.asarray(seq.labels).astype(str))
        _text_events(rec, rr, "activity/true", idx, [f"true: {n}" for n in names], fps)
        if key_poses is not None and len(key_poses):
            kp = np.asarray(key_poses, np.int64)
            _text_events(rec, rr, "events/key_poses", kp, ["key pose"] * len(kp), fps, "DEBUG")
        for f in falls:
            _text_events(rec, rr, "events/falls", np.array([f.onset]), [f"fall onset ({f.type})"], fps, "WARN")
        if track is not None:
            idx, names = _change_events(answer_names(track))
            _text_events(rec, rr, "activity/recognized", idx, [f"recognized: {n}" for n in names], fps)
            shares = np.asarray(track.shares, np.float64)
            for c, name in enumerate(track.classes):
                rec.send_columns(f"shares/{rr.escape_entity_path_part(str(name))}", indexes=times,
                                 columns=rr.Scalars.columns(scalars=shares[:, c]))
            fall = np.asarray(track.fall)
            for code, text, level in ((1, "fall suspected", "WARN"), (2, "fall alarm (confirmed)", "ERROR")):
                on = np.flatnonzero((fall == code) & np.r_[True, fall[:-1] != code])
                _text_events(rec, rr, "events/alarms", on, [text] * len(on), fps, level)
        rec.flush()
        rec.disconnect()
    return out


def load_sequence(dataset: str | Path, sequence_id: str) -> Sequence:
    """Sequence ``sequence_id`` of a harsim dataset or a CAD-60-layout folder."""
    from harsim.datasets.dataset import is_dataset_folder, read_dataset  # heavy: pandas, pyarrow

    folder = Path(dataset)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such dataset folder")
    if is_dataset_folder(folder):
        sequences = read_dataset(folder)
    else:
        sequences = read_cad60(folder, strict=False)
    ids = [str(s.meta.get("id")) for s in sequences]
    if sequence_id not in ids:
        near = [i for i in ids if sequence_id in i][:5] or ids[:5]
        raise ValueError(f"{folder}: no sequence {sequence_id!r} (of {len(ids)}; e.g. {near})")
    return sequences[ids.index(sequence_id)]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="harsim view", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", nargs="?", help="harsim dataset or CAD-60-layout folder (with --sequence)")
    p.add_argument("--sequence", help="id of the sequence to show")
    p.add_argument("--scenario", type=int, help="simulate (or load from the scenario cache) this scenario seed")
    p.add_argument("--duration", type=float, default=60.0, help="scenario length in seconds (default 60)")
    p.add_argument("--recognizer", help="recognizer model (.npz) whose answers to show; 'default' for the default "
                                        "stream recognizer; none by default")
    p.add_argument("--out", required=True, help="the .rrd file to write")
    p.add_argument("--force", action="store_true", help="overwrite --out even if harsim view did not write it")
    return p


def main_view(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if (args.scenario is None) == (args.dataset is None):
            raise ValueError("give either DATASET --sequence ID or --scenario SEED")
        if args.dataset is not None and not args.sequence:
            raise ValueError("DATASET needs --sequence ID")
        out = Path(args.out)
        if out.exists() and not args.force and not _is_recording(out):
            raise ValueError(f"{out} exists and is not a Rerun recording; --force to overwrite it")
        _rerun()  # fail before any simulation when the SDK is missing
        falls = ()
        if args.scenario is not None:
            from harsim.envs.pool import scenario_pool  # heavy: MuJoCo, numba

            seq = scenario_pool([args.scenario], duration_s=args.duration, workers=1)[0].sequence
            falls = falls_of(seq)
            title = f"scenario seed {args.scenario} ({args.duration:g} s)"
        else:
            seq = load_sequence(args.dataset, args.sequence)
            title = f"{args.dataset}: {args.sequence} ({seq.activity})"
        from recognizer.selection import SelectionConfig, sequence_windows  # heavy: numba, not for --help

        key_poses = sequence_windows(seq, SelectionConfig(approach=2)).key_poses
        track = None
        if args.recognizer:
            if args.recognizer == "default":
                model, _ = default_recognizer()
            else:
                from recognizer.model import ActivityModel  # heavy: sklearn, numba

                model = ActivityModel.load(args.recognizer)
            track = make_stream_recognizer(model, fps=seq.fps).run(seq.positions, seq.confidence)
            title += f"; recognizer {args.recognizer}"
        path = record(seq, out, track=track, key_poses=key_poses, falls=falls, title=title)
    except (ValueError, OSError, ImportError) as exc:  # bad arguments, input, output path or no Rerun SDK
        return bad_input(WRITTEN_BY, exc)
    print(f"wrote {path} ({seq.n_frames} frames; open it with: rerun {path})")
    return EXIT_OK
