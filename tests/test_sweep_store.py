"""The resumable block store of a sweep (hydrojax.sweep_store): what a manifest
refuses and names, which stored blocks are reused, and one block's arrays."""
import json
from pathlib import Path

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
               dict(cfg=cfg.with_sim(duration=1.0)), dict(cfg=cfg.with_sim(dtype="float32")),
               dict(pins={3: {"beta": np.asarray(1e9)}}),
               dict(dist=dd.load_distribution({"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}}, cfg))):
        assert st.digest(_manifest(**kw)) != st.digest(base), kw
    # the same name, other bounds: another distribution
    named = [dd.load_distribution({"distribution": {"name": "mine"},
                                   "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": hi}}}, cfg) for hi in (1.1, 1.2)]
    assert st.digest(_manifest(dist=named[0])) != st.digest(_manifest(dist=named[1]))
    # the seed is its own field, not a "config differs"
    assert _manifest(cfg=cfg.with_sim(seed=5))["config_sha256"] == base["config_sha256"]
    assert st.digest(_manifest()) == st.digest(base)
    # the device count where it moves the bits (FMA contraction, GPUs); else left out
    assert "devices" not in base and _manifest(numerics="gpu", devices=2)["devices"] == 2
    assert st.digest(_manifest(numerics="gpu", devices=2)) != st.digest(_manifest(numerics="gpu", devices=4))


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


def test_a_manifest_without_blocks_is_replaced_and_overwrite_discards_the_results_too(tmp_path):
    """A sweep stopped while compiling leaves blocks/manifest.json and no block: nothing to
    resume, so another sweep (or the same one on another device count) simply starts there.
    --overwrite discards the stored blocks and the results made from them, nothing else."""
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, _manifest(), overwrite=False, is_main=True)
    other = _manifest(seed=2, block=8)
    st.prepare_blocks_dir(bdir, other, overwrite=False, is_main=True)
    assert json.loads((bdir / "manifest.json").read_text()) == other
    io.save_npz(bdir / "block_0.npz", index=np.arange(4))
    for f in ("sweep.json", "realizations.npz", "summary.md", "cdf_rms_e1_late.png", "sensitivity_beta.png",
              "notes.txt"):
        (tmp_path / f).write_text("the discarded sweep's" if f != "notes.txt" else "the user's")
    with pytest.raises(SweepError, match="different sweep"):
        st.prepare_blocks_dir(bdir, _manifest(), overwrite=False, is_main=True)
    assert (tmp_path / "sweep.json").exists()  # refused: nothing deleted
    st.prepare_blocks_dir(bdir, _manifest(), overwrite=True, is_main=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks", "notes.txt"]


@pytest.mark.parametrize("damage", ["", '{"format": 1, "n": ', "[1, 2]", "null", "\xff\xfe"])
def test_a_damaged_manifest_is_written_again_and_the_blocks_digests_still_guard(tmp_path, damage):
    """hydrojax writes the manifest atomically, so damage comes from outside: it is no
    traceback, the manifest is written again, and a stored block of another sweep is
    still refused by its own digest (load_block), so nothing of another sweep is reused."""
    bdir = tmp_path / "blocks"
    m = _manifest()
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    (bdir / "manifest.json").write_text(damage)
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    assert json.loads((bdir / "manifest.json").read_text()) == m
    io.save_npz(bdir / "block_0.npz", index=np.arange(4), _start=np.asarray(0), _digest=np.asarray("another"))
    with pytest.raises(SweepError, match="written by a different sweep"):
        st.load_block(bdir / "block_0.npz", st.digest(m), 0, 4)


def test_only_a_block_of_this_sweep_at_this_place_is_reused(tmp_path):
    p = tmp_path / "block_1.npz"
    io.save_npz(p, index=np.arange(4, 8), _start=np.asarray(4), _digest=np.asarray("abc"), x=np.ones(4))
    d = st.load_block(p, "abc", 4, 4)
    np.testing.assert_array_equal(d["x"], np.ones(4))
    assert st.load_block(p, "abc", 0, 4) is None  # another start
    assert st.load_block(p, "abc", 4, 3) is None  # another size (the last block of another n)
    with pytest.raises(SweepError, match="written by a different sweep"):
        st.load_block(p, "xyz", 4, 4)
    q = tmp_path / "block_2.npz"  # an npz without a digest is no block of this sweep either
    io.save_npz(q, index=np.arange(8, 12), _start=np.asarray(8), x=np.ones(4))
    with pytest.raises(SweepError, match="written by a different sweep"):
        st.load_block(q, "abc", 8, 4)
    p.write_bytes(b"not a zip")
    assert st.load_block(p, "abc", 4, 4) is None  # unreadable: recomputed
    assert st.load_block(tmp_path / "missing.npz", "abc", 4, 4) is None


def test_a_block_record_drops_the_padding_and_blanks_failed_realizations():
    codes = {v: k for k, v in st.fail_reasons().items()}
    code = codes["non-finite state"]
    scfg = hj.default_config().with_sim(dt=1e-4).sim_config()
    m = 3  # three realizations, padded to four
    summ = {name: np.arange(4 * 2, dtype=float).reshape(4, 2) + 1 for name in st.METRICS}
    summ["p_min"] = np.array([1e5, 2e5, 3e5, 4e5])  # a whole-arm metric: (n,)
    health = {"alive": np.array([True, False, True, True]), "fail_step": np.array([-1, 250, -1, 7]),
              "reason": np.array([0, code, 0, 0])}
    rec = st.block_record(["C1"], scfg, np.array([4, 5, 6]), {"beta": np.array([1.0, 2.0, 3.0, 4.0])},
                          {"C1": (summ, health)})
    assert all(v.shape[0] == m for v in rec.values())
    np.testing.assert_array_equal(rec["param_beta"], [1.0, 2.0, 3.0])
    name = st.METRICS[0]
    np.testing.assert_array_equal(rec[f"C1_{name}"][[0, 2]], summ[name][[0, 2]])
    assert np.all(np.isnan(rec[f"C1_{name}"][1]))
    np.testing.assert_array_equal(rec["C1_p_min"], [1e5, np.nan, 3e5])
    np.testing.assert_array_equal(rec["C1_finite"], [True, False, True])
    assert list(rec["C1_fail_reason"]) == ["ok", "non-finite state", "ok"]
    np.testing.assert_array_equal(rec["C1_fail_code"], [0, code, 0])  # the code, not the step (250)
    np.testing.assert_allclose(rec["C1_fail_time"][1], 250 * 1e-4, rtol=1e-15)
    assert np.isnan(rec["C1_fail_time"][[0, 2]]).all()


def test_block_rounding_and_the_device_counts_that_resume_a_block_size():
    assert st.effective_block(5, 10, 2) == 6 and st.effective_block(5, 10, 1) == 5
    assert st.effective_block(256, 10, 4) == 12  # at most n, then whole blocks per device
    assert st.resume_devices(6, 10) == [1, 2, 3, 6]
    assert st.resume_devices(12, 10) == [3, 4, 6, 12]  # 12 > n: 1 or 2 devices make blocks of 10
    for stored, n in ((6, 10), (12, 10), (8, 8), (7, 3)):
        for d in range(1, 20):
            assert (st.effective_block(stored, n, d) == stored) is (d in st.resume_devices(stored, n)), (stored, n, d)


def test_another_block_size_only_is_refused_saying_what_resumes_it(tmp_path):
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, _manifest(n=10, block=6), overwrite=False, is_main=True)
    io.save_npz(bdir / "block_0.npz", index=np.arange(6))  # a stored block: something to resume
    with pytest.raises(SweepError, match=r"blocks of this sweep of 6 realizations each, but this run asks for blocks "
                                         r"of 5 .* resume with --block 6 on 1, 2, 3 or 6 devices .*--overwrite"):
        st.prepare_blocks_dir(bdir, _manifest(n=10, block=5), overwrite=False, is_main=True)
    # one device count: "device"; twelve are listed whole, more elided to the first eleven and the last
    for n, stored, asked, hint in ((10, 1, 2, "on 1 device (--devices N"),
                                   (100, 60, 50, "on 1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30 or 60 devices (--devices N"),
                                   (1000, 720, 700, "on 1, 2, 3, 4, 5, 6, 8, 9, 10, 12, 15, ... or 720 devices (")):
        d = tmp_path / f"blocks_{stored}"
        st.prepare_blocks_dir(d, _manifest(n=n, block=stored), overwrite=False, is_main=True)
        io.save_npz(d / "block_0.npz", index=np.arange(stored))
        with pytest.raises(SweepError) as e:
            st.prepare_blocks_dir(d, _manifest(n=n, block=asked), overwrite=False, is_main=True)
        assert f"they resume with --block {stored} {hint}" in str(e.value), (stored, str(e.value))
    # anything else different: a different sweep, named as before
    with pytest.raises(SweepError, match=r"different sweep \(block size: stored 6, now 5; seed: stored 1, now 2\)"):
        st.prepare_blocks_dir(bdir, _manifest(n=10, block=5, seed=2), overwrite=False, is_main=True)


