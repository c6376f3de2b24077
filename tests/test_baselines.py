"""The equal-budget baselines (tuning.baselines) and the shared candidate calls they
run on (Problem.forward_many): a candidate's score is that of a call of its own,
whichever call and other candidates it shared (bitwise under `hydrojax tune`'s
numerics at the shapes tested, to rounding in general).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from tuning import baselines as bl
from tuning.config import load_tuning
from tuning_common import Q0_ON_COMMAND

CHUNK = 4  # (candidate, realization) pairs per call: one compiled shape for every test here
OVER = {"tuning": {"duration": 0.03, "startup": 0.01, "batch": 2, "iterations": 2, "keys": ["k1", "wo1"]},
        "validation": {"n": 3, "every": 1, "duration": 0.0, "patience": 0},
        "evaluation": {"n": 0, "duration": 0.0}, "baseline": {"methods": []}}


@pytest.fixture(scope="module")
def ctx():
    from tuning.run import build
    return build(hj.default_config().with_values(Q0_ON_COMMAND), load_tuning(overrides=OVER))


def _thetas(ctx, n, seed=4):
    """Table 2, then random search's candidates 1 .. n-1: log-uniform in the box, one draw."""
    space = ctx.problem.space
    lo, hi = space.flat_log_bounds(ctx.problem.dtype)
    u = jax.random.uniform(jax.random.PRNGKey(seed), (n, space.size), dtype=lo.dtype)
    return [ctx.theta0] + [space.unravel(lo + (hi - lo) * u[i]) for i in range(1, n)]


def test_random_candidates_do_not_depend_on_the_budget(ctx):
    """The candidate count follows the measured cost ratio, which follows the machine's load:
    a run given fewer candidates searches the first of the same ones (JAX's partitionable
    threefry, its default, makes row c of one draw independent of the draw's length; this
    fails if that default changes).  So a lower ratio shortens the list, it does not redraw it."""
    space, dtype = ctx.problem.space, ctx.problem.dtype
    a, b = bl.random_candidates(space, dtype, 3, 5), bl.random_candidates(space, dtype, 3, 9)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:5])
    lo, hi = space.flat_log_bounds(dtype)
    assert np.all(np.asarray(b) >= np.asarray(lo)) and np.all(np.asarray(b) <= np.asarray(hi))
    assert len({tuple(np.asarray(r).tolist()) for r in b}) == 9
    assert not np.array_equal(np.asarray(bl.random_candidates(space, dtype, 4, 5)), np.asarray(a))


SHARED_SCRIPT = r'''
import sys
from hydrojax.host import configure_host
configure_host(devices=2)  # as `hydrojax tune`: both cores, FMA contraction off
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 2
import hydrojax as hj
from tuning.config import load_tuning
from tuning.run import build
over = {"tuning": {"duration": 0.02, "startup": 0.01, "batch": 4, "iterations": 1, "keys": ["k1", "wo1"]},
        "validation": {"n": 2, "every": 1, "duration": 0.0, "patience": 0},
        "evaluation": {"n": 0, "duration": 0.0}, "baseline": {"methods": []}}
ctx = build(hj.default_config().with_values({"scenario": {"q0": [1.05, 0.5]}}), load_tuning(overrides=over))
prob, st = ctx.problem, ctx.setup
params_b, keys = st.draw_batch(0)
space = prob.space
lo, hi = space.flat_log_bounds(prob.dtype)
u = jax.random.uniform(jax.random.PRNGKey(4), (5, space.size), dtype=lo.dtype)
thetas = [ctx.theta0] + [space.unravel(lo + (hi - lo) * u[i]) for i in range(1, 5)]
alone = [jax.device_get(prob.forward_fn()(th, params_b, keys, st.refs)) for th in thetas]
assert len({float(a[0][0]) for a in alone}) == 5  # the gain sets differ: a mixed-up pairing shows
# 20 pairs in 3 calls of 8 (4 a device): gain sets split across calls, the last call padded;
# every call gives each device at least two realizations, as forward_fn's 2 + 2 (one alone
# on a device compiles to other code, which rounds differently in the last bit)
losses, aux = prob.forward_many(thetas, params_b, keys, st.refs, 8)
assert losses.shape == (5, 4) and aux["rms_e1_late"].shape == (5, 4, 2)
for g, (l1, a1) in enumerate(alone):
    assert np.array_equal(losses[g], l1), (g, losses[g], l1)
    for k in ("rms_e1_late", "sat_fraction", "failed", "lost", "max_abs_e1"):
        assert np.array_equal(aux[k][g], a1[k]), (g, k)
print("ok")
'''


