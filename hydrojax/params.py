"""Parameter pytrees: the true plant, the controller's nominal model, the
scenario, the gains and the controller variant.

Every field is an array leaf (never a Python float closed over by the step),
so any of them can be perturbed, vmapped over and differentiated.  Per-joint
fields have shape ``(n,)``; the others are 0-d unless stated.

The tables at the bottom (``SCHEMA``) are the single source of the names of
MODEL.md sec. 6, their shapes, defaults and allowed ranges; ``config`` reads
and writes TOML through them.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ._pytree import pytree_dataclass

__all__ = ["PlantParams", "ScenarioParams", "Gains", "Variant", "Params", "SCHEMA", "VARIANTS", "check_shapes"]


@pytree_dataclass
class PlantParams:
    """Physical constants of an electro-hydraulic arm (true plant or nominal model).

    g: () gravity [m/s^2]; Jm1, Jm2, JL: () link and payload masses [kg];
    JI1, JI2: () link inertias [kg m^2]; S1, S2: () link lengths [m];
    Sc1, Sc2: () centre-of-mass distances [m]; L10, L11, L12: () cylinder
    mounting lengths [m]; theta0: () mounting angle offset [rad]; Ps, Pr: ()
    supply and return pressure [Pa]; beta: () effective bulk modulus [Pa];
    Aa, Ab: (n,) chamber areas [m^2, or m^3/rad for a vane motor];
    Ctl: (n,) internal leakage [m^3/s/Pa]; kq: (n,) valve flow gain
    [m^3/s/V/sqrt(Pa)]; Va0, Vb0: (n,) dead volumes [m^3]; kw: () valve spool
    direction sharpness [1/V]; Bv: (n,) viscous friction [N m s/rad];
    Fc: (n,) Coulomb friction [N m].
    """

    g: object
    Jm1: object
    Jm2: object
    JL: object
    JI1: object
    JI2: object
    S1: object
    S2: object
    Sc1: object
    Sc2: object
    L10: object
    L11: object
    L12: object
    theta0: object
    Ps: object
    Pr: object
    beta: object
    Aa: object
    Ab: object
    Ctl: object
    kq: object
    Va0: object
    Vb0: object
    kw: object
    Bv: object
    Fc: object


@pytree_dataclass
class ScenarioParams:
    """Disturbances, uncertainties, sensors, command and initial state.

    fd_amp: (n,) joint disturbance amplitude [N m]; fd_freq: (n,) its angular
    frequency [rad/s]; fd_phase: (n,) its phase [rad]; Qd_amp: (2,) flow
    disturbance into chamber A, B [m^3/s]; Qd_freq: () [rad/s]; Qd_phase: ()
    [rad]; Fe_coef: (6,) unmodelled torque coefficients [SI: each makes its
    term of Fe a torque, N m];
    Qe1_coef, Qe2_coef: (3,) unmodelled flow coefficients [SI: each makes its
    term a flow, m^3/s] (the forms are in MODEL.md sec. 6);
    sigma_q: (n,) encoder noise std per joint [rad] (one number in a
    config sets every joint); sigma_P: () pressure noise std [Pa];
    q0, qdot0: (n,) initial state [rad, rad/s]; cmd_amp, cmd_freq,
    cmd_offset: (n,) command [rad, rad/s, rad]; cmd_rate: () command fade-in
    rate [1/s].
    """

    fd_amp: object
    fd_freq: object
    fd_phase: object
    Qd_amp: object
    Qd_freq: object
    Qd_phase: object
    Fe_coef: object
    Qe1_coef: object
    Qe2_coef: object
    sigma_q: object
    sigma_P: object
    q0: object
    qdot0: object
    cmd_amp: object
    cmd_freq: object
    cmd_offset: object
    cmd_rate: object


@pytree_dataclass
class Gains:
    """Controller gains (Table 2).

    k1, k2, k3, ke: (n,) backstepping and auxiliary-system gains [1/s];
    wo1, wo2: (n,) observer bandwidths [rad/s]; wc1, wc2: (n,) command-filter
    bandwidths [rad/s]; G_W2, G_V2, G_W3, G_V3: () adaptation rates;
    G_dc: (n,) jump-network adaptation rates; g_W2, g_V2, g_W3, g_V3, g_dc: ()
    leakages (the rates' and leakages' units follow from the adaptation laws of
    MODEL.md 2.8 and the weights' units; none is a physical constant);
    e0: (n,) auxiliary-system threshold on esat [N for a cylinder, N m for a
    vane motor, as zeta3]; u_lo, u_hi: (n,) valve input range [V];
    M_W2, M_V2, M_W3, M_V3, M_Wdc: () Frobenius radii of the projection (in
    the units of their weight matrix).
    """

    k1: object
    k2: object
    k3: object
    ke: object
    wo1: object
    wo2: object
    wc1: object
    wc2: object
    G_W2: object
    G_V2: object
    G_W3: object
    G_V3: object
    G_dc: object
    g_W2: object
    g_V2: object
    g_W3: object
    g_V3: object
    g_dc: object
    e0: object
    u_lo: object
    u_hi: object
    M_W2: object
    M_V2: object
    M_W3: object
    M_V3: object
    M_Wdc: object


@pytree_dataclass
class Variant:
    """Which parts of C1 are active, as 0/1 data so C1, C2, C3 share one compile.

    use_nn: () networks and their adaptation; use_zhate: () the extended
    states in the control laws a2 and v; use_esat: () the saturation auxiliary
    system.  Each 1.0 (on) or 0.0 (off) [-].
    """

    use_nn: object
    use_zhate: object
    use_esat: object


@pytree_dataclass
class Params:
    """Everything a closed-loop run reads that is data, not structure.

    plant: the true plant (PlantParams); nominal: the controller's model
    (PlantParams); scenario: ScenarioParams; gains: Gains; variant: Variant.
    """

    plant: PlantParams
    nominal: PlantParams
    scenario: ScenarioParams
    gains: Gains
    variant: Variant


# ---------------------------------------------------------------------------
# Schema.  kind: "scalar" (0-d), "joint" (n,), or an int m (fixed (m,)).
# check: "pos" (> 0), "nonneg" (>= 0), "any".  Defaults are MODEL.md's for
# the 2-DOF arm; other arms take the first len(q) entries of per-joint ones.
# ---------------------------------------------------------------------------
_PLANT = {
    "g": ("scalar", 9.81, "pos"),
    "Jm1": ("scalar", 5.2, "pos"),
    "Jm2": ("scalar", 6.2, "pos"),
    "JL": ("scalar", 15.2, "nonneg"),
    "JI1": ("scalar", 2.25, "pos"),
    "JI2": ("scalar", 1.25, "pos"),
    "S1": ("scalar", 0.5, "pos"),
    "S2": ("scalar", 0.2, "pos"),
    "Sc1": ("scalar", 0.2, "pos"),
    "Sc2": ("scalar", 0.15, "pos"),
    "L10": ("scalar", 0.2, "pos"),
    "L11": ("scalar", 0.2, "pos"),
    "L12": ("scalar", 0.2, "pos"),
    "theta0": ("scalar", 0.6, "any"),
    "Ps": ("scalar", 5e6, "pos"),
    "Pr": ("scalar", 0.0, "nonneg"),
    "beta": ("scalar", 1.26e9, "pos"),
    "Aa": ("joint", (1e-3, 1.22e-4), "pos"),
    "Ab": ("joint", (5e-4, 1.22e-4), "pos"),
    "Ctl": ("joint", (2.8e-12, 2.8e-12), "nonneg"),
    "kq": ("joint", (3.2e-8, 2.2e-8), "pos"),
    "Va0": ("joint", (4e-5, 1.6e-4), "pos"),
    "Vb0": ("joint", (1.2e-4, 2.2e-4), "pos"),
    "kw": ("scalar", 50.0, "pos"),
    "Bv": ("joint", (30.0, 10.0), "nonneg"),
    "Fc": ("joint", (5.0, 2.0), "nonneg"),
}

_SCENARIO = {
    "fd_amp": ("joint", (200.0, 150.0), "any"),
    "fd_freq": ("joint", (1.0, 1.0), "nonneg"),
    "fd_phase": ("joint", (0.0, 0.0), "any"),
    "Qd_amp": (2, (1.2e-6, 8e-6), "any"),
    "Qd_freq": ("scalar", 1.0, "nonneg"),
    "Qd_phase": ("scalar", 0.0, "any"),
    "Fe_coef": (6, (0.5, 2.0, 1.5, 0.5, 2.0, 1.5), "any"),
    "Qe1_coef": (3, (1e-6, 6e-20, 3.5e-9), "any"),
    "Qe2_coef": (3, (8e-6, 1e-20, 3.5e-9), "any"),
    "sigma_q": ("joint", (2e-5, 2e-5), "nonneg"),
    "sigma_P": ("scalar", 2e4, "nonneg"),
    "q0": ("joint", (math.pi / 3, 0.2), "any"),
    "qdot0": ("joint", (0.0, 0.0), "any"),
    "cmd_amp": ("joint", (0.42, 0.22), "any"),
    "cmd_freq": ("joint", (1.25, 2.2), "nonneg"),
    "cmd_offset": ("joint", (1.05, 0.5), "any"),
    "cmd_rate": ("scalar", 0.5, "pos"),
}

_GAINS = {
    "k1": ("joint", (80.0, 500.0), "pos"),
    "k2": ("joint", (200.0, 500.0), "pos"),
    "k3": ("joint", (300.0, 300.0), "pos"),
    "ke": ("joint", (5.0, 5.0), "pos"),
    "wo1": ("joint", (350.0, 350.0), "pos"),
    "wo2": ("joint", (500.0, 500.0), "pos"),
    "wc1": ("joint", (3000.0, 3000.0), "pos"),
    "wc2": ("joint", (3200.0, 3200.0), "pos"),
    "G_W2": ("scalar", 1e2, "pos"),
    "G_V2": ("scalar", 1e4, "pos"),
    "G_W3": ("scalar", 8e1, "pos"),
    "G_V3": ("scalar", 1e4, "pos"),
    "G_dc": ("joint", (1e3, 5e2), "pos"),
    "g_W2": ("scalar", 0.1, "nonneg"),
    "g_V2": ("scalar", 0.1, "nonneg"),
    "g_W3": ("scalar", 0.1, "nonneg"),
    "g_V3": ("scalar", 0.1, "nonneg"),
    "g_dc": ("scalar", 0.1, "nonneg"),
    "e0": ("joint", (0.1, 0.1), "pos"),
    "u_lo": ("joint", (-10.0, -10.0), "any"),
    "u_hi": ("joint", (10.0, 10.0), "any"),
    "M_W2": ("scalar", 50.0, "pos"),
    "M_V2": ("scalar", 20.0, "pos"),
    "M_W3": ("scalar", 1e5, "pos"),
    "M_V3": ("scalar", 20.0, "pos"),
    "M_Wdc": ("scalar", 1e5, "pos"),
}

SCHEMA = {"plant": _PLANT, "nominal": _PLANT, "scenario": _SCENARIO, "gains": _GAINS}

# MODEL.md sec. 3: C2 and C3 are data on top of C1: variant flags plus gain
# overrides (C2's k3).  A config's [C1]/[C2]/[C3] tables add overrides.
VARIANTS = {
    "C1": {"flags": {"use_nn": 1.0, "use_zhate": 1.0, "use_esat": 1.0}, "gains": {}},
    "C2": {"flags": {"use_nn": 1.0, "use_zhate": 0.0, "use_esat": 1.0}, "gains": {"k3": (350.0, 350.0)}},
    "C3": {"flags": {"use_nn": 0.0, "use_zhate": 0.0, "use_esat": 0.0}, "gains": {}},
}


def check_shapes(params: Params, n_joints: int, batch: Optional[int] = None) -> None:
    """ValueError naming the first leaf whose shape is not SCHEMA's (behind a leading
    axis of ``batch`` realizations, if given).

    Shapes are static (a tracer has one too), so the closed loop checks them at trace
    time, under ``jit``, ``vmap`` and ``grad`` alike, before anything compiles; a
    leaf of another joint count would otherwise broadcast or fail deep inside the step.
    """
    def expect(kind):
        return () if kind == "scalar" else (n_joints,) if kind == "joint" else (kind,)

    groups = {name: (getattr(params, name), {k: e[0] for k, e in SCHEMA[name].items()})
              for name in ("plant", "nominal", "scenario", "gains")}
    groups["variant"] = (params.variant, {k: "scalar" for k in VARIANTS["C1"]["flags"]})
    for group, (tree, kinds) in groups.items():
        for key, kind in kinds.items():
            leaf = getattr(tree, key)
            # a list or an integer array would fail deep inside the step (a list has no
            # unary minus; an integer q0 makes the whole state integer)
            if isinstance(leaf, (list, tuple)):
                raise ValueError(f"Params.{group}.{key}: a {type(leaf).__name__}; expected an array "
                                 "(jnp.asarray of floats)")
            dtype = getattr(leaf, "dtype", None)
            if dtype is not None and not np.issubdtype(dtype, np.floating):
                raise ValueError(f"Params.{group}.{key}: dtype {dtype}; expected a floating dtype "
                                 "(float64, or float32)")
            shape = tuple(np.shape(leaf))
            want = (() if batch is None else (batch,)) + expect(kind)
            if shape != want:
                what = {"scalar": "a scalar", "joint": "one value per joint"}.get(kind, f"{kind} values")
                lead = "" if batch is None else f", behind a batch axis of {batch} realizations, one per key"
                raise ValueError(f"Params.{group}.{key}: shape {shape}, expected {want} ({what}{lead})")
