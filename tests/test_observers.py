"""Extended state observers (MODEL.md 2.2, eq. 15-18): the matrices Ao, Bo, their
Lyapunov solutions, the implemented error dynamics, and convergence on known signals."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax import observers as ob


@pytest.mark.parametrize("n", [1, 2])
def test_observer_matrices_are_hurwitz(n):
    Ao, Bo = ob.observer_matrices(n)
    assert Ao.shape == (3 * n, 3 * n) and Bo.shape == (2 * n, 2 * n)
    for A, order in ((Ao, 3), (Bo, 2)):
        ev = np.linalg.eigvals(A)
        assert ev.real.max() < 0
        # the bandwidth parametrisation puts every pole at -1 (scaled by wo): (s + 1)^order per joint
        np.testing.assert_allclose(ev, -1.0, atol=1e-4)  # a defective eigenvalue: error ~ eps^(1/order)
        np.testing.assert_allclose(np.poly(A), np.poly(np.full(order * n, -1.0)), atol=1e-12)


@pytest.mark.parametrize("n", [1, 2])
def test_lyapunov_solutions_positive_definite(n):
    for A in ob.observer_matrices(n):
        P = ob.lyapunov(A)
        I = np.eye(A.shape[0])
        assert np.abs(A.T @ P + P @ A + I).max() <= 1e-10  # eq. 18: A^T P + P A = -I
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0


def test_lyapunov_solver_on_a_known_case():
    # A = -a I: P = I / (2a); a 2x2 with a closed form
    P = ob.lyapunov(-3.0 * np.eye(2))
    np.testing.assert_allclose(P, np.eye(2) / 6.0, rtol=1e-14)
    A = np.array([[0.0, 1.0], [-2.0, -3.0]])
    P = ob.lyapunov(A)
    np.testing.assert_allclose(A.T @ P + P @ A, -np.eye(2), atol=1e-13)
    np.testing.assert_allclose(P, [[1.25, 0.25], [0.25, 0.25]], rtol=1e-13)


WO1 = jnp.array([350.0, 420.0])
WO2 = jnp.array([500.0, 610.0])


def _obs_from_errors(eps, z):
    """Observer state whose scaled errors are eps = (e1, e2/wo1, e3/wo1^2, eps1, eps2/wo2)."""
    n = 2
    e1, e2s, e3s, f1, f2s = (eps[i * n:(i + 1) * n] for i in range(5))
    return ob.ObserverState(zhat1=z["q"] - e1, zhat2=z["qd"] - WO1 * e2s, zhate2=z["ze2"] - WO1 ** 2 * e3s,
                            zhat3=z["zeta3"] - f1, zhate3=z["ze3"] - WO2 * f2s)


def test_implemented_error_dynamics_are_wo_times_Ao_and_Bo():
    """Linearise observer_derivative: the scaled error obeys eps' = diag(wo) Ao eps (and wo2 Bo)."""
    z = {"q": jnp.array([1.0, 0.4]), "qd": jnp.array([0.3, -0.2]), "ze2": jnp.array([5.0, -7.0]),
         "zeta3": jnp.array([900.0, 30.0]), "ze3": jnp.array([1e4, -3e3])}
    zbar3, F2, F3, Fdc, ru_u = jnp.array([2.0, 1.0]), jnp.array([0.5, -0.1]), jnp.array([40., 3.]), \
        jnp.array([-5., 1.]), jnp.array([1e3, 2e2])

    def scaled_error_rate(eps):
        obs = _obs_from_errors(eps, z)
        d, _, _ = ob.observer_derivative(obs, WO1, WO2, z["q"], z["zeta3"], zbar3, F2, F3, Fdc, ru_u)
        # the true states: z1' = z2, z2' = zbar3 + F2 + ze2, ze2' = 0; zeta3' = Ru u + F3 + Fdc + ze3
        true = (z["qd"], zbar3 + F2 + z["ze2"], 0.0, ru_u + F3 + Fdc + z["ze3"], 0.0)
        dz = (true[0] - d.zhat1, (true[1] - d.zhat2) / WO1, (true[2] - d.zhate2) / WO1 ** 2,
              true[3] - d.zhat3, (true[4] - d.zhate3) / WO2)
        return jnp.concatenate(dz)

    Ao, Bo = ob.observer_matrices(2)
    L = np.asarray(jax.jacfwd(scaled_error_rate)(jnp.zeros(10)))
    expect_o = np.diag(np.tile(np.asarray(WO1), 3)) @ Ao
    expect_b = np.diag(np.tile(np.asarray(WO2), 2)) @ Bo
    np.testing.assert_allclose(L[:6, :6], expect_o, rtol=1e-13, atol=1e-9)
    np.testing.assert_allclose(L[6:, 6:], expect_b, rtol=1e-13, atol=1e-9)
    np.testing.assert_array_equal(L[:6, 6:], 0.0)
    np.testing.assert_array_equal(L[6:, :6], 0.0)
    # and the error dynamics have no offset: a perfect estimate stays perfect
    np.testing.assert_allclose(np.asarray(scaled_error_rate(jnp.zeros(10))), 0.0, atol=1e-9)


