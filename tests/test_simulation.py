"""Batched runs and results (hydrojax.simulation): record counts, chunking,
compare()'s shared noise draw, and a run repeated from its written config.toml."""
import dataclasses
import functools
import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib

import hydrojax as hj
from hydrojax import io, simulation
from hydrojax.scenario import draw_noise

BASE = hj.default_config()
SHORT_CFG = BASE.with_sim(duration=0.02, record_every=10)  # as test_closed_loop: shares its compile
SHORT = SHORT_CFG.sim_config()


def _keys(*seeds):
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


@pytest.fixture(scope="module")
def compared():
    return hj.compare(SHORT_CFG), hj.compare(SHORT_CFG, seed=1)


@pytest.fixture(scope="module")
def chunk_runs():
    """The batch in one call and in four, with the jitted advance calls counted (the number
    of record blocks each advanced): equal results mean nothing if both ran in one call."""
    pb = hj.stack_params([SHORT_CFG.params(c) for c in ("C1", "C2", "C3")])
    keys = _keys(4, 5, 6)
    calls, real = [], simulation._cached

    def spy(name, factory, *args):
        f = real(name, factory, *args)
        if name != "advance":
            return f

        def counted(*a):
            calls.append(args[-1])  # blocks per call
            return f(*a)
        return counted

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(simulation, "_cached", spy)
        whole = hj.run_batch(pb, SHORT, keys)  # one chunk of 20 blocks
        whole_calls = list(calls)
        calls.clear()
        chunked = hj.run_batch(pb, SHORT, keys, chunk_steps=50)  # four chunks of 5 blocks
    return whole, chunked, whole_calls, list(calls)


def test_run_batch_records_length(chunk_runs):
    # N a multiple of R: N / R + 1 records (k = 0, R, ..., N), as "20 s with record_every = 100
    # keeps 2,001 samples"
    whole = chunk_runs[0]
    rec = whole.records
    assert set(rec) == set(hj.RECORD_FIELDS)
    assert rec["t"].shape == (3, 21)
    np.testing.assert_allclose(rec["t"][0], np.arange(21) * 10 * 1e-4, rtol=1e-14)
    for name in hj.RECORD_FIELDS:
        if name != "t":
            assert rec[name].shape == (3, 21, 2), name
        assert isinstance(rec[name], np.ndarray), name  # moved to the host
    # the last record is the final state
    np.testing.assert_array_equal(rec["q"][:, -1], whole.final.plant.q)
    np.testing.assert_array_equal(rec["zhat2"][:, -1], whole.final.ctrl.obs.zhat2)
    assert whole.health.alive.shape == (3,) and bool(np.all(whole.health.alive))


@functools.cache  # the two tests below read the same eager run (~10 s of op-by-op dispatch): run it once
def _eager_records_t(n_steps, record_every):
    cfg = dataclasses.replace(SHORT, n_steps=n_steps, record_every=record_every)
    with jax.disable_jit():  # 5 steps eagerly: no compile
        res = hj.closed_loop.run(SHORT_CFG.params("C1"), cfg, jax.random.PRNGKey(0))
    return np.asarray(res.records["t"]), res


def test_remainder_steps_end_in_the_final_record():
    t, res = _eager_records_t(5, 2)
    assert t[0] == 0.0 and t[1] == pytest.approx(2e-4) and t[-1] == pytest.approx(5e-4)
    np.testing.assert_array_equal(np.asarray(res.records["q"][-1]), np.asarray(res.final.plant.q))


def test_records_every_multiple_of_r_when_n_is_not_a_multiple():
    # k = 0, R, 2R, ... and the final step N (the partial block's first step included)
    t, _ = _eager_records_t(5, 2)
    np.testing.assert_allclose(t, [0.0, 2e-4, 4e-4, 5e-4], rtol=1e-12)


def test_chunking_does_not_change_results(chunk_runs):
    whole, chunked, whole_calls, chunked_calls = chunk_runs
    assert whole_calls == [20] and chunked_calls == [5, 5, 5, 5]  # the chunking happened
    la, lb = jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(chunked)
    assert len(la) == len(lb)
    for a, b in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and the realizations (C1, C2, C3; different seeds) really differ
    assert np.abs(whole.records["tau"][0] - whole.records["tau"][2]).max() > 1.0


