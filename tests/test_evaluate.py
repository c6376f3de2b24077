"""Held-out statistics and the result table (tuning.evaluate, tuning.report), on
scripted metrics against numpy; the tuned-gains file.
"""
from __future__ import annotations

import numpy as np

import hydrojax as hj
from tuning import evaluate as ev
from tuning import report as rp

# float32 against float64 on the same realizations (README, gain tuning): late RMS error
# relative (2e-5 measured on 0.3 s), saturation fraction absolute (a step and a half
# more or less of saturation in this test's 1500)
RTOL_FLOAT32 = 1e-4
SAT_ATOL_FLOAT32 = 1e-3


def test_heldout_statistics_and_the_within_capacity_column():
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
    assert st["n"] == n  # the sweep's size, failures included
    # every column of the table holds its own statistic (lognormal errors: p95 far from the
    # worst, the median from the mean; the saturation's mean from its p95)
    lines = rp.results_table({"Table 2": st}).splitlines()
    hdr, row = ([c.strip() for c in line.split("|")] for line in (lines[0], lines[2]))
    f = lambda a: ", ".join(f"{v:.3g}" for v in a)  # noqa: E731
    sat = m["sat_fraction"]
    expect = {"mean rms_e1_late [rad]": f(rms[~failed].mean(0)), "p50 [rad]": f(np.percentile(rms[~failed], 50, 0)),
              "p95 [rad]": f(np.percentile(rms[~failed], 95, 0)),
              "mean, tracking only [rad]": f(rms[~failed & ~lost].mean(0)),
              "mean, within capacity [rad]": f(rms[within].mean(0)), "lost": f"{1 / n:.3g}",
              "failed": f"{2 / n:.3g}", "mean sat_fraction": f(sat[~failed].mean(0))}
    for col, text in expect.items():
        assert row[hdr.index(col)] == text, col
    assert len(set(expect.values())) == len(expect)  # no two columns could be confused


def test_an_empty_subset_has_nan_statistics_not_zeros():
    """Where every realization failed, or none is within capacity, the subset's mean, p50,
    p95 and worst are NaN (a table shows 'nan'), never 0, which would read as perfect tracking."""
    rng = np.random.default_rng(4)
    n = 6
    m = {"rms_e1_late": rng.lognormal(-8, 1, (n, 2)), "sat_fraction": rng.uniform(0, 0.1, (n, 2)),
         "failed": np.ones(n, bool), "lost": np.zeros(n, bool)}
    st = ev.statistics(m)
    for k in ("mean", "p50", "p95", "worst"):
        assert np.all(np.isnan(st["rms_e1_late"][k])) and np.all(np.isnan(st["rms_e1_late_tracking"][k])), k
    assert np.all(np.isnan(st["sat_fraction"]["mean"])) and st["failure_rate"] == 1.0
    beyond = ev.statistics(dict(m, failed=np.zeros(n, bool)), np.full((n, 2), 2.0))
    assert all(np.all(np.isnan(v)) for v in beyond["rms_e1_late_within_capacity"].values())
    assert beyond["beyond_capacity_rate"] == 1.0 and np.all(np.isfinite(beyond["rms_e1_late"]["mean"]))


def test_heldout_statistics_exclude_failures_from_saturation_and_report_the_worst():
    rng = np.random.default_rng(11)
    n = 30
    failed = np.zeros(n, bool)
    failed[[2, 5]] = True
    rms = rng.lognormal(-8, 1, (n, 2))
    sat = rng.uniform(0, 0.1, (n, 2))
    sat[failed] = 1.0  # a failed realization saturates: it must not count
    rms[failed] = 1e3
    lost = np.zeros(n, bool)
    lost[[3, 8]] = True
    sat[lost] = 0.9  # a realization that lost the arm without failing saturates, and counts
    st = ev.statistics({"rms_e1_late": rms, "sat_fraction": sat, "failed": failed, "lost": lost})
    np.testing.assert_allclose(st["sat_fraction"]["mean"], sat[~failed].mean(0), rtol=1e-14)
    np.testing.assert_allclose(st["sat_fraction"]["p95"], np.percentile(sat[~failed], 95, 0), rtol=1e-14)
    np.testing.assert_array_equal(st["rms_e1_late"]["worst"], rms[~failed].max(0))
    np.testing.assert_array_equal(st["rms_e1_late"]["p50"], np.percentile(rms[~failed], 50, 0))


