"""The plots of a sweep: CDF per controller, sensitivity scatter, worst trajectory,
and, with several controllers, each against the first realization by realization.

Each ``plot_*`` returns a ``matplotlib.figure.Figure`` on its own Agg canvas
(no pyplot: no backend switch, no open-figure list; a notebook still shows
it inline); ``write_plots`` writes them all into a sweep's DIR.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.ticker import LogLocator

from .plots import new_figure, panel_figure, save_figure
from .sweep_summary import JOINT_METRICS, METRICS, UNITS, SweepResult, columns, fmt, healthy_under_all

__all__ = ["plot_cdf", "plot_sensitivity", "plot_worst", "plot_paired", "write_plots"]

DPI = 110


def _metric(metric: str, allowed=METRICS) -> None:
    """Refuse a metric the plot cannot draw, naming the ones it can (not a bare KeyError)."""
    if metric not in allowed:
        raise ValueError(f"metric {metric!r}: not one of {', '.join(allowed)}")


def _healthy(res: SweepResult, metric: str) -> np.ndarray:
    """Every healthy value of the metric, all controllers and joints, flat."""
    return np.concatenate([np.ravel(np.asarray(res.metrics[c][metric])[np.asarray(res.finite[c], bool)])
                           for c in res.controllers])


def _log_scale(healthy: np.ndarray) -> bool:
    """A log axis only when the healthy values (``_healthy``) are positive and span a decade."""
    return bool(healthy.size and np.all(healthy > 0) and healthy.max() > 10 * healthy.min())


def plot_cdf(res: SweepResult, metric: str = "rms_e1_late"):
    """Empirical CDF of a metric per controller (healthy realizations), one panel per joint."""
    _metric(metric)
    y0 = np.asarray(res.metrics[res.controllers[0]][metric])
    nj = y0.shape[1] if y0.ndim > 1 else 1
    fig, axes = new_figure(1, nj, figsize=(4.2 * nj, 3.4))
    log = _log_scale(_healthy(res, metric))
    for j in range(nj):
        ax = axes[0, j]
        for c in res.controllers:
            y = np.asarray(res.metrics[c][metric])[np.asarray(res.finite[c], bool)]
            y = y[:, j] if y.ndim > 1 else y
            if y.size:
                ys = np.sort(y)
                ax.step(np.r_[ys[0], ys], np.r_[0.0, np.arange(1, ys.size + 1) / ys.size], where="post",
                        label=f"{c} (fail {res.summary[c]['failure_rate']:.1%})")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(f"{metric}" + (f", joint {j + 1}" if nj > 1 else "") + f" [{UNITS.get(metric, '')}]")
        ax.set_ylabel("fraction of healthy realizations")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        else:  # every realization failed: nothing to draw, nor to label
            ax.text(0.5, 0.5, "no healthy realization\n(" + ", ".join(
                f"{c}: fail {res.summary[c]['failure_rate']:.1%}" for c in res.controllers) + ")",
                    ha="center", va="center", transform=ax.transAxes, fontsize=8)
    fig.suptitle(f"CDF of {metric} over {res.n} realizations ({res.distribution.name})", fontsize=10)
    fig.tight_layout()
    return fig


def plot_sensitivity(res: SweepResult, metric: str = "rms_e1_late"):
    """The metric against every perturbed value (one panel each), per controller (colour) and joint
    (marker); the failed realizations as black triangles at the largest healthy value."""
    _metric(metric)
    cols = []
    for k, v in res.params.items():
        cols += columns(k, np.asarray(v))
    if not cols:
        fig, axes = new_figure(1, 1, figsize=(4, 2))
        axes[0, 0].text(0.5, 0.5, "no perturbed parameters", ha="center")
        return fig
    ncol = min(4, len(cols))
    nrow = -(-len(cols) // ncol)
    # room for 7-pt tick labels (log ones included), an 8-pt title per panel, the 10-pt
    # suptitle, the legend on the right and a linear axis's offset text ("1e9") below it
    margins = dict(left=0.55, right=1.0, bottom=0.45, top=0.6, wgap=0.5, hgap=0.65)
    fig, axes = panel_figure(nrow, ncol, panel=(2.5, 1.9), **margins)
    markers = ("o", "x", "^", "s")
    healthy = _healthy(res, metric)
    log = _log_scale(healthy)
    # failed realizations are marked at the top of the healthy values (every controller's):
    # a failed one's own value may be inf, or 0, which a log axis cannot show
    top = float(healthy.max()) if healthy.size else 0.0
    for a, (pname, px) in enumerate(cols):
        ax = axes[a // ncol, a % ncol]
        failed_labelled = False  # one legend entry for the triangles, whichever controller failed first
        for ci, c in enumerate(res.controllers):
            ok = np.asarray(res.finite[c], bool)
            y = np.asarray(res.metrics[c][metric])
            ys = [y[:, j] for j in range(y.shape[1])] if y.ndim > 1 else [y]
            for j, yj in enumerate(ys):
                ax.scatter(px[ok], yj[ok], s=6, alpha=0.5, marker=markers[j % 4], color=f"C{ci}",
                           label=f"{c}" + (f" j{j + 1}" if len(ys) > 1 else ""))
            if np.any(~ok):
                ax.scatter(px[~ok], np.full(np.sum(~ok), top),
                           s=14, marker="v", color="k", label=None if failed_labelled else "failed")
                failed_labelled = True
        rho = res.summary[res.controllers[0]]["sensitivity"][metric].get(pname)
        # y given: matplotlib then skips placing the title above the axis's tick labels, which
        # measures every one of them at each draw; these panels have none on top
        ax.set_title(f"{pname}  rho({res.controllers[0]}) = {fmt(rho, 2)}", fontsize=8, y=1.0)
        ax.tick_params(labelsize=7)
        ax.xaxis.get_offset_text().set_fontsize(7)  # a parameter's scale ("1e9"), as its tick labels
        if log:
            ax.set_yscale("log")
            # minor ticks at 2 and 5 only: eight a decade are a dense comb on a 1.9 in panel
            # spanning decades, and making their ticks took a third of the figure's drawing
            ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    for a in range(len(cols), nrow * ncol):
        axes[a // ncol, a % ncol].axis("off")
    h, lab = axes[0, 0].get_legend_handles_labels()
    if h:  # (matplotlib warns on a legend with nothing to label)
        # beside the first row, below the suptitle, which may be wider than one panel
        fig.legend(h, lab, loc="upper right", bbox_to_anchor=(1, 1 - margins["top"] / fig.get_figheight()),
                   fontsize=7, markerscale=2)
    # 0.1 in from the top, as the margins are in inches: matplotlib's default (2 % of the
    # height down) brings it onto the first row's titles in a figure of six rows or more
    fig.suptitle(f"{metric} [{UNITS.get(metric, '')}] against each perturbed value", fontsize=10,
                 y=1 - 0.1 / fig.get_figheight(), va="top")
    return fig


def plot_paired(res: SweepResult, metric: str = "rms_e1_late"):
    """Each controller after the first against the first, one point per realization that no
    controller failed (summary.json's ``paired`` set), one panel per joint, with the
    diagonal: above it the first controller is the better on that realization. Per-joint
    metrics only (``JOINT_METRICS``: the ones summary.json pairs)."""
    _metric(metric, JOINT_METRICS)
    ref, others = res.controllers[0], res.controllers[1:]
    common = healthy_under_all(res.finite, res.controllers)
    x0 = np.asarray(res.metrics[ref][metric])
    nj = x0.shape[1] if x0.ndim > 1 else 1
    fig, axes = new_figure(1, nj, figsize=(4.2 * nj, 4.0))
    log = _log_scale(_healthy(res, metric))
    for j in range(nj):
        ax = axes[0, j]
        x = x0[common, j] if x0.ndim > 1 else x0[common]
        drawn = [x]
        for ci, c in enumerate(others, start=1):
            y = np.asarray(res.metrics[c][metric])
            y = y[common, j] if y.ndim > 1 else y[common]
            drawn.append(y)
            share = res.summary[c]["paired"][metric]["lower_share"]
            share = share[j] if isinstance(share, list) else share
            below = "-" if share is None else f"{100 * share:.3g} %"
            ax.scatter(x, y, s=8, alpha=0.6, color=f"C{ci}", label=f"{c} (below {ref} on {below})")
        if x.size:  # the diagonal across this panel's points
            lo, hi = np.min(np.concatenate(drawn)), np.max(np.concatenate(drawn))
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="equal")
        if log and x.size:  # a log axis of no point makes tight_layout raise ("cannot be log-scaled")
            ax.set_xscale("log")
            ax.set_yscale("log")
        unit = UNITS.get(metric, "")
        joint = f", joint {j + 1}" if nj > 1 else ""
        ax.set_xlabel(f"{ref}: {metric}{joint} [{unit}]")
        ax.set_ylabel(f"other controller: {metric}{joint} [{unit}]")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"{metric} per realization against {ref}'s ({int(common.sum())} realizations no controller "
                 f"failed; above the line {ref} is better)", fontsize=9)
    fig.tight_layout()
    return fig


def plot_worst(res: SweepResult):
    """Trajectory of each controller's worst realization (|tracking error| on a log axis, valve
    input, pressures)."""
    tr = res.traces or {}
    cs = [c for c in res.controllers if f"{c}_index" in tr]
    fig, axes = new_figure(3, max(1, len(cs)), figsize=(4.6 * max(1, len(cs)), 7.5))
    for k, c in enumerate(cs):
        roles = list(tr[f"{c}_role"])
        r = roles.index("worst") if "worst" in roles else 0
        t = tr[f"{c}_t"][r]
        e1, u, Pa, Pb = (tr[f"{c}_{f}"][r] for f in ("e1", "usat", "Pa", "Pb"))
        i = int(tr[f"{c}_index"][r])
        for j in range(e1.shape[-1]):
            # |e1| on a log axis: the worst realization is the worst late in the run, where its
            # error is 1e-5..1e-2 rad, under a start-up transient of tenths of a radian
            axes[0, k].semilogy(t, np.abs(e1[:, j]), label=f"joint {j + 1}")
            axes[1, k].plot(t, u[:, j], label=f"joint {j + 1}")
            axes[2, k].plot(t, Pa[:, j] / 1e6, label=f"Pa{j + 1}")
            axes[2, k].plot(t, Pb[:, j] / 1e6, "--", label=f"Pb{j + 1}")
        ft = tr[f"{c}_fail_time"][r]
        failed = "" if not np.isfinite(ft) else f", failed at t = {ft:.4g} s"
        axes[0, k].set_title(f"{c}: {roles[r]} realization {i}{failed}", fontsize=9)
        axes[0, k].set_ylabel("|e1| = |q - q_d| [rad]")
        axes[1, k].set_ylabel("usat (applied valve input) [V]")
        axes[2, k].set_ylabel("pressure [MPa]")
        axes[2, k].set_xlabel("t [s]")
        for a in axes[:, k]:
            a.grid(True, alpha=0.3)
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_plots(res: SweepResult, out) -> list[Path]:
    """cdf_rms_e1_late.png, sensitivity_<metric>.png for every metric, worst_trajectory.png
    (with traces) and paired_rms_e1_late.png (with several controllers)."""
    out = Path(out)
    paths = []
    figs = [("cdf_rms_e1_late.png", plot_cdf(res, "rms_e1_late"))]
    if len(res.controllers) > 1:
        figs.append(("paired_rms_e1_late.png", plot_paired(res, "rms_e1_late")))
    figs += [(f"sensitivity_{m}.png", plot_sensitivity(res, m)) for m in METRICS]
    if res.traces:
        figs.append(("worst_trajectory.png", plot_worst(res)))
    for name, fig in figs:
        paths.append(save_figure(fig, out / name, dpi=DPI))
    return paths
