"""tuning.compare: two held-out sweeps of the same realizations, on scripted metrics against numpy."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tuning import compare as cp


def _sweep(rng, n=40):
    ratio = rng.uniform(0.3, 1.2, (n, 2))
    z = {"capacity_ratio": ratio}
    for g in ("table", "tuned"):
        z[f"{g}_rms_e1_late"] = rng.lognormal(-8, 1, (n, 2))
        z[f"{g}_failed"] = np.zeros(n, bool)
        z[f"{g}_lost"] = np.zeros(n, bool)
        z[f"{g}_fail_reason"] = np.zeros(n, np.int64)
    return z


def test_flags_and_deviations_within_and_beyond_capacity(tmp_path, capsys):
    rng = np.random.default_rng(2)
    a = _sweep(rng)
    b = {k: np.array(v, copy=True) for k, v in a.items()}
    n = a["capacity_ratio"].shape[0]
    b["tuned_rms_e1_late"] = a["tuned_rms_e1_late"] * (1 + rng.uniform(-0.01, 0.01, (n, 2)))
    b["tuned_failed"][5] = True  # one realization fails in the other run only
    b["tuned_fail_reason"][5] = 1
    b["table_lost"][[1, 2]] = True
    out = cp.compare_heldout(a, b)
    assert out["tuned"]["failed_changed"] == 1 and out["tuned"]["fail_reason_changed"] == 1
    assert out["table"]["lost_changed"] == 2 and out["table"]["failed_changed"] == 0
    beyond = np.any(a["capacity_ratio"] > 1.0, axis=1)
    ok = np.ones(n, bool)
    ok[5] = False
    for name, sel in (("within", ok & ~beyond), ("beyond", ok & beyond)):
        dev = np.abs(b["tuned_rms_e1_late"][sel] / a["tuned_rms_e1_late"][sel] - 1)
        r = out["tuned"][name]
        assert r["n"] == sel.sum() > 0
        np.testing.assert_allclose(r["median"], np.median(dev, 0), rtol=1e-12)
        np.testing.assert_allclose(r["p95"], np.percentile(dev, 95, 0), rtol=1e-12)
        np.testing.assert_array_equal(r["worst"], dev.max(0))
        np.testing.assert_allclose(r["mean_change"], b["tuned_rms_e1_late"][sel].mean(0)
                                   / a["tuned_rms_e1_late"][sel].mean(0) - 1, rtol=1e-12)
    assert out["table"]["within"]["worst"] == [0.0, 0.0]  # unchanged metrics
    # the command line: a table from the files, exit status 2 and the reason for others
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "b.npz", **b)
    assert cp.main([str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]) == 0
    table = capsys.readouterr().out
    assert "| tuned | within |" in table and "| 1, 0, 1 |" in table
    other = dict(b, capacity_ratio=a["capacity_ratio"] * 1.01)
    with pytest.raises(ValueError, match="not the same realizations"):
        cp.compare_heldout(a, other)
    np.savez(tmp_path / "c.npz", **other)
    assert cp.main([str(tmp_path / "a.npz"), str(tmp_path / "c.npz")]) == 2
    # one line: the command and the reason (no exception's repr)
    assert capsys.readouterr().err == ("python -m tuning.compare: the sweeps' capacity ratios differ: "
                                       "not the same realizations\n")
    with pytest.raises(ValueError, match="different gain sets"):
        cp.compare_heldout(a, {k: v for k, v in b.items() if not k.startswith("tuned_")})


def test_a_realization_of_unknown_capacity_counts_beyond_it():
    """A NaN capacity ratio (its reference's requirement not a number) is not known to be
    within capacity: beyond, as in the sweep and the held-out table (capacity.beyond_capacity);
    two sweeps holding it are still the same realizations."""
    a = _sweep(np.random.default_rng(3))
    a["capacity_ratio"][:] = 0.5
    a["capacity_ratio"][[4, 7], 1] = [np.nan, 1.1]
    out = cp.compare_heldout(a, {k: np.array(v, copy=True) for k, v in a.items()})
    assert (out["tuned"]["within"]["n"], out["tuned"]["beyond"]["n"]) == (38, 2)


def _two_sweeps(n=4):
    a = {"capacity_ratio": np.array([[0.5, 0.5], [0.5, 0.5], [1.5, 0.5], [0.5, 0.5]])[:n]}
    a["g_rms_e1_late"] = np.ones((n, 2))
    for f, dt in (("failed", bool), ("lost", bool), ("fail_reason", np.int64)):
        a[f"g_{f}"] = np.zeros(n, dt)
    b = {k: np.array(v, copy=True) for k, v in a.items()}
    b["g_rms_e1_late"] = np.full((n, 2), 1.02)  # 2 % off everywhere
    b["g_lost"][0] = True
    return a, b


def test_the_comparison_table_shows_percent_and_each_strata_count(tmp_path, capsys):
    a, b = _two_sweeps()
    lines = cp.format_comparison(cp.compare_heldout(a, b)).splitlines()
    assert lines[2] == "| g | within | 3 | 0, 1, 0 | 2, 2 | 2, 2 | 2, 2 | 2, 2 |"
    assert lines[3] == "| g | beyond | 1 | 0, 1, 0 | 2, 2 | 2, 2 | 2, 2 | 2, 2 |"


def test_an_empty_stratum_is_nan_per_joint_and_json_prints_the_comparison(tmp_path, capsys):
    a, b = _two_sweeps()
    a["capacity_ratio"][:] = 0.5
    b["capacity_ratio"][:] = 0.5
    out = cp.compare_heldout(a, b)
    assert out["g"]["beyond"]["n"] == 0 and len(out["g"]["beyond"]["median"]) == 2  # joints, not realizations
    assert np.all(np.isnan(out["g"]["beyond"]["worst"]))
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "b.npz", **b)
    assert cp.main([str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--json"]) == 0
    back = json.loads(capsys.readouterr().out)
    assert back["g"]["within"] == out["g"]["within"] and back["g"]["lost_changed"] == 1
    # a file that is no heldout.npz (no capacity_ratio): exit 2 and one line, no traceback
    np.savez(tmp_path / "c.npz", **{k: v for k, v in b.items() if k != "capacity_ratio"})
    assert cp.main([str(tmp_path / "a.npz"), str(tmp_path / "c.npz")]) == 2
    assert "capacity_ratio" in capsys.readouterr().err


def test_deviations_of_two_float32_sweeps_are_computed_in_float64():
    """Two float32 sweeps one ulp apart: the deviation is that of the stored values, not
    float32's rounding of b / a (which would say 1.2e-7 for 8.0e-8)."""
    a, b = _two_sweeps()
    a["g_rms_e1_late"] = np.full((4, 2), 3.0, np.float32)
    b["g_rms_e1_late"] = np.nextafter(a["g_rms_e1_late"], np.float32(np.inf))
    want = float(np.float64(b["g_rms_e1_late"][0, 0]) / 3.0 - 1.0)
    out = cp.compare_heldout(a, b)["g"]["within"]
    np.testing.assert_allclose(out["worst"], [want, want], rtol=1e-12)
    np.testing.assert_allclose(out["mean_change"], [want, want], rtol=1e-12)


def test_the_table_gives_three_significant_digits_of_percent():
    a, b = _two_sweeps()
    b["g_rms_e1_late"] = np.full((4, 2), 1.01234)
    lines = cp.format_comparison(cp.compare_heldout(a, b)).splitlines()
    assert lines[2] == "| g | within | 3 | 0, 1, 0 | 1.23, 1.23 | 1.23, 1.23 | 1.23, 1.23 | 1.23, 1.23 |"


def test_a_realization_either_run_failed_is_left_out_of_the_deviations():
    """Failed in the reference only, or in the other only: out of both strata alike."""
    a, b = _two_sweeps()
    a["g_failed"][1] = True  # the reference run's failure
    b["g_failed"][3] = True  # the other run's
    b["g_rms_e1_late"][1] = 5.0  # a failed realization's metric: never in the numbers
    out = cp.compare_heldout(a, b)["g"]
    assert (out["within"]["n"], out["beyond"]["n"], out["failed_changed"]) == (1, 1, 2)
    np.testing.assert_allclose(out["within"]["worst"], [0.02, 0.02], rtol=1e-12)


def test_sweeps_of_as_many_but_other_gain_sets_are_refused():
    a, b = _two_sweeps()
    b = {k.replace("g_", "h_"): v for k, v in b.items()}
    with pytest.raises(ValueError, match=r"different gain sets: \['g'\] against \['h'\]"):
        cp.compare_heldout(a, b)


def test_gain_sets_stored_in_another_order_are_the_same_sets():
    """The gain sets are compared as sets: a file that stores them in another order (npz
    keeps its writer's order) is the same sweep, and the result is in name order either way."""
    a, b = _two_sweeps()
    for z in (a, b):
        z.update({k.replace("g_", "f_"): np.array(v, copy=True) for k, v in z.items() if k.startswith("g_")})
    b_rev = dict(reversed(list(b.items())))
    order = [[k for k in z if k.endswith("_rms_e1_late")] for z in (a, b_rev)]
    assert order == [["g_rms_e1_late", "f_rms_e1_late"], ["f_rms_e1_late", "g_rms_e1_late"]]
    out = cp.compare_heldout(a, b_rev)
    assert list(out) == ["f", "g"] and out == cp.compare_heldout(a, b)


def test_an_empty_stratum_of_a_one_link_sweep_has_one_nan_per_statistic():
    """A one-link arm's heldout.npz holds (n, 1) metrics: an empty stratum's NaNs are one per
    statistic, as the stratum with realizations has one value (not the two of a two-link arm)."""
    a, b = _two_sweeps()
    for z in (a, b):
        z["capacity_ratio"] = np.full((4, 1), 0.5)
        z["g_rms_e1_late"] = z["g_rms_e1_late"][:, :1]
    out = cp.compare_heldout(a, b)["g"]
    for k in ("median", "p95", "worst", "mean_change"):
        assert len(out["within"][k]) == 1 and len(out["beyond"][k]) == 1 and np.isnan(out["beyond"][k][0]), k
    np.testing.assert_allclose(out["within"]["worst"], [0.02], rtol=1e-12)
