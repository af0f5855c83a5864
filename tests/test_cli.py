"""The recognizer CLI end to end on a small CAD-60-format folder written by the writer."""

import json

import pytest

from recognizer.cad60 import write_dataset
from recognizer.cli import main
from synthetic import make_dataset, write_cad60_like


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    # CAD-60 activity names, so the folder reads like the real dataset
    return write_cad60_like(tmp_path_factory.mktemp("cad60like"), n_frames=240)


def test_train_then_predict(folder, tmp_path, capsys):
    model = tmp_path / "m.npz"
    assert main(["train", "--data", str(folder), "--out", str(model), "--approach", "2"]) == 0
    out = tmp_path / "pred.json"
    assert main(["predict", "--model", str(model), "--data", str(folder), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["written_by"] == "recognizer predict"
    rows = report["sequences"]
    assert len(rows) == 6 and all(r["windows"] for r in rows)
    assert sum(r["predicted"] == r["true"] for r in rows) >= 5  # training data: near perfect


def test_errors_are_one_line_and_nonzero(tmp_path, capsys):
    assert main(["predict", "--model", str(tmp_path / "missing.npz"), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.npz" in err[0]


def test_bad_e_min_is_rejected(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--data", ".", "--e-min", "-1"])


def test_train_accepts_own_activity_names(tmp_path):
    seqs = make_dataset(subjects=("data1", "data2"), activities=("wave", "still"), n_frames=200)
    for i, s in enumerate(seqs):
        s.meta["id"] = f"{2000000000 + i:010d}"
    write_dataset(seqs, tmp_path / "own", strict=False)
    model = tmp_path / "own.npz"
    assert main(["train", "--data", str(tmp_path / "own"), "--out", str(model)]) == 0
    assert main(["predict", "--model", str(model), "--data", str(tmp_path / "own" / "data1")]) == 0


def test_warnings_are_one_line(folder, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    first = sorted((copy / "data1").glob("1*.txt"))[0]
    shutil.copy(first, copy / "data1" / "0000000042.txt")           # a file the label file does not list
    model = tmp_path / "m.npz"
    assert main(["train", "--data", str(folder), "--out", str(model)]) == 0
    capsys.readouterr()
    assert main(["predict", "--model", str(model), "--data", str(copy)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"recognizer predict: warning: {copy / 'data1'}: 1 sequence file not listed in "
                   "activityLabel.txt, skipped: 0000000042.txt"], err


def test_train_reports_kernels_windows_and_fit(folder, tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(folder), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "preparing the numba kernels" in cap.err and "kernels ready in" in cap.err
    assert "fitting 100 trees on" in cap.err and "windows" in cap.out
    assert main(["train", "--data", str(folder), "--out", str(out), "--force", "--quiet"]) == 0
    assert "kernels" not in capsys.readouterr().err


def test_evaluate_any_dataset_with_its_declared_activities(tmp_path, capsys):
    """Own activity names: write_dataset(strict=False) declares them in activities.txt, the strict
    reader checks labels against that set, and evaluate picks leave-one-subject-out by itself."""
    from recognizer.cad60 import ACTIVITY_SET_FILE, read_activity_set, read_dataset

    seqs = make_dataset(subjects=("data1", "data2", "data3"), activities=("wave", "stir", "still"), n_frames=200)
    for i, s in enumerate(seqs):
        s.meta["id"] = f"{4000000000 + i:010d}"
    write_dataset(seqs, tmp_path / "own", strict=False)
    assert read_activity_set(tmp_path / "own") == ("still", "stir", "wave")
    assert {s.activity for s in read_dataset(tmp_path / "own")} == {"wave", "stir", "still"}      # strict
    assert main(["evaluate", "--data", str(tmp_path / "own"), "--approach", "2", "--json",
                 str(tmp_path / "r.json")]) == 0
    cap = capsys.readouterr()
    assert "protocol loso" in cap.err and "3 activities in one problem" in cap.out
    assert "no seed figures" in cap.out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["protocol"] == "loso" and list(report["locations"]) == ["all activities"]
    assert main(["evaluate", "--data", str(tmp_path / "own"), "--protocol", "locations"]) == 2
    assert "use --protocol loso" in capsys.readouterr().err
    # a label outside the declared set is refused, naming the file and the set
    (tmp_path / "own" / ACTIVITY_SET_FILE).write_text("wave\nstir\n")
    assert main(["evaluate", "--data", str(tmp_path / "own")]) == 2
    err = capsys.readouterr().err
    assert "unknown activity 'still'" in err and "declared in activities.txt" in err
    assert main(["evaluate", "--data", str(tmp_path / "own"), "--no-strict", "--approach", "2"]) == 0


def test_cad60_folder_keeps_the_location_protocol(folder, capsys):
    assert main(["evaluate", "--data", str(folder), "--approach", "2", "--protocol", "loso", "--quiet"]) == 0
    assert "3 activities in one problem" in capsys.readouterr().out


def test_evaluate_fps_and_short_policy(tmp_path, capsys):
    seqs = make_dataset(subjects=("data1", "data2", "data3"), activities=("wave", "stir", "still"), n_frames=200)
    for i, s in enumerate(seqs):
        s.meta["id"] = f"{5000000000 + i:010d}"
    write_dataset(seqs, tmp_path / "own", strict=False)
    # drop frames 50-59 of one file: its frame numbers now jump (a tracker that skipped 10 frames)
    f = tmp_path / "own" / "data1" / f"{seqs[0].meta['id']}.txt"
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines[:50] + lines[60:]) + "\n")
    out = tmp_path / "r.json"
    assert main(["evaluate", "--data", str(tmp_path / "own"), "--approach", "2", "--fps", "15",
                 "--short", "drop", "--json", str(out)]) == 0
    assert "10 dropped frames in 1 sequences" in capsys.readouterr().err
    r = json.loads(out.read_text())
    assert r["fps"] == 15.0 and r["dropped_frames"] == {"total": 10, "sequences": 1}
    assert r["short_policy"] == "drop" and isinstance(r["short_sequences"], list)
    with pytest.raises(SystemExit):
        main(["evaluate", "--data", str(tmp_path / "own"), "--fps", "-3"])


def test_python_dash_m_runs_both_command_lines():
    import subprocess
    import sys

    for package in ("recognizer", "harsim"):
        out = subprocess.run([sys.executable, "-m", package, "--version"], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        assert out.stdout.startswith(package)


def test_both_command_lines_share_one_exit_code_convention(capsys):
    from harsim.cli import main as harsim_main
    from recognizer.exits import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK

    assert (EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT) == (0, 1, 2)
    assert harsim_main(["no-such-command"]) == EXIT_BAD_INPUT            # as argparse's unknown choice
    assert "unknown command 'no-such-command'" in capsys.readouterr().err
    assert harsim_main([]) == EXIT_BAD_INPUT and harsim_main(["--help"]) == EXIT_OK
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == EXIT_BAD_INPUT
