"""The closed loop (MODEL.md sec. 4) as a JAX program: jit = eager, vmap = loop,
float32 against float64, determinism of the noise, gradients against finite
differences, failure flagging, metrics accumulated every step, and the 1-joint arm.

Compiles are the cost here (~10-20 s each on this machine), so every test
reuses a few module-level static configurations:
  SHORT  noise on, 0.02 s, records every 10 steps  (jit(run) and run_batch, batch 3)
  GOLD   noise off, 0.1 s, records every 10 steps  (the golden case; shared with test_golden)
and one jitted step of SHORT without records (_jstep) for every test that steps by hand.
"""
import dataclasses
import math
from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import closed_loop as cl
from hydrojax import valve
from hydrojax.plant import chamber_volumes, get_arm
from hydrojax.scenario import counter_normals, draw_noise

BASE = hj.default_config()
SHORT_CFG = BASE.with_sim(duration=0.02, record_every=10)
SHORT = SHORT_CFG.sim_config()
GOLD_CFG = BASE.with_sim(duration=0.1, noise=False, record_every=10)
P1 = SHORT_CFG.params("C1")
# Two other realizations of C1 (perturbed plant, other gains), so that vmap == loop is
# checked with every realization's parameters its own, not only its key.
P_B = dataclasses.replace(P1, plant=dataclasses.replace(P1.plant, beta=1.2 * P1.plant.beta),
                          gains=dataclasses.replace(P1.gains, k1=1.5 * P1.gains.k1))
P_C = dataclasses.replace(P1, plant=dataclasses.replace(P1.plant, JL=2.0 * P1.plant.JL),
                          gains=dataclasses.replace(P1.gains, wo1=0.8 * P1.gains.wo1))
# Started on the command: the paper's start (q2 0.3 rad off) holds both valve inputs at
# their limit for SHORT's whole 0.02 s, where the plant sees +-10 V whatever the control
# law computes; from here the inputs stay inside the limits and the plant follows them.
P_D = dataclasses.replace(P1, scenario=dataclasses.replace(P1.scenario, q0=jnp.asarray([1.05, 0.5])))


@jax.jit
def _jrun(params, key):
    return cl.run(params, SHORT, key)


SHORT_NOREC = dataclasses.replace(SHORT, record=False)


@jax.jit
def _jstep(params, key, carry):
    """One step of SHORT without records: ONE compiled program for every test that steps by hand."""
    return cl.step(params, SHORT_NOREC, key, carry)


def _keys(*seeds):
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


def _compare_once(cfg):
    """C1, C2, C3 on one key in ONE jit(vmap(run)) (run_batch compiles init, advance and
    finish separately: three compiles where one does)."""
    sim = cfg.sim_config()
    pb = hj.stack_params([cfg.params(c) for c in ("C1", "C2", "C3")])
    key = jax.random.PRNGKey(int(cfg.sim["seed"]))
    res = jax.device_get(jax.jit(jax.vmap(lambda p, k: cl.run(p, sim, k)))(pb, jnp.stack([key] * 3)))
    return {c: (_realization(res.records, i),
                hj.result_metrics(res, sim, i)) for i, c in enumerate(("C1", "C2", "C3"))}


def _realization(tree, i):
    """Realization (or batch entry) i of a batched pytree, as numpy leaves."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], tree)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def single_runs():
    """jit(run) of P1 for seeds 0, 1, 2 and seed 0 a second time; then P_B on seed 1,
    P_C on seed 2 and P_D on seed 3 (the batch's realizations 1, 2 and 3); P_D on seed 4."""
    runs = [jax.device_get(_jrun(P1, jax.random.PRNGKey(s))) for s in (0, 1, 2, 0)]
    runs += [jax.device_get(_jrun(P_B, jax.random.PRNGKey(1))), jax.device_get(_jrun(P_C, jax.random.PRNGKey(2)))]
    runs += [jax.device_get(_jrun(P_D, jax.random.PRNGKey(s))) for s in (3, 4)]
    return runs


@pytest.fixture(scope="module")
def batch_run():
    """run_batch (vmap) of C1 with parameters P1, P_B, P_C, P_D on seeds 0, 1, 2, 3."""
    pb = hj.stack_params([P1, P_B, P_C, P_D])
    return hj.run_batch(pb, SHORT, _keys(0, 1, 2, 3))


# --------------------------------------------------------------------------
# program transformations
# --------------------------------------------------------------------------

# Relative tolerance (to each field's largest magnitude) for two programs that compute
# the same arithmetic with different rounding (jit fuses and contracts, eager does not).
# In the paper's start-up the force-level adaptation loop chatters from step to step
# (F3hat alternates between about -1e5 and -3e5 within the first millisecond), which
# amplifies last-bit differences in F3hat and what it feeds; measured jit - eager after
# 10 steps (two noise generators): tau <= 5e-9, zhat3 <= 4e-8, zhate3 <= 1.1e-7,
# F3hat <= 1.6e-5; every other field <= 6e-15.
CHATTER_TOL = {"tau": 1e-7, "zhat3": 1e-6, "zhate3": 2e-6, "F3hat": 3e-4}
# vmap - loop, the same jitted arithmetic batched (measured over the four realizations:
# F3hat 2.7e-7, zhat3 7.9e-9, zhate3 6.2e-9, tau 8.1e-12, every other field <= 1.8e-15).
VMAP_TOL = {"tau": 1e-10, "zhat3": 1e-7, "zhate3": 1e-7, "F3hat": 3e-6}


def test_jit_equals_eager(single_runs):
    """10 eager steps (jax.disable_jit) against the jitted run: the records at
    k = 0 and k = 10 (stage-1 values of x_0, x_10) agree to rounding."""
    eager_cfg = dataclasses.replace(SHORT, n_steps=10, record_every=1)
    with jax.disable_jit():
        eager = cl.run(P1, eager_cfg, jax.random.PRNGKey(0))
    jitted = single_runs[0].records
    assert eager.records["q"].shape == (11, 2)
    for name in hj.RECORD_FIELDS:
        e = np.asarray(eager.records[name])[[0, 10]]
        j = np.asarray(jitted[name])[[0, 1]]
        scale = max(np.abs(j).max(), 1e-300)
        tol = CHATTER_TOL.get(name, 1e-13)
        np.testing.assert_allclose(e, j, rtol=0, atol=tol * scale, err_msg=name)
    # the plant states agree bitwise or to the last bits
    np.testing.assert_allclose(np.asarray(eager.final.plant.Pa), np.asarray(jitted["Pa"][1]), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(eager.final.plant.q), np.asarray(jitted["q"][1]), rtol=1e-15)
    _check_metrics_against_records(eager, eager_cfg)


def _check_metrics_against_records(res, cfg):
    """Metrics are accumulated per step; with record_every = 1 the records hold every
    x_k (k = 0..N) and every applied input (k = 0..N-1), so they can be recomputed."""
    rec = {k: np.asarray(v) for k, v in res.records.items()}
    N = cfg.n_steps
    e1 = rec["e1"]
    np.testing.assert_allclose(rec["t"], np.arange(N + 1) * cfg.dt, rtol=1e-15)
    np.testing.assert_allclose(e1, rec["q"] - rec["q_d"], rtol=0, atol=0)
    m = res.metrics
    np.testing.assert_allclose(np.asarray(m.sum_e2), (e1 ** 2).sum(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m.sum_e2_late), (e1[cfg.k_late:] ** 2).sum(0), rtol=1e-12)
    tau, usat = rec["tau"][:N], rec["usat"][:N]
    np.testing.assert_array_equal(np.asarray(m.sat_count), (usat != tau).sum(0))
    np.testing.assert_allclose(np.asarray(m.max_tau), np.abs(tau).max(0), rtol=1e-15)
    assert float(m.p_min) == min(rec["Pa"].min(), rec["Pb"].min())
    assert float(m.p_max) == max(rec["Pa"].max(), rec["Pb"].max())
    s = m.summary(cfg)
    np.testing.assert_allclose(np.asarray(s["rms_e1"]), np.sqrt((e1 ** 2).mean(0)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(s["rms_e1_late"]), np.sqrt((e1[cfg.k_late:] ** 2).mean(0)), rtol=1e-12)
    assert np.all(np.asarray(s["sat_fraction"]) == (usat != tau).mean(0))
    # every metric in the run's precision (int32 / N alone is float32 in JAX, even in a float64 run)
    assert {k: np.asarray(v).dtype for k, v in s.items()} == {k: rec["q"].dtype for k in s}
    m7 = m._replace(sat_count=jnp.asarray([3993, 7], jnp.int32))  # 3993 / 25000 is no float32
    np.testing.assert_allclose(np.asarray(m7.summary(dataclasses.replace(cfg, n_steps=25000))["sat_fraction"]),
                               np.array([3993, 7]) / 25000, rtol=1e-15)  # float32: 7.4e-8 off


def test_vmap_over_realizations_equals_a_python_loop(single_runs, batch_run):
    """Each realization of the vmapped batch (its own parameters and key) is its own jit(run)."""
    for i, one in enumerate([single_runs[0], single_runs[4], single_runs[5], single_runs[6]]):
        for name in hj.RECORD_FIELDS:
            a, b = np.asarray(batch_run.records[name][i]), np.asarray(one.records[name])
            scale = max(np.abs(b).max(), 1e-300)
            tol = VMAP_TOL.get(name, 1e-14)
            np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale, err_msg=f"{name} seed {i}")
        for a, b in zip(jax.tree_util.tree_leaves(batch_run.final.plant), jax.tree_util.tree_leaves(one.final.plant)):
            a, b = np.asarray(a)[i], np.asarray(b)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-14 * max(np.abs(b).max(), 1e-300))
        assert bool(batch_run.health.alive[i]) and bool(one.health.alive)
    # the comparison has teeth: the three realizations' parameters move the trajectory
    # far beyond these tolerances (P_B against P1 on the same seed)
    d = np.abs(np.asarray(single_runs[4].records["zhat2"]) - np.asarray(single_runs[1].records["zhat2"])).max()
    assert d > 1e-3 * np.abs(np.asarray(single_runs[1].records["zhat2"])).max(), d


