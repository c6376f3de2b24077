"""Plain NumPy + numba implementation of the closed loop of MODEL.md (speed baseline).

2-DOF hydraulic arm (MODEL.md sec. 1) + controller C1 / C2 / C3 (sec. 2-3), esat mode
"clamp", classical RK4 at fixed dt over the joint plant + controller state, then (in
order) pressure clip, esat clip, Proj. It does not import hydrojax: a second, independent
implementation of MODEL.md.

Constants: MODEL.md's defaults, written below (DEFAULTS). The environment variable
HYDROJAX_BASELINE_CONFIG, read at import (numba freezes globals at compile time), may name
a TOML file in hydrojax's layout that overrides them: tables [plant] (the true plant),
[nominal] (the controller's model; defaults to the paper's values, not to [plant]),
[scenario], [gains] and [C2] (k3), with MODEL.md sec. 6's key names (plus hydrojax's
fd_phase, Qd_phase); any other table or key raises. Numba's on-disk cache is used at the
defaults only.

    python benchmarks/numba_baseline.py --validate   # against the golden file (defaults only)
    python benchmarks/numba_baseline.py --bench      # realization-steps / s
    python benchmarks/numba_baseline.py --reference CASE.toml OUT.npz

--reference writes the first 0.1 s of C1, C2, C3 at CASE.toml's values (noise off, dt 1e-4,
every 10th step: the golden file's conventions; meta records the case file's text and
sha256). tests/test_golden.py checks hydrojax against the shipped variant references;
regenerate them after changing a case file (or a fix here) with
    for c in B E; do python benchmarks/numba_baseline.py --reference \
        tests/data/variant_$c.toml tests/data/variant_${c}_first_100ms.npz; done
"""
import hashlib
import json
import math
import os
import sys
import time
import tomllib

import numba as nb
import numpy as np

# ---------------------------------------------------------------- parameters (1.5)
def _v(*x):
    return np.array(x, dtype=np.float64)


# Defaults: MODEL.md's own values (sec. 1.5-1.8, 2.9, 3), written out here so that this
# file stays independent of hydrojax. [nominal] (the controller's model) defaults to the
# same values as [plant] (the paper's, NOT a copy of a changed [plant]).
_PLANT = {"g": 9.81, "Jm1": 5.2, "Jm2": 6.2, "JL": 15.2, "JI1": 2.25, "JI2": 1.25, "S1": 0.5,
          "S2": 0.2, "Sc1": 0.2, "Sc2": 0.15, "L10": 0.2, "L11": 0.2, "L12": 0.2, "theta0": 0.6,
          "Ps": 5e6, "Pr": 0.0, "beta": 1.26e9, "Aa": (1e-3, 1.22e-4), "Ab": (5e-4, 1.22e-4),
          "Ctl": (2.8e-12, 2.8e-12), "kq": (3.2e-8, 2.2e-8), "Va0": (4e-5, 1.6e-4),
          "Vb0": (1.2e-4, 2.2e-4), "kw": 50.0, "Bv": (30.0, 10.0), "Fc": (5.0, 2.0)}
DEFAULTS = {
    "plant": _PLANT, "nominal": dict(_PLANT),
    "scenario": {"fd_amp": (200.0, 150.0), "fd_freq": 1.0, "Qd_amp": (1.2e-6, 8e-6), "Qd_freq": 1.0,
                 "Fe_coef": (0.5, 2.0, 1.5, 0.5, 2.0, 1.5), "Qe1_coef": (1e-6, 6e-20, 3.5e-9),
                 "Qe2_coef": (8e-6, 1e-20, 3.5e-9), "sigma_q": 2e-5, "sigma_P": 2e4,
                 "q0": (math.pi / 3, 0.2), "qdot0": 0.0, "cmd_amp": (0.42, 0.22),
                 "cmd_freq": (1.25, 2.2), "cmd_offset": (1.05, 0.5), "cmd_rate": 0.5,
                 # not in MODEL.md (hydrojax's extensions): phases of fd and Qd
                 "fd_phase": 0.0, "Qd_phase": 0.0},
    "gains": {"k1": (80.0, 500.0), "k2": (200.0, 500.0), "k3": (300.0, 300.0), "ke": 5.0,
              "wo1": 350.0, "wo2": 500.0, "wc1": 3000.0, "wc2": 3200.0, "G_W2": 1e2, "G_V2": 1e4,
              "G_W3": 8e1, "G_V3": 1e4, "G_dc": (1e3, 5e2), "g_W2": 0.1, "g_V2": 0.1, "g_W3": 0.1,
              "g_V3": 0.1, "g_dc": 0.1, "e0": 0.1, "u_lo": -10.0, "u_hi": 10.0, "M_W2": 50.0,
              "M_V2": 20.0, "M_W3": 1e5, "M_V3": 20.0, "M_Wdc": 1e5},
    "C2": {"k3": (350.0, 350.0)},      # sec. 3: C2 is C1 with k3 = (350, 350)
}
# a per-joint value: a list of 2 numbers or one number for both joints (MODEL.md sec. 6);
# fixed-length lists; every other key is one number
_JOINT = {"Aa", "Ab", "Ctl", "kq", "Va0", "Vb0", "Bv", "Fc", "fd_amp", "fd_freq", "fd_phase",
          "sigma_q", "q0", "qdot0", "cmd_amp", "cmd_freq", "cmd_offset", "k1", "k2", "k3", "ke",
          "wo1", "wo2", "wc1", "wc2", "G_dc", "e0", "u_lo", "u_hi"}
