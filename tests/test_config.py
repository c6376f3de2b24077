"""Configuration (MODEL.md sec. 6): every bad input is refused, with the key named,
before anything is compiled; TOML round trips; scalars broadcast to joints.

All of these are pure-numpy checks (no closed-loop compile), so they are fast.
"""
import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax.config import DT_MARGIN, RK4_REAL_LIMIT, SIM_DEFAULTS, check_values
from hydrojax.params import SCHEMA
from hydrojax.simulation import stack_params


def _raises(overrides, *needles, base=None):
    """load_config(overrides) raises ConfigError whose message contains every needle."""
    with pytest.raises(hj.ConfigError) as exc:
        hj.load_config(overrides=overrides, base=base)
    msg = str(exc.value)
    for n in needles:
        assert n in msg, f"error message {msg!r} does not mention {n!r}"
    return msg


# --------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------

def test_unknown_section_is_named_with_the_allowed_ones():
    msg = _raises({"gain": {"k1": 90}}, "[gain]")
    assert "[gains]" in msg  # the allowed sections are listed


@pytest.mark.parametrize("section,key", [("gains", "k4"), ("plant", "Jm3"), ("nominal", "betta"),
                                         ("scenario", "fd"), ("sim", "durration"), ("C2", "k9")])
def test_unknown_key_is_named(section, key):
    _raises({section: {key: 1.0}}, key)


@pytest.mark.parametrize("section,key,value", [("gains", "k1", [80.0, 500.0, 3.0]), ("gains", "wo1", []),
                                               ("plant", "Aa", [1e-3, 1e-4, 1e-4]),
                                               ("scenario", "Fe_coef", [0.5, 2.0]),
                                               ("scenario", "Qd_amp", [1e-6]), ("C2", "k3", [1.0, 2.0, 3.0])])
def test_wrong_number_of_values_is_named(section, key, value):
    msg = _raises({section: {key: value}}, key, f"{len(value)} value")
    assert "expected" in msg


def test_nested_list_is_refused_with_its_shape():
    msg = _raises({"gains": {"k1": [[80.0, 500.0], [80.0, 500.0]]}}, "k1", "shape (2, 2)", "2 per-joint values")
    assert "4 value" not in msg


@pytest.mark.parametrize("key", ["k1", "k2", "k3", "ke", "wo1", "wo2", "wc1", "wc2", "G_W2", "G_V2", "G_W3", "G_V3",
                                 "G_dc", "e0", "M_W2", "M_V2", "M_W3", "M_V3", "M_Wdc"])
@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_non_positive_gain_is_refused(key, bad):
    kind = SCHEMA["gains"][key][0]
    value = bad if kind == "scalar" else [bad, 1.0]
    _raises({"gains": {key: value}}, key, "> 0")


def test_non_positive_gain_in_a_controller_table_names_that_table():
    _raises({"C2": {"k3": [350.0, -1.0]}}, "[C2]", "k3", "> 0")


def test_negative_leakage_and_physical_constants_are_refused():
    _raises({"gains": {"g_W2": -0.1}}, "g_W2", ">= 0")
    _raises({"plant": {"beta": 0.0}}, "beta", "> 0")
    _raises({"nominal": {"Va0": [4e-5, -1e-5]}}, "[nominal]", "Va0")
    _raises({"scenario": {"sigma_q": -1e-5}}, "sigma_q", ">= 0")
    _raises({"scenario": {"sigma_q": [1e-4, -1e-5]}}, "sigma_q", ">= 0")
    _raises({"scenario": {"sigma_q": [1e-4, 1e-4, 1e-4]}}, "sigma_q", "per-joint")


@pytest.mark.parametrize("key", ["dt", "duration"])
@pytest.mark.parametrize("bad", [0.0, -1e-4, math.nan, math.inf])
def test_non_positive_dt_or_duration(key, bad):
    _raises({"sim": {key: bad}}, key)


# 1e-14 s is 1e-10 steps: within the rounding tolerance of 0 steps, which is no run either
@pytest.mark.parametrize("duration,dt", [(0.00015, 1e-4), (1.00005, 1e-4), (0.01, 3e-4), (1e-14, 1e-4)])
def test_duration_not_a_whole_number_of_steps(duration, dt):
    _raises({"sim": {"duration": duration, "dt": dt}}, "duration", "whole number of steps")


@pytest.mark.parametrize("duration", [100.00005, 20.00001])
def test_long_duration_off_by_a_fraction_of_a_step_is_refused(duration):
    _raises({"sim": {"duration": duration}}, "duration", "whole number of steps")


def test_duration_that_is_a_multiple_up_to_rounding_is_accepted():
    # 0.3 / 1e-4 = 2999.9999999999995 in floating point: still 3000 steps.
    cfg = hj.load_config(overrides={"sim": {"duration": 0.3}})
    assert cfg.n_steps == 3000
    assert hj.load_config(overrides={"sim": {"duration": 20.0}}).n_steps == 200_000
    # 1000 / 1e-5 = 99999999.99999999: 1.5e-8 steps off, inside the tolerance relative to 1e8 steps
    assert hj.default_config().with_sim(duration=1000.0, dt=1e-5).n_steps == 100_000_000


def test_dt_the_gains_cannot_support():
    msg = _raises({"gains": {"wc2": 3e4}}, "wc2", "dt")
    # it says which dt would do: wc2 * dt <= DT_MARGIN * RK4 limit
    assert f"{DT_MARGIN * RK4_REAL_LIMIT / 3e4:.3g}" in msg
    # the same gain is fine at a dt it can support ...
    hj.load_config(overrides={"gains": {"wc2": 3e4}, "sim": {"dt": 2e-5, "duration": 0.02}})
    # ... and a too-large dt is refused for the default gains (wc1 = 3000: limit 4.64e-4 s)
    _raises({"sim": {"dt": 5e-4, "duration": 0.5}}, "wc1", "dt")


@pytest.mark.parametrize("dt", [5e-4, 1e-2, 4.4e-4])
def test_the_advised_dt_is_one_every_rate_gain_supports(dt):
    """The refusal names the first rate gain beyond the margin but advises the dt the
    largest one supports (wc2 = 3200 of the defaults: 1.3925 / 3200 = 4.3516e-4 s, printed
    rounded down, 0.000435): taken as printed, it is accepted, not refused for the next gain."""
    msg = _raises({"sim": {"dt": dt, "duration": 1000 * dt}}, "dt", "use dt <=")
    advised = float(re.search(r"use dt <= ([0-9.e+-]+) s", msg).group(1))
    assert advised == 0.000435
    first_is_wc2 = dt * 3000 <= DT_MARGIN * RK4_REAL_LIMIT  # wc1 = 3000 still within: wc2 is the one named
    assert msg.startswith("[gains] wc2 = ") == first_is_wc2
    assert ("set by wc2 = 3200" in msg) == ("wc2 too" in msg) == (not first_is_wc2)
    hj.load_config(overrides={"sim": {"dt": advised, "duration": 1000 * advised}})


def test_dt_check_sees_controller_overrides():
    """Every controller's merged gains meet the RK4 margin: C2's table and C3's."""
    _raises({"C2": {"k3": [2e4, 350.0]}}, "[C2]", "k3", "dt")
    _raises({"C3": {"k3": [2e4, 300.0]}}, "[gains] with [C3] k3 = [20000.0, 300.0]", "dt")
    _raises({"C3": {"wo1": 2e4}}, "[gains] with [C3] wo1", "use dt <=")
    hj.load_config(overrides={"C3": {"k3": [2e4, 300.0]}, "sim": {"dt": 5e-5, "duration": 0.5}})