def test_metrics_summary_normalizes_the_accumulators(chunk_runs):
    """metrics.json from the scan's accumulators: rms over the N + 1 states x_0..x_N, the
    late window over k >= k_late = (N + 1) // 2, saturation over the N applied inputs; and
    the accumulators cover at least every recorded state and input (records every 10
    steps; that they cover every step is checked against every-step records in
    test_closed_loop.py::test_jit_equals_eager)."""
    whole = chunk_runs[0]
    N = SHORT.n_steps
    assert N == 200 and SHORT.k_late == 100
    acc = {k: np.asarray(v) for k, v in whole.metrics._asdict().items()}
    for i in range(3):
        m = hj.result_metrics(whole, SHORT, i)
        assert set(m) == {"rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "sat_fraction", "max_abs_tau", "finite",
                          "p_min", "p_max", "fail_reason", "fail_time"}
        np.testing.assert_allclose(m["rms_e1"], np.sqrt(acc["sum_e2"][i] / (N + 1)), rtol=1e-15)
        np.testing.assert_allclose(m["rms_e1_late"], np.sqrt(acc["sum_e2_late"][i] / (N + 1 - 100)), rtol=1e-15)
        np.testing.assert_array_equal(m["sat_fraction"], acc["sat_count"][i] / N)
        assert m["max_abs_tau"] == acc["max_tau"][i].tolist() and m["p_min"] == acc["p_min"][i]
        json.dumps(m)
        rec = {k: np.asarray(v)[i] for k, v in whole.records.items()}
        e1 = rec["e1"]  # x_0, x_10, ..., x_200
        assert np.all(acc["sum_e2"][i] >= (e1 ** 2).sum(0))
        assert np.all(acc["sum_e2_late"][i] >= (e1[10:] ** 2).sum(0))
        assert np.all(acc["sum_e2_late"][i] < acc["sum_e2"][i])
        tau, usat = rec["tau"][:-1], rec["usat"][:-1]  # inputs applied at k = 0, 10, ..., 190
        assert np.all(acc["max_tau"][i] >= np.abs(tau).max(0))
        assert np.all(acc["sat_count"][i] >= (usat != tau).sum(0))
        assert acc["p_min"][i] <= min(rec["Pa"].min(), rec["Pb"].min())
        assert acc["p_max"][i] >= max(rec["Pa"].max(), rec["Pb"].max())
        # the start-up saturates the valve on both joints
        assert min(m["sat_fraction"]) > 0.5


def test_compare_gives_every_controller_the_same_noise(compared):
    """The controllers' first state zhat3(0) = zeta3 of the step-0 measured pressures:
    equal for C1, C2, C3 (nominal models are equal), equal to the draw of the config's
    seed, and different for another seed."""
    runs, runs1 = compared
    nom = SHORT_CFG.params("C1").nominal
    z = {c: runs[c].records["zhat3"][0] for c in runs}
    np.testing.assert_array_equal(z["C1"], z["C2"])
    np.testing.assert_array_equal(z["C1"], z["C3"])
    rec = runs["C1"].records
    n = draw_noise(SHORT_CFG.params("C1").scenario, jax.random.PRNGKey(0), jnp.int32(0), 2, jnp.float64)
    expect = np.asarray(nom.Aa * (rec["Pa"][0] + n.Pa) - nom.Ab * (rec["Pb"][0] + n.Pb))
    np.testing.assert_allclose(z["C1"], expect, rtol=0, atol=1e-12)
    assert np.all(runs1["C1"].records["zhat3"][0] != z["C1"])
    # the same plant start, different controllers. At t = 0 C1's first input is C3's: what
    # C3 leaves out (networks, extended states in the laws, esat) all starts at 0 (W = 0,
    # zhate = 0, esat = 0); ten steps later they differ
    tau1, tau3 = runs["C1"].records["tau"], runs["C3"].records["tau"]
    np.testing.assert_array_equal(runs["C1"].records["q"][0], runs["C3"].records["q"][0])
    np.testing.assert_array_equal(tau1[0], tau3[0])
    assert np.all(tau1[1] != tau3[1])
    assert runs["C1"].seed == 0 and runs1["C1"].seed == 1
    assert runs["C2"].controller == "C2" and runs["C2"].config.sim["duration"] == 0.02


def test_compare_results_carry_their_own_runs_metrics(compared):
    """Each controller's metrics are those of its own trajectory: bounded below by its
    every-10th-step records, and different from the other controllers'."""
    runs, _ = compared
    for c, r in runs.items():
        m, rec = r.metrics, r.records
        assert m["finite"] is True and m["fail_reason"] == "ok" and m["fail_time"] is None
        assert rec["q"].shape == (21, 2)
        assert np.all(np.asarray(m["max_abs_tau"]) >= np.abs(rec["tau"][:-1]).max(0))
        assert np.all(np.sqrt(np.asarray(m["rms_e1"]) ** 2 * 201) >= np.sqrt((rec["e1"] ** 2).sum(0)))
        assert m["p_min"] <= min(rec["Pa"].min(), rec["Pb"].min()) <= max(rec["Pa"].max(), rec["Pb"].max()) <= m["p_max"]
        assert 0.0 <= m["p_min"] and m["p_max"] <= 5e6
    assert runs["C1"].metrics["max_abs_tau"] != runs["C3"].metrics["max_abs_tau"]


