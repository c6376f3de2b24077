"""The tuning objective (tuning.objective): its terms and windows against their
formulas, the transforms, CVaR, lost and failed realizations.
"""
from __future__ import annotations

from types import SimpleNamespace as NS

import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from tuning import objective as ob
from tuning.config import load_tuning


def test_loss_terms_and_lost_or_failed_realizations():
    spec = ob.ObjectiveSpec(n_steps=11, n_startup=1, joint_weights=(1.0, 3.0), lambda_sat=2.0,
                            lambda_effort=0.5, lambda_chatter=0.25, fail_penalty=7.0, lost_threshold=1.0)
    refs = ob.Refs(track=jnp.asarray([4.0, 2.0]), sat=jnp.asarray(0.5), effort=jnp.asarray(2.0),
                   chatter=jnp.asarray(4.0))
    acc = ob.Acc(track=jnp.asarray([10.0, 40.0]), sat=jnp.asarray([11.0, 33.0]), effort=jnp.asarray([5.0, 15.0]),
                 chatter=jnp.asarray([9.0, 27.0]), prev_u=jnp.zeros(2), emax=jnp.asarray([0.5, 0.9]))
    loss, raw, excluded = ob.realization_loss(spec, refs, acc, jnp.asarray(False))
    # track 1, 4 -> /ref 0.25, 2 -> weighted (0.25 + 3 * 2) / 4; sat 1, 3 -> 2 * 2 / 0.5;
    # effort 0.5, 1.5 -> 0.5 * 1 / 2; chatter 1, 3 -> 0.25 * 2 / 4
    assert abs(float(loss) - (6.25 / 4 + 8.0 + 0.25 + 0.125)) < 1e-14 and not bool(excluded)
    np.testing.assert_allclose(raw["track"], [1.0, 4.0])
    lost = acc._replace(emax=jnp.asarray([0.5, 1.5]))
    for a, failed in ((lost, False), (acc, True)):
        loss, _, excluded = ob.realization_loss(spec, refs, a, jnp.asarray(failed))
        assert float(loss) == 7.0 and bool(excluded)


def test_extra_fn_accumulates_the_documented_windows():
    N, k0 = 12, 4
    spec = ob.ObjectiveSpec(n_steps=N, n_startup=k0, sat_scale=2.0)
    fn = ob.make_extra_fn(spec)
    rng = np.random.default_rng(0)
    e1 = rng.normal(size=(N, 2)) * 0.1
    tau = rng.normal(size=(N, 2)) * 15.0
    usat = np.clip(tau, -10.0, 10.0)
    e1[k0 - 1] = [0.9, -0.9]  # the largest error sits just before the window: emax must not see it
    params = NS(gains=NS(u_hi=jnp.asarray([10.0, 10.0]), u_lo=jnp.asarray([-10.0, -10.0])))
    acc = ob.init_acc(2, jnp.float64)
    for k in range(N):
        x = NS(plant=NS(q=jnp.asarray(e1[k])))
        aux = {"cmd": NS(q=jnp.zeros(2)), "tau": jnp.asarray(tau[k]), "usat": jnp.asarray(usat[k])}
        acc = fn(params, jnp.int32(k), None, x, aux, acc)
    raw = ob.raw_terms(spec, acc)
    over = np.maximum(tau - 10.0, 0) + np.maximum(-10.0 - tau, 0)
    phi = np.sqrt(1 + (over / 2.0) ** 2) - 1
    un = usat / 10.0
    np.testing.assert_allclose(raw["track"], (e1[k0:] ** 2).sum(0) / (N - k0), rtol=1e-14)
    np.testing.assert_allclose(raw["sat"], phi.sum(0) / N, rtol=1e-14)
    np.testing.assert_allclose(raw["effort"], (un[k0:] ** 2).sum(0) / (N - k0), rtol=1e-14)
    np.testing.assert_allclose(raw["chatter"], (np.diff(un, axis=0)[k0:] ** 2).sum(0) / (N - k0 - 1), rtol=1e-14)
    np.testing.assert_allclose(acc.emax, np.abs(e1[k0:]).max(0), rtol=0)


