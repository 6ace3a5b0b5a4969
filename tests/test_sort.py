"""The kernels' argsort: insertion sort, quicksort on (key, index) and radix sort give the same stable order."""
import numpy as np
import pytest

from qbsp_rl.model._kernels import sort as sk


@pytest.mark.parametrize("n", [1, 7, 48, 49, 300, 1024, 1025, 5000])
def test_argsort_into_is_numpys_stable_argsort(n):
    rng = np.random.default_rng(n)
    k1, k2, i2, hist = sk.radix_scratch(n)
    out = np.empty(n, np.int64)
    for z in (rng.normal(size=n) * 10.0 ** rng.integers(-3, 4, size=n),  # mixed magnitudes and signs
              rng.integers(-3, 4, size=n).astype(float) + 0.5,            # many ties
              np.sort(rng.normal(size=n))[::-1].copy()):                  # reversed
        sk.argsort_into(z, n, out, k1, k2, i2, hist)
        np.testing.assert_array_equal(out[:n], np.argsort(z, kind="stable"))


def test_negative_zero_sorts_before_positive_zero():
    z = np.array([0.0, -0.0, 1.0, -1.0] * 300)
    n = z.size
    k1, k2, i2, hist = sk.radix_scratch(n)
    out = np.empty(n, np.int64)
    for m in (40, 600, n):  # the three sorts
        sk.argsort_into(z, m, out, k1, k2, i2, hist)
        s = z[out[:m]]
        assert np.all(np.diff(s) >= 0)
        zeros = np.flatnonzero(s == 0.0)
        assert np.all(np.signbit(s[zeros[: len(zeros) // 2]])) and not np.any(np.signbit(s[zeros[len(zeros) // 2:]]))
