"""Host setup for batched runs: XLA:CPU flags set before JAX starts its backend.

A sweep wants one host device per core (``shard_map`` then splits a block
over both cores of a laptop), XLA:CPU's fused multiply-add contraction off
(LLVM contracts differently for different batch shapes, which would change
the last bits of a realization with the block size) and XLA's YNNPACK
fusions off (slower on the networks' small batched reductions).  Flags only
act before the backend starts, so ``configure_host()`` is the first thing
``hydrojax sweep`` and ``hydrojax tune`` call; ``numerics()`` names what it
chose, for the digest that decides whether stored sweep blocks can be resumed.

The FMA switch is x86's only: XLA's ``--xla_cpu_max_isa`` names x86 instruction
sets, and on other CPUs (ARM: Apple silicon, Graviton) fused multiply-add is
part of the base instruction set, so no flag keeps LLVM from contracting.
There ``configure_host()`` leaves the cap out and ``numerics()`` says
``cpu-fma``: a sweep's bits then hold for its own block size and device count
(which the resume digest records), as on GPUs.
"""
from __future__ import annotations

import os
import platform
import sys
from typing import Optional

__all__ = ["configure_host", "device_count", "numerics", "fma_allowed", "shape_independent", "xla_knows",
           "NO_FMA_ISA", "fma_switchable", "distributed_options", "start_distributed", "DistributedError"]

NO_FMA_ISA = "AVX"  # the widest x86 instruction set without FMA
# the clusters jax.distributed.initialize() detects by itself (its jax/_src/clusters, not opt-in)
AUTO_DETECTED = "SLURM, Open MPI, TPU pods"
_X86 = ("x86_64", "amd64", "x86", "i386", "i686")


def fma_switchable() -> bool:
    """Whether this CPU's FMA contraction can be switched off (an x86 host: see the module docstring)."""
    return platform.machine().lower() in _X86


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # private API moved: assume the worst only if jax is imported
        return "jax" in sys.modules


_YNN_FLAG = "xla_cpu_experimental_ynn_fusion_type"


def xla_knows(flag: str) -> bool:
    """Whether the installed jaxlib defines an XLA flag (XLA aborts on an unknown one).

    jaxlib has no API for this before the backend starts, so the flag's name
    is looked up in its shared library (memory-mapped; the name sits near the
    start, a miss scans the file once).
    """
    import glob
    import importlib.util
    import mmap

    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.origin:
        return False
    libs = sorted(glob.glob(os.path.join(os.path.dirname(spec.origin), "*.so")), key=os.path.getsize, reverse=True)
    for path in libs[:1]:
        try:
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                return m.find(flag.encode()) >= 0
        except (OSError, ValueError):
            return False
    return False


