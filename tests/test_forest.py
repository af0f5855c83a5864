"""Properties of the DE random forest (recognizer.forest and its numba kernels)."""

import doctest
import json

import numba
import numpy as np
import pytest

import recognizer.forest
from recognizer import _forest_kernels as K
from recognizer.forest import (
    FORMAT_VERSION,
    UNKNOWN,
    DEForestClassifier,
    NotFittedError,
    seed_random_forest,
)

ARRAYS = ("n_nodes_", "tree_offsets_", "children_left_", "children_right_",
          "features_", "coefficients_", "values_")


def blobs(n_per_class=60, n_classes=4, n_features=20, spread=3.0, seed=0):
    """Gaussian blobs: unit-variance clusters around N(0, spread^2) centres."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(scale=spread, size=(n_classes, n_features))
    y = np.repeat(np.arange(n_classes), n_per_class)
    X = centres[y] + rng.normal(size=(len(y), n_features))
    order = rng.permutation(len(y))
    return X[order], y[order]


def same_trees(a, b):
    return all(np.array_equal(getattr(a, name), getattr(b, name)) for name in ARRAYS)


@pytest.fixture(scope="module")
def fitted():
    X, y = blobs(n_per_class=40, n_classes=3, n_features=8, spread=1.0)
    clf = DEForestClassifier(n_estimators=15, random_state=0).fit(X, y)
    return clf, X, y


# --- kernels -------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_chi2_is_left_branch_of_pearson(seed):
    # Eq 2.6 as printed keeps the left-branch terms only; that equals p_R times
    # the textbook two-branch Pearson statistic.
    rng = np.random.default_rng(seed)
    ct = rng.integers(1, 30, size=4)
    cl = rng.integers(0, ct + 1)
    while not 0 < cl.sum() < ct.sum():
        cl = rng.integers(0, ct + 1)
    m, nl = ct.sum(), cl.sum()
    observed = np.stack([cl, ct - cl]).astype(float)
    expected = np.outer([nl / m, 1 - nl / m], ct)
    pearson = ((observed - expected) ** 2 / expected).sum()
    got = K.chi2_left(cl, ct, 4, nl, m)
    assert got == pytest.approx((1 - nl / m) * pearson)


def test_chi2_edge_cases():
    ct = np.array([2, 2, 0])
    assert K.chi2_left(np.array([0, 0, 0]), ct, 3, 0, 4) == 0.0  # p_L = 0
    assert K.chi2_left(ct.copy(), ct, 3, 4, 4) == 0.0  # p_L = 1
    # A perfect split of 2 + 2 samples is no evidence at 90%: 2.0 < 2.71.
    assert K.chi2_left(np.array([2, 0, 0]), ct, 3, 2, 4) == pytest.approx(2.0)


def test_entropy_drop():
    ct = np.array([4, 4])
    xlogx = np.array([c * np.log2(c) if c else 0.0 for c in range(9)])
    parent = xlogx[8] - xlogx[ct].sum()
    assert K.entropy_drop(np.array([4, 0]), ct, 2, 4, 8, parent, xlogx) == pytest.approx(1.0)
    assert K.entropy_drop(np.array([2, 2]), ct, 2, 4, 8, parent, xlogx) == pytest.approx(0.0)
    assert K.entropy_drop(ct.copy(), ct, 2, 8, 8, parent, xlogx) == 0.0  # one-sided


@pytest.mark.parametrize("k", range(1, 10))
def test_project_is_the_sequential_sum_used_in_prediction(k):
    # Training partitions and prediction must agree bit for bit.
    rng = np.random.default_rng(k)
    Z = rng.normal(size=(k, 37)) * 10.0 ** rng.integers(-3, 4, size=(k, 1))
    a = rng.normal(size=k)
    proj = np.empty(37)
    K.project(Z, 37, k, a, proj)
    expected = np.zeros(37)
    for j in range(k):
        expected = expected + a[j] * Z[j]
    assert np.array_equal(proj, expected)


def test_rng_is_uniform_and_reproducible():
    state = np.array([1, 2, 3, 4], np.uint64)
    u = np.array([K.rng_uniform(state) for _ in range(20000)])
    assert 0.0 <= u.min() and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01
    state2 = np.array([1, 2, 3, 4], np.uint64)
    assert K.rng_uniform(state2) == u[0]


# --- the estimator ---------------------------------------------------------------


@pytest.mark.parametrize("labels", ["int", "str"])
@pytest.mark.parametrize("options", [{}, {"bootstrap": False}, {"max_features": 3}])
def test_proba_rows_sum_to_one_and_argmax_is_predict(labels, options):
    X, y = blobs(n_per_class=30, n_classes=3, n_features=6, spread=1.0)
    if labels == "str":
        y = np.array(["walk", "sit", "drink"])[y]
    clf = DEForestClassifier(n_estimators=10, random_state=1, **options).fit(X, y)
    proba = clf.predict_proba(X)
    assert proba.shape == (len(X), 3)
    assert np.allclose(proba.sum(axis=1), 1.0)
    assert (proba >= 0).all()
    assert np.array_equal(clf.classes_, np.unique(y))
    assert np.array_equal(clf.classes_[proba.argmax(axis=1)], clf.predict(X))
    for i in range(5):
        assert np.allclose(clf.predict_proba_one(X[i]), proba[i])
        assert clf.predict_one(X[i]) == clf.predict(X[i:i + 1])[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_oblique_separable_problem_is_split_by_the_root(seed):
    # label = [x1 + 2 x2 < 1.5], margin 0.2: one oblique split a.x < 1 with
    # a = (1/1.5, 2/1.5) separates it. The seed's DE (12 x 6) only approximates
    # the best split; 40 x 40 finds the exact separation for every seed here.
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 1, size=(400, 2))
    score = X[:, 0] + 2 * X[:, 1] - 1.5
    X, y = X[np.abs(score) > 0.2][:200], (score[np.abs(score) > 0.2] < 0)[:200]
    clf = DEForestClassifier(n_estimators=1, bootstrap=False, max_features=2,
                             n_pop=40, n_iter=40, random_state=seed).fit(X, y)
    assert clf.n_nodes_.tolist() == [3]
    assert clf.children_left_[0] >= 0
    leaves = [clf.children_left_[0], clf.children_right_[0]]
    assert np.all(np.isin(clf.values_[leaves], [0.0, 1.0]))
    assert clf.score(X, y) == 1.0


@pytest.mark.parametrize("seed", range(4))
def test_split_no_better_than_random_makes_root_a_leaf(seed):
    # Alternating labels on a line: every split a.x < 1 is an interval cut
    # with some entropy gain, but its chi-squared (Eq 2.6) is at most 1 < 2.71.
    X = np.arange(20.0)[:, None] + 1.0
    y = np.arange(20) % 2
    clf = DEForestClassifier(n_estimators=3, bootstrap=False, random_state=seed).fit(X, y)
    assert clf.n_nodes_.tolist() == [1, 1, 1]
    assert np.allclose(clf.values_, 0.5)
    # With the stop disabled the same data is split.
    deep = DEForestClassifier(n_estimators=3, bootstrap=False, chi2_threshold=0.0,
                              random_state=seed).fit(X, y)
    assert (deep.n_nodes_ > 1).all()


def test_pure_node_is_a_leaf():
    X, _ = blobs(n_per_class=10, n_classes=2, n_features=3)
    clf = DEForestClassifier(n_estimators=4, random_state=0).fit(X, np.full(len(X), 7))
    assert clf.n_nodes_.tolist() == [1, 1, 1, 1]
    assert (clf.predict(X) == 7).all()


def test_constant_features():
    X, y = blobs(n_per_class=20, n_classes=2, n_features=3, spread=8.0)
    X_const = np.hstack([X, np.full((len(X), 1), 3.7)])
    clf = DEForestClassifier(n_estimators=3, max_features=4, bootstrap=False,
                             random_state=0).fit(X_const, y)
    internal = clf.children_left_ >= 0
    constant_used = clf.features_[internal] == 3
    assert constant_used.any()
    assert (clf.coefficients_[internal][constant_used] == 0.0).all()
    assert clf.score(X_const, y) == 1.0
    # No feature varies: nothing can split, every tree is a leaf.
    flat = DEForestClassifier(n_estimators=2, random_state=0).fit(np.ones((10, 2)), np.arange(10) % 2)
    assert flat.n_nodes_.tolist() == [1, 1]


def test_xor_is_fitted_perfectly():
    rng = np.random.default_rng(0)
    corners = np.array([[0, 0], [0, 3], [3, 0], [3, 3]], float) + 1.0
    X = np.repeat(corners, 25, axis=0) + rng.normal(scale=0.3, size=(100, 2))
    y = np.repeat([0, 1, 1, 0], 25)
    clf = DEForestClassifier(n_estimators=5, bootstrap=False, random_state=0).fit(X, y)
    assert clf.score(X, y) == 1.0


def test_training_rows_reach_the_leaves_they_were_counted_in():
    X, y = blobs(n_per_class=30, n_classes=3, n_features=5, spread=1.0, seed=3)
    clf = DEForestClassifier(n_estimators=3, bootstrap=False, random_state=0).fit(X, y)
    leaves = clf.apply(X)
    assert np.allclose(clf.values_[leaves].mean(axis=1), clf.predict_proba(X))
    for t in range(3):
        for leaf in np.unique(leaves[:, t]):
            counts = np.bincount(y[leaves[:, t] == leaf], minlength=3)
            assert np.allclose(clf.values_[leaf], counts / counts.sum())
            assert clf.children_left_[leaf] == -1


def test_same_seed_same_trees_different_seed_different():
    X, y = blobs(n_per_class=20, n_classes=3, n_features=6, spread=1.0)
    a = DEForestClassifier(n_estimators=8, random_state=5).fit(X, y)
    b = DEForestClassifier(n_estimators=8, random_state=5).fit(X, y)
    c = DEForestClassifier(n_estimators=8, random_state=6).fit(X, y)
    assert same_trees(a, b)
    assert not same_trees(a, c)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
def test_results_do_not_depend_on_thread_count():
    X, y = blobs(n_per_class=25, n_classes=3, n_features=8, spread=1.0)
    previous = numba.get_num_threads()
    fits = []
    try:
        for n_threads in (1, 2):
            numba.set_num_threads(n_threads)  # n_jobs=None keeps this setting
            clf = DEForestClassifier(n_estimators=12, random_state=3).fit(X, y)
            fits.append((clf, clf.predict_proba(X)))
    finally:
        numba.set_num_threads(previous)
    assert same_trees(fits[0][0], fits[1][0])
    assert np.array_equal(fits[0][1], fits[1][1])
    via_jobs = DEForestClassifier(n_estimators=12, random_state=3, n_jobs=2).fit(X, y)
    assert same_trees(fits[0][0], via_jobs)


@pytest.mark.parametrize("labels", ["int", "str", "object"])
def test_save_load_round_trip(tmp_path, labels):
    X, y = blobs(n_per_class=20, n_classes=3, n_features=6, spread=1.0)
    if labels != "int":
        y = np.array(["a", "bb", "c"], dtype=object if labels == "object" else str)[y]
    clf = DEForestClassifier(n_estimators=6, unknown_threshold=0.5, random_state=2).fit(X, y)
    path = clf.save(tmp_path / "forest")
    assert path.suffix == ".npz" and path.exists()
    back = DEForestClassifier.load(path)
    assert back.get_params() == clf.get_params()
    assert same_trees(clf, back)
    assert np.array_equal(back.classes_, clf.classes_)
    assert back.classes_.dtype == clf.classes_.dtype
    assert np.array_equal(back.predict_proba(X), clf.predict_proba(X))
    assert np.array_equal(back.predict(X), clf.predict(X))


def test_load_rejects_wrong_version_and_other_files(fitted, tmp_path):
    clf, _, _ = fitted
    path = clf.save(tmp_path / "ok.npz")
    with np.load(path) as data:
        arrays = dict(data)
    arrays["format_version"] = np.array(FORMAT_VERSION + 1)
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(ValueError, match="format_version"):
        DEForestClassifier.load(tmp_path / "future.npz")
    del arrays["format_version"]
    np.savez(tmp_path / "unversioned.npz", **arrays)
    with pytest.raises(ValueError, match="no format_version"):
        DEForestClassifier.load(tmp_path / "unversioned.npz")
    (tmp_path / "text.npz").write_text("not a forest")
    with pytest.raises(ValueError, match="not a saved DEForestClassifier"):
        DEForestClassifier.load(tmp_path / "text.npz")
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(ValueError, match="not a saved DEForestClassifier"):
        DEForestClassifier.load(tmp_path / "array.npy")


def test_unknown_threshold(fitted):
    # Integer labels answer -1 (one int dtype, which f1_score reads), or the given unknown_label.
    clf, X, _ = fitted
    proba = clf.predict_proba(X)
    plain = clf.predict(X)
    assert plain.dtype.kind == "i" and -1 not in plain.tolist()
    threshold = float(np.median(proba.max(axis=1)))
    clf.set_params(unknown_threshold=threshold)
    try:
        labels = clf.predict(X)
        unknown = proba.max(axis=1) < threshold
        assert labels.dtype == plain.dtype
        assert 0 < unknown.sum() < len(X)
        assert (labels[unknown] == -1).all()
        assert np.array_equal(labels[~unknown], plain[~unknown])
        assert clf.predict_one(X[np.argmax(unknown)]) == -1
        from sklearn.metrics import f1_score

        assert 0 < f1_score(plain, labels, average="macro") < 1
        clf.set_params(unknown_label=99)
        assert (clf.predict(X)[unknown] == 99).all()
        for bad in ("unknown", 1, 1.5):  # another kind, a class, a float for int labels
            clf.set_params(unknown_label=bad)
            with pytest.raises(ValueError, match="unknown_label|class is named"):
                clf.predict(X)
    finally:
        clf.set_params(unknown_threshold=0.0, unknown_label=None)


@pytest.mark.parametrize("y_kind, expected", [("str", UNKNOWN), ("float", "nan"), ("object", UNKNOWN)])
def test_unknown_label_defaults_keep_one_dtype(y_kind, expected):
    X, y = blobs(n_per_class=20, n_classes=3, n_features=5, seed=2)
    y = {"str": np.array(["ab", "cd", "ef"])[y], "float": y.astype(float),
         "object": np.array(["ab", "cd", "ef"], dtype=object)[y]}[y_kind]
    clf = DEForestClassifier(n_estimators=5, unknown_threshold=0.99, random_state=0).fit(X, y)
    labels = clf.predict(X)
    assert labels.dtype.kind == np.asarray(y).dtype.kind
    rejected = labels[clf.predict_proba(X).max(axis=1) < 0.99]
    assert len(rejected) > 0
    if expected == "nan":
        assert np.isnan(rejected).all()
    else:
        assert (rejected == expected).all()
    with pytest.raises(ValueError, match="class is named"):
        DEForestClassifier(n_estimators=2, unknown_threshold=0.5, unknown_label=y[0]).fit(X, y)
    with pytest.raises(ValueError, match="no default"):
        DEForestClassifier(n_estimators=2, unknown_threshold=0.5).fit(X, np.arange(len(X)) % 2 == 0)


def test_get_params_set_params_round_trip():
    clf = DEForestClassifier(n_estimators=7, n_pop=20, random_state=3)
    params = clf.get_params()
    assert set(params) == {
        "n_estimators", "max_features", "n_pop", "n_iter", "mutation", "crossover",
        "chi2_threshold", "unknown_threshold", "unknown_label", "bootstrap", "n_jobs", "random_state",
    }
    assert DEForestClassifier(**params).get_params() == params
    assert DEForestClassifier().set_params(**params).get_params() == params
    assert clf.set_params(n_iter=9) is clf and clf.n_iter == 9
    with pytest.raises(ValueError, match="Invalid parameter"):
        clf.set_params(n_trees=3)
    from sklearn.base import clone

    assert clone(clf).get_params() == clf.get_params()
    assert "n_pop=20" in repr(clf)
    json.dumps(params)


@pytest.mark.parametrize("X_bad, y_bad, match", [
    ([[0.0, np.nan], [1.0, 2.0], [3.0, 4.0]], [0, 1, 0], "NaN"),
    ([[0.0, np.inf], [1.0, 2.0], [3.0, 4.0]], [0, 1, 0], "infinity"),
    ([0.0, 1.0, 2.0], [0, 1, 0], "2D"),
    ([[0.0, 1.0], [1.0, 2.0], [3.0, 4.0]], [0, 1], "inconsistent numbers of samples"),
    ([["a", "b"], ["c", "d"]], [0, 1], "could not convert|numeric"),
    ([[0.0, 1.0], [1.0, 2.0]], [[0, 1], [1, 0]], "1d|1-D"),
    ([[0.0, 1.0], [1.0, 2.0]], [0.1, 0.2], "continuous"),
    (np.zeros((2, 0)), [0, 1], "0 feature"),
    (np.array([[1j, 0.0], [1.0, 2.0]]), [0, 1], "Complex"),
])
def test_bad_fit_input(X_bad, y_bad, match):
    with pytest.raises(ValueError, match=match):
        DEForestClassifier(n_estimators=2).fit(X_bad, y_bad)


@pytest.mark.parametrize("params", [
    {"n_estimators": 0}, {"max_features": "sqrt"}, {"max_features": 0},
    {"max_features": 99}, {"n_pop": 3}, {"n_iter": -1}, {"mutation": 2.5},
    {"crossover": -0.1}, {"chi2_threshold": -1.0}, {"unknown_threshold": 1.5},
    {"bootstrap": "yes"}, {"n_jobs": 0}, {"random_state": "seed"}, {"n_pop": 12.0},
])
def test_bad_params(params):
    X, y = blobs(n_per_class=5, n_classes=2, n_features=4)
    with pytest.raises(ValueError):
        DEForestClassifier(**{"n_estimators": 2, **params}).fit(X, y)


def test_bad_predict_input(fitted):
    clf, X, _ = fitted
    with pytest.raises(ValueError, match="features"):
        clf.predict(X[:, :-1])
    with pytest.raises(ValueError, match="NaN"):
        clf.predict_proba(np.where(np.eye(len(X), X.shape[1]) > 0, np.nan, X))
    with pytest.raises(ValueError, match="shape"):
        clf.predict_proba_one(X[:2])
    with pytest.raises(ValueError, match="NaN"):
        clf.predict_proba_one(np.full(X.shape[1], np.nan))
    with pytest.raises(NotFittedError):
        DEForestClassifier().predict(X)
    with pytest.raises(NotFittedError):
        DEForestClassifier().predict_proba_one(X[0])


def test_accuracy_on_blobs():
    X, y = blobs(n_per_class=100, n_classes=4, n_features=20, spread=1.0, seed=4)
    clf = DEForestClassifier(n_estimators=30, random_state=0).fit(X[:200], y[:200])
    assert clf.score(X[200:], y[200:]) > 0.9


def test_seed_random_forest_is_wekas_rf():
    rf = seed_random_forest(264, random_state=0)
    assert rf.n_estimators == 100 and rf.criterion == "entropy"
    assert rf.max_features == 9 and rf.random_state == 0 and rf.n_jobs == 1
    assert seed_random_forest(1).max_features == 1


def test_docstring_examples_run():
    assert doctest.testmod(recognizer.forest).failed == 0
