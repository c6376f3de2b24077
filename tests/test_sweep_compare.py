"""Two sweeps of the same realizations compared pairwise (hydrojax.sweep_compare)."""
import dataclasses
import json

import numpy as np
import pytest

from hydrojax import sweep_compare as sc
from hydrojax import sweep_summary as ss
from hydrojax.sweep_store import SweepError
from test_sweep_summary import synthetic_result

MANIFEST = {"config_sha256": "a" * 64, "distribution_sha256": "b" * 64, "numerics": "cpu-no-fma", "seed": 11}


def _variant(res, out, scale=0.5, fail=None):
    """The same realizations with C1's per-joint metrics scaled by ``scale`` and C1 also
    failing realization ``fail``: what other gains would leave."""
    finite = dict(res.finite)
    metrics = {c: dict(m) for c, m in res.metrics.items()}
    if fail is not None:
        finite["C1"] = finite["C1"].copy()
        finite["C1"][fail] = False
    metrics["C1"] = {k: (scale * v if k in ss.JOINT_METRICS else v) for k, v in metrics["C1"].items()}
    metrics["C1"] = {k: np.where(finite["C1"].reshape((-1,) + (1,) * (v.ndim - 1)), v, np.nan)
                     for k, v in metrics["C1"].items()}
    summary = ss.summaries(res.controllers, res.params, metrics, finite, res.fail_reason, res.capacity_ratio)
    return dataclasses.replace(res, metrics=metrics, finite=finite, summary=summary, out=out)


def test_two_sweeps_of_the_same_realizations_are_compared_pairwise(tmp_path):
    """B = A with C1's errors halved and one more failure: from the folders, C1's ratio is
    0.5 with the interval [0.5, 0.5] on the realizations neither failed (2 of 4), C1 below
    on all of them; C2, unchanged, 1 with no realization below and all equal."""
    a, _ = synthetic_result(tmp_path / "a")
    ss.write_files(a, MANIFEST, 4)
    b = _variant(a, tmp_path / "b", fail=2)
    ss.write_files(b, MANIFEST, 4)
    cmp = sc.compare_sweeps(tmp_path / "a", tmp_path / "b")
    assert list(cmp) == ["C1", "C2"]
    c1 = cmp["C1"]
    assert c1["n"] == 2 and c1["n_failed"] == [1, 2]  # A's C1 fails realization 1, B's also 2
    for m in ss.JOINT_METRICS:
        np.testing.assert_allclose(c1[m]["ratio"], [0.5, 0.5], rtol=1e-14)
        np.testing.assert_allclose([c1[m]["ratio_ci"]["lo"], c1[m]["ratio_ci"]["hi"]], 0.5, rtol=1e-12)
        assert c1[m]["lower_share"] == [1.0, 1.0]
        assert cmp["C2"][m]["ratio"] == [1.0, 1.0] and cmp["C2"][m]["equal_share"] == [1.0, 1.0]
    assert cmp["C2"]["n"] == 2 and cmp["C2"]["n_failed"] == [2, 2]
    text = sc.format_comparison(cmp, "a", "b")
    assert "| C1 | 2 | 1, 2 | rms_e1_late | 0.5, 0.5 | [0.5, 0.5]; [0.5, 0.5] | 1, 1 |" in text
    json.dumps(cmp, allow_nan=False)


def _other_distribution(res):
    from hydrojax import distributions as dd
    return dd.load_distribution({"distribution": {"name": "tiny"},
                                 "plant": {"beta": {"law": "scale", "lo": 0.8, "hi": 1.1}},
                                 "scenario": {"q0": {"law": "offset", "lo": -0.01, "hi": 0.01}}}, res.config)


@pytest.mark.parametrize("change, needle", [
    (lambda r: dataclasses.replace(r, seed=12), "seed (11 against 12)"),
    (lambda r: dataclasses.replace(r, n=5), "n (4 against 5)"),
    (lambda r: dataclasses.replace(r, config=r.config.with_sim(duration=0.03)), "[sim] duration"),
    (lambda r: dataclasses.replace(r, config=r.config.with_sim(dt=5e-5)), "[sim] dt (0.0001 against 5e-05)"),
    (lambda r: dataclasses.replace(r, params={**r.params, "beta": r.params["beta"] * 1.01}), "values of beta"),
    # another law's bounds with the same drawn values: only the distribution's digest tells
    (lambda r: dataclasses.replace(r, distribution=_other_distribution(r)), "differ in distribution"),
])
def test_sweeps_of_other_realizations_are_refused_naming_what_differs(tmp_path, change, needle):
    a, _ = synthetic_result(tmp_path)
    with pytest.raises(SweepError, match="not the same realizations") as e:
        sc.compare_sweeps(a, change(a))
    assert needle in str(e.value)


