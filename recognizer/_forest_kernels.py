"""Numba kernels of the DE random forest (see `recognizer.forest`).

Everything here is a small free function over plain arrays. A forest is stored
flat: all trees concatenated node by node, each tree's root at
``tree_offsets[t]`` and child indices absolute (``-1`` marks a leaf).

Randomness comes only from an explicit xoshiro256** state (``uint64[4]``) that
each tree owns and passes down, so a fitted forest depends on its seeds and
never on the number of threads or their scheduling.

Sample weights: ``draw_w`` (cumulative row weights, or None) makes the
bootstrap draw rows with probability proportional to their weight;
``stat_w`` (row weights, or None) makes the node statistics (class counts
of the entropy, the chi-squared and the leaf fractions) weight sums. Both
None is the unweighted forest, compiled as its own specialisation (integer
counts, a log table), so it is unchanged by the weighted paths.
"""

import numpy as np
from numba import njit, types
from numba.extending import overload

_U5 = np.uint64(5)
_U7 = np.uint64(7)
_U9 = np.uint64(9)
_U11 = np.uint64(11)
_U17 = np.uint64(17)
_U45 = np.uint64(45)
_U64 = np.uint64(64)
_TWO_M53 = 1.0 / 9007199254740992.0
_TWO_PI = 2.0 * np.pi

# Initial DE individuals whose hyperplane passes (numerically) through the
# origin cannot be written a.x < 1; they are redrawn at most this many times.
_INIT_TRIES = 16
_TINY_DOT = 1e-9


# --- random numbers ----------------------------------------------------------


@njit(cache=True, nogil=True)
def _rotl(x, k):
    return (x << k) | (x >> (_U64 - k))


@njit(cache=True, nogil=True)
def rng_next(state):
    """Advance a xoshiro256** state (uint64[4], in place); return a uint64."""
    s0 = state[0]
    s1 = state[1]
    s2 = state[2]
    s3 = state[3]
    result = _rotl(s1 * _U5, _U7) * _U9
    t = s1 << _U17
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, _U45)
    state[0] = s0
    state[1] = s1
    state[2] = s2
    state[3] = s3
    return result


@njit(cache=True, nogil=True)
def rng_uniform(state):
    """A float64 uniform on [0, 1) (53 random bits)."""
    return np.float64(rng_next(state) >> _U11) * _TWO_M53


@njit(cache=True, nogil=True)
def rng_below(state, n):
    """An integer uniform on {0, ..., n-1} (n >= 1)."""
    i = np.int64(rng_uniform(state) * n)
    return i if i < n else n - 1


@njit(cache=True, nogil=True)
def rng_normal_pair(state):
    """Two independent standard normal deviates (Box-Muller)."""
    u1 = 1.0 - rng_uniform(state)  # in (0, 1]: log is finite
    u2 = rng_uniform(state)
    r = np.sqrt(-2.0 * np.log(u1))
    return r * np.cos(_TWO_PI * u2), r * np.sin(_TWO_PI * u2)


@njit(cache=True, nogil=True)
def weighted_below(state, cumw):
    """A row index drawn with probability w[i] / sum(w), ``cumw`` the cumulative
    weights (non-decreasing, last > 0): the first i with ``cumw[i] > u * cumw[-1]``.
    Rows of zero weight are never drawn; with unit weights this is `rng_below`'s
    ``floor(u * n)`` exactly."""
    n = cumw.shape[0]
    u = rng_uniform(state) * cumw[n - 1]
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if cumw[mid] > u:
            hi = mid
        else:
            lo = mid + 1
    if lo == n:  # u rounded up to the total: the last row of positive weight
        lo = n - 1
        while lo > 0 and cumw[lo] == cumw[lo - 1]:
            lo -= 1
    return lo


# --- weighted or counted: helpers chosen by argument type (None or an array) ----


def _xlx(v, table):  # pragma: no cover - replaced by the overload in kernels
    raise NotImplementedError


@overload(_xlx, jit_options={"cache": True})
def _ol_xlx(v, table):
    """v * log2(v): a table lookup for integer counts, computed for weight sums."""
    if isinstance(v, types.Integer):
        return lambda v, table: table[v]
    return lambda v, table: v * np.log2(v) if v > 0.0 else 0.0


def _stat_buffer(n, stat_w):  # pragma: no cover
    raise NotImplementedError


