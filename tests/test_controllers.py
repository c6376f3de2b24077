"""Controller C1 and its variants C2, C3 (MODEL.md sec. 2-3) at one RK4 stage:
the control law and every controller state rate against a NumPy transcription
of the spec, the structural decisions ([decision] B^T coupling, variants as data),
the saturation auxiliary system and what the controller is allowed to read."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import controllers as ct
from hydrojax import mlnn, observers, valve
from hydrojax.command_filter import FilterState
from hydrojax.plant import TwoLinkArm, chamber_volumes
from hydrojax.scenario import command

ARM = TwoLinkArm()
CFG = hj.default_config()
OPTS = ct.ControllerOptions()


def _random_state(rng, scale=1.0, push=1.0):
    """A controller state away from its initial zeros (every term of the law active);
    ``push`` scales the filtered force rate a2dot_c (1e4 saturates the valve)."""
    n = 2
    r = lambda *s: jnp.asarray(rng.normal(size=s))  # noqa: E731
    nets = mlnn.init_networks(n, 10, 13, jnp.float64)
    nets = mlnn.NetworkState(W2=0.3 * r(11, 2), V2=nets.V2 + 0.1 * r(5, 10), W3=50.0 * r(14, 2),
                             V3=nets.V3 + 0.1 * r(7, 13), Wdc=20.0 * r(14, 2))
    obs = observers.ObserverState(zhat1=jnp.array([1.04, 0.52]) + 1e-3 * r(2), zhat2=0.2 * r(2),
                                  zhate2=3.0 * r(2), zhat3=jnp.array([700.0, 60.0]) + 20 * r(2),
                                  zhate3=1e3 * r(2))
    f1 = FilterState(a_c=0.1 * r(2), a_dc=2.0 * r(2))
    f2 = FilterState(a_c=jnp.array([650.0, 40.0]) + 30 * r(2), a_dc=1e3 * push * r(2))
    return ct.ControllerState(obs=obs, f1=f1, f2=f2, phi1=1e-3 * r(2), phi2=1e-2 * r(2), phi3=5.0 * r(2),
                              esat=0.05 * scale * r(2), nets=nets)


def _measurement(rng):
    return ct.Measurement(q=jnp.array([1.045, 0.51]) + 1e-3 * jnp.asarray(rng.normal(size=2)),
                          Pa=jnp.array([2.2e6, 2.6e6]) + 1e5 * jnp.asarray(rng.normal(size=2)),
                          Pb=jnp.array([2.9e6, 2.4e6]) + 1e5 * jnp.asarray(rng.normal(size=2)))


def _np(x):
    return np.asarray(x, dtype=float)


def _reference(params, cs, m, cmd, exact=False, ru_floor="half_supply"):
    """MODEL.md 2.1-2.8 and sec. 3 written out (NumPy, arm and valve helpers tested elsewhere);
    ``exact``: the filters' rates adot_c as a_c' = a_dc + 2 wc (a - a_c) (sec. 2.4's option);
    ``ru_floor``: where Ru's floor is referenced (sec. 2.3's Ps/2, or the "mid_range" option)."""
    g, nom, var = params.gains, params.nominal, params.variant
    G = {k: _np(getattr(g, k)) for k in g.__dataclass_fields__}
    use_nn, use_ze, use_es = (float(getattr(var, k)) for k in ("use_nn", "use_zhate", "use_esat"))
    qd, qdd = _np(cmd.q), _np(cmd.qd)
    Aa, Ab, Ps = _np(nom.Aa), _np(nom.Ab), float(nom.Ps)
    qm, Pa, Pb = _np(m.q), _np(m.Pa), _np(m.Pb)
    zeta3 = Aa * Pa - Ab * Pb
    J = _np(ARM.inertia(nom, cmd.q))
    H = _np(ARM.geometry(nom, cmd.q)[1])
    B = np.linalg.solve(J, np.diag(H))
    Binv = np.diag(1 / H) @ J
    zbar3 = B @ zeta3
    Pab = Pa - Pb
    x2 = np.concatenate([[1.0], qd, qdd])
    x3 = np.concatenate([x2, Pab / Ps])
    W2, V2, W3, V3, Wdc = (_np(getattr(cs.nets, k)) for k in ("W2", "V2", "W3", "V3", "Wdc"))
    h2 = np.concatenate([[1.0], np.tanh(V2.T @ x2)])
    h3 = np.concatenate([[1.0], np.tanh(V3.T @ x3)])
    s = Pab / 1e6
    gj = np.where(s > 0, 1 - np.exp(-np.maximum(s, 0)), 0.0)
    psi = np.stack([np.ones(2), (s > 0).astype(float)] + [gj ** p for p in range(1, 13)])  # (14, n)
    F2, F3, Fdc = use_nn * (W2.T @ h2), use_nn * (W3.T @ h3), use_nn * np.sum(Wdc * psi, axis=0)
    o = {k: _np(getattr(cs.obs, k)) for k in ("zhat1", "zhat2", "zhate2", "zhat3", "zhate3")}
    f1c, f1d, f2c, f2d = _np(cs.f1.a_c), _np(cs.f1.a_dc), _np(cs.f2.a_c), _np(cs.f2.a_dc)
    phi1, phi2, phi3, esat = _np(cs.phi1), _np(cs.phi2), _np(cs.phi3), _np(cs.esat)
    e1 = qm - qd
    z1 = e1 - phi1
    wc1, wc2 = G["wc1"], G["wc2"]
    a1 = -G["k1"] * e1 + qdd
    a1dot = f1d + 2 * wc1 * (a1 - f1c) if exact else f1d
    e2hat = o["zhat2"] - f1c
    z2hat = e2hat - phi2
    a2 = Binv @ (-G["k2"] * e2hat - F2 - use_ze * o["zhate2"] + a1dot - z1)
    a2dot = f2d + 2 * wc2 * (a2 - f2c) if exact else f2d
    e3 = zeta3 - f2c
    z3 = e3 - phi3
    v = -G["k3"] * (e3 - esat) - F3 - use_ze * o["zhate3"] - Fdc + a2dot - B.T @ z2hat
    yL, _ = ARM.geometry(nom, m.q)
    Va, Vb = chamber_volumes(nom, yL)
    ru_c = _np(valve.valve_gain(nom, jnp.asarray((v >= 0).astype(float)), m.Pa, m.Pb, Va, Vb, ref=ru_floor))
    tau = v / ru_c
    usat = np.clip(tau, G["u_lo"], G["u_hi"])
    du = ru_c * usat - v
    w = 0.5 * (1 + np.tanh(float(nom.kw) * usat))
    ru_o = _np(valve.valve_gain(nom, jnp.asarray(w), m.Pa, m.Pb, Va, Vb, ref=ru_floor))
    e_o1, eps_o1 = qm - o["zhat1"], zeta3 - o["zhat3"]
    wo1, wo2 = G["wo1"], G["wo2"]
    d = {"zhat1": o["zhat2"] + 3 * wo1 * e_o1, "zhat2": zbar3 + F2 + o["zhate2"] + 3 * wo1 ** 2 * e_o1,
         "zhate2": wo1 ** 3 * e_o1, "zhat3": ru_o * usat + F3 + o["zhate3"] + Fdc + 2 * wo2 * eps_o1,
         "zhate3": wo2 ** 2 * eps_o1}
    s2, s3 = z2hat + wo1 * e_o1 / 2, z3 + eps_o1 / 2
    D2 = 1 - np.tanh(V2.T @ x2) ** 2
    D3 = 1 - np.tanh(V3.T @ x3) ** 2
    d["W2"] = use_nn * G["G_W2"] * (np.outer(h2, s2) - G["g_W2"] * W2)
    d["V2"] = use_nn * G["G_V2"] * (np.outer(x2, D2 * (W2[1:] @ s2)) - G["g_V2"] * V2)
    d["W3"] = use_nn * G["G_W3"] * (np.outer(h3, s3) - G["g_W3"] * W3)
    d["V3"] = use_nn * G["G_V3"] * (np.outer(x3, D3 * (W3[1:] @ s3)) - G["g_V3"] * V3)
    d["Wdc"] = use_nn * G["G_dc"][None, :] * (psi * s3[None, :] - G["g_dc"] * Wdc)
    d["f1.a_c"], d["f1.a_dc"] = f1d + 2 * wc1 * (a1 - f1c), wc1 ** 2 * (a1 - f1c)
    d["f2.a_c"], d["f2.a_dc"] = f2d + 2 * wc2 * (a2 - f2c), wc2 ** 2 * (a2 - f2c)
    d["phi1"] = -G["k1"] * phi1 + phi2 + (f1c - a1)
    d["phi2"] = -G["k2"] * phi2 + B @ (phi3 + f2c - a2)
    d["phi3"] = -G["k3"] * phi3
    d["esat"] = use_es * (-G["ke"] * esat + du)
    return d, tau, usat, {"F2hat": F2, "F3hat": F3, "Fdchat": Fdc, "v": v, "ru": ru_c, "B": B, "du": du}


def _flatten(d: ct.ControllerState):
    out = {k: getattr(d.obs, k) for k in ("zhat1", "zhat2", "zhate2", "zhat3", "zhate3")}
    out.update({k: getattr(d.nets, k) for k in ("W2", "V2", "W3", "V3", "Wdc")})
    out.update({"f1.a_c": d.f1.a_c, "f1.a_dc": d.f1.a_dc, "f2.a_c": d.f2.a_c, "f2.a_dc": d.f2.a_dc,
                "phi1": d.phi1, "phi2": d.phi2, "phi3": d.phi3, "esat": d.esat})
    return out


CASES = [(0, 1.0), (1, 1.0), (2, 1e4), (3, 1e4)]


def _distinct_gains(cfg):
    """Every gain a number of its own: Table 2 gives all five leakages 0.1, G_V2 = G_V3 and
    both joints the same k3, ke, wo, wc and e0, so a law that reads one gain's name (or
    joint) for another's agrees with the spec there."""
    gains = {}
    for i, (k, v) in enumerate(sorted(cfg.gains.items())):
        a = np.asarray(v, float) * (0.8 + 0.4 * ((i * 0.6180339887) % 1.0))
        gains[k] = (a * np.linspace(1.0, 1.15, a.size)).tolist() if a.ndim else float(a)
    return cfg.with_values({"gains": gains})


