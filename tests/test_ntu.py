"""The NTU RGB+D reader (recognizer.ntu) and `recognizer import-ntu` (issue 10).

Files here are written in the format of the dataset authors' read_skeleton_file.m
from known arrays. The real sample S001C001P001R001A001.skeleton (103 frames, one
body; MMAction2 ships it in tools/data/skeleton) is read when NTU_SAMPLE names it,
and the test skips otherwise: NTU RGB+D's terms do not allow redistributing it here.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from recognizer import ntu
from recognizer.cli import main as recognizer_main
from recognizer.skeleton import J
from tests.synthetic import make_sequence

# OpenNI joint -> where its Kinect v2 counterpart goes when a 15-joint sequence is written as 25 joints.
_FROM = {"Head": "HEAD", "SpineMid": "TORSO", "ShoulderLeft": "L_SHOULDER", "ElbowLeft": "L_ELBOW",
         "HandLeft": "L_HAND", "ShoulderRight": "R_SHOULDER", "ElbowRight": "R_ELBOW", "HandRight": "R_HAND",
         "HipLeft": "L_HIP", "KneeLeft": "L_KNEE", "FootLeft": "L_FOOT", "HipRight": "R_HIP",
         "KneeRight": "R_KNEE", "FootRight": "R_FOOT"}


def kinect25(positions: np.ndarray) -> np.ndarray:
    """(T, 25, 3) Kinect v2 joints from OpenNI positions (T, 15, 3); unused joints near their neighbours."""
    out = np.zeros((positions.shape[0], 25, 3))
    for name, src in _FROM.items():
        out[:, ntu._K[name]] = positions[:, J[src]]
    k = ntu._K
    out[:, k["SpineBase"]] = (positions[:, J["L_HIP"]] + positions[:, J["R_HIP"]]) / 2
    out[:, k["SpineShoulder"]] = positions[:, J["NECK"]]
    out[:, k["Neck"]] = positions[:, J["NECK"]] + [0, 0.1, 0]
    for side in ("Left", "Right"):
        s = "L_" if side == "Left" else "R_"
        for extra, src in (("Wrist", "HAND"), ("HandTip", "HAND"), ("Thumb", "HAND"), ("Ankle", "FOOT")):
            out[:, k[extra + side]] = positions[:, J[s + src]] + [0, 0.02, 0]
    return out


def write_skeleton(path, n_frames, bodies):
    """bodies: list of (body_id, frames, xyz (n, 25, 3), state (n, 25)). The authors' text layout."""
    lines = [str(n_frames)]
    for t in range(n_frames):
        present = [(bid, list(fr).index(t), xyz, st) for bid, fr, xyz, st in bodies if t in list(fr)]
        lines.append(str(len(present)))
        for bid, i, xyz, st in present:
            lines.append(f"{bid} 0 1 1 1 1 0 0.01 0.02 2")
            lines.append("25")
            for j in range(25):
                x, y, z = xyz[i, j]
                lines.append(f"{x:.7g} {y:.7g} {z:.7g} 250.1 190.2 1000.3 500.4 0.5 0.1 0.2 0.3 {int(st[i, j])}")
    Path(path).write_text("\r\n".join(lines) + "\r\n")      # the dataset's files end lines with CRLF
    return Path(path)