_LEN = {"Qd_amp": 2, "Fe_coef": 6, "Qe1_coef": 3, "Qe2_coef": 3}
CONFIG_ENV = "HYDROJAX_BASELINE_CONFIG"


def load_values(path=None):
    """DEFAULTS overridden by the TOML file at path (hydrojax's layout: [plant], [nominal],
    [scenario], [gains], [C2] with MODEL.md sec. 6's key names); an unknown table or key,
    or a value of the wrong length, raises ValueError naming it."""
    vals = {s: dict(kv) for s, kv in DEFAULTS.items()}
    if path is None:
        return vals
    with open(path, "rb") as f:
        table = tomllib.load(f)
    for sec, kv in table.items():
        if sec not in vals or not isinstance(kv, dict):
            raise ValueError(f"{path}: unknown table [{sec}]; the baseline reads "
                             f"{', '.join('[%s]' % s for s in vals)}")
        for key, v in kv.items():
            if key not in vals[sec]:
                raise ValueError(f"{path}: unknown key [{sec}] {key}; allowed: {', '.join(vals[sec])}")
            n = 2 if key in _JOINT else _LEN.get(key)
            vs = v if isinstance(v, list) else [v]
            ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vs) and (
                len(vs) == n or (isinstance(v, (int, float)) and (n is None or key in _JOINT)))
            if not ok:
                want = "one number" if n is None else f"{n} numbers" + (" or one" if key in _JOINT else "")
                raise ValueError(f"{path}: [{sec}] {key} = {v!r}: expected {want}")
            vals[sec][key] = v
    return vals


CONFIG = os.environ.get(CONFIG_ENV) or None    # read once: numba freezes globals at compile time
_CACHE = CONFIG is None                        # numba's on-disk cache holds the defaults' kernels only
_C = load_values(CONFIG)
_P, _N, _S, _G = _C["plant"], _C["nominal"], _C["scenario"], _C["gains"]


def _j(x):
    """A per-joint value as a (2,) array (one number: the same for both joints)."""
    return _v(*x) if isinstance(x, (list, tuple)) else _v(x, x)


# true plant (1.5)
GRAV, JM1, JM2, JL, JI1, JI2 = (float(_P[k]) for k in ("g", "Jm1", "Jm2", "JL", "JI1", "JI2"))
S1, S2, SC1, SC2, L10, L11, L12, TH0 = (float(_P[k]) for k in ("S1", "S2", "Sc1", "Sc2", "L10", "L11",
                                                                 "L12", "theta0"))
PS, PR, BETA, KW = float(_P["Ps"]), float(_P["Pr"]), float(_P["beta"]), float(_P["kw"])
AA, AB, CTL, KQ = _j(_P["Aa"]), _j(_P["Ab"]), _j(_P["Ctl"]), _j(_P["kq"])
VA0, VB0, BV, FC = _j(_P["Va0"]), _j(_P["Vb0"]), _j(_P["Bv"]), _j(_P["Fc"])
# nominal: the controller's model (its g, Ctl, Bv, Fc are not used by the controller)
NJM1, NJM2, NJL, NJI1, NJI2 = (float(_N[k]) for k in ("Jm1", "Jm2", "JL", "JI1", "JI2"))
NS1, NS2, NSC1, NSC2, NL10, NL11, NL12, NTH0 = (float(_N[k]) for k in ("S1", "S2", "Sc1", "Sc2", "L10",
                                                                         "L11", "L12", "theta0"))
NPS, NPR, NBETA, NKW = float(_N["Ps"]), float(_N["Pr"]), float(_N["beta"]), float(_N["kw"])
NAA, NAB, NKQ, NVA0, NVB0 = _j(_N["Aa"]), _j(_N["Ab"]), _j(_N["kq"]), _j(_N["Va0"]), _j(_N["Vb0"])
U_LO, U_HI = _j(_G["u_lo"]), _j(_G["u_hi"])
D_VALVE, D_RT0 = 1e4, 100.0
# scenario (1.6-1.8, sec. 6): fd = fd_amp sin(fd_freq t + fd_phase), Qd = Qd_amp sin(Qd_freq t + Qd_phase)
FD_AMP, QD_AMP = _j(_S["fd_amp"]), _v(*_S["Qd_amp"])   # QD_AMP: (Qd1, Qd2), same for all joints
FD_FREQ, FD_PHASE = _j(_S["fd_freq"]), _j(_S["fd_phase"])
QD_FREQ, QD_PHASE = float(_S["Qd_freq"]), float(_S["Qd_phase"])
FE, QE1, QE2 = _v(*_S["Fe_coef"]), _v(*_S["Qe1_coef"]), _v(*_S["Qe2_coef"])
CMD_AMP, CMD_FREQ, CMD_OFF = (tuple(float(a) for a in _j(_S[k])) for k in ("cmd_amp", "cmd_freq", "cmd_offset"))
CMD_RATE = float(_S["cmd_rate"])
Q0, QDOT0, SIG_Q, SIG_P = _j(_S["q0"]), _j(_S["qdot0"]), _j(_S["sigma_q"]), float(_S["sigma_P"])
# gains (2.9, 3)
K1, K2, K3_C1, K3_C2 = _j(_G["k1"]), _j(_G["k2"]), _j(_G["k3"]), _j(_C["C2"]["k3"])
KE, E0, WO1, WO2 = _j(_G["ke"]), _j(_G["e0"]), _j(_G["wo1"]), _j(_G["wo2"])
WC1, WC2, G_DC = _j(_G["wc1"]), _j(_G["wc2"]), _j(_G["G_dc"])
G_W2, G_V2, G_W3, G_V3 = (float(_G[k]) for k in ("G_W2", "G_V2", "G_W3", "G_V3"))
LW2, LV2, LW3, LV3, LDC = (float(_G[k]) for k in ("g_W2", "g_V2", "g_W3", "g_V3", "g_dc"))
M_W2, M_V2, M_W3, M_V3, M_WDC = (float(_G[k]) for k in ("M_W2", "M_V2", "M_W3", "M_V3", "M_Wdc"))

