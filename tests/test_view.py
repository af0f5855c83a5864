"""harsim view: Rerun recordings (issue 10). Needs the optional extra `viz` (rerun-sdk); skips without it."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harsim.studies.view import _change_events, confidence_colors, main_view
from recognizer.stream import Track
from tests.synthetic import make_sequence, write_cad60_like


def test_confidence_colors_and_change_events_without_rerun():
    c = confidence_colors(np.array([1.0, 0.5, 0.0, 0.8]))
    assert c.shape == (4, 4) and c.dtype == np.uint8
    assert tuple(c[0]) == tuple(c[3]) != tuple(c[1]) != tuple(c[2])
    idx, names = _change_events(np.array(["a", "a", "b", "b", "a"], dtype=object))
    assert list(idx) == [0, 2, 4] and names == ["a", "b", "a"]


def _rerun_cli():
    pytest.importorskip("rerun", reason="harsim view needs the extra viz (pip install -e '.[viz]')")
    exe = str(Path(sys.executable).parent / "rerun")      # the venv's console script, else PATH's
    if not Path(exe).exists():
        exe = shutil.which("rerun") or ""
    if not exe or not Path(exe).exists():
        pytest.skip("the rerun command is not installed")
    return exe


def _print(exe, path) -> str:
    out = subprocess.run([exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout + out.stderr


def test_record_holds_skeleton_answers_shares_and_alarms(tmp_path):
    exe = _rerun_cli()
    from harsim.studies.stream_eval import FallEvent
    from harsim.studies.view import record

    seq = make_sequence("wave", "s1", seed=0, n_frames=90)
    seq.labels[45:] = "still"
    T = seq.n_frames
    label = np.zeros(T, np.int16)
    label[:10] = -1
    label[50:] = 1
    fall = np.zeros(T, np.int8)
    fall[60:70] = 1
    fall[70:] = 2
    track = Track(classes=("wave", "still"), times=np.arange(T) / 30.0, label=label,
                  shares=np.tile(np.float32([0.7, 0.3]), (T, 1)), new=np.zeros(T, bool),
                  since=np.zeros(T, np.float32), fall=fall, armed=np.ones(T, bool))
    out = record(seq, tmp_path / "a.rrd", track=track, key_poses=np.array([5, 40]),
                 falls=[FallEvent(55, 90, 58, "falling")], title="test")
    assert out.is_file() and not list(tmp_path.glob(".*.tmp"))
    verify = subprocess.run([exe, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    text = _print(exe, out)
    for entity in ("/world/skeleton/joints", "/world/skeleton/bones", "/world/kinect", "/activity/true",
                   "/activity/recognized", "/shares/wave", "/shares/still", "/events/alarms", "/events/key_poses",
                   "/events/falls"):
        assert entity in text, entity
    assert "with 90 rows" in text                      # one row per frame for the skeleton
    with pytest.raises(ValueError, match=".rrd"):
        record(seq, tmp_path / "a.mp4")


def test_view_command_on_a_cad60_layout_folder(tmp_path, capsys):
    exe = _rerun_cli()
    data = write_cad60_like(tmp_path / "data", n_frames=120)
    out = tmp_path / "v.rrd"
    assert main_view([str(data), "--sequence", "1000000000", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert "/world/skeleton/joints" in _print(exe, out)
    assert main_view([str(data), "--sequence", "nope", "--out", str(out)]) == 2
    assert "no sequence 'nope'" in capsys.readouterr().err
    (tmp_path / "notes.rrd").write_text("my notes")
    assert main_view([str(data), "--sequence", "1000000000", "--out", str(tmp_path / "notes.rrd")]) == 2
    assert "not a Rerun recording" in capsys.readouterr().err


def test_view_arguments_are_checked(capsys):
    assert main_view(["--out", "x.rrd"]) == 2
    assert "either DATASET --sequence ID or --scenario SEED" in capsys.readouterr().err
    assert main_view(["somewhere", "--out", "x.rrd"]) == 2
    assert "needs --sequence" in capsys.readouterr().err
