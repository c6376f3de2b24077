"""What `hydrojax tune` writes and reports, on a scripted run (tuning.run with its
training, baselines, held-out sweep and trajectories replaced by recorders: nothing
is compiled), and the pieces around it: the gradient's measured cost, a stale
cost.json, the resume refusal's message, the held-out sweep's stream and common
realizations, the CDF plot's realizations."""
from __future__ import annotations

import json
import types

import numpy as np
import pytest

import hydrojax as hj
from tuning import run as tr
from tuning.config import load_tuning

N_EVAL = 4
RATIO = 3.0  # [baseline] cost_ratio: training units = 3 iterations x batch 2 x 3 = 18


def _metrics(scale, n=N_EVAL):
    rms = scale * np.array([[1.0, 2.0], [2.0, 1.0], [4.0, 3.0], [3.0, 4.0]])[:n]
    failed = np.zeros(n, bool)
    failed[1] = True
    lost = np.zeros(n, bool)
    lost[[2, 3]] = True
    return {"rms_e1_late": rms, "sat_fraction": np.full((n, 2), 0.1), "failed": failed, "lost": lost,
            "fail_reason": failed.astype(np.int64), "max_abs_e1": rms}


@pytest.fixture
def scripted(monkeypatch):
    """tune() on C2 with training, baselines, the held-out sweep and the trajectories scripted."""
    from tuning import evaluate as ev
    from tuning.optimize import TrainResult
    from tuning.space import make_space

    cfg = hj.default_config()
    tcfg = load_tuning(overrides={"tuning": {"controller": "C2", "iterations": 3, "batch": 2},
                                  "validation": {"n": 2, "every": 1, "metric": "rms_e1_late"},
                                  "evaluation": {"n": N_EVAL, "chunk": N_EVAL},
                                  "baseline": {"methods": ["random", "cem"], "cost_ratio": RATIO,
                                               "cem_population": 4, "cem_elite": 2}}, preset="quick")
    cfg_t, backend = tr._training_config(cfg, tcfg)
    space = make_space(cfg_t, "C2", tcfg["tuning"]["keys"])
    theta0 = space.init_theta(cfg_t.dtype)
    best = {k: np.asarray(v) + 0.1 for k, v in theta0.items()}
    prob = types.SimpleNamespace(controller="C2", space=space, cfg=cfg_t,
                                 spec=types.SimpleNamespace(lost_threshold=0.5, aggregate="mean", alpha=0.9))
    setup = types.SimpleNamespace(draw_batch=lambda i: ("batch", i), refs="refs", fingerprint="fp",
                                  validate_many=lambda ths, chunk: [{"score": 1.0} for _ in ths],
                                  params_v={"x": np.arange(2.0)}, keys_v=np.arange(2))
    ctx = tr.TuneContext(cfg=cfg_t, tcfg=tcfg, problem=prob, setup=setup, theta0=theta0, seeds=tcfg.seeds(),
                         dist=tcfg["tuning"]["distribution"], backend=backend)
    hist = [{"iteration": i, "loss": 1.0 / (i + 1), "val_objective": s, "val_score": s,
             "val_rms_e1_late": [s, s], "val_sat_fraction": [0.1, 0.1], "train_rms_e1_late": [s, s]}
            for i, s in enumerate([1.0, 0.8, 0.6, 0.7])]
    last = {k: np.asarray(v) + 0.2 for k, v in theta0.items()}  # the last iterate is not the best one
    res = TrainResult(best_theta=best, best_val=0.6, best_iteration=2, theta=last, opt_state=None, history=hist,
                      skipped=[], stopped_early=False, iterations_done=3, n_validations=4)
    seen = {"train": [], "plots": {}}

    def train(setup_, theta0_, **kw):
        seen["train"].append(kw)
        return res

    def baseline(name, best_val):
        def run(*a, **k):
            seen[name] = a
            return types.SimpleNamespace(best_theta={k_: np.asarray(v) - 0.1 for k_, v in theta0.items()},
                                         n_forward=11, n_validations=a[6 if name == "cem" else 3], seconds=1.0,
                                         best_val=best_val)
        return run

    ratio = np.array([[0.5, 0.5], [0.5, 0.5], [1.5, 0.5], [0.5, 0.5]])  # realization 2 beyond capacity

    def stats_and_metrics(ctx_, gainsets, n_eval, eval_problem, log):
        seen["gainsets"] = gainsets
        metrics = {name: _metrics(1.0 + i) for i, name in enumerate(gainsets)}
        common = ev.alive_in_all(metrics)
        stats = {name: ev.statistics(m, ratio, common) for name, m in metrics.items()}
        return {"x": np.arange(float(n_eval))}, np.arange(n_eval), metrics, stats, ratio

    def trajectories(eval_problem, thetas, p, k, every):
        return [{"t": np.arange(3.0), "e1": np.full((3, 2), float(np.asarray(th["k1"]).ravel()[0])),
                 "usat": np.zeros((3, 2))} for th in thetas]

    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: ctx)
    monkeypatch.setattr(tr, "train", train)
    monkeypatch.setattr(tr.bl, "random_search", baseline("random", 0.7))
    monkeypatch.setattr(tr.bl, "cem", baseline("cem", 0.65))
    monkeypatch.setattr(tr, "_stats_and_metrics", stats_and_metrics)
    monkeypatch.setattr(tr.ev, "trajectories", trajectories)
    for name in ("plot_curves", "plot_cdf", "plot_tracking"):
        monkeypatch.setattr(tr.rp, name, lambda path, *a, _n=name: (seen["plots"].__setitem__(_n, a),
                                                                      path.write_text("png")))
    return types.SimpleNamespace(cfg=cfg, tcfg=tcfg, ctx=ctx, res=res, seen=seen, ratio=ratio, theta0=theta0,
                                 best=best)