@pytest.mark.parametrize("key,value", [("controller", "C4"), ("arm", "three_link"), ("esat_mode", "hard"),
                                       ("filter_rate", "exactly"), ("dtype", "float16"),
                                       ("ru_floor", "quarter")])
def test_unknown_choice_is_named_with_the_allowed_ones(key, value):
    msg = _raises({"sim": {key: value}}, key, value)
    assert "allowed" in msg


@pytest.mark.parametrize("key,value", [("noise", 1), ("record_every", 2.5), ("seed", True),
                                       ("record_every", 0), ("hidden2", 0), ("hidden3", 1025)])
def test_sim_type_and_range_errors(key, value):
    _raises({"sim": {key: value}}, key)


@pytest.mark.parametrize("key,value", [("dt", "a"), ("duration", [1.0]), ("duration", True), ("seed", "3")])
def test_non_numeric_sim_value_is_a_config_error(key, value):
    _raises({"sim": {key: value}}, key)


def test_non_numeric_and_non_finite_gain():
    _raises({"gains": {"k1": "abc"}}, "k1")
    _raises({"gains": {"k1": [math.inf, 1.0]}}, "k1", "finite")
    _raises({"gains": {"k1": None}}, "k1", "not None")
    _raises({"gains": {"k1": [None, 1.0]}}, "k1", "not None")


@pytest.mark.parametrize("duration,dt", [(5e5, 1e-4), (1e300, 1e-4), (20.0, 1e-320), (1e308, 1e-4)])
def test_a_horizon_past_the_int32_step_counter_is_refused(duration, dt):
    """k is int32 in the carry: 2^31 steps or more would wrap it (and the late window
    with it), and an infinite count is no count: refused, naming the horizon."""
    _raises({"sim": {"duration": duration, "dt": dt}}, "[sim] duration", "2147483647")


def test_the_step_counter_bound_is_inclusive():
    from hydrojax.config import MAX_STEPS
    dt = 1e-4
    hj.default_config().with_sim(duration=MAX_STEPS * dt)  # 2^31 - 1 steps: accepted
    _raises({"sim": {"duration": (MAX_STEPS + 1) * dt}}, "[sim] duration", "steps")


def test_numpy_scalars_are_numbers_in_sim():
    """Values computed with numpy (a notebook's np.float32, an np.int64 seed) are numbers."""
    cfg = hj.default_config().with_sim(duration=np.float64(0.5), seed=np.int64(3), record_every=np.int32(10),
                                       noise=np.bool_(False))
    assert (cfg.sim["duration"], cfg.sim["seed"], cfg.sim["record_every"], cfg.sim["noise"]) == (0.5, 3, 10, False)
    assert type(cfg.sim["seed"]) is int and type(cfg.sim["noise"]) is bool
    _raises({"sim": {"seed": np.float64(1.5)}}, "[sim] seed", "whole number")


def test_controller_lists_are_checked_alike():
    from hydrojax.config import check_controllers
    assert check_controllers("C1, C3") == ("C1", "C3") and check_controllers(["C2"]) == ("C2",)
    for bad, needle in (("C1,,C2", "empty name"), ("C1,C1", "twice"), ("", "empty name"), ((), "at least one"),
                        ("C4", "'C4' is unknown")):
        with pytest.raises(hj.ConfigError, match=needle):
            check_controllers(bad)


def test_section_must_be_a_table():
    _raises({"gains": [1.0]}, "[gains]")


def test_valve_range_and_pressures_must_be_ordered():
    _raises({"gains": {"u_lo": [10.0, -10.0], "u_hi": [-10.0, 10.0]}}, "u_lo", "u_hi")
    _raises({"gains": {"u_lo": [-10.0, 5.0], "u_hi": [10.0, 5.0]}}, "u_lo", "u_hi")  # an empty range too
    _raises({"plant": {"Pr": 6e6}}, "Ps", "Pr")


def test_the_nominal_model_pressures_must_be_ordered_too():
    """The controller's model is checked like the plant: its Ps must exceed its Pr."""
    _raises({"nominal": {"Pr": 6e6}}, "[nominal] Ps = 5000000.0 must exceed Pr = 6000000.0")
    _raises({"nominal": {"Ps": 1e5, "Pr": 1e5}}, "[nominal] Ps", "Pr")
    hj.load_config(overrides={"nominal": {"Ps": 2e5, "Pr": 1e5}})  # ordered: accepted


def test_the_nominal_return_pressure_must_leave_the_valve_gain_floor_positive():
    """MODEL.md 2.3 floors the controller's Ru at 1e-3 of its value at Pa = Pb = Ps/2: above
    Ps/2, Pr puts that state below the return pressure, and the floor went to 0 (tau = v / 0)
    or negative (tau of the wrong sign) at legal measured pressures.  The true plant's Pr is
    not in that formula and is free below Ps."""
    from hydrojax import valve
    msg = _raises({"nominal": {"Pr": 3e6}}, "[nominal] Pr = 3000000.0: must be <= Ps/2", "(Ps/2 = 2500000.0)")
    assert 'ru_floor = "mid_range"' in msg  # the way out is named
    hj.load_config(overrides={"nominal": {"Pr": 2.5e6}})
    hj.load_config(overrides={"plant": {"Pr": 3e6}})
    # the floor referenced at (Ps + Pr)/2 is positive for every Pr < Ps: accepted there
    ok = hj.load_config(overrides={"nominal": {"Pr": 3e6}, "sim": {"ru_floor": "mid_range"}})
    assert ok.sim_config().controller.ru_floor == "mid_range"
    # why: the floor's reference at w = 0 with Pr = 4 MPa is not positive
    nom = hj.default_config().with_values({"nominal": {"Pr": 2.5e6}}).params("C1").nominal
    bad = dataclasses.replace(nom, Pr=jnp.asarray(4e6))
    assert float(valve.valve_gain(bad, 0.0, 4e6, 5e6, 1e-4, 1e-4)[0]) <= 0.0
    assert np.all(np.asarray(valve.valve_gain(nom, 0.0, 2.5e6, 5e6, 1e-4, 1e-4)) > 0.0)


@pytest.mark.parametrize("section,key", [("plant", "Pr"), ("nominal", "Pr"), ("plant", "JL"), ("plant", "Ctl"),
                                         ("plant", "Bv"), ("plant", "Fc"), ("scenario", "sigma_P"),
                                         ("scenario", "fd_freq"), ("scenario", "cmd_freq"), ("gains", "g_dc"),
                                         ("gains", "g_W2"), ("gains", "g_V2"), ("gains", "g_W3"), ("gains", "g_V3")])
def test_physically_nonnegative_values_refuse_a_negative_one(section, key):
    """MODEL.md sec. 6: a return pressure, mass, leakage, friction, noise std or frequency
    is never negative (0 allowed): the schema says so, and the config refuses -1."""
    assert SCHEMA[section][key][2] == "nonneg"
    _raises({section: {key: -1.0}}, f"[{section}] {key}", ">= 0")
    hj.load_config(overrides={section: {key: 0.0}})


@pytest.mark.parametrize("section,key", [(s, k) for s in ("plant", "nominal") for k in (
    "g", "Jm1", "Jm2", "JI1", "JI2", "S1", "S2", "Sc1", "Sc2", "L10", "L11", "L12", "Ps", "beta", "Aa", "Ab",
    "kq", "Va0", "Vb0", "kw")] + [("scenario", "cmd_rate")])
def test_physically_positive_values_refuse_zero(section, key):
    """MODEL.md sec. 6: a mass, length, area, flow gain, dead volume, bulk modulus or supply
    pressure is never 0 (a 0 dead volume divides by zero at the end of the stroke)."""
    assert SCHEMA[section][key][2] == "pos"
    kind = SCHEMA[section][key][0]
    _raises({section: {key: 0.0 if kind == "scalar" else [1e-3, 0.0]}}, f"[{section}] {key}", "> 0")


