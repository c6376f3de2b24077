"""A tuning problem: gain space + objective + simulation settings, and the
batched, jitted functions every optimizer uses (forward losses, per-realization
gradients).

One realization's loss is ``closed_loop.run`` with ``record=False`` and the
cost accumulated by ``extra_fn`` in the scan carry, so a forward pass stores
nothing per step.  Its gradient is reverse mode through the whole trajectory;
``SimConfig(checkpoint=True, record_every=B)`` rematerializes each block of B
steps, so the gradient stores one carry per block plus one block's residuals:
memory ~ N/B + B steps' worth instead of N (B ~ sqrt(N) minimizes it).
"""
from __future__ import annotations

import collections
import dataclasses
import hashlib
import math
import pickle
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import closed_loop as cl
from hydrojax.config import Config
from hydrojax.simulation import shard_batched

from .objective import ObjectiveSpec, Refs, init_acc, is_failed, make_extra_fn, realization_loss
from .space import GainSpace

__all__ = ["Problem", "default_block", "make_problem", "GRAD_MODES"]

GRAD_MODES = ("reverse", "forward")


def default_block(n_steps: int) -> int:
    """A checkpoint block near sqrt(N), rounded to a 'nice' size (>= 10)."""
    b = max(10, int(round(math.sqrt(n_steps))))
    nice = (10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 2500, 5000)
    return min(nice, key=lambda v: abs(math.log(v / b)))


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """cfg: base config (its [sim] gives dt, duration, noise, dtype); controller;
    space: the tuned gains; spec: the objective; block: checkpoint block (steps);
    checkpoint: rematerialize blocks in the gradient (False only for tests);
    grad_mode: 'reverse' (value_and_grad) or 'forward' (one jvp per tuned
    scalar, constant memory)."""

    cfg: Config
    controller: str
    space: GainSpace
    spec: ObjectiveSpec
    block: int
    checkpoint: bool = True
    grad_mode: str = "reverse"

    def __post_init__(self):
        if self.grad_mode not in GRAD_MODES:
            raise ValueError(f"grad_mode = {self.grad_mode!r}; allowed: {', '.join(GRAD_MODES)}")

    @property
    def sim(self) -> cl.SimConfig:
        return self.cfg.sim_config(record=False, checkpoint=self.checkpoint, record_every=self.block)

    @property
    def dtype(self):
        return self.cfg.dtype

    # -- one realization --------------------------------------------------
    def run_one(self, theta, params, key) -> cl.RunResult:
        p = self.space.apply(params, theta)
        acc0 = init_acc(self.cfg.n_joints, self.dtype)
        extra_fn = make_extra_fn(self.spec)
        return cl.run(p, self.sim, key, extra_init=acc0, extra_fn=extra_fn)

    def loss_one(self, theta, params, key, refs: Refs):
        """(loss, aux) of one realization; aux: raw terms, failed flag, metrics summary."""
        res = self.run_one(theta, params, key)
        failed = is_failed(res.extra, ~res.health.alive)
        loss, raw, excluded = realization_loss(self.spec, refs, res.extra, ~res.health.alive)
        summ = res.metrics.summary(self.sim)
        aux = {"raw": raw, "failed": failed, "excluded": excluded, "lost": excluded & ~failed,
               "max_abs_e1": res.extra.emax, "rms_e1_late": summ["rms_e1_late"],
               "sat_fraction": summ["sat_fraction"], "fail_reason": res.health.reason}
        return loss, aux

    # -- batched, jitted --------------------------------------------------
    def forward_fn(self):
        """jit(theta, params_b, keys, refs) -> (losses (B,), aux batch)."""
        if "_fwd" not in self.__dict__:
            f = jax.vmap(self.loss_one, in_axes=(None, 0, 0, None))
            object.__setattr__(self, "_fwd", shard_batched(jax.jit(f), (1, 2)))
        return self.__dict__["_fwd"]

    def pairs_forward_fn(self):
        """jit(thetas_b, params_b, keys, refs) -> (losses (B,), aux batch): realization i
        under gains ``thetas_b[i]`` (every leaf with a leading B axis), so that several
        gain sets share one compiled call (``forward_many``)."""
        if "_pairs" not in self.__dict__:
            f = jax.vmap(self.loss_one, in_axes=(0, 0, 0, None))
            object.__setattr__(self, "_pairs", shard_batched(jax.jit(f), (0, 1, 2)))
        return self.__dict__["_pairs"]

    def forward_many(self, thetas: list, params_b, keys, refs, chunk: int):
        """Every gain set of ``thetas`` (G of them) on the same B realizations
        ``params_b, keys`` (common random numbers): losses (G, B) and aux with leading
        axes (G, B), numpy.

        The G x B (gain set, realization) pairs run in ceil(G B / ``chunk``) jitted
        calls of one size (the pairs shared out evenly, rounded up to a multiple of
        the local devices with at least two pairs on each; the last call padded with
        pair 0 and trimmed): one compiled shape.  A realization's arithmetic does not
        depend on the call it is in, but XLA:CPU compiles each call shape on its own
        (vector loops, remainders, a scalar path for one realization a device), so the
        losses equal those of one ``forward_fn`` call per gain set to rounding: bitwise
        in ``tests/test_baselines.py`` (calls of 4 realizations a device against 2, FMA
        contraction off as ``hydrojax.host`` sets it), within 2.1e-16 relative for 24
        gain sets on the default run's training batch (96 pairs in one call against 4
        per call, 0.5 s).
        """
        G, B = len(thetas), int(keys.shape[0])
        total = G * B
        nd = len(jax.local_devices())
        calls = -(-total // max(int(chunk), 1))
        size = max(-(-total // (calls * nd)), 2) * nd
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *thetas)
        fwd = self.pairs_forward_fn()
        parts = []
        for start in range(0, total, size):
            pair = np.arange(start, min(start + size, total))
            pair = np.concatenate([pair, np.zeros(size - pair.size, int)])
            g, b = pair // B, pair % B
            th = jax.tree_util.tree_map(lambda x: x[g], stacked)
            pb = jax.tree_util.tree_map(lambda x: x[b], params_b)
            parts.append(jax.device_get(fwd(th, pb, keys[b], refs)))
        flat = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:total], *parts)
        return jax.tree_util.tree_map(lambda x: x.reshape((G, B) + x.shape[1:]), flat)

    def records_fn(self, record_every: int):
        """jit(thetas (G leading), params_one, key) -> decimated records of one realization
        under each of G gain sets (``closed_loop.run`` with ``record=True``)."""
        cache = self.__dict__.setdefault("_records", {})
        if record_every not in cache:
            sim = self.cfg.sim_config(record=True, record_every=record_every)

            def run(theta, params, key):
                return cl.run(self.space.apply(params, theta), sim, key).records

            cache[record_every] = jax.jit(jax.vmap(run, in_axes=(0, None, None)))
        return cache[record_every]

    def value_and_grad_one(self):
        """(theta, params, key, refs) -> ((loss, aux), grad) of one realization.

        'reverse': ``jax.value_and_grad`` through the (checkpointed) scan.
        'forward': one ``jax.jvp`` per tuned scalar, vmapped (the primal is
        computed once): memory independent of the horizon, no checkpointing,
        cost growing with the number of tuned scalars instead.
        """
        if self.grad_mode == "reverse":
            return jax.value_and_grad(self.loss_one, has_aux=True)
        space = self.space

        def vg(theta, params, key, refs):
            flat = space.ravel(theta)

            def f(fl):
                return self.loss_one(space.unravel(fl), params, key, refs)

            def push(tangent):
                loss, dloss, aux = jax.jvp(f, (flat,), (tangent,), has_aux=True)
                return loss, aux, dloss

            basis = jnp.eye(flat.shape[0], dtype=flat.dtype)
            loss, aux, dl = jax.vmap(push, out_axes=(None, None, 0))(basis)
            return (loss, aux), space.unravel(dl)

        return vg

    def per_realization_grad(self):
        """Unjitted vmap of ``value_and_grad_one``: (theta, params_b, keys, refs) ->
        ((losses (B,), aux), grads with a leading B axis)."""
        return jax.vmap(self.value_and_grad_one(), in_axes=(None, 0, 0, None))

    def grad_fn(self):
        """jit of ``per_realization_grad``."""
        if "_grad" not in self.__dict__:
            object.__setattr__(self, "_grad", shard_batched(jax.jit(self.per_realization_grad()), (1, 2)))
        return self.__dict__["_grad"]


