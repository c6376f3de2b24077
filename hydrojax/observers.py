"""Extended state observers (MODEL.md 2.2, eq. 15-18).

A third-order ESO per joint for position/velocity/matched disturbance and a
second-order ESO for the actuator force zeta3 and its disturbance.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass

__all__ = ["ObserverState", "init_observer", "observer_derivative", "observer_matrices", "lyapunov"]


@pytree_dataclass
class ObserverState:
    """zhat1: (n,) angle [rad]; zhat2: (n,) rate [rad/s]; zhate2: (n,) extended
    state [rad/s^2]; zhat3: (n,) actuator force zeta3 = Aa Pa - Ab Pb [N for a
    cylinder, N m for a vane motor]; zhate3: (n,) its extended state [N/s or
    N m/s]."""

    zhat1: object
    zhat2: object
    zhate2: object
    zhat3: object
    zhate3: object


def init_observer(q_m, zeta3_m) -> ObserverState:
    z = jnp.zeros_like(q_m)
    return ObserverState(zhat1=q_m, zhat2=z, zhate2=z, zhat3=zeta3_m, zhate3=z)


def observer_derivative(obs: ObserverState, wo1, wo2, q_m, zeta3_m, zbar3, F2hat, F3hat,
                        Fdchat, ru_usat):
    """Eq. 15.  Returns (d obs, e_o1 = q_m - zhat1, eps_o1 = zeta3_m - zhat3)."""
    e_o1 = q_m - obs.zhat1
    eps_o1 = zeta3_m - obs.zhat3
    d = ObserverState(
        zhat1=obs.zhat2 + 3.0 * wo1 * e_o1,
        zhat2=zbar3 + F2hat + obs.zhate2 + 3.0 * wo1 ** 2 * e_o1,
        zhate2=wo1 ** 3 * e_o1,
        zhat3=ru_usat + F3hat + obs.zhate3 + Fdchat + 2.0 * wo2 * eps_o1,
        zhate3=wo2 ** 2 * eps_o1,
    )
    return d, e_o1, eps_o1


def observer_matrices(n: int):
    """Ao (3n x 3n) and Bo (2n x 2n) of eq. 16-17: the scaled observer error dynamics
    e_o' = wo1 Ao e_o + ..., eps_o' = wo2 Bo eps_o + ..."""
    I, Z = np.eye(n), np.zeros((n, n))
    Ao = np.block([[-3 * I, I, Z], [-3 * I, Z, I], [-I, Z, Z]])
    Bo = np.block([[-2 * I, I], [-I, Z]])
    return Ao, Bo


def lyapunov(A):
    """P solving A^T P + P A = -I (eq. 18, with the minus the scrape lost)."""
    A = np.asarray(A, float)
    m = A.shape[0]
    I = np.eye(m)
    K = np.kron(I, A.T) + np.kron(A.T, I)
    P = np.linalg.solve(K, -I.reshape(-1, order="F")).reshape(m, m, order="F")
    return 0.5 * (P + P.T)