def test_logratio_transform_is_scale_free_and_log1p_is_flat_far_below_table_2():
    refs = ob.Refs(track=jnp.asarray([4.0, 2.0]), sat=jnp.asarray(1.0), effort=jnp.asarray(1.0),
                   chatter=jnp.asarray(1.0))
    z = jnp.zeros(2)

    def loss(transform, track):
        spec = ob.ObjectiveSpec(n_steps=11, n_startup=1, joint_weights=(1.0, 3.0), lambda_sat=0.0,
                                transform=transform)
        acc = ob.Acc(track=10.0 * jnp.asarray(track), sat=z, effort=z, chatter=z, prev_u=z, emax=z)
        return float(ob.realization_loss(spec, refs, acc, jnp.asarray(False))[0])

    x = np.array([0.01, 0.0004]) / np.array([4.0, 2.0])  # track / ref per joint
    want = (np.log(x[0] + ob.LOGRATIO_FLOOR) + 3 * np.log(x[1] + ob.LOGRATIO_FLOOR)) / 4
    assert loss("logratio", [0.01, 0.0004]) == pytest.approx(want, rel=1e-14)
    # halving every error lowers logratio by the same log 4 wherever it starts...
    for t in ([0.01, 0.0004], [1e-5, 1e-6]):
        assert loss("logratio", t) - loss("logratio", np.array(t) / 4) == pytest.approx(np.log(4.0), rel=1e-5)
    # "log" (the tuning config's default) is log1p of each joint's ratio, then weighted: at
    # Table 2 (ratio 1) it is log 2, and away from it neither the identity ("none") nor
    # log1p of the weighted mean gives these numbers (0.442 against 0.6875 and 0.523)
    assert loss("log", [4.0, 2.0]) == pytest.approx(np.log(2.0), rel=1e-14)
    x = np.array([8.0, 0.5]) / np.array([4.0, 2.0])  # ratios 2 and 0.25
    want = (np.log1p(x[0]) + 3 * np.log1p(x[1])) / 4
    assert abs(want - (x[0] + 3 * x[1]) / 4) > 0.2 and abs(want - np.log1p((x[0] + 3 * x[1]) / 4)) > 0.05
    assert loss("log", [8.0, 0.5]) == pytest.approx(want, rel=1e-14)
    assert loss("none", [8.0, 0.5]) == pytest.approx((x[0] + 3 * x[1]) / 4, rel=1e-14)
    # ...while log1p hardly moves once far below Table 2 (why the option exists)
    assert loss("log", [1e-5, 1e-7]) - loss("log", [2.5e-6, 2.5e-8]) < 1e-5
    assert "logratio" in ob.TRANSFORMS and load_tuning(overrides={"objective": {"transform": "logratio"}})
    with pytest.raises(hj.ConfigError, match=r"\[objective\] transform"):
        load_tuning(overrides={"objective": {"transform": "sqrt"}})


def test_cvar_weights_are_the_empirical_cvar():
    """Against the tail mean written out (not ob.cvar_numpy, which shares the weights' formula):
    13 losses at alpha = 0.25 are 3.25 realizations, the 4th worst counted a quarter."""
    rng = np.random.default_rng(0)
    losses = rng.lognormal(size=13)
    s = np.sort(losses)[::-1]
    hand = {0.1: (s[0] + 0.3 * s[1]) / 1.3, 0.25: (s[0] + s[1] + s[2] + 0.25 * s[3]) / 3.25,
            0.5: (s[:6].sum() + 0.5 * s[6]) / 6.5, 1.0: s.mean()}
    ok = np.ones(13, bool)
    for alpha, want in hand.items():
        spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=alpha)
        w = np.asarray(ob.aggregate_weights(spec, jnp.asarray(losses), jnp.asarray(ok)))
        assert np.all(w >= 0) and abs(w.sum() - 1) < 1e-14
        assert float(w @ losses) == pytest.approx(want, rel=1e-13), alpha
        assert ob.cvar_numpy(losses, alpha) == pytest.approx(want, rel=1e-13), alpha
    np.testing.assert_allclose(w, 1 / 13)  # alpha = 1 is the mean
    # an unusable realization gets no weight, even if it is the worst: 12 usable, 3 in the tail
    ok[np.argmax(losses)] = False
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.25)
    w = np.asarray(ob.aggregate_weights(spec, jnp.asarray(losses), jnp.asarray(ok)))
    assert w[~ok] == 0 and float(w @ losses) == pytest.approx(s[1:4].mean(), rel=1e-13)




