"""The optimizer (tuning.optimize) on one shared short closed-loop problem (0.05 s =
500 steps, batch 2, float64, noise on, robustness realizations), compiled three
times: the jitted update (its gradient checkpointed in blocks of 25 steps), the
forward pass and the un-checkpointed gradient: gradients against central finite
differences, the bounds, diverging realizations, exact resume, lower loss; plus
the --quick preset's own problem, two host devices, and scripted updates and
validation scores.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import io
from tuning import objective as ob
from tuning import optimize as opt
from tuning.config import load_tuning
from tuning.problem import make_problem
from tuning.realizations import draw
from tuning.space import GainSpace, make_space
from tuning_common import Q0_ON_COMMAND, T, Crash, same, without_timings

# A few robustness perturbations (the tuning fallback's format, so these tests do not
# depend on the Monte Carlo module).
DIST = (("plant", "beta", "scale", 0.7, 1.3), ("plant", "JL", "uniform", 5.0, 25.0),
        ("plant", "Bv", "scale", 0.5, 2.0), ("scenario", "fd_phase", "uniform", 0.0, 2 * math.pi))
BLOCK = 25
ITERS = 4  # every train() here uses the same schedule length, so they share one compiled update
OC = opt.OptimizerConfig(learning_rate=0.05, warmup=0, schedule="cosine")


def test_validation_score_is_the_heldout_metric_against_table_2():
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 3.0), fail_penalty=10.0, lambda_sat=2.0)
    ref = {"objective": 1.3, "rms_e1_late": [2e-3, 4e-4], "sat_fraction": [0.1, 0.02], "failure_rate": 0.25,
           "lost_rate": 0.0}
    assert opt.validation_score(ref, "objective", None, spec) == 1.3
    assert opt.validation_score(ref, "rms_e1_late", ref, spec) == pytest.approx(1.0 + 2.5)
    better = dict(ref, rms_e1_late=[1e-3, 1e-4], sat_fraction=[0.05, 0.02], failure_rate=0.0)
    assert opt.validation_score(better, "rms_e1_late", ref, spec) == pytest.approx(0.25 * 0.5 + 0.75 * 0.25)
    # more saturation than Table 2 costs lambda_sat x the relative excess, per joint weight
    sat = dict(better, sat_fraction=[0.15, 0.02])
    assert opt.validation_score(sat, "rms_e1_late", ref, spec) == pytest.approx(0.3125 + 2.0 * 0.25 * 0.5)
    lost = dict(better, lost_rate=0.125)
    assert opt.validation_score(lost, "rms_e1_late", ref, spec) == pytest.approx(0.3125 + 1.25)
    assert opt.validation_score(dict(better, rms_e1_late=[float("nan")] * 2), "rms_e1_late", ref, spec) == np.inf
    with pytest.raises(hj.ConfigError, match=r"\[validation\] metric = 'p95'; allowed: objective, rms_e1_late"):
        load_tuning(overrides={"validation": {"metric": "p95"}})


def test_a_stratified_validation_weights_its_means_and_rates():
    """[validation] beyond_capacity: the late RMS and saturated share are weighted means over
    the realizations that neither fail nor lose the arm, the failed and lost rates weighted
    shares; equal weights give the plain summaries."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0))
    rms = np.asarray([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0], [9.0, 10.0]])
    aux = {"failed": np.asarray([False, True, False, False, False]),
           "lost": np.asarray([False, False, False, True, False]),
           "rms_e1_late": rms, "sat_fraction": rms / 100}
    losses = np.asarray([0.5, 10.0, 0.7, 10.0, 2.0])
    plain = opt._summaries(losses, aux, spec)
    even = opt._summaries(losses, aux, spec, np.full(5, 0.2))
    assert set(even) == set(plain) and even["objective"] == plain["objective"]
    for k in ("rms_e1_late", "sat_fraction", "failure_rate", "lost_rate"):
        np.testing.assert_allclose(even[k], plain[k], rtol=1e-15)
    p = np.asarray([0.4, 0.2, 0.2, 0.1, 0.1])
    s = opt._summaries(losses, aux, spec, p)
    good = [0, 2, 4]  # neither failed nor lost
    np.testing.assert_allclose(s["rms_e1_late"], (p[good, None] * rms[good]).sum(0) / p[good].sum(), rtol=1e-15)
    np.testing.assert_allclose(s["sat_fraction"], (p[good, None] * rms[good]).sum(0) / p[good].sum() / 100,
                               rtol=1e-14)
    assert s["failure_rate"] == pytest.approx(0.2, rel=1e-15) and s["lost_rate"] == pytest.approx(0.1, rel=1e-15)
    assert s["rms_e1_late"] != plain["rms_e1_late"]
    with pytest.raises(ValueError, match=r"weights of shape \(4,\) for 5 validation realizations"):
        opt._summaries(losses, aux, spec, p[:4])


