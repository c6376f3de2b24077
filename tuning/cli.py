"""``hydrojax tune``: gradient-based gain tuning from the command line.

    hydrojax tune --quick --out runs/quick                  # a few minutes: short horizon, small batch
    hydrojax tune --out runs/default                        # the default run (tuning/configs/default.toml)
    hydrojax tune --config hydrojax/data/cheap_encoder.toml --tuning tuning/configs/cheap_encoder.toml --out runs/cheap
    hydrojax tune --tuning my_tuning.toml --iterations 100 --batch 16 --out runs/mine
    hydrojax tune ... --out runs/mine --resume              # continue from runs/mine/checkpoint.npz

Layers, each over the previous: ``tuning.config.DEFAULTS``; the ``--quick``
preset (``tuning/configs/quick.toml``); the ``--tuning`` file; the options
``--iterations --batch --duration --seed --controller``.  ``--config`` is the
simulation config (MODEL.md sec. 6) whose scenario is tuned; its [sim] dt
and dtype apply, its [sim] noise only where the distribution's ``[noise]
enabled`` is unset (``robustness`` sets it on), its [sim] duration never (the
tuning horizon is ``[tuning] duration``).

Registered into ``hydrojax`` by ``add_tune_parser(subparsers)``; also runs as
``python -m tuning.cli``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

from hydrojax import io
from hydrojax.host import device_count

__all__ = ["add_tune_parser", "handler", "main"]


def add_tune_parser(subparsers) -> argparse.ArgumentParser:
    from .config import DEFAULTS
    d = DEFAULTS["tuning"]
    p = subparsers.add_parser(
        "tune", help="tune controller gains by the gradient through whole trajectories",
        description="Tune a controller's gains by gradient descent (optax) through whole closed-loop "
                    "trajectories over a batch of Monte Carlo realizations; validate on other realizations; "
                    "compare with the Table 2 gains and equal-budget random search / CEM on held-out "
                    "realizations. Writes OUT/tuned_gains.toml, history.csv, report.md and plots.")
    p.add_argument("--config", metavar="F.toml", type=Path, default=None,
                   help="simulation config (MODEL.md sec. 6) whose scenario is tuned; its [sim] dt and dtype apply, "
                        "[sim] noise only where the distribution's [noise] enabled is unset (robustness sets "
                        "it on), [sim] duration never (the horizons are the tuning config's)")
    p.add_argument("--tuning", metavar="F.toml", type=Path, default=None,
                   help="tuning config ([tuning] [objective] [bounds] [optimizer] [validation] [evaluation] "
                        "[baseline]; see tuning/config.py)")
    p.add_argument("--iterations", type=int, metavar="N", default=None,
                   help=f"gradient iterations ([tuning] iterations; default {d['iterations']}; "
                        "0 trains nothing: the starting gains are validated and evaluated as the result)")
    p.add_argument("--batch", type=int, metavar="N", default=None,
                   help=f"training realizations per iteration ([tuning] batch; default {d['batch']})")
    p.add_argument("--duration", type=float, metavar="S", default=None,
                   help=f"training horizon [s] ([tuning] duration; default {d['duration']:g})")
    p.add_argument("--seed", type=int, metavar="N", default=None,
                   help="[tuning] seed, from which every realization stream's seed derives (0 <= N < 2^31 - 300008)")
    p.add_argument("--controller", choices=("C1", "C2", "C3"), default=None,
                   help=f"controller to tune ([tuning] controller; default {d['controller']})")
    p.add_argument("--quick", action="store_true", help="the quick preset (minutes; short horizon, small batch)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    p.add_argument("--out", metavar="DIR", type=io.folder_arg, required=True, help="output folder")
    p.add_argument("--devices", type=device_count, metavar="N", default=None,
                   help="CPU host devices the batches are split over (default: one per core; GPUs are used as "
                        "they are)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=handler)
    return p


def _log(msg: str) -> None:
    print(f"hydrojax tune: {msg}", file=sys.stderr, flush=True)


def handler(args) -> int:
    from hydrojax.host import configure_host

    # Before JAX starts its backend: one host device per core, so training,
    # validation and held-out batches run on both cores (as `hydrojax sweep` does).
    configure_host(devices=args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    import hydrojax as hj

    from .config import load_tuning
    from .run import command_line, tune

    over = {"tuning": {k: v for k, v in (("iterations", args.iterations), ("batch", args.batch),
                                          ("duration", args.duration), ("seed", args.seed),
                                          ("controller", args.controller)) if v is not None}}
    tcfg = load_tuning(args.tuning, overrides=over if over["tuning"] else None,
                       preset="quick" if args.quick else None)
    cfg = hj.load_config(args.config)
    if args.resume and not (Path(args.out) / "checkpoint.npz").is_file():
        _log(f"--resume: no checkpoint in {args.out}; starting from the beginning")
    summary = tune(cfg, tcfg, args.out, resume=args.resume, progress=not args.quiet, log=_log,
                   command=command_line())
    st = summary["heldout"]
    if st:
        start = summary["start_gains"]
        b = st[start]["rms_e1_late"]["mean"]
        t = st["tuned (gradient)"]["rms_e1_late"]["mean"]
        _log(f"held-out mean rms_e1_late per joint: {start} " + ", ".join(f"{x:.3e}" for x in b) +
             "; tuned " + ", ".join(f"{x:.3e}" for x in t))
    _log(f"report: {Path(args.out) / 'report.md'}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    from hydrojax.cli import ArgumentParser
    parser = ArgumentParser(prog="hydrojax")
    sub = parser.add_subparsers(dest="command", required=True)
    add_tune_parser(sub)
    args = parser.parse_args(["tune", *(sys.argv[1:] if argv is None else argv)])
    from hydrojax.cli import _exit_now, _reader_left
    from hydrojax.config import ConfigError
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # as hydrojax.cli.main: a reader that left is seen here
        return status
    except ConfigError as err:
        parser.exit(2, f"hydrojax tune: error: {err}\n")
    except KeyboardInterrupt:  # as hydrojax.cli.main: the process itself ends at once
        if argv is None:
            _exit_now(130, "\nhydrojax tune: interrupted\n")  # off a progress bar's line
        parser.exit(130, "\nhydrojax tune: interrupted\n")
    except BrokenPipeError:
        _reader_left(argv)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
