"""The BSP process in law (spec §1.8, Appendix A) and the online expansion's equality in law."""
import numpy as np
import pytest

from qbsp_rl.model import process


@pytest.fixture(scope="module")
def dense_square():
    return np.random.default_rng(0).uniform(size=(3000, 2))


@pytest.mark.parametrize("budget", [0.5, 1.0])
def test_mean_leaf_count_matches_stit_identity(dense_square, budget):
    """E[#leaves(B)] = 1 + B·PE + πB²·Area on the unit square (PE = 4, Area = 1)."""
    expected = 1 + 4 * budget + np.pi * budget**2
    counts = np.array([process.sample_partition(dense_square, budget, seed=s).max() + 1 for s in range(300)])
    se = counts.std(ddof=1) / np.sqrt(counts.size)
    # hulls of 3000 uniform points lose O(n^{-1/2}) of the square; allow that plus 4 standard errors
    assert abs(counts.mean() - expected) < 4 * se + 0.02 * expected, (counts.mean(), expected, se)


def test_leaf_count_grows_with_budget(dense_square):
    small = np.mean([process.sample_partition(dense_square, 0.3, seed=s).max() + 1 for s in range(100)])
    large = np.mean([process.sample_partition(dense_square, 1.5, seed=s).max() + 1 for s in range(100)])
    assert large > small + 3


def test_min_leaf_samples_stops_small_leaves():
    X = np.random.default_rng(1).uniform(size=(60, 3))
    for s in range(30):
        labels = process.sample_partition(X, 50.0, seed=s, min_leaf_samples=10)
        sizes = np.bincount(labels)
        # every cut was of a leaf with >= 10 points; with a huge budget every leaf ends below 10
        assert sizes.max() < 10 and len(sizes) >= 6


def _reference_cut_pairs(X, budget, rng, pick_by_parent=False):
    """The pairs of every cut of one tree of the prior BSP process, node by node with every rate exact (no
    thinning): a node born at t0 splits at t0 + Exp(Σ_p PE_p) if that is within the budget, on a pair ∝ PE_p
    with θ ∝ l(θ) and u uniform. ``pick_by_parent`` is a wrong variant for the test's power: the pair drawn
    ∝ the parent's perimeters (thinning without its accept step)."""
    pairs = [(i, j) for i in range(X.shape[1]) for j in range(i + 1, X.shape[1])]
    used = []
    todo = [(np.arange(X.shape[0]), 0.0, None)]
    while todo:
        idx, t0, parent_pe = todo.pop()
        hulls = [process.convex_hull(X[idx][:, list(pr)]) for pr in pairs]
        pe = np.array([process.perimeter(h) for h in hulls])
        t = t0 + rng.exponential(1.0 / pe.sum()) if pe.sum() > 0 else np.inf
        if t > budget:
            continue
        w = parent_pe * (pe > 0) if pick_by_parent and parent_pe is not None else pe
        q = rng.choice(len(pairs), p=w / w.sum())
        used.append(q)
        theta, u = process.sample_cut(hulls[q], rng)
        left = np.cos(theta) * X[idx, pairs[q][0]] + np.sin(theta) * X[idx, pairs[q][1]] < u
        todo += [(idx[left], t, pe), (idx[~left], t, pe)]
    return used


def _pair_shares(trees, n_pairs):
    counts = np.bincount(np.concatenate([np.asarray(t, np.int64) for t in trees]), minlength=n_pairs)
    return counts / counts.sum(), counts.sum()


