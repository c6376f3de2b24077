"""The paper's Figures 2-10 from ``hydrojax.compare`` results.

Every ``figure_*`` function returns a ``matplotlib.figure.Figure`` drawn on an
Agg canvas without ``pyplot``, so no global state leaks (no open-figure list,
no backend switch: safe in scripts, threads and notebooks alike).
``save_figure`` writes a figure atomically; ``paper_figures`` draws and writes
all nine.

Most signals have a saturated start-up (about the first 0.5 s) that is orders
of magnitude larger than what follows, so each figure has a right-hand (or
lower) panel that shows only t >= ``zoom_start(t)``: 2 s, as in the paper's
claims, or half the run for runs shorter than that.

What is plotted (MODEL.md sec. 4-5; records are at t_k = k dt, the input
applied at t_k, decimated by ``record_every``):

* Fig. 2-3, tracking error e1 = q - q_d (true angle) of link 1 / 2 under C1, C2, C3.
* Fig. 4-5, C1's state estimates against the truth for link 1 / 2: the
  velocity estimate zhat2 against qdot, and zhat3 against
  zeta3 = Aa Pa - Ab Pb from the true pressures (actuator force, N, for the
  cylinder of link 1; torque, N m, for the vane motor of link 2).
* Fig. 6-7, C1's total disturbance estimates against the truth: F2hat + zhate2
  against lumped2 = qddot - B(q_d) zeta3, and F3hat + Fdchat + zhate3 against
  lumped3 = zeta3' - beta (Aa Qa/Va + Ab Qb/Vb) (the network output plus the
  extended state, which is what the controller cancels).
* Fig. 8-9, C1's network outputs alone: F2hat, F3hat and Fdchat.
* Fig. 10, C1's valve command: usat (applied) and tau (computed) for both links.
"""
from __future__ import annotations

import io as _io
from pathlib import Path
from typing import Callable, Mapping, Optional

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from . import io

__all__ = ["paper_figures", "save_figure", "new_figure", "zoom_start", "figure_tracking_error", "figure_state_estimates",
           "figure_disturbance_estimates", "figure_network_estimates", "figure_control_inputs",
           "FIGURES", "CAPTIONS", "COLORS"]

COLORS = {"C1": "tab:blue", "C2": "tab:orange", "C3": "tab:green"}
TRUTH = dict(color="black", lw=1.0)
ZOOM_T = 2.0  # [s] the paper's "after the transient"
DPI = 130

# Actuator of each joint in both arms of hydrojax.plant: joint 1 a single-rod
# cylinder (zeta3 is a force), joint 2 a vane motor (zeta3 is a torque).
_ACTUATOR_UNIT = ("N", "N m")


def _unit(j: int) -> str:
    return _ACTUATOR_UNIT[j] if j < len(_ACTUATOR_UNIT) else "N m"


def zoom_start(t: np.ndarray) -> float:
    """Start of the zoomed window [s]: 2 s, or half the run if it is not longer than 2 s."""
    T = float(t[-1])
    return ZOOM_T if T > ZOOM_T else 0.5 * T


def _figure(nrows: int, ncols: int, title: str, caption: str, height: float) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(11.0 if ncols > 1 else 8.0, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    fig.suptitle(title, fontsize=12, fontweight="bold")
    fig.supxlabel(caption, fontsize=8.5, color="0.25", wrap=True)
    for ax in axes.flat:
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useMathText=True)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return fig, axes


def _window(t, t0):
    m = t >= t0
    return m if m.sum() >= 2 else np.ones_like(t, dtype=bool)


def _records(result) -> dict:
    if result.records is None:
        raise ValueError(f"{result.controller}: the run kept no records (record=False); nothing to plot")
    return result.records


def _pick(results: Mapping, controller: str):
    if controller not in results:
        raise ValueError(f"results have no {controller!r} run; have {sorted(results)}")
    return results[controller]


def _pair(ax_full, ax_zoom, t, t0, truth, est, truth_label, est_label, color, ylabel, zoom_error=False):
    """Truth and estimate over the whole run; after t0 either both or the error est - truth."""
    ax_full.plot(t, truth, label=truth_label, **TRUTH)
    ax_full.plot(t, est, "--", color=color, lw=1.0, label=est_label)
    ax_full.set_ylabel(ylabel)
    ax_full.legend(loc="upper right", fontsize=8)
    m = _window(t, t0)
    unit = ylabel[ylabel.rfind("[") + 1:-1]
    if zoom_error:
        err = est[m] - truth[m]
        ax_zoom.plot(t[m], err, color=color, lw=0.9,
                     label=f"{est_label} - {truth_label} (RMS {np.sqrt(np.mean(err ** 2)):.3g} {unit})")
        ax_zoom.axhline(0.0, color="0.5", lw=0.6)
        ax_zoom.set_ylabel(f"estimation error [{unit}]")
    else:
        ax_zoom.plot(t[m], truth[m], label=truth_label, **TRUTH)
        ax_zoom.plot(t[m], est[m], "--", color=color, lw=1.0, label=est_label)
        ax_zoom.set_ylabel(ylabel)
    ax_zoom.legend(loc="upper right", fontsize=8)


