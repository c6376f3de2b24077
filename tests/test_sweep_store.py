"""The resumable block store of a sweep (hydrojax.sweep_store): what a manifest
refuses and names, which stored blocks are reused, and one block's arrays."""
import json

import numpy as np
import pytest

import hydrojax as hj
from hydrojax import distributions as dd
from hydrojax import io
from hydrojax import sweep_store as st
from hydrojax.sweep_store import SweepError


def _manifest(**kw):
    cfg = hj.default_config()
    args = dict(cfg=cfg, dist=dd.load_distribution("robustness", cfg), seed=1, controllers=["C1"], n=8, block=4,
                numerics="cpu-no-fma", pins={})
    args.update(kw)
    return st.manifest(**args)


def test_a_manifest_changes_with_every_field_that_defines_the_results():
    base = _manifest()
    cfg = hj.default_config()
    for kw in (dict(seed=2), dict(n=9), dict(block=8), dict(controllers=["C1", "C2"]), dict(numerics="cpu-fma"),
               dict(cfg=cfg.with_sim(duration=1.0)), dict(pins={3: {"beta": np.asarray(1e9)}}),
               dict(dist=dd.load_distribution({"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}}, cfg))):
        assert st.digest(_manifest(**kw)) != st.digest(base), kw
    # the seed is its own field, not a "config differs"
    assert _manifest(cfg=cfg.with_sim(seed=5))["config_sha256"] == base["config_sha256"]
    assert st.digest(_manifest()) == st.digest(base)


def test_a_directory_of_another_sweep_is_refused_naming_what_differs(tmp_path):
    bdir = tmp_path / "blocks"
    m = _manifest()
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    assert json.loads((bdir / "manifest.json").read_text()) == m
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)  # the same sweep: resumes
    io.save_npz(bdir / "block_0.npz", index=np.arange(4))
    other = _manifest(seed=2, block=8, dist=dd.load_distribution({"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                                                                  hj.default_config()))
    with pytest.raises(SweepError, match=r"block size: stored 4, now 8; distribution differs; seed: stored 1, now 2"):
        st.prepare_blocks_dir(bdir, other, overwrite=False, is_main=True)
    assert (bdir / "block_0.npz").exists()  # refused: nothing deleted
    st.prepare_blocks_dir(bdir, other, overwrite=True, is_main=True)
    assert not (bdir / "block_0.npz").exists() and json.loads((bdir / "manifest.json").read_text()) == other


def test_only_a_block_of_this_sweep_at_this_place_is_reused(tmp_path):
    p = tmp_path / "block_1.npz"
    io.save_npz(p, index=np.arange(4, 8), _start=np.asarray(4), _digest=np.asarray("abc"), x=np.ones(4))
    d = st.load_block(p, "abc", 4, 4)
    np.testing.assert_array_equal(d["x"], np.ones(4))
    assert st.load_block(p, "abc", 0, 4) is None  # another start
    assert st.load_block(p, "abc", 4, 3) is None  # another size (the last block of another n)
    with pytest.raises(SweepError, match="written by a different sweep"):
        st.load_block(p, "xyz", 4, 4)
    p.write_bytes(b"not a zip")
    assert st.load_block(p, "abc", 4, 4) is None  # unreadable: recomputed
    assert st.load_block(tmp_path / "missing.npz", "abc", 4, 4) is None


def test_a_block_record_drops_the_padding_and_blanks_failed_realizations():
    codes = {v: k for k, v in st.fail_reasons().items()}
    code = codes["non-finite state"]
    scfg = hj.default_config().with_sim(dt=1e-4).sim_config()
    m = 3  # three realizations, padded to four
    summ = {name: np.arange(4 * 2, dtype=float).reshape(4, 2) + 1 for name in st.METRICS}
    health = {"alive": np.array([True, False, True, True]), "fail_step": np.array([-1, 250, -1, 7]),
              "reason": np.array([0, code, 0, 0])}
    rec = st.block_record(["C1"], scfg, np.array([4, 5, 6]), {"beta": np.array([1.0, 2.0, 3.0, 4.0])},
                          {"C1": (summ, health)})
    assert all(v.shape[0] == m for v in rec.values())
    np.testing.assert_array_equal(rec["param_beta"], [1.0, 2.0, 3.0])
    name = st.METRICS[0]
    np.testing.assert_array_equal(rec[f"C1_{name}"][[0, 2]], summ[name][[0, 2]])
    assert np.all(np.isnan(rec[f"C1_{name}"][1]))
    np.testing.assert_array_equal(rec["C1_finite"], [True, False, True])
    assert list(rec["C1_fail_reason"]) == ["ok", "non-finite state", "ok"]
    np.testing.assert_allclose(rec["C1_fail_time"][1], 250 * 1e-4, rtol=1e-15)
    assert np.isnan(rec["C1_fail_time"][[0, 2]]).all()