def test_alive_under_every_gain_set_is_one_set_of_realizations():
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
    # every gain set counts, not the first two (tune compares four: Table 2, tuned, random, CEM)
    fc, fd = np.zeros(n, bool), np.zeros(n, bool)
    fc[13], fd[[17, 4]] = True, True
    four = dict(metrics, random=dict(metrics["tuned"], failed=fc), cem=dict(metrics["tuned"], failed=fd))
    common4 = ev.alive_in_all(four)
    assert np.flatnonzero(~common4).tolist() == [0, 4, 9, 11, 13, 17]


def test_the_ratio_to_table_2_on_common_realizations_carries_a_paired_bootstrap_interval():
    """ratio_interval resamples the realizations together: a gain set at exactly 0.25x on
    every realization has the interval [0.25, 0.25] however spread the realizations are
    (an unpaired interval would be wide); with realization-to-realization scatter the
    interval holds the ratio and is the same on every call (fixed seed), and the report
    prints it beside the ratio; Table 2's own row has none."""
    rng = np.random.default_rng(6)
    n = 400
    rms = rng.lognormal(-8, 1, size=(n, 2))
    lo, hi = ev.ratio_interval(0.25 * rms, rms)
    np.testing.assert_allclose(lo, [0.25, 0.25], rtol=1e-12)
    np.testing.assert_allclose(hi, [0.25, 0.25], rtol=1e-12)
    noisy = 0.25 * rms * rng.lognormal(0, 0.5, size=(n, 2))
    lo, hi = ev.ratio_interval(noisy, rms)
    r = noisy.mean(0) / rms.mean(0)
    assert np.all((np.array(lo) < r) & (r < np.array(hi))) and (lo, hi) == ev.ratio_interval(noisy, rms)
    assert np.all(np.isnan(ev.ratio_interval(noisy[:1], rms[:1])))
    zeros = np.zeros(n, bool)
    metrics = {"Table 2": {"rms_e1_late": rms, "sat_fraction": np.zeros((n, 2)), "failed": zeros, "lost": zeros},
               "tuned": {"rms_e1_late": noisy, "sat_fraction": np.zeros((n, 2)), "failed": zeros, "lost": zeros}}
    common = ev.alive_in_all(metrics)
    st = {k: ev.statistics(m, None, common, base=metrics["Table 2"]) for k, m in metrics.items()}
    c = st["tuned"]["rms_e1_late_common"]
    np.testing.assert_allclose(c["ratio"], r, rtol=1e-14)
    assert (c["ratio_lo"], c["ratio_hi"]) == (lo, hi)
    table = rp.results_table(st).splitlines()
    want = ", ".join(f"{x:.3g} [{a:.3g}, {b:.3g}]" for x, a, b in zip(r, lo, hi))
    assert f"| {want} |" in table[-1] and "[" not in table[-2].split("|")[-6]  # Table 2's row: no interval
    # and on how many of the realizations each is below Table 2 (Table 2's own row: none)
    below = (noisy < rms).mean(0)
    assert c["lower_share"] == below.tolist() and 0.9 < below.min()
    assert table[0].split("|")[-5].strip() == "share of those below Table 2"
    assert table[-1].split("|")[-5].strip() == ", ".join(f"{v:.3g}" for v in below)
    assert table[-2].split("|")[-5].strip() == "-"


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
    # C2's own k3, tuned, stays in [C2]: C1 and C3 read [gains], whose k3 stays Table 2's
    back = hj.load_config(tmp_path / "C2.toml")
    assert back.gains["k3"].tolist() == cfg.gains["k3"].tolist() == [300.0, 300.0]
    assert back.gains_for("C1")["k3"].tolist() == [300.0, 300.0]
    assert back.gains_for("C2")["k3"].tolist() == [333.3, 444.4]
    assert back.gains_for("C1")["k1"].tolist() == tuned["k1"].tolist()  # a shared gain is shared
    # k3 not tuned: C2 keeps its own 350, C1 its 300
    p = rp.write_tuned_gains(tmp_path / "C2k1.toml", cfg, "C2", {"k1": tuned["k1"]}, ["test"])
    back = hj.load_config(p)
    assert back.gains_for("C2")["k3"].tolist() == [350.0, 350.0] and back.gains_for("C1")["k3"].tolist() == [300.0, 300.0]


