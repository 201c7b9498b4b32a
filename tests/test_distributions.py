"""Tanh-Gaussian: log-prob against numeric change of variables, normalisation, sampling."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gtrl_jax import distributions as D

MEAN = np.array([[0.3, -1.2], [2.5, 0.0], [-0.7, 0.9]], np.float32)
LOG_STD = np.array([[-0.5, 0.2], [-1.0, 0.5], [0.3, -2.0]], np.float32)


def numeric_log_density(a, mean, log_std, h=1e-6):
    """Independent float64 check: log p_a(a) = log N(g(a)) + log |det J_g(a)| with g = the
    inverse of the squashing map computed by Newton's method, J_g by central differences."""
    a, mean, std = (np.asarray(x, np.float64) for x in (a, mean, np.exp(log_std)))

    def inverse(y):  # solve tanh(u) = y elementwise
        u = np.zeros_like(y)
        for _ in range(100):
            u = u - (np.tanh(u) - y) / (1.0 - np.tanh(u) ** 2)
        return u

    n = a.shape[-1]
    jac = np.zeros(a.shape[:-1] + (n, n))
    for j in range(n):
        step = np.zeros(n)
        step[j] = h
        jac[..., :, j] = (inverse(a + step) - inverse(a - step)) / (2 * h)
    u = inverse(a)
    log_n = np.sum(-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)
    return log_n + np.log(np.abs(np.linalg.det(jac)))


def test_log_prob_matches_numeric_change_of_variables():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.97, 0.97, MEAN.shape).astype(np.float32)
    got = np.asarray(D.log_prob(actions, MEAN, LOG_STD))
    np.testing.assert_allclose(got, numeric_log_density(actions, MEAN, LOG_STD), rtol=1e-4, atol=1e-4)


def test_sample_log_prob_is_density_of_returned_action():
    action, logp = D.sample(jax.random.PRNGKey(1), MEAN, LOG_STD)
    assert action.shape == MEAN.shape and logp.shape == (MEAN.shape[0],)
    # Samples far from +-1 so the float32 atanh round trip is well conditioned.
    ok = np.all(np.abs(np.asarray(action)) < 0.99, axis=-1)
    assert ok.sum() >= 2
    want = numeric_log_density(np.asarray(action)[ok], MEAN[ok], LOG_STD[ok])
    np.testing.assert_allclose(np.asarray(logp)[ok], want, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("mean,log_std", [(0.0, 0.0), (1.5, -0.7), (-3.0, -1.5), (0.5, 0.5)])
def test_density_integrates_to_one(mean, log_std):
    # 1-D trapezoid over (-1, 1), graded towards the ends where the density concentrates.
    # (Wide pre-tanh Gaussians put mass beyond float32 atanh(1 - 6e-8) ~ 8.7: not testable.)
    t = np.linspace(-1, 1, 400_001)[1:-1]
    a = np.sin(t * math.pi / 2)                     # dense near +-1
    da = np.cos(t * math.pi / 2) * math.pi / 2
    p = np.exp(np.asarray(D.log_prob(a[:, None].astype(np.float32),
                                     np.float32(mean), np.float32(log_std)), np.float64))
    integral = np.trapezoid(p * da, t)
    assert abs(integral - 1.0) < 2e-3


def test_samples_follow_the_density():
    """Deterministic Monte Carlo: histogram of 200k samples vs the density integrated per bin."""
    mean, log_std = jnp.full((200_000, 1), 0.8), jnp.full((200_000, 1), -0.2)
    action, _ = D.sample(jax.random.PRNGKey(7), mean, log_std)
    edges = np.linspace(-1, 1, 41)
    counts, _ = np.histogram(np.asarray(action[:, 0]), edges)
    fine = np.linspace(-1, 1, 40 * 200 + 1)[1:-1]
    dens = np.exp(np.asarray(D.log_prob(fine[:, None].astype(np.float32), 0.8, -0.2), np.float64))
    in_bin = [(fine >= lo) & (fine <= hi) for lo, hi in zip(edges[:-1], edges[1:])]
    expected = np.array([np.trapezoid(dens[m], fine[m]) for m in in_bin]) * 200_000
    sigma = np.sqrt(expected + 1.0)
    assert np.all(np.abs(counts - expected) < 5 * sigma + 0.01 * expected)


def test_actions_stay_in_bounds_and_log_probs_finite():
    mean = jnp.array([[50.0, -50.0], [0.0, 0.0], [8.0, -8.0]])
    log_std = jnp.array([[2.0, 2.0], [2.0, -20.0], [-20.0, -20.0]])
    for seed in range(5):
        action, logp = D.sample(jax.random.PRNGKey(seed), mean, log_std)
        assert np.all(np.abs(np.asarray(action)) <= 1.0)
        assert np.all(np.isfinite(np.asarray(logp)))
    np.testing.assert_array_equal(D.deterministic_action(mean), jnp.tanh(mean))


def test_tanh_jacobian_term_is_exact_for_large_inputs():
    u = np.array([-30.0, -8.0, -1.0, 0.0, 0.5, 8.0, 30.0])
    want = math.log(4.0) - 2 * np.abs(u) - 2 * np.log1p(np.exp(-2 * np.abs(u)))  # float64
    np.testing.assert_allclose(np.asarray(D.tanh_log_abs_det(jnp.asarray(u, jnp.float32))), want,
                               rtol=1e-6, atol=1e-6)


def test_reparameterised_gradients_are_finite():
    def loss(mean, log_std):
        a, logp = D.sample(jax.random.PRNGKey(3), mean, log_std)
        return jnp.sum(a) + jnp.sum(logp)

    g = jax.grad(loss, argnums=(0, 1))(jnp.asarray(MEAN), jnp.asarray(LOG_STD))
    assert all(np.all(np.isfinite(np.asarray(x))) and np.any(np.asarray(x) != 0) for x in g)
