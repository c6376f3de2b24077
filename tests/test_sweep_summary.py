"""Sweep statistics and tables: numpy's numbers over the healthy realizations, strict JSON."""
import json

import numpy as np

from hydrojax import sweep_summary as ss


def _metrics(rng, n):
    return {m: rng.lognormal(-6, 1, (n, 2)) if m in ss.JOINT_METRICS else rng.uniform(1e5, 2e7, n)
            for m in ss.METRICS}


def test_summarize_handles_all_failed_and_reasons():
    metrics = {m: np.full((3, 2) if m in ss.JOINT_METRICS else (3,), np.nan) for m in ss.METRICS}
    s = ss.summarize(metrics, np.zeros(3, bool), np.array(["runaway joint rate"] * 3))
    assert s["failure_rate"] == 1.0 and s["failures"] == {"runaway joint rate": 3}
    assert s["rms_e1_late"]["mean"] == [None, None] and s["p_min"]["worst"] is None
    json.dumps(s, allow_nan=False)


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
    assert s["n"] == n and s["n_failed"] == int((~finite).sum()) and s["failure_rate"] == np.mean(~finite)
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


def test_csv_columns_number_joints_and_write_nan_and_bools():
    txt = ss.csv_text(ss.csv_columns({"a": np.array([1.5, np.nan]), "b": np.array([[1.0, 2.0], [3.0, 4.0]]),
                                      "ok": np.array([True, False])}))
    assert txt.splitlines() == ["a,b_1,b_2,ok", "1.5,1.0,2.0,true", "nan,3.0,4.0,false"]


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
