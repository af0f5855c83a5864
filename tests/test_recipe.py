"""Recipes: the shipped files load; every kind of bad recipe fails naming its dotted key."""

from __future__ import annotations

import dataclasses
import sys
import types
from pathlib import Path

import pytest

from gen_support import fake_cad60
from harsim.datasets.recipe import Range, Recipe, RecipeError, load_recipe, parse_recipe

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


def minimal(**sections) -> dict:
    return {"name": "t", "seed": 1, **sections}


@pytest.mark.parametrize("name", ["daily-living", "smoke"])
def test_shipped_builtin_recipes_load(name):
    r = load_recipe(DATASETS / f"{name}.toml")
    assert r.name == name and r.sources.builtin and r.sources.cad60 is None
    assert parse_recipe(r.to_dict()) == r  # to_dict round-trips


def test_daily_living_is_the_documented_default():
    r = load_recipe(DATASETS / "daily-living.toml")
    assert (r.subjects.count, r.clips.per_activity, r.sensor.noise) == (6, 3, 1.0)


def test_cad60_augmented_loads_from_env(tmp_path, monkeypatch):
    monkeypatch.setenv("CAD60_DIR", str(fake_cad60(tmp_path / "cad")))
    r = load_recipe(DATASETS / "cad60-augmented.toml")
    assert r.sources.cad60 == (tmp_path / "cad").resolve()
    assert not r.sources.builtin and r.clips.per_activity == 2


def test_cad60_augmented_falls_back_to_shared_copy(monkeypatch):
    monkeypatch.delenv("CAD60_DIR", raising=False)
    shared = (DATASETS / ".." / ".." / "shared" / "data" / "cad60").resolve()
    if not shared.is_dir():
        with pytest.raises(RecipeError, match=r"sources\.cad60: folder not found"):
            load_recipe(DATASETS / "cad60-augmented.toml")
    else:
        assert load_recipe(DATASETS / "cad60-augmented.toml").sources.cad60 == shared


def test_defaults_and_sampling():
    import numpy as np

    r = parse_recipe(minimal())
    assert r.fps == 30.0 and r.sensor.noise == 1.0 and r.perturb.speed == Range(1.0, 1.0)
    rng = np.random.default_rng(0)
    assert r.perturb.speed.sample(rng) == 1.0
    assert 0.8 <= Range(0.8, 1.2).sample(rng) <= 1.2


def test_recipe_is_frozen_and_with_seed():
    r = parse_recipe(minimal())
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.seed = 3  # type: ignore[misc]
    r2 = r.with_seed(99)
    assert r2.seed == 99 and r.seed == 1 and r2.fingerprint() != r.fingerprint()
    with pytest.raises(RecipeError, match="seed"):
        r.with_seed(-1)


@pytest.mark.parametrize("data, key, words", [
    (minimal(colour=1), "colour", "unknown key; valid keys: camera, clips, description"),
    (minimal(perturb={"sped": [1, 2]}), "perturb.sped", "unknown key; valid keys: amplitude"),
    (minimal(camera={"zoom": 1.0}), "camera.zoom", "valid keys: distance_jitter_m, height_m, tilt_deg"),
    (minimal(sources={"builtin": True, "cad": ""}), "sources.cad", "valid keys: activities, builtin"),
])
def test_unknown_keys_are_named_with_the_valid_ones(data, key, words):
    with pytest.raises(RecipeError) as err:
        parse_recipe(data, source="datasets/x.toml")
    assert str(err.value).startswith(f"datasets/x.toml: {key}: ")
    assert words in str(err.value)


def test_empty_range_message():
    with pytest.raises(RecipeError) as err:
        parse_recipe(minimal(perturb={"speed": [1.2, 0.8]}), source="datasets/x.toml")
    assert str(err.value) == "datasets/x.toml: perturb.speed: empty range [1.2, 0.8]"