def test_history_csv_names_each_joints_column_and_leaves_missing_validations_empty(tmp_path):
    """history.csv: a per-joint value j is in column <name>_<j+1> (joint 1, joint 2), floats
    exactly (repr); an iteration without a validation leaves those cells empty."""
    import csv
    history = [{"iteration": 0, "loss": 1.0, "val_score": 1.0, "val_rms_e1_late": [1e-3, 2e-3],
                "val_sat_fraction": [0.1, 0.2], "train_rms_e1_late": [3e-3, 4e-3]},
               {"iteration": 1, "loss": 0.123456789012345, "train_rms_e1_late": [5e-3, 6e-3]}]
    p = rp.write_history(tmp_path / "history.csv", history, 2)
    rows = list(csv.DictReader(open(p)))
    assert [r["iteration"] for r in rows] == ["0", "1"]
    assert rows[0]["val_rms_e1_late_1"] == "0.001" and rows[0]["val_rms_e1_late_2"] == "0.002"
    assert rows[0]["val_sat_fraction_2"] == "0.2" and rows[1]["train_rms_e1_late_2"] == "0.006"
    assert rows[1]["val_rms_e1_late_1"] == "" and rows[1]["val_score"] == ""
    assert float(rows[1]["loss"]) == 0.123456789012345
    assert "val_rms_e1_late_0" not in rows[0] and "train_rms_e1_late_3" not in rows[0]


def test_heldout_sweep_in_float32_keeps_every_flag_and_the_metrics_within_tolerance():
    """`[evaluation] dtype = "float32"` (the default run's held-out sweep, 1.6x faster):
    the same realizations rounded to float32 (hydrojax sweep --dtype float32 rounds its
    draws the same way); no realization's failed or lost flag changes, a forced failure
    is flagged in both, and the late RMS error and saturation fraction agree within the
    stated tolerance."""
    import dataclasses

    import jax.numpy as jnp

    from tuning import objective as ob
    from tuning.problem import make_problem
    from tuning.realizations import draw
    from tuning.run import dtype_problem
    from tuning.space import make_space

    cfg = hj.default_config().with_sim(duration=0.15)
    prob = make_problem(cfg, "C1", make_space(cfg, "C1"), ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=500),
                        block=50)
    assert dtype_problem(prob, "float64") is prob
    p32 = dtype_problem(prob, "float32")
    assert p32.dtype == jnp.float32 and p32.spec == prob.spec and p32.block == prob.block
    params, keys = draw("robustness", cfg, 7, range(6))
    beta = np.asarray(params.plant.beta).copy()
    beta[2] = 1e14  # an absurd bulk modulus: realization 2 must fail in both precisions
    params = dataclasses.replace(params, plant=dataclasses.replace(params.plant, beta=jnp.asarray(beta)))
    cast = ev.cast_params(params, jnp.float32)
    assert cast.plant.beta.dtype == jnp.float32 and cast.plant.beta[0] == np.float32(beta[0])
    theta = prob.space.init_theta()
    m64 = ev.sweep_metrics(prob, theta, params, keys, chunk=6)
    m32 = ev.sweep_metrics(p32, theta, cast, keys, chunk=6)
    np.testing.assert_array_equal(m32["failed"], m64["failed"])
    np.testing.assert_array_equal(m32["lost"], m64["lost"])
    np.testing.assert_array_equal(m32["fail_reason"], m64["fail_reason"])
    assert m64["failed"].tolist() == [False, False, True, False, False, False]
    ok = ~m64["failed"]
    assert m32["rms_e1_late"].dtype == np.float32
    np.testing.assert_allclose(m32["rms_e1_late"][ok], m64["rms_e1_late"][ok], rtol=RTOL_FLOAT32)
    np.testing.assert_allclose(m32["sat_fraction"][ok], m64["sat_fraction"][ok], rtol=0, atol=SAT_ATOL_FLOAT32)