def test_pairwise_thinning_is_the_prior_in_law():
    """The kernel bounds a child's perimeters by its parent's and computes a pair's hull only when an event
    picks it (docs/algorithm.md §7.1, session 15). With 6 pairs whose perimeters shrink unequally below the
    root (two outliers in one feature), its trees cut as often and on the same pairs as the exact process."""
    rng = np.random.default_rng(5)
    X = rng.uniform(size=(10, 4)) * np.array([1.0, 0.2, 0.3, 0.5])
    X[:2, 1] += [3.0, -3.0]
    budget, reps = 0.1, 4000
    kernel = []
    for s in range(reps):
        t = process.sample_tree(X, budget, seed=s)._tree
        nn = t.n_nodes
        kernel.append(t.pair[:nn][t.left[:nn] >= 0])
    ref_rng = np.random.default_rng(123)
    exact = [_reference_cut_pairs(X, budget, ref_rng) for _ in range(reps)]
    nk = np.array([len(c) for c in kernel])
    ne = np.array([len(c) for c in exact])
    assert 1.5 < ne.mean() < X.shape[0] - 3  # some cuts below the root, not every point alone
    se = np.sqrt(nk.var() / reps + ne.var() / reps)
    assert abs(nk.mean() - ne.mean()) < 4 * se, (nk.mean(), ne.mean(), se)
    pk, n_k = _pair_shares(kernel, 6)
    pe, n_e = _pair_shares(exact, 6)
    tol = 4 * np.sqrt(pe * (1 - pe) * (1 / n_k + 1 / n_e)) + 1e-12
    assert np.all(np.abs(pk - pe) < tol), (pk, pe, tol)
    # and the test has power: picking the pair by the parent's perimeters is detectably different
    pw, _ = _pair_shares([_reference_cut_pairs(X, budget, ref_rng, pick_by_parent=True) for _ in range(reps)], 6)
    assert np.any(np.abs(pw - pe) > tol), (pw, pe, tol)


def _co_membership(labels_list):
    L = np.array(labels_list)
    n = L.shape[1]
    return np.array([[np.mean(L[:, i] == L[:, j]) for j in range(n)] for i in range(n)])


@pytest.mark.parametrize("d", [2, 3])
def test_online_expansion_equals_batch_in_law(d):
    """Batch growth on n points vs growth on n-1 then ExtendBSP of the last (spec App. A)."""
    rng = np.random.default_rng(2)
    n = 8
    X = rng.uniform(size=(n, d))
    X[-1] = 1.4  # outside the hull of the others, so the expansion must insert cuts above nodes
    budget = 1.5 if d == 2 else 1.0
    reps = 3000
    batch, online = [], []
    for s in range(reps):
        batch.append(process.sample_tree(X, budget, seed=s).apply(X))
        tree = process.sample_tree(X[:-1], budget, seed=reps + s)
        online.append(tree.extend(X[-1:], seed=2 * reps + s).apply(X))
    groups_b = np.array([len(np.unique(r)) for r in batch])
    groups_o = np.array([len(np.unique(r)) for r in online])
    se = np.sqrt(groups_b.var() / reps + groups_o.var() / reps)
    assert abs(groups_b.mean() - groups_o.mean()) < 4 * se
    cb, co = _co_membership(batch), _co_membership(online)
    # each co-membership probability agrees within ~4 standard errors of a difference of proportions
    assert np.max(np.abs(cb - co)) < 4 * np.sqrt(0.5 / reps) + 1e-9
    # and the test has power: ignoring the new point (no insertion ever) is detectably different
    frozen = [process.sample_tree(X[:-1], budget, seed=s).apply(X) for s in range(reps)]
    cf = _co_membership(frozen)
    assert np.max(np.abs(cb[-1] - cf[-1])) > 4 * np.sqrt(0.5 / reps)


def test_partition_invariants():
    X = np.random.default_rng(3).normal(size=(500, 4))
    tree = process.sample_tree(X, 0.6, seed=4)
    leaves = tree.apply(X)
    t = tree._tree
    nn = t.n_nodes
    assert set(np.unique(leaves)) <= set(np.flatnonzero(t.left[:nn] < 0))
    for k in range(nn):
        if t.left[k] >= 0:
            # counts add up, and the cut passes through the node's hull of its pair
            assert t.cnt[k] == t.cnt[t.left[k]] + t.cnt[t.right[k]]
            assert t.cnt[t.left[k]] > 0 and t.cnt[t.right[k]] > 0
            p = t.pair[k]
            h = t.hlen[k, p]
            proj = t.cc[k] * t.hx[k, p, :h] + t.ss[k] * t.hy[k, p, :h]
            assert proj.min() < t.uu[k] <= proj.max()
            assert t.tsplit[k] < t.tsplit[t.left[k]] or t.left[t.left[k]] < 0
    assert sum(t.cnt[k] for k in range(nn) if t.left[k] < 0) == len(X)