@pytest.mark.parametrize("section, key, value, words", [
    ("perturb", "speed", 1, "expected a range [lo, hi] of two numbers, got 1 (int)"),
    ("perturb", "speed", [1.0], "empty range"),
    ("perturb", "speed", [1.0, 2.0, 3.0], "empty range"),
    ("perturb", "speed", ["a", "b"], "two finite numbers"),
    ("perturb", "speed", [0.0, 1.0], "must lie above 0"),
    ("perturb", "start_phase", [0.5, 1.5], "must lie within [0, 1]"),
    ("perturb", "mirror_probability", 1.5, "must be <= 1"),
    ("perturb", "time_warp", -0.1, "must be >= 0"),
    ("perturb", "time_warp", "lots", "expected a number"),
    ("subjects", "count", 0, "must be >= 1"),
    ("subjects", "count", 2.5, "expected an int"),
    ("subjects", "count", True, "expected an int"),
    ("clips", "per_activity", "3", "expected an int"),
    ("sources", "builtin", 1, "expected true or false"),
    ("sources", "activities", "drinking water", "expected a list of names"),
    ("sources", "activities", ["a", "a"], "listed twice"),
])
def test_bad_values_name_the_dotted_key(section, key, value, words):
    with pytest.raises(RecipeError) as err:
        parse_recipe(minimal(**{section: {key: value}}), source="r.toml")
    assert str(err.value).startswith(f"r.toml: {section}.{key}: ")
    assert words in str(err.value)


def test_top_level_types_and_required_keys():
    with pytest.raises(RecipeError, match=r"^r\.toml: seed: required key is missing$"):
        parse_recipe({"name": "t"}, source="r.toml")
    with pytest.raises(RecipeError, match=r"^r\.toml: fps: must be > 0"):
        parse_recipe(minimal(fps=0), source="r.toml")
    with pytest.raises(RecipeError, match=r"^r\.toml: perturb: expected a table"):
        parse_recipe(minimal(perturb=3), source="r.toml")
    with pytest.raises(RecipeError, match=r"^r\.toml: sources: no source"):
        parse_recipe(minimal(sources={"builtin": False}), source="r.toml")


def test_missing_cad60_folder_fails_at_load(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "t"\nseed = 1\n[sources]\ncad60 = "no/such/folder"\n')
    with pytest.raises(RecipeError) as err:
        load_recipe(recipe)
    assert f"{recipe}: sources.cad60: folder not found: {tmp_path / 'no/such/folder'}" in str(err.value)


def test_cad60_path_relative_to_recipe_and_env_expansion(tmp_path, monkeypatch):
    cad = fake_cad60(tmp_path / "data" / "cad60")
    (tmp_path / "recipes").mkdir()
    recipe = tmp_path / "recipes" / "r.toml"
    monkeypatch.setenv("CAD60_DIR", str(cad))
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("HARSIM_UNSET", raising=False)
    for spec in ["../data/cad60", "$CAD60_DIR", "${CAD60_DIR}", "~/data/cad60",
                 "${HARSIM_UNSET:-../data/cad60}", str(cad)]:
        recipe.write_text(f'name = "t"\nseed = 1\n[sources]\ncad60 = "{spec}"\n')
        assert load_recipe(recipe).sources.cad60 == cad.resolve(), spec
    recipe.write_text('name = "t"\nseed = 1\n[sources]\ncad60 = "$HARSIM_UNSET"\n')
    with pytest.raises(RecipeError, match=r"sources\.cad60: environment variable HARSIM_UNSET is not set"):
        load_recipe(recipe)


def test_cad60_subjects_checked_at_load(tmp_path):
    cad = fake_cad60(tmp_path / "cad")
    ok = parse_recipe(minimal(sources={"cad60": str(cad), "cad60_subjects": [2]}))
    assert ok.sources.cad60_subjects == ("data2",)
    with pytest.raises(RecipeError, match=r"sources\.cad60_subjects: no subject folder \['data7'\]"):
        parse_recipe(minimal(sources={"cad60": str(cad), "cad60_subjects": ["data7"]}))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecipeError, match=r"sources\.cad60: .*no CAD-60 subject folder"):
        parse_recipe(minimal(sources={"cad60": str(empty)}))


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(RecipeError, match=r"bad\.toml: not valid TOML"):
        load_recipe(bad)
    with pytest.raises(RecipeError, match=r"nope\.toml: recipe file not found"):
        load_recipe(tmp_path / "nope.toml")


