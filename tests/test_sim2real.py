"""harsim sim2real: the protocol functions on small data, the recipe refusal and the CLI end to end.

Everything runs on tests/synthetic.py sequences (and a tiny built-in recipe for
the CLI); the CAD-60 test skips without the real data.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from harsim.datasets.recipe import load_recipe, parse_recipe
from harsim.studies.sim2real import (body_frame, check_recipe, discriminator, macro_recall, main_sim2real, motion_gap,
                                     ratio, run_sim2real, sequence_labels, split_real)
from recognizer.cad60 import ACTIVITIES, write_dataset
from synthetic import make_dataset

# tests/synthetic.py activities under CAD-60 names
NAMES = {"wave": "brushing teeth", "stir": "cooking (stirring)", "drink": "drinking water"}


def _renamed(seqs):
    for s in seqs:
        s.activity = NAMES[s.activity]
        if s.labels is not None:
            s.labels[:] = s.activity
    return seqs


def _real(per_activity=1):
    return _renamed(make_dataset(subjects=("data1", "data2", "data3", "data4"), activities=tuple(NAMES),
                                 per_activity=per_activity))


def _groups(n_groups, per_group, d, rng, shift=0.0):
    X = rng.normal(size=(n_groups * per_group, d)) + shift
    return X, np.repeat(np.arange(n_groups), per_group)


def test_discriminator_auc_half_on_one_distribution_and_one_on_two():
    rng = np.random.default_rng(0)
    Xr, gr = _groups(6, 15, 8, rng)
    Xs, gs = _groups(10, 15, 8, rng)
    yr, ys = np.full(len(Xr), "a", dtype=object), np.full(len(Xs), "a", dtype=object)
    same = discriminator(Xr, yr, gr, Xs, ys, gs, seed=0, n_estimators=50)
    assert abs(same["auc"] - 0.5) < 0.15, same["auc"]
    Xd = Xs.copy()
    Xd[:, 3] += 8.0  # one feature tells them apart
    diff = discriminator(Xr, yr, gr, Xd, ys, gs, seed=0, n_estimators=50)
    assert diff["auc"] > 0.97, diff["auc"]
    assert int(np.argmax(diff["importances"])) == 3
    assert diff["per_activity"] == {"a": diff["auc"]}


def test_discriminator_is_per_activity_and_skips_single_sequences():
    rng = np.random.default_rng(1)
    Xr, gr = _groups(4, 10, 5, rng)
    Xs, gs = _groups(6, 10, 5, rng)
    yr = np.where(gr < 2, "a", "b").astype(object)
    ys = np.where(gs < 3, "a", "b").astype(object)
    Xs[ys == "b", 0] += 4.0  # only b differs
    out = discriminator(Xr, yr, gr, Xs, ys, gs, seed=0, n_estimators=30, activities=["a", "b", "c"])
    assert out["per_activity"]["b"] > 0.95 and out["per_activity"]["a"] < 0.8
    assert out["per_activity"]["c"] is None  # no windows at all
    assert out["auc"] == pytest.approx(np.mean([out["per_activity"]["a"], out["per_activity"]["b"]]))
    one = discriminator(Xr[gr == 0], yr[gr == 0], gr[gr == 0], Xs, ys, gs, seed=0, n_estimators=10,
                        activities=["a"])
    assert one["per_activity"] == {"a": None} and one["auc"] is None  # one real sequence: no grouped CV


def test_sequence_label_is_argmax_of_summed_shares():
    classes = ["a", "b", "c"]
    # sequence 0: window argmaxes a, a, b but b's shares sum higher; sequence 2 has no window
    proba = np.array([[0.40, 0.35, 0.25], [0.40, 0.35, 0.25], [0.0, 1.0, 0.0],
                      [0.1, 0.1, 0.8]])
    groups = np.array([0, 0, 0, 1])
    assert list(sequence_labels(proba, groups, classes, 3)) == ["b", "c", None]


def test_ratio_and_macro_recall():
    assert ratio(0.4, 0.8) == pytest.approx(0.5)
    assert ratio(0.5, 0.0) is None and ratio(None, 0.5) is None and ratio(0.5, float("nan")) is None
    y = np.array(["a"] * 4 + ["b"] * 2, dtype=object)
    p = np.array(["a", "a", "b", "b", "b", "a"], dtype=object)
    assert macro_recall(y, p) == pytest.approx((0.5 + 0.5) / 2)  # per activity, not per window


def test_recipe_with_cad60_is_refused(tmp_path):
    from gen_support import fake_cad60

    folder = fake_cad60(tmp_path / "cad60")
    base = load_recipe("datasets/sim2real.toml").to_dict()
    check_recipe(load_recipe("datasets/sim2real.toml"))  # the default passes
    bad = json.loads(json.dumps(base))
    bad["sources"]["cad60"] = str(folder)
    with pytest.raises(ValueError, match="sources.cad60 is set"):
        check_recipe(parse_recipe(bad, source="x.toml"))
    for acts, match in (([], r"sources.activities is \[\]"), (["walking"], "not CAD-60 activities")):
        r = json.loads(json.dumps(base))
        r.pop("posture", None)     # the fitted tables name CAD-60's activities, which this changes
        r.pop("views", None)
        r["sources"]["activities"] = acts
        with pytest.raises(ValueError, match=match):
            check_recipe(parse_recipe(r, source="x.toml"))
    r = load_recipe("datasets/sim2real.toml")
    assert sorted(r.sources.activities) == sorted(ACTIVITIES) and r.sources.cad60 is None


def test_split_real_needs_both_subject_pairs():
    train, test = split_real(_real())
    assert {s.meta["subject"] for s in train} == {"data1", "data2"}
    assert {s.meta["subject"] for s in test} == {"data3", "data4"}
    with pytest.raises(ValueError, match="test subjects"):
        split_real([s for s in _real() if s.meta["subject"] != "data4"])


def test_protocol_on_one_distribution_keeps_the_ratio_near_one():
    real = _real()
    synthetic = _renamed(make_dataset(subjects=("s1", "s2", "s3"), activities=tuple(NAMES)))
    res = run_sim2real(real, synthetic, approach=2, seeds=(0, 1), classifier="rf", discriminator_trees=20)
    for key in ("sequence_accuracy_sim", "sequence_accuracy_real", "sequence_ratio", "window_recall_sim",
                "window_recall_real", "window_ratio", "discriminator_auc", "per_activity", "per_seed",
                "settings", "top_features"):
        assert key in res, key
    assert res["sequence_accuracy_real"] == 1.0 and res["sequence_accuracy_sim"] == 1.0
    assert res["sequence_ratio"] == pytest.approx(1.0) and res["window_ratio"] > 0.9
    assert set(res["per_activity"]) == set(NAMES.values())
    m = res["per_activity"]["brushing teeth"]
    assert m["test_sequences"] == 2 and m["sequence_hits_sim"] == 2
    assert isinstance(m["windows_taken_for_sim"], dict) and "windows_taken_for_real" in m
    assert len(res["per_seed"]) == 2 and res["settings"]["counts"]["real_test_sequences"] == 6
    assert res["top_features"][0]["name"]  # named by recognizer.selection.feature_names
    # the reference AUC of two groups of real people (training vs test subjects), per activity too
    assert 0.0 <= res["discriminator_auc_real_pairs"] <= 1.0
    assert all(0.0 <= m["discriminator_auc_real_pairs"] <= 1.0 for m in res["per_activity"].values())
    gap = res["motion_gap"]                  # real training subjects vs synthetic, per activity
    assert set(gap) == set(NAMES.values())
    assert all(0.0 <= w["distance_m"] < 0.2 for g in gap.values() for w in g["worst"])   # one generator
    with pytest.raises(ValueError, match="CAD-60 does not have"):
        run_sim2real(real, make_dataset(subjects=("s1",), activities=("wave",)), seeds=(0,))


@pytest.fixture(scope="module")
def cad60_like(tmp_path_factory):
    root = tmp_path_factory.mktemp("cad60like")
    seqs = _real()
    for i, s in enumerate(seqs):
        s.meta["id"] = f"{1000000000 + i:010d}"
    write_dataset(seqs, root)
    return root


TINY = """name = "sim2real-test"
seed = 7
[sources]
builtin = true
cad60 = "{cad60}"
activities = ["brushing teeth", "cooking (stirring)", "drinking water"]
[subjects]
count = 2
height_m = [1.6, 1.8]
[clips]
per_activity = 1
duration_s = [3.0, 4.0]
[perturb]
distance_m = [2.0, 3.0]
[camera]
height_m = [1.0, 1.2]
"""


def test_cli_writes_the_json_keys(cad60_like, tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(cad60=""))
    out = tmp_path / "s2r.json"
    argv = ["--data", str(cad60_like), "--recipe", str(path), "--seeds", "2", "--classifier", "rf",
            "--cache", str(tmp_path / "cache"), "--json", str(out), "--quiet"]
    assert main_sim2real(argv) == 0
    report = json.loads(out.read_text())
    assert next(iter(report)) == "written_by" and report["written_by"] == "harsim sim2real"
    for key in ("sequence_accuracy_sim", "sequence_accuracy_real", "sequence_ratio", "window_recall_sim",
                "window_recall_real", "window_ratio", "discriminator_auc", "discriminator_auc_real_pairs",
                "per_activity", "per_seed"):
        assert key in report, key
    assert report["settings"]["seeds"] == [0, 1] and report["settings"]["recipe_name"] == "sim2real-test"
    assert "sequence accuracy" in capsys.readouterr().out
    assert main_sim2real(argv) == 0  # its own file: rewritten
    foreign = tmp_path / "foreign.json"
    foreign.write_text("{}")
    assert main_sim2real(argv[:-3] + ["--json", str(foreign), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    path.write_text(TINY.format(cad60=cad60_like))
    assert main_sim2real(argv + ["--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sources.cad60 is set" in err[0]


@pytest.mark.cad60
def test_cad60_split_is_30_and_30(cad60_dir):
    from recognizer.cad60 import read_dataset  # noqa: PLC0415

    train, test = split_real(read_dataset(cad60_dir))
    assert len(train) == 30 and len(test) == 30
    assert {s.activity for s in test} == set(ACTIVITIES)


def test_body_frame_drops_placement_and_heading():
    from recognizer.skeleton import J

    seq = make_dataset(subjects=("s1",), activities=("wave",), n_frames=60)[0]
    B = body_frame(seq.positions)
    assert np.allclose(B[:, J["TORSO"]], 0.0)
    assert np.allclose(B[:, J["NECK"], [0, 2]], 0.0, atol=1e-9) and (B[:, J["NECK"], 1] > 0).all()
    assert (B[:, J["R_SHOULDER"], 0] > B[:, J["L_SHOULDER"], 0]).all()
    # turned by 60 degrees about the vertical and moved: the same body-frame positions
    c, s = np.cos(np.radians(60)), np.sin(np.radians(60))
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    moved = seq.positions @ R.T + np.array([0.4, -0.1, 0.7])
    assert np.allclose(body_frame(moved), B, atol=1e-9)


def test_motion_gap_names_the_joint_that_moved():
    from recognizer.skeleton import J

    real = make_dataset(subjects=("s1", "s2"), activities=("wave",), n_frames=60)
    synthetic = make_dataset(subjects=("s3",), activities=("wave",), n_frames=60)
    for q in synthetic:
        q.positions = q.positions.copy()
        q.positions[:, J["L_HAND"], 1] -= 0.3          # the synthetic left hand 30 cm lower
    g = motion_gap(real, synthetic)["wave"]
    assert g["worst"][0]["joint"] == "L_HAND" and g["worst"][0]["distance_m"] > 0.25


def test_tune_tests_on_the_tuning_subjects_only():
    from harsim.studies.sim2real import format_tune, run_tune

    real = _real()
    synthetic = _renamed(make_dataset(subjects=("s1", "s2", "s3"), activities=tuple(NAMES)))
    res = run_tune(real, [synthetic, synthetic], approach=2, seeds=(0,), classifier="rf")
    assert res["mode"] == "tune" and res["tested_on"] == ["data1", "data2"] and res["draws"] == 2
    assert res["settings"]["test_sequences"] == 6                          # data1-2 only
    assert res["sequence_accuracy_sim"] == 1.0 and res["per_draw"][0] == res["per_draw"][1]
    assert set(res["per_activity"]) == set(NAMES.values()) and len(res["runs"]) == 2
    unseen = [s for s in real if s.meta["subject"] in ("data3", "data4")]
    for s in unseen:                                                        # subjects 3-4 never read
        s.positions = s.positions * np.nan
    assert run_tune(real, [synthetic], approach=2, seeds=(0,), classifier="rf")["sequence_accuracy_sim"] == 1.0
    assert "discriminator_auc" not in res
    with_disc = run_tune(real, [synthetic], approach=2, seeds=(0,), classifier="rf", discriminator_draws=1,
                         discriminator_trees=20)
    assert 0.0 <= with_disc["discriminator_auc"] <= 1.0 and with_disc["discriminator_draws"] == 1
    assert set(with_disc["discriminator_per_activity"]) <= set(NAMES.values())
    assert len(with_disc["discriminator_top_features"]) == 5 and all(isinstance(f, str) and "[" in f
                                                                     for f in with_disc["discriminator_top_features"])
    assert "discriminator AUC" in format_tune({**with_disc, "recipe_seeds": [7]})
    with pytest.raises(ValueError, match="no synthetic draws"):
        run_tune(real, [], seeds=(0,))


def test_cli_tune_writes_the_draws(cad60_like, tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(cad60=""))
    out = tmp_path / "tune.json"
    argv = ["--data", str(cad60_like), "--recipe", str(path), "--tune", "--draws", "2", "--classifier", "rf",
            "--cache", str(tmp_path / "cache"), "--json", str(out), "--quiet"]
    assert main_sim2real(argv) == 0
    report = json.loads(out.read_text())
    assert report["written_by"] == "harsim sim2real" and report["mode"] == "tune"
    assert report["recipe_seeds"] == [7, 8] and report["settings"]["seeds"] == [0, 1, 2]
    assert "draw 1 (recipe seed 8)" in capsys.readouterr().out
    bad = [a if a != "2" else "0" for a in argv]                           # --draws 0
    assert main_sim2real(bad) == 2 and "--draws must be >= 1" in capsys.readouterr().err
    assert main_sim2real(argv + ["--discriminator-draws", "3"]) == 2
    assert "--discriminator-draws must be in 0..--draws (2)" in capsys.readouterr().err
    assert main_sim2real([a for a in argv if a != "--tune"] + ["--discriminator-draws", "1"]) == 2
    assert "--discriminator-draws applies to --tune" in capsys.readouterr().err
