"""The posterior cut proposal in law (docs/algorithm.md §3): its weights against brute force, the
marginal likelihood against an independent closed form, the prior recovered when the likelihood
cannot tell cuts apart, and the window hulls the roots share. The ranking tilt on this proposal is
tested in test_ranking_tilt.py."""
import numpy as np
import pytest
from scipy import stats

from qbsp_rl.model import _smc
from qbsp_rl.model._kernels import grow as gk
from qbsp_rl.model._kernels import direction as dk
from qbsp_rl.model._kernels import posterior as pk
from qbsp_rl.model._kernels import rng as _rng
from qbsp_rl.model._kernels import layout as _lay
from qbsp_rl.model._kernels.rng import make_state
from tests._support import _closed_form_logm


TINY_TAU2 = 1e-300  # τ² → 0: every leaf's g(n, S) is 0 to machine precision, so every ρ is exactly 1


def _data(X, y, *, K, tau2=0.5, sigma2=0.2, min_leaf=2, min_child=1, max_leaves=10_000):
    N = X.shape[0]
    return _smc.TreeData(X=np.ascontiguousarray(X), Y=np.ascontiguousarray(y.reshape(N, -1)),
                         pairs=np.array([(i, j) for i in range(X.shape[1]) for j in range(i + 1, X.shape[1])],
                                        np.int64),
                         m0=np.zeros(1), tau2=np.array([tau2]), sigma2=np.array([sigma2]), min_leaf=min_leaf,
                         max_leaves=max_leaves, use_rank=False, base=np.zeros((N, 2)),
                         amapw=np.array([[1.0, 0.0]]), trank=np.ones((N, 2)), n_candidates=K,
                         min_child=min_child)


def test_leaf_logm_matches_the_closed_form_normal_marginal():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 30):
        y = rng.normal(0.3, 1.2, size=n)
        for tau2, sigma2 in ((0.5, 0.2), (4.0, 0.01), (0.01, 3.0)):
            got = gk.leaf_logm(n, np.array([y.sum()]), np.array([(y * y).sum()]), np.array([tau2]),
                               np.array([sigma2]))
            assert got == pytest.approx(_closed_form_logm(y, tau2, sigma2), rel=1e-10, abs=1e-9)


def test_particle_loglik_is_the_exact_total_after_cuts():
    """st[1] (window constant + Σ g) equals Σ leaf_logm over the leaves, whatever the cuts."""
    rng = np.random.default_rng(1)
    X = rng.uniform(size=(200, 3))
    y = np.sin(4 * X[:, 0]) + 0.1 * rng.normal(size=200)
    data = _data(X, y, K=3)
    p = _smc.Particle.root(data, 16)
    p.grow(data, 3.0, make_state(np.random.SeedSequence(2)))
    assert p.n_leaves > 3
    total = 0.0
    for k in range(p.n_nodes):
        if p.left[k] < 0:
            yk = y[p.perm[p.start[k]:p.end[k]]]
            total += gk.leaf_logm(yk.size, np.array([yk.sum()]), np.array([(yk * yk).sum()]),
                                  data.tau2, data.sigma2)
    assert p.loglik == pytest.approx(total, rel=1e-9)


def _brute_force_z(X, y, d1, d2, c, s, tau2, sigma2, min_child=1):
    """E_u[ρ] over the offset, by enumerating the partitions with the closed-form marginal likelihood."""
    z = c * X[:, d1] + s * X[:, d2]
    order = np.argsort(z)
    zs = z[order]
    width = zs[-1] - zs[0]
    logm_p = _closed_form_logm(y, tau2, sigma2)
    total = 0.0
    n = len(y)
    for j in range(1, n):
        gap = zs[j] - zs[j - 1]
        if gap <= 0 or j < min_child or n - j < min_child:
            continue
        left = y[order[:j]]
        right = y[order[j:]]
        rho = np.exp(_closed_form_logm(left, tau2, sigma2) + _closed_form_logm(right, tau2, sigma2) - logm_p)
        total += gap / width * rho
    return total


