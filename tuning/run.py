"""The whole tuning run behind ``hydrojax tune``: set up, train, baselines,
held-out evaluation, files.

``tune(cfg, tcfg, out_dir)`` writes into out_dir:
  tuned_gains.toml   [gains] (+ a controller table if needed) with the best-validation gains
  tuned_config.toml  the base config with those gains and [sim] controller
  start_config.toml  the --config as resolved (the starting gains), and
  tuning.toml        the tuning table as resolved (--quick and options merged):
                     ``hydrojax tune --config start_config.toml --tuning tuning.toml``
                     (REGENERATE) runs this run again, in out_dir
  distribution.toml  the distribution, when [tuning] distribution is a file path (which
                     the caller's folder resolves): tuning.toml names this copy instead
  history.csv        one row per iteration (loss, gradient norm, validation metrics, timings)
  checkpoint.npz     the resumable training state (atomic, every K iterations)
  heldout.npz        per-realization held-out metrics of every gain set
  tracking.npz       the trajectories tracking.png draws (``table2_*``, ``tuned_*``)
  summary.json       everything in report.md as data
  cost.json          one gradient's measured cost in forward runs, the baselines' budget
                     (measured once: a resumed run uses it again)
  report.md          the comparison, the measured gradient cost, the commands
  loss.png, tracking.png, cdf_rms_e1_late.png
"""
from __future__ import annotations

import dataclasses
import json
import math
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import jax
import numpy as np

from hydrojax import io
from hydrojax.config import Config, ConfigError, as_config, default_config

from . import baselines as bl
from . import evaluate as ev
from . import report as rp
from .config import TuningConfig
from .objective import ObjectiveSpec
from .optimize import (CHECKPOINT_NAME, OptimizerConfig, TrainSetup, _cached_update, auto_refs, auto_refs_and_validate,
                       checkpoint_setup, fingerprint, make_optimizer, train, validate)
from .problem import make_problem
from .realizations import capacity_strata, draw, noise_enabled, resolve, within_capacity
from .space import THETA_MEANING, make_space

__all__ = ["TuneContext", "build", "tune", "measure_ratio", "horizon_problem", "start_label"]


@dataclasses.dataclass(eq=False)
class TuneContext:
    """The built pieces of a run (see ``build``)."""

    cfg: Config
    tcfg: TuningConfig
    problem: object
    setup: TrainSetup
    theta0: dict
    seeds: dict
    dist: object
    backend: str


TABLE2 = "Table 2"
OTHER_START = "starting gains"


def start_label(cfg: Config, controller: str) -> str:
    """What a run's files call the gains it starts from (and compares with): "Table 2" where
    they are MODEL.md's for ``controller`` (sec. 2.9; C2 with its own k3 of sec. 3), "starting
    gains" where ``--config`` set others, as a run continued from an earlier run's
    tuned_config.toml does: its report must not call those Table 2."""
    paper, own = default_config(cfg.sim["arm"]).gains_for(controller), cfg.gains_for(controller)
    same = set(paper) == set(own) and all(np.array_equal(np.asarray(paper[k]), np.asarray(own[k])) for k in paper)
    return TABLE2 if same else OTHER_START


def heldout_prefix(name: str, start: str) -> str:
    """A gain set's prefix in heldout.npz: ``table`` for the starting gains whatever their
    label (scripts and ``tuning.compare`` read one name), else the name's first word."""
    return "table" if name == start else name.split(" ")[0].lower()


def start_sentence(label: str, controller: str) -> str:
    """The report's account of what every ratio is to."""
    if label != TABLE2:
        return ("The gains are compared with the starting gains, those of start_config.toml, which are not "
                f"MODEL.md's Table 2 for {controller}.")
    own = " with C2's own k3 = (350, 350) (MODEL.md sec. 3)" if controller == "C2" else ""
    return f"The gains are compared with the starting gains, MODEL.md's Table 2{own}."


def noise_off_warning(cfg_t: Config, controller: str) -> str:
    """The warning a run trained with the sensor noise off gets (log and report), or "".

    Noise off, the networks' adaptation (C1, C2) leaves the start-up in a locally unstable
    regime where the pathwise derivative of a late tracking cost is 33x-1.5e5x its central
    differences, some of the other sign (README, *Differentiating the closed loop*; tests/test_closed_loop.py):
    the gradient then says little about the cost."""
    from hydrojax.params import VARIANTS
    if cfg_t.sim["noise"] or not VARIANTS[controller]["flags"]["use_nn"]:
        return ""
    return (f"warning: trained with the sensor noise off; {controller}'s pathwise gradient after the start-up is "
            "then dominated by a local instability of its network adaptation, not by the cost (README, "
            "Differentiating the closed loop): tune with the noise on")


def start_phrase(label: str) -> str:
    """``start_label`` inside a sentence: "the Table 2 gains", "the starting gains"."""
    return f"the {label} gains" if label == TABLE2 else f"the {label}"


