"""The on-disk dataset: frame tables, atomic parts, byte-stable finalize, readers and exports."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from harsim.datasets import dataset as D
from harsim.datasets import export as E
from recognizer import cad60
from recognizer.skeleton import JOINTS, Sequence


def make_seq(i: int, activity: str = "drinking water", subject: str = "s01", T: int | None = None,
             **meta) -> Sequence:
    rng = np.random.default_rng(i)
    T = T or 20 + 7 * i
    pos = rng.normal(0.0, 0.5, size=(T, 15, 3)) + [0.0, 0.0, 2.5]
    conf = rng.choice([0.0, 0.5, 1.0], size=(T, 15))
    labels = np.array([activity] * (T - 3) + ["unknown"] * 3, dtype=object)
    return Sequence(pos, conf, fps=30.0, labels=labels, activity=activity,
                    meta={"id": f"seq-{i:02d}", "subject": subject, "seed": 1000 + i,
                          "source": f"builtin:clip{i}", **meta})


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build(folder, seqs, manifest=None):
    for s in seqs:
        D.write_part(s, folder)
    return D.finalize(folder, [s.meta["id"] for s in seqs], manifest or {"name": "t", "seed": 1})


def test_frame_table_schema():
    df = D.sequence_to_frame_table(make_seq(1))
    assert tuple(df.columns) == D.FRAME_COLUMNS
    assert D.FRAME_COLUMNS[:7] == ("sequence_id", "frame", "time", "HEAD_x", "HEAD_y", "HEAD_z", "HEAD_conf")
    assert len(D.FRAME_COLUMNS) == 3 + 4 * len(JOINTS) + 4
    assert str(df["frame"].dtype) == "int32" and str(df["time"].dtype) == "float64"
    assert all(str(df[f"{j}_{a}"].dtype) == "float32" for j in JOINTS for a in ("x", "y", "z", "conf"))
    assert len(df) == 27 and (df["sequence_id"] == "seq-01").all()
    np.testing.assert_allclose(df["time"].to_numpy(), np.arange(27) / 30.0)


@pytest.mark.parametrize("extra", [{}, {"frame_numbers": np.array([1, 2, 4, 5, 6, 9] + list(range(10, 24)))},
                                   {"time": np.linspace(0.0, 1.0, 20)}])
def test_frame_table_round_trip(extra):
    seq = make_seq(0, **extra)
    back, = D.frames_to_sequences(D.sequence_to_frame_table(seq))
    np.testing.assert_array_equal(back.positions, seq.positions.astype(np.float32))
    np.testing.assert_array_equal(back.confidence, seq.confidence.astype(np.float32))
    np.testing.assert_array_equal(back.labels, seq.labels)
    assert (back.activity, back.fps, back.meta["id"], back.meta["subject"]) == \
        (seq.activity, seq.fps, "seq-00", "s01")
    for key in ("frame_numbers", "time"):
        if key in extra:
            np.testing.assert_array_equal(back.meta[key], extra[key])
        else:
            assert key not in back.meta


def test_frames_to_sequences_keeps_order_and_checks_columns():
    import pandas as pd

    seqs = [make_seq(i, subject=f"s{i}") for i in (3, 1, 2)]
    df = pd.concat([D.sequence_to_frame_table(s) for s in seqs], ignore_index=True)
    assert [s.meta["id"] for s in D.frames_to_sequences(df)] == ["seq-03", "seq-01", "seq-02"]
    with pytest.raises(D.DatasetError, match=r"where\.parquet: missing columns \['HEAD_conf'\]"):
        D.frames_to_sequences(df.drop(columns=["HEAD_conf"]), where="where.parquet")
    df.loc[0, "activity"] = "other"
    with pytest.raises(D.DatasetError, match="'activity' varies within the sequence"):
        D.frames_to_sequences(df)


def test_bad_ids_are_refused(tmp_path):
    with pytest.raises(D.DatasetError, match="file-name-safe"):
        D.write_part(make_seq(0, id="../escape"), tmp_path)


def test_write_part_is_atomic(tmp_path, monkeypatch):
    path = D.write_part(make_seq(0), tmp_path)
    assert path == tmp_path / "parts" / "seq-00.arrow"
    listing = ["seq-00.arrow", "seq-00.arrow.sha256"]
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == listing  # no temp left
    assert D.read_part_info(path)["seed"] == 1000
    assert D.checksum_path(path).read_text() == f"{sha(path)}  seq-00.arrow\n"
    before = path.read_bytes()

    def crash(src, dst):  # the process dies after writing the bytes, before the rename
        raise KeyboardInterrupt

    monkeypatch.setattr(D.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        D.write_part(make_seq(1), tmp_path)
    with pytest.raises(KeyboardInterrupt):
        D.write_part(make_seq(0, T=5), tmp_path)  # a crashing rewrite keeps the old part whole
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == listing
    assert path.read_bytes() == before
    assert D.verify_part(path)["id"] == "seq-00"


def test_finalize_is_byte_identical(tmp_path, monkeypatch):
    monkeypatch.setattr(D, "ROW_GROUP_SIZE", 50)  # row groups that cross part boundaries
    seqs = [make_seq(i, subject=f"s{i % 2}") for i in range(6)]
    m1 = build(tmp_path / "a", seqs)
    first = sha(tmp_path / "a" / "frames.parquet"), sha(tmp_path / "a" / "manifest.json")
    D.finalize(tmp_path / "a", [s.meta["id"] for s in seqs], {"name": "t", "seed": 1})
    assert (sha(tmp_path / "a" / "frames.parquet"), sha(tmp_path / "a" / "manifest.json")) == first
    for s in reversed(seqs):  # another folder, parts written in another order
        D.write_part(s, tmp_path / "b")
    D.finalize(tmp_path / "b", [s.meta["id"] for s in seqs], {"name": "t", "seed": 1})
    assert sha(tmp_path / "b" / "frames.parquet") == first[0]
    md = pq.ParquetFile(tmp_path / "a" / "frames.parquet").metadata
    total = sum(s.n_frames for s in seqs)
    assert [md.row_group(i).num_rows for i in range(md.num_row_groups)] == \
        [50] * (total // 50) + ([total % 50] if total % 50 else [])
    assert m1["frames_sha256"] == first[0]
    assert m1["counts"] == {"sequences": 6, "frames": total, "failures": 0,
                            "per_activity": {"drinking water": {"sequences": 6, "frames": total}}}
    assert m1["sequence_ids"] == [f"seq-{i:02d}" for i in range(6)]
    assert not [p for p in (tmp_path / "a").iterdir() if p.name.endswith(".tmp")]


def test_parts_are_lz4_arrow_files_and_frames_keep_zstd(tmp_path):
    """Parts are Arrow IPC files with LZ4 frames (fast to write and read back); frames.parquet keeps
    zstd and statistics and holds exactly the sequences' frame tables, in order."""
    import pyarrow as pa

    seqs = [make_seq(i, subject=f"s{i % 2}") for i in range(5)]
    build(tmp_path / "new", seqs)
    part = D.part_path(tmp_path / "new", "seq-00")
    data = part.read_bytes()
    assert part.suffix == D.PART_SUFFIX and data[:6] == b"ARROW1"
    assert D.read_part_info(part)["id"] == "seq-00"
    still = make_seq(9, T=300)                                   # a person standing still compresses
    still.positions[:] = still.positions[0]
    still.confidence[:] = 1.0
    table = D.sequence_to_arrow(still)
    plain = pa.BufferOutputStream()
    with pa.ipc.new_file(plain, table.schema) as w:
        w.write_table(table)
    assert len(D.part_bytes(still)) < 0.5 * plain.getvalue().size
    frames = pq.ParquetFile(tmp_path / "new" / "frames.parquet")
    col = frames.metadata.row_group(0).column(3)
    assert col.compression == "ZSTD" and col.is_stats_set
    want = pa.concat_tables([D.sequence_to_arrow(s) for s in seqs])
    assert frames.read().replace_schema_metadata(None).equals(want.replace_schema_metadata(None))


