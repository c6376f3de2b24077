"""The gain space (tuning.space): log parameterization, box bounds with the RK4 limit,
projection, and errors naming the key.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax.config import DT_MARGIN, RATE_GAINS, RK4_REAL_LIMIT
from tuning.space import DEFAULT_KEYS, make_space, rate_limit


def test_space_box_defaults_and_rk4_limit():
    cfg = hj.default_config()
    space = make_space(cfg, "C1")
    assert space.keys == DEFAULT_KEYS
    dt = cfg.sim["dt"]
    for k in space.keys:
        g0 = np.asarray(cfg.gains[k])
        assert np.all(space.lo[k] < g0) and np.all(g0 < space.hi[k]), k
        if k in RATE_GAINS:
            # the integrator's limit with the config's margin, and no more
            assert np.all(space.hi[k] * dt <= DT_MARGIN * RK4_REAL_LIMIT * (1 + 1e-15)), k
            np.testing.assert_allclose(space.lo[k], g0 / 10)
    # wc1 = 3000 x 10 would break RK4: its box is cut at 0.5 * 2.785 / 1e-4
    np.testing.assert_allclose(space.hi["wc1"], DT_MARGIN * RK4_REAL_LIMIT / dt)
    np.testing.assert_allclose(space.hi["G_W2"], 1e4)  # adaptation rates: x 100
    # C2 starts from its own k3 (350)
    np.testing.assert_array_equal(make_space(cfg, "C2").init["k3"], [350.0, 350.0])


def test_huge_steps_never_leave_the_box():
    space = make_space(hj.default_config(), "C1")
    theta = space.init_theta()
    lo, hi = space.log_bounds()
    for big in (1e6, -1e6, 1e300, -1e300):
        far = {k: v + big for k, v in theta.items()}
        g = space.gains(far)
        p = space.project(far)
        for k in space.keys:
            assert np.all(np.asarray(g[k]) >= space.lo[k]) and np.all(np.asarray(g[k]) <= space.hi[k]), k
            np.testing.assert_array_equal(p[k], hi[k] if big > 0 else lo[k])
    # on a bound the gradient is the unconstrained one (not 1/2, not 0): projected
    # gradient descent, so the optimizer can move back inside
    at_hi = space.project({k: v + 1e6 for k, v in theta.items()})
    d = jax.grad(lambda t: jnp.sum(jnp.log(space.gains(t)["k1"])))(at_hi)
    np.testing.assert_allclose(d["k1"], [1.0, 1.0], rtol=1e-15)
    assert float(jnp.sum(jnp.abs(d["k2"]))) == 0.0


def test_space_errors_name_the_key():
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError, match="u_hi"):
        make_space(cfg, "C1", keys=["k1", "u_hi"])
    with pytest.raises(hj.ConfigError, match="nope"):
        make_space(cfg, "C1", keys=["nope"])
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] k1 .*does not contain"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [100.0, 200.0]})
    with pytest.raises(hj.ConfigError, match=r"k1 lower bound .* RK4"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [2e4, 3e4]})
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] wo1: not a tuned key"):
        make_space(cfg, "C1", keys=["k1"], bounds={"wo1": [1.0, 1e3]})


def test_bounds_must_contain_the_starting_gain_on_both_sides():
    """A box whose upper end is below the Table 2 gain (k1 = [80, 500]) is refused like
    one whose lower end is above it; one that contains it is taken as given."""
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] k1 = \[10.0, 300.0\] does not contain the starting "
                                             r"gain \[80.0, 500.0\] \(lo = \[10.0, 10.0\], hi = \[300.0, 300.0\]\)"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [10.0, 300.0]})
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] G_W2 .*does not contain the starting gain 100.0"):
        make_space(cfg, "C1", keys=["G_W2"], bounds={"G_W2": [1.0, 99.0]})
    sp = make_space(cfg, "C1", keys=["k1"], bounds={"k1": [10.0, [600.0, 900.0]]})
    np.testing.assert_array_equal(sp.lo["k1"], [10.0, 10.0])
    np.testing.assert_array_equal(sp.hi["k1"], [600.0, 900.0])


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_the_start_is_the_starting_gains_bit_for_bit(dtype):
    """theta = log(g / g0): the start evaluates the starting gains themselves, not
    exp(log(g0)) (0.1 -> 0.10000000000000002; in float32 500 -> 500.00006), so a report's
    "Table 2" row is Table 2 and an unmoved gain is written back unchanged."""
    cfg = hj.default_config()
    space = make_space(cfg, "C1")
    theta0 = space.init_theta(dtype)
    g = space.gains(theta0)
    params = space.apply(cfg.params("C1", dtype=dtype), theta0)
    for k in space.keys:
        np.testing.assert_array_equal(np.asarray(theta0[k]), 0.0)
        np.testing.assert_array_equal(np.asarray(g[k]), np.asarray(space.init[k]).astype(dtype), err_msg=k)
        np.testing.assert_array_equal(np.asarray(getattr(params.gains, k)),
                                      np.asarray(getattr(cfg.params("C1", dtype=dtype).gains, k)), err_msg=k)
    # away from the start: g0 * exp(theta), and the box is log(lo / g0) .. log(hi / g0)
    lo, hi = space.log_bounds()
    moved = {k: jnp.full(np.shape(space.init[k]), 0.3) for k in space.keys}
    gm = space.gains(moved)
    for k in space.keys:
        np.testing.assert_allclose(gm[k], np.clip(space.init[k] * np.exp(0.3), space.lo[k], space.hi[k]), rtol=1e-15)
        np.testing.assert_allclose(lo[k], np.log(space.lo[k] / space.init[k]), rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(hi[k], np.log(space.hi[k] / space.init[k]), rtol=1e-15, atol=1e-15)


def test_a_per_joint_gain_is_tuned_per_joint():
    """theta has each gain's own shape: a per-joint gain is two tuned numbers, so the joints
    can move apart (a scalar theta broadcast over them would tie them)."""
    cfg = hj.default_config()
    space = make_space(cfg, "C1", keys=["k1", "G_W2"])
    theta = space.init_theta()
    assert np.shape(theta["k1"]) == (2,) and np.shape(theta["G_W2"]) == ()
    assert space.ravel(theta).shape == (space.size,) == (3,) and space.names() == ["k1[0]", "k1[1]", "G_W2"]
    d = jax.grad(lambda t: jnp.sum(jnp.log(space.gains(t)["k1"]) * jnp.asarray([1.0, -2.0])))(theta)
    np.testing.assert_allclose(d["k1"], [1.0, -2.0], rtol=1e-15)


def test_given_bounds_keep_the_rk4_limit_and_factors_reach_their_keys():
    """A given [lo, hi] of a rate gain is still cut at the RK4 limit; each factor sizes its own
    family of keys; a box with lo = hi is refused."""
    cfg = hj.default_config()
    lim = DT_MARGIN * RK4_REAL_LIMIT / cfg.sim["dt"]
    sp = make_space(cfg, "C1", keys=["wc1"], bounds={"wc1": [100.0, 1e6]})
    np.testing.assert_allclose(sp.hi["wc1"], [lim, lim])
    sp = make_space(cfg, "C1", keys=["k1", "G_W2", "g_W2"],
                    factors={"rate_factor": 2.0, "adapt_factor": 10.0, "leak_factor": 1000.0})
    np.testing.assert_allclose(sp.lo["k1"], np.asarray(cfg.gains["k1"]) / 2.0)
    np.testing.assert_allclose(sp.hi["G_W2"], np.asarray(cfg.gains["G_W2"]) * 10.0)
    np.testing.assert_allclose(sp.lo["g_W2"], np.asarray(cfg.gains["g_W2"]) / 1000.0)
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] G_W2 = .*need lo < hi"):
        make_space(cfg, "C1", keys=["G_W2"], bounds={"G_W2": [100.0, 100.0]})


def test_a_bounds_refusal_quotes_the_bounds_as_written_and_per_joint():
    """[bounds] k1 = [2000.0, 10.0] had been echoed as the broadcast [[2000, 2000], [10, 10]]:
    the message quotes what the file says, then the per-joint lo and hi it resolves to, and
    says where the RK4 cap made hi meet lo."""
    cfg = hj.default_config()
    cases = [({"k1": [2000.0, 10.0]}, "[bounds] k1 = [2000.0, 10.0]: need lo < hi (lo = [2000.0, 2000.0], "
                                      "hi = [10.0, 10.0])"),
             ({"k1": [-10.0, 100.0]}, "[bounds] k1 = [-10.0, 100.0]: bounds must be finite and > 0 "
                                      "(lo = [-10.0, -10.0], hi = [100.0, 100.0])"),
             ({"k1": [[10.0, 20.0], [100.0, 30.0]]}, "[bounds] k1 = [[10.0, 20.0], [100.0, 30.0]] does not contain "
                                                     "the starting gain [80.0, 500.0] (lo = [10.0, 20.0], "
                                                     "hi = [100.0, 30.0])")]
    lim = DT_MARGIN * RK4_REAL_LIMIT / cfg.sim["dt"]
    cases.append(({"wc1": [lim, 1e9]}, f"hi = [{lim!r}, {lim!r}]; hi capped at the RK4 limit {lim:.6g} 1/s)"))
    for bounds, text in cases:
        with pytest.raises(hj.ConfigError) as err:
            make_space(cfg, "C1", keys=list(bounds), bounds=bounds)
        assert text in str(err.value), str(err.value)
    with pytest.raises(hj.ConfigError) as err:
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [2000.0, 1e4]})
    assert "capped" not in str(err.value)  # k1 under the limit: nothing capped
    # hi given exactly at the cap is not cut (capped means hi was above it)
    cap = rate_limit(cfg.sim["dt"])
    with pytest.raises(hj.ConfigError) as err:
        make_space(cfg, "C1", keys=["wc1"], bounds={"wc1": [cap, cap]})
    assert str(err.value).endswith(f"need lo < hi (lo = [{cap!r}, {cap!r}], hi = [{cap!r}, {cap!r}])"), str(err.value)


def test_keys_empty_or_listed_twice_are_refused():
    """keys = [] is refused (it does not mean the default keys, which keys None gives), and a key
    listed twice is refused however many keys there are."""
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError, match=r"^\[tuning\] keys is empty: name at least one gain to tune$"):
        make_space(cfg, "C1", keys=[])
    with pytest.raises(hj.ConfigError, match=r"^\[tuning\] keys = \['k1', 'k2', 'k1'\]: a key is listed twice$"):
        make_space(cfg, "C1", keys=["k1", "k2", "k1"])
    assert make_space(cfg, "C1", keys=None).keys == DEFAULT_KEYS


@pytest.mark.parametrize("dt, dtype", [(7.7e-5, "float64"), (1.29e-4, "float64"), (1.54e-4, "float64"),
                                       (5.1e-5, "float32"), (1e-4, "float32")])
def test_gains_tuned_onto_the_rk4_cap_are_accepted_by_the_config(dt, dtype):
    """margin / dt could round one ulp above what the config accepts (g dt <= margin), and a
    float32 gain clipped to the float64 cap could round above it: a tune whose best gains sat
    on the cap crashed writing tuned_config.toml.  The cap is the config's own test, and a
    clipped gain rounds into the box."""
    from tuning.report import gains_table
    margin = DT_MARGIN * RK4_REAL_LIMIT
    assert rate_limit(dt) * dt <= margin and rate_limit(dt) > 0.999999 * margin / dt
    cfg = hj.load_config(None, {"sim": {"dt": dt, "dtype": dtype, "duration": dt * 100}})
    sp = make_space(cfg, "C1")
    jd = jnp.float64 if dtype == "float64" else jnp.float32
    for push in (50.0, -50.0):
        th = sp.project({k: jnp.full(np.shape(sp.init[k]), push, jd) for k in sp.keys})
        g = {k: np.asarray(v) for k, v in sp.gains(th).items()}
        for k in sp.keys:
            assert np.all(g[k].astype(np.float64) <= sp.hi[k]) and np.all(g[k].astype(np.float64) >= sp.lo[k]), k
        cfg.with_values(gains_table(cfg, "C1", g))  # accepted: no ConfigError


def test_a_bound_in_float32_rounds_into_the_box():
    """The float32 nearest to the RK4 cap at dt = 5.1e-5 lies above it (so a float32 gain
    clipped there, written out, would be refused); _inside rounds towards the box's inside."""
    from tuning.space import _inside
    hi = rate_limit(5.1e-5)
    assert float(np.float32(hi)) > hi  # what round-to-nearest gives
    assert float(_inside(hi, np.float32, up=False)) <= hi and float(_inside(hi, np.float32, up=False)) * 5.1e-5 <= \
        DT_MARGIN * RK4_REAL_LIMIT
    lo = np.array([0.1, 1e-3])
    assert np.all(_inside(lo, np.float32, up=True).astype(np.float64) >= lo)
    np.testing.assert_array_equal(_inside(lo, np.float64, up=True), lo)  # float64: the bound itself


