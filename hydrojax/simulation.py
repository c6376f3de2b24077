"""Batched, jitted runs of the closed loop with progress, and their results.

``run_batch`` vmaps ``closed_loop`` over a leading realization axis and runs
the scan in chunks, so a Python progress bar can follow a long run while the
step is compiled once.  ``simulate`` and ``compare`` are the user-facing
entry points; their results carry the config and seed that made them.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import closed_loop as cl
from . import io
from .config import Config, as_config, check_values
from .params import check_shapes
from .scenario import check_key

__all__ = ["Result", "stack_params", "run_batch", "batch_sharding", "shard_batched", "simulate", "compare",
           "result_metrics", "write_result", "load_result", "TARGET_CHUNK_STEPS"]

TARGET_CHUNK_STEPS = 10_000  # steps per jitted call: progress granularity vs call overhead


@dataclasses.dataclass(frozen=True)
class Result:
    """One realization's run: records (numpy, time first), metrics (json-ready), and provenance.

    controller: "C1", "C2" or "C3".
    records: the recorded trajectory, or None when nothing was recorded: ``t`` (T,) [s]
        and, each (T, n) (time, joint), ``q`` [rad], ``qdot`` [rad/s], ``Pa``, ``Pb``
        [Pa], ``q_d`` [rad], ``e1`` = q - q_d [rad], ``tau`` (computed) and ``usat``
        (applied) valve inputs [V], the observer states and network outputs
        (``closed_loop.RECORD_FIELDS``); T = ceil(N / K) + 1 for N steps recorded every K.
    metrics: the content of metrics.json (README, ``simulate``): per-joint lists and scalars.
    config: the resolved Config that made the run (``write_result`` saves it).
    seed: the noise seed ([sim] seed).
    """

    controller: str
    records: Optional[dict]
    metrics: dict
    config: Config
    seed: int


def stack_params(params_list):
    """Stack Params pytrees along a new leading (realization) axis."""
    if not params_list:
        raise ValueError("stack_params: no Params to stack (the list is empty)")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params_list)


def _chunk_blocks(n_blocks: int, record_every: int, target: int) -> int:
    """Largest divisor of n_blocks whose chunk has at most ``target`` steps (>= 1)."""
    best = 1
    limit = max(1, target // record_every)
    for d in range(1, min(n_blocks, limit) + 1):
        if n_blocks % d == 0:
            best = d
    return best


def _init_fn(cfg):
    return jax.jit(jax.vmap(lambda p, k: cl.init_carry(p, cfg, k)))


def _advance_fn(cfg, n_blocks):
    return jax.jit(jax.vmap(lambda p, k, c: cl.advance(p, cfg, k, c, n_blocks)), donate_argnums=2)


def _finish_fn(cfg):
    return jax.jit(jax.vmap(lambda p, k, c, r: cl.finish(p, cfg, k, c, r)))


_CACHE: dict = {}


def _cached(name, factory, *args):
    key = (name,) + args
    if key not in _CACHE:
        _CACHE[key] = factory(*args)
    return _CACHE[key]


def _sharding(devs):
    """Split a leading batch axis over ``devs`` (the mesh built once per device set)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = _cached("mesh", lambda *ds: Mesh(np.array(ds), ("r",)), *devs)
    return NamedSharding(mesh, PartitionSpec("r"))


def batch_sharding(batch: int):
    """The sharding that splits a leading batch axis of ``batch`` over the local devices,
    or None (one device, or a batch the device count does not divide)."""
    devs = jax.local_devices()
    if len(devs) < 2 or batch < 2 or batch % len(devs):
        return None
    return _sharding(devs)


def shard_batched(fn: Callable, batch_argnums: tuple) -> Callable:
    """Wrap a jitted ``fn`` so its batched arguments are split over the local devices.

    The arguments at ``batch_argnums`` (pytrees with one leading batch axis)
    are sharded along it when the device count divides the batch, every other
    array argument is replicated, so each device runs its share of the
    realizations (GPUs, or host devices: both CPU cores).  The same layout on
    every call: the function compiles once.  With one device (or an indivisible
    batch) ``fn`` runs as it is.  Nothing about the arithmetic of a realization
    changes; reductions over the batch may add in another order.
    """
    def call(*args):
        batch = int(jax.tree_util.tree_leaves(args[batch_argnums[0]])[0].shape[0])
        sh = batch_sharding(batch)
        if sh is None:
            return fn(*args)
        from jax.sharding import NamedSharding, PartitionSpec
        rep = NamedSharding(sh.mesh, PartitionSpec())
        args = [jax.device_put(a, sh if i in batch_argnums else rep) for i, a in enumerate(args)]
        return fn(*args)

    call.__wrapped__ = fn
    return call