def test_same_seed_is_bitwise_reproducible(single_runs):
    """The same executable twice, and a fresh trace of the same run (which would differ if
    anything drawn while tracing, not from the key, entered the program).  The fresh function
    has _jrun's name, so a program identical to _jrun's is read back from the tests' XLA
    compilation cache (tests/conftest.py) instead of compiled again; a program that differed
    would miss the cache, be compiled, and its run would differ."""
    assert _leaves_equal(single_runs[0], single_runs[3])

    def _jrun(params, key):
        return cl.run(params, SHORT, key)

    fresh = jax.jit(_jrun)
    assert _leaves_equal(single_runs[0], jax.device_get(fresh(P1, jax.random.PRNGKey(0))))


def test_different_seeds_draw_different_noise(single_runs):
    r0, r1 = single_runs[0].records, single_runs[1].records
    # the controller sees the noise at once: the first computed input differs ...
    assert np.all(r0["tau"][0] != r1["tau"][0])
    # ... and so do its estimates
    assert np.abs(r0["zhat2"][1:] - r1["zhat2"][1:]).max() > 1e-6
    # but the plant starts at the same (noise-free) state
    np.testing.assert_array_equal(r0["q"][0], r1["q"][0])
    # From the paper's start both valve inputs sit at their limit throughout, so the true
    # trajectory is the same for every seed; started on the command (P_D), the inputs act
    # inside their limits and the true trajectory follows the noise (3.3e-5 rad apart).
    assert np.all(np.abs(r0["usat"]) == 10.0)
    np.testing.assert_array_equal(r0["q"], r1["q"])
    d0, d1 = single_runs[6].records, single_runs[7].records
    assert np.all(np.abs(d0["usat"]) < 10.0) and np.array_equal(d0["usat"], d0["tau"])
    assert np.abs(d0["q"] - d1["q"]).max() > 1e-6


def test_noise_depends_only_on_key_and_step():
    sc = P1.scenario
    key = jax.random.PRNGKey(3)
    a = draw_noise(sc, key, jnp.int32(7), 2, jnp.float64)
    # the same (key, k) inside a jitted batch of steps and keys: step 7's draw, whatever
    # else the batch holds (a draw that read anything but (key, k) would differ here)
    ks = jnp.arange(5, 10, dtype=jnp.int32)
    batch = jax.jit(jax.vmap(lambda k, kk: draw_noise(sc, kk, k, 2, jnp.float64)))(
        ks, jnp.stack([key] * 5))
    b = _realization(batch, 2)
    c = draw_noise(sc, key, jnp.int32(8), 2, jnp.float64)
    assert _leaves_equal(a, b)
    assert np.all(np.asarray(a.q) != np.asarray(c.q))
    other = draw_noise(sc, jax.random.PRNGKey(4), jnp.int32(7), 2, jnp.float64)
    assert np.all(np.asarray(a.q) != np.asarray(other.q))


@pytest.mark.parametrize("key", [jax.random.PRNGKey(3), jax.random.split(jax.random.PRNGKey(0), 5)[4]],
                         ids=["seed3", "split"])
def test_noise_statistics(key):
    """MODEL.md 1.8: sigma_q = 2e-5 rad, sigma_P = 2e4 Pa, zero-mean Gaussian, independent
    between channels, joints, steps and keys (the draw is a counter-based hash of (key, k))."""
    sc = P1.scenario
    N = 20000
    ks = jnp.arange(N, dtype=jnp.int32)
    draw = jax.jit(jax.vmap(lambda k, key: draw_noise(sc, key, k, 2, jnp.float64), in_axes=(0, None)))
    z = draw(ks, key)
    chans = {f"{f}{j}": np.asarray(getattr(z, f))[:, j] / (2e-5 if f == "q" else 2e4)
             for f in ("q", "Pa", "Pb") for j in range(2)}  # every pair, both chambers of a joint included
    se = 1 / math.sqrt(N)
    for name, x in chans.items():
        assert abs(x.mean()) < 4.5 * se, name
        assert abs(x.std() - 1) < 4.5 * se * math.sqrt(0.5), name
        # Gaussian shape: tail mass beyond 2 sigma (4.55 %) and kurtosis 3
        assert abs(np.mean(np.abs(x) > 2) - 0.0455) < 4.5 * math.sqrt(0.0455 * 0.9545 / N), name
        assert abs(np.mean(x ** 4) - 3) < 4.5 * math.sqrt(96 / N), name
        for lag in (1, 2, 10):
            assert abs(np.corrcoef(x[lag:], x[:-lag])[0, 1]) < 4.5 * se, (name, lag)
    names = list(chans)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert abs(np.corrcoef(chans[names[i]], chans[names[j]])[0, 1]) < 4.5 * se, (names[i], names[j])
    # a neighbouring key draws an independent sequence
    other = key + jnp.asarray(1, key.dtype)
    zo = np.asarray(draw(ks, other).q)[:, 0] / 2e-5
    assert abs(np.corrcoef(chans["q0"], zo)[0, 1]) < 4.5 * se


def test_printed_saturation_law_is_inert_from_rest_and_diverges_from_e0():
    """MODEL.md 2.7's printed law ("paper"): esat(0) = 0 sits in its dead zone (esat' = 0 for
    |esat| < e0), so the run is bitwise the "off" run, not NaN after 15 ms as 2.7 says;
    started on |esat| = e0 its stiff outer branch does blow up, within 20 ms."""
    from hydrojax._pytree import replace
    from hydrojax.controllers import ControllerOptions

    key = jax.random.PRNGKey(0)
    cfgs = {m: SHORT_CFG.sim_config(record=False, controller=ControllerOptions(esat_mode=m)) for m in ("paper", "off")}
    # both starts in one batch (one compile per law): from rest (x_0, esat = 0) and on |esat| = e0
    x0 = cl.init_state(P1, cfgs["paper"], key)
    assert np.all(np.asarray(x0.ctrl.esat) == 0.0)
    x0s = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), x0,
                                 replace(x0, ctrl=replace(x0.ctrl, esat=jnp.asarray(P1.gains.e0))))
    paper, off = (jax.jit(jax.vmap(lambda x, c=c: cl.run(P1, c, key, x0=x)))(x0s) for c in cfgs.values())
    assert bool(paper.health.alive[0]) and _leaves_equal(_realization(paper.final, 0), _realization(off.final, 0))
    assert not bool(paper.health.alive[1]) and int(paper.health.reason[1]) == 1  # non-finite state
    assert 0 < int(paper.health.fail_step[1]) < 200


def test_encoder_noise_per_joint():
    """sigma_q is per joint: each joint's encoder noise is its own sigma times the same unit
    draw (a scalar in a config sets both), and a joint with sigma_q = 0 reads q exactly."""
    key, k = jax.random.PRNGKey(5), jnp.int32(11)
    both = hj.default_config().with_values({"scenario": {"sigma_q": 1e-4}}).params("C1").scenario
    assert np.asarray(both.sigma_q).tolist() == [1e-4, 1e-4]
    one = hj.default_config().with_values({"scenario": {"sigma_q": [0.0, 3e-4]}}).params("C1").scenario
    zb = np.asarray(draw_noise(both, key, k, 2, jnp.float64).q)
    zo = np.asarray(draw_noise(one, key, k, 2, jnp.float64).q)
    assert zo[0] == 0.0 and np.all(zb != 0.0)
    assert zo[1] == pytest.approx(3.0 * zb[1], rel=1e-15)


def test_step_zero_noise_initialises_the_controller(single_runs):
    """zhat3(0) = zeta3 of the step-0 measured pressures (sec. 2.2 and 1.8)."""
    sc, nom = P1.scenario, P1.nominal
    n = draw_noise(sc, jax.random.PRNGKey(0), jnp.int32(0), 2, jnp.float64)
    rec = single_runs[0].records
    Pa, Pb = rec["Pa"][0], rec["Pb"][0]
    expect = np.asarray(nom.Aa * (Pa + n.Pa) - nom.Ab * (Pb + n.Pb))
    np.testing.assert_allclose(rec["zhat3"][0], expect, rtol=0, atol=1e-12)  # a difference of ~1e3 N terms
    assert np.abs(rec["zhat3"][0] - np.asarray(nom.Aa * Pa - nom.Ab * Pb)).max() > 1.0


@pytest.fixture(scope="module")
def gold64():
    return hj.compare(GOLD_CFG)


def test_float32_within_tolerance_of_float64(gold64):
    """float32 has eps = 1.2e-7 and resolves 5 MPa only to 0.5 Pa; the saturated start-up
    amplifies rounding (golden README: up to 1e9 after 0.1 s, far less before). Over the first
    0.1 s float32 stays within 1e-5 rad of float64 in q (measured 2e-6 rad, 0.2 % of the
    tracking error scale of 1e-3 rad) and within 1e-3 relative in tau and zhat2 (measured 1e-4)."""
    r32 = _compare_once(GOLD_CFG.with_sim(dtype="float32"))
    for c in ("C1", "C2", "C3"):
        (a, m32), b = r32[c], gold64[c].records
        assert a["q"].dtype == np.float32 and b["q"].dtype == np.float64
        assert m32["finite"]
        assert np.abs(a["q"] - b["q"]).max() < 1e-5, c
        for f in ("tau", "zhat2"):
            rel = np.abs(a[f] - b[f]).max() / np.abs(b[f]).max()
            assert rel < 1e-3, (c, f, rel)
        assert np.abs(a["Pa"] - b["Pa"]).max() < 20.0  # Pa: 40 float32 ulps at 5 MPa
        # the difference is real float32 rounding, not a bitwise copy
        assert np.abs(a["q"] - b["q"]).max() > 0