def test_a_scripted_tune_writes_what_the_readme_says(scripted, tmp_path, monkeypatch):
    """The files of one run, against what went in: heldout.npz with capacity_ratio (what
    `python -m tuning.compare` needs), tracking.npz's Table 2 / tuned trajectories the right
    way round, the baselines' equal budget (random: units / batch candidates; CEM: units /
    (population x batch) generations, seed baseline + 1), summary.json's Table 2 validation
    (iteration 0), tuned_config.toml running the tuned controller, report.md's numbers;
    a fresh run clears an earlier run's checkpoint; every text file is written atomically."""
    from hydrojax import io
    from tuning import compare as cp

    s = scripted
    out = tmp_path / "o"
    out.mkdir()
    (out / "checkpoint.npz").write_text("an earlier run's")  # the scripted training saves none
    atomic = []
    real_atomic = io.atomic_write_bytes
    monkeypatch.setattr(io, "atomic_write_bytes", lambda p, data: (atomic.append(p.name), real_atomic(p, data))[1])
    summary = tr.tune(s.cfg, s.tcfg, out, progress=False, command="hydrojax tune --x")
    assert s.seen["train"][0]["resume"] is False
    assert not (out / "checkpoint.npz").exists()
    assert {"tuned_gains.toml", "tuned_config.toml", "history.csv", "report.md", "summary.json",
            "heldout.npz", "tracking.npz", "start_config.toml", "tuning.toml"} <= set(atomic)

    # heldout.npz: <gainset>_<metric> of every gain set and the capacity ratios
    z = dict(np.load(out / "heldout.npz"))
    np.testing.assert_array_equal(z["capacity_ratio"], s.ratio)
    for g, scale in (("table", 1.0), ("tuned", 2.0), ("random", 3.0), ("cem", 4.0)):
        np.testing.assert_array_equal(z[f"{g}_rms_e1_late"], _metrics(scale)["rms_e1_late"], err_msg=g)
    cmp = cp.compare_heldout(z, z)  # the file is what tuning.compare reads
    assert set(cmp) == {"table", "tuned", "random", "cem"} and cmp["tuned"]["beyond"]["n"] == 1
    rec = np.load(out / "tracking.npz")
    np.testing.assert_array_equal(rec["table2_e1"], np.full((3, 2), float(s.theta0["k1"].ravel()[0])))
    np.testing.assert_array_equal(rec["tuned_e1"], np.full((3, 2), float(s.best["k1"].ravel()[0])))
    assert s.seen["plots"]["plot_tracking"][1] == ["Table 2", "tuned"]
    # loss.png marks the best-validation iteration (2 of 3) and scores with the run's metric
    assert s.seen["plots"]["plot_curves"] == (s.res.history, 2, "rms_e1_late", "Table 2")
    # the held-out sweep scores the best-validation gains, not the last iterate
    held = s.seen["gainsets"]
    assert list(held)[:2] == ["Table 2", "tuned (gradient)"]
    for k in s.best:
        np.testing.assert_array_equal(np.asarray(held["tuned (gradient)"][k]), s.best[k], err_msg=k)
        np.testing.assert_array_equal(np.asarray(held["Table 2"][k]), np.asarray(s.theta0[k]), err_msg=k)

    # the equal budget: 3 iterations x batch 2 x cost_ratio 3 = 18 forward-equivalent trajectories
    seeds = s.tcfg.seeds()
    r = s.seen["random"]
    assert r[2:4] == (9, 4) and r[4] == ("batch", 0) and r[7] == seeds["baseline"]  # 18 / 2 candidates
    c = s.seen["cem"]
    assert c[2:5] == (2, 4, 2) and c[6] == 4 and c[10] == seeds["baseline"] + 1  # round(18 / (4 x 2)) generations
    b = summary["budget"]
    assert (b["training_units"], b["validations"], b["gradient_over_forward"]) == (18.0, 4, RATIO)

    # summary.json: Table 2's validation is iteration 0's, the best the training's
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["table2_val"] == summary["table2_val"] == 1.0
    assert (on_disk["best_val"], on_disk["best_iteration"], on_disk["iterations_done"]) == (0.6, 2, 3)
    assert on_disk["heldout"]["Table 2"]["beyond_capacity_rate"] == 0.25

    # tuned_config.toml: the whole scenario running the tuned controller with the tuned gains
    back = hj.load_config(out / "tuned_config.toml")
    assert back.sim["controller"] == "C2"
    gains = s.ctx.problem.space.gains(s.best)
    for k, v in gains.items():
        np.testing.assert_array_equal(np.asarray(back.gains_for("C2")[k]), np.asarray(v), err_msg=k)
    assert hj.load_config(out / "start_config.toml").to_toml() == s.cfg.to_toml()
    for name, other in (("tuned_gains.toml", "tuned_config.toml"), ("tuned_config.toml", "tuned_gains.toml")):
        head = (out / name).read_text().splitlines()
        assert "iteration 2, validation score 0.6; Table 2 = 1)" in head[0]
        use = [ln for ln in head if ln.startswith("# use: ")]  # each file says how it is used itself
        assert len(use) == 1 and f"--config {name}" in use[0] and other in use[0], (name, use)
    assert "--controller C2" in (out / "tuned_gains.toml").read_text()  # gains only: C1 unless told

    # report.md states these numbers
    text = (out / "report.md").read_text()
    assert text.startswith("# Gain tuning report: C2\n\nCommand: `hydrojax tune --x`")
    assert "\n## Held-out comparison\n" in text and "\n## Files\n" in text
    assert f"{N_EVAL} held-out realizations (seed {seeds['heldout']})" in text
    assert "25.0 % of them" in text  # one of the four realizations is beyond capacity
    assert "best validation score (rms_e1_late) 0.6 at iteration 2 (Table 2: 1)" in text
    assert "3 iterations of batch 2 on" in text and "(no early stop)" in text
    assert "A gradient counted as 3 forward runs" in text
    assert "used 18 training realization-trajectories (forward-equivalent) and 4 validations of 2" in text
    assert "| random search | 11 | 4 | 1.0 | 0.7 |" in text and "| CEM | 11 | 4 | 1.0 | 0.65 |" in text
    lost_failed = [ln for ln in text.splitlines() if ln.startswith("| Table 2 |")][0].split(" | ")[-3:-1]
    assert lost_failed == ["0.5", "0.25"]  # two lost of four, one failed