def horizon_problem(prob, duration: float):
    """``prob`` on another horizon (forward use: validation, held-out evaluation); itself if the same."""
    if abs(duration - float(prob.cfg.sim["duration"])) < 1e-12:
        return prob
    cfg_e = prob.cfg.with_sim(duration=duration)
    spec_e = dataclasses.replace(prob.spec, n_steps=cfg_e.n_steps,
                                 n_startup=min(prob.spec.n_startup, cfg_e.n_steps - 2))
    return make_problem(cfg_e, prob.controller, prob.space, spec_e, block=None, grad_mode=prob.grad_mode)


def dtype_problem(prob, dtype: str):
    """``prob`` in another precision ("float32"/"float64"; forward use: the held-out sweep); itself if the same."""
    if dtype == prob.cfg.sim["dtype"]:
        return prob
    return make_problem(prob.cfg.with_sim(dtype=dtype), prob.controller, prob.space, prob.spec, block=prob.block,
                        grad_mode=prob.grad_mode)


def capacity_window(tcfg: TuningConfig, cfg_t: Config) -> tuple[float, float]:
    """[s] the window ``[tuning] max_capacity_ratio`` screens: from the start-up to the longest
    horizon any of the run's realizations is simulated on."""
    return (float(tcfg["tuning"]["startup"]),
            max(float(cfg_t.sim["duration"]), tcfg.val_duration(), tcfg.eval_duration()))


def _training_config(cfg: Config, tcfg: TuningConfig) -> tuple[Config, str]:
    """The config the gradient runs on (the tuning horizon, the distribution's noise) and the backend."""
    # the horizons against [sim] dt (and the objective's numbers against its dtype) first: an
    # error names the tuning key before anything is drawn, compiled or written
    tcfg.check_against(cfg)
    dist = tcfg["tuning"]["distribution"]
    backend, _ = resolve(dist, cfg)
    cfg_t = tcfg.sim_config(cfg)
    return cfg_t.with_sim(noise=noise_enabled(dist, cfg_t)), backend


def setup_fingerprint(cfg_t: Config, tcfg: TuningConfig, backend: str) -> tuple[str, dict]:
    """What a checkpoint must match to be resumed: the training config ``cfg_t``
    (``_training_config``) and every tuning setting but the held-out evaluation and the
    baselines (with ``[tuning] max_capacity_ratio`` on, the screen's window, which the
    evaluation's horizon can stretch, is part of it).  Returns the hash and the
    setting-by-setting description (kept in the checkpoint to name what changed)."""
    sections = sorted((s, sorted(v.items())) for s, v in tcfg.to_dict().items() if s not in ("evaluation", "baseline"))
    described = {f"[{s}] {k}": repr(v) for s, items in sections for k, v in items}
    for s, table in cfg_t.to_dict().items():
        for k, v in (table.items() if isinstance(table, dict) else ()):
            described[f"config [{s}] {k}"] = repr(v)
    described["distribution backend"] = backend
    # the device count moves a batch reduction's last bits, and a descent amplifies them
    # (regenerate_command): resumed on another, a run would not end as the uninterrupted one
    described["devices"] = f"{jax.default_backend()} x{len(jax.devices())}"
    # the distribution's content, not only its name or path: a file edited between the
    # run and its resume draws other realizations
    _, dist = resolve(tcfg["tuning"]["distribution"], cfg_t)
    dist_id = dist.digest() if hasattr(dist, "digest") else repr(dist)
    described["distribution digest"] = dist_id
    # What a stored theta means (tuning.space); a checkpoint of another parameterization is not resumed.
    described["theta"] = THETA_MEANING
    parts = [cfg_t.to_toml(), sections, backend, dist_id, THETA_MEANING, described["devices"]]
    if tcfg["tuning"]["max_capacity_ratio"]:
        # The screen's window reaches the held-out horizon ([evaluation] duration), so
        # there that key decides which realizations train and validate: part of the setup.
        window = capacity_window(tcfg, cfg_t)
        described["capacity window [s]"] = repr(window)
        parts.append(window)
    return fingerprint(*parts), described


def check_resumable(path: Path, cfg: Config, tcfg: TuningConfig) -> None:
    """Refuse (ConfigError) a checkpoint at ``path`` written by another setup, naming what differs."""
    stored = checkpoint_setup(path)
    if stored is None:
        return
    cfg_t, backend = _training_config(cfg, tcfg)
    fp, now = setup_fingerprint(cfg_t, tcfg, backend)
    if stored["fingerprint"] == fp:
        return
    before = stored.get("setup") or {}
    shown = io.changed_settings(before, now)
    devices = before.get("devices", "")
    way = "use a fresh --out or drop --resume"
    if before.get("devices") != now.get("devices") and devices.startswith("cpu x"):
        way = f"resume it with --devices {devices.rsplit('x', 1)[-1]} (or {way})"
    raise ConfigError(f"--resume: {path} was written by a different tuning setup"
                      + (f" ({shown})" if shown else "") + "; " + way)