CFGS = {"table2": CFG, "distinct": _distinct_gains(CFG)}


def test_distinct_gains_are_distinct():
    g = CFGS["distinct"].gains
    values = [float(x) for v in g.values() for x in np.ravel(v)]
    assert len(set(values)) == len(values)


@pytest.mark.parametrize("gains", list(CFGS))
@pytest.mark.parametrize("controller", ["C1", "C2", "C3"])
@pytest.mark.parametrize("seed,push", CASES)
def test_control_law_and_rates_match_spec(controller, seed, push, gains):
    rng = np.random.default_rng(seed)
    params = CFGS[gains].params(controller)
    cs, m = _random_state(rng, push=push), _measurement(rng)
    cmd = command(params.scenario, jnp.asarray(1.3 + seed))
    d, tau, aux = ct.controller_derivative(ARM, params, OPTS, cs, m, cmd)
    rd, rtau, rusat, raux = _reference(params, cs, m, cmd)
    np.testing.assert_allclose(np.asarray(tau), rtau, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(aux["usat"]), rusat, rtol=1e-11, atol=1e-12)
    for k in ("F2hat", "F3hat", "Fdchat"):
        np.testing.assert_allclose(np.asarray(aux[k]), raux[k], rtol=1e-11, atol=1e-9, err_msg=k)
    got = _flatten(d)
    for k, ref in rd.items():
        scale = max(np.abs(ref).max(), 1e-300)
        np.testing.assert_allclose(np.asarray(got[k]), ref, rtol=1e-10, atol=1e-11 * scale, err_msg=k)


