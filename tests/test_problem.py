"""tuning.problem: a Problem equal field by field to an earlier one is that one, with what
it compiled; any difference in a field that changes the computation makes a new one. Also
its simulation settings, the two gradient modes, one realization's loss and flags, and the
pairing of gain sets with realizations (scripted runs: nothing long is compiled)."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from tuning import objective as ob
from tuning import problem as pr
from tuning.realizations import draw
from tuning.space import make_space


def _make(cfg=None, keys=None, n_startup=100, block=25, checkpoint=True, grad_mode="reverse"):
    cfg = cfg or hj.default_config().with_sim(duration=0.05)
    space = make_space(cfg, "C1", keys=keys)
    spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=n_startup)
    return pr.make_problem(cfg, "C1", space, spec, block=block, checkpoint=checkpoint, grad_mode=grad_mode)


def test_an_equal_problem_is_the_earlier_one_with_its_compiled_functions():
    a = _make()
    fwd = a.forward_fn()  # nothing is compiled until called: this test compiles nothing
    b = _make()  # built again from scratch: new Config, GainSpace and spec objects
    assert b is a and b.forward_fn() is fwd and b.records_fn(5) is a.records_fn(5)
    assert a.records_fn(5) is not a.records_fn(10)
    base = hj.default_config().with_sim(duration=0.05)
    others = [_make(keys=["k1", "k2"]), _make(n_startup=101), _make(block=50), _make(checkpoint=False),
              _make(grad_mode="forward"),
              _make(cfg=base.with_sim(duration=0.06)),
              _make(cfg=base.with_values({"plant": {"JL": 12.0}})),  # a constant, not only the shapes
              _make(cfg=base.with_values({"gains": {"k1": [30.0, 30.0]}}))]
    for o in others:
        assert o is not a and o.forward_fn() is not fwd
    assert len({id(o) for o in others}) == len(others)
    # a box that differs in one bound is another problem (the projection bakes it in)
    s = a.space
    lo = dict(s.lo, k1=np.asarray(s.lo["k1"]) * 0.5)
    c = pr.make_problem(a.cfg, "C1", dataclasses.replace(s, lo=lo), a.spec, block=a.block)
    assert c is not a


def test_only_the_last_eight_are_kept():
    a = _make(n_startup=450)
    for k in range(7):  # a and seven others: the last eight made (8 itself, not just _MADE_MAX)
        _make(n_startup=451 + k)
    assert _make(n_startup=450) is a
    first = _make(n_startup=10)
    for k in range(pr._MADE_MAX):
        _make(n_startup=11 + k)
    again = _make(n_startup=10)
    assert again is not first and again.spec == first.spec
    assert len(pr._MADE) <= pr._MADE_MAX


def test_the_cache_keeps_the_eight_last_used_and_puts_a_new_one_in():
    for k in range(pr._MADE_MAX + 1):  # fill it with others
        _make(n_startup=200 + k)
    a = _make(n_startup=300)
    assert _make(n_startup=300) is a  # the newest is kept, whatever was there
    for k in range(pr._MADE_MAX - 1):
        _make(n_startup=301 + k)
    assert _make(n_startup=300) is a  # used again: the last used of eight
    _make(n_startup=400)  # evicts the least recently used, which is not a
    assert _make(n_startup=300) is a


def test_default_block_is_the_nice_size_nearest_sqrt_n_in_ratio_and_at_least_10():
    assert [pr.default_block(n) for n in (50, 100, 500, 1369, 2000, 10000, 60000)] == \
        [10, 10, 20, 50, 50, 100, 250]  # 1369: sqrt 37 is nearer 50 than 25 in ratio (not in difference)


def test_the_problems_simulation_settings_and_grad_mode():
    """The forward/gradient run keeps no records, checkpoints as asked, in blocks of `block` steps
    (the scan block is record_every); records_fn(k) records every k-th step; an unknown
    grad_mode is refused."""
    for ck in (True, False):
        p = _make(block=25, checkpoint=ck)
        assert (p.sim.record, p.sim.checkpoint, p.sim.record_every, p.sim.n_steps) == (False, ck, 25, 500)
    p = _make()
    theta = jax.tree_util.tree_map(lambda x: x[None], p.space.init_theta())
    params_b, keys = draw("robustness", p.cfg, 0, range(1))
    one = jax.tree_util.tree_map(lambda x: x[0], params_b)
    recs = jax.eval_shape(p.records_fn(5), theta, one, keys[0])  # traced, not compiled
    assert recs["t"].shape == (1, 500 // 5 + 1)
    with pytest.raises(ValueError, match=r"^grad_mode = 'backward'; allowed: reverse, forward$"):
        pr.Problem(cfg=p.cfg, controller="C1", space=p.space, spec=p.spec, block=25, grad_mode="backward")


def test_forward_mode_gives_the_reverse_mode_loss_and_gradient():
    """grad_mode='forward' (one jvp per tuned scalar, vmapped, the primal once) and 'reverse'
    (value_and_grad) give the same loss, aux and gradient, per realization: on a Problem whose
    realization loss is scripted (no simulation), against the analytic gradient."""

    class Scripted(pr.Problem):
        def loss_one(self, theta, params, key, refs):
            flat = self.space.ravel(theta)
            w = jnp.arange(1.0, flat.shape[0] + 1.0) * params
            return jnp.sum(w * flat ** 2) + jnp.sin(flat[0]), {"x0": flat[0] * params}

    base = _make(keys=["k1", "G_W2"])
    space = base.space
    theta = jax.tree_util.tree_map(lambda x: x + 0.1, space.init_theta())
    flat = np.asarray(space.ravel(theta))
    params_b = jnp.asarray([1.0, 3.0])
    keys = jnp.zeros((2, 2), jnp.uint32)
    got = {}
    for mode in pr.GRAD_MODES:
        prob = Scripted(cfg=base.cfg, controller="C1", space=space, spec=base.spec, block=25, grad_mode=mode)
        (loss, aux), g = jax.jit(prob.per_realization_grad())(theta, params_b, keys, None)
        got[mode] = (np.asarray(loss), np.asarray(aux["x0"]), np.asarray(jax.vmap(space.ravel)(g)))
    w = np.arange(1.0, flat.size + 1.0)
    for b, p in enumerate((1.0, 3.0)):
        want = 2 * w * p * flat
        want[0] += np.cos(flat[0])
        for mode in pr.GRAD_MODES:
            loss, x0, g = got[mode]
            np.testing.assert_allclose(loss[b], np.sum(w * p * flat ** 2) + np.sin(flat[0]), rtol=1e-13)
            np.testing.assert_allclose(x0[b], flat[0] * p, rtol=1e-13)
            np.testing.assert_allclose(g[b], want, rtol=1e-13, err_msg=mode)


def test_loss_one_flags_failed_lost_and_excluded_and_passes_the_summary_on():
    """aux of one realization (the core's run scripted): failed is the health check's, lost an
    |e1| beyond lost_threshold in a run that did not fail, excluded either; the failure
    reason, max |e1| and the metrics summary are the run's."""

    base = _make()

    class Scripted(pr.Problem):
        def run_one(self, theta, params, key):
            alive, emax = params
            acc = ob.init_acc(2, jnp.float64)._replace(emax=jnp.asarray([emax, 0.0]))
            summ = {"rms_e1_late": jnp.asarray([emax, 2.0]), "sat_fraction": jnp.asarray([0.25, 0.5])}
            return NS(extra=acc, health=NS(alive=jnp.asarray(alive), reason=jnp.asarray(0 if alive else 3)),
                      metrics=NS(summary=lambda sim: summ))

    spec = dataclasses.replace(base.spec, lost_threshold=0.5)
    prob = Scripted(cfg=base.cfg, controller="C1", space=base.space, spec=spec, block=25)
    refs = ob.unit_refs(2)
    theta = base.space.init_theta()
    rows = {}
    for name, params in (("ok", (True, 0.1)), ("lost", (True, 0.9)), ("failed", (False, 0.9))):
        loss, aux = prob.loss_one(theta, params, None, refs)
        rows[name] = (bool(aux["failed"]), bool(aux["lost"]), bool(aux["excluded"]), int(aux["fail_reason"]))
        assert float(aux["max_abs_e1"][0]) == params[1]
        np.testing.assert_array_equal(aux["rms_e1_late"], [params[1], 2.0])
        np.testing.assert_array_equal(aux["sat_fraction"], [0.25, 0.5])
        assert (float(loss) == spec.fail_penalty) == (name != "ok")
    assert rows == {"ok": (False, False, False, 0), "lost": (False, True, True, 0), "failed": (True, False, True, 3)}


def test_forward_many_pairs_every_gain_set_with_every_realization_in_calls_of_one_size():
    """G x B pairs in ceil(G B / chunk) calls of one size, none over chunk (for one device),
    the last padded and trimmed; losses (G, B) and aux (G, B, ...) of the right pairs."""
    base = _make()
    prob = pr.Problem(cfg=base.cfg, controller="C1", space=base.space, spec=base.spec, block=25)
    sizes = []

    def fake(th, pb, keys, refs):  # loss = 10 * gain set + realization, from what each pair got
        sizes.append(keys.shape[0])
        return th["k1"][:, 0] * 10.0 + pb + keys[:, 0], {"pair": jnp.stack([th["k1"][:, 0], pb], 1)}

    object.__setattr__(prob, "_pairs", fake)
    G, B = 5, 4
    thetas = [{"k1": jnp.asarray([float(g), 0.0])} for g in range(G)]
    params_b = jnp.arange(B, dtype=jnp.float64)
    # realization b's key goes with its params (100 b in the key's first column)
    keys = jnp.stack([100.0 * jnp.arange(B, dtype=jnp.float64), jnp.zeros(B, jnp.float64)], 1)
    losses, aux = prob.forward_many(thetas, params_b, keys, None, 8)
    nd = len(jax.local_devices())
    assert len(sizes) == 3 and len(set(sizes)) == 1 and (nd > 1 or sizes[0] <= 8)
    np.testing.assert_array_equal(losses, 10.0 * np.arange(G)[:, None] + 101.0 * np.arange(B)[None, :])
    assert aux["pair"].shape == (G, B, 2)
    np.testing.assert_array_equal(aux["pair"][..., 0], np.repeat(np.arange(G)[:, None], B, 1))
    # 16 pairs in calls of 8: two calls, not a third of padding
    sizes.clear()
    losses, _ = prob.forward_many(thetas[:4], params_b, keys, None, 8)
    assert sizes == [8, 8] or nd > 4
    np.testing.assert_array_equal(losses, 10.0 * np.arange(4)[:, None] + 101.0 * np.arange(B)[None, :])


def test_make_problem_without_a_block_takes_the_default_for_its_step_count():
    """2000 steps: sqrt 44.7 -> 50 (1000 steps would give 25)."""
    cfg = hj.default_config().with_sim(duration=0.2)
    space = make_space(cfg, "C1")
    p = pr.make_problem(cfg, "C1", space, ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=0))
    assert cfg.n_steps == 2000 and p.block == pr.default_block(2000) == 50 and p.sim.record_every == 50