@pytest.mark.slow  # ~100 s (a subprocess compiles its own problem); to rounding in-process below
def test_shared_calls_give_each_gain_set_its_own_call_bitwise():
    """forward_many = one forward_fn call per gain set, bitwise, in calls that split gain sets
    and pad the last, under `hydrojax tune`'s numerics (two host devices, FMA contraction
    off: a subprocess)."""
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", SHARED_SCRIPT], env=dict(env, JAX_PLATFORMS="cpu"),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout[-2000:] + r.stderr[-4000:]


def test_shared_calls_match_one_call_per_gain_set_with_fma(ctx):
    """The same in this process, where XLA may contract multiply-adds differently for the two
    call shapes: equal to rounding; and validate_many is validate of each gain set."""
    prob, st = ctx.problem, ctx.setup
    params_b, keys = st.draw_batch(0)
    thetas = _thetas(ctx, 3)
    losses, aux = prob.forward_many(thetas, params_b, keys, st.refs, CHUNK)
    assert losses.shape == (3, 2) and aux["rms_e1_late"].shape == (3, 2, 2)
    # the gain sets give different losses, so a mixed-up pairing would show
    assert np.abs(np.diff(np.asarray(losses), axis=0)).min() > 1e-6 * np.abs(np.asarray(losses)).max()
    for g, th in enumerate(thetas):
        l1, a1 = prob.forward_fn()(th, params_b, keys, st.refs)
        np.testing.assert_allclose(losses[g], l1, rtol=1e-12)
        np.testing.assert_allclose(aux["rms_e1_late"][g], a1["rms_e1_late"], rtol=1e-12)
    for v, th in zip(st.validate_many(thetas[:2], CHUNK), thetas[:2]):
        one = st.validate(th)
        assert v.keys() == one.keys()
        for k in v:
            np.testing.assert_allclose(v[k], one[k], rtol=1e-12, err_msg=k)


def test_random_search_scores_and_validates_as_one_candidate_at_a_time(ctx):
    """Each candidate's training score is batch_objective of it alone; the best n_validate by
    it are validated (TrainSetup.validate's scores) and the best of those wins."""
    st, space = ctx.setup, ctx.problem.space
    seen = []

    def val(thetas):
        seen.append(len(thetas))
        return [st.validate(th)["score"] for th in thetas]

    r = bl.random_search(ctx.problem, ctx.theta0, 5, 2, st.draw_batch(0), st.refs, val, seed=3, chunk=CHUNK)
    assert len(r.history) == 5 and r.n_forward == 10 and r.n_validations == 2 and seen == [2]
    cands = _thetas(ctx, 5, seed=3)  # the search's own draw: Table 2, then log-uniform in the box
    want = [bl.batch_objective(ctx.problem, th, *st.draw_batch(0), st.refs) for th in cands]
    assert [h["train_objective"] for h in r.history] == pytest.approx(want, rel=1e-12)
    top = np.argsort(want, kind="stable")[:2]
    assert ["val_score" in h for h in r.history] == [c in top for c in range(5)]
    best = min(top, key=lambda c: r.history[c]["val_score"])
    assert r.best_val == r.history[best]["val_score"] == st.validate(cands[best])["score"]
    np.testing.assert_array_equal(space.ravel(r.best_theta), space.ravel(cands[best]))