# ---------------------------------------------------------------- state layout (NX = 253)
# plant q qd Pa Pb | zhat1 zhat2 zhate2 zhat3 zhate3 | a1c a1dc a2c a2dc |
# phi1 phi2 phi3 | esat | W2 (11x2) V2 (5x10) W3 (14x2) V3 (7x13) Wdc (14x2), row-major
Q, QD, PA, PB, ZH1, ZH2, ZE2, ZH3, ZE3 = 0, 2, 4, 6, 8, 10, 12, 14, 16
A1C, A1DC, A2C, A2DC, PH1, PH2, PH3, ESAT = 18, 20, 22, 24, 26, 28, 30, 32
OW2, OV2, OW3, OV3, OWDC, NX = 34, 56, 106, 134, 225, 253
NNBLK = ((OW2, 22, M_W2), (OV2, 50, M_V2), (OW3, 28, M_W3), (OV3, 91, M_V3), (OWDC, 28, M_WDC))
VBLK = ((OV2, 5, 10), (OV3, 7, 13))            # (offset, fan_in a, b)
NAUX = 6                                       # tau(2), a1(2), a2(2)
CTRL_ID = {"C1": 1, "C2": 2, "C3": 3}


@nb.njit(cache=_CACHE, inline="always")
def rt(x, d):
    return x / math.sqrt(math.sqrt(x * x + d * d))


@nb.njit(cache=_CACHE, inline="always")
def _inertia(q2, jm1, jm2, jl, ji1, ji2, s1, s2, sc1, sc2):
    h = jm2 * s1 * sc2 + jl * s1 * s2
    c2 = math.cos(q2)
    j22 = ji2 + jm2 * sc2 ** 2 + jl * s2 ** 2
    j12 = j22 + h * c2
    j11 = ji1 + jm1 * sc1 ** 2 + (jm2 + jl) * s1 ** 2 + j22 + 2.0 * h * c2
    return j11, j12, j22, h


@nb.njit(cache=_CACHE, inline="always")
def _geom(q1, l10, l11, l12, th0):
    """yL1, H1 of the single-rod cylinder (link 2: yL2 = q2, H2 = 1)."""
    l1 = math.sqrt(l11 ** 2 + l12 ** 2 - 2.0 * l11 * l12 * math.cos(q1 + th0))
    return l1 - l10, l11 * l12 * math.sin(q1 + th0) / l1


@nb.njit(cache=_CACHE, inline="always")
def inertia(q2):
    return _inertia(q2, JM1, JM2, JL, JI1, JI2, S1, S2, SC1, SC2)


@nb.njit(cache=_CACHE, inline="always")
def geom(q1):
    return _geom(q1, L10, L11, L12, TH0)


@nb.njit(cache=_CACHE, inline="always")
def ninertia(q2):
    """inertia with the nominal model's constants (the controller's side)."""
    return _inertia(q2, NJM1, NJM2, NJL, NJI1, NJI2, NS1, NS2, NSC1, NSC2)


@nb.njit(cache=_CACHE, inline="always")
def ngeom(q1):
    """geom with the nominal model's constants (the controller's side)."""
    return _geom(q1, NL10, NL11, NL12, NTH0)


@nb.njit(cache=_CACHE, inline="always")
def gravity(q1, q2):
    g2 = (JM2 * SC2 + JL * S2) * GRAV * math.cos(q1 + q2)
    return (JM1 * SC1 + (JM2 + JL) * S1) * GRAV * math.cos(q1) + g2, g2


@nb.njit(cache=_CACHE, inline="always")
def command(t, i):
    """q_d, qdot_d, qddot_d of joint i (link 1: sin, link 2: cos)."""
    a, w = CMD_AMP[i], CMD_FREQ[i]
    ex = math.exp(-CMD_RATE * t)
    e, e1, e2 = 1.0 - ex, CMD_RATE * ex, -CMD_RATE * CMD_RATE * ex
    if i == 0:
        s, ds, dds = math.sin(w * t), w * math.cos(w * t), -w * w * math.sin(w * t)
    else:
        s, ds, dds = math.cos(w * t), -w * math.sin(w * t), -w * w * math.cos(w * t)
    return (CMD_OFF[i] + a * s * e, a * (ds * e + s * e1),
            a * (dds * e + 2.0 * ds * e1 + s * e2))