def test_written_config_keeps_every_section_and_repeats_the_run(tmp_path):
    """config.toml holds the values of every section, not only [sim]: gains, plant,
    nominal model, scenario and a controller's own overrides, each off its default here
    (the static SimConfig unchanged, so the compile is shared), and the run repeats from it
    bit for bit; those values did change the run."""
    cfg = SHORT_CFG.with_values({"gains": {"k1": [90, 450]}, "plant": {"beta": 1.1e9}, "nominal": {"JL": 17.0},
                                 "scenario": {"q0": [1.05, 0.5]}, "C2": {"k3": 400}})
    r = hj.compare(cfg, seed=2)["C2"]
    out = hj.write_result(r, tmp_path / "run")
    back = hj.load_config(out / "config.toml")
    assert back.to_toml() == cfg.with_sim(controller="C2", seed=2).to_toml()
    again = hj.compare(back)["C2"]
    plain = hj.compare(SHORT_CFG.with_values({"scenario": {"q0": [1.05, 0.5]}}), seed=2)["C2"]
    for name in ("q", "tau", "zhat2"):
        np.testing.assert_array_equal(again.records[name], r.records[name], err_msg=name)
        assert np.abs(plain.records[name] - r.records[name]).max() > 0, name


def test_run_repeated_from_written_config_is_bitwise_identical(tmp_path, compared):
    """write_result's config.toml names the controller and seed: loading it and running
    again gives the same trajectory bit for bit (repeated here through compare(), which
    shares the compiled batch; hydrojax simulate --config is covered by test_cli)."""
    runs, runs1 = compared
    r = runs1["C2"]  # seed 1
    out = hj.write_result(r, tmp_path / "run")
    for f in ("trajectory.npz", "metrics.json", "config.toml"):
        assert (out / f).is_file(), f
    with open(out / "config.toml", "rb") as fh:
        toml = tomllib.load(fh)
    assert toml["sim"]["controller"] == "C2" and toml["sim"]["seed"] == 1
    assert toml["hydrojax"]["version"] == hj.__version__
    cfg = hj.load_config(out / "config.toml")
    assert cfg.sim["controller"] == "C2" and cfg.sim["seed"] == 1 and cfg.n_steps == 200
    again = hj.compare(cfg)["C2"]
    assert again.controller == "C2" and again.seed == 1
    traj = io.load_npz(out / "trajectory.npz")
    assert set(traj) == set(hj.RECORD_FIELDS)
    for name in hj.RECORD_FIELDS:
        np.testing.assert_array_equal(again.records[name], r.records[name], err_msg=name)
        np.testing.assert_array_equal(traj[name], r.records[name], err_msg=name)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["controller"] == "C2" and metrics["seed"] == 1
    assert metrics["rms_e1"] == again.metrics["rms_e1"]
    # the written seed matters: seed 0 is a different run
    assert np.abs(runs["C2"].records["tau"] - r.records["tau"]).max() > 0


def test_stack_params_adds_a_leading_axis():
    pb = hj.stack_params([BASE.params("C1"), BASE.params("C2"), BASE.params("C3")])
    assert pb.gains.k1.shape == (3, 2) and pb.gains.G_W2.shape == (3,)
    np.testing.assert_array_equal(np.asarray(pb.gains.k3[:, 0]), [300.0, 350.0, 300.0])
    np.testing.assert_array_equal(np.asarray(pb.variant.use_nn), [1.0, 1.0, 0.0])
    # a float32 run's Params stack to float32 leaves (a float64 batch would run the loop in float64)
    p32 = BASE.with_sim(dtype="float32").params("C1")
    pb32 = hj.stack_params([p32, p32])
    assert {str(x.dtype) for x in jax.tree_util.tree_leaves(pb32)} == {"float32"}
    assert pb32.scenario.q0.shape == (2, 2) and pb32.scenario.cmd_rate.shape == (2,)


SPREAD_SCRIPT = r'''
import sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import hydrojax as hj
assert len(jax.devices()) == 2
cfg = hj.default_config().with_sim(duration=0.02, record_every=10)
pb = hj.stack_params([cfg.params(c) for c in ("C1", "C2", "C3")])
keys = jnp.stack([jax.random.PRNGKey(s) for s in (4, 5, 6)])
res = hj.run_batch(pb, cfg.sim_config(), keys, chunk_steps=50)  # four chunks: the carry stays sharded
np.savez(sys.argv[1], **res.records, **{"m_" + k: v for k, v in res.metrics._asdict().items()},
         alive=res.health.alive)
'''


