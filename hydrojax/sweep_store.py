"""The resumable block store of a sweep (``DIR/blocks/``).

A sweep is defined by its manifest (config, distribution, seed, controllers, n,
block size, numerics, pinned values, format and version); each finished block is
one ``block_<j>.npz`` written atomically with the manifest's digest.  Running the
same sweep again reads the finished blocks back; a directory holding blocks of
another sweep is refused, naming what differs.  ``requested.json`` beside the
manifest records the ``--block`` the sweep was asked for, so that a resume on
another device count (which rounds ``--block`` up to another multiple) can run
the stored block size instead (``resume_block``): results do not depend on it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

import numpy as np

from . import io
from .sweep_summary import METRICS

__all__ = ["FORMAT", "SweepError", "manifest", "config_digest", "check_files_made_it", "digest",
           "prepare_blocks_dir", "load_block", "block_record", "fail_reasons", "effective_block",
           "resume_devices", "record_request", "resume_block"]

FORMAT = 1  # of the stored blocks: a change refuses to resume older ones
REQUEST = "requested.json"  # beside manifest.json: the --block values the stored sweep was run with


class SweepError(RuntimeError):
    """A sweep cannot run as asked (e.g. DIR holds blocks of a different sweep)."""


def fail_reasons() -> dict:
    """Failure code -> reason (the core's ``closed_loop.FAIL_REASONS``)."""
    from .closed_loop import FAIL_REASONS
    return dict(FAIL_REASONS)


def manifest(cfg, dist, seed, controllers, n, block, numerics, pins, devices=None) -> dict:
    """What defines a sweep's per-realization results (``pins``: index -> {key: value});
    ``devices``, the device count, where the numerics make it matter (FMA contraction,
    GPUs: ``hydrojax.host.shape_independent``), else None and left out."""
    from . import __version__
    pin_txt = json.dumps({str(i): {k: np.asarray(v).tolist() for k, v in sorted(r.items())}
                          for i, r in sorted(pins.items())}, sort_keys=True)
    out = {"format": FORMAT, "hydrojax": __version__,
           # the seed is a field of its own (it also sits in [sim]): name it, not "config differs"
           "config_sha256": config_digest(cfg),
           "distribution_sha256": dist.digest(), "seed": int(seed), "controllers": list(controllers),
           "n": int(n), "block": int(block), "numerics": numerics,
           "pins_sha256": hashlib.sha256(pin_txt.encode()).hexdigest()}
    if devices is not None:
        out["devices"] = int(devices)
    return out


def config_digest(cfg) -> str:
    """sha256 of a sweep's config, its seed left out (the manifest names the seed itself)."""
    return hashlib.sha256(cfg.with_sim(seed=0).to_toml().encode()).hexdigest()


def check_files_made_it(out: Path, cfg, dist, info: dict) -> None:
    """Refuse a finished sweep's DIR whose config.toml or distribution.toml is not the one
    that made its realizations (edited, or written over) by the digests of sweep.json's
    manifest; a sweep of another hydrojax version (whose config text differs) is taken as is."""
    from . import __version__
    m = info.get("manifest") or {}
    if m.get("hydrojax") != __version__:
        return
    for what, name, got in (("config_sha256", "config.toml", config_digest(cfg)),
                            ("distribution_sha256", "distribution.toml", dist.digest())):
        if what in m and m[what] != got:
            raise SweepError(f"{out / name} is not the file that made this sweep (its digest differs from "
                             f"sweep.json's manifest): the realizations no longer follow from it; restore it or "
                             "run the sweep again")


def digest(manifest: dict) -> str:
    """sha256 of the manifest: stored in every block, checked when one is read back."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


_WHAT = {"config_sha256": "config (--config/--duration/--dtype)", "distribution_sha256": "distribution",
         "seed": "seed", "controllers": "controllers", "n": "n", "block": "block size",
         "numerics": "numerics (XLA FMA setting / platform)", "hydrojax": "hydrojax version",
         "format": "file format", "pins_sha256": "pinned values",
         "devices": "device count (it moves the last bits under FMA contraction and on GPUs)"}


def effective_block(block: int, n: int, ndev: int) -> int:
    """Realizations per block as a sweep of n runs them on ndev devices (``montecarlo.sweep``):
    ``block`` capped at n, rounded up to whole blocks per device."""
    return -(-min(int(block), int(n)) // int(ndev)) * int(ndev)


def resume_devices(stored: int, n: int) -> list[int]:
    """The device counts on which ``--block stored`` makes blocks of ``stored`` realizations again
    (the divisors d of ``stored`` with stored - d < n)."""
    return [d for d in range(1, int(stored) + 1) if int(stored) % d == 0 and effective_block(stored, n, d) == stored]


def _counts(ds: list[int]) -> str:
    ds = [str(d) for d in ds]
    if len(ds) > 12:
        ds = ds[:11] + ["...", ds[-1]]
    return ds[0] if len(ds) == 1 else ", ".join(ds[:-1]) + " or " + ds[-1]


def _resume_hint(stored: int, n: int) -> str:
    """Which --block / device counts resume blocks of ``stored`` realizations of a sweep of n."""
    ds = resume_devices(stored, n)
    return (f"they resume with --block {stored} on {_counts(ds)} device{'s' if ds != [1] else ''} (--devices N "
            "sets the host device count unless XLA_FLAGS does; results do not depend on the block size or "
            "device count)")


CONFIG_NAME = "config.toml"  # beside manifest.json: the config its digest is of (to name what changed)


def _config_changes(bdir: Path, config_toml: Optional[str], limit: int = 4) -> str:
    """'[sim] duration: stored 0.05, now 0.1; ...' between the config stored beside the
    manifest and ``config_toml`` (the seed left out, as the digest leaves it), or ""."""
    import tomllib
    try:
        old = tomllib.loads((bdir / CONFIG_NAME).read_text())
        new = tomllib.loads(config_toml or "")
    except (OSError, ValueError):
        return ""
    def flat(t):
        return {f"[{s}] {k}": repr(v) for s, table in t.items() if isinstance(table, dict)
                for k, v in table.items() if (s, k) != ("sim", "seed")}

    return io.changed_settings(flat(old), flat(new), limit)


def prepare_blocks_dir(bdir: Path, manifest: dict, overwrite: bool, is_main: bool,
                       config_toml: Optional[str] = None) -> None:
    """Refuse a DIR/blocks of another sweep (naming what differs) unless ``overwrite``, which
    deletes its blocks and the results made from them; process 0 (``is_main``) then writes the
    manifest.  A manifest with no block beside it is simply replaced.  Where only the block
    size differs (another device count rounds ``--block`` up to another multiple), the message
    says which ``--block`` and device counts resume the stored blocks.  A manifest that cannot
    be read (damaged outside hydrojax, which writes it atomically) is written again: each
    block carries the digest of its sweep (``load_block``), which keeps another sweep's out.
    ``config_toml``, the sweep's config as text, is kept beside the manifest, so that a
    config that differs is named key by key rather than by its digest."""
    mpath = bdir / "manifest.json"
    # a manifest with no block beside it (a sweep stopped while compiling) holds nothing to resume
    stored_blocks = any(bdir.glob("block_*.npz")) if bdir.is_dir() else False
    old = _read_json(mpath) if mpath.exists() and not overwrite and stored_blocks else None
    if isinstance(old, dict):
        diff = [k for k in sorted(set(old) | set(manifest)) if old.get(k) != manifest.get(k)]
        stored = old.get("block")
        if diff == ["block"] and _is_count(stored) and _is_count(manifest.get("n")):
            raise SweepError(f"{bdir} holds blocks of this sweep of {stored} realizations each, but this run asks "
                             f"for blocks of {manifest['block']} (--block, at most --n, rounded up to whole blocks "
                             f"per device): {_resume_hint(stored, manifest['n'])}; or use another --out, or pass "
                             "--overwrite to discard the stored blocks")
        if diff:
            changes = _config_changes(bdir, config_toml) if "config_sha256" in diff else ""
            detail = "; ".join(f"{_WHAT.get(k, k)}: stored {old.get(k)!r}, now {manifest.get(k)!r}"
                               if k in ("seed", "controllers", "n", "block", "numerics", "hydrojax", "devices")
                               else f"config: {changes}" if k == "config_sha256" and changes
                               else f"{_WHAT.get(k, k)} differs" for k in diff)
            raise SweepError(f"{bdir} holds blocks of a different sweep ({detail}). Resume needs the same "
                             "config, distribution, seed, controllers, n, block and dtype; use another --out "
                             "or pass --overwrite to discard the stored blocks")
    if is_main:
        if overwrite and bdir.exists():
            for p in bdir.glob("block_*.npz"):
                p.unlink()
            (bdir / REQUEST).unlink(missing_ok=True)
            # and the discarded sweep's results: stopped before it writes its own, this sweep
            # must not leave the folder looking like the one it replaces
            io.clear_outputs(bdir.parent, "sweep")
        if config_toml is not None:
            io.atomic_write_text(bdir / CONFIG_NAME, config_toml)
        io.save_json(mpath, manifest)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _is_int(v) -> bool:
    """An int read from a stored JSON file (true is an int to Python, and no block size)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _is_count(v) -> bool:
    """A whole number of realizations, blocks or devices: an int (no bool), at least 1."""
    return _is_int(v) and v >= 1


def _requested(bdir: Path, stored_manifest: dict) -> list[int]:
    """The --block values recorded for the sweep of ``stored_manifest`` (none for another one)."""
    rec = _read_json(bdir / REQUEST)
    if not isinstance(rec, dict) or rec.get("manifest_sha256") != digest(stored_manifest):
        return []
    return [b for b in rec.get("requested_blocks", []) if _is_int(b)]


def record_request(bdir: Path, block: int) -> None:
    """Note beside ``bdir/manifest.json`` that its sweep was asked for with ``--block block`` (the
    command line calls this once a block of the sweep is stored; ``resume_block`` reads it)."""
    m = _read_json(bdir / "manifest.json")
    if not isinstance(m, dict):
        return
    blocks = _requested(bdir, m)
    if int(block) not in blocks:
        io.save_json(bdir / REQUEST, {"manifest_sha256": digest(m), "requested_blocks": blocks + [int(block)]})


def resume_block(bdir: Path, n, block, ndev: int) -> tuple:
    """The ``block`` to run a sweep of n with on ndev devices so that it resumes ``bdir``: the
    user's, or -- where the stored sweep was asked for with this very ``--block`` (recorded by
    ``record_request``) on another device count, and ndev devices can run the stored block
    size -- the stored block size (results are bitwise the same for any block size and device
    count).  Returns (block, note); the note (empty: nothing adopted) says what was adopted.
    Anything else is left to ``prepare_blocks_dir``, which refuses it naming what resumes it."""
    m = _read_json(Path(bdir) / "manifest.json")
    if (not isinstance(m, dict) or not (_is_count(n) and _is_count(block) and _is_count(ndev)) or m.get("n") != n
            or not _is_count(m.get("block"))):
        return block, ""
    stored = m["block"]
    now = effective_block(block, n, ndev)
    if now == stored or block not in _requested(Path(bdir), m) or effective_block(stored, n, ndev) != stored:
        return block, ""
    return stored, (f"resuming the stored blocks of {stored} realizations (--block {block} on {ndev} device(s) "
                    f"would make blocks of {now}; results do not depend on the block size)")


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
