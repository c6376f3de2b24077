"""Servo valve (MODEL.md 1.4, 2.3): flows against hand-computed values and the
controller-side valve gain Ru with its floor."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import valve

P = hj.default_config().params("C1").plant
PS, PR, KW, BETA = 5e6, 0.0, 50.0, 1.26e9
KQ = np.array([3.2e-8, 2.2e-8])
AA, AB = np.array([1e-3, 1.22e-4]), np.array([5e-4, 1.22e-4])
D = 1e4


def rt(x):
    return x / (x * x + D * D) ** 0.25


def w(u, kw=KW):
    return 0.5 * (1.0 + math.tanh(kw * u))


def hand_flows(u, pa, pb, j, kw=KW, ps=PS, pr=PR):
    """MODEL.md 1.4 written out for joint j with Python floats."""
    wu = w(u, kw)
    qa = KQ[j] * u * (wu * rt(ps - pa) + (1 - wu) * rt(pa - pr))
    qb = KQ[j] * u * (wu * rt(pb - pr) + (1 - wu) * rt(ps - pb))
    return qa, qb


CASES = [
    # u > 0: supply -> A, B -> tank
    ((5.0, 8.0), (2.0e6, 1.0e6), (3.0e6, 4.0e6)),
    # u < 0: A -> tank, supply -> B
    ((-4.0, -10.0), (2.5e6, 4.5e6), (1.5e6, 0.2e6)),
    # near u = 0: both orifice pairs weighted by w(u) (w(0.01) = 0.731, w(-0.02) = 0.269)
    ((0.01, -0.02), (2.0e6, 3.0e6), (3.0e6, 1.0e6)),
    # chambers at supply / tank: the smooth root near 0 (|dP| ~ d)
    ((2.0, -3.0), (PS - 5e3, 1e3), (2e3, PS - 1e4)),
]


# Table 2's kw = 50, Ps = 5 MPa, Pr = 0 everywhere else in this file: a flow law with a
# hard-coded spool gain or supply pressure passes there.
OWN = dict(kw=20.0, ps=6.5e6, pr=3e5)
P_OWN = hj.default_config().with_values({"plant": {"kw": OWN["kw"], "Ps": OWN["ps"], "Pr": OWN["pr"]}}).params("C1").plant
PLANTS = {"table2": (P, dict(kw=KW, ps=PS, pr=PR)), "own": (P_OWN, OWN)}


@pytest.mark.parametrize("plant", list(PLANTS))
@pytest.mark.parametrize("u,pa,pb", CASES)
def test_flows_match_hand_computation(u, pa, pb, plant):
    p, consts = PLANTS[plant]
    qa, qb = valve.flows(p, jnp.asarray(u), jnp.asarray(pa), jnp.asarray(pb))
    for j in range(2):
        ea, eb = hand_flows(u[j], pa[j], pb[j], j, **consts)
        assert float(qa[j]) == pytest.approx(ea, rel=1e-13, abs=1e-25)
        assert float(qb[j]) == pytest.approx(eb, rel=1e-13, abs=1e-25)
    if plant == "own" and u == CASES[2][0]:
        # teeth: near u = 0 both orifices are weighted by w(u), which kw moves
        # (w(0.01) = 0.731 -> 0.599, w(-0.02) = 0.269 -> 0.401)
        other = np.asarray(valve.flows(P, jnp.asarray(u), jnp.asarray(pa), jnp.asarray(pb))[0])
        assert np.all(np.abs(np.asarray(qa) - other) > 5e-3 * np.abs(other))


def test_flow_numbers_of_one_case_written_out():
    # u = 5 V, Pa = 2 MPa, Pb = 3 MPa on link 1: w = 1 to 1e-200, so
    # Qa = kq u rt(3 MPa), Qb = kq u rt(3 MPa); rt(3e6) = 3e6 / (9e12 + 1e8)^(1/4) = 1732.0460...
    qa, qb = valve.flows(P, jnp.array([5.0, 5.0]), jnp.array([2e6, 2e6]), jnp.array([3e6, 3e6]))
    r = 3e6 / (9e12 + 1e8) ** 0.25
    assert r == pytest.approx(1732.04600, rel=1e-7)
    assert float(qa[0]) == pytest.approx(3.2e-8 * 5 * r, rel=1e-14)  # 2.7713e-4 m^3/s
    assert float(qb[0]) == pytest.approx(3.2e-8 * 5 * r, rel=1e-14)
    assert float(qa[0]) == pytest.approx(2.771274e-4, rel=1e-6)


def test_flow_directions_are_physical():
    pa, pb = jnp.array([2e6, 2e6]), jnp.array([3e6, 3e6])
    qa, qb = valve.flows(P, jnp.array([3.0, 3.0]), pa, pb)
    assert bool(jnp.all(qa > 0)) and bool(jnp.all(qb > 0))  # oil into A and out of B
    qa, qb = valve.flows(P, jnp.array([-3.0, -3.0]), pa, pb)
    assert bool(jnp.all(qa < 0)) and bool(jnp.all(qb < 0))
    qa, qb = valve.flows(P, jnp.zeros(2), pa, pb)
    np.testing.assert_array_equal(np.asarray(qa), 0.0)
    np.testing.assert_array_equal(np.asarray(qb), 0.0)
    # a chamber pushed past supply pressure sends oil back through an open supply orifice
    qa, _ = valve.flows(P, jnp.array([3.0, 3.0]), jnp.array([PS + 2e5, PS + 2e5]), pb)
    assert bool(jnp.all(qa < 0))
    # more pressure in A, less flow into it (u > 0)
    f = lambda pa: valve.flows(P, jnp.array([3.0, 3.0]), pa, pb)[0][0]  # noqa: E731
    g = jax.grad(f)(jnp.array([PS, 2e6]))  # at the singular point of the unsmoothed root
    assert math.isfinite(float(g[0])) and float(g[0]) < 0


def test_spool_weight():
    assert float(valve.spool_weight(50.0, jnp.asarray(0.0))) == 0.5
    assert float(valve.spool_weight(50.0, jnp.asarray(1.0))) == pytest.approx(1.0, abs=1e-40)
    assert float(valve.spool_weight(50.0, jnp.asarray(-1.0))) == pytest.approx(0.0, abs=1e-40)
    assert float(valve.spool_weight(50.0, jnp.asarray(0.01))) == pytest.approx(0.5 * (1 + math.tanh(0.5)))


def _hand_ru(wv, pa, pb, va, vb, j):
    pa, pb = float(pa[j]), float(pb[j])
    ra = wv * rt(PS - pa) + (1 - wv) * rt(pa - PR)
    rb = wv * rt(pb - PR) + (1 - wv) * rt(PS - pb)
    return BETA * KQ[j] * (AA[j] / va[j] * ra + AB[j] / vb[j] * rb)


def test_valve_gain_matches_eq6():
    va, vb = np.array([9e-5, 1.7e-4]), np.array([7.5e-5, 2.1e-4])
    pa, pb = np.array([1.5e6, 2.6e6]), np.array([2.0e6, 2.4e6])
    for wv in (1.0, 0.0, 0.3):
        ru = valve.valve_gain(P, jnp.asarray(wv), jnp.asarray(pa), jnp.asarray(pb), jnp.asarray(va), jnp.asarray(vb))
        for j in range(2):
            assert float(ru[j]) == pytest.approx(_hand_ru(wv, pa, pb, va, vb, j), rel=1e-13)
    # it is the derivative of beta (Aa Qa / Va + Ab Qb / Vb) with respect to the input, at fixed w
    ru = valve.valve_gain(P, jnp.asarray(1.0), jnp.asarray(pa), jnp.asarray(pb), jnp.asarray(va), jnp.asarray(vb))
    qa, qb = valve.flows(P, jnp.array([5.0, 5.0]), jnp.asarray(pa), jnp.asarray(pb))
    np.testing.assert_allclose(np.asarray(BETA * (AA * qa / va + AB * qb / vb) / 5.0), np.asarray(ru), rtol=1e-12)


def test_valve_gain_floor():
    va, vb = np.array([9e-5, 1.7e-4]), np.array([7.5e-5, 2.1e-4])
    # w = 1 with A at supply and B at tank: both pressure drops vanish, Ru would be 0
    pa, pb = np.array([PS, PS]), np.array([PR, PR])
    ru = valve.valve_gain(P, jnp.asarray(1.0), jnp.asarray(pa), jnp.asarray(pb), jnp.asarray(va), jnp.asarray(vb))
    half = np.array([PS / 2, PS / 2])
    for j in range(2):
        ref = _hand_ru(1.0, half, half, va, vb, j)
        assert float(ru[j]) == pytest.approx(1e-3 * ref, rel=1e-13)
        assert float(ru[j]) > 0
    # the floor's fraction is the argument's (1e-3 only by default)
    ru = valve.valve_gain(P, jnp.asarray(1.0), jnp.asarray(pa), jnp.asarray(pb), jnp.asarray(va), jnp.asarray(vb),
                          floor=0.02)
    for j in range(2):
        assert float(ru[j]) == pytest.approx(0.02 * _hand_ru(1.0, half, half, va, vb, j), rel=1e-13)
    # beyond the limits the unfloored gain would be negative: still floored
    ru = valve.valve_gain(P, jnp.asarray(1.0), jnp.asarray(pa + 1e5), jnp.asarray(pb - 1e5),
                          jnp.asarray(va), jnp.asarray(vb))
    assert float(ru[0]) == pytest.approx(1e-3 * _hand_ru(1.0, half, half, va, vb, 0), rel=1e-13)
    # far from the floor it is not active
    ru = valve.valve_gain(P, jnp.asarray(0.0), jnp.asarray(pa), jnp.asarray(pb), jnp.asarray(va), jnp.asarray(vb))
    assert float(ru[0]) == pytest.approx(_hand_ru(0.0, pa, pb, va, vb, 0), rel=1e-13)
    assert float(ru[0]) > 0.5 * _hand_ru(0.0, half, half, va, vb, 0)


def test_valve_gain_floor_with_a_return_pressure():
    """The floor's reference, Ru(w; Pa = Pb = Ps/2), takes each chamber's orifice at its own
    pressure drop: with Pr > 0 the supply drop Ps - Ps/2 and the return drop Ps/2 - Pr differ,
    so a floor built with the chambers' orifices swapped is 11 % off (Pr = 0 hides it)."""
    pr = 1e6
    p = hj.default_config().with_values({"plant": {"Pr": pr}}).params("C1").plant
    va, vb = np.array([9e-5, 1.7e-4]), np.array([7.5e-5, 2.1e-4])
    half = PS / 2
    for wv, pa, pb in ((1.0, PS, pr), (0.0, pr, PS)):  # the open orifices see no drop: floored
        ru = valve.valve_gain(p, jnp.asarray(wv), jnp.full(2, pa), jnp.full(2, pb), jnp.asarray(va), jnp.asarray(vb))
        ra0 = wv * rt(PS - half) + (1 - wv) * rt(half - pr)
        rb0 = wv * rt(half - pr) + (1 - wv) * rt(PS - half)
        np.testing.assert_allclose(np.asarray(ru), 1e-3 * BETA * KQ * (AA / va * ra0 + AB / vb * rb0), rtol=1e-12)


