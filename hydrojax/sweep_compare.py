"""Two sweeps of the same realizations, paired: what a change of gains (or of anything
else the draws do not depend on) did, realization by realization.

    hydrojax sweep --seed 5 --n 512 --duration 20 --out A
    hydrojax sweep --config tuned_gains.toml --seed 5 --n 512 --duration 20 --out B
    python -m hydrojax.sweep_compare A B            # B against A, per controller both ran

The same seed, distribution and size give the same realizations (the same draws and
sensor-noise sequences: realization i depends only on (seed, i)), so the comparison is
paired, as ``summary.json``'s ``paired`` entry compares controllers within one sweep
(``sweep_summary.paired``): on the realizations neither sweep failed, B's mean over A's
with a 95 % paired bootstrap interval and the share of realizations where B is below A.
Sweeps whose draws differ (another seed, distribution, size or nominal plant) or whose
horizon or step differ are refused, naming what differs.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .sweep_store import SweepError
from .sweep_summary import JOINT_METRICS, SweepResult, paired, paired_cells

__all__ = ["compare_sweeps", "format_comparison", "main"]


def _load(x) -> SweepResult:
    if isinstance(x, SweepResult):
        return x
    from pathlib import Path

    from .montecarlo import load_sweep
    if not (Path(x) / "sweep.json").is_file():
        raise SweepError(f"{x} is not a finished sweep (no sweep.json; `hydrojax sweep --out {x}` writes one)")
    return load_sweep(x)


def _check_same_realizations(a: SweepResult, b: SweepResult) -> None:
    """SweepError naming every difference that makes them other realizations."""
    diff = [f"{what} ({va} against {vb})"
            for what, va, vb in (("seed", a.seed, b.seed), ("n", a.n, b.n),
                                 ("[sim] duration", a.config.sim["duration"], b.config.sim["duration"]),
                                 ("[sim] dt", a.config.sim["dt"], b.config.sim["dt"]),
                                 ("distribution", a.distribution.digest()[:12], b.distribution.digest()[:12]))
            if va != vb]
    if diff:
        raise SweepError(f"the sweeps differ in {'; '.join(diff)}: not the same realizations")
    drawn = [k for k in a.params
             if not np.array_equal(np.asarray(a.params[k]), np.asarray(b.params[k]), equal_nan=True)]
    if drawn:
        raise SweepError(f"the sweeps drew other values of {', '.join(drawn)} (another nominal plant or pinned "
                         "values): not the same realizations")


def compare_sweeps(a, b) -> dict:
    """``{controller: {...}}`` comparing sweep ``b`` with sweep ``a`` (each a folder or a
    ``SweepResult``) for every controller both ran: ``sweep_summary.paired``'s entry (``n``,
    and per per-joint metric ``ratio`` = B's mean over A's, ``ratio_ci``, ``lower_share``,
    ``lower_share_ci``, ``equal_share``) with ``n_failed`` = [A's, B's].  Raises SweepError
    if the two are not sweeps of the same realizations or share no controller."""
    ra, rb = _load(a), _load(b)
    _check_same_realizations(ra, rb)
    both = [c for c in ra.controllers if c in rb.controllers]
    if not both:
        raise SweepError(f"the sweeps share no controller ({', '.join(ra.controllers)} against "
                         f"{', '.join(rb.controllers)})")
    out = {}
    for c in both:
        row = paired({"A": ra.metrics[c], "B": rb.metrics[c]}, {"A": ra.finite[c], "B": rb.finite[c]}, ("A", "B"))["B"]
        del row["reference"]
        out[c] = {**row, "n_failed": [int(np.sum(~np.asarray(r.finite[c], bool))) for r in (ra, rb)]}
    return out


def format_comparison(cmp: dict, a: str = "A", b: str = "B") -> str:
    """A markdown table of ``compare_sweeps``'s result, sweep ``b`` (B) against ``a`` (A)."""
    lines = [f"B = {b} against A = {a}, on the realizations neither failed (paired: the same draws and noise; "
             "95 % intervals: paired bootstrap for the ratio, Wilson for the share).", "",
             "| controller | n | failed (A, B) | metric | mean / A's | 95 % interval | share below A's "
             "| 95 % interval |", "|---|---|---|---|---|---|---|---|"]
    for c, row in cmp.items():
        for m in JOINT_METRICS:
            lines.append(f"| {c} | {row['n']} | {row['n_failed'][0]}, {row['n_failed'][1]} | {m} | "
                         f"{paired_cells(row[m])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hydrojax.sweep_compare", description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="the reference sweep's folder (hydrojax sweep --out A)")
    parser.add_argument("b", help="the compared sweep's folder, of the same realizations")
    parser.add_argument("--json", action="store_true", help="print the comparison as JSON")
    args = parser.parse_args(argv)
    try:
        cmp = compare_sweeps(args.a, args.b)
    except SweepError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(cmp, indent=1, allow_nan=False) if args.json else format_comparison(cmp, args.a, args.b))
    return 0


if __name__ == "__main__":
    sys.exit(main())