def test_trajectories_hand_the_program_host_arrays_wherever_theta_lives():
    """tracking.npz of a resumed run (theta read back from the checkpoint, on the host) must
    be the uninterrupted run's (theta from training, replicated over the devices).  With a
    replicated theta the program compiled for it gave other last bits (`hydrojax tune
    --quick --iterations 1 --batch 2 --duration 0.3` on two host devices: F3hat 0.026 apart
    between a run and its resume), so trajectories hands the program host arrays only."""
    import jax
    import jax.numpy as jnp
    seen = []

    class Prob:
        def records_fn(self, every):
            def f(th, params, key):
                seen.append([type(x) for x in jax.tree_util.tree_leaves((th, params, key))])
                return {"e1": jnp.repeat(th["k1"][:, None, :], 3, axis=1)}  # (theta, time, joint)
            return f

    on_device = {"k1": jax.device_put(np.array([1.0, 2.0]))}
    recs = ev.trajectories(Prob(), [{"k1": np.array([0.0, 0.0])}, on_device], {"beta": jnp.ones(2)},
                           jnp.zeros(2), 1)
    assert seen and all(t is np.ndarray for t in seen[0]), seen
    # each theta gets its own records (tracking.npz's table2_e1 and tuned_e1)
    assert [r["e1"].shape for r in recs] == [(3, 2), (3, 2)]
    assert recs[0]["e1"][0].tolist() == [0.0, 0.0] and recs[1]["e1"][0].tolist() == [1.0, 2.0]


def test_capacity_ratios_are_over_the_late_window_of_the_problems_arm():
    """evaluate.capacity_ratios (tune's 'within capacity' column) is the per-realization
    maximum of capacity_ratio over [T/2, T] of the problem's horizon, on its arm."""
    from types import SimpleNamespace

    import jax
    import jax.numpy as jnp
    from hydrojax import capacity
    from hydrojax.plant import get_arm
    from tuning.realizations import draw
    for arm in ("two_link", "one_link"):
        cfg = hj.default_config().with_values({"sim": {"arm": arm, "duration": 1.0}})
        params, _ = draw("robustness", cfg, 7, range(2))
        got = ev.capacity_ratios(SimpleNamespace(cfg=cfg), params)
        t = 0.5 + 1e-3 * np.arange(501)
        on_grid = jax.vmap(jax.vmap(lambda p, tk: capacity.capacity_ratio(get_arm(arm), p.plant, p.scenario, tk),
                                    in_axes=(None, 0)), in_axes=(0, None))  # (realization, t, joint)
        want = np.max(np.asarray(on_grid(params, jnp.asarray(t))), axis=1)
        np.testing.assert_allclose(got, want, rtol=1e-12, err_msg=arm)


def test_statistics_of_a_one_joint_arm_have_one_value_per_statistic():
    """A 1-joint arm's metrics are (n, 1): every statistic, NaN ones of an empty subset
    included, holds one value (not the two of a 2-link arm)."""
    rng = np.random.default_rng(8)
    n = 5
    m = {"rms_e1_late": rng.lognormal(-8, 1, (n, 1)), "sat_fraction": rng.uniform(0, 0.1, (n, 1)),
         "failed": np.ones(n, bool), "lost": np.zeros(n, bool)}
    st = ev.statistics(m, np.full((n, 1), 0.5), np.zeros(n, bool))
    for part in ("rms_e1_late", "rms_e1_late_tracking", "rms_e1_late_within_capacity", "rms_e1_late_common",
                 "sat_fraction"):
        for k, v in st[part].items():
            assert len(v) == 1 and np.isnan(v[0]), (part, k)
    ok = ev.statistics(dict(m, failed=np.zeros(n, bool)))
    np.testing.assert_allclose(ok["rms_e1_late"]["mean"], [m["rms_e1_late"].mean()], rtol=1e-14)
    assert len(ok["sat_fraction"]["p95"]) == 1