def _inputs(cfg, tcfg) -> tuple[Config, TuningConfig]:
    """cfg as ``hydrojax.simulate`` takes it (Config, TOML path, mapping of tables, None);
    tcfg a TuningConfig (a plain dict would fail deep inside with a KeyError)."""
    if not isinstance(tcfg, TuningConfig):
        raise TypeError(f"tcfg: expected a TuningConfig (tuning.load_tuning(path, overrides, preset)); "
                        f"got {type(tcfg).__name__}")
    return as_config(cfg), tcfg


def build(cfg: Config, tcfg: TuningConfig, log: Optional[Callable] = None) -> TuneContext:
    """Validate everything, draw the validation set and measure the reference scales.

    cfg: a Config, TOML path, mapping of TOML tables or None (``hydrojax.config.as_config``);
    tcfg: a TuningConfig (``load_tuning``)."""
    cfg, tcfg = _inputs(cfg, tcfg)
    t = tcfg["tuning"]
    dist = t["distribution"]
    cfg_t, backend = _training_config(cfg, tcfg)
    n = cfg_t.n_joints
    ob = tcfg["objective"]
    if len(ob["joint_weights"]) != n:
        raise ConfigError(f"[objective] joint_weights has {len(ob['joint_weights'])} values; the arm has {n} joints")
    if ob["ref_scale"] != "auto" and len(np.atleast_1d(ob["ref_scale"])) not in (1, n):
        want = "1 value (the arm has 1 joint)" if n == 1 else f"1 value or {n}, one per joint"
        raise ConfigError(f"[objective] ref_scale = {ob['ref_scale']!r}: expected {want}")
    bounds = dict(tcfg["bounds"])
    factors = {k: bounds.pop(k) for k in list(bounds) if k.endswith("_factor")}
    space = make_space(cfg_t, t["controller"], t["keys"], bounds, factors)
    # after the pure checks above: it evaluates the plant (JAX ops, compiled on first use)
    cfg_t.check_initial_state()
    dt = float(cfg_t.sim["dt"])
    n_startup = int(round(t["startup"] / dt))
    spec = ObjectiveSpec(n_steps=cfg_t.n_steps, n_startup=n_startup,
                         joint_weights=tuple(map(float, ob["joint_weights"])),
                         lambda_sat=ob["lambda_sat"], lambda_effort=ob["lambda_effort"],
                         lambda_chatter=ob["lambda_chatter"], sat_scale=ob["sat_scale"],
                         fail_penalty=ob["fail_penalty"], aggregate=ob["aggregate"], alpha=float(ob["alpha"]),
                         lost_threshold=ob["lost_threshold"], transform=ob["transform"])
    problem = make_problem(cfg_t, t["controller"], space, spec, block=t["block"] or None,
                           grad_mode=t["grad_mode"])
    seeds = tcfg.seeds()
    V = tcfg["validation"]["n"]
    controller = t["controller"]
    B = t["batch"]
    max_ratio = t["max_capacity_ratio"]
    # Training and validation on realizations the arm can track at all (optional): one
    # beyond its force capacity costs every gain set the same saturated error, and a few
    # of them dominate both the loss and the validation mean (README, gain tuning).
    window = capacity_window(tcfg, cfg_t)

    def indices(seed, count):
        if not max_ratio:
            return np.arange(count)
        return within_capacity(dist, cfg_t, seed, count, max_ratio, *window, controller)

    K = tcfg["validation"]["beyond_capacity"]
    # The training normalizers come from the first V - K realizations of the validation
    # stream (K = beyond_capacity), as many as the within stratum: a stratified validation
    # of m + K changes what chooses the gains, not the training path of a plain one of m.
    params_v, keys_v = draw(dist, cfg_t, seeds["validation"], indices(seeds["validation"], V - K), controller)
    theta0 = space.init_theta(cfg_t.dtype)
    if log:
        log(f"realizations: {backend} ({dist}); training horizon {cfg_t.sim['duration']} s = {cfg_t.n_steps} steps, "
            + (f"reverse-mode gradient, checkpoint block {problem.block}" if problem.grad_mode == "reverse"
               else "forward-mode gradient (one jvp per tuned scalar, nothing checkpointed)")
            + f"; validation {V} realizations x {tcfg.val_duration()} s; "
            f"measuring the reference scales of {start_phrase(start_label(cfg_t, controller))} on "
            + (f"the first {V - K} realizations of the validation stream, unstratified" if K else "them"))
    warning = noise_off_warning(cfg_t, controller)
    if log and warning:
        log(warning)
    if log and tcfg["tuning"]["iterations"] == 0:
        log(f"[tuning] iterations = 0: no training; the result is {start_phrase(start_label(cfg_t, controller))}, "
            "validated and evaluated as they are")
    ref_scale = None if ob["ref_scale"] == "auto" else np.broadcast_to(np.asarray(ob["ref_scale"], float), (n,))
    sat_ref = None if ob["sat_ref"] == "auto" else float(ob["sat_ref"])
    # Validation picks the best gains (and stops early) on its own horizon, with
    # its own normalizers (each term 1 for Table 2 there): the gradient sees
    # short horizons, the gains are judged on the long one.
    val_problem = horizon_problem(problem, tcfg.val_duration())
    metric = tcfg["validation"]["metric"]
    # 'rms_e1_late' scores against Table 2's own validation metrics; validated on the
    # training horizon itself and unstratified, the normalizers' pass is that validation
    one_pass = val_problem is problem and not K and metric != "objective"
    if one_pass:
        refs, val_ref = auto_refs_and_validate(problem, theta0, params_v, keys_v, ref_scale, sat_ref)
    else:
        refs = auto_refs(problem, theta0, params_v, keys_v, ref_scale, sat_ref)
    val_weights = None
    if K:
        # strata on the late window of the validation horizon, the window of rms_e1_late and
        # of the held-out table's "within capacity" (hydrojax.capacity.late_window_ratios)
        late = (tcfg.val_duration() / 2, tcfg.val_duration())
        idx_v, val_weights, share = capacity_strata(dist, cfg_t, seeds["validation"], V - K, K, *late, controller)
        params_v, keys_v = draw(dist, cfg_t, seeds["validation"], idx_v, controller)
        if log:
            log(f"validation stratified on force capacity over [{late[0]}, {late[1]}] s: {V - K} realizations "
                f"within, {K} beyond ({100 * share:.1f} % of the distribution), each stratum weighted by its share")
    if val_problem is problem:
        val_refs = refs
        if not one_pass:
            val_ref = None if metric == "objective" else validate(val_problem, theta0, params_v, keys_v, val_refs,
                                                                  val_weights)
    elif metric == "objective":
        val_refs, val_ref = auto_refs(val_problem, theta0, params_v, keys_v, ref_scale, sat_ref), None
    else:  # one pass of Table 2 on the validation horizon gives its normalizers and its validation
        val_refs, val_ref = auto_refs_and_validate(val_problem, theta0, params_v, keys_v, ref_scale, sat_ref,
                                                   val_weights)
    train_idx = [np.zeros(0, np.int64)]  # the screened list so far (it only grows)

    def draw_batch(i):
        if train_idx[0].size < (i + 1) * B:  # once for the run; again only if a baseline asks for more
            train_idx[0] = indices(seeds["train"], max(i + 1, t["iterations"]) * B)
        return draw(dist, cfg_t, seeds["train"], train_idx[0][i * B:(i + 1) * B], controller)

    fp, described = setup_fingerprint(cfg_t, tcfg, backend)
    setup = TrainSetup(problem=problem, optimizer=OptimizerConfig(**tcfg["optimizer"]), draw_batch=draw_batch,
                       params_v=params_v, keys_v=keys_v, refs=refs, iterations=t["iterations"],
                       val_every=tcfg["validation"]["every"], patience=tcfg["validation"]["patience"],
                       min_delta=tcfg["validation"]["min_delta"], checkpoint_every=t["checkpoint_every"],
                       fingerprint=fp, setup_description=described,
                       val_problem=None if val_problem is problem else val_problem,
                       val_refs=None if val_problem is problem else val_refs, val_metric=metric, val_ref=val_ref,
                       val_weights=val_weights)
    return TuneContext(cfg=cfg_t, tcfg=tcfg, problem=problem, setup=setup, theta0=theta0, seeds=seeds, dist=dist,
                       backend=backend)


