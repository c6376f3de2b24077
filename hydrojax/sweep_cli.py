"""``hydrojax sweep``: the command line of ``hydrojax.montecarlo.sweep``.

Registered into ``hydrojax`` by ``add_sweep_parser(subparsers)``; also runs as
``python -m hydrojax.montecarlo sweep ...``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import io
from .host import AUTO_DETECTED, configure_host, device_count
from .montecarlo import DEFAULT_BLOCK, TRACE_EVERY, SweepError, sweep
from .sweep_summary import RATIO_PIVOTS, fmt, fmt_interval

__all__ = ["add_sweep_parser", "sweep_command", "main"]


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``hydrojax sweep`` on an argparse subparsers object (handler in ``func``)."""
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo robustness sweep over perturbed plants",
        description="Run controllers on n realizations of a perturbed plant (common random numbers) and "
                    "write per-realization metrics, statistics, failure rates and plots to --out. "
                    "Run the same command again to resume an interrupted sweep.")
    p.add_argument("--controller", metavar="C1,C2,...", default="C1",
                   help="controllers, comma separated, e.g. C1,C2,C3 (default C1)")
    p.add_argument("--n", metavar="N", type=int, default=4096, help="number of realizations (default 4096)")
    p.add_argument("--distribution", metavar="NAME|F.toml", default="robustness",
                   help="packaged distribution name or TOML file (default robustness)")
    p.add_argument("--config", metavar="F.toml", default=None,
                   help="config TOML (default: MODEL.md's paper scenario)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="simulated time [s] (default: the config's)")
    p.add_argument("--seed", metavar="N", type=int, default=None, help="sweep seed (default: the config's [sim] seed)")
    p.add_argument("--dtype", choices=("float32", "float64"), default=None, help="floating-point type (default: the config's, float64)")
    p.add_argument("--block", metavar="N", type=int, default=DEFAULT_BLOCK,
                   help=f"realizations per block over all devices (default {DEFAULT_BLOCK}; results do not depend on it)")
    p.add_argument("--out", metavar="DIR", type=io.folder_arg, required=True,
                   help="output directory (resumes the sweep stored there)")
    p.add_argument("--trace-every", metavar="K", type=int, default=None,
                   help="steps per record of the re-simulated worst/median/failed trajectories "
                        f"(default {TRACE_EVERY}, fewer for short runs)")
    p.add_argument("--no-traces", action="store_true", help="skip the re-simulated trajectories")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--overwrite", action="store_true", help="discard blocks of a different sweep in --out")
    p.add_argument("--devices", metavar="N", type=device_count, default=None,
                   help="host (CPU) devices when XLA_FLAGS does not set them (default: one per core, os.cpu_count())")
    p.add_argument("--allow-fma", action="store_true",
                   help="let XLA:CPU contract multiply-adds (FMA): results then depend on the block size in the last bits")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("several hosts (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help=f"call jax.distributed.initialize() with auto-detected settings ({AUTO_DETECTED}); "
                        "--coordinator/--num-processes/--process-id then override what it detects")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="HOST:PORT of process 0 (needs --num-processes and --process-id)")
    g.add_argument("--num-processes", metavar="P", type=int, default=None,
                   help="number of processes P (>= 1), one per host")
    g.add_argument("--process-id", metavar="I", type=int, default=None,
                   help="this process's index, 0 <= I < P (0 writes --out)")
    p.set_defaults(func=sweep_command)
    return p


def _error(msg) -> int:
    print(f"hydrojax sweep: error: {' '.join(str(msg).split())}", file=sys.stderr)
    return 2


def sweep_command(args) -> int:
    """Handler of ``hydrojax sweep``: returns the exit code.

    The options montecarlo.sweep does not see (--trace-every's range, the several-hosts
    options) are checked first, before JAX starts anything; on a resume on another device
    count the stored block size is adopted where the stored sweep was asked for with this
    --block (``sweep_store.resume_block``).
    """
    from .config import ConfigError
    from .host import DistributedError, distributed_options, start_distributed
    try:
        if args.trace_every is not None and args.trace_every < 1:
            raise ConfigError(f"--trace-every {args.trace_every}: expected a whole number >= 1 (steps per record "
                              "of the re-simulated trajectories)")
        dist_kw = distributed_options(args.distributed, args.coordinator, args.num_processes, args.process_id)
    except ConfigError as exc:
        return _error(exc)
    configure_host(devices=args.devices, allow_fma=args.allow_fma)
    import jax
    jax.config.update("jax_enable_x64", True)
    if dist_kw is not None:
        try:
            start_distributed(dist_kw)
        except DistributedError as exc:
            return _error(exc)
    is_main = jax.process_index() == 0
    bdir = Path(args.out) / "blocks"
    block = args.block
    if not args.overwrite:
        from . import sweep_store
        note = ""
        if is_main:
            block, note = sweep_store.resume_block(bdir, args.n, args.block, len(jax.devices()))
        if jax.process_count() > 1:  # every process runs process 0's block size
            import numpy as np
            from jax.experimental import multihost_utils
            block = int(np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(block, np.int64))))
        if note and not args.quiet:
            print(f"hydrojax sweep: {note}", file=sys.stderr)
    recorded = []

    def after_block(j):  # once a block of this sweep is stored, note the --block it was asked for
        if is_main and not recorded:
            recorded.append(j)
            from . import sweep_store
            sweep_store.record_request(bdir, args.block)

    try:
        res = sweep(config=args.config, distribution=args.distribution, controllers=args.controller,
                    n=args.n, seed=args.seed, block=block, out=args.out, duration=args.duration,
                    dtype=args.dtype, progress=not args.quiet, traces=not args.no_traces,
                    trace_every=args.trace_every, plots=not args.no_plots, overwrite=args.overwrite,
                    after_block=after_block)
    except (ConfigError, SweepError) as exc:
        return _error(exc)
    if res is not None and not args.quiet:
        for c in res.controllers:
            s = res.summary[c]
            line = (f"{c}: rms_e1_late p50 {fmt(s['rms_e1_late']['p50'])} p95 {fmt(s['rms_e1_late']['p95'])} "
                    f"rad, failure rate {s['failure_rate']:.4g}")
            if "paired" in s:  # the comparison on common random numbers, which the separate statistics blur
                r, ref = s["paired"]["rms_e1_late"], s["paired"]["reference"]
                line += (f"; mean / {ref}'s {fmt(r['ratio'], 3, RATIO_PIVOTS)} "
                         f"(95 % {fmt_interval(r['ratio_ci'], 3, RATIO_PIVOTS)}) "
                         f"on the {s['paired']['n']} realizations all kept healthy")
            print(line)
        print(f"wrote {args.out}/summary.md")
    return 0


def main(argv=None) -> int:
    """``python -m hydrojax.montecarlo sweep ...`` (the same command as ``hydrojax sweep``)."""
    from .cli import ArgumentParser
    parser = ArgumentParser(prog="python -m hydrojax.montecarlo")
    sub = parser.add_subparsers(dest="command", required=True)
    add_sweep_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)
