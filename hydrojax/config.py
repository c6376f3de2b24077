"""Configuration: TOML in, validated, resolved; Params pytrees and SimConfig out.

A ``Config`` holds plain numbers (numpy arrays, never traced) in the sections
of MODEL.md sec. 6.  Every check happens here, before anything is compiled:
an unknown section or key, a wrong number of per-joint values, a value out of
its range, a duration that is not a whole number of steps, or a dt too large
for the gains, each raises ``ConfigError`` naming the key and what is allowed.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .closed_loop import LUMPED_CONSTANTS, SimConfig
from .controllers import ESAT_MODES, ControllerOptions
from .params import SCHEMA, VARIANTS, Gains, Params, PlantParams, ScenarioParams, Variant
from .plant import ARMS, get_arm
from .valve import RU_FLOOR_REFS

__all__ = ["ConfigError", "Config", "load_config", "default_config", "SIM_DEFAULTS",
           "RK4_REAL_LIMIT", "DT_MARGIN", "rate_gains", "check_values"]

RK4_REAL_LIMIT = 2.785  # |lambda dt| where RK4's stability region ends on the real axis
DT_MARGIN = 0.5  # fraction of that limit a gain may use (headroom for coupling and noise)
# Gains that set a closed-loop rate [1/s]: each times dt must stay inside the margin.
RATE_GAINS = ("k1", "k2", "k3", "ke", "wo1", "wo2", "wc1", "wc2")

SIM_DEFAULTS: dict[str, Any] = {
    "controller": "C1", "duration": 20.0, "dt": 1e-4, "seed": 0, "noise": True, "record_every": 1,
    "arm": "two_link", "esat_mode": "clamp", "filter_rate": "state", "hidden2": 10,
    "hidden3": 13, "pressure_limits": True, "dtype": "float64", "lumped": "plant", "ru_floor": "half_supply",
}
_SIM_TYPES = {"controller": str, "duration": float, "dt": float, "seed": int, "noise": bool, "record_every": int,
              "arm": str, "esat_mode": str, "filter_rate": str, "hidden2": int, "hidden3": int,
              "pressure_limits": bool, "dtype": str, "lumped": str, "ru_floor": str}
_SIM_CHOICES = {"controller": ("C1", "C2", "C3"), "arm": tuple(ARMS), "esat_mode": ESAT_MODES, "filter_rate": ("state", "exact"),
                "dtype": ("float64", "float32"), "lumped": LUMPED_CONSTANTS, "ru_floor": RU_FLOOR_REFS}
CONTROLLERS = tuple(VARIANTS)


class ConfigError(ValueError):
    """A configuration value is unknown, malformed or out of its allowed range."""


def did_you_mean(name: str, allowed) -> str:
    """' (did you mean 'x'?)' for a near miss among ``allowed``, else ''."""
    close = difflib.get_close_matches(str(name), [str(a) for a in allowed], n=1, cutoff=0.75)
    return f" (did you mean {close[0]!r}?)" if close else ""


def rate_gains():
    return RATE_GAINS


def _shape_of(kind, n):
    return () if kind == "scalar" else (n,) if kind == "joint" else (kind,)


# The step counter k is int32 in the scan carry (and on every device): more steps would wrap it.
MAX_STEPS = 2 ** 31 - 1
MAX_HIDDEN = 1024  # [sim] hidden2 / hidden3: far beyond MODEL.md's 10 and 13 (a typo of 10^7 would not fit memory)
# what the whole-number [sim] keys take, said by a refusal of their type as by one of their range
_SIM_WHOLE = {"seed": "a whole number in [0, 2^31)", "record_every": "a whole number >= 1",
              "hidden2": f"a whole number in [1, {MAX_HIDDEN}]", "hidden3": f"a whole number in [1, {MAX_HIDDEN}]"}


def whole_steps(duration: float, dt: float):
    """``duration / dt`` as a whole number of steps, or None where it falls between steps
    (1e-9 relative: 20 s / 1e-4 s is 200000.00000000003 in floating point) or is not finite."""
    steps = duration / dt
    if not math.isfinite(steps):
        return None
    n = round(steps)
    return n if abs(steps - n) <= 1e-9 * max(1.0, steps) else None


def check_step_count(where: str, duration: float, dt: float) -> None:
    """Refuse a horizon of more than MAX_STEPS steps (ConfigError naming ``where``)."""
    steps = duration / dt
    if not steps <= MAX_STEPS:  # also inf and nan
        raise ConfigError(f"{where} = {duration:g} s is {steps:.6g} steps of dt = {dt:g} s; expected at most "
                          f"2^31 - 1 = {MAX_STEPS} steps (the step counter is int32): a shorter horizon "
                          "or a larger dt")


def read_toml(path, what: str) -> dict:
    """The table of the TOML file at ``path``; ConfigError naming ``what`` ("config file", ...)
    for a folder, a missing file, or a file that is not TOML (with its line and column)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} is a folder; expected a TOML file")
    if not p.is_file():
        raise ConfigError(f"{what} {str(p)!r} does not exist")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {str(p)!r} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {str(p)!r} is not a text file (TOML is UTF-8)") from None


