"""Monte Carlo robustness sweeps: thousands of perturbed plants, every core and device.

A sweep draws ``n`` realizations of the true plant and scenario from a
distribution (``hydrojax.distributions``; the controller keeps its nominal
model), runs every requested controller on each of them -- the same draws and
the same sensor-noise keys for every controller (common random numbers) --
and reports per-realization metrics, their statistics and failure rates::

    import jax; jax.config.update("jax_enable_x64", True)
    from hydrojax import montecarlo as mc
    res = mc.sweep(controllers=("C1", "C2"), n=1024, distribution="robustness",
                   duration=5.0, out="results/sweep")
    res.summary["C1"]["rms_e1_late"]["p95"]          # per-joint list [rad]

or from the shell: ``hydrojax sweep --controller C1,C2 --n 1024 --duration 5 --out results/sweep``.

This module is the engine; ``hydrojax.host`` sets XLA:CPU up for it,
``hydrojax.sweep_store`` keeps its finished blocks for resume,
``hydrojax.sweep_summary`` holds the result type, statistics and files,
``hydrojax.sweep_plots`` the plots and ``hydrojax.sweep_cli`` the command
(the public names of each re-exported here).

Engine.  One realization is ``closed_loop.run`` without records: its metrics
are accumulated in the scan carry, so memory grows with ``n``, never with
``n x steps``.  Realizations run in blocks (``block``, default 256) vmapped
together; blocks run one after another; each block is split over every
device of ``jax.devices()`` with ``shard_map`` (both CPU cores as two host
devices, one or several GPUs, or several hosts).  Decimated trajectories are
kept only for a few chosen realizations (the worst, the median and the first
failure of each controller), re-simulated after the sweep.

Reproducibility.  Realization ``i`` depends only on (seed, i): its draws and
its noise key come from ``fold_in(PRNGKey(seed), i)``.  Its metrics are
bitwise the same for any block size and any number of devices: the last
block is padded with the realizations after ``n`` (then dropped), and on an
x86 CPU the sweep caps XLA's instruction set at AVX (``--xla_cpu_max_isa=AVX``),
because XLA:CPU always allows fused multiply-add contraction and LLVM
contracts differently for different batch shapes, which would change the
last bits of a realization with the block size.  ``configure_host()`` (which
the CLI calls first) sets this, with one host device per core, before JAX
starts its backend; ``allow_fma=True`` (``--allow-fma``) trades that
guarantee for the wider vectors.  That guarantee is XLA:CPU's on x86 only:
XLA:GPU has no such switch, nor has an ARM CPU (fused multiply-add is in its
base instruction set), so there (and under ``allow_fma``) the bits hold for
the same block size and device count, which the resume digest then records.

Failures.  A realization that goes non-finite, leaves [Pr, Ps], runs out of
stroke, drives a link over centre (actuator moment arm H(q) <= 0, where the
geometry of MODEL.md 1.2 no longer holds) or runs away is flagged and frozen
by the core's health check (``closed_loop.FAIL_REASONS``), with its time and
reason; its metrics are set to NaN, excluded from the statistics and counted
in ``failure_rate``; it never stops the sweep or touches another realization.

Resume.  Each finished block is written atomically to ``DIR/blocks/`` with
the digest of the sweep's definition (config, distribution, seed,
controllers, n, block, numerics).  Run the same command again after an
interruption and it continues from the finished blocks, ending with the same
files as an uninterrupted run; a ``DIR`` holding blocks of a different sweep
is refused (``overwrite=True`` / ``--overwrite`` discards them).

Several hosts.  Start one process per host with the same command and
``--coordinator HOST0:PORT --num-processes P --process-id I`` (or, under
SLURM, Open MPI or on a TPU pod, ``--distributed`` alone): each calls
``jax.distributed.initialize``, ``jax.devices()`` then spans every host,
blocks are split over all of them, and process 0 writes ``DIR`` (which must
be reachable by process 0; resume decisions are broadcast from it)::

    host0$ hydrojax sweep --controller C1 --n 65536 --out /shared/sw \\
               --coordinator host0:8476 --num-processes 2 --process-id 0
    host1$ hydrojax sweep --controller C1 --n 65536 --out /shared/sw \\
               --coordinator host0:8476 --num-processes 2 --process-id 1
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from . import io, sweep_store
from .host import configure_host, numerics as _numerics, shape_independent
from .sweep_store import SweepError, fail_reasons
from .sweep_summary import (JOINT_METRICS, METRICS, STATS, SweepResult, summaries, summarize, write_files,
                            write_marker)

__all__ = ["DEFAULT_BLOCK", "METRICS", "JOINT_METRICS", "STATS", "SweepResult", "SweepError", "configure_host",
           "sweep", "capacity_ratios", "resimulate", "summarize", "load_sweep", "fail_reasons", "write_plots",
           "plot_cdf", "plot_sensitivity", "plot_worst", "plot_paired", "add_sweep_parser", "main"]
_PLOTS = ("write_plots", "plot_cdf", "plot_sensitivity", "plot_worst", "plot_paired")

DEFAULT_BLOCK = 256  # realizations per block (all devices together)
MAX_REALIZATIONS = 2 ** 32 - 1  # realization indices are uint32 (distributions.realization_keys)
CHUNK_STEPS = 2000  # target steps per jitted call: progress granularity vs call overhead
TRACE_EVERY = 100  # steps per record of the re-simulated trajectories


def capacity_ratios(cfg, dist, seed: int, n: int, pins=None, chunk: int = 256) -> np.ndarray:
    """(n, joints) ``hydrojax.capacity.max_capacity_ratio`` of realizations 0..n-1 over the
    late window [T/2, T] (host float64, in chunks; a property of the plant and the
    reference, whatever the controller)."""
    import jax.numpy as jnp

    from .capacity import late_window_ratios
    from .params import PlantParams, ScenarioParams
    out = []
    for start in range(0, n, chunk):
        _, pl, sc, _ = _block_inputs(cfg, dist, seed, np.arange(start, min(start + chunk, n)), "float64", pins or {})
        out.append(np.asarray(late_window_ratios(PlantParams(**{k: jnp.asarray(v) for k, v in pl.items()}),
                                                 ScenarioParams(**{k: jnp.asarray(v) for k, v in sc.items()}),
                                                 cfg.sim["arm"], cfg.sim["duration"])))
    return np.concatenate(out).astype(np.float64)


# ----------------------------------------------------------------------------- engine
def _mesh(devices):
    from jax.sharding import Mesh
    return Mesh(np.asarray(devices), ("r",))


def _put(x: np.ndarray, sharding):
    """A global array from a host array that every process holds in full."""
    import jax
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _to_host(x) -> np.ndarray:
    import jax
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


_FN_CACHE: dict = {}


def _engine(scfg, mesh, n_calls: int):
    """Jitted, shard_mapped (init, advance, finish) of a block; per device a plain vmap.

    The per-device program is the vmapped core step whatever the device
    count, so realizations see the same arithmetic on 1 or many devices.
    """
    key = (scfg, mesh, n_calls)
    if key in _FN_CACHE:
        return _FN_CACHE[key]
    import jax
    from jax.sharding import PartitionSpec as P

    from . import closed_loop as cl
    from .params import Params

    def params_of(pl, sc, rest):
        nominal, gains, variant = rest
        return Params(plant=pl, nominal=nominal, scenario=sc, gains=gains, variant=variant)

    def init_one(pl, sc, rest, k):
        return cl.init_carry(params_of(pl, sc, rest), scfg, k)

    def adv_one(pl, sc, rest, k, c):
        c, _ = cl.advance(params_of(pl, sc, rest), scfg, k, c, 1)
        return c

    def fin_one(pl, sc, rest, k, c):
        r = cl.finish(params_of(pl, sc, rest), scfg, k, c)
        return r.metrics.summary(scfg), r.health

    def adv_rec_one(pl, sc, rest, k, c):  # record=True: every block of the run in one call
        return cl.advance(params_of(pl, sc, rest), scfg, k, c, scfg.n_steps // scfg.record_every)

    def fin_rec_one(pl, sc, rest, k, c, recs):
        r = cl.finish(params_of(pl, sc, rest), scfg, k, c, recs)
        return r.records, r.metrics.summary(scfg), r.health

    # The controller's model, gains and variant are shared by the block (in_axes None):
    # the batching pattern is part of the arithmetic (XLA simplifies products with
    # broadcast operands), so the sweep and its re-simulations keep this one pattern.
    ax = (0, 0, None, 0)
    spec_in = (P("r"), P("r"), P(), P("r"))

    def sm(fn, axes, specs):
        return jax.shard_map(jax.vmap(fn, in_axes=axes), mesh=mesh, in_specs=specs, out_specs=P("r"),
                             check_vma=False)

    init = jax.jit(sm(init_one, ax, spec_in))
    if scfg.record:
        adv = jax.jit(sm(adv_rec_one, ax + (0,), spec_in + (P("r"),)), donate_argnums=4)
        fin = jax.jit(sm(fin_rec_one, ax + (0, 0), spec_in + (P("r"), P("r"))))
    else:
        adv = jax.jit(sm(adv_one, ax + (0,), spec_in + (P("r"),)), donate_argnums=4)
        fin = jax.jit(sm(fin_one, ax + (0,), spec_in + (P("r"),)))
    _FN_CACHE[key] = (init, adv, fin)
    return _FN_CACHE[key]


def _chunking(n_steps: int) -> tuple[int, int]:
    """(steps per call, calls): a function of n_steps only, never of the block or devices."""
    calls = max(1, math.ceil(n_steps / CHUNK_STEPS))
    # prefer a divisor of n_steps close to the target (no remainder scan to compile)
    for c in range(min(CHUNK_STEPS, n_steps), max(CHUNK_STEPS // 2, 1) - 1, -1):
        if n_steps % c == 0:
            return c, n_steps // c
    return n_steps // calls, calls


def _resolve_config(config, duration, dtype, seed):
    from .config import as_config
    cfg = as_config(config)
    sim = {}
    if duration is not None:
        sim["duration"] = float(duration)
    if dtype is not None:
        sim["dtype"] = str(dtype)
    if seed is not None:
        sim["seed"] = seed  # the config checks it (a whole number in [0, 2^31), not 1.5 or True)
    return cfg.with_sim(**sim) if sim else cfg


def _whole(v) -> bool:
    """A whole number (an int, or a float such as 4.0; not a bool, 4.5, nan or inf)."""
    from .config import is_number
    return is_number(v) and math.isfinite(v) and float(v).is_integer()


def _check_every(name: str, every) -> None:
    """A record interval: None (automatic) or a whole number of steps >= 1."""
    if every is not None and (not _whole(every) or every < 1):
        from .config import ConfigError
        raise ConfigError(f"{name} {every!r}: expected a whole number >= 1")


def _check_pins(pin, dist, n):
    from .config import ConfigError
    out = {}
    for i, vals in (pin or {}).items():
        # int() would truncate 2.5 to realization 2 and read True as 1: a pin names one realization
        # (a numpy index, such as a sweep's worst_index, as its Python value)
        if not _whole(i.item() if isinstance(i, np.generic) else i):
            raise ConfigError(f"pin: realization {i!r} is not a whole number; expected one of 0..{n - 1}")
        i = int(i)
        if not 0 <= i < n:
            raise ConfigError(f"pin: realization {i} is outside 0..{n - 1}")
        row = {}
        for key, v in vals.items():
            if key not in dist.names:
                raise ConfigError(f"pin: {key!r} is not drawn by the distribution (drawn: {', '.join(dist.names)})")
            shape = dist.entry(key).shape
            a = np.asarray(v, float)
            if a.ndim == 0 and shape:
                a = np.full(shape, float(a))
            if a.shape != shape:
                raise ConfigError(f"pin: {key} of realization {i} has shape {a.shape}; expected {shape}")
            row[key] = a
        out[i] = row
    return out


def _block_inputs(cfg, dist, seed, idx, dtype, pins):
    """Draws, batched plant/scenario fields (host arrays) and noise keys of realizations ``idx``."""
    from . import distributions as dd
    from .params import PlantParams, ScenarioParams
    idx = np.asarray(idx, dtype=np.int64)
    size = idx.size
    draws = dd.draw(dist, cfg, seed, idx)
    for i, row in pins.items():
        for pos in np.flatnonzero(idx == i):
            for key, v in row.items():
                draws[key][pos] = v
    npdt = np.float64 if dtype == "float64" else np.float32

    def fields(section, cls):
        base = getattr(cfg, section)
        out = {}
        for f in dataclasses.fields(cls):
            v = draws[f.name] if f.name in draws and f.name in {e.key for e in dist.entries
                                                                 if e.section == section} \
                else np.broadcast_to(np.asarray(base[f.name], float), (size,) + np.shape(base[f.name]))
            out[f.name] = np.ascontiguousarray(v, dtype=npdt)
        return out

    keys = dd.noise_keys(dist, seed, idx)
    return draws, fields("plant", PlantParams), fields("scenario", ScenarioParams), keys


def _health(alive, fail_step, reason) -> dict:
    return {"alive": np.asarray(alive, bool), "fail_step": np.asarray(fail_step, np.int64),
            "reason": np.asarray(reason, np.int64)}


def _device_inputs(shard, repl, pl, sc, rest, keys):
    import jax
    from .params import PlantParams, ScenarioParams
    return (PlantParams(**{k: _put(v, shard) for k, v in pl.items()}),
            ScenarioParams(**{k: _put(v, shard) for k, v in sc.items()}),
            jax.tree_util.tree_map(lambda x: _put(np.asarray(x), repl), rest),
            _put(keys, shard))


_COMPILED: dict = {}


def _compiled_key(engine, args):
    import jax
    return id(engine), tuple((x.shape, str(x.dtype), x.sharding) for x in jax.tree_util.tree_leaves(args))


def _is_compiled(engine, args) -> bool:
    return _compiled_key(engine, args) in _COMPILED


def _compile(engine, args):
    """Ahead-of-time compile (init, advance, finish) for the block shapes of ``args`` (cached)."""
    import jax
    key = _compiled_key(engine, args)
    if key not in _COMPILED:
        init, adv, fin = engine
        c0 = jax.eval_shape(init, *args)
        _COMPILED[key] = (engine, init.lower(*args).compile(), adv.lower(*args, c0).compile(),
                          fin.lower(*args, c0).compile())
    return _COMPILED[key][1:]


def _run_block(compiled, args, n_calls, on_chunk):
    import jax
    init, adv, fin = compiled
    carry = init(*args)
    for _ in range(n_calls):
        carry = adv(*args, carry)
        if on_chunk is not None:
            jax.block_until_ready(carry.k)
            on_chunk()
    summ, health = fin(*args, carry)
    return ({k: _to_host(v) for k, v in summ.items()},
            _health(_to_host(health.alive), _to_host(health.fail_step), _to_host(health.reason)))


def sweep(config=None, distribution="robustness", controllers: Sequence[str] | str = ("C1",), n: int = 4096,
          seed: Optional[int] = None, block: int = DEFAULT_BLOCK, out=None, duration: Optional[float] = None,
          dtype: Optional[str] = None, progress: bool = False, traces: bool = True,
          trace_every: Optional[int] = None, plots: bool = True, overwrite: bool = False,
          pin: Optional[Mapping[int, Mapping[str, Any]]] = None, devices=None,
          after_block: Optional[Callable[[int], None]] = None) -> SweepResult:
    """Run a Monte Carlo sweep (see the module docstring).

    config: Config, TOML path, mapping of TOML tables or None (``config.as_config``);
    distribution: packaged name, TOML path, table or Distribution; controllers: names or "C1,C2"; n:
    realizations; seed: default the config's [sim] seed; block: realizations
    per block over all devices (at most n, rounded up to a multiple of
    the device count); out: DIR for files (None: nothing written, no resume);
    duration [s], dtype: override [sim]; traces: re-simulate the worst,
    median and first failed realization of each controller with a record
    every ``trace_every`` steps (default: 100, or fewer so that a short run
    keeps about 200 records); pin: {i: {key: value}} replaces drawn values
    of chosen realizations (e.g. to reproduce or force a case); devices:
    default ``jax.devices()``; after_block(j): called after block j is stored.
    All input errors raise ConfigError before anything is compiled.
    """
    import jax

    from . import distributions as dd
    from .config import ConfigError, check_controllers

    t_start = time.perf_counter()
    cfg = _resolve_config(config, duration, dtype, seed)
    seed = int(cfg.sim["seed"])  # in [0, 2^31): the config checks it
    controllers = check_controllers(controllers)
    dist = dd.load_distribution(distribution, cfg)
    if not _whole(n) or not 1 <= n <= MAX_REALIZATIONS:
        raise ConfigError(f"--n {n!r}: expected a whole number in [1, 2^32 - 1] (realization i's draw is "
                          "keyed by (seed, i) with i a uint32)")
    if not _whole(block) or block < 1:
        raise ConfigError(f"--block {block!r}: expected a whole number >= 1")
    _check_every("trace_every", trace_every)
    n, block = int(n), int(block)
    pins = _check_pins(pin, dist, n)
    # last: the initial-state check evaluates the plant (JAX ops, compiled on first use), so
    # every input above is refused without it
    cfg.check_initial_state()
    dd.require_x64()

    devs = list(jax.devices() if devices is None else devices)
    ndev = len(devs)
    B = sweep_store.effective_block(block, n, ndev)  # no block larger than the sweep; whole blocks per device
    n_blocks = -(-n // B)
    noise = dist.noise_enabled(cfg)
    cfg = cfg.with_sim(noise=noise)  # DIR/config.toml then states what ran
    C, n_calls = _chunking(cfg.n_steps)
    scfg = cfg.sim_config(record=False, noise=noise, record_every=C)
    numerics = _numerics()
    manifest = sweep_store.manifest(cfg, dist, seed, controllers, n, B, numerics, pins,
                                    devices=None if shape_independent(numerics) else ndev)
    digest = sweep_store.digest(manifest)
    is_main = jax.process_index() == 0

    # Process 0 alone reads and writes DIR (the other hosts need not reach it): it checks the
    # folder and the stored blocks, then tells every process which blocks to skip, or that it
    # refused DIR, so that none is left waiting for the others in a collective.
    multi = jax.process_count() > 1
    out_dir = Path(out) if out is not None else None
    done: dict[int, dict] = {}
    refused: Optional[Exception] = None
    if out is not None and is_main:
        try:
            out_dir = io.check_out_dir(out, command="sweep")
            bdir = out_dir / "blocks"
            sweep_store.prepare_blocks_dir(bdir, manifest, overwrite, is_main,
                                           config_toml=cfg.with_sim(seed=0).to_toml())
            for j in range(n_blocks):
                p = bdir / f"block_{j:06d}.npz"
                if p.exists():
                    d = sweep_store.load_block(p, digest, j * B, min(B, n - j * B))
                    if d is not None:
                        done[j] = d
        except Exception as exc:  # any error (a refusal, an unreadable DIR): the others must hear of it
            refused = exc
    bdir = out_dir / "blocks" if out_dir is not None else None
    todo_mask = np.isin(np.arange(n_blocks), list(done)).astype(np.int32)
    if multi and out is not None:  # every process must skip the same blocks, or stop with process 0
        from jax.experimental import multihost_utils
        flags = np.concatenate([[int(refused is not None)], todo_mask]).astype(np.int32)
        flags = np.asarray(multihost_utils.broadcast_one_to_all(flags))
        if flags[0] and refused is None:
            raise SweepError(f"process 0 refused --out {out} (its own error message says why)")
        todo_mask = flags[1:]
    if refused is not None:
        raise refused

    from jax.sharding import NamedSharding, PartitionSpec as P
    mesh = _mesh(devs)
    shard, repl = NamedSharding(mesh, P("r")), NamedSharding(mesh, P())
    engine = _engine(scfg, mesh, n_calls)
    bases = {c: cfg.params(c) for c in controllers}

    def log(msg):
        if progress and is_main:
            print(msg, file=sys.stderr, flush=True)

    todo = [j for j in range(n_blocks) if not todo_mask[j]]
    log(f"hydrojax sweep: {n} realizations x {len(controllers)} controller(s) ({','.join(controllers)}) x "
        f"{cfg.n_steps} steps, block {B} over {ndev} device(s) ({devs[0].platform}), numerics {numerics}"
        + (f"; resuming {n_blocks - len(todo)} of {n_blocks} blocks from {bdir}" if len(todo) < n_blocks else ""))
    done_real = sum(min(B, n - j * B) for j in range(n_blocks) if todo_mask[j])
    state = {"bar": None, "steps": 0, "t0": None}
    per_chunk_frac = 1.0 / (n_calls * len(controllers))

    def on_chunk(count):
        state["steps"] += count * C
        bar = state["bar"]
        if bar is not None:
            # fractions of a block add up to a hair past the total by rounding: tqdm would warn
            bar.update(min(count * per_chunk_frac, bar.total - bar.n))
            rate = state["steps"] / max(time.perf_counter() - state["t0"], 1e-9)
            bar.set_postfix_str(f"{rate:.3g} realization-steps/s", refresh=False)

    new_records: dict[int, dict] = {}
    compiled = None
    for j in todo:
        start, count = j * B, min(B, n - j * B)
        draws, pl, sc, keys = _block_inputs(cfg, dist, seed, np.arange(start, start + B), cfg.sim["dtype"], pins)
        runs = {}
        for c in controllers:
            base = bases[c]
            args = _device_inputs(shard, repl, pl, sc, (base.nominal, base.gains, base.variant), keys)
            if compiled is None:
                t_c = time.perf_counter()
                cached = _is_compiled(engine, args)
                if not cached:
                    log(f"compiling the closed loop for blocks of {B} ({B // ndev} per device) ...")
                compiled = _compile(engine, args)
                state["compile_s"] = time.perf_counter() - t_c
                if not cached:
                    log(f"compiled in {state['compile_s']:.1f} s")
                state["t0"] = time.perf_counter()
                if progress and is_main:
                    from .progress import progress_bar
                    state["bar"] = progress_bar(
                        total=n, initial=done_real, unit="realization", dynamic_ncols=True, desc="sweep",
                        bar_format="{l_bar}{bar}| {n:.0f}/{total} realizations [{elapsed}<{remaining}{postfix}]")
            runs[c] = _run_block(compiled, args, n_calls, lambda count=count: on_chunk(count))
            state["steps"] += count * (cfg.n_steps - n_calls * C)  # the remainder run by finish
        rec = sweep_store.block_record(controllers, scfg, np.arange(start, start + count), draws, runs)
        rec["_digest"] = np.asarray(digest)
        rec["_start"] = np.asarray(start, np.int64)
        if bdir is not None and is_main:
            io.save_npz(bdir / f"block_{j:06d}.npz", **rec)
        new_records[j] = rec
        if after_block is not None:
            after_block(j)
    if state["bar"] is not None:
        state["bar"].close()
    timing = {"compile_s": state.get("compile_s", 0.0), "run_s": 0.0, "realization_steps": state["steps"],
              "devices": ndev, "block": B}
    if state["t0"] is not None:
        el = time.perf_counter() - state["t0"]
        timing["run_s"] = el
        log(f"simulated {state['steps']:.4g} realization-steps in {el:.1f} s: "
            f"{state['steps'] / max(el, 1e-9):.3g} realization-steps/s")

    if not is_main:
        return None  # type: ignore[return-value]
    blocks = [done[j] if j in done else new_records[j] for j in range(n_blocks)]
    allrec = {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0] if not k.startswith("_")}
    res = dataclasses.replace(_assemble(cfg, dist, seed, controllers, n, allrec, out_dir, pins), timing=timing,
                              pins=pins, numerics=numerics)
    every = None
    if traces:
        every = int(trace_every) if trace_every is not None else _auto_every(cfg.n_steps)
        res = dataclasses.replace(res, traces=_traces(res, every))
    if out_dir is not None:
        # An earlier sweep's files go before this one's are written (its sweep.json, the mark of
        # a finished sweep, with them): a run stopped while writing leaves a folder that holds
        # part of one sweep and no sweep.json, never one sweep's plots beside another's numbers.
        # Its blocks/ is kept: prepare_blocks_dir has kept only this sweep's.
        io.clear_outputs(out_dir, "sweep")
        write_files(res, manifest, B, every, marker=False)
        if plots:
            from .sweep_plots import write_plots
            write_plots(res, out_dir)
        write_marker(res, manifest, B, every)
        log(f"done in {time.perf_counter() - t_start:.1f} s; results in {out_dir}")
    return res


def _assemble(cfg, dist, seed, controllers, n, rec, out_dir, pins=None) -> SweepResult:
    params = {k: rec[f"param_{k}"] for k in dist.names}
    ratio = rec["capacity_ratio"] if "capacity_ratio" in rec else capacity_ratios(cfg, dist, seed, n, pins)
    metrics = {c: {m: rec[f"{c}_{m}"] for m in METRICS} for c in controllers}
    finite = {c: rec[f"{c}_finite"] for c in controllers}
    reason = {c: rec[f"{c}_fail_reason"] for c in controllers}
    ftime = {c: rec[f"{c}_fail_time"] for c in controllers}
    summary = summaries(controllers, params, metrics, finite, reason, ratio, ftime)
    return SweepResult(controllers=tuple(controllers), n=n, seed=seed, params=params, metrics=metrics,
                       finite=finite, fail_reason=reason, fail_time=ftime, summary=summary, traces=None,
                       config=cfg, distribution=dist, out=out_dir, capacity_ratio=ratio)


def _chosen(res: SweepResult, c: str) -> list[tuple[str, int]]:
    """(role, index) of the realizations whose trajectories are kept: worst, median, first failure."""
    ok = np.flatnonzero(res.finite[c])
    out = []
    if ok.size:
        score = np.sqrt(np.sum(np.asarray(res.metrics[c]["rms_e1_late"])[ok] ** 2, axis=-1))
        order = np.argsort(score, kind="stable")
        out.append(("worst", int(ok[order[-1]])))
        out.append(("median", int(ok[order[(len(order) - 1) // 2]])))
    bad = np.flatnonzero(~np.asarray(res.finite[c], bool))
    if bad.size:
        out.append(("first_failure", int(bad[0])))
    return out


def _auto_every(n_steps: int) -> int:
    """Default steps per trace record: 100, or fewer so that a short run keeps about 200 records."""
    return min(TRACE_EVERY, max(1, n_steps // 200))


def _numerics_note(res: "SweepResult") -> str:
    """Why a re-simulation in this process would not reproduce the sweep's bits ("" if it would)."""
    here = _numerics()
    if res.numerics is None or res.numerics == here:
        return ""
    return (f"resimulate: this process's numerics are {here!r}, the sweep's {res.numerics!r}: the "
            "trajectories and metrics agree with the sweep's to rounding, not always bit for bit; call "
            "hydrojax.montecarlo.configure_host() before JAX starts (before any array is made) "
            "for the sweep's bits")