@overload(_stat_buffer, jit_options={"cache": True})
def _ol_stat_buffer(n, stat_w):
    """Per-class statistics: int64 counts, or float64 weight sums."""
    if isinstance(stat_w, types.NoneType):
        return lambda n, stat_w: np.zeros(n, np.int64)
    return lambda n, stat_w: np.zeros(n, np.float64)


def _row_weight(stat_w, row):  # pragma: no cover
    raise NotImplementedError


@overload(_row_weight, jit_options={"cache": True})
def _ol_row_weight(stat_w, row):
    if isinstance(stat_w, types.NoneType):
        return lambda stat_w, row: 1
    return lambda stat_w, row: stat_w[row]


def _node_weights(stat_w, n):  # pragma: no cover
    raise NotImplementedError


@overload(_node_weights, jit_options={"cache": True})
def _ol_node_weights(stat_w, n):
    """The buffer of one node's weights in sample order (None when unweighted)."""
    if isinstance(stat_w, types.NoneType):
        return lambda stat_w, n: None
    return lambda stat_w, n: np.empty(n, np.float64)


def _fill_weights(wz, stat_w, idx, start, m):  # pragma: no cover
    raise NotImplementedError


@overload(_fill_weights, jit_options={"cache": True})
def _ol_fill_weights(wz, stat_w, idx, start, m):
    if isinstance(wz, types.NoneType):
        return lambda wz, stat_w, idx, start, m: None

    def impl(wz, stat_w, idx, start, m):
        for i in range(m):
            wz[i] = stat_w[idx[start + i]]
    return impl


def _left_stats(proj, seg, wz, n_classes, cl):  # pragma: no cover
    raise NotImplementedError


@overload(_left_stats, jit_options={"cache": True})
def _ol_left_stats(proj, seg, wz, n_classes, cl):
    """`left_counts` without weights, `left_weights` with them."""
    if isinstance(wz, types.NoneType):
        return lambda proj, seg, wz, n_classes, cl: left_counts(proj, seg, n_classes, cl)
    return lambda proj, seg, wz, n_classes, cl: left_weights(proj, seg, wz, n_classes, cl)


def _draw_row(state, n, draw_w):  # pragma: no cover
    raise NotImplementedError


@overload(_draw_row, jit_options={"cache": True})
def _ol_draw_row(state, n, draw_w):
    """A bootstrap row: uniform, or with probability proportional to its weight."""
    if isinstance(draw_w, types.NoneType):
        return lambda state, n, draw_w: rng_below(state, n)
    return lambda state, n, draw_w: weighted_below(state, draw_w)


# --- split statistics ----------------------------------------------------------


@njit(cache=True, nogil=True)
def project(Z, m, k, a, proj):
    """proj[i] = sum_j a[j] * Z[j, i] for i < m, summed in order j = 0..k-1.

    Z is (k, >=m) float64, the node's chosen features, one row per feature.
    The order of the sum is the one `tree_leaf` and `add_row_proba` use, so a
    training sample and the same row at prediction time take the same branch.
    Up to four features are added per pass over proj; Python's left-to-right
    evaluation keeps the sum bit-identical to the one-feature-at-a-time loop.
    """
    j = 0
    while j < k:
        r = min(k - j, 4)
        a0 = a[j]
        a1 = a[j + 1] if r > 1 else 0.0
        a2 = a[j + 2] if r > 2 else 0.0
        a3 = a[j + 3] if r > 3 else 0.0
        if j == 0:
            if r == 4:
                for i in range(m):
                    proj[i] = a0 * Z[0, i] + a1 * Z[1, i] + a2 * Z[2, i] + a3 * Z[3, i]
            elif r == 3:
                for i in range(m):
                    proj[i] = a0 * Z[0, i] + a1 * Z[1, i] + a2 * Z[2, i]
            elif r == 2:
                for i in range(m):
                    proj[i] = a0 * Z[0, i] + a1 * Z[1, i]
            else:
                for i in range(m):
                    proj[i] = a0 * Z[0, i]
        elif r == 4:
            for i in range(m):
                proj[i] = (proj[i] + a0 * Z[j, i] + a1 * Z[j + 1, i]
                           + a2 * Z[j + 2, i] + a3 * Z[j + 3, i])
        elif r == 3:
            for i in range(m):
                proj[i] = proj[i] + a0 * Z[j, i] + a1 * Z[j + 1, i] + a2 * Z[j + 2, i]
        elif r == 2:
            for i in range(m):
                proj[i] = proj[i] + a0 * Z[j, i] + a1 * Z[j + 1, i]
        else:
            for i in range(m):
                proj[i] = proj[i] + a0 * Z[j, i]
        j += r


