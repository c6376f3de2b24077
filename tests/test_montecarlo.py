"""Monte Carlo engine: bitwise reproducibility, failures, statistics, resume, CLI.

Bitwise comparisons need the sweep's XLA settings (no FMA contraction, N host
devices), which must be set before JAX starts, so the sweeps run in two
subprocesses (1 and 2 host devices, started together) and the tests below
check what they wrote.  Sizes are tiny (10 realizations x 200 steps).
"""
import dataclasses
import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path
from types import SimpleNamespace as NS

import jax
import numpy as np
import pytest

import hydrojax as hj
from hydrojax import ConfigError, host, montecarlo as mc
from hydrojax import closed_loop as cl
from hydrojax import distributions as dd

N, DURATION, PINNED, OVER = 10, 0.02, 3, 7
OVER_CENTRE = "link over centre (actuator moment arm H(q) <= 0)"  # the core's FAIL_REASONS[5]
CTRL = ("C1", "C2")


class _Stop(Exception):
    """Raised by a test's stand-in to end a run where it has seen what it checks."""


SCRIPT = textwrap.dedent(r'''
    import json, sys
    from pathlib import Path
    from hydrojax import montecarlo as mc
    assert mc.configure_host()["applied"]
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    root, mode = Path(sys.argv[1]), sys.argv[2]
    common = dict(controllers=("C1", "C2"), n=10, duration=0.02, traces=False, plots=False)
    # an absurd bulk modulus: realization 3 must fail; realization 7 starts with link 1 over centre
    pin = {3: {"beta": 1e14}, 7: {"q0": [2.6, 0.2]}}
    info = {"devices": len(jax.devices())}
    if mode == "two":
        mc.sweep(block=4, out=root / "b4", pin=pin, **common)        # 2 per device, last block padded
        # 5 per device, one block of all 10: the realizations' draws (and noise keys) then have the
        # shape of the capacity column's draws of all 10 just compiled above, so only the closed
        # loop compiles again; an odd count per device, not a multiple of any SIMD width
        mc.sweep(block=10, out=root / "b10", pin=pin, **common)
        mc.sweep(block=4, out=root / "b4_nopin", **common)
        class Stop(Exception):
            pass
        def stop(j):
            if j == 1:
                raise Stop
        try:
            mc.sweep(block=4, out=root / "resumed", pin=pin, after_block=stop, **common)
        except Stop:
            pass
        info["after_interrupt"] = sorted(p.name for p in (root / "resumed" / "blocks").glob("block_*"))
        ran = []
        mc.sweep(block=4, out=root / "resumed", pin=pin, after_block=ran.append, **common)
        info["resumed_ran"] = ran
        ran = []  # the finished sweep run again: every block (the short last one too) is reused
        mc.sweep(block=4, out=root / "resumed", pin=pin, after_block=ran.append, **common)
        info["rerun_ran"] = ran
        mc.sweep(block=3, out=root / "b3", pin=pin, **common)        # rounded up to 4: 2 per device
        # re-simulated on both devices: 3 realizations padded to 4 (2 per device), then dropped
        res = mc.load_sweep(root / "b4")
        r = mc.resimulate(res, "C1", [8, 0, 5], record_every=50)
        from hydrojax import host
        info["resim_two"] = {"equal": all(np.array_equal(r["metrics"][m], res.metrics["C1"][m][[8, 0, 5]])
                                          for m in mc.METRICS),
                             "close": all(np.allclose(r["metrics"][m], res.metrics["C1"][m][[8, 0, 5]], rtol=1e-12,
                                                      atol=0) for m in mc.METRICS),
                             "bits_kept": host.shape_independent(host.numerics()),
                             "shape": list(r["e1"].shape), "index": r["index"].tolist(),
                             "finite": r["finite"].tolist(), "fail_time": np.isnan(r["fail_time"]).tolist()}
    else:
        mc.sweep(block=4, out=root / "one_b4", pin=pin, **common)    # 4 per device
        dist = root / "custom.toml"
        dist.write_text("""
    [plant.beta]
    law = "normal"
    mean = 1.2e9
    std = 2e8
    min = 6e8
    [plant.Ctl]
    law = "lognormal"
    mu = -26.6
    sigma = 0.3
    [plant.Bv]
    per_joint = [{ law = "scale", lo = 0.5, hi = 2.0 }, { law = "nominal" }]
    [scenario.fd_amp]
    law = "scale"
    lo = [0.5, 0.8]
    hi = [5.0, 1.2]
    common = true
    [scenario.fd_phase]
    law = "uniform"
    lo = 1.2
    hi = 1.9
    [scenario.q0]
    law = "offset"
    lo = -0.05
    hi = 0.05
    [noise]
    enabled = true
    seed = 5
    """)
        argv = ["sweep", "--controller", "C1,C3", "--n", "10", "--duration", "0.02", "--block", "4",
                "--distribution", str(dist), "--seed", "11", "--quiet"]
        info["cli_rc"] = mc.main(argv + ["--out", str(root / "cli")])
        # regenerate with the command the sweep recorded, run in its folder as it says
        import os, shlex, shutil
        info["command"] = json.loads((root / "cli" / "sweep.json").read_text())["command"]
        here = os.getcwd()
        os.chdir(root / "cli")
        try:
            argv_regen = shlex.split(info["command"].replace("NEW_DIR", str(root / "regen")))[1:]
            info["regen_rc"] = mc.main(argv_regen + ["--quiet", "--block", "2"])
        finally:
            os.chdir(here)
        # the same sweep again into a copy of its folder, without traces and plots: the
        # blocks are reused, and the traces and figures of the first run must not stay
        shutil.copytree(root / "cli", root / "rerun")
        info["rerun_rc"] = mc.main(argv + ["--no-traces", "--no-plots", "--out", str(root / "rerun")])
        # re-simulation through the sweep's engine reproduces its realizations bit for bit
        res = mc.load_sweep(root / "cli")
        r = mc.resimulate(res, "C3", [8, 2], record_every=1)
        info["resim_equal"] = all(np.array_equal(r["metrics"][m], res.metrics["C3"][m][[8, 2]])
                                  for m in mc.METRICS)
        info["resim_shape"] = list(r["e1"].shape)
        # a pinned realization re-simulated from the files is the pinned one (same engine as above)
        pinned = mc.load_sweep(root / "one_b4")
        r = mc.resimulate(pinned, "C1", [3, 7], record_every=1)
        info["resim_pinned"] = {"finite": r["finite"].tolist(), "fail_time": r["fail_time"].tolist(),
                                "stored": pinned.fail_time["C1"][[3, 7]].tolist()}
        # realization 6 of the CLI sweep, rebuilt through the Config path and run by the core
        import hydrojax as hj
        z = np.load(root / "cli" / "realizations.npz")
        cfg = hj.load_config(root / "cli" / "config.toml")
        i = 6
        plant = {k: z["param_" + k][i].tolist() for k in ("beta", "Ctl", "Bv")}
        scen = {k: z["param_" + k][i].tolist() for k in ("fd_amp", "fd_phase", "q0")}
        p = cfg.with_values({"plant": plant, "scenario": scen}).params("C3")
        key = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(5), i))[1]  # [noise] seed = 5
        r = hj.run_batch(hj.stack_params([p]), cfg.sim_config(record=False, noise=True), key[None])
        info["direct"] = hj.result_metrics(r, cfg.sim_config(record=False), 0)
    (root / f"info_{mode}.json").write_text(json.dumps(info))
''')


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("mc")
    script = root / "run.py"
    script.write_text(SCRIPT)
    procs = {}
    for mode, ndev in (("two", 2), ("one", 1)):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={ndev}",
                   JAX_PLATFORMS="cpu")
        procs[mode] = subprocess.Popen([sys.executable, str(script), str(root), mode], env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for mode, p in procs.items():
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 0, f"{mode}:\n{out[-4000:]}"
    info = {m: json.loads((root / f"info_{m}.json").read_text()) for m in procs}
    assert info["two"]["devices"] == 2 and info["one"]["devices"] == 1
    return root, info


def _npz(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _assert_same_arrays(a, b, rows=None):
    assert a.keys() == b.keys()
    for k in a:
        x, y = (a[k], b[k]) if rows is None else (a[k][rows], b[k][rows])
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), k


# The bits of a realization are independent of the batch shape where FMA contraction is off:
# an x86 host (hydrojax.host); elsewhere a sweep promises them for its own shape only.
shape_independent_host = pytest.mark.skipif(not host.fma_switchable(), reason="FMA contraction cannot be "
                                            "switched off on this CPU: bits hold for one batch shape only")


@shape_independent_host
def test_bitwise_across_block_sizes(runs):
    root, _ = runs
    _assert_same_arrays(_npz(root / "b4" / "realizations.npz"), _npz(root / "b10" / "realizations.npz"))


@shape_independent_host
def test_bitwise_across_device_counts(runs):
    root, _ = runs
    one, two = _npz(root / "one_b4" / "realizations.npz"), _npz(root / "b4" / "realizations.npz")
    _assert_same_arrays(one, two)
    # and not trivially: the realizations differ from each other
    assert np.unique(two["C1_rms_e1_late"][:, 0][np.isfinite(two["C1_rms_e1_late"][:, 0])]).size == N - 2


PROCESS_SCRIPT = textwrap.dedent(r'''
    import json, sys, warnings
    from pathlib import Path
    from hydrojax import host, montecarlo as mc
    assert mc.configure_host(devices=1)["applied"]
    import jax
    jax.config.update("jax_enable_x64", True)
    coordinator, rank, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    host.start_distributed(dict(coordinator_address=coordinator, num_processes=2, process_id=rank))
    assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1
    warnings.simplefilter("error")  # a re-simulated trace that differs from its realization warns
    pin = {3: {"beta": 1e14}, 7: {"q0": [2.6, 0.2]}}
    res = mc.sweep(controllers=("C1", "C2"), n=10, duration=0.02, block=4, out=out, pin=pin,
                   traces=True, trace_every=4, plots=False)
    print(json.dumps({"rank": jax.process_index(), "returned": res is not None}))
''')


def _two_processes(tmp_path, command):
    """Run ``command(rank, coordinator)`` as processes 0 and 1 of one jax.distributed job on
    this machine (127.0.0.1, one CPU device each); returns what each printed."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        coordinator = f"127.0.0.1:{s.getsockname()[1]}"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    logs = [tmp_path / f"log{r}.txt" for r in (0, 1)]  # files, not pipes: neither can block the other
    procs = []
    try:
        for r in (0, 1):
            with open(logs[r], "w") as log:
                procs.append(subprocess.Popen(command(r, coordinator), env=env, stdout=log, stderr=subprocess.STDOUT))
        for p, log in zip(procs, logs):
            assert p.wait(timeout=600) == 0, log.read_text()[-4000:]
    finally:
        for p in procs:
            p.kill()
    return [log.read_text() for log in logs]


# slow (~60 s): the command's two-process test below keeps the several-hosts path in CI
@pytest.mark.slow
def test_two_processes_through_jax_distributed_give_the_one_process_sweep(runs, tmp_path):
    """The several-hosts path run for real: two processes on this machine, one CPU device
    each, joined by ``jax.distributed`` (the gloo collectives) as `--coordinator` does,
    each given its own --out (on several hosts DIR need not be reachable from the others).
    Process 0 writes the realizations of the one-process sweep bit for bit, and its traces
    (re-simulated on its own device) match their realizations; process 1 returns None and
    writes nothing."""
    root, _ = runs
    script = tmp_path / "proc.py"
    script.write_text(PROCESS_SCRIPT)
    outs = [tmp_path / "p0", tmp_path / "p1"]
    logs = _two_processes(tmp_path, lambda r, coordinator: [sys.executable, str(script), coordinator, str(r),
                                                            str(outs[r])])
    # the script's own line (gloo and JAX may log around it)
    res = [json.loads([s for s in log.splitlines() if s.startswith('{"rank"')][-1]) for log in logs]
    assert res == [{"rank": 0, "returned": True}, {"rank": 1, "returned": False}]
    assert not outs[1].exists()
    _assert_same_arrays(_npz(root / "one_b4" / "realizations.npz"), _npz(outs[0] / "realizations.npz"))
    assert json.loads((outs[0] / "summary.json").read_text()) == json.loads((root / "one_b4" / "summary.json").read_text())
    manifest = json.loads((outs[0] / "blocks" / "manifest.json").read_text())
    assert manifest["block"] == 4 and len(list((outs[0] / "blocks").glob("block_*.npz"))) == 3
    tr = _npz(outs[0] / "traces.npz")
    for c in CTRL:  # worst, median and the first failure (realization 3, the absurd beta)
        assert list(tr[f"{c}_role"]) == ["worst", "median", "first_failure"] and tr[f"{c}_index"][2] == PINNED
        assert tr[f"{c}_e1"].shape[:2] == (3, 200 // 4 + 1)


def test_two_processes_of_the_sweep_command_write_the_one_process_files(runs, tmp_path):
    """`hydrojax sweep --coordinator ... --num-processes 2 --process-id I` as the README
    says (so the command's own start of jax.distributed and its broadcast of the block size
    run too), on the fixture's CLI sweep (a custom distribution, C1 and C3, traces): process
    0 writes that one-process sweep's files byte for byte, process 1 none."""
    root, _ = runs
    argv = ["sweep", "--controller", "C1,C3", "--n", "10", "--duration", "0.02", "--block", "4",
            "--distribution", str(root / "custom.toml"), "--seed", "11", "--quiet", "--devices", "1", "--no-plots"]
    outs = [tmp_path / "p0", tmp_path / "p1"]
    _two_processes(tmp_path, lambda r, coordinator: [sys.executable, "-m", "hydrojax", *argv, "--coordinator",
                                                     coordinator, "--num-processes", "2", "--process-id", str(r),
                                                     "--out", str(outs[r])])
    assert not outs[1].exists()
    for f in ("realizations.npz", "realizations.csv", "summary.json", "summary.md", "traces.npz", "config.toml",
              "distribution.toml"):
        assert (outs[0] / f).read_bytes() == (root / "cli" / f).read_bytes(), f


def test_forced_failures_are_flagged_and_excluded(runs):
    root, _ = runs
    z = _npz(root / "b4" / "realizations.npz")
    s = json.loads((root / "b4" / "summary.json").read_text())
    for c in CTRL:
        assert z["param_beta"][PINNED] == 1e14 and z["param_q0"][OVER, 0] == 2.6
        assert not z[f"{c}_finite"][[PINNED, OVER]].any() and z[f"{c}_finite"].sum() == N - 2
        assert z[f"{c}_fail_reason"][PINNED] in set(mc.fail_reasons().values()) - {"ok"}
        assert z[f"{c}_fail_reason"][OVER] == OVER_CENTRE and z[f"{c}_fail_time"][OVER] == 0.0
        assert set(z[f"{c}_fail_reason"][z[f"{c}_finite"]]) == {"ok"}
        t = z[f"{c}_fail_time"][PINNED]
        assert 0 < t <= DURATION and np.isnan(np.delete(z[f"{c}_fail_time"], [PINNED, OVER])).all()
        assert np.isnan(z[f"{c}_rms_e1_late"][[PINNED, OVER]]).all()
        assert s[c]["failure_rate"] == pytest.approx(2 / N) and s[c]["n_failed"] == 2
        assert sum(s[c]["failures"].values()) == 2 and s[c]["failures"][OVER_CENTRE] >= 1
        assert all(v is not None for v in s[c]["rms_e1_late"]["mean"])  # NaN never reaches the statistics


def test_failure_leaves_other_realizations_bitwise_untouched(runs):
    root, _ = runs
    a, b = _npz(root / "b4" / "realizations.npz"), _npz(root / "b4_nopin" / "realizations.npz")
    others = np.delete(np.arange(N), [PINNED, OVER])
    _assert_same_arrays(a, b, rows=others)
    assert a["param_beta"][PINNED] != b["param_beta"][PINNED]
    assert a["param_q0"][OVER, 0] != b["param_q0"][OVER, 0]
    assert b["C1_finite"].all()


def test_summary_statistics_equal_numpys(runs):
    root, _ = runs
    z = _npz(root / "b4" / "realizations.npz")
    s = json.loads((root / "b4" / "summary.json").read_text())
    for c in CTRL:
        ok = z[f"{c}_finite"]
        for m in mc.METRICS:
            x = z[f"{c}_{m}"][ok]
            st = s[c][m]
            ref = {"mean": np.mean(x, 0), "std": np.std(x, 0), "p5": np.percentile(x, 5, 0),
                   "p50": np.percentile(x, 50, 0), "p95": np.percentile(x, 95, 0),
                   "p99": np.percentile(x, 99, 0), "worst": np.min(x, 0) if m == "p_min" else np.max(x, 0)}
            for k, v in ref.items():
                assert np.array_equal(np.asarray(st[k], float), v), (c, m, k)
            wi = np.asarray(st["worst_index"])
            at = z[f"{c}_{m}"][wi, np.arange(wi.size)] if wi.ndim else z[f"{c}_{m}"][wi]
            assert np.array_equal(at, ref["worst"]), (c, m)


def test_controllers_are_compared_paired_on_the_realizations_both_kept_healthy(runs):
    """--controller C1,C2: C2's summary holds its comparison with C1 over the N - 2
    realizations neither failed, from the same per-realization metrics realizations.npz holds."""
    root, _ = runs
    z = _npz(root / "b4" / "realizations.npz")
    s = json.loads((root / "b4" / "summary.json").read_text())
    both = z["C1_finite"] & z["C2_finite"]
    assert "paired" not in s["C1"] and s["C2"]["paired"]["n"] == both.sum() == N - 2
    for m in mc.JOINT_METRICS:
        x1, x2 = z[f"C1_{m}"][both], z[f"C2_{m}"][both]
        r = s["C2"]["paired"][m]
        assert np.array_equal(np.asarray(r["ratio"], float), x2.mean(0) / x1.mean(0)), m
        assert np.array_equal(np.asarray(r["lower_share"], float), np.sum(x2 < x1, 0) / (N - 2)), m
    # and not trivially: the two laws' commands differ (in 20 ms of saturated start-up both
    # apply the same +-10 V, so their errors do not yet)
    assert all(abs(r - 1.0) > 1e-3 for r in s["C2"]["paired"]["max_abs_tau"]["ratio"])


def test_resume_after_interruption_gives_the_same_files(runs):
    root, info = runs
    assert info["two"]["after_interrupt"] == ["block_000000.npz", "block_000001.npz"]
    assert info["two"]["resumed_ran"] == [2]  # the finished blocks were not recomputed
    a, b = root / "b4", root / "resumed"
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert Path("blocks/block_000002.npz") in files and Path("summary.md") in files
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_a_finished_sweep_run_again_recomputes_nothing(runs):
    root, info = runs
    assert info["two"]["rerun_ran"] == []  # the last block (2 realizations of 10) is reused too


def test_a_block_size_is_rounded_up_to_whole_blocks_per_device(runs):
    root, _ = runs
    assert json.loads((root / "b3" / "blocks" / "manifest.json").read_text())["block"] == 4
    assert sorted(p.name for p in (root / "b3" / "blocks").glob("block_*")) == [f"block_00000{j}.npz" for j in range(3)]
    _assert_same_arrays(_npz(root / "b3" / "realizations.npz"), _npz(root / "b4" / "realizations.npz"))


def test_resimulating_a_pinned_realization_uses_its_pinned_values(runs):
    _, info = runs
    r = info["one"]["resim_pinned"]
    assert r["finite"] == [False, False]  # beta = 1e14 fails, q0 over centre fails at t = 0
    assert r["fail_time"] == r["stored"] and r["fail_time"][1] == 0.0


def test_resimulating_on_two_devices_pads_to_whole_blocks_per_device(runs):
    """resimulate on 2 devices of 3 realizations (padded to 4): their own metrics (bit for bit
    where the numerics keep the bits whatever the batch shape), and a record every 50 steps of
    each, in the order asked for."""
    _, info = runs
    r = dict(info["two"]["resim_two"])
    equal, bits_kept = r.pop("equal"), r.pop("bits_kept")
    assert r == {"close": True, "shape": [3, 200 // 50 + 1, 2], "index": [8, 0, 5], "finite": [True] * 3,
                 "fail_time": [True] * 3}
    assert equal or not bits_kept


def test_resume_refuses_a_different_sweep(runs, tmp_path):
    import shutil
    root, _ = runs
    shutil.copytree(root / "b4", tmp_path / "b4")
    before = sorted((tmp_path / "b4" / "blocks").iterdir())
    with pytest.raises(mc.SweepError, match="seed: stored 0, now 1"):
        mc.sweep(controllers=CTRL, n=N, duration=DURATION, block=4, seed=1, out=tmp_path / "b4",
                 pin={PINNED: {"beta": 1e14}, OVER: {"q0": [2.6, 0.2]}}, traces=False, plots=False)
    with pytest.raises(mc.SweepError, match="distribution differs"):
        mc.sweep(controllers=CTRL, n=N, duration=DURATION, block=4, out=tmp_path / "b4",
                 distribution={"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                 pin={PINNED: {"beta": 1e14}}, traces=False, plots=False)
    assert sorted((tmp_path / "b4" / "blocks").iterdir()) == before


def test_cli_outputs(runs):
    root, info = runs
    assert info["one"]["cli_rc"] == 0
    d = root / "cli"
    z = _npz(d / "realizations.npz")
    assert z["param_Bv"].shape == (N, 2) and z["param_beta"].shape == (N,)
    assert z["C1_rms_e1"].shape == (N, 2) and z["C3_p_min"].shape == (N,)
    assert (z["param_beta"] >= 6e8).all()  # the truncated normal
    assert np.array_equal(z["param_Bv"][:, 1], np.full(N, 10.0))  # per_joint: joint 2 "nominal"
    ratio = z["param_fd_amp"] / np.array([200.0, 150.0])
    u = (ratio - np.array([0.5, 0.8])) / np.array([4.5, 0.4])  # common = true: one variate for both joints
    np.testing.assert_allclose(u[:, 0], u[:, 1], rtol=1e-12)
    # link 1's disturbance up to 5x nominal, near its peak over the window (fd_phase), takes
    # some realizations beyond the actuator's force: the within-capacity statistics leave
    # out those, and only those
    r = z["capacity_ratio"]
    beyond = np.any(r > 1.0, axis=1)
    assert 0 < beyond.sum() < N
    s = json.loads((d / "summary.json").read_text())
    for c in ("C1", "C3"):
        ok = z[f"{c}_finite"] & ~beyond
        w = s[c]["within_capacity"]
        assert w["n"] == int(ok.sum()) and s[c]["beyond_capacity_rate"] == float(beyond.mean())
        np.testing.assert_array_equal(w["rms_e1_late"]["mean"], np.mean(z[f"{c}_rms_e1_late"][ok], 0))
    header = (d / "realizations.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "index" and len(header) == len(set(header))
    for col in ("C1_rms_e1_late_1", "C1_rms_e1_late_2", "C3_p_min", "C1_finite", "C1_fail_reason", "param_beta",
                "param_Bv_1", "param_Bv_2", "C3_fail_time"):
        assert col in header
    assert len((d / "realizations.csv").read_text().splitlines()) == N + 1
    s = json.loads((d / "summary.json").read_text())
    assert set(s) == {"C1", "C3"}
    for c in ("C1", "C3"):
        assert set(mc.STATS) <= set(s[c]["rms_e1_late"]) and len(s[c]["rms_e1_late"]["p95"]) == 2
        assert s[c]["failure_rate"] == 0.0
    for f in ["cdf_rms_e1_late.png", "worst_trajectory.png"] + [f"sensitivity_{m}.png" for m in mc.METRICS]:
        assert (d / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    tr = _npz(d / "traces.npz")
    assert "worst" in list(tr["C1_role"]) and tr["C1_e1"].shape[0] == tr["C1_index"].size
    # the worst trace is the realization with the largest rms_e1_late
    score = np.sqrt((z["C1_rms_e1_late"] ** 2).sum(1))
    assert tr["C1_index"][list(tr["C1_role"]).index("worst")] == np.argmax(score)


@shape_independent_host
def test_regenerated_sweep_is_bitwise_identical(runs):
    """The command sweep.json and summary.md record, run in the sweep's folder (with
    another block size), writes the same realizations, traces and figures bit for bit."""
    root, info = runs
    assert info["one"]["command"] == ("hydrojax sweep --config config.toml --distribution distribution.toml "
                                      "--controller C1,C3 --n 10 --seed 11 --trace-every 1 --out NEW_DIR")
    assert info["one"]["command"] in (root / "cli" / "summary.md").read_text()
    assert info["one"]["regen_rc"] == 0
    for f in ("realizations.npz", "traces.npz"):
        _assert_same_arrays(_npz(root / "cli" / f), _npz(root / "regen" / f))
    for f in ["realizations.csv", "summary.json", "config.toml", "distribution.toml", "cdf_rms_e1_late.png",
              "worst_trajectory.png"] + [f"sensitivity_{m}.png" for m in mc.METRICS]:
        assert (root / "cli" / f).read_bytes() == (root / "regen" / f).read_bytes(), f


def test_a_sweep_run_again_without_traces_and_plots_leaves_none_of_the_earlier_ones(runs):
    root, info = runs
    assert info["one"]["rerun_rc"] == 0
    left = sorted(p.name for p in (root / "rerun").iterdir() if p.is_file())
    assert left == ["config.toml", "distribution.toml", "realizations.csv", "realizations.npz", "summary.json",
                    "summary.md", "sweep.json"]
    for f in ("realizations.npz", "summary.json"):
        assert (root / "rerun" / f).read_bytes() == (root / "cli" / f).read_bytes()
    assert json.loads((root / "rerun" / "sweep.json").read_text())["command"].endswith("--no-traces --out NEW_DIR")
    assert mc.load_sweep(root / "rerun").traces in (None, {})


@shape_independent_host
def test_resimulate_reproduces_realizations_bitwise(runs):
    _, info = runs
    assert info["one"]["resim_equal"]
    assert info["one"]["resim_shape"] == [2, int(round(DURATION / 1e-4)) + 1, 2]


def test_sweep_realization_equals_a_direct_core_run(runs):
    """Wiring: realization 6, rebuilt from its stored values through Config, run by run_batch."""
    root, info = runs
    z = _npz(root / "cli" / "realizations.npz")
    direct = info["one"]["direct"]
    for m in mc.METRICS:
        np.testing.assert_allclose(z[f"C3_{m}"][6], direct[m], rtol=1e-12, atol=0, err_msg=m)
    assert direct["finite"]


def test_input_errors_are_raised_before_compiling(monkeypatch):
    """Every input error is raised before anything is compiled, also before the initial-state
    check, which runs the plant through JAX (27 ops compiled on first use, 2-4 s on 2 cores);
    a seed, n, block or trace_every that is not a whole number is refused, never truncated."""
    from hydrojax.config import Config

    def boom(*a, **k):
        raise AssertionError("compiled (or evaluated the initial state) before validating")

    monkeypatch.setattr(mc, "_engine", boom)
    monkeypatch.setattr(Config, "check_initial_state", boom)
    cases = [(dict(controllers="C1,C9"), "C9"), (dict(controllers="C1,,C2"), "empty name"), (dict(n=0), "--n"),
             (dict(n=2 ** 32), r"--n 4294967296: expected a whole number in \[1, 2\^32 - 1\]"),
             (dict(duration=1e308), r"\[sim\] duration = 1e\+308 s is inf steps"), (dict(block=0), "--block"),
             (dict(distribution={"plant": {"betaa": {"law": "scale", "lo": 0.5, "hi": 2}}}), "betaa"),
             (dict(pin={99: {"beta": 1.0}}), "realization 99"), (dict(pin={0: {"JL": 1.0}}), "'JL'"),
             (dict(trace_every=0), "trace_every 0"),
             (dict(distribution="no_such_distribution"), "no_such_distribution"),
             (dict(n=float("nan")), r"--n nan"), (dict(n=4.5), r"--n 4.5"), (dict(n=True), "--n True"),
             (dict(block=float("inf")), r"--block inf"), (dict(trace_every=1.5), r"trace_every 1.5"),
             (dict(seed=1.5), r"\[sim\] seed = 1.5: expected a whole number"),
             (dict(seed=True), r"\[sim\] seed = True: expected a whole number in \[0, 2\^31\)"),
             (dict(config={"gains": {"k9": 1.0}}), r"unknown key \[gains\] k9")]
    for kw, needle in cases:
        args = dict(controllers="C1", n=4, duration=0.01, distribution={"plant": {"beta": {
            "law": "scale", "lo": 0.5, "hi": 2}}}, traces=False, plots=False)
        args.update(kw)
        with pytest.raises(ConfigError, match=needle):
            mc.sweep(**args)
    with pytest.raises(AssertionError, match="initial state"):  # and it is still made
        mc.sweep(controllers="C1", n=4, duration=0.01, distribution={}, traces=False, plots=False)


def test_capacity_column_is_the_realizations_own_and_summarized(runs):
    """capacity_ratio (n, joints) is hydrojax.capacity on each realization's drawn plant
    and scenario; it ignores what capacity cannot depend on (the pinned bulk modulus
    and initial state); within_capacity equals numpy on the healthy realizations at or
    below 1 on every joint."""
    import dataclasses as dc

    import hydrojax as hj
    from hydrojax import capacity as cap
    from hydrojax.params import PlantParams, ScenarioParams
    root, _ = runs
    z, zn = _npz(root / "b4" / "realizations.npz"), _npz(root / "b4_nopin" / "realizations.npz")
    r = z["capacity_ratio"]
    assert r.shape == (N, 2) and np.all(np.isfinite(r)) and np.ptp(r[:, 0]) > 0
    np.testing.assert_array_equal(r, zn["capacity_ratio"])  # beta and q0 pinned: same capacity
    cfg = hj.default_config().with_sim(duration=DURATION)
    plant_f = {f.name for f in dc.fields(PlantParams)}
    scen_f = {f.name for f in dc.fields(ScenarioParams)}
    for i in (0, 5):
        drawn = {k[6:]: z[k][i].tolist() for k in z if k.startswith("param_")}
        p = cfg.with_values({"plant": {k: v for k, v in drawn.items() if k in plant_f},
                             "scenario": {k: v for k, v in drawn.items() if k in scen_f}}).params("C1")
        want = cap.max_capacity_ratio(p.plant, p.scenario, "two_link", 0.5 * DURATION, DURATION)
        np.testing.assert_allclose(r[i], want, rtol=1e-12)
    s = json.loads((root / "b4" / "summary.json").read_text())
    for c in CTRL:
        ok = z[f"{c}_finite"] & np.all(r <= 1.0, axis=1)
        w = s[c]["within_capacity"]
        assert w["n"] == int(ok.sum()) and s[c]["beyond_capacity_rate"] == float(np.mean(np.any(r > 1, axis=1)))
        np.testing.assert_array_equal(w["rms_e1_late"]["mean"], np.mean(z[f"{c}_rms_e1_late"][ok], 0))
        np.testing.assert_array_equal(w["rms_e1_late"]["p95"], np.percentile(z[f"{c}_rms_e1_late"][ok], 95, 0))
    assert "## Force capacity" in (root / "b4" / "summary.md").read_text()


def test_chosen_trajectories_map_back_to_realization_indices():
    score = np.array([9.0, 1.0, 2.0, 8.0, 3.0, 0.5, 4.0])
    finite = np.array([False, True, True, False, True, True, True])
    rms = np.where(finite[:, None], np.stack([score, np.zeros(7)], 1), np.nan)
    res = NS(finite={"C1": finite}, metrics={"C1": {"rms_e1_late": rms}})
    got = dict(mc._chosen(res, "C1"))
    # healthy scores: 1 (1), 2 (2), 3 (4), 0.5 (5), 4 (6): worst 6, (lower) median 2, first failure 0
    assert got == {"worst": 6, "median": 2, "first_failure": 0}
    # an even count of healthy realizations: the lower of the two middle ones (1, [2], 3, 4)
    finite[5] = False
    res.metrics["C1"]["rms_e1_late"][5] = np.nan
    assert dict(mc._chosen(res, "C1")) == {"worst": 6, "median": 2, "first_failure": 0}


def test_each_controllers_traces_are_its_own_chosen_realizations(monkeypatch):
    """_traces re-simulates, for every controller, that controller's worst/median/failure."""
    from hydrojax import closed_loop as cl
    score = {"C1": [1.0, 5.0, 2.0, 3.0], "C3": [4.0, 1.0, np.nan, 2.0]}
    finite = {"C1": np.ones(4, bool), "C3": np.array([True, True, False, True])}
    metrics = {c: {"rms_e1_late": np.stack([np.asarray(v), np.zeros(4)], 1)} for c, v in score.items()}
    res = NS(controllers=("C1", "C3"), finite=finite, metrics=metrics)
    calls = []

    def fake(res_, c, idx, every):
        calls.append((c, list(idx)))
        k = len(idx)
        out = {f: np.zeros((k, 3, 2)) for f in cl.RECORD_FIELDS}
        out["fail_time"] = np.full(k, np.nan)
        out["metrics"] = {"rms_e1_late": np.stack([metrics[c]["rms_e1_late"][i] for i in idx])}
        return out

    monkeypatch.setattr(mc, "resimulate", fake)
    with warnings.catch_warnings():  # each controller's re-simulation is checked against its own metrics
        warnings.simplefilter("error")
        tr = mc._traces(res, 5)
    assert calls == [("C1", [1, 2]), ("C3", [0, 3, 2])]
    assert list(tr["C3_index"]) == [0, 3, 2] and list(tr["C3_role"]) == ["worst", "median", "first_failure"]


def test_load_sweep_restores_the_pins_and_resimulate_refuses_indices_outside(tmp_path):
    """A sweep read back from its files knows its pinned values (so a re-simulation of a
    pinned realization is that realization), and only realizations 0..n-1 can be re-simulated
    (checked before anything is compiled)."""
    from test_sweep_summary import synthetic_result

    from hydrojax import sweep_summary as ss
    res, manifest = synthetic_result(tmp_path)
    ss.write_files(res, manifest, 4)
    back = mc.load_sweep(tmp_path)
    assert back.seed == 11 and back.n == 4 and back.controllers == ("C1", "C2")
    assert list(back.pins) == [1] and list(back.pins[1]) == ["beta"] and float(back.pins[1]["beta"]) == 1e14
    np.testing.assert_array_equal(back.metrics["C2"]["p_min"], res.metrics["C2"]["p_min"])
    np.testing.assert_array_equal(back.capacity_ratio, res.capacity_ratio)
    for c in res.controllers:  # each controller's own failures (C2 fails twice, C1 once)
        np.testing.assert_array_equal(back.fail_reason[c], res.fail_reason[c])
        np.testing.assert_array_equal(back.fail_time[c], res.fail_time[c])
        for k in ("failure_rate", "n_failed", "failures", "fail_times"):
            assert back.summary[c][k] == res.summary[c][k], (c, k)
        assert back.summary[c]["rms_e1_late"] == res.summary[c]["rms_e1_late"]
    for bad in ([4], [0, 4], [-1]):
        with pytest.raises(ValueError, match=r"indices must lie in 0\.\.3"):
            mc.resimulate(back, "C1", bad)
    for every in (0, 2.5, float("nan"), True):  # 0 had run as 1 and 2.5 as 2, silently
        with pytest.raises(ConfigError, match=rf"resimulate: record_every {every!r}: expected a whole number >= 1"):
            mc.resimulate(back, "C1", [0], record_every=every)
    # the numerics the sweep ran under come back with it; a process under others is told that a
    # re-simulation agrees to rounding only
    assert back.numerics == manifest["numerics"] == ("cpu-no-fma" if host.fma_switchable() else "cpu-fma")
    note = mc._numerics_note(dataclasses.replace(back, numerics="cpu-elsewhere"))
    assert "'cpu-elsewhere'" in note and repr(host.numerics()) in note
    assert "configure_host()" in note and "to rounding" in note
    assert mc._numerics_note(dataclasses.replace(back, numerics=host.numerics())) == ""
    assert mc._numerics_note(dataclasses.replace(back, numerics=None)) == ""
    # and resimulate says so as a UserWarning before it runs (stopped here at its first
    # look at the devices, before anything is compiled)
    import warnings

    import jax

    def stop(*a, **k):
        raise RuntimeError("stopped before compiling")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jax, "devices", stop)
        with pytest.warns(UserWarning, match=r"configure_host\(\)") as rec, \
                pytest.raises(RuntimeError, match="stopped before compiling"):
            mc.resimulate(dataclasses.replace(back, numerics="cpu-elsewhere"), "C1", [0])
        assert len(rec) == 1 and "'cpu-elsewhere'" in str(rec[0].message)
        with pytest.raises(RuntimeError, match="stopped before compiling"), warnings.catch_warnings():
            warnings.simplefilter("error")  # the same numerics: no warning
            mc.resimulate(dataclasses.replace(back, numerics=host.numerics()), "C1", [0])


def test_load_sweep_refuses_a_config_or_distribution_that_did_not_make_it(tmp_path):
    """sweep.json's manifest holds the digests of the config and the distribution: a
    config.toml written over (as write_result once did) or an edited distribution.toml is
    refused by name rather than read back as the sweep's; the untouched folder loads."""
    from test_sweep_summary import synthetic_result

    import hydrojax as hj
    from hydrojax import sweep_store
    from hydrojax import sweep_summary as ss
    res, manifest = synthetic_result(tmp_path)
    manifest = {**manifest, "hydrojax": hj.__version__, "config_sha256": sweep_store.config_digest(res.config),
                "distribution_sha256": res.distribution.digest()}
    ss.write_files(res, manifest, 4)
    assert mc.load_sweep(tmp_path).config.to_toml() == res.config.to_toml()
    good = (tmp_path / "config.toml").read_text()
    (tmp_path / "config.toml").write_text(res.config.with_sim(duration=0.03).to_toml())
    with pytest.raises(mc.SweepError, match=r"config\.toml is not the file that made this sweep"):
        mc.load_sweep(tmp_path)
    (tmp_path / "config.toml").write_text(good)
    d = (tmp_path / "distribution.toml").read_text()
    assert "hi = 1.1" in d
    (tmp_path / "distribution.toml").write_text(d.replace("hi = 1.1", "hi = 1.2"))
    with pytest.raises(mc.SweepError, match=r"distribution\.toml is not the file that made this sweep"):
        mc.load_sweep(tmp_path)
    # a sweep of another version is read as it is (its config's text holds that version)
    import json
    info = json.loads((tmp_path / "sweep.json").read_text())
    info["manifest"]["hydrojax"] = "0.0.0"
    (tmp_path / "sweep.json").write_text(json.dumps(info))
    assert mc.load_sweep(tmp_path).n == 4


def test_a_pin_at_index_n_is_outside_the_sweep(monkeypatch):
    from hydrojax import ConfigError

    monkeypatch.setattr(mc, "_engine", lambda *a, **k: (_ for _ in ()).throw(AssertionError("compiled")))
    for i in (4, -1):
        with pytest.raises(ConfigError, match=rf"pin: realization {i} is outside 0\.\.3"):
            mc.sweep(controllers="C1", n=4, duration=0.01, pin={i: {"beta": 1e9}}, traces=False, plots=False,
                     distribution={"plant": {"beta": {"law": "scale", "lo": 0.5, "hi": 2}}})


def test_sweep_command_passes_every_option_and_exits_2_on_bad_input(monkeypatch, capsys):
    """`hydrojax sweep` hands each option to montecarlo.sweep unchanged; a ConfigError or a
    SweepError is one line on stderr and exit status 2."""
    from hydrojax import ConfigError, sweep_cli
    seen = []

    def fake(**kw):
        assert callable(kw.pop("after_block"))  # the CLI's: notes the --block of the stored sweep
        seen.append(kw)
        if kw["n"] == 13:
            raise ConfigError("[plant.beta] bad")
        if kw["n"] == 14:
            raise mc.SweepError("DIR holds blocks of a different sweep")
        return None

    monkeypatch.setattr(sweep_cli, "sweep", fake)
    argv = ["sweep", "--controller", "C1,C3", "--n", "12", "--distribution", "d.toml", "--config", "c.toml",
            "--duration", "0.5", "--seed", "11", "--dtype", "float32", "--block", "6", "--out", "o",
            "--trace-every", "7", "--no-traces", "--no-plots", "--overwrite", "--quiet"]
    assert mc.main(argv) == 0
    assert seen[-1] == dict(config="c.toml", distribution="d.toml", controllers="C1,C3", n=12, seed=11, block=6,
                            out=Path("o"), duration=0.5, dtype="float32", progress=False, traces=False, trace_every=7,
                            plots=False, overwrite=True)
    assert mc.main(["sweep", "--out", "o"]) == 0
    assert seen[-1] == dict(config=None, distribution="robustness", controllers="C1", n=4096, seed=None,
                            block=mc.DEFAULT_BLOCK, out=Path("o"), duration=None, dtype=None, progress=True, traces=True,
                            trace_every=None, plots=True, overwrite=False)
    assert mc.main(["sweep", "-q", "--out", "o"]) == 0  # -q, as simulate, compare and tune take it
    assert seen[-1]["progress"] is False
    capsys.readouterr()
    for n, needle in ((13, "[plant.beta] bad"), (14, "different sweep")):
        assert mc.main(["sweep", "--n", str(n), "--out", "o", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("hydrojax sweep: error: ") and needle in err and err.count("\n") == 1


def test_sweep_command_prints_each_controllers_paired_ratio_to_the_first(monkeypatch, capsys):
    """The command's closing lines: each controller's p50, p95 and failure rate, and after
    the first its mean over the first's on common realizations, with the interval."""
    import types

    from hydrojax import sweep_cli
    st = {"rms_e1_late": {"p50": [1e-4, 2e-5], "p95": [3e-3, 4e-4]}, "failure_rate": 0.125}
    pr = {"reference": "C1", "n": 14, "rms_e1_late": {"ratio": [1.8, 2.25], "ratio_ci": {"lo": [1.5, 1.9],
                                                                                         "hi": [2.2, None]}}}
    res = types.SimpleNamespace(controllers=("C1", "C2"), summary={"C1": st, "C2": {**st, "paired": pr}})
    monkeypatch.setattr(sweep_cli, "sweep", lambda **kw: res)
    assert mc.main(["sweep", "--controller", "C1,C2", "--n", "16", "--out", "o"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["C1: rms_e1_late p50 0.0001, 2e-05 p95 0.003, 0.0004 rad, failure rate 0.125",
                   "C2: rms_e1_late p50 0.0001, 2e-05 p95 0.003, 0.0004 rad, failure rate 0.125; mean / C1's "
                   "1.8, 2.25 (95 % [1.5, 2.2]; [1.9, ..]) on the 14 realizations all kept healthy",
                   "wrote o/summary.md"]


@pytest.mark.parametrize("extra, needle", [
    (["--trace-every", "0"], "--trace-every 0: expected a whole number >= 1"),
    (["--coordinator", "localhost:18476"], "--coordinator needs --num-processes P and --process-id I"),
    (["--coordinator", "localhost:18476", "--num-processes", "1", "--process-id", "5"],
     "--process-id 5: expected 0 <= I < 1"),
    (["--num-processes", "2"], "--num-processes needs --coordinator HOST:PORT"),
    (["--distributed", "--num-processes", "0"], "--num-processes 0: expected a whole number >= 1"),
])
def test_sweep_command_refuses_bad_options_before_starting_anything(monkeypatch, capsys, tmp_path, extra, needle):
    """--trace-every and the several-hosts options: one line naming the flag, exit status 2, before
    the host is set up, jax.distributed is started or anything compiles."""
    import jax
    from hydrojax import sweep_cli

    def boom(*a, **kw):
        raise AssertionError("started")

    monkeypatch.chdir(tmp_path)
    for obj, name in ((sweep_cli, "sweep"), (sweep_cli, "configure_host"), (jax.distributed, "initialize")):
        monkeypatch.setattr(obj, name, boom)
    assert mc.main(["sweep", "--n", "2", "--out", "o"] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("hydrojax sweep: error: ") and needle in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_sweep_command_turns_a_failed_distributed_start_into_one_error_line(monkeypatch, capsys, tmp_path):
    import jax
    from hydrojax import sweep_cli

    def fail(**kw):
        raise ValueError("coordinator_address should be defined.")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sweep_cli, "sweep", lambda **kw: (_ for _ in ()).throw(AssertionError("ran")))
    monkeypatch.setattr(jax.distributed, "initialize", fail)
    monkeypatch.setattr(jax.config, "update", lambda name, value: None)  # (x64, gloo: left as they are)
    assert mc.main(["sweep", "--n", "2", "--out", "o", "--distributed"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hydrojax sweep: error: jax.distributed.initialize(auto-detected settings) failed: "
                          "coordinator_address should be defined") and err.count("\n") == 1


def test_plots_of_a_sweep_where_every_realization_failed_warn_nothing():
    """No healthy realization: nothing to draw in the CDF, and no legend without labels (matplotlib
    warns "No artists with labels found to put in legend")."""
    import warnings

    from hydrojax import sweep_plots, sweep_summary

    class _Dist:
        name = "allfail"

    n = 4
    params = {"beta": np.linspace(3e11, 4e11, n)}
    metrics = {k: np.full((n, 2) if k in sweep_summary.JOINT_METRICS else (n,), np.nan) for k in mc.METRICS}
    finite = np.zeros(n, bool)
    summary = sweep_summary.summarize(metrics, finite)
    summary["sensitivity"] = sweep_summary.sensitivity(params, metrics, finite)
    res = sweep_summary.SweepResult(controllers=("C1",), n=n, seed=0, params=params, metrics={"C1": metrics},
                                    finite={"C1": finite}, fail_reason={}, fail_time={}, summary={"C1": summary},
                                    traces=None, config=None, distribution=_Dist(), out=None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = sweep_plots.plot_cdf(res)
        for ax in fig.get_axes():
            assert ax.get_legend() is None and not ax.get_lines()
            assert any("no healthy realization" in t.get_text() for t in ax.texts)
        for m in mc.METRICS:
            sweep_plots.plot_sensitivity(res, m)


@pytest.mark.slow  # ~40 s, two subprocesses; resume_block / effective_block are tested in test_sweep_store
def test_cli_resume_on_another_device_count_gives_the_files_of_an_uninterrupted_run(tmp_path):
    """--block 5 on 2 host devices runs blocks of 6; the same command on 1 device (--devices 1) resumes
    them with blocks of 6 (results do not depend on it), ending with the files of the uninterrupted
    run; another --block is refused naming what resumes the stored blocks."""
    import shutil

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # --devices decides
    env["JAX_PLATFORMS"] = "cpu"
    common = ["sweep", "--n", "10", "--duration", "0.01", "--no-plots", "--no-traces"]
    ref, res = tmp_path / "ref", tmp_path / "res"
    p = subprocess.run([sys.executable, "-m", "hydrojax", *common, "--quiet", "--block", "5", "--devices", "2",
                        "--out", str(ref)], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    assert json.loads((ref / "blocks" / "manifest.json").read_text())["block"] == 6
    # interrupted after block 0: block 1 and the final files missing (blocks are written atomically)
    shutil.copytree(ref, res)
    for f in ("blocks/block_000001.npz", "realizations.npz", "realizations.csv", "summary.json", "summary.md"):
        (res / f).unlink()
    script = textwrap.dedent(f"""
        import json, sys
        from hydrojax import montecarlo as mc
        common, out = {common!r}, {str(res)!r}
        rcs = [mc.main(common + ["--quiet", "--block", "4", "--devices", "1", "--out", out]),
               mc.main(common + ["--block", "5", "--devices", "1", "--out", out])]
        print(json.dumps(rcs))
    """)
    p = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    assert json.loads(p.stdout.splitlines()[-1]) == [2, 0], p.stderr[-4000:]
    err = p.stderr
    assert ("hydrojax sweep: error: " in err and "blocks of this sweep of 6 realizations each, but this run asks for "
            "blocks of 4" in err and "--block 6 on 1, 2, 3 or 6 devices" in err), err[-4000:]
    assert "resuming the stored blocks of 6 realizations" in err and "block 6 over 1 device(s)" in err
    assert "resuming 1 of 2 blocks" in err  # block 0 was kept, not recomputed
    files = sorted(q.relative_to(ref) for q in ref.rglob("*") if q.is_file())
    assert files == sorted(q.relative_to(res) for q in res.rglob("*") if q.is_file())
    assert Path("blocks/block_000001.npz") in files and Path("blocks/requested.json") in files
    for f in files:
        assert (ref / f).read_bytes() == (res / f).read_bytes(), f


def test_the_written_config_states_the_noise_the_distribution_decided(tmp_path):
    """The distribution's [noise] enabled decides whether a sweep draws sensor noise; the
    DIR/config.toml it writes (what regenerates the sweep) says what ran, not what the
    --config said, and its metrics are those of that setting."""
    import hydrojax as hj
    from hydrojax import distributions as dd

    beta = {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}
    cfg = hj.default_config().with_sim(noise=True)
    res = mc.sweep(config=cfg, distribution={"noise": {"enabled": False}, "plant": beta}, controllers="C1", n=2,
                   duration=0.002, out=tmp_path / "off", traces=False, plots=False, progress=False)
    assert res.config.sim["noise"] is False
    back = hj.load_config(tmp_path / "off" / "config.toml")
    assert back.sim["noise"] is False
    dist = dd.load_distribution(tmp_path / "off" / "distribution.toml", back)
    assert dist.noise_enabled(back) is False
    # the same realizations with the noise on differ: the setting is not a label only
    on = mc.sweep(config=cfg, distribution={"noise": {"enabled": True}, "plant": beta}, controllers="C1", n=2,
                  duration=0.002, out=tmp_path / "on", traces=False, plots=False, progress=False)
    assert hj.load_config(tmp_path / "on" / "config.toml").sim["noise"] is True
    # (the valve saturates at the start, so only the command sees it in 20 steps)
    assert not np.array_equal(on.metrics["C1"]["max_abs_tau"], res.metrics["C1"]["max_abs_tau"])


def test_a_sweep_stopped_while_writing_over_another_leaves_no_mixture_and_no_finished_mark(tmp_path, monkeypatch):
    """--overwrite of a finished sweep, stopped while its plots are drawn: the earlier sweep's
    plots and numbers are gone before the new numbers are written (they stood beside them,
    unmarked), sweep.json (written last) is absent, so load_sweep refuses the folder saying
    how to finish it, and the same command finishes it from its blocks."""
    from hydrojax import sweep_plots

    common = dict(distribution={"noise": {"enabled": False}, "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                  controllers="C1", n=2, duration=0.002, traces=False, progress=False)
    out = tmp_path / "s"
    mc.sweep(out=out, seed=0, plots=False, **common)
    (out / "cdf_rms_e1_late.png").write_bytes(b"the seed-0 sweep's plot")
    first = (out / "realizations.npz").read_bytes()

    def stop(res, out_dir):
        assert not (out_dir / "sweep.json").exists() and not (out_dir / "cdf_rms_e1_late.png").exists()
        raise _Stop

    monkeypatch.setattr(sweep_plots, "write_plots", stop)
    with pytest.raises(_Stop):
        mc.sweep(out=out, seed=1, plots=True, overwrite=True, **common)
    assert not (out / "sweep.json").exists() and not (out / "cdf_rms_e1_late.png").exists()
    assert (out / "realizations.npz").read_bytes() != first  # the seed-1 sweep's, alone
    with pytest.raises(mc.SweepError, match=r"holds no finished sweep \(its sweep\.json, written last, is missing\): "
                                            r"a sweep stopped .* the same command again finishes it from its blocks"):
        mc.load_sweep(out)
    ran = []
    mc.sweep(out=out, seed=1, plots=False, after_block=ran.append, **common)
    assert ran == [] and mc.load_sweep(out).seed == 1
    with pytest.raises(mc.SweepError, match=r"holds no finished sweep .*: no sweep"):
        mc.load_sweep(tmp_path)


def test_the_largest_realization_count_is_accepted():
    """--n's bound 2^32 - 1 is inclusive: n = 2^32 - 1 passes the count check (the pin check
    after it then names the first realization past the end), before anything is drawn."""
    from hydrojax import ConfigError
    with pytest.raises(ConfigError, match=r"pin: realization 4294967295 is outside 0\.\.4294967294"):
        mc.sweep(controllers="C1", n=mc.MAX_REALIZATIONS, duration=0.01,
                 distribution={"plant": {"beta": {"law": "scale", "lo": 0.5, "hi": 2}}},
                 pin={mc.MAX_REALIZATIONS: {"beta": 1.0}}, traces=False, plots=False)


def test_capacity_ratios_of_a_loaded_sweep_use_its_pinned_values():
    """Files without a capacity_ratio column (the sweep's own blocks store none) are given
    the capacity of each realization as it ran: with its pinned values."""
    import hydrojax as hj
    from hydrojax import distributions as dd
    cfg = hj.default_config().with_sim(duration=0.02)
    dist = dd.load_distribution({"scenario": {"fd_amp": {"law": "scale", "lo": 0.5, "hi": 1.5}}}, cfg)
    n, pins = 3, {1: {"fd_amp": np.array([3000.0, 3000.0])}}
    rec = {"param_fd_amp": dd.draw(dist, cfg, 0, np.arange(n))["fd_amp"]}
    rec["param_fd_amp"][1] = pins[1]["fd_amp"]
    rec.update({f"C1_{m}": np.ones((n, 2) if m in mc.JOINT_METRICS else n) for m in mc.METRICS})
    rec.update(C1_finite=np.ones(n, bool), C1_fail_reason=np.array(["ok"] * n), C1_fail_time=np.full(n, np.nan))
    res = mc._assemble(cfg, dist, 0, ("C1",), n, rec, None, pins)
    free = mc.capacity_ratios(cfg, dist, 0, n)
    np.testing.assert_array_equal(res.capacity_ratio, mc.capacity_ratios(cfg, dist, 0, n, pins))
    np.testing.assert_array_equal(res.capacity_ratio[[0, 2]], free[[0, 2]])
    assert not np.array_equal(res.capacity_ratio[1], free[1])


def test_progress_bar_counts_the_realizations_and_traces_of_healthy_runs_have_no_fail_time(fake_bars):
    """An in-process sweep with a padded last block (3 realizations in blocks of 2): the bar's
    total and final count are n (never the padding), realization_steps counts n runs, and the
    re-simulated traces of healthy realizations carry fail_time NaN."""
    import warnings

    import jax

    import hydrojax as hj
    bars = fake_bars
    cfg = hj.default_config().with_sim(duration=0.002)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = mc.sweep(config=cfg, distribution={"noise": {"enabled": False},
                                                 "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                       controllers="C1", n=3, block=2, progress=True, traces=True, trace_every=5, plots=False,
                       devices=jax.devices()[:1])
    # the traces, re-simulated in one call of the whole run, have the sweep's metrics (in this process)
    assert not [w for w in caught if "re-simulated trajectories differ" in str(w.message)]
    assert len(bars) == 1 and bars[0].total == 3 and bars[0].n == pytest.approx(3)
    assert res.timing["realization_steps"] == 3 * res.config.n_steps and res.timing["block"] == 2
    assert res.finite["C1"].all() and res.traces["C1_index"].size == 2
    assert np.isnan(res.traces["C1_fail_time"]).all()
    assert res.traces["C1_e1"].shape[:2] == (2, 20 // 5 + 1)  # a record every trace_every steps, and the last


def _stored_sweep_of_blocks_of_6(out, requested):
    """DIR/blocks of a 10-realization sweep stored in blocks of 6, asked for as --block ``requested``."""
    from hydrojax import io
    from hydrojax import sweep_store as st
    cfg = hj.default_config()
    m = st.manifest(cfg, dd.load_distribution("robustness", cfg), 1, ["C1"], 10, 6, "cpu-no-fma", {})
    bdir = out / "blocks"
    st.prepare_blocks_dir(bdir, m, overwrite=False, is_main=True)
    io.save_json(bdir / st.REQUEST, {"manifest_sha256": st.digest(m), "requested_blocks": [requested]})
    return bdir


def test_sweep_command_hands_devices_and_fma_to_the_host_setup_and_records_the_asked_block(monkeypatch, tmp_path):
    """--devices and --allow-fma reach configure_host; on a resume that adopts the stored block
    size (the same --block on another device count), requested.json keeps the --block asked for."""
    import jax

    from hydrojax import sweep_cli
    from hydrojax import sweep_store as st
    hosts, seen = [], []
    monkeypatch.setattr(sweep_cli, "configure_host", lambda **kw: hosts.append(kw) or {})

    def fake(**kw):
        seen.append(kw["block"])
        kw["after_block"](0)

    monkeypatch.setattr(sweep_cli, "sweep", fake)
    monkeypatch.chdir(tmp_path)
    assert mc.main(["sweep", "--out", "a", "--quiet", "--devices", "3", "--allow-fma"]) == 0
    assert mc.main(["sweep", "--out", "a", "--quiet"]) == 0
    assert hosts == [dict(devices=3, allow_fma=True), dict(devices=None, allow_fma=False)]
    bdir = _stored_sweep_of_blocks_of_6(tmp_path / "o", requested=5)
    monkeypatch.setattr(jax, "devices", lambda *a: [object()])  # one device: --block 5 stays 5, the stored is 6
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--quiet"]) == 0
    assert seen[-1] == 6
    assert json.loads((bdir / st.REQUEST).read_text())["requested_blocks"] == [5]


def test_a_sweep_whose_numerics_depend_on_the_batch_shape_records_its_device_count(monkeypatch, tmp_path):
    """On a GPU (numerics "gpu": no XLA switch keeps the bits off the batch shape) the resume
    digest holds the device count and the regenerate command the block size."""
    import jax

    import hydrojax as hj
    monkeypatch.setattr(mc, "_numerics", lambda: "gpu")
    cfg = hj.default_config().with_sim(duration=0.002)
    mc.sweep(config=cfg, distribution={"noise": {"enabled": False},
                                       "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
             controllers="C1", n=3, block=2, out=tmp_path, traces=False, plots=False, devices=jax.devices()[:1])
    info = json.loads((tmp_path / "sweep.json").read_text())
    assert info["manifest"]["numerics"] == "gpu" and info["manifest"]["devices"] == 1
    assert json.loads((tmp_path / "blocks" / "manifest.json").read_text())["devices"] == 1
    text = (tmp_path / "summary.md").read_text()
    assert "Regenerate (bitwise, on 1 gpu device(s)):" in text and " --block 2 " in text


@pytest.mark.parametrize("rank", [0, 1])
def test_with_several_processes_a_folder_process_0_refuses_stops_them_all(monkeypatch, tmp_path, rank):
    """Process 0 alone checks DIR: where it refuses it (here another command's results), it
    says so in the broadcast of the blocks to skip, and every process raises before compiling
    (none is left waiting in a collective for a process that has ended); the other processes
    never look at DIR (their host need not reach it)."""
    import jax
    from jax.experimental import multihost_utils

    from hydrojax import ConfigError, io
    from hydrojax.sweep_store import SweepError
    (tmp_path / "trajectory.npz").write_bytes(b"")  # a `simulate` folder
    assert io.out_dir_owner(tmp_path) not in (None, "sweep")
    sent = []

    def broadcast(x):
        sent.append(np.asarray(x).copy())
        return np.concatenate([[1], np.asarray(x)[1:]])  # process 0 refused DIR

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(jax, "process_index", lambda: rank)
    monkeypatch.setattr(multihost_utils, "broadcast_one_to_all", broadcast)
    monkeypatch.setattr(mc, "_engine", lambda *a: (_ for _ in ()).throw(AssertionError("compiled")))
    if rank == 1:
        monkeypatch.setattr(io, "check_out_dir", lambda *a, **k: (_ for _ in ()).throw(AssertionError("looked")))
    with pytest.raises(ConfigError if rank == 0 else SweepError, match="holds the results" if rank == 0 else
                       "process 0 refused --out"):
        mc.sweep(controllers="C1", n=3, block=2, duration=0.002, out=tmp_path, traces=False, plots=False)
    assert len(sent) == 1 and sent[0][0] == (1 if rank == 0 else 0)


def test_sweep_command_with_overwrite_runs_the_block_asked_for_and_quiet_prints_nothing(monkeypatch, tmp_path, capsys):
    """--overwrite discards the stored sweep, so its block size is not adopted (the --block
    given runs); -q prints neither the adoption note nor the closing statistics."""
    import types

    import jax

    from hydrojax import sweep_cli
    seen = []
    stats = {"rms_e1_late": {"p50": [1e-4, 2e-5], "p95": [3e-3, 4e-4]}, "failure_rate": 0.0}
    res = types.SimpleNamespace(controllers=("C1",), summary={"C1": stats})
    monkeypatch.setattr(sweep_cli, "configure_host", lambda **kw: {})
    monkeypatch.setattr(sweep_cli, "sweep", lambda **kw: seen.append(kw["block"]) or res)
    monkeypatch.chdir(tmp_path)
    _stored_sweep_of_blocks_of_6(tmp_path / "o", requested=5)
    monkeypatch.setattr(jax, "devices", lambda *a: [object()])  # one device: the stored 6 would be adopted
    capsys.readouterr()
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--overwrite", "--quiet"]) == 0
    assert seen[-1] == 5
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--quiet"]) == 0
    assert seen[-1] == 6  # without --overwrite the stored sweep resumes with its own blocks
    assert capsys.readouterr() == ("", "")
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o"]) == 0
    out, err = capsys.readouterr()
    assert "resuming the stored blocks of 6" in err and out.startswith("C1: rms_e1_late p50")


# --- chunking, block inputs, progress on resume, records and traces (pinned by a mutation audit)
def test_chunks_and_trace_intervals_depend_on_the_step_count_alone():
    """_chunking: a divisor of n_steps in [1000, 2000] where there is one (nothing left for
    finish), else ceil(n / 2000) equal calls and a remainder under one call; a run under 1000
    steps is one call of all its steps. _auto_every: 100 steps per record, n_steps // 200 (at
    least 1) for short runs."""
    assert [mc._chunking(n) for n in (1, 20, 999, 1000, 1999, 2000, 3000, 50000)] == [
        (1, 1), (20, 1), (999, 1), (1000, 1), (1999, 1), (2000, 1), (1500, 2), (2000, 25)]
    assert mc._chunking(2003) == (1001, 2) and mc._chunking(12345) == (1763, 7)  # no divisor in [1000, 2000]
    assert mc._chunking(2_003_000) == (1000, 2003)  # 1000 itself is the only divisor in [1000, 2000]
    for n in (1, 7, 999, 1000, 1999, 2003, 4001, 12345, 250000):
        c, calls = mc._chunking(n)
        assert 1 <= c <= mc.CHUNK_STEPS and calls == max(1, -(-n // mc.CHUNK_STEPS)) and 0 <= n - c * calls < calls
    assert [mc._auto_every(n) for n in (1, 20, 399, 400, 1000, 20000, 20001, 10 ** 6)] == [1, 1, 1, 2, 5, 100, 100, 100]


def test_the_worst_trajectory_is_the_largest_error_over_both_joints():
    """The worst realization is the one of largest norm of rms_e1_late over the joints, not of
    joint 1 alone (realization 1: 3 on joint 1 but 4 on joint 2, norm 5 > 4.1)."""
    rms = np.array([[4.1, 0.0], [3.0, 4.0], [1.0, 1.0], [2.0, 0.0], [0.5, 0.5]])
    res = NS(finite={"C1": np.ones(5, bool)}, metrics={"C1": {"rms_e1_late": rms}})
    # norms 4.1, 5, 1.41, 2, 0.71: worst 1, median 3 (the third of five)
    assert dict(mc._chosen(res, "C1")) == {"worst": 1, "median": 3}
    # by the norm, not the sum: (5, 0) has norm 5 > 4.24 of (3, 3), though its sum 5 is below 6
    res = NS(finite={"C1": np.ones(3, bool)}, metrics={"C1": {"rms_e1_late": np.array([[5.0, 0.0], [3.0, 3.0],
                                                                                        [1.0, 1.0]])}})
    assert dict(mc._chosen(res, "C1")) == {"worst": 0, "median": 1}


def test_block_inputs_apply_the_pins_and_the_run_dtype_to_drawn_and_fixed_fields():
    """The batched plant and scenario of realizations idx: drawn fields per realization (the pinned
    ones replaced where the pinned index occurs), fixed fields broadcast from the config, every
    field in the run's dtype, and the noise keys of (seed, i)."""
    import hydrojax as hj
    from hydrojax import distributions as dd
    cfg = hj.default_config().with_sim(duration=0.02)
    dist = dd.load_distribution({"plant": {"Bv": {"law": "scale", "lo": 0.5, "hi": 2.0}},
                                 "scenario": {"fd_amp": {"law": "scale", "lo": 0.5, "hi": 1.5}}}, cfg)
    idx = np.array([4, 7, 2])
    pins = mc._check_pins({7: {"fd_amp": 3000.0, "Bv": [1.0, 2.0]}}, dist, 10)
    np.testing.assert_array_equal(pins[7]["fd_amp"], [3000.0, 3000.0])  # a scalar: every joint
    free = dd.draw(dist, cfg, 5, idx)
    for dtype, npdt in (("float64", np.float64), ("float32", np.float32)):
        draws, pl, sc, keys = mc._block_inputs(cfg, dist, 5, idx, dtype, pins)
        assert all(v.dtype == npdt and v.shape[0] == 3 for v in (*pl.values(), *sc.values()))
        np.testing.assert_array_equal(pl["Bv"], np.array([free["Bv"][0], [1.0, 2.0], free["Bv"][2]], npdt))
        np.testing.assert_array_equal(sc["fd_amp"], np.array([free["fd_amp"][0], [3000.0] * 2, free["fd_amp"][2]],
                                                             npdt))
        np.testing.assert_array_equal(draws["fd_amp"][1], [3000.0, 3000.0])
        np.testing.assert_array_equal(pl["beta"], np.full(3, cfg.plant["beta"], npdt))  # not drawn: the config's
        np.testing.assert_array_equal(sc["q0"], np.broadcast_to(np.asarray(cfg.scenario["q0"], npdt), (3, 2)))
        np.testing.assert_array_equal(keys, dd.noise_keys(dist, 5, idx))
    with pytest.raises(ConfigError, match=r"pin: Bv of realization 7 has shape \(3,\); expected \(2,\)"):
        mc._check_pins({7: {"Bv": [1.0, 2.0, 3.0]}}, dist, 10)
    with pytest.raises(ConfigError, match=r"pin: 'beta' is not drawn by the distribution \(drawn: Bv, fd_amp\)"):
        mc._check_pins({7: {"beta": 1.0}}, dist, 10)


def test_a_resumed_sweeps_bar_starts_at_its_stored_realizations_and_every_step_is_counted(fake_bars, tmp_path,
                                                                                             monkeypatch):
    """Two controllers, 2003 steps (a prime: two calls of 1001 steps, 1 left to finish), 3
    realizations in blocks of 2, stopped after block 0 and resumed: the bar of each run moves by
    a block's realizations per block (its controllers' shares together), the resumed bar starts
    at the 2 stored realizations and ends at n, and realization_steps counts every step of the
    realizations run (the remainder too) for every controller; the capacity column is that of
    the pinned realization as it ran. Run again with block 0 lost, the bar starts at the 1
    realization of the short last block, not at a whole block."""
    import jax

    import hydrojax as hj
    from hydrojax import progress
    bars, initials, made = fake_bars, [], progress.progress_bar
    monkeypatch.setattr(progress, "progress_bar", lambda *a, **kw: initials.append(kw["initial"]) or made(*a, **kw))
    cfg = hj.default_config().with_sim(duration=0.2003)
    assert cfg.n_steps == 2003 and mc._chunking(2003) == (1001, 2)
    pin = {2: {"fd_amp": [3000.0, 3000.0]}}
    common = dict(config=cfg, distribution={"noise": {"enabled": False},
                                            "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}},
                                            "scenario": {"fd_amp": {"law": "scale", "lo": 0.5, "hi": 1.5}}},
                  controllers="C1,C2", n=3, block=2, progress=True, traces=False, plots=False,
                  devices=jax.devices()[:1], out=tmp_path, pin=pin)

    seen = []

    def stop(j):
        seen.append(bars[-1].n)
        raise _Stop

    with pytest.raises(_Stop):
        mc.sweep(after_block=stop, **common)
    assert seen == [pytest.approx(2)] and bars[0].total == 3  # not 3: C2's half of block 0 is not C1's
    res = mc.sweep(after_block=lambda j: seen.append((j, bars[-1].n)), **common)
    assert len(bars) == 2 and bars[1].total == 3 and seen[1] == (1, pytest.approx(3))
    assert bars[1].n == pytest.approx(3) and bars[1].closed
    assert res.timing["realization_steps"] == 1 * 2 * 2003  # block 1 alone: 1 realization x 2 controllers
    # the capacity column is that of the realizations as they ran: realization 2 with its pinned fd_amp
    pins = {2: {"fd_amp": np.array([3000.0, 3000.0])}}
    np.testing.assert_array_equal(res.params["fd_amp"][2], [3000.0, 3000.0])
    want = mc.capacity_ratios(res.config, res.distribution, res.seed, 3, pins)
    np.testing.assert_array_equal(res.capacity_ratio, want)
    assert not np.array_equal(want[2], mc.capacity_ratios(res.config, res.distribution, res.seed, 3)[2])
    np.testing.assert_array_equal(mc.load_sweep(tmp_path).capacity_ratio, want)
    # block 0 lost (the short last block kept): its 2 realizations are run again, the bar starting at 1
    (tmp_path / "blocks" / "block_000000.npz").unlink()
    ran = []
    again = mc.sweep(after_block=ran.append, **common)
    assert ran == [0] and len(bars) == 3 and bars[2].total == 3 and bars[2].n == pytest.approx(3)
    assert initials == [0, 2, 1]
    assert again.timing["realization_steps"] == 2 * 2 * 2003
    for c in ("C1", "C2"):
        for m in mc.METRICS:
            np.testing.assert_array_equal(again.metrics[c][m], res.metrics[c][m])


def test_load_sweep_reads_the_traces_back(tmp_path):
    """A sweep's traces.npz comes back as its traces (the re-simulated trajectories plot_worst
    draws), array for array."""
    from test_sweep_summary import synthetic_result

    from hydrojax import sweep_summary as ss
    res, manifest = synthetic_result(tmp_path)
    tr = {"C1_index": np.array([2, 0, 1]), "C1_role": np.array(["worst", "median", "first_failure"]),
          "C1_e1": np.arange(18.0).reshape(3, 3, 2), "C1_fail_time": np.array([np.nan, np.nan, 0.004])}
    ss.write_files(dataclasses.replace(res, traces=tr), manifest, 4, 5)
    back = mc.load_sweep(tmp_path)
    assert set(back.traces) == set(tr)
    for k, v in tr.items():
        assert back.traces[k].dtype == v.dtype and np.array_equal(back.traces[k], v, equal_nan=v.dtype.kind == "f"), k
    assert json.loads((tmp_path / "sweep.json").read_text())["trace_every"] == 5


def test_a_block_larger_than_the_sweep_is_the_sweep_and_so_recorded(tmp_path, monkeypatch):
    """--block 5 for 2 realizations runs (and records) one block of 2: the regenerate command
    (which names the block where the numerics depend on the batch shape, as in a plain
    process), the manifest and the timing all say 2, not the 5 asked for."""
    import jax

    import hydrojax as hj
    cfg = hj.default_config().with_sim(duration=0.002)
    one = jax.devices()[:1]
    monkeypatch.setattr(jax, "devices", lambda *a, **k: one * 2)  # the timing counts the devices it ran on
    res = mc.sweep(config=cfg, distribution={"noise": {"enabled": False},
                                             "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                   controllers="C1", n=2, block=5, out=tmp_path, traces=False, plots=False, devices=one)
    assert res.timing["block"] == 2 and res.timing["devices"] == 1
    info = json.loads((tmp_path / "sweep.json").read_text())
    assert info["manifest"]["block"] == 2
    depends = not host.shape_independent(res.numerics)  # as in a plain process (FMA allowed) or on a GPU
    assert (" --block 2 " in info["command"]) == depends == (" --block 2 " in (tmp_path / "summary.md").read_text())


def test_a_sweeps_trace_every_reaches_its_traces(monkeypatch):
    """trace_every as given (3), else the automatic interval (1 for this 20-step run), is the
    record interval the traces are re-simulated with."""
    import hydrojax as hj
    seen = []
    monkeypatch.setattr(mc, "_traces", lambda res, every: seen.append(every) or {})
    cfg = hj.default_config().with_sim(duration=0.002)
    for every in (3, None):
        mc.sweep(config=cfg, distribution={"noise": {"enabled": False},
                                           "plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}},
                 controllers="C1", n=2, block=2, traces=True, trace_every=every, plots=False,
                 devices=jax.devices()[:1])
    assert cfg.n_steps == 20 and seen == [3, 1]


def test_the_call_overrides_the_configs_duration_dtype_and_seed():
    base = hj.default_config()
    cfg = mc._resolve_config(base, 0.5, "float32", 3)
    assert (cfg.sim["duration"], cfg.sim["dtype"], cfg.sim["seed"]) == (0.5, "float32", 3)
    assert mc._resolve_config(base, None, None, None).sim == base.sim
    # 0 is a value, not "not given": seed 0 is taken, duration 0 refused
    assert mc._resolve_config(base.with_sim(seed=3), None, None, 0).sim["seed"] == 0
    with pytest.raises(ConfigError, match=r"\[sim\] duration = 0\.0: must be a finite number > 0"):
        mc._resolve_config(base, 0.0, None, None)


# --- float32 and several controllers, pins, the capacity chunks, the traces' check and choice


def test_capacity_ratios_are_host_float64_whatever_the_run_dtype_and_chunk():
    """capacity_ratios is computed in float64 for a float32 sweep too (the same column as the
    float64 sweep of the same realizations), and in chunks that end at n."""
    cfg = hj.default_config().with_sim(duration=0.02)
    dist = dd.load_distribution({"scenario": {"fd_amp": {"law": "scale", "lo": 0.5, "hi": 1.5},
                                              "fd_phase": {"law": "uniform", "lo": 0.0, "hi": 6.0}}}, cfg)
    ref = mc.capacity_ratios(cfg, dist, 0, 3, chunk=2)  # chunks of 2 and 1
    assert ref.shape == (3, 2) and ref.dtype == np.float64 and np.ptp(ref[:, 0]) > 0
    np.testing.assert_array_equal(mc.capacity_ratios(cfg.with_sim(dtype="float32"), dist, 0, 3, chunk=2), ref)
    # over the late window [T/2, T] of each realization's own plant and scenario
    from hydrojax import capacity
    from hydrojax.params import PlantParams, ScenarioParams
    _, pl, sc, _ = mc._block_inputs(cfg, dist, 0, np.arange(3), "float64", {})
    own = capacity.window_ratios(PlantParams(**pl), ScenarioParams(**sc), cfg.sim["arm"], 0.01, 0.02)
    np.testing.assert_array_equal(ref, np.asarray(own))


def test_traces_that_differ_from_their_realizations_in_the_last_bit_are_warned_of(monkeypatch):
    """_traces compares the re-simulated rms_e1_late with the sweep's bit for bit (a failed
    realization's NaN excepted): one ulp off is warned of."""
    finite = {"C1": np.array([True, False, True])}
    metrics = {"C1": {"rms_e1_late": np.array([[1.0, 0.5], [np.nan, np.nan], [2.0, 0.1]])}}
    res = NS(controllers=("C1",), finite=finite, metrics=metrics)

    def fake(off):
        def resim(res_, c, idx, every):
            out = {f: np.zeros((len(idx), 3, 2)) for f in cl.RECORD_FIELDS}
            out["fail_time"] = np.full(len(idx), np.nan)
            ref = np.stack([metrics[c]["rms_e1_late"][i] for i in idx])
            out["metrics"] = {"rms_e1_late": np.nextafter(ref, np.inf) if off else ref.copy()}
            return out
        return resim

    monkeypatch.setattr(mc, "resimulate", fake(False))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mc._traces(res, 5)  # the failure's NaN is no difference
    monkeypatch.setattr(mc, "resimulate", fake(True))
    with pytest.warns(RuntimeWarning, match=r"C1: the re-simulated trajectories differ .* \(max rel 2\.22e-16"):
        mc._traces(res, 5)


def test_a_float32_sweep_of_two_controllers_runs_and_is_retraced_in_float32():
    """dtype float32, C1 and C3, noise from the distribution's own seed, a record interval past the
    run's end: the blocks run float32 arithmetic with each controller's own gains (their torques
    differ), the traces re-simulate each controller's own realizations in float32 (no warning
    that they differ from the sweep's, in this process), and a record interval beyond the run
    keeps the initial and the final record."""
    cfg = hj.default_config().with_sim(duration=0.002, dtype="float32")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = mc.sweep(config=cfg, distribution={"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}},
                                                 "noise": {"seed": 4}},
                       controllers="C1,C3", n=3, block=2, traces=True, trace_every=1000, plots=False,
                       devices=jax.devices()[:1])
    assert not [w for w in caught if "re-simulated trajectories differ" in str(w.message)]
    for c in ("C1", "C3"):
        for m, v in res.metrics[c].items():  # float32 results (stored as float64)
            assert np.array_equal(v.astype(np.float32).astype(np.float64), v), (c, m)
    tau1, tau3 = res.metrics["C1"]["max_abs_tau"], res.metrics["C3"]["max_abs_tau"]
    assert np.all(np.abs(tau3 / tau1 - 1) > 1e-3)  # each controller its own gains
    tr = res.traces
    assert tr["C1_e1"].dtype == tr["C3_tau"].dtype == np.float32
    assert tr["C1_e1"].shape == tr["C3_e1"].shape == (2, 2, 2)  # worst and median x (t = 0, t = T)
    assert np.array_equal(tr["C1_index"], tr["C3_index"]) and not np.array_equal(tr["C1_tau"], tr["C3_tau"])


def test_block_inputs_take_the_noise_keys_the_distributions_noise_table_says():
    """[noise] seed and common reach the blocks: a distribution's own noise seed gives the keys of
    that seed (whatever the sweep's), a common noise one key for every realization."""
    cfg = hj.default_config().with_sim(duration=0.02)
    beta = {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}
    idx = np.array([4, 7, 2])
    seeded = dd.load_distribution({"plant": beta, "noise": {"seed": 9}}, cfg)
    keys = mc._block_inputs(cfg, seeded, 5, idx, "float64", {})[3]
    np.testing.assert_array_equal(keys, np.asarray(dd.realization_keys(9, idx)[1]))
    common = dd.load_distribution({"plant": beta, "noise": {"common": True}}, cfg)
    keys = mc._block_inputs(cfg, common, 5, idx, "float64", {})[3]
    assert (keys == keys[0]).all()
    np.testing.assert_array_equal(keys[0], np.asarray(dd.realization_keys(5, [0])[1])[0])


def test_a_sweep_where_every_realization_failed_still_traces_its_first_failure():
    rms = np.full((3, 2), np.nan)
    res = NS(finite={"C1": np.zeros(3, bool)}, metrics={"C1": {"rms_e1_late": rms}})
    assert mc._chosen(res, "C1") == [("first_failure", 0)]
    # one healthy realization is both the worst and the median
    finite = np.array([False, True, False])
    res = NS(finite={"C1": finite}, metrics={"C1": {"rms_e1_late": np.where(finite[:, None], 1.0, np.nan)}})
    assert mc._chosen(res, "C1") == [("worst", 1), ("median", 1), ("first_failure", 0)]


def test_tied_scores_are_ordered_by_realization_index():
    """Ties in the score are broken by index (a stable sort): the worst is the last of the largest,
    the (lower) median the last of the lower half's ties, whatever numpy's default sort does."""
    score = np.array([1.0, 2.0, 2.0, 1.0] * 10)  # 20 ones (0, 3, 4, 7, ..., 39), 20 twos (1, 2, 5, ..., 38)
    res = NS(finite={"C1": np.ones(40, bool)}, metrics={"C1": {"rms_e1_late": np.stack([score, 0 * score], 1)}})
    assert dict(mc._chosen(res, "C1")) == {"worst": 38, "median": 39}


def test_pins_are_keyed_by_python_ints_and_a_pin_of_no_whole_number_is_refused():
    """A pin's realization given as a numpy integer (as np.flatnonzero gives it) or a whole float is
    stored under the int: sweep.json writes it as "3" (not "3.0", which load_sweep cannot read back)."""
    dist = dd.load_distribution({"plant": {"beta": {"law": "scale", "lo": 0.9, "hi": 1.1}}}, hj.default_config())
    for i in (np.int64(3), 3.0):
        pins = mc._check_pins({i: {"beta": 1e14}}, dist, 10)
        assert list(pins) == [3] and type(next(iter(pins))) is int and str(next(iter(pins))) == "3"
    for bad in (2.5, True, np.bool_(False), float("nan"), "3"):  # int() would read 2, 1, 0; fail; 3
        with pytest.raises(ConfigError, match=rf"pin: realization {re.escape(repr(bad))} is not a whole number; "
                                              r"expected one of 0\.\.9"):
            mc._check_pins({bad: {"beta": 1e14}}, dist, 10)


def test_resimulate_refuses_an_empty_list_of_realizations(tmp_path):
    from test_sweep_summary import synthetic_result
    res, _ = synthetic_result(tmp_path)
    with pytest.raises(ValueError, match="resimulate: no realization given"):
        mc.resimulate(res, "C1", [])


def test_resimulate_records_every_step_of_a_short_run_by_default(tmp_path, monkeypatch):
    """record_every None: as the sweep's traces (100 steps, or n_steps // 200 for a short run: 1 for
    the 200 steps here); a given interval as given, one past the run's end the run's length."""
    from test_sweep_summary import synthetic_result
    res, _ = synthetic_result(tmp_path)
    seen = []

    def engine(scfg, mesh, n_calls):
        seen.append((scfg.record, scfg.record_every))
        raise _Stop

    monkeypatch.setattr(mc, "_engine", engine)
    for every in (None, 7, 1000):
        with pytest.raises(_Stop):
            mc.resimulate(res, "C2", [0, 2], record_every=every)
    assert res.config.n_steps == 200 and seen == [(True, 1), (True, 7), (True, 200)]


# --- the sweep command's edges: --trace-every 1, one-line errors, float64, process 1's block size
def test_sweep_command_accepts_trace_every_1_joins_a_message_onto_one_line_and_turns_on_float64(monkeypatch,
                                                                                                 capsys):
    """--trace-every 1 (a record every step) is accepted; a multi-line error is one line on
    stderr; the command turns on float64 before the sweep; the failure rate is printed to 4
    significant digits (128 of 4096: 0.03125), the paired ratio and its interval to 3."""
    from hydrojax import sweep_cli
    seen, updates = [], []

    def fake(**kw):
        seen.append(kw)
        if kw["n"] == 13:
            raise ConfigError("[plant.beta] bad:\n    law 'scale'\n\n  needs lo < hi")
        pr = {"reference": "C0", "n": 9, "rms_e1_late": {"ratio": [1.234, 0.5],
                                                          "ratio_ci": {"lo": [1.125, 0.2514], "hi": [1.375, 0.7517]}}}
        return NS(controllers=("C1",), summary={"C1": {"rms_e1_late": {"p50": [1e-4, 2e-5], "p95": [3e-3, 4e-4]},
                                                       "failure_rate": 128 / 4096, "paired": pr}})

    monkeypatch.setattr(sweep_cli, "sweep", fake)
    monkeypatch.setattr(sweep_cli, "configure_host", lambda **kw: {})
    monkeypatch.setattr(jax.config, "update", lambda name, value: updates.append((name, value)))
    assert mc.main(["sweep", "--out", "o", "--trace-every", "1"]) == 0
    assert seen[-1]["trace_every"] == 1 and updates == [("jax_enable_x64", True)]
    assert capsys.readouterr().out.splitlines()[0].endswith(
        "rad, failure rate 0.03125; mean / C0's 1.23, 0.5 (95 % [1.12, 1.38]; [0.251, 0.752]) on the 9 "
        "realizations all kept healthy")
    assert mc.main(["sweep", "--n", "13", "--out", "o", "-q"]) == 2
    assert capsys.readouterr().err == "hydrojax sweep: error: [plant.beta] bad: law 'scale' needs lo < hi\n"


def test_sweep_command_off_process_0_leaves_dir_alone_and_runs_process_0s_block(monkeypatch, tmp_path):
    """Process 1 neither reads DIR's stored sweep (for its block size) nor notes the --block asked
    for there: it runs the block size process 0 broadcasts."""
    from jax.experimental import multihost_utils

    from hydrojax import io, sweep_cli
    seen, sent = [], []

    def fake(**kw):
        seen.append(kw["block"])
        kw["after_block"](0)

    monkeypatch.setattr(sweep_cli, "sweep", fake)
    monkeypatch.setattr(sweep_cli, "configure_host", lambda **kw: {})
    monkeypatch.chdir(tmp_path)
    _stored_sweep_of_blocks_of_6(tmp_path / "o", requested=4)
    monkeypatch.setattr(jax, "devices", lambda *a: [object()])  # process 0 would adopt the stored 6
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    monkeypatch.setattr(jax, "process_count", lambda: 1)
    assert mc.main(["sweep", "--n", "10", "--block", "4", "--out", "o", "--quiet"]) == 0
    assert seen == [4]  # its own --block: not the stored sweep's, which it did not read
    monkeypatch.setattr(io, "save_json", lambda *a, **k: (_ for _ in ()).throw(AssertionError("wrote DIR")))
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--quiet"]) == 0
    assert seen[-1] == 5
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "broadcast_one_to_all", lambda x: sent.append(int(x)) or np.int64(6))
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--quiet"]) == 0
    assert sent == [5] and seen[-1] == 6  # process 0's block size


def test_sweep_command_on_process_0_of_several_broadcasts_the_block_size_it_adopted(monkeypatch, tmp_path):
    """Process 0 of two reads DIR's stored blocks of 6 (its own --block 5 on another device count)
    and broadcasts 6, the size every process then runs, not the --block asked for."""
    from jax.experimental import multihost_utils

    from hydrojax import sweep_cli
    seen, sent = [], []
    monkeypatch.setattr(sweep_cli, "sweep", lambda **kw: seen.append(kw["block"]))
    monkeypatch.setattr(sweep_cli, "configure_host", lambda **kw: {})
    monkeypatch.chdir(tmp_path)
    _stored_sweep_of_blocks_of_6(tmp_path / "o", requested=5)
    monkeypatch.setattr(jax, "devices", lambda *a: [object()])
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "broadcast_one_to_all", lambda x: sent.append(int(x)) or np.asarray(x))
    assert mc.main(["sweep", "--n", "10", "--block", "5", "--out", "o", "--quiet"]) == 0
    assert sent == [6] and seen == [6]