RT_SH, RT_HR = rt(NPS - 0.5 * NPS, D_VALVE), rt(0.5 * NPS - NPR, D_VALVE)  # nominal rt(Ps-Ps/2), rt(Ps/2-Pr)


@nb.njit(cache=_CACHE, inline="always")
def valve_gain(i, w, r, va, vb):
    """Ru(w) of eq. 6 with the nominal model, floored at 1e-3 * Ru(w, Pa = Pb = Ps/2) (sec. 2.3);
    r = (rt(Ps-Pa_m), rt(Pa_m-Pr), rt(Pb_m-Pr), rt(Ps-Pb_m))."""
    c = NBETA * NKQ[i]
    ru = c * (NAA[i] / va * (w * r[0] + (1 - w) * r[1]) + NAB[i] / vb * (w * r[2] + (1 - w) * r[3]))
    lo = c * (NAA[i] / va * (w * RT_SH + (1 - w) * RT_HR) + NAB[i] / vb * (w * RT_HR + (1 - w) * RT_SH))
    return max(ru, 1e-3 * lo)


@nb.njit(cache=_CACHE, inline="always")
def nets(x):
    """Views W2, V2, W3, V3, Wdc into a state (or derivative) vector."""
    return (x[OW2:OV2].reshape((11, 2)), x[OV2:OW3].reshape((5, 10)), x[OW3:OV3].reshape((14, 2)),
            x[OV3:OWDC].reshape((7, 13)), x[OWDC:NX].reshape((14, 2)))


