"""The seed's "Developed Random Forest": oblique trees split by differential evolution.

`DEForestClassifier` is a scikit-learn classifier (``ClassifierMixin,
BaseEstimator``, scikit-learn's input validation, ``sample_weight``) around
the numba kernels of `recognizer._forest_kernels`; `seed_random_forest`
builds the scikit-learn baseline that matches the seed's Weka random forest.
"""

from __future__ import annotations

import io
import json
import numbers
import time
from pathlib import Path
from typing import Mapping

import numba
import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.exceptions import NotFittedError
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data

from . import _forest_kernels as _k
from .files import atomic_write
from .skeleton import UNKNOWN
from .threads import run_blocks, thread_count
from .validate import FOREST_KEYS, FOREST_OPTIONAL_KEYS, FOREST_SCALARS, ModelFileError, check_forest_arrays, read_npz

__all__ = ["DEForestClassifier", "NotFittedError", "ModelFileError", "seed_random_forest", "UNKNOWN", "FORMAT_VERSION",
           "AUTO", "SEED_UNKNOWN_THRESHOLD", "unknown_threshold_for", "resolve_unknown_threshold"]

#: Version of the .npz layout written by `DEForestClassifier.save`.
FORMAT_VERSION = 1
#: (`UNKNOWN`, from `recognizer.skeleton`, is the label `predict` gives string labels when the
#: winning share is below ``unknown_threshold``; see ``unknown_label``.)
#: The seed's unknown threshold (Sect. 5.1.2: 3-4 activities per CAD-60 location).
SEED_UNKNOWN_THRESHOLD = 0.45
#: The value of ``unknown_threshold`` settings (model, CLI, protocol) that scales the rule to the
#: number of classes (`unknown_threshold_for`).
AUTO = "auto"
# Fitting grows trees into arenas of 2n-1 nodes each; trees are grown in
# batches so that the arenas stay under this many bytes (reserved, not touched:
# a tree writes only the nodes it grows). 1 GiB keeps 7 trees of 230,000
# windows in flight, so both threads stay busy on the stream model; 256 MiB
# left one tree per batch there. Trees depend on their seeds only, never on
# the batch.
_ARENA_BYTES = 2**30
_MIN_ROWS = 512          # predict / apply: fewer rows per thread are not worth a thread

_PARAM_NAMES = (
    "n_estimators", "max_features", "n_pop", "n_iter", "mutation", "crossover",
    "chi2_threshold", "unknown_threshold", "unknown_label", "bootstrap", "n_jobs", "random_state",
)