def test_statistics_with_both_capacity_ratios_and_common_realizations_keep_both():
    """tune passes both (its held-out table has a 'within capacity' and an 'alive under every
    gain set' column): neither set of statistics may replace the other."""
    rng = np.random.default_rng(9)
    n = 20
    rms = rng.lognormal(-8, 1, (n, 2))
    failed = np.zeros(n, bool)
    failed[3] = True
    ratio = rng.uniform(0.3, 1.2, (n, 2))
    common = np.ones(n, bool)
    common[[3, 5]] = False
    st = ev.statistics({"rms_e1_late": rms, "sat_fraction": np.zeros((n, 2)), "failed": failed,
                        "lost": np.zeros(n, bool)}, ratio, common)
    within = ~failed & np.all(ratio <= 1.0, axis=1)
    np.testing.assert_allclose(st["rms_e1_late_within_capacity"]["mean"], rms[within].mean(0), rtol=1e-14)
    assert st["beyond_capacity_rate"] == np.mean(np.any(ratio > 1.0, axis=1))
    np.testing.assert_allclose(st["rms_e1_late_common"]["mean"], rms[common].mean(0), rtol=1e-14)
    assert st["n_common"] == n - 2


def test_trajectories_record_at_the_asked_for_decimation():
    """trajectories asks the problem for records every ``record_every`` steps (tracking.npz's
    decimation), not every step."""
    asked = []

    class Prob:
        def records_fn(self, every):
            asked.append(every)
            return lambda th, params, key: {"e1": np.zeros((np.shape(th["k1"])[0], 4, 2))}

    recs = ev.trajectories(Prob(), [{"k1": np.zeros(2)}], {"beta": np.ones(2)}, np.zeros(2), 25)
    assert asked == [25] and recs[0]["e1"].shape == (4, 2)


def test_cast_params_rounds_floating_leaves_only():
    """cast_params rounds the floating leaves to the dtype; integer and bool leaves (indices,
    counts, switches) keep theirs."""
    import jax.numpy as jnp
    tree = {"beta": np.array([1.0 + 2 ** -40, 2.0]), "n": np.array([3, 2 ** 40], np.int64), "on": np.array([True]),
            "x32": np.array([0.5], np.float32)}
    out = ev.cast_params(tree, jnp.float32)
    assert {k: str(v.dtype) for k, v in out.items()} == {"beta": "float32", "n": "int64", "on": "bool",
                                                          "x32": "float32"}
    assert out["beta"].tolist() == [1.0, 2.0] and out["n"].tolist() == [3, 2 ** 40]


def test_sweep_metrics_returns_each_metric_of_the_one_theta_swept():
    """sweep_metrics sweeps the one theta over every realization in chunks of the size asked,
    with unit reference scales in the problem's dtype, and returns each metric of it by name
    (numpy, realization first)."""
    import types

    import jax.numpy as jnp
    seen = {}
    names = ("rms_e1_late", "sat_fraction", "max_abs_e1", "failed", "lost", "fail_reason")

    def forward_many(thetas, params, keys, refs, chunk):
        seen.update(thetas=thetas, params=params, keys=keys, refs=refs, chunk=chunk)
        aux = {k: jnp.full((1, 3, 2), float(i)) for i, k in enumerate(names)}
        aux["other"] = jnp.zeros((1, 3))
        return jnp.zeros((1, 3)), aux

    prob = types.SimpleNamespace(cfg=hj.default_config(), dtype=jnp.float32, forward_many=forward_many)
    m = ev.sweep_metrics(prob, "theta", "params", "keys", chunk=7)
    assert (seen["thetas"], seen["params"], seen["keys"], seen["chunk"]) == (["theta"], "params", "keys", 7)
    assert seen["refs"].track.dtype == jnp.float32 and seen["refs"].track.tolist() == [1.0, 1.0]
    assert list(m) == list(names)
    for i, k in enumerate(names):
        assert isinstance(m[k], np.ndarray) and m[k].tolist() == [[float(i)] * 2] * 3, k
