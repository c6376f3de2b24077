"""Distribution files: parsing, every error naming its key, and the draws themselves."""
import math
import tomllib

import numpy as np
import pytest

import hydrojax as hj
from hydrojax import ConfigError
from hydrojax import distributions as dd

CFG = hj.default_config()


def _dist(table):
    return dd.load_distribution(table, CFG)


def _law(**kw):
    return {"plant": {"beta": kw}}


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("table, needle", [
    ({"plant": {"betta": {"law": "scale", "lo": 0.5, "hi": 2}}}, r"\[plant.betta\]"),
    ({"scenario": {"fd_ampl": {"law": "scale", "lo": 0.5, "hi": 2}}}, r"\[scenario.fd_ampl\]"),
    ({"plants": {"beta": {"law": "scale", "lo": 0.5, "hi": 2}}}, r"\[plants\]"),
    ({"nominal": {"beta": {"law": "scale", "lo": 0.5, "hi": 2}}}, r"\[nominal\] cannot be perturbed"),
    ({"gains": {"k1": {"law": "scale", "lo": 0.5, "hi": 2}}}, r"\[gains\] cannot be perturbed"),
    (_law(law="gaussian", mean=1, std=1), r"\[plant.beta\] law = 'gaussian' is unknown"),
    (_law(lo=0.5, hi=2), r"\[plant.beta\] needs law"),
    (_law(law="scale", lo=1.3, hi=0.7), r"\[plant.beta\] scale: lo = 1.3 must be < hi = 0.7"),
    (_law(law="uniform", lo=1e9, hi=1e9), r"\[plant.beta\] uniform: lo = 1e\+09 must be < hi"),
    (_law(law="normal", mean=1e9, std=-1), r"\[plant.beta\] normal: std = -1 must be >= 0"),
    (_law(law="normal", mean=1e9, std=1e7, min=2e9, max=1e9), r"\[plant.beta\] normal: min"),
    (_law(law="lognormal", mu=20, sigma=-0.1), r"\[plant.beta\] lognormal: sigma = -0.1"),
    (_law(law="scale", lo=0.5), r"\[plant.beta\] law 'scale' needs lo and hi; hi is missing"),
    (_law(law="scale", lo=0.5, hi=2, std=1), r"\[plant.beta\] has unknown field 'std'"),
    (_law(law="scale", lo="a", hi=2), r"\[plant.beta\] lo = 'a': expected a number"),
    (_law(law="scale", lo=[0.5, 0.6], hi=2), r"\[plant.beta\] lo has 2 values; the key is a single number"),
    ({"plant": {"Bv": {"law": "scale", "lo": [0.5, 0.6, 0.7], "hi": 2}}}, r"\[plant.Bv\] lo has 3 values"),
    ({"plant": {"Bv": {"law": "scale", "lo": [0.5, 3.0], "hi": 2}}},
     r"\[plant.Bv\] \[element 1\] scale: lo = 3 must be < hi = 2"),
    ({"plant": {"Bv": {"per_joint": [{"law": "nominal"}]}}}, r"\[plant.Bv\] per_joint has 1 laws"),
    ({"plant": {"Bv": {"per_joint": [{"law": "nominal"}, {"law": "scale", "lo": 2, "hi": 1}]}}},
     r"\[plant.Bv\] per_joint\[1\] scale: lo = 2"),
    ({"plant": {"Bv": {"per_joint": [{"law": "nominal"}] * 2, "law": "scale"}}}, r"\[plant.Bv\] has both"),
    ({"plant": {"beta": {"per_joint": [{"law": "nominal"}]}}}, r"\[plant.beta\] is a single number"),
    ({"plant": {"Bv": {"law": "scale", "lo": 0.5, "hi": 2, "common": "yes"}}}, r"\[plant.Bv\] common"),
    ({"plant": {"JL": {"law": "uniform", "lo": -1, "hi": 25}}}, r"\[plant.JL\] uniform can draw -1 .* >= 0"),
    ({"plant": {"beta": {"law": "scale", "lo": -0.1, "hi": 1.3}}}, r"\[plant.beta\] scale can draw .* > 0"),
    ({"plant": {"beta": {"law": "scale", "lo": 0.0, "hi": 1.3}}}, r"\[plant.beta\] scale can draw 0 but beta must be > 0"),
    ({"plant": {"beta": {"law": "normal", "mean": 1e9, "std": 5e8}}}, r"\[plant.beta\] normal .* min ="),
    ({"plant": {"Ps": {"law": "uniform", "lo": 1e5, "hi": 1e6}, "Pr": {"law": "uniform", "lo": 0, "hi": 2e5}}},
     r"\[plant.Ps\] / \[plant.Pr\]"),
    ({"noise": {"enabled": "on"}}, r"\[noise\] enabled"),
    ({"noise": {"seed": -3}}, r"\[noise\] seed"),
    ({"noise": {"sigma": 1}}, r"\[noise\] has unknown field 'sigma'"),
    ({"distribution": {"title": "x"}}, r"\[distribution\] has unknown field 'title'"),
    ({"plant": {"beta": 1.0}}, r"\[plant.beta\] must be a table"),
    # exp(700 + 8 * 10) is beyond the largest float64: a clear error, not an OverflowError
    (_law(law="lognormal", mu=700, sigma=10), r"\[plant.beta\] lognormal: mu \+ 8 sigma = 780 .* <= 709\.78"),
    (_law(law="lognormal", mu=-800, sigma=1),
     r"\[plant.beta\] lognormal: mu - 8 sigma = -808, .* beta must be > 0; raise mu or lower sigma"),
    ({"plant": {"Ps": {"law": "lognormal", "mu": 800, "sigma": 0}}}, r"\[plant.Ps\] lognormal: mu \+ 8 sigma"),
    ({"scenario": {"fd_amp": {"law": "scale", "lo": 0.5, "hi": 1e307}}},
     r"\[scenario.fd_amp\] \[element 0\] scale can draw .* beyond the largest float64"),
    ({"distribution": {"name": 5}}, r"\[distribution\] name = 5: expected a string"),
    ({"distribution": {"name": "  "}}, r"\[distribution\] name = '  ': expected a non-empty string"),
    ({"distribution": {"description": ["a"]}}, r"\[distribution\] description = \['a'\]: expected a string"),
    ({"plant": {"Fc": {"law": "normal", "mean": 5.0, "std": 1.0, "max": [9.0, 4.5]}}},
     r"\[plant.Fc\] \[element 1\] normal: mean = 5 must lie in \[min, max\] = \[-inf, 4\.5\]"),
    ({"plant": {"Fc": {"law": "normal", "mean": 5.0, "std": 1.0, "min": 6.0}}},
     r"\[plant.Fc\] normal: mean = 5 must lie in \[min, max\] = \[6, inf\]"),
    ({"plant": {"Bv": {"law": "normal", "mean": [30.0, 10.0], "std": [1.0, -1.0]}}},
     r"\[plant.Bv\] \[element 1\] normal: std = -1 must be >= 0"),
    ({"plant": {"JL": {"law": "normal", "mean": 15.0, "std": 5.0}}},
     r"\[plant.JL\] normal can draw -25 but JL must be >= 0; a normal law reaches it within 8 std: truncate it "
     r"with min = 0"),
    ({"plant": {"Bv": {"per_joint": [{"law": "scale", "lo": 0.5, "hi": 2.0, "common": True}, {"law": "nominal"}]}}},
     r"\[plant.Bv\] per_joint\[0\] has unknown field 'common'"),
])
def test_every_error_names_its_key(table, needle):
    with pytest.raises(ConfigError, match=needle):
        _dist(table)