def device_count(text: str) -> int:
    """argparse type of ``--devices``: a whole number >= 1 (left out: one per core)."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= 1 (leave --devices out for one "
                                         "host device per core)")
    return n


def configure_host(devices: Optional[int] = None, allow_fma: bool = False) -> dict:
    """Set ``XLA_FLAGS`` for sweeps before JAX starts its backend.

    Adds ``--xla_force_host_platform_device_count`` (``devices``, default
    ``os.cpu_count()``), unless ``allow_fma`` ``--xla_cpu_max_isa=AVX`` on an
    x86 host (elsewhere there is no such switch: see the module docstring),
    and ``--xla_cpu_experimental_ynn_fusion_type=`` (an empty list: no
    YNNPACK fusions) where the installed XLA has that flag,
    each only when ``XLA_FLAGS`` does not already set it.  XLA:CPU hands the
    networks' small batched reductions (x^T V under vmap, (B, 7, 13) -> (B, 13))
    to YNNPACK, which first materializes the broadcast operand and is ~3x
    slower on them than XLA's own loop; without it the C1 sweep runs 1.31x as
    fast on one pinned core (block 256, float64) and 1.09-1.33x on two host
    devices (block 256-1024).  Returns
    ``{"xla_flags": ..., "applied": bool}``; ``applied`` is False (and nothing
    changes) once the backend has started.
    """
    if devices is not None and (isinstance(devices, bool) or int(devices) != devices or devices < 1):
        raise ValueError(f"devices = {devices!r}: expected a whole number >= 1 (None: one per core)")
    flags = os.environ.get("XLA_FLAGS", "")
    if _backend_started():
        return {"xla_flags": flags, "applied": False}
    add = []
    if "xla_force_host_platform_device_count" not in flags:
        add.append(f"--xla_force_host_platform_device_count={int(devices or os.cpu_count() or 1)}")
    if not allow_fma and "xla_cpu_max_isa" not in flags and fma_switchable():
        add.append(f"--xla_cpu_max_isa={NO_FMA_ISA}")
    if _YNN_FLAG not in flags and xla_knows(_YNN_FLAG):
        add.append(f"--{_YNN_FLAG}=")
    if add:
        os.environ["XLA_FLAGS"] = " ".join([flags] + add).strip()
    return {"xla_flags": os.environ.get("XLA_FLAGS", ""), "applied": True}


class DistributedError(RuntimeError):
    """``jax.distributed.initialize`` failed (its message, on one line)."""


def _check_coordinator(text) -> None:
    from .config import ConfigError
    host, sep, port = str(text).rpartition(":")
    ok = bool(sep and host.strip() and port.isdigit() and 1 <= int(port) <= 65535)
    if not ok:
        raise ConfigError(f"--coordinator {text!r}: expected HOST:PORT of process 0, with PORT in [1, 65535] "
                          "(e.g. --coordinator host0:8476)")


def distributed_options(distributed: bool = False, coordinator: Optional[str] = None,
                        num_processes: Optional[int] = None, process_id: Optional[int] = None) -> Optional[dict]:
    """The keyword arguments of ``jax.distributed.initialize`` for the several-hosts options.

    None (one process) when none is given.  ``--coordinator HOST:PORT`` needs
    ``--num-processes P`` (>= 1) and ``--process-id I`` (0 <= I < P);
    ``--num-processes`` / ``--process-id`` without ``--coordinator`` need
    ``--distributed`` (auto-detected settings, SLURM, Open MPI or TPU pods, which the
    given ones override).  Raises ConfigError naming the option, before JAX
    starts anything.
    """
    from .config import ConfigError
    for flag, v in (("--num-processes", num_processes), ("--process-id", process_id)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(f"{flag} {v!r}: expected a whole number")
    if not (distributed or coordinator is not None or num_processes is not None or process_id is not None):
        return None
    if coordinator is not None:
        _check_coordinator(coordinator)
    if num_processes is not None and num_processes < 1:
        raise ConfigError(f"--num-processes {num_processes}: expected a whole number >= 1 (the number of "
                          "processes, one per host)")
    if process_id is not None and process_id < 0:
        raise ConfigError(f"--process-id {process_id}: expected 0 <= I < P (--num-processes P)")
    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise ConfigError(f"--process-id {process_id}: expected 0 <= I < {num_processes} (--num-processes "
                          f"{num_processes}: processes 0 to {num_processes - 1})")
    if not distributed:
        if coordinator is None:
            given = " and ".join(f for f, v in (("--num-processes", num_processes), ("--process-id", process_id))
                                 if v is not None)
            raise ConfigError(f"{given} needs --coordinator HOST:PORT (the address of process 0), or "
                              f"--distributed to detect the other settings ({AUTO_DETECTED})")
        missing = [f for f, v in (("--num-processes P", num_processes), ("--process-id I", process_id))
                   if v is None]
        if missing:
            raise ConfigError(f"--coordinator needs {' and '.join(missing)} (P >= 1 processes, this one's "
                              f"index 0 <= I < P), or --distributed to detect them ({AUTO_DETECTED})")
    kw = {"coordinator_address": coordinator, "num_processes": num_processes, "process_id": process_id}
    return {k: v for k, v in kw.items() if v is not None}


SHUTDOWN_TIMEOUT_S = 24 * 3600  # how long a finished process waits at exit for the others


def start_distributed(kw: dict) -> None:
    """``jax.distributed.initialize(**kw)`` (``kw`` from ``distributed_options``) with the gloo
    collectives CPU processes need; a failure raises DistributedError, its message on one line.

    The other processes of a sweep are done once its last block is gathered, while process 0
    still computes the traces and writes DIR; at exit they wait for it (JAX's shutdown
    barrier), for ``SHUTDOWN_TIMEOUT_S`` rather than JAX's 300 s.  A process that dies
    still ends the others at once (the coordination service's own error)."""
    import jax
    try:  # CPU processes need a collectives backend (GPUs and TPUs bring their own)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:
        pass
    try:
        jax.distributed.initialize(**{"shutdown_timeout_seconds": SHUTDOWN_TIMEOUT_S, **kw})
    except Exception as exc:  # JAX raises ValueError / RuntimeError / XlaRuntimeError here
        what = ", ".join(f"{k}={v!r}" for k, v in kw.items()) or "auto-detected settings"
        msg = " ".join(str(exc).split()).rstrip(".") or type(exc).__name__
        if len(msg) > 400:
            msg = msg[:400] + " ..."
        hint = ("" if kw.get("coordinator_address") else
                "; off a SLURM or Open MPI job or a TPU pod give --coordinator HOST:PORT"
                " --num-processes P --process-id I")
        raise DistributedError(f"jax.distributed.initialize({what}) failed: {msg}{hint}") from None


def numerics() -> str:
    """What decides the last bits of a realization's arithmetic (part of the resume digest)."""
    import jax
    platform = jax.default_backend()
    if platform != "cpu":
        return platform
    import re
    flags = os.environ.get("XLA_FLAGS", "")
    isa = re.findall(r"--xla_cpu_max_isa=(\S+)", flags)
    ynn = re.findall(r"--xla_cpu_experimental_ynn_fusion_type=(\S*)", flags)
    off = fma_switchable() and isa and isa[-1].upper() in ("SSE4_2", "AVX")  # an x86 cap below FMA
    base = "cpu-no-fma" if off else "cpu-fma"
    # YNNPACK's reductions may add in another order than XLA's loops.
    return base + ("-no-ynn" if ynn and not ynn[-1] else "")


def fma_allowed(numerics_name: Optional[str]) -> bool:
    """Whether a ``numerics()`` name allows FMA contraction (whose last bits depend on the
    batch shape: block size and device count); False for None (unknown)."""
    return (numerics_name or "").startswith("cpu-fma")


def shape_independent(numerics_name: Optional[str]) -> bool:
    """Whether a ``numerics()`` name keeps a realization's bits independent of the batch
    shape (block size and device count): XLA:CPU with FMA contraction off only (True for
    None, unknown, as before the name was recorded).  XLA:GPU has no such switch (it
    contracts multiply-adds and picks kernels, unrolling and tiling by shape), so a GPU
    sweep is reproducible bit for bit on its own block size and device count only."""
    return numerics_name is None or numerics_name.startswith("cpu-no-fma")