def test_sample_partition_rejects_bad_input():
    with pytest.raises(ValueError, match="budget must be a finite float > 0"):
        process.sample_partition(np.zeros((3, 2)), 0.0, seed=0)
    with pytest.raises(ValueError, match="2-D array"):
        process.sample_partition(np.zeros(3), 1.0, seed=0)
    with pytest.raises(ValueError, match="finite"):
        process.sample_partition(np.array([[np.nan, 0.0]]), 1.0, seed=0)


def test_stored_hulls_stay_bounded_on_points_of_a_circle():
    """cos/sin features (Acrobot) put every point on a hull: stored hulls keep at most HULL_MAX vertices,
    the inscribed polygon's perimeter stays within cos(π / HULL_MAX) of the exact one, and online
    expansion does not grow the tree's memory with the points it sees."""
    from scipy.spatial import ConvexHull

    from qbsp_rl.model._kernels.extend import HULL_MAX

    rng = np.random.default_rng(5)
    ang = rng.uniform(0, 2 * np.pi, 4000)
    X = np.stack([np.cos(ang), np.sin(ang), rng.normal(size=4000)], axis=1)
    tree = process.sample_tree(X[:2000], 0.05, seed=1)
    t = tree._tree
    assert t.hlen.max() <= HULL_MAX
    exact = ConvexHull(X[:2000, :2])
    v = X[:2000, :2][exact.vertices]
    pe_exact = np.sum(np.linalg.norm(v - np.roll(v, 1, axis=0), axis=1))
    h = t.hlen[0, 0]
    hv = np.stack([t.hx[0, 0, :h], t.hy[0, 0, :h]], axis=1)
    pe_stored = np.sum(np.linalg.norm(hv - np.roll(hv, 1, axis=0), axis=1))
    assert np.cos(np.pi / HULL_MAX) * pe_exact <= pe_stored <= pe_exact + 1e-12
    before = t.nbytes / max(t.n_nodes, 1)
    tree.extend(X[2000:], seed=2)
    assert t.hlen.max() <= HULL_MAX
    assert t.nbytes / t.n_nodes <= before * 1.01  # per-node storage is fixed, whatever the points


def test_online_expansion_resumes_when_node_room_runs_out():
    """The expansion kernel stops before a point when fewer than 2 nodes are free and resumes from there:
    room added in small steps gives exactly the tree of one call with room for every point."""
    from qbsp_rl.model._kernels import extend as ek

    rng = np.random.default_rng(3)
    X = rng.normal(size=(1500, 3))
    base = process.sample_tree(X[:300], 2.0, seed=4)
    X_new = X[300:] * 3.0  # far outside the hulls: many insertions
    order = np.arange(X_new.shape[0], dtype=np.int64)
    fields = ("left", "right", "parent", "pair", "cc", "ss", "uu", "tsplit", "hx", "hy", "hlen")

    def run(step):
        t = base._tree.copy()
        state = process._rng_state(7)
        done, calls, inserted = 0, 0, 0
        while done < len(order):
            t.ensure_nodes(step)
            ins, done = ek.extend_batch(X_new, order, done, float(base.budget), base._pairs, state,
                                        *(getattr(t, f) for f in fields), t.tst)
            inserted += ins
            calls += 1
        t.compact()
        return t, inserted, calls

    whole, n_whole, calls_whole = run(2 * len(order))
    stepped, n_stepped, calls_stepped = run(2)
    assert calls_whole == 1 and calls_stepped >= 3 and n_whole > 50  # (room doubles at each call)
    assert n_stepped == n_whole and stepped.n_nodes == whole.n_nodes
    for f in fields + ("mu", "cnt", "sse"):
        assert np.array_equal(getattr(stepped, f), getattr(whole, f)), f