@nb.njit(cache=_CACHE)
def deriv(t, x, nz, ctrl, dx, aux, wk):
    """dx = f(t, x) of the closed loop; nz = (n_q1, n_q2, n_Pa1, n_Pa2, n_Pb1, n_Pb2).
    aux <- (tau, a1, a2); wk: scratch of >= 118 floats."""
    nn = ctrl != 3                     # C3: no networks, no adaptation
    uze = 1.0 if ctrl == 1 else 0.0    # zhate terms in a2 and v (C1 only)
    dx[:] = 0.0
    # ---- controller: the nominal model's constants (N*) only
    # ---- command and desired-compensation matrices at q_d
    qdes, vdes, adev = wk[0:2], wk[2:4], wk[4:6]
    for i in range(2):
        qdes[i], vdes[i], adev[i] = command(t, i)
    j11, j12, j22, _ = ninertia(qdes[1])
    det = j11 * j22 - j12 * j12
    hd = (ngeom(qdes[0])[1], 1.0)
    jinv = ((j22 / det, -j12 / det), (-j12 / det, j11 / det))
    B = ((jinv[0][0] * hd[0], jinv[0][1] * hd[1]), (jinv[1][0] * hd[0], jinv[1][1] * hd[1]))
    Binv = ((j11 / hd[0], j12 / hd[0]), (j12 / hd[1], j22 / hd[1]))
    # ---- measurements
    qm, pam, pbm, z3m, pabm = wk[6:8], wk[8:10], wk[10:12], wk[12:14], wk[14:16]
    vam, vbm = wk[16:18], wk[18:20]
    for i in range(2):
        qm[i] = x[Q + i] + nz[i]
        pam[i] = x[PA + i] + nz[2 + i]
        pbm[i] = x[PB + i] + nz[4 + i]
        z3m[i] = NAA[i] * pam[i] - NAB[i] * pbm[i]
        pabm[i] = pam[i] - pbm[i]
    ylm = (ngeom(qm[0])[0], qm[1])
    for i in range(2):
        vam[i], vbm[i] = NVA0[i] + NAA[i] * ylm[i], NVB0[i] - NAB[i] * ylm[i]
    # ---- neural networks (2.1)
    f2, f3, fdc = wk[20:22], wk[22:24], wk[24:26]
    h2, h3, x2, x3 = wk[26:37], wk[37:51], wk[51:56], wk[56:63]
    psi = wk[64:92].reshape((2, 14))
    wk[20:26] = 0.0
    W2, V2, W3, V3, Wdc = nets(x)
    if nn:
        x2[0], x2[1], x2[2], x2[3], x2[4] = 1.0, qdes[0], qdes[1], vdes[0], vdes[1]
        x3[:5] = x2
        x3[5], x3[6] = pabm[0] / NPS, pabm[1] / NPS
        h2[0] = 1.0
        h3[0] = 1.0
        for j in range(13):
            a3 = 0.0
            for r in range(7):
                a3 += V3[r, j] * x3[r]
            h3[j + 1] = math.tanh(a3)
            if j < 10:
                a2_ = 0.0
                for r in range(5):
                    a2_ += V2[r, j] * x2[r]
                h2[j + 1] = math.tanh(a2_)
        for i in range(2):
            s = pabm[i] / 1e6
            gs = 1.0 - math.exp(-s) if s > 0.0 else 0.0
            psi[i, 0] = 1.0
            psi[i, 1] = 1.0 if s > 0.0 else 0.0
            p = 1.0
            for k in range(12):
                p *= gs
                psi[i, 2 + k] = p
            for r in range(14):
                if r < 11:
                    f2[i] += W2[r, i] * h2[r]
                f3[i] += W3[r, i] * h3[r]
                fdc[i] += Wdc[r, i] * psi[i, r]
    # ---- errors, virtual controls (2.5-2.6)
    k3 = K3_C2 if ctrl == 2 else K3_C1
    e1, a1, z1, e2h, z2h = wk[92:94], wk[94:96], wk[96:98], wk[98:100], wk[100:102]
    r2, a2, e3, z3, eo1, eps = wk[102:104], wk[104:106], wk[106:108], wk[108:110], wk[110:112], wk[112:114]
    for i in range(2):
        e1[i] = qm[i] - qdes[i]
        a1[i] = -K1[i] * e1[i] + vdes[i]
        z1[i] = e1[i] - x[PH1 + i]
        e2h[i] = x[ZH2 + i] - x[A1C + i]
        z2h[i] = e2h[i] - x[PH2 + i]
        r2[i] = -K2[i] * e2h[i] - f2[i] - uze * x[ZE2 + i] + x[A1DC + i] - z1[i]
        eo1[i] = qm[i] - x[ZH1 + i]
        eps[i] = z3m[i] - x[ZH3 + i]
    for i in range(2):
        a2[i] = Binv[i][0] * r2[0] + Binv[i][1] * r2[1]
        e3[i] = z3m[i] - x[A2C + i]
        z3[i] = e3[i] - x[PH3 + i]
    usat = wk[114:116]
    for i in range(2):
        v = (-k3[i] * (e3[i] - x[ESAT + i]) - f3[i] - uze * x[ZE3 + i] - fdc[i] + x[A2DC + i]
             - (B[0][i] * z2h[0] + B[1][i] * z2h[1]))
        r = (rt(NPS - pam[i], D_VALVE), rt(pam[i] - NPR, D_VALVE),
             rt(pbm[i] - NPR, D_VALVE), rt(NPS - pbm[i], D_VALVE))
        ru_c = valve_gain(i, 1.0 if v >= 0.0 else 0.0, r, vam[i], vbm[i])
        tau = v / ru_c
        usat[i] = min(max(tau, U_LO[i]), U_HI[i])
        w = 0.5 * (1.0 + math.tanh(NKW * usat[i]))
        ru_o = valve_gain(i, w, r, vam[i], vbm[i])
        aux[i], aux[2 + i], aux[4 + i] = tau, a1[i], a2[i]
        # observer (2.2)
        dx[ZH1 + i] = x[ZH2 + i] + 3.0 * WO1[i] * eo1[i]
        dx[ZH2 + i] = (B[i][0] * z3m[0] + B[i][1] * z3m[1] + f2[i] + x[ZE2 + i]
                       + 3.0 * WO1[i] ** 2 * eo1[i])
        dx[ZE2 + i] = WO1[i] ** 3 * eo1[i]
        dx[ZH3 + i] = ru_o * usat[i] + f3[i] + x[ZE3 + i] + fdc[i] + 2.0 * WO2[i] * eps[i]
        dx[ZE3 + i] = WO2[i] ** 2 * eps[i]
        # command filters (2.4)
        dx[A1C + i] = x[A1DC + i] + 2.0 * WC1[i] * (a1[i] - x[A1C + i])
        dx[A1DC + i] = WC1[i] ** 2 * (a1[i] - x[A1C + i])
        dx[A2C + i] = x[A2DC + i] + 2.0 * WC2[i] * (a2[i] - x[A2C + i])
        dx[A2DC + i] = WC2[i] ** 2 * (a2[i] - x[A2C + i])
        # compensation signals (2.5), saturation auxiliary (2.7, "clamp")
        dx[PH1 + i] = -K1[i] * x[PH1 + i] + x[PH2 + i] + (x[A1C + i] - a1[i])
        dx[PH3 + i] = -k3[i] * x[PH3 + i]
        dx[PH2 + i] = -K2[i] * x[PH2 + i] + (B[i][0] * (x[PH3] + x[A2C] - a2[0])
                                             + B[i][1] * (x[PH3 + 1] + x[A2C + 1] - a2[1]))
        if ctrl != 3:
            dx[ESAT + i] = -KE[i] * x[ESAT + i] + (ru_c * usat[i] - v)
    # ---- adaptation (2.8)
    if nn:
        s2 = (z2h[0] + 0.5 * WO1[0] * eo1[0], z2h[1] + 0.5 * WO1[1] * eo1[1])
        s3 = (z3[0] + 0.5 * eps[0], z3[1] + 0.5 * eps[1])
        dW2, dV2, dW3, dV3, dWdc = nets(dx)
        for r in range(11):
            for c in range(2):
                dW2[r, c] = G_W2 * (h2[r] * s2[c] - LW2 * W2[r, c])
        for r in range(14):
            for c in range(2):
                dW3[r, c] = G_W3 * (h3[r] * s3[c] - LW3 * W3[r, c])
                dWdc[r, c] = G_DC[c] * (psi[c, r] * s3[c] - LDC * Wdc[r, c])
        for j in range(10):
            g = (1.0 - h2[j + 1] ** 2) * (W2[j + 1, 0] * s2[0] + W2[j + 1, 1] * s2[1])
            for r in range(5):
                dV2[r, j] = G_V2 * (x2[r] * g - LV2 * V2[r, j])
        for j in range(13):
            g = (1.0 - h3[j + 1] ** 2) * (W3[j + 1, 0] * s3[0] + W3[j + 1, 1] * s3[1])
            for r in range(7):
                dV3[r, j] = G_V3 * (x3[r] * g - LV3 * V3[r, j])
    # ---- plant (1.1-1.6), true state
    q1, q2, w1, w2 = x[Q], x[Q + 1], x[QD], x[QD + 1]
    j11, j12, j22, h = inertia(q2)
    yl1, h1 = geom(q1)
    yl, hh, gv = (yl1, q2), (h1, 1.0), gravity(q1, q2)
    sq, hs, c2 = math.sin(QD_FREQ * t + QD_PHASE), h * math.sin(q2), math.cos(q2)
    fe = (FE[0] * q1 * w1 + FE[1] * w1 * c2 + FE[2] * w2 * c2, FE[3] * q2 * w2 + FE[4] * q2 + FE[5] * w2)
    vcq = (hs * (-w2 * w1 - (w1 + w2) * w2), hs * w1 * w1)
    rhs = wk[116:118]
    for i in range(2):
        pa, pb = x[PA + i], x[PB + i]
        qdi = x[QD + i]
        rhs[i] = (hh[i] * (AA[i] * pa - AB[i] * pb) - vcq[i] - gv[i]
                  - (BV[i] * qdi + FC[i] * math.tanh(qdi / 0.01)) - fe[i] - FD_AMP[i] * math.sin(FD_FREQ[i] * t + FD_PHASE[i]))
        u, w = usat[i], 0.5 * (1.0 + math.tanh(KW * usat[i]))
        qa = KQ[i] * u * (w * rt(PS - pa, D_VALVE) + (1 - w) * rt(pa - PR, D_VALVE))
        qb = KQ[i] * u * (w * rt(pb - PR, D_VALVE) + (1 - w) * rt(PS - pb, D_VALVE))
        pab, qiqd = pa - pb, x[Q + i] * qdi
        qe1 = QE1[0] * qiqd + QE1[1] * pab * pab - QE1[2] * rt(pab, D_RT0)
        qe2 = QE2[0] * qiqd + QE2[1] * pab * pab + QE2[2] * rt(pab, D_RT0)
        va, vb = VA0[i] + AA[i] * yl[i], VB0[i] - AB[i] * yl[i]
        dx[Q + i] = qdi
        dx[PA + i] = BETA / va * (qa - AA[i] * hh[i] * qdi - CTL[i] * pab + qe1 + QD_AMP[0] * sq)
        dx[PB + i] = BETA / vb * (-qb + AB[i] * hh[i] * qdi + CTL[i] * pab + qe2 + QD_AMP[1] * sq)
    det = j11 * j22 - j12 * j12
    dx[QD] = (j22 * rhs[0] - j12 * rhs[1]) / det
    dx[QD + 1] = (-j12 * rhs[0] + j11 * rhs[1]) / det


