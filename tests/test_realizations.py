"""Training / validation realizations (tuning.realizations): drawn by (seed, index)
only, and the within-capacity screening.
"""
from __future__ import annotations

from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import capacity
from hydrojax import distributions as dd
from tuning import realizations as tr
from tuning.realizations import LOCAL_ROBUSTNESS, capacity_strata, draw, noise_enabled, resolve, within_capacity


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
    # a realization exactly at the ratio passes ("no more than max_ratio")
    at = float(np.sort(r[:16])[8])  # 9 of the first 16 pass, one of them exactly at the ratio
    got = within_capacity("robustness", cfg, 3, 9, at, 1.0, 6.0, chunk=16)
    np.testing.assert_array_equal(got, np.flatnonzero(r[:16] <= at))
    assert np.flatnonzero(r == at)[0] in got


def test_capacity_strata_takes_each_stratum_in_order_weighted_by_its_share():
    """A sample stratified on force capacity: the first realizations of each stratum in
    order, each stratum weighted by its share of the screened candidates, a pure function
    of its arguments (the screening chunk changes nothing)."""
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
    cfg = hj.load_config(overrides={"sim": {"dtype": "float32"}, "plant": {"beta": 3e38}})
    with pytest.raises(hj.ConfigError, match=r"\[plant.beta\] scale can draw .* beyond the largest float32"):
        resolve("robustness", cfg)
    assert resolve("robustness", hj.default_config())[0] == "hydrojax.distributions"
    assert resolve("nominal", cfg)[0] == "tuning fallback"  # a name it does not ship still falls back


def test_the_local_fallback_draws_each_law_from_its_own_uniform_by_seed_and_index():
    """The fallback (a tuple of laws, or the 'nominal' name): "scale" multiplies by U(a, b),
    "uniform" replaces by U(a, b), "offset" adds U(a, b), each entry from its own uniform;
    realization i depends only on (seed, i), its noise key too."""
    cfg = hj.default_config()
    p, k = draw(LOCAL_ROBUSTNESS, cfg, 5, range(16))
    beta = np.asarray(p.plant.beta) / cfg.plant["beta"]
    ctl = np.asarray(p.plant.Ctl) / cfg.plant["Ctl"]
    jl = np.asarray(p.plant.JL)
    dq0 = np.asarray(p.scenario.q0) - cfg.scenario["q0"]
    phase = np.asarray(p.scenario.fd_phase)
    assert 0.7 <= beta.min() < 0.8 and 1.2 < beta.max() <= 1.3  # x U(0.7, 1.3), spread over it
    assert 5.0 <= jl.min() < 8.0 and 22.0 < jl.max() <= 25.0  # ~ U(5, 25), not around the nominal
    assert np.abs(dq0).max() <= 0.05 and np.abs(dq0).max() > 0.03  # + U(-0.05, 0.05)
    assert 0.0 <= phase.min() and phase.max() <= 2 * np.pi
    # beta and Ctl from different uniforms (their unit positions in their ranges differ)
    assert np.abs((beta.reshape(16, -1) - 0.7) / 0.6 - (ctl.reshape(16, -1) - 0.5) / 1.5).max() > 0.1
    # Bv and Fc share a law (x U(0.5, 2)) and a shape, but not their draws
    assert np.abs(np.asarray(p.plant.Bv) / cfg.plant["Bv"] - np.asarray(p.plant.Fc) / cfg.plant["Fc"]).max() > 0.1
    q, kq = draw(LOCAL_ROBUSTNESS, cfg, 5, [3, 1])
    np.testing.assert_array_equal(np.asarray(q.plant.beta), np.asarray(p.plant.beta)[[3, 1]])
    np.testing.assert_array_equal(np.asarray(q.scenario.q0), np.asarray(p.scenario.q0)[[3, 1]])
    np.testing.assert_array_equal(np.asarray(kq), np.asarray(k)[[3, 1]])
    assert len({tuple(np.asarray(x).tolist()) for x in k}) == 16  # a noise key per realization
    # the noise of step k is drawn from fold_in(noise key, k) (hydrojax.scenario): no step's key is
    # one a perturbation drew from (beta, the first law, would be a function of step 0's noise)
    for kk in range(len(LOCAL_ROBUSTNESS)):
        u = np.asarray(jax.vmap(lambda key: jax.random.uniform(jax.random.fold_in(key, kk), (), jnp.float64))(k))
        assert np.abs(0.7 + 0.6 * u - beta).max() > 1e-3, kk
    # nor is the noise key itself one (it is folded from the realization's key apart from every law's)
    u = np.asarray(jax.vmap(lambda key: jax.random.uniform(key, (), jnp.float64))(k))
    assert np.abs(0.7 + 0.6 * u - beta).max() > 1e-3
    n, kn = draw("nominal", cfg, 5, [3, 1])  # no perturbation, the same noise keys
    np.testing.assert_array_equal(np.asarray(n.plant.beta), np.full(2, cfg.plant["beta"]))
    np.testing.assert_array_equal(np.asarray(kn), np.asarray(kq))


