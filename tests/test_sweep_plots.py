"""Sweep plots: what they draw is the sweep's data; the files are reproducible bytes."""
import dataclasses

import numpy as np
import pytest

from hydrojax import sweep_plots as sp
from hydrojax import sweep_summary as ss


class _Dist:
    name = "test"


def _result(n=12):
    rng = np.random.default_rng(0)
    params = {"beta": rng.uniform(1e9, 2e9, n), "Bv": rng.uniform(0.5, 2, (n, 2))}
    metrics, finite = {}, {}
    for i, c in enumerate(("C1", "C2")):
        m = {k: rng.lognormal(-6 + i, 1, (n, 2)) if k in ss.JOINT_METRICS else rng.uniform(1e5, 2e7, n)
             for k in ss.METRICS}
        f = np.ones(n, bool)
        f[3 + i] = False
        for k in m:
            m[k][~f] = np.nan
        metrics[c], finite[c] = m, f
    summary = ss.summaries(("C1", "C2"), params, metrics, finite)
    return ss.SweepResult(controllers=("C1", "C2"), n=n, seed=0, params=params, metrics=metrics, finite=finite,
                          fail_reason={}, fail_time={}, summary=summary, traces=None, config=None,
                          distribution=_Dist(), out=None)


def test_cdf_draws_the_sorted_healthy_values_of_each_controller():
    res = _result()
    fig = sp.plot_cdf(res)
    axes = fig.get_axes()
    assert len(axes) == 2
    for j, ax in enumerate(axes):
        lines = ax.get_lines()
        assert len(lines) == 2
        for c, line in zip(res.controllers, lines):
            want = np.sort(res.metrics[c]["rms_e1_late"][res.finite[c], j])
            x, y = line.get_data()
            np.testing.assert_array_equal(x[1:], want)
            np.testing.assert_allclose(y[-1], 1.0)
        assert ax.get_xscale() == "log"  # the values span more than a decade


def test_log_axes_only_over_a_decade():
    res = _result()
    for c in res.controllers:
        m = res.metrics[c]["rms_e1_late"]
        m[res.finite[c]] = 1e-3 * (1 + 0.5 * np.abs(np.sin(np.arange(m[res.finite[c]].size))).reshape(-1, 2))
    assert all(ax.get_xscale() == "linear" for ax in sp.plot_cdf(res).get_axes())
    assert all(ax.get_yscale() == "linear" for ax in sp.plot_sensitivity(res).get_axes() if ax.axison)
    panels = [ax for ax in sp.plot_sensitivity(_result()).get_axes() if ax.axison]
    assert all(ax.get_yscale() == "log" for ax in panels)
    for ax in panels:  # minor ticks at 2 and 5 times each power of ten, none between
        ax.figure.draw_without_rendering()
        lo, hi = ax.get_ylim()
        minor = np.asarray(ax.yaxis.get_minorticklocs())
        mantissa = np.round(minor / 10.0 ** np.floor(np.log10(minor)), 6)
        assert minor.size and set(mantissa) <= {2.0, 5.0} and np.log10(hi / lo) > 1
        assert ax.xaxis.get_offset_text().get_fontsize() == 7  # as the tick labels, not 10 pt


def test_sensitivity_has_a_panel_per_perturbed_column():
    fig = sp.plot_sensitivity(_result())
    titles = [ax.get_title() for ax in fig.get_axes() if ax.axison]
    assert [t.split()[0] for t in titles] == ["beta", "Bv_1", "Bv_2"]
    assert len(fig.get_axes()) == 3  # one row of three: no blank row below


