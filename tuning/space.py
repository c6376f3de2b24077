"""The tuned parameters: a box in log space around a controller's gains.

``theta`` is a dict ``{gain name: array}`` of natural logarithms of the
physical gains relative to the starting ones, log(g / g0), the same shapes as
``Params.gains`` fields ((n,) per joint, () scalar).  The map theta -> gains is
``g0 * exp(clip(theta, log(lo / g0), log(hi / g0)))``: positive by construction
and never outside the box, whatever an optimizer does to theta.  Relative to
g0 rather than log(g) itself so that the start, theta = 0, is the starting
gains bit for bit (exp(0) = 1): exp(log(0.1)) is 0.10000000000000002, and in
float32 exp(log(500)) is 500.00006, so a "Table 2" row evaluated through
log(g) would not be Table 2's gains.  Gradients and adam's steps are those of
log(g) (the two differ by a constant).  ``project`` puts theta itself back
into the box after every update (projected gradient descent); the clip inside
``gains`` is a straight-through one (gradient 1), so the gradient on a bound
is the unconstrained one and the projection decides.

Default box, per key, relative to the starting gain g0:
  rate gains (``hydrojax.config.RATE_GAINS``: k1, k2, k3, ke, wo1, wo2, wc1,
  wc2): [g0 / rate_factor, g0 * rate_factor], and the upper end never above
  ``DT_MARGIN * RK4_REAL_LIMIT / dt`` -- the fixed-step integrator's stability
  limit with the config's margin, so the tuner cannot win by breaking RK4;
  adaptation rates G_*: [g0 / adapt_factor, g0 * adapt_factor];
  leakages g_*: [g0 / leak_factor, g0 * leak_factor];
  any other positive gain: [g0 / other_factor, g0 * other_factor].
"""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.config import DT_MARGIN, RATE_GAINS, RK4_REAL_LIMIT, Config, ConfigError, is_number, scalar_leaves
from hydrojax.params import SCHEMA, Params

__all__ = ["DEFAULT_KEYS", "GainSpace", "THETA_MEANING", "make_space", "rate_limit"]

DEFAULT_KEYS = ("k1", "k2", "k3", "ke", "wo1", "wo2", "wc1", "wc2",
                "G_W2", "G_V2", "G_W3", "G_V3", "G_dc", "g_W2", "g_V2", "g_W3", "g_V3", "g_dc")
# Gains that are limits or structure rather than loop gains: never tuned.
_NOT_TUNABLE = {"u_lo": "a valve input limit (hardware), not a gain",
                "u_hi": "a valve input limit (hardware), not a gain"}
# What theta is, as checkpoints record it (tuning.run's fingerprint).
THETA_MEANING = "log(gain / starting gain)"
DEFAULT_FACTORS = {"rate_factor": 10.0, "adapt_factor": 100.0, "leak_factor": 100.0, "other_factor": 10.0}


def rate_limit(dt: float) -> float:
    """Largest rate gain [1/s] that the fixed RK4 step integrates with the config's margin:
    the largest float64 g with g * dt <= DT_MARGIN * RK4_REAL_LIMIT, the very test the config
    applies (margin / dt can round one ulp above it: a gain tuned onto that cap was refused)."""
    margin = DT_MARGIN * RK4_REAL_LIMIT
    g = margin / dt
    while g * dt > margin:
        g = float(np.nextafter(g, 0.0))
    return g


def _inside(bound, dtype, up: bool):
    """``bound`` (float64) in ``dtype``, rounded into the box (up for a lower bound, down for
    an upper one): a float32 run's clipped gain, written out, stays inside the float64 box."""
    b = np.asarray(bound, np.float64)
    c = b.astype(dtype)
    wrong = c.astype(np.float64) < b if up else c.astype(np.float64) > b
    return np.where(wrong, np.nextafter(c, np.asarray(np.inf if up else 0.0, dtype)), c)