def test_a_lognormal_is_checked_in_the_simulation_dtype():
    """The drawn values are cast to [sim] dtype: exp(mu + 8 sigma) must stay finite in it and, for a
    key that must be > 0, exp(mu - 8 sigma) must stay a normal number (not 0); the message names
    mu and sigma (a lognormal has no bounds)."""
    big = {"scenario": {"fd_amp": {"law": "lognormal", "mu": 80.0, "sigma": 1.0}}}  # up to e^88 = 1.7e38
    huge = {"scenario": {"fd_amp": {"law": "lognormal", "mu": 81.0, "sigma": 1.0}}}  # up to e^89 = 4.5e38
    f32 = CFG.with_sim(dtype="float32")
    dd.load_distribution(big, f32)
    dd.load_distribution(huge, CFG)
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] .*lognormal: mu \+ 8 sigma = 89 .* float32 .* "
                                          r"<= 88\.72.*; lower mu or sigma"):
        dd.load_distribution(huge, f32)
    small = {"plant": {"kq": {"law": "lognormal", "mu": -80.0, "sigma": 0.5}}}  # down to e^-84 = 3.3e-37
    dd.load_distribution(small, f32)
    tiny = {"plant": {"kq": {"law": "lognormal", "mu": -80.0, "sigma": 1.0}}}  # down to e^-88 = 6e-39
    dd.load_distribution(tiny, CFG)
    with pytest.raises(ConfigError, match=r"\[plant.kq\] .*lognormal: mu - 8 sigma = -88, .* smallest normal float32 "
                                          r".* raise mu or lower sigma") as err:
        dd.load_distribution(tiny, f32)
    assert "bounds" not in str(err.value)


def test_errors_from_files_and_names(tmp_path):
    with pytest.raises(ConfigError, match="'nope'"):
        dd.load_distribution("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant.beta\nlaw = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        dd.load_distribution(bad)
    bad.write_text('[plant.beta]\nlaw = "scale"\nlo = 2.0\nhi = 1.0\n')
    with pytest.raises(ConfigError, match=r"\[plant.beta\] scale: lo = 2"):
        dd.load_distribution(bad)
    with pytest.raises(ConfigError) as err:  # a file's error names the file: tune reads two that have [plant]
        dd.load_distribution(bad, CFG)
    assert str(err.value).startswith(f"distribution file {str(bad)!r}: [plant.beta] scale: lo = 2")
    bad.write_text('[plant.beta]\nlaw = "lognormal"\nmu = 700\nsigma = 10\n')  # was an OverflowError
    with pytest.raises(ConfigError, match=r"\[plant.beta\] lognormal: mu \+ 8 sigma = 780"):
        dd.load_distribution(bad, CFG)
    bad.write_text('[distribution]\nname = 5\n')
    with pytest.raises(ConfigError, match=r"\[distribution\] name = 5"):
        dd.load_distribution(bad)
    bad.write_text('[distribution]\nname = "mine"\n')
    assert dd.load_distribution(bad).name == "mine"
    # a packaged distribution's error is its table's alone (the user named no file)
    f32 = hj.load_config(overrides={"sim": {"dtype": "float32"}, "plant": {"beta": 3e38}})
    with pytest.raises(ConfigError) as err:
        dd.load_distribution("robustness", f32)
    assert str(err.value).startswith("[plant.beta] scale can draw ")
    with pytest.raises(TypeError, match="distribution: expected a packaged name, the path of a TOML file, "
                                        "a mapping of TOML tables or a Distribution; got int"):
        dd.load_distribution(3)  # was "expected str, bytes or os.PathLike object, not int"


def test_per_joint_count_follows_the_arm():
    cfg1 = hj.default_config("one_link")
    table = {"plant": {"Bv": {"law": "scale", "lo": [0.5, 0.6], "hi": 2.0}}}
    with pytest.raises(ConfigError, match=r"\[plant.Bv\] lo has 2 values; expected .* \(1\)"):
        dd.load_distribution(table, cfg1)
    d2 = dd.load_distribution(table)  # read for the 2-DOF arm ...
    with pytest.raises(ConfigError, match=r"\[plant.Bv\] was read for 2"):
        d2.check(cfg1)  # ... then checked against a 1-DOF config


def test_lognormal_is_allowed_where_a_key_must_be_positive():
    # exp(N(mu, sigma^2)) > 0 everywhere: accepted for beta (> 0) and kq (> 0), and drawn so
    d = _dist({"plant": {"beta": {"law": "lognormal", "mu": math.log(1.26e9), "sigma": 0.1},
                         "kq": {"law": "lognormal", "mu": math.log(3e-8), "sigma": 0.05}}})
    x = dd.draw(d, CFG, 5, np.arange(2000))
    assert x["beta"].min() > 0 and abs(np.log(x["beta"]).std() - 0.1) < 0.01
    assert x["kq"].min() > 0 and abs(np.log(x["kq"]).mean() - math.log(3e-8)) < 0.01
    # ... but its range (8 std of the exponent) still counts where two keys must not cross
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\]"):
        _dist({"plant": {"Ps": {"law": "lognormal", "mu": math.log(5e6), "sigma": 0.5},  # down to 9.2e4 Pa
                         "Pr": {"law": "uniform", "lo": 0.0, "hi": 2e5}}})
    _dist({"plant": {"Ps": {"law": "lognormal", "mu": math.log(5e6), "sigma": 0.2},  # down to 1.0e6 Pa
                     "Pr": {"law": "uniform", "lo": 0.0, "hi": 2e5}}})


