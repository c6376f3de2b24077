"""Two held-out sweeps of the same realizations, side by side: what a change of
precision (``[evaluation] dtype``) or of anything else did to every gain set.

    python -m tuning.compare RUN_F64/heldout.npz RUN_F32/heldout.npz

Both files are ``hydrojax tune``'s ``heldout.npz`` (``<gainset>_<metric>`` arrays and
``capacity_ratio``) of the same realizations (same seed and distribution).  Per gain
set it reports how many realizations changed their failed or lost flag or their failure
reason, and the relative deviation of ``rms_e1_late`` per joint (median, p95, worst) over
the realizations neither run failed, within and beyond the force capacity (a joint's
ratio > 1: the late error there is chaotic, see the README), with the relative change
of the means.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Mapping

import numpy as np

from hydrojax.capacity import beyond_capacity

__all__ = ["compare_heldout", "format_comparison", "main"]

_FLAGS = ("failed", "lost", "fail_reason")


def _gainsets(z: Mapping[str, np.ndarray]) -> list[str]:
    return sorted(k[: -len("_rms_e1_late")] for k in z if k.endswith("_rms_e1_late"))


def compare_heldout(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> dict:
    """``{gainset: {...}}`` comparing sweep ``b`` with sweep ``a`` (the reference); see the module docstring.

    Per gain set: ``<flag>_changed`` (count, for failed, lost, fail_reason); and for
    ``within`` / ``beyond`` capacity (realizations that neither run failed): ``n``,
    ``median``, ``p95``, ``worst`` of |b / a - 1| per joint and ``mean_change`` = mean(b) /
    mean(a) - 1 per joint (NaN where none)."""
    sets = _gainsets(a)
    if sets != _gainsets(b):
        raise ValueError(f"the sweeps hold different gain sets: {sets} against {_gainsets(b)}")
    if not np.array_equal(np.asarray(a["capacity_ratio"]), np.asarray(b["capacity_ratio"]), equal_nan=True):
        raise ValueError("the sweeps' capacity ratios differ: not the same realizations")
    # the sweep's and the held-out table's rule: a NaN ratio is not known to be within
    beyond = beyond_capacity(a["capacity_ratio"])
    out = {}
    for g in sets:
        row = {f"{f}_changed": int(np.sum(np.asarray(a[f"{g}_{f}"]) != np.asarray(b[f"{g}_{f}"]))) for f in _FLAGS}
        ok = ~np.asarray(a[f"{g}_failed"], bool) & ~np.asarray(b[f"{g}_failed"], bool)
        ra = np.asarray(a[f"{g}_rms_e1_late"], np.float64)
        rb = np.asarray(b[f"{g}_rms_e1_late"], np.float64)
        for name, sel in (("within", ok & ~beyond), ("beyond", ok & beyond)):
            x, y = ra[sel], rb[sel]
            if x.shape[0] == 0:
                nan = [float("nan")] * ra.shape[1]
                row[name] = {"n": 0, "median": nan, "p95": nan, "worst": nan, "mean_change": nan}
                continue
            dev = np.abs(y / x - 1.0)
            row[name] = {"n": int(sel.sum()), "median": np.median(dev, 0).tolist(),
                         "p95": np.percentile(dev, 95, axis=0).tolist(), "worst": dev.max(0).tolist(),
                         "mean_change": (y.mean(0) / x.mean(0) - 1.0).tolist()}
        out[g] = row
    return out


def format_comparison(cmp: Mapping[str, Mapping]) -> str:
    """A markdown table of ``compare_heldout``'s result (relative values in %)."""
    def pct(v):
        return ", ".join(f"{100 * x:.3g}" for x in v)

    lines = ["| gain set | capacity | n | flags changed (failed, lost, reason) | median % | p95 % | worst % "
             "| mean change % |", "|---|---|---|---|---|---|---|---|"]
    for g, row in cmp.items():
        flags = ", ".join(str(row[f"{f}_changed"]) for f in _FLAGS)
        for name in ("within", "beyond"):
            r = row[name]
            lines.append(f"| {g} | {name} | {r['n']} | {flags} | {pct(r['median'])} | {pct(r['p95'])} "
                         f"| {pct(r['worst'])} | {pct(r['mean_change'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tuning.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("reference", help="heldout.npz of the reference run (e.g. [evaluation] dtype = \"float64\")")
    ap.add_argument("other", help="heldout.npz of the same realizations in the other run")
    ap.add_argument("--json", action="store_true", help="print the comparison as JSON instead of a table")
    args = ap.parse_args(argv)
    try:
        with np.load(args.reference) as a, np.load(args.other) as b:
            cmp = compare_heldout(dict(a), dict(b))
    except (OSError, ValueError, KeyError) as exc:
        print(f"python -m tuning.compare: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(cmp, indent=1) if args.json else format_comparison(cmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
