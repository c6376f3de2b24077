"""tuning.measure: its file (the rows with the arguments and versions that made them), each
point's subprocess and arguments, and measure_point's ratio on a scripted problem and clock."""
from __future__ import annotations

import json
import types

import numpy as np
import pytest

import hydrojax as hj
import tuning.measure as tm
from hydrojax import io
from tuning.space import make_space


def test_out_file_keeps_rows_arguments_and_versions(tmp_path, monkeypatch, capsys):
    row = {"horizon_s": 0.5, "steps": 5000, "batch": 4, "mode": "reverse", "checkpoint": False, "block": 100,
           "compile_s": 20.0, "gradient_s": 2.5, "forward_s": 0.5, "ratio": 5.0, "xla_gradient_bytes": 1.5e7,
           "peak_rss_bytes": 1_800_000_000}
    seen = {}

    def fake(horizons, batches, modes, checkpoint, block, repeats, log=None):
        seen.update(horizons=horizons, batches=batches, checkpoint=checkpoint)
        if log:
            log(tm.format_table([row], header=False))
        return [row]

    monkeypatch.setattr(tm, "measure", fake)
    out = tmp_path / "bench.json"
    assert tm.main(["--horizons", "0.5", "--batches", "4", "--no-checkpoint", "--out", str(out)]) == 0
    assert seen == {"horizons": [0.5], "batches": [4], "checkpoint": False}
    data = json.loads(out.read_text())
    assert data["rows"] == [row]
    assert data["command"] == ["python", "-m", "tuning.measure", "--horizons", "0.5", "--batches", "4",
                               "--no-checkpoint", "--out", str(out)]
    assert data["arguments"]["no_checkpoint"] is True and data["arguments"]["horizons"] == [0.5]
    assert data["versions"] == io.versions() and data["versions"]["jax"]
    table = capsys.readouterr().out
    assert "| 0.5 | 5000 | 4 | reverse (no ckpt) | 100 | 20 | 2.5 | 0.5 | 5 | 15.0 | 1800 |" in table


def test_measure_runs_each_point_in_a_subprocess_with_its_arguments(monkeypatch):
    """The subprocess's code calls measure_point with (horizon, batch, mode, checkpoint, block,
    repeats); a point whose process fails is an error even if it printed a row."""
    import contextlib
    import io as _io

    got = []
    monkeypatch.setattr(tm, "measure_point", lambda *a: (got.append(a), {"args": list(a)})[1])
    status, err = [0], ["boom"]

    def run(cmd, **kw):
        buf = _io.StringIO()
        with contextlib.redirect_stdout(buf):
            exec(cmd[2], {})
        return types.SimpleNamespace(returncode=status[0], stdout=buf.getvalue(), stderr=err[0])

    monkeypatch.setattr(tm.subprocess, "run", run)
    rows = tm.measure([0.5, 1.0], [4], modes=("forward",), checkpoint=False, block=100, repeats=3)
    assert got == [(0.5, 4, "forward", False, 100, 3), (1.0, 4, "forward", False, 100, 3)]
    assert rows == [{"args": list(a)} for a in got]
    status[0] = 1
    with pytest.raises(RuntimeError, match=r"measure_point\(0.5, 4, reverse\) failed:\nboom"):
        tm.measure([0.5], [4])
    # a long traceback: its last 2000 characters, where the reason is
    err[0] = "x" * 5000 + "the reason"
    with pytest.raises(RuntimeError) as e:
        tm.measure([0.5], [4])
    assert str(e.value).endswith("x" * 1990 + "the reason") and "x" * 1991 not in str(e.value)