def test_valve_gain_floor_referenced_mid_range():
    """``ref = "mid_range"`` references the floor at Pa = Pb = (Ps + Pr)/2: the spec's Ps/2 bit
    for bit where Pr = 0, and positive where Pr > Ps/2, where the spec's reference is not."""
    va, vb = np.array([9e-5, 1.7e-4]), np.array([7.5e-5, 2.1e-4])
    pa, pb = jnp.full(2, PS), jnp.full(2, PR)  # w = 1: both open orifices without a drop, floored
    for wv in (1.0, 0.0, 0.3):
        a = valve.valve_gain(P, jnp.asarray(wv), pa, pb, jnp.asarray(va), jnp.asarray(vb))
        b = valve.valve_gain(P, jnp.asarray(wv), pa, pb, jnp.asarray(va), jnp.asarray(vb), ref="mid_range")
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pr = 4e6  # Pr > Ps/2 = 2.5 MPa
    p = hj.default_config().with_values({"plant": {"Pr": pr}}).params("C1").plant
    mid = (PS + pr) / 2
    # the spec's floor there: not positive on the cylinder (Aa > Ab) at equal volumes
    assert float(valve.valve_gain(p, jnp.asarray(0.0), jnp.full(2, pr), jnp.full(2, PS), 1e-4, 1e-4)[0]) <= 0.0
    assert np.all(np.asarray(valve.valve_gain(p, jnp.asarray(0.0), jnp.full(2, pr), jnp.full(2, PS), 1e-4, 1e-4,
                                              ref="mid_range")) > 0.0)
    for wv, pa, pb in ((1.0, PS, pr), (0.0, pr, PS)):
        args = (p, jnp.asarray(wv), jnp.full(2, pa), jnp.full(2, pb), jnp.asarray(va), jnp.asarray(vb))
        ru = np.asarray(valve.valve_gain(*args, ref="mid_range"))
        ra0 = wv * rt(PS - mid) + (1 - wv) * rt(mid - pr)
        rb0 = wv * rt(mid - pr) + (1 - wv) * rt(PS - mid)
        np.testing.assert_allclose(ru, 1e-3 * BETA * KQ * (AA / va * ra0 + AB / vb * rb0), rtol=1e-12)
        assert np.all(ru > 0)
    with pytest.raises(ValueError, match=r"ref = 'middle'; allowed: half_supply, mid_range"):
        valve.valve_gain(P, 1.0, pa, pb, jnp.asarray(va), jnp.asarray(vb), ref="middle")
