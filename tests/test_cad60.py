"""recognizer.cad60: the CAD-60 reader and writer, on small temp files and on the real data."""

from __future__ import annotations

import os
import warnings
from collections import Counter

import numpy as np
import pytest

from recognizer import cad60
from recognizer.cad60 import (
    ACTIVITIES, LOCATIONS, N_COLUMNS, SHORT_NAMES, Cad60FormatError, Cad60Warning,
    default_data_dir, read_dataset, read_labels, read_sequence, write_dataset, write_sequence,
)
from recognizer.skeleton import J, Sequence

# Real files: the first of each subject, and the two whose END ends with a newline.
REAL_FILES = ["data1/0512164529.txt", "data2/0510161326.txt", "data3/0511121542.txt",
              "data4/0512150451.txt", "data4/0512152943.txt", "data4/0512155606.txt"]


# --- Helpers -----------------------------------------------------------------
def _frame_lines(seq: Sequence, tmp_path) -> list[str]:
    """The frame lines of `seq` as written (without END)."""
    path = write_sequence(seq, tmp_path / "good.txt")
    lines = path.read_text().split("\n")
    assert lines[-1] == "END"
    return lines[:-1]


def _set_field(line: str, column: int, text: str) -> str:
    """Replace the value in 1-based `column`."""
    fields = line.split(",")
    fields[column - 1] = text
    return ",".join(fields)


def _expect_error(path, line: int, *words: str) -> None:
    with pytest.raises(Cad60FormatError) as info:
        read_sequence(path)
    message = str(info.value)
    assert message.startswith(f"{path}, line {line}:"), message
    assert info.value.line == line and info.value.path == str(path)
    for word in words:
        assert word in message, message


# --- Malformed files -----------------------------------------------------------
def _malformed_cases():
    # name -> (function of the good frame lines returning the file text, line, words)
    return {
        "empty file": (lambda L: "", 1, ["empty"]),
        "blank file": (lambda L: "\n \n", 1, ["empty"]),
        "only END": (lambda L: "END", 1, ["no frame"]),
        "missing END": (lambda L: "\n".join(L[:20]) + "\n", 21, ["END"]),
        "missing END, no final newline": (lambda L: "\n".join(L[:20]), 21, ["END"]),
        "truncated line, missing END": (lambda L: "\n".join(L[:19] + [L[19][:200]]), 21, ["END"]),
        "text after END": (lambda L: "\n".join(L[:5] + ["END", "", "1,2,3,"]), 8, ["after END"]),
        "one number short": (lambda L: "\n".join(L[:16] + [L[16].split(",", 1)[1]] + L[17:] + ["END"]),
                             17, [f"expected {N_COLUMNS} numbers, got 170"]),
        "one number too many": (lambda L: "\n".join(L[:2] + ["0," + L[2]] + L[3:] + ["END"]),
                                3, ["got 172"]),
        "no trailing comma, short": (lambda L: "\n".join(L[:4] + [L[4][:-1].rsplit(",", 1)[0]] + ["END"]),
                                     5, ["got 170"]),
        "blank frame line": (lambda L: "\n".join(L[:9] + [""] + L[9:] + ["END"]), 10, ["got 0"]),
        "text in a number": (lambda L: "\n".join(L[:4] + [_set_field(L[4], 12, "abc")] + L[5:] + ["END"]),
                             5, ["column 12", "HEAD x", "'abc'"]),
        "empty number": (lambda L: "\n".join(L[:6] + [_set_field(L[6], 157, "")] + L[7:] + ["END"]),
                         7, ["column 157", "L_HAND y"]),
        "underscore in a number": (lambda L: "\n".join(L[:1] + [_set_field(L[1], 3, "1_0")] + L[2:] + ["END"]),
                                   2, ["column 3", "HEAD orientation R12"]),
        "nan": (lambda L: "\n".join(L[:7] + [_set_field(L[7], 13, "nan")] + L[8:] + ["END"]),
                8, ["column 13", "HEAD y", "non-finite"]),
        "inf": (lambda L: "\n".join(L[:30] + [_set_field(L[30], 171, "-inf")] + L[31:] + ["END"]),
                31, ["column 171", "R_FOOT position confidence", "non-finite"]),
        "fractional frame number": (lambda L: "\n".join(L[:3] + [_set_field(L[3], 1, "4.5")] + L[4:] + ["END"]),
                                    4, ["frame number"]),
        "confidence above 1": (lambda L: "\n".join(L[:11] + [_set_field(L[11], 15, "2")] + L[12:] + ["END"]),
                               12, ["column 15", "HEAD position confidence", "[0, 1]"]),
        "repeated frame number": (lambda L: "\n".join(L[:5] + [_set_field(L[5], 1, "5")] + L[6:] + ["END"]),
                                  6, ["column 1", "5 repeats", "increase"]),
        "decreasing frame number": (lambda L: "\n".join(L[:40] + [_set_field(L[40], 1, "2")] + L[41:] + ["END"]),
                                    41, ["column 1", "2 is smaller than", "40"]),
        "negative orientation confidence": (
            lambda L: "\n".join(L[:11] + [_set_field(L[11], 11, "-1")] + L[12:] + ["END"]),
            12, ["column 11", "HEAD orientation confidence"]),
    }


