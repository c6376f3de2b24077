"""Derivative-free baselines at equal budget: random search and a cross-entropy method.

Budget unit: one simulated realization-trajectory of the training horizon (a
forward run).  A gradient run that did I iterations of batch B, where one
gradient costs ``ratio`` forward runs (measured: time of the jitted update
over time of the jitted forward pass on the same batch), spent
``I * B * ratio`` units on training, plus its validations.  A baseline gets
the same training units and the same number of validations:

* random search: candidate 0 is the starting gains, the others are
  log-uniform in the same box; each is scored on the same training batch of B
  realizations (common random numbers), the best ``n_validate`` by training
  score are validated, and the best on validation wins.
* CEM (written in JAX): a diagonal Gaussian in log-gain space, clipped to the
  box; each generation draws P candidates, scores them on that generation's
  training batch (the gradient run's batch of the same index), refits mean
  and std to the E best; the generation means are validated at evenly spaced
  generations and the best on validation wins.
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

__all__ = ["BaselineResult", "random_search", "cem", "batch_objective"]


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


def batch_objective(problem: Problem, theta, params_b, keys, refs) -> float:
    """The aggregated objective (mean or CVaR, as the training) of ``theta`` on one batch."""
    losses, _ = problem.forward_fn()(theta, params_b, keys, refs)
    ok = jnp.isfinite(losses)
    w = aggregate_weights(problem.spec, losses, ok)
    return float(jnp.sum(jnp.where(ok, w * losses, 0.0)))


def random_search(problem: Problem, theta0, n_candidates: int, n_validate: int, train_batch, refs,
                  validate: Callable, seed: int, log: Callable | None = None) -> BaselineResult:
    """Random search (see the module docstring); ``train_batch = (params_b, keys)`` is scored with
    ``refs``; ``validate(theta) -> float`` is the gradient run's validation score
    (``TrainSetup.validate``: the same realizations, horizon and metric)."""
    t0 = time.perf_counter()
    space = problem.space
    lo, hi = space.flat_log_bounds(problem.dtype)
    n_candidates = max(1, int(n_candidates))
    u = jax.random.uniform(jax.random.PRNGKey(seed), (n_candidates, space.size), dtype=lo.dtype)
    flat = lo + (hi - lo) * u
    flat = flat.at[0].set(space.ravel(theta0))
    params_b, keys = train_batch
    scores, hist = [], []
    for c in range(n_candidates):
        th = space.unravel(flat[c])
        s = batch_objective(problem, th, params_b, keys, refs)
        scores.append(s)
        hist.append({"candidate": c, "train_objective": s})
    order = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")
    n_val = max(1, min(int(n_validate), n_candidates))
    best_val, best_c = np.inf, 0
    for c in order[:n_val]:
        v = validate(space.unravel(flat[c]))
        hist[c]["val_score"] = v
        if v < best_val:
            best_val, best_c = v, int(c)
    if log:
        log(f"random search: {n_candidates} candidates x {len(keys)} realizations, {n_val} validated; "
            f"best candidate {best_c} (validation {best_val:.4g})")
    return BaselineResult("random", space.unravel(flat[best_c]), float(best_val), hist,
                          n_forward=n_candidates * int(len(keys)), n_validations=n_val,
                          seconds=time.perf_counter() - t0)


def cem(problem: Problem, theta0, n_generations: int, population: int, elite: int, init_std: float,
        n_validate: int, draw_batch: Callable, refs, validate: Callable, seed: int,
        log: Callable | None = None) -> BaselineResult:
    """Cross-entropy method (see the module docstring); ``draw_batch(g)`` gives generation g's batch,
    scored with ``refs``; ``validate(theta) -> float`` as in ``random_search``."""
    t0 = time.perf_counter()
    space = problem.space
    lo, hi = space.flat_log_bounds(problem.dtype)
    mean = space.ravel(theta0)
    std = jnp.minimum(jnp.full_like(mean, init_std), 0.5 * (hi - lo))
    key = jax.random.PRNGKey(seed)
    n_generations = max(1, int(n_generations))
    n_val = max(1, min(int(n_validate), n_generations + 1))
    val_at = set(np.unique(np.round(np.linspace(0, n_generations, n_val)).astype(int)).tolist())
    hist, best_val, best_theta, n_fwd, n_vals = [], np.inf, theta0, 0, 0

    def maybe_validate(g, mean):
        nonlocal best_val, best_theta, n_vals
        if g in val_at:
            th = space.unravel(jnp.clip(mean, lo, hi))
            v = validate(th)
            n_vals += 1
            if v < best_val:
                best_val, best_theta = v, th
            return v
        return float("nan")

    v0 = maybe_validate(0, mean)
    hist.append({"generation": 0, "val_score": v0})
    for g in range(1, n_generations + 1):
        key, sub = jax.random.split(key)
        z = jax.random.normal(sub, (population, space.size), dtype=mean.dtype)
        cand = jnp.clip(mean + std * z, lo, hi)
        params_b, keys = draw_batch(g - 1)
        scores = np.array([batch_objective(problem, space.unravel(cand[p]), params_b, keys, refs)
                           for p in range(population)])
        n_fwd += population * int(len(keys))
        order = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")[:elite]
        el = cand[jnp.asarray(order)]
        mean = jnp.mean(el, axis=0)
        # A floor keeps the search alive once the elites agree (1 % in log-gain units).
        std = jnp.maximum(jnp.std(el, axis=0), 0.01)
        v = maybe_validate(g, mean)
        hist.append({"generation": g, "best_train_objective": float(scores[order[0]]), "val_score": v})
    if log:
        log(f"CEM: {n_generations} generations x {population} candidates, {n_vals} validations; "
            f"best validation {best_val:.4g}")
    return BaselineResult("cem", best_theta, float(best_val), hist, n_forward=n_fwd, n_validations=n_vals,
                          seconds=time.perf_counter() - t0)