def check_controllers(controllers, option: str = "--controller") -> tuple:
    """Controller names ("C1,C3" or a sequence) as a tuple: each known, none empty or twice."""
    if isinstance(controllers, str):
        controllers = tuple(c.strip() for c in controllers.split(","))
    controllers = tuple(controllers)
    if not controllers:
        raise ConfigError(f"{option} needs at least one of {', '.join(CONTROLLERS)}")
    for c in controllers:
        if c not in CONTROLLERS:
            what = "has an empty name" if c == "" else f"{c!r} is unknown"
            raise ConfigError(f"{option} {what}; allowed: {', '.join(CONTROLLERS)}, comma separated")
    if len(set(controllers)) != len(controllers):
        raise ConfigError(f"{option} lists a controller twice: {','.join(controllers)}")
    return controllers


def is_number(v) -> bool:
    """A TOML int or float (not a bool, not a string)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def scalar_leaves(value):
    """The scalars of a (nested) list, or the value itself."""
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from scalar_leaves(v)
    else:
        yield value


def _coerce(section: str, key: str, value, kind, n: int) -> np.ndarray:
    """A TOML value as an array of the key's shape (a scalar broadcasts to every joint)."""
    where = f"[{section}] {key}"
    # TOML's true/false would pass as 1.0/0.0: a gain or a constant is never a switch.
    if isinstance(value, bool) or (isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where} = {value!r}: expected a number or a list of numbers, not true/false")
    if any(v is None for v in scalar_leaves(value)):  # np.asarray would read None as nan
        raise ConfigError(f"{where} = {value!r}: expected a number or a list of numbers, not None")
    if any(isinstance(v, (str, bytes)) for v in scalar_leaves(value)):  # np.asarray would parse "90"
        raise ConfigError(f"{where} = {value!r}: expected a number or a list of numbers, not a string")
    try:
        arr = np.array(value, dtype=float)  # a copy: a caller's array changed later must not change the Config
    except (TypeError, ValueError):
        raise ConfigError(f"{where} = {value!r}: expected a number or a list of numbers") from None
    shape = _shape_of(kind, n)
    if arr.ndim == 0 and kind == "joint":
        arr = np.full(shape, float(arr))
    if arr.shape != shape:
        what = ("a single number" if kind == "scalar" else
                f"{n} per-joint values (or one number for all joints)" if kind == "joint" else
                f"a list of exactly {kind} numbers")
        got = f"{arr.size} value(s)" if arr.ndim <= 1 else f"shape {arr.shape}"
        raise ConfigError(f"{where} has {got}; expected {what}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where} = {value!r}: values must be finite")
    return arr


def _out_of_range(arr, check):
    """(where ``arr`` breaks SCHEMA's range ``check``, what it must be), or None: the one
    rule a Config (``_check_range``) and hand-made Params (``check_values``) are held to."""
    if check == "pos" and np.any(arr <= 0):
        return arr <= 0, "must be > 0"
    if check == "nonneg" and np.any(arr < 0):
        return arr < 0, "must be >= 0"
    return None


