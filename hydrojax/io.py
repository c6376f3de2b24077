"""Results on disk: every kept result goes to a temp file in the same folder, then is
renamed; which folder a command may write (``check_out_dir``), what a rerun there removes
(``clear_outputs``), and the versions written with results (``versions``)."""
from __future__ import annotations

import functools
import io as _io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["check_out_dir", "out_dir_owner", "clear_outputs", "changed_settings", "OUTPUT_FILES", "versions",
           "versions_comment", "atomic_write_bytes", "atomic_write_text", "jsonable", "save_json", "npz_bytes",
           "save_npz", "load_npz"]


# What each command leaves in its --out, by a file only that command writes there
# (compare's C1/, C2/, ... folders each look like a simulate folder, and are one).
OUTPUT_SIGNATURES = {
    "simulate": ("trajectory.npz",),
    "compare": ("metrics.md",),
    "sweep": ("sweep.json", "realizations.npz", "blocks/manifest.json"),
    "tune": ("checkpoint.npz", "history.csv", "tuned_gains.toml"),
}


# Every file each command may write in its --out (glob patterns).  A command run again
# into a folder of its own first removes those of them it will not write again
# (``clear_outputs``), so a folder never holds one run's files beside another's:
# a sweep run without traces must not leave the last run's traces.npz, a compare of
# a one-link arm the link-2 figures.  Nothing else in the folder is touched.
OUTPUT_FILES = {
    "simulate": ("trajectory.npz", "metrics.json", "config.toml"),
    "compare": ("metrics.json", "metrics.md", "config.toml", "fig[0-9][0-9]_*.png"),  # + the runs' folders
    "sweep": ("realizations.npz", "realizations.csv", "summary.json", "summary.md", "config.toml",
              "distribution.toml", "sweep.json", "traces.npz", "cdf_rms_e1_late.png", "sensitivity_*.png",
              "worst_trajectory.png", "paired_rms_e1_late.png"),  # blocks/ is the resume state, kept (prepare_blocks_dir)
    # in the order tune's report lists them (tuning.run.RESULT_FILES)
    "tune": ("tuned_gains.toml", "tuned_config.toml", "start_config.toml", "tuning.toml", "distribution.toml",
             "history.csv", "checkpoint.npz", "cost.json", "heldout.npz", "tracking.npz", "summary.json",
             "loss.png", "tracking.png", "cdf_rms_e1_late.png", "report.md"),
}


def changed_settings(before, now, limit: int = 4) -> str:
    """'key: stored a, now b; ...' for each key whose value differs between two flat
    mappings of setting -> text (a key missing on one side reads '(none)'), at most ``limit``
    of them and '(and N more)': how a refused resume names what changed."""
    diff = [k for k in sorted(set(before) | set(now)) if before.get(k) != now.get(k)]
    shown = "; ".join(f"{k}: stored {before.get(k, '(none)')}, now {now.get(k, '(none)')}" for k in diff[:limit])
    return shown + (f" (and {len(diff) - limit} more)" if len(diff) > limit else "")


def clear_outputs(path, command: str, keep=()) -> list[str]:
    """Remove the files of ``command``'s OUTPUT_FILES in ``path`` but those in ``keep``.

    ``keep``: paths relative to ``path`` (what this run wrote or will write).  For
    compare, also the simulate files of its run folders (``C1/``, ...; a folder left
    empty goes too).  Returns the removed paths, relative to ``path``.
    """
    path = Path(path)
    if not path.is_dir():
        return []
    keep = {Path(k).as_posix() for k in keep}
    patterns = list(OUTPUT_FILES[command])
    if command == "compare":
        patterns += [f"{d.name}/{f}" for d in sorted(path.iterdir()) if d.is_dir() and _is_run_folder(d)
                     for f in OUTPUT_FILES["simulate"]]
    gone = []
    for pattern in patterns:
        for f in sorted(path.glob(pattern)):
            rel = f.relative_to(path).as_posix()
            if f.is_file() and rel not in keep:
                f.unlink()
                gone.append(rel)
    for d in sorted({path / Path(g).parent for g in gone if "/" in g}):
        if not any(d.iterdir()):
            d.rmdir()
    return gone


def _is_run_folder(d: Path) -> bool:
    return out_dir_owner(d) == "simulate" or ((d / "metrics.json").is_file() and (d / "config.toml").is_file())


def versions() -> dict:
    """The versions that decide a result's last bits and its figures' bytes (written with results)."""
    return dict(_versions())