def test_one_body_round_trip_and_joint_map(tmp_path):
    seq = make_sequence("wave", "s1", seed=1, n_frames=40)
    xyz = kinect25(seq.positions)
    state = np.full((40, 25), 2)
    state[5, ntu._K["HandLeft"]] = 1
    state[6, ntu._K["ShoulderRight"]] = 0
    path = write_skeleton(tmp_path / "S001C002P003R001A023.skeleton", 40, [("7201", range(40), xyz, state)])
    sk = ntu.read_skeleton_file(path)
    assert sk.n_frames == 40 and len(sk.bodies) == 1
    assert np.allclose(sk.bodies[0].xyz, xyz, atol=1e-6) and np.array_equal(sk.bodies[0].state, state)
    got = ntu.read_sequence(path)
    assert got.activity == "hand waving" and got.meta["subject"] == "P003" and got.meta["camera"] == 2
    others = [j for j in range(15) if j != J["NECK"]]
    assert np.allclose(got.positions[:, others], seq.positions[:, others], atol=1e-6)
    mid = (seq.positions[:, J["L_SHOULDER"]] + seq.positions[:, J["R_SHOULDER"]]) / 2
    assert np.allclose(got.positions[:, J["NECK"]], mid, atol=1e-6)    # NiTE's neck: between the shoulders
    assert got.confidence[5, J["L_HAND"]] == 0.5 and got.confidence[6, J["R_SHOULDER"]] == 0.0
    assert got.confidence[6, J["NECK"]] == 0.0     # the mean of both shoulders: the smaller confidence
    assert np.isclose(got.confidence.sum(), 15 * 40 - 0.5 - 2)
    assert list(got.meta["frame_numbers"]) == list(range(1, 41))


def test_main_body_gaps_and_span(tmp_path):
    a = kinect25(make_sequence("wave", "s1", seed=2, n_frames=30).positions)
    b = kinect25(make_sequence("still", "s2", seed=3, n_frames=30).positions) + [0.5, 0, 0]
    frames_a = [t for t in range(3, 30) if t not in (10, 11)]     # present on 25 frames, two missing inside
    frames_b = list(range(0, 12))
    path = write_skeleton(tmp_path / "S002C001P001R002A050.skeleton", 30,
                          [("1", frames_a, a[frames_a], np.full((len(frames_a), 25), 2)),
                           ("2", frames_b, b[frames_b], np.full((12, 25), 2))])
    sk = ntu.read_skeleton_file(path)
    assert [bd.body_id for bd in sk.bodies] == ["2", "1"]           # first appearance order
    assert sk.main_body().body_id == "1"                             # on most frames
    seq = ntu.body_sequence(sk)
    assert seq.n_frames == 27 and list(seq.meta["frame_numbers"][[0, -1]]) == [4, 30]
    assert seq.meta["missing_frames"] == 2 and seq.meta["bodies"] == 2
    lost = seq.confidence[[10 - 3, 11 - 3]]
    assert (lost == 0).all()
    assert np.allclose(seq.positions[10 - 3], seq.positions[9 - 3])  # the last pose repeated
    other = ntu.body_sequence(sk, sk.bodies[0])
    assert other.n_frames == 12 and other.meta["body_id"] == "2"
    # a tie on frames goes to the body that moves more
    path2 = write_skeleton(tmp_path / "S002C001P001R002A051.skeleton", 30,
                           [("1", range(30), b, np.full((30, 25), 2)), ("2", range(30), a, np.full((30, 25), 2))])
    sk2 = ntu.read_skeleton_file(path2)
    assert sk2.main_body().body_id == "2" and sk2.bodies[1].motion > sk2.bodies[0].motion


@pytest.mark.parametrize("edit, match", [
    (lambda L: L[:10], "ends early"),
    (lambda L: L[:4] + ["1 2 3"] + L[5:], "line 5: expected joint 1 of frame 1"),
    (lambda L: L[:4] + ["1 2 x 4 5 6 7 8 9 10 11 2"] + L[5:], "line 5: a joint value is not a number"),
    (lambda L: L[:4] + ["1 2 nan 4 5 6 7 8 9 10 11 2"] + L[5:], "line 5: a joint value is not finite"),
    (lambda L: L[:4] + ["1 2 3 4 5 6 7 8 9 10 11 3"] + L[5:], "trackingState must be 0, 1 or 2"),
    (lambda L: L[:3] + ["24"] + L[4:], "line 4: a Kinect v2 body has 25 joints"),
    (lambda L: ["two"] + L[1:], "line 1: the frame count must be an integer"),
    (lambda L: L + ["5"], "text after the last of the 2 frames"),
    (lambda L: ["2", "2"] + L[2:29] + L[2:29] + L[29:], "body 9 appears twice in frame 1"),
])
def test_bad_files_name_file_and_line(tmp_path, edit, match):
    xyz = kinect25(make_sequence("still", "s1", seed=4, n_frames=2).positions)
    good = write_skeleton(tmp_path / "S001C001P001R001A001.skeleton", 2, [("9", range(2), xyz, np.full((2, 25), 2))])
    lines = good.read_bytes().decode().split("\r\n")[:-1]
    bad = tmp_path / "S001C001P001R001A002.skeleton"
    bad.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(ntu.NtuFormatError, match=match) as info:
        ntu.read_skeleton_file(bad)
    assert str(bad) in str(info.value)