def test_every_difference_is_named_at_once(tmp_path):
    a, _ = synthetic_result(tmp_path)
    b = dataclasses.replace(a, seed=12, n=5, config=a.config.with_sim(duration=0.03))
    with pytest.raises(SweepError, match=r"differ in seed \(11 against 12\); n \(4 against 5\); \[sim\] duration "
                                         r"\(0\.02 against 0\.03\): not the same realizations"):
        sc.compare_sweeps(a, b)
    c = dataclasses.replace(a, params={k: v * 1.01 for k, v in a.params.items()})
    with pytest.raises(SweepError, match=r"other values of beta, q0 \("):
        sc.compare_sweeps(a, c)


def test_the_command_prints_the_table_or_json_and_refuses_a_folder_that_is_no_sweep(tmp_path, capsys):
    a, _ = synthetic_result(tmp_path / "a")
    ss.write_files(a, MANIFEST, 4)
    ss.write_files(_variant(a, tmp_path / "b"), MANIFEST, 4)
    assert sc.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"B = {tmp_path / 'b'} against A = {tmp_path / 'a'}") and "| C1 | 3 | 1, 1 | rms_e1 |" in out
    assert sc.main([str(tmp_path / "a"), str(tmp_path / "b"), "--json"]) == 0
    c1 = json.loads(capsys.readouterr().out)["C1"]
    assert c1["n"] == 3 and c1["rms_e1_late"]["lower_share"] == [1.0, 1.0]  # b (the second) against a
    np.testing.assert_allclose(c1["rms_e1_late"]["ratio"], [0.5, 0.5], rtol=1e-14)
    (tmp_path / "empty").mkdir()
    assert sc.main([str(tmp_path / "a"), str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a finished sweep (no sweep.json" in err
    only_c2 = dataclasses.replace(a, controllers=("C2",))
    with pytest.raises(SweepError, match="share no controller"):
        sc.compare_sweeps(dataclasses.replace(a, controllers=("C1",)), only_c2)


# --- each metric's own row, the entry's keys, the refusal's order
def test_each_metric_row_of_the_table_carries_that_metrics_own_comparison(tmp_path):
    """B = A with each per-joint metric of C1 scaled by its own factor: the table's row of a metric
    holds that metric's ratio and interval (not another's); the entry has no "reference" (A is)."""
    a, _ = synthetic_result(tmp_path)
    scales = dict(zip(ss.JOINT_METRICS, (0.5, 0.25, 0.75, 2.0, 4.0)))
    metrics = {c: dict(m) for c, m in a.metrics.items()}
    metrics["C1"] = {k: (scales[k] * v if k in scales else v) for k, v in metrics["C1"].items()}
    b = dataclasses.replace(a, metrics=metrics)
    cmp = sc.compare_sweeps(a, b)
    assert set(cmp["C1"]) == {"n", "n_failed", *ss.JOINT_METRICS}
    lines = sc.format_comparison(cmp, "a", "b").splitlines()
    for m, s in scales.items():
        np.testing.assert_allclose(cmp["C1"][m]["ratio"], [s, s], rtol=1e-14)
        row = [ln for ln in lines if ln.startswith(f"| C1 | 3 | 1, 1 | {m} |")]
        assert row == [f"| C1 | 3 | 1, 1 | {m} | {ss.paired_cells(cmp['C1'][m])} |"]
        cells = row[0].split(" | ")
        assert cells[4] == f"{s:g}, {s:g}" and cells[6] == ("1, 1" if s < 1 else "0, 0")  # ratio, share below


def test_sweeps_sharing_no_controller_are_named_a_first():
    a, _ = synthetic_result(None)
    with pytest.raises(SweepError, match=r"^the sweeps share no controller \(C1 against C2\)$"):
        sc.compare_sweeps(dataclasses.replace(a, controllers=("C1",)), dataclasses.replace(a, controllers=("C2",)))


def test_the_controllers_are_compared_in_the_reference_sweeps_order():
    a, _ = synthetic_result(None)
    assert list(sc.compare_sweeps(a, dataclasses.replace(a, controllers=("C2", "C1")))) == ["C1", "C2"]
    assert list(sc.compare_sweeps(dataclasses.replace(a, controllers=("C2", "C1")), a)) == ["C2", "C1"]
