"""The closed loop: plant + controller as one continuous-time system (MODEL.md sec. 4).

``step`` is the single pure function that ``lax.scan`` runs: draw the step's
measurement noise, integrate plant and controller together with classical
RK4, apply the post-step operations (pressure limits, esat clip, Proj), check
the realization's health and accumulate its metrics.  ``run`` scans it over a
whole trajectory for ONE realization; batch APIs ``vmap`` it.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from . import numerics, valve
from ._pytree import pytree_dataclass
from .controllers import (ControllerOptions, ControllerState, Measurement, controller_derivative,
                          controller_post_step, init_controller)
from .params import Params, PlantParams, check_shapes
from .plant import PlantState, chamber_volumes, get_arm, init_plant, plant_derivative
from .scenario import Noise, check_key, command, draw_noise, zero_noise

__all__ = ["SimConfig", "ClosedLoopState", "Health", "Metrics", "RunResult", "Carry", "init_state",
           "vector_field", "step", "init_carry", "advance", "finish", "run", "FAIL_REASONS", "RECORD_FIELDS"]

# Health checks: a realization is frozen (and flagged) the first step it breaks one.
QDOT_MAX = 100.0  # [rad/s] a joint rate no arm of this class reaches under control
FAIL_REASONS = {0: "ok", 1: "non-finite state", 2: "pressure outside [Pr, Ps]",
                3: "actuator out of stroke (chamber volume <= 0)", 4: "runaway joint rate",
                5: "link over centre (actuator moment arm H(q) <= 0)"}

RECORD_FIELDS = ("t", "q", "qdot", "Pa", "Pb", "q_d", "e1", "tau", "usat", "zhat2", "zhat3",
                 "zhate2", "zhate3", "F2hat", "F3hat", "Fdchat", "lumped2", "lumped3")


LUMPED_CONSTANTS = ("plant", "nominal")  # whose constants the recorded lumped terms use


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings (hashable; a change recompiles).

    arm: arm model name; dt: step [s]; n_steps: number of RK4 steps;
    record_every: steps per record (and per scan block); record: keep the
    decimated trajectory; noise: draw measurement noise; pressure_limits: the
    ideal relief/anti-cavitation valves of sec. 1.3; checkpoint: rematerialize
    each block in reverse mode (memory ~ n_steps / record_every + record_every);
    controller: the structural ControllerOptions (esat_mode, filter rate,
    hidden widths); lumped: the constants of the recorded lumped2 / lumped3
    ("plant": the true plant's, sec. 1's Qa, Qb, Va, Vb; "nominal": [nominal]'s, the
    model the observers estimate against; the same where [nominal] = [plant]).
    """

    arm: str = "two_link"
    dt: float = 1e-4
    n_steps: int = 200_000
    record_every: int = 1
    record: bool = True
    noise: bool = True
    pressure_limits: bool = True
    checkpoint: bool = False
    controller: ControllerOptions = ControllerOptions()
    lumped: str = "plant"

    def __post_init__(self):
        # built directly (not from a Config, which checks all of this with the [sim] key's
        # name), a misspelt choice would otherwise run as "plant", a negative dt backwards
        if self.lumped not in LUMPED_CONSTANTS:
            raise ValueError(f"SimConfig.lumped = {self.lumped!r}; allowed: {', '.join(LUMPED_CONSTANTS)}")
        if isinstance(self.dt, bool) or not isinstance(self.dt, numbers.Real) or not (
                math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"SimConfig.dt = {self.dt!r}: must be a finite number > 0 [s]")
        for name, low in (("n_steps", 1), ("record_every", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
                raise ValueError(f"SimConfig.{name} = {v!r}: must be a whole number >= {low}")

    @property
    def n_joints(self) -> int:
        return get_arm(self.arm).n

    @property
    def duration(self) -> float:
        return self.n_steps * self.dt

    @property
    def k_late(self) -> int:
        """First step of the late window (t_k >= duration / 2)."""
        return (self.n_steps + 1) // 2

    @property
    def k_after_2s(self) -> int:
        """First step with t_k >= 2 s."""
        return min(int(math.ceil(2.0 / self.dt - 1e-9)), self.n_steps)


@pytree_dataclass
class ClosedLoopState:
    """plant: the true plant state (PlantState); ctrl: every controller state
    (ControllerState); the shapes and units are in their docstrings."""

    plant: PlantState
    ctrl: ControllerState


@pytree_dataclass
class Health:
    """alive: () bool; fail_step: () int32 [steps; t = fail_step dt], -1 while alive;
    reason: () int32 (FAIL_REASONS)."""

    alive: object
    fail_step: object
    reason: object


class Metrics(NamedTuple):
    """Per-step accumulators over the states x_0 .. x_N (e1, pressures) and the
    inputs applied at steps 0 .. N-1 (tau, usat).

    sum_e2, sum_e2_late: (n,) sums of e1^2 [rad^2] (all, t_k >= T/2);
    max_e_after_2s: (n,) max |e1| over t_k >= 2 s [rad] (a run of 2 s or less: its
    final state, x_N, the only one counted); sat_count: (n,) steps with usat != tau;
    max_tau: (n,) [V]; p_min, p_max: () chamber pressure range [Pa].
    """

    sum_e2: object
    sum_e2_late: object
    max_e_after_2s: object
    sat_count: object
    max_tau: object
    p_min: object
    p_max: object

    def summary(self, cfg: "SimConfig") -> dict:
        """The per-joint metrics of metrics.json (arrays; joint axis last)."""
        N = cfg.n_steps
        return {
            "rms_e1": jnp.sqrt(self.sum_e2 / (N + 1)),
            "rms_e1_late": jnp.sqrt(self.sum_e2_late / (N + 1 - cfg.k_late)),
            "max_abs_e1_after_2s": self.max_e_after_2s,
            # the count as the run's float: int32 / N is float32 in JAX, even in a float64 run
            "sat_fraction": self.sat_count.astype(self.sum_e2.dtype) / N,
            "max_abs_tau": self.max_tau,
            "p_min": self.p_min,
            "p_max": self.p_max,
        }


class Carry(NamedTuple):
    """The scan carry of ``advance``: k: () int32 index of the next step; x: the
    closed-loop state at t = k dt; health: the health flags (frozen at the first
    failed check); metrics: the running metric sums; extra: the user accumulator
    of ``extra_fn`` (its own pytree); rec: the latest record (RECORD_FIELDS) or None."""

    k: object
    x: ClosedLoopState
    health: Health
    metrics: Metrics
    extra: object
    rec: object


class RunResult(NamedTuple):
    """final: final state; health; metrics; extra: user accumulator;
    records: dict of (n_records, ...) arrays or None."""

    final: ClosedLoopState
    health: Health
    metrics: Metrics
    extra: object
    records: Optional[dict]


def _measure(x: PlantState, noise: Noise) -> Measurement:
    return Measurement(q=x.q + noise.q, Pa=x.Pa + noise.Pa, Pb=x.Pb + noise.Pb)


def _noise(params: Params, cfg: SimConfig, key, k, dtype):
    if cfg.noise:
        return draw_noise(params.scenario, key, k, cfg.n_joints, dtype)
    return zero_noise(cfg.n_joints, dtype)


def init_state(params: Params, cfg: SimConfig, key, V2=None, V3=None) -> ClosedLoopState:
    """Initial plant and controller states; the controller sees the step-0 measurement."""
    arm = get_arm(cfg.arm)
    x0 = init_plant(arm, params.plant, params.scenario)
    dtype = x0.q.dtype
    noise = _noise(params, cfg, key, jnp.int32(0), dtype)
    cmd0 = command(params.scenario, jnp.zeros((), dtype))
    ctrl = init_controller(arm, params, cfg.controller, _measure(x0, noise), cmd0, V2, V3)
    return ClosedLoopState(plant=x0, ctrl=ctrl)


def vector_field(params: Params, cfg: SimConfig, x: ClosedLoopState, t, noise: Noise):
    """d x / dt of the whole closed loop, with the stage's observables."""
    arm = get_arm(cfg.arm)
    cmd = command(params.scenario, t)
    dctrl, tau, caux = controller_derivative(arm, params, cfg.controller, x.ctrl,
                                             _measure(x.plant, noise), cmd)
    dplant, paux = plant_derivative(arm, params.plant, params.scenario, x.plant, caux["usat"], t)
    return ClosedLoopState(plant=dplant, ctrl=dctrl), dict(caux, cmd=cmd, **paux)


def observables(params: Params, cfg: SimConfig, x: ClosedLoopState, dx: ClosedLoopState, aux, t):
    """The recorded quantities (RECORD_FIELDS) at one stage-1 evaluation."""
    arm = get_arm(cfg.arm)
    pl, obs = x.plant, x.ctrl.obs
    qd = aux["cmd"].q
    # MODEL.md sec. 4's formulas on the true state (q, pressures, their rates, usat); their
    # constants the true plant's, or with cfg.lumped == "nominal" the controller's model's
    # (then the valve flows and volumes are that model's at the true state).
    if cfg.lumped == "nominal":
        p = params.nominal
        Va, Vb = chamber_volumes(p, arm.geometry(p, pl.q)[0])
        Qa, Qb = valve.flows(p, aux["usat"], pl.Pa, pl.Pb)
    else:
        p = params.plant
        Va, Vb, Qa, Qb = aux["Va"], aux["Vb"], aux["Qa"], aux["Qb"]
    J = arm.inertia(p, qd)
    _, Hd = arm.geometry(p, qd)
    zeta3 = p.Aa * pl.Pa - p.Ab * pl.Pb
    dzeta3 = p.Aa * dx.plant.Pa - p.Ab * dx.plant.Pb
    lumped2 = dx.plant.qdot - numerics.solve_small(J, Hd * zeta3)
    lumped3 = dzeta3 - p.beta * (p.Aa * Qa / Va + p.Ab * Qb / Vb)
    return {"t": t, "q": pl.q, "qdot": pl.qdot, "Pa": pl.Pa, "Pb": pl.Pb, "q_d": qd,
            "e1": pl.q - qd, "tau": aux["tau"], "usat": aux["usat"], "zhat2": obs.zhat2,
            "zhat3": obs.zhat3, "zhate2": obs.zhate2, "zhate3": obs.zhate3,
            "F2hat": aux["F2hat"], "F3hat": aux["F3hat"], "Fdchat": aux["Fdchat"],
            "lumped2": lumped2, "lumped3": lumped3}


def _tree_axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def _post_step(params: Params, cfg: SimConfig, x: ClosedLoopState) -> ClosedLoopState:
    p = params.plant
    pl = x.plant
    if cfg.pressure_limits:
        pl = dataclasses.replace(pl, Pa=numerics.clip(pl.Pa, p.Pr, p.Ps),
                                 Pb=numerics.clip(pl.Pb, p.Pr, p.Ps))
    return ClosedLoopState(plant=pl, ctrl=controller_post_step(params, cfg.controller, x.ctrl))


def plant_failure(arm, p: PlantParams, pl: PlantState):
    """Failure reason of a plant state, finiteness aside (0 = healthy; FAIL_REASONS)."""
    tol = 1e-6 * p.Ps
    p_ok = jnp.all((pl.Pa >= p.Pr - tol) & (pl.Pa <= p.Ps + tol) & (pl.Pb >= p.Pr - tol)
                   & (pl.Pb <= p.Ps + tol))
    yL, H = arm.geometry(p, pl.q)
    Va, Vb = chamber_volumes(p, yL)
    v_ok = jnp.all((Va > 0) & (Vb > 0))
    # Past H(q) <= 0 a link is over centre: the actuator geometry of MODEL.md 1.2
    # (and the controller's division by H) no longer describes the arm.
    h_ok = jnp.all(H > 0)
    r_ok = jnp.all(jnp.abs(pl.qdot) < QDOT_MAX)
    # Priority: the root cause first (a link over centre also breaks the pressures).
    return jnp.where(~h_ok, 5, jnp.where(~p_ok, 2, jnp.where(~v_ok, 3, jnp.where(~r_ok, 4, 0))))


def _check(params: Params, cfg: SimConfig, x: ClosedLoopState):
    """Failure reason of a state (0 = healthy)."""
    flat = jnp.concatenate([jnp.ravel(l) for l in jax.tree_util.tree_leaves(x)])
    finite = jnp.all(jnp.isfinite(flat))
    return jnp.where(~finite, 1, plant_failure(get_arm(cfg.arm), params.plant, x.plant))


def _rk4(params, cfg, x, t, noise):
    """Classical RK4 over the whole closed-loop pytree; noise held over the step.

    Stages 2-4 are one ``lax.scan`` over their coefficients rather than three
    inlined copies of the vector field: XLA:CPU then compiles the field twice,
    not four times, and the step runs about twice as fast for small batches
    (fewer, better-fused kernels), with the same arithmetic in the same order
    (x + dt/6 (((d1 + 2 d2) + 2 d3) + d4)).
    """
    dt = cfg.dt
    d1, aux = vector_field(params, cfg, x, t, noise)
    dtype = t.dtype
    # stages 2-4: (offset of the stage's input along the previous slope and of its
    # time, weight in the sum)
    a = jnp.asarray([0.5 * dt, 0.5 * dt, dt], dtype)
    w = jnp.asarray([2.0, 2.0, 1.0], dtype)

    def stage(c, aw):
        acc, d = c
        ai, wi = aw
        di, _ = vector_field(params, cfg, _tree_axpy(ai, d, x), t + ai, noise)
        return (_tree_axpy(wi, di, acc), di), None

    (acc, _), _ = jax.lax.scan(stage, (d1, d1), (a, w))
    x_new = jax.tree_util.tree_map(lambda xi, s: xi + (dt / 6.0) * s, x, acc)
    return x_new, d1, aux


def _init_metrics(n, dtype) -> Metrics:
    z = jnp.zeros((n,), dtype)
    return Metrics(sum_e2=z, sum_e2_late=z, max_e_after_2s=z, sat_count=jnp.zeros((n,), jnp.int32),
                   max_tau=z, p_min=jnp.asarray(jnp.inf, dtype), p_max=jnp.asarray(-jnp.inf, dtype))


def _accumulate_state(cfg: SimConfig, m: Metrics, k, pl: PlantState, qd) -> Metrics:
    """The state part of the metrics at x_k (true error, chamber pressures)."""
    e1 = pl.q - qd
    e2 = e1 * e1
    return m._replace(
        sum_e2=m.sum_e2 + e2,
        sum_e2_late=m.sum_e2_late + jnp.where(k >= cfg.k_late, e2, 0.0),
        max_e_after_2s=jnp.maximum(m.max_e_after_2s, jnp.where(k >= cfg.k_after_2s, jnp.abs(e1), 0.0)),
        p_min=jnp.minimum(m.p_min, jnp.minimum(jnp.min(pl.Pa), jnp.min(pl.Pb))),
        p_max=jnp.maximum(m.p_max, jnp.maximum(jnp.max(pl.Pa), jnp.max(pl.Pb))),
    )


def _accumulate(cfg: SimConfig, m: Metrics, k, x: ClosedLoopState, aux) -> Metrics:
    m = _accumulate_state(cfg, m, k, x.plant, aux["cmd"].q)
    return m._replace(sat_count=m.sat_count + (aux["usat"] != aux["tau"]).astype(jnp.int32),
                      max_tau=jnp.maximum(m.max_tau, jnp.abs(aux["tau"])))


def step(params: Params, cfg: SimConfig, key, carry: Carry, extra_fn: Optional[Callable] = None) -> Carry:
    """One closed-loop step k -> k+1 for one realization (the ``lax.scan`` body)."""
    k, x = carry.k, carry.x
    dtype = x.plant.q.dtype
    t = k.astype(dtype) * cfg.dt
    noise = _noise(params, cfg, key, k, dtype)
    x_new, d1, aux = _rk4(params, cfg, x, t, noise)
    x_new = _post_step(params, cfg, x_new)

    reason = _check(params, cfg, x_new)
    dies = carry.health.alive & (reason != 0)
    alive = carry.health.alive & (reason == 0)
    health = Health(alive=alive, fail_step=jnp.where(dies, k + 1, carry.health.fail_step),
                    reason=jnp.where(dies, reason, carry.health.reason))
    # A broken realization is frozen at its last healthy state: it never feeds
    # NaN or overflow into later steps or into another realization.  Its own
    # pathwise gradient can still be NaN (the unselected branch's 0 cotangent
    # meets inf in the step that overflowed): reduce gradients over a batch only
    # after dropping the non-finite ones, as tuning.optimize does.
    x_next = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), x_new, x)

    metrics = _accumulate(cfg, carry.metrics, k, x, aux)
    extra = carry.extra if extra_fn is None else extra_fn(params, k, t, x, aux, carry.extra)
    rec = carry.rec
    if cfg.record:
        obs = observables(params, cfg, x, d1, aux, t)
        first = (k % cfg.record_every) == 0
        rec = jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), obs, rec)
    return Carry(k=k + 1, x=x_next, health=health, metrics=metrics, extra=extra, rec=rec)


