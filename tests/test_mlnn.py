"""Neural networks of C1 (MODEL.md 2.1, 2.8): shapes, the quasi-random V(0),
forward passes, the adaptation laws as gradients, and the projection radii."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import mlnn

GAINS = hj.default_config().params("C1").gains


def test_network_shapes_for_two_joints():
    nets = mlnn.init_networks(2, 10, 13, jnp.float64)
    assert nets.W2.shape == (11, 2) and nets.V2.shape == (5, 10)
    assert nets.W3.shape == (14, 2) and nets.V3.shape == (7, 13)
    assert nets.Wdc.shape == (14, 2)
    for W in (nets.W2, nets.W3, nets.Wdc):
        np.testing.assert_array_equal(np.asarray(W), 0.0)  # W(0) = 0
    qd, qdd, pab = jnp.array([1.05, 0.5]), jnp.array([0.0, 0.11]), jnp.array([-1e6, 2.5e6])
    x2, x3 = mlnn.network_inputs(qd, qdd, pab, jnp.asarray(5e6))
    assert x2.shape == (5,) and x3.shape == (7,)
    np.testing.assert_allclose(np.asarray(x2), [1.0, 1.05, 0.5, 0.0, 0.11], rtol=1e-15)
    np.testing.assert_allclose(np.asarray(x3), [1.0, 1.05, 0.5, 0.0, 0.11, -0.2, 0.5], rtol=1e-15)
    # the pressure inputs are scaled by the nominal supply given, not by Table 1's 5 MPa
    _, x3b = mlnn.network_inputs(qd, qdd, pab, jnp.asarray(4e6))
    np.testing.assert_allclose(np.asarray(x3b)[5:], [-0.25, 0.625], rtol=1e-15)
    F2, h2, d2 = mlnn.forward(nets.W2, nets.V2, x2)
    F3, h3, d3 = mlnn.forward(nets.W3, nets.V3, x3)
    assert F2.shape == (2,) and h2.shape == (11,) and d2.shape == (10,)
    assert F3.shape == (2,) and h3.shape == (14,) and d3.shape == (13,)
    assert float(h2[0]) == 1.0 and float(h3[0]) == 1.0
    psi = mlnn.jump_features(pab)
    assert psi.shape == (14, 2) and mlnn.N_JUMP_FEATURES == 14


def test_network_shapes_scale_with_joints_and_width():
    nets = mlnn.init_networks(1, 6, 4, jnp.float32)
    assert nets.W2.shape == (7, 1) and nets.V2.shape == (3, 6)
    assert nets.W3.shape == (5, 1) and nets.V3.shape == (4, 4) and nets.Wdc.shape == (14, 1)
    assert nets.V3.dtype == jnp.float32


def test_quasi_random_v_formula():
    for a, b in ((5, 10), (7, 13)):
        V = mlnn.quasi_random_weights(a, b)
        for i in range(a):
            for j in range(b):
                expect = math.sin(12.9898 * (i + 1) + 78.233 * (j + 1)) / math.sqrt(a)
                assert V[i, j] == pytest.approx(expect, rel=1e-13, abs=1e-16)
    nets = mlnn.init_networks(2, 10, 13, jnp.float64)
    np.testing.assert_array_equal(np.asarray(nets.V2), mlnn.quasi_random_weights(5, 10))
    np.testing.assert_array_equal(np.asarray(nets.V3), mlnn.quasi_random_weights(7, 13))
    # two reference numbers: V2[0, 0] = sin(91.2228) / sqrt(5) = -0.05203, V3[6, 12] = sin(1107.9576) / sqrt(7)
    assert nets.V2[0, 0] == pytest.approx(math.sin(91.2228) / math.sqrt(5), rel=1e-12)
    assert float(nets.V2[0, 0]) == pytest.approx(-0.0520328, abs=1e-7)
    assert nets.V3[6, 12] == pytest.approx(math.sin(1107.9576) / math.sqrt(7), rel=1e-11)


def test_explicit_v_replaces_the_draw():
    V2 = np.arange(50.0).reshape(5, 10) / 100
    nets = mlnn.init_networks(2, 10, 13, jnp.float64, V2=V2)
    np.testing.assert_array_equal(np.asarray(nets.V2), V2)
    np.testing.assert_array_equal(np.asarray(nets.V3), mlnn.quasi_random_weights(7, 13))
    V3 = np.arange(91.0).reshape(7, 13) / 300
    nets = mlnn.init_networks(2, 10, 13, jnp.float64, V3=V3)
    np.testing.assert_array_equal(np.asarray(nets.V3), V3)
    np.testing.assert_array_equal(np.asarray(nets.V2), mlnn.quasi_random_weights(5, 10))


def test_explicit_v_reaches_a_run_through_its_initial_state():
    """MODEL.md 2.1 lets explicit matrices replace the quasi-random V: the README's route
    is run(..., x0=closed_loop.init_state(params, cfg, key, V2, V3)). Given the draw
    itself it is the default state; given others, the networks' outputs follow them once
    W has adapted (F2hat = W^T h is 0 at t = 0 whatever V is)."""
    from hydrojax import closed_loop as cl
    cfg = hj.default_config().with_sim(duration=0.002, noise=False, record_every=1)
    p, scfg, key = cfg.params("C1"), cfg.sim_config(), jax.random.PRNGKey(0)
    x_def = cl.init_state(p, scfg, key)
    x_same = cl.init_state(p, scfg, key, V2=mlnn.quasi_random_weights(5, 10), V3=mlnn.quasi_random_weights(7, 13))
    for a, b in zip(jax.tree_util.tree_leaves(x_def), jax.tree_util.tree_leaves(x_same)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    V2 = 0.5 * np.asarray(x_def.ctrl.nets.V2)[::-1]
    x_new = cl.init_state(p, scfg, key, V2=V2)
    np.testing.assert_array_equal(np.asarray(x_new.ctrl.nets.V2), V2)
    run = jax.jit(lambda x0: hj.run(p, scfg, key, x0=x0).records["F2hat"])
    fa, fb = np.asarray(run(x_def)), np.asarray(run(x_new))
    assert np.all(fa[0] == 0.0) and np.all(fb[0] == 0.0)
    assert np.abs(fa[-1] - fb[-1]).max() > 1e-6 * np.abs(fa[-1]).max() > 0


def test_forward_is_w_transpose_augmented_tanh():
    rng = np.random.default_rng(0)
    W, V, x = rng.normal(size=(11, 2)), rng.normal(size=(5, 10)), rng.normal(size=5)
    F, h, dact = mlnn.forward(jnp.asarray(W), jnp.asarray(V), jnp.asarray(x))
    hh = np.concatenate([[1.0], np.tanh(V.T @ x)])
    np.testing.assert_allclose(np.asarray(h), hh, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(F), W.T @ hh, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(dact), 1 - np.tanh(V.T @ x) ** 2, rtol=1e-12, atol=1e-15)


def test_adaptation_laws_are_gradients_of_s_dot_F():
    """With G = 1 and no leakage, W' = h s^T and V' = x (D^T W s)^T are exactly
    d(s^T F)/dW and d(s^T F)/dV (backpropagation through tanh)."""
    rng = np.random.default_rng(1)
    W, V, x, s = (jnp.asarray(rng.normal(size=sh)) for sh in ((14, 2), (7, 13), (7,), (2,)))
    F, h, dact = mlnn.forward(W, V, x)
    dW, dV = mlnn.mlp_rates(W, x, h, dact, s, 1.0, 1.0, 0.0, 0.0, V)
    gW, gV = jax.grad(lambda W, V: s @ mlnn.forward(W, V, x)[0], argnums=(0, 1))(W, V)
    np.testing.assert_allclose(np.asarray(dW), np.asarray(gW), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dV), np.asarray(gV), rtol=1e-12, atol=1e-15)
    # gains scale, leakage pulls toward 0 (sigma-modification inside the rate)
    dW2, dV2 = mlnn.mlp_rates(W, x, h, dact, s, 80.0, 1e4, 0.1, 0.2, V)
    np.testing.assert_allclose(np.asarray(dW2), np.asarray(80.0 * (gW - 0.1 * W)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dV2), np.asarray(1e4 * (gV - 0.2 * V)), rtol=1e-12, atol=1e-10)


def test_jump_features_use_megapascal_scale():
    pab = jnp.array([2e6, -3e5])
    psi = np.asarray(mlnn.jump_features(pab))
    g = 1 - math.exp(-2.0)
    np.testing.assert_allclose(psi[:, 0], [1.0, 1.0] + [g ** p for p in range(1, 13)], rtol=1e-14)
    np.testing.assert_array_equal(psi[:, 1], [1.0] + [0.0] * 13)


def test_project_keeps_every_matrix_in_its_ball():
    """Table 2's radii coincide (M_V2 = M_V3 = 20, M_W3 = M_Wdc = 1e5): with them a projection
    that reads one matrix's radius for another's passes, so the balls get radii of their own."""
    rng = np.random.default_rng(2)
    big = mlnn.NetworkState(W2=jnp.asarray(rng.normal(size=(11, 2)) * 1e3),
                            V2=jnp.asarray(rng.normal(size=(5, 10)) * 1e2),
                            W3=jnp.asarray(rng.normal(size=(14, 2)) * 1e6),
                            V3=jnp.asarray(rng.normal(size=(7, 13)) * 1e2),
                            Wdc=jnp.asarray(rng.normal(size=(14, 2)) * 1e6))
    table2 = {"W2": 50.0, "V2": 20.0, "W3": 1e5, "V3": 20.0, "Wdc": 1e5}  # MODEL.md 2.8
    distinct = {"W2": 40.0, "V2": 7.0, "W3": 3e4, "V3": 13.0, "Wdc": 6e4}
    own = dataclasses.replace(GAINS, **{"M_" + k: jnp.asarray(v) for k, v in distinct.items()})
    for gains, radii in ((GAINS, table2), (own, distinct)):
        out = mlnn.project(big, gains)
        for name, r in radii.items():
            assert float(jnp.linalg.norm(getattr(out, name))) == pytest.approx(r, rel=1e-13), name
            # the projection is radial: the direction is kept
            d = np.asarray(getattr(big, name))
            np.testing.assert_allclose(np.asarray(getattr(out, name)), d * (r / np.linalg.norm(d)), rtol=1e-13)
    # the initial networks are inside every ball and pass unchanged (bitwise)
    nets = mlnn.init_networks(2, 10, 13, jnp.float64)
    same = mlnn.project(nets, GAINS)
    for a, b in zip(jax.tree_util.tree_leaves(nets), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the gradient of Proj at W = 0 is the identity (no 0/0 in the norm)
    g = jax.grad(lambda n: sum(jnp.sum(l) for l in jax.tree_util.tree_leaves(mlnn.project(n, GAINS))))(nets)
    for leaf in jax.tree_util.tree_leaves(g):
        np.testing.assert_array_equal(np.asarray(leaf), 1.0)
