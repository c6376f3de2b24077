"""Fidelity against the independent implementation of MODEL.md in
../shared/spec/golden/ (noise off, dt = 1e-4 s, RK4), with the agreement its README
says to expect, and a time-step convergence check that puts that agreement in scale.
The same comparison at variant values (tests/data/variant_*.toml, where the paper's
equal values differ and the true plant is not the nominal model) against references of
the repository's second implementation, benchmarks/numba_baseline.py --reference."""
import hashlib
import json
import re
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import closed_loop as cl

GOLDEN_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "spec" / "golden"
GOLDEN = GOLDEN_DIR / "paper_noise_off.npz"
DATA = Path(__file__).resolve().parent / "data"
# The golden file's first 0.1 s (records 0..100), its 20 s metrics and meta, kept in the
# repository so that a checkout without shared/ beside it still runs the pointwise
# comparison (it is the only pin on the closed loop's post-step operations and wiring).
SLICE = DATA / "golden_first_100ms.npz"
CONTROLLERS = ("C1", "C2", "C3")
GOLD_CFG = hj.default_config().with_sim(duration=0.1, noise=False, record_every=10)  # as test_closed_loop
MODEL_MD = GOLDEN_DIR.parent / "MODEL.md"
# Variant cases (MODEL.md sec. 6 keys only) and their first 0.1 s from
# benchmarks/numba_baseline.py --reference (regenerated as its docstring says):
# B: MODEL.md's values changed, the true plant differs from the nominal model in 17 keys;
# E: the true plant at MODEL.md's defaults, the nominal model, scenario and gains not.
VARIANTS = ("B", "E")


def _load(path):
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="module")
def ref():
    """The whole golden file where shared/ is beside the checkout, else the shipped slice."""
    return _load(GOLDEN) if GOLDEN.is_file() else _load(SLICE)


def test_shipped_slice_is_the_golden_file():
    if not GOLDEN.is_file():
        pytest.skip(f"golden data not found at {GOLDEN}; the tests use the shipped slice {SLICE.name}")
    full, part = _load(GOLDEN), _load(SLICE)
    assert sorted(full) == sorted(part)
    for k, v in part.items():
        sliced = k.endswith(("_t", "_q", "_Pa", "_Pb", "_tau", "_zhat2"))
        np.testing.assert_array_equal(v, full[k][:101] if sliced else full[k], err_msg=k)
    assert part["C1_q"].shape == (101, 2)


@pytest.fixture(scope="module")
def runs():
    return hj.compare(GOLD_CFG)


def test_golden_conventions(ref):
    meta = json.loads(str(ref["meta"]))
    assert meta["dt"] == 1e-4 and meta["record_every"] == 10 and meta["noise"] is False
    for c in CONTROLLERS:
        n = ref[f"{c}_t"].shape[0]
        assert n in (101, 5001)  # the shipped slice or the whole golden file
        np.testing.assert_allclose(ref[f"{c}_t"], np.arange(n) * 1e-3, rtol=1e-12, atol=1e-15)


def _deviation(rec, ref, c):
    """(max|q - q_ref|, {f: max|f - f_ref| / max|f_ref|} for tau, zhat2, Pa, Pb) over the
    first 101 records of controller c (t <= 0.1 s)."""
    n = 101  # k = 0, 10, ..., 1000
    assert rec["t"].shape[0] == n
    np.testing.assert_allclose(rec["t"], ref[f"{c}_t"][:n], rtol=0, atol=1e-15)
    dq = np.abs(rec["q"] - ref[f"{c}_q"][:n]).max()
    rel = {f: np.abs(rec[f] - ref[f"{c}_{f}"][:n]).max() / np.abs(ref[f"{c}_{f}"][:n]).max()
           for f in ("tau", "zhat2", "Pa", "Pb")}
    return dq, rel


def _assert_first_100ms(rec, ref, c):
    """README: over t <= 0.1 s, max|q - q_ref| <= 1e-9 rad and max|x - x_ref| / max|x_ref| <= 1e-8
    for tau and zhat2 (also Pa, Pb; records are stage-1 values at t_k, the last the final state)."""
    dq, rel = _deviation(rec, ref, c)
    assert dq <= 1e-9, (c, dq)
    for f, r in rel.items():
        assert r <= 1e-8, (c, f, r)


@pytest.mark.parametrize("c", CONTROLLERS)
def test_first_100ms_pointwise(ref, runs, c):
    """README's agreement over t <= 0.1 s (_assert_first_100ms)."""
    rec = runs[c].records
    n = rec["t"].shape[0]
    _assert_first_100ms(rec, ref, c)
    # the comparison has teeth: the three controllers differ from each other by far more
    other = ref[f"{'C2' if c != 'C2' else 'C1'}_tau"][:n]
    assert np.abs(other - ref[f"{c}_tau"][:n]).max() / np.abs(ref[f"{c}_tau"][:n]).max() > 1e-4