@njit(cache=True, nogil=True)
def left_counts(proj, seg, n_classes, cl):
    """Per-class counts of proj < 1 over class-sorted segments; return N_L.

    Samples of a node are kept grouped by class, class c occupying
    ``seg[c]:seg[c+1]``, so each count is a branch-free reduction.
    """
    n_left = 0
    for c in range(n_classes):
        cnt = 0
        for i in range(seg[c], seg[c + 1]):
            cnt += proj[i] < 1.0
        cl[c] = cnt
        n_left += cnt
    return n_left


@njit(cache=True, nogil=True)
def left_weights(proj, seg, wz, n_classes, cl):
    """`left_counts` with weights: per-class weight sums of proj < 1 (wz: the
    node's weights in the same order as proj); return the left weight."""
    w_left = 0.0
    for c in range(n_classes):
        acc = 0.0
        for i in range(seg[c], seg[c + 1]):
            if proj[i] < 1.0:
                acc += wz[i]
        cl[c] = acc
        w_left += acc
    return w_left


@njit(cache=True, nogil=True)
def entropy_drop(cl, ct, n_classes, n_left, m, parent_term, xlogx):
    """Drop in entropy (Eq 2.4, log2) of a binary split of an m-sample node.

    cl: left class counts, ct: node class counts; ``xlogx[c] = c*log2(c)``;
    ``parent_term = xlogx[m] - sum_c xlogx[ct[c]]`` (= m * parent entropy).
    A split that sends every sample to one side has no gain (0.0). With
    float weight sums for counts (and m the node's weight) x log2 x is computed.
    """
    n_right = m - n_left
    if n_left == 0 or n_right == 0:
        return 0.0
    s = _xlx(n_left, xlogx) + _xlx(n_right, xlogx)
    for c in range(n_classes):
        s -= _xlx(cl[c], xlogx) + _xlx(ct[c] - cl[c], xlogx)
    return (parent_term - s) / m


@njit(cache=True, nogil=True)
def chi2_left(cl, ct, n_classes, n_left, m):
    """Chi-squared of Eq 2.6 as printed: left branch only.

    sum_c (N_L,c - N_c p_L)^2 / (N_c p_L), p_L = n_left / m, over classes present
    at the node (N_c > 0). p_L = 0 gives 0 (nothing expected, nothing sent);
    p_L = 1 gives 0 as every term vanishes.
    """
    if n_left == 0:
        return 0.0
    p_left = n_left / m
    chi = 0.0
    for c in range(n_classes):
        if ct[c] > 0:
            e = ct[c] * p_left
            d = cl[c] - e
            chi += d * d / e
    return chi


@njit(cache=True, nogil=True)
def split_drop(Z, m, k, a, seg, wz, ct, total, n_classes, parent_term, xlogx, proj, cl):
    """Entropy drop of the split a.x < 1 of the node held in Z (fills proj, cl).

    m samples; ct the node's class counts (or weight sums, with wz the samples'
    weights) and total their sum."""
    project(Z, m, k, a, proj)
    n_left = _left_stats(proj, seg, wz, n_classes, cl)
    return entropy_drop(cl, ct, n_classes, n_left, total, parent_term, xlogx)


# --- differential evolution ----------------------------------------------------


@njit(cache=True, nogil=True)
def init_individual(Z, m, k, std, state, out):
    """A random hyperplane through a random node sample, as a (a.x = 1).

    The normal w is drawn N(0, 1) in the node's standardised coordinates
    (w_j = g_j / std_j, 0 for a constant feature), so the plane through the
    sample x0 is w.x = w.x0 and a = w / (w.x0). Redrawn while |w.x0| is tiny
    relative to sum_j |w_j x0_j| (a plane through the origin has no such a).
    """
    dot = 0.0
    for _ in range(_INIT_TRIES):
        r0 = rng_below(state, m)
        dot = 0.0
        scale = 0.0
        for j in range(0, k, 2):
            g0, g1 = rng_normal_pair(state)
            out[j] = g0
            if j + 1 < k:
                out[j + 1] = g1
        for j in range(k):
            w = out[j] / std[j] if std[j] > 0.0 else 0.0
            out[j] = w
            v = w * Z[j, r0]
            dot += v
            scale += abs(v)
        if abs(dot) > _TINY_DOT * scale:
            break
    if dot == 0.0:
        for j in range(k):
            out[j] = 0.0
    else:
        for j in range(k):
            out[j] /= dot