def _check_range(section, key, arr, check):
    bad = _out_of_range(arr, check)
    if bad is not None:
        raise ConfigError(f"[{section}] {key} = {arr.tolist()}: {bad[1]}")


def _rk4_excess(gains: Mapping[str, Any], dt: float):
    """(key, its values) of the first rate gain with a value beyond the RK4 margin at ``dt``
    (g dt > DT_MARGIN x RK4_REAL_LIMIT), or None: the test a Config and hand-made Params share."""
    limit = DT_MARGIN * RK4_REAL_LIMIT
    for key in RATE_GAINS:
        a = np.asarray(gains[key], np.float64)
        if np.any(a * dt > limit):
            return key, a
    return None


def _rk4_advice(key: str, gains: Mapping[str, Any], dt: float, at: str = "") -> str:
    """'exceeds 1.39 (0.5 x the RK4 stability limit 2.785)<at>; use dt <= ... or smaller gains':
    the dt named is the one every rate gain supports (not only ``key``), so that following the
    advice is not refused again for the next gain, which is named where it sets that dt."""
    limit = DT_MARGIN * RK4_REAL_LIMIT
    peak = {k: float(np.max(np.asarray(gains[k], np.float64))) for k in RATE_GAINS}
    worst = max(peak, key=peak.get)
    others = [k for k in RATE_GAINS if k != key and peak[k] * dt > limit]
    also = f" ({', '.join(others)} too)" if others else ""
    by = "" if worst == key else f", set by {worst} = {peak[worst]:.6g}"
    return (f"exceeds {limit:.3g} ({DT_MARGIN} x the RK4 stability limit {RK4_REAL_LIMIT}){at}{also}; "
            f"use dt <= {_advised_dt(limit, peak[worst]):.3g} s{by}, or smaller gains")


def _advised_dt(limit: float, peak: float) -> float:
    """The largest dt of three significant digits with peak * dt <= limit, as printed: the
    floor of limit / peak, one unit of its last digit lower where the division's rounding
    left the printed value itself refused (peak = limit / 0.00109: peak x 0.00109 is 1 ulp over limit)."""
    dt = float(f"{_floor_digits(limit / peak, 3):.3g}")
    while peak * dt > limit:
        dt = float(f"{_floor_digits(dt * (1 - 1e-9), 3):.3g}")
    return dt


def _floor_digits(x: float, digits: int) -> float:
    """x rounded down to ``digits`` significant digits, so that an advised bound taken as
    printed still holds (0.00043515 -> 0.000435, never up to a value that fails)."""
    step = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return math.floor(x / step * (1 + 1e-12)) * step


def _default_section(section: str, n: int) -> dict[str, np.ndarray]:
    out = {}
    for key, (kind, default, _) in SCHEMA[section].items():
        d = np.asarray(default, float)
        if kind == "joint":
            d = d[:n] if n <= d.size else np.resize(d, n)
        out[key] = d.copy()
    return out