# ---------------------------------------------------------------------------
# Figures 2-3


def figure_tracking_error(results: Mapping, link: int) -> Figure:
    """Fig. 2 (link 0) / Fig. 3 (link 1): e1 = q - q_d of every controller in ``results``;
    lower panel zoomed to t >= zoom_start. ``link`` is 0-based."""
    names = list(results)
    t = _records(results[names[0]])["t"]
    t0 = zoom_start(t)
    fig, axes = _figure(2, 1, f"Fig. {2 + link}: tracking error of link {link + 1}",
                        f"e1 = q{link + 1} - q{link + 1}d of the true angle, one noise draw for all controllers. "
                        f"Lower panel: t >= {t0:g} s, after the saturated start-up; the legend gives "
                        f"RMS and max |e1| of the plotted samples in that window.", 7.0)
    top, low = axes[:, 0]
    m = _window(t, t0)
    for c in names:
        r = _records(results[c])
        e = r["e1"][:, link]
        top.plot(r["t"], e, color=COLORS.get(c), lw=1.0, label=c)
        em = e[m]
        low.plot(r["t"][m], em, color=COLORS.get(c), lw=1.0,
                 label=f"{c}: RMS {np.sqrt(np.mean(em ** 2)):.2e} rad, max {np.max(np.abs(em)):.2e} rad")
    top.set_title("whole run", fontsize=9)
    low.set_title(f"zoom: t >= {t0:g} s", fontsize=9)
    for ax in (top, low):
        ax.set_ylabel(f"e1 link {link + 1} [rad]")
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.legend(loc="upper right", fontsize=8)
    return fig


# ---------------------------------------------------------------------------
# Figures 4-5


def figure_state_estimates(result, link: int) -> Figure:
    """Fig. 4 (link 0) / Fig. 5 (link 1): zhat2 vs qdot and zhat3 vs zeta3 = Aa Pa - Ab Pb
    (true pressures, the true plant's areas); right: the estimation error after zoom_start."""
    r = _records(result)
    t, t0, j = r["t"], zoom_start(r["t"]), link
    p = result.config.plant
    zeta3 = np.asarray(p["Aa"])[j] * r["Pa"][:, j] - np.asarray(p["Ab"])[j] * r["Pb"][:, j]
    c = result.controller
    u = _unit(j)
    fig, axes = _figure(2, 2, f"Fig. {4 + link}: state estimation of link {link + 1} under {c}",
                        f"Left: truth (black) and the ESO estimate (dashed) over the whole run. Right: "
                        f"estimate - truth for t >= {t0:g} s. zeta3 = Aa Pa - Ab Pb from the true chamber "
                        f"pressures ({'actuator force' if u == 'N' else 'actuator torque'}); the observer "
                        f"sees only noisy q and pressures, never qdot.", 6.5)
    _pair(axes[0, 0], axes[0, 1], t, t0, r["qdot"][:, j], r["zhat2"][:, j], "qdot", "zhat2", COLORS.get(c, "C0"),
          f"velocity, link {link + 1} [rad/s]", zoom_error=True)
    _pair(axes[1, 0], axes[1, 1], t, t0, zeta3, r["zhat3"][:, j], "zeta3", "zhat3", COLORS.get(c, "C0"),
          f"zeta3, link {link + 1} [{u}]", zoom_error=True)
    axes[0, 0].set_title("whole run", fontsize=9)
    axes[0, 1].set_title(f"estimation error, t >= {t0:g} s", fontsize=9)
    return fig


# ---------------------------------------------------------------------------
# Figures 6-7


def figure_disturbance_estimates(result, link: int) -> Figure:
    """Fig. 6 (link 0) / Fig. 7 (link 1): the total lumped-term estimates against the truth:
    F2hat + zhate2 vs lumped2 and F3hat + Fdchat + zhate3 vs lumped3."""
    r = _records(result)
    t, t0, j = r["t"], zoom_start(r["t"]), link
    c = result.controller
    col = COLORS.get(c, "C0")
    est2 = r["F2hat"][:, j] + r["zhate2"][:, j]
    est3 = r["F3hat"][:, j] + r["Fdchat"][:, j] + r["zhate3"][:, j]
    u = _unit(j)
    fig, axes = _figure(2, 2, f"Fig. {6 + link}: disturbance estimation of link {link + 1} under {c}",
                        "Truth (black): lumped2 = qddot - B(q_d) zeta3 and lumped3 = zeta3' - beta (Aa Qa/Va + "
                        "Ab Qb/Vb), from the true state. Estimate (dashed): the network output plus the ESO's "
                        "extended state, i.e. what the controller cancels (the networks alone: Fig. "
                        f"{8 + link}). Right: t >= {t0:g} s.", 6.5)
    _pair(axes[0, 0], axes[0, 1], t, t0, r["lumped2"][:, j], est2, "lumped2", "F2hat+zhate2", col,
          f"velocity channel, link {link + 1} [rad/s$^2$]")
    _pair(axes[1, 0], axes[1, 1], t, t0, r["lumped3"][:, j], est3, "lumped3", "F3hat+Fdchat+zhate3", col,
          f"pressure channel, link {link + 1} [{u}/s]")
    axes[0, 0].set_title("whole run", fontsize=9)
    axes[0, 1].set_title(f"zoom: t >= {t0:g} s", fontsize=9)
    return fig