@nb.njit(cache=_CACHE)
def init_state(nz, x, aux, wk):
    """x_0 (1.7, 2.1-2.5); nz: the step-0 noise draw."""
    x[:] = 0.0
    x[Q:Q + 2] = Q0
    x[QD:QD + 2] = QDOT0
    gv, hq = gravity(Q0[0], Q0[1]), (geom(Q0[0])[1], 1.0)
    for i in range(2):
        x[PB + i] = 0.4 * PS
        x[PA + i] = (gv[i] / hq[i] + AB[i] * x[PB + i]) / AA[i]
    for blk in VBLK:                   # V(0) quasi-random, W(0) = 0
        off, a, b = blk
        for r in range(a):
            for c in range(b):
                x[off + r * b + c] = math.sin(12.9898 * (r + 1) + 78.233 * (c + 1)) / math.sqrt(a)
    for i in range(2):
        x[ZH1 + i] = x[Q + i] + nz[i]
        x[ZH3 + i] = NAA[i] * (x[PA + i] + nz[2 + i]) - NAB[i] * (x[PB + i] + nz[4 + i])
    dx = np.empty(NX)
    deriv(0.0, x, nz, 1, dx, aux, wk)      # a1 does not depend on the filter states
    x[A1C:A1C + 2] = aux[2:4]
    deriv(0.0, x, nz, 1, dx, aux, wk)      # a2 with a1_c(0) = a1(0), a1dot_c(0) = 0
    x[A2C:A2C + 2] = aux[4:6]


@nb.njit(cache=_CACHE)
def rk4_step(t, dt, x, nz, ctrl, buf, aux, wk):
    """One RK4 step + pressure clip, esat clip, Proj. aux <- stage-1 (tau, a1, a2)."""
    k1, k2, k3, k4, xt, aux2 = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5, :NAUX]
    h = 0.5 * dt
    deriv(t, x, nz, ctrl, k1, aux, wk)
    for n in range(NX):
        xt[n] = x[n] + h * k1[n]
    deriv(t + h, xt, nz, ctrl, k2, aux2, wk)
    for n in range(NX):
        xt[n] = x[n] + h * k2[n]
    deriv(t + h, xt, nz, ctrl, k3, aux2, wk)
    for n in range(NX):
        xt[n] = x[n] + dt * k3[n]
    deriv(t + dt, xt, nz, ctrl, k4, aux2, wk)
    for n in range(NX):
        x[n] += dt / 6.0 * (k1[n] + 2.0 * k2[n] + 2.0 * k3[n] + k4[n])
    for i in range(2):
        x[PA + i] = min(max(x[PA + i], PR), PS)
        x[PB + i] = min(max(x[PB + i], PR), PS)
        x[ESAT + i] = min(max(x[ESAT + i], -E0[i]), E0[i])
    for blk in NNBLK:
        off, size, mmax = blk
        m = x[off:off + size]
        nrm = math.sqrt(np.dot(m, m))
        if nrm > mmax:
            m *= mmax / nrm