def test_a_resume_on_another_device_count_adopts_the_stored_block_size_only_for_the_same_request(tmp_path):
    bdir = tmp_path / "blocks"
    m = _manifest(n=10, block=6)  # asked for --block 5 on 2 devices
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    assert st.resume_block(bdir, 10, 5, 1) == (5, "")  # no record of the request: left to the manifest check
    st.record_request(bdir, 5)
    st.record_request(bdir, 5)
    assert json.loads((bdir / st.REQUEST).read_text()) == {"manifest_sha256": st.digest(m), "requested_blocks": [5]}
    block, note = st.resume_block(bdir, 10, 5, 1)  # the same --block on 1 device: blocks of 6 again
    assert block == 6 and note == ("resuming the stored blocks of 6 realizations (--block 5 on 1 device(s) would "
                                   "make blocks of 5; results do not depend on the block size)")
    assert st.resume_block(bdir, 10, 5, 3) == (5, "")  # 3 devices round 5 up to 6 themselves
    assert st.resume_block(bdir, 10, 5, 4) == (5, "")  # 4 devices cannot run blocks of 6: refused later
    assert st.resume_block(bdir, 10, 4, 1) == (4, "")  # another --block: refused later
    assert st.resume_block(bdir, 12, 5, 1) == (5, "")  # another n: a different sweep
    assert st.resume_block(tmp_path / "none", 10, 5, 1) == (5, "")
    for bad in (0, -5, True, 2.5):
        assert st.resume_block(bdir, 10, bad, 1) == (bad, "")  # left to the sweep's own input check
    # a record of another sweep (its manifest replaced) is ignored, and --overwrite deletes it
    other = _manifest(n=10, block=6, seed=2)
    st.prepare_blocks_dir(bdir, other, overwrite=True, is_main=True)
    assert not (bdir / st.REQUEST).exists()
    io.save_json(bdir / st.REQUEST, {"manifest_sha256": st.digest(m), "requested_blocks": [5]})
    assert st.resume_block(bdir, 10, 5, 1) == (5, "")
    st.record_request(bdir, 5)
    assert json.loads((bdir / st.REQUEST).read_text())["manifest_sha256"] == st.digest(other)
    assert st.resume_block(bdir, 10, 5, 1)[0] == 6