def test_realization_clip_caps_an_exploding_gradient_at_a_multiple_of_the_median():
    g = {"a": jnp.asarray([[3.0, 4.0], [0.6, 0.8], [1e5, 0.0], [np.nan, 1.0], [1.2, 1.6]]),
         "b": jnp.asarray([0.0, 0.0, 0.0, 0.0, 0.0])}
    ok = jnp.asarray([True, True, True, False, True])
    out, n = opt.cap_realization_grads(g, ok, 2.0)
    norms = np.hypot(*np.asarray(out["a"]).T)
    # usable norms 5, 1, 1e5, 2: median 3.5, cap 7: only the exploding one is scaled, in its direction
    assert int(n) == 1 and norms[2] == pytest.approx(7.0, rel=1e-12)
    np.testing.assert_array_equal(np.asarray(out["a"])[[0, 1, 4]], np.asarray(g["a"])[[0, 1, 4]])
    assert np.isnan(np.asarray(out["a"])[3, 0])  # a dropped row is left for the mask to drop
    assert np.asarray(out["a"])[2, 1] == 0.0
    # factor 1: the median realization sits exactly at the cap, is left as it is and is not counted
    out, n = opt.cap_realization_grads({"a": jnp.asarray([[1.0, 0.0], [0.0, 2.0], [3.0, 0.0]])},
                                       jnp.ones(3, bool), 1.0)
    assert int(n) == 1
    np.testing.assert_array_equal(np.asarray(out["a"]), [[1.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    with pytest.raises(ValueError, match="realization_clip"):
        opt.OptimizerConfig(realization_clip=-1.0)
    with pytest.raises(hj.ConfigError, match=r"\[optimizer\] realization_clip"):
        load_tuning(overrides={"optimizer": {"realization_clip": -2.0}})


@pytest.fixture(scope="module")
def tiny():
    cfg = hj.default_config().with_values(Q0_ON_COMMAND).with_sim(duration=T)
    space = make_space(cfg, "C1")
    spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=200, lambda_sat=1.0, lambda_effort=0.1,
                            lambda_chatter=0.1)
    prob = make_problem(cfg, "C1", space, spec, block=BLOCK)
    params_b, keys = draw(DIST, cfg, 0, range(2))
    theta0 = space.init_theta()
    refs = opt.auto_refs(prob, theta0, params_b, keys)  # every term ~1 for Table 2
    update = opt._cached_update(prob, OC, ITERS, opt.make_optimizer(OC, ITERS))
    state0 = opt.make_optimizer(OC, ITERS).init(theta0)
    return dataclasses.make_dataclass("Tiny", ["cfg", "space", "prob", "params_b", "keys", "theta0", "refs",
                                               "update", "state0"])(
        cfg, space, prob, params_b, keys, theta0, refs, update, state0)


def _mean_loss(t, theta, params_b=None, keys=None):
    losses, _ = t.prob.forward_fn()(theta, t.params_b if params_b is None else params_b,
                                    t.keys if keys is None else keys, t.refs)
    return float(jnp.mean(losses))


def test_gradient_matches_central_finite_differences(tiny):
    t = tiny
    _, _, info = t.update(t.theta0, t.state0, t.params_b, t.keys, t.refs)
    g = info["grad"]
    assert bool(info["applied"]) and np.isfinite(float(info["grad_norm"])) and float(info["grad_norm"]) > 0
    assert abs(float(info["loss"]) - _mean_loss(t, t.theta0)) < 1e-12
    space = t.space
    flat_g = np.asarray(space.ravel(g))
    gnorm = np.linalg.norm(flat_g)
    rng = np.random.default_rng(1)
    directions = [rng.normal(size=space.size)]
    names = space.names()
    # Coordinates across every kind of gain.  (The F3-network rates G_W3, G_V3, g_V3
    # are left to the random direction: they move v through zero, where tau = v/Ru
    # has a kink, so their one-coordinate differences are kink-limited at ~1e-3.)
    for name in ("k1[0]", "k2[1]", "k3[1]", "wo1[0]", "wo2[1]", "wc1[1]", "wc2[0]", "G_W2", "G_dc[1]", "g_dc"):
        e = np.zeros(space.size)
        e[names.index(name)] = 1.0
        directions.append(e)
    for d in directions:
        d = d / np.linalg.norm(d)
        dd = space.unravel(jnp.asarray(d))
        ad = float(flat_g @ d)
        errs = []
        # Two steps (in log-gain units): a kink or the closed loop's amplified rounding
        # can spoil one difference quotient, rarely both.
        for h in (1e-5, 1e-6):
            plus = {k: t.theta0[k] + h * dd[k] for k in space.keys}
            minus = {k: t.theta0[k] - h * dd[k] for k in space.keys}
            errs.append(abs((_mean_loss(t, plus) - _mean_loss(t, minus)) / (2 * h) - ad))
        assert min(errs) <= 1e-4 * abs(ad) + 1e-7 * gnorm, (names[int(np.argmax(np.abs(d)))], ad, errs)


def test_one_pass_gives_the_normalizers_and_the_validation_of_two(tiny):
    """auto_refs_and_validate (what ``build`` runs on the validation horizon) equals
    auto_refs then validate with those refs, bitwise, plain and weighted; and the refs
    matter there (unit refs give another objective), so the losses were normalized again."""
    t = tiny
    refs = opt.auto_refs(t.prob, t.theta0, t.params_b, t.keys)
    for w in (None, np.array([0.25, 0.75])):
        got_refs, got = opt.auto_refs_and_validate(t.prob, t.theta0, t.params_b, t.keys, weights=w)
        for a, b in zip(jax.tree_util.tree_leaves(got_refs), jax.tree_util.tree_leaves(refs)):
            np.testing.assert_array_equal(a, b)
        assert got == opt.validate(t.prob, t.theta0, t.params_b, t.keys, refs, w)
    unit = opt.validate(t.prob, t.theta0, t.params_b, t.keys, ob.unit_refs(2))
    assert abs(unit["objective"] - got["objective"]) > 0.1 * abs(got["objective"])


def test_gradient_with_and_without_checkpointing_agree(tiny):  # a second gradient compile
    t = tiny
    _, _, info = t.update(t.theta0, t.state0, t.params_b, t.keys, t.refs)
    # the plain reverse-mode gradient: no rematerialization, and blocks of one step, so that its
    # scan is a flat one over the 500 steps: XLA compiles it in ~60 % of the time of blocks of 25
    # (56 s against 97 s in a loaded plain run of this file, 2026-12-25). The steps, and the order
    # the gradient sums them in, are the same either way.
    nock = dataclasses.replace(t.prob, checkpoint=False, block=1)
    assert nock.sim.checkpoint is False and t.prob.sim.checkpoint is True
    assert (nock.sim.record_every, t.prob.sim.record_every) == (1, BLOCK)
    (losses, _), grads = nock.grad_fn()(t.theta0, t.params_b, t.keys, t.refs)
    g_nock = np.asarray(t.space.ravel(jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), grads)))
    g_ck = np.asarray(t.space.ravel(info["grad"]))
    assert np.max(np.abs(g_nock - g_ck)) <= 1e-12 * np.max(np.abs(g_ck))
    assert abs(float(jnp.mean(losses)) - float(info["loss"])) <= 1e-14 * abs(float(info["loss"]))


def test_update_on_the_bound_stays_in_the_box(tiny):
    t = tiny
    lo, hi = t.space.log_bounds()
    for edge in (hi, lo):
        theta, _, info = t.update(edge, t.state0, t.params_b, t.keys, t.refs)
        assert bool(info["applied"])
        for k in t.space.keys:
            th = np.asarray(theta[k])
            assert np.all(th <= np.asarray(hi[k])) and np.all(th >= np.asarray(lo[k])), k
        moved = any(np.any(np.asarray(theta[k]) != np.asarray(edge[k])) for k in t.space.keys)
        assert moved  # the coordinates whose gradient points inside did move


def _poison(params_b, i, beta=1e16):
    b = np.asarray(params_b.plant.beta).copy()
    b[i] = beta
    return dataclasses.replace(params_b, plant=dataclasses.replace(params_b.plant, beta=jnp.asarray(b)))


def test_a_diverging_realization_never_poisons_the_gains(tiny):
    t = tiny
    bad = _poison(t.params_b, 1)
    theta, state, info = t.update(t.theta0, t.state0, bad, t.keys, t.refs)
    assert int(info["n_failed"]) == 1
    flat = np.asarray(t.space.ravel(theta))
    assert np.all(np.isfinite(flat))
    # realization 0 alone decides the step: realization 1 (failed) is dropped, not skipped over
    assert bool(info["applied"]) and int(info["n_dropped"]) == 1
    assert np.isfinite(float(info["grad_norm"])) and float(info["grad_norm"]) > 0
    assert not np.array_equal(flat, np.asarray(t.space.ravel(t.theta0)))
    # every realization diverging: nothing usable, the update is skipped, theta unchanged
    worst = _poison(bad, 0)
    theta2, state2, info2 = t.update(t.theta0, t.state0, worst, t.keys, t.refs)
    assert int(info2["n_failed"]) == 2
    assert np.all(np.isfinite(np.asarray(t.space.ravel(theta2))))
    assert not bool(info2["applied"]) and int(info2["n_dropped"]) == 2
    np.testing.assert_array_equal(np.asarray(t.space.ravel(theta2)), np.asarray(t.space.ravel(t.theta0)))
    same(state2, t.state0)


def _setup(t, draw_batch, patience=0, fingerprint="tiny"):
    return opt.TrainSetup(problem=t.prob, optimizer=OC, draw_batch=draw_batch, params_v=t.params_b, keys_v=t.keys,
                          refs=t.refs, iterations=ITERS, val_every=2, patience=patience, checkpoint_every=2,
                          fingerprint=fingerprint)


def _strip(history):
    """The history without its timings, as text (NaN == NaN there)."""
    return json.dumps(without_timings(history), sort_keys=True)


def test_resume_equals_an_uninterrupted_run(tiny, tmp_path):
    t = tiny

    def batches(i):
        return draw(DIST, t.cfg, 0, range(2 * i, 2 * i + 2))

    full = opt.train(_setup(t, batches), t.theta0, checkpoint_dir=tmp_path / "a")

    def crashing(i):
        if i == 3:
            raise Crash  # after the checkpoint of iteration 2, before iteration 4
        return batches(i)

    with pytest.raises(Crash):
        opt.train(_setup(t, crashing), t.theta0, checkpoint_dir=tmp_path / "b")
    with pytest.raises(ValueError, match="different tuning setup"):
        opt.train(_setup(t, batches, fingerprint="other"), t.theta0, checkpoint_dir=tmp_path / "b", resume=True)
    resumed = opt.train(_setup(t, batches), t.theta0, checkpoint_dir=tmp_path / "b", resume=True)
    assert resumed.iterations_done == full.iterations_done == ITERS
    for name in ("best_theta", "theta", "opt_state"):
        same(getattr(full, name), getattr(resumed, name))  # bitwise
    assert resumed.best_val == full.best_val and resumed.best_iteration == full.best_iteration
    assert _strip(resumed.history) == _strip(full.history)