def test_finalize_order_follows_the_given_ids(tmp_path):
    seqs = [make_seq(i) for i in range(3)]
    for s in seqs:
        D.write_part(s, tmp_path)
    D.finalize(tmp_path, ["seq-02", "seq-00"], {})
    assert [s.meta["id"] for s in D.read_dataset(tmp_path)] == ["seq-02", "seq-00"]
    with pytest.raises(D.DatasetError, match=r"seq-09\.arrow: part of sequence 'seq-09' not found"):
        D.finalize(tmp_path, ["seq-09"], {})


def test_read_dataset_round_trip(tmp_path):
    seqs = [make_seq(i, activity=a, subject=s, note="n")
            for i, (a, s) in enumerate([("drinking water", "s01"), ("brushing teeth", "s02")])]
    build(tmp_path, seqs)
    back = D.read_dataset(tmp_path)
    assert [b.meta["id"] for b in back] == ["seq-00", "seq-01"]
    for b, s in zip(back, seqs):
        np.testing.assert_array_equal(b.positions, s.positions.astype(np.float32))
        assert b.activity == s.activity
        assert {k: b.meta[k] for k in ("subject", "seed", "source", "note")} == \
            {k: s.meta[k] for k in ("subject", "seed", "source", "note")}


def test_read_dataset_errors_name_the_file(tmp_path):
    with pytest.raises(D.DatasetError, match=r"manifest\.json: not found"):
        D.read_dataset(tmp_path)
    build(tmp_path, [make_seq(0)])
    (tmp_path / "frames.parquet").rename(tmp_path / "moved.parquet")
    with pytest.raises(D.DatasetError, match=r"frames\.parquet: not found"):
        D.read_dataset(tmp_path)
    table = pq.read_table(tmp_path / "moved.parquet").drop_columns(["R_FOOT_conf"])
    pq.write_table(table, tmp_path / "frames.parquet")
    with pytest.raises(D.DatasetError, match=r"frames\.parquet: damaged: its sha256 .* does not match "
                                             r"the manifest's frames_sha256"):
        D.read_dataset(tmp_path)
    with pytest.raises(D.DatasetError, match=r"frames\.parquet: not the harsim frame schema: "
                                             r"missing columns \['R_FOOT_conf'\]"):
        D.read_dataset(tmp_path, verify=False)
    table = pq.read_table(tmp_path / "moved.parquet")
    table = table.set_column(1, "frame", table.column("frame").cast(pa.float64()))
    pq.write_table(table, tmp_path / "frames.parquet")
    with pytest.raises(D.DatasetError, match=r"wrong types \['frame \(double, expected int32\)'\]"):
        D.read_dataset(tmp_path, verify=False)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(D.DatasetError, match=r"manifest\.json: not valid JSON"):
        D.read_dataset(tmp_path)


