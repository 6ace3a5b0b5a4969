"""Geometry kernels against plain NumPy / SciPy oracles, and the exact samplers in law."""
import numpy as np
import pytest
from scipy import stats
from scipy.spatial import ConvexHull

from qbsp_rl.model import process
from qbsp_rl.model._kernels import geometry as geo
from qbsp_rl.model._kernels import hull as hk
from qbsp_rl.model._kernels.rng import make_state


def _random_points(seed, n):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 2)) * rng.uniform(0.1, 3.0, size=2)


@pytest.mark.parametrize("seed,n", [(0, 3), (1, 10), (2, 17), (3, 200), (4, 3000)])
def test_hull_matches_scipy(seed, n):
    pts = _random_points(seed, n)
    hull = process.convex_hull(pts)
    ref = ConvexHull(pts)
    assert len(hull) == len(ref.vertices)
    assert {tuple(v) for v in hull} == {tuple(pts[i]) for i in ref.vertices}
    # counter-clockwise: positive signed area
    x, y = hull[:, 0], hull[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    assert process.perimeter(hull) == pytest.approx(ref.area, rel=1e-12)  # 2-D "area" is the perimeter


@pytest.mark.parametrize("seed", range(3))
def test_hull_with_many_filter_survivors(seed):
    """More than 64 points outside the compass polygon go to quickhull: a dense circle (every point a vertex),
    an outlier that takes four compass extremes (the polygon collapses to a sliver), and a binary feature
    against a heavy-tailed one. The hull is SciPy's, and the variant given each axis's first extreme
    (:func:`convex_hull_axes`, the forest's gathered nodes) returns it bit for bit."""
    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0.0, 2.0 * np.pi, size=400))
    circle = np.concatenate([np.c_[np.cos(a), np.sin(a)], 0.9 * rng.uniform(-0.7, 0.7, size=(2000, 2))])
    outlier = np.concatenate([rng.normal(size=(3000, 2)) * [1.0, 0.2], [[0.0, 40.0]]])
    tails = np.c_[rng.standard_t(1.5, size=3000), rng.integers(0, 2, size=3000).astype(float)]
    for pts in (circle, outlier, tails):
        pts = pts[rng.permutation(len(pts))]
        ref = ConvexHull(pts)
        hull = process.convex_hull(pts)
        assert {tuple(v) for v in hull} == {tuple(pts[i]) for i in ref.vertices}
        assert process.perimeter(hull) == pytest.approx(ref.area, rel=1e-12)
        n = len(pts)
        px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
        ox, oy, work = np.empty(n + 1), np.empty(n + 1), np.empty(n, np.int64)
        h = hk.convex_hull_axes(px, py, n, int(np.argmax(px)), int(np.argmin(px)), int(np.argmax(py)),
                                 int(np.argmin(py)), ox, oy, work)
        assert np.array_equal(np.c_[ox[:h], oy[:h]], hull)


