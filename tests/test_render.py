"""Volume rendering (Eq. 1-2): closed forms, weight bounds, masking, extreme-value finiteness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.render import composite, sample_deltas

CLOSED_FORM_RTOL = 1e-4  # float32 sums of S terms vs the analytic slab integral


def slab(sigma: float, a: float, b: float, n: int):
    """n samples at the left ends of n equal intervals tiling [a, b] (last delta = spacing)."""
    t = a + (b - a) * np.arange(n) / n
    return (jnp.full((1, n), sigma, jnp.float32), jnp.asarray(t[None], jnp.float32),
            jnp.ones((1, n), bool))


@pytest.mark.parametrize("sigma", [0.3, 2.0, 25.0])
def test_single_slab_closed_form(sigma):
    """Constant density over [a, b]: acc = 1 - exp(-sigma (b - a)); the discrete depth sum
    sum_k T_k alpha_k t_k has the closed form of a geometric series."""
    a, b, n = 1.5, 2.5, 64
    s, t, v = slab(sigma, a, b, n)
    rgb = jnp.broadcast_to(jnp.array([0.2, 0.5, 0.9]), (1, n, 3))
    out_rgb, depth, w, acc = composite(s, rgb, t, v)
    acc_true = 1 - np.exp(-sigma * (b - a))
    np.testing.assert_allclose(float(acc[0]), acc_true, rtol=CLOSED_FORM_RTOL)
    np.testing.assert_allclose(np.asarray(out_rgb[0]), acc_true * np.array([0.2, 0.5, 0.9]),
                               rtol=CLOSED_FORM_RTOL)
    # discrete: w_k = q^k (1 - q), q = exp(-sigma d), t_k = a + k d
    d = (b - a) / n
    q = np.exp(-sigma * d)
    k = np.arange(n)
    depth_discrete = np.sum(q**k * (1 - q) * (a + k * d))
    np.testing.assert_allclose(float(depth[0]), depth_discrete, rtol=CLOSED_FORM_RTOL)
    # continuous limit: int_a^b sigma e^{-sigma (t - a)} t dt, within one interval d
    depth_cont = a * acc_true + (1 - np.exp(-sigma * (b - a)) * (1 + sigma * (b - a))) / sigma
    assert abs(float(depth[0]) - depth_cont) <= d * acc_true


def test_weights_bounded_and_masked():
    rng = np.random.default_rng(0)
    r, s = 256, 24
    t = np.sort(rng.uniform(0.1, 5.0, (r, s)), 1).astype(np.float32)
    valid = rng.uniform(size=(r, s)) < 0.6
    valid[:8] = False  # rays that meet no point
    sigma = rng.exponential(5.0, (r, s)).astype(np.float32)
    rgb = rng.uniform(size=(r, s, 3)).astype(np.float32)
    out = composite(jnp.asarray(sigma), jnp.asarray(rgb), jnp.asarray(t), jnp.asarray(valid))
    c, depth, w, acc = (np.asarray(x) for x in out)
    assert np.all(w >= 0) and np.all(acc <= 1 + 1e-6)
    np.testing.assert_allclose(acc, w.sum(1), rtol=1e-5)
    assert np.all(w[~valid] == 0)
    np.testing.assert_array_equal(c[:8], 0.0)
    np.testing.assert_array_equal(depth[:8], 0.0)
    np.testing.assert_array_equal(acc[:8], 0.0)
    # garbage in invalid samples changes nothing
    sigma_bad = np.where(valid, sigma, np.nan)
    rgb_bad = np.where(valid[..., None], rgb, np.inf)
    t_bad = np.where(valid, t, -1e30)
    out_bad = composite(jnp.asarray(sigma_bad), jnp.asarray(rgb_bad), jnp.asarray(t_bad),
                        jnp.asarray(valid))
    for x, y in zip(out, out_bad):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # compacted (valid first) equals interleaved: only the valid samples' order matters
    order = np.argsort(~valid, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order if a.ndim == 2 else order[..., None], 1)
    out_c = composite(jnp.asarray(take(sigma)), jnp.asarray(take(rgb)), jnp.asarray(take(t)),
                      jnp.asarray(take(valid)))
    np.testing.assert_allclose(np.asarray(out_c[1]), depth, rtol=1e-5)


def test_deltas_policy():
    t = jnp.array([[1.0, 1.1, 1.2, 2.0, 0.0], [3.0, 0, 0, 0, 0], [1.0, 0, 1.5, 0, 2.5]])
    v = jnp.array([[1, 1, 1, 1, 0], [1, 0, 0, 0, 0], [1, 0, 1, 0, 1]], bool)
    d = np.asarray(sample_deltas(t, v))
    np.testing.assert_allclose(d[0], [0.1, 0.1, 0.8, 0.8, 0.0], atol=1e-6)  # last: previous
    np.testing.assert_allclose(d[2], [0.5, 0, 1.0, 0, 1.0], atol=1e-6)  # next valid sample
    np.testing.assert_allclose(d[1, 0], 0.9, atol=1e-6)  # single sample: batch mean of lasts
    d = np.asarray(sample_deltas(t, v, last_delta=0.05, max_delta=0.2))
    np.testing.assert_allclose(d[0], [0.1, 0.1, 0.2, 0.05, 0.0], atol=1e-6)
    np.testing.assert_allclose(d[1, 0], 0.05)


@pytest.mark.parametrize("sigma", [0.0, 1e-6, 1.0, 1e4, 1e10])
@pytest.mark.parametrize("t_scale", [1e-4, 1.0, 1e4])
def test_outputs_and_gradients_finite_at_extremes(sigma, t_scale):
    rng = np.random.default_rng(1)
    t = jnp.asarray(np.sort(rng.uniform(1, 2, (4, 16)), 1) * t_scale, jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(4, 16)) < 0.7).at[0].set(False)
    s = jnp.full((4, 16), sigma, jnp.float32)
    rgb = jnp.full((4, 16, 3), 0.5, jnp.float32)

    def loss(s, rgb, t):
        c, d, w, a = composite(s, rgb, t, valid)
        return jnp.sum(c) + jnp.sum(d) / t_scale + jnp.sum(w) + jnp.sum(a)

    out = composite(s, rgb, t, valid)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in out)
    grads = jax.grad(loss, argnums=(0, 1, 2))(s, rgb, t)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    if sigma >= 1e4 and t_scale >= 1.0:  # opaque: the first valid sample takes all weight
        np.testing.assert_allclose(np.asarray(out[3][1:]), 1.0, rtol=1e-6)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    t = jnp.asarray(np.sort(rng.uniform(1, 2, (3, 8)), 1), jnp.float32)
    valid = jnp.ones((3, 8), bool).at[1, 5:].set(False)
    rgb = jnp.asarray(rng.uniform(size=(3, 8, 3)), jnp.float32)
    s0 = jnp.asarray(rng.uniform(0.5, 3, (3, 8)), jnp.float32)
    f = lambda s: jnp.sum(composite(s, rgb, t, valid)[0]) + jnp.sum(composite(s, rgb, t, valid)[1])
    g = np.asarray(jax.grad(f)(s0))
    eps = 1e-2
    for idx in [(0, 0), (0, 7), (1, 2), (2, 4)]:
        fd = (f(s0.at[idx].add(eps)) - f(s0.at[idx].add(-eps))) / (2 * eps)
        np.testing.assert_allclose(g[idx], float(fd), rtol=1e-2, atol=1e-4)
    assert np.all(g[1, 5:] == 0)