@pytest.mark.parametrize("panels", [1, 7, 22])
def test_sensitivity_text_stays_inside_the_figure_and_clear_of_other_panels(panels):
    """The fixed margins hold what tight_layout would have made room for: no panel's labels
    reach another panel or the legend, and nothing leaves the figure, at one panel, at two
    rows and at the robustness distribution's 22 (six rows: a suptitle placed as a share of
    the figure's height comes down onto the first row's titles there)."""
    res = _result()
    rng = np.random.default_rng(1)
    params = {"beta": res.params["beta"]} if panels == 1 else {
        **res.params, "JL": rng.uniform(5, 25, (res.n, 2)), "kq": rng.uniform(0.9, 1.1, (res.n, 2))}
    for i in range(panels - 7 if panels > 7 else 0):
        params[f"Fc{i}"] = rng.uniform(1, 2, res.n)
    res = dataclasses.replace(res, params=params, summary=ss.summaries(res.controllers, params, res.metrics,
                                                                      res.finite))
    fig = sp.plot_sensitivity(res)
    r = fig.canvas.get_renderer()
    fig.draw_without_rendering()
    boxes = [ax.get_tightbbox(r) for ax in fig.get_axes() if ax.axison]
    assert len(boxes) == panels
    boxes += [fig.legends[0].get_window_extent(r)]
    W, H = fig.bbox.width, fig.bbox.height
    for i, a in enumerate(boxes):
        assert a.x0 >= 0 and a.y0 >= 0 and a.x1 <= W and a.y1 <= H, (i, a)
        for b in boxes[i + 1:]:
            assert not a.overlaps(b), (a, b)
    title = fig._suptitle.get_window_extent(r)
    assert title.y1 <= H and not any(title.overlaps(b) for b in boxes)