def test_a_failure_at_the_first_step_has_fail_time_zero():
    """fail_step 0 (e.g. a link over centre at t = 0) is a failure at t = 0, not "healthy" NaN."""
    scfg = hj.default_config().with_sim(dt=1e-4).sim_config()
    code = {v: k for k, v in st.fail_reasons().items()}["non-finite state"]
    summ = {name: np.ones((2, 2)) for name in st.METRICS}
    health = {"alive": np.array([False, True]), "fail_step": np.array([0, -1]), "reason": np.array([code, 0])}
    rec = st.block_record(["C1"], scfg, np.array([0, 1]), {}, {"C1": (summ, health)})
    assert rec["C1_fail_time"][0] == 0.0 and np.isnan(rec["C1_fail_time"][1])


def test_a_changed_config_is_named_key_by_key():
    """The manifest holds the config's digest only; the config kept beside it names what
    changed ('config differs' told nothing), the seed left out as the digest leaves it."""
    import tempfile
    cfg = hj.default_config().with_sim(duration=0.05)
    new = cfg.with_sim(duration=0.1, dtype="float32", seed=5)
    with tempfile.TemporaryDirectory() as d:
        bdir = Path(d) / "blocks"
        st.prepare_blocks_dir(bdir, _manifest(cfg=cfg), overwrite=False, is_main=True,
                              config_toml=cfg.with_sim(seed=0).to_toml())
        io.save_npz(bdir / "block_0.npz", index=np.arange(4))
        with pytest.raises(SweepError, match=r"different sweep \(config: \[sim\] dtype: stored 'float64', now "
                                             r"'float32'; \[sim\] duration: stored 0\.05, now 0\.1\)"):
            st.prepare_blocks_dir(bdir, _manifest(cfg=new), overwrite=False, is_main=True,
                                  config_toml=new.with_sim(seed=0).to_toml())
        (bdir / st.CONFIG_NAME).unlink()  # a sweep stored before the config was kept: the digest only
        with pytest.raises(SweepError, match=r"different sweep \(config \(--config/--duration/--dtype\) differs\)"):
            st.prepare_blocks_dir(bdir, _manifest(cfg=new), overwrite=False, is_main=True,
                                  config_toml=new.with_sim(seed=0).to_toml())
        (bdir / st.CONFIG_NAME).write_text("[sim\nduration = ")  # damaged outside hydrojax: the digest only too
        with pytest.raises(SweepError, match=r"different sweep \(config \(--config/--duration/--dtype\) differs\)"):
            st.prepare_blocks_dir(bdir, _manifest(cfg=new), overwrite=False, is_main=True,
                                  config_toml=new.with_sim(seed=0).to_toml())
        # edited outside hydrojax to hold a key outside any table: the tables are still compared
        (bdir / st.CONFIG_NAME).write_text("note = 1\n" + cfg.with_sim(seed=0).to_toml())
        assert st._config_changes(bdir, new.with_sim(seed=0).to_toml()) == (
            "[sim] dtype: stored 'float64', now 'float32'; [sim] duration: stored 0.05, now 0.1")