@pytest.mark.parametrize("case", list(_malformed_cases()))
def test_malformed_file_names_file_and_line(case, synthetic_sequence, tmp_path):
    make, line, words = _malformed_cases()[case]
    path = tmp_path / "0512164529.txt"
    path.write_text(make(_frame_lines(synthetic_sequence, tmp_path)))
    _expect_error(path, line, *words)


def test_format_error_is_a_value_error():
    assert issubclass(Cad60FormatError, ValueError)
    err = Cad60FormatError("/x/0512164529.txt", 17, f"expected {N_COLUMNS} numbers, got 170")
    assert str(err) == "/x/0512164529.txt, line 17: expected 171 numbers, got 170"


def test_tolerates_crlf_missing_trailing_comma_and_blank_lines_after_end(synthetic_sequence, tmp_path):
    lines = _frame_lines(synthetic_sequence, tmp_path)
    lines[3] = lines[3][:-1]
    path = tmp_path / "a.txt"
    path.write_bytes(("\r\n".join(lines + ["END"]) + "\r\n\r\n").encode())
    seq = read_sequence(path)
    assert seq.n_frames == synthetic_sequence.n_frames
    np.testing.assert_allclose(seq.positions, synthetic_sequence.positions, atol=5e-5)


# --- Round trips ---------------------------------------------------------------
def test_write_read_round_trip(synthetic_sequence, tmp_path):
    seq = synthetic_sequence
    seq.confidence[10:20, J["R_HAND"]] = 0.5  # OpenNI "inferred" must survive
    seq.confidence[30:33, J["L_FOOT"]] = 0.0
    path = write_sequence(seq, tmp_path / "sub" / "0000000001.txt")
    back = read_sequence(path, activity="drinking water", subject="sim")
    assert back.n_frames == seq.n_frames and back.fps == 30.0
    assert np.abs(back.positions - seq.positions).max() <= 0.05e-3 + 1e-12  # 0.05 mm
    np.testing.assert_array_equal(back.confidence, seq.confidence)
    np.testing.assert_array_equal(back.meta["frame_numbers"], np.arange(1, seq.n_frames + 1))
    assert back.meta["frame_numbers"].dtype.kind == "i"
    np.testing.assert_array_equal(back.meta["orientation"],
                                  np.broadcast_to(np.eye(3), (seq.n_frames, 11, 3, 3)))
    np.testing.assert_array_equal(back.meta["orientation_confidence"], seq.confidence[:, :11])
    assert back.activity == "drinking water"
    assert back.meta["id"] == "0000000001" and back.meta["subject"] == "sim"
    assert back.meta["source"] == "cad60" and back.meta["path"] == str(path)
    # written again from what was read: the same bytes
    again = write_sequence(back, tmp_path / "again.txt")
    assert again.read_bytes() == path.read_bytes()


def test_confidence_written_as_integers_or_shortest_text(synthetic_sequence, tmp_path):
    seq = synthetic_sequence
    seq.confidence[0, J["R_HAND"]] = 0.5
    first = write_sequence(seq, tmp_path / "a.txt").read_text().split("\n")[0].split(",")
    assert first[0] == "1"
    assert first[14] == "1" and first[10] == "1"  # HEAD position and orientation confidence
    assert first[155 + 4 + 3] == "0.5"  # R_HAND confidence (column 163)
    assert first[11] == "0.0" and first[1] == "1.0000000000"  # HEAD x in mm, R11


def test_write_rejects_meta_that_does_not_match(synthetic_sequence, tmp_path):
    synthetic_sequence.meta["orientation"] = np.zeros((5, 11, 3, 3))
    with pytest.raises(ValueError, match="orientation"):
        write_sequence(synthetic_sequence, tmp_path / "a.txt")
    assert not (tmp_path / "a.txt").exists()


