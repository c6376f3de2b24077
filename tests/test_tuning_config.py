"""Tuning configs (tuning.config): errors naming the key, the preset files.
"""
from __future__ import annotations

import numpy as np
import pytest

import hydrojax as hj
from tuning.config import load_tuning


def test_tuning_config_errors_name_the_key():
    with pytest.raises(hj.ConfigError, match=r"\[tuning\] batch"):
        load_tuning(overrides={"tuning": {"batch": 0}})
    with pytest.raises(hj.ConfigError, match=r"unknown key \[objective\] lambda"):
        load_tuning(overrides={"objective": {"lambda": 1.0}})
    with pytest.raises(hj.ConfigError, match=r"startup"):
        load_tuning(overrides={"tuning": {"duration": 1.0, "startup": 1.0}})
    with pytest.raises(hj.ConfigError, match=r"aggregate"):
        load_tuning(overrides={"objective": {"aggregate": "max"}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] duration = 0.5 s must be 0 .* longer than "
                                             r"\[tuning\] startup = 1.0 s"):
        load_tuning(overrides={"validation": {"duration": 0.5}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] duration = -1.*>= 0"):
        load_tuning(overrides={"validation": {"duration": -1.0}})
    with pytest.raises(hj.ConfigError, match=r"\[evaluation\] dtype = 'float16'; allowed: float32, float64, training"):
        load_tuning(overrides={"evaluation": {"dtype": "float16"}})
    # a stratified validation: some of n beyond capacity, scored on the late RMS, not screened out
    with pytest.raises(hj.ConfigError, match=r"\[validation\] beyond_capacity = 8: must be below \[validation\] n = 8"):
        load_tuning(overrides={"validation": {"beyond_capacity": 8}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] beyond_capacity = 2 needs \[validation\] metric = "
                                             r"\"rms_e1_late\" .*not 'objective'"):
        load_tuning(overrides={"validation": {"beyond_capacity": 2, "metric": "objective"}})
    with pytest.raises(hj.ConfigError, match=r"\[validation\] beyond_capacity = 2 needs \[tuning\] "
                                             r"max_capacity_ratio = 0"):
        load_tuning(overrides={"validation": {"beyond_capacity": 2}, "tuning": {"max_capacity_ratio": 0.9}})
    stratified = load_tuning(overrides={"validation": {"n": 24, "beyond_capacity": 16}})
    assert stratified["validation"]["beyond_capacity"] == 16
    cfg32 = hj.default_config().with_sim(dtype="float32")
    assert load_tuning().eval_dtype(hj.default_config()) == "float32"  # the default run's held-out sweep
    assert load_tuning(overrides={"evaluation": {"dtype": "training"}}).eval_dtype(cfg32) == "float32"
    assert load_tuning(overrides={"evaluation": {"dtype": "training"}}).eval_dtype(hj.default_config()) == "float64"
    quick = load_tuning(preset="quick")
    assert quick["tuning"]["duration"] < 5 and quick["evaluation"]["n"] >= 256
    assert quick.val_duration() == quick["tuning"]["duration"]  # 0 = the training horizon
    assert load_tuning().val_duration() == 20.0


def test_default_preset_file_is_the_defaults_table():
    """tuning/configs/default.toml is DEFAULTS written out (what the README and
    `hydrojax tune` with no options run): every key, every value, nothing more."""
    import tomllib

    from tuning.config import DEFAULTS, preset_path
    written = tomllib.loads(preset_path("default").read_text())
    assert written == {s: dict(v) for s, v in DEFAULTS.items()}
    # the default run trains on short horizons and judges on the paper's 20 s
    assert written["tuning"]["duration"] < written["evaluation"]["duration"] == 20.0


def test_cheap_encoder_is_a_named_config():
    from importlib import resources
    path = resources.files("hydrojax").joinpath("data", "cheap_encoder.toml")
    cfg = hj.load_config(str(path))
    assert np.all(cfg.scenario["sigma_q"] == 1e-4)
    d = hj.default_config()
    for sec in ("plant", "nominal", "gains"):
        for k, v in getattr(d, sec).items():
            np.testing.assert_array_equal(getattr(cfg, sec)[k], v)
    # its tuning run reads, with the options its README numbers came from
    from pathlib import Path
    t = load_tuning(Path(__file__).resolve().parents[1] / "tuning" / "configs" / "cheap_encoder.toml")
    assert (t["tuning"]["max_capacity_ratio"], t["objective"]["transform"], t["optimizer"]["realization_clip"],
            t["validation"]["metric"]) == (0.9, "logratio", 2.0, "rms_e1_late")


def test_positive_and_ordered_tuning_values_refuse_their_boundary():
    """learning_rate, clip_norm, sat_scale and duration must be > 0 (0 refused); cem_elite
    must be smaller than cem_population (equal refused)."""
    for sec, key in (("optimizer", "learning_rate"), ("optimizer", "clip_norm"), ("objective", "sat_scale"),
                     ("tuning", "duration")):
        with pytest.raises(hj.ConfigError, match=rf"\[{sec}\] {key} = 0: must be > 0"):
            load_tuning(overrides={sec: {key: 0}})
    with pytest.raises(hj.ConfigError, match=r"\[baseline\] cem_elite = 4 must be smaller than cem_population = 4"):
        load_tuning(overrides={"baseline": {"cem_elite": 4, "cem_population": 4}})
    t = load_tuning(overrides={"baseline": {"cem_elite": 3, "cem_population": 4},
                               "optimizer": {"learning_rate": 1e-6}})
    assert t["baseline"]["cem_elite"] == 3 and t["optimizer"]["learning_rate"] == 1e-6


# -- values refused on their own (load_tuning) ---------------------------------------------
from tuning.config import _INT, _NONNEG, _POS, SEED_LIMIT, SEED_OFFSETS, SEED_SPAN  # noqa: E402

_FLOAT_KEYS = sorted(_POS | _NONNEG)


@pytest.mark.parametrize("sec, key", _FLOAT_KEYS)
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf"), "1.0", True, [1.0]])
def test_a_number_key_refuses_nan_inf_strings_and_bools(sec, key, bad):
    bound = "> 0" if (sec, key) in _POS else ">= 0"
    with pytest.raises(hj.ConfigError, match=rf"^\[{sec}\] {key} = .*: expected a finite number {bound}$"):
        load_tuning(overrides={sec: {key: bad}})


@pytest.mark.parametrize("sec, key", sorted(_INT))
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "4", True, 2.5])
def test_a_whole_number_key_refuses_nan_inf_strings_bools_and_fractions(sec, key, bad):
    with pytest.raises(hj.ConfigError, match=rf"^\[{sec}\] {key} = .*: expected a whole number (>= |in \[)"):
        load_tuning(overrides={sec: {key: bad}})