def test_cem_validates_its_generation_means_after_the_search(ctx):
    """CEM's validations, run together after its last generation, are those of the
    generation means it validates (the first is Table 2's) and choose the result."""
    st, space = ctx.setup, ctx.problem.space
    got = []

    def val(thetas):
        got.append(thetas)
        return [st.validate(th)["score"] for th in thetas]

    a = bl.cem(ctx.problem, ctx.theta0, 2, 2, 1, 0.5, 2, st.draw_batch, st.refs, val, seed=1, chunk=CHUNK)
    assert len(got) == 1 and len(got[0]) == 2 and a.n_forward == 2 * 2 * 2 and a.n_validations == 2
    assert [np.isfinite(h["val_score"]) for h in a.history] == [True, False, True]  # generations 0 and 2
    np.testing.assert_array_equal(space.ravel(got[0][0]), space.ravel(ctx.theta0))
    assert a.history[0]["val_score"] == st.validate(ctx.theta0)["score"]
    assert a.best_val == min(a.history[0]["val_score"], a.history[2]["val_score"])
    won = got[0][int(a.history[2]["val_score"] < a.history[0]["val_score"])]
    np.testing.assert_array_equal(space.ravel(a.best_theta), space.ravel(won))


def _scripted_quadratic(lopsided=False):
    """A scripted problem (no simulation): loss |log-gains - target|^2 of each candidate on a
    batch of 2; returns (problem, space, forward_many's seen candidate arrays, target).
    lopsided: a box not symmetric about the start in log space (as given [bounds] make it)."""
    from types import SimpleNamespace as NS


    from tuning import objective as ob
    from tuning.space import GainSpace
    if lopsided:
        space = GainSpace(keys=("k1", "G"), lo={"k1": np.array([0.5, 0.2]), "G": np.array(0.9)},
                          hi={"k1": np.array([10.0, 4.0]), "G": np.array(3.0)},
                          init={"k1": np.array([1.0, 1.0]), "G": np.array(1.0)})
    else:
        space = GainSpace(keys=("k1", "G"), lo={"k1": np.array([0.1, 0.1]), "G": np.array(0.5)},
                          hi={"k1": np.array([10.0, 10.0]), "G": np.array(2.0)},
                          init={"k1": np.array([1.0, 1.0]), "G": np.array(1.0)})
    target = np.array([1.5, -1.0, 0.6])
    seen = []

    def forward_many(thetas, params_b, keys, refs, chunk):
        flat = np.stack([np.asarray(space.ravel(t)) for t in thetas])
        seen.append(flat)
        loss = np.sum((flat - target) ** 2, axis=1)
        return np.repeat(loss[:, None], 2, axis=1), {}

    prob = NS(space=space, dtype=jnp.float64, spec=ob.ObjectiveSpec(n_steps=10, n_startup=0),
              forward_many=forward_many)
    return prob, space, seen, target


def test_cem_refits_to_its_elite_inside_the_box():
    """CEM on a scripted quadratic (no simulation): every candidate lies in the box, each
    generation's mean is the mean of its `elite` lowest-scoring candidates, and the search
    closes in on the minimum."""
    prob, space, seen, target = _scripted_quadratic()  # target inside the box (G: log 0.5 .. log 2)
    lo, hi = (np.asarray(b) for b in space.flat_log_bounds())
    got = []

    def val(thetas):
        got.extend(np.asarray(space.ravel(t)) for t in thetas)
        return [float(np.sum((np.asarray(space.ravel(t)) - target) ** 2)) for t in thetas]

    theta0 = space.init_theta()
    r = bl.cem(prob, theta0, 8, 10, 3, 1.0, 9, lambda g: (None, np.zeros((2, 2))), None, val, seed=0)
    assert len(seen) == 8 and len(got) == 9 and r.n_forward == 8 * 10 * 2
    for g, cand in enumerate(seen):
        assert np.all(cand >= lo) and np.all(cand <= hi), g
        scores = np.sum((cand - target) ** 2, axis=1)
        best = np.argsort(scores, kind="stable")[:3]
        np.testing.assert_allclose(got[g + 1], np.clip(cand[best].mean(0), lo, hi), rtol=1e-12, err_msg=g)
        assert r.history[g + 1]["best_train_objective"] == pytest.approx(scores.min(), rel=1e-12)
    assert r.best_val < 0.25 * val([theta0])[0]  # 0.21 against Table 2's 3.61