def test_a_few_iterations_lower_the_training_loss(tiny):
    t = tiny
    res = opt.train(_setup(t, lambda i: (t.params_b, t.keys)), t.theta0)
    before = _mean_loss(t, t.theta0)
    after = _mean_loss(t, res.theta)
    assert res.skipped == []
    assert after < 0.9 * before, (before, after)
    # the best-validation gains (validation = the same batch here) are no worse than the start
    assert res.best_val <= res.history[0]["val_score"]
    # and they are inside the box
    g = t.space.gains(res.best_theta)
    for k in t.space.keys:
        assert np.all(np.asarray(g[k]) >= t.space.lo[k]) and np.all(np.asarray(g[k]) <= t.space.hi[k])
    assert math.isfinite(res.best_val)


@pytest.mark.slow  # ~100 s (the preset's 2 s gradient compiled); the tiny problem's loss test above stays in CI
def test_quick_preset_iterations_lower_the_training_loss():
    """Two iterations of the --quick preset's own problem (2 s horizon from the paper's
    initial state, its objective and optimizer) lower the training loss of their batch."""
    from tuning.run import build

    tcfg = load_tuning(overrides={"tuning": {"iterations": 2}, "validation": {"every": 2, "n": 2}}, preset="quick")
    ctx = build(hj.default_config(), tcfg)
    s = ctx.setup
    assert ctx.cfg.sim["duration"] == 2.0 and ctx.problem.spec.n_startup == 10_000
    batch = s.draw_batch(0)
    res = opt.train(dataclasses.replace(s, draw_batch=lambda i: batch), ctx.theta0)
    fwd = ctx.problem.forward_fn()
    before = float(jnp.mean(fwd(ctx.theta0, *batch, s.refs)[0]))
    after = float(jnp.mean(fwd(res.theta, *batch, s.refs)[0]))
    assert res.skipped == [] and abs(before - res.history[1]["loss"]) < 1e-12 * before
    assert after < 0.9 * before, (before, after)  # 0.98 -> 0.78 here (0.70 after three)


SHARD_SCRIPT = r'''
import sys, math
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 2
import hydrojax as hj
from tuning import objective as ob, optimize as opt
from tuning.problem import make_problem
from tuning.realizations import draw
from tuning.space import make_space
from hydrojax.simulation import batch_sharding
# the module's `tiny` setup, built here on two host devices
T, BLOCK, ITERS = float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
DIST = eval(sys.argv[5])
cfg = hj.default_config().with_values({"scenario": {"q0": [1.05, 0.5]}}).with_sim(duration=T)
space = make_space(cfg, "C1")
spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=200, lambda_sat=1.0, lambda_effort=0.1, lambda_chatter=0.1)
prob = make_problem(cfg, "C1", space, spec, block=BLOCK)
params_b, keys = draw(DIST, cfg, 0, range(2))
assert batch_sharding(2) is not None and batch_sharding(3) is None
theta0 = space.init_theta()
refs = opt.auto_refs(prob, theta0, params_b, keys)
oc = opt.OptimizerConfig(learning_rate=0.05, warmup=0, schedule="cosine")
o = opt.make_optimizer(oc, ITERS)
update = opt.make_update(prob, o)
theta, state = theta0, o.init(theta0)
infos = []
for _ in range(2):  # twice: the second call reuses the first's compiled layout
    theta, state, info = update(theta, state, params_b, keys, refs)
    infos.append(info)
losses, aux = prob.forward_fn()(theta, params_b, keys, refs)
assert len(losses.sharding.device_set) == 2
np.savez(sys.argv[1], losses0=np.asarray(infos[0]["losses"]), gnorm=np.asarray(infos[0]["grad_norm"]),
         losses=np.asarray(losses),
         **{"theta_" + k: np.asarray(v) for k, v in theta.items()},
         **{"refs_" + k: np.asarray(v) for k, v in refs._asdict().items()})
'''


@pytest.mark.slow  # ~50 s, a subprocess compiling a gradient; the sweep engine's 1 == 2 devices stays in CI
def test_tuning_batches_split_over_two_host_devices_equal_one_device(tiny, tmp_path):
    """`hydrojax tune` runs with one host device per core: the reference scales, the
    update and the forward pass of the `tiny` setup shard its batch 1 + 1 over two host
    devices (a subprocess) and give the numbers of this one-device process."""
    import os
    import subprocess
    import sys
    t = tiny
    # the script builds the fixture's optimizer and objective again: they must not drift apart
    assert OC == opt.OptimizerConfig(learning_rate=0.05, warmup=0, schedule="cosine")
    assert t.prob.spec == ob.ObjectiveSpec(n_steps=t.cfg.n_steps, n_startup=200, lambda_sat=1.0, lambda_effort=0.1,
                                           lambda_chatter=0.1)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", SHARD_SCRIPT, str(tmp_path / "d2.npz"), repr(T), str(BLOCK),
                             str(ITERS), repr(DIST)], env=env)
    try:  # the one-device numbers meanwhile (the update is the module's, compiled once)
        theta, state = t.theta0, t.state0
        infos = []
        for _ in range(2):
            theta, state, info = t.update(theta, state, t.params_b, t.keys, t.refs)
            infos.append(info)
        losses, _ = t.prob.forward_fn()(theta, t.params_b, t.keys, t.refs)
        one = {"losses0": np.asarray(infos[0]["losses"]), "gnorm": np.asarray(infos[0]["grad_norm"]),
               "losses": np.asarray(losses),
               **{"theta_" + k: np.asarray(v) for k, v in theta.items()},
               **{"refs_" + k: np.asarray(v) for k, v in t.refs._asdict().items()}}
        assert proc.wait(timeout=600) == 0, "the 2-device run failed"
    finally:
        proc.kill()  # a no-op for a process that has exited
    two = dict(np.load(tmp_path / "d2.npz"))
    assert set(one) == set(two)
    assert np.all(np.isfinite(one["losses"])) and float(one["gnorm"]) > 0
    # the batch reductions (gradient sum, global norm) may add in another order;
    # Adam's g / sqrt(v) carries that rounding into theta at ~1e-11, and the losses at
    # the updated gains with it (1.7e-11 measured); at the starting gains they agree to 1e-12.
    # theta = log(g / g0) is ~0 for a gain that barely moved (ke: 2e-12 after two steps), so
    # its rounding is judged in log-gain units: 1e-10 = the gains agree to 1e-10 relative.
    for k in one:
        np.testing.assert_allclose(two[k], one[k], rtol=1e-12 if k.startswith(("losses0", "gnorm", "refs")) else 1e-9,
                                   atol=1e-10 if k.startswith("theta_") else 1e-14, err_msg=k)


def _scripted_problem():
    """A problem whose per-realization losses, gradients and failed / lost flags are the batch's
    own (pb["loss"], pb["g"], pb["failed"], pb["lost"]): nothing is simulated."""
    space = GainSpace(keys=("k1",), lo={"k1": np.array([0.1, 0.1])}, hi={"k1": np.array([10.0, 10.0])},
                      init={"k1": np.array([1.0, 1.0])})
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0)

    def vg(theta, pb, keys, refs):
        B = pb["loss"].shape[0]
        aux = {"excluded": pb["failed"] | pb["lost"], "failed": pb["failed"], "lost": pb["lost"],
               "rms_e1_late": jnp.zeros((B, 2)), "sat_fraction": jnp.zeros((B, 2))}
        return (pb["loss"] + 0.0 * jnp.sum(theta["k1"]), aux), {"k1": pb["g"]}

    return NS(per_realization_grad=lambda: vg, spec=spec, space=space)


def _fake_update():
    prob = _scripted_problem()
    o = opt.make_optimizer(opt.OptimizerConfig(warmup=0, schedule="constant"), 10)
    return opt.make_update(prob, o), o, prob.space


def _flag_batch(loss, g, failed, lost):
    return {"loss": jnp.asarray(loss, jnp.float64), "g": jnp.asarray(g, jnp.float64),
            "failed": jnp.asarray(failed), "lost": jnp.asarray(lost)}