@dataclasses.dataclass(frozen=True)
class Config:
    """A fully resolved configuration (plain numbers), validated on creation.

    plant, nominal, scenario, gains: name -> numpy array; controllers: C1/C2/C3
    gain overrides on top of ``gains``; sim: the ``[sim]`` table.
    """

    plant: Mapping[str, np.ndarray]
    nominal: Mapping[str, np.ndarray]
    scenario: Mapping[str, np.ndarray]
    gains: Mapping[str, np.ndarray]
    controllers: Mapping[str, Mapping[str, np.ndarray]]
    sim: Mapping[str, Any]

    def __post_init__(self):
        _validate(self)

    # -- views -----------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return get_arm(self.sim["arm"]).n

    @property
    def n_steps(self) -> int:
        return int(round(self.sim["duration"] / self.sim["dt"]))

    @property
    def dtype(self):
        dt = jnp.float64 if self.sim["dtype"] == "float64" else jnp.float32
        _check_x64(dt)
        return dt

    def gains_for(self, controller: str) -> dict[str, np.ndarray]:
        if controller not in CONTROLLERS:
            raise ConfigError(f"controller {controller!r} is unknown; allowed: {', '.join(CONTROLLERS)}")
        return {**self.gains, **self.controllers.get(controller, {})}

    def params(self, controller: str = "C1", dtype=None) -> Params:
        """The Params pytree of one controller (arrays of ``dtype``, default sim.dtype)."""
        dt = self.dtype if dtype is None else _check_x64(dtype)
        gains = self.gains_for(controller)  # raises ConfigError for an unknown controller

        def arr(d):
            return {k: jnp.asarray(v, dt) for k, v in d.items()}

        flags = VARIANTS[controller]["flags"]
        return Params(plant=PlantParams(**arr(self.plant)), nominal=PlantParams(**arr(self.nominal)),
                      scenario=ScenarioParams(**arr(self.scenario)),
                      gains=Gains(**arr(gains)),
                      variant=Variant(**{k: jnp.asarray(v, dt) for k, v in flags.items()}))

    def sim_config(self, **overrides) -> SimConfig:
        """The static SimConfig; keyword arguments override its fields."""
        s = self.sim
        kw = dict(arm=s["arm"], dt=float(s["dt"]), n_steps=self.n_steps,
                  record_every=int(s["record_every"]), noise=bool(s["noise"]),
                  pressure_limits=bool(s["pressure_limits"]), lumped=str(s["lumped"]),
                  controller=ControllerOptions(esat_mode=s["esat_mode"],
                                               exact_filter_rate=s["filter_rate"] == "exact",
                                               hidden2=int(s["hidden2"]), hidden3=int(s["hidden3"]),
                                               ru_floor=str(s["ru_floor"])))
        kw.update(overrides)
        return SimConfig(**kw)

    def check_initial_state(self) -> None:
        """ConfigError if the nominal initial state (MODEL.md 1.7: q0, qdot0, chambers
        balancing gravity at rest) fails the run's own health check at t = 0, which
        would flag the run as failed before its first step.

        Called by simulate, compare, sweep and tune before compiling; a Monte Carlo
        realization whose drawn state fails is flagged instead (nothing raises in a batch).
        """
        from .closed_loop import FAIL_REASONS, QDOT_MAX, plant_failure
        from .plant import PlantState, balanced_pressures

        arm = get_arm(self.sim["arm"])
        p = PlantParams(**{k: np.asarray(v, np.float64) for k, v in self.plant.items()})
        q0 = np.asarray(self.scenario["q0"], np.float64)
        qdot0 = np.asarray(self.scenario["qdot0"], np.float64)
        Pa, Pb = balanced_pressures(arm, p, q0)
        code = int(plant_failure(arm, p, PlantState(q=q0, qdot=qdot0, Pa=Pa, Pb=Pb)))
        if code:
            f = lambda a: "[" + ", ".join(f"{float(x):.4g}" for x in np.ravel(a)) + "]"  # noqa: E731
            bound = {2: f" = [{float(p.Pr):.4g}, {float(p.Ps):.4g}] Pa",
                     4: f" (|qdot0| must be < {QDOT_MAX:g} rad/s)"}.get(code, "")
            raise ConfigError(
                f"[scenario] q0 = {f(q0)} rad, qdot0 = {f(qdot0)} rad/s: the initial state (MODEL.md 1.7, "
                f"chambers balancing gravity: Pa = {f(Pa)} Pa, Pb = {f(Pb)} Pa) fails the run's health "
                f"check at t = 0: {FAIL_REASONS[code]}{bound}; choose another q0")

    # -- edits -----------------------------------------------------------
    def with_values(self, table: Mapping[str, Mapping[str, Any]]) -> "Config":
        """A new Config with TOML-style ``{section: {key: value}}`` applied (validated)."""
        return _apply(self, table)

    def with_sim(self, **kv) -> "Config":
        return self.with_values({"sim": kv})

    # -- TOML ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        def lst(d):
            return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}

        from . import __version__
        out = {"hydrojax": {"version": __version__}, "sim": dict(self.sim)}
        for sec in ("plant", "nominal", "scenario", "gains"):
            out[sec] = lst(getattr(self, sec))
        for c, ov in self.controllers.items():
            if ov:
                out[c] = lst(ov)
        return out

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def to_result_toml(self) -> str:
        """``to_toml`` headed by a comment naming the versions that made a result (its last
        bits and its figures' bytes depend on them): what a results folder's config.toml
        holds.  The comment is not read back; [hydrojax] version is."""
        from .io import versions_comment
        return versions_comment() + self.to_toml()