def measure_ratio(ctx: TuneContext, repeats: int = 2) -> dict:
    """Time of one jitted update over one jitted forward pass on a training batch (same size).

    Both are timed here, alternately and on the same batch (the minimum of
    ``repeats`` >= 2 calls each), so a resumed run or a change of machine load
    between training and now cannot skew the ratio the baselines' budget uses.
    No call is made before: a first call that compiles (the forward pass on the
    training horizon; the update too after a resume that trains no further) is
    the one the minimum leaves out, and an update that training compiled costs
    no second warm-up gradient.
    """
    if repeats < 2:
        raise ValueError(f"repeats = {repeats}: at least 2 (the first call may compile)")
    prob, setup = ctx.problem, ctx.setup
    params_b, keys = setup.draw_batch(0)
    fwd = prob.forward_fn()
    opt = make_optimizer(setup.optimizer, setup.iterations)
    upd = _cached_update(prob, setup.optimizer, setup.iterations, opt)
    state = opt.init(ctx.theta0)
    tf, tg = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(ctx.theta0, params_b, keys, setup.refs))
        tf.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(upd(ctx.theta0, state, params_b, keys, setup.refs))
        tg.append(time.perf_counter() - t0)
    t_fwd, t_grad = float(np.min(tf)), float(np.min(tg))
    return {"forward_seconds": t_fwd, "gradient_seconds": t_grad, "ratio": t_grad / t_fwd, "batch": int(len(keys))}


COST_NAME = "cost.json"
DISTRIBUTION_NAME = "distribution.toml"  # a --tuning file's distribution file, kept in the folder


