"""Distributions of Monte Carlo realizations: which plant and scenario values are drawn, and how.

A distribution is a TOML file.  Each perturbed value is a table named after
its section and key of MODEL.md sec. 6 (``[plant.<key>]`` or
``[scenario.<key>]``) holding a *law*; ``[noise]`` sets the sensor noise and
an optional ``[distribution]`` table names and describes the file::

    [distribution]
    name = "robustness"
    description = "plant and disturbance uncertainty of a fielded arm"

    [plant.beta]              # bulk modulus: nominal x U(0.7, 1.3)
    law = "scale"
    lo = 0.7
    hi = 1.3

    [plant.JL]                # payload: U(5, 25) kg, absolute
    law = "uniform"
    lo = 5.0
    hi = 25.0

    [plant.Bv]                # bounds may be given per joint
    law = "scale"
    lo = [0.5, 0.8]
    hi = [2.0, 1.2]

    [plant.Fc]                # or a different law per joint
    per_joint = [{ law = "scale", lo = 0.5, hi = 2.0 }, { law = "nominal" }]

    [scenario.fd_phase]       # disturbance phase U(0, 2 pi) rad
    law = "uniform"
    lo = 0.0
    hi = 6.283185307179586

    [scenario.q0]             # initial angles: nominal + U(-0.05, 0.05) rad
    law = "offset"
    lo = -0.05
    hi = 0.05

    [noise]
    enabled = true            # default: the config's [sim] noise
    # seed = 7                # noise from its own seed (parameters keep theirs)
    # common = false          # true: every realization sees one noise sequence

Laws (``x`` is the config's value of the key -- its ``[plant]`` or
``[scenario]`` entry, never ``[nominal]``):

=============  ======================  =========================================
law            fields                  value drawn
=============  ======================  =========================================
``uniform``    ``lo``, ``hi``          U(lo, hi)
``normal``     ``mean``, ``std``       N(mean, std^2); optional ``min``/``max``
                                       truncate it (inverse-CDF, no clipping)
``lognormal``  ``mu``, ``sigma``       exp(N(mu, sigma^2))
``scale``      ``lo``, ``hi``          x * U(lo, hi)
``offset``     ``lo``, ``hi``          x + U(lo, hi)
``nominal``    --                      x (only useful inside ``per_joint``)
=============  ======================  =========================================

A per-joint key (MODEL.md's per-joint values; also the fixed-length keys
``Qd_amp`` (2), ``Fe_coef`` (6), ``Qe1_coef``/``Qe2_coef`` (3)) is drawn
element by element, independently; every numeric field is one number (all
elements) or a list with one per element.  ``common = true`` draws one
standard variate for all elements of the key (perfectly correlated joints).
``per_joint = [{...}, {...}]`` gives each element its own law.

Only the plant and the scenario are perturbed: the controller keeps its
nominal model, so a ``[nominal]`` (or ``[gains]``, ``[sim]``) table is an
error.  Every error -- unknown section, key, law or field; ``lo >= hi``;
a negative ``std``/``sigma``; a wrong number of per-joint values; a law that
can draw a value outside the key's physical range or beyond the simulation
dtype's largest number (a lognormal: exp(mu + 8 sigma)); a non-string
``[distribution]`` name or description -- raises
``hydrojax.ConfigError`` naming the table, before anything is compiled.

Reproducibility: realization ``i`` of seed ``s`` uses
``key_i = fold_in(PRNGKey(s), i)``, split into a parameter key and a noise
key.  Each perturbed key draws from ``fold_in(parameter_key, crc32(name))``
and element ``e`` from ``fold_in(that, e)``: a realization's values depend
only on (seed, i, its own law), so adding a perturbed key to a file does not
change the draws of the others, and no block size or device count can
change them.  Draws are made in float64 (then cast to the simulation dtype),
so float32 and float64 sweeps run the same realizations.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import zlib
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .config import Config, ConfigError, did_you_mean, read_toml
from .params import SCHEMA

__all__ = ["LAWS", "ElementLaw", "Entry", "NoiseSpec", "Distribution", "load_distribution",
           "parse_distribution", "packaged_distributions", "draw", "noise_keys", "realization_keys",
           "require_x64"]

# law -> its numeric fields (required, optional)
LAWS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "uniform": (("lo", "hi"), ()),
    "normal": (("mean", "std"), ("min", "max")),
    "lognormal": (("mu", "sigma"), ()),
    "scale": (("lo", "hi"), ()),
    "offset": (("lo", "hi"), ()),
    "nominal": ((), ()),
}
PERTURBABLE = ("plant", "scenario")
_TABLE_FIELDS = ("law", "common", "per_joint")
_NOISE_FIELDS = ("enabled", "seed", "common")
_META_FIELDS = ("name", "description")
_TRUNC_SIGMA = 8.0  # an untruncated normal is checked against the key's range out to 8 std


@dataclasses.dataclass(frozen=True)
class ElementLaw:
    """The law of one element of a key (a, b: its two parameters; lo/hi: normal truncation)."""

    law: str
    a: float = 0.0
    b: float = 0.0
    lo: float = -math.inf
    hi: float = math.inf

    def to_dict(self) -> dict:
        req, opt = LAWS[self.law]
        out: dict[str, Any] = {"law": self.law}
        for name, v in zip(req, (self.a, self.b)):
            out[name] = v
        if "min" in opt and math.isfinite(self.lo):
            out["min"] = self.lo
        if "max" in opt and math.isfinite(self.hi):
            out["max"] = self.hi
        return out


@dataclasses.dataclass(frozen=True)
class Entry:
    """One perturbed key: section ("plant"/"scenario"), key, one law per element, common variate."""

    section: str
    key: str
    laws: tuple[ElementLaw, ...]
    shape: tuple[int, ...]
    common: bool = False

    @property
    def name(self) -> str:
        """Column name stem of this key (``param_<name>``)."""
        return self.key

    @property
    def table(self) -> str:
        return f"[{self.section}.{self.key}]"

    def to_dict(self) -> dict:
        if len(set(self.laws)) == 1:
            out = dict(self.laws[0].to_dict())
        else:
            out = {"per_joint": [law.to_dict() for law in self.laws]}
        if self.common:
            out["common"] = True
        return out


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """enabled: None = the config's [sim] noise; seed: None = the sweep's seed; common: one sequence for all."""

    enabled: Optional[bool] = None
    seed: Optional[int] = None
    common: bool = False

    def to_dict(self) -> dict:
        out: dict[str, Any] = {}
        if self.enabled is not None:
            out["enabled"] = self.enabled
        if self.seed is not None:
            out["seed"] = self.seed
        if self.common:
            out["common"] = True
        return out


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A parsed, validated distribution (see the module docstring for the file format)."""

    entries: tuple[Entry, ...]
    noise: NoiseSpec = NoiseSpec()
    name: str = "custom"
    description: str = ""
    n_joints: int = 2

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.key for e in self.entries)

    def entry(self, key: str) -> Entry:
        for e in self.entries:
            if e.key == key:
                return e
        raise KeyError(key)

    def noise_enabled(self, cfg: Config) -> bool:
        return bool(cfg.sim["noise"]) if self.noise.enabled is None else self.noise.enabled

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"distribution": {"name": self.name}}
        if self.description:
            out["distribution"]["description"] = self.description
        for sec in PERTURBABLE:
            tab = {e.key: e.to_dict() for e in self.entries if e.section == sec}
            if tab:
                out[sec] = tab
        noise = self.noise.to_dict()
        if noise:
            out["noise"] = noise
        return out

    def to_toml(self) -> str:
        """A TOML text that parses back to this very distribution."""
        return tomli_w.dumps(self.to_dict())

    def digest(self) -> str:
        """SHA-256 of the canonical form (what a stored sweep checks on resume)."""
        d = self.to_dict()
        d["distribution"].pop("description", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def check(self, cfg: Config) -> None:
        """Check every law against ``cfg`` (joint count, physical range); raises ConfigError."""
        _check_against(self, cfg)


# ----------------------------------------------------------------------------- parsing
def _shape_of(section: str, key: str, n: int) -> tuple[int, ...]:
    kind = SCHEMA[section][key][0]
    return () if kind == "scalar" else (n,) if kind == "joint" else (int(kind),)


def _number(where: str, field: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where} {field} = {v!r}: expected a number")
    f = float(v)
    if not math.isfinite(f):
        raise ConfigError(f"{where} {field} = {v!r}: must be finite")
    return f


def _per_element(where: str, field: str, v, size: int) -> list[float]:
    """A field given once for all elements or as a list of ``size`` numbers (size 0: a scalar key)."""
    if isinstance(v, list):
        if size == 0:
            raise ConfigError(f"{where} {field} has {len(v)} values; the key is a single number, so "
                              f"{field} must be one number")
        if len(v) != size:
            raise ConfigError(f"{where} {field} has {len(v)} values; expected one number for all "
                              f"elements or one per element ({size})")
        return [_number(where, f"{field}[{j}]", x) for j, x in enumerate(v)]
    return [_number(where, field, v)] * max(size, 1)


def _parse_law(where: str, table: Mapping[str, Any], size: int, allowed_extra=()) -> list[ElementLaw]:
    """The per-element laws of one law table (size 0: a scalar key, one law)."""
    if "law" not in table:
        raise ConfigError(f"{where} needs law = one of {', '.join(map(repr, LAWS))} (or per_joint = [...])")
    law = table["law"]
    if not isinstance(law, str) or law not in LAWS:
        raise ConfigError(f"{where} law = {law!r} is unknown; allowed: {', '.join(LAWS)}")
    req, opt = LAWS[law]
    for field in table:
        if field not in req + opt + ("law",) + tuple(allowed_extra):
            allowed = ", ".join(("law",) + req + opt + tuple(allowed_extra))
            raise ConfigError(f"{where} has unknown field {field!r} for law {law!r}; allowed: {allowed}")
    for field in req:
        if field not in table:
            raise ConfigError(f"{where} law {law!r} needs {' and '.join(req)}; {field} is missing")
    vals = {f: _per_element(where, f, table[f], size) for f in req + opt if f in table}
    per_joint = any(isinstance(table[f], list) for f in vals)
    out = []
    for j in range(max(size, 1)):
        w = f"{where} [element {j}]" if per_joint else where
        a = vals[req[0]][j] if req else 0.0
        b = vals[req[1]][j] if req else 0.0
        lo = vals["min"][j] if "min" in vals else -math.inf
        hi = vals["max"][j] if "max" in vals else math.inf
        if law in ("uniform", "scale", "offset") and not a < b:
            raise ConfigError(f"{w} {law}: lo = {a:g} must be < hi = {b:g}")
        if law == "normal":
            if b < 0:
                raise ConfigError(f"{w} normal: std = {b:g} must be >= 0")
            if not lo < hi:
                raise ConfigError(f"{w} normal: min = {lo:g} must be < max = {hi:g}")
            if not (lo <= a <= hi):
                raise ConfigError(f"{w} normal: mean = {a:g} must lie in [min, max] = [{lo:g}, {hi:g}]")
        if law == "lognormal" and b < 0:
            raise ConfigError(f"{w} lognormal: sigma = {b:g} must be >= 0")
        out.append(ElementLaw(law=law, a=a, b=b, lo=lo, hi=hi))
    return out


def parse_distribution(table: Mapping[str, Any], n_joints: int = 2, name: str = "custom") -> Distribution:
    """A Distribution from a TOML-style table (as ``tomllib`` returns it); raises ConfigError."""
    if not isinstance(table, Mapping):
        raise ConfigError("a distribution must be a table of [plant.<key>] / [scenario.<key>] laws")
    entries = []
    noise = NoiseSpec()
    description = ""
    for sec, body in table.items():
        if sec == "distribution":
            if not isinstance(body, Mapping):
                raise ConfigError("[distribution] must be a table (name, description)")
            for f in body:
                if f not in _META_FIELDS:
                    raise ConfigError(f"[distribution] has unknown field {f!r}; allowed: {', '.join(_META_FIELDS)}")
            for f in _META_FIELDS:
                if f in body and not isinstance(body[f], str):
                    raise ConfigError(f"[distribution] {f} = {body[f]!r}: expected a string (in quotes, "
                                      f"e.g. {f} = \"{'mine' if f == 'name' else 'what it models'}\")")
            if "name" in body and not body["name"].strip():
                raise ConfigError(f"[distribution] name = {body['name']!r}: expected a non-empty string")
            name = body.get("name", name)
            description = body.get("description", "")
            continue
        if sec == "noise":
            noise = _parse_noise(body)
            continue
        if sec in ("nominal", "gains", "sim", "C1", "C2", "C3"):
            raise ConfigError(f"[{sec}] cannot be perturbed: a sweep draws the true plant ([plant]) and the "
                              "scenario ([scenario]); the controller keeps its nominal model and gains "
                              "(set those in the --config file)")
        if sec not in PERTURBABLE:
            raise ConfigError(f"unknown section [{sec}] in distribution; allowed: [plant.<key>], "
                              "[scenario.<key>], [noise], [distribution]")
        if not isinstance(body, Mapping):
            raise ConfigError(f"[{sec}] must hold one table per perturbed key, e.g. [{sec}.<key>] law = ...")
        for key, spec in body.items():
            where = f"[{sec}.{key}]"
            if key not in SCHEMA[sec]:
                raise ConfigError(f"unknown key {where}{did_you_mean(key, SCHEMA[sec])}; [{sec}] keys: {', '.join(SCHEMA[sec])}")
            if not isinstance(spec, Mapping):
                raise ConfigError(f"{where} must be a table with law = ... (got {spec!r})")
            entries.append(_parse_entry(sec, key, spec, n_joints))
    return Distribution(entries=tuple(entries), noise=noise, name=name, description=description,
                        n_joints=n_joints)


def _parse_entry(sec: str, key: str, spec: Mapping[str, Any], n: int) -> Entry:
    where = f"[{sec}.{key}]"
    shape = _shape_of(sec, key, n)
    size = int(np.prod(shape)) if shape else 0
    common = spec.get("common", False)
    if not isinstance(common, bool):
        raise ConfigError(f"{where} common = {common!r}: expected true or false")
    if "per_joint" in spec:
        for f in spec:
            if f not in ("per_joint", "common"):
                raise ConfigError(f"{where} has both per_joint and {f!r}: give the law either once "
                                  "(law = ..., fields) or per joint (per_joint = [{law = ...}, ...])")
        pj = spec["per_joint"]
        if not shape:
            raise ConfigError(f"{where} is a single number; per_joint is only for per-joint keys")
        if not isinstance(pj, list) or not all(isinstance(t, Mapping) for t in pj):
            raise ConfigError(f"{where} per_joint must be a list of tables, e.g. "
                              "[{law = \"scale\", lo = 0.5, hi = 2.0}, {law = \"nominal\"}]")
        if len(pj) != size:
            raise ConfigError(f"{where} per_joint has {len(pj)} laws; {key} has {size} elements")
        laws = []
        for j, t in enumerate(pj):
            laws += _parse_law(f"{where} per_joint[{j}]", t, 0)
    else:
        laws = _parse_law(where, spec, size, allowed_extra=("common",))
    return Entry(section=sec, key=key, laws=tuple(laws), shape=shape, common=common)


def _parse_noise(body) -> NoiseSpec:
    if not isinstance(body, Mapping):
        raise ConfigError("[noise] must be a table (enabled, seed, common)")
    for f in body:
        if f not in _NOISE_FIELDS:
            raise ConfigError(f"[noise] has unknown field {f!r}; allowed: {', '.join(_NOISE_FIELDS)}")
    enabled = body.get("enabled")
    if enabled is not None and not isinstance(enabled, bool):
        raise ConfigError(f"[noise] enabled = {enabled!r}: expected true or false")
    seed = body.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 31):
        raise ConfigError(f"[noise] seed = {seed!r}: expected a whole number in [0, 2^31)")
    common = body.get("common", False)
    if not isinstance(common, bool):
        raise ConfigError(f"[noise] common = {common!r}: expected true or false")
    return NoiseSpec(enabled=enabled, seed=seed, common=common)


