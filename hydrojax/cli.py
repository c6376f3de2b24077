"""The ``hydrojax`` command line: ``simulate``, ``compare`` (and ``sweep``, ``tune`` when installed).

    hydrojax compare                                   # the paper's comparison, Figures 2-10
    hydrojax simulate --controller C2 --duration 5 --out results/c2
    hydrojax simulate --config results/c2/config.toml --out results/c2-again   # the same run, bit for bit
    python -m hydrojax --help

Every option left out comes from the configuration: MODEL.md's defaults, then
the ``--config`` TOML file, then the options given (each maps onto a ``[sim]``
key through ``Config.with_sim``).  A written ``config.toml`` holds every
resolved value, the controller and the seed, so ``--config DIR/config.toml``
repeats that run exactly.

Exit status: 0 on success; 2 for a bad command line or configuration, an
``--out`` that is a file or not writable included (one line on stderr that names
the key or option and what is allowed, before anything is compiled); 1 for any
other failure (for example a disk that fills up); 130 on Ctrl-C; 141, silently, when
the reader of stdout went away (``hydrojax simulate ... | head -1``).

float64: the CLI always enables ``jax_enable_x64`` before it builds any array.
``--dtype float32`` then runs the whole closed loop with float32 parameters and
states (the records are float32); x64 only keeps host-side bookkeeping exact.

Plug-in subcommands
-------------------
Other modules add subcommands with one ``(module, function, name)`` entry in
``PLUGINS`` and no other change here.  ``build_parser`` imports each of them:

    hydrojax.sweep_cli.add_sweep_parser(subparsers)    ->  hydrojax sweep   (issue 3)
    tuning.cli.add_tune_parser(subparsers)             ->  hydrojax tune    (issue 4)

The contract for such a function ``add_X_parser(subparsers)``:

* it creates its parser with ``subparsers.add_parser(name, help=..., description=...)``
  and returns it;
* it sets its handler with ``parser.set_defaults(func=handler)``; ``handler(args)``
  returns the exit status (``None`` means 0);
* it may reuse ``add_sim_options(parser, names)`` for ``--config`` and the
  ``[sim]`` options, and ``config_from_args(args, defaults)`` to build the
  ``Config`` exactly as ``simulate`` and ``compare`` do; ``format_metrics_table``
  prints metrics the same way;
* for bad input it raises ``hydrojax.ConfigError`` (or ``CLIError``): ``main``
  prints the message on one line and exits with status 2;
* it writes results atomically (``hydrojax.io``) with the config and seed that
  made them.

A plug-in module that does not exist is skipped silently (its issue is not done
yet).  One that exists but fails to import, or lacks the function, still gets
its subcommand name; running it reports the import error and exits 1, while
every other subcommand keeps working.
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from pathlib import Path
from typing import Mapping, Optional, Sequence

from hydrojax import io

__all__ = ["main", "build_parser", "ArgumentParser", "add_sim_options", "config_from_args", "format_metrics_table",
           "paper_claim", "CLIError", "PLUGINS", "SIM_OPTIONS"]

PROG = "hydrojax"

# (module, function, subcommand): see "Plug-in subcommands" above.
PLUGINS = (
    ("hydrojax.sweep_cli", "add_sweep_parser", "sweep"),
    ("tuning.cli", "add_tune_parser", "tune"),
)

# The [sim] keys a subcommand may expose as options.
SIM_OPTIONS = ("controller", "duration", "dt", "seed", "noise", "record_every", "dtype")

COMPARE_RECORD_EVERY = 100  # compare's default decimation: 2,001 samples for 20 s at dt = 1e-4
CLAIM_MIN_DURATION = 4.0  # [s] the claim is about t >= 2 s and the second half: both past the start-up


class CLIError(Exception):
    """A bad command-line input detected by a handler: printed on one line, exit status 2."""


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


# ---------------------------------------------------------------------------
# options and configuration shared by subcommands


def add_sim_options(parser: argparse.ArgumentParser, names: Sequence[str] = SIM_OPTIONS,
                    required: Sequence[str] = ()) -> argparse.ArgumentParser:
    """Add ``--config`` and the ``[sim]`` options ``names`` to ``parser``.

    Every option defaults to ``None``, meaning "take it from the configuration";
    ``config_from_args`` applies only those given.
    """
    unknown = set(names) - set(SIM_OPTIONS)
    if unknown:
        raise ValueError(f"unknown [sim] option(s) {sorted(unknown)}; allowed: {SIM_OPTIONS}")
    parser.add_argument("--config", metavar="F.toml", type=Path, default=None,
                        help="TOML file with the sections of MODEL.md sec. 6 (over MODEL.md's defaults)")
    helps = {
        "controller": dict(choices=("C1", "C2", "C3"), help="controller (default: [sim] controller, C1)"),
        "duration": dict(type=float, metavar="S", help="simulated time [s] (default: [sim] duration, 20)"),
        "dt": dict(type=float, metavar="S", help="RK4 step [s] (default: [sim] dt, 1e-4)"),
        "seed": dict(type=int, metavar="N", help="seed of the measurement-noise draw (default: [sim] seed, 0)"),
        "noise": dict(action=argparse.BooleanOptionalAction,
                      help="measurement noise on or off (default: [sim] noise, on)"),
        "record_every": dict(type=int, metavar="K",
                             help="keep every K-th step in the trajectory (default: [sim] record_every, 1; "
                                  f"compare: {COMPARE_RECORD_EVERY})"),
        "dtype": dict(choices=("float64", "float32"), help="floating-point type of the run (default: float64)"),
    }
    # No range checks here: the config checks every value and names its [sim] key.
    for name in names:
        kw = dict(helps[name])
        flag = "--" + name.replace("_", "-")
        parser.add_argument(flag, dest=name, default=None, required=name in required, **kw)
    return parser


def config_from_args(args: argparse.Namespace, defaults: Optional[Mapping] = None):
    """The resolved ``Config``: MODEL.md's defaults, then ``defaults`` ([sim] values a
    subcommand prefers, used unless the config file sets them), then the
    ``--config`` file, then the ``[sim]`` options given on the command line.

    Raises ``hydrojax.ConfigError`` naming the key of any bad value.
    """
    import hydrojax as hj

    base = hj.default_config()
    if defaults:
        base = base.with_sim(**defaults)
    cfg = hj.load_config(getattr(args, "config", None), base=base)
    given = {k: getattr(args, k) for k in SIM_OPTIONS if getattr(args, k, None) is not None}
    return cfg.with_sim(**given) if given else cfg


# ---------------------------------------------------------------------------
# metrics tables

# metric key -> (label with unit, scale, format)
_ROWS = (
    ("rms_e1", "RMS e1, whole run [rad]", 1.0, "{:.3e}"),
    ("rms_e1_late", "RMS e1, second half [rad]", 1.0, "{:.3e}"),
    ("max_abs_e1_after_2s", "max abs e1, t >= 2 s [rad]", 1.0, "{:.3e}"),
    ("sat_fraction", "saturated share of steps [-]", 1.0, "{:.3f}"),
    ("max_abs_tau", "max abs tau [V]", 1.0, "{:.4g}"),
)


def format_metrics_table(metrics: Mapping[str, Mapping]) -> str:
    """A markdown table of metrics.json dicts, one column per controller (or run).

    Rows are per-joint metrics (one row per link) and the run's health:
    ``finite``, the chamber pressure range and the failure reason.
    """
    names = list(metrics)
    header = "| metric | link | " + " | ".join(names) + " |"
    lines = [header, "|---|---|" + "---:|" * len(names)]
    n = len(next(iter(metrics.values()))["rms_e1"]) if names else 0
    for key, label, scale, fmt in _ROWS:
        for j in range(n):
            cells = [fmt.format(scale * float(metrics[c][key][j])) for c in names]
            lines.append(f"| {label if j == 0 else ''} | {j + 1} | " + " | ".join(cells) + " |")
    lines.append("| finite | | " + " | ".join("yes" if metrics[c]["finite"] else "**no**" for c in names) + " |")
    for key, label in (("p_min", "min chamber pressure [MPa]"), ("p_max", "max chamber pressure [MPa]")):
        lines.append(f"| {label} | | " + " | ".join(f"{metrics[c][key] / 1e6:.4f}" for c in names) + " |")
    if any(metrics[c].get("fail_reason", "ok") != "ok" for c in names):
        lines.append("| failure | | " + " | ".join(
            f"{metrics[c]['fail_reason']} at t = {metrics[c]['fail_time']:.4g} s"
            if metrics[c].get("fail_reason", "ok") != "ok" else "" for c in names) + " |")
    return "\n".join(lines)


def paper_claim(metrics: Mapping[str, Mapping], Pr: float, Ps: float) -> tuple[bool, list[str]]:
    """Check MODEL.md sec. 5 on compare metrics: C1 < C2 < C3 on ``rms_e1_late`` and
    ``max_abs_e1_after_2s`` for every link, every run finite, pressures in [Pr, Ps].

    Returns (holds, the list of violations in words).
    """
    bad = []
    order = [c for c in ("C1", "C2", "C3") if c in metrics]
    for key in ("rms_e1_late", "max_abs_e1_after_2s"):
        for a, b in zip(order, order[1:]):
            for j, (va, vb) in enumerate(zip(metrics[a][key], metrics[b][key])):
                if not va < vb:
                    bad.append(f"{key} link {j + 1}: {a} {va:.3e} >= {b} {vb:.3e}")
    for c, m in metrics.items():
        if not m["finite"]:
            bad.append(f"{c} failed: {m.get('fail_reason')}")
        if m["p_min"] < Pr or m["p_max"] > Ps:
            bad.append(f"{c} pressures [{m['p_min']:.4g}, {m['p_max']:.4g}] Pa leave [Pr, Ps] = [{Pr:.4g}, {Ps:.4g}]")
    return not bad, bad


def _run_summary(cfg) -> str:
    s = cfg.sim
    return (f"duration {s['duration']:g} s, dt {s['dt']:g} s, noise {'on' if s['noise'] else 'off'}, "
            f"seed {s['seed']}, {s['dtype']}, record every {s['record_every']} step(s)")


_FOOTNOTE = ("e1 = q - q_d (true angle, not measured). 'second half': t >= duration/2; "
             "'t >= 2 s' falls back to the final state for runs shorter than 2 s.")


# ---------------------------------------------------------------------------
# handlers


def _simulate(args) -> int:
    import hydrojax as hj

    cfg = config_from_args(args)
    io.check_out_dir(args.out, command="simulate")
    res = hj.simulate(cfg, progress=not args.quiet)
    out = hj.write_result(res, args.out)
    print(f"{res.controller}: {_run_summary(cfg)}")
    print(format_metrics_table({res.controller: res.metrics}))
    print(_FOOTNOTE)
    print(f"wrote {out / 'trajectory.npz'}, {out / 'metrics.json'}, {out / 'config.toml'}")
    return 0


def _compare(args) -> int:
    import hydrojax as hj
    from hydrojax import plots

    cfg = config_from_args(args, defaults={"record_every": COMPARE_RECORD_EVERY})
    out = io.check_out_dir(args.out, command="compare")
    runs = hj.compare(cfg, progress=not args.quiet)
    from hydrojax.simulation import _write_run
    # An earlier comparison's files go before any of this one's is written (its metrics.md,
    # the mark of a finished comparison, first): stopped while writing its figures, a run
    # leaves part of one comparison and no metrics.md, never two comparisons' figures mixed.
    io.clear_outputs(out, "compare")
    for name, res in runs.items():
        _write_run(res, out / name)  # inside this comparison's own folder, checked above
    metrics = {name: res.metrics for name, res in runs.items()}
    table = format_metrics_table(metrics)
    holds, bad = paper_claim(metrics, float(cfg.plant["Pr"]), float(cfg.plant["Ps"]))
    if set(metrics) != {"C1", "C2", "C3"} or cfg.sim["duration"] < CLAIM_MIN_DURATION:
        claim = (f"The paper's claim (C1 < C2 < C3 after the transient) is not checked: it needs C1, C2 and C3 "
                 f"and a run of at least {CLAIM_MIN_DURATION:g} s.")
    elif holds:
        claim = ("The paper's claim holds: C1 < C2 < C3 on late RMS and max |e1| after 2 s, both links; "
                 "every run finite, pressures inside [Pr, Ps].")
    else:
        claim = "The paper's claim does NOT hold here:\n" + "\n".join(f"- {b}" for b in bad)
    io.save_json(out / "metrics.json", metrics)
    io.atomic_write_text(out / "config.toml", cfg.to_result_toml())
    figures = plots.paper_figures(runs, out)
    md = "\n\n".join([
        "# hydrojax compare: C1, C2, C3 on the paper's scenario (one noise draw)",
        _run_summary(cfg) + f" (hydrojax {hj.__version__})", table, _FOOTNOTE, claim,
        "Figures: " + ", ".join(p.name for p in figures)]) + "\n"
    io.atomic_write_text(out / "metrics.md", md)
    print(_run_summary(cfg))
    print(table)
    print(claim)
    print(f"wrote {out}/metrics.json, metrics.md, config.toml, C1/ C2/ C3/ and {len(figures)} figures")
    return 0


def _broken_plugin(command: str, module: str, err: BaseException):
    def handler(args) -> int:
        print(f"{PROG} {command}: unavailable, {module} failed to load: {type(err).__name__}: {err}",
              file=sys.stderr)
        return 1
    return handler


def _add_plugins(sub) -> None:
    for module, func, command in PLUGINS:
        try:
            mod = importlib.import_module(module)
            add = getattr(mod, func)
        except ModuleNotFoundError as err:
            if err.name is not None and (module == err.name or module.startswith(err.name + ".")):
                continue  # the plug-in is not written yet
            p = sub.add_parser(command, help=f"(unavailable: {module} failed to import)")
            p.set_defaults(func=_broken_plugin(command, module, err))
            continue
        except Exception as err:  # noqa: BLE001 - a broken plug-in must not take the CLI down
            p = sub.add_parser(command, help=f"(unavailable: {module} failed to import)")
            p.set_defaults(func=_broken_plugin(command, module, err))
            continue
        add(sub)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, reading ``--dt -1e-4`` as the value -1e-4 (then refused by the config).

    Python 3.11's argparse takes ``-1e-4`` for an option (only ``-1`` and ``-.5`` look like
    negative numbers to it) and answers "expected one argument", which hides the real
    problem; a negative number in exponent form now reaches the config's range check,
    which names the key.  Subparsers inherit the class.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse consults this (private) matcher; no public switch exists in 3.11
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog=PROG, description="Simulate a 2-DOF electro-hydraulic arm under the adaptive NN/ESO "
                               "controller of Yang & Shi (2025) and its two comparison controllers.",
        epilog="Every option left out comes from --config (or MODEL.md's defaults). "
               "Exit status 2 means a bad option or configuration value.")
    from hydrojax import __version__
    parser.add_argument("--version", action="version", version=f"hydrojax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("simulate", help="one controller, one realization: trajectory.npz, metrics.json, config.toml",
                       description="Simulate one controller on the configured scenario and write "
                                   "OUT/trajectory.npz, OUT/metrics.json and OUT/config.toml "
                                   "(which repeats the run exactly).")
    add_sim_options(p)
    p.add_argument("--out", metavar="DIR", type=io.folder_arg, required=True, help="output folder")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("compare", help="C1, C2, C3 on one noise draw: metrics and the paper's Figures 2-10",
                       description="Run C1, C2 and C3 on the same scenario and noise draw; write "
                                   "OUT/metrics.json (keyed by controller), OUT/metrics.md, OUT/config.toml, "
                                   "each run in OUT/C1 ... OUT/C3, and the paper's Figures 2-10 as PNG. "
                                   f"Records every {COMPARE_RECORD_EVERY} steps unless the config or "
                                   "--record-every says otherwise.")
    add_sim_options(p, ("duration", "dt", "seed", "noise", "record_every", "dtype"))
    p.add_argument("--out", metavar="DIR", type=io.folder_arg, default=Path("results/compare"),
                   help="output folder (default: results/compare)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_compare)

    _add_plugins(sub)
    return parser


def _exit_now(status: int, message: str) -> None:
    """Print ``message`` and end the process without the interpreter's shutdown.

    A Ctrl-C can land while XLA's threads still run a dispatched computation (a sweep
    re-simulating its traced realizations, a tuning step); tearing the interpreter
    down under them crashed the process (exit 139, a segfault, or a glibc heap abort)
    instead of exiting 130.  Every result file is written to a temporary name and
    renamed, so nothing half-written is left under its final name.
    """
    sys.stderr.write(message)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


# 128 + SIGPIPE: what a shell reports for a tool the closed pipe killed (`yes | head`).
BROKEN_PIPE_STATUS = 141


def _reader_left(argv) -> None:
    """End quietly after the reader of stdout went away (``hydrojax simulate | head -1``).

    Python ignores SIGPIPE, so a write to a pipe whose reader exited raises
    ``BrokenPipeError``, and nobody is left to read a message about it (every result
    file was written, atomically, before).  What is still buffered would fail again in
    the interpreter's final flush ("Exception ignored ... BrokenPipeError", status 120),
    so the process's stdout is pointed at /dev/null first, as Python's documentation
    of SIGPIPE advises.
    """
    if argv is None:  # the process itself; an embedding caller keeps its stdout
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):  # no file descriptor behind sys.stdout
            pass
    raise SystemExit(BROKEN_PIPE_STATUS)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns 0 on success, raises ``SystemExit`` otherwise.

    ``argv`` defaults to ``sys.argv[1:]``.  Bad input exits with status 2 and a
    one-line message on stderr (argparse's convention, kept for config errors).
    """
    _enable_x64()
    import hydrojax as hj

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
        sys.stdout.flush()  # a reader that left is seen here, not in the interpreter's shutdown
    except (hj.ConfigError, CLIError) as err:
        parser.exit(2, f"{PROG} {args.command}: error: {err}\n")
    except KeyboardInterrupt:
        if argv is None:  # the process itself (the script, python -m hydrojax)
            _exit_now(130, f"\n{PROG} {args.command}: interrupted\n")  # off a progress bar's line
        parser.exit(130, f"\n{PROG} {args.command}: interrupted\n")
    except BrokenPipeError:
        _reader_left(argv)
    except OSError as err:
        parser.exit(1, f"{PROG} {args.command}: error: {err}\n")
    status = 0 if status is None else int(status)
    if status:
        raise SystemExit(status)
    return 0


if __name__ == "__main__":  # pragma: no cover
    main()
