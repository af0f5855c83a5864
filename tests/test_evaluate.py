"""The evaluation protocol: metrics, leave-one-subject-out, report and plots."""

import json

import numpy as np
import pytest

from recognizer.evaluate import EvalConfig, confusion, evaluate_cad60, fold_metrics, format_report, plot_confusions
from recognizer.seed_results import seed_average
from recognizer.selection import SelectionConfig
from recognizer.skeleton import UNKNOWN
from synthetic import make_dataset

LOCS = {"room a": ("wave", "stir", "still"), "room b": ("wave", "drink")}


def test_seed_averages_without_random_still_match_the_issue():
    # The seed's own rows, random+still left out (figures quoted in issue 2).
    assert seed_average(1, "random-forest") == pytest.approx((86.44, 81.42), abs=0.01)
    assert seed_average(2, "random-forest") == pytest.approx((77.82, 73.60), abs=0.01)
    assert seed_average(2, "de-forest") == pytest.approx((78.06, 75.26), abs=0.01)
    # and with them, the seed's printed overall averages
    assert seed_average(2, "de-forest", include_random_still=True) == pytest.approx((82.58, 80.79), abs=0.01)
    assert seed_average(1, "de-forest") is None


def test_unknown_lowers_recall_but_not_precision():
    y_true = np.array(["a", "a", "a", "b"], dtype=object)
    y_pred = np.array(["a", UNKNOWN, UNKNOWN, "b"], dtype=object)
    m = fold_metrics(y_true, y_pred, ["a", "b"])
    assert m["a"] == pytest.approx((100.0, 100.0 / 3))
    assert m["b"] == pytest.approx((100.0, 100.0))
    cm = confusion(y_true, y_pred, ["a", "b"])
    assert cm.tolist() == [[1, 0, 2], [0, 1, 0]]


def test_never_predicted_class_has_zero_precision():
    m = fold_metrics(np.array(["a", "b"], dtype=object), np.array(["a", "a"], dtype=object), ["a", "b"])
    assert m["b"] == (0.0, 0.0)
    assert m["a"] == pytest.approx((50.0, 100.0))


@pytest.mark.parametrize("approach", [1, 2])
@pytest.mark.parametrize("classifier", ["de-forest", "random-forest"])
def test_protocol_on_separable_synthetic_data(approach, classifier, tmp_path):
    seqs = make_dataset(n_frames=300)
    cfg = EvalConfig(selection=SelectionConfig(approach=approach), classifier=classifier, n_estimators=20,
                     n_jobs=1)
    res = evaluate_cad60(seqs, cfg, locations=LOCS)
    assert set(res["locations"]) == set(LOCS)
    assert res["n_features"] == {1: 566, 2: 264}[approach]
    # 3 training subjects x activities x (original + mirrored) windows
    assert res["train_examples_mean"] > 0
    assert res["overall"]["precision"] > 80 and res["overall"]["recall"] > 80
    for loc, acts in LOCS.items():
        cm = np.array(res["locations"][loc]["confusion"])
        assert cm.shape == (len(acts), len(acts) + 1)
    text = format_report(res)
    assert "Overall average" in text and "room a" in text
    json.dumps(res)  # JSON-ready
    paths = plot_confusions(res, tmp_path)
    assert len(paths) == 2 and all(p.stat().st_size > 1000 for p in paths)


def test_same_seed_same_result():
    seqs = make_dataset(n_frames=240)
    cfg = EvalConfig(n_estimators=10, n_jobs=1, seed=3)
    a = evaluate_cad60(seqs, cfg, locations=LOCS)
    b = evaluate_cad60(seqs, cfg, locations=LOCS)
    assert a["locations"] == b["locations"]


def test_protocol_needs_two_subjects():
    seqs = make_dataset(subjects=("s1",))
    with pytest.raises(ValueError, match="at least 2 subjects"):
        evaluate_cad60(seqs, EvalConfig(n_estimators=2), locations=LOCS)


