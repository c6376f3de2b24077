"""The whole `tune` run (tuning.run): refused setups leave nothing behind, resume
checks, the validation horizon, and a crashed run resumed to the uninterrupted run's files.
"""
from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest

import hydrojax as hj
from tuning import optimize as opt
from tuning.config import load_tuning
from tuning.realizations import draw
from tuning_common import Q0_ON_COMMAND, T, Crash, without_timings


def test_a_setup_the_arm_cannot_take_writes_no_output_folder(tmp_path):
    """A tuning config refused while the run is built leaves no empty --out behind."""
    from tuning.run import tune

    out = tmp_path / "never"
    tcfg = load_tuning(overrides={"objective": {"joint_weights": [1.0, 1.0, 1.0]}}, preset="quick")
    with pytest.raises(hj.ConfigError, match=r"joint_weights has 3 values; the arm has 2"):
        tune(hj.default_config(), tcfg, out, progress=False)
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(hj.ConfigError, match=r"--out .*afile is a file"):
        tune(hj.default_config(), load_tuning(preset="quick"), afile, progress=False)


def test_a_damaged_checkpoint_or_cost_file_is_one_error_line_or_measured_again(tmp_path, monkeypatch):
    """checkpoint.npz and cost.json are written atomically, so damage comes from outside:
    --resume names the unreadable checkpoint (ConfigError: exit 2, no traceback) before
    anything is drawn; a cost.json that is not a table is measured again, like an unreadable one."""
    import types

    from hydrojax import io
    from tuning import run as tr
    from tuning.run import check_resumable

    cfg, tcfg = hj.default_config(), load_tuning(preset="quick")
    path = tmp_path / opt.CHECKPOINT_NAME
    io.save_npz(tmp_path / "heldout.npz", x=np.ones(3))
    io.save_npz(tmp_path / "listmeta.npz", meta=np.asarray("[1, 2]"))
    cases = [(b"", "EOFError"), (b"PK\x03\x04 truncated", "BadZipFile"), (np.random.default_rng(0).bytes(4001), ""),
             ((tmp_path / "heldout.npz").read_bytes(), "no 'meta' entry"),
             ((tmp_path / "listmeta.npz").read_bytes(), "'meta' entry is not a table")]
    for data, needle in cases:
        path.write_bytes(data)
        with pytest.raises(hj.ConfigError, match=r"--resume: .*checkpoint.npz is not a readable tune checkpoint "
                                                 r"\(.*" + needle + r".*\); use a fresh --out or drop --resume"):
            check_resumable(path, cfg, tcfg)
    ctx = types.SimpleNamespace(tcfg=tcfg, setup=types.SimpleNamespace(fingerprint="fp"))
    monkeypatch.setattr(tr, "measure_ratio", lambda c: {"ratio": 7.0})
    for stored in ("[1, 2]", "null", "{not json", json.dumps({"fingerprint": "fp", "ratio": 5.0}),
                   json.dumps({"fingerprint": "fp", "gradient_seconds": 5.0})):  # this setup's, without a ratio
        (tmp_path / tr.COST_NAME).write_text(stored)
        cost = tr.baseline_cost(ctx, tmp_path, resume=True)
        assert cost["ratio"] == (5.0 if '"ratio"' in stored else 7.0), stored