@nb.njit(cache=_CACHE, inline="always")
def draw_noise(nz, noise):
    if noise:
        for i in range(2):
            nz[i] = SIG_Q[i] * np.random.standard_normal()
        for i in range(2, 6):
            nz[i] = SIG_P * np.random.standard_normal()


@nb.njit(cache=_CACHE)
def simulate_one(n_steps, dt, ctrl, noise, seed, rec_every):
    """Rows (t, q, qdot, Pa, Pb, tau, zhat2) at k = 0, R, 2R, ... and k = n_steps (final
    state): state x_k and the stage-1 command tau of step k."""
    np.random.seed(seed)
    x, nz, aux = np.empty(NX), np.zeros(6), np.zeros(NAUX)
    wk, buf = np.zeros(128), np.empty((6, NX))
    nrec = (n_steps + rec_every - 1) // rec_every + 1
    out = np.empty((nrec, 13))
    draw_noise(nz, noise)
    init_state(nz, x, aux, wk)
    j = 0
    for k in range(n_steps + 1):
        t = k * dt
        rec = k % rec_every == 0 or k == n_steps
        if rec:
            out[j, 0] = t
            out[j, 1:9] = x[Q:PB + 2]
            out[j, 11:13] = x[ZH2:ZH2 + 2]
        if k > 0:
            draw_noise(nz, noise)
        if k < n_steps:
            rk4_step(t, dt, x, nz, ctrl, buf, aux, wk)
        else:                                  # final state: stage-1 quantities only
            deriv(t, x, nz, ctrl, buf[0], aux, wk)
        if rec:
            out[j, 9:11] = aux[0:2]
            j += 1
    return out


@nb.njit(cache=_CACHE)
def late_start(n_steps):
    """First step of the RMS window t_k >= T / 2 (T = n_steps dt): ceil(n_steps / 2)."""
    return (n_steps + 1) // 2


@nb.njit(cache=_CACHE, parallel=True)
def _batch(n_real, n_steps, dt, ctrl, noise, seed):
    sse, emax = np.zeros((n_real, 2)), np.zeros((n_real, 2))
    k_rms, k_max = late_start(n_steps), int(round(2.0 / dt))
    for r in nb.prange(n_real):
        np.random.seed(seed * 1000003 + r)    # per-thread generator, reseeded per realization
        x, nz, aux = np.empty(NX), np.zeros(6), np.zeros(NAUX)
        wk, buf = np.zeros(128), np.empty((6, NX))
        draw_noise(nz, noise)
        init_state(nz, x, aux, wk)
        for k in range(n_steps + 1):           # metrics on the states x_0 .. x_N
            t = k * dt
            for i in range(2):
                e = x[Q + i] - command(t, i)[0]
                if k >= k_rms:
                    sse[r, i] += e * e
                if k >= k_max:
                    emax[r, i] = max(emax[r, i], abs(e))
            if k < n_steps:
                if k > 0:
                    draw_noise(nz, noise)
                rk4_step(t, dt, x, nz, ctrl, buf, aux, wk)
    return sse, emax


def simulate_batch(n_real, n_steps, dt=1e-4, controller="C1", noise=True, seed=0):
    """n_real independent realizations (numba.prange). Returns per realization
    sum_{t_k >= T/2} e1^2 (n_real, 2) and max_{k >= 2/dt} |e1| (n_real, 2), e1 = q - q_d,
    over the states x_k, k = 0..n_steps, T = n_steps dt (the RMS divisor is
    n_steps + 1 - late_start(n_steps))."""
    return _batch(n_real, n_steps, dt, CTRL_ID[controller], noise, seed)


def simulate(n_steps, dt=1e-4, controller="C1", noise=True, seed=0, rec_every=1):
    """Single realization; dict of recorded arrays (t, q, qdot, Pa, Pb, tau, zhat2)."""
    o = simulate_one(n_steps, dt, CTRL_ID[controller], noise, seed, rec_every)
    return {"t": o[:, 0], "q": o[:, 1:3], "qdot": o[:, 3:5], "Pa": o[:, 5:7], "Pb": o[:, 7:9],
            "tau": o[:, 9:11], "zhat2": o[:, 11:13]}