def test_augment_uses_training_subjects_only():
    seqs = make_dataset(n_frames=240)
    # variants of subject s1 only: they may train the folds that test s2..s4, never s1's
    extra = [s for s in make_dataset(subjects=("s1",), n_frames=240)]
    for s in extra:
        s.meta["id"] += "-variant"
    cfg = EvalConfig(n_estimators=5, n_jobs=1)
    res = evaluate_cad60(seqs, cfg, locations={"room": ("wave", "still")}, augment=extra, augment_policy="always")
    added = res["augment"]["train_examples_added"]
    assert res["subjects"][0] == "s1" and added[0] == 0 and all(a > 0 for a in added[1:])
    with pytest.raises(ValueError, match="not among"):
        bad = make_dataset(subjects=("s9",), n_frames=120)
        evaluate_cad60(seqs, cfg, locations={"room": ("wave",)}, augment=bad)


def _poison(subjects=("s1", "s2", "s3", "s4")):
    """Variants whose labels lie: 'stir' motions labelled 'wave' and 'wave' motions labelled 'stir'."""
    out = []
    for s in make_dataset(subjects=subjects, activities=("wave", "stir"), n_frames=240):
        s.activity = {"wave": "stir", "stir": "wave"}[s.activity]
        s.labels[:] = s.activity
        s.meta["id"] += "-variant"
        out.append(s)
    return out


def test_validated_augmentation_refuses_variants_that_hurt_the_training_subjects():
    seqs = make_dataset(n_frames=240)
    cfg = EvalConfig(n_estimators=8, n_jobs=1)
    room = {"room": ("wave", "stir")}
    without = evaluate_cad60(seqs, cfg, locations=room)
    always = evaluate_cad60(seqs, cfg, locations=room, augment=_poison(), augment_policy="always")
    validated = evaluate_cad60(seqs, cfg, locations=room, augment=_poison())
    assert always["augment"]["folds_augmented"] == 4
    assert always["overall"]["recall"] < without["overall"]["recall"] - 10          # the lies cost
    folds = validated["augment"]["folds"]
    assert validated["augment"]["policy"] == "validated" and len(folds) == 4
    assert validated["augment"]["folds_augmented"] == 0
    for f in folds:       # inner (precision, recall): worse with the variants, decided from training subjects
        assert sum(f["inner_with"]) < sum(f["inner_without"])
    assert validated["locations"] == without["locations"]                           # nothing added, same forests
    assert set(validated["locations"]["room"]["per_subject"]) == {"s1", "s2", "s3", "s4"}


def test_validated_augmentation_keeps_variants_that_help():
    seqs = make_dataset(n_frames=240)
    honest = [s for s in make_dataset(subjects=("s1", "s2", "s3", "s4"), n_frames=240)]
    for s in honest:
        s.meta["id"] += "-variant"
    res = evaluate_cad60(seqs, EvalConfig(n_estimators=8, n_jobs=1), locations={"room": ("wave", "stir")},
                         augment=honest)
    assert res["augment"]["folds_augmented"] >= 1
    with pytest.raises(ValueError, match="augment_policy"):
        evaluate_cad60(seqs, EvalConfig(n_estimators=2), locations={"room": ("wave", "stir")}, augment=honest,
                       augment_policy="sometimes")


def test_short_policy_keeps_or_drops_one_window_sequences():
    from synthetic import make_sequence

    seqs = make_dataset(n_frames=240)
    short = make_sequence("wave", "s1", seed=99, n_frames=25)        # one key pose only: one whole window
    short.meta["id"] = "short-wave"
    seqs.append(short)
    cfg = EvalConfig(n_estimators=5, n_jobs=1)
    room = {"room": ("wave", "still")}
    keep = evaluate_cad60(seqs, cfg, locations=room)
    drop = evaluate_cad60(seqs, cfg, locations=room, short_policy="drop")
    assert "short-wave" in keep["short_sequences"] and keep["short_policy"] == "keep"
    assert drop["short_sequences"] == keep["short_sequences"] and drop["short_policy"] == "drop"
    assert drop["train_examples_mean"] < keep["train_examples_mean"]
    assert "dropped (--short)" in format_report(drop)
    with pytest.raises(ValueError, match="short_policy"):
        evaluate_cad60(seqs, cfg, locations=room, short_policy="pad")