def test_float32_with_the_noise_on_within_tolerance_of_float64(gold64):
    """The same check with the sensor noise on (every sweep's and tuning run's case): a float32
    run draws its noise in float32 from the same counter stream, so over 0.1 s it stays as
    close to float64 as without noise, and both differ from the noise-free run by far more."""
    cfg = GOLD_CFG.with_sim(noise=True)
    r32, r64 = _compare_once(cfg.with_sim(dtype="float32")), _compare_once(cfg)
    for c in ("C1", "C2", "C3"):
        (a, m32), (b, m64) = r32[c], r64[c]
        assert a["q"].dtype == np.float32 and m32["finite"] and m64["finite"]
        assert 0 < np.abs(a["q"] - b["q"]).max() < 1e-5, c
        for f in ("tau", "zhat2"):
            rel = np.abs(a[f] - b[f]).max() / np.abs(b[f]).max()
            assert rel < 1e-3, (c, f, rel)
        assert np.abs(a["Pa"] - b["Pa"]).max() < 2e3  # the measured pressures' noise (sigma_P 2e4 Pa) drives u
        # the noise is there: the noise-free run is 10x further off in the estimate (measured 30x)
        quiet = gold64[c].records["zhat2"]
        assert np.abs(b["zhat2"] - quiet).max() > 10 * np.abs(a["zhat2"] - b["zhat2"]).max(), c


def test_controller_starts_from_the_noisy_encoder_reading():
    """MODEL.md 1.8 / 2.2: zhat1(0) = q_m(0) = q(0) + n_q(0), the step-0 draw (the golden
    runs are noise-free, so they cannot tell a controller that reads the true q)."""
    key = jax.random.PRNGKey(0)
    x0 = cl.init_state(P1, SHORT, key)
    n0 = draw_noise(P1.scenario, key, jnp.int32(0), 2, jnp.float64)
    assert np.all(np.asarray(n0.q) != 0)
    np.testing.assert_array_equal(np.asarray(x0.ctrl.obs.zhat1), np.asarray(P1.scenario.q0 + n0.q))


def test_init_state_hands_both_hidden_layers_on():
    """init_state's V2 and V3 (each optional) become the networks' initial hidden-layer
    weights, each its own (the defaults are the quasi-random draw)."""
    key = jax.random.PRNGKey(0)
    x_def = cl.init_state(P1, SHORT, key)
    V2 = 0.5 * np.asarray(x_def.ctrl.nets.V2)[::-1]
    V3 = -0.25 * np.asarray(x_def.ctrl.nets.V3)[::-1]
    for kw in (dict(V2=V2), dict(V3=V3), dict(V2=V2, V3=V3)):
        nets = cl.init_state(P1, SHORT, key, **kw).ctrl.nets
        np.testing.assert_array_equal(np.asarray(nets.V2), kw.get("V2", np.asarray(x_def.ctrl.nets.V2)))
        np.testing.assert_array_equal(np.asarray(nets.V3), kw.get("V3", np.asarray(x_def.ctrl.nets.V3)))


def test_the_input_applied_at_t0_uses_the_step_zero_draw():
    """Step k's input is the law at x_k under step k's noise (sec. 1.8), which record 0 shows:
    a step reading the draw of k + 1 throughout is 6e-4 off here."""
    key = jax.random.PRNGKey(0)
    rec = _jrun(P1, key).records
    x0 = cl.init_state(P1, SHORT, key)
    n0 = draw_noise(P1.scenario, key, jnp.int32(0), 2, jnp.float64)
    _, aux = cl.vector_field(P1, SHORT, x0, jnp.asarray(0.0), n0)
    np.testing.assert_allclose(np.asarray(rec["tau"][0]), np.asarray(aux["tau"]), rtol=1e-12)


def test_step_is_rk4_of_the_vector_field_with_step_k_noise_in_every_stage():
    """MODEL.md 1.8 / 4: step k integrates the closed loop by classical RK4 with the
    measurement noise of draw k held over all four stages, then the post-step operations.
    Checked from x_5 (after five steps) against RK4 written out here.  (The steps are the shared
    _jstep; RK4 by hand is one program, vmapped over the three stage-noise choices.)"""
    key = jax.random.PRNGKey(4)
    sim = SHORT_NOREC
    carry = cl.init_carry(P1, sim, key)
    for _ in range(5):
        carry = _jstep(P1, key, carry)
    assert int(carry.k) == 5 and bool(carry.health.alive)
    x, k, dt = carry.x, 5, sim.dt
    t = jnp.asarray(k * dt)

    def by_hand(noises):
        f = lambda y, tt, n: cl.vector_field(P1, sim, y, tt, n)[0]  # noqa: E731
        ax = lambda a, d: jax.tree_util.tree_map(lambda xi, di: xi + a * di, x, d)  # noqa: E731
        d1 = f(x, t, noises[0])
        d2 = f(ax(0.5 * dt, d1), t + 0.5 * dt, noises[1])
        d3 = f(ax(0.5 * dt, d2), t + 0.5 * dt, noises[2])
        d4 = f(ax(dt, d3), t + dt, noises[3])
        y = jax.tree_util.tree_map(lambda xi, a, b, c, d: xi + (dt / 6.0) * (((a + 2 * b) + 2 * c) + d),
                                   x, d1, d2, d3, d4)
        return cl._post_step(P1, sim, y)

    nk = draw_noise(P1.scenario, key, jnp.int32(k), 2, jnp.float64)
    got = _jstep(P1, key, carry).x
    # stages 2-4 under draw k (the law), none, or draw k + 1 (the teeth below): one batch
    zero = jax.tree_util.tree_map(jnp.zeros_like, nk)
    nk1 = draw_noise(P1.scenario, key, jnp.int32(k + 1), 2, jnp.float64)
    later = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), nk, zero, nk1)
    hand = jax.jit(jax.vmap(lambda n: by_hand([nk, n, n, n])))(later)
    want = _realization(hand, 0)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(np.abs(b).max(), 1e-300),
                                   err_msg=jax.tree_util.keystr(path))
    # teeth: the noise of draw k + 1, or none, in stages 2-4 moves the step far more
    for i in (1, 2):
        alt = _realization(hand, i)
        dev = max(np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(np.asarray(b)).max(), 1e-300)
                  for a, b in zip(jax.tree_util.tree_leaves(alt), jax.tree_util.tree_leaves(want)))
        assert dev > 1e-9, dev


def test_post_step_clips_both_chambers_to_the_pressure_limits():
    """MODEL.md 1.3: after each step Pa and Pb are clipped to [Pr, Ps] (relief and tank);
    a chamber inside the limits is untouched; `pressure_limits = False` clips nothing."""
    from hydrojax._pytree import replace
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    Pa, Pb = jnp.array([5.3e6, -2e5]), jnp.array([-1e4, 5e6 + 1.0])
    x = replace(x0, plant=replace(x0.plant, Pa=Pa, Pb=Pb))
    y = cl._post_step(P1, SHORT, x)
    np.testing.assert_array_equal(np.asarray(y.plant.Pa), [5e6, 0.0])
    np.testing.assert_array_equal(np.asarray(y.plant.Pb), [0.0, 5e6])
    inside = replace(x0, plant=replace(x0.plant, Pa=jnp.array([1e6, 4.9e6]), Pb=jnp.array([3e6, 1.0])))
    np.testing.assert_array_equal(np.asarray(cl._post_step(P1, SHORT, inside).plant.Pb), [3e6, 1.0])
    off = cl._post_step(P1, dataclasses.replace(SHORT, pressure_limits=False), x)
    np.testing.assert_array_equal(np.asarray(off.plant.Pb), np.asarray(Pb))


def test_without_the_pressure_limits_the_paper_run_leaves_them_at_3_9_ms(gold64):
    """The README's account of `pressure_limits = false` (C1, the paper's scenario, noise
    off): a chamber leaves [Pr, Ps] at 3.9 ms, where the health check flags the run
    (reason 2) and freezes it, so no recorded pressure is beyond the check's tolerance.  With the
    limits the same run stays healthy: gold64's C1 shows it (the same start, noise off, 0.1 s)."""
    cfg = BASE.with_sim(duration=0.006, pressure_limits=False, noise=False)
    r = hj.simulate(cfg, "C1")
    m = r.metrics
    assert m["fail_reason"] == cl.FAIL_REASONS[2] and m["finite"] is False
    assert m["fail_time"] == pytest.approx(3.9e-3, abs=0.5e-4)
    assert 4.99e6 < m["p_max"] <= 5e6 and m["p_min"] >= 0.0
    # with the limits (the default) the same run stays healthy: gold64's C1 is it over 0.1 s
    # (alive is sticky, so healthy at 0.1 s is healthy at 6 ms), nothing to compile for it
    assert _leaves_equal(cfg.params("C1"), GOLD_CFG.params("C1"))
    assert dataclasses.replace(cfg.sim_config(), n_steps=1000, record_every=10,
                               pressure_limits=True) == GOLD_CFG.sim_config()
    assert gold64["C1"].metrics["fail_reason"] == "ok" and gold64["C1"].metrics["finite"] is True


def test_pressure_limits_hold(gold64, batch_run):
    """Pr <= P <= Ps at every record, and the relief limit is reached (the clip is active
    from ~1.2 ms on, when chamber A of link 1 fills to supply pressure: without it the
    chamber would overshoot Ps, MODEL.md 1.3)."""
    for c, r in gold64.items():
        rec = r.records
        for f in ("Pa", "Pb"):
            assert rec[f].min() >= 0.0 and rec[f].max() <= 5e6, (c, f)
        assert r.metrics["p_max"] == 5e6 and r.metrics["p_min"] >= 0.0
        assert np.sum(rec["Pa"] == 5e6) >= 3  # sits exactly on the limit at several records
    rec = batch_run.records
    assert rec["Pa"].min() >= 0.0 and rec["Pb"].max() <= 5e6
    assert float(np.min(batch_run.metrics.p_min)) >= 0.0 and float(np.max(batch_run.metrics.p_max)) <= 5e6