# ---------------------------------------------------------------- sweep_store: digest

def test_another_pinned_value_is_another_sweep(tmp_path):
    """--pin 3:beta=1e9 then --pin 3:beta=2e9 into the same --out must not resume
    the blocks computed with the old pinned value."""
    a = _manifest(pins={3: {"beta": np.asarray(1e9)}})
    b = _manifest(pins={3: {"beta": np.asarray(2e9)}})
    assert st.digest(a) != st.digest(b)
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, a, overwrite=False, is_main=True)
    io.save_npz(bdir / "block_000000.npz", index=np.arange(4), _start=np.asarray(0), _digest=np.asarray(st.digest(a)))
    with pytest.raises(SweepError, match="pinned values differs"):
        st.prepare_blocks_dir(bdir, b, overwrite=False, is_main=True)


def test_other_controllers_of_the_same_count_are_another_sweep(tmp_path):
    """--controller C2 into a folder of a --controller C1 sweep is refused naming the
    controllers (not accepted, and then a KeyError for the missing C2 columns)."""
    a, b = _manifest(controllers=["C1"]), _manifest(controllers=["C2"])
    assert st.digest(a) != st.digest(b)
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, a, overwrite=False, is_main=True)
    io.save_npz(bdir / "block_000000.npz", index=np.arange(4), _start=np.asarray(0), _digest=np.asarray(st.digest(a)))
    with pytest.raises(SweepError, match=r"controllers: stored \['C1'\], now \['C2'\]"):
        st.prepare_blocks_dir(bdir, b, overwrite=False, is_main=True)