def test_write_plots_files_and_same_bytes_twice(tmp_path):
    res = _result()
    a = sp.write_plots(res, tmp_path / "a")
    b = sp.write_plots(res, tmp_path / "b")
    assert [p.name for p in a] == ["cdf_rms_e1_late.png", "paired_rms_e1_late.png"] + [
        f"sensitivity_{m}.png" for m in ss.METRICS]
    one = dataclasses.replace(res, controllers=("C1",))  # nothing to pair
    assert "paired_rms_e1_late.png" not in [p.name for p in sp.write_plots(one, tmp_path / "c")]
    for pa, pb in zip(a, b):
        assert pa.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and pa.read_bytes() == pb.read_bytes()
    png = a[0].read_bytes()  # the CDF's 8.4 x 3.4 inches at 110 dpi
    assert (int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")) == (924, 374)


def test_cdf_legend_gives_each_controller_its_own_failure_rate():
    res = _result()
    res.summary["C2"]["failure_rate"] = 0.5
    for ax in sp.plot_cdf(res).get_axes():
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["C1 (fail 8.3%)", "C2 (fail 50.0%)"]


def test_sensitivity_titles_give_the_rho_of_the_plotted_metric():
    res = _result()
    for m in ("p_min", "max_abs_tau"):
        titles = [ax.get_title() for ax in sp.plot_sensitivity(res, m).get_axes() if ax.axison]
        sens = res.summary["C1"]["sensitivity"][m]
        assert titles == [f"{k}  rho(C1) = {ss.fmt(sens[k], 2)}" for k in ("beta", "Bv_1", "Bv_2")]
        assert sens != res.summary["C1"]["sensitivity"]["rms_e1_late"]  # (not trivially)


def test_worst_trajectory_draws_each_controllers_own_worst_trace():
    res = _result()
    rng = np.random.default_rng(1)
    tr = {}
    for c, idx in (("C1", [5, 0]), ("C2", [7, 11])):
        tr[f"{c}_index"] = np.asarray(idx)
        tr[f"{c}_role"] = np.asarray(["median", "worst"])  # the worst is not always the first
        tr[f"{c}_t"] = np.tile(np.linspace(0, 1, 6), (2, 1))
        for f in ("e1", "usat", "Pa", "Pb"):
            tr[f"{c}_{f}"] = rng.normal(size=(2, 6, 2))
        tr[f"{c}_fail_time"] = np.array([np.nan, np.nan])
    fig = sp.plot_worst(dataclasses.replace(res, traces=tr))
    axes = np.asarray(fig.get_axes()).reshape(3, 2)
    for k, (c, i) in enumerate((("C1", 0), ("C2", 11))):
        assert axes[0, k].get_title() == f"{c}: worst realization {i}"
        for row, f, shown in ((0, "e1", np.abs), (1, "usat", np.asarray)):  # |e1| on a log axis
            for j, line in enumerate(axes[row, k].get_lines()):
                np.testing.assert_array_equal(line.get_ydata(), shown(tr[f"{c}_{f}"][1][:, j]))
        assert (axes[0, k].get_yscale(), axes[1, k].get_yscale()) == ("log", "linear")
        np.testing.assert_array_equal(axes[2, k].get_lines()[1].get_ydata(), tr[f"{c}_Pb"][1][:, 0] / 1e6)


def test_paired_plot_draws_each_controller_against_the_first_on_the_common_realizations():
    """One point per realization neither controller failed (C1 fails 3, C2 fails 4): x is
    C1's value, y C2's, per joint; the diagonal spans the points; the legend gives C2's
    share below C1 from summary.json's paired entry."""
    res = _result()
    fig = sp.plot_paired(res)
    axes = fig.get_axes()
    assert len(axes) == 2
    common = res.finite["C1"] & res.finite["C2"]
    assert common.sum() == 10
    for j, ax in enumerate(axes):
        pts = ax.collections[0].get_offsets()
        np.testing.assert_array_equal(pts[:, 0], res.metrics["C1"]["rms_e1_late"][common, j])
        np.testing.assert_array_equal(pts[:, 1], res.metrics["C2"]["rms_e1_late"][common, j])
        (diag,) = ax.get_lines()
        x, y = diag.get_data()
        np.testing.assert_array_equal(x, y)
        assert (x[0], x[-1]) == (pts.min(), pts.max())  # across this panel's points
        share = res.summary["C2"]["paired"]["rms_e1_late"]["lower_share"][j]
        assert ax.get_legend().get_texts()[0].get_text() == f"C2 (below C1 on {100 * share:.3g} %)"
        assert 0 < share < 1
        assert ax.get_xscale() == ax.get_yscale() == "log"


def _record_scatter(monkeypatch):
    """Every Axes.scatter call of a plot: (axes, x, y, kwargs), in order."""
    from matplotlib.axes import Axes
    calls, orig = [], Axes.scatter

    def scatter(self, x, y, *a, **kw):
        calls.append((self, np.asarray(x), np.asarray(y), kw))
        return orig(self, x, y, *a, **kw)
    monkeypatch.setattr(Axes, "scatter", scatter)
    return calls


def test_cdf_steps_up_from_zero_at_the_smallest_value_and_names_each_joint():
    res = _result()
    for j, ax in enumerate(sp.plot_cdf(res).get_axes()):
        assert ax.get_xlabel() == f"rms_e1_late, joint {j + 1} [{ss.UNITS['rms_e1_late']}]"
        for c, line in zip(res.controllers, ax.get_lines()):
            want = np.sort(res.metrics[c]["rms_e1_late"][res.finite[c], j])
            x, y = line.get_data()
            assert x[0] == want[0] and y[0] == 0.0  # (not x = 0: off a log axis)
            np.testing.assert_allclose(y[1:], np.arange(1, want.size + 1) / want.size)
            assert line.get_drawstyle() == "steps-post"  # up at each value, not before it
        assert ax.get_ylabel() == "fraction of healthy realizations"


def test_log_axis_needs_every_controllers_healthy_values_positive_and_spanning_a_decade():
    res = _result()
    for c in res.controllers:  # C1 within a factor 1.5, C2 over two decades: log (C2's span)
        m = res.metrics[c]["rms_e1_late"]
        ok = res.finite[c]
        m[ok] = (1e-3 if c == "C1" else 1e-4) * np.linspace(1, 1.5 if c == "C1" else 100, 2 * ok.sum()).reshape(-1, 2)
    assert all(ax.get_xscale() == "log" for ax in sp.plot_cdf(res).get_axes())
    res.metrics["C1"]["rms_e1_late"][0, 0] = 0.0  # one healthy 0: no log axis
    assert all(ax.get_xscale() == "linear" for ax in sp.plot_cdf(res).get_axes())
    assert all(ax.get_yscale() == "linear" for ax in sp.plot_sensitivity(res).get_axes() if ax.axison)


def test_sensitivity_scatters_each_controller_and_joint_against_its_own_column(monkeypatch):
    """Panel beta, Bv_1, Bv_2: per controller (colour C0, C1) joint 1 ("o") and joint 2 ("x")
    at the healthy realizations, then its failed ones ("v") at the largest healthy value of any controller."""
    calls = _record_scatter(monkeypatch)
    res = _result()
    fig = sp.plot_sensitivity(res, "rms_e1_late")
    panels = [ax for ax in fig.get_axes() if ax.axison]
    cols = {"beta": res.params["beta"], "Bv_1": res.params["Bv"][:, 0], "Bv_2": res.params["Bv"][:, 1]}
    assert len(calls) == 3 * 2 * 3
    for p, (name, px) in enumerate(cols.items()):
        mine = [cl for cl in calls if cl[0] is panels[p]]
        assert len(mine) == 6
        for ci, c in enumerate(res.controllers):
            ok = res.finite[c]
            y = res.metrics[c]["rms_e1_late"]
            for j in range(2):
                _, x_, y_, kw = mine[3 * ci + j]
                np.testing.assert_array_equal(x_, px[ok])
                np.testing.assert_array_equal(y_, y[ok, j])
                assert (kw["marker"], kw["color"], kw["label"]) == (("o", "x")[j], f"C{ci}", f"{c} j{j + 1}")
            _, x_, y_, kw = mine[3 * ci + 2]
            np.testing.assert_array_equal(x_, px[~ok])
            top = max(np.max(res.metrics[o]["rms_e1_late"][res.finite[o]]) for o in res.controllers)
            assert top == np.max(res.metrics["C2"]["rms_e1_late"][res.finite["C2"]])  # C1's are below it
            np.testing.assert_array_equal(y_, [top])
            assert kw["marker"] == "v" and kw["label"] == ("failed" if ci == 0 else None)


def test_write_plots_draws_each_file_from_its_own_metric(monkeypatch, tmp_path):
    res = _result()
    seen = []
    for name in ("plot_cdf", "plot_paired", "plot_sensitivity"):
        orig = getattr(sp, name)
        monkeypatch.setattr(sp, name, lambda r, m, _o=orig, _n=name: seen.append((_n, m)) or _o(r, m))
    monkeypatch.setattr(sp, "save_figure", lambda fig, path, dpi: path)  # (no PNG to render)
    sp.write_plots(res, tmp_path)
    assert seen == [("plot_cdf", "rms_e1_late"), ("plot_paired", "rms_e1_late")] + [
        ("plot_sensitivity", m) for m in ss.METRICS]
    names = [p.name for p in sp.write_plots(dataclasses.replace(res, traces=_traces(res)), tmp_path)]
    assert names[-1] == "worst_trajectory.png" and names.count("worst_trajectory.png") == 1  # with traces, last


def _traces(res, fail_time=(np.nan, np.nan)):
    """Traces of a median and a worst realization (5, 9) per controller."""
    rng = np.random.default_rng(5)
    tr = {}
    for c in res.controllers:
        tr[f"{c}_index"] = np.asarray([5, 9])
        tr[f"{c}_role"] = np.asarray(["median", "worst"])
        tr[f"{c}_t"] = np.tile(np.linspace(0, 1, 6), (2, 1))
        for f in ("e1", "usat", "Pa", "Pb"):
            tr[f"{c}_{f}"] = rng.normal(size=(2, 6, 2))
        tr[f"{c}_fail_time"] = np.asarray(fail_time, float)
    return tr


def test_worst_trajectory_takes_time_pressures_and_failure_time_from_the_worst_row():
    res = _result()
    rng = np.random.default_rng(2)
    tr = {}
    for c in res.controllers:
        tr[f"{c}_index"] = np.asarray([5, 9])
        tr[f"{c}_role"] = np.asarray(["median", "worst"])
        tr[f"{c}_t"] = np.stack([np.linspace(0, 1, 6), np.linspace(0, 0.5, 6)])  # the worst failed at 0.5 s
        for f in ("e1", "usat", "Pa", "Pb"):
            tr[f"{c}_{f}"] = rng.normal(size=(2, 6, 2))
        tr[f"{c}_fail_time"] = np.array([np.nan, 0.5])
    axes = np.asarray(sp.plot_worst(dataclasses.replace(res, traces=tr)).get_axes()).reshape(3, 2)
    for k, c in enumerate(res.controllers):
        assert axes[0, k].get_title() == f"{c}: worst realization 9, failed at t = 0.5 s"
        for row in range(3):
            for line in axes[row, k].get_lines():
                np.testing.assert_array_equal(line.get_xdata(), tr[f"{c}_t"][1])
        pa1, pb1, pa2, pb2 = axes[2, k].get_lines()
        for j, (pa, pb) in enumerate(((pa1, pb1), (pa2, pb2))):
            np.testing.assert_array_equal(pa.get_ydata(), tr[f"{c}_Pa"][1][:, j] / 1e6)
            np.testing.assert_array_equal(pb.get_ydata(), tr[f"{c}_Pb"][1][:, j] / 1e6)
            assert (pa.get_label(), pb.get_label()) == (f"Pa{j + 1}", f"Pb{j + 1}")
            assert (pa.get_linestyle(), pb.get_linestyle()) == ("-", "--")  # Pb dashed, told apart from Pa


def test_paired_plot_axis_labels_name_the_reference_and_the_joint():
    res = _result()
    for j, ax in enumerate(sp.plot_paired(res).get_axes()):
        unit = ss.UNITS["rms_e1_late"]
        assert ax.get_xlabel() == f"C1: rms_e1_late, joint {j + 1} [{unit}]"
        assert ax.get_ylabel() == f"other controller: rms_e1_late, joint {j + 1} [{unit}]"
        assert ax.get_xscale() == "log"  # a grid at the minor ticks too: the decades' 2, 3, ... 9
        for axis in (ax.xaxis, ax.yaxis):
            assert all(tick.gridline.get_visible() for tick in axis.get_minor_ticks())


def test_sensitivity_lays_out_four_panels_a_row_and_blanks_the_unused_ones():
    res = _result()
    rng = np.random.default_rng(3)
    params = {**res.params, "Ps": rng.uniform(4e6, 6e6, res.n), "JL": rng.uniform(10, 20, res.n)}
    res = dataclasses.replace(res, params=params,
                              summary=ss.summaries(res.controllers, params, res.metrics, res.finite))
    axes = sp.plot_sensitivity(res).get_axes()
    assert len(axes) == 8 and [ax.axison for ax in axes] == [True] * 5 + [False] * 3
    where = [(ax.get_subplotspec().rowspan.start, ax.get_subplotspec().colspan.start) for ax in axes[:5]]
    assert where == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0)]
    assert [ax.get_title().split()[0] for ax in axes[:5]] == ["beta", "Bv_1", "Bv_2", "Ps", "JL"]
    legend = axes[0].figure.legends[0]  # from the first panel's handles, not a blank one's
    assert [t.get_text() for t in legend.get_texts()] == ["C1 j1", "C1 j2", "failed", "C2 j1", "C2 j2"]