def test_resume_of_another_setup_is_refused_naming_what_changed(tmp_path):
    """--resume against a checkpoint of a different setup stops before anything is drawn or
    compiled, naming the changed settings; the same setup passes; an evaluation-only change
    (not part of what a checkpoint continues) passes too."""
    from hydrojax import io
    from tuning.run import _training_config, check_resumable, setup_fingerprint

    cfg = hj.default_config()
    tcfg = load_tuning(preset="quick")
    cfg_t, backend = _training_config(cfg, tcfg)
    fp, described = setup_fingerprint(cfg_t, tcfg, backend)
    path = tmp_path / opt.CHECKPOINT_NAME
    io.save_npz(path, meta=np.asarray(json.dumps({"fingerprint": fp, "setup": described})))
    check_resumable(path, cfg, tcfg)
    check_resumable(path, cfg, load_tuning(overrides={"evaluation": {"n": 3}}, preset="quick"))
    check_resumable(tmp_path / "missing.npz", cfg, tcfg)  # nothing to resume: a fresh start
    lr = load_tuning(overrides={"optimizer": {"learning_rate": 0.5}}, preset="quick")
    with pytest.raises(hj.ConfigError, match=r"different tuning setup \(\[optimizer\] learning_rate: stored"):
        check_resumable(path, cfg, lr)
    with pytest.raises(hj.ConfigError, match=r"config \[scenario\] sigma_q"):
        check_resumable(path, cfg.with_values({"scenario": {"sigma_q": 1e-4}}), tcfg)
    # validation decides the best gains and the early stop: part of what a checkpoint continues
    with pytest.raises(hj.ConfigError, match=r"\[validation\] every: stored 2, now 3"):
        check_resumable(path, cfg, load_tuning(overrides={"validation": {"every": 3}}, preset="quick"))
    with pytest.raises(hj.ConfigError, match=r"\[tuning\] seed"):
        check_resumable(path, cfg, load_tuning(overrides={"tuning": {"seed": 12345}}, preset="quick"))
    # the baselines run after training, from their own budget: changing them resumes
    check_resumable(path, cfg, load_tuning(overrides={"baseline": {"methods": ["random"]}}, preset="quick"))
    # another device count moves the batch reductions' last bits: the resumed run would not
    # end as the uninterrupted one (it did, silently), so it is refused with the count to use
    import jax

    from tuning import run as tr
    here = len(jax.devices())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tr.jax, "devices", lambda *a: [None] * (here + 2))
        with pytest.raises(hj.ConfigError, match=rf"devices: stored cpu x{here}, now cpu x{here + 2}\); "
                                                 rf"resume it with --devices {here} \(or use a fresh --out"):
            check_resumable(path, cfg, tcfg)
    # with the capacity screen on, its window reaches the held-out horizon, which then
    # decides the training and validation realizations: [evaluation] duration is refused
    scr = load_tuning(overrides={"tuning": {"max_capacity_ratio": 0.9}}, preset="quick")
    spath = tmp_path / "screened.npz"
    cfg_s, backend = _training_config(cfg, scr)
    fp, described = setup_fingerprint(cfg_s, scr, backend)
    io.save_npz(spath, meta=np.asarray(json.dumps({"fingerprint": fp, "setup": described})))
    check_resumable(spath, cfg, load_tuning(overrides={"tuning": {"max_capacity_ratio": 0.9},
                                                       "evaluation": {"n": 3}}, preset="quick"))
    with pytest.raises(hj.ConfigError, match=r"capacity window \[s\]: stored \(1\.0, 2\.0\), now \(1\.0, 30\.0\)"):
        check_resumable(spath, cfg, load_tuning(overrides={"tuning": {"max_capacity_ratio": 0.9},
                                                           "evaluation": {"duration": 30.0}}, preset="quick"))


def test_a_distribution_file_is_kept_in_the_folder_and_its_content_is_part_of_the_setup(tmp_path, monkeypatch):
    """[tuning] distribution as a path relative to where the run started: the run's folder
    keeps a copy (distribution.toml) and its tuning.toml names that copy, so the regenerate
    line run in the folder finds the same distribution; a packaged name is kept as is.  The
    file's content, not only its path, is what a checkpoint continues: an edited file is
    refused on --resume, naming the distribution digest."""
    from types import SimpleNamespace

    from hydrojax import distributions as dd
    from hydrojax import io
    from tuning.run import _folder_inputs, _training_config, check_resumable, setup_fingerprint

    cfg = hj.default_config()
    start = tmp_path / "start"
    (start / "dist").mkdir(parents=True)
    text = ('[distribution]\nname = "mine"\n[plant.beta]\nlaw = "scale"\nlo = 0.8\nhi = 1.2\n')
    (start / "dist" / "mine.toml").write_text(text)
    monkeypatch.chdir(start)
    tcfg = load_tuning(overrides={"tuning": {"distribution": "dist/mine.toml"}}, preset="quick")
    out = tmp_path / "run"
    out.mkdir()
    kept = _folder_inputs(tcfg, SimpleNamespace(cfg=cfg), out)
    assert kept["tuning"]["distribution"] == "distribution.toml"
    assert {k: v for k, v in kept.to_dict().items() if k != "tuning"} == \
        {k: v for k, v in tcfg.to_dict().items() if k != "tuning"}
    (out / "tuning.toml").write_text(kept.to_toml())
    monkeypatch.chdir(out)  # where the regenerate line runs
    again = load_tuning(out / "tuning.toml")
    assert dd.load_distribution(again["tuning"]["distribution"], cfg).digest() == \
        dd.load_distribution(start / "dist" / "mine.toml", cfg).digest()
    packaged = load_tuning(preset="quick")
    assert _folder_inputs(packaged, SimpleNamespace(cfg=cfg), tmp_path / "p") is packaged
    assert not (tmp_path / "p").exists()
    # resume: the same file passes, the file edited is refused
    monkeypatch.chdir(start)
    cfg_t, backend = _training_config(cfg, tcfg)
    fp, described = setup_fingerprint(cfg_t, tcfg, backend)
    path = tmp_path / opt.CHECKPOINT_NAME
    io.save_npz(path, meta=np.asarray(json.dumps({"fingerprint": fp, "setup": described})))
    check_resumable(path, cfg, tcfg)
    (start / "dist" / "mine.toml").write_text(text.replace("hi = 1.2", "hi = 1.3"))
    with pytest.raises(hj.ConfigError, match=r"different tuning setup \(distribution digest: stored"):
        check_resumable(path, cfg, tcfg)