def _batch(loss, g, excl):
    """A batch whose excluded realizations are failed ones (none lost)."""
    return _flag_batch(loss, g, excl, np.zeros(len(excl), bool))


def test_excluded_realizations_give_no_gradient_and_a_skipped_update_changes_nothing():
    update, o, space = _fake_update()
    theta0 = space.init_theta()
    keys = jnp.zeros((2, 2), jnp.uint32)
    s0 = o.init(theta0)
    # an excluded (failed / lost) realization with a finite, large gradient: not used
    th1, s1, info = update(theta0, s0, _batch([1.0, 10.0], [[1.0, 2.0], [100.0, -100.0]], [False, True]), keys, None)
    assert bool(info["applied"]) and int(info["n_dropped"]) == 1
    np.testing.assert_array_equal(info["grad"]["k1"], [1.0, 2.0])
    assert float(info["loss"]) == 5.5  # ... but its (finite) loss counts in the reported batch loss
    # every realization excluded (finite gradients): skipped, theta and the optimizer state unchanged,
    # from a state whose Adam moments are not zero (an applied zero gradient would still move theta)
    th2, s2, info = update(th1, s1, _batch([10.0, 10.0], [[1.0, 2.0], [3.0, 4.0]], [True, True]), keys, None)
    assert not bool(info["applied"]) and int(info["n_dropped"]) == 2
    same(th2, th1)
    same(s2, s1)
    # a realization with a non-finite gradient is dropped; the other one alone decides the step
    th3, s3, info = update(th1, s1, _batch([1.0, 1.0], [[np.inf, 0.0], [3.0, 4.0]], [False, False]), keys, None)
    assert bool(info["applied"]) and int(info["n_dropped"]) == 1
    np.testing.assert_array_equal(info["grad"]["k1"], [3.0, 4.0])
    # no finite loss at all: the batch loss is NaN (it read 0.0, a perfect batch), the update skipped
    th4, s4, info = update(th1, s1, _batch([np.nan, np.inf], [[1.0, 2.0], [3.0, 4.0]], [False, False]), keys, None)
    assert not bool(info["applied"]) and np.isnan(float(info["loss"]))
    same(th4, th1)
    # finite per-realization gradients whose aggregate's norm overflows (1e200^2): skipped too, state kept
    th5, s5, info = update(th1, s1, _batch([1.0, 1.0], [[1e200, 1e200], [1e200, 1e200]], [False, False]), keys,
                           None)
    assert not bool(info["applied"]) and int(info["n_dropped"]) == 0 and float(info["grad_norm"]) == np.inf
    same(th5, th1)
    same(s5, s1)


SCORES = [1.0, 0.5, 0.7, 0.4, 0.6, 0.6, 0.3, 0.2, 0.1]  # validation score after iteration i


def _scripted(monkeypatch, patience=2, iterations=8, crash_at=None):
    def update(theta, opt_state, params_b, keys, refs):
        info = {"loss": 0.0, "grad_norm": 1.0, "applied": True, "n_dropped": 0, "n_capped": 0, "n_failed": 0,
                "n_lost": 0, "rms_e1_late": np.zeros((2, 2))}
        return {"k1": theta["k1"] + 1.0}, opt_state, info

    monkeypatch.setattr(opt, "_cached_update", lambda prob, oc, total, o: update)

    class Setup(opt.TrainSetup):
        def validate(self, theta):
            s = SCORES[int(round(float(np.asarray(theta["k1"])[0])))]
            return {"objective": s, "score": s, "rms_e1_late": [s, s], "sat_fraction": [0.0, 0.0],
                    "failure_rate": 0.0, "lost_rate": 0.0}

    def draw_batch(i):
        if crash_at is not None and i == crash_at:
            raise KeyboardInterrupt
        return None, None

    return Setup(problem=None, optimizer=opt.OptimizerConfig(warmup=0), draw_batch=draw_batch, params_v=None,
                 keys_v=None, refs=None, iterations=iterations, val_every=1, patience=patience, checkpoint_every=1,
                 fingerprint="scripted")


THETA0 = {"k1": jnp.zeros(2)}


def test_best_validation_and_early_stopping_follow_the_scores(monkeypatch):
    r = opt.train(_scripted(monkeypatch), THETA0)
    # best 0.4 at iteration 3; 0.6, 0.6 are two validations without improvement: stop after 5
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (3, 0.4, 5, True)
    np.testing.assert_array_equal(r.best_theta["k1"], [3.0, 3.0])
    np.testing.assert_array_equal(r.theta["k1"], [5.0, 5.0])
    r = opt.train(_scripted(monkeypatch, patience=0), THETA0)  # never stops: the best is the last, 0.1 at 8
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (8, 0.1, 8, False)


def test_resume_keeps_the_early_stopping_counter(monkeypatch, tmp_path):
    full = opt.train(_scripted(monkeypatch), THETA0, checkpoint_dir=tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):  # dies while drawing iteration 5's batch (bad = 1 stored)
        opt.train(_scripted(monkeypatch, crash_at=4), THETA0, checkpoint_dir=tmp_path / "b")
    res = opt.train(_scripted(monkeypatch), THETA0, checkpoint_dir=tmp_path / "b", resume=True)
    assert (res.best_iteration, res.iterations_done, res.stopped_early) == \
        (full.best_iteration, full.iterations_done, full.stopped_early) == (3, 5, True)
    # it goes on from the stored theta (iteration 4's), not from the best one (iteration 3's)
    same(res.theta, full.theta)
    same(res.best_theta, full.best_theta)