def test_paired_plot_colours_each_controller_as_the_other_plots_do(monkeypatch):
    """C2 is colour C1 in the CDF and the sensitivity panels (controller index): so in the paired plot."""
    calls = _record_scatter(monkeypatch)
    sp.plot_paired(_result())
    assert [kw["color"] for *_, kw in calls] == ["C1", "C1"]  # one panel per joint
    import matplotlib.colors as mc
    for ax in sp.plot_cdf(_result()).get_axes():
        assert [mc.to_hex(line.get_color()) for line in ax.get_lines()] == [mc.to_hex("C0"), mc.to_hex("C1")]


def test_log_axis_needs_more_than_exactly_a_decade():
    res = _result()
    for c in res.controllers:  # healthy values from 0.25 to 2.5: max exactly 10 x min, a linear axis
        ok = res.finite[c]
        res.metrics[c]["rms_e1_late"][ok] = np.linspace(0.25, 2.5, 2 * ok.sum()).reshape(-1, 2)
    assert all(ax.get_xscale() == "linear" for ax in sp.plot_cdf(res).get_axes())
    res.metrics["C2"]["rms_e1_late"][0, 1] = 2.5000001  # just over a decade: log
    assert all(ax.get_xscale() == "log" for ax in sp.plot_cdf(res).get_axes())