@njit(cache=True, nogil=True)
def init_univariate(Z, m, k, std, state, out):
    """An axis-aligned threshold through a random node sample: a = e_j / x0_j.

    For x0_j > 0 the split sends x_j < x0_j left, for x0_j < 0 it sends
    x_j > x0_j left; both are the univariate cuts of a classic tree. Falls back
    to an oblique plane (`init_individual`) when the drawn value is 0 or the
    feature is constant at the node.
    """
    for _ in range(_INIT_TRIES):
        j = rng_below(state, k)
        r0 = rng_below(state, m)
        x0 = Z[j, r0]
        if std[j] > 0.0 and x0 != 0.0:
            for i in range(k):
                out[i] = 0.0
            out[j] = 1.0 / x0
            return
    init_individual(Z, m, k, std, state, out)


@njit(cache=True, nogil=True)
def de_split(Z, m, k, seg, wz, ct, total, n_classes, parent_term, xlogx, std,
             n_pop, n_iter, mutation, crossover, state,
             pop, new_pop, fit, new_fit, trial, proj, cl, best_a):
    """DE rand/1/bin (Eqs 2.10-2.12) for the split a.x < 1 of one node.

    Objective f(a) = -entropy_drop. pop/new_pop are (n_pop, >=k) and
    fit/new_fit (n_pop,) work buffers; the best individual of the last
    generation (lowest f, lowest index on ties) is copied to best_a[:k] and its
    drop returned.
    """
    for p in range(n_pop):
        # half the population starts as univariate cuts, half as oblique planes
        if p % 2 == 0:
            init_univariate(Z, m, k, std, state, pop[p])
        else:
            init_individual(Z, m, k, std, state, pop[p])
        fit[p] = -split_drop(Z, m, k, pop[p], seg, wz, ct, total, n_classes,
                             parent_term, xlogx, proj, cl)
    for _ in range(n_iter):
        for i in range(n_pop):
            r1 = rng_below(state, n_pop)
            while r1 == i:
                r1 = rng_below(state, n_pop)
            r2 = rng_below(state, n_pop)
            while r2 == i or r2 == r1:
                r2 = rng_below(state, n_pop)
            r3 = rng_below(state, n_pop)
            while r3 == i or r3 == r1 or r3 == r2:
                r3 = rng_below(state, n_pop)
            delta = rng_below(state, k)
            for j in range(k):
                if rng_uniform(state) < crossover or j == delta:
                    trial[j] = pop[r1, j] + mutation * (pop[r2, j] - pop[r3, j])
                else:
                    trial[j] = pop[i, j]
            f = -split_drop(Z, m, k, trial, seg, wz, ct, total, n_classes,
                            parent_term, xlogx, proj, cl)
            if f < fit[i]:  # the incumbent stays unless strictly beaten
                for j in range(k):
                    new_pop[i, j] = trial[j]
                new_fit[i] = f
            else:
                for j in range(k):
                    new_pop[i, j] = pop[i, j]
                new_fit[i] = fit[i]
        pop, new_pop = new_pop, pop
        fit, new_fit = new_fit, fit
    best = 0
    for p in range(1, n_pop):
        if fit[p] < fit[best]:
            best = p
    for j in range(k):
        best_a[j] = pop[best, j]
    return -fit[best]


# --- tree growing --------------------------------------------------------------


@njit(cache=True, nogil=True)
def draw_sample(y, n_classes, n_draw, bootstrap, draw_w, state, idx):
    """Fill idx[:n_draw] with the tree's sample, grouped by class (stable).

    With bootstrap, n_draw rows drawn with replacement (uniformly, or by weight
    with ``draw_w`` the cumulative weights); without, rows 0..n-1.
    """
    n = y.shape[0]
    raw = np.empty(n_draw, np.int64)
    if bootstrap:
        for i in range(n_draw):
            raw[i] = _draw_row(state, n, draw_w)
    else:
        for i in range(n_draw):
            raw[i] = i
    start = np.zeros(n_classes + 1, np.int64)
    for i in range(n_draw):
        start[y[raw[i]] + 1] += 1
    for c in range(n_classes):
        start[c + 1] += start[c]
    for i in range(n_draw):
        c = y[raw[i]]
        idx[start[c]] = raw[i]
        start[c] += 1