# ----------------------------------------------------------------------------- the packaged default
def test_robustness_distribution_is_the_documented_one():
    d = dd.load_distribution("robustness", CFG)
    expect = {"beta": ("scale", 0.7, 1.3), "JL": ("uniform", 5.0, 25.0), "Ctl": ("scale", 0.5, 2.0),
              "kq": ("scale", 0.9, 1.1), "Bv": ("scale", 0.5, 2.0), "Fc": ("scale", 0.5, 2.0),
              "fd_amp": ("scale", 0.5, 1.5), "fd_freq": ("uniform", 0.5, 2.0),
              "fd_phase": ("uniform", 0.0, 2 * math.pi), "Qd_amp": ("scale", 0.5, 1.5),
              "Qd_freq": ("uniform", 0.5, 2.0), "Qd_phase": ("uniform", 0.0, 2 * math.pi),
              "q0": ("offset", -0.05, 0.05)}
    for key, (law, lo, hi) in expect.items():
        for el in d.entry(key).laws:
            assert (el.law, el.a, el.b) == (law, lo, hi), key
    assert set(d.names) == set(expect)  # nothing else drawn
    assert not any(e.common for e in d.entries)  # each element its own draw
    assert d.name == "robustness" and d.description.startswith("beta x U(0.7,1.3)")
    assert d.noise == dd.NoiseSpec(enabled=True)  # noise on, from the sweep's own seed
    assert "robustness" in dd.packaged_distributions()
    assert "cheap_encoder" not in dd.packaged_distributions()  # a config, not a distribution


def test_round_trip_and_digest():
    d = dd.load_distribution("robustness", CFG)
    again = _dist(tomllib.loads(d.to_toml()))
    assert again.entries == d.entries and again.noise == d.noise and again.digest() == d.digest()
    table = tomllib.loads(d.to_toml())
    table["plant"]["beta"]["hi"] = 1.31
    assert _dist(table).digest() != d.digest()
    pj = _dist({"plant": {"Bv": {"per_joint": [{"law": "scale", "lo": 0.5, "hi": 2.0}, {"law": "nominal"}]}}})
    assert _dist(tomllib.loads(pj.to_toml())).entries == pj.entries


def test_every_law_field_round_trips_and_the_description_is_not_in_the_digest():
    """distribution.toml (what a sweep writes, and regenerates from) keeps every field of
    every law -- a normal's min and max, common, [noise] -- and the digest that decides
    resume ignores the free-text description only."""
    table = {"distribution": {"name": "x", "description": "first"},
             "plant": {"beta": {"law": "normal", "mean": 1.2e9, "std": 2e8, "min": 6e8, "max": 1.8e9},
                       "Ctl": {"law": "lognormal", "mu": -26.6, "sigma": 0.3},
                       "Bv": {"law": "scale", "lo": [0.5, 0.8], "hi": [2.0, 1.2], "common": True}},
             "scenario": {"q0": {"per_joint": [{"law": "offset", "lo": -0.05, "hi": 0.05}, {"law": "nominal"}]},
                          "fd_phase": {"law": "normal", "mean": -1.0, "std": 0.5, "min": -2.0, "max": 0.0}},
             "noise": {"enabled": False, "seed": 7, "common": True}}
    d = _dist(table)
    again = _dist(tomllib.loads(d.to_toml()))
    assert again.entries == d.entries and again.noise == d.noise and again.digest() == d.digest()
    beta = again.entry("beta").laws[0]
    assert (beta.lo, beta.hi) == (6e8, 1.8e9) and again.entry("Bv").common
    assert {(law.lo, law.hi) for law in again.entry("fd_phase").laws} == {(-2.0, 0.0)}  # bounds of <= 0 kept
    reworded = _dist({**table, "distribution": {"name": "x", "description": "second"}})
    assert reworded.digest() == d.digest()
    for change in ({"max": 1.7e9}, {"min": 7e8}):
        other = {**table, "plant": {**table["plant"], "beta": {**table["plant"]["beta"], **change}}}
        assert _dist(other).digest() != d.digest(), change


def test_noise_seed_is_a_31_bit_number():
    assert _dist({"noise": {"seed": 2 ** 31 - 1}}).noise.seed == 2 ** 31 - 1
    for bad in (2 ** 31, 2 ** 40, -1, 1.5, True):
        with pytest.raises(ConfigError, match=r"\[noise\] seed = .*\[0, 2\^31\)"):
            _dist({"noise": {"seed": bad}})


def test_drawn_supply_pressure_may_not_reach_the_drawn_return_pressure():
    """Ps drawn down to exactly Pr's largest draw is refused (Ps must exceed Pr); just above passes."""
    def table(ps_lo):
        return {"plant": {"Ps": {"law": "uniform", "lo": ps_lo, "hi": 1e6},
                          "Pr": {"law": "uniform", "lo": 0.0, "hi": 2e5}}}
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\].*\(2e\+05 <= 2e\+05 Pa\)"):
        _dist(table(2e5))
    _dist(table(2.0001e5))
    # Ps scaled from the config's [plant] value (2e5 x 0.7 = 1.4e5 <= 1.5e5), not from [nominal]'s 5e6
    cfg = CFG.with_values({"plant": {"Ps": 2e5}})
    laws = {"plant": {"Ps": {"law": "scale", "lo": 0.7, "hi": 1.0}, "Pr": {"law": "uniform", "lo": 0.0, "hi": 1.5e5}}}
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\].*\(1\.4e\+05 <= 1\.5e\+05 Pa\)"):
        dd.load_distribution(laws, cfg)
    dd.load_distribution(laws, CFG)