def test_measure_main_passes_modes_block_and_repeats(monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(tm, "measure", lambda *a, log=None: (seen.append(a), [])[1])
    assert tm.main(["--horizons", "0.2", "--modes", "forward", "--block", "50", "--repeats", "5"]) == 0
    assert seen == [([0.2], [2], ["forward"], True, 50, 5)]
    assert tm.main([]) == 0  # the defaults: the module docstring's horizons, batch 2, 2 repeats
    assert seen[1] == ([0.1, 0.5, 1.0, 2.0], [2], ["reverse"], True, None, 2)


def test_measure_point_ratio_is_gradient_over_forward(monkeypatch):
    """measure_point on a scripted problem and clock: the ratio is the gradient's median time
    over the forward pass's, the objective's start-up window the first half of the horizon."""
    import jax

    import tuning.problem

    made = {}

    class Prob:
        block = 7

        def per_realization_grad(self):
            return lambda theta, params, keys, refs: jax.tree_util.tree_map(lambda x: 2 * x, theta)

        def forward_fn(self):
            return lambda *a: clock.tick(next(fwd_times))

    class Clock:
        now, step = 0.0, None

        def perf_counter(self):
            return self.now

        def tick(self, d):
            self.now += d
            return 0.0

    clock = Clock()

    def make_problem(cfg, controller, space, spec, **kw):
        made.update(spec=spec, n_steps=cfg.n_steps, **kw)
        return Prob()

    monkeypatch.setattr(tuning.problem, "make_problem", make_problem)
    monkeypatch.setattr(tm.time, "perf_counter", clock.perf_counter)
    real_ready = jax.block_until_ready

    # scripted durations whose median is neither their mean, first, last, min nor max
    grad_times = iter([5.0, 1.0, 9.0, 8.0, 3.0])
    fwd_times = iter([100.0, 1.0, 3.0, 2.0, 7.0, 0.5])  # the first call warms up, not timed

    def ready(x):  # a gradient is a dict of arrays; the forward's tick happened in its call
        if isinstance(x, dict):
            clock.tick(next(grad_times))
        return real_ready(x)

    monkeypatch.setattr(jax, "block_until_ready", ready)
    row = tm.measure_point(0.01, 1, mode="reverse", checkpoint=False, block=7, repeats=5)
    assert (row["gradient_s"], row["forward_s"], row["ratio"]) == (5.0, 2.0, 2.5)
    assert made["spec"].n_startup == made["n_steps"] // 2 == 50
    assert (made["block"], made["checkpoint"], made["grad_mode"]) == (7, False, "reverse")
    assert (row["steps"], row["batch"], row["block"], row["checkpoint"]) == (100, 1, 7, False)


def test_measure_point_reports_the_problems_block_xla_buffers_and_peak_rss(monkeypatch):
    """With block=None the row gives the block the problem picked; XLA's bytes are the
    compiled gradient's temporaries + arguments + outputs; the peak RSS is in bytes
    (getrusage's ru_maxrss is in KiB on Linux); a row without XLA's account prints '-'."""
    import resource

    import jax

    import tuning.problem

    shapes = []

    def grad(theta, params, keys, refs):
        shapes.append(jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                             (theta, params, keys, refs)))
        return jax.tree_util.tree_map(lambda x: 2 * x, theta)

    class Prob:
        block = 13

        def per_realization_grad(self):
            return grad

        def forward_fn(self):
            return lambda *a: 0.0

    made = {}
    monkeypatch.setattr(tuning.problem, "make_problem",
                        lambda cfg, controller, space, spec, **kw: (made.update(kw, controller=controller,
                                                                                 space=space), Prob())[1])
    real_ready, readied = jax.block_until_ready, []
    monkeypatch.setattr(jax, "block_until_ready", lambda x: (readied.append(type(x).__name__), real_ready(x))[1])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    row = tm.measure_point(0.01, 1, block=None, repeats=1)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    assert made["block"] is None and row["block"] == 13
    # C1's gains, a batch of the size asked for, and repeats=1: one timed gradient, one warm-up
    # and one timed forward pass
    want = make_space(hj.default_config(), "C1")  # C2's k3 differs
    assert made["controller"] == "C1" and all(np.array_equal(made["space"].init[k], want.init[k]) for k in want.keys)
    assert shapes[0][2].shape[0] == 1 and readied == ["dict", "float", "float"]
    assert before <= row["peak_rss_bytes"] <= after
    ma = jax.jit(grad).lower(*shapes[0]).compile().memory_analysis()
    if ma is not None:
        assert ma.output_size_in_bytes > 0 and ma.argument_size_in_bytes > 0
        assert row["xla_gradient_bytes"] == (ma.temp_size_in_bytes + ma.argument_size_in_bytes
                                             + ma.output_size_in_bytes)
    line = tm.format_table([dict(row, xla_gradient_bytes=None)], header=False)
    assert line.split(" | ")[-2] == "-"