@dataclasses.dataclass
class _FakeKinectConfig:
    noise: float = 1.0
    latency_frames: int = 2
    drops: bool = True
    untracked: str = "hold"
    fps: float = 30.0


def test_sensor_keys_checked_against_kinect_config(monkeypatch):
    fake = types.ModuleType("harsim.sensing.sensor")
    fake.KinectConfig = _FakeKinectConfig
    monkeypatch.setitem(sys.modules, "harsim.sensing.sensor", fake)
    r = parse_recipe(minimal(sensor={"noise": 0.5, "latency_frames": 3, "drops": False}))
    assert r.sensor.config_kwargs() == {"noise": 0.5, "drops": False, "latency_frames": 3}
    assert parse_recipe(r.to_dict()) == r
    with pytest.raises(RecipeError, match=r"r\.toml: sensor\.latency: unknown key; valid keys: drops, "
                                          r"latency_frames, noise, untracked$"):
        parse_recipe(minimal(sensor={"latency": 3}), source="r.toml")
    with pytest.raises(RecipeError, match=r"sensor\.latency_frames: expected an int"):
        parse_recipe(minimal(sensor={"latency_frames": 2.5}))
    with pytest.raises(RecipeError, match=r"sensor\.drops: expected true or false"):
        parse_recipe(minimal(sensor={"drops": 1}))
    with pytest.raises(RecipeError, match=r"sensor\.fps: set the frame rate with the top-level fps"):
        parse_recipe(minimal(sensor={"fps": 25.0}))
    with pytest.raises(RecipeError, match=r"sensor\.noise: must be >= 0"):
        parse_recipe(minimal(sensor={"noise": -1}))


def test_sensor_extra_keys_need_the_sensor_module(monkeypatch):
    monkeypatch.setitem(sys.modules, "harsim.sensing.sensor", None)  # import fails
    assert parse_recipe(minimal(sensor={"noise": 0.0})).sensor.noise == 0.0
    with pytest.raises(RecipeError, match=r"sensor\.p_drop: cannot check this sensor option: "
                                          r"harsim\.sensing\.sensor\.KinectConfig is not importable"):
        parse_recipe(minimal(sensor={"p_drop": 0.1}))


def test_equal_recipes_compare_equal_whatever_their_path():
    a = parse_recipe(minimal(), source="a.toml")
    b = parse_recipe(minimal(), source="b.toml")
    assert a == b and a.fingerprint() == b.fingerprint() and isinstance(a, Recipe)


# --- issue 8: every [sensor] value and the size of the run, checked at load -----------------
@pytest.mark.parametrize("key, value, words", [
    ("p_drop", 2.0, "must be in [0, 1), got 2.0"),
    ("p_drop", 1.0, "must be in [0, 1)"),
    ("p_drop", -0.1, "must be in [0, 1)"),
    ("drop_burst", 1.0, "must be in [0, 1)"),
    ("jitter_rho", 1.0, "must be in [0, 1)"),
    ("outlier_prob", 1.5, "must be in [0, 1]"),
    ("holt_smoothing", 1.0, "must be in [0, 1)"),
    ("quantum", 0.0, "must be in (0, inf]"),
    ("bias_sd", -1.0, "must be in [0, inf]"),
    ("axial_a", float("nan"), "got nan"),
    ("lateral_px", float("inf"), "got inf"),
    ("latency_frames", -5, "must be an integer >= 0, got -5"),
    ("latency_frames", 2.0, "expected an int"),
    ("untracked", "blur", "must be 'hold' or 'estimate', got 'blur'"),
    ("untracked", 3, "expected a string"),
    ("drops", "yes", "expected true or false"),
    ("holt_filter", 0, "expected true or false"),
])
def test_sensor_values_are_checked_at_load_with_the_recipes_key(key, value, words):
    with pytest.raises(RecipeError) as err:
        parse_recipe(minimal(sensor={key: value}), source="r.toml")
    msg = str(err.value)
    assert msg.startswith(f"r.toml: sensor.{key}: ") and words in msg, msg
    assert "KinectConfig" not in msg and "\n" not in msg


