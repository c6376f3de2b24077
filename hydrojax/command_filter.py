"""Second-order command filters (MODEL.md 2.4, eq. 21).

a_c' = a_dc + 2 wc (a - a_c),  a_dc' = wc^2 (a - a_c).  The filtered
derivative used by the control law is the filter state a_dc (the paper's
reading); ``exact=True`` uses a_c' instead, which passes measurement noise
through with gain 2 wc (the spec's rejected alternative, kept as an option).
"""
from __future__ import annotations

import jax.numpy as jnp

from ._pytree import pytree_dataclass

__all__ = ["FilterState", "init_filter", "filter_derivative", "filtered_rate"]


@pytree_dataclass
class FilterState:
    """a_c: (n,) filtered virtual control [that of a: rad/s for a1, N or N m for a2];
    a_dc: (n,) its filtered derivative [a_c's unit per s]."""

    a_c: object
    a_dc: object


def init_filter(a) -> FilterState:
    return FilterState(a_c=a, a_dc=jnp.zeros_like(a))


def filter_derivative(f: FilterState, a, wc) -> FilterState:
    err = a - f.a_c
    return FilterState(a_c=f.a_dc + 2.0 * wc * err, a_dc=wc * wc * err)


def filtered_rate(f: FilterState, a, wc, exact: bool):
    """adot_c: a_dc (default) or the exact derivative of a_c (``exact``)."""
    return f.a_dc + 2.0 * wc * (a - f.a_c) if exact else f.a_dc