def test_a_bound_rounds_to_the_nearest_float32_on_the_inside_of_the_box():
    """_inside is the float32 nearest the bound on the box's side, whichever way round-to-nearest
    went: float32(0.7) lies below 0.7 (a lower bound goes one ulp up, an upper bound stays),
    float32(0.1) above 0.1 (a lower bound stays, an upper bound goes one ulp down)."""
    from tuning.space import _inside
    b = np.array([0.7, 0.1])
    f = b.astype(np.float32)
    assert f[0] < b[0] and f[1] > b[1]
    lo, hi = _inside(b, np.float32, up=True), _inside(b, np.float32, up=False)
    assert lo.dtype == hi.dtype == np.float32
    np.testing.assert_array_equal(lo, [np.nextafter(f[0], np.float32(1.0)), f[1]])
    np.testing.assert_array_equal(hi, [f[0], np.nextafter(f[1], np.float32(0.0))])
    assert np.all(lo.astype(np.float64) >= b) and np.all(hi.astype(np.float64) <= b)


def test_a_per_joint_bound_is_checked_joint_by_joint():
    """One joint's bad bound refuses the box though the other joint's is fine (k1 starts at
    [80, 500]): a lower bound above that joint's start, lo = hi there (a box of no width),
    a lower bound <= 0 there (log(lo / g0) would be NaN)."""
    cfg = hj.default_config()
    cases = [([[100.0, 10.0], 1000.0], "does not contain the starting gain [80.0, 500.0] (lo = [100.0, 10.0]"),
             ([[80.0, 10.0], [80.0, 1000.0]], "need lo < hi (lo = [80.0, 10.0], hi = [80.0, 1000.0])"),
             ([[-1.0, 10.0], 1000.0], "bounds must be finite and > 0 (lo = [-1.0, 10.0]"),
             ([10.0, [1000.0, 400.0]], "does not contain the starting gain [80.0, 500.0]")]
    for b, text in cases:
        with pytest.raises(hj.ConfigError) as err:
            make_space(cfg, "C1", keys=["k1"], bounds={"k1": b})
        assert f"[bounds] k1 = {b!r}" in str(err.value) and text in str(err.value), str(err.value)