def test_sensor_values_in_range_are_kept():
    r = parse_recipe(minimal(sensor={"p_drop": 0.0, "latency_frames": 0, "untracked": "hold",
                                     "jitter_rho": 0.0, "holt_filter": True}))
    assert dict(r.sensor.options)["untracked"] == "hold" and parse_recipe(r.to_dict()) == r


@pytest.mark.parametrize("data, words", [
    (minimal(subjects={"count": 100_000_000}),
     ["size: 100,000,000 jobs", "subjects.count", "limits.max_jobs = 100,000", "--max-jobs"]),
    (minimal(clips={"duration_s": [1e9, 1e9]}),
     ["size: one sequence of up to 30,000,000,001 frames", "clips.duration_s up to 1e+09 s",
      "limits.max_job_memory_gib = 4", "--max-job-memory"]),
    (minimal(clips={"duration_s": [4.0, 8.0]}, perturb={"speed": [1e-6, 1.0]}),
     ["size: one sequence of up to", "perturb.speed from 1e-06"]),
    (minimal(fps=1e9), ["fps: must be <= 1000"]),
    (minimal(subjects={"count": 20_000}, clips={"per_activity": 5, "duration_s": [60.0, 100.0]}),
     ["size: up to 300,", "frames in all", "limits.max_frames = 50,000,000", "GiB to read back"]),
    (minimal(limits={"max_frames": 500}), ["limits.max_frames = 500;", "up to 964 frames in all"]),
    (minimal(clips={"duration_s": [0.01, 0.05]}), ["clips.duration_s: clips from 0.01 s at fps 30 have fewer than 2"]),
])
def test_too_big_runs_are_refused_at_load(data, words):
    import tracemalloc

    tracemalloc.start()
    try:
        with pytest.raises(RecipeError) as err:
            parse_recipe(data, source="r.toml")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(err.value)
    assert msg.startswith("r.toml: ") and "\n" not in msg
    assert all(w in msg for w in words), msg
    assert peak < 20 * 2**20  # refused from the counts: nothing big was allocated first


def test_limits_are_configurable_and_not_part_of_the_dataset():
    base = parse_recipe(minimal())
    assert (base.limits.max_jobs, base.limits.max_frames, base.limits.max_job_memory_gib) == \
        (100_000, 50_000_000, 4.0)
    big = parse_recipe(minimal(subjects={"count": 200_000}, clips={"duration_s": [2.0, 2.0]},
                               limits={"max_jobs": 1_000_000, "max_frames": 100_000_000}))
    assert big.limits.max_jobs == 1_000_000 and "limits" not in big.to_dict()
    same = parse_recipe(minimal(limits={"max_frames": 10_000}))
    assert same == base and same.fingerprint() == base.fingerprint()
    assert base.with_limits(max_frames=10_000).limits.max_frames == 10_000
    with pytest.raises(RecipeError, match=r"limits\.max_frames = 10; "):
        base.with_limits(max_frames=10)
    with pytest.raises(RecipeError, match=r"limits\.max_job_memory_gib: must be > 0"):
        base.with_limits(max_job_memory_gib=0.0)
    with pytest.raises(RecipeError, match=r"limits\.max_jobs: expected an int"):
        parse_recipe(minimal(limits={"max_jobs": 1.5}))
    with pytest.raises(RecipeError, match=r"limits\.max_rows: unknown key"):
        parse_recipe(minimal(limits={"max_rows": 1}))


