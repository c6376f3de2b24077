"""Sweep statistics and tables: numpy's numbers over the healthy realizations, strict JSON."""
import dataclasses
import json
import warnings

import numpy as np
import pytest

from hydrojax import io
from hydrojax import sweep_summary as ss


def synthetic_result(out, n=4, seed=11):
    """A finished two-controller sweep with distinct failures per controller and a pin (no simulation)."""
    import hydrojax as hj
    from hydrojax import distributions as dd
    cfg = hj.default_config().with_sim(duration=0.02, seed=seed)
    dist = dd.load_distribution({"distribution": {"name": "tiny"},
                                 "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}},
                                 "scenario": {"q0": {"law": "offset", "lo": -0.01, "hi": 0.01}}}, cfg)
    rng = np.random.default_rng(3)
    params = {"beta": rng.uniform(1e9, 1.4e9, n), "q0": rng.uniform(0.1, 1.0, (n, 2))}
    params["beta"][1] = 1e14
    finite = {"C1": np.array([True, False, True, True]), "C2": np.array([True, False, False, True])}
    reason = {c: np.where(f, "ok", "non-finite state") for c, f in finite.items()}
    ftime = {"C1": np.array([np.nan, 0.0125, np.nan, np.nan]), "C2": np.array([np.nan, 0.0031, 0.0187, np.nan])}
    ratio = rng.uniform(0.5, 1.5, (n, 2))
    metrics = {}
    for c in finite:
        m = _metrics(rng, n)
        metrics[c] = {k: np.where(finite[c].reshape((n,) + (1,) * (v.ndim - 1)), v, np.nan) for k, v in m.items()}
    summary = ss.summaries(("C1", "C2"), params, metrics, finite, reason, ratio, ftime)
    res = ss.SweepResult(controllers=("C1", "C2"), n=n, seed=seed, params=params, metrics=metrics, finite=finite,
                         fail_reason=reason, fail_time=ftime, summary=summary, traces=None, config=cfg,
                         distribution=dist, out=out, pins={1: {"beta": np.asarray(1e14)}},
                         capacity_ratio=ratio)
    manifest = {"config_sha256": "a" * 64, "distribution_sha256": "b" * 64, "numerics": "cpu-no-fma", "seed": seed}
    return res, manifest


def _metrics(rng, n):
    return {m: rng.lognormal(-6, 1, (n, 2)) if m in ss.JOINT_METRICS else rng.uniform(1e5, 2e7, n)
            for m in ss.METRICS}


def test_summarize_handles_all_failed_and_reasons():
    metrics = {m: np.full((3, 2) if m in ss.JOINT_METRICS else (3,), np.nan) for m in ss.METRICS}
    s = ss.summarize(metrics, np.zeros(3, bool), np.array(["runaway joint rate"] * 3))
    assert s["failure_rate"] == 1.0 and s["failures"] == {"runaway joint rate": 3}
    assert s["rms_e1_late"]["mean"] == [None, None] and s["p_min"]["worst"] is None
    assert s["rms_e1_late"]["worst_index"] == [-1, -1] and s["p_min"]["worst_index"] == -1  # no realization
    assert s["rms_e1_late"]["mean_ci"] == {"lo": [None, None], "hi": [None, None]}
    assert s["p_min"]["p95_ci"] == {"lo": None, "hi": None} and s["failure_rate_ci"]["hi"] == 1.0
    json.dumps(s, allow_nan=False)
    # no realization at all: nothing failed (rate 0), and the rate's interval is open
    empty = ss.summarize({m: np.zeros((0, 2) if m in ss.JOINT_METRICS else (0,)) for m in ss.METRICS},
                         np.zeros(0, bool))
    assert empty["failure_rate"] == 0.0 and empty["failure_rate_ci"] == {"lo": None, "hi": None}
    assert empty["n"] == 0 and empty["n_failed"] == 0


def test_quantile_intervals_are_the_order_statistics_a_binomial_count_gives():
    """The distribution-free 95 % intervals: the median of 100 between the 40th and 61st
    values (the textbook ranks), p95 of 1000 between the 936th and 964th, p95's upper end
    open below 72 realizations (0.95^71 > 0.025); and they cover: over 2000 samples of
    an exponential law each interval holds the true quantile at least 95 % of the time."""
    x = np.arange(100.0)[::-1]  # any order
    assert ss.quantile_interval(x, 0.5) == (39.0, 60.0)
    assert ss.quantile_interval(np.arange(1000.0), 0.95) == (935.0, 963.0)
    lo, hi = ss.quantile_interval(np.arange(71.0), 0.95)
    assert lo == 62.0 and np.isnan(hi)
    assert ss.quantile_interval(np.arange(72.0), 0.95) == (63.0, 71.0)
    # the median of 5 is bounded on neither side (P(B = 0) = 1/32 > 0.025), of 6 by its extremes
    lo, hi = ss.quantile_interval(np.arange(5.0), 0.5)
    assert np.isnan(lo) and np.isnan(hi)
    assert ss.quantile_interval(np.arange(6.0), 0.5) == (0.0, 5.0)
    two = np.stack([np.arange(100.0), 10 * np.arange(100.0)], axis=1)  # per joint
    np.testing.assert_array_equal(ss.quantile_interval(two, 0.5), ([39.0, 390.0], [60.0, 600.0]))
    rng = np.random.default_rng(0)
    for k, q in ((100, 0.5), (100, 0.95), (1000, 0.95)):
        xs = rng.exponential(size=(2000, k))
        true = -np.log1p(-q)
        ends = [ss.quantile_interval(row, q) for row in xs]
        cover = np.mean([lo <= true <= hi for lo, hi in ends])
        assert 0.95 <= cover < 0.99, (k, q, cover)


