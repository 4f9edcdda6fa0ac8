"""PolynomialAutoRegressive: its features are the documented monomials, degree 1 is the linear
AutoRegressive, and EM recovers a known polynomial system (the conjugate M-step is unchanged)."""

import numpy as np
import pytest

import hybrid_ppl as hp

D, U = 2, 1


def _monomials(x, u):
    """Degree <= 2 monomials of v = [x1, x2, u] written out: v, then v_i v_j (i <= j), then 1."""
    v = np.concatenate([x, u], -1)
    quad = [v[..., i] * v[..., j] for i in range(3) for j in range(i, 3)]
    return np.concatenate([v, np.stack(quad, -1), np.ones(v.shape[:-1] + (1,))], -1)


def test_features_are_the_monomials_and_degree_one_is_linear():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(4, 1, D)), rng.normal(size=(4, U))
    poly = hp.PolynomialAutoRegressive(degree=2)
    np.testing.assert_allclose(poly.features(x, u), _monomials(x[:, 0], u), rtol=1e-14)
    assert poly.num_features(D, U) == 10
    lin, one = hp.AutoRegressive(), hp.PolynomialAutoRegressive(degree=1)
    np.testing.assert_array_equal(one.features(x, u), lin.features(x, u))
    with pytest.raises(ValueError, match="degree"):
        hp.PolynomialAutoRegressive(degree=0)


def test_em_recovers_a_polynomial_system():
    """x' = W [v, v_i v_j, 1] + noise with a bilinear coupling (x1 u, x1 x2): the fitted weights
    match the truth, and the linear model cannot explain the data as well."""
    rng = np.random.default_rng(1)
    W = np.zeros((D, 10))
    W[:, :2] = [[0.9, 0.2], [-0.2, 0.9]]  # A
    W[:, 2] = [0.1, 0.3]  # B
    W[0, 4] = 0.5  # x1 x2
    W[1, 5] = -0.4  # x1 u
    W[:, 9] = [0.05, -0.05]  # c
    N, T, noise = 8, 200, 0.02
    x = np.zeros((N, T, D))
    u = rng.uniform(-1, 1, (N, T, U))
    x[:, 0] = rng.normal(0, 0.3, (N, D))
    for t in range(1, T):
        x[:, t] = _monomials(x[:, t - 1], u[:, t - 1]) @ W.T + noise * rng.normal(size=(N, D))
    spec = hp.ARHMM(1, D, U, dynamics=hp.PolynomialAutoRegressive(degree=2))
    fit = spec.fit(x, u, num_iters=5, progress=False)
    got = np.asarray(fit.params["dyn_weights"][0])
    np.testing.assert_allclose(got, W, atol=0.02)
    m = fit.dynamics_matrices()
    assert m["A"].shape == (1, 1, D, D) and m["B"].shape == (1, D, U) and m["N"].shape == (1, D, 6)
    np.testing.assert_array_equal(m["N"][0], got[:, 3:9])
    lin = hp.ARHMM(1, D, U).fit(x, u, num_iters=5, progress=False)
    assert fit.log_likelihood(x, u).sum() > lin.log_likelihood(x, u).sum() + 100
