"""The tuning configuration (a TOML file, ``hydrojax tune --tuning F.toml``).

Sections and keys, with their defaults (``tuning/configs/default.toml`` is
this table written out)::

    [tuning]
    controller = "C1"           # C1, C2 or C3
    distribution = "robustness" # realizations: a packaged name or a TOML path
    keys = [...]                # tuned gains (default: tuning.space.DEFAULT_KEYS)
    duration = 4.0              # [s] training horizon (overrides [sim] duration); 20 = the paper's
    startup = 1.0               # [s] excluded from the tracking/effort/chatter terms
    batch = 4                   # training realizations per iteration (a multiple of the devices: else on one)
    iterations = 24
    seed = 0                    # training, validation, held-out and baseline seeds derive from it
                                # (adding up to 300008: it must be below 2^31 - 300008)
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
    final_fraction = 0.1        # in [0, 1]: the cosine schedule's end, a fraction of learning_rate
    clip_norm = 1.0
    b1 = 0.9
    b2 = 0.999
    realization_clip = 0.0      # > 0: cap each realization's gradient norm at this x the batch median

    [validation]
    n = 8                       # validation realizations
    every = 4                   # [iterations]
    duration = 20.0             # [s] validation horizon (selects the best gains); 0 = the training duration
                                # (else longer than [tuning] startup; a whole number of steps of [sim] dt)
    metric = "rms_e1_late"      # what selects them: "rms_e1_late" (mean late RMS / Table 2's + failure
                                # and saturation penalties: what the held-out table reads) or "objective"
                                # (the training loss, which can trade one joint for the other)
    patience = 3                # validations without improvement before stopping (0 = never)
    min_delta = 0.0             # relative improvement that counts
    beyond_capacity = 0         # > 0: of the n, this many are drawn from the realizations whose reference
                                # goes beyond a joint's force capacity in the validation's late window
                                # (that of rms_e1_late) and the rest from those within, each stratum
                                # weighted by its share of the distribution
                                # (tuning.realizations.capacity_strata): the validation then estimates
                                # the plain held-out mean, which the rare realizations beyond capacity
                                # carry; 0 = the first n realizations (needs metric = "rms_e1_late" and
                                # [tuning] max_capacity_ratio = 0)

    [evaluation]
    n = 256                     # held-out realizations
    duration = 20.0             # [s] held-out horizon; 0 = the training duration (else as [validation])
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

Every error names the section and key and what is allowed: ``load_tuning`` checks
each value on its own, ``TuningConfig.check_against(cfg)`` what the simulation config
decides (whole numbers of steps of its [sim] dt, its dtype), before anything is compiled.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomli_w

from hydrojax.config import Config, ConfigError, check_step_count, did_you_mean, is_number, read_toml, whole_steps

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
    "validation": {"n": 8, "every": 4, "duration": 20.0, "metric": "rms_e1_late", "patience": 3, "min_delta": 0.0,
                   "beyond_capacity": 0},
    "evaluation": {"n": 256, "duration": 20.0, "chunk": 256, "dtype": "float32"},
    "baseline": {"methods": ["random"], "cem_population": 8, "cem_elite": 2, "cem_init_std": 0.5,
                 "cost_ratio": "measured", "chunk": 256},
}
PRESETS = ("default", "quick")

# The realization streams every run draws, as offsets from [tuning] seed (``TuningConfig.seeds``);
# CEM draws from the baseline seed + 1 (tuning.run).  Every derived seed must stay a 31-bit
# seed, as [sim] seed is (``hydrojax sweep`` and ``simulate`` refuse 2^31 and above), so
# [tuning] seed is limited to [0, SEED_LIMIT).
SEED_OFFSETS = {"train": 0, "validation": 100_003, "heldout": 200_003, "baseline": 300_007}
SEED_SPAN = max(SEED_OFFSETS.values()) + 1  # the largest offset any stream adds (CEM: baseline + 1)
SEED_LIMIT = 2 ** 31 - SEED_SPAN

# whole numbers: (section, key) -> lowest value (and, for the seed, the limit it stays below)
_INT = {("tuning", "batch"): 1, ("tuning", "iterations"): 0, ("tuning", "seed"): 0, ("tuning", "block"): 0,
        ("tuning", "checkpoint_every"): 0, ("optimizer", "warmup"): 0, ("validation", "n"): 1,
        ("validation", "every"): 1, ("validation", "patience"): 0, ("validation", "beyond_capacity"): 0,
        ("evaluation", "n"): 0, ("evaluation", "chunk"): 1, ("baseline", "chunk"): 1,
        ("baseline", "cem_population"): 2, ("baseline", "cem_elite"): 1}
_INT_BELOW = {("tuning", "seed"): SEED_LIMIT}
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

    def to_toml(self) -> str:
        """The whole table as TOML: ``load_tuning`` of it gives this config again."""
        return tomli_w.dumps(self.to_dict())

    # -- derived --------------------------------------------------------
    def seeds(self) -> dict[str, int]:
        """Independent realization streams (distinct seeds of the same distribution)."""
        s = int(self.table["tuning"]["seed"])
        return {name: s + off for name, off in SEED_OFFSETS.items()}

    def sim_config(self, cfg: Config, duration: float | None = None) -> Config:
        """The base config with the training (or ``duration``) horizon."""
        d = float(self.table["tuning"]["duration"] if duration is None else duration)
        try:
            return cfg.with_sim(duration=d)
        except ConfigError as exc:
            raise ConfigError(f"[tuning] duration = {d}: {exc}") from None

    def check_against(self, cfg: Config) -> None:
        """Refuse (ConfigError naming the key and what is allowed) what only the simulation
        config decides, before anything is drawn or compiled: a training, validation or
        held-out horizon that is not a whole number of steps of its [sim] dt, a start-up
        window that leaves fewer than 2 training steps, a checkpoint block longer than the
        training horizon, and [objective] numbers its [sim] dtype cannot hold."""
        dt = float(cfg.sim["dt"])
        for sec in ("tuning", "validation", "evaluation"):
            d = float(self.table[sec]["duration"])
            if sec != "tuning" and d == 0:  # 0 = the training duration
                continue
            check_step_count(f"[{sec}] duration", d, dt)
            if not whole_steps(d, dt):  # None, or 0 steps
                raise ConfigError(f"[{sec}] duration = {d} s is not a whole number of steps of [sim] dt = {dt} s "
                                  f"({d / dt:.12g} steps); expected a multiple of dt"
                                  + ("" if sec == "tuning" else ", or 0 (the training duration)"))
            try:
                cfg.with_sim(duration=d)
            except ConfigError as exc:
                raise ConfigError(f"[{sec}] duration = {d} s: {exc}") from None
        t = self.table["tuning"]
        n_steps = int(round(t["duration"] / dt))
        n_startup = whole_steps(t["startup"], dt)
        if n_startup is None:  # it would be rounded to a step
            raise ConfigError(f"[tuning] startup = {t['startup']} s is not a whole number of steps of [sim] dt = "
                              f"{dt} s ({t['startup'] / dt:.12g} steps); expected a multiple of dt (or 0)")
        if n_steps - n_startup < 2:
            raise ConfigError(f"[tuning] startup = {t['startup']} s leaves {n_steps - n_startup} of the {n_steps} "
                              f"steps of [tuning] duration = {t['duration']} s (dt = {dt} s); at least 2 are needed")
        if t["block"] > n_steps:
            raise ConfigError(f"[tuning] block = {t['block']}: expected 0 (about sqrt(N)) or a whole number in "
                              f"[1, {n_steps}] (the training horizon's N steps)")
        dtype = np.dtype(cfg.sim["dtype"])
        fi = np.finfo(dtype)
        ob = self.table["objective"]
        with np.errstate(over="ignore", under="ignore"):
            w = np.asarray(ob["joint_weights"], float).astype(dtype)
            if not (np.all(np.isfinite(w)) and np.isfinite(np.sum(w)) and np.sum(w) > 0):
                raise ConfigError(f"[objective] joint_weights = {ob['joint_weights']!r}: in [sim] dtype = {dtype} "
                                  f"each weight must be at most {fi.max:.3g}, their sum too, and one at least "
                                  f"{fi.tiny:.3g}")
            if ob["ref_scale"] != "auto":  # normalizes the tracking term by its square
                r2 = (np.asarray(ob["ref_scale"], float) ** 2).astype(dtype)
                if not (np.all(np.isfinite(r2)) and np.all(r2 > 0)):
                    raise ConfigError(f"[objective] ref_scale = {ob['ref_scale']!r}: in [sim] dtype = {dtype} "
                                      f"expected values in [{np.sqrt(fi.tiny):.3g}, {np.sqrt(fi.max):.3g}] rad")
            if ob["sat_ref"] != "auto":
                s = np.asarray(ob["sat_ref"], float).astype(dtype)
                if not (np.isfinite(s) and s > 0):
                    raise ConfigError(f"[objective] sat_ref = {ob['sat_ref']!r}: in [sim] dtype = {dtype} expected "
                                      f"a number in [{fi.tiny:.3g}, {fi.max:.3g}]")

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


def _is_finite(v) -> bool:
    return is_number(v) and math.isfinite(v)


def _validate(t):
    for (sec, key), lo in _INT.items():
        v = t[sec][key]
        below = _INT_BELOW.get((sec, key))
        ok = is_number(v) and math.isfinite(v) and float(v).is_integer() and v >= lo
        if not ok or (below is not None and v >= below):
            if below is None:
                raise ConfigError(f"[{sec}] {key} = {v!r}: expected a whole number >= {lo}")
            raise ConfigError(f"[{sec}] {key} = {v!r}: expected a whole number in [{lo}, {below}) (the "
                              f"validation, held-out and baseline seeds add up to {SEED_SPAN} to it and must "
                              "stay below 2^31)")
        t[sec][key] = int(v)
    for sec, key in sorted(_POS | _NONNEG):
        v = t[sec][key]
        bound = "> 0" if (sec, key) in _POS else ">= 0"
        if not _is_finite(v):
            raise ConfigError(f"[{sec}] {key} = {v!r}: expected a finite number {bound}")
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
    for sec in ("validation", "evaluation"):
        d = t[sec]["duration"]
        if 0 < d <= tu["startup"]:
            raise ConfigError(f"[{sec}] duration = {d} s must be 0 (the training duration) or longer than "
                              f"[tuning] startup = {tu['startup']} s")
    va = t["validation"]
    if va["beyond_capacity"]:
        if va["beyond_capacity"] >= va["n"]:
            raise ConfigError(f"[validation] beyond_capacity = {va['beyond_capacity']}: must be below [validation] "
                              f"n = {va['n']} (the rest are drawn within force capacity)")
        if va["metric"] != "rms_e1_late":
            raise ConfigError(f"[validation] beyond_capacity = {va['beyond_capacity']} needs [validation] metric = "
                              f"\"rms_e1_late\" (it weights that estimate), not {va['metric']!r}")
        if tu["max_capacity_ratio"]:
            raise ConfigError(f"[validation] beyond_capacity = {va['beyond_capacity']} needs [tuning] "
                              f"max_capacity_ratio = 0 (that screen keeps every realization within capacity)")
    if not isinstance(tu["keys"], list) or not all(isinstance(k, str) for k in tu["keys"]):
        raise ConfigError(f"[tuning] keys = {tu['keys']!r}: expected a list of gain names")
    if not isinstance(tu["distribution"], str):
        raise ConfigError(f"[tuning] distribution = {tu['distribution']!r}: expected a name or a file path")
    ob = t["objective"]
    a = ob["alpha"]
    if not is_number(a) or not 0 < a <= 1:
        raise ConfigError(f"[objective] alpha = {a!r}: must be a number in (0, 1]")
    # ref_scale: per-joint RMS [rad] (one number for every joint, or one per joint); sat_ref: one number
    v = ob["ref_scale"]
    if v != "auto" and not (_is_finite(v) and v > 0 or isinstance(v, list) and v
                            and all(_is_finite(x) and x > 0 for x in v)):
        raise ConfigError(f"[objective] ref_scale = {v!r}: expected \"auto\" or a finite number > 0 [rad] "
                          "(or a list of them, one per joint)")
    v = ob["sat_ref"]
    if v != "auto" and not (_is_finite(v) and v > 0):
        raise ConfigError(f"[objective] sat_ref = {v!r}: expected \"auto\" or a finite number > 0")
    # the tracking term is sum_j w_j f_j / sum_j w_j: an infinite weight (or sum) makes it NaN, all 0 makes it 0/0
    w = ob["joint_weights"]
    if not (isinstance(w, list) and w and all(_is_finite(x) and x >= 0 for x in w) and any(x > 0 for x in w)
            and math.isfinite(sum(map(float, w)))):
        raise ConfigError(f"[objective] joint_weights = {w!r}: expected a list of finite numbers >= 0 (one per "
                          "joint, with a finite sum), at least one > 0")
    op = t["optimizer"]
    for k in ("b1", "b2"):
        v = op[k]
        if not is_number(v) or not 0 <= v < 1:
            raise ConfigError(f"[optimizer] {k} = {v!r}: must be a number in [0, 1)")
    if op["final_fraction"] > 1:
        raise ConfigError(f"[optimizer] final_fraction = {op['final_fraction']!r}: must be in [0, 1] (the "
                          "cosine schedule decays to this fraction of learning_rate)")
    m = t["baseline"]["methods"]
    if not isinstance(m, list) or any(x not in ("random", "cem") for x in m):
        raise ConfigError(f"[baseline] methods = {m!r}: a list of \"random\", \"cem\"")
    if t["baseline"]["cem_elite"] >= t["baseline"]["cem_population"]:
        raise ConfigError(f"[baseline] cem_elite = {t['baseline']['cem_elite']} must be smaller than "
                          f"cem_population = {t['baseline']['cem_population']}")
    c = t["baseline"]["cost_ratio"]
    if c != "measured" and not (_is_finite(c) and 0 < c <= MAX_COST_RATIO):
        raise ConfigError(f"[baseline] cost_ratio = {c!r}: expected \"measured\" or a number in (0, "
                          f"{MAX_COST_RATIO:g}] (one gradient update's cost in forward runs; the baseline "
                          "runs iterations x batch x cost_ratio candidate trajectories)")
    s = t["baseline"]["cem_init_std"]
    if not (_is_finite(s) and s > 0):
        raise ConfigError(f"[baseline] cem_init_std = {s!r}: must be a finite number > 0 [log units]")


MAX_COST_RATIO = 1000.0  # a gradient costs a few forward runs (README: 9.9 measured); 10^12 would hang the baseline


def load_tuning(path: str | Path | None = None, overrides: Mapping | None = None,
                preset: str | None = None) -> TuningConfig:
    """DEFAULTS, then the packaged ``preset`` (e.g. 'quick'), then the TOML at ``path``, then ``overrides``."""
    table = copy.deepcopy(DEFAULTS)
    layers = []
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"tuning preset {preset!r} is unknown; allowed: {', '.join(PRESETS)}")
        layers.append(read_toml(preset_path(preset), "tuning file"))
    if path is not None:
        layers.append(read_toml(path, "tuning file"))
    for loaded in layers:
        table = _merge(table, loaded)
    if overrides:
        table = _merge(table, overrides)
    else:
        _validate(table)
    return TuningConfig(table)
