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
    ("objective", "alpha", True, r"\[objective\] alpha = True: must be a number in \(0, 1\]"),  # not 1.0
    ("baseline", "methods", "", r"\[baseline\] methods = '': a list of \"random\", \"cem\""),
    ("baseline", "methods", {"random": 1}, r"\[baseline\] methods = \{'random': 1\}: a list of"),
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


# --- boundaries, normalization and layering (pinned by a mutation audit)
def test_counts_boundaries_validation_needs_one_evaluation_may_have_none():
    """[validation] n >= 1 (a validation of nothing selects nothing); [evaluation] n >= 0
    (0 = no held-out sweep)."""
    with pytest.raises(hj.ConfigError, match=r"^\[validation\] n = 0: expected a whole number >= 1$"):
        load_tuning(overrides={"validation": {"n": 0}})
    assert load_tuning(overrides={"evaluation": {"n": 0}})["evaluation"]["n"] == 0
    with pytest.raises(hj.ConfigError, match=r"^\[evaluation\] n = -1: expected a whole number >= 0$"):
        load_tuning(overrides={"evaluation": {"n": -1}})


def test_numbers_are_normalized_to_int_and_float():
    """A whole number written 4.0 reads as the int 4, a float key written 2 as 2.0 (and the TOML
    written back says so)."""
    t = load_tuning(overrides={"tuning": {"batch": 4.0, "iterations": 6.0, "duration": 2, "startup": 1},
                               "objective": {"lambda_sat": 0}})
    for key, want, typ in (("batch", 4, int), ("iterations", 6, int), ("duration", 2.0, float),
                           ("startup", 1.0, float)):
        assert type(t["tuning"][key]) is typ and t["tuning"][key] == want, key
    assert type(t["objective"]["lambda_sat"]) is float
    text = t.to_toml()
    assert "batch = 4\n" in text and "duration = 2.0\n" in text


@pytest.mark.parametrize("sec, key", [("tuning", "startup"), ("tuning", "max_capacity_ratio"),
                                      ("objective", "lambda_sat"), ("objective", "lambda_effort"),
                                      ("objective", "lambda_chatter"), ("objective", "fail_penalty"),
                                      ("objective", "lost_threshold"), ("optimizer", "final_fraction"),
                                      ("optimizer", "realization_clip"), ("validation", "min_delta"),
                                      ("validation", "duration"), ("evaluation", "duration")])
def test_each_nonnegative_key_refuses_a_negative_value(sec, key):
    """Written out (not read from _NONNEG, so a key dropped from that set is noticed)."""
    with pytest.raises(hj.ConfigError, match=rf"^\[{sec}\] {key} = -1.0: must be >= 0$"):
        load_tuning(overrides={sec: {key: -1.0}})


def test_range_boundaries_inside_are_accepted_outside_refused():
    # a held-out / validation horizon equal to the start-up window leaves nothing to score
    with pytest.raises(hj.ConfigError, match=r"^\[validation\] duration = 1.0 s must be 0"):
        load_tuning(overrides={"validation": {"duration": 1.0}})
    with pytest.raises(hj.ConfigError, match=r"^\[evaluation\] duration = 1.0 s must be 0"):
        load_tuning(overrides={"evaluation": {"duration": 1.0}})
    # alpha in (0, 1]: 1 (the mean) accepted, 0 refused
    assert load_tuning(overrides={"objective": {"alpha": 1.0}})["objective"]["alpha"] == 1.0
    with pytest.raises(hj.ConfigError, match=r"^\[objective\] alpha = 0.0: must be a number in \(0, 1\]"):
        load_tuning(overrides={"objective": {"alpha": 0.0}})
    # b1, b2 in [0, 1): 0 accepted; final_fraction in [0, 1]: 1 accepted; cost_ratio in (0, 1000]
    t = load_tuning(overrides={"optimizer": {"b1": 0.0, "b2": 0.0, "final_fraction": 1.0},
                               "baseline": {"cost_ratio": 1000.0}})
    assert (t["optimizer"]["b1"], t["optimizer"]["b2"], t["optimizer"]["final_fraction"],
            t["baseline"]["cost_ratio"]) == (0.0, 0.0, 1.0, 1000.0)
    with pytest.raises(hj.ConfigError, match=r"^\[baseline\] cost_ratio = 0.0: expected"):
        load_tuning(overrides={"baseline": {"cost_ratio": 0.0}})
    # limits set by another key: all but one validation realization beyond capacity, a
    # population of two with one elite
    assert load_tuning(overrides={"validation": {"n": 8, "beyond_capacity": 7}})["validation"]["beyond_capacity"] == 7
    t = load_tuning(overrides={"baseline": {"cem_population": 2, "cem_elite": 1}})
    assert (t["baseline"]["cem_population"], t["baseline"]["cem_elite"]) == (2, 1)