def test_binary_and_empty_files(tmp_path):
    bad = tmp_path / "S001C001P001R001A001.skeleton"
    bad.write_bytes(b"2\n\xff\xfe\n")
    with pytest.raises(ntu.NtuFormatError, match="not a text"):
        ntu.read_skeleton_file(bad)
    empty = tmp_path / "S001C001P002R001A001.skeleton"
    empty.write_text("3\n0\n0\n0\n")
    with pytest.raises(ntu.NtuFormatError, match="no body is tracked"):
        ntu.read_sequence(empty)


def test_names_and_standard_splits():
    assert ntu.parse_name("S017C003P020R002A060.skeleton") == {
        "setup": 17, "camera": 3, "subject": 20, "replication": 2, "action": 60}
    assert ntu.NTU_ACTIONS[0] == "drink water" and ntu.NTU_ACTIONS[42] == "falling"
    assert ntu.NTU_ACTIONS[119].startswith("finger-guessing game")
    for bad in ("S001C001P001R001.skeleton", "S001C001P001R001A121.skeleton"):
        with pytest.raises(ValueError, match="NTU"):
            ntu.parse_name(bad)
    assert ntu.split_of("S001C001P001R001A001") == "train"
    assert ntu.split_of("S001C001P003R001A001") == "test"
    assert ntu.split_of("S018C001P045R001A001", "xsub60") == "test"
    assert ntu.split_of("S018C001P045R001A001", "xsub120") == "train"
    assert ntu.split_of("S001C001P003R001A001", "xview") == "test"
    assert ntu.split_of("S001C002P003R001A001", "xview") == "train"
    assert ntu.split_of("S002C001P003R001A001", "xset") == "train"
    assert len(ntu.XSUB_TRAIN_SUBJECTS_60) == 20 and len(ntu.XSUB_TRAIN_SUBJECTS_120) == 53
    with pytest.raises(ValueError, match="benchmark"):
        ntu.split_of("S001C001P001R001A001", "xsub")


@pytest.mark.skipif(not os.environ.get("NTU_SAMPLE"), reason="set NTU_SAMPLE to a real NTU RGB+D .skeleton file "
                    "(e.g. MMAction2's tools/data/skeleton/S001C001P001R001A001.skeleton) to read it")
def test_real_sample_file():
    path = Path(os.environ["NTU_SAMPLE"])
    seq = ntu.read_sequence(path)
    assert seq.n_frames > 10 and seq.meta["subject"].startswith("P")
    left, right = seq.positions[:, J["L_SHOULDER"], 0], seq.positions[:, J["R_SHOULDER"], 0]
    assert np.median(left - right) < 0            # the OpenNI side convention (CAD-60's)
    bone = np.median(np.linalg.norm(seq.positions[:, J["L_KNEE"]] - seq.positions[:, J["L_FOOT"]], axis=1))
    assert 0.25 < bone < 0.5


