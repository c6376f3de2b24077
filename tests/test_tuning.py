"""Gain tuning (issue 4): gradients, bounds, robustness to diverging realizations,
exact resume, and that a few iterations lower the loss.

The closed-loop tests share ONE short problem (0.05 s = 500 steps, batch 2,
float64, noise on, robustness realizations), compiled three times: the jitted
update (its gradient checkpointed in blocks of 25 steps), the forward pass,
and the un-checkpointed gradient.  Two tests run the real pipeline instead:
the --quick preset's own 2 s problem, and a whole (tiny) `tune` run resumed
after a crash.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax.config import DT_MARGIN, RATE_GAINS, RK4_REAL_LIMIT
from tuning import evaluate as ev
from tuning import objective as ob
from tuning import optimize as opt
from tuning import report as rp
from tuning.config import load_tuning
from tuning.problem import make_problem
from tuning.realizations import draw
from tuning.space import DEFAULT_KEYS, GainSpace, make_space

T = 0.05  # [s] 500 steps
# The paper's start (q2 0.3 rad off the command) saturates the valve for ~0.5 s,
# where the error cannot depend on the gains; starting on the command keeps
# every gain in play in 0.05 s.  A few robustness perturbations (the tuning
# fallback's format, so these tests do not depend on the Monte Carlo module).
Q0_ON_COMMAND = {"scenario": {"q0": [1.05, 0.5]}}
DIST = (("plant", "beta", "scale", 0.7, 1.3), ("plant", "JL", "uniform", 5.0, 25.0),
        ("plant", "Bv", "scale", 0.5, 2.0), ("scenario", "fd_phase", "uniform", 0.0, 2 * math.pi))
BLOCK = 25
ITERS = 4  # every train() here uses the same schedule length, so they share one compiled update
OC = opt.OptimizerConfig(learning_rate=0.05, warmup=0, schedule="cosine")


# ---------------------------------------------------------------------------
# pure pieces (no closed loop)
# ---------------------------------------------------------------------------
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


def test_a_setup_the_arm_cannot_take_writes_no_output_folder(tmp_path):
    """A tuning config refused while the run is built leaves no empty --out behind."""
    from tuning.run import tune

    out = tmp_path / "never"
    tcfg = load_tuning(overrides={"objective": {"joint_weights": [1.0, 1.0, 1.0]}}, preset="quick")
    with pytest.raises(hj.ConfigError, match=r"joint_weights has 3 values; the arm has 2"):
        tune(hj.default_config(), tcfg, out, progress=False)
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(hj.ConfigError, match=r"--out .*afile is a file"):
        tune(hj.default_config(), load_tuning(preset="quick"), afile, progress=False)


def test_resume_of_another_setup_is_refused_naming_what_changed(tmp_path):
    """--resume against a checkpoint of a different setup stops before anything is drawn or
    compiled, naming the changed settings; the same setup passes; an evaluation-only change
    (not part of what a checkpoint continues) passes too."""
    from hydrojax import io
    from tuning.run import _training_config, check_resumable, setup_fingerprint

    cfg = hj.default_config()
    tcfg = load_tuning(preset="quick")
    cfg_t, backend = _training_config(cfg, tcfg)
    fp, described = setup_fingerprint(cfg_t, tcfg, backend)
    path = tmp_path / opt.CHECKPOINT_NAME
    io.save_npz(path, meta=np.asarray(json.dumps({"fingerprint": fp, "setup": described})))
    check_resumable(path, cfg, tcfg)
    check_resumable(path, cfg, load_tuning(overrides={"evaluation": {"n": 3}}, preset="quick"))
    check_resumable(tmp_path / "missing.npz", cfg, tcfg)  # nothing to resume: a fresh start
    lr = load_tuning(overrides={"optimizer": {"learning_rate": 0.5}}, preset="quick")
    with pytest.raises(hj.ConfigError, match=r"different tuning setup \(\[optimizer\] learning_rate: stored"):
        check_resumable(path, cfg, lr)
    with pytest.raises(hj.ConfigError, match=r"config \[scenario\] sigma_q"):
        check_resumable(path, cfg.with_values({"scenario": {"sigma_q": 1e-4}}), tcfg)


def test_tuning_config_errors_name_the_key():
    with pytest.raises(hj.ConfigError, match=r"\[tuning\] batch"):
        load_tuning(overrides={"tuning": {"batch": 0}})
    with pytest.raises(hj.ConfigError, match=r"unknown key \[objective\] lambda"):
        load_tuning(overrides={"objective": {"lambda": 1.0}})
    with pytest.raises(hj.ConfigError, match=r"startup"):
        load_tuning(overrides={"tuning": {"duration": 1.0, "startup": 1.0}})
    with pytest.raises(hj.ConfigError, match=r"aggregate"):
        load_tuning(overrides={"objective": {"aggregate": "max"}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] duration = 0.5 s must be 0 .* longer than "
                                             r"\[tuning\] startup = 1.0 s"):
        load_tuning(overrides={"validation": {"duration": 0.5}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] duration = -1.*>= 0"):
        load_tuning(overrides={"validation": {"duration": -1.0}})
    quick = load_tuning(preset="quick")
    assert quick["tuning"]["duration"] < 5 and quick["evaluation"]["n"] >= 256
    assert quick.val_duration() == quick["tuning"]["duration"]  # 0 = the training horizon
    assert load_tuning().val_duration() == 20.0


def test_default_preset_file_is_the_defaults_table():
    """tuning/configs/default.toml is DEFAULTS written out (what the README and
    `hydrojax tune` with no options run): every key, every value, nothing more."""
    import tomllib

    from tuning.config import DEFAULTS, preset_path
    written = tomllib.loads(preset_path("default").read_text())
    assert written == {s: dict(v) for s, v in DEFAULTS.items()}
    # the default run trains on short horizons and judges on the paper's 20 s
    assert written["tuning"]["duration"] < written["evaluation"]["duration"] == 20.0


def test_heldout_statistics_and_the_within_capacity_column():
    from tuning import evaluate as ev
    from tuning import report as rp
    rng = np.random.default_rng(3)
    n = 40
    rms = rng.lognormal(-8, 2, size=(n, 2))
    failed = np.zeros(n, bool)
    failed[[1, 7]] = True
    lost = np.zeros(n, bool)
    lost[[2, 7]] = True
    ratio = rng.uniform(0.3, 1.2, size=(n, 2))
    m = {"rms_e1_late": rms, "sat_fraction": rng.uniform(0, 0.1, (n, 2)), "failed": failed, "lost": lost}
    st = ev.statistics(m, ratio)
    within = ~failed & np.all(ratio <= 1.0, axis=1)
    np.testing.assert_allclose(st["rms_e1_late_within_capacity"]["mean"], rms[within].mean(0), rtol=1e-14)
    np.testing.assert_allclose(st["rms_e1_late"]["p95"], np.percentile(rms[~failed], 95, axis=0), rtol=1e-14)
    np.testing.assert_allclose(st["rms_e1_late_tracking"]["mean"], rms[~failed & ~lost].mean(0), rtol=1e-14)
    assert st["beyond_capacity_rate"] == np.mean(np.any(ratio > 1.0, axis=1))
    assert st["failure_rate"] == 2 / n and st["lost_rate"] == 1 / n  # 7 failed: not also lost
    half = dict(m, rms_e1_late=0.5 * rms)
    table = rp.results_table({"Table 2": st, "tuned": ev.statistics(half, ratio)})
    assert "within capacity / Table 2" in table and table.splitlines()[-1].count("0.5, 0.5") == 3
    assert "within capacity" not in rp.results_table({"Table 2": ev.statistics(m)})


def test_alive_under_every_gain_set_is_one_set_of_realizations():
    from tuning import evaluate as ev
    from tuning import report as rp
    rng = np.random.default_rng(5)
    n = 30
    rms = rng.lognormal(-8, 1, size=(n, 2))
    fa, fb = np.zeros(n, bool), np.zeros(n, bool)
    fa[[0, 4]] = True
    fb[[4, 9, 11]] = True
    # b keeps realization 0 alive with a huge error: its plain mean pays for it, the common one not
    rb = 0.25 * rms
    rb[0] = 1.0
    metrics = {"Table 2": {"rms_e1_late": rms, "sat_fraction": np.zeros((n, 2)), "failed": fa, "lost": np.zeros(n, bool)},
               "tuned": {"rms_e1_late": rb, "sat_fraction": np.zeros((n, 2)), "failed": fb, "lost": np.zeros(n, bool)}}
    common = ev.alive_in_all(metrics)
    assert common.sum() == n - 4 and not common[[0, 4, 9, 11]].any()
    st = {k: ev.statistics(m, None, common) for k, m in metrics.items()}
    np.testing.assert_allclose(st["Table 2"]["rms_e1_late_common"]["mean"], rms[common].mean(0), rtol=1e-14)
    np.testing.assert_allclose(st["tuned"]["rms_e1_late_common"]["mean"], 0.25 * rms[common].mean(0), rtol=1e-14)
    assert st["tuned"]["rms_e1_late"]["mean"][0] > st["Table 2"]["rms_e1_late"]["mean"][0]  # the plain mean says worse
    assert st["tuned"]["n_common"] == n - 4
    last = rp.results_table(st).splitlines()[-1]
    assert "alive under every gain set / Table 2" in rp.results_table(st) and "| 0.25, 0.25 |" in last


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


def test_cvar_weights_are_the_empirical_cvar():
    rng = np.random.default_rng(0)
    losses = rng.lognormal(size=13)
    ok = np.ones(13, bool)
    for alpha in (0.1, 0.25, 0.5, 1.0):
        spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=alpha)
        w = np.asarray(ob.aggregate_weights(spec, jnp.asarray(losses), jnp.asarray(ok)))
        assert np.all(w >= 0) and abs(w.sum() - 1) < 1e-14
        assert abs(float(w @ losses) - ob.cvar_numpy(losses, alpha)) < 1e-12
    np.testing.assert_allclose(w, 1 / 13)  # alpha = 1 is the mean
    # an unusable realization gets no weight, even if it is the worst
    ok[np.argmax(losses)] = False
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0, aggregate="cvar", alpha=0.25)
    w = np.asarray(ob.aggregate_weights(spec, jnp.asarray(losses), jnp.asarray(ok)))
    assert w[~ok] == 0 and abs(float(w @ losses) - ob.cvar_numpy(losses[ok], 0.25)) < 1e-12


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
    # ...while log1p hardly moves once far below Table 2 (why the option exists)
    assert loss("log", [1e-5, 1e-7]) - loss("log", [2.5e-6, 2.5e-8]) < 1e-5
    assert "logratio" in ob.TRANSFORMS and load_tuning(overrides={"objective": {"transform": "logratio"}})
    with pytest.raises(hj.ConfigError, match=r"\[objective\] transform"):
        load_tuning(overrides={"objective": {"transform": "sqrt"}})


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
    with pytest.raises(ValueError, match="realization_clip"):
        opt.OptimizerConfig(realization_clip=-1.0)
    with pytest.raises(hj.ConfigError, match=r"\[optimizer\] realization_clip"):
        load_tuning(overrides={"optimizer": {"realization_clip": -2.0}})


def test_within_capacity_screens_realizations_by_seed_and_index_only():
    from hydrojax import capacity
    from tuning.realizations import within_capacity
    cfg = hj.default_config()
    params, _ = draw("robustness", cfg, 3, range(64))
    r = np.asarray(capacity.window_ratios(params.plant, params.scenario, "two_link", 1.0, 6.0)).max(axis=1)
    thr = float(np.median(r))  # about half the candidates pass
    idx = within_capacity("robustness", cfg, 3, 12, thr, 1.0, 6.0, chunk=16)
    passing = np.flatnonzero(r <= thr)
    np.testing.assert_array_equal(idx, passing[:12])  # the first 12 that pass, in order
    # a shorter list is a prefix of a longer one, whatever the screening chunk
    np.testing.assert_array_equal(within_capacity("robustness", cfg, 3, 5, thr, 1.0, 6.0, chunk=7), idx[:5])
    with pytest.raises(hj.ConfigError, match=r"\[tuning\] max_capacity_ratio = 1e-06"):
        within_capacity("robustness", cfg, 3, 2, 1e-6, 1.0, 6.0, chunk=16)


def test_realizations_depend_only_on_seed_and_index():
    cfg = hj.default_config()
    a, ka = draw("robustness", cfg, 5, [0, 1, 2, 3])
    b, kb = draw("robustness", cfg, 5, [3, 1])
    c, _ = draw("robustness", cfg, 6, [3])
    for f in ("beta", "JL", "Ctl"):
        np.testing.assert_array_equal(np.asarray(getattr(a.plant, f))[[3, 1]], getattr(b.plant, f))
    np.testing.assert_array_equal(np.asarray(ka)[[3, 1]], kb)
    assert float(c.plant.beta[0]) != float(a.plant.beta[3])
    # the controller keeps its nominal model
    np.testing.assert_array_equal(a.nominal.beta, np.full(4, cfg.nominal["beta"]))


def test_tuned_gains_toml_is_a_config_that_reproduces_the_gains(tmp_path):
    cfg = hj.default_config()
    tuned = {"k1": np.array([123.456789012345, 654.321]), "k3": np.array([333.3, 444.4]), "G_W2": np.array(77.7)}
    for c in ("C1", "C2"):
        p = rp.write_tuned_gains(tmp_path / f"{c}.toml", cfg, c, tuned, ["test"])
        back = hj.load_config(p)
        g = back.gains_for(c)
        for k, v in tuned.items():
            np.testing.assert_array_equal(g[k], v)  # bitwise: TOML floats round-trip
        assert set(back.to_dict()) >= {"gains"}


def test_cheap_encoder_is_a_named_config():
    from importlib import resources
    path = resources.files("hydrojax").joinpath("data", "cheap_encoder.toml")
    cfg = hj.load_config(str(path))
    assert np.all(cfg.scenario["sigma_q"] == 1e-4)
    d = hj.default_config()
    for sec in ("plant", "nominal", "gains"):
        for k, v in getattr(d, sec).items():
            np.testing.assert_array_equal(getattr(cfg, sec)[k], v)
    # its tuning run reads, with the options its README numbers came from
    from pathlib import Path
    t = load_tuning(Path(__file__).resolve().parents[1] / "tuning" / "configs" / "cheap_encoder.toml")
    assert (t["tuning"]["max_capacity_ratio"], t["objective"]["transform"], t["optimizer"]["realization_clip"],
            t["validation"]["metric"]) == (0.9, "logratio", 2.0, "rms_e1_late")


# ---------------------------------------------------------------------------
# the closed loop: one shared short problem
# ---------------------------------------------------------------------------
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


def test_gradient_with_and_without_checkpointing_agree(tiny):  # a second gradient compile (~30 s)
    t = tiny
    _, _, info = t.update(t.theta0, t.state0, t.params_b, t.keys, t.refs)
    nock = dataclasses.replace(t.prob, checkpoint=False)
    assert nock.sim.checkpoint is False and t.prob.sim.checkpoint is True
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
    _same(state2, t.state0)


class _Crash(Exception):
    pass


def _setup(t, draw_batch, patience=0, fingerprint="tiny"):
    return opt.TrainSetup(problem=t.prob, optimizer=OC, draw_batch=draw_batch, params_v=t.params_b, keys_v=t.keys,
                          refs=t.refs, iterations=ITERS, val_every=2, patience=patience, checkpoint_every=2,
                          fingerprint=fingerprint)


def _without_timings(obj):
    """A summary, history or history.csv without its wall-clock entries (keys with "seconds")."""
    if isinstance(obj, dict):
        return {k: _without_timings(v) for k, v in obj.items() if "seconds" not in k}
    if isinstance(obj, list):
        return [_without_timings(v) for v in obj]
    return obj


def _same(a, b):
    """Two pytrees of the same structure with bitwise equal leaves."""
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _strip(history):
    """The history without its timings, as text (NaN == NaN there)."""
    return json.dumps(_without_timings(history), sort_keys=True)


def test_resume_equals_an_uninterrupted_run(tiny, tmp_path):
    t = tiny

    def batches(i):
        return draw(DIST, t.cfg, 0, range(2 * i, 2 * i + 2))

    full = opt.train(_setup(t, batches), t.theta0, checkpoint_dir=tmp_path / "a")

    def crashing(i):
        if i == 3:
            raise _Crash  # after the checkpoint of iteration 2, before iteration 4
        return batches(i)

    with pytest.raises(_Crash):
        opt.train(_setup(t, crashing), t.theta0, checkpoint_dir=tmp_path / "b")
    with pytest.raises(ValueError, match="different tuning setup"):
        opt.train(_setup(t, batches, fingerprint="other"), t.theta0, checkpoint_dir=tmp_path / "b", resume=True)
    resumed = opt.train(_setup(t, batches), t.theta0, checkpoint_dir=tmp_path / "b", resume=True)
    assert resumed.iterations_done == full.iterations_done == ITERS
    for name in ("best_theta", "theta", "opt_state"):
        _same(getattr(full, name), getattr(resumed, name))  # bitwise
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


def test_quick_preset_iterations_lower_the_training_loss():
    """Three iterations of the --quick preset's own problem (2 s horizon from the paper's
    initial state, its objective and optimizer) lower the training loss of their batch."""
    from tuning.run import build

    tcfg = load_tuning(overrides={"tuning": {"iterations": 3}, "validation": {"every": 3, "n": 2}}, preset="quick")
    ctx = build(hj.default_config(), tcfg)
    s = ctx.setup
    assert ctx.cfg.sim["duration"] == 2.0 and ctx.problem.spec.n_startup == 10_000
    batch = s.draw_batch(0)
    res = opt.train(dataclasses.replace(s, draw_batch=lambda i: batch), ctx.theta0)
    fwd = ctx.problem.forward_fn()
    before = float(jnp.mean(fwd(ctx.theta0, *batch, s.refs)[0]))
    after = float(jnp.mean(fwd(res.theta, *batch, s.refs)[0]))
    assert res.skipped == [] and abs(before - res.history[1]["loss"]) < 1e-12 * before
    assert after < 0.9 * before, (before, after)  # 0.98 -> 0.70 here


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
cfg = hj.default_config().with_values({"scenario": {"q0": [1.05, 0.5]}}).with_sim(duration=0.02)
space = make_space(cfg, "C1")
spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=50, lambda_sat=1.0)
prob = make_problem(cfg, "C1", space, spec, block=20)
DIST = (("plant", "beta", "scale", 0.7, 1.3), ("plant", "JL", "uniform", 5.0, 25.0))
params_b, keys = draw(DIST, cfg, 0, range(4))
assert batch_sharding(4) is not None and batch_sharding(3) is None
theta0 = space.init_theta()
refs = ob.unit_refs(2)
oc = opt.OptimizerConfig(learning_rate=0.05, warmup=0)
o = opt.make_optimizer(oc, 3)
update = opt.make_update(prob, o)
theta, state = theta0, o.init(theta0)
for _ in range(2):  # twice: the second call reuses the first's compiled layout
    theta, state, info = update(theta, state, params_b, keys, refs)
losses, aux = prob.forward_fn()(theta, params_b, keys, refs)
assert len(losses.sharding.device_set) == int(sys.argv[2])
np.savez(sys.argv[1], losses=np.asarray(losses), gnorm=np.asarray(info["grad_norm"]),
         **{"theta_" + k: np.asarray(v) for k, v in theta.items()})
'''


def test_tuning_batches_split_over_two_host_devices_equal_one_device(tmp_path):
    """`hydrojax tune` runs with one host device per core: the update and the
    forward pass shard the batch 2 + 2 and give the one-device numbers."""
    import os
    import subprocess
    import sys
    out = {}
    for nd in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={nd}", JAX_PLATFORMS="cpu")
        path = tmp_path / f"d{nd}.npz"
        script = SHARD_SCRIPT if nd == 2 else SHARD_SCRIPT.replace("assert len(jax.devices()) == 2", "").replace(
            "assert batch_sharding(4) is not None and batch_sharding(3) is None", "assert batch_sharding(4) is None")
        subprocess.run([sys.executable, "-c", script, str(path), str(nd)], check=True, env=env, timeout=600)
        out[nd] = dict(np.load(path))
    assert set(out[1]) == set(out[2])
    assert np.all(np.isfinite(out[1]["losses"])) and float(out[1]["gnorm"]) > 0
    # the batch reductions (gradient sum, global norm) may add in another order;
    # Adam's g / sqrt(v) carries that rounding into theta at ~1e-11
    for k in out[1]:
        np.testing.assert_allclose(out[2][k], out[1][k], rtol=1e-12 if k in ("losses", "gnorm") else 1e-9,
                                   atol=1e-14, err_msg=k)


def test_validation_judges_gains_on_its_own_horizon_with_its_own_scales():
    """[validation] duration: the best gains (and early stopping, and the baselines'
    choice) are judged on the validation horizon, normalized there by Table 2."""
    from tuning import baselines as bl
    from tuning.run import build
    cfg = hj.default_config().with_values(Q0_ON_COMMAND)
    over = {"tuning": {"duration": 0.03, "startup": 0.01, "batch": 2, "iterations": 2, "keys": ["k1", "wo1"]},
            "validation": {"n": 2, "every": 1, "duration": 0.06, "patience": 0},
            "evaluation": {"n": 0, "duration": 0.06}, "baseline": {"methods": []}}
    ctx = build(cfg, load_tuning(overrides=over))
    st = ctx.setup
    assert ctx.problem.cfg.n_steps == 300 and st.val_problem.cfg.n_steps == 600
    assert st.val_problem.spec.n_startup == ctx.problem.spec.n_startup == 100
    v = st.validate(ctx.theta0)
    assert v == dict(opt.validate(st.val_problem, ctx.theta0, st.params_v, st.keys_v, st.val_refs),
                     score=v["objective"])  # [validation] metric = "objective"
    # each normalizer is Table 2's own term on its horizon: the longer window's tracking differs
    assert not np.allclose(np.asarray(st.val_refs.track), np.asarray(st.refs.track), rtol=1e-3)
    assert v["objective"] != opt.validate(ctx.problem, ctx.theta0, st.params_v, st.keys_v, st.refs)["objective"]
    # the baselines choose with the same validation (candidate 0 = Table 2)
    r = bl.random_search(ctx.problem, ctx.theta0, 1, 1, st.draw_batch(0), st.refs,
                         lambda th: st.validate(th)["score"], 0)
    assert r.best_val == v["objective"]
    # scored on the held-out metric instead: Table 2 = 1 + its failure and loss shares' penalties
    rms = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "metric": "rms_e1_late"}}))
    v2 = rms.setup.validate(rms.theta0)
    assert v2["score"] == pytest.approx(1.0 + 10.0 * (v2["failure_rate"] + v2["lost_rate"]), rel=1e-12)
    assert rms.setup.validate_start(rms.theta0) == v2  # the reference is iteration 0: not run again
    assert st.validate_start(ctx.theta0) == v  # without one, it is validated
    # duration 0 = the training horizon: no second problem; another horizon, another fingerprint
    same = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "duration": 0.0}}))
    assert same.setup.val_problem is None and same.setup.val_refs is None
    assert same.setup.fingerprint != st.fingerprint
    # [tuning] max_capacity_ratio: training and validation only on realizations the arm can
    # track, screened over [startup, longest horizon]; held-out realizations are not screened
    from hydrojax import capacity
    from tuning.realizations import within_capacity
    screened = load_tuning(overrides={**over, "tuning": {**over["tuning"], "max_capacity_ratio": 0.3}})
    sc = build(cfg, screened)
    window = (0.01, 0.06)
    for params in (sc.setup.params_v, sc.setup.draw_batch(0)[0], sc.setup.draw_batch(3)[0]):
        assert np.all(np.asarray(capacity.window_ratios(params.plant, params.scenario, "two_link", *window)) <= 0.3)
    idx = within_capacity(sc.dist, sc.cfg, sc.seeds["train"], 8, 0.3, *window)
    assert idx[-1] > 7  # some were screened out, so the test can tell
    want, _ = draw(sc.dist, sc.cfg, sc.seeds["train"], idx[6:8])
    np.testing.assert_array_equal(sc.setup.draw_batch(3)[0].plant.JL, want.plant.JL)
    assert sc.setup.fingerprint != st.fingerprint


def test_tune_resumed_after_a_crash_writes_the_files_of_an_uninterrupted_run(tmp_path, monkeypatch):
    """`hydrojax tune --resume` (the whole run, not only the training loop): a run that
    dies in its baseline, resumed, ends with the files of an uninterrupted run.  The
    baseline's budget is one gradient's cost in forward runs, timed after training: the
    measurement is kept in cost.json and the resumed run uses it rather than timing again
    (two timings differ, and so would the baseline's candidates); an uninterrupted run
    given that ratio as `[baseline] cost_ratio` writes the same files."""
    from tuning import run as tr

    cfg = hj.default_config().with_values(Q0_ON_COMMAND)
    small = {"tuning": {"duration": T, "startup": 0.01, "batch": 2, "iterations": 2, "checkpoint_every": 1},
             "validation": {"n": 2, "every": 1, "duration": 0.0, "patience": 0},
             "evaluation": {"n": 4, "duration": 0.0, "chunk": 4}}

    def tcfg(ratio):
        return load_tuning(overrides=dict(small, baseline={"methods": ["random"], "cost_ratio": ratio}),
                           preset="quick")

    real = tr.bl.random_search

    def crash(*a, **k):
        raise _Crash

    monkeypatch.setattr(tr.bl, "random_search", crash)
    with pytest.raises(_Crash):
        tr.tune(cfg, tcfg("measured"), tmp_path / "b", progress=False)
    kept = json.loads((tmp_path / "b" / tr.COST_NAME).read_text())
    assert kept["ratio"] > 0 and kept["source"] == "measured"
    monkeypatch.setattr(tr.bl, "random_search", real)
    resumed = tr.tune(cfg, tcfg("measured"), tmp_path / "b", resume=True, progress=False)
    assert resumed["cost"] == {k: v for k, v in kept.items() if k != "fingerprint"}  # not timed again
    full = tr.tune(cfg, tcfg(kept["ratio"]), tmp_path / "a", progress=False)
    assert full["cost"]["source"] == "[baseline] cost_ratio" and full["cost"]["ratio"] == kept["ratio"]
    assert not (tmp_path / "a" / tr.COST_NAME).exists()  # nothing measured
    assert full["budget"]["random search"]["n_forward"] == 2 * round(2 * kept["ratio"])  # iterations x ratio x batch

    def comparable(summary):
        s = _without_timings({k: v for k, v in summary.items() if k != "cost"})
        s["tuning"]["baseline"].pop("cost_ratio")
        return s
    assert comparable(resumed) == comparable(full)
    a, b = np.load(tmp_path / "a" / "heldout.npz"), np.load(tmp_path / "b" / "heldout.npz")
    assert set(a.files) == set(b.files) and any(k.startswith("random_") for k in a.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise
    for name in ("tuned_gains.toml", "tuned_config.toml"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    rows = [_without_timings(list(csv.DictReader(open(tmp_path / d / "history.csv")))) for d in "ab"]
    assert rows[0] == rows[1] and len(rows[0]) == 3  # Table 2 and two iterations
    with pytest.raises(hj.ConfigError, match=r"\[baseline\] cost_ratio = -1: expected \"measured\" or a number > 0"):
        load_tuning(overrides={"baseline": {"cost_ratio": -1}})


# ---------------------------------------------------------------------------
# the objective's windows, the update's exclusions, best-validation selection and early
# stopping, held-out statistics: scripted pieces, no closed loop (a mutation audit
# found each of these unpinned)
# ---------------------------------------------------------------------------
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


def _fake_update():
    space = GainSpace(keys=("k1",), lo={"k1": np.array([0.1, 0.1])}, hi={"k1": np.array([10.0, 10.0])},
                      init={"k1": np.array([1.0, 1.0])})
    spec = ob.ObjectiveSpec(n_steps=10, n_startup=0)

    def vg(theta, pb, keys, refs):  # scripted per-realization losses, gradients and exclusions
        B = pb["loss"].shape[0]
        aux = {"excluded": pb["excl"], "failed": pb["excl"], "lost": jnp.zeros(B, bool),
               "rms_e1_late": jnp.zeros((B, 2)), "sat_fraction": jnp.zeros((B, 2))}
        return (pb["loss"] + 0.0 * jnp.sum(theta["k1"]), aux), {"k1": pb["g"]}

    prob = NS(per_realization_grad=lambda: vg, spec=spec, space=space)
    o = opt.make_optimizer(opt.OptimizerConfig(warmup=0, schedule="constant"), 10)
    return opt.make_update(prob, o), o, space


def _batch(loss, g, excl):
    return {"loss": jnp.asarray(loss, jnp.float64), "g": jnp.asarray(g, jnp.float64), "excl": jnp.asarray(excl)}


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
    _same(th2, th1)
    _same(s2, s1)
    # a realization with a non-finite gradient is dropped; the other one alone decides the step
    th3, s3, info = update(th1, s1, _batch([1.0, 1.0], [[np.inf, 0.0], [3.0, 4.0]], [False, False]), keys, None)
    assert bool(info["applied"]) and int(info["n_dropped"]) == 1
    np.testing.assert_array_equal(info["grad"]["k1"], [3.0, 4.0])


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


def test_heldout_statistics_exclude_failures_from_saturation_and_report_the_worst():
    rng = np.random.default_rng(11)
    n = 30
    failed = np.zeros(n, bool)
    failed[[2, 5]] = True
    rms = rng.lognormal(-8, 1, (n, 2))
    sat = rng.uniform(0, 0.1, (n, 2))
    sat[failed] = 1.0  # a failed realization saturates: it must not count
    rms[failed] = 1e3
    st = ev.statistics({"rms_e1_late": rms, "sat_fraction": sat, "failed": failed, "lost": np.zeros(n, bool)})
    np.testing.assert_allclose(st["sat_fraction"]["mean"], sat[~failed].mean(0), rtol=1e-14)
    np.testing.assert_allclose(st["sat_fraction"]["p95"], np.percentile(sat[~failed], 95, 0), rtol=1e-14)
    np.testing.assert_array_equal(st["rms_e1_late"]["worst"], rms[~failed].max(0))
    np.testing.assert_array_equal(st["rms_e1_late"]["p50"], np.percentile(rms[~failed], 50, 0))
