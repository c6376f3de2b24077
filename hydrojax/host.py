"""Host setup for batched runs: XLA:CPU flags set before JAX starts its backend.

A sweep wants one host device per core (``shard_map`` then splits a block
over both cores of a laptop), XLA:CPU's fused multiply-add contraction off
(LLVM contracts differently for different batch shapes, which would change
the last bits of a realization with the block size) and XLA's YNNPACK
fusions off (slower on the networks' small batched reductions).  Flags only
act before the backend starts, so ``configure_host()`` is the first thing
``hydrojax sweep`` and ``hydrojax tune`` call; ``numerics()`` names what it
chose, for the digest that decides whether stored sweep blocks can be resumed.
"""
from __future__ import annotations

import os
import sys
from typing import Optional

__all__ = ["configure_host", "device_count", "numerics", "xla_knows", "NO_FMA_ISA"]

NO_FMA_ISA = "AVX"  # the widest x86 instruction set without FMA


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
    ``os.cpu_count()``), unless ``allow_fma`` ``--xla_cpu_max_isa=AVX`` (see
    the module docstring), and ``--xla_cpu_experimental_ynn_fusion_type=``
    (an empty list: no YNNPACK fusions) where the installed XLA has that flag,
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
    if not allow_fma and "xla_cpu_max_isa" not in flags:
        add.append(f"--xla_cpu_max_isa={NO_FMA_ISA}")
    if _YNN_FLAG not in flags and xla_knows(_YNN_FLAG):
        add.append(f"--{_YNN_FLAG}=")
    if add:
        os.environ["XLA_FLAGS"] = " ".join([flags] + add).strip()
    return {"xla_flags": os.environ.get("XLA_FLAGS", ""), "applied": True}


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
    base = "cpu-no-fma" if isa and isa[-1].upper() in ("SSE4_2", "AVX") else "cpu-fma"
    # YNNPACK's reductions may add in another order than XLA's loops.
    return base + ("-no-ynn" if ynn and not ynn[-1] else "")