def test_start_label_names_table2_only_for_model_md_gains():
    """Table 2 is MODEL.md's gains of the controller tuned (C2: its own k3 = 350 of sec. 3);
    any other starting gains, a [gains] value or a [C2] override off the paper's, are not."""
    cfg = hj.default_config()
    assert [tr.start_label(cfg, c) for c in ("C1", "C2", "C3")] == ["Table 2"] * 3
    k1 = cfg.with_values({"gains": {"k1": [81.0, 500.0]}})
    assert [tr.start_label(k1, c) for c in ("C1", "C2", "C3")] == ["starting gains"] * 3
    c2 = cfg.with_values({"C2": {"k3": [300.0, 300.0]}})  # Table 2's shared k3, not C2's
    assert [tr.start_label(c2, c) for c in ("C1", "C2")] == ["Table 2", "starting gains"]
    assert tr.start_phrase("Table 2") == "the Table 2 gains"
    assert tr.start_phrase("starting gains") == "the starting gains"
    assert tr.heldout_prefix("starting gains", "starting gains") == "table"
    assert tr.heldout_prefix("tuned (gradient)", "starting gains") == "tuned"


def test_a_run_trained_with_the_noise_off_is_warned_about_its_gradient():
    """Noise off, C1's and C2's pathwise gradient after the start-up says little about the
    cost (README): such a run is warned in its log and report; C3 (no networks) and a run
    with the noise on are not."""
    cfg = hj.default_config()
    off = cfg.with_sim(noise=False)
    assert tr.noise_off_warning(cfg, "C1") == "" == tr.noise_off_warning(off, "C3")
    for c in ("C1", "C2"):
        assert tr.noise_off_warning(off, c).startswith(f"warning: trained with the sensor noise off; {c}'s pathwise")


def test_the_report_of_a_noise_off_run_carries_the_warning(scripted, tmp_path, monkeypatch):
    import dataclasses

    s = scripted
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(
        s.ctx, cfg=s.ctx.cfg.with_sim(noise=False)))
    tr.tune(s.cfg, s.tcfg, tmp_path / "o", progress=False)
    text = (tmp_path / "o" / "report.md").read_text()
    assert "Noise off." in text and "**Warning: trained with the sensor noise off; C2's pathwise gradient" in text


def test_a_run_from_other_gains_does_not_call_them_table2(scripted, tmp_path, monkeypatch):
    """Tuning on from gains that are not Table 2's (an earlier run's tuned_config.toml): the
    report, the plots, the log line, tuned_gains.toml's header and summary.json name them
    "starting gains"; heldout.npz keeps its ``table_`` prefix for them (what scripts and
    tuning.compare read); the C2 run from MODEL.md's gains says which Table 2 it means."""
    import dataclasses

    s = scripted
    out = tmp_path / "c2"
    tr.tune(s.cfg, s.tcfg, out, progress=False)
    assert "MODEL.md's Table 2 with C2's own k3 = (350, 350)" in (out / "report.md").read_text()

    cfg_o = s.ctx.cfg.with_values({"gains": {"k2": [250.0, 500.0]}})
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(s.ctx, cfg=cfg_o))
    out = tmp_path / "o"
    summary = tr.tune(cfg_o, s.tcfg, out, progress=False)
    assert summary["start_gains"] == "starting gains"
    assert set(summary["heldout"]) == {"starting gains", "tuned (gradient)", "random search", "CEM"}
    text = (out / "report.md").read_text()
    assert text.count("Table 2") == 1  # the sentence that says these are not Table 2's
    assert "| starting gains |" in text and "mean / starting gains" in text
    assert "which are not MODEL.md's Table 2 for C2" in text
    assert "| gain | lower | starting gains | upper | tuned |" in text
    assert "(starting gains: 1)" in text
    assert "Table 2" not in (out / "tuned_gains.toml").read_text().splitlines()[0]
    assert s.seen["plots"]["plot_tracking"][1] == ["starting gains", "tuned"]
    assert s.seen["plots"]["plot_curves"][3] == "starting gains"
    z = np.load(out / "heldout.npz")
    np.testing.assert_array_equal(z["table_rms_e1_late"], _metrics(1.0)["rms_e1_late"])


def test_resume_passes_resume_to_training_and_keeps_the_checkpoint(scripted, tmp_path, monkeypatch):
    monkeypatch.setattr(tr, "check_resumable", lambda *a: None)
    out = tmp_path / "o"
    out.mkdir()
    (out / "checkpoint.npz").write_text("kept")
    tr.tune(scripted.cfg, scripted.tcfg, out, resume=True, progress=False)
    assert scripted.seen["train"][-1]["resume"] is True
    assert (out / "checkpoint.npz").read_text() == "kept"
    assert "checkpoint.npz" in (out / "report.md").read_text().split("## Files\n\n")[1]


