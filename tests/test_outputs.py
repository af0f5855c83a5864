"""Outputs never clobber (issue 8): every writing command refuses a target it did not write unless --force,
rewrites its own output, checks before the work, and reports path errors in one line."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from recognizer import outputs
from recognizer.files import OutputExistsError, check_output
from recognizer.cad60 import LOCATIONS
from recognizer.cli import main as recognizer_main
from synthetic import write_cad60_like

FOREIGN = b"my own notes, not written by harsim\n"
SMOKE = "datasets/smoke.toml"


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A small CAD-60-layout folder: the three bathroom activities of two subjects."""
    return write_cad60_like(tmp_path_factory.mktemp("cad60like"), n_frames=150)


def foreign(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(FOREIGN)
    return path


def assert_refused(capsys, code, expected_code, path):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == expected_code, err
    assert len(err) == 1, err
    assert str(path) in err[0] and "--force" in err[0], err[0]
    assert path.read_bytes() == FOREIGN                       # untouched


# --------------------------------------------------------------------------- the markers
def test_json_marker_and_legacy_keys(tmp_path):
    p = tmp_path / "r.json"
    p.write_text(json.dumps(outputs.marked({"a": 1, "written_by": "old"}, "harsim x")))
    assert json.loads(p.read_text()) == {"written_by": "harsim x", "a": 1}
    assert outputs.json_ours("harsim x")(p) and not outputs.json_ours("harsim y")(p)
    p.write_text(json.dumps({"rows": [], "factor": "noise"}))              # before the marker existed
    assert outputs.json_ours("harsim x", ("rows", "factor"))(p)
    assert not outputs.json_ours("harsim x", ("rows", "levels"))(p)
    assert not outputs.json_ours("harsim x")(p)
    for text in ("[1, 2]", "not json", ""):
        p.write_text(text)
        assert not outputs.json_ours("harsim x", ("rows",))(p)


def test_png_marker_through_save_figure(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from recognizer.evaluate import save_figure

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    p = save_figure(fig, tmp_path / "f.png", written_by="recognizer evaluate")
    assert outputs.png_text(p)["written_by"] == "recognizer evaluate"
    assert outputs.png_ours("recognizer evaluate")(p) and not outputs.png_ours("harsim demo")(p)
    fig, ax = plt.subplots()
    legacy = save_figure(fig, tmp_path / "legacy.png")                     # matplotlib, no marker
    assert outputs.png_ours("recognizer evaluate")(legacy)
    assert not outputs.png_ours("recognizer evaluate", legacy=False)(legacy)
    other = tmp_path / "photo.png"
    cv2.imwrite(str(other), np.zeros((4, 4, 3), np.uint8))                 # not matplotlib, no marker
    assert not outputs.png_ours("recognizer evaluate")(other)
    assert not outputs.png_ours("recognizer evaluate")(foreign(tmp_path / "x.png"))


def test_npz_keys_are_read_from_the_zip_directory(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, model_format_version=np.array(2), x=np.zeros(3))
    assert outputs.npz_ours(["model_format_version"])(p)
    assert not outputs.npz_ours(["format_version", "Q"])(p)
    assert not outputs.npz_ours(["model_format_version"])(foreign(tmp_path / "b.npz"))


@pytest.mark.parametrize("suffix", [".mp4", ".avi"])
def test_video_marker_keeps_the_video_readable(tmp_path, suffix):
    from harsim.envs.render import check_video_target, write_video

    frames = [np.full((32, 48, 3), 40 * i, np.uint8) for i in range(4)]
    path = write_video(frames, tmp_path / f"clip{suffix}", fps=10)
    assert outputs.video_ours("harsim render")(path) and not outputs.video_ours("harsim demo")(path)
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 4
    check_video_target(path)                                              # its own: may be rewritten
    write_video(frames[:2], path, fps=10, force=False)
    bad = foreign(tmp_path / f"mine{suffix}")
    with pytest.raises(OutputExistsError, match="--force"):
        write_video(frames, bad, force=False)
    assert bad.read_bytes() == FOREIGN


def test_png_frame_folders(tmp_path):
    from harsim.envs.render import check_video_target, frames_folder_ours, write_video

    frames = [np.full((16, 16, 3), 9, np.uint8)] * 3
    out = write_video(frames, str(tmp_path / "frames") + "/")
    assert frames_folder_ours(out)
    np.testing.assert_array_equal(cv2.imread(str(out / "frame_00001.png")), frames[1])
    assert outputs.png_text(out / "frame_00000.png")["written_by"] == "harsim render"
    write_video(frames[:1], str(out) + "/", force=False)                  # rewriting its own folder
    assert sorted(p.name for p in out.iterdir()) == ["frame_00000.png"]
    foreign(out / "notes.txt")
    with pytest.raises(OutputExistsError):
        check_video_target(str(out) + "/")


def test_robustness_targets(tmp_path):
    from harsim.studies.robustness import check_targets, write_csv

    out = tmp_path / "rob"
    write_csv([], out / "robustness.csv")
    (out / "robustness.json").write_text(json.dumps(outputs.marked({}, "harsim robustness")))
    foreign(out / "unrelated.txt")                                        # other files do not block
    check_targets(out)
    foreign(out / "robustness.png")
    with pytest.raises(OutputExistsError, match="robustness.png"):
        check_targets(out)
    check_targets(out, plot=False)
    check_targets(out, force=True)


def test_agent_targets(tmp_path):
    from harsim.agents.agents import TabularAgent, check_agent_target

    agent = TabularAgent(["a", "b"], seed=0)
    path = agent.save(tmp_path / "agent.npz")
    check_agent_target(path, "tabular")
    with pytest.raises(OutputExistsError):
        check_agent_target(foreign(tmp_path / "x.npz"), "tabular")
    with pytest.raises(OutputExistsError):
        check_agent_target(foreign(tmp_path / "p.zip"), "dqn")            # no description beside it
    (tmp_path / "q.zip.json").write_text(json.dumps({"format": 1, "algo": "dqn"}))
    foreign(tmp_path / "q.zip")
    check_agent_target(tmp_path / "q.zip", "dqn")
    foreign(tmp_path / "r.zip.json")
    with pytest.raises(OutputExistsError, match="r.zip.json"):
        check_agent_target(tmp_path / "r.zip", "ppo")


# --------------------------------------------------------------------------- recognizer commands
def test_recognizer_train_refuses_a_foreign_file_and_rewrites_its_own(folder, tmp_path, capsys):
    bad = foreign(tmp_path / "notes.npz")
    assert_refused(capsys, recognizer_main(["train", "--data", str(folder), "--out", str(bad)]), 2, bad)
    model = tmp_path / "m.npz"
    for _ in range(2):
        assert recognizer_main(["train", "--data", str(folder), "--out", str(model)]) == 0
    assert recognizer_main(["train", "--data", str(folder), "--out", str(bad), "--force"]) == 0
    assert outputs.npz_ours(["model_format_version"])(bad)
    js = tmp_path / "pred.json"
    for _ in range(2):
        assert recognizer_main(["predict", "--model", str(model), "--data", str(folder), "--json", str(js)]) == 0
    report = json.loads(js.read_text())
    assert report["written_by"] == "recognizer predict" and len(report["sequences"]) == 6
    capsys.readouterr()
    bad = foreign(tmp_path / "p.json")
    assert_refused(capsys, recognizer_main(["predict", "--model", str(model), "--data", str(folder),
                                            "--json", str(bad)]), 2, bad)


@pytest.mark.parametrize("target", ["json", "plots"])
def test_recognizer_evaluate_checks_before_reading_the_data(tmp_path, capsys, target):
    if target == "json":
        bad = foreign(tmp_path / "r.json")
        args = ["--json", str(bad)]
    else:
        bad = foreign(tmp_path / "plots" / "confusion-approach2-de-forest-bathroom.png")
        args = ["--plots", str(tmp_path / "plots")]
    code = recognizer_main(["evaluate", "--data", str(tmp_path / "nowhere"), *args])   # no data: checked first
    assert_refused(capsys, code, 2, bad)


@pytest.mark.parametrize("make_target, words", [
    (lambda t: foreign(t / "afile") / "m.npz", "is a file, not a folder"),
    (lambda t: (t / "adir").mkdir() or t / "adir", "is a folder"),
])
def test_path_errors_are_one_line(folder, tmp_path, capsys, make_target, words):
    out = make_target(tmp_path)
    assert recognizer_main(["train", "--data", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_evaluate_explains_missing_activities_instead_of_nan(folder, tmp_path, capsys):
    from recognizer.cad60 import read_dataset
    from recognizer.evaluate import EvalConfig, evaluate_cad60

    assert recognizer_main(["evaluate", "--data", str(folder), "--quiet"]) == 2
    err = capsys.readouterr()
    lines = err.err.strip().splitlines()
    assert len(lines) == 1 and "location 'bedroom'" in lines[0] and "'talking on the phone'" in lines[0], lines
    assert "nan" not in err.out
    seqs = [s for s in read_dataset(folder) if s.activity != "wearing contact lenses"]
    with pytest.raises(ValueError, match=r"location 'bathroom': no sequences of \['wearing contact lenses'\]"):
        evaluate_cad60(seqs, EvalConfig(), locations={"bathroom": LOCATIONS["bathroom"]})
    one = [s for s in read_dataset(folder) if not (s.activity == "brushing teeth" and s.meta["subject"] == "data2")]
    with pytest.raises(ValueError, match="brushing teeth \\(only data1\\)"):
        evaluate_cad60(one, EvalConfig(), locations={"bathroom": LOCATIONS["bathroom"]})


# --------------------------------------------------------------------------- harsim commands (refused up front)
def test_harsim_commands_refuse_foreign_targets_before_the_work(tmp_path, capsys, monkeypatch):
    from harsim.agents.agents import main_evaluate_agent, main_train_agent
    from harsim.datasets.augment import main_evaluate
    from harsim.studies.demo import main_demo
    from harsim.studies.fall_fit import main as fall_fit_main
    from harsim.studies.robustness import main_robustness
    from harsim.studies.stream_eval import main_stream_eval

    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    bad = foreign(tmp_path / "r.json")
    assert_refused(capsys, main_stream_eval(["--episodes", "1", "--json", str(bad), "--quiet"]), 2, bad)
    png = foreign(tmp_path / "t.png")
    assert_refused(capsys, main_stream_eval(["--episodes", "1", "--plot", str(png), "--quiet"]), 2, png)
    assert_refused(capsys, main_evaluate(["--augment", "datasets/cad60-augmented.toml", "--json", str(bad),
                                          "--quiet"]), 2, bad)
    assert_refused(capsys, main_evaluate_agent(["--agent", "oracle", "--episodes", "1", "--json", str(bad),
                                                "--quiet"]), 2, bad)
    npz = foreign(tmp_path / "agent.npz")
    assert_refused(capsys, main_train_agent(["--episodes", "1", "--out", str(npz), "--quiet"]), 2, npz)
    assert_refused(capsys, fall_fit_main(["--json", str(bad)]), 2, bad)
    csv = foreign(tmp_path / "rob" / "robustness.csv")
    assert_refused(capsys, main_robustness(["--recipe", SMOKE, "--out", str(tmp_path / "rob")]), 2, csv)
    report = foreign(tmp_path / "demo" / "smoke-report.json")
    assert_refused(capsys, main_demo(["--recipe", SMOKE, "--out", str(tmp_path / "demo"), "--quiet"]), 2, report)
    assert not (tmp_path / "demo" / "smoke").exists()                     # nothing generated
    assert not (tmp_path / "cache").exists()                              # nothing simulated


def test_harsim_render_refuses_before_simulating(tmp_path, capsys):
    from harsim.datasets.recipe import load_recipe
    from harsim.envs.render import _jobs, main_render

    seq_id = _jobs(load_recipe(SMOKE))[0].sequence_id
    bad = foreign(tmp_path / "clip.mp4")
    assert_refused(capsys, main_render([SMOKE, "--sequence", seq_id, "--out", str(bad)]), 2, bad)
    frames = tmp_path / "frames"
    foreign(frames / "mine.png")
    code = main_render([SMOKE, "--sequence", seq_id, "--out", str(frames) + "/"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--force" in err[0], err
    assert (frames / "mine.png").read_bytes() == FOREIGN


def test_check_output_is_used_with_force(tmp_path):
    bad = foreign(tmp_path / "x.json")
    with pytest.raises(OutputExistsError):
        check_output(bad, ours=outputs.json_ours("harsim x"))
    assert check_output(bad, force=True, ours=outputs.json_ours("harsim x")) == bad


def test_video_marker_layout():
    # an ISO-BMFF box: 32-bit size then type; a RIFF chunk: type then 32-bit little-endian size (even)
    from pathlib import Path

    box = outputs._video_marker(Path("a.mp4"), "harsim render")
    assert struct.unpack(">I", box[:4])[0] == len(box) and box[4:8] == b"free"
    chunk = outputs._video_marker(Path("a.avi"), "harsim render")
    assert chunk[:4] == b"JUNK" and struct.unpack("<I", chunk[4:8])[0] == len(chunk) - 8
    assert (len(chunk) - 8) % 2 == 0


def test_legacy_keys_tell_recognizer_evaluate_from_harsim_evaluate(tmp_path):
    from recognizer.cli import EVALUATE_KEYS, check_json_target

    old = {k: 0 for k in EVALUATE_KEYS}
    p = tmp_path / "old.json"
    p.write_text(json.dumps(old))
    check_json_target(p, "recognizer evaluate", False, EVALUATE_KEYS, ("baseline", "change"))
    p.write_text(json.dumps(dict(old, baseline={}, change={})))            # an older harsim evaluate report
    with pytest.raises(OutputExistsError):
        check_json_target(p, "recognizer evaluate", False, EVALUATE_KEYS, ("baseline", "change"))
    check_json_target(p, "harsim evaluate", False, EVALUATE_KEYS + ("baseline", "change"))


def test_demo_rewrites_its_own_outputs_and_nothing_else(tmp_path):
    from recognizer.evaluate import plot_confusion

    from harsim.studies.demo import WRITTEN_BY, check_targets, targets

    out = tmp_path / "out"
    t = targets(out, "smoke")
    t["dataset"].mkdir(parents=True)
    (t["dataset"] / "run.json").write_text(json.dumps({"format": "harsim-run"}))
    np.savez(t["model"], model_format_version=np.array(2))
    plot_confusion(np.eye(2), ["a", "b"], ["a", "b"], t["png"], "t", written_by=WRITTEN_BY)
    t["report"].write_text(json.dumps(outputs.marked({}, WRITTEN_BY)))
    foreign(out / "cad60-approach2-de-forest.json")                        # another command's file: not in the way
    assert check_targets(out, "smoke") == t
    for key in ("model", "png", "report"):
        keep = t[key].read_bytes()
        t[key].write_bytes(FOREIGN)
        with pytest.raises(OutputExistsError, match=t[key].name):
            check_targets(out, "smoke")
        check_targets(out, "smoke", force=True)
        t[key].write_bytes(keep)
    (t["dataset"] / "run.json").unlink()
    foreign(t["dataset"] / "notes.txt")
    with pytest.raises(OutputExistsError, match="smoke"):
        check_targets(out, "smoke")


# --------------------------------------------------------------------------- bad sizes refused before any work
@pytest.mark.parametrize("argv, words", [
    (["--episode-s", "1e9"], "episode_s"),                 # hung before: a 31-year episode was planned
    (["--stream-s", "inf"], "stream_s"),
    (["--episodes", "100000000"], "episodes"),
    (["--fall-free-hours", "1e9"], "fall_free_hours"),
    (["--noise", "nan"], "noise"),
])
def test_stream_eval_refuses_sizes_before_planning(tmp_path, capsys, monkeypatch, argv, words):
    from harsim.studies.stream_eval import main_stream_eval

    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    assert main_stream_eval(argv + ["--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "cache").exists()


def test_agent_commands_and_fall_fit_refuse_bad_arguments_in_one_line(tmp_path, capsys, monkeypatch):
    from harsim.agents.agents import main_evaluate_agent, main_train_agent
    from harsim.studies.fall_fit import main as fall_fit_main

    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    for main, argv in ((main_train_agent, ["--episodes", "1", "--duration", "nan", "--out", str(tmp_path / "a.npz")]),
                       (main_evaluate_agent, ["--agent", "oracle", "--episodes", "1", "--duration", "1e8"])):
        with pytest.raises(SystemExit) as info:
            main(argv + ["--quiet"])
        assert info.value.code == 2
        err = [line for line in capsys.readouterr().err.splitlines() if ": error:" in line]
        assert len(err) == 1 and "--duration" in err[0], err
    assert fall_fit_main(["--json", str(tmp_path / "f.json"), "--train-falls", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "-1 seeds" in err[0], err
    assert not (tmp_path / "f.json").exists()
