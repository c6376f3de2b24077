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
