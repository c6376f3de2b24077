"""Frozen dataclasses registered as JAX pytrees (every field an array leaf)."""
from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass whose fields are pytree children."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])
    return cls


def replace(obj, **changes):
    """``dataclasses.replace`` re-exported for brevity."""
    return dataclasses.replace(obj, **changes)