def _final_observables(params, cfg, key, x, k):
    dtype = x.plant.q.dtype
    t = k.astype(dtype) * cfg.dt
    noise = _noise(params, cfg, key, k, dtype)
    d1, aux = vector_field(params, cfg, x, t, noise)
    return observables(params, cfg, x, d1, aux, t)


def init_carry(params: Params, cfg: SimConfig, key, x0: Optional[ClosedLoopState] = None,
               extra_init=None) -> Carry:
    """The scan carry at k = 0 (initial state checked, empty accumulators).

    An initial state that already breaks a health check (say, a perturbed q0
    over centre) is flagged at step 0 and stays frozen there.
    """
    check_shapes(params, cfg.n_joints)
    check_key(key)
    if x0 is None:
        x0 = init_state(params, cfg, key)
    reason0 = _check(params, cfg, x0)
    rec0 = None
    if cfg.record:
        rec0 = jax.tree_util.tree_map(jnp.zeros_like,
                                      _final_observables(params, cfg, key, x0, jnp.int32(0)))
    return Carry(k=jnp.int32(0), x=x0,
                 # Strong dtypes: a weakly typed leaf here would differ from step's output
                 # and compile the scan a second time for the next chunk.
                 health=Health(alive=jnp.asarray(reason0 == 0, dtype=bool),
                               fail_step=jnp.where(reason0 == 0, -1, 0).astype(jnp.int32),
                               reason=reason0.astype(jnp.int32)),
                 metrics=_init_metrics(cfg.n_joints, x0.plant.q.dtype), extra=extra_init, rec=rec0)