def test_batch_spread_over_two_host_devices_equals_one_device(tmp_path, chunk_runs):
    """With two host devices run_batch pads the 3 realizations to 4 and shards them
    2 + 2; the padding is dropped and each agrees with the one-device batch to rounding."""
    import os
    import subprocess
    import sys
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = tmp_path / "two.npz"
    subprocess.run([sys.executable, "-c", SPREAD_SCRIPT, str(out)], check=True, env=env, timeout=600)
    two = dict(np.load(out))
    one = chunk_runs[1]
    assert two["alive"].tolist() == [True, True, True]
    for name in hj.RECORD_FIELDS:
        a, b = two[name], one.records[name]
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * max(np.abs(b).max(), 1e-300), err_msg=name)
    for k, v in one.metrics._asdict().items():
        np.testing.assert_allclose(two["m_" + k], v, rtol=1e-9, err_msg=k)


def test_compare_names_its_controllers_or_refuses():
    with pytest.raises(hj.ConfigError, match="^controllers needs at least one of C1, C2, C3"):  # the argument's name
        hj.compare(SHORT_CFG, ())
    with pytest.raises(hj.ConfigError, match="C4"):
        hj.compare(SHORT_CFG, "C1,C4")
    with pytest.raises(hj.ConfigError, match="twice"):  # it would run both and return one
        hj.compare(SHORT_CFG, ("C1", "C1"))
    with pytest.raises(hj.ConfigError, match="empty name"):
        hj.compare(SHORT_CFG, "C1,,C2")


@pytest.mark.parametrize("seed,needle", [(1.5, "whole number"), ("7", "expected a whole number"),
                                         (True, "a whole number"), (-1, "")])
def test_a_seed_argument_is_checked_as_sim_seed_not_coerced(seed, needle):
    """simulate(seed=1.5) ran seed 1 (int() before the check); the TOML path refused it."""
    with pytest.raises(hj.ConfigError, match=r"\[sim\] seed .*" + needle + r".* in \[0, 2\^31\)"):
        hj.simulate(SHORT_CFG, "C1", seed=seed)


def test_lumped_terms_with_the_nominal_constants_are_what_the_observers_estimate():
    """[sim] lumped = "nominal" evaluates MODEL.md sec. 4's lumped2 / lumped3 with the
    controller's [nominal] constants (the model the observers estimate against) instead
    of the true plant's: the same records where [nominal] = [plant], and with a perturbed
    plant the records the estimates F2hat + zhate2 and F3hat + Fdchat + zhate3 track.
    The trajectory itself is not the option's: only its rounding (another compiled
    program) may differ. Started on the command (no saturated start-up), 1 s."""
    cfg = BASE.with_values({"scenario": {"q0": [1.05, 0.5]}}).with_sim(duration=1.0, noise=False, record_every=10)
    pert = cfg.with_values({"plant": {"beta": 1.0e9, "JL": 22.0, "Aa": [1.1e-3, 1.3e-4], "kq": [3.4e-8, 2.0e-8],
                                      "Bv": [50.0, 5.0]}})
    runs = {(name, m): hj.simulate(c.with_values({"sim": {"lumped": m}}), "C1")
            for name, c in (("paper", cfg), ("perturbed", pert)) for m in ("plant", "nominal")}
    t = runs["paper", "plant"].records["t"]
    # the closed loop amplifies a rounding difference ~2.4x per 10 ms here (1e-12 at 26 ms,
    # 4e-7 of q by 1 s): the runs are compared where it has not grown, the records
    # exactly at t = 0 where both see the same state
    early, late = t <= 0.01, t >= 0.5  # late: after the estimates' transient
    for name in ("paper", "perturbed"):
        a, b = runs[name, "plant"].records, runs[name, "nominal"].records
        for k in ("q", "Pa", "tau", "zhat2"):
            np.testing.assert_allclose(b[k][early], a[k][early], rtol=1e-10, atol=1e-10 * np.abs(a[k]).max())
    a, b = runs["paper", "plant"].records, runs["paper", "nominal"].records
    for k in ("lumped2", "lumped3"):
        np.testing.assert_allclose(b[k][0], a[k][0], rtol=1e-12)
        np.testing.assert_allclose(b[k][early], a[k][early], rtol=0, atol=1e-9 * np.abs(a[k][early]).max())
    a, b = runs["perturbed", "plant"].records, runs["perturbed", "nominal"].records
    assert np.all(np.abs(b["lumped2"][0] - a["lumped2"][0]) > 1e-3 * np.abs(a["lumped2"][0]))  # whose constants matters

    def miss(r):
        R = r.records
        e2 = (R["F2hat"] + R["zhate2"] - R["lumped2"])[late]
        e3 = (R["F3hat"] + R["Fdchat"] + R["zhate3"] - R["lumped3"])[late]
        return np.sqrt(np.mean(e2 ** 2, axis=0)), np.sqrt(np.mean(e3 ** 2, axis=0))

    (p2, p3), (n2, n3) = miss(runs["perturbed", "plant"]), miss(runs["perturbed", "nominal"])
    assert np.all(n2 < 0.2 * p2) and np.all(n3 < 0.2 * p3), (p2, n2, p3, n3)  # 0.015-0.04 here
    with pytest.raises(hj.ConfigError, match=r"\[sim\] lumped = 'true'; allowed: plant, nominal"):
        cfg.with_values({"sim": {"lumped": "true"}})