def test_a_stratified_validations_failed_and_lost_rates_are_weighted_shares():
    """The failed and lost rates of a stratified validation are each stratum's weight, not
    the plain share of the sample (0.25 each here)."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0))
    aux = {"failed": np.asarray([False, True, False, False]), "lost": np.asarray([False, False, True, False]),
           "rms_e1_late": np.ones((4, 2)), "sat_fraction": np.zeros((4, 2))}
    s = opt._summaries(np.asarray([0.5, 10.0, 10.0, 0.7]), aux, spec, np.asarray([0.1, 0.6, 0.2, 0.1]))
    assert s["failure_rate"] == pytest.approx(0.6, rel=1e-15) and s["lost_rate"] == pytest.approx(0.2, rel=1e-15)


def test_a_score_equal_to_the_best_is_no_improvement(monkeypatch):
    """A validation that only ties the best (a plateau: skipped updates leave theta, and so
    the score, unchanged) keeps the earlier best and counts toward the early stop."""
    monkeypatch.setitem(globals(), "SCORES", [1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5])
    r = opt.train(_scripted(monkeypatch), THETA0)
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (1, 0.5, 3, True)
    np.testing.assert_array_equal(r.best_theta["k1"], [1.0, 1.0])


def test_the_optimizer_clips_the_global_norm_then_adam_then_the_schedule():
    """make_optimizer = clip_by_global_norm -> Adam -> warm-up + cosine learning rate, against a
    numpy Adam: a per-leaf or per-element clip, or a constant step, gives other updates."""
    oc = opt.OptimizerConfig(learning_rate=0.1, warmup=2, schedule="cosine", final_fraction=0.1, clip_norm=1.0)
    total = 6
    o = opt.make_optimizer(oc, total)
    grads = [{"a": np.array([3.0, 0.0]), "b": np.array(4.0)}, {"a": np.array([0.3, -0.1]), "b": np.array(0.2)},
             {"a": np.array([-2.0, 1.0]), "b": np.array(0.5)}, {"a": np.array([0.1, 0.1]), "b": np.array(-0.1)},
             {"a": np.array([0.0, 5.0]), "b": np.array(0.0)}, {"a": np.array([0.2, -0.3]), "b": np.array(0.1)}]
    peak, end, warm = 0.1, 0.01, 2
    lrs = [0.01 + (peak - 0.01) * k / warm if k < warm else
           end + (peak - end) * 0.5 * (1 + np.cos(np.pi * (k - warm) / (total - warm))) for k in range(total)]
    theta = {"a": jnp.zeros(2), "b": jnp.zeros(())}
    state = o.init(theta)
    m = {k: np.zeros_like(v) for k, v in grads[0].items()}
    v = {k: np.zeros_like(x) for k, x in grads[0].items()}
    for k, g in enumerate(grads):
        with jax.numpy_dtype_promotion("standard"):  # as make_update: optax's int32 step count
            upd, state = o.update({n: jnp.asarray(x) for n, x in g.items()}, state, theta)
        norm = np.sqrt(sum(np.sum(x ** 2) for x in g.values()))
        gc = {n: x * min(1.0, 1.0 / norm) for n, x in g.items()}
        for n in g:
            m[n] = 0.9 * m[n] + 0.1 * gc[n]
            v[n] = 0.999 * v[n] + 0.001 * gc[n] ** 2
            want = -lrs[k] * (m[n] / (1 - 0.9 ** (k + 1))) / (np.sqrt(v[n] / (1 - 0.999 ** (k + 1))) + 1e-8)
            np.testing.assert_allclose(np.asarray(upd[n]), want, rtol=1e-6, atol=1e-12,  # optax: a float32 lr
                                       err_msg=f"{n} step {k}")


def _recorded_train(monkeypatch, iterations, val_every, skip_at=(), log=None, **kw):
    """train() on a scripted update (theta k1 counts the applied updates; n_failed 1, n_lost 2)
    and validation scores SCORES[k1]."""
    calls = []

    def update(theta, opt_state, params_b, keys, refs):
        calls.append(1)
        applied = len(calls) not in skip_at
        info = {"loss": 0.0, "grad_norm": 1.0, "applied": applied, "n_dropped": 0 if applied else 2, "n_capped": 0,
                "n_failed": 1, "n_lost": 2, "rms_e1_late": np.zeros((2, 2))}
        return ({"k1": theta["k1"] + 1.0} if applied else theta), opt_state, info

    setup = _scripted(monkeypatch, iterations=iterations, **kw)  # its validation scores; our update
    monkeypatch.setattr(opt, "_cached_update", lambda prob, oc, total, o: update)
    return opt.train(dataclasses.replace(setup, val_every=val_every), THETA0, log=log)


def test_history_rows_skipped_updates_and_the_last_iterations_validation(monkeypatch):
    r = _recorded_train(monkeypatch, iterations=5, val_every=2, skip_at=(3,), patience=0)
    assert r.skipped == [3] and [h["applied"] for h in r.history] == [None, True, True, False, True, True]
    assert [h["iteration"] for h in r.history if "val_score" in h] == [0, 2, 4, 5]  # the last one always
    assert [(h["n_failed"], h["n_lost"]) for h in r.history[1:]] == [(1, 2)] * 5
    assert r.history[3]["n_dropped"] == 2 and r.n_validations == 4
    np.testing.assert_array_equal(r.theta["k1"], [4.0, 4.0])  # the skipped update moved nothing


def test_min_delta_is_a_relative_improvement(monkeypatch):
    """min_delta = 0.2: from 10, a score must go below 8 to count (9.0 does not, though it is
    more than 0.2 lower); patience 1 then stops at once, keeping the start."""
    monkeypatch.setitem(globals(), "SCORES", [10.0, 9.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    r = opt.train(dataclasses.replace(_scripted(monkeypatch, patience=1), min_delta=0.2), THETA0)
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (0, 10.0, 1, True)
    monkeypatch.setitem(globals(), "SCORES", [10.0, 7.9, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    r = opt.train(dataclasses.replace(_scripted(monkeypatch, patience=1), min_delta=0.2), THETA0)
    assert (r.best_iteration, r.iterations_done, r.stopped_early) == (1, 2, True)  # 7.0 > 7.9 x 0.8


def test_min_delta_is_relative_to_the_size_of_a_negative_score_too(monkeypatch):
    """The "logratio" objective scores below 0 once the error is below Table 2's.  There
    best x (1 - min_delta) moved the bar towards 0, and worse scores (-1.9 after -2.0)
    counted as improvements: now a score must beat best - min_delta |best|."""
    monkeypatch.setitem(globals(), "SCORES", [-2.0, -1.9, -1.85, -1.81, -1.5, -1.0, -1.0, -1.0, -1.0])
    r = opt.train(dataclasses.replace(_scripted(monkeypatch, patience=2), min_delta=0.1), THETA0)
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (0, -2.0, 2, True)
    monkeypatch.setitem(globals(), "SCORES", [-2.0, -2.1, -2.3, -2.6, -1.0, -1.0, -1.0, -1.0, -1.0])
    r = opt.train(dataclasses.replace(_scripted(monkeypatch, patience=2), min_delta=0.1), THETA0)
    assert (r.best_iteration, r.best_val) == (3, -2.6)  # -2.1 is not 10 % better than -2.0; -2.3 is; -2.6 too
    assert opt.improves(-2.3, -2.0, 0.1) and not opt.improves(-2.1, -2.0, 0.1)
    assert opt.improves(5.0, float("inf"), 0.1) and not opt.improves(float("nan"), 1.0, 0.0)
    assert not opt.improves(1.0, 1.0, 0.0) and opt.improves(-1e-9, 0.0, 0.5)


def test_saturation_counts_in_the_score_where_the_reference_never_saturates():
    """A reference (the starting gains) that never saturates gave a relative excess of 0 for
    any share: 99 % saturated scored as well as none.  Below SAT_FLOOR the excess is taken
    over the floor."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0), lambda_sat=1.0)
    ref = {"rms_e1_late": [1e-3, 1e-3], "sat_fraction": [0.0, 0.0], "failure_rate": 0.0, "lost_rate": 0.0}
    score = lambda share: opt.validation_score(dict(ref, sat_fraction=[share, 0.0]), "rms_e1_late", ref, spec)
    assert score(0.0) == score(opt.SAT_FLOOR) == 1.0
    assert score(0.99) == pytest.approx(1.0 + 0.5 * (0.99 / opt.SAT_FLOOR - 1.0))
    # above the floor, as before: the excess relative to the reference's own share
    ref2 = dict(ref, sat_fraction=[0.1, 0.1])
    assert opt.validation_score(dict(ref2, sat_fraction=[0.15, 0.1]), "rms_e1_late", ref2, spec) == \
        pytest.approx(1.0 + 0.5 * 0.5)


def test_no_measurable_reference_scale_is_a_config_error_not_a_traceback():
    """Every validation realization failing with the starting gains is decided by the inputs
    (config, distribution, gains): a ConfigError, which the command line prints on one line
    (exit 2), rather than a RuntimeError and its traceback."""
    import hydrojax as hj
    from tuning.optimize import _refs_from_pass
    with pytest.raises(hj.ConfigError, match=r"every validation realization fails .* \[objective\] ref_scale "
                                             r"and sat_ref"):
        _refs_from_pass({"excluded": np.ones(3, bool)}, jnp.float64, None, None)


def test_an_infinite_score_is_no_improvement_on_an_infinite_best(monkeypatch):
    """Starting gains whose validation scores inf (every realization failing): a later inf (or
    NaN) is no improvement, so it neither becomes the best iteration nor resets the early
    stop's count; the first finite score is one."""
    inf = float("inf")
    assert not opt.improves(inf, inf, 0.0) and not opt.improves(float("nan"), inf, 0.0)
    monkeypatch.setitem(globals(), "SCORES", [inf, inf, inf, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0])
    r = opt.train(_scripted(monkeypatch, patience=2), THETA0)
    assert (r.best_iteration, r.best_val, r.iterations_done, r.stopped_early) == (0, inf, 2, True)
    monkeypatch.setitem(globals(), "SCORES", [inf, inf, 0.5, 0.6, 0.4, 0.3, 0.2, 0.1, 0.0])
    r = opt.train(_scripted(monkeypatch, patience=2), THETA0)
    assert (r.best_iteration, r.best_val) == (8, 0.0)