def test_layers_apply_in_order_preset_then_file_then_overrides(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text("[tuning]\nbatch = 3\niterations = 9\n")
    t = load_tuning(f, preset="quick")
    assert t["tuning"]["batch"] == 3 and t["tuning"]["iterations"] == 9  # the file over the preset
    assert t["tuning"]["duration"] == 2.0 and t["optimizer"]["learning_rate"] == 0.1  # the preset's elsewhere
    t = load_tuning(f, overrides={"tuning": {"batch": 5}}, preset="quick")
    assert t["tuning"]["batch"] == 5 and t["tuning"]["iterations"] == 9  # overrides over the file


def test_unknown_preset_names_the_allowed_ones():
    with pytest.raises(hj.ConfigError, match=r"^tuning preset 'cheap_encoder' is unknown; allowed: default, quick$"):
        load_tuning(preset="cheap_encoder")


def test_with_values_shares_no_list_with_its_source():
    a = load_tuning()
    b = a.with_values({"tuning": {"seed": 1}})
    b["tuning"]["keys"].append("k9")
    b["objective"]["joint_weights"][0] = 5.0
    assert "k9" not in a["tuning"]["keys"] and a["objective"]["joint_weights"] == [1.0, 1.0]


def test_a_zero_horizon_is_the_training_duration():
    t = load_tuning(overrides={"evaluation": {"duration": 0.0}})  # validation stays 20 s
    assert t.eval_duration() == 4.0 and t.val_duration() == 20.0
    t = load_tuning(overrides={"validation": {"duration": 0.0}})
    assert t.val_duration() == 4.0 and t.eval_duration() == 20.0
    assert load_tuning(preset="quick").eval_duration() == 2.0


def test_objective_numbers_that_underflow_the_sim_dtype_are_refused():
    """ref_scale 1e-25 rad squares to 1e-50 (0 in float32: a division by 0); sat_ref 1e-50 is 0 there."""
    c64, c32 = hj.default_config(), hj.default_config().with_sim(dtype="float32")
    for over, needle in (({"ref_scale": 1e-25}, r"^\[objective\] ref_scale = 1e-25: in \[sim\] dtype = float32"),
                         ({"sat_ref": 1e-50}, r"^\[objective\] sat_ref = 1e-50: in \[sim\] dtype = float32")):
        t = load_tuning(overrides={"objective": over})
        t.check_against(c64)
        with pytest.raises(hj.ConfigError, match=needle):
            t.check_against(c32)


def test_baseline_methods_are_a_list_of_known_names():
    for bad in (["random", "grid"], "random", ["CEM"]):
        with pytest.raises(hj.ConfigError, match=r"^\[baseline\] methods = .*: a list of \"random\", \"cem\""):
            load_tuning(overrides={"baseline": {"methods": bad}})
    for good in ([], ["cem"], ["random", "cem"]):
        assert load_tuning(overrides={"baseline": {"methods": good}})["baseline"]["methods"] == good


def test_to_toml_reads_back_as_the_same_config(tmp_path):
    t = load_tuning(preset="quick", overrides={"baseline": {"methods": ["cem"], "cem_population": 6},
                                               "objective": {"ref_scale": [1e-3, 2e-3], "aggregate": "cvar"},
                                               "bounds": {"k1": [10.0, 2000.0]}})
    f = tmp_path / "again.toml"
    f.write_text(t.to_toml())
    assert load_tuning(f).to_dict() == t.to_dict()


def test_sim_config_takes_the_training_or_the_given_horizon():
    cfg = hj.default_config()
    t = load_tuning(preset="quick")
    assert t.sim_config(cfg).sim["duration"] == 2.0
    assert t.sim_config(cfg, 20.0).sim["duration"] == 20.0
    assert t.sim_config(cfg, t.eval_duration()).sim["duration"] == 2.0


# --- each whole number's lowest value, float32 per element, misshapen tables, to_dict's copy
@pytest.mark.parametrize("sec, key, lo", [
    ("tuning", "batch", 1), ("tuning", "iterations", 0), ("tuning", "seed", 0), ("tuning", "block", 0),
    ("tuning", "checkpoint_every", 0), ("optimizer", "warmup", 0), ("validation", "n", 1), ("validation", "every", 1),
    ("validation", "patience", 0), ("validation", "beyond_capacity", 0), ("evaluation", "n", 0),
    ("evaluation", "chunk", 1), ("baseline", "chunk", 1), ("baseline", "cem_elite", 1)])
def test_each_whole_number_accepts_its_lowest_value_and_refuses_one_less(sec, key, lo):
    """Written out (0 iterations: the starting gains evaluated; checkpoint_every 0: only the last
    iteration; warmup 0: none; patience 0: never stop)."""
    assert load_tuning(overrides={sec: {key: lo}})[sec][key] == lo
    with pytest.raises(hj.ConfigError, match=rf"^\[{sec}\] {key} = {lo - 1}: expected a whole number (>= {lo}$|in)"):
        load_tuning(overrides={sec: {key: lo - 1}})


def test_float32_refuses_weights_that_all_underflow_and_one_ref_scale_of_a_list_that_does():
    c64, c32 = hj.default_config(), hj.default_config().with_sim(dtype="float32")
    for over, needle in (({"joint_weights": [1e-50, 0.0]}, r"^\[objective\] joint_weights = \[1e-50, 0.0\]: in "
                                                              r"\[sim\] dtype = float32 .* one at least 1.18e-38$"),
                         ({"ref_scale": [1e-3, 1e-25]}, r"^\[objective\] ref_scale = \[0.001, 1e-25\]: in \[sim\] "
                                                        r"dtype = float32 expected values in \[1.08e-19, 1.84e\+19\]")):
        t = load_tuning(overrides={"objective": over})
        t.check_against(c64)
        with pytest.raises(hj.ConfigError, match=needle):
            t.check_against(c32)


def test_a_horizon_between_steps_offers_0_only_where_0_means_the_training_duration():
    cfg = hj.default_config()
    for sec in ("tuning", "validation"):
        over = {s: dict(v) for s, v in _SHORT.items()}
        over.setdefault(sec, {})["duration"] = 0.20005
        with pytest.raises(hj.ConfigError) as e:
            load_tuning(overrides=over).check_against(cfg)
        assert str(e.value).endswith("expected a multiple of dt" + ("" if sec == "tuning" else
                                                                    ", or 0 (the training duration)"))


@pytest.mark.parametrize("over, needle", [
    ({"tuning": 3}, r"^\[tuning\] must be a table of key = value$"),
    ({"objective": {"lamda_sat": 1}}, r"^unknown key \[objective\] lamda_sat \(did you mean 'lambda_sat'\?\); "
                                      r"allowed: aggregate, alpha, "),
    ({"tunning": {}}, r"^unknown tuning section \[tunning\]; allowed: \[tuning\], \[objective\], \[bounds\], "
                      r"\[optimizer\], \[validation\], \[evaluation\], \[baseline\]$"),
    ({"tuning": {"keys": ["k1", 2]}}, r"^\[tuning\] keys = \['k1', 2\]: expected a list of gain names$"),
    ({"tuning": {"keys": "k1"}}, r"^\[tuning\] keys = 'k1': expected a list of gain names$"),
    ({"tuning": {"distribution": 3}}, r"^\[tuning\] distribution = 3: expected a name or a file path$"),
])
def test_a_misshapen_table_key_or_value_is_refused_naming_it(over, needle):
    with pytest.raises(hj.ConfigError, match=needle):
        load_tuning(overrides=over)


def test_sim_config_names_the_tuning_key_of_a_horizon_sim_refuses():
    with pytest.raises(hj.ConfigError, match=r"^\[tuning\] duration = 0.20005: \[sim\] duration = 0.20005 is not a "
                                             r"whole number of steps"):
        load_tuning().sim_config(hj.default_config(), 0.20005)


def test_to_dict_is_a_copy_that_shares_no_list_with_the_config():
    t = load_tuning()
    d = t.to_dict()
    d["tuning"]["keys"].append("k9")
    d["objective"]["joint_weights"][0] = 5.0
    d["tuning"]["batch"] = 99
    assert "k9" not in t["tuning"]["keys"] and t["objective"]["joint_weights"] == [1.0, 1.0]
    assert t["tuning"]["batch"] == 4