def test_static_settings_built_directly_refuse_an_unknown_choice():
    """SimConfig and ControllerOptions made without a Config (the lower-level API) check
    their string choices too: a misspelt one would otherwise run as another."""
    from hydrojax.controllers import ControllerOptions
    with pytest.raises(ValueError, match=r"lumped = 'nominl'; allowed: plant, nominal"):
        hj.SimConfig(lumped="nominl")
    with pytest.raises(ValueError, match=r"esat_mode = 'clip'; allowed: clamp, paper, linear, off"):
        ControllerOptions(esat_mode="clip")
    assert hj.SimConfig(lumped="nominal").lumped == "nominal" and ControllerOptions("paper").esat_mode == "paper"
    # and their numbers: a negative dt ran time backwards, record_every = 0 failed deep in tracing
    for kw, needle in ((dict(dt=-1e-4), r"SimConfig\.dt = -0\.0001: must be a finite number > 0"),
                       (dict(dt=float("nan")), r"SimConfig\.dt = nan"),
                       (dict(record_every=0), r"SimConfig\.record_every = 0: must be a whole number >= 1"),
                       (dict(n_steps=0), r"SimConfig\.n_steps = 0: must be a whole number >= 1"),
                       (dict(n_steps=2.5), r"SimConfig\.n_steps = 2\.5"),
                       (dict(record_every=True), r"SimConfig\.record_every = True")):
        with pytest.raises(ValueError, match=needle):
            hj.SimConfig(**kw)
    assert hj.SimConfig(dt=np.float32(1e-4), n_steps=np.int64(3)).n_steps == 3  # numpy scalars are numbers


def _gains(p, **kw):
    return dataclasses.replace(p, gains=dataclasses.replace(p.gains, **kw))


@pytest.mark.parametrize("change, leaf, value, need", [
    (lambda p: _gains(p, k1=jnp.array([-80.0, 500.0])), r"gains\.k1", r"\[-80\.0, 500\.0\]", "must be > 0"),
    (lambda p: _gains(p, u_lo=jnp.array([10.0, 10.0]), u_hi=jnp.array([-10.0, -10.0])), r"gains\.u_hi",
     r"\[-10\.0, -10\.0\]", r"must exceed u_lo = \[10\.0, 10\.0\]$"),
    (lambda p: _gains(p, wc2=jnp.array([3200.0, 3e4])), r"gains\.wc2", r"\[3200\.0, 30000\.0\]",
     r"wc2\*dt exceeds 1\.39 \(0\.5 x the RK4 stability limit 2\.785\) at dt = 0\.0001"),
    (lambda p: dataclasses.replace(p, plant=dataclasses.replace(p.plant, beta=jnp.asarray(jnp.inf))),
     r"plant\.beta", "inf", "values must be finite"),
    (lambda p: dataclasses.replace(p, nominal=dataclasses.replace(p.nominal, Pr=p.nominal.Ps)),
     r"nominal\.Ps", r"[0-9.e+]+", r"must exceed Pr = [0-9.e+]+$"),
    (lambda p: dataclasses.replace(p, nominal=dataclasses.replace(p.nominal, Pr=jnp.asarray(3e6))),
     r"nominal\.Pr", r"3000000\.0", r"must be <= Ps/2: MODEL\.md 2\.3 .* \(Ps/2 = 2500000\.0\)$"),
])
def test_hand_made_params_are_held_to_the_configs_ranges_where_concrete(change, leaf, value, need):
    """Params changed by hand (dataclasses.replace) run only with values a Config accepts:
    eager ``run`` and ``run_batch`` refuse them by name (a batch names the realization and
    its own values) before anything is compiled; under ``jit`` a leaf has no value, and runs
    unchecked."""
    p = SHORT_CFG.params("C1")
    bad = change(p)
    with pytest.raises(ValueError, match=rf"^Params\.{leaf} = {value}: {need}"):
        hj.run(bad, SHORT, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=rf"^Params\.{leaf} = {value} in realization 1 of the batch: {need}"):
        hj.run_batch(hj.stack_params([p, bad]), SHORT, _keys(0, 1))
    from hydrojax.config import check_values
    check_values(p, SHORT.dt)  # the paper's own pass
    check_values(hj.stack_params([p, p]), SHORT.dt, batch=2)


class _Checked(Exception):
    """The value check passed (a stand-in raised by the first stage after it)."""