@njit(cache=True, nogil=True)
def draw_features(n_features, k, state, perm):
    """Partial Fisher-Yates: perm[:k] becomes k distinct random features.

    perm is any permutation of 0..n_features-1 (kept between nodes).
    """
    for j in range(k):
        r = j + rng_below(state, n_features - j)
        t = perm[j]
        perm[j] = perm[r]
        perm[r] = t


@njit(cache=True, nogil=True)
def grow_tree(X, y, n_classes, n_draw, bootstrap, k, n_pop, n_iter, mutation,
              crossover, chi2_threshold, xlogx, state,
              left, right, feat, coef, value, draw_w=None, stat_w=None):
    """Grow one tree depth first (explicit stack) into preallocated arrays.

    X (n, d) float64, y (n,) int64 class indices. Output arrays have room for
    2 * n_draw - 1 nodes: left/right (cap,) int32 child indices local to the
    tree (-1: leaf), feat (cap, k) int32 (-1 at leaves), coef (cap, k)
    float64 (0 at leaves), value (cap, n_classes) class fractions of the
    node's sample. Returns the number of nodes. ``draw_w`` / ``stat_w``: the
    sample weights (module docstring); None for the unweighted forest.
    """
    n_features = X.shape[1]
    idx = np.empty(n_draw, np.int64)
    tmp = np.empty(n_draw, np.int64)
    draw_sample(y, n_classes, n_draw, bootstrap, draw_w, state, idx)
    perm = np.arange(n_features).astype(np.int32)

    Z = np.empty((k, n_draw), np.float64)
    proj = np.empty(n_draw, np.float64)
    std = np.empty(k, np.float64)
    pop = np.empty((n_pop, k), np.float64)
    new_pop = np.empty((n_pop, k), np.float64)
    fit = np.empty(n_pop, np.float64)
    new_fit = np.empty(n_pop, np.float64)
    trial = np.empty(k, np.float64)
    best_a = np.empty(k, np.float64)
    ct = _stat_buffer(n_classes, stat_w)
    cl = np.empty_like(ct)
    pct = np.empty_like(ct)
    nct = np.empty(n_classes, np.int64)
    pseg = np.empty(n_classes + 1, np.int64)
    wz = _node_weights(stat_w, n_draw)

    st_node = np.empty(n_draw + 1, np.int64)
    st_start = np.empty(n_draw + 1, np.int64)
    st_end = np.empty(n_draw + 1, np.int64)
    st_node[0] = 0
    st_start[0] = 0
    st_end[0] = n_draw
    top = 1
    n_nodes = 1

    while top > 0:
        top -= 1
        node = st_node[top]
        start = st_start[top]
        end = st_end[top]
        m = end - start

        for c in range(n_classes):
            ct[c] = 0
            nct[c] = 0
        for i in range(start, end):
            ct[y[idx[i]]] += _row_weight(stat_w, idx[i])
            nct[y[idx[i]]] += 1
        total = ct.sum()
        # The search sees only the classes present (pct, their segments pseg
        # in the class-sorted sample), which keeps deep nodes cheap.
        n_present = np.int64(0)       # not the literal 0: a literal argument types de_split twice
        pseg[0] = 0
        for c in range(n_classes):
            value[node, c] = ct[c] / total
            if nct[c] > 0:
                pct[n_present] = ct[c]
                pseg[n_present + 1] = pseg[n_present] + nct[c]
                n_present += 1

        # Leaf unless a split can pass: the left-only chi-squared is at most
        # N_R <= m - 1 (with weights: the right weight < the node's weight),
        # so smaller nodes are leaves without a search.
        bound = total - 1 if stat_w is None else total
        is_leaf = m < 2 or n_present < 2 or bound < chi2_threshold
        if not is_leaf:
            draw_features(n_features, k, state, perm)
            any_var = False
            for j in range(k):
                f = perm[j]
                mean = 0.0
                lo = np.inf
                hi = -np.inf
                for i in range(m):
                    v = X[idx[start + i], f]
                    Z[j, i] = v
                    mean += v
                    lo = min(lo, v)
                    hi = max(hi, v)
                mean /= m
                var = 0.0
                for i in range(m):
                    d = Z[j, i] - mean
                    var += d * d
                # Constant means equal values, not a rounding-level variance.
                std[j] = np.sqrt(var / m) if hi > lo else 0.0
                if std[j] > 0.0:
                    any_var = True
            if not any_var:
                is_leaf = True
        if not is_leaf:
            _fill_weights(wz, stat_w, idx, start, m)
            parent_term = _xlx(total, xlogx)
            for c in range(n_present):
                parent_term -= _xlx(pct[c], xlogx)
            drop = de_split(Z, m, k, pseg, wz, pct, total, n_present, parent_term, xlogx,
                            std, n_pop, n_iter, mutation, crossover, state,
                            pop, new_pop, fit, new_fit, trial, proj, cl, best_a)
            if drop <= 0.0:
                is_leaf = True
            else:
                project(Z, m, k, best_a, proj)
                n_left = _left_stats(proj, pseg, wz, n_present, cl)
                if chi2_left(cl, pct, n_present, n_left, total) < chi2_threshold:
                    is_leaf = True
        if is_leaf:
            left[node] = -1
            right[node] = -1
            for j in range(k):
                feat[node, j] = -1
                coef[node, j] = 0.0
            continue

        # Stable partition keeps both children grouped by class.
        nl = 0
        nr = 0
        for i in range(m):
            if proj[i] < 1.0:
                idx[start + nl] = idx[start + i]
                nl += 1
            else:
                tmp[nr] = idx[start + i]
                nr += 1
        for i in range(nr):
            idx[start + nl + i] = tmp[i]

        left[node] = n_nodes
        right[node] = n_nodes + 1
        for j in range(k):
            feat[node, j] = perm[j]
            coef[node, j] = best_a[j]
        st_node[top] = n_nodes + 1
        st_start[top] = start + nl
        st_end[top] = end
        top += 1
        st_node[top] = n_nodes
        st_start[top] = start
        st_end[top] = start + nl
        top += 1
        n_nodes += 2
    return n_nodes