def test_cem_draws_its_batches_in_order_caps_its_first_spread_and_keeps_a_floor():
    """Generation g (1-based) scores on draw_batch(g - 1), the gradient run's batch of the same
    index; the first spread is at most half the box (init_std 100 from the box's centre:
    P(|z| > 1) = 32 % of the coordinates land on a bound, not the 62 % of a full box); and a
    single elite (std 0) still leaves a spread of 0.01 in log-gain units."""
    prob, space, seen, target = _scripted_quadratic()
    lo, hi = (np.asarray(b) for b in space.flat_log_bounds())
    asked = []

    def draw(g):
        asked.append(g)
        return None, np.zeros((2, 2))

    val = lambda thetas: [0.0] * len(thetas)  # noqa: E731
    bl.cem(prob, space.init_theta(), 3, 4000, 1, 100.0, 1, draw, None, val, seed=0)
    assert asked == [0, 1, 2]
    first = seen[0]
    on_bound = np.mean((first == lo) | (first == hi))
    assert 0.28 < on_bound < 0.36, on_bound
    for later in seen[1:]:
        inside = np.all((later > lo) & (later < hi), axis=1)
        np.testing.assert_allclose(later[inside].std(0), 0.01, rtol=0.1)


def test_random_search_validates_at_most_every_candidate():
    prob, space, seen, target = _scripted_quadratic()
    got = []

    def val(thetas):
        got.append(len(thetas))
        return [float(np.sum((np.asarray(space.ravel(t)) - target) ** 2)) for t in thetas]

    r = bl.random_search(prob, space.init_theta(), 3, 5, (None, np.zeros((2, 2))), None, val, seed=0)
    assert got == [3] and r.n_validations == 3 and r.n_forward == 3 * 2
    assert r.best_val == min(h["val_score"] for h in r.history)


def test_objective_of_leaves_out_non_finite_losses():
    """A realization whose loss is NaN or inf gets weight 0: the mean (or CVaR) of the others."""
    from tuning import objective as ob
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0)
    assert bl.objective_of(spec, np.array([1.0, np.nan, 3.0, np.inf])) == 2.0
    cvar = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.5)
    assert bl.objective_of(cvar, np.array([1.0, np.nan, 3.0, 2.0, 5.0])) == pytest.approx(4.0)
    assert bl.objective_of(spec, np.array([np.nan, np.inf])) == np.inf  # never the best candidate


def test_random_search_returns_the_best_on_validation_not_on_training():
    """The validated candidates are the n_validate best by training score; the winner, its gains
    and its score, is the best by validation even where training ranks it lower."""
    prob, space, seen, target = _scripted_quadratic()

    def val(thetas):  # validation disagrees with training: the farther from the target, the better
        return [-float(np.sum((np.asarray(space.ravel(t)) - target) ** 2)) for t in thetas]

    r = bl.random_search(prob, space.init_theta(), 6, 3, (None, np.zeros((2, 2))), None, val, seed=0)
    train = np.array([h["train_objective"] for h in r.history])
    top = np.argsort(train, kind="stable")[:3]
    assert ["val_score" in h for h in r.history] == [c in top for c in range(6)]
    won = top[2]  # the worst of the three by training
    assert r.best_val == r.history[won]["val_score"] == pytest.approx(-train[won], rel=1e-12)
    np.testing.assert_array_equal(np.asarray(space.ravel(r.best_theta)), seen[0][won])


def test_cem_validates_the_generations_nearest_an_even_spacing():
    """n_validate means of generations 0 .. n evenly spaced, each the nearest generation:
    10 generations, 4 validations: 0, 3.33, 6.67, 10 -> 0, 3, 7, 10."""
    prob, space, seen, target = _scripted_quadratic()
    r = bl.cem(prob, space.init_theta(), 10, 6, 2, 0.5, 4, lambda g: (None, np.zeros((2, 2))), None,
               lambda thetas: [1.0] * len(thetas), seed=0)
    assert [h["generation"] for h in r.history if np.isfinite(h["val_score"])] == [0, 3, 7, 10]
    assert r.n_validations == 4
    # one validation (the gradient run's budget when it validated its start alone): generation 0's
    r = bl.cem(prob, space.init_theta(), 10, 6, 2, 0.5, 1, lambda g: (None, np.zeros((2, 2))), None,
               lambda thetas: [1.0] * len(thetas), seed=0)
    assert [h["generation"] for h in r.history if np.isfinite(h["val_score"])] == [0] and r.n_validations == 1