class DEForestClassifier(ClassifierMixin, BaseEstimator):
    """Random forest of oblique trees whose splits ``a . x < 1`` are found by DE.

    The classifier of the seed thesis (Sect. 2.2 and ch. 4): each tree is grown
    on a bootstrap sample; at every node ``k`` features are drawn at random and
    differential evolution (rand/1/bin) searches the coefficients ``a`` of the
    split ``a_1 x_1 + ... + a_k x_k < 1`` (``a_0 = 1`` fixed) that maximise the
    drop in entropy (Eq 2.4, log2). A node becomes a leaf when it is pure or
    when the chi-squared statistic of its best split (Eq 2.6) is below
    ``chi2_threshold``; trees are otherwise grown fully, without pruning, and
    every leaf keeps the class fractions of the samples reaching it. The forest
    answers with the summed leaf fractions (the "summing vote" of Eq 4.3).

    Parameters
    ----------
    n_estimators : int, default=100
        Number of trees (the seed's N_tree).
    max_features : "seed" or int, default="seed"
        Features drawn at each node. ``"seed"`` is ``int(log2(n_features) + 1)``
        (Sect. 4.2); an int must lie in ``[1, n_features]``.
    n_pop : int, default=12
        DE population size N_pop (at least 4: rand/1 needs three partners).
    n_iter : int, default=6
        DE generations N_iter after the initial population.
    mutation : float, default=0.8
        DE mutation factor F of Eq 2.10, in ``[0, 2]``.
    crossover : float, default=0.6
        DE recombination factor c of Eq 2.11, in ``[0, 1]``.
    chi2_threshold : float, default=2.71
        A node whose best split has a chi-squared statistic below this is a
        leaf (2.71: 90% confidence, 1 degree of freedom, as in the seed).
    unknown_threshold : float, default=0.0
        When > 0, `predict` answers ``unknown_label`` for rows whose winning share
        (summed leaf fraction / n_estimators) is below it; the seed uses 0.45
        on CAD-60.
    unknown_label : label or None, default=None
        The answer for such rows, of the same kind as the training labels so
        that `predict` returns one plain dtype. None picks ``"unknown"``
        (`UNKNOWN`) for string or object labels, -1 for signed integer labels
        and NaN for float labels; other label kinds (bool, unsigned) need it
        given. It must not be one of the classes (checked when
        ``unknown_threshold > 0``).
    bootstrap : bool, default=True
        Grow each tree on a bootstrap sample (n draws with replacement);
        otherwise on the whole training set.
    n_jobs : int or None, default=None
        Threads for `fit`, `predict_proba`, `predict` and `apply` (Python
        threads over the GIL-free kernels, `recognizer.threads`). None takes
        numba's current setting (``numba.get_num_threads()``), -1
        uses all (``NUMBA_NUM_THREADS``), -2 all but one, and so on. Results
        never depend on it.
    random_state : int, numpy Generator, RandomState, SeedSequence or None, default=None
        Seed of the per-tree generators. None draws fresh OS entropy (each fit
        differs); a Generator or RandomState gives four words and advances.

    Attributes
    ----------
    classes_ : ndarray of shape (n_classes,)
        Sorted unique training labels.
    n_features_in_ : int
        Number of features seen in `fit`.
    feature_names_in_ : ndarray of shape (n_features_in_,), str
        Column names of a DataFrame ``X`` in `fit` (only then); prediction on
        a DataFrame checks them, so reordered columns raise instead of being
        read in the wrong order.
    max_features_ : int
        Features drawn per node (``max_features`` resolved).
    n_nodes_ : ndarray of shape (n_estimators,), int64
        Number of nodes of each tree.
    tree_offsets_ : ndarray of shape (n_estimators + 1,), int64
        Tree t occupies nodes ``tree_offsets_[t]:tree_offsets_[t + 1]``; its root
        is the first.
    children_left_, children_right_ : ndarray of shape (n_nodes,), int32
        Absolute child indices, -1 at leaves. A row goes left when ``a . x < 1``.
    features_ : ndarray of shape (n_nodes, max_features_), int32
        Feature indices of each split (-1 at leaves).
    coefficients_ : ndarray of shape (n_nodes, max_features_), float64
        Split coefficients ``a`` (0 at leaves).
    values_ : ndarray of shape (n_nodes, n_classes), float64
        Class fractions of the (bootstrap) samples reaching each node.
    fit_seconds_ : float
        Wall time of the last `fit`, numba compilation included when the kernels
        were not yet compiled or cached.

    See Also
    --------
    seed_random_forest : the scikit-learn baseline matching the seed's Weka RF.

    Notes
    -----
    Choices the seed leaves open, as implemented:

    - **DE initialisation** (the seed gives none): the even-numbered
      individuals start as univariate cuts through a random node sample,
      ``a = e_j / x0_j`` (the cuts of a classic tree); the odd-numbered ones as
      a hyperplane through a node sample ``x0`` drawn at random, with a normal
      ``w`` drawn N(0, 1) in the node's per-feature standardised coordinates
      (``w_j = g_j / std_j``), written as ``a = w / (w . x0)``. It is redrawn
      (sample and normal, up to 16 times) while ``|w . x0| <= 1e-9 sum_j
      |w_j x0_j|``, since a plane through the origin has no form ``a . x = 1``.
      Initial splits thus pass through the node's data, not beside it. The
      mixed start is worth +1.2 points of recall on CAD-60 (Approach II,
      unknown threshold 0.45) over all-oblique starts.
    - **Bounds**: none; mutation may take ``a`` anywhere.
    - **Generations**: Alg. 4's "for t = 0 to N_iter" is read as N_iter
      generations after the initial population, i.e. ``n_pop * (n_iter + 1)``
      = 84 split evaluations per node with the defaults. Generations are
      synchronous: trial vectors are built from generation t only.
    - **Mutation / recombination**: ``r1, r2, r3`` uniform, distinct and
      different from ``i``; one uniform draw per coordinate for Eq 2.11 and
      ``delta`` uniform over the coordinates.
    - **Selection ties**: the incumbent stays unless the trial is strictly
      better (Eq 2.12 uses ``<``).
    - **Best individual**: lowest objective in the last generation, the lowest
      index on ties. Per-slot selection is elitist, so it is the best split seen.
    - **Objective**: minus the entropy drop (Eq 2.4, log2), from integer class
      counts; bootstrap duplicates count as separate samples everywhere.
    - **Sample weights** (``fit(sample_weight=)``, normalised to mean 1 over
      the rows of positive weight; equal weights are no weights): with
      ``bootstrap`` the n' draws (n' rows of positive weight) pick row i with
      probability ``w_i / sum(w)`` and the node statistics count the draws as
      above; without it every row of positive weight enters once and the node
      statistics are weight sums (entropy, chi-squared, leaf fractions). A row
      of weight 0 is as if absent (classes seen only with weight 0 stay in
      ``classes_`` with share 0).
    - **One-sided splits**: a split sending every sample to one side has no
      gain (drop 0); a node whose best split has drop <= 0 is a leaf.
    - **Chi-squared**: Eq 2.6 as printed, left branch only: ``sum_i (N_L,i -
      N_i p_L)^2 / (N_i p_L)`` over the classes present at the node (``N_i >
      0``). It equals ``p_R`` times the usual two-branch Pearson statistic.
      ``p_L = 0`` gives 0 and ``p_L = 1`` gives 0 (both are one-sided splits).
      A node is a leaf when the statistic is strictly below ``chi2_threshold``
      (2.71, the 90% point of chi-squared with 1 degree of freedom, whatever
      the number of classes, as in the seed).
      Since the statistic is at most ``N_R <= m - 1``, a node of ``m`` samples
      with ``m - 1 < chi2_threshold`` is a leaf without a search (an exact
      shortcut: with 2.71, nodes of 3 samples or fewer).
    - **Leaves**: pure nodes; nodes of fewer than 2 samples (min samples 2);
      nodes where none of the drawn features varies; the two rules above. No
      maximum depth, no pruning.
    - **Features**: ``max_features_`` distinct features drawn uniformly at each
      node, independently of other nodes. A feature constant at the node (all
      its values there equal) gets
      coefficient 0 in every initial individual, hence (DE only combines
      individuals) in the split; features are not redrawn.
    - **Branching**: ``a . x < 1`` goes left, ``>= 1`` right; the sum runs
      over the drawn features in their stored order, the same in fitting and
      prediction, so a training row reaches the leaf it was counted in.
    - **Voting**: class shares are the summed leaf fractions divided by
      ``n_estimators`` (rows sum to 1). `predict` takes the argmax, the lowest
      class index (``classes_`` is sorted) on ties; with ``unknown_threshold >
      0`` a share strictly below the threshold gives ``"unknown"``.
    - **Randomness**: each tree owns a xoshiro256** generator seeded from
      ``SeedSequence(random_state).spawn(n_estimators)`` and drawing its
      bootstrap sample, features, DE initialisation and DE moves; results are
      therefore identical for any thread count.

    Examples
    --------
    >>> import numpy as np
    >>> from recognizer.forest import DEForestClassifier
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(300, 6))
    >>> y = (X[:, 0] + 2 * X[:, 1] > 0.5).astype(int)
    >>> clf = DEForestClassifier(n_estimators=30, random_state=0).fit(X[:200], y[:200])
    >>> print(f"accuracy {clf.score(X[200:], y[200:]):.2f}")
    accuracy 0.94
    >>> clf.predict_proba_one(X[200]).round(2)
    array([0.83, 0.17])
    """

    def __init__(
        self,
        n_estimators=100,
        max_features="seed",
        n_pop=12,
        n_iter=6,
        mutation=0.8,
        crossover=0.6,
        chi2_threshold=2.71,
        unknown_threshold=0.0,
        unknown_label=None,
        bootstrap=True,
        n_jobs=None,
        random_state=None,
    ):
        self.n_estimators = n_estimators
        self.max_features = max_features
        self.n_pop = n_pop
        self.n_iter = n_iter
        self.mutation = mutation
        self.crossover = crossover
        self.chi2_threshold = chi2_threshold
        self.unknown_threshold = unknown_threshold
        self.unknown_label = unknown_label
        self.bootstrap = bootstrap
        self.n_jobs = n_jobs
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        return tags

    def _resolved_params(self, n_features):
        """Check every parameter; return them resolved for the kernels."""
        p = {}
        p["n_estimators"] = _check_int("n_estimators", self.n_estimators, 1)
        if isinstance(self.max_features, str):
            if self.max_features != "seed":
                raise ValueError(
                    f"max_features must be 'seed' or an int, got {self.max_features!r}."
                )
            p["k"] = int(np.log2(n_features) + 1)
        else:
            p["k"] = _check_int("max_features", self.max_features, 1)
            if p["k"] > n_features:
                raise ValueError(
                    f"max_features={p['k']} exceeds the {n_features} features of X."
                )
        p["n_pop"] = _check_int("n_pop", self.n_pop, 4)
        p["n_iter"] = _check_int("n_iter", self.n_iter, 0)
        p["mutation"] = _check_real("mutation", self.mutation, 0.0, 2.0)
        p["crossover"] = _check_real("crossover", self.crossover, 0.0, 1.0)
        p["chi2_threshold"] = _check_real("chi2_threshold", self.chi2_threshold, 0.0, np.inf)
        _check_unknown_threshold(self.unknown_threshold)
        if not isinstance(self.bootstrap, (bool, np.bool_)):
            raise ValueError(f"bootstrap must be a bool, got {self.bootstrap!r}.")
        p["bootstrap"] = bool(self.bootstrap)
        p["n_threads"] = _resolve_n_jobs(self.n_jobs)
        p["seed_sequence"] = _seed_sequence(self.random_state)
        return p

    # --- fitting ---------------------------------------------------------------

    def fit(self, X, y, sample_weight=None):
        """Grow the forest.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training rows, finite numbers (converted to float64, so float32 and
            float64 input give the same forest). A DataFrame's column names are
            kept as ``feature_names_in_``.
        y : array-like of shape (n_samples,)
            Class labels of any sortable kind (ints, strings, ...); continuous
            targets are refused.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative finite row weights, not all zero (see Notes). None
            weighs every row 1.

        Returns
        -------
        self : DEForestClassifier
        """
        t0 = time.perf_counter()
        X, y = validate_data(self, X, y, dtype=np.float64, order="C", ensure_all_finite=True,
                             accept_sparse=False)
        check_classification_targets(y)
        n, d = X.shape
        try:
            classes, y_enc = np.unique(y, return_inverse=True)
        except TypeError as e:
            raise ValueError(f"Labels in y cannot be sorted: {e}") from e
        p = self._resolved_params(d)
        if float(self.unknown_threshold) > 0.0:
            _unknown_label_for(classes, self.unknown_label)
        weights = _check_sample_weight(sample_weight, n)
        y_enc = np.ascontiguousarray(y_enc.reshape(-1), dtype=np.int64)
        draw_w = stat_w = None
        n_draw = n
        if weights is not None:
            keep = weights > 0
            if p["bootstrap"]:
                draw_w = np.cumsum(weights)
                n_draw = int(np.count_nonzero(keep))
            else:
                X, y_enc, weights = np.ascontiguousarray(X[keep]), y_enc[keep], weights[keep]
                n = n_draw = len(y_enc)
                weights = weights / weights.mean()
                if not np.all(weights == 1.0):
                    stat_w = np.ascontiguousarray(weights)

        n_trees, k, n_classes = p["n_estimators"], p["k"], len(classes)
        seeds = _tree_seeds(p["seed_sequence"], n_trees)
        counts = np.arange(n_draw + 1, dtype=np.float64)
        xlogx = np.zeros(n_draw + 1)
        xlogx[1:] = counts[1:] * np.log2(counts[1:])

        cap = 2 * n_draw - 1
        tree_bytes = cap * (8 + 12 * k + 8 * n_classes)
        batch = int(max(1, min(n_trees, _ARENA_BYTES // tree_bytes)))
        parts = {"left": [], "right": [], "feat": [], "coef": [], "value": []}
        n_nodes = np.empty(n_trees, np.int64)
        offset = 0
        for b0 in range(0, n_trees, batch):
            nb = min(batch, n_trees - b0)
            left = np.empty((nb, cap), np.int32)
            right = np.empty((nb, cap), np.int32)
            feat = np.empty((nb, cap, k), np.int32)
            coef = np.empty((nb, cap, k), np.float64)
            value = np.empty((nb, cap, n_classes), np.float64)
            nn = np.empty(nb, np.int64)
            bs = seeds[b0:b0 + nb]

            def grow(t0, t1, bs=bs, left=left, right=right, feat=feat, coef=coef, value=value, nn=nn):
                _k.fit_trees(
                    X, y_enc, n_classes, bs[t0:t1], n_draw, p["bootstrap"], k,
                    p["n_pop"], p["n_iter"], p["mutation"], p["crossover"],
                    p["chi2_threshold"], xlogx, left[t0:t1], right[t0:t1], feat[t0:t1], coef[t0:t1],
                    value[t0:t1], nn[t0:t1], draw_w, stat_w,
                )

            run_blocks(grow, nb, p["n_threads"], block=1)     # one tree per task: trees differ in cost
            for t in range(nb):
                m = int(nn[t])
                for name, arr in (("left", left), ("right", right)):
                    child = arr[t, :m]
                    parts[name].append(np.where(child >= 0, child + offset, -1).astype(np.int32))
                parts["feat"].append(feat[t, :m])
                parts["coef"].append(coef[t, :m])
                parts["value"].append(value[t, :m])
                offset += m
            n_nodes[b0:b0 + nb] = nn

        self.classes_ = classes
        self.max_features_ = k
        self.n_nodes_ = n_nodes
        self.tree_offsets_ = np.concatenate([[0], np.cumsum(n_nodes)]).astype(np.int64)
        self.children_left_ = np.concatenate(parts["left"])
        self.children_right_ = np.concatenate(parts["right"])
        self.features_ = np.ascontiguousarray(np.concatenate(parts["feat"]))
        self.coefficients_ = np.ascontiguousarray(np.concatenate(parts["coef"]))
        self.values_ = np.ascontiguousarray(np.concatenate(parts["value"]))
        self._set_model()
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _set_model(self):
        # The proba kernels' argument tuple (public arrays plus the derived
        # branch-free layout), built once so the one-row path is cheap.
        roots = np.ascontiguousarray(self.tree_offsets_[:-1])
        child, feat0, depth = _k.fast_layout(
            roots, self.children_left_, self.children_right_, self.features_
        )
        self._model = (roots, depth, child, feat0, self.coefficients_, self.values_)

    # --- prediction ------------------------------------------------------------

    def _check_fitted(self):
        check_is_fitted(self, "_model")

    def _check_predict_X(self, X):
        self._check_fitted()
        return validate_data(self, X, reset=False, dtype=np.float64, order="C", ensure_all_finite=True,
                             accept_sparse=False)

    def predict_proba(self, X):
        """Class shares: summed leaf fractions over trees / n_estimators.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        proba : ndarray of shape (n_samples, n_classes)
            Rows sum to 1; columns follow `classes_`.
        """
        X = self._check_predict_X(X)
        out = np.empty((X.shape[0], len(self.classes_)), np.float64)
        model = self._model
        run_blocks(lambda r0, r1: _k.predict_proba_batch(X[r0:r1], *model, out[r0:r1]), X.shape[0],
                   _resolve_n_jobs(self.n_jobs), min_block=_MIN_ROWS)
        return out

    def predict(self, X):
        """Most-voted label per row (lowest class index on ties).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        labels : ndarray of shape (n_samples,)
            Elements of `classes_`, and with ``unknown_threshold > 0`` the
            ``unknown_label`` (``"unknown"``, -1 or NaN by default) where the
            winning share is below the threshold, in one dtype (that of
            `classes_`, widened for a longer string).
        """
        return self.labels_from_proba(self.predict_proba(X))

    def labels_from_proba(self, proba):
        """`predict`'s answer from class shares already computed (argmax, then ``unknown``
        under ``unknown_threshold``), so callers that also need the shares apply one rule."""
        threshold = _check_unknown_threshold(self.unknown_threshold)
        best = np.argmax(proba, axis=1)
        labels = self.classes_[best]
        if threshold > 0.0:
            label = _unknown_label_for(self.classes_, self.unknown_label)
            labels = labels.astype(np.result_type(labels.dtype, np.asarray(label).dtype))
            labels[proba[np.arange(len(best)), best] < threshold] = label
        return labels

    def predict_proba_one(self, x):
        """Class shares of one row, with minimal overhead (no threads, no copies).

        Parameters
        ----------
        x : array-like of shape (n_features,)

        Returns
        -------
        proba : ndarray of shape (n_classes,)
        """
        try:
            model = self._model
        except AttributeError:
            self._check_fitted()
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (self.n_features_in_,):
            raise ValueError(
                f"x must have shape ({self.n_features_in_},), got {x.shape}."
            )
        ok, proba = _k.predict_proba_row(x, *model)
        if not ok:
            raise ValueError("x contains NaN or infinity.")
        return proba

    def predict_one(self, x):
        """Label of one row (or ``"unknown"``, see `predict`)."""
        return self.labels_from_proba(self.predict_proba_one(x)[None, :])[0]

    def apply(self, X):
        """Leaf reached by each row in each tree.

        Returns
        -------
        leaves : ndarray of shape (n_samples, n_estimators), int64
            Absolute node indices (into `values_` etc.).
        """
        X = self._check_predict_X(X)
        out = np.empty((X.shape[0], len(self._model[0])), np.int64)
        run_blocks(lambda r0, r1: _k.apply_batch(X[r0:r1], self._model[0], self.children_left_, self.children_right_,
                                                 self.features_, self.coefficients_, out[r0:r1]),
                   X.shape[0], _resolve_n_jobs(self.n_jobs), min_block=_MIN_ROWS)
        return out

    # --- persistence -----------------------------------------------------------

    def to_arrays(self) -> dict:
        """The fitted forest as plain arrays (what `save` writes; `from_arrays` reads)."""
        self._check_fitted()
        params = {k: _jsonable(v) for k, v in self.get_params().items()}
        classes, classes_object = _plain_classes(self.classes_)
        names = {}
        if hasattr(self, "feature_names_in_"):
            names["feature_names_in"] = np.asarray(self.feature_names_in_.tolist(), dtype=str)
        return dict(
            format_version=np.array(FORMAT_VERSION, np.int64),
            params=np.array(json.dumps(params)),
            classes=classes,
            classes_object=np.array(classes_object),
            n_features_in=np.array(self.n_features_in_, np.int64),
            max_features_=np.array(self.max_features_, np.int64),
            n_nodes=self.n_nodes_,
            tree_offsets=self.tree_offsets_,
            children_left=self.children_left_,
            children_right=self.children_right_,
            features=self.features_,
            coefficients=self.coefficients_,
            values=self.values_,
            fit_seconds=np.array(self.fit_seconds_, np.float64),
            **names,
        )

    def save(self, path):
        """Write the fitted forest to a .npz file (plain arrays, no pickle), atomically.

        ".npz" is appended to `path` when it lacks it. Parameters are stored
        as a JSON string; a `random_state` that is not an int or None is
        stored as null.

        Returns
        -------
        path : pathlib.Path
            The file written.
        """
        arrays = self.to_arrays()
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return atomic_write(path, buf.getvalue())

    @classmethod
    def load(cls, path):
        """Read a forest written by `save` (no pickle; every array validated).

        Raises
        ------
        recognizer.validate.ModelFileNotFoundError
            If the file does not exist (a FileNotFoundError and a ValueError).
        recognizer.validate.ModelFileError
            A ValueError whose one-line message names the file and what is wrong,
            for any other file: not such a .npz, damaged, another ``format_version``
            than `FORMAT_VERSION`, or arrays that fail `from_arrays`' checks.
        """
        arrays = read_npz(path, what="saved DEForestClassifier", known=FOREST_KEYS + FOREST_OPTIONAL_KEYS, scalars=FOREST_SCALARS)
        return cls.from_arrays(arrays, where=str(path))

    @classmethod
    def from_arrays(cls, arrays: dict, *, where: str = "forest arrays", prefix: str = ""):
        """A fitted forest from the arrays of `to_arrays`, validated before any kernel sees them.

        Every key, dtype, shape and count is checked, every tree must be a
        complete binary tree with in-range feature indices, coefficients and
        class fractions finite (`recognizer.validate.check_forest_arrays`), and
        the saved parameters valid and consistent with the trees. ``where``
        names the source in messages and ``prefix`` is put before key names
        (``"forest."`` inside an `ActivityModel` file).

        Raises
        ------
        recognizer.validate.ModelFileError
            One line naming ``where``, the key and what is wrong.
        """
        if not isinstance(arrays, Mapping):
            raise ModelFileError(where, f"expected a mapping of arrays, got {type(arrays).__name__}")
        a = check_forest_arrays(arrays, where, prefix=prefix, format_version=FORMAT_VERSION,
                                param_names=_PARAM_NAMES)
        try:
            est = cls(**a["params"])
            p = est._resolved_params(a["n_features_in"])
        except (TypeError, ValueError) as e:
            raise ModelFileError(where, f"{prefix}params: {e}") from None
        n_trees = len(a["n_nodes"])
        if p["n_estimators"] != n_trees:
            raise ModelFileError(where, f"{prefix}params: n_estimators is {p['n_estimators']} but the file "
                                        f"holds {n_trees} trees")
        if p["k"] != a["max_features_"]:
            raise ModelFileError(where, f"{prefix}max_features_ is {a['max_features_']} but params "
                                        f"(max_features={est.max_features!r}, {a['n_features_in']} features) "
                                        f"give {p['k']}")
        classes = a["classes"].astype(object) if a["classes_object"] else a["classes"]
        if est.unknown_threshold > 0:
            try:
                _unknown_label_for(classes, est.unknown_label)
            except ValueError as e:
                raise ModelFileError(where, f"{prefix}params: {e}") from None
        est.classes_ = classes
        if "feature_names_in" in a:
            est.feature_names_in_ = a["feature_names_in"].astype(object)
        est.n_features_in_ = a["n_features_in"]
        est.max_features_ = a["max_features_"]
        est.n_nodes_ = a["n_nodes"]
        est.tree_offsets_ = a["tree_offsets"]
        est.children_left_ = a["children_left"]
        est.children_right_ = a["children_right"]
        est.features_ = a["features"]
        est.coefficients_ = a["coefficients"]
        est.values_ = a["values"]
        est.fit_seconds_ = a["fit_seconds"]
        est._set_model()
        return est


def seed_random_forest(n_features, random_state=None, n_jobs=1):
    """The scikit-learn baseline matching the seed's Weka random forest.

    ``RandomForestClassifier(n_estimators=100, criterion="entropy",
    max_features=int(log2(n_features + 1)) + 1)``: Weka's K, computed from its
    attribute count including the class, capped at n_features as Weka does.

    Parameters
    ----------
    n_features : int
        Number of input features.
    random_state : int, RandomState or None, default=None
    n_jobs : int or None, default=1

    Returns
    -------
    sklearn.ensemble.RandomForestClassifier
        Unfitted.
    """
    from sklearn.ensemble import RandomForestClassifier  # heavy: sklearn.ensemble (~0.5 s), only for the baseline

    n_features = _check_int("n_features", n_features, 1)
    k = min(n_features, int(np.log2(n_features + 1)) + 1)
    return RandomForestClassifier(
        n_estimators=100, criterion="entropy", max_features=k,
        random_state=random_state, n_jobs=n_jobs,
    )


# --- helpers ---------------------------------------------------------------------


def _check_sample_weight(sample_weight, n):
    """``sample_weight`` as float64 (n,), or None when absent or all equal (no weighting)."""
    if sample_weight is None:
        return None
    try:
        w = np.asarray(sample_weight, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"sample_weight must be numeric: {e}") from e
    if w.shape != (n,):
        raise ValueError(f"sample_weight must have shape ({n},) like y, got {w.shape}.")
    if not np.all(np.isfinite(w)):
        raise ValueError("sample_weight contains NaN or infinity.")
    if np.any(w < 0):
        raise ValueError("sample_weight must be non-negative.")
    if not np.any(w > 0):
        raise ValueError("sample_weight must contain at least one non-zero weight (all weights are zero).")
    return None if np.all(w == w[0]) else w


def _unknown_label_for(classes, unknown_label):
    """The label `predict` answers under the unknown threshold, checked against ``classes``."""
    kind = classes.dtype.kind
    if unknown_label is None:
        if kind in "OUS":
            label = UNKNOWN
        elif kind == "i":
            label = -1
        elif kind == "f":
            label = np.nan
        else:
            raise ValueError(f"unknown_label: no default for labels of dtype {classes.dtype}; "
                             "give unknown_label (a label of the same kind, not a class).")
    else:
        label = unknown_label
        given = np.asarray(label)
        if given.ndim != 0:
            raise ValueError(f"unknown_label must be a single label, got {unknown_label!r}.")
        same_kind = (kind == "O" or (kind in "US" and given.dtype.kind in "US")
                     or (kind in "iu" and given.dtype.kind in "iu")
                     or (kind == "f" and given.dtype.kind in "iuf") or (kind == "b" and given.dtype.kind == "b"))
        if not same_kind:
            raise ValueError(f"unknown_label {unknown_label!r} is not of the kind of the labels "
                             f"(dtype {classes.dtype}); give one that is, so predict returns one dtype.")
        if kind in "iu" and not np.can_cast(np.min_scalar_type(label), classes.dtype):
            raise ValueError(f"unknown_label {unknown_label!r} does not fit the labels' dtype {classes.dtype}.")
    if not (isinstance(label, float) and np.isnan(label)) and np.any(classes == label):
        raise ValueError(f"A class is named {label!r}, the unknown label: unknown_threshold > 0 would be "
                         "ambiguous; give another unknown_label.")
    return label


def _check_int(name, value, low):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an int, got {value!r}.")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}.")
    return int(value)


def _check_real(name, value, low, high):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number, got {value!r}.")
    value = float(value)
    if not (low <= value <= high):
        raise ValueError(f"{name} must lie in [{low}, {high}], got {value}.")
    return value


def _check_unknown_threshold(value):
    return _check_real("unknown_threshold", value, 0.0, 1.0)


def unknown_threshold_for(n_classes: int) -> float:
    """The unknown rule scaled to the problem: ``min(0.45, 2 / n_classes)``.

    The seed answers ``unknown`` under a vote share of 0.45 with the 3-4 activities of a
    CAD-60 location and 0.25 with 8 (its own dataset); ``2 / n`` gives both, so a 12- or
    20-class model (1/6, 1/10) does not reject almost every window. With one class the
    share is always 1 and the rule never fires."""
    if isinstance(n_classes, bool) or not isinstance(n_classes, numbers.Integral) or n_classes < 1:
        raise ValueError(f"n_classes must be an integer >= 1, got {n_classes!r}")
    return min(SEED_UNKNOWN_THRESHOLD, 2.0 / int(n_classes))


def resolve_unknown_threshold(value, n_classes: int) -> float:
    """``value`` as a share: `AUTO` -> `unknown_threshold_for` (``n_classes``), a number in [0, 1] as is."""
    if isinstance(value, str):
        if value != AUTO:
            raise ValueError(f"unknown_threshold must be a share in [0, 1] or {AUTO!r}, got {value!r}")
        return unknown_threshold_for(n_classes)
    return _check_unknown_threshold(value)


def _resolve_n_jobs(n_jobs) -> int:
    """Thread count for n_jobs (None: numba's setting, `recognizer.threads.thread_count`)."""
    if n_jobs is None:
        return thread_count()
    n_jobs = _check_int("n_jobs", n_jobs, -(2**31))
    top = numba.config.NUMBA_NUM_THREADS
    if n_jobs == 0:
        raise ValueError("n_jobs must be nonzero (or None).")
    return min(n_jobs, top) if n_jobs > 0 else max(1, top + 1 + n_jobs)


def _seed_sequence(random_state):
    if random_state is None:
        return np.random.SeedSequence()
    if isinstance(random_state, np.random.SeedSequence):
        return random_state
    if isinstance(random_state, np.random.Generator):
        return np.random.SeedSequence(random_state.integers(0, 2**63, size=4).tolist())
    if isinstance(random_state, np.random.RandomState):
        return np.random.SeedSequence(random_state.randint(0, 2**63, size=4, dtype=np.int64).tolist())
    if isinstance(random_state, numbers.Integral) and not isinstance(random_state, (bool, np.bool_)):
        if random_state < 0:
            raise ValueError(f"random_state must be >= 0, got {random_state}.")
        return np.random.SeedSequence(int(random_state))
    raise ValueError(
        "random_state must be None, an int, a numpy Generator, RandomState or "
        f"SeedSequence, got {random_state!r}."
    )


def _tree_seeds(seed_sequence, n_trees):
    # One child SeedSequence per tree: each tree is its own random stream, so a
    # tree depends on its seed only, never on which thread grows it or when.
    children = seed_sequence.spawn(n_trees)
    seeds = np.stack([c.generate_state(4, np.uint64) for c in children])
    seeds[np.all(seeds == 0, axis=1), 0] = 1  # xoshiro's one invalid state
    return np.ascontiguousarray(seeds)


def _jsonable(value):
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.str_):
        return str(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return None


def _plain_classes(classes):
    """classes_ as an array savable without pickle, and whether it was object."""
    if classes.dtype.kind != "O":
        return classes, False
    if all(isinstance(c, str) for c in classes):
        return np.asarray(classes.tolist(), dtype=str), True
    plain = np.asarray(classes.tolist())
    if plain.dtype.kind == "O":
        raise ValueError("classes_ of mixed types cannot be saved without pickle.")
    return plain, True