def packaged_distributions() -> dict[str, Path]:
    """Distributions shipped in hydrojax/data (files with a [distribution] table), by name."""
    out = {}
    for p in resources.files("hydrojax").joinpath("data").iterdir():
        if p.name.endswith(".toml"):
            try:
                table = tomllib.loads(p.read_text())
            except tomllib.TOMLDecodeError:
                continue
            if "distribution" in table:
                out[p.name[:-5]] = Path(str(p))
    return out


def load_distribution(source: "str | Path | Mapping | Distribution" = "robustness",
                      config: Optional[Config] = None) -> Distribution:
    """A distribution by packaged name (``"robustness"``), TOML path, table or Distribution.

    With ``config`` the laws are also checked against it (joint count and
    physical ranges), so every error is raised here, before compiling.
    """
    n = config.n_joints if config is not None else 2
    if isinstance(source, Distribution):
        dist = source
    elif isinstance(source, Mapping):
        dist = parse_distribution(source, n)
    elif not isinstance(source, (str, Path)):
        raise TypeError(f"distribution: expected a packaged name, the path of a TOML file, a mapping of "
                        f"TOML tables or a Distribution; got {type(source).__name__}")
    else:
        p = Path(source)
        packaged = not p.is_file()
        if packaged:
            known = packaged_distributions()
            if str(source) in known:
                p = known[str(source)]
            else:
                raise ConfigError(f"distribution {str(source)!r} is neither a file nor a packaged distribution "
                                  f"(packaged: {', '.join(sorted(known)) or 'none'})")
        table = read_toml(p, "distribution file")  # its errors name the file already
        try:
            dist = parse_distribution(table, n, name=p.stem)
            if config is not None:
                dist.check(config)
        except ConfigError as e:
            if packaged:
                raise
            # a bare "[plant.beta] ..." from the file `tune` reads reads like its --config's [plant] beta
            raise ConfigError(f"distribution file {str(p)!r}: {e}") from None
        return dist
    if config is not None:
        dist.check(config)
    return dist


