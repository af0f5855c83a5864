"""harsim.studies.robustness: factor functions, identical jobs across levels, a small end-to-end run."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from harsim.studies import robustness as R
from harsim.datasets.generate import discover_sources, plan_jobs
from harsim.motion.clips import list_clips
from harsim.datasets.recipe import Range, load_recipe
from harsim.sensing.sensor import KinectConfig

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "datasets" / "smoke.toml"
DAILY = ROOT / "datasets" / "daily-living.toml"
LEVELS = (0.0, 0.5, 1.0, 2.0, 4.0)


def _flat(recipe) -> dict:
    out = {}
    for section, value in recipe.to_dict().items():
        if isinstance(value, dict):
            out.update({(section, k): v for k, v in value.items()})
        else:
            out[("", section)] = value
    return out


def _config(recipe) -> dict:
    return KinectConfig(**recipe.sensor.config_kwargs()).to_dict()


@pytest.fixture(scope="module")
def daily():
    return load_recipe(DAILY)


@pytest.fixture(scope="module")
def smoke():
    return load_recipe(SMOKE)


@pytest.mark.parametrize("factor", list(R.FACTORS))
def test_factor_changes_only_its_keys(daily, factor):
    allowed = R.FACTOR_KEYS[factor]
    allowed_sensor = {k for s, k in allowed if s == "sensor"}
    base, base_cfg = _flat(daily), _config(daily)
    for level in LEVELS:
        changed = R.apply_factor(daily, factor, level)
        flat = _flat(changed)
        diff = {k for k in set(base) | set(flat) if base.get(k) != flat.get(k)}
        assert diff <= allowed, (factor, level, diff - allowed)
        cfg = _config(changed)
        assert {k for k in cfg if cfg[k] != base_cfg[k]} <= allowed_sensor
        assert changed.seed == daily.seed and changed.name == daily.name
    # level 1 is the recipe's own setting: the same simulation (and the same cached dataset)
    assert R.level_recipe(daily, factor, 1.0).fingerprint() == R.canonical(daily).fingerprint()
    # level 0 differs from level 1 (the factor does something)
    assert R.level_recipe(daily, factor, 0.0).fingerprint() != R.level_recipe(daily, factor, 1.0).fingerprint()


def test_factor_mappings(daily):
    assert R.apply_noise(daily, 0).sensor.noise == 0.0
    assert R.apply_noise(daily, 2.5).sensor.noise == 2.5            # daily-living: noise 1
    half = dataclasses.replace(daily, sensor=dataclasses.replace(daily.sensor, noise=0.5))
    assert R.apply_noise(half, 2).sensor.noise == 1.0               # x the recipe's noise

    c0, c2 = _config(R.apply_occlusion(daily, 0)), _config(R.apply_occlusion(daily, 2))
    assert c0["occlusion"] is False
    assert c2["occlusion"] is True and c2["inferred_noise_factor"] == 5.0 and c2["outlier_prob"] == 0.04

    d0, d4 = _config(R.apply_drop(daily, 0)), _config(R.apply_drop(daily, 4))
    assert (d0["p_drop"], d0["latency_frames"], d0["drop_burst"]) == (0.0, 0, 0.0)
    assert (d4["p_drop"], d4["latency_frames"], d4["drop_burst"]) == (0.04, 8, 0.0)
    assert _config(R.apply_drop(daily, 0.5))["latency_frames"] == 1

    v0, v4, v10 = (R.apply_viewpoint(daily, lv) for lv in (0, 4, 10))
    assert v0.perturb.heading_deg == Range(0.0, 0.0) and v0.camera.tilt_deg == Range(0.0, 0.0)
    assert v4.perturb.heading_deg == Range(-140.0, 140.0) and v4.camera.tilt_deg == Range(-20.0, 60.0)
    assert v10.perturb.heading_deg == Range(-180.0, 180.0) and v10.camera.tilt_deg == Range(-50.0, 60.0)

    with pytest.raises(ValueError):
        R.apply_factor(daily, "noise", -1)
    with pytest.raises(ValueError):
        R.apply_factor(daily, "blur", 1)


@pytest.mark.parametrize("factor", list(R.FACTORS))
def test_same_jobs_and_seeds_at_every_level(smoke, factor):
    available = discover_sources(smoke)
    ref = plan_jobs(smoke, available)
    for level in LEVELS:
        jobs = plan_jobs(R.level_recipe(smoke, factor, level), available)
        assert jobs == ref  # ids, activities, subjects, sources, seeds, subject seeds


def test_noise_changes_the_stream_only_through_the_noise(smoke):
    from harsim.datasets.synth import simulate_clip

    job = plan_jobs(smoke, discover_sources(smoke))[3]
    m0, b0, cam0, s0 = simulate_clip(job, R.level_recipe(smoke, "noise", 0.0))
    m1, b1, cam1, s1 = simulate_clip(job, R.level_recipe(smoke, "noise", 1.0))
    np.testing.assert_array_equal(m0.qpos, m1.qpos)                       # the same motion
    np.testing.assert_array_equal(b0.joints_batch(m0.qpos), b1.joints_batch(m1.qpos))  # the same clean FK
    assert cam0 == cam1
    assert s0.meta["perturbation"] == s1.meta["perturbation"]
    np.testing.assert_array_equal(s0.confidence, s1.confidence)          # occlusion, field of view
    for key in ("n_dropped", "n_inferred", "n_untracked", "camera"):
        assert s0.meta["sensor"][key] == s1.meta["sensor"][key], key
    assert list(s0.labels) == list(s1.labels)
    assert not np.array_equal(s0.positions, s1.positions)                # only the position errors differ
    assert np.abs(s0.positions - s1.positions).max() < 1.0


def test_parse_levels_and_models(tmp_path):
    assert R.parse_levels("0, 2,0.5,2") == (0.0, 0.5, 2.0)
    for bad in ("", "a", "-1", "1,nan"):
        with pytest.raises(ValueError):
            R.parse_levels(bad)
    assert R.parse_model("approach2:de-forest") == R.Recognizer("approach2:de-forest", 2, "de-forest")
    assert R.parse_model("a1:rf").name == "approach1:random-forest"
    for bad in ("approach3:de-forest", "approach1", "approach1:svm"):
        with pytest.raises(ValueError):
            R.parse_model(bad)
    with pytest.raises(ValueError):
        R.parse_model(str(tmp_path / "missing.npz"))
    assert R.main_robustness(["--recipe", str(SMOKE), "--levels", "x"]) == 2
    assert R.main_robustness(["--recipe", str(SMOKE), "--model", "approach9:rf"]) == 2


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """`harsim robustness` on the smoke recipe: levels 0 and 2, one spec with 5 trees."""
    root = tmp_path_factory.mktemp("robustness")
    argv = ["--recipe", str(SMOKE), "--levels", "0,2", "--model", "approach2:de-forest", "--trees", "5",
            "--out", str(root / "out"), "--cache", str(root / "cache"), "--no-progress"]
    assert R.main_robustness(argv) == 0
    return root, argv


def test_end_to_end_csv_png_json(smoke_run):
    root, _ = smoke_run
    with open(root / "out" / "robustness.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == R.CSV_COLUMNS
    assert [(r["recognizer"], r["factor"], r["level"]) for r in rows] == [
        ("approach2:de-forest", "noise", "0"), ("approach2:de-forest", "noise", "2")]
    for r in rows:
        assert 0.0 <= float(r["precision"]) <= 100.0 and 0.0 <= float(r["recall"]) <= 100.0
        assert int(r["n_windows"]) > 0 and int(r["n_sequences"]) == len(list_clips())   # s02: one clip per activity
        assert 0.0 <= float(r["unknown_share"]) <= 1.0
    png = (root / "out" / "robustness.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((root / "out" / "robustness.json").read_text())
    assert report["train_subjects"] == ["s01"] and report["test_subjects"] == ["s02"]
    assert set(report["datasets"]) == {"0", "1", "2"}      # the training level is generated too
    assert len(list((root / "cache").iterdir())) == 3


def test_rerun_reuses_the_cached_datasets(smoke_run):
    root, argv = smoke_run
    frames = sorted((root / "cache").glob("*/frames.parquet"))
    before = [p.stat().st_mtime_ns for p in frames]
    assert R.main_robustness(argv + ["--no-plot"]) == 0
    assert [p.stat().st_mtime_ns for p in frames] == before


def test_saved_model_and_random_forest(smoke_run, smoke):
    from harsim.datasets.dataset import read_dataset
    from recognizer.forest import DEForestClassifier
    from recognizer.model import ActivityModel
    from recognizer.selection import SelectionConfig

    root, _ = smoke_run
    folder = R.cache_folder(R.level_recipe(smoke, "noise", 1.0), root / "cache")
    train = [s for s in read_dataset(folder) if s.meta["subject"] == "s01"]
    model = ActivityModel(SelectionConfig(approach=2), DEForestClassifier(n_estimators=4, random_state=0))
    path = model.fit(train).save(root / "tiny-model.npz")
    result = R.run_robustness(smoke, "noise", [0, 2], [str(path), "approach1:random-forest"],
                              out_dir=root / "out2", cache_dir=root / "cache", n_estimators=5,
                              progress=False, plot=False)
    names = [r["recognizer"] for r in result["rows"]]
    assert names == ["tiny-model (approach2:de-forest)"] * 2 + ["approach1:random-forest"] * 2
    rf = [r for r in result["rows"] if r["recognizer"] == "approach1:random-forest"]
    assert all(r["unknown_share"] == 0.0 for r in rf)                    # scikit-learn's RF never abstains
    assert (root / "out2" / "robustness.csv").is_file() and not (root / "out2" / "robustness.png").exists()
    assert set(result["monotone"]) == set(names)


# --- real motion: --data CAD60_DIR (issue 9 item 4) -------------------------------------
@pytest.fixture(scope="module")
def real_motion_run(tmp_path_factory):
    """`harsim robustness --data` on a small CAD-60-layout folder (two subjects, three bathroom activities)."""
    from synthetic import write_cad60_like

    root = tmp_path_factory.mktemp("robustness-real")
    folder = write_cad60_like(root / "cad60", n_frames=240)
    argv = ["--data", str(folder), "--levels", "0,2", "--model", "approach2:de-forest", "--trees", "5",
            "--out", str(root / "out"), "--cache", str(root / "cache"), "--no-progress"]
    # the recipe's own folder ($CAD60_DIR, else ../shared/data/cad60) may not exist: --data replaces it
    old = os.environ.get("CAD60_DIR")
    os.environ["CAD60_DIR"] = str(root / "no-such-folder")
    try:
        assert R.main_robustness(argv) == 0
    finally:
        if old is None:
            os.environ.pop("CAD60_DIR")
        else:
            os.environ["CAD60_DIR"] = old
    return root, folder


def test_real_motion_replays_every_recording_once(real_motion_run):
    from harsim.datasets.dataset import read_dataset
    from recognizer.cad60 import read_dataset as read_cad60

    root, folder = real_motion_run
    report = json.loads((root / "out" / "robustness.json").read_text())
    assert report["recipe_name"] == "cad60-robustness"
    assert report["train_subjects"] == ["data1"] and report["test_subjects"] == ["data2"]
    recorded = {s.meta["id"]: s for s in read_cad60(folder)}
    for lv in ("0", "1", "2"):
        rec = report["level_recipes"][lv]
        assert rec["sources"]["cad60"] == str(folder.resolve()) and rec["sources"]["builtin"] is False
        replays = read_dataset(report["datasets"][lv])
        failed = report["failures"][lv]
        # every recording is either replayed once, as long as recorded, or listed as failed: nothing dropped
        assert len(replays) + len(failed) == len(recorded)
        for s in replays:
            source = recorded[s.meta["source"].rsplit("/", 1)[-1]]
            assert s.activity == source.activity and len(s.positions) == len(source.positions)
        assert all(f["sequence_id"] and f["error"] for f in failed)
    # three activities: the scaled unknown rule is the seed's 0.45
    assert report["unknown_threshold"] == "auto"
    assert {d["unknown_threshold"] for d in report["details"]} == {0.45}
    assert [r["level"] for r in report["rows"]] == [0, 2]


def test_real_motion_arguments_fail_cleanly(tmp_path, capsys):
    assert R.main_robustness(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "missing" in capsys.readouterr().err
    assert R.main_robustness(["--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2   # no data1..
    assert "CAD-60" in capsys.readouterr().err
    from synthetic import write_cad60_like

    cad = write_cad60_like(tmp_path / "cad", n_frames=60)
    assert R.main_robustness(["--data", str(cad), "--recipe", str(DAILY), "--out", str(tmp_path / "o")]) == 2
    assert "only source is CAD-60" in capsys.readouterr().err