def baseline_cost(ctx: TuneContext, out: Path, resume: bool) -> dict:
    """The gradient's cost in forward runs that sizes the baselines' budget.

    ``[baseline] cost_ratio`` a number: that number (a run that reproduces
    another's baselines exactly).  ``"measured"``: timed now (``measure_ratio``)
    and kept in ``DIR/cost.json`` with the setup's fingerprint, so that a run
    interrupted after this point and resumed sizes its baselines by the same
    measurement and ends with the files of the uninterrupted run.
    """
    fixed = ctx.tcfg["baseline"]["cost_ratio"]
    B = int(ctx.tcfg["tuning"]["batch"])
    if fixed != "measured":
        return {"forward_seconds": float("nan"), "gradient_seconds": float("nan"), "ratio": float(fixed),
                "batch": B, "source": "[baseline] cost_ratio"}
    path = out / COST_NAME
    if resume and path.exists():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            stored = {}
        if not isinstance(stored, dict):  # damaged from outside: measured again, as an unreadable one
            stored = {}
        if stored.get("fingerprint") == ctx.setup.fingerprint and "ratio" in stored:
            return {k: v for k, v in stored.items() if k != "fingerprint"}
    cost = dict(measure_ratio(ctx), source="measured")
    io.save_json(path, dict(cost, fingerprint=ctx.setup.fingerprint))
    return cost


def _stats_and_metrics(ctx, gainsets: dict, n_eval: int, eval_problem, log):
    """The held-out sweep: realizations drawn in ``eval_problem``'s (the training's) dtype,
    the capacity screen on those, the sweep in ``[evaluation] dtype`` (the same draws, rounded)."""
    params_h, keys_h = draw(ctx.dist, eval_problem.cfg, ctx.seeds["heldout"], range(n_eval), ctx.problem.controller)
    chunk = min(ctx.tcfg["evaluation"]["chunk"], n_eval)
    ratio = ev.capacity_ratios(eval_problem, params_h)
    sweep_problem = dtype_problem(eval_problem, ctx.tcfg.eval_dtype(eval_problem.cfg))
    params_s = ev.cast_params(params_h, sweep_problem.dtype)
    metrics = {}
    for name, th in gainsets.items():
        t0 = time.perf_counter()
        m = ev.sweep_metrics(sweep_problem, th, params_s, keys_h, chunk)
        metrics[name] = m
        if log:
            mean = ev.statistics(m)["rms_e1_late"]["mean"]
            log(f"held-out {name} ({sweep_problem.cfg.sim['dtype']}): mean rms_e1_late "
                + ", ".join(f"{x:.3e}" for x in mean) + f" rad ({time.perf_counter() - t0:.1f} s)")
    common = ev.alive_in_all(metrics)
    base = next(iter(gainsets))  # the starting gains come first: what every ratio is to
    stats = {name: ev.statistics(m, ratio, common, base=metrics[base]) for name, m in metrics.items()}
    return params_h, keys_h, metrics, stats, ratio