def test_records_are_stage_one_values_at_t_k(single_runs):
    rec = single_runs[0].records
    assert rec["t"].shape == (21,)
    np.testing.assert_allclose(rec["t"], np.arange(21) * 10 * 1e-4, rtol=1e-14)
    np.testing.assert_array_equal(rec["q"][0], np.asarray(P1.scenario.q0))
    # the true lumped terms at t = 0 (sec. 4): lumped2 = qddot - B(q_d) zeta3,
    # lumped3 = zeta3' - beta (Aa Qa / Va + Ab Qb / Vb), from the true plant
    from hydrojax import plant as pl
    arm, p = pl.TwoLinkArm(), P1.plant
    x0 = pl.init_plant(arm, p, P1.scenario)
    dx, info = pl.plant_derivative(arm, p, P1.scenario, x0, jnp.asarray(rec["usat"][0]), jnp.asarray(0.0))
    qd0 = jnp.asarray(rec["q_d"][0])
    _, Hd = arm.geometry(p, qd0)
    zeta3 = p.Aa * x0.Pa - p.Ab * x0.Pb
    l2 = dx.qdot - jnp.linalg.solve(arm.inertia(p, qd0), Hd * zeta3)
    l3 = (p.Aa * dx.Pa - p.Ab * dx.Pb) - p.beta * (p.Aa * info["Qa"] / info["Va"] + p.Ab * info["Qb"] / info["Vb"])
    np.testing.assert_allclose(rec["lumped2"][0], np.asarray(l2), rtol=1e-10)
    np.testing.assert_allclose(rec["lumped3"][0], np.asarray(l3), rtol=1e-9, atol=1e-6 * np.abs(np.asarray(l3)).max())
    # at rest the chambers balance gravity, so qddot ~ 0 (up to the unmodelled torque) and
    # lumped2 is about -B(q_d) zeta3: gravity over inertia, ~7 rad/s^2 on each link
    Bz = np.asarray(jnp.linalg.solve(arm.inertia(p, qd0), Hd * zeta3))
    assert np.abs(rec["lumped2"][0] + Bz).max() < 0.5 and np.abs(rec["lumped2"][0]).min() > 5
    final = single_runs[0].final
    np.testing.assert_array_equal(rec["q"][-1], np.asarray(final.plant.q))
    np.testing.assert_array_equal(rec["zhat2"][-1], np.asarray(final.ctrl.obs.zhat2))


# --------------------------------------------------------------------------
# failure flagging
# --------------------------------------------------------------------------

def _absurd(p):
    """An absurd bulk modulus (1e14 Pa, 1e5 x the nominal; in range, as a sweep may draw
    one): the pressure dynamics far beyond RK4's stability at dt = 1e-4, the true plant
    diverges within steps.  (An observer gain beyond it, wo1 dt = 5, is refused by name
    before the batch runs: tests/test_simulation.py.)"""
    return dataclasses.replace(p, plant=dataclasses.replace(p.plant, beta=jnp.asarray(1e14)))


def test_failing_realization_is_flagged_and_does_not_touch_the_others(batch_run):
    bad = hj.run_batch(hj.stack_params([P1, _absurd(P1), P_C, P_D]), SHORT, _keys(0, 1, 2, 3))
    assert not bool(bad.health.alive[1])
    assert int(bad.health.reason[1]) in cl.FAIL_REASONS and int(bad.health.reason[1]) != 0
    fs = int(bad.health.fail_step[1])
    assert 1 <= fs <= SHORT.n_steps
    # frozen at its last healthy state: everything finite, records included
    for leaf in jax.tree_util.tree_leaves(_realization(bad.final, 1)):
        assert np.all(np.isfinite(leaf))
    for name, arr in bad.records.items():
        assert np.all(np.isfinite(arr[1])), name
    # after the failure the state does not move
    k_rec = np.arange(bad.records["q"].shape[1]) * SHORT.record_every
    after = k_rec > fs
    assert after.sum() >= 2
    for name in ("q", "qdot", "Pa", "Pb", "zhat2", "zhat3"):
        x = bad.records[name][1][after]
        np.testing.assert_array_equal(x, x[:1].repeat(x.shape[0], 0), err_msg=name)
    m = hj.result_metrics(bad, SHORT, 1)
    assert m["finite"] is False and m["fail_reason"] != "ok"
    assert m["fail_time"] == pytest.approx(fs * SHORT.dt)
    # the healthy realizations of the batch are bitwise those of a batch without it
    for i in (0, 2, 3):
        for name in hj.RECORD_FIELDS:
            np.testing.assert_array_equal(bad.records[name][i], batch_run.records[name][i], err_msg=name)
        assert _leaves_equal(_realization(bad.final, i), _realization(batch_run.final, i))
        assert bool(bad.health.alive[i]) and int(bad.health.fail_step[i]) == -1


def test_link_over_centre_is_a_failure_from_the_initial_state_on():
    """H(q) <= 0 (link 1 over centre) is reason 5, checked on x_0 too, before the
    pressures it also breaks; a realization failing at x_0 stays at x_0."""
    arm = get_arm("two_link")
    p = P1.plant
    q_over = jnp.asarray([2.6, 0.2])
    assert float(arm.geometry(p, q_over)[1][0]) <= 0.0 < float(arm.geometry(p, P1.scenario.q0)[1][0])
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    assert int(cl._check(P1, SHORT, x0)) == 0
    over = dataclasses.replace(x0, plant=dataclasses.replace(x0.plant, q=q_over))
    assert int(cl._check(P1, SHORT, over)) == 5
    burst = dataclasses.replace(x0, plant=dataclasses.replace(x0.plant, Pa=x0.plant.Pa.at[0].set(2 * p.Ps)))
    assert int(cl._check(P1, SHORT, burst)) == 2
    bad = dataclasses.replace(P1, scenario=dataclasses.replace(P1.scenario, q0=q_over))
    # a batch of 4 (batch_run's shape: its compiled run_batch programs are reused)
    res = hj.run_batch(hj.stack_params([P1, bad, P_C, P_D]), SHORT, _keys(0, 0, 2, 3))
    assert res.health.alive.tolist() == [True, False, True, True]
    assert res.health.reason.tolist() == [0, 5, 0, 0] and res.health.fail_step.tolist() == [-1, 0, -1, -1]
    assert hj.result_metrics(res, SHORT, 1)["fail_time"] == 0.0
    x_init = jax.jit(lambda p, k: cl.init_state(p, SHORT, k))(bad, jax.random.PRNGKey(0))
    for got, want in zip(jax.tree_util.tree_leaves(res.final), jax.tree_util.tree_leaves(x_init)):
        np.testing.assert_allclose(np.asarray(got)[1], np.asarray(want), rtol=1e-13, atol=0)


def test_a_disturbance_pushing_with_the_start_up_throws_link_1_over_centre_from_the_papers_q0_only():
    """README (Monte Carlo, *Why so many realizations fail*): from MODEL.md's q0 (link 2 0.3
    rad below its command) both valves sit at +10 V for the first 0.11 s and throw link 1 up;
    a link-1 disturbance pushing the same way (fd_phase = 3 pi/2: fd1 = -200 cos t N m)
    carries it over centre within the first second.  The same disturbance started on the
    command (q0 = q_d(0)) is tracked to ~1e-3 rad, and from the paper's q0 a disturbance
    pushing the other way (fd_phase = pi/2) leaves link 1 alive.  Noise off, 1 s."""
    cfg = BASE.with_values({"scenario": {"fd_phase": [1.5 * np.pi, 0.0]},
                            "sim": {"duration": 1.0, "noise": False, "record_every": 100}})
    ps = [cfg.params("C1"), cfg.with_values({"scenario": {"q0": [1.05, 0.5]}}).params("C1"),
          cfg.with_values({"scenario": {"fd_phase": [0.5 * np.pi, 0.0]}}).params("C1")]
    scfg = cfg.sim_config()
    # one jit(vmap(run)): run_batch would compile init, advance and finish, three programs
    res = jax.device_get(jax.jit(jax.vmap(lambda p, k: cl.run(p, scfg, k)))(hj.stack_params(ps), _keys(0, 0, 0)))
    m = [hj.result_metrics(res, scfg, i) for i in range(3)]
    usat, t = np.asarray(res.records["usat"]), np.asarray(res.records["t"])[0]
    assert np.all(usat[0][t < 0.1] == 10.0)  # both valves at their upper limit at the start
    assert m[0]["fail_reason"] == cl.FAIL_REASONS[5] and 0.3 < m[0]["fail_time"] < 1.0
    assert m[1]["fail_reason"] == "ok" and m[2]["fail_reason"] == "ok"
    e1 = np.abs(np.asarray(res.records["q"]) - np.asarray(res.records["q_d"]))[..., 0]
    assert e1[1].max() < 5e-3 < 0.05 < e1[2].max()  # on the command: tracked; the paper's q0: thrown


def test_initial_carry_has_the_types_of_a_stepped_one():
    """Same shapes, dtypes and weak types before and after a step: otherwise every
    chunked run (and the sweep's ahead-of-time compiled advance) compiles the scan twice."""
    key = jax.random.PRNGKey(0)
    c0 = jax.eval_shape(lambda: cl.init_carry(P1, SHORT, key))
    c1 = jax.eval_shape(lambda c: cl.step(P1, SHORT, key, c), c0)
    sig = lambda c: [(a.shape, a.dtype, a.weak_type) for a in jax.tree_util.tree_leaves(c)]
    assert sig(c0) == sig(c1)


def test_healthy_run_reports_no_failure(batch_run):
    np.testing.assert_array_equal(np.asarray(batch_run.health.alive), True)
    np.testing.assert_array_equal(np.asarray(batch_run.health.reason), 0)
    np.testing.assert_array_equal(np.asarray(batch_run.health.fail_step), -1)
    m = hj.result_metrics(batch_run, SHORT, 0)
    assert m["finite"] is True and m["fail_reason"] == "ok" and m["fail_time"] is None


def test_max_error_after_2s_of_a_short_run_is_its_final_state(batch_run):
    """A run of 2 s or less has no t_k >= 2 s but x_N, the one state the metric counts."""
    from hydrojax.scenario import command
    assert SHORT.duration < 2.0 and SHORT.k_after_2s == SHORT.n_steps
    m = hj.result_metrics(batch_run, SHORT, 1)
    qd = command(P_B.scenario, jnp.asarray(SHORT.n_steps * SHORT.dt)).q
    e_final = np.abs(np.asarray(batch_run.final.plant.q[1]) - np.asarray(qd))
    np.testing.assert_allclose(m["max_abs_e1_after_2s"], e_final, rtol=1e-12)


