"""Atomic writes: every kept result goes to a temp file in the same folder, then is renamed."""
from __future__ import annotations

import io as _io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["check_out_dir", "out_dir_owner", "atomic_write_bytes", "atomic_write_text", "jsonable", "save_json", "npz_bytes", "save_npz", "load_npz"]


# What each command leaves in its --out, by a file only that command writes there
# (compare's C1/, C2/, ... folders each look like a simulate folder, and are one).
OUTPUT_SIGNATURES = {
    "simulate": ("trajectory.npz",),
    "compare": ("metrics.md",),
    "sweep": ("sweep.json", "realizations.npz", "blocks/manifest.json"),
    "tune": ("checkpoint.npz", "history.csv", "tuned_gains.toml"),
}


def out_dir_owner(path) -> str | None:
    """The command whose results ``path`` holds (by OUTPUT_SIGNATURES), or None."""
    path = Path(path)
    for command, files in OUTPUT_SIGNATURES.items():
        if any((path / f).exists() for f in files):
            return command
    return None


def check_out_dir(path, option: str = "--out", command: str | None = None) -> Path:
    """Refuse an output folder that cannot be one, before any work is done.

    ``path`` may not exist yet (it is created when the first result is written);
    what exists of it must be folders, and the nearest existing one writable.
    With ``command``, a folder holding another command's results is refused too:
    writing there would mix the two, and leave a config.toml that no longer made
    the other files.  Raises ``ConfigError`` naming ``option``.
    """
    from .config import ConfigError  # here: config imports the simulator, io must stay light

    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == path else f"is inside {p}, which is a file"
                raise ConfigError(f"{option} {path} {what}; expected a folder (created if missing)")
            if not os.access(p, os.W_OK | os.X_OK):
                raise ConfigError(f"{option} {path}: {p} is not writable")
            break
    owner = out_dir_owner(path) if command is not None and path.is_dir() else None
    if owner is not None and owner != command:
        raise ConfigError(f"{option} {path} holds the results of `hydrojax {owner}`; `hydrojax {command}` "
                          "would mix its files with them: choose another folder")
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
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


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


def save_json(path, obj, allow_nan: bool = True) -> Path:
    """``obj`` as indented JSON, atomically; ``allow_nan=False``: strict JSON (NaN raises)."""
    return atomic_write_text(path, json.dumps(jsonable(obj), indent=2, allow_nan=allow_nan) + "\n")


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