# ----------------------------------------------------------------------------- checks
def _support(law: ElementLaw, x: float) -> tuple[float, float]:
    """Smallest and largest value the law can draw (normal and lognormal's exponent: +-8 std
    unless truncated).  A lognormal is > 0 everywhere, so it passes a "> 0" check."""
    if law.law == "uniform":
        return law.a, law.b
    if law.law == "scale":
        return min(x * law.a, x * law.b), max(x * law.a, x * law.b)
    if law.law == "offset":
        return x + law.a, x + law.b
    if law.law == "normal":
        return (max(law.lo, law.a - _TRUNC_SIGMA * law.b), min(law.hi, law.a + _TRUNC_SIGMA * law.b))
    if law.law == "lognormal":
        lo, hi = _lognormal_exponents(law)
        return _exp(lo), _exp(hi)
    return x, x


def _lognormal_exponents(law: ElementLaw) -> tuple[float, float]:
    """The range of a lognormal's exponent that is checked: mu -+ 8 sigma."""
    return law.a - _TRUNC_SIGMA * law.b, law.a + _TRUNC_SIGMA * law.b


def _exp(x: float) -> float:
    """exp without OverflowError (inf beyond the largest float64)."""
    try:
        return math.exp(x)
    except OverflowError:
        return math.inf