def test_write_is_atomic(synthetic_sequence, tmp_path, monkeypatch):
    path = tmp_path / "a.txt"
    path.write_text("old content")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(cad60.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_sequence(synthetic_sequence, path)
    assert path.read_text() == "old content"
    assert os.listdir(tmp_path) == ["a.txt"]  # no temp file left behind
    monkeypatch.undo()
    write_sequence(synthetic_sequence, path)
    assert os.listdir(tmp_path) == ["a.txt"]
    assert read_sequence(path).n_frames == synthetic_sequence.n_frames


@pytest.mark.cad60
@pytest.mark.parametrize("name", REAL_FILES)
def test_real_file_round_trips_byte_for_byte(cad60_dir, name, tmp_path):
    original = cad60_dir / name
    seq = read_sequence(original)
    out = write_sequence(seq, tmp_path / original.name)
    assert out.read_bytes() == original.read_bytes()


# --- Labels and datasets -------------------------------------------------------
def _subject_folder(tmp_path, synthetic_sequence, ids=("0000000001", "0000000002"),
                    labels_text=None):
    folder = tmp_path / "data1"
    for i in ids:
        write_sequence(synthetic_sequence, folder / f"{i}.txt")
    if labels_text is None:
        labels_text = "".join(f"{i},drinking water,\n" for i in ids)
    (folder / "activityLabel.txt").write_text(labels_text)
    return folder


def test_read_labels_tolerates_missing_comma_and_blank_lines(tmp_path, synthetic_sequence):
    folder = _subject_folder(tmp_path, synthetic_sequence,
                             labels_text="0000000001,drinking water,\n\n0000000002,cooking (chopping)\n\n")
    assert read_labels(folder) == {"0000000001": "drinking water", "0000000002": "cooking (chopping)"}


@pytest.mark.parametrize("text, line, words", [
    ("0000000001,drinking water,\n\n0000000002\n", 3, ["expected"]),
    ("0000000001,drinking water,extra,\n", 1, ["expected"]),
    ("0000000001,,\n", 1, ["expected"]),
    ("0000000001,drinking water,\n0000000002,juggling,\n", 2, ["unknown activity", "juggling"]),
    ("0000000001,drinking water,\n0000000002,drinking water,\n0000000003,drinking water,\n",
     3, ["0000000003.txt", "does not exist"]),
    ("0000000001,drinking water,\n0000000001,drinking water,\n", 2, ["twice"]),
    ("0000000001,drinking water,\n" + "9" * 400 + ",drinking water,\n", 2, ["400 characters", "at most 200"]),
])
def test_read_labels_errors_name_file_and_line(tmp_path, synthetic_sequence, text, line, words):
    folder = _subject_folder(tmp_path, synthetic_sequence, labels_text=text)
    with pytest.raises(Cad60FormatError) as info:
        read_labels(folder)
    assert str(info.value).startswith(f"{folder / 'activityLabel.txt'}, line {line}:")
    for word in words:
        assert word in str(info.value)


def test_read_labels_without_label_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="activityLabel.txt"):
        read_labels(tmp_path)


def test_unlabelled_sequence_file_is_reported(tmp_path, synthetic_sequence):
    folder = _subject_folder(tmp_path, synthetic_sequence,
                             labels_text="0000000001,drinking water,\n")  # 0000000002 not listed
    with pytest.warns(Cad60Warning, match="0000000002.txt"):
        seqs = read_dataset(tmp_path)
    assert [s.meta["id"] for s in seqs] == ["0000000001"]


def test_read_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_dataset(tmp_path / "nowhere")
    (tmp_path / "other").mkdir()
    with pytest.raises(FileNotFoundError, match="no subject folder"):
        read_dataset(tmp_path)