def test_the_measured_cost_is_the_minimum_of_the_timed_calls(monkeypatch):
    """measure_ratio: the update's time over the forward pass's, each the minimum of its
    calls (the first may compile); the batch is the training batch's size."""
    calls = []
    fwd_times, grad_times = iter([10.0, 1.0, 2.0]), iter([40.0, 3.0, 5.0])

    class Clock:
        now = 0.0

        def perf_counter(self):
            return self.now

    clock = Clock()

    def timed(durations, name):
        def f(*a):
            calls.append(name)
            clock.now += next(durations)
        return f

    prob = types.SimpleNamespace(forward_fn=lambda: timed(fwd_times, "fwd"))
    setup = types.SimpleNamespace(draw_batch=lambda i: ("params", np.arange(5)), optimizer=None, iterations=3,
                                  refs=None)
    opt = types.SimpleNamespace(init=lambda th: "state")
    monkeypatch.setattr(tr, "make_optimizer", lambda o, it: opt)
    monkeypatch.setattr(tr, "_cached_update", lambda *a: timed(grad_times, "grad"))
    monkeypatch.setattr(tr.time, "perf_counter", clock.perf_counter)
    monkeypatch.setattr(tr.jax, "block_until_ready", lambda x: x)
    ctx = types.SimpleNamespace(problem=prob, setup=setup, theta0={})
    cost = tr.measure_ratio(ctx, repeats=3)
    assert cost == {"forward_seconds": 1.0, "gradient_seconds": 3.0, "ratio": 3.0, "batch": 5}
    assert calls == ["fwd", "grad"] * 3  # alternately
    with pytest.raises(ValueError, match="at least 2"):
        tr.measure_ratio(ctx, repeats=1)


def test_a_cost_file_of_another_setup_is_measured_again(tmp_path, monkeypatch):
    ctx = types.SimpleNamespace(tcfg=load_tuning(preset="quick"), setup=types.SimpleNamespace(fingerprint="fp"))
    monkeypatch.setattr(tr, "measure_ratio", lambda c: {"ratio": 7.0})
    (tmp_path / tr.COST_NAME).write_text(json.dumps({"fingerprint": "another", "ratio": 5.0}))
    assert tr.baseline_cost(ctx, tmp_path, resume=True)["ratio"] == 7.0
    assert json.loads((tmp_path / tr.COST_NAME).read_text())["fingerprint"] == "fp"


def test_the_resume_refusal_names_four_changes_and_counts_the_rest(tmp_path):
    from hydrojax import io
    from tuning import optimize as opt

    cfg, tcfg = hj.default_config(), load_tuning(preset="quick")
    cfg_t, backend = tr._training_config(cfg, tcfg)
    fp, described = tr.setup_fingerprint(cfg_t, tcfg, backend)
    path = tmp_path / opt.CHECKPOINT_NAME
    io.save_npz(path, meta=np.asarray(json.dumps({"fingerprint": fp, "setup": described})))
    changed = load_tuning(overrides={"optimizer": {"learning_rate": 0.5, "b1": 0.8, "warmup": 2},
                                     "objective": {"lambda_sat": 0.5, "lambda_effort": 0.25, "sat_scale": 0.5}},
                          preset="quick")
    with pytest.raises(hj.ConfigError) as info:
        tr.check_resumable(path, cfg, changed)
    msg = str(info.value)
    assert msg.count(": stored ") == 4 and "(and 2 more)" in msg
    # the objective is what the gradient descends: part of what a checkpoint continues
    with pytest.raises(hj.ConfigError, match=r"\[objective\] lambda_sat: stored"):
        tr.check_resumable(path, cfg, load_tuning(overrides={"objective": {"lambda_sat": 0.5}}, preset="quick"))


def test_the_held_out_sweep_logs_each_gain_sets_mean_per_joint(monkeypatch):
    """One line per gain set with its sweep's dtype and its mean per joint, written as the
    command's closing line writes them (not a Python list at full precision)."""
    cfg = hj.default_config()
    monkeypatch.setattr(tr, "draw", lambda *a: ("params", "keys"))
    monkeypatch.setattr(tr.ev, "capacity_ratios", lambda prob, p: np.zeros((N_EVAL, 2)))
    monkeypatch.setattr(tr.ev, "cast_params", lambda p, dtype: p)
    monkeypatch.setattr(tr.ev, "sweep_metrics", lambda prob, th, p, k, chunk: _metrics(th))
    monkeypatch.setattr(tr, "dtype_problem", lambda prob, dtype: types.SimpleNamespace(
        cfg=cfg.with_sim(dtype=dtype), dtype=dtype))
    ctx = types.SimpleNamespace(dist=None, seeds={"heldout": 5}, problem=types.SimpleNamespace(controller="C1"),
                                tcfg=load_tuning(overrides={"evaluation": {"dtype": "float32"}}))
    lines = []
    tr._stats_and_metrics(ctx, {"Table 2": 1.0, "tuned": 1 / 3}, N_EVAL, types.SimpleNamespace(cfg=cfg), lines.append)
    assert [line.rsplit(" (", 1)[0] for line in lines] == [  # the realizations not failed: 0, 2, 3
        "held-out Table 2 (float32): mean rms_e1_late 2.667e+00, 3.000e+00 rad",
        "held-out tuned (float32): mean rms_e1_late 8.889e-01, 1.000e+00 rad"]


# -- tuning.report ---------------------------------------------------------------------


def test_the_cdf_keeps_lost_realizations_and_drops_failed_ones(monkeypatch, tmp_path):
    from tuning import report as rp
    figs = []
    monkeypatch.setattr(rp, "save_figure", lambda fig, path, **kw: figs.append(fig))
    rp.plot_cdf(tmp_path / "c.png", {"Table 2": _metrics(1.0)}, "t")
    lines = figs[0].axes[0].get_lines()
    x = lines[0].get_xdata()
    np.testing.assert_array_equal(x, [1.0, 3.0, 4.0])  # realization 1 failed, 2 and 3 (lost) stay
    np.testing.assert_allclose(lines[0].get_ydata(), [1 / 3, 2 / 3, 1.0])
    np.testing.assert_array_equal(figs[0].axes[1].get_lines()[0].get_xdata(), [2.0, 3.0, 4.0])  # joint 2's own
    assert lines[0].get_label() == "Table 2 (n=3)"  # the realizations drawn, not the 4 of the sweep