# ----------------------------------------------------------------------------- draws
def test_laws_draw_what_they_say():
    n = 4000
    d = _dist({"plant": {
        "beta": {"law": "scale", "lo": 0.7, "hi": 1.3},
        "JL": {"law": "uniform", "lo": 5.0, "hi": 25.0},
        "Bv": {"law": "normal", "mean": [30.0, 10.0], "std": [3.0, 1.0]},
        "Fc": {"law": "normal", "mean": 5.0, "std": 2.0, "min": 4.0, "max": 9.0},
        "Ctl": {"law": "lognormal", "mu": -26.6, "sigma": 0.25},
        "kq": {"per_joint": [{"law": "nominal"}, {"law": "offset", "lo": -1e-9, "hi": 1e-9}]}},
        "scenario": {"q0": {"law": "offset", "lo": -0.05, "hi": 0.05}}})
    x = dd.draw(d, CFG, 3, np.arange(n))
    r = x["beta"] / 1.26e9
    assert r.min() >= 0.7 and r.max() <= 1.3 and abs(r.mean() - 1.0) < 0.01
    assert x["JL"].min() >= 5 and x["JL"].max() <= 25 and abs(x["JL"].mean() - 15) < 0.3
    np.testing.assert_allclose(x["Bv"].mean(0), [30, 10], rtol=0.01)
    np.testing.assert_allclose(x["Bv"].std(0), [3, 1], rtol=0.05)
    assert x["Fc"].min() >= 4.0 and x["Fc"].max() <= 9.0
    # a normal N(5, 2) truncated to [4, 9] has mean 5 + 2 (phi(-0.5) - phi(2)) / (Phi(2) - Phi(-0.5))
    phi = lambda z: math.exp(-z * z / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    Phi = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))  # noqa: E731
    m = 5 + 2 * (phi(-0.5) - phi(2.0)) / (Phi(2.0) - Phi(-0.5))
    assert abs(x["Fc"].mean() - m) < 0.05
    ln = np.log(x["Ctl"])
    assert abs(ln.mean() + 26.6) < 0.02 and abs(ln.std() - 0.25) < 0.02
    assert np.array_equal(x["kq"][:, 0], np.full(n, 3.2e-8))
    assert np.abs(x["kq"][:, 1] - 2.2e-8).max() <= 1e-9 and np.ptp(x["kq"][:, 1]) > 1.9e-9
    dq = x["q0"] - np.array([math.pi / 3, 0.2])
    assert np.abs(dq).max() <= 0.05 and abs(np.corrcoef(dq.T)[0, 1]) < 0.05  # joints independent
    assert all(v.dtype == np.float64 for v in x.values())


def test_common_draws_one_variate_for_all_joints():
    d = _dist({"plant": {"Bv": {"law": "scale", "lo": 0.5, "hi": 2.0, "common": True}}})
    r = dd.draw(d, CFG, 0, np.arange(50))["Bv"] / np.array([30.0, 10.0])
    np.testing.assert_allclose(r[:, 0], r[:, 1], rtol=1e-15)
    assert np.ptp(r[:, 0]) > 1.0


def test_draw_depends_only_on_seed_and_index():
    d = dd.load_distribution("robustness", CFG)
    a = dd.draw(d, CFG, 7, np.arange(64))
    b = dd.draw(d, CFG, 7, np.array([40, 3, 63]))
    for k in a:
        assert np.array_equal(a[k][[40, 3, 63]], b[k]), k
    c = dd.draw(d, CFG, 8, np.arange(64))
    assert all(not np.any(a[k] == c[k]) for k in a)
    # adding a key changes no other key's draws
    t = tomllib.loads(d.to_toml())
    t["plant"]["Jm1"] = {"law": "scale", "lo": 0.9, "hi": 1.1}
    e = dd.draw(_dist(t), CFG, 7, np.arange(64))
    assert all(np.array_equal(a[k], e[k]) for k in a) and "Jm1" in e


def test_one_program_draws_every_length_and_chunk_boundaries_change_nothing():
    """Draws run in padded chunks: lengths across a chunk boundary give the same values bit for bit as one
    index at a time, and one compiled program serves them all."""
    d = _dist({"plant": {"beta": {"law": "scale", "lo": 0.7, "hi": 1.3},
                         "JL": {"law": "lognormal", "mu": 2.5, "sigma": 0.3}}})
    n = 2 * dd._CHUNK + 3
    keys_programs = dd._realization_keys._cache_size()  # other tests' programs, if this process ran them
    a = dd.draw(d, CFG, 11, np.arange(n))
    pick = np.array([n - 1, dd._CHUNK, dd._CHUNK - 1, 0])
    b = dd.draw(d, CFG, 11, pick)
    for k in a:
        assert a[k].shape[0] == n and np.array_equal(a[k][pick], b[k]), k
        assert all(np.array_equal(dd.draw(d, CFG, 11, [i])[k][0], a[k][i]) for i in pick), k
    keys = dd.realization_keys(11, np.arange(n))
    assert all(np.array_equal(dd.realization_keys(11, pick)[j], keys[j][pick]) for j in range(2))
    assert dd._draw_fn(d)._cache_size() == 1
    assert dd._realization_keys._cache_size() <= keys_programs + 1


def test_a_normal_is_checked_out_to_8_std():
    """An untruncated normal on a key that must be > 0: 8 std above 0 passes, 7.7 std is refused."""
    _dist({"plant": {"beta": {"law": "normal", "mean": 1e9, "std": 1.2e8}}})
    with pytest.raises(ConfigError, match=r"\[plant.beta\] normal can draw .* > 0"):
        _dist({"plant": {"beta": {"law": "normal", "mean": 1e9, "std": 1.3e8}}})


def test_a_normal_that_reaches_zero_is_told_a_truncation_that_works():
    """The refusal of a normal that can draw <= 0 on a key that must be > 0 advises a min
    (a tenth of the mean) that, taken as printed, is accepted; min = 0 is still refused."""
    law = {"law": "normal", "mean": 3.2e-8, "std": 2e-8}
    with pytest.raises(ConfigError, match=r"truncate it with a min > 0 .* min = 3\.2e-09") as err:
        _dist({"plant": {"kq": law}})
    advised = float(str(err.value).split("min = ")[-1].split()[0])
    _dist({"plant": {"kq": {**law, "min": advised}}})
    with pytest.raises(ConfigError, match=r"kq must be > 0"):
        _dist({"plant": {"kq": {**law, "min": 0.0}}})
    with pytest.raises(ConfigError, match=r"give it a mean > 0"):
        _dist({"plant": {"kq": {"law": "normal", "mean": -1e-8, "std": 1e-8}}})
    with pytest.raises(ConfigError, match=r"kq must be > 0; .* within 8 std: truncate it with a min > 0 \(min = 0 "
                                          r"can still draw 0\), or give it a mean > 0$"):  # no "min = 0 (a tenth)"
        _dist({"plant": {"kq": {"law": "normal", "mean": 0.0, "std": 1e-8}}})


