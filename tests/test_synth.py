"""The real synthesizer end to end: clips -> perturbation -> physics -> Kinect -> dataset."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from harsim.studies import demo
from harsim.datasets.augment import variants
from harsim.datasets.dataset import read_dataset
from harsim.datasets.generate import discover_sources, generate, plan_jobs
from harsim.motion.clips import list_clips
from harsim.datasets.recipe import load_recipe, parse_recipe
from harsim.datasets.synth import synthesize_clip
from recognizer.skeleton import J

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "datasets" / "smoke.toml"


@pytest.fixture(scope="module")
def smoke():
    return load_recipe(SMOKE)


@pytest.fixture(scope="module")
def jobs(smoke):
    return {j.sequence_id: j for j in plan_jobs(smoke, discover_sources(smoke))}


def test_a_clip_is_a_valid_labelled_kinect_stream(smoke, jobs):
    job = next(j for j in jobs.values() if j.activity == "waving with arm")
    seq = synthesize_clip(job, smoke)
    assert seq.fps == 30.0 and seq.n_frames >= 25            # 1-2 s clips at 30 Hz
    assert set(np.unique(seq.confidence)) <= {0.0, 0.5, 1.0}
    assert set(seq.labels) == {"waving with arm"}
    z = seq.positions[:, J["TORSO"], 2]
    assert 1.5 < np.median(z) < 3.6                            # the drawn 2-3 m, in front of the camera
    assert "sensor" in seq.meta and "perturbation" in seq.meta


def test_same_job_same_stream(smoke, jobs):
    job = next(iter(jobs.values()))
    a, b = synthesize_clip(job, smoke), synthesize_clip(job, smoke)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.confidence, b.confidence)


def test_falls_come_from_physics(smoke, jobs):
    # long enough to reach the floor after the push
    recipe = parse_recipe({**smoke.to_dict(), "clips": {"per_activity": 1, "duration_s": [4.0, 4.0]}})
    job = next(j for j in plan_jobs(recipe, discover_sources(recipe)) if j.activity == "falling")
    seq = synthesize_clip(job, recipe)
    sim = seq.meta["simulation"]
    assert sim["fall"] and sim["on_floor"]
    head_y = seq.positions[:, J["HEAD"], 1]                  # sensor y is up (camera tilt is small)
    assert head_y[-5:].mean() < head_y[:5].mean() - 0.8


def test_a_fall_holds_the_lying_pose_once_still(smoke):
    # physics only for the frames that need it: once the person has lain still for REST_STOP_S, the
    # clip's remaining frames hold that pose (as the env's scenarios do)
    from harsim.datasets.synth import perform
    from harsim.motion.physics import REST_STOP_S

    recipe = parse_recipe({**smoke.to_dict(), "clips": {"per_activity": 1, "duration_s": [7.0, 7.0]}})
    job = next(j for j in plan_jobs(recipe, discover_sources(recipe)) if j.activity == "falling")
    motion, _, _ = perform(job, recipe)
    sim = motion.meta["simulation"]
    k = sim["rest_from_frame"]
    assert sim["fall"] and sim["on_floor"] and k is not None
    onset = sim["fall_onset_frame"]
    assert onset + REST_STOP_S * motion.fps <= k < len(motion) - 1
    assert (motion.qpos[k:] == motion.qpos[k]).all()
    assert not (motion.qpos[onset:k] == motion.qpos[k]).all(axis=1).all()   # it moved until then


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_dataset_identical_whatever_the_workers(smoke, tmp_path):
    recipe = parse_recipe({**smoke.to_dict(), "sources": {"builtin": True, "activities":
                           ["drinking water", "walking", "falling", "sitting down"]}})
    m1 = generate(recipe, tmp_path / "w1", "harsim.datasets.synth:synthesize_clip", workers=1, progress=False)
    m2 = generate(recipe, tmp_path / "w2", "harsim.datasets.synth:synthesize_clip", workers=2, progress=False)
    assert m1["counts"]["failures"] == 0 and m1["counts"]["sequences"] == 8
    assert _sha(tmp_path / "w1" / "frames.parquet") == _sha(tmp_path / "w2" / "frames.parquet")
    assert _sha(tmp_path / "w1" / "manifest.json") == _sha(tmp_path / "w2" / "manifest.json")
    seqs = read_dataset(tmp_path / "w1")
    assert sorted({s.activity for s in seqs}) == sorted(recipe.sources.activities)


def test_demo_trains_and_reports(tmp_path):
    report = demo.run(SMOKE, tmp_path, workers=1, progress=False)
    assert report["sequences"] == 2 * len(list_clips()) and report["failures"] == 0
    assert report["train_subjects"] == ["s01"] and report["test_subjects"] == ["s02"]
    assert 0 <= report["precision"] <= 100 and len(report["activities"]) == len(list_clips())
    assert Path(report["model"]).is_file() and Path(report["confusion_png"]).stat().st_size > 1000
    assert "average" in demo.format_report(report)


def test_demo_makes_its_dataset_again_when_it_holds_an_older_run(tmp_path, capsys):
    demo.run(SMOKE, tmp_path, workers=1, progress=False)
    run_file = tmp_path / "smoke" / "run.json"
    claim = json.loads(run_file.read_text())
    run_file.write_text(json.dumps({**claim, "clip_library": "0" * 64}))   # made from other clips
    report = demo.run(SMOKE, tmp_path, workers=1, progress=False)
    assert "making it again" in capsys.readouterr().err
    assert json.loads(run_file.read_text()) == claim and report["failures"] == 0


@pytest.mark.cad60
def test_cad60_variants_keep_their_subject(cad60_dir, tmp_path):
    recipe = load_recipe(ROOT / "datasets" / "cad60-augmented.toml")
    d = recipe.to_dict()
    d["sources"].update(activities=["brushing teeth"], cad60_subjects=["data1", "data2"])
    d["clips"]["per_activity"] = 1
    small = tmp_path / "small.toml"
    small.write_text(_toml(d))
    seqs, folder = variants(small, cad60_dir, cache=tmp_path / "cache", progress=False)
    assert sorted(s.meta["subject"] for s in seqs) == ["data1", "data2"]
    assert all(s.activity == "brushing teeth" and s.n_frames > 100 for s in seqs)


def _toml(d, prefix=""):
    """A tiny TOML writer for a recipe dict (tables of scalars and lists)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # a TOML basic string is a JSON string
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict) and v is not None]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {val(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(lines) + "\n"


def test_clip_furniture_is_placed_where_the_person_is_and_occludes():
    """``clips.furniture``: the seat under a seated clip, a desk in front of computer work; they
    hide joints in the ray casts (the hips behind the desk), and the motion itself is unchanged."""
    import dataclasses

    from harsim.datasets.synth import simulate_clip

    base = load_recipe(ROOT / "datasets" / "sim2real.toml")
    off = dataclasses.replace(base, clips=dataclasses.replace(base.clips, furniture=False))
    on = dataclasses.replace(base, clips=dataclasses.replace(base.clips, furniture=True))
    jobs = plan_jobs(off, discover_sources(off))
    job = next(j for j in jobs if j.activity == "working on computer")
    m0, b0, cam0, s0 = simulate_clip(job, off)
    m1, b1, cam1, s1 = simulate_clip(job, on)
    assert np.array_equal(m0.qpos, m1.qpos) and "furniture" not in s0.meta
    layout = s1.meta["furniture"]
    assert set(layout) == {"chair", "table"}
    pelvis = m1.qpos[0, :2]
    assert np.hypot(*(np.array(layout["chair"][:2]) - pelvis)) < 0.5         # the seat is under the sitter
    desk = np.array(layout["table"][:2])
    assert np.hypot(*(desk - np.array(layout["chair"][:2]))) == pytest.approx(0.7, abs=1e-6)
    hips = [J["L_HIP"], J["R_HIP"]]
    assert (s1.confidence[:, hips] < 1).mean() > (s0.confidence[:, hips] < 1).mean()
    # a clip without furniture is untouched, bit for bit
    plain = next(j for j in jobs if j.activity == "brushing teeth")
    assert np.array_equal(simulate_clip(plain, off)[3].positions, simulate_clip(plain, on)[3].positions)