def test_a_block_of_another_hydrojax_version_is_refused_by_its_digest(tmp_path):
    """Where the manifest is gone or damaged (written again), the blocks' digests are
    what keeps another sweep out (prepare_blocks_dir's docstring); the version must be in it."""
    m = _manifest()
    old = dict(m, hydrojax="0.0.0")
    assert st.digest(old) != st.digest(m)
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    io.save_npz(bdir / "block_000000.npz", index=np.arange(4), _start=np.asarray(0), _digest=np.asarray(st.digest(old)))
    (bdir / "manifest.json").write_text("{")  # damaged
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    with pytest.raises(SweepError, match="written by a different sweep"):
        st.load_block(bdir / "block_000000.npz", st.digest(m), 0, 4)


def test_the_manifest_is_replaced_not_written_in_place(tmp_path):
    """prepare_blocks_dir's docstring says hydrojax writes the manifest atomically:
    a reader of the old manifest (another process checking the folder) sees the old one
    whole, never a truncated or half-written file."""
    bdir = tmp_path / "blocks"
    a = _manifest()
    st.prepare_blocks_dir(bdir, a, overwrite=False, is_main=True)
    with open(bdir / "manifest.json") as reader:  # opened before the manifest is replaced
        st.prepare_blocks_dir(bdir, _manifest(seed=2), overwrite=False, is_main=True)  # no block: replaced
        assert json.loads(reader.read()) == a
    assert json.loads((bdir / "manifest.json").read_text()) == _manifest(seed=2)


# ---------------------------------------------------------------- sweep_store: blocks

def test_a_shorter_block_is_not_reused(tmp_path):
    """load_block returns None for a block of another size, shorter as well as longer."""
    p = tmp_path / "block_000001.npz"
    io.save_npz(p, index=np.arange(4, 7), _start=np.asarray(4), _digest=np.asarray("abc"))
    assert st.load_block(p, "abc", 4, 4) is None
    assert st.load_block(p, "abc", 4, 3) is not None


def test_realization_indices_past_2_31_are_kept():
    """--n is up to 2^32 - 1: the stored index must not wrap at 2^31."""
    scfg = hj.default_config().with_sim(dt=1e-4).sim_config()
    index = np.array([2 ** 31 - 1, 2 ** 31, 2 ** 32 - 2], np.int64)
    summ = {name: np.ones((3, 2)) for name in st.METRICS}
    health = {"alive": np.ones(3, bool), "fail_step": np.full(3, -1), "reason": np.zeros(3, int)}
    rec = st.block_record(["C1"], scfg, index, {}, {"C1": (summ, health)})
    np.testing.assert_array_equal(rec["index"], index)


def test_the_fail_reason_dtype_does_not_depend_on_what_failed():
    """One string dtype whatever fails, so that sweeps with and without failures
    (or a resumed one) write the same realizations.npz dtypes."""
    scfg = hj.default_config().with_sim(dt=1e-4).sim_config()
    code = {v: k for k, v in st.fail_reasons().items()}["non-finite state"]
    summ = {name: np.ones((2, 2)) for name in st.METRICS}
    ok = {"alive": np.ones(2, bool), "fail_step": np.full(2, -1), "reason": np.zeros(2, int)}
    bad = {"alive": np.array([False, True]), "fail_step": np.array([5, -1]), "reason": np.array([code, 0])}
    a = st.block_record(["C1"], scfg, np.arange(2), {}, {"C1": (summ, ok)})
    b = st.block_record(["C1"], scfg, np.arange(2), {}, {"C1": (summ, bad)})
    assert a["C1_fail_reason"].dtype == b["C1_fail_reason"].dtype


def test_every_recorded_block_request_adopts_the_stored_block_size(tmp_path):
    """--block 5 on 2 devices, then --block 6 on 1 device (both blocks of 6): a later
    --block 5 on 1 device still resumes the stored blocks (the first request not forgotten)."""
    bdir = tmp_path / "blocks"
    st.prepare_blocks_dir(bdir, _manifest(n=10, block=6), overwrite=False, is_main=True)
    st.record_request(bdir, 5)
    st.record_request(bdir, 6)
    assert st.resume_block(bdir, 10, 5, 1)[0] == 6
    assert st.resume_block(bdir, 10, 6, 1) == (6, "")