def test_describe_rows_are_name_lo_start_hi():
    """describe() feeds the report's gains table, read as (name, lo, g0, hi)."""
    cfg = hj.default_config()
    sp = make_space(cfg, "C1", keys=["k1", "G_W2"], bounds={"k1": [10.0, [600.0, 900.0]]})
    assert sp.describe() == [("k1", [10.0, 10.0], [80.0, 500.0], [600.0, 900.0]), ("G_W2", 1.0, 100.0, 10000.0)]


def test_a_gain_of_no_family_takes_other_factor():
    """e0 and the M_* gains are neither rate gains, adaptation rates nor leakages: their box is
    other_factor's (10 by default, as rate_factor: a non-default value tells them apart)."""
    cfg = hj.default_config()
    sp = make_space(cfg, "C1", keys=["e0", "M_W2", "k1", "wo1"], factors={"other_factor": 3.0, "rate_factor": 5.0})
    np.testing.assert_allclose(sp.lo["e0"], np.asarray(cfg.gains["e0"]) / 3.0, rtol=1e-15)
    np.testing.assert_allclose(sp.hi["M_W2"], np.asarray(cfg.gains["M_W2"]) * 3.0, rtol=1e-15)
    np.testing.assert_allclose(sp.hi["k1"], np.asarray(cfg.gains["k1"]) * 5.0, rtol=1e-15)
    # an observer bandwidth is a rate gain too (RATE_GAINS), not one of no family
    np.testing.assert_allclose(sp.lo["wo1"], np.asarray(cfg.gains["wo1"]) / 5.0, rtol=1e-15)
    np.testing.assert_allclose(sp.hi["wo1"], np.asarray(cfg.gains["wo1"]) * 5.0, rtol=1e-15)