def test_draws_are_the_distributions_values_and_noise_keys_for_the_controller_asked_for():
    """A realization's values and noise key are the ones hydrojax.distributions (and so
    ``hydrojax sweep``) gives it, around the asked-for controller's gains; the fallback's noise
    is the config's [sim] noise; no realization asked for is refused."""
    cfg = hj.default_config()
    _, keys = draw("robustness", cfg, 5, [0, 1, 2, 3])
    want = dd.noise_keys(dd.load_distribution("robustness", config=cfg), 5, np.arange(4))
    np.testing.assert_array_equal(np.asarray(keys), want)
    # the plant and scenario values are distributions.draw's, for the controller asked for
    p, _ = draw("robustness", cfg, 5, [0, 1, 2, 3], "C3")
    vals = dd.draw(dd.load_distribution("robustness", config=cfg), cfg, 5, np.arange(4))
    for sec, f in (("plant", "beta"), ("plant", "JL"), ("scenario", "q0"), ("scenario", "fd_amp")):
        np.testing.assert_array_equal(np.asarray(getattr(getattr(p, sec), f)), vals[f], err_msg=f)
    want_p = cfg.params("C3")
    for part in ("gains", "variant"):
        for f, v in vars(getattr(want_p, part)).items():
            np.testing.assert_array_equal(np.asarray(getattr(getattr(p, part), f))[1], np.asarray(v), err_msg=f)
    assert noise_enabled("nominal", cfg.with_sim(noise=False)) is False
    assert noise_enabled("nominal", cfg.with_sim(noise=True)) is True


def test_realizations_are_drawn_in_the_configs_dtype():
    cfg32 = hj.default_config().with_sim(dtype="float32")
    p, _ = draw("robustness", cfg32, 5, [0, 1])
    for f in ("beta", "JL", "Ctl", "Bv"):
        assert getattr(p.plant, f).dtype == np.float32, f
    for f in ("fd_amp", "q0"):
        assert getattr(p.scenario, f).dtype == np.float32, f


def test_capacity_strata_leaves_nan_ratios_out_and_refuses_an_empty_stratum(monkeypatch):
    """A realization whose ratio is NaN is in neither stratum, and the shares are over the
    classified ones (the weights still sum to 1); a stratum of 0 realizations is refused.
    The screen is replaced by fixed ratios, so nothing is drawn or compiled."""
    ratios = np.array([0.5, np.nan, 2.0, 0.9, np.nan, 1.0, 3.0, 0.2])

    def screen(dist, base_cfg, seed, start, chunk, t_from, t_to, controller):
        idx = np.arange(start, start + chunk)
        return idx, ratios[idx % ratios.size]

    monkeypatch.setattr(tr, "_screen", screen)
    idx, w, share = tr.capacity_strata("robustness", None, 0, 2, 1, 0.0, 1.0, chunk=8, min_screened=8)
    np.testing.assert_array_equal(idx, [0, 3, 2])  # within: 0, 3 (1.0 is within); beyond: 2 (not NaN 1)
    assert idx.dtype == np.int64
    assert share == 2 / 6  # 2 beyond of the 6 classified (2 NaN left out)
    np.testing.assert_allclose(w, [(4 / 6) / 2] * 2 + [2 / 6], rtol=1e-15)
    assert np.sum(w) == pytest.approx(1.0, rel=1e-15)
    for n_within, n_beyond in ((0, 2), (2, 0)):
        with pytest.raises(ValueError, match="each stratum needs a realization"):
            tr.capacity_strata("robustness", None, 0, n_within, n_beyond, 0.0, 1.0)


