"""The plant (MODEL.md sec. 1): rigid-body properties of the arm models, the
actuator geometry, the pressure dynamics against an independent NumPy
transcription of the spec, the equilibrium of the initial state, and the
reference command (sec. 1.7)."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import plant as pl
from hydrojax.scenario import command

CFG2 = hj.default_config()
CFG1 = hj.default_config("one_link")
P2 = CFG2.params("C1").plant
P1 = CFG1.params("C1").plant
ARMS = [(pl.TwoLinkArm(), P2), (pl.OneLinkArm(), P1)]
IDS = ["two_link", "one_link"]


def _workspace(n, num=25):
    """Grid over q1 in [0.3, 1.8], q2 in [-1, 1.5] (the first n coordinates)."""
    q1 = np.linspace(0.3, 1.8, num)
    if n == 1:
        return q1[:, None]
    q2 = np.linspace(-1.0, 1.5, num)
    return np.stack(np.meshgrid(q1, q2, indexing="ij"), -1).reshape(-1, 2)


# --------------------------------------------------------------------------
# Property 1: J(q) symmetric positive definite
# --------------------------------------------------------------------------

@pytest.mark.parametrize("arm,p", ARMS, ids=IDS)
def test_property1_inertia_symmetric_positive_definite(arm, p):
    qs = jnp.asarray(_workspace(arm.n))
    Js = np.asarray(jax.vmap(lambda q: arm.inertia(p, q))(qs))
    assert Js.shape == (qs.shape[0], arm.n, arm.n)
    np.testing.assert_array_equal(Js, np.swapaxes(Js, 1, 2))
    eig = np.linalg.eigvalsh(Js)
    assert eig.min() > 0.5  # kg m^2: bounded away from singular (min ~ 0.9 at q2 = 0)
    assert eig.max() < 20.0  # and bounded above (Property 1's j_M)


def test_inertia_hand_values():
    # h = Jm2 S1 Sc2 + JL S1 S2 = 1.985; J22 = JI2 + Jm2 Sc2^2 + JL S2^2 = 1.9975
    # J11 = JI1 + Jm1 Sc1^2 + (Jm2 + JL) S1^2 + J22 + 2 h c2 = 9.8055 + 3.97 c2
    for q2, c2 in ((0.0, 1.0), (math.pi / 2, 0.0), (math.pi, -1.0)):
        J = np.asarray(pl.TwoLinkArm().inertia(P2, jnp.array([0.7, q2])))
        np.testing.assert_allclose(J, [[9.8055 + 3.97 * c2, 1.9975 + 1.985 * c2],
                                       [1.9975 + 1.985 * c2, 1.9975]], rtol=1e-13, atol=1e-14)
    J = np.asarray(pl.OneLinkArm().inertia(P1, jnp.array([0.7])))
    np.testing.assert_allclose(J, [[2.25 + 5.2 * 0.04 + 15.2 * 0.25]], rtol=1e-14)


# --------------------------------------------------------------------------
# Property 2: J' - 2 Vc skew-symmetric (J' by jax.jvp along qdot)
# --------------------------------------------------------------------------

@pytest.mark.parametrize("arm,p", ARMS, ids=IDS)
def test_property2_skew_symmetry(arm, p):
    rng = np.random.default_rng(7)
    biggest = 0.0
    for _ in range(50):
        q = jnp.asarray(rng.uniform([0.3, -1.0][:arm.n], [1.8, 1.5][:arm.n]))
        qdot = jnp.asarray(rng.normal(scale=2.0, size=arm.n))
        _, Jdot = jax.jvp(lambda q: arm.inertia(p, q), (q,), (qdot,))
        N = np.asarray(Jdot - 2.0 * arm.coriolis(p, q, qdot))
        np.testing.assert_allclose(N + N.T, 0.0, atol=1e-13)
        # x^T N x = 0 for any x: the power-balance form of Property 2
        x = rng.normal(size=arm.n)
        assert abs(x @ N @ x) < 1e-12
        biggest = max(biggest, np.abs(N).max())
    if arm.n == 2:
        assert biggest > 0.1  # the property is not satisfied trivially (N = 0)


@pytest.mark.parametrize("arm,p", ARMS, ids=IDS)
def test_coriolis_is_lagrangian(arm, p):
    """Vc qdot = J' qdot - (1/2) d/dq (qdot^T J qdot): the Coriolis term derives
    from the kinetic energy (stronger than Property 2, which a wrong Vc + a skew term would pass)."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = jnp.asarray(rng.uniform([0.3, -1.0][:arm.n], [1.8, 1.5][:arm.n]))
        qdot = jnp.asarray(rng.normal(scale=2.0, size=arm.n))
        _, Jdot = jax.jvp(lambda q: arm.inertia(p, q), (q,), (qdot,))
        dT = jax.grad(lambda q: 0.5 * qdot @ arm.inertia(p, q) @ qdot)(q)
        expect = Jdot @ qdot - dT
        got = arm.coriolis(p, q, qdot) @ qdot
        np.testing.assert_allclose(np.asarray(got), np.asarray(expect), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("arm,p", ARMS, ids=IDS)
def test_gravity_is_gradient_of_potential(arm, p):
    def U(q):
        u = (p.Jm1 * p.Sc1 + ((p.Jm2 + p.JL) if arm.n == 2 else p.JL) * p.S1) * p.g * jnp.sin(q[0])
        if arm.n == 2:
            u = u + (p.Jm2 * p.Sc2 + p.JL * p.S2) * p.g * jnp.sin(q[0] + q[1])
        return u

    for q in _workspace(arm.n, 6):
        q = jnp.asarray(q)
        np.testing.assert_allclose(np.asarray(arm.gravity(p, q)), np.asarray(jax.grad(U)(q)), rtol=1e-13,
                                   atol=1e-12)


# --------------------------------------------------------------------------
# actuator geometry
# --------------------------------------------------------------------------

@pytest.mark.parametrize("arm,p", ARMS, ids=IDS)
def test_moment_arm_is_derivative_of_displacement(arm, p):
    for q in _workspace(arm.n, 7):
        q = jnp.asarray(q)
        _, H = arm.geometry(p, q)
        dy = jax.jacfwd(lambda q: arm.geometry(p, q)[0])(q)
        np.testing.assert_allclose(np.asarray(dy), np.diag(np.asarray(H)), rtol=1e-12, atol=1e-15)


def test_cylinder_geometry_over_the_command():
    arm = pl.TwoLinkArm()
    q1 = np.linspace(0.63, 1.47, 50)
    for a in q1:
        yL, H = arm.geometry(P2, jnp.array([a, 0.3]))
        l1 = math.sqrt(0.08 - 0.08 * math.cos(a + 0.6))
        assert float(yL[0]) == pytest.approx(l1 - 0.2, rel=1e-13)
        assert float(H[0]) == pytest.approx(0.04 * math.sin(a + 0.6) / l1, rel=1e-13)
        # with L11 = L12 = 0.2 m the triangle gives H1 = 0.2 cos((q1 + theta0) / 2) exactly
        assert float(H[0]) == pytest.approx(0.2 * math.cos((a + 0.6) / 2), rel=1e-13)
        # MODEL.md 1.2 says "between 0.10 m and 0.16 m"; exactly it is 0.102 .. 0.1634 m
        assert 0.10 <= float(H[0]) <= 0.1634
        assert float(yL[1]) == 0.3 and float(H[1]) == 1.0
        Va, Vb = pl.chamber_volumes(P2, yL)
        assert bool(jnp.all(Va > 0)) and bool(jnp.all(Vb > 0))


# --------------------------------------------------------------------------
# pressure and rigid-body dynamics against an independent transcription
# --------------------------------------------------------------------------

def _rt(x, d):
    return x / (x * x + d * d) ** 0.25


def _numpy_two_link_derivative(c, x, u, t):
    """MODEL.md 1.1-1.6 for the 2-DOF arm, written out in NumPy from the spec tables."""
    p, s = c.plant, c.scenario
    q, qd, Pa, Pb = x
    g, Jm1, Jm2, JL, JI1, JI2 = (float(p[k]) for k in ("g", "Jm1", "Jm2", "JL", "JI1", "JI2"))
    S1, S2, Sc1, Sc2 = (float(p[k]) for k in ("S1", "S2", "Sc1", "Sc2"))
    L10, L11, L12, th0 = (float(p[k]) for k in ("L10", "L11", "L12", "theta0"))
    Ps, Pr, beta, kw = (float(p[k]) for k in ("Ps", "Pr", "beta", "kw"))
    Aa, Ab, Ctl, kq, Va0, Vb0, Bv, Fc = (np.asarray(p[k]) for k in ("Aa", "Ab", "Ctl", "kq", "Va0", "Vb0", "Bv", "Fc"))
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    h = Jm2 * S1 * Sc2 + JL * S1 * S2
    J22 = JI2 + Jm2 * Sc2 ** 2 + JL * S2 ** 2
    J12 = J22 + h * c2
    J11 = JI1 + Jm1 * Sc1 ** 2 + (Jm2 + JL) * S1 ** 2 + J22 + 2 * h * c2
    J = np.array([[J11, J12], [J12, J22]])
    Vc = h * s2 * np.array([[-qd[1], -(qd[0] + qd[1])], [qd[0], 0.0]])
    G2 = (Jm2 * Sc2 + JL * S2) * g * math.cos(q[0] + q[1])
    G = np.array([(Jm1 * Sc1 + (Jm2 + JL) * S1) * g * math.cos(q[0]) + G2, G2])
    l1 = math.sqrt(L11 ** 2 + L12 ** 2 - 2 * L11 * L12 * math.cos(q[0] + th0))
    yL = np.array([l1 - L10, q[1]])
    H = np.array([L11 * L12 * math.sin(q[0] + th0) / l1, 1.0])
    Va, Vb = Va0 + Aa * yL, Vb0 - Ab * yL
    w = 0.5 * (1 + np.tanh(kw * u))
    Qa = kq * u * (w * _rt(Ps - Pa, 1e4) + (1 - w) * _rt(Pa - Pr, 1e4))
    Qb = kq * u * (w * _rt(Pb - Pr, 1e4) + (1 - w) * _rt(Ps - Pb, 1e4))
    Pab = Pa - Pb
    e1, e2 = np.asarray(s["Qe1_coef"]), np.asarray(s["Qe2_coef"])
    Qe1 = e1[0] * q * qd + e1[1] * Pab ** 2 - e1[2] * _rt(Pab, 100.0)
    Qe2 = e2[0] * q * qd + e2[1] * Pab ** 2 + e2[2] * _rt(Pab, 100.0)
    Qd = np.asarray(s["Qd_amp"]) * math.sin(float(s["Qd_freq"]) * t + float(s["Qd_phase"]))
    dPa = beta / Va * (Qa - Aa * H * qd - Ctl * Pab + Qe1 + Qd[0])
    dPb = beta / Vb * (-Qb + Ab * H * qd + Ctl * Pab + Qe2 + Qd[1])
    f = np.asarray(s["Fe_coef"])
    Fe = np.array([f[0] * q[0] * qd[0] + f[1] * qd[0] * c2 + f[2] * qd[1] * c2,
                   f[3] * q[1] * qd[1] + f[4] * q[1] + f[5] * qd[1]])
    fd = np.asarray(s["fd_amp"]) * np.sin(np.asarray(s["fd_freq"]) * t + np.asarray(s["fd_phase"]))
    Ff = Bv * qd + Fc * np.tanh(qd / 0.01)
    Tc = H * (Aa * Pa - Ab * Pb)
    qdd = np.linalg.solve(J, Tc - Vc @ qd - G - Ff - Fe - fd)
    return qd, qdd, dPa, dPb


# The paper's values share numbers (L10 = L11 = L12, both joints' Ctl and fd_freq, Pr = 0,
# zero phases, Qd at 1 rad/s, where sin(w t + phase) = sin(w (t + phase))), which would hide a
# swapped length, joint or term: a variant where they differ.
CFG2_DISTINCT = CFG2.with_values({
    "plant": {"Pr": 3e5, "Ps": 6.5e6, "kw": 20.0, "L11": 0.23, "L12": 0.18, "Ctl": [2.8e-12, 3.7e-12]},
    "scenario": {"fd_freq": [1.0, 1.3], "fd_phase": [0.4, 1.1], "Qd_phase": 0.7, "Qd_freq": 1.7}})


@pytest.mark.parametrize("cfg", [CFG2, CFG2_DISTINCT], ids=["paper", "distinct"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_plant_derivative_matches_spec_transcription(seed, cfg):
    rng = np.random.default_rng(seed)
    q = rng.uniform([0.7, -0.2], [1.4, 0.9])
    qd = rng.normal(scale=0.5, size=2)
    Pa, Pb = rng.uniform(0.3e6, 4.7e6, size=2), rng.uniform(0.3e6, 4.7e6, size=2)
    u = rng.uniform(-10, 10, size=2)
    t = rng.uniform(0, 20)
    p = cfg.params("C1")
    x = pl.PlantState(q=jnp.asarray(q), qdot=jnp.asarray(qd), Pa=jnp.asarray(Pa), Pb=jnp.asarray(Pb))
    dx, info = pl.plant_derivative(pl.TwoLinkArm(), p.plant, p.scenario, x, jnp.asarray(u), jnp.asarray(t))
    e_qd, e_qdd, e_dPa, e_dPb = _numpy_two_link_derivative(cfg, (q, qd, Pa, Pb), u, t)
    np.testing.assert_array_equal(np.asarray(dx.q), e_qd)
    np.testing.assert_allclose(np.asarray(dx.qdot), e_qdd, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(np.asarray(dx.Pa), e_dPa, rtol=1e-11, atol=1e-3)
    np.testing.assert_allclose(np.asarray(dx.Pb), e_dPb, rtol=1e-11, atol=1e-3)


def test_initial_state_balances_gravity():
    """At q(0), qdot = 0, closed valve, with no disturbance and no unmodelled terms
    the arm is at rest (sec. 1.7) and the pressures only leak across the piston."""
    for cfg, arm in ((CFG2, pl.TwoLinkArm()), (CFG1, pl.OneLinkArm())):
        quiet = cfg.with_values({"scenario": {"Fe_coef": [0.0] * 6, "Qe1_coef": [0.0] * 3, "Qe2_coef": [0.0] * 3,
                                              "fd_amp": 0.0, "Qd_amp": [0.0, 0.0]}})
        p = quiet.params("C1")
        x0 = pl.init_plant(arm, p.plant, p.scenario)
        np.testing.assert_array_equal(np.asarray(x0.Pb), 0.4 * 5e6)
        yL, H = arm.geometry(p.plant, x0.q)
        np.testing.assert_allclose(np.asarray(H * (p.plant.Aa * x0.Pa - p.plant.Ab * x0.Pb)),
                                   np.asarray(arm.gravity(p.plant, x0.q)), rtol=1e-14)
        dx, _ = pl.plant_derivative(arm, p.plant, p.scenario, x0, jnp.zeros(arm.n), jnp.asarray(0.0))
        np.testing.assert_allclose(np.asarray(dx.qdot), 0.0, atol=1e-12)
        Va, Vb = pl.chamber_volumes(p.plant, yL)
        leak = p.plant.Ctl * (x0.Pa - x0.Pb)
        np.testing.assert_allclose(np.asarray(dx.Pa), np.asarray(-p.plant.beta / Va * leak), rtol=1e-13)
        np.testing.assert_allclose(np.asarray(dx.Pb), np.asarray(p.plant.beta / Vb * leak), rtol=1e-13)
    # Pb(0) is 0.4 of the plant's own supply pressure (the paper's 5 MPa hides a constant)
    for cfg, arm in ((CFG2, pl.TwoLinkArm()), (CFG1, pl.OneLinkArm())):
        p = cfg.with_values({"plant": {"Ps": 6.5e6}}).params("C1")
        x0 = pl.init_plant(arm, p.plant, p.scenario)
        np.testing.assert_array_equal(np.asarray(x0.Pb), 0.4 * 6.5e6)
        H = arm.geometry(p.plant, x0.q)[1]
        np.testing.assert_allclose(np.asarray(H * (p.plant.Aa * x0.Pa - p.plant.Ab * x0.Pb)),
                                   np.asarray(arm.gravity(p.plant, x0.q)), rtol=1e-14)
    # the paper's link-1 chamber A: Pa(0) = (G1/H1 + Ab Pb)/Aa, about 1.51 MPa
    x0 = pl.init_plant(pl.TwoLinkArm(), P2, CFG2.params("C1").scenario)
    assert float(x0.Pa[0]) == pytest.approx(1.5148e6, rel=1e-4)


@pytest.mark.parametrize("cfg,arm", [(CFG2, pl.TwoLinkArm()), (CFG1, pl.OneLinkArm())], ids=IDS)
def test_plant_derivative_of_a_float32_arm_is_float32(cfg, arm):
    """Every term of the vector field keeps the arm's dtype (a float64 constant, say a Coriolis
    matrix of zeros, would promote a float32 run, refused under strict promotion), and its
    values are float64's to float32 rounding."""
    out = {}
    for dt in ("float32", "float64"):
        p = cfg.params("C1", dtype=dt)
        x = dataclasses.replace(pl.init_plant(arm, p.plant, p.scenario), qdot=jnp.full(arm.n, 0.3, dt))
        out[dt] = pl.plant_derivative(arm, p.plant, p.scenario, x, jnp.full(arm.n, 2.0, dt), jnp.asarray(0.01, dt))
    leaves32 = jax.tree_util.tree_leaves(out["float32"])
    assert all(leaf.dtype == jnp.float32 for leaf in leaves32)
    for a, b in zip(leaves32, jax.tree_util.tree_leaves(out["float64"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-4 * np.abs(np.asarray(b)).max())


def test_opening_the_valve_moves_pressures_the_right_way():
    p = CFG2.params("C1")
    x = pl.init_plant(pl.TwoLinkArm(), p.plant, p.scenario)
    d0, _ = pl.plant_derivative(pl.TwoLinkArm(), p.plant, p.scenario, x, jnp.zeros(2), jnp.asarray(0.0))
    dp, _ = pl.plant_derivative(pl.TwoLinkArm(), p.plant, p.scenario, x, jnp.full(2, 2.0), jnp.asarray(0.0))
    dm, _ = pl.plant_derivative(pl.TwoLinkArm(), p.plant, p.scenario, x, jnp.full(2, -2.0), jnp.asarray(0.0))
    assert bool(jnp.all(dp.Pa > d0.Pa)) and bool(jnp.all(dp.Pb < d0.Pb))
    assert bool(jnp.all(dm.Pa < d0.Pa)) and bool(jnp.all(dm.Pb > d0.Pb))


def test_one_link_unmodelled_torque_is_two_link_with_link2_at_rest():
    coef = jnp.array([0.5, 2.0, 1.5, 0.5, 2.0, 1.5])
    q, qd = jnp.array([1.1]), jnp.array([0.4])
    f1 = pl.OneLinkArm().unmodelled_torque(coef, q, qd)
    f2 = pl.TwoLinkArm().unmodelled_torque(coef, jnp.array([1.1, 0.0]), jnp.array([0.4, 0.0]))
    assert float(f1[0]) == pytest.approx(float(f2[0]), rel=1e-15)


def test_get_arm_rejects_unknown():
    needle = r"^sim\.arm = 'three_link' is not a known arm; allowed: \['one_link', 'two_link'\]$"
    with pytest.raises(ValueError, match=needle):
        pl.get_arm("three_link")


# --------------------------------------------------------------------------
# the reference command (sec. 1.7)
# --------------------------------------------------------------------------

@pytest.mark.parametrize("cfg", [CFG2, CFG1], ids=IDS)
def test_command_derivatives_equal_autodiff(cfg):
    sc = cfg.params("C1").scenario
    q = lambda t: command(sc, t).q  # noqa: E731
    for t in (0.0, 0.013, 0.5, 1.7, 7.3, 19.9):
        t = jnp.asarray(t)
        c = command(sc, t)
        np.testing.assert_allclose(np.asarray(c.qd), np.asarray(jax.jacfwd(q)(t)), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(np.asarray(c.qdd), np.asarray(jax.jacfwd(jax.jacfwd(q))(t)),
                                   rtol=1e-12, atol=1e-14)


def test_command_values():
    sc = CFG2.params("C1").scenario
    c0 = command(sc, jnp.asarray(0.0))
    np.testing.assert_array_equal(np.asarray(c0.q), [1.05, 0.5])
    # d/dt [amp (1 - e^{-rt}) f(wt)] at 0 = amp r f(0): (0.42 * 0.5 * sin 0, 0.22 * 0.5 * cos 0)
    np.testing.assert_allclose(np.asarray(c0.qd), [0.0, 0.11], rtol=1e-15, atol=0)
    t = 3.0
    ct = command(sc, jnp.asarray(t))
    fade = 1 - math.exp(-0.5 * t)
    np.testing.assert_allclose(np.asarray(ct.q), [0.42 * math.sin(1.25 * t) * fade + 1.05,
                                                  0.22 * math.cos(2.2 * t) * fade + 0.5], rtol=1e-15)
    # a one-link arm's only joint is joint 1: the sine command
    c1 = command(CFG1.params("C1").scenario, jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(c1.q), [0.42 * math.sin(1.25 * t) * fade + 1.05], rtol=1e-15)


def test_plant_state_is_a_pytree():
    # PlantState is a pytree whose leaves are the four (n,) arrays
    x = pl.init_plant(pl.TwoLinkArm(), P2, CFG2.params("C1").scenario)
    leaves = jax.tree_util.tree_leaves(x)
    assert len(leaves) == 4 and all(l.shape == (2,) for l in leaves)
    x2 = dataclasses.replace(x, q=x.q + 1.0)
    assert float(x2.q[0]) == pytest.approx(float(x.q[0]) + 1.0)
