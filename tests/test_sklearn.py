"""DEForestClassifier as a scikit-learn classifier (issue 10).

scikit-learn's own estimator checks run on it; the one check that cannot apply
is declared through scikit-learn's mechanism (``expected_failed_checks``) with
its reason, and listed in the README.
"""

import numpy as np
import pandas as pd
import pytest
from sklearn.base import clone, is_classifier
from sklearn.exceptions import NotFittedError as SklearnNotFittedError
from sklearn.model_selection import GridSearchCV, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.estimator_checks import parametrize_with_checks

from recognizer.forest import DEForestClassifier, NotFittedError
from tests.test_forest import blobs

#: The checks that cannot pass, with why (the README lists them too).
EXPECTED_FAILED_CHECKS = {
    "check_sample_weight_equivalence_on_dense_data": (
        "sample_weight is not equivalent to removing/repeating samples: the bootstrap and the DE "
        "search draw rows by position, so repeated rows change every random draw (scikit-learn "
        "declares the same for its RandomForestClassifier)."
    ),
}


def _expected_failed(estimator):
    return EXPECTED_FAILED_CHECKS


@parametrize_with_checks([DEForestClassifier(n_estimators=10, random_state=0)],
                         expected_failed_checks=_expected_failed)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def test_declared_exceptions_stay_few():
    # The bar: at most 3 declared exceptions, tags that skip checks included.
    tags = DEForestClassifier().__sklearn_tags__()
    skipping = [tags.non_deterministic, tags.classifier_tags.poor_score, tags.no_validation,
                tags._skip_test]
    assert len(EXPECTED_FAILED_CHECKS) + sum(map(bool, skipping)) <= 3
    assert is_classifier(DEForestClassifier())
    assert issubclass(NotFittedError, SklearnNotFittedError)


def _data(seed=0):
    X, y = blobs(n_per_class=30, n_classes=3, n_features=6, spread=1.5, seed=seed)
    return X, y


def test_pipeline_cross_val_and_grid_search_give_finite_scores():
    X, y = _data()
    pipe = make_pipeline(StandardScaler(), DEForestClassifier(n_estimators=8, random_state=0))
    scores = cross_val_score(pipe, X, y, cv=3)
    assert np.all(np.isfinite(scores)) and scores.mean() > 0.6
    grid = GridSearchCV(pipe, {"deforestclassifier__n_iter": [2, 6]}, cv=3, error_score="raise").fit(X, y)
    assert np.isfinite(grid.best_score_)
    assert grid.best_params_["deforestclassifier__n_iter"] in (2, 6)


def test_dataframe_feature_names_are_checked_and_saved(tmp_path):
    X, y = _data()
    df = pd.DataFrame(X, columns=[f"f{i}" for i in range(X.shape[1])])
    clf = DEForestClassifier(n_estimators=6, random_state=0).fit(df, y)
    assert list(clf.feature_names_in_) == list(df.columns)
    assert np.array_equal(clf.predict(df), clf.predict(X))
    with pytest.raises(ValueError, match="feature names"):
        clf.predict(df[df.columns[::-1]])
    loaded = DEForestClassifier.load(clf.save(tmp_path / "f.npz"))
    assert list(loaded.feature_names_in_) == list(df.columns)
    with pytest.raises(ValueError, match="feature names"):
        loaded.predict(df[df.columns[::-1]])
    plain = DEForestClassifier(n_estimators=6, random_state=0).fit(X, y)
    assert not hasattr(plain, "feature_names_in_")
    assert not hasattr(DEForestClassifier.load(plain.save(tmp_path / "p.npz")), "feature_names_in_")


def test_float32_and_float64_give_the_same_forest():
    X, y = _data(1)
    a = DEForestClassifier(n_estimators=6, random_state=0).fit(X.astype(np.float32), y)
    b = DEForestClassifier(n_estimators=6, random_state=0).fit(X.astype(np.float32).astype(np.float64), y)
    assert np.array_equal(a.coefficients_, b.coefficients_)
    assert np.array_equal(a.predict_proba(X.astype(np.float32)), b.predict_proba(X.astype(np.float32)))