def test_export_cad60_reads_back(tmp_path):
    seqs = [make_seq(0, "drinking water", "s02"), make_seq(1, "brushing teeth", "s01"),
            make_seq(2, "cooking (chopping)", "s02")]
    build(tmp_path / "ds", seqs)
    written = E.export_cad60(tmp_path / "ds", tmp_path / "cad")  # from a folder
    assert [p.relative_to(tmp_path / "cad").as_posix() for p in written] == \
        ["data1/0000000002.txt", "data2/0000000001.txt", "data2/0000000003.txt"]
    back = {s.meta["id"]: s for s in cad60.read_dataset(tmp_path / "cad")}
    rows = (tmp_path / "cad" / E.ID_MAP_FILE).read_text().splitlines()
    assert rows[0] == "cad60_subject,cad60_id,subject,sequence_id,activity"
    assert rows[1] == "data2,0000000001,s02,seq-00,drinking water"
    for i, seq in enumerate(seqs, start=1):
        b = back[f"{i:010d}"]
        assert b.activity == seq.activity and b.n_frames == seq.n_frames
        np.testing.assert_allclose(b.positions, seq.positions.astype(np.float32), atol=6e-5)
        np.testing.assert_allclose(b.confidence, seq.confidence)
    again = E.export_cad60(seqs[:2], tmp_path / "cad")  # its own export: rewritten, the extra file gone
    assert [p.relative_to(tmp_path / "cad").as_posix() for p in again] == \
        ["data1/0000000002.txt", "data2/0000000001.txt"]
    assert sorted(s.meta["id"] for s in cad60.read_dataset(tmp_path / "cad")) == ["0000000001", "0000000002"]
    assert not (tmp_path / "cad" / "data2" / "0000000003.txt").exists()