def test_wilson_interval_of_the_failure_rate():
    """Textbook values: 2 failures in 4 give [0.150, 0.850]; none in n give [0, z^2 / (n + z^2)]
    exactly (the normal approximation's [0, 0] would claim certainty); all in n, [n / (n + z^2), 1]."""
    z2 = 1.959963984540054 ** 2
    np.testing.assert_allclose(ss.wilson_interval(2, 4), (0.15003898915214947, 0.8499610108478506), rtol=1e-12)
    lo, hi = ss.wilson_interval(0, 100)
    assert lo == 0.0 and hi == pytest.approx(z2 / (100 + z2), rel=1e-12)
    lo, hi = ss.wilson_interval(100, 100)
    assert hi == 1.0 and lo == pytest.approx(100 / (100 + z2), rel=1e-12)
    # exactly 1 where mid + half rounds to 0.9999999999999999 (n = 10, 13, 4096), and no interval of nothing
    assert [ss.wilson_interval(n, n)[1] for n in (10, 13, 4096)] == [1.0, 1.0, 1.0]
    assert all(np.isnan(ss.wilson_interval(0, 0)))


def test_summarize_equals_numpy_over_the_healthy_realizations():
    rng = np.random.default_rng(3)
    n = 41
    m = _metrics(rng, n)
    finite = rng.uniform(size=n) > 0.2
    for k in m:  # a failed realization's metrics are NaN in a sweep: they must not count
        m[k][~finite] = np.nan
    ratio = rng.uniform(0.5, 1.3, (n, 2))
    s = ss.summarize(m, finite, np.where(finite, "ok", "non-finite state"), ratio)
    ok = finite
    for k in ss.METRICS:
        x = m[k][ok]
        np.testing.assert_array_equal(s[k]["mean"], np.mean(x, 0))
        np.testing.assert_array_equal(s[k]["std"], np.std(x, 0))
        for q in (5, 50, 95, 99):
            np.testing.assert_array_equal(s[k][f"p{q}"], np.percentile(x, q, 0))
        worst = np.min(x, 0) if k == "p_min" else np.max(x, 0)
        np.testing.assert_array_equal(s[k]["worst"], worst)
        idx = np.asarray(s[k]["worst_index"])
        np.testing.assert_array_equal(m[k][idx, [0, 1]] if x.ndim > 1 else m[k][idx], worst)
        # 95 % intervals: the mean's from its standard error, the percentiles' from order statistics
        half = 1.959963984540054 * np.std(x, 0, ddof=1) / np.sqrt(x.shape[0])
        np.testing.assert_allclose(s[k]["mean_ci"]["lo"], np.mean(x, 0) - half, rtol=1e-14)
        np.testing.assert_allclose(s[k]["mean_ci"]["hi"], np.mean(x, 0) + half, rtol=1e-14)
        for q in (50, 95):
            lo, hi = ss.quantile_interval(x, q / 100)
            assert s[k][f"p{q}_ci"] == {"lo": ss._none_if_nan(lo), "hi": ss._none_if_nan(hi)}
        assert all(v is None for v in np.atleast_1d(s[k]["p95_ci"]["hi"]))  # < 72 healthy: p95 open above
        p50, ci = np.atleast_1d(s[k]["p50"]), s[k]["p50_ci"]
        assert np.all((np.atleast_1d(ci["lo"]) < p50) & (p50 < np.atleast_1d(ci["hi"])))
    assert s["n"] == n and s["n_failed"] == int((~finite).sum()) and s["failure_rate"] == np.mean(~finite)
    assert s["failure_rate_ci"] == dict(zip(("lo", "hi"), ss.wilson_interval(s["n_failed"], n)))
    assert s["failures"] == {"non-finite state": int((~finite).sum())}
    within = finite & np.all(ratio <= 1, 1)
    assert s["within_capacity"]["n"] == int(within.sum())
    np.testing.assert_array_equal(s["within_capacity"]["rms_e1_late"]["mean"], np.mean(m["rms_e1_late"][within], 0))
    assert s["beyond_capacity_rate"] == np.mean(np.any(ratio > 1, 1))


def test_sensitivity_is_spearman_over_healthy_realizations():
    rng = np.random.default_rng(4)
    n = 30
    x = rng.uniform(0.5, 2.0, n)
    m = _metrics(rng, n)
    m["rms_e1_late"] = np.stack([np.exp(x), -x ** 3], 1)  # monotone in x: rho = +1 and -1
    finite = np.ones(n, bool)
    finite[[2, 9]] = False
    m["rms_e1_late"][~finite] = np.nan
    params = {"beta": x, "const": np.full(n, 1.0), "Bv": np.stack([x, rng.uniform(size=n)], 1)}
    sens = ss.sensitivity(params, m, finite)["rms_e1_late"]
    np.testing.assert_allclose(sens["beta"], [1.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(sens["Bv_1"], [1.0, -1.0], atol=1e-12)
    assert sens["const"] == [None, None]  # a constant column has no rank correlation
    assert abs(sens["Bv_2"][0]) < 0.9
    # nor a constant metric (a share that never saturates): None, not NaN
    m["sat_fraction"] = np.zeros((n, 2))
    assert ss.sensitivity(params, m, finite)["sat_fraction"]["beta"] == [None, None]


def _spearman_by_definition(x, y):
    """Pearson correlation of mid-ranks, each rank counted pair by pair (no sorting)."""
    def ranks(v):
        return np.array([np.sum(v < a) + (np.sum(v == a) + 1) / 2 for a in v])
    return float(np.corrcoef(ranks(x), ranks(y))[0, 1])


def test_spearman_gives_ties_their_mean_rank_whatever_the_order():
    """Saturated shares and pressures at Pr tie often: ties share their mean rank, so rho
    is the textbook one and does not depend on the realizations' order (ranking ties in
    index order made the same 16 pairs give anything from -0.11 to 0.42)."""
    assert ss._spearman(np.arange(10.0), np.r_[np.ones(9), 2.0]) == pytest.approx(0.5222329678670935, abs=1e-12)
    rng = np.random.default_rng(5)
    x = rng.integers(0, 4, 16).astype(float)  # many ties on both sides
    y = np.where(rng.uniform(size=16) < 0.5, 0.0, rng.uniform(size=16))
    ref = _spearman_by_definition(x, y)
    for _ in range(20):
        p = rng.permutation(16)
        assert ss._spearman(x[p], y[p]) == pytest.approx(ref, abs=1e-12)
    # untied: the plain rank correlation; non-finite pairs are left out, not ranked last
    u, v = rng.uniform(size=12), rng.uniform(size=12)
    assert ss._spearman(u, v) == pytest.approx(_spearman_by_definition(u, v), abs=1e-12)
    v_nan = v.copy()
    v_nan[[0, 5]] = [np.nan, np.inf]
    keep = np.isfinite(v_nan)
    assert ss._spearman(u, v_nan) == pytest.approx(_spearman_by_definition(u[keep], v[keep]), abs=1e-12)
    assert ss._spearman(u[:3], np.r_[v[:2], np.nan]) is None  # fewer than 3 finite pairs


def test_a_one_link_sweeps_per_joint_sensitivity_is_a_list_like_its_statistics():
    n = 8
    rng = np.random.default_rng(6)
    m = {k: (v[:, :1] if v.ndim > 1 else v) for k, v in _metrics(rng, n).items()}
    sens = ss.sensitivity({"beta": rng.uniform(size=n)}, m, np.ones(n, bool))
    assert isinstance(sens["rms_e1_late"]["beta"], list) and len(sens["rms_e1_late"]["beta"]) == 1
    assert not isinstance(sens["p_min"]["beta"], list)  # a whole-arm metric: one number
    st = ss.summarize(m, np.ones(n, bool))
    assert len(st["rms_e1_late"]["mean"]) == 1


def test_csv_columns_number_joints_and_write_nan_inf_and_bools():
    txt = ss.csv_text(ss.csv_columns({"a": np.array([1.5, np.nan, np.inf, -np.inf]),
                                      "b": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]]),
                                      "ok": np.array([True, False, True, True])}))
    assert txt.splitlines() == ["a,b_1,b_2,ok", "1.5,1.0,2.0,true", "nan,3.0,4.0,false", "inf,5.0,6.0,true",
                                "-inf,7.0,8.0,true"]
    assert np.array_equal(np.genfromtxt(txt.splitlines()[1:], delimiter=",", usecols=0),
                          [1.5, np.nan, np.inf, -np.inf], equal_nan=True)