def validate(golden="/work/shared/spec/golden/paper_noise_off.npz", full=True):
    if CONFIG is not None:
        raise ValueError(f"--validate compares with the golden file (MODEL.md's defaults); "
                         f"unset {CONFIG_ENV} (= {CONFIG})")
    ref = np.load(golden)
    dt = 1e-4
    for c in ("C1", "C2", "C3"):
        tr = simulate(1000, dt, c, noise=False, rec_every=10)       # first 0.1 s
        n = len(tr["t"])
        dq = np.abs(tr["q"] - ref[c + "_q"][:n]).max()
        dtau = np.abs(tr["tau"] - ref[c + "_tau"][:n]).max() / np.abs(ref[c + "_tau"][:n]).max()
        dz = np.abs(tr["zhat2"] - ref[c + "_zhat2"][:n]).max() / np.abs(ref[c + "_zhat2"][:n]).max()
        dp = max(np.abs(tr[k] - ref[c + "_" + k][:n]).max() for k in ("Pa", "Pb")) / PS
        ok = dq <= 1e-9 and dtau <= 1e-8 and dz <= 1e-8
        print(f"{c} t<=0.1s: max|dq|={dq:.2e} rad  rel dtau={dtau:.2e}  rel dzhat2={dz:.2e}"
              f"  max|dP|/Ps={dp:.2e}  {'OK' if ok else 'FAIL'}")
        if full:
            n_steps = int(round(20.0 / dt))
            t0 = time.perf_counter()
            sse, emax = simulate_batch(1, n_steps, dt, c, noise=False)
            m = np.concatenate([np.sqrt(sse[0] / (n_steps + 1 - late_start(n_steps))), emax[0]])
            mref = ref[c + "_metrics_20s"]
            rel = np.abs(m / mref - 1)
            print(f"{c} 20 s metrics {np.array2string(m, precision=6)} ref "
                  f"{np.array2string(mref, precision=6)} max rel {rel.max():.2e} "
                  f"({time.perf_counter() - t0:.1f} s)  {'OK' if rel.max() <= 1e-4 else 'FAIL'}")


def bench(n_real=256, n_steps=2000, repeats=2):
    simulate_batch(2, 10, controller="C1")                       # warm-up compile
    for nt in (1, 2):
        if nt > nb.config.NUMBA_NUM_THREADS:
            continue
        nb.set_num_threads(nt)
        for c in ("C1", "C3"):
            el = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                simulate_batch(n_real, n_steps, controller=c, noise=True)
                el.append(time.perf_counter() - t0)
            print(f"threads={nt} {c}: {n_real} x {n_steps} steps, best of {repeats} {min(el):.2f} s"
                  f" = {n_real * n_steps / min(el):.3e} realization-steps/s")


def reference(case, out, duration=0.1, dt=1e-4, rec_every=10):
    """Write the first `duration` s of C1, C2, C3 (noise off) at this module's constants,
    which must be those of the TOML file `case`, to `out` (.npz), in the golden file's
    conventions: C_t, C_q, C_Pa, C_Pb, C_tau, C_zhat2 at t_k = k dt, k = 0, R, 2R, ...
    and the final step (stage-1 values of step k; the last row is the final state), and
    `meta`, a JSON string naming the generator, the case file's text and sha256, dt and R."""
    if CONFIG is None or os.path.realpath(CONFIG) != os.path.realpath(case):
        raise ValueError(f"reference({case!r}): the module was imported with {CONFIG_ENV}={CONFIG!r}")
    with open(case, "rb") as f:
        raw = f.read()
    sha = hashlib.sha256(raw).hexdigest()
    n_steps = int(round(duration / dt))
    res = {}
    for c in ("C1", "C2", "C3"):
        tr = simulate(n_steps, dt, c, noise=False, rec_every=rec_every)
        for k in ("t", "q", "Pa", "Pb", "tau", "zhat2"):
            res[f"{c}_{k}"] = tr[k]
        if not np.all(np.isfinite(tr["q"])):
            raise RuntimeError(f"{case}: {c} is not finite within {duration} s")
    res["meta"] = np.array(json.dumps({
        "generator": "benchmarks/numba_baseline.py --reference (hydrojax's independent NumPy/numba "
                     "implementation of MODEL.md)",
        "case_file": os.path.basename(case), "case_toml": raw.decode("utf-8"),
        "case_sha256": sha, "controllers": ["C1", "C2", "C3"],
        "duration": duration, "dt": dt, "record_every": rec_every, "noise": False,
        "convention": "samples t_k = k dt for k = 0, R, 2R, ... and the final step N; stage-1 values "
                      "of RK4 step k (state x_k, input applied at t_k); last record = final state",
        "units": {"t": "s", "q": "rad", "Pa": "Pa", "Pb": "Pa", "tau": "V (before saturation)",
                  "zhat2": "rad/s"},
        "python": sys.version.split()[0], "numpy": np.__version__, "numba": nb.__version__}))
    tmp = f"{out}.tmp.npz"  # then renamed: a crash never leaves a half-written reference
    np.savez_compressed(tmp, **res)
    os.replace(tmp, out)
    print(f"wrote {out}: C1-C3, {n_steps} steps, every {rec_every}, case {case} (sha256 {sha[:12]})")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--reference" in argv:
        i = argv.index("--reference")
        case, out = argv[i + 1:i + 3]
        if CONFIG is None or os.path.realpath(CONFIG) != os.path.realpath(case):
            # the constants are read at import (numba freezes globals): run again with the case
            env = dict(os.environ, **{CONFIG_ENV: os.path.abspath(case)})
            os.execve(sys.executable, [sys.executable, os.path.abspath(__file__), "--reference", case, out], env)
        reference(case, out)
        return
    if "--validate" in argv:
        validate(full="--quick" not in argv)
    if "--bench" in argv:
        bench()
    if not argv:
        print(__doc__)


if __name__ == "__main__":
    main()