def test_the_seed_is_limited_so_that_every_derived_seed_stays_below_2_31():
    """[tuning] seed (and --seed) in [0, SEED_LIMIT): the validation, held-out and baseline
    streams add their offsets (CEM one more), and every one must stay a 31-bit seed as
    [sim] seed does (the fallback's PRNGKey(int32) and distributions' uint32 keys)."""
    assert SEED_SPAN == max(SEED_OFFSETS.values()) + 1 and SEED_LIMIT == 2 ** 31 - SEED_SPAN
    top = load_tuning(overrides={"tuning": {"seed": SEED_LIMIT - 1}}).seeds()
    assert top["train"] == SEED_LIMIT - 1
    assert max(top.values()) + 1 == 2 ** 31 - 1  # CEM's seed (baseline + 1): the largest 31-bit seed
    assert load_tuning(overrides={"tuning": {"seed": 7}}).seeds() == {
        "train": 7, "validation": 100_010, "heldout": 200_010, "baseline": 300_014}  # unchanged streams
    for bad in (SEED_LIMIT, 2 ** 31 - 1, 2 ** 32 - 296, 99999999999, -1):
        with pytest.raises(hj.ConfigError, match=rf"^\[tuning\] seed = {bad}: expected a whole number in "
                                                 rf"\[0, {SEED_LIMIT}\)"):
            load_tuning(overrides={"tuning": {"seed": bad}})