@pytest.mark.parametrize("min_child", [1, 3])
def test_particle_weight_equals_a_brute_force_sum_over_candidates_and_intervals(min_child):
    """n = 12 points in 3-D (3 pairs), M = K P candidates: the weight is the multiple-try estimate
    Ẑ = a_k Z_k / (M π_k) of the selected candidate k, π_k ∝ a_k exp(log Z̃_k) from the selection
    scores, a_j = P PE_p / Σ PE, Z_k a brute-force sum over the offset intervals with the closed-form
    marginal likelihood; the same stream gives the particle that weight and an offset inside the
    interval posterior's support."""
    rng = np.random.default_rng(3)
    n = 12
    X = rng.uniform(size=(n, 3))
    y = 2.0 * (X[:, 0] > 0.5) + 0.3 * rng.normal(size=n)
    K = 3
    data = _data(X, y, K=K, min_child=min_child)
    p = _smc.Particle.root(data, 8)
    sc = data.scratch(8)
    # perimeters, independently of the kernels
    pe = np.array([stats_hull_perimeter(X[:, list(pr)]) for pr in data.pairs])
    assert p.rate[0] < 0  # the root's rate is left to its candidates, which compute the perimeters with their hulls
    state = make_state(np.random.SeedSequence(4))
    pair, c, s, u, lzh, lz, tot = pk.choose_direction(data.win, data.cfg, p.perm, 0, n, p.S[0], p.logm[0],
                                                      p.pe[0], True, -1, 0.0, 0.0, state, sc)
    np.testing.assert_allclose(p.pe[0], pe, rtol=1e-12)
    assert tot == pytest.approx(pe.sum(), rel=1e-12)
    P = data.pairs.shape[0]
    M = K * P
    assert [int(np.sum(sc.cand_p[:M] == q)) for q in range(P)] == [K] * P  # stratified over pairs
    cands = [(int(sc.cand_p[j]), float(sc.cand_c[j]), float(sc.cand_s[j])) for j in range(M)]
    k = cands.index((pair, c, s))
    z_k = _brute_force_z(X, y, *data.pairs[pair], c, s, 0.5, 0.2, min_child)
    assert np.exp(lz) == pytest.approx(z_k, rel=1e-9)
    # the selection scores, recomputed on the same (whole, m = n) sample
    sub = np.ascontiguousarray(p.perm[:n])
    dk.gather_subsample(data.win, sub, n, sc)
    log_a = np.log(P * pe[[q for q, _, _ in cands]] / pe.sum())
    score = np.array([dk.direction_score(data.win, sub, n, *data.pairs[q], cc, ss, p.S[0], p.logm[0], min_child, sc)
                      for q, cc, ss in cands])
    logit = log_a + score
    log_pi = logit - np.logaddexp.reduce(logit)
    assert lzh == pytest.approx(log_a[k] + np.log(z_k) - np.log(M) - log_pi[k], rel=1e-9)
    # the particle's incremental weight for that cut is the same number (same stream)
    p2 = _smc.Particle.root(data, 8)
    p2.a.pe[0] = p.pe[0]  # posterior_cut reads the leaf's perimeters
    _, c2, s2, u2, lzh2 = pk.posterior_cut(data.win, data.cfg, p2.a, 0, make_state(np.random.SeedSequence(4)),
                                           data.scratch(8))
    assert (lzh2, u2) == (pytest.approx(lzh, rel=1e-12), u)
    proj = c2 * X[:, data.pairs[pair, 0]] + s2 * X[:, data.pairs[pair, 1]]
    n_left = int(np.sum(proj < u))
    assert min_child <= n_left <= n - min_child


def test_selection_score_is_the_binned_interval_sum():
    """direction_score = log Σ_k (1/B) ρ(points in bins < k) over B equal-width bins of the projections,
    each ρ from the closed-form marginal likelihood (brute force, n = 200)."""
    rng = np.random.default_rng(8)
    n = 200
    X = rng.uniform(size=(n, 2))
    y = np.sin(4 * X[:, 0]) + 0.2 * rng.normal(size=n)
    data = _data(X, y, K=2, min_child=2)
    p = _smc.Particle.root(data, 8)
    sc = data.scratch(8)
    c, s = np.cos(0.7), np.sin(0.7)
    dk.gather_subsample(data.win, np.arange(n), n, sc)
    got = dk.direction_score(data.win, np.arange(n), n, 0, 1, c, s, p.S[0], p.logm[0], 2, sc)
    z = c * X[:, 0] + s * X[:, 1]
    B = _lay.SCORE_BINS
    bins = np.minimum(((z - z.min()) * (B / np.ptp(z))).astype(int), B - 1)
    ys = y - data.m0[0]
    logm_p = _closed_form_logm(ys, 0.5, 0.2)
    terms = []
    for k in range(1, B):
        left = bins < k
        if 2 <= left.sum() <= n - 2:
            terms.append(_closed_form_logm(ys[left], 0.5, 0.2) + _closed_form_logm(ys[~left], 0.5, 0.2) - logm_p)
    assert got == pytest.approx(np.logaddexp.reduce(terms) - np.log(B), rel=1e-9)


