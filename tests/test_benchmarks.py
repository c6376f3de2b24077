"""The benchmark scripts: benchmarks/bench_sweep.py (the README's and docs/performance.md's
throughput table) and benchmarks/numba_baseline.py (the variant references' generator).

bench_sweep's main() runs with its JAX subprocesses and numba replaced by scripted
results, its worker() with a scripted sweep; numba_baseline's TOML loader, --reference
metadata and --validate verdicts run with its kernels replaced (they need numba, which
the CI's test extras do not install: those tests skip without it)."""
import hashlib
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
DATA = ROOT / "tests" / "data"
NBL_ENV = "HYDROJAX_BASELINE_CONFIG"


def _import(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def bs():
    return _import(BENCH / "bench_sweep.py", "_test_bench_sweep")


# ---------------------------------------------------------------- bench_sweep.f32_deviation
def test_f32_deviation_excludes_non_finite_and_zero(bs):
    a = [1.0, 2.0, 4.0, 0.0, np.nan, 3.0, np.inf]
    b = [1.1, 2.0, 5.0, 5.0, 1.0, np.nan, 1.0]   # relative [0.1, 0, 0.25]; the rest excluded
    m64 = {m: a for m in ("rms_e1_late", "max_abs_e1_after_2s", "rms_e1", "max_abs_tau", "p_min", "p_max")}
    m32 = {m: b for m in m64}
    m32["p_max"] = [1.0, -2.0, 4.0, 1.0, 1.0, np.nan, 1.0]  # relative [0, 2, 0]: |b / a - 1|, b over a
    dev = bs.f32_deviation({"float64": m64, "float32": m32})
    assert list(dev) == list(m64)
    for m in list(m64)[:-1]:
        np.testing.assert_allclose(dev[m], (0.25, 0.1), rtol=1e-12, err_msg=m)
    np.testing.assert_allclose(dev["p_max"], (2.0, 0.0), atol=1e-15)
    # nothing comparable: nan, nan; one dtype only: nothing
    dev = bs.f32_deviation({"float64": {m: [0.0, np.nan] for m in m64}, "float32": {m: [1.0, 1.0] for m in m64}})
    assert all(math.isnan(x) for v in dev.values() for x in v) and len(dev) == 6
    assert bs.f32_deviation({"float64": m64}) == {} and bs.f32_deviation({"float32": m32}) == {}


# ---------------------------------------------------------------- bench_sweep.main
def _metrics(scale):
    names = ("rms_e1_late", "max_abs_e1_after_2s", "rms_e1", "max_abs_tau", "p_min", "p_max")
    return {"float64": {m: [1.0, 2.0] for m in names}, "float32": {m: [1.0 + scale, 2.0] for m in names}}


def _row(dtype, devices, block, rate, processes=1, compile_s=1.25):
    return {"dtype": dtype, "devices": devices, "processes": processes, "block": block,
            "compile_s": compile_s, "run_s": 1.0, "rate": rate, "failure_rate": 0.0}


# what each setup's worker reports: (ndev, nproc) -> rows, metrics (the float32 deviation tells them apart)
WORKERS = {
    (4, 1): ([_row("float64", 4, 256, 5.4e5), _row("float32", 4, 256, 7.2e5)], _metrics(0.4)),
    (1, 1): ([_row("float64", 1, 64, 1.0e5), _row("float64", 1, 256, 2.4e5),
              _row("float32", 1, 64, 3.0e5), _row("float32", 1, 256, 3.6e5)], _metrics(0.01)),
    (1, 2): ([_row("float64", 2, 256, 3.6e5, processes=2)], _metrics(0.2)),
}


class _Scripted:
    """subprocess.run / Popen that write a worker's scripted JSON to the command's --json."""

    def __init__(self, workers, codes=None):
        self.workers, self.codes, self.calls = workers, codes or {}, []

    def _write(self, cmd, nproc):
        ndev = int(cmd[cmd.index("--ndev") + 1])
        rows, metrics = self.workers[(ndev, nproc)]
        Path(cmd[cmd.index("--json") + 1]).write_text(json.dumps(
            {"rows": rows, "metrics": metrics, "numerics": f"numerics-{ndev}-{nproc}", "jax": f"jax-{ndev}-{nproc}"}))

    def run(self, cmd, env=None, check=False):
        assert check
        self.calls.append(("run", cmd, env))
        self._write(cmd, 1)

    def popen(self, cmd, env=None):
        self.calls.append(("popen", cmd, env))
        nproc, rank = int(cmd[cmd.index("--nproc") + 1]), int(cmd[cmd.index("--rank") + 1])
        if rank == 0:
            self._write(cmd, nproc)
        return types.SimpleNamespace(wait=lambda: self.codes.get(rank, 0))


def _run_main(bs, monkeypatch, capsys, argv, workers=WORKERS, before=None, after=None, cores=2, codes=None):
    script = _Scripted(workers, codes)
    monkeypatch.setattr(subprocess, "run", script.run)
    monkeypatch.setattr(subprocess, "Popen", script.popen)
    rates = [{1: 1.0e5, 2: 1.8e5} if before is None else before, {1: 1.2e5, 2: 1.6e5} if after is None else after]
    numba_calls = []

    def numba_rates(steps, n_real, threads=(1, 2), trials=2):
        numba_calls.append((steps, n_real, trials))
        return rates[len(numba_calls) - 1]

    monkeypatch.setattr(bs, "numba_rates", numba_rates)
    monkeypatch.setattr(bs, "_cpu_name", lambda: "Test CPU")
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    monkeypatch.setenv("XLA_FLAGS", "--xla_user_flag=1")
    assert bs.main(argv) == 0
    return capsys.readouterr().out, script.calls, numba_calls


def _table(out):
    return [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| dtype")]


def test_main_table_ratios_projection_and_deviation(bs, monkeypatch, capsys):
    out, calls, numba_calls = _run_main(
        bs, monkeypatch, capsys, ["--steps", "300", "--blocks", "64,256", "--devices", "4,1", "--processes", "2",
                                  "--trials", "3", "--numba-n", "128", "--seed", "7", "--reps", "2"])
    assert numba_calls == [(300, 128, 3), (300, 128, 3)]   # before and after the JAX runs
    # numba: the faster of before {1: 1.0e5, 2: 1.8e5} and after {1: 1.2e5, 2: 1.6e5} -> {1: 1.2e5, 2: 1.8e5};
    # a row is divided by numba on min(devices, cores = 2) threads
    assert _table(out) == [
        "| float64 | 4 | 256 | 1.2 | 5.4e+05 | 3.00 |",
        "| float32 | 4 | 256 | 1.2 | 7.2e+05 | 4.00 |",
        "| float64 | 1 | 64 | 1.2 | 1e+05 | 0.83 |",
        "| float64 | 1 | 256 | 1.2 | 2.4e+05 | 2.00 |",
        "| float32 | 1 | 64 | 1.2 | 3e+05 | 2.50 |",
        "| float32 | 1 | 256 | 1.2 | 3.6e+05 | 3.00 |",
        "| float64 | 2 (2 processes) | 256 | 1.2 | 3.6e+05 | 2.00 |",
        "| numba float64 | 1 thread(s) | 128 realizations | - | 1.2e+05 (before the JAX runs 1e+05, after 1.2e+05) "
        "| 1 |",
        "| numba float64 | 2 thread(s) | 128 realizations | - | 1.8e+05 (before the JAX runs 1.8e+05, after 1.6e+05) "
        "| 1 |",
    ]
    assert "float32 / float64 best throughput: 1.33\n" in out          # 7.2e5 / 5.4e5
    # 4096 x 200,000 realization-steps at 5.4e5 / s: 1517 s
    assert "at the best float64 rate: 25.3 min\n" in out
    assert "300 steps of 1e-4 s per realization, 2 block(s) per measurement; each row the best of 3" in out
    # the deviation of the 1-device, 1-process setup (scale 0.01), not of the first or the last setup
    assert "  rms_e1_late: 1.00e-02 / 5.00e-03\n" in out and "  p_max: 1.00e-02 / 5.00e-03\n" in out
    assert "jax jax-1-2; XLA numerics numerics-1-2;" in out   # the last setup's
    # one subprocess per device count, P processes of one device each for --processes
    assert [(kind, int(cmd[cmd.index("--ndev") + 1])) for kind, cmd, _ in calls] == [
        ("run", 4), ("run", 1), ("popen", 1), ("popen", 1)]
    for kind, cmd, env in calls:
        ndev = cmd[cmd.index("--ndev") + 1]
        assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={ndev}"   # the user's dropped
        assert cmd[:3] == [sys.executable, str(BENCH / "bench_sweep.py"), "--worker"]
        args = dict(zip(cmd[3::2], cmd[4::2]))
        assert {k: args[k] for k in ("--steps", "--blocks", "--dtypes", "--reps", "--trials", "--seed")} == {
            "--steps": "300", "--blocks": "64,256", "--dtypes": "float64,float32", "--reps": "2",
            "--trials": "3", "--seed": "7"}
        assert "--allow-fma" not in cmd
    (_, c0, _), (_, c1, _) = calls[2:]
    assert c0[-6:-4] == ["--nproc", "2"] and c0[-4] == "--coordinator"
    assert c0[-2:] == ["--rank", "0"] and c1[-2:] == ["--rank", "1"]
    assert c0[c0.index("--coordinator") + 1].startswith("127.0.0.1:")
    assert os.environ["XLA_FLAGS"] == "--xla_user_flag=1"   # the parent's environment left alone


def test_main_without_a_base_or_a_dtype(bs, monkeypatch, capsys):
    """numba on fewer threads than a row's devices (NUMBA_NUM_THREADS = 1): '-'; rates missing after:
    the before rate, after 'nan'; float64 only: no float32 ratio, no deviation; metrics of the first
    setup when none has 1 device and 1 process; --allow-fma handed on."""
    workers = {(4, 1): ([_row("float64", 4, 64, 4.0e5)], {"float64": _metrics(0.1)["float64"]}),
               (2, 1): ([_row("float64", 2, 64, 3.0e5)], {})}
    out, calls, _ = _run_main(bs, monkeypatch, capsys, ["--devices", "4,2", "--dtypes", "float64", "--allow-fma"],
                              workers=workers, before={1: 1.0e5}, after={}, cores=8)
    assert _table(out) == [
        "| float64 | 4 | 64 | 1.2 | 4e+05 | - |",
        "| float64 | 2 | 64 | 1.2 | 3e+05 | - |",
        "| numba float64 | 1 thread(s) | 256 realizations | - | 1e+05 (before the JAX runs 1e+05, after nan) | 1 |",
    ]
    assert "float32 / float64" not in out and "float32 vs float64" not in out
    assert "at the best float64 rate: 34.1 min\n" in out   # 8.192e8 / 4e5 s
    assert all("--allow-fma" in cmd for _, cmd, _ in calls)
    # 1 core: 2 host devices compare with numba on 1 thread
    workers = {(2, 1): ([_row("float32", 2, 64, 3.0e5)], _metrics(0.3))}
    out, _, _ = _run_main(bs, monkeypatch, capsys, ["--devices", "2"], workers=workers, cores=1)
    assert _table(out)[0] == "| float32 | 2 | 64 | 1.2 | 3e+05 | 2.50 |"
    assert "best throughput" not in out and "at the best float64 rate" not in out
    assert "  rms_e1: 3.00e-01 / 1.50e-01\n" in out   # the only setup's metrics


def test_main_reports_a_failed_process(bs, monkeypatch, capsys):
    with pytest.raises(SystemExit, match=r"a process of the 2-process run failed: \[0, 3\]"):
        _run_main(bs, monkeypatch, capsys, ["--devices", "1", "--processes", "2"], codes={1: 3})


# ---------------------------------------------------------------- bench_sweep.worker
def test_worker_best_of_trials_and_first_block_metrics(bs, monkeypatch, tmp_path):
    """worker() with the host setup and the sweep scripted: the best (least) run_s of the
    trials, rate = realization-steps / that, the first block size's metrics, rank 0 writes."""
    from hydrojax import host, montecarlo as mc
    monkeypatch.setattr(host, "configure_host", lambda **kw: kw)
    monkeypatch.setattr(host, "numerics", lambda: "scripted")
    calls = []
    run_s = iter([3.0, 2.0, 2.5, 5.0, 4.0, 6.0, 1.0, 1.5, 0.5, 8.0, 9.0, 7.0])

    def sweep(**kw):
        calls.append(kw)
        n = len(calls)
        timing = {"devices": 2, "block": kw["block"], "compile_s": 10.0 / n, "run_s": next(run_s),
                  "realization_steps": kw["n"] * 30}
        metrics = {m: np.full(kw["n"], n + 0.5 if kw["dtype"] == "float32" else float(n)) for m in mc.METRICS}
        return types.SimpleNamespace(timing=timing, summary={"C1": {"failure_rate": 0.01 * n}},
                                     metrics={"C1": metrics})

    monkeypatch.setattr(mc, "sweep", sweep)
    js = tmp_path / "out.json"
    assert bs.main(["--worker", "--ndev", "2", "--json", str(js), "--steps", "30", "--blocks", "8,16",
                    "--dtypes", "float64,float32", "--reps", "2", "--trials", "3", "--seed", "5"]) == 0
    assert [(c["dtype"], c["block"], c["n"]) for c in calls] == [
        (d, b, 2 * b) for d in ("float64", "float32") for b in (8, 16) for _ in range(3)]
    assert all(c["duration"] == pytest.approx(30e-4) and c["seed"] == 5 and c["controllers"] == "C1"
               and c["traces"] is False for c in calls)
    out = json.loads(js.read_text())
    assert [(r["dtype"], r["block"], r["run_s"], r["rate"], r["compile_s"], r["failure_rate"], r["processes"])
            for r in out["rows"]] == [
        ("float64", 8, 2.0, 16 * 30 / 2.0, 10.0, 0.01, 1), ("float64", 16, 4.0, 32 * 30 / 4.0, 2.5, 0.04, 1),
        ("float32", 8, 0.5, 16 * 30 / 0.5, 10.0 / 7, 0.07, 1), ("float32", 16, 7.0, 32 * 30 / 7.0, 1.0, 0.1, 1)]
    assert out["numerics"] == "scripted"
    # the metrics of each dtype's first block size (its first trial)
    assert sorted(out["metrics"]) == ["float32", "float64"]
    assert out["metrics"]["float64"]["rms_e1"] == [1.0] * 16
    assert out["metrics"]["float32"]["p_max"] == [7.5] * 16


@pytest.mark.slow
def test_worker_in_a_subprocess(bs, tmp_path):
    """One real worker run (~15 s, mostly JAX's compilation): the sweep's timing, summary and
    metric names that worker() and main() read are those hydrojax's sweep reports."""
    js = tmp_path / "out.json"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1",
               PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    subprocess.run([sys.executable, str(BENCH / "bench_sweep.py"), "--worker", "--ndev", "1", "--json", str(js),
                    "--steps", "5", "--blocks", "4", "--dtypes", "float64", "--trials", "1"],
                   env=env, check=True, capture_output=True, timeout=300)
    out = json.loads(js.read_text())
    (row,) = out["rows"]
    assert {k: row[k] for k in ("dtype", "devices", "processes", "block", "failure_rate")} == {
        "dtype": "float64", "devices": 1, "processes": 1, "block": 4, "failure_rate": 0.0}
    assert row["rate"] * row["run_s"] == pytest.approx(4 * 5, rel=1e-9) and row["compile_s"] > row["run_s"] > 0
    assert len(out["devices"]) == 1 and isinstance(out["numerics"], str)   # the default backend's device
    (m,) = out["metrics"].values()
    assert set(bs.f32_deviation({"float64": m, "float32": m})) <= set(m)
    assert all(len(v) == 4 and np.all(np.isfinite(v)) for v in m.values())
    assert bs.f32_deviation({"float64": m, "float32": m})["rms_e1"] == (0.0, 0.0)


# ---------------------------------------------------------------- bench_sweep.numba_rates
def test_numba_rates_best_of_trials(bs, monkeypatch):
    """numba_rates with numba and the baseline scripted: the best of the trials, threads above
    NUMBA_NUM_THREADS skipped, HYDROJAX_BASELINE_CONFIG dropped before the import."""
    clock = [0.0]
    durations = iter([0.1, 2.0, 1.0, 1.5, 0.8, 0.4, 0.6])   # the compile call, then 3 trials per thread count
    batches, threads = [], []

    def simulate_batch(n_real, steps, controller="C1", noise=True):
        batches.append((n_real, steps, controller, noise))
        clock[0] += next(durations)

    fake_numba = types.SimpleNamespace(config=types.SimpleNamespace(NUMBA_NUM_THREADS=2),
                                       set_num_threads=threads.append)
    monkeypatch.setitem(sys.modules, "numba", fake_numba)
    monkeypatch.setitem(sys.modules, "numba_baseline", types.SimpleNamespace(CONFIG=None,
                                                                             simulate_batch=simulate_batch))
    monkeypatch.setattr(bs, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.setenv(NBL_ENV, "case.toml")
    assert bs.numba_rates(500, 64, threads=(1, 2, 4), trials=3) == pytest.approx({1: 64 * 500 / 1.0,
                                                                                 2: 64 * 500 / 0.4})
    assert NBL_ENV not in os.environ
    assert threads == [1, 2]
    assert batches[0][:3] == (2, 10, "C1") and batches[1:] == [(64, 500, "C1", True)] * 6


# ---------------------------------------------------------------- numba_baseline
@pytest.fixture(scope="module")
def nbl():
    """numba_baseline at the defaults, imported under its own name (as bench_sweep imports it) and
    kept in sys.modules: numba's on-disk cache records the module's name and imports it to load a kernel."""
    pytest.importorskip("numba")
    saved_env, saved_mod = os.environ.pop(NBL_ENV, None), sys.modules.get("numba_baseline")
    spec = importlib.util.spec_from_file_location("numba_baseline", BENCH / "numba_baseline.py")
    mod = sys.modules["numba_baseline"] = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    finally:
        if saved_env is not None:
            os.environ[NBL_ENV] = saved_env
    yield mod
    if saved_mod is None:
        sys.modules.pop("numba_baseline", None)
    else:
        sys.modules["numba_baseline"] = saved_mod


def _toml(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_values_defaults_and_overrides(nbl, tmp_path):
    pytest.importorskip("numba")
    vals = nbl.load_values(None)
    assert vals == nbl.DEFAULTS and vals["plant"] is not nbl.DEFAULTS["plant"]
    vals["plant"]["Jm1"] = 1.0
    assert nbl.DEFAULTS["plant"]["Jm1"] == 5.2
    p = _toml(tmp_path, "[plant]\nJm1 = 6.0\nAa = 2e-3\nkq = [1e-8, 2e-8]\n[gains]\nke = [4.0, 6]\nG_W2 = 120\n"
                        "[scenario]\nFe_coef = [1, 2, 3, 4, 5, 6]\nQd_amp = [1e-6, 2e-6]\n[C2]\nk3 = 400.0\n")
    vals = nbl.load_values(p)
    assert vals["plant"]["Jm1"] == 6.0 and vals["plant"]["Aa"] == 2e-3 and vals["plant"]["kq"] == [1e-8, 2e-8]
    # [nominal] keeps the paper's values, not the changed [plant]'s
    assert vals["nominal"] == nbl.DEFAULTS["nominal"] and vals["nominal"]["Jm1"] == 5.2
    assert vals["nominal"]["Aa"] == (1e-3, 1.22e-4)
    assert vals["gains"]["ke"] == [4.0, 6] and vals["gains"]["G_W2"] == 120 and vals["gains"]["k3"] == (300.0, 300.0)
    assert vals["C2"]["k3"] == 400.0 and vals["scenario"]["Fe_coef"] == [1, 2, 3, 4, 5, 6]
    assert nbl.DEFAULTS["plant"]["Jm1"] == 5.2 and nbl.DEFAULTS["plant"]["Aa"] == (1e-3, 1.22e-4)


@pytest.mark.parametrize("text, match", [
    ("[plants]\ng = 9.8\n", r"unknown table \[plants\]; the baseline reads \[plant\], \[nominal\], \[scenario\]"),
    ("plant = 3\n", r"unknown table \[plant\]"),
    ("[gains]\nk4 = 1.0\n", r"unknown key \[gains\] k4; allowed: k1, k2, k3, ke"),
    ("[nominal]\nfd_amp = 1.0\n", r"unknown key \[nominal\] fd_amp"),
    ("[C2]\nk1 = 1.0\n", r"unknown key \[C2\] k1; allowed: k3$"),
    ("[plant]\nAa = [1e-3, 1e-4, 1e-5]\n", r"\[plant\] Aa = \[0.001, 0.0001, 1e-05\]: expected 2 numbers or one$"),
    ("[nominal]\nkq = [1e-8]\n", r"\[nominal\] kq = \[1e-08\]: expected 2 numbers or one"),
    ("[scenario]\nQd_amp = 1e-6\n", r"\[scenario\] Qd_amp = 1e-06: expected 2 numbers$"),
    ("[scenario]\nFe_coef = [1, 2, 3, 4, 5]\n", r"Fe_coef = \[1, 2, 3, 4, 5\]: expected 6 numbers$"),
    ("[scenario]\nQe2_coef = [1, 2]\n", r"Qe2_coef = \[1, 2\]: expected 3 numbers$"),
    ("[plant]\ng = [9.8, 9.8]\n", r"\[plant\] g = \[9.8, 9.8\]: expected one number$"),
    ("[plant]\ng = [9.8]\n", r"\[plant\] g = \[9.8\]: expected one number$"),
    ("[plant]\ng = true\n", r"g = True: expected one number"),
    ("[gains]\nk1 = [true, 500.0]\n", r"k1 = \[True, 500.0\]: expected 2 numbers or one"),
    ("[gains]\nke = \"5\"\n", r"ke = '5': expected 2 numbers or one"),
    ("[scenario]\ncmd_rate = \"fast\"\n", r"cmd_rate = 'fast': expected one number"),
])
def test_load_values_rejects(nbl, tmp_path, text, match):
    p = _toml(tmp_path, text)
    with pytest.raises(ValueError, match=match) as e:
        nbl.load_values(p)
    assert str(e.value).startswith(f"{p}: ")


def test_import_reads_the_case(monkeypatch):
    """The module's constants at import under HYDROJAX_BASELINE_CONFIG: the true plant from
    [plant], the controller's model from [nominal] (the paper's where [nominal] is absent), per-joint
    values as (2,) arrays; no on-disk cache."""
    pytest.importorskip("numba")
    monkeypatch.setenv(NBL_ENV, str(DATA / "variant_E.toml"))   # [plant] at the defaults, [nominal] not
    m = _import(BENCH / "numba_baseline.py", "_test_numba_baseline_E")
    assert m.CONFIG == str(DATA / "variant_E.toml") and m._CACHE is False
    np.testing.assert_array_equal(m.AA, [1e-3, 1.22e-4])
    np.testing.assert_array_equal(m.NAA, [0.0011, 0.000135])
    np.testing.assert_array_equal(m.NKQ, [3.6e-8, 1.9e-8])
    assert (m.PS, m.NPS, m.PR, m.NPR, m.JL, m.NJL) == (5e6, 5.5e6, 0.0, 2e5, 15.2, 12.0)
    assert m.RT_SH == pytest.approx(m.rt(2.75e6, 1e4), rel=1e-15) and m.RT_HR == pytest.approx(m.rt(2.55e6, 1e4))
    monkeypatch.setenv(NBL_ENV, str(DATA / "variant_B.toml"))
    b = _import(BENCH / "numba_baseline.py", "_test_numba_baseline_B")
    np.testing.assert_array_equal(b.AA, [0.00105, 0.00013])
    np.testing.assert_array_equal(b.NAB, [0.00045, 0.00011])
    np.testing.assert_array_equal(b.KE, [4.0, 6.0])
    np.testing.assert_array_equal(b.E0, [0.12, 0.08])
    np.testing.assert_array_equal(b.U_LO, [-9.0, -10.5])
    np.testing.assert_array_equal(b.QD_AMP, [1.5e-6, 6e-6])
    np.testing.assert_array_equal(b.QDOT0, [0.02, -0.05])
    np.testing.assert_array_equal(b.K3_C1, [280.0, 330.0])
    np.testing.assert_array_equal(b.K3_C2, [350.0, 350.0])   # [C2] absent: the default
    assert b.CMD_AMP == (0.38, 0.25) and b.CMD_FREQ == (1.1, 2.0) and b.CMD_OFF == (1.0, 0.45)
    np.testing.assert_array_equal(b.FD_FREQ, [1.3, 1.3])     # one number: both joints
    np.testing.assert_array_equal(b.SIG_Q, [2e-5, 2e-5])
    assert (b.QD_FREQ, b.KW, b.CMD_RATE, b.G_V3, b.LDC, b.M_WDC) == (0.8, 45.0, 0.6, 12000.0, 0.11, 110000.0)


def _fake_trace(n, c, q=0.0):
    rng = np.random.default_rng(len(c))
    return {"t": np.arange(n) * 1e-3, "q": np.full((n, 2), q), "qdot": rng.normal(size=(n, 2)),
            "Pa": rng.normal(size=(n, 2)), "Pb": rng.normal(size=(n, 2)), "tau": rng.normal(size=(n, 2)),
            "zhat2": rng.normal(size=(n, 2))}


def test_reference_metadata(nbl, monkeypatch, tmp_path):
    case = _toml(tmp_path, "# a case\n[gains]\nke = 4.5\n", name="variant_X.toml")
    out = tmp_path / "ref.npz"
    calls = []

    def simulate(n_steps, dt=1e-4, controller="C1", noise=True, seed=0, rec_every=1):
        calls.append((n_steps, dt, controller, noise, rec_every))
        return _fake_trace(n_steps // rec_every + 1, controller)

    monkeypatch.setattr(nbl, "simulate", simulate)
    with pytest.raises(ValueError, match="the module was imported with HYDROJAX_BASELINE_CONFIG=None"):
        nbl.reference(str(case), str(out))
    monkeypatch.setattr(nbl, "CONFIG", str(tmp_path / "other.toml"))
    with pytest.raises(ValueError, match="other.toml"):
        nbl.reference(str(case), str(out))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(nbl, "CONFIG", str(case))
    nbl.reference("./variant_X.toml", str(out))       # the same file by another name
    assert calls == [(1000, 1e-4, c, False, 10) for c in ("C1", "C2", "C3")]
    assert sorted(os.listdir(tmp_path)) == ["ref.npz", "variant_X.toml"]
    with np.load(out) as d:
        got = {k: d[k] for k in d.files}
    assert sorted(got) == sorted([f"{c}_{k}" for c in ("C1", "C2", "C3") for k in ("t", "q", "Pa", "Pb", "tau",
                                                                                  "zhat2")] + ["meta"])
    for c in ("C1", "C2", "C3"):
        for k, v in _fake_trace(101, c).items():
            if k != "qdot":
                np.testing.assert_array_equal(got[f"{c}_{k}"], v, err_msg=f"{c}_{k}")
    meta = json.loads(str(got["meta"]))
    raw = case.read_bytes()
    assert meta["case_sha256"] == hashlib.sha256(raw).hexdigest() and meta["case_toml"] == raw.decode()
    assert meta["case_file"] == "variant_X.toml" and meta["controllers"] == ["C1", "C2", "C3"]
    assert (meta["duration"], meta["dt"], meta["record_every"], meta["noise"]) == (0.1, 1e-4, 10, False)
    assert "numba_baseline.py --reference" in meta["generator"] and meta["numba"] == sys.modules["numba"].__version__


def test_reference_refuses_a_diverging_case(nbl, monkeypatch, tmp_path):
    case = _toml(tmp_path, "[gains]\nke = 4.5\n")
    out = tmp_path / "ref.npz"

    def simulate(n_steps, dt=1e-4, controller="C1", noise=True, seed=0, rec_every=1):
        tr = _fake_trace(n_steps // rec_every + 1, controller)
        if controller == "C3":
            tr["q"][-1, 1] = np.nan
        return tr

    monkeypatch.setattr(nbl, "simulate", simulate)
    monkeypatch.setattr(nbl, "CONFIG", str(case))
    with pytest.raises(RuntimeError, match=r"C3 is not finite within 0.1 s"):
        nbl.reference(str(case), str(out))
    assert not out.exists()


def _golden(tmp_path, rows=150):
    """A golden file's layout: C_q 0, |C_tau| peaking at 2, |C_zhat2| at 4; metrics (rms1, rms2, max1, max2)."""
    ref = {}
    for c in ("C1", "C2", "C3"):
        ref[f"{c}_q"] = np.zeros((rows, 2))
        ref[f"{c}_tau"] = np.zeros((rows, 2))
        ref[f"{c}_tau"][3, 1] = -2.0
        ref[f"{c}_zhat2"] = np.zeros((rows, 2))
        ref[f"{c}_zhat2"][5, 0] = 4.0
        ref[f"{c}_Pa"] = np.full((rows, 2), 2e6)
        ref[f"{c}_Pb"] = np.full((rows, 2), 1e6)
        ref[f"{c}_metrics_20s"] = np.array([1e-3, 2e-3, 3e-3, 4e-3])
    ref["C1_tau"][120, 0] = 100.0   # beyond the first 0.1 s: not part of the comparison
    np.savez(tmp_path / "golden.npz", **ref)
    return str(tmp_path / "golden.npz"), ref


def _validate(nbl, monkeypatch, capsys, tmp_path, dev, full=False, metrics=None):
    """validate() with simulate giving the golden records plus dev[c] = (dq, dtau, dzhat2, dPa, dPb) at one record."""
    golden, ref = _golden(tmp_path)
    calls = []

    def simulate(n_steps, dt=1e-4, controller="C1", noise=True, seed=0, rec_every=1):
        calls.append((n_steps, dt, controller, noise, rec_every))
        n = n_steps // rec_every + 1
        tr = {"t": np.arange(n) * 1e-3}
        for k, d in zip(("q", "tau", "zhat2", "Pa", "Pb"), dev[controller]):
            tr[k] = ref[f"{controller}_{k}"][:n].copy()
            tr[k][7, 1] += d
        return tr

    def simulate_batch(n_real, n_steps, dt=1e-4, controller="C1", noise=True, seed=0):
        calls.append((n_real, n_steps, dt, controller, noise))
        m = metrics[controller]
        return np.array([np.square(m[:2]) * (n_steps + 1 - (n_steps + 1) // 2)]), np.array([m[2:]])

    monkeypatch.setattr(nbl, "simulate", simulate)
    monkeypatch.setattr(nbl, "simulate_batch", simulate_batch)
    nbl.validate(golden, full=full)
    return capsys.readouterr().out.splitlines(), calls


def test_validate_verdicts(nbl, monkeypatch, capsys, tmp_path):
    # at the bounds (1e-9 rad; 1e-8 of max|tau| = 2, of max|zhat2| = 4): OK; above one of them: FAIL
    dev = {"C1": (1e-9, 2e-8, 4e-8, 5e3, -1e4), "C2": (0.0, 2.2e-8, 0.0, 0.0, 0.0), "C3": (0.0, 0.0, 4.4e-8, 0, 0)}
    lines, calls = _validate(nbl, monkeypatch, capsys, tmp_path, dev)
    assert calls == [(1000, 1e-4, c, False, 10) for c in ("C1", "C2", "C3")]
    assert lines == [
        "C1 t<=0.1s: max|dq|=1.00e-09 rad  rel dtau=1.00e-08  rel dzhat2=1.00e-08  max|dP|/Ps=2.00e-03  OK",
        "C2 t<=0.1s: max|dq|=0.00e+00 rad  rel dtau=1.10e-08  rel dzhat2=0.00e+00  max|dP|/Ps=0.00e+00  FAIL",
        "C3 t<=0.1s: max|dq|=0.00e+00 rad  rel dtau=0.00e+00  rel dzhat2=1.10e-08  max|dP|/Ps=0.00e+00  FAIL"]
    dev = {"C1": (1.1e-9, 0, 0, 0, 0), "C2": (-1e-9, 0, 0, 0, 0), "C3": (0, -2e-8, -4e-8, 0, 0)}
    lines, _ = _validate(nbl, monkeypatch, capsys, tmp_path, dev)
    assert [line.split()[-1] for line in lines] == ["FAIL", "OK", "OK"]


def test_validate_20s_metrics(nbl, monkeypatch, capsys, tmp_path):
    """The 20 s metrics: RMS over the records k >= N / 2 (N + 1 - ceil(N / 2) of them), within 1e-4."""
    ref = np.array([1e-3, 2e-3, 3e-3, 4e-3])
    metrics = {"C1": ref, "C2": ref * (1 + 5e-5), "C3": ref * np.array([1, 1, 1, 1 + 2e-4])}
    dev = {c: (0, 0, 0, 0, 0) for c in ("C1", "C2", "C3")}
    lines, calls = _validate(nbl, monkeypatch, capsys, tmp_path, dev, full=True, metrics=metrics)
    assert calls[1::2] == [(1, 200000, 1e-4, c, False) for c in ("C1", "C2", "C3")]
    rel = [float(re.search(r"max rel (\S+)", line).group(1)) for line in lines[1::2]]
    assert rel[0] < 1e-12 and rel[1] == pytest.approx(5e-5, rel=1e-2) and rel[2] == pytest.approx(2e-4, rel=1e-2)
    assert [line.split()[-1] for line in lines[1::2]] == ["OK", "OK", "FAIL"]
    assert lines[1].startswith("C1 20 s metrics [0.001 0.002 0.003 0.004] ref [0.001 0.002 0.003 0.004] max rel")


def test_late_start_is_the_first_step_of_the_second_half(nbl):
    """The RMS window t_k >= T / 2: the first k with 2 k >= N (ceil(N / 2); odd N included)."""
    assert [nbl.late_start(n) for n in range(1, 8)] == [min(k for k in range(n + 1) if 2 * k >= n)
                                                         for n in range(1, 8)] == [1, 1, 2, 2, 3, 3, 4]


def test_validate_refuses_a_case(nbl, monkeypatch):
    monkeypatch.setattr(nbl, "CONFIG", "case.toml")
    with pytest.raises(ValueError, match=r"unset HYDROJAX_BASELINE_CONFIG \(= case.toml\)"):
        nbl.validate("golden.npz")


def test_main_dispatch(nbl, monkeypatch, capsys, tmp_path):
    seen = []
    monkeypatch.setattr(nbl, "validate", lambda full=True: seen.append(("validate", full)))
    monkeypatch.setattr(nbl, "bench", lambda: seen.append(("bench",)))
    monkeypatch.setattr(nbl, "reference", lambda case, out: seen.append(("reference", case, out)))

    class Exec(Exception):
        pass

    def execve(path, argv, env):
        seen.append(("execve", path, argv, env[NBL_ENV]))
        raise Exec

    monkeypatch.setattr(os, "execve", execve)
    nbl.main(["--validate", "--quick"])
    nbl.main(["--validate", "--bench"])
    assert seen == [("validate", False), ("validate", True), ("bench",)]
    assert capsys.readouterr().out == ""
    nbl.main([])
    assert "--reference CASE.toml OUT.npz" in capsys.readouterr().out
    seen.clear()
    case = _toml(tmp_path, "[gains]\nke = 4.5\n")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(Exec):   # imported without the case: run again with it
        nbl.main(["--x", "--reference", "case.toml", "out.npz"])
    assert seen == [("execve", sys.executable, [sys.executable, str(BENCH / "numba_baseline.py"), "--reference",
                                                 "case.toml", "out.npz"], str(case))]
    seen.clear()
    monkeypatch.setattr(nbl, "CONFIG", str(case))
    nbl.main(["--reference", "case.toml", "out.npz"])
    assert seen == [("reference", "case.toml", "out.npz")]


@pytest.mark.slow
def test_kernels_against_the_references():
    """The numba kernels (compiled here, ~1 min): the golden slice and variant B's reference."""
    pytest.importorskip("numba")
    code = ("import sys, numpy as np; sys.path.insert(0, %r); import numba_baseline as n; "
            "r = np.load(%r); tr = n.simulate(1000, 1e-4, 'C2', noise=False, rec_every=10); "
            "print(max(float(np.abs(tr[k] - r['C2_' + k]).max() / np.abs(r['C2_' + k]).max()) "
            "for k in ('q', 'tau', 'zhat2', 'Pa', 'Pb')))")
    for case, ref in ((None, "golden_first_100ms.npz"), ("variant_B.toml", "variant_B_first_100ms.npz")):
        env = {k: v for k, v in os.environ.items() if k != NBL_ENV}
        if case:
            env[NBL_ENV] = str(DATA / case)
        out = subprocess.run([sys.executable, "-c", code % (str(BENCH), str(DATA / ref))], env=env, check=True,
                             capture_output=True, text=True).stdout
        assert float(out.split()[-1]) <= 1e-8, (case, out)