@pytest.mark.parametrize("bad", [[float("inf"), 1.0], [float("nan"), 1.0], [-1.0, 1.0], [0, 0], [], [True, 1.0],
                                 ["1", 1.0], [1e308, 1e308], 1.0])
def test_joint_weights_must_be_finite_nonnegative_and_not_all_zero(bad):
    """The tracking term is sum_j w_j f_j / sum_j w_j: an infinite weight (or sum) gives NaN
    and all-zero 0/0, so every update of the run would be dropped."""
    with pytest.raises(hj.ConfigError, match=r"^\[objective\] joint_weights = .*: expected a list of finite "
                                             r"numbers >= 0 .*at least one > 0"):
        load_tuning(overrides={"objective": {"joint_weights": bad}})
    assert load_tuning(overrides={"objective": {"joint_weights": [0, 2]}})["objective"]["joint_weights"] == [0, 2]


@pytest.mark.parametrize("key, bad", [("ref_scale", float("inf")), ("ref_scale", float("nan")), ("ref_scale", 0.0),
                                      ("ref_scale", -1e-3), ("ref_scale", [1e-3, float("inf")]), ("ref_scale", []),
                                      ("ref_scale", "1e-3"), ("ref_scale", True), ("sat_ref", float("inf")),
                                      ("sat_ref", 0.0), ("sat_ref", [1.0]), ("sat_ref", "big")])
def test_ref_scale_and_sat_ref_are_auto_or_finite_positive(key, bad):
    with pytest.raises(hj.ConfigError, match=rf"^\[objective\] {key} = .*: expected \"auto\" or a finite number > 0"):
        load_tuning(overrides={"objective": {key: bad}})
    assert load_tuning(overrides={"objective": {"ref_scale": [1e-3, 2e-3], "sat_ref": 0.5}})


@pytest.mark.parametrize("sec, key, bad, needle", [
    ("optimizer", "b1", False, r"\[optimizer\] b1 = False: must be a number in \[0, 1\)"),
    ("optimizer", "b2", float("nan"), r"\[optimizer\] b2 = nan: must be a number in \[0, 1\)"),
    ("optimizer", "b2", 1.0, r"\[optimizer\] b2 = 1.0: must be a number in \[0, 1\)"),  # Adam's 0 / 0
    ("optimizer", "final_fraction", 1.5, r"\[optimizer\] final_fraction = 1.5: must be in \[0, 1\]"),
    ("objective", "alpha", float("nan"), r"\[objective\] alpha = nan: must be a number in \(0, 1\]"),
    ("baseline", "cem_init_std", float("inf"), r"\[baseline\] cem_init_std = inf: must be a finite number > 0"),
    ("baseline", "cem_init_std", True, r"\[baseline\] cem_init_std = True: must be a finite number > 0"),
    ("baseline", "cost_ratio", float("inf"), r"\[baseline\] cost_ratio = inf: expected \"measured\" or a number "
                                             r"in \(0, 1000\]"),
    ("baseline", "cost_ratio", 1e12, r"\[baseline\] cost_ratio = 1000000000000.0: expected \"measured\" or a number in "
                                     r"\(0, 1000\] .* iterations x batch x cost_ratio"),
    ("evaluation", "duration", 0.5, r"\[evaluation\] duration = 0.5 s must be 0 \(the training duration\) or "
                                    r"longer than \[tuning\] startup = 1.0 s"),
])
def test_ranged_keys_refuse_what_is_outside_their_range(sec, key, bad, needle):
    with pytest.raises(hj.ConfigError, match="^" + needle):
        load_tuning(overrides={sec: {key: bad}})