def test_ranges_are_checked_against_the_configs_plant_value_not_the_nominal_one():
    cfg = CFG.with_values({"plant": {"Bv": [1.0, 1.0]}})  # [nominal] keeps (30, 10)
    with pytest.raises(ConfigError, match=r"\[plant.Bv\] .*offset can draw -4 but Bv must be >= 0; narrow the bounds$"):
        dd.load_distribution({"plant": {"Bv": {"law": "offset", "lo": -5.0, "hi": 5.0}}}, cfg)
    # a scale or uniform law is told to narrow its bounds too (truncation is a normal's advice)
    for law, drawn in (({"law": "scale", "lo": -0.5, "hi": 2.0}, "-0.5"),
                       ({"law": "uniform", "lo": -2.0, "hi": 2.0}, "-2")):
        with pytest.raises(ConfigError, match=rf"\[plant.Bv\] \[element 0\] {law['law']} can draw {drawn} but "
                                              r"Bv must be >= 0; narrow the bounds$"):
            dd.load_distribution({"plant": {"Bv": law}}, cfg)


def test_scale_and_offset_use_the_configs_plant_value():
    cfg = CFG.with_values({"plant": {"beta": 1.0e9}, "nominal": {"beta": 2.0e9}})
    d = dd.load_distribution({"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}}, cfg)
    x = dd.draw(d, cfg, 0, np.arange(100))["beta"]
    assert x.min() >= 0.9e9 and x.max() <= 1.1e9


def test_noise_keys():
    d = dd.load_distribution("robustness", CFG)
    k = dd.noise_keys(d, 0, np.arange(4))
    assert len({tuple(r) for r in k}) == 4
    import jax
    ref = np.asarray(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(0), 2))[1])
    assert np.array_equal(k[2], ref)
    common = _dist({"noise": {"common": True}})
    kc = dd.noise_keys(common, 0, np.arange(4))
    assert (kc == kc[0]).all()
    seeded = _dist({"noise": {"seed": 9}})
    ks = dd.noise_keys(seeded, 0, np.arange(4))
    assert not (ks == k).all(axis=1).any()
    assert np.array_equal(ks, dd.noise_keys(d, 9, np.arange(4)))
    # the parameter key is the other half: noise and parameter draws are independent streams
    assert not np.array_equal(np.asarray(dd.realization_keys(0, np.arange(4))[0]), k)


def test_noise_default_follows_the_config():
    d = _dist({})
    assert d.noise_enabled(CFG) is True and d.noise_enabled(CFG.with_sim(noise=False)) is False
    assert _dist({"noise": {"enabled": False}}).noise_enabled(CFG) is False


def test_draws_need_x64():
    import jax
    with jax.enable_x64(False):
        with pytest.raises(ConfigError, match="x64"):
            dd.draw(dd.load_distribution("robustness", CFG), CFG, 0, np.arange(2))


def test_perturbed_keys_draw_independent_variates():
    d = dd.load_distribution({"plant": {"JL": {"law": "uniform", "lo": 5.0, "hi": 25.0},
                                        "beta": {"law": "scale", "lo": 0.5, "hi": 1.5}}}, CFG)
    x = dd.draw(d, CFG, 0, np.arange(2000))
    u1 = (x["JL"] - 5.0) / 20.0
    u2 = (x["beta"] / CFG.plant["beta"] - 0.5) / 1.0
    assert not np.allclose(u1, u2) and abs(np.corrcoef(u1, u2)[0, 1]) < 0.1


def test_every_law_of_a_positive_key_is_checked_against_the_dtypes_smallest_normal():
    """Not only the lognormal: a uniform (scale, offset, normal) law whose lower end is > 0 but
    below float32's smallest normal number draws values the run flushes to 0."""
    tiny = {"plant": {"kq": {"law": "uniform", "lo": 1e-46, "hi": 2e-46}}}
    dd.load_distribution(tiny, CFG)  # float64 holds it
    with pytest.raises(ConfigError, match=r"\[plant.kq\] .*uniform can draw 1e-46, below the smallest normal "
                                          r"float32 number .* kq must be > 0"):
        dd.load_distribution(tiny, CFG.with_sim(dtype="float32"))
    scaled = {"plant": {"kq": {"law": "scale", "lo": 1e-31, "hi": 1.0}}}  # 3.2e-8 x 1e-31 = 3.2e-39
    with pytest.raises(ConfigError, match=r"\[plant.kq\] .*scale can draw 3\.2e-39, below the smallest normal"):
        dd.load_distribution(scaled, CFG.with_sim(dtype="float32"))
    dd.load_distribution({"plant": {"Ctl": {"law": "uniform", "lo": 0.0, "hi": 1e-40}}},
                         CFG.with_sim(dtype="float32"))  # >= 0 keys may be 0
    # so may a lognormal's draws on them (exp(-808) is 0 in float64, as the law's lower tail allows)
    dd.load_distribution({"plant": {"Ctl": {"law": "lognormal", "mu": -800.0, "sigma": 1.0}}}, CFG)
    tiny32 = float(np.finfo(np.float32).tiny)  # the smallest normal float32 number itself is accepted
    dd.load_distribution({"plant": {"kq": {"law": "uniform", "lo": tiny32, "hi": 2 * tiny32}}},
                         CFG.with_sim(dtype="float32"))


