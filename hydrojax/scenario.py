"""The reference command and the measurement noise (MODEL.md 1.7-1.8)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass
from .params import ScenarioParams

__all__ = ["Command", "command", "Noise", "draw_noise", "zero_noise"]


@pytree_dataclass
class Command:
    """q: (n,) desired angle [rad]; qd: (n,) its rate [rad/s]; qdd: (n,) its acceleration [rad/s^2]."""

    q: object
    qd: object
    qdd: object


def command(sc: ScenarioParams, t):
    """q_d = offset + amp (1 - exp(-rate t)) f(freq t), f = sin on even joints, cos on odd.

    First and second derivatives are analytic.
    """
    n = sc.cmd_amp.shape[0]
    is_sin = np.arange(n) % 2 == 0  # static: joint 1 sin, joint 2 cos (sec. 1.7)
    wt = sc.cmd_freq * t
    s, c = jnp.sin(wt), jnp.cos(wt)
    f = jnp.where(is_sin, s, c)
    f1 = jnp.where(is_sin, c, -s)  # d f / d(wt)
    f2 = -f
    ex = jnp.exp(-sc.cmd_rate * t)
    e0 = 1.0 - ex
    e1 = sc.cmd_rate * ex
    e2 = -sc.cmd_rate * e1
    a, w = sc.cmd_amp, sc.cmd_freq
    return Command(q=sc.cmd_offset + a * e0 * f,
                   qd=a * (e1 * f + e0 * w * f1),
                   qdd=a * (e2 * f + 2.0 * e1 * w * f1 + e0 * w * w * f2))


@pytree_dataclass
class Noise:
    """Measurement noise held through one step: q: (n,) [rad]; Pa, Pb: (n,) [Pa]."""

    q: object
    Pa: object
    Pb: object


def draw_noise(sc: ScenarioParams, key, k, n: int, dtype):
    """Noise of step ``k``: depends only on (key, k), so any blocking of the scan gives the same draw."""
    z = jax.random.normal(jax.random.fold_in(key, k), (3, n), dtype=dtype)
    return Noise(q=sc.sigma_q * z[0], Pa=sc.sigma_P * z[1], Pb=sc.sigma_P * z[2])


def zero_noise(n: int, dtype):
    z = jnp.zeros((n,), dtype=dtype)
    return Noise(q=z, Pa=z, Pb=z)