@pytest.mark.parametrize("flags", [(1.0, 1.0, 0.0), (0.0, 1.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)])
def test_each_variant_flag_switches_only_its_own_part(flags):
    """Variant's flags are data, one part each (params.Variant): C1, C2 and C3 have
    use_esat = use_nn, so a law that read one for the other agrees with the spec there;
    mixed flags (an ablation built by hand) separate them."""
    rng = np.random.default_rng(11)
    base = CFGS["distinct"].params("C1")
    var = hj.params.Variant(**{k: jnp.asarray(f) for k, f in zip(("use_nn", "use_zhate", "use_esat"), flags)})
    params = dataclasses.replace(base, variant=var)
    cs, m = _random_state(rng, push=1e4), _measurement(rng)
    cmd = command(params.scenario, jnp.asarray(2.1))
    d, tau, aux = ct.controller_derivative(ARM, params, OPTS, cs, m, cmd)
    rd, rtau, _, raux = _reference(params, cs, m, cmd)
    np.testing.assert_allclose(np.asarray(tau), rtau, rtol=1e-11)
    got = _flatten(d)
    for k, ref in rd.items():
        scale = max(np.abs(ref).max(), 1e-300)
        np.testing.assert_allclose(np.asarray(got[k]), ref, rtol=1e-10, atol=1e-11 * scale, err_msg=k)
    assert np.any(raux["du"] != 0)  # a saturated joint, so the esat rate is nonzero where it is on
    assert bool(jnp.any(d.esat != 0)) == bool(flags[2])