def test_one_non_finite_loss_leaves_the_batch_loss_of_the_others():
    """A realization whose loss is not finite is dropped from the reported batch loss (the
    mean of the finite ones), which is NaN only when none is finite."""
    update, o, space = _fake_update()
    theta0 = space.init_theta()
    keys = jnp.zeros((2, 2), jnp.uint32)
    _, _, info = update(theta0, o.init(theta0), _batch([2.0, np.inf], [[1.0, 2.0], [3.0, 4.0]], [False, False]),
                        keys, None)
    assert float(info["loss"]) == 2.0 and bool(info["applied"]) and int(info["n_dropped"]) == 1
    np.testing.assert_array_equal(info["grad"]["k1"], [1.0, 2.0])


def test_a_reference_saturating_less_than_the_floor_is_compared_with_the_floor():
    """A reference share of saturation above 0 but below SAT_FLOOR = 1e-3 (1e-4 here) counts
    as the floor: a 2 % share is 19 x the floor over it (score 1 + 0.5 x 19 with lambda_sat
    1 and equal joints), not 199 x over the reference's 1e-4."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0), lambda_sat=1.0)
    ref = {"rms_e1_late": [1e-3, 1e-3], "sat_fraction": [1e-4, 0.0], "failure_rate": 0.0, "lost_rate": 0.0}
    got = opt.validation_score(dict(ref, sat_fraction=[0.02, 0.0]), "rms_e1_late", ref, spec)
    assert got == pytest.approx(1.0 + 0.5 * 19.0, rel=1e-12)
    assert opt.validation_score(dict(ref, sat_fraction=[1e-3, 0.0]), "rms_e1_late", ref, spec) == 1.0


def test_the_last_iteration_is_checkpointed_whatever_checkpoint_every_says(monkeypatch, tmp_path):
    """checkpoint_every = 0 (only at the end), or one that the last iteration is no multiple of
    (3 with 5 iterations), or an early stop between two: the checkpoint holds the iteration
    training ended at, and resuming it trains nothing more."""
    for every, iterations, patience, end in ((0, 5, 0, 5), (3, 5, 0, 5), (4, 8, 2, 5)):
        d = tmp_path / f"{every}_{iterations}"
        setup = dataclasses.replace(_scripted(monkeypatch, patience=patience, iterations=iterations),
                                    checkpoint_every=every)
        r = opt.train(setup, THETA0, checkpoint_dir=d)
        assert r.iterations_done == end
        meta = json.loads(str(np.load(d / opt.CHECKPOINT_NAME)["meta"]))
        assert meta["iteration"] == end and len(meta["history"]) == end + 1
        again = opt.train(setup, THETA0, checkpoint_dir=d, resume=True)
        assert again.iterations_done == end and _strip(again.history) == _strip(r.history)
        same(again.theta, r.theta)


def _adam_steps(oc, total, grads, lrs):
    """make_optimizer(oc, total)'s updates for ``grads`` against a numpy global-norm clip at
    oc.clip_norm, Adam with oc.b1 and oc.b2 and the learning rates ``lrs``."""
    o = opt.make_optimizer(oc, total)
    theta = {k: jnp.zeros_like(jnp.asarray(v)) for k, v in grads[0].items()}
    state = o.init(theta)
    m = {k: np.zeros_like(v) for k, v in grads[0].items()}
    v = {k: np.zeros_like(x) for k, x in grads[0].items()}
    for k, g in enumerate(grads):
        with jax.numpy_dtype_promotion("standard"):
            upd, state = o.update({n: jnp.asarray(x) for n, x in g.items()}, state, theta)
        norm = np.sqrt(sum(np.sum(x ** 2) for x in g.values()))
        gc = {n: x * min(1.0, oc.clip_norm / norm) for n, x in g.items()}
        for n in g:
            m[n] = oc.b1 * m[n] + (1 - oc.b1) * gc[n]
            v[n] = oc.b2 * v[n] + (1 - oc.b2) * gc[n] ** 2
            want = -lrs[k] * (m[n] / (1 - oc.b1 ** (k + 1))) / (np.sqrt(v[n] / (1 - oc.b2 ** (k + 1))) + 1e-8)
            np.testing.assert_allclose(np.asarray(upd[n]), want, rtol=1e-6, atol=1e-12, err_msg=f"{n} step {k}")


def test_the_optimizer_takes_its_clip_norm_betas_and_constant_schedule_from_the_config():
    """[optimizer] clip_norm, b1, b2 other than the defaults reach optax (a clip at 1 or
    Adam's default b2 give other steps), and the 'constant' schedule warms up linearly from
    10 % of the peak over ``warmup`` steps, then stays at the peak."""
    oc = opt.OptimizerConfig(learning_rate=0.2, warmup=2, schedule="constant", clip_norm=0.5, b1=0.8, b2=0.9)
    grads = [{"a": np.array([3.0, 0.0]), "b": np.array(4.0)}, {"a": np.array([0.3, -0.1]), "b": np.array(0.2)},
             {"a": np.array([-2.0, 1.0]), "b": np.array(0.5)}, {"a": np.array([0.1, 0.1]), "b": np.array(-0.1)},
             {"a": np.array([0.0, 5.0]), "b": np.array(0.0)}]
    _adam_steps(oc, 5, grads, [0.02, 0.11, 0.2, 0.2, 0.2])


def test_the_constant_schedule_without_warmup_starts_at_the_peak():
    """[optimizer] warmup = 0 means no warm-up (OptimizerConfig: "iterations of linear warm-up"): as the
    cosine schedule does, the constant one's first step is the peak, not 10 % of it (it was, until
    2026-12-25)."""
    grads = [{"a": np.array([0.3, -0.1])}, {"a": np.array([-0.2, 0.4])}, {"a": np.array([0.1, 0.1])}]
    _adam_steps(opt.OptimizerConfig(learning_rate=0.2, warmup=0, schedule="constant"), 3, grads, [0.2, 0.2, 0.2])


def test_a_warmup_longer_than_the_run_reaches_the_peak_at_the_last_step():
    """warmup >= iterations is cut to iterations - 1, so the cosine schedule's peak is the
    last step's rate (not a warm-up the run never finishes); constant gradients make each
    Adam step the rate itself."""
    oc = opt.OptimizerConfig(learning_rate=0.1, warmup=10, schedule="cosine", final_fraction=0.1)
    # one iteration: no warm-up at all, its one step is the peak
    for total, want in ((3, [0.01, 0.055, 0.1]), (1, [0.1])):
        o = opt.make_optimizer(oc, total)
        theta = {"a": jnp.zeros(())}
        state = o.init(theta)
        rates = []
        for _ in range(total):
            with jax.numpy_dtype_promotion("standard"):
                upd, state = o.update({"a": jnp.asarray(0.5)}, state, theta)
            rates.append(-float(upd["a"]))
        np.testing.assert_allclose(rates, want, rtol=1e-6, err_msg=str(total))


def _flag_update(realization_clip=0.0, oc=None):
    """The scripted problem, an optimizer config (its realization_clip) and its optimizer, for an
    update made through _cached_update as train() makes it."""
    prob = _scripted_problem()
    oc = oc or opt.OptimizerConfig(warmup=0, schedule="constant", realization_clip=realization_clip)
    o = opt.make_optimizer(oc, 10)
    return prob, oc, o, prob.space


def test_the_update_train_uses_caps_with_the_configs_realization_clip_and_counts_lost():
    """[optimizer] realization_clip reaches the update train() compiles (_cached_update), which
    is cached per optimizer config (a second config on the same problem is not given the
    first one's update); n_lost counts the lost realizations, n_failed the failed ones."""
    prob, oc0, o0, space = _flag_update(0.0)
    oc2 = dataclasses.replace(oc0, realization_clip=2.0)
    o2 = opt.make_optimizer(oc2, 10)
    theta0 = space.init_theta()
    keys = jnp.zeros((4, 2), jnp.uint32)
    batch = _flag_batch([1.0, 1.0, 1.0, 1.0], [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [100.0, 0.0]],
                        [False, False, False, False], [False, False, False, False])
    plain = opt._cached_update(prob, oc0, 10, o0)
    _, _, info = plain(theta0, o0.init(theta0), batch, keys, None)
    assert int(info["n_capped"]) == 0
    np.testing.assert_allclose(info["grad"]["k1"], [103.0 / 4, 0.0], rtol=1e-15)
    capped = opt._cached_update(prob, oc2, 10, o2)
    _, _, info = capped(theta0, o2.init(theta0), batch, keys, None)
    assert int(info["n_capped"]) == 1  # norms 1, 1, 1, 100: median 1, cap 2
    np.testing.assert_allclose(info["grad"]["k1"], [5.0 / 4, 0.0], rtol=1e-15)
    flags = _flag_batch([1.0, 2.0, 3.0, 4.0], [[1.0, 0.0]] * 4, [True, False, False, False],
                        [False, True, True, False])
    _, _, info = plain(theta0, o0.init(theta0), flags, keys, None)
    assert (int(info["n_failed"]), int(info["n_lost"]), int(info["n_dropped"])) == (1, 2, 3)


def test_the_reference_scales_are_each_terms_mean_over_the_usable_realizations():
    """_refs_from_pass: each normalizer is its own raw term's mean over the realizations that
    are not excluded; a term that is 0 for them is normalized by 1 (per joint for tracking);
    ref_scale [rad] is squared into the tracking normalizer, sat_ref replaces the measured one."""
    from tuning.optimize import _refs_from_pass
    aux = {"excluded": np.asarray([False, True, False]),
           "raw": {"track": np.asarray([[1.0, 0.0], [100.0, 100.0], [3.0, 0.0]]),
                   "sat": np.asarray([[0.0, 0.0], [5.0, 5.0], [0.0, 0.0]]),
                   "effort": np.asarray([[2.0, 4.0], [50.0, 50.0], [6.0, 8.0]]),
                   "chatter": np.asarray([[0.5, 0.5], [70.0, 70.0], [2.5, 2.5]])}}
    r = _refs_from_pass(aux, jnp.float64, None, None)
    np.testing.assert_array_equal(r.track, [2.0, 1.0])  # joint 2's tracking term is 0: normalized by 1
    assert (float(r.sat), float(r.effort), float(r.chatter)) == (1.0, 5.0, 1.5)
    r = _refs_from_pass(aux, jnp.float64, [1e-3, 2e-3], 0.25)
    np.testing.assert_allclose(r.track, [1e-6, 4e-6], rtol=1e-15)
    assert float(r.sat) == 0.25 and float(r.effort) == 5.0


def test_a_joint_whose_reference_rms_is_zero_is_scored_by_its_own_rms():
    """validation_score: a reference late RMS of 0 on a joint divides by 1, not by 0 (which
    made the whole score inf or NaN)."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0))
    ref = {"rms_e1_late": [0.0, 2e-3], "sat_fraction": [0.1, 0.1], "failure_rate": 0.0, "lost_rate": 0.0}
    got = opt.validation_score(dict(ref, rms_e1_late=[1e-3, 1e-3]), "rms_e1_late", ref, spec)
    assert got == pytest.approx(0.5 * 1e-3 + 0.5 * 0.5, rel=1e-12)


def test_a_fresh_train_ignores_a_checkpoint_in_its_folder(monkeypatch, tmp_path):
    """resume=False starts at iteration 0 even where a checkpoint of the same setup lies: a
    run stopped early there, trained again without early stopping, runs all its iterations."""
    r = opt.train(_scripted(monkeypatch), THETA0, checkpoint_dir=tmp_path)
    assert (r.iterations_done, r.stopped_early) == (5, True)
    again = opt.train(_scripted(monkeypatch, patience=0), THETA0, checkpoint_dir=tmp_path)
    assert (again.iterations_done, again.stopped_early, again.best_iteration) == (8, False, 8)
    assert len(again.history) == 9


def test_history_rows_carry_the_updates_counts_and_the_batch_mean_per_joint(monkeypatch):
    """Each history row takes n_capped and n_dropped from the update's own entries, and
    train_rms_e1_late is the batch's mean per joint (over realizations, not over joints)."""
    def update(theta, opt_state, params_b, keys, refs):
        info = {"loss": 0.5, "grad_norm": 2.0, "applied": True, "n_dropped": 2, "n_capped": 1, "n_failed": 0,
                "n_lost": 0, "rms_e1_late": np.asarray([[1.0, 10.0], [2.0, 20.0], [6.0, 60.0]])}
        return {"k1": theta["k1"] + 1.0}, opt_state, info

    setup = _scripted(monkeypatch, patience=0, iterations=2)
    monkeypatch.setattr(opt, "_cached_update", lambda prob, oc, total, o: update)
    r = opt.train(setup, THETA0)
    for row in r.history[1:]:
        assert (row["n_capped"], row["n_dropped"]) == (1, 2)
        assert row["train_rms_e1_late"] == [3.0, 30.0]


def test_validate_many_summarizes_each_gain_set_with_the_stratified_weights():
    """validate_many (what the baselines choose with): gain set g's summaries are its own
    losses and metrics, weighted as a stratified validation weights them, as TrainSetup's
    validate_many passes its val_weights on."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0))
    losses = np.asarray([[1.0, 3.0], [5.0, 9.0]])
    rms = np.asarray([[[1.0, 2.0], [3.0, 4.0]], [[10.0, 20.0], [30.0, 40.0]]])
    aux = {"failed": np.zeros((2, 2), bool), "lost": np.asarray([[False, False], [False, True]]),
           "rms_e1_late": rms, "sat_fraction": rms / 100, "raw": None}
    prob = NS(forward_many=lambda thetas, pv, kv, refs, chunk: (losses, aux), spec=spec)
    w = np.asarray([0.25, 0.75])
    got = opt.validate_many(prob, ["a", "b"], None, None, None, 4, w)
    assert [v["objective"] for v in got] == [2.0, 7.0]  # the mean aggregate of each gain set's own losses
    np.testing.assert_allclose(got[0]["rms_e1_late"], [2.5, 3.5], rtol=1e-15)  # 0.25 x row 0 + 0.75 x row 1
    np.testing.assert_allclose(got[1]["rms_e1_late"], [10.0, 20.0], rtol=1e-15)  # row 1 lost
    assert got[1]["lost_rate"] == 0.75
    setup = opt.TrainSetup(problem=prob, optimizer=OC, draw_batch=None, params_v=None, keys_v=None, refs=None,
                           iterations=1, val_weights=w)
    vs = setup.validate_many(["a", "b"], 4)
    assert [v["score"] for v in vs] == [2.0, 7.0] and vs[0]["rms_e1_late"] == got[0]["rms_e1_late"]


def test_a_plain_validations_means_leave_out_the_failed_and_lost_realizations():
    """_summaries without weights: the late RMS and saturated share are plain means over the
    realizations that neither fail nor lose the arm (finite losses are not enough), the
    objective the aggregate over the finite losses."""
    spec = ob.ObjectiveSpec(n_steps=100, n_startup=10, joint_weights=(1.0, 1.0))
    rms = np.asarray([[1.0, 2.0], [30.0, 40.0], [3.0, 6.0], [70.0, 80.0]])
    aux = {"failed": np.asarray([False, True, False, False]), "lost": np.asarray([False, False, False, True]),
           "rms_e1_late": rms, "sat_fraction": rms / 100}
    s = opt._summaries(np.asarray([0.5, 10.0, 1.5, 10.0]), aux, spec)
    np.testing.assert_allclose(s["rms_e1_late"], [2.0, 4.0], rtol=1e-15)
    np.testing.assert_allclose(s["sat_fraction"], [0.02, 0.04], rtol=1e-14)
    assert (s["objective"], s["failure_rate"], s["lost_rate"]) == (5.5, 0.25, 0.25)
    # nor is neither failing nor losing the arm: a non-finite loss leaves its metrics out too, plain or weighted
    none = np.zeros(4, bool)
    for w in (None, np.full(4, 0.25)):
        with np.errstate(invalid="ignore"):  # the objective's weight 0 x inf, masked out
            s = opt._summaries(np.asarray([0.5, np.inf, 1.5, np.nan]), dict(aux, failed=none, lost=none), spec, w)
        np.testing.assert_allclose(s["rms_e1_late"], [2.0, 4.0], rtol=1e-15)
        assert (s["objective"], s["failure_rate"], s["lost_rate"]) == (1.0, 0.0, 0.0)


def test_iteration_i_trains_on_batch_i_and_a_resume_goes_on_from_the_stored_iteration(monkeypatch, tmp_path):
    """train() draws batch i for its iteration i + 1 (the batch depends on (seed, i) only), and a
    run resumed from the checkpoint of iteration 2 draws batches 2 and 3, not 0 again."""
    drawn = []

    def recorded(setup):
        def draw_batch(i):
            drawn.append(i)
            return setup.draw_batch(i)
        return dataclasses.replace(setup, draw_batch=draw_batch)

    with pytest.raises(KeyboardInterrupt):
        opt.train(recorded(_scripted(monkeypatch, patience=0, iterations=4, crash_at=2)), THETA0,
                  checkpoint_dir=tmp_path)
    assert drawn == [0, 1, 2]
    drawn.clear()
    r = opt.train(recorded(_scripted(monkeypatch, patience=0, iterations=4)), THETA0, checkpoint_dir=tmp_path,
                  resume=True)
    assert drawn == [2, 3] and r.iterations_done == 4 and [h["iteration"] for h in r.history] == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(r.theta["k1"], [4.0, 4.0])


def test_the_progress_bar_counts_from_the_resumed_iteration_and_shows_each_validation(monkeypatch, tmp_path,
                                                                                      fake_bars):
    """progress=True: a bar of ``iterations`` steps, one step per iteration, each showing the
    batch loss, the validation score on a validated iteration ("-" otherwise) and the best so
    far; a resumed run's bar starts at the checkpoint's iteration."""
    setup = dataclasses.replace(_scripted(monkeypatch, patience=0, iterations=4), val_every=2)
    opt.train(setup, THETA0, progress=True)
    (bar,) = fake_bars
    assert (bar.total, bar.initial, bar.updates, bar.closed) == (4, 0, [1, 1, 1, 1], True)
    assert [(p["loss"], p["|g|"], p["val"], p["best"]) for p in bar.posts] == [
        ("0", "1", "-", "1"), ("0", "1", "0.7", "0.7"), ("0", "1", "-", "0.7"), ("0", "1", "0.6", "0.6")]
    with pytest.raises(KeyboardInterrupt):
        opt.train(dataclasses.replace(setup, draw_batch=_scripted(monkeypatch, crash_at=3).draw_batch), THETA0,
                  checkpoint_dir=tmp_path)
    opt.train(setup, THETA0, checkpoint_dir=tmp_path, resume=True, progress=True)
    bar = fake_bars[-1]
    assert (bar.total, bar.initial, bar.updates, bar.n, bar.closed) == (4, 3, [1], 4, True)
    assert [(p["val"], p["best"]) for p in bar.posts] == [("0.6", "0.6")]


def test_checkpoints_are_written_every_checkpoint_every_iterations_and_at_the_end(monkeypatch, tmp_path):
    """checkpoint_every = 3 over 7 iterations: checkpoints of iterations 3, 6 and 7 (the last),
    each holding the state of its own iteration and the setup's fingerprint and description (what
    a refused --resume names); no checkpoint directory, none written."""
    saved = []
    real = opt._save_checkpoint
    monkeypatch.setattr(opt, "_save_checkpoint", lambda path, st: (saved.append(
        (st["iteration"], len(st["history"]), float(np.asarray(st["theta"]["k1"])[0]))), real(path, st)))
    setup = dataclasses.replace(_scripted(monkeypatch, patience=0, iterations=7), checkpoint_every=3,
                                setup_description={"[tuning] seed": "7"})
    opt.train(setup, THETA0, checkpoint_dir=tmp_path)
    assert saved == [(3, 4, 3.0), (6, 7, 6.0), (7, 8, 7.0)]
    assert opt.checkpoint_setup(tmp_path / opt.CHECKPOINT_NAME) == {"fingerprint": "scripted",
                                                                     "setup": {"[tuning] seed": "7"}}
    saved.clear()
    opt.train(setup, THETA0)
    assert saved == []


def test_the_log_names_a_skipped_iteration_with_its_dropped_count_and_a_resumes_iteration(monkeypatch, tmp_path):
    """A skipped update is logged with its iteration and the batch's dropped count (2 here, not
    its failed count 1); a resume names the checkpoint's iteration (4), not its best one (3)."""
    lines = []
    _recorded_train(monkeypatch, iterations=4, val_every=2, skip_at=(3,), patience=0, log=lines.append)
    assert lines == ["iteration 3: no usable gradient (2 of the batch dropped: non-finite, failed or lost); "
                     "update skipped"]
    with pytest.raises(KeyboardInterrupt):
        opt.train(_scripted(monkeypatch, crash_at=4), THETA0, checkpoint_dir=tmp_path)
    lines.clear()
    opt.train(_scripted(monkeypatch), THETA0, checkpoint_dir=tmp_path, resume=True, log=lines.append)
    assert lines == [f"resuming from {tmp_path / opt.CHECKPOINT_NAME} at iteration 4"]