def _check_representable(w: str, law: ElementLaw, lo: float, hi: float, dtype: str) -> None:
    """Refuse a law that can draw a value beyond the simulation dtype's largest number (an inf)."""
    big = float(np.finfo(dtype).max)
    if law.law == "lognormal":
        top = _lognormal_exponents(law)[1]
        if top > math.log(big):
            raise ConfigError(f"{w} lognormal: mu + 8 sigma = {top:.6g} but exp(mu + 8 sigma) must stay below "
                              f"the largest {dtype} number ({big:.4g}), i.e. mu + 8 sigma <= {math.log(big):.6g}; "
                              "lower mu or sigma")
        return
    worst = max(abs(lo), abs(hi))
    if not worst <= big:
        how = ("narrow mean/std or truncate it with min/max" if law.law == "normal"
               else "narrow the bounds (lo, hi)")
        raise ConfigError(f"{w} {law.law} can draw {(hi if abs(hi) >= abs(lo) else lo):.4g}, beyond the largest "
                          f"{dtype} number ({big:.4g}); {how}")


def _check_against(dist: Distribution, cfg: Config) -> None:
    n = cfg.n_joints
    dtype = str(cfg.sim["dtype"])  # the drawn values are cast to it
    tiny = float(np.finfo(dtype).tiny)
    for e in dist.entries:
        shape = _shape_of(e.section, e.key, n)
        if shape != e.shape:
            raise ConfigError(f"{e.table} was read for {e.shape[0] if e.shape else 1} element(s), but the "
                              f"config's arm has {shape[0] if shape else 1}")
        check = SCHEMA[e.section][e.key][2]
        nominal = np.broadcast_to(np.asarray(getattr(cfg, e.section)[e.key], float), shape).reshape(-1)
        nominal = nominal if nominal.size else np.asarray([float(getattr(cfg, e.section)[e.key])])
        for j, law in enumerate(e.laws):
            lo, hi = _support(law, float(nominal[j]))
            w = e.table if len(e.laws) == 1 else f"{e.table} [element {j}]"
            _check_representable(w, law, lo, hi, dtype)
            if check == "pos" and law.law == "lognormal" and lo < tiny:
                # exp(N(mu, sigma^2)) > 0, but not in floating point: below the smallest normal number
                # it is a denormal (flushed to zero by XLA:CPU) or 0
                bottom = _lognormal_exponents(law)[0]
                raise ConfigError(f"{w} lognormal: mu - 8 sigma = {bottom:.6g}, so it can draw {lo:.4g}, below the "
                                  f"smallest normal {dtype} number ({tiny:.4g}), but {e.key} must be > 0; "
                                  f"raise mu or lower sigma (mu - 8 sigma >= {math.log(tiny):.6g})")
            if check == "pos" and lo <= 0:
                how = ("a normal law reaches it within 8 std: truncate it with a min > 0 (min = 0 can still "
                       "draw 0)" + (f", e.g. min = {0.1 * law.a:.3g} (a tenth of the mean)" if law.a > 0 else
                                    ", or give it a mean > 0")
                       if law.law == "normal" else "narrow the bounds")
                raise ConfigError(f"{w} {law.law} can draw {lo:.4g} but {e.key} must be > 0; {how}")
            if check == "pos" and lo < tiny:  # > 0, but a denormal (flushed to 0 by XLA:CPU) in the dtype
                raise ConfigError(f"{w} {law.law} can draw {lo:.4g}, below the smallest normal {dtype} number "
                                  f"({tiny:.4g}), which the run flushes to 0, but {e.key} must be > 0; narrow the "
                                  f"law so that it draws values >= {tiny:.4g}")
            if check == "nonneg" and lo < 0:
                how = ("a normal law reaches it within 8 std: truncate it with min = 0"
                       if law.law == "normal" else "narrow the bounds")
                raise ConfigError(f"{w} {law.law} can draw {lo:.4g} but {e.key} must be >= 0; {how}")
    # the drawn supply pressure must stay above the drawn return pressure
    rng = {}
    for k in ("Ps", "Pr"):
        x = float(cfg.plant[k])
        rng[k] = _support(dist.entry(k).laws[0], x) if ("plant", k) in {(e.section, e.key) for e in dist.entries} \
            else (x, x)
    if rng["Ps"][0] <= rng["Pr"][1]:
        raise ConfigError(f"[plant.Ps] / [plant.Pr]: the drawn supply pressure Ps can fall to the drawn return "
                          f"pressure Pr ({rng['Ps'][0]:.4g} <= {rng['Pr'][1]:.4g} Pa); narrow their laws")


