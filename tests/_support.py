"""Plain helpers (no fixtures) shared by several test modules: one definition, imported where used."""
import numpy as np
from scipy import stats

#: small, fast forest settings for behaviour tests
SMALL = dict(max_leaves=12, n_particles=4, n_stages=3, window=600)


def toy(n, seed=0, d=3):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, d))
    V = 2.0 + X[:, 0] - X[:, 1] ** 2
    A = 0.3 * np.sign(X[:, 0] + 0.5 * X[:, 1])
    Q = np.stack([V + A, V - A], axis=1)
    return X, Q


def _closed_form_logm(y, tau2, sigma2):
    """log N(y; 0, σ² I + τ² 11ᵀ): the leaf's marginal likelihood with μ integrated out."""
    n = y.shape[0]
    cov = sigma2 * np.eye(n) + tau2 * np.ones((n, n))
    return stats.multivariate_normal(np.zeros(n), cov).logpdf(y)