def test_the_cdf_of_each_gain_set_drops_its_own_failures_on_log_axes(monkeypatch, tmp_path):
    """Two gain sets: each line holds the realizations that gain set did not fail (not the
    first set's), on a log x axis labelled with its 1-based joint, each with its own count."""
    from tuning import report as rp
    figs = []
    monkeypatch.setattr(rp, "save_figure", lambda fig, path, **kw: figs.append(fig))
    other = _metrics(10.0)
    other["failed"] = np.array([False, False, False, True])  # realization 3, not 1
    rp.plot_cdf(tmp_path / "c.png", {"Table 2": _metrics(1.0), "tuned": other}, "t")
    for j, ax in enumerate(figs[0].axes):
        assert ax.get_xscale() == "log" and ax.get_xlabel() == f"rms_e1_late joint {j + 1} [rad]"
        assert ax.get_ylabel() == "fraction of those not failed"  # each line's own n, not the sweep's
        (l0, l1) = ax.get_lines()
        assert (l0.get_label(), l1.get_label()) == ("Table 2 (n=3)", "tuned (n=3)")
        np.testing.assert_array_equal(l1.get_xdata(), np.sort(other["rms_e1_late"][[0, 1, 2], j]))
        np.testing.assert_allclose(l1.get_ydata(), [1 / 3, 2 / 3, 1.0])
    np.testing.assert_array_equal(figs[0].axes[0].get_lines()[1].get_xdata(), [10.0, 20.0, 40.0])


def test_the_results_table_takes_its_ratios_to_the_base_wherever_it_stands():
    """results_table(stats, base): every ratio column (mean, p50, within capacity, alive
    under every gain set) is to ``base``'s statistics even where base is not the first gain
    set or named 'Table 2'; base's own row has no interval and '-' for the share; the
    separator has a cell for every header cell."""
    from tuning import evaluate as ev
    from tuning import report as rp
    rng = np.random.default_rng(12)
    n = 50
    rms = rng.lognormal(-8, 1, (n, 2))
    zeros = np.zeros(n, bool)
    ratio = rng.uniform(0.3, 1.2, (n, 2))
    metrics = {"tuned": {"rms_e1_late": 0.5 * rms * rng.lognormal(0, 0.3, (n, 2)), "sat_fraction": np.zeros((n, 2)),
                         "failed": zeros, "lost": zeros},
               "starting gains": {"rms_e1_late": rms, "sat_fraction": np.zeros((n, 2)), "failed": zeros,
                                  "lost": zeros},
               "Table 2": {"rms_e1_late": 3 * rms, "sat_fraction": np.zeros((n, 2)), "failed": zeros, "lost": zeros}}
    common = ev.alive_in_all(metrics)
    st = {k: ev.statistics(m, ratio, common, base=metrics["starting gains"]) for k, m in metrics.items()}
    lines = rp.results_table(st, base="starting gains").splitlines()
    head, sep = ([c.strip() for c in ln.split("|")[1:-1]] for ln in lines[:2])
    assert len(head) == len(sep) == 15 and set(sep) == {"---"}
    rows = {ln.split("|")[1].strip(): dict(zip(head, (c.strip() for c in ln.split("|")[1:-1]))) for ln in lines[2:]}
    f = lambda a: ", ".join(f"{v:.3g}" for v in a)  # noqa: E731
    within = np.all(ratio <= 1.0, axis=1)
    t, b = metrics["tuned"]["rms_e1_late"], rms
    c = st["tuned"]["rms_e1_late_common"]
    assert rows["tuned"]["mean / starting gains"] == f(t.mean(0) / b.mean(0))
    assert rows["tuned"]["p50 / starting gains"] == f(np.median(t, 0) / np.median(b, 0))
    assert rows["tuned"]["within capacity / starting gains"] == f(t[within].mean(0) / b[within].mean(0))
    assert rows["tuned"]["alive under every gain set / starting gains"] == ", ".join(
        f"{r:.3g} [{lo:.3g}, {hi:.3g}]" for r, lo, hi in zip(t.mean(0) / b.mean(0), c["ratio_lo"], c["ratio_hi"]))
    assert rows["Table 2"]["mean / starting gains"] == "3, 3"
    base_row = rows["starting gains"]
    assert base_row["alive under every gain set / starting gains"] == "1, 1"  # no interval of its own
    assert base_row["share of those below starting gains"] == "-"
    assert rows["Table 2"]["share of those below starting gains"] == "0, 0"


def test_the_curves_plot_the_training_loss_the_validations_and_each_joints_late_rms(monkeypatch, tmp_path):
    """Left: the batch loss from iteration 1 (iteration 0 is the starting gains' validation
    only), the validation objective and, with metric rms_e1_late, its score, and the best
    iteration; right: each joint's own validation late RMS at the validated iterations."""
    from tuning import report as rp
    figs = []
    monkeypatch.setattr(rp, "save_figure", lambda fig, path, **kw: figs.append(fig))
    history = [{"iteration": 0, "loss": 9.0, "val_objective": 2.0, "val_score": 1.0, "val_rms_e1_late": [1e-3, 2e-3]},
               {"iteration": 1, "loss": 3.0},
               {"iteration": 2, "loss": 2.5, "val_objective": 1.5, "val_score": 0.8, "val_rms_e1_late": [5e-4, 3e-3]}]
    rp.plot_curves(tmp_path / "c.png", history, 2, metric="rms_e1_late", start="Table 2")
    left, right = figs[0].axes
    got = [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in left.get_lines()]
    assert got == [("training batch objective", [1, 2], [3.0, 2.5]), ("validation objective", [0, 2], [2.0, 1.5]),
                   ("validation score (rms_e1_late, selects; Table 2 = 1)", [0, 2], [1.0, 0.8]),
                   ("best (it 2)", [2, 2], [0, 1])]
    got = [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in right.get_lines()]
    assert got == [("joint 1", [0, 2], [1e-3, 5e-4]), ("joint 2", [0, 2], [2e-3, 3e-3])]
    for ax in (left, right):  # whole iterations only, though the run is two long
        ticks = [x for x in ax.get_xticks() if ax.get_xlim()[0] <= x <= ax.get_xlim()[1]]
        assert ticks and all(float(x).is_integer() for x in ticks), ticks
    figs.clear()
    rp.plot_curves(tmp_path / "c.png", history, 0)  # metric "objective": the objective selects, no score line
    assert [ln.get_label() for ln in figs[0].axes[0].get_lines()] == [
        "training batch objective", "validation objective (selects)", "best (it 0)"]


