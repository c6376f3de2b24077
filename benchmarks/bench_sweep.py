"""Throughput of the Monte Carlo sweep engine against the numba baseline (a benchmark, not a test).

Prints realization-steps per second of the C1 closed loop (robustness
distribution, sensor noise on) by dtype, device count and block size, the
numba baseline (``benchmarks/numba_baseline.py``, ``prange`` over
realizations) with 1 and 2 threads in the same run, the ratio JAX / numba
at the same number of cores, and the deviation of float32 metrics from
float64 on the same realizations.

    python benchmarks/bench_sweep.py                      # default: 2000 steps, a few minutes
    python benchmarks/bench_sweep.py --steps 500 --blocks 64,256 --devices 1,2   # quick check
    python benchmarks/bench_sweep.py --steps 20000 --blocks 256,1024 --reps 2    # longer, steadier
    python benchmarks/bench_sweep.py --devices 2 --processes 2 --dtypes float64  # 2 host devices vs 2 processes

Each device count runs in its own subprocess, because the host device count
(``XLA_FLAGS=--xla_force_host_platform_device_count``) must be set before
JAX starts.  Timings exclude compilation (reported separately) and include
everything else a sweep does per block (drawing, transfers, metrics).  Each row,
JAX's and numba's alike, is the best of ``--trials`` measurements (default 2);
numba is measured before and after the JAX runs, and the ratios are to the faster.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def worker(args) -> None:
    """Runs inside a subprocess whose XLA_FLAGS fix the device count; with --nproc P > 1,
    one of P such processes joined by jax.distributed (rank --rank; rank 0 writes --json)."""
    from hydrojax import host, montecarlo as mc
    host.configure_host(devices=args.ndev, allow_fma=args.allow_fma)
    import jax
    jax.config.update("jax_enable_x64", True)
    if args.nproc > 1:
        host.start_distributed(dict(coordinator_address=args.coordinator, num_processes=args.nproc,
                                    process_id=args.rank))
    import numpy as np

    duration = args.steps * 1e-4
    rows, metrics = [], {}
    for dtype in args.dtypes.split(","):
        for block in [int(b) for b in args.blocks.split(",")]:
            # best of --trials runs, as numba_rates takes for the baseline: on a shared
            # machine a single run measures its neighbours as much as the code.  The first
            # run compiles; the others reuse what it compiled (their compile_s is ~0).
            runs = [mc.sweep(controllers="C1", n=block * args.reps, block=block, duration=duration, dtype=dtype,
                             seed=args.seed, traces=False, plots=False) for _ in range(max(1, args.trials))]
            if runs[0] is None:  # a rank > 0 of several processes: rank 0 reports
                continue
            r, t = runs[0], dict(runs[0].timing)
            t["run_s"] = min(x.timing["run_s"] for x in runs)
            rows.append({"dtype": dtype, "devices": t["devices"], "processes": args.nproc, "block": t["block"],
                         "compile_s": t["compile_s"], "run_s": t["run_s"],
                         "rate": t["realization_steps"] / max(t["run_s"], 1e-9),
                         "failure_rate": r.summary["C1"]["failure_rate"]})
            print(f"  [{t['devices']} device(s)] {dtype} block {block}: {rows[-1]['rate']:.3g} realization-steps/s "
                  f"(compile {t['compile_s']:.1f} s)", file=sys.stderr, flush=True)
            if block == int(args.blocks.split(",")[0]):
                metrics[dtype] = {m: np.asarray(r.metrics["C1"][m]).tolist() for m in mc.METRICS}
    out = {"rows": rows, "metrics": metrics, "numerics": host.numerics(),
           "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}
    if jax.process_index() == 0:
        Path(args.json).write_text(json.dumps(out))


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def numba_rates(steps: int, n_real: int, threads=(1, 2), trials: int = 2) -> dict:
    import numba
    # the baseline must run MODEL.md's defaults, as the JAX sweep does: not a variant case
    # that HYDROJAX_BASELINE_CONFIG (the references' generator) may name
    os.environ.pop("HYDROJAX_BASELINE_CONFIG", None)  # before the import, which reads it
    sys.path.insert(0, str(HERE))
    import numba_baseline as nbl
    assert nbl.CONFIG is None
    nbl.simulate_batch(2, 10, controller="C1")  # compile (cached on disk after the first run)
    out = {}
    for nt in threads:
        if nt > numba.config.NUMBA_NUM_THREADS:
            continue
        numba.set_num_threads(nt)
        best = float("inf")
        for _ in range(max(1, trials)):
            t0 = time.perf_counter()
            nbl.simulate_batch(n_real, steps, controller="C1", noise=True)
            best = min(best, time.perf_counter() - t0)
        out[nt] = n_real * steps / best
    return out


def f32_deviation(metrics: dict) -> dict:
    import numpy as np
    if "float32" not in metrics or "float64" not in metrics:
        return {}
    out = {}
    for m in ("rms_e1_late", "max_abs_e1_after_2s", "rms_e1", "max_abs_tau", "p_min", "p_max"):
        a, b = np.asarray(metrics["float64"][m], float), np.asarray(metrics["float32"][m], float)
        ok = np.isfinite(a) & np.isfinite(b) & (np.abs(a) > 0)
        rel = np.abs(b[ok] / a[ok] - 1)
        out[m] = (float(np.max(rel)), float(np.median(rel))) if rel.size else (float("nan"), float("nan"))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000, help="RK4 steps per realization (dt = 1e-4 s)")
    p.add_argument("--blocks", default="64,256,1024", help="block sizes (realizations per block, all devices)")
    p.add_argument("--devices", default="1,2", help="host device counts (one subprocess each)")
    p.add_argument("--processes", default="",
                   help="also run the sweep as P processes of one host device each, joined by jax.distributed "
                        "over 127.0.0.1 as on several hosts (comma separated P values; default: none)")
    p.add_argument("--dtypes", default="float64,float32")
    p.add_argument("--reps", type=int, default=1, help="blocks per measurement")
    p.add_argument("--trials", type=int, default=2,
                   help="measurements per row, JAX and numba alike; the best (fastest) is reported")
    p.add_argument("--numba-n", type=int, default=256, help="realizations of the numba baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--allow-fma", action="store_true", help="let XLA:CPU use FMA (not bitwise across blocks)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--ndev", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)
    p.add_argument("--nproc", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(args)
        return 0

    import tempfile
    results = []
    metrics = {}
    meta = {}
    t_all = time.perf_counter()
    # numba before and after the JAX runs: on a shared machine the rate drifts over the
    # minutes between them, and the ratios are taken against the faster of the two
    print("numba baseline (before) ...", file=sys.stderr, flush=True)
    nb_before = numba_rates(args.steps, args.numba_n, trials=args.trials)
    setups = [(int(d), 1) for d in args.devices.split(",")]
    setups += [(1, int(P)) for P in args.processes.split(",") if P.strip()]
    for ndev, nproc in setups:
        with tempfile.TemporaryDirectory() as tmp:
            js = Path(tmp) / "out.json"
            cmd = [sys.executable, __file__, "--worker", "--ndev", str(ndev), "--json", str(js),
                   "--steps", str(args.steps), "--blocks", args.blocks, "--dtypes", args.dtypes,
                   "--reps", str(args.reps), "--trials", str(args.trials), "--seed", str(args.seed)]
            cmd += ["--allow-fma"] if args.allow_fma else []
            env = dict(os.environ)
            env.pop("XLA_FLAGS", None)
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={ndev}"
            if nproc == 1:
                subprocess.run(cmd, env=env, check=True)
            else:
                cmd += ["--nproc", str(nproc), "--coordinator", f"127.0.0.1:{_free_port()}"]
                procs = [subprocess.Popen(cmd + ["--rank", str(r)], env=env) for r in range(nproc)]
                codes = [q.wait() for q in procs]
                if any(codes):
                    raise SystemExit(f"bench_sweep: a process of the {nproc}-process run failed: {codes}")
            d = json.loads(js.read_text())
        results += d["rows"]
        if (ndev == 1 and nproc == 1) or not metrics:
            metrics = d["metrics"]
        meta = d
    print("numba baseline (after) ...", file=sys.stderr, flush=True)
    nb_after = numba_rates(args.steps, args.numba_n, trials=args.trials)
    nb = {nt: max(rate, nb_after.get(nt, 0.0)) for nt, rate in nb_before.items()}

    print(f"\nmachine: {_cpu_name()}, {os.cpu_count()} logical cores; jax {meta.get('jax')}; "
          f"XLA numerics {meta.get('numerics')}; load average {os.getloadavg()[0]:.1f}")
    print(f"JAX: hydrojax's C1 closed loop on realizations of the robustness distribution (perturbed plants "
          f"as data, health checks, every metric), noise on, {args.steps} steps of 1e-4 s per realization, "
          f"{args.reps} block(s) per measurement; each row the best of {args.trials} measurements, "
          "as numba's.")
    print("numba (benchmarks/numba_baseline.py, prange over realizations): the same C1 step on MODEL.md's "
          "nominal plant, its constants compiled in, noise on, two accumulated sums; it agrees with the golden "
          "file (numba_baseline.py --validate, not run here).\n")
    print("| dtype | devices | block | compile [s] | realization-steps/s | JAX / numba (on min(devices, cores) threads) |")
    print("|---|---|---|---|---|---|")
    for r in results:
        # host devices beyond the cores share them: compare with numba on the cores they occupy
        base = nb.get(min(r["devices"], os.cpu_count() or 1))
        ratio = f"{r['rate'] / base:.2f}" if base else "-"
        procs = r.get("processes", 1)
        devs = f"{r['devices']} ({procs} processes)" if procs > 1 else f"{r['devices']}"
        print(f"| {r['dtype']} | {devs} | {r['block']} | {r['compile_s']:.1f} | {r['rate']:.3g} | {ratio} |")
    for nt, rate in nb.items():
        print(f"| numba float64 | {nt} thread(s) | {args.numba_n} realizations | - | {rate:.3g} (before the JAX "
              f"runs {nb_before[nt]:.3g}, after {nb_after.get(nt, float('nan')):.3g}) | 1 |")
    best = {dt: max((r["rate"] for r in results if r["dtype"] == dt), default=0.0)
            for dt in args.dtypes.split(",")}
    if best.get("float64") and best.get("float32"):
        print(f"\nfloat32 / float64 best throughput: {best['float32'] / best['float64']:.2f}")
    if best.get("float64"):
        t = 4096 * 200_000 / best["float64"]  # 20 s at dt = 1e-4
        print(f"4096 x 20 s sweep of C1 (8.19e8 realization-steps) at the best float64 rate: {t / 60:.1f} min")
    dev = f32_deviation(metrics)
    if dev:
        print("\nfloat32 vs float64 metrics on the same realizations (first block size; relative, max / median):")
        for m, (mx, md) in dev.items():
            print(f"  {m}: {mx:.2e} / {md:.2e}")
    print(f"\n(total benchmark time {time.perf_counter() - t_all:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