def advance(params: Params, cfg: SimConfig, key, carry: Carry, n_blocks: int,
            extra_fn: Optional[Callable] = None):
    """Run ``n_blocks`` blocks of ``cfg.record_every`` steps.

    Returns ``(carry, records)``: one record per block (its first step) when
    ``cfg.record``.  With ``cfg.checkpoint`` each block is rematerialized in
    reverse mode, so a gradient stores one carry per block, not per step.
    """

    def inner(c, _):
        return step(params, cfg, key, c, extra_fn), None

    def block(c, _):
        c, _ = jax.lax.scan(inner, c, None, length=cfg.record_every)
        return c, c.rec

    if cfg.checkpoint:
        block = jax.checkpoint(block)
    return jax.lax.scan(block, carry, None, length=n_blocks)


def finish(params: Params, cfg: SimConfig, key, carry: Carry, records=None,
           extra_fn: Optional[Callable] = None) -> RunResult:
    """The steps left after the whole blocks, the final state's metrics and record."""
    rem = cfg.n_steps - int(cfg.n_steps // cfg.record_every) * cfg.record_every
    if rem:
        carry, _ = jax.lax.scan(lambda c, _: (step(params, cfg, key, c, extra_fn), None), carry,
                                None, length=rem)
        if cfg.record:  # the partial block's first step, k = (N // R) R, is a record too
            records = jax.tree_util.tree_map(lambda r, l: jnp.concatenate([r, l[None]]), records, carry.rec)
    dtype = carry.x.plant.q.dtype
    t_end = carry.k.astype(dtype) * cfg.dt
    metrics = _accumulate_state(cfg, carry.metrics, carry.k, carry.x.plant,
                                command(params.scenario, t_end).q)
    if cfg.record:
        last = _final_observables(params, cfg, key, carry.x, carry.k)
        records = jax.tree_util.tree_map(lambda r, l: jnp.concatenate([r, l[None]]), records, last)
    else:
        records = None
    return RunResult(final=carry.x, health=carry.health, metrics=metrics, extra=carry.extra,
                     records=records)


def run(params: Params, cfg: SimConfig, key, x0: Optional[ClosedLoopState] = None,
        extra_init=None, extra_fn: Optional[Callable] = None) -> RunResult:
    """Simulate one realization for ``cfg.n_steps`` steps.

    ``key`` draws the measurement noise.  ``x0`` (optional) is the initial
    ClosedLoopState instead of MODEL.md 1.7's (chambers balancing gravity at
    q0, controller states from the step-0 measurements).  ``extra_fn(params, k, t, x, aux,
    acc) -> acc`` (with initial value ``extra_init``) adds a user accumulator
    to the carry, e.g. a tuning cost.  Records (if ``cfg.record``) are taken
    at k = 0, R, 2R, ... and at the final step N, in ``RECORD_FIELDS``.
    Shapes and dtypes are checked when traced, values (MODEL.md sec. 6's ranges, the
    RK4 margin at ``cfg.dt``) where concrete: called outside ``jit``.
    """
    from .config import check_values  # (config imports this module) values, where they are concrete
    check_values(params, cfg.dt, ru_floor=cfg.controller.ru_floor)
    carry = init_carry(params, cfg, key, x0, extra_init)
    carry, records = advance(params, cfg, key, carry, cfg.n_steps // cfg.record_every, extra_fn)
    return finish(params, cfg, key, carry, records, extra_fn)