def resimulate(res: "SweepResult", controller: str, indices, record_every: Optional[int] = None,
               devices=None) -> dict:
    """Trajectories of chosen realizations of a sweep, bit for bit the sweep's realizations.

    Returns ``{"index": (k,), field: (k, T, ...) for field in RECORD_FIELDS,
    "metrics": {metric: (k, ...)}, "finite": (k,), "fail_time": (k,)}``
    with a record every ``record_every`` steps (default as the sweep's
    traces: 100, fewer for short runs) and the final state.  The
    run uses the sweep's engine (same batching pattern), so its metrics equal
    the sweep's, bit for bit when this process has the sweep's numerics: call
    ``configure_host()`` before JAX starts, as ``hydrojax sweep`` does (FMA
    contraction off, no YNNPACK fusions).  Under other numerics (a plain Python
    process) they agree to rounding (~1e-15 relative; the last bits may
    differ), and a ``UserWarning`` says so.
    """
    import jax
    from jax.sharding import NamedSharding, PartitionSpec as P

    from . import closed_loop as cl
    from .config import check_controllers
    controllers = check_controllers(controller)
    c = controllers[0]
    cfg, dist = res.config, res.distribution
    idx = np.asarray(indices, np.int64).reshape(-1)
    if idx.size == 0:
        raise ValueError("resimulate: no realization given")
    if idx.min() < 0 or idx.max() >= res.n:
        raise ValueError(f"resimulate: realization indices must lie in 0..{res.n - 1}")
    _check_every("resimulate: record_every", record_every)  # 0 ran as 1, 2.5 as 2
    note = _numerics_note(res)
    if note:
        import warnings
        warnings.warn(note, UserWarning, stacklevel=2)
    if devices is None:
        devices = jax.devices() if jax.process_count() == 1 else jax.local_devices()
    devs = list(devices)
    k = idx.size
    B = -(-k // len(devs)) * len(devs)
    padded = np.concatenate([idx, np.full(B - k, idx[-1])])
    every = _auto_every(cfg.n_steps) if record_every is None else max(1, min(int(record_every), cfg.n_steps))
    noise = dist.noise_enabled(cfg)
    scfg = cfg.sim_config(record=True, noise=noise, record_every=every)
    mesh = _mesh(devs)
    shard, repl = NamedSharding(mesh, P("r")), NamedSharding(mesh, P())
    init, adv, fin = _engine(scfg, mesh, 1)
    _, pl, sc, keys = _block_inputs(cfg, dist, res.seed, padded, cfg.sim["dtype"], res.pins or {})
    base = cfg.params(c)
    args = _device_inputs(shard, repl, pl, sc, (base.nominal, base.gains, base.variant), keys)
    carry, recs = adv(*args, init(*args))
    records, summ, health = fin(*args, carry, recs)
    h = _health(*(np.asarray(jax.device_get(v)) for v in (health.alive, health.fail_step, health.reason)))
    out: dict[str, Any] = {"index": idx}
    for f in cl.RECORD_FIELDS:
        out[f] = np.asarray(jax.device_get(records[f]))[:k]
    out["metrics"] = {m: np.asarray(jax.device_get(v))[:k] for m, v in summ.items()}
    step = h["fail_step"][:k]
    out["finite"] = h["alive"][:k]
    out["fail_time"] = np.where(step >= 0, step * scfg.dt, np.nan)
    return out


def _traces(res: "SweepResult", every: int) -> dict:
    """Re-simulate the chosen realizations (worst, median, first failure) of every controller."""
    from . import closed_loop as cl
    out: dict[str, np.ndarray] = {}
    for c in res.controllers:
        picks = _chosen(res, c)
        if not picks:
            continue
        idx = [i for _, i in picks]
        r = resimulate(res, c, idx, every)
        out[f"{c}_index"] = np.asarray(idx, np.int64)
        out[f"{c}_role"] = np.asarray([role for role, _ in picks])
        for f in cl.RECORD_FIELDS:
            out[f"{c}_{f}"] = r[f]
        out[f"{c}_fail_time"] = r["fail_time"]
        ref = np.stack([np.asarray(res.metrics[c]["rms_e1_late"][i]) for i in idx])
        got = r["metrics"]["rms_e1_late"]
        good = np.isfinite(ref)
        if not np.array_equal(got[good], ref[good]):
            import warnings
            warnings.warn(f"{c}: the re-simulated trajectories differ from the sweep's realizations (max rel "
                          f"{np.max(np.abs(got[good] / ref[good] - 1)):.2e} in rms_e1_late); the sweep's "
                          "numbers stand", RuntimeWarning)
    return out


def load_sweep(out) -> SweepResult:
    """Read a finished sweep back from DIR (realizations.npz, summary.json, traces.npz, config, distribution).

    Raises SweepError if DIR's config.toml or distribution.toml is not the one that made
    the sweep (sweep.json's manifest holds their digests)."""
    from . import distributions as dd
    from .config import load_config
    out = Path(out)
    if not (out / "sweep.json").is_file():
        what = ("a sweep stopped before it finished writing, or still running: the same command again "
                "finishes it from its blocks" if (out / "blocks" / "manifest.json").is_file() else "no sweep")
        raise SweepError(f"{out} holds no finished sweep (its sweep.json, written last, is missing): {what}")
    rec = io.load_npz(out / "realizations.npz")
    info = json.loads((out / "sweep.json").read_text())
    cfg = load_config(out / "config.toml")
    dist = dd.load_distribution(out / "distribution.toml", cfg)
    sweep_store.check_files_made_it(out, cfg, dist, info)
    pins = {int(i): {k: np.asarray(v, float) for k, v in row.items()} for i, row in info.get("pins", {}).items()}
    res = _assemble(cfg, dist, int(info["seed"]), tuple(info["controllers"]), int(info["n"]), rec, out, pins)
    tr = io.load_npz(out / "traces.npz") if (out / "traces.npz").exists() else None
    return dataclasses.replace(res, traces=tr, pins=pins, numerics=info.get("manifest", {}).get("numerics"))


def __getattr__(name):
    # The plots import matplotlib, the command argparse: only when one is asked for.
    if name in _PLOTS:
        from . import sweep_plots
        return getattr(sweep_plots, name)
    if name in ("add_sweep_parser", "sweep_command", "main"):
        from . import sweep_cli
        return getattr(sweep_cli, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":
    from .sweep_cli import main
    sys.exit(main())