# --- key derivation, truncations, per-element checks and names (pinned by a mutation audit)
def test_draws_follow_the_documented_key_derivation():
    """Realization i of seed s: fold_in(PRNGKey(s), i) split in two, the first half the parameter
    key; key ``<section>.<key>`` draws from fold_in(that, crc32(name) & 0x7FFFFFFF) and element e
    from fold_in(that, e).  Pinned here: stored sweeps regenerate their realizations from it."""
    import zlib

    import jax
    d = _dist({"plant": {"beta": {"law": "scale", "lo": 0.7, "hi": 1.3}},
               "scenario": {"fd_phase": {"law": "uniform", "lo": 0.0, "hi": 2 * math.pi}}})
    idx = np.array([0, 5, 1000])
    x = dd.draw(d, CFG, 7, idx)

    def key(i, name, e):
        pk = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(7), i))[0]
        k = jax.random.fold_in(pk, zlib.crc32(name.encode()) & 0x7FFFFFFF)
        return jax.random.fold_in(k, e)

    def u(i, name, e):
        return float(jax.random.uniform(key(i, name, e), (), np.float64))

    for r, i in enumerate(idx):  # to rounding (XLA may contract lo + (hi - lo) * u)
        np.testing.assert_allclose(x["beta"][r], 1.26e9 * (0.7 + (1.3 - 0.7) * u(int(i), "plant.beta", 0)),
                                   rtol=1e-14)
        for e in (0, 1):
            np.testing.assert_allclose(x["fd_phase"][r, e], 2 * math.pi * u(int(i), "scenario.fd_phase", e),
                                       rtol=1e-14)
    # the normal, lognormal and truncated normal take their standard variate from the same keys
    d = _dist({"plant": {"Ctl": {"law": "lognormal", "mu": -26.6, "sigma": 0.25},
                         "Fc": {"law": "normal", "mean": 5.0, "std": 2.0, "min": 4.0, "max": 9.0}},
               "scenario": {"q0": {"law": "normal", "mean": [1.0, 0.2], "std": 0.01}}})
    x = dd.draw(d, CFG, 7, idx)

    def z(i, name, e):
        return float(jax.random.normal(key(i, name, e), (), np.float64))

    for r, i in enumerate(int(i) for i in idx):
        for e, mean in enumerate((1.0, 0.2)):
            np.testing.assert_allclose(x["Ctl"][r, e], math.exp(-26.6 + 0.25 * z(i, "plant.Ctl", e)), rtol=1e-13)
            np.testing.assert_allclose(x["q0"][r, e], mean + 0.01 * z(i, "scenario.q0", e), rtol=1e-14)
            t = jax.random.truncated_normal(key(i, "plant.Fc", e), -0.5, 2.0, (), np.float64)  # (4, 9) in std units
            np.testing.assert_allclose(x["Fc"][r, e], 5.0 + 2.0 * float(t), rtol=1e-14)


def test_a_normal_with_zero_std_draws_its_mean():
    d = _dist({"scenario": {"fd_phase": {"law": "normal", "mean": 0.5, "std": 0.0}}})
    x = dd.draw(d, CFG, 0, np.arange(5))["fd_phase"]
    assert x.shape == (5, 2) and (x == 0.5).all()
    # truncated too (its bounds in std units would divide by the zero std), on a bound or inside
    d = _dist({"scenario": {"fd_phase": {"law": "normal", "mean": 0.5, "std": 0.0, "min": 0.5, "max": 1.0}},
               "plant": {"Fc": {"law": "normal", "mean": 3.0, "std": 0.0, "min": 1.0}}})
    x = dd.draw(d, CFG, 0, np.arange(5))
    assert (x["fd_phase"] == 0.5).all() and (x["Fc"] == 3.0).all()


def test_normal_truncation_bounds_are_checked_at_their_edges():
    """min == max is refused; a mean on min or max (a half-normal) is accepted and drawn so."""
    with pytest.raises(ConfigError, match=r"\[plant.beta\] normal: min = 1\.2e\+09 must be < max = 1\.2e\+09"):
        _dist(_law(law="normal", mean=1.2e9, std=1e8, min=1.2e9, max=1.2e9))
    d = _dist({"plant": {"Fc": {"law": "normal", "mean": 4.0, "std": 2.0, "min": 4.0, "max": 9.0}},
               "scenario": {"fd_phase": {"law": "normal", "mean": 1.0, "std": 0.5, "min": -1.0, "max": 1.0}}})
    x = dd.draw(d, CFG, 1, np.arange(4000))
    assert x["Fc"].min() >= 4.0 and x["Fc"].max() <= 9.0 and x["fd_phase"].max() <= 1.0
    phi = lambda z: math.exp(-z * z / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    Phi = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))  # noqa: E731
    m = 4 + 2 * (phi(0.0) - phi(2.5)) / (Phi(2.5) - Phi(0.0))
    assert abs(x["Fc"].mean() - m) < 0.05


@pytest.mark.parametrize("lo, hi", [(0.05, -0.05), (0.05, 0.05)])
def test_an_offset_needs_lo_below_hi(lo, hi):
    with pytest.raises(ConfigError, match=rf"\[scenario.q0\] offset: lo = {lo:g} must be < hi = {hi:g}"):
        _dist({"scenario": {"q0": {"law": "offset", "lo": lo, "hi": hi}}})


def test_each_element_is_range_checked_against_its_own_config_value():
    cfg = CFG.with_values({"plant": {"Bv": [30.0, 1.0]}})
    with pytest.raises(ConfigError, match=r"\[plant.Bv\] \[element 1\] offset can draw -4 but Bv must be >= 0"):
        dd.load_distribution({"plant": {"Bv": {"law": "offset", "lo": -5.0, "hi": 5.0}}}, cfg)
    dd.load_distribution({"plant": {"Bv": {"law": "offset", "lo": -5.0, "hi": 5.0}}},
                         CFG.with_values({"plant": {"Bv": [30.0, 6.0]}}))


def test_drawn_arrays_are_writable_copies():
    x = dd.draw(_dist({"plant": {"JL": {"law": "uniform", "lo": 5.0, "hi": 25.0}}}), CFG, 0, np.arange(3))
    assert x["JL"].flags.writeable
    x["JL"][0] = 0.0
    assert x["JL"][0] == 0.0


def test_fixed_length_keys_keep_their_length_whatever_the_arm():
    """Fe_coef (6), Qe1_coef (3) and Qd_amp (2) are not per-joint: their length is theirs, on the
    2-DOF arm and on the 1-DOF one (where fd_amp has one element)."""
    d = _dist({"scenario": {"Fe_coef": {"law": "scale", "lo": 0.5, "hi": [1.5] * 6},
                            "Qe1_coef": {"law": "offset", "lo": -1e-7, "hi": 1e-7}}})
    assert d.entry("Fe_coef").shape == (6,) and len(d.entry("Fe_coef").laws) == 6
    x = dd.draw(d, CFG, 0, np.arange(200))
    assert x["Fe_coef"].shape == (200, 6) and x["Qe1_coef"].shape == (200, 3)
    r = x["Fe_coef"] / np.asarray(CFG.scenario["Fe_coef"])
    assert r.min() >= 0.5 and r.max() <= 1.5 and np.ptp(r, axis=0).min() > 0.8
    cfg1 = hj.default_config("one_link")
    d1 = dd.load_distribution({"scenario": {"Qd_amp": {"law": "scale", "lo": [0.5, 0.6], "hi": 1.5},
                                            "fd_amp": {"law": "scale", "lo": 0.5, "hi": 1.5}}}, cfg1)
    assert d1.entry("Qd_amp").shape == (2,) and d1.entry("fd_amp").shape == (1,)
    x1 = dd.draw(d1, cfg1, 0, np.arange(4))
    assert x1["Qd_amp"].shape == (4, 2) and x1["fd_amp"].shape == (4, 1)