def test_a_nominal_return_pressure_above_half_supply_passes_the_check_with_the_mid_range_floor(monkeypatch):
    """MODEL.md 2.3's floor (referenced at Ps/2) needs the nominal Pr <= Ps/2; a SimConfig whose
    controller references it at (Ps + Pr)/2 (``[sim] ru_floor = "mid_range"``) lets ``run`` and
    ``run_batch`` take such Params: the option reaches their check (stopped right after it, so
    nothing compiles here; tests/test_controllers.py runs the law at such a state)."""
    from hydrojax import closed_loop, simulation
    from hydrojax.config import check_values
    p = SHORT_CFG.params("C1")
    hi = dataclasses.replace(p, nominal=dataclasses.replace(p.nominal, Pr=jnp.asarray(3e6)))
    mid = dataclasses.replace(SHORT, controller=dataclasses.replace(SHORT.controller, ru_floor="mid_range"))
    check_values(hi, SHORT.dt, ru_floor="mid_range")
    with pytest.raises(ValueError, match=r"nominal\.Pr = 3000000\.0: must be <= Ps/2"):
        check_values(hi, SHORT.dt)

    def stop(*a, **k):
        raise _Checked

    monkeypatch.setattr(closed_loop, "init_carry", stop)
    monkeypatch.setattr(simulation, "_spread", stop)
    with pytest.raises(_Checked):
        hj.run(hi, mid, jax.random.PRNGKey(0))
    with pytest.raises(_Checked):
        hj.run_batch(hj.stack_params([p, hi]), mid, _keys(0, 1))
    with pytest.raises(ValueError, match=r"nominal\.Pr = 3000000\.0 in realization 1 of the batch"):
        hj.run_batch(hj.stack_params([p, hi]), SHORT, _keys(0, 1))


@pytest.mark.parametrize("value, needle", [
    ([80.0, 500.0], r"Params\.gains\.k1: a list; expected an array"),
    (jnp.array([80, 500]), r"Params\.gains\.k1: dtype int(32|64); expected a floating dtype"),
    (jnp.array([True, True]), r"Params\.gains\.k1: dtype bool; expected a floating dtype"),
    (jnp.array([80.0, 500.0], jnp.complex64), r"Params\.gains\.k1: dtype complex64; expected a floating dtype"),
])
def test_a_leaf_that_is_not_a_float_array_is_named(value, needle):
    """A list (no unary minus inside the step) or an integer array (an integer q0 made the
    whole state integer, an OverflowError far from the cause) is refused by name at trace time."""
    from hydrojax.params import check_shapes
    with pytest.raises(ValueError, match=needle):
        check_shapes(_gains(SHORT_CFG.params("C1"), k1=value), 2)


def test_keys_of_the_wrong_shape_are_refused():
    """One key per realization: run_batch given a single key read one word of it as each
    realization's key, and run given (3, 2) keys ran on its first and last words."""
    p = SHORT_CFG.params("C1")
    with pytest.raises(ValueError, match=r"keys: shape \(2,\), dtype uint32; expected one key per realization.*"
                                         r"this is a single key"):
        hj.run_batch(hj.stack_params([p, p]), SHORT, jax.random.PRNGKey(7))
    with pytest.raises(ValueError, match=r"keys: shape \(2, 3\)"):
        hj.run_batch(hj.stack_params([p, p]), SHORT, jnp.zeros((2, 3), jnp.uint32))
    with pytest.raises(ValueError, match=r"key: shape \(3, 2\), dtype uint32; expected one PRNG key: "
                                         r"jax\.random\.PRNGKey\(seed\), \(2,\) uint32, "
                                         r"or jax\.random\.key\(seed\), \(\) "
                                         r"\(for a batch, hydrojax\.run_batch takes one per realization\)$"):
        hj.run(p, SHORT, jax.random.split(jax.random.PRNGKey(7), 3))
    with pytest.raises(ValueError, match=r"key: shape \(2,\), dtype int32"):
        hj.run(p, SHORT, jnp.array([0, 7], jnp.int32))
    from hydrojax.scenario import check_key
    check_key(jax.random.PRNGKey(0))
    check_key(jax.random.key(0))
    check_key(jax.random.split(jax.random.key(0), 3), batch=True)
    check_key(_keys(0, 1, 2), batch=True)


class _Reached(Exception):
    """run_batch was reached (a stand-in that stops before compiling anything)."""


def _stop_at_run_batch(monkeypatch):
    from hydrojax import simulation
    seen = {}

    def run_batch(params_b, cfg, keys, **kw):
        seen["keys"], seen["cfg"] = np.asarray(keys), cfg
        raise _Reached

    monkeypatch.setattr(simulation, "run_batch", run_batch)
    return seen


def test_a_failing_initial_state_is_refused_before_anything_runs(monkeypatch):
    _stop_at_run_batch(monkeypatch)
    bad = SHORT_CFG.with_values({"scenario": {"q0": [2.0, 0.2]}})  # Pa1(0) < Pr
    for run in (lambda: hj.simulate(bad, "C1"), lambda: hj.compare(bad)):
        with pytest.raises(hj.ConfigError, match=r"\[scenario\] q0"):
            run()  # _Reached would mean it ran (compiled) first


