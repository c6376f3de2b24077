"""Peak memory and time of one gradient against horizon and batch.

    python -m tuning.measure --horizons 0.1 0.5 1 2 --batches 2 --out bench.json

Each (horizon, batch, mode, checkpoint) point runs in its own subprocess, so
the process's peak resident memory (``resource.getrusage``) belongs to that
point alone; XLA's own account of the compiled gradient's buffers
(``memory_analysis``: temporaries + arguments + outputs) is reported beside
it.  Times: compile, one gradient (jitted value_and_grad of the batch, the
median of ``repeats`` calls) and one forward pass of the same batch.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

__all__ = ["measure_point", "measure", "format_table", "main"]


def measure_point(horizon: float, batch: int, mode: str = "reverse", checkpoint: bool = True,
                  block: int | None = None, repeats: int = 2) -> dict:
    """Measure one point in THIS process (see the module docstring)."""
    import resource

    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import hydrojax as hj
    from tuning.objective import ObjectiveSpec, unit_refs
    from tuning.problem import make_problem
    from tuning.realizations import draw
    from tuning.space import make_space

    cfg = hj.default_config().with_sim(duration=horizon)
    space = make_space(cfg, "C1")
    spec = ObjectiveSpec(n_steps=cfg.n_steps, n_startup=cfg.n_steps // 2)
    prob = make_problem(cfg, "C1", space, spec, block=block, checkpoint=checkpoint, grad_mode=mode)
    params_b, keys = draw("robustness", cfg, 0, range(batch))
    theta = space.init_theta()
    refs = unit_refs(cfg.n_joints)
    t0 = time.perf_counter()
    grad = jax.jit(prob.per_realization_grad()).lower(theta, params_b, keys, refs).compile()
    t_compile = time.perf_counter() - t0
    ma = grad.memory_analysis()
    xla_bytes = None if ma is None else int(ma.temp_size_in_bytes + ma.argument_size_in_bytes
                                            + ma.output_size_in_bytes)
    tg = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(grad(theta, params_b, keys, refs))
        tg.append(time.perf_counter() - t0)
    rss_grad = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    fwd = prob.forward_fn()
    jax.block_until_ready(fwd(theta, params_b, keys, refs))
    tf = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(theta, params_b, keys, refs))
        tf.append(time.perf_counter() - t0)
    return {"horizon_s": horizon, "steps": cfg.n_steps, "batch": batch, "mode": mode, "checkpoint": checkpoint,
            "block": prob.block, "compile_s": t_compile, "gradient_s": float(np.median(tg)),
            "forward_s": float(np.median(tf)), "ratio": float(np.median(tg) / np.median(tf)),
            "xla_gradient_bytes": xla_bytes, "peak_rss_bytes": int(rss_grad)}


def measure(horizons, batches, modes=("reverse",), checkpoint=True, block=None, repeats=2,
            timeout=900, log=None) -> list[dict]:
    """``measure_point`` for every combination, each in a fresh subprocess."""
    rows = []
    for mode in modes:
        for b in batches:
            for h in horizons:
                code = ("import json, tuning.measure as m; print('ROW', json.dumps(m.measure_point("
                        f"{float(h)!r}, {int(b)}, {mode!r}, {bool(checkpoint)!r}, {block!r}, {int(repeats)})))")
                proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                                      env=dict(os.environ))
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("ROW ")]
                if proc.returncode or not line:
                    raise RuntimeError(f"measure_point({h}, {b}, {mode}) failed:\n{proc.stderr[-2000:]}")
                row = json.loads(line[-1][4:])
                rows.append(row)
                if log:
                    log(format_table([row], header=False))
    return rows


def format_table(rows, header=True) -> str:
    lines = []
    if header:
        lines += ["| horizon [s] | steps | batch | mode | block | compile [s] | gradient [s] | forward [s] | "
                  "gradient / forward | XLA buffers [MB] | peak RSS [MB] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        xb = "-" if r["xla_gradient_bytes"] is None else f"{r['xla_gradient_bytes'] / 1e6:.1f}"
        lines.append(f"| {r['horizon_s']:g} | {r['steps']} | {r['batch']} | {r['mode']}"
                     f"{'' if r['checkpoint'] else ' (no ckpt)'} | {r['block']} | {r['compile_s']:.0f} | "
                     f"{r['gradient_s']:.3g} | {r['forward_s']:.3g} | {r['ratio']:.3g} | {xb} | "
                     f"{r['peak_rss_bytes'] / 1e6:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tuning.measure", description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", type=float, nargs="+", default=[0.1, 0.5, 1.0, 2.0])
    ap.add_argument("--batches", type=int, nargs="+", default=[2])
    ap.add_argument("--modes", nargs="+", default=["reverse"], choices=["reverse", "forward"])
    ap.add_argument("--no-checkpoint", action="store_true")
    ap.add_argument("--block", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None, help="JSON file for the rows (with the arguments and versions)")
    a = ap.parse_args(argv)
    print(format_table([], header=True), flush=True)
    rows = measure(a.horizons, a.batches, a.modes, not a.no_checkpoint, a.block, a.repeats,
                   log=lambda s: print(s, flush=True))
    if a.out:
        from hydrojax import io
        # the rows with what made them: the arguments, the versions and the machine
        io.save_json(a.out, {"command": ["python", "-m", "tuning.measure", *(sys.argv[1:] if argv is None else argv)],
                             "arguments": vars(a), "versions": io.versions(), "rows": rows})
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