def test_the_tracking_plot_draws_each_joints_own_error_and_input_per_gain_set(monkeypatch, tmp_path):
    from tuning import report as rp
    figs = []
    monkeypatch.setattr(rp, "save_figure", lambda fig, path, **kw: figs.append(fig))
    t = np.array([0.0, 0.1, 0.2])
    recs = [{"t": t, "e1": np.array([[-1e-3, 2e-3], [3e-3, -4e-3], [0.0, 6e-3]]) * s,
             "usat": np.array([[1.0, -2.0], [3.0, 4.0], [5.0, -6.0]]) * s} for s in (1.0, 0.5)]
    rp.plot_tracking(tmp_path / "t.png", recs, ["Table 2", "tuned"], "title")
    ax = np.array(figs[0].axes).reshape(2, 2)
    for j in range(2):
        for k, (rec, lab) in enumerate(zip(recs, ["Table 2", "tuned"])):
            e, u = ax[0, j].get_lines()[k], ax[1, j].get_lines()[k]
            assert e.get_label() == u.get_label() == lab
            np.testing.assert_array_equal(e.get_xdata(), t)
            np.testing.assert_array_equal(e.get_ydata(), np.abs(rec["e1"][:, j]) + 1e-12)
            np.testing.assert_array_equal(u.get_ydata(), rec["usat"][:, j])
        assert ax[0, j].get_title() == f"joint {j + 1}"


def test_the_heldout_sweep_draws_the_heldout_stream_and_compares_on_common_realizations(monkeypatch):
    """_stats_and_metrics: n realizations of the held-out seed's stream (not the validation's),
    drawn in the training's problem, swept per gain set in chunks of at most n; each gain set's
    statistics with the capacity ratios, the realizations no gain set failed and Table 2's
    metrics as the base of the ratio."""
    from tuning import evaluate as ev

    drawn, swept = [], []
    monkeypatch.setattr(tr, "draw", lambda dist, cfg, seed, idx, controller: (
        drawn.append((dist, seed, list(idx), controller)), ({"x": np.arange(4.0)}, np.arange(4)))[1])
    ratio = np.array([[0.5, 0.5], [0.5, 0.5], [1.5, 0.5], [0.5, 0.5]])
    monkeypatch.setattr(tr.ev, "capacity_ratios", lambda prob, params: ratio)
    monkeypatch.setattr(tr, "dtype_problem", lambda prob, dtype: prob)
    monkeypatch.setattr(tr.ev, "cast_params", lambda params, dtype: params)
    scale = {"a": 1.0, "b": 2.0}

    def sweep(prob, th, params, keys, chunk):
        swept.append((th, chunk))
        m = _metrics(scale[th])
        if th == "b":
            m["failed"] = np.array([False, False, False, True])
        return m

    monkeypatch.setattr(tr.ev, "sweep_metrics", sweep)
    tcfg = load_tuning(overrides={"evaluation": {"chunk": 256}}, preset="quick")
    prob = types.SimpleNamespace(controller="C1", cfg=hj.default_config(), dtype=None)
    ctx = types.SimpleNamespace(dist="robustness", seeds=tcfg.seeds(), problem=prob, tcfg=tcfg)
    _, _, metrics, stats, r = tr._stats_and_metrics(ctx, {"Table 2": "a", "tuned": "b"}, 4, prob, None)
    assert drawn == [("robustness", tcfg.seeds()["heldout"], [0, 1, 2, 3], "C1")]
    assert swept == [("a", 4), ("b", 4)]
    common = np.array([True, False, True, False])  # 1 failed under a, 3 under b
    for name, th in (("Table 2", "a"), ("tuned", "b")):
        # the ratio on the common realizations, and its interval, are to Table 2's metrics
        assert stats[name] == ev.statistics(metrics[name], ratio, common, base=metrics["Table 2"])
    assert stats["tuned"]["n_common"] == 2


def test_a_run_without_baselines_says_so_instead_of_an_empty_table(scripted, tmp_path, monkeypatch):
    """`[baseline] methods = []` (the --quick preset): report.md's budget section says no
    baseline ran, with no header-only table and no "the baselines got the same"."""
    import dataclasses

    s = scripted
    tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "baseline": {**s.tcfg["baseline"], "methods": []}})
    ctx = dataclasses.replace(s.ctx, tcfg=tcfg)
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: ctx)
    tr.tune(s.cfg, tcfg, tmp_path / "o", progress=False, command="hydrojax tune --x")
    budget = (tmp_path / "o" / "report.md").read_text().split("Cost and equal budget", 1)[1].split("\n## ", 1)[0]
    assert "no baseline ran (`[baseline] methods = []`)" in budget
    assert "| baseline |" not in budget and "got the same" not in budget
    assert "random" not in s.seen and "cem" not in s.seen