def test_seed_and_controller_arguments_override_the_config_and_default_to_it(monkeypatch):
    """seed=0 is a seed (not "none given"); without a controller argument simulate runs the
    config's [sim] controller (what ``--config DIR/config.toml`` of a C3 run repeats)."""
    seen = _stop_at_run_batch(monkeypatch)
    cfg = SHORT_CFG.with_sim(seed=5, controller="C3")
    with pytest.raises(_Reached):
        hj.compare(cfg, ("C1",), seed=0)
    np.testing.assert_array_equal(seen["keys"][0], np.asarray(jax.random.PRNGKey(0)))
    from hydrojax import simulation
    called = {}

    def compare(c, controllers, *a, **k):
        called["controllers"] = controllers
        return {controllers[0]: None}

    monkeypatch.setattr(simulation, "compare", compare)
    hj.simulate(cfg)
    assert called["controllers"] == ("C3",)
    # an empty name is a controller asked for (and refused), not "none given": never the config's C3
    with pytest.raises(hj.ConfigError, match=r"\[sim\] controller = ''; allowed: C1, C2, C3"):
        hj.simulate(cfg, "")


def test_result_metrics_reads_the_health_of_the_realization_asked_for():
    """A batch where realization 1 failed: its metrics say so; 0's and 2's do not."""
    from hydrojax import closed_loop as cl
    z = np.zeros((3, 2))
    metrics = cl.Metrics(sum_e2=z + 1.0, sum_e2_late=z + 0.5, max_e_after_2s=z, sat_count=z.astype(np.int32),
                         max_tau=z, p_min=np.zeros(3), p_max=np.full(3, 5e6))
    health = cl.Health(alive=np.array([True, False, True]), fail_step=np.array([-1, 57, -1], np.int32),
                       reason=np.array([0, 2, 0], np.int32))
    res = cl.RunResult(final=None, health=health, metrics=metrics, extra=None, records=None)
    m = [hj.result_metrics(res, SHORT, i) for i in range(3)]
    assert [x["finite"] for x in m] == [True, False, True]
    assert [x["fail_reason"] for x in m] == ["ok", cl.FAIL_REASONS[2], "ok"]
    assert m[1]["fail_time"] == pytest.approx(57 * SHORT.dt) and m[0]["fail_time"] is None is m[2]["fail_time"]


def test_run_batch_names_a_leaf_whose_batch_axis_is_not_the_number_of_keys():
    pb = hj.stack_params([SHORT_CFG.params("C1")] * 2)
    with pytest.raises(ValueError, match=r"Params\.plant\.g: shape \(2,\), expected \(3,\) "
                                         r"\(a scalar, behind a batch axis of 3 realizations, one per key\)"):
        hj.run_batch(pb, SHORT, _keys(0, 1, 2))
    with pytest.raises(ValueError, match="stack_params: no Params to stack"):
        hj.stack_params([])


def test_config_given_as_a_mapping_of_toml_tables_is_checked_and_run_as_that_config(monkeypatch):
    """hj.simulate({"gains": {...}}) is load_config(overrides=...): the same Config (so the
    same params and the same compiled program), a misspelt key refused by name, and a
    wrong type a TypeError that says what config may be (it was an AttributeError)."""
    from hydrojax import simulation
    seen = {}

    def compare(c, controllers, *a, **k):
        seen["cfg"] = c
        return {controllers[0]: None}

    monkeypatch.setattr(simulation, "compare", compare)
    table = {"gains": {"k1": [90.0, 500.0]}, "sim": {"duration": 0.02, "record_every": 10}}
    hj.simulate(table, "C1")
    assert seen["cfg"].to_toml() == hj.load_config(overrides=table).with_sim(controller="C1").to_toml()
    np.testing.assert_array_equal(seen["cfg"].gains["k1"], [90.0, 500.0])
    with pytest.raises(hj.ConfigError, match=r"unknown key \[gains\] k9"):
        hj.simulate({"gains": {"k9": 1.0}})
    with pytest.raises(TypeError, match="config: expected a Config, the path of a TOML file, a mapping"):
        hj.simulate(42)


def test_a_realization_failed_at_its_initial_state_has_failure_time_zero():
    """A realization flagged at t = 0 (its drawn initial state fails the health check:
    fail_step 0) reports fail_time 0.0 s, not None, which means healthy."""
    from hydrojax import closed_loop as cl
    z = np.zeros((2, 2))
    metrics = cl.Metrics(sum_e2=z, sum_e2_late=z, max_e_after_2s=z, sat_count=z.astype(np.int32), max_tau=z,
                         p_min=np.zeros(2), p_max=np.full(2, 5e6))
    health = cl.Health(alive=np.array([False, True]), fail_step=np.array([0, -1], np.int32),
                       reason=np.array([5, 0], np.int32))
    res = cl.RunResult(final=None, health=health, metrics=metrics, extra=None, records=None)
    m0, m1 = hj.result_metrics(res, SHORT, 0), hj.result_metrics(res, SHORT, 1)
    assert m0["finite"] is False and m0["fail_reason"] == cl.FAIL_REASONS[5] and m0["fail_time"] == 0.0
    assert m1["fail_time"] is None


