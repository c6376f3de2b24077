"""Second-order command filters (MODEL.md 2.4, eq. 21).

a_c' = a_dc + 2 wc (a - a_c), a_dc' = wc^2 (a - a_c) gives
    A_c(s) / A(s) = (2 wc s + wc^2) / (s + wc)^2,   A_dc(s) / A(s) = s wc^2 / (s + wc)^2.
For a unit step a(t) = 1 from rest (partial fractions, poles at -wc twice):
    a_c(t)  = 1 - e^{-wc t} (1 - wc t)       (overshoots to 1 + e^-2 at t = 2 / wc)
    a_dc(t) = wc^2 t e^{-wc t}               (peak wc / e at t = 1 / wc, then -> 0)
For a ramp a(t) = r t the error transfer s^2 / (s + wc)^2 makes a_c - a -> 0 and a_dc -> r.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax import command_filter as cf


def _simulate(a_of_t, wc, dt, n_steps, f0):
    def rk4(f, k):
        t = k * dt
        d = lambda f, t: cf.filter_derivative(f, a_of_t(t), wc)  # noqa: E731
        k1 = d(f, t)
        k2 = d(jax.tree_util.tree_map(lambda x, y: x + dt / 2 * y, f, k1), t + dt / 2)
        k3 = d(jax.tree_util.tree_map(lambda x, y: x + dt / 2 * y, f, k2), t + dt / 2)
        k4 = d(jax.tree_util.tree_map(lambda x, y: x + dt * y, f, k3), t + dt)
        f = jax.tree_util.tree_map(lambda x, a, b, c, e: x + dt / 6 * (a + 2 * b + 2 * c + e), f, k1, k2, k3, k4)
        return f, f

    ks = jnp.arange(n_steps, dtype=jnp.float64)
    _, traj = jax.jit(lambda f: jax.lax.scan(rk4, f, ks))(f0)
    return (ks + 1) * dt, traj


WC = jnp.array([3000.0, 3200.0])  # Table 2: wc1, wc2


@pytest.fixture(scope="module")
def step_response():
    f0 = cf.FilterState(a_c=jnp.zeros(2), a_dc=jnp.zeros(2))
    return _simulate(lambda t: jnp.ones(2), WC, 1e-5, 1000, f0)  # 10 ms, dt = wc dt ~ 0.03


def test_step_response_matches_the_transfer_function(step_response):
    t, traj = step_response
    t = np.asarray(t)[:, None]
    wc = np.asarray(WC)[None, :]
    ac = 1.0 - np.exp(-wc * t) * (1.0 - wc * t)
    adc = wc ** 2 * t * np.exp(-wc * t)
    # RK4 global error at wc dt = 0.03: measured 1.7e-8; allow 5e-8
    np.testing.assert_allclose(np.asarray(traj.a_c), ac, atol=5e-8)
    np.testing.assert_allclose(np.asarray(traj.a_dc), adc, atol=5e-8 * float(WC.max()))


def test_step_response_settles(step_response):
    t, traj = step_response
    t, ac, adc = np.asarray(t), np.asarray(traj.a_c), np.asarray(traj.a_dc)
    wc = np.asarray(WC)
    # critically damped with a zero: one overshoot of e^-2 at t = 2/wc, then monotone settling
    peak = ac.max(axis=0)
    np.testing.assert_allclose(peak, 1 + math.exp(-2), rtol=1e-4)
    np.testing.assert_allclose(t[ac.argmax(axis=0)], 2 / wc, rtol=2e-2)
    after = t >= 10 / wc.min()
    assert np.abs(ac[after] - 1).max() < 5e-4  # e^-10 (10 - 1) = 4.1e-4
    # the derivative state rises to wc/e, then decays to 0 (the step's rate is 0)
    np.testing.assert_allclose(adc.max(axis=0), wc / math.e, rtol=1e-4)
    assert np.abs(adc[-1]).max() < 1e-3 * (wc / math.e).min()
    # integral of a_dc = the total change of a_c's target (1)
    np.testing.assert_allclose(np.trapezoid(adc, t, axis=0) + 0.5 * t[0] * adc[0], 1.0, rtol=1e-3)


def test_ramp_is_tracked_without_lag_and_rate_is_recovered():
    r = jnp.array([2.0, -0.7])
    f0 = cf.init_filter(jnp.zeros(2))
    t, traj = _simulate(lambda t: r * t, WC, 1e-5, 1000, f0)
    late = np.asarray(t) >= 5e-3
    np.testing.assert_allclose(np.asarray(traj.a_dc)[late], np.broadcast_to(np.asarray(r), (late.sum(), 2)),
                               rtol=2e-5)
    lag = np.asarray(traj.a_c) - np.asarray(r)[None] * np.asarray(t)[:, None]
    assert np.abs(lag[late]).max() < 1e-6  # type-2 loop: zero ramp error


def test_init_and_rate():
    a = jnp.array([0.3, -2.0])
    f = cf.init_filter(a)
    np.testing.assert_array_equal(np.asarray(f.a_c), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(f.a_dc), 0.0)
    f = cf.FilterState(a_c=jnp.array([1.0, 2.0]), a_dc=jnp.array([0.5, -0.5]))
    a = jnp.array([1.1, 1.0])
    # the law's adot_c is the filter state (sec. 2.4 [decision]) ...
    np.testing.assert_array_equal(np.asarray(cf.filtered_rate(f, a, WC, exact=False)), [0.5, -0.5])
    # ... the rejected alternative is a_c' itself
    np.testing.assert_allclose(np.asarray(cf.filtered_rate(f, a, WC, exact=True)),
                               [0.5 + 2 * 3000 * 0.1, -0.5 - 2 * 3200 * 1.0], rtol=1e-12)
    d = cf.filter_derivative(f, a, WC)
    np.testing.assert_allclose(np.asarray(d.a_c), np.asarray(cf.filtered_rate(f, a, WC, exact=True)), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(d.a_dc), [3000 ** 2 * 0.1, -3200 ** 2 * 1.0], rtol=1e-12)