def stats_hull_perimeter(P2):
    from scipy.spatial import ConvexHull

    h = ConvexHull(P2)
    v = P2[h.vertices]
    return float(np.sum(np.linalg.norm(v - np.roll(v, 1, axis=0), axis=1)))


def test_mean_weight_is_unbiased_for_the_exact_normaliser():
    """E[Ẑ] = Z = ∫ (l(θ)/PE) E_u[ρ | θ] dθ (d = 2, one pair), by dense quadrature over θ."""
    rng = np.random.default_rng(5)
    n = 12
    X = rng.uniform(size=(n, 2))
    y = 1.5 * X[:, 1] + 0.2 * rng.normal(size=n)
    thetas = (np.arange(4000) + 0.5) * np.pi / 4000
    widths = np.array([np.ptp(np.cos(t) * X[:, 0] + np.sin(t) * X[:, 1]) for t in thetas])
    zt = np.array([_brute_force_z(X, y, 0, 1, np.cos(t), np.sin(t), 0.5, 0.2) for t in thetas[::8]])
    dens = widths[::8] / np.sum(widths[::8])
    exact = float(np.sum(dens * zt))
    data = _data(X, y, K=2)
    draws = []
    for r in range(4000):
        p = _smc.Particle.root(data, 8)
        draws.append(np.exp(pk.posterior_cut(data.win, data.cfg, p.a, 0, make_state(np.random.SeedSequence(r)),
                                             data.scratch(8))[4]))
    draws = np.array(draws)
    se = draws.std(ddof=1) / np.sqrt(draws.size)
    assert abs(draws.mean() - exact) < 4 * se + 1e-3 * exact, (draws.mean(), exact, se)


@pytest.fixture(scope="module")
def dense_square():
    return np.random.default_rng(0).uniform(size=(3000, 2))


@pytest.mark.parametrize("budget", [0.5, 1.0])
def test_posterior_with_uninformative_likelihood_keeps_the_leaf_count_identity(dense_square, budget):
    """τ² → 0: every ρ = 1, so the posterior proposal is the prior; E[#leaves] = 1 + 4B + πB²."""
    y = np.random.default_rng(1).normal(size=3000)
    data = _data(dense_square, y, K=3, tau2=TINY_TAU2, min_leaf=1)
    counts = []
    for s in range(300):
        p = _smc.Particle.root(data, 16)
        p.grow(data, budget, make_state(np.random.SeedSequence(s)))
        counts.append(p.n_leaves)
        assert p.stage_logw == pytest.approx(0.0, abs=1e-9)  # every Ẑ = 1
    counts = np.array(counts)
    expected = 1 + 4 * budget + np.pi * budget**2
    se = counts.std(ddof=1) / np.sqrt(counts.size)
    assert abs(counts.mean() - expected) < 4 * se + 0.02 * expected, (counts.mean(), expected, se)


def test_posterior_with_uninformative_likelihood_keeps_the_theta_density_and_uniform_offset():
    """On a 1 x r rectangle the first cut's θ has density l(θ)/PE = (|cos θ| + r|sin θ|)/(2 + 2r) and
    u is uniform on the projection, exactly as under the prior."""
    r = 0.25
    X = np.random.default_rng(3).uniform(size=(3000, 2)) * [1.0, r]
    y = np.random.default_rng(2).normal(size=3000)
    data = _data(X, y, K=4, tau2=TINY_TAU2, min_leaf=1)
    thetas, us = [], []
    for s in range(1500):
        p = _smc.Particle.root(data, 8)
        _, c, sn, u, lz = pk.posterior_cut(data.win, data.cfg, p.a, 0, make_state(np.random.SeedSequence(s)),
                                           data.scratch(8))
        thetas.append(np.arctan2(sn, c) % np.pi)
        proj = c * X[:, 0] + sn * X[:, 1]
        us.append((u - proj.min()) / np.ptp(proj))

    def cdf(t):
        t = np.asarray(t)
        first = (np.sin(t) + r * (1 - np.cos(t))) / (2 + 2 * r)
        second = 0.5 + (1 - np.sin(t) - r * np.cos(t)) / (2 + 2 * r)
        return np.where(t <= np.pi / 2, first, second)

    assert stats.kstest(thetas, cdf).pvalue > 1e-3
    assert stats.kstest(us, "uniform").pvalue > 1e-3
    # power: θ uniform on (0, π) is rejected by the same test at this sample size
    assert stats.kstest(np.random.default_rng(9).uniform(0, np.pi, 1500), cdf).pvalue < 1e-3


