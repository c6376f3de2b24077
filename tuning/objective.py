"""The tuning cost of one realization, accumulated in the scan carry, and its
aggregation over a batch (mean or CVaR).

Per realization, with N steps, the start-up window k < k0 excluded from the
tracking, effort and chatter terms (``ObjectiveSpec.n_startup``), and
e1 = q - q_d the TRUE tracking error at t_k (x.plant.q, not the measurement):

    track_j   = sum_{k0<=k<N} e1_j,k^2 / (N - k0)                   [rad^2]
    sat_j     = sum_{0<=k<N} phi(over_j,k / sat_scale) / N          [-]
                over = (tau - u_hi)_+ + (u_lo - tau)_+, phi(x) = sqrt(1 + x^2) - 1
    effort_j  = sum_{k0<=k<N} (usat_j,k / u_half_j)^2 / (N - k0)     [-]
    chatter_j = sum_{k0<k<N} ((usat_j,k - usat_j,k-1) / u_half_j)^2 / (N - k0 - 1)

    L = sum_j w_j f(track_j / ref_track_j) / sum_j w_j     (``transform`` f: identity, log1p or log)
        + lambda_sat * mean_j sat_j / ref_sat + lambda_effort * mean_j effort_j / ref_effort
        + lambda_chatter * mean_j chatter_j / ref_chatter

and L = fail_penalty for a realization that failed (the core's health check,
which also flags a link driven over centre, as ``hydrojax sweep`` counts it) or
lost the arm (|e1| > lost_threshold after the start-up window: the arm was
overpowered and left the command for good); such a realization's gradient is
not used (``excluded``).

phi is quadratic for a small excess and linear for a large one, so "how far"
and "how long" tau leaves [u_lo, u_hi] both count, and the start-up spikes
(tau reaches 1e5 V with the Table 2 gains) cannot swamp the gradient.

``transform``: "none" (f = identity: the realizations with the largest errors
dominate), "log" (f = log1p: robust to outliers, but flat once a joint is far
below Table 2, so it stops pushing there), "logratio" (f(x) = log(x + 1e-12):
scale-free, every halving of a joint's error counts the same however small it
already is; for pushing a noise floor down by an order of magnitude).  The
refs make each term 1 for the Table 2 gains when they are ``auto``
(``reference_scales``), so each joint counts and the weights read as
"how much worse than Table 2".

Aggregation over a batch: ``mean``, or ``cvar`` at level alpha (the mean of
the worst alpha fraction, the Rockafellar-Uryasev form, whose gradient is the
weighted mean of the per-realization gradients of that tail).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["TRANSFORMS", "LOGRATIO_FLOOR", "ObjectiveSpec", "Refs", "Acc", "init_acc", "make_extra_fn",
           "realization_loss", "loss_from_raw", "is_lost", "is_failed",
           "aggregate_weights", "unit_refs", "cvar_numpy"]

TRANSFORMS = ("none", "log", "logratio")
LOGRATIO_FLOOR = 1e-12  # of track / ref: 1e-6 of Table 2's RMS, far below any noise floor


@dataclasses.dataclass(frozen=True)
class ObjectiveSpec:
    """Static description of the cost (hashable; a change recompiles).

    n_steps: N; n_startup: first step k0 of the tracking window;
    joint_weights: per joint; lambda_*: term weights; sat_scale: [V] excess
    at which the saturation penalty turns from quadratic to linear;
    fail_penalty: the loss of a realization that failed or lost the arm;
    aggregate: 'mean' or 'cvar'; alpha: CVaR level (fraction of the batch in
    the tail); lost_threshold: [rad] |e1| after the start-up beyond which the
    arm counts as lost (0 = off); transform: 'none' (the default here; the
    tuning config's default is 'log'), 'log' or 'logratio' (module docstring).
    """

    n_steps: int
    n_startup: int
    joint_weights: tuple = (1.0, 1.0)
    lambda_sat: float = 1.0
    lambda_effort: float = 0.0
    lambda_chatter: float = 0.0
    sat_scale: float = 1.0
    fail_penalty: float = 10.0
    aggregate: str = "mean"
    alpha: float = 0.25
    lost_threshold: float = 1.0
    transform: str = "none"

    def __post_init__(self):
        if not 0 <= self.n_startup < self.n_steps - 1:
            raise ValueError(f"startup window of {self.n_startup} steps must leave at least 2 of "
                             f"the {self.n_steps} steps")
        if self.aggregate not in ("mean", "cvar"):
            raise ValueError(f"aggregate = {self.aggregate!r}; allowed: mean, cvar")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha = {self.alpha}: must be in (0, 1]")
        if self.transform not in TRANSFORMS:
            raise ValueError(f"transform = {self.transform!r}; allowed: {', '.join(TRANSFORMS)}")


class Refs(NamedTuple):
    """Normalizers (data, so 'auto' values need no recompile): track: (n,) [rad^2];
    sat, effort, chatter: () [-]."""

    track: object
    sat: object
    effort: object
    chatter: object


def unit_refs(n: int, dtype=jnp.float64) -> Refs:
    one = jnp.ones((), dtype)
    return Refs(track=jnp.ones((n,), dtype), sat=one, effort=one, chatter=one)


class Acc(NamedTuple):
    """The cost accumulator carried through the scan: sums of each term, (n,) each,
    the previous step's usat (chatter term) and max |e1| after the start-up."""

    track: object
    sat: object
    effort: object
    chatter: object
    prev_u: object
    emax: object


def init_acc(n: int, dtype) -> Acc:
    z = jnp.zeros((n,), dtype)
    return Acc(track=z, sat=z, effort=z, chatter=z, prev_u=z, emax=z)


def _phi(x):
    return jnp.sqrt(1.0 + x * x) - 1.0


def make_extra_fn(spec: ObjectiveSpec):
    """``extra_fn(params, k, t, x, aux, acc) -> acc`` for ``closed_loop.run``."""
    k0 = spec.n_startup

    def extra_fn(params, k, t, x, aux, acc: Acc) -> Acc:
        g = params.gains
        e1 = x.plant.q - aux["cmd"].q
        tau, usat = aux["tau"], aux["usat"]
        win = k >= k0
        over = jnp.maximum(tau - g.u_hi, 0.0) + jnp.maximum(g.u_lo - tau, 0.0)
        half = 0.5 * (g.u_hi - g.u_lo)
        un = usat / half
        du = (usat - acc.prev_u) / half
        return Acc(track=acc.track + jnp.where(win, e1 * e1, 0.0),
                   sat=acc.sat + _phi(over / spec.sat_scale),
                   effort=acc.effort + jnp.where(win, un * un, 0.0),
                   chatter=acc.chatter + jnp.where(k > k0, du * du, 0.0),
                   prev_u=usat,
                   emax=jnp.maximum(acc.emax, jnp.where(win, jnp.abs(e1), 0.0)))

    return extra_fn


def raw_terms(spec: ObjectiveSpec, acc: Acc) -> dict:
    """Time averages of each term, (n,) each (see the module docstring)."""
    n_win = spec.n_steps - spec.n_startup
    return {"track": acc.track / n_win, "sat": acc.sat / spec.n_steps,
            "effort": acc.effort / n_win, "chatter": acc.chatter / (n_win - 1)}


def is_lost(spec: ObjectiveSpec, acc: Acc):
    """() bool: |e1| exceeded ``lost_threshold`` after the start-up window."""
    if not spec.lost_threshold:
        return jnp.zeros((), bool)
    return jnp.any(acc.emax > spec.lost_threshold)


def is_failed(acc: Acc, failed):
    """() bool: the core's health check failed (as ``hydrojax sweep`` counts failures)."""
    return failed


def realization_loss(spec: ObjectiveSpec, refs: Refs, acc: Acc, failed):
    """(loss (), raw terms dict, excluded ()) of one realization.

    A failed (``is_failed``: the core's health check) or lost
    (``is_lost``) realization has the loss
    ``fail_penalty`` and ``excluded`` True: its value ranks gains, its gradient
    (through a trajectory that broke or left the workspace) is not used.
    """
    raw = raw_terms(spec, acc)
    excluded = is_failed(acc, failed) | is_lost(spec, acc)
    return loss_from_raw(spec, refs, raw, excluded), raw, excluded


def loss_from_raw(spec: ObjectiveSpec, refs: Refs, raw: dict, excluded):
    """The loss ``realization_loss`` gives a realization with these raw terms and
    ``excluded`` flag: the same run normalized by other ``refs`` without running it again."""
    dtype = raw["track"].dtype
    w = jnp.asarray(spec.joint_weights, dtype)
    t = raw["track"] / refs.track
    if spec.transform == "log":
        t = jnp.log1p(t)
    elif spec.transform == "logratio":
        t = jnp.log(t + LOGRATIO_FLOOR)
    track = jnp.sum(w * t) / jnp.sum(w)
    loss = track
    if spec.lambda_sat:
        loss = loss + spec.lambda_sat * jnp.mean(raw["sat"]) / refs.sat
    if spec.lambda_effort:
        loss = loss + spec.lambda_effort * jnp.mean(raw["effort"]) / refs.effort
    if spec.lambda_chatter:
        loss = loss + spec.lambda_chatter * jnp.mean(raw["chatter"]) / refs.chatter
    return jnp.where(excluded, jnp.asarray(spec.fail_penalty, dtype), loss)


def aggregate_weights(spec: ObjectiveSpec, losses, ok):
    """Weights w_i >= 0, sum 1, such that the batch loss is sum_i w_i L_i.

    ok: (B,) bool, realizations whose loss and gradient are usable; the
    others get weight 0.  'mean': uniform over ok.  'cvar': the worst
    alpha fraction of the ok realizations (the boundary one with a
    fractional weight), i.e. the exact CVaR of the empirical distribution.
    The weights carry no gradient (CVaR's gradient is the tail's mean gradient).
    """
    losses = jax.lax.stop_gradient(losses)
    okf = ok.astype(losses.dtype)
    n_ok = jnp.sum(okf)
    if spec.aggregate == "mean":
        return okf / jnp.maximum(n_ok, 1.0)
    # Rank the usable losses from the worst; unusable ones sort last.
    key = jnp.where(ok, losses, -jnp.inf)
    order = jnp.argsort(-key)
    m = spec.alpha * n_ok  # tail mass in units of realizations
    rank = jnp.arange(losses.shape[0], dtype=losses.dtype)
    w_sorted = jnp.clip(m - rank, 0.0, 1.0)  # 1, 1, ..., frac, 0, ...
    w = jnp.zeros_like(losses).at[order].set(w_sorted)
    w = w * okf
    return w / jnp.maximum(jnp.sum(w), jnp.finfo(w.dtype).tiny)  # no usable realization: weights 0, not 0/0


def cvar_numpy(values, alpha):
    """Reference CVaR (mean of the worst alpha fraction) for tests and reports."""
    import numpy as np
    v = np.sort(np.asarray(values, float))[::-1]
    m = alpha * v.size
    w = np.clip(m - np.arange(v.size), 0.0, 1.0)
    return float(np.sum(w * v) / np.sum(w))

