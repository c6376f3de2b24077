"""Derivative-free baselines at equal budget: random search and a cross-entropy method.

Budget unit: one simulated realization-trajectory of the training horizon (a
forward run).  A gradient run that did I iterations of batch B, where one
gradient costs ``ratio`` forward runs (measured: time of the jitted update
over time of the jitted forward pass on the same batch), spent
``I * B * ratio`` units on training, plus its validations.  A baseline gets
the same training units and the same number of validations:

* random search: candidate 0 is the starting gains, the others are
  log-uniform in the same box (candidate c the same whatever the budget); each is
  scored on the same training batch of B realizations (common random numbers), the best ``n_validate`` by training
  score are validated, and the best on validation wins.
* CEM (written in JAX): a diagonal Gaussian in log-gain space, clipped to the
  box; each generation draws P candidates, scores them on that generation's
  training batch (the gradient run's batch of the same index), refits mean
  and std to the E best; the generation means are validated at evenly spaced
  generations and the best on validation wins.

Candidates share compiled calls: a generation's (or the whole random
search's) candidate x realization pairs run ``chunk`` at a time
(``Problem.forward_many``), and so do the validations, which choose the
result but never steer the search (CEM's are run after its last
generation).  Every device gets whole blocks of realizations instead of B /
devices, and the scores are those of one call per candidate to rounding
(``Problem.forward_many``).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .objective import aggregate_weights
from .problem import Problem

__all__ = ["BaselineResult", "random_search", "random_candidates", "cem", "batch_objective", "objective_of"]


@dataclasses.dataclass
class BaselineResult:
    """method; best_theta; best_val (validation score); history: rows of dicts;
    n_forward: training realization-trajectories used; n_validations; seconds."""

    method: str
    best_theta: dict
    best_val: float
    history: list
    n_forward: int
    n_validations: int
    seconds: float


def objective_of(spec, losses) -> float:
    """The aggregated objective (mean or CVaR, as the training) of one batch's finite losses (B,);
    +inf where none is finite, so that such a candidate never ranks first (the training's weights
    are 0 there, a 0 that would rank it best)."""
    losses = jnp.asarray(losses)
    ok = jnp.isfinite(losses)
    if not bool(jnp.any(ok)):
        return float("inf")
    w = aggregate_weights(spec, losses, ok)
    return float(jnp.sum(jnp.where(ok, w * losses, 0.0)))


def batch_objective(problem: Problem, theta, params_b, keys, refs) -> float:
    """``objective_of`` ``theta``'s losses on one batch."""
    losses, _ = problem.forward_fn()(theta, params_b, keys, refs)
    return objective_of(problem.spec, losses)


def random_candidates(space, dtype, seed: int, n: int):
    """(n, size) flat thetas log-uniform in ``space``'s box, one uniform draw from PRNGKey(seed).
    With JAX's partitionable threefry (its default, ``jax_threefry_partitionable``) row c does
    not depend on n, so a larger budget extends a smaller one's list: the budget follows the
    measured cost ratio, and a run given fewer candidates (a lower ratio) searched the first
    of the same ones (tests/test_baselines.py)."""
    lo, hi = space.flat_log_bounds(dtype)
    u = jax.random.uniform(jax.random.PRNGKey(seed), (int(n), space.size), dtype=lo.dtype)
    return lo + (hi - lo) * u