def _ntu_folder(root, subjects=(1, 2, 3, 4), actions=(23, 43), n_frames=150):
    """A folder of NTU files: 'hand waving' and 'falling' played by the synthetic wave / still motions."""
    root.mkdir()
    motion = {23: "wave", 43: "drink"}
    for s in subjects:
        for a in actions:
            for r in (1, 2):
                seq = make_sequence(motion[a], f"p{s}", seed=100 * s + 10 * a + r, n_frames=n_frames)
                write_skeleton(root / f"S001C001P{s:03d}R{r:03d}A{a:03d}.skeleton", n_frames,
                               [("72057594037931101", range(n_frames), kinect25(seq.positions),
                                 np.full((n_frames, 25), 2))])
    (root / "S001C001P001R003A023.skeleton").write_text("2\n0\n0\n")     # no body: reported, not dropped silently
    return root


def test_import_ntu_then_evaluate_the_standard_split(tmp_path, capsys):
    src = _ntu_folder(tmp_path / "ntu")
    out = tmp_path / "cad60"
    assert recognizer_main(["import-ntu", str(src), "--out", str(out), "--split", "xsub60", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "1 files with no tracked body skipped: S001C001P001R003A023.skeleton" in err
    assert (out / "split.txt").read_text().split("\n")[1:3] == ["P001", "P002"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["P001", "P002", "P003", "P004"]
    report = tmp_path / "eval.json"
    assert recognizer_main(["evaluate", "--data", str(out), "--json", str(report)]) == 0
    err = capsys.readouterr().err
    assert "protocol split" in err and "chosen from split.txt" in err
    result = json.loads(report.read_text())
    assert result["protocol"] == "split" and result["folds"] == {"test": ["P003"]}   # P004 trains in xsub60
    assert set(result["locations"]["all activities"]["activities"]) == {"hand waving", "falling"}
    assert result["overall"]["recall"] > 0.5
    loso = tmp_path / "loso.json"
    assert recognizer_main(["evaluate", "--data", str(out), "--quiet", "--protocol", "loso", "--json", str(loso)]) == 0
    assert len(json.loads(loso.read_text())["folds"]) == 4


def test_import_ntu_actions_and_split_errors(tmp_path, capsys):
    src = _ntu_folder(tmp_path / "ntu", subjects=(1, 3))
    out = tmp_path / "cad60"
    one = tmp_path / "one"
    assert recognizer_main(["import-ntu", str(src), "--out", str(one), "--actions", "23", "--quiet"]) == 0
    from recognizer.cad60 import read_dataset

    assert {q.activity for q in read_dataset(one)} == {"hand waving"}
    assert recognizer_main(["import-ntu", str(src), "--out", str(out), "--actions", "23,43", "--quiet"]) == 0
    assert recognizer_main(["evaluate", "--data", str(out), "--protocol", "split", "--quiet"]) == 2
    assert "split.txt does not exist" in capsys.readouterr().err
    (out / "split.txt").write_text("P001\nP009\n")
    assert recognizer_main(["evaluate", "--data", str(out), "--quiet"]) == 2
    assert "training subjects ['P009'] have no sequence" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recognizer_main(["import-ntu", str(src), "--out", str(tmp_path / "x"), "--actions", "0-3"])
    assert "action numbers lie in 1-120" in capsys.readouterr().err


def test_an_ntu_import_is_a_source_of_real_motion_for_harsim(tmp_path):
    # harsim robustness --data / recipes' sources.cad60 read the folder's own activity set (activities.txt)
    from harsim.datasets.generate import discover_sources
    from harsim.datasets.recipe import load_recipe

    src = _ntu_folder(tmp_path / "ntu", subjects=(1, 2))
    out = tmp_path / "cad60"
    assert recognizer_main(["import-ntu", str(src), "--out", str(out), "--quiet"]) == 0
    root = Path(__file__).resolve().parent.parent
    recipe = load_recipe(root / "datasets" / "cad60-robustness.toml", cad60=out)
    found = discover_sources(recipe)
    assert sorted(found) == ["falling", "hand waving"]
    assert len(found["hand waving"]) == 4 and found["hand waving"][0].startswith("cad60:P001/")