def _spread(tree, batch: int):
    """Pad the batch to a multiple of the local device count and shard it over them
    (returns the tree and the sharding, None for one device).

    Several GPUs, or host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
    set before JAX starts), then run their share of the realizations at the same
    time; with one device the batch is left as it is.  Padding repeats the last
    realization.
    """
    nd = min(len(jax.local_devices()), batch)
    if nd < 2:
        return tree, None
    size = -(-batch // nd) * nd
    pad = (lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], size - batch, axis=0)])) if size > batch else None
    if pad is not None:
        tree = jax.tree_util.tree_map(pad, tree)
    sharding = _sharding(jax.local_devices()[:nd])
    return jax.device_put(tree, sharding), sharding


def run_batch(params_b, cfg: cl.SimConfig, keys, progress: bool | str = False,
              chunk_steps: int = TARGET_CHUNK_STEPS) -> cl.RunResult:
    """Run a batch of realizations (leading axis of ``params_b`` and ``keys``).

    params_b: Params with a leading (B,) axis on every leaf (``stack_params``).
    keys: (B, 2) uint32 PRNG keys (``jax.random.PRNGKey`` stacked), realization b's noise.
    chunk_steps: at most this many steps per jitted call (a whole number of record
        blocks): the granularity of the progress bar and of moving records to the host.

    Returns the batched ``RunResult`` as numpy arrays.  Records of a chunk are
    moved to host memory as it finishes.  ``progress`` shows a tqdm bar
    (a string sets its label).  With several local devices the batch is
    split over them (``_spread``).
    """
    check_key(keys, batch=True)
    batch = int(jax.tree_util.tree_leaves(keys)[0].shape[0])
    check_shapes(params_b, cfg.n_joints, batch=batch)
    check_values(params_b, cfg.dt, batch=batch, ru_floor=cfg.controller.ru_floor)
    (params_b, keys), sharding = _spread((params_b, keys), batch)
    n_blocks = cfg.n_steps // cfg.record_every
    per_call = _chunk_blocks(n_blocks, cfg.record_every, chunk_steps) if n_blocks else 0
    init = _cached("init", _init_fn, cfg)
    carry = init(params_b, keys)
    if sharding is not None:
        # init leaves what is equal across the batch (the initial weights) replicated;
        # advance returns it sharded: one layout for both, or advance compiles twice.
        carry = jax.device_put(carry, sharding)
    chunks = []
    bar = None
    if progress:
        from .progress import progress_bar
        bar = progress_bar(total=cfg.n_steps, unit="step", desc=progress if isinstance(progress, str) else "simulate",
                   unit_scale=True, dynamic_ncols=True)
    if bar is not None:
        bar.set_postfix_str("compiling")
    t0, done = None, 0  # the clock starts after the first chunk, which includes the compile
    if per_call:
        adv = _cached("advance", _advance_fn, cfg, per_call)
        for _ in range(n_blocks // per_call):
            carry, rec = adv(params_b, keys, carry)
            if cfg.record:
                chunks.append(jax.device_get(rec))
            if bar is not None:
                jax.block_until_ready(carry.k)
                bar.update(per_call * cfg.record_every)
                if t0 is None:
                    t0 = time.perf_counter()
                    bar.set_postfix_str("compiled")  # the rate needs a second chunk; a one-chunk run ends here
                else:
                    done += per_call * cfg.record_every
                    bar.set_postfix_str(f"{batch * done / (time.perf_counter() - t0):.3g} realization-steps/s")
    records = None
    if cfg.record:
        records = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *chunks) if chunks else \
            jax.tree_util.tree_map(lambda x: np.zeros((x.shape[0], 0) + x.shape[1:], x.dtype), carry.rec)
    fin = _cached("finish", _finish_fn, cfg)
    out = jax.device_get(fin(params_b, keys, carry, records))
    out = jax.tree_util.tree_map(lambda x: x[:batch], out)  # drop _spread's padding
    if bar is not None:
        bar.update(cfg.n_steps - bar.n)
        bar.close()
    return out


def result_metrics(res: cl.RunResult, cfg: cl.SimConfig, i: Optional[int] = None) -> dict:
    """metrics.json content for realization ``i`` of a batched result (or an unbatched one)."""
    pick = (lambda x: np.asarray(x)) if i is None else (lambda x: np.asarray(x)[i])
    m = {k: pick(v) for k, v in res.metrics.summary(cfg).items()}
    reason = int(pick(res.health.reason))
    fail_step = int(pick(res.health.fail_step))
    out = {k: m[k].tolist() for k in ("rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "sat_fraction",
                                      "max_abs_tau")}
    out.update(finite=bool(pick(res.health.alive)), p_min=float(m["p_min"]), p_max=float(m["p_max"]),
               fail_reason=cl.FAIL_REASONS[reason],
               fail_time=None if fail_step < 0 else fail_step * cfg.dt)
    return out


def _resolve(config, seed, sim):
    cfg = as_config(config)
    if seed is not None:  # validated as [sim] seed: a whole number in [0, 2^31)
        sim = dict(sim, seed=seed)
    cfg = cfg.with_sim(**sim) if sim else cfg
    cfg.check_initial_state()
    return cfg