def default_config(arm: str = "two_link") -> Config:
    """MODEL.md's defaults (the paper's scenario) for ``arm``."""
    if arm not in _SIM_CHOICES["arm"]:
        raise ConfigError(f"default_config: arm = {arm!r}; allowed: {', '.join(map(str, _SIM_CHOICES['arm']))}")
    n = get_arm(arm).n
    sections = {s: _default_section(s, n) for s in SCHEMA}
    controllers = {}
    for c, spec in VARIANTS.items():
        controllers[c] = {k: _coerce(c, k, np.asarray(v)[:n], "joint", n) for k, v in spec["gains"].items()}
    return Config(plant=sections["plant"], nominal=sections["nominal"], scenario=sections["scenario"],
                  gains=sections["gains"], controllers=controllers, sim={**SIM_DEFAULTS, "arm": arm})


_TOP_SECTIONS = ("hydrojax", "sim", "plant", "nominal", "scenario", "gains") + CONTROLLERS
_PROVENANCE_KEYS = ("version",)


def _apply(base: Config, table: Mapping[str, Mapping[str, Any]]) -> Config:
    if not isinstance(table, Mapping):  # a list of pairs read as section names: "unknown section [('gains', ..)]"
        raise ConfigError(f"expected a mapping of TOML tables, {{section: {{key: value}}}} such as "
                          f"{{'gains': {{'k1': [90, 500]}}}}; got {type(table).__name__}")
    for sec in table:
        if sec not in _TOP_SECTIONS:
            raise ConfigError(f"unknown section [{sec}]{did_you_mean(sec, _TOP_SECTIONS)}; "
                              f"allowed: {', '.join('[%s]' % s for s in _TOP_SECTIONS)}")
        if not isinstance(table[sec], Mapping):
            raise ConfigError(f"[{sec}] must be a table of key = value")
    # [hydrojax]: provenance written with every result (config.toml); read back, not applied
    for key, value in table.get("hydrojax", {}).items():
        if key not in _PROVENANCE_KEYS:
            raise ConfigError(f"unknown key [hydrojax] {key}; allowed: {', '.join(_PROVENANCE_KEYS)} "
                              "(the provenance hydrojax writes with its results)")
        if not isinstance(value, str):
            raise ConfigError(f"[hydrojax] {key} = {value!r}: expected a string")
    sim = dict(base.sim)
    for key, value in table.get("sim", {}).items():
        if key not in SIM_DEFAULTS:
            raise ConfigError(f"unknown key [sim] {key}{did_you_mean(key, SIM_DEFAULTS)}; allowed: {', '.join(SIM_DEFAULTS)}")
        typ = _SIM_TYPES[key]
        if isinstance(value, np.generic) and np.ndim(value) == 0:  # np.float32(0.5) from Python
            value = value.item()
        if typ is bool and not isinstance(value, bool):
            raise ConfigError(f"[sim] {key} = {value!r}: expected true or false")
        if typ is str and not isinstance(value, str):
            raise ConfigError(f"[sim] {key} = {value!r}: expected a string")
        if typ in (int, float):
            need = _SIM_WHOLE.get(key, "a number")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"[sim] {key} = {value!r}: expected {need}")
            if typ is int and not float(value).is_integer():
                raise ConfigError(f"[sim] {key} = {value!r}: expected {need}")
        sim[key] = typ(value)
    # A different arm changes n: rebuild per-joint defaults before applying values.
    if sim["arm"] != base.sim["arm"]:
        if sim["arm"] not in ARMS:
            raise ConfigError(f"[sim] arm = {sim['arm']!r}; allowed: {', '.join(ARMS)}")
        base = default_config(sim["arm"])
    n = get_arm(sim["arm"]).n
    sections = {s: dict(getattr(base, s)) for s in SCHEMA}
    for sec in SCHEMA:
        for key, value in table.get(sec, {}).items():
            if key not in SCHEMA[sec]:
                raise ConfigError(f"unknown key [{sec}] {key}{did_you_mean(key, SCHEMA[sec])}; "
                                  f"allowed: {', '.join(SCHEMA[sec])}")
            kind, _, check = SCHEMA[sec][key]
            sections[sec][key] = _coerce(sec, key, value, kind, n)
    controllers = {c: dict(v) for c, v in base.controllers.items()}
    for c in CONTROLLERS:
        for key, value in table.get(c, {}).items():
            if key not in SCHEMA["gains"]:
                raise ConfigError(f"unknown key [{c}] {key}{did_you_mean(key, SCHEMA['gains'])}; a controller table "
                                  "overrides [gains] keys: "
                                  f"{', '.join(SCHEMA['gains'])}")
            kind, _, _ = SCHEMA["gains"][key]
            controllers[c][key] = _coerce(c, key, value, kind, n)
    return Config(plant=sections["plant"], nominal=sections["nominal"], scenario=sections["scenario"],
                  gains=sections["gains"], controllers=controllers, sim=sim)