def _variant_config(name, **values):
    """The variant's config with GOLD_CFG's [sim] (so the compiled closed loop is shared)."""
    table = tomllib.loads((DATA / f"variant_{name}.toml").read_text())
    for sec, kv in values.items():
        table[sec] = kv
    return hj.default_config().with_values(table).with_sim(**GOLD_CFG.sim)


@pytest.fixture(scope="module")
def variant_refs():
    return {v: _load(DATA / f"variant_{v}_first_100ms.npz") for v in VARIANTS}


@pytest.fixture(scope="module")
def variant_runs():
    return {v: hj.compare(_variant_config(v)) for v in VARIANTS}


def test_variant_files_belong_together(variant_refs):
    """Each reference records the sha256 and text of the TOML it was made from, the golden
    file's conventions, and the TOMLs use only MODEL.md sec. 6's tables and keys."""
    allowed = None
    if MODEL_MD.is_file():  # sec. 6 rows: | `[section]` ... | key, key (default), ... |
        rows = dict(re.findall(r"^\| `\[(\w+)\]`[^|]*\| (.*) \|$", MODEL_MD.read_text(), re.M))
        allowed = {s: set(re.sub(r"\s*\([^)]*\)", "", rows[s]).split(", ")) for s in ("plant", "scenario", "gains")}
        allowed["nominal"] = allowed["plant"]
        assert "fd_phase" not in allowed["scenario"] and "Qe2_coef" in allowed["scenario"]
    for v, r in variant_refs.items():
        raw = (DATA / f"variant_{v}.toml").read_bytes()
        meta = json.loads(str(r["meta"]))
        assert meta["case_sha256"] == hashlib.sha256(raw).hexdigest(), v
        assert meta["case_toml"] == raw.decode() and meta["case_file"] == f"variant_{v}.toml"
        assert "numba_baseline.py" in meta["generator"]
        assert meta["dt"] == 1e-4 and meta["record_every"] == 10 and meta["noise"] is False
        assert sorted(r) == sorted([f"{c}_{f}" for c in CONTROLLERS
                                    for f in ("t", "q", "Pa", "Pb", "tau", "zhat2")] + ["meta"])
        for c in CONTROLLERS:
            np.testing.assert_allclose(r[f"{c}_t"], np.arange(101) * 1e-3, rtol=1e-12, atol=1e-15)
        table = tomllib.loads(raw.decode())
        assert set(table) <= {"plant", "nominal", "scenario", "gains"}, (v, set(table))
        if allowed is not None:
            for sec, kv in table.items():
                assert set(kv) <= allowed[sec], (v, sec, set(kv) - allowed[sec])


@pytest.mark.parametrize("c", CONTROLLERS)
@pytest.mark.parametrize("v", VARIANTS)
def test_variant_first_100ms_pointwise(variant_refs, variant_runs, ref, v, c):
    """The golden tolerances at the variant values, against the second implementation; the
    comparison has teeth: the variant's reference is far from the paper case's golden run."""
    _assert_first_100ms(variant_runs[v][c].records, variant_refs[v], c)
    assert variant_runs[v][c].metrics["fail_reason"] == "ok"
    dq, rel = _deviation({k: variant_refs[v][f"{c}_{k}"] for k in ("t", "q", "tau", "zhat2", "Pa", "Pb")}, ref, c)
    assert dq > 1e-3 and min(rel.values()) > 1e-3, (v, c, dq, rel)


def test_variant_nominal_model_matters(variant_refs):
    """B with the controller's model set to the true plant moves the run far outside the
    tolerances, so the comparison pins which constants each side reads."""
    table = tomllib.loads((DATA / "variant_B.toml").read_text())
    runs = hj.compare(_variant_config("B", nominal=table["plant"]))
    for c in CONTROLLERS:
        dq, rel = _deviation(runs[c].records, variant_refs["B"], c)
        assert dq > 1e-4 and min(rel.values()) > 1e-2, (c, dq, rel)  # measured 8e-4, 4e-2


def test_golden_run_is_healthy_and_saturated(runs):
    """The paper's start-up: the valve saturates at once (|tau| in the 1e3-1e4 V range)."""
    for c, r in runs.items():
        assert r.metrics["finite"] and r.metrics["fail_reason"] == "ok"
        assert min(r.metrics["sat_fraction"]) > 0.9
        assert r.records["usat"].max() == 10.0 and r.records["usat"].min() >= -10.0