def test_saturation_penalty_counts_only_the_excess_beyond_an_asymmetric_range():
    """over = (tau - u_hi)_+ + (u_lo - tau)_+ with u_lo != -u_hi: the excess beyond each side's own
    limit (|tau| - u_hi, right only for a symmetric range, would charge nothing for tau = -6
    when u_lo = -4)."""
    spec = ob.ObjectiveSpec(n_steps=4, n_startup=0, sat_scale=1.0)
    fn = ob.make_extra_fn(spec)
    params = NS(gains=NS(u_hi=jnp.asarray([10.0, 10.0]), u_lo=jnp.asarray([-4.0, -4.0])))
    tau = np.array([[-6.0, 3.0], [-3.0, 12.0], [9.0, -10.0], [0.0, 0.0]])
    acc = ob.init_acc(2, jnp.float64)
    for k in range(4):
        aux = {"cmd": NS(q=jnp.zeros(2)), "tau": jnp.asarray(tau[k]), "usat": jnp.clip(jnp.asarray(tau[k]), -4.0, 10.0)}
        acc = fn(params, jnp.int32(k), None, NS(plant=NS(q=jnp.zeros(2))), aux, acc)
    over = np.maximum(tau - 10.0, 0) + np.maximum(-4.0 - tau, 0)  # 2 below, 2 above, 6 below
    np.testing.assert_allclose(ob.raw_terms(spec, acc)["sat"], (np.sqrt(1 + over ** 2) - 1).sum(0) / 4, rtol=1e-14)


def test_effort_and_chatter_normalize_by_the_half_range_of_an_asymmetric_range():
    """u_half = (u_hi - u_lo) / 2: 7 V for [-4, 10] (not u_hi, which a symmetric range hides)."""
    N, k0 = 5, 1
    spec = ob.ObjectiveSpec(n_steps=N, n_startup=k0)
    fn = ob.make_extra_fn(spec)
    params = NS(gains=NS(u_hi=jnp.asarray([10.0, 10.0]), u_lo=jnp.asarray([-4.0, -4.0])))
    usat = np.array([[1.0, -2.0], [7.0, -4.0], [3.5, 0.0], [-4.0, 10.0], [0.0, 7.0]])
    acc = ob.init_acc(2, jnp.float64)
    for k in range(N):
        aux = {"cmd": NS(q=jnp.zeros(2)), "tau": jnp.asarray(usat[k]), "usat": jnp.asarray(usat[k])}
        acc = fn(params, jnp.int32(k), None, NS(plant=NS(q=jnp.zeros(2))), aux, acc)
    raw = ob.raw_terms(spec, acc)
    un = usat / 7.0
    np.testing.assert_allclose(raw["effort"], (un[k0:] ** 2).sum(0) / (N - k0), rtol=1e-14)
    np.testing.assert_allclose(raw["chatter"], (np.diff(un, axis=0)[k0:] ** 2).sum(0) / (N - k0 - 1), rtol=1e-14)


def test_lost_threshold_is_strict_and_zero_turns_it_off():
    z = jnp.zeros(2)
    acc = ob.Acc(track=z, sat=z, effort=z, chatter=z, prev_u=z, emax=jnp.asarray([0.5, 1.0]))
    spec = ob.ObjectiveSpec(n_steps=11, n_startup=1, lost_threshold=1.0)
    assert not bool(ob.is_lost(spec, acc))  # |e1| = threshold is not beyond it
    assert bool(ob.is_lost(spec, acc._replace(emax=jnp.asarray([0.5, 1.0 + 1e-12]))))
    off = ob.ObjectiveSpec(n_steps=11, n_startup=1, lost_threshold=0.0)
    assert not bool(ob.is_lost(off, acc._replace(emax=jnp.asarray([50.0, 1e3]))))
    refs = ob.unit_refs(2)
    loss, _, excluded = ob.realization_loss(off, refs, acc._replace(emax=jnp.asarray([50.0, 1e3])), jnp.asarray(False))
    assert not bool(excluded) and float(loss) == 0.0


def test_mean_weights_are_uniform_over_the_usable_and_no_usable_gives_zeros():
    losses = jnp.asarray([1.0, 50.0, 3.0, 2.0])
    ok = jnp.asarray([True, False, True, True])
    mean = ob.ObjectiveSpec(n_steps=10, n_startup=0)
    np.testing.assert_array_equal(ob.aggregate_weights(mean, losses, ok), [1 / 3, 0.0, 1 / 3, 1 / 3])
    none = jnp.zeros(4, bool)
    for spec in (mean, ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.5)):
        w = np.asarray(ob.aggregate_weights(spec, losses, none))
        np.testing.assert_array_equal(w, np.zeros(4))  # weights 0, not NaN: the update is skipped