def _check_x64(dtype):
    """float64 asked for while JAX's x64 mode is off would silently run float32."""
    if jnp.dtype(dtype) == jnp.float64 and not jax.config.jax_enable_x64:
        raise ConfigError("[sim] dtype = 'float64' needs JAX's x64 mode, which is off: call "
                          "jax.config.update('jax_enable_x64', True) before using hydrojax (the command "
                          "line does this), or set [sim] dtype = 'float32'")
    return dtype


def _check_dtype_range(cfg: Config) -> None:
    """Refuse a value that [sim] dtype cannot hold: beyond its largest number (cast to inf) or,
    for a key that must be > 0, below its smallest normal number (a denormal, flushed to 0 by
    XLA:CPU, or 0).  The checks above run in float64; the run casts every value to the dtype."""
    dtype = str(cfg.sim["dtype"])
    fi = np.finfo(dtype)
    tables = [(sec, sec, getattr(cfg, sec)) for sec in SCHEMA]
    tables += [(c, "gains", cfg.controllers.get(c, {})) for c in CONTROLLERS]
    for name, schema_sec, d in tables:
        for key, v in d.items():
            a = np.abs(np.asarray(v, float))
            if np.any(a > fi.max):
                raise ConfigError(f"[{name}] {key} = {np.asarray(v).tolist()}: beyond the largest {dtype} number "
                                  f"({fi.max:.4g}), so [sim] dtype = '{dtype}' would make it inf; expected "
                                  f"|value| <= {fi.max:.4g}" + (" (or [sim] dtype = 'float64')"
                                                                if dtype == "float32" else ""))
            if SCHEMA[schema_sec][key][2] == "pos" and np.any((a > 0) & (a < fi.tiny)):  # 0: refused as <= 0
                raise ConfigError(f"[{name}] {key} = {np.asarray(v).tolist()}: below the smallest normal {dtype} "
                                  f"number ({fi.tiny:.4g}), which [sim] dtype = '{dtype}' flushes to 0, but {key} "
                                  f"must be > 0; expected a value >= {fi.tiny:.4g}"
                                  + (" (or [sim] dtype = 'float64')" if dtype == "float32" else ""))