def test_a_run_without_records_written_over_an_earlier_run_leaves_no_trajectory(tmp_path, compared):
    """write_result clears the folder's earlier run first: a run without records written
    where one with records was leaves no trajectory.npz of the other run beside its metrics."""
    runs, runs1 = compared
    out = hj.write_result(runs["C1"], tmp_path / "run")
    assert (out / "trajectory.npz").is_file()
    hj.write_result(dataclasses.replace(runs1["C3"], records=None), out)
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json"]
    back = hj.load_result(out)
    assert back.records is None and back.controller == "C3" and back.seed == 1


def test_simulate_and_compare_hand_their_progress_switch_to_the_batch(monkeypatch):
    """progress=True shows the bar (labelled with the controllers), the default does not."""
    from hydrojax import simulation
    seen = []

    def run_batch(params_b, cfg, keys, progress=False, **kw):
        seen.append(progress)
        raise _Reached

    monkeypatch.setattr(simulation, "run_batch", run_batch)
    for call in (lambda: hj.simulate(SHORT_CFG, "C2", progress=True), lambda: hj.simulate(SHORT_CFG, "C2"),
                 lambda: hj.compare(SHORT_CFG, "C1,C3", progress=True), lambda: hj.compare(SHORT_CFG)):
        with pytest.raises(_Reached):
            call()
    assert seen == ["simulate C2", False, "simulate C1,C3", False]


def test_the_progress_bar_ends_at_every_step_of_a_run_with_a_partial_last_block(fake_bars, monkeypatch):
    """25 steps recorded every 10: the chunks advance the bar by 10 and 10 (steps, not record
    blocks, and at most chunk_steps a chunk), the 5 steps of the partial block (run by
    finish) complete it: the bar ends at its total, then closes. Its rate, from the second
    chunk on (the first compiles), counts every realization's steps: 2 x 10 steps in 0.25 s."""
    clock = iter([100.0, 100.25])
    monkeypatch.setattr(simulation, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    cfg = dataclasses.replace(SHORT, n_steps=25, record=False)
    res = hj.run_batch(hj.stack_params([SHORT_CFG.params("C1")] * 2), cfg, _keys(0, 1), progress="mine",
                       chunk_steps=10)
    assert bool(res.health.alive.all()) and res.records is None
    bars = fake_bars
    assert len(bars) == 1 and bars[0].desc == "mine" and bars[0].total == 25 and bars[0].n == 25 and bars[0].closed
    assert bars[0].updates == [10, 10, 5]
    assert bars[0].post_strs == ["compiling", "compiled", "80 realization-steps/s"]


def test_a_result_written_and_loaded_keeps_its_controller_seed_and_metrics_apart(tmp_path):
    """write_result names the Result's own controller and seed in config.toml (which
    repeats the run) and in metrics.json; load_result gives the metrics back without them.
    A Result made by hand (no run: nothing compiles) whose seed is not its config's."""
    metrics = {"rms_e1": [1e-3, 2e-3], "finite": True, "p_min": 0.0, "p_max": 5e6, "fail_reason": "ok",
               "fail_time": None}
    r = hj.Result(controller="C3", records=None, metrics=metrics, config=BASE.with_sim(seed=2), seed=7)
    out = hj.write_result(r, tmp_path / "run")
    cfg = hj.load_config(out / "config.toml")
    assert cfg.sim["seed"] == 7 and cfg.sim["controller"] == "C3"
    assert json.loads((out / "metrics.json").read_text()) == {"controller": "C3", "seed": 7, **metrics}
    back = hj.load_result(out)
    assert (back.controller, back.seed, back.records) == ("C3", 7, None)
    assert back.metrics == metrics


def test_record_every_beyond_the_run_keeps_its_first_and_final_states():
    """record_every > n_steps: no whole record block runs (no chunk), and the records are the
    initial state and the final one (T = ceil(5 / 10) + 1 = 2), nothing else."""
    cfg = BASE.with_sim(duration=0.0005, record_every=10)
    res = hj.run_batch(hj.stack_params([cfg.params("C1")]), cfg.sim_config(), _keys(0))
    np.testing.assert_allclose(res.records["t"], [[0.0, 5e-4]], rtol=1e-12)
    assert res.records["q"].shape == (1, 2, 2)
    np.testing.assert_array_equal(res.records["q"][:, -1], res.final.plant.q)
    np.testing.assert_array_equal(res.records["q"][0, 0], np.asarray(cfg.scenario["q0"]))
