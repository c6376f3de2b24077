"""Servo valve: saturated flows into the chambers and the valve gain Ru (MODEL.md 1.4, 2.3)."""
from __future__ import annotations

import jax.numpy as jnp

from .numerics import rt
from .params import PlantParams

__all__ = ["ORIFICE_D", "RU_FLOOR_REFS", "spool_weight", "flows", "valve_gain"]

# Where the valve gain's floor is referenced (MODEL.md 2.3: at Pa = Pb = Ps/2).  "mid_range", at
# Pa = Pb = (Ps + Pr)/2, is the same state where Pr = 0 and stays positive for every Pr < Ps,
# where Ps/2 lies below the return pressure once Pr > Ps/2 (the floor can then be 0 or negative).
RU_FLOOR_REFS = ("half_supply", "mid_range")

ORIFICE_D = 1e4  # [Pa] smoothing width of the orifice root rt (sec. 1.4)


def spool_weight(kw, u):
    """w(u) = (1 + tanh(kw u)) / 2: 1 for an opening to supply on side A, 0 for the reverse."""
    return 0.5 * (1.0 + jnp.tanh(kw * u))


def _orifice_terms(p: PlantParams, w, Pa, Pb):
    """Pressure-drop roots seen by chambers A and B for spool direction weight w."""
    ra = w * rt(p.Ps - Pa, ORIFICE_D) + (1.0 - w) * rt(Pa - p.Pr, ORIFICE_D)
    rb = w * rt(Pb - p.Pr, ORIFICE_D) + (1.0 - w) * rt(p.Ps - Pb, ORIFICE_D)
    return ra, rb


def flows(p: PlantParams, usat, Pa, Pb):
    """Load flows (Qa into A, Qb out of B) [m^3/s] for the saturated input ``usat`` [V]."""
    ra, rb = _orifice_terms(p, spool_weight(p.kw, usat), Pa, Pb)
    return p.kq * usat * ra, p.kq * usat * rb


def valve_gain(p: PlantParams, w, Pa, Pb, Va, Vb, floor=1e-3, ref="half_supply"):
    """Ru(w) [N/s/V per joint]: d zeta3/dt per volt of valve input (eq. 6).

    Floored at ``floor`` times its value at a reference state with the same w and
    volumes, so tau = v / Ru never divides by a vanishing or negative gain: Pa = Pb =
    Ps/2 (``ref = "half_supply"``, MODEL.md 2.3; positive where Pr <= Ps/2) or Pa = Pb =
    (Ps + Pr)/2 (``"mid_range"``, the middle of [Pr, Ps]; positive for every Pr < Ps).
    """
    if ref not in RU_FLOOR_REFS:
        raise ValueError(f"ref = {ref!r}; allowed: {', '.join(RU_FLOOR_REFS)}")
    def gain(pa, pb):
        ra, rb = _orifice_terms(p, w, pa, pb)
        return p.beta * p.kq * (p.Aa / Va * ra + p.Ab / Vb * rb)

    p_ref = 0.5 * p.Ps if ref == "half_supply" else 0.5 * (p.Ps + p.Pr)
    return jnp.maximum(gain(Pa, Pb), floor * gain(p_ref, p_ref))