# ---------------------------------------------------------------------------
# Figures 8-9


def figure_network_estimates(result, link: int) -> Figure:
    """Fig. 8 (link 0) / Fig. 9 (link 1): the network outputs F2hat, F3hat, Fdchat of one link."""
    r = _records(result)
    t, t0, j = r["t"], zoom_start(r["t"]), link
    c = result.controller
    col = COLORS.get(c, "C0")
    u = _unit(j)
    fig, axes = _figure(3, 2, f"Fig. {8 + link}: function estimation of link {link + 1} under {c}",
                        "Outputs of the adaptive networks alone: F2hat (velocity channel, eq. 12), F3hat "
                        "(pressure channel, eq. 13) and Fdchat (jump basis for the discontinuous leakage). "
                        f"Right: t >= {t0:g} s. Their sums with the extended states are in Fig. {6 + link}.", 8.0)
    m = _window(t, t0)
    for row, (key, unit) in enumerate((("F2hat", "rad/s$^2$"), ("F3hat", f"{u}/s"), ("Fdchat", f"{u}/s"))):
        for ax, sel in ((axes[row, 0], slice(None)), (axes[row, 1], m)):
            ax.plot(t[sel], r[key][sel, j], color=col, lw=1.0, label=key)
            ax.axhline(0.0, color="0.5", lw=0.6)
            ax.set_ylabel(f"{key}, link {link + 1} [{unit}]")
            ax.legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title("whole run", fontsize=9)
    axes[0, 1].set_title(f"zoom: t >= {t0:g} s", fontsize=9)
    return fig


# ---------------------------------------------------------------------------
# Figure 10


def figure_control_inputs(result) -> Figure:
    """Fig. 10: the applied valve command usat and the computed tau of every link.

    tau leaves the axes during the saturated start-up (the axes span 1.3 x the
    saturation limits); the legend gives its maximum."""
    r = _records(result)
    t, c = r["t"], result.controller
    g = result.config.gains_for(c)
    lo, hi = np.asarray(g["u_lo"], float), np.asarray(g["u_hi"], float)
    n = r["usat"].shape[1]
    fig, axes = _figure(n, 1, f"Fig. 10: control inputs under {c}",
                        "usat: the valve voltage applied (tau clipped to [u_lo, u_hi], the limits dashed red); "
                        "tau (grey): the controller's command v / Ru. Where they differ the valve is saturated.",
                        2.6 * n + 1.2)
    # the metrics see every step; the records only every record_every-th
    max_tau = (result.metrics or {}).get("max_abs_tau")
    for j in range(n):
        ax = axes[j, 0]
        peak = f"{max_tau[j]:.3g} V over every step" if max_tau is not None else \
            f"{np.max(np.abs(r['tau'][:, j])):.3g} V over the plotted samples"
        ax.plot(t, r["tau"][:, j], color="0.6", lw=0.8, label=f"tau (max |tau| {peak})")
        ax.plot(t, r["usat"][:, j], color=COLORS.get(c, "C0"), lw=1.0, label="usat")
        for lim in (lo[j], hi[j]):
            ax.axhline(lim, color="tab:red", lw=0.8, ls="--")
        span = 1.3 * max(abs(lo[j]), abs(hi[j]))
        ax.set_ylim(-span, span)
        ax.set_ylabel(f"valve input, link {j + 1} [V]")
        ax.legend(loc="upper right", fontsize=8)
    return fig


# ---------------------------------------------------------------------------
# files