def test_random_search_of_one_candidate_validates_it_even_when_asked_for_none():
    """A budget of one candidate is the starting gains alone (no random one added), and
    n_validate 0 still validates one candidate: the result has a validation score."""
    prob, space, seen, target = _scripted_quadratic()
    logged = []
    r = bl.random_search(prob, space.init_theta(), 1, 0, (None, np.zeros((2, 2))), None,
                         lambda thetas: [float(len(thetas))] * len(thetas), seed=0, log=logged.append)
    assert len(seen) == 1 and seen[0].shape == (1, 3) and np.all(seen[0] == 0.0)  # theta0 only
    assert len(r.history) == 1 and r.n_forward == 2 and r.n_validations == 1 and r.best_val == 1.0
    assert logged == ["random search: 1 candidates x 2 realizations, 1 validated; best candidate 0 (validation 1)"]


def test_equal_validation_scores_keep_the_first():
    """On a tie the earlier wins: random search's best by training among the validated, CEM's
    earliest validated generation (generation 0: the starting gains)."""
    prob, space, seen, target = _scripted_quadratic()
    r = bl.random_search(prob, space.init_theta(), 6, 3, (None, np.zeros((2, 2))), None,
                         lambda thetas: [1.0] * len(thetas), seed=0)
    train = np.array([h["train_objective"] for h in r.history])
    first = int(np.argsort(train, kind="stable")[0])
    np.testing.assert_array_equal(np.asarray(space.ravel(r.best_theta)), seen[0][first])
    logged = []
    c = bl.cem(prob, space.init_theta(), 4, 6, 2, 0.5, 3, lambda g: (None, np.zeros((2, 2))), None,
               lambda thetas: [1.0] * len(thetas), seed=0, log=logged.append)
    np.testing.assert_array_equal(np.asarray(space.ravel(c.best_theta)), np.zeros(3))
    assert logged == ["CEM: 4 generations x 6 candidates, 3 validations; best validation 1"]


def test_random_candidates_are_in_the_runs_dtype():
    """In the run's dtype, log-uniform over the box itself: lo + (hi - lo) u of one uniform draw,
    in a box not symmetric about the start (-hi is not lo there)."""
    for lopsided in (False, True):
        prob, space, seen, target = _scripted_quadratic(lopsided)
        for dtype in (jnp.float32, jnp.float64):
            c = bl.random_candidates(space, dtype, 0, 3)
            lo, hi = space.flat_log_bounds(dtype)
            assert c.dtype == dtype and c.shape == (3, 3)
            assert np.all(np.asarray(c) >= np.asarray(lo)) and np.all(np.asarray(c) <= np.asarray(hi))
            u = jax.random.uniform(jax.random.PRNGKey(0), (3, 3), dtype=dtype)
            np.testing.assert_array_equal(np.asarray(c), np.asarray(lo + (hi - lo) * u))


def test_cem_generations_are_the_documented_draws_from_their_own_keys():
    """Each generation, replayed from the method's description: its own key (split from
    PRNGKey(seed) once per generation), P standard normals, clip(mean + std z) to the box
    (lopsided here, so -hi is not lo), the E lowest-scoring as elite, mean and std (ddof 0,
    floored at 0.01) refitted to them; the first std is init_std capped at half the box
    per coordinate (G's half-width 0.60 < 1.0 < k1's 1.50). The same seed draws the same
    candidates, another seed others."""
    prob, space, seen, target = _scripted_quadratic(lopsided=True)
    lo, hi = (np.asarray(b) for b in space.flat_log_bounds())
    theta0 = space.init_theta()
    run = lambda seed: bl.cem(prob, theta0, 4, 10, 3, 1.0, 1, lambda g: (None, np.zeros((2, 2))),  # noqa: E731
                              None, lambda thetas: [0.0] * len(thetas), seed=seed)
    run(5)
    key, mean = jax.random.PRNGKey(5), np.zeros(3)
    std = np.minimum(1.0, 0.5 * (hi - lo))
    assert std[0] == std[1] == 1.0 and std[2] == pytest.approx(0.5 * np.log(3.0 / 0.9))
    assert len(seen) == 4
    for g, cand in enumerate(seen):
        key, sub = jax.random.split(key)
        z = np.asarray(jax.random.normal(sub, (10, 3), dtype=jnp.float64))
        want = np.clip(mean + std * z, lo, hi)
        np.testing.assert_allclose(cand, want, rtol=1e-13, atol=1e-15, err_msg=g)
        el = want[np.argsort(np.sum((want - target) ** 2, axis=1), kind="stable")[:3]]
        mean, std = el.mean(0), np.maximum(el.std(0), 0.01)
    first = [c.copy() for c in seen]
    seen.clear()
    run(5)
    for a, b in zip(first, seen):
        np.testing.assert_array_equal(a, b)
    seen.clear()
    run(6)
    assert not np.allclose(first[0], seen[0])