def test_a_refusal_names_the_stored_and_the_new_value_of_each_field_that_shows_one(tmp_path):
    """n, numerics, the hydrojax version and the device count are named with both values
    (the digests' fields by their name only): the user sees which run made the blocks."""
    bdir = tmp_path / "blocks"
    stored = _manifest(numerics="gpu", devices=2)
    st.prepare_blocks_dir(bdir, stored, overwrite=False, is_main=True)
    io.save_npz(bdir / "block_0.npz", index=np.arange(4))
    for now, named in ((_manifest(numerics="gpu", devices=4, n=9),
                        "device count (it moves the last bits under FMA contraction and on GPUs): stored 2, now 4; "
                        "n: stored 8, now 9"),
                       (_manifest(numerics="cpu-no-fma"),
                        "device count (it moves the last bits under FMA contraction and on GPUs): stored 2, now None; "
                        "numerics (XLA FMA setting / platform): stored 'gpu', now 'cpu-no-fma'"),
                       (dict(stored, hydrojax="0.0.1", format=2),
                        "file format differs; hydrojax version: stored '" + hj.__version__ + "', now '0.0.1'")):
        with pytest.raises(SweepError) as e:
            st.prepare_blocks_dir(bdir, now, overwrite=False, is_main=True)
        assert f"holds blocks of a different sweep ({named})." in str(e.value), str(e.value)


def test_a_float32_runs_block_is_stored_in_float64():
    """A float32 sweep's metrics and draws come off the device as float32: the block holds them
    as float64 (a float32 and a float64 sweep write one set of dtypes), exactly, NaN where failed."""
    scfg = hj.default_config().with_sim(dt=1e-4, dtype="float32").sim_config()
    summ = {name: np.full((2, 2), 0.1, np.float32) for name in st.METRICS}
    summ["p_min"] = np.array([1e5, 2e5], np.float32)
    health = {"alive": np.array([True, False]), "fail_step": np.array([-1, 3]), "reason": np.array([0, 1])}
    rec = st.block_record(["C1"], scfg, np.arange(2), {"beta": np.array([1.1e9, 1.2e9], np.float32)},
                          {"C1": (summ, health)})
    for name in st.METRICS:
        assert rec[f"C1_{name}"].dtype == np.float64, name
    assert rec["param_beta"].dtype == rec["C1_fail_time"].dtype == np.float64
    assert rec["C1_rms_e1"][0, 0] == float(np.float32(0.1)) and np.isnan(rec["C1_p_min"][1])


@pytest.mark.parametrize("stored", [0, True])
def test_a_stored_block_size_no_sweep_can_have_is_named_not_resumed(tmp_path, stored):
    """A manifest edited outside hydrojax to block 0 or true: a different sweep named by its
    values, not a resume hint over no device count (an IndexError) or "--block True" (a bool
    is an int to Python)."""
    bdir = tmp_path / "blocks"
    m = _manifest()
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    io.save_npz(bdir / "block_0.npz", index=np.arange(4))
    (bdir / "manifest.json").write_text(json.dumps(dict(m, block=stored)))
    with pytest.raises(SweepError, match=rf"different sweep \(block size: stored {stored!r}, now 4\)"):
        st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)


def test_a_finished_sweeps_files_are_checked_only_by_the_digests_its_manifest_holds(tmp_path):
    """check_files_made_it: a digest the manifest lacks is not a mismatch; one it holds is checked."""
    cfg = hj.default_config()
    dist = dd.load_distribution("robustness", cfg)
    st.check_files_made_it(tmp_path, cfg, dist, {"manifest": {"hydrojax": hj.__version__}})
    st.check_files_made_it(tmp_path, cfg, dist, {"manifest": {"hydrojax": hj.__version__,
                                                             "config_sha256": st.config_digest(cfg)}})
    with pytest.raises(SweepError, match="distribution.toml is not the file that made this sweep"):
        st.check_files_made_it(tmp_path, cfg, dist, {"manifest": {"hydrojax": hj.__version__,
                                                                 "config_sha256": st.config_digest(cfg),
                                                                 "distribution_sha256": "0" * 64}})