def test_innovations_and_init():
    q, z3 = jnp.array([1.0, 0.2]), jnp.array([800.0, 40.0])
    o = ob.init_observer(q, z3)
    np.testing.assert_array_equal(np.asarray(o.zhat1), q)
    np.testing.assert_array_equal(np.asarray(o.zhat3), z3)
    for leaf in (o.zhat2, o.zhate2, o.zhate3):
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)
    _, e_o1, eps_o1 = ob.observer_derivative(o, WO1, WO2, q + 0.01, z3 - 5.0, 0 * q, 0 * q, 0 * q, 0 * q, 0 * q)
    np.testing.assert_allclose(np.asarray(e_o1), 0.01, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(eps_o1), -5.0, rtol=1e-12)


# --------------------------------------------------------------------------
# convergence on known signals (RK4 in the test)
# --------------------------------------------------------------------------

def _signals(t):
    """True q, qdot, qddot, zbar3, F2 of two joints, and zeta3 with its derivative."""
    q = jnp.stack([jnp.sin(t), 0.3 * jnp.sin(2 * t) + 0.1])
    qd = jnp.stack([jnp.cos(t), 0.6 * jnp.cos(2 * t)])
    qdd = jnp.stack([-jnp.sin(t), -1.2 * jnp.sin(2 * t)])
    zbar3 = jnp.stack([0.5 * jnp.cos(3 * t), -0.2 + 0 * t])
    F2 = jnp.array([0.2, -0.4])
    zeta3 = jnp.stack([100 * jnp.sin(5 * t) + 500, 20 * jnp.cos(t)])
    dzeta3 = jnp.stack([500 * jnp.cos(5 * t), -20 * jnp.sin(t)])
    ru_u = jnp.stack([300 * jnp.cos(t), 50 + 0 * t])
    F3, Fdc = jnp.array([40.0, -3.0]), jnp.array([-10.0, 2.0])
    return q, qd, qdd, zbar3, F2, zeta3, dzeta3, ru_u, F3, Fdc


def _lumped(t):
    """ze2 = qddot - zbar3 - F2 and ze3 = zeta3' - Ru u - F3 - Fdc: what zhate2, zhate3 estimate."""
    q, qd, qdd, zbar3, F2, zeta3, dzeta3, ru_u, F3, Fdc = _signals(t)
    return qdd - zbar3 - F2, dzeta3 - ru_u - F3 - Fdc


@pytest.fixture(scope="module")
def eso_run():
    wo1, wo2 = jnp.array([350.0, 350.0]), jnp.array([500.0, 500.0])
    dt, n_steps = 1e-4, 6000

    def f(o, t):
        q, _, _, zbar3, F2, zeta3, _, ru_u, F3, Fdc = _signals(t)
        return ob.observer_derivative(o, wo1, wo2, q, zeta3, zbar3, F2, F3, Fdc, ru_u)[0]

    def axpy(a, x, y):
        return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)

    def rk4(o, k):
        t = k * dt
        k1 = f(o, t)
        k2 = f(axpy(dt / 2, k1, o), t + dt / 2)
        k3 = f(axpy(dt / 2, k2, o), t + dt / 2)
        k4 = f(axpy(dt, k3, o), t + dt)
        o = jax.tree_util.tree_map(lambda x, a, b, c, d: x + dt / 6 * (a + 2 * b + 2 * c + d), o, k1, k2, k3, k4)
        return o, o

    q0, *_, zeta30, _, _, _, _ = _signals(jnp.asarray(0.0))
    o0 = ob.init_observer(q0, zeta30)
    ks = jnp.arange(n_steps, dtype=jnp.float64)
    _, traj = jax.jit(lambda o: jax.lax.scan(rk4, o, ks))(o0)
    t = (ks + 1) * dt
    return t, traj, wo1, wo2