# The last few Problems made, by content: a Problem is immutable and its jitted functions
# depend on nothing but its fields, so an equal one may share them (see make_problem).
_MADE: "collections.OrderedDict[bytes, Problem]" = collections.OrderedDict()
_MADE_MAX = 8


def _content_key(prob: Problem) -> Optional[bytes]:
    try:  # pickle writes every field by value (the config's and the space's arrays included)
        data = pickle.dumps(tuple(getattr(prob, f.name) for f in dataclasses.fields(prob)), protocol=4)
    except Exception:  # something unpicklable: no sharing, never a wrong one
        return None
    return hashlib.sha256(data).digest()


def make_problem(cfg: Config, controller: str, space: GainSpace, spec: ObjectiveSpec,
                 block: Optional[int] = None, checkpoint: bool = True, grad_mode: str = "reverse") -> Problem:
    """A Problem; ``block`` None picks ``default_block(N)``.

    Within a process, a Problem equal field by field (config, space bounds, objective,
    ...) to one of the last eight made is returned as that one, with the functions it
    has already compiled: building a run again (a notebook cell re-run, ``tune`` after
    ``build``, a crashed run resumed in the same process) traces and compiles nothing
    twice.  Its numbers are the same either way (the same computation, compiled once).
    """
    prob = Problem(cfg=cfg, controller=controller, space=space, spec=spec,
                   block=default_block(cfg.n_steps) if block is None else int(block), checkpoint=checkpoint,
                   grad_mode=grad_mode)
    key = _content_key(prob)
    if key is None:
        return prob
    if key in _MADE:
        _MADE.move_to_end(key)
        return _MADE[key]
    _MADE[key] = prob
    while len(_MADE) > _MADE_MAX:
        _MADE.popitem(last=False)
    return prob
