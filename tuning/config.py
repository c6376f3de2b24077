"""The tuning configuration (a TOML file, ``hydrojax tune --tuning F.toml``).

Sections and keys, with their defaults (``tuning/configs/default.toml`` is
this table written out)::

    [tuning]
    controller = "C1"           # C1, C2 or C3
    distribution = "robustness" # realizations: a packaged name or a TOML path
    keys = [...]                # tuned gains (default: tuning.space.DEFAULT_KEYS)
    duration = 4.0              # [s] training horizon (overrides [sim] duration); 20 = the paper's
    startup = 1.0               # [s] excluded from the tracking/effort/chatter terms
    batch = 4                   # training realizations per iteration (a multiple of the devices)
    iterations = 24
    seed = 0                    # training, validation, held-out and baseline seeds derive from it
    block = 0                   # checkpoint block [steps]; 0 = about sqrt(N)
    checkpoint_every = 4        # [iterations]
    grad_mode = "reverse"       # "reverse" (value_and_grad + checkpointing) or "forward" (jvp)
    max_capacity_ratio = 0.0    # > 0: train and validate only on realizations whose reference asks no
                                # joint for more than this share of its force capacity after the start-up
                                # (hydrojax.capacity; held-out realizations stay all); 0 = all

    [objective]                 # tuning.objective
    aggregate = "mean"          # or "cvar"
    alpha = 0.25
    joint_weights = [1.0, 1.0]
    ref_scale = "auto"          # or per-joint RMS [rad]
    lambda_sat = 1.0
    sat_ref = "auto"            # or a number
    sat_scale = 1.0             # [V]
    lambda_effort = 0.0
    lambda_chatter = 0.0
    fail_penalty = 10.0         # the loss of a realization that fails or loses the arm
    lost_threshold = 1.0        # [rad] |e1| above it after the start-up = lost (0 = off)
    transform = "log"           # "log": log1p of each normalized tracking term (robust to outliers);
                                # "logratio": its log (scale-free); "none"

    [bounds]                    # tuning.space: factors and per-key [lo, hi]
    rate_factor = 10.0
    adapt_factor = 100.0
    leak_factor = 100.0
    other_factor = 10.0
    # k1 = [10.0, 2000.0]

    [optimizer]                 # tuning.optimize.OptimizerConfig
    learning_rate = 0.05
    warmup = 5
    schedule = "cosine"
    final_fraction = 0.1
    clip_norm = 1.0
    b1 = 0.9
    b2 = 0.999
    realization_clip = 0.0      # > 0: cap each realization's gradient norm at this x the batch median

    [validation]
    n = 8                       # validation realizations
    every = 4                   # [iterations]
    duration = 20.0             # [s] validation horizon (selects the best gains); 0 = the training duration
    metric = "objective"        # what selects them: "objective" (the training loss) or "rms_e1_late"
                                # (mean late RMS / Table 2's + failure and saturation penalties)
    patience = 3                # validations without improvement before stopping (0 = never)
    min_delta = 0.0             # relative improvement that counts

    [evaluation]
    n = 256                     # held-out realizations
    duration = 20.0             # [s] held-out horizon; 0 = the training duration
    chunk = 256                 # realizations per compiled call of the held-out sweep (results the same to rounding)
    dtype = "float32"           # the held-out sweep's precision: "float32", "float64" or "training" (the
                                # training's [sim] dtype); the same realizations (drawn in the training's
                                # dtype, then cast); the trajectories plot and the capacity screen in the
                                # training's dtype

    [baseline]
    methods = ["random"]        # equal-budget baselines ("random", "cem"; [] = none)
    cem_population = 8
    cem_elite = 2
    cem_init_std = 0.5          # [log units]
    cost_ratio = "measured"     # one gradient in forward runs: "measured" (timed after training,
                                # kept in DIR/cost.json for --resume) or a number > 0 (reproducible)
    chunk = 256                 # (candidate, realization) pairs per compiled call when scoring and
                                # validating candidates (results the same to rounding)

Every error names the section and key and what is allowed.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from hydrojax.config import Config, ConfigError, did_you_mean

from .objective import TRANSFORMS
from .space import DEFAULT_FACTORS, DEFAULT_KEYS

__all__ = ["DEFAULTS", "TuningConfig", "load_tuning", "preset_path", "PRESETS"]

DEFAULTS: dict[str, dict[str, Any]] = {
    "tuning": {"controller": "C1", "distribution": "robustness", "keys": list(DEFAULT_KEYS), "duration": 4.0,
               "startup": 1.0, "batch": 4, "iterations": 24, "seed": 0, "block": 0, "checkpoint_every": 4,
               "grad_mode": "reverse", "max_capacity_ratio": 0.0},
    "objective": {"aggregate": "mean", "alpha": 0.25, "joint_weights": [1.0, 1.0], "ref_scale": "auto",
                  "lambda_sat": 1.0, "sat_ref": "auto", "sat_scale": 1.0, "lambda_effort": 0.0,
                  "lambda_chatter": 0.0, "fail_penalty": 10.0, "lost_threshold": 1.0,
                  "transform": "log"},
    "bounds": dict(DEFAULT_FACTORS),
    "optimizer": {"learning_rate": 0.05, "warmup": 5, "schedule": "cosine", "final_fraction": 0.1,
                  "clip_norm": 1.0, "b1": 0.9, "b2": 0.999,
                  "realization_clip": 0.0},
    "validation": {"n": 8, "every": 4, "duration": 20.0, "metric": "objective", "patience": 3, "min_delta": 0.0},
    "evaluation": {"n": 256, "duration": 20.0, "chunk": 256, "dtype": "float32"},
    "baseline": {"methods": ["random"], "cem_population": 8, "cem_elite": 2, "cem_init_std": 0.5,
                 "cost_ratio": "measured", "chunk": 256},
}
PRESETS = ("default", "quick")

_INT = {("tuning", "batch"): 1, ("tuning", "iterations"): 0, ("tuning", "seed"): 0, ("tuning", "block"): 0,
        ("tuning", "checkpoint_every"): 0, ("optimizer", "warmup"): 0, ("validation", "n"): 1,
        ("validation", "every"): 1, ("validation", "patience"): 0, ("evaluation", "n"): 0,
        ("evaluation", "chunk"): 1, ("baseline", "chunk"): 1,
        ("baseline", "cem_population"): 2, ("baseline", "cem_elite"): 1}
_POS = {("tuning", "duration"), ("optimizer", "learning_rate"), ("optimizer", "clip_norm"),
        ("objective", "sat_scale")}
_NONNEG = {("tuning", "startup"), ("tuning", "max_capacity_ratio"), ("objective", "lambda_sat"),
           ("objective", "lambda_effort"),
           ("objective", "lambda_chatter"), ("objective", "fail_penalty"), ("objective", "lost_threshold"),
           ("optimizer", "final_fraction"), ("optimizer", "realization_clip"),
           ("validation", "min_delta"), ("validation", "duration"), ("evaluation", "duration")}
_CHOICES = {("tuning", "controller"): ("C1", "C2", "C3"), ("tuning", "grad_mode"): ("reverse", "forward"),
            ("objective", "aggregate"): ("mean", "cvar"), ("objective", "transform"): TRANSFORMS,
            ("optimizer", "schedule"): ("cosine", "constant"),
            ("validation", "metric"): ("objective", "rms_e1_late"),
            ("evaluation", "dtype"): ("float32", "float64", "training")}


def preset_path(name: str) -> Path:
    """The packaged tuning TOML ``tuning/configs/<name>.toml``."""
    return Path(str(resources.files("tuning").joinpath("configs", f"{name}.toml")))


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """A validated tuning table: ``section -> {key: value}`` (see the module docstring)."""

    table: Mapping[str, Mapping[str, Any]]

    def __getitem__(self, section):
        return self.table[section]

    def get(self, section, key):
        return self.table[section][key]

    def with_values(self, overrides: Mapping[str, Mapping[str, Any]]) -> "TuningConfig":
        return TuningConfig(_merge(self.table, overrides))

    def to_dict(self) -> dict:
        return copy.deepcopy({s: dict(v) for s, v in self.table.items()})

    # -- derived --------------------------------------------------------
    def seeds(self) -> dict[str, int]:
        """Independent realization streams (distinct seeds of the same distribution)."""
        s = int(self.table["tuning"]["seed"])
        return {"train": s, "validation": s + 100_003, "heldout": s + 200_003, "baseline": s + 300_007}

    def sim_config(self, cfg: Config, duration: float | None = None) -> Config:
        """The base config with the training (or ``duration``) horizon."""
        d = float(self.table["tuning"]["duration"] if duration is None else duration)
        try:
            return cfg.with_sim(duration=d)
        except ConfigError as exc:
            raise ConfigError(f"[tuning] duration = {d}: {exc}") from None

    def eval_duration(self) -> float:
        d = float(self.table["evaluation"]["duration"])
        return d if d > 0 else float(self.table["tuning"]["duration"])

    def eval_dtype(self, cfg: Config) -> str:
        """The held-out sweep's dtype ("float32" or "float64"); "training" = ``cfg``'s [sim] dtype."""
        d = self.table["evaluation"]["dtype"]
        return str(cfg.sim["dtype"]) if d == "training" else d

    def val_duration(self) -> float:
        d = float(self.table["validation"]["duration"])
        return d if d > 0 else float(self.table["tuning"]["duration"])


def _merge(base, over):
    out = copy.deepcopy({s: dict(v) for s, v in base.items()})
    for sec, kv in (over or {}).items():
        if sec not in DEFAULTS:
            raise ConfigError(f"unknown tuning section [{sec}]; allowed: "
                              f"{', '.join('[%s]' % s for s in DEFAULTS)}")
        if not isinstance(kv, Mapping):
            raise ConfigError(f"[{sec}] must be a table of key = value")
        for k, v in kv.items():
            if sec != "bounds" and k not in DEFAULTS[sec]:
                raise ConfigError(f"unknown key [{sec}] {k}{did_you_mean(k, DEFAULTS[sec])}; allowed: {', '.join(DEFAULTS[sec])}")
            out[sec][k] = v
    _validate(out)
    return out


def _validate(t):
    for (sec, key), lo in _INT.items():
        v = t[sec][key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or v < lo:
            raise ConfigError(f"[{sec}] {key} = {v!r}: expected a whole number >= {lo}")
        t[sec][key] = int(v)
    for sec, key in _POS | _NONNEG:
        v = t[sec][key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"[{sec}] {key} = {v!r}: expected a number")
        if (sec, key) in _POS and v <= 0:
            raise ConfigError(f"[{sec}] {key} = {v!r}: must be > 0")
        if v < 0:
            raise ConfigError(f"[{sec}] {key} = {v!r}: must be >= 0")
        t[sec][key] = float(v)
    for (sec, key), choices in _CHOICES.items():
        if t[sec][key] not in choices:
            raise ConfigError(f"[{sec}] {key} = {t[sec][key]!r}; allowed: {', '.join(choices)}")
    tu = t["tuning"]
    if tu["startup"] >= tu["duration"]:
        raise ConfigError(f"[tuning] startup = {tu['startup']} s must be shorter than duration = {tu['duration']} s")
    vd = t["validation"]["duration"]
    if 0 < vd <= tu["startup"]:
        raise ConfigError(f"[validation] duration = {vd} s must be 0 (the training duration) or longer than "
                          f"[tuning] startup = {tu['startup']} s")
    if not isinstance(tu["keys"], list) or not all(isinstance(k, str) for k in tu["keys"]):
        raise ConfigError(f"[tuning] keys = {tu['keys']!r}: expected a list of gain names")
    if not isinstance(tu["distribution"], str):
        raise ConfigError(f"[tuning] distribution = {tu['distribution']!r}: expected a name or a file path")
    a = t["objective"]["alpha"]
    if isinstance(a, bool) or not isinstance(a, (int, float)) or not 0 < a <= 1:
        raise ConfigError(f"[objective] alpha = {a!r}: must be in (0, 1]")
    for key in ("ref_scale", "sat_ref"):
        v = t["objective"][key]
        if v != "auto":
            vals = v if isinstance(v, list) else [v]
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in vals):
                raise ConfigError(f"[objective] {key} = {v!r}: expected \"auto\" or positive number(s)")
    w = t["objective"]["joint_weights"]
    if not (isinstance(w, list) and w and all(isinstance(x, (int, float)) and x >= 0 for x in w) and sum(w) > 0):
        raise ConfigError(f"[objective] joint_weights = {w!r}: expected a list of numbers >= 0, not all 0")
    b1, b2 = t["optimizer"]["b1"], t["optimizer"]["b2"]
    for k, v in (("b1", b1), ("b2", b2)):
        if not isinstance(v, (int, float)) or not 0 <= v < 1:
            raise ConfigError(f"[optimizer] {k} = {v!r}: must be in [0, 1)")
    m = t["baseline"]["methods"]
    if not isinstance(m, list) or any(x not in ("random", "cem") for x in m):
        raise ConfigError(f"[baseline] methods = {m!r}: a list of \"random\", \"cem\"")
    if t["baseline"]["cem_elite"] >= t["baseline"]["cem_population"]:
        raise ConfigError(f"[baseline] cem_elite = {t['baseline']['cem_elite']} must be smaller than "
                          f"cem_population = {t['baseline']['cem_population']}")
    c = t["baseline"]["cost_ratio"]
    if c != "measured" and (isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c)
                            or not c > 0):
        raise ConfigError(f"[baseline] cost_ratio = {c!r}: expected \"measured\" or a number > 0 (one "
                          "gradient update's cost in forward runs)")
    s = t["baseline"]["cem_init_std"]
    if not isinstance(s, (int, float)) or not s > 0:
        raise ConfigError(f"[baseline] cem_init_std = {s!r}: must be > 0")


def load_tuning(path: str | Path | None = None, overrides: Mapping | None = None,
                preset: str | None = None) -> TuningConfig:
    """DEFAULTS, then the packaged ``preset`` (e.g. 'quick'), then the TOML at ``path``, then ``overrides``."""
    table = copy.deepcopy(DEFAULTS)
    layers = []
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"tuning preset {preset!r} is unknown; allowed: {', '.join(PRESETS)}")
        layers.append(preset_path(preset))
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"tuning file {str(p)!r} does not exist")
        layers.append(p)
    for p in layers:
        try:
            loaded = tomllib.loads(Path(p).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"tuning file {str(p)!r} is not valid TOML: {exc}") from None
        table = _merge(table, loaded)
    if overrides:
        table = _merge(table, overrides)
    else:
        _validate(table)
    return TuningConfig(table)
