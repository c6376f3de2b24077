"""Where tuning gets its realizations: the ONE seam to the Monte Carlo distribution.

Everything in ``tuning`` draws realizations through ``draw``::

    params_b, keys = draw(dist, base_cfg, seed, indices, controller)

params_b: a ``Params`` batch (leading axis len(indices)) whose plant and
scenario are perturbed and whose nominal model and gains are the config's;
keys: (len(indices), 2) uint32 noise keys.  Realization i depends only on
(dist, base_cfg, seed, i) -- never on the other indices or the batch size --
so the training batch of iteration j is a pure function of (seed, j) and
resumed runs redraw exactly the same realizations.

``draw`` uses ``hydrojax.distributions`` (``load_distribution``, ``draw``,
``noise_keys``) when it can resolve the distribution; otherwise the local
fallback below, which implements the ``robustness`` distribution of issue 3:
  beta x U(0.7, 1.3); JL ~ U(5, 25) kg; Ctl x U(0.5, 2); kq x U(0.9, 1.1);
  Bv, Fc x U(0.5, 2); fd_amp x U(0.5, 1.5), fd_freq ~ U(0.5, 2) rad/s,
  fd_phase ~ U(0, 2 pi); Qd_amp x U(0.5, 1.5); q0 + U(-0.05, 0.05) rad;
  noise on (a per-realization key).  Per-joint keys draw per joint.
and ``nominal`` (only the noise key varies).  Once hydrojax ships its
``robustness`` distribution the fallback is no longer used for it; to drop
the fallback entirely, delete it from ``resolve`` (nothing else in
``tuning`` reads a distribution).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.config import Config, ConfigError

__all__ = ["draw", "within_capacity", "capacity_strata", "resolve", "noise_enabled",
           "FALLBACK_DISTRIBUTIONS", "LOCAL_ROBUSTNESS", "backend"]

# (section, key, law, a, b): "scale" multiplies by U(a, b); "uniform" replaces by U(a, b);
# "offset" adds U(a, b).
LOCAL_ROBUSTNESS = (
    ("plant", "beta", "scale", 0.7, 1.3),
    ("plant", "JL", "uniform", 5.0, 25.0),
    ("plant", "Ctl", "scale", 0.5, 2.0),
    ("plant", "kq", "scale", 0.9, 1.1),
    ("plant", "Bv", "scale", 0.5, 2.0),
    ("plant", "Fc", "scale", 0.5, 2.0),
    ("scenario", "fd_amp", "scale", 0.5, 1.5),
    ("scenario", "fd_freq", "uniform", 0.5, 2.0),
    ("scenario", "fd_phase", "uniform", 0.0, 2.0 * math.pi),
    ("scenario", "Qd_amp", "scale", 0.5, 1.5),
    ("scenario", "q0", "offset", -0.05, 0.05),
)
FALLBACK_DISTRIBUTIONS = {"robustness": LOCAL_ROBUSTNESS, "nominal": ()}
_NOISE_STREAM = 1_000_000  # fold_in index of the noise key, apart from every perturbation's


def _external():
    """hydrojax.distributions if it offers the API used here (load_distribution, draw, noise_keys,
    packaged_distributions)."""
    try:
        from hydrojax import distributions as d  # written in parallel (issue 3)
    except ImportError:
        return None
    if all(callable(getattr(d, n, None)) for n in ("load_distribution", "draw", "noise_keys",
                                                  "packaged_distributions")):
        return d
    return None


def resolve(dist, cfg: Config):
    """(backend name, resolved distribution) for ``dist`` (a name, TOML path, table or object).

    Uses hydrojax.distributions when it can resolve ``dist``; a name it does not
    (yet) ship that the fallback knows ('robustness', 'nominal') uses the fallback.
    """
    d = _external()
    if d is not None and not (isinstance(dist, tuple)):
        try:
            return "hydrojax.distributions", d.load_distribution(dist, config=cfg)
        except (ConfigError, OSError):
            # the fallback stands in for a name hydrojax.distributions does not ship; one it
            # ships but refuses (its laws against this config) is the user's error to see
            ships = isinstance(dist, str) and dist in d.packaged_distributions()
            if not (isinstance(dist, str) and dist in FALLBACK_DISTRIBUTIONS) or ships:
                raise
    if isinstance(dist, str):
        if dist not in FALLBACK_DISTRIBUTIONS:
            raise ConfigError(f"[tuning] distribution = {dist!r}; allowed here: {', '.join(FALLBACK_DISTRIBUTIONS)} "
                              "(hydrojax.distributions is not available)")
        return "tuning fallback", FALLBACK_DISTRIBUTIONS[dist]
    if isinstance(dist, tuple):
        return "tuning fallback", dist
    raise ConfigError(f"[tuning] distribution = {dist!r}: hydrojax.distributions is not available to read it")


def noise_enabled(dist, cfg: Config) -> bool:
    """Whether the distribution's realizations have sensor noise (default: the config's [sim] noise)."""
    kind, d = resolve(dist, cfg)
    if kind == "hydrojax.distributions":
        return bool(d.noise_enabled(cfg))
    return bool(cfg.sim["noise"])


def backend(dist="robustness", cfg: Config | None = None) -> str:
    """Which implementation ``draw`` uses for ``dist``."""
    from hydrojax.config import default_config
    return resolve(dist, cfg or default_config())[0]


def _perturb_one(params, key, spec):
    plant = {}
    scen = {}
    for j, (section, name, law, a, b) in enumerate(spec):
        src = params.plant if section == "plant" else params.scenario
        base = getattr(src, name)
        u = jax.random.uniform(jax.random.fold_in(key, j), base.shape, dtype=base.dtype)
        r = jnp.asarray(a, base.dtype) + jnp.asarray(b - a, base.dtype) * u
        val = base * r if law == "scale" else r if law == "uniform" else base + r
        (plant if section == "plant" else scen)[name] = val
    return dataclasses.replace(params, plant=dataclasses.replace(params.plant, **plant),
                               scenario=dataclasses.replace(params.scenario, **scen))


@jax.jit
def _keys_for(seed, indices):
    root = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(indices)


def draw(dist, base_cfg: Config, seed: int, indices: Sequence[int], controller: str = "C1"):
    """Realizations ``indices`` of ``dist`` around ``base_cfg`` for ``controller``.

    dist: a distribution name ('robustness', 'nominal'), a TOML path or table
    (read by hydrojax.distributions), or a resolved distribution.  Returns
    ``(params_b, keys)``; see the module docstring.
    """
    idx = np.asarray(list(indices) if not isinstance(indices, np.ndarray) else indices, dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0 or np.any(idx < 0) or np.any(idx >= 2 ** 31):
        raise ValueError(f"indices must be a non-empty 1-d list of realization numbers in [0, 2^31), got {indices!r}")
    kind, d = resolve(dist, base_cfg)
    base = base_cfg.params(controller)
    if kind == "hydrojax.distributions":
        ext = _external()
        vals = ext.draw(d, base_cfg, int(seed), idx)
        keys = jnp.asarray(ext.noise_keys(d, int(seed), idx))
        params_b = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (idx.size,) + x.shape), base)
        plant, scen = {}, {}
        for e in d.entries:
            dtype = getattr(getattr(base, e.section), e.key).dtype
            (plant if e.section == "plant" else scen)[e.key] = jnp.asarray(vals[e.key], dtype)
        params_b = dataclasses.replace(params_b, plant=dataclasses.replace(params_b.plant, **plant),
                                       scenario=dataclasses.replace(params_b.scenario, **scen))
        return params_b, keys
    roots = _keys_for(jnp.asarray(int(seed) % (2 ** 31), jnp.int32), jnp.asarray(idx, jnp.int32))
    params_b = _perturb_batch(base, roots, d)
    noise_keys = jax.vmap(lambda k: jax.random.fold_in(k, _NOISE_STREAM))(roots)
    return params_b, noise_keys


def _screen(dist, base_cfg: Config, seed: int, start: int, chunk: int, t_from: float, t_to: float,
            controller: str):
    """Realization numbers start .. start + chunk - 1 of ``(dist, seed)`` and each one's largest
    share of any joint's force capacity over [t_from, t_to] [s] (``hydrojax.capacity``),
    each judged on its own draw."""
    from hydrojax import capacity
    idx = np.arange(start, start + chunk)
    params_b, _ = draw(dist, base_cfg, seed, idx, controller)
    r = np.asarray(capacity.window_ratios(params_b.plant, params_b.scenario, base_cfg.sim["arm"], t_from, t_to))
    return idx, r.max(axis=1)


def within_capacity(dist, base_cfg: Config, seed: int, count: int, max_ratio: float, t_from: float, t_to: float,
                    controller: str = "C1", chunk: int = 256) -> np.ndarray:
    """The first ``count`` realization numbers (ascending) of ``(dist, seed)`` whose reference
    asks no joint for more than ``max_ratio`` of its force capacity over [t_from, t_to] [s]
    (``hydrojax.capacity``: above 1 no gains can track it there).

    Candidates 0, 1, 2, ... are screened in chunks; each is judged on its own draw,
    so the list is a pure function of (dist, base_cfg, seed, max_ratio, window) and
    a longer list extends a shorter one.  Raises if fewer than 1 in 20 pass.
    """
    out: list[int] = []
    start = 0
    while len(out) < count:
        if start >= 20 * count + chunk:
            raise ConfigError(f"[tuning] max_capacity_ratio = {max_ratio}: only {len(out)} of the first {start} "
                              f"realizations stay within it over [{t_from}, {t_to}] s; {count} are needed")
        idx, r = _screen(dist, base_cfg, seed, start, chunk, t_from, t_to, controller)
        out.extend(int(i) for i in idx[r <= max_ratio])
        start += chunk
    return np.asarray(out[:count], dtype=np.int64)


def capacity_strata(dist, base_cfg: Config, seed: int, n_within: int, n_beyond: int, t_from: float, t_to: float,
                    controller: str = "C1", chunk: int = 256, min_screened: int = 1024):
    """A sample of ``(dist, seed)`` stratified on force capacity, to estimate a mean over the
    whole distribution when a rare stratum carries most of it (a plain sample of a few
    realizations often holds none of it).

    The strata: realizations whose reference stays within every joint's force capacity over
    [t_from, t_to] [s] (largest ratio <= 1, ``hydrojax.capacity``) and those it takes beyond.
    Candidates 0, 1, 2, ... are screened in chunks until both strata have their count and at
    least ``min_screened`` are screened; a stratum's share of the distribution is its share of
    the screened candidates.

    Returns (indices, weights, share_beyond): the first ``n_within`` realization numbers
    within, then the first ``n_beyond`` beyond (each ascending); per-realization weights,
    the stratum's share over its count (they sum to 1: a weighted mean over the sample
    estimates the distribution's mean); and the beyond stratum's share.  A pure function
    of its arguments.  Raises ConfigError if a stratum is too rare to fill from
    100 x (n_within + n_beyond) candidates.
    """
    if n_within < 1 or n_beyond < 1:
        raise ValueError(f"n_within = {n_within}, n_beyond = {n_beyond}: each stratum needs a realization")
    within: list[int] = []
    beyond: list[int] = []
    start = 0
    while len(within) < n_within or len(beyond) < n_beyond or start < min_screened:
        if start >= max(min_screened, 100 * (n_within + n_beyond) + chunk):
            raise ConfigError(f"[validation] beyond_capacity = {n_beyond}: of the first {start} realizations "
                              f"{len(within)} stay within force capacity over [{t_from}, {t_to}] s and "
                              f"{len(beyond)} go beyond it; {n_within} and {n_beyond} are needed")
        idx, r = _screen(dist, base_cfg, seed, start, chunk, t_from, t_to, controller)
        within.extend(int(i) for i in idx[r <= 1.0])
        beyond.extend(int(i) for i in idx[r > 1.0])  # a NaN ratio is in neither stratum
        start += chunk
    share = len(beyond) / (len(within) + len(beyond))
    weights = np.concatenate([np.full(n_within, (1.0 - share) / n_within), np.full(n_beyond, share / n_beyond)])
    return np.asarray(within[:n_within] + beyond[:n_beyond], dtype=np.int64), weights, share


_PERTURB_CACHE: dict = {}


def _perturb_batch(base, roots, spec):
    """vmap of ``_perturb_one`` over the realization keys (one compile per spec)."""
    fn = _PERTURB_CACHE.get(spec)
    if fn is None:
        fn = jax.jit(jax.vmap(lambda k, p: _perturb_one(p, k, spec), in_axes=(0, None)))
        _PERTURB_CACHE[spec] = fn
    return fn(roots, base)
