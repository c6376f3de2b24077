"""Rigid-body arm models and the electro-hydraulic plant (MODEL.md sec. 1).

An arm model is a static (hashable) object that supplies, for joint angles
``q`` of shape (n,), the inertia ``J(q)``, the Coriolis matrix
``Vc(q, qdot)``, gravity ``G(q)``, the actuator geometry ``yL(q), H(q)`` and
the arm-specific unmodelled torque ``Fe``.  The plant vector field
(``plant_derivative``) is written once for any such model.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from . import numerics, valve
from ._pytree import pytree_dataclass
from .params import PlantParams, ScenarioParams

__all__ = ["PlantState", "TwoLinkArm", "OneLinkArm", "ARMS", "get_arm", "chamber_volumes",
           "plant_derivative", "balanced_pressures", "init_plant"]


@pytree_dataclass
class PlantState:
    """q: (n,) joint angles [rad]; qdot: (n,) joint rates [rad/s];
    Pa: (n,) chamber-A pressure [Pa]; Pb: (n,) chamber-B pressure [Pa]."""

    q: object
    qdot: object
    Pa: object
    Pb: object


def _cylinder(p: PlantParams, q1):
    """Single-rod cylinder in a mounting triangle: (piston displacement [m], moment arm [m])."""
    c = jnp.cos(q1 + p.theta0)
    l1 = numerics.safe_sqrt(p.L11 ** 2 + p.L12 ** 2 - 2.0 * p.L11 * p.L12 * c)
    return l1 - p.L10, p.L11 * p.L12 * jnp.sin(q1 + p.theta0) / l1


@dataclasses.dataclass(frozen=True)
class TwoLinkArm:
    """The paper's 2-DOF arm: link 1 a single-rod cylinder, link 2 a vane motor."""

    n: int = 2
    name: str = "two_link"

    def inertia(self, p: PlantParams, q):
        c2 = jnp.cos(q[1])
        h = p.Jm2 * p.S1 * p.Sc2 + p.JL * p.S1 * p.S2
        j22 = p.JI2 + p.Jm2 * p.Sc2 ** 2 + p.JL * p.S2 ** 2
        j12 = j22 + h * c2
        j11 = p.JI1 + p.Jm1 * p.Sc1 ** 2 + (p.Jm2 + p.JL) * p.S1 ** 2 + j22 + 2.0 * h * c2
        return jnp.stack([jnp.stack([j11, j12]), jnp.stack([j12, j22])])

    def coriolis(self, p: PlantParams, q, qdot):
        hs = (p.Jm2 * p.S1 * p.Sc2 + p.JL * p.S1 * p.S2) * jnp.sin(q[1])
        zero = jnp.zeros_like(hs)
        return jnp.stack([jnp.stack([-hs * qdot[1], -hs * (qdot[0] + qdot[1])]),
                          jnp.stack([hs * qdot[0], zero])])

    def gravity(self, p: PlantParams, q):
        g2 = (p.Jm2 * p.Sc2 + p.JL * p.S2) * p.g * jnp.cos(q[0] + q[1])
        g1 = (p.Jm1 * p.Sc1 + (p.Jm2 + p.JL) * p.S1) * p.g * jnp.cos(q[0]) + g2
        return jnp.stack([g1, g2])

    def geometry(self, p: PlantParams, q):
        y1, h1 = _cylinder(p, q[0])
        return jnp.stack([y1, q[1]]), jnp.stack([h1, jnp.ones_like(h1)])

    def unmodelled_torque(self, coef, q, qdot):
        c2 = jnp.cos(q[1])
        return jnp.stack([coef[0] * q[0] * qdot[0] + coef[1] * qdot[0] * c2 + coef[2] * qdot[1] * c2,
                          coef[3] * q[1] * qdot[1] + coef[4] * q[1] + coef[5] * qdot[1]])