def _clip_straight_through(x, lo, hi):
    """clip(x, lo, hi) in value, the identity in gradient (projected-gradient semantics).

    ``sg(clip(x)) + (x - sg(x))`` rather than min/max or where: the value is
    exactly the clipped one (x - sg(x) is exactly 0 for finite x), and the
    gradient is 1 on a bound and beyond it (min/max give 1/2 on a tie), so an
    optimizer sitting on a bound sees the full gradient and the projection
    after its step decides.
    """
    sg = jax.lax.stop_gradient
    return sg(jnp.clip(x, lo, hi)) + (x - sg(x))


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """A log-space box over some of a controller's gains.

    keys: tuned gain names (order fixed); lo, hi: name -> numpy array of
    physical bounds (same shape as the gain); init: name -> starting gain.
    Hashable by identity only; use it as a closure constant, not a jit argument.
    """

    keys: tuple
    lo: Mapping[str, np.ndarray]
    hi: Mapping[str, np.ndarray]
    init: Mapping[str, np.ndarray]

    # -- theta <-> gains ---------------------------------------------------
    def init_theta(self, dtype=jnp.float64) -> dict:
        """The starting gains: theta = 0, clipped into the box."""
        return self.project({k: jnp.zeros(np.shape(self.init[k]), dtype) for k in self.keys})

    def _log_box(self, k, dtype):
        """log(lo / g0), log(hi / g0) of key k in ``dtype`` (the ratios taken in float64)."""
        g0 = np.asarray(self.init[k], np.float64)
        return (jnp.log(jnp.asarray(np.asarray(self.lo[k], np.float64) / g0, dtype)),
                jnp.log(jnp.asarray(np.asarray(self.hi[k], np.float64) / g0, dtype)))

    def log_bounds(self, dtype=jnp.float64):
        """The box in theta: ({name: log(lo / g0)}, {name: log(hi / g0)})."""
        boxes = {k: self._log_box(k, dtype) for k in self.keys}
        return {k: b[0] for k, b in boxes.items()}, {k: b[1] for k, b in boxes.items()}

    def project(self, theta: Mapping) -> dict:
        """theta clipped into the box (use after every optimizer update)."""
        out = {}
        for k in self.keys:
            t = jnp.asarray(theta[k])
            out[k] = jnp.clip(t, *self._log_box(k, t.dtype))
        return out

    def gains(self, theta: Mapping) -> dict:
        """Physical gains g0 * exp(clip(theta)): name -> array, always inside [lo, hi]."""
        out = {}
        for k in self.keys:
            t = jnp.asarray(theta[k])
            g0 = jnp.asarray(self.init[k], t.dtype)
            g = g0 * jnp.exp(_clip_straight_through(t, *self._log_box(k, t.dtype)))
            # g0 * exp(log(hi / g0)) can round one ulp above hi: clip the value too.
            dt_ = np.dtype(t.dtype)
            out[k] = _clip_straight_through(g, jnp.asarray(_inside(self.lo[k], dt_, up=True)),
                                            jnp.asarray(_inside(self.hi[k], dt_, up=False)))
        return out

    def apply(self, params: Params, theta: Mapping) -> Params:
        """Params with the tuned gains replaced (broadcast over any leading batch axis of params)."""
        g = self.gains(theta)
        new = {}
        for k, v in g.items():
            old = getattr(params.gains, k)
            new[k] = jnp.broadcast_to(v.astype(old.dtype), old.shape)
        return dataclasses.replace(params, gains=dataclasses.replace(params.gains, **new))

    # -- flat views (random search, CEM) -----------------------------------
    @property
    def size(self) -> int:
        return int(sum(np.size(self.init[k]) for k in self.keys))

    def ravel(self, theta: Mapping):
        """theta as one flat vector (keys in order)."""
        return jnp.concatenate([jnp.ravel(jnp.asarray(theta[k])) for k in self.keys])

    def unravel(self, flat) -> dict:
        out, i = {}, 0
        for k in self.keys:
            shape = np.shape(self.init[k])
            m = int(np.prod(shape, dtype=int))
            out[k] = jnp.reshape(flat[..., i:i + m], flat.shape[:-1] + shape)
            i += m
        return out

    def flat_log_bounds(self, dtype=jnp.float64):
        lo, hi = self.log_bounds(dtype)
        return self.ravel(lo), self.ravel(hi)

    def names(self) -> list[str]:
        """Flat labels, e.g. ['k1[0]', 'k1[1]', 'G_W2', ...]."""
        out = []
        for k in self.keys:
            shape = np.shape(self.init[k])
            out += [k] if shape == () else [f"{k}[{j}]" for j in range(int(np.prod(shape)))]
        return out

    def to_numpy(self, theta: Mapping) -> dict:
        return {k: np.asarray(v) for k, v in self.gains(theta).items()}

    def describe(self) -> list[tuple]:
        """(name, lo, init, hi) rows for a report."""
        return [(k, np.asarray(self.lo[k]).tolist(), np.asarray(self.init[k]).tolist(),
                 np.asarray(self.hi[k]).tolist()) for k in self.keys]


def _factor_for(key: str, factors: Mapping[str, float]) -> float:
    if key in RATE_GAINS:
        return factors["rate_factor"]
    if key.startswith("G_"):
        return factors["adapt_factor"]
    if key.startswith("g_"):
        return factors["leak_factor"]
    return factors["other_factor"]