def test_measure_logs_each_row_as_one_table_line_without_the_header(monkeypatch):
    row = {"horizon_s": 0.5, "steps": 5000, "batch": 4, "mode": "reverse", "checkpoint": True, "block": 100,
           "compile_s": 20.0, "gradient_s": 2.5, "forward_s": 0.5, "ratio": 5.0, "xla_gradient_bytes": None,
           "peak_rss_bytes": 1_800_000_000}
    monkeypatch.setattr(tm.subprocess, "run", lambda cmd, **kw: types.SimpleNamespace(
        returncode=0, stdout="ROW " + json.dumps(dict(row, batch=99)) + "\nnoise\nROW " + json.dumps(row) + "\n",
        stderr=""))  # the row is the last ROW line (the subprocess's code prints it last)
    logged = []
    assert tm.measure([0.5, 1.0], [4], log=logged.append) == [row, row]
    assert logged == [tm.format_table([row], header=False)] * 2
    assert logged[0].count("\n") == 0 and logged[0].startswith("| 0.5 | 5000 |")


def test_measure_runs_modes_then_batches_then_horizons_each_with_its_timeout(monkeypatch):
    got, timeouts = [], []
    monkeypatch.setattr(tm, "measure_point", lambda *a: (got.append(a[:3]), {})[1])

    def run(cmd, timeout=None, **kw):
        import contextlib
        import io as _io
        timeouts.append(timeout)
        buf = _io.StringIO()
        with contextlib.redirect_stdout(buf):
            exec(cmd[2], {})
        return types.SimpleNamespace(returncode=0, stdout=buf.getvalue(), stderr="")

    monkeypatch.setattr(tm.subprocess, "run", run)
    tm.measure([0.5, 1.0], [2, 4], modes=("reverse", "forward"), timeout=77)
    assert got == [(h, b, m) for m in ("reverse", "forward") for b in (2, 4) for h in (0.5, 1.0)]
    assert timeouts == [77] * 8


def test_the_table_header_has_a_separator_and_a_cell_per_column(monkeypatch, capsys):
    monkeypatch.setattr(tm, "measure", lambda *a, log=None: [])
    assert tm.main(["--horizons", "0.2"]) == 0
    head, sep = capsys.readouterr().out.splitlines()[:2]
    assert head.count("|") == sep.count("|") == 12 and set(sep) == {"|", "-"}


def test_the_table_rounds_each_column_to_its_own_digits_and_units():
    """Under each header its own cell: the horizon as %g (2, not 2.0), the compile time in
    whole seconds, the times and their ratio to 3 significant digits, XLA's buffers to 0.1 MB
    and the peak RSS in whole MB (1e6 bytes)."""
    row = {"horizon_s": 2.0, "steps": 20000, "batch": 2, "mode": "forward", "checkpoint": True, "block": 250,
           "compile_s": 31.6, "gradient_s": 1.23456, "forward_s": 0.270271, "ratio": 4.56789,
           "xla_gradient_bytes": 123_456_789, "peak_rss_bytes": 2_345_678_901}
    head, sep, line = tm.format_table([row]).splitlines()
    cells = dict(zip(head.split(" | "), line.split(" | ")))
    assert cells == {"| horizon [s]": "| 2", "steps": "20000", "batch": "2", "mode": "forward", "block": "250",
                     "compile [s]": "32", "gradient [s]": "1.23", "forward [s]": "0.27", "gradient / forward": "4.57",
                     "XLA buffers [MB]": "123.5", "peak RSS [MB] |": "2346 |"}


def test_the_peak_rss_and_xla_bytes_are_the_gradients(monkeypatch):
    """The peak RSS is read once the gradient has run, before the forward pass compiles and
    runs (its memory is not the gradient's); without XLA's account (memory_analysis() None)
    the row holds None (the table's '-'), not 0 bytes."""
    import resource

    import jax

    import tuning.problem

    rss = [1000]  # KiB

    class Prob:
        block = 5

        def per_realization_grad(self):
            def grad(theta, params, keys, refs):
                rss[0] = 2000  # the gradient's peak
                return theta
            return grad

        def forward_fn(self):
            def fwd(*a):
                rss[0] = 7000  # the forward pass's: not the gradient's
                return 0.0
            return fwd

    monkeypatch.setattr(tuning.problem, "make_problem", lambda *a, **kw: Prob())
    monkeypatch.setattr(resource, "getrusage", lambda who: types.SimpleNamespace(ru_maxrss=rss[0]))
    monkeypatch.setattr(jax.stages.Compiled, "memory_analysis", lambda self: None)
    row = tm.measure_point(0.01, 1, repeats=1)
    assert row["peak_rss_bytes"] == 2000 * 1024 and row["xla_gradient_bytes"] is None
    assert tm.format_table([row], header=False).split(" | ")[-2] == "-"