def test_build_and_tune_take_what_simulate_takes_as_config_and_refuse_a_plain_dict_as_tcfg(tmp_path):
    """A dict where the TuningConfig goes was a KeyError deep inside build; it is a TypeError
    naming load_tuning, raised before tune touches --out.  cfg may be a mapping of TOML
    tables (as hydrojax.simulate's), checked key by key."""
    from tuning import build, tune
    tcfg = load_tuning(preset="quick")
    table = {"gains": {"k1": [90.0, 500.0]}}
    cfg, same = tr._inputs(table, tcfg)
    assert same is tcfg and cfg.to_toml() == hj.load_config(overrides=table).to_toml()
    for call in (lambda: build(hj.default_config(), {"tuning": {}}),
                 lambda: tune(hj.default_config(), dict(tcfg.table), tmp_path / "out")):
        with pytest.raises(TypeError, match=r"tcfg: expected a TuningConfig \(tuning\.load_tuning"):
            call()
    assert not (tmp_path / "out").exists()
    with pytest.raises(hj.ConfigError, match=r"unknown key \[gains\] k9"):
        build({"gains": {"k9": 1.0}}, tcfg)


def test_the_files_carry_the_best_validation_gains_of_every_tuned_key(scripted, tmp_path, monkeypatch):
    """Training that ends away from its best validation: the held-out sweep, tracking.npz,
    summary.json and tuned_gains.toml hold the best-validation gains, every tuned key per joint
    (C2 reads them back, C1's shared k3 is left as it was); tuned_config.toml is the base
    scenario (its horizon, not the training one) with those gains; history.csv has one column
    per joint of every per-joint quantity, each joint's own value."""
    import csv
    import dataclasses

    from tuning import report as rp

    s = scripted
    last = {k: np.asarray(v) + 0.3 for k, v in s.theta0.items()}  # where training ended
    hist = [dict(r, val_rms_e1_late=[r["val_score"], 10 * r["val_score"]],
                 val_sat_fraction=[0.1, 0.2], train_rms_e1_late=[r["loss"], 3 * r["loss"]]) for r in s.res.history]
    res = dataclasses.replace(s.res, theta=last, history=hist)
    monkeypatch.setattr(tr, "train", lambda setup_, theta0_, **kw: res)
    swept = {}
    scripted_sweep = tr._stats_and_metrics

    def sweep(ctx_, gainsets, *a):
        swept.update(gainsets)
        return scripted_sweep(ctx_, gainsets, *a)

    monkeypatch.setattr(tr, "_stats_and_metrics", sweep)
    out = tmp_path / "o"
    summary = tr.tune(s.cfg, s.tcfg, out, progress=False)
    space = s.ctx.problem.space
    want = {k: np.asarray(v) for k, v in space.gains(s.best).items()}
    assert "k3" in want and "k1" in want and np.shape(want["k1"]) == (2,)
    for k in space.keys:
        np.testing.assert_array_equal(swept["tuned (gradient)"][k], s.best[k], err_msg=k)
        np.testing.assert_array_equal(summary["tuned_gains"][k], want[k], err_msg=k)
    rec = np.load(out / "tracking.npz")  # the scripted trajectories' e1 is the gain set's theta k1[0]
    np.testing.assert_array_equal(rec["tuned_e1"], np.full((3, 2), float(s.best["k1"][0])))
    back = hj.load_config(out / "tuned_gains.toml")
    for k, v in want.items():
        np.testing.assert_array_equal(np.asarray(back.gains_for("C2")[k]), v, err_msg=k)
    np.testing.assert_array_equal(back.gains_for("C1")["k3"], s.cfg.gains_for("C1")["k3"])
    config = hj.load_config(out / "tuned_config.toml")
    assert config.sim["duration"] == s.cfg.sim["duration"] != s.ctx.cfg.sim["duration"]
    assert config.to_toml() == s.cfg.with_values({**rp.gains_table(s.cfg, "C2", want),
                                                  "sim": {"controller": "C2"}}).to_toml()
    with open(out / "history.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(hist)
    for name in ("train_rms_e1_late", "val_rms_e1_late", "val_sat_fraction"):
        assert [c for c in rows[0] if c.startswith(name)] == [f"{name}_1", f"{name}_2"]
        for row, h in zip(rows, hist):
            assert [float(row[f"{name}_{j}"]) for j in (1, 2)] == h[name], name


def test_the_baselines_get_the_iterations_done_at_the_gradients_cost(scripted, tmp_path, monkeypatch):
    """A run stopped early gives the baselines the budget it used, not its configured one:
    2 of 3 iterations x batch 2 x cost_ratio 2.9 = 11.6 forward-equivalent trajectories, so
    round(11.6 / 2) = 6 random candidates (not 5, a truncation) and round(11.6 / (4 x 2)) = 1 CEM
    generation."""
    import dataclasses

    s = scripted
    tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "baseline": {**s.tcfg["baseline"], "cost_ratio": 2.9}})
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(s.ctx, tcfg=tcfg))
    res = dataclasses.replace(s.res, iterations_done=2, stopped_early=True, history=s.res.history[:3])
    monkeypatch.setattr(tr, "train", lambda setup_, theta0_, **kw: res)
    summary = tr.tune(s.cfg, tcfg, tmp_path / "o", progress=False)
    assert s.seen["random"][2] == 6 and s.seen["cem"][2] == 1
    assert summary["budget"]["training_units"] == pytest.approx(11.6, rel=1e-15)
    assert summary["budget"]["iterations"] == 2 and summary["stopped_early"] is True
    # units / batch rounded as a whole: 5.2 / 2 = 2.6 -> 3 (not round(5.2) / 2 = 2); and a budget
    # under one candidate (0.4 / 2) and under one generation (0.4 / 8) still runs one of each
    for ratio, n_random, units in ((1.3, 3, 5.2), (0.1, 1, 0.4)):
        t = load_tuning(overrides={**s.tcfg.to_dict(), "baseline": {**s.tcfg["baseline"], "cost_ratio": ratio}})
        monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None, t=t: dataclasses.replace(s.ctx, tcfg=t))
        summary = tr.tune(s.cfg, t, tmp_path / f"r{ratio}", progress=False)
        assert (s.seen["random"][2], s.seen["cem"][2]) == (n_random, 1), ratio
        assert summary["budget"]["training_units"] == pytest.approx(units, rel=1e-15)