@pytest.mark.parametrize("controller", ["C1", "C3"])
def test_exact_filter_rate_option_matches_spec(controller):
    """ControllerOptions(exact_filter_rate=True): a2 and v take a_c' = a_dc + 2 wc (a - a_c)
    instead of a_dc (sec. 2.4); against the reference with and without it."""
    opts = ct.ControllerOptions(exact_filter_rate=True)
    for seed, push in CASES[:2]:
        rng = np.random.default_rng(seed)
        params = CFG.params(controller)
        cs, m = _random_state(rng, push=push), _measurement(rng)
        cmd = command(params.scenario, jnp.asarray(1.3 + seed))
        d, tau, _ = ct.controller_derivative(ARM, params, opts, cs, m, cmd)
        rd, rtau, _, _ = _reference(params, cs, m, cmd, exact=True)
        np.testing.assert_allclose(np.asarray(tau), rtau, rtol=1e-11, atol=1e-12)
        got = _flatten(d)
        for k, ref in rd.items():
            scale = max(np.abs(ref).max(), 1e-300)
            np.testing.assert_allclose(np.asarray(got[k]), ref, rtol=1e-10, atol=1e-11 * scale, err_msg=k)
        # the option changes the law here (the filters lag their inputs)
        _, rtau0, _, _ = _reference(params, cs, m, cmd, exact=False)
        assert np.abs(rtau - rtau0).max() > 1e-6 * np.abs(rtau0).max()


@pytest.mark.parametrize("controller", ["C1", "C3"])
def test_ru_floor_option_reaches_the_law_and_the_observer(controller):
    """ControllerOptions(ru_floor="mid_range") with the nominal Pr = 4 MPa > Ps/2 (which a
    Config accepts only with that option): measured pressures at the open orifices' ends
    (Pa = Ps, Pb = Pr) put the controller's and the observer's Ru on their floor, referenced
    at (Ps + Pr)/2: tau = v / Ru and zhat3' as the reference gives them, positive Ru, tau of
    the sign of v; the spec's floor, referenced at Ps/2, would give another Ru there."""
    cfg = CFG.with_values({"nominal": {"Pr": 4e6}, "sim": {"ru_floor": "mid_range"}})
    opts = cfg.sim_config().controller
    assert opts.ru_floor == "mid_range"
    params = cfg.params(controller)
    differs = 0
    for seed in (0, 1):
        for pa, pb in ((5e6, 4e6), (4e6, 5e6)):  # the ends of either direction's open orifices
            rng = np.random.default_rng(seed)
            cs = _random_state(rng)
            m = ct.Measurement(q=jnp.array([1.045, 0.51]), Pa=jnp.full(2, pa), Pb=jnp.full(2, pb))
            cmd = command(params.scenario, jnp.asarray(1.3 + seed))
            d, tau, aux = ct.controller_derivative(ARM, params, opts, cs, m, cmd)
            rd, rtau, _, raux = _reference(params, cs, m, cmd, ru_floor="mid_range")
            np.testing.assert_allclose(np.asarray(tau), rtau, rtol=1e-11)
            np.testing.assert_allclose(np.asarray(d.obs.zhat3), rd["zhat3"], rtol=1e-10)
            assert np.all(np.sign(np.asarray(tau)) == np.sign(raux["v"])) and np.all(raux["ru"] > 0)
            _, _, _, spec = _reference(params, cs, m, cmd)  # the spec's floor at these pressures
            differs += int(np.sum(np.abs(spec["ru"] - raux["ru"]) > 1e-6 * np.abs(raux["ru"])))
    assert differs > 0  # the cases above reach the floor, where the two references differ


def test_reference_cases_exercise_both_valve_directions_and_saturation():
    # guards the test above: its random states cover v >= 0, v < 0, and saturated and free inputs
    signs, sat, free = set(), False, False
    for seed, push in CASES:
        rng = np.random.default_rng(seed)
        params = CFG.params("C1")
        cs, m = _random_state(rng, push=push), _measurement(rng)
        _, tau, usat, aux = _reference(params, cs, m, command(params.scenario, jnp.asarray(1.3 + seed)))
        signs |= set(np.sign(aux["v"]).tolist())
        sat |= bool(np.any(tau != usat))
        free |= bool(np.any(tau == usat))
    assert signs == {-1.0, 1.0} and sat and free