# --------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------
# The paper's start-up saturates the valve for ~0.1 s (tau ~ 1e4 V against a 10 V limit),
# where d(cost)/d(gain) is exactly 0: a finite-difference check there cannot fail.  So the
# check starts the arm on its command (q0 = q_d(0)), noise off, where the valve is free
# (sat_fraction = 0).  C3 is checked over 0.05 s.  C1 is checked over 0.02 s: from
# t ~ 24 ms on, its F3 hidden-layer adaptation (G_V3 = 1e4 with |W3| ~ 700) makes the
# linearised loop locally unstable (real eigenvalues ~ +900 1/s in the V3 directions), so
# the exact derivative of the discrete map grows like e^{900 t} and a cost's derivative
# becomes dominated by rounding-scale structure that no finite difference resolves.

GRAD_CFG = BASE.with_values({"sim": {"duration": 0.05, "noise": False}, "scenario": {"q0": [1.05, 0.5]}})
GRAD_SIM = GRAD_CFG.sim_config(record=False, record_every=50)


def _grad_acc(params, k, t, x, aux, acc):
    total, k_max = acc
    e1 = x.plant.q - aux["cmd"].q
    return total + jnp.where(k < k_max, jnp.sum(e1 * e1), 0.0), k_max


# What the gradient is taken with respect to: loop gains and plant constants (the true
# plant's, which a sweep perturbs and the controller does not see).
GRAD_LEAVES = (("gains", "k1"), ("gains", "wo1"), ("plant", "beta"), ("plant", "Ctl"), ("plant", "kq"))


def _with(params, leaves):
    groups = {}
    for (group, name), v in zip(GRAD_LEAVES, leaves):
        groups.setdefault(group, {})[name] = v
    return dataclasses.replace(params, **{g: dataclasses.replace(getattr(params, g), **kw) for g, kw in groups.items()})


def _cost(leaves, params, k_max):
    """Mean of |e1|^2 over steps k < k_max [rad^2], as a function of the GRAD_LEAVES."""
    r = cl.run(_with(params, leaves), GRAD_SIM, jax.random.PRNGKey(0), extra_init=(jnp.zeros(()), k_max),
               extra_fn=_grad_acc)
    return r.extra[0] / k_max.astype(r.extra[0].dtype)


_value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(_cost)))
_value = jax.jit(jax.vmap(_cost))  # the differences' runs, all in one batch (forward only)


def test_gradient_equals_central_finite_differences():
    """Reverse mode through the closed loop against central differences, for loop gains
    and for plant constants (bulk modulus, leakage, valve gain), per joint, C1 and C3."""
    pb = hj.stack_params([GRAD_CFG.params("C1"), GRAD_CFG.params("C3")])
    k_max = jnp.array([200, 500], dtype=jnp.int32)  # C1: 0.02 s, C3: 0.05 s
    leaves = tuple(getattr(getattr(pb, g), n) for g, n in GRAD_LEAVES)
    value, grads = _value_and_grad(leaves, pb, k_max)
    assert np.all(np.isfinite(np.asarray(value))) and np.all(np.asarray(value) > 0)

    # every perturbed run of the differences below (9 directions x 2 steps x +-, each C1 and C3)
    # in one forward batch of 72: one compile and one call instead of 36 calls of value_and_grad
    def shifted(i, unit, rel_h, sign):
        h = rel_h * np.asarray(leaves[i]) * unit
        return tuple(v + sign * h if k == i else v for k, v in enumerate(leaves)), h

    directions = []
    for i in range(len(GRAD_LEAVES)):
        base = leaves[i]
        for j in range(1 if base.ndim == 1 else base.shape[1]):  # (B,) scalars or (B, joints)
            unit = np.ones(base.shape) if base.ndim == 1 else np.zeros(base.shape)
            if base.ndim > 1:
                unit[:, j] = 1.0
            directions.append((i, j, unit))
    which = [(d, rel_h, sign) for d in range(len(directions)) for rel_h in (1e-5, 2e-5) for sign in (1, -1)]
    runs = [shifted(directions[d][0], directions[d][2], rel_h, sign)[0] for d, rel_h, sign in which]
    n = len(runs)
    values = np.asarray(_value(tuple(jnp.concatenate([r[k] for r in runs]) for k in range(len(leaves))),
                               jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * n), pb),
                               jnp.concatenate([k_max] * n))).reshape(n, -1)
    fd_value = dict(zip(which, values))  # (direction, rel_h, sign) -> cost of C1, C3

    def central(d, rel_h):
        i, _, unit = directions[d]
        h = shifted(i, unit, rel_h, 1)[1]
        return (fd_value[d, rel_h, 1] - fd_value[d, rel_h, -1]) / (2 * np.sum(h, axis=tuple(range(1, h.ndim))))

    # Central differences, Richardson-extrapolated from relative steps 2e-5 and 1e-5 (the h^2
    # term cancels).  The loop is only piecewise smooth (the valve gain switches with sign(v)),
    # so inside one RK4 step the switch leaves micro-kinks that make FD noisy below ~1e-6
    # (measured error 4e-5 at 1e-6), while the bulk modulus's curvature (the fast pressure
    # dynamics) leaves plain differences 3.4e-4 off at 1e-5 (C1) and 4e-2 at 1e-4.
    # Extrapolated, the worst of the 18 derivatives agrees to 9e-6 (beta, C1).  Tolerance 2e-5,
    # as for the gains before the plant constants joined.
    assert len(directions) == 9  # 18 derivatives: 9 per controller
    for d, (i, j, unit) in enumerate(directions):
        (group, name), base, grad = GRAD_LEAVES[i], leaves[i], np.asarray(grads[i])
        fd = (4 * central(d, 1e-5) - central(d, 2e-5)) / 3
        ad = grad if base.ndim == 1 else grad[:, j]
        assert np.all(np.abs(ad) > 0), (name, j)
        np.testing.assert_allclose(ad, fd, rtol=2e-5, err_msg=f"d cost / d {group}.{name}[{j}] (C1, C3)")


@pytest.mark.slow
def test_gradient_is_finite_over_one_second():
    """Reverse mode through 10,000 steps of the paper scenario (noise on) with
    checkpointed blocks: finite and non-zero (the valve leaves saturation at ~0.1 s)."""
    cfg = BASE.with_sim(duration=1.0)
    sim = cfg.sim_config(record=False, checkpoint=True, record_every=100)
    p0 = cfg.params("C1")

    def acc(params, k, t, x, aux, a):
        e1 = x.plant.q - aux["cmd"].q
        return a + jnp.sum(e1 * e1)

    def cost(k1, wo1):
        p = dataclasses.replace(p0, gains=dataclasses.replace(p0.gains, k1=k1, wo1=wo1))
        r = cl.run(p, sim, jax.random.PRNGKey(0), extra_init=jnp.zeros(()), extra_fn=acc)
        return r.extra / sim.n_steps, r.health.alive

    (v, alive), (gk, gw) = jax.jit(jax.value_and_grad(cost, argnums=(0, 1), has_aux=True))(p0.gains.k1, p0.gains.wo1)
    assert bool(alive) and np.isfinite(float(v))
    for g in (gk, gw):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)) and np.all(g != 0)


def _late_cost_and_jacobian(noise: bool):
    """2 s from the paper's start: mean square e1 after 1 s per joint, summed, as a function
    of log-scale factors on k1 and k2 (2, joints); its value, its forward-mode derivative,
    and central differences with log steps 1e-2 (the same run, plain)."""
    cfg = BASE.with_sim(duration=2.0, noise=noise)
    sim = cfg.sim_config(record=False)
    p0 = cfg.params("C1")

    def acc(params, k, t, x, aux, a):
        e1 = x.plant.q - aux["cmd"].q
        return a + jnp.where(t >= 1.0, jnp.sum(e1 * e1), 0.0)

    def cost(logs):
        g = dataclasses.replace(p0.gains, k1=p0.gains.k1 * jnp.exp(logs[0]), k2=p0.gains.k2 * jnp.exp(logs[1]))
        r = cl.run(dataclasses.replace(p0, gains=g), sim, jax.random.PRNGKey(0), extra_init=jnp.zeros(()),
                   extra_fn=acc)
        return r.extra / sim.n_steps

    z = jnp.zeros((2, 2))
    jac = np.asarray(jax.jit(jax.jacfwd(cost))(z))
    f = jax.jit(cost)
    fd = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            e = np.zeros((2, 2))
            e[i, j] = 1e-2
            fd[i, j] = (float(f(z + e)) - float(f(z - e))) / 2e-2
    return jac, fd


@pytest.mark.slow
def test_pathwise_derivative_after_the_start_up_matches_differences_with_noise_on_only():
    """The README's account of long-horizon derivatives (*Differentiating the closed loop*).  Noise on (what every
    sweep and tuning run simulates), the pathwise derivative of the late tracking cost by
    the log of k1 and k2 equals central differences: measured 0.05 % on link 1, 7-13 % on
    link 2 (whose entries are 15x smaller).  Noise off, the F3 hidden-layer adaptation's
    local instability makes it 100x-2000x the differences (which agree with one another at
    steps 1e-3 to 5e-2), for some entries of the other sign."""
    jac, fd = _late_cost_and_jacobian(noise=True)
    assert np.all(np.isfinite(jac)) and np.all(fd < 0)  # higher loop gains: less late error
    np.testing.assert_allclose(jac[:, 0], fd[:, 0], rtol=5e-3, err_msg="link 1, noise on")
    np.testing.assert_allclose(jac[:, 1], fd[:, 1], rtol=0.25, err_msg="link 2, noise on")
    jac, fd = _late_cost_and_jacobian(noise=False)
    assert np.all(np.isfinite(jac)) and np.all(np.abs(jac) > 30 * np.abs(fd)), (jac, fd)


# --------------------------------------------------------------------------
# any number of joints: the 1-joint arm
# --------------------------------------------------------------------------