def test_write_dataset_then_read_dataset(tmp_path, synthetic_sequence):
    seqs = []
    for subject in ("data2", "data10", "data1"):
        for k, activity in enumerate(("talking on the phone", "cooking (stirring)")):
            seqs.append(Sequence(synthetic_sequence.positions, synthetic_sequence.confidence,
                                 activity=activity, meta={"id": f"00000000{k}{len(seqs)}", "subject": subject}))
    written = write_dataset(seqs, tmp_path / "export")
    assert len(written) == 6
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = read_dataset(tmp_path / "export")
    assert [s.meta["subject"] for s in back] == ["data1"] * 2 + ["data2"] * 2 + ["data10"] * 2
    assert [s.meta["id"] for s in back] == sorted(s.meta["id"] for s in back[:2]) + \
        sorted(s.meta["id"] for s in back[2:4]) + sorted(s.meta["id"] for s in back[4:])
    by_key = {(s.meta["subject"], s.meta["id"]): s for s in seqs}
    for s in back:
        ref = by_key[(s.meta["subject"], s.meta["id"])]
        assert s.activity == ref.activity
        assert np.abs(s.positions - ref.positions).max() <= 0.05e-3 + 1e-12
    assert back[0].meta["locations"] == ("bedroom", "living room", "office")
    assert read_dataset(tmp_path / "export", subjects=[10])[0].meta["subject"] == "data10"
    with pytest.raises(ValueError, match="data7"):
        read_dataset(tmp_path / "export", subjects=["data7"])


def test_write_dataset_rejects_bad_sequences(tmp_path, synthetic_sequence):
    seq = synthetic_sequence
    seq.meta["subject"] = "data1"
    with pytest.raises(ValueError, match="not a CAD-60 activity"):
        write_dataset([seq], tmp_path)  # activity "waving"
    seq.activity = "chopping"
    with pytest.raises(ValueError, match=r"use 'cooking \(chopping\)'"):
        write_dataset([seq], tmp_path)
    seq.activity = "cooking (chopping)"
    seq.meta["id"] = "../0000000001"
    with pytest.raises(ValueError, match="meta\\['id'\\]"):
        write_dataset([seq], tmp_path)
    assert not any(tmp_path.iterdir())


def test_default_data_dir_follows_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CAD60_DIR", str(tmp_path))
    assert default_data_dir() == tmp_path.resolve()
    monkeypatch.setenv("CAD60_DIR", str(tmp_path / "missing"))
    assert default_data_dir() is None


def test_locations_and_short_names_are_consistent():
    in_locations = {a for acts in LOCATIONS.values() for a in acts}
    assert in_locations == set(SHORT_NAMES) == set(ACTIVITIES)
    assert len(ACTIVITIES) == 12 and len(set(SHORT_NAMES.values())) == 12
    assert set(LOCATIONS) == {"bathroom", "bedroom", "kitchen", "living room", "office"}