def test_validation_judges_gains_on_its_own_horizon_with_its_own_scales():
    """[validation] duration: the best gains (and early stopping, and the baselines'
    choice) are judged on the validation horizon, normalized there by Table 2."""
    from tuning import baselines as bl
    from tuning.run import build
    cfg = hj.default_config().with_values(Q0_ON_COMMAND)
    over = {"tuning": {"duration": 0.03, "startup": 0.01, "batch": 2, "iterations": 2, "keys": ["k1", "wo1"]},
            "validation": {"n": 2, "every": 1, "duration": 0.06, "patience": 0, "metric": "objective"},
            "evaluation": {"n": 0, "duration": 0.06}, "baseline": {"methods": []}}
    ctx = build(cfg, load_tuning(overrides=over))
    st = ctx.setup
    assert ctx.problem.cfg.n_steps == 300 and st.val_problem.cfg.n_steps == 600
    assert st.val_problem.spec.n_startup == ctx.problem.spec.n_startup == 100
    v = st.validate(ctx.theta0)
    assert v == dict(opt.validate(st.val_problem, ctx.theta0, st.params_v, st.keys_v, st.val_refs),
                     score=v["objective"])  # [validation] metric = "objective"
    # each normalizer is Table 2's own term on its horizon: the longer window's tracking differs
    assert not np.allclose(np.asarray(st.val_refs.track), np.asarray(st.refs.track), rtol=1e-3)
    assert v["objective"] != opt.validate(ctx.problem, ctx.theta0, st.params_v, st.keys_v, st.refs)["objective"]
    # the baselines choose with the same validation (candidate 0 = Table 2)
    r = bl.random_search(ctx.problem, ctx.theta0, 1, 1, st.draw_batch(0), st.refs,
                         lambda ths: [v["score"] for v in st.validate_many(ths, 2)], 0)
    assert r.best_val == v["objective"]
    # scored on the held-out metric instead: Table 2 = 1 + its failure and loss shares' penalties
    rms = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "metric": "rms_e1_late"}}))
    v2 = rms.setup.validate(rms.theta0)
    assert v2["score"] == pytest.approx(1.0 + 10.0 * (v2["failure_rate"] + v2["lost_rate"]), rel=1e-12)
    assert rms.setup.validate_start(rms.theta0) == v2  # the reference is iteration 0: not run again
    assert st.validate_start(ctx.theta0) == v  # without one, it is validated
    # duration 0 = the training horizon: no second problem; another horizon, another fingerprint
    same = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "duration": 0.0}}))
    assert same.setup.val_problem is None and same.setup.val_refs is None
    # ... scored on the held-out metric there, the normalizers' one pass is Table 2's validation
    one = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "duration": 0.0,
                                                                   "metric": "rms_e1_late"}}))
    so = one.setup
    assert so.val_ref == opt.validate(one.problem, one.theta0, so.params_v, so.keys_v, so.refs)
    assert so.validate_start(one.theta0)["score"] == pytest.approx(
        1.0 + 10.0 * (so.val_ref["failure_rate"] + so.val_ref["lost_rate"]), rel=1e-12)
    assert same.setup.fingerprint != st.fingerprint
    # [tuning] max_capacity_ratio: training and validation only on realizations the arm can
    # track, screened over [startup, longest horizon]; held-out realizations are not screened
    from hydrojax import capacity
    from tuning.realizations import within_capacity
    screened = load_tuning(overrides={**over, "tuning": {**over["tuning"], "max_capacity_ratio": 0.3}})
    sc = build(cfg, screened)
    window = (0.01, 0.06)
    for params in (sc.setup.params_v, sc.setup.draw_batch(0)[0], sc.setup.draw_batch(3)[0]):
        assert np.all(np.asarray(capacity.window_ratios(params.plant, params.scenario, "two_link", *window)) <= 0.3)
    idx = within_capacity(sc.dist, sc.cfg, sc.seeds["train"], 8, 0.3, *window)
    assert idx[-1] > 7  # some were screened out, so the test can tell
    want, _ = draw(sc.dist, sc.cfg, sc.seeds["train"], idx[6:8])
    np.testing.assert_array_equal(sc.setup.draw_batch(3)[0].plant.JL, want.plant.JL)
    assert sc.setup.fingerprint != st.fingerprint


