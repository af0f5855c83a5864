"""The unknown rule scaled to the number of classes (issue 9 item 3): min(0.45, 2 / n_classes)."""

import argparse

import numpy as np
import pytest

from recognizer.cli import main, unknown_threshold_arg
from recognizer.evaluate import EvalConfig, evaluate_cad60, format_report
from recognizer.forest import (AUTO, SEED_UNKNOWN_THRESHOLD, DEForestClassifier, resolve_unknown_threshold,
                               unknown_threshold_for)
from recognizer.model import ActivityModel
from recognizer.selection import SelectionConfig
from synthetic import make_dataset


@pytest.mark.parametrize("n, expected", [(1, 0.45), (2, 0.45), (3, 0.45), (4, 0.45), (5, 0.4), (8, 0.25),
                                         (12, 1 / 6), (20, 0.1)])
def test_scaled_rule_gives_the_seeds_values(n, expected):
    # the seed: 0.45 with CAD-60's 3-4 activities per location, 0.25 with its own 8
    assert unknown_threshold_for(n) == pytest.approx(expected)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "4"])
def test_scaled_rule_refuses_bad_class_counts(bad):
    with pytest.raises(ValueError, match="n_classes"):
        unknown_threshold_for(bad)


def test_resolve_keeps_numbers_and_refuses_other_strings():
    assert resolve_unknown_threshold(0.3, 12) == 0.3
    assert resolve_unknown_threshold(AUTO, 12) == pytest.approx(1 / 6)
    for bad in ("Auto", "0.3", 1.5, float("nan")):
        with pytest.raises(ValueError, match="unknown_threshold"):
            resolve_unknown_threshold(bad, 4)


def test_cli_type():
    assert unknown_threshold_arg("auto") == AUTO and unknown_threshold_arg(" AUTO ") == AUTO
    assert unknown_threshold_arg("0.45") == 0.45 and unknown_threshold_arg("0") == 0.0
    for bad in ("1", "1.2", "-0.1", "high", "nan"):
        with pytest.raises(argparse.ArgumentTypeError, match="auto"):
            unknown_threshold_arg(bad)


def test_the_bare_estimator_stays_a_plain_classifier():
    assert DEForestClassifier().unknown_threshold == 0.0


def _named(n, subjects=("s1", "s2")):
    """Sequences of ``n`` distinct activity names (the 4 synthetic motions; the second subject's copies of
    the first ones renamed when n > 4: the rule counts classes, not motions)."""
    seqs = make_dataset(subjects=subjects, activities=("wave", "stir", "still", "drink"), n_frames=200)
    extra = n - 4
    for s in seqs:
        if s.meta["subject"] == subjects[-1] and extra > 0 and s.activity in ("wave", "stir", "still", "drink")[:extra]:
            s.activity = f"{s.activity}-b"
            s.labels[:] = s.activity
    return [s for s in seqs if n >= 4 or s.activity in ("wave", "stir", "still", "drink")[:n]]


def _fit(n_activities, **kw):
    return ActivityModel(SelectionConfig(approach=2), DEForestClassifier(n_estimators=4, random_state=0),
                         **kw).fit(_named(n_activities))


@pytest.mark.parametrize("n", [3, 6])
def test_model_resolves_auto_at_fit_from_its_classes(n, tmp_path):
    model = _fit(n, unknown_threshold=AUTO)
    assert len(model.classes_) == n
    assert model.forest.unknown_threshold == pytest.approx(min(0.45, 2 / n))
    # the resolved share is what the file keeps
    loaded = ActivityModel.load(model.save(tmp_path / "m.npz"))
    assert loaded.forest.unknown_threshold == pytest.approx(min(0.45, 2 / n))


def test_model_default_is_auto_and_an_explicit_forest_keeps_its_own():
    assert ActivityModel().unknown_threshold == AUTO
    model = _fit(6)                                   # a forest given, no unknown_threshold: its own (0.0)
    assert model.forest.unknown_threshold == 0.0
    assert _fit(6, unknown_threshold=SEED_UNKNOWN_THRESHOLD).forest.unknown_threshold == 0.45
    with pytest.raises(ValueError, match="unknown_threshold"):
        ActivityModel(unknown_threshold="sometimes")


def test_protocol_auto_keeps_the_seeds_045_per_location():
    locs = {"room a": ("wave", "stir", "still"), "room b": ("wave", "drink")}
    seqs = make_dataset(n_frames=240)
    kw = dict(selection=SelectionConfig(approach=2), n_estimators=8, n_jobs=1)
    auto = evaluate_cad60(seqs, EvalConfig(**kw), locations=locs)
    seed = evaluate_cad60(seqs, EvalConfig(unknown_threshold=0.45, **kw), locations=locs)
    assert auto["unknown_threshold"] == AUTO
    assert auto["unknown_threshold_used"] == {"room a": 0.45, "room b": 0.45}
    # the CAD-60 protocol is unchanged: the same forests, the same figures as the seed's 0.45
    assert auto["locations"] == seed["locations"]
    assert "unknown threshold auto: 0.45" in format_report(auto)
    with pytest.raises(ValueError, match="unknown_threshold"):
        EvalConfig(unknown_threshold="never")


def test_cli_train_prints_the_resolved_threshold(tmp_path, capsys):
    from recognizer.cad60 import write_dataset

    seqs = _named(5, subjects=("data1", "data2"))
    for i, s in enumerate(seqs):
        s.meta["id"] = f"{3000000000 + i:010d}"
    write_dataset(seqs, tmp_path / "five", strict=False)
    out = tmp_path / "five.npz"
    assert main(["train", "--data", str(tmp_path / "five"), "--out", str(out)]) == 0
    assert "unknown threshold 0.4 (auto)" in capsys.readouterr().out
    assert ActivityModel.load(out).forest.unknown_threshold == pytest.approx(0.4)
    assert main(["train", "--data", str(tmp_path / "five"), "--out", str(out), "--force",
                 "--unknown-threshold", "0.45"]) == 0
    assert ActivityModel.load(out).forest.unknown_threshold == pytest.approx(0.45)
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path / "five"), "--out", str(out), "--unknown-threshold", "2"])