def test_coupling_term_is_b_transpose():
    """tau depends on zhat2 only through -B(q_d)^T z2hat / Ru ([decision] sec. 2.6): B is not
    symmetric here (H1 ~ 0.13 m, H2 = 1), so B and B^T give different Jacobians."""
    rng = np.random.default_rng(5)
    params = CFG.params("C1")
    cs, m = _random_state(rng), _measurement(rng)
    cmd = command(params.scenario, jnp.asarray(2.0))

    def tau_of(z2):
        cs2 = dataclasses.replace(cs, obs=dataclasses.replace(cs.obs, zhat2=z2))
        return ct.controller_derivative(ARM, params, OPTS, cs2, m, cmd)[1]

    Jt = np.asarray(jax.jacfwd(tau_of)(cs.obs.zhat2))
    _, _, _, aux = _reference(params, cs, m, cmd)
    B, ru = aux["B"], aux["ru"]
    assert np.abs(B - B.T).max() > 0.1 * np.abs(B).max()
    np.testing.assert_allclose(Jt, -B.T / ru[:, None], rtol=1e-10)


def test_variants_switch_the_extended_states_and_networks():
    rng = np.random.default_rng(6)
    cs, m = _random_state(rng), _measurement(rng)
    t = jnp.asarray(1.0)

    def outputs(controller, obs_change):
        params = CFG.params(controller)
        cs2 = dataclasses.replace(cs, obs=dataclasses.replace(cs.obs, **obs_change))
        d, tau, aux = ct.controller_derivative(ARM, params, OPTS, cs2, m, command(params.scenario, t))
        return d, tau, aux

    for c, uses in (("C1", True), ("C2", False), ("C3", False)):
        d0, tau0, _ = outputs(c, {})
        d1, tau1, _ = outputs(c, {"zhate3": cs.obs.zhate3 + 1e3, "zhate2": cs.obs.zhate2 + 10.0})
        # v contains zhate3 and a2 (hence the a2 filter's rate) contains zhate2 only in C1
        assert bool(jnp.any(tau0 != tau1)) == uses, c
        assert bool(jnp.any(d0.f2.a_dc != d1.f2.a_dc)) == uses, c
        # the observers run in every variant
        assert bool(jnp.all(d0.obs.zhat2 != d1.obs.zhat2)), c
    _, _, aux3 = outputs("C3", {})
    for k in ("F2hat", "F3hat", "Fdchat"):
        np.testing.assert_array_equal(np.asarray(aux3[k]), 0.0)  # weights are nonzero, output is not used
    d3, _, _ = outputs("C3", {})
    for leaf in jax.tree_util.tree_leaves(d3.nets) + [d3.esat]:
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)  # no adaptation, esat held
    _, _, aux1 = outputs("C1", {})
    assert all(bool(jnp.all(aux1[k] != 0)) for k in ("F2hat", "F3hat", "Fdchat"))
    # C2 differs from C1 in k3 (sec. 3) and C3 has C1's k3
    assert float(CFG.params("C2").gains.k3[0]) == 350.0 and float(CFG.params("C3").gains.k3[0]) == 300.0