def test_within_capacity_percentiles_are_numpys():
    rng = np.random.default_rng(7)
    n = 50
    m = {k: rng.lognormal(-6, 1, (n, 2)) if k in ss.JOINT_METRICS else rng.uniform(1e5, 2e7, n) for k in ss.METRICS}
    finite = rng.uniform(size=n) > 0.2
    ratio = rng.uniform(0.5, 1.3, (n, 2))
    s = ss.summarize(m, finite, None, ratio)
    sel = finite & np.all(ratio <= 1.0, 1)
    x = m["rms_e1_late"][sel]
    for q in (50, 95):
        np.testing.assert_array_equal(s["within_capacity"]["rms_e1_late"][f"p{q}"], np.percentile(x, q, 0))


def test_written_files_hold_each_controllers_columns_the_seed_and_the_pins(tmp_path):
    """write_files: realizations.npz/.csv carry every controller's own columns (fail_time
    included), sweep.json the seed and the pinned values, summary.md a regenerate command
    with the seed; config.toml and distribution.toml load back to what ran; no temp file."""
    import tomllib

    import hydrojax as hj
    from hydrojax import distributions as dd
    res, manifest = synthetic_result(tmp_path)
    # values off the defaults in every section, so that config.toml shows it keeps them all
    res = dataclasses.replace(res, config=res.config.with_values(
        {"gains": {"k1": [90, 450]}, "plant": {"beta": 1.1e9}, "nominal": {"JL": 17.0},
         "scenario": {"q0": [1.05, 0.5]}, "C2": {"k3": 400}}))
    ss.write_files(res, manifest, 4)
    z = np.load(tmp_path / "realizations.npz")
    for c in res.controllers:
        np.testing.assert_array_equal(z[f"{c}_fail_time"], res.fail_time[c])
        np.testing.assert_array_equal(z[f"{c}_finite"], res.finite[c])
        for m in ss.METRICS:
            np.testing.assert_array_equal(z[f"{c}_{m}"], res.metrics[c][m])
    np.testing.assert_array_equal(z["param_q0"], res.params["q0"])
    np.testing.assert_array_equal(z["capacity_ratio"], res.capacity_ratio)
    np.testing.assert_array_equal(z["index"], np.arange(4))
    rows = (tmp_path / "realizations.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 5 and header[:4] == ["index", "param_beta", "param_q0_1", "param_q0_2"]
    row2 = dict(zip(header, rows[3].split(",")))  # realization 2: C1 healthy, C2 failed at 0.0187 s
    assert (row2["C1_fail_time"], row2["C2_fail_time"], row2["C2_finite"]) == ("nan", "0.0187", "false")
    info = json.loads((tmp_path / "sweep.json").read_text())
    assert info["seed"] == 11 and info["n"] == 4 and info["controllers"] == ["C1", "C2"]
    assert info["pins"] == {"1": {"beta": 1e14}} and info["manifest"] == manifest
    # no traces in this result: the command says so, or a rerun of it would add them
    assert info["command"].endswith("--controller C1,C2 --n 4 --seed 11 --no-traces --out NEW_DIR")
    md = (tmp_path / "summary.md").read_text()
    assert info["command"] in md
    assert "| C2 | 0.5 | [0.15, 0.85] | 2 / 4 | non-finite state: 2 |" in md  # Wilson's interval of 2 in 4
    # the worst realization's index as the whole number it is (.4g made 12345 "1.234e+04")
    w = res.summary["C1"]["rms_e1_late"]["worst_index"]
    row = next(line for line in md.split("## C1")[1].splitlines() if line.startswith("| rms_e1_late |"))
    assert row.endswith(f"| {', '.join(map(str, w))} |")
    assert "per-joint values are listed joint 1, joint 2." in md
    md_big = ss.summary_md(dataclasses.replace(res, summary={c: {**res.summary[c], "rms_e1_late": {
        **res.summary[c]["rms_e1_late"], "worst_index": [12345, 99999]}} for c in res.controllers}), manifest, 4)
    assert "| 12345, 99999 |" in md_big
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["C2"]["n_failed"] == 2 and summary["C1"]["failure_rate"] == 0.25
    back = hj.load_config(tmp_path / "config.toml")
    assert back.to_toml() == res.config.to_toml() and back.sim["seed"] == 11
    assert back.gains["k1"].tolist() == [90, 450] and back.controllers["C2"]["k3"].tolist() == [400, 400]
    assert back.plant["beta"] == 1.1e9 and back.nominal["JL"] == 17.0 and back.scenario["q0"].tolist() == [1.05, 0.5]
    dist = dd.load_distribution(tmp_path / "distribution.toml", back)
    assert dist.digest() == res.distribution.digest() and dist.name == "tiny"
    assert tomllib.loads((tmp_path / "config.toml").read_text())["sim"]["duration"] == 0.02
    assert not (tmp_path / "traces.npz").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_the_regenerate_command_carries_the_numerics_and_the_traces_decimation(tmp_path):
    """FMA contraction and the traces' decimation change a sweep's files: the recorded
    command must repeat them (and, under FMA, the block size and device count)."""
    import dataclasses
    res, _ = synthetic_result(tmp_path)
    base = "hydrojax sweep --config config.toml --distribution distribution.toml --controller C1,C2 --n 4 --seed 11"
    assert ss.regenerate_command(res) == base + " --no-traces --out NEW_DIR"
    fma = dataclasses.replace(res, numerics="cpu-fma-no-ynn", traces={"C1_e1": np.zeros((1, 2, 2))},
                              timing={"devices": 2})
    # under FMA the batch shape moves the last bits: the command names it
    assert ss.regenerate_command(fma, 7, 8) == base + " --allow-fma --block 8 --devices 2 --trace-every 7 --out NEW_DIR"
    assert ss.regenerate_command(dataclasses.replace(fma, numerics="cpu-no-fma-no-ynn"), 7) == \
        base + " --trace-every 7 --out NEW_DIR"
    # on a GPU the batch shape moves the last bits too (XLA:GPU contracts multiply-adds): the
    # block size is named, the GPU count in the text (--devices sets host devices only)
    gpu = dataclasses.replace(fma, numerics="gpu")
    assert ss.regenerate_command(gpu, 7, 8) == base + " --block 8 --trace-every 7 --out NEW_DIR"
    text = ss.summary_md(gpu, {"config_sha256": "a" * 64, "distribution_sha256": "b" * 64, "numerics": "gpu"}, 8)
    assert "Regenerate (bitwise, on 2 gpu device(s)):" in text and "any block size" not in text
    # under FMA on a CPU the devices are the host's; with no timing (a loaded sweep) the count is unknown
    man = {"config_sha256": "a" * 64, "distribution_sha256": "b" * 64, "numerics": "cpu-fma-no-ynn"}
    assert "Regenerate (bitwise, on 2 host device(s)):" in ss.summary_md(fma, man, 8)
    assert "Regenerate (bitwise, on the same device count):" in ss.summary_md(
        dataclasses.replace(fma, timing=None), man, 8)
    assert "Regenerate (bitwise, any block size or device count):" in ss.summary_md(res, man, 8)


def test_each_controllers_columns_and_tables_are_its_own(tmp_path):
    """The two controllers fail differently (C2 also at realization 2) and have their own
    metrics: realizations.npz/.csv hold each one's failure reasons, and each controller's
    section and within-capacity row of summary.md show that controller's statistics."""
    res, manifest = synthetic_result(tmp_path)
    ratio = np.full((res.n, 2), 0.8)  # every realization within capacity: C1 has 3 healthy ones there, C2 2
    res = dataclasses.replace(res, capacity_ratio=ratio, summary={c: {
        **res.summary[c], **ss.summarize(res.metrics[c], res.finite[c], res.fail_reason[c], ratio)}
        for c in res.controllers})
    ss.write_files(res, manifest, 4)
    z = np.load(tmp_path / "realizations.npz")
    for c in res.controllers:
        np.testing.assert_array_equal(z[f"{c}_fail_reason"], res.fail_reason[c])
    rows = (tmp_path / "realizations.csv").read_text().splitlines()
    row2 = dict(zip(rows[0].split(","), rows[3].split(",")))
    assert (row2["C1_fail_reason"], row2["C2_fail_reason"]) == ("ok", "non-finite state")
    md = (tmp_path / "summary.md").read_text()
    for c in res.controllers:
        s = res.summary[c]
        section = md.split(f"## {c}\n")[1].split("\n## ")[0]
        for m in ss.METRICS:
            st = s[m]
            digits = 7 if ss.UNITS[m] == "Pa" else 4  # pressures to 7
            row = (f"| {m} | {ss.UNITS[m]} | " + " | ".join(ss.fmt(st[k], digits) for k in ss.STATS)
                   + f" | {', '.join(str(i) for i in np.atleast_1d(st['worst_index']))} |")
            assert row in section.splitlines(), (c, m)
        w = s["within_capacity"]
        assert (f"| {c} | {w['n']} | {ss.fmt(w['rms_e1_late']['mean'])} | {ss.fmt(w['rms_e1_late']['p50'])} | "
                f"{ss.fmt(w['rms_e1_late']['p95'])} | {ss.fmt(s['rms_e1_late']['mean'])} |") in md.splitlines(), c
    assert [res.summary[c]["within_capacity"]["n"] for c in res.controllers] == [3, 2]  # (not trivially)


def test_summarize_excludes_failed_realizations_by_their_flag_not_by_nan():
    """summarize is public: a failed realization's metrics count nowhere even when finite
    (only the sweep's own files blank them to NaN)."""
    rng = np.random.default_rng(8)
    n = 12
    m = _metrics(rng, n)
    finite = np.ones(n, bool)
    finite[[1, 6]] = False
    blank = {k: np.where(finite.reshape((n,) + (1,) * (v.ndim - 1)), v, np.nan) for k, v in m.items()}
    junk = {k: np.where(finite.reshape((n,) + (1,) * (v.ndim - 1)), v, 1e30) for k, v in m.items()}
    ratio = rng.uniform(0.5, 1.2, (n, 2))
    assert ss.summarize(junk, finite, None, ratio) == ss.summarize(blank, finite, None, ratio)


def _three_controllers(n=80, seed=21):
    """Per-realization metrics of C1, C2 = 0.5 x C1 exactly, C3 = C1 x scatter, with
    each controller failing realizations of its own (a failed one's metrics are junk)."""
    rng = np.random.default_rng(seed)
    m1 = _metrics(rng, n)
    m2 = {k: 0.5 * v for k, v in m1.items()}
    m3 = {k: v * rng.lognormal(0.0, 0.4, v.shape) for k, v in m1.items()}
    m3["sat_fraction"][:40] = m1["sat_fraction"][:40]  # ties, which are neither below nor above
    finite = {c: np.ones(n, bool) for c in ("C1", "C2", "C3")}
    finite["C1"][[3, 9]] = False
    finite["C2"][[9, 17]] = False
    finite["C3"][[30]] = False
    metrics = {}
    for c, m in (("C1", m1), ("C2", m2), ("C3", m3)):
        metrics[c] = {k: np.where(finite[c].reshape((n,) + (1,) * (v.ndim - 1)), v, 1e30) for k, v in m.items()}
    return metrics, finite


def test_paired_comparison_is_over_the_realizations_every_controller_kept_healthy():
    """Common random numbers: each controller after the first against the first on the
    same realizations (those no controller failed: 76 of 80 here), its mean over the
    reference's equal to numpy's there, an exact 0.5x controller's interval [0.5, 0.5]
    however spread the realizations (a paired interval), the share below the reference
    counted with ties excluded and its Wilson interval; a single controller has none."""
    metrics, finite = _three_controllers()
    pr = ss.paired(metrics, finite, ("C1", "C2", "C3"))
    assert set(pr) == {"C2", "C3"}
    common = finite["C1"] & finite["C2"] & finite["C3"]
    k = int(common.sum())
    assert k == 76 and pr["C2"]["n"] == pr["C3"]["n"] == k and pr["C3"]["reference"] == "C1"
    for m in ss.JOINT_METRICS:
        x1, x2, x3 = (metrics[c][m][common] for c in ("C1", "C2", "C3"))
        np.testing.assert_allclose(pr["C2"][m]["ratio"], [0.5, 0.5], rtol=1e-14)
        np.testing.assert_allclose(pr["C2"][m]["ratio_ci"]["lo"], [0.5, 0.5], rtol=1e-12)
        np.testing.assert_allclose(pr["C2"][m]["ratio_ci"]["hi"], [0.5, 0.5], rtol=1e-12)
        assert pr["C2"][m]["lower_share"] == [1.0, 1.0] and pr["C2"][m]["equal_share"] == [0.0, 0.0]
        r = pr["C3"][m]
        np.testing.assert_array_equal(r["ratio"], x3.mean(0) / x1.mean(0))
        assert np.all((np.array(r["ratio_ci"]["lo"]) < r["ratio"]) & (np.array(r["ratio"]) < r["ratio_ci"]["hi"]))
        below = np.sum(x3 < x1, axis=0)
        np.testing.assert_array_equal(r["lower_share"], below / k)
        np.testing.assert_array_equal(r["equal_share"], np.sum(x3 == x1, axis=0) / k)
        for j in range(2):
            assert (r["lower_share_ci"]["lo"][j], r["lower_share_ci"]["hi"][j]) == ss.wilson_interval(int(below[j]), k)
    assert pr["C3"]["sat_fraction"]["equal_share"] == [36 / k] * 2  # the 40 ties, less 4 failed
    # the failed realizations' junk reaches nothing: the same result with other junk there
    other = {c: {m: np.where(np.isin(v, 1e30), 7.0, v) for m, v in mc.items()} for c, mc in metrics.items()}
    assert ss.paired(other, finite, ("C1", "C2", "C3")) == pr
    assert ss.paired(metrics, finite, ("C2",)) == {}
    # the reference is the first named: C2 against C3 is another comparison
    assert ss.paired(metrics, finite, ("C2", "C1"))["C1"]["rms_e1_late"]["ratio"] == pytest.approx([2.0, 2.0])
    json.dumps(pr, allow_nan=False)


def test_the_paired_interval_covers_the_ratio_of_means_at_its_level():
    """Over 300 samples of 200 realizations (2 joints: 600 intervals), base errors lognormal
    with a tenfold spread, the compared controller 0.6x on average with 30 % scatter of its
    own: the paired bootstrap interval holds the true 0.6 about 95 % of the time (an
    unpaired interval would be far wider and hold it nearly always)."""
    rng = np.random.default_rng(12)
    hits = []
    for _ in range(300):
        base = rng.lognormal(-8, 1, size=(200, 2))
        x = 0.6 * base * rng.lognormal(-0.045, 0.3, size=(200, 2))  # E[lognormal(-0.045, 0.3)] = 1
        lo, hi = ss.paired_ratio_interval(x, base)
        hits += [a <= 0.6 <= b for a, b in zip(lo, hi)]
    assert 0.91 <= np.mean(hits) <= 0.98


def test_summary_md_and_json_carry_the_paired_comparison(tmp_path):
    """write_files: summary.json's second controller holds its paired comparison with the
    first; summary.md tabulates it (ratio, interval, share below) for every per-joint metric."""
    res, manifest = synthetic_result(tmp_path)
    ss.write_files(res, manifest, 4)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "paired" not in summary["C1"] and summary["C2"]["paired"]["n"] == 2  # realizations 0 and 3
    r = summary["C2"]["paired"]["rms_e1_late"]
    x1, x2 = (res.metrics[c]["rms_e1_late"][[0, 3]] for c in ("C1", "C2"))
    np.testing.assert_allclose(r["ratio"], x2.mean(0) / x1.mean(0), rtol=1e-15)
    md = (tmp_path / "summary.md").read_text()
    assert "## Paired comparison with C1" in md and "On the 2 that every one kept healthy" in md
    for m in ss.JOINT_METRICS:
        q = summary["C2"]["paired"][m]
        assert f"| C2 | {m} | {ss.paired_cells(q)} |" in md.splitlines(), m


def test_printed_statistics_never_read_as_a_landmark_they_are_not():
    """summary.md rounds to 3-4 digits.  An interval that excludes 1 ([0.9993, 0.9998]) read
    '[0.999, 1]', a share of 0.9996 '1' ("always lower"), 3 of 10,000 realizations beyond
    capacity '0.0 %', a p_max of 4.9996e6 '5e+06' (Ps).  Interval ends round outward, and
    take more digits where they would print a landmark (1 for a ratio; 0, 0.5, 1 for a
    share) they are not; pressures print 7 digits."""
    r = {"ratio": 0.9996, "ratio_ci": {"lo": 0.9993, "hi": 0.9998}, "lower_share": 0.9996,
         "lower_share_ci": {"lo": 0.9991, "hi": 0.9998}}
    assert ss.paired_cells(r) == "0.9996 | [0.999, 0.9998] | 0.9996 | [0.999, 0.9998]"
    assert ss.fmt_interval({"lo": [1.0004, None], "hi": [1.2, 0.3]}, 3, ss.RATIO_PIVOTS) == "[1.0004, 1.2]; [.., 0.3]"
    assert ss.fmt_interval({"lo": 0.548, "hi": 1.0}, 3, ss.RATIO_PIVOTS) == "[0.548, 1]"  # 1 itself is 1
    assert ss.fmt_interval({"lo": 0.12345, "hi": 0.12345}) == "[0.1234, 0.1235]"  # outward
    assert ss.fmt(0.03, 3, (0.0, 100.0)) == "0.03" and ss.fmt(4.9996e6, 7) == "4999600"
    assert ss.fmt(0.126, 3, ss.SHARE_PIVOTS) == "0.126" and ss.fmt(0.49996, 3, ss.SHARE_PIVOTS) == "0.49996"
    assert ss.fmt(None) == "-" and ss.fmt([1.23456, 2.0]) == "1.235, 2"
    assert ss.fmt([0.99996, 2.0], 3, ss.RATIO_PIVOTS) == "0.99996, 2"  # a per-joint ratio keeps its pivots
    # outward for a negative interval too: lo toward -inf, hi toward +inf (not toward / away from 0)
    assert ss.fmt_interval({"lo": [-1.23456], "hi": [-1.23454]}, 3) == "[-1.24, -1.23]"


def test_failure_times_tell_the_start_up_from_the_tracking(tmp_path):
    """summary.json's fail_times are numpy's min / median / max over the failed realizations'
    fail_time, with the count before STARTUP_S (2 s, the window max_abs_e1_after_2s leaves
    out); summary.md prints them in each controller's failure row; a sweep with no failures
    has none (null) and counts 0."""
    n = 6
    finite = np.array([True, False, False, True, False, True])
    ftime = np.array([np.nan, 0.45, 7.2, np.nan, 1.999, np.nan])
    metrics = {m: np.where(finite.reshape((n,) + (1,) * (v.ndim - 1)), v, np.nan)
               for m, v in _metrics(np.random.default_rng(0), n).items()}
    s = ss.summarize(metrics, finite, np.where(finite, "ok", "runaway joint rate"), None, ftime)
    ft = s["fail_times"]
    assert (ft["min"], ft["p50"], ft["max"]) == (0.45, float(np.median([0.45, 7.2, 1.999])), 7.2)
    assert ft["before_startup_end"] == 2 and ft["startup_end"] == ss.STARTUP_S == 2.0
    none = ss.summarize(metrics, np.ones(n, bool), None, None, np.full(n, np.nan))["fail_times"]
    assert none["before_startup_end"] == 0 and none["min"] is None and none["max"] is None
    assert "fail_times" not in ss.summarize(metrics, finite)  # only where the times are given
    res, manifest = synthetic_result(tmp_path)  # C1 fails realization 1 at 0.0125 s; C2 1 and 2
    ss.write_files(res, manifest, 4)
    md = (tmp_path / "summary.md").read_text().splitlines()
    row = {c: next(line for line in md if line.startswith(f"| {c} | ")) for c in ("C1", "C2")}  # the failure table's
    assert row["C1"].endswith(" | 1 | 0.0125 / 0.0125 / 0.0125 |")
    assert row["C2"].endswith(" | 2 | 0.0031 / 0.0109 / 0.0187 |")
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["C2"]["fail_times"]["before_startup_end"] == 2


def test_the_bootstrap_resamples_every_realization_and_needs_two():
    """numpy's integers(0, k) excludes k: of two realizations (ratios 1 and 3 to a base of 1)
    each resample is both of the first (1), both of the second (3) or one of each (2), the
    first two with probability 1/4, so the 2.5 % and 97.5 % points are exactly 1 and 3 (an
    off-by-one that never draws the last realization gives [1, 1]); one realization has no
    interval (NaN), not a zero-width one that claims certainty."""
    lo, hi = ss.paired_ratio_interval(np.array([[1.0], [3.0]]), np.array([[1.0], [1.0]]))
    assert (lo, hi) == ([1.0], [3.0])
    lo, hi = ss.paired_ratio_interval(np.array([[1.0, 2.0]]), np.array([[2.0, 2.0]]))
    assert np.all(np.isnan(lo)) and np.all(np.isnan(hi))
    # written out: the documented draws, each resample's ratio of means, its 2.5 % and 97.5 % points
    rng = np.random.default_rng(9)
    xb = rng.lognormal(0, 1, (30, 2))
    x = xb * rng.lognormal(0, 0.5, (30, 2))
    idx = np.random.default_rng(ss.BOOTSTRAP_SEED).integers(0, 30, size=(ss.BOOTSTRAP_RESAMPLES, 30))
    want = np.percentile(x[idx].mean(1) / xb[idx].mean(1), [2.5, 97.5], axis=0)
    np.testing.assert_array_equal(ss.paired_ratio_interval(x, xb), want.tolist())
    metrics, finite = _three_controllers()
    for c in finite:
        finite[c][1:] = False
    one = ss.paired(metrics, finite, ("C1", "C2"))["C2"]["rms_e1_late"]
    assert one["ratio"] == pytest.approx([0.5, 0.5]) and one["ratio_ci"] == {"lo": [None, None], "hi": [None, None]}


def test_a_ratio_to_a_zero_mean_is_null_not_inf():
    """A reference that never saturates (sat_fraction 0 on every common realization) makes
    the ratio x / 0: null in the paired block, so that strict JSON (sweep_compare --json)
    can hold it and summary.md prints '-' rather than 'inf'."""
    metrics, finite = _three_controllers()
    metrics["C1"]["sat_fraction"] = np.zeros_like(metrics["C1"]["sat_fraction"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and quietly: no RuntimeWarning reaches the user
        r = ss.paired(metrics, finite, ("C1", "C2"))["C2"]["sat_fraction"]
    assert r["ratio"] == [None, None]
    json.dumps(r, allow_nan=False)


def test_each_controllers_sensitivity_is_over_its_own_healthy_realizations():
    """C2 and C3 fail realizations C1 keeps (9 and 17, 30) and keep one C1 fails (3): each
    one's Spearman rho is over its own healthy set, not the first controller's."""
    metrics, finite = _three_controllers()
    params = {"beta": np.random.default_rng(1).uniform(size=80)}
    s = ss.summaries(("C1", "C2", "C3"), params, metrics, finite)
    for c in ("C1", "C2", "C3"):
        assert s[c]["sensitivity"] == ss.sensitivity(params, metrics[c], finite[c]), c
    assert s["C3"]["sensitivity"] != ss.sensitivity(params, metrics["C3"], finite["C1"])


def test_a_failure_at_the_start_up_end_itself_is_a_tracking_failure():
    """fail_time is step x dt, and step 20,000 at dt = 1e-4 is 2.0 s exactly: it lies in the
    window max_abs_e1_after_2s measures (t >= 2 s), so it is not counted before the start-up end."""
    finite = np.array([False, False, True, True])
    ft = np.array([1.9999, 20000 * 1e-4, np.nan, np.nan])
    m = {k: np.ones((4, 2)) if k in ss.JOINT_METRICS else np.ones(4) for k in ss.METRICS}
    assert ss.summarize(m, finite, None, None, ft)["fail_times"]["before_startup_end"] == 1


def _with_summary(res, controller, **entries):
    s = {c: dict(res.summary[c]) for c in res.controllers}
    s[controller].update(entries)
    return dataclasses.replace(res, summary=s)


def _section(md, controller):
    return md.split(f"## {controller}\n")[1].split("\n## ")[0].splitlines()


def test_summary_md_prints_the_intervals_failures_capacity_and_ranking_it_is_given(tmp_path):
    """summary.md's tables read summary.json's numbers in their own columns: the 95 %
    interval table's mean | p50 | p95 (p50 and p95 differ here), the failure rate's
    interval without rounding 0.49996 to 0.5, fail times to 4 digits, the share beyond
    capacity in per cent, the sensitivity table largest |rho| first."""
    res, man = synthetic_result(tmp_path)
    md = ss.summary_md(res, man, 4)
    sec = _section(md, "C1")
    for m in ss.METRICS:
        st, d = res.summary["C1"][m], (7 if ss.UNITS[m] == "Pa" else 4)
        row = f"| {m} | " + " | ".join(ss.fmt_interval(st[f"{k}_ci"], d) for k in ("mean", "p50", "p95")) + " |"
        assert row in sec, m
    assert res.summary["C1"]["rms_e1"]["p50_ci"] != res.summary["C1"]["rms_e1"]["p95_ci"]
    ratio = np.array([[0.5, 0.9], [1.2, 0.3], [0.8, 0.8], [0.2, 1.01]])  # 2 of 4 beyond: 50 %
    summ = ss.summaries(res.controllers, res.params, res.metrics, res.finite, res.fail_reason, ratio, res.fail_time)
    half = ss.summary_md(dataclasses.replace(res, capacity_ratio=ratio, summary=summ), man, 4)
    assert "\n50 % of the realizations ask a joint" in half
    for rate, shown in ((0.999996, "99.9996"), (1.0, "100"), (3e-6, "0.0003"), (0.0, "0")):  # all, none: exactly
        s1 = {**summ, "C1": {**summ["C1"], "beyond_capacity_rate": rate}}
        text = ss.summary_md(dataclasses.replace(res, capacity_ratio=ratio, summary=s1), man, 4)
        assert f"\n{shown} % of the realizations ask a joint" in text, rate
    md = ss.summary_md(_with_summary(res, "C1", failure_rate_ci={"lo": 0.4, "hi": 0.49996}), man, 4)
    assert "| C1 | 0.25 | [0.4, 0.49996] |" in md
    md = ss.summary_md(_with_summary(res, "C1", failure_rate=0.99996), man, 4)  # 1 in 25,000 survived: not "1"
    assert "| C1 | 0.99996 | " in md
    ft = {**res.summary["C1"]["fail_times"], "min": 0.01234, "p50": 0.01234, "max": 0.01234}
    assert "| 0.01234 / 0.01234 / 0.01234 |" in ss.summary_md(_with_summary(res, "C1", fail_times=ft), man, 4)
    # a controller that failed nothing: no reasons, none before the start-up end, no times
    none = {**ft, "min": None, "p50": None, "max": None, "before_startup_end": 0}
    md = ss.summary_md(_with_summary(res, "C1", fail_times=none, failures={}, n_failed=0), man, 4)
    assert next(r for r in md.splitlines() if r.startswith("| C1 | ")).endswith(" | 0 / 4 | - | 0 | - |")
    sens = {**res.summary["C1"]["sensitivity"], "rms_e1_late": {"none": [None, None], "small": [0.1, -0.2],
                                                                 "big": [0.05, -0.9], "odd": [0.123456, None]}}
    sec = _section(ss.summary_md(_with_summary(res, "C1", sensitivity=sens), man, 4), "C1")
    rows = [r for r in sec if r.startswith("| ") and r.split(" | ")[0][2:] in sens["rms_e1_late"]]
    # largest |rho| first, a parameter with no rho (constant) last; rho to 3 digits
    assert rows == ["| big | 0.05, -0.9 |", "| small | 0.1, -0.2 |", "| odd | 0.123, - |", "| none | -, - |"]


def test_summary_md_gives_each_later_controller_its_own_paired_rows(tmp_path):
    """Three controllers: C3 (2x C1's metrics, C1's failures) has its own rows in the paired
    table (ratio 2), not C2's."""
    res, man = synthetic_result(tmp_path)
    ctr = ("C1", "C2", "C3")
    metrics = {**res.metrics, "C3": {k: 2.0 * v for k, v in res.metrics["C1"].items()}}
    finite = {**res.finite, "C3": res.finite["C1"]}
    reason = {**res.fail_reason, "C3": res.fail_reason["C1"]}
    ftime = {**res.fail_time, "C3": res.fail_time["C1"]}
    summ = ss.summaries(ctr, res.params, metrics, finite, reason, res.capacity_ratio, ftime)
    r3 = dataclasses.replace(res, controllers=ctr, metrics=metrics, finite=finite, fail_reason=reason,
                             fail_time=ftime, summary=summ)
    lines = ss.summary_md(r3, man, 4).splitlines()
    assert summ["C3"]["paired"]["rms_e1"]["ratio"] == pytest.approx([2.0, 2.0])
    for m in ss.JOINT_METRICS:
        assert f"| C3 | {m} | {ss.paired_cells(summ['C3']['paired'][m])} |" in lines, m
        assert summ["C3"]["paired"][m] != summ["C2"]["paired"][m]


def test_summary_md_opens_with_the_sweeps_own_settings(tmp_path):
    """The opening line names n, the distribution, the seed, the horizon, dt, the dtype and
    whether the noise ran, each from the sweep (here none at its default); the closing line the
    manifest's digests, numerics and the block size."""
    res, man = synthetic_result(tmp_path)
    for sim, words in (({}, "0.02 s at dt = 0.0001 s, float64, noise on."),
                       ({"noise": False, "dt": 5e-5, "duration": 0.03, "dtype": "float32"},
                        "0.03 s at dt = 5e-05 s, float32, noise off.")):
        md = ss.summary_md(dataclasses.replace(res, config=res.config.with_sim(**sim)), man, 4)
        assert md.splitlines()[2].startswith(f"4 realizations of distribution `tiny`, seed 11, {words} "), sim
    # and closes with the definition's digests, each its own
    man = {**man, "config_sha256": "c" * 12 + "0" * 52, "distribution_sha256": "d" * 12 + "1" * 52, "numerics": "gpu"}
    assert ss.summary_md(res, man, 6).rstrip("\n").splitlines()[-1] == (
        "Definition digest: config cccccccccccc, distribution dddddddddddd, numerics gpu, block 6.")


def test_sweep_json_records_the_traces_decimation_only_with_traces_and_the_versions(tmp_path):
    """sweep.json's trace_every is the decimation of the traces written, null when none were
    (a --trace-every of a --no-traces run made nothing); its versions are io.versions()'."""
    res, man = synthetic_result(tmp_path)
    ss.write_files(res, man, 4, trace_every=5)
    info = json.loads((tmp_path / "sweep.json").read_text())
    assert info["trace_every"] is None and info["versions"] == io.versions()
    assert info["distribution"] == "tiny"
    # pins listed by realization index, whatever order they were given in
    pinned = dataclasses.replace(res, pins={3: {"beta": np.asarray(2e9)}, 1: {"beta": np.asarray(1e14)}})
    ss.write_files(pinned, man, 4)
    assert list(json.loads((tmp_path / "sweep.json").read_text())["pins"]) == ["1", "3"]
    traced = dataclasses.replace(res, traces={"C1_e1": np.zeros((1, 2, 2))})
    ss.write_files(traced, man, 4, trace_every=5)
    info = json.loads((tmp_path / "sweep.json").read_text())
    assert info["trace_every"] == 5 and info["command"].endswith("--trace-every 5 --out NEW_DIR")


def test_the_means_interval_stops_at_the_values_a_metric_can_take():
    """A heavy tail (one realization 100x the others) puts mean - 1.96 SE below 0: an RMS's,
    a largest magnitude's and a saturated share's interval stops at 0, a share's at 1 above;
    the other end and the pressures' (unbounded here) are mean -+ 1.96 SE."""
    k = 20
    x = np.full(k, 1e-4)
    x[0] = 1e-2
    share = np.full(k, 0.99)
    share[0] = 0.05  # a light tail down: mean + 1.96 SE above 1
    m = {name: np.stack([x, 2 * x], 1) for name in ss.JOINT_METRICS}
    m["sat_fraction"] = np.stack([x, share], 1)
    m["p_min"] = m["p_max"] = x - 5e-4
    s = ss.summarize(m, np.ones(k, bool))
    half = 1.959963984540054 * np.std(x, ddof=1) / np.sqrt(k)
    assert np.mean(x) - half < 0
    for name in ("rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "max_abs_tau"):
        assert s[name]["mean_ci"]["lo"] == [0.0, 0.0], name
        np.testing.assert_allclose(s[name]["mean_ci"]["hi"], [np.mean(x) + half, 2 * (np.mean(x) + half)],
                                   rtol=1e-14)
    half_share = 1.959963984540054 * np.std(share, ddof=1) / np.sqrt(k)
    assert np.mean(share) + half_share > 1
    ci = s["sat_fraction"]["mean_ci"]
    assert ci["lo"][0] == 0.0 and ci["hi"][1] == 1.0
    assert ci["lo"][1] == pytest.approx(np.mean(share) - half_share, rel=1e-14)
    for name in ("p_min", "p_max"):
        assert s[name]["mean_ci"]["lo"] == pytest.approx(np.mean(x) - 5e-4 - half, rel=1e-14)
    assert set(ss.RANGES) == set(ss.JOINT_METRICS)


def test_one_healthy_realization_has_statistics_and_no_intervals_quietly():
    """k = 1: the mean, percentiles and worst are its values; the mean's interval (no standard
    error from one value) and the percentiles' are open, with no RuntimeWarning."""
    m = {k: np.array([[1.0, 2.0], [3.0, 4.0]]) if k in ss.JOINT_METRICS else np.array([5.0, 6.0]) for k in ss.METRICS}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = ss.summarize(m, np.array([False, True]))
    assert s["rms_e1"]["mean"] == [3.0, 4.0] and s["rms_e1"]["std"] == [0.0, 0.0] and s["p_min"]["worst_index"] == 1
    assert s["rms_e1"]["mean_ci"] == {"lo": [None, None], "hi": [None, None]}
    assert s["p_max"]["mean_ci"] == s["p_max"]["p50_ci"] == {"lo": None, "hi": None}