def test_cdf_of_a_whole_arm_metric_has_one_panel_its_unit_and_the_distributions_name():
    res = _result()
    (ax,) = sp.plot_cdf(res, "p_min").get_axes()
    assert ax.get_xlabel() == "p_min [Pa]"  # no joint in the label
    for c, line in zip(res.controllers, ax.get_lines()):
        np.testing.assert_array_equal(line.get_xdata()[1:], np.sort(res.metrics[c]["p_min"][res.finite[c]]))
    assert sp.plot_cdf(res, "p_min")._suptitle.get_text() == "CDF of p_min over 12 realizations (test)"
    fig = sp.plot_sensitivity(res, "p_min")
    assert fig._suptitle.get_text() == "p_min [Pa] against each perturbed value"
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["C1", "failed", "C2"]  # no joint either


def test_cdf_with_every_realization_failed_names_each_controllers_failure_rate():
    res = _result()
    res = dataclasses.replace(res, finite={c: np.zeros(res.n, bool) for c in res.controllers})
    res.summary["C1"]["failure_rate"], res.summary["C2"]["failure_rate"] = 1.0, 0.5
    for ax in sp.plot_cdf(res).get_axes():
        assert not ax.get_lines() and ax.get_legend() is None
        assert [t.get_text() for t in ax.texts] == ["no healthy realization\n(C1: fail 100.0%, C2: fail 50.0%)"]