def test_hull_degenerate_cases():
    assert process.convex_hull(np.array([[1.0, 2.0]] * 5)).shape == (1, 2)
    seg = process.convex_hull(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.5, 0.5], [2.0, 2.0]]))
    assert {tuple(v) for v in seg} == {(0.0, 0.0), (2.0, 2.0)}
    assert process.perimeter(seg) == pytest.approx(2 * np.hypot(2, 2))
    assert process.perimeter(process.convex_hull(np.array([[3.0, 3.0]]))) == 0.0
    # collinear points on the boundary of a square are dropped
    sq = np.array([[0, 0], [0.5, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], dtype=float)
    assert len(process.convex_hull(sq)) == 4


def _lex_ends(pts):
    o = np.lexsort((pts[:, 1], pts[:, 0]))
    return {tuple(pts[o[0]]), tuple(pts[o[-1]])}


@pytest.mark.parametrize("seed", range(4))
def test_hull_of_degenerate_projections_with_many_points(seed):
    """Projections the forest meets on real states (n > 16 takes the pre-filter path): a feature constant in
    the leaf (points on a line), binary features (a few corners repeated), a thin set whose eight
    compass extremes are only two points, and points on the boundary of the filter polygon."""
    rng = np.random.default_rng(seed)
    n = 500
    x = rng.normal(size=n)
    for pts in (np.c_[x, np.zeros(n)], np.c_[np.full(n, 2.0), x], np.c_[x, x]):
        hull = process.convex_hull(pts)
        assert {tuple(v) for v in hull} == _lex_ends(pts)
        assert process.perimeter(hull) == pytest.approx(2 * np.hypot(*np.ptp(pts, axis=0)), rel=1e-12)
    corners = rng.integers(0, 2, size=(n, 2)).astype(float)
    assert {tuple(v) for v in process.convex_hull(corners)} == {(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)}
    legs = np.c_[x, rng.integers(0, 2, size=n).astype(float)]  # continuous against binary: two lines
    ref = ConvexHull(legs)
    assert {tuple(v) for v in process.convex_hull(legs)} == {tuple(legs[i]) for i in ref.vertices}
    # a thin sliver: two extreme points carry all eight compass directions, the rest sit just above the chord
    t = np.sort(rng.uniform(0.0, 1.0, size=n))
    thin = np.c_[10.0 * t, 0.01 * t + 1e-3 * np.sin(np.pi * t)]
    thin[0], thin[-1] = (0.0, 0.0), (10.0, 0.01)
    ref = ConvexHull(thin)
    hull = process.convex_hull(thin)
    assert {tuple(v) for v in hull} == {tuple(thin[i]) for i in ref.vertices}
    assert process.perimeter(hull) == pytest.approx(ref.area, rel=1e-12)
    # points on the edges of the filter polygon (a square's sides) are not vertices
    side = rng.uniform(0.0, 1.0, size=n)
    sq = np.concatenate([np.c_[side, np.zeros(n)], np.c_[np.ones(n), side], np.c_[side, np.ones(n)],
                         np.c_[np.zeros(n), side], [[0, 0], [1, 0], [1, 1], [0, 1]], rng.uniform(0.1, 0.9, (n, 2))])
    assert {tuple(v) for v in process.convex_hull(sq)} == {(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)}


def test_width_matches_bruteforce_and_cauchy():
    pts = _random_points(5, 40)
    hull = process.convex_hull(pts)
    for theta in np.linspace(0.01, np.pi, 13):
        e = np.array([np.cos(theta), np.sin(theta)])
        proj = pts @ e
        assert process.width(hull, theta) == pytest.approx(proj.max() - proj.min(), rel=1e-12)
    # Cauchy-Crofton: the integral of l(θ) over (0, π] is the perimeter
    grid = np.linspace(0.0, np.pi, 20001)
    widths = np.array([process.width(hull, t) for t in grid])
    assert np.trapezoid(widths, grid) == pytest.approx(process.perimeter(hull), rel=1e-6)


def test_theta_sampler_goodness_of_fit():
    hull = process.convex_hull(_random_points(6, 30))
    draws = process.sample_theta(hull, 123, size=60000)
    assert draws.min() > 0.0 and draws.max() <= np.pi
    edges = np.linspace(0.0, np.pi, 41)
    counts, _ = np.histogram(draws, edges)
    fine = np.linspace(0.0, np.pi, 40 * 200 + 1)
    dens = np.array([process.width(hull, t) for t in fine])
    mass = np.array([np.trapezoid(dens[i * 200:(i + 1) * 200 + 1], fine[i * 200:(i + 1) * 200 + 1])
                     for i in range(40)])
    expected = mass / mass.sum() * draws.size
    assert stats.chisquare(counts, expected).pvalue > 1e-3
    # and a uniform θ would be rejected by the same test (the test has power)
    uniform = np.full(40, draws.size / 40)
    assert stats.chisquare(counts, uniform).pvalue < 1e-6


def test_cut_offset_uniform_on_projection():
    hull = process.convex_hull(_random_points(7, 25))
    rng = np.random.default_rng(0)
    rel = []
    for _ in range(3000):
        theta, u = process.sample_cut(hull, rng)
        proj = hull @ np.array([np.cos(theta), np.sin(theta)])
        assert proj.min() < u <= proj.max()
        rel.append((u - proj.min()) / (proj.max() - proj.min()))
    assert stats.kstest(rel, "uniform").pvalue > 1e-3


def test_sample_cut_rejects_bad_input():
    with pytest.raises(ValueError, match="positive perimeter"):
        process.sample_cut(np.array([[1.0, 1.0]]), 0)
    with pytest.raises(ValueError, match=r"\(h, 2\)"):
        process.sample_cut(np.zeros((3, 3)), 0)
    with pytest.raises(TypeError, match="Generator or an int seed"):
        process.sample_cut(np.eye(2), "seed")


@pytest.mark.parametrize("h_points", [1, 2, 30])
def test_exterior_cut_weights_equal_perimeter_increase(h_points):
    pts = _random_points(8, h_points) if h_points > 2 else np.array([[0.0, 0.0], [1.0, 0.3]])[:h_points]
    hull = process.convex_hull(pts)
    vx, vy, h = np.ascontiguousarray(hull[:, 0]), np.ascontiguousarray(hull[:, 1]), len(hull)
    x, y = 4.0, -2.5
    grown = process.convex_hull(np.vstack([hull, [[x, y]]]))
    dpe = process.perimeter(grown) - (process.perimeter(hull) if h > 1 else 0.0)
    cap = 2 * h + 2
    n = geo.exterior_pieces(vx, vy, h, x, y, np.empty(cap, np.int64), np.empty(cap), np.empty(cap), w := np.empty(cap))
    assert w[:n].sum() == pytest.approx(dpe, rel=1e-9)
    # every sampled line separates the new point from the old hull
    st = make_state(np.random.SeedSequence(3))
    for _ in range(500):
        theta, c, s, u, total = geo.sample_exterior_cut(vx, vy, h, x, y, st)
        assert 0 < theta <= np.pi
        side_pt = c * x + s * y < u
        side_hull = c * vx + s * vy < u
        assert np.all(side_hull != side_pt)


def _inside_exact(vx, vy, x, y):
    """Closed convex CCW polygon membership in exact rational arithmetic (the oracle for point_in_hull)."""
    from fractions import Fraction as F
    h = len(vx)
    X, Y = F(x), F(y)
    for i in range(h):
        j = (i + 1) % h
        ax, ay, bx, by = F(vx[i]), F(vy[i]), F(vx[j]), F(vy[j])
        if (bx - ax) * (Y - ay) - (by - ay) * (X - ax) < 0:
            return False
    return True


def test_point_in_hull_reads_its_slot_and_agrees_with_exact_arithmetic():
    """Online expansion's test (:func:`point_in_hull` on a stored tree's slot arrays, read in place): each
    (node, pair) slot answers for its own polygon, and the answers are those of exact arithmetic away from
    the boundary; vertices and points on an axis-parallel face (a binary feature) count as inside."""
    from qbsp_rl.model._kernels.extend import HULL_MAX
    rng = np.random.default_rng(5)
    C, P = 3, 4
    hx = np.full((C, P, HULL_MAX), np.nan)  # slots past hlen hold NaN, as unwritten memory would hold garbage
    hy = np.full((C, P, HULL_MAX), np.nan)
    hlen = np.zeros((C, P), np.int64)
    polys = {}
    for k in range(C):
        for p in range(P):
            pts = _random_points(10 * k + p, 60) + rng.normal(size=2)
            if (k, p) == (2, 3):  # half the points on y = 1, as a binary feature puts them: a flat face
                pts[:, 1] += 1.0 - np.median(pts[:, 1])
                pts[:, 1] = np.minimum(pts[:, 1], 1.0)
            hull = process.convex_hull(pts)
            h = len(hull)
            assert h <= HULL_MAX
            hx[k, p, :h], hy[k, p, :h], hlen[k, p] = hull[:, 0], hull[:, 1], h
            polys[k, p] = hull
    n_in = n_out = 0
    for (k, p), hull in polys.items():
        h = int(hlen[k, p])
        lo, hi = hull.min(axis=0) - 1.0, hull.max(axis=0) + 1.0
        for x, y in rng.uniform(lo, hi, size=(300, 2)):
            want = _inside_exact(hull[:, 0], hull[:, 1], x, y)
            assert geo.point_in_hull(hx, hy, k, p, h, x, y) == want, (k, p, x, y)
            n_in += want
            n_out += not want
        for x, y in hull:  # every vertex is in the closed polygon
            assert geo.point_in_hull(hx, hy, k, p, h, x, y)
    assert n_in > 300 and n_out > 300  # both answers are exercised
    # the flat face: points between its ends are on the boundary, just above it outside
    face = polys[2, 3][polys[2, 3][:, 1] == 1.0, 0]
    assert len(face) == 2
    for x in np.linspace(face.min(), face.max(), 7):
        assert geo.point_in_hull(hx, hy, 2, 3, int(hlen[2, 3]), x, 1.0)
        assert not geo.point_in_hull(hx, hy, 2, 3, int(hlen[2, 3]), x, 1.0 + 1e-9)
    # another slot's polygon does not answer for this one: a point inside (0, 0) only
    inside00 = polys[0, 0].mean(axis=0)
    others = [(k, p) for (k, p) in polys if (k, p) != (0, 0)
              and not _inside_exact(polys[k, p][:, 0], polys[k, p][:, 1], *inside00)]
    assert others
    assert geo.point_in_hull(hx, hy, 0, 0, int(hlen[0, 0]), *inside00)
    for k, p in others:
        assert not geo.point_in_hull(hx, hy, k, p, int(hlen[k, p]), *inside00)
    # degenerate slots: a point and a segment
    hx[1, 1, :2], hy[1, 1, :2] = (0.0, 2.0), (0.0, 2.0)
    assert geo.point_in_hull(hx, hy, 1, 1, 1, 0.0, 0.0) and not geo.point_in_hull(hx, hy, 1, 1, 1, 0.0, 1e-12)
    assert geo.point_in_hull(hx, hy, 1, 1, 2, 1.0, 1.0) and not geo.point_in_hull(hx, hy, 1, 1, 2, 1.0, 1.1)
    assert not geo.point_in_hull(hx, hy, 1, 1, 2, 3.0, 3.0)
    assert not geo.point_in_hull(hx, hy, 1, 1, 0, 0.0, 0.0)