def test_controller_reads_only_nominal_model():
    rng = np.random.default_rng(7)
    params = CFG.params("C1")
    cs, m = _random_state(rng), _measurement(rng)
    cmd = command(params.scenario, jnp.asarray(0.7))
    other_plant = jax.tree_util.tree_map(lambda x: x * 1.37 + 0.1, params.plant)
    out_a = ct.controller_derivative(ARM, params, OPTS, cs, m, cmd)
    out_b = ct.controller_derivative(ARM, dataclasses.replace(params, plant=other_plant), OPTS, cs, m, cmd)
    for a, b in zip(jax.tree_util.tree_leaves(out_a), jax.tree_util.tree_leaves(out_b)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # so does its initial state (zhat3(0) = zeta3 and a2(0)'s B^-1 from the nominal model)
    cmd0 = command(params.scenario, jnp.asarray(0.0))
    init_a = ct.init_controller(ARM, params, OPTS, m, cmd0)
    init_b = ct.init_controller(ARM, dataclasses.replace(params, plant=other_plant), OPTS, m, cmd0)
    for a, b in zip(jax.tree_util.tree_leaves(init_a), jax.tree_util.tree_leaves(init_b)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other_nom = dataclasses.replace(params.nominal, beta=params.nominal.beta * 0.8)
    out_c = ct.controller_derivative(ARM, dataclasses.replace(params, nominal=other_nom), OPTS, cs, m, cmd)
    assert bool(jnp.any(out_c[1] != out_a[1]))


def test_init_controller():
    params = CFG.params("C1")
    rng = np.random.default_rng(8)
    m0 = _measurement(rng)
    cmd0 = command(params.scenario, jnp.asarray(0.0))
    cs = ct.init_controller(ARM, params, OPTS, m0, cmd0)
    nom, g = params.nominal, params.gains
    zeta3 = nom.Aa * m0.Pa - nom.Ab * m0.Pb
    np.testing.assert_array_equal(np.asarray(cs.obs.zhat1), np.asarray(m0.q))
    np.testing.assert_array_equal(np.asarray(cs.obs.zhat3), np.asarray(zeta3))
    a1 = -g.k1 * (m0.q - cmd0.q) + cmd0.qd
    np.testing.assert_allclose(np.asarray(cs.f1.a_c), np.asarray(a1), rtol=1e-15)
    # a2(0) with e2hat = 0 - a1, F2 = 0, zhate2 = 0, a1dot_c = 0 and z1 = e1
    J = np.asarray(ARM.inertia(nom, cmd0.q))
    H = np.asarray(ARM.geometry(nom, cmd0.q)[1])
    a2 = np.diag(1 / H) @ J @ np.asarray(g.k2 * a1 - (m0.q - cmd0.q))
    np.testing.assert_allclose(np.asarray(cs.f2.a_c), a2, rtol=1e-12)
    for leaf in (cs.f1.a_dc, cs.f2.a_dc, cs.phi1, cs.phi2, cs.phi3, cs.esat, cs.obs.zhat2, cs.obs.zhate2,
                 cs.obs.zhate3, cs.nets.W2, cs.nets.W3, cs.nets.Wdc):
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)


@pytest.mark.parametrize("gains", list(CFGS))
@pytest.mark.parametrize("mode", ct.ESAT_MODES)
def test_saturation_auxiliary_modes(mode, gains):
    """With Table 2 both joints share e0 = 0.1 and ke = 5 and the radii coincide (M_V2 = M_V3,
    M_W3 = M_Wdc): the distinct gains catch a law or clip that reads another gain or a constant."""
    params = CFGS[gains].params("C1")
    g = params.gains
    e0, ke = np.asarray(g.e0, float), np.asarray(g.ke, float)
    # joint 1 just outside its e0, joint 2 just inside its own (both sides of 0.1 when distinct)
    esat = jnp.asarray([1.05 * e0[0], -0.95 * e0[1]])
    z3, du = jnp.array([40.0, -15.0]), jnp.array([-3e4, 2e3])
    r = np.asarray(ct._esat_rate(mode, g, esat, z3, du))
    e, zz, dd = np.asarray(esat), np.asarray(z3), np.asarray(du)
    lin = -ke * e + dd
    if mode in ("clamp", "linear"):
        np.testing.assert_allclose(r, lin, rtol=1e-15)
    elif mode == "off":
        np.testing.assert_array_equal(r, 0.0)
    else:  # paper: outside |esat| >= e0 the printed law, inside frozen
        expect = -ke[0] * e[0] - (abs(zz[0] * dd[0]) + dd[0] ** 2 / 2) / e[0] ** 2 * e[0] + dd[0]
        assert r[0] == pytest.approx(expect, rel=1e-13)
        assert r[1] == 0.0
    # a tiny esat inside the dead zone (reachable in float32 at 1e-10) keeps a finite,
    # zero gradient: a division threshold of 0 gave NaN in reverse mode there
    for dt, tiny in ((jnp.float64, 1e-100), (jnp.float32, 1e-18), (jnp.float32, 1e-10)):
        gd = CFGS[gains].params("C1", dtype=dt).gains
        es = jnp.asarray([tiny, -tiny], dt)
        grad = jax.grad(lambda s: jnp.sum(ct._esat_rate(mode, gd, s, z3.astype(dt), du.astype(dt))))(es)
        expect = -np.asarray(gd.ke) if mode in ("clamp", "linear") else 0.0
        np.testing.assert_allclose(np.asarray(grad), expect, rtol=1e-6, err_msg=f"{mode} {dt.__name__} {tiny}")
    # the post-step clip acts in clamp mode only, then Proj: every matrix starts at 10x
    # its radius (MODEL.md 2.8), so a post-step without Proj fails here
    cs = _random_state(np.random.default_rng(9), scale=10.0)
    radii = {name: float(getattr(g, "M_" + name)) for name in ("W2", "V2", "W3", "V3", "Wdc")}
    start = {name: getattr(cs.nets, name) * (10.0 * r / float(jnp.linalg.norm(getattr(cs.nets, name))))
             for name, r in radii.items()}
    cs = dataclasses.replace(cs, nets=mlnn.NetworkState(**start), esat=jnp.asarray([0.3, -0.25]))
    post = ct.controller_post_step(params, ct.ControllerOptions(esat_mode=mode), cs)
    for name, r in radii.items():
        assert float(jnp.linalg.norm(getattr(post.nets, name))) == pytest.approx(r, rel=1e-13), name
        np.testing.assert_allclose(np.asarray(getattr(post.nets, name)), np.asarray(start[name]) / 10.0,
                                   rtol=1e-13)  # radial: 10x the radius scaled back by 10
    if mode == "clamp":
        np.testing.assert_array_equal(np.asarray(post.esat), np.clip(np.asarray(cs.esat), -e0, e0))
        assert np.all(np.abs(np.asarray(cs.esat)) > e0)  # the clip acts on both joints
    else:
        np.testing.assert_array_equal(np.asarray(post.esat), np.asarray(cs.esat))


def test_unsaturated_input_leaves_esat_at_rest():
    """du = Ru usat - v vanishes when the valve is not saturated: esat only decays."""
    rng = np.random.default_rng(10)
    params = CFG.params("C1")
    seen_sat = seen_free = False
    for i in range(20):
        cs, m = _random_state(rng, push=1e4 if i % 2 else 1.0), _measurement(rng)
        d, tau, aux = ct.controller_derivative(ARM, params, OPTS, cs, m, command(params.scenario, jnp.asarray(3.0)))
        free = np.asarray(aux["usat"] == tau)
        rate = np.asarray(d.esat + params.gains.ke * cs.esat)  # = du
        _, _, _, raux = _reference(params, cs, m, command(params.scenario, jnp.asarray(3.0)))
        np.testing.assert_allclose(rate[free], 0.0, atol=1e-9 * np.abs(raux["v"]).max())
        if np.any(~free):
            assert np.all(np.abs(rate[~free]) > 0)
        seen_sat |= bool(np.any(~free))
        seen_free |= bool(np.any(free))
    assert seen_sat and seen_free


@pytest.mark.parametrize("gains", list(CFGS))
def test_paper_mode_rate_in_the_law_uses_z3_and_du(gains):
    """esat_mode="paper" through controller_derivative (not only _esat_rate): both joints
    outside e0 with a saturated valve, so the printed outer law's |z3 du| term acts; z3 =
    e3 - phi3 with phi3 != 0 here, so a law fed e3 (or zeta3) instead of z3 differs."""
    params = CFGS[gains].params("C1")
    g = params.gains
    e0, ke = np.asarray(g.e0, float), np.asarray(g.ke, float)
    opts = ct.ControllerOptions(esat_mode="paper")
    seen = 0
    for seed in (2, 3):
        rng = np.random.default_rng(seed)
        cs, m = _random_state(rng, push=1e4), _measurement(rng)
        cs = dataclasses.replace(cs, esat=jnp.asarray([1.5 * e0[0], -2.0 * e0[1]]))
        cmd = command(params.scenario, jnp.asarray(1.3 + seed))
        d, _, _ = ct.controller_derivative(ARM, params, opts, cs, m, cmd)
        _, _, _, raux = _reference(params, cs, m, cmd)
        nom = params.nominal
        zeta3 = _np(nom.Aa) * _np(m.Pa) - _np(nom.Ab) * _np(m.Pb)
        z3 = zeta3 - _np(cs.f2.a_c) - _np(cs.phi3)
        e, du = _np(cs.esat), raux["du"]
        expect = -ke * e - (np.abs(z3 * du) + du ** 2 / 2) / e ** 2 * e + du
        np.testing.assert_allclose(np.asarray(d.esat), expect, rtol=1e-10)
        seen += int(np.sum(du != 0))
    assert seen > 0  # the saturated cases reach the |z3 du| term


def test_paper_mode_boundary_belongs_to_the_outer_law():
    """MODEL.md 2.7: the printed law holds for |esat| >= e0 (the boundary included)."""
    g = CFGS["distinct"].params("C1").gains
    e0, ke = np.asarray(g.e0, float), np.asarray(g.ke, float)
    esat = jnp.asarray([e0[0], -e0[1]])
    z3, du = jnp.array([40.0, -15.0]), jnp.array([-3e4, 2e3])
    r = np.asarray(ct._esat_rate("paper", g, esat, z3, du))
    e, zz, dd = np.asarray(esat), np.asarray(z3), np.asarray(du)
    expect = -ke * e - (np.abs(zz * dd) + dd ** 2 / 2) / e ** 2 * e + dd
    np.testing.assert_allclose(r, expect, rtol=1e-13)


def test_init_controller_keeps_the_run_precision():
    """A float32 run's controller state (and its rates) is float32 throughout, the networks included
    (their dtype follows the measurements, not a float64 default)."""
    params = CFG.params("C1", dtype=jnp.float32)
    rng = np.random.default_rng(8)
    m64 = _measurement(rng)
    m0 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), m64)
    cmd0 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32),
                                  command(params.scenario, jnp.asarray(0.0, jnp.float32)))
    cs = ct.init_controller(ARM, params, OPTS, m0, cmd0)
    leaves = jax.tree_util.tree_leaves(cs)
    assert leaves and all(leaf.dtype == jnp.float32 for leaf in leaves)
    # and so is the law at a stage, away from the initial zeros: the networks' leading 1s
    # (of x and of h) and the valve direction are made in the run's dtype, not float64
    cs = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), _random_state(rng, push=1e4))
    cmd = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32),
                                 command(params.scenario, jnp.asarray(1.3, jnp.float32)))
    out = ct.controller_derivative(ARM, params, OPTS, cs, m0, cmd)
    post = ct.controller_post_step(params, OPTS, cs)
    leaves = jax.tree_util.tree_leaves((out, post))
    assert len(leaves) > 20 and all(leaf.dtype == jnp.float32 for leaf in leaves)