def test_posterior_proposal_finds_the_step():
    """A step in x0 at 0.37: the root cut drawn by the posterior lands at the step (the prior would not)."""
    rng = np.random.default_rng(6)
    X = rng.uniform(size=(2000, 3))
    y = np.where(X[:, 0] < 0.37, 0.0, 1.0) + 0.05 * rng.normal(size=2000)
    data = _data(X, y, K=8, tau2=1.0, sigma2=0.05 ** 2)
    hits = 0
    for s in range(50):
        p = _smc.Particle.root(data, 8)
        pair, c, sn, u, lz = pk.posterior_cut(data.win, data.cfg, p.a, 0, make_state(np.random.SeedSequence(s)),
                                              data.scratch(8))
        left = (c * X[:, data.pairs[pair, 0]] + sn * X[:, data.pairs[pair, 1]]) < u
        purity = max(np.mean(left == (X[:, 0] < 0.37)), np.mean(left != (X[:, 0] < 0.37)))
        hits += purity > 0.95
        assert lz > 100  # a real split of 2000 points is overwhelmingly likely under the model
    assert hits >= 40


@pytest.mark.parametrize("budget", [0.5, 1.0])
def test_per_node_prior_cuts_keep_the_leaf_count_identity(dense_square, budget):
    """The per-node form with prior cuts (the particles ``prior_share`` hands to ranked trees) is the BSP
    prior: E[#leaves] = 1 + 4B + πB² on the unit square, whatever the likelihood."""
    y = np.sin(6 * dense_square[:, 0])
    data = _data(dense_square, y, K=2, tau2=1.0, sigma2=0.01, min_leaf=1)
    counts = []
    for s in range(300):
        p = _smc.Particle.root(data, 16)
        p.grow(data, budget, make_state(np.random.SeedSequence(s)), prior_cuts=True)
        counts.append(p.n_leaves)
    counts = np.array(counts)
    expected = 1 + 4 * budget + np.pi * budget**2
    se = counts.std(ddof=1) / np.sqrt(counts.size)
    assert abs(counts.mean() - expected) < 4 * se + 0.02 * expected, (counts.mean(), expected, se)