def test_a_stratified_validation_draws_both_strata_and_keeps_the_training_path():
    """[validation] beyond_capacity = K of n: the validation realizations are the first n - K
    within force capacity over the validation's late window and the first K beyond it, each
    stratum weighted by its share; the training normalizers stay those of a plain
    validation of n - K (the same training path), and the score is 1 + penalties for Table 2."""
    from hydrojax import capacity
    from tuning.realizations import capacity_strata
    from tuning.run import build
    # a disturbance large enough that some realizations go beyond link 1's capacity early
    cfg = hj.default_config().with_values({**Q0_ON_COMMAND, "scenario": {"fd_amp": [350.0, 150.0]}})
    over = {"tuning": {"duration": 0.03, "startup": 0.01, "batch": 2, "iterations": 2, "keys": ["k1", "wo1"]},
            "validation": {"n": 2, "every": 1, "duration": 0.06, "patience": 0},
            "evaluation": {"n": 0, "duration": 0.06}, "baseline": {"methods": []}}
    plain = build(cfg, load_tuning(overrides=over))
    strat = build(cfg, load_tuning(overrides={**over, "validation": {**over["validation"], "n": 4,
                                                                     "beyond_capacity": 2}}))
    st = strat.setup
    idx, w, share = capacity_strata(strat.dist, strat.cfg, strat.seeds["validation"], 2, 2, 0.03, 0.06)
    assert 0 < share < 0.5
    np.testing.assert_array_equal(st.val_weights, w)
    r = np.asarray(capacity.window_ratios(st.params_v.plant, st.params_v.scenario, "two_link", 0.03, 0.06)).max(1)
    assert np.all(r[:2] <= 1) and np.all(r[2:] > 1)
    want, _ = draw(strat.dist, strat.cfg, strat.seeds["validation"], idx)
    np.testing.assert_array_equal(st.params_v.scenario.fd_amp, want.scenario.fd_amp)
    np.testing.assert_array_equal(st.params_v.plant.JL, want.plant.JL)
    for a, b in zip(jax.tree_util.tree_leaves(st.refs), jax.tree_util.tree_leaves(plain.setup.refs)):
        np.testing.assert_array_equal(a, b)  # the training objective is the plain run's
    v = st.validate(strat.theta0)
    assert v == dict(opt.validate(st.val_problem, strat.theta0, st.params_v, st.keys_v, st.val_refs, w),
                     score=v["score"])
    assert v["score"] == pytest.approx(1.0 + 10.0 * (v["failure_rate"] + v["lost_rate"]), rel=1e-12)
    assert v["rms_e1_late"] != opt.validate(st.val_problem, strat.theta0, st.params_v, st.keys_v,
                                            st.val_refs)["rms_e1_late"]  # the weights matter
    assert st.fingerprint != plain.setup.fingerprint


RESUME_CFG = hj.default_config().with_values(Q0_ON_COMMAND)
# The resumed run's setup; test_the_heldout_sweep_runs_in_the_evaluation_dtype builds it too, so
# that it reuses this run's compiled programs (the same Problem, make_problem) instead of its own.
_RESUME_SMALL = {"tuning": {"duration": T, "startup": 0.01, "batch": 2, "iterations": 2, "checkpoint_every": 1},
                 "validation": {"n": 2, "every": 1, "duration": 0.0, "patience": 0},
                 "evaluation": {"n": 4, "duration": 0.0, "chunk": 4, "dtype": "float32"}}


def _resume_tcfg(ratio):
    # [baseline] chunk 2: the random search's calls (round(2 x ratio) candidates x 2 realizations)
    # and its validation's (3 gain sets x 2) are all of 2 pairs, one compiled shape whatever the
    # measured ratio (with 4 they were calls of 4 and of 3: two compiles). The held-out sweeps
    # (float32, a program of their own) are 4 realizations in one call of 4.
    return load_tuning(overrides=dict(_RESUME_SMALL, baseline={"methods": ["random"], "cost_ratio": ratio,
                                                               "chunk": 2}), preset="quick")