@njit(cache=True, nogil=True)
def fit_trees(X, y, n_classes, seeds, n_draw, bootstrap, k, n_pop, n_iter,
              mutation, crossover, chi2_threshold, xlogx,
              left, right, feat, coef, value, n_nodes, draw_w=None, stat_w=None):
    """Grow len(seeds) trees, tree t from seeds[t] (uint64[4]).

    Outputs are (n_trees, cap, ...) arenas, cap = 2 * n_draw - 1; n_nodes[t]
    receives tree t's size. Each tree touches only its own rows and state, so
    the caller may grow slices of the trees in threads (`recognizer.threads`)
    and the result is the same for any thread count.
    """
    for t in range(seeds.shape[0]):
        state = seeds[t].copy()
        n_nodes[t] = grow_tree(X, y, n_classes, n_draw, bootstrap, k, n_pop,
                               n_iter, mutation, crossover, chi2_threshold,
                               xlogx, state, left[t], right[t], feat[t],
                               coef[t], value[t], draw_w, stat_w)


# --- prediction ----------------------------------------------------------------


@njit(cache=True, nogil=True)
def tree_leaf(x, root, left, right, feat, coef):
    """Index of the leaf of the tree rooted at `root` that row x reaches."""
    node = root
    k = feat.shape[1]
    while left[node] >= 0:
        s = 0.0
        for j in range(k):
            s += coef[node, j] * x[feat[node, j]]
        node = left[node] if s < 1.0 else right[node]
    return node