def test_objective_spec_refuses_a_window_of_one_step_and_alpha_outside_0_1_and_keeps_its_defaults():
    ob.ObjectiveSpec(n_steps=10, n_startup=8)  # 2 steps left: the chatter term has one difference
    with pytest.raises(ValueError, match="startup window of 9 steps must leave at least 2 of the 10 steps"):
        ob.ObjectiveSpec(n_steps=10, n_startup=9)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match=rf"alpha = {bad}: must be in \(0, 1\]"):
            ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=bad)
    assert ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=1.0).alpha == 1.0
    s = ob.ObjectiveSpec(n_steps=10, n_startup=0)
    assert (s.joint_weights, s.lambda_sat, s.lambda_effort, s.lambda_chatter, s.sat_scale, s.fail_penalty,
            s.aggregate, s.alpha, s.lost_threshold, s.transform) == ((1.0, 1.0), 1.0, 0.0, 0.0, 1.0, 10.0, "mean",
                                                                      0.25, 1.0, "none")


def test_unit_refs_are_ones_in_the_given_dtype():
    r = ob.unit_refs(3, jnp.float32)
    for leaf in r:
        assert leaf.dtype == jnp.float32
        np.testing.assert_array_equal(leaf, 1.0)
    assert r.track.shape == (3,) and r.sat.shape == ()


def test_each_term_weight_adds_its_own_term_alone():
    """lambda_sat, lambda_effort and lambda_chatter each switch their own term: with only one
    nonzero, the loss is the tracking term plus that term alone (a term gated by another
    term's weight would vanish, or appear, here)."""
    refs = ob.Refs(track=jnp.asarray([1.0, 1.0]), sat=jnp.asarray(1.0), effort=jnp.asarray(2.0),
                   chatter=jnp.asarray(4.0))
    raw = {"track": jnp.asarray([1.0, 3.0]), "sat": jnp.asarray([1.0, 5.0]), "effort": jnp.asarray([2.0, 6.0]),
           "chatter": jnp.asarray([8.0, 16.0])}
    track = 2.0  # mean of 1, 3 with unit weights
    terms = {"lambda_sat": 3.0 * 3.0 / 1.0, "lambda_effort": 3.0 * 4.0 / 2.0, "lambda_chatter": 3.0 * 12.0 / 4.0}
    for name, term in terms.items():
        lam = {k: (3.0 if k == name else 0.0) for k in terms}
        spec = ob.ObjectiveSpec(n_steps=11, n_startup=1, **lam)
        assert float(ob.loss_from_raw(spec, refs, raw, jnp.asarray(False))) == pytest.approx(track + term, rel=1e-14), name


def test_cvar_of_a_tail_shorter_than_one_realization_is_the_worst_loss():
    """alpha * n_ok < 1 (alpha 0.25 of 2 usable realizations: half a realization): the tail is
    the worst usable realization alone, its weight 1 (weights normalized by their sum, not
    by max(sum, 1))."""
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.25)
    losses = jnp.asarray([1.0, 9.0, 4.0])
    w = np.asarray(ob.aggregate_weights(spec, losses, jnp.asarray([True, False, True])))
    np.testing.assert_allclose(w, [0.0, 0.0, 1.0], rtol=1e-15)
    assert ob.cvar_numpy([1.0, 4.0], 0.25) == 4.0


def test_cvar_tail_skips_unusable_realizations_when_losses_are_negative():
    """With the logratio transform a loss below Table 2's is negative: an unusable
    realization must rank after every usable one (key -inf), not at 0, where it would take a
    tail slot above the negative losses and leave them out."""
    losses = jnp.asarray([-3.0, -1.0, 5.0, -2.0, -0.5])
    ok = jnp.asarray([True, True, False, True, True])
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.5, transform="logratio")
    w = np.asarray(ob.aggregate_weights(spec, losses, ok))
    # 4 usable, tail of 2: -0.5 and -1.0
    np.testing.assert_allclose(w, [0.0, 0.5, 0.0, 0.0, 0.5], rtol=1e-15)
    assert float(w @ np.asarray(losses)) == pytest.approx(-0.75, rel=1e-15)


@pytest.mark.parametrize("aggregate", ["mean", "cvar"])
def test_aggregate_weights_of_float32_losses_are_float32(aggregate):
    """A float32 run's batch weights are float32 (float64 weights times float32 losses would be
    refused under strict promotion, or promote the batch loss), and the same numbers."""
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate=aggregate, alpha=0.5)
    losses = np.array([1.0, 4.0, 2.0, 8.0, 3.0])
    ok = jnp.asarray([True, True, True, False, True])
    w32 = ob.aggregate_weights(spec, jnp.asarray(losses, jnp.float32), ok)
    w64 = ob.aggregate_weights(spec, jnp.asarray(losses), ok)
    assert w32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(w32), np.asarray(w64), rtol=1e-7)
    assert jnp.sum(w32 * jnp.asarray(losses, jnp.float32)).dtype == jnp.float32