# --- The real data ---------------------------------------------------------------
@pytest.fixture(scope="module")
def real_dataset(cad60_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every file of the real data is labelled
        return read_dataset(cad60_dir)


@pytest.mark.cad60
def test_real_dataset_counts(real_dataset):
    seqs = real_dataset
    assert len(seqs) == 60
    assert Counter(s.meta["subject"] for s in seqs) == {f"data{k}": 15 for k in range(1, 5)}
    assert sum(s.n_frames for s in seqs) == 68_928
    assert min(s.n_frames for s in seqs) == 147 and max(s.n_frames for s in seqs) == 1910
    assert {s.activity for s in seqs} == set(ACTIVITIES)
    keys = [(int(s.meta["subject"][4:]), s.meta["id"]) for s in seqs]
    assert keys == sorted(keys)
    for s in seqs:
        assert s.fps == 30.0 and s.meta["source"] == "cad60"
        assert s.meta["locations"] == tuple(loc for loc, a in LOCATIONS.items() if s.activity in a)
        np.testing.assert_array_equal(s.meta["frame_numbers"], np.arange(1, s.n_frames + 1))
        # metres: the person is 1.4 to 3.5 m from the camera
        assert 1.4 < s.positions[..., 2].min() and s.positions[..., 2].max() < 3.5


@pytest.mark.cad60
def test_every_location_activity_for_every_subject(real_dataset):
    present = {(s.meta["subject"], s.activity) for s in real_dataset}
    for location, activities in LOCATIONS.items():
        for subject in ("data1", "data2", "data3", "data4"):
            for activity in activities:
                assert (subject, activity) in present, (location, subject, activity)


@pytest.mark.cad60
def test_zero_confidence_frames_are_kept(real_dataset):
    conf = np.concatenate([s.confidence for s in real_dataset])
    pos = np.concatenate([s.positions for s in real_dataset])
    assert set(np.unique(conf)) == {0.0, 1.0}
    lost = conf == 0
    for joint in ("R_ELBOW", "R_HAND"):  # README: about 40% of frames
        assert 0.3 < lost[:, J[joint]].mean() < 0.5, joint
    for joint in ("NECK", "TORSO", "L_SHOULDER", "R_SHOULDER", "L_HIP", "R_HIP"):
        assert lost[:, J[joint]].mean() < 0.01, joint
    # the positions of lost joints are kept as the tracker wrote them: estimates
    # in front of the camera, not zeros
    assert lost.sum() > 90_000
    assert (np.abs(pos[lost]).sum(axis=1) > 0).all()
    assert (pos[lost][:, 2] > 1.4).all()


def test_column_layout_follows_the_readme():
    names = cad60.COLUMN_NAMES
    assert len(names) == N_COLUMNS == 171 and len(set(names)) == 171
    assert names[0] == "frame number"
    assert names[1] == "HEAD orientation R11" and names[9] == "HEAD orientation R33"
    assert names[10] == "HEAD orientation confidence"
    assert names[11:15] == ("HEAD x", "HEAD y", "HEAD z", "HEAD position confidence")
    assert names[11 + 14 * 10] == "R_KNEE x" and names[154] == "R_KNEE position confidence"
    assert names[155] == "L_HAND x" and names[158] == "L_HAND position confidence"
    assert names[170] == "R_FOOT position confidence"


@pytest.mark.cad60
def test_real_first_frame_values(cad60_dir):
    seq = read_sequence(cad60_dir / "data1" / "0512164529.txt")
    # 1,0.9951206446,-0.0551111847,...,1,23.8,488.7,2280.3,1,...
    np.testing.assert_allclose(seq.positions[0, J["HEAD"]], [0.0238, 0.4887, 2.2803], rtol=1e-12)
    assert seq.meta["orientation"][0, 0, 0, 1] == -0.0551111847
    assert seq.confidence[0, J["HEAD"]] == 1.0
    assert seq.meta["id"] == "0512164529" and not seq.activity  # no label given
    assert seq.n_frames == 1351 and seq.meta["end_newline"] is False


# --- issue 8: frame order, undecodable label files, short sequences -------------------
def test_frame_number_gaps_are_accepted(synthetic_sequence, tmp_path):
    lines = _frame_lines(synthetic_sequence, tmp_path)
    lines = [_set_field(line, 1, str(3 * i + 7)) for i, line in enumerate(lines)]  # dropped frames
    path = tmp_path / "gaps.txt"
    path.write_text("\n".join(lines + ["END"]))
    np.testing.assert_array_equal(read_sequence(path).meta["frame_numbers"], 3 * np.arange(len(lines)) + 7)


def test_write_refuses_frame_numbers_that_do_not_increase(synthetic_sequence, tmp_path):
    synthetic_sequence.meta["frame_numbers"] = np.r_[1, 2, 2, np.arange(4, synthetic_sequence.n_frames + 1)]
    with pytest.raises(ValueError, match="must increase"):
        write_sequence(synthetic_sequence, tmp_path / "x.txt")


@pytest.mark.parametrize("raw, line, words", [
    (b"0000000001,drinking water,\n0000000002,drink\xff\xfeing,\n", 2, ["column 17", "not UTF-8", "0xff"]),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", 1, ["not UTF-8", "0x89"]),
    (b"0000000001,drinking water,\n\x00\x00\x00\n", 2, ["NUL", "binary"]),
])
def test_undecodable_label_file_is_an_error(tmp_path, synthetic_sequence, raw, line, words):
    folder = _subject_folder(tmp_path, synthetic_sequence)
    (folder / "activityLabel.txt").write_bytes(raw)
    for strict in (True, False):
        with pytest.raises(Cad60FormatError) as info:
            read_labels(folder, strict=strict)
        message = str(info.value)
        assert message.startswith(f"{folder / 'activityLabel.txt'}, line {line}:"), message
        assert "\n" not in message
        for word in words:
            assert word in message, message


def test_label_file_with_utf8_bom_and_crlf(tmp_path, synthetic_sequence):
    folder = _subject_folder(tmp_path, synthetic_sequence)
    (folder / "activityLabel.txt").write_bytes(b"\xef\xbb\xbf0000000001,drinking water,\r\n"
                                               b"0000000002,drinking water,\r\n")
    assert read_labels(folder) == {"0000000001": "drinking water", "0000000002": "drinking water"}


def test_short_sequences_are_kept_and_counted_once_per_folder(tmp_path, synthetic_sequence):
    folder = tmp_path / "data1"
    ids = [f"{i:010d}" for i in range(1, 5)]
    lengths = [1, 5, cad60.MIN_FRAMES, 60]
    for seq_id, T in zip(ids, lengths):
        short = Sequence(synthetic_sequence.positions[:T], synthetic_sequence.confidence[:T], fps=30.0,
                         activity="drinking water", meta={"id": seq_id, "subject": "data1"})
        write_sequence(short, folder / f"{seq_id}.txt")
    (folder / "activityLabel.txt").write_text("".join(f"{i},drinking water,\n" for i in ids))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seqs = read_dataset(tmp_path)
    assert [s.n_frames for s in seqs] == lengths  # kept
    mine = [w for w in caught if issubclass(w.category, Cad60Warning)]
    assert len(mine) == 1, [str(w.message) for w in mine]
    message = str(mine[0].message)
    assert "2 sequences shorter than 30 frames" in message
    assert "0000000001.txt (1 frame)" in message and "0000000002.txt (5 frames)" in message
    assert "0000000003" not in message and "0000000004" not in message


def test_unlisted_files_are_counted_once_per_folder(tmp_path, synthetic_sequence):
    folder = _subject_folder(tmp_path, synthetic_sequence, ids=("0000000001", "0000000002", "0000000003"),
                             labels_text="0000000001,drinking water,\n")
    assert folder.name == "data1"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_dataset(tmp_path)
    mine = [str(w.message) for w in caught if issubclass(w.category, Cad60Warning)]
    assert len(mine) == 1 and "2 sequence files not listed" in mine[0], mine


@pytest.mark.parametrize("text, words", [
    ("wave\nwave\n", "line 2: activity 'wave' is declared twice"),
    ("wave,stir\n", "line 1: an activity name may not hold a comma"),
    ("# only a comment\n\n", "declares no activity"),
    (b"\xff\xfe", "not UTF-8"),
])
def test_bad_activity_sets_name_the_file_and_line(tmp_path, text, words):
    from recognizer.cad60 import ACTIVITY_SET_FILE, Cad60FormatError, read_activity_set

    path = tmp_path / ACTIVITY_SET_FILE
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(Cad60FormatError, match=words) as e:
        read_activity_set(tmp_path)
    assert ACTIVITY_SET_FILE in str(e.value)


def test_activity_set_comments_and_round_trip(tmp_path):
    from recognizer.cad60 import read_activity_set, write_activity_set

    assert read_activity_set(tmp_path) is None
    write_activity_set(tmp_path, ["wave", "stir", "wave"])
    assert read_activity_set(tmp_path) == ("wave", "stir")
    (tmp_path / "activities.txt").write_text("wave  # hands up\n\nstir\n")
    assert read_activity_set(tmp_path) == ("wave", "stir")
    with pytest.raises(ValueError, match="without commas"):
        write_activity_set(tmp_path, ["a,b"])


def test_gaps_in_frame_numbers_are_dropped_frames():
    from recognizer.cad60 import with_dropped_frames
    from recognizer.skeleton import Sequence

    T = 5
    pos = np.arange(T * 15 * 3, dtype=float).reshape(T, 15, 3)
    seq = Sequence(pos, np.ones((T, 15)), activity="wave",
                   meta={"id": "x", "frame_numbers": np.array([1, 2, 5, 6, 8]), "orientation": np.arange(T)})
    out = with_dropped_frames(seq, fps=15.0)
    assert out.fps == 15.0 and out.meta["dropped_frames"] == 3 and len(out.positions) == 8
    # frames 3, 4 repeat frame 2; frame 7 repeats frame 6
    assert [int(np.argwhere(np.all(pos == p, axis=(1, 2)))[0][0]) for p in out.positions] == [0, 1, 1, 1, 2, 3, 3, 4]
    assert out.meta["orientation"].tolist() == [0, 1, 1, 1, 2, 3, 3, 4]
    assert out.meta["frame_numbers"].tolist() == list(range(1, 9))
    same = with_dropped_frames(Sequence(pos, np.ones((T, 15)), activity="wave",
                                        meta={"frame_numbers": np.arange(10, 15)}))
    assert same.meta["dropped_frames"] == 0 and np.array_equal(same.positions, pos)
    with pytest.raises(ValueError, match="corrupt frame number"):
        with_dropped_frames(Sequence(pos, np.ones((T, 15)), activity="wave",
                                     meta={"id": "y", "frame_numbers": np.array([1, 2, 3, 4, 10**9])}))
    with pytest.raises(ValueError, match="fps"):
        with_dropped_frames(seq, fps=0)