def random_search(problem: Problem, theta0, n_candidates: int, n_validate: int, train_batch, refs,
                  validate_many: Callable, seed: int, log: Callable | None = None,
                  chunk: int = 256) -> BaselineResult:
    """Random search (see the module docstring); ``train_batch = (params_b, keys)`` is scored with
    ``refs``; ``validate_many(thetas) -> scores`` is the gradient run's validation score of each
    gain set (``TrainSetup.validate_many``: the same realizations, horizon and metric);
    ``chunk``: (candidate, realization) pairs per compiled call."""
    t0 = time.perf_counter()
    space = problem.space
    n_candidates = max(1, int(n_candidates))
    flat = random_candidates(space, problem.dtype, seed, n_candidates).at[0].set(space.ravel(theta0))
    params_b, keys = train_batch
    thetas = [space.unravel(flat[c]) for c in range(n_candidates)]
    losses, _ = problem.forward_many(thetas, params_b, keys, refs, chunk)
    scores = [objective_of(problem.spec, losses[c]) for c in range(n_candidates)]
    hist = [{"candidate": c, "train_objective": s} for c, s in enumerate(scores)]
    order = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")
    n_val = max(1, min(int(n_validate), n_candidates))
    vals = validate_many([thetas[c] for c in order[:n_val]])
    best_val, best_c = np.inf, 0
    for c, v in zip(order[:n_val], vals):
        hist[c]["val_score"] = v
        if v < best_val:
            best_val, best_c = v, int(c)
    if log:
        log(f"random search: {n_candidates} candidates x {len(keys)} realizations, {n_val} validated; "
            f"best candidate {best_c} (validation {best_val:.4g})")
    return BaselineResult("random", thetas[best_c], float(best_val), hist,
                          n_forward=n_candidates * int(len(keys)), n_validations=n_val,
                          seconds=time.perf_counter() - t0)


def cem(problem: Problem, theta0, n_generations: int, population: int, elite: int, init_std: float,
        n_validate: int, draw_batch: Callable, refs, validate_many: Callable, seed: int,
        log: Callable | None = None, chunk: int = 256) -> BaselineResult:
    """Cross-entropy method (see the module docstring); ``draw_batch(g)`` gives generation g's batch,
    scored with ``refs``; ``validate_many`` and ``chunk`` as in ``random_search``."""
    t0 = time.perf_counter()
    space = problem.space
    lo, hi = space.flat_log_bounds(problem.dtype)
    mean = space.ravel(theta0)
    std = jnp.minimum(jnp.full_like(mean, init_std), 0.5 * (hi - lo))
    key = jax.random.PRNGKey(seed)
    n_generations = max(1, int(n_generations))
    n_val = max(1, min(int(n_validate), n_generations + 1))
    val_at = set(np.unique(np.round(np.linspace(0, n_generations, n_val)).astype(int)).tolist())
    hist, means, n_fwd = [{"generation": 0}], {0: mean}, 0
    for g in range(1, n_generations + 1):
        key, sub = jax.random.split(key)
        z = jax.random.normal(sub, (population, space.size), dtype=mean.dtype)
        cand = jnp.clip(mean + std * z, lo, hi)
        params_b, keys = draw_batch(g - 1)
        losses, _ = problem.forward_many([space.unravel(cand[p]) for p in range(population)], params_b, keys,
                                         refs, chunk)
        scores = np.array([objective_of(problem.spec, losses[p]) for p in range(population)])
        n_fwd += population * int(len(keys))
        order = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")[:elite]
        el = cand[jnp.asarray(order)]
        mean = jnp.mean(el, axis=0)
        # A floor keeps the search alive once the elites agree (1 % in log-gain units).
        std = jnp.maximum(jnp.std(el, axis=0), 0.01)
        means[g] = mean
        hist.append({"generation": g, "best_train_objective": float(scores[order[0]])})
    # The validations only choose among the generation means: run together, after the search.
    at = sorted(val_at)
    thetas = [space.unravel(jnp.clip(means[g], lo, hi)) for g in at]
    vals = validate_many(thetas)
    by_generation = dict(zip(at, vals))
    for h in hist:
        h["val_score"] = by_generation.get(h["generation"], float("nan"))
    best_val, best_theta = np.inf, theta0
    for th, v in zip(thetas, vals):
        if v < best_val:
            best_val, best_theta = v, th
    if log:
        log(f"CEM: {n_generations} generations x {population} candidates, {len(at)} validations; "
            f"best validation {best_val:.4g}")
    return BaselineResult("cem", best_theta, float(best_val), hist, n_forward=n_fwd, n_validations=len(at),
                          seconds=time.perf_counter() - t0)