def test_window_hulls_are_the_roots_own():
    """The batch's window hulls (one per pair, shared by all the trees' roots) are the hulls a root computes from
    its own points, vertex for vertex; a tree grown with them is the tree grown without, and the roots do read
    them (hulls of other points change the tree)."""
    rng = np.random.default_rng(8)
    N = 900
    X = rng.uniform(size=(N, 4))
    X[:, 3] = np.round(X[:, 3])  # a binary feature: ties on the hull's faces
    y = np.sin(4 * X[:, 0]) + X[:, 1] * X[:, 3] + 0.1 * rng.normal(size=N)
    plain = _data(X, y, K=3, max_leaves=12)
    pool_x, pool_y, off = _smc.window_hulls(plain.X, plain.pairs)
    sc = plain.scratch(16)
    gk.gather_node(plain.X, np.arange(N), 0, N, sc)
    for p, (d1, d2) in enumerate(plain.pairs):
        h = gk.gathered_hull(N, d1, d2, sc)
        assert off[p + 1] - off[p] == h
        np.testing.assert_array_equal(pool_x[off[p]:off[p + 1]], sc.hx[:h])
        np.testing.assert_array_equal(pool_y[off[p]:off[p + 1]], sc.hy[:h])

    # points on a circle put every point on the hull: more vertices than the first pool holds
    t = rng.uniform(0, 2 * np.pi, size=300)
    C = np.stack([np.cos(t), np.sin(t), np.cos(2 * t)], axis=1)
    cx, cy, coff = _smc.window_hulls(C, np.array([(0, 1), (0, 2), (1, 2)], np.int64))
    assert coff[1] - coff[0] == 300 and cx.shape[0] == coff[3]
    sc_c = _data(C, t, K=1).scratch(16)
    gk.gather_node(C, np.arange(300), 0, 300, sc_c)
    for p, (d1, d2) in enumerate([(0, 1), (0, 2), (1, 2)]):
        h = gk.gathered_hull(300, d1, d2, sc_c)
        np.testing.assert_array_equal(cx[coff[p]:coff[p + 1]], sc_c.hx[:h])
        np.testing.assert_array_equal(cy[coff[p]:coff[p + 1]], sc_c.hy[:h])

    def grown(hulls):
        data = _data(X, y, K=3, max_leaves=12)
        if hulls is not None:
            data = _smc.TreeData(X=data.X, Y=data.Y, pairs=data.pairs, m0=data.m0, tau2=data.tau2,
                                 sigma2=data.sigma2, min_leaf=2, max_leaves=12, use_rank=False, base=data.base,
                                 amapw=data.win.amapw, trank=data.win.trank, n_candidates=3, hulls=hulls)
        p = _smc.Particle.root(data, 32)
        p.grow(data, 50.0, _rng.make_state(np.random.SeedSequence(4)), quota=12)
        return p

    base, shared = grown(None), grown((pool_x, pool_y, off))
    assert base.n_leaves > 4 and shared.n_nodes == base.n_nodes
    nn = base.n_nodes
    internal = base.a.left[:nn] >= 0
    for name in ("left", "right", "pair", "tsplit", "pe", "zhat"):
        np.testing.assert_array_equal(getattr(shared.a, name)[:nn], getattr(base.a, name)[:nn], err_msg=name)
    for name in ("cc", "ss", "uu"):  # a leaf's cut fields are not set
        np.testing.assert_array_equal(getattr(shared.a, name)[:nn][internal], getattr(base.a, name)[:nn][internal])
    np.testing.assert_array_equal(shared.a.perm, base.a.perm)
    # the power check: the hulls of a quarter of the points are not the root's, and the tree sees it
    other = _smc.window_hulls(np.ascontiguousarray(X[: N // 4]), plain.pairs)
    wrong = grown(other)
    assert not np.array_equal(wrong.a.pe[0], base.a.pe[0])


def test_a_reordered_root_reads_the_window_hulls():
    """A reference particle's root holds the whole window in another order (and may keep its own cut's pair):
    the hull of a point set does not depend on the order of its points, so it reads the batch's window hulls
    too, and its candidates, rate and weight are those it would compute from its own points; hulls of other
    points change them (it does read them)."""
    rng = np.random.default_rng(11)
    N = 700
    X = rng.uniform(size=(N, 4))
    X[:, 2] = np.round(X[:, 2] * 2) / 2  # a three-valued feature: ties on the hulls' faces
    y = np.cos(3 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.1 * rng.normal(size=N)
    plain = _data(X, y, K=3)

    def with_hulls(hulls):
        return _smc.TreeData(X=plain.X, Y=plain.Y, pairs=plain.pairs, m0=plain.m0, tau2=plain.tau2,
                             sigma2=plain.sigma2, min_leaf=2, max_leaves=10_000, use_rank=False, base=plain.base,
                             amapw=plain.win.amapw, trank=plain.win.trank, n_candidates=3, hulls=hulls)

    perm = rng.permutation(N).astype(np.int64)
    S = plain.Y[perm].sum(axis=0)
    g = float(gk.leaf_logm(N, S, (plain.Y ** 2).sum(axis=0), plain.tau2, plain.sigma2))

    def choose(data, fixed_p):
        pe = np.zeros(data.pairs.shape[0])
        out = pk.choose_direction(data.win, data.cfg, perm, 0, N, S, g, pe, True, fixed_p, 0.6, 0.8,
                                  make_state(np.random.SeedSequence(5)), data.scratch(8))
        return out, pe

    shared = with_hulls(_smc.window_hulls(plain.X, plain.pairs))
    for fixed_p in (-1, 2):  # a fresh candidate set, and a reference's with its own cut in pair 2
        (own, pe_own), (read, pe_read) = choose(plain, fixed_p), choose(shared, fixed_p)
        assert own == read
        np.testing.assert_array_equal(pe_read, pe_own)
    wrong = with_hulls(_smc.window_hulls(np.ascontiguousarray(X[: N // 3]), plain.pairs))
    assert choose(wrong, 2)[1].sum() < pe_own.sum()