# every gain that sets a closed-loop rate [1/s] (params.Gains: k1..ke, observer and filter bandwidths)
@pytest.mark.parametrize("key", ["k1", "k2", "k3", "ke", "wo1", "wo2", "wc1", "wc2"])
def test_every_rate_gain_is_checked_against_dt(key):
    _raises({"gains": {key: [2e4, 1.0]}}, f"[gains] {key}", "dt")  # 2e4 * 1e-4 = 2 > 0.5 x 2.785


def test_params_of_unknown_controller_is_a_config_error():
    with pytest.raises(hj.ConfigError, match="C4"):
        hj.default_config().params("C4")


def test_gains_for_unknown_controller_is_a_config_error():
    with pytest.raises(hj.ConfigError, match="C4"):
        hj.default_config().gains_for("C4")


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(hj.ConfigError, match="does not exist"):
        hj.load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[gains\nk1 = 3\n")
    with pytest.raises(hj.ConfigError, match="not valid TOML"):
        hj.load_config(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[gains]\nk1 = [90.0, 500.0]\nkk = 1\n")
    with pytest.raises(hj.ConfigError, match="kk"):
        hj.load_config(unknown)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00[gains]")
    with pytest.raises(hj.ConfigError, match="not a text file"):
        hj.load_config(binary)


def test_a_refused_edit_leaves_the_config_unchanged():
    cfg = hj.default_config()
    with pytest.raises(hj.ConfigError):
        cfg.with_values({"gains": {"k1": [-1.0, 1.0]}})
    np.testing.assert_array_equal(cfg.gains["k1"], [80.0, 500.0])


# --------------------------------------------------------------------------
# values, broadcasting, round trip
# --------------------------------------------------------------------------

def test_defaults_are_model_md_tables():
    cfg = hj.default_config()
    g = cfg.gains
    for key, val in {"k1": (80, 500), "k2": (200, 500), "k3": (300, 300), "ke": (5, 5), "wo1": (350, 350),
                     "wo2": (500, 500), "wc1": (3000, 3000), "wc2": (3200, 3200), "G_dc": (1e3, 5e2),
                     "e0": (0.1, 0.1), "u_lo": (-10, -10), "u_hi": (10, 10)}.items():
        np.testing.assert_array_equal(g[key], val, err_msg=key)
    assert (float(g["G_W2"]), float(g["G_V2"]), float(g["G_W3"]), float(g["G_V3"])) == (1e2, 1e4, 8e1, 1e4)
    assert (float(g["M_W2"]), float(g["M_V2"]), float(g["M_W3"]), float(g["M_V3"]), float(g["M_Wdc"])) == \
        (50.0, 20.0, 1e5, 20.0, 1e5)
    np.testing.assert_array_equal(cfg.gains_for("C2")["k3"], (350, 350))  # sec. 3
    np.testing.assert_array_equal(cfg.gains_for("C3")["k3"], (300, 300))
    p = cfg.plant
    assert float(p["Ps"]) == 5e6 and float(p["beta"]) == 1.26e9 and float(p["theta0"]) == 0.6
    np.testing.assert_array_equal(p["kq"], (3.2e-8, 2.2e-8))
    # [nominal] defaults to the paper's values (and so, by default, equals [plant])
    for k in p:
        np.testing.assert_array_equal(cfg.nominal[k], p[k], err_msg=k)
    s = cfg.scenario
    np.testing.assert_allclose(s["q0"], (math.pi / 3, 0.2), rtol=0, atol=0)
    assert cfg.sim["duration"] == 20.0 and cfg.sim["dt"] == 1e-4 and cfg.sim["noise"] is True
    assert cfg.n_steps == 200_000 and cfg.n_joints == 2


def test_plant_override_does_not_touch_nominal():
    cfg = hj.default_config().with_values({"plant": {"beta": 1.0e9}})
    assert float(cfg.plant["beta"]) == 1.0e9
    assert float(cfg.nominal["beta"]) == 1.26e9
    p = cfg.params("C1")
    assert float(p.plant.beta) == 1.0e9 and float(p.nominal.beta) == 1.26e9


def test_scalar_broadcasts_to_every_joint():
    cfg = hj.load_config(overrides={"gains": {"k1": 90, "wo1": 400.0}, "plant": {"Bv": 12.0}})
    np.testing.assert_array_equal(cfg.gains["k1"], [90.0, 90.0])
    np.testing.assert_array_equal(cfg.gains["wo1"], [400.0, 400.0])
    np.testing.assert_array_equal(cfg.plant["Bv"], [12.0, 12.0])
    one = hj.load_config(overrides={"sim": {"arm": "one_link"}, "gains": {"k1": 90}})
    assert one.n_joints == 1
    np.testing.assert_array_equal(one.gains["k1"], [90.0])
    # a fixed-length vector key is not a per-joint key: a scalar is refused there
    _raises({"scenario": {"Fe_coef": 1.0}}, "Fe_coef")


def test_default_config_names_the_arms_it_knows():
    assert hj.default_config("one_link").n_joints == 1 and hj.default_config().n_joints == 2
    assert hj.default_config("one_link").gains["k1"].tolist() == [hj.default_config().gains["k1"][0]]
    with pytest.raises(hj.ConfigError, match=r"default_config: arm = 'three'; allowed: two_link, one_link"):
        hj.default_config("three")


def test_params_have_the_right_shapes_and_dtypes():
    import jax.numpy as jnp
    cfg = hj.default_config()
    p = cfg.params("C2")
    assert p.gains.k1.shape == (2,) and p.gains.G_W2.shape == () and p.scenario.Fe_coef.shape == (6,)
    assert p.gains.k1.dtype == jnp.float64
    np.testing.assert_array_equal(p.gains.k3, [350.0, 350.0])
    assert (float(p.variant.use_nn), float(p.variant.use_zhate), float(p.variant.use_esat)) == (1.0, 0.0, 1.0)
    p3 = cfg.params("C3")
    assert (float(p3.variant.use_nn), float(p3.variant.use_zhate), float(p3.variant.use_esat)) == (0.0, 0.0, 0.0)
    p32 = cfg.params("C1", dtype=jnp.float32)
    assert p32.plant.beta.dtype == jnp.float32 and p32.gains.k1.dtype == jnp.float32
    assert cfg.with_sim(dtype="float32").params("C1").gains.k1.dtype == jnp.float32


def test_sim_config_maps_the_sim_table():
    cfg = hj.default_config().with_sim(duration=0.5, dt=5e-5, record_every=20, noise=False, esat_mode="linear",
                                       filter_rate="exact", hidden2=6, pressure_limits=False, arm="one_link",
                                       ru_floor="mid_range")
    s = cfg.sim_config(record=False)
    assert (s.arm, s.dt, s.n_steps, s.record_every, s.noise, s.pressure_limits, s.record) == \
        ("one_link", 5e-5, 10_000, 20, False, False, False)
    assert s.controller.esat_mode == "linear" and s.controller.exact_filter_rate is True
    assert s.controller.hidden2 == 6 and s.controller.hidden3 == 13 and s.controller.ru_floor == "mid_range"
    assert cfg.with_sim(ru_floor="half_supply").sim_config().controller.ru_floor == "half_supply"
    assert s.n_joints == 1
    hash(s)  # static: must be hashable for jit


def test_sim_config_keeps_each_switch_apart():
    """noise and pressure_limits are separate switches (the test above sets both off)."""
    for noise, limits in ((True, False), (False, True)):
        s = hj.default_config().with_sim(noise=noise, pressure_limits=limits).sim_config()
        assert (s.noise, s.pressure_limits) == (noise, limits)


def _assert_same(a: hj.Config, b: hj.Config):
    for sec in ("plant", "nominal", "scenario", "gains"):
        da, db = getattr(a, sec), getattr(b, sec)
        assert set(da) == set(db)
        for k in da:
            np.testing.assert_array_equal(da[k], db[k], err_msg=f"[{sec}] {k}")
            assert np.shape(da[k]) == np.shape(db[k])
    assert dict(a.sim) == dict(b.sim)
    for c in ("C1", "C2", "C3"):
        ga, gb = a.gains_for(c), b.gains_for(c)
        for k in ga:
            np.testing.assert_array_equal(ga[k], gb[k], err_msg=f"{c} {k}")


@pytest.mark.parametrize("arm", ["two_link", "one_link"])
def test_toml_round_trip(tmp_path, arm):
    cfg = hj.load_config(overrides={
        "sim": {"arm": arm, "duration": 0.7, "seed": 12, "noise": False, "record_every": 7, "dtype": "float32",
                "esat_mode": "linear", "controller": "C3"},
        "gains": {"k1": 91.25, "G_V3": 1.5e3}, "plant": {"beta": 1.1e9, "Aa": 1.1e-3},
        "nominal": {"kq": 3.0e-8}, "scenario": {"sigma_q": 1e-4, "q0": 1.0 if arm == "one_link" else [1.0, 0.3]},
        "C2": {"k3": 360.0}, "C1": {"wo1": 300.0}})
    path = tmp_path / "cfg.toml"
    path.write_text(cfg.to_toml())
    back = hj.load_config(path)
    _assert_same(cfg, back)
    # values that are not exactly representable in decimal survive too
    assert float(back.scenario["q0"].ravel()[0]) == 1.0
    assert float(hj.load_config(tmp_path / "cfg.toml").gains["k1"][0]) == 91.25
    d = tomllib_load(path)
    assert d["hydrojax"]["version"] == hj.__version__


def test_toml_round_trip_keeps_every_key(tmp_path):
    """Every key of every section set away from its default comes back from to_toml: a key
    that to_toml dropped would come back as its default, which the round trips above
    (mostly defaults) cannot tell from the value."""
    base = hj.default_config()
    table = {sec: {k: np.where(np.asarray(v) == 0, 0.125, 1.25 * np.asarray(v)).tolist()
                   for k, v in getattr(base, sec).items()} for sec in ("plant", "nominal", "scenario", "gains")}
    table["sim"] = {"controller": "C2", "duration": 0.5, "dt": 5e-5, "seed": 5, "noise": False, "record_every": 3,
                    "esat_mode": "paper", "filter_rate": "exact", "hidden2": 7, "hidden3": 9,
                    "pressure_limits": False, "dtype": "float32", "lumped": "nominal", "ru_floor": "mid_range"}
    table["C1"] = {"wo1": 300.0}
    cfg = base.with_values(table)
    assert {k for k in SIM_DEFAULTS if cfg.sim[k] == SIM_DEFAULTS[k]} == {"arm"}
    (tmp_path / "all.toml").write_text(cfg.to_toml())
    back = hj.load_config(tmp_path / "all.toml")
    _assert_same(cfg, back)
    for sec in ("plant", "nominal", "scenario", "gains"):
        for k in getattr(base, sec):
            assert not np.array_equal(getattr(back, sec)[k], getattr(base, sec)[k]), f"[{sec}] {k}"


def tomllib_load(path):
    import tomllib
    with open(path, "rb") as f:
        return tomllib.load(f)


def test_default_round_trip_keeps_pi_over_3_bit_exact(tmp_path):
    cfg = hj.default_config()
    (tmp_path / "d.toml").write_text(cfg.to_toml())
    back = hj.load_config(tmp_path / "d.toml")
    _assert_same(cfg, back)
    assert back.scenario["q0"][0] == math.pi / 3


def test_load_config_of_a_file_then_overrides(tmp_path):
    path = tmp_path / "my.toml"
    path.write_text("[sim]\nduration = 0.5\nnoise = false\n\n[gains]\nk1 = [90.0, 450.0]\nG_W2 = 50\n\n"
                    "[plant]\nbeta = 1.0e9\n\n[C2]\nk3 = 400\n")
    cfg = hj.load_config(path)
    assert cfg.sim["duration"] == 0.5 and cfg.sim["noise"] is False and cfg.n_steps == 5000
    np.testing.assert_array_equal(cfg.gains["k1"], [90.0, 450.0])
    assert float(cfg.gains["G_W2"]) == 50.0
    assert float(cfg.plant["beta"]) == 1.0e9 and float(cfg.nominal["beta"]) == 1.26e9
    np.testing.assert_array_equal(cfg.gains_for("C2")["k3"], [400.0, 400.0])
    np.testing.assert_array_equal(cfg.gains_for("C1")["k3"], [300.0, 300.0])
    # overrides come after the file
    cfg2 = hj.load_config(path, overrides={"sim": {"duration": 0.2}, "gains": {"k1": 100}})
    assert cfg2.n_steps == 2000
    np.testing.assert_array_equal(cfg2.gains["k1"], [100.0, 100.0])
    assert float(cfg2.gains["G_W2"]) == 50.0


def test_file_with_one_link_arm_takes_one_value_per_joint(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text("[sim]\narm = \"one_link\"\nduration = 0.1\n\n[gains]\nk1 = [70.0]\n")
    cfg = hj.load_config(path)
    assert cfg.n_joints == 1
    np.testing.assert_array_equal(cfg.gains["k1"], [70.0])
    assert cfg.plant["Aa"].shape == (1,) and float(cfg.plant["Aa"][0]) == 1e-3
    path.write_text("[sim]\narm = \"one_link\"\n\n[gains]\nk1 = [70.0, 80.0]\n")
    with pytest.raises(hj.ConfigError, match="k1"):
        hj.load_config(path)


def test_with_sim_returns_a_new_config():
    cfg = hj.default_config()
    c2 = cfg.with_sim(duration=0.5, seed=3)
    assert cfg.sim["duration"] == 20.0 and cfg.sim["seed"] == 0
    assert c2.sim["duration"] == 0.5 and c2.sim["seed"] == 3 and c2.n_steps == 5000


def test_float64_without_x64_is_refused_not_silently_float32():
    """With JAX's x64 mode off, jnp.asarray(v, float64) gives float32: a float64 config must
    say so (naming [sim] dtype) rather than run float32 while its config.toml says float64."""
    cfg = hj.default_config()
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(hj.ConfigError, match=r"\[sim\] dtype.*x64"):
            cfg.params("C1")
        with pytest.raises(hj.ConfigError, match="x64"):
            cfg.params("C1", dtype=jnp.float64)
        p32 = cfg.with_sim(dtype="float32").params("C1")
        assert p32.gains.k1.dtype == jnp.float32
    finally:
        jax.config.update("jax_enable_x64", True)
    assert cfg.params("C1").gains.k1.dtype == jnp.float64


def test_a_misspelt_key_gets_a_suggestion():
    _raises({"sim": {"duraton": 1.0}}, "duraton", "did you mean 'duration'?")
    _raises({"gains": {"wc_1": [3000, 3000]}}, "did you mean 'wc1'?")
    _raises({"senario": {"sigma_q": 1e-4}}, "did you mean 'scenario'?")
    with pytest.raises(hj.ConfigError) as info:
        hj.default_config().with_values({"gains": {"zzz": 1.0}})
    assert "did you mean" not in str(info.value)  # nothing close: no guess
    # 'record' is 0.67 alike 'record_every', under the 0.75 cutoff: no guess either (the allowed keys are listed)
    with pytest.raises(hj.ConfigError) as info:
        hj.default_config().with_sim(record=2)
    assert "did you mean" not in str(info.value) and "record_every" in str(info.value)



@pytest.mark.parametrize("q0,qdot0,reason", [
    ([2.0, 0.2], [0.0, 0.0], "pressure outside [Pr, Ps]"),  # Pa1(0) = -3.2e5 Pa
    ([2.6, 0.2], [0.0, 0.0], "link over centre"),  # H1(q0) <= 0
    ([1.0, 0.2], [150.0, 0.0], "runaway joint rate"),
    ([0.2, -1.0], [0.0, 0.0], "actuator out of stroke"),  # the vane's chamber b empty
])
def test_an_initial_state_that_fails_at_t0_is_refused_naming_q0(q0, qdot0, reason):
    """The nominal initial state (MODEL.md 1.7) is checked by the run's own health check
    before anything compiles: the same verdict as closed_loop's check of init_state."""
    from hydrojax import closed_loop as cl
    cfg = hj.default_config().with_values({"scenario": {"q0": q0, "qdot0": qdot0}})
    with pytest.raises(hj.ConfigError, match=r"\[scenario\] q0") as e:
        cfg.check_initial_state()
    assert reason in str(e.value) and str(e.value).count("[Pr, Ps]") <= 1
    x0 = cl.init_state(cfg.params("C1"), cfg.sim_config(), jax.random.PRNGKey(0))
    assert cl.FAIL_REASONS[int(cl._check(cfg.params("C1"), cfg.sim_config(), x0))].startswith(reason)
    with pytest.raises(hj.ConfigError, match=r"\[scenario\] q0"):  # before compiling anything
        hj.simulate(cfg)


@pytest.mark.parametrize("q0", [[math.pi / 3, 0.2], [1.9, 0.2], [0.5, -0.3]])
def test_a_healthy_initial_state_passes(q0):
    from hydrojax import closed_loop as cl
    cfg = hj.default_config().with_values({"scenario": {"q0": q0}})
    cfg.check_initial_state()
    x0 = cl.init_state(cfg.params("C1"), cfg.sim_config(), jax.random.PRNGKey(0))
    assert int(cl._check(cfg.params("C1"), cfg.sim_config(), x0)) == 0


@pytest.mark.parametrize("text,needle", [
    ('[gains]\nk1 = "90"\n', r'\[gains\] k1 = .*not a string'),
    ('[gains]\nk1 = ["1e2", "5e2"]\n', r'\[gains\] k1 = .*not a string'),
    ('[plant]\nbeta = "1.2e9"\n', r'\[plant\] beta = .*not a string'),
    ('[C2]\nk3 = "350"\n', r'\[C2\] k3 = .*not a string'),
    ('sim = 3\n', r'\[sim\] must be a table'),
    ('hydrojax = 3\n', r'\[hydrojax\] must be a table'),
    ('[hydrojax]\nfoo = 1\n', r'unknown key \[hydrojax\] foo; allowed: version'),
    ('[hydrojax]\nversion = 2\n', r'\[hydrojax\] version = 2: expected a string'),
])
def test_file_values_of_the_wrong_kind_are_refused_naming_the_key(tmp_path, text, needle):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(hj.ConfigError, match=needle):
        hj.load_config(f)


def test_written_provenance_is_read_back_and_a_folder_is_not_a_config_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[hydrojax]\nversion = "0.0.1"\n[gains]\nk1 = 90\n')
    assert hj.load_config(f).gains["k1"].tolist() == [90.0, 90.0]
    with pytest.raises(hj.ConfigError, match="is a folder; expected a TOML file"):
        hj.load_config(tmp_path)
    with pytest.raises(hj.ConfigError, match=r"unknown key \[hydrojax\] foo"):
        hj.default_config().with_values({"hydrojax": {"foo": 1}})
    # numbers from numpy (the Python API) are numbers
    assert hj.default_config().with_values({"gains": {"k1": np.array([80.0, 90.0])}}).gains["k1"].tolist() == [80.0, 90.0]


def test_gains_k3_is_c1_and_c3s_while_c2_keeps_its_own():
    """MODEL.md sec. 3: C2 is C1 with k3 = (350, 350), every other parameter C1's (C3 has
    no k3 of its own): [gains] k3 moves C1 and C3, not C2; [C2] k3 moves C2 alone."""
    cfg = hj.default_config().with_values({"gains": {"k3": [400.0, 410.0]}})
    k3 = {c: np.asarray(cfg.params(c).gains.k3).tolist() for c in ("C1", "C2", "C3")}
    assert k3 == {"C1": [400.0, 410.0], "C2": [350.0, 350.0], "C3": [400.0, 410.0]}
    own = hj.default_config().with_values({"C2": {"k3": 420.0}})
    k3 = {c: np.asarray(own.params(c).gains.k3).tolist() for c in ("C1", "C2", "C3")}
    assert k3 == {"C1": [300.0, 300.0], "C2": [420.0, 420.0], "C3": [300.0, 300.0]}


@pytest.mark.parametrize("table, needle", [
    ({"plant": {"beta": 1e39}}, r"\[plant\] beta = .*1e\+39.*largest float32 number .* inf"),
    ({"nominal": {"Ps": 1e39}}, r"\[nominal\] Ps = .*largest float32"),
    ({"scenario": {"fd_amp": [1e39, 1.0]}}, r"\[scenario\] fd_amp = .*largest float32"),
    ({"gains": {"M_W3": 1e39}}, r"\[gains\] M_W3 = .*largest float32"),
    ({"C2": {"G_W2": 1e39}}, r"\[C2\] G_W2 = .*largest float32"),
    ({"plant": {"kq": 1e-46}}, r"\[plant\] kq = .*smallest normal float32 .* kq must be > 0"),
    ({"gains": {"e0": [1e-40, 0.1]}}, r"\[gains\] e0 = .*smallest normal float32"),
])
def test_a_value_the_float32_run_cannot_hold_is_refused(table, needle):
    """The checks run in float64, the run in [sim] dtype: a value it turns into inf, or a
    positive one it flushes to 0, is refused naming the key (it ran and failed at t = 0
    before, or ran with kq = 0 silently)."""
    f32 = hj.default_config().with_sim(dtype="float32")
    hj.load_config(overrides=table)  # float64 holds it
    with pytest.raises(hj.ConfigError, match=needle):
        hj.load_config(overrides=table, base=f32)
    with pytest.raises(hj.ConfigError, match=needle):  # dtype given after the value
        hj.load_config(overrides={**table, "sim": {"dtype": "float32"}})


def test_float32_keeps_the_values_it_can_hold():
    cfg = hj.load_config(overrides={"sim": {"dtype": "float32"}, "plant": {"beta": 3e38, "Ctl": 0.0},
                                    "scenario": {"Qe2_coef": [8e-6, 1e-40, 3.5e-9]}})
    # an "any" or ">= 0" value may be tiny or 0: kept as given, and in the float32 params
    assert cfg.sim["dtype"] == "float32"
    assert cfg.plant["beta"] == 3e38 and np.all(cfg.plant["Ctl"] == 0.0) and cfg.scenario["Qe2_coef"][1] == 1e-40
    p = cfg.params("C1")
    assert p.plant.beta.dtype == np.float32 and p.plant.beta == np.float32(3e38) and np.isfinite(p.plant.beta)
    assert np.all(p.plant.Ctl == 0.0) and p.scenario.Qe2_coef[1] == np.float32(1e-40) != 0.0


def test_as_config_takes_a_config_a_path_a_mapping_or_none_and_refuses_anything_else(tmp_path):
    """What simulate, compare and montecarlo.sweep accept as config, from one function."""
    from hydrojax.config import as_config
    cfg = hj.default_config().with_values({"gains": {"k1": [90.0, 500.0]}})
    assert as_config(cfg) is cfg
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    table = {"gains": {"k1": [90.0, 500.0]}}
    for given in (str(path), path, table):
        assert as_config(given).to_toml() == cfg.to_toml()
    assert as_config(None).to_toml() == hj.default_config().to_toml()
    with pytest.raises(hj.ConfigError, match=r"unknown key \[gains\] k9"):
        as_config({"gains": {"k9": 1.0}})
    with pytest.raises(TypeError, match="config: expected a Config, the path of a TOML file, a mapping of TOML "
                                        r"tables .* or None; got list"):
        as_config([("gains", {})])


def test_on_command_is_a_named_config_starting_at_the_commands_initial_value():
    """hydrojax/data/on_command.toml: the paper's scenario but q0 = q_d(0) (README, Monte
    Carlo: from MODEL.md's q0 the start-up decides most failures); every other value is the
    default's."""
    from importlib import resources

    from hydrojax.scenario import command
    cfg = hj.load_config(str(resources.files("hydrojax").joinpath("data", "on_command.toml")))
    d = hj.default_config()
    np.testing.assert_array_equal(np.asarray(command(cfg.params("C1").scenario, jnp.asarray(0.0)).q),
                                  cfg.scenario["q0"])
    assert not np.array_equal(cfg.scenario["q0"], d.scenario["q0"])
    for sec in ("plant", "nominal", "scenario", "gains"):
        for k, v in getattr(d, sec).items():
            if (sec, k) != ("scenario", "q0"):
                np.testing.assert_array_equal(getattr(cfg, sec)[k], v, err_msg=f"[{sec}] {k}")
    assert cfg.sim == d.sim


def test_with_values_of_something_not_a_mapping_says_what_it_expects():
    """A list of (section, table) pairs had been read as section names ("unknown section
    [('gains', {})]"): it is refused as what it is."""
    with pytest.raises(hj.ConfigError, match=r"expected a mapping of TOML tables, .*; got list"):
        hj.default_config().with_values([("gains", {"k1": [90, 500]})])


@pytest.mark.parametrize("key, value, need", [("seed", True, r"a whole number in \[0, 2\^31\)"),
                                              ("record_every", "2", "a whole number >= 1"),
                                              ("hidden2", 2.5, r"a whole number in \[1, 1024\]"),
                                              ("dt", "1e-4", "a number")])
def test_a_sim_number_of_the_wrong_type_is_told_its_range(key, value, need):
    with pytest.raises(hj.ConfigError, match=rf"\[sim\] {key} = {re.escape(repr(value))}: expected {need}$"):
        hj.default_config().with_values({"sim": {key: value}})


@pytest.mark.parametrize("gains, dt, advised", [
    ({"wc2": [3200.0, 6000.0]}, 3e-4, 0.000232),  # per joint: link 2's 6000 sets it (1.3925 / 6000 = 2.3208e-4)
    ({"wc2": 3188.0}, 5e-4, 0.000436),  # 1.3925 / 3188 = 4.3679e-4: down to 0.000436, not up to 0.000437
    ({"wc1": 1114.0, "wc2": 1114.0}, 2e-3, 0.00125),  # 1.3925 / 1114 = 0.00125 exactly: that dt itself
    # g = 1.3925 / 0.00109 in float64: g * 0.00109 is 1 ulp above 1.3925, so 0.00109 itself is refused
    ({"wc1": 1.3925 / 0.00109, "wc2": 1.3925 / 0.00109}, 0.00218, 0.00108),
])
def test_the_advised_dt_is_the_largest_three_digit_dt_the_gains_support(gains, dt, advised):
    """The advised dt is the largest value of three significant digits that every joint of
    every rate gain supports: accepted as printed, one unit of its last digit more refused;
    the refusal's g*dt is the largest joint's.  Hand-made Params get the same advice."""
    msg = _raises({"gains": gains, "sim": {"dt": dt, "duration": 1000 * dt}}, "use dt <=")
    got = float(re.search(r"use dt <= ([0-9.e+-]+) s", msg).group(1))
    assert got == advised
    key = re.match(r"\[gains\] (\w+) = ", msg).group(1)
    peak = float(np.max(hj.default_config().with_values({"gains": gains}).gains[key]))
    assert f"{key}*dt = {peak * dt:.3g} " in msg
    hj.load_config(overrides={"gains": gains, "sim": {"dt": got, "duration": 1000 * got}})
    above = advised + 10.0 ** (math.floor(math.log10(advised)) - 2)
    _raises({"gains": gains, "sim": {"dt": above, "duration": 1000 * above}}, "use dt <=")
    with pytest.raises(ValueError, match=rf"use dt <= {got:.3g} s"):
        check_values(hj.default_config().with_values({"gains": gains}).params("C1"), dt)


def test_the_whole_number_sim_ranges_include_both_ends():
    """[sim] hidden2 / hidden3 take [1, 1024] and seed [0, 2^31), as the refusals say: each
    end is accepted, one past it refused."""
    cfg = hj.default_config()
    for key in ("hidden2", "hidden3"):
        for ok in (1, 1024):
            assert cfg.with_sim(**{key: ok}).sim[key] == ok
        for bad in (0, 1025):
            _raises({"sim": {key: bad}}, f"[sim] {key} = {bad}: expected a whole number in [1, 1024]")
    for ok in (0, 2 ** 31 - 1):
        assert cfg.with_sim(seed=ok).sim["seed"] == ok
    for bad in (-1, 2 ** 31):
        _raises({"sim": {"seed": bad}}, f"[sim] seed = {bad}: expected a whole number in [0, 2^31)")


def test_written_toml_names_every_key_even_at_its_default(tmp_path):
    """to_toml writes every [sim] key and every key of every section, those at MODEL.md's
    default too: read back over another base (compare's record_every = 100) a config.toml
    still repeats its own run rather than taking the base's value."""
    import tomllib
    cfg = hj.default_config()
    d = tomllib.loads(cfg.to_toml())
    assert set(d["sim"]) == set(SIM_DEFAULTS)
    # a controller table only where it overrides [gains] (MODEL.md's C2: k3); C1 and C3 have none
    assert set(d) == {"hydrojax", "sim", "plant", "nominal", "scenario", "gains", "C2"}
    for sec in ("plant", "nominal", "scenario", "gains"):
        assert set(d[sec]) == set(SCHEMA[sec]), sec
    (tmp_path / "c.toml").write_text(cfg.to_toml())
    back = hj.load_config(tmp_path / "c.toml", base=hj.default_config().with_sim(record_every=100, seed=4))
    assert back.sim["record_every"] == 1 and back.sim["seed"] == 0


def test_a_config_keeps_its_own_copy_of_a_callers_array():
    """with_values copies an array it is given: the caller changing it afterwards changes
    neither the validated Config nor the Params it makes."""
    a = np.array([80.0, 500.0])
    cfg = hj.default_config().with_values({"gains": {"wc1": a}})
    a[:] = 1e9
    assert cfg.gains["wc1"].tolist() == [80.0, 500.0]
    assert np.asarray(cfg.params("C1").gains.wc1).tolist() == [80.0, 500.0]


@pytest.mark.parametrize("section,key,value", [
    ("plant", "theta0", -0.1), ("nominal", "theta0", -0.1), ("scenario", "fd_amp", [-200.0, -150.0]),
    ("scenario", "fd_phase", -1.0), ("scenario", "Qd_amp", [-1.2e-6, -8e-6]), ("scenario", "Qd_phase", -1.0),
    ("scenario", "Fe_coef", [-0.5] * 6), ("scenario", "Qe1_coef", [-1e-6, -6e-20, -3.5e-9]),
    ("scenario", "Qe2_coef", [-8e-6, -1e-20, -3.5e-9]), ("scenario", "cmd_amp", [-0.42, -0.22]),
    ("scenario", "q0", [-0.1, -0.2]), ("scenario", "qdot0", [-0.1, -0.2]), ("scenario", "cmd_offset", [-0.1, -0.5])])
def test_signed_values_take_a_negative_one(section, key, value):
    """A mounting angle, a disturbance's amplitude and phase, an unmodelled-term coefficient
    or a command amplitude has a sign (MODEL.md sec. 6 "any"): a negative one is accepted as is."""
    assert SCHEMA[section][key][2] == "any"
    cfg = hj.load_config(overrides={section: {key: value}})
    np.testing.assert_array_equal(getattr(cfg, section)[key], value)


def test_scenario_and_leakage_defaults_are_model_md_tables():
    """MODEL.md sec. 6's [scenario] values (chamber A's flow disturbance before B's, Fe's
    six and Qe's three coefficients in the order of the formulas), sec. 1.8's noise and
    sec. 2.8's leakages (g = 0.1 for all)."""
    cfg = hj.default_config()
    s = cfg.scenario
    for key, val in {"fd_amp": (200, 150), "fd_freq": (1, 1), "fd_phase": (0, 0), "Qd_amp": (1.2e-6, 8e-6),
                     "Fe_coef": (0.5, 2, 1.5, 0.5, 2, 1.5), "Qe1_coef": (1e-6, 6e-20, 3.5e-9),
                     "Qe2_coef": (8e-6, 1e-20, 3.5e-9), "sigma_q": (2e-5, 2e-5), "cmd_amp": (0.42, 0.22),
                     "cmd_freq": (1.25, 2.2), "cmd_offset": (1.05, 0.5), "qdot0": (0, 0)}.items():
        np.testing.assert_array_equal(s[key], val, err_msg=key)
    assert (float(s["Qd_freq"]), float(s["Qd_phase"]), float(s["sigma_P"]), float(s["cmd_rate"])) == (1, 0, 2e4, 0.5)
    assert [float(cfg.gains[k]) for k in ("g_W2", "g_V2", "g_W3", "g_V3", "g_dc")] == [0.1] * 5


def test_a_steady_flow_disturbance_is_allowed_and_a_negative_frequency_is_not():
    """Qd_freq = 0 (with Qd_phase = pi/2: a constant leak into each chamber) is a valid
    disturbance, like fd_freq = 0; a negative frequency is refused."""
    assert SCHEMA["scenario"]["Qd_freq"][2] == "nonneg"
    cfg = hj.load_config(overrides={"scenario": {"Qd_freq": 0.0, "Qd_phase": math.pi / 2}})
    assert float(cfg.params("C1").scenario.Qd_freq) == 0.0
    _raises({"scenario": {"Qd_freq": -1.0}}, "[scenario] Qd_freq", ">= 0")


# --------------------------------------------------------------------------
# the one_link arm, controller tables, float32 leaves, and hand-made Params
# checked at the Config's boundaries and in a batch
# --------------------------------------------------------------------------

def test_a_one_link_config_keeps_its_values_through_later_edits(tmp_path):
    """An arm that is not the default is rebuilt from its defaults only when the arm changes:
    a one_link config edited again (with_sim, with_values, a file over it as base) keeps
    every value set before."""
    one = hj.default_config("one_link").with_values({"gains": {"k1": 70.0}, "plant": {"beta": 1.1e9},
                                                     "C2": {"k3": 360.0}})
    for again in (one.with_sim(seed=3), one.with_values({"scenario": {"sigma_q": 1e-4}}),
                  hj.load_config(overrides={"sim": {"noise": False}}, base=one)):
        assert again.n_joints == 1
        assert again.gains["k1"].tolist() == [70.0] and float(again.plant["beta"]) == 1.1e9
        assert again.gains_for("C2")["k3"].tolist() == [360.0]
    (tmp_path / "one.toml").write_text(one.to_toml())
    back = hj.load_config(tmp_path / "one.toml").with_sim(duration=0.5)
    assert back.gains["k1"].tolist() == [70.0] and back.gains_for("C2")["k3"].tolist() == [360.0]
    # the arm changed back: two_link's own defaults, not one_link's values
    two = one.with_sim(arm="two_link")
    assert two.gains["k1"].tolist() == [80.0, 500.0] and two.gains_for("C2")["k3"].tolist() == [350.0, 350.0]


def test_an_edit_of_a_controller_table_leaves_the_config_it_started_from_unchanged():
    """with_values builds new controller tables: the base's [C2] (MODEL.md's k3 = 350) and
    its absent [C3] stay as they were after an edit, accepted or refused."""
    base = hj.default_config()
    edited = base.with_values({"C2": {"k3": 400.0}, "C3": {"wo1": 300.0}})
    assert edited.gains_for("C2")["k3"].tolist() == [400.0, 400.0]
    assert edited.gains_for("C3")["wo1"].tolist() == [300.0, 300.0]
    with pytest.raises(hj.ConfigError):
        base.with_values({"C3": {"k1": [-1.0, 1.0]}})
    assert base.gains_for("C2")["k3"].tolist() == [350.0, 350.0]
    assert base.gains_for("C3")["wo1"].tolist() == [350.0, 350.0] and "wo1" not in base.controllers.get("C3", {})
    assert np.asarray(base.params("C2").gains.k3).tolist() == [350.0, 350.0]


def test_a_valve_range_set_in_a_controller_table_must_be_ordered():
    """[C3] u_lo / u_hi override [gains]' for C3 alone: that controller's range is checked."""
    msg = _raises({"C3": {"u_lo": 10.0, "u_hi": -10.0}}, "[gains] with [C3] u_lo = [10.0, 10.0]", "need u_lo < u_hi")
    assert "u_hi = [-10.0, -10.0]" in msg
    _raises({"C2": {"u_hi": [10.0, -10.0]}}, "[gains] with [C2]", "u_lo < u_hi")
    cfg = hj.load_config(overrides={"C3": {"u_lo": -8.0, "u_hi": 9.0}})
    assert np.asarray(cfg.params("C3").gains.u_hi).tolist() == [9.0, 9.0]
    assert np.asarray(cfg.params("C1").gains.u_hi).tolist() == [10.0, 10.0]


def test_the_initial_state_is_checked_with_the_true_plant_not_the_nominal_model():
    """The run's health check at t = 0 sees the true plant: a heavy payload there needs a
    balancing pressure above Ps (refused); the same payload in the controller's [nominal]
    model alone leaves the plant's start healthy."""
    with pytest.raises(hj.ConfigError, match=r"pressure outside \[Pr, Ps\] = \[0, 5e\+06\] Pa"):
        hj.default_config().with_values({"plant": {"JL": 200.0}}).check_initial_state()
    hj.default_config().with_values({"nominal": {"JL": 200.0}}).check_initial_state()


def test_float32_params_are_float32_in_every_leaf():
    """[sim] dtype = 'float32' makes every leaf float32, the controller's variant flags too
    (a float64 flag would promote the float32 step, or be refused by strict promotion)."""
    for c in ("C1", "C2", "C3"):
        p = hj.default_config().with_sim(dtype="float32").params(c)
        assert {str(x.dtype) for x in jax.tree_util.tree_leaves(p)} == {"float32"}, c
        p64 = hj.default_config().params(c)
        assert {str(x.dtype) for x in jax.tree_util.tree_leaves(p64)} == {"float64"}, c
        assert {str(x.dtype) for x in jax.tree_util.tree_leaves(hj.default_config().params(c, dtype=jnp.float32))} \
            == {"float32"}, c


def test_a_float32_refusal_in_a_c3_table_names_it_and_the_float64_way_out():
    """Every controller table is held to the dtype's range, C3's too, and the float32
    refusal names the way out."""
    for table, needle in (({"C3": {"M_W2": 1e39}}, "[C3] M_W2 = "), ({"C3": {"e0": 1e-40}}, "[C3] e0 = ")):
        hj.load_config(overrides=table)  # float64 holds it
        msg = _raises({**table, "sim": {"dtype": "float32"}}, needle, "float32")
        assert msg.endswith("(or [sim] dtype = 'float64')")
    msg = _raises({"plant": {"beta": 1e39}, "sim": {"dtype": "float32"}}, "largest float32")
    assert msg.endswith("(or [sim] dtype = 'float64')")
    msg = _raises({"plant": {"kq": 1e-310}}, "[plant] kq", "smallest normal float64")  # float64: no way out named
    assert "(or [sim] dtype" not in msg


def test_check_values_holds_hand_made_params_to_the_configs_boundaries():
    """check_values accepts what a Config accepts and refuses what it refuses, at the
    boundaries: the nominal Pr = Ps/2 (accepted), an empty valve range u_lo = u_hi
    (refused), and the floor's reference is the nominal model's Ps, not the plant's."""
    half = hj.default_config().with_values({"nominal": {"Pr": 2.5e6}})
    check_values(half.params("C1"), 1e-4)
    p = hj.default_config().params("C1")
    empty = dataclasses.replace(p, gains=dataclasses.replace(p.gains, u_lo=jnp.asarray([-10.0, 5.0]),
                                                             u_hi=jnp.asarray([10.0, 5.0])))
    with pytest.raises(ValueError,
                       match=r"^Params\.gains\.u_hi = \[10\.0, 5\.0\]: must exceed u_lo = \[-10\.0, 5\.0\]$"):
        check_values(empty, 1e-4)
    # a plant supplied at 4 MPa (Ps/2 = 2 MPa) under a model with Ps = 5 MPa and Pr = 2.2 MPa:
    # the Config accepts it, and so does check_values
    mixed = hj.default_config().with_values({"plant": {"Ps": 4e6}, "nominal": {"Pr": 2.2e6}})
    check_values(mixed.params("C1"), 1e-4)
    nom = dataclasses.replace(p, nominal=dataclasses.replace(p.nominal, Ps=jnp.asarray(4e6), Pr=jnp.asarray(2.2e6)))
    with pytest.raises(ValueError, match=r"nominal\.Pr = 2200000\.0: must be <= Ps/2.*\(Ps/2 = 2000000\.0\)$"):
        check_values(nom, 1e-4)


def test_check_values_of_a_batch_names_the_realization_beyond_the_rk4_margin():
    """A rate gain beyond the margin (wc2 dt = 2, above 0.5 x 2.785 but inside RK4's own
    limit) in realization 2 of three: that realization and its values are named."""
    p = hj.default_config().params("C1")
    fast = dataclasses.replace(p, gains=dataclasses.replace(p.gains, wc2=jnp.asarray([3200.0, 2e4])))
    with pytest.raises(ValueError, match=r"^Params\.gains\.wc2 = \[3200\.0, 20000\.0\] in realization 2 of the "
                                         r"batch: wc2\*dt exceeds 1\.39 .* at dt = 0\.0001"):
        check_values(stack_params([p, p, fast]), 1e-4, batch=3)
    check_values(stack_params([p, p, fast]), 5e-5, batch=3)  # 2e4 x 5e-5 = 1.0: inside


def test_a_negative_value_beyond_the_float32_range_is_refused_too():
    """A signed key ("any") holds a large negative value in float64, which float32 makes -inf."""
    table = {"scenario": {"fd_amp": [-1e39, 1.0]}}
    hj.load_config(overrides=table)
    msg = _raises({**table, "sim": {"dtype": "float32"}}, "[scenario] fd_amp = [-1e+39, 1.0]", "largest float32")
    assert "|value| <=" in msg


def test_check_values_skips_params_with_any_traced_leaf():
    """Under a transformation of some leaves only (a gradient in k1, the others closed over
    as constants), the traced leaf has no value: the check is skipped, not a tracer error."""
    p = hj.default_config().params("C1")

    def f(k1):
        check_values(dataclasses.replace(p, gains=dataclasses.replace(p.gains, k1=k1)), 1e-4)
        return jnp.sum(k1)

    assert float(jax.jit(f)(p.gains.k1)) == 580.0
    np.testing.assert_array_equal(jax.grad(f)(p.gains.k1), [1.0, 1.0])


@pytest.mark.parametrize("q0,qdot0,reason", [([2.6], [0.0], "link over centre"), ([1.0], [150.0], "runaway joint rate"),
                                             (None, None, None), ([2.0], [0.0], None)])
def test_the_initial_state_of_a_one_link_arm_is_checked_with_its_own_arm(q0, qdot0, reason):
    """A one_link config is checked as one link (its own geometry, one joint): the defaults
    and q0 = 2.0 (which fails for two links, link 2's load added) pass, a link over centre
    or a runaway rate is refused naming q0."""
    cfg = hj.default_config("one_link")
    if q0 is not None:
        cfg = cfg.with_values({"scenario": {"q0": q0, "qdot0": qdot0}})
    if reason is None:
        cfg.check_initial_state()
    else:
        with pytest.raises(hj.ConfigError, match=r"\[scenario\] q0 = \[.*\] rad.*" + reason):
            cfg.check_initial_state()


# --------------------------------------------------------------------------
# the parameter pytrees (_pytree.pytree_dataclass)
# --------------------------------------------------------------------------

def test_parameter_pytrees_are_frozen_and_flatten_in_field_order():
    """Frozen: a Params shared by a Config's calls cannot be edited in place (replace makes a
    new one). Their leaves come in field order, the order tuning's checkpoints store leaves in
    (``name/j``), and unflatten puts each leaf back under its own field."""
    p = hj.default_config().params("C1")
    for tree in (p, p.plant, p.scenario, p.gains, p.variant):
        field = dataclasses.fields(tree)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(tree, field, getattr(tree, field))
    v = hj.Variant(use_nn=jnp.asarray(1.0), use_zhate=jnp.asarray(2.0), use_esat=jnp.asarray(3.0))
    leaves, treedef = jax.tree_util.tree_flatten(v)
    assert [float(x) for x in leaves] == [1.0, 2.0, 3.0]
    assert treedef.num_leaves == 3 and treedef.num_nodes == 4  # every field a child leaf, no static meta
    back = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(7.0), jnp.asarray(8.0), jnp.asarray(9.0)])
    assert (float(back.use_nn), float(back.use_zhate), float(back.use_esat)) == (7.0, 8.0, 9.0)
    # fields (so leaves) in SCHEMA's order, the names' single source
    for cls, group in ((hj.PlantParams, "plant"), (hj.ScenarioParams, "scenario"), (hj.Gains, "gains")):
        assert [f.name for f in dataclasses.fields(cls)] == list(SCHEMA[group]), group
    names = [f.name for f in dataclasses.fields(hj.Gains)]
    leaves = jax.tree_util.tree_leaves(p.gains)
    for name, leaf in zip(names, leaves, strict=True):
        assert leaf is getattr(p.gains, name), name
    # a Params' leaves: plant, nominal, scenario, gains, variant, each in its own field order
    n_plant, n_sc = len(dataclasses.fields(hj.PlantParams)), len(dataclasses.fields(hj.ScenarioParams))
    flat = jax.tree_util.tree_leaves(p)
    assert flat[0] is p.plant.g and flat[n_plant] is p.nominal.g and flat[2 * n_plant] is p.scenario.fd_amp
    assert flat[2 * n_plant + n_sc] is p.gains.k1 and flat[-3] is p.variant.use_nn