def test_both_baselines_start_from_the_given_gains_and_keep_them_when_nothing_validates():
    """theta0 need not be the starting gains (theta = 0): random search's candidate 0 is theta0
    itself and CEM's first generation is drawn around it (its generation 0 validates it). Where
    every validation is +inf, neither picks a candidate it could not validate: both return
    theta0, with best_val inf."""
    prob, space, seen, target = _scripted_quadratic(lopsided=True)
    theta0 = {"k1": jnp.asarray([0.3, -0.2]), "G": jnp.asarray(0.1)}
    flat0 = np.array([0.3, -0.2, 0.1])
    lo, hi = (np.asarray(b) for b in space.flat_log_bounds())
    inf = lambda thetas: [float("inf")] * len(thetas)  # noqa: E731
    r = bl.random_search(prob, theta0, 4, 4, (None, np.zeros((2, 2))), None, inf, seed=0)
    np.testing.assert_array_equal(seen[0][0], flat0)
    assert r.best_val == np.inf
    np.testing.assert_array_equal(np.asarray(space.ravel(r.best_theta)), flat0)
    got = []
    c = bl.cem(prob, theta0, 2, 5, 2, 0.2, 3, lambda g: (None, np.zeros((2, 2))), None,
               lambda thetas: (got.extend(thetas), inf(thetas))[1], seed=2)
    np.testing.assert_array_equal(np.asarray(space.ravel(got[0])), flat0)
    z = np.asarray(jax.random.normal(jax.random.split(jax.random.PRNGKey(2))[1], (5, 3), dtype=jnp.float64))
    np.testing.assert_allclose(seen[1], np.clip(flat0 + 0.2 * z, lo, hi), rtol=1e-13, atol=1e-15)
    assert c.best_val == np.inf
    np.testing.assert_array_equal(np.asarray(space.ravel(c.best_theta)), flat0)


def test_ties_in_training_scores_keep_the_earlier_candidates_among_many():
    """Candidates tied on training score keep their index order (a stable sort: numpy's default
    sort reorders ties beyond 16 elements): of 40 candidates whose last 10 tie for best, random
    search validates 30, 31, 32 and CEM's elite is candidates 30, 31, 32 of its generation."""
    prob, space, seen, target = _scripted_quadratic()
    pattern = np.r_[np.ones(30), np.zeros(10)]

    def forward_many(thetas, params_b, keys, refs, chunk):
        seen.append(np.stack([np.asarray(space.ravel(t)) for t in thetas]))
        return np.repeat(pattern[:, None], 2, axis=1), {}

    prob.forward_many = forward_many
    r = bl.random_search(prob, space.init_theta(), 40, 3, (None, np.zeros((2, 2))), None,
                         lambda thetas: [1.0] * len(thetas), seed=0)
    assert [c for c, h in enumerate(r.history) if "val_score" in h] == [30, 31, 32]
    np.testing.assert_array_equal(np.asarray(space.ravel(r.best_theta)), seen[0][30])
    got = []
    bl.cem(prob, space.init_theta(), 1, 40, 3, 0.5, 2, lambda g: (None, np.zeros((2, 2))), None,
           lambda thetas: (got.extend(thetas), [1.0] * len(thetas))[1], seed=0)
    np.testing.assert_allclose(np.asarray(space.ravel(got[1])), seen[1][30:33].mean(0), rtol=1e-14)
