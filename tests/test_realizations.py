"""Training / validation realizations (tuning.realizations): drawn by (seed, index)
only, and the within-capacity screening.
"""
from __future__ import annotations

import numpy as np
import pytest

import hydrojax as hj
from tuning.realizations import draw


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


def test_capacity_strata_takes_each_stratum_in_order_weighted_by_its_share():
    """A sample stratified on force capacity: the first realizations of each stratum in
    order, each stratum weighted by its share of the screened candidates, a pure function
    of its arguments (the screening chunk changes nothing)."""
    from hydrojax import capacity
    from tuning.realizations import capacity_strata
    cfg = hj.default_config().with_values({"scenario": {"fd_amp": [350.0, 150.0]}})
    window = (0.03, 0.06)
    params, _ = draw("robustness", cfg, 7, range(128))
    r = np.asarray(capacity.window_ratios(params.plant, params.scenario, "two_link", *window)).max(axis=1)
    beyond, within = np.flatnonzero(r > 1), np.flatnonzero(r <= 1)
    assert 2 <= beyond.size <= 64  # both strata are there, the beyond one the rarer
    idx, w, share = capacity_strata("robustness", cfg, 7, 3, 2, *window, chunk=32, min_screened=128)
    np.testing.assert_array_equal(idx, np.concatenate([within[:3], beyond[:2]]))
    assert share == beyond.size / 128
    np.testing.assert_allclose(w, [(1 - share) / 3] * 3 + [share / 2] * 2, rtol=1e-15)
    assert np.sum(w) == pytest.approx(1.0, rel=1e-15)
    again = capacity_strata("robustness", cfg, 7, 3, 2, *window, chunk=64, min_screened=128)
    np.testing.assert_array_equal(again[0], idx)
    assert again[2] == share
    # the nominal disturbance stays within capacity that early: no stratum to fill
    with pytest.raises(hj.ConfigError, match=r"\[validation\] beyond_capacity = 2: of the first 768 realizations "
                                             r"768 stay within force capacity .* and 0 go beyond it"):
        capacity_strata("robustness", hj.default_config(), 7, 3, 2, *window, chunk=256, min_screened=128)


def test_a_packaged_distribution_that_refuses_the_config_is_not_swapped_for_the_fallback():
    """'robustness' is shipped by hydrojax.distributions: when its laws refuse the config (here
    beta x 1.3 beyond float32's largest number), the error reaches the user instead of the
    tuning fallback's own robustness laws being drawn in its place."""
    from tuning.realizations import resolve
    cfg = hj.load_config(overrides={"sim": {"dtype": "float32"}, "plant": {"beta": 3e38}})
    with pytest.raises(hj.ConfigError, match=r"\[plant.beta\] scale can draw .* beyond the largest float32"):
        resolve("robustness", cfg)
    assert resolve("robustness", hj.default_config())[0] == "hydrojax.distributions"
    assert resolve("nominal", cfg)[0] == "tuning fallback"  # a name it does not ship still falls back
