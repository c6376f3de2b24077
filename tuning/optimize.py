"""Gradient descent on the gains: one jitted update, validation, early stopping,
atomic checkpoints and exact resume.

The update (``make_update``) is ONE jitted function::

    theta, opt_state, info = update(theta, opt_state, params_b, keys, refs)

It computes every realization's loss and gradient, drops the realizations
whose loss or gradient is not finite (a diverging plant) and those that
failed or lost the arm (``objective.realization_loss``: their loss counts,
their gradient does not; all counted in ``info['n_dropped']``), optionally caps
each remaining realization's gradient norm at ``realization_clip`` times the
batch median (``info['n_capped']``), aggregates the rest (mean or CVaR weights), and
applies optax (global-norm clipping, Adam, warm-up + cosine schedule) and the
box projection.  If the aggregated gradient is still not finite, or every
realization was dropped, the update is skipped -- theta and the optimizer
state are returned unchanged and ``info['applied']`` is False -- never applied.

``train`` runs the loop.  The training batch of iteration i is realizations
i*B .. (i+1)*B-1 of the training seed (of its realizations within force
capacity, with ``[tuning] max_capacity_ratio``), so it depends only on (seed, i); a
checkpoint holds theta, the whole optimizer state, the best-validation
gains, the early-stopping counters and the history, so ``resume=True``
continues from it and ends with bitwise the result of an uninterrupted run.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Callable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hydrojax import io, numerics
from hydrojax.config import ConfigError
from hydrojax.simulation import shard_batched

from .objective import Refs, aggregate_weights, loss_from_raw, unit_refs
from .problem import Problem
from .space import tree_where

__all__ = ["OptimizerConfig", "make_optimizer", "make_update", "TrainSetup", "TrainResult", "train",
           "validate", "validate_many", "validation_score", "VAL_METRICS", "auto_refs",
           "auto_refs_and_validate", "CHECKPOINT_NAME"]

CHECKPOINT_NAME = "checkpoint.npz"


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """learning_rate: peak step in log-gain units (0.05 = 5 % per step at most, after
    Adam's normalization); warmup: iterations of linear warm-up from 10 % of it;
    schedule: 'cosine' (decay to final_fraction x peak over the run) or
    'constant'; clip_norm: global-norm clip of the gradient; b1, b2: Adam;
    realization_clip: > 0 caps each realization's gradient norm at this multiple
    of the batch's median norm before they are aggregated (0 = off).  Why: a
    pathwise gradient through 40,000 steps of a noisy, saturating loop can
    explode on one realization (measured on the cheap encoder: 1e4-1e5 against
    O(1) on the other seven of a batch); the mean is then that one realization's
    direction, which global-norm clipping rescales but does not correct."""

    learning_rate: float = 0.05
    warmup: int = 5
    schedule: str = "cosine"
    final_fraction: float = 0.1
    clip_norm: float = 1.0
    b1: float = 0.9
    b2: float = 0.999
    realization_clip: float = 0.0

    def __post_init__(self):
        if not (self.realization_clip >= 0 and np.isfinite(self.realization_clip)):
            raise ValueError(f"[optimizer] realization_clip = {self.realization_clip}: must be >= 0 (0 = off)")


def make_optimizer(oc: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
    lr = oc.learning_rate
    warm = max(0, min(int(oc.warmup), max(total_steps - 1, 0)))
    if oc.schedule == "cosine":
        sched = optax.warmup_cosine_decay_schedule(init_value=0.1 * lr, peak_value=lr, warmup_steps=warm,
                                                   decay_steps=max(total_steps, warm + 1),
                                                   end_value=oc.final_fraction * lr)
    elif oc.schedule == "constant":
        # warmup = 0 starts at the peak, as the cosine schedule does (not at 0.1 lr for one step)
        sched = optax.constant_schedule(lr) if warm == 0 else optax.join_schedules(
            [optax.linear_schedule(0.1 * lr, lr, warm), optax.constant_schedule(lr)], [warm])
    else:
        raise ValueError(f"[optimizer] schedule = {oc.schedule!r}; allowed: cosine, constant")
    return optax.chain(optax.clip_by_global_norm(oc.clip_norm), optax.scale_by_adam(b1=oc.b1, b2=oc.b2),
                       optax.scale_by_learning_rate(sched))


def _tree_all_finite(tree, axis_keep=None):
    leaves = jax.tree_util.tree_leaves(tree)
    if axis_keep is None:
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(l)) for l in leaves]))
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(l.reshape(l.shape[0], -1)), axis=1) for l in leaves]), axis=0)


def cap_realization_grads(grads, ok, factor: float):
    """(grads, n_capped): each usable realization's gradient (leading axis B) scaled so its
    norm is at most ``factor`` x the median norm of the usable ones; others untouched."""
    leaves = jax.tree_util.tree_leaves(grads)
    sq = sum(jnp.sum(jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0).reshape(g.shape[0], -1) ** 2,
                     axis=1) for g in leaves)
    norms = numerics.safe_sqrt(sq)
    cap = factor * jnp.nanmedian(jnp.where(ok, norms, jnp.nan))
    scale = jnp.where(ok & (norms > cap), cap / jnp.where(norms > 0, norms, 1.0), 1.0)
    scaled = jax.tree_util.tree_map(lambda g: g * scale.reshape((-1,) + (1,) * (g.ndim - 1)).astype(g.dtype), grads)
    return scaled, jnp.sum(ok & (norms > cap))


def make_update(problem: Problem, optimizer: optax.GradientTransformation, realization_clip: float = 0.0):
    """The jitted update (see the module docstring).

    info: loss (batch objective over the finite losses), grad_norm (before
    clipping), applied, n_dropped, n_capped (``realization_clip``), n_failed,
    rms_e1_late (B, n), sat_fraction (B, n), losses (B,), grad (aggregated, a
    theta-shaped dict).
    """
    vg = problem.per_realization_grad()
    spec, space = problem.spec, problem.space

    def update(theta, opt_state, params_b, keys, refs):
        (losses, aux), grads = vg(theta, params_b, keys, refs)
        finite_loss = jnp.isfinite(losses)
        ok = finite_loss & _tree_all_finite(grads, axis_keep=0) & ~aux["excluded"]
        w_loss = aggregate_weights(spec, losses, finite_loss)
        w_grad = aggregate_weights(spec, losses, ok)
        n_capped = jnp.zeros((), jnp.int32)
        if realization_clip:
            grads, n_capped = cap_realization_grads(grads, ok, realization_clip)
        # no finite loss in the batch: NaN in history.csv, not a 0 that reads as a perfect batch
        loss = jnp.where(jnp.any(finite_loss), jnp.sum(jnp.where(finite_loss, w_loss * losses, 0.0)), jnp.nan)
        grad = jax.tree_util.tree_map(
            lambda g: jnp.tensordot(w_grad, jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0), axes=1),
            grads)
        gnorm = optax.tree.norm(grad)
        applied = jnp.isfinite(gnorm) & jnp.any(ok)
        safe_grad = jax.tree_util.tree_map(lambda g: jnp.where(applied, g, 0.0), grad)
        # optax mixes Python floats with its int32 step count: let it promote as it expects.
        with jax.numpy_dtype_promotion("standard"):
            upd, new_opt = optimizer.update(safe_grad, opt_state, theta)
            new_theta = space.project(optax.apply_updates(theta, upd))
        theta_out = tree_where(applied, new_theta, theta)
        opt_out = tree_where(applied, new_opt, opt_state)
        info = {"loss": loss, "grad_norm": gnorm, "applied": applied, "n_dropped": jnp.sum(~ok),
                "n_capped": n_capped,
                "n_failed": jnp.sum(aux["failed"]), "n_lost": jnp.sum(aux["lost"]), "rms_e1_late": aux["rms_e1_late"],
                "sat_fraction": aux["sat_fraction"], "losses": losses, "grad": grad}
        return theta_out, opt_out, info

    return shard_batched(jax.jit(update), (2, 3))


# ---------------------------------------------------------------------------
# Validation and reference scales
# ---------------------------------------------------------------------------
def _summaries(losses, aux, spec, weights=None):
    """The validation's numbers from per-realization losses and metrics.

    weights: (R,) per-realization weights summing to 1 (``capacity_strata``: a stratified
    sample) or None (a plain sample, every realization alike).  The late RMS and saturated
    share are then weighted means over the realizations that neither fail nor lose the
    arm, the failed and lost rates weighted shares: estimates of the distribution's own
    (what a plain held-out sweep measures).  The objective stays the training
    objective's aggregate over the realizations as given.
    """
    losses = np.asarray(losses)
    failed = np.asarray(aux["failed"])
    lost = np.asarray(aux["lost"])
    ok = np.isfinite(losses)
    w = np.asarray(aggregate_weights(spec, jnp.asarray(losses), jnp.asarray(ok)))
    good = ok & ~failed & ~lost
    rms = np.asarray(aux["rms_e1_late"])
    sat = np.asarray(aux["sat_fraction"])
    out = {"objective": float(np.sum(np.where(ok, w * losses, 0.0)))}
    if weights is None:  # plain means, not weights of 1/R: bitwise the numbers of earlier runs
        out.update({
            "rms_e1_late": (rms[good].mean(axis=0) if good.any() else np.full(rms.shape[1:], np.nan)).tolist(),
            "sat_fraction": (sat[good].mean(axis=0) if good.any() else np.full(sat.shape[1:], np.nan)).tolist(),
            "failure_rate": float(failed.mean()), "lost_rate": float(lost.mean())})
        return out
    p = np.asarray(weights, float)
    if p.shape != losses.shape:
        raise ValueError(f"weights of shape {p.shape} for {losses.shape[0]} validation realizations")
    pg = np.where(good, p, 0.0)

    def wmean(x):
        return (np.sum(pg[:, None] * np.where(good[:, None], x, 0.0), axis=0) / pg.sum() if good.any()
                else np.full(x.shape[1:], np.nan))
    out.update({"rms_e1_late": wmean(rms).tolist(), "sat_fraction": wmean(sat).tolist(),
                "failure_rate": float(np.sum(p * failed)), "lost_rate": float(np.sum(p * lost))})
    return out


def validate(problem: Problem, theta, params_v, keys_v, refs, weights=None) -> dict:
    """Objective and metrics of ``theta`` on the validation realizations (forward only);
    ``weights`` as in ``_summaries``."""
    losses, aux = problem.forward_fn()(theta, params_v, keys_v, refs)
    return _summaries(losses, aux, problem.spec, weights)


def validate_many(problem: Problem, thetas: list, params_v, keys_v, refs, chunk: int, weights=None) -> list[dict]:
    """``validate`` of every gain set of ``thetas``, sharing compiled calls (``Problem.forward_many``)."""
    losses, aux = problem.forward_many(thetas, params_v, keys_v, refs, chunk)
    return [_summaries(losses[g], {k: v[g] for k, v in aux.items() if k != "raw"}, problem.spec, weights)
            for g in range(len(thetas))]


def auto_refs(problem: Problem, theta0, params_v, keys_v, track_scale=None, sat_ref=None) -> Refs:
    """Normalizers that make each term 1 for ``theta0`` (Table 2) on average over the validation
    realizations that neither fail nor lose the arm.

    track_scale: per-joint RMS [rad] to use instead of the measured one;
    sat_ref: a number to use instead of the measured saturation term.
    A term that is 0 for theta0 (e.g. no saturation at all) is normalized by 1.
    """
    return _refs_from_pass(_unit_pass(problem, theta0, params_v, keys_v), problem.dtype, track_scale, sat_ref)


def auto_refs_and_validate(problem: Problem, theta0, params_v, keys_v, track_scale=None, sat_ref=None,
                           weights=None) -> tuple[Refs, dict]:
    """(``auto_refs(...)``, ``validate(problem, theta0, params_v, keys_v, those refs, weights)``)
    from one forward pass: the metrics do not depend on the normalizers, and the losses
    are the pass's raw terms normalized again (``loss_from_raw``, the arithmetic of the
    loop's own loss: bitwise the same validation, ``tests/test_optimize.py``)."""
    aux = _unit_pass(problem, theta0, params_v, keys_v)
    refs = _refs_from_pass(aux, problem.dtype, track_scale, sat_ref)
    renormalize = jax.jit(jax.vmap(functools.partial(loss_from_raw, problem.spec), in_axes=(None, 0, 0)))
    losses = renormalize(refs, aux["raw"], aux["excluded"])
    return refs, _summaries(losses, {k: v for k, v in aux.items() if k != "raw"}, problem.spec, weights)


def _unit_pass(problem: Problem, theta0, params_v, keys_v) -> dict:
    """The forward pass's aux (raw terms, flags, metrics) with every normalizer 1."""
    return problem.forward_fn()(theta0, params_v, keys_v, unit_refs(problem.cfg.n_joints, problem.dtype))[1]


def _refs_from_pass(aux, dtype, track_scale, sat_ref) -> Refs:
    good = ~np.asarray(aux["excluded"])
    if not good.any():
        # the inputs decide it (config, distribution, starting gains): a one-line error on the
        # command line (exit 2), not a traceback
        raise ConfigError("every validation realization fails or loses the arm with the starting gains: "
                          "no reference scale can be measured (set [objective] ref_scale and sat_ref, or "
                          "check the --config plant and gains)")
    raw = {k: np.asarray(v)[good] for k, v in aux["raw"].items()}

    def scalar(x):
        v = float(np.mean(x))
        return v if v > 1e-300 else 1.0

    track = np.mean(raw["track"], axis=0) if track_scale is None else np.asarray(track_scale, float) ** 2
    track = np.where(track > 1e-300, track, 1.0)
    return Refs(track=jnp.asarray(track, dtype),
                sat=jnp.asarray(scalar(raw["sat"]) if sat_ref is None else float(sat_ref), dtype),
                effort=jnp.asarray(scalar(raw["effort"]), dtype),
                chatter=jnp.asarray(scalar(raw["chatter"]), dtype))


# ---------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class TrainSetup:
    """Everything ``train`` needs.

    draw_batch(i) -> (params_b, keys): the training batch of iteration i (a
    function of (seed, i) only); params_v, keys_v: validation realizations;
    refs: objective normalizers; iterations; val_every; patience (validations
    without improvement before stopping, 0 = never stop early); min_delta:
    relative improvement that counts; checkpoint_every (iterations; 0 = only
    at the end); fingerprint: identifies the setup so a checkpoint of another
    setup is refused; setup_description: that setup setting by setting (kept in
    the checkpoint, to name what changed); val_problem, val_refs: the problem (horizon) and
    normalizers validation runs on (None: ``problem`` and ``refs``), so the
    best gains can be chosen on a longer horizon than the gradient sees;
    val_metric: what chooses them (``validation_score``); val_ref: the
    starting gains' own validation (``validate``), which 'rms_e1_late' scores
    against and ``train`` uses as its iteration 0; val_weights: (V,) weights of
    a stratified validation sample (``_summaries``), None for a plain one.
    """

    problem: Problem
    optimizer: OptimizerConfig
    draw_batch: Callable
    params_v: object
    keys_v: object
    refs: Refs
    iterations: int
    val_every: int = 5
    patience: int = 0
    min_delta: float = 0.0
    checkpoint_every: int = 10
    fingerprint: str = ""
    setup_description: Optional[dict] = None
    val_problem: Optional[Problem] = None
    val_refs: Optional[Refs] = None
    val_metric: str = "objective"
    val_ref: Optional[dict] = None
    val_weights: Optional[np.ndarray] = None

    def validate(self, theta) -> dict:
        """Objective, metrics and ``score`` (what selects the best gains) of ``theta`` on the
        validation realizations and horizon."""
        prob = self.problem if self.val_problem is None else self.val_problem
        refs = self.refs if self.val_refs is None else self.val_refs
        v = validate(prob, theta, self.params_v, self.keys_v, refs, self.val_weights)
        v["score"] = validation_score(v, self.val_metric, self.val_ref, self.problem.spec)
        return v

    def validate_many(self, thetas: list, chunk: int) -> list[dict]:
        """``validate`` of every gain set of ``thetas`` (its numbers to rounding:
        ``Problem.forward_many``), in shared calls of ``chunk`` (gain set, realization) pairs."""
        prob = self.problem if self.val_problem is None else self.val_problem
        refs = self.refs if self.val_refs is None else self.val_refs
        vs = validate_many(prob, thetas, self.params_v, self.keys_v, refs, chunk, self.val_weights)
        for v in vs:
            v["score"] = validation_score(v, self.val_metric, self.val_ref, self.problem.spec)
        return vs

    def validate_start(self, theta0) -> dict:
        """``validate(theta0)``; ``val_ref`` is already that validation when it is set."""
        if self.val_ref is None:
            return self.validate(theta0)
        return dict(self.val_ref, score=validation_score(self.val_ref, self.val_metric, self.val_ref,
                                                         self.problem.spec))


VAL_METRICS = ("objective", "rms_e1_late")


def improves(score: float, best: float, min_delta: float) -> bool:
    """Whether a validation ``score`` beats ``best`` by the fraction ``min_delta`` of |best|.

    |best|, not best: a score may be negative (the "logratio" objective below Table 2's
    error), where best x (1 - min_delta) would move the bar towards 0 and let a worse score
    count as better.  Any finite score beats an infinite best; a non-finite one never counts."""
    if not np.isfinite(score):
        return False
    if not np.isfinite(best):
        return True
    return bool(score < best - min_delta * abs(best))


# The saturated share below which the rms_e1_late score's saturation term compares with this
# floor instead (gains whose reference never saturates would otherwise go unpenalized).
SAT_FLOOR = 1e-3


def validation_score(val: dict, metric: str, ref: Optional[dict], spec) -> float:
    """The number early stopping and best-gain selection minimize.

    'objective': the training objective on the validation realizations.
    'rms_e1_late': what the held-out comparison reports -- the joint-weighted
    mean over joints of the mean late RMS (realizations that neither fail nor
    lose the arm) over ``ref``'s (Table 2's validation summary), plus
    ``fail_penalty`` x the failed and lost shares, plus ``lambda_sat`` x how far
    a joint's mean saturated share exceeds ``ref``'s (relative, to at least ``SAT_FLOOR``: a
    reference that never saturates leaves the term as the share over 1e-3): 1 + the
    penalties for Table 2.
    """
    if metric == "objective":
        return float(val["objective"])
    if metric != "rms_e1_late":
        raise ValueError(f"[validation] metric = {metric!r}; allowed: {', '.join(VAL_METRICS)}")
    w = np.asarray(spec.joint_weights, float)
    w = w / w.sum()
    rms, rms0 = np.asarray(val["rms_e1_late"], float), np.asarray(ref["rms_e1_late"], float)
    sat, sat0 = np.asarray(val["sat_fraction"], float), np.asarray(ref["sat_fraction"], float)
    track = float(np.sum(w * rms / np.where(rms0 > 0, rms0, 1.0)))
    over = np.maximum(0.0, sat / np.maximum(sat0, SAT_FLOOR) - 1.0) if np.all(np.isfinite(sat)) else np.inf
    score = track + spec.fail_penalty * (val["failure_rate"] + val["lost_rate"]) + spec.lambda_sat * float(
        np.sum(w * over))
    return score if np.isfinite(score) else float("inf")


@dataclasses.dataclass
class TrainResult:
    """best_theta: best-validation theta; best_val: its validation score (``validation_score``);
    best_iteration; theta: last theta; history: list of row dicts (one per
    iteration, plus iteration 0 = the start); skipped: iterations whose update
    was skipped; stopped_early; iterations_done; opt_state; n_validations:
    validations run (iteration 0's included)."""

    best_theta: dict
    best_val: float
    best_iteration: int
    theta: dict
    opt_state: object
    history: list
    skipped: list
    stopped_early: bool
    iterations_done: int
    n_validations: int


def fingerprint(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(repr(p).encode())
    return h.hexdigest()[:16]


def _save_checkpoint(path: Path, st: dict):
    arrays = {}
    for name in ("theta", "opt_state", "best_theta"):
        for j, leaf in enumerate(jax.tree_util.tree_leaves(st[name])):
            arrays[f"{name}/{j}"] = np.asarray(leaf)
    meta = {k: st.get(k) for k in ("iteration", "best_val", "best_iteration", "bad", "stopped_early", "history",
                                   "skipped", "fingerprint", "n_validations", "setup")}
    arrays["meta"] = np.asarray(json.dumps(meta, allow_nan=True))
    io.save_npz(path, **arrays)


def _unreadable(path: Path, why: str):
    from hydrojax.config import ConfigError
    return ConfigError(f"--resume: {path} is not a readable tune checkpoint ({why}); use a fresh --out or drop "
                       "--resume")


def _read_checkpoint(path: Path) -> tuple[dict, dict]:
    """(arrays, meta) of the checkpoint at ``path``; ConfigError for a file that is not one
    (damaged, truncated, another file renamed): hydrojax writes it atomically, so that is
    something done to it from outside, and a traceback would not say so."""
    import zipfile
    try:
        data = io.load_npz(path)
        meta = json.loads(str(data["meta"]))
    except KeyError:
        raise _unreadable(path, "no 'meta' entry") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise _unreadable(path, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if not isinstance(meta, dict):
        raise _unreadable(path, "its 'meta' entry is not a table")
    return data, meta


def _load_checkpoint(path: Path, templates: dict) -> dict:
    data, meta = _read_checkpoint(path)
    st = dict(meta)
    for name, tmpl in templates.items():
        leaves, treedef = jax.tree_util.tree_flatten(tmpl)
        loaded = []
        for j, leaf in enumerate(leaves):
            if f"{name}/{j}" not in data:
                raise _unreadable(path, f"no '{name}/{j}' entry")
            a = data[f"{name}/{j}"]
            if a.shape != np.shape(leaf):
                raise _unreadable(path, f"its {name} leaf {j} has shape {a.shape}, expected {np.shape(leaf)}")
            loaded.append(jnp.asarray(a, dtype=jnp.asarray(leaf).dtype))
        st[name] = jax.tree_util.tree_unflatten(treedef, loaded)
    return st


def checkpoint_setup(path: Path) -> Optional[dict]:
    """The fingerprint and setup description stored in the checkpoint at ``path`` (None: no file)."""
    path = Path(path)
    if not path.is_file():
        return None
    meta = _read_checkpoint(path)[1]
    return {"fingerprint": meta.get("fingerprint"), "setup": meta.get("setup")}


def _jsonable(v):
    a = np.asarray(v)
    return a.item() if a.ndim == 0 else a.tolist()


def train(setup: TrainSetup, theta0: Mapping, checkpoint_dir: Optional[Path] = None, resume: bool = False,
          progress: bool = False, log: Optional[Callable[[str], None]] = None) -> TrainResult:
    """Run (or resume) the gradient descent; see the module docstring."""
    prob = setup.problem
    opt = make_optimizer(setup.optimizer, setup.iterations)
    update = _cached_update(prob, setup.optimizer, setup.iterations, opt)
    theta0 = {k: jnp.asarray(v) for k, v in theta0.items()}
    ckpt = None if checkpoint_dir is None else Path(checkpoint_dir) / CHECKPOINT_NAME
    st = None
    if resume and ckpt is not None and ckpt.is_file():
        templates = {"theta": theta0, "opt_state": opt.init(theta0), "best_theta": theta0}
        st = _load_checkpoint(ckpt, templates)
        if st["fingerprint"] != setup.fingerprint:
            raise ValueError(f"checkpoint {ckpt} was written by a different tuning setup "
                             f"({st['fingerprint']} != {setup.fingerprint}); use a fresh --out or drop --resume")
        if log:
            log(f"resuming from {ckpt} at iteration {st['iteration']}")
    if st is None:
        t0 = time.perf_counter()
        val = setup.validate_start(theta0)
        # iteration 0 is the starting point: no update was made, so none was applied or skipped
        row = {"iteration": 0, "loss": float("nan"), "grad_norm": float("nan"), "applied": None, "n_dropped": 0,
               "n_capped": 0, "n_failed": 0, "n_lost": 0, "val_objective": val["objective"], "val_score": val["score"],
               "val_rms_e1_late": val["rms_e1_late"],
               "val_sat_fraction": val["sat_fraction"], "val_failure_rate": val["failure_rate"],
               "val_lost_rate": val["lost_rate"], "seconds": time.perf_counter() - t0}
        st = {"theta": theta0, "opt_state": opt.init(theta0), "best_theta": theta0, "iteration": 0,
              "best_val": val["score"], "best_iteration": 0, "bad": 0, "stopped_early": False,
              "history": [row], "skipped": [], "fingerprint": setup.fingerprint, "n_validations": 1,
              "setup": setup.setup_description}

    bar = None
    if progress:
        from hydrojax.progress import progress_bar
        bar = progress_bar(total=setup.iterations, initial=st["iteration"], desc="tune", unit="it", dynamic_ncols=True)
    theta, opt_state = st["theta"], st["opt_state"]
    i = st["iteration"]
    while i < setup.iterations and not st["stopped_early"]:
        t0 = time.perf_counter()
        params_b, keys = setup.draw_batch(i)
        t_u = time.perf_counter()
        theta, opt_state, info = update(theta, opt_state, params_b, keys, setup.refs)
        info = jax.device_get(info)
        t_u = time.perf_counter() - t_u
        i += 1
        applied = bool(info["applied"])
        row = {"iteration": i, "loss": float(info["loss"]), "grad_norm": float(info["grad_norm"]),
               "applied": applied, "n_dropped": int(info["n_dropped"]),
               "n_capped": int(info["n_capped"]), "n_failed": int(info["n_failed"]),
               "n_lost": int(info["n_lost"]),
               "train_rms_e1_late": np.mean(np.asarray(info["rms_e1_late"]), axis=0).tolist(),
               "update_seconds": t_u}
        if not applied:
            st["skipped"].append(i)
            if log:
                log(f"iteration {i}: no usable gradient ({int(info['n_dropped'])} of the batch dropped: "
                    "non-finite, failed or lost); update skipped")
        if i % setup.val_every == 0 or i == setup.iterations:
            val = setup.validate(theta)
            st["n_validations"] += 1
            row.update(val_objective=val["objective"], val_score=val["score"], val_rms_e1_late=val["rms_e1_late"],
                       val_sat_fraction=val["sat_fraction"], val_failure_rate=val["failure_rate"],
                       val_lost_rate=val["lost_rate"])
            if improves(val["score"], st["best_val"], setup.min_delta):
                st["best_val"], st["best_iteration"], st["best_theta"], st["bad"] = val["score"], i, theta, 0
            else:
                st["bad"] += 1
                if setup.patience and st["bad"] >= setup.patience:
                    st["stopped_early"] = True
        row["seconds"] = time.perf_counter() - t0
        st["history"].append(row)
        st["iteration"] = i
        st["theta"], st["opt_state"] = theta, opt_state
        last = i >= setup.iterations or st["stopped_early"]
        if ckpt is not None and ((setup.checkpoint_every and i % setup.checkpoint_every == 0) or last):
            _save_checkpoint(ckpt, st)
        if bar is not None:
            post = {"loss": f"{row['loss']:.4g}", "|g|": f"{row['grad_norm']:.3g}",
                    "val": f"{st['history'][-1].get('val_score', float('nan')):.4g}" if "val_score" in row
                    else "-", "best": f"{st['best_val']:.4g}", "s/it": f"{row['seconds']:.2f}"}
            bar.set_postfix(post, refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    return TrainResult(best_theta=st["best_theta"], best_val=st["best_val"], best_iteration=st["best_iteration"],
                       theta=theta, opt_state=opt_state, history=st["history"], skipped=list(st["skipped"]),
                       stopped_early=bool(st["stopped_early"]), iterations_done=i,
                       n_validations=int(st["n_validations"]))


_UPDATE_CACHE: dict = {}


def _cached_update(prob, oc, total, opt):
    key = (id(prob), oc, total)
    hit = _UPDATE_CACHE.get(key)
    if hit is None or hit[0] is not prob:
        hit = (prob, make_update(prob, opt, oc.realization_clip))
        _UPDATE_CACHE[key] = hit
    return hit[1]