def test_per_joint_bounds_may_start_on_a_bound_but_not_below_zero_or_one_joint_above_rk4():
    """A box whose bound sits exactly on a joint's starting gain contains it (accepted, on either
    side); lo = 0 is refused like lo < 0 (log(0 / g0) = -inf); a rate gain's lower bound above
    the RK4 limit on ONE joint is refused as that, not as the lo >= hi its capped hi makes."""
    cfg = hj.default_config()
    sp = make_space(cfg, "C1", keys=["k1"], bounds={"k1": [[80.0, 10.0], 1000.0]})
    np.testing.assert_array_equal(sp.lo["k1"], [80.0, 10.0])
    sp = make_space(cfg, "C1", keys=["k1"], bounds={"k1": [10.0, [80.0, 500.0]]})
    np.testing.assert_array_equal(sp.hi["k1"], [80.0, 500.0])
    np.testing.assert_array_equal(sp.gains(sp.init_theta())["k1"], [80.0, 500.0])
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] k1 = \[0.0, 1000.0\]: bounds must be finite and > 0"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [0.0, 1000.0]})
    with pytest.raises(hj.ConfigError, match=r"k1 lower bound \[50.0, 20000.0\] exceeds the RK4 limit"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [[50.0, 2e4], 3e4]})


def test_a_factor_of_one_is_allowed_for_a_family_not_tuned():
    """factors must be >= 1: 1 is allowed (a family not tuned may say it; a tuned key with it
    has a box of no width, refused as lo < hi)."""
    cfg = hj.default_config()
    sp = make_space(cfg, "C1", keys=["k1"], factors={"adapt_factor": 1.0})
    assert sp.keys == ("k1",)
    with pytest.raises(hj.ConfigError, match=r"\[bounds\] adapt_factor = 0.5: must be a finite number >= 1"):
        make_space(cfg, "C1", keys=["k1"], factors={"adapt_factor": 0.5})
    with pytest.raises(hj.ConfigError, match=r"G_W2's bounds \(from its \[bounds\] factor\): need lo < hi"):
        make_space(cfg, "C1", keys=["G_W2"], factors={"adapt_factor": 1.0})