def test_sensitivity_marks_failures_where_a_log_axis_shows_them(monkeypatch):
    """A controller that failed everywhere (metrics nan), and failed realizations whose own
    values are inf or 0: every triangle at the top of the healthy values, on the log axis."""
    calls = _record_scatter(monkeypatch)
    res = _result()
    res.finite["C2"][:] = False
    for v in res.metrics["C2"].values():
        v[...] = np.nan
    res.metrics["C1"]["rms_e1_late"][3] = [np.inf, 0.0]  # C1's failed realization
    top = np.max(res.metrics["C1"]["rms_e1_late"][res.finite["C1"]])
    fig = sp.plot_sensitivity(res, "rms_e1_late")
    assert all(ax.get_yscale() == "log" for ax in fig.get_axes() if ax.axison)
    failed = [(x, y) for _, x, y, kw in calls if kw["marker"] == "v"]
    assert len(failed) == 2 * 3  # per panel: C1's failed one, then all of C2's
    for k, (x, y) in enumerate(failed):
        assert x.size == (1, res.n)[k % 2] and np.all(y == top) and 0 < top < np.inf
    res.finite["C1"][:] = False  # no healthy value anywhere: a linear axis, the triangles at 0
    calls.clear()
    fig = sp.plot_sensitivity(res, "rms_e1_late")
    assert all(ax.get_yscale() == "linear" for ax in fig.get_axes() if ax.axison)
    assert all(np.all(y == 0.0) for _, _, y, kw in calls if kw["marker"] == "v")