@pytest.fixture(scope="module")
def half_step():
    """The first 0.02 s again at dt / 2 (records every 1 ms, as the golden run), in one
    jit(vmap(run)) compile."""
    cfg = GOLD_CFG.with_sim(duration=0.02, dt=5e-5, record_every=20)
    sim = cfg.sim_config()
    pb = hj.stack_params([cfg.params(c) for c in CONTROLLERS])
    keys = jnp.stack([jax.random.PRNGKey(0)] * 3)
    rec = jax.device_get(jax.jit(jax.vmap(lambda p, k: cl.run(p, sim, k)))(pb, keys).records)
    return {c: {k: np.asarray(v[i]) for k, v in rec.items()} for i, c in enumerate(CONTROLLERS)}


def test_halving_dt_changes_q_by_a_tiny_amount(ref, runs, half_step):
    """Over the first 0.02 s (before the saturated start-up amplifies rounding; README)
    halving dt moves q by ~1.5e-6 rad: tiny against the 0.3 rad initial error of link 2
    and the 1e-3 rad scale of the tracking error, and 1e9 times the implementation
    difference to the reference, which therefore is not a matter of time-step error."""
    for c in CONTROLLERS:
        a = half_step[c]
        b = runs[c].records
        np.testing.assert_allclose(a["t"], b["t"][:21], rtol=1e-12, atol=1e-15)
        dq = np.abs(a["q"] - b["q"][:21]).max()
        assert 1e-8 < dq < 5e-6, (c, dq)
        # first record identical (same initial state), differences grow from there
        np.testing.assert_array_equal(a["q"][0], b["q"][0])
        d1 = np.abs(a["q"][1] - b["q"][1]).max()  # after 1 ms
        assert 1e-10 < d1 < 1e-7, (c, d1)
        golden_dq = np.abs(b["q"][:21] - ref[f"{c}_q"][:21]).max()
        assert golden_dq < 1e-6 * dq


@pytest.mark.slow
def test_convergence_order_is_at_least_two():
    """E(h) = max|q_h - q_{h/2}| over 0.006 s for h = 2e-4, 1e-4: E(2e-4) / E(1e-4) ~ 5
    (measured 4.2-5.3, order ~2.3). Not RK4's 16: within 1 ms link 1's chambers reach
    tank and supply pressure, where the orifice root's slope is 1/sqrt(d) (d = 1e4 Pa)
    and beta/V kq u / sqrt(d) dt ~ 4 at dt = 1e-4, the edge of RK4's stability, and the
    pressure clip cuts the trajectory there: a stiff, non-smooth stretch that caps the order."""
    base = hj.default_config().with_sim(noise=False, duration=0.006, controller="C3")
    q = {}
    for dt, every in ((2e-4, 5), (1e-4, 10), (5e-5, 20)):  # records every 1 ms
        q[dt] = hj.simulate(base.with_sim(dt=dt, record_every=every)).records["q"]
    e_big = np.abs(q[2e-4] - q[1e-4]).max()
    e_small = np.abs(q[1e-4] - q[5e-5]).max()
    assert e_small < 5e-6
    assert e_big / e_small > 4.0, e_big / e_small


@pytest.mark.slow
def test_20s_metrics_at_half_the_step(ref):
    """README (Time step): at dt / 2 (noise off) the four 20 s tracking metrics of every
    controller are within 3e-4 relative of the golden ones at dt = 1e-4 (measured: 1.2e-4
    at most, C2's link-2 rms; dt against dt / 4 at most 7.2e-5), so they are the model's,
    not the step's. The step did change them (by more than 1e-7): the clips after each
    step (pressure limits, esat, Proj) make the error first order in dt."""
    out = hj.compare(hj.default_config(), noise=False, dt=5e-5, record_every=2000)
    for c in CONTROLLERS:
        m = out[c].metrics
        got = np.array(m["rms_e1_late"] + m["max_abs_e1_after_2s"])
        rel = np.abs(got / ref[f"{c}_metrics_20s"] - 1)
        assert 1e-7 < rel.max() < 3e-4, (c, rel)


def test_20s_metrics(ref):
    """README: the four 20 s metrics (rms over t >= 10 s, max |e1| over t >= 2 s, per link)
    within 1e-4 relative, for all three controllers, and the paper's ordering (one batched
    run, ~25 s here: in every test run, since the pointwise comparison above covers only
    the saturated first 0.1 s)."""
    out = hj.compare(hj.default_config(), noise=False, record_every=1000)
    for c in CONTROLLERS:
        m = out[c].metrics
        got = np.array(m["rms_e1_late"] + m["max_abs_e1_after_2s"])
        np.testing.assert_allclose(got, ref[f"{c}_metrics_20s"], rtol=1e-4, err_msg=c)
        assert m["finite"] and 0.0 <= m["p_min"] and m["p_max"] <= 5e6
    # the paper's claim (noise off): C1 < C2 < C3 on both links, on both metrics
    for key in ("rms_e1_late", "max_abs_e1_after_2s"):
        for j in range(2):
            assert out["C1"].metrics[key][j] < out["C2"].metrics[key][j] < out["C3"].metrics[key][j], (key, j)