@njit(cache=True, nogil=True)
def fast_layout(roots, left, right, feat):
    """The branch-free layout the proba kernels walk.

    Returns child (n_nodes, 2) int32 with child[i, 0] / child[i, 1] the left /
    right child and leaves pointing to themselves, feat with leaves' -1
    replaced by 0 (any valid index), and the depth (longest root-leaf path) of
    each tree. Walking depth[t] steps from the root then always ends at the
    leaf, whatever the path length.
    """
    n_nodes = left.shape[0]
    child = np.empty((n_nodes, 2), np.int32)
    feat0 = np.empty_like(feat)
    for i in range(n_nodes):
        if left[i] >= 0:
            child[i, 0] = left[i]
            child[i, 1] = right[i]
        else:
            child[i, 0] = i
            child[i, 1] = i
        for j in range(feat.shape[1]):
            feat0[i, j] = feat[i, j] if feat[i, j] >= 0 else 0
    depth = np.zeros(roots.shape[0], np.int64)
    stack = np.empty(n_nodes + 1, np.int64)
    level = np.empty(n_nodes + 1, np.int64)
    for t in range(roots.shape[0]):
        stack[0] = roots[t]
        level[0] = 0
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            d = level[top]
            if left[node] < 0:
                if d > depth[t]:
                    depth[t] = d
                continue
            stack[top] = left[node]
            level[top] = d + 1
            stack[top + 1] = right[node]
            level[top + 1] = d + 1
            top += 2
    return child, feat0, depth


@njit(cache=True, nogil=True)
def _walk(x, node, steps, child, feat, coef):
    """Leaf of one tree: `steps` branch-free moves from `node`."""
    k = feat.shape[1]
    for _ in range(steps):
        s = 0.0
        for j in range(k):
            s += coef[node, j] * x[feat[node, j]]
        node = child[node, np.int64(not s < 1.0)]
    return node


@njit(cache=True, nogil=True)
def add_row_proba(x, roots, depth, child, feat, coef, value, out):
    """out[:] = mean over trees of the class fractions of x's leaves.

    Uses the `fast_layout` arrays. Trees are walked four at a time in lock
    step without branches (leaves loop on themselves), which overlaps their
    memory and arithmetic latencies; each tree's sum runs in the stored
    feature order, as in fitting.
    """
    n_classes = value.shape[1]
    n_trees = roots.shape[0]
    k = feat.shape[1]
    for c in range(n_classes):
        out[c] = 0.0
    t = 0
    while t + 4 <= n_trees:
        n0 = roots[t]
        n1 = roots[t + 1]
        n2 = roots[t + 2]
        n3 = roots[t + 3]
        steps = max(max(depth[t], depth[t + 1]), max(depth[t + 2], depth[t + 3]))
        for _ in range(steps):
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for j in range(k):
                s0 += coef[n0, j] * x[feat[n0, j]]
                s1 += coef[n1, j] * x[feat[n1, j]]
                s2 += coef[n2, j] * x[feat[n2, j]]
                s3 += coef[n3, j] * x[feat[n3, j]]
            n0 = child[n0, np.int64(not s0 < 1.0)]
            n1 = child[n1, np.int64(not s1 < 1.0)]
            n2 = child[n2, np.int64(not s2 < 1.0)]
            n3 = child[n3, np.int64(not s3 < 1.0)]
        for c in range(n_classes):
            out[c] += value[n0, c] + value[n1, c] + value[n2, c] + value[n3, c]
        t += 4
    while t < n_trees:
        leaf = _walk(x, roots[t], depth[t], child, feat, coef)
        for c in range(n_classes):
            out[c] += value[leaf, c]
        t += 1
    inv = 1.0 / n_trees
    for c in range(n_classes):
        out[c] *= inv


@njit(cache=True, nogil=True)
def predict_proba_batch(X, roots, depth, child, feat, coef, value, out):
    """out (n, n_classes): summed leaf fractions / n_trees for every row of X (rows apart: threads
    may take slices of X and out)."""
    for r in range(X.shape[0]):
        add_row_proba(X[r], roots, depth, child, feat, coef, value, out[r])


@njit(cache=True, nogil=True)
def predict_proba_row(x, roots, depth, child, feat, coef, value):
    """Class shares of one row, the single-row fast path. Returns (ok, proba).

    ok is False when x holds NaN or inf (then proba is undefined).
    """
    out = np.empty(value.shape[1], np.float64)
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return False, out
    add_row_proba(x, roots, depth, child, feat, coef, value, out)
    return True, out


@njit(cache=True, nogil=True)
def apply_batch(X, roots, left, right, feat, coef, out):
    """out (n, n_trees) int64: the leaf index each row reaches in each tree (rows apart)."""
    for r in range(X.shape[0]):
        for t in range(roots.shape[0]):
            out[r, t] = tree_leaf(X[r], roots[t], left, right, feat, coef)
