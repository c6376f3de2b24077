"""Gradient-safe numerics (hydrojax.numerics): values against closed forms and
derivatives that stay finite where the naive formulas are singular."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax import numerics as nx

D = 1e4  # [Pa] the orifice smoothing width of MODEL.md 1.4


# --------------------------------------------------------------------------
# rt: signed smooth orifice root
# --------------------------------------------------------------------------

def test_rt_closed_form_and_odd():
    x = np.array([-3e6, -1e5, -7.0, 0.0, 3.0, 2e4, 4.9e6])
    expect = x / (x * x + D * D) ** 0.25
    got = np.asarray(nx.rt(jnp.asarray(x), D))
    np.testing.assert_allclose(got, expect, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(np.asarray(nx.rt(-jnp.asarray(x), D)), -got)


@pytest.mark.parametrize("x", [1e6, -1e6, 5e6, -4e6, 1e8])
def test_rt_is_signed_sqrt_away_from_zero(x):
    # rt(x) = sign(x) sqrt|x| (1 + d^2/x^2)^(-1/4): relative deviation d^2 / (4 x^2) + O(d^4/x^4)
    got = float(nx.rt(jnp.asarray(x), D))
    ref = math.copysign(math.sqrt(abs(x)), x)
    rel = (ref - got) / ref
    assert rel == pytest.approx(D * D / (4 * x * x), rel=1e-3)
    assert abs(rel) < 3e-5


def test_rt_value_and_gradient_finite_at_zero():
    x0 = jnp.asarray(0.0)
    assert float(nx.rt(x0, D)) == 0.0
    g = float(jax.grad(lambda x: nx.rt(x, D))(x0))
    assert g == pytest.approx(1.0 / math.sqrt(D), rel=1e-14)  # 1/sqrt(d)
    h = float(jax.grad(jax.grad(lambda x: nx.rt(x, D)))(x0))
    assert math.isfinite(h) and abs(h) < 1e-12  # odd function: curvature 0 at 0
    # derivative is bounded everywhere by its value at 0 (no sqrt'(0) anywhere)
    xs = jnp.concatenate([jnp.linspace(-1e5, 1e5, 2001), jnp.array([0.0, 1e-300, -1e-300])])
    gs = jax.vmap(jax.grad(lambda x: nx.rt(x, D)))(xs)
    assert bool(jnp.all(jnp.isfinite(gs)))
    assert float(jnp.max(gs)) <= 1.0 / math.sqrt(D) * (1 + 1e-12)
    assert float(jnp.min(gs)) > 0.0  # monotone: flow always grows with the pressure drop


def test_rt_far_gradient_is_that_of_sqrt():
    x = 4e6
    g = float(jax.grad(lambda x: nx.rt(x, D))(jnp.asarray(x)))
    assert g == pytest.approx(0.5 / math.sqrt(x), rel=1e-4)


# --------------------------------------------------------------------------
# the other safe helpers
# --------------------------------------------------------------------------

def test_safe_sqrt_value_and_gradient():
    assert float(nx.safe_sqrt(jnp.asarray(4.0))) == 2.0
    assert float(nx.safe_sqrt(jnp.asarray(0.0))) == pytest.approx(1e-6)
    assert float(jax.grad(nx.safe_sqrt)(jnp.asarray(0.0))) == 0.0
    assert float(jax.grad(nx.safe_sqrt)(jnp.asarray(4.0))) == pytest.approx(0.25)


def test_clip_value_and_gradient():
    f = lambda x: nx.clip(x, -10.0, 10.0)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(f(jnp.array([-20.0, -3.0, 12.0]))), [-10.0, -3.0, 10.0])
    assert float(jax.grad(f)(jnp.asarray(3.0))) == 1.0
    assert float(jax.grad(f)(jnp.asarray(30.0))) == 0.0
    assert float(jax.grad(f)(jnp.asarray(-30.0))) == 0.0
    # exactly on a bound (a chamber the relief valve has just set to Ps): the value is the bound
    # and the derivative is split, 1/2, as the docstring says (not 1 from the inside, not 0)
    for b in (-10.0, 10.0):
        assert float(f(jnp.asarray(b))) == b
        assert float(jax.grad(f)(jnp.asarray(b))) == 0.5, b


def test_safe_div_zero_denominator_has_no_nan_gradient():
    f = lambda n, d: nx.safe_div(n, d, 1e-12)  # noqa: E731
    assert float(f(jnp.asarray(3.0), jnp.asarray(2.0))) == 1.5
    assert float(f(jnp.asarray(3.0), jnp.asarray(0.0))) == 0.0
    g = jax.grad(f, argnums=(0, 1))(jnp.asarray(3.0), jnp.asarray(0.0))
    assert all(float(x) == 0.0 for x in g)
    g = jax.grad(f, argnums=(0, 1))(jnp.asarray(3.0), jnp.asarray(2.0))
    assert (float(g[0]), float(g[1])) == (0.5, -0.75)


def test_safe_div_tests_the_magnitude_of_the_denominator():
    """``|den| > eps``, not ``den > eps``: a negative denominator beyond the band divides
    (value and gradient), one inside it on either side gives 0 with a zero gradient."""
    f = lambda n, d: nx.safe_div(n, d, 1e-12)  # noqa: E731
    assert float(f(jnp.asarray(3.0), jnp.asarray(-2.0))) == -1.5
    g = jax.grad(f, argnums=(0, 1))(jnp.asarray(3.0), jnp.asarray(-2.0))
    assert (float(g[0]), float(g[1])) == (-0.5, -0.75)
    for d in (-1e-13, 1e-13, -1e-12, 1e-12):  # the band is closed: |den| = eps gives 0 too
        assert float(f(jnp.asarray(3.0), jnp.asarray(d))) == 0.0
        assert all(float(x) == 0.0 for x in jax.grad(f, argnums=(0, 1))(jnp.asarray(3.0), jnp.asarray(d)))


def test_frobenius_project_radius_and_identity_inside():
    rng = np.random.default_rng(0)
    for shape, radius in [((11, 2), 50.0), ((5, 10), 20.0), ((7, 13), 20.0), ((14, 2), 1e5)]:
        m = rng.normal(size=shape) * 3 * radius
        out = np.asarray(nx.frobenius_project(jnp.asarray(m), radius))
        assert np.linalg.norm(out) == pytest.approx(radius, rel=1e-14)
        # a pure rescaling: same direction
        np.testing.assert_allclose(out / np.linalg.norm(out), m / np.linalg.norm(m), rtol=1e-13, atol=1e-16)
        inside = m * (0.5 * radius / np.linalg.norm(m))
        np.testing.assert_array_equal(np.asarray(nx.frobenius_project(jnp.asarray(inside), radius)), inside)


def test_frobenius_project_gradients():
    # at 0 (every network's initial W): identity map, finite gradient
    z = jnp.zeros((11, 2))
    g = jax.grad(lambda m: jnp.sum(nx.frobenius_project(m, 50.0)))(z)
    np.testing.assert_array_equal(np.asarray(g), np.ones((11, 2)))
    # outside: the Jacobian of r m / |m| is (r/|m|) (I - u u^T), u = m / |m|
    rng = np.random.default_rng(1)
    m = rng.normal(size=(3, 2)) * 10.0
    r = 2.0
    Jm = np.asarray(jax.jacfwd(lambda x: nx.frobenius_project(x, r).ravel())(jnp.asarray(m))).reshape(6, 6)
    u = m.ravel() / np.linalg.norm(m)
    np.testing.assert_allclose(Jm, r / np.linalg.norm(m) * (np.eye(6) - np.outer(u, u)), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_solve_small_matches_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, n)) + 3 * np.eye(n)
    b = rng.normal(size=n)
    B = rng.normal(size=(n, 4))
    np.testing.assert_allclose(np.asarray(nx.solve_small(jnp.asarray(a), jnp.asarray(b))),
                               np.linalg.solve(a, b), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(nx.solve_small(jnp.asarray(a), jnp.asarray(B))),
                               np.linalg.solve(a, B), rtol=1e-13)


def test_small_products_match_numpy():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, 3))
    x, y = rng.normal(size=3), rng.normal(size=5)
    np.testing.assert_allclose(np.asarray(nx.matvec(jnp.asarray(a), jnp.asarray(x))), a @ x, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(nx.vecmat(jnp.asarray(y), jnp.asarray(a))), y @ a, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(nx.colsum(jnp.asarray(a))), a.sum(0), rtol=1e-14)


# --------------------------------------------------------------------------
# jump basis psi_dc
# --------------------------------------------------------------------------

def test_jump_basis_values():
    s = jnp.array([-2.0, 0.0, 0.5, 2.0])
    psi = np.asarray(nx.jump_basis(s, 12))
    assert psi.shape == (4, 14)
    np.testing.assert_array_equal(psi[0], [1.0] + [0.0] * 13)  # s < 0: only the constant
    np.testing.assert_array_equal(psi[1], [1.0] + [0.0] * 13)  # step(0) = 0 and g(0) = 0
    for row, sv in ((2, 0.5), (3, 2.0)):
        g = 1.0 - math.exp(-sv)
        np.testing.assert_allclose(psi[row], [1.0, 1.0] + [g ** p for p in range(1, 13)], rtol=1e-14)


def test_jump_basis_gradient_finite_for_large_arguments():
    f = lambda s: jnp.sum(nx.jump_basis(s, 12))  # noqa: E731
    for s in (-1e4, -1.0, 0.0, 1e-9, 1.0, 800.0):
        g = float(jax.grad(f)(jnp.asarray(s)))
        assert math.isfinite(g), s
    # d/ds sum_p g^p at s = 1 (g = 1 - e^-1, g' = e^-1)
    g, gp = 1 - math.exp(-1.0), math.exp(-1.0)
    expect = gp * sum(p * g ** (p - 1) for p in range(1, 13))
    assert float(jax.grad(f)(jnp.asarray(1.0))) == pytest.approx(expect, rel=1e-13)