def test_per_element_truncation_bounds_and_one_sided_truncations():
    """max (and min) given per joint truncate each joint by its own bound; a normal truncated on one
    side only keeps that side through distribution.toml and draws on that side."""
    d = _dist({"plant": {"Fc": {"law": "normal", "mean": [5.0, 2.0], "std": 1.0, "min": 0.0, "max": [9.0, 2.5]}},
               "scenario": {"fd_phase": {"law": "normal", "mean": 0.0, "std": 1.0, "max": 0.5},
                            "fd_amp": {"law": "normal", "mean": 200.0, "std": 10.0, "min": 190.0}}})
    assert [law.hi for law in d.entry("Fc").laws] == [9.0, 2.5]
    x = dd.draw(d, CFG, 2, np.arange(2000))
    assert x["Fc"][:, 1].max() <= 2.5 and x["Fc"][:, 0].max() > 2.5
    assert x["fd_phase"].max() <= 0.5 and x["fd_phase"].min() < -1.0
    assert x["fd_amp"].min() >= 190.0 and x["fd_amp"].max() > 210.0
    again = _dist(tomllib.loads(d.to_toml()))
    assert again.entries == d.entries and again.digest() == d.digest()
    law = again.entry("fd_phase").laws[0]
    assert (law.lo, law.hi) == (-math.inf, 0.5)
    assert again.entry("fd_amp").laws[0].lo == 190.0


def test_one_law_for_every_element_is_written_once():
    """distribution.toml (and the digest a stored sweep resumes by) writes a key with one law for
    all its elements as that law, not as per_joint."""
    d = dd.load_distribution("robustness", CFG)
    assert d.to_dict()["plant"]["Bv"] == {"law": "scale", "lo": 0.5, "hi": 2.0}
    assert d.to_dict()["scenario"]["q0"] == {"law": "offset", "lo": -0.05, "hi": 0.05}
    assert "per_joint" not in d.to_toml()


def test_common_noise_is_one_sequence_in_every_block():
    common = _dist({"noise": {"common": True}})
    a = dd.noise_keys(common, 3, np.arange(4))
    b = dd.noise_keys(common, 3, np.arange(256, 260))
    assert (a == a[0]).all() and np.array_equal(a, b)
    assert np.array_equal(a[0], dd.noise_keys(_dist({}), 3, np.arange(1))[0])
    # common with its own seed: one sequence, that seed's (not the sweep's)
    own = dd.noise_keys(_dist({"noise": {"common": True, "seed": 9}}), 3, np.arange(256, 259))
    assert (own == own[0]).all() and np.array_equal(own[0], dd.noise_keys(_dist({}), 9, np.arange(1))[0])
    assert not np.array_equal(own[0], a[0])


def test_two_distributions_with_the_same_keys_draw_their_own_laws():
    a = dd.draw(_dist({"plant": {"JL": {"law": "uniform", "lo": 5.0, "hi": 6.0}}}), CFG, 0, np.arange(50))["JL"]
    b = dd.draw(_dist({"plant": {"JL": {"law": "uniform", "lo": 20.0, "hi": 21.0}}}), CFG, 0, np.arange(50))["JL"]
    assert a.max() <= 6.0 and b.min() >= 20.0
    np.testing.assert_allclose(b - a, 15.0, rtol=0, atol=1e-12)


def test_a_law_that_can_draw_a_huge_negative_value_is_refused():
    """The dtype's largest number bounds both ends: lo = -1e39 is beyond float32 as much as hi = 1e39."""
    f32 = CFG.with_sim(dtype="float32")
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] .*uniform can draw -1e\+39, beyond the largest "
                                          r"float32 number"):
        dd.load_distribution({"scenario": {"fd_amp": {"law": "uniform", "lo": -1e39, "hi": 0.0}}}, f32)
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] .*scale can draw -2e\+39, beyond the largest"):
        dd.load_distribution({"scenario": {"fd_amp": {"law": "scale", "lo": -1e37, "hi": 1.0}}}, f32)
    dd.load_distribution({"scenario": {"fd_amp": {"law": "uniform", "lo": -1e38, "hi": 0.0}}}, f32)
    # both ends equally far: the upper one is named (of a per-element law, each element by its own bounds)
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] \[element 0\] uniform can draw 1e\+39, beyond"):
        dd.load_distribution({"scenario": {"fd_amp": {"law": "uniform", "lo": -1e39, "hi": 1e39}}}, f32)


@pytest.mark.parametrize("sec", ["sim", "C1", "C2", "C3"])
def test_controller_and_sim_tables_cannot_be_perturbed(sec):
    with pytest.raises(ConfigError, match=rf"\[{sec}\] cannot be perturbed"):
        _dist({sec: {"dt": {"law": "scale", "lo": 0.5, "hi": 2}}})


def test_a_file_without_a_name_is_named_after_the_file(tmp_path):
    p = tmp_path / "wide_payload.toml"
    p.write_text('[plant.JL]\nlaw = "uniform"\nlo = 5.0\nhi = 45.0\n')
    d = dd.load_distribution(p, CFG)
    assert d.name == "wide_payload" and d.to_dict()["distribution"]["name"] == "wide_payload"
    # a [distribution] table without a name too
    p.write_text('[distribution]\ndescription = "a heavier payload"\n\n'
                 '[plant.JL]\nlaw = "uniform"\nlo = 5.0\nhi = 45.0\n')
    d = dd.load_distribution(p, CFG)
    assert d.name == "wide_payload" and d.description == "a heavier payload"


def test_per_joint_laws_draw_independently_unless_common():
    pj = [{"law": "scale", "lo": 0.5, "hi": 2.0}] * 2
    d = _dist({"plant": {"Bv": {"per_joint": pj}}})
    assert not d.entry("Bv").common
    r = dd.draw(d, CFG, 0, np.arange(200))["Bv"] / np.array([30.0, 10.0])
    assert not np.any(r[:, 0] == r[:, 1]) and abs(np.corrcoef(r.T)[0, 1]) < 0.2
    c = dd.draw(_dist({"plant": {"Bv": {"per_joint": pj, "common": True}}}), CFG, 0, np.arange(200))["Bv"]
    np.testing.assert_allclose(c[:, 0] / 30.0, c[:, 1] / 10.0, rtol=1e-15)


