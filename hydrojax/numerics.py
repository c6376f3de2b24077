"""Gradient-safe numerics shared by every module.

Everything here is differentiable at every point the closed loop can reach:
no ``sqrt'(0)``, no ``0/0`` in a branch that ``where`` discards (the
double-``where`` trick), and closed-form small linear solves that XLA fuses
instead of calling LAPACK once per realization.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["matvec", "vecmat", "colsum", "rt", "safe_sqrt", "clip", "frobenius_project", "solve_small", "safe_div", "jump_basis"]


def matvec(a, x):
    """``a @ x`` for a small matrix, as multiply-and-sum.

    XLA:CPU fuses the product with its producers; a tiny ``dot`` (batched
    under vmap) is a separate library call per use.
    """
    return jnp.sum(a * x[None, :], axis=-1)


def vecmat(x, a):
    """``x @ a`` (equivalently ``a.T @ x``) as multiply-and-sum."""
    return jnp.sum(x[:, None] * a, axis=0)


def colsum(a):
    """Sum over the first (small) axis."""
    return jnp.sum(a, axis=0)


def rt(x, d):
    """Signed smooth orifice root ``x / (x^2 + d^2)^(1/4)``.

    Equals ``sign(x) sqrt|x|`` for ``|x| >> d`` and is finite, with a finite
    derivative (``1/sqrt(d)``), at ``x = 0``.  ``d`` is in the units of ``x``.
    """
    return x * jax.lax.rsqrt(jnp.sqrt(x * x + d * d))


def safe_sqrt(x, floor=1e-12):
    """``sqrt(max(x, floor))`` whose gradient is finite everywhere (0 below the floor)."""
    ok = x > floor
    return jnp.sqrt(jnp.where(ok, x, floor))


def clip(x, lo, hi):
    """Hard saturation; its gradient is 1 inside ``(lo, hi)``, 0 outside and 1/2 at
    exactly ``lo`` or ``hi`` (JAX's maximum/minimum split a tie's cotangent)."""
    return jnp.minimum(jnp.maximum(x, lo), hi)


def safe_div(num, den, eps):
    """``num / den`` where ``|den| > eps``, else 0, with a NaN-free gradient.

    Choose ``eps`` so that ``num / den**2`` stays finite where ``|den| > eps``: with
    ``eps = 0`` a tiny nonzero ``den`` overflows the derivative even where an outer
    ``where`` discards the quotient (and 0 x inf is NaN in reverse mode)."""
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def frobenius_project(m, m_max):
    """Scale ``m`` back onto the Frobenius ball of radius ``m_max``.

    ``m * min(1, m_max / ||m||_F)``.  The norm is only taken where it exceeds
    the radius, so ``m = 0`` (every network's initial W) has a clean gradient.
    """
    sq = jnp.sum(m * m)
    outside = sq > m_max * m_max
    scale = jnp.where(outside, m_max * jnp.where(outside, sq, 1.0) ** -0.5, 1.0)
    return m * scale


def solve_small(a, b):
    """Solve ``a x = b`` for a small square ``a`` (closed form for n <= 2).

    ``b`` may be a vector (n,) or a matrix (n, k).  Cramer's rule is exact to
    rounding for the well-conditioned inertia matrices here and, unlike a
    batched LU call, fuses with the rest of the step on CPU.
    """
    n = a.shape[-1]
    if n == 1:
        return b / a[0, 0]
    if n == 2:
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        return jnp.stack([a[1, 1] * b[0] - a[0, 1] * b[1], a[0, 0] * b[1] - a[1, 0] * b[0]]) / det
    return jnp.linalg.solve(a, b)


def jump_basis(s, n_powers):
    """Selmic-Lewis jump basis ``[1, step(s), g, g^2, ..., g^n_powers]``.

    ``g = 1 - exp(-s)`` for ``s > 0`` and 0 otherwise; ``step(s) = 1`` for
    ``s > 0``.  Returns shape ``s.shape + (n_powers + 2,)``.  The exponential
    only ever sees ``s >= 0`` so neither value nor gradient overflows.
    """
    pos = s > 0
    g = jnp.where(pos, 1.0 - jnp.exp(-jnp.where(pos, s, 0.0)), 0.0)
    powers = [g ** p for p in range(1, n_powers + 1)]
    one = jnp.ones_like(s)
    return jnp.stack([one, pos.astype(s.dtype)] + powers, axis=-1)