def test_eso_tracks_position_and_rate(eso_run):
    t, traj, wo1, _ = eso_run
    late = t >= 0.1  # 35 / wo1: the triple pole's transient is gone
    q, qd = jax.vmap(lambda s: _signals(s)[:2])(t)
    assert float(jnp.max(jnp.abs(traj.zhat1 - q)[late])) < 1e-7
    err2 = jnp.abs(traj.zhat2 - qd)[late]
    assert float(jnp.max(err2)) < 1e-4  # 3 h'/wo1^2 with |h'| <= 3.5: 9e-5
    # it did start wrong (zhat2(0) = 0 while qdot(0) = (1, 0.6)) and converged
    assert float(jnp.abs(traj.zhat2[0, 0] - qd[0, 0])) > 0.5


def _quasi_steady_error(A, derivs):
    """Steady error of e' = A e + b h(t), b = last unit vector, for slowly varying h:
    e = -sum_k A^-(k+1) b h^(k) (expand e = sum_k c_k h^(k) and match powers)."""
    b = np.zeros(A.shape[0])
    b[-1] = 1.0
    Ainv = np.linalg.inv(A)
    c, e = -Ainv @ b, 0.0
    for h_k in derivs:
        e = e + c[:, None] * h_k[None, :]
        c = Ainv @ c
    return e


def test_eso_extended_states_match_the_quasi_steady_error(eso_run):
    """The 3rd-order ESO's steady errors are -A^-1 b h - A^-2 b h' - ... with h = ze2'
    (to first order (h/wo^3, 3h/wo^2, 3h/wo)); the 2nd-order one likewise with h = ze3'.
    The simulated estimates must agree with that expansion far beyond the raw error."""
    t, traj, wo1, wo2 = eso_run
    late = np.asarray(t >= 0.15)
    ze = jax.vmap(_lumped)(t)
    d1 = jax.vmap(jax.jacfwd(_lumped))(t)
    d2 = jax.vmap(jax.jacfwd(jax.jacfwd(_lumped)))(t)
    d3 = jax.vmap(jax.jacfwd(jax.jacfwd(jax.jacfwd(_lumped))))(t)
    for j in range(2):
        w1, w2 = float(wo1[j]), float(wo2[j])
        A3 = np.array([[-3 * w1, 1, 0], [-3 * w1 ** 2, 0, 1], [-w1 ** 3, 0, 0]])
        A2 = np.array([[-2 * w2, 1], [-w2 ** 2, 0]])
        ze2, ze3 = np.asarray(ze[0][:, j]), np.asarray(ze[1][:, j])
        h2 = [np.asarray(d[0][:, j]) for d in (d1, d2, d3)]
        h3 = [np.asarray(d[1][:, j]) for d in (d1, d2, d3)]
        # first-order term alone: e3 = 3 h / wo1 (the textbook ESO lag)
        np.testing.assert_allclose(_quasi_steady_error(A3, h2[:1])[2], 3 * h2[0] / w1, rtol=1e-12)
        e2 = _quasi_steady_error(A3, h2)
        e3 = _quasi_steady_error(A2, h3)
        est2 = np.asarray(traj.zhate2[:, j])
        est3 = np.asarray(traj.zhate3[:, j])
        raw2, raw3 = np.abs(est2 - ze2)[late].max(), np.abs(est3 - ze3)[late].max()
        assert raw2 > 5e-3 and raw3 > 5e-2  # the lag is visible ...
        # ... and explained: residuals below 1e-4 of the raw error (measured 1e-5 .. 1e-7)
        assert np.abs(est2 - (ze2 - e2[2]))[late].max() < 1e-4 * raw2
        assert np.abs(est3 - (ze3 - e3[1]))[late].max() < 1e-4 * raw3
        # zhat2 and zhat3 lag by the first rows' terms
        qd = np.asarray(jax.vmap(lambda s: _signals(s)[1])(t))[:, j]
        zeta3 = np.asarray(jax.vmap(lambda s: _signals(s)[5])(t))[:, j]
        assert np.abs(np.asarray(traj.zhat2[:, j]) - (qd - e2[1]))[late].max() < 1e-8
        assert np.abs(np.asarray(traj.zhat3[:, j]) - (zeta3 - e3[0]))[late].max() < 1e-6