@functools.lru_cache(maxsize=None)  # a process's versions do not change: look them up once
def _versions() -> dict:
    import platform
    import sys
    from importlib import metadata

    from . import __version__

    out = {"hydrojax": __version__, "python": sys.version.split()[0], "machine": platform.machine()}
    for dist in ("jax", "jaxlib", "numpy", "optax", "matplotlib"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def versions_comment() -> str:
    """``versions()`` as a TOML comment line, for the head of a results folder's config."""
    v = versions()
    made = ", ".join(f"{k} {v[k]}" for k in ("jax", "jaxlib", "numpy", "optax", "matplotlib") if v.get(k))
    return f"# made by hydrojax {v['hydrojax']} with {made}, Python {v['python']} ({v['machine']})\n"


def out_dir_owner(path) -> str | None:
    """The command whose results ``path`` holds (by OUTPUT_SIGNATURES), or None."""
    path = Path(path)
    for command, files in OUTPUT_SIGNATURES.items():
        if any((path / f).exists() for f in files):
            return command
    return None


def folder_arg(text: str) -> Path:
    """argparse type of ``--out``: a folder name (an empty one would be the current folder)."""
    if not text.strip():
        import argparse
        raise argparse.ArgumentTypeError(f"{text!r}: expected a folder name (created if missing)")
    return Path(text)


def check_out_dir(path, option: str = "--out", command: str | None = None) -> Path:
    """Refuse an output folder that cannot be one, before any work is done.

    ``path`` may not exist yet (it is created when the first result is written);
    what exists of it must be folders, and the nearest existing one writable.
    With ``command``, a folder holding another command's results is refused too:
    writing there would mix the two, and leave a config.toml that no longer made
    the other files.  Raises ``ConfigError`` naming ``option``.
    """
    from .config import ConfigError  # here: config imports the simulator, io must stay light

    if not str(path).strip():  # Path("") is the current folder
        raise ConfigError(f"{option} {str(path)!r}: expected a folder name (created if missing)")
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == path else f"is inside {p}, which is a file"
                raise ConfigError(f"{option} {path} {what}; expected a folder (created if missing)")
            if not os.access(p, os.W_OK | os.X_OK):
                raise ConfigError(f"{option} {path}: {p} is not writable")
            # os.access trusts the permission bits (always "yes" for root); only making
            # something there shows that /proc, a read-only mount, ... would refuse it
            try:
                os.rmdir(tempfile.mkdtemp(dir=p, prefix=".hydrojax-probe-"))
            except OSError as exc:
                raise ConfigError(f"{option} {path}: cannot create anything in {p} ({exc.strerror})") from None
            break
    owner = out_dir_owner(path) if command is not None and path.is_dir() else None
    if owner is not None and owner != command:
        raise ConfigError(f"{option} {path} holds the results of `hydrojax {owner}`; `hydrojax {command}` "
                          "would mix its files with them: choose another folder")
    # A folder inside a compare folder is that comparison's: replacing a run there would leave
    # the comparison's metrics and figures describing a run that is no longer there, and a
    # comparison there (metrics.json beside config.toml) would be taken for one of its runs,
    # half deleted when the outer comparison is run again.
    parent = out_dir_owner(path.parent) if command is not None and path.parent.is_dir() else None
    if parent == "compare":
        what = "be taken for one of its runs" if command == "compare" else "replace one of its runs"
        raise ConfigError(f"{option} {path} is inside {path.parent}, which holds the results of "
                          f"`hydrojax compare`; `hydrojax {command}` would {what}: choose another folder")
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results are ordinary files
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (POSIX); a no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(x):
    """Plain-Python (JSON-ready) copy of nested dicts/lists of arrays and numpy scalars."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or hasattr(x, "__array__"):
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def _null_nonfinite(x):
    if isinstance(x, dict):
        return {k: _null_nonfinite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_null_nonfinite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def save_json(path, obj, allow_nan: bool = False) -> Path:
    """``obj`` as indented, strict JSON, atomically: a NaN or infinite number is written as
    ``null`` (what every JSON reader accepts), unless ``allow_nan`` keeps Python's ``NaN``."""
    data = jsonable(obj) if allow_nan else _null_nonfinite(jsonable(obj))
    return atomic_write_text(path, json.dumps(data, indent=2, allow_nan=allow_nan) + "\n")


def npz_bytes(arrays) -> bytes:
    """A compressed .npz whose bytes depend only on the arrays (fixed zip timestamps, sorted names),
    so a repeated run or a resumed sweep writes byte-identical files."""
    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            arr = np.asarray(arrays[name])
            if arr.dtype == object:
                raise TypeError(f"{name}: object arrays are not stored")
            b = _io.BytesIO()
            np.lib.format.write_array(b, arr, allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, b.getvalue())
    return buf.getvalue()


def save_npz(path, **arrays) -> Path:
    return atomic_write_bytes(path, npz_bytes(arrays))


def load_npz(path) -> dict:
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}