@pytest.mark.parametrize("bootstrap", [True, False])
def test_unit_and_constant_weights_are_no_weights(bootstrap):
    X, y = _data(2)
    ref = DEForestClassifier(n_estimators=6, bootstrap=bootstrap, random_state=3).fit(X, y)
    for w in (np.ones(len(y)), np.full(len(y), 2.5)):
        got = DEForestClassifier(n_estimators=6, bootstrap=bootstrap, random_state=3).fit(X, y, sample_weight=w)
        assert np.array_equal(got.values_, ref.values_) and np.array_equal(got.coefficients_, ref.coefficients_)


@pytest.mark.parametrize("bootstrap", [True, False])
def test_zero_weight_rows_are_as_if_removed(bootstrap):
    X, y = _data(3)
    rng = np.random.default_rng(0)
    w = (rng.random(len(y)) > 0.3).astype(float)
    keep = w > 0
    ref = DEForestClassifier(n_estimators=6, bootstrap=bootstrap, random_state=1).fit(X[keep], y[keep])
    got = DEForestClassifier(n_estimators=6, bootstrap=bootstrap, random_state=1).fit(X, y, sample_weight=w)
    assert np.array_equal(got.predict_proba(X), ref.predict_proba(X))


def test_weighted_node_statistics_without_bootstrap():
    # Without bootstrap the root's class fractions are the weighted class shares.
    X, y = _data(4)
    w = np.where(y == 0, 3.0, 1.0)
    clf = DEForestClassifier(n_estimators=3, bootstrap=False, random_state=0).fit(X, y, sample_weight=w)
    roots = clf.tree_offsets_[:-1]
    share0 = (3.0 * np.sum(y == 0)) / w.sum()
    assert np.allclose(clf.values_[roots, 0], share0)
    assert np.allclose(clf.values_.sum(axis=1), 1.0)


def test_weights_move_the_answers():
    # Overlapping classes: up-weighting one class makes it win more often, in both modes.
    rng = np.random.default_rng(5)
    X = rng.normal(size=(300, 4))
    y = (X[:, 0] + rng.normal(scale=1.5, size=300) > 0).astype(int)
    for bootstrap in (True, False):
        plain = DEForestClassifier(n_estimators=10, bootstrap=bootstrap, random_state=0).fit(X, y)
        heavy = DEForestClassifier(n_estimators=10, bootstrap=bootstrap, random_state=0).fit(
            X, y, sample_weight=np.where(y == 1, 5.0, 1.0))
        assert heavy.predict_proba(X)[:, 1].mean() > plain.predict_proba(X)[:, 1].mean() + 0.05


@pytest.mark.parametrize("w, match", [
    (np.ones(5), "shape"), (-np.ones(90), "non-negative"), (np.zeros(90), "zero"),
    (np.full(90, np.nan), "NaN"), (np.array(["a"] * 90), "numeric"),
])
def test_bad_sample_weight(w, match):
    X, y = _data()
    with pytest.raises(ValueError, match=match):
        DEForestClassifier(n_estimators=2).fit(X, y, sample_weight=w)


def test_weighted_forest_survives_save_and_load(tmp_path):
    X, y = _data(6)
    w = np.linspace(0.5, 2.0, len(y))
    clf = DEForestClassifier(n_estimators=5, bootstrap=False, unknown_threshold=0.6, unknown_label=-7,
                             random_state=0).fit(X, y, sample_weight=w)
    loaded = DEForestClassifier.load(clf.save(tmp_path / "w.npz"))
    assert loaded.get_params() == clf.get_params()
    assert np.array_equal(loaded.predict(X), clf.predict(X))
    assert clone(loaded).get_params() == clf.get_params()
