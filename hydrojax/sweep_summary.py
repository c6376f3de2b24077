"""What a finished sweep holds and the files it leaves: statistics, sensitivity, tables.

``SweepResult`` carries one sweep's per-realization draws and metrics;
``summarize`` reduces one controller's metrics to the statistics of
summary.json (numpy's mean, std and linear percentiles over the healthy
realizations, worst values and failure rates, with 95 % intervals for the
mean, the median, p95 and the failure rate); ``paired`` compares each
controller with the first on the realizations every one kept healthy (common
random numbers: ratio of means with a paired bootstrap interval, share of
realizations lower); ``sensitivity`` ranks the
perturbed values by Spearman correlation with each metric; ``write_files``
writes realizations.npz/.csv, summary.json/.md and the sweep's definition.
Everything here is host numpy: the engine is ``hydrojax.montecarlo``.
"""
from __future__ import annotations

import csv
import dataclasses
import decimal
import functools
import io as _io
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from . import io
from .capacity import beyond_capacity
from .host import fma_allowed, shape_independent

__all__ = ["METRICS", "JOINT_METRICS", "STATS", "UNITS", "RANGES", "SweepResult", "summarize", "summaries", "paired",
           "healthy_under_all", "sensitivity", "quantile_interval", "wilson_interval", "paired_ratio_interval",
           "paired_stats", "fmt", "fmt_interval", "paired_cells", "realization_arrays", "summary_md", "write_files"]

