"""Held-out evaluation of gains: per-realization metrics over a sweep, their
statistics, and one realization's trajectories for a before/after plot."""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import capacity
# the sweep's paired statistics: one computation for a gain set against Table 2 and a controller against another
from hydrojax.sweep_summary import paired_ratio_interval as ratio_interval
from hydrojax.sweep_summary import paired_stats

from .objective import unit_refs
from .problem import Problem

__all__ = ["cast_params", "sweep_metrics", "capacity_ratios", "statistics", "ratio_interval", "alive_in_all",
           "trajectories"]


def cast_params(params, dtype):
    """``params`` with every floating leaf in ``dtype`` (the same realizations in another
    precision, as ``hydrojax sweep --dtype`` rounds its float64 draws); integer leaves as they are."""
    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return jax.tree_util.tree_map(cast, params)


def sweep_metrics(problem: Problem, theta, params_all, keys_all, chunk: int) -> dict:
    """Metrics of ``theta`` on every realization of ``params_all`` (leading axis n).

    Runs ``problem.forward_many`` in ceil(n / ``chunk``) calls of one size (the
    last padded and trimmed).  Returns numpy arrays:
    rms_e1_late (n, joints), sat_fraction (n, joints), max_abs_e1 (n, joints) after
    the start-up window, failed (n,) (the core's health check, as ``hydrojax sweep``
    counts failures), lost (n,), fail_reason (n,) (the core's code).
    """
    refs = unit_refs(problem.cfg.n_joints, problem.dtype)
    _, aux = problem.forward_many([theta], params_all, keys_all, refs, chunk)
    return {k: np.asarray(aux[k])[0] for k in ("rms_e1_late", "sat_fraction", "max_abs_e1", "failed", "lost",
                                                "fail_reason")}


def capacity_ratios(problem: Problem, params_all) -> np.ndarray:
    """(n, joints) the largest required / available actuator torque along each
    realization's reference in the late window (``hydrojax.capacity``): above 1
    the reference is beyond the arm there, whatever the gains."""
    return np.asarray(capacity.late_window_ratios(params_all.plant, params_all.scenario, problem.cfg.sim["arm"],
                                                  problem.cfg.sim["duration"]))


def statistics(m: Mapping[str, np.ndarray], capacity_ratio=None, common=None, base=None) -> dict:
    """Statistics of a sweep's metrics.

    rms_e1_late: mean, p50, p95, worst per joint over the realizations that did
    not fail (the core's health check, which flags a link over centre: what
    ``hydrojax sweep`` reports; a realization that lost the arm without failing
    counts, with its large error);
    rms_e1_late_tracking: the same over the realizations that neither failed
    nor lost the arm; sat_fraction: mean and p95; failure_rate; lost_rate;
    with ``capacity_ratio`` (n, joints) also rms_e1_late_within_capacity (the
    realizations that did not fail and whose every joint stays within its
    force capacity, ratio <= 1) and beyond_capacity_rate (ratio > 1 on a joint);
    with ``common`` (n,) bool (``alive_in_all``: the realizations no compared gain
    set failed) also rms_e1_late_common over those, the same realizations for
    every gain set: gains that keep a hard realization alive add its error to
    their plain mean, while gains that fail it leave it out of theirs.  With
    ``common`` and ``base`` (the metrics of the gain set compared against, Table 2's)
    rms_e1_late_common also holds ``ratio``, its mean over base's there, that
    ratio's 95 % interval ``ratio_lo``, ``ratio_hi`` (``ratio_interval``), and
    ``lower_share``, the share of those realizations where it is below base's.
    """
    failed = np.asarray(m["failed"], bool)
    lost = np.asarray(m["lost"], bool) & ~failed
    r_all = np.asarray(m["rms_e1_late"])
    s_all = np.asarray(m["sat_fraction"])

    def pct(r):
        if r.shape[0] == 0:
            nan = [float("nan")] * r_all.shape[1]
            return {"mean": nan, "p50": nan, "p95": nan, "worst": nan}
        return {"mean": r.mean(0).tolist(), "p50": np.percentile(r, 50, axis=0).tolist(),
                "p95": np.percentile(r, 95, axis=0).tolist(), "worst": r.max(0).tolist()}

    s = s_all[~failed]
    extra = {}
    if capacity_ratio is not None:
        beyond = capacity.beyond_capacity(capacity_ratio)
        extra = {"rms_e1_late_within_capacity": pct(r_all[~failed & ~beyond]),
                 "beyond_capacity_rate": float(beyond.mean())}
    if common is not None:
        common = np.asarray(common, bool)
        extra["rms_e1_late_common"] = pct(r_all[common & ~failed])
        extra["n_common"] = int(common.sum())
        if base is not None:
            # the mean can move on a few large errors: also on how many realizations it is lower
            st = paired_stats(r_all[common & ~failed], np.asarray(base["rms_e1_late"])[common & ~failed])
            extra["rms_e1_late_common"].update({k: st[k].tolist() for k in ("ratio", "ratio_lo", "ratio_hi",
                                                                            "lower_share")})
    return {**extra, "rms_e1_late": pct(r_all[~failed]), "rms_e1_late_tracking": pct(r_all[~failed & ~lost]),
            "sat_fraction": {"mean": (s.mean(0) if s.size else np.full(s_all.shape[1], np.nan)).tolist(),
                             "p95": (np.percentile(s, 95, axis=0) if s.size
                                     else np.full(s_all.shape[1], np.nan)).tolist()},
            "failure_rate": float(failed.mean()), "lost_rate": float(lost.mean()), "n": int(failed.size)}


def alive_in_all(metrics: Mapping[str, Mapping[str, np.ndarray]]) -> np.ndarray:
    """(n,) bool: the realizations that no gain set of ``metrics`` (name -> sweep_metrics) failed."""
    return ~np.any([np.asarray(m["failed"], bool) for m in metrics.values()], axis=0)


def trajectories(problem: Problem, thetas: list, params_one, key, record_every: int) -> list[dict]:
    """Decimated records (numpy, RECORD_FIELDS) of one realization under each theta.

    The inputs go in as host arrays: a theta straight from training may be replicated over
    the devices, and XLA compiles a program for that placement whose last bits differ from
    the one a theta read back from a checkpoint gets (a resumed run must write the
    uninterrupted run's tracking.npz)."""
    th = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *thetas)
    params_one, key = jax.device_get((params_one, key))
    recs = jax.device_get(problem.records_fn(record_every)(th, params_one, key))
    return [{k: np.asarray(v[i]) for k, v in recs.items()} for i in range(len(thetas))]