@pytest.mark.parametrize("lo, needle", [([0.5, "x"], r"\[plant.Bv\] lo\[1\] = 'x': expected a number"),
                                        ([math.inf, 0.5], r"\[plant.Bv\] lo\[0\] = inf: must be finite"),
                                        ([0.5, True], r"\[plant.Bv\] lo\[1\] = True: expected a number")])
def test_a_bad_per_element_value_is_named_by_its_index(lo, needle):
    with pytest.raises(ConfigError, match=needle):
        _dist({"plant": {"Bv": {"law": "scale", "lo": lo, "hi": 2.0}}})


# --- per-joint bounds, one-sided truncation, each law's largest draw in the pressure and dtype checks,
# [noise] seed 0, names and descriptions, the shipped distribution in full
def test_a_per_joint_min_truncates_each_joint_by_its_own_bound():
    d = _dist({"plant": {"Fc": {"law": "normal", "mean": 5.0, "std": 2.0, "min": [4.0, 1.0], "max": 9.0}}})
    assert [law.lo for law in d.entry("Fc").laws] == [4.0, 1.0]
    x = dd.draw(d, CFG, 2, np.arange(2000))["Fc"]
    assert x[:, 0].min() >= 4.0 and 1.0 <= x[:, 1].min() < 2.0


def test_a_normal_truncated_above_only_draws_the_truncated_law_not_a_clipped_one():
    """N(0, 1) truncated to (-inf, 0.5] by inverse CDF has mean -phi(0.5) / Phi(0.5) = -0.509 and no
    mass at 0.5; drawing N(0, 1) and clipping at 0.5 would put 31 % of the draws on 0.5."""
    d = _dist({"scenario": {"fd_phase": {"law": "normal", "mean": 0.0, "std": 1.0, "max": 0.5}}})
    x = dd.draw(d, CFG, 4, np.arange(4000))["fd_phase"]
    m = -math.exp(-0.125) / math.sqrt(2 * math.pi) / (0.5 * (1 + math.erf(0.5 / math.sqrt(2))))
    assert x.max() <= 0.5 and np.mean(x == 0.5) < 0.01
    assert abs(x.mean() - m) < 0.04


def test_a_truncated_normals_range_check_uses_its_max():
    """The largest value a truncated normal can draw is its max (not mean + 8 std): it decides the
    supply/return pressure check and the dtype's largest number."""
    ps = {"law": "uniform", "lo": 3e5, "hi": 1e6}
    _dist({"plant": {"Ps": ps, "Pr": {"law": "normal", "mean": 1e5, "std": 1e6, "min": 0.0, "max": 2e5}}})
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\].*\(3e\+05 <= 4e\+05 Pa\)"):
        _dist({"plant": {"Ps": ps, "Pr": {"law": "normal", "mean": 1e5, "std": 1e6, "min": 0.0, "max": 4e5}}})
    f32 = CFG.with_sim(dtype="float32")
    wide = {"law": "normal", "mean": 0.0, "std": 1e38, "min": -1e30, "max": 1e30}
    dd.load_distribution({"scenario": {"fd_amp": wide}}, f32)
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] .*normal can draw 8e\+38, beyond the largest float32"):
        dd.load_distribution({"scenario": {"fd_amp": {"law": "normal", "mean": 0.0, "std": 1e38, "min": -1e30}}}, f32)


def test_an_offsets_upper_end_is_checked():
    """x + hi is the largest value an offset draws: an offset return pressure can reach the drawn
    supply pressure, and an offset can reach beyond the dtype's largest number."""
    ps = {"law": "uniform", "lo": 2e5, "hi": 1e6}
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\].*\(2e\+05 <= 2e\+05 Pa\)"):
        _dist({"plant": {"Ps": ps, "Pr": {"law": "offset", "lo": 0.0, "hi": 2e5}}})
    _dist({"plant": {"Ps": ps, "Pr": {"law": "offset", "lo": 0.0, "hi": 1.9e5}}})
    with pytest.raises(ConfigError, match=r"\[scenario.fd_amp\] .*offset can draw 1e\+39, beyond the largest float32"):
        dd.load_distribution({"scenario": {"fd_amp": {"law": "offset", "lo": 0.0, "hi": 1e39}}},
                             CFG.with_sim(dtype="float32"))


def test_a_noise_seed_of_0_is_kept_through_distribution_toml():
    """seed = 0 is a seed (the noise of seed 0 whatever the sweep's seed), not "no seed"."""
    d = _dist({"noise": {"seed": 0}})
    again = _dist(tomllib.loads(d.to_toml()))
    assert again.noise.seed == 0 and again.noise == d.noise and again.digest() == d.digest()
    assert d.digest() != _dist({}).digest()
    assert np.array_equal(dd.noise_keys(again, 5, np.arange(3)), dd.noise_keys(_dist({}), 0, np.arange(3)))


def test_a_table_without_a_description_has_none():
    d = _dist({"plant": {"JL": {"law": "uniform", "lo": 5.0, "hi": 25.0}}})
    assert d.name == "custom" and d.description == "" and "description" not in d.to_dict()["distribution"]
    named = _dist({"distribution": {"name": "mine"}, "plant": {"JL": {"law": "uniform", "lo": 5.0, "hi": 25.0}}})
    assert named.name == "mine" and named.description == "" and "description" not in named.to_toml()


def test_a_lognormal_return_pressure_is_checked_at_its_upper_end():
    """exp(mu + 8 sigma) is the largest value a lognormal draws: a lognormal return pressure that
    can reach the (nominal) supply pressure is refused."""
    with pytest.raises(ConfigError, match=r"\[plant.Ps\] / \[plant.Pr\].*\(5e\+06 <= 5\.46e\+06 Pa\)"):
        _dist({"plant": {"Pr": {"law": "lognormal", "mu": math.log(1e5), "sigma": 0.5}}})  # up to 5.46e6 Pa
    _dist({"plant": {"Pr": {"law": "lognormal", "mu": math.log(1e5), "sigma": 0.4}}})  # up to 2.45e6 Pa