def test_export_cad60_keeps_other_activity_names(tmp_path):
    E.export_cad60([make_seq(0), make_seq(1, "waving with arm")], tmp_path / "cad")
    names = sorted([make_seq(0).activity, "waving with arm"])
    # the export declares its activity set: the strict reader checks the labels against it
    assert sorted(cad60.read_activity_set(tmp_path / "cad")) == names
    assert sorted(s.activity for s in cad60.read_dataset(tmp_path / "cad")) == names
    (tmp_path / "cad" / cad60.ACTIVITY_SET_FILE).unlink()
    with pytest.raises(cad60.Cad60FormatError, match="unknown activity 'waving with arm'"):
        cad60.read_dataset(tmp_path / "cad")           # without the declaration: CAD-60's own names only
    back = cad60.read_dataset(tmp_path / "cad", strict=False)
    assert sorted(s.activity for s in back) == names
    # a new export into the folder replaces the declaration, it does not add to a stale one
    E.export_cad60([make_seq(0)], tmp_path / "cad")
    assert cad60.read_activity_set(tmp_path / "cad") == (make_seq(0).activity,)


def test_export_cli(tmp_path, capsys):
    build(tmp_path / "ds", [make_seq(0, "drinking water", "s01"), make_seq(1, "falling", "s02")])
    assert E.main_export([str(tmp_path / "ds"), "--to", "pyskl", "--out", str(tmp_path / "a.pkl")]) == 0
    assert E.main_export([str(tmp_path / "ds"), "--to", "cad60", "--out", str(tmp_path / "cad")]) == 0
    assert E.main_export([str(tmp_path / "ds"), "--to", "cad60", "--out", str(tmp_path / "cad")]) == 0
    assert E.main_export([str(tmp_path / "ds"), "--to", "pyskl", "--out", str(tmp_path / "a.pkl")]) == 0
    capsys.readouterr()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    (tmp_path / "other.pkl").write_bytes(pickle.dumps({"split": {}, "annotations": []}))
    for target, to in (("foreign", "cad60"), ("other.pkl", "pyskl"), ("ds/manifest.json", "cad60"),
                       ("foreign", "pyskl")):
        assert E.main_export([str(tmp_path / "ds"), "--to", to, "--out", str(tmp_path / target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("harsim export: error: ") and err.count("\n") == 1 and target in err
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"
    assert E.main_export([str(tmp_path / "ds"), "--to", "cad60", "--out", str(tmp_path / "foreign"),
                          "--force"]) == 0
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"
    assert len(cad60.read_dataset(tmp_path / "foreign", strict=False)) == 2
    assert E.main_export([str(tmp_path / "ds"), "--to", "pyskl", "--out", str(tmp_path / "other.pkl"),
                          "--force"]) == 0


def test_export_pyskl_layout_and_splits(tmp_path):
    seqs = [make_seq(i, a, s) for i, (a, s) in enumerate(
        [("drinking water", "s01"), ("waving", "s02"), ("drinking water", "s10"), ("waving", "s10")])]
    out = tmp_path / "ds.pkl"
    E.export_pyskl(seqs, out)
    with open(out, "rb") as f:
        data = pickle.load(f)
    assert data["label_names"] == ["drinking water", "waving"]
    assert data["split"] == {"xsub_train": ["seq-00", "seq-01"], "xsub_val": ["seq-02", "seq-03"]}
    for ann, seq in zip(data["annotations"], seqs):
        T = seq.n_frames
        assert ann["frame_dir"] == seq.meta["id"] and ann["total_frames"] == T
        assert ann["label"] == data["label_names"].index(seq.activity)
        assert ann["img_shape"] == ann["original_shape"] == (480, 640)
        assert ann["keypoint"].shape == (1, T, 15, 3) and ann["keypoint"].dtype == np.float32
        # 3D: no keypoint_score by default (PySKL / MMAction2's GenSkeFeat assert 2D-only scores)
        assert "keypoint_score" not in ann
        np.testing.assert_array_equal(ann["keypoint"][0], seq.positions.astype(np.float32))
    g = data["graph"]           # the OpenNI-15 layout, as MMAction2's Graph(layout=dict(...)) takes it
    assert g["num_node"] == 15 and g["center"] == 2 and len(g["inward"]) == 14
    children = [c for c, _ in g["inward"]]
    assert sorted(children + [g["center"]]) == list(range(15))          # a tree: every joint but the centre once
    parent = dict(g["inward"])
    for j in range(15):                                                   # every joint reaches the centre
        k, hops = j, 0
        while k != g["center"]:
            k, hops = parent[k], hops + 1
            assert hops < 15
    with_scores = E.export_pyskl(seqs, out, scores=True)
    for ann, seq in zip(with_scores["annotations"], seqs):
        assert ann["keypoint_score"].shape == (1, seq.n_frames, 15) and ann["keypoint_score"].dtype == np.float32
    custom = E.export_pyskl(seqs, out, {"a": ["seq-01"], "b": ["seq-00", "seq-02"]},
                            label_names=["waving", "drinking water", "other"])
    assert custom["split"] == {"a": ["seq-01"], "b": ["seq-00", "seq-02"]}
    assert [a["label"] for a in custom["annotations"]] == [1, 0, 1, 0]
    with pytest.raises(D.DatasetError, match=r"split 'a' names unknown sequences \['nope'\]"):
        E.export_pyskl(seqs, out, {"a": ["nope"]})
    with pytest.raises(D.DatasetError, match=r"activities \['waving'\] are not in label_names"):
        E.export_pyskl(seqs, out, label_names=["drinking water"])


def test_manifest_is_plain_json(tmp_path):
    m = build(tmp_path, [make_seq(0, arr=np.zeros(3), n=np.int64(4))])
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk == m and on_disk["sequences"][0]["meta"] == {"n": 4}


def test_an_interrupted_cad60_export_is_recognised_and_redone(tmp_path, monkeypatch):
    seqs = [make_seq(0, "drinking water", "s01"), make_seq(1, "falling", "s02")]
    real = E.cad60.write_dataset

    def dies(*args, **kwargs):  # killed after the id map, before any sequence file
        raise KeyboardInterrupt

    monkeypatch.setattr(E.cad60, "write_dataset", dies)
    with pytest.raises(KeyboardInterrupt):
        E.export_cad60(seqs, tmp_path / "cad")
    assert [p.name for p in (tmp_path / "cad").iterdir()] == [E.ID_MAP_FILE]
    monkeypatch.setattr(E.cad60, "write_dataset", real)
    (tmp_path / "cad" / "data1").mkdir()
    (tmp_path / "cad" / "data1" / "mine.txt").write_text("kept")  # not the export's: left alone
    assert len(E.export_cad60(seqs, tmp_path / "cad")) == 2
    assert (tmp_path / "cad" / "data1" / "mine.txt").read_text() == "kept"
    assert len(cad60.read_dataset(tmp_path / "cad", strict=False)) == 2


def test_pyskl_export_is_recognised_without_unpickling(tmp_path):
    out = tmp_path / "a.pkl"
    E.export_pyskl([make_seq(0)], out)
    with open(out, "rb") as f:
        assert next(iter(pickle.load(f))) == "harsim"
    assert E._is_pyskl_export(out)
    for data in (b"", b"garbage", pickle.dumps({"split": {}, "harsim": "pyskl-export"}),
                 pickle.dumps({"harsim": "other"}), pickle.dumps(["harsim", "pyskl-export"])):
        out.write_bytes(data)
        assert not E._is_pyskl_export(out)
        with pytest.raises(E.OutputExistsError, match="pass --force"):
            E.export_pyskl([make_seq(0)], out)
