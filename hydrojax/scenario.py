"""The reference command and the measurement noise (MODEL.md 1.7-1.8)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass
from .params import ScenarioParams

__all__ = ["Command", "command", "Noise", "counter_normals", "draw_noise", "zero_noise"]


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


def _fmix32(h):
    """MurmurHash3's 32-bit finalizer: a bijective avalanche mix of uint32."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def check_key(key, batch: bool = False) -> None:
    """ValueError unless ``key`` is one PRNG key (``batch``: one per realization, a leading
    axis): a raw ``jax.random.PRNGKey`` (2,) uint32 or a typed ``jax.random.key`` ().
    Another array would be read as some other key (its first and last words), and give
    every realization noise no key of its own gives.  Shapes are static: checked at trace time."""
    shape, dtype = tuple(np.shape(key)), getattr(key, "dtype", None)
    typed = dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)
    lead = shape[:1] if batch else ()
    ok = (typed and shape == lead) or (dtype == jnp.uint32 and len(shape) == len(lead) + 1 and shape[-1] == 2)
    if ok and (not batch or shape):
        return
    if batch:
        want = "one key per realization: (B, 2) uint32 (jax.random.split(key, B)) or (B,) typed keys"
        single = (typed and shape == ()) or (dtype == jnp.uint32 and shape == (2,))
        hint = "; this is a single key" if single else ""
        raise ValueError(f"keys: shape {shape}, dtype {dtype}; expected {want}{hint}")
    raise ValueError(f"key: shape {shape}, dtype {dtype}; expected one PRNG key: jax.random.PRNGKey(seed), "
                     "(2,) uint32, or jax.random.key(seed), () (for a batch, hydrojax.run_batch takes one per "
                     "realization)")


def _key_words(key):
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    key = key.astype(jnp.uint32).reshape(-1)
    return key[0], key[-1]


def counter_normals(key, k, m: int, dtype):
    """m standard normals that depend only on (key, k): a counter-based hash + Box-Muller.

    The step's noise is hashed from the realization key and the step index,
    so it is the same whatever the scan blocking, batch size or device
    count.  A threefry draw per step (``jax.random.normal(fold_in(key, k))``)
    gives the same statistics but costs more than the rest of the closed-loop
    step on CPU; this costs a few integer mixes per number.  Uniforms have 32
    random bits (normals reach 6.6 sigma).
    """
    k0, k1 = _key_words(key)
    base = _fmix32(k0 ^ _fmix32(k1 ^ _fmix32(k.astype(jnp.uint32) * jnp.uint32(0x9E3779B9) + jnp.uint32(1))))
    pairs = (m + 1) // 2
    j = jnp.arange(2 * pairs, dtype=jnp.uint32)
    h = _fmix32(_fmix32(base + j * jnp.uint32(0x632BE5AB)) ^ k1)
    # in (0, 1]: log never sees 0 (1 only in float32, where h near 2^32 rounds up: then r = 0)
    u = (h.astype(dtype) + 0.5) * (1.0 / 4294967296.0)
    r = jnp.sqrt(-2.0 * jnp.log(u[:pairs]))
    ang = (2.0 * np.pi) * u[pairs:]
    return jnp.concatenate([r * jnp.cos(ang), r * jnp.sin(ang)])[:m]


def draw_noise(sc: ScenarioParams, key, k, n: int, dtype):
    """Noise of step ``k``: depends only on (key, k), so any blocking of the scan gives the same draw."""
    z = counter_normals(key, k, 3 * n, dtype).reshape(3, n)
    return Noise(q=sc.sigma_q * z[0], Pa=sc.sigma_P * z[1], Pb=sc.sigma_P * z[2])


def zero_noise(n: int, dtype):
    z = jnp.zeros((n,), dtype=dtype)
    return Noise(q=z, Pa=z, Pb=z)