def test_draw_takes_every_index_its_message_allows_and_refuses_negative_nested_or_2_31():
    """[0, 2^31), as the refusal says: the last realization numbers draw in the package's law
    and the local fallback alike (each its own draw), and 2^31 is refused."""
    cfg = hj.default_config()
    top = [2 ** 31 - 10, 2 ** 31 - 1]
    for dist in ("robustness", LOCAL_ROBUSTNESS):
        p, k = draw(dist, cfg, 5, top)
        assert np.all(np.isfinite(np.asarray(p.plant.beta))) and np.any(np.asarray(k)[0] != np.asarray(k)[1])
        assert float(p.plant.beta[0]) != float(p.plant.beta[1])
    for bad in ([], [-1], [3, -2], [[0, 1]], [2 ** 31]):
        with pytest.raises(ValueError, match="non-empty 1-d list"):
            draw("robustness", cfg, 5, bad)
        with pytest.raises(ValueError, match="non-empty 1-d list"):
            draw("nominal", cfg, 5, bad)


def test_a_distributions_own_noise_setting_overrides_the_configs():
    """A distribution whose [noise] says enabled = false has no sensor noise even where the
    config's [sim] noise is on (and the other way round); without [noise] the config decides."""
    law = {"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}}
    on, off = hj.default_config().with_sim(noise=True), hj.default_config().with_sim(noise=False)
    assert resolve(dict(law, noise={"enabled": False}), on)[0] == "hydrojax.distributions"
    assert noise_enabled(dict(law, noise={"enabled": False}), on) is False
    assert noise_enabled(dict(law, noise={"enabled": True}), off) is True
    assert noise_enabled(law, on) is True and noise_enabled(law, off) is False


def _scripted_screen(monkeypatch, ratio_of):
    """within_capacity with draw and capacity.window_ratios replaced: realization i's per-joint
    ratios are ``ratio_of(i, arm)``; returns the list of arms the screen asked for."""

    arms = []

    def fake_draw(dist, base_cfg, seed, indices, controller="C1"):
        return NS(plant=np.asarray(indices), scenario=None), None

    def ratios(plant, scenario, arm, t_from, t_to):
        arms.append(arm)
        return np.array([ratio_of(int(i), arm) for i in plant])

    monkeypatch.setattr(tr, "draw", fake_draw)
    monkeypatch.setattr(capacity, "window_ratios", ratios)
    return arms


def test_within_capacity_judges_every_joint_on_the_configs_arm(monkeypatch):
    """A realization passes only if no joint's ratio exceeds the limit (joint 2 alone beyond
    fails it), and the screen asks hydrojax.capacity about the config's own arm."""
    arms = _scripted_screen(monkeypatch, lambda i, arm: [0.5] if arm == "one_link" else
                            [0.5, 2.0 if i % 3 == 1 else 0.5])
    got = within_capacity("robustness", hj.default_config(), 0, 4, 1.0, 0.0, 1.0, chunk=4)
    np.testing.assert_array_equal(got, [0, 2, 3, 5])  # 1 and 4: joint 2 beyond
    assert set(arms) == {"two_link"}
    arms.clear()
    one = hj.default_config().with_values({"sim": {"arm": "one_link"}})
    np.testing.assert_array_equal(within_capacity("robustness", one, 0, 4, 1.0, 0.0, 1.0, chunk=4), [0, 1, 2, 3])
    assert set(arms) == {"one_link"}


def test_within_capacity_screens_20_per_needed_realization_plus_a_chunk_before_giving_up(monkeypatch):
    """count = 1, chunk = 16: the candidates screened go up to 20 x 1 + 16 = 36 (chunks at 0, 16,
    32), so the one passing realization 40 is found; none passing: refused after 48."""
    _scripted_screen(monkeypatch, lambda i, arm: [0.5 if i == 40 else 3.0, 0.5])
    np.testing.assert_array_equal(within_capacity("robustness", hj.default_config(), 0, 1, 1.0, 0.0, 1.0,
                                                  chunk=16), [40])
    with pytest.raises(hj.ConfigError, match=r"only 0 of the first 48 realizations stay within it"):
        within_capacity("robustness", hj.default_config(), 0, 1, 0.1, 0.0, 1.0, chunk=16)


def test_the_local_fallback_draws_per_joint_and_per_seed():
    """The fallback draws a per-joint key's joints from their own uniforms (q0's offsets and
    the disturbance phases differ between the joints) and another seed gives other realizations."""
    cfg = hj.default_config()
    p5, k5 = draw(LOCAL_ROBUSTNESS, cfg, 5, range(16))
    p6, k6 = draw(LOCAL_ROBUSTNESS, cfg, 6, range(16))
    dq0 = np.asarray(p5.scenario.q0) - cfg.scenario["q0"]
    phase = np.asarray(p5.scenario.fd_phase)
    assert dq0.shape == phase.shape == (16, 2)
    assert np.abs(dq0[:, 0] - dq0[:, 1]).min() > 0 and np.abs(dq0[:, 0] - dq0[:, 1]).max() > 0.02
    assert np.abs(phase[:, 0] - phase[:, 1]).min() > 0 and np.abs(phase[:, 0] - phase[:, 1]).max() > 2.0
    assert np.all(np.asarray(p5.plant.beta) != np.asarray(p6.plant.beta))
    assert not np.any(np.all(np.asarray(k5) == np.asarray(k6), axis=1))


def test_within_capacity_leaves_a_nan_ratio_out(monkeypatch):
    """A realization whose capacity ratio is NaN (a reference the capacity model cannot judge)
    does not pass the screen: 'no more than max_ratio' is not 'not more than'."""
    _scripted_screen(monkeypatch, lambda i, arm: [np.nan if i in (1, 4) else 0.5, 0.5])
    np.testing.assert_array_equal(within_capacity("robustness", hj.default_config(), 0, 3, 1.0, 0.0, 1.0,
                                                  chunk=8), [0, 2, 3])


def test_an_offset_law_adds_its_uniform_on_either_side_as_given():
    """"offset" adds U(a, b) (not subtracts: a one-sided offset law stays on its side)."""
    cfg = hj.default_config()
    p, _ = draw((("scenario", "q0", "offset", 0.01, 0.02), ("plant", "JL", "offset", -3.0, -2.0)), cfg, 5, range(16))
    dq0 = np.asarray(p.scenario.q0) - cfg.scenario["q0"]
    djl = np.asarray(p.plant.JL) - cfg.plant["JL"]
    assert 0.01 <= dq0.min() and dq0.max() <= 0.02 and dq0.max() - dq0.min() > 0.005
    assert -3.0 <= djl.min() and djl.max() <= -2.0 and djl.max() - djl.min() > 0.5


def test_within_capacity_keeps_a_ratio_equal_to_the_limit(monkeypatch):
    """'No more than max_ratio': a realization whose largest ratio is exactly the limit passes."""
    _scripted_screen(monkeypatch, lambda i, arm: [0.8 if i % 2 else 0.81, 0.5])
    np.testing.assert_array_equal(within_capacity("robustness", hj.default_config(), 0, 3, 0.8, 0.0, 1.0,
                                                  chunk=8), [1, 3, 5])


def test_capacity_strata_screens_min_screened_candidates_beyond_its_give_up_count(monkeypatch):
    """min_screened above 100 x (n_within + n_beyond) + chunk: every min_screened candidate is
    screened (the share is over all of them), not refused at the smaller count."""
    def screen(dist, base_cfg, seed, start, chunk, t_from, t_to, controller):
        idx = np.arange(start, start + chunk)
        return idx, np.where(idx % 4 == 1, 2.0, 0.5)

    monkeypatch.setattr(tr, "_screen", screen)
    idx, w, share = tr.capacity_strata("robustness", None, 0, 1, 1, 0.0, 1.0, chunk=8, min_screened=400)
    np.testing.assert_array_equal(idx, [0, 1])
    assert share == 100 / 400
    np.testing.assert_allclose(w, [0.75, 0.25], rtol=1e-15)
