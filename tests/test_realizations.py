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