def test_tune_resumed_after_a_crash_writes_the_files_of_an_uninterrupted_run(tmp_path, monkeypatch):
    """`hydrojax tune --resume` (the whole run, not only the training loop): a run that
    dies in its baseline, resumed, ends with the files of an uninterrupted run.  The
    baseline's budget is one gradient's cost in forward runs, timed after training: the
    measurement is kept in cost.json and the resumed run uses it rather than timing again
    (two timings differ, and so would the baseline's candidates); an uninterrupted run
    given that ratio as `[baseline] cost_ratio` writes the same files."""
    from tuning import run as tr

    cfg, tcfg = RESUME_CFG, _resume_tcfg
    real = tr.bl.random_search

    def crash(*a, **k):
        raise Crash

    monkeypatch.setattr(tr.bl, "random_search", crash)
    with pytest.raises(Crash):
        tr.tune(cfg, tcfg("measured"), tmp_path / "b", progress=False)
    kept = json.loads((tmp_path / "b" / tr.COST_NAME).read_text())
    assert kept["ratio"] > 0 and kept["source"] == "measured"
    monkeypatch.setattr(tr.bl, "random_search", real)
    resumed = tr.tune(cfg, tcfg("measured"), tmp_path / "b", resume=True, progress=False)
    assert resumed["cost"] == {k: v for k, v in kept.items() if k != "fingerprint"}  # not timed again
    # "a" first holds an earlier tune run's files that this one does not write or replaces
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / tr.COST_NAME).write_text(json.dumps(kept))
    (tmp_path / "a" / "tracking.npz").write_text("an earlier run's")
    (tmp_path / "a" / "notes.txt").write_text("mine")
    full = tr.tune(cfg, tcfg(kept["ratio"]), tmp_path / "a", progress=False)
    assert full["cost"]["source"] == "[baseline] cost_ratio" and full["cost"]["ratio"] == kept["ratio"]
    assert not (tmp_path / "a" / tr.COST_NAME).exists()  # nothing measured: the earlier run's cost.json is gone
    assert (tmp_path / "a" / "notes.txt").read_text() == "mine"  # not a tune file: left alone
    # the folder holds its inputs: they load back to this run's config and tuning table
    for d, t in (("a", tcfg(kept["ratio"])), ("b", tcfg("measured"))):
        assert hj.load_config(tmp_path / d / "start_config.toml").to_toml() == cfg.to_toml()
        assert load_tuning(tmp_path / d / "tuning.toml").to_dict() == t.to_dict()
        rec = np.load(tmp_path / d / "tracking.npz")  # what tracking.png draws
        assert rec["table2_e1"].shape == rec["tuned_e1"].shape and rec["table2_e1"].shape[1] == 2
        assert not np.array_equal(rec["table2_e1"], rec["tuned_e1"]) or full["best_iteration"] == 0
    devices = f" --devices {len(jax.devices())}" if jax.default_backend() == "cpu" else ""  # host devices only
    assert full["regenerate"] == f"hydrojax tune --config start_config.toml --tuning tuning.toml{devices} --out NEW_DIR"
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(
        ["notes.txt", "report.md"] + tr.report_files(tmp_path / "a", measured=False, heldout=True))
    assert full["budget"]["random search"]["n_forward"] == 2 * round(2 * kept["ratio"])  # iterations x ratio x batch

    def comparable(summary):
        s = without_timings({k: v for k, v in summary.items() if k != "cost"})
        s["tuning"]["baseline"].pop("cost_ratio")
        return s
    assert comparable(resumed) == comparable(full)
    a, b = np.load(tmp_path / "a" / "heldout.npz"), np.load(tmp_path / "b" / "heldout.npz")
    assert set(a.files) == set(b.files) and any(k.startswith("random_") for k in a.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise
    a, b = np.load(tmp_path / "a" / "tracking.npz"), np.load(tmp_path / "b" / "tracking.npz")
    assert set(a.files) == set(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for name in ("tuned_gains.toml", "tuned_config.toml"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    # tuned_gains.toml holds the gains (inside the box, what `hydrojax simulate --config` loads),
    # not theta = log(g / g0), which is ~0
    from tuning.space import make_space
    box = make_space(cfg, full["controller"], keys=list(full["tuned_gains"]))
    back = hj.load_config(tmp_path / "a" / "tuned_gains.toml").gains_for(full["controller"])
    for k, v in full["tuned_gains"].items():
        np.testing.assert_array_equal(np.asarray(back[k]), v, err_msg=k)
        assert np.all(box.lo[k] <= np.asarray(v)) and np.all(np.asarray(v) <= box.hi[k]), k
    rows = [without_timings(list(csv.DictReader(open(tmp_path / d / "history.csv")))) for d in "ab"]
    assert rows[0] == rows[1] and len(rows[0]) == 3  # Table 2 and two iterations
    with pytest.raises(hj.ConfigError, match=r"\[baseline\] cost_ratio = -1: expected \"measured\" or a number in \(0, 1000\]"):
        load_tuning(overrides={"baseline": {"cost_ratio": -1}})


def test_a_checkpoint_leaf_of_another_shape_is_one_error_line(tmp_path):
    """A checkpoint whose fingerprint matches but whose theta has another shape or fewer leaves
    (damaged or written by hand) is refused naming the leaf, not broadcast into the run or a
    traceback; leaves of another dtype are read in the run's."""
    o = opt.make_optimizer(opt.OptimizerConfig(), 4)
    theta, wrong = {"k1": np.zeros(2)}, {"k1": np.zeros(3)}
    st = {"theta": wrong, "opt_state": o.init(wrong), "best_theta": wrong, "iteration": 1, "fingerprint": "fp"}
    path = tmp_path / opt.CHECKPOINT_NAME
    opt._save_checkpoint(path, st)
    with pytest.raises(hj.ConfigError, match=r"--resume: .*checkpoint.npz is not a readable tune checkpoint "
                                             r"\(its theta leaf 0 has shape \(3,\), expected \(2,\)\)"):
        opt._load_checkpoint(path, {"theta": theta, "opt_state": o.init(theta), "best_theta": theta})
    # leaves of another dtype (float64 for a float32 run) are read in the run's own dtype
    f32 = {"k1": np.zeros(3, np.float32)}
    st = opt._load_checkpoint(path, {"theta": f32, "opt_state": o.init(f32), "best_theta": f32})
    assert [np.asarray(x).dtype for x in jax.tree_util.tree_leaves((st["theta"], st["best_theta"]))] == \
        [np.float32, np.float32]
    assert {np.asarray(x).dtype for x in jax.tree_util.tree_leaves(st["opt_state"])} == \
        {np.asarray(x).dtype for x in jax.tree_util.tree_leaves(o.init(f32))}
    # a theta of more leaves than the checkpoint holds: the first missing entry named, not a KeyError
    two = {"k1": np.zeros(3), "k2": np.zeros(1)}
    with pytest.raises(hj.ConfigError, match=r"not a readable tune checkpoint \(no 'theta/1' entry\)"):
        opt._load_checkpoint(path, {"theta": two, "opt_state": o.init(wrong), "best_theta": wrong})


def test_a_stratified_validation_on_the_training_horizon_scores_against_its_own_strata():
    """[validation] beyond_capacity with the validation on the training horizon ([validation]
    duration = 0): Table 2's reference validation (iteration 0, which rms_e1_late scores
    against) is the stratified, weighted one, not the normalizers' plain pass of n - K."""
    from tuning.run import build
    cfg = hj.default_config().with_values({**Q0_ON_COMMAND, "scenario": {"fd_amp": [350.0, 150.0]}})
    over = {"tuning": {"duration": 0.06, "startup": 0.01, "batch": 2, "iterations": 2, "keys": ["k1", "wo1"]},
            "validation": {"n": 4, "beyond_capacity": 2, "every": 1, "duration": 0.0, "patience": 0},
            "evaluation": {"n": 0, "duration": 0.0}, "baseline": {"methods": []}}
    ctx = build(cfg, load_tuning(overrides=over))
    st = ctx.setup
    assert st.val_problem is None and st.val_weights is not None
    assert st.val_ref == opt.validate(ctx.problem, ctx.theta0, st.params_v, st.keys_v, st.refs, st.val_weights)
    v = st.validate(ctx.theta0)
    assert st.validate_start(ctx.theta0)["score"] == v["score"] == pytest.approx(
        1.0 + 10.0 * (v["failure_rate"] + v["lost_rate"]), rel=1e-12)


def test_report_files_name_only_what_this_run_wrote(tmp_path):
    """report.md's Files and the final cleanup's keep list: no cost.json after a fixed
    [baseline] cost_ratio, no held-out files after [evaluation] n = 0 (an earlier run's left
    in the folder are not this run's), nothing that is not there."""
    from tuning import run as tr
    for f in tr.RESULT_FILES:
        (tmp_path / f).write_text("an earlier run's")
    assert tr.report_files(tmp_path, measured=True, heldout=True) == list(tr.RESULT_FILES)
    assert tr.report_files(tmp_path, measured=False, heldout=True) == [f for f in tr.RESULT_FILES
                                                                       if f != tr.COST_NAME]
    assert tr.report_files(tmp_path, measured=True, heldout=False) == [
        f for f in tr.RESULT_FILES if f not in ("heldout.npz", "cdf_rms_e1_late.png")]
    (tmp_path / opt.CHECKPOINT_NAME).unlink()
    assert opt.CHECKPOINT_NAME not in tr.report_files(tmp_path, measured=True, heldout=True)


def test_the_heldout_sweep_runs_in_the_evaluation_dtype():
    """[evaluation] dtype = "float32": the held-out metrics are a float32 sweep of the
    realizations drawn, and capacity-screened, in the training's float64."""
    from tuning.run import _stats_and_metrics, build
    # the resume test's setup: after it (the file's order) its float64 training and float32 sweep
    # programs are compiled already (4 realizations in one call of 4, as each of its held-out sweeps)
    tcfg = _resume_tcfg("measured")
    assert tcfg["evaluation"]["dtype"] == "float32"
    ctx = build(RESUME_CFG, tcfg)
    assert ctx.cfg.sim["dtype"] == "float64"
    n = tcfg["evaluation"]["n"]
    params_h, _, metrics, _, ratio = _stats_and_metrics(ctx, {"Table 2": ctx.theta0}, n, ctx.problem, None)
    assert np.asarray(params_h.plant.beta).dtype == ratio.dtype == np.float64
    m = metrics["Table 2"]
    assert m["rms_e1_late"].dtype == m["sat_fraction"].dtype == m["max_abs_e1"].dtype == np.float32


def test_the_start_up_window_is_the_whole_step_count_of_startup(monkeypatch):
    """[tuning] startup = 0.3 s at dt = 1e-4 s is 3000 steps, though 0.3 / 1e-4 is
    2999.9999999999995 in floating point: the objective's window starts at step 3000, not one
    step early."""
    from tuning import run as tr
    seen = {}

    def problem(cfg, controller, space, spec, **kw):
        seen["spec"] = spec
        raise Crash  # nothing past the objective is needed

    monkeypatch.setattr(tr, "make_problem", problem)
    assert 0.3 / 1e-4 < 3000
    with pytest.raises(Crash):
        tr.build(hj.default_config(), load_tuning(overrides={"tuning": {"duration": 0.5, "startup": 0.3}},
                                                   preset="quick"))
    assert (seen["spec"].n_startup, seen["spec"].n_steps) == (3000, 5000)


def test_a_problem_on_another_horizon_averages_its_terms_over_that_horizon():
    """horizon_problem (the validation and held-out horizons): the objective's time averages are
    over the new horizon's own steps and window (a fixed [objective] ref_scale compares them
    with a mean square error), so an error of 1 rad at every step of the window gives a
    tracking term of 1, whatever the training horizon."""
    import jax.numpy as jnp

    from tuning import objective as ob
    from tuning.problem import make_problem
    from tuning.run import horizon_problem
    from tuning.space import make_space
    cfg = hj.default_config().with_sim(duration=0.03)
    spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=100, joint_weights=(1.0, 1.0))
    prob = make_problem(cfg, "C1", make_space(cfg, "C1", ["k1"]), spec)
    assert horizon_problem(prob, 0.03) is prob
    for duration, steps in ((0.06, 600), (0.02, 200)):
        other = horizon_problem(prob, duration)
        assert (other.cfg.n_steps, other.spec.n_steps, other.spec.n_startup) == (steps, steps, 100)
        win = steps - 100
        acc = ob.init_acc(2, jnp.float64)._replace(track=jnp.full(2, float(win)), sat=jnp.full(2, float(steps)))
        raw = ob.raw_terms(other.spec, acc)
        np.testing.assert_allclose(raw["track"], 1.0, rtol=1e-15)
        np.testing.assert_allclose(raw["sat"], 1.0, rtol=1e-15)


def test_build_hands_every_tuning_setting_to_the_objective_the_problem_and_the_loop(monkeypatch):
    """build: the [objective] weights, threshold and grad_mode reach the problem, ref_scale and
    sat_ref the reference scales, and the [validation] / [tuning] / [optimizer] settings the
    training loop's setup (the normalizers' pass and the setup itself are recorded here:
    nothing is compiled)."""
    import types

    from tuning import run as tr
    seen = {}
    real_problem = tr.make_problem

    def problem(cfg, controller, space, spec, **kw):
        seen["spec"], seen["kw"] = spec, kw
        return real_problem(cfg, controller, space, spec, **kw)

    def refs(prob, theta0, params_v, keys_v, track_scale=None, sat_ref=None):
        seen["refs"] = (track_scale, sat_ref)
        return "refs"

    monkeypatch.setattr(tr, "make_problem", problem)
    monkeypatch.setattr(tr, "auto_refs", refs)
    monkeypatch.setattr(tr, "TrainSetup", lambda **kw: types.SimpleNamespace(**kw))
    over = {"tuning": {"duration": 0.03, "startup": 0.01, "batch": 2, "iterations": 7, "checkpoint_every": 3,
                       "grad_mode": "forward", "keys": ["k1", "wo1"]},
            "objective": {"lambda_effort": 0.2, "lambda_chatter": 0.3, "lost_threshold": 0.4, "sat_ref": 0.5,
                          "ref_scale": [1e-3, 2e-3], "fail_penalty": 7.0},
            "optimizer": {"clip_norm": 0.7, "realization_clip": 2.0, "b2": 0.99},
            "validation": {"n": 2, "every": 2, "duration": 0.0, "patience": 3, "min_delta": 0.05,
                           "metric": "objective"},
            "evaluation": {"n": 0, "duration": 0.0}, "baseline": {"methods": []}}
    ctx = tr.build(hj.default_config().with_values(Q0_ON_COMMAND), load_tuning(overrides=over))
    spec = seen["spec"]
    assert (spec.lambda_effort, spec.lambda_chatter, spec.lost_threshold, spec.fail_penalty) == (0.2, 0.3, 0.4, 7.0)
    assert seen["kw"]["grad_mode"] == "forward" and ctx.problem.grad_mode == "forward"
    np.testing.assert_array_equal(seen["refs"][0], [1e-3, 2e-3])
    assert seen["refs"][1] == 0.5
    st = ctx.setup
    assert (st.iterations, st.val_every, st.patience, st.min_delta, st.checkpoint_every) == (7, 2, 3, 0.05, 3)
    assert st.optimizer == opt.OptimizerConfig(clip_norm=0.7, realization_clip=2.0, b2=0.99)
    assert st.refs == "refs" and st.val_metric == "objective" and st.val_ref is None
    # iteration i's batch is training realizations 2i, 2i + 1, beyond the 7 iterations too (a baseline's)
    seed = ctx.seeds["train"]
    for i in (0, 6, 9, 3):
        got, want = st.draw_batch(i), draw(ctx.dist, ctx.cfg, seed, [2 * i, 2 * i + 1], "C1")
        np.testing.assert_array_equal(got[1], want[1], err_msg=str(i))
        np.testing.assert_array_equal(got[0].plant.JL, want[0].plant.JL, err_msg=str(i))
    # the validation realizations are the first n of the validation stream (its own seed), not
    # training realizations
    assert ctx.seeds["validation"] != seed
    want_v = draw(ctx.dist, ctx.cfg, ctx.seeds["validation"], [0, 1], "C1")
    np.testing.assert_array_equal(st.keys_v, want_v[1])
    np.testing.assert_array_equal(st.params_v.plant.JL, want_v[0].plant.JL)
    assert not np.array_equal(st.keys_v, st.draw_batch(0)[1])


def test_a_horizon_shorter_than_the_start_up_keeps_two_steps_in_the_window():
    """horizon_problem on a horizon of no more steps than the start-up window: the window is
    cut to leave two steps (the chatter term's difference needs them), not left past the end."""
    from tuning import objective as ob
    from tuning.problem import make_problem
    from tuning.run import horizon_problem
    from tuning.space import make_space
    cfg = hj.default_config().with_sim(duration=0.03)
    spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=100, joint_weights=(1.0, 1.0))
    prob = make_problem(cfg, "C1", make_space(cfg, "C1", ["k1"]), spec)
    other = horizon_problem(prob, 0.005)
    assert (other.cfg.n_steps, other.spec.n_steps, other.spec.n_startup) == (50, 50, 48)


def test_a_ref_scale_of_more_values_than_the_arm_has_joints_is_refused():
    """[objective] ref_scale takes 1 value or one per joint: two values for the one-link arm, or
    three for the 2-DOF arm, are refused before anything is built."""
    from tuning.run import build
    cases = ((hj.default_config().with_sim(arm="one_link"), [1.0], [1e-3, 2e-3],
              r"\[0\.001, 0\.002\]: expected 1 value \(the arm has 1 joint\)$"),
             (hj.default_config(), [1.0, 1.0], [1e-3, 2e-3, 3e-3],
              r"\[0\.001, 0\.002, 0\.003\]: expected 1 value or 2, one per joint$"))
    for cfg, weights, scale, msg in cases:
        tcfg = load_tuning(overrides={"objective": {"joint_weights": weights, "ref_scale": scale}}, preset="quick")
        with pytest.raises(hj.ConfigError, match=r"^\[objective\] ref_scale = " + msg):
            build(cfg, tcfg)


def test_the_training_config_takes_the_distributions_noise(tmp_path):
    """A distribution whose [noise] is off trains (and validates) without sensor noise though
    the --config has it on: the training config's [sim] noise is the distribution's."""
    from tuning.run import _training_config
    path = tmp_path / "quiet.toml"
    path.write_text('[distribution]\nname = "quiet"\n[noise]\nenabled = false\n[plant.beta]\nlaw = "scale"\n'
                    'lo = 0.8\nhi = 1.2\n')
    cfg = hj.default_config()
    assert cfg.sim["noise"]
    cfg_t, backend = _training_config(cfg, load_tuning(overrides={"tuning": {"distribution": str(path)}},
                                                        preset="quick"))
    assert backend == "hydrojax.distributions" and cfg_t.sim["noise"] is False
    cfg_t, _ = _training_config(cfg, load_tuning(preset="quick"))
    assert cfg_t.sim["noise"] is True