def test_a_metric_a_plot_cannot_draw_is_refused_by_name():
    res = _result()
    for plot in (sp.plot_cdf, sp.plot_sensitivity, sp.plot_paired):
        with pytest.raises(ValueError, match=r"metric 'rms_e2': not one of rms_e1, rms_e1_late, "):
            plot(res, "rms_e2")
    with pytest.raises(ValueError, match=r"metric 'p_min': not one of rms_e1, .*, max_abs_tau$"):
        sp.plot_paired(res, "p_min")  # summary.json pairs the per-joint metrics only
    assert len(sp.plot_paired(res, "max_abs_tau").get_axes()) == 2


def _disjoint(res):
    """C1 kept the even realizations, C2 the odd ones: none is common."""
    finite = {"C1": np.arange(res.n) % 2 == 0, "C2": np.arange(res.n) % 2 == 1}
    return dataclasses.replace(res, finite=finite, summary=ss.summaries(res.controllers, res.params, res.metrics,
                                                                        finite))


def test_paired_plot_without_a_common_realization_draws_no_diagonal_and_says_so():
    res = _result()
    for c in res.controllers:  # within a factor 2: linear axes
        res.metrics[c]["rms_e1_late"][...] = np.linspace(1e-3, 2e-3, 2 * res.n).reshape(-1, 2)
    fig = sp.plot_paired(_disjoint(res))
    for ax in fig.get_axes():
        assert not ax.get_lines() and ax.collections[0].get_offsets().shape[0] == 0
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["C2 (below C1 on -)"]
    assert fig._suptitle.get_text().startswith("rms_e1_late per realization against C1's (0 realizations no controller")
    assert sp.plot_paired(_result())._suptitle.get_text().startswith(
        "rms_e1_late per realization against C1's (10 realizations")
    # healthy values over decades (log axes) and no common point: the empty panels stay linear
    # (a log axis of no point made tight_layout raise, and write_plots of such a sweep with it)
    fig = sp.plot_paired(_disjoint(_result()))
    for ax in fig.get_axes():
        assert not ax.collections[0].get_offsets().size and (ax.get_xscale(), ax.get_yscale()) == ("linear", "linear")
    assert {(ax.get_xscale(), ax.get_yscale()) for ax in sp.plot_paired(_result()).get_axes()} == {("log", "log")}


def test_worst_trajectory_without_a_worst_row_shows_the_first_and_only_traced_controllers():
    res = _result()
    rng = np.random.default_rng(4)
    tr = {"C2_index": np.asarray([6, 8]), "C2_role": np.asarray(["median", "best"]),
          "C2_t": np.tile(np.linspace(0, 1, 6), (2, 1)), "C2_fail_time": np.array([np.nan, np.nan])}
    for f in ("e1", "usat", "Pa", "Pb"):
        tr[f"C2_{f}"] = rng.normal(size=(2, 6, 2))
    axes = sp.plot_worst(dataclasses.replace(res, traces=tr)).get_axes()  # C1 kept no trace
    assert len(axes) == 3
    assert axes[0].get_title() == "C2: median realization 6"
    np.testing.assert_array_equal(axes[0].get_lines()[1].get_ydata(), np.abs(tr["C2_e1"][0][:, 1]))


def test_worst_trajectory_labels_its_rows_and_units_and_gives_the_failure_time_to_four_digits():
    res = _result()
    tr = _traces(res, fail_time=(np.nan, 0.123456))
    axes = np.asarray(sp.plot_worst(dataclasses.replace(res, traces=tr)).get_axes()).reshape(3, 2)
    for k, c in enumerate(res.controllers):
        assert axes[0, k].get_title() == f"{c}: worst realization 9, failed at t = 0.1235 s"
        assert [a.get_ylabel() for a in axes[:, k]] == ["|e1| = |q - q_d| [rad]", "usat (applied valve input) [V]",
                                                        "pressure [MPa]"]
        assert [a.get_xlabel() for a in axes[:, k]] == ["", "", "t [s]"]
        for row in (0, 1):
            assert [t.get_text() for t in axes[row, k].get_legend().get_texts()] == ["joint 1", "joint 2"]
    # no trace at all: one blank column, not an error
    axes = sp.plot_worst(res).get_axes()
    assert len(axes) == 3 and not any(a.get_lines() for a in axes)


