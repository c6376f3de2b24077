"""``hydrojax sweep``: the command line of ``hydrojax.montecarlo.sweep``.

Registered into ``hydrojax`` by ``add_sweep_parser(subparsers)``; also runs as
``python -m hydrojax.montecarlo sweep ...``.
"""
from __future__ import annotations

import argparse
import sys

from .host import configure_host, device_count
from .montecarlo import DEFAULT_BLOCK, TRACE_EVERY, SweepError, sweep
from .sweep_summary import fmt

__all__ = ["add_sweep_parser", "sweep_command", "main"]


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``hydrojax sweep`` on an argparse subparsers object (handler in ``func``)."""
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo robustness sweep over perturbed plants",
        description="Run controllers on n realizations of a perturbed plant (common random numbers) and "
                    "write per-realization metrics, statistics, failure rates and plots to --out. "
                    "Run the same command again to resume an interrupted sweep.")
    p.add_argument("--controller", default="C1", help="controllers, comma separated, e.g. C1,C2,C3 (default C1)")
    p.add_argument("--n", type=int, default=4096, help="number of realizations (default 4096)")
    p.add_argument("--distribution", default="robustness",
                   help="packaged distribution name or TOML file (default robustness)")
    p.add_argument("--config", default=None, help="config TOML (default: MODEL.md's paper scenario)")
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: the config's)")
    p.add_argument("--seed", type=int, default=None, help="sweep seed (default: the config's [sim] seed)")
    p.add_argument("--dtype", choices=("float32", "float64"), default=None, help="floating-point type (default: the config's, float64)")
    p.add_argument("--block", type=int, default=DEFAULT_BLOCK,
                   help=f"realizations per block over all devices (default {DEFAULT_BLOCK}; results do not depend on it)")
    p.add_argument("--out", required=True, help="output directory (resumes the sweep stored there)")
    p.add_argument("--trace-every", type=int, default=None,
                   help="steps per record of the re-simulated worst/median/failed trajectories "
                        f"(default {TRACE_EVERY}, fewer for short runs)")
    p.add_argument("--no-traces", action="store_true", help="skip the re-simulated trajectories")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--overwrite", action="store_true", help="discard blocks of a different sweep in --out")
    p.add_argument("--devices", type=device_count, default=None,
                   help="host (CPU) devices when XLA_FLAGS does not set them (default: os.cpu_count())")
    p.add_argument("--allow-fma", action="store_true",
                   help="let XLA:CPU contract multiply-adds (FMA): results then depend on the block size in the last bits")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("several hosts (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() with auto-detected settings (SLURM, TPU pods)")
    g.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
    g.add_argument("--num-processes", type=int, default=None)
    g.add_argument("--process-id", type=int, default=None)
    p.set_defaults(func=sweep_command)
    return p


def sweep_command(args) -> int:
    """Handler of ``hydrojax sweep``: returns the exit code."""
    configure_host(devices=args.devices, allow_fma=args.allow_fma)
    import jax
    jax.config.update("jax_enable_x64", True)
    if args.distributed or args.coordinator:
        try:  # CPU processes need a collectives backend (GPUs and TPUs bring their own)
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        except Exception:
            pass
        kw = {}
        if args.coordinator:
            kw = dict(coordinator_address=args.coordinator, num_processes=args.num_processes,
                      process_id=args.process_id)
        jax.distributed.initialize(**kw)
    from .config import ConfigError
    try:
        res = sweep(config=args.config, distribution=args.distribution, controllers=args.controller,
                    n=args.n, seed=args.seed, block=args.block, out=args.out, duration=args.duration,
                    dtype=args.dtype, progress=not args.quiet, traces=not args.no_traces,
                    trace_every=args.trace_every, plots=not args.no_plots, overwrite=args.overwrite)
    except (ConfigError, SweepError) as exc:
        print(f"hydrojax sweep: error: {exc}", file=sys.stderr)
        return 2
    if res is not None and not args.quiet:
        for c in res.controllers:
            s = res.summary[c]
            print(f"{c}: rms_e1_late p50 {fmt(s['rms_e1_late']['p50'])} p95 {fmt(s['rms_e1_late']['p95'])} "
                  f"rad, failure rate {s['failure_rate']:.4g}")
        print(f"wrote {args.out}/summary.md")
    return 0


def main(argv=None) -> int:
    """``python -m hydrojax.montecarlo sweep ...`` (the same command as ``hydrojax sweep``)."""
    parser = argparse.ArgumentParser(prog="python -m hydrojax.montecarlo")
    sub = parser.add_subparsers(dest="command", required=True)
    add_sweep_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)