def test_forward_many_gives_each_device_two_pairs_at_least():
    """One gain set on one realization: a call of two pairs a device (the second the padding),
    trimmed to losses (1, 1)."""
    base = _make()
    prob = pr.Problem(cfg=base.cfg, controller="C1", space=base.space, spec=base.spec, block=25)
    sizes = []

    def fake(th, pb, keys, refs):
        sizes.append(keys.shape[0])
        return th["k1"][:, 0] * 10.0 + pb, {}

    object.__setattr__(prob, "_pairs", fake)
    losses, _ = prob.forward_many([{"k1": jnp.asarray([3.0, 0.0])}], jnp.asarray([7.0]), jnp.zeros((1, 2)), None, 8)
    assert sizes == [2 * len(jax.local_devices())]
    np.testing.assert_array_equal(losses, [[37.0]])


def test_forward_mode_gradient_in_float32():
    """The jvp basis is in theta's dtype: a float32 theta differentiates in forward mode as in reverse."""

    class Scripted(pr.Problem):
        def loss_one(self, theta, params, key, refs):
            flat = self.space.ravel(theta)
            return jnp.sum(params * flat ** 2), {}

    base = _make(keys=["k1", "G_W2"])
    theta = jax.tree_util.tree_map(lambda x: (x + 0.25).astype(jnp.float32), base.space.init_theta())
    params_b = jnp.asarray([1.0, 3.0], jnp.float32)
    keys = jnp.zeros((2, 2), jnp.uint32)
    got = []
    for mode in pr.GRAD_MODES:
        prob = Scripted(cfg=base.cfg, controller="C1", space=base.space, spec=base.spec, block=25, grad_mode=mode)
        (loss, _), g = prob.per_realization_grad()(theta, params_b, keys, None)
        flat = jax.vmap(base.space.ravel)(g)
        assert flat.dtype == jnp.float32, mode
        got.append(np.asarray(flat))
    np.testing.assert_allclose(got[1], got[0], rtol=1e-6)
    np.testing.assert_allclose(got[0], np.repeat([[0.5], [1.5]], 3, 1), rtol=1e-6)  # 2 p theta
