"""Force capacity along the reference (hydrojax.capacity): the required torque is
the true plant's inverse dynamics, the limits are the actuator torque at the
pressure bounds, and the windowed maximum is the maximum of the pointwise ratio."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import capacity as cap
from hydrojax import plant as pl
from hydrojax.scenario import command

CASES = [("two_link", pl.TwoLinkArm()), ("one_link", pl.OneLinkArm())]


def _params(name):
    return hj.default_config(name).params("C1")


@pytest.mark.parametrize("name, arm", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("t", [0.3, 2.7, 13.1])
def test_required_torque_makes_the_plant_follow_the_reference(name, arm, t):
    """On q = q_d, qdot = qd_d with chamber pressures giving Tc = Tc_req, the
    plant's own vector field accelerates exactly as the reference does; with the
    disturbance's phases nonzero, as the robustness distribution draws them, and a frequency
    of its own per joint, not 1 rad/s (where sin(w t + phase) and sin(w (t + phase)) agree)."""
    p = _params(name)
    p = dataclasses.replace(p, scenario=dataclasses.replace(p.scenario, fd_phase=jnp.asarray([0.7, 2.1][:arm.n]),
                                                            fd_freq=jnp.asarray([1.7, 0.6][:arm.n])))
    c = command(p.scenario, jnp.asarray(t))
    tau = cap.required_torque(arm, p.plant, p.scenario, t)
    _, H = arm.geometry(p.plant, c.q)
    Pb = 0.4 * p.plant.Ps * jnp.ones_like(c.q)
    Pa = (tau / H + p.plant.Ab * Pb) / p.plant.Aa
    x = pl.PlantState(q=c.q, qdot=c.qd, Pa=Pa, Pb=Pb)
    dx, _ = pl.plant_derivative(arm, p.plant, p.scenario, x, jnp.zeros_like(c.q), t)
    np.testing.assert_allclose(dx.qdot, c.qdd, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(c.qdd))))
    np.testing.assert_allclose(dx.q, c.qd, rtol=0, atol=0)


@pytest.mark.parametrize("name, arm", CASES, ids=[c[0] for c in CASES])
def test_at_rest_the_required_torque_is_the_balanced_start(name, arm):
    """No motion, no disturbance: Tc_req is gravity, which the balanced initial
    pressures of MODEL.md 1.7 supply, plus the unmodelled torque at rest (its
    c4 q2 term on link 2)."""
    p = _params(name)
    sc = dataclasses.replace(p.scenario, cmd_amp=0.0 * p.scenario.cmd_amp, fd_amp=0.0 * p.scenario.fd_amp)
    q = command(sc, jnp.asarray(1.0)).q
    tau = cap.required_torque(arm, p.plant, sc, 1.0)
    Pa, Pb = pl.balanced_pressures(arm, p.plant, q)
    _, H = arm.geometry(p.plant, q)
    fe = arm.unmodelled_torque(sc.Fe_coef, q, jnp.zeros_like(q))
    np.testing.assert_allclose(tau, H * (p.plant.Aa * Pa - p.plant.Ab * Pb) + fe, rtol=1e-12)
    lo, hi = cap.torque_limits(arm, p.plant, q)
    np.testing.assert_allclose(cap.capacity_ratio(arm, p.plant, sc, 1.0),
                               np.where(tau > 0, tau / hi, tau / lo), rtol=1e-14)


def test_limits_are_the_torque_at_the_pressure_bounds_and_the_ratio_reaches_one_there():
    arm, p = pl.TwoLinkArm(), _params("two_link")
    p = dataclasses.replace(p, plant=dataclasses.replace(p.plant, Pr=jnp.asarray(2e5)))  # MODEL.md's 0 hides Pr
    q = jnp.asarray([0.9, 0.4])
    _, H = arm.geometry(p.plant, q)
    lo, hi = cap.torque_limits(arm, p.plant, q)
    P = p.plant
    np.testing.assert_allclose(hi, H * (P.Aa * P.Ps - P.Ab * P.Pr), rtol=1e-14)
    np.testing.assert_allclose(lo, H * (P.Aa * P.Pr - P.Ab * P.Ps), rtol=1e-14)
    assert np.all(np.asarray(lo) < 0) and np.all(np.asarray(hi) > 0)
    # past the mounting's dead point (q1 + theta0 > pi) link 1's moment arm is negative: the
    # pressure bounds' torques change places, and (lo, hi) is still (the lower, the upper)
    q_over = jnp.asarray([3.0, 0.4])
    H_over = np.asarray(arm.geometry(P, q_over)[1])
    assert H_over[0] < 0
    lo_o, hi_o = cap.torque_limits(arm, P, q_over)
    np.testing.assert_allclose(lo_o[0], H_over[0] * (P.Aa[0] * P.Ps - P.Ab[0] * P.Pr), rtol=1e-14)
    np.testing.assert_allclose(hi_o[0], H_over[0] * (P.Aa[0] * P.Pr - P.Ab[0] * P.Ps), rtol=1e-14)
    assert float(lo_o[0]) < 0 < float(hi_o[0])
    # a disturbance that asks exactly the upper limit at t: ratio 1 on that joint
    t = 2.0
    sc0 = dataclasses.replace(p.scenario, fd_amp=0.0 * p.scenario.fd_amp)
    tau0 = cap.required_torque(arm, P, sc0, t)
    lo_t, hi_t = cap.torque_limits(arm, P, command(sc0, jnp.asarray(t)).q)
    s = jnp.sin(p.scenario.fd_freq * t + p.scenario.fd_phase)
    sc1 = dataclasses.replace(sc0, fd_amp=(hi_t - tau0) / s)
    np.testing.assert_allclose(cap.capacity_ratio(arm, P, sc1, t), [1.0, 1.0], rtol=1e-12)


def test_window_maximum_is_the_pointwise_maximum_and_vmaps():
    p = _params("two_link")
    arm = pl.TwoLinkArm()
    got = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 10.0, 10.5, 0.01)
    ts = 10.0 + 0.01 * np.arange(51)
    want = np.max([np.asarray(cap.capacity_ratio(arm, p.plant, p.scenario, t)) for t in ts], axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-14)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), p)
    b = jax.vmap(lambda q: cap.max_capacity_ratio(q.plant, q.scenario, "two_link", 10.0, 10.5, 0.01))(batch)
    np.testing.assert_allclose(b, np.stack([got, got]), rtol=1e-14)
    with pytest.raises(ValueError, match="t_from = 5.0, t_to = 1.0"):
        cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 5.0, 1.0)
    for dt in (0.0, -0.01):  # a grid that does not advance is refused, not looped over
        with pytest.raises(ValueError, match=rf"dt = {dt}: need 0 <= t_from <= t_to and dt > 0"):
            cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 1.0, 2.0, dt)


def test_one_program_serves_every_window_and_the_grid_ends_at_t_to():
    """The window is data: windows of 1, 255, 256, 257 and 513 points (across the 256-point
    chunks the loop takes) and other start times run one compiled program, and each is the
    maximum over its own grid only, though the last chunk evaluates points past t_to.  The
    ratios rise over these windows (the reference's acceleration grows from 3.5 s to 4.5 s),
    so a point past t_to would raise the maximum."""
    p = _params("two_link")
    arm = pl.TwoLinkArm()
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, 1.1 * a]), p)
    ratio_at = jax.jit(lambda q, ts: jax.vmap(lambda t: cap.capacity_ratio(arm, q.plant, q.scenario, t))(ts))
    before = cap._batched_max._cache_size()
    for t_from, n_pts in [(3.5, 1), (3.5, 255), (3.5, 256), (3.5, 257), (3.25, 513)]:
        dt = 0.002
        t_to = t_from + dt * (n_pts - 1)
        got = cap.window_ratios(batch.plant, batch.scenario, "two_link", t_from, t_to, dt)
        ts = t_from + dt * np.arange(n_pts)
        for i in range(2):
            q = jax.tree_util.tree_map(lambda a: a[i], batch)
            pointwise = np.asarray(ratio_at(q, jnp.asarray(np.append(ts, t_to + dt))))
            np.testing.assert_allclose(got[i], pointwise[:-1].max(axis=0), rtol=1e-14)
            if n_pts % cap._TIME_CHUNK:  # the first point past the grid, in the last chunk, would change it
                assert np.any(pointwise[-1] > pointwise[:-1].max(axis=0))
    assert cap._batched_max._cache_size() <= before + 1


def test_batches_run_in_padded_chunks_and_each_row_keeps_its_own_maximum():
    """A batch goes 256 realizations a call (bounded memory), the last call padded to a power
    of two: every size from 1 to past a chunk gives each realization its own maximum, the
    same bits as one unpadded call over the whole batch, from a few compiled programs."""
    p = _params("two_link")
    n = 300
    scale = jnp.linspace(0.5, 1.5, n)
    plant = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), p.plant)
    scen = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), p.scenario)
    scen = dataclasses.replace(scen, fd_amp=scale[:, None] * p.scenario.fd_amp)  # each row its own disturbance
    window = (10.0, 10.5, 0.01)
    whole = np.asarray(cap._batched_max("two_link", plant, scen, window[0], window[2], 51))
    assert np.unique(whole[:, 0]).size == n  # the rows differ, so a row shifted by the padding shows
    before = cap._batched_max._cache_size()
    for size in (1, 3, 9, 256, 257, n):
        rows = np.arange(n - size, n)
        sub = jax.tree_util.tree_map(lambda a: a[rows], (plant, scen))
        got = np.asarray(cap.window_ratios(*sub, "two_link", *window))
        np.testing.assert_array_equal(got, whole[rows], err_msg=f"{size} realizations")
    assert cap._batched_max._cache_size() <= before + 4  # chunks of 8, 16, 64 and 256 rows
    np.testing.assert_array_equal(cap._chunk_rows(256, 300), np.r_[np.arange(256, 300), np.full(20, 299)])


def test_late_window_batch_is_the_per_realization_maximum():
    p = _params("two_link")
    sc2 = dataclasses.replace(p.scenario, fd_amp=1.3 * p.scenario.fd_amp)
    plant = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), p.plant)
    scen = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), p.scenario, sc2)
    got = cap.late_window_ratios(plant, scen, "two_link", 1.0, 0.01)
    for i, sc in enumerate((p.scenario, sc2)):
        np.testing.assert_array_equal(got[i], cap.max_capacity_ratio(p.plant, sc, "two_link", 0.5, 1.0, 0.01))
    assert np.all(np.asarray(got[1]) > np.asarray(got[0]))  # a larger disturbance asks more of both joints


def test_within_capacity_means_every_joint_known_at_or_below_one():
    """The sweep's and the tuner's 'within capacity' share this one rule: a NaN ratio is
    not known to be within, so it is not counted there."""
    r = np.array([[0.5, 1.0], [1.01, 0.2], [np.nan, 0.1], [0.3, 0.9]])
    np.testing.assert_array_equal(cap.beyond_capacity(r), [False, True, True, False])


def test_a_negative_required_torque_is_judged_against_the_lower_limit():
    """The actuator's range is asymmetric (Aa Pr - Ab Ps is not -(Aa Ps - Ab Pr)): a torque
    asked in the negative direction is a share of the lower limit, not of the upper one."""
    arm, p = pl.TwoLinkArm(), _params("two_link")
    P, t = p.plant, 2.0
    sc0 = dataclasses.replace(p.scenario, fd_amp=0.0 * p.scenario.fd_amp)
    tau0 = cap.required_torque(arm, P, sc0, t)
    lo_t, hi_t = cap.torque_limits(arm, P, command(sc0, jnp.asarray(t)).q)
    assert abs(float(lo_t[0])) < 0.6 * float(hi_t[0])  # link 1 pulls with half what it pushes: the limits differ
    s = jnp.sin(p.scenario.fd_freq * t + p.scenario.fd_phase)
    for share in (1.0, 0.5):  # a disturbance that asks share x the lower limit at t
        sc1 = dataclasses.replace(sc0, fd_amp=(share * lo_t - tau0) / s)
        np.testing.assert_allclose(cap.required_torque(arm, P, sc1, t), share * lo_t, rtol=1e-12)
        np.testing.assert_allclose(cap.capacity_ratio(arm, P, sc1, t), [share, share], rtol=1e-12)


def test_the_late_window_includes_its_first_point_half_the_horizon():
    """late_window_ratios is over [T/2, T] with both ends on the grid (rms_e1_late's window):
    on the two-point grid T/2, T with the larger ratio at T/2, that one is the maximum."""
    p = _params("two_link")
    arm = pl.TwoLinkArm()
    r_half = np.asarray(cap.capacity_ratio(arm, p.plant, p.scenario, 2.0))
    r_end = np.asarray(cap.capacity_ratio(arm, p.plant, p.scenario, 4.0))
    assert np.all(r_half > r_end)  # so a window without its first point would show
    batch = jax.tree_util.tree_map(lambda a: a[None], p)
    got = cap.late_window_ratios(batch.plant, batch.scenario, "two_link", 4.0, dt=2.0)
    np.testing.assert_allclose(got[0], r_half, rtol=1e-14)


def test_a_one_point_window_is_the_ratio_there():
    """t_from = t_to is a window of one grid point (0 <= t_from <= t_to), not an error."""
    p = hj.default_config().params("C1")
    got = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 2.0, 2.0)
    np.testing.assert_allclose(got, cap.capacity_ratio(pl.TwoLinkArm(), p.plant, p.scenario, 2.0), rtol=1e-14)
    # the window may start at t = 0 (0 <= t_from): the ratio at the start
    got0 = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 0.0, 0.0)
    np.testing.assert_allclose(got0, cap.capacity_ratio(pl.TwoLinkArm(), p.plant, p.scenario, 0.0), rtol=1e-14)


def test_a_window_that_is_a_whole_number_of_grid_steps_keeps_its_end_point():
    """(0.3 - 0.1) / 0.2 is 0.9999999999999999 in floating point: the grid is still 0.1,
    0.3 (the end point kept), and here the larger ratio is at the end."""
    p = hj.default_config().params("C1")
    arm = pl.TwoLinkArm()
    r = [np.asarray(cap.capacity_ratio(arm, p.plant, p.scenario, t)) for t in (0.1, 0.3)]
    assert (0.3 - 0.1) / 0.2 < 1 and np.all(r[1] > r[0])
    got = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 0.1, 0.3, 0.2)
    np.testing.assert_allclose(got, r[1], rtol=1e-14)


def test_a_float32_realization_keeps_its_precision_on_the_grid():
    """The grid and the running maximum take the plant's dtype: a float32 realization gives
    float32 ratios (the maximum over float32 grid points, within float32 of float64's)."""
    p64 = hj.default_config().params("C1")
    p32 = hj.default_config().params("C1", dtype=jnp.float32)
    got = cap.max_capacity_ratio(p32.plant, p32.scenario, "two_link", 1.0, 1.5, 0.1)
    assert got.dtype == jnp.float32
    want = cap.max_capacity_ratio(p64.plant, p64.scenario, "two_link", 1.0, 1.5, 0.1)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5)


def test_a_window_that_is_no_whole_number_of_steps_stops_at_the_last_point_inside():
    """[1.0, 1.27] on dt = 0.1 is the grid 1.0, 1.1, 1.2 (<= t_to): not rounded up to 1.3,
    where the ratio is larger on both joints."""
    p = hj.default_config().params("C1")
    arm = pl.TwoLinkArm()
    r = [np.asarray(cap.capacity_ratio(arm, p.plant, p.scenario, 1.0 + 0.1 * i)) for i in range(4)]
    inside = np.max(r[:3], axis=0)
    assert np.all(r[3] > inside)  # so a grid with 1.3 would show
    got = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 1.0, 1.27, 0.1)
    np.testing.assert_allclose(got, inside, rtol=1e-14)


def test_every_window_function_defaults_to_the_same_millisecond_grid():
    """max_capacity_ratio, window_ratios and late_window_ratios share dt = 1e-3 s when none is
    given (the sweep's and the tuner's screens call them without one): on windows whose end is
    on the millisecond grid only, with the ratio still rising there, a coarser default shows."""
    p = hj.default_config().params("C1")
    batch = jax.tree_util.tree_map(lambda a: a[None], p)
    fine = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 1.0, 1.013, 1e-3)
    coarse = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 1.0, 1.013, 1e-2)
    assert np.all(np.asarray(fine) > np.asarray(coarse))  # the guard: 1.013 is on the fine grid only
    np.testing.assert_array_equal(cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 1.0, 1.013), fine)
    np.testing.assert_allclose(cap.window_ratios(batch.plant, batch.scenario, "two_link", 1.0, 1.013)[0], fine,
                               rtol=1e-14)
    late = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 0.013, 0.026, 1e-3)
    assert np.all(np.asarray(late) > np.asarray(cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 0.013,
                                                                        0.026, 1e-2)))
    np.testing.assert_allclose(cap.late_window_ratios(batch.plant, batch.scenario, "two_link", 0.026)[0], late,
                               rtol=1e-14)
