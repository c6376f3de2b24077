"""Multilayer neural networks and the jump-function network (MODEL.md 2.1, 2.8).

Two-layer networks ``F = W^T [1; tanh(V^T x)]`` with tunable hidden width,
and the fixed-feature jump network ``Fdc_i = Wdc[:, i]^T psi_dc(s_i)``.
Weights adapt by the sigma-modified gradient laws of Theorem 1 and are kept
in Frobenius balls by ``project`` after every integration step.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import numerics
from ._pytree import pytree_dataclass

__all__ = ["NetworkState", "quasi_random_weights", "init_networks", "forward", "jump_features",
           "N_JUMP_FEATURES", "JUMP_SCALE", "mlp_rates", "project", "network_inputs"]

N_JUMP_POWERS = 12
N_JUMP_FEATURES = N_JUMP_POWERS + 2  # [1, step, g, ..., g^12]
JUMP_SCALE = 1e6  # [Pa] s = Pab / 1e6


@pytree_dataclass
class NetworkState:
    """W2: (1+h2, n); V2: (1+2n, h2); W3: (1+h3, n); V3: (1+3n, h3); Wdc: (14, n).

    Units: V2, V3 act on the mixed-unit inputs x2, x3 of MODEL.md 2.1 (no single
    unit); W2 carries F2hat's [rad/s^2], W3 and Wdc F3hat's and Fdchat's
    [N/s or N m/s] (hidden outputs and jump features are [-]).
    """

    W2: object
    V2: object
    W3: object
    V3: object
    Wdc: object


def quasi_random_weights(a: int, b: int) -> np.ndarray:
    """V[i, j] = sin(12.9898 (i+1) + 78.233 (j+1)) / sqrt(a): a fixed draw anyone can reproduce."""
    i = np.arange(a)[:, None] + 1.0
    j = np.arange(b)[None, :] + 1.0
    return np.sin(12.9898 * i + 78.233 * j) / np.sqrt(a)


def init_networks(n: int, hidden2: int, hidden3: int, dtype, V2=None, V3=None) -> NetworkState:
    """W = 0 and the quasi-random V (or the explicit V2, V3 given)."""
    V2 = quasi_random_weights(1 + 2 * n, hidden2) if V2 is None else np.asarray(V2)
    V3 = quasi_random_weights(1 + 3 * n, hidden3) if V3 is None else np.asarray(V3)
    return NetworkState(W2=jnp.zeros((1 + hidden2, n), dtype), V2=jnp.asarray(V2, dtype),
                        W3=jnp.zeros((1 + hidden3, n), dtype), V3=jnp.asarray(V3, dtype),
                        Wdc=jnp.zeros((N_JUMP_FEATURES, n), dtype))


def network_inputs(qd, qd_dot, Pab_m, Ps):
    """x2 = [1, q_d, qd_d] and x3 = [1, q_d, qd_d, Pab_m / Ps] (leading 1 included)."""
    one = jnp.ones((1,), qd.dtype)
    x2 = jnp.concatenate([one, qd, qd_dot])
    return x2, jnp.concatenate([x2, Pab_m / Ps])


def forward(W, V, x):
    """F = W^T h with h = [1; tanh(V^T x)]; also returns h and tanh' for the V update."""
    a = jnp.tanh(numerics.vecmat(x, V))
    h = jnp.concatenate([jnp.ones((1,), x.dtype), a])
    return numerics.vecmat(h, W), h, 1.0 - a * a


def jump_features(Pab_m):
    """psi_dc(s_i) for s = Pab_m / 1e6 Pa: shape (14, n)."""
    return numerics.jump_basis(Pab_m / JUMP_SCALE, N_JUMP_POWERS).T


def mlp_rates(W, x, h, dact, s, G_W, G_V, g_W, g_V, V):
    """Adaptation rates (W', V') of Theorem 1 with training signal s (n,).

    W' = G_W (h s^T - g_W W);  V' = G_V (x (D^T W s)^T - g_V V), D = dh/d(V^T x).
    """
    dW = G_W * (h[:, None] * s[None, :] - g_W * W)
    back = dact * numerics.matvec(W[1:], s)  # D^T W s: the leading 1 of h has no dependence on V
    dV = G_V * (x[:, None] * back[None, :] - g_V * V)
    return dW, dV


def project(nets: NetworkState, gains) -> NetworkState:
    """Proj after a full step: every matrix back into its Frobenius ball."""
    P = numerics.frobenius_project
    return NetworkState(W2=P(nets.W2, gains.M_W2), V2=P(nets.V2, gains.M_V2),
                        W3=P(nets.W3, gains.M_W3), V3=P(nets.V3, gains.M_V3),
                        Wdc=P(nets.Wdc, gains.M_Wdc))