METRICS = ("rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "sat_fraction", "max_abs_tau", "p_min", "p_max")
JOINT_METRICS = METRICS[:5]
STATS = ("mean", "std", "p5", "p50", "p95", "p99", "worst")
CONFIDENCE = 0.95  # of every interval in summary.json
# The values a metric can take, where it has a bound (mean_ci is clipped to them):
# RMS and largest magnitudes are >= 0, a share of steps in [0, 1]; the pressures are not
# bounded here (a healthy realization stays in the config's [Pr, Ps], which this module does not see).
RANGES = {"rms_e1": (0.0, math.inf), "rms_e1_late": (0.0, math.inf), "max_abs_e1_after_2s": (0.0, math.inf),
          "sat_fraction": (0.0, 1.0), "max_abs_tau": (0.0, math.inf)}
_Z = 1.959963984540054  # the standard normal's (1 + CONFIDENCE) / 2 quantile
_LOWER_IS_WORSE = ("p_min",)  # every other metric is worse when larger
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # fixed: a file's intervals are a function of its metrics
# the start-up MODEL.md's max_abs_e1_after_2s leaves out: a failure before it is the
# transient's (README, Monte Carlo: from the paper's q0 most failures are), not the tracking's
STARTUP_S = 2.0


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A finished sweep.

    controllers: the controllers run, in order; n: realizations; seed: the
    sweep's seed (realization i is drawn from (seed, i)); config: the base
    Config; distribution: the Distribution drawn from; params: key -> (n,) or
    (n, m) float64 drawn values; metrics: controller -> metric -> (n, joints)
    or (n,) (NaN where the realization failed);
    finite: controller -> (n,) bool; fail_reason: controller -> (n,) str;
    fail_time: controller -> (n,) [s] (NaN when healthy); summary: as
    summary.json; traces: dict of decimated trajectories or None; out: DIR;
    capacity_ratio: (n, joints) the largest required / available actuator
    torque along the realization's reference in the late window
    (``hydrojax.capacity``; > 1: beyond the arm there for any controller);
    numerics: what decided the run's last bits (``hydrojax.host.numerics()``:
    "cpu-no-fma-no-ynn" under ``hydrojax sweep`` where the installed XLA has the
    YNNPACK flag, else "cpu-no-fma"), None if unknown; timing: compile_s, run_s [s],
    realization_steps, devices and block of the run (None when loaded); pins:
    realization index -> {drawn key: value} set in place of its draw, or None.
    Metric units: ``UNITS``.
    """

    controllers: tuple
    n: int
    seed: int
    params: dict
    metrics: dict
    finite: dict
    fail_reason: dict
    fail_time: dict
    summary: dict
    traces: Optional[dict]
    config: Any
    distribution: Any
    out: Optional[Path]
    timing: Optional[dict] = None
    pins: Optional[dict] = None
    capacity_ratio: Optional[np.ndarray] = None
    numerics: Optional[str] = None

    def failure_rate(self, controller: str) -> float:
        return float(self.summary[controller]["failure_rate"])


def _percentile(x, q):
    return np.percentile(x, q, axis=0)


def _none_if_nan(a):
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        return None if not np.isfinite(a) else float(a)
    return [None if not np.isfinite(v) else float(v) for v in a]


@functools.lru_cache(maxsize=64)
def _binom_cdf(k: int, q: float) -> np.ndarray:
    """P(B <= i) for i = 0..k, B ~ Binomial(k, q), 0 < q < 1 (the pmf in log space, with
    log i! as a cumulative sum: no overflow, no Python loop over k)."""
    i = np.arange(k + 1)
    log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, k + 1)))])
    logpmf = log_fact[k] - log_fact - log_fact[::-1] + i * math.log(q) + (k - i) * math.log1p(-q)
    pmf = np.exp(logpmf - logpmf.max())
    return np.cumsum(pmf) / pmf.sum()


def quantile_interval(x: np.ndarray, q: float):
    """A distribution-free 95 % confidence interval for the q-quantile of the law
    the rows of ``x`` (k, ...) are a sample of: order statistics x_(l) <= x_(u) with
    P(x_(l) <= quantile <= x_(u)) >= 0.95 whatever the (continuous) law: the count of
    samples below the quantile is Binomial(k, q).  Returns (lo, hi) arrays of x's trailing
    shape, NaN where k is too small for that side (p95's upper end needs k >= 72)."""
    x = np.sort(np.asarray(x, float), axis=0)
    k = x.shape[0]
    nan = np.full(x.shape[1:], np.nan)
    if k == 0:
        return nan, nan
    cdf = _binom_cdf(k, q)  # cdf[i] = P(B <= i)
    a = (1.0 - CONFIDENCE) / 2.0
    # lower end x_(l) (1-based): the largest l with P(B <= l - 1) <= a; upper end x_(u):
    # the smallest u with P(B <= u - 1) >= 1 - a
    below = np.flatnonzero(cdf <= a)
    above = np.flatnonzero(cdf >= 1.0 - a)
    lo = x[below[-1]] if below.size else nan  # l - 1 = below[-1], 0-based index l - 1
    hi = x[above[0]] if above.size and above[0] < k else nan
    return lo, hi


def wilson_interval(failed: int, n: int) -> tuple[float, float]:
    """Wilson's 95 % score interval for a rate of ``failed`` in ``n`` (not the normal
    approximation's, which collapses to [0, 0] when nothing failed)."""
    if n == 0:
        return (math.nan, math.nan)
    p, z2 = failed / n, _Z * _Z
    d = 1.0 + z2 / n
    mid = (p + z2 / (2 * n)) / d
    half = _Z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / d
    # the ends are exactly 0 and 1 when none or all failed (not -+ a rounding error away)
    return (0.0 if failed == 0 else mid - half, 1.0 if failed == n else mid + half)


def paired_ratio_interval(x: np.ndarray, x_base: np.ndarray) -> tuple[list, list]:
    """A 95 % interval for mean(x) / mean(x_base) per joint, x and x_base (k, joints) the
    same k realizations under two controllers or gain sets: the percentile bootstrap with
    the realizations resampled together (paired, so what the realizations share cancels),
    BOOTSTRAP_RESAMPLES draws from a fixed seed.  NaN with fewer than 2 realizations;
    inf or NaN where a resample's base mean is 0."""
    x, xb = np.asarray(x, float), np.asarray(x_base, float)
    k = x.shape[0]
    if k < 2:
        nan = [float("nan")] * x.shape[1]
        return nan, nan
    idx = np.random.default_rng(BOOTSTRAP_SEED).integers(0, k, size=(BOOTSTRAP_RESAMPLES, k))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = x[idx].mean(1) / xb[idx].mean(1)  # (resamples, joints)
        lo, hi = np.percentile(ratios, [2.5, 97.5], axis=0)  # inf - inf where a base mean is 0
    return lo.tolist(), hi.tolist()


def paired_stats(x: np.ndarray, x_base: np.ndarray) -> dict:
    """The same k realizations (rows of x, x_base: (k, joints)) under two controllers or
    gain sets: ``ratio`` = mean(x) / mean(x_base) (in the arrays' own precision), its
    interval ``ratio_lo``, ``ratio_hi`` (``paired_ratio_interval``, in float64),
    ``lower_share`` and ``equal_share`` (x below, equal to x_base), and ``lower`` (the count
    below); arrays per joint, NaN where k = 0."""
    x, xb = np.asarray(x), np.asarray(x_base)
    k = x.shape[0]
    nan = np.full(x.shape[1:], np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = x.mean(0) / xb.mean(0) if k else nan
    lo, hi = paired_ratio_interval(x, xb)
    lower = np.sum(x < xb, axis=0)
    return {"ratio": ratio, "ratio_lo": np.asarray(lo), "ratio_hi": np.asarray(hi), "lower": lower,
            "lower_share": lower / k if k else nan, "equal_share": np.sum(x == xb, axis=0) / k if k else nan}


def healthy_under_all(finite: Mapping[str, np.ndarray], controllers: Sequence[str]) -> np.ndarray:
    """(n,) bool: the realizations no controller of ``controllers`` failed (``paired``'s set)."""
    return np.logical_and.reduce([np.asarray(finite[c], bool) for c in controllers])


def paired(metrics: Mapping[str, Mapping[str, np.ndarray]], finite: Mapping[str, np.ndarray],
           controllers: Sequence[str]) -> dict:
    """Each controller after the first against the first (the reference), on the same
    realizations: those every controller of ``controllers`` kept healthy, so a controller
    that fails a hard realization does not drop it from its own side only.

    Returns ``{controller: {"reference": name, "n": k, <metric>: {...}}}`` for every
    per-joint metric (``JOINT_METRICS``): ``ratio`` = mean / the reference's mean over those
    k, its ``ratio_ci`` (``paired_ratio_interval``), ``lower_share`` (the share of the k
    where this controller's value is below the reference's) with ``lower_share_ci``
    (Wilson), and ``equal_share``.  Each per joint; None where not finite."""
    ref = controllers[0]
    common = healthy_under_all(finite, controllers)
    k = int(common.sum())
    out = {}
    for c in controllers[1:]:
        row: dict[str, Any] = {"reference": ref, "n": k}
        for m in JOINT_METRICS:
            st = paired_stats(np.asarray(metrics[c][m], float)[common], np.asarray(metrics[ref][m], float)[common])
            share = [wilson_interval(int(v), k) for v in np.atleast_1d(st["lower"])]
            row[m] = {"ratio": _none_if_nan(st["ratio"]),
                      "ratio_ci": {"lo": _none_if_nan(st["ratio_lo"]), "hi": _none_if_nan(st["ratio_hi"])},
                      "lower_share": _none_if_nan(st["lower_share"]),
                      "lower_share_ci": {"lo": _none_if_nan([a for a, _ in share]),
                                         "hi": _none_if_nan([b for _, b in share])},
                      "equal_share": _none_if_nan(st["equal_share"])}
        out[c] = row
    return out


def _intervals(x: np.ndarray, bounds: tuple) -> dict:
    """mean_ci, p50_ci, p95_ci of the healthy sample x (k, ...) as summary.json holds them;
    the mean's clipped to ``bounds``, the values the metric can take (``RANGES``)."""
    k = x.shape[0]
    nan = np.full(x.shape[1:], np.nan)
    half = _Z * np.std(x, axis=0, ddof=1) / math.sqrt(k) if k >= 2 else nan
    mean = np.mean(x, axis=0) if k else nan
    # the true mean lies in the metric's range, so the interval cut to it covers it as often,
    # and never reads "an RMS between -3e-5 and 4e-4 rad" (np.clip keeps a NaN a NaN)
    out = {"mean_ci": tuple(np.clip(v, *bounds) for v in (mean - half, mean + half))}
    for q in (50, 95):
        out[f"p{q}_ci"] = quantile_interval(x, q / 100)
    return {key: {"lo": _none_if_nan(lo), "hi": _none_if_nan(hi)} for key, (lo, hi) in out.items()}


def summarize(metrics: Mapping[str, np.ndarray], finite: np.ndarray, fail_reason=None,
              capacity_ratio=None, fail_time=None) -> dict:
    """Statistics of one controller's per-realization metrics over its healthy realizations.

    For each metric: mean, std (numpy's, ddof = 0), p5, p50, p95, p99
    (numpy's linear percentiles), worst (max; min for p_min) and worst_index
    (realization), per joint for per-joint metrics, and the uncertainty of these
    estimates as 95 % intervals: mean_ci (mean -+ 1.96 x the standard error
    std_ddof1 / sqrt(k), clipped to the metric's range, ``RANGES``), p50_ci and p95_ci (distribution-free, from order
    statistics: ``quantile_interval``), each {"lo": ..., "hi": ...} (None where k
    is too small); then failure_rate with failure_rate_ci (Wilson), n,
    n_failed and the failures by reason; with ``capacity_ratio`` (n, joints)
    also ``beyond_capacity_rate`` (a joint's ratio > 1, or NaN: ``capacity.beyond_capacity``) and
    ``within_capacity``: n and rms_e1_late mean, p50, p95 over the healthy
    realizations within capacity on every joint; with ``fail_time`` (n,) [s] (NaN where
    healthy) ``fail_times``: min, p50, max over the failed realizations and
    ``before_startup_end``, how many failed before ``STARTUP_S`` (the start-up).
    """
    finite = np.asarray(finite, bool)
    n = int(finite.size)
    ok = np.flatnonzero(finite)
    out: dict[str, Any] = {}
    for name in METRICS:
        x = np.asarray(metrics[name], float)[ok]
        st: dict[str, Any] = {}
        if ok.size:
            st["mean"] = np.mean(x, axis=0)
            st["std"] = np.std(x, axis=0)
            for q in (5, 50, 95, 99):
                st[f"p{q}"] = _percentile(x, q)
            w = np.argmin(x, axis=0) if name in _LOWER_IS_WORSE else np.argmax(x, axis=0)
            st["worst"] = np.take_along_axis(x, np.asarray(w)[None, ...], axis=0)[0] if x.ndim > 1 else x[w]
            st["worst_index"] = ok[w]
        else:
            shape = np.shape(metrics[name])[1:]
            for s in STATS:
                st[s] = np.full(shape, np.nan)
            st["worst_index"] = np.full(shape, -1)
        out[name] = {k: (_none_if_nan(v) if k != "worst_index" else np.asarray(v).tolist()) for k, v in st.items()}
        out[name].update(_intervals(x, RANGES.get(name, (-math.inf, math.inf))))
    n_failed = n - int(ok.size)
    out["failure_rate"] = n_failed / n if n else 0.0
    out["failure_rate_ci"] = dict(zip(("lo", "hi"), _none_if_nan(wilson_interval(n_failed, n))))
    out["n"] = n
    out["n_failed"] = n_failed
    if fail_reason is not None:
        reasons, counts = np.unique(np.asarray(fail_reason)[~finite], return_counts=True)
        out["failures"] = {str(r): int(c) for r, c in zip(reasons, counts)}
    if fail_time is not None:
        ft = np.asarray(fail_time, float)[~finite]
        st = {"min": np.min(ft), "p50": np.median(ft), "max": np.max(ft)} if ft.size else \
            {"min": np.nan, "p50": np.nan, "max": np.nan}
        out["fail_times"] = {**{k: _none_if_nan(v) for k, v in st.items()},
                             "startup_end": STARTUP_S, "before_startup_end": int(np.sum(ft < STARTUP_S))}
    if capacity_ratio is not None:
        beyond = beyond_capacity(capacity_ratio)
        sel = finite & ~beyond
        x = np.asarray(metrics["rms_e1_late"], float)[sel]
        nan = np.full(x.shape[1:], np.nan)
        st = {"mean": np.mean(x, axis=0) if sel.any() else nan,
              "p50": _percentile(x, 50) if sel.any() else nan, "p95": _percentile(x, 95) if sel.any() else nan}
        out["beyond_capacity_rate"] = float(beyond.mean()) if n else 0.0
        out["within_capacity"] = {"n": int(sel.sum()), "rms_e1_late": {k: _none_if_nan(v) for k, v in st.items()}}
    return out


def summaries(controllers: Sequence[str], params: Mapping[str, np.ndarray], metrics, finite, fail_reason=None,
              capacity_ratio=None, fail_time=None) -> dict:
    """summary.json: ``{controller: summarize(...)}`` with each controller's ``sensitivity``
    to the drawn ``params`` and, after the first, its ``paired`` comparison with the first."""
    out = {}
    for c in controllers:
        s = summarize(metrics[c], finite[c], None if fail_reason is None else fail_reason[c], capacity_ratio,
                      None if fail_time is None else fail_time[c])
        s["sensitivity"] = sensitivity(params, metrics[c], finite[c])
        out[c] = s
    # common random numbers: every controller met the same realizations
    for c, row in paired(metrics, finite, controllers).items():
        out[c]["paired"] = row
    return out


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their mean rank (scipy.stats.rankdata's "average")."""
    order = np.argsort(x, kind="stable")
    inv = np.empty_like(order)
    inv[order] = np.arange(x.size)
    xs = x[order]
    new = np.r_[True, xs[1:] != xs[:-1]]  # where a run of equal values starts
    dense = np.cumsum(new)[inv]
    bounds = np.r_[np.nonzero(new)[0], x.size]
    return 0.5 * (bounds[dense] + bounds[dense - 1] + 1)


def _spearman(x, y):
    """Spearman rank correlation of two 1-d samples over the pairs where both are finite:
    the Pearson correlation of their average ranks (ties share a rank, so the result does
    not depend on the realizations' order; a saturated share or a pressure at Pr ties
    often).  None with fewer than 3 such pairs or when either side is constant there."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    both = np.isfinite(x) & np.isfinite(y)
    x, y = x[both], y[both]
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(np.corrcoef(_average_ranks(x), _average_ranks(y))[0, 1])


def columns(name: str, a: np.ndarray):
    """(column name, 1-d values) of one array; a trailing axis becomes _1, _2, ... (joint numbers)."""
    a = np.asarray(a)
    if a.ndim == 1:
        return [(name, a)]
    return [(f"{name}_{j + 1}", a[:, j]) for j in range(a.shape[1])]


def sensitivity(params, metrics, finite) -> dict:
    """metric -> param column -> Spearman rho over healthy realizations: a list over the
    metric's joints for a per-joint metric (also of a one-link arm), a number for a
    whole-arm one (p_min, p_max)."""
    ok = np.asarray(finite, bool)
    out = {}
    for m in METRICS:
        y = np.asarray(metrics[m])[ok]
        ycols = columns(m, y)
        tab = {}
        for key, v in params.items():
            for pname, px in columns(key, np.asarray(v)[ok]):
                rho = [_spearman(px, yc) for _, yc in ycols]
                tab[pname] = rho if y.ndim > 1 else rho[0]
        out[m] = tab
    return out


# ----------------------------------------------------------------------------- files
def csv_text(cols: Sequence[tuple[str, np.ndarray]]) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([c for c, _ in cols])
    n = len(cols[0][1]) if cols else 0

    def fmt(v):
        if isinstance(v, (bool, np.bool_)):
            return "true" if v else "false"
        if isinstance(v, (float, np.floating)):
            return repr(float(v))  # nan, inf, -inf as Python (and numpy, pandas) read them back
        return str(v)

    for i in range(n):
        w.writerow([fmt(c[1][i]) for c in cols])
    return buf.getvalue()


# ----------------------------------------------------------------------------- outputs
def realization_arrays(res: SweepResult) -> dict:
    out: dict[str, np.ndarray] = {"index": np.arange(res.n, dtype=np.int64)}
    for k, v in res.params.items():
        out[f"param_{k}"] = v
    if res.capacity_ratio is not None:
        out["capacity_ratio"] = res.capacity_ratio
    for c in res.controllers:
        for m in METRICS:
            out[f"{c}_{m}"] = res.metrics[c][m]
        out[f"{c}_finite"] = res.finite[c]
        out[f"{c}_fail_reason"] = res.fail_reason[c]
        out[f"{c}_fail_time"] = res.fail_time[c]
    return out


def csv_columns(arrays: dict):
    cols = []
    for k, v in arrays.items():
        cols += columns(k, v)
    return cols


RATIO_PIVOTS = (1.0,)  # a ratio's landmark: printed as 1 only when it is 1
SHARE_PIVOTS = (0.0, 0.5, 1.0)  # a share's: none, half, all
_MAX_DIGITS = 12


def _sig(v: float, digits: int, rounding: str) -> str:
    """``v`` to ``digits`` significant digits, rounded in decimal (``decimal.ROUND_*``: the
    float's own shortest digits, so 1.0004 floors to 1.0004, not to 1.0003 by binary noise)."""
    if v == 0 or not math.isfinite(v):
        return f"{v:.{digits}g}"
    d = decimal.Decimal(repr(v))
    r = d.quantize(decimal.Decimal(1).scaleb(d.adjusted() - digits + 1), rounding=rounding)
    return f"{float(r):.{digits}g}"


def _shown(v, digits: int, rounding, pivots) -> str:
    """As many digits as ``digits`` or more, until the text is no landmark of ``pivots`` that
    ``v`` is not (0.9996 is not printed as 1, nor an interval that excludes 1 as one that holds it)."""
    v = float(v)
    for d in range(digits, _MAX_DIGITS + 1):
        text = _sig(v, d, rounding)
        if not any(float(text) == p != v for p in pivots):
            return text
    return repr(v)


def fmt(v, digits=4, pivots=()):
    """A value to ``digits`` significant digits (lists joined by ", ", None as "-"); with
    ``pivots``, more digits where the rounded value would read as one it is not."""
    if v is None:
        return "-"
    if isinstance(v, list):
        return ", ".join(fmt(x, digits, pivots) for x in v)
    if not pivots:
        return f"{v:.{digits}g}"
    return _shown(v, digits, decimal.ROUND_HALF_EVEN, pivots)


def fmt_interval(ci: Mapping, digits=4, pivots=()) -> str:
    """[lo, hi] per joint ("[a, b]; [c, d]"), an open side as "..": summary.json's *_ci.
    Rounded outward (lo down, hi up), so the printed interval holds the computed one; with
    ``pivots``, more digits where an end would otherwise print as a landmark it is not."""
    lo, hi = ci["lo"], ci["hi"]
    if not isinstance(lo, list):
        lo, hi = [lo], [hi]
    return "; ".join(f"[{'..' if a is None else _shown(a, digits, decimal.ROUND_FLOOR, pivots)}, "
                     f"{'..' if b is None else _shown(b, digits, decimal.ROUND_CEILING, pivots)}]"
                     for a, b in zip(lo, hi))


def paired_cells(r: Mapping) -> str:
    """A paired comparison's table cells: ratio | its interval | share below | its interval."""
    return (f"{fmt(r['ratio'], 3, RATIO_PIVOTS)} | {fmt_interval(r['ratio_ci'], 3, RATIO_PIVOTS)} | "
            f"{fmt(r['lower_share'], 3, SHARE_PIVOTS)} | {fmt_interval(r['lower_share_ci'], 3, SHARE_PIVOTS)}")


def _digits(metric: str) -> int:
    """Significant digits summary.md prints a metric's statistics to: pressures 7 (a p_max
    of 4.9996e6 is not Ps = 5e6), the others 4."""
    return 7 if UNITS[metric] == "Pa" else 4


def _joints(res: SweepResult) -> str:
    return ", ".join(f"joint {j + 1}" for j in range(res.config.n_joints))


UNITS = {"rms_e1": "rad", "rms_e1_late": "rad", "max_abs_e1_after_2s": "rad", "sat_fraction": "-",
          "max_abs_tau": "V", "p_min": "Pa", "p_max": "Pa"}


def summary_md(res: SweepResult, manifest: dict, block: int, command: Optional[str] = None) -> str:
    dist = res.distribution
    lines = [f"# Monte Carlo sweep: {', '.join(res.controllers)}", "",
             f"{res.n} realizations of distribution `{dist.name}`, seed {res.seed}, "
             f"{res.config.sim['duration']} s at dt = {res.config.sim['dt']} s, {res.config.sim['dtype']}, "
             f"noise {'on' if dist.noise_enabled(res.config) else 'off'}. Statistics are over the healthy "
             "realizations; std is numpy's (ddof = 0), percentiles numpy's linear ones; per-joint values "
             f"are listed {_joints(res)}.", "",
             "Regenerate (bitwise" + (", any block size or device count" if shape_independent(res.numerics) else
                                      _same_devices(res)) + "):", "",
             "    " + (command or regenerate_command(res)), ""]
    lines += ["## Failure rate", "", "| controller | failure rate | 95 % interval (Wilson) | failed | reasons | "
              f"failed before {STARTUP_S:g} s | fail time min / p50 / max [s] |",
              "|---|---|---|---|---|---|---|"]
    for c in res.controllers:
        s = res.summary[c]
        why = ", ".join(f"{k}: {v}" for k, v in s.get("failures", {}).items()) or "-"
        ft = s.get("fail_times")
        early = "-" if ft is None else str(ft["before_startup_end"])
        when = "-" if not ft or ft["min"] is None else " / ".join(f"{ft[k]:.4g}" for k in ("min", "p50", "max"))
        lines.append(f"| {c} | {fmt(s['failure_rate'], 4, SHARE_PIVOTS)} | "
                     f"{fmt_interval(s['failure_rate_ci'], 4, SHARE_PIVOTS)} | "
                     f"{s['n_failed']} / {s['n']} | {why} | {early} | {when} |")
    if res.capacity_ratio is not None:
        first = res.summary[res.controllers[0]]
        lines += ["", "## Force capacity", "",
                  f"{fmt(100 * first['beyond_capacity_rate'], 3, (0.0, 100.0))} % of the realizations ask a "
                  "joint, somewhere in the late window, for more torque than its pressure limits allow "
                  "(`capacity_ratio` > 1 in "
                  "realizations.npz: required / available torque along the reference, hydrojax.capacity); "
                  "no controller tracks them there. rms_e1_late over the healthy realizations within capacity:",
                  "", "| controller | n | mean | p50 | p95 | mean of all healthy |", "|---|---|---|---|---|---|"]
        for c in res.controllers:
            w = res.summary[c]["within_capacity"]
            lines.append(f"| {c} | {w['n']} | {fmt(w['rms_e1_late']['mean'])} | {fmt(w['rms_e1_late']['p50'])} | "
                         f"{fmt(w['rms_e1_late']['p95'])} | {fmt(res.summary[c]['rms_e1_late']['mean'])} |")
    if len(res.controllers) > 1:
        ref, first = res.controllers[0], res.summary[res.controllers[1]]["paired"]
        lines += ["", f"## Paired comparison with {ref}", "",
                  f"Every controller met the same realizations (common random numbers). On the {first['n']} "
                  f"that every one kept healthy, each against {ref}: its mean over {ref}'s, with a 95 % paired "
                  "bootstrap interval (the realizations resampled together, so what they share cancels), and "
                  f"the share of those realizations where its value is below {ref}'s, with a 95 % Wilson "
                  "interval (ties are neither).", "",
                  f"| controller | metric | mean / {ref}'s | 95 % interval | share below {ref}'s | 95 % interval |",
                  "|---|---|---|---|---|---|"]
        for c in res.controllers[1:]:
            pr = res.summary[c]["paired"]
            for m in JOINT_METRICS:
                r = pr[m]
                lines.append(f"| {c} | {m} | {paired_cells(r)} |")
    for c in res.controllers:
        s = res.summary[c]
        lines += ["", f"## {c}", "", "| metric | unit | " + " | ".join(STATS) + " | worst realization |",
                  "|---|---|" + "---|" * len(STATS) + "---|"]
        for m in METRICS:
            st = s[m]
            lines.append(f"| {m} | {UNITS[m]} | " + " | ".join(fmt(st[k], _digits(m))
                                                                for k in STATS)
                         + f" | {', '.join(str(int(i)) for i in np.atleast_1d(st['worst_index']))} |")
        lines += ["", "95 % intervals of these estimates (the mean's from its standard error, the "
                  "percentiles' distribution-free from order statistics; \"..\" where too few "
                  "realizations bound that side):", "", "| metric | mean | p50 | p95 |", "|---|---|---|---|"]
        for m in METRICS:
            st = s[m]
            lines.append(f"| {m} | " + " | ".join(fmt_interval(st[f"{k}_ci"], _digits(m))
                                                  for k in ("mean", "p50", "p95")) + " |")
        sens = s["sensitivity"]["rms_e1_late"]
        ranked = sorted(((k, v) for k, v in sens.items()),
                        key=lambda kv: -max((abs(x) for x in np.atleast_1d(kv[1]) if x is not None), default=0))
        if ranked:
            lines += ["", f"Sensitivity of rms_e1_late (Spearman rank correlation, {_joints(res)}), "
                      "largest first:", "", "| parameter | rho |", "|---|---|"]
            for k, v in ranked:
                lines.append(f"| {k} | {fmt(v, 3)} |")
    lines += ["", f"Definition digest: config {manifest['config_sha256'][:12]}, distribution "
              f"{manifest['distribution_sha256'][:12]}, numerics {manifest['numerics']}, block {block}.", ""]
    return "\n".join(lines)


def _same_devices(res: SweepResult) -> str:
    """Where the batch shape moves the last bits: on what the regenerated run must run."""
    devices = (res.timing or {}).get("devices")
    platform = "host" if (res.numerics or "").startswith("cpu") else str(res.numerics)
    return f", on {int(devices)} {platform} device(s)" if devices else ", on the same device count"


def regenerate_command(res: SweepResult, trace_every: Optional[int] = None, block: Optional[int] = None) -> str:
    """The command that recomputes this sweep's files from its own config.toml and
    distribution.toml, bit for bit: the traces' decimation (``--trace-every``,
    ``--no-traces``) too.  The block size and device count change no bit under the
    sweep's numerics on an x86 CPU; with FMA contraction allowed (``--allow-fma``; on an
    ARM CPU always, where the command then names it though it changes nothing) or on GPUs
    they do, and the command names them (``block``; on CPU the device count of
    ``res.timing`` as ``--devices``, which sets host devices only: GPUs are chosen
    outside, e.g. ``CUDA_VISIBLE_DEVICES``, and summary.md names their count)."""
    opts = [f"--controller {','.join(res.controllers)}", f"--n {res.n}", f"--seed {res.seed}"]
    if fma_allowed(res.numerics):
        opts.append("--allow-fma")
    if not shape_independent(res.numerics):
        if block is not None:
            opts.append(f"--block {int(block)}")
        if (res.timing or {}).get("devices") and (res.numerics or "").startswith("cpu"):
            opts.append(f"--devices {int(res.timing['devices'])}")
    if not res.traces:
        opts.append("--no-traces")
    elif trace_every is not None:
        opts.append(f"--trace-every {int(trace_every)}")
    return "hydrojax sweep --config config.toml --distribution distribution.toml " + " ".join(opts) + " --out NEW_DIR"


def write_files(res: SweepResult, manifest: dict, block: int, trace_every: Optional[int] = None,
                marker: bool = True) -> list[Path]:
    """realizations.npz/.csv, summary.json/.md, config.toml, distribution.toml, traces.npz
    and sweep.json of a finished sweep into ``res.out``, each written atomically.  sweep.json,
    which marks the folder a finished sweep (``load_sweep``), comes last; ``marker`` False
    leaves it out (``write_marker``, after the plots).  Returns the paths written."""
    out = res.out
    arrays = realization_arrays(res)
    command = regenerate_command(res, trace_every, block)
    written = [io.save_npz(out / "realizations.npz", **arrays),
               io.atomic_write_text(out / "realizations.csv", csv_text(csv_columns(arrays))),
               io.save_json(out / "summary.json", {c: res.summary[c] for c in res.controllers}),
               io.atomic_write_text(out / "summary.md", summary_md(res, manifest, block, command)),
               io.atomic_write_text(out / "config.toml", res.config.to_result_toml()),
               io.atomic_write_text(out / "distribution.toml", res.distribution.to_toml())]
    if res.traces:
        written.append(io.save_npz(out / "traces.npz", **res.traces))
    if marker:
        written.append(write_marker(res, manifest, block, trace_every))
    return written


def write_marker(res: SweepResult, manifest: dict, block: int, trace_every: Optional[int] = None) -> Path:
    """DIR/sweep.json: what made the sweep (its manifest, pins, versions, command), written
    after every other file of it, so that a folder holding it holds the whole sweep."""
    pins = {str(i): {k: np.asarray(v).tolist() for k, v in row.items()} for i, row in sorted((res.pins or {}).items())}
    return io.save_json(res.out / "sweep.json", {
        "controllers": list(res.controllers), "n": res.n, "seed": res.seed, "distribution": res.distribution.name,
        "manifest": manifest, "pins": pins, "trace_every": None if not res.traces else trace_every,
        "versions": io.versions(), "command": regenerate_command(res, trace_every, block)})