# file stem -> drawing function of (results, controller)
FIGURES: dict[str, Callable] = {
    "fig02_tracking_error_link1": lambda rs, c: figure_tracking_error(rs, 0),
    "fig03_tracking_error_link2": lambda rs, c: figure_tracking_error(rs, 1),
    "fig04_state_estimates_link1": lambda rs, c: figure_state_estimates(_pick(rs, c), 0),
    "fig05_state_estimates_link2": lambda rs, c: figure_state_estimates(_pick(rs, c), 1),
    "fig06_disturbance_estimates_link1": lambda rs, c: figure_disturbance_estimates(_pick(rs, c), 0),
    "fig07_disturbance_estimates_link2": lambda rs, c: figure_disturbance_estimates(_pick(rs, c), 1),
    "fig08_network_estimates_link1": lambda rs, c: figure_network_estimates(_pick(rs, c), 0),
    "fig09_network_estimates_link2": lambda rs, c: figure_network_estimates(_pick(rs, c), 1),
    "fig10_control_inputs": lambda rs, c: figure_control_inputs(_pick(rs, c)),
}

CAPTIONS = {
    "fig02_tracking_error_link1": "Tracking error e1 = q1 - q1d of C1, C2, C3; lower panel zoomed after 2 s.",
    "fig03_tracking_error_link2": "Tracking error e1 = q2 - q2d of C1, C2, C3; lower panel zoomed after 2 s.",
    "fig04_state_estimates_link1": "C1, link 1: zhat2 vs qdot and zhat3 vs zeta3 = Aa Pa - Ab Pb; errors after 2 s.",
    "fig05_state_estimates_link2": "C1, link 2: zhat2 vs qdot and zhat3 vs zeta3 = Aa Pa - Ab Pb; errors after 2 s.",
    "fig06_disturbance_estimates_link1": "C1, link 1: F2hat + zhate2 vs lumped2, F3hat + Fdchat + zhate3 vs lumped3.",
    "fig07_disturbance_estimates_link2": "C1, link 2: F2hat + zhate2 vs lumped2, F3hat + Fdchat + zhate3 vs lumped3.",
    "fig08_network_estimates_link1": "C1, link 1: network outputs F2hat, F3hat, Fdchat.",
    "fig09_network_estimates_link2": "C1, link 2: network outputs F2hat, F3hat, Fdchat.",
    "fig10_control_inputs": "C1: applied valve input usat and computed command tau, both links.",
}


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(6.4, 4.8), **subplots_kw) -> tuple[Figure, np.ndarray]:
    """A Figure on its own Agg canvas (no pyplot) and its (nrows, ncols) array of axes."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False, **subplots_kw)


def panel_figure(nrows: int, ncols: int, *, panel: tuple[float, float], left: float, right: float, bottom: float,
                 top: float, wgap: float, hgap: float) -> tuple[Figure, np.ndarray]:
    """A ``new_figure`` of (nrows, ncols) panels of ``panel`` = (width, height) each, with the
    margins and gaps around them: all in inches, the figure sized to hold them.

    The cheap stand-in for ``tight_layout`` on figures of many small panels whose text
    has a known size: tight_layout measures every tick label of every axes (twice),
    which costs as much as drawing the figure.
    """
    pw, ph = panel
    w = left + right + ncols * pw + (ncols - 1) * wgap
    h = bottom + top + nrows * ph + (nrows - 1) * hgap
    grid = dict(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, wspace=wgap / pw,
                hspace=hgap / ph)
    return new_figure(nrows, ncols, figsize=(w, h), gridspec_kw=grid)


def save_figure(fig: Figure, path, dpi: int = DPI, **savefig_kw) -> Path:
    """Write ``fig`` as PNG (or the format of ``path``'s suffix) atomically.

    A PNG carries no software version, so the same figure gives the same bytes
    wherever it is drawn with the same matplotlib.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    if fmt == "png":
        savefig_kw.setdefault("metadata", {"Software": None})
    buf = _io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi, **savefig_kw)
    return io.atomic_write_bytes(path, buf.getvalue())


def paper_figures(results: Mapping, out_dir, controller: str = "C1",
                  names: Optional[list[str]] = None) -> list[Path]:
    """Draw and write the paper's Figures 2-10 as ``out_dir/figNN_*.png``.

    ``results``: controller name -> ``hydrojax.Result`` with records (as from
    ``hydrojax.compare``); Figures 2-3 show every run in it, Figures 4-10 the
    run of ``controller``.  ``names`` picks a subset of ``FIGURES``.
    Returns the paths written, in figure order.
    """
    if not results:
        raise ValueError("no results to plot")
    _pick(results, controller)
    for r in results.values():
        _records(r)
    n = _records(results[controller])["q"].shape[1]
    out = Path(out_dir)
    for stem in names or ():
        if stem not in FIGURES:
            raise ValueError(f"unknown figure {stem!r}; allowed: {', '.join(FIGURES)}")
    paths = []
    wanted = set(names or FIGURES)
    for stem in (s for s in FIGURES if s in wanted):  # figure order, each once, whatever names' order
        if stem.endswith("_link2") and n < 2:
            continue  # a one-joint arm has no link 2
        fig = FIGURES[stem](results, controller)
        paths.append(save_figure(fig, out / f"{stem}.png"))
    return paths