def tune(cfg: Config, tcfg: TuningConfig, out_dir, resume: bool = False, progress: bool = True,
         log: Optional[Callable] = None, command: Optional[str] = None) -> dict:
    """The full run, writing the files of the module docstring into ``out_dir``.

    cfg: the simulation Config whose scenario is tuned (``--config``; or what
    ``build`` takes); tcfg: the tuning config (``load_tuning``).  resume: continue from ``out_dir``'s checkpoint
    (refused, before anything is compiled, if it was made by another setup) and end
    with the uninterrupted run's result.  progress: the training's progress bar.
    log: called with one line of text per stage (the command prints them).
    command: the command line recorded in the files' headers (None from Python).
    Returns summary.json's content.
    """
    cfg, tcfg = _inputs(cfg, tcfg)
    out = io.check_out_dir(out_dir, command="tune")
    if resume:  # a checkpoint of another setup is refused before anything is drawn or compiled
        check_resumable(out / CHECKPOINT_NAME, cfg, tcfg)
    t_start = time.perf_counter()
    ctx = build(cfg, tcfg, log)
    out.mkdir(parents=True, exist_ok=True)  # only once the setup is valid: no empty folder for a bad one
    if not resume:  # a fresh run replaces an earlier run's files (its checkpoint first of all)
        io.clear_outputs(out, "tune")
    regenerate = regenerate_command()
    inputs = [f"inputs of a hydrojax tune run; from this folder, "
              f"`{regenerate}` runs it again", f"command: {command or '(python API)'}"]
    head = "".join(f"# {h}\n" for h in inputs)
    io.atomic_write_text(out / "start_config.toml", head + cfg.to_result_toml())
    kept = _folder_inputs(tcfg, ctx, out)
    io.atomic_write_text(out / "tuning.toml", head + io.versions_comment() + kept.to_toml())
    prob, setup = ctx.problem, ctx.setup
    n = ctx.cfg.n_joints
    start = start_label(ctx.cfg, prob.controller)
    res = train(setup, ctx.theta0, checkpoint_dir=out, resume=resume, progress=progress, log=log)
    rp.write_history(out / "history.csv", res.history, n)
    t_train = time.perf_counter() - t_start
    tuned = {k: np.asarray(v) for k, v in prob.space.gains(res.best_theta).items()}
    # the gains-only file runs MODEL.md's default controller, C1, unless told otherwise
    use_controller = "" if prob.controller == "C1" else f" --controller {prob.controller}"
    header = [f"hydrojax tune: best-validation gains of {prob.controller} (iteration {res.best_iteration}, "
              f"validation score {res.best_val:.6g}; {start} = {res.history[0]['val_score']:.6g})",
              f"command: {command or '(python API)'}",
              f"training: seed {tcfg['tuning']['seed']}, distribution {ctx.dist} ({ctx.backend}), "
              f"{ctx.cfg.sim['duration']} s horizon, batch {tcfg['tuning']['batch']}"]
    rp.write_tuned_gains(out / "tuned_gains.toml", ctx.cfg, prob.controller, tuned, header + [
        f"use: hydrojax simulate --config tuned_gains.toml{use_controller} (gains only; tuned_config.toml "
        "has the whole scenario)"])
    # the whole config names its controller, so it needs no --controller
    rp.write_tuned_config(out / "tuned_config.toml", cfg, prob.controller, tuned, header + [
        "use: hydrojax simulate --config tuned_config.toml (the whole scenario, the tuned controller; "
        "tuned_gains.toml has the gains only)"])

    # -- equal-budget baselines -------------------------------------------
    cost = baseline_cost(ctx, out, resume)
    B = tcfg["tuning"]["batch"]
    ratio = cost["ratio"] if math.isfinite(cost["ratio"]) else 1.0
    units = res.iterations_done * B * ratio
    methods = tcfg["baseline"]["methods"]
    base_results = {}

    chunk = tcfg["baseline"]["chunk"]

    def val_scores(thetas):
        return [v["score"] for v in setup.validate_many(thetas, chunk)]

    if "random" in methods:
        n_cand = max(1, int(round(units / B)))
        base_results["random search"] = bl.random_search(prob, ctx.theta0, n_cand, res.n_validations,
                                                         setup.draw_batch(0), setup.refs, val_scores,
                                                         ctx.seeds["baseline"], log, chunk)
    if "cem" in methods:
        P, E = tcfg["baseline"]["cem_population"], tcfg["baseline"]["cem_elite"]
        gens = max(1, int(round(units / (P * B))))
        base_results["CEM"] = bl.cem(prob, ctx.theta0, gens, P, E, tcfg["baseline"]["cem_init_std"],
                                     res.n_validations, setup.draw_batch, setup.refs, val_scores,
                                     ctx.seeds["baseline"] + 1, log, chunk)

    # -- held-out evaluation -----------------------------------------------
    d_eval = tcfg.eval_duration()
    eval_problem = horizon_problem(prob, d_eval)
    gainsets = {start: ctx.theta0, "tuned (gradient)": res.best_theta}
    for name, r in base_results.items():
        gainsets[name] = r.best_theta
    n_eval = tcfg["evaluation"]["n"]
    rp.plot_curves(out / "loss.png", res.history, res.best_iteration, tcfg["validation"]["metric"], start)
    stats, metrics = {}, {}
    if n_eval:
        params_h, keys_h, metrics, stats, ratio = _stats_and_metrics(ctx, gainsets, n_eval, eval_problem, log)
        io.save_npz(out / "heldout.npz", capacity_ratio=ratio,
                    **{f"{heldout_prefix(name, start)}_{k}": v for name, m in metrics.items() for k, v in m.items()})
        rp.plot_cdf(out / "cdf_rms_e1_late.png", metrics,
                    f"held-out sweep: {n_eval} realizations of {ctx.dist}, {d_eval} s, seed {ctx.seeds['heldout']}")
        p_one, k_one, which = jax.tree_util.tree_map(lambda x: x[0], params_h), keys_h[0], "held-out"
    else:  # [evaluation] n = 0: no held-out sweep; the trajectories of validation realization 0
        p_one, k_one, which = jax.tree_util.tree_map(lambda x: x[0], setup.params_v), setup.keys_v[0], "validation"
    rec_every = max(1, eval_problem.cfg.n_steps // 4000)
    recs = ev.trajectories(eval_problem, [ctx.theta0, res.best_theta], p_one, k_one, rec_every)
    rp.plot_tracking(out / "tracking.png", recs, [start, "tuned"],
                     f"{which} realization 0, {prob.controller}, {d_eval} s")
    io.save_npz(out / "tracking.npz", **{f"{who}_{k}": v for who, rec in zip(("table2", "tuned"), recs)
                                         for k, v in rec.items()})

    # -- report -----------------------------------------------------------------
    budget = {"iterations": res.iterations_done, "batch": B, "gradient_over_forward": cost["ratio"],
              "training_units": units, "validations": res.n_validations,
              "validation_n": tcfg["validation"]["n"],
              **{name: {"n_forward": r.n_forward, "n_validations": r.n_validations, "seconds": r.seconds,
                        "best_val": r.best_val} for name, r in base_results.items()}}
    summary = {"controller": prob.controller, "command": command, "seeds": ctx.seeds, "distribution": str(ctx.dist),
               "backend": ctx.backend, "train_duration": float(ctx.cfg.sim["duration"]), "eval_duration": d_eval,
               "eval_dtype": tcfg.eval_dtype(eval_problem.cfg),
               "capacity_window_end": capacity_window(tcfg, ctx.cfg)[1],
               "val_duration": tcfg.val_duration(),
               "best_iteration": res.best_iteration, "best_val": res.best_val,
               "start_gains": start, "table2_val": res.history[0]["val_score"], "stopped_early": res.stopped_early,
               "skipped_updates": res.skipped, "iterations_done": res.iterations_done, "cost": cost,
               "budget": budget, "heldout": stats, "tuned_gains": {k: v.tolist() for k, v in tuned.items()},
               "baseline_gains": {name: {k: np.asarray(v).tolist() for k, v in prob.space.gains(r.best_theta).items()}
                                  for name, r in base_results.items()},
               "train_seconds": t_train, "total_seconds": time.perf_counter() - t_start,
               "machine": f"{platform.machine()} {platform.processor() or ''} jax {jax.__version__} "
                          f"{jax.devices()[0].platform} x{len(jax.devices())}",
               "versions": io.versions(), "regenerate": regenerate, "tuning": tcfg.to_dict()}
    io.save_json(out / "summary.json", summary)
    _write_report(out / "report.md", ctx, res, stats, summary, tuned)
    # what an earlier run in this folder wrote and this one did not (a resumed run's
    # held-out files after [evaluation] n = 0, a cost.json its fixed cost_ratio replaced)
    measured = cost.get("source", "measured") == "measured"
    io.clear_outputs(out, "tune", keep=["report.md"] + report_files(out, measured, bool(stats)))
    return summary


def _folder_inputs(tcfg: TuningConfig, ctx, out: Path) -> TuningConfig:
    """The tuning table as the run's folder keeps it.  A distribution given as a file path
    (relative to where the run started) is copied into the folder as distribution.toml,
    which the kept table names, so that the regenerate line, run in the folder, finds it."""
    src = tcfg["tuning"]["distribution"]
    if not Path(src).is_file():  # a packaged name
        return tcfg
    _, dist = resolve(src, ctx.cfg)
    io.atomic_write_text(out / DISTRIBUTION_NAME, dist.to_toml())
    return tcfg.with_values({"tuning": {"distribution": DISTRIBUTION_NAME}})


def regenerate_command() -> str:
    """What runs a run again from its folder's start_config.toml and tuning.toml: with the
    device count, which moves the batch reductions' last bits (tests/test_optimize.py)."""
    devices = f" --devices {len(jax.devices())}" if jax.default_backend() == "cpu" else ""
    return f"hydrojax tune --config start_config.toml --tuning tuning.toml{devices} --out NEW_DIR"


# What a run may leave in its folder besides report.md, in the order the report lists them.
RESULT_FILES = tuple(f for f in io.OUTPUT_FILES["tune"] if f != "report.md")
assert CHECKPOINT_NAME in RESULT_FILES and COST_NAME in RESULT_FILES


def report_files(out: Path, measured: bool, heldout: bool) -> list[str]:
    """The files of RESULT_FILES this run wrote into ``out``: COST_NAME only when the gradient's
    cost was measured (not with a fixed ``[baseline] cost_ratio``), heldout.npz and the CDF plot
    only after a held-out sweep (``[evaluation] n`` > 0), the checkpoint only once training
    saved one; a file a run before this one left in the folder is not this run's."""
    skip = set() if measured else {COST_NAME}
    if not heldout:
        skip |= {"heldout.npz", "cdf_rms_e1_late.png"}
    return [f for f in RESULT_FILES if f not in skip and (Path(out) / f).is_file()]


def _write_report(path, ctx, res, stats, summary, tuned):
    prob = ctx.problem
    tc = ctx.tcfg
    cost = summary["cost"]
    start = summary["start_gains"]
    warning = noise_off_warning(ctx.cfg, prob.controller)
    measured = cost.get("source", "measured") == "measured"
    b = summary["budget"]
    sp = prob.space
    bounds = "\n".join([f"| gain | lower | {start} | upper | tuned |", "|---|---|---|---|---|"] +
                       [f"| {k} | {rp._fmt(lo)} | {rp._fmt(g0)} | {rp._fmt(hi)} | "
                        f"{rp._fmt(np.asarray(tuned[k]).tolist())} |"
                        for k, lo, g0, hi in sp.describe()])
    base = [f"| {name} | {d['n_forward']} | {d['n_validations']} | {d['seconds']:.1f} | {d['best_val']:.4g} |"
            for name, d in b.items() if isinstance(d, dict)]
    sections = [
        ("", f"# Gain tuning report: {prob.controller}\n\n"
             f"Command: `{summary['command'] or '(python API)'}`\n\n"
             f"Realizations: `{ctx.dist}` ({ctx.backend}); training horizon {summary['train_duration']} s "
             f"(start-up window {tc['tuning']['startup']} s excluded from tracking), held-out horizon "
             f"{summary['eval_duration']} s; seeds {summary['seeds']}; {tc['tuning']['grad_mode']}-mode gradient. "
             + (f"Training and validation only on realizations whose reference stays within "
                f"{tc['tuning']['max_capacity_ratio']} of every joint's force capacity over "
                f"[{tc['tuning']['startup']}, {summary['capacity_window_end']}] s (hydrojax.capacity); the "
                "held-out realizations are all of them. " if tc['tuning']['max_capacity_ratio'] else "") +
             f"Noise {'on' if ctx.cfg.sim['noise'] else 'off'}. " + start_sentence(start, prob.controller)
             + (f"\n\n**W{warning[1:]}.**" if warning else "") + "\n\n"
             f"Machine: {summary['machine']}. Total time {summary['total_seconds']:.0f} s "
             f"(training {summary['train_seconds']:.0f} s)."),
        ("Held-out comparison", (f"{tc['evaluation']['n']} held-out realizations (seed {ctx.seeds['heldout']}), "
                                 f"{summary['eval_duration']} s each, never used for training or validation, "
                                 f"simulated in {summary['eval_dtype']} ([evaluation] dtype; drawn in "
                                 f"{ctx.cfg.sim['dtype']}). "
                                 "Mean and p95 over the realizations that did not fail (the core's health check, "
                                 "which includes link 1 driven over centre, H(q) <= 0, as `hydrojax sweep` counts "
                                 "failures); "
                                 "'tracking only' also leaves out those that lost the arm (|e1| > "
                                 f"{prob.spec.lost_threshold} rad after the start-up window), whose share is "
                                 "'lost'; 'within capacity' leaves out the realizations whose reference asks a "
                                 "joint for more torque than its pressure limits allow in the late window "
                                 "(hydrojax.capacity: beyond the arm for any gains; "
                                 f"{100 * next(iter(stats.values())).get('beyond_capacity_rate', 0.0):.1f} % of "
                                 "them); 'alive under every gain set' takes the "
                                 f"{next(iter(stats.values())).get('n_common', 0)} realizations that no gain set "
                                 "below failed, the same for each: the fair reading of the means when one gain "
                                 f"set keeps alive hard realizations another fails; its ratio to {start} comes "
                                 "with a 95 % interval [lo, hi] (a paired bootstrap over those realizations: how "
                                 "closely this many realizations pin the ratio down).\n\n"
                                 + rp.results_table(stats, base=start)) if stats else
         "skipped ([evaluation] n = 0)"),
        ("Training", f"{res.iterations_done} iterations of batch {tc['tuning']['batch']} on "
                     f"{summary['train_duration']} s horizons, validated on {tc['validation']['n']} realizations "
                     f"x {summary['val_duration']} s every {tc['validation']['every']} iterations "
                     + (f"(stratified: {tc['validation']['beyond_capacity']} of them beyond force capacity, "
                        "each stratum weighted by its share of the distribution) "
                        if tc['validation']['beyond_capacity'] else "") +
                     f"({'stopped early on validation' if res.stopped_early else 'no early stop'}); best validation "
                     f"score ({tc['validation']['metric']}) {res.best_val:.4g} at iteration {res.best_iteration} "
                     f"({start}: "
                     f"{summary['table2_val']:.4g}). Skipped updates (no usable gradient: every realization "
                     "non-finite, failed or lost): "
                     f"{res.skipped or 'none'}. Aggregation: {prob.spec.aggregate}"
                     f"{' alpha = %g' % prob.spec.alpha if prob.spec.aggregate == 'cvar' else ''}."),
        ("Cost and equal budget", (f"One jitted gradient update of batch {cost['batch']} took "
                                   f"{cost['gradient_seconds']:.3g} s, one forward pass "
                                   f"{cost['forward_seconds']:.3g} s: "
                                   f"a gradient costs {cost['ratio']:.3g} forward runs (kept in {COST_NAME}; "
                                   f"`[baseline] cost_ratio = {cost['ratio']!r}` in the tuning file gives these "
                                   "baselines again without timing). "
                                   if measured else
                                   f"A gradient counted as {cost['ratio']:.6g} forward runs (`[baseline] "
                                   "cost_ratio`, not measured). ") + "The gradient run used "
                                  f"{b['training_units']:.0f} training realization-trajectories (forward-equivalent) "
                                  f"and {b['validations']} validations of {b['validation_n']}"
                                  + ("; the baselines got the same.\n\n| baseline | training trajectories | "
                                     "validations | seconds | best validation |\n"
                                     "|---|---|---|---|---|\n" + "\n".join(base) if base else
                                     "; no baseline ran (`[baseline] methods = []`).")),
        ("Gains and bounds", bounds),
        ("Regenerate", f"From this folder: `{summary['regenerate']}`"
                       + (f" (the same baselines need the measured ratio: `[baseline] cost_ratio = {cost['ratio']!r}` "
                          "in tuning.toml)" if measured and base else "")
                       + ". Versions: " + ", ".join(f"{k} {v}" for k, v in summary["versions"].items()) + "."),
        ("Files", ", ".join(report_files(Path(path).parent, measured=measured,
                                         heldout=bool(stats)))),
    ]
    rp.write_report(path, sections)


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in ["hydrojax"] + sys.argv[1:])