def test_flat_log_bounds_are_in_the_asked_for_dtype():
    """The flat box (random search, CEM) of a float32 run is float32, keys in order, each
    joint its own entry: the ravelled log_bounds of that dtype."""
    sp = make_space(hj.default_config(), "C1", keys=["k1", "G_W2"])
    for dtype in (jnp.float32, jnp.float64):
        lo, hi = sp.flat_log_bounds(dtype)
        assert lo.dtype == hi.dtype == dtype and lo.shape == hi.shape == (3,)
        blo, bhi = sp.log_bounds(dtype)
        np.testing.assert_array_equal(lo, np.concatenate([np.ravel(blo["k1"]), np.ravel(blo["G_W2"])]))
        np.testing.assert_array_equal(hi, np.concatenate([np.ravel(bhi["k1"]), np.ravel(bhi["G_W2"])]))
    np.testing.assert_allclose(sp.flat_log_bounds()[1], np.log([10.0, 10.0, 100.0]), rtol=1e-15)


def test_bounds_not_a_pair_or_of_the_wrong_joint_count_are_refused_saying_what_is_expected():
    """[bounds] k = [lo, hi] exactly: three numbers are refused (not read as the first two), and a
    per-joint bound of the wrong length names the joint count (2 for k1, a per-joint gain)."""
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError, match=r"^\[bounds\] k1 = \[10.0, 2000.0, 5.0\]: expected \[lo, hi\]"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [10.0, 2000.0, 5.0]})
    with pytest.raises(hj.ConfigError, match=r"^\[bounds\] k1 = \[\[1.0, 2.0, 3.0\], 1000.0\]: each bound must be a "
                                             r"number or 2 per-joint numbers$"):
        make_space(cfg, "C1", keys=["k1"], bounds={"k1": [[1.0, 2.0, 3.0], 1000.0]})


def test_apply_keeps_the_params_dtype_whatever_thetas():
    """A float64 theta applied to float32 Params (an evaluation in another dtype) gives float32
    gains, as every other leaf: the tuned gains rounded, not a float64 leaf among float32 ones."""
    cfg = hj.default_config()
    sp = make_space(cfg, "C1", keys=["k1", "G_W2"])
    params = cfg.params("C1", dtype=jnp.float32)
    theta = {k: jnp.full(np.shape(sp.init[k]), 0.1, jnp.float64) for k in sp.keys}
    p = sp.apply(params, theta)
    for k in sp.keys:
        got = getattr(p.gains, k)
        assert got.dtype == jnp.float32 and got.shape == getattr(params.gains, k).shape, k
        np.testing.assert_array_equal(got, np.asarray(sp.gains(theta)[k]).astype(np.float32), err_msg=k)