def test_sensitivity_without_a_perturbed_parameter_says_so():
    (ax,) = sp.plot_sensitivity(dataclasses.replace(_result(), params={})).get_axes()
    assert [t.get_text() for t in ax.texts] == ["no perturbed parameters"] and not ax.collections


def _one_joint(res):
    """The same sweep on a one-joint arm: joint 1's column of every per-joint metric."""
    metrics = {c: {k: (v[:, :1] if k in ss.JOINT_METRICS else v) for k, v in m.items()}
               for c, m in res.metrics.items()}
    return dataclasses.replace(res, metrics=metrics,
                               summary=ss.summaries(res.controllers, res.params, metrics, res.finite))


def test_paired_and_cdf_plots_of_a_one_joint_arm_name_no_joint():
    res = _one_joint(_result())
    unit = ss.UNITS["rms_e1_late"]
    (ax,) = sp.plot_paired(res).get_axes()
    assert ax.get_xlabel() == f"C1: rms_e1_late [{unit}]"
    assert ax.get_ylabel() == f"other controller: rms_e1_late [{unit}]"
    common = res.finite["C1"] & res.finite["C2"]
    np.testing.assert_array_equal(ax.collections[0].get_offsets()[:, 1], res.metrics["C2"]["rms_e1_late"][common, 0])
    (ax,) = sp.plot_cdf(res).get_axes()
    assert ax.get_xlabel() == f"rms_e1_late [{unit}]"


def test_paired_diagonal_spans_every_other_controllers_points():
    """Three controllers: C2 and C3 against C1 in colours C1 and C2; the diagonal from the
    smallest to the largest value of the three (here C3's largest, beyond C1's and C2's)."""
    import matplotlib.colors as mc
    res = _result()
    cs = ("C1", "C2", "C3")
    metrics = dict(res.metrics, C3={k: 100.0 * v for k, v in res.metrics["C1"].items()})
    finite = dict(res.finite, C3=res.finite["C1"])
    res = dataclasses.replace(res, controllers=cs, metrics=metrics, finite=finite,
                              summary=ss.summaries(cs, res.params, metrics, finite))
    common = res.finite["C1"] & res.finite["C2"]
    for j, ax in enumerate(sp.plot_paired(res).get_axes()):
        assert [np.asarray(col.get_offsets())[:, 1].tolist() for col in ax.collections] == [
            metrics[c]["rms_e1_late"][common, j].tolist() for c in ("C2", "C3")]
        assert [col.get_facecolor()[0][:3].tolist() for col in ax.collections] == [
            list(mc.to_rgb(f"C{k}")) for k in (1, 2)]
        drawn = np.concatenate([metrics[c]["rms_e1_late"][common, j] for c in cs])
        (diag,) = ax.get_lines()
        assert list(diag.get_xdata()) == list(diag.get_ydata()) == [drawn.min(), drawn.max()]
        assert drawn.max() == metrics["C3"]["rms_e1_late"][common, j].max()


def test_sensitivity_legend_names_the_failed_markers_when_only_a_later_controller_failed():
    """The triangles were labelled for the first controller only: with no failure there, the
    legend had no 'failed' entry. Now the first failed series of a panel carries it, once."""
    res = _result()
    finite = {"C1": np.ones(res.n, bool), "C2": res.finite["C2"]}  # C1 healthy everywhere, C2 failed one
    metrics = dict(res.metrics, C1={k: np.nan_to_num(v, nan=1e-3) for k, v in res.metrics["C1"].items()})
    res = dataclasses.replace(res, finite=finite, metrics=metrics,
                              summary=ss.summaries(res.controllers, res.params, metrics, finite))
    fig = sp.plot_sensitivity(res)
    assert [t.get_text() for t in fig.legends[0].get_texts()].count("failed") == 1
    # both controllers failed one (_result's C1 and C2): still one entry
    assert [t.get_text() for t in sp.plot_sensitivity(_result()).legends[0].get_texts()].count("failed") == 1