def test_observer_ru_weights_the_applied_not_the_commanded_input():
    """zhat3' uses Ru(w(usat)) usat (sec. 2.2-2.3): with Table 1's kw = 50 1/V, w(usat) and
    w(tau) are both 0 or 1 to the last bit once saturated, so a soft spool (small nominal kw)
    is what separates the applied input from the unsaturated command."""
    params = CFG.with_values({"nominal": {"kw": 0.05}}).params("C1")
    seen = 0
    for seed in (2, 3):
        rng = np.random.default_rng(seed)
        cs, m = _random_state(rng, push=1e4), _measurement(rng)
        cmd = command(params.scenario, jnp.asarray(1.3 + seed))
        d, tau, aux = ct.controller_derivative(ARM, params, OPTS, cs, m, cmd)
        rd, _, rusat, _ = _reference(params, cs, m, cmd)
        np.testing.assert_allclose(np.asarray(d.obs.zhat3), rd["zhat3"], rtol=1e-10)
        seen += int(np.sum(np.asarray(tau) != rusat))
    assert seen > 0  # saturated joints, where tau and usat differ


def test_options_defaults_are_the_spec_and_the_config_defaults():
    """ControllerOptions() built directly (as in these tests) is the spec's default choice:
    clamp esat (2.7), a_dc as adot_c (2.4), widths 10 and 13 (2.1), Ru floor at Ps/2 (2.3),
    the same as a default Config's."""
    o = ct.ControllerOptions()
    assert (o.esat_mode, o.exact_filter_rate, o.hidden2, o.hidden3, o.ru_floor) == \
        ("clamp", False, 10, 13, "half_supply")
    assert o == hj.default_config().sim_config().controller


def test_options_refuse_an_unknown_mode_when_built():
    """Both option names are checked where the options are built (not at trace time, where
    a misspelt Ru floor would only fail inside valve_gain, under another name)."""
    with pytest.raises(ValueError, match=r"^esat_mode = 'clip'; allowed: clamp, paper, linear, off$"):
        ct.ControllerOptions(esat_mode="clip")
    with pytest.raises(ValueError, match=r"^ru_floor = 'mid'; allowed: half_supply, mid_range$"):
        ct.ControllerOptions(ru_floor="mid")
    assert ct.ControllerOptions(ru_floor="mid_range").ru_floor == "mid_range"