def test_the_trajectories_are_realization_0s_recorded_to_at_most_4000_points(scripted, tmp_path, monkeypatch):
    """tracking.npz: the trajectories of held-out realization 0 (validation realization 0 with
    [evaluation] n = 0), recorded every max(1, n_steps // 4000) steps of the evaluation horizon."""
    import dataclasses

    s = scripted
    calls = []
    real = tr.ev.trajectories
    monkeypatch.setattr(tr.ev, "trajectories", lambda prob, thetas, p, k, every: (
        calls.append((p, k, every)), real(prob, thetas, p, k, every))[1])
    tr.tune(s.cfg, s.tcfg, tmp_path / "o", progress=False)
    every = max(1, s.ctx.cfg.n_steps // 4000)
    assert every > 1  # the quick preset's 2 s: 20,000 steps
    assert calls[-1] == ({"x": 0.0}, 0, every)  # the scripted sweep's params {"x": arange(n)}, keys arange(n)
    tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "evaluation": {**s.tcfg["evaluation"], "n": 0}})
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(s.ctx, tcfg=tcfg))
    tr.tune(s.cfg, tcfg, tmp_path / "z", progress=False)
    assert calls[-1] == ({"x": 0.0}, 0, every)  # the scripted validation's params_v and keys_v


def test_the_summary_and_report_carry_the_baselines_gains_budget_and_validation(scripted, tmp_path, monkeypatch):
    """summary.json's baseline_gains are each baseline's own best gains, its budget the
    validations training ran (not one per iteration), its capacity window the longest horizon
    (the validation's here); report.md states the validation interval and an early stop
    at the last iteration, and both list the skipped updates."""
    import dataclasses

    s = scripted
    tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "validation": {**s.tcfg["validation"], "every": 3,
                                                                       "duration": 4.0}})
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(s.ctx, tcfg=tcfg))
    res = dataclasses.replace(s.res, n_validations=2, stopped_early=True, skipped=[1, 3])
    monkeypatch.setattr(tr, "train", lambda setup_, theta0_, **kw: res)
    summary = tr.tune(s.cfg, tcfg, tmp_path / "o", progress=False)
    space = s.ctx.problem.space
    want = space.gains({k: np.asarray(v) - 0.1 for k, v in s.theta0.items()})  # the scripted baselines' best
    assert set(summary["baseline_gains"]) == {"random search", "CEM"}
    for name in ("random search", "CEM"):
        for k, v in want.items():
            np.testing.assert_array_equal(summary["baseline_gains"][name][k], np.asarray(v), err_msg=k)
    assert summary["budget"]["validations"] == 2 and s.seen["random"][3] == 2
    assert summary["capacity_window_end"] == summary["val_duration"] == 4.0
    text = (tmp_path / "o" / "report.md").read_text()
    assert "validated on 2 realizations x 4.0 s every 3 iterations (stopped early on validation)" in text
    assert summary["skipped_updates"] == [1, 3]
    assert "Skipped updates (no usable gradient: every realization non-finite, failed or lost): [1, 3]." in text


def test_a_measured_cost_with_no_baselines_asks_for_no_cost_ratio(scripted, tmp_path, monkeypatch):
    """The Regenerate line asks for the measured `[baseline] cost_ratio` only where baselines
    ran on it; a non-finite stored ratio sizes the baselines as 1 forward run per gradient."""
    import dataclasses

    s = scripted
    monkeypatch.setattr(tr, "measure_ratio", lambda c: {"forward_seconds": 1.0, "gradient_seconds": 3.0,
                                                       "ratio": 3.0, "batch": 2})
    for methods, hint in (([], False), (["random"], True)):
        tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "baseline": {**s.tcfg["baseline"], "methods": methods,
                                                                         "cost_ratio": "measured"}})
        monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None, t=tcfg: dataclasses.replace(s.ctx, tcfg=t))
        out = tmp_path / f"o{len(methods)}"
        tr.tune(s.cfg, tcfg, out, progress=False)
        regen = (out / "report.md").read_text().split("## Regenerate", 1)[1].split("\n## ", 1)[0]
        assert ("the same baselines need the measured ratio: `[baseline] cost_ratio = 3.0`" in regen) is hint
    monkeypatch.setattr(tr, "baseline_cost", lambda ctx_, out_, resume: {
        "forward_seconds": 1.0, "gradient_seconds": 1.0, "ratio": float("nan"), "batch": 2, "source": "measured"})
    summary = tr.tune(s.cfg, tcfg, tmp_path / "nan", progress=False)
    assert summary["budget"]["training_units"] == 6.0 and s.seen["random"][2] == 3  # 3 iterations x batch 2 x 1


def test_a_resumed_run_without_a_heldout_sweep_removes_the_earlier_heldout_files(scripted, tmp_path, monkeypatch):
    """Resumed with [evaluation] n = 0, a run keeps its folder's files until the end, then
    removes the held-out files an earlier run left (this run wrote none) and does not list them."""
    import dataclasses

    s = scripted
    monkeypatch.setattr(tr, "check_resumable", lambda *a: None)
    tcfg = load_tuning(overrides={**s.tcfg.to_dict(), "evaluation": {**s.tcfg["evaluation"], "n": 0}})
    monkeypatch.setattr(tr, "build", lambda cfg_, tcfg_, log=None: dataclasses.replace(s.ctx, tcfg=tcfg))
    out = tmp_path / "o"
    out.mkdir()
    for name in ("heldout.npz", "cdf_rms_e1_late.png"):
        (out / name).write_text("an earlier run's")
    tr.tune(s.cfg, tcfg, out, resume=True, progress=False)
    assert not (out / "heldout.npz").exists() and not (out / "cdf_rms_e1_late.png").exists()
    files = (out / "report.md").read_text().split("## Files\n\n")[1]
    assert "heldout.npz" not in files and "tracking.npz" in files