def compare(config: Config | str | Mapping | None = None, controllers: Sequence[str] = ("C1", "C2", "C3"),
            seed: Optional[int] = None, progress: bool = False, **sim) -> dict[str, Result]:
    """Run several controllers on the same scenario and the same noise draw, in one batch.

    config: a Config, the path of a TOML file (``load_config``), a mapping of TOML tables
        over MODEL.md's defaults (``{"gains": {"k1": [90, 500]}}``), or None (the defaults).
    controllers: names among "C1", "C2", "C3" (or one string "C1,C3").
    seed: the noise seed, overriding ``[sim] seed``.
    progress: show a progress bar.
    ``sim`` overrides ``[sim]`` keys (duration, dt, noise, record_every, ...).
    Returns ``{controller: Result}``.  Raises ConfigError for bad input, before compiling.
    The variant is data, so the step is compiled once for all controllers.
    """
    from .config import check_controllers
    controllers = check_controllers(controllers, "controllers")  # "C1,C3" as on the command line too
    cfg = _resolve(config, seed, sim)
    scfg = cfg.sim_config()
    params_b = stack_params([cfg.params(c) for c in controllers])
    key = jax.random.PRNGKey(int(cfg.sim["seed"]))
    keys = jnp.stack([key] * len(controllers))
    res = run_batch(params_b, scfg, keys, progress=("simulate " + ",".join(controllers)) if progress else False)
    out = {}
    for i, c in enumerate(controllers):
        rec = {k: np.asarray(v[i]) for k, v in res.records.items()} if res.records is not None else None
        out[c] = Result(controller=c, records=rec, metrics=result_metrics(res, scfg, i), config=cfg,
                        seed=int(cfg.sim["seed"]))
    return out


def simulate(config: Config | str | Mapping | None = None, controller: Optional[str] = None,
             seed: Optional[int] = None, progress: bool = False, **sim) -> Result:
    """Simulate one controller (default: the config's [sim] controller) on one realization.

    ``config``, ``seed``, ``progress`` and the ``[sim]`` overrides are ``compare``'s.
    Returns a ``Result``.
    """
    if controller is not None:
        sim = dict(sim, controller=controller)
    cfg = _resolve(config, seed, sim)
    c = cfg.sim["controller"]
    return compare(cfg, (c,), None, progress)[c]


def write_result(result: Result, out_dir) -> Path:
    """trajectory.npz, metrics.json and config.toml (which repeats the run), atomically.

    config.toml names the controller in [sim] controller, so
    ``hydrojax simulate --config DIR/config.toml`` reruns this very run: bit for bit
    for a run of simulate, to rounding for one of compare's batch (compiled for its size).
    A folder ``hydrojax simulate --out`` would refuse is refused (``ConfigError``, before
    anything is written): one holding another command's results (a sweep's, a tune's, a
    comparison's) or a run inside a comparison's folder.
    """
    return _write_run(result, io.check_out_dir(out_dir, "write_result: out_dir", command="simulate"))


def _write_run(result: Result, out: Path) -> Path:
    """write_result without the folder check: compare's own runs, DIR/C1, ... of its folder."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # an earlier run's files go first: a run without records must not leave its trajectory
    # beside this one's metrics, nor one stopped while writing an earlier run's metrics
    io.clear_outputs(out, "simulate")
    if result.records is not None:
        io.save_npz(out / "trajectory.npz", **result.records)
    io.save_json(out / "metrics.json", {"controller": result.controller, "seed": result.seed, **result.metrics})
    io.atomic_write_text(out / "config.toml", _run_config(result).to_result_toml())
    return out


def load_result(run_dir) -> Result:
    """A run back from the folder ``write_result`` wrote (``hydrojax simulate --out DIR``,
    or one of compare's ``DIR/C1``, ...): records (None without trajectory.npz), metrics
    (JSON's null where a metric was not finite), config and seed.  With the runs of a
    comparison, ``plots.paper_figures`` draws its figures again, byte for byte."""
    import json

    from .config import ConfigError, load_config
    d = Path(run_dir)
    missing = [f for f in ("metrics.json", "config.toml") if not (d / f).is_file()]
    owner = io.out_dir_owner(d) if d.is_dir() else None
    if missing or owner not in (None, "simulate"):
        what = f"it holds the results of `hydrojax {owner}`" if owner else f"no {' or '.join(missing)} there"
        raise ConfigError(f"load_result: {d} is not a run's folder ({what}); `hydrojax simulate --out DIR` "
                          "or one of compare's DIR/C1, DIR/C2, DIR/C3 is")
    metrics = json.loads((d / "metrics.json").read_text())
    controller, seed = metrics.pop("controller"), metrics.pop("seed")
    records = io.load_npz(d / "trajectory.npz") if (d / "trajectory.npz").is_file() else None
    return Result(controller=controller, records=records, metrics=metrics, config=load_config(d / "config.toml"),
                  seed=seed)


def _run_config(result: Result) -> Config:
    return result.config.with_sim(controller=result.controller, seed=result.seed)