@pytest.mark.parametrize("bounds, factors, needle", [
    ({"k1": ["10", "2000"]}, None, r"\[bounds\] k1 = \['10', '2000'\]: each bound must be a number"),
    ({"k1": [True, 2000.0]}, None, r"\[bounds\] k1 = \[True, 2000.0\]: each bound must be a number"),
    ({"k1": [[10.0, 10.0], [2000.0, "x"]]}, None, r"\[bounds\] k1 = .*: each bound must be a number"),
    (None, {"other_factor": "10"}, r"\[bounds\] other_factor = '10': must be a finite number >= 1"),
    (None, {"other_factor": True}, r"\[bounds\] other_factor = True: must be a finite number >= 1"),
    (None, {"other_factor": float("inf")}, r"\[bounds\] other_factor = inf: must be a finite number >= 1"),
])
def test_bounds_refuse_strings_and_bools_where_numbers_go(bounds, factors, needle):
    """[bounds] is read by tuning.space.make_space (numpy would read "10" and true as numbers)."""
    from tuning.space import make_space
    with pytest.raises(hj.ConfigError, match="^" + needle):
        make_space(hj.default_config(), "C1", ["k1"], bounds, factors)
    assert make_space(hj.default_config(), "C1", ["k1"], {"k1": [10, 2000.0]}).lo["k1"].tolist() == [10.0, 10.0]


# -- values refused against the simulation config (check_against; build, before compiling) ----
_SHORT = {"tuning": {"duration": 0.2, "startup": 0.1}}


@pytest.mark.parametrize("sec", ["evaluation", "validation", "tuning"])
def test_horizons_must_be_whole_numbers_of_steps_named_by_their_key(sec, monkeypatch):
    """A horizon 0.20005 s at dt = 1e-4 (2000.5 steps) is refused by build, naming the tuning
    key (not [sim] duration), before any realization is drawn or anything compiled."""
    from tuning import run as tr
    over = {s: dict(v) for s, v in _SHORT.items()}
    over.setdefault(sec, {})["duration"] = 0.20005
    tcfg = load_tuning(overrides=over)  # alone it is fine: whole steps depend on [sim] dt
    cfg = hj.default_config()

    def no_draw(*a, **k):
        raise AssertionError("drew realizations before refusing the horizon")

    monkeypatch.setattr(tr, "draw", no_draw)
    monkeypatch.setattr(tr, "make_problem", no_draw)
    needle = (rf"^\[{sec}\] duration = 0.20005 s is not a whole number of steps of \[sim\] dt = 0.0001 s "
              r"\(2000.5 steps\); expected a multiple of dt")
    with pytest.raises(hj.ConfigError, match=needle):
        tr.build(cfg, tcfg)
    # a dt it is a whole number of steps of is accepted
    load_tuning(overrides=over).check_against(cfg.with_sim(dt=5e-5))
    with pytest.raises(hj.ConfigError, match=needle.replace("0.0001", "0.0002").replace("2000.5", "1000.25")):
        tcfg.check_against(cfg.with_sim(dt=2e-4))


def test_the_training_window_and_block_fit_the_training_horizon():
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError, match=r"^\[tuning\] startup = 0.1 s leaves 1 of the 1001 steps of \[tuning\] "
                                             r"duration = 0.1001 s .*at least 2 are needed"):
        load_tuning(overrides={"tuning": {"duration": 0.1001, "startup": 0.1}}).check_against(cfg)
    load_tuning(overrides={"tuning": {"duration": 0.1002, "startup": 0.1}}).check_against(cfg)
    with pytest.raises(hj.ConfigError, match=r"^\[tuning\] block = 40001: expected 0 \(about sqrt\(N\)\) or a whole "
                                             r"number in \[1, 40000\]"):
        load_tuning(overrides={"tuning": {"block": 40001}}).check_against(cfg)
    load_tuning(overrides={"tuning": {"block": 40000}}).check_against(cfg)
    # past the int32 step counter, named as the tuning horizon it is
    for sec in ("tuning", "validation", "evaluation"):
        with pytest.raises(hj.ConfigError, match=rf"^\[{sec}\] duration = 1e\+300 s is 1e\+304 steps .*2147483647"):
            load_tuning(overrides={sec: {"duration": 1e300}}).check_against(cfg)