def require_x64() -> None:
    """Realizations are drawn in float64: refuse (clearly) when JAX's x64 mode is off."""
    if not jax.config.jax_enable_x64:
        raise ConfigError("Monte Carlo realizations are drawn in float64, so JAX's x64 mode must be on: "
                          "call jax.config.update('jax_enable_x64', True) first (the sweep CLI does this)")


# ----------------------------------------------------------------------------- drawing
def _name_id(entry: Entry) -> int:
    return zlib.crc32(f"{entry.section}.{entry.key}".encode()) & 0x7FFFFFFF


# Draws run in padded chunks of this many realizations, so that one compiled
# program serves every batch size (a sweep's last block, a capacity screen, a
# tuning batch) instead of one compile per length.  Realization i's values do
# not depend on its neighbours (test_distributions checks it bit for bit), so
# the padding changes nothing but the number of programs.
_CHUNK = 256


def _by_realization(seed: int, indices, fn):
    """``fn(parameter_keys, noise_keys)`` of realizations ``indices``, run in zero-padded chunks of
    ``_CHUNK``; the outputs' leaves as numpy, cut to ``len(indices)``."""
    s = jnp.asarray(int(seed), jnp.uint32)
    idx = np.asarray(indices).astype(np.uint32).reshape(-1)
    n = idx.shape[0]
    padded = np.zeros(-(-max(n, 1) // _CHUNK) * _CHUNK, np.uint32)
    padded[:n] = idx
    parts = [jax.tree_util.tree_map(np.asarray, fn(*_realization_keys(s, padded[i:i + _CHUNK])))
             for i in range(0, padded.size, _CHUNK)]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *parts)


def realization_keys(seed: int, indices):
    """(parameter_key, noise_key) of realizations ``indices``: each (len, 2) uint32, numpy.

    ``key_i = fold_in(PRNGKey(seed), i)`` split in two: realization i's draws
    depend only on (seed, i).
    """
    return _by_realization(seed, indices, lambda pkeys, nkeys: (pkeys, nkeys))


@jax.jit
def _realization_keys(seed, idx):
    base = jax.random.PRNGKey(seed)

    def one(i):
        k = jax.random.split(jax.random.fold_in(base, i))
        return k[0], k[1]

    return jax.vmap(one)(idx)


def noise_keys(dist: Distribution, seed: int, indices):
    """The measurement-noise key of each realization in ``indices`` ((len, 2) uint32)."""
    idx = np.asarray(indices)
    if dist.noise.seed is None and not dist.noise.common:
        return np.asarray(realization_keys(seed, idx)[1])
    s = int(seed if dist.noise.seed is None else dist.noise.seed)
    if dist.noise.common:
        idx = np.zeros_like(idx)
    return np.asarray(realization_keys(s, idx)[1])


def _element(law: ElementLaw, key, x):
    f64 = jnp.float64
    if law.law == "nominal":
        return x
    if law.law in ("uniform", "scale", "offset"):
        u = jax.random.uniform(key, (), f64)
        v = law.a + (law.b - law.a) * u
        return x * v if law.law == "scale" else x + v if law.law == "offset" else v
    if law.law == "normal":
        if law.b == 0.0:
            return jnp.asarray(law.a, f64)
        if math.isfinite(law.lo) or math.isfinite(law.hi):
            lo = (law.lo - law.a) / law.b if math.isfinite(law.lo) else -jnp.inf
            hi = (law.hi - law.a) / law.b if math.isfinite(law.hi) else jnp.inf
            z = jax.random.truncated_normal(key, jnp.asarray(lo, f64), jnp.asarray(hi, f64), (), f64)
            return jnp.clip(law.a + law.b * z, law.lo, law.hi)
        return law.a + law.b * jax.random.normal(key, (), f64)
    if law.law == "lognormal":
        return jnp.exp(law.a + law.b * jax.random.normal(key, (), f64))
    raise AssertionError(law.law)


def _draw_entry(entry: Entry, pkey, nominal):
    """One realization's value of one key (float64, the key's shape)."""
    k = jax.random.fold_in(pkey, _name_id(entry))
    flat = jnp.reshape(nominal, (-1,))
    vals = [_element(law, jax.random.fold_in(k, 0 if entry.common else j), flat[j])
            for j, law in enumerate(entry.laws)]
    return jnp.reshape(jnp.stack(vals), entry.shape)


def draw(dist: Distribution, cfg: Config, seed: int, indices) -> dict[str, np.ndarray]:
    """The perturbed values of realizations ``indices``: key -> float64 array (len, *shape).

    Pure function of (dist, the config's values of the perturbed keys, seed, i).
    """
    require_x64()
    if not dist.entries:
        return {}
    nominal = {e.key: jnp.asarray(getattr(cfg, e.section)[e.key], jnp.float64) for e in dist.entries}
    fn = _draw_fn(dist)
    return _by_realization(seed, indices, lambda pkeys, _: fn(pkeys, nominal))


_DRAW_CACHE: dict = {}


def _draw_fn(dist: Distribution):
    if dist not in _DRAW_CACHE:
        def one(pkey, nominal):
            return {e.key: _draw_entry(e, pkey, nominal[e.key]) for e in dist.entries}

        _DRAW_CACHE[dist] = jax.jit(jax.vmap(one, in_axes=(0, None)))
    return _DRAW_CACHE[dist]