def _validate(cfg: Config) -> None:
    s = cfg.sim
    for key, choices in _SIM_CHOICES.items():
        if s[key] not in choices:
            raise ConfigError(f"[sim] {key} = {s[key]!r}; allowed: {', '.join(map(str, choices))}")
    if not (s["dt"] > 0 and math.isfinite(s["dt"])):
        raise ConfigError(f"[sim] dt = {s['dt']!r}: must be a finite number > 0")
    if not (s["duration"] > 0 and math.isfinite(s["duration"])):
        raise ConfigError(f"[sim] duration = {s['duration']!r}: must be a finite number > 0")
    check_step_count("[sim] duration", s["duration"], s["dt"])
    steps = s["duration"] / s["dt"]
    if not whole_steps(s["duration"], s["dt"]):  # None, or 0 steps
        raise ConfigError(f"[sim] duration = {s['duration']} is not a whole number of steps of "
                          f"dt = {s['dt']} ({steps:.12g} steps); choose a duration that is a multiple of dt")
    if s["record_every"] < 1:
        raise ConfigError(f"[sim] record_every = {s['record_every']}: must be >= 1")
    for key in ("hidden2", "hidden3"):
        if not 1 <= s[key] <= MAX_HIDDEN:
            raise ConfigError(f"[sim] {key} = {s[key]}: expected a whole number in [1, {MAX_HIDDEN}] "
                              "(MODEL.md's widths are 10 and 13)")
    if not 0 <= s["seed"] < 2 ** 31:  # every command draws its keys from a 31-bit seed
        raise ConfigError(f"[sim] seed = {s['seed']}: expected a whole number in [0, 2^31)")
    n = cfg.n_joints
    for sec in SCHEMA:
        d = getattr(cfg, sec)
        for key, (kind, _, check) in SCHEMA[sec].items():
            if key not in d:
                raise ConfigError(f"[{sec}] {key} is missing")
            if np.shape(d[key]) != _shape_of(kind, n):
                raise ConfigError(f"[{sec}] {key} has shape {np.shape(d[key])}; expected {_shape_of(kind, n)}")
            _check_range(sec, key, np.asarray(d[key]), check)
    _check_dtype_range(cfg)
    for sec in ("plant", "nominal"):
        d = getattr(cfg, sec)
        if not d["Ps"] > d["Pr"]:
            raise ConfigError(f"[{sec}] Ps = {d['Ps']} must exceed Pr = {d['Pr']}")
    if s["ru_floor"] == "half_supply" and not cfg.nominal["Pr"] <= 0.5 * cfg.nominal["Ps"]:
        raise ConfigError(f"[nominal] Pr = {cfg.nominal['Pr']}: {NOMINAL_PR_NEED} (Ps/2 = {0.5 * cfg.nominal['Ps']})")
    for c in CONTROLLERS:
        g = cfg.gains_for(c)
        where = "[gains]" if not cfg.controllers.get(c) else f"[gains] with [{c}]"
        for key, (kind, _, check) in SCHEMA["gains"].items():
            _check_range(c if key in cfg.controllers.get(c, {}) else "gains", key, np.asarray(g[key]), check)
        if np.any(g["u_hi"] <= g["u_lo"]):
            raise ConfigError(f"{where} u_lo = {g['u_lo'].tolist()}, u_hi = {g['u_hi'].tolist()}: "
                              "need u_lo < u_hi")
        over = _rk4_excess(g, s["dt"])
        if over is not None:
            key, a = over
            raise ConfigError(f"{where} {key} = {g[key].tolist()} with [sim] dt = {s['dt']}: {key}*dt = "
                              f"{float(np.max(a)) * s['dt']:.3g} " + _rk4_advice(key, g, s["dt"]))


# MODEL.md 2.3 floors the controller's valve gain at 1e-3 of its value at Pa = Pb = Ps/2, which
# is positive (the floor keeps tau = v / Ru finite and of the sign of v) only where Ps/2 >= Pr:
# above it that reference state lies below the return pressure and its root is negative.
# [sim] ru_floor = "mid_range" references the floor at (Ps + Pr)/2 instead (valve.valve_gain).
NOMINAL_PR_NEED = ("must be <= Ps/2: MODEL.md 2.3 floors the controller's valve gain at 1e-3 of its value at "
                   "Pa = Pb = Ps/2, which is sure to be positive only where Ps/2 >= Pr; [sim] ru_floor = \"mid_range\" "
                   "references it at (Ps + Pr)/2 instead")