def test_one_link_arm_closes_the_loop():
    """Plant, controllers and closed loop for n = 1: start 0.1 rad below the command;
    every controller brings the error down by an order of magnitude within 0.2 s."""
    cfg = hj.load_config(overrides={"sim": {"arm": "one_link", "duration": 0.2, "record_every": 20},
                                    "scenario": {"q0": [0.95]}})
    assert cfg.n_joints == 1
    runs = _compare_once(cfg)
    for c, (rec, m) in runs.items():
        assert rec["q"].shape == (101, 1) and m["finite"], c
        for f in ("q", "qdot", "Pa", "Pb", "tau", "zhat2", "F3hat"):
            assert np.all(np.isfinite(rec[f])), (c, f)
        assert rec["Pa"].min() >= 0 and rec["Pa"].max() <= 5e6 and rec["Pb"].min() >= 0 and rec["Pb"].max() <= 5e6
        e = np.abs(rec["e1"][:, 0])
        assert e[0] == pytest.approx(0.1, rel=1e-12)
        assert e[-1] < 0.1 * e[0], (c, e[-1])
        assert e[-25:].max() < 0.1 * e[0], c  # and stays down over the last 50 ms
        # the arm really moved 0.1 rad (plus the command's own motion)
        assert rec["q"][-1, 0] - rec["q"][0, 0] == pytest.approx(0.1 + rec["q_d"][-1, 0] - 1.05, abs=0.01)
    # the observer follows the true rate (C2, without the extended states in its laws,
    # chatters on this arm: its valve input jumps by +-1e3 V, so it is left out here)
    for c in ("C1", "C3"):
        rec = runs[c][0]
        err = rec["zhat2"][-50:, 0] - rec["qdot"][-50:, 0]
        assert np.sqrt(np.mean(err ** 2)) < 0.03, c
    # the networks' compensation pays off already on this short run: C1 beats C3 late
    assert runs["C1"][1]["rms_e1_late"][0] < 0.5 * runs["C3"][1]["rms_e1_late"][0]
    np.testing.assert_array_equal(runs["C3"][0]["F3hat"], 0.0)


# --- metric windows and failure bookkeeping (a mutation audit found these unpinned)
@pytest.mark.parametrize("N", [1, 2, 3, 9, 10, 11, 200, 201])
def test_k_late_is_the_first_step_at_or_after_half_the_duration(N):
    cfg = cl.SimConfig(n_steps=N, dt=1e-4)
    # t_k >= T/2  <=>  k >= N/2  <=>  2k >= N (integers, no rounding)
    assert cfg.k_late == next(k for k in range(N + 1) if 2 * k >= N)


@pytest.mark.parametrize("dt, N, want", [(1e-2, 300, 200), (1e-4, 30000, 20000), (3e-4, 10000, 6667),
                                         (1e-3, 1500, 1500), (7e-4, 5000, 2858)])  # 2857 dt = 1.9999 s
def test_k_after_2s_is_the_first_step_at_or_after_2s(dt, N, want):
    assert cl.SimConfig(n_steps=N, dt=dt).k_after_2s == want


def test_max_error_after_2s_counts_the_state_at_2s_and_not_before():
    cfg = cl.SimConfig(n_steps=300, dt=1e-2, arm="two_link")
    m = cl._init_metrics(2, jnp.float64)
    pl = lambda e: NS(q=jnp.asarray(e), Pa=jnp.ones(2), Pb=jnp.ones(2))  # noqa: E731
    qd = jnp.zeros(2)
    m = cl._accumulate_state(cfg, m, jnp.int32(199), pl([5.0, 5.0]), qd)  # t = 1.99 s: not counted
    assert np.all(np.asarray(m.max_e_after_2s) == 0.0)
    m = cl._accumulate_state(cfg, m, jnp.int32(200), pl([0.25, -0.5]), qd)  # t = 2.00 s: counted
    np.testing.assert_array_equal(m.max_e_after_2s, [0.25, 0.5])


def test_rms_late_of_an_odd_step_count_is_over_t_at_or_after_half_the_duration():
    """Recomputed from every record by time (t_k >= T/2), not through cfg.k_late."""
    cfg = dataclasses.replace(SHORT, n_steps=11, record_every=1)
    with jax.disable_jit():
        res = cl.run(P1, cfg, jax.random.PRNGKey(0))
    t, e1 = np.asarray(res.records["t"]), np.asarray(res.records["e1"])
    late = t >= 0.5 * cfg.duration - 1e-9 * cfg.dt
    assert late.sum() == 6  # k = 6..11 (t_5 = 5.0e-4 < T/2 = 5.5e-4)
    np.testing.assert_allclose(res.metrics.summary(cfg)["rms_e1_late"], np.sqrt((e1[late] ** 2).mean(0)), rtol=1e-12)


def _plant_with(x, **kw):
    return dataclasses.replace(x, plant=dataclasses.replace(x.plant, **kw))


def test_failure_reason_priority_and_codes():
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    p = P1.plant
    # over centre AND a pressure outside [Pr, Ps]: the root cause (5) wins
    both = _plant_with(x0, q=jnp.asarray([2.6, 0.2]), Pa=x0.plant.Pa.at[0].set(2 * p.Ps))
    assert int(cl._check(P1, SHORT, both)) == 5
    # H(q) exactly 0 (q1 + theta0 = 0, where the sine is exactly 0) is over centre too: "H(q) <= 0"
    q_flat = jnp.asarray([-float(p.theta0), 0.2])
    assert float(get_arm("two_link").geometry(p, q_flat)[1][0]) == 0.0
    assert int(cl._check(P1, SHORT, _plant_with(x0, q=q_flat))) == 5
    fast = _plant_with(x0, qdot=jnp.asarray([2 * cl.QDOT_MAX, 0.0]))
    assert int(cl._check(P1, SHORT, fast)) == 4 and cl.FAIL_REASONS[4] == "runaway joint rate"
    # |qdot| >= QDOT_MAX: a link running away backwards as well as forwards, on either joint
    # (exactly QDOT_MAX included: the healthy rates are |qdot| < QDOT_MAX)
    for j in (0, 1):
        for v, want in ((-1.01 * cl.QDOT_MAX, 4), (1.01 * cl.QDOT_MAX, 4), (-0.99 * cl.QDOT_MAX, 0),
                        (cl.QDOT_MAX, 4), (-cl.QDOT_MAX, 4), (0.99 * cl.QDOT_MAX, 0)):
            assert int(cl._check(P1, SHORT, _plant_with(x0, qdot=jnp.zeros(2).at[j].set(v)))) == want, (j, v)
    # the vane motor turned past its stroke (yL = q2, Vb = Vb0 - Ab q2 <= 0; H = 1 > 0),
    # pressures still inside [Pr, Ps]: out of stroke (3); just inside the stroke: healthy
    q2_end = float(p.Vb0[1] / p.Ab[1])
    for q2, want in ((1.01 * q2_end, 3), (0.99 * q2_end, 0)):
        assert int(cl._check(P1, SHORT, _plant_with(x0, q=x0.plant.q.at[1].set(q2)))) == want, q2
    assert "stroke" in cl.FAIL_REASONS[3]
    # exactly at either end of the vane's stroke (a chamber volume of 0, "<= 0"): out of stroke too
    for field, vol0, q2 in (("Vb0", 0.5 * p.Ab[1], 0.5), ("Va0", 0.5 * p.Aa[1], -0.5)):
        pz = dataclasses.replace(P1, plant=dataclasses.replace(p, **{field: getattr(p, field).at[1].set(vol0)}))
        qz = x0.plant.q.at[1].set(q2)
        assert 0.0 in [float(v[1]) for v in chamber_volumes(pz.plant, get_arm("two_link").geometry(pz.plant, qz)[0])]
        assert int(cl._check(pz, SHORT, _plant_with(x0, q=qz))) == 3, field
    # several broken at once: over centre (5), then pressure (2), stroke (3), runaway rate (4),
    # the counts a sweep reports depend on it (pressure before stroke matters only with
    # pressure_limits off: the relief valves' clip runs before the check)
    q_stroke = x0.plant.q.at[1].set(1.01 * q2_end)
    burst = x0.plant.Pa.at[0].set(2 * p.Ps)
    assert int(cl._check(P1, SHORT, _plant_with(x0, q=q_stroke, Pa=burst, qdot=fast.plant.qdot))) == 2
    assert int(cl._check(P1, SHORT, _plant_with(x0, q=q_stroke, qdot=fast.plant.qdot))) == 3
    # each chamber's pressure against each bound, with the check's tolerance of 1e-6 Ps
    # (the clip to [Pr, Ps] leaves rounding only): 1e-5 Ps beyond a bound fails, 1e-7 does not,
    # and exactly 1e-6 Ps beyond it is still inside (the tolerance band is closed)
    Ps, Pr = float(p.Ps), float(p.Pr)
    for field in ("Pa", "Pb"):
        for value, want in ((Ps * (1 + 1e-5), 2), (Ps * (1 + 1e-7), 0), (Pr - 1e-5 * Ps, 2), (Pr - 1e-7 * Ps, 0),
                            (Ps + 1e-6 * Ps, 0), (Pr - 1e-6 * Ps, 0)):
            off = _plant_with(x0, **{field: getattr(x0.plant, field).at[0].set(value)})
            assert int(cl._check(P1, SHORT, off)) == want, (field, value)
    # not finite wins over everything
    nan = _plant_with(both, qdot=jnp.asarray([jnp.nan, 0.0]))
    assert int(cl._check(P1, SHORT, nan)) == 1