def make_space(cfg: Config, controller: str = "C1", keys: Sequence[str] | None = None,
               bounds: Mapping[str, object] | None = None, factors: Mapping[str, float] | None = None) -> GainSpace:
    """The tuning box for ``controller``'s gains in ``cfg``.

    keys: gain names to tune (default ``DEFAULT_KEYS``); bounds: optional
    ``{name: [lo, hi]}`` (each a number or a per-joint list) replacing the
    default box of that key; factors: overrides of ``DEFAULT_FACTORS``.
    Every problem raises ``ConfigError`` naming the key, before anything is compiled.
    """
    keys = tuple(DEFAULT_KEYS if keys is None else keys)
    factors = {**DEFAULT_FACTORS, **(factors or {})}
    for name, f in factors.items():
        if name not in DEFAULT_FACTORS:
            raise ConfigError(f"[bounds] {name}: unknown factor; allowed: {', '.join(DEFAULT_FACTORS)}")
        if not (is_number(f) and f >= 1.0 and math.isfinite(f)):
            raise ConfigError(f"[bounds] {name} = {f!r}: must be a finite number >= 1")
    bounds = dict(bounds or {})
    g0 = cfg.gains_for(controller)
    dt = float(cfg.sim["dt"])
    if not keys:
        raise ConfigError("[tuning] keys is empty: name at least one gain to tune")
    if len(set(keys)) != len(keys):
        raise ConfigError(f"[tuning] keys = {list(keys)}: a key is listed twice")
    for k in keys:
        if k not in SCHEMA["gains"]:
            raise ConfigError(f"[tuning] keys: {k!r} is not a gain; allowed: "
                              f"{', '.join(x for x in SCHEMA['gains'] if x not in _NOT_TUNABLE)}")
        if k in _NOT_TUNABLE:
            raise ConfigError(f"[tuning] keys: {k!r} is {_NOT_TUNABLE[k]}; it cannot be tuned")
        if np.any(np.asarray(g0[k]) <= 0):
            raise ConfigError(f"[tuning] keys: {k} = {np.asarray(g0[k]).tolist()} is not > 0; "
                              "a log-parameterized gain must start positive")
    for k in bounds:
        if k not in keys:
            raise ConfigError(f"[bounds] {k}: not a tuned key; tuned keys: {', '.join(keys)}")
    lo, hi, init = {}, {}, {}
    for k in keys:
        start = np.asarray(g0[k], float)
        if k in bounds:
            b = bounds[k]
            if not (isinstance(b, (list, tuple)) and len(b) == 2):
                raise ConfigError(f"[bounds] {k} = {b!r}: expected [lo, hi] (each a number or a per-joint list)")
            try:
                if not all(is_number(x) for x in scalar_leaves(b)):  # np.asarray would read "5" and true as 5.0, 1.0
                    raise TypeError
                l = np.broadcast_to(np.asarray(b[0], float), start.shape).copy()
                h = np.broadcast_to(np.asarray(b[1], float), start.shape).copy()
            except (ValueError, TypeError):
                raise ConfigError(f"[bounds] {k} = {b!r}: each bound must be a number or "
                                  f"{start.size} per-joint numbers") from None
        else:
            f = _factor_for(k, factors)
            l, h = start / f, start * f
        capped = False  # hi cut at the RK4 limit
        if k in RATE_GAINS:
            lim = rate_limit(dt)
            if np.any(l > lim):
                raise ConfigError(f"[bounds] {k} lower bound {l.tolist()} exceeds the RK4 limit {lim:.6g} 1/s "
                                  f"at dt = {dt} ({DT_MARGIN} x {RK4_REAL_LIMIT} / dt)")
            capped = np.any(h > lim)
            h = np.minimum(h, lim)
        # the bounds as written where they were (a number stands for every joint), else as resolved
        said = f"[bounds] {k} = {list(bounds[k])!r}" if k in bounds else f"{k}'s bounds (from its [bounds] factor)"
        per_joint = f"lo = {l.tolist()}, hi = {h.tolist()}"
        if not (np.all(np.isfinite(l)) and np.all(np.isfinite(h)) and np.all(l > 0)):
            raise ConfigError(f"{said}: bounds must be finite and > 0 ({per_joint})")
        if np.any(l >= h):
            raise ConfigError(f"{said}: need lo < hi ({per_joint}"
                              + (f"; hi capped at the RK4 limit {lim:.6g} 1/s" if capped else "")
                              + ")")
        if np.any(start < l) or np.any(start > h):
            raise ConfigError(f"{said} does not contain the starting gain {start.tolist()} ({per_joint})")
        lo[k], hi[k], init[k] = l, h, start
    return GainSpace(keys=keys, lo=lo, hi=hi, init=init)


def tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)
