"""Force capacity along the reference: can a realization be tracked at all?

Whatever the controller, an actuator cannot push harder than its chamber
pressures allow.  With Pa, Pb in [Pr, Ps] (MODEL.md 1.3) the actuator torque
``Tc = H(q) (Aa Pa - Ab Pb)`` (1.1) lies in ``H [Aa Pr - Ab Ps, Aa Ps - Ab Pr]``.
Perfect tracking asks for the true plant's inverse dynamics along q_d::

    Tc_req = J(q_d) qdd_d + Vc(q_d, qd_d) qd_d + G(q_d) + Ff(qd_d) + Fe(q_d, qd_d) + fd(t)

``capacity_ratio`` is Tc_req over the capacity in the direction asked; its
maximum over a window above 1 means that part of the window is beyond the
actuator for any gains.  It is a static bound: the valve's flow limit (how
fast the pressures can move) only narrows what is reachable, so a maximum
<= 1 is necessary for tracking, not sufficient.

Robustness sweeps use it to tell the controller's errors from the arm's: on
the ``robustness`` distribution the ~5 % of realizations whose reference
exceeds link 1's capacity in the late window carry ~95 % of the mean late
tracking error of every gain set tried (README, gain tuning).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .params import PlantParams, ScenarioParams
from .plant import get_arm
from .scenario import command

__all__ = ["required_torque", "torque_limits", "capacity_ratio", "max_capacity_ratio", "window_ratios",
           "late_window_ratios", "beyond_capacity"]


def required_torque(arm, p: PlantParams, sc: ScenarioParams, t):
    """Tc_req (n,) [N m]: the actuator torques that keep q = q_d exactly at time ``t`` [s]."""
    c = command(sc, t)
    Ff = p.Bv * c.qd + p.Fc * jnp.tanh(c.qd / 0.01)  # the plant's friction law (plant_derivative)
    fd = sc.fd_amp * jnp.sin(sc.fd_freq * t + sc.fd_phase)
    return (arm.inertia(p, c.q) @ c.qdd + arm.coriolis(p, c.q, c.qd) @ c.qd + arm.gravity(p, c.q) + Ff
            + arm.unmodelled_torque(sc.Fe_coef, c.q, c.qd) + fd)


def torque_limits(arm, p: PlantParams, q):
    """(lo, hi) (n,) [N m]: the actuator torque range at ``q`` with both pressures in [Pr, Ps]."""
    _, H = arm.geometry(p, q)
    a, b = H * (p.Aa * p.Pr - p.Ab * p.Ps), H * (p.Aa * p.Ps - p.Ab * p.Pr)
    return jnp.minimum(a, b), jnp.maximum(a, b)


def capacity_ratio(arm, p: PlantParams, sc: ScenarioParams, t):
    """(n,) Tc_req / (the limit in its direction) at time ``t``: > 1 is beyond the actuator."""
    tau = required_torque(arm, p, sc, t)
    lo, hi = torque_limits(arm, p, command(sc, t).q)
    # lo < 0 < hi for any working actuator (Aa Ps > Ab Pr and Aa Pr < Ab Ps): one
    # of the two quotients is negative, the other is the share of the limit used.
    return jnp.maximum(tau / hi, tau / lo)


_TIME_CHUNK = 256  # grid points evaluated at once: one loop iteration per 256 points, not per point


def _grid(t_from: float, t_to: float, dt: float) -> int:
    """The number of points of the grid t_from, t_from + dt, ... <= t_to, after checking the window."""
    if not (0.0 <= t_from <= t_to) or dt <= 0:
        raise ValueError(f"capacity window t_from = {t_from}, t_to = {t_to}, dt = {dt}: need 0 <= t_from <= t_to "
                         "and dt > 0")
    return int((t_to - t_from) / dt + 1e-9) + 1


def _window_max(arm_name: str, plant: PlantParams, scenario: ScenarioParams, t_from, dt, n_pts):
    """(n,) the largest ``capacity_ratio`` at t_from + dt k, k = 0 .. n_pts - 1.

    The window is data, not a static argument, so one compiled program serves every
    window; the points go 256 at a time (vmapped), the ones past the grid masked out.
    """
    arm = get_arm(arm_name)
    dtype = jnp.asarray(plant.Ps).dtype
    t0, h = jnp.asarray(t_from, dtype), jnp.asarray(dt, dtype)
    n_pts = jnp.asarray(n_pts, jnp.int32)
    offsets = jnp.arange(_TIME_CHUNK, dtype=jnp.int32)
    ratios_at = jax.vmap(lambda t: capacity_ratio(arm, plant, scenario, t))

    def body(c, m):
        k = c * _TIME_CHUNK + offsets
        r = ratios_at(t0 + h * k.astype(dtype))
        # jnp.max, like jnp.maximum, keeps a NaN: a ratio that is not a number is never
        # taken for one within capacity (beyond_capacity)
        return jnp.maximum(m, jnp.max(jnp.where((k < n_pts)[:, None], r, -jnp.inf), axis=0))

    m0 = jnp.full((arm.n,), -jnp.inf, dtype)
    n_chunks = (n_pts + (_TIME_CHUNK - 1)) // _TIME_CHUNK
    return jax.lax.fori_loop(jnp.int32(0), n_chunks, body, m0)


def max_capacity_ratio(plant: PlantParams, scenario: ScenarioParams, arm_name: str, t_from: float, t_to: float,
                       dt: float = 1e-3):
    """(n,) the largest ``capacity_ratio`` on the grid t_from, t_from + dt, ... <= t_to [s].

    One realization (vmap it over a batch); a loop over the grid keeps the
    running maximum, so memory does not grow with the window.  ``t_from =
    duration / 2`` matches the window of ``rms_e1_late``.
    """
    return _window_max(arm_name, plant, scenario, t_from, dt, _grid(t_from, t_to, dt))


_batched_max = jax.jit(jax.vmap(_window_max, in_axes=(None, 0, 0, None, None, None)), static_argnums=0)
_BATCH_CHUNK = 256  # realizations a call: a loop iteration holds B x 256 points, so memory stays bounded


def _chunk_rows(start: int, stop: int) -> np.ndarray:
    """Rows start .. stop - 1 (at most ``_BATCH_CHUNK``), padded with the last one to a power
    of two from 8 up: a handful of compiled batch shapes serve every batch size."""
    m = stop - start
    size = max(8, 1 << (m - 1).bit_length())
    return np.minimum(np.arange(start, start + size), stop - 1)


def window_ratios(plant: PlantParams, scenario: ScenarioParams, arm_name: str, t_from: float, t_to: float,
                  dt: float = 1e-3):
    """(B, n) ``max_capacity_ratio`` over [t_from, t_to] [s] for a batch of realizations (a
    leading axis on every leaf), ``_BATCH_CHUNK`` realizations a call; compiled once per arm,
    dtype and padded chunk size, whatever the window."""
    n_pts = _grid(float(t_from), float(t_to), float(dt))
    batch = int(np.shape(jax.tree_util.tree_leaves(plant)[0])[0])
    if batch == 0:
        return _batched_max(arm_name, plant, scenario, float(t_from), float(dt), n_pts)
    parts = []
    for start in range(0, batch, _BATCH_CHUNK):
        stop = min(start + _BATCH_CHUNK, batch)
        rows = _chunk_rows(start, stop)
        p, sc = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[rows], (plant, scenario))
        parts.append(_batched_max(arm_name, p, sc, float(t_from), float(dt), n_pts)[:stop - start])
    return jnp.concatenate(parts)


def late_window_ratios(plant: PlantParams, scenario: ScenarioParams, arm_name: str, duration: float,
                       dt: float = 1e-3):
    """(B, n) ``window_ratios`` over the late window [duration / 2, duration] (that of
    ``rms_e1_late``)."""
    T = float(duration)
    return window_ratios(plant, scenario, arm_name, 0.5 * T, T, dt)


def beyond_capacity(ratios) -> np.ndarray:
    """(B,) bool of (B, n) ``window_ratios``: not within capacity, i.e. some joint's ratio is
    above 1 or not a number (a realization is only counted within capacity when known to be)."""
    return ~np.all(np.asarray(ratios) <= 1.0, axis=1)