def test_fail_step_is_the_index_of_the_first_broken_state_and_that_state_is_rejected():
    bad = dataclasses.replace(P1, gains=dataclasses.replace(P1.gains, wo1=jnp.array([5e4, 350.0])))
    sim = SHORT_NOREC
    key = jax.random.PRNGKey(1)
    c = cl.init_carry(bad, sim, key)
    prev = c
    for _ in range(sim.n_steps):
        prev, c = c, _jstep(bad, key, c)
        if not bool(c.health.alive):
            break
    assert not bool(c.health.alive) and bool(prev.health.alive)
    # x_k with k = c.k broke the check: fail_step is that index ...
    assert int(c.health.fail_step) == int(c.k) and int(c.health.reason) != 0
    # ... and the carried state is still the last healthy one, bitwise
    for a, b in zip(jax.tree_util.tree_leaves(c.x), jax.tree_util.tree_leaves(prev.x)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _with_leaf(p, group, key, value):
    return dataclasses.replace(p, **{group: dataclasses.replace(getattr(p, group), **{key: value})})


@pytest.mark.parametrize("group, key, value, needle", [
    ("plant", "Aa", jnp.ones(3), r"Params\.plant\.Aa: shape \(3,\), expected \(2,\) \(one value per joint\)"),
    ("nominal", "kq", jnp.ones(1), r"Params\.nominal\.kq: shape \(1,\), expected \(2,\)"),
    ("gains", "k1", jnp.asarray(80.0), r"Params\.gains\.k1: shape \(\), expected \(2,\)"),
    ("scenario", "Qd_amp", jnp.ones(3), r"Params\.scenario\.Qd_amp: shape \(3,\), expected \(2,\) \(2 values\)"),
    ("scenario", "cmd_rate", jnp.ones(2), r"Params\.scenario\.cmd_rate: shape \(2,\), expected \(\) \(a scalar\)"),
    ("variant", "use_nn", jnp.ones(2), r"Params\.variant\.use_nn: shape \(2,\), expected \(\)"),
])
def test_a_leaf_of_another_shape_is_named_at_trace_time(group, key, value, needle):
    """A leaf of another joint count (or a scalar where the schema has one per joint) is
    refused by name when the loop is traced -- eagerly, under jit and under vmap alike --
    instead of broadcasting into the step or failing there as an anonymous TypeError."""
    bad = _with_leaf(P1, group, key, value)
    for call in (lambda: cl.init_carry(bad, SHORT, jax.random.PRNGKey(0)),
                 lambda: jax.jit(lambda p: cl.run(p, SHORT, jax.random.PRNGKey(0)))(bad),
                 lambda: jax.vmap(lambda p: cl.init_carry(p, SHORT, jax.random.PRNGKey(0)))(hj.stack_params([bad]))):
        with pytest.raises(ValueError, match=needle):
            call()


def test_every_configured_arm_passes_its_own_shape_check_and_not_another_arms():
    from hydrojax.params import check_shapes
    one = hj.default_config("one_link")
    check_shapes(one.params("C1"), 1)
    check_shapes(P1, 2)
    with pytest.raises(ValueError, match=r"Params\.plant\.Aa: shape \(1,\), expected \(2,\)"):
        check_shapes(one.params("C1"), 2)


def test_a_tuple_leaf_is_named_like_a_list():
    from hydrojax.params import check_shapes
    with pytest.raises(ValueError, match=r"Params\.gains\.k1: a tuple; expected an array"):
        check_shapes(_with_leaf(P1, "gains", "k1", (80.0, 500.0)), 2)


def test_keys_that_share_a_word_draw_different_noise():
    """The draw hashes both words of the key: split keys that agree in one word (or a raw
    key (0, seed) against (1, seed)) still get noise of their own."""
    sc = P1.scenario
    draws = [np.asarray(draw_noise(sc, jnp.asarray(w, jnp.uint32), jnp.int32(7), 2, jnp.float64).q)
             for w in ([0, 5], [1, 5], [0, 6])]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.all(draws[i] != draws[j]), (i, j)


def test_noise_of_a_one_link_arm_is_one_value_per_channel():
    """3 n = 3 normals (an odd count: two Box-Muller pairs, the last number dropped)."""
    sc = hj.default_config("one_link").params("C1").scenario
    n = draw_noise(sc, jax.random.PRNGKey(0), jnp.int32(3), 1, jnp.float64)
    assert n.q.shape == n.Pa.shape == n.Pb.shape == (1,)
    assert len({float(n.q[0]) / 2e-5, float(n.Pa[0]) / 2e4, float(n.Pb[0]) / 2e4}) == 3


def test_the_noise_stream_is_pinned():
    """The draw of (key, k) is part of what a stored sweep regenerates from: a change of the
    hash, the pair count or the uniforms' offset keeps the statistics and changes every number.
    Values of this version (key 3, step 7), 6 normals (three pairs) and 3 (two pairs, one dropped)."""
    key, k = jax.random.PRNGKey(3), jnp.int32(7)
    np.testing.assert_allclose(np.asarray(counter_normals(key, k, 6, jnp.float64)),
                               [-0.7747469426678784, -0.8619142477204897, 0.6858916045899087,
                                1.5519669887847316, 0.250662407682713, 0.9962845152786556], rtol=1e-13)
    np.testing.assert_allclose(np.asarray(counter_normals(key, k, 3, jnp.float64)),
                               [-1.7224851598975774, -0.40091740332351755, 0.20464416283732473], rtol=1e-13)
    z32 = counter_normals(key, k, 6, jnp.float32)
    assert z32.dtype == jnp.float32  # a float32 run draws in float32 (its uniforms included)
    np.testing.assert_allclose(np.asarray(z32), np.asarray(counter_normals(key, k, 6, jnp.float64)), rtol=2e-6)
    # a typed key draws what its raw data (the same seed's PRNGKey) draws
    np.testing.assert_array_equal(np.asarray(counter_normals(jax.random.key(3), k, 6, jnp.float64)),
                                  np.asarray(counter_normals(key, k, 6, jnp.float64)))
    # a step's 3 n normals go to the channels in the order q, Pa, Pb (joints within each)
    z = np.asarray(counter_normals(key, k, 6, jnp.float64))
    d = draw_noise(P1.scenario, key, k, 2, jnp.float64)
    np.testing.assert_allclose(np.asarray(d.q), 2e-5 * z[0:2], rtol=1e-15)
    np.testing.assert_allclose(np.asarray(d.Pa), 2e4 * z[2:4], rtol=1e-15)
    np.testing.assert_allclose(np.asarray(d.Pb), 2e4 * z[4:6], rtol=1e-15)


def test_typed_keys_of_the_wrong_shape_are_refused_like_raw_ones():
    """A (3,) array of typed keys given to run, or (2, 3) typed keys to run_batch, would be
    read as one key's first and last words: refused, as the raw (3, 2) keys are."""
    from hydrojax.scenario import check_key
    three = jax.random.split(jax.random.key(0), 3)
    with pytest.raises(ValueError, match=r"key: shape \(3,\), dtype key<fry>; expected one PRNG key"):
        check_key(three)
    with pytest.raises(ValueError, match=r"keys: shape \(2, 3\)") as err:
        check_key(jnp.stack([three, three]), batch=True)
    assert "single key" not in str(err.value)  # (2, 3) typed keys are no single key: no such hint
    with pytest.raises(ValueError, match=r"keys: shape \(\), .*this is a single key"):
        check_key(jax.random.key(0), batch=True)
    check_key(three, batch=True)
    check_key(three[0])


def test_a_typed_key_of_wider_data_draws_from_its_first_and_last_words():
    """An unsafe_rbg key holds four words: its noise is that of the raw key (first word, last word)."""
    key = jax.random.split(jax.random.key(5, impl="unsafe_rbg"))[1]
    words = np.asarray(jax.random.key_data(key), np.uint32)
    assert words.shape == (4,) and len({int(w) for w in words}) == 4
    k = jnp.int32(7)
    np.testing.assert_array_equal(np.asarray(counter_normals(key, k, 6, jnp.float64)),
                                  np.asarray(counter_normals(jnp.asarray(words[[0, 3]]), k, 6, jnp.float64)))


# The health checks on every state leaf and on the true plant, the metric accumulators, SimConfig's
# dt, a failed realization's frozen state and the user accumulator's step: cases the paper's values
# do not reach.
def test_a_non_finite_controller_state_alone_is_a_failure():
    """Reason 1 checks every leaf of the closed-loop state, the controller's (observers,
    filters, esat, network weights) as well as the plant's."""
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    leaves, treedef = jax.tree_util.tree_flatten(x0.ctrl)
    assert len(leaves) > 5
    for i, leaf in enumerate(leaves):
        bad = list(leaves)
        bad[i] = jnp.ravel(leaf).at[0].set(jnp.nan).reshape(jnp.shape(leaf))
        x = dataclasses.replace(x0, ctrl=jax.tree_util.tree_unflatten(treedef, bad))
        assert int(cl._check(P1, SHORT, x)) == 1, i


def test_pressure_limits_and_health_checks_are_the_true_plants():
    """The relief / anti-cavitation valves (MODEL.md 1.3) and the health checks belong to the
    true plant: a nominal model (the controller's belief) with another Ps, Pr and Vb0 moves
    neither (the default config, where [nominal] = [plant], cannot tell them apart)."""
    p = P1.plant
    nom = dataclasses.replace(P1.nominal, Ps=1.2 * p.Ps, Pr=p.Pr + 1e5, Vb0=2.0 * p.Vb0)
    pn = dataclasses.replace(P1, nominal=nom)
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    x = _plant_with(x0, Pa=jnp.array([5.3e6, -2e5]), Pb=jnp.array([-1e4, 5e6 + 1.0]))
    y = cl._post_step(pn, SHORT, x)
    np.testing.assert_array_equal(np.asarray(y.plant.Pa), [5e6, 0.0])
    np.testing.assert_array_equal(np.asarray(y.plant.Pb), [0.0, 5e6])
    assert int(cl._check(pn, SHORT, _plant_with(x0, Pa=x0.plant.Pa.at[0].set(1.1 * p.Ps)))) == 2
    assert int(cl._check(pn, SHORT, _plant_with(x0, Pb=x0.plant.Pb.at[1].set(p.Pr + 5e4)))) == 0
    q_stroke = x0.plant.q.at[1].set(1.01 * float(p.Vb0[1] / p.Ab[1]))
    assert int(cl._check(pn, SHORT, _plant_with(x0, q=q_stroke))) == 3


def test_accumulators_count_saturation_and_input_size_in_both_directions():
    """sat_count counts usat != tau whichever limit is hit, max_tau is the largest |tau|, and
    p_min / p_max take both chambers (here the extremes are chamber B's)."""
    cfg = cl.SimConfig(n_steps=10, dt=1e-4)
    m = cl._init_metrics(2, jnp.float64)
    x = NS(plant=NS(q=jnp.asarray([0.1, -0.2]), Pa=jnp.asarray([3e6, 2e6]), Pb=jnp.asarray([1e6, 4e6])))
    cmd = NS(q=jnp.zeros(2))
    m = cl._accumulate(cfg, m, jnp.int32(0), x, {"cmd": cmd, "tau": jnp.asarray([-12.0, 3.0]),
                                                   "usat": jnp.asarray([-10.0, 3.0])})
    m = cl._accumulate(cfg, m, jnp.int32(1), x, {"cmd": cmd, "tau": jnp.asarray([5.0, 11.0]),
                                                   "usat": jnp.asarray([5.0, 10.0])})
    np.testing.assert_array_equal(np.asarray(m.sat_count), [1, 1])
    np.testing.assert_array_equal(np.asarray(m.max_tau), [12.0, 11.0])
    assert float(m.p_min) == 1e6 and float(m.p_max) == 4e6
    np.testing.assert_allclose(np.asarray(m.sum_e2), [0.02, 0.08], rtol=1e-15)


@pytest.mark.parametrize("dt", [0.0, True, float("inf"), "1e-4", 1e-4j, None],
                         ids=["zero", "bool", "inf", "str", "complex", "none"])
def test_sim_config_refuses_a_dt_that_is_not_a_positive_finite_number(dt):
    with pytest.raises(ValueError, match=r"SimConfig\.dt = .*: must be a finite number > 0"):
        cl.SimConfig(dt=dt)


def test_the_lower_pressure_limit_and_check_are_the_return_pressure():
    """MODEL.md 1.3's anti-cavitation valve opens at Pr (0 in the paper, where a bound
    hard-coded to 0 passes): with Pr = 0.3 MPa the clip lifts a chamber to Pr, and a
    state below Pr beyond the check's tolerance (1e-6 Ps) is reason 2."""
    pr = 3e5
    pp = dataclasses.replace(P1, plant=dataclasses.replace(P1.plant, Pr=jnp.asarray(pr)))
    x0 = cl.init_state(P1, SHORT, jax.random.PRNGKey(0))
    y = cl._post_step(pp, SHORT, _plant_with(x0, Pa=jnp.array([1e5, 2e6]), Pb=jnp.array([3e6, -1e4])))
    np.testing.assert_array_equal(np.asarray(y.plant.Pa), [pr, 2e6])
    np.testing.assert_array_equal(np.asarray(y.plant.Pb), [3e6, pr])
    # and the relief valve still opens at Ps (not at a range shifted by Pr), on both chambers
    ps = float(P1.plant.Ps)
    y = cl._post_step(pp, SHORT, _plant_with(x0, Pa=jnp.array([ps + 1e5, 1e5]), Pb=jnp.array([ps + 2e5, ps + 4e5])))
    np.testing.assert_array_equal(np.asarray(y.plant.Pa), [ps, pr])
    np.testing.assert_array_equal(np.asarray(y.plant.Pb), [ps, ps])
    for field, j in (("Pa", 0), ("Pb", 1)):
        for value, want in ((pr - 1e-5 * ps, 2), (pr, 0), (0.5 * pr, 2)):
            arr = getattr(x0.plant, field).at[j].set(value)
            assert int(cl._check(pp, SHORT, _plant_with(x0, **{field: arr}))) == want, (field, value)


def test_a_failed_realization_stays_failed_and_frozen_where_its_state_would_step_cleanly():
    """alive is sticky: a realization flagged at an earlier step (here by hand, on a state
    that steps cleanly) is not revived when its frozen state passes the check; its reason
    and fail_step stay the first failure's and its state does not move."""
    sim = SHORT_NOREC
    key = jax.random.PRNGKey(0)
    c = cl.init_carry(P1, sim, key)._replace(k=jnp.int32(5))
    stepf = lambda c: _jstep(P1, key, c)  # noqa: E731
    assert bool(stepf(c).health.alive)  # the same state, alive, steps cleanly
    dead = c._replace(health=cl.Health(alive=jnp.asarray(False), fail_step=jnp.int32(3), reason=jnp.int32(2)))
    out = dead
    for _ in range(3):
        out = stepf(out)
    assert int(out.k) == 8
    assert not bool(out.health.alive) and int(out.health.reason) == 2 and int(out.health.fail_step) == 3
    for a, b in zip(jax.tree_util.tree_leaves(out.x), jax.tree_util.tree_leaves(dead.x)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_extra_fn_sees_step_k_its_time_and_the_state_x_k():
    """run's user accumulator is called once per step k = 0..N-1 with k, t_k = k dt and the
    state x_k (not x_{k+1}) beside x_k's stage-1 observables: its sum of e1^2 is the records'
    over k < N (a tuning cost built on x and aux["cmd"] pairs the same instant)."""
    cfg = dataclasses.replace(SHORT, n_steps=6, record_every=1)

    def acc(params, k, t, x, aux, a):
        e1 = x.plant.q - aux["cmd"].q
        return a[0] + e1 * e1, a[1] + t, a[2] + k

    init = (jnp.zeros(2), jnp.zeros(()), jnp.int32(0))
    with jax.disable_jit():
        res = cl.run(P1, cfg, jax.random.PRNGKey(0), extra_init=init, extra_fn=acc)
        # records every 4 steps: one whole block and the 2 steps after it, which it sees too
        res4 = cl.run(P1, dataclasses.replace(cfg, record_every=4), jax.random.PRNGKey(0), extra_init=init,
                      extra_fn=acc)
    e1 = np.asarray(res.records["e1"])
    assert e1.shape == (7, 2)
    np.testing.assert_allclose(np.asarray(res.extra[0]), (e1[:6] ** 2).sum(0), rtol=1e-13)
    assert float(res.extra[1]) == pytest.approx(15 * cfg.dt, rel=1e-13) and int(res.extra[2]) == 15
    assert int(res4.extra[2]) == 15 and float(res4.extra[1]) == pytest.approx(15 * cfg.dt, rel=1e-13)
    np.testing.assert_allclose(np.asarray(res4.extra[0]), np.asarray(res.extra[0]), rtol=1e-13)


def test_nominal_lumped_terms_take_the_nominal_geometry_flows_and_volumes_at_the_true_state():
    """lumped = "nominal": lumped3's volumes come from the nominal mounting triangle (L11, L12,
    theta0) at the true q, its flows from the nominal valve; lumped2 from the nominal J and
    H at q_d.  (The simulation test's perturbed plant keeps the paper's geometry.)"""
    sim = dataclasses.replace(SHORT, lumped="nominal")
    nom = dataclasses.replace(P1.nominal, L11=jnp.asarray(0.23), L12=jnp.asarray(0.18), theta0=jnp.asarray(0.5),
                              kq=1.1 * P1.nominal.kq, JL=1.3 * P1.nominal.JL)
    pn = dataclasses.replace(P1, nominal=nom)
    key, t0 = jax.random.PRNGKey(0), jnp.asarray(0.0)
    x0 = cl.init_state(pn, sim, key)
    d1, aux = cl.vector_field(pn, sim, x0, t0, draw_noise(pn.scenario, key, jnp.int32(0), 2, jnp.float64))
    obs = cl.observables(pn, sim, x0, d1, aux, t0)
    arm, pl = get_arm("two_link"), x0.plant
    Va, Vb = chamber_volumes(nom, arm.geometry(nom, pl.q)[0])
    Qa, Qb = valve.flows(nom, aux["usat"], pl.Pa, pl.Pb)
    flow = nom.beta * (nom.Aa * Qa / Va + nom.Ab * Qb / Vb)
    l3 = np.asarray((nom.Aa * d1.plant.Pa - nom.Ab * d1.plant.Pb) - flow)
    np.testing.assert_allclose(np.asarray(obs["lumped3"]), l3, rtol=0, atol=1e-12 * np.abs(np.asarray(flow)).max())
    qd = aux["cmd"].q
    zeta3 = nom.Aa * pl.Pa - nom.Ab * pl.Pb
    l2 = d1.plant.qdot - jnp.linalg.solve(arm.inertia(nom, qd), arm.geometry(nom, qd)[1] * zeta3)
    np.testing.assert_allclose(np.asarray(obs["lumped2"]), np.asarray(l2), rtol=1e-12)
    # teeth: the true plant's geometry in the volumes moves lumped3 well beyond that
    Vp = chamber_volumes(nom, arm.geometry(P1.plant, pl.q)[0])
    other = np.asarray(nom.beta * (nom.Aa * Qa / Vp[0] + nom.Ab * Qb / Vp[1]))
    assert np.abs(other - np.asarray(flow))[0] > 1e-3 * np.abs(np.asarray(flow))[0]


def test_checkpoint_stores_one_carry_per_block_and_only_when_asked():
    """cfg.checkpoint wraps each block of record_every steps in jax.checkpoint: what reverse
    mode keeps for the backward pass (the residuals of the vjp) is one carry per block and
    the parameters, not every step's intermediates, which it keeps without checkpointing.
    The residuals' shapes are those of the vjp traced under eval_shape: the same partial
    evaluation as an eager vjp (measured: the same 668 and 122397 numbers), without compiling
    and running the forward scan twice."""
    sim = SHORT_NOREC
    key = jax.random.PRNGKey(0)
    c = cl.init_carry(P1, sim, key)

    def size(tree):
        return sum(math.prod(np.shape(leaf)) for leaf in jax.tree_util.tree_leaves(tree))

    kept = {}
    for checkpoint in (True, False):
        s = dataclasses.replace(sim, checkpoint=checkpoint)
        vjp_fn = jax.eval_shape(lambda p: jax.vjp(lambda q: cl.advance(q, s, key, c, 2)[0], p)[1], P1)
        kept[checkpoint] = size(vjp_fn)
    assert kept[True] <= 2 * size(c) + size(P1)
    assert kept[False] > 2 * sim.record_every * size(c)  # more than a carry a step