def test_objective_numbers_must_fit_the_sim_dtype():
    """ref_scale is squared into the tracking normalizer, in the training dtype: 1e20 rad is
    fine in float64, inf (a division by inf) in float32; the same for weights and sat_ref."""
    c64, c32 = hj.default_config(), hj.default_config().with_sim(dtype="float32")
    big = load_tuning(overrides={"objective": {"ref_scale": 1e20}})
    big.check_against(c64)
    with pytest.raises(hj.ConfigError, match=r"^\[objective\] ref_scale = 1e\+20: in \[sim\] dtype = float32 expected "
                                             r"values in \[1.08e-19, 1.84e\+19\] rad"):
        big.check_against(c32)
    with pytest.raises(hj.ConfigError, match=r"^\[objective\] joint_weights = \[3e\+38, 3e\+38\]: in \[sim\] dtype = "
                                             r"float32"):
        load_tuning(overrides={"objective": {"joint_weights": [3e38, 3e38]}}).check_against(c32)
    with pytest.raises(hj.ConfigError, match=r"^\[objective\] sat_ref = 1e\+39: in \[sim\] dtype = float32"):
        load_tuning(overrides={"objective": {"sat_ref": 1e39}}).check_against(c32)
    load_tuning(overrides={"objective": {"joint_weights": [1e38, 1e38], "sat_ref": 1e38}}).check_against(c32)


def test_a_startup_window_between_steps_is_refused_not_rounded():
    cfg = hj.default_config()
    tc = load_tuning(overrides={"tuning": {"duration": 0.2, "startup": 0.10005}})
    with pytest.raises(hj.ConfigError, match=r"\[tuning\] startup = 0.10005 s is not a whole number of steps"):
        tc.check_against(cfg)
    load_tuning(overrides={"tuning": {"duration": 0.2, "startup": 0.1}}).check_against(cfg)
    load_tuning(overrides={"tuning": {"duration": 0.2, "startup": 0.0}}).check_against(cfg)


def test_every_objective_key_reaches_the_objective_spec(monkeypatch):
    """tuning.run.build passes each [objective] key to ObjectiveSpec (none silently left at its
    default); stopped at make_problem, so nothing is drawn or compiled."""
    from tuning import run as tr

    class Stop(Exception):
        pass

    seen = {}

    def make_problem(cfg, controller, space, spec, **kw):
        seen["spec"] = spec
        raise Stop

    monkeypatch.setattr(tr, "make_problem", make_problem)
    ob = {"aggregate": "cvar", "alpha": 0.5, "joint_weights": [2.0, 1.0], "lambda_sat": 0.3, "sat_scale": 2.5,
          "lambda_effort": 0.2, "lambda_chatter": 0.1, "fail_penalty": 7.0, "lost_threshold": 0.7,
          "transform": "logratio"}
    with pytest.raises(Stop):
        tr.build(hj.default_config(), load_tuning(overrides={"objective": ob, "tuning": {"duration": 0.05,
                                                                                        "startup": 0.01}}))
    spec = seen["spec"]
    for k, v in ob.items():
        assert getattr(spec, k) == (tuple(v) if isinstance(v, list) else v), k
    assert spec.n_startup == 100 and spec.n_steps == 500


@pytest.mark.parametrize("over, needle", [
    ({"tuning": {"keys": ["k9"]}}, r"\[tuning\] keys: 'k9' is not a gain"),
    ({"bounds": {"k1": [2000.0, 10.0]}}, r"\[bounds\] k1 .*need lo < hi"),
    ({"objective": {"joint_weights": [1.0, 1.0, 1.0]}}, r"\[objective\] joint_weights has 3 values"),
])
def test_tuning_input_errors_come_before_the_initial_state_is_evaluated(monkeypatch, over, needle):
    """The initial-state check runs the plant through JAX ops (compiled on first use, seconds
    on 2 cores): a bad tuned key, bound or weight is refused before it."""
    from hydrojax.config import Config
    from tuning.run import build

    def boom(*a, **k):
        raise AssertionError("evaluated the initial state before validating the tuning inputs")

    monkeypatch.setattr(Config, "check_initial_state", boom)
    with pytest.raises(hj.ConfigError, match=needle):
        build(hj.default_config(), load_tuning(overrides=over))
