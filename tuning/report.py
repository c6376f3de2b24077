"""What a tuning run leaves behind: tuned_gains.toml, history.csv, report.md, plots."""
from __future__ import annotations

import csv
import io as _io
import json
from typing import Mapping, Sequence

import numpy as np
import tomli_w
from matplotlib.ticker import MaxNLocator

from hydrojax import io
from hydrojax.config import Config
from hydrojax.plots import new_figure, save_figure

__all__ = ["gains_table", "write_tuned_gains", "write_history", "plot_curves", "plot_tracking", "plot_cdf",
           "write_report"]


def gains_table(cfg: Config, controller: str, tuned: Mapping[str, np.ndarray]) -> dict:
    """TOML tables that make ``controller`` use ``tuned`` on top of ``cfg``'s gains.

    [gains] holds every shared gain (so the file stands alone): ``cfg``'s, with the
    tuned ones the controller does not override.  The controller's own table ([C2]:
    k3 by default) holds its overrides, tuned where tuned.  So a value that is the
    controller's own (C2's k3, tuned or its 350) never lands in [gains], which C1 and
    C3 read too.
    """
    def lst(v):
        v = np.asarray(v, float)
        return v.tolist() if v.ndim else float(v)

    own = cfg.controllers.get(controller, {})
    g = {k: lst(v) for k, v in cfg.gains.items()}
    g.update({k: lst(v) for k, v in tuned.items() if k not in own})
    out = {"gains": g}
    if own:
        out[controller] = {k: lst(tuned.get(k, v)) for k, v in own.items()}
    return out


def write_tuned_gains(path, cfg: Config, controller: str, tuned: Mapping[str, np.ndarray], header: Sequence[str]):
    tables = gains_table(cfg, controller, tuned)
    text = "".join(f"# {h}\n" for h in header) + "\n" + tomli_w.dumps(tables)
    return io.atomic_write_text(path, text)


def write_tuned_config(path, cfg: Config, controller: str, tuned: Mapping[str, np.ndarray], header: Sequence[str]):
    """The full base config with the tuned gains (and [sim] controller), reloadable as is."""
    new = cfg.with_values({**gains_table(cfg, controller, tuned), "sim": {"controller": controller}})
    return io.atomic_write_text(path, "".join(f"# {h}\n" for h in header) + new.to_result_toml())


_COLUMNS = ("iteration", "loss", "grad_norm", "applied", "n_dropped", "n_capped", "n_failed", "n_lost", "val_objective",
            "val_score",
            "val_failure_rate", "val_lost_rate", "update_seconds", "seconds")


def _flat(row, n_joints):
    out = {}
    for c in _COLUMNS:
        v = row.get(c, "")
        out[c] = v
    for name in ("train_rms_e1_late", "val_rms_e1_late", "val_sat_fraction"):
        v = row.get(name)
        for j in range(n_joints):
            out[f"{name}_{j + 1}"] = "" if v is None else v[j]
    return out


def write_history(path, history: list, n_joints: int):
    buf = _io.StringIO()
    rows = [_flat(r, n_joints) for r in history]
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return io.atomic_write_text(path, buf.getvalue())