@dataclasses.dataclass(frozen=True)
class OneLinkArm:
    """Link 1 of the paper's arm alone (cylinder-driven, payload JL at S1).

    Used to show that plant, controllers and closed loop work for any n; its
    unmodelled torque is the 2-DOF one with link 2 at rest (q2 = qdot2 = 0).
    """

    n: int = 1
    name: str = "one_link"

    def inertia(self, p: PlantParams, q):
        return jnp.reshape(p.JI1 + p.Jm1 * p.Sc1 ** 2 + p.JL * p.S1 ** 2, (1, 1))

    def coriolis(self, p: PlantParams, q, qdot):
        return jnp.zeros((1, 1), dtype=q.dtype)

    def gravity(self, p: PlantParams, q):
        return (p.Jm1 * p.Sc1 + p.JL * p.S1) * p.g * jnp.cos(q)

    def geometry(self, p: PlantParams, q):
        y1, h1 = _cylinder(p, q[0])
        return y1[None], h1[None]

    def unmodelled_torque(self, coef, q, qdot):
        return coef[0] * q * qdot + coef[1] * qdot


ARMS = {"two_link": TwoLinkArm(), "one_link": OneLinkArm()}


def get_arm(name: str):
    try:
        return ARMS[name]
    except KeyError:
        raise ValueError(f"sim.arm = {name!r} is not a known arm; allowed: {sorted(ARMS)}") from None


def chamber_volumes(p: PlantParams, yL):
    """Chamber volumes (Va, Vb) [m^3] at actuator displacement ``yL``."""
    return p.Va0 + p.Aa * yL, p.Vb0 - p.Ab * yL


def balanced_pressures(arm, p: PlantParams, q):
    """Pa, Pb at rest at ``q`` with the chambers balancing gravity (sec. 1.7)."""
    yL, H = arm.geometry(p, q)
    Pb = 0.4 * p.Ps * jnp.ones_like(q)
    Pa = (arm.gravity(p, q) / H + p.Ab * Pb) / p.Aa
    return Pa, Pb


def init_plant(arm, p: PlantParams, sc: ScenarioParams) -> PlantState:
    Pa, Pb = balanced_pressures(arm, p, sc.q0)
    return PlantState(q=sc.q0, qdot=sc.qdot0, Pa=Pa, Pb=Pb)


def _flow_uncertainty(coef, q, qdot, Pab, sign):
    """Qe = c0 q qdot + c1 Pab^2 + sign c2 rt0(Pab) [m^3/s] (sec. 1.6)."""
    return coef[0] * q * qdot + coef[1] * Pab * Pab + sign * coef[2] * numerics.rt(Pab, 100.0)


def plant_derivative(arm, p: PlantParams, sc: ScenarioParams, x: PlantState, usat, t):
    """Time derivative of the plant state under the saturated valve input ``usat`` (n,) [V].

    Returns ``(dx, info)`` with ``info`` holding the flows and accelerations
    the recorder needs for the true lumped terms.
    """
    q, qdot, Pa, Pb = x.q, x.qdot, x.Pa, x.Pb
    yL, H = arm.geometry(p, q)
    Va, Vb = chamber_volumes(p, yL)
    Qa, Qb = valve.flows(p, usat, Pa, Pb)
    Pab = Pa - Pb
    Qe1 = _flow_uncertainty(sc.Qe1_coef, q, qdot, Pab, -1.0)
    Qe2 = _flow_uncertainty(sc.Qe2_coef, q, qdot, Pab, 1.0)
    Qd1 = sc.Qd_amp[0] * jnp.sin(sc.Qd_freq * t + sc.Qd_phase)
    Qd2 = sc.Qd_amp[1] * jnp.sin(sc.Qd_freq * t + sc.Qd_phase)
    dPa = p.beta / Va * (Qa - p.Aa * H * qdot - p.Ctl * Pab + Qe1 + Qd1)
    dPb = p.beta / Vb * (-Qb + p.Ab * H * qdot + p.Ctl * Pab + Qe2 + Qd2)

    Tc = H * (p.Aa * Pa - p.Ab * Pb)
    Ff = p.Bv * qdot + p.Fc * jnp.tanh(qdot / 0.01)
    Fe = arm.unmodelled_torque(sc.Fe_coef, q, qdot)
    fd = sc.fd_amp * jnp.sin(sc.fd_freq * t + sc.fd_phase)
    rhs = Tc - numerics.matvec(arm.coriolis(p, q, qdot), qdot) - arm.gravity(p, q) - Ff - Fe - fd
    qddot = numerics.solve_small(arm.inertia(p, q), rhs)
    dx = PlantState(q=qdot, qdot=qddot, Pa=dPa, Pb=dPb)
    return dx, {"Qa": Qa, "Qb": Qb, "Va": Va, "Vb": Vb, "H": H}