def test_each_validated_row_carries_each_field_of_its_own_validation(monkeypatch):
    """History rows 0 (the start, from validate_start) and 2 (a validation) take each val_* field
    from its own entry of the validation; the best is chosen on the score, not the objective (the
    start's objective 10 would make iteration 2's worse score 7 an improvement)."""
    base = _scripted(monkeypatch, patience=0, iterations=2)

    class Setup(opt.TrainSetup):
        def validate(self, theta):
            k = float(np.asarray(theta["k1"])[0])
            return {"objective": 10.0 + k, "score": 5.0 + k, "rms_e1_late": [20.0 + k, 21.0 + k],
                    "sat_fraction": [0.3 + k, 0.4 + k], "failure_rate": 0.05 + k, "lost_rate": 0.07 + k}

    setup = Setup(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
    setup = dataclasses.replace(setup, val_every=2)
    r = opt.train(setup, THETA0)
    for row, k in ((r.history[0], 0.0), (r.history[2], 2.0)):
        assert (row["val_objective"], row["val_score"], row["val_rms_e1_late"], row["val_sat_fraction"],
                row["val_failure_rate"], row["val_lost_rate"]) == \
            (10.0 + k, 5.0 + k, [20.0 + k, 21.0 + k], [0.3 + k, 0.4 + k], 0.05 + k, 0.07 + k)
    assert "val_score" not in r.history[1]
    assert (r.best_val, r.best_iteration) == (5.0, 0)


def test_a_crash_while_writing_a_checkpoint_leaves_the_previous_one(monkeypatch, tmp_path):
    """The checkpoint is written atomically: killed while writing iteration 2's, the folder keeps
    iteration 1's whole (no partial file, no temporary left over), and resuming it ends as an
    uninterrupted run."""
    setup = dataclasses.replace(_scripted(monkeypatch, patience=0, iterations=3), checkpoint_every=1)
    full = opt.train(setup, THETA0)
    real, calls = os.replace, []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise Crash
        return real(src, dst)

    monkeypatch.setattr(io.os, "replace", replace)
    with pytest.raises(Crash):
        opt.train(setup, THETA0, checkpoint_dir=tmp_path)
    monkeypatch.setattr(io.os, "replace", real)
    assert sorted(p.name for p in tmp_path.iterdir()) == [opt.CHECKPOINT_NAME]
    meta = json.loads(str(np.load(tmp_path / opt.CHECKPOINT_NAME)["meta"]))
    assert meta["iteration"] == 1 and len(meta["history"]) == 2
    again = opt.train(setup, THETA0, checkpoint_dir=tmp_path, resume=True)
    assert again.iterations_done == 3 and _strip(again.history) == _strip(full.history)
    same(again.theta, full.theta)