def check_values(params: Params, dt: float, batch: Optional[int] = None, ru_floor: str = "half_supply") -> None:
    """ValueError naming the first leaf of a Params built or changed by hand whose value a
    Config refuses (``_validate``: finite, MODEL.md sec. 6's ranges, Ps > Pr, u_lo < u_hi, the
    rate gains inside the RK4 margin at ``dt``, the nominal Pr <= Ps/2 unless ``ru_floor`` is
    "mid_range"), and with ``batch`` the realization.

    Only concrete values are checked: ``simulation.run_batch``'s, and ``closed_loop.run``'s
    called outside ``jit``; under a transformation a leaf has no value to check."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params)):
        return

    def refuse(name, a, bad, need, other=None):
        """``need`` may name ``{other}``, the value ``a`` is compared with (the realization's)."""
        if batch is None:
            raise ValueError(f"Params.{name} = {a.tolist()}: " + need.format(other=np.asarray(other).tolist()))
        i = int(np.argmax(np.reshape(bad, (bad.shape[0], -1)).any(axis=1)))
        mine = None if other is None else np.asarray(other)[i]
        raise ValueError(f"Params.{name} = {a[i].tolist()} in realization {i} of the batch: "
                         + need.format(other=np.asarray(mine).tolist()))

    def arr(v):
        return np.asarray(v, np.float64)

    for group in SCHEMA:
        tree = getattr(params, group)
        for key, (_, _, check) in SCHEMA[group].items():
            a = arr(getattr(tree, key))
            if not np.all(np.isfinite(a)):
                refuse(f"{group}.{key}", a, ~np.isfinite(a), "values must be finite")
            bad = _out_of_range(a, check)
            if bad is not None:
                refuse(f"{group}.{key}", a, *bad)
    for group in ("plant", "nominal"):
        Ps, Pr = arr(getattr(params, group).Ps), arr(getattr(params, group).Pr)
        if np.any(Ps <= Pr):
            refuse(f"{group}.Ps", Ps, Ps <= Pr, "must exceed Pr = {other}", Pr)
    Ps, Pr = arr(params.nominal.Ps), arr(params.nominal.Pr)
    if ru_floor == "half_supply" and np.any(Pr > 0.5 * Ps):
        refuse("nominal.Pr", Pr, Pr > 0.5 * Ps, NOMINAL_PR_NEED + " (Ps/2 = {other})", 0.5 * Ps)
    g = params.gains
    lo, hi = arr(g.u_lo), arr(g.u_hi)
    if np.any(hi <= lo):
        refuse("gains.u_hi", hi, hi <= lo, "must exceed u_lo = {other}", lo)
    rate = {k: getattr(g, k) for k in RATE_GAINS}
    over = _rk4_excess(rate, dt)
    if over is not None:
        key, a = over
        refuse(f"gains.{key}", a, a * dt > DT_MARGIN * RK4_REAL_LIMIT,
               f"{key}*dt " + _rk4_advice(key, rate, dt, at=f" at dt = {dt}"))


def as_config(config: "Config | str | Path | Mapping | None") -> "Config":
    """The Config that ``config`` names: a Config as it is, the path of a TOML file,
    a mapping of TOML tables over MODEL.md's defaults (``{"gains": {"k1": [90, 500]}}``,
    checked key by key as a file would be), or None (the defaults)."""
    if isinstance(config, Config):
        return config
    if config is None or isinstance(config, Mapping):
        return load_config(overrides=config)
    if isinstance(config, (str, Path)):
        return load_config(config)
    raise TypeError(f"config: expected a Config, the path of a TOML file, a mapping of TOML tables "
                    f"({{'gains': {{'k1': [90, 500]}}}}) or None; got {type(config).__name__}")


def load_config(path: str | Path | None = None, overrides: Mapping[str, Mapping[str, Any]] | None = None,
                base: Config | None = None) -> Config:
    """Defaults, then the TOML file at ``path``, then ``overrides`` (same layout)."""
    cfg = base if base is not None else default_config()
    if path is not None:
        table = read_toml(path, "config file")
        # the arm goes first, so per-joint defaults match its n
        if isinstance(table.get("sim"), Mapping) and "arm" in table["sim"]:
            cfg = _apply(cfg, {"sim": {"arm": table["sim"]["arm"]}})
        cfg = _apply(cfg, table)
    if overrides:
        cfg = _apply(cfg, copy.deepcopy(dict(overrides)))
    return cfg
