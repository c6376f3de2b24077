"""Controller C1 and its comparison variants C2, C3 (MODEL.md sec. 2-3).

One control law for all three: the variant flags in ``Params.variant``
switch the networks, the extended states in the laws and the saturation
auxiliary system, so the three share one compiled step.  The controller
reads only measurements, the command and the nominal model.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from . import mlnn, numerics, valve
from ._pytree import pytree_dataclass
from .command_filter import FilterState, filter_derivative, filtered_rate, init_filter
from .observers import ObserverState, init_observer, observer_derivative
from .params import Params
from .plant import chamber_volumes
from .scenario import Command

__all__ = ["ControllerOptions", "Measurement", "ControllerState", "init_controller",
           "controller_derivative", "controller_post_step", "ESAT_MODES"]

ESAT_MODES = ("clamp", "paper", "linear", "off")


@dataclasses.dataclass(frozen=True)
class ControllerOptions:
    """Static structural choices (MODEL.md [decision]s with their alternatives).

    esat_mode: "clamp" (default), "paper", "linear" or "off" (sec. 2.7);
    exact_filter_rate: use a_c' instead of a_dc as adot_c (sec. 2.4);
    hidden2, hidden3: hidden widths of the F2 and F3 networks;
    ru_floor: where Ru's floor is referenced, "half_supply" (sec. 2.3) or "mid_range"
    (``valve.valve_gain``).
    """

    esat_mode: str = "clamp"
    exact_filter_rate: bool = False
    hidden2: int = 10
    hidden3: int = 13
    ru_floor: str = "half_supply"

    def __post_init__(self):
        # built directly (not from a Config), a misspelt mode would otherwise run as "off"
        if self.esat_mode not in ESAT_MODES:
            raise ValueError(f"esat_mode = {self.esat_mode!r}; allowed: {', '.join(ESAT_MODES)}")
        if self.ru_floor not in valve.RU_FLOOR_REFS:
            raise ValueError(f"ru_floor = {self.ru_floor!r}; allowed: {', '.join(valve.RU_FLOOR_REFS)}")


@pytree_dataclass
class Measurement:
    """What the controller sees: q: (n,) [rad]; Pa, Pb: (n,) [Pa]."""

    q: object
    Pa: object
    Pb: object


@pytree_dataclass
class ControllerState:
    """obs: the observers (ObserverState); f1, f2: command filters of a1 and a2
    (FilterState); phi1, phi2, phi3: (n,) compensation signals, in the units of
    e1, e2hat and e3 [rad, rad/s, N or N m]; esat: (n,) saturation auxiliary
    state [N or N m, as e3]; nets: the network weights (mlnn.NetworkState)."""

    obs: ObserverState
    f1: FilterState
    f2: FilterState
    phi1: object
    phi2: object
    phi3: object
    esat: object
    nets: mlnn.NetworkState


def _desired_model(arm, nom, qd):
    """B(q_d) = J(q_d)^-1 diag(H(q_d)) and B^-1 = diag(H)^-1 J, at the command."""
    J = arm.inertia(nom, qd)
    _, H = arm.geometry(nom, qd)
    B = numerics.solve_small(J, jnp.diag(H))
    return B, J / H[:, None]


def _a1(g, e1, cmd: Command):
    return -g.k1 * e1 + cmd.qd


def _a2(g, variant, Binv, e2hat, F2hat, zhate2, a1dot_c, z1):
    return numerics.matvec(Binv, -g.k2 * e2hat - F2hat - variant.use_zhate * zhate2 + a1dot_c - z1)


def _zeta3(nom, m: Measurement):
    return nom.Aa * m.Pa - nom.Ab * m.Pb


def init_controller(arm, params: Params, opts: ControllerOptions, m0: Measurement,
                    cmd0: Command, V2=None, V3=None) -> ControllerState:
    """Initial controller state from the step-0 measurements (sec. 2.2, 2.4-2.5).

    Filters start at their input, a1 first, so a2 sees a1dot_c(0) = 0.
    """
    g, nom = params.gains, params.nominal
    n = m0.q.shape[0]
    zeta3 = _zeta3(nom, m0)
    obs = init_observer(m0.q, zeta3)
    nets = mlnn.init_networks(n, opts.hidden2, opts.hidden3, m0.q.dtype, V2, V3)
    zero = jnp.zeros_like(m0.q)
    _, Binv = _desired_model(arm, nom, cmd0.q)
    e1 = m0.q - cmd0.q
    f1 = init_filter(_a1(g, e1, cmd0))
    # W2 = 0 at start, so F2hat(0) = 0 whatever the variant.
    a2 = _a2(g, params.variant, Binv, obs.zhat2 - f1.a_c, zero, obs.zhate2, f1.a_dc, e1)
    return ControllerState(obs=obs, f1=f1, f2=init_filter(a2), phi1=zero, phi2=zero, phi3=zero,
                           esat=zero, nets=nets)


def _esat_rate(mode, g, esat, z3, du):
    if mode in ("clamp", "linear"):
        return -g.ke * esat + du
    if mode == "paper":
        # Outside |esat| >= e0 the printed law; inside, frozen.  The division is
        # only taken where esat^2 > e0^2 / 2 (the kept branch has esat^2 >= e0^2):
        # a threshold of 0 would let a tiny esat (1e-100; 1e-10 in float32) reach
        # it, whose derivative -num/den^2 overflows, and 0 x inf = NaN in reverse mode.
        outside = jnp.abs(esat) >= g.e0
        corr = numerics.safe_div((jnp.abs(z3 * du) + 0.5 * du * du) * esat, esat * esat, 0.5 * g.e0 * g.e0)
        return jnp.where(outside, -g.ke * esat - corr + du, 0.0)
    return jnp.zeros_like(esat)  # "off"


def controller_derivative(arm, params: Params, opts: ControllerOptions, cs: ControllerState,
                          m: Measurement, cmd: Command):
    """The control law and the controller's state derivative at one RK4 stage.

    Returns ``(d cs, tau, aux)``: ``tau`` (n,) [V] is the unsaturated command.
    """
    g, nom, var, nets, obs = params.gains, params.nominal, params.variant, cs.nets, cs.obs

    # Measured force and the desired-compensation model at q_d.
    zeta3 = _zeta3(nom, m)
    B, Binv = _desired_model(arm, nom, cmd.q)
    zbar3 = numerics.matvec(B, zeta3)
    Pab_m = m.Pa - m.Pb

    # Networks.
    x2, x3 = mlnn.network_inputs(cmd.q, cmd.qd, Pab_m, nom.Ps)
    F2, h2, da2 = mlnn.forward(nets.W2, nets.V2, x2)
    F3, h3, da3 = mlnn.forward(nets.W3, nets.V3, x3)
    psi = mlnn.jump_features(Pab_m)
    Fdc = numerics.colsum(nets.Wdc * psi)
    F2, F3, Fdc = var.use_nn * F2, var.use_nn * F3, var.use_nn * Fdc

    # Errors, virtual controls through the command filters, compensation.
    e1 = m.q - cmd.q
    z1 = e1 - cs.phi1
    a1 = _a1(g, e1, cmd)
    a1dot_c = filtered_rate(cs.f1, a1, g.wc1, opts.exact_filter_rate)
    e2hat = obs.zhat2 - cs.f1.a_c
    z2hat = e2hat - cs.phi2
    a2 = _a2(g, var, Binv, e2hat, F2, obs.zhate2, a1dot_c, z1)
    a2dot_c = filtered_rate(cs.f2, a2, g.wc2, opts.exact_filter_rate)
    e3 = zeta3 - cs.f2.a_c
    z3 = e3 - cs.phi3

    # Force-level law and the valve inversion.
    v = (-g.k3 * (e3 - cs.esat) - F3 - var.use_zhate * obs.zhate3 - Fdc + a2dot_c - numerics.vecmat(z2hat, B))
    yL, _ = arm.geometry(nom, m.q)
    Va, Vb = chamber_volumes(nom, yL)
    ru_c = valve.valve_gain(nom, (v >= 0).astype(v.dtype), m.Pa, m.Pb, Va, Vb, ref=opts.ru_floor)
    tau = v / ru_c
    usat = numerics.clip(tau, g.u_lo, g.u_hi)
    du = ru_c * usat - v

    # Observers (their Ru weights the applied input smoothly).
    ru_o = valve.valve_gain(nom, valve.spool_weight(nom.kw, usat), m.Pa, m.Pb, Va, Vb, ref=opts.ru_floor)
    dobs, e_o1, eps_o1 = observer_derivative(obs, g.wo1, g.wo2, m.q, zeta3, zbar3, F2, F3, Fdc,
                                             ru_o * usat)

    # Adaptation (Theorem 1); C3 freezes its (zero) weights.
    s2 = z2hat + 0.5 * g.wo1 * e_o1
    s3 = z3 + 0.5 * eps_o1
    dW2, dV2 = mlnn.mlp_rates(nets.W2, x2, h2, da2, s2, g.G_W2, g.G_V2, g.g_W2, g.g_V2, nets.V2)
    dW3, dV3 = mlnn.mlp_rates(nets.W3, x3, h3, da3, s3, g.G_W3, g.G_V3, g.g_W3, g.g_V3, nets.V3)
    dWdc = g.G_dc * (psi * s3 - g.g_dc * nets.Wdc)
    dnets = mlnn.NetworkState(W2=var.use_nn * dW2, V2=var.use_nn * dV2, W3=var.use_nn * dW3,
                              V3=var.use_nn * dV3, Wdc=var.use_nn * dWdc)

    d = ControllerState(
        obs=dobs,
        f1=filter_derivative(cs.f1, a1, g.wc1),
        f2=filter_derivative(cs.f2, a2, g.wc2),
        phi1=-g.k1 * cs.phi1 + cs.phi2 + (cs.f1.a_c - a1),
        phi2=-g.k2 * cs.phi2 + numerics.matvec(B, cs.phi3 + cs.f2.a_c - a2),
        phi3=-g.k3 * cs.phi3,
        esat=var.use_esat * _esat_rate(opts.esat_mode, g, cs.esat, z3, du),
        nets=dnets,
    )
    aux = {"tau": tau, "usat": usat, "F2hat": F2, "F3hat": F3, "Fdchat": Fdc}
    return d, tau, aux


def controller_post_step(params: Params, opts: ControllerOptions, cs: ControllerState) -> ControllerState:
    """After a full step: esat clip (clamp mode), then Proj (sec. 4 order)."""
    g = params.gains
    esat = numerics.clip(cs.esat, -g.e0, g.e0) if opts.esat_mode == "clamp" else cs.esat
    return dataclasses.replace(cs, esat=esat, nets=mlnn.project(cs.nets, g))