def plot_curves(path, history: list, best_iteration: int, metric: str = "objective", start: str = "Table 2"):
    """Training loss and validation objective (left; with ``metric`` "rms_e1_late" also the
    score that selects the best gains, ``start``, the starting gains, = 1), validation late RMS
    per joint (right)."""
    fig, ax = new_figure(1, 2, figsize=(11, 3.8))
    ax = ax[0]
    it = [r["iteration"] for r in history if r["iteration"] > 0]
    loss = [r["loss"] for r in history if r["iteration"] > 0]
    ax[0].semilogy(it, loss, ".-", lw=0.8, label="training batch objective")
    validated = [r for r in history if "val_score" in r]
    vi = [r["iteration"] for r in validated]
    ax[0].semilogy(vi, [r["val_objective"] for r in validated], "o-",
                   label="validation objective" + (" (selects)" if metric == "objective" else ""))
    if metric != "objective":
        ax[0].semilogy(vi, [r["val_score"] for r in validated], "s--",
                       label=f"validation score ({metric}, selects; {start} = 1)")
    ax[0].axvline(best_iteration, color="k", ls=":", lw=1, label=f"best (it {best_iteration})")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("objective, score")
    ax[0].legend(fontsize=8)
    vr = np.array([r["val_rms_e1_late"] for r in history if "val_rms_e1_late" in r])
    for j in range(vr.shape[1] if vr.size else 0):
        ax[1].semilogy(vi, vr[:, j], "o-", label=f"joint {j + 1}")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("validation mean rms_e1_late [rad]")
    ax[1].legend()
    for a in ax:  # iterations are whole numbers: no tick at 0.5 on a short run
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle("gain tuning: loss and validation")
    fig.tight_layout()  # the right panel's axis label otherwise overlaps the left panel
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def plot_tracking(path, recs: Sequence[dict], labels: Sequence[str], title: str):
    n = recs[0]["e1"].shape[1]
    fig, ax = new_figure(2, n, figsize=(5.5 * n, 6), sharex=True)
    for rec, lab in zip(recs, labels):
        t = rec["t"]
        for j in range(n):
            ax[0, j].semilogy(t, np.abs(rec["e1"][:, j]) + 1e-12, lw=0.6, label=lab)
            ax[1, j].plot(t, rec["usat"][:, j], lw=0.6, label=lab)
    for j in range(n):
        ax[0, j].set_title(f"joint {j + 1}")
        ax[0, j].set_ylabel("|e1| [rad] (true)")
        ax[1, j].set_ylabel("usat [V]")
        ax[1, j].set_xlabel("t [s]")
        ax[0, j].legend()
    fig.suptitle(title)
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def plot_cdf(path, metrics: Mapping[str, dict], title: str):
    first = next(iter(metrics.values()))
    n = first["rms_e1_late"].shape[1]
    fig, ax = new_figure(1, n, figsize=(5.5 * n, 3.8))
    for lab, m in metrics.items():
        good = ~np.asarray(m["failed"], bool)  # lost realizations stay: they are the right tail
        for j in range(n):
            v = np.sort(m["rms_e1_late"][good, j])
            ax[0, j].semilogx(v, np.arange(1, v.size + 1) / max(v.size, 1), label=f"{lab} (n={v.size})")
    for j in range(n):
        ax[0, j].set_xlabel(f"rms_e1_late joint {j + 1} [rad]")
        ax[0, j].set_ylabel("fraction of those not failed")
        ax[0, j].grid(True, which="both", alpha=0.3)
        ax[0, j].legend(fontsize=8)
    fig.suptitle(title)
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def _fmt(v):
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def results_table(stats: Mapping[str, dict], base: str = "Table 2") -> str:
    """Markdown: per gain set, mean, p50 and p95 of rms_e1_late per joint (all realizations
    that did not fail), mean and p50 / ``base``'s (the starting gains), the mean over realizations that kept
    tracking, the lost and failure rates and the mean saturated fraction.  The median
    sits beside the mean because a few realizations can set the mean of a sweep.
    With the statistics' ``rms_e1_late_within_capacity`` and ``rms_e1_late_common``
    (the realizations no gain set failed), their means and ratios to Table 2's too; the
    latter with its 95 % interval (``evaluate.ratio_interval``) and the share of those
    realizations below Table 2's where the statistics hold them."""
    extra = [(key, label) for key, label in (("rms_e1_late_within_capacity", "within capacity"),
                                             ("rms_e1_late_common", "alive under every gain set"))
             if all(key in s for s in stats.values())]
    # the share of the common realizations on which a gain set is below Table 2: where the
    # statistics were given Table 2 as the base (``evaluate.statistics``)
    shares = any("lower_share" in s.get("rms_e1_late_common", {}) for s in stats.values())
    lines = [f"| gains | mean rms_e1_late [rad] | p50 [rad] | p95 [rad] | mean / {base} | p50 / {base} | "
             "mean, tracking only [rad] | " + "".join(f"mean, {label} [rad] | {label} / {base} | "
                                                      for _, label in extra)
             + (f"share of those below {base} | " if shares else "") + "lost | failed | mean sat_fraction |",
             "|---|---|---|---|---|---|---|" + "---|---|" * len(extra) + "---|" * shares + "---|---|---|"]
    b = np.asarray(stats[base]["rms_e1_late"]["mean"])
    b50 = np.asarray(stats[base]["rms_e1_late"]["p50"])
    for name, s in stats.items():
        r = s["rms_e1_late"]
        m, m50 = np.asarray(r["mean"]), np.asarray(r["p50"])
        cols = ""
        for key, _ in extra:
            w, wb = np.asarray(s[key]["mean"]), np.asarray(stats[base][key]["mean"])
            ratio = _fmt((w / wb).tolist())
            if "ratio_lo" in s[key] and name != base:  # paired bootstrap: the same realizations
                ratio = ", ".join(f"{_fmt(r)} [{_fmt(lo)}, {_fmt(hi)}]" for r, lo, hi in
                                  zip((w / wb).tolist(), s[key]["ratio_lo"], s[key]["ratio_hi"]))
            cols += f"{_fmt(w.tolist())} | {ratio} | "
        if shares:
            cols += f"{_fmt(s['rms_e1_late_common']['lower_share']) if name != base else '-'} | "
        lines.append(f"| {name} | {_fmt(m.tolist())} | {_fmt(r['p50'])} | {_fmt(r['p95'])} | "
                     f"{_fmt((m / b).tolist())} | {_fmt((m50 / b50).tolist())} | "
                     f"{_fmt(s['rms_e1_late_tracking']['mean'])} | {cols}"
                     f"{s['lost_rate']:.3g} | {s['failure_rate']:.3g} | {_fmt(s['sat_fraction']['mean'])} |")
    return "\n".join(lines)


def write_report(path, sections: Sequence[tuple[str, str]]):
    text = "".join(f"## {h}\n\n{body.rstrip()}\n\n" if h else f"{body.rstrip()}\n\n" for h, body in sections)
    return io.atomic_write_text(path, text)


def dumps(obj) -> str:
    return json.dumps(obj, indent=2, default=lambda o: np.asarray(o).tolist())