def test_pathological_toml_is_a_clean_error(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text('name = "x"\nseed = 1\ndescription = ' + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(RecipeError, match=r"deep\.toml: not a usable TOML file: nested too deeply"):
        load_recipe(deep)
    (tmp_path / "folder.toml").mkdir()
    with pytest.raises(RecipeError, match=r"folder\.toml: cannot read the recipe"):
        load_recipe(tmp_path / "folder.toml")


# --- per-activity views and clip furniture (issue 9) -------------------------------------
def test_views_replace_the_ranges_of_their_activity_only():
    r = parse_recipe(minimal(perturb={"heading_deg": [-30, 30], "distance_m": [2.0, 3.0]},
                             camera={"height_m": [0.9, 1.1]},
                             views={"working on computer": {"heading_deg": [-80, -60], "camera_height_m": [0.8, 0.8]},
                                    "cooking (chopping)": {"distance_m": [2.5, 2.6]}}))
    assert [a for a, _ in r.views] == ["cooking (chopping)", "working on computer"]      # sorted
    assert r.perturb_for("working on computer").heading_deg == Range(-80, -60)
    assert r.perturb_for("working on computer").distance_m == Range(2.0, 3.0)          # unset: the recipe's
    assert r.camera_for("working on computer").height_m == Range(0.8, 0.8)
    assert r.perturb_for("cooking (chopping)").distance_m == Range(2.5, 2.6)
    assert r.perturb_for("brushing teeth") is r.perturb and r.camera_for("brushing teeth") is r.camera
    # part of the dataset: in to_dict, the fingerprint, and read back
    assert r.to_dict()["views"]["working on computer"] == {"heading_deg": [-80.0, -60.0], "camera_height_m": [0.8, 0.8]}
    assert parse_recipe(r.to_dict()).fingerprint() == r.fingerprint()
    assert "views" not in parse_recipe(minimal()).to_dict()                 # none: the old fingerprint


@pytest.mark.parametrize("views, words", [
    ({"working on computer": {"heading": [0, 1]}}, "views.working on computer.heading: unknown key"),
    ({"working on computer": {"heading_deg": [10, -10]}}, "views.working on computer.heading_deg"),
    ({"working on computer": {"heading_deg": [0, 200]}}, "views.working on computer.heading_deg"),
    ({"working on computer": {}}, "an empty view"),
    ({"working on computer": 3}, "expected a table"),
    ([1, 2], "views: expected a table"),
])
def test_bad_views_name_their_key(views, words):
    with pytest.raises(RecipeError, match=words.replace("(", r"\(").replace(")", r"\)")):
        parse_recipe(minimal(views=views))


def test_views_must_name_a_listed_activity():
    with pytest.raises(RecipeError, match="views.jogging: not one of sources.activities"):
        parse_recipe(minimal(sources={"activities": ["walking"]}, views={"jogging": {"heading_deg": [0, 10]}}))


def test_clip_furniture_switch():
    assert parse_recipe(minimal()).clips.furniture is False
    assert parse_recipe(minimal(clips={"furniture": True})).clips.furniture is True
    with pytest.raises(RecipeError, match="clips.furniture: expected true or false"):
        parse_recipe(minimal(clips={"furniture": "yes"}))
    assert load_recipe(DATASETS / "sim2real.toml").clips.furniture is True


def test_load_recipe_with_another_cad60_folder(tmp_path, monkeypatch):
    """``load_recipe(path, cad60=DIR)``: the recipe's own folder need not exist (harsim robustness --data,
    harsim evaluate --augment on a machine without ../shared/data/cad60)."""
    folder = fake_cad60(tmp_path / "mine")
    monkeypatch.setenv("CAD60_DIR", str(tmp_path / "no-such-folder"))
    with pytest.raises(RecipeError, match="sources.cad60: folder not found"):
        load_recipe(DATASETS / "cad60-robustness.toml")
    r = load_recipe(DATASETS / "cad60-robustness.toml", cad60=folder)
    assert r.sources.cad60 == Path(folder).resolve() and not r.sources.builtin
    with pytest.raises(RecipeError, match="no CAD-60 subject folder"):
        load_recipe(DATASETS / "cad60-augmented.toml", cad60=tmp_path)
