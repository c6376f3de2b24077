"""The resumable block store of a sweep (``DIR/blocks/``).

A sweep is defined by its manifest (config, distribution, seed, controllers, n,
block size, numerics, pinned values, format and version); each finished block is
one ``block_<j>.npz`` written atomically with the manifest's digest.  Running the
same sweep again reads the finished blocks back; a directory holding blocks of
another sweep is refused, naming what differs.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

import numpy as np

from . import io
from .sweep_summary import METRICS

__all__ = ["FORMAT", "SweepError", "manifest", "digest", "prepare_blocks_dir", "load_block", "block_record",
           "fail_reasons"]

FORMAT = 1  # of the stored blocks: a change refuses to resume older ones


class SweepError(RuntimeError):
    """A sweep cannot run as asked (e.g. DIR holds blocks of a different sweep)."""


def fail_reasons() -> dict:
    """Failure code -> reason (the core's ``closed_loop.FAIL_REASONS``)."""
    from .closed_loop import FAIL_REASONS
    return dict(FAIL_REASONS)


def manifest(cfg, dist, seed, controllers, n, block, numerics, pins) -> dict:
    """What defines a sweep's per-realization results (``pins``: index -> {key: value})."""
    from . import __version__
    pin_txt = json.dumps({str(i): {k: np.asarray(v).tolist() for k, v in sorted(r.items())}
                          for i, r in sorted(pins.items())}, sort_keys=True)
    return {"format": FORMAT, "hydrojax": __version__,
            # the seed is a field of its own (it also sits in [sim]): name it, not "config differs"
            "config_sha256": hashlib.sha256(cfg.with_sim(seed=0).to_toml().encode()).hexdigest(),
            "distribution_sha256": dist.digest(), "seed": int(seed), "controllers": list(controllers),
            "n": int(n), "block": int(block), "numerics": numerics,
            "pins_sha256": hashlib.sha256(pin_txt.encode()).hexdigest()}


def digest(manifest: dict) -> str:
    """sha256 of the manifest: stored in every block, checked when one is read back."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


_WHAT = {"config_sha256": "config (--config/--duration/--dtype)", "distribution_sha256": "distribution",
         "seed": "seed", "controllers": "controllers", "n": "n", "block": "block size",
         "numerics": "numerics (XLA FMA setting / platform)", "hydrojax": "hydrojax version",
         "format": "file format", "pins_sha256": "pinned values"}


def prepare_blocks_dir(bdir: Path, manifest: dict, overwrite: bool, is_main: bool) -> None:
    """Refuse a DIR/blocks of another sweep (naming what differs) unless ``overwrite``, which
    deletes its blocks; process 0 (``is_main``) then writes the manifest."""
    mpath = bdir / "manifest.json"
    if mpath.exists() and not overwrite:
        old = json.loads(mpath.read_text())
        diff = [k for k in sorted(set(old) | set(manifest)) if old.get(k) != manifest.get(k)]
        if diff:
            detail = "; ".join(f"{_WHAT.get(k, k)}: stored {old.get(k)!r}, now {manifest.get(k)!r}"
                               if k in ("seed", "controllers", "n", "block", "numerics", "hydrojax")
                               else f"{_WHAT.get(k, k)} differs" for k in diff)
            raise SweepError(f"{bdir} holds blocks of a different sweep ({detail}). Resume needs the same "
                             "config, distribution, seed, controllers, n, block and dtype; use another --out "
                             "or pass --overwrite to discard the stored blocks")
    if is_main:
        if overwrite and bdir.exists():
            for p in bdir.glob("block_*.npz"):
                p.unlink()
        io.save_json(mpath, manifest, allow_nan=False)


def load_block(path: Path, digest: str, start: int, count: int) -> Optional[dict]:
    """A finished block's arrays, or None where it must be recomputed (unreadable, or another
    start or size); a block of another sweep raises."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception:
        return None  # unreadable (should not happen: blocks are written atomically): recompute
    if str(d.get("_digest", "")) != digest:
        raise SweepError(f"{path} was written by a different sweep (its digest does not match "
                         f"{path.parent / 'manifest.json'}); use another --out or pass --overwrite")
    if int(d["_start"]) != start or d["index"].shape[0] != count:
        return None
    return d


def block_record(controllers, scfg, index, draws, runs) -> dict:
    """The stored arrays of one block (realizations index only, padding dropped)."""
    reasons = fail_reasons()
    m = len(index)
    rec: dict[str, np.ndarray] = {"index": np.asarray(index, np.int64)}
    for k, v in draws.items():
        rec[f"param_{k}"] = np.asarray(v[:m], np.float64)
    for c in controllers:
        summ, health = runs[c]
        alive = np.asarray(health["alive"][:m], bool)
        for name in METRICS:
            v = np.asarray(summ[name][:m], np.float64)
            mask = alive.reshape((m,) + (1,) * (v.ndim - 1))
            rec[f"{c}_{name}"] = np.where(mask, v, np.nan)
        step = np.asarray(health["fail_step"][:m], np.int64)
        code = np.asarray(health["reason"][:m], np.int64)
        rec[f"{c}_finite"] = alive
        rec[f"{c}_fail_code"] = code
        width = max(len(v) for v in reasons.values())  # one string dtype whatever fails
        rec[f"{c}_fail_reason"] = np.asarray([reasons[int(r)] for r in code], dtype=f"<U{width}")
        rec[f"{c}_fail_time"] = np.where(step >= 0, step * scfg.dt, np.nan)
    return rec
